"""Tactile slip: motion of the contact imprint between GelSight frames.

Two methods behind one estimator:

* ``imprint`` (default): direct registration of the imprint with ECC (Evangelidis & Psarakis
  2008) under a Euclidean warp at half size, started from phase correlation at the predicted
  rotation (a sweep over rotations when that fails: fast motion). The gel's static illumination
  field is removed by a high-pass filter and, on marker gels, the dark markers (which stay with
  the gel, not the object) by a grey closing, so the registration follows the object's texture.
  The covariance is the Gauss-Newton covariance of the alignment, ``sigma^2 (sum g g^T)^-1``
  from the template's gradients and the residual after alignment. An imprint whose contrast is
  near the pixel noise (texture SNR) is flat: large covariance and health flag down, never a
  confident zero. Before a keyframe is renewed the contact frame is tried (loop closure).
* ``markers``: dark blobs (connected components of the high-pass image), matched to the
  reference's markers by nearest neighbour around their predicted positions; the markers that
  moved are the contact (outside it the gel stays put) and their rigid RANSAC fit is the
  object's motion while it sticks.

Pixels map to hand millimetres through ``meta["sensor"]["tactile"]["hand_from_image"]``.
"""

from __future__ import annotations

import functools
from typing import FrozenSet, Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from common.memo import IdentityMemo
from estimators import calibration as cal
from estimators import geometry as geo
from estimators import marker_field as mk
from estimators import quality as ql
from estimators.depth import gel_highpass, lowpass
from estimators.keyframe import LOST_STD, Observation, Reference, ReferenceChain
from fusion.protocols import Frame
from fusion.types import Measurement


