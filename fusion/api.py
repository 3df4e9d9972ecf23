"""The planner facade: ``InHandTracker`` streams frames through estimators into a tracker.

Frames (paper Sec. IV-B; :mod:`fusion.frames`): the tracker estimates the in-hand pose change
``dp_t`` (hand frame at contact). With the pre-grasp object pose ``P`` (robot frame, covariance
``S_P``) and gripper poses ``G_t`` (robot frame, exact from kinematics; omitted = identity and
still), the outputs are

* ``in_hand``: the object pose in the gripper frame ``q_t = dp_t . q_0``, ``q_0 = inv(G_0) . P``;
* ``world``:   ``H_R_Ot = G_t . q_t``;

both with covariance ``Ad(inv(q_0)) C_dp Ad(inv(q_0))^T + S_P`` (tangent of the output pose;
``G_t`` adds none; the pre-grasp error and the tracker error are independent).

Estimators are passed as objects implementing :class:`fusion.protocols.Estimator` (fusion never
imports ``estimators``); an estimator that raises or returns None is counted, never fatal, and
raises ``estimator_failed:<name>`` after a streak (``strict=True`` re-raises instead).
"""

from __future__ import annotations

import copy
import json
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from fusion import se2
from fusion import slip as slip_model
from fusion.errors import FusionError
from fusion.hypotheses import Hypotheses, SlipHypothesis
from fusion.health import BAD_GRIPPER_POSE, DISAGREEMENT, GateMonitor, HealthCounters
from fusion.parallel import EstimatorPool
from fusion.protocols import Estimator, Frame
from fusion.slip import SlipState
from fusion.trackers.base import Tracker, exact_start
from fusion.types import Measurement, PoseEstimate, check_covariance


def _backends() -> dict[str, type]:
    from fusion.trackers import DeadReckoning, EKFTracker, FactorGraphTracker

    return {"graph": FactorGraphTracker, "ekf": EKFTracker, "dead_reckoning": DeadReckoning}


def _yaw_quaternion(theta: float) -> dict[str, float]:
    return {"x": 0.0, "y": 0.0, "z": float(np.sin(theta / 2.0)), "w": float(np.cos(theta / 2.0))}


@dataclass(frozen=True)
class TrackState:
    """The tracker's answer at one step.

    ``change``: in-hand pose change ``dp_t`` since contact; ``in_hand``: object pose in the
    gripper frame; ``world``: object pose in the robot frame (all mm/mm/rad, covariances in the
    pose's tangent space). ``alpha`` / ``beta``: gate values of this step's DGML measurement
    (None without one). ``health``: named flags (:mod:`fusion.health`, then the input-quality
    flags the step's measurements carried, ``Measurement.health``). ``counters``: totals.
    ``slip``: slip probability, flag and evidence (:mod:`fusion.slip`). ``hypotheses``: with a
    contact-bound estimator (gel markers), ``change`` is the mixture of the stick and slip
    tracks weighed by the largest ``slip.probability`` since contact, and these are the two
    tracks (None otherwise: :mod:`fusion.hypotheses`).
    """

    index: int
    stamp: float
    change: PoseEstimate
    in_hand: PoseEstimate
    world: PoseEstimate
    alpha: float | None = None
    beta: float | None = None
    health: tuple[str, ...] = ()
    counters: HealthCounters = field(default_factory=HealthCounters)
    slip: SlipState = field(default_factory=SlipState)
    hypotheses: Hypotheses | None = None

    def to_dict(self) -> dict[str, Any]:
        def est(e: PoseEstimate) -> dict[str, Any]:
            return {"pose": e.pose.tolist(), "covariance": e.covariance.tolist()}

        return {"index": self.index, "stamp": self.stamp, "change": est(self.change),
                "in_hand": est(self.in_hand), "world": est(self.world), "alpha": self.alpha,
                "beta": self.beta, "health": list(self.health), "counters": self.counters.to_dict(),
                "slip": self.slip.to_dict(),
                "hypotheses": None if self.hypotheses is None else self.hypotheses.to_dict()}

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    def to_ros_pose_with_covariance(self, *, frame: str = "world", unit: str = "m") -> dict[str, Any]:
        """``geometry_msgs/PoseWithCovariance`` layout of ``frame`` ("world" or "in_hand").

        Position in metres (``unit="m"``, ROS REP 103) or millimetres (``"mm"``); orientation a
        yaw quaternion; ``covariance`` 36 floats, row-major 6x6 over (x, y, z, roll, pitch, yaw),
        planar entries (x, y, yaw) filled, the rest 0. ROS gives pose covariance along the parent
        frame's axes, so the tangent covariance is rotated: ``Rb(theta) C Rb(theta)^T``.
        """
        if frame not in ("world", "in_hand"):
            raise FusionError(f"frame: expected 'world' or 'in_hand', got {frame!r}")
        return ros_pose_with_covariance(getattr(self, frame), unit=unit)


