"""Camera optical flow: sparse Lucas-Kanade on the object, a robust rigid fit in hand mm.

The gripper camera looks at the object against a uniform (green) cloth, and the fingers hide
fixed pixel boxes (``meta["sensor"]["camera"]["finger_rects"]``). The object is separated from
the cloth by its difference to a background grey level (calibration field ``background_gray``
when the sensor has it, else a robust estimate from the first frame's border), features are
tracked from the reference (a keyframe or the previous frame) with forward-backward checked
pyramidal LK, mapped through ``hand_from_image`` to millimetres on the contact plane and fitted
with RANSAC + Kabsch. The covariance is the Gauss-Newton covariance of that fit from its own
residuals and inlier geometry; few inliers (object left the view, hidden, blank image) give a
"lost" measurement with a large covariance. An affine fit beside it measures what the planar
rigid model cannot represent (scale and shear of the object's image, from motion out of the
image plane); beyond ``max_stretch`` that motion is added to the covariance and reported in
``extras`` (``stretch``, ``nonrigid_mm``).
"""

from __future__ import annotations

from typing import FrozenSet

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from estimators import calibration as cal
from estimators import geometry as geo
from estimators import quality as ql
from estimators.keyframe import LOST_STD, Observation, Reference, ReferenceChain
from fusion.protocols import Frame
from fusion.types import Measurement


