"""The optimal-control bound of benchmarks/thesis_J.py: its dynamics, cost, gradient and
optimiser checked against the env, finite differences and brute force."""
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import thesis_J as tj  # noqa: E402

from pilco_agent.envs.pendulum import pendulum_cost, pendulum_step  # noqa: E402


def test_rollout_matches_env_solver():
    task = tj.Task()
    rng = np.random.default_rng(0)
    U = rng.uniform(-3.0, 3.0, (1, 25))          # beyond u_max: both clip
    x0 = np.array([0.3, -0.2])
    X = tj.rollout(U, x0, task)[0]
    x = x0
    for t, u in enumerate(np.clip(U[0], -task.u_max, task.u_max)):
        x = pendulum_step(x, u, task.dt, task.env_params())
        np.testing.assert_allclose(X[t + 1], x, atol=1e-5)  # RK4, h = 0.02 s, 25 steps


def test_tip_cost_is_the_env_cost_and_slopes_are_derivatives():
    th = np.linspace(-4.0, 7.0, 23) + 0.01
    task = tj.Task()
    c, _ = tj.cost_and_slope(th, task)
    np.testing.assert_allclose(c, pendulum_cost(np.stack([0 * th, th], 1)), rtol=1e-12)
    for kind in ("tip", "angle"):
        t = tj.Task(cost=kind, width=0.7)
        h = 1e-6
        fd = (tj.cost_and_slope(th + h, t)[0] - tj.cost_and_slope(th - h, t)[0]) / (2 * h)
        np.testing.assert_allclose(tj.cost_and_slope(th, t)[1], fd, atol=1e-7)


@pytest.mark.parametrize("w", [tj.weights(15), tj.weights(15, first=0, last=14, gamma=0.95)])
def test_adjoint_gradient_matches_finite_differences(w):
    task = tj.Task(substeps=3)
    rng = np.random.default_rng(1)
    U = rng.uniform(-2.0, 2.0, (3, 15))
    x0 = np.array([0.1, 2.5])
    _, G = tj.objective(U, x0, task, w)
    h = 1e-6
    for k in (0, 7, 14):
        E = np.zeros_like(U)
        E[:, k] = h
        fd = (tj.objective(U + E, x0, task, w, grad=False)
              - tj.objective(U - E, x0, task, w, grad=False)) / (2 * h)
        np.testing.assert_allclose(G[:, k], fd, rtol=1e-5, atol=1e-9)


def test_optimum_beats_brute_force_on_a_short_horizon():
    """J* over 12 steps is no worse than any of 2000 random or 48 one-switch bang-bang
    sequences (all evaluated exactly), and the refined J is no worse than the DP estimate."""
    task = tj.Task(substeps=3)
    T, w = 12, tj.weights(12)
    vf = tj.value_function(task, w, n_om=41, n_th=48, n_u=9)
    J, u, v = tj.optimal_J(task, T, [(0.0, 0.0)], w, vf)
    rng = np.random.default_rng(2)
    rand = rng.uniform(-task.u_max, task.u_max, (2000, T))
    bang = np.array([s * task.u_max * np.where(np.arange(T) < k, 1.0, -1.0)
                     for s in (1, -1) for k in range(1, T + 1)]
                    + [s * task.u_max * np.ones(T) for s in (1, -1)] * 12)
    others = tj.objective(np.concatenate([rand, bang]), np.zeros(2), task, w, grad=False)
    assert J[0] <= others.min() + 1e-9
    assert J[0] <= v[0] + 0.05
    assert np.all(np.abs(u) <= task.u_max)


def test_eval_starts_are_seeded_and_small():
    xs = tj.eval_starts()
    assert xs.shape == (10, 2)
    np.testing.assert_array_equal(xs, tj.eval_starts())
    assert np.all(np.abs(xs) < 0.2)
