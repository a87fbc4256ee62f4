"""The fast engine against the reference maths, and how the engine chooses its kernels.

Every fast piece (angle features, sin squashing with the Stein gain, the two costs, one
propagation step, the fused 40-step expected return) is compared with autograd's gradient of its
reference statement (:mod:`pilco_agent.rollout.maths`, the ``*_reference`` functions), on random
linear functionals of all outputs, with non-symmetric cotangents where an output is a matrix.
Values must agree to round-off, also where the round-off clip of the model input is active. The
kernels the engine runs are declared by the policy and the cost (``squashed_moments``,
``moment_kernel``); a subclass overriding a method is tested to run its own maths.
"""
import autograd
import autograd.numpy as anp
import numpy as np
import pytest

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
from pilco_agent.rollout import StateLayout, expected_return, maths, propagate, rollout
from pilco_agent.rollout.engine import Engine
from pilco_agent.rollout.maths import (
    expected_return_reference,
    propagate_reference,
    rollout_reference,
)
from tests.mc import random_cov
from tests.test_rollout import PEND_COST, SETTINGS, ScaledPolicy, TracedCost, pendulum_gp, setting

RTOL, ATOL = 1e-9, 1e-12


def _functional(rng, outputs):
    """A random linear functional of a tuple of arrays, as a function of that tuple."""
    w = [rng.standard_normal(np.shape(o)) for o in outputs]
    return lambda outs: sum(anp.sum(wi * oi) for wi, oi in zip(w, outs, strict=False))


def _compare(fast, ref, args, argnums, rng):
    """Values and gradients (w.r.t. ``argnums``) of ``fast`` and ``ref`` agree."""
    out_ref = ref(*args)
    out_fast = fast(*args)
    for a, b in zip(out_fast, out_ref, strict=False):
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
    _compare(lambda mu, S: squash_sin(mu, S, u_max),
             lambda mu, S: squash_sin_reference(mu, S, u_max), (mu, S), (0, 1), rng)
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
    for a, b in zip(propagate(m, S, model, policy, layout), out_ref, strict=False):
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


@pytest.mark.parametrize("name", SETTINGS)
@pytest.mark.parametrize("exploration, discount", [(0.0, 1.0), (-0.3, 0.9)])
def test_fused_expected_return_matches_plain_autograd(name, exploration, discount):
    _, model, layout, policy, cost = setting(name)
    m0, S0 = np.array([0.1, 0.2]), 1e-2 * np.eye(2)
    args = (model, policy, cost, m0, S0, 12, layout, exploration, discount)
    p = policy.get_params()
    _grad_check(lambda x: expected_return(x, *args), lambda x: expected_return_reference(x, *args),
                p)
    assert expected_return(p, *args) == autograd.value_and_grad(expected_return)(p, *args)[0]


def test_fused_expected_return_several_starts_and_start_gradient():
    rng, model, layout, policy, cost = setting("pendulum")
    starts = [np.array([0.1, 0.2]), np.array([-0.5, 3.0])]
    covs = [1e-2 * np.eye(2), random_cov(rng, 2, 1e-3, condition=1e6)]
    args = (model, policy, cost, starts, covs, 10, layout, -0.1, 0.95)
    _grad_check(lambda x: expected_return(x, *args), lambda x: expected_return_reference(x, *args),
                policy.get_params())
    # the primitive is differentiable w.r.t. the start as well

    def fast(theta):
        LL = anp.reshape(theta[2:], (2, 2))
        return expected_return(None, model, policy, cost, theta[:2], anp.dot(LL, LL.T), 10,
                               layout, -0.1, 0.95)

    def ref(theta):
        LL = anp.reshape(theta[2:], (2, 2))
        return expected_return_reference(None, model, policy, cost, theta[:2],
                                         anp.dot(LL, LL.T), 10, layout, -0.1, 0.95)

    theta = np.concatenate([starts[1], np.linalg.cholesky(covs[1]).ravel()])
    _grad_check(fast, ref, theta)


