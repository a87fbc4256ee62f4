"""Fast moments of the SE-ARD GP: numpy forward pass + hand-written, vectorised VJP.

:func:`se_moments` has the contract of :func:`pilco_agent.models.gp.maths.se_moments_reference`
(the readable statement, its oracle) and is one autograd primitive
(:func:`pilco_agent.autodiff.fused_primitive`) with a vector-Jacobian product for *every* array
argument (``m``, ``S``, ``X``, ``beta``, ``lengthscales``, ``signal_variance``, ``iK``), so the
GP dynamics model and the RBF policy (whose parameters are ``X``, ``beta``, ``lengthscales``)
both get cheap gradients. On a traced call the forward pass keeps its intermediates
(``Q [P, N, N]`` and a few small arrays) for the VJP, so the backward pass is a handful of
GEMMs over ``Q``; untraced calls keep nothing. First order only (no Hessians through it; the
reference supports those). At the pendulum size (N = 300, D = 4, E = 2) value + gradient take
about 2.4 ms against 17 ms for autograd's trace of the reference
(``benchmarks/bench_gp_moments.py``).

At small ``N`` (the policy's 10-20 bases, a GP on the first trials) the cost is the number of
numpy calls, not their size: the per-``(E, D)`` constants are built once
(:func:`_pair_constants`), the two ``[E + P, D, D]`` stacks of small matrices are inverted by one
call, and sums over output pairs are small matrix products instead of ``np.add.at``.
"""
from __future__ import annotations

from functools import cache
from typing import NamedTuple

import numpy as np

from pilco_agent.autodiff import fused_primitive, is_traced
from pilco_agent.models.gp.maths import output_pairs

__all__ = ["se_backward", "se_forward", "se_moment_kernels", "se_moments"]


class _Pairs(NamedTuple):
    """Constants of ``E`` outputs and ``D`` inputs (read-only arrays)."""

    ia: np.ndarray          # [P] first output of each pair a <= b (output_pairs)
    ib: np.ndarray          # [P] second output
    is_diag: np.ndarray     # [P] bool, a == b
    diag_pos: np.ndarray    # [E] pair index of (a, a)
    scatter: np.ndarray     # [E*E, P] pair values -> symmetric [E, E] (row-major)
    eye: np.ndarray         # [D, D]
    Ta: np.ndarray          # [E, P] 0/1, Ta[e, p] = [ia_p = e]: sum over pairs by first output
    Tb: np.ndarray          # [E, P] the same for ib


@cache
def _pair_constants(E: int, D: int) -> _Pairs:
    ia, ib, is_diag, diag_pos, scatter = output_pairs(E)
    outputs = np.arange(E)[:, None]
    consts = (np.eye(D), (outputs == ia).astype(float), (outputs == ib).astype(float))
    for arr in consts:
        arr.setflags(write=False)
    return _Pairs(ia, ib, is_diag, diag_pos, scatter, *consts)


def _by_output(T, Xp):
    """``sum_p T[e, p] Xp[p]`` for pair-indexed ``Xp [P, ...]`` -> ``[E, ...]`` (one GEMM)."""
    P = Xp.shape[0]
    return (T @ Xp.reshape(P, -1)).reshape((T.shape[0],) + Xp.shape[1:])


