"""Numpy kernels of the sparse GP: the predictive weights and the training objective with its
hand-written gradient. The plain ``autograd.numpy`` statements of the same maths are in
:mod:`pilco_agent.models.sparse_gp.maths` (the oracle of ``tests/test_sparse_gp.py``).

Notation, per output (``M`` pseudo-inputs ``Xu [M, D]`` shared by all outputs, ``N`` data):
``Kmm = k(Xu, Xu) + jitter * sf2 * I``, ``Kmn = k(Xu, X)``, ``Lm = chol(Kmm)``,
``V = Lm^-1 Kmn [M, N]``, ``q = diag(Knm Kmm^-1 Kmn) = sum(V^2, 0) [N]`` and

* FITC: ``lam = sn2 + max(sf2 - q, 0)`` (the exact prior variance on the diagonal);
* VFE (Titsias): ``lam = sn2`` and the bound's trace term ``sum(sf2 - q) / (2 sn2)``.

``A = I + V diag(1/lam) V^T = Lm^-1 Sigma Lm^-T`` with ``Sigma = Kmm + Kmn Lambda^-1 Knm``,
``La = chol(A)``. Predictive weights ``beta = Sigma^-1 Kmn Lambda^-1 y = Lm^-T La^-T La^-1 V
Lambda^-1 y`` and the matrix in place of ``K^-1``, ``W = Kmm^-1 - Sigma^-1 = Lm^-T (I - A^-1)
Lm^-1``: the latent predictive mean is ``k(x, Xu) beta``, the variance ``sf2 - k(x, Xu) W
k(Xu, x)``. Everything costs ``O(N M^2)``; no ``N x N`` matrix is formed.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg

from pilco_agent.linalg import FactorizationError, robust_cholesky

LOG2PI = np.log(2.0 * np.pi)
METHODS = ("fitc", "vfe")


def se_kernel(A, B, ell, sf2):
    """``sf2 exp(-1/2 |(a - b) / ell|^2)`` for rows of ``A [n, D]``, ``B [k, D]`` -> ``[n, k]``."""
    Za, Zb = A / ell, B / ell
    d2 = np.sum(Za ** 2, 1)[:, None] + np.sum(Zb ** 2, 1)[None, :] - 2.0 * Za @ Zb.T
    return sf2 * np.exp(-0.5 * np.maximum(d2, 0.0))


def _tri(L, B, trans=False):
    return scipy.linalg.solve_triangular(L, B, lower=True, trans=1 if trans else 0,
                                         check_finite=False)


def factorise(X, y, Xu, ell, sf2, sn2, method, jitter):
    """The per-output factorisation: a dict with ``Lm, La [M, M]``, ``V, B = La^-1 V [M, N]``,
    ``lam, q [N]``, ``w = La^-1 V lam^-1 y [M]``, ``beta [M]``, ``n_jitter``.

    Raises :class:`~pilco_agent.linalg.FactorizationError` if ``Kmm`` or ``A`` cannot be
    factorised even with the robust Cholesky's jitter.
    """
    M = Xu.shape[0]
    Kmm = se_kernel(Xu, Xu, ell, sf2) + jitter * sf2 * np.eye(M)
    Lm, _, n1 = robust_cholesky(Kmm, what="sparse GP pseudo-input kernel matrix")
    Kmn = se_kernel(Xu, X, ell, sf2)
    V = _tri(Lm, Kmn)
    q = np.einsum("mn,mn->n", V, V)
    if method == "fitc":
        lam = sn2 + np.maximum(sf2 - q, 0.0)
    else:
        lam = np.full(X.shape[0], float(sn2))
    Vl = V / lam
    A = Vl @ V.T
    A[np.diag_indices(M)] += 1.0
    La, _, n2 = robust_cholesky(A, what="sparse GP matrix I + V Lambda^-1 V^T")
    w = _tri(La, Vl @ y)
    beta = _tri(Lm, _tri(La, w, trans=True), trans=True)
    return {"Kmm": Kmm, "Kmn": Kmn, "Lm": Lm, "La": La, "V": V, "q": q, "lam": lam, "w": w,
            "beta": beta, "n_jitter": n1 + n2}


def predictive_matrices(Lm, La):
    """``W = Kmm^-1 - Sigma^-1 = Lm^-T (I - A^-1) Lm^-1 [M, M]`` (symmetrised) and its roots
    ``(Lm^-1, La^-1 Lm^-1)``: ``W = F_plus^T F_plus - F_minus^T F_minus``."""
    M = Lm.shape[0]
    iLm = _tri(Lm, np.eye(M))
    iLa_iLm = _tri(La, iLm)
    W = iLm.T @ iLm - iLa_iLm.T @ iLa_iLm
    return 0.5 * (W + W.T), iLm, iLa_iLm


def sparse_state(X, Y, Xu, ell, sf2, sn2, method, jitter):
    """Prediction state for all outputs: ``(beta [E, M], W [E, M, M], Lm [E, M, M],
    La [E, M, M], n_jitter, roots)``, ``roots = (F_plus, F_minus)`` (``[E, M, M]`` each) of
    ``W`` (:func:`predictive_matrices`). ``ell [E, D]``, ``sf2, sn2 [E]``."""
    E = Y.shape[1]
    M = Xu.shape[0]
    beta = np.empty((E, M))
    W = np.empty((E, M, M))
    Lm = np.empty((E, M, M))
    La = np.empty((E, M, M))
    plus = np.empty((E, M, M))
    minus = np.empty((E, M, M))
    n_jitter = 0
    for a in range(E):                                  # E factorisations, once per fit
        f = factorise(X, Y[:, a], Xu, ell[a], sf2[a], sn2[a], method, jitter)
        beta[a], Lm[a], La[a] = f["beta"], f["Lm"], f["La"]
        W[a], plus[a], minus[a] = predictive_matrices(f["Lm"], f["La"])
        n_jitter += f["n_jitter"]
    return beta, W, Lm, La, n_jitter, (plus, minus)


def predict_point(Xs, Xu, beta, Lm, La, ell, sf2):
    """Latent predictive ``(mean [n, E], var [n, E])`` at ``Xs [n, D]``; the variance in the
    stable form ``sf2 - |Lm^-1 k|^2 + |La^-1 Lm^-1 k|^2`` (clipped at 0)."""
    E = beta.shape[0]
    mean = np.empty((Xs.shape[0], E))
    var = np.empty((Xs.shape[0], E))
    for a in range(E):
        Ks = se_kernel(Xu, Xs, ell[a], sf2[a])          # [M, n]
        mean[:, a] = Ks.T @ beta[a]
        v = _tri(Lm[a], Ks)
        b = _tri(La[a], v)
        var[:, a] = np.maximum(sf2[a] - np.sum(v ** 2, 0) + np.sum(b ** 2, 0), 0.0)
    return mean, var


def nlml_and_grad(Xu, theta, X, y, method, jitter, floor):
    """Negative log marginal likelihood (FITC) or negative bound (VFE) of one output and its
    gradient: ``(value, dXu [M, D], dtheta [D + 2], n_jitter)`` with
    ``theta = [log ell (D), log sf, log sn]``, noise variance ``sn^2 + floor``.

    Reverse mode by hand (derivation in the module docstring's notation): with
    ``K = Qnn + Lambda``, ``alpha = K^-1 y = (y - Knm beta) / lam`` and
    ``g = 1/2 diag(K^-1 - alpha alpha^T)``, ``d/dKmn = Lm^-T (La^-T B / lam - 2 V h) -
    beta alpha^T`` and ``d/dKmm = Lm^-T (-1/2 (I - A^-1) + V h V^T) Lm^-1 + 1/2 beta beta^T``,
    where ``h = dvalue/d(-q)``: ``g`` where FITC's diagonal correction is active, ``1/(2 sn2)``
    for VFE's trace term.
    """
    N, D = X.shape
    M = Xu.shape[0]
    ell = np.exp(theta[:D])
    sf2 = np.exp(2.0 * theta[D])
    sn2_free = np.exp(2.0 * theta[D + 1])
    sn2 = sn2_free + floor
    f = factorise(X, y, Xu, ell, sf2, sn2, method, jitter)
    Lm, La, V, q, lam, w, beta = f["Lm"], f["La"], f["V"], f["q"], f["lam"], f["w"], f["beta"]
    value = (0.5 * (y @ (y / lam) - w @ w) + 0.5 * np.sum(np.log(lam))
             + np.sum(np.log(np.diag(La))) + 0.5 * N * LOG2PI)
    if method == "vfe":
        trace = 0.5 * np.sum(sf2 - q) / sn2
        value += trace
    # ---- reverse mode
    B = _tri(La, V)                                              # La^-1 V, [M, N]
    alpha = (y - V.T @ _tri(La, w, trans=True)) / lam            # K^-1 y
    g = 0.5 * (1.0 / lam - np.einsum("mn,mn->n", B, B) / lam ** 2 - alpha ** 2)   # dvalue/dlam
    if method == "fitc":
        h = np.where(sf2 - q > 0.0, g, 0.0)
        dsf2 = h.sum()
        dsn2 = g.sum()
    else:
        h = np.full(N, 0.5 / sn2)
        dsf2 = 0.5 * N / sn2
        dsn2 = g.sum() - trace / sn2
    GK = _tri(Lm, _tri(La, B, trans=True) / lam - 2.0 * V * h, trans=True) - np.outer(beta, alpha)
    iLa = _tri(La, np.eye(M))
    inner = -0.5 * (np.eye(M) - iLa.T @ iLa) + (V * h) @ V.T
    GKmm = _tri(Lm, _tri(Lm, inner, trans=True).T, trans=True) + 0.5 * np.outer(beta, beta)
    GKmm = 0.5 * (GKmm + GKmm.T)
    # ---- through the kernels: Kmn = k(Xu, X), Kmm = k(Xu, Xu) + jitter sf2 I
    iell2 = 1.0 / ell ** 2
    G = GK * f["Kmn"]                                            # [M, N]
    rs, cs = G.sum(1), G.sum(0)
    GX = G @ X                                                   # [M, D]
    Kmm0 = f["Kmm"] - jitter * sf2 * np.eye(M)
    H = GKmm * Kmm0
    rh = H.sum(1)
    HXu = H @ Xu
    dXu = -iell2 * (Xu * rs[:, None] - GX) - 2.0 * iell2 * (Xu * rh[:, None] - HXu)
    dlogell = iell2 * (rs @ Xu ** 2 + cs @ X ** 2 - 2.0 * np.sum(Xu * GX, 0)
                       + 2.0 * rh @ Xu ** 2 - 2.0 * np.sum(Xu * HXu, 0))
    dsf2_total = dsf2 + (G.sum() + H.sum()) / sf2 + jitter * np.trace(GKmm)
    dtheta = np.concatenate([dlogell, [2.0 * sf2 * dsf2_total, 2.0 * sn2_free * dsn2]])
    return float(value), dXu, dtheta, f["n_jitter"]


def sparse_objective(params, X, Y, M, method, jitter, floors, penalty=None):
    """The joint objective over the flat vector ``params = [Xu (M*D), theta_1 .. theta_E]``:
    ``sum_a nlml_a (+ penalty(theta_a))`` and its gradient. ``floors [E]`` noise floors;
    ``penalty(theta) -> (value, grad)`` or ``None``. Returns ``(value, grad, n_jitter)``;
    raises :class:`~pilco_agent.linalg.FactorizationError` on a non-factorisable point."""
    D = X.shape[1]
    E = Y.shape[1]
    Xu = params[:M * D].reshape(M, D)
    thetas = params[M * D:].reshape(E, D + 2)
    value, dXu, dth, n_jit = 0.0, np.zeros((M, D)), np.zeros((E, D + 2)), 0
    for a in range(E):
        v, gx, gt, n = nlml_and_grad(Xu, thetas[a], X, Y[:, a], method, jitter, floors[a])
        if penalty is not None:
            pv, pg = penalty(thetas[a])
            v, gt = v + pv, gt + pg
        value += v
        dXu += gx
        dth[a] = gt
        n_jit += n
    return value, np.concatenate([dXu.ravel(), dth.ravel()]), n_jit


__all__ = [
    "METHODS",
    "FactorizationError",
    "factorise",
    "nlml_and_grad",
    "predict_point",
    "predictive_matrices",
    "se_kernel",
    "sparse_objective",
    "sparse_state",
]
