"""Tracker health: rejection counters and named failure flags.

Bad sensor content (noise, blackout, NaN) must never crash a tracker; it lowers confidence and
raises a flag. Trackers own a :class:`TrackerHealth` (measurement-level: accepted / rejected and
why, missing steps, solver failures, recent normalised innovations); the planner facade owns a
:class:`GateMonitor` (DGML gate saturation, per-estimator failure streaks). Flags are plain
strings so that they serialise unchanged into ``TrackState.to_json()``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

# Named flags (stable strings; documented in the README).
GATE_SATURATED_IMAGE = "gate_saturated_image"      # alpha ~ 1 for several steps: tactile ignored
GATE_SATURATED_TACTILE = "gate_saturated_tactile"  # alpha ~ 0 for several steps: image ignored
ESTIMATOR_FAILED = "estimator_failed"              # suffixed ":<name>", None/errors for many steps
OUTLIERS = "outliers_rejected"                     # a measurement was gated out recently
INCONSISTENT = "inconsistent"                      # recent innovations larger than their covariance says
MISSING_FRAMES = "missing_frames"                  # steps skipped recently (covariance grown)
SOLVER_FAILURE = "solver_failure"                  # the back-end refused an update (dropped)
NO_MEASUREMENTS = "no_measurements"                # nothing accepted for several steps
BAD_GRIPPER_POSE = "bad_gripper_pose"              # non-finite / malformed kinematics this step
DISAGREEMENT = "disagreement"                      # estimators disagreed with no majority: covariance widened
DRIFT = "drift"                                    # a source's own motion since contact left the majority's: refused
DOWNWEIGHTED = "downweighted"                      # a measurement's covariance was inflated recently (DCS)
FUTURE_MEASUREMENT = "future_measurement"          # a measurement ending after the current step was refused
NONINCREASING_STAMP = "nonincreasing_stamp"        # a step's stamp was not after the previous one (held)

REJECT_REASONS = ("nonfinite", "outlier", "stale", "solver", "future")


@dataclass(frozen=True)
class HealthCounters:
    """Snapshot of a tracker's counters (all totals since ``start``)."""

    accepted: int = 0
    rejected_nonfinite: int = 0
    rejected_outlier: int = 0
    rejected_stale: int = 0
    rejected_solver: int = 0        # back-end failures survived (graph: smoother restarted)
    rejected_future: int = 0        # measurements ending after the current step (refused)
    missing_steps: int = 0
    estimator_errors: int = 0
    downweighted: int = 0           # accepted with an inflated covariance (DCS, minority)
    disagreements: int = 0          # steps whose estimators disagreed with no majority
    drifts: int = 0                 # sources whose motion since contact left the majority's (per step)
    stamp_faults: int = 0           # non-increasing stamps (held at the previous one)

    def to_dict(self) -> dict[str, int]:
        return {k: int(v) for k, v in self.__dict__.items()}


class TrackerHealth:
    """Mutable measurement-level health of one tracker.

    ``recent`` steps define "recently" for the flags; ``nis_limit`` is the mean normalised
    innovation squared (chi-square(3) mean 3) above which the recent window is ``inconsistent``.
    """

    def __init__(self, *, recent: int = 10, nis_limit: float = 9.0, window: int = 30) -> None:
        self.recent, self.nis_limit = int(recent), float(nis_limit)
        self._nis: deque[float] = deque(maxlen=int(window))
        self.reset()

    def reset(self) -> None:
        self._counts = {"accepted": 0, "missing_steps": 0, "estimator_errors": 0, "downweighted": 0,
                        "disagreements": 0, "drifts": 0, "stamp_faults": 0,
                        **{f"rejected_{r}": 0 for r in REJECT_REASONS}}
        never = -10**9
        self._last = {"outlier": never, "missing": never, "solver": never, "accepted": 0,
                      "future": never, "disagreement": never, "downweighted": never, "stamp": never,
                      "drift": never}
        self._nis.clear()
        self.step = 0

    def accept(self, *, nis: float | None = None) -> None:
        self._counts["accepted"] += 1
        self._last["accepted"] = self.step
        if nis is not None and np.isfinite(nis):
            self._nis.append(float(nis))

    def reject(self, reason: str) -> None:
        if reason not in REJECT_REASONS:
            raise ValueError(f"reject reason: expected one of {REJECT_REASONS}, got {reason!r}")
        self._counts[f"rejected_{reason}"] += 1
        if reason in ("outlier", "solver", "future"):
            self._last[reason] = self.step

    def event(self, kind: str) -> None:
        """Count a robust-fusion or stamp event: "downweighted", "disagreement", "drift" or "stamp"."""
        key = {"downweighted": "downweighted", "disagreement": "disagreements", "drift": "drifts",
               "stamp": "stamp_faults"}[kind]
        self._counts[key] += 1
        self._last[kind] = self.step

    def missing(self, n: int) -> None:
        if n > 0:
            self._counts["missing_steps"] += int(n)
            self._last["missing"] = self.step

    def estimator_error(self) -> None:
        self._counts["estimator_errors"] += 1

    def counters(self) -> HealthCounters:
        return HealthCounters(**self._counts)

    def flags(self) -> tuple[str, ...]:
        out = []
        if self.step - self._last["outlier"] < self.recent:
            out.append(OUTLIERS)
        if self.step - self._last["solver"] < self.recent:
            out.append(SOLVER_FAILURE)
        if self.step - self._last["missing"] < self.recent:
            out.append(MISSING_FRAMES)
        if self.step - self._last["accepted"] >= self.recent:
            out.append(NO_MEASUREMENTS)
        for key, flag in (("disagreement", DISAGREEMENT), ("downweighted", DOWNWEIGHTED), ("drift", DRIFT),
                          ("future", FUTURE_MEASUREMENT), ("stamp", NONINCREASING_STAMP)):
            if self.step - self._last[key] < self.recent:
                out.append(flag)
        if len(self._nis) >= 5 and float(np.mean(self._nis)) > self.nis_limit:
            out.append(INCONSISTENT)
        return tuple(out)


class GateMonitor:
    """Gate saturation and estimator-failure streaks, fed once per step by the facade.

    ``low`` / ``high``: alpha below / above counts as saturated; ``steps``: consecutive saturated
    steps before the flag rises; ``failure_steps``: consecutive None/error steps of one
    estimator before ``estimator_failed:<name>`` rises.
    """

    def __init__(self, *, low: float = 0.02, high: float = 0.98, steps: int = 5,
                 failure_steps: int = 10) -> None:
        self.low, self.high, self.steps, self.failure_steps = low, high, int(steps), int(failure_steps)
        self.reset()

    def reset(self) -> None:
        self._sat_low = self._sat_high = 0
        self._fail: dict[str, int] = {}

    def gate(self, alpha: float | None) -> None:
        if alpha is None or not np.isfinite(alpha):
            return
        self._sat_low = self._sat_low + 1 if alpha <= self.low else 0
        self._sat_high = self._sat_high + 1 if alpha >= self.high else 0

    def estimator(self, name: str, *, ok: bool) -> None:
        self._fail[name] = 0 if ok else self._fail.get(name, 0) + 1

    def flags(self) -> tuple[str, ...]:
        out = []
        if self._sat_high >= self.steps:
            out.append(GATE_SATURATED_IMAGE)
        if self._sat_low >= self.steps:
            out.append(GATE_SATURATED_TACTILE)
        out += [f"{ESTIMATOR_FAILED}:{n}" for n, k in sorted(self._fail.items())
                if k >= self.failure_steps]
        return tuple(out)
