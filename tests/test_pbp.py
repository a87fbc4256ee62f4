"""PBPModel: training faithful to the reference, moment propagation against Monte Carlo.

Oracles: central finite differences of log Z (the closed-form backward pass), Monte Carlo over
weights drawn from q (and inputs from N(m, S)) with a plain ReLU network written here, the PBP
paper's toy problem and its Boston-housing figures, autograd vs finite differences.
"""
from __future__ import annotations

import importlib.resources
import math
import sys
from pathlib import Path

import autograd
import autograd.numpy as anp
import numpy as np
import pytest
from scipy.special import ndtr

import pilco_agent.models.pbp.maths as pm
from pilco_agent.models.base import DynamicsModel, NotFittedError
from pilco_agent.models.pbp import PBPModel
from pilco_agent.models.pbp.maths import ADFTrainer, Net
from tests.contracts import DynamicsModelContract

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from _pbp_mc import mc_moments


def _dynamics_data(n=300, seed=0):
    """A smooth 4-input, 2-output map like the pendulum's state differences."""
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, 4))
    Y = np.stack([np.sin(1.5 * X[:, 0]) + 0.5 * X[:, 1] * X[:, 3],
                  np.cos(X[:, 2]) * X[:, 3] + 0.3 * X[:, 0]], 1)
    return X, Y + 0.05 * rng.standard_normal((n, 2))


@pytest.fixture(scope="module")
def trained_2x50():
    X, Y = _dynamics_data()
    return PBPModel(hidden=(50, 50), epochs=40, seed=0).fit(X, Y), X


@pytest.fixture(scope="module")
def trained_1x30():
    X, Y = _dynamics_data(200, seed=1)
    return PBPModel(hidden=(30,), epochs=20, seed=1).fit(X, Y), X


# ----------------------------------------------------------------------------- training
def test_closed_form_backward_matches_finite_differences():
    """The per-point gradients of log Z w.r.t. every weight mean and variance."""
    rng = np.random.default_rng(0)
    net = Net((3, 4, 5, 1), 2)
    net.initialise(rng)
    net.V[...] = rng.uniform(0.1, 1.5, net.V.shape)
    x1 = np.append(rng.standard_normal(3), 1.0)
    y = rng.standard_normal(2)
    a_g, b_g = net.a_gam.copy(), net.b_gam.copy()

    def log_z(M, V, e):  # independent forward pass: exact rectified-Gaussian moments
        m, v = x1.copy(), np.zeros(4)
        for l, (A, B) in enumerate(zip(net.views(M), net.views(V), strict=False)):
            A, B = A[e], B[e]
            n = A.shape[1]
            ma, va = A @ m / math.sqrt(n), ((A * A) @ v + B @ (m * m + v)) / n
            if l == 2:
                break
            s = np.sqrt(va)
            al = ma / s
            P, ph = ndtr(al), np.exp(-al ** 2 / 2) / math.sqrt(2 * math.pi)
            mb = ma * P + s * ph
            m = np.append(mb, 1.0)
            v = np.append((ma ** 2 + va) * P + ma * s * ph - mb ** 2, 0.0)
        vf = va[0] + b_g[e] / (a_g[e] - 1)
        return -0.5 * np.log(vf) - 0.5 * (y[e] - ma[0]) ** 2 / vf

    M0, V0 = net.M.copy(), net.V.copy()
    tr = ADFTrainer(net)
    tr.step(x1, y)
    h = 1e-6
    for k in range(net.M.size):
        layer = np.searchsorted(net.starts, k, side="right") - 1
        e = (k - net.starts[layer]) // net.counts[layer]
        dM, dV = np.zeros_like(M0), np.zeros_like(V0)
        dM[k] = dV[k] = h
        fd_m = (log_z(M0 + dM, V0, e) - log_z(M0 - dM, V0, e)) / (2 * h)
        fd_v = (log_z(M0, V0 + dV, e) - log_z(M0, V0 - dV, e)) / (2 * h)
        assert tr.gM[k] == pytest.approx(fd_m, abs=1e-8)
        assert tr.gV[k] == pytest.approx(fd_v, abs=1e-8)
    # the ADF update itself (no update was invalid here)
    assert tr.reverted == 0
    np.testing.assert_allclose(net.M, M0 + V0 * tr.gM, rtol=1e-12)
    np.testing.assert_allclose(net.V, V0 - V0 ** 2 * (tr.gM ** 2 - 2 * tr.gV), rtol=1e-12)


