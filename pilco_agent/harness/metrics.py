"""Metrics and aggregation of the harness: the one module every table and figure reads.

Per evaluation episode (:func:`episode_metrics`, on the definitions of
:mod:`pilco_agent.metrics` and the task's :class:`~pilco_agent.task.Success`): success,
time of task completion within the episode (first time after which the goal distance stays
below the radius) and cumulative cost ``J``. A task without a success measure gives
``success = None`` ("not measured"), and so do every figure built on it below.

Per evaluation (:func:`evaluation_summary`): the fraction of its episodes that succeeded, the
mean ``J`` and the median completion time of the successful ones. An evaluation *counts as a
success* when that fraction reaches ``threshold`` (0.5: most of the seeded episodes).

Per run (:func:`run_summary`): the final evaluation's figures, the interaction seconds and the
training episodes (random ones included) before the first successful evaluation, i.e. the
episodes its policy was learned from, the convention of the interaction seconds, and the wall
clock.

Over seeds (:func:`aggregate`): success rate (mean over runs of the final evaluation's success
fraction; a run that failed before any evaluation counts as 0), the number of runs that ended
with an error, median and quartiles of ``J``, completion time and seconds to the first success
(those over the runs that have them), and :func:`learning_curve` (success rate and ``J`` against
seconds of interaction; a run counts with its latest evaluation at or before each time, and as
a failure before its first evaluation). Success figures are ``None`` when no run of the agent
measured success.

Statistics that keep failures: the interaction to the first successful evaluation is a
time-to-event with right censoring (:func:`time_to_success`): a run that never succeeds counts
as "not before its last evaluation" (its budget; 0 for a run that ended with an error before
any evaluation). :func:`km_quantiles` gives the Kaplan-Meier median and quartiles
(``scipy.stats.ecdf`` on ``scipy.stats.CensoredData``; ``None`` where the curve never drops
that far: "later than the budget"), in both interaction conventions (the data the successful
policy was learned from, and with its own trial). :func:`bootstrap_ci` gives 95% percentile
bootstrap intervals over seeds (``scipy.stats.bootstrap``, a fixed seed, so tables are
reproducible) for the success rate, the mean final ``J``, the KM median (``+inf`` for a
resample whose median is censored) and :func:`ratio_ci` (the interaction ratio at a fixed
success rate between two agents, seeds of each resampled independently).
"""
from __future__ import annotations

import math

import numpy as np
from scipy import stats

from pilco_agent.metrics import completion_time, cumulative_cost, is_success
from pilco_agent.task import TaskSpec

SUCCESS_THRESHOLD = 0.5
#: confidence level, resamples and seed of every bootstrap interval (fixed: tables reproduce)
CI_LEVEL = 0.95
N_RESAMPLES = 2000
BOOTSTRAP_SEED = 17
#: the two interaction conventions of a time to success (see :func:`time_to_success`)
CONVENTIONS = ("learned", "with_trial")
#: a finite stand-in for ``+inf`` inside a bootstrap (percentiles interpolate); anything above
#: ``_HUGE / 1e10`` is read back as ``+inf``
_HUGE = 1e100


def episode_metrics(states, costs, task: TaskSpec | None) -> dict:
    """One episode: ``states [T, D]`` (the raw observations ``x_1..x_T`` after each step),
    ``costs [T]`` -> ``{"success": bool | None, "completion_time": float | None, "J": float,
    "steps": int}``; success by ``task.success`` (``None`` without one)."""
    c = np.asarray(costs, dtype=float)
    x = np.asarray(states, dtype=float)
    if c.ndim != 1 or x.ndim != 2 or x.shape[0] != c.shape[0]:
        raise ValueError(f"states must be [T, D] and costs [T] for the same T, got "
                         f"{x.shape} and {c.shape}")
    out = {"success": None, "completion_time": None, "J": cumulative_cost(c),
           "steps": int(c.size)}
    if task is not None and task.success is not None:
        s = task.success
        d = s.distances(x)
        out["success"] = is_success(d, task.dt, s.radius, s.hold_seconds)
        out["completion_time"] = completion_time(d, task.dt, s.radius)
    return out


