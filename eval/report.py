"""The evaluation report: ``report.md`` (tables + PNG figures) and plain-text terminal tables.

Both are rendered from the ``metrics.json`` dict alone (plus figure paths and notes), so a
report can be rebuilt from a results directory without re-running anything. Every table that
the paper has shows the paper's numbers beside ours as ``ours (paper)``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping, Sequence

from eval.experiments.paper import GROUPS, PAPER_TABLE1, PAPER_TABLE2
from eval.store import atomic_write_text

Table = tuple[list[str], list[list[str]]]


def _f(x: Any, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return f"{x:.{digits}g}" if isinstance(x, float) else str(x)


def _vs(ours: Any, paper: Any) -> str:
    return _f(ours) if paper is None else f"{_f(ours)} ({_f(paper)})"


def table1_rows(t1: Mapping) -> Table:
    head = ["variant", "condition"] + [f"{g} {k}" for g in GROUPS for k in ("trans mm", "rot deg")]
    rows = []
    for v, conds in t1.items():
        for c, groups in conds.items():
            paper = PAPER_TABLE1.get(v, {}).get(c, {})
            cells = []
            for g in GROUPS:
                ours, p = groups.get(g, {}), paper.get(g)
                cells += [_vs(ours.get("trans_mm"), p[0] if p else None),
                          _vs(ours.get("rot_deg"), p[1] if p else None)]
            rows.append([v, c] + cells)
    return head, rows


def table2_rows(t2: Mapping) -> Table:
    head = ["condition"] + [f"{g} {k}" for g in GROUPS for k in ("alpha", "beta")]
    rows = []
    for c, groups in t2.items():
        paper = PAPER_TABLE2.get(c, {})
        cells = []
        for g in GROUPS:
            ours, p = groups.get(g, {}), paper.get(g)
            cells += [_vs(ours.get("alpha"), p[0] if p else None),
                      _vs(ours.get("beta"), p[1] if p else None)]
        rows.append([c] + cells)
    return head, rows


def sweep_rows(sweep: Mapping) -> Table:
    return (["tactile noise variance", "mean alpha", "std alpha", "steps"],
            [[k, _f(v.get("alpha_mean")), _f(v.get("alpha_std")), _f(v.get("steps"))]
             for k, v in sorted(sweep.items(), key=lambda kv: float(kv[0]))])


def objects_rows(per_object: Mapping) -> Table:
    items = sorted(per_object.items(), key=lambda kv: kv[1]["alpha_mean"])
    return (["object", "known", "tactile surface", "mean alpha", "steps"],
            [[o, "yes" if v["known"] else "no", str(v.get("surface") or "–"), _f(v["alpha_mean"]),
              _f(v["steps"])] for o, v in items])


TABLE1_NOTE = ("Errors of the pose change since grasp start, every step of every sequence (paper "
               "Sec. V-A); windowed models are chained over windows that overlap by one step. The "
               "training curves' validation accuracy is per window, so it is lower. Noise conditions: "
               "the modality replaced by uniform noise at the network's input size.")

TRACK_KEYS = ("ate_trans_mm", "ate_rot_deg", "rpe_trans_mm", "rpe_rot_deg", "anees", "coverage95", "steps")


def tracking_rows(tracking: Mapping, scenario: str | None = None) -> Table:
    head = ["setup", "scenario"] + list(TRACK_KEYS)
    rows = []
    for setup, scens in tracking.items():
        for scen, m in scens.items():
            if scenario is None or scen == scenario:
                rows.append([setup, scen] + [_f(m.get(k)) for k in TRACK_KEYS])
    order = {s: i for i, s in enumerate(dict.fromkeys(r[1] for r in rows))}
    rows.sort(key=lambda r: (order[r[1]], r[0]))
    return head, rows


ROBUST_KEYS = ("ate_trans_mm", "ate_rot_deg", "anees", "coverage95")


def robustness_rows(rob: Mapping) -> Table:
    """Fault matrix: one row per (scenario, setup)."""
    rows = [[scen, setup] + [_f(m.get(k)) for k in ROBUST_KEYS]
            for scen, setups in rob.items() for setup, m in sorted(setups.items())]
    return ["scenario", "setup", *ROBUST_KEYS], rows


def robustness_summary_rows(summary: Mapping) -> Table:
    """Per scenario: everything graph vs best single and classical-only graph; verdict of the
    issue's rule (fused <= 1.05 x best single and <= classical-only graph; the second with a
    0.5 % tolerance, so that a tie, DGML adding nothing, is not a failure)."""
    head = ["scenario", "everything graph", "best single", "(setup)", "classical graph", "ratio",
            "fused ok"]
    rows = []
    for scen, v in summary.items():
        f, b, c = (v.get(k) for k in ("fused_ate_trans_mm", "best_single_ate_trans_mm",
                                      "classical_graph_ate_trans_mm"))
        ok = None if f is None or b is None else (f <= 1.05 * b and (c is None or f <= 1.005 * c))
        rows.append([scen, _f(f), _f(b), str(v.get("best_single") or "–"), _f(c),
                     _f(v.get("ratio")), "–" if ok is None else ("yes" if ok else "NO")])
    return head, rows


def markdown(table: Table) -> str:
    head, rows = table
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def plain(table: Table) -> str:
    """Fixed-width text table for the terminal."""
    head, rows = table
    widths = [max(len(str(x)) for x in col) for col in zip(head, *rows)] if rows else [len(h) for h in head]
    fmt = "  ".join(f"{{:<{w}}}" for w in widths)
    return "\n".join([fmt.format(*head), fmt.format(*("-" * w for w in widths))] +
                     [fmt.format(*r) for r in rows])


def headline(metrics: Mapping, details: Mapping | None = None) -> str:
    """The terminal summary: Table I, Table II, noise sweep, tracking, findings."""
    details, parts = details or {}, []
    if metrics.get("table1"):
        parts += ["Table I: acc_trans mm / acc_rot deg, ours (paper)", plain(table1_rows(metrics["table1"]))]
    if metrics.get("table2"):
        parts += ["Table II: mean gate values, ours (paper)", plain(table2_rows(metrics["table2"]))]
    if metrics.get("noise_sweep"):
        parts += ["Gate under tactile Gaussian noise",
                  plain(sweep_rows(details.get("noise_sweep") or metrics["noise_sweep"]))]
    if metrics.get("tracking"):
        parts += ["Tracking (ATE/RPE RMSE, no alignment; ANEES 3 = consistent)",
                  plain(tracking_rows(metrics["tracking"]))]
    if metrics.get("robustness_summary"):
        parts += ["Fault matrix (in-hand ATE translation, mm)",
                  plain(robustness_summary_rows(metrics["robustness_summary"]))]
    if details.get("findings"):
        parts += ["The paper's findings on our data\n" + "\n".join(
            f"  {'PASS' if ok else 'FAIL'}: {claim} ({ev})" for claim, ok, ev in details["findings"])]
    return "\n\n".join(parts)


def _section(title: str, body: str | None, figures: Sequence[tuple[str, str]] = ()) -> list[str]:
    out = [f"## {title}", ""]
    if body:
        out += [body, ""]
    out += [f"![{cap}]({rel})\n" for rel, cap in figures]
    return out


def _paper_sections(metrics: Mapping, details: Mapping, figures: Mapping) -> list[str]:
    lines: list[str] = []
    if metrics.get("table1"):
        lines += _section("Table I: pose-change error (acc_trans mm, acc_rot deg), ours (paper)",
                          TABLE1_NOTE + "\n\n" + markdown(table1_rows(metrics["table1"])),
                          figures.get("table1", []))
    if metrics.get("table2"):
        lines += _section("Table II: mean gate values alpha (image) / beta (tactile), ours (paper)",
                          markdown(table2_rows(metrics["table2"])), figures.get("table2", []))
    if metrics.get("noise_sweep"):
        sweep = details.get("noise_sweep") or metrics["noise_sweep"]
        lines += _section("Gate under Gaussian noise on the tactile input",
                          markdown(sweep_rows(sweep)), figures.get("noise_sweep", []))
    if details.get("gate_per_object"):
        lines += _section("Gate per object (normal condition, sorted by mean alpha)",
                          markdown(objects_rows(details["gate_per_object"])), figures.get("gate_per_object", []))
    if details.get("learning_curves") or figures.get("learning_curves"):
        cols = ("epochs", "train_loss", "val_loss", "val_acc_trans_mm", "val_acc_rot_deg")
        body = markdown((["run", *cols], [[k] + [_f(v.get(c)) for c in cols]
                                          for k, v in details.get("learning_curves", {}).items()]))
        lines += _section("Learning curves", body, figures.get("learning_curves", []))
    return lines


def _tracking_sections(metrics: Mapping, details: Mapping, figures: Mapping) -> list[str]:
    lines: list[str] = []
    if metrics.get("tracking"):
        lines += _section("Learned versus classical fusion (in-hand pose; ATE/RPE RMSE without alignment)",
                          markdown(tracking_rows(metrics["tracking"])), figures.get("tracking", []))
    if details.get("long_growth"):
        rows = [[k, _f(v["first10_trans_mm"]), _f(v["last10_trans_mm"])]
                for k, v in sorted(details["long_growth"].items(), key=lambda kv: kv[1]["last10_trans_mm"])]
        lines += _section("Error growth over long grasps (translation RMSE, mm)",
                          markdown((["setup", "first 10 % of steps", "last 10 % of steps"], rows)))
    if metrics.get("robustness"):
        body = ("Fused = factor graph over DGML + classical; the rule: fused <= 1.05 x best "
                "single and <= classical-only graph (0.5 % tolerance for ties).\n\n"
                + markdown(robustness_summary_rows(metrics.get("robustness_summary", {})))
                + "\n\n" + markdown(robustness_rows(metrics["robustness"])))
        lines += _section("Fault matrix (in-hand pose under sensor failures)", body,
                          figures.get("robustness", []))
    return lines


def render(metrics: Mapping, *, details: Mapping | None = None,
           figures: Mapping[str, list[tuple[str, str]]] | None = None,
           notes: Sequence[str] = (), findings: Sequence[tuple[str, bool | None, str]] = ()) -> str:
    """report.md text from ``metrics.json`` and ``details.json`` dicts.

    ``figures``: section key -> [(png path relative to the report, caption)]."""
    figures, details = figures or {}, details or {}
    meta = metrics.get("meta", {})
    ckpts = ", ".join(f"`{c}`" for c in meta.get("checkpoints", [])) or "–"
    lines = ["# inhand evaluation report", "",
             f"data: `{meta.get('data')}` · checkpoints: {ckpts} · seed {meta.get('seed')} · "
             f"inhand {meta.get('version')} · {_f(meta.get('seconds'))} s", ""]
    lines += [f"- {n}" for n in notes] + ([""] if notes else [])
    if findings:
        body = "\n".join(f"- {'PASS' if ok else ('FAIL' if ok is False else 'n/a')}: {claim} — {ev}"
                         for claim, ok, ev in findings)
        lines += _section("The paper's findings on our data", body)
    lines += _paper_sections(metrics, details, figures) + _tracking_sections(metrics, details, figures)
    return "\n".join(lines).rstrip() + "\n"


def write_report(out: Path, metrics: Mapping, **kwargs) -> Path:
    """Render and atomically write ``out/report.md``; returns its path."""
    path = Path(out) / "report.md"
    atomic_write_text(path, render(metrics, **kwargs))
    return path
