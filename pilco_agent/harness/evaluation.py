"""The seeded evaluation episodes every agent is measured on, the common evaluation grid, and
the training callbacks that run them.

The grid (:class:`EvalGrid`, :func:`eval_grid`) is one set of interaction times for every
agent: a point per trial length (the env's episode, e.g. 40 steps = 4 s on the pendulum) up to
the first ``fine_seconds`` (60 s), then every ``coarse_seconds`` (20 s, rounded up to whole
trials) up to the budget. An SB3 agent is evaluated when its step count crosses a grid point
(:func:`sb3_eval_callback`), a PILCO agent after the first trial whose data (the steps its
policy was learned from) reach one (:func:`pilco_eval_callback`); both once more at the end
if the last point was not a grid point. An explicit ``eval_every = N`` is the grid of every
``N`` steps for SB3 (PILCO then evaluates after every trial, as before the grid existed).

Evaluation goes through stable-baselines3's own loop: a ``DummyVecEnv`` of one ``Monitor``-wrapped
env, seeded once with ``eval_seed`` (so every agent meets the same sequence of start states),
and :func:`stable_baselines3.common.evaluation.evaluate_policy` with deterministic actions. Its
per-step callback records the env's raw observation and reward (from
:class:`~pilco_agent.harness.agents.RawObservationInfo`, under any observation wrapper an SB3
agent sees), from which :func:`~pilco_agent.harness.metrics.episode_metrics` computes success
by the env's :class:`~pilco_agent.task.TaskSpec` (``None`` if it declares no success
measure), completion time and ``J = -sum(rewards)`` (the env's reward is ``-cost``).
"""
from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from pilco_agent.harness.agents import make_env
from pilco_agent.harness.metrics import episode_metrics, evaluation_summary
from pilco_agent.task import TaskSpec, task_spec_of


def env_clock(env) -> tuple[TaskSpec | None, float]:
    """``(task spec or None, dt)`` of an env: ``dt`` from its TaskSpec, else its ``dt``
    attribute, else 1 (interaction "seconds" are then steps)."""
    spec = task_spec_of(env)
    if spec is not None:
        return spec, float(spec.dt)
    return None, float(getattr(env.unwrapped, "dt", 1.0))


#: the common grid's settings (seconds of interaction): one point per trial up to
#: ``fine_seconds``, then every ``coarse_seconds`` (rounded up to whole trials)
DEFAULT_GRID = {"fine_seconds": 60.0, "coarse_seconds": 20.0}
#: the grid's step when the env declares no episode length (``max_episode_steps``)
FALLBACK_TRIAL_SECONDS = 4.0


