"""Learned versus classical fusion: trackers over measurement sources, on absolute poses.

A *source* turns a sequence into relative-pose ``Measurement`` s (DGML, optical flow, tactile
slip, tactile ICP, ...); a *tracker* chains the measurements of one or more sources onto the
pre-grasp prior and returns the absolute pose and covariance at every step. A *setup* is a
tracker plus the sources it fuses, named ``"<tracker>/<src>+<src>"`` in ``metrics.json``.

Per scenario (``normal``, ``no_image``, ``no_tactile``, ``long``, ...) the sources run once per
sequence, every setup reuses their measurements, and the metrics are pooled over all steps of
all sequences (:func:`eval.metrics.pool_tracking`): ATE / RPE RMSE (no alignment: estimate and
reference are both object poses in the robot frame), average NEES and 95 % coverage.

The tracked quantity is the object's **in-hand pose** (its pose in the gripper frame), the one
that changes when the object slips: ``q_t = dp_t . inv(G_0) . P`` (:func:`fusion.frames.in_hand_poses`).
The tracker's prior is ``inv(G_0) . P_est`` with the pre-grasp estimate ``pregrasp_pose`` and its
covariance (left-multiplying keeps the body-frame covariance); the reference uses the true
pre-grasp pose ``meta["generator"]["pregrasp_true"]`` (or ``meta["pregrasp_true"]``) when the
data carry one, else the estimate (then the prior's own error is not part of the ATE). ``G_0``
is ``gripper_poses[0]`` (identity when absent, which gives the paper's ``H_R_O1 . H_O1_Ot``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable, Mapping, Protocol

import numpy as np

from eval.corruptions import CorruptionSpec, corrupt_sequence
from eval.errors import EvalError
from eval.experiments.base import run_estimator
from eval.metrics import pool_tracking
from eval.sequence import Sequence
from eval.store import Dataset
from fusion import se2
from fusion.frames import in_hand_poses
from fusion.protocols import Estimator
from fusion.types import Measurement, PoseEstimate


@dataclass(frozen=True)
class Track:
    """A tracker's output: poses (T, 3) mm/mm/rad and covariances (T, 3, 3) (body frame)."""

    poses: np.ndarray
    covariances: np.ndarray


class TrackFn(Protocol):
    def __call__(self, *, prior: PoseEstimate, measurements: list[Measurement],
                 stamps: np.ndarray) -> Track: ...


Source = Callable[[Sequence], list[Measurement]]


@dataclass(frozen=True)
class Setup:
    """A tracker over named sources."""

    tracker: str
    sources: tuple[str, ...]

    @property
    def name(self) -> str:
        return f"{self.tracker}/{'+'.join(self.sources) or 'prior'}"


def hold(*, prior: PoseEstimate, measurements: list[Measurement], stamps: np.ndarray) -> Track:
    """The null tracker: the prior at every step (the object never moves in the hand). Its ATE
    is what a tracker must beat to have measured any in-hand motion at all."""
    n = len(stamps)
    return Track(np.repeat(np.asarray(prior.pose)[None], n, axis=0),
                 np.repeat(np.asarray(prior.covariance)[None], n, axis=0))


#: the null baseline every comparison carries
HOLD = Setup("hold", ())


def source_from_estimator(make: Callable[[Sequence], Estimator]) -> Source:
    """A source that builds a fresh estimator per sequence and streams the sequence through it."""
    return lambda seq: run_estimator(make(seq), seq)


def _gripper0(seq: Sequence) -> np.ndarray:
    return np.zeros(3) if seq.gripper_poses is None else np.asarray(seq.gripper_poses[0], np.float64)


def reference_poses(seq: Sequence) -> np.ndarray:
    """True in-hand object poses (T, 3) of ``seq`` (see the module docstring)."""
    if seq.ground_truth is None:
        raise EvalError(f"{seq.name}: no ground_truth to evaluate tracking against")
    gen = seq.meta.get("generator", {}) if isinstance(seq.meta.get("generator"), dict) else {}
    pre = np.asarray(gen.get("pregrasp_true", seq.meta.get("pregrasp_true", seq.pregrasp_pose)), np.float64)
    if pre.shape != (3,):
        raise EvalError(f"{seq.name}: meta field 'pregrasp_true' must be [x, y, theta], got {pre.shape}")
    return in_hand_poses(np.asarray(seq.ground_truth, np.float64), gripper0=_gripper0(seq), pregrasp=pre)


def prior_of(seq: Sequence) -> PoseEstimate:
    """The tracker's prior: the in-hand pose at contact from the pre-grasp estimate, with its covariance."""
    q0 = se2.between(_gripper0(seq), np.asarray(seq.pregrasp_pose, np.float64))
    return PoseEstimate(q0, seq.pregrasp_cov, float(seq.stamps[0]))


