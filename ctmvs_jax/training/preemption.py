"""Stopping a run cleanly on SIGTERM (cluster preemption) or Ctrl-C.

:class:`StopRequest` turns the first SIGTERM / SIGINT into a flag that the loop reads after each
step; the loop then saves a checkpoint at that step and returns (``train.py`` prints one line and
exits with ``128 + signal``). A second Ctrl-C interrupts at once. With several processes the
decision is orbax's preemption sync point (``CheckpointManager.reached_preemption``, JAX's
preemption service), so that every host stops at the same step; on one process the local flag
decides (no Python handler is installed then: it would hide SIGTERM from JAX's service).
"""

from __future__ import annotations

import signal
import threading

import jax

__all__ = ["StopRequest"]


class StopRequest:
    """A context manager catching SIGTERM and SIGINT (on the main thread; elsewhere it does
    nothing). ``received``: the first signal, or None."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self):
        self.received: signal.Signals | None = None
        self._previous = {}

    def _handle(self, signum, frame):
        if self.received is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt  # the second Ctrl-C: stop now
        self.received = signal.Signals(signum)

    def __enter__(self) -> "StopRequest":
        # With several processes JAX's preemption service handles SIGTERM (a Python handler
        # here would hide the signal from it) and the hosts agree through it.
        if jax.process_count() == 1 and threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}

    def should_stop(self, iteration: int, manager=None) -> bool:
        """Whether to save and stop after ``iteration`` (all processes agree)."""
        if jax.process_count() > 1 and manager is not None:
            if manager.reached_preemption(int(iteration)):
                self.received = self.received or signal.SIGTERM
                return True
            return False
        return self.received is not None
