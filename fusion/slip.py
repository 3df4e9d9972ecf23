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
* disagreement between estimators: ``DISAGREEMENT_P`` when the tracker raised its
  ``disagreement`` flag (alone it never raises the flag: it says that something is off, not what);
* an estimator that sees motion the fused estimate does not (:class:`SlipMonitor`): each
  estimator's own motion since contact ``E_t`` (chained from its measurements, covariance
  ``C_E``) against the fused ``F_t`` over the same span, contact to ``t``:
  ``chi2 = r^T (C_E + C_F)^-1 r``, ``r = log(inv(F_t) E_t)``, on each healthy measurement;
  the piece is a logistic in chi2 centred at ``DISAGREE_CHI2`` (the chi-square(3) 99 %
  quantile) times that estimator's own motion evidence (the motion logistic of ``E_t``). Why: the fused change
  is a covariance-weighted mean, and the estimators a slip blinds are precise ones (markers
  measure the gel surface, which a sliding object leaves behind; a camera's planar fit misses
  a rotation out of its image plane). A calibrated estimator whose own motion since contact
  the fused one cannot explain (1 % chance for an honest covariance) and that amounts to a
  slip-sized displacement is slip evidence; an estimator consistent with the fused motion adds
  nothing however far it moved, and with one estimator the term is zero (it is the fused one).
* a non-rigid marker field (:func:`field`): a marker estimator reports the chi-square of its
  contact markers' residuals about their rigid fit (``extras["nonrigid_chi2"]``, with
  ``extras["nonrigid_dof"]`` = 2N - 3, each residual against the estimator's physical floor per
  marker, :mod:`estimators.marker_field`); the piece is a logistic in chi2 that is 0.5 at the
  chi-square(dof) 99 % quantile and 0.99 at its 99.9 % quantile (:func:`nonrigid_evidence`).
  Why: while the contact sticks, the gel under it moves with the object as one rigid patch; a
  slip (the periphery first: incipient slip) leaves part of the patch behind, so the field stops
  being one rigid motion (Yuan et al. 2015, Dong et al. 2017: marker displacement fields under
  partial slip). The threshold is the chi-square quantile at the floor, not fitted to any
  recording; a rigid field (every simulated one) gives chi2 far below its dof and the piece 0.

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
from typing import Any, Iterable, Sequence

import numpy as np

from fusion.pose1 import adjoint_inv1, between1, compose1, log1, mahalanobis3
from fusion.types import Measurement, PoseEstimate

MOTION_MM = 2.0          # in-hand translation since contact at which motion alone gives p = 0.5
MOTION_DEG = 5.0         # in-hand rotation since contact, same
RATE_MM_S = 5.0          # recent translation rate, same
RATE_DEG_S = 10.0        # recent rotation rate, same
CONTACT_LOST_P = 0.9     # evidence of a "contact_lost" health flag
DISAGREEMENT_P = 0.25    # evidence of estimator disagreement
DISAGREE_CHI2 = 11.345   # chi-square(3) 99 % quantile: an estimator's disagreement gives half its motion evidence
NONRIGID_Z = 2.3263      # standard-normal 99 % quantile: a non-rigid field gives p = 0.5 at chi-square(dof) 99 %
NONRIGID_SURE_Z = 3.0902  # 99.9 % quantile, where the non-rigid piece reaches 0.99
THRESHOLD = 0.5          # flag: p >= THRESHOLD
RATE_WINDOW_S = 0.5      # the rate is measured over the last half second
CONTACT_LOST = "contact_lost"


@dataclass(frozen=True)
class SlipState:
    """Slip estimate at one step: ``probability`` in [0, 1], ``flag`` (p >= ``THRESHOLD``) and
    the evidence: in-hand motion since contact (``motion_mm``, ``motion_deg``), its recent rate
    (``rate_mm_s``, ``rate_deg_s``), ``contact_fade`` in [0, 1], ``contact_lost``,
    ``disagreement`` (the tracker's flag), and the strongest estimator-against-fused evidence:
    its chi-square ``estimator_chi2``, ``estimator_evidence`` in [0, 1] and the estimator's name
    ``estimator_source`` ("" without any: :class:`SlipMonitor`); the strongest non-rigid marker
    field of the step (:func:`field`): ``nonrigid_chi2``, its ``nonrigid_dof`` and
    ``nonrigid_evidence`` in [0, 1]."""

    probability: float = 0.0
    flag: bool = False
    motion_mm: float = 0.0
    motion_deg: float = 0.0
    rate_mm_s: float = 0.0
    rate_deg_s: float = 0.0
    contact_fade: float = 0.0
    contact_lost: bool = False
    disagreement: bool = False
    estimator_chi2: float = 0.0
    estimator_evidence: float = 0.0
    estimator_source: str = ""
    nonrigid_chi2: float = 0.0
    nonrigid_dof: float = 0.0
    nonrigid_evidence: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {k: (v if isinstance(v, (bool, str)) else float(v)) for k, v in self.__dict__.items()}


