"""Why is the GP agent's final pendulum policy worse than SAC's (issue 17, "final policy
quality")? The old reproduction's 20 GP runs end at mean J 20.1 against SAC's 16.3, and their
final J is bimodal: most near 18.2, two near 15.5 (as good as SAC), six at 23-26 (a swing-up
with an extra pump, completion 2.6-2.9 s).

Per seed: train ``pilco-gp`` with the harness's defaults for ``--iterations`` (10, the thesis'
P), evaluate its final policy on the harness's seeded evaluation episodes (10 episodes, seed
10000), then, on a model fitted to all its data (what the next iteration would fit) and without
any more interaction, run policy searches and evaluate each result the same way:

* ``warm``: the agent's own next search (L-BFGS from the final policy, its budget);
* ``warm-episode`` (``warm-h40`` in the first records): the same with the planning horizon
  set to the evaluation episode's length (40 steps on the pendulum; the agent's horizon may
  have grown past it; skipped when they are equal);
* ``fresh-i``: ``--restarts`` searches from fresh random policies (the agent's own
  initialisation), each with the agent's budget;
* ``warm-rich`` (``--rich N``, pendulum only): the warm search on a model fitted to the agent's
  data plus ``N`` true transitions from states uniform over the phase-portrait box (angle in
  [-pi/2, 3pi/2], angular velocity in [-8, 8]) with uniform random torques: what a far better
  model (data the agent never had) would make of the same policy.

A search's planned J (the model's expected cost over the planning horizon) and the true J of
the policy it returns tell whether the gap is the search's local optimum (fresh starts find
better swing-ups and the planned J ranks them), the horizon, or the model. One JSON line per
seed. TUNING seeds: whatever this study leads to is chosen here and reported on other seeds.

The same measurement answers a second question on any env (``--env``, ``--kind``): is a run
stuck on a plateau (the cart-pole's planned J near 31 for many iterations, then a drop to 15
within one iteration) because its model holds no better policy, or because the search does not
find one? Cut the run at the plateau (``--iterations 3``) and look at the fresh searches.

    python benchmarks/study_final_policy.py --seeds 0-7 --out final_policy.jsonl
    python benchmarks/study_final_policy.py --summarise final_policy.jsonl
    python benchmarks/study_final_policy.py --env pilco/CartPoleSwingUp-v0 --kind pilco-sparse-gp \
        --seeds 0-0 --iterations 3 --restarts 6 --out cartpole_plateau.jsonl
"""
from __future__ import annotations

import argparse
import copy
import sys
import time

import numpy as np

from pilco_agent.cli import parse_seeds
from pilco_agent.harness.agents import build_agent, make_env
from pilco_agent.harness.evaluation import evaluate_agent
from pilco_agent.harness.experiment import ResultStore, platform_info, read_records
from pilco_agent.rollout.search import optimize_policy

EVAL_EPISODES, EVAL_SEED = 10, 10_000     # the harness's evaluation


def true_J(agent, env_id: str, kind: str) -> tuple[float, float]:
    """``(mean J, success rate)`` of the agent's current policy on the harness's episodes."""
    ev = evaluate_agent(agent, env_id, None, kind, EVAL_EPISODES, EVAL_SEED)
    return float(ev["J_mean"]), float(ev["success_rate"])


def fitted_model(agent, X, Y, rng):
    """A fresh model of the agent's class fitted to ``(X, Y)``, as an iteration fits one."""
    model = agent._new_model()
    model.fit(X, Y, rng=np.random.default_rng(rng.integers(2 ** 63)))
    return model


def search(agent, model, start_params, horizon, rng, env_id, kind) -> dict:
    """One L-BFGS search on ``model`` from ``start_params`` with the agent's settings; the
    planned J of its result and the result's true J. The agent's policy is left at the
    result."""
    s = agent.settings
    agent.policy.set_params(start_params)
    m0, S0 = agent.start_distribution()
    t0 = time.perf_counter()
    res = optimize_policy(model, agent.policy, agent.cost, m0, S0, int(horizon), agent.layout,
                          max_iter=s["opt_max_iter_solved"] or s["opt_max_iter"],
                          n_restarts=0, ftol=s["opt_ftol_solved"], rng=rng, n_jobs=1)
    seconds = time.perf_counter() - t0
    J, rate = true_J(agent, env_id, kind)
    return {"planned_J": float(res.value), "true_J": J, "success_rate": rate,
            "horizon": int(horizon), "lbfgs_iterations": int(res.n_iterations),
            "seconds": seconds}


def rich_model(agent, n: int, rng):
    """The agent's model class fitted to its data plus ``n`` true pendulum transitions from
    uniform states and torques (see the module docstring)."""
    from pilco_agent.envs.pendulum import pendulum_delta
    env = agent.env.unwrapped
    X = np.column_stack([rng.uniform(-8.0, 8.0, n),
                         rng.uniform(-np.pi / 2, 3 * np.pi / 2, n)])    # [omega, theta]
    u_max = float(np.ravel(agent.u_max)[0])
    u = rng.uniform(-u_max, u_max, n)
    extra = copy.deepcopy(agent.buffer)
    extra.append(X, u[:, None], X + pendulum_delta(X, u, env.dt, env.params))
    return fitted_model(agent, *extra.training_data(agent.layout), rng)