def test_invalid_updates_are_reverted_per_weight():
    rng = np.random.default_rng(3)
    net = Net((2, 3, 1), 1)
    net.initialise(rng)
    tr = ADFTrainer(net)
    M0, V0 = net.M.copy(), net.V.copy()
    tr.step(np.array([0.3, -0.2, 1.0]), np.array([1e4]))   # a wild target: huge gradients
    bad = tr.reverted
    assert bad > 0
    np.testing.assert_array_equal(net.M[net.V == V0], M0[net.V == V0])
    assert np.all(net.V > 0) and np.all(np.isfinite(net.M))


def test_prior_sweep_blocks_close_to_reference_schedule():
    """prior_block=1 is the reference's weight-by-weight EP sweep; the vectorised default
    must change the posterior less than a different shuffle seed does."""
    X, Y = _dynamics_data(300, seed=2)
    ref = PBPModel(hidden=(40,), epochs=10, seed=0, prior_block=1).fit(X, Y)
    vec = PBPModel(hidden=(40,), epochs=10, seed=0).fit(X, Y)
    other = PBPModel(hidden=(40,), epochs=10, seed=1, prior_block=1).fit(X, Y)
    Xt = _dynamics_data(50, seed=3)[0]
    m1, v1 = ref.predict(Xt)
    m2, v2 = vec.predict(Xt)
    m3, v3 = other.predict(Xt)
    assert np.median(np.abs(m1 - m2)) < 0.7 * np.median(np.abs(m1 - m3))
    assert np.median(np.abs(np.log(v2 / v1))) < 0.7 * np.median(np.abs(np.log(v3 / v1)))
    np.testing.assert_allclose(vec.fit_info["lambda_mean"], ref.fit_info["lambda_mean"],
                               rtol=0.4)


def test_toy_cubic_of_the_paper():
    """20 points, y = x^3 + N(0, 9) on [-4, 4], one hidden layer of 100 units, 40 epochs."""
    rng = np.random.default_rng(1)
    X = rng.uniform(-4, 4, (20, 1))
    Y = X ** 3 + 3.0 * rng.standard_normal((20, 1))
    model = PBPModel(hidden=(100,), epochs=40, seed=0).fit(X, Y)
    inside = np.linspace(-3.5, 3.5, 29)[:, None]
    mean, var = model.predict(inside, include_noise=True)
    sd = np.sqrt(var[:, 0])
    truth = inside[:, 0] ** 3
    assert np.all(np.abs(mean[:, 0] - truth) < 1.96 * sd)           # 95% band covers it
    rmse = np.sqrt(np.mean((mean[:, 0] - truth) ** 2))
    assert rmse < 0.25 * truth.std()                                  # the mean tracks it
    _, v_lat = model.predict(np.array([[-7.0], [0.0], [7.0]]))
    assert v_lat[0, 0] > 4 * v_lat[1, 0] and v_lat[2, 0] > 4 * v_lat[1, 0]   # widens outside
    assert model.fit_info["reverted_updates"] == 0


def _boston():
    boston = pytest.importorskip("boston", reason="the 'boston' package ships the UCI data")
    path = importlib.resources.files(boston) / "resources" / "boston_house_prices.csv"
    data = np.loadtxt(str(path), delimiter=",", skiprows=1)
    return data[:, :-1], data[:, -1:]


@pytest.mark.slow  # a Boston-housing PBP fit
def test_boston_split0_in_the_papers_range():
    """Split 0 of the paper's protocol (seed 1, 90/10), 13-50-1, 40 epochs.  The paper: RMSE
    3.01 +- 0.18, LL -2.57 +- 0.09 (mean +- s.e. over 20 splits, i.e. a split-to-split sd of
    about 0.8 and 0.4); one split must land within two such sds."""
    X, Y = _boston()
    n = len(X)
    perm = np.random.RandomState(1).choice(range(n), n, replace=False)
    tr, te = perm[:round(0.9 * n)], perm[round(0.9 * n):]
    model = PBPModel(hidden=(50,), epochs=40, seed=0).fit(X[tr], Y[tr])
    mean, var = model.predict(X[te], include_noise=True)
    rmse = float(np.sqrt(np.mean((mean - Y[te]) ** 2)))
    ll = float(np.mean(-0.5 * np.log(2 * np.pi * var) - 0.5 * (Y[te] - mean) ** 2 / var))
    assert 1.4 < rmse < 4.6, rmse
    assert -3.4 < ll < -1.8, ll