def _sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-max(-60.0, min(60.0, x))))


def _logistic(value: float, centre: float) -> float:
    """Logistic in ``value`` (0.5 at ``centre``, width centre / 4), rescaled to 0 at value 0."""
    base = _sigmoid(-4.0)
    return max(0.0, (_sigmoid((value - centre) / (0.25 * centre)) - base) / (1.0 - base))


def motion_evidence(motion_mm: float, motion_deg: float) -> float:
    """The motion piece: the larger of the translation and rotation logistics."""
    return max(_logistic(motion_mm, MOTION_MM), _logistic(motion_deg, MOTION_DEG))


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


def chi2_quantile(dof: float, z: float) -> float:
    """Chi-square(``dof``) quantile at the standard-normal quantile ``z`` (Wilson-Hilferty:
    within 0.3 % of the exact value from dof 3 at the 99 % quantile, 11.37 against 11.345, and
    within 2 % at the 99.9 % quantile, which only sets the width of the non-rigid piece)."""
    a = 2.0 / (9.0 * dof)
    return float(dof * (1.0 - a + z * math.sqrt(a)) ** 3)


def nonrigid_evidence(chi2: float, dof: float) -> float:
    """The non-rigid field piece: logistic in ``chi2`` at 0.5 on the chi-square(``dof``) 99 %
    quantile and 0.99 on its 99.9 % quantile, rescaled to 0 at chi2 0; 0 without dof."""
    if not (dof >= 1 and math.isfinite(chi2) and math.isfinite(dof)):
        return 0.0
    q99, q999 = chi2_quantile(dof, NONRIGID_Z), chi2_quantile(dof, NONRIGID_SURE_Z)
    width = (q999 - q99) / math.log(99.0)
    base = _sigmoid(-q99 / width)
    return max(0.0, (_sigmoid((chi2 - q99) / width) - base) / (1.0 - base))


def field(measurements: Iterable[Measurement]) -> tuple[float, float, float]:
    """(chi2, dof, evidence) of the step's healthy measurement whose marker field is the least
    rigid (``extras["nonrigid_chi2"]``, ``extras["nonrigid_dof"]``); zeros without any."""
    best = (0.0, 0.0, 0.0)
    for m in measurements:
        chi2, dof = m.extras.get("nonrigid_chi2"), m.extras.get("nonrigid_dof")
        if chi2 is None or dof is None or not healthy(m):
            continue
        ev = nonrigid_evidence(float(chi2), float(dof))
        if ev > best[2] or (ev == best[2] and math.isfinite(float(chi2)) and float(chi2) > best[0]):
            best = (float(chi2), float(dof), ev)
    return best


def probability(*, motion_mm: float, motion_deg: float, rate_mm_s: float = 0.0,
                rate_deg_s: float = 0.0, contact_fade: float = 0.0, contact_lost: bool = False,
                disagreement: bool = False, estimator_evidence: float = 0.0,
                nonrigid_evidence: float = 0.0) -> float:
    """Noisy-OR slip probability from the evidence (module docstring); monotone in each."""
    pieces = [motion_evidence(motion_mm, motion_deg),
              max(_logistic(rate_mm_s, RATE_MM_S), _logistic(rate_deg_s, RATE_DEG_S)),
              max(min(1.0, max(0.0, contact_fade)), CONTACT_LOST_P if contact_lost else 0.0),
              DISAGREEMENT_P if disagreement else 0.0,
              min(1.0, max(0.0, estimator_evidence)),
              min(1.0, max(0.0, nonrigid_evidence))]
    return float(1.0 - np.prod([1.0 - p for p in pieces]))


