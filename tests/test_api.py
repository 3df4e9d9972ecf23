"""The planner facade: frames, covariance propagation, serialisation, health, the factory."""

from __future__ import annotations

import json

import numpy as np
import pytest

from estimators.errors import EstimatorError
from estimators.factory import ESTIMATORS, InHandConfig, build
from fusion import se2
from fusion.api import InHandTracker, TrackState
from fusion.errors import FusionError
from fusion.frames import in_hand_poses, world_poses
from fusion.health import (ESTIMATOR_FAILED, GATE_SATURATED_IMAGE, MISSING_FRAMES,
                           NO_MEASUREMENTS)
from fusion.protocols import Frame
from fusion.trackers import EKFTracker, FactorGraphTracker
from fusion.types import Measurement

COV = np.diag([0.01, 0.01, 1e-4])


class Synthetic:
    """Test double: noisy measurements of a known pose-change trajectory, with gate values."""

    inputs = frozenset({"tactile"})

    def __init__(self, changes, *, name="synthetic", alpha=0.3, seed=0, fail_from=None, raise_from=None):
        self.name, self.changes, self.alpha = name, changes, alpha
        self.fail_from, self.raise_from = fail_from, raise_from
        self.rng = np.random.default_rng(seed)

    def reset(self, *, first_frame: Frame) -> None:
        self.last = first_frame

    def update(self, *, frame: Frame) -> Measurement | None:
        if self.raise_from is not None and frame.index >= self.raise_from:
            raise RuntimeError("sensor exploded")
        if self.fail_from is not None and frame.index >= self.fail_from:
            return None
        true = se2.between(self.changes[self.last.index], self.changes[frame.index])
        z = se2.compose(true, self.rng.multivariate_normal(np.zeros(3), COV))
        m = Measurement(mean=z, covariance=COV, i0=self.last.index, i1=frame.index, t0=self.last.stamp,
                        t1=frame.stamp, source=self.name, extras={"alpha": self.alpha, "beta": 1 - self.alpha})
        self.last = frame
        return m


def trajectory(T=40, seed=1):
    rng = np.random.default_rng(seed)
    steps = np.column_stack([rng.normal(0.2, 0.05, T - 1), rng.normal(0.1, 0.05, T - 1),
                             rng.normal(0.005, 0.002, T - 1)])
    return se2.cumulative_compose(steps)


def run(tracker, changes, grippers=None, pre=(100.0, 50.0, 0.3)):
    pre = np.asarray(pre, np.float64)
    tac = np.zeros((4, 4), np.uint8)
    g = (lambda t: None) if grippers is None else (lambda t: grippers[t])
    states = [tracker.start(pre_grasp_pose=pre, covariance=np.diag([1.0, 2.0, 0.01]),
                            gripper_pose=g(0), stamp=0.0, tactile=tac)]
    for t in range(1, len(changes)):
        states.append(tracker.step(tactile=tac, gripper_pose=g(t), stamp=t / 15.0))
    return states


@pytest.mark.parametrize("backend", ["graph", "ekf", "dead_reckoning"])
def test_outputs_follow_the_paper_frames(backend):
    changes = trajectory()
    rng = np.random.default_rng(2)
    grippers = np.cumsum(rng.normal(scale=[1.0, 1.0, 0.02], size=(len(changes), 3)), axis=0)
    pre = np.array([100.0, 50.0, 0.3])
    states = run(InHandTracker(estimators=[Synthetic(changes)], backend=backend), changes, grippers, pre)
    assert states[0].index == 0 and np.allclose(states[0].change.pose, 0)
    est = np.stack([s.change.pose for s in states])
    sd = np.sqrt(np.stack([np.diag(s.change.covariance) for s in states]))
    assert np.all(np.abs(se2.log(se2.between(changes, est))) < 4 * sd + 1e-6)
    q = in_hand_poses(est, gripper0=grippers[0], pregrasp=pre)
    w = world_poses(est, gripper0=grippers[0], pregrasp=pre, grippers=grippers)
    np.testing.assert_allclose(np.stack([s.in_hand.pose for s in states]), q, atol=1e-9)
    np.testing.assert_allclose(np.stack([s.world.pose for s in states]), w, atol=1e-9)
    assert all(s.alpha == pytest.approx(0.3) for s in states[1:]) and states[0].alpha is None


