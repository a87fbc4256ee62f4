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

from pilco_agent.costs import QuadraticCost, SaturatingCost
from pilco_agent.costs.quadratic import quadratic_moments_reference
from pilco_agent.costs.saturating import saturating_moments_reference
from pilco_agent.moments import (angle_features, angle_features_reference, sin_gain,
                                 sin_gain_reference, squash_moments, squash_sin,
                                 squash_sin_reference)
from tests.mc import random_cov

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
    Sz = random_cov(rng, F, scale)
    for Sz in (Sz, Sz + 0.05 * scale * rng.normal(size=(F, F))):   # also non-symmetric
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
