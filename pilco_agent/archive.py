"""Agent archives: a zip of ``pilco_agent.json`` and ``arrays.npz``, never a pickle.

Loading validates before building anything: the zip's member list, the format name and version
(a future version is refused naming both), the JSON's required fields, and every array's name,
dtype and shape against the manifest stored in the JSON; ``np.load`` runs with
``allow_pickle=False``. Any problem raises :class:`ArchiveError` with the reason. Writing goes
to a temporary file in the target folder, then ``os.replace``: an interrupted save never leaves
a half-written archive under the final name.
"""
from __future__ import annotations

import io
import json
import os
import platform
import tempfile
import zipfile

import numpy as np

FORMAT_NAME = "pilco-agent"
FORMAT_VERSION = 1
JSON_MEMBER = "pilco_agent.json"
ARRAYS_MEMBER = "arrays.npz"
MEMBERS = {JSON_MEMBER, ARRAYS_MEMBER}
MAX_JSON_BYTES = 64 * 2 ** 20
ALLOWED_DTYPES = {"float64", "float32", "int64", "int32", "bool"}


class ArchiveError(ValueError):
    """The file is not a valid pilco-agent archive (truncated, corrupted, tampered, too new)."""


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if obj is None or isinstance(obj, (str, int, float, bool)):
        return obj
    raise TypeError(f"cannot store {type(obj).__name__} in an archive")


def _spec_name(spec, aliases: dict, what: str):
    """A JSON-able name for a part given by alias, class or instance (built-ins only)."""
    if isinstance(spec, str):
        return spec
    cls = spec if isinstance(spec, type) else type(spec)
    for alias, target in aliases.items():
        target_name = target if isinstance(target, str) else f"{target.__module__}:{target.__name__}"
        if target_name == f"{cls.__module__}:{cls.__name__}":
            return alias
    return f"custom:{cls.__module__}:{cls.__qualname__}"


def write_archive(agent, path) -> None:
    """Serialise ``agent`` (a set-up :class:`PilcoAgent`) to ``path``."""
    from pilco_agent.agent import COST_ALIASES, DYNAMICS_ALIASES, POLICY_ALIASES

    if not agent.is_setup:
        raise ValueError("nothing to save: the agent has not been set up with an environment")
    arrays = {
        "data/states": agent.states, "data/actions": agent.actions,
        "data/next_states": agent.next_states, "data/trial_ids": agent.trial_ids.astype(np.int64),
        "policy/params": agent.policy.get_params(),
    }
    model_meta = None
    if agent.model is not None:
        for k, v in agent.model.get_arrays().items():
            arrays[f"model/{k}"] = np.asarray(v)
        model_meta = {"class": _spec_name(agent.model, DYNAMICS_ALIASES, "dynamics"),
                      "config": agent.model.get_config()}
    for k in list(arrays):
        arrays[k] = np.ascontiguousarray(arrays[k])
        if str(arrays[k].dtype) not in ALLOWED_DTYPES:
            raise TypeError(f"array {k} has unsupported dtype {arrays[k].dtype}")
    settings = dict(agent.settings)
    meta = {
        "format": FORMAT_NAME, "format_version": FORMAT_VERSION,
        "library_version": agent_version(), "python": platform.python_version(),
        "numpy": np.__version__,
        "settings": settings, "seed": agent.seed if isinstance(agent.seed, (int, type(None)))
        else None, "verbose": agent.verbose,
        "policy": {"class": _spec_name(agent.policy, POLICY_ALIASES, "policy"),
                   "config": agent.policy.get_config()},
        "cost": {"class": _spec_name(agent.cost, COST_ALIASES, "cost"),
                 "config": agent.cost.get_config()},
        "dynamics": {"spec": _spec_name(agent.dynamics_spec, DYNAMICS_ALIASES, "dynamics"),
                     "kwargs": agent.dynamics_kwargs, "model": model_meta},
        "layout": agent.layout.to_dict(),
        "horizon": agent.horizon, "max_horizon": agent.max_horizon, "dt": agent.dt,
        "u_max": agent.u_max, "goal_radius": agent.goal_radius,
        "state_names": agent.state_names, "m0": agent.m0, "S0": agent.S0,
        "observed_m0": getattr(agent, "_observed_m0", None),
        "counters": {"iteration": agent.iteration, "n_trials": agent.n_trials,
                     "num_timesteps": agent.num_timesteps, "done": agent.done,
                     "J_prev": agent.J_prev},
        "rng_state": agent.rng.bit_generator.state,
        "history": agent.history,
        "env_id": getattr(getattr(agent.env, "spec", None), "id", None),
        "arrays": {k: {"dtype": str(v.dtype), "shape": list(v.shape)} for k, v in arrays.items()},
    }
    blob = io.BytesIO()
    np.savez(blob, **arrays)
    text = json.dumps(_jsonable(meta), indent=1, allow_nan=True)
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".zip", dir=folder)
    try:
        with os.fdopen(fd, "wb") as fh:
            with zipfile.ZipFile(fh, "w", compression=zipfile.ZIP_DEFLATED) as zf:
                zf.writestr(JSON_MEMBER, text)
                zf.writestr(ARRAYS_MEMBER, blob.getvalue())
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def agent_version() -> str:
    from pilco_agent import __version__
    return __version__


