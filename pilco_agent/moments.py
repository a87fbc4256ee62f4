"""Exact moments of trigonometric functions of Gaussian vectors.

Pure functions written with ``autograd.numpy`` so the whole propagation stays differentiable.

Two uses:

* :func:`angle_features` -- PILCO's ``gTrig``: for ``x ~ N(m, S)`` and angle dimensions ``A``,
  the mean and covariance of the feature vector ``z = [x, sin(x_A), cos(x_A)]`` (all sines, then
  all cosines) and ``Cov[x, z]``. The moments are exact; the caller treats ``z`` as Gaussian.
* :func:`squash_sin` -- the control squashing ``u = u_max * sin(a)`` for ``a ~ N(mu, S)``
  (thesis appendix A), with ``Cov[a, u]``.

Both rest on one identity: for jointly Gaussian ``a, b``,
``E[cos(a +- b)] = exp(-Var[a +- b] / 2) cos(E[a +- b])`` (and the same with ``sin``), from which
``E[sin a sin b] = (E cos(a-b) - E cos(a+b)) / 2`` and friends follow. Cross-covariances use
Stein's lemma: ``Cov[x, h(a)] = Cov[x, a] E[h'(a)]``.
"""
from __future__ import annotations

import autograd.numpy as anp
import numpy as np
from autograd.extend import defvjp, primitive


def _trig_terms(m, S):
    """The four pairwise terms ``e- cos m-, e+ cos m+, e+ sin m+, e- sin m-`` [K, K] and the
    single means ``Es, Ec`` [K] (``e+- = exp(-Var[a_i +- a_j] / 2)``, ``m+- = m_i +- m_j``)."""
    d = np.diag(S)
    e_minus = np.exp(-0.5 * (d[:, None] + d[None, :] - 2 * S))
    e_plus = np.exp(-0.5 * (d[:, None] + d[None, :] + 2 * S))
    m_minus = m[:, None] - m[None, :]
    m_plus = m[:, None] + m[None, :]
    A = e_minus * np.cos(m_minus)
    B = e_plus * np.cos(m_plus)
    Cp = e_plus * np.sin(m_plus)
    Dm = e_minus * np.sin(m_minus)
    ed = np.exp(-0.5 * d)
    return A, B, Cp, Dm, ed * np.sin(m), ed * np.cos(m)


@primitive
def _trig_flat(m, S):
    """``[Es, Ec, vec Css, vec Ccc, vec Csc]`` for ``a ~ N(m [K], S [K, K])`` (see below)."""
    A, B, Cp, Dm, Es, Ec = _trig_terms(m, S)
    Css = 0.5 * (A - B) - np.outer(Es, Es)
    Ccc = 0.5 * (A + B) - np.outer(Ec, Ec)
    Csc = 0.5 * (Cp + Dm) - np.outer(Es, Ec)
    return np.concatenate([Es, Ec, Css.ravel(), Ccc.ravel(), Csc.ravel()])


def _trig_flat_vjp(ans, m, S):
    """Hand-written reverse mode of :func:`_trig_flat` (checked against autograd on the
    plain formulas in tests/test_moments.py)."""
    K = m.shape[0]
    A, B, Cp, Dm, Es, Ec = _trig_terms(m, S)

    def vjp_parts(g):
        gEs, gEc = g[:K].copy(), g[K:2 * K].copy()
        gCss = g[2 * K:2 * K + K * K].reshape(K, K)
        gCcc = g[2 * K + K * K:2 * K + 2 * K * K].reshape(K, K)
        gCsc = g[2 * K + 2 * K * K:].reshape(K, K)
        gEs -= (gCss + gCss.T) @ Es + gCsc @ Ec
        gEc -= (gCcc + gCcc.T) @ Ec + gCsc.T @ Es
        gA, gB = 0.5 * (gCss + gCcc), 0.5 * (gCcc - gCss)
        gCp = gDm = 0.5 * gCsc
        gv_minus = -0.5 * (gA * A + gDm * Dm)
        gv_plus = -0.5 * (gB * B + gCp * Cp)
        gm_minus = -gA * Dm + gDm * A
        gm_plus = -gB * Cp + gCp * B
        gd = (gv_minus.sum(1) + gv_minus.sum(0) + gv_plus.sum(1) + gv_plus.sum(0)
              - 0.5 * (gEs * Es + gEc * Ec))
        gm = (gm_minus.sum(1) - gm_minus.sum(0) + gm_plus.sum(1) + gm_plus.sum(0)
              + gEs * Ec - gEc * Es)
        gS = 2 * (gv_plus - gv_minus) + np.diag(gd)
        return gm, gS

    return vjp_parts


