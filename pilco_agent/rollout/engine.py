"""The one fast rollout: a numpy forward pass that returns the trajectory and the objective, and
its hand-chained reverse mode.

:mod:`pilco_agent.rollout.maths` states the maths; this module computes the same function
cheaply. Autograd records one graph node per elementary operation, and at the pendulum size the
~140 nodes of a step (feature moments, squashing, cost, the two regressions of the joint
``[z, u]`` and the state update) cost more than the GP itself. Here one forward pass,
:meth:`Engine.run`, walks the horizon in numpy, keeps what the backward pass needs, and records
the trajectory; :meth:`Engine.backward` chains the numpy VJP kernels of the pieces
(:mod:`pilco_agent.moments`, the costs' :meth:`~pilco_agent.costs.Cost.moment_kernel`) in
reverse. Three public functions use that one pass:

* :func:`expected_return` -- the objective as one autograd primitive per start (what policy
  search differentiates);
* :func:`rollout` -- the :class:`~pilco_agent.rollout.Trajectory` of the same pass, with every
  predicted state checked (:func:`~pilco_agent.rollout.check_state`); its ``value`` is the
  objective of that pass;
* :func:`propagate` -- one step as one autograd primitive.

Which kernels run is declared by the parts (the engine never looks at which methods a class
overrides; a class that overrides a part's maths without declaring its own kernel has none, set
by that base class' ``__init_subclass__``): the policy's
:attr:`~pilco_agent.policies.Policy.squashed_moments` (true: the engine squashes by hand; false:
it traces ``policy.moments``), a squashed policy's ``preliminary_kernel()`` (numpy
forward/backward of ``_preliminary_moments``, run without a trace:
:meth:`RBFPolicy.preliminary_kernel <pilco_agent.policies.RBFPolicy.preliminary_kernel>`;
``None``, the Policy default: ``_preliminary_moments`` is traced), the model's
:meth:`~pilco_agent.models.base.DynamicsModel.moment_kernel` (the GP's and the sparse GP's
``se_forward``/``se_backward``; ``None``, the default: ``predict_moments`` is traced) and the
cost's :meth:`~pilco_agent.costs.Cost.moment_kernel` (``None``: it traces
``cost.feature_moments``). Definiteness is the maths module's one treatment: every predicted
state covariance gets the model's measurement-noise floor
(:func:`~pilco_agent.rollout.maths.state_noise_floor`, a constant: the backward pass has no term
for it), so no state is more certain than the sensor and no covariance is clipped. A model
without kernels is a black box behind ``predict_moments``. Traced calls
are recorded on their own (a handful of nodes, :func:`_traced_call`) and pulled back inside the
hand-written pass, so any model, policy or cost that autograd can differentiate works. The VJPs
are first order only; gradients flow to the start ``(m0, S0)`` and the arrays of
``policy.prepare(params)``: the model's and the cost's parameters are constants here.
"""
from __future__ import annotations

import numpy as np
from autograd.core import VJPNode, add_outgrads
from autograd.tracer import getval, isbox, new_box, toposort, trace_stack
from threadpoolctl import threadpool_limits

from pilco_agent.autodiff import fused_primitive, is_traced
from pilco_agent.costs.base import objective
from pilco_agent.moments import (
    angle_features,
    angle_features_backward,
    angle_features_forward,
    squash_backward,
    squash_forward,
)
from pilco_agent.rollout.layout import StateLayout
from pilco_agent.rollout.maths import SOLVE_JITTER, start_pairs, state_noise_floor
from pilco_agent.rollout.trajectory import CovarianceError, Trajectory, check_state
from pilco_agent.validation import check_mean_cov


# ---------------------------------------------------------------------------------------------
# autograd plumbing: trace one black-box call, pull several cotangents back through it
# ---------------------------------------------------------------------------------------------
class _Join:
    """A virtual end node whose parents are the traced outputs of one call."""

    __slots__ = ("grads", "parents")

    def vjp(self, g):
        return self.grads


