"""Rigidity of a tactile marker field: is the contact patch one rigid motion, or does part of
it stay behind (slip)?

While a contact sticks, the gel under it is carried by the object: the contact's markers move
as one rigid patch (translation and in-plane rotation; the gel outside the contact stays put and
is left out by the caller). When the object slips, the periphery of the contact slips first
(incipient slip: Yuan et al. 2015 "Measurement of shear and slip with a GelSight tactile
sensor", Dong et al. 2017 "Improved GelSight tactile sensor for measuring geometry and slip"):
part of the patch stops following the rest and the field is no longer one rigid motion.

The test is a chi-square of the markers' residuals about their rigid fit, each coordinate
against the marker estimator's physical floor per marker (``sigma_mm``: a marker centroid is
known to a share of the marker pitch, :class:`estimators.calibration.Floor`), with 2N - 3
degrees of freedom (2 coordinates per marker, 3 parameters of the rigid fit). The slip model
turns it into evidence at the chi-square quantiles (:func:`fusion.slip.nonrigid_evidence`), so
no threshold is fitted to a recording: a field rigid to within the floor gives chi2 about dof
or less and no evidence, on any sensor.
"""

from __future__ import annotations

import numpy as np

from estimators import geometry as geo


def nonrigid_chi2(p: np.ndarray, q: np.ndarray, motion: np.ndarray, *, sigma_mm: float,
                  bound_mm: float) -> tuple[float, float]:
    """(chi2, dof) of a marker field ``p -> q`` ((N, 2) hand mm, matched rows) about the rigid
    ``motion`` (3,) mm/mm/rad: ``sum_i min(|r_i|, bound_mm)^2 / sigma_mm^2`` with ``dof = 2N - 3``.

    Each residual is clipped at ``bound_mm`` (the matching radius: one mismatched marker counts
    no more than a marker can move unseen); fewer than 3 markers, or no positive ``sigma_mm``,
    give (0, 0): no test."""
    p, q = np.asarray(p, np.float64).reshape(-1, 2), np.asarray(q, np.float64).reshape(-1, 2)
    if len(p) < 3 or not sigma_mm > 0:
        return 0.0, 0.0
    r = np.minimum(np.linalg.norm(q - geo.apply(np.asarray(motion, np.float64), p), axis=1), bound_mm)
    return float(np.sum(r ** 2) / sigma_mm ** 2), float(2 * len(p) - 3)
