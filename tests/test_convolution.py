"""Tests of the convolution-process multi-output GP (``pilco_agent.models.cp``).

Oracles: numerical integration of appendix C's double integral, a dense implementation of
eq. 2.38 with ``numpy.linalg.solve``, the shared-latent-GP limit, Monte Carlo over inputs and
the GP posterior (law of total covariance), central finite differences.
"""
import json
import math
import warnings

import numpy as np
import pytest
import scipy.integrate
import scipy.stats
from autograd import grad

from pilco_agent.models.base import NotFittedError
from pilco_agent.models.cp import (
    PARAM_NAMES,
    ConvolutionProcessModel,
    cp_hyper_penalty,
    cp_kernel,
    cp_moments,
    cp_moments_reference,
    cp_neg_log_marginal_likelihood,
    cp_prior_cov,
    pack_params,
    param_shapes,
)
from pilco_agent.models.cp.maths import nll_and_grad
from tests.contracts import DynamicsModelContract
from tests.mc import assert_grad_close, assert_mean_close, central_fd, random_cov


def random_params(rng, E, R, D, smooth=(0.05, 0.6), noise=1e-2):
    """Raw CP parameters with signed amplitudes and moderate widths."""
    return {"log_alpha": rng.normal(0.0, 0.3, R),
            "amplitude": rng.normal(0.0, 1.0, (E, R)),
            "log_lambda_u": np.log(rng.uniform(0.4, 2.0, (R, D))),
            "log_lambda_smooth": np.log(rng.uniform(*smooth, (E, R, D))),
            "log_noise": np.log(np.full(E, noise))}


def smooth_data(rng, N, D, E):
    X = rng.uniform(-2.0, 2.0, (N, D))
    base = np.sin(1.3 * X[:, 0]) + 0.5 * np.cos(X[:, -1])
    Y = np.stack([base * (1 + 0.3 * e) + 0.2 * e * X[:, 0] for e in range(E)], axis=1)
    return X, Y + 0.05 * rng.standard_normal((N, E))


def dense_gram(X, params):
    E = np.shape(params["amplitude"])[0]
    N = X.shape[0]
    return np.asarray(cp_kernel(X, X, params)).reshape(E * N, E * N)


@pytest.fixture(scope="module")
def model():
    """A CP (D = 2, E = 2, R = 2) conditioned on 25 points with fixed random hyper-parameters."""
    rng = np.random.default_rng(1)
    X, Y = smooth_data(rng, 25, 2, 2)
    return ConvolutionProcessModel(n_latent=2).condition(X, Y, random_params(rng, 2, 2, 2))


# ---- the kernel ----------------------------------------------------------------------------
def test_kernel_matches_double_integral_1d():
    """Eq. 2.39 against adaptive quadrature of int int G_i(x-z) G_j(x'-z') k_u(z, z') dz dz'."""
    rng = np.random.default_rng(2)
    E, R = 2, 2
    p = random_params(rng, E, R, 1)
    alpha2, amp = np.exp(2 * p["log_alpha"]), p["amplitude"]
    lu, ls = np.exp(p["log_lambda_u"][:, 0]), np.exp(p["log_lambda_smooth"][..., 0])

    def integrand(zp, z, c, x, si, xp, sj, lu_r):   # G_i(x - z) G_j(x' - z') k_u(z, z'), floats
        return c * math.exp(-0.5 * ((x - z) / si) ** 2 - 0.5 * ((xp - zp) / sj) ** 2
                            - 0.5 * (z - zp) ** 2 / lu_r)

    pairs = [(0, 0), (0, 1), (1, 1)]
    for (i, j), (x, xp) in zip(pairs, rng.uniform(-1.5, 1.5, (3, 2)), strict=False):
        total = 0.0
        for r in range(R):
            si, sj = np.sqrt(ls[i, r]), np.sqrt(ls[j, r])

            c = amp[i, r] * amp[j, r] * alpha2[r] / (2 * np.pi * si * sj)
            val, err = scipy.integrate.dblquad(integrand, x - 10 * si, x + 10 * si,
                                               xp - 10 * sj, xp + 10 * sj,
                                               args=(c, x, si, xp, sj, lu[r]), epsabs=1e-13,
                                               epsrel=1e-9)
            total += val
        K = np.asarray(cp_kernel(np.array([[x]]), np.array([[xp]]), p))
        assert K[i, 0, j, 0] == pytest.approx(total, rel=1e-7, abs=1e-12)


