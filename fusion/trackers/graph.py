"""Factor-graph tracker on GTSAM iSAM2 (optionally a fixed-lag window for long grasps).

One ``Pose2`` variable per step (key = step index), a ``PriorFactorPose2`` at the start step from
the tracker prior, a ``BetweenFactorPose2`` per step from the motion model (see
:mod:`fusion.trackers.base`) and one ``BetweenFactorPose2`` per accepted measurement of any source
and span (windowed DGML, keyframe ICP, overlapping ones: all just factors), optionally wrapped in a
robust kernel (``gtsam.noiseModel.Robust``). Factors are buffered and sent to iSAM2 once per step
(at the next ``advance`` or ``estimate``). ``factorization="QR"`` (default) survives measurement covariances spanning many orders of
magnitude, where CHOLESKY (faster) raises "indeterminate system" (found by the property test).
``lag`` (steps) switches to ``gtsam.IncrementalFixedLagSmoother``, which marginalises variables older than the lag so that the
cost per step stays flat over 10 000-step grasps; a measurement reaching further back (a
keyframe older than the lag) is re-anchored onto the oldest step in the window through the kept
belief of its anchor, never dropped. The estimator-level robust fusion runs before any factor is
added (:mod:`fusion.trackers.robust_step`). ``smooth()`` re-solves every factor ever added in
one batch (Levenberg-Marquardt, QR) and returns the smoothed poses with their marginal
covariances; it never raises on stretches linked only by the motion model.

``pin_start=True`` (the default) treats an exact start (:func:`fusion.trackers.base.exact_start`,
the contact step of an in-hand track, whose pose change is zero by definition) as known: a
measurement anchored there (a loop closure to the contact frame) enters as a unary
``PriorFactorPose2`` on its end step instead of a ``BetweenFactorPose2``. Linked by loop
closures, the start variable sits in every clique of the Bayes tree and is re-eliminated with
each one, so every such step recomputes the whole tree's delta (``calculateEstimate``, cost
growing with the grasp); pinned, it stays a leaf. The start's 1e-3 mm of numerical stand-in
uncertainty is then not carried by those measurements (docs/speed.md). ``pin_start=False``
keeps the start a variable like any other (the tracker before, for comparisons).
"""

from __future__ import annotations

import gtsam
import numpy as np

from fusion.errors import FusionError
from fusion.trackers.base import (
    CHI2_3_999,
    DEFAULT_PROCESS_SIGMA,
    BaseTracker,
    adjoint_inv1,
    between1,
    compose1,
    is_exact,
    log1,
)
from fusion.consistency import has_motion_term
from fusion.pose1 import eigenvalues_above_one, relative_from_marginals
from fusion.types import Measurement, PoseEstimate

ROBUST_KERNELS = {"huber": gtsam.noiseModel.mEstimator.Huber,
                  "cauchy": gtsam.noiseModel.mEstimator.Cauchy,
                  "dcs": gtsam.noiseModel.mEstimator.DCS,
                  "gemanmcclure": gtsam.noiseModel.mEstimator.GemanMcClure}
_MIN_VAR = np.array([1e-6, 1e-6, 1e-10])  # eigenvalue floor: keeps iSAM2's systems well-posed
REGULARISE_SIGMA = (1e4, 1e4, 1e2)        # mm, mm, rad: smooth()'s fallback priors, far weaker than any input


def _pose2(p: np.ndarray) -> gtsam.Pose2:
    return gtsam.Pose2(float(p[0]), float(p[1]), float(p[2]))


def _vec(p: gtsam.Pose2) -> np.ndarray:
    return np.array([p.x(), p.y(), p.theta()])


def _floored(cov: np.ndarray) -> np.ndarray:
    """Raise tiny eigenvalues of ``cov`` (in units scaled per axis) to the floor."""
    s = np.sqrt(_MIN_VAR)
    scaled = cov / np.outer(s, s)
    if eigenvalues_above_one(scaled):
        return cov   # nothing to raise (the usual case): skip the eigendecomposition
    w, v = np.linalg.eigh(scaled)
    if w.min() > 1.0:
        return cov   # nothing to raise after all (an ill-conditioned matrix the test above left to eigh)
    return np.outer(s, s) * ((v * np.maximum(w, 1.0)) @ v.T)


