"""The value trace of every L-BFGS-B run of a pendulum learning run (issue 16's stopping study).

Wraps ``scipy.optimize.minimize`` (the policy searches and the GP hyper-parameter fits both
call it) with a callback that records ``(value, seconds)`` after every iteration, runs
``PilcoAgent("rbf", gym.make("pilco/PendulumODE-v0"), seed=SEED)`` one learning iteration at a
time and appends one JSON line per iteration (``iteration, n, H, success, search_s, traces``).
Then prints, for every trace of at least 30 iterations (the policy searches), its value at
iterations 0, 10, 20, 30, 50, 75 and at the end, and where scipy's ``ftol`` rule
(``(f_k - f_k+1) / max(|f_k|, |f_k+1|, 1) <= ftol``) would have stopped it.

    python benchmarks/bench_search_trace.py --seed 0 --iterations 5 --out trace0.jsonl
    python benchmarks/bench_search_trace.py --report trace0.jsonl     # only the table
"""
from __future__ import annotations

import argparse
import json
import time

FTOLS = (1e-4, 3e-5, 1e-5, 3e-6, 1e-6)


def record(seed: int, iterations: int, out: str) -> None:
    import gymnasium as gym
    import scipy.optimize

    import pilco_agent  # noqa: F401 - registers the envs
    from pilco_agent import PilcoAgent
    from pilco_agent.rollout import search

    traces = []
    original = scipy.optimize.minimize

    def minimize(fun, x0, **kwargs):
        trace, t0 = [], time.perf_counter()

        def callback(intermediate_result):
            trace.append((float(intermediate_result.fun), time.perf_counter() - t0))
        result = original(fun, x0, callback=callback, **kwargs)
        traces.append(trace)
        return result

    search.scipy.optimize.minimize = minimize
    try:
        agent = PilcoAgent("rbf", gym.make("pilco/PendulumODE-v0"), seed=seed)
        with open(out, "w") as fh:
            for _ in range(iterations):
                traces.clear()
                agent.learn(n_iterations=1)
                r = agent.history[-1]
                fh.write(json.dumps({"iteration": r["iteration"], "n": r["n_data"],
                                     "H": r["horizon"], "success": bool(r["success"]),
                                     "search_s": r["seconds_policy"], "traces": traces}) + "\n")
                fh.flush()
    finally:
        search.scipy.optimize.minimize = original


def report(path: str) -> None:
    from pilco_agent.harness.experiment import read_records
    for r in read_records(path):
        for trace in r["traces"]:
            if len(trace) < 30:           # a GP hyper-parameter fit
                continue
            f = [v for v, _ in trace]
            at = [round(f[min(i, len(f) - 1)], 3) for i in (0, 10, 20, 30, 50, 75, len(f) - 1)]
            stops = []
            for ftol in FTOLS:
                k = next((i for i in range(1, len(f))
                          if (f[i - 1] - f[i]) / max(abs(f[i - 1]), abs(f[i]), 1) <= ftol), None)
                stops.append(f"{ftol:g}: {'never' if k is None else f'it {k} ({f[k]:.3f})'}")
            print(f"iteration {r['iteration']} (N {r['n']}, H {r['H']}, success {r['success']}): "
                  f"{len(f)} L-BFGS iterations, value at 0/10/20/30/50/75/end {at}; "
                  f"ftol stops: {'; '.join(stops)}")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--iterations", type=int, default=5)
    p.add_argument("--out", default="search_trace.jsonl")
    p.add_argument("--report", default=None, help="only print the table of this file")
    a = p.parse_args()
    if a.report is None:
        record(a.seed, a.iterations, a.out)
    report(a.report or a.out)


if __name__ == "__main__":
    main()