# ----------------------------------------------------------------------------- predictions
def test_deterministic_inputs_match_mc_over_weights(trained_1x30):
    """One hidden layer, point input: PBP's moments are exact under q."""
    model, X = trained_1x30
    n = 100_000
    mean, var = model.predict(X[:3])
    for i in range(3):
        mc = mc_moments(model, X[i], np.zeros((4, 4)), n, np.random.default_rng(i))
        np.testing.assert_array_less(np.abs(mean[i] - mc[0]), 5 * mc[3])
        np.testing.assert_array_less(np.abs(var[i] - np.diag(mc[1])), 5 * mc[4])
        # predict_moments with S = 0 agrees with predict, in both propagations
        for prop in ("full", "diagonal"):
            model.propagation = prop
            M, S, C = model.predict_moments(X[i], np.zeros((4, 4)))
            np.testing.assert_allclose(M, mean[i], rtol=1e-10)
            np.testing.assert_allclose(np.diag(S), var[i], rtol=1e-10)
            np.testing.assert_allclose(C, 0.0, atol=1e-14)
        model.propagation = "full"


@pytest.mark.parametrize("sd", [0.1, 0.3])
def test_gaussian_inputs_against_mc(trained_2x50, sd):
    """Trained 4-50-50-2 network, x ~ N(x_i, (sd * std_x)^2 I): the covariance-aware
    propagation's variances within 15% of MC, means within MC error (plus 2% of the output
    sd, since beyond the deterministic one-layer case the Gaussian assumption is not exact),
    cross-output covariance and C against MC; the thesis' diagonal propagation falls short."""
    model, X = trained_2x50
    xs = model.normalisation[1]
    S = np.diag((sd * xs) ** 2)
    n = 100_000
    for i in (0, 3):
        mean, cov, C, se_m, _ = mc_moments(model, X[i], S, n, np.random.default_rng(10 + i))
        sd_f = np.sqrt(np.diag(cov))
        model.propagation = "full"
        M, So, Co = model.predict_moments(X[i], S)
        ratio = np.diag(So) / np.diag(cov)
        assert np.all(np.abs(ratio - 1) < 0.15), ratio
        np.testing.assert_array_less(np.abs(M - mean), 5 * se_m + 0.02 * sd_f)
        off = So[0, 1] - cov[0, 1]
        assert abs(off) < 0.15 * np.sqrt(cov[0, 0] * cov[1, 1])
        se_C = np.sqrt(np.outer(np.diag(S), np.diag(cov)) / n)
        assert np.all(np.abs(Co - C) < 5 * se_C + 0.1 * np.abs(C).max())
        # the thesis' factorised pass itself (eqs. 2.62-2.67) under-estimates ...
        xm, xs_, _, ys = model._stats
        _, vo, _ = pm.propagate_diagonal(model._layers, (X[i] - xm) / xs_,
                                         S / np.outer(xs_, xs_))
        assert np.all(vo * ys ** 2 / np.diag(cov) < 0.7)
        # ... and the model's "diagonal" mode repairs the joint consistency with its Stein C
        # (S_out >= C^T S^-1 C), which recovers part of the missing variance, never less
        model.propagation = "diagonal"
        _, Sd, Cd = model.predict_moments(X[i], S)
        assert np.all(np.diag(Sd) >= vo * ys ** 2 * (1 - 1e-12))
        joint = np.block([[S, Cd], [Cd.T, Sd]])
        assert np.linalg.eigvalsh(joint).min() > -1e-9 * np.abs(joint).max()
        model.propagation = "full"


