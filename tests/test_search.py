"""Policy search (:mod:`pilco_agent.rollout.search`): restarts in worker processes give the
serial result bit for bit, the best search is kept, results are deterministic given the
generator, the worker count resolves as documented, the stopping tolerances act."""
import time

import autograd
import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from pilco_agent.costs import SaturatingCost
from pilco_agent.models.gp import GPModel
from pilco_agent.policies import RBFPolicy
from pilco_agent.rollout import StateLayout, expected_return, optimize_policy
from pilco_agent.rollout import search as search_mod
from pilco_agent.rollout.search import resolve_n_jobs, search_from, set_n_jobs

PEND_COST = dict(target=[0.0, np.pi], width=0.5, angle_dims=[1])


def problem(seed=0, n=40, n_basis=6):
    """A small pendulum-like problem: GP on ``n`` points, RBF policy, tip cost."""
    rng = np.random.default_rng(seed)
    x = np.column_stack([rng.normal(0, 2, n), rng.uniform(-np.pi, 2 * np.pi, n)])
    u = rng.uniform(-2.5, 2.5, (n, 1))
    X = np.column_stack([x[:, 0], np.sin(x[:, 1]), np.cos(x[:, 1]), u[:, 0]])
    Y = np.column_stack([0.1 * (u[:, 0] - 4.9 * np.sin(x[:, 1])) * 3, 0.1 * x[:, 0]])
    model = GPModel.from_hyperparameters(X, Y, lengthscales=[[2.0, 1.0, 1.0, 3.0]] * 2,
                                         signal_variance=[1.0, 0.5],
                                         noise_variance=[1e-4, 1e-4])
    layout = StateLayout.default(2, 1, [1])
    policy = RBFPolicy(3, 1, 2.5, n_basis=n_basis)
    policy.initialize(rng, m=np.zeros(3), S=np.eye(3), target_std=1.0)
    cost = SaturatingCost(**PEND_COST)
    return model, layout, policy, cost, np.zeros(2), 1e-2 * np.eye(2)


INIT = dict(m=np.zeros(3), S=np.eye(3), target_std=1.0)


def run(n_jobs, seed=7, n_restarts=2, max_iter=8):
    model, layout, policy, cost, m0, S0 = problem()
    res = optimize_policy(model, policy, cost, m0, S0, 12, layout, max_iter=max_iter,
                          n_restarts=n_restarts, rng=np.random.default_rng(seed),
                          init_kwargs=INIT, n_jobs=n_jobs)
    return res, policy


# slow tier: inside the fast tier's two pytest-xdist workers its two loky workers took 278 s
# on 2 cores (session 10, idle machine; 35 s for the whole file run alone)
@pytest.mark.slow
def test_parallel_restarts_equal_serial_bit_for_bit():
    serial, p1 = run(1)
    parallel, p2 = run(2)
    assert parallel.n_jobs == 2 and serial.n_jobs == 1
    np.testing.assert_array_equal(serial.params, parallel.params)
    np.testing.assert_array_equal(p1.get_params(), p2.get_params())
    assert serial.value == parallel.value
    assert serial.restart_values == parallel.restart_values
    assert (serial.n_iterations, serial.n_evaluations) == (parallel.n_iterations,
                                                           parallel.n_evaluations)
    assert serial.initial_value == parallel.initial_value


def test_best_search_is_kept_and_set_on_the_policy():
    res, policy = run(1, n_restarts=3)
    assert len(res.restart_values) == 4
    assert res.value <= min(res.restart_values) + 1e-12
    assert res.value <= res.initial_value
    np.testing.assert_array_equal(policy.get_params(), res.params)
    model, layout, _, cost, m0, S0 = problem()
    assert expected_return(res.params, model, policy, cost, m0, S0, 12, layout) == \
        pytest.approx(res.value, rel=1e-12)
    # each search on its own gives the value it reported, so the minimum is a real choice
    model, layout, policy0, cost, m0, S0 = problem()
    rng = np.random.default_rng(7)
    starts = [policy0.get_params()]
    for _ in range(3):
        policy0.initialize(rng, **INIT)
        starts.append(policy0.get_params())
    singles = [search_from(x0, model, policy0, cost, m0, S0, 12, layout, max_iter=8)
               for x0 in starts]
    assert [s.final_f for s in singles] == res.restart_values
    i = int(np.argmin([s.best_f for s in singles]))
    np.testing.assert_array_equal(singles[i].best_x, res.params)
    assert res.best_search == i


def test_deterministic_given_the_generator_and_the_starts_depend_on_it():
    a, _ = run(1, seed=3)
    b, _ = run(1, seed=3)
    c, _ = run(1, seed=4)
    np.testing.assert_array_equal(a.params, b.params)
    assert a.restart_values == b.restart_values
    assert a.restart_values[0] == c.restart_values[0]      # same warm start
    assert a.restart_values[1:] != c.restart_values[1:]    # other random restarts


def test_search_does_not_modify_the_policy_and_the_warm_start_is_search_zero():
    model, layout, policy, cost, m0, S0 = problem()
    x0 = policy.get_params()
    r = search_from(x0 + 0.1, model, policy, cost, m0, S0, 12, layout, max_iter=3)
    np.testing.assert_array_equal(policy.get_params(), x0)
    assert r.best_f <= r.initial_f
    assert r.initial_f == pytest.approx(
        expected_return(x0 + 0.1, model, policy, cost, m0, S0, 12, layout), rel=1e-13)


