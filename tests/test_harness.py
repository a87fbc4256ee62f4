"""The comparison harness: metrics against hand-computed episodes, every agent kind on tiny
budgets, identical results serially / with joblib / on a Dask LocalCluster, resumable sweeps."""
import gzip
import json

import gymnasium as gym
import numpy as np
import pytest

import pilco_agent  # noqa: F401
from pilco_agent import registry
from pilco_agent.envs.pendulum import PendulumODEEnv
from pilco_agent.harness import (
    AGENT_KINDS,
    AgentSpec,
    AngleFeatureObservation,
    Experiment,
    ResultStore,
    aggregate,
    drop_cut_tail,
    episode_metrics,
    evaluate_agent,
    evaluation_summary,
    interaction_ratio,
    learning_curve,
    make_env,
    read_records,
    run_experiment,
    run_summary,
    run_task,
    strip_timing,
)
from pilco_agent.harness import experiment as experiment_mod
from pilco_agent.harness.agents import (
    PILCO_PREFIX,
    SB3_KINDS,
    agent_kinds,
    build_agent,
    is_pilco,
    load_agent,
    pilco_settings,
    sb3_settings,
)
from pilco_agent.task import Success, TaskSpec

PILCO_FAST = {"horizon": 10, "opt_max_iter": 3, "policy_kwargs": {"n_basis": 5}}
#: quick settings per model class (a model not listed runs with its defaults: the data of a
#: one-iteration run are 20 transitions)
DYN_FAST = {"GPModel": {"n_restarts": 0, "max_iter": 30},
            "SparseGPModel": {"n_restarts": 0, "max_iter": 30},
            "ConvolutionProcessModel": {"n_restarts": 0, "max_iter": 30},
            "PBPModel": {"hidden": [10], "epochs": 5}}
SB3_FAST = {"sac": {"learning_starts": 40, "batch_size": 32},
            "td3": {"learning_starts": 40, "batch_size": 32},
            "ppo": {"n_steps": 40, "batch_size": 20, "n_epochs": 1},
            "sac-hur": {"learning_starts": 40, "batch_size": 32, "gradient_steps": 2},
            "tqc": {"learning_starts": 40, "batch_size": 32, "train_freq": 1,
                    "gradient_steps": 1},     # the kind's 64-step rollouts overshoot 80 steps
            "crossq": {"learning_starts": 40, "batch_size": 32}}


def dyn_fast(kind):
    """The quick model settings of a PILCO kind, by the class its registry alias names."""
    cls, _ = registry.resolve("dynamics", kind[len(PILCO_PREFIX):])
    return dict(DYN_FAST.get(cls.__name__, {}))


def tiny_spec(kind, **kw):
    if is_pilco(kind):
        return AgentSpec(kind, {**PILCO_FAST, "dynamics_kwargs": dyn_fast(kind)},
                         n_iterations=kw.pop("n_iterations", 1), **kw)
    return AgentSpec(kind, SB3_FAST[kind], budget=kw.pop("budget", 80),
                     eval_every=kw.pop("eval_every", 40), **kw)


# ------------------------------------------------------------------------- metrics
#: a task whose goal distance is the absolute value of the state's second component
TASK = TaskSpec(dt=0.1, success=Success(distance=lambda x: np.abs(x[:, 1]), radius=0.2,
                                        hold_seconds=1.0))


def _states(d):
    """States ``[T, 2]`` whose goal distance under ``TASK`` is ``d`` (first component noise)."""
    d = np.asarray(d, float)
    return np.stack([np.linspace(-3.0, 3.0, d.size), -d], axis=1)


