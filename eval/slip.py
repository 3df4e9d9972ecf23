"""Per-grasp slip scores (``inhand slip``): the default tracker's :class:`fusion.slip.SlipState`
summarised over each grasp, each estimator's own evidence, and ranking quality (AUC) when the
grasps carry slip labels.

Scores and why:

* fused: ``max_probability``, the largest ``TrackState.slip.probability`` of the grasp (a planner
  regrasps the first time the flag rises, so the grasp's score is its worst moment);
  ``final_probability`` is reported next to it;
* ``score``: the decision-level OR of the fused probability and each healthy estimator's own
  motion evidence (:func:`decision_score`, which says why);
* each estimator's own in-hand motion since contact, chained from its own measurements as
  :func:`estimators.runner.run` does, as ``max(mm / MOTION_MM, deg / MOTION_DEG)`` over the
  grasp: motion in units of the displacement at which :mod:`fusion.slip` says p = 0.5, so the
  estimators are ranked on the same physical scale as the fused score (not saturated, no ties);
* measured share: steps after contact with a measurement; healthy share: measurements with no
  health flag and ``extras["health_ok"]`` not 0, over the measurements.

AUC (Mann-Whitney, ties count one half): the probability that a slipping grasp scores above a
stable one; ``None`` unless both classes are labelled.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence as Seq

import numpy as np

from eval.errors import EvalError

CLASSICAL = ("optical_flow", "tactile_slip", "tactile_markers", "tactile_icp")
# streams each estimator reads; DGML is a two-modality network (paper Fig. 2) and is left out of a
# grasp that lacks either stream (e.g. a tactile-only video tree)
NEEDS = {"optical_flow": ("camera",), "tactile_slip": ("tactile",), "tactile_markers": ("tactile",),
         "tactile_icp": ("tactile",), "dgml": ("camera", "tactile")}
HEALTHY_SHARE = 0.5     # an estimator counts in the decision score when most of its measurements are healthy
CSV_FIELDS = ("name", "slip_label", "score", "max_probability", "final_probability", "flag", "motion_mm",
              "motion_deg", "max_motion_mm", "max_motion_deg", "max_stick_motion_mm",
              "max_slip_track_motion_mm", "max_rate_mm_s", "max_rate_deg_s",
              "max_contact_fade", "contact_lost_share", "disagreement_share", "max_estimator_chi2",
              "max_estimator_evidence", "estimator_evidence_source", "max_nonrigid_evidence",
              "nonrigid_chi2", "nonrigid_dof")


class SlipError(EvalError):
    """A bad input of ``inhand slip`` (labels file, dataset, options); the message names it."""


class Recorder:
    """An estimator wrapper (the :class:`fusion.protocols.Estimator` protocol) that keeps every
    measurement it passes on, so one fused run also gives each estimator's own evidence."""

    def __init__(self, inner: Any) -> None:
        self.inner, self.name, self.inputs = inner, inner.name, inner.inputs
        self.contact_bound = getattr(inner, "contact_bound", False)
        self.measurements: list[Any] = []
        self.steps = 0

    def reset(self, *, first_frame: Any) -> None:
        self.measurements, self.steps = [], 0
        self.inner.reset(first_frame=first_frame)

    def update(self, *, frame: Any) -> Any:
        self.steps += 1
        m = self.inner.update(frame=frame)
        if m is not None:
            self.measurements.append(m)
        return m


def estimator_names(*, checkpoint: Path | None) -> list[str]:
    """The default estimator set: the four classical estimators, plus DGML with a checkpoint."""
    return list(CLASSICAL) + (["dgml"] if checkpoint is not None else [])


