"""Fast moment propagation through a PBP network: numpy forward, hand-written reverse mode.

:func:`pilco_agent.models.pbp.maths.moments_reference` states the maths with
``autograd.numpy`` (the oracle of this module, ``tests/test_pbp_vjp.py``); tracing it costs
hundreds of graph nodes per call (a 4-50-50-50-50-1 pair of networks: ~0.5 s for the gradient of a
40-step rollout).  Here the same computation of :meth:`PBPModel.predict_moments
<pilco_agent.models.pbp.PBPModel.predict_moments>` -- input standardisation, the ``"full"`` or
``"diagonal"`` pass, the eq. 2.68 cross-covariance, the consistent output covariance of the
diagonal pass and the output scaling -- is

* a numpy forward pass over per-fit constants (:class:`Plan`: weight means scaled by
  ``1/sqrt(n)``, weight variances by ``1/n``, ``(B^2 + Vw)/n`` for the diagonal pass and the
  diagonal blocks of the block-diagonal layers ``l > 1``, whose products are done block by
  block), and
* one autograd primitive (:func:`moments`) whose VJP is the hand-chained reverse pass of that
  forward pass.

Conventions are those of :mod:`pilco_agent.models.pbp.maths`: ``S`` is treated as a general
matrix (no symmetrisation), so the gradient with respect to ``S`` is the one autograd gives for the
reference statements; ``np.maximum(x, 0)`` passes ``1``, ``1/2`` or ``0`` of the cotangent for
``x > 0``, ``x == 0``, ``x < 0`` (autograd's rule).  The floor ``s = sqrt(max(v, 1e-300))`` of
the ReLU's standard deviation is treated as inactive (pre-activation variances include the bias
variance, which is positive).  First order only; gradients flow to ``m`` and ``S``, the fitted
weights are constants.
"""
from __future__ import annotations

import math

import numpy as np

from pilco_agent.autodiff import plan_moments
from pilco_agent.models.pbp.maths import relu_moments_np

__all__ = ["Plan", "backward", "forward", "moments"]

_TINY = 1e-300


class _Layer:
    """Constants of one stacked layer (see :class:`Plan`)."""

    __slots__ = ("BBVn", "BBVnT", "Bs", "BsT", "Vn", "VnT", "blocks", "blocksT", "bs", "vbn")

    def __init__(self, layer, E, block_diagonal):
        n = float(layer["n"])
        sn = math.sqrt(n)
        B = np.asarray(layer["B"], float)
        Vw = np.asarray(layer["Vw"], float)
        self.Bs = B / sn
        self.BsT = np.ascontiguousarray(self.Bs.T)
        self.bs = np.asarray(layer["b"], float) / sn
        self.Vn = Vw / n
        self.VnT = np.ascontiguousarray(self.Vn.T)
        self.vbn = np.asarray(layer["vb"], float) / n
        self.BBVn = (B * B + Vw) / n
        self.BBVnT = np.ascontiguousarray(self.BBVn.T)
        self.blocks = self.blocksT = None
        H_out, H_in = B.shape
        if block_diagonal and E > 1 and H_out % E == 0 and H_in % E == 0:
            o, i = H_out // E, H_in // E
            blk = np.stack([self.Bs[e * o:(e + 1) * o, e * i:(e + 1) * i] for e in range(E)])
            full = np.zeros_like(self.Bs)
            for e in range(E):
                full[e * o:(e + 1) * o, e * i:(e + 1) * i] = blk[e]
            if np.array_equal(full, self.Bs):         # really block-diagonal
                self.blocks = blk                                        # [E, o, i]
                self.blocksT = np.ascontiguousarray(np.transpose(blk, (0, 2, 1)))

    def left(self, A):
        """``Bs @ A`` for ``A [H_in, k]``."""
        if self.blocks is None:
            return np.dot(self.Bs, A)
        E, o, i = self.blocks.shape
        return np.matmul(self.blocks, A.reshape(E, i, -1)).reshape(E * o, -1)

    def left_t(self, A):
        """``Bs^T @ A`` for ``A [H_out, k]``."""
        if self.blocks is None:
            return np.dot(self.BsT, A)
        E, o, i = self.blocks.shape
        return np.matmul(self.blocksT, A.reshape(E, o, -1)).reshape(E * i, -1)

    def sandwich(self, A):
        """``Bs @ A @ Bs^T`` for ``A [H_in, H_in]`` (a fresh array)."""
        X = self.left(A)                                  # [H_out, H_in]
        if self.blocks is None:
            return np.dot(X, self.BsT)
        return self.left(np.ascontiguousarray(X.T)).T.copy()

    def sandwich_t(self, A):
        """``Bs^T @ A @ Bs`` for ``A [H_out, H_out]`` (a fresh array)."""
        X = self.left_t(A)                                # [H_in, H_out]
        if self.blocks is None:
            return np.dot(X, self.Bs)
        return self.left_t(np.ascontiguousarray(X.T)).T.copy()


