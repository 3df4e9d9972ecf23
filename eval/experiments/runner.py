"""``run_evaluation``: every experiment of issue 7 into one results directory.

Outputs in ``out``: ``config.json`` (the resolved configuration), ``metrics.json`` (exactly the
issue's shape: ``table1``, ``table2``, ``noise_sweep``, ``tracking``, ``meta``), ``details.json``
(what the tables do not hold: per-object gate values, noise spread, learning-curve summaries,
the findings, notes), ``report.md`` and ``figures/*.png``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable, Iterable, Mapping

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from dgml.data import evenly_spaced
from eval.errors import EvalError
from eval.experiments import paper, plots
from eval.experiments.base import Predictor, eval_groups, run_conditions
from eval.experiments.dgml_source import CachedPredictor
from eval.experiments.learning import curves_summary, read_curves
from eval.experiments.robustness import with_learned_chain
from eval.experiments.tracking import HOLD, Setup, Source, TrackFn, default_setups, hold, run_tracking
from eval.report import headline, write_report
from eval.store import Dataset, atomic_write_text


class EvalConfig(BaseModel):
    """Resolved configuration of one evaluation run (saved as ``config.json``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    data: Path
    out: Path
    checkpoints: tuple[Path, ...] = ()
    long_data: Path | None = None
    max_sequences: int | None = Field(None, ge=1, description="per group (known / unknown)")
    max_long: int | None = Field(None, ge=1)
    seed: int = 0
    noise_levels: tuple[float, ...] = paper.NOISE_LEVELS
    rpe_delta: int = Field(1, ge=1)
    tracking_conditions: tuple[str, ...] = ("normal", "no_image", "no_tactile")
    scenarios: dict[str, str] = Field({}, description="extra tracking scenarios: name -> corruption spec "
                                                      "(eval.corruptions.parse), e.g. tactile:dropout(p=0.3)")
    robustness: tuple[str, ...] = Field((), description="fault-matrix scenarios "
                                        "(eval.experiments.robustness.SCENARIOS); () = none")
    calibration: Path | None = Field(None, description="calibration file (inhand calibrate) the "
                                     "estimators use instead of each sensor's shipped default")


def _tqdm(desc: str):
    from tqdm.auto import tqdm

    return lambda it, *a: tqdm(it, desc=desc if not a else f"{desc} {a[0]}", leave=False)


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("inhand")
    except PackageNotFoundError:
        return "unknown"


def paper_experiments(ds: Dataset, groups: Mapping[str, list[str]], predictors: Mapping[str, Predictor],
                      cfg: EvalConfig, fig_dir: Path) -> tuple[dict, dict, dict]:
    """Table I, Table II, noise sweep, gate per object: (metrics part, details part, figures)."""
    names = [n for g in ("known", "unknown") for n in groups.get(g, [])]
    if not predictors or not names:
        return {"table1": {}, "table2": {}, "noise_sweep": {}}, {}, {}
    res = run_conditions(ds, names, predictors, paper.paper_conditions(), seed=cfg.seed,
                         progress=_tqdm("Table I/II"))
    noise: dict = {}
    if "dgml" in predictors:
        levels = [v for v in cfg.noise_levels if v]
        noise = run_conditions(ds, names, {"dgml": predictors["dgml"]}, paper.noise_conditions(levels),
                               seed=cfg.seed, progress=_tqdm("noise sweep"))
        if 0 in cfg.noise_levels:
            noise[("dgml", "noise_0")] = res[("dgml", "normal")]
    t1, t2 = paper.table1(res), paper.table2(res)
    sweep, sweep_values = paper.noise_sweep(noise, levels=cfg.noise_levels)
    per_obj, obj_values = paper.gate_per_object(res)
    figs: dict = {}
    if t1:
        figs["table1"] = [(plots.table1_bars(t1, paper.PAPER_TABLE1, fig_dir / "table1.png"), "Table I: acc_trans, ours beside the paper's")]
    if sweep_values:
        figs["noise_sweep"] = [(plots.alpha_histograms({f"variance {k}": v for k, v in sweep_values.items()},
                                                       fig_dir / "noise_sweep.png", title="alpha under tactile noise"),
                                "alpha histogram per tactile noise variance")]
    if obj_values:
        labels = {o: f"{o} ({'known' if per_obj[o]['known'] else 'unknown'})" for o in obj_values}
        figs["gate_per_object"] = [(plots.alpha_histograms(obj_values, fig_dir / "gate_per_object.png",
                                                           title="alpha per object", labels=labels),
                                    "alpha histogram per object")]
    details = {"noise_sweep": sweep, "gate_per_object": per_obj,
               "findings": paper.findings(t1, t2, sweep, per_obj)}
    metrics = {"table1": t1, "table2": t2,
               "noise_sweep": {k: {"alpha_mean": v["alpha_mean"]} for k, v in sweep.items()}}
    return metrics, details, figs


def learning_experiment(runs: Iterable[Path], variants: Mapping[Path, str], fig_dir: Path) -> tuple[dict, dict]:
    curves = {}
    for run in runs:
        c = read_curves(run)
        if c is not None:
            curves[variants.get(run, Path(run).stem)] = c
    if not curves:
        return {}, {}
    fig = plots.learning_curves(curves, fig_dir / "learning_curves.png")
    return {k: curves_summary(c) for k, c in curves.items()}, {"learning_curves": [(fig, "loss per epoch per variant")]}


def long_growth(kept: Mapping) -> dict:
    """Per setup, translation error RMSE (mm) over the first and last 10 % of each long grasp,
    pooled over grasps: how fast the absolute error grows."""
    first: dict[str, list] = {}
    last: dict[str, list] = {}
    for (setup, _, _), (track, ref) in kept.items():
        err = np.linalg.norm(track.poses[:, :2] - ref[:, :2], axis=1)
        k = max(1, len(err) // 10)
        first.setdefault(setup, []).append(err[:k])
        last.setdefault(setup, []).append(err[-k:])
    rms = lambda xs: float(np.sqrt(np.mean(np.square(np.concatenate(xs)))))  # noqa: E731
    return {s: {"first10_trans_mm": rms(first[s]), "last10_trans_mm": rms(last[s])} for s in first}


def tracking_experiment(ds: Dataset, groups: Mapping[str, list[str]], long_ds: Dataset | None,
                        sources: Mapping[str, Source], trackers: Mapping[str, TrackFn],
                        setups: list[Setup] | None, cfg: EvalConfig, fig_dir: Path,
                        notes: list[str]) -> tuple[dict, dict, dict]:
    """Tracking metrics, long-grasp error growth (details) and figures."""
    from eval.corruptions import CONDITIONS, parse
    from eval.experiments import components

    if not sources or not trackers:
        return {}, {}, {}
    setups = (setups or default_setups(sources, trackers)) + [HOLD]
    trackers = {**trackers, HOLD.tracker: hold}
    names = [n for g in ("known", "unknown") for n in groups.get(g, [])]
    scen = {c: (names, CONDITIONS[c]) for c in cfg.tracking_conditions if names}
    scen.update({k: (names, parse(v)) for k, v in cfg.scenarios.items() if names})
    metrics, _ = run_tracking(ds, scen, sources, trackers, setups, seed=cfg.seed,
                              rpe_delta=cfg.rpe_delta, progress=_tqdm("tracking"), notes=notes,
                              inputs=components.SOURCE_INPUTS)
    if long_ds is None:
        return metrics, {}, {}
    long_names = evenly_spaced(long_ds.names, cfg.max_long)
    m_long, kept = run_tracking(long_ds, {"long": (long_names, ())}, sources, trackers, setups,
                                seed=cfg.seed, rpe_delta=cfg.rpe_delta, progress=_tqdm("tracking"),
                                keep=lambda s, n: True, notes=notes, inputs=components.SOURCE_INPUTS)
    for k, v in m_long.items():
        metrics.setdefault(k, {}).update(v)
    figs = {}
    if kept:
        first = long_names[0]
        tracks = {s: (t.poses, ref) for (s, _, n), (t, ref) in kept.items() if n == first}
        tracks = {s: tracks[s] for s in _plotted(tracks, m_long)}
        figs["tracking"] = [(plots.error_growth(tracks, fig_dir / "long_error.png", title=f"long grasp {first}"),
                             "absolute error over a long grasp, per setup")]
    return metrics, {"long_growth": long_growth(kept)}, figs


def _plotted(tracks: Mapping, m_long: Mapping, best: int = 5) -> list[str]:
    """Dead reckoning over each source's single chain is the reference line; plus the ``best``
    setups by long-grasp ATE, so the figure stays readable."""
    ranked = sorted(tracks, key=lambda s: m_long.get(s, {}).get("long", {}).get("ate_trans_mm", np.inf))
    dr = [s for s in tracks if s == "dead_reckoning/dgml"]
    return dr + [s for s in ranked if s not in dr][:best]


def tracking_findings(tracking: Mapping, growth: Mapping) -> list[tuple[str, bool | None, str]]:
    """Issue 7: on long grasps the best tracker's ATE grows far slower than dead reckoning over DGML."""
    dr = next((s for s in tracking if s.startswith("dead_reckoning/") and s.endswith("/dgml")), None)
    dr = dr or next((s for s in tracking if s == "dead_reckoning/dgml"), None)
    long_ = {s: v["long"]["ate_trans_mm"] for s, v in tracking.items() if "long" in v}
    if dr is None or dr not in long_ or len(set(long_) - {HOLD.name}) < 2:
        return []
    best = min((s for s in long_ if s not in (dr, HOLD.name)), key=long_.get)
    ok = long_[best] < 0.5 * long_[dr]
    ev = f"long-grasp ATE: best {best} {long_[best]:.3g} mm vs {dr} {long_[dr]:.3g} mm"
    if best in growth and dr in growth:
        ev += (f"; last-10% error {growth[best]['last10_trans_mm']:.3g} vs "
               f"{growth[dr]['last10_trans_mm']:.3g} mm")
    return [("long grasps: the best tracker's ATE is far below dead reckoning over DGML (< half)", ok, ev)]


def _components(cfg: EvalConfig, ds: Dataset, predictors, sources, trackers, notes: list[str]):
    """Fill in what the caller did not give from :mod:`eval.experiments.components`."""
    from eval.experiments import components

    ckpt_variant: dict[Path, str] = {}
    if predictors is None:
        predictors, n, paths = components.dgml_predictors(list(cfg.checkpoints))
        notes += n
        ckpt_variant = {p: v for v, p in paths.items()}
    predictors = {k: CachedPredictor(v) for k, v in predictors.items()}  # tracking reuses them
    if sources is None:
        sources, n = components.classical_sources(calibration=cfg.calibration)
        dgml_ckpt = next((p for p, v in ckpt_variant.items() if v == "dgml"), None)
        d, n2 = components.dgml_source(predictors.get("dgml"), dgml_ckpt, ds)
        sources = {**d, **sources}
        notes += n + n2
    if trackers is None:
        trackers, n = components.trackers()
        notes += n
    return predictors, sources, trackers, ckpt_variant


def _tracking_groups(groups: Mapping[str, list[str]], ckpt_variant: Mapping[Path, str],
                     notes: list[str]) -> dict[str, list[str]]:
    """Leave out of the tracking comparison the group the DGML gate covariance was fitted on, so
    NEES and coverage are measured on held-out sequences only."""
    from eval.experiments import components

    dgml = next((p for p, v in ckpt_variant.items() if v == "dgml"), None)
    split = components.calibration_split(dgml)
    group = {"eval_known": "known", "eval_unknown": "unknown"}.get(split or "")
    if group is None or not groups.get(group):
        return dict(groups)
    notes.append(f"tracking: the {group} objects are left out (the DGML gate covariance was fitted on {split})")
    return {g: n for g, n in groups.items() if g != group}


def _write(out: Path, metrics: dict, details: dict, figs: dict, notes: list[str]) -> None:
    rel = {k: [(str(Path(p).relative_to(out)), cap) for p, cap in v] for k, v in figs.items()}
    _raise_on_schema(metrics)
    atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=1))
    atomic_write_text(out / "details.json", json.dumps(details, indent=1, default=float))
    write_report(out, metrics, details=details, figures=rel, notes=notes,
                 findings=details.get("findings", []))


