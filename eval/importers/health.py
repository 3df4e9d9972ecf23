"""A quick health pass after an import: per grasp, what each classical estimator makes of it.

Uses only what the estimators already report: a step counts as healthy when the estimator
returned a measurement whose ``extras["health_ok"]`` is not 0; the most frequent named health
flags (``Measurement.health``) say why not. A grasp on which an estimator is unhealthy on most
steps (more than :data:`LOST_SHARE`) gets a warning line naming its dominant health flags with
the share of steps each was raised on (``flat_surface 100%``), so a starved estimator is never
silent and says why; an estimator whose stream the grasp lacks is listed as ``no camera``.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: an estimator unhealthy on more than this share of a grasp's steps is reported as lost
LOST_SHARE = 0.5


#: at most this many health flags are named per estimator, the most frequent first
TOP_FLAGS = 3
#: the reason given for a step on which an estimator returned no measurement at all
NO_MEASUREMENT = "no_measurement"
#: the stream each estimator reads; one whose stream the grasp lacks is reported as "no <stream>"
STREAM = {"optical_flow": "camera", "tactile_slip": "tactile", "tactile_markers": "tactile",
          "tactile_icp": "tactile"}


@dataclass(frozen=True)
class GraspHealth:
    """One grasp: frames read, frames whose tactile image changed from the first by more than
    one grey level on average (the imprint moving), per estimator the healthy share of steps
    (0..1) and its most frequent health flags with the share of steps each was raised on, and
    the estimators left out because the grasp lacks their stream (name -> "no camera")."""

    name: str
    frames: int
    tactile_changing: int | None
    healthy: dict[str, float]
    flags: dict[str, dict[str, float]]
    absent: dict[str, str] = field(default_factory=dict)

    def reasons(self, kind: str) -> str:
        """``flat_surface 100%, low_texture 40%``: the estimator's dominant flags with shares."""
        return ", ".join(f"{f} {share:.0%}" for f, share in self.flags.get(kind, {}).items())

    def lines(self) -> list[str]:
        tac = "" if self.tactile_changing is None else f", {self.tactile_changing} with tactile change"
        parts = [f"{k} {v:.0%}" + (f" ({self.reasons(k)})" if v < 1.0 and self.reasons(k) else "")
                 for k, v in self.healthy.items()] + [f"{k} {why}" for k, why in self.absent.items()]
        out = [f"{self.name}: {self.frames} frames{tac}; healthy steps: {', '.join(parts) or 'n/a'}"]
        for k, share in self.healthy.items():
            if 1.0 - share > LOST_SHARE:
                why = self.reasons(k) or "no health flag raised"
                out.append(f"warning: {self.name}: {k} would be lost on {1 - share:.0%} of the steps; "
                           f"dominant health flags: {why}")
        return out


def flag_shares(ms: list[Any], steps: int) -> dict[str, float]:
    """The :data:`TOP_FLAGS` most frequent flags of ``ms`` (``Measurement.health``) as shares
    of ``steps``, steps without a measurement counted as :data:`NO_MEASUREMENT`."""
    counts = Counter(f for m in ms for f in set(m.health))
    if steps > len(ms):
        counts[NO_MEASUREMENT] += steps - len(ms)
    return {f: n / steps for f, n in counts.most_common(TOP_FLAGS)}


def grasp_health(seq: Any) -> GraspHealth:
    """Run each applicable classical estimator over ``seq`` (an :class:`eval.sequence.Sequence`)."""
    from estimators.errors import EstimatorError
    from estimators.runner import CLASSICAL, build_classical, run

    sensor = dict(seq.meta.get("sensor", {}))
    healthy: dict[str, float] = {}
    flags: dict[str, dict[str, float]] = {}
    absent: dict[str, str] = {}
    steps = max(seq.length - 1, 1)
    for kind in CLASSICAL:
        stream = STREAM[kind]
        if getattr(seq, stream) is None or stream not in sensor:
            absent[kind] = f"no {stream}"
            continue
        try:
            _, ms = run(build_classical(kind, sensor), stamps=seq.stamps, camera=seq.camera,
                        tactile=seq.tactile)
        except EstimatorError as exc:
            healthy[kind], flags[kind] = 0.0, {str(exc)[:80]: 1.0}
            continue
        healthy[kind] = sum(1 for m in ms if float(m.extras.get("health_ok", 1.0)) > 0) / steps
        flags[kind] = flag_shares(ms, steps)
    changing = None
    if seq.tactile is not None:
        t = seq.tactile.astype(np.float32)
        changing = int(np.sum(np.abs(t - t[0]).reshape(len(t), -1).mean(axis=1) > 1.0))
    return GraspHealth(seq.name, seq.length, changing, healthy, flags, absent)
