"""GPModel and se_moments: Monte Carlo, scikit-learn and finite-difference oracles.

The oracles here are written independently of ``pilco_agent.models.gp``: the kernel, the GP
posterior and the Monte Carlo estimators are plain numpy in this file.
"""
import json

import autograd
import autograd.numpy as anp
import numpy as np
import pytest
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

from pilco_agent.models import NotFittedError
from pilco_agent.models.gp import GPModel, se_moments, se_moments_reference
from tests.contracts import DynamicsModelContract

N_MC = 200_000
N_SE = 5.0          # tolerance in Monte Carlo standard errors


# ---------------------------------------------------------------------------------------------
# independent oracles
# ---------------------------------------------------------------------------------------------
def se_kernel(A, B, ell, sf2):
    d2 = (((A[:, None, :] - B[None, :, :]) / ell) ** 2).sum(-1)
    return sf2 * np.exp(-0.5 * d2)


def posterior(Xs, X, Y, ell, sf2, sn2):
    """Latent GP posterior mean and variance at Xs, [n, E] each (numpy, direct solves)."""
    E = Y.shape[1]
    mean = np.empty((Xs.shape[0], E))
    var = np.empty((Xs.shape[0], E))
    for a in range(E):
        K = se_kernel(X, X, ell[a], sf2[a]) + sn2[a] * np.eye(X.shape[0])
        Ks = se_kernel(X, Xs, ell[a], sf2[a])
        sol = np.linalg.solve(K, Ks)
        mean[:, a] = Ks.T @ np.linalg.solve(K, Y[:, a])
        var[:, a] = sf2[a] - np.sum(Ks * sol, axis=0)
    return mean, var


def sample_gaussian(rng, m, S, n):
    """Samples of N(m, S) that also work for singular S (eigen-decomposition)."""
    w, Vec = np.linalg.eigh(0.5 * (S + S.T))
    root = Vec * np.sqrt(np.clip(w, 0, None))
    return m + rng.standard_normal((n, m.size)) @ root.T


def mc_moments(x, m, f, v=None):
    """MC estimates and standard errors of E[f], Cov[f] (+ diag E[v]) and Cov[x, f]."""
    n = x.shape[0]
    Mh = f.mean(0)
    df = f - Mh
    dx = x - m
    prod = df[:, :, None] * df[:, None, :]
    if v is not None:
        prod = prod + np.einsum("na,ab->nab", v, np.eye(f.shape[1]))
    Vh = prod.mean(0)
    cprod = dx[:, :, None] * df[:, None, :]
    Ch = cprod.mean(0)
    se = lambda z: z.std(0) / np.sqrt(n)
    return (Mh, se(f)), (Vh, se(prod)), (Ch, se(cprod))


def assert_within_se(est, se, value, what, abs_tol=1e-10):
    err = np.abs(np.asarray(value) - est)
    tol = N_SE * se + abs_tol
    assert np.all(err <= tol), f"{what}: max err/tol {np.max(err / tol):.3g}\n{value}\n{est}"


def make_problem(rng, N=20, D=3, E=2):
    X = rng.normal(size=(N, D))
    ell = np.exp(0.3 * rng.normal(size=(E, D)))
    sf2 = np.exp(0.5 * rng.normal(size=E))
    sn2 = 0.05 * sf2
    W = rng.normal(size=(D, E))
    Y = np.sin(X @ W) + 0.1 * rng.normal(size=(N, E))
    return X, Y, ell, sf2, sn2


def covariances(rng, D, ell):
    """Broad, narrow, near-singular and exactly singular input covariances."""
    A = rng.normal(size=(D, D))
    base = A @ A.T / D
    v = rng.normal(size=D)
    s = ell.min()
    return {
        "broad": 4.0 * s ** 2 * base + s ** 2 * np.eye(D),
        "narrow": 1e-4 * base,
        "near_singular": 0.5 * np.outer(v, v) + 1e-10 * np.eye(D),
        "singular": 0.3 * np.outer(v, v) + 0.2 * np.outer(A[0], A[0]),
    }


# ---------------------------------------------------------------------------------------------
# moments against Monte Carlo
# ---------------------------------------------------------------------------------------------
COV_CASES = ["broad", "narrow", "near_singular", "singular"]


@pytest.mark.parametrize("case", COV_CASES)
def test_mean_function_moments_match_monte_carlo(case):
    """iK=None: the deterministic function sum_i beta_ai k_a(X_i, x) (the RBF-policy case)."""
    rng = np.random.default_rng(1)
    N, D, E = 12, 3, 3
    X = rng.normal(size=(N, D))
    beta = rng.normal(size=(E, N))
    ell = np.exp(0.3 * rng.normal(size=(E, D)))
    sf2 = np.exp(0.3 * rng.normal(size=E))
    m = 0.3 * rng.normal(size=D)
    S = covariances(rng, D, ell)[case]
    M, V, C = se_moments(m, S, X, beta, ell, sf2)
    x = sample_gaussian(np.random.default_rng(2), m, S, N_MC)
    f = np.stack([se_kernel(x, X, ell[a], sf2[a]) @ beta[a] for a in range(E)], axis=1)
    (Mh, sM), (Vh, sV), (Ch, sC) = mc_moments(x, m, f)
    assert_within_se(Mh, sM, M, f"M ({case})")
    assert_within_se(Vh, sV, V, f"V ({case})")
    assert_within_se(Ch, sC, C, f"C ({case})")
    np.testing.assert_allclose(V, V.T, atol=1e-14)


