"""Angle features (PILCO's gTrig) and sin squashing against Monte Carlo and finite differences."""
import autograd
import autograd.numpy as anp
import numpy as np
import pytest

from pilco_agent.moments import angle_features, angle_features_point, sin_gain, squash_sin
from tests.mc import (
    assert_cov_close,
    assert_grad_close,
    assert_mean_close,
    central_fd,
    gaussian_samples,
    random_cov,
)

N_MC = 200_000

CASES = {
    "narrow": (np.array([0.3, -1.2, 2.0]), 1e-3),
    "moderate": (np.array([0.5, 2.5, -0.7]), 0.3),
    "broad": (np.array([-1.0, 0.4, 3.0]), 2.0),
}


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("angle_dims", [(1,), (0, 2)])
def test_angle_features_match_monte_carlo(case, angle_dims):
    rng = np.random.default_rng(0)
    m, scale = CASES[case]
    S = random_cov(rng, 3, scale)
    mz, Sz, Cxz = angle_features(m, S, angle_dims)
    x = gaussian_samples(rng, m, S, N_MC)
    z = angle_features_point(x, angle_dims)
    assert mz.shape == (3 + 2 * len(angle_dims),)
    assert_mean_close(z, mz, what="feature mean")
    assert_cov_close(z, z, Sz, what="feature covariance")
    assert_cov_close(x, z, Cxz, what="Cov[x, z]")


def test_angle_features_near_singular_and_zero_covariance():
    rng = np.random.default_rng(1)
    m = np.array([0.1, 1.0])
    S = random_cov(rng, 2, 0.5, condition=1e8)
    mz, Sz, Cxz = angle_features(m, S, [1])
    x = gaussian_samples(rng, m, S, N_MC)
    z = angle_features_point(x, [1])
    assert_mean_close(z, mz)
    assert_cov_close(z, z, Sz)
    assert np.linalg.eigvalsh(Sz).min() > -1e-12
    # S -> 0 recovers the point map
    mz0, Sz0, _ = angle_features(m, np.zeros((2, 2)), [1])
    np.testing.assert_allclose(mz0, angle_features_point(m, [1]), atol=1e-15)
    np.testing.assert_allclose(Sz0, 0.0, atol=1e-15)


def test_angle_features_without_angles_is_identity():
    m, S = np.array([1.0, 2.0]), np.eye(2)
    mz, Sz, C = angle_features(m, S, [])
    assert mz is m and Sz is S and C is S


@pytest.mark.parametrize("U", [1, 2])
@pytest.mark.parametrize("scale", [1e-3, 0.5, 4.0])
def test_squash_sin_matches_monte_carlo(U, scale):
    rng = np.random.default_rng(2)
    mu = rng.normal(size=U)
    S = random_cov(rng, U, scale)
    u_max = np.array([2.5, 1.0])[:U]
    M, V, C = squash_sin(mu, S, u_max)
    a = gaussian_samples(rng, mu, S, N_MC)
    u = u_max * np.sin(a)
    assert np.all(np.abs(u) <= u_max)
    assert_mean_close(u, M)
    assert_cov_close(u, u, V)
    assert_cov_close(a, u, C)
    assert np.all(np.abs(M) <= u_max)


def test_sin_gain_gives_cov_with_a_correlated_variable():
    """Cov[x, u] = Cov[x, a] * gain for x jointly Gaussian with a (Stein's lemma)."""
    rng = np.random.default_rng(3)
    S = random_cov(rng, 3, 0.8)          # joint of (x1, x2, a)
    m = np.array([0.2, -0.5, 0.9])
    s = gaussian_samples(rng, m, S, N_MC)
    u = 2.0 * np.sin(s[:, 2:])
    C = S[:2, 2:] * sin_gain(m[2:], S[2:, 2:], np.array([2.0]))[None, :]
    assert_cov_close(s[:, :2], u, C)


