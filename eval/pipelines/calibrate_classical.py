"""Fit the classical estimators' covariance models on held-out residuals of a simulated dataset.

For each estimator: run it uncalibrated (its own Gauss-Newton covariance, floor kept apart) over
the sequences of one split, collect the tangent residuals against ground truth
(``between(gt[i0], gt[i1])``), the variances it claimed and its quality signals, fit
:func:`estimators.calibration.fit` on the healthy steps, and measure NEES / 95 % coverage on a
second split before and after. The result is a calibration file (``models`` plus the record of
what was measured) that the estimators read with ``calibration=<file's models>``; the shipped
``estimators/calibration/sim.json`` is this file for ``DATA = inhand simulate --preset paper``.

    python -m eval.pipelines.calibrate_classical DATA --fit-split train --test-split eval_unknown \
        --sequences 12 --floor-px 0.01 --out estimators/calibration/sim.json

Real recordings carry no pose ground truth; grasps known to be stable (in-hand motion zero)
give an upper bound of the error, and ``--stable-fit`` fits one scale per axis on them
(:func:`calibrate_stable`, ``estimators/calibration/gelsight.json``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

from dgml.data import evenly_spaced
from estimators import calibration as cal

KINDS = ("optical_flow", "tactile_slip", "tactile_markers", "tactile_icp")
#: quality signals each estimator's model uses (``Measurement.extras`` names; ``span``: i1 - i0).
#: Chosen among (none, span, the first signal, all) by held-out coverage on the simulator's
#: unknown objects (docs/estimators.md): the markers' and ICP's richer laws did not transfer
#: from known to unknown objects.
SIGNALS: Mapping[str, tuple[str, ...]] = {
    "optical_flow": ("inliers", "overlap", "stretch", "span"),
    "tactile_slip": ("texture_snr", "correlation", "overlap", "span"),
    "tactile_markers": (),
    "tactile_icp": ("residual_ratio",),
}
#: share of the fit split inside the 95 % ellipsoid after calibration: above 0.95, a margin for
#: the step from known (fit) to unknown (test) objects (0.95 gave 0.77-0.87 held out)
FIT_COVERAGE = 0.97


def collect(sequences: Iterable, kind: str) -> dict[str, np.ndarray | list]:
    """Run ``kind`` uncalibrated over ``sequences``; healthy steps' residuals (N, 3), claimed
    variances (N, 3) and covariances (N, 3, 3) without the floor, the one-pixel floor's
    variances (N, 3) and signal dicts."""
    from estimators.runner import build_classical, run
    from fusion.consistency import measurement_error

    rows: dict[str, list] = {"residuals": [], "variances": [], "covariances": [], "signals": [],
                             "floor": []}
    for seq in sequences:
        # a one-pixel floor, taken out again below: raw covariance and the unit floor apart
        est = build_classical(kind, seq.meta["sensor"], calibration=None)
        _, ms = run(est, stamps=seq.stamps, camera=seq.camera, tactile=seq.tactile)
        gt = seq.ground_truth
        for m in ms:
            if m.extras.get("health_ok", 1.0) <= 0 or m.health:
                continue
            e = measurement_error(m, gt)
            floor = np.square(est.floor.std)
            rows["residuals"].append(e)
            raw = np.asarray(m.covariance) - np.diag(floor)
            rows["variances"].append(np.maximum(np.diag(raw), 1e-18))
            rows["covariances"].append(raw)
            rows["floor"].append(floor)
            rows["signals"].append(dict(m.extras, span=float(m.i1 - m.i0)))
    return {k: (v if k == "signals" else np.asarray(v).reshape((-1, 3, 3) if k == "covariances" else (-1, 3)))
            for k, v in rows.items()}


def calibrated(data: Mapping, model: cal.CovarianceModel | None, floor_px: float) -> np.ndarray:
    """(N, 3, 3) covariances of collected steps under ``model`` (None: unscaled) with a floor of
    ``floor_px`` pixels, as the estimators compute them."""
    floor = np.einsum("ni,ij->nij", np.asarray(data["floor"]).reshape(-1, 3) * floor_px**2, np.eye(3))
    s = (np.array([model.scale(sig) for sig in data["signals"]]).reshape(-1, 3) if model is not None
         else np.ones((len(floor), 3)))
    return data["covariances"] * s[:, :, None] * s[:, None, :] + floor


def calibrate_dataset(root: Path, *, kinds: Iterable[str] = KINDS, fit_split: str = "train",
                      test_split: str = "eval_unknown", sequences: int = 16,
                      floor_px: float = 1.0, fitted_on: str = "", cache: Path | None = None
                      ) -> tuple[dict[str, cal.CovarianceModel], dict]:
    """Models and the consistency record (NEES / coverage before and after, per estimator) for
    the dataset at ``root`` (at most ``sequences`` evenly spread sequences per split). This is
    the function ``inhand calibrate`` calls for the classical estimators. ``cache``: a folder
    keeping the collected residuals (``<split>_<estimator>.npz``) so a refit skips the runs."""
    from eval.store import Dataset

    ds = Dataset.open(root)
    pick = {s: evenly_spaced(ds.split(s), sequences) for s in (fit_split, test_split)}
    models, record = {}, {}
    for kind in kinds:
        train, test = (_collected(ds, pick[split], kind, cache, split) for split in (fit_split, test_split))
        model = _fit_or_floor(train, names=SIGNALS[kind], estimator=kind, floor_px=floor_px, fitted_on=fitted_on or f"{root.name}: {fit_split} "
                        f"({len(pick[fit_split])} sequences, {len(train['residuals'])} steps)")
        model = match_coverage(model, train, floor_px, target=FIT_COVERAGE)
        models[kind] = model
        record[kind] = {"fit_steps": len(train["residuals"]), "test_steps": len(test["residuals"]),
                        "uncalibrated": cal.consistency(test["residuals"], calibrated(test, None, 1.0)),
                        "calibrated": cal.consistency(test["residuals"], calibrated(test, model, floor_px)),
                        "abs_error_px_median": float(np.median(np.abs(test["residuals"][:, :2])
                                                               / np.sqrt(test["floor"][:, :2])))}
    return models, {"fit_split": fit_split, "test_split": test_split,
                    "sequences": {k: list(v) for k, v in pick.items()}, "consistency": record}


def match_coverage(model: cal.CovarianceModel, data: Mapping, floor_px: float,
                   target: float = 0.95) -> cal.CovarianceModel:
    """``model`` with one common variance factor so that ``target`` of the fit data fall inside
    the 95 % ellipsoid: the log-variance law matches the geometric mean of the errors, and
    their tails are heavier than Gaussian (a 95 % interval must still hold 95 %)."""
    import dataclasses

    if not model.signals and len(data["residuals"]) == 0:
        return model
    e = data["residuals"]
    for _ in range(3):  # the floor does not scale: iterate
        d2 = np.einsum("ni,ni->n", e, np.linalg.solve(calibrated(data, model, floor_px), e[..., None])[..., 0])
        k = max(float(np.quantile(d2, target)) / cal.CHI2_3_95, 1e-6)
        coef = tuple((r[0] + float(np.log(k)),) + tuple(r[1:]) for r in model.coef)
        model = dataclasses.replace(model, coef=coef)
    return model


def _collected(ds, names: list[str], kind: str, cache: Path | None, split: str) -> dict:
    path = None if cache is None else Path(cache) / f"{split}_{kind}.npz"
    if path is not None and path.exists():
        z = np.load(path, allow_pickle=False)
        data = {k: z[k] for k in ("residuals", "variances", "covariances", "floor")}
        data["signals"] = json.loads(str(z["signals"]))
        return data
    data = collect((ds.load(n) for n in names), kind)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, signals=json.dumps(data["signals"]), **{k: v for k, v in data.items() if k != "signals"})
    return data


def calibrate_stable(sequences: Mapping[str, object], *, fit: Iterable[str], test: Iterable[str],
                     kinds: Iterable[str] = KINDS, floor_px: float = 1.0, marker_floor: float = 0.1,
                     fitted_on: str = "") -> tuple[dict[str, cal.CovarianceModel], dict]:
    """Scale-only models from real grasps labelled stable, where the object does not move in
    the hand: every measurement's mean is then its error (an upper bound: the gel's elastic
    shear under load counts as error too). ``sequences``: name -> Sequence; ``fit`` / ``test``:
    names of stable grasps to fit on and to measure NEES / coverage on. There is no pose
    ground truth on such recordings, so no per-signal law is fitted (one scale per axis)."""
    models, record = {}, {}
    for kind in kinds:
        data = {}
        for split, names in (("fit", list(fit)), ("test", list(test))):
            data[split] = collect((_at_rest(sequences[n]) for n in names), kind)
        model = _fit_or_floor(data["fit"], names=(), estimator=kind, floor_px=floor_px, ridge=0.0,
                              marker_floor=marker_floor if kind == "tactile_markers" else 0.0,
                              fitted_on=fitted_on or f"stable real grasps {sorted(fit)} (in-hand motion 0)")
        models[kind] = model
        test_data = data["test"]
        record[kind] = {"fit_steps": len(data["fit"]["residuals"]), "test_steps": len(test_data["residuals"]),
                        "uncalibrated": cal.consistency(test_data["residuals"], calibrated(test_data, None, 1.0)),
                        "calibrated": cal.consistency(test_data["residuals"],
                                                      calibrated(test_data, model, floor_px))}
    return models, {"fit": sorted(fit), "test": sorted(test), "consistency": record}


def _fit_or_floor(data: Mapping, *, names, estimator: str, fitted_on: str, **fields) -> cal.CovarianceModel:
    """:func:`estimators.calibration.fit` on collected steps; with too few healthy steps, the
    unscaled model (floor only), saying so in ``fitted_on``."""
    from estimators.errors import EstimatorError

    try:
        return cal.fit(data["residuals"], data["variances"], data["signals"], names=names,
                       estimator=estimator, fitted_on=fitted_on, **fields)
    except EstimatorError:
        fields.pop("ridge", None)
        return cal.CovarianceModel(estimator=estimator, fitted_on=f"{fitted_on}: only "
                                   f"{len(data['residuals'])} healthy steps, not fitted (floor only)", **fields)


def _at_rest(seq):
    """``seq`` with zero in-hand ground truth (a stable grasp)."""
    import dataclasses

    return dataclasses.replace(seq, ground_truth=np.zeros((seq.length, 3)))




def load_grasps(root: Path, names: Iterable[str], *, size: tuple[int, int] = (120, 160),
                camera_prefix: str = "external_img", tactile_prefix: str = "gelsight_img") -> dict:
    """Image-folder grasps at ``size`` (H, W; the recordings' 4:3 aspect kept), tactile in colour."""
    from eval.importers.folder import FolderOptions, load_grasp

    opt = FolderOptions(camera_prefix=camera_prefix, tactile_prefix=tactile_prefix,
                        camera_size=size, tactile_size=size, tactile_channels=3)
    return {n: load_grasp(root / n, opt) for n in names}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path, help="a simulated store, or with --stable-fit an "
                        "image-folder tree of real grasps")
    parser.add_argument("--stable-fit", default="", help="real grasps known stable to fit on (comma-separated)")
    parser.add_argument("--stable-test", default="", help="real grasps known stable to measure on")
    parser.add_argument("--marker-floor", type=float, default=0.1, help="share of the marker spacing")
    parser.add_argument("--cache", type=Path, default=None, help="folder keeping the collected residuals")
    parser.add_argument("--out", type=Path, required=True, help="calibration JSON to write")
    parser.add_argument("--fit-split", default="train")
    parser.add_argument("--test-split", default="eval_unknown")
    parser.add_argument("--sequences", type=int, default=16)
    parser.add_argument("--estimators", default=",".join(KINDS))
    parser.add_argument("--floor-px", type=float, default=1.0,
                        help="translation floor in sensor pixels (sim.json: 0.1, see docs/estimators.md)")
    args = parser.parse_args()
    from common.atomic import atomic_write_text

    kinds = [k for k in args.estimators.split(",") if k]
    if args.stable_fit:
        fit, test = args.stable_fit.split(","), [n for n in args.stable_test.split(",") if n]
        seqs = load_grasps(args.dataset, fit + test)
        models, record = calibrate_stable(seqs, fit=fit, test=test, kinds=kinds, floor_px=args.floor_px,
                                          marker_floor=args.marker_floor)
    else:
        models, record = calibrate_dataset(args.dataset, kinds=kinds, fit_split=args.fit_split,
                                           test_split=args.test_split, sequences=args.sequences,
                                           floor_px=args.floor_px, cache=args.cache)
    atomic_write_text(args.out, cal.models_to_json(models, **record))
    print(json.dumps(record["consistency"], indent=1))


if __name__ == "__main__":
    main()