def tracker_builder(*, checkpoint: Path | None, backend: str = "graph",
                    calibration: Path | None = None) -> Callable[[Any], Any]:
    """``seq -> (InHandTracker, [Recorder])``: the factory's default configuration
    (:func:`estimators.factory.build`) with each estimator wrapped in a :class:`Recorder`.
    ``calibration``: a calibration file (``inhand calibrate-estimators``) every sensor section
    uses instead of its shipped default (an absolute path: never taken for a shipped name)."""
    from estimators.calibration import sensor_with_default
    from estimators.factory import ESTIMATORS, EstimatorConfig, InHandConfig, TrackerConfig, build

    names = estimator_names(checkpoint=checkpoint)
    cfg = InHandConfig(tracker=TrackerConfig(backend=backend), estimators=[
        EstimatorConfig(name=n, params={"checkpoint": str(checkpoint)} if n == "dgml" else {})
        for n in names])
    recorders: dict[str, Recorder] = {}

    def wrapped(name: str) -> Callable:
        def make(sensor: Mapping[str, Any], params: Mapping[str, Any]) -> Recorder:
            recorders[name] = Recorder(ESTIMATORS[name](sensor, params))
            return recorders[name]
        return make

    def make_tracker(seq: Any) -> tuple[Any, list[Recorder]]:
        recorders.clear()
        # a stream the grasp lacks: its estimators are left out
        sensor = sensor_with_default(seq.meta, calibration=calibration)
        keep = [e for e in cfg.estimators if all(s in sensor for s in NEEDS.get(e.name, ()))]
        own = cfg.model_copy(update={"estimators": keep})
        tracker = build(own, sensor=sensor, registry={n: wrapped(n) for n in names})
        return tracker, [recorders[n] for n in names if n in recorders]
    return make_tracker


def own_motion(measurements: Iterable[Any], length: int) -> np.ndarray:
    """(length, 3) pose changes since contact chained from one estimator's measurements
    (mm, mm, rad; a step without a measurement keeps the previous pose)."""
    from fusion import se2

    poses = np.zeros((length, 3))
    by_end = {m.i1: m for m in measurements}
    for t in range(1, length):
        m = by_end.get(t)
        poses[t] = poses[t - 1] if m is None or m.i0 >= t else se2.compose(poses[m.i0], m.mean)
    return poses


def motion_score(poses: np.ndarray) -> float:
    """``max_t max(|t| / MOTION_MM, |theta| / MOTION_DEG)`` of (T, 3) poses: motion in units of
    the displacement at which :mod:`fusion.slip`'s motion evidence reaches p = 0.5."""
    from fusion import slip as slip_model

    mm = np.hypot(poses[:, 0], poses[:, 1]) / slip_model.MOTION_MM
    deg = np.degrees(np.abs(poses[:, 2])) / slip_model.MOTION_DEG
    return float(np.max(np.maximum(mm, deg))) if len(poses) else 0.0


def healthy(m: Any) -> bool:
    return m is not None and not m.health and float(m.extras.get("health_ok", 1.0)) > 0.0


def estimator_summary(rec: Recorder, length: int) -> dict[str, Any]:
    """One estimator's own evidence in a grasp: the share of steps it measured, the healthy
    share of its measurements (None without any: DGML measures once per full window), its own
    motion since contact, the motion score, the motion evidence of :mod:`fusion.slip` and the
    smallest standard deviation it claimed beside its floor (:func:`claimed_sd`)."""
    from fusion import slip as slip_model

    poses = own_motion(rec.measurements, length)
    n = len(rec.measurements)
    mm, deg = float(np.hypot(poses[:, 0], poses[:, 1]).max()), float(np.degrees(np.abs(poses[:, 2])).max())
    return {"measured_share": n / max(1, length - 1),
            "healthy_share": sum(healthy(m) for m in rec.measurements) / n if n else None,
            "max_motion_mm": mm, "max_motion_deg": deg, "motion_score": motion_score(poses),
            "motion_probability": slip_model.probability(motion_mm=mm, motion_deg=deg),
            **claimed_sd(rec.measurements)}


def claimed_sd(measurements: Seq[Any]) -> dict[str, float | None]:
    """The smallest translation standard deviation an estimator claimed (mm, over both axes of
    every measurement) and the largest physical floor it reported (``extras["floor_mm"]``;
    None when it reports none): a claim below the floor is a bug (issue 16)."""
    if not measurements:
        return {"min_sd_mm": None, "floor_mm": None}
    sd = min(float(np.sqrt(min(m.covariance[0, 0], m.covariance[1, 1]))) for m in measurements)
    floors = [float(m.extras["floor_mm"]) for m in measurements if "floor_mm" in m.extras]
    return {"min_sd_mm": sd, "floor_mm": max(floors) if floors else None}