def test_a_loose_tolerance_stops_earlier():
    model, layout, policy, cost, m0, S0 = problem()
    x0 = policy.get_params()
    tight = search_from(x0, model, policy, cost, m0, S0, 12, layout, max_iter=60)
    loose = search_from(x0, model, policy, cost, m0, S0, 12, layout, max_iter=60, ftol=1e-2,
                        gtol=1e-2)
    assert loose.n_iterations < tight.n_iterations
    assert tight.best_f <= loose.best_f


def _spin(seconds):
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def test_busy_cores_sample_sees_a_spinning_process():
    """The /proc/stat sample counts a process that spins now (about one core busy more)."""
    import multiprocessing as mp

    if search_mod._busy_cores_now() is None:
        pytest.skip("no /proc/stat on this system")
    before = search_mod._busy_cores_now(0.2)
    proc = mp.get_context("spawn").Process(target=_spin, args=(3.0,))
    proc.start()
    try:
        time.sleep(0.8)
        during = search_mod._busy_cores_now(0.5)
    finally:
        proc.join()
    assert during >= before + 0.5 or during >= 0.8, (before, during)


def test_n_jobs_resolution(monkeypatch):
    monkeypatch.delenv("PILCO_N_JOBS", raising=False)
    set_n_jobs(None)
    with threadpool_limits(1, "blas"):
        assert resolve_n_jobs(None, 4) == 1              # 'auto' inside a one-thread block
    with threadpool_limits(2, "blas"):
        assert resolve_n_jobs(None, 4) == min(search_mod._blas_threads(),
                                              search_mod._idle_cores())
    monkeypatch.setattr(search_mod.os, "sched_getaffinity", lambda pid: {0, 1})
    monkeypatch.setattr(search_mod, "_blas_threads", lambda: 2)
    # busy cores now: a sample of /proc/stat, not the load average (which still counts the
    # workers of a search that just ended)
    monkeypatch.setattr(search_mod.os, "getloadavg", lambda: (2.1, 2.0, 2.0))
    monkeypatch.setattr(search_mod, "_busy_cores_now", lambda window=0.05: 0.1)   # idle now
    assert resolve_n_jobs(None, 4) == 2
    monkeypatch.setattr(search_mod, "_busy_cores_now", lambda window=0.05: 0.95)  # shared
    assert resolve_n_jobs(None, 4) == 1
    # without /proc/stat: the load average, this process counted as 1
    monkeypatch.setattr(search_mod, "_busy_cores_now", lambda window=0.05: None)
    monkeypatch.setattr(search_mod.os, "getloadavg", lambda: (1.0, 1.0, 1.0))   # idle
    assert resolve_n_jobs(None, 4) == 2
    monkeypatch.setattr(search_mod.os, "getloadavg", lambda: (2.1, 2.0, 2.0))   # shared
    assert resolve_n_jobs(None, 4) == 1
    assert resolve_n_jobs(3, 2) == 2                     # never more workers than searches
    monkeypatch.setenv("PILCO_N_JOBS", "3")
    assert resolve_n_jobs(None, 5) == 3
    set_n_jobs(2)
    try:
        assert resolve_n_jobs(None, 5) == 2              # the setting wins over the variable
        assert resolve_n_jobs(1, 5) == 1                 # the argument wins over both
    finally:
        set_n_jobs(None)
    monkeypatch.setenv("PILCO_N_JOBS", "many")
    with pytest.raises(ValueError, match="PILCO_N_JOBS"):
        resolve_n_jobs(None, 2)
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="n_jobs"):
            set_n_jobs(bad)


def test_a_flat_start_on_a_saturated_cost_is_searched_not_declared_converged():
    """A cost of width 0.25 saturates: every step costs 1 - 1e-13 and J's gradient (1e-11)
    already meets gtol, so plain L-BFGS-B stops at its start (the pendubot's first searches
    did). The search must walk off the plateau: iterations run, J falls by far more than its
    round-off (1e-14 here), in J's own units."""
    model, layout, policy, _, m0, S0 = problem()
    cost = SaturatingCost(target=[0.0, np.pi], width=0.25, angle_dims=[1])
    x0 = policy.get_params()
    f0, g0 = autograd.value_and_grad(expected_return)(x0, model, policy, cost, m0, S0, 12,
                                                      layout)
    assert np.max(np.abs(g0)) <= search_mod.DEFAULT_GTOL      # the premise: a flat start
    r = search_from(x0, model, policy, cost, m0, S0, 12, layout, max_iter=10)
    assert r.n_flat_iterations >= 1
    assert r.n_iterations == 10
    assert r.initial_f == pytest.approx(f0, rel=1e-14)
    assert r.best_f < f0 - 1e-4
    assert r.best_f == pytest.approx(
        expected_return(r.best_x, model, policy, cost, m0, S0, 12, layout), rel=1e-13)
    # the search also passes it on through optimize_policy
    res = optimize_policy(model, policy, cost, m0, S0, 12, layout, max_iter=10, n_jobs=1)
    assert res.n_flat_iterations >= 1 and res.value < f0 - 1e-4


def test_a_start_that_is_not_flat_is_searched_unscaled():
    model, layout, policy, cost, m0, S0 = problem()
    r = search_from(policy.get_params(), model, policy, cost, m0, S0, 12, layout, max_iter=5)
    assert r.n_flat_iterations == 0
