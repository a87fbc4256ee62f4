"""Policy search: minimise the expected return with L-BFGS-B on its exact gradient.

One search is :func:`search_from`: L-BFGS-B from one start, keeping the best point it saw.
:func:`optimize_policy` runs one search from the policy's current parameters (the warm start)
and ``n_restarts`` more from fresh random policies, each independent of the others, serially or
in worker processes (joblib's ``loky`` backend), and keeps the best. The starts are drawn in
the calling process, every search runs on one BLAS thread, and the best is the lowest value
(ties: the earliest start), so the result is bit for bit the same whatever the number of
workers.

Workers (``n_jobs``): the argument, else :func:`set_n_jobs`, else the ``PILCO_N_JOBS``
environment variable, else ``"auto"``: as many as the BLAS threads this process may use
(``threadpoolctl``: the machine's cores in a plain process, 1 inside a
``threadpool_limits(1)`` block or a joblib worker sharing the cores with others) and at most
the idle cores (cores minus those busy in a 50 ms sample of ``/proc/stat``; elsewhere minus the
1-minute load average, this process counted as 1), so runs that already share the cores do not
over-subscribe them. Never more workers than searches. The
worker count changes only the time, never the result.
"""
from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass

import autograd
import numpy as np
import scipy.optimize
from threadpoolctl import threadpool_info, threadpool_limits

from pilco_agent.rollout.engine import expected_return
from pilco_agent.rollout.layout import StateLayout

logger = logging.getLogger("pilco_agent")

#: L-BFGS-B's relative-decrease stopping tolerance (scipy's ``ftol``) of a policy search
DEFAULT_FTOL = 2.220446049250313e-09
#: L-BFGS-B's projected-gradient stopping tolerance (scipy's ``gtol``)
DEFAULT_GTOL = 1e-5

_N_JOBS: int | str | None = None


def set_n_jobs(n_jobs: int | str | None) -> None:
    """Set the process-wide number of policy-search workers (``None``: back to
    ``PILCO_N_JOBS`` / ``"auto"``); an int >= 1, or ``"auto"``."""
    global _N_JOBS
    _N_JOBS = None if n_jobs is None else _check_n_jobs(n_jobs, "n_jobs")


def _check_n_jobs(n_jobs, what: str):
    if n_jobs == "auto":
        return "auto"
    if isinstance(n_jobs, str):
        try:
            n_jobs = int(n_jobs)
        except ValueError:
            raise ValueError(f"{what} must be a positive integer or 'auto', got "
                             f"{n_jobs!r}") from None
    if isinstance(n_jobs, bool) or not isinstance(n_jobs, (int, np.integer)) or n_jobs < 1:
        raise ValueError(f"{what} must be a positive integer or 'auto', got {n_jobs!r}")
    return int(n_jobs)


def _blas_threads() -> int:
    """The BLAS threads this process may use now (1 when no BLAS library is loaded)."""
    counts = [int(d["num_threads"]) for d in threadpool_info() if d.get("user_api") == "blas"]
    return max(min(counts), 1) if counts else 1


def _busy_cores_now(window: float = 0.05) -> float | None:
    """The machine's cores busy in the next ``window`` seconds (``/proc/stat``; this process
    sleeps meanwhile, so it is not counted), or ``None`` where that file is missing. A sample of
    now, not the load average: the 1-minute average still counts this run's own workers of the
    last search (session 8: a search after a parallel one went serial, 99 s instead of 62)."""
    def read():
        with open("/proc/stat") as fh:
            lines = fh.read().splitlines()
        fields = [float(v) for v in lines[0].split()[1:]]
        n_cpus = sum(1 for line in lines if line.startswith("cpu") and line[3:4].isdigit())
        return sum(fields), fields[3] + (fields[4] if len(fields) > 4 else 0.0), n_cpus
    try:
        total0, idle0, n_cpus = read()
        time.sleep(window)
        total1, idle1, _ = read()
    except (OSError, ValueError, IndexError):
        return None
    if total1 <= total0 or n_cpus < 1:
        return None
    return n_cpus * (1.0 - (idle1 - idle0) / (total1 - total0))