def ros_pose_with_covariance(estimate: PoseEstimate, *, unit: str = "m") -> dict[str, Any]:
    """The one planar pose -> ``geometry_msgs/PoseWithCovariance`` conversion (see
    :meth:`TrackState.to_ros_pose_with_covariance`): metres (``"m"``) or millimetres
    (``"mm"``), yaw quaternion, covariance rotated from the pose tangent to the parent axes."""
    if unit not in ("m", "mm"):
        raise FusionError(f"unit: expected 'm' or 'mm', got {unit!r}")
    e = estimate
    s = 1e-3 if unit == "m" else 1.0
    c, sn = np.cos(e.pose[2]), np.sin(e.pose[2])
    rb = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
    cov3 = rb @ e.covariance @ rb.T * np.outer([s, s, 1.0], [s, s, 1.0])
    cov6 = np.zeros((6, 6))
    planar = [0, 1, 5]
    cov6[np.ix_(planar, planar)] = cov3
    return {"pose": {"position": {"x": float(e.pose[0] * s), "y": float(e.pose[1] * s), "z": 0.0},
                     "orientation": _yaw_quaternion(float(e.pose[2]))},
            "covariance": [float(v) for v in cov6.ravel()]}


class InHandTracker:
    """Step-by-step in-hand pose tracking for a planner.

    ``estimators``: objects with the Estimator protocol. ``backend``: a started-never
    :class:`~fusion.trackers.base.Tracker` instance, or a name ("graph", "ekf",
    "dead_reckoning") built with defaults. ``strict``: re-raise estimator exceptions.
    ``parallel``: run each estimator in its own worker thread (:mod:`fusion.parallel`; same
    output as sequential unless ``deadline_s`` lets a late measurement arrive one step later).
    Estimators with ``contact_bound = True`` (they measure the gel, not the object) get a
    second back-end, a copy of ``backend``, that follows the slip hypothesis without them
    (:mod:`fusion.hypotheses`); ``slip_track=False`` keeps the single track.
    """

    def __init__(self, *, estimators: Sequence[Estimator], backend: Tracker | str = "graph",
                 monitor: GateMonitor | None = None, strict: bool = False,
                 parallel: bool = False, deadline_s: float | None = None, slip_track: bool = True) -> None:
        for e in estimators:
            if not isinstance(e, Estimator):
                raise FusionError(f"estimators: {type(e).__name__} does not implement the Estimator "
                                  f"protocol (name, inputs, reset, update)")
        if isinstance(backend, str):
            table = _backends()
            if backend not in table:
                raise FusionError(f"backend: expected one of {sorted(table)} or a Tracker, got {backend!r}")
            backend = table[backend]()
        if not isinstance(backend, Tracker):
            raise FusionError(f"backend: expected a Tracker or a name, got {type(backend).__name__}")
        self.estimators, self.tracker = list(estimators), backend
        self.monitor = monitor or GateMonitor()
        self.strict = strict
        self._index = -1
        self._pool = EstimatorPool(self.estimators, deadline_s=deadline_s) if parallel else None
        bound = frozenset(e.name for e in self.estimators if getattr(e, "contact_bound", False) is True)
        self._hypothesis = SlipHypothesis(backend=_copy(backend), sources=bound) if bound and slip_track else None

    def start(self, *, pre_grasp_pose: Any, covariance: Any, gripper_pose: Any = None,
              stamp: float = 0.0, camera: np.ndarray | None = None,
              tactile: np.ndarray | None = None) -> TrackState:
        """Begin a grasp at contact (step 0) with the pre-grasp pose ``P`` (3,) and its (3, 3)
        covariance; ``gripper_pose`` (3,) is ``G_0`` (None = identity)."""
        prior = PoseEstimate(pose=pre_grasp_pose, covariance=check_covariance("covariance", covariance),
                             stamp=stamp)
        self._g0 = np.zeros(3) if gripper_pose is None else PoseEstimate(
            pose=gripper_pose, covariance=np.eye(3), stamp=stamp).pose
        self._prior = prior
        self._g_last = self._g0
        self._q0 = se2.between(self._g0, prior.pose)
        self._ad = se2.adjoint(se2.inverse(self._q0))
        self._index = 0
        self._history: deque[tuple[float, np.ndarray]] = deque()   # (stamp, dp) for the slip rate
        self._slip = slip_model.SlipMonitor()   # fused change per step: estimator-vs-fused spans
        self.monitor.reset()
        self.tracker.start(prior=exact_start(stamp), index=0)
        if self._hypothesis is not None:
            self._hypothesis.start(stamp=stamp, index=0)
        first = Frame(index=0, stamp=float(stamp), camera=camera, tactile=tactile)
        if self._pool is not None:
            self._pool.wait()  # late outcomes of the previous grasp belong to it: dropped
        for e in self.estimators:
            self._guard(e, lambda e=e: e.reset(first_frame=first))
        return self._state(self._g0, None)

    def _guard(self, est: Estimator, call) -> tuple[bool, Any]:
        try:
            return True, call()
        except Exception:  # bad sensor content must not crash the tracker (house rule)
            if self.strict:
                raise
            self.tracker.health.estimator_error()
            return False, None

    def step(self, *, camera: np.ndarray | None = None, tactile: np.ndarray | None = None,
             gripper_pose: Any = None, stamp: float, index: int | None = None) -> TrackState:
        """Feed one step's frames (None = missing) and the gripper pose ``G_t`` (None = still at
        ``G_0``). ``index`` skips ahead (missing steps grow the covariance); default next step."""
        if self._index < 0:
            raise FusionError("InHandTracker.step: call start(...) first")
        self._index = self._index + 1 if index is None else int(index)
        if self._index <= self.tracker.index:
            raise FusionError(f"InHandTracker.step: index {self._index} is not after {self.tracker.index}")
        self.tracker.advance(index=self._index, stamp=stamp)
        if self._hypothesis is not None:
            self._hypothesis.advance(index=self._index, stamp=stamp)
        frame = Frame(index=self._index, stamp=float(stamp), camera=camera, tactile=tactile)
        gate, ms = self._run_estimators(frame)
        # Every measurement goes in, in estimator order: the tracker resolves the step's
        # measurements together (robust fusion, fusion.trackers.robust_step), so the order
        # does not matter and none is judged against a belief another one of them shaped.
        for m in ms:
            self.tracker.add(measurement=m)
        if self._hypothesis is not None:
            self._hypothesis.add(ms)
        self.monitor.gate(None if gate is None else gate[0])
        g = self._g0 if gripper_pose is None else np.asarray(gripper_pose, np.float64)
        extra: tuple[str, ...] = ()
        if g.shape != (3,) or not np.all(np.isfinite(g)):
            g, extra = self._g_last, (BAD_GRIPPER_POSE,)  # hold the last good kinematics reading
        self._g_last = g
        return self._state(g, gate, extra, ms)

    def _run_estimators(self, frame: Frame) -> tuple[tuple[float, float] | None, list[Measurement]]:
        """Every estimator on one frame (skipped when one of its inputs is missing): the DGML
        gate values of the step (or None) and the measurements, in estimator order."""
        gate, ms = None, []
        for e, ok, m in self._updates(frame):
            self.monitor.estimator(e.name, ok=ok and m is not None)
            if isinstance(m, Measurement):
                gate = gate or self._gate(m)
                ms.append(m)
        return gate, ms

    def _updates(self, frame: Frame):
        """(estimator, ok, result) for this step in estimator order; an estimator whose inputs
        are missing is (e, False, None); in parallel, late outcomes of earlier steps come first."""
        run = [all(getattr(frame, k) is not None for k in e.inputs) for e in self.estimators]
        if self._pool is None:
            return [(e, *self._guard(e, lambda e=e: e.update(frame=frame))) if r else (e, False, None)
                    for e, r in zip(self.estimators, run)]
        out = [(e, False, None) for e, r in zip(self.estimators, run) if not r]
        for o in self._pool.step(frame, run=run):
            out.append((o.estimator, *self._guard(o.estimator, lambda o=o: _result(o))))
        return out

    @staticmethod
    def _gate(m: Measurement) -> tuple[float, float] | None:
        if "alpha" not in m.extras:
            return None
        a = float(m.extras["alpha"])
        return a, float(m.extras.get("beta", 1.0 - a))

    def _state(self, g: np.ndarray, gate: tuple[float, float] | None,
               extra: tuple[str, ...] = (), ms: Sequence[Measurement] = ()) -> TrackState:
        change = self.tracker.estimate()
        flags = self.tracker.health.flags()
        self._history.append((change.stamp, change.pose))
        while len(self._history) > 2 and self._history[-1][0] - self._history[1][0] >= slip_model.RATE_WINDOW_S:
            self._history.popleft()
        slip = self._slip.assess(index=self._index, change=change, history=self._history,
                                 measurements=ms, disagreement=DISAGREEMENT in flags)
        hypotheses = None
        if self._hypothesis is not None:   # the slip probability comes from the stick track
            change, hypotheses = self._hypothesis.mix(index=self._index, stick=change,
                                                      probability=slip.probability)
        passed = tuple(dict.fromkeys(h for m in ms for h in m.health))
        cov = self._ad @ change.covariance @ self._ad.T + self._prior.covariance
        in_hand = se2.compose(change.pose, self._q0)
        stamp = change.stamp
        return TrackState(
            index=self._index, stamp=stamp, change=change,
            in_hand=PoseEstimate(pose=in_hand, covariance=0.5 * (cov + cov.T), stamp=stamp),
            world=PoseEstimate(pose=se2.compose(g, in_hand), covariance=0.5 * (cov + cov.T), stamp=stamp),
            alpha=None if gate is None else gate[0], beta=None if gate is None else gate[1],
            health=tuple(dict.fromkeys(flags + self.monitor.flags() + extra + passed)),
            counters=self.tracker.health.counters(), slip=slip, hypotheses=hypotheses)

    def smooth(self) -> tuple[np.ndarray, np.ndarray]:
        """Offline: smoothed in-hand pose changes (T, 3) and covariances (T, 3, 3) (with a
        contact-bound estimator, the two tracks' mixture with the online slip probabilities)."""
        if self._hypothesis is not None:
            return self._hypothesis.smooth(self.tracker.smooth())
        return self.tracker.smooth()


def _copy(backend: Tracker) -> Tracker:
    """An unstarted copy of ``backend`` for the slip track (same settings)."""
    try:
        return copy.deepcopy(backend)
    except Exception as exc:  # a custom back-end holding a lock, a device handle, ...
        raise FusionError(f"backend: {type(backend).__name__} cannot be copied for the slip track of the "
                          f"contact-bound estimators ({exc}); pass slip_track=False") from None


def _result(outcome: Any) -> Any:
    """A worker's outcome as if the call had happened here (its exception re-raised)."""
    if outcome.error is not None:
        raise outcome.error
    return outcome.result