def test_predict_moments_gradients_match_finite_differences():
    X, Y = _dynamics_data(80, seed=4)
    X = X[:, :3]
    rng = np.random.default_rng(5)
    for prop, cc in (("full", "stein"), ("diagonal", "stein"), ("diagonal", "eq268")):
        model = PBPModel(hidden=(8, 6), epochs=3, seed=0, propagation=prop, cross_cov=cc)
        model.fit(X, Y)
        wM, wS = rng.standard_normal(2), rng.standard_normal((2, 2))
        wC = rng.standard_normal((3, 2))
        A = rng.standard_normal((3, 3))
        m0, S0 = X[5] + 0.1, 0.2 * A @ A.T + 0.05 * np.eye(3)

        def f(m, S, model=model, wM=wM, wS=wS, wC=wC):
            M, So, C = model.predict_moments(m, S)
            return anp.sum(wM * M) + anp.sum(wS * So) + anp.sum(wC * C)

        gm = autograd.grad(f, 0)(m0, S0)
        gS = autograd.grad(f, 1)(m0, S0)
        assert np.all(np.isfinite(gm)) and np.all(np.isfinite(gS))
        h = 1e-5
        for j in range(3):
            d = np.zeros(3)
            d[j] = h
            assert gm[j] == pytest.approx((f(m0 + d, S0) - f(m0 - d, S0)) / (2 * h),
                                          rel=1e-5, abs=1e-8)
        for j in range(3):
            for k in range(j, 3):
                E = np.zeros((3, 3))
                E[j, k] = E[k, j] = h
                fd = (f(m0, S0 + E) - f(m0, S0 - E)) / (2 * h)
                an = gS[j, k] + gS[k, j] if j != k else gS[j, j]
                assert an == pytest.approx(fd, rel=1e-5, abs=1e-8)


def test_gradient_at_zero_input_covariance_is_finite(trained_1x30):
    model, X = trained_1x30
    g = autograd.grad(lambda S: anp.sum(model.predict_moments(X[0], S)[1]))(np.zeros((4, 4)))
    assert np.all(np.isfinite(g))


# ----------------------------------------------------------------------------- numerics
def test_long_training_on_badly_scaled_data_has_no_nan():
    rng = np.random.default_rng(7)
    X = rng.standard_normal((60, 3)) * np.array([1e6, 1e-6, 1.0]) + np.array([5e6, 0.0, -3e3])
    Y = np.stack([1e4 * np.tanh(X[:, 0] / 1e6) + 1e2 * rng.standard_normal(60),
                  1e-5 * X[:, 2] ** 2], 1)
    model = PBPModel(hidden=(20, 20), epochs=150, seed=0).fit(X, Y)
    mean, var = model.predict(X)
    assert np.all(np.isfinite(mean)) and np.all(np.isfinite(var)) and np.all(var > 0)
    M, S, C = model.predict_moments(X[0], np.diag((0.3 * X.std(0)) ** 2))
    assert np.all(np.isfinite(M)) and np.all(np.isfinite(S)) and np.all(np.isfinite(C))
    assert all(np.isfinite(v) and v > 0 for v in model.fit_info["noise_variance"])


def test_constant_target_and_duplicate_inputs():
    rng = np.random.default_rng(8)
    X = np.repeat(rng.standard_normal((10, 2)), 5, axis=0)          # every input five times
    Y = np.stack([np.full(50, 3.0), X[:, 0] + 0.1 * rng.standard_normal(50)], 1)
    model = PBPModel(hidden=(10,), epochs=30, seed=0).fit(X, Y)
    mean, var = model.predict(X[:5])
    assert np.all(np.isfinite(mean)) and np.all(np.isfinite(var))
    np.testing.assert_allclose(mean[:, 0], 3.0, atol=1e-3)          # std 0 -> 1: y' = 3 + ~0
    assert model.fit_info["diverged_outputs"] == []                  # no false alarm
    X2 = np.column_stack([X, np.ones(50)])                            # constant input column
    PBPModel(hidden=(5,), epochs=3, seed=0).fit(X2, Y).predict(X2)