def _idle_cores() -> int:
    """Cores not busy with other work (at least 1): the cores minus those busy now
    (:func:`_busy_cores_now`), else minus the 1-minute load average with this process's own
    load counted as 1."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:               # not on Linux
        cores = os.cpu_count() or 1
    busy = _busy_cores_now()
    if busy is not None:
        return max(1, min(cores, int(round(cores - busy))))
    try:
        load = os.getloadavg()[0]
    except OSError:
        return cores
    return max(1, min(cores, int(round(cores - load + 1))))


def resolve_n_jobs(n_jobs: int | str | None = None, n_tasks: int | None = None) -> int:
    """The number of workers for ``n_tasks`` searches: ``n_jobs``, else :func:`set_n_jobs`,
    else ``PILCO_N_JOBS``, else ``"auto"`` (see the module docstring); at most ``n_tasks``."""
    if n_jobs is not None:
        n = _check_n_jobs(n_jobs, "n_jobs")
    elif _N_JOBS is not None:
        n = _N_JOBS
    elif os.environ.get("PILCO_N_JOBS", "").strip():
        n = _check_n_jobs(os.environ["PILCO_N_JOBS"].strip(), "PILCO_N_JOBS")
    else:
        n = "auto"
    if n == "auto":
        n = min(_blas_threads(), _idle_cores())
    return max(1, n if n_tasks is None else min(n, int(n_tasks)))


def map_tasks(fn, tasks, workers: int, **kwargs) -> list:
    """``[fn(*task, **kwargs) for task in tasks]``, in ``workers`` loky processes if
    ``workers > 1``. The tasks must be pure (their results do not depend on where they run):
    if a worker process dies (killed, out of memory), every task is run again here, serially,
    with a warning, and the result is the same."""
    if workers <= 1:
        return [fn(*task, **kwargs) for task in tasks]
    from joblib import Parallel, delayed
    from joblib.externals.loky.process_executor import TerminatedWorkerError

    try:
        return Parallel(n_jobs=workers, backend="loky")(
            delayed(fn)(*task, **kwargs) for task in tasks)
    except TerminatedWorkerError as err:
        logger.warning("a worker process died (%s); running the %d tasks again in this process",
                       str(err).splitlines()[0], len(tasks))
        return [fn(*task, **kwargs) for task in tasks]


@dataclass
class PolicyOptimizationResult:
    """Outcome of :func:`optimize_policy` (values, never references to mutable state)."""

    params: np.ndarray
    value: float
    initial_value: float
    n_iterations: int
    n_evaluations: int
    success: bool
    message: str
    restart_values: list
    n_nan_backoffs: int
    seconds: float
    n_jobs: int = 1
    n_flat_iterations: int = 0
    #: the search whose point was kept, in start order: 0 the warm start, then the extra starts,
    #: then the fresh restarts (-1: none)
    best_search: int = -1


@dataclass
class SearchRun:
    """One L-BFGS-B search (:func:`search_from`): the best point it evaluated (``best_x``,
    ``best_f``; ``inf`` if never finite), scipy's final value and counters."""

    best_x: np.ndarray
    best_f: float
    initial_f: float
    final_f: float
    n_iterations: int
    n_evaluations: int
    n_nan_backoffs: int
    success: bool
    message: str
    n_flat_iterations: int = 0


