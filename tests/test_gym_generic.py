"""The agent on any Gymnasium continuous-control env: horizon cap, early termination, time
limits, action repeat, cos/sin observations, observed starts, bad input (clear errors,
nothing learned lost), and a MuJoCo env (``InvertedPendulum-v5``).

Everything runs on tiny budgets (horizons of a few steps, a few L-BFGS iterations); the
custom envs below are exact (an integrator), so transitions can be checked to round-off.
"""
from __future__ import annotations

import sys
import types
import warnings

import gymnasium as gym
import numpy as np
import pytest

from pilco_agent import PilcoAgent, TaskSpec
from pilco_agent.agent.buffer import START_COV_FLOOR, observed_start
from pilco_agent.agent.setup import DEFAULT_HORIZON_CAP, planning_horizon

FAST = dict(opt_max_iter=2, opt_restarts=0, dynamics_kwargs={"n_restarts": 0})
COST = dict(cost="saturating", cost_kwargs={"target": [0.0, 0.0], "width": 1.0})


class Integrator(gym.Env):
    """``x' = x + [0.1 v, u]`` style exact double integrator on ``[p, v]``, ``u`` in [-1, 1].

    ``fall_after``: ``terminated`` at that env step (a pole that falls); ``start_width``:
    starts uniform in ``[-w, w]^2``; reward 1 per step."""

    metadata = {"render_modes": []}  # noqa: RUF012

    def __init__(self, fall_after=None, start_width=0.05, u_max=1.0, dim=2):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (dim,), np.float64)
        self.action_space = gym.spaces.Box(-u_max, u_max, (1,), np.float32)
        self.fall_after, self.start_width, self.dim = fall_after, start_width, dim
        self.t, self.x = 0, np.zeros(dim)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        self.x = self.np_random.uniform(-self.start_width, self.start_width, self.dim)
        return self.x.copy(), {}

    def step(self, action):
        u = float(np.asarray(action).reshape(-1)[0])
        self.x = self.x.copy()
        self.x[0] += 0.1 * self.x[1]
        self.x[1] += u
        self.t += 1
        terminated = self.fall_after is not None and self.t >= self.fall_after
        return self.x.copy(), 1.0, bool(terminated), False, {}


def integrator(max_episode_steps=None, **kw):
    env = Integrator(**kw)
    return gym.wrappers.TimeLimit(env, max_episode_steps) if max_episode_steps else env


# ----------------------------------------------------------------------------- horizon
def test_planning_horizon_caps_long_episodes_and_keeps_task_seconds():
    h, msg = planning_horizon(None, 1000, 1)
    assert h == DEFAULT_HORIZON_CAP == 50 and "50" in msg and "horizon=" in msg and "1000" in msg
    assert planning_horizon(None, 200, 5) == (40, None)         # 200 env steps = 40 agent steps
    assert planning_horizon(None, 30, 1) == (30, None)
    assert planning_horizon(None, None, 1)[0] == 50 and "horizon=" in planning_horizon(
        None, None, 1)[1]
    task = TaskSpec(dt=0.1, horizon=12)
    assert planning_horizon(task, 1000, 1) == (12, None)         # the task's horizon wins
    assert planning_horizon(task, 1000, 5) == (3, None)          # ceil(12 / 5): same seconds


def test_long_episode_warns_naming_the_cap_and_trials_keep_the_plan_length():
    env = integrator(max_episode_steps=1000)
    with pytest.warns(UserWarning, match=r"50 steps.*horizon="):
        a = PilcoAgent("linear", env, **COST, **FAST, seed=0)
    assert a.settings["horizon"] == 50 and a.trial_length == 50
    a.learn(n_iterations=1)
    assert [r["trial_steps"] for r in a.history] == [50]
    assert len(a.buffer) == 100 and a.num_timesteps == 100      # not 2 x 1000
    # settable: an explicit horizon and trial length, and then no warning
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        b = PilcoAgent("linear", integrator(max_episode_steps=1000), horizon=7, trial_steps=9,
                       **COST, **FAST, seed=0)
    assert b.settings["horizon"] == 7 and b.trial_length == 9
    # a refused setup warns of nothing: the error alone
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValueError, match="declares no cost"):
            PilcoAgent("linear", integrator(max_episode_steps=1000))


