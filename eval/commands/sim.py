"""Simulator commands: ``simulate`` and ``sim-preview``."""

from __future__ import annotations

import time
from pathlib import Path

import typer

from eval.commands import options as opt


def _check_gel(gel: opt.Gel, renderer: opt.Renderer) -> None:
    # an impossible combination is a usage error (exit 2), as click's own choice checks are
    if gel != opt.Gel.default and renderer != opt.Renderer.shader:
        raise typer.BadParameter(f"{gel.value}: gel profiles are for --tactile-renderer shader only",
                                 param_hint="--gel")


def _check_channels(channels: int) -> None:
    if channels not in (1, 3):
        raise typer.BadParameter(f"{channels}: expected 1 or 3", param_hint="--tactile-channels")


def generate_staged(cfg, out: Path, **kwargs):
    """``eval.sim.generate.generate`` into a temporary sibling of ``out``, swapped in whole when
    every sequence is written: a killed run leaves no dataset (and no 0-sequence manifest) at
    ``out``, only a ``.tmp-*`` folder that the next run removes. ``out`` must not hold a
    dataset with sequences nor anything else."""
    from common.atomic import clean_stale, staged_dir
    from eval.sim.catalog import SimError
    from eval.sim.generate import generate
    from eval.store import MANIFEST, Dataset

    out = Path(out)
    clean_stale(out)
    if (out / MANIFEST).is_file() and Dataset.open(out).names:
        raise SimError(f"{out}: a dataset already exists here (manifest.json)")
    with staged_dir(out, markers=(MANIFEST,)) as tmp:
        generate(cfg, tmp, **kwargs)
    return Dataset.open(out)


def simulate(
    preset: opt.Preset = typer.Option(opt.Preset.small, help="paper (15 objects, paper's split), small, or long"),
    seed: int = typer.Option(0, help="seed; the same seed gives byte-identical arrays"),
    out: Path = opt.out_option("output dataset directory (must not hold a dataset)"),
    tactile_renderer: opt.Renderer = typer.Option(opt.Renderer.shader, help="shader or taxim"),
    workers: int = typer.Option(1, min=1, help="worker processes"),
    objects_file: list[Path] = typer.Option([], "--object-spec", "--objects",
                                            help="extra object spec YAML file (repeat); catalog "
                                            "names are --object, in sim-preview"),
    tactile_channels: int = typer.Option(1, help="1 or 3 tactile channels"),
    markers: bool = typer.Option(False, help="print markers on the gel"),
    shader_lights: opt.Lights = typer.Option(opt.Lights.default, help="shader lighting: default, or "
                                             "gelsight (fitted on a real sensor's ball presses)"),
    gel: opt.Gel = typer.Option(opt.Gel.default, help="shader gel profile: default, or real (fitted on real "
                            "GelSight frames; docs/sim_realism.md)"),
) -> None:
    """Simulate a visuo-tactile grasp dataset (camera + GelSight, ground truth, splits).

    Example: inhand simulate --preset small --seed 0 --out DATA/small
    """
    from tqdm import tqdm

    from eval.sim.catalog import load_catalog
    from eval.sim.config import preset as make_preset
    from eval.sim.generate import plan

    _check_channels(tactile_channels)  # usage first (exit 2), then what the machine lacks (exit 1)
    _check_gel(gel, tactile_renderer)
    preset, tactile_renderer, shader_lights, gel = (
        preset.value, tactile_renderer.value, shader_lights.value, gel.value)
    if tactile_renderer == "taxim":  # before anything is written
        from eval.sim.taxim_backend import require_taxim

        require_taxim()
    cfg = make_preset(preset, renderer=tactile_renderer, channels=tactile_channels, markers=markers,
                      shader_lights=shader_lights, **({} if gel == "default" else {"gel": gel}))
    cfg = cfg.model_copy(update={"extra_objects": [str(p) for p in objects_file]})
    total = len(plan(cfg, load_catalog(cfg.extra_objects)))
    t0 = time.perf_counter()
    with tqdm(total=total, desc=f"simulate {preset}", unit="seq") as bar:
        ds = generate_staged(cfg, out, seed=seed, workers=workers, progress=bar.update)
    steps = sum(ds.length(n) for n in ds.names)
    sizes = {k: len(v) for k, v in ds.manifest["splits"].items()}
    typer.echo(f"{out}: {len(ds)} sequences, {steps} steps, splits {sizes}, "
               f"{time.perf_counter() - t0:.1f} s")


def sim_preview(
    out: Path = opt.out_option("PNG to write", default=Path("sim_preview.png")),
    dataset: Path = typer.Option(None, help="read a sequence from this dataset instead of simulating"),
    sequence: str = typer.Option(None, help="sequence name in --dataset (default: the first)"),
    object_names: list[str] = typer.Option(["tape_a", "box_a"], "--object",
                                           help="catalog object(s) to simulate, one strip each"),
    motion: opt.Motion = typer.Option(opt.Motion.combined, help="translation, rotation, combined or long"),
    seed: int = typer.Option(0, help="seed of the simulated sequence"),
    frames: int = typer.Option(6, min=1, max=20, help="frames in the strip"),
    tactile_renderer: opt.Renderer = typer.Option(opt.Renderer.shader, help="shader or taxim"),
    tactile_channels: int = typer.Option(1, help="1 or 3 tactile channels"),
    markers: bool = typer.Option(False, help="print markers on the gel"),
    shader_lights: opt.Lights = typer.Option(opt.Lights.default, help="shader lighting: default or gelsight"),
) -> None:
    """Write a PNG strip of camera and tactile frames with their ground truth.

    Example: inhand sim-preview --object tape_a --object box_a --out preview.png
    """
    import numpy as np

    from eval.sim.catalog import SimError, load_catalog
    from eval.sim.config import preset
    from eval.sim.preview import preview_png

    if dataset is not None:
        from eval.store import Dataset

        ds = Dataset.open(dataset)
        seqs = [ds.load(sequence or ds.names[0])]
    else:
        from eval.sim.scene import simulate_sequence

        catalog = load_catalog()
        missing = [n for n in object_names if n not in catalog]
        if missing:
            raise SimError(f"--object {missing[0]!r}: not in the catalog (has {sorted(catalog)})")
        _check_channels(tactile_channels)
        cfg = preset("long" if motion == opt.Motion.long else "paper", renderer=tactile_renderer.value,
                     channels=tactile_channels, markers=markers, shader_lights=shader_lights.value)
        seqs = [simulate_sequence(spec=catalog[name], kind=motion.value, index=0,
                                  seed=np.random.SeedSequence(seed), cfg=cfg) for name in object_names]
    path = preview_png(seqs, out, frames=frames)
    typer.echo(f"{path}: {', '.join(s.name for s in seqs)}")
