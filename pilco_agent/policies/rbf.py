"""Radial-basis-function policy: the mean of a GP with ``N`` pseudo-training points.

``pi~(x) = sum_i beta_i k(z_i, x)``, ``beta = (K_Z + s_n^2 I)^-1 y`` (thesis section 3.1.1), with
SE-ARD basis functions of unit signal variance. The parameters are the centres ``Z [N, P]``, the
pseudo-targets ``y [U, N]`` and log length-scales ``[U, P]`` (as in the original PILCO; the
signal variance 1 and the noise ``s_n = 0.01`` stay fixed). Moments for Gaussian inputs reuse the
GP's exact moment matching without the model-variance term.
"""
from __future__ import annotations

import autograd.numpy as anp
import numpy as np

from pilco_agent.policies.base import Policy


class RBFPolicy(Policy):
    """``psi = [vec(Z) (N*P), vec(y) (U*N), vec(log_ell) (U*P)]``."""

    name = "rbf"

    def __init__(self, input_dim: int, action_dim: int, u_max, n_basis: int = 20,
                 noise_std: float = 0.01):
        if int(n_basis) < 1:
            raise ValueError(f"n_basis must be >= 1, got {n_basis}")
        self.n_basis = int(n_basis)
        self.noise_std = float(noise_std)
        super().__init__(input_dim, action_dim, u_max)

    @property
    def n_params(self) -> int:
        N, P, U = self.n_basis, self.input_dim, self.action_dim
        return N * P + U * N + U * P

    def unpack(self, params):
        """``params -> (Z [N, P], y [U, N], log_ell [U, P])``."""
        N, P, U = self.n_basis, self.input_dim, self.action_dim
        Z = anp.reshape(params[:N * P], (N, P))
        y = anp.reshape(params[N * P:N * P + U * N], (U, N))
        log_ell = anp.reshape(params[N * P + U * N:], (U, P))
        return Z, y, log_ell

    def pack(self, Z, y, log_ell) -> np.ndarray:
        return np.concatenate([np.ravel(Z), np.ravel(y), np.ravel(log_ell)])

    def initialize(self, rng, m=None, S=None, target_std: float = 0.1, centres=None) -> None:
        """Centres ``~ N(m, S)`` (default ``N(0, I)``) or drawn from the rows of ``centres``
        (a pool of candidate inputs ``[n, P]``), targets ``~ N(0, target_std^2)``,
        length-scales 1."""
        P = self.input_dim
        if centres is not None:
            pool = np.asarray(centres, float).reshape(-1, P)
            Z = pool[rng.choice(len(pool), self.n_basis, replace=len(pool) < self.n_basis)]
        else:
            m = np.zeros(P) if m is None else np.asarray(m, float)
            S = np.eye(P) if S is None else np.asarray(S, float)
            Z = rng.multivariate_normal(m, S, size=self.n_basis, method="eigh")
        y = target_std * rng.standard_normal((self.action_dim, self.n_basis))
        self.set_params(self.pack(Z, y, np.zeros((self.action_dim, P))))

    def _beta(self, Z, y, log_ell):
        """``beta [U, N]`` and ``ell [U, P]``."""
        ell = anp.exp(log_ell)
        diff = (Z[None, :, None, :] - Z[None, None, :, :]) / ell[:, None, None, :]
        K = anp.exp(-0.5 * anp.sum(diff ** 2, axis=-1))              # [U, N, N]
        K = K + (self.noise_std ** 2) * anp.eye(self.n_basis)[None]
        beta = anp.stack([anp.linalg.solve(K[a], y[a]) for a in range(self.action_dim)])
        return beta, ell

    def _preliminary(self, X, params):
        Z, y, log_ell = self.unpack(params)
        beta, ell = self._beta(Z, y, log_ell)
        diff = (X[None, :, None, :] - Z[None, None, :, :]) / ell[:, None, None, :]
        k = anp.exp(-0.5 * anp.sum(diff ** 2, axis=-1))              # [U, n, N]
        return anp.transpose(anp.einsum("anj,aj->an", k, beta))

    def prepare(self, params):
        """``(Z, beta, ell)``: the basis weights are solved once per rollout."""
        Z, y, log_ell = self.unpack(params)
        beta, ell = self._beta(Z, y, log_ell)
        return Z, beta, ell

    def _preliminary_moments(self, m, S, prepared):
        from pilco_agent.models.gp import se_moments

        Z, beta, ell = prepared
        M, V, C = se_moments(m, S, Z, beta, ell, anp.ones(self.action_dim), iK=None)
        V = V + 1e-8 * anp.eye(self.action_dim)
        return M, V, C

    def get_config(self) -> dict:
        cfg = super().get_config()
        cfg.update(n_basis=self.n_basis, noise_std=self.noise_std)
        return cfg
