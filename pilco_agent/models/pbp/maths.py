"""The maths of PBP, written plainly: moment propagation (the oracle) and the ADF step.

Moment propagation (``autograd.numpy``; the oracle of :mod:`pilco_agent.models.pbp.fast`):
pure functions over the *stacked* network used by :class:`pilco_agent.models.pbp.PBPModel`:
the ``E`` per-output networks are laid side by side as one wide network whose weight-mean
matrices are block-diagonal (layer 1 stacks the ``E`` first layers on the shared input).  All
quantities are in normalised units (inputs and targets standardised on the training set).

A layer is a dict with (``H_in``/``H_out`` are the stacked widths, ``E * V_l``):

* ``B [H_out, H_in]`` weight means without the bias column (block-diagonal for l > 1),
* ``b [H_out]`` bias means,
* ``Vw [H_out, H_in]`` weight variances (zero off the diagonal blocks), ``vb [H_out]`` bias
  variances,
* ``n`` the fan-in *including* the bias, ``V_{l-1} + 1``; pre-activations are scaled by
  ``1/sqrt(n)`` as in the reference code.

Two propagations of ``x ~ N(m, S)``:

* ``"diagonal"`` -- the thesis' eqs. 2.62-2.67 with two corrections of the printed equations:
  the pre-activation variance of eq. 2.63 includes the term ``V v`` (weight variance times
  input variance: ``Var[a] = (M^2 v + V m^2 + V v + v_b) / n``), and the ReLU's standardised
  mean in eq. 2.66 is ``alpha = m / sqrt(v)``.
  Every layer's units are treated as independent Gaussians, the input covariance enters only
  through ``diag(S)``, outputs are uncorrelated; :func:`consistent_output_cov` then makes the
  output covariance jointly possible with the cross-covariance.
* ``"full"`` -- covariance-aware: full covariances of the (stacked) units are carried through
  every layer.  A linear layer is exact in its first two moments (weights are independent of
  their inputs under q): ``Cov[a] = B Cov[z] B^T / n + diag(Vw (E[z]^2 + Var[z]) + vb) / n``.
  Through a ReLU the means and variances are the exact rectified-Gaussian moments and the
  covariances follow the Hermite (Mehler) expansion for jointly Gaussian pre-activations,
  ``Cov[relu(a_j), relu(a_k)] = sum_n E[relu^(n)(a_j)] E[relu^(n)(a_k)] C_jk^n / n!`` with
  ``E[relu'] = Phi(alpha)`` and ``E[relu^(n)] = (-1)^n phi(alpha) He_{n-2}(alpha) / s^(n-1)``;
  ``order=1`` is the first-order Stein term ``Phi_j Phi_k C_jk``.  Every term is PSD (Schur
  product theorem) and the exact diagonal is at least the truncated series, so the result
  stays PSD.

The input-output covariance ``Cov[x, z_l]`` is carried by Stein's lemma: through a linear
layer ``Cov[x, a] = Cov[x, z] B^T / sqrt(n)`` and through a ReLU ``Cov[x, relu(a)] =
Cov[x, a] Phi(alpha)`` (exact when ``(x, a)`` is jointly Gaussian).

:func:`moments_reference` is the whole ``predict_moments`` in these statements (input
standardisation, the chosen propagation, output scaling).

The ADF step (numpy; the readable statement of the compiled
:func:`pilco_agent.models.pbp.kernel.adf_epoch`, tested against it): :class:`Net` holds the
``E`` networks' posterior ``q(w)`` in flat buffers, :meth:`ADFTrainer.step` is one sequential
assumed-density-filtering update for one data point (forward moments, ``log Z, Z1, Z2`` of the
Gaussian likelihood under ``q(gamma)``, the closed-form backward pass, the update
``m += v dlogZ/dm``, ``v -= v^2 ((dlogZ/dm)^2 - 2 dlogZ/dv)`` with the element-wise revert
rule, the moment matching of ``q(gamma)``) and :meth:`ADFTrainer.refine_prior` the EP sweep over
the prior factors (Hernandez-Lobato & Adams, ICML 2015, section 3 and their reference code).
"""
from __future__ import annotations

