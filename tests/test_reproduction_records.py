"""The committed reproduction (``docs/reproduction/``) is recomputable: its tables are what
:func:`pilco_agent.harness.reproduce.tables` makes of the committed raw records
(``results.jsonl.gz``) with the commands of ``docs/reproduction/README.md``."""
import os

import pytest

from pilco_agent.harness.experiment import read_records
from pilco_agent.harness.reproduce import build_experiment, tables

pytestmark = pytest.mark.slow          # ~30-60 s: the bootstrap intervals over 95 records

HERE = os.path.join(os.path.dirname(__file__), "..", "docs", "reproduction")


@pytest.fixture(scope="module")
def recomputed():
    runs = read_records(os.path.join(HERE, "results.jsonl.gz"))
    # the last command of docs/reproduction/README.md (its experiment; the records' schedule)
    exp = build_experiment(trials=20, models="gp,pbp,cp", sb3="sac,td3,ppo", sb3_trials=5,
                           pilco_revision=1,
                           sb3_budget=20000, eval_every=1000)
    return runs, exp, tables(runs, exp, 10)


def committed(name):
    with open(os.path.join(HERE, name)) as fh:
        return fh.read()


def test_the_records_are_the_planned_runs(recomputed):
    runs, exp, _ = recomputed
    assert len(runs) == 95
    assert len({(r["agent"], r["seed"]) for r in runs}) == 95       # no run twice
    planned = {(a.label, s) for a in exp.agents for s in (a.seeds or exp.seeds)}
    assert {(r["agent"], r["seed"]) for r in runs} == planned


def test_table_4_1_is_recomputed_from_the_records(recomputed):
    t41 = recomputed[2][0]
    assert committed("table_4_1.md") == t41 + "\n"


def test_table_4_2_and_the_ratios_are_recomputed_from_the_records(recomputed):
    _, t42, ratio_md, agg = recomputed[2]
    assert committed("table_4_2.md") == t42 + "\n\n" + ratio_md + "\n"
    # spot checks of figures the README quotes
    assert agg["gp"]["n_runs"] == 20 and agg["cp"]["n_errors"] == 4
