"""PilcoAgent end to end on the pendulum with tiny budgets: behaviour, API, persistence, errors,
the TaskSpec as the agent's only source of task knowledge, stable-baselines3 habits."""
import json
import logging
import os
import subprocess
import sys
import textwrap

import gymnasium as gym
import numpy as np
import pytest

import pilco_agent  # noqa: F401
from pilco_agent import PilcoAgent
from pilco_agent.agent import TransitionBuffer, centre_pool, run_trial
from pilco_agent.agent.trials import TrialError
from pilco_agent.callbacks import Callback
from pilco_agent.metrics import completion_time, is_success
from pilco_agent.task import Success, TaskSpec, task_spec_of

FAST = dict(horizon=15, opt_max_iter=8, policy_kwargs={"n_basis": 5},
            dynamics_kwargs={"n_restarts": 0, "max_iter": 60})


def make_env(**kw):
    return gym.make("pilco/PendulumODE-v0", **kw)


@pytest.fixture(scope="module")
def trained():
    agent = PilcoAgent("rbf", make_env(), seed=0, **FAST)
    agent.learn(n_iterations=2)
    return agent


def test_learning_run_behaviour(trained):
    a = trained
    assert a.iteration == 2 and a.n_trials == 3
    # every trial lasts the initial horizon (15), also when the planning horizon grew
    assert [r["trial_steps"] for r in a.history] == [15, 15]
    assert len(a.states) == a.num_timesteps == 15 * 3
    assert a.states.shape == (a.num_timesteps, 2) and a.actions.shape == (a.num_timesteps, 1)
    np.testing.assert_allclose(a.next_states[:-1][np.diff(a.trial_ids) == 0],
                               a.states[1:][np.diff(a.trial_ids) == 0])
    assert np.all(np.abs(a.actions) <= 2.5)
    for r in a.history:  # the policy search lowered the predicted cost every iteration
        assert r["opt_value"] < r["opt_initial_value"]
        assert r["n_data"] == 15 * (1 + r["iteration"])
        # the prediction summed over the trial's steps: all of J when the trial is as long
        # as the planning horizon, a part of it (costs are >= 0) when the horizon is longer
        if r["horizon"] == r["trial_steps"]:
            assert r["predicted_trial_return"] == pytest.approx(r["predicted_return"])
        assert r["predicted_trial_return"] <= r["predicted_return"] + 1e-12
        assert set(r) >= {"predicted_return", "trial_return", "seconds_fit", "seconds_policy",
                          "seconds_trial", "opt_iterations", "success", "model_seconds"}
        # until a trial has succeeded one fresh restart runs beside the warm start (search 1),
        # after that none; the kept value is at most the restart's final value
        solved_before = any(q["success"] for q in a.history[:r["iteration"] - 1])
        assert (r["opt_fresh_best"] is None) == solved_before
        assert r["opt_best_search"] in ((0,) if solved_before else (0, 1))
        if r["opt_fresh_best"] is not None:
            assert r["opt_value"] <= r["opt_fresh_best"] + 1e-12
    traj = a.last_trajectory
    assert traj.means.shape == (a.history[-1]["horizon"] + 1, 2)


