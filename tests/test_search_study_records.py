"""The committed policy-search studies of session 19 (benchmarks/results/final_policy_s19/,
benchmarks/results/cartpole_plateau_s19/): their summaries recompute from the raw records, and
the readings the README and the issue notes give of them hold."""
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import diagnose_plateau  # noqa: E402
import study_final_policy  # noqa: E402

from pilco_agent.harness.experiment import read_records  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"


def body(path) -> str:
    """A summary file without its ``#`` lines."""
    return "\n".join(x for x in path.read_text().splitlines() if not x.startswith("#"))


def test_final_policy_summary_recomputes_and_no_search_improves_it():
    folder = RESULTS / "final_policy_s19"
    records = read_records(folder / "final_policy.jsonl.gz")
    rich = read_records(folder / "rich_model.jsonl.gz")
    assert len(records) >= 5 and len({r["seed"] for r in records}) == len(records)
    text = body(folder / "summary.txt")
    assert study_final_policy.summarise(records) in text
    assert study_final_policy.summarise(rich) in text
    for r in records:
        s = r["searches"]
        # the agent's next search ends where the agent ended: a local optimum
        assert abs(s["warm"]["true_J"] - r["final_true_J"]) < 0.2, r["seed"]
        # planning over the episode's 40 steps never makes it worse
        assert s["warm-h40"]["true_J"] < r["final_true_J"] + 0.2, r["seed"]
        # no fresh search finds a policy better than the final one by more than noise
        fresh = [v for k, v in s.items() if k.startswith("fresh")]
        assert min(v["true_J"] for v in fresh) > r["final_true_J"] - 0.5, r["seed"]
    # a far better model (400 extra true transitions) leaves the policy where it is
    assert {r["seed"] for r in rich} <= {r["seed"] for r in records}
    for r in rich:
        assert abs(r["searches"]["warm-rich"]["true_J"] - r["final_true_J"]) < 0.2


def test_cartpole_plateau_summary_recomputes_and_reads_as_reported():
    folder = RESULTS / "cartpole_plateau_s19"
    diag = read_records(folder / "diagnose_plateau.jsonl.gz")
    searches = read_records(folder / "searches_at_iteration3.jsonl.gz")
    text = body(folder / "summary.txt")
    assert diagnose_plateau.table(diag[0]) in text
    assert study_final_policy.summarise(searches) in text
    rows = diag[0]["rows"]
    assert diag[0]["solved"] and rows[-1]["success"] and len(rows) == 9
    # on the plateau (iterations 1-4) the models rate the policy that later succeeded worse
    # than their own: the data did not hold the swing-up yet
    for r in rows[:4]:
        assert r["final_policy_planned_J"] > r["own_planned_J"] + 1.5
    # at iterations 7-8 the model rated it better by more than 2: the search missed it
    for r in rows[6:8]:
        assert r["final_policy_planned_J"] < r["own_planned_J"] - 2.0
    # at the plateau no fresh search finds a planned J below the warm one's by more than 1
    s = searches[0]["searches"]
    fresh = [v["planned_J"] for k, v in s.items() if k.startswith("fresh")]
    assert len(fresh) == 6 and min(fresh) > s["warm"]["planned_J"] - 1.0
