"""Calibrate DGML's gate -> covariance map on held-out sequences and store it in a checkpoint.

``calibrate(run, data, split="eval_known")`` streams every sequence of ``split`` through
:class:`estimators.dgml.DGMLEstimator` (exactly the run-time path, ``emit="partial"`` so that
every span 1 .. W-1 of every window gives a row), collects per emitted measurement the mean
alpha and beta over its steps, its span and its tangent residual ``log(inv(measured) . true)``,
fits :class:`fusion.gate_covariance.GateCovarianceModel` (``kind="auto"``), and writes a copy of
the checkpoint with the field ``gate_covariance`` (``GateCovarianceModel.to_dict()``) and
``calibration`` (split, sequence count, NEES / coverage) to ``out`` (default
``RUN/calibrated.pt``) through a temp file + rename: the source checkpoint is never modified.

The default split is the known objects' evaluation split; the unknown objects (``eval_unknown``)
are what the evaluation tests NEES on, so they are never used for fitting, only reported
(``report_splits``). NEES / coverage are reported for all rows and for the window-end rows (the
estimator's default emission).

This module imports ``estimators`` and ``fusion`` lazily (they import torch-side ``dgml``
only through ``estimators.dgml``), so ``import dgml`` stays light.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np

from dgml.data import evenly_spaced
from dgml.errors import DGMLError

CHI2_3_95 = 7.814727903251178  # chi-square(3) 95 % quantile: the 95 % ellipse


def collect(estimator: Any, sequences: list[Any], *, progress: Callable[[int], None] | None = None
            ) -> dict[str, np.ndarray]:
    """Stream ``sequences`` (``eval.sequence.Sequence``) through ``estimator`` (emit partial);
    rows: alpha (N,), beta (N,), spans (N,), residuals (N, 3) tangent mm/mm/rad,
    window_end (N,) bool (the span that ``emit="window"`` would emit)."""
    from fusion import se2
    from fusion.consistency import pose_errors
    from fusion.protocols import Frame

    rows: dict[str, list] = {k: [] for k in ("alpha", "beta", "spans", "residuals", "window_end")}
    full = estimator.window - 1
    for seq in sequences:
        gt = np.asarray(seq.ground_truth, np.float64)
        frames = [Frame(index=t, stamp=float(seq.stamps[t]), camera=seq.camera[t],
                        tactile=seq.tactile[t]) for t in range(len(gt))]
        estimator.reset(first_frame=frames[0])
        for f in frames[1:]:
            m = estimator.update(frame=f)
            if m is None:
                continue
            true = se2.between(gt[m.i0], gt[m.i1])
            rows["residuals"].append(pose_errors(m.mean[None], true[None])[0])
            rows["alpha"].append(m.extras["alpha"])
            rows["beta"].append(m.extras["beta"])
            rows["spans"].append(m.i1 - m.i0)
            span_in_window = m.i1 - m.i0 if estimator.mode == "windowed" else m.i1
            rows["window_end"].append(span_in_window % full == 0)
        if progress:
            progress(1)
    if not rows["alpha"]:
        raise DGMLError("calibration: the sequences gave no measurements (too short?)")
    return {k: np.asarray(v) for k, v in rows.items()}


def consistency(model: Any, rows: dict[str, np.ndarray]) -> dict[str, Any]:
    """Mean NEES and 95 % ellipse coverage of ``rows`` under ``model`` (all rows and window-end
    rows); a calibrated model has NEES ~ 3 and coverage ~ 0.95."""
    covs = model.covariances(alpha=rows["alpha"], beta=rows["beta"], spans=rows["spans"])
    res = rows["residuals"]
    nees = np.einsum("ni,nij,nj->n", res, np.linalg.inv(covs), res)
    out: dict[str, Any] = {}
    for name, sel in (("all", np.ones(len(nees), bool)), ("window_end", rows["window_end"])):
        if sel.any():
            out[name] = {"rows": int(sel.sum()), "mean_nees": float(nees[sel].mean()),
                         "median_nees": float(np.median(nees[sel])),
                         "coverage95": float(np.mean(nees[sel] <= CHI2_3_95)),
                         "mean_alpha": float(rows["alpha"][sel].mean()),
                         "rmse": [float(v) for v in np.sqrt(np.mean(res[sel] ** 2, 0))]}
    return out


def coverage_factor(model: Any, rows: dict[str, np.ndarray], level: float = 0.95) -> float:
    """Covariance scale that puts ``level`` of the rows inside their ``level`` ellipse."""
    from scipy import stats

    covs = model.covariances(alpha=rows["alpha"], beta=rows["beta"], spans=rows["spans"])
    res = rows["residuals"]
    nees = np.einsum("ni,nij,nj->n", res, np.linalg.inv(covs), res)
    return float(np.quantile(nees, level) / stats.chi2.ppf(level, 3))


def _sequences(data: Path | str, split: str, max_sequences: int | None) -> list[Any]:
    from eval.store import Dataset

    ds = Dataset.open(data)
    names = ds.split(split)
    if not names:
        raise DGMLError(f"{data}: split {split!r} is empty or missing")
    return [ds.load(n) for n in evenly_spaced(names, max_sequences)]


def _rows_for(checkpoint: Path, data: Path | str, split: str, max_sequences: int | None,
              progress: bool, variants: Callable[[Any], list[Any]] | None = None
              ) -> dict[str, np.ndarray]:
    from tqdm import tqdm

    from estimators.dgml import DGMLEstimator

    est = DGMLEstimator.from_checkpoint(checkpoint, emit="partial")
    seqs = _sequences(data, split, max_sequences)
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
    last.pt) on ``split`` and write the calibrated checkpoint to ``out``; returns the report.

    ``target``: ``"nees"`` keeps the fit's inflation (mean NEES 3 on ``split``); ``"coverage"``
    (default) rescales it so that 95 % of the ``split`` rows fall inside their 95 % ellipse
    (all rows and, separately, the window-end rows that ``emit="window"`` produces; the larger
    scale wins):
    DGML's residuals are heavier-tailed than Gaussian, so mean NEES 3 leaves the ellipses
    covering only ~85-90 %, while the coverage target keeps the mean NEES near 3 as well.
    ``variants(seq) -> [Sequence, ...]``: further versions of each fitting sequence (corrupted
    copies, made by the caller) fitted beside it; the report splits stay clean."""
    from dgml.checkpoint import load_checkpoint, save_checkpoint
    from fusion.gate_covariance import GateCovarianceModel

    if "unknown" in split:
        raise DGMLError(f"--split {split!r}: calibrate on known objects; the unknown objects are "
                        "the NEES test set")
    src = _source(run)
    rows = _rows_for(src, data, split, max_sequences, progress, variants)
    total = rows["alpha"] + rows["beta"]  # the image share the model reads (nogate: 0.5)
    share = np.where(total > 0, rows["alpha"] / np.where(total > 0, total, 1.0), 0.5)
    model = GateCovarianceModel.fit(alpha=np.clip(share, 0.0, 1.0),
                                    residuals=rows["residuals"], spans=rows["spans"], kind=kind)
    fit_stats = consistency(model, rows)
    if target not in ("nees", "coverage"):
        raise DGMLError(f"--target {target!r}: expected nees or coverage")
    if target == "coverage":  # both the all-span rows and the window-end rows reach 95 %
        ends = {k: v[rows["window_end"]] for k, v in rows.items()}
        factors = [coverage_factor(model, rows)] + (
            [coverage_factor(model, ends)] if rows["window_end"].sum() >= 20 else [])
        model = model.inflated(max(factors))
    report: dict[str, Any] = {"checkpoint": str(src), "data": str(data), "split": split,
                              "kind": model.kind, "heldout_loglik": dict(model.heldout_loglik),
                              "target": target, "inflation": model.inflation,
                              "before_target": fit_stats,
                              "splits": {split: consistency(model, rows)}}
    for other in report_splits:
        try:
            other_rows = _rows_for(src, data, other, max_sequences, progress)
        except DGMLError as exc:
            report["splits"][other] = {"skipped": str(exc)}
            continue
        report["splits"][other] = consistency(model, other_rows)
    ckpt = load_checkpoint(src)
    ckpt["gate_covariance"] = model.to_dict()
    ckpt["calibration"] = report
    dest = Path(out) if out is not None else _default_out(src)
    if dest.resolve() == src.resolve():
        raise DGMLError(f"{dest}: refusing to overwrite the source checkpoint; pass another --out")
    save_checkpoint(dest, {k: v for k, v in ckpt.items() if k not in ("format", "version")})
    report["out"] = str(dest)
    return report


def _source(run: Path | str) -> Path:
    run = Path(run)
    if run.is_file():
        return run
    for name in ("best.pt", "last.pt"):
        if (run / name).is_file():
            return run / name
    raise DGMLError(f"{run}: no checkpoint (expected a .pt file or a run directory with best.pt "
                    "or last.pt)")


def _default_out(src: Path) -> Path:
    return src.parent / "calibrated.pt"
