"""Callbacks and the per-iteration logger of :class:`~pilco_agent.agent.PilcoAgent`.

A callback sees the agent at three moments: ``on_training_start(agent)``,
``on_iteration_end(agent, record) -> bool`` (return ``False`` to stop learning) and
``on_training_end(agent)``. A plain function ``f(agent, record) -> bool | None`` is accepted
as an iteration-end callback.

The :class:`Logger` keeps one record (a flat dict) per iteration, prints a summary line when
``verbose >= 1`` and appends rows to a CSV file when given a path.
"""
from __future__ import annotations

import csv
import os
import sys


class Callback:
    """Base class; override what you need."""

    def on_training_start(self, agent) -> None:
        pass

    def on_iteration_end(self, agent, record: dict) -> bool:
        return True

    def on_training_end(self, agent) -> None:
        pass


class FunctionCallback(Callback):
    """Wraps ``f(agent, record) -> bool | None`` (``None`` means continue)."""

    def __init__(self, fn):
        self.fn = fn

    def on_iteration_end(self, agent, record):
        out = self.fn(agent, record)
        return True if out is None else bool(out)


class CallbackList(Callback):
    """Runs several callbacks; stops when any iteration-end callback returns ``False``."""

    def __init__(self, callbacks):
        self.callbacks = list(callbacks)

    def on_training_start(self, agent):
        for c in self.callbacks:
            c.on_training_start(agent)

    def on_iteration_end(self, agent, record):
        results = [c.on_iteration_end(agent, record) for c in self.callbacks]
        return all(r is not False for r in results)

    def on_training_end(self, agent):
        for c in self.callbacks:
            c.on_training_end(agent)


def make_callback(callback) -> Callback:
    """``None``, a :class:`Callback`, a function or a list of those -> one :class:`Callback`."""
    if callback is None:
        return Callback()
    if isinstance(callback, Callback):
        return callback
    if isinstance(callback, (list, tuple)):
        return CallbackList([make_callback(c) for c in callback])
    if callable(callback):
        return FunctionCallback(callback)
    raise TypeError(f"callback must be a Callback, a function or a list of them, got "
                    f"{type(callback).__name__}")


SUMMARY_KEYS = [
    ("iteration", "it", "{:d}"), ("n_data", "data", "{:d}"), ("horizon", "T", "{:d}"),
    ("predicted_trial_return", "J pred", "{:.2f}"), ("trial_return", "J trial", "{:.2f}"),
    ("success", "ok", "{}"), ("seconds_fit", "fit s", "{:.1f}"),
    ("seconds_policy", "opt s", "{:.1f}"), ("opt_iterations", "opt it", "{:d}"),
]
_SUMMARY_NAMES = frozenset(key for key, _, _ in SUMMARY_KEYS)


class Logger:
    """Per-iteration records to memory, stdout (``verbose >= 1``) and optionally CSV."""

    def __init__(self, verbose: int = 0, csv_path: str | None = None, stream=None):
        self.verbose = int(verbose)
        self.csv_path = csv_path
        self.stream = stream or sys.stdout
        self.records: list[dict] = []
        self._header_printed = False

    def record(self, rec: dict, log: bool = True) -> None:
        self.records.append(dict(rec))
        if log and self.verbose >= 1:
            self._print(rec)
        if self.csv_path:
            self._append_csv(rec)

    def _print(self, rec):
        if not self._header_printed:
            print(" | ".join(f"{h:>8}" for _, h, _ in SUMMARY_KEYS), file=self.stream)
            self._header_printed = True
        cells = []
        for key, _, fmt in SUMMARY_KEYS:
            v = rec.get(key)
            try:
                cells.append(f"{fmt.format(v):>8}" if v is not None else f"{'-':>8}")
            except (ValueError, TypeError):
                cells.append(f"{str(v):>8}")
        print(" | ".join(cells), file=self.stream, flush=True)
        if self.verbose >= 2:
            extra = {k: v for k, v in rec.items() if k not in _SUMMARY_NAMES}
            print("    " + ", ".join(f"{k}={v}" for k, v in extra.items()), file=self.stream)

    def _append_csv(self, rec):
        flat = {k: v for k, v in rec.items() if not isinstance(v, (list, dict))}
        new = not os.path.exists(self.csv_path)
        if not new:
            with open(self.csv_path, newline="") as fh:
                header = next(csv.reader(fh), [])
            keys = header + [k for k in flat if k not in header]
        else:
            keys = list(flat)
        with open(self.csv_path, "a", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore")
            if new:
                writer.writeheader()
            writer.writerow(flat)