@dataclasses.dataclass(frozen=True)
class EvalGrid:
    """Evaluation times in env steps: every ``step`` steps up to ``fine_until``, then every
    ``coarse_step`` after it (``step, 2 step, ..., fine_until, fine_until + coarse_step, ...``;
    ``fine_until`` is a multiple of ``step``)."""

    step: int
    fine_until: int
    coarse_step: int

    def __post_init__(self):
        for name in ("step", "fine_until", "coarse_step"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"EvalGrid.{name} must be >= 1, got {getattr(self, name)}")
        if self.fine_until % self.step:
            raise ValueError(f"EvalGrid.fine_until ({self.fine_until}) must be a multiple of "
                             f"step ({self.step})")

    @classmethod
    def every(cls, n: int) -> EvalGrid:
        """The grid of every ``n`` steps (an explicit ``eval_every``)."""
        return cls(int(n), int(n), int(n))

    def next_after(self, steps: int) -> int:
        """The first grid point strictly after ``steps``."""
        s = int(steps)
        if s < self.fine_until:
            return (s // self.step + 1) * self.step
        return self.fine_until + ((s - self.fine_until) // self.coarse_step + 1) * self.coarse_step

    def points(self, budget: int) -> list[int]:
        """The grid points ``<= budget``, ascending."""
        out, p = [], self.next_after(0)
        while p <= int(budget):
            out.append(p)
            p = self.next_after(p)
        return out


def eval_grid(env, fine_seconds: float = DEFAULT_GRID["fine_seconds"],
              coarse_seconds: float = DEFAULT_GRID["coarse_seconds"]) -> EvalGrid:
    """The common grid of an env: ``step`` = its trial (episode, ``max_episode_steps``; else
    :data:`FALLBACK_TRIAL_SECONDS`) in steps, fine up to the largest multiple of it within
    ``fine_seconds``, then every ``coarse_seconds`` rounded up to whole trials (pendulum, dt
    0.1: every 40 steps to 600, then every 200)."""
    _, dt = env_clock(env)
    trial = getattr(getattr(env, "spec", None), "max_episode_steps", None)
    trial = int(trial) if trial else max(1, round(FALLBACK_TRIAL_SECONDS / dt))
    per_trial = trial * dt
    fine = max(1, math.floor(float(fine_seconds) / per_trial + 1e-9))
    coarse = max(1, math.ceil(float(coarse_seconds) / per_trial - 1e-9))
    return EvalGrid(trial, fine * trial, coarse * trial)


class GridClock:
    """Which training clock readings are due for an evaluation on an :class:`EvalGrid`: the
    first reading at or after each grid point (several points crossed at once: one
    evaluation)."""

    def __init__(self, grid: EvalGrid):
        self.grid = grid
        self.next = grid.next_after(0)

    def due(self, steps: int) -> bool:
        if int(steps) < self.next:
            return False
        self.next = self.grid.next_after(int(steps))
        return True


def evaluate_agent(agent, env_id: str, env_kwargs: dict | None, kind: str | None, n_episodes: int,
                   eval_seed: int) -> dict:
    """Run ``n_episodes`` seeded episodes of ``agent`` (anything with SB3's ``predict``) on a
    fresh ``env_id`` made for ``kind`` (:func:`~pilco_agent.harness.agents.make_env`; ``None``:
    raw observations, as any PILCO kind).

    Returns :func:`evaluation_summary` of the episodes plus ``"episodes"`` (one
    :func:`episode_metrics` dict each) and ``"seconds_eval"``.
    """
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    if int(n_episodes) < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    t0 = time.perf_counter()
    vec = DummyVecEnv([lambda: Monitor(make_env(env_id, env_kwargs, kind, record_raw=True))])
    spec = task_spec_of(vec.envs[0])
    vec.seed(int(eval_seed))
    current = {"x": [], "c": []}
    episodes = []

    def on_step(local, _globals):
        info = local["info"]
        current["x"].append(info["raw_observation"])
        current["c"].append(-info["raw_reward"])
        if local["done"]:
            episodes.append(episode_metrics(np.array(current["x"]), current["c"], spec))
            current["x"], current["c"] = [], []

    try:
        rewards, _ = evaluate_policy(agent, vec, n_eval_episodes=int(n_episodes),
                                     deterministic=True, return_episode_rewards=True,
                                     callback=on_step)
    finally:
        vec.close()
    if len(episodes) != int(n_episodes):
        raise RuntimeError(f"expected {n_episodes} evaluation episodes, recorded {len(episodes)}")
    # Monitor's returns are -J rounded to 6 decimals: a consistency check of the bookkeeping
    if not np.allclose(-np.asarray(rewards), [e["J"] for e in episodes], atol=1e-4):
        raise RuntimeError("evaluation bookkeeping mismatch between Monitor returns and costs")
    out = evaluation_summary(episodes)
    out["episodes"] = episodes
    out["seconds_eval"] = time.perf_counter() - t0
    return out


class EvalSchedule:
    """Runs the evaluation and stores it with the training clock (``timesteps``, ``trials``,
    ``interaction_seconds``, training wall seconds so far)."""

    def __init__(self, env_id, env_kwargs, kind, n_episodes, eval_seed, dt):
        self.args = (env_id, env_kwargs, kind, n_episodes, eval_seed)
        self.dt = float(dt)
        self.evaluations: list[dict] = []
        self.seconds_eval = 0.0

    def __call__(self, agent, timesteps: int, trials: int, train_seconds: float, **extra):
        ev = evaluate_agent(agent, *self.args)
        self.seconds_eval += ev["seconds_eval"]
        ev.update(timesteps=int(timesteps), trials=int(trials),
                  interaction_seconds=float(timesteps) * self.dt,
                  seconds_train=float(train_seconds), **extra)
        self.evaluations.append(ev)
        return ev


def pilco_eval_callback(schedule: EvalSchedule, t_start: float, on_iteration=None,
                        grid: EvalGrid | None = None):
    """A PilcoAgent callback evaluating after every trial (``grid=None``) or after the first
    trial whose data reach each point of ``grid`` and after the last trial
    (``on_iteration(agent, record)`` is called first, every iteration, e.g. for model
    snapshots).

    The evaluated policy was learned from the data *before* the iteration's trial (the trial is
    that policy's own run), so its ``timesteps`` exclude the trial, as an SB3 evaluation at step
    ``t`` scores a policy trained on ``t`` steps (the grid is read on this clock);
    ``timesteps_with_trial`` includes it."""
    from pilco_agent.callbacks import Callback

    clock = None if grid is None else GridClock(grid)

    class _EvalAfterTrial(Callback):
        def __init__(self):
            self.pending = None       # the last iteration's clock if it was not evaluated

        def _evaluate(self, agent, trained_on, iteration):
            train_s = time.perf_counter() - t_start - schedule.seconds_eval
            schedule(agent, trained_on, agent.n_trials, train_s, iteration=int(iteration),
                     timesteps_with_trial=int(agent.num_timesteps))

        def on_iteration_end(self, agent, record):
            if on_iteration is not None:
                on_iteration(agent, record)
            # env steps (the grid's clock), not agent steps: they differ with action_repeat
            trained_on = agent.num_timesteps - int(record["trial_env_steps"])
            if clock is None or clock.due(trained_on):
                self._evaluate(agent, trained_on, agent.iteration)
                self.pending = None
            else:
                self.pending = (trained_on, int(agent.iteration))
            return True

        def on_training_end(self, agent):
            if self.pending is not None:
                self._evaluate(agent, *self.pending)
                self.pending = None

    return _EvalAfterTrial()


def sb3_eval_callback(schedule: EvalSchedule, eval_every, t_start: float):
    """An SB3 callback evaluating when the step count crosses a point of ``eval_every`` (an
    :class:`EvalGrid`, or an int ``N``: every ``N`` steps) and once at the end (if the last
    step was not an evaluation step). Counts finished training episodes."""
    from stable_baselines3.common.callbacks import BaseCallback

    if isinstance(eval_every, EvalGrid):
        grid = eval_every
    else:
        if isinstance(eval_every, bool) or int(eval_every) < 1:
            raise ValueError(f"eval_every must be an EvalGrid or an int >= 1, got "
                             f"{eval_every!r}")
        grid = EvalGrid.every(int(eval_every))
    clock = GridClock(grid)

    class _EvalEvery(BaseCallback):
        def __init__(self):
            super().__init__(verbose=0)
            self.episodes = 0
            self.in_progress = False
            self.last_eval = -1

        def _evaluate(self):
            train_s = time.perf_counter() - t_start - schedule.seconds_eval
            # an episode in progress counts as a trial, as a PILCO trial would
            schedule(self.model, self.num_timesteps, self.episodes + int(self.in_progress),
                     train_s)
            self.last_eval = self.num_timesteps

        def _on_step(self) -> bool:
            dones = np.atleast_1d(self.locals.get("dones", False))
            self.episodes += int(np.sum(dones))
            self.in_progress = not bool(dones[-1])
            if clock.due(self.num_timesteps):
                self._evaluate()
            return True

        def _on_training_end(self) -> None:
            if self.last_eval != self.num_timesteps:
                self._evaluate()

    return _EvalEvery()


def sb3_progress_callback(total: int, desc: str = "SB3 steps"):
    """A tqdm bar over an SB3 agent's environment steps (SB3's own bar needs ``rich``)."""
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm.auto import tqdm

    class _Bar(BaseCallback):
        def _on_training_start(self):
            self.bar = tqdm(total=int(total), desc=desc, unit="step")

        def _on_step(self) -> bool:
            self.bar.update(1)
            return True

        def _on_training_end(self):
            self.bar.close()

    return _Bar()