@pytest.mark.parametrize("case", COV_CASES)
def test_gp_predict_moments_match_monte_carlo(case):
    """With iK: E_x[mu(x)], Cov = Cov_x[mu(x)] + E_x[diag var(x)], C = Cov[x, mu(x)]."""
    rng = np.random.default_rng(3)
    X, Y, ell, sf2, sn2 = make_problem(rng)
    model = GPModel.from_hyperparameters(X, Y, ell, sf2, sn2)
    m = X.mean(0) + 0.2 * rng.normal(size=X.shape[1])
    S = covariances(rng, X.shape[1], ell)[case]
    M, V, C = model.predict_moments(m, S)
    x = sample_gaussian(np.random.default_rng(4), m, S, N_MC)
    mu, var = posterior(x, X, Y, ell, sf2, sn2)
    (Mh, sM), (Vh, sV), (Ch, sC) = mc_moments(x, m, mu, var)
    assert_within_se(Mh, sM, M, f"M ({case})")
    assert_within_se(Vh, sV, V, f"V ({case})")
    assert_within_se(Ch, sC, C, f"C ({case})")
    np.testing.assert_allclose(V, V.T, atol=1e-14)
    assert np.linalg.eigvalsh(V).min() > -1e-12


def test_monte_carlo_check_rejects_the_printed_typos():
    """The MC tolerance is tight enough to reject eq. 2.23 as printed (Q times det(R)^(+1/2)
    instead of det(R)^(-1/2)) and eq. 2.31 as printed (tr(iK) instead of tr(iK Q))."""
    rng = np.random.default_rng(5)
    X, Y, ell, sf2, sn2 = make_problem(rng)
    model = GPModel.from_hyperparameters(X, Y, ell, sf2, sn2)
    m = X.mean(0)
    S = covariances(rng, X.shape[1], ell)["broad"]
    M, V, _ = model.predict_moments(m, S)
    x = sample_gaussian(np.random.default_rng(6), m, S, N_MC)
    mu, var = posterior(x, X, Y, ell, sf2, sn2)
    _, (Vh, sV), _ = mc_moments(x, m, mu, var)
    assert_within_se(Vh[0, 0], sV[0, 0], V[0, 0], "correct V_00")
    det_R = np.linalg.det(S @ np.diag(2 / ell[0] ** 2) + np.eye(X.shape[1]))
    # V_00 + M_0^2 - sf2_0 = beta^T Q beta - tr(iK Q) is linear in Q; the typo scales Q by det R
    printed_223 = V[0, 0] + (det_R - 1) * (V[0, 0] + M[0] ** 2 - sf2[0])
    K = se_kernel(X, X, ell[0], sf2[0]) + sn2[0] * np.eye(X.shape[0])
    iK = np.linalg.inv(K)
    # printed eq. 2.31: alpha^2 - tr(iK) + beta^T Q beta - M^2; with the exact moments of the
    # mean function (iK=None) beta^T Q beta - M^2 is available without the trace term
    beta = np.linalg.solve(K, Y[:, 0])
    _, Vmean, _ = se_moments(m, S, X, beta[None], ell[:1], sf2[:1])
    printed_231 = sf2[0] - np.trace(iK) + Vmean[0, 0]
    for wrong, what in ((printed_223, "printed eq. 2.23"), (printed_231, "printed eq. 2.31")):
        with pytest.raises(AssertionError):
            assert_within_se(Vh[0, 0], sV[0, 0], wrong, what)


# ---------------------------------------------------------------------------------------------
# point predictions
# ---------------------------------------------------------------------------------------------
def test_point_predictions_equal_sklearn():
    rng = np.random.default_rng(7)
    X, Y, ell, sf2, sn2 = make_problem(rng, N=30, D=4, E=2)
    model = GPModel.from_hyperparameters(X, Y, ell, sf2, sn2)
    Xs = rng.normal(size=(50, 4))
    mean, var = model.predict(Xs, include_noise=True)
    mean_f, var_f = model.predict(Xs)
    for a in range(2):
        kern = (ConstantKernel(sf2[a], constant_value_bounds="fixed")
                * RBF(ell[a], length_scale_bounds="fixed")
                + WhiteKernel(sn2[a], noise_level_bounds="fixed"))
        gpr = GaussianProcessRegressor(kern, alpha=0.0, optimizer=None, normalize_y=False)
        gpr.fit(X, Y[:, a])
        mu, sd = gpr.predict(Xs, return_std=True)
        np.testing.assert_allclose(mean[:, a], mu, rtol=0, atol=1e-8)
        np.testing.assert_allclose(var[:, a], sd ** 2, rtol=0, atol=1e-8)   # sklearn adds noise
        np.testing.assert_allclose(var_f[:, a], sd ** 2 - sn2[a], rtol=0, atol=1e-8)
    np.testing.assert_array_equal(mean, mean_f)


