"""fusion.parallel: worker threads per estimator, ordered joins, late results kept, the API hook."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from fusion.api import InHandTracker
from fusion.errors import FusionError
from fusion.health import ESTIMATOR_FAILED
from fusion.parallel import EstimatorPool
from fusion.protocols import Frame
from fusion.types import Measurement
from tests.test_api import Synthetic, run, trajectory

COV = np.diag([0.01, 0.01, 1e-4])


class Recorder:
    """Answers each frame with a measurement (previous -> this index) after ``delay(index)`` s,
    recording the thread and the frame object it saw."""

    inputs = frozenset({"tactile"})

    def __init__(self, name, delay=lambda i: 0.0):
        self.name, self.delay = name, delay
        self.threads, self.frames = set(), []

    def reset(self, *, first_frame):
        self.last = first_frame.index

    def update(self, *, frame):
        self.threads.add(threading.get_ident())
        self.frames.append(frame)
        time.sleep(self.delay(frame.index))
        m = Measurement(mean=np.zeros(3), covariance=COV, i0=self.last, i1=frame.index,
                        t0=0.0, t1=float(frame.index), source=self.name)
        self.last = frame.index
        return m


def frames(n):
    tac = np.zeros((4, 4), np.uint8)
    return [Frame(index=t, stamp=t / 15, tactile=tac) for t in range(1, n + 1)]


def test_outcomes_come_in_estimator_order_from_one_thread_each_without_copies():
    # the first estimator is the slowest, so threads finish in the reverse order
    ests = [Recorder("a", lambda i: 0.02), Recorder("b", lambda i: 0.005), Recorder("c")]
    pool = EstimatorPool(ests)
    for e in ests:
        e.reset(first_frame=Frame(index=0, stamp=0.0))
    for f in frames(5):
        out = pool.step(f)
        assert [o.estimator.name for o in out] == ["a", "b", "c"]
        assert all(o.index == f.index and o.result.i1 == f.index for o in out)
    for e in ests:
        assert len(e.threads) == 1 and threading.get_ident() not in e.threads
    assert len(set.union(*(e.threads for e in ests))) == 3
    tac = np.ones((4, 4), np.uint8)
    f = Frame(index=6, stamp=0.4, tactile=tac)
    pool.step(f)
    assert all(e.frames[-1] is f and e.frames[-1].tactile is tac for e in ests)  # no copies
    pool.close()
    with pytest.raises(FusionError, match="closed"):
        pool.step(f)


def test_a_late_measurement_arrives_at_the_next_step_never_lost():
    slow = Recorder("slow", lambda i: 0.15 if i == 3 else 0.0)
    fast = Recorder("fast")
    pool = EstimatorPool([slow, fast], deadline_s=0.03)
    for e in (slow, fast):
        e.reset(first_frame=Frame(index=0, stamp=0.0))
    got = {}
    for f in frames(8):
        got[f.index] = [(o.estimator.name, o.index) for o in pool.step(f)]
    got["end"] = [(o.estimator.name, o.index) for o in pool.wait()]
    assert got[3] == [("fast", 3)]  # the slow one missed the deadline at step 3
    late = [k for k, v in got.items() if ("slow", 3) in v]
    assert late and late[0] != 3
    seen = [x for v in got.values() for x in v]
    assert sorted(i for n, i in seen if n == "slow") == list(range(1, 9))  # every frame, once
    assert sorted(i for n, i in seen if n == "fast") == list(range(1, 9))
    # within one estimator, frames stay in index order
    assert [i for n, i in seen if n == "slow"] == list(range(1, 9))


def test_backlog_is_bounded():
    slow = Recorder("slow", lambda i: 0.03)
    pool = EstimatorPool([slow], deadline_s=0.0, max_backlog=2)
    slow.reset(first_frame=Frame(index=0, stamp=0.0))
    t0 = time.perf_counter()
    n = sum(len(pool.step(f)) for f in frames(6)) + len(pool.wait())
    assert n == 6
    assert time.perf_counter() - t0 >= 5 * 0.03  # the steps waited for the worker


def test_bad_arguments_are_refused():
    with pytest.raises(FusionError, match="deadline_s"):
        EstimatorPool([], deadline_s=-1)
    with pytest.raises(FusionError, match="max_backlog"):
        EstimatorPool([], max_backlog=0)
    with pytest.raises(FusionError, match="run"):
        EstimatorPool([Recorder("a")]).step(frames(1)[0], run=[True, False])


@pytest.mark.parametrize("backend", ["graph", "ekf"])
def test_parallel_tracker_equals_the_sequential_one(backend):
    changes = trajectory(30)

    def ests():
        return [Synthetic(changes, name="a", alpha=0.3, seed=0), Synthetic(changes, name="b", seed=1),
                Synthetic(changes, name="broken", raise_from=7, seed=2)]

    seq = run(InHandTracker(estimators=ests(), backend=backend), changes)
    par = run(InHandTracker(estimators=ests(), backend=backend, parallel=True), changes)
    for s, p in zip(seq, par):
        assert s.to_json() == p.to_json()
    assert f"{ESTIMATOR_FAILED}:broken" in par[-1].health
    with pytest.raises(RuntimeError, match="exploded"):
        run(InHandTracker(estimators=[Synthetic(changes, raise_from=2)], strict=True, parallel=True),
            changes)


def test_parallel_tracker_with_a_deadline_fuses_the_late_measurement():
    changes = trajectory(21)

    class Slow(Synthetic):
        def update(self, *, frame):
            if frame.index == 5:
                time.sleep(0.2)
            return super().update(frame=frame)

    tr = InHandTracker(estimators=[Slow(changes, name="slow")], backend="graph", parallel=True,
                       deadline_s=0.02)
    states = run(tr, changes[:20])
    time.sleep(0.3)
    tac = np.zeros((4, 4), np.uint8)
    states.append(tr.step(tactile=tac, stamp=20 / 15))
    c = states[-1].counters
    # every measurement, the late one included
    assert c.accepted == 20 and c.rejected_stale == 0 and c.estimator_errors == 0
    assert states[5].counters.accepted < 5  # at step 5 the measurement was not there yet


def test_factory_config_field_turns_it_on():
    from estimators.errors import EstimatorError
    from estimators.factory import build

    changes = trajectory(10)
    reg = {"synthetic": lambda sensor, params: Synthetic(changes)}
    cfg = {"estimators": [{"name": "synthetic"}], "parallel": True}
    seq = run(build({**cfg, "parallel": False}, registry=reg), changes)
    par = run(build(cfg, registry=reg), changes)
    assert [s.to_json() for s in seq] == [p.to_json() for p in par]
    with pytest.raises(EstimatorError, match="deadline_s"):
        build({**cfg, "deadline_s": -1.0}, registry=reg)
