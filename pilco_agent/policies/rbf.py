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

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        # the kernels state this class' maths: a subclass that changes them is traced instead
        if ({"prepare", "_preliminary_moments"} & cls.__dict__.keys()
                and "preliminary_kernel" not in cls.__dict__):
            cls.preliminary_kernel = None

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

    def preliminary_kernel(self):
        """:meth:`_preliminary_moments` as the rollout engine's numpy kernels (the same
        :func:`~pilco_agent.models.gp.fast.se_forward`/``se_backward`` its primitive runs, no
        autograd trace per step): ``(forward, backward)`` with
        ``forward(m [P], S [P, P], prepared, keep) -> (mu [U], S_a [U, U], C [P, U], cache)``
        and ``backward(cache, gmu, gS_a, gC) -> [gm, gS, gZ, gbeta, gell]`` (the gradients of
        ``m``, ``S`` and of ``prepared``'s arrays in order). A subclass that overrides
        ``prepare`` or ``_preliminary_moments`` has none (``None``: the engine traces it)."""
        from pilco_agent.models.gp.fast import se_backward, se_forward

        U = self.action_dim
        sf2, jitter = np.ones(U), 1e-8 * np.eye(U)

        def forward(m, S, prepared, keep):
            Z, beta, ell = prepared
            M, V, C, cache = se_forward(m, S, Z, beta, ell, sf2, None, keep=keep)
            return M, V + jitter, C, (cache, (m, S, Z, beta, ell))

        def backward(cache, gM, gV, gC):
            c, args = cache
            gm, gS, gZ, gbeta, gell, _, _ = se_backward(c, gM, gV, gC, *args, sf2, None,
                                                        want_iK=False)
            return [gm, gS, gZ, gbeta, gell]

        return forward, backward

    def get_config(self) -> dict:
        cfg = super().get_config()
        cfg.update(n_basis=self.n_basis, noise_std=self.noise_std)
        return cfg
