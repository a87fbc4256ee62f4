"""Censored statistics of a ``bench_agent_seeds.py`` record file (JSON lines, ``.gz`` or not).

Interaction before the first successful trial (the data its policy was learned from), with the
runs that never succeeded kept as right-censored at ``--censor-before`` seconds (the
interaction their last policy was learned from; e.g. the cart-pole: 1 random and 14 learning
trials of 4 s = 60 s): Kaplan-Meier median and quartiles
(:func:`pilco_agent.harness.metrics.km_quantiles`), a 95% bootstrap interval of the median
over seeds, and the success rate with its bootstrap interval. Then what the records say of the
runs that need a look: the planned J (the model's predicted return) per iteration of each run
that never succeeded, and the runs whose policy search backed off from a non-finite objective.
Also the same median counting the successful trial (``with its trial``), the median wall clock
per run, and (``--plot PATH``) the fraction of runs solved against interaction, one step per
first success (a run that never succeeded never steps).

    python benchmarks/summarise_agent_seeds.py benchmarks/results/cartpole_heldout_s12.jsonl.gz \
        --censor-before 60 [--plot cartpole.png]
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from pilco_agent.harness.experiment import read_records
from pilco_agent.harness.metrics import bootstrap_ci, km_median_ci, km_quantiles


def load(path: str) -> list[dict]:
    """The records of ``path`` (one JSON object per line), sorted by seed."""
    records = read_records(path)
    if not records:
        raise ValueError(f"{path}: no records")
    return sorted(records, key=lambda r: r["seed"])


def censored_before(records: list[dict], censor_before: float):
    """``(times [n], observed [n])``: each run's interaction before its first successful trial,
    or ``censor_before`` (not observed) for a run that never succeeded or ended on an error."""
    times, observed = [], []
    for r in records:
        ok = bool(r.get("success")) and r.get("interaction_s_before_success") is not None
        t = float(r["interaction_s_before_success"]) if ok else float(censor_before)
        if ok and t > censor_before:
            raise ValueError(f"seed {r['seed']}: success after {t} s, beyond --censor-before "
                             f"{censor_before} s")
        times.append(t)
        observed.append(ok)
    return np.array(times), np.array(observed)


def with_trial(records: list[dict], times, observed):
    """``times [n]`` with each solved run's successful trial added (its
    ``interaction_s_to_success``); the censored runs are unchanged."""
    return np.array([float(r["interaction_s_to_success"]) if ok else t
                     for r, t, ok in zip(records, times, observed, strict=True)])


def plot_solved(times, observed, budget: float, path: str, title: str) -> None:
    """Step curve of the fraction of runs solved against the interaction before their first
    successful trial, up to ``budget`` seconds (all runs share one censoring time, so this is
    one minus the Kaplan-Meier survival curve)."""
    from pilco_agent.plots import pyplot
    plt = pyplot()
    solved = np.sort(times[observed])
    n = len(times)
    x = np.concatenate([[0.0], solved, [budget]])
    y = np.concatenate([[0.0], np.arange(1, len(solved) + 1) / n, [len(solved) / n]])
    fig, ax = plt.subplots(figsize=(5.5, 3.2))
    ax.step(x, y, where="post")
    ax.set_xlim(0, budget)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("interaction before the first successful trial (s)")
    ax.set_ylabel(f"fraction of {n} runs solved")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("records", help="a bench_agent_seeds.py --out file (.jsonl or .jsonl.gz)")
    p.add_argument("--censor-before", type=float, required=True,
                   help="seconds of interaction a failed run's last policy was learned from")
    p.add_argument("--plot", default=None, help="save the fraction solved against interaction")
    a = p.parse_args(argv)
    records = load(a.records)
    t, ev = censored_before(records, a.censor_before)
    km = km_quantiles(t, ev)
    lo, hi = km_median_ci(t, ev)
    s_lo, s_hi = bootstrap_ci((ev.astype(float),), np.mean, vectorized=True)
    fmt = lambda v: "never" if v is None or not np.isfinite(v) else f"{v:.1f} s"  # noqa: E731
    print(f"{a.records}: {len(records)} runs, seeds {records[0]['seed']}-{records[-1]['seed']}")
    print(f"solved {int(ev.sum())}/{len(records)} (rate {ev.mean():.2f}, 95% bootstrap interval "
          f"{s_lo:.2f}-{s_hi:.2f}); errors {sum('error' in r for r in records)}")
    print(f"interaction before the first successful trial, failures censored at "
          f"{a.censor_before:g} s: Kaplan-Meier median {fmt(km['median'])} (95% bootstrap "
          f"interval {fmt(lo)} to {fmt(hi)}), quartiles {fmt(km['q25'])} to {fmt(km['q75'])}")
    km_with = km_quantiles(with_trial(records, t, ev), ev)
    print(f"with its trial: Kaplan-Meier median {fmt(km_with['median'])}, quartiles "
          f"{fmt(km_with['q25'])} to {fmt(km_with['q75'])}")
    walls = [r["wall_clock_s"] for r in records
             if np.isfinite(r.get("wall_clock_s", np.nan))]
    if walls:
        print(f"wall clock per run: median {np.median(walls) / 60:.1f} min, longest "
              f"{max(walls) / 60:.1f} min ({len(walls)} runs)")
    for r in records:
        if not r.get("success") and r.get("predicted_returns"):
            print(f"seed {r['seed']} never succeeded; planned J per iteration "
                  f"{np.round(r['predicted_returns'], 1).tolist()}")
    backoffs = {r["seed"]: r["nan_backoffs"] for r in records if r.get("nan_backoffs")}
    print(f"line-search back-offs from a non-finite objective (seed: count): {backoffs or 'none'}")
    if a.plot:
        plot_solved(t, ev, a.censor_before, a.plot,
                    f"{records[0].get('env', '')}: {int(ev.sum())}/{len(records)} solved")
        print(f"figure: {a.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