# ----------------------------------------------------------------------------- episodes
def test_early_termination_gives_shorter_trials_that_are_used():
    env = integrator(fall_after=6)
    a = PilcoAgent("linear", env, horizon=10, **COST, **FAST, seed=1)
    a.learn(n_iterations=2)
    assert a.buffer.n_trials == 3 and len(a.buffer) == 18       # 3 trials of 6, all stored
    assert [r["trial_steps"] for r in a.history] == [6, 6]
    assert all(r["trial_terminated"] for r in a.history)
    assert [r["trial_env_return"] for r in a.history] == [6.0, 6.0]
    # the terminal transition is real: the buffer's last next state is the env's last state
    np.testing.assert_array_equal(a.next_states[-1], env.unwrapped.x)
    assert a.last_trial.terminated and not a.last_trial.truncated


def test_time_limit_truncation_just_ends_the_trial():
    env = integrator(max_episode_steps=4)
    a = PilcoAgent("linear", env, horizon=10, **COST, **FAST, seed=2)
    a.learn(n_iterations=1)
    assert [r["trial_steps"] for r in a.history] == [4] and len(a.buffer) == 8
    assert a.last_trial.truncated and not a.last_trial.terminated


# ----------------------------------------------------------------------------- action repeat
def test_action_repeat_learns_k_step_transitions_on_dt_times_k():
    k = 3
    task = TaskSpec(dt=0.1, horizon=12, cost="saturating",
                    cost_kwargs={"target": [0.0, 0.0], "width": 1.0})
    a = PilcoAgent("linear", integrator(), task=task, action_repeat=k, **FAST, seed=3)
    assert a.dt == pytest.approx(0.3) and a.settings["horizon"] == 4   # 12 x 0.1 s = 4 x 0.3 s
    a.learn(n_iterations=1)
    x, u, xn = a.states, a.actions, a.next_states
    u32 = u.astype(np.float32).astype(float)
    # k steps of the integrator with u held: v' = v + k u, p' = p + 0.1 (k v + (0+1+..+k-1) u)
    np.testing.assert_allclose(xn[:, 1], x[:, 1] + k * u32[:, 0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(xn[:, 0], x[:, 0] + 0.1 * (k * x[:, 1] + 3 * u32[:, 0]),
                               rtol=0, atol=1e-12)
    assert len(a.buffer) == 8 and a.num_timesteps == 8 * k
    assert a.history[-1]["trial_env_steps"] == 4 * k
    assert a.history[-1]["trial_env_return"] == 4.0 * k         # rewards summed per agent step
    np.testing.assert_array_equal(a.last_trial.rewards, np.full(4, float(k)))
    # learn(total_timesteps) counts env steps
    steps = a.num_timesteps
    a.learn(total_timesteps=1)
    assert a.num_timesteps == steps + 4 * k


def test_action_repeat_drops_a_transition_cut_by_termination():
    # terminates at env step 7: agent steps end at 3 and 6, the step 6 -> 7 is partial
    a = PilcoAgent("linear", integrator(fall_after=7), horizon=5, action_repeat=3, **COST,
                   **FAST, seed=4)
    a.learn(n_iterations=1)
    assert a.history[-1]["trial_steps"] == 2 and a.history[-1]["trial_env_steps"] == 7
    assert a.history[-1]["trial_env_return"] == 7.0 and len(a.buffer) == 4
    assert a.num_timesteps == 14
    # a trial ended inside its first agent step stores nothing but counts its steps
    b = PilcoAgent("linear", integrator(fall_after=2), horizon=5, action_repeat=3, **COST,
                   **FAST, seed=4)
    b._store_trial(b._run_trial(5, random=True))
    assert len(b.buffer) == 0 and b.buffer.n_trials == 0 and b.num_timesteps == 2


def test_action_repeat_survives_save_and_load(tmp_path):
    a = PilcoAgent("linear", integrator(), horizon=3, action_repeat=2, **COST, **FAST, seed=5)
    a.learn(n_iterations=1)
    a.save(tmp_path / "a.zip")
    b = PilcoAgent.load(tmp_path / "a.zip", env=integrator())
    assert b.settings["action_repeat"] == 2 and b.num_timesteps == a.num_timesteps == 12
    assert b.dt == a.dt
    # a state written before action_repeat / start_distribution / env_steps existed
    state = a.get_state()
    for key in ("action_repeat", "start_distribution"):
        del state["meta"]["settings"][key]
    del state["meta"]["counters"]["env_steps"]
    c = PilcoAgent.from_state(state)
    assert c.settings["action_repeat"] == 1 and c.settings["start_distribution"] == "task"
    assert c.num_timesteps == len(c.buffer)


# ----------------------------------------------------------------------------- cos/sin obs
def test_pendulum_v1_cos_sin_observations_without_angle_dims():
    env = gym.make("Pendulum-v1")
    kw = dict(cost="saturating", cost_kwargs={"target": [1.0, 0.0, 0.0], "width": 0.5,
                                              "weights": [[1, 0, 0], [0, 1, 0]]},
              policy_kwargs={"n_basis": 3}, **FAST, seed=6)
    with pytest.warns(UserWarning, match="horizon="):          # 200 steps -> capped at 50
        assert PilcoAgent("rbf", env, **kw).settings["horizon"] == 50
    a = PilcoAgent("rbf", env, horizon=4, trial_steps=5, **kw)
    assert a.layout.angle_dims == () and a.layout.policy_inputs == (0, 1, 2)
    assert a.policy.input_dim == 3 and a.cost.angle_dims == ()
    assert a.dt == pytest.approx(env.unwrapped.dt)             # the env's own dt
    a.learn(n_iterations=1)
    r = a.history[-1]
    assert r["trial_steps"] == 5 and np.isfinite(r["predicted_return"])
    u, _ = a.predict(env.reset(seed=0)[0])
    assert u.shape == (1,) and abs(u[0]) <= 2.0


def test_starts_spread_beyond_an_undeclared_planning_start_warn_once():
    """Pendulum-v1 starts anywhere on the circle: with no declared start the agent plans from
    the starts' mean with std 0.1 and says once that the starts spread far beyond it; a
    declared start and start_distribution='observed' say nothing."""
    kw = dict(cost="saturating", cost_kwargs={"target": [1.0, 0.0, 0.0], "width": 0.5},
              n_random_trials=3, horizon=4, trial_steps=5, policy_kwargs={"n_basis": 3},
              **FAST, seed=0)
    a = PilcoAgent("rbf", gym.make("Pendulum-v1"), **kw)
    a.learn(n_iterations=0)                               # the three random trials only
    with pytest.warns(UserWarning, match=r"starts spread far beyond.*x2 \(std"):
        m0, S0 = a.start_distribution()
    np.testing.assert_allclose(m0, a.buffer.starts().mean(axis=0))
    np.testing.assert_allclose(S0, 1e-2 * np.eye(3))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        a.start_distribution()                            # once per agent
        for extra in ({"start_distribution": "observed"},
                      {"initial_mean": np.zeros(3), "initial_cov": np.eye(3)}):
            b = PilcoAgent("rbf", gym.make("Pendulum-v1"), **kw, **extra)
            b.learn(n_iterations=0)
            b.start_distribution()


def test_mountain_car_continuous_runs_with_a_user_cost_and_action_repeat():
    env = gym.make("MountainCarContinuous-v0")                  # 999 steps, no TaskSpec
    kw = dict(cost="saturating", cost_kwargs={"target": [0.45, 0.0], "width": 0.3}, **FAST,
              seed=12)
    with pytest.warns(UserWarning, match=r"200 agent steps \(999 env steps, action_repeat=5\)"):
        assert PilcoAgent("rbf", env, action_repeat=5, **kw).settings["horizon"] == 50
    a = PilcoAgent("rbf", env, action_repeat=5, horizon=3, policy_kwargs={"n_basis": 3}, **kw)
    a.learn(n_iterations=1)
    assert len(a.buffer) == 6 and a.num_timesteps == 30 and a.layout.angle_dims == ()


# ----------------------------------------------------------------------------- starts
def test_observed_start_is_the_sample_mean_and_covariance_with_a_floor():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(40, 3)) * [1.0, 0.1, 0.0]             # third direction degenerate
    m, S = observed_start(x, 3)
    np.testing.assert_allclose(m, x.mean(axis=0), rtol=0, atol=1e-15)
    C = np.cov(x.T, ddof=1)
    np.testing.assert_allclose(S[:2, :2], C[:2, :2], rtol=1e-12, atol=1e-15)
    assert S[2, 2] == pytest.approx(START_COV_FLOOR)
    assert np.linalg.eigvalsh(S).min() >= START_COV_FLOOR * (1 - 1e-9)
    m1, S1 = observed_start(x[:1], 3)                           # one start: the floor only
    np.testing.assert_array_equal(m1, x[0])
    np.testing.assert_allclose(S1, START_COV_FLOOR * np.eye(3), rtol=1e-12)
    m0, S0 = observed_start(np.zeros((0, 3)), 3)
    np.testing.assert_array_equal(m0, np.zeros(3))
    np.testing.assert_array_equal(S0, 1e-2 * np.eye(3))


def test_agent_plans_from_the_observed_starts():
    a = PilcoAgent("linear", integrator(start_width=1.0), horizon=3, n_random_trials=4,
                   start_distribution="observed", **COST, **FAST, seed=7)
    a.learn(n_iterations=1)
    starts = a.buffer.starts()
    assert starts.shape == (5, 2)
    m, S = a.start_distribution()
    np.testing.assert_allclose(m, starts.mean(axis=0), rtol=0, atol=1e-15)
    np.testing.assert_allclose(S, np.cov(starts.T, ddof=1), rtol=1e-12, atol=1e-15)
    # wide starts (uniform on [-1, 1]: variance 1/3) are not a small Gaussian
    assert np.all(np.diag(S) > 0.02)
    with pytest.raises(ValueError, match="observed.*initial_mean"):
        PilcoAgent("linear", integrator(), start_distribution="observed",
                   initial_mean=[0, 0], initial_cov=np.eye(2), horizon=3, **COST)
    with pytest.raises(ValueError, match="start_distribution"):
        PilcoAgent("linear", integrator(), start_distribution="wide", horizon=3, **COST)


def test_several_start_distributions_are_averaged():
    S = 0.01 * np.eye(2)
    task = TaskSpec(dt=0.1, horizon=3, start_mean=[-0.5, 0.0], start_cov=S,
                    extra_starts=[([0.5, 0.0], S)], cost="saturating",
                    cost_kwargs={"target": [0.0, 0.0]})
    a = PilcoAgent("linear", integrator(), task=task, **FAST, seed=8)
    m0, S0 = a._starts()
    assert len(m0) == len(S0) == 2
    np.testing.assert_array_equal(m0[1], [0.5, 0.0])
    a.learn(n_iterations=1)
    assert np.isfinite(a.history[-1]["predicted_return"])


# ----------------------------------------------------------------------------- bad input
class _Spaces(gym.Env):
    def __init__(self, obs, act):
        self.observation_space, self.action_space = obs, act

    def reset(self, *, seed=None, options=None):
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


BOX1 = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)


