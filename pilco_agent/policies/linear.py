"""Linear policy ``pi~(x) = W x + b`` (thesis eq. 3.1), squashed by ``u_max sin``."""
from __future__ import annotations

import autograd.numpy as anp
import numpy as np

from pilco_agent.policies.base import Policy


class LinearPolicy(Policy):
    """``psi = [vec(W) (U*P, row-major), b (U)]``; exact Gaussian moments before squashing."""

    name = "linear"

    @property
    def n_params(self) -> int:
        return self.action_dim * self.input_dim + self.action_dim

    def unpack(self, params):
        """``params -> (W [U, P], b [U])``."""
        n = self.action_dim * self.input_dim
        return anp.reshape(params[:n], (self.action_dim, self.input_dim)), params[n:]

    def initialize(self, rng, m=None, S=None, scale: float = 0.1) -> None:
        W = scale * rng.standard_normal((self.action_dim, self.input_dim))
        self.set_params(np.concatenate([W.ravel(), np.zeros(self.action_dim)]))

    def _preliminary(self, X, params):
        W, b = self.unpack(params)
        return X @ W.T + b

    def _preliminary_moments(self, m, S, params):
        W, b = self.unpack(params)
        C = anp.dot(S, W.T)                 # Cov[x, W x + b]  (eq. 3.2)
        return anp.dot(W, m) + b, anp.dot(W, C), C
