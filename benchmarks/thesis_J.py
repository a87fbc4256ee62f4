"""Which definition of J (and of the task) is the thesis' GP figure J = 15.02 consistent with?

Table 4.2 of the thesis reports a mean cumulative cost J = 15.02 over 100 GP runs (all
successful) and 23.76 for the BNN (success 0.74). Our 200 final GP evaluation episodes have
J >= 15.26. This script prints, for each plausible reading of J and of the task,

* the **best achievable J** (``J*``): the minimum over all torque sequences
  ``|u_t| <= u_max`` of the cost sum from the start state, by direct optimal control on the
  true dynamics: dynamic programming on a state grid (global, approximate) gives the swing-up,
  whose torques L-BFGS-B refines on an RK4 model (exact tangents, discrete adjoint; the same
  torques through the env's own ``solve_ivp`` step agree to the printed difference). A
  deterministic policy from a given start produces one torque sequence, so no policy does
  better than ``J*`` from that start; if ``J* > 15.02`` (and the expected ``J*`` over the
  start distribution is above it too) that reading cannot give the thesis' mean. The bound is
  numerical, not a proof: it is checked to lie below every episode any of our agents ran;
* the **largest possible J** (every step at the worst cost), which must be >= the BNN's 23.76;
* what our committed records (``docs/reproduction/results.jsonl.gz``) give under the reading
  where they hold the quantities needed (final evaluation episodes: J per episode; final trial:
  per-step costs; the model's predicted cost trajectory and predicted return).

Run: ``python benchmarks/thesis_J.py [--records docs/reproduction/results.jsonl.gz]``
(about 10 minutes of one core; ``--quick``: the base reading only) and
``python benchmarks/thesis_J.py --logdet`` (the figures 4.6-4.11 check: a GP fitted to swing-up
data, ``--pbp-epochs 350`` also a PBP network (slow); ``log det`` of the latent against the
noisy prediction). Both outputs committed in ``benchmarks/results/thesis_J.txt``.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

THESIS_GP_J = 15.02
THESIS_BNN_J = 23.76


@dataclasses.dataclass(frozen=True)
class Task:
    """The pendulum of eq. 4.1 and a saturating cost.

    ``pivot_inertia`` is the denominator of eq. 4.1, ``m l^2 / 4 + I`` (rod: 1/3);
    ``half_mgl = m g l / 2``; ``cost`` is ``"tip"`` (``d`` = tip distance to upright,
    ``d^2 = 2 l^2 (1 + cos theta)``) or ``"angle"`` (``d`` = angle to upright, wrapped to
    ``[-pi, pi]``); ``c = 1 - exp(-d^2 / (2 width^2))``. ``substeps`` RK4 steps per ``dt``.
    """

    pivot_inertia: float = 1.0 / 3.0
    b: float = 0.01
    half_mgl: float = 0.5 * 9.81
    l: float = 1.0
    u_max: float = 2.5
    dt: float = 0.1
    cost: str = "tip"
    width: float = 0.5
    substeps: int = 5

    def env_params(self):
        """The matching :class:`~pilco_agent.envs.pendulum.PendulumParams` (m = 1)."""
        from pilco_agent.envs.pendulum import PendulumParams
        m = 2.0 * self.half_mgl / (9.81 * self.l)
        return PendulumParams(m=m, l=self.l, g=9.81, b=self.b,
                              I=self.pivot_inertia - m * self.l**2 / 4.0)


def cost_and_slope(theta: np.ndarray, task: Task):
    """Saturating cost ``c [...]`` and ``dc/dtheta [...]`` at angles ``theta [...]``."""
    w2 = task.width**2
    if task.cost == "tip":
        d2 = 2.0 * task.l**2 * (1.0 + np.cos(theta))
        e = np.exp(-d2 / (2.0 * w2))
        return 1.0 - e, e * (-2.0 * task.l**2 * np.sin(theta)) / (2.0 * w2)
    if task.cost == "angle":
        err = np.mod(theta, 2.0 * np.pi) - np.pi
        e = np.exp(-err**2 / (2.0 * w2))
        return 1.0 - e, e * err / w2
    raise ValueError(f"cost must be 'tip' or 'angle', got {task.cost!r}")


def max_cost(task: Task) -> float:
    """The largest immediate cost (hanging straight down)."""
    return float(cost_and_slope(np.array(0.0), task)[0])


def _f(x: np.ndarray, u: np.ndarray, task: Task) -> np.ndarray:
    om, th = x[:, 0], x[:, 1]
    return np.stack([(u - task.b * om - task.half_mgl * np.sin(th)) / task.pivot_inertia, om], 1)


def _fx(x: np.ndarray, task: Task) -> np.ndarray:
    """Jacobian of the vector field ``[B, 2, 2]``."""
    B = len(x)
    A = np.zeros((B, 2, 2))
    A[:, 0, 0] = -task.b / task.pivot_inertia
    A[:, 0, 1] = -task.half_mgl * np.cos(x[:, 1]) / task.pivot_inertia
    A[:, 1, 0] = 1.0
    return A


def rollout(U: np.ndarray, x0: np.ndarray, task: Task, tangents: bool = False):
    """RK4 rollout of torque sequences ``U [B, T]`` (clipped to ``u_max``) from ``x0 [2]`` or
    ``[B, 2]``. Returns ``X [B, T+1, 2]``; with ``tangents`` also the one-step Jacobians
    ``A [B, T, 2, 2] = dx_{t+1}/dx_t`` and ``Bu [B, T, 2] = dx_{t+1}/du_t``."""
    U = np.clip(np.asarray(U, float), -task.u_max, task.u_max)
    Bn, T = U.shape
    x = np.broadcast_to(np.asarray(x0, float), (Bn, 2)).copy()
    h = task.dt / task.substeps
    fu = np.array([1.0 / task.pivot_inertia, 0.0])
    X = np.empty((Bn, T + 1, 2))
    X[:, 0] = x
    if tangents:
        A = np.empty((Bn, T, 2, 2))
        Bu = np.empty((Bn, T, 2))
    for t in range(T):
        u = U[:, t]
        if tangents:
            M = np.broadcast_to(np.eye(2), (Bn, 2, 2)).copy()
            m = np.zeros((Bn, 2))
        for _ in range(task.substeps):
            k1 = _f(x, u, task)
            x2 = x + 0.5 * h * k1
            k2 = _f(x2, u, task)
            x3 = x + 0.5 * h * k2
            k3 = _f(x3, u, task)
            x4 = x + h * k3
            k4 = _f(x4, u, task)
            if tangents:
                F1, F2, F3, F4 = _fx(x, task), _fx(x2, task), _fx(x3, task), _fx(x4, task)
                dM1 = F1 @ M
                dm1 = np.einsum("bij,bj->bi", F1, m) + fu
                dM2 = F2 @ (M + 0.5 * h * dM1)
                dm2 = np.einsum("bij,bj->bi", F2, m + 0.5 * h * dm1) + fu
                dM3 = F3 @ (M + 0.5 * h * dM2)
                dm3 = np.einsum("bij,bj->bi", F3, m + 0.5 * h * dm2) + fu
                dM4 = F4 @ (M + h * dM3)
                dm4 = np.einsum("bij,bj->bi", F4, m + h * dm3) + fu
                M = M + h / 6.0 * (dM1 + 2 * dM2 + 2 * dM3 + dM4)
                m = m + h / 6.0 * (dm1 + 2 * dm2 + 2 * dm3 + dm4)
            x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        X[:, t + 1] = x
        if tangents:
            A[:, t] = M
            Bu[:, t] = m
    return (X, A, Bu) if tangents else X


def weights(T: int, first: int = 1, last: int | None = None, gamma: float = 1.0):
    """Weights ``[T+1]`` of ``c(x_0) .. c(x_T)`` in J: ``gamma^t`` for ``first <= t <= last``
    (``last`` defaults to ``T``), 0 otherwise."""
    last = T if last is None else last
    t = np.arange(T + 1)
    return np.where((t >= first) & (t <= last), gamma ** t.astype(float), 0.0)


def objective(U: np.ndarray, x0, task: Task, w: np.ndarray, grad: bool = True):
    """``J [B] = sum_t w_t c(x_t)`` of torque sequences ``U [B, T]`` and (``grad``) its
    gradient ``[B, T]`` by the discrete adjoint (zero where ``|u| > u_max``, as clipped)."""
    if not grad:
        X = rollout(U, x0, task)
        return np.sum(w * cost_and_slope(X[..., 1], task)[0], axis=1)
    X, A, Bu = rollout(U, x0, task, tangents=True)
    c, dc = cost_and_slope(X[..., 1], task)
    J = np.sum(w * c, axis=1)
    T = U.shape[1]
    lam = np.zeros((len(U), 2))
    lam[:, 1] = w[T] * dc[:, T]
    G = np.empty_like(U, dtype=float)
    for t in range(T - 1, -1, -1):
        G[:, t] = np.einsum("bi,bi->b", Bu[:, t], lam)
        lam = np.einsum("bji,bj->bi", A[:, t], lam)
        lam[:, 1] += w[t] * dc[:, t]
    G[np.abs(U) > task.u_max] = 0.0
    return J, G


def _interp(V: np.ndarray, grid, om: np.ndarray, th: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of ``V [n_om, n_th]`` on ``grid = (om_g, th_g)`` at states
    ``(om, th)``: the angle periodic (grid ``[-pi, pi)``), the velocity clamped to the grid."""
    om_g, th_g = grid
    a = np.mod(th + np.pi, 2.0 * np.pi) / (th_g[1] - th_g[0])
    i0 = np.floor(a).astype(int)
    fa = a - i0
    i0 %= len(th_g)
    i1 = (i0 + 1) % len(th_g)
    bb = np.clip((om - om_g[0]) / (om_g[1] - om_g[0]), 0.0, len(om_g) - 1 - 1e-9)
    j0 = np.floor(bb).astype(int)
    fb = bb - j0
    return ((V[j0, i0] * (1 - fa) + V[j0, i1] * fa) * (1 - fb)
            + (V[j0 + 1, i0] * (1 - fa) + V[j0 + 1, i1] * fa) * fb)