import math

import autograd.numpy as anp
import numpy as np
import scipy.special as sps
from autograd.extend import defvjp, primitive

__all__ = [
    "ADFTrainer",
    "Net",
    "consistent_output_cov",
    "cross_cov_eq268",
    "gamma_update",
    "log_ndtr",
    "moments_reference",
    "ndtr",
    "point_forward",
    "propagate_diagonal",
    "propagate_full",
    "relu_moments",
    "relu_moments_np",
    "stacked_layers",
]

_A0 = 6.0          # Gamma(6, 6) hyper-priors (reference: a = 2 * n_samples, n_samples = 3)
_B0 = 6.0
_V_INIT = _B0 / (_A0 - 1.0)          # 1.2
_SITE_V_INIT = (_A0 - 1.0) / _B0     # 5/6
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
_TINY = 1e-300
_INV_SQRT_2 = 1.0 / math.sqrt(2.0)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)
_SQRT_2_OVER_PI = math.sqrt(2.0 / math.pi)


@primitive
def ndtr(x):
    """Standard normal CDF (scipy's accurate ``ndtr``), differentiable by autograd."""
    return sps.ndtr(x)


@primitive
def log_ndtr(x):
    """``log Phi(x)`` (scipy's ``log_ndtr``, accurate far into the lower tail)."""
    return sps.log_ndtr(x)


defvjp(ndtr, lambda ans, x: lambda g: g * anp.exp(-0.5 * x * x - _LOG_SQRT_2PI))
defvjp(log_ndtr, lambda ans, x: lambda g: g * anp.exp(-0.5 * x * x - _LOG_SQRT_2PI - ans))


def relu_moments(m, v):
    """Exact mean and variance of ``max(a, 0)`` for ``a ~ N(m, v)`` (element-wise).

    Returns ``(mean, var, Phi(alpha), phi(alpha), s, alpha)`` with ``s = sqrt(v)``,
    ``alpha = m / s``.  The inverse Mills ratio is ``exp(log phi - log Phi)``, finite for every
    alpha; the variance is floored at 0 against round-off in the far lower tail.
    """
    s = anp.sqrt(anp.maximum(v, _TINY))
    al = m / s
    Phi = ndtr(al)
    logphi = -0.5 * al * al - _LOG_SQRT_2PI
    phi = anp.exp(logphi)
    gam = anp.exp(logphi - log_ndtr(al))
    vp = m + s * gam
    mb = Phi * vp
    vb = mb * vp * ndtr(-al) + Phi * v * (1.0 - gam * (gam + al))
    return mb, anp.maximum(vb, 0.0), Phi, phi, s, al


def relu_moments_np(m, v):
    """:func:`relu_moments` in plain numpy with one special function per element (``erfcx``;
    the reference's two ``ndtr`` and one ``log_ndtr`` cost about 3x as much), also returning
    what the fast reverse mode needs:
    ``(mean, var, var_raw, Phi(alpha), Phi(-alpha), phi(alpha), s, alpha)``, ``var_raw`` the
    variance before its floor at 0.

    With ``e = erfcx(|alpha| / sqrt 2)``: the smaller tail ``Phi(-|alpha|) = e exp(-alpha^2/2) / 2``
    (the larger is one minus it, accurate since it is at least 1/2), and the inverse Mills
    ratio ``phi / Phi`` is ``sqrt(2/pi) / e`` for ``alpha <= 0``, finite for every alpha."""
    s = np.sqrt(np.maximum(v, _TINY))
    al = m / s
    g = np.exp(-0.5 * al * al)
    e = sps.erfcx(np.abs(al) * _INV_SQRT_2)
    tail = 0.5 * e * g
    pos = al > 0
    Phi = np.where(pos, 1.0 - tail, tail)
    Phim = np.where(pos, tail, 1.0 - tail)
    phi = g * _INV_SQRT_2PI
    gam = np.where(pos, phi / np.where(pos, Phi, 1.0), _SQRT_2_OVER_PI / e)
    vp = m + s * gam
    mb = Phi * vp
    vb_raw = mb * vp * Phim + Phi * v * (1.0 - gam * (gam + al))
    return mb, np.maximum(vb_raw, 0.0), vb_raw, Phi, Phim, phi, s, al