def run_evaluation(cfg: EvalConfig, *, predictors: Mapping[str, Predictor] | None = None,
                   sources: Mapping[str, Source] | None = None, trackers: Mapping[str, TrackFn] | None = None,
                   setups: list[Setup] | None = None, notes: list[str] | None = None,
                   echo: Callable[[str], None] = print) -> dict:
    """Run everything and write the results directory; returns the metrics dict.

    ``predictors`` / ``sources`` / ``trackers`` default to what :mod:`eval.experiments.components`
    finds (checkpoints, estimators, trackers); pass them to evaluate anything else.
    """
    t0 = time.perf_counter()
    out, fig_dir = Path(cfg.out), Path(cfg.out) / "figures"
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "config.json", cfg.model_dump_json(indent=1))
    notes = list(notes or [])
    ds = Dataset.open(cfg.data)
    groups = {g: evenly_spaced(n, cfg.max_sequences) for g, n in eval_groups(ds).items()}
    predictors, sources, trackers, ckpt_variant = _components(cfg, ds, predictors, sources, trackers, notes)
    long_ds = Dataset.open(cfg.long_data) if cfg.long_data else None
    track_groups = _tracking_groups(groups, ckpt_variant, notes)

    metrics, details, figs = paper_experiments(ds, groups, predictors, cfg, fig_dir)
    curves, cfigs = learning_experiment(cfg.checkpoints, ckpt_variant, fig_dir)
    dgml_ckpt = next((p for p, v in ckpt_variant.items() if v == "dgml"), None)
    # the learned source carries its chained-error term as the factory attaches it (track, demo,
    # the API), so the tracking tables track what those run
    tracked = with_learned_chain(sources, checkpoint=dgml_ckpt, calibration=cfg.calibration)
    tracking, tdetails, tfigs = tracking_experiment(ds, track_groups, long_ds, tracked, trackers, setups,
                                                    cfg, fig_dir, notes)
    figs.update(cfigs), figs.update(tfigs), details.update(tdetails)
    if cfg.robustness:
        from eval.experiments.robustness import robustness_experiment

        rob, rfigs = robustness_experiment(ds, track_groups, long_ds, sources, trackers,
                                           scenarios=cfg.robustness, max_long=cfg.max_long,
                                           seed=cfg.seed, fig_dir=fig_dir, notes=notes,
                                           progress=_tqdm("robustness"), calibration=cfg.calibration,
                                           dgml_checkpoint=dgml_ckpt)
        metrics.update(rob), figs.update(rfigs)
    details["findings"] = details.get("findings", []) + tracking_findings(tracking, tdetails.get("long_growth", {}))
    metrics["tracking"] = tracking
    metrics["meta"] = {"version": _version(), "seed": cfg.seed, "data": str(cfg.data),
                       "checkpoints": [str(c) for c in cfg.checkpoints],
                       "seconds": time.perf_counter() - t0}
    details.update({"learning_curves": curves, "notes": notes,
                    "groups": {g: len(n) for g, n in groups.items()}})
    _write(out, metrics, details, figs, notes)
    echo(headline(metrics, details))
    return metrics