def value_function(task: Task, w: np.ndarray, n_om: int = 241, n_th: int = 256,
                   n_u: int = 25, om_max: float = 12.0):
    """Dynamic programming on a state grid (angle periodic, ``|omega| <= om_max``; ``n_u``
    torque levels): ``(grid, [V_0 .. V_T])`` with ``V_t [n_om, n_th]`` the cost-to-go
    ``w_t c(x) + min_u V_{t+1}(x')``, ``V_T = w_T c``. Approximate (interpolation): used to
    find the globally best swing-up, whose torques L-BFGS-B then refines."""
    om_g = np.linspace(-om_max, om_max, n_om)
    th_g = -np.pi + 2.0 * np.pi * np.arange(n_th) / n_th
    O, TH = np.meshgrid(om_g, th_g, indexing="ij")
    X = np.stack([O.ravel(), TH.ravel()], 1)
    nxt = [rollout(np.full((len(X), 1), u), X, task)[:, 1]
           for u in np.linspace(-task.u_max, task.u_max, n_u)]
    c = cost_and_slope(TH, task)[0]
    T = len(w) - 1
    Vs = [None] * (T + 1)
    Vs[T] = w[T] * c
    for t in range(T - 1, -1, -1):
        Q = np.min([_interp(Vs[t + 1], (om_g, th_g), x[:, 0], x[:, 1]) for x in nxt], axis=0)
        Vs[t] = w[t] * c + Q.reshape(n_om, n_th)
    return (om_g, th_g), Vs


