"""Evaluation commands: ``eval`` (every experiment on a dataset) and ``demo`` (the main job)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import typer

from eval.commands import options as opt

#: the demo's embedded default: the unknown objects, one rotation and one combined motion each
#: (small objects: rotation only), plus one long grasp; sized for 5 minutes on 2 CPU cores
DEMO_OBJECTS = ("tape_b", "can_b", "cup_b", "green_bottle")
DEMO_MOTIONS = {"rotation": 1, "combined": 1}
DEMO_LONG_OBJECT = "box_a"
DEMO_LONG_STEPS = 1500


def _set_threads(n: int) -> None:
    """torch threads for DGML inference (:func:`dgml.runtime.set_threads`)."""
    from dgml.runtime import set_threads

    set_threads(n)


def calibration_option():
    """``--calibration FILE``: as ``inhand track`` takes it, for every sensor section."""
    return typer.Option(None, "--calibration", help="calibration JSON (inhand calibrate, inhand "
                        "calibrate-estimators) for every sensor section (default: the shipped ones)")


def _calibration(calibration: Path | None) -> Path | None:
    """The file resolved, read once before any work (a bad one: one line naming it)."""
    from eval.commands.ros import check_calibration

    check_calibration(calibration)
    return None if calibration is None else calibration.resolve()


def _split_paths(values: list[Path]) -> list[Path]:
    """``--checkpoints a --checkpoints b`` and ``--checkpoints a,b`` both give [a, b]."""
    out = []
    for v in values:
        out += [Path(p) for p in str(v).split(",") if p]
    return out


def evaluate(
    data: Optional[Path] = opt.input_argument("dataset directory with eval_known / eval_unknown "
                                              "(or eval) splits"),
    checkpoints: list[Path] = opt.checkpoints_option(),
    out: Path = opt.out_option(),
    long_data: Optional[Path] = typer.Option(None, help="dataset of long grasps (simulate --preset long)"),
    max_sequences: Optional[int] = typer.Option(None, min=1, help="at most this many sequences per group"),
    max_long: Optional[int] = typer.Option(None, min=1, help="at most this many long grasps"),
    seed: int = typer.Option(0, help="seed of the corruptions"),
    scenario: list[str] = typer.Option([], help="extra tracking scenario NAME=SPEC, e.g. "
                                                "'drop=tactile:dropout(p=0.3)' (repeat)"),
    threads: int = opt.threads_option(),
    robustness: bool = typer.Option(False, "--robustness", help="also run the fault matrix "
                                    "(every setup under every sensor failure, unknown objects)"),
    robustness_scenarios: str = typer.Option("all", help="fault-matrix scenarios: all, or "
                                             "comma-separated names (see docs/robustness.md)"),
    calibration: Optional[Path] = calibration_option(),
    data_flag: Optional[Path] = opt.deprecated_input_flag(),
) -> None:
    """Paper Tables I/II, gate under noise, gate per object, learning curves, tracking comparison.

    Example: inhand eval DATA/paper --checkpoints dgml/pretrained/dgml.pt --out OUT
    """
    from dgml.checkpoint import resolve_checkpoint
    from eval.experiments.runner import EvalConfig, run_evaluation

    from eval.corruptions import parse
    from eval.errors import EvalError

    calibration = _calibration(calibration)
    ckpts = tuple(resolve_checkpoint(p) for p in _split_paths(checkpoints))
    if ckpts:
        _set_threads(threads)
    scenarios = {}
    for item in scenario:
        name, sep, spec = item.partition("=")
        if not sep or not name.strip():
            raise EvalError(f"--scenario {item!r}: expected NAME=SPEC, e.g. drop=tactile:dropout(p=0.3)")
        try:
            parse(spec)  # fail before any work on a bad spec
        except EvalError as exc:
            raise EvalError(f"--scenario {name.strip()!r}: {exc}") from None
        scenarios[name.strip()] = spec
    from common.atomic import staged_dir
    from eval.store import Dataset, atomic_write_text

    Dataset.open(data)  # a missing dataset is refused before anything is written
    inputs = (data, *ckpts, *([long_data] if long_data else []), *([calibration] if calibration else []))
    with staged_dir(out, markers=("config.json", "metrics.json"), inputs=inputs) as tmp:  # swapped whole
        cfg = EvalConfig(data=data, out=tmp, checkpoints=ckpts, long_data=long_data, scenarios=scenarios,
                         max_sequences=max_sequences, max_long=max_long, seed=seed, calibration=calibration,
                         robustness=_robustness(robustness_scenarios) if robustness else ())
        run_evaluation(cfg, echo=typer.echo)
        atomic_write_text(tmp / "config.json", cfg.model_copy(update={"out": out}).model_dump_json(indent=1))
    typer.echo(f"{out}: metrics.json, details.json, report.md, figures/")


def _robustness(names: str) -> tuple[str, ...]:
    """``all`` or comma-separated fault-matrix scenario names, checked before any work."""
    from eval.errors import EvalError
    from eval.experiments.robustness import SCENARIOS

    picked = tuple(SCENARIOS) if names.strip() == "all" else \
        tuple(n.strip() for n in names.split(",") if n.strip())
    bad = [n for n in picked if n not in SCENARIOS]
    if bad or not picked:
        raise EvalError(f"--robustness-scenarios {names!r}: unknown {bad}; expected 'all' or "
                        f"names from {list(SCENARIOS)}")
    return picked


def shipped_checkpoints() -> list[Path]:
    """The shipped checkpoints of the paper's four variants (``dgml.pretrained.path``; the
    extensions in ``dgml/pretrained/extensions/`` are not part of the demo)."""
    from dgml.errors import DGMLError

    try:
        from dgml import pretrained
    except ImportError:
        return []
    out = []
    for variant in getattr(pretrained, "VARIANTS", ()):
        try:
            out.append(Path(pretrained.path(variant)))
        except DGMLError:  # a variant not shipped in this build is simply absent
            continue
    return out


def simulate_demo(out: Path, *, seed: int, long_steps: int = DEMO_LONG_STEPS) -> tuple[Path, Path]:
    """The demo's held-out set (unknown objects, one motion per kind) and one long grasp."""
    from tqdm import tqdm

    from eval.sim.config import MotionConfig, preset

    short, long_ = out / "data" / "heldout", out / "data" / "long"
    base = preset("paper")
    cfg = base.model_copy(update={"preset": "demo", "objects": list(DEMO_OBJECTS), "motion": MotionConfig(
        counts=dict(DEMO_MOTIONS), train_counts={})})
    lcfg = preset("long")
    lcfg = lcfg.model_copy(update={"preset": "demo-long", "objects": [DEMO_LONG_OBJECT],
                                   "motion": lcfg.motion.model_copy(update={"steps": long_steps})})
    from eval.commands.sim import generate_staged

    for c, path, what in ((cfg, short, "held-out"), (lcfg, long_, "long grasp")):
        if not (path / "manifest.json").exists():
            with tqdm(desc=f"simulate {what}", unit="seq") as bar:
                generate_staged(c, path, seed=seed, progress=bar.update)
    return short, long_


