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
  and ``S`` (write it with ``autograd.numpy``).
* Persistence without pickle: ``get_config()`` returns JSON-able constructor settings,
  ``get_arrays()`` a dict of numpy arrays holding the fitted state; ``from_saved(config,
  arrays)`` rebuilds an identical fitted model.
* ``fit_info``: a dict of figures about the last fit (e.g. log marginal likelihood, restarts,
  jitter escalations) for the agent's logger; JSON-able values only.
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
    def fit(self, X, Y, rng: np.random.Generator | None = None) -> "DynamicsModel":
        """Fit to ``X [N, D]``, ``Y [N, E]``; ``rng`` drives restarts and shuffles."""

    @abstractmethod
    def predict(self, X, include_noise: bool = False):
        """Point predictions: ``(mean [N, E], var [N, E])``."""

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
    def from_saved(cls, config: dict, arrays: dict) -> "DynamicsModel":
        """Rebuild a fitted model from ``get_config()`` and ``get_arrays()``."""

    def _require_fitted(self):
        if not self.is_fitted:
            raise NotFittedError(f"{type(self).__name__} is not fitted: call fit(X, Y) first")


class ReferenceMoments:
    """A fitted model seen through its plain ``autograd.numpy`` moment statements.

    ``PBPModel`` and ``ConvolutionProcessModel`` compute ``predict_moments`` by a numpy kernel
    with a hand-written reverse mode and keep the same maths, written plainly, as
    ``_predict_moments_reference``; this view exposes that statement as ``predict_moments``
    (with ``input_dim`` and ``output_dim``), so a whole propagation can be run on it. It is the
    oracle the fast paths are tested and benchmarked against.
    """

    def __init__(self, model):
        if not callable(getattr(model, "_predict_moments_reference", None)):
            raise TypeError(f"{type(model).__name__} has no reference moment statements")
        self.model = model
        self.input_dim, self.output_dim = model.input_dim, model.output_dim

    def predict_moments(self, m, S):
        return self.model._predict_moments_reference(m, S)
