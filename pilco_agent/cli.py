"""``pilco-agent``: train, evaluate and compare agents, and reproduce the thesis' assessment.

    pilco-agent train --agent pilco-gp --iterations 10 --out runs/gp
    pilco-agent evaluate runs/gp/pilco-gp_seed0.zip --episodes 10
    pilco-agent compare --agents pilco-gp,sac --seeds 5 --sb3-budget 20000 --out runs/cmp
    pilco-agent reproduce --trials 20 --out runs/thesis

Run ``pilco-agent COMMAND --help`` for every option.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time

DEFAULT_ENV = "pilco/PendulumODE-v0"

DESCRIPTION = """\
pilco-agent: data-efficient model-based RL (PILCO with pluggable dynamics models) and a harness
that measures PILCO and stable-baselines3 agents on the same seeded episodes.

Agent kinds: {kinds}
  (pilco-ALIAS for every dynamics model of pilco_agent.registry; SB3 baselines)
Environment: any registered Gymnasium id (--env, default {default_env}; --env-kwargs JSON
  for its constructor), e.g.
  {env_ids}.
Success: as the environment's TaskSpec declares it, e.g.
  {success};
  an environment without a success measure reports it as "not measured".

Commands:
  train      train one agent; saves the agent (.zip), a trial figure and its evaluations
  evaluate   evaluate a saved agent on seeded episodes
  compare    a sweep: several agents x seeds, in parallel, resumable; summary table + curves
  reproduce  the thesis' chapter 4 on its pendulum: tables 4.1-4.2, figures 4.1-4.13, report.md

Examples:
  pilco-agent train --agent pilco-gp --iterations 10 --out runs/gp
  pilco-agent evaluate runs/gp/pilco-gp_seed0.zip
  pilco-agent compare --agents pilco-gp,sac,ppo --seeds 5 --sb3-budget 20000 --out runs/cmp
  pilco-agent train --env pilco/CartPoleSwingUp-v0 --agent pilco-gp --iterations 15
  pilco-agent reproduce --trials 2 --out runs/thesis-quick
"""


def _description() -> str:
    """The help text with the kinds, the environments and the default env's success measure
    read from the registry and the env's TaskSpec."""
    import gymnasium as gym

    import pilco_agent  # noqa: F401  (registers the environments)
    from pilco_agent.harness.agents import agent_kinds
    from pilco_agent.task import task_spec_of
    ids = sorted(k for k in gym.registry if k.startswith("pilco/"))
    success = "not declared"
    try:
        env = gym.make(DEFAULT_ENV)
        spec = task_spec_of(env)
        env.close()
        if spec is not None and spec.success is not None:
            s = spec.success
            success = f"{DEFAULT_ENV}: " + (s.description or (
                f"goal distance < {s.radius:g} for the last {s.hold_seconds:g} s"))
    except Exception as exc:  # noqa: BLE001 - a help text must not fail
        success = f"{DEFAULT_ENV} could not be made: {type(exc).__name__}"
    return DESCRIPTION.format(kinds=", ".join(agent_kinds()), default_env=DEFAULT_ENV,
                              env_ids=",\n  ".join(ids), success=success)


def _json_arg(text, name):
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"{name} must be JSON, got {text!r}: {exc}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"{name} must be a JSON object, got {text!r}")
    return value


def _kv_json(text):
    """``name=JSON`` -> ``(name, dict)``."""
    name, sep, body = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"expected NAME=JSON, got {text!r}")
    return name.strip(), _json_arg(body, name)


def _kv_positive(text):
    """``name=N`` -> ``(name, N)`` with ``N`` a positive integer."""
    name, sep, body = text.partition("=")
    if not sep or not name.strip():
        raise argparse.ArgumentTypeError(f"expected NAME=N, got {text!r}")
    try:
        value = int(body)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{name.strip()}: expected a positive integer, got "
                                         f"{body!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{name.strip()}: expected a positive integer, got "
                                         f"{value}")
    return name.strip(), value