def search_from(x0, model, policy, cost, m0, S0, horizon: int, layout: StateLayout, *,
                max_iter: int = 50, exploration: float = 0.0, discount: float = 1.0,
                ftol: float | None = None, gtol: float | None = None) -> SearchRun:
    """L-BFGS-B on :func:`expected_return` from ``x0`` (the policy's flat parameters), on one
    BLAS thread; the policy object is not modified. A NaN or inf objective (or a failed
    factorisation) is answered with a large value and a zero gradient so the line search backs
    off; such events are counted. ``ftol``/``gtol``: scipy's stopping tolerances (``None``:
    :data:`DEFAULT_FTOL`, :data:`DEFAULT_GTOL` at call time). Depends only on its arguments.

    A flat start: if the gradient at the start already meets ``gtol`` (largest entry at most
    ``gtol``), L-BFGS-B would stop before its first step. That happens on a saturated cost, e.g.
    the pendubot hanging 2 m from its target under a cost of width 0.25, where every step costs
    ``1 - 1e-14`` and J's gradient is about 1e-11: a numerical plateau, not an optimum (PILCO's
    reference ``minimize`` has no absolute gradient test and walks off it). From such a point
    one L-BFGS-B iteration runs on ``(J - J(x)) / |grad J(x)|_max`` (unit gradient, so its
    first step is scale-free), and the search goes on from the best point found, again flat
    or not, until ``max_iter`` iterations are used or a flat step finds nothing lower.
    ``n_flat_iterations`` counts those iterations (each counts as one iteration even when
    its line search made none, so the loop ends). Values and counters are in J's own units."""
    ftol = DEFAULT_FTOL if ftol is None else float(ftol)
    gtol = DEFAULT_GTOL if gtol is None else float(gtol)
    value_and_grad = autograd.value_and_grad(expected_return)
    x0 = np.array(x0, dtype=float, copy=True)
    state = {"best_x": x0.copy(), "best_f": np.inf, "best_g": None, "nfev": 0, "nan": 0}

    def objective(x):
        """``(J, grad J)`` at ``x``, or ``None`` where J is not finite (counted)."""
        state["nfev"] += 1
        try:
            with np.errstate(all="ignore"):   # overflow at wild trial points is handled below
                f, g = value_and_grad(x, model, policy, cost, m0, S0, horizon, layout,
                                      exploration, discount)
            f, g = float(f), np.asarray(g, dtype=float)
        except (np.linalg.LinAlgError, FloatingPointError, ValueError) as exc:
            logger.debug("objective failed at a trial point (%s); backing off", exc)
            return None
        if not np.isfinite(f) or not np.all(np.isfinite(g)):
            return None
        if f < state["best_f"]:
            state["best_f"], state["best_x"], state["best_g"] = f, np.array(x, copy=True), g
        return f, g

    def lbfgs(x_start, start, n_iter, shift=0.0, scale=1.0):
        """L-BFGS-B from ``x_start`` on ``(J - shift) * scale``; ``start``: J and its gradient
        at ``x_start``, already evaluated (L-BFGS-B asks for it first: answered from here)."""
        pending = [start]

        def fun(x):
            if pending and np.array_equal(x, x_start):
                f, g = pending.pop()
            else:
                pending.clear()
                fg = objective(x)
                if fg is None:   # a large value and no slope: the line search backs off
                    state["nan"] += 1
                    ref = state["best_f"] if np.isfinite(state["best_f"]) else 1e6
                    return abs((ref - shift) * scale) * 10 + 1e6, np.zeros_like(x)
                f, g = fg
            return (f - shift) * scale, g * scale

        res = scipy.optimize.minimize(fun, x_start, jac=True, method="L-BFGS-B",
                                      options={"maxiter": int(n_iter), "ftol": ftol,
                                               "gtol": gtol})
        return res, float(res.fun) / scale + shift

    n_iter, n_flat, final_f, res = 0, 0, np.inf, None
    with threadpool_limits(1, "blas"):   # tiny matrices: threads only add contention
        start = objective(x0)
        if start is None:
            state["nan"] += 1
        initial_f = state["best_f"]
        while start is not None and n_iter < max_iter:
            f_start, g_start = start
            g_max = float(np.max(np.abs(g_start)))
            flat = 0.0 < g_max <= gtol
            if not flat:
                res, final_f = lbfgs(state["best_x"], start, max_iter - n_iter)
                n_iter += int(res.nit)
                break
            logger.debug("flat start (|grad J|_max = %.2e <= gtol): one iteration on J "
                         "rescaled to a unit gradient", g_max)
            res, final_f = lbfgs(state["best_x"], start, 1, f_start, 1.0 / g_max)
            n_iter += max(int(res.nit), 1)
            n_flat += 1
            if not state["best_f"] < f_start:    # nothing lower: a true plateau here
                break
            start = (state["best_f"], state["best_g"])
    if res is None:
        return SearchRun(state["best_x"], float(state["best_f"]), float(initial_f),
                         float(state["best_f"]), 0, state["nfev"], state["nan"], False,
                         "the objective is not finite at the start", 0)
    return SearchRun(state["best_x"], float(state["best_f"]), float(initial_f), float(final_f),
                     n_iter, state["nfev"], state["nan"], bool(res.success), str(res.message),
                     n_flat)