class Plan:
    """Everything :func:`moments` needs, computed once per fit.

    ``layers`` are the stacked layer dicts of :func:`pilco_agent.models.pbp.maths.stacked_layers`
    (``B, b, Vw, vb, n``; layers after the first block-diagonal with ``E`` blocks),
    ``stats = (x_mean [D], x_std [D], y_mean [E], y_std [E])``, ``propagation``
    ``"full"``/``"diagonal"``, ``order`` the Hermite order of the full pass, ``cross_cov``
    ``"stein"``/``"eq268"``.
    """

    def __init__(self, layers, E, stats, propagation="full", order=3, cross_cov="stein"):
        self.layers = [_Layer(layer, E, l > 0) for l, layer in enumerate(layers)]
        self.xm, self.xs, self.ym, self.ys = (np.asarray(a, float).copy() for a in stats)
        self.xs2 = np.outer(self.xs, self.xs)
        self.ys2 = np.outer(self.ys, self.ys)
        self.xys = self.xs[:, None] * self.ys[None, :]
        self.D = self.xm.shape[0]
        self.E = self.ym.shape[0]
        self.configure(propagation, order, cross_cov)

    def configure(self, propagation, order, cross_cov):
        """Set the propagation settings (the model's attributes may change after a fit)."""
        self.propagation = propagation
        self.order = int(order)
        self.cross_cov = cross_cov
        self.settings = (propagation, self.order, cross_cov)
        self.inv_sqrt_fact = [1.0 / math.sqrt(math.factorial(k)) for k in range(self.order + 1)]


# ---------------------------------------------------------------------------------------------
# the ReLU's moments (numpy) and their derivatives
# ---------------------------------------------------------------------------------------------
def _max0_grad(x):
    """Autograd's share of a cotangent passed by ``maximum(x, 0)``: 1, 1/2, 0."""
    return np.where(x > 0, 1.0, np.where(x == 0, 0.5, 0.0))


def _hermite(al, count):
    """``[He_0(al), ..., He_{count-1}(al)]`` (probabilists')."""
    he = [np.ones_like(al), al]
    while len(he) < count:
        k = len(he) - 1
        he.append(al * he[-1] - k * he[-2])
    return he[:max(count, 1)]


