"""Fit the chained (grasp-span) terms of a calibration file on held-out grasps of a simulated store.

The per-measurement models (:mod:`eval.pipelines.calibrate_classical`) make every measurement
honest on its own span; this second pass runs the *calibrated* estimators over whole grasps of
the fit splits (known objects: ``train`` and ``eval_known``, never the unknown objects the
evaluation uses) and fits, per estimator,

1. ``withhold_below``: a quality signal below which the calibrated measurements are confidently
   wrong (:func:`estimators.calibration.fit_withhold`; tactile ICP's ``relief_mm``: a nearly
   flat imprint gives ICP a wrong basin with a tiny covariance, NEES in the thousands), and
2. ``chain``: the chained-error model (:mod:`estimators.chain_calibration`) on the chains of the
   estimator's own measurements, with ``rho`` for the estimators that read the same image.

DGML's chain term is fitted the same way on its windows (``--checkpoint``), on
``--learned-splits`` only (``eval_known``: DGML trained on ``train``, so its errors there are
too small), and stored under the model name ``dgml`` (DGML's per-window covariance is its own gate law; the entry carries only
the chain term, which :func:`estimators.chain_calibration.with_chain` attaches).

Long grasps of known objects (``--long-data``, e.g. ``inhand simulate --preset long`` with
another seed and the objects set to known ones; never the long grasps an evaluation uses) join
the fit, so that the bias's persistence (:mod:`estimators.chain_calibration`) is fitted where
it shows: a bias that is constant within a 150-step grasp need not stay so over 3000 steps.

    python -m eval.pipelines.calibrate_chain DATA --calibration estimators/calibration/sim.json \
        --fit-splits train,eval_known --sequences 32 --checkpoint dgml/pretrained/dgml.pt \
        --long-data LONG_KNOWN --long-data LONG_KNOWN2 --out estimators/calibration/sim.json

``--only optical_flow`` refits the named sources alone (their terms, scale error and
withholding) and keeps every other model and the record of its fit as it is; the refit is
recorded under ``chain_fit.refits`` (docs/robustness.md section 19).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Callable, Iterable, Mapping

import numpy as np

from estimators import calibration as cal
from estimators import chain_calibration as chain
from estimators.learned_chain import fitted_checkpoint
from fusion import se2
from fusion.consistency import INPUT_GROUP, informative, measurement_error

#: the quality signals searched for a withholding threshold, per estimator
WITHHOLD_SIGNALS: Mapping[str, tuple[str, ...]] = {"tactile_icp": ("relief_mm",)}
KINDS = ("optical_flow", "tactile_slip", "tactile_icp")
LEARNED = "dgml"


def grasp_measurements(seqs: Iterable, sources: Mapping[str, Callable]) -> list[dict]:
    """Per grasp: ``{"truth": (T, 3) motion since contact, "meas": {source: [Measurement]}}``."""
    from eval.experiments.tracking import reference_poses

    out = []
    for seq in seqs:
        ref = reference_poses(seq)
        out.append({"truth": se2.compose(ref, se2.inverse(ref[0])[None]),
                    "meas": {k: src(seq) for k, src in sources.items()}})
    return out


def _nees(grasps: list[dict], kind: str, signal: str) -> tuple[np.ndarray, np.ndarray]:
    vals, nees = [], []
    for g in grasps:
        for m in g["meas"].get(kind, []):
            if informative(m) and signal in m.extras:
                e = measurement_error(m, g["truth"])
                vals.append(float(m.extras[signal]))
                nees.append(float(e @ np.linalg.solve(m.covariance, e)))
    return np.array(vals), np.array(nees)


def _withheld(ms: list, model: cal.CovarianceModel) -> list:
    lost = np.diag(np.square(cal.WITHHELD_STD))
    return [dataclasses.replace(m, covariance=lost) if informative(m) and cal.withheld(m, model)
            else m for m in ms]


def fit_terms(grasps: list[dict], models: Mapping[str, cal.CovarianceModel], *,
              target: float = chain.COVERAGE_TARGET, scale_sources: Iterable[str] | None = None,
              motion_sources: Iterable[str] = ()) -> tuple[dict[str, cal.CovarianceModel], dict]:
    """Models with ``withhold_below`` and ``chain`` (with the scale error of ``scale_sources``,
    None: every source) fitted on ``grasps`` (see the module), and a record of what was
    fitted. ``motion_sources`` (learned ones): a motion term is fitted first
    (:mod:`estimators.motion_term`) and their chain term on the windows it rescales."""
    out: dict[str, cal.CovarianceModel] = dict(models)
    record: dict[str, dict] = {}
    for kind, signals in WITHHOLD_SIGNALS.items():
        if kind not in out or not any(kind in g["meas"] for g in grasps):
            continue
        pairs = {}
        for s in signals:
            t = cal.fit_withhold(*_nees(grasps, kind, s))
            if t is not None:
                pairs[s] = t
        out[kind] = dataclasses.replace(out[kind], withhold_below=tuple(pairs.items()))
        record.setdefault(kind, {})["withhold_below"] = pairs
    kinds = sorted({k for g in grasps for k in g["meas"]})
    kept = {k: _kept(grasps, k, out.get(k, cal.CovarianceModel(estimator=k))) for k in kinds}
    motion = {k: _motion(kept, k, grasps) for k in kinds if k in set(motion_sources)}
    scales = {k: _scale(kept[k], grasps) if _wanted(k, scale_sources) else (0.0, 0) for k in kinds}
    rows = {k: chain.stack(chain.chain_rows(ms, g["truth"], grasp=i, scale=scales[k][0])
                           for i, (ms, g) in enumerate(zip(kept[k], grasps))) for k in kinds}
    terms = {k: dataclasses.replace(chain.fit_chain(rows[k], target=target), scale=scales[k][0],
                                    **({} if k not in motion else motion[k][0]))
             for k in kinds if len(rows[k].e)}
    for group in set(INPUT_GROUP.values()):
        members = [k for k in terms if INPUT_GROUP.get(k) == group]
        rhos = [chain.shared_rho(rows[a], rows[b], terms[a], terms[b])
                for i, a in enumerate(members) for b in members[i + 1:]]
        for k in members if rhos else ():
            terms[k] = dataclasses.replace(terms[k], rho=float(max(rhos)))
    for k, term in terms.items():
        base = out.get(k, cal.CovarianceModel(estimator=k, fitted_on="chain term only"))
        out[k] = dataclasses.replace(base, chain=term)
        record.setdefault(k, {}).update(chain=term.to_dict(), chain_rows=int(len(rows[k].e)),
                                        scale_grasps=scales[k][1])
        if k in motion:
            record[k]["motion_fit"] = motion[k][1]
    return out, record


def fit_motion_only(grasps: list[dict], models: Mapping[str, cal.CovarianceModel]
                    ) -> tuple[dict[str, cal.CovarianceModel], dict]:
    """Models whose DGML entry gains a motion term (:mod:`estimators.motion_term`, widening only)
    fitted on ``grasps``' DGML windows; its chain term and every other model kept as they are."""
    out: dict[str, cal.CovarianceModel] = dict(models)
    base = out.get(LEARNED, cal.CovarianceModel(estimator=LEARNED, fitted_on="chain term only"))
    fields, rec = _motion({LEARNED: _kept(grasps, LEARNED, base)}, LEARNED, grasps)
    if not fields:
        raise SystemExit(f"--motion-only: {rec[0]['skipped']}: more --sequences")
    out[LEARNED] = dataclasses.replace(base, chain=dataclasses.replace(base.chain or chain.ChainTerm(), **fields))
    return out, {LEARNED: {"chain": out[LEARNED].chain.to_dict(), "motion_fit": rec}}


