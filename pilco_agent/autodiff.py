"""Autograd glue for the hand-differentiated numpy kernels of the hot paths.

A moment-matching step has several array outputs (mean, covariance, cross-covariance) computed
by one numpy kernel whose reverse mode is written by hand. :func:`fused_primitive` makes such a
kernel *one* autograd primitive: the outputs travel as one flat array (one graph node instead of
dozens of recorded numpy operations), and the forward pass's intermediates reach the VJP without
being recomputed. Untraced calls skip autograd and run the plain kernel.
"""
from __future__ import annotations

import threading
from math import prod

import numpy as np
from autograd.extend import defvjp, defvjp_argnums, primitive


def is_traced(*values) -> bool:
    """True if any value is an autograd box (traced), which must not be converted to numpy."""
    return any(type(v).__module__.startswith("autograd") for v in values)


def _offsets(shapes):
    """``[(start, end)]`` of each shape's entries in the flat output."""
    spans, start = [], 0
    for s in shapes:
        spans.append((start, start + prod(s)))
        start += prod(s)
    return spans


@primitive
def _piece(out, a, b, shape):
    """``out[a:b]`` as an array of ``shape`` (``()``: a scalar): one graph node per output."""
    return out[a] if shape == () else out[a:b].reshape(shape)


def _piece_vjp(ans, out, a, b, shape):
    def vjp(g):
        full = np.zeros(out.shape)
        full[a:b] = np.ravel(g)
        return full
    return vjp


defvjp(_piece, _piece_vjp)


def fused_primitive(kernel, reverse, out_shapes):
    """Wrap a numpy kernel with a hand-written reverse mode as one autograd primitive.

    * ``kernel(*args, keep) -> (outputs, cache)``: ``outputs`` a tuple of arrays (or floats);
      ``cache`` the intermediates ``reverse`` needs (only required when ``keep`` is true).
    * ``reverse(cache, args, argnums, g_outputs) -> grads``: ``grads[i]`` is the gradient for
      ``args[i]``, for every ``i`` in ``argnums`` (other entries are ignored; ``None`` means zero).
    * ``out_shapes(*args) -> shapes`` of the outputs; called on traced arguments too, so it may
      use only their shapes.

    Returns ``f(*args) -> outputs``. Non-array arguments (plans, index lists) pass through
    untouched. The cache is handed from the forward pass to the VJP maker, which autograd calls
    right after it with the very output object, through one slot per thread (keyed by the
    output's identity); a call from anywhere else recomputes the forward pass, so a stale cache
    is never used and nothing accumulates.
    """
    slot = threading.local()

    @primitive
    def flat(*args):
        outputs, cache = kernel(*args, keep=True)
        out = np.concatenate([np.ravel(o) for o in outputs])
        slot.pending = (id(out), cache)
        return out

    def vjp_maker(argnums, ans, args, kwargs):
        pending = getattr(slot, "pending", None)
        slot.pending = None
        if pending is not None and pending[0] == id(ans):
            cache = pending[1]
        else:                                                   # not from our forward: redo it
            cache = kernel(*args, keep=True)[1]
        shapes = out_shapes(*args)
        spans = _offsets(shapes)

        def vjp(g):
            g_outputs = [g[a:b].reshape(s) for (a, b), s in zip(spans, shapes, strict=False)]
            grads = reverse(cache, args, argnums, g_outputs)
            return tuple(np.zeros(np.shape(args[i])) if grads[i] is None else grads[i]
                         for i in argnums)

        return vjp

    defvjp_argnums(flat, vjp_maker)

    def fused(*args):
        if not is_traced(*args):
            return kernel(*args, keep=False)[0]
        shapes = out_shapes(*args)
        out = flat(*args)
        return tuple(_piece(out, a, b, s)
                     for (a, b), s in zip(_offsets(shapes), shapes, strict=False))

    fused.flat, fused.vjp_maker, fused.slot = flat, vjp_maker, slot      # for tests
    return fused


def plan_moments(forward, backward):
    """``moments(plan, m [D], S [D, D]) -> (M [E], V [E, E], C [D, E])`` as one primitive.

    For a model whose moment kernel runs over per-fit constants ``plan`` (with ``plan.D``
    inputs and ``plan.E`` outputs): ``forward(plan, m, S, keep) -> (M, V, C, cache)`` and
    ``backward(plan, cache, gM, gV, gC) -> (gm, gS)``. Differentiable in ``m`` and ``S``; plain
    numpy when neither is traced. The primitive itself is ``moments.fused``.
    """
    def kernel(m, S, plan, keep):
        M, V, C, cache = forward(plan, m, S, keep=keep)
        return (M, V, C), cache

    fused = fused_primitive(
        kernel, lambda cache, args, argnums, g: backward(args[2], cache, *g),
        lambda m, S, plan: ((plan.E,), (plan.E, plan.E), (plan.D, plan.E)))

    def moments(plan, m, S):
        m = m if is_traced(m) else np.asarray(m, float)
        S = S if is_traced(S) else np.asarray(S, float)
        return fused(m, S, plan)

    moments.fused = fused
    return moments