def _traced_call(fn, args, keep):
    """``fn(*args)`` (a tuple of outputs) for numpy ``args``.

    With ``keep``, the call runs under a fresh autograd trace and the result is
    ``(values, vjp)`` with ``vjp(cotangents) -> [grad per argument]`` (``None`` where an
    argument or a cotangent does not contribute); without, ``(values, None)``.
    """
    if not keep:
        return tuple(fn(*args)), None
    roots = [VJPNode.new_root() for _ in args]
    with trace_stack.new_trace() as t:
        outs = fn(*[new_box(a, t, r) for a, r in zip(args, roots, strict=False)])
    values, nodes = [], []
    for o in outs:
        mine = isbox(o) and o._trace == t
        values.append(o._value if mine else getval(o))
        nodes.append(o._node if mine else None)

    def vjp(cotangents):
        grads = [None] * len(args)
        pairs = [(n, g) for n, g in zip(nodes, cotangents, strict=False)
                 if n is not None and g is not None]
        if not pairs:
            return grads
        join = _Join()
        join.parents = [n for n, _ in pairs]
        join.grads = [g for _, g in pairs]
        index = {r: i for i, r in enumerate(roots)}
        outgrads = {join: (None, False)}
        for node in toposort(join):
            outgrad = outgrads.pop(node)
            i = index.get(node)
            if i is not None:
                grads[i] = outgrad[0]
                continue
            for parent, ingrad in zip(node.parents, node.vjp(outgrad[0]), strict=False):
                outgrads[parent] = add_outgrads(outgrads.get(parent), ingrad)
        return grads

    return tuple(values), vjp


def flatten_prepared(prepared):
    """``(leaves, rebuild)`` for a policy's ``prepare`` output: an array, a float or a (nested)
    tuple, list or dict of them. Anything else raises ``TypeError``."""
    def leaf(x):
        return isbox(x) or isinstance(x, (np.ndarray, float, np.floating))

    def walk(x):
        if leaf(x):
            return [x], (lambda it: next(it))
        if isinstance(x, (tuple, list)):
            parts = [walk(v) for v in x]
            kind = type(x)
            return ([y for p in parts for y in p[0]],
                    lambda it: kind(p[1](it) for p in parts))
        if isinstance(x, dict):
            keys = list(x)
            parts = [walk(x[k]) for k in keys]
            return ([y for p in parts for y in p[0]],
                    lambda it: {k: p[1](it) for k, p in zip(keys, parts, strict=False)})
        raise TypeError(f"policy.prepare(params) must return arrays (or tuples, lists or dicts "
                        f"of arrays), got a {type(x).__name__}")

    leaves, build = walk(prepared)
    return leaves, (lambda values: build(iter(values)))


def _scatter_add(target, index, values, unique):
    """``target[index] += values``, accumulating repeated indices unless ``unique``."""
    if unique:
        target[index] += values
    else:
        np.add.at(target, index, values)


def _add(a, b):
    return b if a is None else (a if b is None else a + b)


# ---------------------------------------------------------------------------------------------
# numpy kernels of the glue (their statements are in maths.py)
# ---------------------------------------------------------------------------------------------
def _solve_jittered(A, B):
    """:func:`~pilco_agent.rollout.maths.solve_psd` in numpy; also the jittered matrix for the
    backward pass."""
    n = A.shape[0]
    scale = A.trace() / n + 1e-300
    Aj = A.copy()
    Aj.flat[::n + 1] += SOLVE_JITTER * scale                # A + j scale I
    return np.linalg.solve(Aj, B), Aj


def _solve_jittered_backward(Aj, X, gX):
    """Cotangents ``(gA, gB)`` of ``X = solve(A + j tr(A)/n I, B)`` (the jitter's dependence on
    ``A`` included)."""
    n = Aj.shape[0]
    gB = np.linalg.solve(Aj.T, gX)
    gAj = -gB @ X.T
    gAj.flat[::n + 1] += (SOLVE_JITTER / n) * gAj.trace()  # + d(jitter)/dA
    return gAj, gB


