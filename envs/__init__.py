"""Gymnasium environments of pilco-agent, installed as ``pilco_agent.envs``.

Importing this package (``import pilco_agent`` does it) registers:

- ``pilco/PendulumODE-v0``: :class:`~pilco_agent.envs.pendulum.PendulumODEEnv`, the thesis'
  pendulum (eq. 4.1), 40 steps of 0.1 s per episode by default.

Gymnasium's ``"module:Id"`` form works too:
``gymnasium.make("pilco_agent.envs:pilco/PendulumODE-v0")`` or
``gymnasium.make("pilco_agent:pilco/PendulumODE-v0")``.
"""
import gymnasium as _gym
from pilco_agent.envs.pendulum import (
    PendulumODEEnv,
    PendulumParams,
    pendulum_cost,
    pendulum_delta,
    pendulum_dynamics,
    pendulum_energy,
    pendulum_step,
    tip_distance,
)

PENDULUM_ID = "pilco/PendulumODE-v0"

__all__ = [
    "PENDULUM_ID",
    "PendulumODEEnv",
    "PendulumParams",
    "pendulum_cost",
    "pendulum_delta",
    "pendulum_dynamics",
    "pendulum_energy",
    "pendulum_step",
    "tip_distance",
]

if PENDULUM_ID not in _gym.registry:  # importing twice (e.g. module reload) must not warn
    _gym.register(
        id=PENDULUM_ID,
        entry_point="pilco_agent.envs.pendulum:PendulumODEEnv",
        max_episode_steps=40,
    )
