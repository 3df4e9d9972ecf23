"""The paper's experiments (Anzai & Takahashi 2020, Sec. V): Table I, Table II, gate under
tactile noise, gate per object. Each function turns :func:`eval.experiments.base.run_conditions`
results into the ``metrics.json`` sections of the same name; the paper's own numbers are kept
beside them in :data:`PAPER_TABLE1` / :data:`PAPER_TABLE2`.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from eval.corruptions import CONDITIONS, tactile_noise
from eval.experiments.base import SeqResult
from eval.metrics import paper_accuracy

VARIANTS = ("image", "tactile", "nogate", "dgml")
GROUPS = ("known", "unknown")
NOISE_LEVELS = (0, 400, 450, 500)  # Gaussian variance on the 0..255 scale (paper Sec. V-C)

Results = Mapping[tuple[str, str], list[SeqResult]]

#: Table I of the paper: (trans mm, rot deg) for known / unknown objects; None = not reported.
PAPER_TABLE1: dict[str, dict[str, dict[str, tuple[float, float] | None]]] = {
    "image": {"normal": {"known": (2.10, 1.45), "unknown": (3.25, 5.47)}},
    "tactile": {"normal": {"known": (0.599, 1.43), "unknown": (1.09, 2.04)}},
    "nogate": {"normal": {"known": (0.748, 0.838), "unknown": (1.01, 1.70)},
               "no_image": {"known": (3.00, 8.13), "unknown": (3.01, 9.00)},
               "no_tactile": {"known": (5.17, 13.5), "unknown": (5.02, 14.4)}},
    "dgml": {"normal": {"known": (0.689, 0.841), "unknown": (1.11, 1.63)},
             "no_image": {"known": (1.04, 2.35), "unknown": (1.39, 3.33)},
             "no_tactile": {"known": (3.49, 11.9), "unknown": (3.87, 13.9)}},
}

#: Table II of the paper: mean (alpha, beta) of DGML per condition, known / unknown.
PAPER_TABLE2: dict[str, dict[str, tuple[float, float]]] = {
    "normal": {"known": (0.261, 0.739), "unknown": (0.272, 0.728)},
    "no_image": {"known": (0.069, 0.931), "unknown": (0.072, 0.928)},
    "no_tactile": {"known": (0.994, 0.006), "unknown": (0.994, 0.006)},
}


def noise_conditions(levels=NOISE_LEVELS) -> dict[str, tuple]:
    """Condition name ``noise_<variance>`` -> corruption specs (0 -> no corruption)."""
    return {f"noise_{int(v)}": tactile_noise(v) for v in levels}


def paper_conditions() -> dict[str, tuple]:
    return dict(CONDITIONS)


def _group(rows: list[SeqResult], group: str) -> list[SeqResult]:
    return [r for r in rows if r.known == (group == "known")]


def table1(results: Results, variants=VARIANTS, conditions=tuple(CONDITIONS)) -> dict:
    """``{VARIANT: {CONDITION: {"known"|"unknown": {"trans_mm", "rot_deg"}}}}`` (paper Table I).

    A group with no sequences is left out; a variant/condition not in ``results`` too."""
    out: dict = {}
    for v in variants:
        for c in conditions:
            rows = results.get((v, c))
            if not rows:
                continue
            for g in GROUPS:
                sel = _group(rows, g)
                if sel:
                    acc = paper_accuracy((r.prediction.changes, r.truth) for r in sel)
                    out.setdefault(v, {}).setdefault(c, {})[g] = acc.as_dict()
    return out


def _alphas(rows: list[SeqResult]) -> tuple[np.ndarray, np.ndarray]:
    a = [np.asarray(r.prediction.alpha, np.float64) for r in rows if r.prediction.alpha is not None]
    b = [np.asarray(r.prediction.beta, np.float64) for r in rows if r.prediction.beta is not None]
    return (np.concatenate(a) if a else np.zeros(0)), (np.concatenate(b) if b else np.zeros(0))


def table2(results: Results, variant: str = "dgml", conditions=tuple(CONDITIONS)) -> dict:
    """``{CONDITION: {"known"|"unknown": {"alpha", "beta"}}}``: mean gate values over all steps."""
    out: dict = {}
    for c in conditions:
        for g in GROUPS:
            a, b = _alphas(_group(results.get((variant, c), []), g))
            a, b = a[np.isfinite(a)], b[np.isfinite(b)]
            if a.size:
                out.setdefault(c, {})[g] = {"alpha": float(a.mean()), "beta": float(b.mean())}
    return out


def noise_sweep(results: Results, variant: str = "dgml", levels=NOISE_LEVELS) -> tuple[dict, dict]:
    """``({"0": {"alpha_mean"}, "400": ...}, {"0": alpha values (N,), ...})`` over all eval steps."""
    summary, values = {}, {}
    for v in levels:
        rows = results.get((variant, f"noise_{int(v)}"), [])
        a, _ = _alphas(rows)
        a = a[np.isfinite(a)]
        if a.size:
            summary[str(int(v))] = {"alpha_mean": float(a.mean()), "alpha_std": float(a.std()),
                                    "steps": int(a.size)}
            values[str(int(v))] = a
    return summary, values


def gate_per_object(results: Results, variant: str = "dgml", condition: str = "normal"
                    ) -> tuple[dict, dict]:
    """Per object: ``{object: {"known", "alpha_mean", "steps"}}`` and the alpha values."""
    per: dict[str, list[np.ndarray]] = {}
    known: dict[str, bool] = {}
    surface: dict[str, str | None] = {}
    for r in results.get((variant, condition), []):
        if r.prediction.alpha is not None:
            per.setdefault(r.object, []).append(np.asarray(r.prediction.alpha, np.float64))
            known[r.object], surface[r.object] = r.known, r.surface
    summary, values = {}, {}
    for obj in sorted(per, key=lambda o: (not known[o], o)):
        a = np.concatenate(per[obj])
        a = a[np.isfinite(a)]
        summary[obj] = {"known": known[obj], "surface": surface[obj],
                        "alpha_mean": float(a.mean()), "steps": int(a.size)}
        values[obj] = a
    return summary, values


WELL_BELOW = 0.8  # "well below": at least 20 % lower (the paper: 1.04 vs 3.00 mm)
FLAT_SURFACES = ("flat",)
TEXTURED_SURFACES = ("ridges", "rings", "knurl")


def surface_finding(per_object: dict) -> list[tuple[str, bool, str]]:
    """Paper Sec. V-C: flat-surfaced objects get higher alpha than tactile-textured ones."""
    flat = [v["alpha_mean"] for v in per_object.values() if v.get("surface") in FLAT_SURFACES]
    tex = [v["alpha_mean"] for v in per_object.values() if v.get("surface") in TEXTURED_SURFACES]
    if not flat or not tex:
        return []
    return [("flat-surfaced objects get higher alpha than textured ones", min(flat) > max(tex),
             f"flat {', '.join(f'{a:.3f}' for a in flat)} vs textured {', '.join(f'{a:.3f}' for a in tex)}")]


def findings(t1: dict, t2: dict, sweep: dict, per_object: dict | None = None
             ) -> list[tuple[str, bool | None, str]]:
    """The paper's qualitative claims checked on our numbers: ``(claim, holds or None, evidence)``."""
    out = []

    def get(v, c, g, k):
        return t1.get(v, {}).get(c, {}).get(g, {}).get(k)

    for g in GROUPS:
        img, tac, dg = (get(v, "normal", g, "trans_mm") for v in ("image", "tactile", "dgml"))
        if None not in (img, tac, dg):
            out.append((f"tactile-including models beat image only ({g}, trans)",
                        tac < img and dg < img, f"image {img:.3g}, tactile {tac:.3g}, dgml {dg:.3g} mm"))
        ng, dg = get("nogate", "no_image", g, "trans_mm"), get("dgml", "no_image", g, "trans_mm")
        if None not in (ng, dg):
            out.append((f"image noise: DGML error well below (< 0.8x) the gateless model's ({g})",
                        dg < WELL_BELOW * ng, f"dgml {dg:.3g} vs w/o gate {ng:.3g} mm"))
        a = t2.get("no_image", {}).get(g, {}).get("alpha")
        if a is not None:
            out.append((f"image noise: mean alpha < 0.15 ({g})", a < 0.15, f"alpha {a:.3f}"))
        a = t2.get("no_tactile", {}).get(g, {}).get("alpha")
        if a is not None:
            out.append((f"tactile noise: mean alpha > 0.85 ({g})", a > 0.85, f"alpha {a:.3f}"))
    means = [sweep[k]["alpha_mean"] for k in sorted(sweep, key=float)]
    if len(means) >= 2:
        out.append(("mean alpha rises with the tactile noise variance",
                    bool(np.all(np.diff(means) > 0)),
                    ", ".join(f"{k}: {sweep[k]['alpha_mean']:.3f}" for k in sorted(sweep, key=float))))
    return out + surface_finding(per_object or {})