class TactileSlipConfig(BaseModel):
    """Settings of :class:`TactileSlipEstimator` (pixels unless named otherwise)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    method: Literal["imprint", "markers"] = "imprint"
    reference: Reference = "keyframe"
    min_overlap: float = Field(0.8, ge=0, le=1, description="renew the keyframe below this share in view")
    max_rotation: float = Field(0.15, gt=0, description="renew the keyframe beyond this rotation, rad")
    highpass_sigma_px: float = Field(6.0, gt=0, description="removes the gel's illumination field")
    marker_close_px: int = Field(0, ge=0, description="grey closing size for markers; 0: from the image")
    ecc_iterations: int = Field(40, ge=1)
    ecc_eps: float = Field(1e-4, gt=0)
    ecc_full_resolution: bool = Field(False, description="refine at full size (about 1 ms more)")
    grid_step_px: int = Field(4, ge=1, description="pixel spacing of the covariance samples")
    search_rotation: float = Field(0.7, ge=0, description="global search range +-rad when ECC fails")
    search_step: float = Field(0.05, gt=0, description="global search step, rad")
    anchor_correlation: float = Field(0.9, gt=0, le=1, description="re-register to the contact frame at "
                                      "keyframe renewals when ECC reaches this; 1 disables")
    min_correlation: float = Field(0.6, gt=0, lt=1, description="ECC below this: lost")
    min_texture: float = Field(1.0, ge=0, description="imprint std (grey levels) below this: blank")
    min_texture_snr: float = Field(1.7, ge=0, description="imprint std / pixel noise below this: flat "
                                   "(measured: smooth 0.9-1.4, textured 1.9-2.9)")
    marker_threshold: float = Field(3.0, gt=0, description="markers darker than k high-pass sigmas")
    marker_area_px: tuple[int, int] = (4, 400)
    ransac_threshold_px: float = Field(2.0, gt=0)
    contact_motion_px: float = Field(1.0, ge=0, description="markers moving more are in the contact")
    min_inliers: int = Field(6, ge=3)
    floor_px: float = Field(0.5, gt=0, description="residual floor: grey levels (imprint; uint8 "
                            "quantisation, JPEG) or px (markers)")
    min_std_px: float = Field(0.03, ge=0, description="precision floor of the registration, px")
    max_independent: float = Field(200.0, gt=0, description="correlated pixels count as this many")
    # A lost or blind step carries no information: its measurement (kept so that its health
    # flags reach the tracker) is uninformative, 1 m / 3 rad. A tighter "lost" claim (it was
    # 10-20 mm) said "no motion since the keyframe" on every blind step, and a tracker fusing
    # those repeated claims was pulled to zero motion (tactile replaced by noise: fused 11.2 mm
    # vs optical flow alone 8.16 mm in the fault matrix).
    lost_std: tuple[float, float, float] = LOST_STD
    max_std: tuple[float, float, float] = (30.0, 30.0, 1.0)


class TactileSlipEstimator:
    """Tactile-only estimator. ``tactile``: the ``meta["sensor"]["tactile"]`` dict."""

    inputs: FrozenSet[str] = frozenset({"tactile"})

    def __init__(self, *, tactile: dict, config: TactileSlipConfig | None = None,
                 calibration="default"):
        self.config = cfg = config or TactileSlipConfig()
        self._ref_stats: IdentityMemo[tuple[float, np.ndarray]] = IdentityMemo(_std_and_half, size=2)
        self.name = "tactile_slip" if cfg.method == "imprint" else "tactile_markers"
        # printed markers move with the gel, which carries the object only while the contact
        # sticks: the tracker follows a slip hypothesis without them (fusion.hypotheses)
        self.contact_bound = cfg.method == "markers"
        self.quality = ql.FrameQuality(modality="tactile")
        self.cov_model = cal.resolve(cal.default_for(tactile) if calibration == "default" else calibration,
                                     self.name)
        self.affine = geo.affine_2x3("sensor.tactile.hand_from_image",
                                     geo.sensor_field(tactile, "hand_from_image", "sensor.tactile"))
        self.shape = (int(geo.sensor_field(tactile, "height", "sensor.tactile")),
                      int(geo.sensor_field(tactile, "width", "sensor.tactile")))
        self.markers = bool(tactile.get("markers", False))
        self._close_px: int | None = None
        self.scale = geo.mm_per_px(self.affine)
        self.radius_mm = 0.5 * float(np.hypot(*self.shape)) * self.scale
        self.floor = cal.Floor.from_sensor(mm_per_px=self.scale, radius_mm=self.radius_mm,
                                           floor_px=self.cov_model.floor_px)
        self.chain = ReferenceChain(source=self.name, reference=cfg.reference,
                                    min_overlap=cfg.min_overlap, lost_std=cfg.lost_std,
                                    max_rotation=cfg.max_rotation)

    @property
    def floor_mm(self) -> float:
        """Smallest translation std this estimator may claim (mm)."""
        return self.floor.std[0]

    def reset(self, *, first_frame: Frame) -> None:
        self.chain.reset(index=first_frame.index, stamp=first_frame.stamp)
        self._close_px = None
        self.quality.reset(first=_raw(first_frame, self.shape))
        self._prev = self.prepare(first_frame)
        self._contact = ql.imprint_strength(self._prev[0], self._prev[2])
        self._anchor = (first_frame.index, first_frame.stamp, self._prev)
        self._set_reference(self._prev)
        if self.ref_markers is not None and len(self.ref_markers) > 1:  # a marker is known to a share of its pitch
            self.floor = cal.Floor.from_sensor(mm_per_px=self.scale, radius_mm=self.radius_mm,
                                               floor_px=self.cov_model.floor_px,
                                               marker_spacing_mm=self._spacing * self.scale,
                                               marker_floor=self.cov_model.marker_floor)

    def update(self, *, frame: Frame) -> Measurement | None:
        q = self.quality.check(_raw(frame, self.shape))
        img = self.prepare(frame)
        fade = ql.contact_fade(ql.imprint_strength(img[0], img[2]), self._contact)
        extras = {"contact_fade": fade, **{f"q_{k}": float(v) for k, v in q.signals.items()}}
        if q.blind or ql.TACTILE_FROZEN in q.flags:  # no information: keep the keyframe
            meas = self.chain.measurement(_lost({}), index=frame.index, stamp=frame.stamp,
                                          health=q.flags, hold=True, extras=extras)
            return self._finish(meas, healthy=False)
        obs = self.chain.observe(img, observe=self._observe, set_reference=self._set_reference,
                                 previous=self._prev)
        if (self.config.anchor_correlation < 1 and self.config.method == "imprint"
                and self.chain.ref_index != self._anchor[0] and self.chain.renewal_due(obs)):
            obs = self._try_anchor(img, obs)
        health = q.flags + self._obs_flags(obs, fade)
        meas = self.chain.measurement(obs, index=frame.index, stamp=frame.stamp, health=health,
                                      extras=extras)
        self._last_motion = obs.motion if obs.ok else self._last_motion
        if self.chain.renewed:
            self._set_reference(img)
        self._prev = img
        return self._finish(meas, healthy=obs.ok)

    def _obs_flags(self, obs: Observation, fade: float) -> tuple[str, ...]:
        """Why an observation is not trusted, by name; a faded imprint is evidence of slip or
        release (``contact_lost``), whether or not the alignment still succeeded."""
        cfg, e = self.config, obs.extras
        flags = (ql.CONTACT_LOST,) if fade > ql.QualityConfig().contact_lost_fade else ()
        if obs.ok:
            return flags
        if "texture_snr" in e and (e["texture_snr"] < cfg.min_texture_snr or e.get("texture", 1e9) < cfg.min_texture):
            return flags + (ql.FLAT_SURFACE,)
        if "markers" in e and e["markers"] < cfg.min_inliers:
            return flags + (ql.TOO_FEW_FEATURES,)
        return flags + (ql.LOST,)

    def _finish(self, meas: Measurement, *, healthy: bool) -> Measurement:
        # the extras ride in the chain's one Measurement (same keys, same order as a copy
        # with them merged after: one validated Measurement per step, not two)
        return cal.calibrate(meas, self.cov_model, self.floor, healthy=healthy)

    def _try_anchor(self, img, obs: Observation) -> Observation:
        """Before renewing a keyframe, try the contact frame itself (loop closure: an object
        that rotates back is measured against where it started, so drift stays bounded)."""
        saved = (self.chain.state(), self.ref, self._ref_samples, self._last_motion)
        index, stamp, anchor = self._anchor
        predicted = self.chain.pose.copy()  # hand motion since contact (gt[anchor] = 0)
        self.chain.use(index=index, stamp=stamp, pose=np.zeros(3))
        self._set_reference(anchor)
        self._last_motion = predicted
        cand = self._observe(img)
        if cand.ok and cand.extras.get("correlation", 0.0) >= self.config.anchor_correlation:
            return cand
        (ri, rs, rp), self.ref, self._ref_samples, self._last_motion = saved
        self.chain.use(index=ri, stamp=rs, pose=rp)
        return obs

    def _observe(self, img) -> Observation:
        return self._observe_markers(img) if self.config.method == "markers" else self._observe_imprint(img)

    # -- images -----------------------------------------------------------------------
    def prepare(self, frame: Frame) -> tuple[np.ndarray, np.ndarray, float]:
        """(imprint image (H, W) float32, marker high-pass (H, W) float32, pixel noise std).

        Colour gels give the imprint as the norm of the per-channel high-pass (the contact's
        coloured edges); markers are removed by a grey closing wider than a marker."""
        img = frame.tactile
        img = np.zeros(self.shape, np.uint8) if img is None else np.asarray(img)
        f32 = img.astype(np.float32)
        img = f32 if img.dtype.kind in "biu" else np.nan_to_num(f32)  # integers: all finite
        if img.ndim == 3 and img.shape[2] == 1:
            img = img[..., 0]
        gray = img if img.ndim == 2 else img.mean(axis=2)
        sigma = self.config.highpass_sigma_px
        if img is gray and not self.markers:  # the imprint is tactile ICP's depth (one memo)
            marker_hp, imprint = gel_highpass(gray, sigma)
            return imprint, marker_hp, self._noise(gray)
        marker_hp = gray - lowpass(gray, sigma)
        if self.markers:
            if self._close_px is None:
                self._close_px = self.config.marker_close_px or mk.closing_size(
                    marker_hp, threshold=self.config.marker_threshold,
                    area_px=self.config.marker_area_px)
            kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (self._close_px, self._close_px))
            img = cv2.morphologyEx(img, cv2.MORPH_CLOSE, kernel)
        hp = marker_hp if img is gray else img - lowpass(img, sigma)  # one-channel, no markers: the same
        imprint = hp if hp.ndim == 2 else np.sqrt(np.sum(hp**2, axis=2))
        return cv2.GaussianBlur(imprint, (0, 0), 1.0), marker_hp, self._noise(gray)

    @staticmethod
    def _noise(gray: np.ndarray) -> float:
        """Pixel noise std (grey levels) of an (H, W) float32 image: robust spread of the
        finest scale, which is mostly pixel noise (the median ignores texture edges)."""
        fine = gray[::2, ::2] - cv2.GaussianBlur(gray, (0, 0), 1.0)[::2, ::2]
        return 1.4826 * ql.median(np.abs(fine - ql.median(fine)))

    def _set_reference(self, img: tuple[np.ndarray, np.ndarray]) -> None:
        self.ref = img
        self.ref_markers = self._blobs(img[1]) if self.config.method == "markers" else None
        many = self.ref_markers is not None and len(self.ref_markers) > 1
        self._spacing = mk.spacing(self.ref_markers) if many else 0.0
        self._ref_samples = None   # the imprint's grid samples, built on first use (_imprint_fit)
        self._last_motion = np.zeros(3)

    # -- imprint (ECC) ------------------------------------------------------------------
    def _observe_imprint(self, img: tuple[np.ndarray, np.ndarray]) -> Observation:
        cfg = self.config
        ref, cur = self.ref[0], img[0]
        ref_std, ref_half = self._reference_stats(ref)
        texture = float(min(ref_std, cur.std()))
        snr = texture / max(self.ref[2], img[2], 1e-6)
        if texture < cfg.min_texture or snr < cfg.min_texture_snr:
            return _lost({"texture": texture, "texture_snr": snr})
        # phase correlation at the predicted rotation gives ECC a start inside its basin
        # (a few pixels of motion a step already defeat ECC from the previous estimate)
        pred = float(self._last_motion[2])
        half = (ref_half, cv2.pyrDown(cur))  # phase correlation and ECC both run at half size
        start = geo.phase_search(ref, cur, predicted=pred, accept=0.0, search=0.0, step=1.0, half=half)
        warp, rho = _try_ecc(ref, cur, start, cfg, half=half)
        if rho < cfg.min_correlation and cfg.search_rotation > 0:
            # fast rotation: sweep the rotations, then refine
            start = geo.phase_search(ref, cur, predicted=pred, accept=np.inf,
                                     search=cfg.search_rotation, step=cfg.search_step, half=half)
            warp2, rho2 = _try_ecc(ref, cur, start, cfg, half=half)
            if rho2 > rho:
                warp, rho = warp2, rho2
        if warp is None:
            return _lost({"texture": texture, "correlation": 0.0})
        motion, cov = self._imprint_fit(ref, cur, warp)
        ok = rho >= cfg.min_correlation
        return Observation(motion=motion, covariance=cov, ok=ok, overlap=_overlap(warp, ref.shape),
                           extras={"texture": texture, "texture_snr": snr, "correlation": float(rho)})

    def _reference_stats(self, ref: np.ndarray) -> tuple[float, np.ndarray]:
        """(std, half-size image) of the reference imprint, once per reference (a keyframe
        serves many steps; keyed by the array itself). The last two are kept: a step that
        tries the contact frame (``_try_anchor``) asks for it and then for the keyframe, and
        with one entry both missed on every such step."""
        return self._ref_stats.get(ref)

    def _imprint_fit(self, ref, cur, warp) -> tuple[np.ndarray, np.ndarray]:
        cfg = self.config
        if self._ref_samples is None:   # a flat or lost step never gets here: no samples built
            self._ref_samples = geo.grid_samples(ref, self.affine, cfg.grid_step_px)
        motion, cov, _ = geo.direct_fit(self._ref_samples, cur, warp, self.affine,
                                        floor=cfg.floor_px, max_std=cfg.max_std,
                                        max_independent=cfg.max_independent,
                                        min_std_px=cfg.min_std_px, fit_gain=True)  # ECC ignores gain
        return motion, cov

    def _pixel_warp(self, motion: np.ndarray) -> np.ndarray:
        return geo.pixel_warp(self.affine, motion)

    # -- markers ------------------------------------------------------------------------
    def _blobs(self, hp: np.ndarray) -> np.ndarray:
        """(N, 2) marker centroids (u, v) px of a high-pass image, by this config's rule."""
        return mk.blobs(hp, threshold=self.config.marker_threshold, area_px=self.config.marker_area_px)

    def _observe_markers(self, img: tuple[np.ndarray, np.ndarray]) -> Observation:
        cfg = self.config
        ref_pts, cur_pts = self.ref_markers, self._blobs(img[1])
        n_ref = len(ref_pts)
        if n_ref < cfg.min_inliers or len(cur_pts) < cfg.min_inliers:
            return _lost({"markers": float(n_ref)})
        pred = self._pixel_warp(self._last_motion).astype(np.float64)
        guess = ref_pts @ pred[:, :2].T + pred[:, 2]
        d = np.linalg.norm(guess[:, None, :] - cur_pts[None, :, :], axis=2)
        j = np.argmin(d, axis=1)
        near = d[np.arange(n_ref), j] < 0.5 * self._spacing  # markers move less than half a spacing
        inner = (mk.interior(ref_pts, self.shape, 0.5 * self._spacing)
                 & mk.interior(cur_pts[j], self.shape, 0.5 * self._spacing))[near]
        p, q = geo.to_hand(self.affine, ref_pts[near]), geo.to_hand(self.affine, cur_pts[j[near]])
        # markers outside the contact stay put and say nothing about the object: when enough
        # markers moved, the object's motion is the rigid motion of those (the stick region)
        moved = np.linalg.norm(q - p, axis=1) > cfg.contact_motion_px * self.scale
        if moved.sum() >= max(cfg.min_inliers, 0.1 * len(p)):
            p, q, inner = p[moved], q[moved], inner[moved]
        fit = geo.ransac_rigid(p, q, threshold=cfg.ransac_threshold_px * self.scale)
        if fit is None or fit[1].sum() < cfg.min_inliers:
            return _lost({"markers": float(n_ref)})
        motion, inl = fit
        res = q[inl] - geo.apply(motion, p[inl])
        cov = geo.rigid_fit_covariance(q[inl], res, floor_mm=cfg.floor_px * self.scale,
                                       max_std=cfg.max_std)
        nonrigid, radius = mk.marker_nonrigid(p[inner], q[inner], motion,
                                              bound_mm=0.5 * self._spacing * self.scale)
        # the field's departure from one rigid motion (shear of the gel, a sliding annulus
        # around a sticking centre) is systematic, shared by all markers: it does not average
        # down over N markers, so it bounds the rigid motion's precision by itself (markers
        # within half a spacing of the image border are left out: a blob the border cuts has
        # a shifted centroid, which is the image's edge, not the gel's shear)
        cov = cov + np.diag([nonrigid ** 2, nonrigid ** 2, (nonrigid / max(radius, 1e-6)) ** 2])
        # the same residuals as slip evidence: a chi-square against the per-marker floor
        chi2, dof = mk.nonrigid_chi2(p[inner], q[inner], motion, sigma_mm=self.floor.std[0],
                                     bound_mm=0.5 * self._spacing * self.scale)
        return Observation(motion=motion, covariance=cov, ok=True,
                           overlap=float(inl.sum()) / n_ref,
                           extras={"markers": float(n_ref), "inliers": float(inl.sum()),
                                   "moved": float(len(p)), "nonrigid_mm": nonrigid,
                                   "nonrigid_chi2": chi2, "nonrigid_dof": dof})