# ---------------------------------------------------------------------------------------------
# "full" propagation (normalised units)
# ---------------------------------------------------------------------------------------------
def _full_forward(plan, m, S, keep):
    """``(M [E], S_out [E, E], K [D, E], cache)`` of
    :func:`pilco_agent.models.pbp.maths.propagate_full`."""
    order = plan.order
    isf = plan.inv_sqrt_fact
    mu, Sig, K = m, S, S
    cache = []
    last = len(plan.layers) - 1
    for l, L in enumerate(plan.layers):
        mu_a = np.dot(L.Bs, mu) + L.bs
        Sig_a = L.sandwich(Sig)
        dg = np.einsum("ii->i", Sig_a)                  # writable view of the diagonal
        dg += np.dot(L.Vn, mu * mu + np.diagonal(Sig)) + L.vbn
        K_a = np.dot(K, L.BsT)
        if l == last:
            if keep:
                cache.append((mu, None))
            return mu_a, Sig_a, K_a, cache
        v = dg.copy()
        mb, vb, vb_raw, Phi, Phim, phi, s, al = relu_moments_np(mu_a, v)
        he = _hermite(al, order)                          # He_0 .. He_{order-1}
        # w_k = u_k / sqrt(k!), u_1 = Phi, u_k = phi He_{k-2} / s^(k-1)
        w = [None, Phi * isf[1]]
        sp = np.ones_like(s)
        for k in range(2, order + 1):
            sp = sp * s
            w.append(phi * he[k - 2] / sp * isf[k])
        T = np.outer(w[order], w[order])
        for k in range(order - 1, 0, -1):
            T *= Sig_a
            T += np.outer(w[k], w[k])
        T *= Sig_a                                        # sum_k U_k Sig^k / k!
        np.einsum("ii->i", T)[...] = vb
        K_out = K_a * Phi[None, :]
        if keep:
            cache.append((mu, (Sig_a, K_a, w, he, mb, vb_raw, Phi, Phim, phi, s, al)))
        mu, Sig, K = mb, T, K_out
    raise AssertionError("unreachable")


def _full_backward(plan, cache, gM, gS, gK):
    """Cotangents of ``(M, S_out, K)`` -> ``(gm [D], gS [D, D])`` (normalised units)."""
    order = plan.order
    g_mu_a, g_Sig_a, g_K_a = gM, gS, gK
    for l in range(len(plan.layers) - 1, -1, -1):
        L = plan.layers[l]
        mu = cache[l][0]
        # ---- the linear layer: (mu, Sig, K) -> (mu_a, Sig_a, K_a)
        gdg = np.diagonal(g_Sig_a)
        t = np.dot(L.VnT, gdg)
        g_mu = L.left_t(g_mu_a[:, None])[:, 0] + 2.0 * mu * t
        g_Sig = L.sandwich_t(g_Sig_a)
        np.einsum("ii->i", g_Sig)[...] += t
        g_K = np.dot(g_K_a, L.Bs)
        if l == 0:
            return g_mu, g_Sig + g_K
        # ---- the ReLU of the layer before: (mu_a, Sig_a, K_a) of l-1 -> (mu, Sig, K)
        Sig_a, K_a, w, he, mb, vb_raw, Phi, Phim, phi, s, al = cache[l - 1][1]
        G = g_Sig.copy()
        g_vb = np.diagonal(g_Sig) * _max0_grad(vb_raw)
        np.einsum("ii->i", G)[...] = 0.0
        # d cov / d Sig_a = sum_k U_k Sig^(k-1) / (k-1)!  with U_k/(k-1)! = k w_k w_k^T
        Wm = np.outer(w[order], w[order] * float(order))
        for k in range(order - 1, 0, -1):
            Wm *= Sig_a
            Wm += np.outer(w[k], w[k] * float(k))
        Wm *= G
        # cotangents of w_k: (Q + Q^T) w_k with Q = G o Sig^k (the 1/k! is in w_k w_k)
        Q = G * Sig_a
        gw = [None] * (order + 1)
        for k in range(1, order + 1):
            if k > 1:
                Q *= Sig_a
            gw[k] = np.dot(Q, w[k]) + np.dot(w[k], Q)
        # w_1 = Phi/1 (also K_out = K_a Phi); w_k = phi He_{k-2} s^(1-k) / sqrt(k!)
        isf = plan.inv_sqrt_fact
        gPhi = gw[1] * isf[1] + np.einsum("dh,dh->h", g_K, K_a)
        g_al = gPhi * phi
        g_s = np.zeros_like(s)
        sp = np.ones_like(s)
        for k in range(2, order + 1):
            sp = sp * s
            # d w_k / d al = -phi He_{k-1} s^(1-k) isf_k ; d w_k / d s = -(k-1) w_k / s
            g_al -= gw[k] * phi * he[k - 1] / sp * isf[k]
            g_s -= gw[k] * (k - 1) * w[k] / s
        g_s -= g_al * al / s
        g_mu_a = g_al / s + g_mu * Phi + g_vb * 2.0 * mb * Phim
        phis = phi / s
        g_v = g_s / (2.0 * s) + g_mu * 0.5 * phis + g_vb * (Phi - mb * phis)
        g_Sig_a = Wm
        np.einsum("ii->i", g_Sig_a)[...] += g_v
        g_K_a = g_K * Phi[None, :]
    raise AssertionError("unreachable")


