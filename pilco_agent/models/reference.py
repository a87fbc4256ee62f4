"""A fitted dynamics model seen through its oracle, for whole-rollout comparisons."""
from __future__ import annotations

from pilco_agent.models.base import DynamicsModel

__all__ = ["ReferenceMoments"]


class ReferenceMoments:
    """``model`` with :meth:`~pilco_agent.models.base.DynamicsModel.predict_moments_reference`
    (the plain ``autograd.numpy`` statement) as its ``predict_moments``.

    Exposes ``predict_moments``, ``input_dim``, ``output_dim``, ``noise_variance`` (the
    rollout's state noise floor) and ``moment_kernel() -> None`` (the engine traces the
    reference statement, never the fast kernels), so a whole propagation can run
    on it: the oracle the fast paths are tested and benchmarked against
    (``tests/test_cp_vjp.py``, ``benchmarks/bench_pbp_rollout.py``, ...).
    """

    def __init__(self, model: DynamicsModel):
        if not isinstance(model, DynamicsModel):
            raise TypeError(f"ReferenceMoments needs a DynamicsModel, got {type(model).__name__}")
        self.model = model
        self.input_dim, self.output_dim = model.input_dim, model.output_dim

    def predict_moments(self, m, S):
        return self.model.predict_moments_reference(m, S)

    @property
    def noise_variance(self):
        """The wrapped model's ``noise_variance [E]`` (the same floor as the fast path's)."""
        return self.model.noise_variance

    def moment_kernel(self):
        """``None``: the engine runs :meth:`predict_moments` (the reference) under a trace."""
        return None