def parse_seeds(text: str) -> list[int]:
    """``5`` -> 0..4; ``3-7`` -> 3..7; ``0,4,9`` -> those (raises ``ArgumentTypeError``)."""
    try:
        if "," in text:
            return [int(s) for s in text.split(",") if s.strip()]
        if "-" in text[1:]:
            a, b = text.split("-", 1)
            return list(range(int(a), int(b) + 1))
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"seeds: a count (5), a range (3-7) or a list "
                                         f"(0,4,9); got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"seeds count must be >= 1, got {n}")
    return list(range(n))


def seeds_from_tokens(tokens: list[str]) -> list[int]:
    """Seeds of a ``--seeds`` option with ``nargs="+"``: one token as :func:`parse_seeds`
    reads it (``10`` -> 0..9, ``7-9``, ``0,4``), several tokens a list (``7 8 9``)."""
    if len(tokens) == 1:
        return parse_seeds(tokens[0])
    try:
        return [int(t) for t in tokens]
    except ValueError:
        raise argparse.ArgumentTypeError(f"seeds: a count (5), a range (3-7), a list (0,4,9) "
                                         f"or several seeds (0 4 9); got {tokens!r}") from None


def _positive(text):
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return v


def _add_backend(p):
    g = p.add_argument_group("parallel runs")
    g.add_argument("--backend", choices=["joblib", "dask", "serial"], default="joblib",
                   help="joblib processes on this machine (default), a Dask distributed "
                        "cluster (--scheduler), or one after the other")
    g.add_argument("--n-jobs", type=_positive, default=2,
                   help="joblib worker processes (default 2); each runs single-threaded BLAS")
    g.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="Dask scheduler address, e.g. tcp://10.0.0.5:8786 (with --backend dask;"
                        " workers need pilco-agent installed)")


def _add_eval(p, every=True):
    g = p.add_argument_group("evaluation")
    g.add_argument("--eval-episodes", type=_positive, default=10,
                   help="seeded evaluation episodes per evaluation (default 10)")
    g.add_argument("--eval-seed", type=int, default=10_000,
                   help="seed of the evaluation episodes, the same for every agent (default "
                        "10000)")
    if every:
        g.add_argument("--eval-every", type=_positive, default=None, metavar="N",
                       help="default: every agent on the common grid of interaction times "
                            "(one point per trial up to 60 s, then every 20 s rounded up to "
                            "whole trials; pendulum: every 40 steps to 600, then every 200). "
                            "N: SB3 agents every N environment steps and PILCO agents after "
                            "every trial (the schedule of the records made before the grid)")


def _add_env(p):
    p.add_argument("--env", default=DEFAULT_ENV,
                   help=f"registered Gymnasium env id (default {DEFAULT_ENV})")
    p.add_argument("--env-kwargs", type=lambda s: _json_arg(s, "--env-kwargs"), default={},
                   metavar="JSON", help="env constructor keywords as a JSON object, e.g. "
                                        "'{\"max_episode_steps\": 60}'")


