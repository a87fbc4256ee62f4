"""Model-free agents on Gymnasium's MuJoCo ``InvertedPendulum-v5``: the other side of
``bench_inverted_pendulum.py``'s measurement (issue 17's comparison on this env).

Per (agent, seed): train the SB3 / sb3-contrib agent and, at each point of a fixed grid of
interaction (:data:`GRID`, environment steps), evaluate its deterministic policy on the same
10 seeded episodes that ``bench_inverted_pendulum.py`` evaluates PILCO's seed on (evaluation
seeds ``1_000_000 + 1000 * seed + episode``, never used in training). The event is the first
grid point with mean return >= ``--threshold`` (950, the PILCO acceptance's bar); a run stops
there, or at ``--budget`` steps (then it is censored at the budget). One JSON line per run.

Settings (:data:`SETTINGS`): the algorithms' own constructor defaults, which are the SAC /
TD3 papers' MuJoCo settings (no rl-baselines3-zoo entry exists for the MuJoCo
``InvertedPendulum``: its ``InvertedPendulumBulletEnv`` entries are for another simulator),
with ``learning_starts=100`` for every agent (TD3 and CrossQ's own defaults; SAC's too) so that
no agent spends its first 300 steps purely random; TD3's Gaussian action noise std 0.1 of
the action range's half-width (0.3 N for the +-3 action), as the zoo uses for MuJoCo;
``sac-hur`` is SAC with 20 gradient steps per env step (the update ratio of DroQ/REDQ).
Nothing was tuned on the seeds reported.

    python benchmarks/bench_inverted_pendulum_sb3.py --agents sac,td3 --seeds 10 \\
        --out benchmarks/results/inverted_pendulum_sb3.jsonl
    python benchmarks/bench_inverted_pendulum_sb3.py --summarise \\
        benchmarks/results/inverted_pendulum_sb3.jsonl \\
        --pilco benchmarks/results/inverted_pendulum_s14.txt --plot ip.png   # no training

Rerunning with the same ``--out`` skips the (agent, seed) pairs already recorded.
"""
from __future__ import annotations

import argparse
import gzip
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_inverted_pendulum import ENV_ID, evaluate, make_env  # noqa: E402

from pilco_agent.cli import seeds_from_tokens  # noqa: E402
from pilco_agent.harness.experiment import read_records  # noqa: E402

#: environment steps at which every agent is evaluated
GRID = (100, 200, 300, 400, 500, 750, 1000, 1250, 1500, 2000, 2500, 3000, 4000, 5000,
        6000, 8000, 10000, 12500, 15000, 20000)
#: constructor settings per agent kind (see the module docstring)
SETTINGS = {
    "sac": {"learning_starts": 100},
    "td3": {"learning_starts": 100, "noise_std": 0.3},
    "tqc": {"learning_starts": 100},
    "crossq": {"learning_starts": 100},
    "sac-hur": {"learning_starts": 100, "train_freq": 1, "gradient_steps": 20},
}


def build(kind: str, env, seed: int):
    """A fresh agent of ``kind`` on ``env`` with :data:`SETTINGS` (CPU, single-threaded); the
    class is the harness's for that kind (``sac-hur`` is a SAC)."""
    import torch

    from pilco_agent.harness.agents import sb3_class
    torch.set_num_threads(1)
    settings = dict(SETTINGS[kind])
    std = settings.pop("noise_std", None)
    if std is not None:
        from stable_baselines3.common.noise import NormalActionNoise
        n = env.action_space.shape[0]
        settings["action_noise"] = NormalActionNoise(np.zeros(n), std * np.ones(n))
    return sb3_class(kind)("MlpPolicy", env, seed=seed, device="cpu", verbose=0, **settings)


