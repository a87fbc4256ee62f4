"""The thesis' assessment (chapter 4) by one call: :func:`reproduce` (``pilco-agent reproduce``).

Runs PILCO with each chosen dynamics model for ``iterations`` learning iterations (``P = 10``
in the thesis) and the chosen SB3 agents for their step budget, ``trials`` seeds each, through
the harness (:mod:`~pilco_agent.harness.experiment`, resumable results in
``OUT/results.jsonl``), then writes into ``OUT``:

* ``table_4_1.md``: model error against the true phase portrait at ``u = 0`` after the first
  and the last iteration (mean and std over the grid per state component, averaged over runs);
* ``fig_4_1_true_phase_portrait.png``, ``fig_4_2_phase_portraits_P1.png``,
  ``fig_4_3_phase_errors_P1.png``, ``fig_4_4_phase_portraits_P{P}.png``,
  ``fig_4_5_phase_errors_P{P}.png`` (the first seed's models);
* ``logdet_{model}_u{u}.png`` for ``u = 0, -2.5, 1.25``, panels after iterations 1, P/2, P
  (figures 4.6-4.8 for the GP, 4.9-4.11 for the BNN);
* ``table_4_2.md``: success rate, completion time, interaction to the first success and
  cumulative cost per agent, SB3 agents with their interaction budget, and the interaction
  every agent needed to reach the GP agent's success rate, as a ratio to the GP's;
* ``cost_trajectories_{model}.png`` (figures 4.12-4.13): first and last predicted cost with
  2-sigma bands against the real trial;
* ``learning_curves.png`` and ``report.md`` (everything next to the thesis' numbers);
* ``ablation.md`` when ablation variants are given (``ablations``: a model with one setting
  changed, run on the same seeds and paired with it by seed).
"""
from __future__ import annotations

import json
import math
import os

import numpy as np

from pilco_agent import registry
from pilco_agent.agent.state import check_setting
from pilco_agent.harness.agents import PILCO_PREFIX, SB3_KINDS, is_pilco
from pilco_agent.harness.experiment import PILCO_REVISION, AgentSpec, Experiment, run_experiment
from pilco_agent.harness.metrics import (
    CENSORED_LEGEND,
    aggregate,
    bootstrap_ci,
    ci_cell,
    fmt,
    interaction_ratio,
    km_cell,
    learning_curve,
    ratio_ci,
    run_summary,
    seconds_to_reach,
    time_to_success,
)

#: reproduction groups of models: the thesis' BNN is run with both PBP propagations
MODEL_GROUPS = {"pbp": ("pbp-diagonal", "pbp-full")}
SB3_NAMES = SB3_KINDS
#: success rates below the GP's final one at which the interaction ratios are also given
RATIO_RATES = (0.9, 0.5)

#: thesis table 4.1 (x = angular-velocity component, y = angle component; see report)
THESIS_TABLE_4_1 = {
    ("GP", 1): (-0.2175, 0.0038, 0.2386, 0.0309),
    ("GP", 10): (-0.0219, -0.0035, 0.0327, 0.0057),
    ("BNN", 1): (0.1780, 0.0115, 0.7616, 0.1064),
    ("BNN", 10): (-0.0828, -0.0116, 0.6141, 0.0935),
}
#: thesis table 4.2: success rate, T (s), J
THESIS_TABLE_4_2 = {"GP": (1.0, 8.19, 15.02), "BNN": (0.74, 24.21, 23.76)}
THESIS_FIG = {"gp": ("4.6", "4.7", "4.8", "4.12"), "pbp": ("4.9", "4.10", "4.11", "4.13")}


def _thesis_name(model: str):
    return "GP" if model == "gp" else "BNN" if model.startswith("pbp") else None


def model_names() -> list[str]:
    """The names ``models`` accepts: every dynamics alias of :mod:`pilco_agent.registry`; a
    :data:`MODEL_GROUPS` name stands for its members instead (``pbp``: both propagations)."""
    return sorted(set(registry.names("dynamics")) | set(MODEL_GROUPS))


def parse_models(models) -> list[str]:
    """``"gp,pbp"`` or a list -> PILCO model labels (registry dynamics aliases; ``pbp`` means
    both propagations)."""
    items = models.split(",") if isinstance(models, str) else list(models)
    known = model_names()
    out = []
    for m in (x.strip() for x in items):
        if not m:
            continue
        if m not in known:
            raise ValueError(f"unknown model {m!r}; choose from {known}")
        out += [x for x in MODEL_GROUPS.get(m, (m,)) if x not in out]
    return out


