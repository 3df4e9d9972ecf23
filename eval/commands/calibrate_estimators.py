"""``inhand calibrate-estimators``: fit every estimator's covariance model into one calibration file.

Two passes, both the pipelines' own functions (nothing re-implemented here):

1. per-measurement models of the classical estimators on held-out residuals
   (:func:`eval.pipelines.calibrate_classical.calibrate_dataset`: fit on ``--fit-split``, NEES /
   95 % coverage measured on ``--test-split``, before and after);
2. the chained terms (``withhold_below``, ``chain``; with a checkpoint DGML's motion term and
   its chain term on top, :mod:`estimators.motion_term`) on whole grasps of known objects
   (:func:`eval.pipelines.calibrate_chain.fit_dataset`).

:class:`EstimatorPass` composes the two; ``inhand calibrate`` runs the same pass after fitting
DGML's gate law (its DGML chain term on the calibrated checkpoint). The file is what a sensor
section's ``covariance_calibration`` may name (a path), what ``inhand track``, ``slip``,
``eval`` and ``demo --calibration FILE`` load, and what the shipped
``estimators/calibration/sim.json`` is for the paper preset.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import typer

#: the translation floor in sensor pixels when ``--floor-px`` is not given: the simulator's
#: gel is rendered without sub-pixel blur, so sim.json's 0.01 px; anything else (a recording
#: with a pose topic) gets the one-pixel floor of the shipped gelsight.json
#: (estimators.calibration.default_for)
SIM_FLOOR_PX, REAL_FLOOR_PX = 0.01, 1.0


def _splits(text: str) -> tuple[str, ...]:
    return tuple(s.strip() for s in text.split(",") if s.strip())


def check_inputs(ds, *, fit_split: str | None, test_split: str | None, chain_splits: list[str],
                 learned_splits: list[str]) -> None:
    """Raise :class:`eval.errors.EvalError` (one line) for an unknown split, a chain fit on the
    unknown objects, or a split whose sequences carry no pose ground truth (``fit_split`` /
    ``test_split`` None: no per-measurement fit)."""
    from eval.errors import EvalError

    if any("unknown" in s for s in chain_splits + learned_splits):
        raise EvalError("--chain-splits / --learned-splits: fit the chain terms on known objects; "
                        "the unknown objects are the test set")
    if fit_split is not None and test_split == fit_split:
        raise EvalError(f"--test-split {test_split!r}: must differ from --fit-split (held-out NEES)")
    for split in dict.fromkeys([s for s in (fit_split, test_split) if s] + chain_splits + learned_splits):
        names = ds.split(split)  # DatasetError naming the manifest and the splits it has
        if not names:
            raise EvalError(f"{ds.root}: split {split!r} is empty")
        bare = [n for n in names if "ground_truth" not in ds.entry(n).get("arrays", {})]
        if bare:
            raise EvalError(f"{ds.root}: sequence {bare[0]!r} of split {split!r} has no ground_truth "
                            f"(calibrate-estimators needs pose ground truth: a simulated store from "
                            f"`inhand simulate`, or a recording with a pose topic)")


@dataclass(frozen=True)
class EstimatorPass:
    """The estimators' calibration pass: per-measurement models of the classical estimators
    (``classical``: fit on ``fit_split``, NEES / coverage on ``test_split``), then the chain
    terms (``chain``) of the classical ones on ``chain_splits`` and of DGML on
    ``learned_splits`` (with a checkpoint); ``sequences`` per split, evenly spaced."""

    fit_split: str = "train"
    test_split: str = "eval_unknown"
    chain_splits: tuple[str, ...] = ("train", "eval_known")
    learned_splits: tuple[str, ...] = ("eval_known",)
    sequences: int = 12
    floor_px: float | None = None
    classical: bool = True
    chain: bool = True

    def check(self, ds, *, learned: bool) -> None:
        """:func:`check_inputs` for what this pass reads (``learned``: a DGML checkpoint is given),
        at least 2 grasps per chain term, and sensor sections for the classical estimators."""
        from eval.errors import EvalError

        check_inputs(ds, fit_split=self.fit_split if self.classical else None,
                     test_split=self.test_split if self.classical else None,
                     chain_splits=list(self.chain_splits) if self.chain and self.classical else [],
                     learned_splits=list(self.learned_splits) if self.chain and learned else [])
        for group in ([self.chain_splits] if self.classical else []) + ([self.learned_splits] if learned else []):
            if self.chain and sum(min(self.sequences, len(ds.split(s))) for s in group) < 2:
                raise EvalError(f"--sequences {self.sequences}: the chain terms need at least 2 "
                                f"grasps per estimator (splits {', '.join(group)} of {ds.root})")
        if self.classical:
            for split in (self.fit_split, self.test_split):
                bare = [n for n in ds.split(split) if not ds.meta(n).get("sensor")]
                if bare:
                    raise EvalError(f"{ds.root}: sequence {bare[0]!r} of split {split!r} has no "
                                    f"sensor section (meta['sensor']): the classical estimators "
                                    f"cannot run on it (skip them: --no-classical)")

    def run(self, data: Path, *, checkpoint: Path | None) -> tuple[dict, dict]:
        """The models (estimator name -> :class:`estimators.calibration.CovarianceModel`) and the
        record (held-out consistency, floor, chain fit) on the dataset at ``data``."""
        from eval.pipelines.calibrate_chain import fit_dataset
        from eval.pipelines.calibrate_classical import calibrate_dataset
        from eval.store import Dataset

        ds = Dataset.open(data)
        self.check(ds, learned=checkpoint is not None)
        models, record = {}, {}
        if self.classical:
            sim = all(ds.meta(n).get("source") == "sim" for n in ds.split(self.fit_split))
            floor = self.floor_px if self.floor_px is not None else (SIM_FLOOR_PX if sim else REAL_FLOOR_PX)
            models, record = calibrate_dataset(data, fit_split=self.fit_split, test_split=self.test_split,
                                               sequences=self.sequences, floor_px=floor)
            record["floor_px"] = floor
        if self.chain:
            models, record["chain_fit"] = fit_dataset(
                ds, models, splits=list(self.chain_splits) if self.classical else [],
                sequences=self.sequences, checkpoint=checkpoint, learned_splits=list(self.learned_splits),
                motion=checkpoint is not None)
        return models, record


def write_calibration(out: Path, models: dict, record: dict, *, echo: Callable[[str], None]) -> None:
    """The calibration file (atomically) and one line per estimator (:func:`report_lines`)."""
    from common.atomic import atomic_write_text
    from estimators import calibration as cal

    if not models:
        from eval.errors import EvalError

        raise EvalError(f"{out}: nothing to write (no estimator was calibrated: give a DGML "
                        f"checkpoint or leave the classical pass on)")
    atomic_write_text(out, cal.models_to_json(models, **record))
    for line in report_lines(record):
        echo(line)
    echo(f"{out}: calibration of {', '.join(models)} (use: inhand track --calibration {out})")


def report_lines(record: dict) -> list[str]:
    """One line per estimator: held-out NEES / coverage before and after, and its chain fit."""
    chain, lines = record.get("chain_fit"), []
    for kind, r in record.get("consistency", {}).items():
        before, after = r["uncalibrated"], r["calibrated"]
        extra = ""
        if chain is not None and kind in chain["estimators"]:
            withhold = chain["estimators"][kind].get("withhold_below")
            extra = f"; chain term on {chain['estimators'][kind].get('chain_rows', 0)} rows" + (
                f", withheld below {withhold}" if withhold else "")
        lines.append(f"{kind} [{record['test_split']}, {r['test_steps']} steps]: NEES "
                     f"{before['nees']:.3g} -> {after['nees']:.3g} (3 = calibrated), 95% coverage "
                     f"{before['coverage95']:.3f} -> {after['coverage95']:.3f}{extra}")
    if chain is not None and "dgml" in chain["estimators"]:
        d = chain["estimators"]["dgml"]
        lines.append(f"dgml: chain term on {d.get('chain_rows', 0)} rows ({', '.join(chain['learned_splits'])}), "
                     f"for {d.get('checkpoint_name')} (sha256 {str(d.get('checkpoint_sha256'))[:12]})")
    return lines


def calibrate_estimators(
    data: Path = typer.Argument(..., help="dataset directory with pose ground truth (a simulated store)"),
    out: Path = typer.Option(..., help="calibration JSON to write (atomically)"),
    fit_split: str = typer.Option("train", help="split the per-measurement models are fitted on"),
    test_split: str = typer.Option("eval_unknown", help="held-out split NEES / coverage are measured on"),
    chain_splits: str = typer.Option("train,eval_known", help="comma list of known-object splits "
                                     "the chain terms are fitted on"),
    learned_splits: str = typer.Option("eval_known", help="DGML's chain-term splits (not its training split)"),
    sequences: int = typer.Option(12, min=1, help="at most this many sequences per split, evenly spaced"),
    checkpoint: str = typer.Option("shipped", help="DGML for its chain term: 'shipped' "
                                   "(dgml/pretrained/dgml.pt), 'none', or a checkpoint file / run directory"),
    floor_px: Optional[float] = typer.Option(None, min=0.0, help="translation floor in sensor pixels "
                                             "(default 0.01 on simulated stores, else 1)"),
    no_chain: bool = typer.Option(False, "--no-chain", help="per-measurement models only"),
) -> None:
    """Fit every estimator's covariance model on held-out residuals; write one calibration file.

    Per-measurement models of the classical estimators (NEES / 95 % coverage on --test-split
    before and after), then the chained terms on known objects (DGML's too with --checkpoint,
    recorded with that checkpoint's sha256: attached to it only). Use the file with
    `inhand track --calibration FILE` (also slip, eval, demo) or a sensor section's
    covariance_calibration: FILE. `inhand calibrate RUN --data DATA` runs the same pass for a
    trained DGML. Details: docs/estimators.md.

    Example: inhand calibrate-estimators DATA --out OUT/calibration.json
    """
    from eval.commands.slip import default_checkpoint

    plan = EstimatorPass(fit_split=fit_split, test_split=test_split, chain_splits=_splits(chain_splits),
                         learned_splits=_splits(learned_splits), sequences=sequences,
                         floor_px=floor_px, chain=not no_chain)
    models, record = plan.run(data, checkpoint=None if no_chain else default_checkpoint(checkpoint))
    write_calibration(out, models, record, echo=typer.echo)
