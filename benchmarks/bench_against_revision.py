"""One value + gradient of the pendulum's expected return: the working tree against a git revision.

The revision's ``pilco_agent`` and ``envs`` are exported with ``git archive`` into a temporary
folder as one package ``pilco_base`` (names rewritten, its envs registered under
``pilcobase/...``), so both versions run in this process on the same data, policy parameters
and cost, alternately (interleaved rounds, the order flipped every round), on one BLAS thread.
Prints per ``N`` the process-time medians per horizon step, their ratio (base / new: above 1
means the working tree is faster), the median of the per-round ratios, and the largest relative
difference of ``J`` and its gradient between the two versions. The setting is
``benchmarks/bench_rollout.py``'s (random pendulum trials, GP with ``n_restarts=0``, RBF policy
with 20 bases, horizon ``--horizon``).

    python benchmarks/bench_against_revision.py bbf03d7 [--sizes 40 400] [--rounds 11]
"""
from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
import warnings

import autograd
import numpy as np
from threadpoolctl import threadpool_limits

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)


def export_revision(rev: str, folder: str) -> str:
    """``git archive`` of ``pilco_agent`` and ``envs`` at ``rev`` into ``folder/pilco_base``;
    returns the revision's short hash."""
    archive = subprocess.run(["git", "-C", ROOT, "archive", rev, "pilco_agent", "envs"],
                             check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", folder], input=archive, check=True)
    os.rename(os.path.join(folder, "pilco_agent"), os.path.join(folder, "pilco_base"))
    os.rename(os.path.join(folder, "envs"), os.path.join(folder, "pilco_base", "envs"))
    for dirpath, _, files in os.walk(os.path.join(folder, "pilco_base")):
        for name in files:
            if name.endswith(".py"):
                path = os.path.join(dirpath, name)
                with open(path) as fh:
                    text = fh.read()
                text = re.sub(r"\bpilco_agent\b", "pilco_base", text)
                text = text.replace('"pilco/', '"pilcobase/')
                with open(path, "w") as fh:
                    fh.write(text)
    return subprocess.run(["git", "-C", ROOT, "rev-parse", "--short", rev], check=True,
                          capture_output=True, text=True).stdout.strip()


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("revision", help="git revision to compare against, e.g. HEAD~3 or a hash")
    p.add_argument("--sizes", type=int, nargs="+", default=[40, 400])
    p.add_argument("--horizon", type=int, default=40)
    p.add_argument("--rounds", type=int, default=11)
    a = p.parse_args()
    warnings.filterwarnings("ignore")
    folder = tempfile.mkdtemp(prefix="pilco_base_")
    short = export_revision(a.revision, folder)
    sys.path.insert(0, folder)
    import pilco_base.rollout as base_rollout
    from bench_rollout import pendulum_setting
    from pilco_base.costs.saturating import SaturatingCost as BaseCost
    from pilco_base.models.gp import GPModel as BaseGP
    from pilco_base.policies import RBFPolicy as BasePolicy

    import pilco_agent.rollout as new_rollout
    print(f"base = {short} ({a.revision}), new = the working tree; load average "
          f"{os.getloadavg()}; process-time medians over {a.rounds} interleaved rounds")
    H = a.horizon
    with threadpool_limits(1, "blas"):
        for N in a.sizes:
            model, policy, cost, m0, S0, layout, data = pendulum_setting(N)
            _, _, ell, sf2, sn2 = data
            base_model = BaseGP.from_hyperparameters(model.X, model.Y, ell, sf2, sn2)
            base_policy = BasePolicy(policy.input_dim, policy.action_dim, policy.u_max,
                                     n_basis=policy.n_basis)
            x = policy.get_params()
            base_policy.set_params(x)
            base_cost = BaseCost(cost.target, cost.width, cost.weights, cost.angle_dims)
            base_layout = base_rollout.StateLayout.default(layout.state_dim, layout.action_dim,
                                                           layout.angle_dims)
            f_new = autograd.value_and_grad(new_rollout.expected_return)
            f_base = autograd.value_and_grad(base_rollout.expected_return)
            args_new = (x, model, policy, cost, m0, S0, H, layout)
            args_base = (x, base_model, base_policy, base_cost, m0, S0, H, base_layout)
            (Jn, gn), (Jb, gb) = f_new(*args_new), f_base(*args_base)
            rel = max(abs(Jn - Jb) / abs(Jb), np.max(np.abs(gn - gb)) / np.max(np.abs(gb)))
            t_new, t_base = [], []
            for r in range(a.rounds):
                pair = ((f_new, args_new, t_new), (f_base, args_base, t_base))
                for f, args, ts in (pair if r % 2 == 0 else pair[::-1]):
                    t0 = time.process_time()
                    f(*args)
                    ts.append(time.process_time() - t0)
            mb, mn = np.median(t_base), np.median(t_new)
            paired = np.median(np.array(t_base) / np.array(t_new))
            print(f"N={N:4d} H={H}: base {1e3 * mb / H:6.2f} ms/step  new {1e3 * mn / H:6.2f} "
                  f"ms/step  ratio {mb / mn:.3f}  (paired median ratio {paired:.3f})  "
                  f"max rel diff of J and gradient {rel:.1e}")


if __name__ == "__main__":
    main()