def parse_sb3(names) -> list[str]:
    items = names.split(",") if isinstance(names, str) else list(names)
    out = [x.strip() for x in items if x.strip()]
    for x in out:
        if x not in SB3_NAMES:
            raise ValueError(f"unknown SB3 agent {x!r}; choose from {list(SB3_NAMES)}")
    return out


def parse_ablations(specs) -> list[tuple[str, str, object]]:
    """``["MODEL:SETTING=VALUE", ...]`` (or ``(model, setting, value)`` tuples) ->
    ``[(model, setting, value)]``: a PILCO model run with one agent setting changed (the value
    read as JSON, else as a word, and checked as the setting)."""
    out = []
    for spec in specs or ():
        if isinstance(spec, str):
            model, sep, rest = spec.partition(":")
            setting, eq, text = rest.partition("=")
            if not (sep and eq and model.strip() and setting.strip() and text.strip()):
                raise ValueError(f"an ablation is MODEL:SETTING=VALUE (e.g. gp:opt_restarts=0), "
                                 f"got {spec!r}")
            try:
                value = json.loads(text)
            except json.JSONDecodeError:
                value = text.strip()
            model, setting = model.strip(), setting.strip()
        else:
            model, setting, value = spec
        out.append((model, setting, check_setting(setting, value)))
    return out


def ablation_label(model: str, setting: str, value) -> str:
    """The label of an ablation variant, e.g. ``gp-opt_restarts-0``."""
    return f"{model}-{setting}-{value if isinstance(value, str) else json.dumps(value)}"


def snapshot_iterations(P: int) -> list[int]:
    return sorted({1, math.ceil(P / 2), int(P)})


def _per_agent(values, what, labels, check) -> dict:
    """``{label: value}`` overrides, checked: every label is an agent of the experiment."""
    out = {}
    for label, v in dict(values or {}).items():
        if label not in labels:
            raise ValueError(f"{what} names {label!r}, which is not an agent of this "
                             f"assessment ({', '.join(labels)})")
        out[label] = check(label, v)
    return out


def _positive_int(what):
    def check(label, v):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{what} of {label!r} must be a positive integer, got {v!r}")
        return int(v)
    return check


def build_experiment(trials=3, models="gp,pbp,cp", sb3="sac,td3,ppo", iterations=10,
                     sb3_budget=20_000, eval_every=None, eval_episodes=10, pilco_kwargs=None,
                     dynamics_kwargs=None, sb3_kwargs=None, first_seed=0, grid=None,
                     eval_seed=10_000, sb3_trials=None, agent_trials=None, sb3_budgets=None,
                     pilco_revision=PILCO_REVISION, ablations=None):
    """The :class:`Experiment` of :func:`reproduce` (see there for the arguments)."""
    dynamics_kwargs = dict(dynamics_kwargs or {})
    sb3_kwargs = dict(sb3_kwargs or {})
    pilco_labels, sb3_labels = parse_models(models), parse_sb3(sb3)
    if isinstance(first_seed, bool) or not isinstance(first_seed, (int, np.integer)) \
            or first_seed < 0:
        raise ValueError(f"first_seed must be a non-negative integer, got {first_seed!r}")
    first_seed = int(first_seed)
    variants = parse_ablations(ablations)
    for model, _, _ in variants:
        if model not in pilco_labels:
            raise ValueError(f"an ablation varies {model!r}, which is not a model of this "
                             f"assessment ({', '.join(pilco_labels) or 'none'})")
    variant_labels = [ablation_label(*v) for v in variants]
    counts = _per_agent(agent_trials, "agent_trials",
                        pilco_labels + sb3_labels + variant_labels,
                        _positive_int("the number of seeds"))
    budgets = _per_agent(sb3_budgets, "sb3_budgets", sb3_labels,
                         _positive_int("the SB3 budget"))

    def seeds_of(label, default):
        n = counts.get(label, default)
        return None if n is None else range(first_seed, first_seed + int(n))

    agents = []
    for label in pilco_labels:
        kw = dict(pilco_kwargs or {})
        dk = dict(kw.pop("dynamics_kwargs", {}))
        for key in ("pbp", label):          # "pbp" settings apply to both propagations
            if key in dynamics_kwargs and (key == label or label.startswith("pbp")):
                dk.update(dynamics_kwargs[key])
        if dk:
            kw["dynamics_kwargs"] = dk
        agents.append(AgentSpec(PILCO_PREFIX + label, kw, n_iterations=int(iterations),
                                name=label, seeds=seeds_of(label, None)))
    base = {a.label: a for a in agents}
    for (model, setting, value), label in zip(variants, variant_labels, strict=True):
        agents.append(AgentSpec(base[model].kind, {**base[model].kwargs, setting: value},
                                n_iterations=int(iterations), name=label,
                                seeds=seeds_of(label, None), variant_of=model))
    for name in sb3_labels:
        agents.append(AgentSpec(name, dict(sb3_kwargs.get(name, {})),
                                budget=budgets.get(name, int(sb3_budget)),
                                eval_every=None if eval_every is None else int(eval_every),
                                seeds=seeds_of(name, sb3_trials)))
    if not agents:
        raise ValueError("nothing to run: give at least one model or SB3 agent")
    return Experiment(agents, seeds=range(first_seed, first_seed + int(trials)),
                      eval_episodes=eval_episodes, eval_every=eval_every, eval_seed=eval_seed,
                      diagnostics=tuple(snapshot_iterations(iterations)), diagnostics_grid=grid,
                      pilco_revision=pilco_revision)