def optimize_policy(model, policy, cost, m0, S0, horizon: int, layout: StateLayout, *,
                    max_iter: int = 50, n_restarts: int = 0, exploration: float = 0.0,
                    discount: float = 1.0, rng: np.random.Generator | None = None,
                    init_kwargs: dict | None = None, ftol: float | None = None,
                    gtol: float | None = None, n_jobs: int | str | None = None,
                    extra_starts=()) -> PolicyOptimizationResult:
    """Minimise :func:`expected_return` with scipy's L-BFGS-B on its exact gradient.

    Searches (:func:`search_from`, ``max_iter`` iterations, stopping tolerances ``ftol`` and
    ``gtol``): one from the policy's current parameters, one from each parameter vector of
    ``extra_starts`` (e.g. :func:`~pilco_agent.rollout.plan.guided_start`) and one from each of
    ``n_restarts`` draws of ``policy.initialize(rng, **init_kwargs)`` (made here, in order), run on
    ``n_jobs`` workers (:func:`resolve_n_jobs`). The best point evaluated by any search
    (lowest value, earliest search on a tie) is kept and set on the policy; if no search ever
    saw a finite value the policy is left unchanged. ``restart_values`` are the searches'
    final values in start order; ``initial_value`` is the objective at the current
    parameters.
    """
    t0 = time.perf_counter()
    rng = np.random.default_rng() if rng is None else rng
    starts = [policy.get_params()]
    for x in extra_starts:
        x = np.asarray(x, float)
        if x.shape != starts[0].shape:
            raise ValueError(f"every extra start must have the policy's {starts[0].size} "
                             f"parameters, got shape {list(x.shape)}")
        starts.append(x.copy())
    for _ in range(int(n_restarts)):
        policy.initialize(rng, **(init_kwargs or {}))
        starts.append(policy.get_params())
    policy.set_params(starts[0])
    workers = resolve_n_jobs(n_jobs, len(starts))
    kwargs = dict(max_iter=max_iter, exploration=exploration, discount=discount,
                  ftol=DEFAULT_FTOL if ftol is None else ftol,
                  gtol=DEFAULT_GTOL if gtol is None else gtol)
    args = (model, policy, cost, m0, S0, horizon, layout)
    runs = map_tasks(search_from, [(x0, *args) for x0 in starts], workers, **kwargs)
    best = min(range(len(runs)), key=lambda i: (runs[i].best_f, i))
    for i, r in enumerate(runs):
        logger.debug("policy search %d: %.4f -> %.4f after %d iterations (%s)", i, r.initial_f,
                     r.best_f, r.n_iterations, r.message)
    n_iter = sum(r.n_iterations for r in runs)
    n_eval = sum(r.n_evaluations for r in runs)
    n_nan = sum(r.n_nan_backoffs for r in runs)
    n_flat = sum(r.n_flat_iterations for r in runs)
    restart_values = [r.final_f for r in runs]
    initial_value = runs[0].initial_f if np.isfinite(runs[0].initial_f) else float("nan")
    if not np.isfinite(runs[best].best_f):
        policy.set_params(starts[0])
        return PolicyOptimizationResult(starts[0], float("nan"), initial_value, n_iter, n_eval,
                                        False, "the objective was never finite; policy "
                                        "unchanged", restart_values, n_nan,
                                        time.perf_counter() - t0, workers, n_flat, -1)
    x = runs[best].best_x
    policy.set_params(x)
    return PolicyOptimizationResult(x.copy(), float(runs[best].best_f), initial_value, n_iter,
                                    n_eval, any(r.success for r in runs), runs[best].message,
                                    restart_values, n_nan, time.perf_counter() - t0, workers,
                                    n_flat, best)
