"""Numerically robust linear algebra shared by the models.

``robust_cholesky`` adds escalating jitter to the diagonal until the factorisation succeeds and
logs a warning each time it had to, so Cholesky failures after a few learning iterations (the
most common complaint about PILCO ports) turn into a logged, bounded perturbation instead of a
crash. The number of escalations is returned so callers can report it.
"""
from __future__ import annotations

import logging

import numpy as np
import scipy.linalg

logger = logging.getLogger("pilco_agent")


class FactorizationError(np.linalg.LinAlgError):
    """A matrix could not be factorised even with the largest jitter allowed."""


def robust_cholesky(K: np.ndarray, what: str = "matrix", initial_jitter: float = 1e-10,
                    max_jitter: float = 1e-2, factor: float = 10.0):
    """Lower Cholesky factor of a symmetric matrix ``K [N, N]`` (float64 numpy, not autograd).

    Tries ``K`` as it is, then ``K + j * mean(diag(K)) * I`` for ``j = initial_jitter,
    initial_jitter * factor, ...`` up to ``max_jitter``. Returns ``(L, jitter_added,
    n_escalations)``; raises :class:`FactorizationError` naming ``what`` if all attempts fail.
    """
    K = np.asarray(K, dtype=float)
    if K.ndim != 2 or K.shape[0] != K.shape[1]:
        raise ValueError(f"{what} must be square, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise FactorizationError(f"{what} contains NaN or inf; cannot factorise")
    K = 0.5 * (K + K.T)
    scale = float(np.mean(np.diag(K))) if K.shape[0] else 1.0
    if not np.isfinite(scale) or scale <= 0:
        scale = 1.0
    try:
        return scipy.linalg.cholesky(K, lower=True, check_finite=False), 0.0, 0
    except np.linalg.LinAlgError:
        pass
    jitter, n = initial_jitter, 0
    while jitter <= max_jitter * (1 + 1e-12):
        n += 1
        try:
            L = scipy.linalg.cholesky(K + jitter * scale * np.eye(K.shape[0]), lower=True,
                                      check_finite=False)
            logger.warning("%s was not positive definite: added jitter %.1e (relative) "
                           "after %d escalation(s)", what, jitter, n)
            return L, jitter * scale, n
        except np.linalg.LinAlgError:
            jitter *= factor
    raise FactorizationError(f"{what} is not positive definite even with relative jitter "
                             f"{max_jitter:g}")


def cho_solve(L: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Solve ``(L L^T) X = B`` for a lower Cholesky factor ``L``."""
    return scipy.linalg.cho_solve((L, True), B, check_finite=False)