def reproduce(out_dir, trials=3, models="gp,pbp,cp", sb3="sac,td3,ppo", iterations=10,
              sb3_budget=20_000, eval_every=None, eval_episodes=10, pilco_kwargs=None,
              dynamics_kwargs=None, sb3_kwargs=None, backend="joblib", n_jobs=2,
              scheduler=None, client=None, progress=True, grid=None,
              eval_seed=10_000, sb3_trials=None, report_only=False, first_seed=0,
              agent_trials=None, sb3_budgets=None, pilco_revision=PILCO_REVISION,
              ablations=None) -> dict:
    """Run (or resume) the assessment and write every table, figure and the report.

    ``trials`` seeds per agent (``first_seed``, ``first_seed + 1``, ...; choose seeds no
    default was tuned on); ``agent_trials``: ``{label: seeds}`` for single agents (e.g.
    ``{"gp": 100}``, the thesis' count, beside 20 for the others); ``models``: PILCO
    dynamics, aliases of :mod:`pilco_agent.registry` (``gp``, ``pbp-full``, ``pbp-diagonal``,
    ``cp``, ...; ``pbp`` here means both propagations); ``sb3``: SB3 kinds (``sac``, ``td3``,
    ``ppo``, ``tqc``, ``crossq``, ``sac-hur``);
    ``iterations``: PILCO's ``P``; ``sb3_budget``: SB3 env steps, ``sb3_budgets``
    ``{label: steps}`` for single SB3 agents (e.g. a high-update-ratio agent whose every step
    costs 20 updates); ``eval_every``: ``None``
    (default) evaluates every agent on the common grid
    (:func:`~pilco_agent.harness.evaluation.eval_grid`), ``N`` the SB3 agents every ``N``
    steps and PILCO after every trial (the schedule of the records before the grid);
    ``pilco_kwargs``: PilcoAgent overrides for every model;
    ``dynamics_kwargs``: ``{model: kwargs}``; ``sb3_kwargs``: ``{name: kwargs}``;
    ``sb3_trials``: seeds per SB3 agent (default ``trials``; SB3 runs cost far more wall clock
    than PILCO's on a small machine); ``report_only``: run nothing, write the outputs from the
    runs already in ``OUT/results.jsonl`` (the report says how many of the planned runs are
    missing; e.g. while a sweep is still running, or to join sweeps run agent by agent);
    ``ablations``: ``["MODEL:SETTING=VALUE", ...]`` (e.g. ``"gp:opt_restarts=0"``), each a
    variant of a model with one agent setting changed, labelled ``MODEL-SETTING-VALUE``, run
    on the first ``trials`` seeds (or its ``agent_trials``) and reported in ``ablation.md``
    paired with its model by seed (not in tables 4.1-4.2 or the figures).
    Returns ``{"files": [...], "aggregate": ..., "runs": [...]}``.
    """
    os.makedirs(out_dir, exist_ok=True)
    exp = build_experiment(trials, models, sb3, iterations, sb3_budget, eval_every,
                           eval_episodes, pilco_kwargs, dynamics_kwargs, sb3_kwargs, grid=grid,
                           eval_seed=eval_seed, sb3_trials=sb3_trials, first_seed=first_seed,
                           agent_trials=agent_trials, sb3_budgets=sb3_budgets,
                           pilco_revision=pilco_revision, ablations=ablations)
    results = os.path.join(out_dir, "results.jsonl")
    runs = run_experiment(exp, results, backend=backend, n_jobs=n_jobs, scheduler=scheduler,
                          client=client, progress=progress,
                          max_runs=0 if report_only else None)
    if not runs:
        raise ValueError(f"report_only: {results} holds no finished run of this experiment "
                         "(same agents, settings and seeds); run it first")
    return write_outputs(out_dir, runs, exp, iterations, progress=progress)


