"""Is the policy-search objective smooth where a run's searches fail? (issue 16/18 diagnostic)

Session 8's whole runs (``benchmarks/results/bench_run_s8.txt``): seed 4 succeeds at
iteration 2, then its searches end in scipy's ``ABNORMAL`` line-search stop after a few
iterations with 20-50 evaluations each, and its trials from iteration 5 on fail. This script
runs ``PilcoAgent("rbf", PendulumODE, seed=--seed).learn(n_iterations=--iterations)`` and, at
the final model and policy, prints:

* the RBF policy's basis weights ``beta = K^-1 y`` (range) and length-scales;
* the predicted state covariance's eigenvalues and the expected cost along the rollout;
* ``J(x + t d) - J(x)`` for ``t`` in ``[-4e-6, 4e-6]`` along a random unit direction ``d``,
  for planning horizons 20 to the agent's: smooth (linear at this scale) or not;
* per rollout step, how far the predicted state, the action's moments and the cost along
  that line are from smooth (the residual of a quadratic fit in ``t``);
* the policy's variance against the size of the terms it is the difference of (the round-off
  to expect in it);
* central finite differences of J against the analytic directional derivative.

    python benchmarks/bench_objective_noise.py [--seed 4] [--iterations 5] [--save A.zip]
    python benchmarks/bench_objective_noise.py --load A.zip   (the same state, other code)
"""
from __future__ import annotations

import argparse

import autograd
import gymnasium as gym
import numpy as np

import pilco_agent  # noqa: F401  (registers the envs)
from pilco_agent import PilcoAgent
from pilco_agent.rollout import expected_return, rollout


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=4)
    ap.add_argument("--iterations", type=int, default=5)
    ap.add_argument("--save", help="write the learned agent's archive here")
    ap.add_argument("--load", help="analyse this archive instead of learning")
    a = ap.parse_args()
    env = gym.make("pilco/PendulumODE-v0")
    if a.load:
        ag = PilcoAgent.load(a.load, env)
    else:
        ag = PilcoAgent("rbf", env, seed=a.seed)
        ag.learn(n_iterations=a.iterations)
    if a.save:
        ag.save(a.save)
    print(f"seed {a.seed}, {a.iterations} iterations, N = {len(ag.buffer)}, planning horizon "
          f"{ag.horizon}")
    for r in ag.history:
        print(f"  it {r['iteration']:2d}: L-BFGS {r['opt_iterations']:3d} its, "
              f"{r['opt_evaluations']:3d} evals, NaN backoffs {r['opt_nan_backoffs']}, "
              f"{r['opt_message'][:40]:40s} predicted J {r['predicted_return']:6.2f}, "
              f"trial J {r['trial_return']:6.2f}, success {r['success']}")
    p = ag.policy
    Z, y, log_ell = p.unpack(p.get_params())
    beta, ell = p._beta(Z, y, log_ell)
    print(f"policy: beta in [{beta.min():.1f}, {beta.max():.1f}] (targets y in "
          f"[{y.min():.2f}, {y.max():.2f}]), length-scales {np.round(ell.ravel(), 2).tolist()}")
    m0, S0 = ag._starts()
    x = p.get_params()
    tr = rollout(ag.model, p, ag.cost, *ag.start_distribution(), ag.horizon, ag.layout)
    print("predicted state: step, mean, covariance eigenvalues, expected cost")
    for t in range(0, ag.horizon, 10):
        print(f"  {t + 1:3d} {np.round(tr.means[t], 3).tolist()} "
              f"{[float(f'{e:.3g}') for e in np.linalg.eigvalsh(tr.covs[t])]} "
              f"{float(tr.cost_mean[t]):.3f}")
    d = np.random.default_rng(3).normal(size=x.size)
    d /= np.linalg.norm(d)
    ts = np.linspace(-4e-6, 4e-6, 9)
    print("J(x + t d) - J(x), t = -4e-6 .. 4e-6 (smooth: linear in t)")
    for H in range(20, ag.horizon + 1, 10):
        args = (ag.model, p, ag.cost, m0, S0, H, ag.layout, 0.0, 1.0)
        J = np.array([expected_return(x + t * d, *args) for t in ts])
        print(f"  H {H:3d}: {' '.join(f'{v:+.1e}' for v in J - J[4])}")
    print("where the noise starts: per step, the largest residual of a quadratic fit in t,")
    print("relative to the largest value (1e-16 would be round-off)")
    print("  step  state mean  state cov  action mean  action var  cost")
    trs = []
    for t in ts:
        p.set_params(x + t * d)
        trs.append(rollout(ag.model, p, ag.cost, *ag.start_distribution(), ag.horizon,
                           ag.layout))
    p.set_params(x)
    fit = np.vstack([np.ones_like(ts), ts, ts ** 2]).T
    for k in range(0, ag.horizon, 6):
        row = []
        for name in ("means", "covs", "action_means", "action_covs", "cost_mean"):
            v = np.array([getattr(tr, name)[k] for tr in trs]).reshape(len(ts), -1)
            res = v - fit @ np.linalg.lstsq(fit, v, rcond=None)[0]
            row.append(np.max(np.abs(res)) / (np.max(np.abs(v)) + 1e-300))
        print(f"  {k + 1:4d} " + "  ".join(f"{r:9.1e}" for r in row))
    # the policy's variance V = beta^T Q beta - M^2 as a difference of large terms: the
    # round-off to expect in V is about eps |beta|^T Q |beta| / V
    from pilco_agent.models.gp import fast
    from pilco_agent.moments import angle_features_forward
    pi = np.array(ag.layout.policy_inputs)
    angles = [int(i) for i in ag.layout.angle_dims]
    print("policy variance: step, V, |beta|^T Q |beta|, relative round-off to expect in V "
          "from its cancelling form beta^T Q beta - M^2 (the form before session 9)")
    for k in (0, 10, 20, 30, 40):
        m, S = ag.start_distribution() if k == 0 else (tr.means[k - 1], tr.covs[k - 1])
        mz, Sz, _, _ = angle_features_forward(np.asarray(m), np.asarray(S), angles)
        _, V, _, c = fast.se_forward(mz[pi], Sz[np.ix_(pi, pi)], Z, beta, ell, np.ones(1), None,
                                     keep=True)
        big = np.abs(beta[0]) @ c["Q"][0] @ np.abs(beta[0])
        rel = np.finfo(float).eps * big / V[0, 0]
        print(f"  {k + 1:4d} {V[0, 0]:10.3g} {big:10.3g} {rel:10.1e}")
    args = (ag.model, p, ag.cost, m0, S0, ag.horizon, ag.layout, 0.0, 1.0)
    _, g = autograd.value_and_grad(expected_return)(x, *args)
    print(f"directional derivative at H = {ag.horizon}: analytic {g @ d:.4g}; central FD:")
    for h in (1e-3, 1e-4, 1e-5, 1e-6):
        fd = (expected_return(x + h * d, *args) - expected_return(x - h * d, *args)) / (2 * h)
        print(f"  h {h:.0e}: {fd:.4g}")


if __name__ == "__main__":
    main()