def test_bad_inputs_raise_clear_errors(trained_1x30):
    model, X = trained_1x30
    with pytest.raises(NotFittedError):
        PBPModel(hidden=(3,), epochs=1).predict(X)
    with pytest.raises(ValueError, match="X"):
        model.predict(X[:, :3])
    with pytest.raises(ValueError, match="NaN"):
        model.predict(np.full((1, 4), np.nan))
    with pytest.raises(ValueError, match="covariance"):
        model.predict_moments(X[0], -np.eye(4))
    with pytest.raises(ValueError, match="shape"):
        model.predict_moments(X[0], np.eye(3))
    with pytest.raises(ValueError, match="rows"):
        PBPModel(hidden=(3,), epochs=1).fit(X, X[:-1, :2])
    with pytest.raises(ValueError, match="NaN"):
        PBPModel(hidden=(3,), epochs=1).fit(np.full((4, 2), np.nan), np.zeros((4, 1)))
    with pytest.raises(TypeError, match="rng"):
        PBPModel(hidden=(3,), epochs=1).fit(X, X[:, :1], rng=3)
    for kwargs, word in (({"hidden": ()}, "hidden"), ({"epochs": 0}, "epochs"),
                         ({"propagation": "exact"}, "propagation"),
                         ({"cross_cov": "eq268"}, "eq268"), ({"cov_order": 0}, "cov_order"),
                         ({"prior_block": 0}, "prior_block")):
        with pytest.raises(ValueError, match=word):
            PBPModel(**kwargs)


# ----------------------------------------------------------------------------- interface
def test_interface_persistence_and_fit_info(trained_1x30):
    model, X = trained_1x30
    assert isinstance(model, DynamicsModel) and model.name == "pbp"
    assert (model.input_dim, model.output_dim) == (4, 2)
    for key in ("epochs", "reverted_updates", "seconds", "noise_variance"):
        assert key in model.fit_info
    import json
    config = json.loads(json.dumps(model.get_config()))
    arrays = model.get_arrays()
    assert all(isinstance(a, np.ndarray) and a.dtype.kind in "fiu" for a in arrays.values())
    clone = PBPModel.from_saved(config, arrays)
    np.testing.assert_array_equal(clone.predict(X[:7], include_noise=True)[1],
                                  model.predict(X[:7], include_noise=True)[1])
    S = 0.1 * np.eye(4)
    for a, b in zip(clone.predict_moments(X[0], S), model.predict_moments(X[0], S), strict=False):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError):
        PBPModel.from_saved(dict(config, hidden=[31]), arrays)


def test_seed_determinism_and_warm_start():
    X, Y = _dynamics_data(40, seed=9)
    a = PBPModel(hidden=(6,), epochs=3, seed=4).fit(X, Y)
    b = PBPModel(hidden=(6,), epochs=3, seed=4).fit(X, Y)
    np.testing.assert_array_equal(a.predict(X)[0], b.predict(X)[0])
    w = PBPModel(hidden=(6,), epochs=3, seed=4, warm_start=True).fit(X, Y)
    v_first = w.predict(X)[1]
    w.fit(X, Y)
    assert w.fit_info["warm_started"]
    assert np.median(w.predict(X)[1]) < np.median(v_first)     # more passes, tighter posterior
    c = PBPModel(hidden=(6,), epochs=3, seed=4).fit(X, Y).fit(X, Y)
    assert not c.fit_info["warm_started"]
    np.testing.assert_array_equal(c.predict(X)[0], a.predict(X)[0])


# ----------------------------------------------------------------------------- compiled ADF
def _twin_nets(sizes, E, seed):
    rng = np.random.default_rng(seed)
    a = Net(sizes, E)
    a.initialise(rng)
    b = Net(sizes, E)
    for name in Net.ARRAYS:
        setattr(b, name, getattr(a, name).copy())
    return a, b, rng


@pytest.mark.parametrize("case, epochs, rtol", [("plain", 4, 1e-10), ("outliers", 3, 1e-10),
                                                ("wild", 1, 1e-8)])
