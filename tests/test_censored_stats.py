"""Statistics that keep failures: Kaplan-Meier quantiles of the interaction to the first success
(failures right-censored at their budget), bootstrap intervals over seeds, and the common
evaluation grid every agent is evaluated on (SB3 at the grid crossings, PILCO after the first
trial whose data reach a grid point)."""
import math

import numpy as np
import pytest

import pilco_agent  # noqa: F401  (registers the environments)
from pilco_agent.harness.evaluation import (
    EvalGrid,
    EvalSchedule,
    GridClock,
    eval_grid,
    pilco_eval_callback,
    sb3_eval_callback,
)
from pilco_agent.harness.metrics import (
    CENSORED_LEGEND,
    aggregate,
    bootstrap_ci,
    km_cell,
    km_median,
    km_median_ci,
    km_quantiles,
    ratio_ci,
    run_summary,
    time_to_success,
)


# ------------------------------------------------------------------------- Kaplan-Meier
def test_km_quantiles_hand_computed():
    # n = 5: S(4) = 4/5 = 0.8; at 8 two events among 4 at risk: S = 0.8 * 2/4 = 0.4 <= 0.5
    km = km_quantiles([4, 8, 8, 44, 44], [True, True, True, False, False])
    assert km["median"] == 8.0 and km["q25"] == 8.0     # S(4) = 0.8 > 0.75
    assert km["q75"] is None                             # S never <= 0.25: later than 44 s
    assert km["n"] == 5 and km["n_events"] == 3 and km["budget"] == 44.0
    # censoring in the middle: S(2) = 0.8; censored at 3; at 5: 2 of 3 at risk, S = 0.8/3;
    # at 7: the last one at risk, S = 0
    km = km_quantiles([2, 3, 5, 5, 7], [True, False, True, True, True])
    assert (km["q25"], km["median"], km["q75"]) == (5.0, 5.0, 7.0)
    # an event and a censoring at the same time: the event first (KM's convention)
    km = km_quantiles([4, 8, 8], [True, True, False])
    assert km["median"] == 8.0                            # S(8) = 2/3 * 1/2 = 1/3
    with pytest.raises(ValueError, match="finite"):
        km_quantiles([1.0, math.inf], [True, False])
    with pytest.raises(ValueError, match="one n"):
        km_quantiles([1.0, 2.0], [True])


def test_all_censored_is_later_than_the_budget():
    km = km_quantiles([44.0, 40.0, 44.0], [False, False, False])
    assert km["median"] is None and km["q25"] is None and km["q75"] is None
    assert km["budget"] == 44.0
    assert km_median([44.0, 40.0], [False, False]) == math.inf
    assert km_cell({**km, "median_ci": [math.inf, math.inf]}) == ">44 [>44, >44] (>44–>44)"
    assert km_cell(None) == "not measured"


# ------------------------------------------------------------------------- bootstrap
def test_bootstrap_ci_contains_the_estimate_and_is_reproducible():
    rates = np.array([1.0, 0.9, 0.0, 1.0, 0.8, 0.6, 1.0, 0.3])
    lo, hi = bootstrap_ci((rates,), np.mean, vectorized=False)
    assert lo < rates.mean() < hi and 0.0 <= lo and hi <= 1.0
    assert bootstrap_ci((rates,), np.mean) == (lo, hi)                   # fixed seed
    assert bootstrap_ci((rates,), np.mean, seed=1) != (lo, hi)           # the seed matters
    assert bootstrap_ci((rates[:1],), np.mean) == (None, None)           # one seed: none
    # all alike: a degenerate interval at the value
    assert bootstrap_ci((np.ones(5),), np.mean) == (1.0, 1.0)
    # censored KM medians: +inf for resamples that mostly failed; the upper end says so
    t = np.array([4.0, 8.0, 44.0, 44.0, 44.0, 12.0])
    e = np.array([True, True, False, False, False, True])
    lo, hi = km_median_ci(t, e)
    assert lo <= km_median(t, e) and hi == math.inf


def test_km_median_ci_equals_the_plain_bootstrap_of_scipy_medians():
    """Computing scipy's KM median once per distinct resample (as counts of distinct
    (time, observed) pairs) gives the same interval as recomputing it for every resample."""
    rng = np.random.default_rng(3)
    for n in (7, 12):
        t = rng.choice([4.0, 8.0, 12.0, 16.0, 20.0, 44.0], size=n)
        e = rng.random(n) < 0.6
        plain = bootstrap_ci((t, e.astype(float)), lambda a, b: km_median(a, b > 0.5),
                             paired=True, n_resamples=300)
        assert km_median_ci(t, e, n_resamples=300) == plain