def assess(*, change: np.ndarray, history: Iterable[tuple[float, np.ndarray]],
           measurements: Iterable[Measurement] = (), disagreement: bool = False,
           estimator: tuple[float, float, str] = (0.0, 0.0, ""), threshold: float = THRESHOLD) -> SlipState:
    """The :class:`SlipState` of one step from the fused ``change`` (3,), the recent
    ``(stamp, change)`` history (over ``RATE_WINDOW_S``), the step's measurements, the
    tracker's disagreement flag and ``estimator`` = (chi2, evidence, source) of
    :meth:`SlipMonitor.estimator_evidence` (none by default); the non-rigid marker field
    evidence comes from the measurements (:func:`field`)."""
    measurements = list(measurements)
    mm, deg = motion(change)
    v_mm, v_deg = rate(history)
    fade, lost = contact(measurements)
    nr_chi2, nr_dof, nr_ev = field(measurements)
    p = probability(motion_mm=mm, motion_deg=deg, rate_mm_s=v_mm, rate_deg_s=v_deg,
                    contact_fade=fade, contact_lost=lost, disagreement=disagreement,
                    estimator_evidence=estimator[1], nonrigid_evidence=nr_ev)
    return SlipState(probability=p, flag=p >= threshold, motion_mm=mm, motion_deg=deg,
                     rate_mm_s=v_mm, rate_deg_s=v_deg, contact_fade=fade, contact_lost=lost,
                     disagreement=disagreement, estimator_chi2=float(estimator[0]),
                     estimator_evidence=float(estimator[1]), estimator_source=str(estimator[2]),
                     nonrigid_chi2=nr_chi2, nonrigid_dof=nr_dof, nonrigid_evidence=nr_ev)


def healthy(m: Measurement) -> bool:
    """A measurement its estimator stands behind: no health flag, ``health_ok`` not 0."""
    return not m.health and float(m.extras.get("health_ok", 1.0)) > 0.0


def chained(base: tuple[np.ndarray, np.ndarray], m: Measurement) -> tuple[np.ndarray, np.ndarray]:
    """An estimator's own pose since contact after ``m``: ``base`` (pose (3,), covariance (3, 3))
    at ``m.i0`` composed with ``m``; covariance in the tangent of the result, cross terms none."""
    z, cz = np.asarray(m.mean, np.float64), np.asarray(m.covariance, np.float64)
    ad = adjoint_inv1(z)
    return compose1(base[0], z), ad @ base[1] @ ad.T + cz


def since_contact_chi2(own: tuple[np.ndarray, np.ndarray], fused: PoseEstimate) -> float:
    """Chi-square (3 dof) of an estimator's own motion since contact against the fused one at
    the same step, with both covariances (their positive correlation ignored: conservative)."""
    r = log1(between1(np.asarray(fused.pose, np.float64), own[0]))
    return mahalanobis3(r, own[1] + np.asarray(fused.covariance, np.float64))


def estimator_piece(chi2: float, own_since_contact: np.ndarray) -> float:
    """Disagreement significance (logistic in ``chi2`` at ``DISAGREE_CHI2``) times the
    estimator's own motion evidence since contact (``own_since_contact`` (3,) mm/mm/rad)."""
    if not math.isfinite(chi2):
        return 0.0
    return _logistic(chi2, DISAGREE_CHI2) * motion_evidence(*motion(own_since_contact))


class SlipMonitor:
    """The slip model's memory over one grasp: the fused change at each step and each
    estimator's own motion since contact, chained from its measurements (a measurement from a
    step where its source has no own pose, e.g. a sliding window, starts from the fused one),
    so that each estimator is tested against the fused motion over the same span, contact to
    now (module docstring). ``reset`` at contact; ``assess`` once per step, after the
    tracker's update."""

    def __init__(self, *, threshold: float = THRESHOLD) -> None:
        self.threshold = float(threshold)
        self.reset()

    def reset(self) -> None:
        self._fused: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._own: dict[str, dict[int, tuple[np.ndarray, np.ndarray]]] = {}

    def estimator_evidence(self, *, index: int, change: PoseEstimate,
                           measurements: Iterable[Measurement]) -> tuple[float, float, str]:
        """(chi2, evidence, source) of the step's healthy measurement with the strongest evidence."""
        self._fused[int(index)] = (np.asarray(change.pose, np.float64),
                                   np.asarray(change.covariance, np.float64))
        best = (0.0, 0.0, "")
        for m in measurements:
            chain = self._own.setdefault(m.source, {})
            base = chain.get(m.i0, self._fused.get(m.i0))
            if base is None or m.i1 != index:
                continue
            chain[m.i1] = own = chained(base, m)   # lost steps too: their covariance says so
            if not healthy(m):
                continue
            chi2 = since_contact_chi2(own, change)
            piece = estimator_piece(chi2, own[0])
            if piece > best[1] or (piece == best[1] and math.isfinite(chi2) and chi2 > best[0]):
                best = (chi2 if math.isfinite(chi2) else 0.0, piece, m.source)
        return best

    def assess(self, *, index: int, change: PoseEstimate, history: Iterable[tuple[float, np.ndarray]],
               measurements: Sequence[Measurement] = (), disagreement: bool = False) -> SlipState:
        """The step's :class:`SlipState` (:func:`assess` with the estimator evidence)."""
        ev = self.estimator_evidence(index=index, change=change, measurements=measurements)
        return assess(change=change.pose, history=history, measurements=measurements,
                      disagreement=disagreement, estimator=ev, threshold=self.threshold)
