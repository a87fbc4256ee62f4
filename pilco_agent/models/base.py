"""The one interface every dynamics model implements.

Conventions (shared by ``GPModel``, ``PBPModel`` and ``ConvolutionProcessModel``):

* Training data: ``X [N, D]`` model inputs (state features and controls, already expanded by the
  caller, e.g. ``[angular velocity, sin(angle), cos(angle), u]`` for the pendulum) and
  ``Y [N, E]`` targets (state *differences* ``x_{t+1} - x_t``).
* ``predict(X) -> (mean [N, E], var [N, E])``: moments of the *latent* function ``f(X)`` at point
  inputs, without observation noise (``include_noise=True`` adds it).
* ``predict_moments(m [D], S [D, D]) -> (M [E], S [E, E], C [D, E])`` for a Gaussian input
  ``x ~ N(m, S)``: the mean and full covariance of ``f(x)`` (latent, cross-output terms included)
  and the input-output covariance ``C = Cov[x, f(x)]`` itself -- *not* ``S^-1 Cov[x, f(x)]`` as
  in the original PILCO code. It must be differentiable by ``autograd`` with respect to ``m``
  and ``S``: written with ``autograd.numpy``, or as numpy kernels with a hand-written reverse
  mode wrapped by :func:`pilco_agent.autodiff.fused_primitive` (or
  :func:`~pilco_agent.autodiff.plan_moments`), as every model here does.
* ``predict_moments_reference(m, S)``: the same moments through the model's plain
  ``autograd.numpy`` statement (its package's ``maths`` module), the oracle the fast path is
  tested against (``tests/contracts.py``); :class:`pilco_agent.models.reference.ReferenceMoments`
  shows a model through it.
* Persistence without pickle: ``get_config()`` returns JSON-able constructor settings,
  ``get_arrays()`` a dict of numpy arrays holding the fitted state; ``from_saved(config,
  arrays)`` rebuilds an identical fitted model.
* ``fit_info``: a dict of figures about the last fit (e.g. log marginal likelihood, restarts,
  jitter escalations) for the agent's logger; JSON-able values only.

A new model is one package ``models/<name>/`` (``maths.py`` the readable statement, ``fast.py``
the kernels, ``model.py`` the class), one line in :mod:`pilco_agent.registry` and one subclass of
``tests.contracts.DynamicsModelContract``.
"""
from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np


class NotFittedError(RuntimeError):
    """Raised when a model is asked for predictions before ``fit``."""


class DynamicsModel(ABC):
    """Probabilistic model of state differences, ``Delta = f(x~) + noise``."""

    #: short name used by the agent's string aliases and in archives
    name: str = "model"

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        # a kernel states its class' predict_moments: a subclass that changes the moments
        # without declaring its own kernel is run under a trace instead
        if "predict_moments" in cls.__dict__ and "moment_kernel" not in cls.__dict__:
            cls.moment_kernel = DynamicsModel.moment_kernel

    def __init__(self):
        self.fit_info: dict = {}

    @property
    @abstractmethod
    def is_fitted(self) -> bool:
        """Whether ``fit`` (or ``from_saved``) has run."""

    @property
    @abstractmethod
    def input_dim(self) -> int:
        """``D``, the number of model inputs."""

    @property
    @abstractmethod
    def output_dim(self) -> int:
        """``E``, the number of outputs."""

    @abstractmethod
    def fit(self, X, Y, rng: np.random.Generator | None = None) -> DynamicsModel:
        """Fit to ``X [N, D]``, ``Y [N, E]``; ``rng`` drives restarts and shuffles."""

    @abstractmethod
    def predict(self, X, include_noise: bool = False):
        """Point predictions: ``(mean [N, E], var [N, E])``."""

    def predict_mean(self, X) -> np.ndarray:
        """Mean of the point predictions ``[N, E]`` at ``X [N, D]`` (a model may skip the
        variances here; the default calls :meth:`predict`)."""
        return self.predict(X)[0]

    @abstractmethod
    def predict_moments(self, m, S):
        """Gaussian input ``N(m [D], S [D, D])`` -> ``(M [E], S [E, E], C [D, E])``."""

    @abstractmethod
    def get_config(self) -> dict:
        """JSON-able constructor settings."""

    @abstractmethod
    def get_arrays(self) -> dict:
        """Fitted state as ``{name: np.ndarray}`` (numeric dtypes only)."""

    @classmethod
    @abstractmethod
    def from_saved(cls, config: dict, arrays: dict) -> DynamicsModel:
        """Rebuild a fitted model from ``get_config()`` and ``get_arrays()``."""

    @property
    def noise_variance(self) -> np.ndarray:
        """Observation-noise variance of the targets ``[E]`` (target units), as fitted.

        The rollout adds half of it to every predicted state covariance
        (:func:`pilco_agent.rollout.maths.state_noise_floor`: a state is never more certain than
        the measurement noise). A model that does not override it is taken as noise-free (no
        floor) and must then keep its predicted covariances PSD itself."""
        return np.zeros(self.output_dim)

    def moment_kernel(self):
        """Optional numpy kernels of :meth:`predict_moments` for the rollout engine:
        ``(forward, backward)`` with the contract of
        :func:`pilco_agent.models.gp.fast.se_moment_kernels` (no autograd trace per step, no input
        checks), or ``None`` (the default): the engine runs ``predict_moments`` under a trace."""
        return None

    def predict_moments_reference(self, m, S):
        """:meth:`predict_moments` through the plain ``autograd.numpy`` statement (the oracle).

        A model whose ``predict_moments`` is itself the plain statement has no separate one."""
        raise NotImplementedError(f"{type(self).__name__} has no reference moment statement")

    def _require_fitted(self):
        if not self.is_fitted:
            raise NotFittedError(f"{type(self).__name__} is not fitted: call fit(X, Y) first")
