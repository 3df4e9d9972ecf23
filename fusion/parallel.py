"""Estimators in parallel: one worker thread per estimator, results joined per step in order.

The classical estimators spend their time in OpenCV and KISS-ICP and DGML in onnxruntime or
torch, all of which release the GIL, so threads overlap them on a multi-core CPU: a step's wall
time becomes about the slowest estimator's instead of their sum (the CPU time stays the sum).

Contract (:meth:`EstimatorPool.step`):

* the frame is handed to every worker as the same :class:`~fusion.protocols.Frame` object (no
  copies; do not write into its arrays while a step may still be running on them);
* each estimator only ever runs in its own worker thread, one frame after another in index order,
  so estimators need no locking;
* results come back in the order of the estimator list (frames in index order within one
  estimator), whatever the order the threads finish in;
* ``deadline_s=None`` (default) waits for every estimator: the output equals the sequential
  loop's. With a deadline, a result not ready in time is returned by the next ``step`` (before
  that step's own), never lost; a worker more than ``max_backlog`` frames behind is waited for,
  so latency and memory stay bounded.

An estimator's exception is returned as a value (the caller decides, as for the sequential loop).
"""

from __future__ import annotations

import collections
import threading
import weakref
from dataclasses import dataclass
from typing import Any, Sequence

from fusion.errors import FusionError
from fusion.protocols import Estimator, Frame


@dataclass(frozen=True)
class Outcome:
    """One estimator's answer to one frame: ``result`` (a Measurement or None) or ``error``."""

    estimator: Estimator
    index: int
    result: Any = None
    error: BaseException | None = None


class _Worker:
    """One estimator and its thread; ``done`` is the pool's condition (shared by all workers)."""

    def __init__(self, est: Estimator, done: threading.Condition) -> None:
        self.est, self.done = est, done
        self.inbox: collections.deque[Frame | None] = collections.deque()
        self.wake = threading.Condition(threading.Lock())
        self.out: collections.deque[Outcome] = collections.deque()
        self.pending = 0  # frames handed over whose outcome is not in ``out`` yet
        self.thread = threading.Thread(target=self._run, name=f"estimator-{est.name}", daemon=True)
        self.thread.start()

    def put(self, frame: Frame | None) -> None:
        with self.wake:
            self.inbox.append(frame)
            self.wake.notify()

    def _run(self) -> None:
        while True:
            with self.wake:
                while not self.inbox:
                    self.wake.wait()
                frame = self.inbox.popleft()
            if frame is None:
                return
            try:
                out = Outcome(self.est, frame.index, result=self.est.update(frame=frame))
            except BaseException as exc:  # handed to the caller (a dead worker would hang the step)
                out = Outcome(self.est, frame.index, error=exc)
            with self.done:
                self.out.append(out)
                self.pending -= 1
                self.done.notify_all()


def _stop(workers: list[_Worker]) -> None:
    for w in workers:
        w.put(None)


class EstimatorPool:
    """Worker threads for ``estimators`` (see the module docstring). ``deadline_s``: seconds a
    step waits for the estimators (None = all of them, same output as sequential);
    ``max_backlog``: frames a late estimator may fall behind before a step waits for it."""

    def __init__(self, estimators: Sequence[Estimator], *, deadline_s: float | None = None,
                 max_backlog: int = 2) -> None:
        if deadline_s is not None and not deadline_s >= 0:
            raise FusionError(f"deadline_s: expected None or seconds >= 0, got {deadline_s!r}")
        if max_backlog < 1:
            raise FusionError(f"max_backlog: expected an integer >= 1, got {max_backlog!r}")
        self.deadline_s, self.max_backlog = deadline_s, int(max_backlog)
        self._done = threading.Condition(threading.Lock())
        self._workers = [_Worker(e, self._done) for e in estimators]
        self._closer = weakref.finalize(self, _stop, self._workers)  # threads end with the pool

    @property
    def estimators(self) -> list[Estimator]:
        return [w.est for w in self._workers]

    def step(self, frame: Frame, *, run: Sequence[bool] | None = None) -> list[Outcome]:
        """Hand ``frame`` to the estimators selected by ``run`` (default all) and return every
        outcome ready by the deadline: late ones of earlier frames first, in estimator order."""
        if self._closer.alive is False:
            raise FusionError("EstimatorPool.step: the pool is closed")
        run = [True] * len(self._workers) if run is None else list(run)
        if len(run) != len(self._workers):
            raise FusionError(f"run: expected {len(self._workers)} flags, got {len(run)}")
        with self._done:
            for w, r in zip(self._workers, run):
                w.pending += int(r)
        for w, r in zip(self._workers, run):
            if r:
                w.put(frame)
        with self._done:
            self._done.wait_for(lambda: all(w.pending == 0 for w in self._workers),
                                timeout=self.deadline_s)
            self._done.wait_for(lambda: all(w.pending < self.max_backlog for w in self._workers))
            return [o for w in self._workers for o in self._drain(w)]

    @staticmethod
    def _drain(w: _Worker) -> list[Outcome]:
        out = list(w.out)
        w.out.clear()
        return out

    def wait(self) -> list[Outcome]:
        """Wait for every worker to finish its frames; their outcomes in estimator order."""
        with self._done:
            self._done.wait_for(lambda: all(w.pending == 0 for w in self._workers))
            return [o for w in self._workers for o in self._drain(w)]

    def close(self) -> None:
        """Stop the worker threads (after their current frames)."""
        self._closer()
        for w in self._workers:
            w.thread.join()
