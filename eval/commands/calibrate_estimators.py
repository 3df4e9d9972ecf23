"""``inhand calibrate-estimators``: fit every estimator's covariance model into one calibration file.

Two passes, both the pipelines' own functions (nothing re-implemented here):

1. per-measurement models of the classical estimators on held-out residuals
   (:func:`eval.pipelines.calibrate_classical.calibrate_dataset`: fit on ``--fit-split``, NEES /
   95 % coverage measured on ``--test-split``, before and after);
2. the chained terms (``withhold_below``, ``chain``; DGML's chain term with a checkpoint) on
   whole grasps of known objects (:func:`eval.pipelines.calibrate_chain.fit_dataset`).

The file is what a sensor section's ``covariance_calibration`` may name (a path), what
``inhand track --calibration FILE`` and ``inhand slip --calibration FILE`` load, and what the
shipped ``estimators/calibration/sim.json`` is for the paper preset.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

#: the translation floor in sensor pixels when ``--floor-px`` is not given: the simulator's
#: gel is rendered without sub-pixel blur, so sim.json's 0.01 px; anything else (a recording
#: with a pose topic) gets the one-pixel floor of the shipped gelsight.json
#: (estimators.calibration.default_for)
SIM_FLOOR_PX, REAL_FLOOR_PX = 0.01, 1.0


def _splits(text: str) -> list[str]:
    return [s.strip() for s in text.split(",") if s.strip()]


def check_inputs(ds, *, fit_split: str, test_split: str, chain_splits: list[str],
                 learned_splits: list[str]) -> None:
    """Raise :class:`eval.errors.EvalError` (one line) for an unknown split, a chain fit on the
    unknown objects, or a split whose sequences carry no pose ground truth."""
    from eval.errors import EvalError

    if any("unknown" in s for s in chain_splits + learned_splits):
        raise EvalError("--chain-splits / --learned-splits: fit the chain terms on known objects; "
                        "the unknown objects are the test set")
    if test_split == fit_split:
        raise EvalError(f"--test-split {test_split!r}: must differ from --fit-split (held-out NEES)")
    for split in dict.fromkeys([fit_split, test_split, *chain_splits, *learned_splits]):
        names = ds.split(split)  # DatasetError naming the manifest and the splits it has
        if not names:
            raise EvalError(f"{ds.root}: split {split!r} is empty")
        bare = [n for n in names if "ground_truth" not in ds.entry(n).get("arrays", {})]
        if bare:
            raise EvalError(f"{ds.root}: sequence {bare[0]!r} of split {split!r} has no ground_truth "
                            f"(calibrate-estimators needs pose ground truth: a simulated store from "
                            f"`inhand simulate`, or a recording with a pose topic)")


def _report(record: dict, chain: dict | None) -> list[str]:
    """One line per estimator: held-out NEES / coverage before and after, and its chain fit."""
    lines = []
    for kind, r in record["consistency"].items():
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
        lines.append(f"dgml: chain term on {chain['estimators']['dgml'].get('chain_rows', 0)} rows "
                     f"({', '.join(chain['learned_splits'])})")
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
    before and after), then the chained terms on known objects (DGML's too with --checkpoint).
    Use the file with `inhand track --calibration FILE` or a sensor section's
    covariance_calibration: FILE. Details: docs/estimators.md.

    Example: inhand calibrate-estimators DATA --out OUT/calibration.json
    """
    from common.atomic import atomic_write_text
    from estimators import calibration as cal
    from eval.commands.slip import default_checkpoint
    from eval.pipelines.calibrate_chain import fit_dataset
    from eval.pipelines.calibrate_classical import calibrate_dataset
    from eval.store import Dataset

    ds = Dataset.open(data)
    chain_list, learned_list = _splits(chain_splits), _splits(learned_splits)
    check_inputs(ds, fit_split=fit_split, test_split=test_split,
                 chain_splits=[] if no_chain else chain_list, learned_splits=[] if no_chain else learned_list)
    ckpt = None if no_chain else default_checkpoint(checkpoint)
    sim = all(ds.meta(n).get("source") == "sim" for n in ds.split(fit_split))
    floor = floor_px if floor_px is not None else (SIM_FLOOR_PX if sim else REAL_FLOOR_PX)
    models, record = calibrate_dataset(data, fit_split=fit_split, test_split=test_split,
                                       sequences=sequences, floor_px=floor)
    record["floor_px"] = floor
    chain = None
    if not no_chain:
        models, chain = fit_dataset(ds, models, splits=chain_list, sequences=sequences,
                                    checkpoint=ckpt, learned_splits=learned_list)
        record["chain_fit"] = chain
    atomic_write_text(out, cal.models_to_json(models, **record))
    for line in _report(record, chain):
        typer.echo(line)
    typer.echo(f"{out}: calibration of {', '.join(models)} (use: inhand track --calibration {out})")