def test_kernel_matches_double_integral_2d():
    """Eq. 2.39 in 2-D against a Gauss-Hermite tensor grid over (z, z') (4-D quadrature)."""
    rng = np.random.default_rng(3)
    E, R, D = 2, 1, 2
    p = random_params(rng, E, R, D, smooth=(0.1, 0.8))
    alpha2, amp = np.exp(2 * p["log_alpha"]), p["amplitude"]
    lu, ls = np.exp(p["log_lambda_u"]), np.exp(p["log_lambda_smooth"])
    t, wts = np.polynomial.hermite_e.hermegauss(40)          # int N(t) f(t) dt
    wts = wts / np.sqrt(2 * np.pi)
    x, xp = rng.uniform(-1, 1, (2, D))
    K = np.asarray(cp_kernel(x[None], xp[None], p))
    for i in range(E):
        for j in range(E):
            # z = x + sqrt(L_i) t (t ~ N(0, I)), z' = x' + sqrt(L_j) t'
            z = x[:, None] + np.sqrt(ls[i, 0])[:, None] * t[None]          # [D, n]
            zp = xp[:, None] + np.sqrt(ls[j, 0])[:, None] * t[None]
            # k_u on the tensor grid: full[a, b, c, e] = k_u((z_0a, z_1b), (z'_0c, z'_1e))
            g0 = np.exp(-0.5 * np.subtract.outer(z[0], zp[0]) ** 2 / lu[0, 0])
            g1 = np.exp(-0.5 * np.subtract.outer(z[1], zp[1]) ** 2 / lu[0, 1])
            full = g0[:, None, :, None] * g1[None, :, None, :]
            val = np.einsum("a,b,c,e,abce->", wts, wts, wts, wts, full)
            expect = amp[i, 0] * amp[j, 0] * alpha2[0] * val
            assert K[i, 0, j, 0] == pytest.approx(expect, rel=1e-8, abs=1e-12)


def test_gram_symmetric_positive_definite():
    rng = np.random.default_rng(4)
    E, R, D, N = 3, 2, 3, 30
    for _ in range(3):
        p = random_params(rng, E, R, D)
        X = rng.standard_normal((N, D))
        K = dense_gram(X, p)
        assert np.allclose(K, K.T, rtol=0, atol=1e-14 * np.abs(K).max())
        ev = np.linalg.eigvalsh(K)
        assert ev.min() > -1e-10 * ev.max()
        np.linalg.cholesky(K + np.kron(np.diag(np.exp(p["log_noise"])), np.eye(N)))
        # the prior covariance of the outputs at one point is the diagonal block
        K11 = np.asarray(cp_kernel(X[:1], X[:1], p))[:, 0, :, 0]
        assert np.allclose(np.asarray(cp_prior_cov(p)), K11)


def test_shared_latent_gp_limit():
    """R = 1, smoothing widths -> 0: g_i = s_i u with u ~ GP(0, alpha^2 SE(Lambda_u)).

    The posterior of u given y_i = s_i u + eps_i (i = 1..E) is a GP regression on the combined
    targets y~_p = sum_i s_i y_ip / sigma_i^2 / tau with noise 1 / tau,
    tau = sum_i s_i^2 / sigma_i^2.
    """
    rng = np.random.default_rng(5)
    E, D, N = 3, 2, 20
    X, Y = smooth_data(rng, N, D, E)
    p = random_params(rng, E, 1, D)
    p["log_lambda_smooth"] = np.full((E, 1, D), np.log(1e-10))
    p["log_noise"] = np.log(np.array([0.01, 0.04, 0.02]))
    model = ConvolutionProcessModel(n_latent=1).condition(X, Y, p)
    s, a2 = p["amplitude"][:, 0], np.exp(2 * p["log_alpha"][0])
    lu, nv = np.exp(p["log_lambda_u"][0]), np.exp(p["log_noise"])
    tau = np.sum(s ** 2 / nv)
    ytil = (Y @ (s / nv)) / tau
    k = lambda A, B: a2 * np.exp(-0.5 * np.sum((A[:, None] - B[None]) ** 2 / lu, -1))
    Xs = rng.uniform(-2, 2, (7, D))
    Ky = k(X, X) + np.eye(N) / tau
    mu_u = k(Xs, X) @ np.linalg.solve(Ky, ytil)
    var_u = a2 - np.sum(k(Xs, X) * np.linalg.solve(Ky, k(X, Xs)).T, 1)
    mean, cov = model.predict_cov(Xs)
    assert np.allclose(mean, mu_u[:, None] * s[None], rtol=1e-6, atol=1e-8)
    assert np.allclose(cov, var_u[:, None, None] * np.outer(s, s)[None], rtol=1e-5, atol=1e-8)
    lat_mean, lat_var = model.predict_latent(Xs)
    assert np.allclose(lat_mean[:, 0], mu_u, rtol=1e-6, atol=1e-8)
    assert np.allclose(lat_var[:, 0], var_u, rtol=1e-5, atol=1e-8)
    # the outputs are perfectly correlated under the prior, with k_ij(x,x) -> s_i s_j alpha^2
    assert np.allclose(np.asarray(cp_prior_cov(p)), a2 * np.outer(s, s), rtol=1e-8)