def test_zero_input_covariance_recovers_point_predictions():
    rng = np.random.default_rng(8)
    X, Y, ell, sf2, sn2 = make_problem(rng)
    model = GPModel.from_hyperparameters(X, Y, ell, sf2, sn2)
    m = rng.normal(size=3)
    mean, var = model.predict(m[None])
    for scale in (0.0, 1e-12):
        M, V, C = model.predict_moments(m, scale * np.eye(3))
        np.testing.assert_allclose(M, mean[0], rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(V, np.diag(var[0]), rtol=1e-7, atol=1e-10)
        np.testing.assert_allclose(C, 0.0, atol=1e-10)


# ---------------------------------------------------------------------------------------------
# gradients
# ---------------------------------------------------------------------------------------------
def _weights(rng, E, D):
    return rng.normal(size=E), rng.normal(size=(E, E)), rng.normal(size=(D, E))


def _scalar(outputs, w):
    M, V, C = outputs
    return anp.sum(w[0] * M) + anp.sum(w[1] * V) + anp.sum(w[2] * C)


def _fd(f, x, h, sym=False):
    """Central finite differences of scalar f at array x (symmetric perturbation if sym)."""
    g = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        if sym and idx[0] > idx[1]:
            continue
        d = np.zeros_like(x)
        d[idx] = h
        if sym:
            d[idx[::-1]] = h
        val = (f(x + d) - f(x - d)) / (2 * h)
        if sym and idx[0] != idx[1]:
            g[idx] = g[idx[::-1]] = val / 2
        else:
            g[idx] = val
    return g


def _rel_err(a, b):
    return np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300)


@pytest.mark.parametrize("case", ["broad", "near_singular"])
def test_predict_moments_gradients_match_finite_differences(case):
    rng = np.random.default_rng(9)
    X, Y, ell, sf2, sn2 = make_problem(rng, N=15)
    model = GPModel.from_hyperparameters(X, Y, ell, sf2, sn2)
    m = X.mean(0) + 0.3 * rng.normal(size=3)
    S = covariances(rng, 3, ell)[case]
    w = _weights(rng, 2, 3)
    f_m = lambda mm: _scalar(model.predict_moments(mm, S), w)
    f_S = lambda SS: _scalar(model.predict_moments(m, SS), w)
    # finite differences straight on se_moments: a perturbation of a near-singular S may leave
    # the PSD cone, which predict_moments' input check (rightly) rejects
    f_S_raw = lambda SS: _scalar(se_moments(m, SS, model.X, model.beta, model.lengthscales,
                                            model.signal_variance, model.iK), w)
    g_m = autograd.grad(f_m)(m)
    g_S = autograd.grad(f_S)(S)
    assert _rel_err(g_m, _fd(f_m, m, 1e-5)) < 1e-5
    assert _rel_err(g_S, _fd(f_S_raw, S, 1e-5, sym=True)) < 1e-5
    np.testing.assert_allclose(g_S, g_S.T, atol=1e-14)


@pytest.mark.parametrize("with_iK", [False, True])
def test_se_moments_parameter_gradients_match_finite_differences(with_iK):
    """Gradients w.r.t. X, beta, lengthscales, signal_variance (RBF-policy parameters)."""
    rng = np.random.default_rng(10)
    N, D, E = 8, 3, 2
    X = rng.normal(size=(N, D))
    beta = rng.normal(size=(E, N))
    ell = np.exp(0.3 * rng.normal(size=(E, D)))
    sf2 = np.exp(0.3 * rng.normal(size=E))
    iK = None
    if with_iK:
        iK = np.stack([np.linalg.inv(se_kernel(X, X, ell[a], sf2[a]) + 0.1 * np.eye(N))
                       for a in range(E)])
    m = 0.2 * rng.normal(size=D)
    S = covariances(rng, D, ell)["broad"]
    w = _weights(rng, E, D)
    args = [m, S, X, beta, ell, sf2, iK]
    for argnum in (2, 3, 4, 5):
        def f(v, argnum=argnum):
            a = list(args)
            a[argnum] = v
            return _scalar(se_moments(*a), w)
        g = autograd.grad(f)(args[argnum])
        assert _rel_err(g, _fd(f, args[argnum], 1e-5)) < 1e-5, f"argnum {argnum}"


