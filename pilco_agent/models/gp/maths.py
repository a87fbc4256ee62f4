"""The maths of the SE-ARD GP dynamics model, written plainly (the oracle).

* :func:`se_moments_reference` -- for ``x ~ N(m, S)`` the exact mean, covariance and
  input-output covariance of ``f(x) = [sum_i beta[a, i] k_a(X_i, x)]_a`` (plus, when ``iK`` is
  given, the GP's posterior uncertainty), in ``autograd.numpy``. It is the readable statement
  of the formulas and the oracle of the fast primitive
  :func:`pilco_agent.models.gp.fast.se_moments` (same contract); the tests check both against
  Monte Carlo (``tests/test_gp.py``).
* :func:`se_kernel`, :func:`nlml_and_grad`, :func:`hypcurb_penalty`, :func:`target_scale` --
  the kernel, the negative log marginal likelihood with its analytic gradient, PILCO's
  ``hypCurb`` hyper-prior and the target scale of the noise floor, used by
  :class:`~pilco_agent.models.gp.GPModel`'s type-II maximum likelihood fit (numpy).

Formulas (thesis eqs. 2.16-2.32 with two corrections of the printed text, both confirmed by
Monte Carlo in ``tests/test_gp.py::test_monte_carlo_check_rejects_the_printed_typos``). With
``Lambda_a = diag(ell_a^2)``, ``nu_i = X_i - m``:

* ``q_ai = alpha_a^2 det(S Lambda_a^-1 + I)^(-1/2) exp(-1/2 nu_i^T (S + Lambda_a)^-1 nu_i)``,
  ``M_a = beta_a^T q_a``;
* ``C[:, a] = Cov[x, f_a] = S (S + Lambda_a)^-1 sum_i beta_ai q_ai nu_i`` (the covariance itself);
* ``Q_ab[i, j] = k_a(X_i, m) k_b(X_j, m) det(R)^(-1/2) exp(1/2 z_ij^T R^-1 S z_ij)`` with
  ``R = S (Lambda_a^-1 + Lambda_b^-1) + I``, ``z_ij = Lambda_a^-1 nu_i + Lambda_b^-1 nu_j``
  (the determinant is *multiplied* by its ``-1/2`` power; the printed eq. 2.23 has ``+1/2``);
* ``V_ab = beta_a^T Q_ab beta_b - M_a M_b + [a = b] (alpha_a^2 - tr(iK_a Q_aa))`` (the trace term
  only with ``iK``; the printed eq. 2.31 drops the ``Q``, ``tr(iK_a)``).

``R^-1 S`` and ``det R`` are computed in the symmetric, well-conditioned form
``R^-1 S = D^-1 (I - (I + D S D)^-1) D^-1``, ``det R = det(I + D S D)`` with
``D = (Lambda_a^-1 + Lambda_b^-1)^(1/2)``, so a singular ``S`` (e.g. a deterministic control
dimension) is fine. Only the ``E (E + 1) / 2`` pairs ``a <= b`` are computed (``Q_ba = Q_ab^T``).
"""
from __future__ import annotations

from functools import cache

import autograd.numpy as anp
import numpy as np
import scipy.linalg

from pilco_agent.linalg import robust_cholesky

__all__ = [
    "hypcurb_penalty",
    "nlml_and_grad",
    "output_pairs",
    "se_kernel",
    "se_moments_reference",
    "target_scale",
]


@cache
def output_pairs(E: int):
    """Upper-triangle output pairs: ``(ia [P], ib [P], is_diag [P] bool, diag_pos [E], map)``.

    ``map [E*E, P]`` is the 0/1 matrix scattering pair values into the symmetric ``[E, E]``.
    """
    ia, ib = np.triu_indices(E)
    P = ia.size
    scatter = np.zeros((E * E, P))
    scatter[ia * E + ib, np.arange(P)] = 1.0
    scatter[ib * E + ia, np.arange(P)] = 1.0
    is_diag = ia == ib
    diag_pos = np.flatnonzero(is_diag)          # pair index of (a, a), in order of a
    for arr in (ia, ib, is_diag, diag_pos, scatter):
        arr.setflags(write=False)
    return ia, ib, is_diag, diag_pos, scatter