def _floor_control_variance(S_u, C_pu, X1):
    """:func:`~pilco_agent.rollout.maths.floor_control_variance` in numpy; returns
    ``(S_u, floored)``."""
    if S_u.shape != (1, 1):
        return S_u, False
    explained = float(C_pu[:, 0] @ X1[:, 0])
    if S_u[0, 0] >= explained:
        return S_u, False
    return np.array([[explained]]), True


def _features(A, m, S):
    """Angle features of a state as numpy, with the backward cache (``None`` if no angles)."""
    if not A:
        return m, S, None
    mz, Sz, _, cache = angle_features_forward(m, S, A)
    return mz, Sz, cache


def _features_backward(cache, gmz, gSz):
    if cache is None:
        return gmz, gSz
    return angle_features_backward(cache, gmz, gSz)


class Engine:
    """Numpy forward and backward of a rollout for fixed ``model``, ``policy``, ``layout``
    (and ``cost``, ``exploration``, ``discount`` for the objective)."""

    def __init__(self, model, policy, layout: StateLayout, cost=None, exploration=0.0,
                 discount=1.0):
        self.model, self.policy = model, policy
        self.D, self.U, self.F = layout.state_dim, layout.action_dim, layout.feature_dim
        self.A = [int(a) for a in layout.angle_dims]
        self.pi = np.array(layout.policy_inputs, dtype=int)
        self.mi = np.array(layout.model_inputs, dtype=int)
        pi, mi = self.pi, self.mi
        self.unique = len(set(pi.tolist())) == pi.size and len(set(mi.tolist())) == mi.size
        self.ix_mm, self.ix_pp = np.ix_(mi, mi), np.ix_(pi, pi)
        self.ix_xm = np.ix_(np.arange(self.D), mi)
        self.floor = np.diag(state_noise_floor(model))                  # [D, D]
        if self.floor.shape != (self.D, self.D):
            raise ValueError(f"{type(model).__name__}.noise_variance has "
                             f"{self.floor.shape[0]} entries but the state is {self.D}-D")
        self.squashed = bool(policy.squashed_moments)
        kernel = policy.preliminary_kernel if self.squashed else None
        self.pol_kernel = None if kernel is None else kernel()
        self.mod_kernel = model.moment_kernel()     # None: predict_moments under a trace
        self.u_max = np.asarray(policy.u_max, float)
        self.cost, self.exploration, self.discount = cost, float(exploration), discount
        if cost is not None:
            if cost.state_dim != self.D:
                raise ValueError(f"the cost is defined on a {cost.state_dim}-D state but the "
                                 f"layout's state is {self.D}-D")
            self.cost_A = [int(a) for a in cost.angle_dims]
            self.share = self.cost_A == self.A      # one feature computation per state
            self.cost_kernel = cost.moment_kernel()

    # -- one step ----------------------------------------------------------------------------
    def step_forward(self, m, S, mz, Sz, leaves, rebuild, keep):
        """``((m', S', mu_u, S_u), cache)`` (``cache`` is ``None`` without ``keep``)."""
        pi, mi = self.pi, self.mi
        mp = mz[pi]
        Sz_p = Sz[:, pi]
        Sp = Sz_p[pi]
        if self.pol_kernel is not None:         # the policy's own numpy kernels, no trace
            pol_forward, pol_backward = self.pol_kernel
            mu_a, S_a, C_pa, pc = pol_forward(mp, Sp, rebuild(leaves), keep)
            pol_vjp = (lambda g: pol_backward(pc, *g)) if keep else None
            mu_u, S_u, C_pu, sq = squash_forward(mu_a, S_a, C_pa, self.u_max)
        elif self.squashed:
            def pol(mp, Sp, *lv):
                return self.policy._preliminary_moments(mp, Sp, rebuild(lv))
            (mu_a, S_a, C_pa), pol_vjp = _traced_call(pol, [mp, Sp] + leaves, keep)
            mu_u, S_u, C_pu, sq = squash_forward(mu_a, S_a, C_pa, self.u_max)
        else:
            def pol(mp, Sp, *lv):
                return self.policy.moments(mp, Sp, prepared=rebuild(lv))
            (mu_u, S_u, C_pu), pol_vjp = _traced_call(pol, [mp, Sp] + leaves, keep)
            sq = None
        X1, Sp_j = _solve_jittered(Sp, C_pu)
        C_zu = np.dot(Sz_p, X1)                                          # Cov[z, u] [F, U]
        S_u, floored = _floor_control_variance(0.5 * (S_u + S_u.T), C_pu, X1)
        mj = np.concatenate([mz, mu_u])
        Sj = np.concatenate([np.concatenate([Sz, C_zu], axis=1),
                             np.concatenate([C_zu.T, S_u], axis=1)], axis=0)
        mm = mj[mi]
        Sm = Sj[self.ix_mm]
        if self.mod_kernel is not None:         # the model's own numpy kernels, no trace
            mod_forward, mod_backward = self.mod_kernel
            M, S_D, C_mD, mc = mod_forward(mm, Sm, keep)
            mod_vjp = (lambda g: mod_backward(mc, *g)) if keep else None
        else:
            (M, S_D, C_mD), mod_vjp = _traced_call(self.model.predict_moments, [mm, Sm], keep)
        X2, Sm_j = _solve_jittered(Sm, C_mD)
        Sxm = Sj[self.ix_xm]
        C_xD = np.dot(Sxm, X2)                                           # Cov[x, Delta]
        m_next = m + M
        T = S + S_D + C_xD + C_xD.T
        S_next = 0.5 * (T + T.T) + self.floor       # the noise floor: a constant (maths)
        cache = None
        if keep:
            cache = (pol_vjp, sq, X1, Sp_j, Sz_p, mod_vjp, X2, Sm_j, Sxm, floored, C_pu)
        return (m_next, S_next, mu_u, S_u), cache

    def step_backward(self, cache, gm1, gS1, gmu_u=None, gS_u=None):
        """Cotangents of ``(m', S', mu_u, S_u)`` -> ``(gm, gS, gmz, gSz, g_leaves)``."""
        pol_vjp, sq, X1, Sp_j, Sz_p, mod_vjp, X2, Sm_j, Sxm, floored, C_pu = cache
        pi, mi, F, U = self.pi, self.mi, self.F, self.U
        gT = 0.5 * (gS1 + gS1.T)
        gm = gm1.copy()
        gS = gT.copy()
        gC_xD = gT + gT.T
        gSxm = gC_xD @ X2.T
        gSm, gC_mD = _solve_jittered_backward(Sm_j, X2, Sxm.T @ gC_xD)
        gmm, gSm_model = mod_vjp([gm1, gT, gC_mD])
        gSm = _add(gSm, gSm_model)
        gmj = np.zeros(F + U)
        gSj = np.zeros((F + U, F + U))
        if gmm is not None:
            _scatter_add(gmj, mi, gmm, self.unique)
        _scatter_add(gSj, self.ix_mm, gSm, self.unique)
        _scatter_add(gSj, self.ix_xm, gSxm, self.unique)
        gmz = gmj[:F].copy()
        gSz = gSj[:F, :F].copy()
        gmu = _add(gmj[F:], gmu_u)
        gC_zu = gSj[:F, F:] + gSj[F:, :F].T
        gSu = _add(0.5 * (gSj[F:, F:] + gSj[F:, F:].T), gS_u)
        gSz_p = gC_zu @ X1.T
        gX1 = Sz_p.T @ gC_zu
        g_expl = 0.0
        if floored:     # S_u was replaced by C_pu^T X1 (X1 = Sp^-1 C_pu): route its cotangent
            g_expl = float(gSu[0, 0])
            gSu = np.zeros_like(gSu)
            gX1 = gX1 + g_expl * C_pu
        gSp, gC_pu = _solve_jittered_backward(Sp_j, X1, gX1)
        if floored:
            gC_pu = gC_pu + g_expl * X1
        if sq is not None:
            grads = pol_vjp(list(squash_backward(sq, gmu, gSu, gC_pu)))
        else:
            grads = pol_vjp([gmu, gSu, gC_pu])
        gmp, gSp_pol, g_leaves = grads[0], grads[1], grads[2:]
        gSp = _add(gSp, gSp_pol)
        _scatter_add(gSz, (slice(None), pi), gSz_p, self.unique)
        if gmp is not None:
            _scatter_add(gmz, pi, gmp, self.unique)
        _scatter_add(gSz, self.ix_pp, gSp, self.unique)
        return gm, gS, gmz, gSz, g_leaves

    # -- the cost (on its features) ----------------------------------------------------------
    def cost_forward(self, cz, cS, keep):
        """``(E[c], Var[c], cache)`` for the cost's features ``N(cz, cS)``."""
        if self.cost_kernel is not None:
            c, v, kc = self.cost_kernel[0](cz, cS)
            return c, v, (True, kc)
        (c, v), vjp = _traced_call(self.cost.feature_moments, [cz, cS], keep)
        return c, v, (False, vjp)

    def cost_backward(self, cache, gc, gv):
        """-> cotangents of the cost's features ``(g_cz, g_cS)``."""
        kernel, c = cache
        if kernel:
            return self.cost_kernel[1](c, gc, gv)
        g = c([gc, gv])
        return g[0], g[1]

    def objective_backward(self, v, g):
        """Cotangents ``(gc, gv)`` of ``objective(c, v, b)`` (autograd's tie rule for the
        ``maximum``)."""
        if self.exploration == 0.0:
            return g, 0.0
        mx = max(v, 1e-16)
        tie = float(v == mx) / (1.0 + float(v == 1e-16))
        return g, g * self.exploration * 0.5 / np.sqrt(mx) * tie

    # -- the whole horizon from one start ------------------------------------------------------
    def run(self, m0, S0, leaves, rebuild, horizon, keep, check=None, context=""):
        """The forward pass: ``(value, steps, cache)``.

        ``value = sum_t discount^(t-1) objective(E[c_t], Var[c_t], exploration)``; ``steps`` the
        per-step ``(m, S, E[c], Var[c], mu_u, S_u)`` of states ``1..horizon``; ``cache``
        feeds :meth:`backward` (``None`` without ``keep``). ``check(t, m, S)`` (numpy values)
        runs on each new state before anything else uses it, and with it a step whose model or
        policy refuses its (non-finite) inputs raises :class:`CovarianceError` naming the step
        and the state it started from.
        """
        m, S = m0, S0
        mz, Sz, fc = _features(self.A, m, S)
        total = 0.0
        record, steps = [], []
        for t in range(int(horizon)):
            if t > 0 and not self.share:
                mz, Sz, fc = _features(self.A, m, S)
            try:
                (m1, S1, mu_u, S_u), sc = self.step_forward(m, S, mz, Sz, leaves, rebuild,
                                                            keep)
            except (ValueError, FloatingPointError) as exc:
                if check is None:
                    raise
                where = ((f"{context}: " if context else "")
                         + f"the {type(self.model).__name__} rollout")
                raise CovarianceError(
                    f"{where} broke down at step {t + 1} ({exc}); it started from a predicted "
                    f"state with mean {np.asarray(m).tolist()} and largest variance "
                    f"{float(np.max(np.diag(S))):.3g}: the model's predictions diverge along "
                    f"this trajectory", step=t + 1) from exc
            if check is not None:
                check(t + 1, m1, S1)
            fc_in, m, S = fc, m1, S1
            if self.share:
                mz, Sz, fc = _features(self.A, m, S)
                cz, cS, cfc = mz, Sz, None
            else:
                cz, cS, cfc = _features(self.cost_A, m, S)
            c, v, cc = self.cost_forward(cz, cS, keep)
            total = total + (self.discount ** t) * objective(c, v, self.exploration)
            steps.append((m, S, c, v, mu_u, S_u))
            if keep:
                record.append((fc_in, sc, cfc, cc, v))
        cache = (record, fc if self.share else None, len(leaves)) if keep else None
        return np.float64(total), steps, cache

    def backward(self, cache, g):
        """-> ``(gm0, gS0, g_leaves)`` for the cotangent ``g`` of the value."""
        record, final_fc, n_leaves = cache
        D, F = self.D, self.F
        g_leaves = [None] * n_leaves
        gm, gS = np.zeros(D), np.zeros((D, D))          # state t+1, direct paths
        gmz, gSz = np.zeros(F), np.zeros((F, F))        # layout features of state t+1
        next_fc = final_fc                              # their feature cache
        for t in range(len(record) - 1, -1, -1):
            fc_in, sc, cfc, cc, v = record[t]
            gc, gv = self.objective_backward(v, g * (self.discount ** t))
            a, b = self.cost_backward(cc, gc, gv)
            if self.share:
                gmz, gSz = _add(gmz, a), _add(gSz, b)
            else:
                fm, fS = _features_backward(cfc, a, b)
                gm, gS = gm + fm, gS + fS
            if self.share or t < len(record) - 1:
                fm, fS = _features_backward(next_fc, gmz, gSz)
                gm, gS = gm + fm, gS + fS
            gm, gS, gmz, gSz, gl = self.step_backward(sc, gm, gS)
            g_leaves = [_add(x, y) for x, y in zip(g_leaves, gl, strict=False)]
            next_fc = fc_in
        if record:
            fm, fS = _features_backward(next_fc, gmz, gSz)
            gm, gS = gm + fm, gS + fS
        return gm, gS, g_leaves