def demo(
    out: Path = opt.out_option(default=Path("inhand-demo")),
    seed: int = typer.Option(0, help="seed of the simulation and the corruptions"),
    checkpoints: list[Path] = opt.checkpoints_option("checkpoints instead of the shipped ones (repeat, "
                                                     "or comma-separate)"),
    long_steps: int = typer.Option(DEMO_LONG_STEPS, min=20, help="steps of the long grasp"),
    max_sequences: Optional[int] = typer.Option(None, min=1, help="at most this many held-out sequences"),
    threads: int = opt.threads_option(),
    robustness: bool = typer.Option(True, help="the small fault matrix (normal, camera / "
                                    "tactile noise, camera blackout mid-grasp, one drifting input)"),
    calibration: Optional[Path] = calibration_option(),
) -> None:
    """The main job: simulate held-out data, load the shipped checkpoints, compare, report.

    Example: inhand demo --out inhand-demo
    """
    from dgml.checkpoint import resolve_checkpoint
    from eval.experiments.runner import EvalConfig, run_evaluation

    t0 = time.perf_counter()
    calibration = _calibration(calibration)
    ckpts = [resolve_checkpoint(p) for p in _split_paths(checkpoints)] or shipped_checkpoints()
    notes = [] if ckpts else ["no shipped DGML checkpoints found (dgml/pretrained/*.pt): DGML rows are missing"]
    if ckpts:
        _set_threads(threads)
    short, long_ = simulate_demo(out, seed=seed, long_steps=long_steps)
    from eval.experiments.robustness import DEMO_SCENARIOS

    cfg = EvalConfig(data=short, out=out, checkpoints=tuple(ckpts), long_data=long_, seed=seed,
                     max_sequences=max_sequences, robustness=DEMO_SCENARIOS if robustness else (),
                     calibration=calibration)
    run_evaluation(cfg, notes=notes, echo=typer.echo)
    typer.echo(f"{out}/report.md written in {time.perf_counter() - t0:.0f} s")
