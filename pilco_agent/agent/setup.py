"""Setup resolution: the user's arguments, the task's :class:`~pilco_agent.task.TaskSpec`
(and its ``agent_defaults``) and the env's spaces -> the agent's resolved settings and parts.

Pure functions over their arguments (no agent state): :func:`check_env` reads and checks an
environment, :func:`resolve_setup` turns ``(explicit arguments, task, env)`` into a
:class:`Setup`, :func:`check_continuation` decides whether a learned agent may continue on a
new env, and the parts (policy, cost, dynamics model) are built through
:mod:`pilco_agent.registry` by :func:`make_policy`, :func:`make_cost` and :func:`new_model`.

Precedence of every setting: the user's argument, else the task's ``agent_defaults``, else
the library default (:data:`~pilco_agent.agent.state.SETTING_DEFAULTS`).

Time steps: one *agent step* is ``action_repeat`` environment steps with the same action
held. ``horizon``, ``max_horizon`` and ``trial_steps`` count agent steps; a TaskSpec's
``horizon`` counts the steps of its ``dt`` and is divided by ``action_repeat`` (rounded up),
so it keeps its length in seconds; the agent's ``dt`` is ``TaskSpec.dt * action_repeat``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from pilco_agent import registry
from pilco_agent.agent.state import (
    SETTING_DEFAULTS,
    StateError,
    check_setting,
    fill_dependent_settings,
)
from pilco_agent.costs import Cost
from pilco_agent.models.base import DynamicsModel
from pilco_agent.policies import Policy
from pilco_agent.rollout import StateLayout
from pilco_agent.rollout.plan import MAX_PLAN_ACTION_DIM, MAX_PLAN_STATE_DIM, guided_start_fits
from pilco_agent.task import TaskSpec, task_spec_of
from pilco_agent.validation import as_float_array, check_mean_cov

#: constructor arguments a task's ``agent_defaults`` may set
AGENT_DEFAULT_KEYS = frozenset({"policy", "policy_kwargs", "dynamics", "dynamics_kwargs",
                                *SETTING_DEFAULTS})
#: the planning horizon (agent steps) a long episode is cut to when neither ``horizon=`` nor
#: a TaskSpec horizon is given: 50 steps (2 s of ``InvertedPendulum-v5``, 2.5 s of
#: ``Pendulum-v1``), the length of PILCO's reference tasks; planning cost grows with it
DEFAULT_HORIZON_CAP = 50


def dynamics_class(alias: str) -> type:
    """The model class behind a ``dynamics`` alias (see :mod:`pilco_agent.registry`)."""
    return registry.resolve("dynamics", alias)[0]


def part_name(kind: str, part) -> str:
    """A JSON-able name of a part given by alias, class or instance."""
    if isinstance(part, str):
        return part
    alias = registry.alias_of(kind, part)
    if alias is not None:
        return alias
    cls = part if isinstance(part, type) else type(part)
    return f"custom:{cls.__module__}:{cls.__qualname__}"


def resolve_part(kind: str, name: str, custom_objects) -> type:
    """The class a stored part name refers to (a registry alias, or ``custom:...`` looked up
    in ``custom_objects``); :class:`StateError` otherwise."""
    if name in registry.TABLES[kind]:
        return registry.resolve(kind, name)[0]
    if name.startswith("custom:") and custom_objects and kind in custom_objects:
        return custom_objects[kind]
    raise StateError(f"the state names the {kind} {name!r}, which is not a built-in; pass "
                     f"custom_objects={{'{kind}': TheClass}} to load it")


# ---------------------------------------------------------------------------- the env
@dataclass(frozen=True)
class EnvInfo:
    """What the agent reads from an environment: ``state_dim`` ``D``, ``action_dim`` ``U``,
    ``u_max [U]`` (the action box is ``[-u_max, u_max]``), the time limit
    ``max_episode_steps`` (env steps, or ``None``), the env's own ``dt`` (seconds per env
    step, ``env.unwrapped.dt``, or ``None``) and its declared task (or ``None``)."""

    env: Any
    state_dim: int
    action_dim: int
    u_max: np.ndarray
    max_episode_steps: int | None
    env_dt: float | None
    task: TaskSpec | None


def _space_problem(space) -> str | None:
    """Why ``space`` is not a 1-D continuous box, or ``None`` if it is one."""
    if not isinstance(space, gym.spaces.Box):
        return f"a {type(space).__name__} space (PilcoAgent needs a 1-D Box)"
    if len(space.shape) != 1:
        return (f"a Box of shape {space.shape} (PilcoAgent needs a 1-D Box; image or "
                f"matrix observations must be flattened or encoded first)")
    if space.shape[0] < 1:
        return "an empty Box"
    if not np.issubdtype(space.dtype, np.floating):
        return f"a Box of dtype {space.dtype} (PilcoAgent needs a floating-point Box)"
    return None


def check_env(env) -> EnvInfo:
    """``env`` (a Gymnasium env or an id) read and checked: 1-D float ``Box`` observation and
    action spaces, the action box bounded and symmetric around 0. ``ValueError`` /
    ``TypeError`` naming the problem."""
    if isinstance(env, str):
        try:
            env = gym.make(env)
        except gym.error.Error as exc:
            raise ValueError(f"env {env!r} cannot be made: {exc}") from None
    if not all(hasattr(env, a) for a in ("observation_space", "action_space", "reset", "step")):
        raise TypeError(f"env must be a Gymnasium environment or an environment id, got "
                        f"{type(env).__name__}")
    for name, space in (("observation", env.observation_space), ("action", env.action_space)):
        problem = _space_problem(space)
        if problem is not None:
            raise ValueError(f"unsupported {name} space {space!r}: {problem}; discrete, dict, "
                             f"tuple and image spaces are not supported")
    low = np.asarray(env.action_space.low, float)
    high = np.asarray(env.action_space.high, float)
    if not (np.all(np.isfinite(high)) and np.allclose(low, -high) and np.all(high > 0)):
        raise ValueError(f"the action space must be a bounded box symmetric around 0, "
                         f"[-u_max, u_max]; got low={low}, high={high}")
    steps = getattr(getattr(env, "spec", None), "max_episode_steps", None)
    env_dt = getattr(getattr(env, "unwrapped", env), "dt", None)
    env_dt = (float(env_dt) if isinstance(env_dt, (int, float)) and not isinstance(env_dt, bool)
              and math.isfinite(env_dt) and env_dt > 0 else None)
    return EnvInfo(env, int(env.observation_space.shape[0]), int(env.action_space.shape[0]),
                   high, int(steps) if steps else None, env_dt, task_spec_of(env))


# ---------------------------------------------------------------------------- settings
def planning_horizon(task: TaskSpec | None, max_episode_steps: int | None, action_repeat: int,
                     cap: int = DEFAULT_HORIZON_CAP) -> tuple[int, str | None]:
    """``(horizon, warning)``: the default planning horizon in agent steps when ``horizon=``
    is not given, and the warning to raise (``None`` if nothing was cut).

    The task's horizon (its ``dt`` steps / ``action_repeat``, rounded up) if it declares
    one; else the env's episode ``ceil(max_episode_steps / action_repeat)`` capped at ``cap``
    (a 1000-step episode is not a 1000-step plan); else ``cap``."""
    k = int(action_repeat)
    if task is not None and task.horizon is not None:
        return max(1, math.ceil(int(task.horizon) / k)), None
    if max_episode_steps:
        episode = math.ceil(int(max_episode_steps) / k)
        if episode <= cap:
            return episode, None
        return cap, (f"the env's episode is {episode} agent steps ({max_episode_steps} env "
                     f"steps, action_repeat={k}); planning over {cap} steps (the default cap) "
                     f"instead; pass horizon= (or a TaskSpec horizon) to choose the planning "
                     f"horizon, trial_steps= for the length of a trial")
    return cap, (f"the env declares no time limit (max_episode_steps) and no TaskSpec "
                 f"horizon; planning over {cap} steps (the default cap); pass horizon= to "
                 f"choose")


def resolve_settings(explicit: dict, defaults: dict, task: TaskSpec | None,
                     info: EnvInfo) -> tuple[dict, tuple[str, ...]]:
    """``(settings, warnings)``: every Algorithm-1 setting resolved (the user's, the task's
    ``agent_defaults``, the library's), ``horizon`` from :func:`planning_horizon` (with its
    warning if it cut the episode) and ``max_horizon`` 1.5 x the horizon unless given."""

    def pick(name, library=None):
        return explicit[name] if name in explicit else defaults.get(name, library)

    settings = {k: check_setting(k, pick(k, v)) for k, v in SETTING_DEFAULTS.items()
                if pick(k, v) is not None}
    notes = ()
    if "horizon" not in settings:
        steps, warning = planning_horizon(task, info.max_episode_steps,
                                          settings["action_repeat"])
        notes = () if warning is None else (warning,)
        settings["horizon"] = check_setting("horizon", steps)
    settings.setdefault("max_horizon", int(math.ceil(1.5 * settings["horizon"])))
    fill_dependent_settings(settings)
    if settings["max_horizon"] < settings["horizon"]:
        raise ValueError(f"max_horizon ({settings['max_horizon']}) must be at least the "
                         f"horizon ({settings['horizon']})")
    return settings, notes


def agent_dt(task: TaskSpec | None, info: EnvInfo, action_repeat: int) -> float:
    """Seconds per agent step: ``dt * action_repeat`` with the task's ``dt``, else the env's
    own (``env.unwrapped.dt``), else 1 (one unit per env step)."""
    base = task.dt if task is not None else (info.env_dt if info.env_dt is not None else 1.0)
    return float(base) * int(action_repeat)


# ---------------------------------------------------------------------------- parts
def part(kind: str, library: str, explicit: dict, defaults: dict) -> tuple[Any, dict]:
    """``(spec, kwargs)`` of ``kind`` (``"policy"``, ``"dynamics"``): the user's, else the
    task's, else the library's; the task's kwargs only go with the task's own part."""
    kw_name = f"{kind}_kwargs"
    spec = explicit.get(kind, defaults.get(kind, library))
    if kw_name in explicit:
        return spec, explicit[kw_name]
    # the task's part is the library's when the task names none: PilcoAgent("rbf", env)
    # keeps the task's policy_kwargs (e.g. the double pendulum's 100 bases)
    same = kind not in explicit or explicit[kind] == defaults.get(kind, library)
    return spec, (defaults.get(kw_name, {}) if same else {})


def make_cost(explicit: dict, task: TaskSpec | None, D: int, angle_dims) -> Cost:
    """The cost: the user's instance, or the user's (else the task's) alias or class with
    the task's ``cost_kwargs`` under the user's; checked against the state dimension ``D``."""
    c, kw = explicit.get("cost"), dict(explicit.get("cost_kwargs", {}))
    if isinstance(c, Cost):
        cost = c
    else:
        if c is None:
            if task is None or task.cost is None:
                raise ValueError("this environment declares no cost (no TaskSpec with a "
                                 "cost); pass cost='saturating' or 'quadratic' with "
                                 "cost_kwargs={'target': ...}, a Cost instance, or "
                                 "task=TaskSpec(..., cost=...)")
            c, kw = task.cost, {**task.cost_kwargs, **kw}
        cls = registry.resolve("cost", c)[0] if isinstance(c, str) else c
        kw.setdefault("angle_dims", angle_dims)
        if "target" not in kw:
            raise ValueError(f"cost {c!r} needs a target state: cost_kwargs={{'target': ...}}")
        target = np.shape(kw["target"])
        if target != (D,):
            raise ValueError(f"the cost's target has shape {target}, but the environment's "
                             f"observations are {D}-D: the target is one value per "
                             f"observation dimension")
        cost = cls(**kw)
    if cost.state_dim != D:
        raise ValueError(f"the cost is defined on a {cost.state_dim}-D state but the "
                         f"environment's observations are {D}-D")
    return cost


def make_policy(spec, kwargs: dict, layout: StateLayout, U: int, u_max) -> Policy:
    """The policy from an alias, class or instance (an instance is checked against the
    layout's ``P`` inputs and ``U`` actions)."""
    P = len(layout.policy_inputs)
    if isinstance(spec, Policy):
        if (spec.input_dim, spec.action_dim) != (P, U):
            raise ValueError(f"the policy takes {spec.input_dim} inputs and gives "
                             f"{spec.action_dim} actions; this env needs {P} inputs and "
                             f"{U} actions")
        return spec
    if isinstance(spec, str):
        return registry.build("policy", spec, P, U, u_max, **kwargs)
    return spec(P, U, u_max, **kwargs)


def new_model(spec, kwargs: dict, previous: DynamicsModel | None) -> DynamicsModel:
    """The model to fit this iteration: a fresh one (the thesis re-initialises), except for a
    model instance given by the user or a previous model asking for warm starts
    (``warm_start=True``)."""
    if isinstance(spec, DynamicsModel):
        return spec
    if previous is not None and getattr(previous, "warm_start", False):
        return previous
    if isinstance(spec, str):
        return registry.build("dynamics", spec, **kwargs)
    return spec(**kwargs)


# ---------------------------------------------------------------------------- everything
@dataclass(frozen=True)
class Setup:
    """The resolved configuration of an agent on its first environment."""

    task: TaskSpec | None
    settings: dict
    layout: StateLayout
    cost: Cost
    policy: Policy
    dynamics_spec: Any
    dynamics_kwargs: dict
    dt: float
    u_max: np.ndarray
    state_names: list
    start_mean: np.ndarray | None
    start_cov: np.ndarray | None
    extra_starts: list
    #: ``UserWarning`` messages for the user (e.g. the horizon cap), raised by the agent
    #: once the setup is committed (a refused setup warns of nothing)
    warnings: tuple = ()


def resolve_setup(explicit: dict, task: TaskSpec | None, info: EnvInfo) -> Setup:
    """Everything the agent needs on its first env, checked before anything is committed:
    settings, layout, cost, policy, dynamics part, ``dt``, names and start distributions."""
    D, U = info.state_dim, info.action_dim
    defaults = dict(task.agent_defaults) if task is not None else {}
    unknown = set(defaults) - AGENT_DEFAULT_KEYS
    if unknown:
        raise ValueError(f"the task's agent_defaults name {sorted(unknown)}, which are not "
                         f"PilcoAgent settings; allowed: {sorted(AGENT_DEFAULT_KEYS)}")
    settings, notes = resolve_settings(explicit, defaults, task, info)
    angle_dims = explicit.get("angle_dims", task.angle_dims if task is not None else ())
    angle_dims = tuple(int(a) for a in angle_dims)
    bad = [a for a in angle_dims if not 0 <= a < D]
    if bad or len(set(angle_dims)) != len(angle_dims):
        raise ValueError(f"angle_dims must be distinct indices into the {D}-D observation, got "
                         f"{angle_dims}")
    layout = StateLayout.default(D, U, angle_dims)
    names = (list(task.state_names) if task is not None and task.state_names is not None
             else [f"x{i}" for i in range(D)])
    if len(names) != D:
        raise ValueError(f"the task names {len(names)} state dimensions, the env has {D}")
    m0, S0 = explicit.get("initial_mean"), explicit.get("initial_cov")
    if settings["start_distribution"] == "observed" and (m0 is not None or S0 is not None):
        raise ValueError("start_distribution='observed' estimates the start from the observed "
                         "starts; it cannot be combined with initial_mean / initial_cov")
    if m0 is None and S0 is None and task is not None and task.start_mean is not None:
        m0, S0 = task.start_mean, task.start_cov
    m0 = None if m0 is None else as_float_array(m0, "initial_mean", shape=(D,))
    S0 = None if S0 is None else as_float_array(S0, "initial_cov", shape=(D, D))
    if m0 is not None:
        check_mean_cov(m0, S0 if S0 is not None else np.eye(D), D, "initial state")
    extra = explicit.get("extra_initial_states")
    if extra is None:
        extra = task.extra_starts if task is not None else ()
    extra = [check_mean_cov(m, S, D, "extra initial state") for m, S in extra]
    cost = make_cost(explicit, task, D, angle_dims)
    policy_spec, policy_kwargs = part("policy", "rbf", explicit, defaults)
    policy = make_policy(policy_spec, policy_kwargs, layout, U, info.u_max)
    if settings["guided_search"] is True and not guided_start_fits(policy, layout):
        raise ValueError(f"guided_search=True plans on a state grid: it needs an RBF policy "
                         f"and at most {MAX_PLAN_STATE_DIM} state and {MAX_PLAN_ACTION_DIM} "
                         f"action dimensions, this agent has a {type(policy).__name__}, {D} "
                         f"and {U}; use guided_search='auto' or False")
    dyn_spec, dyn_kwargs = part("dynamics", "gp", explicit, defaults)
    if isinstance(dyn_spec, str):
        dynamics_class(dyn_spec)
    return Setup(task, settings, layout, cost, policy, dyn_spec, dict(dyn_kwargs),
                 agent_dt(task, info, settings["action_repeat"]), info.u_max, names, m0, S0,
                 extra, notes)


def check_continuation(info: EnvInfo, task: TaskSpec | None, layout: StateLayout, dt: float,
                       u_max: np.ndarray, action_repeat: int) -> None:
    """``ValueError`` if a learned agent (``layout``, ``dt`` per agent step, ``u_max``) cannot
    continue on the env of ``info`` with ``task``: other dimensions, other action bounds or
    another time step."""
    if (info.state_dim, info.action_dim) != (layout.state_dim, layout.action_dim):
        raise ValueError(f"this agent was trained on a {layout.state_dim}-D state and "
                         f"{layout.action_dim}-D action, the new env has {info.state_dim} and "
                         f"{info.action_dim}; the agent is unchanged")
    if not np.allclose(info.u_max, u_max, rtol=1e-6, atol=0.0):
        raise ValueError(f"this agent was trained with actions in [-{u_max}, {u_max}], the new "
                         f"env's bound is {info.u_max}; the agent is unchanged")
    if task is not None and not math.isclose(task.dt * action_repeat, dt, rel_tol=1e-12):
        raise ValueError(f"the env's task steps dt = {task.dt} (x action_repeat "
                         f"{action_repeat}), the agent learned with dt = {dt}; the agent is "
                         f"unchanged")