defvjp(_trig_flat, lambda ans, m, S: (lambda g: _trig_flat_vjp(ans, m, S)(g)[0]),
       lambda ans, m, S: (lambda g: _trig_flat_vjp(ans, m, S)(g)[1]))


def _trig_second_moments(m, S):
    """For ``a ~ N(m [K], S [K, K])``: means of ``sin a``, ``cos a`` and the covariances.

    Returns ``(Es [K], Ec [K], Css [K, K], Ccc [K, K], Csc [K, K])`` with
    ``Csc[i, j] = Cov[sin a_i, cos a_j]``. One autograd primitive with a hand-written
    vector-Jacobian product (the rollout calls it twice per step).
    """
    K = anp.shape(m)[0]
    flat = _trig_flat(m, S)
    Es, Ec = flat[:K], flat[K:2 * K]
    Css = anp.reshape(flat[2 * K:2 * K + K * K], (K, K))
    Ccc = anp.reshape(flat[2 * K + K * K:2 * K + 2 * K * K], (K, K))
    Csc = anp.reshape(flat[2 * K + 2 * K * K:], (K, K))
    return Es, Ec, Css, Ccc, Csc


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


def angle_features(m, S, angle_dims):
    """Moments of ``z = [x, sin(x_A), cos(x_A)]`` for ``x ~ N(m [D], S [D, D])``.

    ``angle_dims`` is a sequence of indices ``A`` (length ``K``; may be empty). Returns
    ``(mz [D + 2K], Sz [D + 2K, D + 2K], Cxz [D, D + 2K])`` with ``Cxz = Cov[x, z]``.
    """
    A = list(angle_dims)
    if not A:
        return m, S, S
    mA = m[A]
    SA = S[A][:, A]
    Es, Ec, Css, Ccc, Csc = _trig_second_moments(mA, SA)
    SxA = S[:, A]                                   # Cov[x, x_A]   [D, K]
    Cx_sin = SxA * Ec[None, :]                      # Stein: E[d sin / da] = E[cos]
    Cx_cos = -SxA * Es[None, :]
    Cxz = anp.concatenate([S, Cx_sin, Cx_cos], axis=1)
    mz = anp.concatenate([m, Es, Ec])
    row_sin = anp.concatenate([Cx_sin.T, Css, Csc], axis=1)
    row_cos = anp.concatenate([Cx_cos.T, Csc.T, Ccc], axis=1)
    Sz = anp.concatenate([Cxz, row_sin, row_cos], axis=0)
    return mz, Sz, Cxz


def angle_features_point(x, angle_dims):
    """Point version of :func:`angle_features`: ``x [..., D] -> [..., D + 2K]``."""
    A = list(angle_dims)
    if not A:
        return x
    xa = x[..., A]
    return anp.concatenate([x, anp.sin(xa), anp.cos(xa)], axis=-1)


def squash_sin(mu, S, u_max):
    """Moments of ``u = u_max * sin(a)`` for ``a ~ N(mu [U], S [U, U])``; ``u_max [U]``.

    Returns ``(M [U], V [U, U], C [U, U])`` with ``C = Cov[a, u]``. Every sample of ``u`` lies in
    ``[-u_max, u_max]``. For any ``x`` jointly Gaussian with ``a``,
    ``Cov[x, u] = Cov[x, a] * sin_gain(mu, S, u_max)`` (column-wise), see :func:`sin_gain`.
    """
    u_max = anp.asarray(u_max) * anp.ones(anp.shape(mu))
    Es, _, Css, _, _ = _trig_second_moments(mu, S)
    M = u_max * Es
    V = Css * anp.outer(u_max, u_max)
    C = S * sin_gain(mu, S, u_max)[None, :]
    return M, V, C


def sin_gain(mu, S, u_max):
    """``E[d u_j / d a_j] = u_max_j exp(-S_jj / 2) cos(mu_j)`` [U] (Stein's lemma factor)."""
    return u_max * anp.exp(-anp.diag(S) / 2) * anp.cos(mu)
