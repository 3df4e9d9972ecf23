"""DGML speed: streaming step latency and training throughput, each against a plain eager
reference measured in the same run (interleaved rounds, so load changes hit both alike).

    python bench/dgml_speed.py [--preset paper] [--threads 2] [--rounds 15] [--train-seconds 20]

Prints JSON. Streaming: batch 1, one step with carried LSTM state, median and p99 ms per step;
``reference`` is ``DGMLNet.step`` in eager mode under ``torch.no_grad``; candidates are
``inference_mode``, :func:`dgml.fast.fast_step` (BN folded, explicit LSTM cell, TorchScript
freeze) with and without channels_last, and in bfloat16 autocast, and the ONNX step graph in
onnxruntime (when the ``onnx`` extra is installed); ``max_abs_error`` is the
largest output difference (mm / rad / alpha) from the reference over the timed steps.
Training: frames/s of full steps (forward, Huber loss, backward, Adam) on batches of 8 windows
of 20 steps; reference eager float32; candidates channels_last and bfloat16 autocast (oneDNN uses
AVX512-BF16 / AMX where present), with the loss difference after the same steps from the same
weights. The CPU is shared: the load average before and after is printed.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import time

import numpy as np
import torch

from dgml.evaluate import huber_loss
from dgml.fast import fast_step
from dgml.model import ModelConfig, build_model
from dgml.presets import get_preset


def _frames(p, n, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [(torch.randint(0, 256, (1, *p.camera_hw), generator=g, dtype=torch.uint8),
             torch.randint(0, 256, (1, *p.tactile_hw), generator=g, dtype=torch.uint8))
            for _ in range(n)]


def _stream_impls(model):
    def eager(cam, tac, s):
        with torch.no_grad():
            return model.step(cam, tac, s)

    def inference(cam, tac, s):
        with torch.inference_mode():
            return model.step(cam, tac, s)

    return {"reference_eager_no_grad": eager, "inference_mode": inference,
            "fused_jit": fast_step(model), "fused_jit_channels_last": fast_step(model, channels_last=True),
            "fused_jit_bf16": fast_step(model, bf16=True),
            "fused_jit_bf16_channels_last": fast_step(model, bf16=True, channels_last=True),
            **_onnx(model)}


def _onnx(model) -> dict:
    """The onnxruntime step graph, where the ``onnx`` extra is installed."""
    try:
        from dgml.onnx_export import onnx_step

        return {"onnxruntime": onnx_step(model)}
    except ImportError:
        return {}


def streaming(model, rounds: int, steps: int, settle: float = 0.0) -> dict:
    """Per-step latency of each implementation, interleaved by round; ``settle`` seconds of
    pause after each implementation's block, so that one runtime's idle worker threads (torch's
    OpenMP pool spins after its ops) do not steal the cores from the next one."""
    impls = _stream_impls(model)
    frames = _frames(model.config.preset, steps)
    times = {k: [] for k in impls}
    errs = {k: 0.0 for k in impls}
    for r in range(rounds + 1):  # round 0 warms up
        outs = {}
        for name, fn in impls.items():
            s, ys = model.initial_state(1), []
            time.sleep(settle)
            for cam, tac in frames:
                t0 = time.perf_counter()
                y, a, _, s = fn(cam, tac, s)
                if r:
                    times[name].append(time.perf_counter() - t0)
                ys.append(torch.cat([y[0], a]).float())
            outs[name] = torch.stack(ys)
        ref = outs["reference_eager_no_grad"]
        for name in impls:
            errs[name] = max(errs[name], float((outs[name] - ref).abs().max()))
    base = float(np.median(times["reference_eager_no_grad"]))
    return {name: {"median_ms": round(1e3 * float(np.median(t)), 3),
                   "p99_ms": round(1e3 * float(np.percentile(t, 99)), 3),
                   "speedup_vs_reference": round(base / float(np.median(t)), 2),
                   "max_abs_error": errs[name]} for name, t in times.items()}


def _train_impl(model, *, channels_last=False, bf16=False):
    model = copy.deepcopy(model).train()
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)

    def step(cam, tac, tgt, mask):
        with torch.autocast("cpu", torch.bfloat16, enabled=bf16):
            out = model(cam, tac)[0]
        loss = huber_loss(out.float(), tgt, mask, model.target_scale)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loss.item()

    return step


def training(model, seconds: float, batch: int = 8, window: int = 20) -> dict:
    """Frames/s of each training implementation over interleaved rounds of about 2 s each."""
    p = model.config.preset
    g = torch.Generator().manual_seed(1)
    cam = torch.randint(0, 256, (batch, window, *p.camera_hw), generator=g, dtype=torch.uint8)
    tac = torch.randint(0, 256, (batch, window, *p.tactile_hw), generator=g, dtype=torch.uint8)
    tgt, mask = torch.randn(batch, window, 3, generator=g), torch.ones(batch, window)
    impls = {"reference_eager": _train_impl(model),
             "channels_last": _train_impl(model, channels_last=True),
             "bf16_autocast": _train_impl(model, bf16=True),
             "bf16_channels_last": _train_impl(model, channels_last=True, bf16=True)}
    spent = {k: 0.0 for k in impls}
    n = {k: 0 for k in impls}
    losses = {k: [] for k in impls}
    for fn in impls.values():  # warm-up
        fn(cam, tac, tgt, mask)
    t_end = time.perf_counter() + seconds * len(impls)
    while time.perf_counter() < t_end:
        for name, fn in impls.items():
            t0 = time.perf_counter()
            losses[name].append(fn(cam, tac, tgt, mask))
            spent[name] += time.perf_counter() - t0
            n[name] += 1
    fps = {k: n[k] * batch * window / spent[k] for k in impls}
    k_min = min(len(v) for v in losses.values())
    ref_loss = losses["reference_eager"][k_min - 1]
    return {k: {"frames_per_s": round(fps[k], 1),
                "speedup_vs_reference": round(fps[k] / fps["reference_eager"], 2),
                "steps": n[k], "loss_after_same_steps": losses[k][k_min - 1],
                "loss_rel_diff": abs(losses[k][k_min - 1] - ref_loss) / max(abs(ref_loss), 1e-12)}
            for k in impls}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--variant", default="dgml")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--steps", type=int, default=20, help="streamed steps per round")
    ap.add_argument("--train-seconds", type=float, default=20.0, help="per implementation")
    ap.add_argument("--skip-training", action="store_true")
    ap.add_argument("--settle", type=float, default=0.3,
                    help="pause (s) before each implementation's block of streamed steps")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = build_model(ModelConfig(get_preset(args.preset), variant=args.variant))
    model.set_normalisation(input_mean=(110.0, 120.0), input_std=(50.0, 40.0),
                            target_scale=(3.0, 3.0, 0.05))
    with torch.no_grad():  # non-trivial BN statistics, so folding is really tested
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
    model.eval()
    result = {"preset": args.preset, "variant": args.variant, "threads": args.threads,
              "torch": torch.__version__, "loadavg_before": os.getloadavg()[0],
              "settle_s": args.settle,
              "streaming": streaming(model, args.rounds, args.steps, args.settle)}
    if not args.skip_training:
        result["training"] = training(model, args.train_seconds)
    result["loadavg_after"] = os.getloadavg()[0]
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