def greedy_torques(task: Task, x0, grid, Vs, n_u: int = 201) -> np.ndarray:
    """Torques ``[T]`` from ``x0 [2]`` minimising the interpolated cost-to-go at each step."""
    us = np.linspace(-task.u_max, task.u_max, n_u)
    x = np.asarray(x0, float)
    U = []
    for t in range(len(Vs) - 1):
        nx = rollout(us[:, None], np.broadcast_to(x, (n_u, 2)), task)[:, 1]
        k = int(np.argmin(_interp(Vs[t + 1], grid, nx[:, 0], nx[:, 1])))
        U.append(us[k])
        x = nx[k]
    return np.array(U)


def refine(task: Task, x0, w: np.ndarray, u0: np.ndarray):
    """L-BFGS-B on the torques in ``|u| <= u_max`` from ``u0 [T]``: ``(J, u [T])``."""
    def fun(z):
        J, G = objective(z[None], x0, task, w)
        return float(J[0]), G[0]
    res = minimize(fun, np.clip(u0, -task.u_max, task.u_max), jac=True, method="L-BFGS-B",
                   bounds=[(-task.u_max, task.u_max)] * len(u0),
                   options={"maxiter": 500, "ftol": 1e-12, "gtol": 1e-7})
    return float(res.fun), res.x


