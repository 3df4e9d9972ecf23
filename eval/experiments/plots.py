"""Figures of the evaluation (matplotlib, Agg backend), each saved atomically as PNG.

Every function takes plain arrays / dicts and a path and returns the path written.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tmp-{path.name}")
    fig.tight_layout()
    fig.savefig(tmp, dpi=90, format="png")
    _plt().close(fig)
    tmp.replace(path)
    return path


def alpha_histograms(values: Mapping[str, np.ndarray], path: Path, *, title: str,
                     labels: Mapping[str, str] | None = None, cols: int = 4) -> Path:
    """Small multiples: one histogram of alpha in [0, 1] per key (noise level or object)."""
    plt = _plt()
    keys = list(values)
    cols = max(1, min(cols, len(keys)))
    rows = max(1, -(-len(keys) // cols))
    fig, axes = plt.subplots(rows, cols, figsize=(2.6 * cols, 2.1 * rows), squeeze=False)
    bins = np.linspace(0.0, 1.0, 26)
    for ax, k in zip(axes.flat, keys):
        v = np.asarray(values[k], np.float64)
        ax.hist(v, bins=bins, color="tab:blue", weights=np.full(v.size, 1.0 / max(v.size, 1)))
        ax.axvline(float(v.mean()) if v.size else 0.0, color="tab:red", lw=1)
        ax.set_title((labels or {}).get(k, k), fontsize=8)
        ax.set_xlim(0, 1)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(keys):]:
        ax.axis("off")
    fig.suptitle(f"{title} (fraction of steps; red: mean alpha)", fontsize=9)
    return _save(fig, path)


def learning_curves(curves: Mapping[str, Mapping[str, list[float]]], path: Path) -> Path:
    """Train (solid) and validation (dashed) loss per epoch, one colour per variant."""
    plt = _plt()
    fig, (ax_l, ax_a) = plt.subplots(1, 2, figsize=(9, 3.4))
    for i, (name, c) in enumerate(curves.items()):
        col = f"C{i}"
        ep = c.get("epoch", list(range(1, len(c.get("train_loss", [])) + 1)))
        if "train_loss" in c:
            ax_l.plot(ep, c["train_loss"], "-", color=col, label=f"{name} train")
        if "val_loss" in c:
            ax_l.plot(ep, c["val_loss"], "--", color=col, label=f"{name} val")
        if "val_acc_trans_mm" in c:
            ax_a.plot(ep, c["val_acc_trans_mm"], "-", color=col, label=name)
    ax_l.set(xlabel="epoch", ylabel="Huber loss (normalised)", yscale="log", title="loss")
    ax_a.set(xlabel="epoch", ylabel="val acc_trans (mm)", title="validation translation error")
    ax_l.legend(fontsize=7)
    ax_a.legend(fontsize=7)
    return _save(fig, path)


def table1_bars(ours: Mapping, paper: Mapping, path: Path) -> Path:
    """Grouped bars of acc_trans per variant x condition, ours beside the paper's; one panel per
    object group (known / unknown) that has results."""
    plt = _plt()
    groups = [g for g in ("known", "unknown") if any(g in gs for c in ours.values() for gs in c.values())]
    n = max(1, sum(len(c) for c in ours.values()))
    fig, axes = plt.subplots(1, max(1, len(groups)), figsize=(max(4, 0.8 * n + 1) * max(1, len(groups)), 3.2),
                             squeeze=False)
    for ax, g in zip(axes[0], groups):
        labels, mine, theirs = [], [], []
        for v, conds in ours.items():
            for c, res in conds.items():
                if g in res:
                    labels.append(f"{v}\n{c}")
                    mine.append(res[g]["trans_mm"])
                    p = paper.get(v, {}).get(c, {}).get(g)
                    theirs.append(p[0] if p else np.nan)
        x = np.arange(len(labels))
        ax.bar(x - 0.2, mine, 0.4, label="ours")
        ax.bar(x + 0.2, theirs, 0.4, label="paper")
        ax.set_xticks(x, labels, fontsize=7)
        ax.set(ylabel="acc_trans (mm)", title=f"Table I, {g} objects")
        ax.legend(fontsize=8)
    return _save(fig, path)


def error_growth(tracks: Mapping[str, tuple[np.ndarray, np.ndarray]], path: Path, *,
                 stamps: np.ndarray | None = None, title: str = "") -> Path:
    """Absolute translation error (mm) over steps, one line per setup: ``{setup: (est, ref)}``."""
    plt = _plt()
    fig, (ax_t, ax_r) = plt.subplots(1, 2, figsize=(11, 3.6))
    for name, (est, ref) in tracks.items():
        x = np.arange(len(est)) if stamps is None else np.asarray(stamps) - stamps[0]
        ax_t.plot(x, np.linalg.norm(est[:, :2] - ref[:, :2], axis=1), lw=1, label=name)
        d = np.degrees(np.abs(np.angle(np.exp(1j * (est[:, 2] - ref[:, 2])))))
        ax_r.plot(x, d, lw=1, label=name)
    xl = "step" if stamps is None else "time (s)"
    ax_t.set(xlabel=xl, ylabel="translation error (mm)", title=f"{title} absolute error")
    ax_r.set(xlabel=xl, ylabel="rotation error (deg)")
    ax_r.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    return _save(fig, path)
