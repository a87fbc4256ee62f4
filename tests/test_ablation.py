"""Ablation variants of the reproduction (``reproduce(ablations=...)``, ``--ablation``): planned
as runs of their model with one setting changed, and reported seed by seed against it."""
import math

import numpy as np
import pytest

from pilco_agent.harness.reproduce import (
    ablation_table,
    build_experiment,
    parse_ablations,
    tables,
)


def test_a_variant_is_its_model_with_one_setting_on_the_first_seeds():
    exp = build_experiment(trials=3, models="gp", sb3="sac", first_seed=200,
                           agent_trials={"gp": 5},
                           ablations=["gp:opt_restarts=0", "gp:policy_centres=start",
                                      ("gp", "opt_max_iter", 50)])
    tasks = {}
    for t in exp.tasks():
        tasks.setdefault(t["agent"], []).append(t)
    assert sorted(tasks) == ["gp", "gp-opt_max_iter-50", "gp-opt_restarts-0",
                             "gp-policy_centres-start", "sac"]
    for label, (setting, value) in {"gp-opt_restarts-0": ("opt_restarts", 0),
                                    "gp-policy_centres-start": ("policy_centres", "start"),
                                    "gp-opt_max_iter-50": ("opt_max_iter", 50)}.items():
        assert [t["seed"] for t in tasks[label]] == [200, 201, 202]
        assert all(t["kind"] == "pilco-gp" and t["kwargs"] == {setting: value}
                   and t["n_iterations"] == 10 for t in tasks[label])
    assert [t["seed"] for t in tasks["gp"]] == [200, 201, 202, 203, 204]
    # the model's own runs keep their keys: records made without the ablation still count
    plain = build_experiment(trials=3, models="gp", sb3="sac", first_seed=200,
                             agent_trials={"gp": 5})
    assert {t["key"] for t in plain.tasks()} <= {t["key"] for t in exp.tasks()}
    variants = {a.label: a.variant_of for a in exp.agents}
    assert variants["gp-opt_restarts-0"] == "gp" and variants["gp"] is None
    # a variant can have its own number of seeds
    more = build_experiment(trials=3, models="gp", sb3="", ablations=["gp:opt_restarts=0"],
                            agent_trials={"gp-opt_restarts-0": 4})
    assert len([t for t in more.tasks() if t["agent"] == "gp-opt_restarts-0"]) == 4


@pytest.mark.parametrize("spec, message", [
    ("gp:opt_restarts", "MODEL:SETTING=VALUE"),
    ("opt_restarts=0", "MODEL:SETTING=VALUE"),
    ("gp:no_such_setting=1", "unknown setting 'no_such_setting'"),
    ("gp:opt_restarts=-1", "opt_restarts"),
    ("gp:policy_centres=everywhere", "policy_centres must be one of"),
])
def test_a_malformed_ablation_is_refused_naming_it(spec, message):
    with pytest.raises(ValueError, match=message):
        parse_ablations([spec])


def test_an_ablation_of_a_model_not_in_the_assessment_is_refused():
    with pytest.raises(ValueError, match="varies 'cp', which is not a model"):
        build_experiment(models="gp", sb3="", ablations=["cp:opt_restarts=0"])


def _run(agent, seed, solved_at, J, budget=44.0):
    """A PILCO-like run evaluated after every 4 s trial, succeeding from ``solved_at`` on."""
    evs = []
    for t in np.arange(4.0, budget + 1e-9, 4.0):
        ok = solved_at is not None and t >= solved_at
        evs.append({"interaction_seconds": float(t), "timesteps": round(t * 10),
                    "timesteps_with_trial": round(t * 10) + 40, "trials": round(t / 4) + 1,
                    "success_rate": 1.0 if ok else 0.0, "J_mean": J, "completion_time": None})
    return {"agent": agent, "seed": seed, "interaction_seconds": budget, "wall_seconds": 1.0,
            "dt": 0.1, "error": None, "evaluations": evs}


def test_the_ablation_table_pairs_the_variant_with_its_model_by_seed():
    exp = build_experiment(trials=4, models="gp", sb3="", first_seed=200,
                           ablations=["gp:opt_restarts=0"])
    v = "gp-opt_restarts-0"
    runs = [_run("gp", 200, 8.0, 15.0), _run("gp", 201, 8.0, 16.0),
            _run("gp", 202, 12.0, 15.0), _run("gp", 203, None, 30.0),
            _run("gp", 204, 4.0, 15.0),                    # the model's seed the variant lacks
            _run(v, 200, 12.0, 16.0), _run(v, 201, None, 30.0), _run(v, 202, 12.0, 15.0),
            _run(v, 203, None, 30.0)]
    row = ablation_table(runs, exp).splitlines()[2].split(" | ")
    assert row[0] == f"| {v}" and row[1] == "gp" and row[2] == "4"    # seeds 200-203 only
    assert row[3].startswith("0.50 [")                    # solved on 2 of its 4 seeds
    assert row[5].startswith("22.75 [")                   # (16 + 30 + 15 + 30) / 4
    assert row[6].startswith("0.75 / ")                   # the model on the same four seeds
    assert row[6].endswith(" / 19.00")                    # seed 204 left out
    # paired differences +1, +14, 0, 0: mean +3.75
    assert row[7].startswith("+3.75 [")
    # later: 200 (12 s after 8 s) and 201 (never after 8 s); same: 202 and 203 (both never)
    assert row[8] == "2 / 0 / 2 |"
    # the variant is in no table of the thesis' assessment
    t41, t42, ratio_md, agg = tables(runs, exp, 10)
    assert v not in t42 and v not in ratio_md
    assert math.isclose(agg[v]["J"]["mean"], 22.75)        # the aggregate still has it
    # no variant: no table
    assert ablation_table(runs, build_experiment(trials=4, models="gp", sb3="")) == ""
