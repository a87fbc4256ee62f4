"""The agents the harness compares, built from a kind name, a seed and keyword overrides.

Kinds (``AGENT_KINDS``):

============================  ==================================================================
``pilco-gp``                  :class:`~pilco_agent.PilcoAgent` with ``dynamics="gp"``
``pilco-pbp-full``            ``dynamics="pbp"``, ``propagation="full"`` (covariance-aware)
``pilco-pbp-diagonal``        ``dynamics="pbp"``, ``propagation="diagonal"`` (the thesis' pass)
``pilco-cp``                  ``dynamics="cp"`` (convolution process, multi-output GP)
``sac``, ``td3``, ``ppo``     stable-baselines3, hyper-parameters in :data:`SB3_HYPERPARAMS`
============================  ==================================================================

PILCO kinds take :class:`~pilco_agent.PilcoAgent` keyword arguments as overrides (e.g.
``{"horizon": 10, "opt_max_iter": 3, "dynamics_kwargs": {"n_restarts": 0}}``; a
``dynamics_kwargs`` override is merged into the kind's own). SB3 kinds take constructor keyword
arguments of the algorithm, plus ``noise_std`` for TD3's Gaussian action noise.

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
* observations for SB3 are ``[cos(angle), sin(angle), angular velocity]`` (the layout of
  ``Pendulum-v1``, by :class:`AngleFeatureObservation`): the raw, unwrapped angle of our env
  grows without bound and a neural network cannot generalise over it. PILCO does the same
  expansion inside its model and policy.
* everything else is the zoo's / SB3's default (SAC: ``learning_rate=1e-3``, nets 256x256,
  buffer 1e6, batch 256, ``learning_starts=100``; TD3: ``learning_rate=1e-3``, nets [400, 300],
  buffer 2e5, ``train_freq=gradient_steps=1``; PPO: ``learning_rate=1e-3``,
  ``gae_lambda=0.95``, ``n_epochs=10``, ``clip_range=0.2``, ``use_sde=True``,
  ``ent_coef=0``). ``device="cpu"``.
"""
from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np

PILCO_KINDS = {
    "pilco-gp": {"dynamics": "gp"},
    "pilco-pbp-full": {"dynamics": "pbp", "dynamics_kwargs": {"propagation": "full"}},
    "pilco-pbp-diagonal": {"dynamics": "pbp", "dynamics_kwargs": {"propagation": "diagonal"}},
    "pilco-cp": {"dynamics": "cp"},
}

#: stable-baselines3 settings per kind (see the module docstring for what was adapted)
SB3_HYPERPARAMS = {
    "sac": {"policy": "MlpPolicy", "learning_rate": 1e-3, "gamma": 0.98},
    "td3": {"policy": "MlpPolicy", "learning_rate": 1e-3, "gamma": 0.96, "buffer_size": 200_000,
            "learning_starts": 1000, "train_freq": 1, "gradient_steps": 1,
            "policy_kwargs": {"net_arch": [400, 300]}, "noise_std": 0.125},
    "ppo": {"policy": "MlpPolicy", "n_steps": 1024, "gae_lambda": 0.95, "gamma": 0.81,
            "n_epochs": 10, "ent_coef": 0.0, "learning_rate": 1e-3, "clip_range": 0.2,
            "use_sde": True, "sde_sample_freq": 2},
}

SB3_KINDS = tuple(SB3_HYPERPARAMS)
AGENT_KINDS = tuple(PILCO_KINDS) + SB3_KINDS


def check_kind(kind: str) -> str:
    if kind not in AGENT_KINDS:
        raise ValueError(f"unknown agent kind {kind!r}; choose one of {list(AGENT_KINDS)}")
    return kind


def is_pilco(kind: str) -> bool:
    return check_kind(kind) in PILCO_KINDS


def pilco_settings(kind: str, overrides: dict | None = None) -> dict:
    """PilcoAgent keyword arguments of ``kind`` with ``overrides`` (``dynamics_kwargs``
    merged, everything else replaced)."""
    base = copy.deepcopy(PILCO_KINDS[check_kind(kind)])
    over = copy.deepcopy(dict(overrides or {}))
    dk = {**base.get("dynamics_kwargs", {}), **over.pop("dynamics_kwargs", {})}
    base.update(over)
    if dk:
        base["dynamics_kwargs"] = dk
    return base


