"""The sparse GP dynamics model (FITC or VFE, shared pseudo-inputs, exact moment matching)."""
from __future__ import annotations

import time

import numpy as np
import scipy.optimize
from threadpoolctl import threadpool_limits

from pilco_agent import validation
from pilco_agent.linalg import FactorizationError
from pilco_agent.models.base import DynamicsModel
from pilco_agent.models.gp import GPModel, check_se_hypers, hypcurb_penalty, se_moments
from pilco_agent.models.gp.fast import se_moment_kernels
from pilco_agent.models.sparse_gp import fast, maths

__all__ = ["SparseGPModel"]


def _is_int(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, np.integer))


def kmeanspp(rng, Z, M):
    """Indices of ``M`` distinct rows of ``Z [N, D]`` by k-means++ seeding (each next row drawn
    with probability proportional to its squared distance to the rows already chosen; uniformly
    among the unchosen rows once all remaining distances are zero). Loops over the ``M``
    choices, vectorised over the data."""
    N = Z.shape[0]
    chosen = np.empty(M, dtype=int)
    chosen[0] = rng.integers(N)
    d2 = np.sum((Z - Z[chosen[0]]) ** 2, axis=1)
    free = np.ones(N, dtype=bool)
    free[chosen[0]] = False
    for k in range(1, M):
        p = np.where(free, d2, 0.0)
        total = p.sum()
        p = p / total if total > 0 else free / free.sum()
        chosen[k] = rng.choice(N, p=p)
        free[chosen[k]] = False
        d2 = np.minimum(d2, np.sum((Z - Z[chosen[k]]) ** 2, axis=1))
    return chosen




