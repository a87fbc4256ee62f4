"""Archive loader under attack: truncations, flipped bytes, extra/missing/duplicate members,
paths outside the archive, pickles, zip bombs, tampered JSON and arrays.

Every malformed file must raise the loader's own :class:`ArchiveError` (``FileNotFoundError``
for a missing file), never run code, never crash. A flipped byte the zip format does not
protect (a timestamp, say) may load; it must then load as a valid agent.

``PILCO_FUZZ_EXAMPLES=2000 python -m pytest tests/test_archive_fuzz.py`` fuzzes harder
(default: a CI-sized number of examples per property).
"""
import io
import json
import os
import pickle
import zipfile

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import pilco_agent  # noqa: F401  (registers the env)
from pilco_agent import PilcoAgent
from pilco_agent.agent import archive
from pilco_agent.agent.archive import ArchiveError

N_EXAMPLES = int(os.environ.get("PILCO_FUZZ_EXAMPLES", "40"))
FUZZ = settings(max_examples=N_EXAMPLES, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

_BASE = {}


def base_bytes() -> bytes:
    """A real archive of a (tiny) trained agent with a fitted GP model, built once."""
    if "bytes" not in _BASE:
        import tempfile
        agent = PilcoAgent("rbf", gym.make("pilco/PendulumODE-v0"), seed=0, horizon=8,
                           opt_max_iter=2, policy_kwargs={"n_basis": 3},
                           dynamics_kwargs={"n_restarts": 0, "max_iter": 20})
        agent.learn(n_iterations=1)
        with tempfile.TemporaryDirectory() as d:
            p = os.path.join(d, "a.zip")
            agent.save(p)
            with open(p, "rb") as fh:
                _BASE["bytes"] = fh.read()
    return _BASE["bytes"]


def members(data: bytes) -> dict:
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        return {n: zf.read(n) for n in zf.namelist()}


def make_zip(items, compression=zipfile.ZIP_DEFLATED) -> bytes:
    """A zip of ``[(name, bytes)]`` in order (duplicates allowed)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=compression) as zf:
        for name, payload in items:
            zf.writestr(name, payload)
    return buf.getvalue()


def base_meta() -> dict:
    return json.loads(members(base_bytes())[archive.JSON_MEMBER])


def base_arrays() -> dict:
    raw = members(base_bytes())[archive.ARRAYS_MEMBER]
    with np.load(io.BytesIO(raw), allow_pickle=False) as npz:
        return {k: npz[k] for k in npz.files}


def pack(meta=None, arrays=None, npz_bytes=None, extra=()) -> bytes:
    meta = base_meta() if meta is None else meta
    if npz_bytes is None:
        buf = io.BytesIO()
        np.savez(buf, **(base_arrays() if arrays is None else arrays))
        npz_bytes = buf.getvalue()
    text = json.dumps(meta) if not isinstance(meta, (bytes, str)) else meta
    return make_zip([(archive.JSON_MEMBER, text), (archive.ARRAYS_MEMBER, npz_bytes), *extra])


def load_bytes(tmp_path_factory, data: bytes, name="x.zip"):
    d = tmp_path_factory.mktemp("fz")
    p = d / name
    p.write_bytes(data)
    return PilcoAgent.load(p)


def expect_archive_error(tmp_path_factory, data: bytes, match=None):
    with pytest.raises(ArchiveError, match=match):
        load_bytes(tmp_path_factory, data)


# ---------------------------------------------------------------------------- sanity
def test_base_archive_loads_and_repacked_loads(tmp_path_factory):
    a = load_bytes(tmp_path_factory, base_bytes())
    b = load_bytes(tmp_path_factory, pack())
    assert a.model is not None and a.iteration == 1
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.policy.get_params(), b.policy.get_params())


def test_missing_file_is_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError):
        PilcoAgent.load(tmp_path / "nope.zip")


def test_archive_without_the_later_settings_loads_with_their_earlier_behaviour(
        tmp_path_factory):
    """An archive written before ``action_repeat``, ``start_distribution``,
    ``opt_ftol_solved`` and ``opt_max_iter_solved`` existed loads with what every agent did
    then (scipy's ftol and ``opt_max_iter`` after a success, too), not with today's
    defaults."""
    from pilco_agent.agent.state import LATER_SETTINGS
    from pilco_agent.rollout.search import DEFAULT_FTOL
    meta = base_meta()
    for k in LATER_SETTINGS:
        meta["agent"]["settings"].pop(k, None)
    a = load_bytes(tmp_path_factory, pack(meta))
    assert a.settings["opt_ftol_solved"] == DEFAULT_FTOL
    assert a.settings["action_repeat"] == 1 and a.settings["start_distribution"] == "task"
    assert a.settings["opt_max_iter_solved"] == a.settings["opt_max_iter"]
    assert load_bytes(tmp_path_factory, base_bytes()).settings["opt_ftol_solved"] == 1e-6


def test_future_version_names_both_versions(tmp_path_factory):
    meta = base_meta()
    meta["format_version"] = archive.FORMAT_VERSION + 1
    with pytest.raises(ArchiveError) as info:
        load_bytes(tmp_path_factory, pack(meta))
    msg = str(info.value)
    assert f"version {archive.FORMAT_VERSION + 1}" in msg
    assert f"format version {archive.FORMAT_VERSION}" in msg


# ---------------------------------------------------------------------------- byte-level fuzz
@FUZZ
@given(cut=st.integers(min_value=0, max_value=10 ** 9))
def test_any_truncation_is_refused(tmp_path_factory, cut):
    data = base_bytes()
    expect_archive_error(tmp_path_factory, data[:cut % len(data)])


@FUZZ
@given(flips=st.lists(st.tuples(st.integers(0, 10 ** 9), st.integers(1, 255)), min_size=1,
                      max_size=8))
def test_flipped_bytes_are_refused_or_harmless(tmp_path_factory, flips):
    data = bytearray(base_bytes())
    for pos, x in flips:
        data[pos % len(data)] ^= x
    try:
        agent = load_bytes(tmp_path_factory, bytes(data))
    except ArchiveError:
        return
    # an unprotected byte (timestamp, attribute) changed: the content must be intact
    ref = load_bytes(tmp_path_factory, base_bytes())
    np.testing.assert_array_equal(agent.states, ref.states)
    np.testing.assert_array_equal(agent.policy.get_params(), ref.policy.get_params())


@FUZZ
@given(junk=st.binary(max_size=400))
def test_random_bytes_are_refused(tmp_path_factory, junk):
    expect_archive_error(tmp_path_factory, junk)


# ---------------------------------------------------------------------------- member lists
NAMES = st.sampled_from([archive.JSON_MEMBER, archive.ARRAYS_MEMBER, "../x", "/etc/passwd",
                         "../pilco_agent.json", "sub/../arrays.npz", "evil.pkl", "dir/",
                         "C:\\x", "pilco_agent.json/"]) | st.text(
    st.characters(min_codepoint=33, exclude_categories=("Cs",)), min_size=1, max_size=12)


@FUZZ
@given(keep=st.sets(st.sampled_from([archive.JSON_MEMBER, archive.ARRAYS_MEMBER])),
       extra=st.lists(st.tuples(NAMES, st.binary(max_size=50)), max_size=3))
def test_extra_missing_and_duplicate_members_are_refused(tmp_path_factory, keep, extra):
    orig = members(base_bytes())
    items = [(n, orig[n]) for n in sorted(keep)] + list(extra)
    names = [n for n, _ in items]
    if sorted(names) == sorted(archive.MEMBERS):
        items = items + [(archive.JSON_MEMBER, orig[archive.JSON_MEMBER])]   # a duplicate
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")      # zipfile warns about duplicate names
        data = make_zip(items)
    expect_archive_error(tmp_path_factory, data, match="members")


def test_paths_outside_the_archive_are_refused(tmp_path_factory):
    orig = members(base_bytes())
    for bad in ("../arrays.npz", "/arrays.npz", "x/../arrays.npz", "./arrays.npz"):
        data = make_zip([(archive.JSON_MEMBER, orig[archive.JSON_MEMBER]),
                         (bad, orig[archive.ARRAYS_MEMBER])])
        expect_archive_error(tmp_path_factory, data, match="members")
    # also inside the array store
    meta = base_meta()
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for k, v in base_arrays().items():
            b = io.BytesIO()
            np.save(b, v)
            zf.writestr(("../" if k == "data/states" else "") + k + ".npy", b.getvalue())
    expect_archive_error(tmp_path_factory, pack(meta, npz_bytes=buf.getvalue()),
                         match="do not match the manifest")


# ---------------------------------------------------------------------------- pickles
class _Evil:
    """Unpickling calls ``open(marker, "w")``: creates the marker file."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _evil_npy(marker) -> bytes:
    b = io.BytesIO()
    np.save(b, np.array([_Evil(str(marker)), 1], dtype=object), allow_pickle=True)
    return b.getvalue()


def test_pickle_payloads_never_run(tmp_path_factory, tmp_path):
    marker = tmp_path / "pwned"
    npy = _evil_npy(marker)
    # the payload is live: numpy *with* pickles allowed would run it
    np.load(io.BytesIO(npy), allow_pickle=True)
    assert marker.exists()
    marker.unlink()

    arrays = base_arrays()
    meta = base_meta()
    evil_store = io.BytesIO()
    with zipfile.ZipFile(evil_store, "w") as zf:
        for k, v in arrays.items():
            b = io.BytesIO()
            np.save(b, v)
            zf.writestr(k + ".npy", npy if k == "policy/params" else b.getvalue())
    cases = {
        "object array in the store": pack(meta, npz_bytes=evil_store.getvalue()),
        "object array, manifest says object": pack(
            {**meta, "arrays": {**meta["arrays"], "policy/params": {"dtype": "object",
                                                                   "shape": [2]}}},
            npz_bytes=evil_store.getvalue()),
        "array store is a pickle": pack(meta, npz_bytes=pickle.dumps(_Evil(str(marker)))),
        "json member is a pickle": pack(pickle.dumps(_Evil(str(marker)))),
        "extra pickle member": pack(meta, extra=[("agent.pkl", pickle.dumps(_Evil(str(marker))))]),
        "whole file is a pickle": pickle.dumps(_Evil(str(marker))),
    }
    for what, data in cases.items():
        with pytest.raises(ArchiveError):
            load_bytes(tmp_path_factory, data)
        assert not marker.exists(), what


# ---------------------------------------------------------------------------- bombs and sizes
def test_huge_declared_sizes_are_refused_before_allocation(tmp_path_factory, monkeypatch):
    meta = base_meta()
    huge = {**meta, "arrays": {**meta["arrays"],
                               "data/states": {"dtype": "float64", "shape": [10 ** 9, 10 ** 9]}}}
    expect_archive_error(tmp_path_factory, pack(huge), match="more than")
    # an .npy header claiming a huge array (manifest agreeing) is refused by the size bound
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for k, v in base_arrays().items():
            b = io.BytesIO()
            np.save(b, v)
            raw = b.getvalue()
            if k == "data/states":
                raw = raw.replace(repr(v.shape).encode(), b"(100000000,)")
            zf.writestr(k + ".npy", raw)
    lie = {**meta, "arrays": {**meta["arrays"],
                              "data/states": {"dtype": "float64", "shape": [10 ** 8]}}}
    # 800 MB declared, a few bytes present: refused by the byte count, nothing allocated
    expect_archive_error(tmp_path_factory, pack(lie, npz_bytes=buf.getvalue()),
                         match="data bytes")
    lie["arrays"]["data/states"]["shape"] = [10 ** 11]
    expect_archive_error(tmp_path_factory, pack(lie, npz_bytes=buf.getvalue()),
                         match="invalid manifest entry")


def test_zip_bombs_are_not_inflated(tmp_path_factory, monkeypatch):
    """A member whose declared size exceeds the limit is refused before reading it; one that
    lies about its size is cut at the declared size and fails its CRC."""
    monkeypatch.setattr(archive, "MAX_JSON_BYTES", 10_000)
    meta = base_meta()
    padded = json.dumps(meta) + " " * 2_000_000              # compresses to a few KiB
    data = pack(padded)
    assert len(data) < 20_000
    expect_archive_error(tmp_path_factory, data, match="implausibly large")
    monkeypatch.undo()
    # lie: declare a small size in the central directory and the local header
    good = pack()
    zf = zipfile.ZipFile(io.BytesIO(good))
    info = zf.getinfo(archive.JSON_MEMBER)
    size = info.file_size.to_bytes(4, "little")
    small = (info.file_size // 2).to_bytes(4, "little")
    lied = good.replace(info.CRC.to_bytes(4, "little") + info.compress_size.to_bytes(4, "little")
                        + size, info.CRC.to_bytes(4, "little")
                        + info.compress_size.to_bytes(4, "little") + small)
    assert lied != good
    expect_archive_error(tmp_path_factory, lied)


def test_unsupported_compression_and_encryption_flags(tmp_path_factory):
    data = bytearray(pack())
    zf = zipfile.ZipFile(io.BytesIO(bytes(data)))
    off = zf.getinfo(archive.JSON_MEMBER).header_offset
    cd = bytes(data).rfind(b"PK\x01\x02" + bytes(data)[bytes(data).find(b"PK\x01\x02") + 4:
                                                        bytes(data).find(b"PK\x01\x02") + 6])
    assert off == 0 and cd > 0
    enc = bytearray(data)
    cdir = bytes(enc).find(b"PK\x01\x02")
    enc[cdir + 8] |= 0x1                                    # general purpose flag: encrypted
    expect_archive_error(tmp_path_factory, bytes(enc), match="encrypted")
    comp = bytearray(data)
    comp[cdir + 10] = 99                                     # compression method 99
    expect_archive_error(tmp_path_factory, bytes(comp))


# ---------------------------------------------------------------------------- tampered JSON
def _paths(obj, prefix=()):
    out = [prefix] if prefix else []
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(obj, list) and len(obj) <= 8:
        for i, v in enumerate(obj):
            out += _paths(v, prefix + (i,))
    return out


_META_PATHS = None


def meta_paths():
    global _META_PATHS
    if _META_PATHS is None:
        meta = base_meta()
        meta["agent"].pop("history")        # free-form records: any JSON is fine there
        _META_PATHS = [p for p in _paths(meta) if "rng_state" not in p[:2] or len(p) <= 3]
    return _META_PATHS


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-10 ** 20, 10 ** 20)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=6)
    | st.sampled_from([0, 1, -1, 2, 0.5, "rbf", "gp", "custom:os:system", "fixed"]),
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=4), c, max_size=3),
    max_leaves=6)


