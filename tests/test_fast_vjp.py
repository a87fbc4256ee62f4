"""Hand-written VJPs of the rollout's pieces against autograd on the plain formulas.

Every fast piece (angle features, sin squashing with the Stein gain, the two costs, one
propagation step, the fused 40-step expected return) is compared with autograd's gradient of its
``*_reference`` statement, on random linear functionals of all outputs, with non-symmetric
cotangents where an output is a matrix. Values must agree to round-off.
"""
import autograd
import autograd.numpy as anp
import numpy as np
import pytest

from pilco_agent._rollout_vjp import (
    expected_return_reference,
    expected_return_start,
    propagate_reference,
)
from pilco_agent.costs import QuadraticCost, SaturatingCost
from pilco_agent.costs.quadratic import quadratic_moments_reference
from pilco_agent.costs.saturating import saturating_moments_reference
from pilco_agent.moments import (
    angle_features,
    angle_features_reference,
    sin_gain,
    sin_gain_reference,
    squash_moments,
    squash_sin,
    squash_sin_reference,
)
from pilco_agent.policies import LinearPolicy, RBFPolicy
from pilco_agent.propagation import StateLayout, expected_return, propagate
from tests.mc import random_cov
from tests.test_propagation import PEND_COST, LinearModel, pendulum_gp

RTOL, ATOL = 1e-9, 1e-12


def _functional(rng, outputs):
    """A random linear functional of a tuple of arrays, as a function of that tuple."""
    w = [rng.standard_normal(np.shape(o)) for o in outputs]
    return lambda outs: sum(anp.sum(wi * oi) for wi, oi in zip(w, outs))


def _compare(fast, ref, args, argnums, rng):
    """Values and gradients (w.r.t. ``argnums``) of ``fast`` and ``ref`` agree."""
    out_ref = ref(*args)
    out_fast = fast(*args)
    for a, b in zip(out_fast, out_ref):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)
    phi = _functional(rng, out_ref)
    for k in argnums:
        g_fast = autograd.grad(lambda *a: phi(fast(*a)), k)(*args)
        g_ref = autograd.grad(lambda *a: phi(ref(*a)), k)(*args)
        assert np.all(np.isfinite(g_fast))
        np.testing.assert_allclose(g_fast, g_ref, rtol=RTOL, atol=ATOL, err_msg=f"argument {k}")


@pytest.mark.parametrize("angle_dims", [(1,), (0, 2), (2, 0, 1)])
@pytest.mark.parametrize("scale", [1e-4, 0.5, 3.0])
def test_angle_features_vjp(angle_dims, scale):
    rng = np.random.default_rng(0)
    m, S = rng.normal(size=3), random_cov(rng, 3, scale)
    _compare(lambda m, S: angle_features(m, S, angle_dims),
             lambda m, S: angle_features_reference(m, S, angle_dims), (m, S), (0, 1), rng)


def test_angle_features_vjp_non_symmetric_input_and_singular():
    """The VJP is that of the formulas as functions of every entry of ``S``."""
    rng = np.random.default_rng(1)
    m = rng.normal(size=4)
    S = rng.normal(size=(4, 4))
    _compare(lambda m, S: angle_features(m, S, [3, 1]),
             lambda m, S: angle_features_reference(m, S, [3, 1]), (m, S), (0, 1), rng)
    _compare(lambda m, S: angle_features(m, S, [1]),
             lambda m, S: angle_features_reference(m, S, [1]), (m, np.zeros((4, 4))), (0, 1), rng)


@pytest.mark.parametrize("U", [1, 2])
@pytest.mark.parametrize("scale", [1e-4, 0.5, 4.0])
def test_squash_vjp(U, scale):
    rng = np.random.default_rng(2)
    mu, S = rng.normal(size=U), random_cov(rng, U, scale)
    C_in = rng.normal(size=(3, U))
    u_max = np.array([2.5, 1.0])[:U]

    def ref(mu, S, C_in):
        M, V, _ = squash_sin_reference(mu, S, u_max)
        return M, V, C_in * sin_gain_reference(mu, S, u_max)[None, :]

    _compare(lambda mu, S, C: squash_moments(mu, S, C, u_max), ref, (mu, S, C_in), (0, 1, 2), rng)
    _compare(lambda mu, S: squash_sin(mu, S, u_max), lambda mu, S: squash_sin_reference(mu, S, u_max),
             (mu, S), (0, 1), rng)
    _compare(lambda mu, S: (sin_gain(mu, S, u_max),),
             lambda mu, S: (sin_gain_reference(mu, S, u_max),), (mu, S), (0, 1), rng)
    # a scalar u_max broadcasts as before
    np.testing.assert_allclose(sin_gain(mu, S, 2.0), sin_gain_reference(mu, S, 2.0), rtol=1e-14)


