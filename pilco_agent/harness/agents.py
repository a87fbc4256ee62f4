"""The agents the harness compares, built from a kind name, a seed and keyword overrides.

Kinds (``AGENT_KINDS``):

================================  ==============================================================
``pilco-<alias>``                 :class:`~pilco_agent.PilcoAgent` with ``dynamics="<alias>"``,
                                  one kind for every dynamics alias of
                                  :data:`pilco_agent.registry.DYNAMICS` (``pilco-gp``,
                                  ``pilco-pbp-full``, ``pilco-pbp-diagonal``, ``pilco-cp``, ...;
                                  a model added to the registry is a harness kind at once)
``sac``, ``td3``, ``ppo``         stable-baselines3, hyper-parameters in :data:`SB3_HYPERPARAMS`
``sac-hur``                       SAC with a high update ratio: 20 gradient steps per env step
``tqc``, ``crossq``               sb3-contrib's TQC and CrossQ (the ``contrib`` extra)
================================  ==============================================================

PILCO kinds take :class:`~pilco_agent.PilcoAgent` keyword arguments as overrides (e.g.
``{"horizon": 10, "opt_max_iter": 3, "dynamics_kwargs": {"n_restarts": 0}}``; the registry
variant's own constructor keywords, e.g. ``propagation="diagonal"`` of ``pbp-diagonal``, stay
under a ``dynamics_kwargs`` override). SB3 kinds take constructor keyword arguments of the
algorithm, plus ``noise_std`` for TD3's Gaussian action noise.

**SB3 hyper-parameters.** The starting point is rl-baselines3-zoo's ``Pendulum-v1`` entries.
``Pendulum-v1`` steps 0.05 s with 200-step (10 s) episodes; our pendulum steps 0.1 s with 40-step
(4 s) episodes. What was adapted, and why:

* discount per step ``gamma -> gamma^2``: the same discount per *second* (SAC 0.99 -> 0.98,
  TD3 0.98 -> 0.96, PPO 0.9 -> 0.81);
* counts that are really durations are halved: PPO's ``sde_sample_freq`` 4 -> 2 steps;
* TD3's ``learning_starts`` 10000 -> 1000 steps (the zoo's 10000 are 50 ``Pendulum-v1``
  episodes; our budgets are a few thousand steps, and 1000 steps are 25 of our episodes, 100 s);
* TD3's action noise ``std`` 0.1 for ``u_max = 2`` is scaled to ``u_max = 2.5``: 0.125;
* PPO runs one environment (the zoo used 4) so that every agent's interaction is counted on one
  clock; ``n_steps = 1024`` per update as in the zoo (per environment);
* observations for SB3 are ``[cos(angles), sin(angles), other dimensions]`` (for the pendulum
  ``[cos theta, sin theta, omega]``, the layout of ``Pendulum-v1``, by
  :class:`AngleFeatureObservation`, with the angles the env's :class:`~pilco_agent.task.TaskSpec`
  declares): the raw, unwrapped angle of our env grows without bound and a neural network
  cannot generalise over it. PILCO does the same expansion inside its model and policy (in the
  order ``[x, sin, cos]`` of :mod:`pilco_agent.moments`);
* TQC and CrossQ take the zoo's pendulum entries (TQC ``Pendulum-v0``, its newest pendulum
  entry: ``learning_rate=1e-3``, ``use_sde=True``, ``train_freq=gradient_steps=64``, nets
  64x64, ``log_std_init=-2``; CrossQ ``Pendulum-v1``: ``policy_delay=2``, nets 256x256 for
  actor and critic instead of sb3-contrib's MuJoCo default critic of 2048x2048, which trained
  at 4.8 steps/s here (the zoo's: 14.7, on a busier machine) and, on seed 200, never swung the
  pendulum up within 5000 steps);
  ``train_freq=64`` is an update schedule (one update per step on average), not a duration,
  so it is kept (SB3 collects whole 64-step rollouts, so a TQC run may overshoot its budget
  by up to 63 steps; the record's ``timesteps`` are the steps it took);
* everything else is the zoo's / SB3's default (SAC: ``learning_rate=1e-3``, nets 256x256,
  buffer 1e6, batch 256, ``learning_starts=100``; TD3: ``learning_rate=1e-3``, nets [400, 300],
  buffer 2e5, ``train_freq=gradient_steps=1``; PPO: ``learning_rate=1e-3``,
  ``gae_lambda=0.95``, ``n_epochs=10``, ``clip_range=0.2``, ``use_sde=True``,
  ``ent_coef=0``). ``device="cpu"``.

**Why SB3's feature order differs from PILCO's.** The two expansions never meet: PILCO's
``[x, sin, cos]`` is internal to its models, policies and costs; the SB3 wrapper only decides
the order of a neural network's inputs, which changes no statistic of the results (the
initial weights are exchangeable) but does change every seeded SB3 run. Keeping
``Pendulum-v1``'s order keeps the recorded SB3 runs (``docs/reproduction``) reproducible bit
for bit, and their result-file keys (which do not encode the observation layout) valid for
``reproduce --report-only`` and for resuming a sweep without mixing two layouts.
"""
from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np

