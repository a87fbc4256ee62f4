"""Where do the policy search's NaN back-offs come from? (issue 18)

    python benchmarks/trace_nan_backoffs.py --dynamics gp --seeds 0-19
    python benchmarks/trace_nan_backoffs.py --dynamics pbp-full --seeds 70,10 --out t.jsonl
    python benchmarks/trace_nan_backoffs.py --summarise benchmarks/results/nan_backoffs_s17/*.gz

The reliability sweep counts ``opt_nan_backoffs``: trial points of L-BFGS-B where the
objective ``J`` or its gradient is not finite (or raised), answered by a large value and no
slope so that the line search steps back. This script reruns sweep runs with the sweep's own
settings (``bench_reliability_sweep.MODEL_KWARGS``, ``--horizon``, ``--opt-max-iter``,
``--n-basis``, ``--iterations``: the same defaults, one BLAS thread: the same numbers) and
wraps the search's ``value_and_grad`` to record, at every such point:

* ``kind``: the exception, or which of J / grad J is not finite;
* the step: ``|x - x_last|_max`` from the last finite trial point and ``|x|_max``, and the
  policy block holding the largest entry of x (``Z`` centres, ``y`` targets, ``log_ell``
  log length-scales of the RBF policy);
* ``forward``: the checked forward pass at x (:func:`pilco_agent.rollout.engine.rollout`), which
  names the first step whose predicted state is not finite or not PSD, or ``"finite"`` when
  only the backward pass failed;
* ``forward_log_ell_clipped``: the same forward pass with the policy's log length-scales
  clipped to ``+-log(1e3)`` and every other entry of x unchanged: ``"finite"`` says the
  length-scales alone put the point out of reach.

Prints one line per event, then the counts per kind and per forward diagnosis. Which runs
back off depends on round-off (a rerun of a committed sweep run on other library versions or
another CPU can take another optimiser path: session 17 found GP seed 66's 4 back-offs
gone), so the trace counts its own runs and checks that every back-off the search counted
is one of its events.
"""
import argparse
import os
import re
import sys
import types
from collections import Counter

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_reliability_sweep import MODEL_KWARGS  # noqa: E402

#: the log length-scale bound of the counterfactual forward pass (length-scales 1e-3..1e3)
ELL_CLIP = np.log(1e3)


def rbf_block(policy, index: int) -> str:
    """The RBF policy block of flat parameter ``index`` (``Z``, ``y`` or ``log_ell``), by the
    policy's own layout (:meth:`RBFPolicy.unpack` of the indices)."""
    Z, y, _ = policy.unpack(np.arange(policy.n_params))
    return "Z" if index < Z.size else ("y" if index < Z.size + y.size else "log_ell")


def trace_run(env_id, dynamics, seed, args) -> dict:
    """One sweep run with every non-finite objective evaluation recorded."""
    import autograd
    import gymnasium as gym
    from threadpoolctl import threadpool_limits

    import pilco_agent  # noqa: F401
    from pilco_agent import PilcoAgent
    from pilco_agent.rollout import engine, search

    events, last_finite = [], {}
    agent = None

    def checked_forward(x):
        try:
            with np.errstate(all="ignore"):
                engine.rollout(*forward_args["args"], params=x)
            return "finite"
        except Exception as exc:  # noqa: BLE001
            return f"{type(exc).__name__}: {str(exc)[:160]}"

    forward_args = {}

    def traced_value_and_grad(fun):
        inner = autograd.value_and_grad(fun)

        def wrapped(x, model, policy, cost, m0, S0, horizon, layout, *rest):
            kind = None
            forward_args["args"] = (model, policy, cost, m0, S0, horizon, layout)
            try:
                f, g = inner(x, model, policy, cost, m0, S0, horizon, layout, *rest)
                if not np.isfinite(float(f)):
                    kind = "J not finite"
                elif not np.all(np.isfinite(np.asarray(g, float))):
                    kind = "grad J not finite"
            except Exception as exc:  # noqa: BLE001 - recorded, then re-raised
                kind, f, g = type(exc).__name__, None, None
                raised = exc
            else:
                raised = None
            if kind is None:
                last_finite["x"] = np.array(x, copy=True)
            else:
                x = np.asarray(x, float)
                big = int(np.argmax(np.abs(x)))
                step = (float(np.max(np.abs(x - last_finite["x"])))
                        if "x" in last_finite else float("nan"))
                forward = checked_forward(x)
                Z, y, log_ell = policy.unpack(x)
                clipped = checked_forward(policy.pack(Z, y, np.clip(log_ell, -ELL_CLIP,
                                                                    ELL_CLIP)))
                events.append({"iteration": agent.iteration + 1 if agent else None,
                               "kind": kind, "step_max": step, "x_max": float(abs(x[big])),
                               "x_max_block": rbf_block(policy, big),
                               "log_ell_max": float(np.max(log_ell)),
                               "forward": forward, "forward_log_ell_clipped": clipped})
            if raised is not None:
                raise raised
            return f, g
        return wrapped

    original = search.autograd
    search.autograd = types.SimpleNamespace(value_and_grad=traced_value_and_grad)
    try:
        with threadpool_limits(1):
            agent = PilcoAgent("rbf", gym.make(env_id), dynamics=dynamics,
                               dynamics_kwargs=MODEL_KWARGS[dynamics], seed=seed,
                               horizon=args.horizon, opt_max_iter=args.opt_max_iter,
                               policy_kwargs={"n_basis": args.n_basis})
            agent.learn(n_iterations=args.iterations)
    finally:
        search.autograd = original
    counted = int(sum(r.get("opt_nan_backoffs", 0) or 0 for r in agent.history))
    return {"env": env_id, "dynamics": dynamics, "seed": seed, "events": events,
            "nan_backoffs": counted}


