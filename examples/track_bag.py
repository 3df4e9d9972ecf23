"""Track a ROS bag: simulate a tiny dataset, export it as a sensor bag, track the bag back.

Run from the repository root (needs the ``ros`` extra, ``pip install -e ".[ros]"``)::

    python examples/track_bag.py --out OUT --steps 40

The same three steps work on a recording of your own robot: write a mapping file naming your
topics (and, for real sensors, their calibration), then ``inhand track BAG --mapping
FILE --out OUT``. Here the mapping file also carries the simulator's ``sensor:`` section, so the
bag is read with the geometry it was rendered with. Without the ``ros`` extra the example says
so and exits 0.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
from pathlib import Path


def tiny_dataset(root: Path, *, steps: int, seed: int = 0):
    """Two short grasps of one textured object (``eval.sim``), no training split."""
    from eval.sim.config import preset
    from eval.sim.generate import generate

    cfg = preset("small")
    motion = cfg.motion.model_copy(update={"counts": {"translation": 1, "rotation": 0, "combined": 1},
                                           "train_counts": {}, "steps": steps})
    return generate(cfg.model_copy(update={"objects": ["tape_a"], "motion": motion}), root, seed=seed)


def write_mapping(path: Path, sensor: dict) -> Path:
    """Topics written by ``inhand export --formats sensorbag``, plus the sensor geometry."""
    import yaml

    mapping = {"camera_topic": "/camera/image_raw", "tactile_topic": "/tactile/image_raw",
               "pose_topic": "/gripper/pose", "grasp_topic": "/gripper/closed",
               "pregrasp_topic": "/object/pregrasp", "sensor": sensor}
    path.write_text(yaml.safe_dump(mapping))
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="working directory (created)")
    parser.add_argument("--steps", type=int, default=40, help="steps per simulated grasp")
    args = parser.parse_args(argv)
    if importlib.util.find_spec("rosbags") is None:
        print('skipped: needs the ros extra (pip install -e ".[ros]")')
        return 0
    from eval.cli import main as inhand

    args.out.mkdir(parents=True, exist_ok=True)
    ds = tiny_dataset(args.out / "sim", steps=args.steps)
    mapping = write_mapping(args.out / "mapping.yaml", dict(ds.meta(ds.names[0])["sensor"]))
    bag = args.out / "export" / "sensors"
    commands = [
        ["export", str(ds.root), "--out", str(args.out / "export"), "--formats", "sensorbag",
         "--bag-format", "mcap"],
        ["track", str(bag), "--mapping", str(mapping), "--out", str(args.out / "track"),
         "--estimators", "tactile_slip", "--tracker", "graph", "--bag-format", "none"],
    ]
    for command in commands:
        print("inhand", " ".join(command))
        rc = inhand(command)
        if rc != 0:
            return rc
    metrics = json.loads((args.out / "track" / "metrics.json").read_text())
    for name, grasp in metrics["grasps"].items():
        print(f"{name}: in-hand ATE {grasp['in_hand']['ate_trans_mm']:.3f} mm / "
              f"{grasp['in_hand']['ate_rot_deg']:.3f} deg")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