def test_episode_metrics_hand_computed():
    # 8 steps outside the goal (0.2), back out once at step 10, then inside to the end (20)
    d = np.array([1.9, 1.5, 1.0, 0.8, 0.5, 0.4, 0.3, 0.25, 0.1, 0.3] + [0.05] * 10)
    c = np.linspace(0.9, 0.0, 20)
    m = episode_metrics(_states(d), c, TASK)
    assert m["success"] is True                   # the last 10 steps (1 s) are all inside
    assert m["completion_time"] == pytest.approx(1.1)   # inside from d_11 on, at t = 11 dt
    assert m["J"] == pytest.approx(float(np.sum(c)))
    assert m["steps"] == 20
    # inside for only the last 9 steps: no success, completion time still defined
    d2 = d.copy()
    d2[10] = 0.21
    m2 = episode_metrics(_states(d2), c, TASK)
    assert m2["success"] is False and m2["completion_time"] == pytest.approx(1.2)
    # ends outside: neither
    m3 = episode_metrics(_states(np.r_[d[:-1], 0.5]), c, TASK)
    assert m3["success"] is False and m3["completion_time"] is None
    # the hold time and the radius are the task's: a 0.5 s hold succeeds with 9 steps inside,
    # a radius of 0.04 never
    half = TASK.with_changes(success=Success(TASK.success.distance, 0.2, hold_seconds=0.5))
    assert episode_metrics(_states(d2), c, half)["success"] is True
    tight = TASK.with_changes(success=Success(TASK.success.distance, 0.04))
    assert episode_metrics(_states(d), c, tight)["success"] is False
    # no success measure (no task, or a task without one): not measured, J still counted
    for task in (None, TASK.with_changes(success=None)):
        m4 = episode_metrics(_states(d), c, task)
        assert m4["success"] is None and m4["completion_time"] is None
        assert m4["J"] == pytest.approx(float(np.sum(c))) and m4["steps"] == 20
    with pytest.raises(ValueError, match="same T"):
        episode_metrics(_states(d), c[:-1], TASK)
    with pytest.raises(ValueError, match="some episodes measured"):
        evaluation_summary([m, m4])


def _ev(t, rate, J, trials, ct=None):
    return {"interaction_seconds": t, "success_rate": rate, "J_mean": J, "trials": trials,
            "completion_time": ct, "timesteps": round(t * 10)}


def test_run_summary_aggregate_and_learning_curve_hand_computed():
    runs = [
        {"agent": "a", "seed": 0, "interaction_seconds": 12.0, "wall_seconds": 5.0,
         "evaluations": [_ev(8.0, 0.0, 30.0, 2), _ev(12.0, 1.0, 10.0, 3, 1.5)]},
        {"agent": "a", "seed": 1, "interaction_seconds": 12.0, "wall_seconds": 7.0,
         "evaluations": [_ev(4.0, 0.5, 20.0, 1, 2.0), _ev(12.0, 0.4, 18.0, 3)]},
        {"agent": "b", "seed": 0, "interaction_seconds": 100.0, "wall_seconds": 1.0,
         "evaluations": [_ev(50.0, 0.0, 39.0, 13), _ev(100.0, 1.0, 12.0, 25, 1.0)]},
    ]
    s0, s1 = run_summary(runs[0]), run_summary(runs[1])
    assert s0["first_success_seconds"] == 12.0 and s0["trials_to_first_success"] == 3
    # a PILCO evaluation runs after the policy's own trial: that trial is not data it learned from
    pilco = dict(runs[0], evaluations=[dict(ev, timesteps_with_trial=ev["timesteps"] + 40)
                                       for ev in runs[0]["evaluations"]])
    assert run_summary(pilco)["trials_to_first_success"] == 2
    assert s0["final_success"] is True and s0["final_J"] == 10.0
    assert s1["first_success_seconds"] == 4.0 and s1["final_success"] is False
    agg = aggregate(runs)
    assert list(agg) == ["a", "b"]
    assert agg["a"]["success_rate"] == pytest.approx(0.7)
    assert agg["a"]["J"]["median"] == pytest.approx(14.0)
    assert agg["a"]["J"]["mean"] == pytest.approx(14.0)
    assert agg["a"]["first_success_seconds"]["median"] == pytest.approx(8.0)
    assert agg["a"]["runs_solved"] == 1.0
    assert agg["a"]["completion_time"]["n"] == 1     # only run 0 ended with a completion
    assert agg["a"]["wall_seconds"]["median"] == pytest.approx(6.0)
    c = learning_curve(runs[:2])
    assert c["seconds"] == [4.0, 8.0, 12.0]
    # t=4: run 0 not yet evaluated (counts as failure), run 1 at 0.5
    np.testing.assert_allclose(c["success_rate"], [0.25, 0.25, 0.7])
    assert c["J_median"] == [20.0, 25.0, 14.0]
    curves = {"a": c, "b": learning_curve(runs[2:])}
    r = interaction_ratio(curves, "a")                  # target = a's final rate 0.7
    assert r["a"]["seconds"] == 12.0 and r["b"]["seconds"] == 100.0
    assert r["b"]["ratio"] == pytest.approx(100.0 / 12.0)
    assert r["a"]["ratio_above"] is None and r["a"]["best_rate"] == pytest.approx(0.7)
    never = interaction_ratio(curves, "a", rate=0.9)    # a itself never reaches 0.9: no ratio
    assert never["a"]["seconds"] is None and never["a"]["ratio_above"] is None
    assert never["b"]["seconds"] == 100.0 and never["b"]["ratio"] is None
    r = interaction_ratio({"a": c, "slow": {"seconds": [100.0, 300.0],
                                            "success_rate": [0.0, 0.5]}}, "a")
    assert r["slow"]["seconds"] is None and r["slow"]["max_seconds"] == 300.0
    assert r["slow"]["ratio_above"] == pytest.approx(300.0 / 12.0)    # a bound, not a ratio
    assert r["slow"]["best_rate"] == 0.5
    from pilco_agent.harness.reproduce import _ratio_table
    table = _ratio_table(r)
    assert "| slow | 0.70 | not reached in 300 s | > 25 | 0.50 | - |" in table
    assert "| a | 0.70 | 12.0 s | 1.0 | 0.70 | - |" in table
    from pilco_agent.harness.reproduce import _ratio_md
    gp = {"seconds": [4.0, 8.0, 12.0], "success_rate": [0.0, 0.6, 0.95]}
    sac = {"seconds": [100.0, 200.0, 300.0], "success_rate": [0.2, 0.5, 0.92]}
    rows = _ratio_md({"gp": gp, "sac": sac}).splitlines()[2:]
    assert rows == ["| gp | 0.95 | 12.0 s | 1.0 | 0.95 | - |",
                    "| sac | 0.95 | not reached in 300 s | > 25 | 0.92 | - |",
                    "| gp | 0.90 | 12.0 s | 1.0 | 0.95 | - |",
                    "| sac | 0.90 | 300.0 s | 25.0 | 0.92 | - |",
                    "| gp | 0.50 | 8.0 s | 1.0 | 0.95 | - |",
                    "| sac | 0.50 | 200.0 s | 25.0 | 0.92 | - |"]
    ev = evaluation_summary([{"success": True, "completion_time": 1.0, "J": 3.0},
                             {"success": False, "completion_time": None, "J": 5.0}])
    assert ev["success_rate"] == 0.5 and ev["J_mean"] == 4.0 and ev["completion_time"] == 1.0