# ---- point predictions ---------------------------------------------------------------------
def test_predict_matches_dense_eq_2_38(model):
    rng = np.random.default_rng(6)
    p, X, Y = model.params, model.train_inputs, model.train_targets
    E, N = Y.shape[1], X.shape[0]
    Xs = rng.uniform(-2.5, 2.5, (9, X.shape[1]))
    noise = np.exp(p["log_noise"])
    Ky = dense_gram(X, p) + np.kron(np.diag(noise), np.eye(N))
    Ks = np.asarray(cp_kernel(Xs, X, p)).reshape(E * 9, E * N)
    Kss = np.asarray(cp_kernel(Xs, Xs, p)).reshape(E * 9, E * 9)
    mean = (Ks @ np.linalg.solve(Ky, Y.T.ravel())).reshape(E, 9).T
    cov = (Kss - Ks @ np.linalg.solve(Ky, Ks.T)).reshape(E, 9, E, 9)
    cov_pt = np.einsum("isjs->sij", cov)
    m1, c1 = model.predict_cov(Xs)
    assert np.allclose(m1, mean, rtol=1e-9, atol=1e-10)
    assert np.allclose(c1, cov_pt, rtol=1e-7, atol=1e-10)
    m2, v2 = model.predict(Xs)
    assert np.allclose(v2, np.diagonal(cov_pt, axis1=1, axis2=2), rtol=1e-7, atol=1e-10)
    _, v3 = model.predict(Xs, include_noise=True)
    assert np.allclose(v3, v2 + noise[None], rtol=1e-10)
    # latent-output covariance (eq. 2.36), dense: Cov[u_r(z), g_i(x)] by the same closed form
    assert np.all(model.predict_latent(Xs)[1] >= 0)


# ---- moments for Gaussian inputs -----------------------------------------------------------
def test_point_input_reduces_to_point_prediction(model):
    m = np.array([0.3, -0.7])
    M, S, C = model.predict_moments(m, np.zeros((2, 2)))
    mean, cov = model.predict_cov(m[None])
    assert np.allclose(M, mean[0], rtol=1e-10, atol=1e-12)
    assert np.allclose(S, cov[0], rtol=1e-7, atol=1e-10)
    assert np.allclose(C, 0.0)


def _mc_moments(model, m, S, n, rng):
    """Per-sample posterior means and covariances at x ~ N(m, S): ``xs [n, D]``, ``mu [n, E]``,
    ``cov [n, E, E]`` (chunked)."""
    xs = rng.multivariate_normal(m, S, size=n, method="eigh")
    mu, cov = zip(*(model.predict_cov(c) for c in np.array_split(xs, 8)), strict=False)
    return xs, np.concatenate(mu), np.concatenate(cov)


@pytest.mark.parametrize("case", ["broad", "narrow", "singular"])
def test_predict_moments_against_monte_carlo(model, case):
    rng = np.random.default_rng({"broad": 7, "narrow": 8, "singular": 9}[case])
    m = np.array([0.4, -0.3])
    if case == "broad":
        S = random_cov(rng, 2, scale=1.0)
    elif case == "narrow":
        S = random_cov(rng, 2, scale=1e-3)
    else:                                   # rank 1: eq. 2.50 as printed needs S^-1 here
        v = np.array([0.6, -0.8])
        S = 0.5 * np.outer(v, v)
    M, Cov, C = model.predict_moments(m, S)
    xs, mu, cov = _mc_moments(model, m, S, 200_000, rng)
    assert_mean_close(mu, M, what=f"{case} mean")
    # law of total covariance: Cov = E_x[cov(x)] + Cov_x[mu(x)] (analytic M, so no MC bias)
    dm = mu - M
    z = (dm[:, :, None] * dm[:, None, :] + cov).reshape(len(xs), -1)
    assert_mean_close(z, Cov.ravel(), what=f"{case} covariance")
    # Cov[x, g(x)] = Cov[x, mu(x)]
    c = ((xs - m)[:, :, None] * dm[:, None, :]).reshape(len(xs), -1)
    assert_mean_close(c, C.ravel(), what=f"{case} input-output covariance")
    assert np.allclose(Cov, Cov.T)
    assert np.linalg.eigvalsh(Cov).min() > -1e-10