# ---------------------------------------------------------------------------------------------
# the two primitives
# ---------------------------------------------------------------------------------------------
def _step_kernel(ctx, m, S, mz, Sz, *leaves, keep):
    engine, rebuild = ctx
    out, cache = engine.step_forward(m, S, mz, Sz, list(leaves), rebuild, keep=keep)
    return out, cache


def _step_reverse(cache, args, argnums, g):
    gm, gS, gmz, gSz, g_leaves = args[0][0].step_backward(cache, *g)
    return [None, gm, gS, gmz, gSz, *g_leaves]


def _step_shapes(ctx, *arrays):
    D, U = ctx[0].D, ctx[0].U
    return (D,), (D, D), (U,), (U, U)


_step = fused_primitive(_step_kernel, _step_reverse, _step_shapes)


def _return_kernel(ctx, m0, S0, *leaves, keep):
    engine, rebuild, horizon = ctx
    value, _, cache = engine.run(m0, S0, list(leaves), rebuild, horizon, keep=keep)
    return (value,), cache


def _return_reverse(cache, args, argnums, g):
    gm0, gS0, g_leaves = args[0][0].backward(cache, g[0])
    return [None, gm0, gS0, *g_leaves]


_return = fused_primitive(_return_kernel, _return_reverse, lambda ctx, *arrays: ((),))