# ------------------------------------------------------------------------- agents, evaluation
def test_angle_feature_observation_and_settings():
    env = AngleFeatureObservation(make_env("pilco/PendulumODE-v0"))
    obs, _ = env.reset(seed=3)
    raw = env.unwrapped.state
    np.testing.assert_allclose(obs, [np.cos(raw[1]), np.sin(raw[1]), raw[0]], rtol=1e-6)
    assert env.observation_space.shape == (3,)
    # the angles come from the TaskSpec: the cart-pole's angle is its last dimension
    cart = make_env("pilco/CartPoleSwingUp-v0", kind="sac", record_raw=True)
    assert isinstance(cart, AngleFeatureObservation) and cart.angle_dims == [3]
    obs, info = cart.reset(seed=1)
    x = info["raw_observation"]
    np.testing.assert_allclose(obs, [np.cos(x[3]), np.sin(x[3]), x[0], x[1], x[2]], rtol=1e-6)
    obs, _, _, _, info = cart.step(np.zeros(1, np.float32))
    x = info["raw_observation"]
    np.testing.assert_allclose(obs, [np.cos(x[3]), np.sin(x[3]), x[0], x[1], x[2]], rtol=1e-6)
    assert make_env("pilco/CartPoleSwingUp-v0", kind="pilco-gp").observation_space.shape == (4,)
    with pytest.raises(ValueError, match="outside"):
        AngleFeatureObservation(make_env("pilco/PendulumODE-v0"), angle_dims=[2])
    with pytest.raises(ValueError, match="cannot be made"):
        make_env("pilco/NoSuchEnv-v0")
    s = pilco_settings("pilco-pbp-diagonal", {"dynamics_kwargs": {"epochs": 3}, "horizon": 7})
    assert s == {"dynamics": "pbp-diagonal", "dynamics_kwargs": {"epochs": 3}, "horizon": 7}
    agent = build_agent("pilco-pbp-diagonal", make_env("pilco/PendulumODE-v0"), 0,
                        {"dynamics_kwargs": {"epochs": 3}})
    assert (agent.dynamics_spec, agent.dynamics_kwargs) == ("pbp-diagonal", {"epochs": 3})
    # the registry variant's keywords under the user's
    config = registry.build("dynamics", agent.dynamics_spec, **agent.dynamics_kwargs).get_config()
    assert config["propagation"] == "diagonal" and config["epochs"] == 3
    assert sb3_settings("td3", {"policy_kwargs": {"net_arch": [8]}})["policy_kwargs"] == {
        "net_arch": [8]}
    with pytest.raises(ValueError, match="unknown agent kind"):
        AgentSpec("dqn")
    with pytest.raises(ValueError, match="n_iterations"):
        AgentSpec("sac", n_iterations=3)
    with pytest.raises(ValueError, match="unique"):
        Experiment([AgentSpec("sac"), AgentSpec("sac")])