def se_forward(m, S, X, beta, ell, sf2, iK, keep=False, roots=None):
    """Numpy forward pass; returns ``(M, V, C, cache)`` (``cache`` only with ``keep``).
    ``roots``: see :func:`se_moments`."""
    E, D = ell.shape
    N = X.shape[0]
    c = _pair_constants(E, D)
    ia, ib, eye = c.ia, c.ib, c.eye
    P = ia.size
    S = 0.5 * (S + S.T)
    inp = X - m
    iL = 1.0 / ell
    iL2 = iL * iL
    # the small matrices of both parts, inverted together: B_a = I + T_a, T_a = iL_a S iL_a
    # ([E]), and I + T_ab, T_ab = D_ab S D_ab ([P], D_ab = diag(dab)); their log-determinants
    # as sums of log1p(eig T), accurate to round-off relative to T itself (slogdet's are only
    # accurate to 1e-16 absolute, which the variance below would amplify)
    dab = np.sqrt(iL2[ia] + iL2[ib])
    dd = dab[:, :, None] * dab[:, None, :]
    Ts = np.concatenate([S * iL[:, :, None] * iL[:, None, :], S * dd])       # [E + P, D, D]
    iBs = np.linalg.inv(Ts + eye)
    logdets = np.log1p(np.linalg.eigvalsh(Ts)).sum(axis=1)
    # mean and input-output covariance
    iB = iBs[:E]
    Psi = iL[:, :, None] * iB * iL[:, None, :]                   # (S + Lambda_a)^-1
    inpPsi = inp @ Psi                                           # [E, N, D]
    q = sf2[:, None] * np.exp(-0.5 * logdets[:E, None] - 0.5 * np.einsum("enf,nf->en", inpPsi, inp))
    bq = beta * q
    M = bq.sum(axis=1)
    r = bq @ inp                                                 # nu^T bq_a, [E, D]
    y = np.einsum("edf,ef->ed", Psi, r)                          # Psi_a r_a
    C = S @ y.T
    # covariance, pairs a <= b: V_ab = sum_ij bq_ai bq_bj (exp(L_ij) - 1) with
    # L_ij = log(Q_ij / (q_ai q_bj)) = c_ab + g_a(nu_i) + g_b(nu_j) + U_ai^T Pm U_bj, the form of
    # beta_a^T Q_ab beta_b - M_a M_b without its cancellation (with a narrow S the two terms
    # are 1e8 times V: the policy-search objective was noisy at 1e-3, session 8). Every part
    # of L is O(S) or O(S^2) and is computed as a product, never as a difference:
    #   Pm = (Lambda_ab^-1 + S^-1)^-1 = D^-1 A D S,        A = (I + T_ab)^-1
    #   g_a(nu) = 1/2 U_a^T K_a U_a,  K_a = -Pm Lambda_b^-1 W_a,  W_a = (Lambda_a^-1 + S^-1)^-1
    #   c_ab = 1/2 (logdet B_a + logdet B_b - logdet(I + T_ab))
    A = iBs[E:]                                                  # (I + D S D)^-1
    Pm = (A * (dab[:, None, :] / dab[:, :, None])) @ S            # R^-1 S
    Pm = 0.5 * (Pm + Pm.transpose(0, 2, 1))
    W = (ell[:, :, None] * iB * iL[:, None, :]) @ S              # (Lambda_a^-1 + S^-1)^-1
    U = inp * iL2[:, None, :]                                    # Lambda_a^-1 nu, [E, N, D]
    Ua, Ub = U[ia], U[ib]
    UaP = Ua @ Pm                                                # [P, N, D]
    UbP = Ub @ Pm
    Ka = -Pm @ (iL2[ib][:, :, None] * W[ia])
    Kb = -Pm @ (iL2[ia][:, :, None] * W[ib])
    ga = 0.5 * np.einsum("pnd,pnd->pn", Ua @ Ka, Ua)
    gb = 0.5 * np.einsum("pnd,pnd->pn", Ub @ Kb, Ub) + 0.5 * (
        logdets[ia] + logdets[ib] - logdets[E:])[:, None]
    # one GEMM for L: [UaP, ga, 1] [Ub, 1, gb]^T (the right factor built transposed and
    # contiguous: OpenBLAS is faster on it than on a transposed view)
    ones = np.ones((P, N, 1))
    left = np.concatenate([UaP, ga[:, :, None], ones], axis=2)
    right_t = np.concatenate([Ub.transpose(0, 2, 1), ones.transpose(0, 2, 1), gb[:, None, :]],
                             axis=1)
    L = left @ right_t                                           # [P, N, N]
    # L <= 700: beyond it q_ai q_bj < exp(-1400) (Cauchy-Schwarz), Q_ij < exp(-700) either way
    if L.max() > 700.0:                                          # a read, cheaper than a clip
        np.minimum(L, 700.0, out=L)
    Qm1 = np.expm1(L, out=L)                                     # exp(L) - 1
    ba, bb = beta[ia], beta[ib]
    vals = np.einsum("pn,pn->p", bq[ia], (Qm1 @ bq[ib][:, :, None])[:, :, 0])
    if iK is not None:
        # the model variance alpha^2 - tr(iK_a Q_aa), Q_aa = q q^T o exp(L), split as
        # alpha^2 - q^T iK q - sum(iK o q q^T o (exp(L) - 1)): the first part (the cancelling
        # one: iK's entries reach 1e6) from the roots of iK when given, the second part is
        # O(S) small. Directly, tr(iK Q) carried 1e-6 relative noise into the state covariance
        # of a pendulum rollout, the largest round-off left there (session 9).
        for e, p in enumerate(c.diag_pos):
            qe = q[e]
            if roots is not None:
                plus, minus = roots
                qiKq = np.sum(np.square(plus[e] @ qe))
                if minus is not None:
                    qiKq -= np.sum(np.square(minus[e] @ qe))
            else:
                qiKq = qe @ (iK[e] @ qe)
            rest = qe @ ((iK[e] * Qm1[p]) @ qe)
            vals[p] += sf2[e] - qiKq - rest
    if not keep:
        return M, (c.scatter @ vals).reshape(E, E), C, None
    Q = Qm1                                                      # Q_ab = (exp(L) + 1) q_a q_b^T
    Q += 1.0
    Q *= q[ia][:, :, None]
    Q *= q[ib][:, None, :]
    Qbb = (Q @ bb[:, :, None])[:, :, 0]                          # Q_ab beta_b, [P, N]
    V = (c.scatter @ vals).reshape(E, E)
    cache = {"S": S, "inp": inp, "iL": iL, "iL2": iL2, "Psi": Psi, "inpPsi": inpPsi, "q": q,
             "bq": bq, "r": r, "y": y, "dab": dab, "dd": dd, "A": A, "Pm": Pm, "U": U,
             "Ua": Ua, "Ub": Ub, "UaP": UaP, "UbP": UbP, "Q": Q, "ba": ba, "bb": bb,
             "Qbb": Qbb, "M": M}
    return M, V, C, cache


