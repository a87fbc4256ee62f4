"""The policy interface: ``u = u_max * sin(pi~(x; psi))``.

Every policy holds its parameters ``psi`` as a flat vector for the optimiser
(``get_params``/``set_params``) and offers

* ``act(x [P] or [N, P]) -> u [U] or [N, U]`` for points, always inside ``[-u_max, u_max]``;
* ``moments(m [P], S [P, P], params=None) -> (mu_u [U], S_u [U, U], C_xu [P, U])`` for a Gaussian
  input, ``C_xu = Cov[x, u]``; with ``params`` given (possibly an autograd box) the moments are
  those of the policy with these parameters, which is how the rollout is differentiated.

How the rollout engine computes a policy's moments is stated by the class, never guessed from
which methods it overrides: with :attr:`Policy.squashed_moments` true (the default) the moments
*are* ``u_max sin`` of :meth:`Policy._preliminary_moments`, and the engine differentiates the
squashing by its hand-written kernel; with it false the engine (and the reference maths) call
:meth:`Policy.moments` itself as a black box. A subclass that overrides ``moments`` gets
``squashed_moments = False`` automatically, so its own maths is what runs; declaring
``squashed_moments = True`` next to an overridden ``moments`` is a contradiction and raises
``TypeError`` when the class is created.

``P`` is the policy's input dimension (for the pendulum: ``[angular velocity, sin, cos]``).
"""
from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from pilco_agent.moments import squash_moments
from pilco_agent.validation import as_float_array


class Policy(ABC):
    """Base class: parameter vector handling, squashing and point/batch dispatch."""

    name = "policy"
    #: ``moments`` is ``u_max sin`` of ``_preliminary_moments`` (see the module docstring)
    squashed_moments: bool = True
    #: optional numpy kernels of :meth:`_preliminary_moments` for the rollout engine: a
    #: method returning ``(forward, backward)`` (the contract is
    #: :meth:`pilco_agent.policies.RBFPolicy.preliminary_kernel`); ``None``: the engine runs
    #: ``_preliminary_moments`` under an autograd trace
    preliminary_kernel = None

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "moments" not in cls.__dict__:
            return
        if cls.__dict__.get("squashed_moments") is True:
            raise TypeError(f"{cls.__name__} overrides Policy.moments and declares "
                            f"squashed_moments = True: the rollout engine would ignore the "
                            f"override; override _preliminary_moments instead, or drop the "
                            f"declaration (the engine then calls {cls.__name__}.moments)")
        cls.squashed_moments = False

    def __init__(self, input_dim: int, action_dim: int, u_max):
        if int(input_dim) < 1 or int(action_dim) < 1:
            raise ValueError(
                f"input_dim and action_dim must be >= 1, got {input_dim}, {action_dim}")
        self.input_dim = int(input_dim)
        self.action_dim = int(action_dim)
        u_max = as_float_array(u_max, "u_max") * np.ones(self.action_dim)
        if u_max.shape != (self.action_dim,) or np.any(u_max <= 0):
            raise ValueError(f"u_max must be positive with {self.action_dim} entries, got {u_max}")
        self.u_max = u_max
        self._params = np.zeros(self.n_params)

    # -- parameters -------------------------------------------------------------------------
    @property
    @abstractmethod
    def n_params(self) -> int:
        """Length of the flat parameter vector."""

    def get_params(self) -> np.ndarray:
        return self._params.copy()

    def set_params(self, params) -> None:
        params = as_float_array(params, "params", shape=(self.n_params,))
        self._params = params.copy()

    @abstractmethod
    def initialize(self, rng: np.random.Generator, m=None, S=None) -> None:
        """Draw fresh parameters (``m``, ``S``: the input distribution, used by RBF centres)."""

    # -- the unsquashed map -----------------------------------------------------------------
    @abstractmethod
    def _preliminary(self, X, params):
        """``pi~(X)`` for points ``X [N, P]`` -> ``[N, U]``."""

    @abstractmethod
    def _preliminary_moments(self, m, S, params):
        """Moments of ``pi~(x)``: ``(mu [U], S [U, U], Cov[x, pi~] [P, U])``. ``params`` is
        what :meth:`prepare` returned."""

    def prepare(self, params):
        """Work that depends on the parameters only, done once per rollout (default: none)."""
        return params

    # -- public -----------------------------------------------------------------------------
    def act(self, x, params=None):
        """Squashed action for one input ``[P]`` or a batch ``[N, P]``."""
        params = self._params if params is None else params
        x = as_float_array(x, "x")
        single = x.ndim == 1
        X = x[None, :] if single else x
        if X.ndim != 2 or X.shape[1] != self.input_dim:
            raise ValueError(f"policy input must have shape [{self.input_dim}] or "
                             f"[N, {self.input_dim}], got {list(x.shape)}")
        u = self.u_max * np.sin(self._preliminary(X, params))
        return u[0] if single else u

    def moments(self, m, S, params=None, prepared=None):
        """Moments of the squashed action for ``x ~ N(m [P], S [P, P])``; ``prepared`` (from
        :meth:`prepare`) saves recomputing parameter-only work at every step of a rollout.
        Returns ``(mu_u [U], S_u [U, U], Cov[x, u] [P, U])``."""
        if prepared is None:
            prepared = self.prepare(self._params if params is None else params)
        mu_a, S_a, C_xa = self._preliminary_moments(m, S, prepared)
        return squash_moments(mu_a, S_a, C_xa, self.u_max)

    def get_config(self) -> dict:
        return {"input_dim": self.input_dim, "action_dim": self.action_dim,
                "u_max": self.u_max.tolist()}

    def get_arrays(self) -> dict:
        return {"params": self.get_params()}

    @classmethod
    def from_saved(cls, config: dict, arrays: dict) -> Policy:
        policy = cls(**config)
        policy.set_params(arrays["params"])
        return policy