# ---------------------------------------------------------------------------------------------
# "diagonal" propagation (normalised units)
# ---------------------------------------------------------------------------------------------
def _diag_forward(plan, m, S, keep):
    """``(M [E], v_out [E], K [D, E], cache)`` of
    :func:`pilco_agent.models.pbp.maths.propagate_diagonal`."""
    mu, var, K = m, np.diagonal(S).copy(), S
    cache = []
    last = len(plan.layers) - 1
    for l, L in enumerate(plan.layers):
        mu_a = np.dot(L.Bs, mu) + L.bs
        v_a = np.dot(L.BBVn, var) + np.dot(L.Vn, mu * mu) + L.vbn
        K_a = np.dot(K, L.BsT)
        if l == last:
            if keep:
                cache.append((mu, None))
            return mu_a, v_a, K_a, cache
        mb, vb, vb_raw, Phi, Phim, phi, s, al = relu_moments_np(mu_a, v_a)
        if keep:
            cache.append((mu, (K_a, mb, vb_raw, Phi, Phim, phi, s, al)))
        mu, var, K = mb, vb, K_a * Phi[None, :]
    raise AssertionError("unreachable")


def _diag_backward(plan, cache, gM, gv, gK):
    g_mu_a, g_v_a, g_K_a = gM, gv, gK
    for l in range(len(plan.layers) - 1, -1, -1):
        L = plan.layers[l]
        mu = cache[l][0]
        g_mu = np.dot(L.BsT, g_mu_a) + 2.0 * mu * np.dot(L.VnT, g_v_a)
        g_var = np.dot(L.BBVnT, g_v_a)
        g_K = np.dot(g_K_a, L.Bs)
        if l == 0:
            gS = g_K.copy()
            np.einsum("ii->i", gS)[...] += g_var
            return g_mu, gS
        K_a, mb, vb_raw, Phi, Phim, phi, s, al = cache[l - 1][1]
        g_vb = g_var * _max0_grad(vb_raw)
        g_al = np.einsum("dh,dh->h", g_K, K_a) * phi
        phis = phi / s
        g_mu_a = g_al / s + g_mu * Phi + g_vb * 2.0 * mb * Phim
        g_v_a = (-g_al * al / s) / (2.0 * s) + g_mu * 0.5 * phis + g_vb * (Phi - mb * phis)
        g_K_a = g_K * Phi[None, :]
    raise AssertionError("unreachable")


def _eq268_forward(K, v_out, S):
    """:func:`pilco_agent.models.pbp.maths.cross_cov_eq268` in numpy, with its cache."""
    dS = np.diagonal(S)
    v_in = np.maximum(dS, _TINY)
    q = np.sum(K * K / v_in[:, None], axis=0)
    ok = q > _TINY
    q_safe = np.where(ok, q, 1.0)
    vp = np.maximum(v_out, 0.0)
    x = vp / q_safe
    c = np.where(ok, np.sqrt(x), 0.0)
    return K * c[None, :], (K, v_out, dS, v_in, q_safe, ok, vp, x, c)