@FUZZ
@given(data=st.data())
def test_tampered_json_fields_are_refused_or_load_validly(tmp_path_factory, data):
    meta = base_meta()
    path = data.draw(st.sampled_from(meta_paths()), label="path")
    holder = meta
    for k in path[:-1]:
        holder = holder[k]
    if data.draw(st.booleans(), label="delete") and isinstance(holder, dict):
        del holder[path[-1]]
    else:
        holder[path[-1]] = data.draw(JSON_VALUES, label="value")
    try:
        agent = load_bytes(tmp_path_factory, pack(meta))
    except ArchiveError:
        return
    # accepted: it must be a coherent agent that can act
    D = agent.layout.state_dim
    u, _ = agent.predict(np.zeros(D))
    assert u.shape == (agent.layout.action_dim,) and np.all(np.isfinite(u))


@pytest.mark.parametrize("field, value, match", [
    (("agent", "settings", "horizon"), "ten", "settings.horizon"),
    (("agent", "settings", "evaluation"), "sometimes", "settings.evaluation"),
    (("agent", "settings", "surprise"), 1, "settings.surprise"),
    (("agent", "settings", "discount"), float("nan"), "settings.discount"),
    (("agent", "settings", "max_horizon"), 1, "settings.max_horizon"),
    (("agent", "counters", "horizon"), -3, "counters.horizon"),
    (("agent", "task", "u_max"), [1.0, 2.0], "task.u_max"),
    (("agent", "task", "dt"), float("inf"), "task.dt"),
    (("agent", "seed_entropy"), -1, "seed_entropy"),
    (("agent", "layout", "policy_inputs"), [0, 99], "layout.policy_inputs"),
    (("agent", "layout", "state_dim"), True, "layout.state_dim"),
    (("agent", "counters", "done"), "yes", "counters.done"),
    (("agent", "rng_state", "bit_generator"), "MT19937", "rng_state"),
    (("agent", "rng_state", "state"), {"state": "x"}, "rng_state"),
    (("agent", "policy", "class"), "custom:os:system", "not a built-in"),
    (("agent", "dynamics", "model", "class"), "custom:builtins:eval", "not a built-in"),
    (("agent", "policy", "config", "n_basis"), 1e400, "invalid archive contents"),
    (("agent", "cost", "config", "width"), "wide", "invalid archive contents"),
    (("agent", "history"), {"a": 1}, "history"),
    (("agent",), None, "meta"),
])
def test_wrong_json_types_are_named(tmp_path_factory, field, value, match):
    meta = base_meta()
    holder = meta
    for k in field[:-1]:
        holder = holder[k]
    holder[field[-1]] = value
    expect_archive_error(tmp_path_factory, pack(meta), match=match)


