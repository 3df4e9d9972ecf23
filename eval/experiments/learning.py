"""Learning curves per variant, read from the training runs' ``curves.csv`` (written by
:func:`dgml.curves.write_curves`: epoch, train/val loss, val accuracies, gate means, ...)."""

from __future__ import annotations

import csv
from pathlib import Path

from eval.errors import EvalError

def read_curves(run: Path | str) -> dict[str, list[float]] | None:
    """Columns of ``curves.csv`` in the run directory (of a checkpoint file's folder), as floats;
    None when the run has no curves file. Empty cells become NaN."""
    run = Path(run)
    path = (run if run.is_dir() else run.parent) / "curves.csv"
    if not path.is_file():
        return None
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return None
    cols: dict[str, list[float]] = {k: [] for k in rows[0]}
    for i, row in enumerate(rows, start=2):
        for k in cols:
            try:
                cols[k].append(float(row[k]) if row.get(k) not in (None, "") else float("nan"))
            except ValueError:
                raise EvalError(f"{path}: line {i}, column {k!r}: {row[k]!r} is not a number") from None
    return cols


def curves_summary(curves: dict[str, list[float]]) -> dict[str, float]:
    """Last epoch's numbers (for metrics.json): epochs, final train/val loss and val accuracies."""
    out = {"epochs": len(next(iter(curves.values())))}
    for k in ("train_loss", "val_loss", "val_acc_trans_mm", "val_acc_rot_deg", "seconds"):
        if k in curves and curves[k]:
            out[k] = curves[k][-1]
    return out
