"""``inhand calibrate``: fit DGML's gate -> covariance map on a dataset's held-out split.

Streams every sequence of ``split`` through :class:`estimators.dgml.DGMLEstimator` (exactly
the run-time path, ``emit="partial"``), fits with :func:`dgml.calibrate.fit_rows`, reports
NEES / coverage on ``report_splits`` (the unknown objects by default: never fitted on) and
writes the calibrated copy with :func:`dgml.calibrate.save_calibrated`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np

from dgml.calibrate import collect, consistency, fit_rows, save_calibrated
from dgml.data import evenly_spaced
from dgml.errors import DGMLError
from eval.store import Dataset


def sequences(data: Path | str, split: str, max_sequences: int | None) -> list[Any]:
    """At most ``max_sequences`` sequences of ``split`` (evenly spaced, in order)."""
    ds = Dataset.open(data)
    names = ds.split(split)
    if not names:
        raise DGMLError(f"{data}: split {split!r} is empty or missing")
    return [ds.load(n) for n in evenly_spaced(names, max_sequences)]


def rows_for(checkpoint: Path, data: Path | str, split: str, max_sequences: int | None,
             progress: bool, variants: Callable[[Any], list[Any]] | None = None
             ) -> dict[str, np.ndarray]:
    """Calibration rows (:func:`dgml.calibrate.collect`) of ``checkpoint`` on ``split``;
    ``variants(seq)``: further versions of each sequence (e.g. corrupted copies) fitted beside it."""
    from tqdm import tqdm

    from estimators.dgml import DGMLEstimator

    est = DGMLEstimator.from_checkpoint(checkpoint, emit="partial")
    seqs = sequences(data, split, max_sequences)
    if variants is not None:  # e.g. corrupted copies: fit on clean plus failing inputs
        seqs = [v for seq in seqs for v in (seq, *variants(seq))]
    with tqdm(total=len(seqs), desc=f"calibrate {split}", disable=not progress) as bar:
        return collect(est, seqs, progress=bar.update)


def calibrate(run: Path | str, data: Path | str, *, split: str = "eval_known",
              report_splits: tuple[str, ...] = ("eval_unknown",), out: Path | str | None = None,
              max_sequences: int | None = None, kind: str = "auto", target: str = "coverage",
              progress: bool = True, variants: Callable[[Any], list[Any]] | None = None
              ) -> dict[str, Any]:
    """Fit the gate covariance model of ``run`` (a .pt or a run directory: best.pt, else
    last.pt, :func:`dgml.checkpoint.resolve_checkpoint` with ``calibrated=False``) on ``split``
    and write the calibrated checkpoint to ``out``; returns the report (``target``: see
    :func:`dgml.calibrate.fit_rows`; ``variants``: see :func:`rows_for`, fitting rows only: the
    report splits stay clean)."""
    from dgml.checkpoint import resolve_checkpoint

    if "unknown" in split:
        raise DGMLError(f"--split {split!r}: calibrate on known objects; the unknown objects are "
                        "the NEES test set")
    if target not in ("nees", "coverage"):
        raise DGMLError(f"--target {target!r}: expected nees or coverage")
    src = resolve_checkpoint(run, calibrated=False)
    rows = rows_for(src, data, split, max_sequences, progress, variants)
    model, before = fit_rows(rows, kind=kind, target=target)
    report: dict[str, Any] = {"checkpoint": str(src), "data": str(data), "split": split,
                              "kind": model.kind, "heldout_loglik": dict(model.heldout_loglik),
                              "target": target, "inflation": model.inflation,
                              "before_target": before,
                              "splits": {split: consistency(model, rows)}}
    for other in report_splits:
        try:
            other_rows = rows_for(src, data, other, max_sequences, progress)
        except DGMLError as exc:
            report["splits"][other] = {"skipped": str(exc)}
            continue
        report["splits"][other] = consistency(model, other_rows)
    report["out"] = str(save_calibrated(src, model, report, out))
    return report
