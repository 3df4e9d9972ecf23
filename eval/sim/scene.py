"""One simulated grasp: motion, gripper poses, ground truth and rendered frames.

Frames follow the paper (Sec. IV-B, Eq. 6): the object is fixed in the robot frame at
``P_true``; the gripper moves, ``G_t = G_0 . inv(dp_t)``; the in-hand object pose the renderers
draw is ``q_t = inv(G_t) . P_true``; the ground truth is ``fusion.frames.pose_changes(G)``
computed from the stored gripper poses, not taken from the profile.
"""

from __future__ import annotations

import zlib
from functools import lru_cache

import cv2
import numpy as np

from common.preprocess import resample_indices
from eval.sequence import Sequence
from eval.sim.camera import CameraRenderer
from eval.sim.catalog import ObjectSpec
from eval.sim.config import SimConfig
from eval.sim.geometry import CameraGeometry, TactileGeometry
from eval.sim.motion import motion_profile
from eval.sim.renderers import make_tactile_renderer
from eval.sim.textures import TextureImage, height_texture, outline_mask, visual_texture
from fusion import se2
from fusion.frames import pose_changes


def geometries(cfg: SimConfig) -> tuple[CameraGeometry, TactileGeometry]:
    """Sensor geometry for ``cfg``; focal length and mm/px scale with the image width so the
    field of view and the gel window stay the same physical size at any resolution."""
    c, t = cfg.camera, cfg.tactile
    cam = CameraGeometry(height=c.height, width=c.width, focal_px=c.focal_px * c.width / 120,
                         plane_distance_mm=c.plane_distance_mm)
    tac = TactileGeometry(height=t.height, width=t.width, mm_per_px=t.mm_per_px * 120 / t.width,
                          channels=t.channels, markers=t.markers)
    return cam, tac


def object_seed(spec: ObjectSpec) -> int:
    """An object's look is a property of the object, the same in every sequence and preset."""
    return zlib.crc32(spec.name.encode())


@lru_cache(maxsize=4)
def _textures(spec: ObjectSpec, vis_res: float, tac_res: float):
    seed = object_seed(spec)
    mask = outline_mask(spec.outline, 0.5)
    dist = cv2.distanceTransform((mask.image > 0.5).astype(np.uint8), cv2.DIST_L2, 5) * 0.5
    return (visual_texture(spec, res=vis_res, seed=seed),
            height_texture(spec, res=tac_res, seed=seed + 1), TextureImage(dist, 0.5, mask.origin))


def _depth_inside(dist: TextureImage, pts: np.ndarray) -> np.ndarray:
    """Distance (mm) from object points (N, 2) to the outline; 0 outside."""
    uv = (pts - np.asarray(dist.origin)) / dist.res
    u = np.clip(np.round(uv[:, 0]).astype(int), 0, dist.image.shape[1] - 1)
    v = np.clip(np.round(uv[:, 1]).astype(int), 0, dist.image.shape[0] - 1)
    return dist.image[v, u]


def _grasp(rng: np.random.Generator, spec: ObjectSpec, cfg: SimConfig, kind: str, n: int,
           dist: TextureImage) -> tuple[np.ndarray, np.ndarray]:
    """Initial in-hand pose q0 (3,) and 30 Hz pose changes dp (n, 3), keeping the sensor centre
    at least ``contact_margin_mm`` inside the outline (shrinking the slide if needed)."""
    m = cfg.motion
    margin = min(m.contact_margin_mm, 0.6 * float(dist.image.max()))
    for _ in range(100):  # initial grasp offset: different every time, on the object
        q0 = np.array([*rng.uniform(-0.3, 0.3, 2) * np.array(spec.outline.extent_mm()) / 2,
                       rng.uniform(-0.25, 0.25)])
        if _depth_inside(dist, se2.inverse(q0)[None, :2])[0] >= margin:
            break
    else:
        q0 = np.zeros(3)
    dp = motion_profile(rng, kind, n, max_trans_mm=m.max_trans_mm,
                        max_rot_rad=np.deg2rad(m.max_rot_deg))
    for _ in range(20):
        contact = se2.compose(se2.inverse(se2.compose(dp, q0[None])), np.zeros(3))[:, :2]
        if _depth_inside(dist, contact).min() >= margin:
            break
        dp[:, :2] *= 0.8
    return q0, dp