class _Recorder:
    """An SB3-style agent with a fixed linear policy that records each episode's first obs."""

    def __init__(self, gain):
        self.gain, self.starts = gain, []

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        if episode_start is not None and episode_start[0]:
            self.starts.append(np.array(obs[0], float))
        return np.clip(self.gain * obs[:, :1], -2.5, 2.5).astype(np.float32), None


def test_pilco_kinds_are_the_registry_dynamics(monkeypatch):
    assert {k for k in AGENT_KINDS if is_pilco(k)} == {
        PILCO_PREFIX + a for a in registry.names("dynamics")}
    assert set(SB3_KINDS) == {"sac", "td3", "ppo", "sac-hur", "tqc", "crossq"}
    assert not any(is_pilco(k) for k in SB3_KINDS)
    # a model added to the registry is a harness kind, a CLI choice and a reproduction model
    # without an edit anywhere else
    monkeypatch.setitem(registry.DYNAMICS, "gp-quick", registry.Entry(
        "pilco_agent.models.gp:GPModel", {"n_restarts": 0, "max_iter": 30}, "a GP variant"))
    assert "pilco-gp-quick" in agent_kinds() and is_pilco("pilco-gp-quick")
    agent = build_agent("pilco-gp-quick", make_env("pilco/PendulumODE-v0"), 0, PILCO_FAST)
    model = registry.build("dynamics", agent.dynamics_spec, **agent.dynamics_kwargs)
    assert type(model).__name__ == "GPModel" and model.get_config()["n_restarts"] == 0
    assert AgentSpec("pilco-gp-quick").kind == "pilco-gp-quick"
    from pilco_agent.cli import build_parser
    from pilco_agent.harness.reproduce import parse_models
    args = build_parser().parse_args(["train", "--agent", "pilco-gp-quick"])
    assert args.agent == "pilco-gp-quick"
    assert parse_models("gp-quick,pbp") == ["gp-quick", "pbp-diagonal", "pbp-full"]
    with pytest.raises(ValueError, match="unknown model"):
        parse_models("svm")


def test_success_is_measured_on_raw_states_through_any_wrapper():
    """A policy that does nothing from exactly upright stays there: every episode succeeds,
    whether the agent sees raw states (PILCO) or SB3's angle features, with identical
    metrics; from the default start (hanging down) none does."""
    upright = {"initial_mean": [0.0, float(np.pi)], "initial_cov": np.zeros((2, 2)).tolist()}
    evs = {kind: evaluate_agent(_Recorder(0.0), "pilco/PendulumODE-v0", upright, kind, 2, 5)
           for kind in ("pilco-gp", "sac")}
    assert evs["pilco-gp"]["success_rate"] == 1.0
    assert evs["pilco-gp"]["completion_time"] == pytest.approx(0.1)
    assert evs["pilco-gp"]["J_mean"] < 1e-6
    assert evs["sac"]["episodes"] == evs["pilco-gp"]["episodes"]
    down = evaluate_agent(_Recorder(0.0), "pilco/PendulumODE-v0", None, "sac", 2, 5)
    assert down["success_rate"] == 0.0 and down["completion_time"] is None


def test_every_agent_meets_the_same_seeded_episodes():
    runs = {}
    for kind, gain in (("pilco-gp", 0.0), ("pilco-gp", 3.0), ("sac", 1.0)):
        agent = _Recorder(gain)
        ev = evaluate_agent(agent, "pilco/PendulumODE-v0", None, kind, 3, 123)
        runs[(kind, gain)] = (agent.starts, ev)
    a, b, c = runs.values()
    assert len(a[0]) == 3
    np.testing.assert_array_equal(np.array(a[0]), np.array(b[0]))  # same starts, any policy
    # the SB3 agent sees [cos, sin, omega] of the same start states
    for raw, feat in zip(a[0], c[0], strict=True):
        np.testing.assert_allclose(feat, [np.cos(raw[1]), np.sin(raw[1]), raw[0]], rtol=1e-5)
    assert len({tuple(s) for s in a[0]}) == 3                     # episodes differ
    # doing nothing from hanging down: cost near 1 every step, never a success
    assert a[1]["success_rate"] == 0.0 and 39.0 < a[1]["J_mean"] <= 40.0
    assert all(e["steps"] == 40 for e in a[1]["episodes"])


