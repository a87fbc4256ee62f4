"""How flat is the first policy search's start on each reference system? (issue 16, session 8)

For each system, with the agent's defaults: the random trial(s), the model fitted on them, the
fresh random policy of the first iteration; then, at that start,

* ``J`` and the largest entry of ``grad J`` against L-BFGS-B's ``gtol`` (1e-5): a start whose
  gradient already meets ``gtol`` is "flat", and plain L-BFGS-B stops there before its first
  step (scipy's own iteration count is printed: 0 on a flat start);
* :func:`pilco_agent.rollout.search.search_from` with ``--max-iter`` iterations from it: the
  value reached, its iterations and how many of them were flat-start iterations (on
  ``(J - J(x)) / |grad J(x)|_max``, see its docstring).

Session 8 found the pendubot's start flat (J = 60 - 2e-12, |grad J| = 4e-11: the pendubot never
learned before the flat-start search); the other systems' starts are not.

    python benchmarks/bench_flat_start.py [--envs ...] [--seed 0] [--max-iter 30]
"""
from __future__ import annotations

import argparse
import time

import autograd
import gymnasium as gym
import numpy as np
import scipy.optimize

import pilco_agent  # noqa: F401  (registers the envs)
from pilco_agent import PilcoAgent
from pilco_agent.rollout import expected_return
from pilco_agent.rollout.search import DEFAULT_GTOL, search_from

ENVS = ["pilco/CartPoleSwingUp-v0", "pilco/DoublePendulumSwingUp-v0",
        "pilco/PendubotSwingUp-v0", "pilco/CartDoublePendulumSwingUp-v0"]


def first_start(env_id: str, seed: int):
    """The first iteration's search problem: ``(agent, model, x0, m0, S0)``."""
    agent = PilcoAgent("rbf", gym.make(env_id), seed=seed)
    agent.learn(n_iterations=0)                     # the random trial(s) only
    X, Y = agent.training_data()
    model = agent._new_model()
    model.fit(X, Y, rng=np.random.default_rng(agent.rng.integers(2 ** 63)))
    agent.policy.initialize(agent.rng, **agent._policy_init_kwargs())
    m0, S0 = agent._starts()
    return agent, model, agent.policy.get_params(), m0, S0


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--envs", nargs="+", default=ENVS)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-iter", type=int, default=30)
    a = ap.parse_args()
    print(f"seed {a.seed}; gtol {DEFAULT_GTOL:g}; search_from with max_iter {a.max_iter}")
    print(f"{'system':38s} {'N':>4s} {'H':>4s} {'J(x0)':>14s} {'|grad|max':>9s} {'flat':>5s} "
          f"{'scipy its':>9s} {'J after':>9s} {'its':>4s} {'flat its':>8s} {'s':>6s}")
    for env_id in a.envs:
        agent, model, x0, m0, S0 = first_start(env_id, a.seed)
        args = (model, agent.policy, agent.cost, m0, S0, agent.horizon, agent.layout)
        J0, g0 = autograd.value_and_grad(expected_return)(x0, *args)
        gmax = float(np.max(np.abs(g0)))
        plain = scipy.optimize.minimize(
            autograd.value_and_grad(expected_return), x0, args=args, jac=True,
            method="L-BFGS-B", options={"maxiter": 1, "gtol": DEFAULT_GTOL})
        t0 = time.perf_counter()
        run = search_from(x0, *args, max_iter=a.max_iter)
        sec = time.perf_counter() - t0
        print(f"{env_id:38s} {len(agent.buffer):4d} {agent.horizon:4d} {J0:14.10f} "
              f"{gmax:9.2e} {str(gmax <= DEFAULT_GTOL):>5s} {plain.nit:9d} {run.best_f:9.4f} "
              f"{run.n_iterations:4d} {run.n_flat_iterations:8d} {sec:6.1f}", flush=True)


if __name__ == "__main__":
    main()