def study(seed: int, iterations: int, restarts: int, env_id: str = "pilco/PendulumODE-v0",
          kind: str = "pilco-gp", rich: int = 0) -> dict:
    t0 = time.perf_counter()
    env = make_env(env_id, None, kind)
    agent = build_agent(kind, env, seed)
    agent.learn(n_iterations=iterations)
    train_seconds = time.perf_counter() - t0
    final = agent.policy.get_params()
    J0, rate0 = true_J(agent, env_id, kind)
    last = agent.history[-1]
    X, Y = agent.training_data()
    rng = np.random.default_rng([seed, 17])
    model = fitted_model(agent, X, Y, rng)
    where = (env_id, kind)
    searches = {"warm": search(agent, model, final, agent.horizon, rng, *where)}
    episode = getattr(env.spec, "max_episode_steps", None)
    if episode is not None and int(episode) != agent.horizon:
        searches["warm-episode"] = search(agent, model, final, int(episode), rng, *where)
    if rich:
        searches["warm-rich"] = search(agent, rich_model(agent, rich, rng), final,
                                       agent.horizon, rng, *where)
    init_kwargs = agent._policy_init_kwargs()
    for i in range(restarts):
        agent.policy.initialize(rng, **init_kwargs)
        searches[f"fresh-{i}"] = search(agent, model, agent.policy.get_params(), agent.horizon,
                                        rng, *where)
    agent.policy.set_params(final)
    return {"seed": seed, "env": env_id, "kind": kind, "iterations": iterations,
            "horizon": int(agent.horizon),
            "final_true_J": J0, "final_success_rate": rate0,
            "final_planned_J": last.get("predicted_return"),
            "first_success_iteration": next((h["iteration"] for h in agent.history
                                             if h.get("success")), None),
            "n_data": len(X), "train_seconds": train_seconds, "searches": searches,
            "wall_seconds": time.perf_counter() - t0, "platform": platform_info()}


def _jp(v) -> str:
    """``true J (planned J)`` of one search."""
    return f"{v['true_J']:.2f} ({v['planned_J']:.2f})"


def summarise(records) -> str:
    """One line per seed (true J, planned J in brackets) and the effect of keeping the search
    with the lowest planned J among the warm one and the fresh ones."""
    lines = ["seed  horizon | final policy | warm search | warm, episode's horizon | fresh "
             "searches, sorted by planned J"]
    changes = []
    for r in sorted(records, key=lambda r: r["seed"]):
        s = r["searches"]
        fresh = sorted((v for k, v in s.items() if k.startswith("fresh")),
                       key=lambda v: v["planned_J"])
        pick = min([s["warm"]] + fresh, key=lambda v: v["planned_J"])
        changes.append(pick["true_J"] - r["final_true_J"])
        planned = r["final_planned_J"]
        episode = s.get("warm-episode") or s.get("warm-h40")
        lines.append(f"{r['seed']:4d}  {r['horizon']:7d} | {r['final_true_J']:.2f} "
                     f"({'-' if planned is None else f'{planned:.2f}'}) | {_jp(s['warm'])} | "
                     f"{_jp(episode) if episode else '-'} | "
                     + ", ".join(_jp(v) for v in fresh)
                     + (f" | rich model: {_jp(s['warm-rich'])}" if "warm-rich" in s else ""))
    if records:
        finals = [r["final_true_J"] for r in records]
        lines.append(f"{len(records)} seeds: final true J mean {np.mean(finals):.2f}; keeping "
                     f"the lowest planned J of the warm and fresh searches changes it by "
                     f"{np.mean(changes):+.2f} on average (median {np.median(changes):+.2f}, "
                     f"worst {np.max(changes):+.2f})")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="pilco/PendulumODE-v0")
    p.add_argument("--kind", default="pilco-gp", help="a PILCO agent kind of the harness")
    p.add_argument("--seeds", type=parse_seeds, default=list(range(4)))
    p.add_argument("--iterations", type=int, default=10)
    p.add_argument("--restarts", type=int, default=4)
    p.add_argument("--rich", type=int, default=0, metavar="N",
                   help="pendulum: also search on a model with N extra true transitions")
    p.add_argument("--out", default=None, help="JSON lines (resumes: finished seeds skipped)")
    p.add_argument("--summarise", default=None, metavar="RECORDS",
                   help="print the summary of saved records; run nothing")
    args = p.parse_args(argv)
    if args.summarise:
        print(summarise(read_records(args.summarise)))
        return 0
    run_seeds(args.seeds, lambda seed: study(seed, args.iterations, args.restarts, args.env,
                                             args.kind, args.rich), summarise, args.out)
    return 0


def run_seeds(seeds, run_one, summarise_fn, out=None) -> list:
    """``run_one(seed)`` for every seed not yet in the JSON lines ``out`` (resumes), each record
    appended as it finishes and its summary line printed; then the summary of all."""
    store = ResultStore(out) if out else None
    records = store.read() if store else []
    done = {r["seed"] for r in records}
    for seed in seeds:
        if seed in done:
            continue
        rec = run_one(seed)
        if store:
            store.append(rec)
        records.append(rec)
        print(summarise_fn([rec]).splitlines()[1], flush=True)
    print(summarise_fn(records))
    return records


if __name__ == "__main__":
    sys.exit(main())