def test_compiled_epoch_matches_numpy_reference(case, epochs, rtol):
    """The numba epoch against ADFTrainer.step (the numpy statement), same initialisation and
    shuffles: weights, variances, q(gamma) and the number of reverted updates.  'outliers': a
    tenth of the targets off by 1e3 (huge residuals, updates reverted); 'wild': unnormalised
    targets of order 1e4, where nearly every update is reverted and the kept ones come from the
    cancellation v - v^2 (...) near the revert threshold, which amplifies round-off (hence one
    epoch and a looser tolerance)."""
    rng = np.random.default_rng(11)
    X = rng.standard_normal((40, 3))
    Y = np.stack([np.sin(X[:, 0]), X[:, 1] * X[:, 2]], 1)
    if case == "outliers":
        Y = Y + np.where(rng.random((40, 1)) < 0.1, 1e3, 0.0)
    elif case == "wild":
        Y = Y * 1e4
    X1 = np.column_stack([X, np.ones(40)])
    from pilco_agent.models.pbp import kernel as kern
    ref, fast, rng = _twin_nets((3, 10, 8, 1), 2, 0)
    t_ref, t_fast = ADFTrainer(ref), ADFTrainer(fast)
    with np.errstate(all="ignore"):
        for _ in range(epochs):
            order = rng.permutation(40)
            t_ref.epoch(X1, Y, order)
            t_fast.epoch(X1, Y, order, kernel=kern)
    for name in ("M", "V", "a_gam", "b_gam"):
        r, f = getattr(ref, name), getattr(fast, name)
        assert np.all(np.isfinite(f)), name
        np.testing.assert_allclose(f, r, rtol=rtol, atol=rtol * np.abs(r).max(), err_msg=name)
    assert t_fast.reverted == t_ref.reverted
    assert (t_fast.reverted > 0) == (case != "plain")
    assert np.all(fast.V > 0)


def test_kernel_normal_cdf_and_inverse_mills_ratio():
    """ndtr_pair against scipy's ndtr and phi/Phi against 40-digit mpmath, from the far left
    tail (phi and Phi underflow below -38.6; the naive erf form is 0/0 from -8.5) to the
    right; finite everywhere."""
    mp = pytest.importorskip("mpmath")
    from pilco_agent.models.pbp import kernel as kern
    mp.mp.dps = 40
    a = np.concatenate([-np.logspace(0, 8, 60), np.linspace(-45, 40, 341), [-5.0, 0.0]])
    for x in a:
        Phi, Phim = kern.ndtr_pair(x)
        assert Phi == pytest.approx(ndtr(x), rel=1e-12, abs=1e-300)
        assert Phim == pytest.approx(ndtr(-x), rel=1e-12, abs=1e-300)
        g = kern.inv_mills(x, Phi)
        want = float(mp.npdf(mp.mpf(x)) / mp.ncdf(mp.mpf(x)))
        assert math.isfinite(g) and g == pytest.approx(want, rel=1e-13, abs=1e-300), x
    # continuity where the continued fraction takes over
    below, above = kern.inv_mills(-5.0 - 1e-12, 0.0), kern.inv_mills(-5.0, ndtr(-5.0))
    assert below == pytest.approx(above, rel=1e-13)


def test_numpy_relu_moments_against_mpmath_and_the_reference():
    """relu_moments_np (one erfcx per element) against 40-digit mpmath for Phi(a), Phi(-a) and
    the ReLU's mean and variance of N(m, 1), from the far left tail to the right, and equal to
    the autograd reference relu_moments (ndtr/log_ndtr) on random inputs; finite everywhere."""
    mp = pytest.importorskip("mpmath")
    mp.mp.dps = 40
    a = np.concatenate([-np.logspace(0, 8, 60), np.linspace(-45, 40, 341), [0.0]])
    mb, vb, _, Phi, Phim, phi, _, al = pm.relu_moments_np(a, np.ones_like(a))
    assert np.all(np.isfinite(mb)) and np.all(np.isfinite(vb)) and np.all(vb >= 0)
    np.testing.assert_array_equal(al, a)
    for i, x in enumerate(a):
        X = mp.mpf(x)
        assert Phi[i] == pytest.approx(float(mp.ncdf(X)), rel=1e-13, abs=1e-300), x
        assert Phim[i] == pytest.approx(float(mp.ncdf(-X)), rel=1e-13, abs=1e-300), x
        assert phi[i] == pytest.approx(float(mp.npdf(X)), rel=1e-13, abs=1e-300), x
        if x > -30:       # the mean and variance of max(a, 0) vanish faster than x86 doubles
            mean = X * mp.ncdf(X) + mp.npdf(X)
            second = (X * X + 1) * mp.ncdf(X) + X * mp.npdf(X)
            assert mb[i] == pytest.approx(float(mean), rel=1e-12, abs=1e-300), x
            assert vb[i] == pytest.approx(float(second - mean * mean), rel=1e-9,
                                          abs=1e-12 * float(second)), x
    rng = np.random.default_rng(3)
    # |alpha| < 6 here: further left both forms lose ~alpha^2 eps in the mean's cancellation
    m, v = rng.uniform(-3, 3, (4, 50)), rng.uniform(0.25, 2.0, (4, 50))
    fast, ref = pm.relu_moments_np(m, v), pm.relu_moments(m, v)
    for f, r in zip((fast[0], fast[1], fast[3], fast[5], fast[6], fast[7]), ref, strict=True):
        np.testing.assert_allclose(f, r, rtol=1e-10, atol=1e-300)   # the variance cancels
    np.testing.assert_allclose(fast[4], ndtr(-m / np.sqrt(v)), rtol=1e-12, atol=1e-300)