def _linear_mean(layer, mu):
    return (anp.dot(layer["B"], mu) + layer["b"]) / math.sqrt(layer["n"])


def _weight_noise(layer, mu, var_diag):
    """The diagonal term that weight uncertainty adds: ``(Vw (mu^2 + var) + vb) / n``."""
    return (anp.dot(layer["Vw"], mu * mu + var_diag) + layer["vb"]) / layer["n"]


def _relu_cov_full(mu_a, Sig_a, order):
    """ReLU of ``N(mu_a, Sig_a)``: ``(mean [H], cov [H, H], Phi [H])``, Hermite order ``order``."""
    mb, vb, Phi, phi, s, al = relu_moments(mu_a, anp.diag(Sig_a))
    cov = anp.outer(Phi, Phi) * Sig_a
    Sn = Sig_a
    he_prev, he = anp.ones_like(al), al            # He_0, He_1
    herm = [he_prev, he]
    fact = 1.0
    for n in range(2, order + 1):
        Sn = Sn * Sig_a
        fact *= n
        u = phi * herm[n - 2] / s ** (n - 1)
        cov = cov + anp.outer(u, u) * Sn / fact
        herm.append(al * herm[-1] - (len(herm) - 1) * herm[-2])   # He_{k+1} = x He_k - k He_{k-1}
    H = mu_a.shape[0]
    eye = anp.eye(H)
    cov = cov * (1.0 - eye) + anp.diag(vb)
    return mb, cov, Phi


def propagate_full(layers, m, S, order=3):
    """Covariance-aware propagation of ``x ~ N(m [D], S [D, D])`` (normalised units).

    Returns ``(M [E], S_out [E, E], K [D, E])`` with ``K = Cov[x, f(x)]``.
    """
    mu, Sig, K = m, S, S
    for i, layer in enumerate(layers):
        sn = math.sqrt(layer["n"])
        B = layer["B"]
        mu_a = _linear_mean(layer, mu)
        BS = anp.dot(B, Sig)
        Sig_a = anp.dot(BS, B.T) / layer["n"] + anp.diag(_weight_noise(layer, mu, anp.diag(Sig)))
        K_a = anp.dot(K, B.T) / sn
        if i == len(layers) - 1:
            return mu_a, Sig_a, K_a
        mu, Sig, Phi = _relu_cov_full(mu_a, Sig_a, order)
        K = K_a * Phi[None, :]


def propagate_diagonal(layers, m, S):
    """The thesis' factorised propagation (eqs. 2.62-2.67 corrected) of ``x ~ N(m, diag S)``.

    Returns ``(M [E], v_out [E], K [D, E])``; ``K`` is Stein's ``Cov[x, f(x)]`` carried with
    the full ``S`` (the thesis' eq. 2.68 variant is :func:`cross_cov_eq268`).
    """
    mu, var, K = m, anp.diag(S), S
    for i, layer in enumerate(layers):
        sn = math.sqrt(layer["n"])
        B = layer["B"]
        mu_a = _linear_mean(layer, mu)
        v_a = anp.dot(B * B, var) / layer["n"] + _weight_noise(layer, mu, var)
        K_a = anp.dot(K, B.T) / sn
        if i == len(layers) - 1:
            return mu_a, v_a, K_a
        mu, var, Phi, _, _, _ = relu_moments(mu_a, v_a)
        K = K_a * Phi[None, :]