def build_parser() -> argparse.ArgumentParser:
    from pilco_agent.harness.agents import SB3_KINDS, agent_kinds
    from pilco_agent.harness.experiment import PILCO_REVISION, PILCO_REVISION_SETTINGS
    from pilco_agent.harness.reproduce import model_names
    AGENT_KINDS = agent_kinds()
    parser = argparse.ArgumentParser(prog="pilco-agent", description=_description(),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more log output (-v: info, -vv: debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    # ---- train
    p = sub.add_parser("train", help="train one agent, save it and its trial figure",
                       description="Train one agent on the environment and save the agent "
                                   "(OUT/KIND_seedS.zip), a figure of a trial and the "
                                   "evaluations after training (OUT/KIND_seedS_eval.json).")
    p.add_argument("--agent", choices=AGENT_KINDS, default="pilco-gp",
                   help="agent kind (default pilco-gp)")
    _add_env(p)
    p.add_argument("--seed", type=int, default=0, help="seed of the agent (default 0)")
    p.add_argument("--budget", type=_positive, default=None,
                   help="environment steps to train (PILCO: whole trials until reached; "
                        "default: PILCO 10 iterations, SB3 20000 steps)")
    p.add_argument("--iterations", type=_positive, default=None,
                   help="PILCO: learning iterations (wins over --budget)")
    p.add_argument("--kwargs", type=lambda s: _json_arg(s, "--kwargs"), default={},
                   help='agent settings as JSON, e.g. \'{"horizon": 40, "dynamics_kwargs": '
                        '{"n_restarts": 1}}\' (PilcoAgent) or \'{"learning_rate": 3e-4}\' (SB3)')
    p.add_argument("--out", default="runs", help="output folder (default runs)")
    _add_eval(p, every=False)

    # ---- evaluate
    p = sub.add_parser("evaluate", help="evaluate a saved agent on seeded episodes",
                       description="Evaluate a saved agent (PilcoAgent archive or SB3 zip) on "
                                   "seeded episodes: success rate, completion time, J.")
    p.add_argument("path", help="the agent's .zip")
    _add_env(p)
    p.add_argument("--algo", choices=list(SB3_KINDS), default=None,
                   help="SB3 algorithm of the zip (default: read from the archive)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    _add_eval(p, every=False)

    # ---- compare
    p = sub.add_parser("compare", help="sweep agents x seeds; summary table and learning curves",
                       description="Train and evaluate several agents over several seeds, in "
                                   "parallel. Every finished run is appended to "
                                   "OUT/results.jsonl at once; rerunning the same command skips "
                                   "finished runs. Writes OUT/summary.md and "
                                   "OUT/learning_curves.png.")
    p.add_argument("--agents", default="pilco-gp,sac,td3,ppo",
                   help=f"comma-separated kinds from {', '.join(AGENT_KINDS)} "
                        f"(default pilco-gp,sac,td3,ppo)")
    p.add_argument("--seeds", type=parse_seeds, default=list(range(3)),
                   help="a count (5 = seeds 0-4), a range (3-7) or a list (0,4,9); default 3")
    _add_env(p)
    p.add_argument("--budget", type=_positive, default=440,
                   help="environment steps per PILCO run (default 440 = 44 s: 1 random trial "
                        "+ 10 trials of 4 s; trials keep the episode length when the planning "
                        "horizon grows)")
    p.add_argument("--sb3-budget", type=_positive, default=20_000,
                   help="environment steps per SB3 run (default 20000)")
    p.add_argument("--iterations", type=_positive, default=None,
                   help="PILCO: learning iterations instead of --budget")
    p.add_argument("--agent-kwargs", type=_kv_json, action="append", default=[],
                   metavar="KIND=JSON",
                   help="settings of one kind, repeatable, e.g. "
                        "'pilco-gp={\"opt_max_iter\": 30}' or 'sac={\"learning_rate\": 3e-4}'")
    p.add_argument("--out", default="runs/compare", help="output folder")
    _add_eval(p)
    _add_backend(p)

    # ---- reproduce
    p = sub.add_parser("reproduce", help="the thesis' assessment on its pendulum: tables "
                                         "4.1-4.2, figures 4.1-4.13, report.md",
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       description="Reproduce the thesis' chapter 4 with PILCO (each model) and "
                                   "the SB3 baselines: runs TRIALS seeds per agent (resumable, "
                                   "OUT/results.jsonl) and writes tables, figures and "
                                   "OUT/report.md next to the thesis' numbers.",
                       epilog="The thesis used 100 trials: --trials 100. A quick look: "
                              "--trials 2 --iterations 3 --sb3-budget 2000.")
    p.add_argument("--trials", type=_positive, default=3,
                   help="seeds per agent (default 3; the thesis: 100)")
    p.add_argument("--sb3-trials", type=_positive, default=None,
                   help="seeds per SB3 agent (default: --trials; SB3 runs take far longer)")
    p.add_argument("--agent-trials", type=_kv_positive, action="append", default=[],
                   metavar="NAME=N", help="seeds of one agent, repeatable, e.g. gp=100 (the "
                                          "thesis' count) beside --trials 20 for the others")
    p.add_argument("--first-seed", type=int, default=0,
                   help="first seed of every agent (default 0); report on seeds no default "
                        "was tuned on")
    p.add_argument("--out", default="runs/reproduce", help="output folder")
    p.add_argument("--models", default="gp,pbp,cp",
                   help=f"PILCO dynamics, comma-separated from {', '.join(model_names())} "
                        f"(pbp: both propagations); '' for none (default gp,pbp,cp)")
    p.add_argument("--sb3", default="sac,td3,ppo",
                   help=f"SB3 baselines, comma-separated from {','.join(SB3_KINDS)}; '' for "
                        f"none (default sac,td3,ppo)")
    p.add_argument("--iterations", type=_positive, default=10,
                   help="PILCO learning iterations P (default 10, as in the thesis)")
    p.add_argument("--sb3-budget", type=_positive, default=20_000,
                   help="environment steps per SB3 run (default 20000 = 2000 s)")
    p.add_argument("--agent-budget", type=_kv_positive, action="append", default=[],
                   metavar="NAME=STEPS", help="environment steps of one SB3 agent, "
                                              "repeatable, e.g. sac-hur=5000")
    p.add_argument("--pilco-kwargs", type=lambda s: _json_arg(s, "--pilco-kwargs"), default={},
                   help='PilcoAgent settings for every model, e.g. \'{"opt_max_iter": 30}\'')
    p.add_argument("--ablation", action="append", default=[], metavar="MODEL:SETTING=VALUE",
                   help="a model with one setting changed, repeatable, e.g. gp:opt_restarts=0; "
                        "run on the first --trials seeds, paired with the model by seed in "
                        "OUT/ablation.md")
    p.add_argument("--pilco-revision", type=int, choices=sorted(PILCO_REVISION_SETTINGS),
                   default=PILCO_REVISION,
                   help=f"the revision of the PILCO defaults to run (default {PILCO_REVISION}; "
                        f"1: before the guided search, the plan of records made then)")
    p.add_argument("--dynamics-kwargs", type=_kv_json, action="append", default=[],
                   metavar="MODEL=JSON",
                   help="model settings, repeatable: 'pbp={\"hidden\": [50], \"epochs\": 40}', "
                        "'gp={\"n_restarts\": 0}'")
    p.add_argument("--sb3-kwargs", type=_kv_json, action="append", default=[],
                   metavar="NAME=JSON", help="SB3 settings, repeatable: 'sac={\"learning_starts"
                                             "\": 500}'")
    p.add_argument("--grid", type=_positive, default=25,
                   help="phase-portrait grid points per axis (default 25)")
    p.add_argument("--report-only", action="store_true",
                   help="run nothing: write the tables, figures and report from the runs "
                        "already in OUT/results.jsonl (e.g. while the sweep still runs); the "
                        "report lists the planned runs still missing")
    _add_eval(p)
    _add_backend(p)
    return parser


# ---------------------------------------------------------------------------- commands
def _cmd_train(args) -> int:
    from pilco_agent.harness.agents import build_agent, is_pilco, make_env
    from pilco_agent.harness.evaluation import env_clock, evaluate_agent
    os.makedirs(args.out, exist_ok=True)
    env = make_env(args.env, args.env_kwargs, args.agent)
    _, dt = env_clock(env)
    agent = build_agent(args.agent, env, args.seed, args.kwargs)
    stem = os.path.join(args.out, f"{args.agent}_seed{args.seed}")
    t0 = time.perf_counter()
    if is_pilco(args.agent):
        if args.iterations is not None or args.budget is None:
            agent.learn(n_iterations=args.iterations or 10, progress_bar=True)
        else:
            agent.learn(total_timesteps=args.budget, progress_bar=True)
    else:
        from pilco_agent.harness.evaluation import sb3_progress_callback
        total = args.budget or 20_000
        agent.learn(total_timesteps=total, callback=sb3_progress_callback(total))
    steps = int(agent.num_timesteps)
    seconds = time.perf_counter() - t0
    agent.save(stem + ".zip")
    _trial_figure(agent, args, stem + "_trial.png", dt)
    ev = evaluate_agent(agent, args.env, args.env_kwargs, args.agent, args.eval_episodes,
                        args.eval_seed)
    ev.update(agent=args.agent, seed=args.seed, env_id=args.env, env_kwargs=args.env_kwargs,
              timesteps=steps, interaction_seconds=steps * dt, wall_seconds=seconds)
    with open(stem + "_eval.json", "w") as fh:
        json.dump(ev, fh, indent=1)
    print(f"trained {args.agent} (seed {args.seed}) on {args.env}: {steps} steps = "
          f"{steps * dt:.1f} s of interaction, {seconds:.0f} s wall clock")
    _print_eval(ev)
    print(f"wrote {stem}.zip, {stem}_trial.png, {stem}_eval.json")
    return 0


def _trial_figure(agent, args, path, dt):
    """PILCO: its last prediction against its last trial; SB3: one seeded episode (raw states
    and costs ``-reward``, whatever observation wrapper the agent sees)."""
    from pilco_agent.harness.agents import is_pilco, make_env
    if is_pilco(args.agent):
        from pilco_agent.plots import plot_agent_trial
        plot_agent_trial(agent, path)
        return
    import numpy as np

    from pilco_agent.harness.plots import plot_episode
    from pilco_agent.task import task_spec_of
    env = make_env(args.env, args.env_kwargs, args.agent, record_raw=True)
    obs, info = env.reset(seed=args.eval_seed)
    states, costs = [info["raw_observation"]], []
    done = False
    while not done:
        u, _ = agent.predict(obs, deterministic=True)
        obs, _, term, trunc, info = env.step(u)
        states.append(info["raw_observation"]), costs.append(-info["raw_reward"])
        done = term or trunc
    spec = task_spec_of(env)
    env.close()
    names = None if spec is None else spec.state_names
    plot_episode(np.arange(len(states)) * dt, np.array(states), costs, names, path,
                 f"{args.agent}: evaluation episode (seed {args.eval_seed})")


def _print_eval(ev):
    ct, rate = ev["completion_time"], ev["success_rate"]
    print(f"evaluation over {ev['n_episodes']} seeded episodes: success rate "
          f"{'not measured' if rate is None else f'{rate:.2f}'}, J = {ev['J_mean']:.2f} +- "
          f"{ev['J_std']:.2f}, completion time {'-' if ct is None else f'{ct:.2f} s'}")


def _cmd_evaluate(args) -> int:
    from pilco_agent.harness.agents import load_agent
    from pilco_agent.harness.evaluation import evaluate_agent
    agent, kind = load_agent(args.path, algo=args.algo)
    # a PILCO agent acts on raw observations (kind None); an SB3 one on its kind's wrapper
    ev = evaluate_agent(agent, args.env, args.env_kwargs, None if kind == "pilco" else kind,
                        args.eval_episodes, args.eval_seed)
    if args.json:
        print(json.dumps(ev, indent=1))
    else:
        _print_eval(ev)
    return 0


def _summary_markdown(runs) -> str:
    """``summary.md`` of ``compare``: one row per agent (:func:`~pilco_agent.harness.metrics.
    aggregate`), failures kept (censored) in the times to the first success; a legend under
    it."""
    from pilco_agent.harness.metrics import CENSORED_LEGEND, aggregate, ci_cell, fmt, km_cell
    agg = aggregate(runs)
    rows = [("| agent | runs | interaction (median) | success rate [95% CI] | completion time "
             "(median) | KM median s to first success [95% CI] (IQR), learned from | KM median "
             "s to first success [95% CI] (IQR), with trial | runs solved | training episodes "
             "before the first success (median, solved runs) | J mean [95% CI] | "
             "J (median [q25, q75]) | wall clock (median) |"),
            "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, a in agg.items():
        J, km = a["J"], a["time_to_first_success"] or {}
        runs_cell = f"{a['n_runs']}" + (f" ({a['n_errors']} ended by an error)"
                                         if a["n_errors"] else "")
        rows.append(f"| {name} | {runs_cell} | {fmt(a['interaction_seconds']['median'], '.0f')}"
                    f" s | {ci_cell(a['success_rate'], a['success_rate_ci'], none='not measured')}"
                    f" | {fmt(a['completion_time']['median'])} s | "
                    f"{km_cell(km.get('learned'))} | {km_cell(km.get('with_trial'))} | "
                    f"{fmt(a['runs_solved'], none='not measured')} | "
                    f"{fmt(a['trials_to_first_success']['median'], '.0f')} | "
                    f"{ci_cell(J['mean'], a['J_mean_ci'])} | "
                    f"{fmt(J['median'])} [{fmt(J['q25'])}, {fmt(J['q75'])}] | "
                    f"{fmt(a['wall_seconds']['median'], '.0f')} s |")
    return "\n".join(rows) + "\n\n" + CENSORED_LEGEND


def _cmd_compare(args) -> int:
    from pilco_agent.harness.agents import check_kind, is_pilco
    from pilco_agent.harness.experiment import AgentSpec, Experiment, run_experiment
    from pilco_agent.harness.metrics import learning_curve
    from pilco_agent.harness.plots import plot_learning_curves
    kinds = [check_kind(k.strip()) for k in args.agents.split(",") if k.strip()]
    extra = dict(args.agent_kwargs)
    for k in extra:
        check_kind(k)
    specs = []
    for k in kinds:
        if is_pilco(k):
            specs.append(AgentSpec(k, extra.get(k, {}), budget=args.budget,
                                   n_iterations=args.iterations))
        else:
            specs.append(AgentSpec(k, extra.get(k, {}), budget=args.sb3_budget))
    exp = Experiment(specs, seeds=args.seeds, env_id=args.env, env_kwargs=args.env_kwargs,
                     eval_every=args.eval_every, eval_episodes=args.eval_episodes,
                     eval_seed=args.eval_seed)
    os.makedirs(args.out, exist_ok=True)
    runs = run_experiment(exp, os.path.join(args.out, "results.jsonl"), backend=args.backend,
                          n_jobs=args.n_jobs, scheduler=args.scheduler)
    table = _summary_markdown(runs)
    with open(os.path.join(args.out, "summary.md"), "w") as fh:
        fh.write(table + "\n")
    curves = {a.label: learning_curve([r for r in runs if r["agent"] == a.label])
              for a in exp.agents}
    plot_learning_curves(curves, os.path.join(args.out, "learning_curves.png"))
    print(table)
    print(f"wrote {args.out}/results.jsonl, summary.md, learning_curves.png")
    return 0


def _cmd_reproduce(args) -> int:
    from pilco_agent.harness.reproduce import reproduce
    out = reproduce(args.out, trials=args.trials, models=args.models, sb3=args.sb3,
                    iterations=args.iterations, sb3_budget=args.sb3_budget,
                    eval_every=args.eval_every, eval_episodes=args.eval_episodes,
                    pilco_kwargs=args.pilco_kwargs, dynamics_kwargs=dict(args.dynamics_kwargs),
                    sb3_kwargs=dict(args.sb3_kwargs), backend=args.backend, n_jobs=args.n_jobs,
                    scheduler=args.scheduler, grid={"n": args.grid}, eval_seed=args.eval_seed,
                    sb3_trials=args.sb3_trials, report_only=args.report_only,
                    first_seed=args.first_seed, agent_trials=dict(args.agent_trials),
                    sb3_budgets=dict(args.agent_budget), pilco_revision=args.pilco_revision,
                    ablations=args.ablation)
    print(f"wrote {len(out['files'])} files to {args.out}/ (report: "
          f"{os.path.join(args.out, 'report.md')})")
    return 0


COMMANDS = {"train": _cmd_train, "evaluate": _cmd_evaluate, "compare": _cmd_compare,
            "reproduce": _cmd_reproduce}


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    level = logging.WARNING if args.verbose == 0 else logging.INFO if args.verbose == 1 \
        else logging.DEBUG
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    import pilco_agent  # noqa: F401  (registers the environments)
    try:
        return COMMANDS[args.command](args)
    except (ValueError, TypeError) as exc:
        print(f"pilco-agent {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