@pytest.mark.parametrize("with_iK", [False, True])
def test_custom_vjp_matches_autograd_reference(with_iK):
    """se_moments' hand-written VJP against autograd's trace of se_moments_reference."""
    rng = np.random.default_rng(11)
    N, D, E = 25, 4, 3
    X = rng.normal(size=(N, D))
    beta = rng.normal(size=(E, N))
    ell = np.exp(0.3 * rng.normal(size=(E, D)))
    sf2 = np.exp(0.3 * rng.normal(size=E))
    iK = None
    if with_iK:
        iK = np.stack([np.linalg.inv(se_kernel(X, X, ell[a], sf2[a]) + 0.1 * np.eye(N))
                       for a in range(E)])
    m = 0.2 * rng.normal(size=D)
    for S in covariances(rng, D, ell).values():
        args = (m, S, X, beta, ell, sf2, iK)
        w = _weights(rng, E, D)
        for fast, ref in zip(se_moments(*args), se_moments_reference(*args), strict=False):
            np.testing.assert_allclose(fast, ref, rtol=1e-10, atol=1e-12)
        argnums = tuple(range(7 if with_iK else 6))
        g_fast = autograd.grad(lambda *a, w=w: _scalar(se_moments(*a), w), argnums)(*args)
        g_ref = autograd.grad(lambda *a, w=w: _scalar(se_moments_reference(*a), w),
                              argnums)(*args)
        for k, (a, b) in enumerate(zip(g_fast, g_ref, strict=False)):
            assert _rel_err(a, b) < 1e-9, f"argnum {k}"


def test_gradient_through_two_chained_steps():
    """The primitive composes: gradient of a 2-step propagation matches finite differences."""
    rng = np.random.default_rng(12)
    X, Y, ell, sf2, sn2 = make_problem(rng, N=15, D=2, E=2)
    model = GPModel.from_hyperparameters(X, Y, ell, sf2, sn2)

    def two_steps(m0):
        S0 = 0.1 * np.eye(2)
        M, V, C = model.predict_moments(m0, S0)
        m1 = m0 + M
        S1 = S0 + V + C + anp.transpose(C)
        M2, V2, _ = model.predict_moments(m1, S1)
        return anp.sum(M2) + anp.sum(V2)

    m0 = np.array([0.1, -0.2])
    assert _rel_err(autograd.grad(two_steps)(m0), _fd(two_steps, m0, 1e-5)) < 1e-5


# ---------------------------------------------------------------------------------------------
# fitting
# ---------------------------------------------------------------------------------------------
def _known_data(rng, N=80, noise=0.1):
    X = rng.uniform(-3, 3, size=(N, 2))
    Y = np.stack([np.sin(X[:, 0]), 0.5 * np.cos(0.5 * X[:, 0])], axis=1)
    return X, Y + noise * rng.normal(size=Y.shape)


def test_fit_recovers_reasonable_hyperparameters():
    rng = np.random.default_rng(13)
    X, Y = _known_data(rng)
    model = GPModel(n_restarts=1, seed=0).fit(X, Y)
    ell, sn2 = model.lengthscales, model.noise_variance
    assert np.all(ell[:, 1] > 3 * ell[:, 0])            # x_1 is irrelevant
    assert 0.4 < ell[0, 0] < 3.0                        # sin(x): length-scale ~ 1
    np.testing.assert_allclose(sn2, 0.01, rtol=0.6)     # true noise variance 0.01
    assert np.all(np.isfinite(model.fit_info["nlml"]))
    Xs = rng.uniform(-2.5, 2.5, size=(200, 2))
    mean, _ = model.predict(Xs)
    assert np.sqrt(np.mean((mean[:, 0] - np.sin(Xs[:, 0])) ** 2)) < 0.06
    json.dumps(model.fit_info)                          # JSON-able


def test_restarts_never_make_the_objective_worse():
    rng = np.random.default_rng(14)
    X, Y = _known_data(rng, N=40, noise=0.3)
    base = GPModel(n_restarts=0, max_iter=15, seed=1).fit(X, Y)
    more = GPModel(n_restarts=4, max_iter=15, seed=1).fit(X, Y)
    for a in range(2):
        assert more.fit_info["objective"][a] <= base.fit_info["objective"][a] + 1e-12
        assert more.fit_info["objective"][a] == min(more.fit_info["objective_per_run"][a])
        assert len(more.fit_info["objective_per_run"][a]) == 5


def test_snr_penalty_bounds_signal_to_noise_ratio():
    rng = np.random.default_rng(15)
    X = rng.uniform(-3, 3, size=(40, 1))
    Y = np.sin(X)                                        # noise-free
    pen = GPModel(n_restarts=0, seed=0).fit(X, Y)
    free = GPModel(n_restarts=0, seed=0, snr_penalty=False).fit(X, Y)
    snr = lambda mdl: np.sqrt(mdl.signal_variance / mdl.noise_variance)[0]
    assert snr(pen) < 1000
    assert snr(free) > snr(pen)