class OpticalFlowConfig(BaseModel):
    """Settings of :class:`OpticalFlowEstimator` (pixels unless named otherwise)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    reference: Reference = "keyframe"
    min_overlap: float = Field(0.5, ge=0, le=1, description="renew the keyframe below this inlier share")
    max_rotation: float = Field(0.05, gt=0, description="renew the keyframe beyond this rotation, rad")
    max_corners: int = Field(120, ge=8)
    corner_quality: float = Field(0.01, gt=0, lt=1)
    min_corner_eig: float = Field(4e-4, ge=0, description="absolute corner strength (cv2.cornerMinEigenVal); "
                                  "grey noise of std 2 gives about 6e-5")
    corner_distance: float = Field(0.025, gt=0, lt=1, description="corner spacing, share of the image "
                                   "width (3 px at 120 px): the same object keeps the same corners "
                                   "at any resolution")
    lk_window_px: int = Field(15, ge=5)
    lk_levels: int | None = Field(None, ge=0, description="LK pyramid levels; None: as many as keep "
                                  "the coarsest level at least 4 LK windows wide")
    fb_threshold_px: float = Field(1.0, gt=0)
    ransac_threshold_px: float = Field(1.5, gt=0)
    min_inliers: int = Field(8, ge=3)
    background_k: float = Field(3.0, gt=0, description="foreground beyond k robust sigmas of the cloth")
    background_min_diff: float = Field(10.0, ge=0, description="... and at least this many grey levels")
    finger_margin_px: int = Field(2, ge=0)
    silhouette_margin_px: int = Field(4, ge=0, description="features at least this far inside the object")
    floor_px: float = Field(0.1, gt=0, description="tracking noise floor (quantisation)")
    max_independent: float = Field(4.0, gt=0, description="correlated features count as at most this many")
    max_stretch: float = Field(0.06, ge=0, description="principal stretch of the features' affine "
                               "fit beyond which the motion counts as leaving the image plane")
    # A lost or blind step carries no information: its measurement (kept so that its health
    # flags reach the tracker) is uninformative, 1 m / 3 rad. A tighter "lost" claim (it was
    # 10-20 mm) said "no motion since the keyframe" on every blind step, and a tracker fusing
    # those repeated claims was pulled to zero motion (tactile replaced by noise: fused 11.2 mm
    # vs optical flow alone 8.16 mm in the fault matrix).
    lost_std: tuple[float, float, float] = LOST_STD
    max_std: tuple[float, float, float] = (50.0, 50.0, 1.0)
    auto_occluders: bool = Field(True, description="mask static features (fingers) found while the "
                                 "scene moves; off when finger_rects are given")
    static_px: float = Field(0.3, gt=0, description="a feature moving less is static ...")
    moving_px: float = Field(1.5, gt=0, description="... one that moved more may be on the moving object")
    occluder_cell: float = Field(0.05, gt=0, lt=1, description="mask cell side, share of the image width")
    min_moving: int = Field(4, ge=3, description="features of a coherent moving set beside a static "
                            "one: two define a rigid motion, two more confirm it")


class OpticalFlowEstimator:
    """Camera-only estimator. ``camera``: the ``meta["sensor"]["camera"]`` dict."""

    name = "optical_flow"
    inputs: FrozenSet[str] = frozenset({"camera"})

    def __init__(self, *, camera: dict, config: OpticalFlowConfig | None = None,
                 calibration="default"):
        self.config = cfg = config or OpticalFlowConfig()
        self.affine = geo.affine_2x3("sensor.camera.hand_from_image",
                                     geo.sensor_field(camera, "hand_from_image", "sensor.camera"))
        self.shape = (int(geo.sensor_field(camera, "height", "sensor.camera")),
                      int(geo.sensor_field(camera, "width", "sensor.camera")))
        self.scale = geo.mm_per_px(self.affine)
        self.background_gray = camera.get("background_gray")
        self.finger_mask = _rect_mask(self.shape, camera.get("finger_rects", []), cfg.finger_margin_px)
        self.auto_occluders = cfg.auto_occluders and not camera.get("finger_rects")
        self.quality = ql.FrameQuality(modality="camera")
        self.cov_model = cal.resolve(cal.default_for(camera) if calibration == "default" else calibration,
                                     self.name)
        radius = 0.5 * float(np.hypot(*self.shape)) * self.scale
        self.floor = cal.Floor.from_sensor(mm_per_px=self.scale, radius_mm=radius,
                                           floor_px=self.cov_model.floor_px)
        self.floor_mm = self.floor.std[0]
        self.chain = ReferenceChain(source=self.name, reference=cfg.reference,
                                    min_overlap=cfg.min_overlap, lost_std=cfg.lost_std,
                                    max_rotation=cfg.max_rotation)
        self._lk = dict(winSize=(cfg.lk_window_px, cfg.lk_window_px), maxLevel=self._levels(),
                        criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03))

    def _levels(self) -> int:
        """LK pyramid levels: ``lk_levels``, or by default the most that keep the coarsest
        image at least 4 windows wide. Deeper, the window covers the whole object at the
        coarse levels and LK follows its outline, which a round object keeps when it turns:
        with 3 levels at 120 px, simulated tape_b turned 0.22 rad (template matching on the
        frames agrees) while every feature moved by one translation (flow NEES 269 over that
        grasp; 10 with 1 level). The fine levels cannot undo a coarse start several pixels off."""
        cfg = self.config
        if cfg.lk_levels is not None:
            return cfg.lk_levels
        return max(0, int(np.floor(np.log2(self.shape[1] / (4.0 * cfg.lk_window_px)))))

    # -- protocol ---------------------------------------------------------------------
    def reset(self, *, first_frame: Frame) -> None:
        img = self._image(first_frame)
        self.quality.reset(first=img)
        self.static_mask = np.zeros(self.shape, bool)
        self._carry = np.zeros((0, 2), np.float32)  # the last fit's inliers, (N, 2) px
        self.bg = self._background(img)
        self.chain.reset(index=first_frame.index, stamp=first_frame.stamp)
        self._prev = img
        self._set_reference(img)

    def update(self, *, frame: Frame) -> Measurement | None:
        img = self._image(frame)
        q = self.quality.check(img)
        if q.blind or ql.CAMERA_FROZEN in q.flags:  # no information: keep the keyframe
            meas = self.chain.measurement(_lost(len(self.ref_pts), 0), index=frame.index,
                                          stamp=frame.stamp, health=q.flags, hold=True,
                                          extras=_q_extras(q))
            return cal.calibrate(meas, self.cov_model, self.floor, healthy=False)
        obs = self.chain.observe(img, observe=self._observe, set_reference=self._set_reference,
                                 previous=self._prev)
        self._prev = img
        health = q.flags + (() if obs.ok else (ql.TOO_FEW_FEATURES if obs.extras["features"]
                                               < self._min_fit() else ql.LOST,))
        meas = self.chain.measurement(obs, index=frame.index, stamp=frame.stamp, health=health,
                                      extras=_q_extras(q))
        self._last_motion = np.zeros(3) if self.chain.renewed else obs.motion
        if self.chain.renewed:
            self._set_reference(img)
        return cal.calibrate(meas, self.cov_model, self.floor, healthy=obs.ok)

    # -- pieces -----------------------------------------------------------------------
    def _image(self, frame: Frame) -> np.ndarray:
        img = frame.camera
        if img is None:
            return np.zeros(self.shape, np.uint8)  # missing frame: nothing to track
        img = np.asarray(img)
        if img.dtype != np.uint8:  # bad sensor content (NaN, floats) must not crash the tracker
            img = np.clip(np.nan_to_num(img.astype(np.float64)), 0, 255).astype(np.uint8)
        return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)

    def _background(self, img: np.ndarray) -> tuple[float, float]:
        """Grey level and robust sigma of the cloth: calibration or the first frame's border."""
        border = np.zeros(img.shape, bool)
        border[:3, :], border[-3:, :], border[:, :3], border[:, -3:] = True, True, True, True
        vals = img[border & ~self.finger_mask].astype(np.float64)
        mu = float(self.background_gray) if self.background_gray is not None else float(np.median(vals))
        sigma = 1.4826 * float(np.median(np.abs(vals - mu))) if vals.size else 0.0
        return mu, sigma

    def object_mask(self, img: np.ndarray) -> np.ndarray:
        """(H, W) bool: pixels that may carry object features (not cloth, not fingers)."""
        cfg = self.config
        mu, sigma = self.bg
        blur = cv2.blur(img, (3, 3)).astype(np.float32)
        fg = np.abs(blur - mu) > max(cfg.background_k * sigma, cfg.background_min_diff)
        if fg.mean() < 0.01:  # object and cloth alike in grey: let texture decide
            fg = np.ones_like(fg)
        # keep off the silhouette: its corners belong to object and cloth at once, and on
        # round objects (tapes, cans) the outline does not move when the object turns
        k = 2 * cfg.silhouette_margin_px + 1
        fg = cv2.erode(fg.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
        return fg & ~self.finger_mask & ~self.static_mask

    def _set_reference(self, img: np.ndarray) -> None:
        cfg = self.config
        mask = self.object_mask(img).astype(np.uint8) * 255
        pts = cv2.goodFeaturesToTrack(img, cfg.max_corners, cfg.corner_quality,
                                      max(cfg.corner_distance * img.shape[1], 1.0), mask=mask, blockSize=5)
        pts = np.zeros((0, 2), np.float32) if pts is None else pts.reshape(-1, 2)
        if len(pts):  # corners of sensor noise are not texture: absolute strength, not relative
            eig = cv2.cornerMinEigenVal(img, 5, 3)
            pts = pts[eig[pts[:, 1].astype(int), pts[:, 0].astype(int)] >= cfg.min_corner_eig]
        self.ref_img = img
        self.ref_pts = self._with_carried(pts, img.shape[1])
        self._carry = np.zeros((0, 2), np.float32)
        self._last_motion = np.zeros(3)

    def _with_carried(self, pts: np.ndarray, width: int) -> np.ndarray:
        """Once occluders are masked the object may show fewer corners than a fresh detection
        keeps (a plain face): the last fit's inliers, where they now are, stay features of the
        new keyframe (standard KLT practice), unless a fresh corner lies within the spacing."""
        carry = self._carry
        if not self.static_mask.any() or not len(carry):
            return pts
        uv = np.clip(carry.astype(int), 0, [self.shape[1] - 1, self.shape[0] - 1])
        carry = carry[~self.static_mask[uv[:, 1], uv[:, 0]]]  # never an occluder back in
        if len(pts):
            gap = np.linalg.norm(carry[:, None] - pts[None], axis=2).min(axis=1)
            carry = carry[gap >= max(self.config.corner_distance * width, 1.0)]
        return np.vstack([pts, carry]).astype(np.float32)

    def _observe(self, img: np.ndarray) -> Observation:
        cfg = self.config
        n_ref = len(self.ref_pts)
        tracked = self._track(img)
        if tracked is None:
            return _lost(n_ref, 0)
        p_px, q_px = self._drop_static(*tracked)
        p, q = geo.to_hand(self.affine, p_px), geo.to_hand(self.affine, q_px)
        stretch, nonrigid = out_of_plane(p, q)
        fit = geo.ransac_rigid(p, q, threshold=cfg.ransac_threshold_px * self.scale)
        if fit is None or fit[1].sum() < self._min_fit():
            return _lost(n_ref, 0 if fit is None else int(fit[1].sum()), stretch, nonrigid)
        motion, inl = fit
        self._carry = q_px[inl].astype(np.float32)
        res = q[inl] - geo.apply(motion, p[inl])
        cov = geo.rigid_fit_covariance(q[inl], res, floor_mm=cfg.floor_px * self.scale,
                                       max_std=cfg.max_std, max_independent=cfg.max_independent)
        if stretch > cfg.max_stretch:
            # scale or shear of the object's image: it turns or moves out of the plane the
            # rigid fit measures (a camera looking along the contact plane sees in-hand rotation
            # about the grasp axis only so), so the planar motion is uncertain by that much
            cov = cov + np.diag([nonrigid ** 2, nonrigid ** 2, stretch ** 2])
        n = int(inl.sum())
        return Observation(motion=motion, covariance=cov, ok=True, overlap=n / max(n_ref, 1),
                           extras={"inliers": float(n), "features": float(n_ref),
                                   "stretch": stretch, "nonrigid_mm": nonrigid})

    def _track(self, img: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Forward-backward LK from the reference; (N, 2) pairs of pixels or None."""
        if len(self.ref_pts) < self._min_fit():
            return None
        p0 = self.ref_pts.reshape(-1, 1, 2)
        guess = self._predict(self.ref_pts).reshape(-1, 1, 2).astype(np.float32)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(self.ref_img, img, p0, guess.copy(),
                                             flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **self._lk)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(img, self.ref_img, p1, p0.copy(),
                                                flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **self._lk)
        fb = np.linalg.norm((back - p0).reshape(-1, 2), axis=1)
        good = (st.ravel() == 1) & (st2.ravel() == 1) & (fb < self.config.fb_threshold_px)
        q = p1.reshape(-1, 2)
        inside = (q[:, 0] >= 0) & (q[:, 1] >= 0) & (q[:, 0] < img.shape[1] - 1) & (q[:, 1] < img.shape[0] - 1)
        good &= inside
        qi = np.clip(q[good].astype(int), 0, [img.shape[1] - 1, img.shape[0] - 1])
        keep = ~self.finger_mask[qi[:, 1], qi[:, 0]]  # landed behind a finger: occluded
        if keep.sum() < 3:
            return None
        return self.ref_pts[good][keep].astype(np.float64), q[good][keep].astype(np.float64)

    def _drop_static(self, p_px: np.ndarray, q_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Static occluders (the fingers, seen from a camera on the gripper), decided by a
        two-motion model: the identity explains the features within ``static_px`` of their
        reference; a RANSAC rigid fit of those that moved beyond ``moving_px`` explains a
        moving set when at least ``min_moving`` of them agree on one motion. Both present: the
        static features belong to something that does not move with the object, however many
        they are (a static majority would otherwise win the rigid fit); drop them and mask
        their cells from then on. A still scene, or incoherent motion (noise), masks nothing."""
        if not self.auto_occluders:
            return p_px, q_px
        cfg = self.config
        d = np.linalg.norm(q_px - p_px, axis=1)
        static = d < cfg.static_px
        moving = d > cfg.moving_px
        motion = self._coherent_motion(p_px[moving], q_px[moving]) if static.any() else None
        if motion is None:
            return p_px, q_px
        # a feature both motions explain (near the moving part's rotation centre) is no evidence
        static &= np.linalg.norm(geo.apply(motion, p_px) - q_px, axis=1) > cfg.ransac_threshold_px
        cell = max(int(round(cfg.occluder_cell * self.shape[1])), 2)
        for u, v in p_px[static].astype(int):
            self.static_mask[max(v - cell, 0):v + cell + 1, max(u - cell, 0):u + cell + 1] = True
        return p_px[~static], q_px[~static]

    def _coherent_motion(self, p_px: np.ndarray, q_px: np.ndarray) -> np.ndarray | None:
        """The rigid motion (3,) in pixels that at least ``min_moving`` of the (N, 2) pixel
        pairs (each moved beyond ``moving_px``) follow (RANSAC, ``ransac_threshold_px``) and
        that moves them by more than ``moving_px`` (median); None when there is no such motion
        (moving features that disagree: noise, not an object)."""
        cfg = self.config
        fit = geo.ransac_rigid(p_px, q_px, threshold=cfg.ransac_threshold_px) if len(p_px) >= cfg.min_moving else None
        if fit is None or fit[1].sum() < cfg.min_moving:
            return None
        motion, inl = fit
        shift = np.linalg.norm(geo.apply(motion, p_px[inl]) - p_px[inl], axis=1)
        return motion if np.median(shift) > cfg.moving_px else None

    def _min_fit(self) -> int:
        """Inliers a fit needs: ``min_inliers``; ``min_moving`` once static occluders are
        masked (the object's share of the view is what is left, and the identity-explained
        occluders already confirm that the frame was tracked)."""
        return self.config.min_moving if self.static_mask.any() else self.config.min_inliers

    def _predict(self, pts: np.ndarray) -> np.ndarray:
        """Reference pixels moved by the last motion (an initial guess for LK)."""
        lin_inv = np.linalg.inv(self.affine[:, :2])
        x = geo.apply(self._last_motion, geo.to_hand(self.affine, pts))
        return (x - self.affine[:, 2]) @ lin_inv.T


def out_of_plane(p: np.ndarray, q: np.ndarray) -> tuple[float, float]:
    """Non-rigid part of the motion ``p -> q`` ((N, 2) hand mm, N >= 3): a least-median affine
    fit ``A`` split by polar decomposition ``A = R S``; returns the largest principal stretch
    ``max |eig(S) - 1|`` and the RMS displacement (mm) that ``S - I`` gives the features about
    their centroid, i.e. the motion a planar rigid model cannot represent."""
    fit, _ = cv2.estimateAffine2D(p.astype(np.float32), q.astype(np.float32), method=cv2.LMEDS)
    if fit is None:
        return 0.0, 0.0
    u, sv, vt = np.linalg.svd(fit[:, :2])
    sym = vt.T @ np.diag(sv) @ vt  # S of A = R S
    d = (p - p.mean(0)) @ (sym - np.eye(2)).T
    return float(np.max(np.abs(sv - 1.0))), float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def _q_extras(q: ql.QualityReport) -> dict[str, float]:
    """The frame-quality statistics as measurement extras (``q_correlation``, ...)."""
    return {f"q_{k}": float(v) for k, v in q.signals.items()}


def _lost(n_ref: int, n_inliers: int, stretch: float = 0.0, nonrigid: float = 0.0) -> Observation:
    return Observation(motion=np.zeros(3), covariance=np.eye(3), ok=False, overlap=0.0,
                       extras={"inliers": float(n_inliers), "features": float(n_ref),
                               "stretch": stretch, "nonrigid_mm": nonrigid})


def _rect_mask(shape: tuple[int, int], rects, margin: int) -> np.ndarray:
    """(H, W) bool, True inside the (dilated) finger boxes ``[u0, v0, u1, v1]``."""
    mask = np.zeros(shape, bool)
    for r in rects:
        u0, v0, u1, v1 = (int(round(float(x))) for x in r)
        mask[max(v0 - margin, 0):v1 + margin, max(u0 - margin, 0):u1 + margin] = True
    return mask
