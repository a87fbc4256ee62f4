"""Saturating cost ``c = 1 - exp(-d^2 / (2 a^2))`` (thesis eqs. 3.6-3.9, corrected).

``d^2 = |A (z - z_target)|^2`` for a projection ``A [k, F]`` of the features (default: identity,
the Euclidean distance of the features). With ``W = A^T A / a^2`` and ``z ~ N(mu, S)``:

* ``E[1 - c] = det(I + S W)^(-1/2) exp(-1/2 r^T W (I + S W)^-1 r)``, ``r = mu - z_target``;
* ``E[(1 - c)^2] = det(I + 2 S W)^(-1/2) exp(-r^T W (I + 2 S W)^-1 r)``;
* ``Var[c] = E[(1 - c)^2] - E[1 - c]^2`` (eq. 3.9 is this second moment, not ``E[c]``).
"""
from __future__ import annotations

import autograd.numpy as anp
import numpy as np

from pilco_agent.costs.base import Cost, _check_weights


class SaturatingCost(Cost):
    """Saturating cost of width ``width`` on the projected features ``A z``."""

    name = "saturating"

    def __init__(self, target, width: float = 0.5, weights=None, angle_dims=()):
        super().__init__(target, angle_dims)
        if not np.isfinite(width) or width <= 0:
            raise ValueError(f"width must be a positive number, got {width}")
        self.width = float(width)
        self.weights = (np.eye(self.feature_dim) if weights is None
                        else _check_weights(weights, self.feature_dim, "weights"))
        self.W = self.weights.T @ self.weights / self.width ** 2

    def _expected_similarity(self, mz, Sz, scale):
        """``E[exp(-scale/2 r^T W r)]`` for ``z ~ N(mz, Sz)``."""
        F = self.feature_dim
        r = mz - self.target_features
        B = anp.eye(F) + scale * anp.dot(Sz, self.W)
        iB_r = anp.linalg.solve(anp.transpose(B), anp.dot(self.W, r))   # W-weighted: (I+sSW)^-T W r
        # r^T W (I + s S W)^-1 r  ==  r^T (I + s W S)^-1 W r
        quad = anp.dot(r, iB_r)
        return anp.exp(-0.5 * scale * quad) / anp.sqrt(anp.linalg.det(B))

    def feature_moments(self, mz, Sz):
        e1 = self._expected_similarity(mz, Sz, 1.0)
        e2 = self._expected_similarity(mz, Sz, 2.0)
        return 1.0 - e1, anp.maximum(e2 - e1 ** 2, 0.0)

    def feature_cost(self, z):
        r = z - self.target_features
        return 1.0 - np.exp(-0.5 * np.einsum("...i,ij,...j->...", r, self.W, r))

    def get_config(self) -> dict:
        cfg = super().get_config()
        cfg.update(width=self.width, weights=self.weights.tolist())
        return cfg
