"""Tactile ICP: KISS-ICP (Vizzo et al. 2023) on millimetre point clouds of the gel's depth.

Depth comes from :mod:`estimators.depth`: photometric stereo when a colour calibration and a
no-contact background are given, else the shading high-pass as a height proxy (one-channel
sensors). Each pixel of a coarse grid becomes a point ``(x mm, y mm, w * z mm)`` in the hand
frame. Two things differ from KISS-ICP's metre-scale lidar defaults and are set explicitly:
the voxel size, correspondence distance and kernel are in millimetres (a fraction of the gel's
width), and the depth axis is scaled by ``depth_weight``: every cloud samples the same pixel
grid, so with flat depth each point's nearest neighbour is its own pixel in the reference and
ICP returns zero motion. Only points in relief (``|z|`` above a percentile) are kept, so the
geometry, not the grid, decides the match. The reference cloud lives in a KISS voxel hash map
(renewed with the keyframe); the planar part (x, y, yaw) of the 6-DoF result is the
measurement. Its covariance is the direct-alignment covariance of the depth images under that
motion (depth gradients and residuals), large when the imprint is flat.

Registration (``registration``): ``"direct"`` (default) aligns the depth maps directly
(:mod:`estimators.tactile_direct`: Gauss-Newton from the last motion, a Fourier-Mellin + phase
correlation restart) and runs KISS-ICP only when the direct residual ratio stays at or above
``direct_accept``; the KISS map of a keyframe is built only then. Same measurement, covariance
and health flags as ``"icp"`` (KISS-ICP on every step), at less than half its CPU time
(``bench/tactile_registration.py``, ``bench/pipeline_speed.py``; docs/speed.md).
"""

from __future__ import annotations

from typing import FrozenSet, Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from common.memo import IdentityMemo
from estimators import calibration as cal
from estimators import depth as dep
from estimators import geometry as geo
from estimators import marker_field as mk
from estimators import quality as ql
from estimators.depth import gel_highpass, lowpass
from estimators.keyframe import LOST_STD, Observation, Reference, ReferenceChain
from estimators.tactile_direct import DirectRegistration, DirectResult
from estimators.tactile_slip import TactileSlipConfig
from estimators.errors import EstimatorError
from fusion import se2
from fusion.protocols import Frame
from fusion.types import Measurement


