"""Rollouts of state distributions (against Monte Carlo), the 40-step expected return (against
finite differences), the reported trajectory against the optimised objective, and policy search."""
import autograd
import autograd.numpy as anp
import numpy as np
import pytest

from pilco_agent.costs import QuadraticCost, SaturatingCost
from pilco_agent.models.base import DynamicsModel
from pilco_agent.models.gp import GPModel
from pilco_agent.moments import angle_features_point
from pilco_agent.policies import LinearPolicy, RBFPolicy
from pilco_agent.rollout import StateLayout, expected_return, optimize_policy, propagate, rollout
from pilco_agent.rollout.maths import expected_return_reference, rollout_reference
from tests.mc import assert_cov_close, assert_mean_close, gaussian_samples, random_cov

N_MC = 200_000
PEND_COST = {"target": [0.0, np.pi], "width": 0.5, "weights": [[0, 0, 1.0, 0], [0, 0, 0, 1.0]],
             "angle_dims": [1]}


class LinearModel(DynamicsModel):
    """Delta = A x~ + b exactly (test oracle: its Gaussian moments are exact)."""

    name = "linear-test"

    def __init__(self, A, b):
        super().__init__()
        self.A, self.b = np.asarray(A, float), np.asarray(b, float)

    is_fitted = True
    input_dim = property(lambda self: self.A.shape[1])
    output_dim = property(lambda self: self.A.shape[0])

    def fit(self, X, Y, rng=None):
        return self

    def predict(self, X, include_noise=False):
        return X @ self.A.T + self.b, np.zeros((len(X), self.A.shape[0]))

    def predict_moments(self, m, S):
        SAt = anp.dot(S, self.A.T)
        return anp.dot(self.A, m) + self.b, anp.dot(self.A, SAt), SAt

    def get_config(self):
        return {}

    def get_arrays(self):
        return {}

    @classmethod
    def from_saved(cls, config, arrays):
        raise NotImplementedError


def pendulum_gp(rng, n=60):
    """A GP on pendulum-like data with fixed, sensible hyper-parameters."""
    x = np.column_stack([rng.normal(0, 2, n), rng.uniform(-np.pi, 2 * np.pi, n)])
    u = rng.uniform(-2.5, 2.5, (n, 1))
    X = np.column_stack([x[:, 0], np.sin(x[:, 1]), np.cos(x[:, 1]), u[:, 0]])
    Y = np.column_stack([0.1 * (u[:, 0] - 4.9 * np.sin(x[:, 1])) * 3, 0.1 * x[:, 0]])
    return GPModel.from_hyperparameters(X, Y, lengthscales=[[2.0, 1.0, 1.0, 3.0]] * 2,
                                        signal_variance=[1.0, 0.5],
                                        noise_variance=[1e-4, 1e-4])


def test_layout_default_for_the_pendulum():
    lay = StateLayout.default(2, 1, [1])
    assert lay.policy_inputs == (0, 2, 3) and lay.model_inputs == (0, 2, 3, 4)
    x, u = np.array([[0.5, 1.0]]), np.array([[0.3]])
    np.testing.assert_allclose(lay.model_point(x, u), [[0.5, np.sin(1.0), np.cos(1.0), 0.3]])
    assert StateLayout.from_dict(lay.to_dict()) == lay


@pytest.mark.parametrize("scale", [0.01, 0.5])
def test_one_step_is_exact_for_linear_model_and_policy(scale):
    """Without angle features, a linear model and a sin-squashed linear policy, every moment
    of the step is exact: compare with Monte Carlo at the standard-error level."""
    rng = np.random.default_rng(0)
    lay = StateLayout.default(2, 1, [])
    policy = LinearPolicy(2, 1, 2.5)
    policy.set_params([0.8, -1.5, 0.3])
    model = LinearModel(A=[[0.1, 0.2, 0.3], [-0.2, 0.05, 0.1]], b=[0.01, -0.02])
    m, S = np.array([0.4, -0.3]), random_cov(rng, 2, scale)
    m1, S1, mu_u, S_u = propagate(m, S, model, policy, lay)
    x = gaussian_samples(rng, m, S, N_MC)
    u = policy.act(x)
    x1 = x + np.column_stack([x, u]) @ model.A.T + model.b
    assert_mean_close(u, mu_u)
    assert_cov_close(u, u, S_u)
    assert_mean_close(x1, m1)
    assert_cov_close(x1, x1, S1)


