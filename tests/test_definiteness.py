"""Covariance definiteness in the nearly certain regime, for every model (issue 18).

A damped pendulum at rest at the cost's target, a linear policy with zero gain (``u = 0``
exactly, so ``S_u = 0`` and the model input is singular by construction), a start certain to
``1e-12`` and a long horizon: without the rollout's measurement-noise floor
(:func:`pilco_agent.rollout.maths.state_noise_floor`) the predicted states shrink to variances
of 1e-12 ... 1e-8 (measured here), the regime where the CP study's runs lost definiteness to
round-off. With it, every predicted state's smallest
eigenvalue is at least the floor (no margin), every model input is PSD to the eigensolver's own
round-off, and the rollout's gradient and a short policy search stay finite.
"""
import autograd
import numpy as np
import pytest

from pilco_agent.costs import SaturatingCost
from pilco_agent.policies import LinearPolicy
from pilco_agent.registry import build
from pilco_agent.rollout import StateLayout, expected_return, maths, optimize_policy, rollout
from tests.test_rollout import LinearModel

DT, H = 0.1, 60
MODELS = {
    "gp": {"n_restarts": 0, "max_iter": 60},
    "sparse-gp": {"n_inducing": 15, "n_restarts": 0, "max_iter": 60, "max_iter_sparse": 20},
    "cp": {"n_restarts": 0, "max_iter": 40},
    "pbp-full": {"hidden": (10,), "epochs": 20},
    "pbp-diagonal": {"hidden": (10,), "epochs": 20},
}


def at_rest_data(rng, n=40):
    """Transitions ``x -> x'`` of a damped pendulum (``x = [omega, theta]``, one Euler step)
    near its rest point ``[0, 0]``, noise-free: inputs ``[omega, sin, cos, u]``, targets
    ``x' - x``."""
    x = np.column_stack([rng.normal(0, 0.3, n), rng.normal(0, 0.3, n)])
    u = rng.uniform(-1, 1, n)
    domega = DT * (-9.81 * np.sin(x[:, 1]) - 2.0 * x[:, 0] + u)
    X = np.column_stack([x[:, 0], np.sin(x[:, 1]), np.cos(x[:, 1]), u])
    return X, np.column_stack([domega, DT * (x[:, 0] + domega)])


@pytest.fixture(scope="module")
def fitted():
    out = {}
    for name, kw in MODELS.items():
        model = build("dynamics", name, **kw)
        X, Y = at_rest_data(np.random.default_rng(0))
        out[name] = model.fit(X, Y, rng=np.random.default_rng(1))
    return out


def parts():
    layout = StateLayout.default(2, 1, [1])
    policy = LinearPolicy(3, 1, 2.0)
    policy.set_params(np.zeros(policy.n_params))              # zero gain: holds the state
    cost = SaturatingCost(target=[0.0, 0.0], width=0.5, angle_dims=[1],
                          weights=[[0, 0, 1.0, 0], [0, 0, 0, 1.0]])
    return layout, policy, cost


def recording(model):
    """Records every model-input covariance the rollout hands to ``model`` (through its
    numpy kernels if it has them, else through ``predict_moments``); undo with
    :func:`stop_recording`."""
    seen, inner = [], model.predict_moments

    def predict_moments(m, S):
        seen.append(np.array(autograd.tracer.getval(S), float))
        return inner(m, S)
    model.predict_moments = predict_moments
    kernels = model.moment_kernel()
    if kernels is not None:
        forward, backward = kernels

        def recorded_forward(m, S, keep):
            seen.append(np.array(S, float))
            return forward(m, S, keep)
        model.moment_kernel = lambda: (recorded_forward, backward)
    return seen


def stop_recording(model):
    del model.predict_moments
    if "moment_kernel" in vars(model):
        del model.moment_kernel


