"""The held-out reproduction in progress (``docs/reproduction_heldout/``, seeds from 200, the
common evaluation grid) is recomputable: its tables are what
:func:`pilco_agent.harness.reproduce.tables` makes of its committed raw records with the plan
of its README, and every record belongs to that plan."""
import os

import pytest

from pilco_agent.harness.experiment import read_records
from pilco_agent.harness.reproduce import build_experiment, tables

pytestmark = pytest.mark.slow          # the bootstrap intervals over the records

HERE = os.path.join(os.path.dirname(__file__), "..", "docs", "reproduction_heldout")
PLAN = dict(trials=10, models="gp", sb3="sac,tqc,td3,ppo,crossq", first_seed=200,
            agent_trials={"gp": 100}, sb3_budget=20000, sb3_budgets={"ppo": 100_000},
            grid={"n": 25})   # the CLI default grid; PILCO revision: the default (2)


@pytest.fixture(scope="module")
def recomputed():
    runs = read_records(os.path.join(HERE, "results.jsonl.gz"))
    exp = build_experiment(**PLAN)
    return runs, exp, tables(runs, exp, 10)


def test_every_record_is_a_planned_run_once(recomputed):
    runs, exp, _ = recomputed
    keys = {t["key"] for t in exp.tasks()}
    assert runs and all(r["key"] in keys for r in runs)
    assert len({r["key"] for r in runs}) == len(runs)
    assert all(r["seed"] >= 200 for r in runs)            # held out: no tuning seed
    assert all(r.get("pilco_revision") == 2 for r in runs if r["agent"] == "gp")


def test_table_4_2_is_recomputed_from_the_records(recomputed):
    _, t42, ratio_md, _ = recomputed[2]
    with open(os.path.join(HERE, "table_4_2.md")) as fh:
        assert fh.read() == t42 + "\n\n" + ratio_md + "\n"