def optimal_J(task: Task, T: int = 40, starts=((0.0, 0.0),), w=None, vf=None):
    """Best J over torque sequences from each start: ``(J* [S], u* [S, T], V_0(starts) [S])``.
    Global step: the dynamic-programming value function (:func:`value_function`, or ``vf``)
    and its greedy torques; local step: :func:`refine` of those torques and of their mirror
    image (``-u`` from the mirrored start), the better kept."""
    w = weights(T) if w is None else np.asarray(w, float)
    grid, Vs = value_function(task, w) if vf is None else vf
    out_J, out_u, out_v = [], [], []
    for x0 in np.atleast_2d(np.asarray(starts, float)):
        u = greedy_torques(task, x0, grid, Vs)
        cands = [refine(task, x0, w, u), refine(task, x0, w, -greedy_torques(task, -x0, grid, Vs))]
        J, u = min(cands, key=lambda c: c[0])
        out_J.append(J)
        out_u.append(u)
        out_v.append(float(_interp(Vs[0], grid, x0[:1], x0[1:])[0]))
    return np.array(out_J), np.array(out_u), np.array(out_v)


def true_J(u: np.ndarray, x0, task: Task, w: np.ndarray) -> float:
    """J of the torque sequence ``u [T]`` simulated with the env's own ``solve_ivp`` step
    (:func:`~pilco_agent.envs.pendulum.pendulum_step`) and the env's tip cost."""
    from pilco_agent.envs.pendulum import pendulum_step
    p = task.env_params()
    x = np.asarray(x0, float)
    thetas = [x[1]]
    for ut in np.clip(u, -task.u_max, task.u_max):
        x = pendulum_step(x, ut, task.dt, p)
        thetas.append(x[1])
    return float(np.sum(w * cost_and_slope(np.array(thetas), task)[0]))


# ------------------------------------------------------------------ records
def load_records(path: Path, agent: str):
    from pilco_agent.harness.experiment import read_records
    return [r for r in read_records(path) if r["agent"] == agent]


def record_figures(recs) -> dict:
    """Figures our records give under the readings they support (see the module docstring)."""
    eps = np.array([e["J"] for r in recs for e in r["evaluations"][-1]["episodes"]])
    succ = np.array([e["success"] for r in recs for e in r["evaluations"][-1]["episodes"]])
    trial = np.array([r["diagnostics"]["cost_final"]["trial_costs"] for r in recs])
    c0 = max_cost(Task())  # c(x_0) at the start (hanging, 1e-3 variance: +- 1e-5)
    pred = np.array([r["history"][-1]["predicted_return"] for r in recs])
    pred40 = np.array([sum(r["diagnostics"]["cost_final"]["cost_mean"][:40]) for r in recs])
    best_eval = np.array([min(ev["J_mean"] for ev in r["evaluations"]) for r in recs])
    run_mean = np.array([r["evaluations"][-1]["J_mean"] for r in recs])
    out = {
        "eval, t=1..40 (ours)": (eps.mean(), eps.min(), len(eps)),
        "eval, t=0..40 (eq. 1.1, gamma=1)": (eps.mean() + c0, eps.min() + c0, len(eps)),
        "eval, successful episodes only": (eps[succ].mean(), eps[succ].min(), int(succ.sum())),
        "eval, per-run best iteration (min over iterations of the 10-episode mean)":
            (best_eval.mean(), best_eval.min(), len(recs)),
        "eval, median over runs of the run mean": (np.median(run_mean), run_mean.min(), len(recs)),
        "final trial, t=1..40": (trial.sum(1).mean(), trial.sum(1).min(), len(trial)),
        "final trial, t=0..39": ((c0 + trial[:, :-1].sum(1)).mean(),
                                 (c0 + trial[:, :-1].sum(1)).min(), len(trial)),
    }
    for g in (0.99, 0.98, 0.95):
        Jg = (trial * g ** np.arange(1, 41)).sum(1)
        out[f"final trial, discounted gamma={g}, t=1..40"] = (Jg.mean(), Jg.min(), len(trial))
    # the tip distance back from the recorded a = 0.5 costs: d^2 = -2 a^2 log(1 - c)
    d2 = -2.0 * 0.25 * np.log1p(-trial)
    for a in (0.25, 1.0, 2.0):
        Ja = (-np.expm1(-d2 / (2.0 * a * a))).sum(1)
        out[f"final trial, tip cost width a={a}"] = (Ja.mean(), Ja.min(), len(trial))
    err = 2.0 * np.arcsin(np.clip(np.sqrt(d2) / 2.0, 0.0, 1.0))  # |angle to upright|
    Jang = (-np.expm1(-err**2 / (2.0 * 0.25))).sum(1)
    out["final trial, angle cost a=0.5"] = (Jang.mean(), Jang.min(), len(trial))
    out["model-predicted J, final horizon (Alg. 3)"] = (pred.mean(), pred.min(), len(pred))
    out["model-predicted J, first 40 steps"] = (pred40.mean(), pred40.min(), len(pred40))
    diff = pred40 - run_mean
    out["model-predicted J (40 steps) minus the run's final evaluation mean J"] = (
        diff.mean(), diff.min(), len(diff))
    return out


