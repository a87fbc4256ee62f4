"""Learn the pendulum swing-up with the GP agent (thesis defaults) and save the figures.

    python examples/pendulum_gp.py [--seed 0] [--iterations 10] [--out out]
"""
import argparse
import os
import time

import gymnasium as gym

import pilco_agent  # noqa: F401  (registers pilco/PendulumODE-v0)
from pilco_agent import PilcoAgent
from pilco_agent.plots import plot_agent_trial, plot_learning


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--out", default="out")
    args = parser.parse_args()
    os.makedirs(args.out, exist_ok=True)

    env = gym.make("pilco/PendulumODE-v0")
    agent = PilcoAgent("rbf", env, dynamics="gp", seed=args.seed, verbose=1)
    start = time.perf_counter()
    # a checkpoint after every iteration: an interrupted run resumes with PilcoAgent.load
    agent.learn(n_iterations=args.iterations,
                checkpoint_dir=os.path.join(args.out, "checkpoints"))
    minutes = (time.perf_counter() - start) / 60

    first = agent.first_success()
    if first is None:
        print(f"not solved in {args.iterations} iterations ({minutes:.1f} min)")
    else:
        print(f"solved: first successful trial at learning iteration {first['iteration']}, its "
              f"policy learned from {first['seconds_before']:.1f} s of interaction "
              f"({first['seconds_with_trial']:.1f} s with that trial); wall clock "
              f"{minutes:.1f} min for {agent.iteration} iterations")
    agent.save(os.path.join(args.out, "pendulum_gp_agent.zip"))
    if agent.history:   # figures of the learned trials (none with --iterations 0)
        plot_agent_trial(agent, os.path.join(args.out, "pendulum_gp_trial.png"))
        plot_learning(agent.history, os.path.join(args.out, "pendulum_gp_learning.png"))
        print(f"figures and agent written to {args.out}/")
    else:
        print(f"no learning iteration run; agent written to {args.out}/")


if __name__ == "__main__":
    main()
