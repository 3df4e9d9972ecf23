"""Regenerate and pack the shipped DGML checkpoints: ``python -m eval.pipelines.pretrained
pack|make ...``.

``pack`` packs finished training runs (calibrating an uncalibrated one first on ``--data``, else
on the dataset it trained on, into a temp folder: the run is not touched); ``make`` is the whole
pipeline: simulate the paper data unless ``--data`` is given, train every recipe (first stage,
then the fine-tuning stage), calibrate, pack. Recipes, packing and the output check are
:mod:`dgml.pretrained.build`; see its docstring for the settings of the shipped runs.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

from common.atomic import atomic_write_bytes
from dgml.checkpoint import load_checkpoint
from dgml.errors import DGMLError
from dgml.pretrained import ROOT
from dgml.runtime import set_threads
from dgml.pretrained.build import (CALIBRATE_CORRUPTED, FINETUNE_PREFIX, FINETUNES, RECIPES, SETS, _dest,
                                   _shipped_epochs, _source, _train_data, finetune_recipe,
                                   pack_checkpoint, recipe, run_dir)
from eval.experiments.gate_check import corrupted_copies
from eval.pipelines.calibrate import calibrate
from eval.pipelines.train_data import train


def pack(runs: Path | str, out: Path | str = ROOT, *, data: Path | str | None = None,
         names: tuple[str, ...] | None = None, max_sequences: int | None = None,
         max_mb: float = 5.0, progress: bool = True, calibrate_missing: bool = True,
         prefix: str = f"{FINETUNE_PREFIX},{SETS['motion'][0]}") -> dict[str, Any]:
    """Pack every recipe found under ``runs`` into ``out``; writes ``out/MANIFEST.json``.
    An uncalibrated checkpoint is calibrated on ``data``, else on the dataset it was trained
    on (its config's ``data``, when that folder exists), unless ``calibrate_missing`` is off."""
    runs, out = Path(runs), Path(out)
    manifest: dict[str, Any] = {"packed_at": time.strftime("%Y-%m-%d %H:%M:%S"), "runs": str(runs),
                                "calibration_data": None if data is None else str(data),
                                "models": {}}
    dirs = {n: run_dir(runs, n, prefix) for n in (names or tuple(RECIPES))}
    found = [n for n, d in dirs.items() if d.is_dir() and _source(d)]
    if not found:
        raise DGMLError(f"{runs}: no run directory with a checkpoint among {list(names or RECIPES)}")
    with tempfile.TemporaryDirectory(prefix="inhand-pack-") as tmp:
        for name in found:
            src = _source(dirs[name])
            note = None
            ckpt = load_checkpoint(src)
            cal_data = data if data is not None else _train_data(ckpt) if calibrate_missing else None
            if "gate_covariance" not in ckpt and cal_data is not None:
                # the corruption-trained extension is fitted on clean plus corrupted inputs
                variants = corrupted_copies() if name in CALIBRATE_CORRUPTED else None
                rep = calibrate(src, cal_data, out=Path(tmp) / f"{name}.pt",
                                max_sequences=max_sequences, progress=progress, variants=variants)
                src, note = Path(rep["out"]), rep
            entry = pack_checkpoint(src, _dest(out, name), max_mb=max_mb)
            entry["source"] = str(dirs[name]) if note else entry["source"]
            if note is not None:
                entry["calibration"] = note["splits"]
            manifest["models"][name] = entry
    atomic_write_bytes(out / "MANIFEST.json", (json.dumps(manifest, indent=1) + "\n").encode())
    return manifest


def make(work: Path | str, *, out: Path | str = ROOT, data: Path | str | None = None,
         names: tuple[str, ...] = tuple(RECIPES), exact: bool = False, progress: bool = True,
         recipe_set: str = "motion", overrides: dict[str, Any] | None = None,
         finetune: bool = True) -> dict[str, Any]:
    """Simulate (unless ``data``), train every recipe into ``work/runs`` (then, for the shipped
    four, the fine-tuning stage), calibrate, pack. ``overrides`` replace recipe options of both
    stages (tests use a tiny preset and one epoch); ``--exact`` trains the shipped epochs of the
    second stage without its time bound (the first stage keeps its own)."""
    from eval.cli import main as cli

    work = Path(work)
    if data is None:
        data = work / "data" / "paper"
        if not (data / "manifest.json").exists():
            if cli(["simulate", "--preset", "paper", "--seed", "0", "--workers", "2",
                    "--out", str(data)]) != 0:
                raise DGMLError(f"{data}: simulation failed")
    shipped = _shipped_epochs(Path(out)) if exact else {}
    runs, prefix = work / "runs", SETS[recipe_set][0]
    staged = finetune and recipe_set == "motion"
    for name in names:
        if staged and name in FINETUNES:
            _ensure(runs, f"{FINETUNE_PREFIX}{name}", data, shipped, overrides, progress)
        else:
            _ensure(runs, f"{prefix}{name}", data, shipped, overrides, progress, recipe_set)
    prefix = f"{FINETUNE_PREFIX},{prefix}" if staged else prefix
    return pack(runs, out, data=data, names=names, progress=progress, prefix=prefix)


def _ensure(runs: Path, run: str, data: Path | str, shipped: dict[str, int],
            overrides: dict[str, Any] | None, progress: bool, recipe_set: str = "motion") -> None:
    """Train ``runs/RUN`` unless it has a checkpoint: a first-stage run (``m-NAME``, time-bound
    like the shipped ones) or a fine-tuning run (``ft-NAME``, after the runs it starts from)."""
    from dgml.train import TrainConfig

    out = runs / run
    if (out / "last.pt").exists():
        return
    if run.startswith(FINETUNE_PREFIX):
        name = run[len(FINETUNE_PREFIX):]
        for source, _ in FINETUNES[name]:
            _ensure(runs, source, data, shipped, overrides, progress)
        opts = finetune_recipe(name, runs)
        if name in shipped:  # epoch-bound already (the cosine spans its epochs): no time bound
            opts.update(max_minutes=None)
    else:
        name = run[len(SETS[recipe_set][0]):]
        opts = recipe(name, recipe_set)
        if name in shipped and name not in FINETUNES:
            opts.update(epochs=shipped[name], max_minutes=None)
    opts.update({k: v for k, v in (overrides or {}).items() if k != "init_from"})
    train(TrainConfig(data=str(data), out=str(out), **opts), progress=progress)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.pipelines.pretrained", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("pack", help="pack finished runs into half-precision shipped checkpoints")
    p.add_argument("--runs", type=Path, default=Path("runs"))
    p.add_argument("--out", type=Path, default=ROOT)
    p.add_argument("--data", type=Path, default=None,
                   help="calibrate uncalibrated runs on it (default: each run's training data)")
    p.add_argument("--no-calibrate", action="store_true", help="pack uncalibrated runs as they are")
    p.add_argument("--prefix", default=f"{FINETUNE_PREFIX},{SETS['motion'][0]}",
                   help="run directories: the first RUNS/PREFIXNAME of these comma-separated "
                   "prefixes, else RUNS/NAME; default ft-,m- (fine-tuned, else first stage)")
    p.add_argument("--names", default=",".join(RECIPES))
    p.add_argument("--max-sequences", type=int, default=None,
                   help="per calibration split (default all: ~75 s a run here; 32: ~25 s)")
    p.add_argument("--max-mb", type=float, default=5.0)
    m = sub.add_parser("make", help="simulate, train, calibrate and pack everything")
    m.add_argument("--work", type=Path, required=True)
    m.add_argument("--out", type=Path, default=ROOT)
    m.add_argument("--data", type=Path, default=None)
    m.add_argument("--names", default=",".join(RECIPES))
    m.add_argument("--exact", action="store_true", help="train the shipped runs' epoch counts")
    m.add_argument("--set", dest="recipe_set", default="motion", choices=sorted(SETS))
    m.add_argument("--no-finetune", action="store_true", help="stop after the first stage")
    args = ap.parse_args(argv)
    set_threads(1)
    names = tuple(n for n in args.names.split(",") if n)
    try:
        if args.cmd == "pack":
            res = pack(args.runs, args.out, data=args.data, names=names,
                       max_sequences=args.max_sequences, max_mb=args.max_mb,
                       calibrate_missing=not args.no_calibrate, prefix=args.prefix)
        else:
            res = make(args.work, out=args.out, data=args.data, names=names, exact=args.exact,
                       recipe_set=args.recipe_set, finetune=not args.no_finetune)
    except DGMLError as exc:
        print(f"python -m eval.pipelines.pretrained: error: {exc}")
        return 2
    for name, e in res["models"].items():
        print(f"{name}: {e['file']} {e['size_mb']} MB, {e['epochs']} epochs, calibrated "
              f"{e['calibrated']}, max output error {e['max_abs_output_error']:.2e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
