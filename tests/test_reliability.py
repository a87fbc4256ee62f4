"""Reliability: runs that survive SIGKILL (checkpoint/resume is exact), atomic saves, numerical
robustness of the agent (non-PSD rollouts named, NaN objectives backed off, degenerate data).

Learning runs use tiny budgets; the kill tests run the learner in subprocesses (single-threaded
BLAS, like the resumed and the uninterrupted runs they are compared with).
"""
import logging
import os
import signal
import subprocess
import sys
import textwrap
import time

import gymnasium as gym
import numpy as np
import pytest

import pilco_agent  # noqa: F401  (registers the env)
from pilco_agent import PilcoAgent
from pilco_agent.agent import TransitionBuffer
from pilco_agent.agent.archive import ArchiveError
from pilco_agent.models.gp import GPModel
from pilco_agent.rollout import CovarianceError

TOTAL = 3            # iterations of every kill/resume run
CHILD = textwrap.dedent(r'''
    import os, sys, time, zipfile
    import gymnasium as gym
    import pilco_agent
    from pilco_agent import PilcoAgent

    mode, ckdir, out, total, hang_at = sys.argv[1:6]
    total, hang_at = int(total), int(hang_at)
    marker = os.path.join(ckdir, "HANGING")

    def hang():
        open(marker, "w").close()
        while True:              # until SIGKILL
            time.sleep(0.5)

    class HangInTrial(gym.Wrapper):
        """Blocks in the trial of iteration `hang_at` (after fit and policy search)."""
        agent = None

        def step(self, action):
            if self.agent is not None and self.agent.iteration == hang_at:
                hang()
            return self.env.step(action)

    if mode == "save":           # block half-way through writing the archive of `hang_at`
        _orig, _count = zipfile.ZipFile.writestr, [0]

        def writestr(self, name, data, *a, **k):
            if name == "arrays.npz":
                _count[0] += 1
                if _count[0] == hang_at:
                    _orig(self, name, data[: len(data) // 2], *a, **k)
                    self.fp.flush()
                    hang()
            return _orig(self, name, data, *a, **k)
        zipfile.ZipFile.writestr = writestr

    env = HangInTrial(gym.make("pilco/PendulumODE-v0"))
    if mode == "resume":
        agent = PilcoAgent.load(os.path.join(ckdir, "checkpoint.zip"))
        agent.learn(env=env, n_iterations=total - agent.iteration, checkpoint_dir=ckdir)
    else:
        agent = PilcoAgent("rbf", env, seed=5, horizon=10, opt_max_iter=4,
                           policy_kwargs={"n_basis": 4},
                           dynamics_kwargs={"n_restarts": 0, "max_iter": 40})
        if mode == "kill":
            env.agent = agent
        agent.learn(n_iterations=total, checkpoint_dir=ckdir)
    agent.save(out)
''')