def _iter_bar(items, desc, progress):
    if not progress:
        return items
    from tqdm.auto import tqdm
    return tqdm(items, desc=desc, unit="fig")


def write_outputs(out_dir, runs, exp, iterations, progress=True) -> dict:
    """Tables, figures and ``report.md`` from finished run records."""
    from pilco_agent.harness import plots
    from pilco_agent.harness.diagnostics import grid_states

    P = int(iterations)
    files = []

    def path(name):
        p = os.path.join(out_dir, name)
        files.append(p)
        return p

    pilco_labels, sb3_labels = _main_labels(exp)
    by_agent = {a.label: [r for r in runs if r["agent"] == a.label] for a in exp.agents}

    # ---- the tables (written after the figures, as before)
    t41, t42, ratio_md, agg = tables(runs, exp, P)
    with open(path("table_4_1.md"), "w") as fh:
        fh.write(t41 + "\n")

    # ---- figures 4.1-4.11 from the first seed's grids
    first = {m: next((r for r in by_agent[m] if r.get("diagnostics")
                      and "true_u0" in r["diagnostics"]), None) for m in pilco_labels}
    figs = []
    sample = next((r for r in first.values() if r is not None), None)
    if sample is not None:
        diag = sample["diagnostics"]
        th, om, _ = grid_states(diag["grid"])
        true0 = np.asarray(diag["true_u0"])
        figs.append(("fig_4_1_true_phase_portrait.png", lambda p: plots.plot_phase_portraits(
            th, om, {"true dynamics, u = 0": true0}, p, "True phase portrait (u = 0)")))
        for k, (fa, fb) in ((1, ("fig_4_2", "fig_4_3")), (P, ("fig_4_4", "fig_4_5"))):
            learned = {m: np.asarray(r["diagnostics"]["snapshots"][str(k)]["mean_u0"])
                       for m, r in first.items() if r is not None
                       and str(k) in r["diagnostics"]["snapshots"]}
            if not learned:
                continue
            errors = {m: d - true0 for m, d in learned.items()}
            figs.append((f"{fa}_phase_portraits_P{k}.png",
                         lambda p, L=learned, k=k: plots.plot_phase_portraits(
                             th, om, L, p, f"Learned phase portraits (u = 0), P = {k}")))
            figs.append((f"{fb}_phase_errors_P{k}.png",
                         lambda p, E=errors, k=k: plots.plot_phase_portraits(
                             th, om, E, p, f"Error of the learned phase portraits, P = {k}",
                             error=True)))
        for m, r in first.items():
            if r is None:
                continue
            d = r["diagnostics"]
            for u in d["controls"]:
                maps = {f"P = {k}": d["snapshots"][str(k)]["log_det"][repr(float(u))]
                        for k in d["iterations"] if str(k) in d["snapshots"]}
                figs.append((f"logdet_{m}_u{float(u):+.2f}.png",
                             lambda p, M=maps, m=m, u=u: plots.plot_logdet_maps(
                                 th, om, M, p, f"log det Σ of {m}, u = {u}")))
    for m in pilco_labels:
        r = first.get(m) or next((x for x in by_agent[m] if x.get("diagnostics")), None)
        if r is not None and r["diagnostics"].get("cost_initial"):
            d = r["diagnostics"]
            figs.append((f"cost_trajectories_{m}.png",
                         lambda p, d=d, m=m: plots.plot_cost_trajectories(
                             d["cost_initial"], d["cost_final"], p,
                             f"Initial and final predicted cost, {m}")))
    curves = {a: learning_curve(by_agent[a]) for a in pilco_labels + sb3_labels if by_agent[a]}
    figs.append(("learning_curves.png", lambda p: plots.plot_learning_curves(
        curves, p, "Success rate and J against seconds of interaction")))
    for name, draw in _iter_bar(figs, "figures", progress):
        draw(path(name))

    with open(path("table_4_2.md"), "w") as fh:
        fh.write(t42 + "\n\n" + ratio_md + "\n")
    ablation_md = ablation_table(runs, exp)
    if ablation_md:
        with open(path("ablation.md"), "w") as fh:
            fh.write(ablation_md + "\n")

    report = _report(t41, t42, ratio_md, files, exp, P, runs, _missing_runs(exp, runs),
                     ablation_md)
    with open(path("report.md"), "w") as fh:
        fh.write(report)
    return {"files": files, "aggregate": agg, "runs": runs}


