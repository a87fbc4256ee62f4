"""Independent SE-ARD Gaussian processes with exact moment matching (PILCO's ``gp0``).

:class:`GPModel` is a :class:`~pilco_agent.models.base.DynamicsModel`: one GP per output,
hyper-parameters by type-II maximum likelihood (L-BFGS-B from scipy on analytic gradients of the
negative log marginal likelihood plus PILCO's ``hypCurb`` hyper-prior penalty), with restarts that
keep the best objective, a noise floor and robust Cholesky factorisation. The maths is in
:mod:`pilco_agent.models.gp.maths` (the readable statements and the likelihood), the fast
moments in :mod:`pilco_agent.models.gp.fast`.
"""
from __future__ import annotations

import time

import numpy as np
import scipy.linalg
import scipy.optimize
from threadpoolctl import threadpool_limits

from pilco_agent import validation
from pilco_agent.linalg import FactorizationError, robust_cholesky
from pilco_agent.models.base import DynamicsModel
from pilco_agent.models.gp.fast import se_moment_kernels, se_moments
from pilco_agent.models.gp.maths import (
    hypcurb_penalty,
    nlml_and_grad,
    se_kernel,
    se_moments_reference,
    target_scale,
)

__all__ = ["GPModel"]


def check_se_hypers(lengthscales, signal_variance, noise_variance, D: int, E: int):
    """Checked SE-ARD hyper-parameters ``(ell [E, D], sf2 [E], sn2 [E])``: positive
    length-scales and signal variances, non-negative noise variances."""
    ell = validation.as_float_array(lengthscales, "lengthscales", shape=(E, D))
    sf2 = validation.as_float_array(signal_variance, "signal_variance", shape=(E,))
    sn2 = validation.as_float_array(noise_variance, "noise_variance", shape=(E,))
    if np.any(ell <= 0):
        raise ValueError("lengthscales must be positive")
    if np.any(sf2 <= 0):
        raise ValueError("signal_variance must be positive")
    if np.any(sn2 < 0):
        raise ValueError("noise_variance must be non-negative")
    return ell, sf2, sn2


def _bounds_and_start(log_std_x, y, noise_floor):
    """``(theta0, lo, hi, floor)`` of one output: the default start ``[log std(X), log std(y),
    log(std(y) / 10)]``, the box of +-15 around it and the noise floor."""
    scale = target_scale(y)
    theta0 = np.concatenate([log_std_x, [0.5 * np.log(scale), 0.5 * np.log(scale / 100)]])
    lo = np.concatenate([log_std_x - 15.0, [0.5 * np.log(scale) - 15.0] * 2])
    hi = np.concatenate([log_std_x + 15.0, [0.5 * np.log(scale) + 15.0] * 2])
    return theta0, lo, hi, noise_floor * scale


def _fit_run(X, y, log_std_x, start, settings) -> dict:
    """One L-BFGS-B run of type-II ML for one output's ``[log ell (D), log sf, log sn]`` from
    ``start``; ``settings = (max_iter, snr_penalty, noise_floor, (power, ls, snr))``. Returns
    the better of the start and the optimiser's point (``objective`` ``None`` if neither could
    be factorised), scipy's message and the jitter escalations. One BLAS thread up to N = 2000
    (see :class:`GPModel`). A pure function of its arguments: runs go to worker processes."""
    max_iter, snr_penalty, noise_floor, penalty = settings
    N = X.shape[0]
    D2raw = (X.T[:, :, None] - X.T[:, None, :]) ** 2
    _, lo, hi, floor = _bounds_and_start(log_std_x, y, noise_floor)
    counter = {"jitter": 0}

    def obj(theta):
        try:
            v, g, n = nlml_and_grad(theta, X, y, D2raw, floor)
        except FactorizationError:
            return 1e25, np.zeros_like(theta)
        if not np.isfinite(v) or not np.all(np.isfinite(g)):
            return 1e25, np.zeros_like(theta)
        counter["jitter"] += n
        if snr_penalty:
            pv, pg = hypcurb_penalty(theta, log_std_x, *penalty)
            v, g = v + pv, g + pg
        return v, g

    # Multi-threaded BLAS on matrices this small mostly spins: one likelihood evaluation at
    # N = 40 took 24 ms instead of 0.14 ms on a loaded 2-core machine. Single-threaded then.
    with threadpool_limits(limits=1 if N <= 2000 else None, user_api="blas"):
        res = scipy.optimize.minimize(obj, start, jac=True, method="L-BFGS-B",
                                      bounds=list(zip(lo, hi, strict=True)),
                                      options={"maxiter": max_iter})
        f0, _ = obj(start)
    if min(float(res.fun), f0) >= 1e25:               # no factorisable point on this run
        return {"theta": None, "objective": None, "message": "kernel matrix never factorised",
                "jitter": counter["jitter"]}
    theta, fval = (res.x, float(res.fun)) if res.fun <= f0 else (start, float(f0))
    return {"theta": theta, "objective": fval, "message": str(res.message),
            "jitter": counter["jitter"]}


