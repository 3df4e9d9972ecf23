"""``inhand train``: train a DGML variant (torch is imported inside the command)."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import List, Optional

import typer

from eval.commands import options as opt



def train(
    data: Optional[Path] = opt.input_argument("Dataset directory (manifest splits train / eval)."),
    preset: opt.NetPreset = typer.Option(opt.NetPreset.half, help="Network preset (dgml/presets.py)."),
    variant: opt.Variant = typer.Option(opt.Variant.dgml, help="image | tactile (one modality), nogate "
                               "(both, no gate) | dgml (both, gated)."),
    out: Path = typer.Option(..., "--out", help="Run directory (config, metrics, curves, checkpoints)."),
    mode: opt.TrainMode = typer.Option(opt.TrainMode.windowed, help="paper (state carried, TBPTT) | windowed (reset every W)."),
    window: int = typer.Option(20, help="W: state reset (windowed) or TBPTT length (paper), steps."),
    seq_len: int = typer.Option(150, help="paper mode: steps per training sequence from grasp start."),
    epochs: int = typer.Option(10, help="Epochs (upper bound; --max-minutes may end the run earlier)."),
    windows_per_epoch: int = typer.Option(256, help="Windows (sequences in paper mode) per epoch."),
    batch_size: int = typer.Option(8, help="Windows per batch."),
    lr: float = typer.Option(1e-3, help="Adam learning rate (first epoch's under --lr-schedule cosine)."),
    lr_schedule: opt.LrSchedule = typer.Option(opt.LrSchedule.constant, help="constant | cosine (lr -> "
                                      "--lr-min over --epochs)."),
    lr_min: float = typer.Option(1e-5, help="cosine: learning rate of the last epoch."),
    init_from: Optional[List[Path]] = typer.Option(None, "--init-from", help="Checkpoint whose tensors "
                                          "of equal name and shape initialise the model "
                                          "(repeatable; later ones win)."),
    seed: int = typer.Option(0, help="Seed of every RNG (reproducible on CPU)."),
    device: opt.Device = typer.Option(opt.Device.auto, help="auto (cuda when torch sees one) | cpu | cuda."),
    resume: bool = typer.Option(False, "--resume", help="Continue from RUN/last.pt."),
    modality_dropout: float = typer.Option(0.0, help="P of replacing a window's modality by noise."),
    corrupt_augment: float = typer.Option(0.0, help="P of corrupting a window's camera or tactile "
                                 "(noise, blackout, blur, freeze, occlusion; an extension)."),
    corrupt_holdout: str = typer.Option("uniform_noise", help="Corruption families left out of "
                               "training (comma-separated), for testing."),
    gate_supervision: float = typer.Option(0.0, help="Weight of the gate target (alpha -> 0 for a "
                                  "corrupted image, -> 1 for a corrupted tactile)."),
    gate_norm: bool = typer.Option(False, "--gate-norm", help="LayerNorm the gate's input features."),
    bf16: bool = typer.Option(False, "--bf16", help="bfloat16 autocast (fast on AVX512-BF16/AMX CPUs)."),
    channels_last: bool = typer.Option(False, "--channels-last", help="channels_last CNN memory format."),
    max_minutes: Optional[float] = typer.Option(None, help="Stop training after this many minutes."),
    # 2, not opt.THREADS (1) of the inference commands: training is one process using the
    # cores, and the throughputs recorded in dgml/presets.py (MEASURED_FPS) and the committed
    # training results were measured with 2 threads; a new default would change them
    threads: int = typer.Option(2, min=1, help="torch CPU threads (2, unlike the inference commands' 1: "
                       "the recorded training throughputs and results used 2)."),
    val_split: str = typer.Option("auto", help="Validation split, picks best.pt (auto: eval_known if "
                         "the manifest has it, else eval; unknown objects stay held out)."),
    val_max_sequences: int = typer.Option(16, help="Validate on at most this many sequences."),
    no_progress: bool = typer.Option(False, "--no-progress", help="Hide the progress bars."),
    data_flag: Optional[Path] = opt.deprecated_input_flag(),
) -> None:
    """Train DGML (or a comparison variant) with Huber loss and Adam; validate every epoch.

    Example: inhand train DATA/small --preset tiny --variant dgml --out RUN --epochs 2
    """
    from pydantic import ValidationError

    from dgml.errors import DGMLError
    from dgml.train import TrainConfig
    from eval.bounds import check_training_sizes
    from eval.pipelines.train_data import train as run_training

    options = {k: v.value if isinstance(v, Enum) else v for k, v in locals().items()}
    fields = {k: options[k] for k in TrainConfig.model_fields if k in options}
    fields.update(data=str(data), out=str(out),
                  init_from=tuple(str(p) for p in (init_from or ())))
    try:
        cfg = TrainConfig(**fields)
    except ValidationError as exc:
        err = exc.errors()[0]
        name = "-".join(map(str, err["loc"])).replace("_", "-")
        raise DGMLError(f"--{name}: {err['msg']}") from None
    check_training_sizes(batch_size=cfg.batch_size, window=cfg.window, seq_len=cfg.seq_len,
                         mode=cfg.mode)  # before any data is loaded
    metrics = run_training(cfg, resume=resume, progress=not no_progress)
    if "best" not in metrics:  # a non-zero rank of a torchrun job: rank 0 reports
        return
    best = metrics["best"]
    typer.echo(f"{out}: {metrics['epochs_completed']} epoch(s), best epoch "
               f"{metrics['best_epoch']}: val loss {best['val_loss']:.4f}, trans "
               f"{best['val_acc_trans_mm']:.3f} mm, rot {best['val_acc_rot_deg']:.3f} deg, "
               f"alpha {best['val_alpha']:.3f}; {metrics['train_frames_per_s']:.0f} frames/s")


def calibrate(
    run: Path = typer.Argument(..., help="Run directory (best.pt, else last.pt) or a .pt file."),
    data: Path = typer.Option(..., "--data", help="Dataset directory with the held-out split."),
    split: str = typer.Option("eval_known", help="Fitting split (known objects; never eval_unknown)."),
    report: str = typer.Option("eval_unknown", help="Comma-separated splits to report NEES on."),
    out: Optional[Path] = typer.Option(None, help="Calibrated checkpoint (default RUN/calibrated.pt)."),
    max_sequences: Optional[int] = typer.Option(None, help="Use at most this many sequences per split."),
    kind: opt.CalibrationKind = typer.Option(opt.CalibrationKind.auto, help="auto (best held-out fit) | "
                                    "logit_quadratic | binned | constant."),
    target: opt.CalibrationTarget = typer.Option(opt.CalibrationTarget.coverage, help="coverage (95% of "
                                        "rows in their 95% ellipse) | nees (mean 3)."),
    calibration_out: Optional[Path] = typer.Option(None, help="Calibration file of every estimator "
                                          "(default: calibration.json beside the checkpoint)."),
    no_classical: bool = typer.Option(False, "--no-classical", help="Calibration file with DGML's chain "
                             "term only (skip the classical estimators' fit)."),
    sequences: int = typer.Option(12, min=1, help="Estimators' pass: at most this many sequences per split."),
    threads: int = opt.threads_option(),
    no_progress: bool = typer.Option(False, "--no-progress", help="Hide the progress bars."),
) -> None:
    """Fit DGML's gate -> covariance model and every estimator's calibration; write both.

    Writes the calibrated checkpoint (RUN/calibrated.pt) and one calibration file
    (RUN/calibration.json): the classical estimators' per-measurement models and chain terms
    (as calibrate-estimators fits them: fit on train, NEES on eval_unknown) and DGML's chain
    term fitted on the calibrated checkpoint (recorded with its sha256). Use both with
    `inhand track DATA --checkpoint RUN --calibration RUN/calibration.json` (also slip, eval, demo).

    Example: inhand calibrate RUN --data DATA/paper
    """
    import json

    from common.atomic import atomic_write_text
    from dgml.runtime import set_threads
    from eval.commands.calibrate_estimators import EstimatorPass, write_calibration
    from eval.pipelines.calibrate import calibrate as run_calibration
    from eval.store import Dataset

    set_threads(threads)
    plan = EstimatorPass(learned_splits=(split,), sequences=sequences, classical=not no_classical)
    plan.check(Dataset.open(data), learned=True)  # before the gate fit: nothing half-done
    splits = tuple(s for s in report.split(",") if s)
    rep = run_calibration(run, data, split=split, report_splits=splits, out=out,
                          max_sequences=max_sequences, kind=kind.value, target=target.value,
                          progress=not no_progress)
    dest = Path(rep["out"])
    atomic_write_text(dest.with_suffix(".json"), json.dumps(rep, indent=1) + "\n")
    _echo_gate_report(rep, split)
    typer.echo(f"{dest}: gate covariance model ({rep['kind']}) fitted on {split}")
    models, record = plan.run(data, checkpoint=dest)
    write_calibration(calibration_out or dest.with_name("calibration.json"), models,
                      {**record, "calibrated_checkpoint": str(dest)}, echo=typer.echo)


def _echo_gate_report(rep: dict, split: str) -> None:
    raw = rep["before_target"]["all"]
    typer.echo(f"{split} [fit, before --target]: mean NEES {raw['mean_nees']:.2f}, 95% coverage "
               f"{raw['coverage95']:.3f}; total inflation after it {rep['inflation']:.3g}")
    for name, stats in rep["splits"].items():
        for rows, s in stats.items():
            if isinstance(s, dict):
                typer.echo(f"dgml {name} [{rows}]: {s['rows']} rows, mean NEES {s['mean_nees']:.2f} "
                           f"(3 = calibrated), 95% coverage {s['coverage95']:.3f}")
            else:
                typer.echo(f"dgml {name}: {s}")


def export_onnx(
    run: Path = typer.Argument(..., help="Run directory (calibrated.pt, else best.pt, else "
                               "last.pt) or a .pt file."),
    out: Optional[Path] = typer.Option(None, help="ONNX file (default: beside the checkpoint, "
                                       "STEM-step.onnx; with --int8-data STEM-step-int8.onnx)."),
    check: bool = typer.Option(True, help="Check parity with torch when onnxruntime is installed."),
    int8_data: Optional[Path] = typer.Option(None, help="Dataset whose grasps calibrate an int8 "
                                             "graph (an extension; inhand track --dgml-graph FILE)."),
    int8_split: str = typer.Option("train", help="Split of --int8-data to calibrate on."),
    int8_sequences: int = typer.Option(15, min=1, help="Grasps (spread over the split) to calibrate on."),
) -> None:
    """Export the streaming step (CNNs + gate + one LSTM step, explicit state) to ONNX.

    With --int8-data the graph is quantised to int8 (every convolution but each CNN's first,
    and the LSTM), its ranges calibrated on the estimator's own inputs over grasps of that
    dataset; stream it with inhand track --dgml-graph FILE (or DGMLEstimator(onnx_graph=FILE)).

    Example: inhand export-onnx RUN --out RUN/step.onnx
    """
    from dgml.checkpoint import resolve_checkpoint
    from dgml.onnx_export import export_step, parity

    src = resolve_checkpoint(run)
    if int8_data is not None:
        from eval.pipelines.quantize_dgml import export_int8

        dest, steps = export_int8(src, int8_data, out or src.with_name(src.stem + "-step-int8.onnx"),
                                  split=int8_split, sequences=int8_sequences)
        typer.echo(f"{dest}: int8 ONNX streaming step of {src}, calibrated on {steps} steps of "
                   f"{int8_data} ({int8_split})")
        return
    dest = out or src.with_name(src.stem + "-step.onnx")
    export_step(src, dest)
    typer.echo(f"{dest}: ONNX streaming step of {src}")
    if check:
        try:
            err = parity(src, dest)
        except ImportError:
            typer.echo("parity check skipped (onnxruntime not installed)")
            return
        typer.echo(f"parity vs torch: max abs difference {err:.2e}")