def _prepared(policy, params):
    return flatten_prepared(policy.prepare(policy.get_params() if params is None else params))


# ---------------------------------------------------------------------------------------------
# public
# ---------------------------------------------------------------------------------------------
def propagate(m, S, model, policy, layout: StateLayout, params=None, *, prepared=None,
              features=None):
    """One step ``N(m [D], S [D, D]) -> N(m', S')``; returns ``(m', S', mu_u [U], S_u [U, U])``.

    ``prepared`` is ``policy.prepare(params)`` and ``features`` the ``(mz, Sz)`` of
    ``angle_features(m, S, layout.angle_dims)``, when the caller already has them.
    Differentiable by autograd w.r.t. ``m``, ``S``, ``features`` and the policy's parameters
    (one primitive: :meth:`Engine.step_forward` / :meth:`Engine.step_backward`).
    """
    if prepared is None:
        prepared = policy.prepare(policy.get_params() if params is None else params)
    leaves, rebuild = flatten_prepared(prepared)
    if features is None:
        mz, Sz, _ = angle_features(m, S, layout.angle_dims)
    else:
        mz, Sz = features
    if not is_traced(m, S, mz, Sz, *leaves):
        m, S, mz, Sz = (np.asarray(x, float) for x in (m, S, mz, Sz))
    return _step((Engine(model, policy, layout), rebuild), m, S, mz, Sz, *leaves)


