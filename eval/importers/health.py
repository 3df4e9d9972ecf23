"""A quick health pass after an import: per grasp, what each classical estimator makes of it.

Uses only what the estimators already report: a step counts as healthy when the estimator
returned a measurement whose ``extras["health_ok"]`` is not 0; the most frequent named health
flags (``Measurement.health``) say why not. A grasp on which an estimator is unhealthy on most
steps (more than :data:`LOST_SHARE`) gets a warning line, so a starved estimator is never silent.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np

#: an estimator unhealthy on more than this share of a grasp's steps is reported as lost
LOST_SHARE = 0.5


@dataclass(frozen=True)
class GraspHealth:
    """One grasp: frames read, frames whose tactile image changed from the first by more than
    one grey level on average (the imprint moving), and per estimator the healthy share of
    steps (0..1) with its most frequent health flags."""

    name: str
    frames: int
    tactile_changing: int | None
    healthy: dict[str, float]
    flags: dict[str, list[str]]

    def lines(self) -> list[str]:
        tac = "" if self.tactile_changing is None else f", {self.tactile_changing} with tactile change"
        parts = [f"{k} {v:.0%}" for k, v in self.healthy.items()]
        out = [f"{self.name}: {self.frames} frames{tac}; healthy steps: {', '.join(parts) or 'n/a'}"]
        for k, share in self.healthy.items():
            if 1.0 - share > LOST_SHARE:
                why = f" ({', '.join(self.flags[k])})" if self.flags[k] else ""
                out.append(f"warning: {self.name}: {k} would be lost on {1 - share:.0%} of the steps{why}")
        return out


def grasp_health(seq: Any) -> GraspHealth:
    """Run each applicable classical estimator over ``seq`` (an :class:`eval.sequence.Sequence`)."""
    from estimators.errors import EstimatorError
    from estimators.runner import CLASSICAL, build_classical, run

    sensor = dict(seq.meta.get("sensor", {}))
    healthy, flags = {}, {}
    for kind in CLASSICAL:
        stream = "camera" if kind == "optical_flow" else "tactile"
        if getattr(seq, stream) is None or stream not in sensor:
            continue
        try:
            _, ms = run(build_classical(kind, sensor), stamps=seq.stamps, camera=seq.camera,
                        tactile=seq.tactile)
        except EstimatorError as exc:
            healthy[kind], flags[kind] = 0.0, [str(exc)[:80]]
            continue
        steps = max(seq.length - 1, 1)
        ok = sum(1 for m in ms if float(m.extras.get("health_ok", 1.0)) > 0)
        healthy[kind] = ok / steps
        flags[kind] = [f for f, _ in Counter(f for m in ms for f in m.health).most_common(2)]
    changing = None
    if seq.tactile is not None:
        t = seq.tactile.astype(np.float32)
        changing = int(np.sum(np.abs(t - t[0]).reshape(len(t), -1).mean(axis=1) > 1.0))
    return GraspHealth(seq.name, seq.length, changing, healthy, flags)
