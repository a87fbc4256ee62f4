"""Gymnasium's ``Pendulum-v1`` as a user who knows PILCO writes it (issue 15's generic path): a
saturating cost on the tip (``[cos, sin]`` of the observation ``[cos theta, sin theta,
theta_dot]``, target upright, width 0.5), PILCO ports' time step and horizon
(``action_repeat=3``: 0.15 s, 40 steps = 6 s) and the env's random start over the whole circle
as four start distributions averaged in the objective (thesis eq. 3.16: quarter arcs, each
the moment-matched Gaussian of ``theta ~ U[c - pi/4, c + pi/4]``, ``theta_dot ~ U[-1, 1]``).
Prints each iteration's trial return (Gymnasium's reward over the trial's 120 env steps) and
planned J, then the mean return of 10 seeded 200-step episodes (seeds 10000-10009; the
policy's action held for 3 env steps, as in training). Extra agent settings as JSON.

    python benchmarks/study_pendulum_v1.py SEED ITERATIONS ['{"n_basis": ...}']
"""
import json
import sys
import time

import gymnasium as gym
import numpy as np

from pilco_agent import PilcoAgent

seed, iters = int(sys.argv[1]), int(sys.argv[2])
KW = json.loads(sys.argv[3]) if len(sys.argv) > 3 else {}
env = gym.make("Pendulum-v1")
rng = np.random.default_rng(0)
starts = []
for c in np.arange(4) * np.pi / 2:          # quarter arcs of the circle, theta_dot ~ U[-1, 1]
    th = c + rng.uniform(-np.pi / 4, np.pi / 4, 20000)
    x = np.column_stack([np.cos(th), np.sin(th), rng.uniform(-1, 1, 20000)])
    starts.append((x.mean(0), np.cov(x.T)))
settings = dict(cost="saturating", cost_kwargs={"target": [1.0, 0.0, 0.0], "width": 0.5,
                                                "weights": [[1, 0, 0], [0, 1, 0]]},
                action_repeat=3, horizon=40, initial_mean=starts[0][0], initial_cov=starts[0][1],
                extra_initial_states=starts[1:], seed=seed, verbose=0)
settings.update(KW)
agent = PilcoAgent("rbf", env, **settings)
t = time.perf_counter()
for it in range(iters):
    agent.learn(n_iterations=1)
    h = agent.history[-1]
    print(it + 1, "trial_env_return", round(h.get("trial_env_return", np.nan), 1), "pred",
          round(h["predicted_return"], 2), "horizon", h.get("horizon"), "wall",
          round(time.perf_counter() - t), flush=True)
rets = []
for ep in range(10):
    obs, _ = env.reset(seed=10000 + ep)
    R = 0.0
    for t_ in range(200):
        if t_ % 3 == 0:
            u, _ = agent.predict(obs)          # held for 3 env steps, as in training
        obs, r, term, trunc, _ = env.step(u)
        R += r
    rets.append(R)
print("returns", np.round(rets, 1).tolist(), "mean", round(float(np.mean(rets)), 1))
