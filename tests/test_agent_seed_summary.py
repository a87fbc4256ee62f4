"""benchmarks/summarise_agent_seeds.py: the README's censored cart-pole figures recomputed from
the committed records, and the censoring of failed runs."""
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import summarise_agent_seeds as sas  # noqa: E402

from pilco_agent.harness.metrics import km_quantiles  # noqa: E402

HELDOUT = ROOT / "benchmarks" / "results" / "cartpole_heldout_s12.jsonl.gz"


def test_heldout_cartpole_figures_recomputed(capsys):
    assert sas.main([str(HELDOUT), "--censor-before", "60"]) == 0
    out = capsys.readouterr().out
    assert "solved 18/20" in out
    assert "Kaplan-Meier median 28.0 s" in out
    assert "quartiles 16.0 s to 32.0 s" in out
    assert "95% bootstrap interval 20.0 s to 32.0 s" in out
    assert "rate 0.90, 95% bootstrap interval 0.75-1.00" in out
    assert "(seed: count): {25: 17, 37: 1, 38: 3, 39: 33}" in out
    assert "seed 27 never succeeded" in out and "seed 36 never succeeded" in out
    # the successful trial added: every solved run's 4 s trial, so the median moves by 4 s
    assert "with its trial: Kaplan-Meier median 32.0 s, quartiles 20.0 s to 36.0 s" in out
    assert "wall clock per run: median 8.8 min, longest 32.0 min (20 runs)" in out


def test_plot_of_the_fraction_solved_is_written(tmp_path, capsys):
    path = tmp_path / "solved.png"
    assert sas.main([str(HELDOUT), "--censor-before", "60", "--plot", str(path)]) == 0
    assert f"figure: {path}" in capsys.readouterr().out
    assert path.stat().st_size > 5000 and path.read_bytes()[:4] == b"\x89PNG"


def test_with_trial_leaves_the_censored_runs_alone():
    recs = [{"seed": 0, "success": True, "interaction_s_before_success": 8.0,
             "interaction_s_to_success": 12.0},
            {"seed": 1, "success": False, "interaction_s_before_success": None,
             "interaction_s_to_success": None}]
    t, ev = sas.censored_before(recs, 60.0)
    np.testing.assert_array_equal(sas.with_trial(recs, t, ev), [12.0, 60.0])


def test_failures_are_censored_not_dropped():
    recs = [{"seed": 0, "success": True, "interaction_s_before_success": 8.0},
            {"seed": 1, "success": False, "interaction_s_before_success": None},
            {"seed": 2, "success": False, "interaction_s_before_success": None},
            {"seed": 3, "error": "boom", "success": False}]
    t, ev = sas.censored_before(recs, 60.0)
    np.testing.assert_array_equal(t, [8.0, 60.0, 60.0, 60.0])
    np.testing.assert_array_equal(ev, [True, False, False, False])
    # three of four never succeeded: the median is never reached (dropping them would say 8 s)
    assert km_quantiles(t, ev)["median"] is None


def test_success_beyond_the_censoring_time_is_refused():
    recs = [{"seed": 0, "success": True, "interaction_s_before_success": 80.0}]
    with pytest.raises(ValueError, match="beyond --censor-before"):
        sas.censored_before(recs, 60.0)


def test_empty_record_file_is_refused(tmp_path):
    p = tmp_path / "empty.jsonl"
    p.write_text("")
    with pytest.raises(ValueError, match="no records"):
        sas.load(str(p))



#: (records, committed summary, censoring time): each summary's lines are what the script prints
#: from its records, run from the repository root (the README's reference-system table quotes
#: them)
STUDIES = [("double_pendulum_s23.jsonl.gz", "double_pendulum_s23.txt", 60),
           ("pendubot_s23.jsonl.gz", "pendubot_s23.txt", 120)]


@pytest.mark.parametrize("records, summary, censor", STUDIES)
def test_committed_study_summaries_are_recomputed(records, summary, censor, capsys,
                                                  monkeypatch):
    monkeypatch.chdir(ROOT)
    assert sas.main([f"benchmarks/results/{records}", "--censor-before", str(censor)]) == 0
    printed = capsys.readouterr().out.splitlines()
    committed = (ROOT / "benchmarks" / "results" / summary).read_text().splitlines()
    assert printed == [line for line in committed if not line.startswith("#")]