def test_gripper_omitted_is_identity_and_still():
    changes = trajectory(10)
    pre = np.array([10.0, -5.0, 0.2])
    states = run(InHandTracker(estimators=[Synthetic(changes)]), changes, None, pre)
    s = states[-1]
    np.testing.assert_allclose(s.in_hand.pose, se2.compose(s.change.pose, pre))
    np.testing.assert_allclose(s.world.pose, s.in_hand.pose)


def test_world_covariance_matches_monte_carlo():
    changes = trajectory(15)
    s = run(InHandTracker(estimators=[Synthetic(changes)], backend="ekf"), changes,
            np.tile([3.0, 4.0, 0.5], (15, 1)))[-1]
    rng = np.random.default_rng(3)
    n = 40000
    dp = se2.compose(s.change.pose, se2.exp(rng.multivariate_normal(np.zeros(3), s.change.covariance, n)))
    pre = se2.compose(np.array([100.0, 50.0, 0.3]),
                      se2.exp(rng.multivariate_normal(np.zeros(3), np.diag([1.0, 2.0, 0.01]), n)))
    w = se2.compose(np.array([3.0, 4.0, 0.5]), se2.compose(dp, se2.between(np.array([3.0, 4.0, 0.5]), pre)))
    err = se2.log(se2.between(s.world.pose, w))
    np.testing.assert_allclose(np.cov(err.T), s.world.covariance, rtol=0.05, atol=1e-5)


def test_json_and_ros_layouts():
    changes = trajectory(5)
    s = run(InHandTracker(estimators=[Synthetic(changes)]), changes)[-1]
    d = json.loads(s.to_json())
    assert d["index"] == 4 and len(d["world"]["covariance"]) == 3 and d["alpha"] == pytest.approx(0.3)
    assert isinstance(d["health"], list) and d["counters"]["accepted"] == 4
    ros = s.to_ros_pose_with_covariance()
    cov = np.array(ros["covariance"]).reshape(6, 6)
    q = ros["pose"]["orientation"]
    assert np.isclose(2 * np.arctan2(q["z"], q["w"]), s.world.pose[2])
    assert ros["pose"]["position"]["x"] == pytest.approx(s.world.pose[0] * 1e-3)
    c, sn = np.cos(s.world.pose[2]), np.sin(s.world.pose[2])
    rb = np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1]])
    expect = rb @ s.world.covariance @ rb.T * np.outer([1e-3, 1e-3, 1], [1e-3, 1e-3, 1])
    np.testing.assert_allclose(cov[np.ix_([0, 1, 5], [0, 1, 5])], expect)
    assert np.all(cov[2:5] == 0) and np.allclose(cov, cov.T)
    mm = s.to_ros_pose_with_covariance(frame="in_hand", unit="mm")
    assert mm["pose"]["position"]["y"] == pytest.approx(s.in_hand.pose[1])
    with pytest.raises(FusionError, match="frame"):
        s.to_ros_pose_with_covariance(frame="camera")


def test_estimator_failures_and_gate_saturation_raise_flags_without_crashing():
    changes = trajectory(30)
    ests = [Synthetic(changes, name="ok", alpha=0.995),
            Synthetic(changes, name="silent", fail_from=5, seed=1),
            Synthetic(changes, name="broken", raise_from=3, seed=2)]
    states = run(InHandTracker(estimators=ests, backend="ekf"), changes)
    last = states[-1]
    assert f"{ESTIMATOR_FAILED}:silent" in last.health and f"{ESTIMATOR_FAILED}:broken" in last.health
    assert f"{ESTIMATOR_FAILED}:ok" not in last.health
    assert GATE_SATURATED_IMAGE in last.health
    assert last.counters.estimator_errors == 27
    with pytest.raises(RuntimeError, match="exploded"):
        run(InHandTracker(estimators=[Synthetic(changes, raise_from=2)], strict=True), changes)


