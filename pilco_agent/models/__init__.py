"""Dynamics models behind one interface (see :mod:`pilco_agent.models.base`)."""
from pilco_agent.models.base import DynamicsModel, NotFittedError

__all__ = ["DynamicsModel", "NotFittedError"]