def _motion(kept: dict[str, list[list]], kind: str, grasps: list[dict]) -> tuple[dict, list[dict]]:
    """Fit ``kind``'s motion term on its kept windows and replace them (in ``kept``) by the
    windows it rescales at their true motion; returns the term's ChainTerm fields and the fit's
    record (:func:`estimators.motion_term.fit_motion`)."""
    from estimators import motion_term as mt

    truths = [g["truth"] for g in grasps]
    rows = mt.motion_rows(zip(kept[kind], truths))
    if len(rows[0]) < mt.MIN_ROWS:   # too few windows to fit two parameters an axis: no term
        return {}, [{"skipped": f"{len(rows[0])} informative windows, {mt.MIN_ROWS} needed"}]
    s2, k, rec = mt.fit_motion(*rows)
    probe = chain.ChainTerm(motion_s2=s2, motion_k=k)
    kept[kind] = [[mt.with_true_motion(m, t) for m in mt.attached(ms, probe)]
                  for ms, t in zip(kept[kind], truths)]
    return {"motion_s2": s2, "motion_k": k}, rec


def fit_scales(grasps: list[dict], models: Mapping[str, cal.CovarianceModel], *,
               sources: Iterable[str] | None = None) -> tuple[dict[str, cal.CovarianceModel], dict]:
    """Models whose chain terms gain each source's scale error (``sources``: those to fit, None:
    all), fitted on ``grasps`` through the models' own withholding; every other part of the
    terms (``a``, ``b``, ``L``, ``rho``) is kept as it is. The scale error is a different error
    from the terms' hop inflation: proportional to the distance moved, not to the claimed
    variance, so it carries to objects whose claims differ from the fit objects'
    (docs/robustness.md section 14)."""
    out: dict[str, cal.CovarianceModel] = dict(models)
    record: dict[str, dict] = {}
    for k in sorted({k for g in grasps for k in g["meas"]}):
        if not _wanted(k, sources):
            continue
        base = out.get(k, cal.CovarianceModel(estimator=k, fitted_on="chain term only"))
        scale, n = _scale(_kept(grasps, k, base), grasps)
        out[k] = dataclasses.replace(base, chain=dataclasses.replace(base.chain or chain.ChainTerm(),
                                                                     scale=scale))
        record[k] = {"scale": scale, "scale_grasps": n}
    return out, record