def decision_score(fused: float, estimators: Mapping[str, Mapping[str, Any]]) -> float:
    """Decision-level OR: the fused probability, or the motion evidence of any estimator that
    is healthy on at least ``HEALTHY_SHARE`` of its measurements, whichever is larger.

    Why: the fused change is a covariance-weighted mean, pulled towards the most precise
    estimators even where they are blind to the motion (the camera's planar fit to a rotation
    out of its image plane, markers held in a sticking contact). A missed slip drops the
    object, a false regrasp costs a second: one healthy sensor seeing motion beyond the
    planner's threshold is reason enough. With agreeing estimators this is the fused score."""
    own = [e["motion_probability"] for e in estimators.values()
           if e["healthy_share"] is not None and e["healthy_share"] >= HEALTHY_SHARE]
    return float(max([fused, *own]))


def summarise(states: Seq[Any]) -> dict[str, Any]:
    """Fused slip summary of one grasp's ``TrackState`` list (module docstring)."""
    slips = [s.slip for s in states]
    last = slips[-1]

    def share(key: str) -> float:
        return float(np.mean([bool(getattr(s, key)) for s in slips]))

    def top(key: str) -> float:
        return float(max(getattr(s, key) for s in slips))

    mm, deg = _moved([s.change.pose for s in states])
    tracks = [s.hypotheses for s in states if getattr(s, "hypotheses", None) is not None]
    slip_mm = max(_moved([h.slip.pose for h in tracks])[0]) if tracks else None
    return {"max_probability": top("probability"), "final_probability": float(last.probability),
            "flag": bool(any(s.flag for s in slips)), "motion_mm": mm[-1], "motion_deg": deg[-1],
            "max_motion_mm": max(mm), "max_motion_deg": max(deg), "max_stick_motion_mm": top("motion_mm"),
            "max_slip_track_motion_mm": slip_mm, "max_rate_mm_s": top("rate_mm_s"),
            "max_rate_deg_s": top("rate_deg_s"), "max_contact_fade": top("contact_fade"),
            "contact_lost_share": share("contact_lost"), "disagreement_share": share("disagreement"),
            "max_estimator_chi2": top("estimator_chi2"), "max_estimator_evidence": top("estimator_evidence"),
            "estimator_evidence_source": max(slips, key=lambda s: s.estimator_evidence).estimator_source,
            **_nonrigid(slips)}


def _moved(poses: Seq[np.ndarray]) -> tuple[list[float], list[float]]:
    """Translation (mm) and |rotation| (deg) of each in-hand pose change since contact
    (:func:`fusion.slip.motion`)."""
    from fusion import slip as slip_model

    mm_deg = [slip_model.motion(p) for p in poses]
    return [m for m, _ in mm_deg], [d for _, d in mm_deg]


def _nonrigid(slips: Seq[Any]) -> dict[str, float]:
    """The grasp's least rigid marker field: its evidence and the chi2 / dof behind it (the
    step with the largest evidence; with none, the largest chi2 relative to its dof)."""
    top = max(slips, key=lambda s: (s.nonrigid_evidence, s.nonrigid_chi2 / max(s.nonrigid_dof, 1.0)))
    return {"max_nonrigid_evidence": float(top.nonrigid_evidence), "nonrigid_chi2": float(top.nonrigid_chi2),
            "nonrigid_dof": float(top.nonrigid_dof)}


def track_states(tracker: Any, seq: Any) -> list[Any]:
    """``eval.offline.track_sequence``'s loop over ``seq``, keeping every ``TrackState``."""
    from eval.offline import track_sequence

    states: list[Any] = []

    class Keep:
        def start(self, **kw: Any) -> Any:
            states.append(tracker.start(**kw))
            return states[-1]

        def step(self, **kw: Any) -> Any:
            states.append(tracker.step(**kw))
            return states[-1]

    track_sequence(Keep(), seq)
    return states


def score_grasp(seq: Any, make_tracker: Callable[[Any], Any]) -> dict[str, Any]:
    """Track ``seq`` with a fresh default tracker; its fused summary and per-estimator evidence."""
    tracker, recorders = make_tracker(seq)
    states = track_states(tracker, seq)
    fused = summarise(states)
    ests = {r.name: estimator_summary(r, len(states)) for r in recorders}
    return {**fused, "score": decision_score(fused["max_probability"], ests), "steps": len(states),
            "counters": states[-1].counters.to_dict(), "estimators": ests}