def test_duplicates_and_constant_targets_do_not_crash():
    rng = np.random.default_rng(16)
    X0 = rng.normal(size=(10, 2))
    X = np.concatenate([X0, X0, X0 + 1e-13, X0[:1].repeat(5, 0)])
    Y = np.stack([np.sin(X[:, 0]), np.full(X.shape[0], 0.7), np.zeros(X.shape[0])], axis=1)
    model = GPModel(n_restarts=1, seed=0).fit(X, Y)
    mean, var = model.predict(X0)
    assert np.all(np.isfinite(mean)) and np.all(var >= 0)
    np.testing.assert_allclose(mean[:, 1], 0.7, atol=0.05)
    np.testing.assert_allclose(mean[:, 2], 0.0, atol=1e-8)
    M, V, C = model.predict_moments(X0[0], 0.01 * np.eye(2))
    assert np.all(np.isfinite(M)) and np.all(np.isfinite(V)) and np.all(np.isfinite(C))
    assert np.linalg.eigvalsh(V).min() > -1e-10
    # exact duplicates with zero noise need the robust Cholesky's jitter
    tight = GPModel.from_hyperparameters(X, Y[:, :1], np.ones((1, 2)), [1.0], [0.0])
    assert tight.fit_info["jitter_escalations"] > 0
    assert np.all(np.isfinite(tight.predict(X0)[0]))


# ---------------------------------------------------------------------------------------------
# errors and persistence
# ---------------------------------------------------------------------------------------------
def test_bad_inputs_raise_clear_errors():
    rng = np.random.default_rng(17)
    X, Y, ell, sf2, sn2 = make_problem(rng)
    with pytest.raises(NotFittedError):
        GPModel().predict(X)
    with pytest.raises(NotFittedError):
        GPModel().predict_moments(np.zeros(3), np.eye(3))
    Xn = X.copy()
    Xn[0, 0] = np.nan
    with pytest.raises(ValueError, match="X contains NaN"):
        GPModel().fit(Xn, Y)
    Yn = Y.copy()
    Yn[1, 1] = np.inf
    with pytest.raises(ValueError, match="Y contains NaN"):
        GPModel().fit(X, Yn)
    with pytest.raises(ValueError, match="same number of rows"):
        GPModel().fit(X, Y[:-1])
    with pytest.raises(ValueError, match="lengthscales"):
        GPModel.from_hyperparameters(X, Y, ell[:, :2], sf2, sn2)
    with pytest.raises(ValueError, match="lengthscales must be positive"):
        GPModel.from_hyperparameters(X, Y, -ell, sf2, sn2)
    with pytest.raises(ValueError):
        GPModel(n_restarts=-1)
    model = GPModel.from_hyperparameters(X, Y, ell, sf2, sn2)
    with pytest.raises(ValueError, match="positive semi-definite"):
        model.predict_moments(np.zeros(3), np.diag([1.0, -0.5, 1.0]))
    with pytest.raises(ValueError, match="symmetric"):
        model.predict_moments(np.zeros(3), np.array([[1, 0.5, 0], [0, 1, 0], [0, 0, 1.0]]))
    with pytest.raises(ValueError, match="shape"):
        model.predict_moments(np.zeros(2), np.eye(2))
    with pytest.raises(ValueError, match="NaN"):
        model.predict_moments(np.array([0, np.nan, 0]), np.eye(3))
    with pytest.raises(ValueError, match="X must have shape"):
        model.predict(np.zeros((4, 2)))
    with pytest.raises(TypeError, match="rng"):
        GPModel().fit(X, Y, rng=3)


def test_save_round_trip_gives_identical_predictions(tmp_path):
    rng = np.random.default_rng(18)
    X, Y = _known_data(rng, N=30)
    model = GPModel(n_restarts=0, max_iter=30, seed=3).fit(X, Y)
    path = tmp_path / "gp.npz"
    np.savez(path, **model.get_arrays())
    config = json.loads(json.dumps(model.get_config()))
    with np.load(path, allow_pickle=False) as data:
        loaded = GPModel.from_saved(config, dict(data))
    Xs = rng.normal(size=(20, 2))
    for a, b in zip(model.predict(Xs), loaded.predict(Xs), strict=False):
        np.testing.assert_array_equal(a, b)
    m, S = np.array([0.1, 0.2]), np.array([[0.3, 0.1], [0.1, 0.2]])
    for a, b in zip(model.predict_moments(m, S), loaded.predict_moments(m, S), strict=False):
        np.testing.assert_array_equal(a, b)
    assert loaded.get_config() == model.get_config()
    assert loaded.name == "gp"


def test_traced_calls_do_not_leak_forward_caches():
    from pilco_agent.models.gp import fast as gp_fast

    rng = np.random.default_rng(19)
    X, Y, ell, sf2, sn2 = make_problem(rng, N=10)
    model = GPModel.from_hyperparameters(X, Y, ell, sf2, sn2)
    f = lambda mm: anp.sum(model.predict_moments(mm, 0.1 * np.eye(3))[1])
    for _ in range(3):
        autograd.grad(f)(np.zeros(3))
        autograd.value_and_grad(f)(np.ones(3))
    model.predict_moments(np.zeros(3), np.eye(3))
    assert getattr(gp_fast.se_moments.fused.slot, "pending", None) is None