class GPModel(DynamicsModel):
    """Independent GPs (one per output) with SE-ARD kernels and exact moment matching.

    ``GPModel(n_restarts=2, noise_floor=1e-6, max_iter=300, snr_penalty=True, seed=None)``

    * Fitting: type-II maximum likelihood of ``[log ell (D), log sf, log sn]`` per output by
      scipy's L-BFGS-B on the *analytic* gradient of the negative log marginal likelihood (own
      implementation, not scikit-learn: scikit-learn cannot carry the penalty). With
      ``snr_penalty`` the objective adds PILCO's ``hypCurb`` hyper-prior
      ``sum_d ((log ell_d - log std(X_d)) / log 100)^30 + ((log sf - log sn) / log 500)^30``,
      a soft wall keeping length-scales within about 100x the input std and the signal-to-noise
      ratio ``sf/sn`` below about 500. The first run starts at ``ell = std(X)``,
      ``sf^2 = var(y)``, ``sn^2 = var(y)/100``; each of the ``n_restarts`` further runs starts at
      a random perturbation (standard normal on the log-parameters) drawn from ``rng`` (or
      ``seed``). The run with the best objective is kept, so restarts never make it worse.
      The ``E x (n_restarts + 1)`` runs are independent: from ``parallel_fit_min_points`` (150)
      points on they run in worker processes (joblib's ``loky``; as many as
      :func:`~pilco_agent.rollout.search.resolve_n_jobs` gives: ``PILCO_N_JOBS``, else the idle
      cores), with the same result bit for bit (1.3-1.9x faster on 2 idle cores,
      ``benchmarks/bench_gp_fit.py``; ``fit_info["fit_workers"]``).
    * Noise floor: the noise variance of output ``a`` is ``sn_a^2 + noise_floor * s_a`` with
      ``s_a`` the target scale (``var(Y[:, a])``, or its second moment for a constant column, or
      1 for an all-zero one), so duplicate points never make ``K + sn^2 I`` singular.
    * Targets are modelled with a zero prior mean (as PILCO does): the moment formulas assume it.
    * The fit runs with single-threaded BLAS (``threadpoolctl``) up to N = 2000: on these small
      matrices multi-threaded OpenBLAS mostly spins (170x slower likelihood evaluations were
      measured on a loaded 2-core machine). Prediction leaves the BLAS thread setting alone;
      wrap a whole policy optimisation in ``threadpool_limits(1, "blas")`` for the same reason.
    * After a fit (or :meth:`from_hyperparameters`/:meth:`from_saved`) the Cholesky factors
      (:func:`~pilco_agent.linalg.robust_cholesky`), ``iK [E, N, N]`` and ``beta [E, N]`` are
      precomputed; :meth:`predict_moments` does no factorisation.

    ``fit_info``: ``nlml`` (per output, without penalty), ``objective`` (with penalty),
    ``objective_per_run`` (per output, per run; ``None`` for a run whose kernel matrix could
    not be factorised), ``restarts``, ``jitter_escalations`` (of the final factorisations),
    ``jitter_escalations_during_fit``, ``seconds``, ``optimizer_messages``.
    """

    name = "gp"

    #: settings of PILCO's hypCurb penalty
    penalty_power = 30
    penalty_ls = 100.0
    penalty_snr = 500.0

    def __init__(self, n_restarts: int = 2, noise_floor: float = 1e-6, max_iter: int = 300,
                 snr_penalty: bool = True, seed: int | None = None):
        super().__init__()
        if isinstance(n_restarts, bool) or not isinstance(n_restarts, (int, np.integer)) \
                or n_restarts < 0:
            raise ValueError(f"n_restarts must be a non-negative integer, got {n_restarts!r}")
        if not np.isfinite(noise_floor) or noise_floor < 0:
            raise ValueError(f"noise_floor must be a finite non-negative number, got "
                             f"{noise_floor!r}")
        if (isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer))
                or max_iter < 1):
            raise ValueError(f"max_iter must be a positive integer, got {max_iter!r}")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))):
            raise TypeError(f"seed must be an integer or None, got {type(seed).__name__}")
        self.n_restarts = int(n_restarts)
        self.noise_floor = float(noise_floor)
        self.max_iter = int(max_iter)
        self.snr_penalty = bool(snr_penalty)
        self.seed = None if seed is None else int(seed)
        self._X = None
        self._Y = None
        self._ell = None
        self._sf2 = None
        self._sn2 = None

    # ---- properties -------------------------------------------------------------------------
    @property
    def is_fitted(self) -> bool:
        return self._X is not None

    @property
    def input_dim(self) -> int:
        self._require_fitted()
        return self._X.shape[1]

    @property
    def output_dim(self) -> int:
        self._require_fitted()
        return self._Y.shape[1]

    @property
    def X(self) -> np.ndarray:
        """Training inputs ``[N, D]``."""
        self._require_fitted()
        return self._X.copy()

    @property
    def Y(self) -> np.ndarray:
        """Training targets ``[N, E]``."""
        self._require_fitted()
        return self._Y.copy()

    @property
    def lengthscales(self) -> np.ndarray:
        """ARD length-scales ``[E, D]`` (not squared)."""
        self._require_fitted()
        return self._ell.copy()

    @property
    def signal_variance(self) -> np.ndarray:
        """``alpha^2 [E]``."""
        self._require_fitted()
        return self._sf2.copy()

    @property
    def noise_variance(self) -> np.ndarray:
        """Observation noise variance ``[E]`` (noise floor included)."""
        self._require_fitted()
        return self._sn2.copy()

    @property
    def beta(self) -> np.ndarray:
        """``(K_a + s2_a I)^-1 y_a``, ``[E, N]``."""
        self._require_fitted()
        return self._beta.copy()

    @property
    def iK(self) -> np.ndarray:
        """``(K_a + s2_a I)^-1``, ``[E, N, N]``."""
        self._require_fitted()
        return self._iK.copy()

    # ---- construction -----------------------------------------------------------------------
    def _set_state(self, X, Y, ell, sf2, sn2):
        """Store hyper-parameters and precompute the factorisations; returns jitter escalations.
        On one BLAS thread up to 2,000 points, whoever calls (a fit, a load), so that a fit and
        its archive's load agree bit for bit (multi-threaded OpenBLAS sums in another order)."""
        N = X.shape[0]
        E = Y.shape[1]
        Ls = np.empty((E, N, N))
        iK = np.empty((E, N, N))
        iL = np.empty((E, N, N))                                  # L^-1: iK = iL^T iL
        beta = np.empty((E, N))
        jitter = 0
        with threadpool_limits(limits=1 if N <= 2000 else None, user_api="blas"):
            for a in range(E):                                   # E factorisations, once per fit
                K = se_kernel(X, X, ell[a], sf2[a]) + sn2[a] * np.eye(N)
                L, _, n = robust_cholesky(K, what=f"GP kernel matrix of output {a}")
                jitter += n
                Ls[a] = L
                iL[a] = scipy.linalg.solve_triangular(L, np.eye(N), lower=True,
                                                      check_finite=False)
                iK[a] = scipy.linalg.cho_solve((L, True), np.eye(N), check_finite=False)
                beta[a] = scipy.linalg.cho_solve((L, True), Y[:, a], check_finite=False)
        self._X, self._Y = X, Y
        self._ell, self._sf2, self._sn2 = ell, sf2, sn2
        self._L, self._iK, self._beta = Ls, iK, beta
        self._roots = (iL, None)                                 # se_moments' roots of iK
        return jitter

    @classmethod
    def from_hyperparameters(cls, X, Y, lengthscales, signal_variance, noise_variance,
                             **kwargs) -> GPModel:
        """A fitted model from given hyper-parameters, without training.

        ``X [N, D]``, ``Y [N, E]``, ``lengthscales [E, D]``, ``signal_variance [E]``,
        ``noise_variance [E]`` (used as given, no floor); ``kwargs`` go to the constructor.
        """
        X, Y = validation.check_training_data(X, Y)
        ell, sf2, sn2 = check_se_hypers(lengthscales, signal_variance, noise_variance,
                                        X.shape[1], Y.shape[1])
        model = cls(**kwargs)
        t0 = time.perf_counter()
        jitter = model._set_state(X.copy(), Y.copy(), ell.copy(), sf2.copy(), sn2.copy())
        model.fit_info = {"restarts": 0, "jitter_escalations": int(jitter),
                          "seconds": time.perf_counter() - t0, "trained": False}
        return model

    def fit(self, X, Y, rng: np.random.Generator | None = None) -> GPModel:
        """Learn the hyper-parameters of one GP per column of ``Y [N, E]`` on ``X [N, D]``.

        ``rng`` draws the restart perturbations (default: ``np.random.default_rng(seed)``).
        """
        X, Y = validation.check_training_data(X, Y)
        if rng is None:
            rng = np.random.default_rng(self.seed)
        elif not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy Generator or None, got {type(rng).__name__}")
        t0 = time.perf_counter()
        N, D = X.shape
        E = Y.shape[1]
        std_x = X.std(axis=0)
        log_std_x = np.log(np.where(std_x > 0, std_x, 1.0))
        # every output's runs: the default start, then the restarts' perturbations of it,
        # drawn here in (output, run) order
        bounds = [_bounds_and_start(log_std_x, Y[:, a], self.noise_floor) for a in range(E)]
        tasks = [(a, r, theta0 if r == 0 else np.clip(theta0 + rng.standard_normal(D + 2), lo, hi))
                 for a, (theta0, lo, hi, _) in enumerate(bounds)
                 for r in range(self.n_restarts + 1)]
        settings = (self.max_iter, self.snr_penalty, self.noise_floor,
                    (self.penalty_power, self.penalty_ls, self.penalty_snr))
        workers = self._fit_workers(N, len(tasks))
        # contiguous columns on both paths (a worker receives contiguous copies)
        ys = [np.ascontiguousarray(Y[:, a]) for a in range(E)]
        from pilco_agent.rollout.search import map_tasks
        runs = map_tasks(_fit_run, [(X, ys[a], log_std_x, start, settings)
                                    for a, _, start in tasks], workers)
        ell, sf2, sn2 = np.empty((E, D)), np.empty(E), np.empty(E)
        nlml, objective, per_run, messages = [], [], [], []
        blas_limit = 1 if N <= 2000 else None
        D2raw = (X.T[:, :, None] - X.T[:, None, :]) ** 2
        jitter_fit = sum(run["jitter"] for run in runs)
        for a in range(E):
            mine = [(r, run) for (b, r, _), run in zip(tasks, runs, strict=True) if b == a]
            per_run.append([run["objective"] for _, run in mine])
            ok = [(run["objective"], r, run) for r, run in mine if run["objective"] is not None]
            messages += [f"output {a} run {r}: {run['message']}" for r, run in mine
                         if run["objective"] is None]
            if not ok:
                raise FactorizationError(f"GP fit of output {a}: no run could factorise K")
            fval, _, best = min(ok, key=lambda t: (t[0], t[1]))    # ties: the earliest run
            theta, floor = best["theta"], bounds[a][3]
            ell[a] = np.exp(theta[:D])
            sf2[a] = np.exp(2 * theta[D])
            sn2[a] = np.exp(2 * theta[D + 1]) + floor
            with threadpool_limits(limits=blas_limit, user_api="blas"):
                nlml.append(float(nlml_and_grad(theta, X, ys[a], D2raw, floor)[0]))
            objective.append(fval)
            messages.append(f"output {a}: {best['message']}")
        jitter = self._set_state(X.copy(), Y.copy(), ell, sf2, sn2)
        self.fit_info = {"nlml": nlml, "objective": objective, "objective_per_run": per_run,
                         "restarts": self.n_restarts, "jitter_escalations": int(jitter),
                         "jitter_escalations_during_fit": int(jitter_fit),
                         "seconds": time.perf_counter() - t0, "optimizer_messages": messages,
                         "trained": True, "fit_workers": workers}
        return self

    #: fits on fewer points run serially (they take well under a second)
    parallel_fit_min_points = 150

    @staticmethod
    def _fit_workers(N: int, n_runs: int) -> int:
        """Processes for the fit's ``n_runs`` independent L-BFGS-B runs (outputs x starts): 1
        below :attr:`parallel_fit_min_points`, else
        :func:`~pilco_agent.rollout.search.resolve_n_jobs` (``PILCO_N_JOBS``, idle cores). The
        result does not depend on it."""
        if N < GPModel.parallel_fit_min_points or n_runs < 2:
            return 1
        from pilco_agent.rollout.search import resolve_n_jobs
        return resolve_n_jobs(None, n_runs)

    # ---- prediction -------------------------------------------------------------------------
    def predict(self, X, include_noise: bool = False):
        """Posterior of the latent ``f`` at points ``X [N*, D]``: ``(mean [N*, E], var [N*, E])``.

        ``include_noise=True`` adds the noise variance (predictive distribution of targets).
        """
        self._require_fitted()
        X = validation.as_float_array(X, "X", shape=(None, self._X.shape[1]))
        E = self._Y.shape[1]
        mean = np.empty((X.shape[0], E))
        var = np.empty((X.shape[0], E))
        for a in range(E):
            Ks = se_kernel(self._X, X, self._ell[a], self._sf2[a])   # [N, N*]
            mean[:, a] = Ks.T @ self._beta[a]
            v = scipy.linalg.solve_triangular(self._L[a], Ks, lower=True, check_finite=False)
            var[:, a] = np.maximum(self._sf2[a] - np.sum(v ** 2, axis=0), 0.0)
        if include_noise:
            var = var + self._sn2[None, :]
        return mean, var

    def predict_mean(self, X) -> np.ndarray:
        """Posterior mean of ``f`` at ``X [N*, D]``, ``[N*, E]`` (no variances: what a plan over
        a grid of many points needs; the plan calls it in blocks)."""
        self._require_fitted()
        X = validation.as_float_array(X, "X", shape=(None, self._X.shape[1]))
        return np.stack([se_kernel(self._X, X, self._ell[a], self._sf2[a]).T @ self._beta[a]
                         for a in range(self._Y.shape[1])], axis=1)

    def predict_moments(self, m, S):
        """Exact moments for ``x ~ N(m [D], S [D, D])``: ``(M [E], S [E, E], C [D, E])``.

        Latent ``f`` (no observation noise), ``C = Cov[x, f(x)]``. Differentiable by autograd
        w.r.t. ``m`` and ``S`` (hand-written VJP of :func:`~pilco_agent.models.gp.fast.se_moments`).
        """
        self._require_fitted()
        m, S = validation.check_mean_cov(m, S, dim=self._X.shape[1], name="input")
        return se_moments(m, S, self._X, self._beta, self._ell, self._sf2, self._iK,
                          roots=self._roots)

    def moment_kernel(self):
        """:meth:`predict_moments` as the rollout engine's numpy kernels
        (:func:`~pilco_agent.models.gp.fast.se_moment_kernels` on the fitted arrays)."""
        self._require_fitted()
        return se_moment_kernels(self._X, self._beta, self._ell, self._sf2, self._iK,
                                 roots=self._roots)

    def predict_moments_reference(self, m, S):
        """:meth:`predict_moments` through :func:`~pilco_agent.models.gp.maths.se_moments_reference`
        (plain ``autograd.numpy``): the oracle of the fast path's values and gradients."""
        self._require_fitted()
        m, S = validation.check_mean_cov(m, S, dim=self._X.shape[1], name="input")
        return se_moments_reference(m, S, self._X, self._beta, self._ell, self._sf2, self._iK)

    # ---- persistence ------------------------------------------------------------------------
    def get_config(self) -> dict:
        return {"n_restarts": self.n_restarts, "noise_floor": self.noise_floor,
                "max_iter": self.max_iter, "snr_penalty": self.snr_penalty, "seed": self.seed}

    def get_arrays(self) -> dict:
        self._require_fitted()
        return {"X": self._X.copy(), "Y": self._Y.copy(), "lengthscales": self._ell.copy(),
                "signal_variance": self._sf2.copy(), "noise_variance": self._sn2.copy()}

    @classmethod
    def from_saved(cls, config: dict, arrays: dict) -> GPModel:
        missing = {"X", "Y", "lengthscales", "signal_variance", "noise_variance"} - set(arrays)
        if missing:
            raise ValueError(f"arrays is missing {sorted(missing)}")
        return cls.from_hyperparameters(arrays["X"], arrays["Y"], arrays["lengthscales"],
                                        arrays["signal_variance"], arrays["noise_variance"],
                                        **config)
