"""Does a run on a plateau lack a better policy in its model, or fail to find one?

The cart-pole's runs sit at a planned J near 31-33 for several iterations and then drop to
about 15 within one iteration (`benchmarks/results/cartpole_heldout_s12.txt`), and fresh
searches on a plateau model find nothing better (`study_final_policy.py --iterations 3`). This
script runs one seed with the task's defaults until its first successful trial (or the task's
iterations), keeps every iteration's model and searched policy, and then predicts, under each
iteration's model, the return of the policy that finally succeeded. If the plateau models
already rate that policy well, the search missed it; if they rate it as badly as their own
policies, the data did not yet hold the swing-up.

    python benchmarks/diagnose_plateau.py --env pilco/CartPoleSwingUp-v0 --seed 0

TUNING seeds only (0-19 on the cart-pole): nothing here is a reported result of a default.
"""
from __future__ import annotations

import argparse
import copy
import sys
import time

import numpy as np

from pilco_agent.harness.agents import build_agent, make_env
from pilco_agent.harness.experiment import ResultStore, platform_info
from pilco_agent.rollout.engine import rollout


def run(env_id: str, kind: str, seed: int) -> dict:
    t0 = time.perf_counter()
    agent = build_agent(kind, make_env(env_id, None, kind), seed)
    kept = []

    def keep(agent, record):
        kept.append({"model": copy.deepcopy(agent.model), "params": agent.policy.get_params(),
                     "horizon": record["horizon"], "record": record})
        return not record.get("success")

    agent.learn(callback=keep)
    m0, S0 = agent.start_distribution()
    final = kept[-1]["params"]

    def planned(model, params, horizon):
        traj = rollout(model, agent.policy, agent.cost, m0, S0, horizon, agent.layout,
                       params=params)
        return float(np.sum(traj.cost_mean)), float(np.sqrt(np.sum(traj.cost_var)))

    rows = []
    for k, it in enumerate(kept, start=1):
        own, own_sd = planned(it["model"], it["params"], it["horizon"])
        fin, fin_sd = planned(it["model"], final, it["horizon"])
        rows.append({"iteration": k, "n_data": it["record"]["n_data"],
                     "own_planned_J": own, "own_planned_sd": own_sd,
                     "final_policy_planned_J": fin, "final_policy_planned_sd": fin_sd,
                     "trial_J": it["record"]["trial_return"],
                     "success": it["record"]["success"]})
    return {"env": env_id, "kind": kind, "seed": seed, "rows": rows,
            "solved": bool(kept[-1]["record"].get("success")),
            "wall_seconds": time.perf_counter() - t0, "platform": platform_info()}


def table(rec: dict) -> str:
    lines = [f"{rec['env']} {rec['kind']} seed {rec['seed']} (solved: {rec['solved']}); "
             "planned J under each iteration's model (sum of sd of the costs in brackets)",
             "iteration  data  own policy      final policy    own trial J"]
    for r in rec["rows"]:
        lines.append(f"{r['iteration']:9d}  {r['n_data']:4d}  {r['own_planned_J']:6.2f} "
                     f"({r['own_planned_sd']:4.2f})   {r['final_policy_planned_J']:6.2f} "
                     f"({r['final_policy_planned_sd']:4.2f})   {r['trial_J']:6.2f}"
                     + (" success" if r["success"] else ""))
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="pilco/CartPoleSwingUp-v0")
    p.add_argument("--kind", default="pilco-sparse-gp")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="append the record as a JSON line")
    args = p.parse_args(argv)
    rec = run(args.env, args.kind, args.seed)
    if args.out:
        ResultStore(args.out).append(rec)
    print(table(rec))
    return 0


if __name__ == "__main__":
    sys.exit(main())