def _kept(grasps: list[dict], kind: str, model: cal.CovarianceModel) -> list[list]:
    """Per grasp, ``kind``'s measurements with ``model``'s withholding applied."""
    return [_withheld(g["meas"].get(kind, []), model) for g in grasps]


def _wanted(kind: str, sources: Iterable[str] | None) -> bool:
    return sources is None or kind in set(sources)


def _scale(per_grasp: list[list], grasps: list[dict]) -> tuple[float, int]:
    """A source's scale error (:func:`estimators.chain_calibration.fit_scale`) on its kept
    measurements, and the number of grasps it was fitted from."""
    shares = [chain.scale_share(ms, g["truth"]) for ms, g in zip(per_grasp, grasps)]
    n = sum(v is not None for v in shares)
    return chain.fit_scale(shares), n


def sources_for(models: Mapping[str, cal.CovarianceModel], kinds: Iterable[str],
                checkpoint: Path | None) -> dict[str, Callable]:
    """The calibrated classical estimators (``models``) and DGML (``checkpoint``) as sources."""
    from estimators.runner import build_classical
    from eval.experiments.tracking import source_from_estimator

    def make(kind):
        return lambda seq: build_classical(kind, seq.meta["sensor"], calibration=dict(models))

    out = {k: source_from_estimator(make(k)) for k in kinds}
    if checkpoint is not None:
        from estimators.dgml import DGMLEstimator

        est = DGMLEstimator.from_checkpoint(checkpoint)
        out[LEARNED] = source_from_estimator(lambda seq: est)
    return out


