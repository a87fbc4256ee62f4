"""pilco-agent: data-efficient, uncertainty-aware model-based reinforcement learning.

Importing the package registers the Gymnasium environments (``pilco/PendulumODE-v0``).
"""
__version__ = "0.1.0"

from pilco_agent import envs as _envs  # noqa: F401,E402  (registers the environments)
from pilco_agent.agent import PilcoAgent  # noqa: E402

__all__ = ["PilcoAgent", "__version__"]
