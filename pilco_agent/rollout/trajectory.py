"""What a rollout reports (:class:`Trajectory`) and the check of each predicted state."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pilco_agent.costs.base import objective
from pilco_agent.validation import psd_within_roundoff


class CovarianceError(np.linalg.LinAlgError):
    """A rollout's predicted state distribution is not finite or its covariance is not
    positive semi-definite beyond round-off
    (:func:`~pilco_agent.validation.psd_within_roundoff`); ``step`` is the step (1-based) of
    the first such state, ``None`` where unknown."""

    def __init__(self, message: str, step: int | None = None):
        super().__init__(message)
        self.step = step


def check_state(t: int, m, S, model, context: str = "") -> None:
    """Raise :class:`CovarianceError` naming the model, ``context`` (e.g. the agent's
    iteration) and step ``t`` unless ``m [D]`` is finite and ``S [D, D]`` finite and PSD (up to
    the round-off allowance of :func:`~pilco_agent.validation.psd_within_roundoff`, no margin).

    A guard: with the rollout's measurement-noise floor
    (:func:`~pilco_agent.rollout.maths.state_noise_floor`) every predicted state of the models
    here has eigenvalues ``>= sigma^2 > 0``; it fires on a model whose own moments are broken
    (a predictive covariance that is not PSD)."""
    where = (f"{context}: " if context else "") + (f"the {type(model).__name__} rollout's "
                                                   f"predicted state at step {t}")
    if not (np.all(np.isfinite(m)) and np.all(np.isfinite(S))):
        raise CovarianceError(f"{where} is not finite (mean {np.asarray(m).tolist()}); the "
                              f"model's moments broke down", step=t)
    lam = np.linalg.eigvalsh(0.5 * (S + np.transpose(S)))
    if not psd_within_roundoff(lam[0], lam[-1]):
        raise CovarianceError(f"{where} has a covariance that is not positive semi-definite "
                              f"(eigenvalues {lam[0]:.3g} ... {lam[-1]:.3g}); the model's "
                              f"predictive covariance is numerically broken (a larger noise "
                              f"floor or jitter may help)", step=t)


@dataclass(frozen=True)
class Trajectory:
    """Predicted state distributions of one rollout from one start.

    ``means [T+1, D]``, ``covs [T+1, D, D]`` (index 0 is the start); per-step cost moments
    ``cost_mean [T]``, ``cost_var [T]`` of states ``1..T``; the control moments
    ``action_means [T, U]``, ``action_covs [T, U, U]`` of steps ``0..T-1``;
    ``value`` the objective ``sum_t discount^(t-1) (E[c_t] + b sqrt(Var[c_t]))`` of the
    rollout's ``exploration`` ``b`` and ``discount``, as the same forward pass that
    :func:`~pilco_agent.rollout.expected_return` differentiates computed it.
    """

    means: np.ndarray
    covs: np.ndarray
    cost_mean: np.ndarray
    cost_var: np.ndarray
    action_means: np.ndarray
    action_covs: np.ndarray
    value: float
    exploration: float = 0.0
    discount: float = 1.0

    @property
    def horizon(self) -> int:
        return int(self.cost_mean.shape[0])

    def objective(self, exploration: float | None = None, discount: float | None = None) -> float:
        """``sum_t discount^(t-1) objective(E[c_t], Var[c_t], exploration)`` from the reported
        per-step cost moments (default: the rollout's own settings, which gives ``value``
        up to the order of summation)."""
        b = self.exploration if exploration is None else float(exploration)
        g = self.discount if discount is None else float(discount)
        per_step = np.array([objective(c, v, b)
                             for c, v in zip(self.cost_mean, self.cost_var, strict=False)],
                            dtype=float)
        return float(np.sum(g ** np.arange(self.horizon) * per_step))
