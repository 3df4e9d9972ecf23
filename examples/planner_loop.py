"""A planner's loop: stream one simulated grasp through a tracker built by the factory.

Run from the repository root (or anywhere with ``inhand`` installed)::

    python examples/planner_loop.py --steps 60 --estimator tactile_slip

Each step hands the tracker the newest camera and tactile frames and the gripper pose from the
robot's kinematics, and gets back a frozen ``TrackState``: the object's pose in the gripper and
in the robot frame (mm, mm, rad) with covariances, the DGML gate values and named health flags.
A planner reacts to the flags instead of trusting a pose blindly. ``--estimator dgml`` uses the
shipped DGML checkpoint (torch) instead of the classical tactile estimator.
"""

from __future__ import annotations

import argparse

import numpy as np


def simulated_grasp(*, steps: int, seed: int = 0, obj: str = "tape_a"):
    """One short simulated grasp (``eval.sim``): camera, tactile, gripper poses, ground truth."""
    from eval.sim.catalog import load_catalog
    from eval.sim.config import preset
    from eval.sim.scene import simulate_sequence

    cfg = preset("paper")
    cfg = cfg.model_copy(update={"motion": cfg.motion.model_copy(update={"steps": steps})})
    return simulate_sequence(spec=load_catalog()[obj], kind="combined", index=0,
                             seed=np.random.SeedSequence(seed), cfg=cfg)


def estimator_config(name: str) -> dict:
    """The factory's entry for one estimator; DGML reads the shipped checkpoint."""
    if name != "dgml":
        return {"name": name}
    from dgml import pretrained

    return {"name": "dgml", "params": {"checkpoint": str(pretrained.path("dgml"))}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=60, help="steps of the simulated grasp")
    parser.add_argument("--estimator", default="tactile_slip",
                        help="dgml, optical_flow, tactile_slip, tactile_markers or tactile_icp")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    seq = simulated_grasp(steps=args.steps, seed=args.seed)   # an eval.sequence.Sequence
    estimators = [estimator_config(args.estimator)]              # e.g. [{"name": "tactile_slip"}]

    # --- planner loop (README) ---
    from estimators.calibration import sensor_with_default
    from estimators.factory import build
    from fusion.health import ESTIMATOR_FAILED, INCONSISTENT, NO_MEASUREMENTS

    # the sensor with its covariance calibration made explicit (sim.json for a simulated grasp)
    tracker = build({"estimators": estimators, "tracker": {"backend": "graph"}},
                    sensor=sensor_with_default(seq.meta))
    state = tracker.start(pre_grasp_pose=seq.pregrasp_pose, covariance=seq.pregrasp_cov,
                          gripper_pose=seq.gripper_poses[0], stamp=seq.stamps[0],
                          camera=seq.camera[0], tactile=seq.tactile[0])
    for t in range(1, seq.length):
        state = tracker.step(camera=seq.camera[t], tactile=seq.tactile[t],
                             gripper_pose=seq.gripper_poses[t], stamp=seq.stamps[t])
        x, y, theta = state.in_hand.pose                   # object in the gripper frame, mm/mm/rad
        sigma = np.sqrt(np.diag(state.in_hand.covariance))
        if state.slip.flag:                                # p >= fusion.slip.THRESHOLD
            print(f"step {t}: slipping (p={state.slip.probability:.2f}, "
                  f"{state.slip.motion_mm:.1f} mm since contact): regrasp")
        elif any(f in (INCONSISTENT, NO_MEASUREMENTS) or f.startswith(ESTIMATOR_FAILED)
                 for f in state.health):
            print(f"step {t}: do not trust the pose, re-grasp or look again: {state.health}")
        elif t % 10 == 0:
            print(f"step {t}: in hand x={x:.2f} y={y:.2f} mm theta={np.degrees(theta):.2f} deg, "
                  f"sigma {sigma[0]:.2f} mm, gate alpha={state.alpha}")
    # --- end planner loop ---

    error = state.change.pose - seq.ground_truth[-1]
    print(f"final pose change {np.round(state.change.pose, 3)}, true {np.round(seq.ground_truth[-1], 3)}, "
          f"error {np.abs(error[:2]).sum():.3f} mm")
    print(f"health flags {list(state.health)}, counters {state.counters.to_dict()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