def _shear(q: np.ndarray, limit_mm: float = 0.5) -> np.ndarray:
    """(n, 2) gel shear: the gel lags the sliding object until it slips (stick-slip)."""
    lag, out = q[0, :2].copy(), np.zeros((len(q), 2))
    for i, p in enumerate(q[:, :2]):
        lag += 0.4 * (p - lag)
        d = p - lag
        norm = np.linalg.norm(d)
        if norm > limit_mm:
            lag = p - d * (limit_mm / norm)
        out[i] = p - lag
    return out


def _frames(rng, cfg: SimConfig, vis_tex, hgt_tex, idx, q30, world30, stamps30):
    """Render camera (T, H, W) and tactile (T, H, W[, C]) uint8 at the kept 30 Hz samples."""
    cam_g, tac_g = geometries(cfg)
    camera = CameraRenderer(geometry=cam_g, texture=vis_tex, rng=rng, noise_std=cfg.camera.noise_std,
                            blur=cfg.camera.blur)
    tactile = make_tactile_renderer(cfg.tactile.renderer, geometry=tac_g, texture=hgt_tex, rng=rng,
                                    noise_std=cfg.tactile.noise_std, **cfg.tactile.renderer_options())
    shear30 = _shear(q30)
    cams, tacs = [], []
    for i in idx:  # a per-frame backend draws its noise interleaved with the camera's (fixed order)
        j = max(i - 1, 0)  # the pose 1/30 s earlier, for motion blur
        cams.append(camera.render(q=q30[i], q_prev=q30[j], world=world30[i],
                                  world_prev=world30[j], t=stamps30[i]))
        if not tactile.batched:
            tacs.append(tactile.render(q=q30[i], shear_mm=shear30[i]))
    tac = tactile.render_batch(q=q30[idx], shear_mm=shear30[idx]) if tactile.batched else np.stack(tacs)
    return np.stack(cams), tac, tactile.name


def simulate_sequence(*, spec: ObjectSpec, kind: str, index: int, seed: np.random.SeedSequence,
                      cfg: SimConfig, name: str | None = None) -> Sequence:
    """Simulate one grasp of ``spec`` with a ``kind`` motion; everything random comes from ``seed``."""
    rng = np.random.default_rng(seed)
    m = cfg.motion
    cam_g, tac_g = geometries(cfg)
    vis_tex, hgt_tex, dist = _textures(spec, cfg.camera.texture_res_mm, tac_g.mm_per_px)
    ratio = m.generation_hz / m.rate_hz
    n30 = int(round((m.steps + (0 if m.long else int(rng.integers(-3, 4))) - 1) * ratio)) + 1
    q0, dp = _grasp(rng, spec, cfg, kind, n30, dist)
    g0 = np.array([rng.uniform(350, 450), rng.uniform(-50, 50), rng.uniform(-np.pi, np.pi)])
    grippers30 = se2.compose(g0[None], se2.inverse(dp))  # G_t = G_0 . inv(dp_t)
    p_true = se2.compose(g0, q0)  # the object stays here in the robot frame
    stamps30 = np.arange(n30) / m.generation_hz
    idx = resample_indices(stamps30, m.rate_hz)
    grippers = grippers30[idx]
    q30 = se2.compose(se2.inverse(grippers30), p_true[None])  # q_t = inv(G_t) . P_true
    world30 = se2.between(grippers30, g0[None])  # cloth (fixed in the world) seen from the hand
    camera, tactile, renderer = _frames(rng, cfg, vis_tex, hgt_tex, idx, q30, world30, stamps30)
    cov = np.diag(np.square(cfg.pregrasp_std))
    pregrasp = se2.compose(p_true + rng.multivariate_normal(np.zeros(3), cov), np.zeros(3))
    meta = {"object": spec.name, "known": spec.known, "motion": kind, "source": "sim",
            "rate_hz": m.rate_hz, "sensor": {"camera": cam_g.meta(), "tactile": tac_g.meta()},
            "generator": {"preset": cfg.preset, "index": index, "seed_entropy": str(seed.entropy),
                          "seed_spawn_key": list(seed.spawn_key), "renderer": renderer,
                          "pregrasp_true": p_true.tolist(), "grasp_offset": q0.tolist(),
                          "gripper0": g0.tolist(), "small": spec.small,
                          "surface": spec.tactile.kind, "visual": spec.visual.kind}}
    return Sequence(name=name or f"{spec.name}_{kind}_{index:02d}", stamps=stamps30[idx],
                    camera=camera, tactile=tactile, gripper_poses=grippers,
                    ground_truth=pose_changes(grippers), pregrasp_pose=pregrasp,
                    pregrasp_cov=cov, meta=meta)