from pilco_agent import registry
from pilco_agent.task import task_spec_of

#: prefix of the PILCO kinds: ``"pilco-" + alias`` for every registry dynamics alias
PILCO_PREFIX = "pilco-"


def pilco_kinds() -> dict[str, dict]:
    """``{"pilco-<alias>": {"dynamics": alias}}`` for every dynamics alias of the registry (at
    call time, so a model registered later is included)."""
    return {PILCO_PREFIX + alias: {"dynamics": alias} for alias in registry.names("dynamics")}


#: the PILCO kinds when the harness was imported (see :func:`pilco_kinds`)
PILCO_KINDS = pilco_kinds()

#: stable-baselines3 settings per kind (see the module docstring for what was adapted)
SB3_HYPERPARAMS = {
    "sac": {"policy": "MlpPolicy", "learning_rate": 1e-3, "gamma": 0.98},
    "td3": {"policy": "MlpPolicy", "learning_rate": 1e-3, "gamma": 0.96, "buffer_size": 200_000,
            "learning_starts": 1000, "train_freq": 1, "gradient_steps": 1,
            "policy_kwargs": {"net_arch": [400, 300]}, "noise_std": 0.125},
    "ppo": {"policy": "MlpPolicy", "n_steps": 1024, "gae_lambda": 0.95, "gamma": 0.81,
            "n_epochs": 10, "ent_coef": 0.0, "learning_rate": 1e-3, "clip_range": 0.2,
            "use_sde": True, "sde_sample_freq": 2},
    # the usual high-update-ratio variant (the UTD of DroQ/REDQ): SAC's settings, 20 updates
    # per environment step
    "sac-hur": {"policy": "MlpPolicy", "learning_rate": 1e-3, "gamma": 0.98, "train_freq": 1,
                "gradient_steps": 20},
    # the zoo's TQC Pendulum-v0 (its newest pendulum entry) and CrossQ Pendulum-v1 entries,
    # the discount per second kept as for SAC (0.99 -> 0.98)
    "tqc": {"policy": "MlpPolicy", "learning_rate": 1e-3, "gamma": 0.98, "use_sde": True,
            "train_freq": 64, "gradient_steps": 64,
            "policy_kwargs": {"log_std_init": -2, "net_arch": [64, 64]}},
    "crossq": {"policy": "MlpPolicy", "gamma": 0.98, "policy_delay": 2,
               "policy_kwargs": {"net_arch": [256, 256]}},
}

#: the class behind each SB3 kind: ``(module, class name, the policy module it saves)``
SB3_CLASSES = {
    "sac": ("stable_baselines3", "SAC", "stable_baselines3.sac.policies"),
    "sac-hur": ("stable_baselines3", "SAC", "stable_baselines3.sac.policies"),
    "td3": ("stable_baselines3", "TD3", "stable_baselines3.td3.policies"),
    "ppo": ("stable_baselines3", "PPO", "stable_baselines3.common.policies"),
    "tqc": ("sb3_contrib", "TQC", "sb3_contrib.tqc.policies"),
    "crossq": ("sb3_contrib", "CrossQ", "sb3_contrib.crossq.policies"),
}