def tables(runs, exp, iterations) -> tuple[str, str, str, dict]:
    """``(table 4.1, table 4.2, ratio table, aggregate)`` (markdown strings and the
    :func:`~pilco_agent.harness.metrics.aggregate` dict) from finished run records, exactly as
    :func:`write_outputs` writes them; no figures (tests recompute the committed tables)."""
    P = int(iterations)
    pilco_labels, sb3_labels = _main_labels(exp)
    by_agent = {a: [r for r in runs if r["agent"] == a] for a in pilco_labels + sb3_labels}
    t41 = _table_4_1(by_agent, pilco_labels, P)
    agg = aggregate(runs)
    t42 = _table_4_2(agg, exp, pilco_labels, sb3_labels, P)
    curves = {a: learning_curve(rs) for a, rs in by_agent.items() if rs}
    ratio_md = _ratio_md(curves, runs_by_agent=by_agent) if "gp" in curves else ""
    best = _best_model_free_md(curves, by_agent, pilco_labels, sb3_labels)
    if best:
        ratio_md += ("\n\nAgainst the best model-free agent at each rate (the one that reaches "
                     "it with the least interaction; picked on these seeds, which flatters "
                     "it):\n\n" + best)
    return t41, t42, ratio_md, agg


def _main_labels(exp) -> tuple[list[str], list[str]]:
    """``(PILCO labels, SB3 labels)`` of the agents that are not ablation variants."""
    main = [a for a in exp.agents if a.variant_of is None]
    return ([a.label for a in main if is_pilco(a.kind)],
            [a.label for a in main if not is_pilco(a.kind)])


def ablation_table(runs, exp) -> str:
    """Markdown table of every ablation variant against its model on the seeds both have
    (paired): success rate, Kaplan-Meier median interaction to the first success (learned
    from; failures censored), final J, the paired difference of final J (variant - model)
    with a bootstrap interval over seeds, and on how many seeds the variant's first success
    came later (or never) / earlier than the model's. ``""`` without variants."""
    variants = [a for a in exp.agents if a.variant_of is not None]
    if not variants:
        return ""
    rows = ["| variant | of | paired seeds | success rate [95% CI] | KM median s to first "
            "success [95% CI] (IQR) | J mean [95% CI] | the model's success rate / KM median "
            "/ J mean on these seeds | J difference (variant - model) [95% CI] | first success "
            "later or never / earlier / same |", "|---|---|---|---|---|---|---|---|---|"]
    for v in variants:
        mine = {r["seed"]: r for r in runs if r["agent"] == v.label}
        theirs = {r["seed"]: r for r in runs if r["agent"] == v.variant_of}
        seeds = sorted(set(mine) & set(theirs))
        if not seeds:
            rows.append(f"| {v.label} | {v.variant_of} | 0 | - | - | - | - | - | - |")
            continue
        agg = aggregate([mine[s] for s in seeds] + [theirs[s] for s in seeds])
        a, b = agg[v.label], agg[v.variant_of]
        diffs = []
        later = earlier = same = 0
        for s in seeds:
            jv, jb = run_summary(mine[s])["final_J"], run_summary(theirs[s])["final_J"]
            if jv is not None and jb is not None:
                diffs.append(jv - jb)
            tv, ov = time_to_success(mine[s])
            tb, ob = time_to_success(theirs[s])
            tv, tb = (tv if ov else math.inf), (tb if ob else math.inf)
            later, earlier, same = (later + (tv > tb), earlier + (tv < tb), same + (tv == tb))
        d_mean = float(np.mean(diffs)) if diffs else None
        d_ci = bootstrap_ci((diffs,), np.mean, vectorized=True) if diffs else None
        km_a = (a["time_to_first_success"] or {}).get("learned")
        km_b = (b["time_to_first_success"] or {}).get("learned")
        rows.append(
            f"| {v.label} | {v.variant_of} | {len(seeds)} | "
            f"{ci_cell(a['success_rate'], a['success_rate_ci'], none='not measured')} | "
            f"{km_cell(km_a)} | {ci_cell(a['J']['mean'], a['J_mean_ci'])} | "
            f"{fmt(b['success_rate'])} / {km_cell(km_b)} / {fmt(b['J']['mean'])} | "
            f"{ci_cell(d_mean, d_ci, spec='+.2f')} | {later} / {earlier} / {same} |")
    return "\n".join(rows)


