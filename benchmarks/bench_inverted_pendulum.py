"""PILCO on Gymnasium's MuJoCo ``InvertedPendulum-v5``: the issue's acceptance measurement.

Per seed: learn with at most ``--budget`` (300) environment steps of interaction (random trial
included; learning stops before a trial that could pass the budget), then evaluate the
deterministic policy on ``--episodes`` (10) full episodes of the env (its own reward, +1 per
step the pole stays up, 1000 steps at most) from evaluation seeds the agent never saw.
Acceptance (issue 15): mean return >= 950 for at least 9 of 10 seeds.

The configuration (:data:`AGENT_KWARGS`) is what a user who knows PILCO writes: a cost target
(the pole upright over the rail's centre, at rest), the cost's width and weights, and PILCO's
defaults otherwise (GP dynamics, the default planning horizon: the 1000-step episode capped at
50 steps = 2 s, trials as long as that horizon). Tuning is meant for seeds 100..104
(``--seeds 100 101 102 103 104``), the figures reported for seeds 0..9 (the default); see
``benchmarks/results/inverted_pendulum.txt`` for what was run.

    python benchmarks/bench_inverted_pendulum.py --seeds 10 --opt-max-iter 50 \
        --out benchmarks/results/inverted_pendulum.txt

``--seeds N`` runs seeds ``0..N-1``; ``--seeds 7-9`` a range, ``--seeds a b c`` those seeds.
Each seed's line is written (and flushed) when it finishes.
"""
from __future__ import annotations

import argparse
import sys
import time
import types
import warnings

import gymnasium as gym
import numpy as np

from pilco_agent import PilcoAgent
from pilco_agent.cli import seeds_from_tokens

ENV_ID = "InvertedPendulum-v5"
#: the user's settings: a cost target and its shape; everything else is the library default
AGENT_KWARGS = dict(
    policy="linear",
    cost="saturating",
    cost_kwargs={"target": [0.0, 0.0, 0.0, 0.0], "width": 0.5,
                 # the cart's position and the pole's angle (obs = [x, theta, x', theta'])
                 "weights": [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]]},
    start_distribution="observed",
)
EVAL_SEED_BASE = 1_000_000


def make_env():
    """``gym.make(ENV_ID)``. Gymnasium's MuJoCo package imports ``imageio`` (only used to
    write rendered frames to files); where it is not installed, a placeholder module is put
    in its place, as this benchmark renders nothing (``pip install "gymnasium[mujoco]"``
    installs both mujoco and imageio)."""
    try:
        import imageio  # noqa: F401
    except ImportError:
        sys.modules.setdefault("imageio", types.ModuleType("imageio"))
    return gym.make(ENV_ID)


def evaluate(agent, seed: int, episodes: int) -> np.ndarray:
    """Returns of ``episodes`` full episodes of the deterministic policy ``[episodes]``."""
    env = make_env()
    returns = np.zeros(episodes)
    for ep in range(episodes):
        obs, _ = env.reset(seed=EVAL_SEED_BASE + 1000 * seed + ep)
        done = False
        while not done:
            action, _ = agent.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            returns[ep] += reward
            done = terminated or truncated
    return returns


def run_seed(seed: int, budget: int, episodes: int, opt_max_iter: int | None) -> dict:
    t0 = time.perf_counter()
    kwargs = dict(AGENT_KWARGS)
    policy = kwargs.pop("policy")
    if opt_max_iter is not None:
        kwargs["opt_max_iter"] = opt_max_iter
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="the env's episode is")  # the cap, expected
        agent = PilcoAgent(policy, make_env(), seed=seed, **kwargs)
    k = agent.settings["action_repeat"]
    while agent.num_timesteps + agent.trial_length * k <= budget:
        agent.learn(n_iterations=1)
    t_learn = time.perf_counter() - t0
    returns = evaluate(agent, seed, episodes)
    return {"seed": seed, "env_steps": agent.num_timesteps, "iterations": agent.iteration,
            "trial_steps": [r["trial_steps"] for r in agent.history],
            "mean_return": float(returns.mean()), "min_return": float(returns.min()),
            "seconds_learn": t_learn, "seconds_total": time.perf_counter() - t0}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", nargs="+", default=["10"],
                   help="N (seeds 0..N-1), a range (7-9) or a list of seeds (0 3 4 or 0,3,4)")
    p.add_argument("--budget", type=int, default=300, help="environment steps of interaction")
    p.add_argument("--episodes", type=int, default=10, help="evaluation episodes per seed")
    p.add_argument("--opt-max-iter", type=int, default=None,
                   help="L-BFGS iterations per policy search (default: the agent's, 100)")
    p.add_argument("--threshold", type=float, default=950.0)
    p.add_argument("--out", default=None, help="also append the lines to this file")
    args = p.parse_args(argv)
    try:
        seeds = seeds_from_tokens(args.seeds)
    except argparse.ArgumentTypeError as exc:
        p.error(str(exc))
    out = open(args.out, "a") if args.out else None  # noqa: SIM115

    def emit(line):
        print(line, flush=True)
        if out is not None:
            out.write(line + "\n")
            out.flush()

    emit(f"# {ENV_ID}: budget {args.budget} env steps, {args.episodes} evaluation episodes, "
         f"seeds {seeds}, opt_max_iter {args.opt_max_iter or 'default'}; agent {AGENT_KWARGS}")
    emit("seed  env_steps  iterations  mean_return  min_return  learn_s  total_s  trial_steps")
    results = []
    for seed in seeds:
        r = run_seed(seed, args.budget, args.episodes, args.opt_max_iter)
        results.append(r)
        emit(f"{r['seed']:4d}  {r['env_steps']:9d}  {r['iterations']:10d}  "
             f"{r['mean_return']:11.1f}  {r['min_return']:10.1f}  {r['seconds_learn']:7.0f}  "
             f"{r['seconds_total']:7.0f}  {r['trial_steps']}")
    ok = sum(r["mean_return"] >= args.threshold for r in results)
    emit(f"# seeds with mean return >= {args.threshold:g}: {ok} of {len(results)}; median "
         f"mean return {np.median([r['mean_return'] for r in results]):.1f}; median learning "
         f"wall clock {np.median([r['seconds_learn'] for r in results]):.0f} s")
    if out is not None:
        out.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
