"""Learn PILCO's pendubot swing-up (one torque, on the inner joint) with the sparse GP agent; the
env's task spec supplies the reference settings (40 iterations, RBF policy with 200 bases,
"sparse-gp").

    python examples/pendubot.py [--seed 0] [--iterations 40] [--out out]
"""
import argparse
import os
import time

import gymnasium as gym

import pilco_agent  # noqa: F401  (registers pilco/PendubotSwingUp-v0)
from pilco_agent import PilcoAgent


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--iterations", type=int, default=40)
    parser.add_argument("--out", default="out")
    args = parser.parse_args()
    os.makedirs(args.out, exist_ok=True)

    env = gym.make("pilco/PendubotSwingUp-v0")
    agent = PilcoAgent("rbf", env, dynamics="sparse-gp", seed=args.seed, verbose=1)
    start = time.perf_counter()
    agent.learn(n_iterations=args.iterations)
    minutes = (time.perf_counter() - start) / 60

    first = agent.first_success()
    if first is None:
        print(f"not solved in {args.iterations} iterations ({minutes:.1f} min)")
    else:
        print(f"solved at learning iteration {first['iteration']}: its policy learned from "
              f"{first['seconds_before']:.1f} s of interaction; wall clock {minutes:.1f} min")
    agent.save(os.path.join(args.out, "pendubot_agent.zip"))


if __name__ == "__main__":
    main()
