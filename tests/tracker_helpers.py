"""Shared fixtures of the tracker tests: measurement streams and their closed-form answers."""

from __future__ import annotations

import numpy as np

from fusion import se2
from fusion.trackers import exact_start
from fusion.types import Measurement

Q_LIN = (2.0, 1.5, 1e-6)   # process sigma with a (numerically) frozen angle: composition is linear


def meas(z, cov, i0, i1, source="odo"):
    return Measurement(mean=z, covariance=cov, i0=i0, i1=i1, t0=float(i0), t1=float(i1), source=source)


def translation_chain(T: int, seed: int):
    """Pure translations (theta = 0 exactly): odometry every step, span-3 keyframes every 2."""
    rng = np.random.default_rng(seed)
    ms = []
    for t in range(1, T + 1):
        a = rng.normal(size=(2, 2))
        cov = np.eye(3) * 1e-12
        cov[:2, :2] = 0.05 * (a @ a.T + 0.2 * np.eye(2))
        ms.append(meas([*rng.normal(0.3, 0.2, 2), 0.0], cov, t - 1, t))
        if t >= 3 and t % 2 == 1:
            ms.append(meas([*rng.normal(0.9, 0.3, 2), 0.0], cov * 2, t - 3, t, "kf"))
    return ms


def closed_form(ms, T: int, prior_cov: np.ndarray):
    """Information-form least squares over x_0..x_T (2-D each): the linear-Gaussian optimum."""
    n = 2 * (T + 1)
    lam, eta = np.zeros((n, n)), np.zeros(n)

    def add(i0, i1, z, cov):
        a = np.zeros((2, n))
        a[:, 2 * i1:2 * i1 + 2] = np.eye(2)
        if i0 is not None:
            a[:, 2 * i0:2 * i0 + 2] = -np.eye(2)
        w = np.linalg.inv(cov)
        lam[:] += a.T @ w @ a
        eta[:] += a.T @ w @ z

    add(None, 0, np.zeros(2), prior_cov[:2, :2])
    for t in range(1, T + 1):
        add(t - 1, t, np.zeros(2), np.diag(Q_LIN[:2]) ** 2)
    for m in ms:
        add(m.i0, m.i1, m.mean[:2], m.covariance[:2, :2])
    cov = np.linalg.inv(lam)
    return (cov @ eta).reshape(T + 1, 2), np.stack([cov[2 * i:2 * i + 2, 2 * i:2 * i + 2] for i in range(T + 1)])


def put(tracker, m):
    """Declare the step a measurement ends at, then offer it (trackers refuse future ones)."""
    tracker.advance(index=m.i1, stamp=m.t1)
    return tracker.add(measurement=m)


def feed(tracker, ms, prior=None):
    tracker.start(prior=prior or exact_start())
    for m in ms:
        tracker.advance(index=m.i1, stamp=m.t1)
        assert tracker.add(measurement=m)
    return tracker


def nonlinear_problem(T: int, seed: int, rot: float = 0.2):
    rng = np.random.default_rng(seed)
    steps = np.column_stack([rng.normal(1.0, 0.5, T), rng.normal(0, 0.5, T), rng.normal(0, rot, T)])
    truth = se2.cumulative_compose(steps)
    cov = np.diag([0.02, 0.03, 1e-3])
    ms = []
    for t in range(1, T + 1):
        ms.append(meas(se2.compose(steps[t - 1], rng.multivariate_normal(np.zeros(3), cov)), cov, t - 1, t))
        if t >= 4:
            z = se2.compose(se2.between(truth[t - 4], truth[t]), rng.multivariate_normal(np.zeros(3), cov))
            ms.append(meas(z, cov * 3, t - 4, t, "kf"))
    return ms, truth
