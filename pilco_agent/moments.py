"""Exact moments of trigonometric functions of Gaussian vectors.

Two uses:

* :func:`angle_features` -- PILCO's ``gTrig``: for ``x ~ N(m, S)`` and angle dimensions ``A``,
  the mean and covariance of the feature vector ``z = [x, sin(x_A), cos(x_A)]`` (all sines, then
  all cosines) and ``Cov[x, z]``. The moments are exact; the caller treats ``z`` as Gaussian.
  This is the one feature order of the PILCO side (layouts, costs, models' training inputs,
  :func:`angle_features_point`); the SB3 baselines' observation wrapper
  (``harness.agents.AngleFeatureObservation``) is a different map, ``[cos, sin, other]``
  (``Pendulum-v1``'s observation layout), not these features.
* :func:`squash_sin` -- the control squashing ``u = u_max * sin(a)`` for ``a ~ N(mu, S)``
  (thesis appendix A), with ``Cov[a, u]``; :func:`sin_gain` the Stein factor that maps
  ``Cov[x, a]`` to ``Cov[x, u]``.

Both rest on one identity: for jointly Gaussian ``a, b``,
``E[cos(a +- b)] = exp(-Var[a +- b] / 2) cos(E[a +- b])`` (and the same with ``sin``), from which
``E[sin a sin b] = (E cos(a-b) - E cos(a+b)) / 2`` and friends follow. Cross-covariances use
Stein's lemma: ``Cov[x, h(a)] = Cov[x, a] E[h'(a)]``.

Implementation: each public function is one ``autograd`` primitive (numpy forward, hand-written
vector-Jacobian product), so a rollout records one graph node per call instead of dozens. The
numpy kernels (``angle_features_forward``/``angle_features_backward``,
``squash_forward``/``squash_backward``) are public: the rollout engine
(:mod:`pilco_agent.rollout.engine`) chains them by hand. The plain ``autograd.numpy`` statements
of the same formulas are kept as ``*_reference`` functions: they are the oracles of the VJP
tests (``tests/test_rollout_engine.py``). The VJPs are first order (no Hessians through them).
"""
from __future__ import annotations

import autograd.numpy as anp
import numpy as np
from autograd.extend import defvjp_argnums, primitive

from pilco_agent.autodiff import fused_primitive, is_traced


# ---------------------------------------------------------------------------------------------
# second moments of sin/cos of a Gaussian vector
# ---------------------------------------------------------------------------------------------
def _trig_terms(m, S):
    """The four pairwise terms ``e- cos m-, e+ cos m+, e+ sin m+, e- sin m-`` [K, K] and the
    single means ``Es, Ec`` [K] (``e+- = exp(-Var[a_i +- a_j] / 2)``, ``m+- = m_i +- m_j``)."""
    d = S.diagonal()
    dd = d[:, None] + d[None, :]
    e_minus = np.exp(-0.5 * (dd - 2 * S))
    e_plus = np.exp(-0.5 * (dd + 2 * S))
    m_minus = m[:, None] - m[None, :]
    m_plus = m[:, None] + m[None, :]
    A = e_minus * np.cos(m_minus)
    B = e_plus * np.cos(m_plus)
    Cp = e_plus * np.sin(m_plus)
    Dm = e_minus * np.sin(m_minus)
    ed = np.exp(-0.5 * d)
    return A, B, Cp, Dm, ed * np.sin(m), ed * np.cos(m)