def cross_cov_eq268(K_stein, v_out, S):
    """Thesis eq. 2.68, ``diag(v_L) = Sigma_io diag(v_in)^-1 Sigma_io^T``, made determined.

    The system is under-determined (``E`` equations, ``E D`` unknowns, signs free); we take each
    output's direction from Stein's ``K_stein [D, E]`` and scale it so that the diagonal of
    eq. 2.68 holds: ``Sigma_io[:, e] = c_e K[:, e]``, ``c_e^2 K_e^T diag(v_in)^-1 K_e = v_e``.
    This attributes *all* output variance to the input, so it over-states ``|C|``.
    """
    v_in = anp.maximum(anp.diag(S), _TINY)
    q = anp.sum(K_stein * K_stein / v_in[:, None], axis=0)          # [E]
    ok = q > _TINY
    q_safe = anp.where(ok, q, 1.0)                                   # double-where guard
    c = anp.where(ok, anp.sqrt(anp.maximum(v_out, 0.0) / q_safe), 0.0)
    return K_stein * c[None, :]


def consistent_output_cov(v_out, K, S_in):
    """Output covariance for the diagonal propagation that is jointly possible with ``K``.

    The thesis' factorised pass gives variances ``v_out [E]`` that can be smaller than the part
    ``K^T S_in^-1 K`` that the cross-covariance ``K = Cov[x, f] [D, E]`` alone implies; the
    joint covariance of ``[x, f]`` is then not positive semi-definite and a rollout breaks
    (seen at the second step on the pendulum). We keep the explained part (with its cross-output
    terms) and add the unexplained remainder of each variance, floored at 0:
    ``S = K^T S_in^-1 K + diag(max(v_out - diag(K^T S_in^-1 K), 0))``, so ``S - K^T S_in^-1 K``
    is PSD and each variance is ``max(v_out, explained)``.
    """
    D = anp.shape(S_in)[0]
    jitter = 1e-10 * anp.trace(S_in) / D + 1e-12      # S_in = 0 (point input) gives 0
    explained = anp.dot(anp.transpose(K), anp.linalg.solve(S_in + jitter * anp.eye(D), K))
    explained = 0.5 * (explained + anp.transpose(explained))
    return explained + anp.diag(anp.maximum(v_out - anp.diag(explained), 0.0))

# ---------------------------------------------------------------------------------------------
# the whole predict_moments, and the layout it reads
# ---------------------------------------------------------------------------------------------
def moments_reference(layers, stats, m, S, propagation="full", order=3, cross_cov="stein"):
    """``PBPModel.predict_moments`` in these statements: ``x ~ N(m [D], S [D, D])`` in the
    model's units -> ``(M [E], S_out [E, E], C [D, E])``, ``C = Cov[x, f(x)]``.

    ``layers`` the stacked layers (:func:`stacked_layers`), ``stats = (x_mean [D], x_std [D],
    y_mean [E], y_std [E])`` the standardisation, ``propagation`` ``"full"`` (Hermite order
    ``order``) or ``"diagonal"``, ``cross_cov`` ``"stein"`` or ``"eq268"`` (diagonal only).
    """
    xm, xs, ym, ys = stats
    mn = (m - xm) / xs
    Sn = S / np.outer(xs, xs)
    if propagation == "full":
        Mo, So, K = propagate_full(layers, mn, Sn, order)
    else:
        Mo, vo, K = propagate_diagonal(layers, mn, Sn)
        if cross_cov == "eq268":
            K = cross_cov_eq268(K, vo, Sn)
        So = consistent_output_cov(vo, K, Sn)
    M_out = Mo * ys + ym
    S_out = So * np.outer(ys, ys)
    C = K * xs[:, None] * ys[None, :]
    return M_out, S_out, C


