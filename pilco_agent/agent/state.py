"""The agent's state: what :meth:`PilcoAgent.get_state` returns and
:meth:`PilcoAgent.from_state` accepts, its settings, and its validation.

A state is ``{"meta": dict, "arrays": dict}``: ``meta`` holds JSON values only (settings,
parts by registry alias and configuration, layout, task data, counters, random state,
history), ``arrays`` numpy arrays (``data/states``, ``data/actions``, ``data/next_states``,
``data/trial_ids``, ``policy/params``, ``model/<name>``). :func:`validate_state` checks every
field's type, range and consistency before anything is built, raising :class:`StateError`
naming the field; :func:`upgrade_v1` maps the flat meta of archive format 1 onto this one.

Settings are checked by one function, :func:`check_setting`, for the constructor, the task's
``agent_defaults`` and a stored state alike (the validator is never stricter than the
constructor, so an agent can always be rebuilt from its own state).
"""
from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np

from pilco_agent.rollout.search import DEFAULT_FTOL


class StateError(ValueError):
    """An agent state (or archive content) that is malformed; the message names the field."""


#: Algorithm-1 settings with their library defaults (``horizon`` and ``max_horizon`` default
#: from the task and the env; see :class:`~pilco_agent.PilcoAgent`)
SETTING_DEFAULTS: dict[str, Any] = {
    "horizon": None, "max_horizon": None, "n_random_trials": 1, "n_iterations": 10,
    "evaluation": "fixed", "eps_eval": 0.1, "horizon_extension": 0.5, "trial_steps": "initial",
    "opt_max_iter": 100, "opt_restarts": 1, "opt_ftol_solved": 1e-6,
    "opt_max_iter_solved": None, "exploration": 0.0,
    "discount": 1.0, "action_repeat": 1, "start_distribution": "task",
    "policy_centres": "visited", "guided_search": "auto",
}
#: settings added after archive format 2 first shipped: a stored state without them gets
#: these values (what every agent did before they existed)
LATER_SETTINGS: dict[str, Any] = {"action_repeat": 1, "start_distribution": "task",
                                  "opt_ftol_solved": DEFAULT_FTOL, "opt_max_iter_solved": None,
                                  "policy_centres": "visited", "guided_search": False}
TRIAL_STEPS_WORDS = ("initial", "horizon")
#: ``start_distribution``: ``"task"`` (the declared start, else the observed starts' mean with
#: ``1e-2 I``) or ``"observed"`` (mean and covariance of the observed starts)
START_DISTRIBUTIONS = ("task", "observed")
#: ``policy_centres``: where a fresh RBF policy's centres are drawn (``centre_pool``):
#: ``"visited"`` (around the visited states, angles uniform), ``"start"`` (from the planning
#: start distribution, as PILCO's reference scenarios initialise their policies) or
#: ``"start+target"`` (half from the start distribution, half around the cost's target)
POLICY_CENTRES = ("visited", "start", "start+target")
#: ``guided_search``: once a trial has succeeded, also start the policy search from a policy
#: that follows the best plan of the model's mean (:mod:`pilco_agent.rollout.plan`); ``"auto"``
#: where the plan's grid fits (an RBF policy, at most 2 state and 2 action dimensions),
#: ``True`` (an error where it does not fit) or ``False``
GUIDED_SEARCH = ("auto", True, False)


def _is_int(v) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, (bool, np.bool_))


def _is_num(v) -> bool:
    return (isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_))
            and math.isfinite(v))


def _int(name: str, v, lo: int) -> int:
    if isinstance(v, float) and math.isfinite(v) and v.is_integer():
        v = int(v)
    if not _is_int(v) or v < lo:
        raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    return int(v)


def fill_dependent_settings(settings: dict) -> dict:
    """Fill, in place, the settings whose default is another setting's value (missing or
    ``None``): ``opt_max_iter_solved`` takes ``opt_max_iter``. Returns ``settings``."""
    if settings.get("opt_max_iter_solved") is None:
        settings["opt_max_iter_solved"] = settings["opt_max_iter"]
    return settings


