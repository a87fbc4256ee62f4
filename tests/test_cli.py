"""``pilco-agent``: help texts, train/evaluate round trip, compare, and ``reproduce`` end to end
on tiny budgets (every table and figure file written, the tables with the expected rows)."""
import json
import os

import pytest

from pilco_agent import registry
from pilco_agent.cli import main

PILCO_KW = '{"horizon": 10, "opt_max_iter": 3, "policy_kwargs": {"n_basis": 5}}'
GP_KW = '{"n_restarts": 0, "max_iter": 30}'
PBP_KW = '{"hidden": [10], "epochs": 5}'


@pytest.mark.parametrize("cmd", [[], ["train"], ["evaluate"], ["compare"], ["reproduce"]])
def test_help_texts(cmd, capsys):
    with pytest.raises(SystemExit) as exc:
        main(cmd + ["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "usage: pilco-agent" in out
    if not cmd:
        for word in ("train", "evaluate", "compare", "reproduce", "pilco-gp", "Success"):
            assert word in out
        # the kinds are the registry's, the success measure the default env's TaskSpec
        for alias in registry.names("dynamics"):
            assert f"pilco-{alias}," in out
        assert "tip within 0.2 m of upright for the last 1.0 s" in out
        assert "pilco/CartPoleSwingUp-v0" in out
    if cmd in (["train"], ["evaluate"], ["compare"]):
        assert "--env " in out and "--env-kwargs" in out
    if cmd == ["reproduce"]:
        assert "--trials" in out and "100" in out and "--scheduler" in out


def test_no_command_prints_help_and_bad_input_is_reported(capsys):
    assert main([]) == 2
    assert "Commands:" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["compare", "--seeds", "x"])
    assert "seeds" in capsys.readouterr().err
    assert main(["reproduce", "--models", "svm", "--out", "/tmp/never"]) == 2
    assert main(["reproduce", "--agent-trials", "td3=4", "--sb3", "sac",
                 "--out", "/tmp/never"]) == 2
    with pytest.raises(SystemExit):
        main(["reproduce", "--agent-budget", "sac=0"])
    assert "unknown model" in capsys.readouterr().err


@pytest.mark.parametrize("kind,extra", [
    ("pilco-gp", ["--iterations", "1", "--kwargs",
                  '{"horizon": 10, "opt_max_iter": 3, "policy_kwargs": {"n_basis": 5}, '
                  '"dynamics_kwargs": ' + GP_KW + '}']),
    ("ppo", ["--budget", "40", "--kwargs", '{"n_steps": 40, "batch_size": 20, "n_epochs": 1}']),
])
def test_train_then_evaluate(kind, extra, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--agent", kind, "--seed", "1", "--out", str(out),
                 "--eval-episodes", "2"] + extra) == 0
    stem = out / f"{kind}_seed1"
    for suffix in (".zip", "_trial.png", "_eval.json"):
        assert os.path.getsize(f"{stem}{suffix}") > 0
    with open(f"{stem}_eval.json") as fh:
        trained = json.load(fh)
    capsys.readouterr()
    assert main(["evaluate", f"{stem}.zip", "--eval-episodes", "2", "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    # the saved agent on the same seeded episodes gives the same result as before saving
    assert ev["J_mean"] == pytest.approx(trained["J_mean"], rel=1e-6)
    assert ev["success_rate"] == trained["success_rate"] and ev["n_episodes"] == 2


def test_compare_writes_summary_and_curves(tmp_path, capsys):
    out = tmp_path / "cmp"
    args = ["compare", "--agents", "pilco-gp,ppo", "--seeds", "2", "--iterations", "1",
            "--sb3-budget", "40", "--eval-every", "40", "--eval-episodes", "1",
            "--agent-kwargs", 'pilco-gp={"horizon": 10, "opt_max_iter": 3, "dynamics_kwargs": '
            + GP_KW + "}",
            "--agent-kwargs", 'ppo={"n_steps": 40, "batch_size": 20, "n_epochs": 1}',
            "--backend", "serial", "--out", str(out)]
    assert main(args) == 0
    table = (out / "summary.md").read_text()
    assert "| pilco-gp | 2 |" in table and "| ppo | 2 |" in table
    assert (out / "learning_curves.png").stat().st_size > 0
    assert len((out / "results.jsonl").read_text().splitlines()) == 4


def test_train_and_evaluate_another_env_with_env_kwargs(tmp_path, capsys):
    """--env takes any registered id and --env-kwargs its constructor keywords: the cart-pole
    with 15-step episodes, PILCO on raw states, PPO on angle features; success by its
    TaskSpec."""
    out = tmp_path / "cart"
    env = ["--env", "pilco/CartPoleSwingUp-v0", "--env-kwargs", '{"max_episode_steps": 15}']
    assert main(["train", "--agent", "pilco-gp", "--iterations", "1", "--out", str(out),
                 "--eval-episodes", "1", "--kwargs",
                 '{"opt_max_iter": 2, "policy_kwargs": {"n_basis": 5}, '
                 '"dynamics_kwargs": ' + GP_KW + '}'] + env) == 0
    with open(out / "pilco-gp_seed0_eval.json") as fh:
        ev = json.load(fh)
    assert ev["env_id"] == "pilco/CartPoleSwingUp-v0" and ev["env_kwargs"] == {
        "max_episode_steps": 15}
    assert ev["episodes"][0]["steps"] == 15 and ev["success_rate"] in (0.0, 1.0)
    assert ev["timesteps"] == 30                          # 1 random + 1 policy trial of 15
    capsys.readouterr()
    assert main(["evaluate", str(out / "pilco-gp_seed0.zip"), "--eval-episodes", "1",
                 "--json"] + env) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["J_mean"] == pytest.approx(ev["J_mean"], rel=1e-9)
    assert main(["train", "--agent", "ppo", "--budget", "15", "--out", str(out),
                 "--eval-episodes", "1", "--kwargs",
                 '{"n_steps": 15, "batch_size": 15, "n_epochs": 1}'] + env) == 0
    assert (out / "ppo_seed0_trial.png").stat().st_size > 0
    assert main(["train", "--env", "pilco/NoSuchEnv-v0", "--out", str(out)]) == 2
    assert "cannot be made" in capsys.readouterr().err


def test_reproduce_quick(tmp_path, capsys):
    """The reproduction's outputs from one GP run of two iterations (the fast tier's check of
    the tables, figures and report; every model and baseline: the slow test below)."""
    out = tmp_path / "rep"
    args = ["reproduce", "--trials", "1", "--iterations", "2", "--out", str(out),
            "--models", "gp", "--sb3", "", "--eval-episodes", "1", "--grid", "5",
            "--pilco-kwargs", PILCO_KW, "--dynamics-kwargs", "gp=" + GP_KW,
            "--ablation", "gp:opt_restarts=0", "--backend", "serial"]
    assert main(args) == 0
    expected = ["table_4_1.md", "table_4_2.md", "report.md", "results.jsonl", "ablation.md",
                "fig_4_1_true_phase_portrait.png", "fig_4_2_phase_portraits_P1.png",
                "fig_4_3_phase_errors_P1.png", "fig_4_4_phase_portraits_P2.png",
                "fig_4_5_phase_errors_P2.png", "learning_curves.png",
                "cost_trajectories_gp.png"]
    expected += [f"logdet_gp_u{u}.png" for u in ("+0.00", "-2.50", "+1.25")]
    for name in expected:
        assert (out / name).stat().st_size > 0, name
    t41 = (out / "table_4_1.md").read_text().splitlines()
    assert [r.split("|")[1].strip() for r in t41[2:]] == ["gp (P=1)", "gp (P=2)"]
    assert "-0.2175 / 0.0038" in t41[2]
    t42 = (out / "table_4_2.md").read_text()
    assert "| gp | P = 2 iterations" in t42 and "1.00 / 8.19 s / 15.02" in t42
    assert "gp-opt_restarts-0" not in t42 and "gp-opt_restarts-0" not in "\n".join(t41)
    ablation = (out / "ablation.md").read_text().splitlines()
    assert ablation[2].startswith("| gp-opt_restarts-0 | gp | 1 | ")
    report = (out / "report.md").read_text()
    assert "Table 4.2" in report and "## Ablations" in report
    runs = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert sorted(r["agent"] for r in runs) == ["gp", "gp-opt_restarts-0"]


@pytest.mark.slow  # every model and SB3 baseline, two seeds: about 6 minutes on 2 cores
def test_reproduce_end_to_end(tmp_path, capsys):
    out = tmp_path / "rep"
    args = ["reproduce", "--trials", "2", "--iterations", "2", "--out", str(out),
            "--models", "gp,pbp,cp", "--sb3", "sac,td3,ppo", "--sb3-budget", "80",
            "--eval-every", "40", "--eval-episodes", "2", "--grid", "7",
            "--pilco-kwargs", PILCO_KW,
            "--dynamics-kwargs", "gp=" + GP_KW, "--dynamics-kwargs", "cp=" + GP_KW,
            "--dynamics-kwargs", "pbp=" + PBP_KW,
            "--sb3-kwargs", 'sac={"learning_starts": 40, "batch_size": 32}',
            "--sb3-kwargs", 'td3={"learning_starts": 40, "batch_size": 32}',
            "--sb3-kwargs", 'ppo={"n_steps": 40, "batch_size": 20, "n_epochs": 1}',
            "--backend", "joblib", "--n-jobs", "2"]
    assert main(args) == 0
    models = ["gp", "pbp-diagonal", "pbp-full", "cp"]
    expected = ["table_4_1.md", "table_4_2.md", "report.md", "results.jsonl",
                "fig_4_1_true_phase_portrait.png", "fig_4_2_phase_portraits_P1.png",
                "fig_4_3_phase_errors_P1.png", "fig_4_4_phase_portraits_P2.png",
                "fig_4_5_phase_errors_P2.png", "learning_curves.png"]
    expected += [f"logdet_{m}_u{u}.png" for m in models for u in ("+0.00", "-2.50", "+1.25")]
    expected += [f"cost_trajectories_{m}.png" for m in models]
    for name in expected:
        assert (out / name).stat().st_size > 0, name
    t41 = (out / "table_4_1.md").read_text().splitlines()
    rows41 = [r.split("|")[1].strip() for r in t41[2:]]
    assert rows41 == [f"{m} (P={k})" for m in models for k in (1, 2)]
    assert "-0.2175 / 0.0038" in t41[2]                     # the thesis' GP (P=1) next to ours
    t42 = (out / "table_4_2.md").read_text()
    rows42 = [r.split("|")[1].strip() for r in t42.split("\n\n")[0].splitlines()[2:]]
    assert rows42 == models + ["sac", "td3", "ppo"]
    assert "1.00 / 8.19 s / 15.02" in t42 and "0.74 / 24.21 s / 23.76" in t42
    assert "80 steps" in t42 and "ratio to GP" in t42
    report = (out / "report.md").read_text()
    assert "Table 4.1" in report and "Table 4.2" in report and "fig_4_1" in report
    results = (out / "results.jsonl").read_text().splitlines()
    assert len(results) == 7 * 2
    # rerunning resumes: nothing is run again, the outputs are rewritten from the records
    assert main(args) == 0
    assert (out / "results.jsonl").read_text().splitlines() == results
    assert "Partial" not in (out / "report.md").read_text()
    # --report-only with a third seed planned: runs nothing, says what is missing
    wider = [a if a != "2" or args[i - 1] != "--trials" else "3" for i, a in enumerate(args)]
    assert main(wider + ["--report-only"]) == 0
    assert (out / "results.jsonl").read_text().splitlines() == results
    report = (out / "report.md").read_text()
    assert "**Partial: 14 of 21 planned runs are finished.**" in report
    assert "14 finished runs. Planned: agents gp, " in report and "seeds 0..2 (3 per" in report
    assert "| gp seeds 2;" not in report and "gp seeds 2;" in report and "ppo seeds 2." in report
    # nothing finished yet: a clear error, not an empty report
    empty = [a if a != str(out) else str(tmp_path / "empty") for a in args]
    assert main(empty + ["--report-only"]) == 2
    assert "holds no finished run" in capsys.readouterr().err
