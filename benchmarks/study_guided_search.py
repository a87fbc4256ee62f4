"""Can a global plan on the learned model lift the GP agent's final pendulum policy out of its
local optimum (issue 17, "final policy quality")?

``study_final_policy.py`` found (tuning seeds 0-5) that the final policy's planned J matches its
true J (the model is good), that neither the warm search nor fresh random searches improve it,
and that a far richer model does not either: the L-BFGS search sits in a local optimum (a
swing-up with an extra pump, J 18-26 against the best achievable 15.3 of
``benchmarks/thesis_J.py``). This study tries a *guided* start, with no more interaction:

1. dynamic programming on the learned model's **mean** (deterministic): a grid over angular
   velocity x angle (angle periodic, the model sees sin/cos), a few torque levels, the
   transitions of every grid point under every level predicted once, the value function over
   the planning horizon by backward induction with bilinear interpolation;
2. the DP's greedy feedback run on the model mean from the start mean gives the plan (states,
   torques);
3. an RBF policy of the agent's size that follows the plan (:func:`clone_plan`): centres at
   plan states (two variants: every second state of the first ``2N`` steps, or ``N`` states
   evenly over the whole horizon), pseudo-targets ``arcsin(u / u_max)``, except near the target
   where the final policy's own output is kept; the final policy's length-scales (session 21,
   seed 0: a first version fitted by least squares to k-means centres could not follow the plan
   at all, planned J above 50);
4. the agent's own L-BFGS search (its budget) from that start on the same model.

The result is kept only if its planned J is below the final policy's (a decision on the model,
no interaction). Per seed: the final policy's planned/true J, the DP's planned J (model mean),
the guided start's planned J, the polished guided policy's planned/true J. TUNING seeds.

    python benchmarks/study_guided_search.py --seeds 0-5 --out guided.jsonl
    python benchmarks/study_guided_search.py --summarise guided.jsonl
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from study_final_policy import fitted_model, run_seeds, search, true_J  # noqa: E402

from pilco_agent.cli import parse_seeds  # noqa: E402
from pilco_agent.envs.pendulum import pendulum_cost  # noqa: E402
from pilco_agent.harness.agents import build_agent, make_env  # noqa: E402
from pilco_agent.harness.experiment import platform_info, read_records  # noqa: E402
from pilco_agent.models.gp.maths import se_kernel  # noqa: E402
from pilco_agent.rollout.engine import expected_return  # noqa: E402


def model_mean_delta(model, layout, x, u, chunk=50_000):
    """Mean predicted state change ``[n, 2]`` at states ``x [n, 2]`` and torques ``u [n]``."""
    Xin = layout.model_point(x, u[:, None])
    out = np.empty((len(x), model._Y.shape[1]))
    for a in range(out.shape[1]):
        for i in range(0, len(x), chunk):
            K = se_kernel(model._X, Xin[i:i + chunk], model._ell[a], model._sf2[a])
            out[i:i + chunk, a] = K.T @ model._beta[a]
    return out


class Grid:
    """Angular velocity ``[-w_max, w_max]`` (clamped) x angle ``[0, 2 pi)`` (periodic)."""

    def __init__(self, w_max=12.0, n_w=241, n_t=320):
        self.w = np.linspace(-w_max, w_max, n_w)
        self.n_t = n_t
        self.dt_ = 2 * np.pi / n_t
        W, T = np.meshgrid(self.w, np.arange(n_t) * self.dt_, indexing="ij")
        self.states = np.column_stack([W.ravel(), T.ravel()])   # [n_w * n_t, 2]

    def weights(self, x):
        """Bilinear corner indices ``[n, 4]`` and weights ``[n, 4]`` of states ``x [n, 2]``."""
        w = np.clip(x[:, 0], self.w[0], self.w[-1])
        fw = (w - self.w[0]) / (self.w[1] - self.w[0])
        i0 = np.clip(np.floor(fw).astype(int), 0, len(self.w) - 2)
        aw = fw - i0
        ft = np.mod(x[:, 1], 2 * np.pi) / self.dt_
        j0 = np.floor(ft).astype(int) % self.n_t
        at = ft - np.floor(ft)
        j1 = (j0 + 1) % self.n_t
        n_t = self.n_t
        idx = np.stack([i0 * n_t + j0, i0 * n_t + j1, (i0 + 1) * n_t + j0, (i0 + 1) * n_t + j1], 1)
        wts = np.stack([(1 - aw) * (1 - at), (1 - aw) * at, aw * (1 - at), aw * at], 1)
        return idx, wts


def dp_on_model(model, layout, levels, horizon, grid):
    """Value functions ``V [horizon + 1, n_grid]`` (``V[t]``: cost-to-go with ``t`` steps
    done) of the model mean, cost of the next state summed over the steps."""
    n, L = len(grid.states), len(levels)
    x = np.repeat(grid.states, L, axis=0)
    u = np.tile(levels, n)
    nxt = x + model_mean_delta(model, layout, x, u)
    c = pendulum_cost(nxt).reshape(n, L)
    idx, wts = grid.weights(nxt)
    idx, wts = idx.reshape(n, L, 4), wts.reshape(n, L, 4)
    V = np.zeros((horizon + 1, n))
    for t in range(horizon - 1, -1, -1):
        V[t] = np.min(c + np.sum(V[t + 1][idx] * wts, axis=-1), axis=1)
    return V


def dp_rollout(model, layout, levels, V, grid, starts):
    """Greedy DP feedback on the model mean from ``starts [k, 2]``: states ``[k, H, 2]``
    (before each action), torques ``[k, H]``, cost sums ``[k]``."""
    H = V.shape[0] - 1
    k, L = len(starts), len(levels)
    x = starts.copy()
    xs, us, J = np.empty((k, H, 2)), np.empty((k, H)), np.zeros(k)
    for t in range(H):
        xr = np.repeat(x, L, axis=0)
        nxt = xr + model_mean_delta(model, layout, xr, np.tile(levels, k))
        idx, wts = grid.weights(nxt)
        q = (pendulum_cost(nxt) + np.sum(V[t + 1][idx] * wts, axis=1)).reshape(k, L)
        best = np.argmin(q, axis=1)
        xs[:, t], us[:, t] = x, levels[best]
        x = nxt.reshape(k, L, 2)[np.arange(k), best]
        J += pendulum_cost(x)
    return xs, us, J


def clone_plan(policy, layout, params, states, torques, cost, u_max, centre_idx,
               near_cost=0.2):
    """RBF parameters of ``policy``'s size that follow a plan: centres at the plan's states
    ``states[centre_idx]`` (policy inputs), pseudo-targets ``arcsin(u / u_max)`` of its torques,
    except at states whose cost is below ``near_cost`` (the hold near the target, where a grid
    plan chatters between torque levels) which keep the current policy's preliminary output
    (``params``); length-scales the current policy's."""
    S = states[centre_idx]
    target = np.arcsin(np.clip(torques[centre_idx] / u_max, -0.999, 0.999))
    current = np.ravel(policy._preliminary(layout.policy_point(S), params))
    near = np.asarray(cost(S)) < near_cost
    _, _, log_ell = policy.unpack(params)
    return policy.pack(layout.policy_point(S), np.where(near, current, target)[None, :],
                       np.asarray(log_ell))


