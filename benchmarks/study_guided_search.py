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
3. an RBF policy of the agent's size that follows the plan (:func:`follow_plan`): centres at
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
from pilco_agent.harness.agents import build_agent, make_env  # noqa: E402
from pilco_agent.harness.experiment import platform_info, read_records  # noqa: E402
from pilco_agent.rollout.engine import expected_return  # noqa: E402
from pilco_agent.rollout.plan import (  # noqa: E402
    StateGrid,
    action_levels,
    follow_plan,
    greedy_plan,
    mean_step,
    plan_centres,
    value_iteration,
)


def study_grid() -> StateGrid:
    """The study's grid: angular velocity [-12, 12] (241 points, clamped) x angle [0, 2 pi)
    (320 points, periodic); the agent's own grid spans the visited velocities instead."""
    return StateGrid((np.linspace(-12.0, 12.0, 241), np.arange(320) * (2 * np.pi / 320)),
                     (False, True))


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
    lv = action_levels([u_max], levels)
    planned = lambda: float(expected_return(None, model, agent.policy, agent.cost, m0, S0,  # noqa
                                            H, layout))
    final_planned = planned()
    t1 = time.perf_counter()
    grid, step = study_grid(), mean_step(model, layout)
    V = value_iteration(step, agent.cost, grid, lv, H)
    xs, us, costs = greedy_plan(step, agent.cost, grid, lv, V, m0)
    t2 = time.perf_counter()
    N = agent.policy.n_basis
    out = {}
    variants = {"first-2N-stride-2": plan_centres(H, N),
                "whole-plan-even": np.unique(np.linspace(0, H - 1, N).round().astype(int))}
    for name, idx in variants.items():
        start = follow_plan(agent.policy, layout, final, xs, us, agent.cost, centre_idx=idx)
        agent.policy.set_params(start)
        start_planned = planned()
        res = search(agent, model, start, H, rng, env_id, kind)
        res["start_planned_J"] = start_planned
        out[name] = res
    agent.policy.set_params(final)
    idx0, w0 = grid.interpolation(np.asarray(m0, float)[None])
    return {"seed": seed, "iterations": iterations, "horizon": H, "levels": levels,
            "final_true_J": J0, "final_success_rate": rate0, "final_planned_J": final_planned,
            "dp_planned_J_model_mean": float(np.sum(costs)),
            "dp_value_at_start": float(np.sum(V[0][idx0] * w0)),
            "dp_torques": [float(v) for v in us[:, 0]], "guided": out,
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