# ---------------------------------------------------------------------------------------------
# moments for a Gaussian input (plain autograd.numpy)
# ---------------------------------------------------------------------------------------------
def se_moments_reference(m, S, X, beta, lengthscales, signal_variance, iK=None):
    """Moments of ``f(x)`` for ``x ~ N(m, S)``, written plainly with ``autograd.numpy``.

    The contract (shapes, ``iK=None``) is that of :func:`~pilco_agent.models.gp.fast.se_moments`.
    Autograd traces through it (slower backward pass); the readable statement of the
    formulas and the oracle of the hand-written VJP of
    :func:`~pilco_agent.models.gp.fast.se_moments`.
    """
    E, D = anp.shape(lengthscales)
    ia, ib, _, diag_pos, scatter = output_pairs(E)
    eye = np.eye(D)
    S = 0.5 * (S + anp.transpose(S))
    inp = X - m                                                  # [N, D]
    iL = 1.0 / lengthscales                                      # [E, D]
    # mean and input-output covariance
    B = S[None] * iL[:, :, None] * iL[:, None, :] + eye          # [E, D, D]
    Binv = anp.linalg.inv(B)
    Psi = iL[:, :, None] * Binv * iL[:, None, :]                 # (S + Lambda_a)^-1
    logdetB = anp.linalg.slogdet(B)[1]                           # [E]
    inpPsi = anp.einsum("nd,edf->enf", inp, Psi)                 # [E, N, D]
    q = signal_variance[:, None] * anp.exp(-0.5 * logdetB[:, None]
                                           - 0.5 * anp.sum(inpPsi * inp[None], axis=2))
    bq = beta * q                                                # [E, N]
    M = anp.sum(bq, axis=1)
    y = anp.einsum("en,enf->ef", bq, inpPsi)                     # Psi_a nu^T bq_a, [E, D]
    C = anp.dot(S, anp.transpose(y))                             # [D, E]
    # covariance
    lam = iL[ia] ** 2 + iL[ib] ** 2                              # [P, D]
    dab = anp.sqrt(lam)
    Ssym = S[None] * dab[:, :, None] * dab[:, None, :] + eye     # I + D S D, [P, D, D]
    A = anp.linalg.inv(Ssym)
    Pm = (eye - A) / (dab[:, :, None] * dab[:, None, :])        # R^-1 S, [P, D, D]
    logdetR = anp.linalg.slogdet(Ssym)[1]                        # [P]
    U = inp[None] * iL[:, None, :] ** 2                          # Lambda_a^-1 nu, [E, N, D]
    logk = anp.log(signal_variance)[:, None] - 0.5 * anp.sum(U * inp[None], axis=2)  # [E, N]
    Ua, Ub = U[ia], U[ib]
    UaP = anp.einsum("pnd,pdf->pnf", Ua, Pm)
    UbP = anp.einsum("pnd,pdf->pnf", Ub, Pm)
    qa = anp.sum(UaP * Ua, axis=2)
    qb = anp.sum(UbP * Ub, axis=2)
    expo = (logk[ia][:, :, None] + logk[ib][:, None, :] + 0.5 * qa[:, :, None]
            + 0.5 * qb[:, None, :] + anp.einsum("pnd,pkd->pnk", UaP, Ub)
            - 0.5 * logdetR[:, None, None])
    Q = anp.exp(expo)                                            # [P, N, N]
    vals = anp.einsum("pn,pnk,pk->p", beta[ia], Q, beta[ib]) - M[ia] * M[ib]
    if iK is not None:
        tr = anp.einsum("enk,enk->e", iK, Q[diag_pos])
        vals = vals + anp.dot(np.eye(ia.size)[:, diag_pos], signal_variance - tr)
    V = anp.reshape(anp.dot(scatter, vals), (E, E))
    return M, V, C