@pytest.mark.parametrize("obs, act, match", [
    (gym.spaces.Discrete(5), BOX1, "observation space.*Discrete"),
    (gym.spaces.Dict({"a": gym.spaces.Box(-1, 1, (2,))}), BOX1, "observation space.*Dict"),
    (gym.spaces.Box(0, 255, (8, 8, 3), np.uint8), BOX1, "observation space.*shape"),
    (gym.spaces.Box(0, 10, (3,), np.int64), BOX1, "observation space.*dtype"),
    (gym.spaces.Box(-1, 1, (2,)), gym.spaces.Discrete(3), "action space.*Discrete"),
    (gym.spaces.Box(-1, 1, (2,)), gym.spaces.Box(0.0, 1.0, (1,)), "symmetric"),
    (gym.spaces.Box(-1, 1, (2,)), gym.spaces.Box(-np.inf, np.inf, (1,)), "bounded"),
])
def test_unsupported_spaces_are_named(obs, act, match):
    with pytest.raises(ValueError, match=match):
        PilcoAgent("linear", _Spaces(obs, act), horizon=3, **COST)


@pytest.mark.parametrize("kwargs, error, match", [
    (dict(cost_kwargs={"target": [0.0, 0.0, 0.0]}), ValueError, r"target has shape \(3,\).*2-D"),
    (dict(action_repeat=0), ValueError, "action_repeat"),
    (dict(action_repeat=-2), ValueError, "action_repeat"),
    (dict(action_repeat=2.5), TypeError, "action_repeat"),
    (dict(action_repeat=2.0), TypeError, "action_repeat"),
    (dict(action_repeat="2"), TypeError, "action_repeat"),
    (dict(action_repeat=True), TypeError, "action_repeat"),
    (dict(horizon=0), ValueError, "horizon"),
    (dict(trial_steps=0), ValueError, "trial_steps"),
    (dict(angle_dims=(2,)), ValueError, "angle_dims"),
])
def test_bad_settings_are_named(kwargs, error, match):
    args = {"horizon": 3, "cost": "saturating", "cost_kwargs": {"target": [0.0, 0.0]}, **kwargs}
    with pytest.raises(error, match=match):
        PilcoAgent("linear", integrator(), **args)