def test_one_step_with_gp_rbf_and_angles_against_monte_carlo():
    """GP model, RBF policy, sin/cos features: moment matching is an approximation (the
    features and the control are not Gaussian); for a narrow state distribution it must agree
    with Monte Carlo over states and the GP posterior to within 2% of each std."""
    rng = np.random.default_rng(1)
    model = pendulum_gp(rng)
    lay = StateLayout.default(2, 1, [1])
    policy = RBFPolicy(3, 1, 2.5, n_basis=10)
    policy.initialize(rng, m=np.zeros(3), S=np.eye(3), target_std=1.0)
    m, S = np.array([0.5, 0.8]), random_cov(rng, 2, 0.01)
    m1, S1, _, _ = propagate(m, S, model, policy, lay)
    x = gaussian_samples(rng, m, S, N_MC)
    u = policy.act(angle_features_point(x, [1])[:, [0, 2, 3]])
    mean, var = model.predict(lay.model_point(x, u[:, None] if u.ndim == 1 else u))
    x1 = x + mean + np.sqrt(var) * rng.standard_normal(mean.shape)
    sd = np.sqrt(np.diag(S1))
    np.testing.assert_allclose(m1, x1.mean(0), atol=0.02 * sd.min())
    np.testing.assert_allclose(S1, np.cov(x1.T), atol=0.02 * np.outer(sd, sd).max())


def test_rollout_covariances_stay_symmetric_psd_over_40_steps():
    rng = np.random.default_rng(2)
    model = pendulum_gp(rng)
    lay = StateLayout.default(2, 1, [1])
    policy = RBFPolicy(3, 1, 2.5, n_basis=20)
    policy.initialize(rng, m=np.zeros(3), S=np.eye(3), target_std=1.0)
    traj = rollout(model, policy, SaturatingCost(**PEND_COST), np.zeros(2), 1e-3 * np.eye(2),
                   40, lay)
    assert traj.means.shape == (41, 2) and traj.covs.shape == (41, 2, 2)
    assert traj.cost_mean.shape == (40,) and traj.action_means.shape == (40, 1)
    for S in traj.covs:
        np.testing.assert_array_equal(S, S.T)
        assert np.linalg.eigvalsh(S).min() > -1e-10
    assert np.all((traj.cost_mean >= 0) & (traj.cost_mean <= 1))
    assert np.all(np.abs(traj.action_means) <= 2.5)


def test_expected_return_gradient_over_40_steps_matches_finite_differences():
    rng = np.random.default_rng(3)
    model = pendulum_gp(rng)
    lay = StateLayout.default(2, 1, [1])
    policy = RBFPolicy(3, 1, 2.5, n_basis=20)
    policy.initialize(rng, m=np.zeros(3), S=np.eye(3), target_std=1.0)
    cost = SaturatingCost(**PEND_COST)
    args = (model, policy, cost, np.zeros(2), 1e-3 * np.eye(2), 40, lay, -0.2)
    p = policy.get_params()
    J, g = autograd.value_and_grad(expected_return)(p, *args)
    assert np.isfinite(J) and g.shape == p.shape
    assert expected_return(p, *args) == pytest.approx(J, rel=1e-12)
    for _ in range(3):                       # directional derivatives along random directions
        v = rng.standard_normal(p.shape)
        v /= np.linalg.norm(v)
        # h = 1e-4: at 1e-5 the round-off of J (1e-13 relative, 40 steps) is already 1e-5 of
        # the difference quotient (measured, session 9); the truncation error is 1e-7 at 1e-4
        eps = 1e-4
        fd = (expected_return(p + eps * v, *args) - expected_return(p - eps * v, *args)) / (2 * eps)
        assert abs(fd - g @ v) <= 1e-5 * max(abs(fd), np.linalg.norm(g) * 1e-2), (fd, g @ v)