@pytest.fixture(scope="module")
def tiny_runs():
    exp = Experiment([tiny_spec(k) for k in AGENT_KINDS], seeds=[0], eval_episodes=2,
                     diagnostics=(1,), diagnostics_grid={"n": 5})
    return {t["agent"]: run_task(t) for t in exp.tasks()}


@pytest.mark.parametrize("kind", AGENT_KINDS)
def test_every_agent_kind_gives_well_formed_results(tiny_runs, kind):
    r = tiny_runs[kind]
    json.dumps(r)                                            # JSON-able as stored
    assert r["error"] is None
    assert r["agent"] == kind and r["seed"] == 0 and r["dt"] == pytest.approx(0.1)
    # what the numbers may depend on beyond the task (round-off differs between platforms)
    assert r["platform"]["numpy"] == np.__version__ and r["platform"]["pilco-agent"]
    assert r["platform"]["blas"] and isinstance(r["platform"]["cpu"], str)
    evs = r["evaluations"]
    if kind.startswith("pilco"):
        assert r["timesteps"] == 20 and r["trials"] == 2     # 1 random + 1 policy trial
        assert len(evs) == 1 and evs[0]["iteration"] == 1 and evs[0]["trials"] == 2
        # the evaluated policy was learned from the random trial only
        assert evs[0]["timesteps"] == 10 and evs[0]["timesteps_with_trial"] == 20
        assert len(r["history"]) == 1
        snap = r["diagnostics"]["snapshots"]["1"]
        assert len(snap["error"]["mean"]) == 2 and len(snap["mean_u0"]) == 25
        assert set(snap["log_det"]) == {"0.0", "-2.5", "1.25"}
        assert all(np.isfinite(snap["log_det"]["0.0"]))
        assert len(r["diagnostics"]["cost_initial"]["cost_mean"]) == 10
    else:
        assert r["timesteps"] == 80 and r["trials"] == 2     # two 40-step episodes
        assert [e["timesteps"] for e in evs] == [40, 80]
        assert [e["trials"] for e in evs] == [1, 2]
    assert r["interaction_seconds"] == pytest.approx(r["timesteps"] * 0.1)
    for ev in evs:
        assert ev["n_episodes"] == 2 and len(ev["episodes"]) == 2
        assert 0.0 <= ev["success_rate"] <= 1.0
        assert ev["interaction_seconds"] == pytest.approx(ev["timesteps"] * 0.1)
        for e in ev["episodes"]:
            assert e["steps"] == 40 and 0.0 <= e["J"] <= 40.0
    assert r["wall_seconds"] > 0 and r["key"].startswith(f"{kind}|seed=0|")
    s = run_summary(r)
    assert s["final_J"] == evs[-1]["J_mean"]


class _PendulumWithoutSuccess(PendulumODEEnv):
    """The pendulum with its cost but no success measure."""

    @property
    def task_spec(self):
        return super().task_spec.with_changes(success=None)


NO_SUCCESS_ENV = "test/PendulumWithoutSuccess-v0"
if NO_SUCCESS_ENV not in gym.registry:
    gym.register(NO_SUCCESS_ENV, entry_point=_PendulumWithoutSuccess, max_episode_steps=40)


def test_an_env_without_success_measure_reports_not_measured(tmp_path):
    exp = Experiment([tiny_spec("pilco-gp"), tiny_spec("ppo", budget=40, eval_every=40)],
                     seeds=[0], env_id=NO_SUCCESS_ENV, eval_episodes=2)
    runs = run_experiment(exp, tmp_path / "r.jsonl", backend="serial", progress=False)
    for r in runs:
        assert r["error"] is None and r["success_measured"] is False and r["evaluations"]
        for ev in r["evaluations"]:
            assert ev["success_rate"] is None and ev["completion_time"] is None
            assert all(e["success"] is None for e in ev["episodes"])
            assert 0.0 < ev["J_mean"] <= 40.0
        s = run_summary(r)
        assert s["final_success"] is None and s["first_success_seconds"] is None
    pilco = runs[0]
    assert pilco["history"][0]["success"] is None
    agg = aggregate(runs)
    for name in ("pilco-gp", "ppo"):
        a = agg[name]
        assert a["success_measured"] is False
        assert a["success_rate"] is None and a["runs_solved"] is None
        assert a["J"]["n"] == 1
    curves = {name: learning_curve([r for r in runs if r["agent"] == name])
              for name in ("pilco-gp", "ppo")}
    assert all(rate is None for c in curves.values() for rate in c["success_rate"])
    ratio = interaction_ratio(curves, "pilco-gp")
    assert ratio["ppo"]["target_rate"] is None and ratio["ppo"]["ratio"] is None
    from pilco_agent.cli import _summary_markdown
    from pilco_agent.harness.plots import plot_learning_curves
    assert "| pilco-gp | 1 |" in _summary_markdown(runs)
    assert "not measured" in _summary_markdown(runs)
    plot_learning_curves(curves, tmp_path / "curves.png")
    assert (tmp_path / "curves.png").stat().st_size > 0
    # a run of the pendulum (success measured) among them: only it counts for success
    mixed = aggregate([dict(runs[1], success_measured=True,
                            evaluations=[dict(ev, success_rate=1.0)
                                         for ev in runs[1]["evaluations"]]), runs[1]])
    assert mixed["ppo"]["success_rate"] == 1.0 and mixed["ppo"]["n_runs"] == 2