def sb3_settings(kind: str, overrides: dict | None = None) -> dict:
    """SB3 constructor settings of ``kind`` with ``overrides`` (``policy_kwargs`` merged)."""
    base = copy.deepcopy(SB3_HYPERPARAMS[check_kind(kind)])
    over = copy.deepcopy(dict(overrides or {}))
    pk = {**base.get("policy_kwargs", {}), **over.pop("policy_kwargs", {})}
    base.update(over)
    if pk:
        base["policy_kwargs"] = pk
    return base


class AngleFeatureObservation(gym.ObservationWrapper):
    """Replaces every angle of the observation by ``(cos, sin)`` of it: the pendulum's
    ``[omega, theta]`` becomes ``[cos theta, sin theta, omega]`` (``Pendulum-v1``'s layout).

    The angle dimensions come from ``env.unwrapped.pilco_spec()["angle_dims"]`` unless given.
    ``info`` (with ``tip_distance``) passes through unchanged.
    """

    def __init__(self, env, angle_dims=None):
        super().__init__(env)
        if angle_dims is None:
            spec = env.unwrapped.pilco_spec() if hasattr(env.unwrapped, "pilco_spec") else {}
            angle_dims = spec.get("angle_dims", [])
        self.angle_dims = [int(a) for a in angle_dims]
        D = env.observation_space.shape[0]
        self.other_dims = [i for i in range(D) if i not in self.angle_dims]
        n = 2 * len(self.angle_dims) + len(self.other_dims)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(n,), dtype=np.float32)

    def observation(self, obs):
        obs = np.asarray(obs, dtype=float)
        a = obs[self.angle_dims]
        return np.concatenate([np.cos(a), np.sin(a), obs[self.other_dims]]).astype(np.float32)


def make_env(env_id: str, env_kwargs: dict | None = None, kind: str | None = None):
    """A fresh env for ``kind`` (SB3 kinds get :class:`AngleFeatureObservation` when the env
    declares angles)."""
    import pilco_agent  # noqa: F401  (registers the environments in worker processes)
    env = gym.make(env_id, **dict(env_kwargs or {}))
    if kind is not None and not is_pilco(kind):
        spec = env.unwrapped.pilco_spec() if hasattr(env.unwrapped, "pilco_spec") else {}
        if spec.get("angle_dims"):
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
    import stable_baselines3 as sb3
    settings = sb3_settings(kind, overrides)
    policy = settings.pop("policy")
    if kind == "td3":
        from stable_baselines3.common.noise import NormalActionNoise
        n = env.action_space.shape[0]
        std = float(settings.pop("noise_std", 0.0))
        if std > 0:
            settings["action_noise"] = NormalActionNoise(np.zeros(n), std * np.ones(n))
    cls = {"sac": sb3.SAC, "td3": sb3.TD3, "ppo": sb3.PPO}[kind]
    settings.setdefault("device", "cpu")
    return cls(policy, env, seed=int(seed), verbose=0, **settings)


#: settings only one of the SB3 algorithms saves (to tell them apart in an archive)
_SB3_MARKERS = {"ppo": "clip_range", "sac": "target_entropy", "td3": "policy_delay"}


def load_agent(path, env=None, algo: str | None = None):
    """Load a saved agent: a PilcoAgent archive or an SB3 zip (the algorithm is read from
    the archive unless ``algo`` says it). Returns ``(agent, kind)``; ``kind`` is ``"pilco"``
    or ``"sac"``/``"td3"``/``"ppo"``."""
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
        found = [k for k, key in _SB3_MARKERS.items() if key in data]
        if len(found) != 1:
            raise ValueError(f"{path}: cannot tell which stable-baselines3 algorithm saved it; "
                             f"pass algo= (one of {list(SB3_KINDS)})")
        algo = found[0]
    if algo not in SB3_KINDS:
        raise ValueError(f"algo must be one of {list(SB3_KINDS)}, got {algo!r}")
    import stable_baselines3 as sb3
    cls = {"sac": sb3.SAC, "td3": sb3.TD3, "ppo": sb3.PPO}[algo]
    return cls.load(path, env=env, device="cpu"), algo
