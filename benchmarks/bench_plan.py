"""The guided search's hot path: predicting every grid point's successor under every action
level (``value_iteration`` on the pendulum's grid: 241 x 320 states x 9 levels = 694k model
inputs). Prints, for a GP of ``--n`` transitions (440: the pendulum after 10 iterations),
medians of ``--repeats``:

* ``GPModel.predict_mean`` (the mean only, what the plan calls) against the baseline
  ``GPModel.predict`` (mean and variance) on the same inputs, and their ratio;
* the whole ``guided_start`` with the plan's blocks of ``PLAN_BLOCK`` model inputs against
  session 21's blocks of 20000 (the baseline: temporaries that leave the cache), and the ratio;
* PBP (the thesis' 4 x 50 networks, fitted on the same data): its mean over the plan's
  inputs in both block sizes, and its ReLU moments (``relu_moments_np``, one ``erfcx`` per
  element) against the reference ``relu_moments`` with the extra ``ndtr`` the old fast path
  made (``ndtr``, ``log_ndtr``), on one block of a 50-unit layer.

    python benchmarks/bench_plan.py [--n 440] [--repeats 3]
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from pilco_agent.costs import SaturatingCost
from pilco_agent.models.gp import GPModel
from pilco_agent.models.pbp import PBPModel
from pilco_agent.models.pbp.maths import ndtr, relu_moments, relu_moments_np
from pilco_agent.policies import RBFPolicy
from pilco_agent.rollout import StateLayout
from pilco_agent.rollout.plan import (
    PLAN_BLOCK,
    action_levels,
    guided_start,
    mean_step,
    state_grid,
)


def pendulum_data(n: int, rng):
    """``(X [n, 4], Y [n, 2])``: pendulum-like transitions over the whole phase space."""
    x = np.column_stack([rng.uniform(-8, 8, n), rng.uniform(-np.pi / 2, 3 * np.pi / 2, n)])
    u = rng.uniform(-2.5, 2.5, n)
    X = np.column_stack([x[:, 0], np.sin(x[:, 1]), np.cos(x[:, 1]), u])
    Y = np.column_stack([0.3 * (u - 4.9 * np.sin(x[:, 1])), 0.1 * x[:, 0]])
    return X, Y


def pendulum_gp(X, Y) -> GPModel:
    """A GP on ``X, Y`` with fixed pendulum-like hyper-parameters."""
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
    data = pendulum_data(args.n, rng)
    model = pendulum_gp(*data)
    layout = StateLayout.default(2, 1, [1])
    visited = np.array([[-8.0, 0.0], [8.0, 2 * np.pi]])
    grid = state_grid(visited, layout.angle_dims)
    levels = action_levels([2.5], 9)
    pts = grid.points
    x_all, u_all = np.repeat(pts, len(levels), axis=0), np.tile(levels, (len(pts), 1))
    X = layout.model_point(x_all, u_all)
    t_mean = median_time(lambda: model.predict_mean(X), args.repeats)
    t_full = median_time(lambda: model.predict(X), args.repeats)
    np.testing.assert_allclose(model.predict_mean(X[:1000]), model.predict(X[:1000])[0],
                               rtol=1e-10, atol=1e-12)
    cost = SaturatingCost(target=[0.0, np.pi], width=0.5, angle_dims=[1],
                          weights=[[0, 0, 1.0, 0], [0, 0, 0, 1.0]])
    policy = RBFPolicy(3, 1, 2.5, n_basis=20)
    policy.initialize(rng)
    block = PLAN_BLOCK
    t_start, t_start_old = (
        median_time(lambda b=b: guided_start(model, policy, cost, layout, np.zeros(2), 60,
                                             visited, block=b), args.repeats)
        for b in (block, 20_000))

    pbp = PBPModel(epochs=20, seed=0).fit(*data)
    t_pbp = {b: median_time(lambda b=b: mean_step(pbp, layout, b)(x_all, u_all), args.repeats)
             for b in (20_000, block)}
    m = rng.uniform(-3, 3, (2, 50, block))
    v = rng.uniform(0.1, 2.0, (2, 50, block))
    t_relu_np = median_time(lambda: [relu_moments_np(m, v) for _ in range(20)], args.repeats)
    t_relu_ref = median_time(lambda: [(relu_moments(m, v), ndtr(-m / np.sqrt(v)))
                                      for _ in range(20)], args.repeats)

    print(f"GP of {args.n} transitions, {len(X)} model inputs ({grid.shape[0]} x "
          f"{grid.shape[1]} states x {len(levels)} levels), median of {args.repeats}:")
    print(f"  predict (mean and variance, baseline): {t_full:.2f} s")
    print(f"  predict_mean:                          {t_mean:.2f} s  ratio {t_full / t_mean:.1f}x")
    print(f"  guided_start (grid, 60-step DP, plan, start), blocks of 20000 (baseline): "
          f"{t_start_old:.2f} s")
    print(f"  guided_start, blocks of {block}:  {t_start:.2f} s  "
          f"ratio {t_start_old / t_start:.1f}x")
    print(f"PBP 4 x 50 (fitted on the same data), mean over the {len(X)} inputs:")
    print(f"  blocks of 20000 (baseline): {t_pbp[20_000]:.2f} s")
    print(f"  blocks of {block}:  {t_pbp[block]:.2f} s  ratio {t_pbp[20_000] / t_pbp[block]:.1f}x")
    print(f"  ReLU moments of a [2, 50, {block}] block, x20: reference + ndtr (baseline) "
          f"{t_relu_ref:.3f} s, relu_moments_np {t_relu_np:.3f} s  ratio "
          f"{t_relu_ref / t_relu_np:.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