def se_backward(c, gM, gV, gC, m, S, X, beta, ell, sf2, iK, want_iK=True, want_beta=True):
    """VJP of ``(M, V, C)`` w.r.t. ``(m, S, X, beta, ell, sf2, iK)`` given the forward cache.

    Every ``[P, N, N]`` operation is a GEMM/GEMV on the cached ``Q`` (``H = W o Q`` with
    ``W = g beta_a beta_b^T - [a = b] g iK_a`` is never formed).
    """
    E, D = ell.shape
    k = _pair_constants(E, D)
    diag_pos = k.diag_pos
    inp, iL, iL2, Psi, q, bq, M = c["inp"], c["iL"], c["iL2"], c["Psi"], c["q"], c["bq"], c["M"]
    Q, U, Qbb = c["Q"], c["U"], c["Qbb"]
    Ua, Ub, UaP, UbP, Pm, ba, bb = c["Ua"], c["Ub"], c["UaP"], c["UbP"], c["Pm"], c["ba"], c["bb"]
    iKbar = None

    # ---- covariance part: pair weights g_p (V is symmetric, pair (a, b) feeds V_ab and V_ba)
    gV = np.asarray(gV)
    gp = gV.ravel() @ k.scatter                                  # [P]: gV_ab + [a != b] gV_ba
    gM = gM - (gV + gV.T) @ M
    # H = W o Q: row sums rs, column sums cs, H Ub and H^T UaP (two GEMMs over Q), each as
    # (thin^T @ Q or Q^T)^T: OpenBLAS runs these about 1.5-3x faster than Q @ thin
    QbUb = ((bb[:, None, :] * Ub.transpose(0, 2, 1)) @ Q.transpose(0, 2, 1)).transpose(0, 2, 1)
    QtaUaP = (np.concatenate([ba[:, None, :] * UaP.transpose(0, 2, 1), ba[:, None, :]], axis=1)
              @ Q).transpose(0, 2, 1)                            # [P, N, D + 1]
    Qta = QtaUaP[:, :, D]                                        # Q_ab^T beta_a, [P, N]
    gQbb, gQta = gp[:, None] * Qbb, gp[:, None] * Qta
    rs = ba * gQbb
    cs = bb * gQta
    HUb = (gp[:, None, None] * ba[:, :, None]) * QbUb
    HtUaP = (gp[:, None, None] * bb[:, :, None]) * QtaUaP[:, :, :D]
    sf2bar = 0.0
    if iK is not None:
        gd = gp[diag_pos]
        sf2bar = gd
        iKQ = np.empty_like(iK)                                  # [E, N, N], symmetric
        for e, p in enumerate(diag_pos):
            np.multiply(iK[e], Q[p], out=iKQ[e])
        # Ua = Ub = U_a on the diagonal
        thin_t = np.concatenate([U.transpose(0, 2, 1), UaP[diag_pos].transpose(0, 2, 1),
                                 np.ones((E, 1, inp.shape[0]))], axis=1)
        prod = (thin_t @ iKQ).transpose(0, 2, 1)                 # iKQ @ [U, UaP, 1]
        rsd = gd[:, None] * prod[:, :, 2 * D]                    # iKQ symmetric: rows = columns
        rs[diag_pos] -= rsd
        cs[diag_pos] -= rsd
        HUb[diag_pos] -= gd[:, None, None] * prod[:, :, :D]
        HtUaP[diag_pos] -= gd[:, None, None] * prod[:, :, D:2 * D]
        if want_iK:
            iKbar = -gd[:, None, None] * Q[diag_pos]
    ldbar = -0.5 * rs.sum(axis=1)                                # d/d logdet(I + D S D)
    Pbar = (Ua.transpose(0, 2, 1) @ (0.5 * rs[:, :, None] * Ua + HUb)
            + (0.5 * cs[:, :, None] * Ub).transpose(0, 2, 1) @ Ub)
    Pbar = 0.5 * (Pbar + Pbar.transpose(0, 2, 1))
    Ubar = (_by_output(k.Ta, rs[:, :, None] * UaP + HUb @ Pm)
            + _by_output(k.Tb, cs[:, :, None] * UbP + HtUaP))   # [E, N, D]
    logkbar = k.Ta @ rs + k.Tb @ cs                              # [E, N]
    # U = nu * iL^2, logk = log sf2 - 1/2 sum nu^2 iL^2
    inpbar = np.einsum("end,ed->nd", Ubar, iL2) - inp * (logkbar.T @ iL2)
    sf2bar = sf2bar + logkbar.sum(axis=1) / sf2
    # Pm = (Lambda_ab + S^-1)^-1 and logdet(I + D S D), D = diag(dab)
    dab, A = c["dab"], c["A"]
    F = dab[:, :, None] * A / dab[:, None, :]                    # D A D^-1 = R^-T
    Sbar = (F @ Pbar @ F.transpose(0, 2, 1) + ldbar[:, None, None] * (c["dd"] * A)).sum(axis=0)
    PPP = Pm @ Pbar @ Pm
    lambar = -np.diagonal(PPP, axis1=1, axis2=2) + ldbar[:, None] * np.diagonal(Pm, axis1=1,
                                                                                axis2=2)
    # d/d iL: from U and logk, and from lam_ab = iL_a^2 + iL_b^2 (lambar [P, D])
    iLbar3 = (logkbar @ (inp * inp) - 2.0 * np.einsum("end,nd->ed", Ubar, inp)
              - 2.0 * ((k.Ta + k.Tb) @ lambar))                  # d/d ell = iL^3 * this

    # ---- mean and input-output covariance
    Sbar += gC @ c["y"]
    ybar = (S @ gC).T                                            # [E, D]  (ybar_a = S gC_a)
    Psibar = ybar[:, :, None] * c["r"][:, None, :]               # from y_a = Psi_a r_a
    rbar = (Psi @ ybar[:, :, None])[:, :, 0]                     # Psi sym
    inpbar += bq.T @ rbar
    bqbar = rbar @ inp.T + gM[:, None]                           # [E, N]
    betabar = None
    if want_beta:
        betabar = k.Ta @ gQbb + k.Tb @ gQta + bqbar * q
    h = bqbar * bq                                               # d/d log q
    hs = h.sum(axis=1)
    sf2bar = sf2bar + hs / sf2
    ldBbar = -0.5 * hs
    Psibar -= 0.5 * ((inp.T * h[:, None, :]) @ inp)
    inpbar -= np.einsum("en,end->nd", h, c["inpPsi"])
    Psibar = 0.5 * (Psibar + Psibar.transpose(0, 2, 1))
    G = Psi @ Psibar @ Psi
    Sbar += (ldBbar[:, None, None] * Psi - G).sum(axis=0)
    Lbar = (-np.diagonal(G, axis1=1, axis2=2)
            + ldBbar[:, None] * (np.diagonal(Psi, axis1=1, axis2=2) - iL2))
    ellbar = iL2 * iL * iLbar3 + 2.0 * ell * Lbar

    Sbar = 0.5 * (Sbar + Sbar.T)
    mbar = -inpbar.sum(axis=0)
    return mbar, Sbar, inpbar, betabar, ellbar, sf2bar, iKbar