@pytest.mark.parametrize("name", sorted(MODELS))
def test_nearly_certain_rollout_gradient_and_search_stay_finite_and_psd(fitted, name):
    model = fitted[name]
    layout, policy, cost = parts()
    floor = maths.state_noise_floor(model)
    assert floor.shape == (2,) and np.all(floor > 0)
    m0, S0 = np.zeros(2), 1e-12 * np.eye(2)
    seen = recording(model)
    try:
        traj = rollout(model, policy, cost, m0, S0, H, layout)
    finally:
        stop_recording(model)
    assert np.all(np.isfinite(traj.means)) and np.all(np.isfinite(traj.covs))
    lam = np.array([np.linalg.eigvalsh(S) for S in traj.covs[1:]])
    assert lam.min() >= 0                                          # no margin
    assert lam.min() >= floor.min() * (1 - 1e-6)                   # nor more certain than noise
    assert len(seen) == H
    for S in seen:                                                 # model inputs: PSD to the
        assert np.linalg.eigvalsh(S).min() >= -1e-14 * np.abs(S).max()  # eigensolver's round-off
    p = policy.get_params()
    J, g = autograd.value_and_grad(expected_return)(p, model, policy, cost, m0, S0, H, layout)
    assert np.isfinite(J) and J == pytest.approx(traj.value, rel=1e-12)
    assert np.all(np.isfinite(g))
    res = optimize_policy(model, policy, cost, m0, S0, 30, layout, max_iter=3)
    assert np.isfinite(res.value) and np.all(np.isfinite(policy.get_params()))
    after = rollout(model, policy, cost, m0, S0, 30, layout)
    assert min(np.linalg.eigvalsh(S).min() for S in after.covs[1:]) >= 0


class Contracting(LinearModel):
    """A model that predicts every state to collapse onto a point: ``Delta = -x`` exactly
    (inputs ``[x1, x2, u]``, :class:`tests.test_rollout.LinearModel` with ``A = [-I, 0]``), so
    ``S' = S + S_D + C + C^T = 0`` up to round-off. The CP study's failure in its purest form: a
    propagation that makes the state more certain than the measurement noise allows."""

    name = "contracting"

    def __init__(self, noise_variance):
        super().__init__(np.hstack([-np.eye(2), np.zeros((2, 1))]), np.zeros(2))
        self._noise = np.asarray(noise_variance, float)

    @property
    def noise_variance(self):
        return self._noise


def contracting_parts():
    layout = StateLayout.default(2, 1, [])
    policy = LinearPolicy(2, 1, 2.0)
    policy.set_params(np.zeros(policy.n_params))
    cost = SaturatingCost(target=[0.0, 0.0], width=0.5)
    return layout, policy, cost


def test_a_collapsing_prediction_is_held_at_the_noise_floor():
    layout, policy, cost = contracting_parts()
    model = Contracting([1e-4, 4e-4])
    m0, S0 = np.array([0.3, -0.2]), np.diag([0.05, 0.02])
    traj = rollout(model, policy, cost, m0, S0, 20, layout)
    for S in traj.covs[1:]:
        np.testing.assert_allclose(S, np.diag([5e-5, 2e-4]), rtol=1e-6, atol=1e-12)  # solve jitter
    J, g = autograd.value_and_grad(expected_return)(policy.get_params(), model, policy, cost,
                                                    m0, S0, 20, layout)
    assert np.isfinite(J) and np.all(np.isfinite(g))


def test_without_the_floor_the_collapsing_prediction_loses_definiteness():
    """The protection's own check: the same rollout with no measurement noise (no floor) gives
    a predicted state that is not positive definite (the error names it, or its smallest
    eigenvalue is at round-off level), so the test above fails if the floor is removed."""
    layout, policy, cost = contracting_parts()
    model = Contracting([0.0, 0.0])
    m0, S0 = np.array([0.3, -0.2]), np.diag([0.05, 0.02])
    try:
        traj = rollout(model, policy, cost, m0, S0, 20, layout)
    except (ValueError, np.linalg.LinAlgError):
        return
    lam = min(np.linalg.eigvalsh(S).min() for S in traj.covs[1:])
    assert lam <= 1e-15