def test_missing_frames_skip_the_estimators_and_grow_the_covariance():
    changes = trajectory(10)
    tr = InHandTracker(estimators=[Synthetic(changes)], backend="graph")
    run(tr, changes[:5])
    before = tr.step(tactile=None, stamp=5 / 15).change.covariance   # tactile missing: no measurement
    after = tr.step(tactile=None, stamp=20 / 15, index=20)
    assert np.trace(after.change.covariance) > np.trace(before) + 10 * 25
    assert MISSING_FRAMES in after.health and after.counters.missing_steps == 14
    for t in range(21, 31):
        s = tr.step(tactile=None, stamp=t / 15)
    assert NO_MEASUREMENTS in s.health
    with pytest.raises(FusionError, match="not after"):
        tr.step(stamp=1.0, index=3)


def test_bad_construction_is_rejected_clearly():
    with pytest.raises(FusionError, match="Estimator protocol"):
        InHandTracker(estimators=[object()])
    with pytest.raises(FusionError, match="backend"):
        InHandTracker(estimators=[], backend="kalman")
    with pytest.raises(FusionError, match="start"):
        InHandTracker(estimators=[]).step(stamp=0.0)
    with pytest.raises(ValueError, match="covariance"):
        InHandTracker(estimators=[]).start(pre_grasp_pose=np.zeros(3), covariance=-np.eye(3))
    assert isinstance(InHandTracker(estimators=[], backend=EKFTracker(slots=4)).tracker, EKFTracker)


def test_factory_builds_from_a_config_dict_with_an_explicit_registry():
    changes = trajectory(8)
    cfg = {"estimators": [{"name": "synthetic", "params": {"alpha": 0.4}}],
           "tracker": {"backend": "graph", "robust": "huber", "lag": 20}}
    registry = {"synthetic": lambda sensor, params: Synthetic(changes, **params)}
    tr = build(cfg, registry=registry)
    assert tr.tracker.robust == "huber" and tr.tracker.lag == 20
    s = run(tr, changes)[-1]
    assert isinstance(s, TrackState) and s.alpha == pytest.approx(0.4)
    assert set(ESTIMATORS) >= {"dgml", "optical_flow", "tactile_slip", "tactile_icp"}
    with pytest.raises(EstimatorError, match="unknown estimator 'sonar'"):
        build({"estimators": [{"name": "sonar"}]})
    with pytest.raises(EstimatorError, match="tracker config"):
        build({"estimators": [{"name": "synthetic"}], "tracker": {"backend": "kalman"}}, registry=registry)
    assert isinstance(tr.tracker, FactorGraphTracker)
    assert InHandConfig.model_validate(cfg).tracker.backend == "graph"
    with pytest.raises(EstimatorError, match="tracker config"):  # one name set: no aliases
        build({"estimators": [{"name": "synthetic"}], "tracker": {"backend": "isam2"}}, registry=registry)


def test_bad_gripper_pose_holds_the_last_good_one_and_flags_it():
    changes = trajectory(4)
    tr = InHandTracker(estimators=[Synthetic(changes)], backend="ekf")
    tac = np.zeros((4, 4), np.uint8)
    tr.start(pre_grasp_pose=np.zeros(3), covariance=np.eye(3), gripper_pose=np.zeros(3), tactile=tac)
    good = tr.step(tactile=tac, gripper_pose=np.array([5.0, 0.0, 0.0]), stamp=0.1)
    bad = tr.step(tactile=tac, gripper_pose=np.array([np.nan, 0.0, 0.0]), stamp=0.2)
    assert "bad_gripper_pose" in bad.health and "bad_gripper_pose" not in good.health
    np.testing.assert_allclose(bad.world.pose, se2.compose(np.array([5.0, 0.0, 0.0]), bad.in_hand.pose))