# ---------------------------------------------------------------------------- tampered arrays
ARRAY_VALUES = st.one_of(
    st.builds(lambda n: np.zeros(n), st.integers(0, 5)),
    st.builds(lambda n, m: np.ones((n, m), dtype=np.float32), st.integers(0, 4),
              st.integers(0, 4)),
    st.builds(lambda n: np.arange(n), st.integers(0, 30)),
    st.just(np.array([np.nan, 1.0])), st.just(np.array(["a", "b"])),
    st.just(np.array([1 + 2j])), st.just(np.zeros((2, 2), dtype=np.uint8)),
    st.just(np.array([[np.inf] * 2] * 20)))


@FUZZ
@given(data=st.data())
def test_tampered_arrays_are_refused_or_load_validly(tmp_path_factory, data):
    arrays = base_arrays()
    meta = base_meta()
    name = data.draw(st.sampled_from(sorted(arrays)), label="array")
    new = data.draw(ARRAY_VALUES, label="value")
    arrays[name] = new
    if data.draw(st.booleans(), label="fix manifest"):   # an attacker who updates the JSON too
        meta["arrays"][name] = {"dtype": str(new.dtype), "shape": list(new.shape)}
    try:
        agent = load_bytes(tmp_path_factory, pack(meta, arrays))
    except ArchiveError:
        return
    u, _ = agent.predict(np.zeros(agent.layout.state_dim))
    assert np.all(np.isfinite(u))


