"""The fault matrix (issue 15, item 5): every setup under every sensor failure.

A *scenario* is a failure applied to a clean stored sequence: a corruption from the registry
(:mod:`eval.corruptions`, e.g. the camera replaced by noise, going dark mid-grasp, 30 % of the
frames dropped), one estimator made **confidently wrong** (a drift added to its output,
covariance unchanged: no detector on the frames can see it, only disagreement with the others
can), or a long grasp. The *setups* are each single estimator alone in the factor graph (DGML
alone among them), the classical-only factor graph, everything (DGML + classical) in the
factor graph and in the EKF, and the null tracker ``hold/prior`` (the prior at every step: what
a setup must beat to have measured any in-hand motion).

``metrics.json`` gains ``robustness[scenario][setup]{ate_trans_mm, ate_rot_deg, anees,
coverage95}`` and ``robustness_summary[scenario]{fused_ate_trans_mm, best_single_ate_trans_mm,
ratio}`` (fused = the everything graph; ``ratio`` > 1 means fusing lost to its best input),
plus the name of that best single setup and the classical-only graph's ATE, which the figure
shows beside them. Sources run once per (sequence, modality corruption) and are shared by every
scenario and setup (:func:`shared_cache`).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable, Iterable, Mapping

import numpy as np

from eval.corruptions import parse
from eval.experiments.robustness_stats import (BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED,
                                               LONG_EARLY_STEPS, bootstrap_rows,
                                               change_consistency, early_ate,
                                               measurement_consistency, paired_bootstrap,
                                               per_grasp_ate)
from eval.experiments.tracking import HOLD, Setup, Source, TrackFn, hold, run_tracking
from eval.sequence import Sequence
from eval.store import Dataset
from fusion import se2
from fusion.types import Measurement

#: scenario name -> corruption spec (eval.corruptions.parse); "" = clean
SCENARIOS: dict[str, str] = {
    "normal": "",
    "camera_noise": "camera:uniform_noise",
    "tactile_noise": "tactile:uniform_noise",
    "camera_blackout_mid": "camera:blackout(at=0.5)",
    "tactile_contact_lost_mid": "tactile:contact_lost(at=0.5)",
    "camera_occlusion": "camera:occlusion(rate=0.05,length=10,size=0.4)",
    "camera_dropout30": "camera:dropout(p=0.3)",
    "tactile_dropout30": "tactile:dropout(p=0.3)",
}
#: the demo's smaller matrix
DEMO_SCENARIOS = ("normal", "camera_noise", "tactile_noise", "camera_blackout_mid")
#: the confidently-wrong estimator: tactile slip (the most accurate classical input on the
#: simulator, so the one a "trust the smallest covariance" fusion follows) and its drift per
#: step (mm, mm, rad): 0.1 mm and 0.1 deg a step, 15 mm / 15 deg over a 150-step grasp (0.03
#: was measured to be lost in the estimators' own error on the simulator), many times the
#: per-step standard deviation the estimators claim
DRIFT_SOURCE = "tactile_slip"
DRIFT_PER_STEP = (0.1, 0.0, float(np.radians(0.1)))
KEYS = ("ate_trans_mm", "ate_rot_deg", "anees", "coverage95")
#: a single estimator is tracked by the same factor graph as the fused setups, so the summary's
#: comparison isolates what fusing adds, not a difference of back-ends
SINGLE_TRACKER, GRAPH, EKF = "graph", "graph", "ekf"
LEARNED = "dgml"


def drift_scenario(source: str = DRIFT_SOURCE) -> str:
    return f"drift_{source}"


def drifted(source: Source, per_step: tuple[float, float, float] = DRIFT_PER_STEP) -> Source:
    """``source`` with a drift composed onto every measurement: mean (i0 -> i1) becomes
    ``mean . (per_step * (i1 - i0))``; the covariance is left as it was (confidently wrong)."""
    rate = np.asarray(per_step, np.float64)

    def run(seq: Sequence) -> list[Measurement]:
        return [dataclasses.replace(m, mean=se2.compose(m.mean, rate * (m.i1 - m.i0)))
                for m in source(seq)]

    return run


def with_learned_chain(sources: Mapping[str, Source], name: str = LEARNED, *,
                       checkpoint: Path | None = None, calibration: Path | None = None
                       ) -> dict[str, Source]:
    """``sources`` with the learned source's measurements carrying its chained-error term by the
    factory's rule (:func:`estimators.learned_chain.chain_for_checkpoint`): the term of the
    calibration each sequence's sensor asks for (``calibration``: a file every section uses,
    :func:`estimators.calibration.sensor_with_default`) when it was fitted on ``checkpoint``,
    the learned source's checkpoint; none without one. The classical estimators attach theirs
    themselves (``estimators.calibration.calibrate``)."""
    if name not in sources or checkpoint is None:
        return dict(sources)
    from estimators.calibration import sensor_with_default
    from estimators.chain_calibration import with_chain
    from estimators.learned_chain import chain_for_checkpoint

    src = sources[name]

    def run(seq: Sequence) -> list[Measurement]:
        sensor = sensor_with_default(seq.meta, calibration=calibration)
        term = chain_for_checkpoint(sensor, checkpoint=checkpoint, name=name)
        return [with_chain(m, term) for m in src(seq)]

    return {**sources, name: run}


def shared_cache(sources: Mapping[str, Source], inputs: Mapping[str, frozenset[str]]
                 ) -> dict[str, Source]:
    """Sources memoised on (name, sequence, the corruptions of the modalities it reads), so the
    drift and long runs reuse what the corruption scenarios computed."""
    memo: dict = {}

    def wrap(name: str, src: Source) -> Source:
        def run(seq: Sequence) -> list[Measurement]:
            labels = tuple(seq.meta.get("corruption", ()))
            seen = tuple(l for l in labels if name not in inputs or l.split(":")[0] in inputs[name])
            key = (name, seq.name, seq.length, seen)
            if key not in memo:
                memo[key] = src(seq)
            return memo[key]

        return run

    return {n: wrap(n, s) for n, s in sources.items()}


def robustness_setups(sources: Iterable[str], trackers: Iterable[str]) -> list[Setup]:
    """Each single source's own chain, the classical-only graph, everything in graph and EKF
    (those whose tracker and sources exist)."""
    sources, trackers = list(sources), set(trackers)
    single = SINGLE_TRACKER if SINGLE_TRACKER in trackers else GRAPH
    classical = tuple(s for s in sources if s != LEARNED)
    everything = ((LEARNED,) if LEARNED in sources else ()) + classical
    out = [Setup(single, (s,)) for s in sources if single in trackers]
    if len(classical) > 1 and GRAPH in trackers:
        out.append(Setup(GRAPH, classical))
    for tracker in (GRAPH, EKF):
        if tracker in trackers and len(everything) > 1 and everything != classical:
            out.append(Setup(tracker, everything))
    return list(dict.fromkeys(out))


def _invert(metrics: Mapping[str, Mapping[str, Mapping]]) -> dict[str, dict[str, dict]]:
    out: dict[str, dict[str, dict]] = {}
    for setup, scens in metrics.items():
        for scen, m in scens.items():
            out.setdefault(scen, {})[setup] = {k: float(m[k]) for k in KEYS}
    return out


def summarise(robustness: Mapping[str, Mapping[str, Mapping]], setups: list[Setup],
              grasp_ate: Mapping[str, Mapping[str, Mapping[str, float]]] | None = None
              ) -> dict[str, dict]:
    """Per scenario: the everything graph's ATE against the best single setup's and the
    classical-only graph's (None where a setup is missing)."""
    singles = {s.name for s in setups if len(s.sources) == 1}
    fused = next((s.name for s in setups if s.tracker == GRAPH and LEARNED in s.sources
                  and len(s.sources) > 1), None)
    classical = next((s.name for s in setups if s.tracker == GRAPH and LEARNED not in s.sources
                      and len(s.sources) > 1), None)
    out = {}
    for scen, rows in robustness.items():
        cand = {k: v["ate_trans_mm"] for k, v in rows.items() if k in singles}
        best = min(cand, key=cand.get) if cand else None
        f = rows.get(fused, {}).get("ate_trans_mm")
        b = cand.get(best) if best else None
        rot = {k: v["ate_rot_deg"] for k, v in rows.items() if k in singles}
        out[scen] = {"fused_ate_trans_mm": f, "best_single_ate_trans_mm": b,
                     "ratio": (f / b) if f is not None and b else None, "best_single": best,
                     "fused_setup": fused,
                     "classical_graph_ate_trans_mm": rows.get(classical, {}).get("ate_trans_mm"),
                     "fused_ate_rot_deg": rows.get(fused, {}).get("ate_rot_deg"),
                     "best_single_ate_rot_deg": min(rot.values()) if rot else None,
                     "classical_graph_ate_rot_deg": rows.get(classical, {}).get("ate_rot_deg")}
        per = (grasp_ate or {}).get(scen, {})
        if fused in per and classical in per:
            out[scen]["paired_bootstrap"] = paired_bootstrap(per[classical], per[fused])
    return out