def eval_starts(n: int = 10, seed: int = 10000) -> np.ndarray:
    """The start states ``[n, 2]`` of the harness' evaluation episodes (one env seeded once
    with ``seed``, then reset without a seed, as SB3's ``DummyVecEnv`` does)."""
    from pilco_agent.envs.pendulum import PendulumODEEnv
    env = PendulumODEEnv()
    xs = [env.reset(seed=seed)[0]]
    xs += [env.reset()[0] for _ in range(n - 1)]
    return np.array(xs)


def readings(base: Task):
    """``(name, task, T, weights, constant added to J)`` of every reading of J we test."""
    c0 = max_cost(base)
    out = [("base: t=1..40, tip cost a=0.5, rod I=ml^2/12, x0=0 (our J)", base, 40,
            weights(40), 0.0),
           ("t=0..40 (eq. 1.1, 41 terms)", base, 40, weights(40), c0),
           ("t=0..39 (start cost in, last out)", base, 40, weights(40, first=0, last=39), 0.0),
           ("T=60 (horizon extended by half, Alg. 3), t=1..60", base, 60, weights(60), 0.0),
           ("T=30, t=1..30", base, 30, weights(30), 0.0)]
    out += [(f"discounted gamma={g}, t=1..40", base, 40, weights(40, gamma=g), 0.0)
            for g in (0.99, 0.95)]
    out += [(f"tip cost width a={a}" + (" (eq. 3.8 as printed, T^-1 = a^2 C^T C, a=0.5)"
                                        if a == 2.0 else ""),
             dataclasses.replace(base, width=a), 40, weights(40), 0.0) for a in (0.25, 1.0, 2.0)]
    out += [("angle cost, a=0.5", dataclasses.replace(base, cost="angle"), 40, weights(40), 0.0),
            ("I=0 (denominator ml^2/4)", dataclasses.replace(base, pivot_inertia=0.25), 40,
             weights(40), 0.0),
            ("I=ml^2/3 (denominator 7/12)", dataclasses.replace(base, pivot_inertia=7.0 / 12.0),
             40, weights(40), 0.0),
            ("b=0 (no friction)", dataclasses.replace(base, b=0.0), 40, weights(40), 0.0),
            ("u_max=3", dataclasses.replace(base, u_max=3.0), 40, weights(40), 0.0)]
    return out