def fit_dataset(ds, models: Mapping[str, cal.CovarianceModel], *, splits: list[str], sequences: int,
                checkpoint: Path | None, learned_splits: list[str],
                target: float = chain.COVERAGE_TARGET, long_ds: Iterable = (),
                scale_only: bool = False, scale_sources: Iterable[str] | None = None,
                learned_only: bool = False, motion: bool = False, motion_only: bool = False,
                only: Iterable[str] | None = None) -> tuple[dict, dict]:
    """The chain pass on ``ds`` (a :class:`eval.store.Dataset`): the classical ``models`` run
    without their chain terms over ``sequences`` evenly spaced grasps of each of ``splits``, DGML
    (``checkpoint``) over those of ``learned_splits``, both over every grasp of each of ``long_ds``
    (datasets of long grasps of objects of ``splits``, :func:`known_long`); returns the models with
    ``withhold_below`` and ``chain`` fitted (:func:`fit_terms`) and the record of the fit;
    ``scale_only``: the models' terms kept, only the scale errors of ``scale_sources`` (None:
    every source) fitted (:func:`fit_scales`); ``learned_only``: the classical models kept as they
    are, only DGML's term fitted; ``motion``: DGML's term with a motion term
    (:mod:`estimators.motion_term`); ``motion_only``: only DGML's motion term fitted
    (:func:`fit_motion_only`), every term kept; ``only``: the sources to run and fit (None:
    all), every other model kept as it is (:func:`check_only`)."""
    learned_only = learned_only or motion_only
    from dgml.data import evenly_spaced

    names = [] if learned_only else [n for s in splits for n in evenly_spaced(ds.split(s), sequences)]
    bare = {k: dataclasses.replace(m, chain=None, withhold_below=()) for k, m in models.items()}
    classical = {} if learned_only else sources_for(bare, [k for k in KINDS if k in models
                                                           and _wanted(k, only)], None)
    grasps = grasp_measurements((ds.load(n) for n in names), classical)
    checkpoint = checkpoint if _wanted(LEARNED, only) else None
    learned = [n for s in learned_splits for n in evenly_spaced(ds.split(s), sequences)] if checkpoint else []
    dgml = {LEARNED: sources_for(bare, (), checkpoint)[LEARNED]} if checkpoint else {}
    if learned:
        grasps += grasp_measurements((ds.load(n) for n in learned), dgml)
    long_names = []
    for lds in long_ds:
        names_l = known_long(ds, splits, lds)
        grasps += grasp_measurements((lds.load(n) for n in names_l), {**classical, **dgml})
        long_names += names_l
    if motion_only:
        fitted, record = fit_motion_only(grasps, models)
    elif scale_only:
        fitted, record = fit_scales(grasps, models, sources=scale_sources)
    else:
        fitted, record = fit_terms(grasps, models, target=target, scale_sources=scale_sources,
                                   motion_sources=(LEARNED,) if motion else ())
    if "chain" in record.get(LEARNED, {}):  # the checkpoint it was fitted on (estimators.learned_chain)
        fitted[LEARNED] = dataclasses.replace(fitted[LEARNED], **fitted_checkpoint(checkpoint))
        record[LEARNED].update(fitted_checkpoint(checkpoint))
    fit = {} if scale_only or motion_only else {"target": target, "trim": chain.TRIM}   # the terms' fit only
    return fitted, {"splits": splits, "sequences": len(names), **fit,
                    "learned_splits": learned_splits if learned else [], "learned_sequences": len(learned),
                    "long_sequences": long_names,
                    "checkpoint": None if checkpoint is None else str(checkpoint), "estimators": record}


def source_list(flag: str, text: str | None) -> list[str] | None:
    """The comma list of sources ``text`` given to ``flag`` (None when not given); an unknown
    name is one line (a misspelt source would silently fit nothing)."""
    if text is None:
        return None
    names = [s for s in text.split(",") if s]
    odd = sorted(set(names) - {*KINDS, LEARNED})
    if odd:
        raise SystemExit(f"{flag}: unknown source(s) {odd}; expected a comma list of {[*KINDS, LEARNED]}")
    return names


def check_only(only: list[str], models: Mapping[str, cal.CovarianceModel]) -> None:
    """``--only``: every member of a shared-image group together (their ``rho`` is fitted
    between them, :data:`fusion.consistency.INPUT_GROUP`); names checked by :func:`source_list`."""
    for k in only:
        mates = sorted(m for m, g in INPUT_GROUP.items() if g == INPUT_GROUP.get(k) and m in models)
        if set(mates) - set(only):
            raise SystemExit(f"--only: {k} shares its image with {mates}: their correlation is "
                             f"fitted between them, so refit them together (--only {','.join(mates)})")


def known_long(ds, splits: list[str], long_ds) -> list[str]:
    """Every grasp of ``long_ds``, checked to show only objects of ``ds``'s fit ``splits`` (the
    unknown objects and their long grasps are the test set)."""
    known = {ds.meta(n).get("object") for s in splits for n in ds.split(s)}
    names = list(long_ds.names)
    odd = sorted({str(long_ds.meta(n).get("object")) for n in names} - known)
    if odd:
        raise SystemExit(f"--long-data: object(s) {odd} are not among the fit splits' objects "
                         f"{sorted(map(str, known))}: fit on long grasps of known objects only")
    return names