def forward_kind(text: str) -> str:
    """``finite``, or the exception of the forward pass with its cause (the parenthesised
    reason of a rollout breakdown, or whether the state was not finite or not PSD), step
    numbers dropped so that events can be counted."""
    if text in ("finite", "not traced"):
        return text
    cause = re.search(r"broke down at step \d+ \(([^)]*)\)", text)
    what = (cause.group(1) if cause else "not finite" if "finite" in text
            else "not PSD" if "PSD" in text else text.split(":", 1)[-1][:60])
    return f"{text.split(':')[0]} ({what})"


def summarise(runs) -> str:
    """Per (system, model): runs, events, back-offs the searches counted, events per kind and
    per forward diagnosis, and the median step and largest parameter of the events' points."""
    lines = []
    for env, dyn in sorted({(r["env"], r["dynamics"]) for r in runs}):
        part = [r for r in runs if (r["env"], r["dynamics"]) == (env, dyn)]
        events = [e for r in part for e in r["events"]]
        counted = sum(r["nan_backoffs"] for r in part)
        line = (f"{env} {dyn}: {len(part)} runs (seeds "
                f"{','.join(str(r['seed']) for r in sorted(part, key=lambda r: r['seed']))}), "
                f"{len(events)} non-finite evaluations in {sum(bool(r['events']) for r in part)}"
                f" runs, {counted} back-offs counted by the searches")
        if events:
            kinds = Counter(e["kind"] for e in events)
            forwards = Counter(forward_kind(e["forward"]) for e in events)
            clipped = Counter(forward_kind(e.get("forward_log_ell_clipped", "not traced"))
                              for e in events)
            blocks = Counter(e["x_max_block"] for e in events)
            line += (f"\n  kind: {dict(kinds)}\n  forward pass: {dict(forwards)}"
                     f"\n  forward pass, log length-scales clipped: {dict(clipped)}"
                     f"\n  step from the last finite point: median "
                     f"{np.nanmedian([e['step_max'] for e in events]):.3g}, min "
                     f"{np.nanmin([e['step_max'] for e in events]):.3g}; largest |x|: median "
                     f"{np.median([e['x_max'] for e in events]):.3g} (block {dict(blocks)}); "
                     f"largest log length-scale: median "
                     f"{np.median([e['log_ell_max'] for e in events]):.3g}")
        lines.append(line)
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="pilco/PendulumODE-v0")
    p.add_argument("--dynamics", default="gp", choices=sorted(MODEL_KWARGS))
    p.add_argument("--seeds", default="0-9", help="comma list or range, e.g. 0-4")
    p.add_argument("--iterations", type=int, default=3)
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--opt-max-iter", type=int, default=20)
    p.add_argument("--n-basis", type=int, default=10)
    p.add_argument("--out", default=None, help="append one JSON line per run")
    p.add_argument("--summarise", nargs="+", default=None, metavar="RECORDS",
                   help="run nothing: summarise these --out files (.gz allowed)")
    args = p.parse_args(argv)
    if args.summarise is not None:
        from pilco_agent.harness.experiment import read_records
        print(summarise([r for path in args.summarise for r in read_records(path)]))
        return 0
    from pilco_agent.cli import parse_seeds
    from pilco_agent.harness.experiment import ResultStore
    kinds, forwards = Counter(), Counter()
    for seed in parse_seeds(args.seeds):
        run = trace_run(args.env, args.dynamics, seed, args)
        print(f"{args.dynamics} seed {seed}: {len(run['events'])} non-finite evaluations, "
              f"{run['nan_backoffs']} back-offs counted by the search", flush=True)
        for e in run["events"]:
            print(f"  iteration {e['iteration']}: {e['kind']}; step {e['step_max']:.3g}, "
                  f"|x|max {e['x_max']:.3g} in {e['x_max_block']}, max log_ell "
                  f"{e['log_ell_max']:.3g}; forward: {e['forward']}; log length-scales "
                  f"clipped: {forward_kind(e['forward_log_ell_clipped'])}", flush=True)
            kinds[e["kind"]] += 1
            forwards[forward_kind(e["forward"])] += 1
        if args.out:
            ResultStore(args.out).append(run)
    print("\nby kind:", dict(kinds))
    print("by forward pass:", dict(forwards))
    return 0


if __name__ == "__main__":
    sys.exit(main())