def test_gradients_against_finite_differences():
    rng = np.random.default_rng(4)
    m0 = np.array([0.4, 1.1, -0.3])
    L = np.linalg.cholesky(random_cov(rng, 3, 0.4))
    w = rng.normal(size=(5 + 25 + 15))

    def scalar(theta):
        m = theta[:3]
        Lm = anp.reshape(theta[3:], (3, 3))
        S = anp.dot(Lm, anp.transpose(Lm))
        mz, Sz, C = angle_features(m, S, [1, 2])
        Mu, Vu, Cu = squash_sin(mz[3:5], Sz[3:5, 3:5], np.array([2.5, 1.0]))
        return (anp.dot(w[:5], anp.concatenate([mz[:3], Mu]))
                + anp.sum(w[5:30] * anp.ravel(Sz[:5, :5]))
                + anp.sum(w[30:45] * anp.ravel(C[:, :5])) + anp.sum(Vu * Cu))

    theta = np.concatenate([m0, L.ravel()])
    assert_grad_close(autograd.grad(scalar)(theta), central_fd(scalar, theta))


@pytest.mark.parametrize(("scale", "rtol"), [(0.7, 1e-13), (2e3, 1e-9)],
                         ids=["moderate", "diverging"])
def test_trig_primitive_gradient_matches_autograd_on_the_plain_formulas(scale, rtol):
    """Values and gradients of the fused primitive against the plain formulas, also at a
    diverging prediction's variances (2e3, where sinh(S_ij) overflowed before session 16)."""
    from pilco_agent.moments import _trig_second_moments, _trig_second_moments_reference
    rng = np.random.default_rng(7)
    m = rng.normal(size=3)
    S = random_cov(rng, 3, scale)
    w = [rng.normal(size=s) for s in [(3,), (3,), (3, 3), (3, 3), (3, 3)]]

    def scalar(fn):
        return lambda m, S: sum(anp.sum(wi * oi) for wi, oi in zip(w, fn(m, S), strict=False))

    for arg in (0, 1):
        g_fast = autograd.grad(scalar(_trig_second_moments), arg)(m, S)
        g_ref = autograd.grad(scalar(_trig_second_moments_reference), arg)(m, S)
        assert np.all(np.isfinite(g_fast))
        np.testing.assert_allclose(g_fast, g_ref, rtol=1e-10, atol=1e-12)
    for a, b in zip(_trig_second_moments(m, S), _trig_second_moments_reference(m, S), strict=False):
        np.testing.assert_allclose(a, b, rtol=rtol, atol=1e-15)


@pytest.mark.parametrize("scale", [2e3, 1.3e4])
def test_diverging_predictions_give_finite_moments_that_match_monte_carlo(scale):
    """A diverging model's prediction (angle variances of 1e3-1e4, as a PBP rollout produced in
    session 16): sinh(S_ij) overflows there, and the moments must still be the exact, finite
    ones (sin and cos of a near-uniform angle: means ~0, variances ~1/2)."""
    rng = np.random.default_rng(11)
    m = np.array([9.9, 12.2, -3.0])
    S = random_cov(rng, 3, scale)
    with np.errstate(over="raise", invalid="raise"):
        mz, Sz, Cxz = angle_features(m, S, [0, 1, 2])
        M, V, C = squash_sin(m[:2], S[:2, :2], np.array([2.5, 1.0]))
    for arr in (mz, Sz, Cxz, M, V, C):
        assert np.all(np.isfinite(arr))
    assert np.linalg.eigvalsh(Sz).min() > -1e-9 * scale
    x = gaussian_samples(rng, m, S, N_MC)
    z = angle_features_point(x, [0, 1, 2])
    assert_mean_close(z, mz, what="feature mean")
    assert_cov_close(z, z, Sz, what="feature covariance")
    a = x[:, :2]
    u = np.array([2.5, 1.0]) * np.sin(a)
    assert_mean_close(u, M)
    assert_cov_close(u, u, V)


@pytest.mark.parametrize("scale", [1e-8, 1e-2, 1.0, 50.0, 600.0])
def test_trig_covariances_equal_the_plain_formulas_from_tiny_to_large_variances(scale):
    """The cancellation- and overflow-free form against the textbook one: equal wherever the
    textbook one is accurate (its absolute error is ~1e-16 of its terms, which are O(1))."""
    from pilco_agent.moments import _trig_second_moments, _trig_second_moments_reference
    rng = np.random.default_rng(12)
    m = rng.normal(size=4) * 3
    S = random_cov(rng, 4, scale)
    for a, b in zip(_trig_second_moments(m, S), _trig_second_moments_reference(m, S),
                    strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-14)