def evaluation_summary(episodes: list[dict]) -> dict:
    """Episodes from :func:`episode_metrics` -> ``success_rate`` (``None`` if success is not
    measured), ``J_mean``, ``J_std``, ``completion_time`` (median over the successful
    episodes, ``None`` if none)."""
    if not episodes:
        raise ValueError("episodes must not be empty")
    flags = [e["success"] for e in episodes]
    measured = [f is not None for f in flags]
    if any(measured) and not all(measured):
        raise ValueError("some episodes measured success and some did not")
    J = np.array([e["J"] for e in episodes], dtype=float)
    times = [e["completion_time"] for e in episodes if e["success"]
             and e["completion_time"] is not None]
    return {"success_rate": float(np.mean([bool(f) for f in flags])) if all(measured)
            else None,
            "J_mean": float(J.mean()), "J_std": float(J.std()),
            "completion_time": float(np.median(times)) if times else None,
            "n_episodes": len(episodes)}


def first_success(evaluations: list[dict], threshold: float = SUCCESS_THRESHOLD):
    """The first evaluation whose success rate reaches ``threshold``, or ``None`` (also when
    success is not measured)."""
    for ev in evaluations:
        if ev["success_rate"] is not None and ev["success_rate"] >= threshold:
            return ev
    return None


def episodes_learned_from(ev: dict) -> int:
    """Training episodes the evaluated policy was learned from. A PILCO evaluation (it has
    ``timesteps_with_trial``) runs after the policy's own trial, which its ``trials`` count
    includes; an SB3 evaluation's ``trials`` are the episodes finished before it."""
    return int(ev["trials"]) - (1 if "timesteps_with_trial" in ev else 0)


def run_summary(run: dict, threshold: float = SUCCESS_THRESHOLD) -> dict:
    """A run record (one JSON line of a sweep) -> its headline figures (success ones
    ``None`` if the run measured no success)."""
    evs = run["evaluations"]
    final = evs[-1] if evs else None
    first = first_success(evs, threshold)
    rate = None if final is None else final["success_rate"]
    return {
        "agent": run["agent"], "seed": run["seed"],
        "success_measured": success_measured(run),
        "final_success_rate": rate,
        "final_success": None if rate is None else rate >= threshold,
        "final_J": None if final is None else final["J_mean"],
        "final_completion_time": None if final is None else final["completion_time"],
        "interaction_seconds": run["interaction_seconds"],
        "first_success_seconds": None if first is None else first["interaction_seconds"],
        "trials_to_first_success": None if first is None else episodes_learned_from(first),
        "wall_seconds": run["wall_seconds"],
        "time_to_success": {c: time_to_success(run, threshold, c) for c in CONVENTIONS},
    }


def seconds_with_trial(run: dict, ev: dict) -> float:
    """Interaction seconds of an evaluation including the evaluated policy's own trial (PILCO:
    ``timesteps_with_trial``); an SB3 evaluation's seconds are already all the steps so far."""
    if "timesteps_with_trial" not in ev:
        return float(ev["interaction_seconds"])
    dt = run.get("dt")
    if dt is None:     # the seconds are steps x dt for every evaluation of the run
        dt = ev["interaction_seconds"] / ev["timesteps"] if ev["timesteps"] else 0.0
    return float(ev["interaction_seconds"]) + (int(ev["timesteps_with_trial"])
                                               - int(ev["timesteps"])) * float(dt)


def time_to_success(run: dict, threshold: float = SUCCESS_THRESHOLD,
                    convention: str = "learned") -> tuple[float, bool]:
    """``(seconds, observed)``: interaction seconds to the run's first successful evaluation
    (``observed = True``), else the run right-censored at its last evaluation (its budget; 0
    without any evaluation, e.g. a run that ended with an error first). ``convention``:
    ``"learned"`` (the steps the evaluated policy was learned from, the harness' default) or
    ``"with_trial"`` (plus a PILCO policy's own trial; the same for SB3)."""
    if convention not in CONVENTIONS:
        raise ValueError(f"convention must be one of {CONVENTIONS}, got {convention!r}")
    evs = run["evaluations"]

    def secs(ev):
        return (float(ev["interaction_seconds"]) if convention == "learned"
                else seconds_with_trial(run, ev))
    first = first_success(evs, threshold)
    if first is not None:
        return secs(first), True
    return (secs(evs[-1]) if evs else 0.0), False


