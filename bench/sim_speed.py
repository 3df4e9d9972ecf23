"""Simulator speed: camera+tactile pairs per second per tactile backend, at the default sizes.

Baseline measured in the same run: the bare per-frame floor, one single-channel
``cv2.warpAffine`` of each precomputed texture with no shading, blur, noise or compositing.
``taxim`` (when the extra is installed) renders its tactile frames in batches, after one warm-up
batch that pays for JAX's compilation (reported apart, with the simulator's set-up time); XLA is
held to one thread unless ``XLA_FLAGS`` is set. Prints JSON.
Run: ``OMP_NUM_THREADS=1 python bench/sim_speed.py [--frames 600] [--shadow-frames 48]``.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import cv2
import numpy as np

from eval.sim.camera import CameraRenderer
from eval.sim.catalog import SimError, load_catalog
from eval.sim.config import preset
from eval.sim.geometry import warp_matrix
from eval.sim.scene import _textures, geometries
from eval.sim.renderers import make_tactile_renderer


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
    """Pairs per second: camera per frame; tactile per frame or, if batched, all at once."""
    t0 = time.perf_counter()
    for i, q in enumerate(qs):
        cam.render(q=q, q_prev=qs[i - 1], world=q, world_prev=qs[i - 1], t=i / 15)
        if not tac.batched:
            tac.render(q=q, shear_mm=np.zeros(2))
    if tac.batched:
        tac.render_batch(q=qs, shear_mm=np.zeros((len(qs), 2)))
    return len(qs) / (time.perf_counter() - t0)


def _backends(args) -> list[tuple[str, str, dict, int]]:
    """(label, backend, options, frames) to measure."""
    out = [("shader", "shader", {}, args.frames), ("taxim", "taxim", {}, args.frames)]
    if args.shadow_frames > 0:
        out.append(("taxim_shadow", "taxim", {"shadow": True}, args.shadow_frames))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--object", default="tape_a")
    ap.add_argument("--shadow-frames", type=int, default=48, help="taxim with shadows (0: skip)")
    args = ap.parse_args()
    os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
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
              "baseline_bare_warp_pairs_per_s": round(bare, 1), "xla_flags": os.environ["XLA_FLAGS"],
              "backends": {}}
    for label, name, options, n in _backends(args):
        t0 = time.perf_counter()
        try:
            tac = make_tactile_renderer(name, geometry=tac_g, texture=hgt, rng=rng, **options)
        except SimError as exc:
            result["backends"][label] = {"available": False, "reason": str(exc)}
            continue
        entry = {"available": True, "frames": n}
        if tac.batched:  # JAX compiles on the first batch: keep that out of the rate
            tac.render_batch(q=qs[:1], shear_mm=np.zeros((1, 2)))
            entry["setup_and_compile_s"] = round(time.perf_counter() - t0, 2)
        fps = _full(cam, tac, qs[:n])
        entry.update(pairs_per_s=round(fps, 1), cost_vs_bare_warp=round(bare / fps, 2))
        if "shader" in result["backends"] and label != "shader":
            entry["slowdown_vs_shader"] = round(result["backends"]["shader"]["pairs_per_s"] / fps, 1)
        result["backends"][label] = entry
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