def test_array_manifest_mismatches_are_named(tmp_path_factory):
    arrays = base_arrays()
    arrays["data/states"] = arrays["data/states"].astype(np.float32)
    expect_archive_error(tmp_path_factory, pack(None, arrays), match="manifest says")
    arrays = base_arrays()
    arrays["extra"] = np.zeros(3)
    expect_archive_error(tmp_path_factory, pack(None, arrays), match="do not match the manifest")
    meta = base_meta()
    arrays = base_arrays()
    arrays["data/states"] = arrays["data/states"].copy()
    arrays["data/states"][0, 0] = np.nan
    meta["arrays"]["data/states"]["dtype"] = "float64"
    expect_archive_error(tmp_path_factory, pack(meta, arrays), match="NaN")


def test_unusual_but_accepted_settings_round_trip(tmp_path):
    """The validator is never stricter than the constructor: an agent can always load its own
    archive (here one that has not learned yet: empty data, no model)."""
    m, S = np.array([0.0, 0.1]), 0.02 * np.eye(2)
    agent = PilcoAgent("linear", gym.make("pilco/PendulumODE-v0"), seed=7, verbose=3,
                       discount=0.0, horizon_extension=-1.0, max_horizon=40, opt_restarts=0,
                       opt_max_iter=0, evaluation="dynamic", eps_eval=-0.5, exploration=-0.2,
                       angle_dims=(np.int64(1),), initial_mean=m, initial_cov=S,
                       extra_initial_states=[(m + 0.1, S)], trial_steps="horizon")
    agent.save(tmp_path / "a.zip")
    loaded = PilcoAgent.load(tmp_path / "a.zip")
    assert len(loaded.extra_starts) == 1
    np.testing.assert_array_equal(loaded.extra_starts[0][0], m + 0.1)
    np.testing.assert_array_equal(loaded.extra_starts[0][1], S)
    assert loaded.states.shape == (0, 2) and loaded.model is None and loaded.verbose == 3
    assert loaded.settings == agent.settings
    np.testing.assert_array_equal(loaded.start_mean, m)