def _trig_backward(terms, gEs, gEc, gCss=None, gCcc=None, gCsc=None):
    """Reverse mode of ``(Es, Ec, Css, Ccc, Csc)`` w.r.t. ``(m, S)`` given ``_trig_terms``;
    ``None`` means a zero cotangent. Returns ``(gm [K], gS [K, K])``."""
    A, B, Cp, Dm, Es, Ec = terms
    K = Es.shape[0]
    zero = np.zeros((K, K))
    gCss = zero if gCss is None else gCss
    gCcc = zero if gCcc is None else gCcc
    gEs = gEs - (gCss + gCss.T) @ Es
    gEc = gEc - (gCcc + gCcc.T) @ Ec
    gA, gB = 0.5 * (gCss + gCcc), 0.5 * (gCcc - gCss)
    gv_minus = -0.5 * (gA * A)
    gv_plus = -0.5 * (gB * B)
    gm_minus = -gA * Dm
    gm_plus = -gB * Cp
    if gCsc is not None:                            # the sin-cos terms (zero without)
        gEs = gEs - gCsc @ Ec
        gEc = gEc - gCsc.T @ Es
        gCp = gDm = 0.5 * gCsc
        gv_minus = gv_minus - 0.5 * (gDm * Dm)
        gv_plus = gv_plus - 0.5 * (gCp * Cp)
        gm_minus = gm_minus + gDm * A
        gm_plus = gm_plus + gCp * B
    gv = gv_minus + gv_plus                         # X.sum(0) = X.T.sum(1)
    gd = (gv + gv.T).sum(1) - 0.5 * (gEs * Es + gEc * Ec)
    gm = (gm_minus - gm_minus.T + gm_plus + gm_plus.T).sum(1) + gEs * Ec - gEc * Es
    gS = 2 * (gv_plus - gv_minus)
    gS.flat[::K + 1] += gd
    return gm, gS


def _trig_covariances(m, S):
    """``(Css, Ccc, Csc)`` [K, K] of ``sin a``, ``cos a`` for ``a ~ N(m [K], S [K, K])``, in a
    form that neither cancels nor overflows. With ``e_i = exp(-S_ii / 2)``,
    ``Css_ij = cos m_i cos m_j E_sh + sin m_i sin m_j E_ch``,
    ``Ccc_ij = cos m_i cos m_j E_ch + sin m_i sin m_j E_sh``,
    ``Csc_ij = sin m_i cos m_j E_ch - cos m_i sin m_j E_sh``, where
    ``E_sh = e_i e_j sinh(S_ij)`` and ``E_ch = e_i e_j (cosh(S_ij) - 1)`` are evaluated as
    ``sign(S_ij) exp(|S_ij| - a_ij) (1 - exp(-2 |S_ij|)) / 2`` and
    ``exp(|S_ij| - a_ij) (1 - exp(-|S_ij|))^2 / 2`` (``a_ij = (S_ii + S_jj) / 2 >= |S_ij|``
    for a PSD ``S``, so no exponent is positive; ``expm1`` keeps tiny ``S`` exact).
    The textbook form ``1/2 (A -+ B) - Es Es^T`` cancels: its terms are 1e8 times the result
    for an angle variance of 1e-8 (session 9: a nearly certain rollout's cos variance of 7e-17
    came out as 0). Evaluating ``sinh(S_ij)`` itself overflows past ``S_ij ~ 710`` and gave
    ``0 * inf = NaN`` for a diverging model's prediction (session 16: a PBP rollout with an
    angle variance of 1.3e4 ended its run)."""
    d = S.diagonal()
    s = np.abs(S)
    half_scale = 0.5 * np.exp(s - 0.5 * (d[:, None] + d[None, :]))
    e_sh = np.sign(S) * half_scale * -np.expm1(-2.0 * s)
    e_ch = half_scale * np.square(np.expm1(-s))
    sn, cs = np.sin(m), np.cos(m)
    ss, cc, sc = np.outer(sn, sn), np.outer(cs, cs), np.outer(sn, cs)
    Css = cc * e_sh + ss * e_ch
    Ccc = cc * e_ch + ss * e_sh
    Csc = sc * e_ch - sc.T * e_sh
    return Css, Ccc, Csc


def _trig_kernel(m, S, keep):
    terms = _trig_terms(m, S)
    return (terms[4], terms[5], *_trig_covariances(m, S)), terms


#: For ``a ~ N(m [K], S [K, K])``: means of ``sin a``, ``cos a`` and the covariances
#: ``(Es [K], Ec [K], Css [K, K], Ccc [K, K], Csc [K, K])`` with ``Csc[i, j] = Cov[sin a_i,
#: cos a_j]``. One autograd primitive with a hand-written vector-Jacobian product.
_trig_second_moments = fused_primitive(
    _trig_kernel, lambda terms, args, argnums, g: _trig_backward(terms, *g),
    lambda m, S: ((np.shape(m)[0],),) * 2 + ((np.shape(m)[0],) * 2,) * 3)