class TactileICPConfig(BaseModel):
    """Settings of :class:`TactileICPEstimator` (mm unless named otherwise)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    reference: Reference = "keyframe"
    # "direct": Gauss-Newton on the depth maps (estimators.tactile_direct), KISS-ICP only when
    # its residual stays above direct_accept; "icp": KISS-ICP on every step (the path before)
    registration: Literal["direct", "icp"] = "direct"
    direct_iterations: int = Field(8, ge=1, description="Gauss-Newton steps of the direct path")
    direct_accept: float = Field(0.6, gt=0, description="direct residual ratio below this: taken")
    # a converged alignment of simulated gel ends at residual ratio 0.10 median, 0.22 max (599
    # steps of 6 grasps); above 0.25 Gauss-Newton may sit in a neighbouring minimum (seen from a
    # far guess: 0.28, 0.08 mm / 0.5 deg off with a 0.01 mm sd), so the global restart is tried
    direct_retry: float = Field(0.25, gt=0, description="direct residual ratio above this: restart tried, better kept")
    direct_polish: int = Field(2, ge=0, description="forward Gauss-Newton steps after them")
    # a restart whose global guess lies within direct_basin_px of a first result whose residual
    # ratio is below direct_basin_ratio would converge to that result again: its Gauss-Newton
    # is skipped (90 % of the restarts of 39 simulated grasps; each skipped result within 1e-4
    # mm / rad of what the solve gave; weaker alignments have flat minima and are always
    # solved). direct_basin_px 0: every restart solved, as before
    direct_basin_px: float = Field(1.5, ge=0, description="restart guess this close (px): same basin, solve skipped")
    direct_basin_ratio: float = Field(0.4, ge=0, description="... when the first result's residual ratio is below this")
    # a residual ratio that grows slowly as a keyframe ages is the same minimum, tracked: the
    # restart is tried on a keyframe's first step, on a jump of more than direct_retry_jump over
    # the previous step's ratio against it, above direct_accept (DirectRegistration.
    # _restart_needed) and on a step whose result renews the keyframe (it anchors every later
    # step; TactileICPEstimator._direct). Against a restart on every step above direct_retry
    # (direct_retry_jump 0): ICP alone 1.18x cheaper, paper error within its paired intervals
    # on 236 grasps and 14 long ones; without the renewal restart (with or without one every
    # 5th step) it lost 4.5 % rotation on the long grasps (docs/speed.md)
    direct_retry_jump: float = Field(1.1, ge=0, description="restart only when the residual ratio jumps by this factor (0: every step)")
    min_overlap: float = Field(0.6, ge=0, le=1)
    max_rotation: float = Field(0.15, gt=0, description="renew the keyframe beyond this rotation, rad")
    depth: Literal["highpass", "photometric"] = "highpass"
    highpass_sigma_px: float = Field(6.0, gt=0)
    mm_per_level: float = Field(0.005, gt=0, description="height proxy: mm per grey level")
    grid_step_px: int = Field(3, ge=1, description="source cloud and covariance grid spacing")
    map_step_px: int = Field(1, ge=1, description="reference (map) cloud grid spacing")
    relief_percentile: float = Field(70.0, ge=0, lt=100, description="keep points above this |z| percentile")
    depth_weight: float = Field(20.0, gt=0, description="scale of the depth axis in the clouds")
    voxel_mm: float = Field(0.25, gt=0)
    max_points_per_voxel: int = Field(40, ge=1)
    kernel_mm: float = Field(0.1, gt=0, description="robust kernel (KISS sigma)")
    max_correspondence_mm: float = Field(0.6, gt=0)
    max_iterations: int = Field(30, ge=1)
    convergence: float = Field(1e-4, gt=0)
    min_points: int = Field(50, ge=10)
    search_rotation: float = Field(0.7, ge=0, description="phase-correlation re-start range, rad")
    refine_iterations: int = Field(4, ge=0, description="Gauss-Newton steps on the depth maps after ICP")
    max_residual_ratio: float = Field(0.6, gt=0, description="depth residual / relief above this: lost")
    min_relief_mm: float = Field(0.01, ge=0, description="relief std below this: flat")
    floor_mm: float = Field(0.002, gt=0, description="depth residual floor")
    min_std_px: float = Field(0.03, ge=0, description="precision floor of the refined alignment, px")
    max_independent: float = Field(200.0, gt=0)
    # A lost or blind step carries no information: its measurement (kept so that its health
    # flags reach the tracker) is uninformative, 1 m / 3 rad. A tighter "lost" claim (it was
    # 10-20 mm) said "no motion since the keyframe" on every blind step, and a tracker fusing
    # those repeated claims was pulled to zero motion (tactile replaced by noise: fused 11.2 mm
    # vs optical flow alone 8.16 mm in the fault matrix).
    lost_std: tuple[float, float, float] = LOST_STD
    max_std: tuple[float, float, float] = (30.0, 30.0, 1.0)


class TactileICPEstimator:
    """Tactile-only KISS-ICP estimator. ``tactile``: the ``meta["sensor"]["tactile"]`` dict;
    ``photometric`` / ``background``: a colour calibration and no-contact frame (only for
    ``depth="photometric"``)."""

    name = "tactile_icp"
    inputs: FrozenSet[str] = frozenset({"tactile"})

    def __init__(self, *, tactile: dict, config: TactileICPConfig | None = None,
                 photometric: dep.PhotometricModel | None = None,
                 background: np.ndarray | None = None, calibration="default"):
        from kiss_icp.registration import Registration  # compiled extension, loaded on use

        self.config = cfg = config or TactileICPConfig()
        self.quality = ql.FrameQuality(modality="tactile")
        self.cov_model = cal.resolve(cal.default_for(tactile) if calibration == "default" else calibration,
                                     self.name)
        if cfg.depth == "photometric" and (photometric is None or background is None):
            raise EstimatorError("TactileICPConfig.depth='photometric' needs a photometric "
                                     "model and a no-contact background image")
        self.photometric, self.background = photometric, background
        self.affine = geo.affine_2x3("sensor.tactile.hand_from_image",
                                     geo.sensor_field(tactile, "hand_from_image", "sensor.tactile"))
        self.shape = (int(geo.sensor_field(tactile, "height", "sensor.tactile")),
                      int(geo.sensor_field(tactile, "width", "sensor.tactile")))
        self.scale = geo.mm_per_px(self.affine)
        self.floor = cal.Floor.from_sensor(mm_per_px=self.scale,
                                           radius_mm=0.5 * float(np.hypot(*self.shape)) * self.scale,
                                           floor_px=self.cov_model.floor_px)
        self.floor_mm = self.floor.std[0]
        self.markers = bool(tactile.get("markers", False))
        self._close_px: int | None = None
        self.registration = Registration(max_num_iterations=cfg.max_iterations,
                                         convergence_criterion=cfg.convergence, max_num_threads=1)
        self.direct = None if cfg.registration == "icp" else DirectRegistration(
            affine=self.affine, iterations=cfg.direct_iterations, accept=cfg.direct_accept,
            retry=cfg.direct_retry, polish=cfg.direct_polish, basin_px=cfg.direct_basin_px,
            basin_ratio=cfg.direct_basin_ratio, retry_jump=cfg.direct_retry_jump,
            restart=cfg.search_rotation > 0, floor_mm=cfg.floor_mm, max_std=cfg.max_std,
            max_independent=cfg.max_independent, min_std_px=cfg.min_std_px)
        self.chain = ReferenceChain(source=self.name, reference=cfg.reference,
                                    min_overlap=cfg.min_overlap, lost_std=cfg.lost_std,
                                    max_rotation=cfg.max_rotation)

    def reset(self, *, first_frame: Frame) -> None:
        self.chain.reset(index=first_frame.index, stamp=first_frame.stamp)
        self.quality.reset(first=_raw(first_frame, self.shape))
        self._stds: IdentityMemo[float] = IdentityMemo(_array_std, size=3)
        self._prev = self.depth(first_frame)
        self._contact = self._std(self._prev)
        self._set_reference(self._prev)

    def update(self, *, frame: Frame) -> Measurement | None:
        q = self.quality.check(_raw(frame, self.shape))
        z = self.depth(frame)
        fade = ql.contact_fade(self._std(z), self._contact)
        extras = {"contact_fade": fade, **{f"q_{k}": float(v) for k, v in q.signals.items()}}
        if q.blind or ql.TACTILE_FROZEN in q.flags:  # no information: keep the keyframe
            meas = self.chain.measurement(_lost(0.0, 0), index=frame.index, stamp=frame.stamp,
                                          health=q.flags, hold=True, extras=extras)
            return cal.calibrate(meas, self.cov_model, self.floor, healthy=False)
        obs = self.chain.observe(z, observe=self._observe, set_reference=self._set_reference,
                                 previous=self._prev)
        self._prev = z
        flags = (ql.CONTACT_LOST,) if fade > ql.QualityConfig().contact_lost_fade else ()
        if not obs.ok:
            flat = obs.extras.get("relief_mm", 1e9) < self.config.min_relief_mm
            flags += (ql.FLAT_SURFACE if flat else ql.LOST,)
        meas = self.chain.measurement(obs, index=frame.index, stamp=frame.stamp,
                                      health=q.flags + flags, extras=extras)
        self._last_motion = obs.motion if obs.ok else self._last_motion
        if self.chain.renewed:
            self._set_reference(z)
        return cal.calibrate(meas, self.cov_model, self.floor, healthy=obs.ok)

    # -- depth and clouds -------------------------------------------------------------
    def depth(self, frame: Frame) -> np.ndarray:
        """(H, W) float32 depth (mm) of a frame's gel."""
        img = frame.tactile
        img = np.zeros(self.shape, np.uint8) if img is None else np.asarray(img)
        img = img if img.dtype.kind in "biu" else np.nan_to_num(img)  # integers: all finite
        cfg = self.config
        if cfg.depth == "photometric":
            return dep.photometric_depth(img, self.background, self.photometric,
                                         mm_per_px=self.scale).astype(np.float32)
        gray = (img if img.ndim == 2 else img.mean(axis=2)).astype(np.float32)
        if self.markers:  # printed markers are not relief: close them away (as tactile_slip)
            if self._close_px is None:
                hp0 = gray - lowpass(gray, cfg.highpass_sigma_px)
                slip = TactileSlipConfig()  # tactile slip's marker rule, so both close alike
                self._close_px = mk.closing_size(hp0, threshold=slip.marker_threshold,
                                                 area_px=slip.marker_area_px)
            gray = cv2.morphologyEx(gray, cv2.MORPH_CLOSE, cv2.getStructuringElement(
                cv2.MORPH_ELLIPSE, (self._close_px, self._close_px)))
        # the same blurred high-pass as tactile slip's imprint: shared through its memo
        return gel_highpass(gray, cfg.highpass_sigma_px)[1] * np.float32(cfg.mm_per_level)

    def _std(self, z: np.ndarray) -> float:
        """``float(z.std())`` of a depth map, once per map (the current frame's serves the fade
        and the relief test; the keyframe's every step it is the reference). Keyed by the
        array itself, kept alive here, for the three maps used last."""
        return self._stds.get(z)

    def cloud(self, z: np.ndarray, *, step: int | None = None) -> np.ndarray:
        """(N, 3) float64 points (x mm, y mm, depth_weight * z mm) of the relief on a grid of
        ``step`` px (default ``grid_step_px``)."""
        cfg = self.config
        p_hand, vals = _grid_values(z, self.affine, step or cfg.grid_step_px)
        keep = np.abs(vals) >= np.percentile(np.abs(vals), cfg.relief_percentile)
        return np.column_stack([p_hand[keep], cfg.depth_weight * vals[keep]])

    def _set_reference(self, z: np.ndarray) -> None:
        self.ref_z, self._ref_samples = z, None   # built on first use: a flat step needs none
        # the map samples every map_step_px: point-to-point ICP between two equally sparse
        # samplings of one surface is biased towards zero motion by the sample spacing. Its
        # relief points also measure the overlap (both paths: the same keyframes)
        self._ref_cloud, self._ref_xy, self.map = None, None, None
        if self.direct is None:  # the direct path builds the cloud on use, the KISS map on fallback
            self._build_map()
        self._last_motion = np.zeros(3)

    @property
    def ref_samples(self):
        """The keyframe's :func:`estimators.geometry.grid_samples` (built on first use)."""
        if self._ref_samples is None:
            self._ref_samples = geo.grid_samples(self.ref_z, self.affine, self.config.grid_step_px)
        return self._ref_samples

    @property
    def ref_cloud(self) -> np.ndarray:
        """(N, 3) relief cloud of the keyframe (built on first use: a flat step needs none)."""
        if self._ref_cloud is None:
            self._ref_cloud = self.cloud(self.ref_z, step=self.config.map_step_px)
        return self._ref_cloud

    def _build_map(self) -> None:
        from kiss_icp.mapping import VoxelHashMap

        cfg = self.config
        self.map = VoxelHashMap(voxel_size=cfg.voxel_mm, max_distance=1e6,
                                max_points_per_voxel=cfg.max_points_per_voxel)
        self.map.add_points(self.ref_cloud)

    # -- registration -------------------------------------------------------------------
    def _observe(self, z: np.ndarray) -> Observation:
        cfg = self.config
        relief = min(self._std(self.ref_z), self._std(z))
        if relief < cfg.min_relief_mm:
            return _lost(relief, 0)
        if self.direct is not None:
            obs = self._direct(z, relief)
            if obs is not None:
                return obs
        if self.map is None:  # the direct path failed on this keyframe: KISS-ICP needs its map
            self._build_map()
        src = self.cloud(z)
        if len(src) < cfg.min_points or len(self.ref_cloud) < cfg.min_points:
            return _lost(relief, len(src))
        motion, cov, rel = self._register(src, z, self._last_motion)
        if rel >= cfg.max_residual_ratio and cfg.search_rotation > 0:
            # too fast for ICP's correspondences: start again from a phase-correlation guess
            warp = geo.phase_search(self.ref_z, z, predicted=float(self._last_motion[2]),
                                    accept=0.3, search=cfg.search_rotation, step=0.05)
            guess = geo.fit_rigid(self.ref_samples[1],
                                  geo.to_hand(self.affine, self.ref_samples[0] @ warp[:, :2].T + warp[:, 2]))
            motion, cov, rel = self._register(src, z, guess)
        return self._observation(motion, cov, rel, relief, points=len(src),
                                 fallback=float(self.direct is not None))

    def _direct(self, z: np.ndarray, relief: float) -> Observation | None:
        """The direct path's observation (None: it failed, KISS-ICP is next). A result that
        would renew the keyframe and went without the restart (``direct_retry_jump``) gets
        it: its error would carry into every later step."""
        args = (self.ref_samples, self.ref_z, z)
        d = self.direct.register(*args, guess=self._last_motion)
        if not d.ok:
            return None
        obs = self._direct_observation(d, relief)
        if self.direct.skipped_restart(d) and self.chain.renewal_due(obs):
            # the restart keeps the better result: still below direct_accept
            obs = self._direct_observation(
                self.direct.restart_skipped(*args, guess=self._last_motion, result=d), relief)
        return obs

    def _direct_observation(self, d: DirectResult, relief: float) -> Observation:
        return self._observation(d.motion, d.covariance, d.residual_ratio, relief,
                                 points=len(self.ref_samples[0]), fallback=0.0)

    def _observation(self, motion, cov, rel: float, relief: float, *, points: int,
                     fallback: float) -> Observation:
        """The observation of a registration; ``fallback`` 1: KISS-ICP after the direct path."""
        if self._ref_xy is None:  # contiguous once per keyframe (a strided copy every step)
            self._ref_xy = np.ascontiguousarray(self.ref_cloud[:, :2])
        moved = geo.apply(motion, self._ref_xy)
        lo, hi = self._hand_box()
        x, y = moved[:, 0], moved[:, 1]  # per column: np.all(..., axis=1) on (N, 2) is ~4x slower
        inside = (x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1])
        overlap = np.count_nonzero(inside) / len(inside) if len(inside) else float("nan")  # = np.mean
        # a registration in a wrong basin leaves the depth maps disagreeing under its motion
        return Observation(motion=motion, covariance=cov, ok=rel < self.config.max_residual_ratio,
                           overlap=overlap,
                           extras={"relief_mm": relief, "points": float(points), "residual_ratio": rel,
                                   "icp_fallback": fallback})

    def _register(self, src: np.ndarray, z: np.ndarray, guess: np.ndarray):
        """KISS-ICP from a (3,) motion guess; (motion, covariance, residual ratio)."""
        cfg = self.config
        # KISS-ICP returns T with T . p_current ~ p_reference; the object moved by M = T^-1
        t = self.registration.align_points_to_map(points=src, voxel_map=self.map,
                                                  initial_guess=_to_4x4(se2.inverse(guess)),
                                                  max_correspondance_distance=cfg.max_correspondence_mm,
                                                  kernel=cfg.kernel_mm)
        motion = se2.inverse(_planar(np.asarray(t)))
        if cfg.refine_iterations:
            motion = geo.direct_refine(self.ref_samples, z, motion, self.affine,
                                       iterations=cfg.refine_iterations)
        _, cov, rel = geo.direct_fit(self.ref_samples, z, geo.pixel_warp(self.affine, motion),
                                     self.affine, floor=cfg.floor_mm, max_std=cfg.max_std,
                                     max_independent=cfg.max_independent,
                                     min_std_px=cfg.min_std_px, fit_gain=False)
        return motion, cov, rel

    def _hand_box(self) -> tuple[np.ndarray, np.ndarray]:
        h, w = self.shape
        corners = geo.to_hand(self.affine, np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]]))
        return corners.min(axis=0), corners.max(axis=0)


