"""Where a pendulum run's policy-search time goes (issue 16's profile).

A whole 10-iteration pendulum run spends ~97% of its wall clock in the policy search
(``benchmarks/results/bench_run.txt``). This script splits one policy-search step into its
factors, each measured in this process on one BLAS thread (``time.process_time`` medians):

1. **cost of one value + gradient** of the expected return against the GP's data size ``N``
   and the planning horizon ``H`` (40 = 4 s; 60 = the pendulum's extended horizon), and the
   share of it spent inside the two moment-matching calls of a step (the GP dynamics and the
   RBF policy, both :func:`pilco_agent.models.gp.se_moments`: forward and VJP) against the
   rest of the engine (features, squashing, cost, solves, autograd glue);
2. **evaluations per L-BFGS iteration**: one L-BFGS-B search of ``--search-iters`` iterations
   from the agent's kind of random RBF policy, counting objective calls (line-search trials
   included).

The product (evaluations per iteration x seconds per evaluation x iterations per search x
searches) is the search time of an iteration. Data and policy as in
``benchmarks/bench_rollout.py`` (random pendulum trials, a GP with ``n_restarts=0``, RBF
policy with 20 bases).

    python benchmarks/bench_profile.py [--sizes 40 200 400] [--horizons 40 60] [--repeats 7]
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import autograd
from threadpoolctl import threadpool_limits

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_rollout import median_time, pendulum_setting

from pilco_agent.models.gp import fast as gp_fast
from pilco_agent.rollout import expected_return
from pilco_agent.rollout.search import search_from


class Stopwatch:
    """Wraps ``gp_fast.se_forward`` / ``se_backward`` and sums their process time."""

    def __init__(self):
        self.seconds = 0.0
        self._orig = gp_fast.se_forward, gp_fast.se_backward

    def _wrap(self, fn):
        def timed(*args, **kwargs):
            t0 = time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds += time.process_time() - t0
        return timed

    def __enter__(self):
        gp_fast.se_forward, gp_fast.se_backward = (self._wrap(f) for f in self._orig)
        return self

    def __exit__(self, *exc):
        gp_fast.se_forward, gp_fast.se_backward = self._orig


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[40, 200, 400])
    p.add_argument("--horizons", type=int, nargs="+", default=[40, 60])
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--search-iters", type=int, default=30)
    a = p.parse_args()
    print(f"load average at start {os.getloadavg()}; process-time medians, 1 BLAS thread")
    print("1. one value + gradient of the expected return")
    print("    N    H   value+grad s   per step ms   in se_moments (GP + policy)   rest")
    with threadpool_limits(1, "blas"):
        for N in a.sizes:
            model, policy, cost, m0, S0, layout, _ = pendulum_setting(N)
            x = policy.get_params()
            vg = autograd.value_and_grad(expected_return)
            for H in a.horizons:
                args = (x, model, policy, cost, m0, S0, H, layout)
                t = median_time(lambda args=args, vg=vg: vg(*args), a.repeats)
                # the se_moments kernels are looked up at call time through the module
                # (fused_primitive holds _se_kernel, which calls se_forward by global name)
                with Stopwatch() as sw:
                    t0 = time.process_time()
                    vg(*args)
                    total = time.process_time() - t0
                share = sw.seconds / total
                print(f"  {N:4d} {H:4d} {t:14.3f} {1e3 * t / H:13.2f} {100 * share:24.0f} % "
                      f"{100 * (1 - share):8.0f} %")
        print(f"\n2. one L-BFGS-B search of {a.search_iters} iterations (N = {a.sizes[0]}, "
              f"H = {a.horizons[0]})")
        model, policy, cost, m0, S0, layout, _ = pendulum_setting(a.sizes[0])
        t0 = time.process_time()
        r = search_from(policy.get_params(), model, policy, cost, m0, S0, a.horizons[0], layout,
                        max_iter=a.search_iters)
        cpu = time.process_time() - t0
        print(f"  {r.n_iterations} iterations, {r.n_evaluations} objective evaluations "
              f"({r.n_evaluations / max(r.n_iterations, 1):.2f} per iteration), {cpu:.1f} s CPU, "
              f"J {r.initial_f:.3f} -> {r.best_f:.3f} ({r.message})")


if __name__ == "__main__":
    main()
