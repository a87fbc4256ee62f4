"""benchmarks/bench_reliability_sweep.py: a sweep resumes from its records (same settings
only), survives a record cut off by a kill, refuses a second sweep on its file, and prints the
summary of committed records."""
import gzip
import json
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_reliability_sweep as sweep  # noqa: E402

SETTINGS = {"iterations": 3, "horizon": 20, "opt_max_iter": 20, "n_basis": 10,
            "dynamics_kwargs": {"epochs": 50}}


def _rec(seed, dynamics="pbp-full", crash=None, nan=False, settings=SETTINGS):
    return {"seed": seed, "env": "pilco/PendulumODE-v0", "dynamics": dynamics, "crash": crash,
            "nan": nan, "checkpoint_ok": crash is None, "iterations_done": 3, "jitter_final": 0,
            "jitter_during_fit": 0, "jitter_warnings_logged": 0, "nan_backoffs": 1,
            "successes": [False] * 3, "wall_clock_s": 10.0 + seed, "settings": settings}


def test_pending_skips_only_runs_with_the_same_settings():
    jobs = [("pilco/PendulumODE-v0", "pbp-full", {"epochs": 50}, s) for s in range(3)]
    other = dict(SETTINGS, iterations=10)
    records = [_rec(0), _rec(1, settings=other), _rec(2, dynamics="gp")]
    todo = sweep.pending(jobs, lambda kw: dict(SETTINGS, dynamics_kwargs=kw), records)
    assert [j[3] for j in todo] == [1, 2]


def test_the_sweep_reads_its_records_with_the_harness_reader(tmp_path, caplog):
    """A record cut off by a kill is run again (read_records' own tests: tests/test_harness)."""
    out = tmp_path / "r.jsonl"
    out.write_text(json.dumps(_rec(0)) + "\n" + json.dumps(_rec(1))[:40])
    assert [r["seed"] for r in sweep.load_records([out, tmp_path / "missing.jsonl"])] == [0]
    assert "cut off" in caplog.text


def test_summarise_counts_errors_and_nan_per_model(tmp_path, capsys):
    path = tmp_path / "r.jsonl.gz"
    recs = [_rec(0), _rec(1, crash="CovarianceError: not PSD"), _rec(2, nan=True),
            _rec(0, dynamics="gp")]
    with gzip.open(path, "wt") as fh:
        fh.write("".join(json.dumps(r) + "\n" for r in recs))
    assert sweep.main(["--summarise", str(path)]) == 0
    out = capsys.readouterr().out
    assert ("pilco/PendulumODE-v0 pbp-full: 3 runs (seeds 0-2), ended by an error 1, NaN 1, "
            "median run 11.0 s") in out
    assert "pilco/PendulumODE-v0 gp: 1 runs (seeds 0-0), ended by an error 0, NaN 0" in out
    assert "crashes: 1 {'CovarianceError': 1}" in out
    assert "optimiser NaN back-offs: 4 in total, in 4/4 runs" in out


def test_summarise_says_how_many_fits_were_sparse(tmp_path, capsys):
    path = tmp_path / "r.jsonl"
    path.write_text("".join(json.dumps(dict(_rec(s, dynamics="sparse-gp"), sparse_fits=s)) + "\n"
                            for s in range(3)))
    sweep.main(["--summarise", str(path)])
    assert "median run 11.0 s, sparse fits 3 of 9" in capsys.readouterr().out


def test_summarise_refuses_a_missing_file(tmp_path, capsys):
    with pytest.raises(SystemExit):
        sweep.main(["--summarise", str(tmp_path / "none.jsonl")])
    assert "no such records file" in capsys.readouterr().err


def test_a_second_sweep_on_the_same_file_is_refused(tmp_path):
    out = tmp_path / "r.jsonl"
    (tmp_path / "r.jsonl.lock").write_text(f"{os.getpid()}\n")   # a live sweep holds it
    with pytest.raises(RuntimeError, match="another sweep"):
        sweep.main(["--seeds", "1", "--out", str(out)])
    assert not out.exists()