class SparseGPModel(DynamicsModel):
    """Independent SE-ARD GPs, sparse past ``n_inducing`` points, exact moment matching.

    ``SparseGPModel(n_inducing=300, method="fitc", n_restarts=2, noise_floor=1e-6,
    max_iter=300, max_iter_sparse=50, jitter=1e-6, snr_penalty=True, seed=None)``

    * ``N <= n_inducing`` training points: the exact GP -- a :class:`GPModel` with the same
      ``n_restarts, noise_floor, max_iter, snr_penalty`` does the fit and the predictions.
    * ``N > n_inducing``: ``M = n_inducing`` pseudo-inputs ``Xu [M, D]`` shared by all
      outputs; ``method="fitc"`` (Snelson & Ghahramani) or ``"vfe"`` (Titsias), see
      :mod:`pilco_agent.models.sparse_gp.maths` for the statements. Fitting, in two stages:

      1. the exact GP (as above) on a random subset of ``M`` points drawn from ``rng`` gives
         the initial hyper-parameters; the pseudo-inputs start at ``M`` data points chosen by
         k-means++ seeding in the input space scaled by that GP's length-scales (geometric
         mean over outputs), which covers the data more evenly than a random subset;
      2. the pseudo-inputs *and* all hyper-parameters are refined together by scipy's
         L-BFGS-B (``max_iter_sparse`` iterations) on the sum over outputs of the sparse
         objective (FITC: negative log marginal likelihood; VFE: negative ELBO) plus the same
         ``hypCurb`` hyper-prior penalty the GP uses, on the hand-written gradient of
         :func:`~pilco_agent.models.sparse_gp.fast.nlml_and_grad` (``O(N M^2)`` per
         evaluation). The refined point is kept only if it improves the objective.

      PILCO's reference implementation (``gp2``/``train.m``) also trains the full GP on a
      subset first and then the pseudo-inputs on the FITC likelihood; we additionally free the
      hyper-parameters in stage 2, because the subset sees only ``M`` of the ``N`` points (its
      noise and length-scale estimates are those of a ``M``-point GP), and VFE's bound is only
      a good objective when the hyper-parameters are fitted on it. ``fit_info`` records the
      objective before and after stage 2.
    * Default ``method="fitc"``, measured (``benchmarks/results/bench_sparse.txt``, 1000
      held-out transitions): on the pendulum (N = 440 ... 4000) the two tie on held-out
      log-likelihood (to 2 digits) and VFE's RMSE is 0-25% lower; on the cart-pole (random
      actions, N = 1000, 2000) FITC's log-likelihood is higher on all 4 outputs (e.g. 1.59
      against 1.48 for one) while VFE's RMSE is lower on 2 of 4. Moment propagation relies on
      the predictive variances, so the better-calibrated FITC (also the reference's choice)
      is the default.
    * Prediction: ``mean(x) = k(x, Xu) beta``, ``var(x) = sf2 - k(x, Xu) W k(Xu, x)`` with
      ``beta [E, M]`` and ``W = Kmm^-1 - Sigma^-1 [E, M, M]`` precomputed at fit time; so
      :meth:`predict_moments` is the GP's exact moment matching,
      ``se_moments(m, S, Xu, beta, ell, sf2, W)``, with its hand-written VJP, at ``O(M^2)``
      per step whatever ``N``.
    * ``Kmm`` gets ``jitter * sf2`` on its diagonal (and the robust Cholesky's escalation if
      that is not enough; the count is in ``fit_info["jitter_escalations"]``).

    ``fit_info`` (sparse): ``sparse`` (bool), ``method``, ``n_inducing``, ``objective_initial``
    and ``objective`` (stage 2, with penalty), ``nlml`` (per output, without penalty),
    ``iterations``, ``optimizer_message``, ``seconds_subset_gp``, ``seconds_sparse``,
    ``seconds``, ``jitter_escalations``; exact: the GP's ``fit_info`` plus ``sparse=False``.
    """

    name = "sparse-gp"

    def __init__(self, n_inducing: int = 300, method: str = "fitc", n_restarts: int = 2,
                 noise_floor: float = 1e-6, max_iter: int = 300, max_iter_sparse: int = 50,
                 jitter: float = 1e-6, snr_penalty: bool = True, seed: int | None = None):
        super().__init__()
        if not _is_int(n_inducing) or n_inducing < 1:
            raise ValueError(f"n_inducing must be a positive integer, got {n_inducing!r}")
        if method not in fast.METHODS:
            raise ValueError(f"method must be one of {list(fast.METHODS)}, got {method!r}")
        if not _is_int(max_iter_sparse) or max_iter_sparse < 0:
            raise ValueError(f"max_iter_sparse must be a non-negative integer, got "
                             f"{max_iter_sparse!r}")
        if isinstance(jitter, bool) or not isinstance(jitter, (int, float, np.floating)) \
                or not np.isfinite(jitter) or jitter < 0:
            raise ValueError(f"jitter must be a finite non-negative number, got {jitter!r}")
        # the exact GP validates its own settings (and is the model while the data fit)
        self._gp_kwargs = {"n_restarts": n_restarts, "noise_floor": noise_floor,
                           "max_iter": max_iter, "snr_penalty": snr_penalty, "seed": seed}
        GPModel(**self._gp_kwargs)
        self.n_inducing = int(n_inducing)
        self.method = method
        self.n_restarts = int(n_restarts)
        self.noise_floor = float(noise_floor)
        self.max_iter = int(max_iter)
        self.max_iter_sparse = int(max_iter_sparse)
        self.jitter = float(jitter)
        self.snr_penalty = bool(snr_penalty)
        self.seed = None if seed is None else int(seed)
        self._exact = None          # GPModel while N <= n_inducing
        self._Xu = None             # sparse state otherwise

    # ---- properties -------------------------------------------------------------------------
    @property
    def is_fitted(self) -> bool:
        return self._exact is not None or self._Xu is not None

    @property
    def is_sparse(self) -> bool:
        """Whether the fitted model is the sparse approximation (``False``: the exact GP)."""
        self._require_fitted()
        return self._Xu is not None

    @property
    def input_dim(self) -> int:
        self._require_fitted()
        return self._exact.input_dim if self._exact is not None else self._X.shape[1]

    @property
    def output_dim(self) -> int:
        self._require_fitted()
        return self._exact.output_dim if self._exact is not None else self._Y.shape[1]

    @property
    def inducing_inputs(self) -> np.ndarray:
        """Pseudo-inputs ``[M, D]`` (the training inputs when the model is the exact GP)."""
        self._require_fitted()
        return self._exact.X if self._exact is not None else self._Xu.copy()

    def _hyper(self):
        if self._exact is not None:
            g = self._exact
            return g.lengthscales, g.signal_variance, g.noise_variance
        return self._ell.copy(), self._sf2.copy(), self._sn2.copy()

    @property
    def lengthscales(self) -> np.ndarray:
        """ARD length-scales ``[E, D]``."""
        self._require_fitted()
        return self._hyper()[0]

    @property
    def signal_variance(self) -> np.ndarray:
        """``alpha^2 [E]``."""
        self._require_fitted()
        return self._hyper()[1]

    @property
    def noise_variance(self) -> np.ndarray:
        """Observation noise variance ``[E]`` (noise floor included)."""
        self._require_fitted()
        return self._hyper()[2]

    def moment_arrays(self):
        """``(X, beta [E, M], lengthscales, signal_variance, iK-equivalent [E, M, M])``: the
        arguments of ``se_moments`` after ``m, S`` (copies)."""
        self._require_fitted()
        if self._exact is not None:
            g = self._exact
            return g.X, g.beta, g.lengthscales, g.signal_variance, g.iK
        return (self._Xu.copy(), self._beta.copy(), self._ell.copy(), self._sf2.copy(),
                self._W.copy())

    # ---- construction -----------------------------------------------------------------------
    def _set_sparse(self, X, Y, Xu, ell, sf2, sn2):
        # one BLAS thread always: OpenBLAS' multi-threaded GEMMs sum in another order, and the
        # state of a fit (run under the fit's one-thread limit) and of its archive's load
        # must be the same bit for bit (they differed by 1e-13 on an AMD EPYC, session 9)
        with threadpool_limits(limits=1, user_api="blas"):
            beta, W, Lm, La, n_jit, roots = fast.sparse_state(X, Y, Xu, ell, sf2, sn2,
                                                              self.method, self.jitter)
        self._exact = None
        self._X, self._Y, self._Xu = X, Y, Xu
        self._ell, self._sf2, self._sn2 = ell, sf2, sn2
        self._beta, self._W, self._Lm, self._La = beta, W, Lm, La
        self._roots = roots
        return n_jit

    @classmethod
    def from_hyperparameters(cls, X, Y, inducing_inputs, lengthscales, signal_variance,
                             noise_variance, **kwargs) -> SparseGPModel:
        """A fitted sparse model from given pseudo-inputs ``[M, D]`` and hyper-parameters
        (``lengthscales [E, D]``, ``signal_variance [E]``, ``noise_variance [E]``, used as
        given), without training; any ``M`` (``M = N`` with ``Xu = X`` is the exact GP for
        FITC, up to the jitter). ``kwargs`` go to the constructor."""
        X, Y = validation.check_training_data(X, Y)
        D, E = X.shape[1], Y.shape[1]
        Xu = validation.as_float_array(inducing_inputs, "inducing_inputs", shape=(None, D))
        if Xu.shape[0] == 0:
            raise ValueError("inducing_inputs must contain at least one point")
        ell, sf2, sn2 = check_se_hypers(lengthscales, signal_variance, noise_variance, D, E)
        model = cls(**kwargs)
        t0 = time.perf_counter()
        n_jit = model._set_sparse(X.copy(), Y.copy(), Xu.copy(), ell.copy(), sf2.copy(),
                                  sn2.copy())
        model.fit_info = {"sparse": True, "method": model.method, "n_inducing": Xu.shape[0],
                          "jitter_escalations": int(n_jit), "trained": False,
                          "seconds": time.perf_counter() - t0}
        return model

    @staticmethod
    def _noise_floor_scale(y):
        """The target scale of the GP's noise floor (``var``, else second moment, else 1)."""
        v = float(np.var(y))
        if v > 1e-12 * max(float(np.mean(y ** 2)), 1e-300):
            return v
        s = float(np.mean(y ** 2))
        return s if s > 0 else 1.0

    def fit(self, X, Y, rng: np.random.Generator | None = None) -> SparseGPModel:
        """Fit to ``X [N, D]``, ``Y [N, E]``: the exact GP if ``N <= n_inducing``, else the two
        stages of the class docstring. ``rng`` draws the subset, the k-means++ seeding and the
        GP's restarts (default ``np.random.default_rng(seed)``)."""
        X, Y = validation.check_training_data(X, Y)
        if rng is None:
            rng = np.random.default_rng(self.seed)
        elif not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy Generator or None, got {type(rng).__name__}")
        t0 = time.perf_counter()
        N, D = X.shape
        E = Y.shape[1]
        M = self.n_inducing
        if N <= M:
            gp = GPModel(**self._gp_kwargs).fit(X, Y, rng=rng)
            self._exact, self._Xu = gp, None
            self.fit_info = {**gp.fit_info, "sparse": False, "method": "exact",
                             "n_inducing": M}
            return self
        # stage 1: the exact GP on a random subset of M points
        subset = rng.choice(N, size=M, replace=False)
        gp = GPModel(**self._gp_kwargs).fit(X[subset], Y[subset], rng=rng)
        t1 = time.perf_counter()
        ell0, sf20, sn20 = gp.lengthscales, gp.signal_variance, gp.noise_variance
        scale = np.exp(np.mean(np.log(ell0), axis=0))
        Xu0 = X[kmeanspp(rng, X / scale, M)]
        floors = np.array([self.noise_floor * self._noise_floor_scale(Y[:, a])
                           for a in range(E)])
        sn_free = np.maximum(sn20 - floors, 1e-6 * sn20)
        thetas = np.column_stack([np.log(ell0), 0.5 * np.log(sf20), 0.5 * np.log(sn_free)])
        # stage 2: pseudo-inputs and hyper-parameters on the sparse objective
        std_x = X.std(axis=0)
        log_std_x = np.log(np.where(std_x > 0, std_x, 1.0))
        penalty = None
        if self.snr_penalty:
            def penalty(theta):
                return hypcurb_penalty(theta, log_std_x, GPModel.penalty_power,
                                       GPModel.penalty_ls, GPModel.penalty_snr)
        scales = np.array([self._noise_floor_scale(Y[:, a]) for a in range(E)])
        centre = np.column_stack([np.broadcast_to(log_std_x, (E, D)), 0.5 * np.log(scales),
                                  0.5 * np.log(scales)])                     # [E, D + 2]
        lo, hi = centre - 15.0, centre + 15.0                                # as the GP's
        thetas = np.clip(thetas, lo, hi)
        bounds = [(None, None)] * (M * D) + list(zip(lo.ravel(), hi.ravel(), strict=True))
        p0 = np.concatenate([Xu0.ravel(), thetas.ravel()])
        counter = {"jitter": 0}

        def obj(p):
            try:
                v, g, n = fast.sparse_objective(p, X, Y, M, self.method, self.jitter, floors,
                                                penalty)
            except FactorizationError:
                return 1e25, np.zeros_like(p)
            if not np.isfinite(v) or not np.all(np.isfinite(g)):
                return 1e25, np.zeros_like(p)
            counter["jitter"] += n
            return v, g

        with threadpool_limits(limits=1, user_api="blas"):
            f0, _ = obj(p0)
            iterations, message = 0, "not run (max_iter_sparse = 0)"
            p, fval = p0, f0
            if self.max_iter_sparse > 0:
                res = scipy.optimize.minimize(obj, p0, jac=True, method="L-BFGS-B",
                                              bounds=bounds,
                                              options={"maxiter": self.max_iter_sparse})
                iterations, message = int(res.nit), str(res.message)
                if float(res.fun) < f0:
                    p, fval = res.x, float(res.fun)
            if fval >= 1e25:
                raise FactorizationError("sparse GP fit: the pseudo-input kernel matrix could "
                                         "not be factorised at the initial point")
            Xu = p[:M * D].reshape(M, D).copy()
            th = p[M * D:].reshape(E, D + 2)
            ell = np.exp(th[:, :D])
            sf2 = np.exp(2.0 * th[:, D])
            sn2 = np.exp(2.0 * th[:, D + 1]) + floors
            nlml = [fast.nlml_and_grad(Xu, th[a], X, Y[:, a], self.method, self.jitter,
                                       floors[a])[0] for a in range(E)]
            n_jit = self._set_sparse(X.copy(), Y.copy(), Xu, ell, sf2, sn2)
        t2 = time.perf_counter()
        self.fit_info = {"sparse": True, "method": self.method, "n_inducing": M,
                         "objective_initial": float(f0), "objective": float(fval),
                         "nlml": [float(v) for v in nlml], "iterations": iterations,
                         "optimizer_message": message,
                         "subset_gp_objective": [float(v) for v in gp.fit_info["objective"]],
                         "jitter_escalations": int(n_jit),
                         "jitter_escalations_during_fit": int(counter["jitter"]),
                         "seconds_subset_gp": t1 - t0, "seconds_sparse": t2 - t1,
                         "seconds": t2 - t0, "trained": True}
        return self

    # ---- prediction -------------------------------------------------------------------------
    def predict(self, X, include_noise: bool = False):
        """Latent predictive ``(mean [N*, E], var [N*, E])`` at ``X [N*, D]``;
        ``include_noise=True`` adds the noise variance."""
        self._require_fitted()
        if self._exact is not None:
            return self._exact.predict(X, include_noise=include_noise)
        X = validation.as_float_array(X, "X", shape=(None, self._X.shape[1]))
        mean, var = fast.predict_point(X, self._Xu, self._beta, self._Lm, self._La, self._ell,
                                       self._sf2)
        if include_noise:
            var = var + self._sn2[None, :]
        return mean, var

    def predict_moments(self, m, S):
        """Exact moments of the (sparse) predictive latent ``f(x)`` for ``x ~ N(m [D], S)``:
        ``(M [E], S [E, E], C [D, E] = Cov[x, f(x)])``. Differentiable by autograd w.r.t.
        ``m`` and ``S`` (the custom VJP of ``se_moments``)."""
        self._require_fitted()
        if self._exact is not None:
            return self._exact.predict_moments(m, S)
        m, S = validation.check_mean_cov(m, S, dim=self._X.shape[1], name="input")
        return se_moments(m, S, self._Xu, self._beta, self._ell, self._sf2, self._W,
                          roots=self._roots)

    def moment_kernel(self):
        """:meth:`predict_moments` as the rollout engine's numpy kernels: the exact GP's while
        the data fit, else :func:`~pilco_agent.models.gp.fast.se_moment_kernels` on
        ``(Xu, beta, W)``."""
        self._require_fitted()
        if self._exact is not None:
            return self._exact.moment_kernel()
        return se_moment_kernels(self._Xu, self._beta, self._ell, self._sf2, self._W,
                                 roots=self._roots)

    def predict_moments_reference(self, m, S):
        """:meth:`predict_moments` by the plain ``autograd.numpy`` statements (sparse:
        :func:`~pilco_agent.models.sparse_gp.maths.moments_reference`, from the training data
        with explicit inverses; exact: the GP's): the oracle of the fast path."""
        self._require_fitted()
        if self._exact is not None:
            return self._exact.predict_moments_reference(m, S)
        m, S = validation.check_mean_cov(m, S, dim=self._X.shape[1], name="input")
        return maths.moments_reference(m, S, self._X, self._Y, self._Xu, self._ell, self._sf2,
                                       self._sn2, self.method, self.jitter)

    # ---- persistence ------------------------------------------------------------------------
    def get_config(self) -> dict:
        return {"n_inducing": self.n_inducing, "method": self.method,
                "n_restarts": self.n_restarts, "noise_floor": self.noise_floor,
                "max_iter": self.max_iter, "max_iter_sparse": self.max_iter_sparse,
                "jitter": self.jitter, "snr_penalty": self.snr_penalty, "seed": self.seed}

    def get_arrays(self) -> dict:
        """Training data and hyper-parameters; the sparse model adds ``inducing_inputs``."""
        self._require_fitted()
        if self._exact is not None:
            return self._exact.get_arrays()
        return {"X": self._X.copy(), "Y": self._Y.copy(), "inducing_inputs": self._Xu.copy(),
                "lengthscales": self._ell.copy(), "signal_variance": self._sf2.copy(),
                "noise_variance": self._sn2.copy()}

    @classmethod
    def from_saved(cls, config: dict, arrays: dict) -> SparseGPModel:
        missing = {"X", "Y", "lengthscales", "signal_variance", "noise_variance"} - set(arrays)
        if missing:
            raise ValueError(f"arrays is missing {sorted(missing)}")
        if "inducing_inputs" in arrays:
            return cls.from_hyperparameters(arrays["X"], arrays["Y"], arrays["inducing_inputs"],
                                            arrays["lengthscales"], arrays["signal_variance"],
                                            arrays["noise_variance"], **config)
        model = cls(**config)
        gp_keys = ("X", "Y", "lengthscales", "signal_variance", "noise_variance")
        model._exact = GPModel.from_saved(dict(model._gp_kwargs),
                                          {k: arrays[k] for k in gp_keys})
        model.fit_info = {**model._exact.fit_info, "sparse": False, "method": "exact",
                          "n_inducing": model.n_inducing}
        return model
