"""GP fit time on pendulum and cart-pole transitions: the runs in worker processes against
one process, measured in the same run.

``GPModel.fit`` makes ``E x (n_restarts + 1)`` independent L-BFGS-B runs (outputs x starts).
From ``GPModel.parallel_fit_min_points`` points on they go to worker processes
(``PILCO_N_JOBS`` / the idle cores); the hyper-parameters are the same bit for bit, which this
script also checks. For each system and ``N`` it prints the wall-clock median over
``--repeats`` fits with 1 worker and with ``--jobs`` workers (alternating, the worker pool
started beforehand), and their ratio. Random-action transitions
(``benchmarks/bench_rollout.py``'s ``random_trials``), the agent's default ``n_restarts=2``.

    python benchmarks/bench_gp_fit.py [--sizes 150 300 600] [--repeats 3] [--jobs 2]
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import gymnasium as gym
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_rollout import random_trials

import pilco_agent  # noqa: F401  (registers the envs)
from pilco_agent.models.gp import GPModel
from pilco_agent.rollout import StateLayout
from pilco_agent.task import task_spec_of


def transitions(env_id, n, seed=0):
    """``(X, Y)``: ``n`` random-action transitions of ``env_id`` in the agent's model layout."""
    env = gym.make(env_id)
    spec = task_spec_of(env)
    layout = StateLayout.default(env.observation_space.shape[0], env.action_space.shape[0],
                                 spec.angle_dims)
    states, actions, next_states = random_trials(env, n, np.random.default_rng(seed))
    return layout.model_point(states, actions)[:n], (next_states - states)[:n]


def timed_fit(X, Y, jobs):
    os.environ["PILCO_N_JOBS"] = str(jobs)
    t0 = time.perf_counter()
    model = GPModel().fit(X, Y, rng=np.random.default_rng(0))
    return time.perf_counter() - t0, model


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[150, 300, 600])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--envs", nargs="+",
                    default=["pilco/PendulumODE-v0", "pilco/CartPoleSwingUp-v0"])
    a = ap.parse_args()
    print(f"GP fit (n_restarts=2), wall-clock medians over {a.repeats} fits; load average at "
          f"start {tuple(round(x, 2) for x in os.getloadavg())}")
    X, Y = transitions(a.envs[0], GPModel.parallel_fit_min_points)
    timed_fit(X, Y, a.jobs)                                   # starts the worker pool
    print(f"  {'env':32s} {'N':>5s} {'E':>3s} {'1 worker s':>11s} {f'{a.jobs} workers s':>11s}"
          f" {'ratio':>6s}  same result")
    for env_id in a.envs:
        for n in a.sizes:
            X, Y = transitions(env_id, n)
            serial, parallel, same = [], [], True
            for _ in range(a.repeats):
                t1, m1 = timed_fit(X, Y, 1)
                t2, m2 = timed_fit(X, Y, a.jobs)
                serial.append(t1)
                parallel.append(t2)
                same &= all(np.array_equal(getattr(m1, k), getattr(m2, k)) for k in
                            ("lengthscales", "signal_variance", "noise_variance"))
            s, p = statistics.median(serial), statistics.median(parallel)
            print(f"  {env_id:32s} {n:5d} {Y.shape[1]:3d} {s:11.2f} {p:11.2f} {s / p:6.2f}  "
                  f"{same}")
    print(f"load average at end {tuple(round(x, 2) for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