# ---------------------------------------------------------------------------- versions
V1 = os.path.join(os.path.dirname(__file__), "data", "agent_format_v1.zip")


def test_format_1_archive_is_upgraded_on_load():
    """``tests/data/agent_format_v1.zip`` was written by the format-1 writer (pilco-agent
    before the agent package: seed 0, horizon 8, 3 RBF bases, one iteration)."""
    with zipfile.ZipFile(V1) as zf:
        assert json.loads(zf.read(archive.JSON_MEMBER))["format_version"] == 1
    a = PilcoAgent.load(V1)
    assert (a.iteration, a.n_trials, a.horizon, a.num_timesteps) == (1, 2, 8, 16)
    assert a.settings["trial_steps"] == "initial" and a.settings["max_horizon"] == 12
    assert a.seed == 0 and a.seed_entropy == 0 and a.model is not None
    u, _ = a.predict(np.array([[0.1, 0.2], [0.0, 3.0], [-1.0, 1.0]]))
    # the actions the format-1 agent gave for these observations when it was saved
    np.testing.assert_allclose(u[:, 0], [2.3706376552581787, 2.2413206100463867,
                                         1.4465633630752563], rtol=0, atol=1e-7)


def test_format_1_archive_resaves_as_the_current_format(tmp_path):
    a = PilcoAgent.load(V1)
    a.save(tmp_path / "v2.zip")
    with zipfile.ZipFile(tmp_path / "v2.zip") as zf:
        assert json.loads(zf.read(archive.JSON_MEMBER))["format_version"] == 2
    b = PilcoAgent.load(tmp_path / "v2.zip")
    obs = np.random.default_rng(0).normal(size=(5, 2))
    np.testing.assert_array_equal(a.predict(obs)[0], b.predict(obs)[0])
    np.testing.assert_array_equal(a.states, b.states)