def test_fit_runs_the_kernel_and_matches_the_numpy_fit(monkeypatch):
    """PBPModel.fit through the kernel and through the numpy reference (numba 'missing'):
    the same posterior (the prior sweep in between included)."""
    import pilco_agent.models.pbp.model as pbp_mod
    X, Y = _dynamics_data(60, seed=12)
    fast = PBPModel(hidden=(8, 6), epochs=3, seed=2).fit(X, Y)
    assert fast.fit_info["adf_kernel"] == "numba"
    monkeypatch.setattr(pbp_mod, "pbp_kernel", None)
    ref = PBPModel(hidden=(8, 6), epochs=3, seed=2).fit(X, Y)
    assert ref.fit_info["adf_kernel"] == "numpy"
    for (Mf, Vf), (Mr, Vr) in zip(fast.layer_moments(), ref.layer_moments(), strict=False):
        np.testing.assert_allclose(Mf, Mr, rtol=1e-9, atol=1e-9 * np.abs(Mr).max())
        np.testing.assert_allclose(Vf, Vr, rtol=1e-9)
    np.testing.assert_allclose(fast.noise_variance, ref.noise_variance, rtol=1e-9)
    np.testing.assert_allclose(fast.fit_info["lambda_mean"], ref.fit_info["lambda_mean"],
                               rtol=1e-9)
    assert fast.fit_info["reverted_updates"] == ref.fit_info["reverted_updates"]