def study(seed, iterations, levels, cache):
    t0 = time.perf_counter()
    env_id, kind = "pilco/PendulumODE-v0", "pilco-gp"
    env = make_env(env_id, None, kind)
    path = Path(cache) / f"agent_gp_seed{seed}_it{iterations}.zip" if cache else None
    if path is not None and path.exists():
        from pilco_agent import PilcoAgent
        agent = PilcoAgent.load(path, env=env)
    else:
        agent = build_agent(kind, env, seed)
        agent.learn(n_iterations=iterations)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            agent.save(path)
    final = agent.policy.get_params()
    J0, rate0 = true_J(agent, env_id, kind)
    rng = np.random.default_rng([seed, 17])
    X, Y = agent.training_data()
    model = fitted_model(agent, X, Y, rng)
    m0, S0 = agent.start_distribution()
    H, layout = int(agent.horizon), agent.layout
    u_max = float(np.ravel(agent.u_max)[0])
    lv = np.linspace(-u_max, u_max, levels)
    planned = lambda: float(expected_return(None, model, agent.policy, agent.cost, m0, S0,  # noqa
                                            H, layout))
    final_planned = planned()
    t1 = time.perf_counter()
    grid = Grid()
    V = dp_on_model(model, layout, lv, H, grid)
    xs, us, Jdp = dp_rollout(model, layout, lv, V, grid, np.asarray(m0, float)[None])
    t2 = time.perf_counter()
    N = agent.policy.n_basis
    out = {}
    variants = {"first-2N-stride-2": np.arange(0, min(H, 2 * N), 2)[:N],
                "whole-plan-even": np.unique(np.linspace(0, H - 1, N).round().astype(int))}
    for name, idx in variants.items():
        start = clone_plan(agent.policy, layout, final, xs[0], us[0], pendulum_cost, u_max, idx)
        agent.policy.set_params(start)
        start_planned = planned()
        res = search(agent, model, start, H, rng, env_id, kind)
        res["start_planned_J"] = start_planned
        out[name] = res
    agent.policy.set_params(final)
    return {"seed": seed, "iterations": iterations, "horizon": H, "levels": levels,
            "final_true_J": J0, "final_success_rate": rate0, "final_planned_J": final_planned,
            "dp_planned_J_model_mean": float(Jdp[0]), "dp_value_at_start": float(
                np.sum(V[0][grid.weights(m0[None])[0]] * grid.weights(m0[None])[1])),
            "dp_torques": [float(v) for v in us[0]], "guided": out,
            "seconds_dp": t2 - t1, "wall_seconds": time.perf_counter() - t0,
            "platform": platform_info()}


