"""A PNG strip of camera and tactile frames with their ground truth (``inhand sim-preview``)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from eval.sequence import Sequence


def preview_png(seq: Sequence, out: Path | str, *, frames: int = 6) -> Path:
    """Write ``frames`` evenly spaced steps of ``seq`` (camera above tactile, ground truth in
    the titles, mm and degrees) to ``out`` through a temporary file and a rename."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.linspace(0, seq.length - 1, frames).round().astype(int)
    fig, axes = plt.subplots(2, frames, figsize=(2.0 * frames, 4.6), squeeze=False)
    for col, i in enumerate(steps):
        dx, dy, dth = seq.ground_truth[i] if seq.ground_truth is not None else (np.nan,) * 3
        axes[0, col].imshow(seq.camera[i], cmap="gray", vmin=0, vmax=255)
        axes[0, col].set_title(f"t={i}\n({dx:.1f}, {dy:.1f}) mm {np.rad2deg(dth):.1f}°", fontsize=8)
        tac = seq.tactile[i]
        axes[1, col].imshow(tac, cmap=None if tac.ndim == 3 else "gray", vmin=0, vmax=255)
        for ax in axes[:, col]:
            ax.set_xticks([])
            ax.set_yticks([])
    axes[0, 0].set_ylabel("camera")
    axes[1, 0].set_ylabel("tactile")
    meta = seq.meta
    fig.suptitle(f"{seq.name}: {meta.get('object', '?')} ({'known' if meta.get('known') else 'unknown'}),"
                 f" {meta.get('motion', '?')}", fontsize=9)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".tmp-{out.stem}-", suffix=".png", dir=out.parent)
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=110)
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    finally:
        plt.close(fig)
    return out