def test_optimize_policy_improves_and_restarts_keep_the_best():
    rng = np.random.default_rng(4)
    model = pendulum_gp(rng)
    lay = StateLayout.default(2, 1, [1])
    cost = SaturatingCost(**PEND_COST)
    policy = LinearPolicy(3, 1, 2.5)
    policy.initialize(rng)
    m0, S0 = np.zeros(2), 1e-3 * np.eye(2)
    J0 = expected_return(policy.get_params(), model, policy, cost, m0, S0, 15, lay)
    res = optimize_policy(model, policy, cost, m0, S0, 15, lay, max_iter=15, n_restarts=2,
                          rng=rng)
    assert res.value <= J0 + 1e-12 and res.value <= min(res.restart_values) + 1e-12
    assert len(res.restart_values) == 3
    np.testing.assert_array_equal(policy.get_params(), res.params)
    J_best = expected_return(res.params, model, policy, cost, m0, S0, 15, lay)
    assert J_best == pytest.approx(res.value)


def test_optimize_policy_backs_off_from_nan():
    """An objective that is NaN in part of parameter space is survived, not crashed on."""
    rng = np.random.default_rng(5)
    lay = StateLayout.default(2, 1, [])
    policy = LinearPolicy(2, 1, 1.0)
    policy.set_params([0.1, 0.1, 0.0])

    class Flaky(LinearModel):
        def predict_moments(self, m, S):
            M, V, C = super().predict_moments(m, S)
            bad = anp.where(anp.abs(m[2]) > 0.5, np.nan, 0.0)   # NaN once |u| grows
            return M + bad, V, C

    model = Flaky(A=[[0.1, 0.0, 0.5], [0.0, 0.1, 0.0]], b=[0.0, 0.0])
    cost = SaturatingCost(target=[1.0, 0.0], width=0.5)
    res = optimize_policy(model, policy, cost, np.zeros(2), 1e-3 * np.eye(2), 10, lay,
                          max_iter=30, rng=rng)
    assert np.isfinite(res.value) and res.value <= res.initial_value
    assert res.n_nan_backoffs >= 1


# ---------------------------------------------------------------------------------------------
# settings exercising each path of the engine (shared features or not, cost kernel or traced,
# squashed policy or its own moments); also used by tests/test_rollout_engine.py
# ---------------------------------------------------------------------------------------------
class TracedCost(SaturatingCost):
    """A cost whose ``feature_moments`` is its own: no kernel, the engine traces it."""

    def feature_moments(self, mz, Sz):
        from pilco_agent.costs.saturating import saturating_moments_reference
        mean, var = saturating_moments_reference(mz, Sz, self.target_features, self.W)
        return mean + 0.01 * anp.sum(mz ** 2), var


class ScaledPolicy(LinearPolicy):
    """A policy overriding ``moments``: the engine must call it as a black box."""

    def moments(self, m, S, params=None, prepared=None):
        M, V, C = super().moments(m, S, params=params, prepared=prepared)
        return 0.5 * M, 0.25 * V, 0.5 * C


SETTINGS = ["pendulum", "raw-state-cost", "quadratic", "traced-cost", "linear-no-angles",
            "overridden-moments"]


def setting(name, seed=0, n_basis=8, n=40):
    """``(rng, model, layout, policy, cost)`` for one of :data:`SETTINGS`."""
    rng = np.random.default_rng(seed)
    model = pendulum_gp(rng, n=n)
    layout = StateLayout.default(2, 1, [1])
    policy = RBFPolicy(3, 1, 2.5, n_basis=n_basis)
    policy.initialize(rng, m=np.zeros(3), S=np.eye(3), target_std=1.0)
    cost = SaturatingCost(**PEND_COST)
    if name == "raw-state-cost":          # the cost's angle dims differ: features not shared
        cost = SaturatingCost(target=[0.0, np.pi], width=0.8)
    elif name == "quadratic":
        cost = QuadraticCost(target=[0.0, np.pi], weights=np.diag([0.1, 0, 1.0, 2.0]),
                             angle_dims=[1])
    elif name == "traced-cost":
        cost = TracedCost(**PEND_COST)
    elif name == "linear-no-angles":
        layout = StateLayout.default(2, 1, [])
        policy = LinearPolicy(2, 1, 1.5)
        policy.set_params([0.4, -0.7, 0.1])
        model = LinearModel(A=[[0.1, 0.2, 0.3], [-0.2, 0.05, 0.1]], b=[0.01, -0.02])
        cost = SaturatingCost(target=[1.0, 0.0], width=0.7)
    elif name == "overridden-moments":
        policy = ScaledPolicy(3, 1, 2.0)
        policy.set_params([0.3, -0.2, 0.5, 0.1])
    return rng, model, layout, policy, cost