def summarise(records) -> str:
    names = " ; ".join(records[0]["guided"]) if records else ""
    lines = ["seed | final true (planned) | DP on model mean | guided start planned -> polished "
             f"true (planned): {names} | kept (lower planned) true J"]
    finals, kept = [], []
    for r in sorted(records, key=lambda r: r["seed"]):
        g = r["guided"]
        best = min(g.values(), key=lambda v: v["planned_J"])
        pick = best["true_J"] if best["planned_J"] < r["final_planned_J"] else r["final_true_J"]
        finals.append(r["final_true_J"])
        kept.append(pick)
        lines.append(f"{r['seed']:4d} | {r['final_true_J']:.2f} ({r['final_planned_J']:.2f}) | "
                     f"{r['dp_planned_J_model_mean']:.2f} | " + " ; ".join(
                         f"{v['start_planned_J']:.2f} -> {v['true_J']:.2f} ({v['planned_J']:.2f})"
                         for v in g.values()) + f" | {pick:.2f}")
    if records:
        lines.append(f"{len(records)} seeds: final true J mean {np.mean(finals):.2f}, with the "
                     f"guided search kept where its planned J is lower: {np.mean(kept):.2f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=parse_seeds, default=list(range(2)))
    p.add_argument("--iterations", type=int, default=10)
    p.add_argument("--levels", type=int, default=9, help="torque levels of the DP")
    p.add_argument("--cache", default=None, help="folder of trained agents (reused)")
    p.add_argument("--out", default=None)
    p.add_argument("--summarise", default=None)
    args = p.parse_args(argv)
    if args.summarise:
        print(summarise(read_records(args.summarise)))
        return 0
    run_seeds(args.seeds, lambda seed: study(seed, args.iterations, args.levels, args.cache),
              summarise, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