def stacked_layers(net: Net) -> list:
    """The ``E`` networks of ``net`` as one wide network: the layer dicts of this module's
    propagation (``B, b, Vw, vb, n``; layers after the first block-diagonal, ``E`` blocks)."""
    E = net.E
    layers = []
    for l, (M, V) in enumerate(zip(net.views(net.M), net.views(net.V), strict=False)):
        o, i = M.shape[1], M.shape[2]
        if l == 0:
            B = M[:, :, :-1].reshape(E * o, i - 1)
            Vw = V[:, :, :-1].reshape(E * o, i - 1)
        else:
            B = np.zeros((E * o, E * (i - 1)))
            Vw = np.zeros((E * o, E * (i - 1)))
            for e in range(E):
                B[e * o:(e + 1) * o, e * (i - 1):(e + 1) * (i - 1)] = M[e, :, :-1]
                Vw[e * o:(e + 1) * o, e * (i - 1):(e + 1) * (i - 1)] = V[e, :, :-1]
        layers.append({"B": B, "b": M[:, :, -1].reshape(E * o),
                       "Vw": Vw, "vb": V[:, :, -1].reshape(E * o), "n": float(i)})
    return layers


# ---------------------------------------------------------------------------------------------
# the posterior's storage and the ADF / EP updates (numpy)
# ---------------------------------------------------------------------------------------------
def gamma_update(a, b, lz0, lz1, lz2):
    """Moment matching of a Gamma factor through ``log Z, log Z1, log Z2`` (arrays).

    Returns ``(a_new, b_new, ok)``; ``ok`` is False where the result is not a valid Gamma
    (shape <= 1, rate <= 0, non-finite), where callers keep the old values.
    """
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        a_new = 1.0 / (np.exp(lz2 - 2.0 * lz1 + lz0) * (a + 1.0) / a - 1.0)
        b_new = 1.0 / (np.exp(lz2 - lz1) * (a + 1.0) / b - np.exp(lz1 - lz0) * a / b)
    ok = np.isfinite(a_new) & np.isfinite(b_new) & (a_new > 1.0) & (b_new > 0.0)
    return a_new, b_new, ok



class Net:
    """State of ``E`` stacked PBP networks in flat buffers with per-layer views.

    ``M``, ``V`` and the EP sites are flat ``[E * P]`` buffers, layer-major: layer ``l``
    occupies one contiguous block, viewed as ``[E, V_l, V_{l-1}+1]`` (last column the bias), so
    every per-layer operation works on contiguous memory and the ADF update is a handful of
    calls over all weights.  :meth:`to_rows` / :meth:`from_rows` convert to ``[E, P]`` with
    each network's weights in the reference order (layer, output unit, input unit).
    """

    FLAT = ("M", "V", "site_m", "site_v", "site_a", "site_b")
    ARRAYS = FLAT + ("a_gam", "b_gam", "a_lam", "b_lam")

    def __init__(self, sizes, E):
        self.sizes = tuple(int(s) for s in sizes)      # (D, V_1, ..., V_{L-1}, 1)
        self.E = int(E)
        self.shapes = [(self.sizes[l + 1], self.sizes[l] + 1) for l in range(len(self.sizes) - 1)]
        self.counts = [o * i for o, i in self.shapes]
        self.P = int(sum(self.counts))
        self.starts = np.cumsum([0] + [self.E * c for c in self.counts])
        for name in self.FLAT:
            setattr(self, name, np.zeros(self.E * self.P))
        self.a_gam = np.full(self.E, _A0)
        self.b_gam = np.full(self.E, _B0)
        self.a_lam = np.full(self.E, _A0)
        self.b_lam = np.full(self.E, _B0)

    def views(self, flat):
        """Per-layer views ``[E, V_l, V_{l-1}+1]`` of a flat buffer."""
        return [flat[self.starts[l]:self.starts[l + 1]].reshape((self.E,) + self.shapes[l])
                for l in range(len(self.shapes))]

    def to_rows(self, flat):
        return np.concatenate([v.reshape(self.E, -1) for v in self.views(flat)], axis=1)

    def from_rows(self, rows, flat):
        off = 0
        for v, c in zip(self.views(flat), self.counts, strict=False):
            v[...] = rows[:, off:off + c].reshape(v.shape)
            off += c

    def initialise(self, rng):
        for Ml, (o, i) in zip(self.views(self.M), self.shapes, strict=False):
            Ml[...] = rng.standard_normal((self.E, o, i)) / math.sqrt(i)
        self.V[...] = _V_INIT
        self.site_m[...] = 0.0
        self.site_v[...] = _SITE_V_INIT
        self.site_a[...] = 0.0
        self.site_b[...] = 0.0
        self.a_gam[:] = _A0
        self.b_gam[:] = _B0
        self.a_lam[:] = _A0
        self.b_lam[:] = _B0



