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
"""
from __future__ import annotations

import numpy as np

from pilco_agent.autodiff import fused_primitive, is_traced
from pilco_agent.models.gp.maths import output_pairs

__all__ = ["se_backward", "se_forward", "se_moments"]


def se_forward(m, S, X, beta, ell, sf2, iK, keep=False):
    """Numpy forward pass; returns ``(M, V, C, cache)`` (``cache`` only with ``keep``)."""
    E, D = ell.shape
    N = X.shape[0]
    ia, ib, _, diag_pos, scatter = output_pairs(E)
    eye = np.eye(D)
    S = 0.5 * (S + S.T)
    inp = X - m
    iL = 1.0 / ell
    # mean and input-output covariance
    B = S[None] * iL[:, :, None] * iL[:, None, :] + eye
    Psi = iL[:, :, None] * np.linalg.inv(B) * iL[:, None, :]    # (S + Lambda_a)^-1
    logdetB = np.linalg.slogdet(B)[1]
    inpPsi = inp @ Psi                                           # [E, N, D]
    q = sf2[:, None] * np.exp(-0.5 * logdetB[:, None] - 0.5 * np.einsum("enf,nf->en", inpPsi, inp))
    bq = beta * q
    M = bq.sum(axis=1)
    r = bq @ inp                                                 # nu^T bq_a, [E, D]
    y = np.einsum("edf,ef->ed", Psi, r)                          # Psi_a r_a
    C = S @ y.T
    # covariance, pairs a <= b
    dab = np.sqrt(iL[ia] ** 2 + iL[ib] ** 2)
    dd = dab[:, :, None] * dab[:, None, :]
    Ssym = S[None] * dd + eye                                    # I + D S D
    A = np.linalg.inv(Ssym)
    Pm = (eye - A) / dd                                          # R^-1 S
    logdetR = np.linalg.slogdet(Ssym)[1]
    U = inp[None] * iL[:, None, :] ** 2                          # Lambda_a^-1 nu, [E, N, D]
    logk = np.log(sf2)[:, None] - 0.5 * np.einsum("end,nd->en", U, inp)
    Ua, Ub = U[ia], U[ib]
    UaP = Ua @ Pm                                                # [P, N, D]
    UbP = Ub @ Pm
    ha = logk[ia] + 0.5 * np.einsum("pnd,pnd->pn", UaP, Ua) - 0.5 * logdetR[:, None]
    hb = logk[ib] + 0.5 * np.einsum("pnd,pnd->pn", UbP, Ub)
    # one GEMM for the whole exponent: [UaP, ha, 1] [Ub, 1, hb]^T (the right factor built
    # transposed and contiguous: OpenBLAS is faster on it than on a transposed view)
    left = np.concatenate([UaP, ha[:, :, None], np.ones((ia.size, N, 1))], axis=2)
    right_t = np.concatenate([Ub.transpose(0, 2, 1), np.ones((ia.size, 1, N)), hb[:, None, :]],
                             axis=1)
    Q = left @ right_t
    np.exp(Q, out=Q)                                             # [P, N, N]
    Qbb = (Q @ beta[ib][:, :, None])[:, :, 0]                    # Q_ab beta_b, [P, N]
    vals = np.einsum("pn,pn->p", beta[ia], Qbb) - M[ia] * M[ib]
    if iK is not None:
        # tr(iK_a Q_aa) as one dot product per output (no copy of Q's diagonal pairs)
        vals[diag_pos] += sf2 - np.array([np.dot(iK[e].ravel(), Q[p].ravel())
                                          for e, p in enumerate(diag_pos)])
    V = (scatter @ vals).reshape(E, E)
    if not keep:
        return M, V, C, None
    cache = {"S": S, "inp": inp, "iL": iL, "Psi": Psi, "inpPsi": inpPsi, "q": q, "bq": bq,
             "r": r, "y": y, "dab": dab, "dd": dd, "A": A, "Pm": Pm, "U": U, "UaP": UaP,
             "UbP": UbP, "Q": Q, "Qbb": Qbb, "M": M}
    return M, V, C, cache


def se_backward(c, gM, gV, gC, m, S, X, beta, ell, sf2, iK, want_iK=True, want_beta=True):
    """VJP of ``(M, V, C)`` w.r.t. ``(m, S, X, beta, ell, sf2, iK)`` given the forward cache.

    Every ``[P, N, N]`` operation is a GEMM/GEMV on the cached ``Q`` (``H = W o Q`` with
    ``W = g beta_a beta_b^T - [a = b] g iK_a`` is never formed).
    """
    E, D = ell.shape
    ia, ib, is_diag, diag_pos, _ = output_pairs(E)
    inp, iL, Psi, q, bq, M = c["inp"], c["iL"], c["Psi"], c["q"], c["bq"], c["M"]
    Q, U, Qbb = c["Q"], c["U"], c["Qbb"]
    Sbar = np.zeros((D, D))
    inpbar = np.zeros_like(inp)
    ellbar = np.zeros_like(ell)
    sf2bar = np.zeros_like(sf2)
    betabar = np.zeros_like(beta)
    iKbar = None

    # ---- covariance part: pair weights g_p (V is symmetric, pair (a, b) feeds V_ab and V_ba)
    gV = np.asarray(gV)
    gp = gV[ia, ib] + np.where(is_diag, 0.0, gV[ib, ia])        # [P]
    gM = gM - (gV + gV.T) @ M
    ba, bb = beta[ia], beta[ib]
    Ua, Ub, UaP, UbP, Pm = U[ia], U[ib], c["UaP"], c["UbP"], c["Pm"]
    # H = W o Q: row sums rs, column sums cs, H Ub and H^T UaP (two GEMMs over Q), each as
    # (thin^T @ Q or Q^T)^T: OpenBLAS runs these about 1.5-3x faster than Q @ thin
    QbUb = ((bb[:, None, :] * Ub.transpose(0, 2, 1)) @ Q.transpose(0, 2, 1)).transpose(0, 2, 1)
    QtaUaP = (np.concatenate([ba[:, None, :] * UaP.transpose(0, 2, 1), ba[:, None, :]], axis=1)
              @ Q).transpose(0, 2, 1)                            # [P, N, D + 1]
    Qta = QtaUaP[:, :, D]                                        # Q_ab^T beta_a, [P, N]
    if want_beta:
        np.add.at(betabar, ia, gp[:, None] * Qbb)
        np.add.at(betabar, ib, gp[:, None] * Qta)
    rs = gp[:, None] * ba * Qbb
    cs = gp[:, None] * bb * Qta
    HUb = (gp[:, None, None] * ba[:, :, None]) * QbUb
    HtUaP = (gp[:, None, None] * bb[:, :, None]) * QtaUaP[:, :, :D]
    if iK is not None:
        gd = gp[diag_pos]
        sf2bar += gd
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
    Pbar = (0.5 * np.einsum("pn,pnd,pnf->pdf", rs, Ua, Ua)
            + 0.5 * np.einsum("pn,pnd,pnf->pdf", cs, Ub, Ub)
            + Ua.transpose(0, 2, 1) @ HUb)
    Pbar = 0.5 * (Pbar + Pbar.transpose(0, 2, 1))
    Ubar = np.zeros_like(U)
    np.add.at(Ubar, ia, rs[:, :, None] * UaP + HUb @ Pm)
    np.add.at(Ubar, ib, cs[:, :, None] * UbP + HtUaP)
    logkbar = np.zeros((E, inp.shape[0]))
    np.add.at(logkbar, ia, rs)
    np.add.at(logkbar, ib, cs)
    # U = nu * iL^2, logk = log sf2 - 1/2 sum nu^2 iL^2
    iL2 = iL ** 2
    inpbar += np.einsum("end,ed->nd", Ubar, iL2)
    ellbar += -2.0 * iL ** 3 * np.einsum("end,nd->ed", Ubar, inp)
    sf2bar += logkbar.sum(axis=1) / sf2
    inpbar -= np.einsum("en,end->nd", logkbar, U)
    ellbar += iL ** 3 * (logkbar @ (inp ** 2))
    # Pm = (Lambda_ab + S^-1)^-1 and logdet(I + D S D), D = diag(dab)
    dab, A = c["dab"], c["A"]
    F = dab[:, :, None] * A / dab[:, None, :]                    # D A D^-1 = R^-T
    Sbar += np.einsum("pde,pef,pgf->dg", F, Pbar, F)
    Sbar += np.einsum("p,pde->de", ldbar, c["dd"] * A)
    PPP = Pm @ Pbar @ Pm
    lambar = -np.einsum("pdd->pd", PPP) + ldbar[:, None] * np.einsum("pdd->pd", Pm)  # [P, D]
    np.add.at(ellbar, ia, -2.0 * lambar * iL[ia] ** 3)
    np.add.at(ellbar, ib, -2.0 * lambar * iL[ib] ** 3)

    # ---- mean and input-output covariance
    Sw = S @ gC                                                  # [D, E]  (ybar_a = S gC_a)
    Sbar += gC @ c["y"]
    ybar = Sw.T                                                  # [E, D]
    Psibar = ybar[:, :, None] * c["r"][:, None, :]               # from y_a = Psi_a r_a
    rbar = np.einsum("edf,ed->ef", Psi, ybar)                    # Psi sym
    inpbar += bq.T @ rbar
    bqbar = rbar @ inp.T + gM[:, None]                           # [E, N]
    if want_beta:
        betabar += bqbar * q
    h = bqbar * bq                                               # d/d log q
    sf2bar += h.sum(axis=1) / sf2
    ldBbar = -0.5 * h.sum(axis=1)
    Psibar -= 0.5 * np.einsum("en,nd,nf->edf", h, inp, inp)
    inpbar -= np.einsum("en,end->nd", h, c["inpPsi"])
    Psibar = 0.5 * (Psibar + Psibar.transpose(0, 2, 1))
    G = Psi @ Psibar @ Psi
    Sbar -= G.sum(axis=0)
    Sbar += np.einsum("e,edf->df", ldBbar, Psi)
    Lbar = -np.einsum("edd->ed", G) + ldBbar[:, None] * (np.einsum("edd->ed", Psi) - iL2)
    ellbar += 2.0 * ell * Lbar

    Sbar = 0.5 * (Sbar + Sbar.T)
    mbar = -inpbar.sum(axis=0)
    return mbar, Sbar, inpbar, betabar, ellbar, sf2bar, iKbar


def _se_kernel(m, S, X, beta, ell, sf2, iK, keep):
    M, V, C, cache = se_forward(m, S, X, beta, ell, sf2, iK, keep=keep)
    return (M, V, C), cache


def _se_reverse(cache, args, argnums, g):
    return se_backward(cache, *g, *args, want_iK=6 in argnums, want_beta=3 in argnums)


def _se_shapes(m, S, X, beta, ell, sf2, iK):
    E, D = np.shape(ell)
    return (E,), (E, E), (D, E)


_se_moments = fused_primitive(_se_kernel, _se_reverse, _se_shapes)


def se_moments(m, S, X, beta, lengthscales, signal_variance, iK=None):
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
    ``alpha_a^2 - tr(iK_a Q_aa)``.

    An ``autograd`` primitive with an analytic VJP for every argument (``iK`` included); ``S`` is
    symmetrised first, so its gradient is symmetric. Untraced calls run the plain numpy forward.
    No input validation (hot path): callers validate at their public boundary.
    """
    args = (m, S, X, beta, lengthscales, signal_variance, iK)
    if not is_traced(*args):
        args = tuple(None if a is None else np.asarray(a, float) for a in args)
    return _se_moments(*args)


se_moments.fused = _se_moments          # the primitive itself (tests look at its cache slot)
