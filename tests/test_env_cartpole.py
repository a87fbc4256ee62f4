"""Physics of the cart-pole (``envs/cartpole.py``): the equations against an independent
Lagrangian, energy and momentum conservation, two known limits, the ODE against a fixed-step
RK4, vectorisation and bad input. The API tests every env shares are in test_envs_common.py."""
import math

import numpy as np
import pytest

from pilco_agent.envs import (
    CartPoleParams,
    CartPoleSwingUpEnv,
    cartpole_dynamics,
    cartpole_energy,
    cartpole_momentum,
    cartpole_step,
    cartpole_tip,
    cartpole_tip_distance,
)
from tests.test_envs_common import energy_drift, lagrangian_accelerations, rk4, true_rollout


def _bodies(p: CartPoleParams):
    """q = [cart position, pole angle]: the cart and the pole (a rod) as rigid bodies."""
    return [
        (lambda q: (q[0], 0.0), lambda q: 0.0, p.M, 0.0),
        (lambda q: (q[0] + 0.5 * p.l * math.sin(q[1]), -0.5 * p.l * math.cos(q[1])),
         lambda q: q[1], p.m, p.m * p.l**2 / 12.0),
    ]


@pytest.mark.parametrize("kw", [{}, {"M": 1.3, "m": 0.2, "l": 0.9, "b": 0.4, "g": 9.81}])
def test_dynamics_match_an_independent_lagrangian(kw):
    p = CartPoleParams(**kw)
    rng = np.random.default_rng(0)
    for _ in range(10):
        x = rng.uniform([-1, -3, -8, -7], [1, 3, 8, 7])
        F = rng.uniform(-10, 10)
        dx = cartpole_dynamics(x, F, p)
        qdd = lagrangian_accelerations(_bodies(p), x[[0, 3]], x[[1, 2]],
                                       [F - p.b * x[1], 0.0], p.g)
        np.testing.assert_allclose(dx[[1, 2]], qdd, rtol=1e-6, atol=1e-5)
        np.testing.assert_array_equal(dx[[0, 3]], x[[1, 2]])
    # the comparison can fail: a point-mass pole (no rod inertia) differs by far more
    point = [(c, a, m, 0.0) for c, a, m, _ in _bodies(p)]
    qdd = lagrangian_accelerations(point, x[[0, 3]], x[[1, 2]], [F - p.b * x[1], 0.0], p.g)
    assert np.max(np.abs(dx[[1, 2]] - qdd)) > 1e-2