# ------------------------------------------------------------------------- backends
def _determinism_experiment():
    return Experiment([tiny_spec("pilco-gp"), tiny_spec("sac", budget=60, eval_every=30)],
                      seeds=[0, 1], eval_episodes=1)


@pytest.fixture(scope="module")
def serial_runs(tmp_path_factory):
    path = tmp_path_factory.mktemp("serial") / "r.jsonl"
    return run_experiment(_determinism_experiment(), path, backend="serial", progress=False)


def test_seeds_matter_and_runs_are_reproducible(serial_runs):
    a = {(r["agent"], r["seed"]): r for r in serial_runs}
    assert len(a) == 4 and all(r["error"] is None and r["evaluations"] for r in serial_runs)
    assert a[("pilco-gp", 0)]["history"][0]["predicted_return"] != \
        a[("pilco-gp", 1)]["history"][0]["predicted_return"]
    assert a[("sac", 0)]["evaluations"][-1]["J_mean"] != a[("sac", 1)]["evaluations"][-1]["J_mean"]


def test_joblib_gives_identical_results(serial_runs, tmp_path):
    runs = run_experiment(_determinism_experiment(), tmp_path / "r.jsonl", backend="joblib",
                          n_jobs=2, progress=False)
    assert [strip_timing(r) for r in runs] == [strip_timing(r) for r in serial_runs]