def test_unknown_old_version_is_refused_naming_it(tmp_path_factory):
    meta = base_meta()
    meta["format_version"] = 0
    expect_archive_error(tmp_path_factory, pack(meta), match="format_version 0")
    with zipfile.ZipFile(V1) as zf:
        old = json.loads(zf.read(archive.JSON_MEMBER))
        raw = zf.read(archive.ARRAYS_MEMBER)
    del old["counters"]
    expect_archive_error(tmp_path_factory, pack(old, npz_bytes=raw),
                         match=r"format version 1.*counters")


def test_npy_members_are_read_by_numpys_reader_without_pickles(monkeypatch, tmp_path_factory):
    calls = []
    real = np.lib.format.read_array

    def spy(fp, allow_pickle=False, **kw):
        calls.append(allow_pickle)
        return real(fp, allow_pickle=allow_pickle, **kw)
    monkeypatch.setattr(np.lib.format, "read_array", spy)
    load_bytes(tmp_path_factory, base_bytes())
    assert calls and not any(calls) and len(calls) == len(base_meta()["arrays"])
    # trailing bytes after an array's data are refused
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for k, v in base_arrays().items():
            b = io.BytesIO()
            np.save(b, v)
            zf.writestr(k + ".npy", b.getvalue() + (b"\0" * 8 if k == "policy/params" else b""))
    expect_archive_error(tmp_path_factory, pack(npz_bytes=buf.getvalue()), match="data bytes")
