"""benchmarks/trace_nan_backoffs.py: its classification of non-finite objective evaluations and
its summary (the committed trace's summary is recomputed from its records)."""
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import trace_nan_backoffs as tnb  # noqa: E402

from pilco_agent.harness.experiment import read_records  # noqa: E402
from pilco_agent.policies.rbf import RBFPolicy  # noqa: E402

TRACE = ROOT / "benchmarks" / "results" / "nan_backoffs_s17"


@pytest.mark.parametrize("text, kind", [
    ("finite", "finite"),
    ("CovarianceError: the GPModel rollout broke down at step 3 (Eigenvalues did not "
     "converge); it started from ...", "CovarianceError (Eigenvalues did not converge)"),
    ("CovarianceError: predicted state at step 4 is not finite", "CovarianceError (not finite)"),
    ("CovarianceError: the state covariance at step 2 is not PSD", "CovarianceError (not PSD)"),
])
def test_forward_diagnoses_are_counted_without_their_step(text, kind):
    assert tnb.forward_kind(text) == kind


def test_the_block_of_a_flat_parameter_follows_the_policy_layout():
    policy = RBFPolicy(input_dim=3, action_dim=2, u_max=[1.0, 1.0], n_basis=4)
    blocks = [tnb.rbf_block(policy, i) for i in range(policy.n_params)]
    assert blocks == ["Z"] * 12 + ["y"] * 8 + ["log_ell"] * 6


def _run(seed, events, counted, dynamics="gp"):
    return {"env": "pilco/PendulumODE-v0", "dynamics": dynamics, "seed": seed,
            "nan_backoffs": counted, "events": events}


def _event(forward, clipped, step=100.0, x_max=50.0, block="y", ell=20.0):
    return {"iteration": 1, "kind": "LinAlgError", "step_max": step, "x_max": x_max,
            "x_max_block": block, "log_ell_max": ell, "forward": forward,
            "forward_log_ell_clipped": clipped}


def test_summary_counts_events_runs_and_the_clipped_forward_pass():
    broke = "CovarianceError: the GPModel rollout broke down at step 1 (Eigenvalues did not x)"
    runs = [_run(0, [], 0),
            _run(1, [_event(broke, "finite", step=10.0), _event(broke, broke, step=30.0)], 2),
            _run(2, [_event("finite", "finite", block="Z")], 1)]
    text = tnb.summarise(runs)
    assert "3 runs (seeds 0,1,2), 3 non-finite evaluations in 2 runs, 3 back-offs" in text
    assert "'CovarianceError (Eigenvalues did not x)': 2, 'finite': 1" in text
    assert "log length-scales clipped: {'finite': 2, 'CovarianceError" in text
    assert "median 30, min 10" in text and "{'y': 2, 'Z': 1}" in text


def test_committed_trace_summary_is_recomputed_from_its_records():
    runs = [r for path in sorted(TRACE.glob("*.jsonl.gz")) for r in read_records(path)]
    assert runs
    # every back-off a search counted is one of the traced events, and the other way round
    assert all(len(r["events"]) == r["nan_backoffs"] for r in runs)
    committed = (TRACE / "summary.txt").read_text()
    body = "\n".join(line for line in committed.splitlines() if not line.startswith("#"))
    assert body.strip() == tnb.summarise(runs).strip()
    # the finding the README states: every event's point is finite once its log
    # length-scales are clipped to +-log(1e3)
    events = [e for r in runs for e in r["events"]]
    assert len(events) == 32 and all(e["forward_log_ell_clipped"] == "finite" for e in events)