def auc(scores: Seq[float], labels: Seq[bool]) -> float | None:
    """Mann-Whitney AUC of ``scores`` for ``labels`` (True = slip); ties count 1/2; None unless
    both classes are present."""
    pos = [s for s, y in zip(scores, labels) if y]
    neg = [s for s, y in zip(scores, labels) if not y]
    if not pos or not neg:
        return None
    wins = sum((p > n) + 0.5 * (p == n) for p in pos for n in neg)
    return float(wins / (len(pos) * len(neg)))


def read_labels(path: Path) -> dict[str, bool]:
    """``name,slip`` rows (slip: 1 = slipped, 0 = stable; an optional ``name,slip`` header)."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise SlipError(f"{path}: cannot read the labels file ({exc})") from None
    labels: dict[str, bool] = {}
    for n, row in enumerate(csv.reader(io.StringIO(text)), start=1):
        if not row or not "".join(row).strip() or (n == 1 and row[0].strip().lower() == "name"):
            continue
        if len(row) != 2 or row[1].strip() not in ("0", "1"):
            raise SlipError(f"{path}: line {n}: expected 'name,slip' with slip 1 (slipped) or 0 "
                            f"(stable), got {','.join(row)!r}")
        labels[row[0].strip()] = row[1].strip() == "1"
    return labels


@dataclass(frozen=True)
class SlipReport:
    """Per-grasp scores, the labels used and the AUCs (``fused`` and one per estimator)."""

    grasps: dict[str, dict[str, Any]]
    auc: dict[str, float | None] = field(default_factory=dict)
    config: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"config": self.config, "auc": self.auc, "grasps": self.grasps}

    def csv(self) -> str:
        names = sorted({e for g in self.grasps.values() for e in g["estimators"]})
        cols = list(CSV_FIELDS) + [f"{e}_{k}" for e in names for k in ("measured_share", "healthy_share", "motion_score")]
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(cols)
        for name, g in self.grasps.items():
            row = {**g, "name": name, **{f"{e}_{k}": v for e, d in g["estimators"].items() for k, v in d.items()}}
            w.writerow(["" if row.get(c) is None else _fmt(row.get(c, "")) for c in cols])
        return buf.getvalue()


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return str(int(v))
    return f"{v:.6g}" if isinstance(v, float) and math.isfinite(v) else str(v)


def aucs(grasps: Mapping[str, Mapping[str, Any]]) -> dict[str, float | None]:
    """AUC of the fused ``max_probability``, of the fused motion since contact (``fused_motion``:
    ``max_motion_mm``) and of each estimator's ``motion_score`` over the labelled grasps."""
    named = [g for g in grasps.values() if g.get("slip_label") is not None]
    labels = [bool(g["slip_label"]) for g in named]
    out = {"score": auc([g["score"] for g in named], labels),
           "fused": auc([g["max_probability"] for g in named], labels),
           "fused_motion": auc([g["max_motion_mm"] for g in named], labels)}
    for e in sorted({e for g in named for e in g["estimators"]}):
        out[e] = auc([g["estimators"][e]["motion_score"] for g in named], labels)
    return out


def score_dataset(dataset: Any, names: Seq[str], make_tracker: Callable[[Any], Any], *,
                  labels: Mapping[str, bool] | None = None, config: Mapping[str, Any] | None = None,
                  progress: Callable[[str], None] | None = None) -> SlipReport:
    """The driver: score every named grasp; labels from ``labels`` (name -> slipped), which
    must all name grasps of the dataset."""
    labels = dict(labels or {})
    unknown = sorted(set(labels) - set(names))
    if unknown:
        raise SlipError(f"--labels: {len(unknown)} name(s) not in the dataset: {', '.join(unknown[:5])} "
                        f"(grasps: {', '.join(names[:5])}{', ...' if len(names) > 5 else ''})")
    if not names:
        raise SlipError(f"{dataset.root}: no grasps to score")
    grasps = {}
    for name in names:
        grasps[name] = {"slip_label": labels.get(name), **score_grasp(dataset.load(name), make_tracker)}
        if progress is not None:
            progress(name)
    return SlipReport(grasps=grasps, auc=aucs(grasps) if labels else {}, config=dict(config or {}))