# ------------------------------------------------------------------------- runs, aggregate
def _ev(t, rate, J=20.0, trials=1, pilco=False):
    ev = {"interaction_seconds": float(t), "success_rate": rate, "J_mean": J,
          "trials": trials, "completion_time": None, "timesteps": round(t * 10)}
    if pilco:
        ev["timesteps_with_trial"] = ev["timesteps"] + 40
    return ev


def _run(agent, seed, solved_at, budget=44.0, pilco=True, J=20.0):
    """A PILCO-like run evaluated every 4 s to ``budget``, succeeding from ``solved_at`` on
    (``None``: never)."""
    times = np.arange(4.0, budget + 1e-9, 4.0)
    evs = [_ev(t, 1.0 if solved_at is not None and t >= solved_at else 0.0, J, pilco=pilco)
           for t in times]
    return {"agent": agent, "seed": seed, "interaction_seconds": budget, "wall_seconds": 1.0,
            "dt": 0.1, "error": None, "evaluations": evs}


def test_time_to_success_both_conventions_and_errors():
    r = _run("a", 0, 12.0)
    assert time_to_success(r) == (12.0, True)
    assert time_to_success(r, convention="with_trial") == (16.0, True)   # plus its own trial
    assert run_summary(r)["time_to_success"] == {"learned": (12.0, True),
                                                  "with_trial": (16.0, True)}
    never = _run("a", 1, None, budget=40.0)
    assert time_to_success(never) == (40.0, False)                       # its last evaluation
    assert time_to_success(never, convention="with_trial") == (44.0, False)
    sb3 = _run("s", 0, 800.0, budget=1000.0, pilco=False)
    assert time_to_success(sb3, convention="with_trial") == time_to_success(sb3)
    broken = {**never, "evaluations": [], "error": "ValueError: boom"}
    assert time_to_success(broken) == (0.0, False)
    with pytest.raises(ValueError, match="convention"):
        time_to_success(r, convention="both")


def test_aggregate_keeps_failures_in_the_km_median():
    solved = [4.0, 8.0, 12.0, 40.0]
    runs = [_run("a", i, t) for i, t in enumerate(solved)] + [_run("a", 9, None)]
    runs.append({**_run("a", 10, None), "evaluations": [], "error": "RuntimeError: x"})
    agg = aggregate(runs)["a"]
    naive = agg["first_success_seconds"]["median"]
    assert naive == pytest.approx(10.0)                     # the old figure: solved runs only
    km = agg["time_to_first_success"]["learned"]
    # n = 6 (the error run leaves at 0): S(4) = 5/6, S(8) = 4/6, S(12) = 3/6 <= 0.5
    assert km["median"] == 12.0 > naive
    assert km["n"] == 6 and km["n_events"] == 4 and km["budget"] == 44.0
    assert agg["time_to_first_success"]["with_trial"]["median"] == 16.0
    lo, hi = km["median_ci"]
    assert lo <= km["median"] <= hi
    assert agg["success_rate"] == pytest.approx(4 / 6)
    lo, hi = agg["success_rate_ci"]
    assert lo < 4 / 6 < hi
    assert aggregate(runs)["a"] == agg                       # reproducible tables
    assert aggregate(runs[::-1])["a"] == agg                 # in any order of the records
    # J: a mean with an interval over the runs that have a final J
    assert agg["J_mean_ci"] == [20.0, 20.0]


def test_ratio_ci_contains_the_ratio_and_resamples_each_agent():
    ref = [_run("gp", i, t) for i, t in enumerate([4.0, 8.0, 8.0, 12.0, 8.0])]
    slow = [_run("sac", i, t, budget=2000.0, pilco=False)
            for i, t in enumerate([800.0, 1200.0, 1000.0, None, 900.0])]
    lo, hi = ratio_ci(slow, ref, 0.5)
    # the point estimate: sac reaches 0.6 at 1000 s, gp 0.8 at 8 s
    assert lo <= 1000.0 / 8.0 <= hi and lo > 1.0
    assert ratio_ci(slow, ref, 0.5) == (lo, hi) == ratio_ci(slow[::-1], ref[::-1], 0.5)
    # a resample without the failed seed reaches 0.9; one with it does not (+inf)
    assert ratio_ci(slow, ref, 0.9)[1] == math.inf
    never = [_run("td3", i, None, budget=2000.0, pilco=False) for i in range(3)]
    assert ratio_ci(never, ref, 0.5) == (math.inf, math.inf)
    assert ratio_ci(slow[:1], ref, 0.5) == (None, None)


