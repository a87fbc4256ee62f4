"""Figures PILCO users look at first: :func:`plot_trial` (a trial's predicted state
trajectory and cost with 2-sigma bands against what really happened) and
:func:`plot_learning` (predicted and actual return per iteration).

Importing this module changes no matplotlib setting. A figure is drawn with whatever backend
is active (a notebook's inline backend, a GUI window, Agg); only when a GUI backend is
selected and there is no display to open it on does :func:`pyplot` switch to Agg, so that
saving to a file still works on a headless machine.
"""
from __future__ import annotations

import os
import sys

import numpy as np

#: backends that need a display (a window system) to create a figure
GUI_BACKENDS = frozenset({"gtk3agg", "gtk3cairo", "gtk4agg", "gtk4cairo", "macosx", "qtagg",
                          "qtcairo", "qt5agg", "qt5cairo", "tkagg", "tkcairo", "wx", "wxagg",
                          "wxcairo"})


def has_display() -> bool:
    """Whether a window can be opened: always on macOS and Windows, else when ``DISPLAY`` or
    ``WAYLAND_DISPLAY`` is set."""
    if sys.platform == "darwin" or os.name == "nt":
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def pyplot():
    """``matplotlib.pyplot``, after switching to Agg if (and only if) the active backend is a
    GUI one and there is no display."""
    import matplotlib
    if matplotlib.get_backend().lower() in GUI_BACKENDS and not has_display():
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _finish(fig, path):
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
        pyplot().close(fig)
    return fig


def plot_trial(trajectory, trial, dt: float, state_names=None, title=None, path=None):
    """Predicted ``trajectory`` (a ``Trajectory`` of the rollout) against the real ``trial``
    (a :class:`~pilco_agent.agent.trials.Trial`: ``states [T, D]``, ``next_states [T, D]``,
    ``costs [T]``).

    One panel per state dimension and one for the immediate cost: predicted mean with a
    2-standard-deviation band, the real trajectory as dots. Saved as PNG when ``path`` is given;
    returns the figure.
    """
    means, covs = np.asarray(trajectory.means), np.asarray(trajectory.covs)
    D = means.shape[1]
    names = list(state_names) if state_names else [f"x{i}" for i in range(D)]
    plt = pyplot()
    real = np.concatenate([trial.states[:1], trial.next_states])
    T_pred, T_real = means.shape[0] - 1, real.shape[0] - 1
    t_pred = np.arange(T_pred + 1) * dt
    t_real = np.arange(T_real + 1) * dt
    fig, axes = plt.subplots(D + 1, 1, figsize=(7, 2.2 * (D + 1)), sharex=True)
    for i in range(D):
        ax = axes[i]
        sd = np.sqrt(np.maximum(covs[:, i, i], 0.0))
        ax.fill_between(t_pred, means[:, i] - 2 * sd, means[:, i] + 2 * sd, alpha=0.3,
                        color="C0", label="predicted ±2σ")
        ax.plot(t_pred, means[:, i], color="C0", label="predicted mean")
        ax.plot(t_real, real[:, i], "o", ms=3, color="C3", label="real trial")
        ax.set_ylabel(names[i])
    ax = axes[D]
    c, v = np.asarray(trajectory.cost_mean), np.asarray(trajectory.cost_var)
    sd = np.sqrt(np.maximum(v, 0.0))
    tc = t_pred[1:]
    ax.fill_between(tc, np.clip(c - 2 * sd, 0, None), c + 2 * sd, alpha=0.3, color="C0")
    ax.plot(tc, c, color="C0", label="predicted E[c] ±2σ")
    ax.plot(t_real[1:], trial.costs, "o", ms=3, color="C3", label="real cost")
    ax.set_ylabel("cost")
    ax.set_xlabel("time [s]")
    axes[0].legend(loc="best", fontsize=8)
    ax.legend(loc="best", fontsize=8)
    if title:
        fig.suptitle(title)
    return _finish(fig, path)


def plot_learning(history, path=None, title="PILCO learning"):
    """Predicted and real return ``J`` of each trial per iteration, successes marked (the
    prediction summed over the trial's steps; older records: over the planning horizon)."""
    plt = pyplot()
    it = [r["iteration"] for r in history]
    fig, ax = plt.subplots(figsize=(6, 3.2))
    ax.plot(it, [r.get("predicted_trial_return", r["predicted_return"]) for r in history], "o-",
            label="predicted J")
    ax.plot(it, [r["trial_return"] for r in history], "s-", label="real J")
    ok = [r["iteration"] for r in history if r.get("success")]
    if ok:
        ax.plot(ok, [r["trial_return"] for r in history if r.get("success")], "*", ms=12,
                color="C2", label="success")
    ax.set_xlabel("iteration")
    ax.set_ylabel("cumulative cost J")
    ax.set_title(title)
    ax.legend(fontsize=8)
    return _finish(fig, path)


def plot_agent_trial(agent, path=None):
    """The agent's last prediction against its last trial (after ``learn``)."""
    rec = agent.history[-1] if agent.history else {}
    if rec.get("model_diverged"):
        raise ValueError(f"the last iteration's model prediction diverged, so there is no "
                         f"prediction to plot against its trial ({rec['model_diverged']})")
    if agent.last_trajectory is None or agent.last_trial is None:
        raise ValueError("the agent has no learned trial to plot yet: call learn() first")
    title = (f"iteration {rec.get('iteration', '?')}: predicted J = "
             f"{rec.get('predicted_trial_return', rec.get('predicted_return', float('nan'))):.2f}"
             f", real J = "
             f"{rec.get('trial_return', float('nan')):.2f}")
    return plot_trial(agent.last_trajectory, agent.last_trial, agent.dt, agent.state_names,
                      title, path)
