"""Simulator speed: camera+tactile pairs per second per tactile backend, at the default sizes.

Baseline measured in the same run: the bare per-frame floor, one single-channel
``cv2.warpAffine`` of each precomputed texture with no shading, blur, noise or compositing.
Prints JSON.
Run: ``OMP_NUM_THREADS=1 python bench/sim_speed.py [--frames 600]``.
"""

from __future__ import annotations

import argparse
import json
import time

import cv2
import numpy as np

from eval.sim.camera import CameraRenderer
from eval.sim.catalog import SimError, load_catalog
from eval.sim.config import preset
from eval.sim.geometry import warp_matrix
from eval.sim.scene import _textures, geometries
from eval.sim.tactile import make_tactile_renderer


def _poses(n: int) -> np.ndarray:
    t = np.linspace(0, 1, n)
    return np.column_stack([10 * np.sin(6 * t), 5 * t, 0.3 * np.sin(4 * t)])


def _bare(cam_g, tac_g, vis, hgt, qs) -> float:
    f = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    vis_img, hgt_img = np.ascontiguousarray(vis.image[..., 0]), np.ascontiguousarray(hgt.image[..., 0])
    t0 = time.perf_counter()
    for q in qs:
        cv2.warpAffine(vis_img, warp_matrix(vis.image_from_object(), q, cam_g.hand_from_image()),
                       (cam_g.width, cam_g.height), flags=f)
        cv2.warpAffine(hgt_img, warp_matrix(hgt.image_from_object(), q, tac_g.hand_from_image()),
                       (tac_g.width, tac_g.height), flags=f)
    return len(qs) / (time.perf_counter() - t0)


def _full(cam, tac, qs) -> float:
    t0 = time.perf_counter()
    for i, q in enumerate(qs):
        cam.render(q=q, q_prev=qs[i - 1], world=q, world_prev=qs[i - 1], t=i / 15)
        tac.render(q=q, shear_mm=np.zeros(2))
    return len(qs) / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--object", default="tape_a")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    cfg = preset("paper")
    cam_g, tac_g = geometries(cfg)
    spec = load_catalog()[args.object]
    t0 = time.perf_counter()
    _textures.cache_clear()
    vis, hgt, _ = _textures(spec, cfg.camera.texture_res_mm, tac_g.mm_per_px)
    precompute_s = time.perf_counter() - t0
    qs = _poses(args.frames)
    rng = np.random.default_rng(0)
    cam = CameraRenderer(geometry=cam_g, texture=vis, rng=rng)
    bare = _bare(cam_g, tac_g, vis, hgt, qs)
    result = {"object": args.object, "frames": args.frames, "camera_hw": [cam_g.height, cam_g.width],
              "tactile_hw": [tac_g.height, tac_g.width], "texture_precompute_s": round(precompute_s, 4),
              "baseline_bare_warp_pairs_per_s": round(bare, 1), "backends": {}}
    for name in ("shader", "taxim"):
        try:
            tac = make_tactile_renderer(name, geometry=tac_g, texture=hgt, rng=rng)
        except SimError as exc:
            result["backends"][name] = {"available": False, "reason": str(exc)}
            continue
        fps = _full(cam, tac, qs)
        result["backends"][name] = {"available": True, "pairs_per_s": round(fps, 1),
                                    "cost_vs_bare_warp": round(bare / fps, 2)}
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
