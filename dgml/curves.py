"""Learning curves of a run: ``curves.csv`` and ``curves.png`` (loss per epoch, mean alpha and
beta, like the paper's learning-curve figure). Matplotlib with the Agg backend."""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any, Sequence

COLUMNS = ("epoch", "lr", "train_loss", "val_loss", "val_acc_trans_mm", "val_acc_rot_deg",
           "train_alpha", "train_beta", "val_alpha", "val_beta", "frames", "seconds",
           "val_zero_loss", "val_zero_acc_trans_mm", "val_zero_acc_rot_deg")


def write_curves(run_dir: Path, history: Sequence[dict[str, Any]]) -> None:
    """(Re)write ``curves.csv`` and ``curves.png`` in ``run_dir`` from the epoch history."""
    from dgml.checkpoint import atomic_write_bytes

    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=COLUMNS, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(history)
    atomic_write_bytes(run_dir / "curves.csv", buf.getvalue().encode())
    _plot(run_dir / "curves.png", history)


def _plot(path: Path, history: Sequence[dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, (ax_l, ax_g) = plt.subplots(1, 2, figsize=(9, 3.5))
    ax_l.plot(ep, [h["train_loss"] for h in history], "o-", label="train")
    ax_l.plot(ep, [h["val_loss"] for h in history], "s--", label="validation")
    if "val_zero_loss" in history[-1]:
        ax_l.axhline(history[-1]["val_zero_loss"], color="gray", ls=":", label="zero motion")
    ax_l.set(xlabel="epoch", ylabel="Huber loss (normalised)", yscale="log", title="loss")
    ax_l.legend()
    ax_g.plot(ep, [h["train_alpha"] for h in history], "o-", label="alpha (image)")
    ax_g.plot(ep, [h["train_beta"] for h in history], "o-", label="beta (tactile)")
    ax_g.set(xlabel="epoch", ylabel="mean gate value (training)", ylim=(-0.05, 1.05),
             title="gate values")
    ax_g.legend()
    fig.tight_layout()
    buf = io.BytesIO()  # rendered in memory, written by the one atomic writer
    fig.savefig(buf, dpi=100, format="png")
    plt.close(fig)
    from dgml.checkpoint import atomic_write_bytes

    atomic_write_bytes(path, buf.getvalue())
