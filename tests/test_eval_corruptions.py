"""eval.corruptions: named, parametrised, seeded corruptions applied at evaluation time."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from eval import corruptions as C
from eval.errors import EvalError
from eval.sequence import Sequence


def _seq(name="s", t=60, value=128) -> Sequence:
    rng = np.random.default_rng(0)
    return Sequence(name=name, stamps=np.arange(t) / 15.0,
                    camera=np.full((t, 20, 30), value, np.uint8),
                    tactile=rng.integers(100, 156, (t, 40, 30), dtype=np.uint8),
                    ground_truth=np.zeros((t, 3)), meta={"object": "x"})


@pytest.mark.parametrize("text", ["camera:uniform_noise", "tactile:gaussian_noise(variance=400)",
                                  "camera:dead(value=-1,start=10)", "tactile:dropout(p=0.3)",
                                  "camera:occlusion(rate=0.1,length=5,size=0.5)"])
def test_every_kind_keeps_shape_dtype_and_is_seeded(text):
    seq = _seq()
    specs = C.parse(text)
    a = C.corrupt_sequence(seq, specs, seed=3)
    b = C.corrupt_sequence(seq, specs, seed=3)
    c = C.corrupt_sequence(seq, specs, seed=4)
    mod = specs[0].modality
    for s in (a, b, c):
        assert getattr(s, mod).shape == getattr(seq, mod).shape and getattr(s, mod).dtype == np.uint8
    np.testing.assert_array_equal(getattr(a, mod), getattr(b, mod))
    assert a.meta["corruption"] == [specs[0].label()]
    if specs[0].kind != "dead":  # dead is deterministic by design
        assert not np.array_equal(getattr(a, mod), getattr(c, mod))
    # the clean sequence is untouched, the other modality is shared
    other = "tactile" if mod == "camera" else "camera"
    assert getattr(a, other) is getattr(seq, other)
    assert "corruption" not in seq.meta


def test_gaussian_noise_has_the_requested_variance():
    seq = _seq(t=200)
    for var in (400.0, 500.0):
        out = C.corrupt_sequence(seq, C.parse(f"camera:gaussian_noise(variance={var})"), seed=0)
        diff = out.camera.astype(float) - seq.camera.astype(float)
        assert diff.mean() == pytest.approx(0.0, abs=0.2)
        assert diff.var() == pytest.approx(var + 1 / 12, rel=0.03)  # + rounding to integers
    assert C.tactile_noise(0) == ()


def test_uniform_dead_dropout_occlusion_statistics():
    seq = _seq(t=400)
    u = C.corrupt_sequence(seq, C.CONDITIONS["no_image"], seed=0).camera
    assert u.mean() == pytest.approx(127.5, abs=1.0) and u.min() == 0 and u.max() == 255
    d = C.corrupt_sequence(seq, C.parse("tactile:dead(start=7)"), seed=0).tactile
    assert np.all(d[7:] == seq.tactile[7]) and np.array_equal(d[:7], seq.tactile[:7])
    z = C.corrupt_sequence(seq, C.parse("tactile:dead(value=0)"), seed=0).tactile
    assert not z.any()
    drop = C.corrupt_sequence(seq, C.parse("camera:dropout(p=0.25)"), seed=0).camera
    assert np.mean(drop.reshape(len(drop), -1).max(1) == 0) == pytest.approx(0.25, abs=0.06)
    occ = C.corrupt_sequence(seq, C.parse("camera:occlusion(rate=0.05,length=10,size=0.5)"), seed=0).camera
    hit = (occ == 0).reshape(len(occ), -1).mean(1)
    assert 0 < np.mean(hit > 0) < 1
    assert hit.max() == pytest.approx(0.25, abs=0.03)  # a box of half of each side


def test_different_sequences_get_different_noise():
    a = C.corrupt_sequence(_seq("a"), C.CONDITIONS["no_tactile"], seed=0).tactile
    b = C.corrupt_sequence(_seq("b"), C.CONDITIONS["no_tactile"], seed=0).tactile
    assert not np.array_equal(a, b)


@settings(max_examples=40, deadline=None)
@given(st.sampled_from(C.MODALITIES), st.sampled_from(sorted(C.CORRUPTIONS)),
       st.dictionaries(st.sampled_from(["p", "variance", "rate"]), st.floats(0, 500), max_size=2))
def test_label_parses_back(modality, kind, params):
    spec = C.CorruptionSpec(modality, kind, params)
    (back,) = C.parse(spec.label())
    assert back.modality == modality and back.kind == kind
    assert back.params == pytest.approx({k: float(f"{v:g}") for k, v in params.items()})


def test_bad_specs_raise_clear_errors():
    with pytest.raises(EvalError, match="unknown kind 'blur'"):
        C.parse("camera:blur")
    with pytest.raises(EvalError, match="modality"):
        C.parse("lidar:dropout")
    with pytest.raises(EvalError, match="not k=number"):
        C.parse("camera:dropout(p=lots)")
    with pytest.raises(EvalError, match="MODALITY:KIND"):
        C.parse("dropout")
    with pytest.raises(EvalError, match="bad parameters"):
        C.corrupt_sequence(_seq(), C.parse("camera:dropout(q=1)"), seed=0)
    with pytest.raises(EvalError, match="variance must be >= 0"):
        C.corrupt_sequence(_seq(), (C.CorruptionSpec("camera", "gaussian_noise", {"variance": -1}),))
    no_cam = Sequence(name="n", stamps=np.arange(3.0), tactile=np.zeros((3, 4, 4), np.uint8))
    with pytest.raises(EvalError, match="needs camera"):
        C.corrupt_sequence(no_cam, C.CONDITIONS["no_image"])
    assert C.parse("") == ()
    assert len(C.parse("camera:uniform_noise + tactile:dropout(p=0.1)")) == 2