class FactorGraphTracker(BaseTracker):
    """iSAM2 tracker. ``robust``: None or a GTSAM m-estimator on every measurement factor,
    "huber", "cauchy", "dcs" or "gemanmcclure" (parameter ``robust_k``; the estimator-level
    robust fusion of :mod:`fusion.trackers.robust_step` runs either way while ``gate_chi2`` is
    set); ``lag``: None (full iSAM2) or a window in steps (fixed-lag smoother; measurements
    from older keyframes are re-anchored into the window, see ``_reanchor_to``)."""

    name = "graph"

    def __init__(self, *, process_sigma: tuple[float, float, float] = DEFAULT_PROCESS_SIGMA,
                 gate_chi2: float | None = CHI2_3_999, robust: str | None = None,
                 robust_k: float = 1.345, lag: int | None = None, relinearize_skip: int = 10,
                 factorization: str = "QR", keep_history: bool = True, pin_start: bool = True) -> None:
        super().__init__(process_sigma=process_sigma, gate_chi2=gate_chi2)
        if robust is not None and robust not in ROBUST_KERNELS:
            raise FusionError(f"robust: expected None or one of {sorted(ROBUST_KERNELS)}, got {robust!r}")
        if lag is not None and int(lag) < 2:
            raise FusionError(f"lag: expected None or >= 2 steps, got {lag}")
        self.robust, self.robust_k = robust, float(robust_k)
        self.lag = None if lag is None else int(lag)
        if factorization not in ("QR", "CHOLESKY"):
            raise FusionError(f"factorization: expected 'QR' or 'CHOLESKY', got {factorization!r}")
        self.relinearize_skip, self.factorization = int(relinearize_skip), factorization
        self.keep_history, self.pin_start = keep_history, bool(pin_start)
        self._q_noise = gtsam.noiseModel.Gaussian.Covariance(self.q)

    # ------------------------------------------------------------------ set-up
    def _new_smoother(self):
        params = gtsam.ISAM2Params()
        params.relinearizeSkip = self.relinearize_skip
        params.setFactorization(self.factorization)
        if self.lag is None:
            return gtsam.ISAM2(params)
        # reuse the slots of marginalised factors (GTSAM's own default for this smoother, lost
        # when the parameters are built here): without it iSAM2's factor list grows by one
        # empty slot per factor ever added (~7 per step, 21 000 at step 3000 around 90 live
        # ones) and the cost per step grows with the grasp's length
        params.findUnusedFactorSlots = True
        return gtsam.IncrementalFixedLagSmoother(float(self.lag), params)

    def _clear_pending(self) -> None:
        self._joint: tuple[dict[int, int], np.ndarray] | None = None   # see _prefetch_joint
        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self._ts = gtsam.FixedLagSmootherKeyTimestampMap()
        self._process_only: set[int] = set()   # pending steps whose guess is the motion model's
        # pending step -> (anchor step, pose relative to it, covariance given the anchor): the
        # gate of a measurement from that anchor is then exact instead of conservative
        self._rel: dict[int, tuple[int, np.ndarray, np.ndarray]] = {}

    def _start(self, prior: PoseEstimate) -> None:
        self._p0 = (np.asarray(prior.pose, float), np.asarray(prior.covariance, float))
        self._pinned = self.pin_start and is_exact(prior.covariance)
        self._sm = self._new_smoother()
        self._all = gtsam.NonlinearFactorGraph()
        self._clear_pending()
        self._belief: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._restart = self._index   # first step the current smoother holds
        self._anchor(self._index, prior.pose, prior.covariance)
        self._flush()

    def _anchor(self, i: int, pose: np.ndarray, cov: np.ndarray) -> None:
        factor = gtsam.PriorFactorPose2(i, _pose2(pose), gtsam.noiseModel.Gaussian.Covariance(_floored(cov)))
        self._push(factor)
        self._insert(i, pose, cov)

    def _push(self, factor) -> None:
        self._graph.add(factor)
        if self.keep_history:
            self._all.add(factor)

    def _insert(self, i: int, pose: np.ndarray, cov: np.ndarray) -> None:
        self._values.insert(i, _pose2(pose))
        self._ts.insert((i, float(i)))
        self._belief[i] = (np.asarray(pose, float), np.asarray(cov, float))

    # ------------------------------------------------------------------ BaseTracker hooks
    def _advance_one(self, i: int, stamp: float) -> None:
        pose, cov = self._belief[i - 1]
        self._push(gtsam.BetweenFactorPose2(i - 1, i, gtsam.Pose2(), self._q_noise))
        self._insert(i, pose, cov + self.q)
        self._process_only.add(i)
        prev = self._rel.get(i - 1)
        self._rel[i] = (i - 1, np.zeros(3), self.q) if prev is None else \
            (prev[0], prev[1], prev[2] + self.q)   # still relative to the flushed anchor

    def _resolve(self) -> None:
        self._prefetch_joint()
        super()._resolve()

    def _prefetch_joint(self) -> None:
        """One joint marginal over every step the robust step will project from (each group's
        anchors and their common anchor ``c``, see :mod:`fusion.trackers.robust_step`), read by
        ``_relative`` until the next update: a Bayes-tree joint query costs about the same for
        2 or 4 steps (~0.6 ms in a 30-step window), so one query per step replaces one per
        measurement. Only a cache: a pair it misses is queried on its own."""
        if not self._pending:
            return
        keys: set[int] = set()
        for i1 in {m.i1 for m in self._pending}:
            anchors = {m.i0 for m in self._pending if m.i1 == i1 and not self._at_pinned(m.i0)}
            if len(anchors) > 1:
                keys |= anchors
        self._query_joint(keys)

    def _query_joint(self, wanted: set[int]) -> None:
        """Cache the joint marginal over ``wanted`` (those in the smoother), unless the cache
        already holds them all (it holds until the next update)."""
        keys = sorted(k for k in wanted if self._in_smoother(k))
        if len(keys) < 2 or (self._joint is not None and all(k in self._joint[0] for k in keys)):
            return
        try:
            joint = self._isam().jointMarginalCovariance(gtsam.KeyVector(keys)).fullMatrix()
        except (RuntimeError, ValueError, IndexError):
            return
        self._joint = ({k: n for n, k in enumerate(keys)}, np.asarray(joint))

    def _motion_termed(self, m: Measurement) -> Measurement:
        """The motion term's belief over the window (``i0 .. i1 - 1``, see
        ``BaseTracker._motion_termed``) takes a joint query of its own, on the steps where the
        step's tests query the sources' anchors as well: one query for both, over the window's
        ends and every source's newest anchor (``_prefetch_joint`` then finds them cached)."""
        if has_motion_term(m) and m.i1 - 1 > m.i0 and not self._at_pinned(m.i0):   # the base's regressor
            self._query_joint({m.i0, m.i1 - 1} | {a for a, _, _ in self._anchors.values()
                                                  if not self._at_pinned(a)})
        return super()._motion_termed(m)

    def _isam(self):
        return self._sm if self.lag is None else self._sm.getISAM2()

    def _in_smoother(self, i: int) -> bool:
        return self._has(i) and not self._values.exists(i)

    def advance(self, *, index: int, stamp: float) -> None:
        if self._index >= 0 and int(index) > self._index:
            self._resolve()   # this step's measurements first, then one iSAM2 update
            self._flush()  # one iSAM2 update per step: send the previous step's factors
        super().advance(index=index, stamp=stamp)

    def _has(self, i: int) -> bool:
        if not self._restart <= i <= self._index:
            return False
        return self.lag is None or i > self._index - self.lag

    def _reanchor_to(self, i: int) -> int | None:
        """Fixed lag that never drops a keyframe's measurement: a step marginalised out of the
        window (or lost to a restart) whose belief is kept is re-anchored onto the oldest step
        still in the window (keeping old nodes inside iSAM2's fixed-lag smoother breaks its
        leaf marginalisation, found by the property test)."""
        if i not in self._belief:
            return None
        oldest = self._restart if self.lag is None else max(self._restart, self._index - self.lag + 1)
        return oldest if i < oldest < self._index else None

    def _relative(self, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Belief of step ``j`` relative to ``i`` from iSAM2's joint marginal when both are in
        the smoother (``[-Ad(inv(rel)), I] Sigma_ij [..]^T``), else the generic marginal
        difference (a fixed-lag smoother's marginals are smoothed, not a Markov chain's)."""
        if not (self._in_smoother(i) and self._in_smoother(j)):
            return super()._relative(i, j)
        if self._at_pinned(i):   # no joint query with the pinned start (see pin_start)
            cj = np.asarray(self._sm.marginalCovariance(j))
            return relative_from_marginals(*self._p0, self._belief[j][0], 0.5 * (cj + cj.T), floor=1e-12)
        joint = self._joint_of(i, j)
        if joint is None:
            return super()._relative(i, j)
        rel = between1(self._belief[i][0], self._belief[j][0])
        jac = np.hstack([-adjoint_inv1(rel), np.eye(3)])
        cov = jac @ joint @ jac.T
        sym = 0.5 * (cov + cov.T)
        if eigenvalues_above_one(sym * 1e12):   # every eigenvalue above the 1e-12 floor: nothing to clip
            return rel, sym
        w, v = np.linalg.eigh(sym)
        return rel, (v * np.maximum(w, 1e-12)) @ v.T

    def _joint_of(self, i: int, j: int) -> np.ndarray | None:
        """Joint marginal covariance (6, 6) of steps ``i``, ``j`` (in that order) in the smoother."""
        if self._joint is not None and i in self._joint[0] and j in self._joint[0]:
            a, b = 3 * self._joint[0][i], 3 * self._joint[0][j]
            idx = np.r_[a:a + 3, b:b + 3]
            return self._joint[1][np.ix_(idx, idx)]
        try:
            return self._isam().jointMarginalCovariance(gtsam.KeyVector([i, j])).fullMatrix()
        except (RuntimeError, ValueError, IndexError):
            return None

    def _predict(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        return self._belief[i]

    def _anchor_pose(self, i: int) -> np.ndarray | None:
        b = self._belief.get(i)   # kept for every step, marginalised ones included
        return None if b is None else b[0]

    def _innovation(self, m: Measurement) -> float:
        rel = self._rel.get(m.i1)
        if rel is None or rel[0] != m.i0:
            return super()._innovation(m)
        r = log1(between1(rel[1], m.mean))
        try:
            return float(r @ np.linalg.solve(rel[2] + m.covariance, r))
        except np.linalg.LinAlgError:
            return float("inf")

    def _noise(self, cov: np.ndarray):
        gauss = gtsam.noiseModel.Gaussian.Covariance(_floored(cov))
        if self.robust is None:
            return gauss
        return gtsam.noiseModel.Robust.Create(ROBUST_KERNELS[self.robust].Create(self.robust_k), gauss)

    def _at_pinned(self, i: int) -> bool:
        return self._pinned and i == self._first == self._restart

    def _add(self, m: Measurement) -> bool:
        if self._at_pinned(m.i0):   # a unary factor: the start is known (see pin_start)
            self._push(gtsam.PriorFactorPose2(m.i1, _pose2(compose1(self._p0[0], m.mean)), self._noise(m.covariance)))
        else:
            self._push(gtsam.BetweenFactorPose2(m.i0, m.i1, _pose2(m.mean), self._noise(m.covariance)))
        if m.i1 in self._process_only:  # a better initial guess than the motion model's
            p0, c0 = self._belief[m.i0]
            ad = adjoint_inv1(m.mean)
            guess = compose1(p0, m.mean)
            self._values.update(m.i1, _pose2(guess))
            self._belief[m.i1] = (guess, ad @ c0 @ ad.T + m.covariance)
            self._process_only.discard(m.i1)
            self._rel[m.i1] = (m.i0, np.asarray(m.mean), np.asarray(m.covariance))
        return True

    # ------------------------------------------------------------------ solving
    def _update(self, graph, values, ts) -> None:
        if self.lag is None:
            self._sm.update(graph, values)
        else:
            self._sm.update(graph, values, ts)

    def _flush(self) -> bool:
        """Send pending factors to iSAM2; True when something was sent (beliefs refreshed)."""
        if self._graph.size() == 0 and self._values.size() == 0:
            return False
        try:
            self._update(self._graph, self._values, self._ts)
        except RuntimeError:
            self._recover()
        self._clear_pending()
        self._refresh(self._index)
        return True

    def _recover(self) -> None:
        """The back-end refused the update (ill-posed system): restart it anchored at the newest
        step's pending belief (which holds this step's measurements composed dead-reckoning
        style); the window's smoothing is lost. Counted once as ``rejected_solver``."""
        self.health.reject("solver")
        pose, cov = self._belief[self._index]
        self._sm = self._new_smoother()
        self._restart = self._index  # older steps keep their last belief (see current)
        self._clear_pending()
        self._anchor(self._index, pose, cov)
        self._update(self._graph, self._values, self._ts)

    def _refresh(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        pose = _vec(self._sm.calculateEstimatePose2(i))
        cov = np.asarray(self._sm.marginalCovariance(i))
        self._belief[i] = (pose, 0.5 * (cov + cov.T))
        return self._belief[i]

    def _current(self, index: int | None) -> tuple[np.ndarray, np.ndarray]:
        """Current (filtered, or fixed-lag smoothed) estimate at ``index`` (None = newest)."""
        i = self._check_index(index)
        if i in self._belief and not self._has(i):
            return self._belief[i]   # marginalised: the last value it had in the window
        if self._flush() and i == self._index:
            return self._belief[i]
        return self._refresh(i)

    def _smooth(self) -> tuple[np.ndarray, np.ndarray]:
        """Batch re-solve of every factor added since ``start`` (needs ``keep_history``).

        Returns poses (T, 3) and marginal covariances (T, 3, 3) for steps start..newest. Never
        fails on long stretches linked only by the motion model: Levenberg-Marquardt with a QR
        linear solver, marginals from a QR iSAM2 (GTSAM's ``Marginals`` is Cholesky only and
        raised "Indeterminate linear system" there); if that still fails, weak priors
        (``REGULARISE_SIGMA`` at the streaming estimate) regularise it; last resort the streaming
        beliefs, counted as ``rejected_solver``.
        """
        if not self.keep_history:
            raise FusionError("smooth: the tracker was built with keep_history=False")
        self._flush()
        keys = sorted(self._belief)
        for regularise in (False, True):
            try:
                return self._batch(keys, regularise)
            except (RuntimeError, ValueError):
                continue
        self.health.reject("solver")
        return (np.stack([self._belief[k][0] for k in keys]),
                np.stack([self._belief[k][1] for k in keys]))

    def _batch(self, keys: list[int], regularise: bool) -> tuple[np.ndarray, np.ndarray]:
        init, graph = gtsam.Values(), gtsam.NonlinearFactorGraph(self._all)
        weak = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(REGULARISE_SIGMA))
        for k in keys:
            init.insert(k, _pose2(self._belief[k][0]))
            if regularise:
                graph.add(gtsam.PriorFactorPose2(k, _pose2(self._belief[k][0]), weak))
        params = gtsam.LevenbergMarquardtParams()
        params.setLinearSolverType("MULTIFRONTAL_QR")
        result = gtsam.LevenbergMarquardtOptimizer(graph, init, params).optimize()
        isam_params = gtsam.ISAM2Params()
        isam_params.setFactorization("QR")
        isam = gtsam.ISAM2(isam_params)
        isam.update(graph, result)
        poses = np.stack([_vec(result.atPose2(k)) for k in keys])
        covs = np.stack([np.asarray(isam.marginalCovariance(k)) for k in keys])
        if not (np.all(np.isfinite(poses)) and np.all(np.isfinite(covs))):
            raise RuntimeError("non-finite batch solution")
        return poses, 0.5 * (covs + np.swapaxes(covs, 1, 2))
