"""pilco-agent: data-efficient, uncertainty-aware model-based reinforcement learning.

Importing the package registers the Gymnasium environments (``pilco/PendulumODE-v0``).
"""
import logging

__version__ = "0.1.0"

# Library convention: log records (e.g. Cholesky jitter escalations) reach the user only when
# they configure logging; ``PilcoAgent(verbose=2)`` attaches a handler itself.
logging.getLogger("pilco_agent").addHandler(logging.NullHandler())

from pilco_agent import envs as _envs  # noqa: F401,E402  (registers the environments)
from pilco_agent.agent import PilcoAgent  # noqa: E402

__all__ = ["PilcoAgent", "__version__"]