def _table_4_1(by_agent, labels, P) -> str:
    rows = [("| model | mean err Δω | mean err Δθ | std Δω | std Δθ | runs | thesis mean Δω / Δθ "
            "| thesis std Δω / Δθ |"), "|---|---|---|---|---|---|---|---|"]
    for m in labels:
        for k in sorted({1, P}):
            stats = [r["diagnostics"]["snapshots"][str(k)]["error"] for r in by_agent[m]
                     if r.get("diagnostics") and str(k) in r["diagnostics"]["snapshots"]]
            if not stats:
                continue
            mean = np.mean([s["mean"] for s in stats], axis=0)
            std = np.mean([s["std"] for s in stats], axis=0)
            th = THESIS_TABLE_4_1.get((_thesis_name(m), k))
            ref = (f"{th[0]:.4f} / {th[1]:.4f} | {th[2]:.4f} / {th[3]:.4f}" if th else "- | -")
            rows.append(f"| {m} (P={k}) | {mean[0]:.4f} | {mean[1]:.4f} | {std[0]:.4f} | "
                        f"{std[1]:.4f} | {len(stats)} | {ref} |")
    return "\n".join(rows)


def _table_4_2(agg, exp, pilco_labels, sb3_labels, P) -> str:
    specs = {a.label: a for a in exp.agents}
    rows = [("| agent | interaction budget | runs | success rate [95% CI] | completion time in "
             "episode (median) | KM median s to first success [95% CI] (IQR), learned from | "
             "KM median s to first success [95% CI] (IQR), with trial | runs solved | "
             "training episodes before it (median, solved runs) | J mean [95% CI] | "
             "J (median [q25, q75]) | wall clock per run (median) | thesis success / T / J |"),
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for m in pilco_labels + sb3_labels:
        if m not in agg:
            continue
        a = agg[m]
        s = specs[m]
        budget = (f"P = {P} iterations ({fmt(a['interaction_seconds']['median'], '.1f')} s)"
                  if m in pilco_labels else f"{s.budget} steps "
                  f"({fmt(a['interaction_seconds']['median'], '.0f')} s)")
        km = a["time_to_first_success"] or {}
        J = a["J"]
        th = THESIS_TABLE_4_2.get(_thesis_name(m)) if m in pilco_labels else None
        ref = f"{th[0]:.2f} / {th[1]:.2f} s / {th[2]:.2f}" if th else "-"
        rows.append(
            f"| {m} | {budget} | {_runs_cell(a)} | "
            f"{ci_cell(a['success_rate'], a['success_rate_ci'], none='not measured')} | "
            f"{fmt(a['completion_time']['median'], '.2f')} s | "
            f"{km_cell(km.get('learned'))} | {km_cell(km.get('with_trial'))} | "
            f"{fmt(a['runs_solved'])} | "
            f"{fmt(a['trials_to_first_success']['median'], '.0f')} | "
            f"{ci_cell(J['mean'], a['J_mean_ci'])} | "
            f"{fmt(J['median'])} [{fmt(J['q25'])}, {fmt(J['q75'])}] | "
            f"{fmt(a['wall_seconds']['median'], '.0f')} s | {ref} |")
    return "\n".join(rows) + "\n\n" + CENSORED_LEGEND


def _runs_cell(a) -> str:
    return f"{a['n_runs']}" + (f" ({a['n_errors']} ended by an error)" if a["n_errors"] else "")


def _ratio_md(curves, reference="gp", runs_by_agent=None) -> str:
    """The ratio table at the reference's final success rate and the lower ``RATIO_RATES``;
    with ``runs_by_agent`` (``{agent: runs}``) a bootstrap interval per agent at the fixed
    rates (:func:`~pilco_agent.harness.metrics.ratio_ci`; the reference's final rate is a
    property of the same seeds, so it gets none)."""
    final = curves[reference]["success_rate"][-1]
    lower = [r for r in RATIO_RATES if r < final - 1e-9]
    sets = [interaction_ratio(curves, reference)]
    for rate in lower:
        ratios = interaction_ratio(curves, reference, rate=rate)
        if runs_by_agent is not None:
            for name, r in ratios.items():
                if name == reference:    # its ratio is 1 by definition
                    continue
                r["ci"] = ratio_ci(runs_by_agent.get(name, []),
                                   runs_by_agent.get(reference, []), rate)
        sets.append(ratios)
    return _ratio_table(*sets)


def _best_model_free_md(curves, runs_by_agent, pilco_labels, sb3_labels,
                        reference="gp") -> str:
    """Against the strongest alternative a user would pick: at the reference's final success
    rate and the lower :data:`RATIO_RATES`, the model-free agent that reaches the rate with the
    least interaction, and its interaction over each PILCO agent's, with a bootstrap
    interval (:func:`~pilco_agent.harness.metrics.ratio_ci`, the seeds of both agents
    resampled; the best agent is picked on the same seeds, which flatters it; none for the
    reference at its own final rate, a property of the same seeds). If no
    model-free agent reaches the rate, the one evaluated longest gives a lower bound."""
    sb3 = [a for a in sb3_labels if a in curves]
    pilco = [a for a in pilco_labels if a in curves]
    if not sb3 or not pilco or reference not in curves:
        return ""
    final = curves[reference]["success_rate"][-1]
    if final is None:
        return ""
    rows = ["| target success rate | best model-free agent | its interaction | PILCO agent | "
            "PILCO's interaction | ratio (model-free / PILCO) | ratio 95% CI (seeds "
            "resampled) |", "|---|---|---|---|---|---|---|"]
    for rate in [final] + [r for r in RATIO_RATES if r < final - 1e-9]:
        reach = {a: seconds_to_reach(curves[a], rate) for a in sb3}
        reached = [a for a in sb3 if reach[a] is not None]
        if reached:
            best = min(reached, key=lambda a: (reach[a], sb3.index(a)))
            best_text = f"{reach[best]:.1f} s"
        else:
            best = max(sb3, key=lambda a: (curves[a]["seconds"][-1], -sb3.index(a)))
            best_text = f"not reached in {curves[best]['seconds'][-1]:.0f} s"
        for p in pilco:
            t = seconds_to_reach(curves[p], rate)
            if t is None:
                rows.append(f"| {fmt(rate)} | {best} | {best_text} | {p} | not reached | - | - |")
                continue
            ratio = (fmt(reach[best] / t, ".1f") if reach[best] is not None
                     else f"> {curves[best]['seconds'][-1] / t:.0f}")
            ci = (None, None) if (p == reference and rate == final) else ratio_ci(
                runs_by_agent.get(best, []), runs_by_agent.get(p, []), rate)
            rows.append(f"| {fmt(rate)} | {best} | {best_text} | {p} | {t:.1f} s | {ratio} | "
                        f"{_ci_text(ci)} |")
    return "\n".join(rows)


def _ci_text(ci) -> str:
    """A ratio's interval ``(low, high)`` as ``[low, high]`` (``∞`` for an end at which the
    agent does not reach the rate; ``-`` without an interval)."""
    if not ci or ci[0] is None or math.isnan(ci[0]):
        return "-"
    return "[" + ", ".join("∞" if math.isinf(v) else f"{v:.1f}" for v in ci) + "]"


def _ratio_table(*ratio_sets) -> str:
    """One row per agent and target rate (:func:`interaction_ratio` results, one per rate; an
    entry's ``"ci"``, if any, is the ratio's bootstrap interval, ``∞`` for an end at which the
    agent does not reach the rate)."""
    rows = ["| agent | target success rate | interaction to reach it | ratio to GP "
            "| best success rate reached | ratio 95% CI (seeds resampled) |",
            "|---|---|---|---|---|---|"]
    for name, r in ((n, r) for ratios in ratio_sets for n, r in ratios.items()):
        if r["seconds"] is not None:
            reach, ratio = f"{r['seconds']:.1f} s", fmt(r["ratio"], ".1f")
        else:
            reach = (f"not reached in {r['max_seconds']:.0f} s" if r.get("max_seconds")
                     else "not reached")
            ratio = f"> {r['ratio_above']:.0f}" if r.get("ratio_above") else "-"
        rows.append(f"| {name} | {fmt(r['target_rate'])} | {reach} | {ratio} | "
                    f"{fmt(r.get('best_rate'))} | {_ci_text(r.get('ci'))} |")
    return "\n".join(rows)


def _missing_runs(exp, runs) -> dict:
    """``{agent label: [seeds]}`` of the planned runs without a record."""
    have = {r["key"] for r in runs}
    missing = {}
    for t in exp.tasks():
        if t["key"] not in have:
            missing.setdefault(t["agent"], []).append(t["seed"])
    return missing


def _report(t41, t42, ratio_md, files, exp, P, runs, missing=None, ablation_md="") -> str:
    names = [os.path.basename(f) for f in files]
    seeds = exp.seeds
    lines = ["# Reproduction of the thesis' assessment (chapter 4)", ""]
    if missing:
        n_missing = sum(len(v) for v in missing.values())
        lines += [(f"**Partial: {len(runs)} of {len(runs) + n_missing} planned runs are "
                   "finished.** Missing: " + "; ".join(
                       f"{a} seeds {', '.join(map(str, s))}" for a, s in missing.items())
                   + ". Every table and figure below is over the finished runs only; rerun "
                   "the same command without `--report-only` to finish the sweep."), ""]
    lines += [
        (f"{len(runs)} finished runs. Planned: agents "
         f"{', '.join(a.label for a in exp.agents)}; seeds "
        f"{seeds[0]}..{seeds[-1]} ({len(seeds)} per agent"
        + "".join(f"; {a.label}: {len(a.seeds)}" for a in exp.agents if a.seeds is not None)
        + f"); PILCO P = {P} iterations; "
        f"{exp.eval_episodes} seeded evaluation episodes (seed {exp.eval_seed}) "
        + (f"after every PILCO trial and every {exp.eval_every} SB3 steps"
           if exp.eval_every is not None else
           "for every agent at the same interaction times: one point per trial (4 s) up to "
           f"{exp.eval_grid['fine_seconds']:g} s, then every "
           f"{exp.eval_grid['coarse_seconds']:g} s (rounded up to whole trials)")
        + ". Raw records: `results.jsonl`."), "",
        ("Definitions (`pilco_agent.metrics`, `pilco_agent.harness.metrics`): an episode is a "
        "success when the tip stays within 0.2 m of upright for the whole last second; the "
        "completion time is the first time after which it stays there; J is the sum of the "
        "saturating costs over the 40-step (4 s) evaluation episode. An evaluation succeeds when "
        "at least half of its episodes do; the success rate is the mean over runs of the final "
        "evaluation's success fraction."), "",
        "## Table 4.1: model error against the true phase portrait (u = 0)", "",
        ("Error = learned minus true one-step change Δx (dt = 0.1 s) over a 25x25 grid of angle "
        "in [-π/2, 3π/2] and angular velocity in [-8, 8]; per run the mean and standard deviation "
        "over the grid, averaged over runs. The thesis' x̄/ȳ are read as the angular-velocity and "
        "angle components (the larger and the smaller error). The thesis' BNN is compared with "
        "both PBP propagations (the model is the same; only the moment propagation in planning "
        "differs)."), "", t41, "",
        "## Table 4.2: policy performance", "",
        ("The thesis' T̄ (8.19 s for the GP, longer than one 4 s episode) is most plausibly the "
        "interaction time until the task was first completed, so compare it with the "
        "'interaction to first success' column; the within-episode completion time is given too. "
        "Interaction is counted as for an SB3 evaluation: the steps the evaluated policy was "
        "learned from (for PILCO: every trial before the one that policy ran)."),
        "", t42, "", ("Interaction needed to reach the GP agent's final success rate, and the "
        "lower rates 0.9 and 0.5 when the GP's final rate is above them (from the learning "
        "curves over seeds: the mean over runs of each run's latest evaluation; an agent that "
        "never reaches a rate gets a lower bound on its ratio, from the longest interaction it was "
        "evaluated at). At the fixed rates, a 95% percentile bootstrap interval of the ratio, "
        "the seeds of each agent resampled independently (∞: in some resamples the agent "
        "does not reach the rate):"), "", ratio_md, "",
    ]
    if ablation_md:
        lines += [
            "## Ablations", "",
            ("Each variant is a model with one agent setting changed, run on the same seeds and "
             "compared with the model seed by seed (only the seeds both finished); the same "
             "evaluations as above. A first success 'later' includes a variant that never "
             "succeeded where the model did."), "", ablation_md, ""]
    lines += [
        "## Figures", "",
        "log det Σ is the sum of the log latent predictive variances at a point input (exact "
        "for GP and PBP, whose outputs are independent given a point input; an upper bound for "
        "the convolution process). Thesis figures: "
        + "; ".join(f"{m}: {', '.join(v)}" for m, v in THESIS_FIG.items()) + ".", "",
    ]
    lines += [f"- ![{n}]({n})" if n.endswith(".png") else f"- [{n}]({n})" for n in names]
    failed = [r for r in runs if r.get("error")]
    if failed:
        lines += ["", "## Runs that ended with an error", "",
                  "Kept with the evaluations they had (a run without any counts as a failure):",
                  ""]
        lines += [f"- `{r['key']}`: {r['error']}" for r in failed]
    lines.append("")
    return "\n".join(lines)