COSTS = {
    "saturating": lambda: SaturatingCost([0.5, -1.0, 0.2], width=0.7),
    "saturating-tip": lambda: SaturatingCost([0.0, np.pi], 0.5, [[0, 0, 1.0, 0], [0, 0, 0, 1.0]],
                                             angle_dims=[1]),
    "saturating-lowrank": lambda: SaturatingCost([0.0, 1.0, 0.0], 0.5, [[1.0, 1.0, 0.0]]),
    "quadratic": lambda: QuadraticCost([1.0, 0.0, -0.5],
                                       weights=np.array([[2.0, 0.3, 0], [0.3, 1.0, 0.1],
                                                         [0, 0.1, 0.5]])),
}
REFERENCES = {"saturating": saturating_moments_reference, "quadratic": quadratic_moments_reference}


@pytest.mark.parametrize("name", list(COSTS))
@pytest.mark.parametrize("scale", [1e-4, 0.3, 3.0])
def test_cost_feature_moments_vjp(name, scale):
    rng = np.random.default_rng(3)
    cost = COSTS[name]()
    ref_fn = REFERENCES[name.split("-")[0]]
    F = cost.feature_dim
    mz = cost.target_features + rng.normal(size=F)
    S_sym = random_cov(rng, F, scale)
    for Sz in (S_sym, S_sym + 0.05 * scale * rng.normal(size=(F, F))):   # also non-symmetric
        _compare(cost.feature_moments,
                 lambda mz, Sz: ref_fn(mz, Sz, cost.target_features, cost.W), (mz, Sz), (0, 1), rng)


def test_saturating_variance_clipped_at_zero_has_finite_gradient():
    """At a point ``Var[c] = max(e2 - e1^2, 0)`` sits at (or just below) the clip: no NaN."""
    cost = SaturatingCost([0.0, 0.0], width=1.0)
    mz, Sz = np.array([1.0, 0.0]), np.zeros((2, 2))
    for k in (0, 1):
        g = autograd.grad(lambda mz, Sz: sum(cost.feature_moments(mz, Sz)), k)(mz, Sz)
        g_ref = autograd.grad(lambda mz, Sz: sum(saturating_moments_reference(
            mz, Sz, cost.target_features, cost.W)), k)(mz, Sz)
        assert np.all(np.isfinite(g))
        np.testing.assert_allclose(g, g_ref, rtol=RTOL, atol=ATOL)


# ---------------------------------------------------------------------------------------------
# one propagation step and the fused expected return
# ---------------------------------------------------------------------------------------------


def _pendulum(seed=0, n_basis=8, n=40):
    rng = np.random.default_rng(seed)
    model = pendulum_gp(rng, n=n)
    layout = StateLayout.default(2, 1, [1])
    policy = RBFPolicy(3, 1, 2.5, n_basis=n_basis)
    policy.initialize(rng, m=np.zeros(3), S=np.eye(3), target_std=1.0)
    return rng, model, layout, policy


def _grad_check(f_fast, f_ref, x, rtol=1e-8):
    v_fast, g_fast = autograd.value_and_grad(f_fast)(x)
    v_ref, g_ref = autograd.value_and_grad(f_ref)(x)
    assert v_fast == pytest.approx(v_ref, rel=1e-12, abs=1e-14)
    assert np.all(np.isfinite(g_fast))
    np.testing.assert_allclose(g_fast, g_ref, rtol=rtol, atol=rtol * np.abs(g_ref).max())