# ---------------------------------------------------------------------------------------------
# the DynamicsModel contract
# ---------------------------------------------------------------------------------------------
class TestGPContract(DynamicsModelContract):
    @classmethod
    def make_unfitted(cls):
        return GPModel(n_restarts=0, max_iter=30, seed=0)

    @classmethod
    def make_fitted(cls):
        X, Y = _known_data(np.random.default_rng(20), N=40)
        X = np.column_stack([X, 0.5 * X[:, 0] - X[:, 1]])
        return cls.make_unfitted().fit(X, Y), X


def test_moment_kernel_is_predict_moments_and_an_override_is_traced():
    """The engine's numpy kernels give predict_moments' values and its VJP; a subclass that
    changes the moments without its own kernel has none (the engine then traces it)."""
    rng = np.random.default_rng(5)
    X, Y = make_problem(rng)[:2]
    gp = GPModel(n_restarts=0, max_iter=30, seed=0).fit(X, Y)
    m, S = X.mean(axis=0), covariances(rng, X.shape[1], np.ones(X.shape[1]))["broad"]
    forward, backward = gp.moment_kernel()
    M, V, C, cache = forward(m, S, True)
    for a, b in zip((M, V, C), gp.predict_moments(m, S), strict=True):
        np.testing.assert_array_equal(a, b)
    gM, gV, gC = rng.standard_normal(M.shape), rng.standard_normal(V.shape), \
        rng.standard_normal(C.shape)

    def scalar(m, S):
        M, V, C = gp.predict_moments(m, S)
        return anp.sum(M * gM) + anp.sum(V * gV) + anp.sum(C * gC)
    gm, gS = backward(cache, gM, gV, gC)
    np.testing.assert_allclose(gm, autograd.grad(scalar, 0)(m, S), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(gS, autograd.grad(scalar, 1)(m, S), rtol=1e-12, atol=1e-15)

    class Shifted(GPModel):
        def predict_moments(self, m, S):
            M, V, C = super().predict_moments(m, S)
            return M + 1.0, V, C
    assert Shifted().moment_kernel() is None


def test_fit_in_worker_processes_gives_the_serial_fit_bit_for_bit(monkeypatch):
    """Above ``parallel_fit_min_points`` the (output, start) runs go to worker processes;
    the restarts are drawn in the caller, so the hyper-parameters must not depend on the
    worker count (fails if a worker draws its own start). Whether a sum depends on memory
    alignment shows only at some data and allocator states (an einsum in the likelihood did,
    on 150 pendulum transitions of ``benchmarks/bench_gp_fit.py``): not reliably testable."""
    import gymnasium as gym

    import pilco_agent  # noqa: F401  (registers the envs)
    env = gym.make("pilco/PendulumODE-v0")
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    X, Y = [], []
    for _ in range(GPModel.parallel_fit_min_points + 10):
        u = rng.uniform(-2.5, 2.5, 1)
        nxt, _, terminated, truncated, _ = env.step(u)
        X.append(np.r_[obs[0], np.sin(obs[1]), np.cos(obs[1]), u])
        Y.append(nxt - obs)
        obs = env.reset()[0] if terminated or truncated else nxt
    X, Y = np.array(X), np.array(Y)
    fits = {}
    for jobs in ("1", "2"):
        monkeypatch.setenv("PILCO_N_JOBS", jobs)
        fits[jobs] = GPModel().fit(X, Y, rng=np.random.default_rng(3))
    assert fits["1"].fit_info["fit_workers"] == 1 and fits["2"].fit_info["fit_workers"] == 2
    for name in ("lengthscales", "signal_variance", "noise_variance"):
        np.testing.assert_array_equal(getattr(fits["1"], name), getattr(fits["2"], name))
    assert fits["1"].fit_info["objective_per_run"] == fits["2"].fit_info["objective_per_run"]



# ---------------------------------------------------------------------------------------------
# the variance without cancellation (session 9): large basis weights, a narrow input
# ---------------------------------------------------------------------------------------------
def _policy_like_case(seed=0, s_scale=1e-5):
    """An RBF policy's regime (the seed-4 pendulum run of session 8): 12 clustered centres,
    weights beta = (K + 1e-4 I)^-1 y of size 1e3-1e4 for targets of size 1, a narrow input
    distribution. Two outputs, so that the cross pair (a != b) is covered too."""
    rng = np.random.default_rng(seed)
    N, D, E = 12, 3, 2
    X = 0.3 * rng.standard_normal((N, D))
    ell = np.array([[1.9, 4.3, 10.7], [2.5, 3.0, 8.0]])
    beta = np.stack([np.linalg.solve(se_kernel(X, X, ell[a], 1.0) + 1e-4 * np.eye(N),
                                     2.0 * rng.standard_normal(N)) for a in range(E)])
    A = rng.standard_normal((D, D))
    S = s_scale * (A @ A.T + 0.1 * np.eye(D))
    m = X.mean(axis=0) + 0.05 * rng.standard_normal(D)
    return m, S, X, beta, ell, np.ones(E)


def _mean_function_variance_mp(m, S, X, beta, ell, digits=50):
    """Var[f(x)] of f = sum_i beta_ai k_a(X_i, x) at ``digits`` digits (mpmath): each
    E[k_a(X_i, x) k_b(X_j, x)] by completing the square in x (an independent derivation:
    product of two Gaussians in x, then its expectation under N(m, S))."""
    import mpmath as mp

    mp.mp.dps = digits
    E, D = ell.shape
    N = X.shape[0]
    mm, SS = mp.matrix(m.tolist()), mp.matrix(S.tolist())
    Xs = [mp.matrix(X[i].tolist()) for i in range(N)]
    I = mp.eye(D)

    def gauss_mean(P, c):
        """E[exp(-1/2 (x - c)^T P (x - c))], x ~ N(m, S)."""
        d = mm - c
        quad = (d.T * mp.inverse(mp.inverse(P) + SS) * d)[0]
        return mp.det(I + SS * P) ** -0.5 * mp.exp(-0.5 * quad)

    iL = [mp.diag([mp.mpf(1) / mp.mpf(float(v)) ** 2 for v in ell[a]]) for a in range(E)]
    M = [mp.fsum(mp.mpf(float(beta[a, i])) * gauss_mean(iL[a], Xs[i]) for i in range(N))
         for a in range(E)]
    V = np.empty((E, E))
    for a in range(E):
        for b in range(E):
            P = iL[a] + iL[b]
            iP = mp.inverse(P)
            total = mp.mpf(0)
            for i in range(N):
                for j in range(N):
                    c = iP * (iL[a] * Xs[i] + iL[b] * Xs[j])
                    kappa = ((Xs[i].T * iL[a] * Xs[i])[0] + (Xs[j].T * iL[b] * Xs[j])[0]
                             - (c.T * P * c)[0])
                    total += (mp.mpf(float(beta[a, i])) * mp.mpf(float(beta[b, j]))
                              * mp.exp(-0.5 * kappa) * gauss_mean(P, c))
            V[a, b] = float(total - M[a] * M[b])
    return V


@pytest.mark.parametrize("s_scale", [1e-5, 1e-2])
def test_variance_of_large_weights_matches_50_digit_arithmetic(s_scale):
    """V = beta^T Q beta - M^2 loses 5+ digits to cancellation here (its terms are 1e6-1e9
    times V); se_moments must keep 10. Session 8's pendulum searches failed on this noise."""
    m, S, X, beta, ell, sf2 = _policy_like_case(0, s_scale)
    _, V, _ = se_moments(m, S, X, beta, ell, sf2)
    V_exact = _mean_function_variance_mp(m, S, X, beta, ell)
    big = np.abs(beta) @ se_kernel(X, X, ell[0], 1.0) @ np.abs(beta).T
    assert big.max() / np.abs(V_exact).max() > 1e5         # the cancellation is there
    np.testing.assert_allclose(V, V_exact, rtol=1e-10, atol=1e-10 * np.abs(V_exact).max())


def test_variance_is_smooth_in_the_input_mean_at_round_off_scale():
    """Along m + t d with |t| <= 4e-6 the variance is a quadratic in t up to round-off
    (relative residual 1e-12, against 1e-6 and more for the cancelling form)."""
    m, S, X, beta, ell, sf2 = _policy_like_case(1)
    d = np.random.default_rng(2).standard_normal(m.size)
    ts = np.linspace(-4e-6, 4e-6, 9)
    V = np.array([se_moments(m + t * d, S, X, beta, ell, sf2)[1].ravel() for t in ts])
    fit = np.vstack([np.ones_like(ts), ts, ts ** 2]).T
    resid = V - fit @ np.linalg.lstsq(fit, V, rcond=None)[0]
    assert np.max(np.abs(resid)) <= 1e-10 * np.max(np.abs(V))


def _gp_variance_mp(m, S, X, ell, sf2, sn2, digits=50):
    """E_x[sf2 - k(x)^T (K + sn2 I)^-1 k(x)], x ~ N(m, S), one output, at ``digits`` digits:
    the kernel matrix and its inverse in mpmath too (the float64 iK is an approximation)."""
    import mpmath as mp

    mp.mp.dps = digits
    D, N = X.shape[1], X.shape[0]
    mm, SS = mp.matrix(m.tolist()), mp.matrix(S.tolist())
    Xs = [mp.matrix(X[i].tolist()) for i in range(N)]
    iL = mp.diag([mp.mpf(1) / mp.mpf(float(v)) ** 2 for v in ell])
    sf2 = mp.mpf(float(sf2))
    K = mp.matrix(N, N)
    for i in range(N):
        for j in range(N):
            d = Xs[i] - Xs[j]
            K[i, j] = sf2 * mp.exp(-0.5 * (d.T * iL * d)[0]) + (mp.mpf(float(sn2)) if i == j else 0)
    iK = mp.inverse(K)
    P, I = 2 * iL, mp.eye(D)
    iP = mp.inverse(P)
    total = mp.mpf(0)
    for i in range(N):
        for j in range(N):
            c = iP * (iL * Xs[i] + iL * Xs[j])
            kappa = (Xs[i].T * iL * Xs[i])[0] + (Xs[j].T * iL * Xs[j])[0] - (c.T * P * c)[0]
            d = mm - c
            Eij = (mp.det(I + SS * P) ** -0.5 * mp.exp(-0.5 * (d.T * mp.inverse(iP + SS) * d)[0])
                   * mp.exp(-0.5 * kappa))
            total += iK[i, j] * sf2 ** 2 * Eij
    return float(sf2 - total)


def test_model_variance_of_a_nearly_noiseless_gp_matches_50_digit_arithmetic():
    """sf2 - tr(iK Q) with iK's entries at 1.7e5 (noise variance 1e-6, clustered inputs): from
    the Cholesky roots of iK it keeps 8+ digits (4e-10 measured); from iK alone (the
    cancelling form) 4 (7e-5)."""
    rng = np.random.default_rng(4)
    N, D = 12, 2
    X = 0.3 * rng.standard_normal((N, D))
    ell, sf2, sn2 = np.array([[0.8, 1.3]]), np.array([2.0]), 1e-6
    K = se_kernel(X, X, ell[0], sf2[0]) + sn2 * np.eye(N)
    L = np.linalg.cholesky(K)
    iL = np.linalg.inv(L)
    iK = np.linalg.inv(K)[None]
    assert np.abs(iK).max() > 1e5
    m, S = X[3] + 0.01, 1e-4 * np.array([[1.0, 0.3], [0.3, 0.5]])
    beta = np.zeros((1, N))                           # the model-variance term alone
    exact = _gp_variance_mp(m, S, X, ell[0], sf2[0], sn2)
    with_roots = se_moments(m, S, X, beta, ell, sf2, iK, roots=(iL[None], None))[1][0, 0]
    plain = se_moments(m, S, X, beta, ell, sf2, iK)[1][0, 0]
    assert abs(with_roots - exact) <= 1e-8 * abs(exact), (with_roots, exact)
    assert abs(with_roots - exact) < 0.01 * abs(plain - exact)


def test_gp_and_sparse_gp_pass_roots_that_reproduce_their_iK():
    """The models' roots are consistent with the iK (or W) they pass beside them."""
    from pilco_agent.models import SparseGPModel

    rng = np.random.default_rng(5)
    X = rng.standard_normal((60, 2))
    Y = np.column_stack([np.sin(X[:, 0]), np.cos(X[:, 1])]) + 0.01 * rng.standard_normal((60, 2))
    gp = GPModel(n_restarts=0, max_iter=30).fit(X, Y)
    plus, minus = gp._roots
    assert minus is None
    np.testing.assert_allclose(np.transpose(plus, (0, 2, 1)) @ plus, gp._iK,
                               atol=1e-9 * np.abs(gp._iK).max())
    sp = SparseGPModel(n_inducing=20, n_restarts=0, max_iter=20, max_iter_sparse=5).fit(X, Y)
    plus, minus = sp._roots
    W = np.transpose(plus, (0, 2, 1)) @ plus - np.transpose(minus, (0, 2, 1)) @ minus
    np.testing.assert_allclose(W, sp._W, atol=1e-9 * np.abs(sp._W).max())


def test_far_away_inputs_under_a_wide_input_distribution_stay_finite():
    """Centres 80 length-scales away under S = 0.7 ell^2: log(Q_ij / (q_i q_j)) exceeds 700
    there (exp would overflow while q_i q_j underflows to 0); the clip keeps the moments
    finite and equal to the reference (those centres contribute nothing)."""
    rng = np.random.default_rng(6)
    X = np.vstack([0.5 * rng.standard_normal((6, 2)), [[80.0, 0.0], [0.0, -80.0], [60.0, 60.0]]])
    ell, sf2 = np.ones((2, 2)), np.array([1.0, 2.0])
    beta = rng.standard_normal((2, X.shape[0]))
    K = [se_kernel(X, X, ell[a], sf2[a]) + 0.01 * np.eye(X.shape[0]) for a in range(2)]
    iK = np.stack([np.linalg.inv(k) for k in K])
    m, S = np.zeros(2), 0.7 * np.eye(2)
    with np.errstate(over="raise", invalid="raise"):
        fast = se_moments(m, S, X, beta, ell, sf2, iK)
    ref = se_moments_reference(m, S, X, beta, ell, sf2, iK)
    for a, b in zip(fast, ref, strict=True):
        assert np.all(np.isfinite(a))
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)