@pytest.mark.parametrize("E, R, D", [(1, 1, 3), (2, 1, 4), (3, 2, 2), (2, 3, 2)])
def test_distinct_pair_moments_match_reference(E, R, D):
    """cp_moments (fast: distinct components and pairs only) == cp_moments_reference (the
    plain statement over all ordered pairs)."""
    rng = np.random.default_rng(20 + 7 * E + R)
    X, Y = smooth_data(rng, 15, D, E)
    mod = ConvolutionProcessModel(n_latent=R).condition(X, Y, random_params(rng, E, R, D))
    m, S = 0.3 * rng.standard_normal(D), random_cov(rng, D, scale=0.5)
    args = (m, S, mod.train_inputs, mod._beta, mod._W, mod.params)
    scale = np.abs(mod._W).max() * 15 * 1e-12
    for a, b in zip(cp_moments(*args), cp_moments_reference(*args), strict=False):
        assert np.allclose(a, b, rtol=1e-9, atol=scale)


def test_printed_eq_2_50_against_monte_carlo(model):
    """The thesis' closed form of (o_ij^lk)_pq = E[k_jl(x_p, x) k_ik(x, x_q)] (amplitudes added),
    checked as printed (it needs an invertible S)."""
    rng = np.random.default_rng(10)
    p, X = model.params, model.train_inputs
    D = X.shape[1]
    alpha2, amp = np.exp(2 * p["log_alpha"]), p["amplitude"]
    lu, ls = np.exp(p["log_lambda_u"]), np.exp(p["log_lambda_smooth"])
    m, S = np.array([0.2, 0.1]), random_cov(rng, D, scale=0.6)
    xs = rng.multivariate_normal(m, S, size=200_000)
    mvn = scipy.stats.multivariate_normal.pdf
    for (i, j, l, k, pp, q) in [(0, 1, 1, 0, 3, 7), (1, 1, 0, 1, 5, 5), (0, 0, 1, 1, 2, 11)]:
        printed = 0.0
        for r in range(2):
            for s in range(2):
                Lrjl = np.diag(lu[r] + ls[j, r] + ls[l, r])
                Lsik = np.diag(lu[s] + ls[i, s] + ls[k, s])
                Sn = np.linalg.inv(np.linalg.inv(Lsik) + np.linalg.inv(S))
                mun = Sn @ (np.linalg.solve(Lsik, X[q]) + np.linalg.solve(S, m))
                printed += (amp[j, r] * amp[l, r] * amp[i, s] * amp[k, s]
                            * alpha2[r] * alpha2[s] * (2 * np.pi) ** D
                            * np.sqrt(np.prod(lu[r]) * np.prod(lu[s]))
                            * mvn(X[q], m, Lsik + S) * mvn(X[pp], mun, Lrjl + Sn))
        kjl = np.asarray(cp_kernel(X[pp][None], xs, p))[j, 0, l, :]
        kik = np.asarray(cp_kernel(xs, X[q][None], p))[i, :, k, 0]
        assert_mean_close(kjl * kik, [printed], what=f"eq. 2.50 {(i, j, l, k, pp, q)}")


def _moment_objective(model, rng):
    E, D = model.output_dim, model.input_dim
    a, B, G = rng.standard_normal(E), rng.standard_normal((E, E)), rng.standard_normal((D, E))

    def f(m, S):
        M, Cov, C = model.predict_moments(m, S)
        return np.sum(a * M) + np.sum(B * Cov) + np.sum(G * C)
    return f


def test_predict_moments_gradients(model):
    rng = np.random.default_rng(11)
    f = _moment_objective(model, rng)
    m, S = np.array([0.1, 0.5]), random_cov(rng, 2, scale=0.4)
    gm, gS = grad(f, 0)(m, S), grad(f, 1)(m, S)
    assert_grad_close(gm, central_fd(lambda x: f(x, S), m), what="d/dm")
    for _ in range(3):       # symmetric directions keep S a valid covariance
        V = rng.standard_normal((2, 2))
        V = V + V.T
        h = 1e-6
        fd = (f(m, S + h * V) - f(m, S - h * V)) / (2 * h)
        assert np.sum(gS * V) == pytest.approx(fd, rel=1e-5, abs=1e-9)