def kept_unknown_keys(text: str, old_models: Mapping[str, Mapping]) -> str:
    """``text`` (a calibration file) with each model entry's keys that only the file it extends
    had (``old_models``: e.g. a checkpoint digest another tool records) put back."""
    data = json.loads(text)
    for name, entry in data.get("models", {}).items():
        for key, value in (old_models.get(name) or {}).items():
            entry.setdefault(key, value)
    return json.dumps(data, indent=1)


def main(argv: list[str] | None = None) -> int:
    from common.atomic import atomic_write_text
    from eval.store import Dataset

    ap = argparse.ArgumentParser(prog="python -m eval.pipelines.calibrate_chain",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--calibration", type=Path, required=True, help="calibration JSON to extend")
    ap.add_argument("--fit-splits", default="train,eval_known")
    ap.add_argument("--sequences", type=int, default=32, help="per split, evenly spaced")
    ap.add_argument("--checkpoint", type=Path, help="DGML checkpoint: fit its chain term too")
    ap.add_argument("--learned-splits", default="eval_known", help="DGML's fit splits")
    ap.add_argument("--target", type=float, default=chain.COVERAGE_TARGET)
    ap.add_argument("--long-data", type=Path, action="append", default=[],
                    help="a dataset of long grasps of known objects, all of them join the fit (repeat)")
    ap.add_argument("--scale-sources", help="comma list of the sources whose scale error is fitted "
                    "(default: every source)")
    ap.add_argument("--scale-only", action="store_true",
                    help="keep the file's chain terms and withholding, fit only the scale errors")
    ap.add_argument("--learned-only", action="store_true",
                    help="keep the classical models as they are, fit only DGML's term (--checkpoint)")
    ap.add_argument("--motion-term", action="store_true",
                    help="fit DGML's motion term first and its chain term on top of it")
    ap.add_argument("--motion-only", action="store_true",
                    help="fit only DGML's motion term (widening its moving windows), keep every term")
    ap.add_argument("--only", help="comma list of the sources to refit (their terms, scale error "
                    "and withholding); every other model and its record kept as it is")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    if (args.learned_only or args.motion_term or args.motion_only) and args.checkpoint is None:
        raise SystemExit("--learned-only / --motion-term / --motion-only: give the DGML checkpoint (--checkpoint)")
    splits = [s for s in args.fit_splits.split(",") if s]
    learned = [s for s in args.learned_splits.split(",") if s]
    if any("unknown" in s for s in splits + learned):
        raise SystemExit("--fit-splits: fit on known objects; the unknown objects are the test set")
    scale_sources = source_list("--scale-sources", args.scale_sources)
    text = args.calibration.read_text()
    models = cal.models_from_json(text, where=str(args.calibration))
    only = source_list("--only", args.only)
    if only is not None:
        check_only(only, models)
    models, fit = fit_dataset(Dataset.open(args.dataset), models, splits=splits,
                              sequences=args.sequences, checkpoint=args.checkpoint,
                              learned_splits=learned, target=args.target,
                              long_ds=[Dataset.open(p) for p in args.long_data],
                              scale_only=args.scale_only, scale_sources=scale_sources,
                              learned_only=args.learned_only, motion=args.motion_term,
                              motion_only=args.motion_only, only=only)
    data = json.loads(text)
    if args.motion_only:
        data.setdefault("chain_fit", {})["motion_fit"] = fit
    elif args.learned_only:   # the classical terms' record stays; DGML's fit is recorded beside it
        data.setdefault("chain_fit", {})["learned_fit"] = fit
    elif only is not None:   # the other sources' record stays; this refit is recorded beside it
        record = data.setdefault("chain_fit", {})
        record.setdefault("estimators", {}).update(fit["estimators"])
        record.setdefault("refits", {})[",".join(only)] = fit
    elif args.scale_only:   # the terms' own record stays; the scale fit is recorded beside it
        data.setdefault("chain_fit", {})["scale_fit"] = {**fit, "scale_sources": args.scale_sources}
    else:
        data["chain_fit"] = fit
    old_models = data.pop("models", None) or {}
    atomic_write_text(args.out, kept_unknown_keys(cal.models_to_json(models, **data), old_models))
    print(json.dumps(fit["estimators"], indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