def _require(d, key, kind, where):
    if not isinstance(d, dict) or key not in d:
        raise ArchiveError(f"archive is missing '{key}' in {where}")
    v = d[key]
    if kind is not None and not isinstance(v, kind):
        raise ArchiveError(f"archive field {where}.{key} has type {type(v).__name__}")
    return v


def read_members(path):
    """Open and validate the zip; returns ``(meta dict, arrays dict)``."""
    try:
        zf = zipfile.ZipFile(path)
    except FileNotFoundError:
        raise
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
        raise ArchiveError(f"{path} is not a pilco-agent archive (not a readable zip: {exc})") \
            from None
    with zf:
        names = zf.namelist()
        if sorted(names) != sorted(MEMBERS) or len(names) != len(set(names)):
            raise ArchiveError(f"{path}: unexpected archive members {names}; expected exactly "
                               f"{sorted(MEMBERS)}")
        try:
            info = zf.getinfo(JSON_MEMBER)
            if info.file_size > MAX_JSON_BYTES:
                raise ArchiveError(f"{path}: {JSON_MEMBER} is implausibly large")
            text = zf.read(JSON_MEMBER)
            raw = zf.read(ARRAYS_MEMBER)
        except ArchiveError:
            raise
        except Exception as exc:  # zlib.error, BadZipFile (CRC), EOFError, ...
            raise ArchiveError(f"{path}: archive is corrupted ({type(exc).__name__}: {exc})") \
                from None
    try:
        meta = json.loads(text.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise ArchiveError(f"{path}: {JSON_MEMBER} is not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
        raise ArchiveError(f"{path}: not a pilco-agent archive (format field missing or wrong)")
    version = meta.get("format_version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise ArchiveError(f"{path}: format_version missing or not an integer")
    if version > FORMAT_VERSION:
        raise ArchiveError(f"{path} was written with archive format version {version}; this "
                           f"pilco-agent ({agent_version()}) reads format version "
                           f"{FORMAT_VERSION} and older: upgrade pilco-agent")
    if version < 1:
        raise ArchiveError(f"{path}: invalid format_version {version}")
    manifest = _require(meta, "arrays", dict, "the archive")
    arrays = {}
    try:
        with np.load(io.BytesIO(raw), allow_pickle=False) as npz:
            files = list(npz.files)
            if sorted(files) != sorted(manifest):
                raise ArchiveError(f"{path}: the arrays {sorted(files)} do not match the "
                                   f"manifest {sorted(manifest)}")
            for name in files:
                spec = manifest[name]
                arr = npz[name]
                if (not isinstance(spec, dict) or str(arr.dtype) != spec.get("dtype")
                        or list(arr.shape) != spec.get("shape")
                        or str(arr.dtype) not in ALLOWED_DTYPES):
                    raise ArchiveError(f"{path}: array {name} has dtype {arr.dtype} and shape "
                                       f"{list(arr.shape)}, the manifest says {spec}")
                arrays[name] = arr
    except ArchiveError:
        raise
    except Exception as exc:  # ValueError (pickle refused), BadZipFile, zlib.error, OSError
        raise ArchiveError(f"{path}: the array store is corrupted or holds objects "
                           f"({type(exc).__name__}: {exc})") from None
    return meta, arrays


def _resolve(name, aliases, custom, what):
    if name in aliases:
        target = aliases[name]
        if isinstance(target, str):
            from pilco_agent.agent import _import
            return _import(target)
        return target
    if isinstance(name, str) and name.startswith("custom:") and custom and what in custom:
        return custom[what]
    raise ArchiveError(f"archive names the {what} {name!r}, which is not a built-in; pass "
                       f"custom_objects={{'{what}': TheClass}} to load it")


def read_archive(cls, path, custom_objects=None):
    """Build a :class:`PilcoAgent` from an archive written by :func:`write_archive`."""
    from pilco_agent.agent import COST_ALIASES, DYNAMICS_ALIASES, POLICY_ALIASES
    from pilco_agent.propagation import StateLayout

    meta, arrays = read_members(path)
    try:
        settings = _require(meta, "settings", dict, "the archive")
        layout = StateLayout.from_dict(_require(meta, "layout", dict, "the archive"))
        D, U = layout.state_dim, layout.action_dim
        for key, shape in (("data/states", (None, D)), ("data/actions", (None, U)),
                           ("data/next_states", (None, D)), ("data/trial_ids", (None,))):
            a = arrays.get(key)
            if a is None or a.ndim != len(shape) or any(
                    s is not None and s != n for s, n in zip(shape, a.shape)):
                raise ArchiveError(f"{path}: array {key} missing or of the wrong shape")
        n = arrays["data/states"].shape[0]
        if any(arrays[k].shape[0] != n for k in ("data/actions", "data/next_states",
                                                  "data/trial_ids")):
            raise ArchiveError(f"{path}: the data arrays have different lengths")
        dyn = _require(meta, "dynamics", dict, "the archive")
        agent = cls(policy=_require(meta["policy"], "class", str, "policy"),
                    dynamics=dyn["spec"] if dyn["spec"] in DYNAMICS_ALIASES else _resolve(
                        dyn["spec"], DYNAMICS_ALIASES, custom_objects, "dynamics"),
                    dynamics_kwargs=dyn.get("kwargs") or {},
                    seed=meta.get("seed"), verbose=int(meta.get("verbose", 0)),
                    **{k: v for k, v in settings.items()})
        policy_cls = _resolve(meta["policy"]["class"], POLICY_ALIASES, custom_objects, "policy")
        agent.policy = policy_cls.from_saved(meta["policy"]["config"],
                                             {"params": arrays["policy/params"]})
        agent.policy_spec = meta["policy"]["class"]
        cost_cls = _resolve(_require(meta["cost"], "class", str, "cost"), COST_ALIASES,
                            custom_objects, "cost")
        agent.cost = cost_cls(**meta["cost"]["config"])
        if agent.cost.state_dim != D:
            raise ArchiveError(f"{path}: the cost's state dimension does not match the layout")
        agent.layout = layout
        agent.horizon = int(meta["horizon"])
        agent.max_horizon = int(meta["max_horizon"])
        agent.dt = float(meta["dt"])
        agent.u_max = np.asarray(meta["u_max"], dtype=float).reshape(U)
        agent.goal_radius = float(meta["goal_radius"])
        agent.state_names = list(meta["state_names"])
        agent.m0 = None if meta["m0"] is None else np.asarray(meta["m0"], float).reshape(D)
        agent.S0 = None if meta["S0"] is None else np.asarray(meta["S0"], float).reshape(D, D)
        if meta.get("observed_m0") is not None:
            agent._observed_m0 = np.asarray(meta["observed_m0"], float).reshape(D)
        agent.states = arrays["data/states"].astype(float)
        agent.actions = arrays["data/actions"].astype(float)
        agent.next_states = arrays["data/next_states"].astype(float)
        agent.trial_ids = arrays["data/trial_ids"].astype(int)
        c = _require(meta, "counters", dict, "the archive")
        agent.iteration, agent.n_trials = int(c["iteration"]), int(c["n_trials"])
        agent.num_timesteps, agent.done = int(c["num_timesteps"]), bool(c["done"])
        agent.J_prev = None if c["J_prev"] is None else float(c["J_prev"])
        agent.rng.bit_generator.state = meta["rng_state"]
        agent.history = list(meta.get("history") or [])
        agent.logger.records = list(agent.history)
        model_meta = dyn.get("model")
        if model_meta is not None:
            model_cls = _resolve(model_meta["class"], DYNAMICS_ALIASES, custom_objects,
                                 "dynamics")
            prefix = "model/"
            agent.model = model_cls.from_saved(
                model_meta["config"],
                {k[len(prefix):]: v for k, v in arrays.items() if k.startswith(prefix)})
    except ArchiveError:
        raise
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
        raise ArchiveError(f"{path}: invalid archive contents ({type(exc).__name__}: {exc})") \
            from None
    return agent
