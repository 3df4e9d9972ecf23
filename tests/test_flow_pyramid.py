"""Optical flow's LK pyramid keeps its coarsest level at least four windows wide: deeper, the
window covers the whole object there and LK follows its outline, which a round object keeps
when it turns (docs/estimators.md, "Over-confidence on unknown objects")."""

from __future__ import annotations

import numpy as np
import pytest

import estimators_synth as S
from estimators.flow import OpticalFlowConfig, OpticalFlowEstimator
from estimators.runner import run


@pytest.mark.parametrize("width, levels", [(120, 1), (160, 1), (240, 2), (320, 2), (640, 3), (50, 0)])
def test_default_levels_follow_the_image_width(width, levels):
    camera = dict(S.CAMERA, width=width, height=width * 2 // 3, finger_rects=[])
    assert OpticalFlowEstimator(camera=camera)._lk["maxLevel"] == levels
    fixed = OpticalFlowEstimator(camera=camera, config=OpticalFlowConfig(lk_levels=3))
    assert fixed._lk["maxLevel"] == 3


def test_a_turning_tape_is_followed_with_the_default_pyramid():
    """Simulated tape_b (an unknown object: a ring with a printed face), a combined slide and
    turn of 33 deg: measured rotation RMS error 4.7 deg by default, 16.3 deg with 3 levels."""
    from eval.experiments.tracking import reference_poses
    from eval.sim.catalog import load_catalog
    from eval.sim.config import preset
    from eval.sim.scene import simulate_sequence
    from fusion import se2

    seq = simulate_sequence(spec=load_catalog()["tape_b"], kind="combined", index=0,
                            seed=np.random.SeedSequence(0), cfg=preset("paper"))
    ref = reference_poses(seq)
    truth = se2.compose(ref, se2.inverse(ref[0])[None])[:, 2]

    def rot_rms(levels):
        est = OpticalFlowEstimator(camera=seq.meta["sensor"]["camera"],
                                   config=OpticalFlowConfig(lk_levels=levels))
        poses, _ = run(est, stamps=seq.stamps, camera=seq.camera)
        got = se2.compose(poses, se2.inverse(poses[0])[None])[:, 2]
        return float(np.degrees(np.sqrt(np.mean((got - truth) ** 2))))

    assert np.degrees(np.abs(truth).max()) > 25
    assert rot_rms(None) < 6.0 < 12.0 < rot_rms(3)


def test_a_negative_level_count_is_refused_naming_the_field():
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="lk_levels"):
        OpticalFlowConfig(lk_levels=-1)
