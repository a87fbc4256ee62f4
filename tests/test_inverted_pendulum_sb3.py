"""benchmarks/bench_inverted_pendulum_sb3.py: runs that never reach the bar stay in the table as
censored (not dropped), the resume skips recorded runs, and one short SAC run records the
evaluation PILCO's benchmark uses."""
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_inverted_pendulum_sb3 as ipsb3  # noqa: E402


def _rec(agent, seed, steps, budget=10_000):
    return {"agent": agent, "seed": seed, "steps_to_threshold": steps, "budget": budget,
            "seconds": 10.0, "curve": [{"env_steps": steps or budget, "mean_return": 9.0}]}


def test_failures_are_censored_at_the_budget():
    recs = [_rec("sac", 0, 500), _rec("sac", 1, 1000), _rec("sac", 2, None),
            _rec("td3", 0, 300), _rec("td3", 1, None), _rec("td3", 2, None)]
    table = ipsb3.summarise(recs).splitlines()
    sac = next(line for line in table if line.startswith("sac"))
    td3 = next(line for line in table if line.startswith("td3"))
    # sac: 2 of 3 reached; KM median is the second event (1000), not the mean of the reached
    assert sac.split()[1:3] == ["3", "2"] and sac.split()[3] == "1000"
    # td3: 1 of 3 reached; dropping the failures would say 300, the KM median is never reached
    assert td3.split()[1:3] == ["3", "1"] and td3.split()[3] == "never"


def test_resume_skips_recorded_runs(tmp_path, monkeypatch):
    out = tmp_path / "r.jsonl"
    out.write_text(json.dumps(_rec("sac", 0, 500)) + "\n")
    ran = []
    monkeypatch.setattr(ipsb3, "run", lambda kind, seed, *a: ran.append((kind, seed))
                        or _rec(kind, seed, 700))
    assert ipsb3.main(["--agents", "sac", "--seeds", "0", "1", "--out", str(out)]) == 0
    assert ran == [("sac", 1)]
    assert [r["seed"] for r in ipsb3.load(out)] == [0, 1]


def test_unknown_agent_is_refused(tmp_path):
    with pytest.raises(SystemExit):
        ipsb3.main(["--agents", "sac,ddpg", "--out", str(tmp_path / "r.jsonl")])


@pytest.mark.slow
def test_short_sac_run_records_the_grid(tmp_path):
    pytest.importorskip("mujoco", reason="InvertedPendulum-v5 needs mujoco (gymnasium[mujoco])")
    r = ipsb3.run("sac", 0, budget=200, episodes=2, threshold=950.0)
    assert [c["env_steps"] for c in r["curve"]] == [100, 200]
    assert r["steps_to_threshold"] is None          # 200 steps of SAC do not balance the pole
    assert all(1 <= c["mean_return"] < 950 for c in r["curve"])
    # the evaluation is PILCO's benchmark's own function (the same seeded episodes)
    import bench_inverted_pendulum as ip
    assert ipsb3.evaluate is ip.evaluate


def test_pilco_seeds_read_from_the_committed_record(tmp_path):
    recs = ipsb3.load_pilco(ROOT / "benchmarks" / "results" / "inverted_pendulum_s14.txt")
    assert sorted(r["seed"] for r in recs) == list(range(10))
    assert all(256 <= r["steps_to_threshold"] <= 300 for r in recs)
    table = ipsb3.summarise(recs + [_rec("sac", 0, 6000), _rec("sac", 1, None)])
    assert "pilco-gp    10       10            257 [256, 262]" in table
    assert "KM median steps over PILCO's: sac 23.3x" in table
    ipsb3.plot(recs, tmp_path / "ip.png")
    assert (tmp_path / "ip.png").stat().st_size > 1000


def test_pilco_record_without_seed_lines_is_refused(tmp_path):
    bad = tmp_path / "x.txt"
    bad.write_text("# nothing here\n")
    with pytest.raises(ValueError, match="no seed lines"):
        ipsb3.load_pilco(bad)


def test_report_table_recomputed_from_the_committed_records():
    """docs/inverted_pendulum/README.md's table is the --summarise output of the committed
    records."""
    results = ROOT / "benchmarks" / "results"
    records = ipsb3.load(results / "inverted_pendulum_sb3_s15.jsonl.gz")
    records += ipsb3.load_pilco(results / "inverted_pendulum_s14.txt")
    report = (ROOT / "docs" / "inverted_pendulum" / "README.md").read_text()
    table = ipsb3.summarise(records)
    assert table in report
    assert "crossq      10       10          1000 [750, 1000]" in table


def test_missing_records_file_is_refused(tmp_path, capsys):
    with pytest.raises(SystemExit):
        ipsb3.main(["--summarise", str(tmp_path / "none.jsonl")])
    assert "no such records file" in capsys.readouterr().err


def test_every_agent_builds_with_the_harness_class():
    pytest.importorskip("sb3_contrib", reason="TQC and CrossQ need sb3-contrib")
    pytest.importorskip("mujoco", reason="InvertedPendulum-v5 needs mujoco (gymnasium[mujoco])")
    for kind in ipsb3.SETTINGS:
        agent = ipsb3.build(kind, ipsb3.make_env(), 0)
        assert agent.learning_starts == 100
    assert ipsb3.build("sac-hur", ipsb3.make_env(), 0).gradient_steps == 20


def test_seeds_take_a_count_a_range_or_a_list(tmp_path, monkeypatch):
    ran = []
    monkeypatch.setattr(ipsb3, "run", lambda kind, seed, *a: ran.append(seed)
                        or _rec(kind, seed, 700))
    for tokens, expected in ((["2"], [0, 1]), (["9-9"], [9]), (["7-8"], [7, 8]),
                             (["3", "5"], [3, 5]), (["4,6"], [4, 6])):
        ran.clear()
        out = tmp_path / f"{len(expected)}-{expected[0]}.jsonl"
        ipsb3.main(["--agents", "sac", "--seeds", *tokens, "--out", str(out)])
        assert ran == expected, tokens
    with pytest.raises(SystemExit):
        ipsb3.main(["--agents", "sac", "--seeds", "a", "b", "--out", str(tmp_path / "x.jsonl")])