def check_setting(name: str, value) -> Any:
    """``value`` of setting ``name`` normalised (ints, floats, words), or ``ValueError`` /
    ``TypeError`` naming the setting."""
    if name not in SETTING_DEFAULTS:
        raise ValueError(f"unknown setting {name!r}; the settings are {sorted(SETTING_DEFAULTS)}")
    if name in ("horizon", "max_horizon", "n_random_trials", "n_iterations"):
        return _int(name, value, 1)
    if name == "action_repeat":
        if not _is_int(value):
            raise TypeError(f"action_repeat must be an int >= 1 (env steps per agent step), "
                            f"got {value!r}")
        if value < 1:
            raise ValueError(f"action_repeat must be an int >= 1 (env steps per agent step), "
                             f"got {value!r}")
        return int(value)
    if name == "start_distribution":
        if value not in START_DISTRIBUTIONS:
            raise ValueError(f"start_distribution must be one of {list(START_DISTRIBUTIONS)}, "
                             f"got {value!r}")
        return value
    if name == "policy_centres":
        if value not in POLICY_CENTRES:
            raise ValueError(f"policy_centres must be one of {list(POLICY_CENTRES)}, "
                             f"got {value!r}")
        return value
    if name == "guided_search":
        if not any(value is v or (isinstance(v, str) and value == v) for v in GUIDED_SEARCH):
            raise ValueError(f"guided_search must be 'auto', True or False, got {value!r}")
        return value
    if name in ("opt_max_iter", "opt_restarts"):
        return _int(name, value, 0)
    if name == "opt_max_iter_solved":     # None: opt_max_iter also after a success
        return None if value is None else _int(name, value, 0)
    if name == "opt_ftol_solved":
        if not _is_num(value) or not 0 <= value < 1:
            raise ValueError(f"opt_ftol_solved must be a number in [0, 1) (L-BFGS-B's relative "
                             f"decrease tolerance once a trial succeeded), got {value!r}")
        return float(value)
    if name == "trial_steps":
        if isinstance(value, str) and value in TRIAL_STEPS_WORDS:
            return value
        if _is_int(value) and value >= 1:
            return int(value)
        raise ValueError(f"trial_steps must be 'initial', 'horizon' or a positive int, got "
                         f"{value!r}")
    if name == "evaluation":
        if value not in ("fixed", "dynamic"):
            raise ValueError(f"evaluation must be 'fixed' or 'dynamic', got {value!r}")
        return value
    if not _is_num(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return float(value)


# ---------------------------------------------------------------------------- field checks
class _Checker:
    """Type/range checks of decoded JSON; each failure a :class:`StateError` naming the
    field."""

    def fail(self, where, what, value):
        shown = repr(value)
        shown = shown if len(shown) <= 80 else shown[:77] + "..."
        raise StateError(f"field {where} must be {what}, got {shown}")

    def int(self, v, where, lo=None, hi=None, none=False):
        if v is None and none:
            return v
        if not _is_int(v) or (lo is not None and v < lo) or (hi is not None and v > hi):
            rng = f" in [{lo}, {hi}]" if hi is not None else (f" >= {lo}" if lo is not None else "")
            self.fail(where, f"an integer{rng}" + (" or null" if none else ""), v)
        return v

    def num(self, v, where, none=False, positive=False):
        if v is None and none:
            return v
        if not _is_num(v) or (positive and v <= 0):
            self.fail(where, "a finite " + ("positive " if positive else "") + "number"
                      + (" or null" if none else ""), v)
        return v

    def str(self, v, where, choices=None, none=False):
        if v is None and none:
            return v
        if not isinstance(v, str) or (choices is not None and v not in choices):
            self.fail(where, "a string" + (f" in {sorted(choices)}" if choices else ""), v)
        return v

    def bool(self, v, where):
        if not isinstance(v, bool):
            self.fail(where, "true or false", v)
        return v

    def dict(self, v, where, required=()):
        if not isinstance(v, dict):
            self.fail(where, "an object", v)
        missing = [k for k in required if k not in v]
        if missing:
            raise StateError(f"field {where} is missing {missing}")
        return v

    def vector(self, v, where, n=None, none=False, positive=False):
        if v is None and none:
            return v
        if (not isinstance(v, list) or (n is not None and len(v) != n)
                or not all(_is_num(x) and (not positive or x > 0) for x in v)):
            self.fail(where, f"a list of {'' if n is None else n} finite "
                      f"{'positive ' if positive else ''}numbers" + (" or null" if none else ""),
                      v)
        return v

    def matrix(self, v, where, n, none=False):
        if v is None and none:
            return v
        if not isinstance(v, list) or len(v) != n:
            self.fail(where, f"a {n}x{n} list of lists of finite numbers", v)
        for i, row in enumerate(v):
            self.vector(row, f"{where}[{i}]", n)
        return v

    def indices(self, v, where, bound):
        if (not isinstance(v, list) or not all(_is_int(i) and 0 <= i < bound for i in v)
                or len(set(v)) != len(v)):
            self.fail(where, f"a list of distinct integers in [0, {bound})", v)
        return v

    def plain(self, v, where, depth=0):
        """Any JSON value made of dicts with string keys, lists and scalars (bounded depth)."""
        if depth > 32:
            self.fail(where, "nested at most 32 deep", "...")
        if isinstance(v, dict):
            for k, x in v.items():
                if not isinstance(k, str):
                    self.fail(where, "an object with string keys", k)
                self.plain(x, f"{where}.{k}", depth + 1)
        elif isinstance(v, list):
            for i, x in enumerate(v):
                self.plain(x, f"{where}[{i}]", depth + 1)
        elif not (v is None or isinstance(v, (str, int, float, bool))):
            self.fail(where, "a JSON value", v)
        return v


META_FIELDS = ("settings", "seed", "seed_entropy", "verbose", "tensorboard_log", "policy",
               "cost", "dynamics", "layout", "task", "counters", "rng_state", "history",
               "env_id")
DATA_ARRAYS = ("data/states", "data/actions", "data/next_states", "data/trial_ids")


def validate_state(state) -> None:
    """Check a state (see the module docstring) completely; raises :class:`StateError`."""
    ck = _Checker()
    ck.dict(state, "state", required=("meta", "arrays"))
    meta, arrays = state["meta"], state["arrays"]
    ck.dict(meta, "meta", required=META_FIELDS)
    if not isinstance(arrays, dict) or not all(isinstance(a, np.ndarray)
                                               for a in arrays.values()):
        raise StateError("state arrays must be a dict of numpy arrays")
    ck.plain(meta, "meta")
    # settings
    s = ck.dict(meta["settings"], "settings",
                required=tuple(k for k in SETTING_DEFAULTS if k not in LATER_SETTINGS))
    for k, v in s.items():
        try:
            check_setting(k, v)
        except (ValueError, TypeError) as exc:
            raise StateError(f"field settings.{k}: {exc}") from None
        if k in ("horizon", "max_horizon") and not _is_int(v):
            ck.fail(f"settings.{k}", "an integer", v)
    if s["max_horizon"] < s["horizon"]:
        ck.fail("settings.max_horizon", f"at least settings.horizon ({s['horizon']})",
                s["max_horizon"])
    ck.int(meta["seed"], "seed", 0, none=True)
    ck.int(meta["seed_entropy"], "seed_entropy", 0)
    ck.int(meta["verbose"], "verbose")
    ck.str(meta["tensorboard_log"], "tensorboard_log", none=True)
    ck.str(meta["env_id"], "env_id", none=True)
    # layout
    lay = ck.dict(meta["layout"], "layout", required=(
        "state_dim", "action_dim", "angle_dims", "policy_inputs", "model_inputs"))
    D = ck.int(lay["state_dim"], "layout.state_dim", 1, 10 ** 4)
    U = ck.int(lay["action_dim"], "layout.action_dim", 1, 10 ** 4)
    A = ck.indices(lay["angle_dims"], "layout.angle_dims", D)
    F = D + 2 * len(A)
    if not ck.indices(lay["policy_inputs"], "layout.policy_inputs", F):
        ck.fail("layout.policy_inputs", "non-empty", [])
    if not ck.indices(lay["model_inputs"], "layout.model_inputs", F + U):
        ck.fail("layout.model_inputs", "non-empty", [])
    # parts
    for part in ("policy", "cost"):
        p = ck.dict(meta[part], part, required=("class", "config"))
        ck.str(p["class"], f"{part}.class")
        ck.dict(p["config"], f"{part}.config")
    pc = meta["policy"]["config"]
    if pc.get("input_dim") != len(lay["policy_inputs"]) or pc.get("action_dim") != U:
        ck.fail("policy.config", f"for {len(lay['policy_inputs'])} inputs and {U} actions",
                {k: pc.get(k) for k in ("input_dim", "action_dim")})
    dyn = ck.dict(meta["dynamics"], "dynamics", required=("spec", "kwargs", "model"))
    ck.str(dyn["spec"], "dynamics.spec")
    ck.dict(dyn["kwargs"], "dynamics.kwargs")
    if dyn["model"] is not None:
        ck.dict(dyn["model"], "dynamics.model", required=("class", "config"))
        ck.str(dyn["model"]["class"], "dynamics.model.class")
        ck.dict(dyn["model"]["config"], "dynamics.model.config")
    elif any(k.startswith("model/") for k in arrays):
        ck.fail("dynamics.model", "present when model arrays are stored", None)
    # task data
    t = ck.dict(meta["task"], "task", required=("dt", "state_names", "start_mean", "start_cov",
                                                "extra_starts", "u_max"))
    ck.num(t["dt"], "task.dt", positive=True)
    if not isinstance(t["state_names"], list) or len(t["state_names"]) != D or not all(
            isinstance(n, str) for n in t["state_names"]):
        ck.fail("task.state_names", f"a list of {D} strings", t["state_names"])
    ck.vector(t["start_mean"], "task.start_mean", D, none=True)
    ck.matrix(t["start_cov"], "task.start_cov", D, none=True)
    if not isinstance(t["extra_starts"], list):
        ck.fail("task.extra_starts", "a list of [mean, cov] pairs", t["extra_starts"])
    for i, pair in enumerate(t["extra_starts"]):
        if not isinstance(pair, list) or len(pair) != 2:
            ck.fail(f"task.extra_starts[{i}]", "a [mean, cov] pair", pair)
        ck.vector(pair[0], f"task.extra_starts[{i}][0]", D)
        ck.matrix(pair[1], f"task.extra_starts[{i}][1]", D)
    ck.vector(t["u_max"], "task.u_max", U, positive=True)
    # counters, random state, history
    c = ck.dict(meta["counters"], "counters",
                required=("iteration", "n_trials", "done", "J_prev", "horizon"))
    ck.int(c["iteration"], "counters.iteration", 0)
    n_trials = ck.int(c["n_trials"], "counters.n_trials", 0)
    ck.bool(c["done"], "counters.done")
    ck.num(c["J_prev"], "counters.J_prev", none=True)
    ck.int(c["horizon"], "counters.horizon", 1)
    if "env_steps" in c:
        ck.int(c["env_steps"], "counters.env_steps", 0)
    rs = ck.dict(meta["rng_state"], "rng_state", required=("bit_generator", "state"))
    expected_bg = type(np.random.default_rng().bit_generator).__name__
    ck.str(rs["bit_generator"], "rng_state.bit_generator", {expected_bg})
    try:
        np.random.default_rng().bit_generator.state = rs
    except Exception as exc:  # noqa: BLE001 - numpy's own check of the state's contents
        raise StateError(f"field rng_state is not a valid {expected_bg} state "
                         f"({type(exc).__name__}: {exc})") from None
    if not isinstance(meta["history"], list) or not all(
            isinstance(r, dict) for r in meta["history"]):
        ck.fail("history", "a list of objects", meta["history"])
    # arrays against the layout
    want = {"data/states": (None, D), "data/actions": (None, U), "data/next_states": (None, D),
            "data/trial_ids": (None,), "policy/params": (None,)}
    for key, shape in want.items():
        a = arrays.get(key)
        if a is None or a.ndim != len(shape) or any(
                s is not None and s != n for s, n in zip(shape, a.shape, strict=True)):
            raise StateError(f"array {key} missing or of the wrong shape (expected "
                             f"{['*' if s is None else s for s in shape]})")
        kind = "i" if key == "data/trial_ids" else "f"
        if a.dtype.kind != kind:
            raise StateError(f"array {key} has dtype {a.dtype}")
        if kind == "f" and not np.all(np.isfinite(a)):
            raise StateError(f"array {key} contains NaN or inf")
    n = arrays["data/states"].shape[0]
    if any(arrays[k].shape[0] != n for k in DATA_ARRAYS):
        raise StateError("the data arrays have different lengths")
    tid = arrays["data/trial_ids"]
    if n and (tid.min() < 0 or tid.max() >= max(n_trials, 1) or np.any(np.diff(tid) < 0)):
        raise StateError("data/trial_ids must be non-decreasing in [0, n_trials)")
    extra = set(arrays) - set(want) - {k for k in arrays if k.startswith("model/")}
    if extra:
        raise StateError(f"unexpected arrays {sorted(extra)}")


def upgrade_v1(meta: dict) -> dict:
    """The state meta of an archive of format 1 (flat: constructor settings, ``m0``/``S0``,
    ``goal_radius``, ...). Structure only; :func:`validate_state` checks the result. Format 1
    drew the RBF centre pool from seed 0 when the agent had no seed, so ``seed_entropy``
    keeps that."""
    ck = _Checker()
    ck.dict(meta, "the archive", required=(
        "settings", "seed", "verbose", "policy", "cost", "dynamics", "layout", "horizon",
        "max_horizon", "dt", "u_max", "state_names", "m0", "S0", "counters", "rng_state",
        "history"))
    old = ck.dict(meta["settings"], "settings")
    counters = ck.dict(meta["counters"], "counters")
    settings = {k: old.get(k, v) for k, v in SETTING_DEFAULTS.items()}
    for k in old:
        if k not in SETTING_DEFAULTS and k not in ("angle_dims", "initial_mean", "initial_cov",
                                                  "extra_initial_states"):
            ck.fail(f"settings.{k}", "a setting the agent takes", k)
    settings["horizon"] = meta.get("initial_horizon", meta["horizon"])
    settings["max_horizon"] = meta["max_horizon"]
    if old.get("trial_steps") is None:
        settings["trial_steps"] = "initial"
    extra = old.get("extra_initial_states") or []
    seed = meta["seed"]
    return {
        "settings": settings, "seed": seed,
        "seed_entropy": seed if _is_int(seed) and seed >= 0 else 0,
        "verbose": meta["verbose"], "tensorboard_log": None,
        "policy": meta["policy"], "cost": meta["cost"], "dynamics": meta["dynamics"],
        "layout": meta["layout"],
        "task": {"dt": meta["dt"], "state_names": meta["state_names"],
                 "start_mean": meta["m0"], "start_cov": meta["S0"],
                 "extra_starts": extra, "u_max": meta["u_max"]},
        "counters": {"iteration": counters.get("iteration"),
                     "n_trials": counters.get("n_trials"), "done": counters.get("done"),
                     "J_prev": counters.get("J_prev"), "horizon": meta["horizon"]},
        "rng_state": meta["rng_state"], "history": meta["history"],
        "env_id": meta.get("env_id"),
    }
