"""Wall clock of whole 10-iteration pendulum runs with the defaults (issue 16's acceptance).

    python benchmarks/bench_run.py                          # seeds 0..4, one run at a time
    python benchmarks/bench_run.py --parallel-runs 2        # two runs share the cores
    python benchmarks/bench_run.py --configs old,new --seeds 3   # interleaved, same conditions

Each run is ``PilcoAgent("rbf", gym.make("pilco/PendulumODE-v0"), seed=s)
.learn(n_iterations=10)`` (``--dynamics`` to choose the model; default: the agent's). Prints
per run: wall clock, CPU seconds of the run's own process (policy-search workers excluded),
the load average at its start and end, per-iteration fit / policy-search / trial seconds,
``N``, L-BFGS iterations and objective evaluations, the trial's summed cost (J), success
within the iterations and interaction (s, random trial included) up to and including the first
successful trial; then per configuration the median wall clock and the
ratio of medians against the first configuration measured in the same invocation.

Configurations: ``new`` = the library defaults as they are; ``old`` = the defaults before
issue 16 (policy-search restarts serial, scipy's L-BFGS-B tolerances, the exact GP with its
old fit settings); ``s6`` = today's defaults but scipy's ``ftol`` after the first success too
(the defaults before ``opt_ftol_solved``); ``cap30`` = today's defaults with
``opt_max_iter_solved=30``; all recreated through public settings so that
they can run interleaved under the same load. The machine is shared: compare only figures of
one invocation.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import time

from pilco_agent.rollout.search import DEFAULT_FTOL as SCIPY_FTOL  # scipy's L-BFGS-B ftol

#: the defaults before issue 16, through public settings
OLD = {"search": {"n_jobs": 1, "ftol": SCIPY_FTOL, "gtol": 1e-5},
       "dynamics": "gp", "dynamics_kwargs": {}, "agent_kwargs": {"opt_ftol_solved": SCIPY_FTOL}}
NEW = {"search": {}, "dynamics": None, "dynamics_kwargs": None, "agent_kwargs": {}}
#: the defaults at the end of session 6: scipy's ftol also after the first success
S6 = {"search": {}, "dynamics": None, "dynamics_kwargs": None,
      "agent_kwargs": {"opt_ftol_solved": SCIPY_FTOL}}
#: the defaults with 30 L-BFGS iterations per search once a trial has succeeded
CAP30 = {"search": {}, "dynamics": None, "dynamics_kwargs": None,
         "agent_kwargs": {"opt_max_iter_solved": 30}}
CONFIGS = {"old": OLD, "new": NEW, "s6": S6, "cap30": CAP30}


def run_one(seed: int, config: str, iterations: int, dynamics: str | None,
            n_jobs: int | None) -> dict:
    """One whole run; returns its figures (JSON-able)."""
    import gymnasium as gym

    import pilco_agent  # noqa: F401 - registers the envs
    from pilco_agent import PilcoAgent
    from pilco_agent.rollout import search

    cfg = CONFIGS[config]
    s = cfg["search"]
    search.set_n_jobs(s.get("n_jobs", n_jobs))
    saved = search.DEFAULT_FTOL, search.DEFAULT_GTOL
    search.DEFAULT_FTOL = s.get("ftol", search.DEFAULT_FTOL)
    search.DEFAULT_GTOL = s.get("gtol", search.DEFAULT_GTOL)
    kw = dict(cfg["agent_kwargs"])
    dyn = dynamics or cfg["dynamics"]
    if dyn is not None:
        kw["dynamics"] = dyn
    if cfg["dynamics_kwargs"] is not None and dynamics is None:
        kw["dynamics_kwargs"] = cfg["dynamics_kwargs"]
    load0 = os.getloadavg()[0]
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        agent = PilcoAgent("rbf", gym.make("pilco/PendulumODE-v0"), seed=seed, **kw)
        agent.learn(n_iterations=iterations)
    finally:
        search.DEFAULT_FTOL, search.DEFAULT_GTOL = saved
        search.set_n_jobs(None)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    hist = agent.history
    first = agent.first_success()
    return {"seed": seed, "config": config, "dynamics": type(agent.model).__name__,
            "wall_s": wall, "cpu_s": cpu, "load_start": load0, "load_end": os.getloadavg()[0],
            "success": first is not None,
            "first_success_iteration": None if first is None else first["iteration"],
            "interaction_s_to_success": None if first is None else first["seconds_with_trial"],
            "n": [r["n_data"] - r["trial_steps"] for r in hist],
            "horizon": [r["horizon"] for r in hist],
            "fit_s": [r["seconds_fit"] for r in hist],
            "policy_s": [r["seconds_policy"] for r in hist],
            "trial_s": [r["seconds_trial"] for r in hist],
            "opt_iterations": [r["opt_iterations"] for r in hist],
            "opt_evaluations": [r["opt_evaluations"] for r in hist],
            "trial_returns": [float(r["trial_return"]) for r in hist],
            "successes": [bool(r["success"]) for r in hist]}


def report(r: dict) -> str:
    lines = [f"seed {r['seed']} [{r['config']}, {r['dynamics']}]: wall {r['wall_s']:.1f} s, "
             f"cpu {r['cpu_s']:.1f} s, load {r['load_start']:.1f} -> {r['load_end']:.1f}; "
             f"success {r['success']} (first at iteration {r['first_success_iteration']}, "
             f"{r['interaction_s_to_success']} s of interaction incl. that trial)",
             "   it     N   H    fit_s  search_s  trial_s  L-BFGS its  evals  trial J  success"]
    for i in range(len(r["n"])):
        evals = r.get("opt_evaluations", [None] * len(r["n"]))[i]
        trial_j = r.get("trial_returns", [float("nan")] * len(r["n"]))[i]
        lines.append(f"  {i + 1:3d} {r['n'][i]:5d} {r['horizon'][i]:3d} {r['fit_s'][i]:8.2f} "
                     f"{r['policy_s'][i]:9.2f} {r['trial_s'][i]:8.2f} {r['opt_iterations'][i]:10d}"
                     f" {evals if evals is not None else '-':>6} {trial_j:8.2f}"
                     f"  {r['successes'][i]}")
    lines.append(f"  total fit {sum(r['fit_s']):.1f} s, search {sum(r['policy_s']):.1f} s, "
                 f"trials {sum(r['trial_s']):.1f} s")
    return "\n".join(lines)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--iterations", type=int, default=10)
    p.add_argument("--parallel-runs", type=int, default=1,
                   help="runs at once (joblib loky workers); 1: in this process")
    p.add_argument("--configs", default="new",
                   help="comma-separated: new, old, s6, cap30 (interleaved "
                   "per seed in this order)")
    p.add_argument("--dynamics", default=None, help="override the dynamics alias")
    p.add_argument("--n-jobs", type=int, default=None,
                   help="policy-search workers of a 'new' run (default: auto)")
    p.add_argument("--out", default=None, help="append JSON lines here")
    a = p.parse_args()
    configs = [c.strip() for c in a.configs.split(",") if c.strip()]
    for c in configs:
        if c not in CONFIGS:
            raise SystemExit(f"unknown configuration {c!r}; known: {sorted(CONFIGS)}")
    jobs = [(s, c) for s in range(a.first_seed, a.first_seed + a.seeds) for c in configs]
    print(f"{os.cpu_count()} cores; load average at start {os.getloadavg()}; "
          f"{len(jobs)} runs, {a.parallel_runs} at a time", flush=True)
    t0 = time.perf_counter()
    if a.parallel_runs == 1:
        results = (run_one(s, c, a.iterations, a.dynamics, a.n_jobs) for s, c in jobs)
    else:
        from joblib import Parallel, delayed
        results = Parallel(n_jobs=a.parallel_runs, backend="loky", return_as="generator")(
            delayed(run_one)(s, c, a.iterations, a.dynamics, a.n_jobs) for s, c in jobs)
    done = []
    for r in results:
        done.append(r)
        print(report(r), flush=True)
        if a.out:
            with open(a.out, "a") as fh:
                fh.write(json.dumps(r) + "\n")
    print(f"\nall runs: {time.perf_counter() - t0:.0f} s of wall clock; load average at end "
          f"{os.getloadavg()}")
    ref = None
    for c in configs:
        rs = [r for r in done if r["config"] == c]
        med = statistics.median(r["wall_s"] for r in rs)
        cpu = statistics.median(r["cpu_s"] for r in rs)
        ok = sum(r["success"] for r in rs)
        inter = [r["interaction_s_to_success"] for r in rs if r["success"]]
        line = (f"{c}: median wall clock {med:.1f} s ({med / 60:.2f} min), median cpu "
                f"{cpu:.1f} s, success {ok}/{len(rs)}, interaction to first success median "
                f"{statistics.median(inter) if inter else float('nan'):.0f} s "
                f"(parallel runs {a.parallel_runs})")
        if ref is None:
            ref = (c, med)
        else:
            line += f"; wall-clock ratio {c}/{ref[0]} = {med / ref[1]:.2f}"
        print(line)


if __name__ == "__main__":
    main()