@pytest.mark.slow  # a Dask cluster: the joblib test above covers the process backend
def test_dask_local_cluster_gives_identical_results(serial_runs, tmp_path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  protocol="tcp://", host="127.0.0.1",
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        runs = run_experiment(_determinism_experiment(), tmp_path / "r.jsonl", backend="dask",
                              client=client, progress=False)
        # and through the scheduler address, as `--scheduler ADDRESS` does
        more = run_experiment(Experiment([tiny_spec("pilco-gp")], seeds=[2], eval_episodes=1),
                              tmp_path / "r2.jsonl", backend="dask",
                              scheduler=cluster.scheduler_address, progress=False)
    assert [strip_timing(r) for r in runs] == [strip_timing(r) for r in serial_runs]
    assert len(more) == 1 and more[0]["seed"] == 2


def test_interrupted_sweep_resumes_without_rerunning(tmp_path, monkeypatch):
    calls = []
    real = experiment_mod.run_task

    def counting(task):
        calls.append(task["key"])
        return real(task)

    monkeypatch.setattr(experiment_mod, "run_task", counting)
    exp = Experiment([tiny_spec("ppo", budget=40, eval_every=40)], seeds=[0, 1, 2],
                     eval_episodes=1)
    path = tmp_path / "r.jsonl"
    first = run_experiment(exp, path, backend="serial", progress=False, max_runs=1)
    assert len(first) == 1 and len(calls) == 1
    with open(path, "a") as fh:                      # killed while writing the next line
        fh.write('{"key": "ppo|seed=1|trunc')
    runs = run_experiment(exp, path, backend="serial", progress=False)
    assert len(calls) == 3 and calls[0] not in calls[1:]
    assert [r["seed"] for r in runs] == [0, 1, 2]
    assert len(ResultStore(path).read()) == 3        # the truncated line is skipped
    run_experiment(exp, path, backend="serial", progress=False)
    assert len(calls) == 3                           # everything done: nothing reruns
    # a different budget is a different configuration: new runs, not mixed with the old
    exp2 = Experiment([tiny_spec("ppo", budget=80, eval_every=40)], seeds=[0], eval_episodes=1)
    runs2 = run_experiment(exp2, path, backend="serial", progress=False)
    assert len(calls) == 4 and runs2[0]["timesteps"] == 80
    assert runs2[0]["config_hash"] != runs[0]["config_hash"]


def test_bad_backend_and_missing_scheduler(tmp_path):
    exp = Experiment([tiny_spec("ppo")], seeds=[0])
    with pytest.raises(ValueError, match="backend"):
        run_experiment(exp, tmp_path / "r.jsonl", backend="mpi")
    with pytest.raises(ValueError, match="scheduler"):
        run_experiment(exp, tmp_path / "r.jsonl", backend="dask", progress=False)


def test_read_records_skips_a_cut_off_last_line_and_reads_gzip(tmp_path, caplog):
    recs = [{"key": "a", "x": 1}, {"key": "b", "x": [1.5, None]}]
    text = "".join(json.dumps(r) + "\n" for r in recs)
    plain, packed = tmp_path / "r.jsonl", tmp_path / "r.jsonl.gz"
    plain.write_text(text + '{"key": "c", "x')              # killed while writing "c"
    with gzip.open(packed, "wt") as fh:
        fh.write(text)
    assert read_records(plain) == recs and "line 3 is cut off" in caplog.text
    assert read_records(packed) == recs
    assert read_records(tmp_path / "missing.jsonl") == []
    drop_cut_tail(plain)                                   # the next append starts a line
    assert plain.read_text() == text
    ResultStore(plain).append({"key": "c"})
    assert [r["key"] for r in read_records(plain)] == ["a", "b", "c"]


@pytest.mark.parametrize("content, problem", [
    ('{"key": "a"}\n{not json\n{"key": "b"}\n', r"r\.jsonl: line 2 is not a JSON record"),
    ('{"key": "a"}\n{"key": "b", "x\n', r"r\.jsonl: line 2 is not a JSON record"),
])
def test_read_records_refuses_a_corrupt_line_naming_file_and_line(tmp_path, content, problem):
    """A bad line followed by a newline is not a cut-off write: the file is corrupt."""
    path = tmp_path / "r.jsonl"
    path.write_text(content)
    with pytest.raises(ValueError, match=problem):
        read_records(path)


def test_read_records_refuses_a_corrupt_gzip_file(tmp_path):
    path = tmp_path / "r.jsonl.gz"
    path.write_bytes(b"\x1f\x8b\x08\x00not really gzip")
    with pytest.raises(ValueError, match=r"r\.jsonl\.gz: not a readable records file"):
        read_records(path)


def test_a_failing_run_is_recorded_and_the_sweep_goes_on(tmp_path):
    broken = AgentSpec("pilco-pbp-full", {**PILCO_FAST, "dynamics_kwargs": {"epochs": 0}},
                       n_iterations=1, name="broken")   # the model refuses epochs=0 in learn
    exp = Experiment([broken, tiny_spec("ppo", budget=40, eval_every=40)], seeds=[0],
                     eval_episodes=1)
    runs = run_experiment(exp, tmp_path / "r.jsonl", backend="serial", progress=False)
    bad, good = runs
    assert bad["error"].startswith("ValueError") and "epochs" in bad["error"]
    assert bad["evaluations"] == [] and good["error"] is None
    agg = aggregate(runs)
    assert agg["broken"]["n_errors"] == 1 and agg["broken"]["success_rate"] == 0.0
    assert agg["ppo"]["n_errors"] == 0
    assert len(ResultStore(tmp_path / "r.jsonl").keys()) == 2   # done: not retried on rerun


def test_an_agent_can_have_its_own_seeds():
    exp = Experiment([tiny_spec("pilco-gp"), tiny_spec("ppo", seeds=[0, 2])], seeds=range(3))
    got = sorted((t["agent"], t["seed"]) for t in exp.tasks())
    assert got == [("pilco-gp", 0), ("pilco-gp", 1), ("pilco-gp", 2), ("ppo", 0), ("ppo", 2)]
    with pytest.raises(ValueError, match="seeds"):
        AgentSpec("ppo", seeds=[])
    from pilco_agent.harness.reproduce import build_experiment
    exp = build_experiment(trials=4, models="gp", sb3="sac,ppo", sb3_trials=2)
    counts = {}
    for t in exp.tasks():
        counts[t["agent"]] = counts.get(t["agent"], 0) + 1
    assert counts == {"gp": 4, "sac": 2, "ppo": 2}


def test_reproduction_seeds_counts_and_budgets_per_agent():
    """Held-out seeds from ``first_seed``; one agent's own count (the thesis' 100 GP runs beside
    20 of the others) and one SB3 agent's own budget; a name that is no agent of the
    assessment, or a count that is not a positive integer, is an error naming it."""
    from pilco_agent.harness.reproduce import build_experiment
    exp = build_experiment(trials=3, models="gp,cp", sb3="sac,sac-hur", sb3_trials=2,
                           first_seed=200, agent_trials={"gp": 5, "sac-hur": 1},
                           sb3_budgets={"sac-hur": 500})
    seeds, budgets = {}, {}
    for t in exp.tasks():
        seeds.setdefault(t["agent"], []).append(t["seed"])
        budgets[t["agent"]] = t["budget"]
    assert seeds == {"gp": [200, 201, 202, 203, 204], "cp": [200, 201, 202],
                     "sac": [200, 201], "sac-hur": [200]}
    assert budgets["sac"] == 20_000 and budgets["sac-hur"] == 500
    keys = {t["agent"]: t["config_hash"] for t in exp.tasks()}
    plain = {t["agent"]: t["config_hash"] for t in build_experiment(
        trials=3, models="gp,cp", sb3="sac,sac-hur", first_seed=200).tasks()}
    assert keys["sac"] == plain["sac"] and keys["sac-hur"] != plain["sac-hur"]  # budget in key
    with pytest.raises(ValueError, match="'td3', which is not an agent"):
        build_experiment(models="gp", sb3="sac", agent_trials={"td3": 10})
    with pytest.raises(ValueError, match="'gp', which is not an agent"):
        build_experiment(models="gp", sb3="sac", sb3_budgets={"gp": 10})   # PILCO: iterations
    with pytest.raises(ValueError, match="seeds of 'gp' must be a positive integer"):
        build_experiment(models="gp", sb3="", agent_trials={"gp": 0})
    with pytest.raises(ValueError, match="first_seed"):
        build_experiment(models="gp", sb3="", first_seed=-1)


@pytest.mark.parametrize("kind", ["sac", "sac-hur", "td3", "ppo", "tqc", "crossq"])
def test_sb3_kinds_build_train_save_and_load_as_their_algorithm(kind, tmp_path):
    """Every SB3 kind trains a few steps on the pendulum; its zip loads back as the algorithm
    that saved it (read from the saved policy class; a high-update-ratio SAC is a SAC) and
    predicts the same actions."""
    env = make_env("pilco/PendulumODE-v0", kind=kind)
    agent = build_agent(kind, env, seed=0, overrides=SB3_FAST[kind])
    if kind == "sac-hur":
        assert agent.gradient_steps == 2       # the test's override of the kind's 20
    agent.learn(60)
    agent.save(tmp_path / "a.zip")
    loaded, found = load_agent(tmp_path / "a.zip", env=env)
    assert found == ("sac" if kind == "sac-hur" else kind)
    assert type(loaded) is type(agent)
    obs = np.stack([env.observation_space.sample() for _ in range(4)])
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0],
                                  agent.predict(obs, deterministic=True)[0])