def expected_return(params, model, policy, cost, m0, S0, horizon: int, layout: StateLayout,
                    exploration: float = 0.0, discount: float = 1.0):
    """``J(psi) = sum_t gamma^(t-1) (E[c_t] + b sqrt(Var[c_t]))`` over ``t = 1..horizon``.

    Differentiable by autograd with respect to ``params`` (the policy's flat vector; ``None``:
    its current ones) and the starts. ``m0``/``S0`` may be a single start or lists of starts
    (thesis eq. 3.16), averaged. The horizon from each start is one autograd primitive over
    :meth:`Engine.run` (the pass :func:`rollout` reports) and :meth:`Engine.backward`; only
    ``policy.prepare(params)`` and the parts' traced moment functions are recorded by autograd.
    """
    leaves, rebuild = _prepared(policy, params)
    engine = Engine(model, policy, layout, cost, exploration, discount)
    starts = start_pairs(m0, S0)
    total = 0.0
    for m_start, S_start in starts:
        if not is_traced(m_start, S_start, *leaves):
            m_start, S_start = np.asarray(m_start, float), np.asarray(S_start, float)
        total = total + _return((engine, rebuild, int(horizon)), m_start, S_start, *leaves)[0]
    return total / len(starts)


def rollout(model, policy, cost, m0, S0, horizon: int, layout: StateLayout, params=None,
            context: str = "", exploration: float = 0.0, discount: float = 1.0) -> Trajectory:
    """Predict ``horizon`` steps from ``x_0 ~ N(m0 [D], S0 [D, D])`` (numpy values).

    The forward pass of :func:`expected_return` (:meth:`Engine.run`): the trajectory's
    ``value`` is the objective ``expected_return`` computes for this start with the same
    ``exploration`` and ``discount``. Every predicted state is checked (:func:`check_state`): a
    non-finite mean or covariance or a covariance that is not PSD raises
    :class:`CovarianceError` naming the model, the step and ``context`` (the agent passes its
    iteration). BLAS runs on one thread, as in :func:`~pilco_agent.rollout.optimize_policy`, so
    the reported value is bit for bit the objective the optimiser saw."""
    m0, S0 = check_mean_cov(m0, S0, layout.state_dim, "initial state")
    leaves, rebuild = _prepared(policy, params)
    leaves = [getval(x) for x in leaves]
    engine = Engine(model, policy, layout, cost, exploration, discount)
    with threadpool_limits(1, "blas"):   # as in policy search: the same round-off, and faster
        value, steps, _ = engine.run(m0, S0, leaves, rebuild, horizon, keep=False,
                                     check=lambda t, m, S: check_state(t, m, S, model, context),
                                     context=context)
    U = layout.action_dim
    col = list(zip(*steps, strict=False)) if steps else [[]] * 6
    return Trajectory(
        means=np.array([m0, *col[0]]).reshape(-1, layout.state_dim),
        covs=np.array([S0, *col[1]]).reshape(-1, layout.state_dim, layout.state_dim),
        cost_mean=np.array(col[2], dtype=float), cost_var=np.array(col[3], dtype=float),
        action_means=np.array(col[4], dtype=float).reshape(-1, U),
        action_covs=np.array(col[5], dtype=float).reshape(-1, U, U),
        value=float(value),
        exploration=float(exploration), discount=float(discount))