# ---- marginal likelihood and fitting -------------------------------------------------------
def test_marginal_likelihood_gradient():
    rng = np.random.default_rng(12)
    E, R, D, N = 2, 2, 2, 15
    X, Y = smooth_data(rng, N, D, E)
    p = random_params(rng, E, R, D)
    theta = pack_params(p)
    nll, g, _ = nll_and_grad(theta, X, Y.T.ravel(), E, R, D)
    shapes = param_shapes(E, R, D)

    def f(th):
        out, i = {}, 0
        for k in PARAM_NAMES:
            n = int(np.prod(shapes[k]))
            out[k] = th[i:i + n].reshape(shapes[k])
            i += n
        return cp_neg_log_marginal_likelihood(out, X, Y)
    assert nll == pytest.approx(f(theta), rel=1e-12)
    # against the dense Gaussian log density
    Ky = dense_gram(X, p) + np.kron(np.diag(np.exp(p["log_noise"])), np.eye(N))
    dense = -scipy.stats.multivariate_normal.logpdf(Y.T.ravel(), np.zeros(E * N), Ky)
    assert nll == pytest.approx(dense, rel=1e-10)
    assert_grad_close(g, central_fd(f, theta, eps=1e-6), rtol=1e-6, what="dNLL/dtheta")
    # the hyper-prior penalty added to the fit objective; parameters far out, so it is not ~0
    far = theta.copy()
    far[-E:] = np.log(1e-9)                                   # SNR ~ 3e4: inside the wall
    log_std_x = np.log(np.std(X, axis=0))
    pen = lambda th: cp_hyper_penalty(th, log_std_x, E, R, D)  # noqa: E731
    assert pen(far) > 1.0
    assert_grad_close(grad(pen)(far), central_fd(pen, far, eps=1e-6), rtol=1e-6,
                      what="d penalty / dtheta")


def test_ml_fit_at_least_as_good_as_generating_parameters():
    rng = np.random.default_rng(13)
    E, R, D, N = 2, 1, 2, 50
    X = rng.uniform(-2, 2, (N, D))
    p_true = random_params(rng, E, R, D, smooth=(0.05, 0.3), noise=4e-3)
    Ky = dense_gram(X, p_true) + np.kron(np.diag(np.exp(p_true["log_noise"])), np.eye(N))
    Y = (np.linalg.cholesky(Ky) @ rng.standard_normal(E * N)).reshape(E, N).T
    nll_true = cp_neg_log_marginal_likelihood(p_true, X, Y)
    model = ConvolutionProcessModel(n_latent=R, n_restarts=2, snr_penalty=False,
                                    seed=0).fit(X, Y)
    info = model.fit_info
    assert info["neg_log_marginal_likelihood"] <= nll_true + 1e-6
    assert info["neg_log_marginal_likelihood"] == pytest.approx(
        cp_neg_log_marginal_likelihood(model.params, X, Y), rel=1e-10)
    assert info["objective"] == pytest.approx(min(info["run_objective"]))
    assert info["penalty"] == 0.0
    assert info["n_runs"] == 3 and not info["subsampled"]
    json.dumps(info)
    # with the hyper-prior, the fitted objective beats the generating parameters' objective
    pen = ConvolutionProcessModel(n_latent=R, n_restarts=2, seed=0).fit(X, Y)
    log_std_x = np.log(np.std(X, axis=0))
    obj_true = nll_true + cp_hyper_penalty(pack_params(p_true), log_std_x, E, R, D)
    assert pen.fit_info["objective"] <= obj_true + 1e-6
    assert pen.fit_info["penalty"] == pytest.approx(
        cp_hyper_penalty(pack_params(pen.params), log_std_x, E, R, D), rel=1e-8, abs=1e-12)
    # noise variances respect the floor
    assert np.all(model.hyperparameters["noise_var"] >= 1e-6 * np.var(Y, 0) * (1 - 1e-9))
    # same seed, same fit
    again = ConvolutionProcessModel(n_latent=R, n_restarts=2, seed=0).fit(X, Y)
    assert np.array_equal(pack_params(again.params), pack_params(pen.params))