def _trig_second_moments_reference(m, S):
    """Plain autograd version of :func:`_trig_second_moments` (the test oracle)."""
    d = anp.diag(S)
    Es = anp.exp(-d / 2) * anp.sin(m)
    Ec = anp.exp(-d / 2) * anp.cos(m)
    e_minus = anp.exp(-(d[:, None] + d[None, :] - 2 * S) / 2)
    e_plus = anp.exp(-(d[:, None] + d[None, :] + 2 * S) / 2)
    m_minus = m[:, None] - m[None, :]
    m_plus = m[:, None] + m[None, :]
    Ess = 0.5 * (e_minus * anp.cos(m_minus) - e_plus * anp.cos(m_plus))
    Ecc = 0.5 * (e_minus * anp.cos(m_minus) + e_plus * anp.cos(m_plus))
    Esc = 0.5 * (e_plus * anp.sin(m_plus) + e_minus * anp.sin(m_minus))
    return (Es, Ec, Ess - anp.outer(Es, Es), Ecc - anp.outer(Ec, Ec),
            Esc - anp.outer(Es, Ec))


# ---------------------------------------------------------------------------------------------
# angle features (gTrig)
# ---------------------------------------------------------------------------------------------
def angle_features_forward(m, S, A):
    """Numpy kernel of :func:`angle_features` for ``A`` a non-empty list of indices.

    Returns ``(mz, Sz, Cxz, cache)``; ``cache`` feeds :func:`angle_features_backward`.
    """
    mA = m[A]
    ix = np.ix_(A, A)
    SA = S[ix]
    terms = _trig_terms(mA, SA)
    Es, Ec = terms[4], terms[5]
    Css, Ccc, Csc = _trig_covariances(mA, SA)
    SxA = S[:, A]                                   # Cov[x, x_A]   [D, K]
    Cx_sin = SxA * Ec[None, :]                      # Stein: E[d sin / da] = E[cos]
    Cx_cos = -SxA * Es[None, :]
    Cxz = np.concatenate([S, Cx_sin, Cx_cos], axis=1)
    mz = np.concatenate([m, Es, Ec])
    row_sin = np.concatenate([Cx_sin.T, Css, Csc], axis=1)
    row_cos = np.concatenate([Cx_cos.T, Csc.T, Ccc], axis=1)
    Sz = np.concatenate([Cxz, row_sin, row_cos], axis=0)
    return mz, Sz, Cxz, (A, ix, terms, SxA)


def angle_features_backward(cache, gmz, gSz, gCxz=None):
    """Reverse mode of :func:`angle_features_forward`: cotangents of ``(mz, Sz, Cxz)``
    (``gCxz`` may be ``None``) -> ``(gm [D], gS [D, D])``."""
    A, ix, terms, SxA = cache
    D, K = SxA.shape
    Es, Ec = terms[4], terms[5]
    s, c = slice(D, D + K), slice(D + K, D + 2 * K)
    gm = gmz[:D].copy()
    gS = gSz[:D, :D].copy()
    gCx_sin = gSz[:D, s] + gSz[s, :D].T
    gCx_cos = gSz[:D, c] + gSz[c, :D].T
    if gCxz is not None:
        gS += gCxz[:, :D]
        gCx_sin = gCx_sin + gCxz[:, s]
        gCx_cos = gCx_cos + gCxz[:, c]
    gEs = gmz[s] - (gCx_cos * SxA).sum(axis=0)
    gEc = gmz[c] + (gCx_sin * SxA).sum(axis=0)
    gSxA = gCx_sin * Ec[None, :] - gCx_cos * Es[None, :]
    gmA, gSA = _trig_backward(terms, gEs, gEc, gSz[s, s], gSz[c, c], gSz[s, c] + gSz[c, s].T)
    if len(set(A)) == len(A):
        gS[:, A] += gSxA
        gm[A] += gmA
        gS[ix] += gSA
    else:                                           # repeated angle dimensions accumulate
        np.add.at(gS, (slice(None), A), gSxA)
        np.add.at(gm, A, gmA)
        np.add.at(gS, (np.asarray(A)[:, None], np.asarray(A)[None, :]), gSA)
    return gm, gS