def _eq268_backward(cache, gK268):
    """-> ``(gK, gv_out, g_diag_S)``."""
    K, v_out, dS, v_in, q_safe, ok, vp, x, c = cache
    gK = gK268 * c[None, :]
    gc = np.sum(gK268 * K, axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        gx = np.where(ok, gc * 0.5 / np.sqrt(x), 0.0)
    gvp = gx / q_safe
    gq = np.where(ok, -gx * vp / (q_safe * q_safe), 0.0)
    gv_out = gvp * _max0_grad(v_out)
    gK += 2.0 * K * gq[None, :] / v_in[:, None]
    gv_in = -np.sum(gq[None, :] * K * K, axis=1) / (v_in * v_in)
    g_dS = gv_in * _max0_grad(dS - _TINY)
    return gK, gv_out, g_dS


def _consistent_forward(v_out, K, S):
    """:func:`pilco_agent.models.pbp.maths.consistent_output_cov` in numpy, with its cache."""
    D = S.shape[0]
    jitter = 1e-10 * np.trace(S) / D + 1e-12
    A = S + jitter * np.eye(D)
    X = np.linalg.solve(A, K)
    ex = np.dot(K.T, X)
    ex = 0.5 * (ex + ex.T)
    r = v_out - np.diagonal(ex)
    out = ex.copy()
    np.einsum("ii->i", out)[...] += np.maximum(r, 0.0)
    return out, (A, X, K, r)


def _consistent_backward(cache, gout):
    """-> ``(gv_out, gK, gS)``."""
    A, X, K, r = cache
    D = A.shape[0]
    gr = np.diagonal(gout) * _max0_grad(r)
    gex = gout.copy()
    np.einsum("ii->i", gex)[...] -= gr
    gex = 0.5 * (gex + gex.T)
    gK = np.dot(X, gex.T)
    gX = np.dot(K, gex)
    Y = np.linalg.solve(A.T, gX)
    gK += Y
    gA = -np.dot(Y, X.T)
    gS = gA
    np.einsum("ii->i", gS)[...] += (1e-10 / D) * np.trace(gA)
    return gr, gK, gS


# ---------------------------------------------------------------------------------------------
# the whole predict_moments
# ---------------------------------------------------------------------------------------------
def forward(plan, m, S, keep=False):
    """``(M [E], S_out [E, E], C [D, E], cache)`` in the model's units for ``x ~ N(m, S)``
    (numpy arrays; no validation). ``cache`` is ``None`` without ``keep``."""
    mn = (m - plan.xm) / plan.xs
    Sn = S / plan.xs2
    if plan.propagation == "full":
        Mo, So, K, net = _full_forward(plan, mn, Sn, keep)
        extra = None
    else:
        Mo, vo, K, net = _diag_forward(plan, mn, Sn, keep)
        c268 = None
        if plan.cross_cov == "eq268":
            K, c268 = _eq268_forward(K, vo, Sn)
        So, ccons = _consistent_forward(vo, K, Sn)
        extra = (c268, ccons)
    out = (Mo * plan.ys + plan.ym, So * plan.ys2, K * plan.xys)
    return out + (((net, extra) if keep else None),)


def backward(plan, cache, gM, gS, gC):
    """Cotangents of ``(M, S_out, C)`` (``None`` for zero) -> ``(gm [D], gS [D, D])``."""
    net, extra = cache
    E, D = plan.E, plan.D
    gMo = np.zeros(E) if gM is None else np.asarray(gM, float) * plan.ys
    gSo = np.zeros((E, E)) if gS is None else np.asarray(gS, float) * plan.ys2
    gK = np.zeros((D, E)) if gC is None else np.asarray(gC, float) * plan.xys
    if plan.propagation == "full":
        gmn, gSn = _full_backward(plan, net, gMo, gSo, gK)
    else:
        c268, ccons = extra
        gvo, gK2, gSn_c = _consistent_backward(ccons, gSo)
        gK = gK + gK2
        g_dS = None
        if c268 is not None:
            gK, gvo268, g_dS = _eq268_backward(c268, gK)
            gvo = gvo + gvo268
        gmn, gSn = _diag_backward(plan, net, gMo, gvo, gK)
        gSn = gSn + gSn_c
        if g_dS is not None:
            np.einsum("ii->i", gSn)[...] += g_dS
    return gmn / plan.xs, gSn / plan.xs2


#: ``(M [E], S_out [E, E], C [D, E])`` of :meth:`PBPModel.predict_moments` for validated
#: ``m [D]``, ``S [D, D]``, with the hand-written VJP (w.r.t. ``m`` and ``S``).
moments = plan_moments(forward, backward)