def test_tables_show_the_censored_statistics(tmp_path):
    from pilco_agent.cli import _summary_markdown
    runs = [_run("pilco-gp", i, t) for i, t in enumerate([4.0, 8.0, None])]
    runs += [_run("sac", i, None, budget=2000.0, pilco=False) for i in range(2)]
    text = _summary_markdown(runs)
    assert "KM median s to first success [95% CI] (IQR), learned from" in text
    assert CENSORED_LEGEND in text
    sac = next(r for r in text.splitlines() if r.startswith("| sac |"))
    assert ">2000 [>2000, >2000] (>2000–>2000)" in sac and "| 0.00 [0.00, 0.00] |" in sac


# ------------------------------------------------------------------------- the grid
def test_the_common_grid():
    env = pilco_agent.harness.make_env("pilco/PendulumODE-v0")
    grid = eval_grid(env)
    assert grid == EvalGrid(40, 600, 200)                # 4 s trials to 60 s, then 20 s
    pts = grid.points(2000)
    assert pts[:3] == [40, 80, 120] and pts[14] == 600 and pts[15:18] == [800, 1000, 1200]
    assert pts[-1] == 2000 and {1000, 2000} <= set(pts)  # the old 1000-step points are on it
    # a 6 s trial: fine to 60 s, coarse step rounded up to whole trials (24 s)
    assert eval_grid(pilco_agent.harness.make_env(
        "pilco/PendulumODE-v0", {"max_episode_steps": 60})) == EvalGrid(60, 600, 240)
    assert EvalGrid.every(1000).points(3000) == [1000, 2000, 3000]
    with pytest.raises(ValueError, match="multiple"):
        EvalGrid(40, 100, 200)
    clock = GridClock(EvalGrid(40, 80, 120))
    # the first reading at or after each point; jumping over several points: one evaluation
    assert [s for s in (10, 40, 41, 79, 80, 150, 199, 320, 330, 440) if clock.due(s)] == [
        40, 80, 320, 440]


class _FakeSchedule:
    """Records what the callbacks would evaluate (EvalSchedule's call signature)."""

    seconds_eval = 0.0

    def __init__(self):
        self.calls = []

    def __call__(self, agent, timesteps, trials, train_seconds, **extra):
        self.calls.append((int(timesteps), int(trials), extra))


class _FakePilco:
    num_timesteps, n_trials, iteration = 40, 1, 0     # after the random trial


def test_pilco_is_evaluated_after_the_trial_whose_data_reach_a_grid_point():
    sched = _FakeSchedule()
    cb = pilco_eval_callback(sched, 0.0, grid=EvalGrid(40, 80, 120))
    agent = _FakePilco()
    for _ in range(6):      # trained on 40, 80, ..., 240 env steps before each trial
        agent.num_timesteps += 40
        agent.n_trials += 1
        agent.iteration += 1
        # with action_repeat=2: 20 agent steps, 40 env steps; the clock counts env steps
        cb.on_iteration_end(agent, {"trial_steps": 20, "trial_env_steps": 40})
    cb.on_training_end(agent)      # the last iteration (240) was off the grid: evaluated now
    assert [c[0] for c in sched.calls] == [40, 80, 200, 240]
    assert [c[2]["iteration"] for c in sched.calls] == [1, 2, 5, 6]
    assert [c[2]["timesteps_with_trial"] for c in sched.calls] == [80, 120, 240, 280]
    every = _FakeSchedule()         # no grid (an explicit eval_every): after every trial
    cb = pilco_eval_callback(every, 0.0)
    agent = _FakePilco()
    for _ in range(3):
        agent.num_timesteps += 40
        cb.on_iteration_end(agent, {"trial_steps": 40, "trial_env_steps": 40})
    cb.on_training_end(agent)
    assert [c[0] for c in every.calls] == [40, 80, 120]


def test_sb3_is_evaluated_exactly_at_the_grid_crossings():
    """A real (tiny) PPO run on the pendulum: evaluations at the grid points within the
    budget, and once at its end."""
    from pilco_agent.harness.agents import build_agent, make_env
    env = make_env("pilco/PendulumODE-v0", kind="ppo")
    agent = build_agent("ppo", env, seed=0, overrides={"n_steps": 20, "batch_size": 20,
                                                        "n_epochs": 1})
    sched = EvalSchedule("pilco/PendulumODE-v0", None, "ppo", 1, 10_000, 0.1)
    cb = sb3_eval_callback(sched, EvalGrid(40, 80, 120), 0.0)
    agent.learn(300, callback=cb)
    assert [e["timesteps"] for e in sched.evaluations] == [40, 80, 200, 300]
    assert [e["interaction_seconds"] for e in sched.evaluations] == pytest.approx(
        [4.0, 8.0, 20.0, 30.0])
    assert [e["trials"] for e in sched.evaluations] == [1, 2, 5, 8]   # 8th in progress
    with pytest.raises(ValueError, match="EvalGrid or an int"):
        sb3_eval_callback(sched, 0, 0.0)