def run(kind: str, seed: int, budget: int, episodes: int, threshold: float) -> dict:
    """Train ``kind`` on seed ``seed`` until the first grid point at or above ``threshold``
    (or ``budget`` steps); the evaluation record of every grid point visited."""
    t0 = time.perf_counter()
    agent = build(kind, make_env(), seed)
    curve = []
    event = None
    for steps in [g for g in GRID if g <= budget]:
        agent.learn(total_timesteps=steps - agent.num_timesteps, reset_num_timesteps=False)
        returns = evaluate(agent, seed, episodes)
        curve.append({"env_steps": int(agent.num_timesteps), "mean_return": float(returns.mean()),
                      "min_return": float(returns.min()),
                      "seconds": time.perf_counter() - t0})
        if returns.mean() >= threshold:
            event = int(agent.num_timesteps)
            break
    return {"env": ENV_ID, "agent": kind, "seed": seed, "budget": budget,
            "threshold": threshold, "episodes": episodes, "settings": SETTINGS[kind],
            "steps_to_threshold": event, "curve": curve,
            "seconds": time.perf_counter() - t0}


def _open(path: Path, mode: str):
    return gzip.open(path, mode + "t") if path.suffix == ".gz" else open(path, mode)


def load(path: Path) -> list[dict]:
    return read_records(path)


def load_pilco(path: Path, threshold: float = 950.0) -> list[dict]:
    """PILCO's seeds from a ``bench_inverted_pendulum.py`` output file, as records of this
    script: the event at the seed's ``env_steps`` (all its interaction; PILCO is evaluated
    once, at the end) when its mean return reached ``threshold``, else censored there."""
    records = []
    for line in Path(path).read_text().splitlines():
        parts = line.split()
        if len(parts) < 7 or not parts[0].isdigit():
            continue
        seed, steps, mean_return, learn_s = int(parts[0]), int(parts[1]), float(parts[3]), \
            float(parts[5])
        records.append({"agent": "pilco-gp", "seed": seed, "budget": steps,
                        "steps_to_threshold": steps if mean_return >= threshold else None,
                        "seconds": learn_s,
                        "curve": [{"env_steps": steps, "mean_return": mean_return}]})
    if not records:
        raise ValueError(f"{path}: no seed lines of bench_inverted_pendulum.py")
    return records


def _times_events(rs: list[dict]):
    """``(steps [n], reached [n])``: the event's steps, or a censored run's last evaluated
    steps (the largest grid point within its budget: the follow-up that was observed)."""
    times = np.array([r["steps_to_threshold"] or r["curve"][-1]["env_steps"] for r in rs],
                     dtype=float)
    events = np.array([r["steps_to_threshold"] is not None for r in rs])
    return times, events


def summarise(records: list[dict]) -> str:
    """One line per agent: runs, runs reaching the bar, the Kaplan-Meier median of the steps to
    the bar (runs that never reach it censored at their budget) with its 95% bootstrap
    interval, the range of the steps of the runs that reached it, the median wall clock;
    with a ``pilco-gp`` agent among the records, each agent's KM median over PILCO's."""
    from pilco_agent.harness.metrics import km_median_ci, km_quantiles

    def cell(v):
        return "never" if v is None or not np.isfinite(v) else f"{v:.0f}"
    medians = {}
    lines = ["agent     runs  reached  KM median steps [95% CI]  steps of reached runs  "
             "median wall clock s"]
    for kind in sorted({r["agent"] for r in records}):
        rs = [r for r in records if r["agent"] == kind]
        times, events = _times_events(rs)
        med = medians[kind] = km_quantiles(times, events)["median"]
        lo, hi = km_median_ci(times, events)
        reached = times[events]
        rng = f"{reached.min():.0f}..{reached.max():.0f}" if events.any() else "-"
        ci = f"{cell(med)} [{cell(lo)}, {cell(hi)}]"
        lines.append(f"{kind:8s}  {len(rs):4d}  {events.sum():7d}  {ci:>24s}  {rng:>21s}  "
                     f"{np.median([r['seconds'] for r in rs]):19.0f}")
    if medians.get("pilco-gp"):
        ref = medians["pilco-gp"]
        ratios = ", ".join(f"{k} " + ("never" if m is None else f"{m / ref:.1f}x")
                           for k, m in medians.items() if k != "pilco-gp")
        lines.append(f"KM median steps over PILCO's: {ratios}")
    return "\n".join(lines)


