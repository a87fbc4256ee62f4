"""Learn PILCO's cart-double-pendulum swing-up (its hardest reference system) with the sparse GP
agent; the env's task spec supplies the reference settings (40 iterations, RBF policy with 200
bases, "sparse-gp").

A full run takes hours on a laptop, so this script saves the agent after every iteration and
picks up where it stopped when run again with the same ``--out``; at the end it saves a plot of
the predicted and real cost per iteration.

    python examples/cart_double_pendulum.py [--seed 0] [--iterations 40] [--out out]
"""
import argparse
import os
import time

import gymnasium as gym

import pilco_agent  # noqa: F401  (registers pilco/CartDoublePendulumSwingUp-v0)
from pilco_agent import PilcoAgent
from pilco_agent.plots import plot_learning


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--iterations", type=int, default=40,
                        help="learning iterations in all, those of an earlier run included")
    parser.add_argument("--out", default="out")
    args = parser.parse_args()
    os.makedirs(args.out, exist_ok=True)
    checkpoint = os.path.join(args.out, "checkpoint.zip")

    env = gym.make("pilco/CartDoublePendulumSwingUp-v0")
    if os.path.exists(checkpoint):
        agent = PilcoAgent.load(checkpoint, env=env)
        print(f"resuming from {checkpoint}: {len(agent.history)} iterations and "
              f"{agent.num_timesteps} env steps done")
    else:
        agent = PilcoAgent("rbf", env, dynamics="sparse-gp", seed=args.seed, verbose=1)
    start = time.perf_counter()
    agent.learn(n_iterations=max(args.iterations - len(agent.history), 0),
                checkpoint_dir=args.out)
    minutes = (time.perf_counter() - start) / 60

    first = agent.first_success()
    if first is None:
        print(f"not solved in {len(agent.history)} iterations ({minutes:.1f} min this run)")
    else:
        print(f"solved at learning iteration {first['iteration']}: its policy learned from "
              f"{first['seconds_before']:.1f} s of interaction; wall clock {minutes:.1f} min "
              f"this run")
    agent.save(checkpoint)   # also after the random trial alone, so a rerun never repeats it
    if agent.history:
        figure = os.path.join(args.out, "cart_double_pendulum_learning.png")
        plot_learning(agent.history, path=figure, title="cart-double-pendulum")
        print(f"learning curve: {figure}")


if __name__ == "__main__":
    main()