def test_fused_gradient_over_40_steps_matches_finite_differences():
    """The fused primitive on its own against central differences (not only against autograd)."""
    rng, model, layout, policy, cost = setting("pendulum")
    args = (model, policy, cost, np.zeros(2), 1e-3 * np.eye(2), 40, layout, -0.2, 0.97)
    p = policy.get_params()
    g = autograd.grad(expected_return)(p, *args)
    for _ in range(2):
        v = rng.standard_normal(p.shape)
        v /= np.linalg.norm(v)
        eps = 1e-5
        fd = (expected_return(p + eps * v, *args) - expected_return(p - eps * v, *args)) / (2 * eps)
        assert abs(fd - g @ v) <= 1e-6 * max(abs(fd), np.linalg.norm(g)), (fd, g @ v)


def test_nested_prepared_structures_run_on_the_engine_and_others_are_refused():
    """``prepare`` may return a dict (or nested tuples/lists/dicts) of arrays: the same engine
    runs, with the same value and gradient; any other structure is a clear ``TypeError``
    (there is no silent second path)."""
    _, model, layout, policy, cost = setting("pendulum")

    class DictPrepared(RBFPolicy):
        def prepare(self, params):
            Z, beta, ell = super().prepare(params)
            return {"Z": Z, "rest": [beta, (ell,)]}

        def _preliminary_moments(self, m, S, prepared):
            return super()._preliminary_moments(
                m, S, (prepared["Z"], prepared["rest"][0], prepared["rest"][1][0]))

    pol = DictPrepared(3, 1, 2.5, n_basis=8)
    pol.set_params(policy.get_params())
    args = (model, pol, cost, np.zeros(2), 1e-2 * np.eye(2), 5, layout)
    ref_args = (model, policy, cost, np.zeros(2), 1e-2 * np.eye(2), 5, layout)
    p = policy.get_params()
    _grad_check(lambda x: expected_return(x, *args), lambda x: expected_return(x, *ref_args), p)

    class OddPrepared(LinearPolicy):
        def prepare(self, params):
            return {"W": object()}

    odd = OddPrepared(3, 1, 2.5)
    with pytest.raises(TypeError, match="must return arrays"):
        expected_return(None, model, odd, cost, np.zeros(2), 1e-2 * np.eye(2), 5, layout)


def test_jittered_solve_vjp_includes_the_jitter_scale():
    """The regression ``(A + j tr(A)/n I)^-1 B``: the jitter's dependence on ``A`` is part of the
    VJP (a 1e-10 relative effect, so compared at round-off level)."""
    from pilco_agent.rollout.engine import _solve_jittered, _solve_jittered_backward
    _solve_psd_reference = maths.solve_psd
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
    from pilco_agent.rollout.engine import _floor_control_variance
    rng = np.random.default_rng(11)
    model = pendulum_gp(rng)
    lay = StateLayout.default(2, 1, [1])
    policy = _OverconfidentLinear(3, 1, 2.5)
    policy.set_params([0.8, -0.5, 0.3, 0.1])
    m, S = np.array([0.3, 0.5]), random_cov(rng, 2, 0.05)
    # the floor is active here, and the predicted state stays PSD
    _, S1, _, _ = propagate(m, S, model, policy, lay)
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


