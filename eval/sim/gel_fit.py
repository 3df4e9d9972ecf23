"""Fitting a gel profile (:mod:`eval.sim.gel`) to statistics measured on real frames
(:mod:`eval.sim.realism`): kept apart from the profiles so that rendering never imports the
statistics that are measured on its own output."""

from __future__ import annotations

import numpy as np

from eval.sim import realism
from eval.sim.gel import REAL, RendererProfile

#: Which measured statistic (``eval.sim.realism``, median over the real samples) each profile
#: field is fitted to; "scale": the statistic grows in proportion to the field, "sweep": searched
#: on ``_SWEEPS`` (monotone but not proportional).
FIT_TARGETS = {"elastic_mm": ("imprint_radius_ratio", "sweep"), "gain": ("contrast_per_slope", "scale"),
               "noise_std": ("temporal_std", "scale"), "noise_corr_px": ("temporal_spectrum_slope", "sweep"),
               "pattern_corr_px": ("spectrum_slope", "sweep"), "pattern_std": ("pattern_std", "scale"),
               "vignette": ("corner_falloff", "scale"), "marker_spacing_mm": ("marker_spacing_mm", "scale"),
               "marker_diameter_mm": ("marker_diameter_mm", "scale"),
               "marker_contrast": ("marker_contrast", "scale")}
_SWEEPS = {"elastic_mm": (0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.2),
           "noise_corr_px": (0.0, 0.3, 0.5, 0.7, 0.9, 1.2), "pattern_corr_px": (1.0, 1.5, 2.0, 3.0, 4.0, 6.0)}


def fit_profile(targets: dict[str, float], presses, *, start: RendererProfile = REAL,
                rounds: int = 3) -> tuple[RendererProfile, dict[str, float]]:
    """Fit the fields of ``FIT_TARGETS`` so the statistics of rendered frames meet ``targets``
    (statistic name -> real median), coordinate-wise for ``rounds`` rounds. ``presses``: as for
    :func:`eval.sim.realism.sim_ball_presses`. Returns the profile and its statistics (medians)."""
    def measure(p: RendererProfile) -> dict[str, float]:
        return {k: float(np.median(v)) for k, v in realism.sim_statistics(p, presses).items()}

    p = start
    for _ in range(rounds):
        for name, (stat, how) in FIT_TARGETS.items():
            if stat not in targets:
                continue
            if how == "sweep":
                cands = [p.replace(**{name: v}) for v in _SWEEPS[name]]
                p = min(cands, key=lambda c: abs(measure(c)[stat] - targets[stat]))
            else:
                got = measure(p)[stat]
                if abs(got) > 1e-9:
                    p = p.replace(**{name: float(getattr(p, name) * targets[stat] / got)})
    return p, measure(p)
