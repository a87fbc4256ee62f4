"""Timing of the 40-step expected return and its gradient in the pendulum setting.

GP dynamics on N = 300 and 400 transitions (random pendulum trials, ``GPModel(n_restarts=0)``),
4 model inputs after angle features (``[angular velocity, sin, cos, u]``), 2 outputs, RBF policy
with 20 bases, saturating tip cost, horizon 40, one start. Compares, in the same run:

* ``fast``: :func:`pilco_agent.rollout.expected_return` (the engine of
  :mod:`pilco_agent.rollout.engine`: each horizon one autograd primitive with hand-chained VJPs;
  ``se_moments`` with its own VJP for the GP and the policy);
* ``autograd``: :func:`pilco_agent.rollout.maths.expected_return_reference`, the same vectorised
  maths written plainly with ``autograd.numpy`` (only ``se_moments`` is a primitive);
* ``naive``: a straightforward version kept here only: plain autograd everywhere, the GP and
  RBF moments by Python loops over output pairs (:func:`bench_gp_moments.naive_moments`) and
  the GP factorisation (Cholesky, ``K^-1``, ``beta``) recomputed at every step.

Times are medians of ``time.process_time`` (this process' CPU time; steadier than wall time on
a shared machine) with BLAS limited to one thread (threadpoolctl); ratios are against ``naive``
measured in the same run. The three values and gradients are checked to agree first. Also
printed: the number of autograd graph nodes of one value-and-gradient, and the time of one
:func:`pilco_agent.rollout.rollout` (the reported trajectory: the engine's forward pass with the
state checks), whose value is checked to be the fast objective.

The data are random pendulum trials (40 steps each, actions uniform in ``[-u_max, u_max]``,
reset seeds and actions drawn from ``default_rng(seed)``); the RBF centres are drawn from a pool
around the visited states with the angle uniform on the circle, as the agent does.

Run: ``python benchmarks/bench_rollout.py [--repeats 15] [--naive-repeats 3] [--sizes 300 400]``
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import autograd
import autograd.core
import autograd.numpy as anp
import gymnasium as gym
import numpy as np
from threadpoolctl import threadpool_limits

import pilco_agent  # noqa: F401  (registers the environments)
from pilco_agent import registry
from pilco_agent.costs.base import objective
from pilco_agent.models.gp import GPModel
from pilco_agent.moments import angle_features_reference, sin_gain_reference, squash_sin_reference
from pilco_agent.policies import RBFPolicy
from pilco_agent.rollout import StateLayout, expected_return, rollout
from pilco_agent.rollout.maths import expected_return_reference
from pilco_agent.rollout.maths import solve_psd as _solve_psd_reference
from pilco_agent.task import task_spec_of

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_gp_moments import naive_moments


def naive_mean_moments(m, S, Z, beta, ell):
    """RBF policy moments (a GP mean, unit signal variance, no model variance): loops over
    output pairs, explicit ``R`` matrices (autograd.numpy)."""
    D = Z.shape[1]
    U = beta.shape[0]
    inp = Z - m
    M, C, k = [], [], []
    for a in range(U):
        t = anp.linalg.solve(S + anp.diag(ell[a] ** 2), anp.transpose(inp))
        q = (anp.exp(-0.5 * anp.sum(anp.transpose(inp) * t, axis=0))
             / anp.sqrt(anp.linalg.det(anp.dot(S, anp.diag(1 / ell[a] ** 2)) + np.eye(D))))
        M.append(anp.dot(beta[a], q))
        C.append(anp.dot(S, anp.dot(t, beta[a] * q)))
        k.append(-0.5 * anp.sum((inp / ell[a]) ** 2, axis=1))
    rows = []
    for a in range(U):
        row = []
        for b in range(U):
            iLa, iLb = anp.diag(1 / ell[a] ** 2), anp.diag(1 / ell[b] ** 2)
            R = anp.dot(S, iLa + iLb) + np.eye(D)
            T = anp.linalg.solve(R, S) / 2
            za, zb = anp.dot(inp, iLa), anp.dot(inp, iLb)
            maha = (anp.sum(anp.dot(za, T) * za, 1)[:, None]
                    + anp.sum(anp.dot(zb, T) * zb, 1)[None, :]
                    + 2 * anp.dot(anp.dot(za, T), anp.transpose(zb)))
            Q = anp.exp(k[a][:, None] + k[b][None, :] + maha) / anp.sqrt(anp.linalg.det(R))
            row.append(anp.dot(beta[a], anp.dot(Q, beta[b])) - M[a] * M[b])
        rows.append(anp.stack(row))
    return anp.stack(M), anp.stack(rows) + 1e-8 * np.eye(U), anp.stack(C, axis=1)


def naive_expected_return(params, data, policy, cost, m0, S0, horizon, layout):
    """The 40-step return written straightforwardly (see the module docstring)."""
    X, Y, ell, sf2, sn2 = data
    D = layout.state_dim
    pi, mi, A = list(layout.policy_inputs), list(layout.model_inputs), list(layout.angle_dims)
    Z, beta_u, ell_u = policy.prepare(params)
    m, S, total = m0, S0, 0.0
    for _ in range(horizon):
        mz, Sz, _ = angle_features_reference(m, S, A)
        mp, Sp = mz[pi], Sz[pi][:, pi]
        mu_a, S_a, C_pa = naive_mean_moments(mp, Sp, Z, beta_u, ell_u)
        mu_u, S_u, _ = squash_sin_reference(mu_a, S_a, policy.u_max)
        C_pu = C_pa * sin_gain_reference(mu_a, S_a, policy.u_max)[None, :]
        C_zu = anp.dot(Sz[:, pi], _solve_psd_reference(Sp, C_pu))
        mj = anp.concatenate([mz, mu_u])
        Sj = anp.concatenate([anp.concatenate([Sz, C_zu], axis=1),
                              anp.concatenate([anp.transpose(C_zu),
                                               0.5 * (S_u + anp.transpose(S_u))], axis=1)], axis=0)
        mm, Sm = mj[mi], Sj[mi][:, mi]
        M, S_D, C_mD = naive_moments(mm, Sm, X, Y, ell, sf2, sn2)   # factorises K every step
        C_xD = anp.dot(Sj[:D][:, mi], _solve_psd_reference(Sm, C_mD))
        m = m + M
        T = S + S_D + C_xD + anp.transpose(C_xD)
        S = 0.5 * (T + anp.transpose(T)) + np.diag(0.5 * sn2)     # the noise floor
        mz, Sz, _ = angle_features_reference(m, S, cost.angle_dims)
        c, v = cost.feature_moments_reference(mz, Sz)
        total = total + objective(c, v)
    return total


def random_trials(env, n_steps, rng, trial_length=40):
    """States, actions and next states of random trials until ``n_steps`` transitions."""
    high = np.asarray(env.action_space.high, float)
    xs, us, xn = [], [], []
    while len(xs) < n_steps:
        x, _ = env.reset(seed=int(rng.integers(2 ** 31 - 1)))
        for _ in range(trial_length):
            u = rng.uniform(-high, high)
            x_next, _, terminated, _, _ = env.step(np.asarray(u, dtype=np.float32))
            xs.append(np.asarray(x, float)), us.append(np.asarray(u, float))
            xn.append(np.asarray(x_next, float))
            x = x_next
            if terminated:
                break
    return np.array(xs), np.array(us).reshape(len(us), -1), np.array(xn)


def pendulum_setting(N, seed=0):
    """``(model, policy, cost, m0, S0, layout, data)`` with a GP fitted on ``N`` random
    transitions of the pendulum."""
    env = gym.make("pilco/PendulumODE-v0")
    spec = task_spec_of(env)
    D, U = env.observation_space.shape[0], env.action_space.shape[0]
    layout = StateLayout.default(D, U, spec.angle_dims)
    states, actions, next_states = random_trials(env, N, np.random.default_rng(seed))
    X = layout.model_point(states, actions)[:N]
    Y = (next_states - states)[:N]
    model = GPModel(n_restarts=0, seed=seed).fit(X, Y)
    cost_cls, cost_defaults = registry.resolve("cost", spec.cost)
    cost = cost_cls(**{**cost_defaults, **spec.cost_kwargs, "angle_dims": spec.angle_dims})
    policy = RBFPolicy(len(layout.policy_inputs), U, env.action_space.high, n_basis=20)
    pool_rng = np.random.default_rng(seed)             # the agent's centre pool
    mean, std = states.mean(axis=0), states.std(axis=0) + 1e-3
    pool = mean + 2 * std * pool_rng.standard_normal((1000, D))
    for a in layout.angle_dims:
        pool[:, a] = pool_rng.uniform(-np.pi, np.pi, 1000)
    policy.initialize(np.random.default_rng(seed), centres=layout.policy_point(pool))
    data = (X, Y, model.lengthscales, model.signal_variance, model.noise_variance)
    return model, policy, cost, spec.start_mean, spec.start_cov, layout, data


def median_time(fn, repeats):
    fn()                                                                  # warm-up
    ts = []
    for _ in range(repeats):
        t0 = time.process_time()
        fn()
        ts.append(time.process_time() - t0)
    return float(np.median(ts))


def count_nodes(fn):
    """Autograd graph nodes created by one call of ``fn`` (nested traces included)."""
    count = [0]
    original = autograd.core.VJPNode.__init__

    def counting(self, *args, **kwargs):
        count[0] += 1
        original(self, *args, **kwargs)

    autograd.core.VJPNode.__init__ = counting
    try:
        fn()
    finally:
        autograd.core.VJPNode.__init__ = original
    return count[0]


def bench_size(N, args):
    model, policy, cost, m0, S0, layout, data = pendulum_setting(N)
    H = args.horizon
    p = policy.get_params()
    variants = {
        "fast": lambda x: expected_return(x, model, policy, cost, m0, S0, H, layout),
        "autograd": lambda x: expected_return_reference(x, model, policy, cost, m0, S0, H, layout),
        "naive": lambda x: naive_expected_return(x, data, policy, cost, m0, S0, H, layout),
    }
    vgs = {k: autograd.value_and_grad(f) for k, f in variants.items()}
    J_ref, g_ref = vgs["naive"](p)
    for name, vg in vgs.items():
        J, g = vg(p)
        assert abs(J - J_ref) <= 1e-8 * abs(J_ref), (name, J, J_ref)
        assert np.linalg.norm(g - g_ref) <= 1e-6 * np.linalg.norm(g_ref), name
    times = {}
    for name, f in variants.items():
        reps = args.naive_repeats if name == "naive" else args.repeats
        times[name] = (median_time(lambda f=f: f(p), reps),
                       median_time(lambda vg=vgs[name]: vg(p), reps),
                       count_nodes(lambda vg=vgs[name]: vg(p)))
    base = times["naive"]
    for name, (tv, tg, nodes) in times.items():
        print(f"{N:>4} {name:>9} {tv:9.3f} {tg:10.3f} {base[0] / tv:11.1f}x {base[1] / tg:10.1f}x "
              f"{nodes:8d}")
    traj = rollout(model, policy, cost, m0, S0, H, layout)
    assert traj.value == variants["fast"](p), "the reported trajectory is not the objective"
    t_roll = median_time(lambda: rollout(model, policy, cost, m0, S0, H, layout), args.repeats)
    print(f"{N:>4}  J = {J_ref:.6f}; GP jitter escalations {model.fit_info['jitter_escalations']}; "
          f"rollout (trajectory + checks) {t_roll:.3f} s, its summed cost {traj.value:.6f}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--naive-repeats", type=int, default=3)
    parser.add_argument("--horizon", type=int, default=40)
    parser.add_argument("--sizes", type=int, nargs="+", default=[300, 400])
    args = parser.parse_args()
    print(f"pendulum, RBF policy (20 bases), horizon {args.horizon}; median process_time (s) over "
          f"{args.repeats} repeats ({args.naive_repeats} for naive); BLAS threads 1")
    print(f"{'N':>4} {'variant':>9} {'value':>9} {'value+grad':>10} {'value ratio':>12} "
          f"{'grad ratio':>11} {'nodes':>8}")
    with threadpool_limits(limits=1, user_api="blas"):
        for N in args.sizes:
            bench_size(N, args)


if __name__ == "__main__":
    main()