def sb3_class(kind: str):
    """The stable-baselines3 (or sb3-contrib) class of an SB3 kind; ``ImportError`` naming
    the extra when sb3-contrib is missing."""
    import importlib
    module, name, _ = SB3_CLASSES[kind]
    try:
        return getattr(importlib.import_module(module), name)
    except ImportError as exc:
        raise ImportError(f"the agent kind {kind!r} needs {module} "
                          f"(pip install 'pilco-agent[contrib]'): {exc}") from None

SB3_KINDS = tuple(SB3_HYPERPARAMS)
#: every kind when the harness was imported (see :func:`agent_kinds`)
AGENT_KINDS = tuple(PILCO_KINDS) + SB3_KINDS


def agent_kinds() -> tuple[str, ...]:
    """Every agent kind: the PILCO kinds of the registry (now), then the SB3 kinds."""
    return tuple(pilco_kinds()) + SB3_KINDS


def check_kind(kind: str) -> str:
    """``kind`` if it is an agent kind, else a ``ValueError`` listing the kinds."""
    kinds = agent_kinds()
    if kind not in kinds:
        raise ValueError(f"unknown agent kind {kind!r}; choose one of {list(kinds)}")
    return kind


def is_pilco(kind: str) -> bool:
    """Whether ``kind`` is a PILCO kind (``ValueError`` if it is no kind at all)."""
    return check_kind(kind) not in SB3_KINDS


def pilco_settings(kind: str, overrides: dict | None = None) -> dict:
    """PilcoAgent keyword arguments of ``kind`` with ``overrides`` (everything replaced; the
    registry variant's own model keywords are applied by the registry under
    ``dynamics_kwargs``)."""
    if not is_pilco(kind):
        raise ValueError(f"{kind!r} is not a PILCO kind")
    base = copy.deepcopy(pilco_kinds()[kind])
    base.update(copy.deepcopy(dict(overrides or {})))
    return base


def sb3_settings(kind: str, overrides: dict | None = None) -> dict:
    """SB3 constructor settings of ``kind`` with ``overrides`` (``policy_kwargs`` merged)."""
    if is_pilco(kind):
        raise ValueError(f"{kind!r} is not a stable-baselines3 kind")
    base = copy.deepcopy(SB3_HYPERPARAMS[kind])
    over = copy.deepcopy(dict(overrides or {}))
    pk = {**base.get("policy_kwargs", {}), **over.pop("policy_kwargs", {})}
    base.update(over)
    if pk:
        base["policy_kwargs"] = pk
    return base


def _spec_angle_dims(env) -> tuple[int, ...]:
    spec = task_spec_of(env)
    return () if spec is None else spec.angle_dims


class AngleFeatureObservation(gym.ObservationWrapper):
    """Replaces the angles of the observation by their cosines and sines:
    ``x [D]`` -> ``[cos(x[A]), sin(x[A]), x[rest]]`` (``A``: angle dimensions; the
    pendulum's ``[omega, theta]`` becomes ``[cos theta, sin theta, omega]``, ``Pendulum-v1``'s
    layout; see the module docstring for why SB3 keeps this order).

    The angle dimensions are the env's :class:`~pilco_agent.task.TaskSpec` ``angle_dims``
    unless given. ``info`` passes through unchanged; the evaluation reads the raw states from
    :class:`RawObservationInfo` underneath.
    """

    def __init__(self, env, angle_dims=None):
        super().__init__(env)
        if angle_dims is None:
            angle_dims = _spec_angle_dims(env)
        D = env.observation_space.shape[0]
        self.angle_dims = [int(a) for a in angle_dims]
        if any(not 0 <= a < D for a in self.angle_dims):
            raise ValueError(f"angle dimensions {self.angle_dims} outside the {D}-D observation")
        self.other_dims = [i for i in range(D) if i not in self.angle_dims]
        n = 2 * len(self.angle_dims) + len(self.other_dims)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(n,), dtype=np.float32)

    def observation(self, obs):
        obs = np.asarray(obs, dtype=float)
        a = obs[self.angle_dims]
        return np.concatenate([np.cos(a), np.sin(a), obs[self.other_dims]]).astype(np.float32)


