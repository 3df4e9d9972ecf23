"""Slip as an output: how likely the object is slipping in the hand, with its evidence.

Pure functions of the fused state (no tracker state): the in-hand pose change since contact
``dp_t`` (mm, mm, rad; :mod:`fusion.api`), its recent rate, contact-loss evidence that the
estimators attach to their measurements (``extras["contact_fade"]`` in [0, 1]: how far the
tactile imprint has faded towards the no-contact reference; health flag ``"contact_lost"``) and
the trackers' ``disagreement`` flag.

Probability: a noisy-OR of independent pieces of evidence, each a logistic (or a fixed weight):

* motion since contact: ``sigmoid((|t| - MOTION_MM) / (MOTION_MM / 4))`` and the same for the
  rotation with ``MOTION_DEG`` (the larger of the two); each logistic is rescaled to be 0 at
  zero evidence (``(s(x) - s(0)) / (1 - s(0))``, 0.49 instead of 0.5 at the centre);
* rate: ``sigmoid((v - RATE_MM_S) / (RATE_MM_S / 4))`` (and ``RATE_DEG_S``);
* contact: ``contact_fade`` itself, at least ``CONTACT_LOST_P`` when ``contact_lost`` is raised;
* disagreement between estimators: ``DISAGREEMENT_P`` (alone it never raises the flag: it says
  that something is off, not what).

``p = 1 - prod(1 - p_k)`` is monotone in every piece of evidence; the flag is ``p >= THRESHOLD``
(0.5: the point where slipping is more likely than not; a planner wanting fewer false regrasps
raises it). Defaults and why: 2 mm / 5 deg is a displacement a planner must react to (a few
percent of a GelSight-type contact patch of ~15 mm, far above the trackers' per-step noise on
the simulated and real grasps); 5 mm/s and 10 deg/s are creep rates no deliberate in-hand
motion of a parallel gripper reaches while holding still.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable

import numpy as np

from fusion.types import Measurement

MOTION_MM = 2.0          # in-hand translation since contact at which motion alone gives p = 0.5
MOTION_DEG = 5.0         # in-hand rotation since contact, same
RATE_MM_S = 5.0          # recent translation rate, same
RATE_DEG_S = 10.0        # recent rotation rate, same
CONTACT_LOST_P = 0.9     # evidence of a "contact_lost" health flag
DISAGREEMENT_P = 0.25    # evidence of estimator disagreement
THRESHOLD = 0.5          # flag: p >= THRESHOLD
RATE_WINDOW_S = 0.5      # the rate is measured over the last half second
CONTACT_LOST = "contact_lost"


@dataclass(frozen=True)
class SlipState:
    """Slip estimate at one step: ``probability`` in [0, 1], ``flag`` (p >= ``THRESHOLD``) and
    the evidence: in-hand motion since contact (``motion_mm``, ``motion_deg``), its recent rate
    (``rate_mm_s``, ``rate_deg_s``), ``contact_fade`` in [0, 1], ``contact_lost`` and
    ``disagreement``."""

    probability: float = 0.0
    flag: bool = False
    motion_mm: float = 0.0
    motion_deg: float = 0.0
    rate_mm_s: float = 0.0
    rate_deg_s: float = 0.0
    contact_fade: float = 0.0
    contact_lost: bool = False
    disagreement: bool = False

    def to_dict(self) -> dict[str, Any]:
        return {k: (bool(v) if isinstance(v, bool) else float(v)) for k, v in self.__dict__.items()}


def _sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-max(-60.0, min(60.0, x))))


def _logistic(value: float, centre: float) -> float:
    """Logistic in ``value`` (0.5 at ``centre``, width centre / 4), rescaled to 0 at value 0."""
    base = _sigmoid(-4.0)
    return max(0.0, (_sigmoid((value - centre) / (0.25 * centre)) - base) / (1.0 - base))


def motion(change: np.ndarray) -> tuple[float, float]:
    """In-hand motion since contact of ``dp_t`` (3,): translation (mm) and |rotation| (deg)."""
    return float(math.hypot(change[0], change[1])), float(abs(math.degrees(change[2])))


def rate(history: Iterable[tuple[float, np.ndarray]]) -> tuple[float, float]:
    """Translation (mm/s) and rotation (deg/s) rate between the oldest and the newest of
    ``(stamp s, dp (3,))`` pairs; 0 without a positive time span."""
    items = list(history)
    if len(items) < 2 or not items[-1][0] > items[0][0]:
        return 0.0, 0.0
    (t0, a), (t1, b) = items[0], items[-1]
    dt = t1 - t0
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]   # motion in the frame of the older pose
    dth = (b[2] - a[2] + math.pi) % (2.0 * math.pi) - math.pi
    return float(math.hypot(c * dx + s * dy, -s * dx + c * dy) / dt), float(abs(math.degrees(dth)) / dt)


def contact(measurements: Iterable[Measurement]) -> tuple[float, bool]:
    """Contact-loss evidence of one step's measurements: the largest finite
    ``extras["contact_fade"]`` clipped to [0, 1], and whether any raised ``"contact_lost"``."""
    fade, lost = 0.0, False
    for m in measurements:
        f = m.extras.get("contact_fade")
        if f is not None and math.isfinite(float(f)):
            fade = max(fade, min(1.0, max(0.0, float(f))))
        lost = lost or CONTACT_LOST in m.health
    return fade, lost


def probability(*, motion_mm: float, motion_deg: float, rate_mm_s: float = 0.0,
                rate_deg_s: float = 0.0, contact_fade: float = 0.0, contact_lost: bool = False,
                disagreement: bool = False) -> float:
    """Noisy-OR slip probability from the evidence (module docstring); monotone in each."""
    pieces = [max(_logistic(motion_mm, MOTION_MM), _logistic(motion_deg, MOTION_DEG)),
              max(_logistic(rate_mm_s, RATE_MM_S), _logistic(rate_deg_s, RATE_DEG_S)),
              max(min(1.0, max(0.0, contact_fade)), CONTACT_LOST_P if contact_lost else 0.0),
              DISAGREEMENT_P if disagreement else 0.0]
    return float(1.0 - np.prod([1.0 - p for p in pieces]))


def assess(*, change: np.ndarray, history: Iterable[tuple[float, np.ndarray]],
           measurements: Iterable[Measurement] = (), disagreement: bool = False,
           threshold: float = THRESHOLD) -> SlipState:
    """The :class:`SlipState` of one step from the fused ``change`` (3,), the recent
    ``(stamp, change)`` history (over ``RATE_WINDOW_S``), the step's measurements and the
    tracker's disagreement flag."""
    mm, deg = motion(change)
    v_mm, v_deg = rate(history)
    fade, lost = contact(measurements)
    p = probability(motion_mm=mm, motion_deg=deg, rate_mm_s=v_mm, rate_deg_s=v_deg,
                    contact_fade=fade, contact_lost=lost, disagreement=disagreement)
    return SlipState(probability=p, flag=p >= threshold, motion_mm=mm, motion_deg=deg,
                     rate_mm_s=v_mm, rate_deg_s=v_deg, contact_fade=fade, contact_lost=lost,
                     disagreement=disagreement)