@pytest.mark.parametrize("given_features", [False, True])
def test_propagate_step_vjp(given_features):
    rng, model, layout, policy = _pendulum()
    m, S = np.array([0.3, 2.5]), random_cov(rng, 2, 0.05)
    out_ref = propagate_reference(m, S, model, policy, layout)
    for a, b in zip(propagate(m, S, model, policy, layout), out_ref):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)
    phi = _functional(rng, out_ref)
    p = policy.get_params()

    def run(prop, feats_fn):
        def f(theta):
            mm, LL = theta[:2], anp.reshape(theta[2:6], (2, 2))
            SS = anp.dot(LL, anp.transpose(LL))
            feats = feats_fn(mm, SS, [1])[:2] if given_features else None
            return phi(prop(mm, SS, model, policy, layout, theta[6:], features=feats))
        return f

    theta = np.concatenate([m, np.linalg.cholesky(S).ravel(), p])
    _grad_check(run(propagate, angle_features), run(propagate_reference, angle_features_reference),
                theta)


class TracedCost(SaturatingCost):
    """A cost without a numpy kernel: the fused rollout must trace it with autograd."""

    def feature_moments(self, mz, Sz):
        mean, var = saturating_moments_reference(mz, Sz, self.target_features, self.W)
        return mean + 0.01 * anp.sum(mz ** 2), var


class ScaledPolicy(LinearPolicy):
    """A policy overriding ``moments``: the fused rollout must call it as a black box."""

    def moments(self, m, S, params=None, prepared=None):
        M, V, C = super().moments(m, S, params=params, prepared=prepared)
        return 0.5 * M, 0.25 * V, 0.5 * C


def _setting(name):
    rng, model, layout, policy = _pendulum()
    cost = SaturatingCost(**PEND_COST)
    if name == "pendulum":
        pass
    elif name == "raw-state-cost":          # the cost's angle dims differ: features not shared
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


@pytest.mark.parametrize("name", ["pendulum", "raw-state-cost", "quadratic", "traced-cost",
                                  "linear-no-angles", "overridden-moments"])
@pytest.mark.parametrize("exploration, discount", [(0.0, 1.0), (-0.3, 0.9)])
def test_fused_expected_return_matches_plain_autograd(name, exploration, discount):
    _, model, layout, policy, cost = _setting(name)
    m0, S0 = np.array([0.1, 0.2]), 1e-2 * np.eye(2)
    args = (model, policy, cost, m0, S0, 12, layout, exploration, discount)
    p = policy.get_params()
    _grad_check(lambda x: expected_return(x, *args), lambda x: expected_return_reference(x, *args),
                p)
    assert expected_return(p, *args) == autograd.value_and_grad(expected_return)(p, *args)[0]


def test_fused_expected_return_several_starts_and_start_gradient():
    rng, model, layout, policy, cost = _setting("pendulum")
    starts = [np.array([0.1, 0.2]), np.array([-0.5, 3.0])]
    covs = [1e-2 * np.eye(2), random_cov(rng, 2, 1e-3, condition=1e6)]
    args = (model, policy, cost, starts, covs, 10, layout, -0.1, 0.95)
    _grad_check(lambda x: expected_return(x, *args), lambda x: expected_return_reference(x, *args),
                policy.get_params())
    # the primitive is differentiable w.r.t. the start as well
    prepared = policy.prepare(policy.get_params())

    def fast(theta):
        LL = anp.reshape(theta[2:], (2, 2))
        return expected_return_start(model, policy, cost, theta[:2], anp.dot(LL, LL.T), 10,
                                     layout, prepared, -0.1, 0.95)

    def ref(theta):
        LL = anp.reshape(theta[2:], (2, 2))
        return expected_return_reference(None, model, policy, cost, theta[:2],
                                         anp.dot(LL, LL.T), 10, layout, -0.1, 0.95)

    theta = np.concatenate([starts[1], np.linalg.cholesky(covs[1]).ravel()])
    _grad_check(fast, ref, theta)


def test_fused_gradient_over_40_steps_matches_finite_differences():
    """The fused primitive on its own against central differences (not only against autograd)."""
    rng, model, layout, policy, cost = _setting("pendulum")
    args = (model, policy, cost, np.zeros(2), 1e-3 * np.eye(2), 40, layout, -0.2, 0.97)
    p = policy.get_params()
    g = autograd.grad(expected_return)(p, *args)
    for _ in range(2):
        v = rng.standard_normal(p.shape)
        v /= np.linalg.norm(v)
        eps = 1e-5
        fd = (expected_return(p + eps * v, *args) - expected_return(p - eps * v, *args)) / (2 * eps)
        assert abs(fd - g @ v) <= 1e-6 * max(abs(fd), np.linalg.norm(g)), (fd, g @ v)