def _three_and_cache(result):
    """``(o1, o2, o3, cache) -> ((o1, o2, o3), cache)``: a kernel's result as
    :func:`~pilco_agent.autodiff.fused_primitive` takes it."""
    return result[:3], result[3]


def _af_shapes(m, S, A):
    D, F = np.shape(m)[0], np.shape(m)[0] + 2 * len(A)
    return (F,), (F, F), (D, F)


_angle_features = fused_primitive(
    lambda m, S, A, keep: _three_and_cache(angle_features_forward(m, S, A)),
    lambda cache, args, argnums, g: angle_features_backward(cache, *g), _af_shapes)


def angle_features(m, S, angle_dims):
    """Moments of ``z = [x, sin(x_A), cos(x_A)]`` for ``x ~ N(m [D], S [D, D])``.

    ``angle_dims`` is a sequence of indices ``A`` (length ``K``; may be empty). Returns
    ``(mz [D + 2K], Sz [D + 2K, D + 2K], Cxz [D, D + 2K])`` with ``Cxz = Cov[x, z]``.
    Differentiable by autograd (one primitive with a hand-written VJP).
    """
    A = [int(a) for a in angle_dims]
    if not A:
        return m, S, S
    if not is_traced(m, S):
        m, S = np.asarray(m, float), np.asarray(S, float)
    return _angle_features(m, S, A)


def angle_features_reference(m, S, angle_dims):
    """Plain autograd statement of :func:`angle_features` (the test oracle)."""
    A = list(angle_dims)
    if not A:
        return m, S, S
    mA = m[A]
    SA = S[A][:, A]
    Es, Ec, Css, Ccc, Csc = _trig_second_moments_reference(mA, SA)
    SxA = S[:, A]
    Cx_sin = SxA * Ec[None, :]
    Cx_cos = -SxA * Es[None, :]
    Cxz = anp.concatenate([S, Cx_sin, Cx_cos], axis=1)
    mz = anp.concatenate([m, Es, Ec])
    row_sin = anp.concatenate([anp.transpose(Cx_sin), Css, Csc], axis=1)
    row_cos = anp.concatenate([anp.transpose(Cx_cos), anp.transpose(Csc), Ccc], axis=1)
    Sz = anp.concatenate([Cxz, row_sin, row_cos], axis=0)
    return mz, Sz, Cxz


def angle_features_point(x, angle_dims):
    """Point version of :func:`angle_features`: ``x [..., D] -> [..., D + 2K]``."""
    A = list(angle_dims)
    if not A:
        return x
    xa = x[..., A]
    return anp.concatenate([x, anp.sin(xa), anp.cos(xa)], axis=-1)


# ---------------------------------------------------------------------------------------------
# sin squashing
# ---------------------------------------------------------------------------------------------
def squash_forward(mu, S, C_in, u_max):
    """Numpy kernel: ``u = u_max sin(a)``, ``a ~ N(mu [U], S [U, U])``, ``C_in = Cov[x, a]``
    ``[P, U]`` -> ``(M [U], V [U, U], Cov[x, u] [P, U], cache)``."""
    terms = _trig_terms(mu, S)
    Es = terms[4]
    Css = _trig_covariances(mu, S)[0]
    M = u_max * Es
    uu = np.outer(u_max, u_max)
    V = Css * uu
    e = np.exp(-S.diagonal() / 2)
    gain = u_max * e * np.cos(mu)
    return M, V, C_in * gain[None, :], (terms, mu, e, gain, C_in, u_max, uu)