@pytest.mark.parametrize("name", SETTINGS)
@pytest.mark.parametrize("exploration, discount", [(0.0, 1.0), (-0.3, 0.9)])
def test_reported_trajectory_sums_to_the_optimised_objective(name, exploration, discount):
    """The trajectory ``rollout`` reports is the forward pass ``expected_return``
    differentiates: its value is the objective exactly, and its per-step cost moments summed
    (discounted, exploration-weighted) give it to round-off; the reference maths' trajectory
    agrees with it step by step."""
    _, model, layout, policy, cost = setting(name)
    m0, S0 = np.array([0.1, 0.2]), 1e-2 * np.eye(2)
    H = 15
    p = policy.get_params()
    J = expected_return(p, model, policy, cost, m0, S0, H, layout, exploration, discount)
    J_grad, _ = autograd.value_and_grad(expected_return)(p, model, policy, cost, m0, S0, H,
                                                         layout, exploration, discount)
    traj = rollout(model, policy, cost, m0, S0, H, layout, exploration=exploration,
                   discount=discount)
    assert traj.value == J == J_grad
    assert traj.objective() == pytest.approx(J, rel=1e-13, abs=1e-15)
    if exploration == 0.0 and discount == 1.0:      # what the agent reports as J
        assert float(np.sum(traj.cost_mean)) == pytest.approx(J, rel=1e-13)
    else:                                           # the settings enter as stated
        assert traj.objective(0.0, 1.0) == pytest.approx(float(np.sum(traj.cost_mean)), rel=1e-13)
        assert traj.objective(0.0, 1.0) != pytest.approx(J, rel=1e-6)
    ref = rollout_reference(model, policy, cost, m0, S0, H, layout, exploration=exploration,
                            discount=discount)
    assert ref.value == pytest.approx(J, rel=1e-12)
    assert expected_return_reference(p, model, policy, cost, m0, S0, H, layout, exploration,
                                     discount) == pytest.approx(J, rel=1e-12)
    for field in ("means", "covs", "cost_mean", "cost_var", "action_means", "action_covs"):
        a, b = getattr(traj, field), getattr(ref, field)
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-13 * max(1.0, np.abs(b).max()),
                                   err_msg=field)
    assert traj.means.shape == (H + 1, 2) and traj.covs.shape == (H + 1, 2, 2)


def test_several_starts_average_the_reported_trajectories():
    _, model, layout, policy, cost = setting("pendulum")
    starts = [np.array([0.1, 0.2]), np.array([-0.5, 3.0])]
    covs = [1e-2 * np.eye(2), random_cov(np.random.default_rng(7), 2, 1e-3)]
    J = expected_return(None, model, policy, cost, starts, covs, 10, layout, -0.1, 0.95)
    values = [rollout(model, policy, cost, m, S, 10, layout, exploration=-0.1,
                      discount=0.95).value for m, S in zip(starts, covs, strict=False)]
    assert J == pytest.approx(np.mean(values), rel=1e-14)
    with pytest.raises(ValueError, match="as many start covariances"):
        expected_return(None, model, policy, cost, starts, covs[:1], 10, layout)


def test_gp_agent_trajectory_matches_its_objective():
    """The pendulum at the agent's size (GP on 300 points, 20-basis RBF policy, tip cost, 40
    steps): the reported summed cost is the objective the optimiser saw."""
    rng, model, layout, policy, cost = setting("pendulum", seed=3, n_basis=20, n=300)
    m0, S0 = np.zeros(2), 1e-2 * np.eye(2)
    res = optimize_policy(model, policy, cost, m0, S0, 40, layout, max_iter=3, rng=rng)
    traj = rollout(model, policy, cost, m0, S0, 40, layout)
    assert traj.value == res.value                  # bit for bit (both on one BLAS thread)
    assert float(np.sum(traj.cost_mean)) == pytest.approx(res.value, rel=1e-13)