def plot(records: list[dict], path: Path, threshold: float = 950.0) -> None:
    """Fraction of an agent's seeds that have reached mean return ``threshold`` against the
    environment steps of interaction (Kaplan-Meier, ``1 - S(t)``; log-scaled steps), saved to
    ``path``."""
    from scipy import stats

    from pilco_agent.plots import pyplot
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for kind in sorted({r["agent"] for r in records}):
        times, events = _times_events([r for r in records if r["agent"] == kind])
        label = f"{kind} ({events.sum()}/{len(times)})"
        if not events.any():
            ax.plot([GRID[0], times.max()], [0, 0], label=label)
            continue
        sf = stats.ecdf(stats.CensoredData(uncensored=times[events], right=times[~events])).sf
        x = np.concatenate([[GRID[0]], sf.quantiles, [times.max()]])
        y = 1.0 - np.concatenate([[1.0], sf.probabilities, [sf.probabilities[-1]]])
        ax.step(x, y, where="post", label=label)
    ax.set_xscale("log")
    ax.set_xlabel("environment steps of interaction (0.04 s each)")
    ax.set_ylabel(f"fraction of seeds at mean return >= {threshold:g}")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"{ENV_ID}: interaction until the policy balances")
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--agents", default="sac,td3,tqc,crossq",
                   help=f"comma-separated, from {sorted(SETTINGS)}")
    p.add_argument("--seeds", nargs="+", default=["10"],
                   help="N (seeds 0..N-1), a range (7-9) or a list of seeds (0 3 4 or 0,3,4)")
    p.add_argument("--budget", type=int, default=10_000, help="environment steps per run")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--threshold", type=float, default=950.0)
    p.add_argument("--out", type=Path, default=Path("inverted_pendulum_sb3.jsonl"))
    p.add_argument("--summarise", type=Path, nargs="+", default=None, metavar="RECORDS",
                   help="print the table of these records and exit")
    p.add_argument("--pilco", type=Path, default=None, metavar="TXT",
                   help="add PILCO's seeds from a bench_inverted_pendulum.py output file")
    p.add_argument("--plot", type=Path, default=None, metavar="PNG",
                   help="with --summarise: also save the fraction of seeds at the bar "
                        "against interaction")
    args = p.parse_args(argv)
    if args.summarise is not None:
        missing = [str(path) for path in args.summarise if not path.exists()]
        if missing:
            p.error(f"no such records file: {', '.join(missing)}")
        records = [r for path in args.summarise for r in load(path)]
        if args.pilco is not None:
            records += load_pilco(args.pilco, args.threshold)
        print(summarise(records))
        if args.plot is not None:
            plot(records, args.plot, args.threshold)
            print(f"saved {args.plot}")
        return 0
    kinds = [k.strip() for k in args.agents.split(",") if k.strip()]
    unknown = [k for k in kinds if k not in SETTINGS]
    if unknown:
        p.error(f"unknown agents {unknown}; choose from {sorted(SETTINGS)}")
    if args.budget < GRID[0]:
        p.error(f"--budget must be at least {GRID[0]} steps")
    try:
        seeds = seeds_from_tokens(args.seeds)
    except argparse.ArgumentTypeError as exc:
        p.error(str(exc))
    done = {(r["agent"], r["seed"]) for r in load(args.out)}
    for kind in kinds:
        for seed in seeds:
            if (kind, seed) in done:
                continue
            r = run(kind, seed, args.budget, args.episodes, args.threshold)
            with _open(args.out, "a") as f:
                f.write(json.dumps(r) + "\n")
            print(f"{kind:8s} seed {seed:3d}: steps to mean return >= {args.threshold:g}: "
                  f"{r['steps_to_threshold']}  ({r['seconds']:.0f} s; last "
                  f"{r['curve'][-1]['mean_return']:.1f} at {r['curve'][-1]['env_steps']})",
                  flush=True)
    print(summarise(load(args.out)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
