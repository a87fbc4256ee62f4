"""Sanity check of a harness SB3 kind on the task its settings were tuned for: Gymnasium's
``Pendulum-v1`` (dense reward, 0.05 s steps, 200-step episodes) with the kind's harness
settings and the zoo's own discount 0.99. Prints the mean return of 5 deterministic episodes
every 2000 steps (the zoo counts about -150 to -200 as solved).

Session 19 used it on CrossQ, which never left the bottom of *our* pendulum (sparse saturating
cost) in 20000 steps on seeds 200 and 201, to rule out a broken integration:

    python benchmarks/check_sb3_on_pendulum_v1.py crossq
"""
import sys
import time

import gymnasium as gym
import torch
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from pilco_agent.harness.agents import SB3_HYPERPARAMS, sb3_class


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    kind = args[0] if args else "crossq"
    blocks = int(args[1]) if len(args) > 1 else 5
    torch.set_num_threads(1)
    kw = dict(SB3_HYPERPARAMS[kind])
    kw.pop("noise_std", None)
    policy = kw.pop("policy")
    kw["gamma"] = 0.99      # the zoo's discount for Pendulum-v1's own 0.05 s step
    agent = sb3_class(kind)(policy, gym.make("Pendulum-v1"), seed=0, device="cpu", verbose=0,
                            **kw)
    t0 = time.perf_counter()
    for k in range(1, blocks + 1):
        agent.learn(2000, reset_num_timesteps=False)
        m, s = evaluate_policy(agent, Monitor(gym.make("Pendulum-v1")), n_eval_episodes=5,
                               deterministic=True)
        print(f"{kind} {k * 2000} steps: mean return {m:.1f} +- {s:.1f} "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