def test_bad_task_horizon_and_cost_instance_are_named():
    with pytest.raises(ValueError, match="horizon"):
        TaskSpec(dt=0.1, horizon=0)
    from pilco_agent.costs import SaturatingCost
    with pytest.raises(ValueError, match="3-D state.*2-D"):
        PilcoAgent("linear", integrator(), horizon=3, cost=SaturatingCost([0.0, 0.0, 0.0]))


def _snapshot(a):
    return (a.buffer.to_arrays(), a.policy.get_params().copy(), a.env, a.iteration,
            a.num_timesteps, a.horizon, a.dt, a.rng.bit_generator.state, len(a.history),
            a.task)


@pytest.mark.parametrize("other, match", [
    (lambda: integrator(dim=3), "3-D state|2-D state"),
    (lambda: integrator(u_max=2.0), "bound"),
    (lambda: _Spaces(gym.spaces.Discrete(4), BOX1), "Discrete"),
    (lambda: gym.make("Pendulum-v1"), "state"),
    (lambda: "NoSuchEnv-v9", "cannot be made"),
])
def test_refused_env_leaves_the_agent_unchanged(other, match):
    a = PilcoAgent("linear", integrator(), horizon=3, **COST, **FAST, seed=9)
    a.learn(n_iterations=1)
    before = _snapshot(a)
    with pytest.raises(ValueError, match=match):
        a.learn(n_iterations=1, env=other())
    after = _snapshot(a)
    for k in before[0]:
        np.testing.assert_array_equal(after[0][k], before[0][k])
    np.testing.assert_array_equal(after[1], before[1])
    assert after[2:] == before[2:]
    a.learn(n_iterations=1)                                     # and it still learns
    assert a.iteration == 2