def test_unusual_prepared_structure_falls_back_to_plain_autograd():
    _, model, layout, policy, cost = _setting("pendulum")

    class DictPrepared(RBFPolicy):
        def prepare(self, params):
            Z, beta, ell = super().prepare(params)
            return {"Z": Z, "beta": beta, "ell": ell}

        def _preliminary_moments(self, m, S, prepared):
            return super()._preliminary_moments(m, S, (prepared["Z"], prepared["beta"],
                                                       prepared["ell"]))

    pol = DictPrepared(3, 1, 2.5, n_basis=8)
    pol.set_params(policy.get_params())
    args = (model, pol, cost, np.zeros(2), 1e-2 * np.eye(2), 5, layout)
    ref_args = (model, policy, cost, np.zeros(2), 1e-2 * np.eye(2), 5, layout)
    p = policy.get_params()
    _grad_check(lambda x: expected_return(x, *args), lambda x: expected_return(x, *ref_args), p)


def test_jittered_solve_vjp_includes_the_jitter_scale():
    """The regression ``(A + j tr(A)/n I)^-1 B``: the jitter's dependence on ``A`` is part of the
    VJP (a 1e-10 relative effect, so compared at round-off level)."""
    from pilco_agent._rollout_vjp import (
        _solve_jittered,
        _solve_jittered_backward,
        _solve_psd_reference,
    )
    rng = np.random.default_rng(5)
    A, B = random_cov(rng, 4, 1.0), rng.normal(size=(4, 2))
    gX = rng.normal(size=(4, 2))
    X, Aj = _solve_jittered(A, B)
    gA, gB = _solve_jittered_backward(Aj, X, gX)
    np.testing.assert_allclose(X, _solve_psd_reference(A, B), rtol=1e-14)
    gA_ref = autograd.grad(lambda A: anp.sum(gX * _solve_psd_reference(A, B)))(A)
    gB_ref = autograd.grad(lambda B: anp.sum(gX * _solve_psd_reference(A, B)))(B)
    np.testing.assert_allclose(gA, gA_ref, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(gB, gB_ref, rtol=1e-13, atol=1e-15)


class _OverconfidentLinear(LinearPolicy):
    """A policy whose variance is far too small for its cross-covariance (the inconsistency
    that moment matching of a squashed control can produce), so the control-variance floor of
    the fused step is active."""

    def _preliminary_moments(self, m, S, params):
        mu, V, C = super()._preliminary_moments(m, S, params)
        return mu, 0.05 * V, C


def test_control_variance_floor_keeps_the_joint_psd_and_its_gradient_exact():
    from pilco_agent._rollout_vjp import _floor_control_variance, expected_return_reference
    rng = np.random.default_rng(11)
    model = pendulum_gp(rng)
    lay = StateLayout.default(2, 1, [1])
    policy = _OverconfidentLinear(3, 1, 2.5)
    policy.set_params([0.8, -0.5, 0.3, 0.1])
    m, S = np.array([0.3, 0.5]), random_cov(rng, 2, 0.05)
    # the floor is active here, and the predicted state stays PSD
    m1, S1, mu_u, S_u = propagate(m, S, model, policy, lay)
    assert np.linalg.eigvalsh(S1).min() > 0
    C = np.array([[0.3], [0.1]])
    Sp = np.array([[1.0, 0.2], [0.2, 0.5]])
    X1 = np.linalg.solve(Sp, C)
    floored, active = _floor_control_variance(np.array([[1e-3]]), C, X1)
    assert active and floored[0, 0] == pytest.approx(float(C[:, 0] @ X1[:, 0]))
    assert not _floor_control_variance(np.array([[10.0]]), C, X1)[1]
    # fast (hand-chained VJP) and reference (plain autograd) agree on value and gradient
    cost = SaturatingCost(**PEND_COST)
    args = (model, policy, cost, m, S, 8, lay)
    p = policy.get_params()
    J, g = autograd.value_and_grad(expected_return)(p, *args)
    Jr, gr = autograd.value_and_grad(expected_return_reference)(p, *args)
    assert J == pytest.approx(Jr, rel=1e-10)
    np.testing.assert_allclose(g, gr, rtol=1e-7, atol=1e-10)