def success_measured(run: dict) -> bool:
    """Whether a run's task measures success (records written before the flag existed were
    all of the pendulum, which does)."""
    return bool(run.get("success_measured", True))


def _quartiles(values) -> dict:
    v = np.array([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    if v.size == 0:
        return {"median": None, "q25": None, "q75": None, "mean": None, "n": 0}
    q25, med, q75 = np.percentile(v, [25, 50, 75])
    return {"median": float(med), "q25": float(q25), "q75": float(q75),
            "mean": float(v.mean()), "n": int(v.size)}


def km_quantiles(times, observed) -> dict:
    """Kaplan-Meier quantiles of right-censored times ``[n]`` (``observed [n]`` bool: the event
    happened at that time, else censored there): ``median`` / ``q25`` / ``q75`` are the first
    times by which 50% / 25% / 75% of the runs had the event (survival ``S(t) <= 0.5 / 0.75 /
    0.25``), ``None`` if the curve never drops that far (later than the longest follow-up,
    ``budget``); ``n``, ``n_events``. Ties: events before censoring at the same time."""
    t = np.asarray(times, dtype=float)
    ev = np.asarray(observed, dtype=bool)
    if t.ndim != 1 or t.shape != ev.shape:
        raise ValueError(f"times and observed must be [n] of one n, got {t.shape}, {ev.shape}")
    if not np.all(np.isfinite(t)) or np.any(t < 0):
        raise ValueError("times must be finite and >= 0")
    out = {"median": None, "q25": None, "q75": None, "n": int(t.size),
           "n_events": int(ev.sum()), "budget": float(t.max()) if t.size else None}
    if not ev.any():
        return out
    sf = stats.ecdf(stats.CensoredData(uncensored=t[ev], right=t[~ev])).sf
    q, p = sf.quantiles, sf.probabilities
    for key, level in (("q25", 0.25), ("median", 0.5), ("q75", 0.75)):
        hit = np.nonzero(p <= 1.0 - level + 1e-12)[0]
        out[key] = float(q[hit[0]]) if hit.size else None
    return out


def km_median(times, observed) -> float:
    """The KM median of :func:`km_quantiles`, ``+inf`` when it is censored (never reached)."""
    m = km_quantiles(times, observed)["median"]
    return math.inf if m is None else m


def bootstrap_ci(samples, statistic, *, paired=False, vectorized=False,
                 level: float = CI_LEVEL, n_resamples: int = N_RESAMPLES,
                 seed: int = BOOTSTRAP_SEED):
    """Percentile bootstrap interval ``(low, high)`` of ``statistic(*samples)`` over resampled
    seeds (``scipy.stats.bootstrap``, a generator seeded by ``seed``: the same interval every
    time). ``samples``: a tuple of arrays ``[n_i]``; ``paired``: resample them together (one
    record per seed), else each independently. ``+inf`` values of the statistic (never
    reached) stay ``+inf`` at the interval's ends; ``NaN`` (undefined) makes the interval
    ``(nan, nan)``. ``(None, None)`` for fewer than two seeds."""
    samples = tuple(np.asarray(x, dtype=float) for x in samples)
    if any(x.ndim != 1 for x in samples):
        raise ValueError("bootstrap samples must be 1-d arrays over seeds")
    if min(x.size for x in samples) < 2:
        return None, None

    def finite(*args, **kw):
        v = np.asarray(statistic(*args, **kw), dtype=float)
        return np.where(np.isposinf(v), _HUGE, v)

    res = stats.bootstrap(samples, finite, paired=paired, vectorized=vectorized,
                          confidence_level=level, n_resamples=int(n_resamples),
                          method="percentile", random_state=np.random.default_rng(seed))
    ci = res.confidence_interval
    return tuple(math.inf if v > _HUGE / 1e10 else float(v) for v in (ci.low, ci.high))


def _mean(x, axis=-1):
    return np.mean(x, axis=axis)


def km_median_ci(times, observed, **kw):
    """Bootstrap interval (:func:`bootstrap_ci`) of the KM median of censored times over
    resampled runs (the KM median recomputed per resample with scipy; ``+inf`` for a resample
    whose median is censored). A resample is a multiset of ``(time, observed)`` pairs, and
    resamples with the same counts of each distinct pair have the same median: scipy runs once
    per distinct count vector (exact, and few on an evaluation grid)."""
    t = np.asarray(times, dtype=float)
    e = np.asarray(observed, dtype=bool)
    pairs, codes = np.unique(np.stack([t, e], axis=1), axis=0, return_inverse=True)

    def median(c, axis=-1):
        c = np.asarray(c, dtype=int)
        counts = (c[..., None] == np.arange(len(pairs))).sum(axis=-2)     # [..., n_pairs]
        flat = counts.reshape(-1, len(pairs))
        uniq, inverse = np.unique(flat, axis=0, return_inverse=True)
        med = np.array([km_median(np.repeat(pairs[:, 0], u), np.repeat(pairs[:, 1] > 0.5, u))
                        for u in uniq])
        return med[inverse.ravel()].reshape(counts.shape[:-1])

    return bootstrap_ci((codes.ravel(),), median, vectorized=True, **kw)


def _success_matrix(runs: list[dict], times) -> np.ndarray:
    """``[n_runs, K]``: each run's success rate at each time (its latest evaluation at or
    before it; 0 before its first). Runs must measure success."""
    times = np.asarray(times, dtype=float)
    out = np.zeros((len(runs), times.size))
    for i, r in enumerate(runs):
        evs = r["evaluations"]
        if not evs:
            continue
        t = np.array([ev["interaction_seconds"] for ev in evs], dtype=float)
        rate = np.array([ev["success_rate"] for ev in evs], dtype=float)
        k = np.searchsorted(t, times, side="right") - 1
        out[i] = np.where(k >= 0, rate[np.maximum(k, 0)], 0.0)
    return out


def _first_reach(times, rates, rate: float) -> np.ndarray:
    """First time ``[...]`` at which ``rates [..., K]`` (over ``times [K]``) reaches ``rate``;
    ``+inf`` if never."""
    hit = np.asarray(rates) >= rate - 1e-12
    t = np.asarray(times, dtype=float)
    if t.size == 0:
        return np.full(hit.shape[:-1], np.inf)
    return np.where(hit.any(axis=-1), t[np.argmax(hit, axis=-1)], np.inf)


def ratio_ci(runs: list[dict], reference_runs: list[dict], rate: float, **kw):
    """Bootstrap interval of the interaction ratio ``t(runs) / t(reference_runs)`` to reach the
    success ``rate`` on their learning curves, the seeds of each agent resampled independently
    (:func:`bootstrap_ci`). A resample in which the agent never reaches the rate has ratio
    ``+inf``; one in which the reference does not either is undefined (``NaN``), and so is the
    interval then. ``(None, None)`` for fewer than two runs of either."""
    runs = _by_seed(r for r in runs if success_measured(r))
    ref = _by_seed(r for r in reference_runs if success_measured(r))
    if len(runs) < 2 or len(ref) < 2:
        return None, None
    times = sorted({ev["interaction_seconds"] for r in runs + ref for ev in r["evaluations"]})
    Ma, Mr = _success_matrix(runs, times), _success_matrix(ref, times)

    def ratio(ia, ir, axis=-1):
        ta = _first_reach(times, Ma[ia.astype(int)].mean(axis=-2), rate)
        tr = _first_reach(times, Mr[ir.astype(int)].mean(axis=-2), rate)
        with np.errstate(invalid="ignore", divide="ignore"):
            return ta / tr

    return bootstrap_ci((np.arange(len(runs)), np.arange(len(ref))), ratio, vectorized=True,
                        **kw)


def _time_to_event_figures(ts: list[tuple[float, bool]]) -> dict:
    """KM quantiles of ``(seconds, observed)`` pairs with the median's bootstrap interval."""
    t = np.array([x[0] for x in ts], dtype=float)
    e = np.array([x[1] for x in ts], dtype=bool)
    out = km_quantiles(t, e)
    out["median_ci"] = list(km_median_ci(t, e)) if out["n_events"] \
        else [math.inf, math.inf] if t.size >= 2 else [None, None]
    return out


def aggregate(runs: list[dict], threshold: float = SUCCESS_THRESHOLD) -> dict:
    """Run records -> ``{agent: figures over its seeds}`` (see the module docstring).

    Beside the figures over the runs that have them (``first_success_seconds``: solved runs
    only), ``success_rate_ci`` and ``J_mean_ci`` (bootstrap intervals over seeds) and
    ``time_to_first_success``: ``{convention: KM median, q25, q75, n, n_events, budget,
    median_ci}`` with failures censored at their budget (``None`` when success is not
    measured)."""
    out = {}
    for agent in sorted({r["agent"] for r in runs}, key=_agent_order):
        mine = _by_seed(r for r in runs if r["agent"] == agent)
        rs = [run_summary(r, threshold) for r in mine]
        measured = [s for s in rs if s["success_measured"]]
        # a run without any evaluation (it failed before the first) counts as a failure
        rates = [0.0 if s["final_success_rate"] is None else s["final_success_rate"]
                 for s in measured]
        finals = [s["final_J"] for s in rs if s["final_J"] is not None]
        out[agent] = {
            "n_runs": len(rs),
            "n_errors": sum(1 for r in mine if r.get("error")),
            "success_measured": bool(measured),
            "success_rate": float(np.mean(rates)) if rates else None,
            "runs_solved": float(np.mean([s["first_success_seconds"] is not None
                                          for s in measured])) if measured else None,
            "J": _quartiles(s["final_J"] for s in rs),
            "completion_time": _quartiles(s["final_completion_time"] for s in rs),
            "first_success_seconds": _quartiles(s["first_success_seconds"] for s in rs),
            "trials_to_first_success": _quartiles(s["trials_to_first_success"] for s in rs),
            "interaction_seconds": _quartiles(s["interaction_seconds"] for s in rs),
            "wall_seconds": _quartiles(s["wall_seconds"] for s in rs),
            "success_rate_ci": list(bootstrap_ci((rates,), _mean, vectorized=True))
            if rates else [None, None],
            "J_mean_ci": list(bootstrap_ci((finals,), _mean, vectorized=True))
            if finals else [None, None],
            "time_to_first_success": {
                c: _time_to_event_figures([s["time_to_success"][c] for s in measured])
                for c in CONVENTIONS} if measured else None,
        }
    return out


def _by_seed(runs) -> list[dict]:
    """Runs in seed order (then key): the bootstrap resamples positions, so the intervals do
    not depend on the order the records were read in."""
    return sorted(runs, key=lambda r: (int(r["seed"]), str(r.get("key", ""))))


def _agent_order(name: str):
    return (not name.startswith("pilco"), name)


def learning_curve(runs: list[dict]) -> dict:
    """Runs of *one* agent -> ``{"seconds" [K], "success_rate" [K], "J_median" [K],
    "J_q25" [K], "J_q75" [K]}`` at every time one of the runs was evaluated; the success
    rates are ``None`` if none of the runs measures success."""
    if not runs:
        raise ValueError("runs must not be empty")
    measured = [r for r in runs if success_measured(r)]
    times = sorted({ev["interaction_seconds"] for r in runs for ev in r["evaluations"]})
    rate = ([float(x) for x in _success_matrix(measured, times).mean(axis=0)] if measured
            else [None] * len(times))
    med, q25, q75 = [], [], []
    for t in times:
        J = []
        for r in runs:
            latest = [ev for ev in r["evaluations"] if ev["interaction_seconds"] <= t]
            if latest:
                J.append(latest[-1]["J_mean"])
        qs = _quartiles(J)
        med.append(qs["median"]), q25.append(qs["q25"]), q75.append(qs["q75"])
    return {"seconds": times, "success_rate": rate, "J_median": med, "J_q25": q25,
            "J_q75": q75}


def seconds_to_reach(curve: dict, rate: float):
    """First time (s of interaction) the curve's success rate reaches ``rate``; ``None`` if
    never."""
    r = np.array([-1.0 if x is None else x for x in curve["success_rate"]], dtype=float)
    t = float(_first_reach(curve["seconds"], r, float(rate)))
    return None if math.isinf(t) else t


def interaction_ratio(curves: dict, reference: str, rate: float | None = None) -> dict:
    """For every agent: seconds of interaction to reach ``rate`` (default: the reference's
    final success rate) and the ratio to the reference's seconds.

    An agent that never reaches it gets ``seconds = None`` and, as a bound, ``ratio_above``: the
    longest interaction it was evaluated at over the reference's seconds (reaching the rate
    would take more than that); ``best_rate`` is the highest rate its curve reached.
    """
    ref = curves[reference]
    target = (ref["success_rate"][-1] if ref["success_rate"] else None) if rate is None \
        else float(rate)
    reachable = target is not None and target > 0
    ref_t = seconds_to_reach(ref, target) if reachable else None
    out = {}
    for name, c in curves.items():
        t = seconds_to_reach(c, target) if reachable else None
        longest = float(c["seconds"][-1]) if c["seconds"] else None
        rates = [r for r in c["success_rate"] if r is not None]
        out[name] = {"target_rate": target, "seconds": t,
                     "ratio": (t / ref_t) if (t is not None and ref_t) else None,
                     "best_rate": float(max(rates)) if rates else None,
                     "max_seconds": longest,
                     "ratio_above": (longest / ref_t) if (t is None and ref_t and longest)
                     else None}
    return out


#: the legend under every table with these statistics
CENSORED_LEGEND = (
    f"Success rate and mean final J with [{CI_LEVEL:.0%} CI]: percentile bootstrap over seeds "
    f"({N_RESAMPLES} resamples, seed {BOOTSTRAP_SEED}). Interaction to the first successful "
    "evaluation: Kaplan-Meier median [its bootstrap CI] (IQR: q25–q75) over *all* runs, a run "
    "that never succeeded (or ended with an error) censored at its last evaluation (its "
    "budget; 0 if it had none); '>B' = not reached within the longest run's B s. 'learned "
    "from': the data the successful policy was trained on; 'with trial': plus its own trial "
    "(PILCO; the same for SB3).")


def _fmt_time(x, budget, spec) -> str:
    """A time or, for ``None``/``+inf`` (not reached), ``>budget``."""
    if x is None or (isinstance(x, float) and math.isinf(x)):
        return f">{fmt(budget, '.0f')}" if budget is not None else "-"
    return format(x, spec)


def ci_cell(point, ci, spec: str = ".2f", none: str = "-") -> str:
    """``point [low, high]`` (``point`` alone without an interval; ``+inf`` ends as ``∞``)."""
    if point is None:
        return none
    if not ci or ci[0] is None:
        return format(point, spec)
    ends = ["∞" if math.isinf(v) else format(v, spec) for v in ci]
    return f"{format(point, spec)} [{ends[0]}, {ends[1]}]"


def km_cell(km: dict | None, spec: str = ".1f", none: str = "not measured") -> str:
    """A :func:`aggregate` ``time_to_first_success`` entry -> ``median [CI low, high]
    (q25–q75)``, unreached quantiles and interval ends as ``>budget``."""
    if km is None:
        return none
    if km["n"] == 0:
        return "-"
    b = km["budget"]
    lo, hi = km.get("median_ci") or (None, None)
    ci = "" if lo is None else f" [{_fmt_time(lo, b, spec)}, {_fmt_time(hi, b, spec)}]"
    return (f"{_fmt_time(km['median'], b, spec)}{ci} "
            f"({_fmt_time(km['q25'], b, spec)}–{_fmt_time(km['q75'], b, spec)})")


def fmt(x, spec: str = ".2f", none: str = "-") -> str:
    """Format a number for a table (``None``/NaN as ``none``)."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return none
    return format(x, spec)
