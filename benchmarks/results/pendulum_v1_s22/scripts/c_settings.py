"""Diagnosis: Pendulum-v1 started hanging down (small noise), as PILCO ports do; the same agent."""
import sys, time
import numpy as np, gymnasium as gym
from pilco_agent import PilcoAgent

class Bottom(gym.Wrapper):
    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        rng = self.env.unwrapped.np_random
        th, thd = np.pi + 0.1 * rng.standard_normal(), 0.1 * rng.standard_normal()
        self.env.unwrapped.state = np.array([th, thd])
        return np.array([np.cos(th), np.sin(th), thd], dtype=np.float32), info

seed = int(sys.argv[1])
import json
KW = json.loads(sys.argv[3])
env = Bottom(gym.make("Pendulum-v1")) if sys.argv[4] == "bottom" else gym.make("Pendulum-v1")
agent = PilcoAgent("rbf", env, cost="saturating",
                   cost_kwargs={"target": [1.0, 0.0, 0.0], "width": 0.5}, seed=seed, verbose=0, **KW)
t = time.perf_counter()
for it in range(int(sys.argv[2])):
    agent.learn(n_iterations=1)
    h = agent.history[-1]
    print(it + 1, "trial_env_return", round(h.get("trial_env_return", np.nan), 1), "pred", round(h["predicted_return"], 2),
          "horizon", h.get("horizon"), "wall", round(time.perf_counter() - t), flush=True)
rets = []
for ep in range(10):
    obs, _ = env.reset(seed=10000 + ep)
    R = 0.0
    k = KW.get("action_repeat", 1)
    for t in range(200):
        if t % k == 0:
            u, _ = agent.predict(obs)      # held for action_repeat env steps, as in training
        obs, r, term, trunc, _ = env.step(u)
        R += r
    rets.append(R)
print("returns", np.round(rets, 1).tolist(), "mean", np.mean(rets))
