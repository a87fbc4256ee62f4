"""PilcoAgent end to end on the pendulum with tiny budgets: behaviour, API, persistence, errors."""
import gymnasium as gym
import numpy as np
import pytest

import pilco_agent  # noqa: F401
from pilco_agent import PilcoAgent
from pilco_agent.callbacks import Callback
from pilco_agent.metrics import completion_time, is_success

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
    for x, y in zip(m, m0):
        np.testing.assert_array_equal(x, y)
    # continuing learning from the archive gives the same as continuing the original
    loaded.learn(make_env(), n_iterations=1)
    trained_copy = PilcoAgent.load(path)
    trained_copy.learn(make_env(), n_iterations=1)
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
    a.learn(make_env(), total_timesteps=25)          # 1 random + 2 policy trials = 30 steps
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


def test_csv_log(tmp_path):
    a = PilcoAgent("linear", make_env(), seed=2, horizon=8, opt_max_iter=3,
                   dynamics_kwargs={"n_restarts": 0, "max_iter": 30})
    a.learn(n_iterations=2, csv_path=tmp_path / "log.csv")
    lines = (tmp_path / "log.csv").read_text().strip().splitlines()
    assert len(lines) == 3 and "predicted_return" in lines[0]


def test_success_metric():
    d = np.r_[np.full(30, 1.5), np.full(10, 0.1)]
    assert is_success(d, 0.1) and completion_time(d, 0.1) == pytest.approx(3.1)
    assert not is_success(np.r_[np.full(31, 1.5), np.full(9, 0.1)], 0.1)
    assert not is_success(np.r_[np.full(30, 0.1), [0.3], np.full(9, 0.1)], 0.1)
    assert completion_time(np.full(5, 0.3), 0.1) is None
    assert completion_time(np.full(5, 0.1), 0.1) == pytest.approx(0.1)
    with pytest.raises(ValueError):
        is_success([np.nan, 0.1], 0.1)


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
    with pytest.raises(ValueError, match="non-finite observation"):
        a.learn(n_iterations=1)
    np.testing.assert_array_equal(a.states, states)
    np.testing.assert_array_equal(a.policy.get_params(), params)
    assert a.n_trials == 2 and a.iteration == 1


def test_unsupported_spaces_and_mismatched_costs():
    with pytest.raises(ValueError, match="Box"):
        PilcoAgent("rbf", gym.make("CartPole-v1"))
    with pytest.raises(ValueError, match="declares no PILCO cost"):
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
    assert a.iteration == 1 and a.history[0]["success"] is None


@pytest.mark.parametrize("trial_steps, expected", [(None, [12, 12]), ("horizon", [18, 27]),
                                                   (7, [7, 7])])
def test_trial_length_follows_trial_steps_when_the_horizon_grows(monkeypatch, trial_steps,
                                                                 expected):
    import pilco_agent.agent as agent_module
    monkeypatch.setattr(agent_module, "target_reached_early", lambda cost_mean: True)
    a = PilcoAgent("linear", make_env(), seed=2, horizon=12, opt_max_iter=2, max_horizon=40,
                   trial_steps=trial_steps, dynamics_kwargs={"n_restarts": 0, "max_iter": 30})
    a.learn(n_iterations=2)
    assert [r["horizon"] for r in a.history] == [12, 18]        # planning horizon grew twice
    assert [r["next_horizon"] for r in a.history] == [18, 27]
    assert [r["trial_steps"] for r in a.history] == expected
    random_steps = expected[0] if trial_steps != "horizon" else 12
    assert a.num_timesteps == random_steps + sum(expected)


@pytest.mark.parametrize("bad", [0, -3, 2.5, "episode", True])
def test_bad_trial_steps_is_refused(bad):
    with pytest.raises(ValueError, match="trial_steps"):
        PilcoAgent("linear", trial_steps=bad)
