"""What a user who knows PILCO writes for Gymnasium's Pendulum-v1: a cost target, nothing else."""
import sys, time, json
import numpy as np, gymnasium as gym
from pilco_agent import PilcoAgent
seed = int(sys.argv[1])
env = gym.make("Pendulum-v1")
agent = PilcoAgent("rbf", env, cost="saturating",
                   cost_kwargs={"target": [1.0, 0.0, 0.0], "width": 0.5}, seed=seed, verbose=1)
t = time.perf_counter()
agent.learn(n_iterations=int(sys.argv[2]) if len(sys.argv) > 2 else 8)
print("learn wall", time.perf_counter() - t)
# evaluate: 10 episodes of the full 200 steps, Gymnasium's own return
rets = []
for ep in range(10):
    obs, _ = env.reset(seed=10000 + ep)
    R = 0.0
    for _ in range(200):
        u, _ = agent.predict(obs)
        obs, r, term, trunc, _ = env.step(u)
        R += r
        if term or trunc:
            break
    rets.append(R)
print("returns", np.round(rets, 1).tolist(), "mean", np.mean(rets))
print(json.dumps([{k: h.get(k) for k in ("iteration", "predicted_return", "trial_return", "trial_steps")} for h in agent.history]))