def _se_kernel(m, S, X, beta, ell, sf2, iK, roots, keep):
    M, V, C, cache = se_forward(m, S, X, beta, ell, sf2, iK, keep=keep, roots=roots)
    return (M, V, C), cache


def _se_reverse(cache, args, argnums, g):
    return se_backward(cache, *g, *args[:7], want_iK=6 in argnums, want_beta=3 in argnums)


def _se_shapes(m, S, X, beta, ell, sf2, iK, roots):
    E, D = np.shape(ell)
    return (E,), (E, E), (D, E)


_se_moments = fused_primitive(_se_kernel, _se_reverse, _se_shapes)


def se_moments(m, S, X, beta, lengthscales, signal_variance, iK=None, roots=None):
    """Moments of ``f(x) = [sum_i beta[a, i] k_a(X_i, x)]_a`` (+ GP posterior uncertainty),
    ``x ~ N(m, S)``.

    ``m [D]``, ``S [D, D]`` (symmetric PSD, may be singular), ``X [N, D]`` (inputs shared by all
    outputs), ``beta [E, N]``, ``lengthscales [E, D]`` (ARD, *not* squared),
    ``signal_variance [E]`` (``alpha^2``), ``iK [E, N, N] = (K_a + s2_a I)^-1`` or ``None``;
    ``k_a(x, x') = alpha_a^2 exp(-1/2 sum_d (x_d - x'_d)^2 / ell_ad^2)``.

    Returns ``M [E]``, ``V [E, E]``, ``C [D, E] = Cov[x, f(x)]`` (the covariance itself).

    With ``iK=None``: moments of the deterministic mean function only (no model-variance term),
    as used by the RBF policy. With ``iK``: exact GP predictive moments (thesis eqs. 2.16-2.32,
    PILCO ``gp0``) of the latent ``f`` (no observation noise): ``V_aa`` gains
    ``alpha_a^2 - tr(iK_a Q_aa)``. ``roots = (F_plus [E, N, N], F_minus [E, N, N] or None)``
    with ``iK_a = F_plus_a^T F_plus_a - F_minus_a^T F_minus_a`` (e.g. ``L^-1`` of the
    Cholesky factor; not differentiated): the part of that term that cancels is computed from
    them (round-off relative to ``alpha^2``, not to ``iK``'s entries).

    An ``autograd`` primitive with an analytic VJP for every argument (``iK`` included); ``S`` is
    symmetrised first, so its gradient is symmetric. Untraced calls run the plain numpy forward.
    No input validation (hot path): callers validate at their public boundary.
    """
    args = (m, S, X, beta, lengthscales, signal_variance, iK)
    if not is_traced(*args):
        args = tuple(None if a is None else np.asarray(a, float) for a in args)
    return _se_moments(*args, roots)


se_moments.fused = _se_moments          # the primitive itself (tests look at its cache slot)


def se_moment_kernels(X, beta, ell, sf2, iK, roots=None):
    """The rollout engine's numpy kernels of ``(m, S) -> se_moments(m, S, X, beta, ell, sf2,
    iK)`` with the other arguments fixed (a fitted model's arrays): ``(forward, backward)``,
    ``forward(m [D], S [D, D], keep) -> (M [E], V [E, E], C [D, E], cache)`` and
    ``backward(cache, gM, gV, gC) -> [gm, gS]``, the same :func:`se_forward`/:func:`se_backward`
    the primitive runs, without an autograd trace per call and without input checks."""
    def forward(m, S, keep):
        M, V, C, cache = se_forward(m, S, X, beta, ell, sf2, iK, keep=keep, roots=roots)
        return M, V, C, (cache, m, S)

    def backward(cache, gM, gV, gC):
        c, m, S = cache
        g = se_backward(c, gM, gV, gC, m, S, X, beta, ell, sf2, iK, want_iK=False,
                        want_beta=False)
        return [g[0], g[1]]

    return forward, backward