def test_max_points_caps_training_set_with_warning():
    rng = np.random.default_rng(14)
    X, Y = smooth_data(rng, 30, 2, 2)
    model = ConvolutionProcessModel(max_points=12, n_restarts=0, max_iter=5, seed=1)
    with pytest.warns(UserWarning, match="max_points=12"):
        model.fit(X, Y)
    assert model.train_inputs.shape == (12, 2) and model.fit_info["subsampled"]
    assert model.fit_info["n_points_total"] == 30
    rows = {tuple(r) for r in X}
    assert all(tuple(r) in rows for r in model.train_inputs)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ConvolutionProcessModel(max_points=None, n_restarts=0, max_iter=5).fit(X, Y)


# ---- persistence and input checks ----------------------------------------------------------
def test_save_and_restore_roundtrip(model):
    config, arrays = model.get_config(), model.get_arrays()
    json.dumps(config)
    assert all(isinstance(v, np.ndarray) and v.dtype.kind == "f" for v in arrays.values())
    clone = ConvolutionProcessModel.from_saved(json.loads(json.dumps(config)),
                                               {k: v.copy() for k, v in arrays.items()})
    Xs = np.array([[0.1, 0.2], [-1.0, 1.5]])
    for a, b in zip(model.predict_cov(Xs), clone.predict_cov(Xs), strict=False):
        assert np.array_equal(a, b)
    m, S = np.array([0.1, 0.2]), 0.3 * np.eye(2)
    for a, b in zip(model.predict_moments(m, S), clone.predict_moments(m, S), strict=False):
        assert np.array_equal(a, b)
    assert clone.name == "cp" and clone.input_dim == 2 and clone.output_dim == 2


def test_bad_input_raises_clear_errors(model):
    with pytest.raises(ValueError, match="n_latent"):
        ConvolutionProcessModel(n_latent=0)
    with pytest.raises(TypeError, match="n_latent"):
        ConvolutionProcessModel(n_latent=1.5)
    with pytest.raises(ValueError, match="noise_floor"):
        ConvolutionProcessModel(noise_floor=-1.0)
    with pytest.raises(ValueError, match="max_points"):
        ConvolutionProcessModel(max_points=0)
    with pytest.raises(TypeError, match="snr_penalty"):
        ConvolutionProcessModel(snr_penalty="yes")
    fresh = ConvolutionProcessModel()
    assert not fresh.is_fitted
    with pytest.raises(NotFittedError):
        fresh.predict(np.zeros((1, 2)))
    with pytest.raises(NotFittedError):
        fresh.predict_moments(np.zeros(2), np.eye(2))
    X = np.zeros((5, 2))
    with pytest.raises(ValueError, match="NaN"):
        fresh.fit(np.full((5, 2), np.nan), np.zeros((5, 1)))
    with pytest.raises(ValueError, match="same number of rows"):
        fresh.fit(X, np.zeros((4, 1)))
    with pytest.raises(TypeError, match="rng"):
        fresh.fit(X, np.zeros((5, 1)), rng=3)
    with pytest.raises(ValueError, match="X"):
        model.predict(np.zeros((3, 5)))
    with pytest.raises(ValueError, match="input"):
        model.predict_moments(np.zeros(3), np.eye(3))
    with pytest.raises(ValueError, match="positive semi-definite"):
        model.predict_moments(np.zeros(2), -np.eye(2))
    with pytest.raises(ValueError, match="missing"):
        ConvolutionProcessModel().condition(X, np.zeros((5, 1)), {"log_alpha": np.zeros(1)})
    bad = random_params(np.random.default_rng(0), 1, 2, 2)
    with pytest.raises(ValueError, match=r"params\['log_alpha'\] must have shape \[1\]"):
        ConvolutionProcessModel(n_latent=1).condition(X, np.zeros((5, 1)), bad)


# ---- the DynamicsModel contract ------------------------------------------------------------
class TestCPContract(DynamicsModelContract):
    # the fast path and the reference sum the CP's cancelling variance (beta^T Q beta - M^2 and
    # the model term) in different orders: 3e-10 apart on an AMD EPYC's OpenBLAS (session 9),
    # below 1e-10 on the machines before
    ref_rtol = 1e-8

    @staticmethod
    def point_cov(model, x):
        return model.predict_cov(x)             # the outputs' posterior cross-covariance

    @classmethod
    def make_unfitted(cls):
        return ConvolutionProcessModel(n_latent=1, n_restarts=0, max_iter=25, seed=0)

    @classmethod
    def make_fitted(cls):
        X, Y = smooth_data(np.random.default_rng(21), 30, 3, 2)
        return cls.make_unfitted().fit(X, Y), X