def run_robustness(ds: Dataset, names: list[str], sources: Mapping[str, Source],
                   trackers: Mapping[str, TrackFn], *, inputs: Mapping[str, frozenset[str]],
                   scenarios: Iterable[str] = tuple(SCENARIOS), drift_source: str = DRIFT_SOURCE,
                   drift_per_step: tuple[float, float, float] = DRIFT_PER_STEP,
                   long_ds: Dataset | None = None, long_names: list[str] = (), seed: int = 0,
                   progress: Callable | None = None, notes: list[str] | None = None,
                   dgml_checkpoint: Path | None = None, calibration: Path | None = None) -> dict:
    """``{"robustness": ..., "robustness_summary": ...}`` over ``names`` of ``ds`` (plus the
    drift scenario when ``drift_source`` is a source, and ``long`` over ``long_names``);
    ``dgml_checkpoint`` / ``calibration``: see :func:`with_learned_chain`."""
    learned = with_learned_chain(sources, checkpoint=dgml_checkpoint, calibration=calibration)
    shared = shared_cache(learned, inputs)
    setups = robustness_setups(shared, trackers) + [HOLD]
    trackers = {**trackers, HOLD.tracker: hold}
    kw = dict(seed=seed, progress=progress, notes=notes, inputs=inputs)
    scen = {s: (names, parse(SCENARIOS[s])) for s in scenarios}
    kw["keep"] = _keep_all
    m, kept = run_tracking(ds, scen, shared, trackers, setups, **kw)
    metrics, kept = _invert(m), dict(kept)
    if drift_source in shared:
        bad = {**shared, drift_source: drifted(shared[drift_source], drift_per_step)}
        m, k = run_tracking(ds, {drift_scenario(drift_source): (names, ())}, bad, trackers,
                            setups, **kw)
        metrics.update(_invert(m)), kept.update(k)
    if long_ds is not None and long_names:
        m, k = run_tracking(long_ds, {"long": (list(long_names), ())}, shared, trackers, setups, **kw)
        metrics.update(_invert(m)), kept.update(k)
    summary = summarise(metrics, setups, per_grasp_ate(kept))
    if "long" in summary:
        summary["long"]["first_steps"] = {"steps": LONG_EARLY_STEPS, "ate": early_ate(kept)}
    if "normal" in summary:   # the clean measurements, memoised by the normal scenario's run
        summary["normal"]["measurement_consistency"] = measurement_consistency(ds, names, shared)
    for scen, rows in change_consistency(kept).items():
        summary.get(scen, {})["change_consistency"] = rows
    return {"robustness": metrics, "robustness_summary": summary}


