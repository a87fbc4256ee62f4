"""benchmarks/results/cp_crashed_seeds_s16/: the four convolution-process seeds that ended on the
PSD check in the reproduction's records ran their 10 iterations without an error when rerun;
the report's table is the records'."""
from pathlib import Path

from pilco_agent.harness.experiment import read_records

ROOT = Path(__file__).resolve().parents[1]
FOLDER = ROOT / "benchmarks" / "results" / "cp_crashed_seeds_s16"


def test_the_old_runs_crashed_and_the_reruns_did_not():
    old = {r["seed"]: r for r in read_records(ROOT / "docs" / "reproduction" / "results.jsonl.gz")
           if r["agent"] == "cp" and r["error"]}
    new = {r["seed"]: r for r in read_records(FOLDER / "results.jsonl.gz")}
    assert sorted(old) == sorted(new) == [3, 6, 9, 11]
    assert all(old[s]["error"].startswith("CovarianceError") for s in old)
    assert all(new[s]["error"] is None and len(new[s]["history"]) == 10 for s in new)


def test_report_table_is_theread_records():
    report = (FOLDER / "README.md").read_text()
    for r in read_records(FOLDER / "results.jsonl.gz"):
        ev, hist = r["evaluations"][-1], r["history"]
        row = (f"| 10 | none | {ev['success_rate']:.1f} | {ev['J_mean']:.1f} | "
               f"{hist[0]['predicted_return']:.1f} -> {hist[-1]['predicted_return']:.1f} |")
        (line,) = [x for x in report.splitlines() if x.startswith(f"| {r['seed']} | Cov")]
        assert line.endswith(row), (line, row)