def _array_std(z: np.ndarray) -> float:
    return float(z.std())


def _grid_values(z: np.ndarray, affine: np.ndarray, step: int) -> tuple[np.ndarray, np.ndarray]:
    """The hand points (N, 2) mm and values (N,) of ``geo.grid_samples(z, affine, step)``,
    without its gradients (a cloud needs none: two Sobel passes and an (N, 2) gather saved)."""
    h, w = z.shape
    v, u = np.mgrid[2:h - 2:step, 2:w - 2:step]
    p_px = np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)
    return geo.to_hand(affine, p_px), z[2:h - 2:step, 2:w - 2:step].ravel().astype(np.float64)


def _to_4x4(motion: np.ndarray) -> np.ndarray:
    c, s = np.cos(motion[2]), np.sin(motion[2])
    t = np.eye(4)
    t[:2, :2] = [[c, -s], [s, c]]
    t[:2, 3] = motion[:2]
    return t


def _planar(t: np.ndarray) -> np.ndarray:
    """(x, y, yaw) of a 4x4 rigid transform (roll and pitch dropped)."""
    return np.array([t[0, 3], t[1, 3], np.arctan2(t[1, 0], t[0, 0])])


def _raw(frame: Frame, shape: tuple[int, int]) -> np.ndarray:
    return np.zeros(shape, np.uint8) if frame.tactile is None else np.asarray(frame.tactile)


def _lost(relief: float, points: int) -> Observation:
    return Observation(motion=np.zeros(3), covariance=np.eye(3), ok=False, overlap=0.0,
                       extras={"relief_mm": relief, "points": float(points)})