# ---------------------------------------------------------------------------------------------
# the measurement-noise floor: the same in the engine and in the reference
# ---------------------------------------------------------------------------------------------
def test_noise_floor_is_the_same_in_engine_and_reference(monkeypatch):
    """A start that is certain to round-off (variances 1e-12): every predicted state gets
    ``diag(noise_variance / 2)`` in the engine *and* the reference, whose values and gradients
    (w.r.t. the policy and the start) agree; without the floor the step-1 covariance is
    exactly that much smaller (the floor is a constant: it is added, nothing else changes)."""
    from pilco_agent.rollout import engine as engine_mod
    _, model, layout, policy, cost = setting("pendulum")
    floor = 0.5 * model.noise_variance
    m0, S0 = np.array([0.3, 2.0]), np.diag([1e-12, 1e-12])
    H, p = 6, policy.get_params()
    traj = rollout(model, policy, cost, m0, S0, H, layout)
    ref = rollout_reference(model, policy, cost, m0, S0, H, layout)
    np.testing.assert_allclose(traj.covs, ref.covs, rtol=1e-10, atol=1e-16)
    for S in traj.covs[1:]:
        assert np.linalg.eigvalsh(S).min() >= floor.min() * (1 - 1e-9)
    args = (model, policy, cost, m0, S0, H, layout, -0.2, 0.95)
    _grad_check(lambda x: expected_return(x, *args), lambda x: expected_return_reference(x, *args),
                p)

    def start(f):
        return lambda th: f(None, model, policy, cost, th[:2], anp.diag(th[2:]), H, layout)
    _grad_check(start(expected_return), start(expected_return_reference),
                np.array([0.3, 2.0, 1e-12, 1e-12]), rtol=1e-7)
    zero = lambda mdl: np.zeros(2)              # noqa: E731
    monkeypatch.setattr(engine_mod, "state_noise_floor", zero)
    monkeypatch.setattr(maths, "state_noise_floor", zero)
    bare = rollout(model, policy, cost, m0, S0, 1, layout)
    bare_ref = rollout_reference(model, policy, cost, m0, S0, 1, layout)
    np.testing.assert_allclose(traj.covs[1] - bare.covs[1], np.diag(floor), rtol=1e-9, atol=1e-18)
    # atol: round-off relative to the covariance's scale; the reference's variances are the
    # cancelling forms (beta^T Q beta - M^2, 1/2 (A - B) - Es Es^T), 2.6e-17 off here
    np.testing.assert_allclose(bare.covs[1], bare_ref.covs[1], rtol=1e-10,
                               atol=1e-14 * np.abs(bare.covs[1]).max())


def test_noise_floor_refuses_a_broken_noise_variance():
    _, model, layout, policy, cost = setting("pendulum")

    class Negative(type(model)):
        noise_variance = property(lambda self: np.array([1e-4, -1e-4]))
    bad = Negative.from_hyperparameters(model.X, model.Y, model.lengthscales,
                                        model.signal_variance, model.noise_variance)
    with pytest.raises(ValueError, match="Negative.noise_variance must be finite and non-neg"):
        rollout(bad, policy, cost, np.zeros(2), np.eye(2), 2, layout)


# ---------------------------------------------------------------------------------------------
# the kernels are declared by the parts; overriding a method runs the override
# ---------------------------------------------------------------------------------------------
def test_a_policy_overriding_moments_runs_its_own_maths():
    """``ScaledPolicy`` overrides ``moments``: it is not squashed-by-declaration, the engine and
    the reference call its ``moments`` once per step, and the result is its maths (half the
    base policy's control mean), not the base class'."""
    assert LinearPolicy.squashed_moments and RBFPolicy.squashed_moments
    assert ScaledPolicy.squashed_moments is False
    _, model, layout, policy, cost = setting("overridden-moments")
    calls = []

    class Counting(ScaledPolicy):
        def moments(self, m, S, params=None, prepared=None):
            calls.append(1)
            return super().moments(m, S, params=params, prepared=prepared)

    pol = Counting(3, 1, 2.0)
    pol.set_params(policy.get_params())
    plain = LinearPolicy(3, 1, 2.0)
    plain.set_params(policy.get_params())
    m0, S0, H = np.array([0.1, 0.2]), 1e-2 * np.eye(2), 7
    J = expected_return(None, model, pol, cost, m0, S0, H, layout)
    assert len(calls) == H
    J_ref = expected_return_reference(None, model, pol, cost, m0, S0, H, layout)
    assert J == pytest.approx(J_ref, rel=1e-12)
    assert abs(J - expected_return(None, model, plain, cost, m0, S0, H, layout)) > 1e-4
    traj = rollout(model, pol, cost, m0, S0, H, layout)
    mz, Sz, _ = angle_features(m0, S0, [1])
    pi = list(layout.policy_inputs)
    mu_plain = plain.moments(mz[pi], Sz[np.ix_(pi, pi)])[0]
    np.testing.assert_allclose(traj.action_means[0], 0.5 * mu_plain, rtol=1e-12)