def _try_ecc(ref, cur, warp, cfg, half=None) -> tuple[np.ndarray | None, float]:
    try:
        return _ecc_pyramid(ref, cur, warp, cfg, half=half)
    except cv2.error:  # OpenCV raises when ECC diverges
        return None, 0.0


def _ecc_pyramid(ref, cur, warp, cfg, half=None) -> tuple[np.ndarray, float]:
    """Euclidean ECC at half size (the imprint's texture survives it; 4x fewer pixels), then
    optionally a few full-resolution iterations; (2, 3) warp ref->cur and the correlation.
    ``half``: ``(cv2.pyrDown(ref), cv2.pyrDown(cur))`` when the caller has them."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, cfg.ecc_iterations, cfg.ecc_eps)
    small_r, small_c = (cv2.pyrDown(ref), cv2.pyrDown(cur)) if half is None else half
    half = warp.copy()
    half[:, 2] *= 0.5
    rho, half = cv2.findTransformECC(small_r, small_c, half, cv2.MOTION_EUCLIDEAN, crit, None, 1)
    half[:, 2] *= 2.0
    if not cfg.ecc_full_resolution:
        return half, float(rho)
    rho, warp = cv2.findTransformECC(ref, cur, half, cv2.MOTION_EUCLIDEAN,
                                     (crit[0], max(cfg.ecc_iterations // 4, 3), cfg.ecc_eps), None, 1)
    return warp, float(rho)


def _std_and_half(ref: np.ndarray) -> tuple[float, np.ndarray]:
    """(std, half-size image) of a reference imprint."""
    return float(ref.std()), cv2.pyrDown(ref)


def _overlap(warp: np.ndarray, shape) -> float:
    """Share of reference pixels that stay inside the image under ``warp``."""
    h, w = shape
    q = _overlap_grid(h, w) @ warp[:, :2].T + warp[:, 2]
    return float(np.mean((q[:, 0] >= 0) & (q[:, 1] >= 0) & (q[:, 0] < w) & (q[:, 1] < h)))


@functools.lru_cache(maxsize=8)
def _overlap_grid(h: int, w: int) -> np.ndarray:
    """(N, 2) integer (u, v) pixels every 8 px of an (h, w) image (read-only; once per size)."""
    v, u = np.mgrid[0:h:8, 0:w:8]
    grid = np.stack([u.ravel(), v.ravel()], 1)
    grid.setflags(write=False)
    return grid


def _raw(frame: Frame, shape: tuple[int, int]) -> np.ndarray:
    """The frame's tactile image, or a blank one when it is missing."""
    return np.zeros(shape, np.uint8) if frame.tactile is None else np.asarray(frame.tactile)


def _lost(extras: dict) -> Observation:
    return Observation(motion=np.zeros(3), covariance=np.eye(3), ok=False, overlap=0.0,
                       extras={k: float(v) for k, v in extras.items()})
