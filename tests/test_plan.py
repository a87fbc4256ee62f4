"""The guided search's plan (:mod:`pilco_agent.rollout.plan`): grid interpolation is exact where
it must be, value iteration equals brute-force enumeration, the greedy plan follows it, the
plan on the true pendulum reaches the independent optimum of ``benchmarks/thesis_J.py``, the
policy start follows the plan, and the agent and the search wire it with clear errors."""
import itertools
import warnings

import numpy as np
import pytest

from pilco_agent import PilcoAgent
from pilco_agent.costs import SaturatingCost
from pilco_agent.policies import LinearPolicy, RBFPolicy
from pilco_agent.rollout import StateLayout, optimize_policy
from pilco_agent.rollout.plan import (
    StateGrid,
    action_levels,
    follow_plan,
    greedy_plan,
    guided_start,
    guided_start_fits,
    mean_step,
    plan_centres,
    state_grid,
    value_iteration,
)
from tests.test_search import INIT, problem

#: the pendulum's tip-distance cost weights on its features [omega, theta, sin, cos] (l = 1)
TIP = [[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]


def test_interpolation_is_exact_for_bilinear_functions_and_wraps_angles():
    rng = np.random.default_rng(0)
    grid = StateGrid((np.linspace(-3.0, 5.0, 17), np.arange(64) * (2 * np.pi / 64)),
                     (False, True))
    pts = grid.points

    def f(x):     # bilinear in (x0, x1 mod 2 pi) between grid lines, continuous in x0
        return 2.0 * x[:, 0] - 0.5

    x = np.column_stack([rng.uniform(-3, 5, 200), rng.uniform(-20, 20, 200)])
    idx, w = grid.interpolation(x)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    assert np.all(w >= -1e-12)
    np.testing.assert_allclose(np.sum(f(pts)[idx] * w, axis=1), f(x), atol=1e-9)
    # the periodic coordinate: x1 and x1 + 2 pi k interpolate identically
    g = np.sin(pts[:, 1])
    shifted = x + np.array([0.0, 2 * np.pi * 3])
    i2, w2 = grid.interpolation(shifted)
    np.testing.assert_allclose(np.sum(g[idx] * w, 1), np.sum(g[i2] * w2, 1), atol=1e-12)
    # outside the non-periodic range: clamped to the edge
    i3, w3 = grid.interpolation(np.array([[100.0, 0.0]]))
    np.testing.assert_allclose(np.sum(f(pts)[i3] * w3, 1), f(np.array([[5.0, 0.0]])))


def test_grid_rejects_bad_axes():
    with pytest.raises(ValueError, match="increasing"):
        StateGrid((np.array([0.0, 0.0, 1.0]),), (False,))
    with pytest.raises(ValueError, match="one axis"):
        StateGrid((np.linspace(0, 1, 3),), (False, True))
    with pytest.raises(ValueError, match="non-empty"):
        state_grid(np.zeros((0, 2)))
    with pytest.raises(ValueError, match="n_levels"):
        action_levels([1.0], 1)


def integrator():
    """``x' = x + u`` on the integers: grid points land on grid points, so value iteration is
    exact and comparable with enumeration."""
    grid = StateGrid((np.arange(-6.0, 7.0),), (False,))
    levels = action_levels([1.0], 3)                          # -1, 0, 1

    def step(x, u):
        return x + u

    def cost(x):
        return (x[:, 0] - 2.0) ** 2
    return grid, levels, step, cost


def test_value_iteration_equals_brute_force_enumeration():
    grid, levels, step, cost = integrator()
    H = 4
    V = value_iteration(step, cost, grid, levels, H)
    for i, x0 in enumerate(grid.points[:, 0]):
        if abs(x0) > 6 - H:          # enumeration may leave the clamped grid there
            continue
        best = min(sum((x0 + np.cumsum(seq)[t] - 2.0) ** 2 for t in range(H))
                   for seq in itertools.product((-1.0, 0.0, 1.0), repeat=H))
        assert V[0, i] == pytest.approx(best)
    np.testing.assert_array_equal(V[H], 0.0)
    with pytest.raises(ValueError, match="horizon"):
        value_iteration(step, cost, grid, levels, 0)


def test_greedy_plan_follows_the_value_function():
    grid, levels, step, cost = integrator()
    V = value_iteration(step, cost, grid, levels, 5)
    states, actions, costs = greedy_plan(step, cost, grid, levels, V, np.array([-1.0]))
    np.testing.assert_allclose(actions[:, 0], [1, 1, 1, 0, 0])
    np.testing.assert_allclose(states[:, 0], [-1, 0, 1, 2, 2])
    np.testing.assert_allclose(costs, [4, 1, 0, 0, 0])
    assert costs.sum() == pytest.approx(V[0][grid.interpolation(np.array([[-1.0]]))[0][0, 0]])


def test_successors_that_are_not_finite_are_never_chosen():
    """A model that extrapolates to NaN/inf beyond x = 3: the plan toward a target at 5 stops
    at 3 instead of failing, and its costs stay finite."""
    grid, levels, _, _ = integrator()

    def step(x, u):
        nxt = x + u
        return np.where(nxt > 3.0, np.nan, np.where(nxt < -5.0, np.inf, nxt))

    def cost(x):
        return (x[:, 0] - 5.0) ** 2
    V = value_iteration(step, cost, grid, levels, 6)
    x = grid.points[:, 0]
    assert np.all(np.isfinite(V[:, x <= 4]))      # from 4 the step back to 3 is finite
    assert np.all(np.isinf(V[:-1, x > 4]))        # above 4 no successor is: V is inf
    states, actions, costs = greedy_plan(step, cost, grid, levels, V, np.array([0.0]))
    np.testing.assert_allclose(states[:, 0], [0, 1, 2, 3, 3, 3])
    assert np.all(np.isfinite(costs))


def true_pendulum_step(x, u, dt=0.1, substeps=10):
    """RK4 of the thesis' pendulum (m = l = 1, g 9.81, b 0.01, rod): the reference of
    ``benchmarks/thesis_J.py``."""
    def f(s, a):
        return np.stack([(a - 0.01 * s[:, 0] - 0.5 * 9.81 * np.sin(s[:, 1])) / (1 / 3),
                         s[:, 0]], axis=1)
    h = dt / substeps
    a = np.asarray(u, float)[:, 0]
    for _ in range(substeps):
        k1 = f(x, a)
        k2 = f(x + h / 2 * k1, a)
        k3 = f(x + h / 2 * k2, a)
        k4 = f(x + h * k3, a)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


class TruePendulumMean:
    """A 'model' whose mean is the true pendulum step on ``[omega, sin, cos, u]`` inputs."""

    def predict_mean(self, X):
        x = np.column_stack([X[:, 0], np.arctan2(X[:, 1], X[:, 2])])
        return true_pendulum_step(x, X[:, 3:]) - x


def test_plan_on_the_true_pendulum_reaches_the_independent_optimum():
    """``benchmarks/results/thesis_J.txt``: the best J of the base reading from rest is 15.33
    (DP grid value 15.35, refined by L-BFGS on RK4); the plan here is on a coarser grid and 9
    levels (session 21: 15.339), so within 0.1 of it, and not below it (no plan beats the
    optimum; 0.01 for the RK4 step's own error)."""
    layout = StateLayout.default(2, 1, [1])
    cost = SaturatingCost(target=[0.0, np.pi], width=0.5, angle_dims=[1], weights=TIP)
    policy = RBFPolicy(3, 1, 2.5, n_basis=20)
    policy.initialize(np.random.default_rng(0), target_std=0.1)
    visited = np.array([[-8.0, 0.0], [8.0, 2 * np.pi]])
    params, plan_J = guided_start(TruePendulumMean(), policy, cost, layout, np.zeros(2), 40,
                                  visited)
    assert 15.33 - 0.01 <= plan_J <= 15.33 + 0.1
    assert params.shape == policy.get_params().shape and np.all(np.isfinite(params))


def test_mean_step_in_blocks_is_the_model_mean_of_every_input(monkeypatch):
    """mean_step over more inputs than a block (here blocks of 7 for 100 inputs, the last one
    short) returns x + the model's mean for every input, in order."""
    import pilco_agent.rollout.plan as plan_mod
    monkeypatch.setattr(plan_mod, "PLAN_BLOCK", 7)
    calls = []

    class Counting(TruePendulumMean):
        def predict_mean(self, X):
            calls.append(len(X))
            return super().predict_mean(X)
    rng = np.random.default_rng(0)
    x = np.column_stack([rng.uniform(-8, 8, 100), rng.uniform(-np.pi, np.pi, 100)])
    u = rng.uniform(-2.5, 2.5, (100, 1))
    got = mean_step(Counting(), StateLayout.default(2, 1, [1]))(x, u)
    assert calls == [7] * 14 + [2]
    np.testing.assert_allclose(got, true_pendulum_step(x, u), rtol=1e-12, atol=1e-12)
    calls.clear()
    explicit = mean_step(Counting(), StateLayout.default(2, 1, [1]), block=40)(x, u)
    assert calls == [40, 40, 20]
    np.testing.assert_array_equal(explicit, got)


def test_follow_plan_puts_centres_on_the_plan_and_targets_its_actions():
    layout = StateLayout.default(2, 1, [1])
    cost = SaturatingCost(target=[0.0, np.pi], width=0.5, angle_dims=[1], weights=TIP)
    policy = RBFPolicy(3, 1, 2.0, n_basis=5)
    policy.initialize(np.random.default_rng(1), target_std=0.3)
    current = policy.get_params()
    H = 12
    states = np.column_stack([np.linspace(-1, 4, H), np.linspace(0.0, np.pi, H)])
    actions = np.linspace(-1.9, 1.9, H)[:, None]
    params = follow_plan(policy, layout, current, states, actions, cost, near_cost=0.2)
    Z, y, log_ell = policy.unpack(params)
    idx = plan_centres(H, 5)
    np.testing.assert_array_equal(idx, [0, 2, 4, 6, 8])
    np.testing.assert_allclose(Z, layout.policy_point(states[idx]))
    np.testing.assert_allclose(log_ell, policy.unpack(current)[2])
    far = np.asarray(cost(states[idx])) >= 0.2
    assert far.all()    # none of these is near upright: every target is the plan's action
    np.testing.assert_allclose(y[0], np.arcsin(actions[idx, 0] / 2.0))
    # near the target the current policy's output is kept
    states[8] = [0.0, np.pi]
    params = follow_plan(policy, layout, current, states, actions, cost, near_cost=0.2)
    kept = policy._preliminary(layout.policy_point(states[8:9]), current)
    assert policy.unpack(params)[1][0, 4] == pytest.approx(float(np.ravel(kept)[0]))
    # a plan shorter than 2 N: its last state fills the remaining centres
    short = follow_plan(policy, layout, current, states[:4], actions[:4], cost)
    np.testing.assert_allclose(policy.unpack(short)[0][2:], layout.policy_point(states[[3, 3, 3]]))


def test_guided_start_needs_a_grid_that_fits():
    layout2 = StateLayout.default(2, 1, [1])
    layout4 = StateLayout.default(4, 1, [2])
    assert guided_start_fits(RBFPolicy(3, 1, 1.0), layout2)
    assert not guided_start_fits(RBFPolicy(5, 1, 1.0), layout4)
    assert not guided_start_fits(LinearPolicy(3, 1, 1.0), layout2)
    with pytest.raises(ValueError, match="state grid"):
        guided_start(TruePendulumMean(), RBFPolicy(5, 1, 1.0), None, layout4, np.zeros(4), 5,
                     np.zeros((2, 4)))


def test_extra_starts_are_searched_and_checked():
    model, layout, policy, cost, m0, S0 = problem()
    start = policy.get_params()
    other = np.random.default_rng(5).normal(size=start.shape)
    res = optimize_policy(model, policy, cost, m0, S0, 10, layout, max_iter=3, n_restarts=1,
                          rng=np.random.default_rng(0), init_kwargs=INIT, extra_starts=[other],
                          n_jobs=1)
    assert len(res.restart_values) == 3       # warm, the extra start, one fresh restart
    with pytest.raises(ValueError, match="extra start"):
        optimize_policy(model, policy, cost, m0, S0, 10, layout, max_iter=3,
                        extra_starts=[start[:-1]], n_jobs=1)


def test_agent_setting_is_checked_and_true_needs_a_grid():
    import gymnasium as gym
    with pytest.raises(ValueError, match="guided_search"):
        PilcoAgent("rbf", guided_search="always")
    with pytest.raises(ValueError, match="guided_search=True plans on a state grid"):
        PilcoAgent("rbf", gym.make("pilco/CartPoleSwingUp-v0"), guided_search=True, seed=0)
    agent = PilcoAgent("rbf", gym.make("pilco/CartPoleSwingUp-v0"), seed=0)   # "auto": off
    assert agent.settings["guided_search"] == "auto"
    assert not guided_start_fits(agent.policy, agent.layout)


def test_pendulum_agent_runs_the_guided_search_once_solved_and_records_it():
    """Two iterations of the pendulum agent after a forced 'solved' state: the second
    iteration's record carries the plan's J and the guided search's value; with the setting
    off it carries None."""
    import gymnasium as gym
    records = {}
    for mode in ("auto", False):
        env = gym.make("pilco/PendulumODE-v0")
        agent = PilcoAgent("rbf", env, seed=3, guided_search=mode, opt_max_iter=5,
                           policy_kwargs={"n_basis": 6})
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            agent.learn(n_iterations=1)
            agent.history[-1]["success"] = True      # as if the first trial had succeeded
            agent.learn(n_iterations=1)
        records[mode] = agent.history[-1]
    assert records["auto"]["opt_guided_plan_J"] is not None
    assert np.isfinite(records["auto"]["opt_guided_plan_J"])
    assert records["auto"]["opt_guided_value"] is not None
    assert records[False]["opt_guided_plan_J"] is None
    assert records[False]["opt_guided_value"] is None


def test_the_setting_survives_an_archive_and_old_archives_read_as_off(tmp_path):
    import gymnasium as gym

    from pilco_agent.agent.state import LATER_SETTINGS
    for mode in ("auto", False):
        agent = PilcoAgent("rbf", gym.make("pilco/PendulumODE-v0"), seed=0, guided_search=mode)
        agent.save(tmp_path / "a.zip")
        assert PilcoAgent.load(tmp_path / "a.zip").settings["guided_search"] == mode
    # an archive written before the setting existed behaved as False
    assert LATER_SETTINGS["guided_search"] is False