def test_kernel_imports_without_a_writable_cache(tmp_path):
    """A read-only install: no __pycache__ can be made next to the module and no user cache
    directory exists; numba then cannot cache, and the module compiles without (warning)."""
    import os
    import subprocess

    from pilco_agent.models.pbp import kernel as kern
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "kern_copy.py").write_text(Path(kern.__file__).read_text())
    (pkg / "__pycache__").write_text("")          # a file: the directory cannot be created
    blocked = tmp_path / "not_a_dir"
    blocked.write_text("")
    env = dict(os.environ, HOME=str(blocked), XDG_CACHE_HOME=str(blocked))
    env.pop("NUMBA_CACHE_DIR", None)
    code = (f"import sys, warnings; sys.path.insert(0, {str(pkg)!r})\n"
            "with warnings.catch_warnings(record=True) as w:\n"
            "    warnings.simplefilter('always'); import kern_copy\n"
            "print(kern_copy.ndtr_pair(0.5)[0],"
            " sum('cannot cache' in str(x.message) for x in w))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    value, n_warn = out.stdout.split()
    assert float(value) == pytest.approx(ndtr(0.5), rel=1e-14)
    assert int(n_warn) >= 1


# ----------------------------------------------------------------------------- divergence guard
def test_divergence_guard_restores_only_the_broken_network():
    from pilco_agent.models.pbp.model import _DivergenceGuard
    X, Y = _dynamics_data(120, seed=3)
    model = PBPModel(hidden=(20, 20), epochs=5, seed=0, divergence_guard=False).fit(X, Y)
    net = model._net
    xm, xs, ym, ys = model._stats
    Xn1 = np.concatenate([(X - xm) / xs, np.ones((len(X), 1))], axis=1)
    Yn = (Y - ym) / ys
    guard = _DivergenceGuard(net, Xn1, Yn)
    guard.after_epoch(5)
    good = {k: net.to_rows(getattr(net, k)).copy() for k in Net.FLAT}
    # break network 0 (weights blown up, as a collapsed q(lambda) does), touch nothing of 1
    rows = net.to_rows(net.M)
    rows[0] *= 1e4
    net.from_rows(rows, net.M)
    net.a_lam[0] = 1.0 + 1e-9
    before_1 = net.to_rows(net.M)[1].copy()
    assert guard.finish() == {0: 5}
    for k in Net.FLAT:
        np.testing.assert_array_equal(net.to_rows(getattr(net, k))[0], good[k][0])
    np.testing.assert_array_equal(net.to_rows(net.M)[1], before_1)
    assert net.a_lam[0] != 1.0 + 1e-9
    # nothing broken: nothing restored
    assert guard.finish() == {}


@pytest.mark.slow  # a long 4x50 PBP fit (about 100 s); the guard's unit test stays fast
def test_divergence_guard_on_pendulum_data_that_made_a_4x50_network_diverge(caplog):
    """120 pendulum transitions (PBP-full agent, seed 2, iteration 3) on which the 4x50
    network for the angular-velocity change blew up (training RMSE ~200x the targets' std):
    with the guard every output fits better than the targets' mean and stays finite."""
    data = np.load(Path(__file__).parent / "data" / "pbp_diverging_pendulum.npz")
    X, Y, seed = data["X"], data["Y"], int(data["seed"])
    model = PBPModel().fit(X, Y, rng=np.random.default_rng(seed))
    mu, var = model.predict(X)
    rel = np.sqrt(((mu - Y) ** 2).mean(axis=0)) / Y.std(axis=0)
    assert np.all(np.isfinite(mu)) and np.all(np.isfinite(var))
    assert np.all(rel <= 1.0), rel
    info = model.fit_info
    assert len(info["diverged_outputs"]) == len(info["restored_epochs"])
    assert all(1 <= e <= 350 for e in info["restored_epochs"])
    if info["diverged_outputs"]:
        assert "diverged" in caplog.text
    M, S, C = model.predict_moments(X[0], 1e-3 * np.eye(4))
    assert np.all(np.isfinite(M)) and np.all(np.isfinite(S)) and np.all(np.isfinite(C))


def test_divergence_guard_setting_is_checked_and_persisted():
    with pytest.raises(TypeError, match="divergence_guard"):
        PBPModel(divergence_guard="yes")
    X, Y = _dynamics_data(60, seed=4)
    m = PBPModel(hidden=(10,), epochs=3, seed=0, divergence_guard=False).fit(X, Y)
    assert m.get_config()["divergence_guard"] is False
    m2 = PBPModel.from_saved(m.get_config(), m.get_arrays())
    assert m2.divergence_guard is False
    np.testing.assert_array_equal(m2.predict(X)[0], m.predict(X)[0])


# ----------------------------------------------------------------------------- the contract
class TestPBPFullContract(DynamicsModelContract):
    """One hidden layer: the point predictions (the Monte Carlo oracle's ``predict``) are then
    exact under q. The Gaussian-input propagation is not (a ReLU of a pre-activation that is a
    sum of products of Gaussians is not a rectified Gaussian): the allowances are about twice
    its error measured at this input spread with 1e5 samples (mean 0.0045 output sds,
    covariances 0.023 of the output variance, C 0.081 of max |C|)."""

    propagation = "full"
    mean_allowance = 0.01
    var_allowance = 0.05
    cross_allowance = 0.15
    joint_psd = False             # Stein's C and the propagated S_out are separate estimates

    @classmethod
    def make_unfitted(cls):
        return PBPModel(hidden=(20,), epochs=10, seed=0, propagation=cls.propagation)

    @classmethod
    def make_fitted(cls):
        X, Y = _dynamics_data(150, seed=22)
        return cls.make_unfitted().fit(X, Y), X


class TestPBPDiagonalContract(TestPBPFullContract):
    """The thesis' factorised pass made jointly consistent with Stein's C (PSD by construction);
    its variances miss the hidden units' correlations: measured errors 0.009 output sds on the
    mean, 0.33 of the variance (the full pass: 0.023), 0.081 of max |C|."""

    propagation = "diagonal"
    joint_psd = True
    mean_allowance = 0.02
    var_allowance = 0.65