def test_predict_single_and_batch(trained):
    obs = np.array([0.1, 0.2])
    u, state = trained.predict(obs)
    assert u.shape == (1,) and state is None and np.all(np.abs(u) <= 2.5)
    U, _ = trained.predict(np.stack([obs, obs + 1, obs - 1]))
    assert U.shape == (3, 1)
    np.testing.assert_allclose(U[0], u)
    with pytest.raises(ValueError, match="observation"):
        trained.predict(np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        trained.predict(np.array([np.nan, 0.0]))


def test_sb3_evaluate_policy_runs_unchanged(trained):
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor
    mean, std = evaluate_policy(trained, Monitor(make_env()), n_eval_episodes=2)
    assert -40 <= mean <= 0 and std >= 0


def test_save_load_round_trip_and_continue(trained, tmp_path):
    path = tmp_path / "agent.zip"
    trained.save(path)
    loaded = PilcoAgent.load(path)
    obs = np.random.default_rng(0).normal(size=(20, 2))
    np.testing.assert_array_equal(loaded.predict(obs)[0], trained.predict(obs)[0])
    np.testing.assert_array_equal(loaded.states, trained.states)
    assert loaded.iteration == trained.iteration and loaded.horizon == trained.horizon
    assert loaded.rng.bit_generator.state == trained.rng.bit_generator.state
    m = loaded.model.predict_moments(np.array([0.0, 0.0, 1.0, 0.0]), 0.01 * np.eye(4))
    m0 = trained.model.predict_moments(np.array([0.0, 0.0, 1.0, 0.0]), 0.01 * np.eye(4))
    for x, y in zip(m, m0, strict=True):
        np.testing.assert_array_equal(x, y)
    # continuing learning from the archive gives the same as continuing the original
    loaded.learn(env=make_env(), n_iterations=1)
    trained_copy = PilcoAgent.load(path)
    trained_copy.learn(env=make_env(), n_iterations=1)
    np.testing.assert_array_equal(loaded.states, trained_copy.states)
    np.testing.assert_array_equal(loaded.policy.get_params(), trained_copy.policy.get_params())


def test_same_seed_same_run():
    runs = []
    for _ in range(2):
        a = PilcoAgent("linear", make_env(), seed=3, horizon=10, opt_max_iter=5,
                       dynamics_kwargs={"n_restarts": 0, "max_iter": 40})
        a.learn(n_iterations=1)
        runs.append(a)
    np.testing.assert_array_equal(runs[0].states, runs[1].states)
    np.testing.assert_array_equal(runs[0].policy.get_params(), runs[1].policy.get_params())


def test_timestep_budget_rounds_up_to_whole_trials_and_learn_env_form():
    a = PilcoAgent("linear", seed=1, horizon=10, opt_max_iter=3, horizon_extension=0.0,
                   dynamics_kwargs={"n_restarts": 0, "max_iter": 30})
    a.learn(25, env=make_env())                        # 1 random + 2 policy trials = 30 steps
    assert a.num_timesteps == 30 and a.iteration == 2
    a.learn(total_timesteps=5)                         # continues: one more whole trial
    assert a.num_timesteps == 40 and a.iteration == 3
    a.learn(total_timesteps=100, n_iterations=1)       # n_iterations wins
    assert a.iteration == 4


def test_callbacks_can_stop_learning():
    events = []

    class Stop(Callback):
        def on_training_start(self, agent):
            events.append("start")

        def on_iteration_end(self, agent, record):
            events.append(record["iteration"])
            return False

        def on_training_end(self, agent):
            events.append("end")

    a = PilcoAgent("linear", make_env(), seed=2, horizon=8, opt_max_iter=3,
                   dynamics_kwargs={"n_restarts": 0, "max_iter": 30})
    a.learn(n_iterations=5, callback=Stop())
    assert events == ["start", 1, "end"] and a.iteration == 1


def test_sb3_logger_writes_csv_and_json(tmp_path):
    from stable_baselines3.common.logger import configure
    a = PilcoAgent("linear", make_env(), seed=2, horizon=5, opt_max_iter=1,
                   dynamics_kwargs={"n_restarts": 0, "max_iter": 10})
    a.set_logger(configure(str(tmp_path), ["csv", "json"]))
    a.learn(n_iterations=2)
    lines = (tmp_path / "progress.csv").read_text().strip().splitlines()
    assert len(lines) == 3
    header = lines[0].split(",")
    assert {"rollout/trial_return", "rollout/success", "train/predicted_return",
            "time/iteration", "time/timesteps"} <= set(header)
    rows = [json.loads(x) for x in (tmp_path / "progress.json").read_text().splitlines()]
    assert [r["time/iteration"] for r in rows] == [1, 2]
    assert [r["rollout/trial_return"] for r in rows] == pytest.approx(
        [r["trial_return"] for r in a.history])
    with pytest.raises(TypeError, match="Logger"):
        a.set_logger("stdout")


def test_verbose_prints_through_the_logger_and_installs_no_log_handler(capsys):
    lib = logging.getLogger("pilco_agent")
    before = list(lib.handlers)
    a = PilcoAgent("linear", make_env(), seed=2, horizon=6, opt_max_iter=2, verbose=2,
                   dynamics_kwargs={"n_restarts": 0, "max_iter": 20})
    a.learn(n_iterations=1)
    assert lib.handlers == before
    out = capsys.readouterr().out
    assert "rollout/" in out and "trial_return" in out and "iteration 1: model fitted" in out


def test_tensorboard_log_needs_tensorboard(tmp_path):
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        a = PilcoAgent("linear", make_env(), seed=0, horizon=5, tensorboard_log=tmp_path)
        with pytest.raises(ImportError, match="tensorboard"):
            a.learn(n_iterations=1)
        assert a.num_timesteps == 0
        return
    a = PilcoAgent("linear", make_env(), seed=0, horizon=5, opt_max_iter=1,
                   tensorboard_log=tmp_path, dynamics_kwargs={"n_restarts": 0, "max_iter": 10})
    a.learn(n_iterations=1)
    assert any(p.name.startswith("PILCO_1") for p in tmp_path.iterdir())


def test_success_metric():
    d = np.r_[np.full(30, 1.5), np.full(10, 0.1)]
    assert is_success(d, 0.1, 0.2, 1.0) and completion_time(d, 0.1, 0.2) == pytest.approx(3.1)
    assert not is_success(np.r_[np.full(31, 1.5), np.full(9, 0.1)], 0.1, 0.2, 1.0)
    assert not is_success(np.r_[np.full(30, 0.1), [0.3], np.full(9, 0.1)], 0.1, 0.2, 1.0)
    assert is_success(np.r_[np.full(30, 0.1), [0.3], np.full(9, 0.1)], 0.1, 0.2, 0.9)
    assert is_success(d, 0.1, 2.0, 4.0) and not is_success(d, 0.1, 2.0, 4.1)
    assert completion_time(np.full(5, 0.3), 0.1, 0.2) is None
    assert completion_time(np.full(5, 0.1), 0.1, 0.2) == pytest.approx(0.1)
    assert completion_time(d, 0.1, 0.2, hold_seconds=1.0) == pytest.approx(3.1)
    assert completion_time(d, 0.1, 0.2, hold_seconds=1.1) is None
    with pytest.raises(ValueError):
        is_success([np.nan, 0.1], 0.1, 0.2, 1.0)
    with pytest.raises(ValueError, match="dt"):
        is_success([0.1], 0.0, 0.2, 1.0)


class NaNEnv(gym.Wrapper):
    def __init__(self, env, after=3):
        super().__init__(env)
        self.after, self.count = after, 0

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        self.count += 1
        if self.count > self.after:
            obs = obs * np.nan
        return obs, r, term, trunc, info


def test_nan_observation_is_refused_and_learned_state_kept(trained):
    a = PilcoAgent("linear", make_env(), seed=4, horizon=8, opt_max_iter=3,
                   dynamics_kwargs={"n_restarts": 0, "max_iter": 30})
    a.learn(n_iterations=1)
    states, params = a.states.copy(), a.policy.get_params()
    a.env = NaNEnv(make_env(), after=3)
    # the env's bad observation (a ValueError) ends the trial as a TrialError naming it
    with pytest.raises(TrialError, match="non-finite observation") as info:
        a.learn(n_iterations=1)
    assert isinstance(info.value.__cause__, ValueError)
    np.testing.assert_array_equal(a.states, states)
    np.testing.assert_array_equal(a.policy.get_params(), params)
    assert a.n_trials == 2 and a.iteration == 1


def test_unsupported_spaces_and_mismatched_costs():
    with pytest.raises(ValueError, match="Box"):
        PilcoAgent("rbf", gym.make("CartPole-v1"))
    with pytest.raises(ValueError, match="declares no cost"):
        PilcoAgent("rbf", gym.make("MountainCarContinuous-v0"))
    with pytest.raises(ValueError, match="observations are 2-D"):
        PilcoAgent("rbf", make_env(), cost="saturating", cost_kwargs={"target": [0.0, 0, 0]})
    with pytest.raises(ValueError, match="unknown dynamics"):
        PilcoAgent("rbf", dynamics="nope")
    with pytest.raises(ValueError, match="unknown policy"):
        PilcoAgent("nope", make_env())
    with pytest.raises(ValueError, match="no environment"):
        PilcoAgent().learn()


def test_generic_box_env_with_user_cost():
    """Any Box env works when the user gives a cost (here MountainCarContinuous)."""
    env = gym.make("MountainCarContinuous-v0")
    a = PilcoAgent("linear", env, cost="saturating", cost_kwargs={"target": [0.45, 0.0],
                   "width": 0.5}, horizon=10, opt_max_iter=3, seed=0,
                   dynamics_kwargs={"n_restarts": 0, "max_iter": 30})
    a.learn(n_iterations=1)
    assert a.task is None and a.dt == 1.0
    assert a.iteration == 1 and a.history[0]["success"] is None
    assert a.history[0]["completion_time"] is None


@pytest.mark.parametrize("trial_steps, expected", [(None, [12, 12]), ("horizon", [18, 27]),
                                                   (7, [7, 7])])
def test_trial_length_follows_trial_steps_when_the_horizon_grows(monkeypatch, trial_steps,
                                                                 expected):
    import pilco_agent.agent.agent as agent_module
    monkeypatch.setattr(agent_module, "target_reached_early", lambda cost_mean: True)
    a = PilcoAgent("linear", make_env(), seed=2, horizon=12, opt_max_iter=2, max_horizon=40,
                   trial_steps=trial_steps, dynamics_kwargs={"n_restarts": 0, "max_iter": 30})
    a.learn(n_iterations=2)
    assert [r["horizon"] for r in a.history] == [12, 18]        # planning horizon grew twice
    assert [r["next_horizon"] for r in a.history] == [18, 27]
    assert [r["trial_steps"] for r in a.history] == expected
    random_steps = expected[0] if trial_steps != "horizon" else 12
    assert a.num_timesteps == random_steps + sum(expected)


def test_searches_after_the_first_success_use_opt_ftol_solved(monkeypatch):
    """Until a trial succeeds the searches get scipy's tolerance (``ftol=None``) and the
    restart; from the iteration after the first success on, ``opt_ftol_solved`` and no
    restart; a failed trial after a success does not undo it."""
    import pilco_agent.agent.agent as agent_module
    seen, outcomes = [], iter([False, True, False, True])
    real = agent_module.optimize_policy

    def spy(*args, **kwargs):
        seen.append((kwargs["ftol"], kwargs["n_restarts"]))
        return real(*args, **kwargs)

    monkeypatch.setattr(agent_module, "optimize_policy", spy)
    monkeypatch.setattr(PilcoAgent, "_success", lambda self, trial: (next(outcomes), None))
    a = PilcoAgent("linear", make_env(), seed=0, horizon=5, opt_max_iter=1,
                   opt_ftol_solved=3e-4, dynamics_kwargs={"n_restarts": 0, "max_iter": 20})
    a.learn(n_iterations=4)
    assert seen == [(None, 1), (None, 1), (3e-4, 0), (3e-4, 0)]
    assert a.settings["opt_ftol_solved"] == 3e-4
    assert PilcoAgent("linear", make_env()).settings["opt_ftol_solved"] == 1e-6


def test_searches_after_the_first_success_get_opt_max_iter_solved(monkeypatch):
    """``opt_max_iter_solved`` replaces ``opt_max_iter`` from the iteration after the first
    success on; by default it is ``opt_max_iter``."""
    import pilco_agent.agent.agent as agent_module
    real = agent_module.optimize_policy
    for cap, expected in ((2, [3, 3, 2, 2]), (None, [3, 3, 3, 3])):
        seen, outcomes = [], iter([False, True, False, True])

        def spy(*args, seen=seen, **kwargs):
            seen.append(kwargs["max_iter"])
            return real(*args, **kwargs)

        monkeypatch.setattr(agent_module, "optimize_policy", spy)
        monkeypatch.setattr(PilcoAgent, "_success",
                            lambda self, trial, outcomes=outcomes: (next(outcomes), None))
        a = PilcoAgent("linear", make_env(), seed=0, horizon=5, opt_max_iter=3,
                       opt_max_iter_solved=cap, dynamics_kwargs={"n_restarts": 0, "max_iter": 20})
        a.learn(n_iterations=4)
        assert seen == expected
        assert a.settings["opt_max_iter_solved"] == (3 if cap is None else cap)


@pytest.mark.parametrize("bad", [-3, 2.5, "many", True])
def test_bad_opt_max_iter_solved_is_refused(bad):
    with pytest.raises(ValueError, match="opt_max_iter_solved"):
        PilcoAgent("linear", opt_max_iter_solved=bad)


@pytest.mark.parametrize("bad", [-1e-6, 1.0, float("nan"), "loose", True])
def test_bad_opt_ftol_solved_is_refused(bad):
    with pytest.raises(ValueError, match="opt_ftol_solved"):
        PilcoAgent("linear", opt_ftol_solved=bad)


@pytest.mark.parametrize("bad", [0, -3, 2.5, "episode", True])
def test_bad_trial_steps_is_refused(bad):
    with pytest.raises(ValueError, match="trial_steps"):
        PilcoAgent("linear", trial_steps=bad)


# ---------------------------------------------------------------------------- SB3 signatures
def test_learn_positional_total_timesteps_is_sb3s():
    """``learn(440)`` and ``learn(total_timesteps=440)`` are the same budget: here one random
    trial and one learning trial of 220 steps each, planning 2 steps (cheap settings)."""
    kw = dict(seed=0, horizon=2, trial_steps=220, opt_max_iter=1,
              dynamics_kwargs={"n_restarts": 0, "max_iter": 3})
    a = PilcoAgent("linear", make_env(max_episode_steps=220), **kw).learn(440)
    b = PilcoAgent("linear", make_env(max_episode_steps=220), **kw)
    assert b.learn(total_timesteps=440) is b
    for agent in (a, b):
        assert agent.num_timesteps == 440 and agent.iteration == 1 and agent.n_trials == 2
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.policy.get_params(), b.policy.get_params())
    with pytest.raises(TypeError, match=r"learn\(env=\.\.\.\)"):
        a.learn(make_env())