def test_declaring_squashed_moments_next_to_an_overridden_moments_is_refused():
    with pytest.raises(TypeError, match="squashed_moments = True"):
        class Contradiction(LinearPolicy):
            squashed_moments = True

            def moments(self, m, S, params=None, prepared=None):
                return super().moments(m, S, params, prepared)


def test_both_policy_paths_compute_the_same_function():
    """A policy declaring ``squashed_moments = False`` (the engine then traces its whole
    ``moments``) and the default (``_preliminary_moments`` traced, the squashing by hand) give
    the same value and gradient."""
    _, model, layout, policy, cost = setting("pendulum")

    class BlackBox(RBFPolicy):
        squashed_moments = False

    box = BlackBox(3, 1, 2.5, n_basis=8)
    assert not Engine(model, box, layout).squashed and Engine(model, policy, layout).squashed
    args = (cost, np.array([0.1, 0.2]), 1e-2 * np.eye(2), 10, layout, -0.2, 0.9)
    _grad_check(lambda x: expected_return(x, model, box, *args),
                lambda x: expected_return(x, model, policy, *args), policy.get_params())


def test_a_cost_overriding_feature_moments_loses_the_inherited_kernel():
    """``TracedCost`` redefines ``feature_moments``: no kernel (the engine traces the override),
    its reference is the override, and the objective is its maths; a subclass that only changes
    settings keeps the kernel."""
    base = SaturatingCost(**PEND_COST)
    traced = TracedCost(**PEND_COST)
    assert base.moment_kernel() is not None and traced.moment_kernel() is None
    rng = np.random.default_rng(4)
    mz, Sz = rng.normal(size=4), random_cov(rng, 4, 0.1)
    assert traced.feature_moments_reference(mz, Sz) == traced.feature_moments(mz, Sz)
    assert traced.feature_moments(mz, Sz)[0] == pytest.approx(
        base.feature_moments(mz, Sz)[0] + 0.01 * np.sum(mz ** 2), rel=1e-12)

    class Wide(SaturatingCost):
        def __init__(self, **kw):
            super().__init__(**{**kw, "width": 2 * kw["width"]})

    wide = Wide(**PEND_COST)
    assert wide.moment_kernel() is not None
    _, model, layout, policy, _ = setting("pendulum")
    m0, S0 = np.array([0.1, 0.2]), 1e-2 * np.eye(2)
    for cost in (traced, wide):
        J = expected_return(None, model, policy, cost, m0, S0, 8, layout)
        assert J == pytest.approx(expected_return_reference(None, model, policy, cost, m0, S0, 8,
                                                            layout), rel=1e-12)
        assert abs(J - expected_return(None, model, policy, base, m0, S0, 8, layout)) > 1e-3


def test_cost_moments_and_features_are_final():
    for name in ("moments", "features"):
        with pytest.raises(TypeError, match=f"overrides Cost.{name}"):
            type("Custom", (SaturatingCost,), {name: lambda self, m, S: (0.0, 0.0)})


def test_engine_refuses_a_cost_of_another_state_dimension():
    _, model, layout, policy, _ = setting("pendulum")
    with pytest.raises(ValueError, match="3-D state but the layout's state is 2-D"):
        expected_return(None, model, policy, SaturatingCost([0.0, 0.0, 0.0]), np.zeros(2),
                        np.eye(2), 3, layout)