def _merge(per_source: Mapping[str, list[Measurement]], names: Iterable[str]) -> list[Measurement]:
    ms = [m for n in names for m in per_source[n]]
    return sorted(ms, key=lambda m: (m.i1, m.i0, m.source))


def _check_track(track: Track, seq: Sequence, setup: Setup) -> Track:
    p, c = np.asarray(track.poses), np.asarray(track.covariances)
    if p.shape != (seq.length, 3) or c.shape != (seq.length, 3, 3):
        raise EvalError(f"tracker {setup.name} on {seq.name}: poses {p.shape} / covariances "
                        f"{c.shape}, expected ({seq.length}, 3) / ({seq.length}, 3, 3)")
    return track


def _run_sources(sources: Mapping[str, Source], names: set[str], seq: Sequence, failed: dict[str, str],
                 cache: dict, inputs: Mapping[str, frozenset[str]]) -> dict[str, list[Measurement]]:
    """Each named source's measurements on ``seq``; a source that raises a known error (e.g. the
    data lack its sensor metadata) is recorded in ``failed`` and not run again. A source whose
    ``inputs`` are known is not re-run for corruptions of a modality it does not read."""
    from estimators.errors import EstimatorError
    from fusion.errors import FusionError

    out = {}
    labels = tuple(seq.meta.get("corruption", ()))
    for n in sorted(names - set(failed)):
        seen = tuple(l for l in labels if n not in inputs or l.split(":")[0] in inputs[n])
        key = (n, seq.name, seen)
        try:
            if key not in cache:
                cache[key] = sources[n](seq)
            out[n] = cache[key]
        except (EstimatorError, FusionError, EvalError) as exc:
            failed[n] = f"source {n} skipped: {exc}"
    return out


def run_tracking(dataset: Dataset, scenarios: Mapping[str, tuple[list[str], tuple[CorruptionSpec, ...]]],
                 sources: Mapping[str, Source], trackers: Mapping[str, TrackFn],
                 setups: Iterable[Setup], *, seed: int = 0, rpe_delta: int = 1,
                 progress: Callable[[Iterable], Iterable] | None = None,
                 keep: Callable[[str, str], bool] | None = None,
                 notes: list[str] | None = None,
                 inputs: Mapping[str, frozenset[str]] | None = None) -> tuple[dict, dict]:
    """``{SETUP: {SCENARIO: metrics}}`` and the kept trajectories ``{(setup, scenario, seq): (Track, ref)}``.

    scenarios: name -> (sequence names, corruptions). ``keep(scenario, seq)`` says which
    trajectories to return for plotting (default: none). Setups whose source failed on any
    sequence are left out of the metrics; why goes to ``notes``. ``inputs``: the modalities
    each source reads (``{"optical_flow": {"camera"}}``), so its output is reused across
    conditions that corrupt only the other modality.
    """
    setups = [s for s in setups if all(src in sources for src in s.sources) and s.tracker in trackers]
    used = {x for s in setups for x in s.sources}
    failed: dict[str, str] = {}
    cache: dict = {}
    metrics: dict = {}
    kept: dict = {}
    for scen, (names, specs) in scenarios.items():
        rows: dict[str, list] = {s.name: [] for s in setups}
        for name in (progress(names, scen) if progress else names):
            seq = corrupt_sequence(dataset.load(name), specs, seed=seed)
            ref, prior = reference_poses(seq), prior_of(seq)
            per_source = _run_sources(sources, used, seq, failed, cache, inputs or {})
            for s in (s for s in setups if all(x in per_source for x in s.sources)):
                track = _check_track(trackers[s.tracker](prior=prior, measurements=_merge(per_source, s.sources),
                                                         stamps=np.asarray(seq.stamps)), seq, s)
                rows[s.name].append((track.poses, track.covariances, ref))
                if keep and keep(scen, name):
                    kept[(s.name, scen, name)] = (track, ref)
        for s in setups:
            if rows[s.name] and not any(x in failed for x in s.sources):
                metrics.setdefault(s.name, {})[scen] = pool_tracking(rows[s.name], rpe_delta=rpe_delta)
    if notes is not None:
        notes += [v for v in failed.values() if v not in notes]
    return metrics, kept


def default_setups(sources: Iterable[str], trackers: Iterable[str], *, learned: str = "dgml") -> list[Setup]:
    """The issue's comparison: every tracker over DGML, over each classical source, over all
    classical sources, and over DGML plus all classical ones (those that exist). Dead reckoning
    composes one chain, so it only gets the single-source setups."""
    sources, trackers = list(sources), list(trackers)
    classical = tuple(s for s in sources if s != learned)
    combos: list[tuple[str, ...]] = []
    if learned in sources:
        combos.append((learned,))
    combos += [(c,) for c in classical]
    if len(classical) > 1:
        combos.append(classical)
    if learned in sources and classical:
        combos.append((learned,) + classical)
    return [Setup(t, c) for t in trackers for c in combos if t != "dead_reckoning" or len(c) == 1]
