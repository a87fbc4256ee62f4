"""Figures the README's Status quotes that no other test recomputes: the revision-1 ablations of
the restart heuristic and the L-BFGS budget, the cart-pole's tuning seeds, and the medians of
the log-det maps (figures 4.6-4.11) of the tuning-seed reproduction."""
import sys
from pathlib import Path

import numpy as np

from pilco_agent.harness.experiment import read_records

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
sys.path.insert(0, str(ROOT / "benchmarks"))

import summarise_agent_seeds as sas  # noqa: E402


def _solved(path):
    """``{agent_kwargs as a sorted tuple: (solved, runs)}`` of a bench_agent_seeds record file."""
    out = {}
    for r in read_records(path):
        key = tuple(sorted(r["agent_kwargs"].items()))
        solved, runs = out.get(key, (0, 0))
        out[key] = (solved + bool(r["success"]), runs + 1)
    return out


def test_revision_1_ablations_of_the_restarts_and_the_budget():
    restarts = _solved(RESULTS / "ablation_restarts.jsonl.gz")
    assert restarts == {(): (6, 6), (("opt_restarts", 0),): (3, 5)}
    assert _solved(RESULTS / "ablation_budget50.jsonl.gz") == {(("opt_max_iter", 50),): (5, 6)}


def test_cartpole_tuning_seeds(capsys):
    path = RESULTS / "cartpole_centres_tuning.jsonl.gz"
    assert sas.main([str(path), "--censor-before", "60"]) == 0
    out = capsys.readouterr().out
    assert "seeds 0-7" in out and "solved 8/8" in out and "Kaplan-Meier median 16.0 s" in out


def test_logdet_medians_of_the_reproduction():
    """Median over the 25 x 25 grid at u = 0 after P = 10, of the run that keeps its grids."""
    medians = {}
    for r in read_records(ROOT / "docs" / "reproduction" / "results.jsonl.gz"):
        d = r.get("diagnostics") or {}
        if "true_u0" in d:
            medians[r["agent"]] = round(float(np.median(d["snapshots"]["10"]["log_det"]["0.0"])),
                                        1)
    assert medians == {"gp": -28.4, "pbp-full": -22.5, "pbp-diagonal": -21.9, "cp": -31.5}