class RawObservationInfo(gym.Wrapper):
    """Adds the env's own observation (of ``reset`` and every step) and reward (of every step)
    to ``info`` (``info["raw_observation"]``, ``info["raw_reward"]``), so that an evaluation
    can measure success on the raw states (the :class:`~pilco_agent.task.Success` distance is
    a function of them) and the cost ``-reward`` at full precision, whatever observation
    wrapper an agent sees and whatever the vectorised env does after the last step (it
    resets)."""

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        info = dict(info)
        info["raw_observation"] = np.array(obs, dtype=float)
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        info["raw_observation"] = np.array(obs, dtype=float)
        info["raw_reward"] = float(reward)
        return obs, reward, terminated, truncated, info


def make_env(env_id: str, env_kwargs: dict | None = None, kind: str | None = None, *,
             record_raw: bool = False):
    """A fresh env for ``kind``: SB3 kinds get :class:`AngleFeatureObservation` when the env's
    TaskSpec declares angles; ``record_raw`` adds :class:`RawObservationInfo` underneath."""
    import pilco_agent  # noqa: F401  (registers the environments in worker processes)
    try:
        env = gym.make(env_id, **dict(env_kwargs or {}))
    except gym.error.Error as exc:
        raise ValueError(f"environment {env_id!r} cannot be made: {exc}") from None
    if record_raw:
        env = RawObservationInfo(env)
    if kind is not None and not is_pilco(kind) and _spec_angle_dims(env):
        env = AngleFeatureObservation(env)
    return env


def build_agent(kind: str, env, seed: int, overrides: dict | None = None):
    """A fresh, untrained agent of ``kind`` on ``env`` (made by :func:`make_env` for it)."""
    if is_pilco(kind):
        from pilco_agent import PilcoAgent
        settings = pilco_settings(kind, overrides)
        policy = settings.pop("policy", "rbf")
        settings.pop("verbose", None)
        return PilcoAgent(policy, env, seed=int(seed), verbose=0, **settings)
    settings = sb3_settings(kind, overrides)
    policy = settings.pop("policy")
    if kind == "td3":
        from stable_baselines3.common.noise import NormalActionNoise
        n = env.action_space.shape[0]
        std = float(settings.pop("noise_std", 0.0))
        if std > 0:
            settings["action_noise"] = NormalActionNoise(np.zeros(n), std * np.ones(n))
    cls = sb3_class(kind)
    settings.setdefault("device", "cpu")
    return cls(policy, env, seed=int(seed), verbose=0, **settings)


def load_agent(path, env=None, algo: str | None = None):
    """Load a saved agent: a PilcoAgent archive or an SB3 zip (the algorithm is read from
    archive's policy class unless ``algo`` says it). Returns ``(agent, kind)``; ``kind`` is
    ``"pilco"`` or an SB3 kind (a ``sac-hur`` agent is a SAC and loads as ``"sac"``)."""
    import json
    import zipfile
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
        if "pilco_agent.json" in names:
            from pilco_agent import PilcoAgent
            return PilcoAgent.load(path, env=env), "pilco"
        if "data" not in names:
            raise ValueError(f"{path} is neither a PilcoAgent archive nor a stable-baselines3 "
                             f"zip")
        data = json.loads(zf.read("data"))
    if algo is None:
        policy_class = data.get("policy_class")
        module = policy_class.get("__module__") if isinstance(policy_class, dict) else None
        found = [k for k, (_, _, pm) in SB3_CLASSES.items() if pm == module and k != "sac-hur"]
        if len(found) != 1:
            raise ValueError(f"{path}: cannot tell which stable-baselines3 algorithm saved it "
                             f"(policy module {module!r}); pass algo= (one of "
                             f"{list(SB3_KINDS)})")
        algo = found[0]
    if algo not in SB3_KINDS:
        raise ValueError(f"algo must be one of {list(SB3_KINDS)}, got {algo!r}")
    return sb3_class(algo).load(path, env=env, device="cpu"), algo