def test_dynamics_vectorised_over_leading_dimensions():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(3, 5, 4)) * [1, 2, 5, 3]
    u = rng.normal(size=(3, 5)) * 5
    dx = cartpole_dynamics(x, u)
    assert dx.shape == (3, 5, 4)
    np.testing.assert_array_equal(cartpole_dynamics(x, u[..., None]), dx)
    for i in range(3):
        for j in range(5):
            np.testing.assert_allclose(cartpole_dynamics(x[i, j], [u[i, j]]), dx[i, j],
                                       rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(cartpole_dynamics(x, 2.0), cartpole_dynamics(x, np.full((3, 5),
                                                                                      2.0)))


def test_energy_and_momentum_conserved_without_friction_and_force():
    p = CartPoleParams(b=0.0)
    env = CartPoleSwingUpEnv(b=0.0, obs_noise_std=0.0)
    x0 = [0.3, 0.5, 4.0, 2.0]
    traj = true_rollout(env, np.zeros((50, 1)), x0)       # 5 s
    E = cartpole_energy(traj, p)
    assert E[0] > 1.0 and np.ptp(traj[:, 3]) > 3.0 and np.ptp(traj[:, 0]) > 0.1
    assert energy_drift(E) < 1e-7
    P = cartpole_momentum(traj, p)
    assert np.max(np.abs(P - P[0])) < 1e-8
    # the check can fail: the same trajectory measured with a point-mass pole, or a 1 % wrong
    # gravity in the simulation, drifts far above the tolerance
    E_wrong = (cartpole_energy(traj, p) - p.m * p.l**2 * traj[:, 2] ** 2 / 6
               + p.m * p.l**2 * traj[:, 2] ** 2 / 8)
    assert energy_drift(E_wrong) > 1e-3
    traj = true_rollout(CartPoleSwingUpEnv(b=0.0, g=9.82 * 1.01, obs_noise_std=0.0),
                        np.zeros((50, 1)), x0)
    assert energy_drift(cartpole_energy(traj, p)) > 1e-3


def test_friction_dissipates_energy_by_b_v_squared():
    env = CartPoleSwingUpEnv(obs_noise_std=0.0, dt=0.002)
    traj = true_rollout(env, np.zeros((500, 1)), [0.0, 1.0, 3.0, 1.0])
    E = cartpole_energy(traj, env.params)
    assert np.all(np.diff(E) < 0)
    loss = env.params.b * np.trapezoid(traj[:, 1] ** 2, dx=0.002)
    assert E[0] - E[-1] == pytest.approx(loss, rel=1e-5)


def test_massless_pole_cart_moves_under_force_over_mass():
    """m = 0: ``dv/dt = (F - b v) / M`` whatever the pole does, so ``v(t) = F/b + (v0 - F/b)
    exp(-b t / M)``; the pole moves as a rod on an accelerating pivot."""
    p = CartPoleParams(m=0.0)
    rng = np.random.default_rng(2)
    x = rng.uniform(-3, 3, size=(20, 4))
    F = rng.uniform(-10, 10, size=20)
    dx = cartpole_dynamics(x, F, p)
    np.testing.assert_allclose(dx[:, 1], (F - p.b * x[:, 1]) / p.M, rtol=1e-14)
    env = CartPoleSwingUpEnv(m=0.0, obs_noise_std=0.0)
    traj = true_rollout(env, np.full((10, 1), 7.0), [0.0, 0.5, 0.0, 0.0])
    t = np.arange(11) * 0.1
    vinf = 7.0 / p.b
    v = vinf + (0.5 - vinf) * np.exp(-p.b * t / p.M)
    pos = vinf * t + (0.5 - vinf) * p.M / p.b * (1 - np.exp(-p.b * t / p.M))
    np.testing.assert_allclose(traj[:, 1], v, rtol=1e-9)
    np.testing.assert_allclose(traj[:, 0], pos, atol=1e-9)


@pytest.mark.parametrize("kw", [{}, {"M": 3.0, "m": 0.4, "l": 1.1}])
def test_small_angle_frequency_with_the_cart_free(kw):
    p = CartPoleParams(b=0.0, **kw)
    expected = 2 * math.pi / p.small_angle_frequency
    # independent of the property: the linearised equations by hand
    assert p.small_angle_frequency == pytest.approx(
        math.sqrt(1.5 * p.g / p.l * (1 + 3 * p.m / (4 * p.M + p.m))), rel=1e-14)
    dt = 0.01
    n = round(4.5 * expected / dt)
    traj = true_rollout(CartPoleSwingUpEnv(b=0.0, obs_noise_std=0.0, dt=dt, **kw),
                        np.zeros((n, 1)), [0.0, 0.0, 0.0, 0.01])
    th = traj[:, 3]
    k = np.nonzero(np.sign(th[:-1]) != np.sign(th[1:]))[0]
    t_cross = (k + th[k] / (th[k] - th[k + 1])) * dt
    assert len(t_cross) >= 8
    assert 2 * np.mean(np.diff(t_cross)) == pytest.approx(expected, rel=1e-4)


def test_env_steps_match_a_fixed_step_rk4_over_one_second():
    rng = np.random.default_rng(3)
    env = CartPoleSwingUpEnv(obs_noise_std=0.0)
    x0 = np.array([0.1, -0.5, 2.0, 1.0])
    actions = rng.uniform(-12, 12, size=(10, 1))   # some outside the box: clipped
    traj = true_rollout(env, actions, x0)
    x = x0.copy()
    for a in actions:
        u = np.clip(a, -10, 10)
        x = rk4(lambda y, w: cartpole_dynamics(y, w), x, u, 0.1, 100)
    np.testing.assert_allclose(traj[-1], x, atol=1e-9)


def test_vectorised_step_equals_env_steps():
    rng = np.random.default_rng(4)
    x = rng.uniform(-2, 2, size=(12, 4))
    u = rng.uniform(-10, 10, size=(12, 1))
    batch = cartpole_step(x, u, 0.1)
    env = CartPoleSwingUpEnv(obs_noise_std=0.0)
    for xi, ui, bi in zip(x, u, batch, strict=True):
        np.testing.assert_allclose(true_rollout(env, [ui], xi)[-1], bi, atol=1e-9)
    np.testing.assert_allclose(cartpole_step(x.reshape(3, 4, 4), u.reshape(3, 4), 0.1),
                               batch.reshape(3, 4, 4), atol=1e-9)
    np.testing.assert_array_equal(cartpole_step(np.zeros((2, 4)), 0.0, 1.0), 0.0)


def test_tip_and_cost_geometry():
    p = CartPoleParams()
    env = CartPoleSwingUpEnv(obs_noise_std=0.0)
    assert cartpole_tip_distance([0, 0, 0, math.pi]) == pytest.approx(0.0, abs=1e-15)
    assert cartpole_tip_distance([0, 0, 0, 0]) == pytest.approx(2 * p.l)
    assert cartpole_tip_distance([0.3, 0, 0, math.pi]) == pytest.approx(0.3)
    assert cartpole_tip_distance([0, 0, 0, 3 * math.pi]) == pytest.approx(0.0, abs=1e-15)
    rng = np.random.default_rng(5)
    x = rng.uniform(-4, 4, size=(200, 4))
    tip = cartpole_tip(x)
    np.testing.assert_allclose(tip, np.stack([x[:, 0] + 0.5 * np.sin(x[:, 3]),
                                              -0.5 * np.cos(x[:, 3])], -1), rtol=1e-14)
    d2 = np.sum((tip - [0.0, p.l]) ** 2, -1)
    np.testing.assert_allclose(env.cost(x), 1 - np.exp(-d2 / (2 * 0.25**2)), rtol=1e-12,
                               atol=1e-15)
    spec = env.task_spec
    np.testing.assert_allclose(spec.success.distances(x), np.sqrt(d2), rtol=1e-12)
    assert spec.success.radius == pytest.approx(0.1)
    assert spec.agent_defaults == {"n_random_trials": 1, "horizon_extension": 0.0,
                                   "n_iterations": 15, "dynamics": "sparse-gp",
                                   "policy_kwargs": {"n_basis": 10},
                                   "policy_centres": "start+target"}
    np.testing.assert_allclose(spec.start_cov, 0.01 * np.eye(4))


def test_pure_functions_reject_bad_input():
    with pytest.raises(ValueError, match=r"x must have shape \[\.\.\., 4\]"):
        cartpole_dynamics(np.zeros(3), 0.0)
    with pytest.raises(ValueError, match="u must have shape"):
        cartpole_dynamics(np.zeros((4, 4)), np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        cartpole_step(np.array([0.0, np.nan, 0.0, 0.0]), 0.0, 0.1)
    with pytest.raises(ValueError, match="dt"):
        cartpole_step(np.zeros(4), 0.0, -0.1)
    with pytest.raises(TypeError, match="params"):
        cartpole_dynamics(np.zeros(4), 0.0, {"M": 1.0})
    with pytest.raises(ValueError, match="M must be"):
        CartPoleParams(M=0.0)
    with pytest.raises(ValueError, match="l must be"):
        CartPoleSwingUpEnv(l=-0.5)