def test_constructor_then_learn_n_iterations_returns_the_agent():
    a = PilcoAgent("linear", make_env(), seed=1, horizon=6, opt_max_iter=2,
                   dynamics_kwargs={"n_restarts": 0, "max_iter": 20}).learn(n_iterations=2)
    assert isinstance(a, PilcoAgent) and a.iteration == 2 and len(a.history) == 2


def test_predict_takes_sb3s_arguments(trained):
    obs = np.zeros((2, 2))
    u1, s1 = trained.predict(obs, state=None, episode_start=np.ones(2, bool),
                             deterministic=False)
    u2, _ = trained.predict(obs)
    assert s1 is None
    np.testing.assert_array_equal(u1, u2)


def test_import_leaves_the_matplotlib_backend_alone(tmp_path):
    """A notebook's backend survives ``import pilco_agent`` and the plot modules; a figure is
    saved with the backend in use; Agg is chosen only for a GUI backend without a display."""
    script = textwrap.dedent(f'''
        import os, sys
        import matplotlib
        matplotlib.use("svg")
        import pilco_agent, pilco_agent.plots, pilco_agent.harness
        assert matplotlib.get_backend() == "svg", matplotlib.get_backend()
        from pilco_agent.plots import plot_learning
        hist = [{{"iteration": 1, "predicted_return": 3.0, "trial_return": 2.0,
                 "success": False}}]
        plot_learning(hist, {str(tmp_path / "a.png")!r})
        assert matplotlib.get_backend() == "svg", matplotlib.get_backend()
        print("ok")
    ''')
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY",
                                                            "MPLBACKEND")}
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr[-2000:]
    assert (tmp_path / "a.png").stat().st_size > 0
    gui = textwrap.dedent(f'''
        import matplotlib
        import pilco_agent
        assert matplotlib.get_backend().lower() == "tkagg"
        from pilco_agent.plots import plot_learning
        plot_learning([{{"iteration": 1, "predicted_return": 3.0, "trial_return": 2.0}}],
                      {str(tmp_path / "b.png")!r})
        print(matplotlib.get_backend())
    ''')
    out = subprocess.run([sys.executable, "-c", gui], env={**env, "MPLBACKEND": "TkAgg"},
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().lower() == "agg" and (tmp_path / "b.png").stat().st_size > 0


# ---------------------------------------------------------------------------- the TaskSpec
def test_pendulum_declares_its_task_spec():
    env = make_env(l=0.5)
    spec = task_spec_of(env)
    assert isinstance(spec, TaskSpec) and spec.dt == 0.1 and spec.angle_dims == (1,)
    assert spec.cost == "saturating" and spec.success.radius == 0.2
    assert spec.success.hold_seconds == 1.0
    from pilco_agent.envs.pendulum import tip_distance
    x = np.array([[0.0, np.pi], [0.0, 0.0], [1.0, 2.0]])
    np.testing.assert_allclose(spec.success.distances(x), tip_distance(x, 0.5))
    assert task_spec_of(gym.make("MountainCarContinuous-v0")) is None


def test_user_task_with_a_cost_threshold_success():
    """An env without a TaskSpec, or one whose spec the user replaces: ``task=`` supplies
    cost, start and success; success is then a threshold on the user's function."""
    from pilco_agent.costs import SaturatingCost
    cost = SaturatingCost([0.0, np.pi], width=0.5, angle_dims=(1,),
                          weights=[[0, 0, 1.0, 0], [0, 0, 0, 1.0]])
    base = TaskSpec(dt=0.1, angle_dims=(1,), cost="saturating",
                    cost_kwargs={"target": [0.0, np.pi], "weights": [[0, 0, 1.0, 0],
                                                                    [0, 0, 0, 1.0]]},
                    start_mean=np.zeros(2), start_cov=1e-3 * np.eye(2))
    fast = dict(seed=0, horizon=6, opt_max_iter=1, dynamics_kwargs={"n_restarts": 0,
                                                                     "max_iter": 10})
    always = base.with_changes(success=Success(distance=cost, radius=1.01, hold_seconds=0.3))
    a = PilcoAgent("linear", make_env(), task=always, **fast).learn(n_iterations=1)
    assert a.task is always and a.history[0]["success"] is True
    assert a.history[0]["completion_time"] == pytest.approx(0.1)
    never = base.with_changes(success=Success(distance=cost, radius=1e-9))
    b = PilcoAgent("linear", make_env(), task=never, **fast).learn(n_iterations=1)
    assert b.history[0]["success"] is False and b.history[0]["completion_time"] is None
    # the same numbers as the threshold applied by hand to the trial's states
    d = cost(b.last_trial.next_states)
    assert not is_success(d, 0.1, 1e-9, 1.0) and is_success(d, 0.1, 1.01, 0.3)
    none = PilcoAgent("linear", make_env(), task=base, **fast).learn(n_iterations=1)
    assert none.history[0]["success"] is None
    with pytest.raises(TypeError, match="TaskSpec"):
        PilcoAgent("linear", task={"dt": 0.1})


def test_task_agent_defaults_yield_to_explicit_arguments():
    spec = task_spec_of(make_env())
    task = spec.with_changes(agent_defaults={"horizon": 7, "opt_restarts": 0,
                                             "policy_kwargs": {"n_basis": 4}})
    a = PilcoAgent(env=make_env(), task=task, horizon=9)
    assert a.settings["horizon"] == 9 and a.settings["opt_restarts"] == 0
    assert a.policy.n_basis == 4 and a.settings["max_horizon"] == 14
    named = PilcoAgent("rbf", make_env(), task=task)  # the task's own policy: its kwargs apply
    assert named.policy.n_basis == 4
    b = PilcoAgent("linear", make_env(), task=task)   # its own policy: the rbf kwargs do not apply
    assert b.settings["horizon"] == 7 and type(b.policy).__name__ == "LinearPolicy"
    c = PilcoAgent(env=make_env())                    # the library defaults
    assert c.settings["horizon"] == 40 and c.settings["opt_restarts"] == 1
    with pytest.raises(ValueError, match="agent_defaults"):
        PilcoAgent(env=make_env(), task=spec.with_changes(agent_defaults={"sedd": 1}))
    with pytest.raises(ValueError, match="max_horizon"):
        PilcoAgent(env=make_env(), horizon=10, max_horizon=5)


# ---------------------------------------------------------------------------- parts
class _EndsAt(gym.Wrapper):
    def __init__(self, env, at):
        super().__init__(env)
        self.at, self.t = at, 0

    def reset(self, **kw):
        self.t = 0
        return self.env.reset(**kw)

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        self.t += 1
        return obs, r, term or self.t >= self.at, trunc, info


def test_trials_end_on_termination_and_truncation_as_gymnasium_defines():
    cost = lambda x: np.zeros(len(x))  # noqa: E731
    rng = np.random.default_rng(0)
    t = run_trial(make_env(max_episode_steps=5), 8, rng, np.array([2.5]), cost)
    assert t.steps == 5 and t.truncated and not t.terminated and t.random
    t = run_trial(_EndsAt(make_env(), 3), 8, rng, np.array([2.5]), cost)
    assert t.steps == 3 and t.terminated and not t.truncated
    t = run_trial(make_env(), 4, rng, np.array([2.5]), cost, act=lambda x: np.array([0.5]))
    assert t.steps == 4 and not (t.terminated or t.truncated) and not t.random
    np.testing.assert_array_equal(t.actions, 0.5)
    np.testing.assert_array_equal(t.states[1:], t.next_states[:-1])


def test_transition_buffer_round_trip_and_checks():
    buf = TransitionBuffer(2, 1)
    rng = np.random.default_rng(0)
    for T in (3, 2):
        x = rng.normal(size=(T + 1, 2))
        buf.append(x[:-1], rng.normal(size=(T, 1)), x[1:])
    assert len(buf) == 5 and buf.n_trials == 2
    np.testing.assert_array_equal(buf.trial_ids, [0, 0, 0, 1, 1])
    np.testing.assert_array_equal(buf.starts(), buf.states[[0, 3]])
    with pytest.raises(ValueError):
        buf.states[0, 0] = 1.0                       # read-only views
    copy = TransitionBuffer.from_arrays(buf.to_arrays(), buf.n_trials)
    for k, v in buf.to_arrays().items():
        np.testing.assert_array_equal(getattr(copy, k), v)
    with pytest.raises(ValueError, match="NaN"):
        buf.append(np.full((1, 2), np.nan), np.zeros((1, 1)), np.zeros((1, 2)))
    with pytest.raises(ValueError, match="trial"):
        buf.append(np.zeros((2, 2)), np.zeros((1, 1)), np.zeros((2, 2)))
    bad = {**buf.to_arrays(), "trial_ids": np.array([0, 1, 0, 1, 1])}
    with pytest.raises(ValueError, match="non-decreasing"):
        TransitionBuffer.from_arrays(bad, 2)


def test_centre_pool_is_seeded_from_the_agents_seed():
    a = PilcoAgent("rbf", make_env(), seed=11)
    assert a.seed_entropy == 11
    assert a.centre_pool_rng().random() == np.random.default_rng(11).random()
    states = np.random.default_rng(0).normal(size=(30, 2))
    p1 = centre_pool(states, a.layout, a.centre_pool_rng(), n=50)
    p2 = centre_pool(states, a.layout, a.centre_pool_rng(), n=50)
    assert p1.shape == (50, 3)
    np.testing.assert_array_equal(p1, p2)
    # an unseeded agent draws its entropy once; it is part of the state
    u = PilcoAgent("rbf", make_env())
    v = PilcoAgent.from_state(u.get_state())
    assert v.seed is None and v.seed_entropy == u.seed_entropy
    assert PilcoAgent("rbf", make_env()).seed_entropy != u.seed_entropy


def test_policy_centres_start_draws_the_centres_from_the_start_distribution():
    """'start', 'visited' and 'start+target' centre pools (the cart-pole's hanging start)."""
    env = gym.make("pilco/CartPoleSwingUp-v0")
    a = PilcoAgent(env=env, seed=3, policy_centres="start")
    b = PilcoAgent(env=gym.make("pilco/CartPoleSwingUp-v0"), seed=3, policy_centres="visited")
    assert (a.settings["policy_centres"], b.settings["policy_centres"]) == ("start", "visited")
    assert PilcoAgent("rbf", make_env()).settings["policy_centres"] == "visited"  # library's
    pool_a = a._policy_init_kwargs()["centres"]                  # [n, x, v, omega, sin, cos]
    for agent in (a, b):                                         # one random trial each
        agent._store_trial(agent._run_trial(10, random=True))
    pool_b = b._policy_init_kwargs()["centres"]
    m0, S0 = a.start_distribution()                              # hanging, std 0.1 each
    # start: about N(m0, S0) mapped to policy inputs (cos theta near 1); visited: angles
    # uniform on the circle
    assert np.all(pool_a[:, 4] > np.cos(6 * 0.1))
    np.testing.assert_allclose(pool_a[:, :3].mean(axis=0), m0[:3], atol=0.02)
    np.testing.assert_allclose(pool_a[:, :3].std(axis=0), np.sqrt(np.diag(S0))[:3], rtol=0.1)
    assert np.mean(pool_b[:, 4] < 0) > 0.3
    # the same standard normals either way, and the same pool again (seeded)
    np.testing.assert_array_equal(pool_a, a._policy_init_kwargs()["centres"])
    with pytest.raises(ValueError, match="policy_centres must be one of"):
        PilcoAgent(env=env, policy_centres="data")
    c = PilcoAgent.from_state(a.get_state())
    assert c.settings["policy_centres"] == "start"
    # start+target: the first half of the pool as "start", the second half around the
    # cost's target (upright, cos theta near -1) with the start's spread, same normals
    d = PilcoAgent(env=gym.make("pilco/CartPoleSwingUp-v0"), seed=3)  # the task's default
    assert d.settings["policy_centres"] == "start+target"
    pool_d = d._policy_init_kwargs()["centres"]
    half = len(pool_d) // 2
    np.testing.assert_array_equal(pool_d[:half], pool_a[:half])
    np.testing.assert_allclose(pool_d[half:, :3], pool_a[half:, :3], atol=1e-12)  # target 0
    assert np.all(pool_d[half:, 4] < -np.cos(6 * 0.1))
    np.testing.assert_allclose(pool_d[half:, 3], -pool_a[half:, 3], atol=1e-12)   # sin(pi + e)


def test_get_state_from_state_round_trip(trained):
    state = trained.get_state()
    json.dumps(state["meta"], allow_nan=False)       # plain JSON
    b = PilcoAgent.from_state(state)
    obs = np.random.default_rng(1).normal(size=(10, 2))
    np.testing.assert_array_equal(b.predict(obs)[0], trained.predict(obs)[0])
    again = b.get_state()
    assert again["meta"] == {**state["meta"], "env_id": None}
    assert sorted(again["arrays"]) == sorted(state["arrays"])
    for k, v in state["arrays"].items():
        np.testing.assert_array_equal(again["arrays"][k], v)
    from pilco_agent.agent import StateError
    broken = {"meta": {**state["meta"], "counters": {**state["meta"]["counters"],
                                                      "done": "yes"}},
              "arrays": state["arrays"]}
    with pytest.raises(StateError, match="counters.done"):
        PilcoAgent.from_state(broken)