def logdet_check(seed: int = 0, n_trials: int = 11, pbp_epochs: int | None = None) -> str:
    """Figures 4.6-4.11 check: ``log det Sigma`` of a GP (and a PBP network) fitted to swing-up
    data, latent ``f`` against ``y = f + noise``, on the harness' 25 x 25 grid at
    ``u = 0, -2.5, 1.25``. Data: ``n_trials`` trials of 40 steps from ``x0 ~ N(0, 1e-3 I)``, the
    first with uniform random torques, the others the optimal swing-up torques (base reading)
    plus uniform noise of +-0.25 N m, the kind of data the final PILCO policy collects.
    ``pbp_epochs``: also fit a PBP network for that many epochs (slow: 350 epochs take more
    than 15 minutes of CPU). Returns the printed table (quantiles over the grid)."""
    from pilco_agent.envs.pendulum import pendulum_step
    from pilco_agent.harness.diagnostics import CONTROLS, grid_states
    from pilco_agent.models.gp import GPModel
    from pilco_agent.models.pbp import PBPModel
    from pilco_agent.rollout.layout import StateLayout

    rng = np.random.default_rng(seed)
    task = Task()
    grid, Vs = value_function(task, weights(40))
    layout = StateLayout.default(2, 1, angle_dims=(1,))
    Xs, Us, Ys = [], [], []
    for k in range(n_trials):
        x = rng.normal(0.0, math.sqrt(1e-3), 2)
        if k == 0:
            u = rng.uniform(-task.u_max, task.u_max, 40)
        else:
            u = greedy_torques(task, x, grid, Vs) + rng.uniform(-0.25, 0.25, 40)
        u = np.clip(u, -task.u_max, task.u_max)
        for ut in u:
            xn = pendulum_step(x, ut, task.dt)
            Xs.append(x)
            Us.append([ut])
            Ys.append(xn - x)
            x = xn
    Z = layout.model_point(np.array(Xs), np.array(Us))
    Y = np.array(Ys)
    models = {"gp": GPModel(seed=seed).fit(Z, Y)}
    if pbp_epochs:
        models["pbp"] = PBPModel(epochs=pbp_epochs, seed=seed).fit(Z, Y)
    _, _, G = grid_states()
    lines = [f"log det Sigma over the 25 x 25 grid (median [q10, q90]); {len(Z)} transitions",
             "", "| model | noise variance per output | u | latent f (ours) | "
             "y = f + noise |", "|---|---|---|---|---|"]
    for name, mdl in models.items():
        sn2 = np.asarray(mdl.noise_variance, float)
        for u in CONTROLS:
            P = layout.model_point(G, np.full((len(G), 1), u))
            cols = []
            for noise in (False, True):
                _, var = mdl.predict(P, include_noise=noise)
                ld = np.sum(np.log(np.maximum(var, 1e-300)), axis=1)
                q = np.percentile(ld, [50, 10, 90])
                cols.append(f"{q[0]:.1f} [{q[1]:.1f}, {q[2]:.1f}]")
            lines.append(f"| {name} | {np.array2string(sn2, precision=2)} | {u:+.2f} | "
                         f"{cols[0]} | {cols[1]} |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--records", default=str(ROOT / "docs/reproduction/results.jsonl.gz"))
    ap.add_argument("--quick", action="store_true", help="the base reading only")
    ap.add_argument("--logdet", action="store_true",
                    help="only the figures 4.6-4.11 check (latent vs noisy log det)")
    ap.add_argument("--pbp-epochs", type=int, default=None,
                    help="with --logdet: also fit a PBP network (slow)")
    args = ap.parse_args(argv)
    if args.logdet:
        print(logdet_check(pbp_epochs=args.pbp_epochs))
        return
    np.set_printoptions(precision=4, suppress=True)

    base = Task()
    todo = readings(base)[:1] if args.quick else readings(base)
    print("Best achievable J (J*) from x0 = 0 over torque sequences |u| <= u_max, and the "
          "largest possible J (every step at the hanging cost)")
    print(f"thesis: GP mean {THESIS_GP_J} (success 1.00), BNN mean {THESIS_BNN_J} "
          f"(success 0.74). A reading is consistent only if J* <= {THESIS_GP_J} (a mean "
          f"cannot be below the minimum) and J_max >= {THESIS_BNN_J}.\n")
    print("| reading | J* (DP grid value) | J* refined (RK4) | same torques, solve_ivp minus "
          "RK4 (<= 40 steps) | J_max | GP 15.02 possible | BNN 23.76 possible |")
    print("|---|---|---|---|---|---|---|")
    base_vf = None
    for name, task, T, w, const in todo:
        vf = value_function(task, w)
        if base_vf is None:
            base_vf = vf
        J, u, v = optimal_J(task, T, [(0.0, 0.0)], w, vf)
        # the env's solve_ivp step on the same torques; over at most 40 steps, since an
        # open-loop sequence balancing at the unstable top diverges later from any tiny
        # integration difference (a policy would feed back; the torques do not)
        n = min(T, 40)
        w_n = np.where(np.arange(T + 1) <= n, w, 0.0)
        dJ = abs(true_J(u[0][:n], (0.0, 0.0), task, w_n[:n + 1])
                 - float(objective(u[:, :n], (0.0, 0.0), task, w_n[:n + 1], grad=False)[0]))
        Jmax = float(np.sum(w)) * max_cost(task) + const
        print(f"| {name} | {v[0] + const:.3f} | {J[0] + const:.3f} | {dJ:.1e} | "
              f"{Jmax:.2f} | {'yes' if J[0] + const <= THESIS_GP_J else 'no'} | "
              f"{'yes' if Jmax >= THESIS_BNN_J else 'no'} |", flush=True)
        if name.startswith("base"):
            u_base = u[0]
    print("\noptimal torques from x0 = 0 (base reading): "
          + " ".join(f"{x:+.2f}" for x in u_base))

    # other start distributions: the DP cost-to-go V_0 of the base reading, averaged
    rng = np.random.default_rng(0)
    n = 20000
    dists = {"N(0, 1e-3 I) (thesis, ours)": rng.normal(0.0, math.sqrt(1e-3), (n, 2)),
             "angle uniform on the circle, omega ~ U[-1, 1] (Gymnasium Pendulum-v1's start)":
                 np.stack([rng.uniform(-1, 1, n), rng.uniform(-np.pi, np.pi, n)], 1),
             "upright at rest (angle origin read as upright)": np.tile([0.0, np.pi], (n, 1))}
    print("\nBase reading, expected J* over other start distributions (DP grid value V_0, "
          "averaged over 20000 draws, seed 0)\n")
    print("| start | E[J*] | GP 15.02 possible |")
    print("|---|---|---|")
    for name, X0 in dists.items():
        m = float(np.mean(_interp(base_vf[1][0], base_vf[0], X0[:, 0], X0[:, 1])))
        print(f"| {name} | {m:.3f} | {'yes' if m <= THESIS_GP_J else 'no'} |")

    # the base reading from the start states of our evaluation episodes, against the agents
    starts = eval_starts()
    Jst, _, _ = optimal_J(base, 40, starts, weights(40), base_vf)
    per_agent = {}
    from pilco_agent.harness.experiment import read_records
    for r in read_records(args.records):
        ev = r["evaluations"][-1]["episodes"] if r["evaluations"] else []
        if len(ev) == len(starts):
            per_agent.setdefault(r["agent"], []).append([e["J"] for e in ev])
    agents = [a for a in ("gp", "cp", "pbp-full", "pbp-diagonal", "sac", "td3") if a in per_agent]
    print(f"\nBase reading from the {len(starts)} start states of the final evaluation "
          f"(env seed 10000): J*(x0) against each agent's best episode over its runs\n")
    print("| episode | x0 = [omega, theta] | J*(x0) | " + " | ".join(
        f"{a} min over {len(per_agent[a])} runs" for a in agents) + " |")
    print("|---|---|---|" + "---|" * len(agents))
    for i, (x0, j) in enumerate(zip(starts, Jst, strict=True)):
        mins = [np.min(np.array(per_agent[a])[:, i]) for a in agents]
        print(f"| {i} | [{x0[0]:+.4f}, {x0[1]:+.4f}] | {j:.3f} | "
              + " | ".join(f"{m:.3f}" for m in mins) + " |")
    means = [np.mean(np.min(np.array(per_agent[a]), axis=0)) for a in agents]
    print(f"| mean | | {np.mean(Jst):.3f} | " + " | ".join(f"{m:.3f}" for m in means) + " |")
    print("| mean of the agent's mean J | | | " + " | ".join(
        f"{np.mean(per_agent[a]):.3f}" for a in agents) + " |")

    recs = load_records(Path(args.records), "gp")
    print(f"\nOur GP agent's records ({args.records}, {len(recs)} runs) under the readings "
          f"they support:\n")
    print("| reading | mean | min | n |")
    print("|---|---|---|---|")
    for name, (mean, mn, n) in record_figures(recs).items():
        print(f"| {name} | {mean:.3f} | {mn:.3f} | {n} |")


if __name__ == "__main__":
    main()