class _WithTask(Integrator):
    task_spec = TaskSpec(dt=0.1, horizon=3, cost="saturating",
                         cost_kwargs={"target": [0.0, 0.0]})


class _OtherDt(Integrator):
    task_spec = TaskSpec(dt=0.05)


def test_refused_task_dt_leaves_the_agent_unchanged():
    a = PilcoAgent("linear", _WithTask(), action_repeat=2, **FAST, seed=10)
    assert a.dt == pytest.approx(0.2) and a.settings["horizon"] == 2
    a.learn(n_iterations=1)
    before = _snapshot(a)
    b = PilcoAgent.from_state(a.get_state())
    b.learn(n_iterations=1, env=_WithTask())    # same task: continuing is allowed
    with pytest.raises(ValueError, match="dt"):
        a.learn(n_iterations=1, env=_OtherDt())     # 0.05 x 2 != 0.2
    after = _snapshot(a)
    np.testing.assert_array_equal(after[1], before[1])
    assert after[2:] == before[2:]


# ----------------------------------------------------------------------------- MuJoCo
@pytest.fixture
def inverted_pendulum(monkeypatch):
    pytest.importorskip("mujoco", reason="InvertedPendulum-v5 needs mujoco (gymnasium[mujoco])")
    try:
        import imageio  # noqa: F401
    except ImportError:
        # Gymnasium's MuJoCo package imports imageio for writing rendered frames only; this
        # test renders nothing, so a placeholder module lets the env be made without it
        monkeypatch.setitem(sys.modules, "imageio", types.ModuleType("imageio"))
    return gym.make("InvertedPendulum-v5")


