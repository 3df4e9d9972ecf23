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


def _valid_params(kind: str):
    """Hypothesis strategy: parameters of ``kind`` inside their ranges (the required ones always)."""
    table = C.PARAMETERS[kind]

    def value(param):
        hi = min(param.upper(), 1000.0)
        if param.integer:
            return st.integers(int(param.lo), int(hi)).map(float)
        return st.floats(param.lo, hi, exclude_min=param.open_lo)

    required = {k: value(p) for k, p in table.items() if p.required}
    optional = {k: value(p) for k, p in table.items() if not p.required}
    return st.fixed_dictionaries(required, optional=optional)


@settings(max_examples=40, deadline=None)
@given(st.sampled_from(C.MODALITIES), st.sampled_from(sorted(C.CORRUPTIONS)).flatmap(
    lambda kind: st.tuples(st.just(kind), _valid_params(kind))))
def test_label_parses_back(modality, kind_params):
    kind, params = kind_params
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
    with pytest.raises(EvalError, match=r"unknown parameter 'q' \(dropout takes p, value\)"):
        C.parse("camera:dropout(q=1)")
    with pytest.raises(EvalError, match="gaussian_noise: parameter variance=-1 is out of range"):
        C.CorruptionSpec("camera", "gaussian_noise", {"variance": -1})
    with pytest.raises(EvalError, match="variance must be >= 0"):  # the function checks too
        C.CORRUPTIONS["gaussian_noise"](np.zeros((2, 3, 3), np.uint8), None, variance=-1)
    no_cam = Sequence(name="n", stamps=np.arange(3.0), tactile=np.zeros((3, 4, 4), np.uint8))
    with pytest.raises(EvalError, match="needs camera"):
        C.corrupt_sequence(no_cam, C.CONDITIONS["no_image"])
    assert C.parse("") == ()
    assert len(C.parse("camera:uniform_noise + tactile:dropout(p=0.1)")) == 2


def test_every_parameter_has_a_range_matching_its_function():
    import inspect

    assert set(C.PARAMETERS) == set(C.CORRUPTIONS)
    for kind, fn in C.CORRUPTIONS.items():
        sig = inspect.signature(fn).parameters
        keywords = {k: p for k, p in sig.items() if p.kind is p.KEYWORD_ONLY}
        assert set(keywords) == set(C.PARAMETERS[kind]), kind
        for key, param in C.PARAMETERS[kind].items():
            has_default = keywords[key].default is not inspect.Parameter.empty
            assert param.required is not has_default, (kind, key)
            if has_default:
                assert param.holds(float(keywords[key].default)), (kind, key)  # defaults are valid


OUT_OF_RANGE = [  # (spec, parameter, expected range): one of each kind of range
    ("tactile:dropout(p=1e300)", "p=1e+300", "[0, 1] (a probability)"),
    ("tactile:dropout(p=nan)", "p=nan", "[0, 1]"),
    ("camera:dropout(p=-0.1)", "p=-0.1", "[0, 1]"),
    ("camera:dropout(value=256)", "value=256", "an integer in [0, 255]"),
    ("tactile:gaussian_noise(variance=inf)", "variance=inf", "[0, 65025]"),
    ("tactile:gaussian_noise(variance=1e9)", "variance=1e+09", "[0, 65025]"),
    ("camera:occlusion(length=0)", "length=0", "an integer in [1, 200000] (steps)"),
    ("camera:occlusion(length=2.5)", "length=2.5", "an integer in [1, 200000]"),
    ("camera:occlusion(size=0)", "size=0", "(0, 1]"),
    ("camera:occlusion(rate=2)", "rate=2", "[0, 1]"),
    ("camera:dead(value=-2)", "value=-2", "[-1, 255]"),
    ("camera:dead(start=1e12)", "start=1e+12", "[0, 200000]"),
    ("camera:blackout(at=1.5)", "at=1.5", "[0, 1] (a fraction of the sequence)"),
    ("tactile:contact_lost(sigma=-inf)", "sigma=-inf", "(0, 10]"),
    ("camera:defocus(sigma=1e6)", "sigma=1e+06", "(0, 256] (pixels)"),
]


@pytest.mark.parametrize("text,param,expected", OUT_OF_RANGE, ids=[c[0] for c in OUT_OF_RANGE])
def test_out_of_range_parameters_are_refused_naming_the_range(text, param, expected):
    kind = text.split("(")[0]
    with pytest.raises(EvalError) as info:
        C.parse(text)
    msg = str(info.value)
    assert msg.startswith(f"corruption {kind}: parameter {param} is out of range, expected ")
    assert expected in msg and "\n" not in msg


def test_a_required_parameter_and_a_raised_step_bound(monkeypatch):
    with pytest.raises(EvalError, match="parameter variance is required"):
        C.parse("tactile:gaussian_noise")
    with pytest.raises(EvalError, match="not a number"):
        C.CorruptionSpec("camera", "dropout", {"p": "0.5"})
    monkeypatch.setenv("INHAND_MAX_STEPS", "1e6")  # the step bound is the overridable max_steps
    assert C.parse("camera:dead(start=500000)")[0].params == {"start": 500000.0}
    from eval.experiments.robustness import SCENARIOS

    assert all(isinstance(C.parse(spec), tuple) for spec in SCENARIOS.values())  # shipped specs are in range


def test_eval_names_the_scenario_and_writes_nothing(tmp_path, capsys):
    from eval.cli import main

    out = tmp_path / "o"
    assert main(["eval", str(tmp_path), "--out", str(out), "--scenario", "drop=tactile:dropout(p=1e300)"]) == 1
    err = capsys.readouterr().err.strip()
    assert err == ("inhand: error: --scenario 'drop': corruption tactile:dropout: parameter p=1e+300 "
                   "is out of range, expected a number in [0, 1] (a probability)")
    assert not out.exists()