def test_ratios_against_the_best_model_free_agent():
    """At each rate the model-free agent that reaches it first is the reference of every PILCO
    agent; a rate no model-free agent reaches gives a lower bound from the one evaluated
    longest; a PILCO agent that does not reach it says so."""
    from pilco_agent.harness.reproduce import _best_model_free_md
    curves = {"gp": {"seconds": [4.0, 8.0, 12.0], "success_rate": [0.0, 0.6, 0.95]},
              "cp": {"seconds": [4.0, 8.0, 12.0], "success_rate": [0.0, 0.2, 0.6]},
              "sac": {"seconds": [100.0, 200.0, 300.0], "success_rate": [0.2, 0.5, 0.92]},
              "crossq": {"seconds": [40.0, 80.0], "success_rate": [0.6, 0.7]}}
    rows = _best_model_free_md(curves, {}, ["gp", "cp"], ["sac", "crossq"]).splitlines()[2:]
    assert rows == [
        "| 0.95 | sac | not reached in 300 s | gp | 12.0 s | > 25 | - |",
        "| 0.95 | sac | not reached in 300 s | cp | not reached | - | - |",
        "| 0.90 | sac | 300.0 s | gp | 12.0 s | 25.0 | - |",
        "| 0.90 | sac | 300.0 s | cp | not reached | - | - |",
        "| 0.50 | crossq | 40.0 s | gp | 8.0 s | 5.0 | - |",
        "| 0.50 | crossq | 40.0 s | cp | 12.0 s | 3.3 | - |"]
    assert _best_model_free_md(curves, {}, ["gp"], []) == ""
