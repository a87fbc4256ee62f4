"""Paired comparison of two revisions of the PILCO defaults on the same seeds (an ablation).

Reads the ``reproduce`` records of two sweeps of one PILCO agent (e.g. the held-out GP runs of
revision 1, before the guided search, and of revision 2, with it), pairs them by seed and
prints per seed: the final evaluation's mean J and success rate, the interaction (learned from)
before the first successful evaluation, and the wall clock; then, over the paired seeds, the
mean of each and the mean paired difference of J with a 95% percentile bootstrap interval over
seeds (:func:`pilco_agent.harness.metrics.bootstrap_ci`, the reports' intervals).

    python benchmarks/compare_revisions.py A/results.jsonl B/results.jsonl --agent gp \
        --names "revision 1" "revision 2"
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from pilco_agent.harness.experiment import read_records
from pilco_agent.harness.metrics import bootstrap_ci, first_success


def summary(record) -> dict:
    """Final J, final success rate, seconds learned from before the first successful
    evaluation (``None``: never), wall clock of a ``reproduce`` record."""
    ev = record["evaluations"]
    first = first_success(ev)
    return {"J": float(ev[-1]["J_mean"]), "success": float(ev[-1]["success_rate"]),
            "first": None if first is None else first["interaction_seconds"],
            "wall": float(record["wall_seconds"]),
            "revision": record.get("pilco_revision", 1)}


def by_seed(path, agent) -> dict:
    return {r["seed"]: summary(r) for r in read_records(path)
            if r["agent"] == agent and not r.get("error")}


def compare(a: dict, b: dict, names) -> str:
    seeds = sorted(set(a) & set(b))
    if not seeds:
        return "no seed is in both record sets"
    fmt = lambda v: "never" if v is None else f"{v:.0f} s"   # noqa: E731
    lines = [f"| seed | J {names[0]} | J {names[1]} | success {names[0]} / {names[1]} | "
             f"first success {names[0]} / {names[1]} | wall {names[0]} / {names[1]} |",
             "|---|---|---|---|---|---|"]
    for s in seeds:
        x, y = a[s], b[s]
        lines.append(f"| {s} | {x['J']:.2f} | {y['J']:.2f} | {x['success']:.1f} / "
                     f"{y['success']:.1f} | {fmt(x['first'])} / {fmt(y['first'])} | "
                     f"{x['wall']:.0f} / {y['wall']:.0f} s |")
    d = [b[s]["J"] - a[s]["J"] for s in seeds]
    mean = float(np.mean(d))
    lo, hi = bootstrap_ci((np.asarray(d),), np.mean, vectorized=False)
    ja, jb = [a[s]["J"] for s in seeds], [b[s]["J"] for s in seeds]
    lines += ["", f"{len(seeds)} paired seeds ({seeds[0]}-{seeds[-1]}): mean final J "
              f"{np.mean(ja):.2f} ({names[0]}) and {np.mean(jb):.2f} ({names[1]}); paired "
              f"difference {names[1]} minus {names[0]} {mean:+.2f} [95% CI {lo:+.2f}, "
              f"{hi:+.2f}]; {names[1]} lower on {sum(v < 0 for v in d)} of {len(d)} seeds",
              f"median final J {np.median(ja):.2f} and {np.median(jb):.2f}; final success rate "
              f"mean {np.mean([a[s]['success'] for s in seeds]):.2f} and "
              f"{np.mean([b[s]['success'] for s in seeds]):.2f}; median wall clock "
              f"{np.median([a[s]['wall'] for s in seeds]):.0f} s and "
              f"{np.median([b[s]['wall'] for s in seeds]):.0f} s"]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("a")
    p.add_argument("b")
    p.add_argument("--agent", default="gp")
    p.add_argument("--names", nargs=2, default=("A", "B"))
    args = p.parse_args(argv)
    print(compare(by_seed(args.a, args.agent), by_seed(args.b, args.agent), args.names))
    return 0


if __name__ == "__main__":
    sys.exit(main())