def check_metrics_schema(m: Mapping) -> list[str]:
    """Problems with a ``metrics.json`` dict against the issue's shape (empty list = ok)."""
    probs, optional = [], {"robustness", "robustness_summary"}
    if set(m) - optional != {"table1", "table2", "noise_sweep", "tracking", "meta"}:
        probs.append(f"top-level keys {sorted(m)}")
    for v, conds in m.get("table1", {}).items():
        if v not in paper.VARIANTS:
            probs.append(f"table1: variant {v!r}")
        for c, groups in conds.items():
            if c not in ("normal", "no_image", "no_tactile"):
                probs.append(f"table1/{v}/{c}: condition")
            for g, vals in groups.items():
                if g not in paper.GROUPS or set(vals) != {"trans_mm", "rot_deg"}:
                    probs.append(f"table1/{v}/{c}/{g}: {sorted(vals)}")
    for c, groups in m.get("table2", {}).items():
        for g, vals in groups.items():
            if g not in paper.GROUPS or set(vals) != {"alpha", "beta"}:
                probs.append(f"table2/{c}/{g}: {sorted(vals)}")
    for k, vals in m.get("noise_sweep", {}).items():
        if set(vals) != {"alpha_mean"}:
            probs.append(f"noise_sweep/{k}: {sorted(vals)}")
    keys = {"ate_trans_mm", "ate_rot_deg", "rpe_trans_mm", "rpe_rot_deg", "anees", "coverage95", "steps"}
    for t, scens in m.get("tracking", {}).items():
        for s, vals in scens.items():
            if set(vals) != keys:
                probs.append(f"tracking/{t}/{s}: {sorted(vals)}")
    for scen, rows in m.get("robustness", {}).items():
        probs += [f"robustness/{scen}/{k}: {sorted(v)}" for k, v in rows.items()
                  if set(v) != {"ate_trans_mm", "ate_rot_deg", "anees", "coverage95"}]
    if set(m.get("meta", {})) != {"version", "seed", "data", "checkpoints", "seconds"}:
        probs.append(f"meta: {sorted(m.get('meta', {}))}")
    return probs


def _raise_on_schema(m: Mapping) -> None:
    probs = check_metrics_schema(m)
    if probs:
        raise EvalError("metrics.json does not have the issue's shape: " + "; ".join(probs))