def test_a_finished_sweep_reruns_nothing(tmp_path, capsys):
    out = tmp_path / "r.jsonl"
    settings = {"iterations": 3, "horizon": 20, "opt_max_iter": 20, "n_basis": 10,
                "dynamics_kwargs": sweep.MODEL_KWARGS["gp"]}
    out.write_text("".join(json.dumps(_rec(s, dynamics="gp", settings=settings)) + "\n"
                           for s in range(2)))
    assert sweep.main(["--seeds", "2", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "2 of 2 runs already in" in printed
    assert "pilco/PendulumODE-v0 gp: 2 runs (seeds 0-1), ended by an error 0" in printed
    assert len(out.read_text().splitlines()) == 2
    assert not (tmp_path / "r.jsonl.lock").exists()


@pytest.mark.slow
def test_one_real_run_is_recorded_with_its_settings_and_not_rerun(tmp_path, capsys):
    out = tmp_path / "r.jsonl"
    argv = ["--seeds", "1", "--iterations", "1", "--horizon", "5", "--opt-max-iter", "2",
            "--n-basis", "3", "--out", str(out)]
    assert sweep.main(argv) == 0
    (r,) = sweep.load_records([out])
    assert r["crash"] is None and not r["nan"] and r["checkpoint_ok"] is True
    assert r["settings"]["iterations"] == 1 and r["iterations_done"] == 1
    assert sweep.main(argv) == 0
    assert "1 of 1 runs already in" in capsys.readouterr().out
    assert len(sweep.load_records([out])) == 1


RECORDS = ROOT / "benchmarks" / "results" / "reliability_s16"
SYSTEMS = ROOT / "benchmarks" / "results" / "reliability_s17"


@pytest.mark.parametrize("folder", [RECORDS, RECORDS / "before_trig_fix", SYSTEMS,
                                    SYSTEMS / "after_divergence_fix"],
                         ids=["final", "before_trig_fix", "systems_s17", "systems_s17_rerun"])
def test_committed_summary_is_recomputed_from_the_committed_records(folder, capsys):
    """summary.txt of each record folder (the README's reliability figures) is the --summarise
    output of the record files next to it."""
    files = sorted(str(f) for f in folder.glob("*.jsonl.gz"))
    assert files, "no committed reliability records"
    assert sweep.main(["--summarise", *files]) == 0
    printed = capsys.readouterr().out
    committed = (folder / "summary.txt").read_text()
    body = "".join(line for line in committed.splitlines(keepends=True)
                   if not line.startswith("#"))
    assert printed == body


def test_no_committed_run_at_the_final_code_ended_on_an_error_or_nan():
    records = sweep.load_records(sorted(RECORDS.glob("*.jsonl.gz")))
    assert len(records) >= 500
    assert not any(r["crash"] or r["nan"] for r in records)
    assert all(r["checkpoint_ok"] for r in records)


def test_on_the_other_systems_one_run_ended_on_a_diverging_model_and_its_rerun_did_not():
    """Of the 400 runs on the four systems one ended on an error. At 8bec6d9 PBP-full double
    pendulum seed 14 ended at iteration 3: its network's
    prediction diverged (state variance 2e23) for every policy the search tried, and the
    agent's own rollout of the kept policy raised. Rerun after the agent learned to go on
    (it warns, keeps the policy, runs the trial): no error, the divergence recorded."""
    records = sweep.load_records(sorted(SYSTEMS.glob("*.jsonl.gz")))
    # 4 systems x 5 models x 20 seeds, each run once
    assert len({sweep.record_key(r) for r in records}) == len(records) == 400
    assert {r["env"].split("/")[1] for r in records} == {
        "CartPoleSwingUp-v0", "DoublePendulumSwingUp-v0", "PendubotSwingUp-v0",
        "CartDoublePendulumSwingUp-v0"}
    assert not any(r["nan"] for r in records)
    crashed = [(r["env"], r["dynamics"], r["seed"]) for r in records if r["crash"]]
    assert crashed == [("pilco/DoublePendulumSwingUp-v0", "pbp-full", 14)]
    assert all(r["checkpoint_ok"] for r in records if not r["crash"])
    (rerun,) = sweep.load_records(sorted((SYSTEMS / "after_divergence_fix").glob("*.gz")))
    assert (rerun["env"], rerun["dynamics"], rerun["seed"]) == crashed[0]
    assert rerun["crash"] is None and not rerun["nan"] and rerun["checkpoint_ok"]
    assert rerun["iterations_done"] == 3 and rerun["model_diverged"] >= 1


def test_before_the_fix_two_pbp_runs_ended_on_the_trig_overflow():
    records = sweep.load_records(sorted((RECORDS / "before_trig_fix").glob("*.jsonl.gz")))
    crashed = [(r["dynamics"], r["seed"]) for r in records if r["crash"]]
    assert crashed == [("pbp-full", 17), ("pbp-full", 21)]
    assert all("Eigenvalues did not converge" in r["crash"] for r in records if r["crash"])
