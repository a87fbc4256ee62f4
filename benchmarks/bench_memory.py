"""Memory of a long PILCO run on the largest system (issue 18): bounded, no growth beyond the data.

    python benchmarks/bench_memory.py                                  # 8 iterations, ~10 min
    python benchmarks/bench_memory.py --iterations 40 --opt-max-iter 50  # the issue's 40
    python benchmarks/bench_memory.py --tracemalloc                    # + Python heap (slower)
    python benchmarks/bench_memory.py --summarise benchmarks/results/memory_s18.txt

Runs ``PilcoAgent`` (RBF policy, ``dynamics="sparse-gp"``) on
``pilco/CartDoublePendulumSwingUp-v0`` one iteration at a time (single-threaded BLAS) and prints
per iteration: the resident set size now (``/proc/self/statm``) and at its peak
(``resource.getrusage``), the data (transitions, bytes of the buffer's arrays and of the fitted
model's arrays: what must grow), and with ``--tracemalloc`` the traced Python heap now/peak.

Verdict (:func:`verdict`): the RSS increase from iteration 2 to the last (iteration 1 pays the
imports and first-use caches), and over the second half of the iterations, against the increase
of the data and model arrays over the same iterations, with the least-squares slope of RSS per
iteration. A leak (e.g. a cache that
keeps every rollout's autograd graph) grows the RSS by megabytes per iteration while the data
grow by kilobytes.
"""
import argparse
import os
import resource
import sys
import time
import tracemalloc

import numpy as np
from threadpoolctl import threadpool_limits

MB = 1024.0 ** 2


def rss_now() -> float:
    """Current resident set size in bytes (Linux ``/proc/self/statm``)."""
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def rss_peak() -> float:
    """Peak resident set size in bytes (``ru_maxrss`` is in KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024.0


def nbytes(arrays: dict) -> int:
    return int(sum(np.asarray(v).nbytes for v in arrays.values()))


def verdict(table: np.ndarray) -> list[str]:
    """The growth lines of a run's table ``[iterations, 6]`` (iteration, transitions, data MB,
    model MB, RSS MB, peak MB): from iteration 2 to the last (iteration 1 pays the imports and
    first-use caches), and over the second half of the iterations, after the working set of
    the model's fit and moment matching has reached its size (the sparse GP's is capped by its
    pseudo-inputs). A leak shows as RSS growth per iteration in both."""
    lines = []
    for first in (1, len(table) // 2):
        part = table[first:]
        if len(part) < 2:
            continue
        it, rss = part[:, 0], part[:, 4]
        slope = np.polyfit(it, rss, 1)[0]
        d_data = (part[-1, 2] + part[-1, 3]) - (part[0, 2] + part[0, 3])
        lines.append(f"from iteration {int(it[0])} to {int(it[-1])}: RSS {rss[-1] - rss[0]:+.1f} "
                     f"MB (slope {slope:+.2f} MB/iteration), data + model arrays "
                     f"{d_data:+.3f} MB; peak RSS {part[-1, 5]:.1f} MB")
    return lines


def read_table(path) -> np.ndarray:
    """The per-iteration rows ``[iterations, 6]`` of a saved output of this script."""
    rows = []
    for line in open(path):
        fields = line.split()
        if fields and fields[0].isdigit() and len(fields) >= 7:
            rows.append([float(f) for f in fields[:6]])
    return np.array(rows)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="pilco/CartDoublePendulumSwingUp-v0")
    p.add_argument("--dynamics", default="sparse-gp")
    p.add_argument("--iterations", type=int, default=8)
    p.add_argument("--opt-max-iter", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tracemalloc", action="store_true")
    p.add_argument("--summarise", default=None, metavar="OUTPUT",
                   help="print the growth lines of a saved output of this script")
    args = p.parse_args()
    if args.summarise:
        print("\n".join(verdict(read_table(args.summarise))))
        return

    import gymnasium as gym

    import pilco_agent  # noqa: F401
    from pilco_agent import PilcoAgent

    if args.tracemalloc:
        tracemalloc.start()
    t0 = time.perf_counter()
    env = gym.make(args.env)
    agent = PilcoAgent("rbf", env, dynamics=args.dynamics, seed=args.seed, verbose=0,
                       opt_max_iter=args.opt_max_iter,
                       dynamics_kwargs={"n_restarts": 0, "max_iter": 100})
    print(f"memory of {args.iterations} iterations: {args.env}, dynamics={args.dynamics}, "
          f"opt_max_iter={args.opt_max_iter}, seed {args.seed}; python {sys.version.split()[0]}")
    print(f"{'iter':>4} {'trans':>6} {'data MB':>8} {'model MB':>8} {'RSS MB':>8} "
          f"{'peak MB':>8}" + (f" {'heap MB':>8} {'hpeak MB':>8}" if args.tracemalloc else "")
          + f" {'seconds':>8}", flush=True)
    rows = []
    with threadpool_limits(1):
        for _ in range(args.iterations):
            agent.learn(n_iterations=1)
            data = nbytes(agent.buffer.to_arrays())
            model = nbytes(agent.model.get_arrays())
            row = [agent.iteration, len(agent.buffer), data / MB, model / MB, rss_now() / MB,
                   rss_peak() / MB]
            if args.tracemalloc:
                cur, peak = tracemalloc.get_traced_memory()
                row += [cur / MB, peak / MB]
            row.append(time.perf_counter() - t0)
            rows.append(row)
            print(f"{row[0]:4d} {row[1]:6d} {row[2]:8.3f} {row[3]:8.3f} {row[4]:8.1f} "
                  f"{row[5]:8.1f}" + (f" {row[6]:8.1f} {row[7]:8.1f}" if args.tracemalloc
                                      else "") + f" {row[-1]:8.0f}", flush=True)
    print("\n" + "\n".join(verdict(np.array([row[:6] for row in rows]))))
    print(f"total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