# ---------------------------------------------------------------------------------------------
# hyper-parameter learning (numpy)
# ---------------------------------------------------------------------------------------------
_LOG2PI = np.log(2.0 * np.pi)


def se_kernel(A, B, ell, sf2):
    """SE-ARD kernel matrix ``[N_A, N_B]``: ``sf2 exp(-1/2 sum_d (A_d - B_d)^2 / ell_d^2)`` for
    ``A [N_A, D]``, ``B [N_B, D]``, ``ell [D]`` (not squared), ``sf2`` a scalar."""
    Za, Zb = A / ell, B / ell
    d2 = (np.sum(Za ** 2, 1)[:, None] + np.sum(Zb ** 2, 1)[None, :] - 2 * Za @ Zb.T)
    return sf2 * np.exp(-0.5 * np.maximum(d2, 0.0))


def target_scale(y) -> float:
    """Scale of one target column ``y [N]`` for the noise floor: its variance, or its second
    moment for a constant column, or 1 for an all-zero one."""
    v = float(np.var(y))
    if v > 1e-12 * max(float(np.mean(y ** 2)), 1e-300):
        return v
    s = float(np.mean(y ** 2))
    return s if s > 0 else 1.0


def nlml_and_grad(theta, X, y, D2raw, floor):
    """Negative log marginal likelihood of one GP and its gradient w.r.t.
    ``theta = [log ell (D), log sf, log sn]``; ``D2raw [D, N, N]`` unscaled squared distances;
    the noise variance is ``sn^2 + floor``. Returns ``(value, grad, n_jitter)``."""
    D = X.shape[1]
    N = X.shape[0]
    ell2 = np.exp(2.0 * theta[:D])
    sf2 = np.exp(2.0 * theta[D])
    sn2_free = np.exp(2.0 * theta[D + 1])
    sn2 = sn2_free + floor
    D2 = D2raw / ell2[:, None, None]
    Kf = sf2 * np.exp(-0.5 * D2.sum(axis=0))
    K = Kf + sn2 * np.eye(N)
    L, _, n_jit = robust_cholesky(K, what="GP kernel matrix (fit)")
    alpha = scipy.linalg.cho_solve((L, True), y, check_finite=False)
    value = 0.5 * y @ alpha + np.log(np.diag(L)).sum() + 0.5 * N * _LOG2PI
    iK = scipy.linalg.cho_solve((L, True), np.eye(N), check_finite=False)
    Wm = iK - np.outer(alpha, alpha)                             # d value / dK = W / 2
    WK = Wm * Kf
    grad = np.empty_like(theta)
    # dK/dlog ell_d = Kf * D2_d, summed over the [N*N] entries as rows of an [N*N, D] array:
    # the sum runs row after row in a fixed order. The einsum, a GEMV or a sum along the
    # contiguous axis group their terms by the arrays' memory alignment (SIMD), so the same fit
    # in a worker process differed from this one's by 1e-13
    grad[:D] = 0.5 * np.multiply(D2.reshape(D, -1).T, WK.reshape(-1, 1), order="C").sum(axis=0)
    grad[D] = WK.sum()                                           # dK/dlog sf = 2 Kf
    grad[D + 1] = np.trace(Wm) * sn2_free                        # dK/dlog sn = 2 sn^2 I
    return value, grad, n_jit


def hypcurb_penalty(theta, log_std_x, p, ls, snr):
    """PILCO's hyper-prior penalty ``sum(((log ell - log std_x)/log ls)^p) +
    ((log sf - log sn)/log snr)^p`` and its gradient (``p`` even)."""
    D = log_std_x.size
    a = (theta[:D] - log_std_x) / np.log(ls)
    b = (theta[D] - theta[D + 1]) / np.log(snr)
    value = np.sum(a ** p) + b ** p
    grad = np.zeros_like(theta)
    grad[:D] = p * a ** (p - 1) / np.log(ls)
    grad[D] = p * b ** (p - 1) / np.log(snr)
    grad[D + 1] = -grad[D]
    return value, grad
