"""A global plan on the model's mean, and an RBF policy start that follows it.

The policy search (:mod:`pilco_agent.rollout.search`) is local. On the pendulum the GP agent's
final policy sits in a swing-up with an extra pump (true J 18-26) although its own model holds a
plan near the best achievable J (15.3, ``benchmarks/thesis_J.py``): session 21's
``benchmarks/study_guided_search.py`` found that plan by dynamic programming on the model's
mean, and an L-BFGS search started from a policy that follows it ends near 15.4. This module
is that start:

* :func:`value_iteration` and :func:`greedy_plan`: finite-horizon dynamic programming of the
  deterministic system ``x' = step(x, u)`` over a :class:`StateGrid` (bilinear interpolation of
  the cost-to-go, angle dimensions periodic) and a few action levels; the cost of a step is the
  cost of the state it reaches (the convention of the expected return, ``t = 1..H``). A grid is
  exponential in the state dimension, so this is for systems of at most
  :data:`MAX_PLAN_STATE_DIM` state dimensions;
* :func:`follow_plan`: RBF parameters whose centres are plan states and whose pseudo-targets
  are the plan's actions (``arcsin(u / u_max)``, the squashing's inverse), except near the
  target (cost below ``near_cost``), where a grid plan chatters between levels and the current
  policy's own output is kept;
* :func:`guided_start`: both on a fitted model, what the agent offers its search beside the
  warm start (``guided_search``).

Conventions: states ``[..., D]`` (angles unwrapped; the grid reads them modulo ``2 pi``),
actions ``[..., U]``, ``u_max [U]``.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from pilco_agent.rollout.layout import StateLayout

#: the largest state dimension :func:`guided_start` plans for (a grid of ``n^D`` points)
MAX_PLAN_STATE_DIM = 2
#: the largest action dimension (``n_levels^U`` actions per grid point)
MAX_PLAN_ACTION_DIM = 2
#: model inputs per ``predict_mean`` call of a plan (the grid has ~700k): small enough that a
#: model's temporaries ([training points, block] for a GP, [units, block] for PBP) stay in cache;
#: 1000 makes the pendulum's guided start 1.5x faster than 20000 (``benchmarks/bench_plan.py``)
PLAN_BLOCK = 1_000


@dataclass(frozen=True)
class StateGrid:
    """A regular grid: ``axes[d]`` the points of dimension ``d``; a periodic dimension's axis
    covers ``[0, 2 pi)`` and wraps, the others are clamped to their ends."""

    axes: tuple
    periodic: tuple

    def __post_init__(self):
        if len(self.axes) != len(self.periodic) or not self.axes:
            raise ValueError("a StateGrid needs one axis and one periodic flag per dimension")
        for a in self.axes:
            if np.ndim(a) != 1 or len(a) < 2 or not np.all(np.diff(a) > 0):
                raise ValueError("every grid axis must be increasing with at least 2 points")

    @property
    def shape(self) -> tuple:
        return tuple(len(a) for a in self.axes)

    @property
    def points(self) -> np.ndarray:
        """``[n, D]``, the last dimension varying fastest."""
        mesh = np.meshgrid(*self.axes, indexing="ij")
        return np.stack([m.ravel() for m in mesh], axis=-1)

    def interpolation(self, x) -> tuple[np.ndarray, np.ndarray]:
        """Multilinear interpolation of states ``x [n, D]``: flat grid indices ``[n, 2^D]`` and
        weights ``[n, 2^D]`` (summing to 1)."""
        x = np.asarray(x, float)
        lo_idx, frac = [], []
        for d, (axis, per) in enumerate(zip(self.axes, self.periodic, strict=True)):
            step = axis[1] - axis[0]
            if per:
                f = np.mod(x[:, d], 2 * np.pi) / step
                i0 = np.floor(f).astype(int)
                a = f - i0
                lo_idx.append((i0 % len(axis), (i0 + 1) % len(axis)))
            else:
                f = (np.clip(x[:, d], axis[0], axis[-1]) - axis[0]) / step
                i0 = np.clip(np.floor(f).astype(int), 0, len(axis) - 2)
                a = f - i0
                lo_idx.append((i0, i0 + 1))
            frac.append(a)
        strides = np.cumprod((1,) + self.shape[::-1])[-2::-1]       # row-major strides
        idx, wts = [], []
        for corner in itertools.product((0, 1), repeat=len(self.axes)):
            flat = sum(lo_idx[d][c] * strides[d] for d, c in enumerate(corner))
            w = np.prod([frac[d] if c else 1 - frac[d] for d, c in enumerate(corner)], axis=0)
            idx.append(flat)
            wts.append(w)
        return np.stack(idx, axis=1), np.stack(wts, axis=1)


def state_grid(states, angle_dims=(), n_points: int | None = None, n_angle: int = 320,
               margin: float = 0.5) -> StateGrid:
    """The grid :func:`guided_start` plans on: angle dimensions over ``[0, 2 pi)`` with
    ``n_angle`` points, the others over the range of the visited ``states [n, D]`` widened by
    ``margin`` of it on each side, ``n_points`` points (default 2001 for one dimension, 241
    for two)."""
    states = np.asarray(states, float)
    if states.ndim != 2 or len(states) == 0:
        raise ValueError(f"states must be a non-empty [n, D] array, got shape {states.shape}")
    D = states.shape[1]
    if n_points is None:
        n_points = 2001 if D == 1 else 241
    axes, periodic = [], []
    for d in range(D):
        if d in angle_dims:
            axes.append(np.arange(n_angle) * (2 * np.pi / n_angle))
            periodic.append(True)
        else:
            lo, hi = float(states[:, d].min()), float(states[:, d].max())
            pad = margin * max(hi - lo, 1e-3)
            axes.append(np.linspace(lo - pad, hi + pad, int(n_points)))
            periodic.append(False)
    return StateGrid(tuple(axes), tuple(periodic))


def action_levels(u_max, n_levels: int = 9) -> np.ndarray:
    """``[n_levels^U, U]``: every combination of ``n_levels`` evenly spaced values in
    ``[-u_max, u_max]`` per action dimension."""
    u_max = np.atleast_1d(np.asarray(u_max, float))
    if int(n_levels) < 2:
        raise ValueError(f"n_levels must be >= 2, got {n_levels}")
    per_dim = [np.linspace(-u, u, int(n_levels)) for u in u_max]
    return np.array(list(itertools.product(*per_dim)), float)


def _successors(step, cost, x, u):
    """``(x' [n, D], cost(x') [n])``; a successor that is not finite (a model extrapolating
    without bound) costs ``inf`` and is replaced by its predecessor, so it is never chosen."""
    nxt = np.asarray(step(x, u), float)
    bad = ~np.all(np.isfinite(nxt), axis=1)
    nxt = np.where(bad[:, None], x, nxt)
    with np.errstate(invalid="ignore", over="ignore"):
        c = np.asarray(cost(nxt), float)
    return nxt, np.where(bad | ~np.isfinite(c), np.inf, c)


def value_iteration(step, cost, grid: StateGrid, levels, horizon: int) -> np.ndarray:
    """Cost-to-go ``V [horizon + 1, n_grid]`` (``V[t]``: with ``t`` steps done, ``V[H] = 0``) of
    ``x' = step(x [n, D], u [n, U])`` with step cost ``cost(x') [n]``. Every grid point's
    successor under every level is computed once (the system is time-invariant); a successor
    that is not finite costs ``inf``."""
    if int(horizon) < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    levels = np.asarray(levels, float)
    pts = grid.points
    n, L = len(pts), len(levels)
    nxt, c = _successors(step, cost, np.repeat(pts, L, axis=0), np.tile(levels, (n, 1)))
    c = c.reshape(n, L)
    idx, wts = grid.interpolation(nxt)
    idx, wts = idx.reshape(n, L, -1), wts.reshape(n, L, -1)
    V = np.zeros((int(horizon) + 1, n))
    for t in range(int(horizon) - 1, -1, -1):
        V[t] = np.min(c + _interpolate(V[t + 1], idx, wts), axis=1)
    return V


def _interpolate(values, idx, wts):
    """``sum_k values[idx[..., k]] wts[..., k]``, a zero weight contributing nothing even
    where the value is ``inf``."""
    with np.errstate(invalid="ignore"):
        return np.sum(np.where(wts > 0, values[idx] * wts, 0.0), axis=-1)


def greedy_plan(step, cost, grid: StateGrid, levels, V, x0):
    """The plan of the cost-to-go ``V`` from ``x0 [D]`` on the continuous system: at every step
    the level minimising ``cost(x') + V[t + 1](x')``. Returns ``(states [H, D]`` (before each
    action), ``actions [H, U]``, ``costs [H])`` (the cost of each reached state)."""
    levels = np.asarray(levels, float)
    H, L = V.shape[0] - 1, len(levels)
    x = np.asarray(x0, float).reshape(1, -1)
    states, actions, costs = [], [], []
    for t in range(H):
        nxt, c = _successors(step, cost, np.repeat(x, L, axis=0), levels)
        idx, wts = grid.interpolation(nxt)
        best = int(np.argmin(c + _interpolate(V[t + 1], idx, wts)))
        states.append(x[0])
        actions.append(levels[best])
        costs.append(c[best])
        x = nxt[best:best + 1]
    return np.array(states), np.array(actions), np.array(costs)


def plan_centres(horizon: int, n_basis: int) -> np.ndarray:
    """Indices of the plan states that become centres: every second state of the first
    ``2 n_basis`` steps (the motion and the start of the hold), fewer if the plan is shorter."""
    return np.arange(0, min(int(horizon), 2 * int(n_basis)), 2)[:int(n_basis)]


def follow_plan(policy, layout: StateLayout, params, states, actions, cost,
                near_cost: float = 0.2, centre_idx=None) -> np.ndarray:
    """RBF parameters (``policy``'s size, an :class:`~pilco_agent.policies.rbf.RBFPolicy`) that
    follow a plan ``states [H, D]``, ``actions [H, U]``: centres at the plan states of
    :func:`plan_centres` (or ``centre_idx``, ``n_basis`` indices; a shorter plan repeats its
    last state),
    pseudo-targets ``arcsin(u / u_max)`` (clipped to ``+-0.999``), except where the state's cost
    is below ``near_cost``: there the current policy's (``params``) preliminary output;
    length-scales the current policy's."""
    states, actions = np.asarray(states, float), np.asarray(actions, float)
    N = policy.n_basis
    idx = plan_centres(len(states), N) if centre_idx is None else np.asarray(centre_idx, int)
    idx = np.concatenate([idx, np.full(N - len(idx), len(states) - 1, int)])
    S = states[idx]
    Z = layout.policy_point(S)                                    # [N, P]
    u_max = np.atleast_1d(np.asarray(policy.u_max, float))
    target = np.arcsin(np.clip(actions[idx] / u_max, -0.999, 0.999)).T     # [U, N]
    current = np.asarray(policy._preliminary(Z, params)).T                   # [U, N]
    near = np.asarray(cost(S), float) < near_cost
    _, _, log_ell = policy.unpack(params)
    return policy.pack(Z, np.where(near[None, :], current, target), np.asarray(log_ell))


def mean_step(model, layout: StateLayout, block: int | None = None):
    """``step(x [n, D], u [n, U]) -> x + model mean of the change [n, D]``, the model's mean
    called in blocks of ``block`` inputs (default :data:`PLAN_BLOCK`; bounded memory whatever
    its predict builds)."""
    def step(x, u):
        b = PLAN_BLOCK if block is None else int(block)
        X = layout.model_point(x, u)
        return x + np.concatenate([model.predict_mean(X[i:i + b]) for i in range(0, len(X), b)])
    return step


def guided_start_fits(policy, layout: StateLayout) -> bool:
    """Whether :func:`guided_start` can plan for ``policy`` on ``layout``: an RBF policy and at
    most :data:`MAX_PLAN_STATE_DIM` state and :data:`MAX_PLAN_ACTION_DIM` action dimensions."""
    from pilco_agent.policies.rbf import RBFPolicy
    return (isinstance(policy, RBFPolicy) and layout.state_dim <= MAX_PLAN_STATE_DIM
            and layout.action_dim <= MAX_PLAN_ACTION_DIM)


def guided_start(model, policy, cost, layout: StateLayout, m0, horizon: int, visited,
                 n_levels: int = 9, near_cost: float = 0.2, block: int | None = None):
    """``(params, plan_J)``: a start for the policy search that follows the best plan of the
    model's mean from ``m0 [D]`` over ``horizon`` steps (:func:`value_iteration` on
    :func:`state_grid` of the ``visited [n, D]`` states, :func:`follow_plan` from the policy's
    current parameters); ``plan_J`` the plan's cost sum on the model mean. ``ValueError`` for a
    state or action dimension the grid cannot cover."""
    if not guided_start_fits(policy, layout):
        raise ValueError(f"a guided start plans on a state grid for an RBF policy: at most "
                         f"{MAX_PLAN_STATE_DIM} state and {MAX_PLAN_ACTION_DIM} action "
                         f"dimensions, got a {type(policy).__name__} with "
                         f"{layout.state_dim} and {layout.action_dim}")

    step = mean_step(model, layout, block)
    grid = state_grid(visited, layout.angle_dims)
    levels = action_levels(policy.u_max, n_levels)
    V = value_iteration(step, cost, grid, levels, horizon)
    states, actions, costs = greedy_plan(step, cost, grid, levels, V, m0)
    params = follow_plan(policy, layout, policy.get_params(), states, actions, cost, near_cost)
    return params, float(np.sum(costs))