class Biased(Synthetic):
    """Claims 0.5 mm sd but is 5 mm off per step: inconsistent with a precise estimator."""

    def update(self, *, frame):
        m = super().update(frame=frame)
        b = Measurement(mean=m.mean + [5.0, 0.0, 0.0], covariance=np.diag([0.25, 0.25, 1e-4]),
                        i0=m.i0, i1=m.i1, t0=m.t0, t1=m.t1, source=self.name)
        self.chain = se2.compose(getattr(self, "chain", np.zeros(3)), b.mean)
        return b


@pytest.mark.parametrize("backend", ["graph", "ekf"])
def test_two_disagreeing_estimators_are_never_resolved_by_picking_the_confident_one(backend):
    changes = trajectory(12)
    biased = Biased(changes, name="biased", seed=4)
    states = run(InHandTracker(estimators=[biased, Synthetic(changes, name="precise")], backend=backend), changes)
    last = states[-1]
    assert last.counters.rejected_outlier == 0 and last.counters.accepted == 22
    assert last.counters.disagreements == 11 and "disagreement" in last.health
    assert last.slip.disagreement
    # neither is picked: the fused pose lies between the two chains, both inside its covariance
    for target in (changes[-1], biased.chain):
        err = se2.log(se2.between(last.change.pose, target))
        assert err @ np.linalg.solve(last.change.covariance, err) < 16.0
    gap = np.linalg.norm(biased.chain[:2] - changes[-1][:2])
    assert 0.1 * gap < np.linalg.norm(last.change.pose[:2] - changes[-1][:2]) < 0.9 * gap


def test_backend_names_are_graph_ekf_dead_reckoning_only():
    for old in ("isam2", "factor_graph"):
        with pytest.raises(FusionError, match="backend"):
            InHandTracker(estimators=[], backend=old)
    assert InHandTracker(estimators=[], backend="graph").tracker.name == "graph"


class Flagged(Synthetic):
    """Raises an input-quality flag and reports imprint fading (contact-loss evidence)."""

    def update(self, *, frame):
        m = super().update(frame=frame)
        return Measurement(mean=m.mean, covariance=m.covariance, i0=m.i0, i1=m.i1, t0=m.t0, t1=m.t1,
                           source=self.name, extras={"contact_fade": 0.95}, health=("camera_noise",))


def test_measurement_health_flags_pass_through_to_the_track_state():
    changes = trajectory(5)
    last = run(InHandTracker(estimators=[Flagged(changes)], backend="ekf"), changes)[-1]
    assert "camera_noise" in last.health
    assert last.slip.contact_fade == pytest.approx(0.95) and last.slip.flag
    assert json.loads(last.to_json())["slip"]["contact_fade"] == pytest.approx(0.95)


class Ahead(Synthetic):
    """Returns a measurement ending two steps after the current frame (a broken estimator)."""

    def update(self, *, frame):
        m = super().update(frame=frame)
        return Measurement(mean=m.mean, covariance=m.covariance, i0=m.i0, i1=m.i1 + 2, t0=m.t0,
                           t1=m.t1 + 2.0, source=self.name)


def test_future_measurements_are_refused_and_stamps_never_go_back():
    changes = trajectory(40)
    tr = InHandTracker(estimators=[Ahead(changes, name="ahead"), Synthetic(changes)], backend="graph")
    tac = np.zeros((4, 4), np.uint8)
    tr.start(pre_grasp_pose=np.zeros(3), covariance=np.eye(3), tactile=tac)
    stamps = [0.1, 0.2, 0.2, 0.15, 0.3]   # a repeated and a backwards stamp
    out = [tr.step(tactile=tac, stamp=s) for s in stamps]
    assert [s.index for s in out] == [1, 2, 3, 4, 5]
    assert all(b.stamp >= a.stamp for a, b in zip(out, out[1:]))
    assert "nonincreasing_stamp" in out[3].health and out[-1].counters.stamp_faults == 2
    # the test doubles cannot build a measurement over the backwards stamp (t1 < t0): 2 errors
    assert out[-1].counters.estimator_errors == 2
    assert out[-1].counters.rejected_future == 4 and "future_measurement" in out[-1].health
    assert tr.tracker.index == 5   # never jumped ahead
