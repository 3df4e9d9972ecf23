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

The markers themselves (dark blobs of a high-pass gel image, their pitch, the closing that
removes them from an imprint) are found here too; tactile slip's ``markers`` method and tactile
ICP's height proxy use the same rule.
"""

from __future__ import annotations

import cv2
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


def marker_nonrigid(p: np.ndarray, q: np.ndarray, motion: np.ndarray, *,
                    bound_mm: float) -> tuple[float, float]:
    """Non-rigid part of a marker field ``p -> q`` ((N, 2) hand mm) under the rigid ``motion``:
    RMS residual of every matched marker (each clipped at ``bound_mm``, the matching radius, so
    one mismatch counts no more than a marker can move unseen) and the field's RMS radius about
    its centroid (mm), which turns the residual into a rotation uncertainty."""
    if len(p) < 3:
        return 0.0, 0.0
    r = np.linalg.norm(q - geo.apply(motion, p), axis=1)
    rms = float(np.sqrt(np.mean(np.minimum(r, bound_mm) ** 2)))
    return rms, float(np.sqrt(np.mean(np.sum((p - p.mean(0)) ** 2, axis=1))))


def _dark_components(hp: np.ndarray, threshold: float,
                     area_px: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Areas (N,) px and centroids (N, 2) (u, v) px of the 8-connected components of a
    high-pass image darker than ``threshold`` robust sigmas, of ``area_px`` (min, max) pixels."""
    sigma = 1.4826 * float(np.median(np.abs(hp - np.median(hp)))) + 1e-6
    mask = (hp < -threshold * sigma).astype(np.uint8)
    _, _, stats, cent = cv2.connectedComponentsWithStats(mask, connectivity=8)
    area = stats[1:, cv2.CC_STAT_AREA]
    keep = (area >= area_px[0]) & (area <= area_px[1])
    return area[keep], cent[1:][keep]


def blobs(hp: np.ndarray, *, threshold: float, area_px: tuple[int, int]) -> np.ndarray:
    """(N, 2) centroids (u, v) px of the dark markers of a high-pass image
    (:func:`_dark_components`)."""
    return _dark_components(hp, threshold, area_px)[1].astype(np.float64)


def closing_size(hp: np.ndarray, *, threshold: float, area_px: tuple[int, int]) -> int:
    """Odd closing kernel about twice the median marker diameter (the markers of :func:`blobs`)."""
    area = _dark_components(hp, threshold, area_px)[0]
    diameter = 2.0 * np.sqrt(np.median(area) / np.pi) if area.size else 5.0
    return int(2 * round(diameter) + 1)


def spacing(pts: np.ndarray) -> float:
    """Median nearest-neighbour distance of (N, 2) points."""
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    np.fill_diagonal(d, np.inf)
    return float(np.median(d.min(axis=1)))


def interior(pts: np.ndarray, shape: tuple[int, int], margin: float) -> np.ndarray:
    """(N,) bool: (u, v) px points at least ``margin`` px inside an image of ``shape`` (H, W)."""
    h, w = shape
    return ((pts[:, 0] >= margin) & (pts[:, 1] >= margin)
            & (pts[:, 0] <= w - 1 - margin) & (pts[:, 1] <= h - 1 - margin))
