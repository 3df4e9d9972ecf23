"""A PNG strip of camera and tactile frames with their ground truth (``inhand sim-preview``)."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from common.atomic import atomic_write_bytes
from eval.sequence import Sequence


def _strip(axes, seq: Sequence, frames: int) -> None:
    """Camera (row 0) and tactile (row 1) frames of ``seq`` at ``frames`` evenly spaced steps."""
    steps = np.linspace(0, seq.length - 1, frames).round().astype(int)
    meta = seq.meta
    gen = meta.get("generator", {})
    for col, i in enumerate(steps):
        dx, dy, dth = seq.ground_truth[i] if seq.ground_truth is not None else (np.nan,) * 3
        axes[0, col].imshow(seq.camera[i], cmap="gray", vmin=0, vmax=255)
        axes[0, col].set_title(f"t={i}\n({dx:.1f}, {dy:.1f}) mm {np.rad2deg(dth):.1f}°", fontsize=8)
        tac = seq.tactile[i]
        axes[1, col].imshow(tac, cmap=None if tac.ndim == 3 else "gray", vmin=0, vmax=255)
        for ax in axes[:, col]:
            ax.set_xticks([])
            ax.set_yticks([])
    axes[0, 0].set_ylabel(f"{meta.get('object', '?')}\ncamera", fontsize=8)
    tac_label = f"tactile\n{gen.get('renderer', '?')}, {seq.tactile.shape[3] if seq.tactile.ndim == 4 else 1} ch"
    axes[1, 0].set_ylabel(tac_label, fontsize=8)


def preview_png(seqs: Sequence | list[Sequence], out: Path | str, *, frames: int = 6,
                dpi: int = 72) -> Path:
    """Write ``frames`` evenly spaced steps of each sequence (camera above tactile, ground truth
    in the titles, mm and degrees) to ``out`` through a temporary file and a rename."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seqs = [seqs] if isinstance(seqs, Sequence) else list(seqs)
    ratios = [r for s in seqs for r in (s.camera.shape[1] / s.camera.shape[2],
                                          s.tactile.shape[1] / s.tactile.shape[2])]
    fig, axes = plt.subplots(2 * len(seqs), frames, figsize=(1.5 * frames, 1.45 * sum(ratios) + 0.8 * len(seqs)),
                             squeeze=False, gridspec_kw={"height_ratios": ratios})
    for k, seq in enumerate(seqs):
        _strip(axes[2 * k:2 * k + 2], seq, frames)
    fig.suptitle("; ".join(f"{s.name} ({'known' if s.meta.get('known') else 'unknown'})" for s in seqs),
                 fontsize=9)
    fig.tight_layout()
    out = Path(out)
    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=dpi)
    finally:
        plt.close(fig)
    atomic_write_bytes(out, buf.getvalue())
    return out
