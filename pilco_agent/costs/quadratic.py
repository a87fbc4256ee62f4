"""Quadratic cost ``c = (z - z_t)^T W (z - z_t)`` (thesis eqs. 3.12-3.13).

For ``z ~ N(mu, S)``, ``r = mu - z_t``: ``E[c] = tr(W S) + r^T W r`` and
``Var[c] = 2 tr(W S W S) + 4 r^T W S W r`` (``W`` symmetric).
"""
from __future__ import annotations

import autograd.numpy as anp
import numpy as np

from pilco_agent.costs.base import Cost, _check_weights


class QuadraticCost(Cost):
    """Quadratic cost with symmetric PSD weight matrix ``W [F, F]`` (default identity)."""

    name = "quadratic"

    def __init__(self, target, weights=None, angle_dims=()):
        super().__init__(target, angle_dims)
        W = np.eye(self.feature_dim) if weights is None else _check_weights(
            weights, self.feature_dim, "weights")
        if W.shape != (self.feature_dim, self.feature_dim):
            raise ValueError(f"weights must be [{self.feature_dim}, {self.feature_dim}], got "
                             f"{list(W.shape)}")
        if not np.allclose(W, W.T) or np.linalg.eigvalsh(W).min() < -1e-10:
            raise ValueError("weights must be symmetric positive semi-definite")
        self.W = 0.5 * (W + W.T)

    def feature_moments(self, mz, Sz):
        r = mz - self.target_features
        WS = anp.dot(self.W, Sz)
        Wr = anp.dot(self.W, r)
        mean = anp.trace(WS) + anp.dot(r, Wr)
        var = 2 * anp.trace(anp.dot(WS, WS)) + 4 * anp.dot(Wr, anp.dot(Sz, Wr))
        return mean, var

    def feature_cost(self, z):
        r = z - self.target_features
        return np.einsum("...i,ij,...j->...", r, self.W, r)

    def get_config(self) -> dict:
        cfg = super().get_config()
        cfg.update(weights=self.W.tolist())
        return cfg