def squash_backward(cache, gM, gV, gC):
    """Reverse mode of :func:`squash_forward` -> ``(gmu, gS, gC_in)`` (``None`` cotangents
    are zeros)."""
    terms, mu, e, gain, C_in, u_max, uu = cache
    U = mu.shape[0]
    gEs = np.zeros(U) if gM is None else u_max * gM
    gCss = None if gV is None else gV * uu
    gmu, gS = _trig_backward(terms, gEs, np.zeros(U), gCss)
    if gC is None:
        return gmu, gS, None
    ggain = (gC * C_in).sum(axis=0)
    gmu = gmu - ggain * u_max * e * np.sin(mu)
    gS.flat[::U + 1] -= 0.5 * ggain * gain
    return gmu, gS, gC * gain[None, :]


_squash_moments = fused_primitive(
    lambda mu, S, C_in, u_max, keep: _three_and_cache(squash_forward(mu, S, C_in, u_max)),
    lambda cache, args, argnums, g: squash_backward(cache, *g),
    lambda mu, S, C_in, u_max: ((np.shape(mu)[0],), (np.shape(mu)[0],) * 2,
                                (np.shape(C_in)[0], np.shape(mu)[0])))


def squash_moments(mu, S, C_in, u_max):
    """``(M, V, Cov[x, u])`` of ``u = u_max sin(a)`` for ``a ~ N(mu, S)`` and
    ``C_in = Cov[x, a]`` [P, U]: :func:`squash_sin` and :func:`sin_gain` in one primitive
    (``u_max [U]`` a constant)."""
    U = anp.shape(mu)[0]
    u_max = np.asarray(u_max, float) * np.ones(U)
    if not is_traced(mu, S, C_in):
        mu, S, C_in = (np.asarray(x, float) for x in (mu, S, C_in))
    return _squash_moments(mu, S, C_in, u_max)


def squash_sin(mu, S, u_max):
    """Moments of ``u = u_max * sin(a)`` for ``a ~ N(mu [U], S [U, U])``; ``u_max [U]``.

    Returns ``(M [U], V [U, U], C [U, U])`` with ``C = Cov[a, u]``. Every sample of ``u`` lies in
    ``[-u_max, u_max]``. For any ``x`` jointly Gaussian with ``a``,
    ``Cov[x, u] = Cov[x, a] * sin_gain(mu, S, u_max)`` (column-wise), see :func:`sin_gain`.
    """
    if is_traced(u_max):
        return squash_sin_reference(mu, S, u_max)
    return squash_moments(mu, S, S, u_max)


def squash_sin_reference(mu, S, u_max):
    """Plain autograd statement of :func:`squash_sin` (the test oracle)."""
    u_max = anp.asarray(u_max) * anp.ones(anp.shape(mu))
    Es, _, Css, _, _ = _trig_second_moments_reference(mu, S)
    M = u_max * Es
    V = Css * anp.outer(u_max, u_max)
    C = S * sin_gain_reference(mu, S, u_max)[None, :]
    return M, V, C


@primitive
def _sin_gain(mu, S, u_max):
    return u_max * np.exp(-np.diag(S) / 2) * np.cos(mu)


def _sin_gain_vjp(argnums, ans, args, kwargs):
    mu, S, u_max = args
    e = np.exp(-np.diag(S) / 2)

    def vjp(g):
        out = {0: -g * u_max * e * np.sin(mu), 1: np.diag(-0.5 * g * ans)}
        return tuple(out[i] for i in argnums)

    return vjp


defvjp_argnums(_sin_gain, _sin_gain_vjp)


def sin_gain(mu, S, u_max):
    """``E[d u_j / d a_j] = u_max_j exp(-S_jj / 2) cos(mu_j)`` [U] (Stein's lemma factor)."""
    if is_traced(u_max):
        return sin_gain_reference(mu, S, u_max)
    u_max = np.asarray(u_max, float) * np.ones(anp.shape(mu)[0])
    if not is_traced(mu, S):
        return _sin_gain.fun(np.asarray(mu, float), np.asarray(S, float), u_max)
    return _sin_gain(mu, S, u_max)


def sin_gain_reference(mu, S, u_max):
    """Plain autograd statement of :func:`sin_gain` (the test oracle)."""
    return u_max * anp.exp(-anp.diag(S) / 2) * anp.cos(mu)