def _child(tmp_path, mode, ckdir, out, hang_at=0):
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
           "MKL_NUM_THREADS": "1", "PYTHONHASHSEED": "0"}
    return subprocess.Popen([sys.executable, str(script), mode, str(ckdir), str(out),
                             str(TOTAL), str(hang_at)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _finish(proc, timeout=600):
    _, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, f"child failed ({proc.returncode}):\n{err[-3000:]}"


def _kill_when_hanging(proc, ckdir, timeout=600):
    marker = ckdir / "HANGING"
    t0 = time.monotonic()
    while not marker.exists():
        if proc.poll() is not None:
            _, err = proc.communicate()
            pytest.fail(f"child ended before reaching the kill point:\n{err[-3000:]}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            pytest.fail("child never reached the kill point")
        time.sleep(0.1)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    marker.unlink()


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """The same run with nobody killing it (the child's 'run' mode)."""
    d = tmp_path_factory.mktemp("ref")
    (d / "ck").mkdir()
    proc = _child(d, "run", d / "ck", d / "final.zip")
    _finish(proc)
    return PilcoAgent.load(d / "final.zip")


def assert_same_run(a: PilcoAgent, b: PilcoAgent):
    assert a.iteration == b.iteration == TOTAL and a.n_trials == b.n_trials
    for name in ("states", "actions", "next_states", "trial_ids"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    np.testing.assert_array_equal(a.policy.get_params(), b.policy.get_params())
    assert a.rng.bit_generator.state == b.rng.bit_generator.state
    assert a.horizon == b.horizon and a.J_prev == b.J_prev
    timing = ("seconds", "model_seconds")
    strip = [{k: v for k, v in r.items() if not k.startswith(timing)} for r in a.history]
    assert strip == [{k: v for k, v in r.items() if not k.startswith(timing)}
                     for r in b.history]


@pytest.mark.slow  # SIGKILL of a learner subprocess
def test_sigkill_mid_iteration_then_resume_matches_uninterrupted(tmp_path, uninterrupted):
    ck = tmp_path / "ck"
    ck.mkdir()
    proc = _child(tmp_path, "kill", ck, tmp_path / "never.zip", hang_at=TOTAL)
    _kill_when_hanging(proc, ck)
    # killed in iteration TOTAL (fit and policy search done, trial running): that iteration
    # is lost, the checkpoint holds the previous one
    saved = PilcoAgent.load(ck / "checkpoint.zip")
    assert saved.iteration == TOTAL - 1 and not (tmp_path / "never.zip").exists()
    resumed = _child(tmp_path, "resume", ck, tmp_path / "resumed.zip")
    _finish(resumed)
    assert_same_run(PilcoAgent.load(tmp_path / "resumed.zip"), uninterrupted)


@pytest.mark.slow  # SIGKILL of a learner subprocess
def test_sigkill_during_checkpoint_save_keeps_previous_checkpoint(tmp_path, uninterrupted):
    ck = tmp_path / "ck"
    ck.mkdir()
    proc = _child(tmp_path, "save", ck, tmp_path / "never.zip", hang_at=2)
    _kill_when_hanging(proc, ck)
    saved = PilcoAgent.load(ck / "checkpoint.zip")       # the previous checkpoint, intact
    assert saved.iteration == 1
    partial = [p for p in ck.iterdir() if p.name.startswith(".checkpoint.zip.tmp-")]
    assert len(partial) == 1                              # the half-written temporary file
    with pytest.raises(ArchiveError):
        PilcoAgent.load(partial[0])
    resumed = _child(tmp_path, "resume", ck, tmp_path / "resumed.zip")
    _finish(resumed)
    assert_same_run(PilcoAgent.load(tmp_path / "resumed.zip"), uninterrupted)


def make_env(**kw):
    return gym.make("pilco/PendulumODE-v0", **kw)


TINY = {"horizon": 8, "opt_max_iter": 4, "dynamics_kwargs": {"n_restarts": 0, "max_iter": 30}}
MODEL_KWARGS = {"gp": {"n_restarts": 0, "max_iter": 30}, "pbp": {"hidden": (10,), "epochs": 5},
                "cp": {"n_restarts": 0, "max_iter": 20}}


def tiny(dynamics):
    return {**TINY, "dynamics": dynamics, "dynamics_kwargs": MODEL_KWARGS[dynamics]}


def test_failed_save_leaves_previous_archive_and_no_temp_file(tmp_path, monkeypatch):
    a = PilcoAgent("linear", make_env(), seed=1, **TINY)
    a.learn(n_iterations=1)
    path = tmp_path / "agent.zip"
    a.save(path)
    before = path.read_bytes()
    import zipfile

    def full_disk(self, name, data, *args, **kw):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(zipfile.ZipFile, "writestr", full_disk)
    a.iteration += 1
    with pytest.raises(OSError, match="No space"):
        a.save(path)
    monkeypatch.undo()
    assert path.read_bytes() == before and sorted(os.listdir(tmp_path)) == ["agent.zip"]
    assert PilcoAgent.load(path).iteration == 1


# ---------------------------------------------------------------------------- numerics
class BrokenGP(GPModel):
    """A GP whose predictive covariance loses positive definiteness (S - 5 I)."""

    def predict_moments(self, m, S):
        M, V, C = super().predict_moments(m, S)
        return M, V - 5.0 * np.eye(V.shape[0]), C


def test_non_psd_rollout_raises_naming_model_and_iteration():
    a = PilcoAgent("linear", make_env(), seed=2, dynamics=BrokenGP(n_restarts=0, max_iter=30),
                   horizon=6, opt_max_iter=2)
    with pytest.raises(CovarianceError, match=r"PILCO iteration 1: the BrokenGP rollout's "
                                              r"predicted state at step 1 .*not positive"):
        a.learn(n_iterations=1)
    assert a.iteration == 0 and a.n_trials == 1          # nothing half-recorded


def test_state_check_has_no_margin_and_the_noise_floor_keeps_states_above_it():
    """A convolution-process run of the thesis sweep died at step 56 on a nearly certain state
    (eigenvalues -1.78e-9 ... 1.11e-8). The rollout's measurement-noise floor now keeps every
    predicted state's eigenvalues above half the model's noise variance, so the check needs no
    margin: that state is refused, as is anything clearly indefinite."""
    from pilco_agent.rollout import check_state, rollout

    V = np.linalg.qr(np.random.default_rng(0).normal(size=(2, 2)))[0]
    for lam in ([-1.78e-9, 1.11e-8], [-1e-4, 1.0]):
        with pytest.raises(CovarianceError, match="step 56 has a covariance that is not "
                                                  "positive") as info:
            check_state(56, np.zeros(2), V @ np.diag(lam) @ V.T, GPModel())
        assert info.value.step == 56          # the agent raises at step 1, goes on after it
    check_state(56, np.zeros(2), V @ np.diag([0.0, 1.11e-8]) @ V.T, GPModel())
    a = PilcoAgent("linear", make_env(), seed=2, **TINY)
    a.learn(n_iterations=1)
    m0, S0 = a.start_distribution()
    traj = rollout(a.model, a.policy, a.cost, m0, 1e-14 * np.eye(2), 30, a.layout)
    floor = 0.5 * a.model.noise_variance.min()
    assert min(np.linalg.eigvalsh(S).min() for S in traj.covs[1:]) >= floor * (1 - 1e-9)


class FlakyGP(GPModel):
    """A GP whose moments are NaN during the third and fourth objective evaluation of the
    first policy search after a fit (its traced calls, counted per fit), i.e. at L-BFGS trial
    points; untraced calls (the iteration's own rollout) are never NaN, however many
    evaluations the search made."""

    horizon = 8

    def fit(self, X, Y, rng=None):
        self.calls = 0
        return super().fit(X, Y, rng=rng)

    def predict_moments(self, m, S):
        from pilco_agent.autodiff import is_traced

        M, V, C = super().predict_moments(m, S)
        if is_traced(m, S):
            self.calls += 1
            if 2 * self.horizon < self.calls <= 4 * self.horizon:
                M = M * np.nan
        return M, V, C


def test_nan_objective_is_backed_off_and_learning_goes_on(monkeypatch):
    monkeypatch.setenv("PILCO_N_JOBS", "1")        # FlakyGP counts calls in this process
    a = PilcoAgent("linear", make_env(), seed=3, dynamics=FlakyGP(n_restarts=0, max_iter=30),
                   horizon=FlakyGP.horizon, opt_max_iter=6)
    a.learn(n_iterations=2)
    assert a.iteration == 2
    for r in a.history:
        assert r["opt_nan_backoffs"] >= 1
        assert np.isfinite(r["opt_value"]) and r["opt_value"] <= r["opt_initial_value"]
        assert np.isfinite(r["predicted_return"])
    assert np.all(np.isfinite(a.policy.get_params()))


def _healthy(agent, n_iter):
    assert agent.iteration == n_iter
    for r in agent.history:
        assert np.isfinite(r["predicted_return"]) and np.isfinite(r["opt_value"])
    assert np.all(np.isfinite(agent.last_trajectory.covs))
    assert np.all(np.isfinite(agent.policy.get_params()))


@pytest.mark.parametrize("dynamics", sorted(MODEL_KWARGS))
def test_duplicate_transitions_learning_goes_on(dynamics):
    a = PilcoAgent("linear", make_env(), seed=4, **tiny(dynamics))
    a.learn(n_iterations=1)
    k = a.n_trials
    arrays = a.buffer.to_arrays()                            # every transition twice
    doubled = {name: np.concatenate([v] * 2) for name, v in arrays.items()}
    doubled["trial_ids"] = np.concatenate([arrays["trial_ids"], arrays["trial_ids"] + k])
    a.buffer = TransitionBuffer.from_arrays(doubled, 2 * k)
    assert len(a.buffer) == 2 * len(arrays["states"]) and a.n_trials == 2 * k
    a.learn(n_iterations=1)
    _healthy(a, 2)


class StuckPendulum(gym.Wrapper):
    """The pendulum is blocked: every observation is the start state, whatever the torque."""

    def reset(self, **kw):
        obs, info = self.env.reset(**kw)
        self._obs = np.zeros_like(obs)
        return self._obs.copy(), info

    def step(self, action):
        _, r, term, trunc, info = self.env.step(action)
        return self._obs.copy(), r, term, trunc, info


@pytest.mark.parametrize("dynamics", sorted(MODEL_KWARGS))
def test_stuck_pendulum_constant_data_learning_goes_on(dynamics):
    a = PilcoAgent("linear", StuckPendulum(make_env()), seed=5, **tiny(dynamics))
    a.learn(n_iterations=2)
    assert np.all(a.next_states == a.states)              # targets are all exactly zero
    _healthy(a, 2)


@pytest.mark.parametrize("dynamics", sorted(MODEL_KWARGS))
def test_extreme_actions_learning_goes_on(dynamics):
    # a torque 20x the default (the pendulum spins through many turns in a trial) ...
    a = PilcoAgent("linear", make_env(u_max=50.0), seed=6, **tiny(dynamics))
    a.learn(n_iterations=1)
    assert np.max(np.abs(a.states[:, 0])) > 10           # fast spinning data
    # ... and a policy pushed deep into saturation before the next search
    a.policy.set_params(1e4 * np.sign(a.policy.get_params() + 1e-3))
    a.learn(n_iterations=1)
    _healthy(a, 2)
    assert np.all(np.abs(a.actions) <= 50.0)


def test_jitter_escalation_is_logged_and_counted(caplog):
    rng = np.random.default_rng(0)
    X = rng.normal(size=(6, 2))
    X = np.concatenate([X, X])                            # duplicated inputs
    Y = np.sin(X[:, :1])
    with caplog.at_level(logging.WARNING, logger="pilco_agent"):
        gp = GPModel.from_hyperparameters(X, Y, lengthscales=[[1.0, 1.0]],
                                          signal_variance=[1.0], noise_variance=[0.0])
    assert any("jitter" in r.getMessage() for r in caplog.records)
    M, V, _ = gp.predict_moments(np.zeros(2), 0.1 * np.eye(2))
    assert np.all(np.isfinite(M)) and np.all(np.isfinite(V))


class DivergingGP(GPModel):
    """A GP whose moment function refuses its input from the third call of a rollout on, as
    a model does when the predicted states have run off to non-finite inputs."""

    calls = 0

    def predict_moments(self, m, S):
        DivergingGP.calls += 1
        if DivergingGP.calls >= 3:
            raise ValueError("input mean contains NaN or inf")
        return super().predict_moments(m, S)


def test_a_rollout_whose_model_refuses_its_inputs_names_the_step_and_state():
    from pilco_agent.rollout import rollout
    a = PilcoAgent("linear", make_env(), seed=0, horizon=5, opt_max_iter=1)
    a.learn(n_iterations=1)
    gp = DivergingGP.from_hyperparameters(a.model.X, a.model.Y, a.model.lengthscales,
                                          a.model.signal_variance, a.model.noise_variance)
    DivergingGP.calls = 0
    m0, S0 = a.start_distribution()
    with pytest.raises(CovarianceError, match=r"iteration 9: the DivergingGP rollout broke down "
                                              r"at step 3 \(input mean contains NaN or inf\); "
                                              r"it started from a predicted state with mean"):
        rollout(gp, a.policy, a.cost, m0, S0, 5, a.layout, context="iteration 9")