def test_inverted_pendulum_v5_one_short_iteration(inverted_pendulum):
    env = inverted_pendulum
    kw = dict(cost="saturating", cost_kwargs={"target": [0, 0, 0, 0], "width": 0.5,
                                              "weights": [[1, 0, 0, 0], [0, 1, 0, 0]]},
              start_distribution="observed", **FAST, seed=11)
    with pytest.warns(UserWarning, match="1000 env steps"):
        assert PilcoAgent("linear", env, **kw).settings["horizon"] == DEFAULT_HORIZON_CAP
    a = PilcoAgent("linear", env, horizon=5, trial_steps=8, **kw)
    assert a.dt == pytest.approx(env.unwrapped.dt)
    a.learn(n_iterations=1)
    r = a.history[-1]
    assert 1 <= r["trial_steps"] <= 8 and np.isfinite(r["predicted_return"])
    assert a.num_timesteps == len(a.buffer)
    u, _ = a.predict(env.reset(seed=0)[0])
    assert u.shape == (1,) and abs(u[0]) <= 3.0


def test_first_success_counts_env_time_with_action_repeat():
    """Interaction seconds are env steps x (dt / action_repeat): with k = 3 a 4-agent-step trial
    is 12 env steps of 0.1 s, so the trial itself is 1.2 s, not 4 x 0.3 x 3."""
    task = TaskSpec(dt=0.1, horizon=12, cost="saturating",
                    cost_kwargs={"target": [0.0, 0.0], "width": 1.0})
    a = PilcoAgent("linear", integrator(), task=task, action_repeat=3, **FAST, seed=3)
    assert a.first_success() is None
    a.learn(n_iterations=2)
    assert a.first_success() is None          # no success measure: nothing succeeded
    a.history[1]["success"] = True            # as if the second learning trial had succeeded
    first = a.first_success()
    assert first["iteration"] == a.history[1]["iteration"]
    # random trial + 2 learning trials of 12 env steps each = 36 env steps = 3.6 s
    assert first["seconds_with_trial"] == pytest.approx(3.6)
    assert first["seconds_before"] == pytest.approx(2.4)