class ADFTrainer:
    """The sequential per-point ADF pass, with preallocated buffers and views."""

    def __init__(self, net: Net):
        self.net = net
        self.Ml = net.views(net.M)
        self.Vl = net.views(net.V)
        self.gM = np.zeros_like(net.M)
        self.gV = np.zeros_like(net.M)
        self.gMl = net.views(self.gM)
        self.gVl = net.views(self.gV)
        self.MV = [np.zeros_like(v) for v in self.Ml]        # M^2 + V per layer
        self.tmp = [np.zeros_like(v) for v in self.Ml]
        self.n = [s[1] for s in net.shapes]
        self.sn = [math.sqrt(n) for n in self.n]
        E = net.E
        # per-layer input buffers with the bias entry (mean 1, variance 0) in place
        self.mz = [np.ones((E, n)) for n in self.n]
        self.vz = [np.zeros((E, n)) for n in self.n]
        self.T1 = np.empty_like(net.M)
        self.T2 = np.empty_like(net.M)
        self.ok = np.empty(net.M.shape, dtype=bool)
        self.ok2 = np.empty(net.M.shape, dtype=bool)
        self.reverted = 0
        self._starts = np.asarray(net.starts, dtype=np.int64)
        self._n_out = np.array([s[0] for s in net.shapes], dtype=np.int64)
        self._n_in = np.array([s[1] for s in net.shapes], dtype=np.int64)

    def epoch(self, X1, Y, order, kernel=None):
        """ADF updates for the points ``order`` (in that order) of ``X1 [N, D+1]`` (normalised,
        the constant 1 appended), ``Y [N, E]``: by :meth:`step` point by point, or, given the
        compiled ``kernel`` module (:mod:`pilco_agent.models.pbp.kernel`), by its
        ``adf_epoch``."""
        if kernel is not None:
            net = self.net
            self.reverted += int(kernel.adf_epoch(
                net.M, net.V, self._starts, self._n_out, self._n_in,
                np.ascontiguousarray(X1, dtype=float), np.ascontiguousarray(Y, dtype=float),
                np.asarray(order, dtype=np.int64), net.a_gam, net.b_gam))
        else:
            for i in order:
                self.step(X1[i], Y[i])

    def step(self, x1, y):
        """One ADF update for the point ``x1 = [x, 1]`` (normalised), targets ``y [E]``.

        The numpy reference of :func:`pilco_agent.models.pbp.kernel.adf_epoch`."""
        net = self.net
        L = len(self.Ml)
        Ml, Vl, n, sn, mz, vz = self.Ml, self.Vl, self.n, self.sn, self.mz, self.vz
        cache = []
        # ---- forward (layer 1 input is deterministic and shared by all networks)
        mz[0][...] = x1
        for l in range(L):
            M, V = Ml[l], Vl[l]
            m_in, v_in = mz[l], vz[l]
            ma = np.matmul(M, m_in[:, :, None])[:, :, 0]
            ma *= 1.0 / sn[l]
            if l == 0:
                va = np.matmul(V, (m_in * m_in)[:, :, None])[:, :, 0]
            else:
                MV = self.MV[l]
                np.multiply(M, M, out=MV)
                MV += V
                va = (np.matmul(MV, v_in[:, :, None])[:, :, 0]
                      + np.matmul(V, (m_in * m_in)[:, :, None])[:, :, 0])
            va *= 1.0 / n[l]
            if l == L - 1:
                break
            mb, vb, Phi, phi, s, al = relu_moments(ma, va)
            Phim = ndtr(-al)
            mz[l + 1][:, :-1] = mb
            vz[l + 1][:, :-1] = vb
            cache.append((Phi, Phim, phi, s, mb))
        m_out, v_out = ma[:, 0], va[:, 0]
        # ---- log Z, Z1, Z2 and the output deltas
        a, b = net.a_gam, net.b_gam
        r = y - m_out
        r2 = r * r
        vf = v_out + b / (a - 1.0)
        vf1 = v_out + b / a
        vf2 = v_out + b / (a + 1.0)
        lz0 = -0.5 * np.log(vf) - 0.5 * r2 / vf
        lz1 = -0.5 * np.log(vf1) - 0.5 * r2 / vf1
        lz2 = -0.5 * np.log(vf2) - 0.5 * r2 / vf2
        dm = (r / vf)[:, None]
        dv = (-0.5 / vf + 0.5 * r2 / (vf * vf))[:, None]
        # ---- backward, closed form
        for l in range(L - 1, -1, -1):
            M, V = Ml[l], Vl[l]
            m_in, v_in = mz[l], vz[l]
            gMv, gVv = self.gMl[l], self.gVl[l]
            np.multiply(dm[:, :, None], (m_in * (1.0 / sn[l]))[:, None, :], out=gMv)
            if l == 0:
                np.multiply(dv[:, :, None], (m_in * m_in * (1.0 / n[l]))[:, None, :], out=gVv)
                break
            tmp = self.tmp[l]
            np.multiply(dv[:, :, None], (v_in * (2.0 / n[l]))[:, None, :], out=tmp)
            tmp *= M
            gMv += tmp
            np.multiply(dv[:, :, None], ((m_in * m_in + v_in) * (1.0 / n[l]))[:, None, :],
                        out=gVv)
            # deltas for the layer's inputs (drop the bias entry)
            dmz = (np.matmul(dm[:, None, :], M)[:, 0, :-1] * (1.0 / sn[l])
                   + (2.0 / n[l]) * m_in[:, :-1] * np.matmul(dv[:, None, :], V)[:, 0, :-1])
            dvz = np.matmul(dv[:, None, :], self.MV[l])[:, 0, :-1] * (1.0 / n[l])
            Phi, Phim, phi, s, mb = cache[l - 1]
            phis = phi / s
            dm = dmz * Phi + dvz * 2.0 * mb * Phim
            dv = dmz * 0.5 * phis + dvz * (Phi - mb * phis)
        # ---- ADF update of all weights, invalid updates reverted element-wise
        Mf, Vf, gM, gV, T1, T2, ok, ok2 = (net.M, net.V, self.gM, self.gV, self.T1, self.T2,
                                          self.ok, self.ok2)
        with np.errstate(over="ignore", invalid="ignore"):
            np.multiply(gM, gM, out=T1)
            np.multiply(gV, 2.0, out=T2)
            T1 -= T2
            np.multiply(Vf, Vf, out=T2)
            T1 *= T2
            np.subtract(Vf, T1, out=T1)             # new variances
            np.multiply(Vf, gM, out=T2)             # mean increments
            np.greater(T1, 1e-100, out=ok)
            np.isfinite(T2, out=ok2)
            ok &= ok2
        if ok.all():
            Mf += T2
            Vf[...] = T1
        else:
            self.reverted += int(ok.size - np.count_nonzero(ok))
            T2 += Mf
            np.copyto(Mf, T2, where=ok)
            np.copyto(Vf, T1, where=ok)
        # ---- q(gamma) by moment matching (pre-update moments)
        a_new, b_new, okg = gamma_update(a, b, lz0, lz1, lz2)
        net.a_gam = np.where(okg, a_new, a)
        net.b_gam = np.where(okg, b_new, b)

    def refine_prior(self, block):
        """One EP sweep over the prior factors ``N(w | 0, 1/lambda)``, ``block`` weights at a
        time in the reference order; ``q(lambda)`` is updated after every block."""
        net = self.net
        E = net.E
        views = [net.views(getattr(net, k)) for k in ("M", "V", "site_m", "site_v", "site_a",
                                                         "site_b")]
        for l, count in enumerate(net.counts):
            M, V, SM, SV, SA, SB = (v[l].reshape(E, count) for v in views)
            for start in range(0, count, block):
                sl = slice(start, min(count, start + block))
                self._prior_block(M[:, sl], V[:, sl], SM[:, sl], SV[:, sl], SA[:, sl],
                                  SB[:, sl])

    def _prior_block(self, m, v, sm, sv, sa, sb):
        net = self.net
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            vc_nat = 1.0 / v - sv
            mc_nat = m / v - sm
            vc = 1.0 / vc_nat
            mc = mc_nat * vc
            ac = net.a_lam[:, None] - sa
            bc = net.b_lam[:, None] + sb
            ok = (vc > 0) & (bc > 0) & (ac > 1) & (vc < 1e6)
            if not ok.any():
                return
            v0 = vc + bc / (ac - 1.0)
            v1 = vc + bc / ac
            v2 = vc + bc / (ac + 1.0)
            mc2 = mc * mc
            lz0 = -0.5 * np.log(v0) - 0.5 * mc2 / v0
            lz1 = -0.5 * np.log(v1) - 0.5 * mc2 / v1
            lz2 = -0.5 * np.log(v2) - 0.5 * mc2 / v2
            dmc = -mc / v0
            dvc = -0.5 / v0 + 0.5 * mc2 / (v0 * v0)
            m_new = mc + vc * dmc
            v_new = vc - vc * vc * (dmc * dmc - 2.0 * dvc)
            a_new, b_new, okg = gamma_update(ac, bc, lz0, lz1, lz2)
            ok &= okg & np.isfinite(m_new) & (v_new > 1e-100)
            sa_new = np.where(ok, a_new - ac, sa)
            sb_new = np.where(ok, bc - b_new, sb)
            np.copyto(sm, m_new / v_new - mc_nat, where=ok)
            np.copyto(sv, 1.0 / v_new - vc_nat, where=ok)
        # q(lambda) = prior x sites: for block=1 this is the reference's running update
        a_lam = net.a_lam + (sa_new - sa).sum(axis=1)
        b_lam = net.b_lam - (sb_new - sb).sum(axis=1)
        sa[...] = sa_new
        sb[...] = sb_new
        np.copyto(m, m_new, where=ok)
        np.copyto(v, v_new, where=ok)
        good = (a_lam > 1.0) & (b_lam > 0.0) & np.isfinite(a_lam) & np.isfinite(b_lam)
        net.a_lam = np.where(good, a_lam, net.a_lam)
        net.b_lam = np.where(good, b_lam, net.b_lam)


def point_forward(net, Xn):
    """PBP's factorised forward pass at point inputs ``Xn [N, D]`` (normalised) through all
    ``E`` networks: output means and variances ``([N, E], [N, E])``, normalised units."""
    N, D = Xn.shape
    E = net.E
    # layout [E, units, N]: every layer is one batched matmul per moment
    m = np.broadcast_to(Xn.T[None], (E, D, N))
    v = None                                   # the input is deterministic
    layers = list(zip(net.views(net.M), net.views(net.V), strict=False))
    ones = np.ones((E, 1, N))
    for l, (M, V) in enumerate(layers):
        nin = M.shape[2]
        m1 = np.concatenate([m, ones], axis=1)
        ma = np.matmul(M, m1) / math.sqrt(nin)
        if v is None:
            va = np.matmul(V, m1 * m1) / nin
        else:
            v1 = np.concatenate([v, np.zeros((E, 1, N))], axis=1)
            va = (np.matmul(M * M, v1) + np.matmul(V, m1 * m1 + v1)) / nin
        if l == len(layers) - 1:
            break
        m, v = relu_moments_np(ma, va)[:2]
    return ma[:, 0, :].T, va[:, 0, :].T
