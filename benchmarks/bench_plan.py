"""The guided search's hot path: predicting every grid point's successor under every action
level (``value_iteration`` on the pendulum's grid: 241 x 320 states x 9 levels = 694k model
inputs). Prints the time of ``GPModel.predict_mean`` (the mean only, what the plan calls)
against the baseline ``GPModel.predict`` (mean and variance) on the same inputs, their ratio
and the whole ``guided_start`` (median of ``--repeats``), for a GP of ``--n`` transitions
(440: the pendulum after 10 iterations).

    python benchmarks/bench_plan.py [--n 440] [--repeats 3]
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from pilco_agent.costs import SaturatingCost
from pilco_agent.models.gp import GPModel
from pilco_agent.policies import RBFPolicy
from pilco_agent.rollout import StateLayout
from pilco_agent.rollout.plan import action_levels, guided_start, state_grid


def pendulum_gp(n: int, rng) -> GPModel:
    x = np.column_stack([rng.uniform(-8, 8, n), rng.uniform(-np.pi / 2, 3 * np.pi / 2, n)])
    u = rng.uniform(-2.5, 2.5, n)
    X = np.column_stack([x[:, 0], np.sin(x[:, 1]), np.cos(x[:, 1]), u])
    Y = np.column_stack([0.3 * (u - 4.9 * np.sin(x[:, 1])), 0.1 * x[:, 0]])
    return GPModel.from_hyperparameters(X, Y, lengthscales=[[5.0, 1.0, 1.0, 5.0]] * 2,
                                        signal_variance=[1.0, 0.5],
                                        noise_variance=[1e-4, 1e-5])


def median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=440)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    rng = np.random.default_rng(0)
    model = pendulum_gp(args.n, rng)
    layout = StateLayout.default(2, 1, [1])
    visited = np.array([[-8.0, 0.0], [8.0, 2 * np.pi]])
    grid = state_grid(visited, layout.angle_dims)
    levels = action_levels([2.5], 9)
    pts = grid.points
    X = layout.model_point(np.repeat(pts, len(levels), axis=0), np.tile(levels, (len(pts), 1)))
    t_mean = median_time(lambda: model.predict_mean(X), args.repeats)
    t_full = median_time(lambda: model.predict(X), args.repeats)
    np.testing.assert_allclose(model.predict_mean(X[:1000]), model.predict(X[:1000])[0],
                               rtol=1e-10, atol=1e-12)
    cost = SaturatingCost(target=[0.0, np.pi], width=0.5, angle_dims=[1],
                          weights=[[0, 0, 1.0, 0], [0, 0, 0, 1.0]])
    policy = RBFPolicy(3, 1, 2.5, n_basis=20)
    policy.initialize(rng)
    t_start = median_time(lambda: guided_start(model, policy, cost, layout, np.zeros(2), 60,
                                               visited), args.repeats)
    print(f"GP of {args.n} transitions, {len(X)} model inputs ({grid.shape[0]} x "
          f"{grid.shape[1]} states x {len(levels)} levels), median of {args.repeats}:")
    print(f"  predict (mean and variance, baseline): {t_full:.2f} s")
    print(f"  predict_mean:                          {t_mean:.2f} s  ratio {t_full / t_mean:.1f}x")
    print(f"  guided_start (grid, 60-step DP, plan, start): {t_start:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
