"""Training throughput of the presets (frames/s), on synthetic uint8 batches.

``python -m dgml.speed [--threads 2] [--presets paper,half,...]`` prints JSON: for each preset
and variant, frames per second of full training steps (forward, Huber loss, backward, Adam) on
batches of ``batch`` windows of ``window`` steps. One frame = one camera + one tactile image.
Data loading is excluded (the trainer's uint8 cache makes it negligible); the CPU is shared, so
the load average is printed beside the numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import torch

from dgml.evaluate import huber_loss
from dgml.model import ModelConfig, build_model
from dgml.presets import PRESETS, get_preset


def train_fps(preset: str, variant: str = "dgml", *, batch: int = 8, window: int = 20,
              seconds: float = 10.0, warmup: int = 2) -> float:
    """Frames/s of training steps of ``preset``/``variant`` measured for about ``seconds``."""
    p = get_preset(preset)
    model = build_model(ModelConfig(p, variant=variant, window=window)).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    cam = torch.randint(0, 256, (batch, window, *p.camera_hw), dtype=torch.uint8)
    tac = torch.randint(0, 256, (batch, window, *p.tactile_hw), dtype=torch.uint8)
    tgt, mask = torch.randn(batch, window, 3), torch.ones(batch, window)
    n, t0 = -warmup, 0.0
    while n < 1 or time.perf_counter() - t0 < seconds:
        if n == 0:
            t0 = time.perf_counter()
        out = model(cam if model.uses_camera else None, tac if model.uses_tactile else None)[0]
        loss = huber_loss(out, tgt, mask, model.target_scale)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        n += 1
    return n * batch * window / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--presets", default=",".join(p for p in PRESETS if p != "tiny"))
    ap.add_argument("--variants", default="dgml")
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    result = {"threads": args.threads, "loadavg_before": os.getloadavg()[0], "fps": {}}
    for name in args.presets.split(","):
        for variant in args.variants.split(","):
            result["fps"][f"{name}/{variant}"] = round(train_fps(name, variant,
                                                                 seconds=args.seconds), 1)
    result["loadavg_after"] = os.getloadavg()[0]
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