def _keep_all(scenario: str, grasp: str) -> bool:
    """Every grasp's trajectories are kept: the bootstrap compares setups per grasp."""
    return True


def figure(summary: Mapping[str, Mapping], path: Path) -> Path:
    """Per scenario: fused (everything graph) vs best single vs classical-only graph ATE."""
    from eval.experiments.plots import _plt, _save

    plt = _plt()
    scen = list(summary)
    bars = (("fused_ate_trans_mm", "everything graph"), ("best_single_ate_trans_mm", "best single"),
            ("classical_graph_ate_trans_mm", "classical-only graph"))
    x, w = np.arange(len(scen)), 0.27
    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(scen) + 2), 3.6))
    for i, (key, label) in enumerate(bars):
        vals = [summary[s].get(key) for s in scen]
        ax.bar(x + (i - 1) * w, [np.nan if v is None else v for v in vals], w, label=label)
    ax.set_xticks(x, scen, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("in-hand ATE, translation (mm)")
    ax.set_yscale("log")
    ax.legend(fontsize=8)
    ax.set_title("fault matrix: fused vs best single input vs classical-only graph", fontsize=9)
    return _save(fig, path)


def robustness_experiment(ds: Dataset, groups: Mapping[str, list[str]], long_ds: Dataset | None,
                          sources: Mapping[str, Source], trackers: Mapping[str, TrackFn], *,
                          scenarios: Iterable[str], max_long: int | None, seed: int,
                          fig_dir: Path, notes: list[str], progress: Callable | None = None,
                          dgml_checkpoint: Path | None = None, calibration: Path | None = None
                          ) -> tuple[dict, dict]:
    """The matrix on the unknown objects (else every group given) and the long grasps:
    the ``metrics.json`` part and ``{"robustness": [(figure, caption)]}``."""
    from dgml.data import evenly_spaced
    from eval.experiments.components import SOURCE_INPUTS

    names = list(groups.get("unknown") or [n for g in groups.values() for n in g])
    if not sources or not trackers or not names:
        return {}, {}
    long_names = evenly_spaced(long_ds.names, max_long) if long_ds is not None else []
    res = run_robustness(ds, names, sources, trackers, inputs=SOURCE_INPUTS, scenarios=scenarios,
                         long_ds=long_ds, long_names=long_names, seed=seed, progress=progress,
                         notes=notes, dgml_checkpoint=dgml_checkpoint, calibration=calibration)
    fig = figure(res["robustness_summary"], Path(fig_dir) / "robustness.png")
    return res, {"robustness": [(fig, "fault matrix: everything graph vs best single input vs "
                                      "classical-only graph, per scenario")]}


def _table(rob: Mapping, summary: Mapping) -> str:
    from eval.report import markdown, robustness_rows, robustness_summary_rows

    return (markdown(robustness_summary_rows(summary)) + "\n\n"
            + "Paired bootstrap over grasps (classical-only graph minus everything graph, "
            f"translation ATE per grasp; {BOOTSTRAP_RESAMPLES} resamples, seed {BOOTSTRAP_SEED}):"
            "\n\n" + markdown(bootstrap_rows(summary)) + "\n\n"
            + markdown(robustness_rows(rob)) + "\n")


def _progress(items, *label):
    from tqdm.auto import tqdm

    return tqdm(items, desc=f"robustness {label[0] if label else ''}", leave=False)


def main(argv: list[str] | None = None) -> int:
    """``python -m eval.experiments.robustness --data DATA --checkpoint CKPT --out OUT
    [--max-sequences 8] [--scenarios a,b] [--long-data LONG --max-long N]``: the fault matrix
    alone (no paper tables), into OUT/robustness.json, OUT/robustness.md and the figure."""
    import argparse
    import json

    from common.atomic import atomic_write_text
    from dgml.data import evenly_spaced
    from eval.experiments import components
    from eval.experiments.base import eval_groups

    ap = argparse.ArgumentParser(prog="python -m eval.experiments.robustness")
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--checkpoint", type=Path, help="DGML checkpoint (the dgml source)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--max-sequences", type=int, default=8)
    ap.add_argument("--scenarios", default=",".join(SCENARIOS))
    ap.add_argument("--long-data", type=Path)
    ap.add_argument("--max-long", type=int)
    args = ap.parse_args(argv)
    scenarios = [s for s in args.scenarios.split(",") if s]
    odd = [s for s in scenarios if s not in SCENARIOS]
    if odd:   # the drifting estimator and the long grasps run on their own, not by name
        ap.error(f"--scenarios: unknown {odd}; expected a comma list of {list(SCENARIOS)}")
    from dgml.runtime import set_threads

    set_threads(1)
    ds, notes = Dataset.open(args.data), []
    unknown = evenly_spaced(eval_groups(ds)["unknown"], args.max_sequences)
    sources, n = components.classical_sources()
    notes += n
    if args.checkpoint is not None:
        preds, n, _ = components.dgml_predictors([args.checkpoint])
        d, n2 = components.dgml_source(preds.get("dgml"), args.checkpoint, ds)
        sources, notes = {**d, **sources}, notes + n + n2
    trackers, n = components.trackers()
    notes += n
    long_ds = Dataset.open(args.long_data) if args.long_data else None
    res, _ = robustness_experiment(ds, {"unknown": unknown}, long_ds, sources, trackers,
                                   scenarios=scenarios, max_long=args.max_long, seed=0, fig_dir=args.out / "figures",
                                   notes=notes, progress=_progress, dgml_checkpoint=args.checkpoint)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "robustness.json", json.dumps({**res, "notes": notes}, indent=1))
    text = _table(res["robustness"], res["robustness_summary"])
    atomic_write_text(args.out / "robustness.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    from eval.errors import reporting_errors

    raise SystemExit(reporting_errors("python -m eval.experiments.robustness", main))
