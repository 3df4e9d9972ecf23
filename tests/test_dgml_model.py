"""DGML network: every layer's shape and the parameter count of the paper preset, variants,
streaming step vs sequence forward, the two sequence modes."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from dgml.errors import DGMLError  # noqa: E402
from dgml.model import VARIANTS, ModelConfig, build_model, count_parameters  # noqa: E402
from dgml.presets import PRESETS, Preset, get_preset  # noqa: E402


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)
    torch.manual_seed(0)


def _shapes(cnn, hw):
    shapes = []
    hooks = [m.register_forward_hook(lambda m, i, o: shapes.append((type(m).__name__,
                                                                    tuple(o.shape[1:]))))
             for m in cnn.layers]
    with torch.no_grad():
        cnn(torch.zeros(1, 1, *hw))
    for h in hooks:
        h.remove()
    return shapes


def _expected(h, w):
    """The paper's table: 2x(conv, BN, ReLU), pool 4, 2x(...), pool 2, 2x(...), pool 2."""
    out = []
    for pool in (4, 2, 2):
        out += [("Conv2d", (32, h, w)), ("BatchNorm2d", (32, h, w)), ("ReLU", (32, h, w))] * 2
        h, w = h // pool, w // pool
        out.append(("AvgPool2d", (32, h, w)))
    return out


def test_paper_preset_layer_shapes():
    model = build_model(ModelConfig(get_preset("paper"), variant="dgml"))
    assert _shapes(model.cnn_img, (80, 120)) == _expected(80, 120)
    assert _shapes(model.cnn_tac, (160, 120)) == _expected(160, 120)
    assert _shapes(model.cnn_img, (80, 120))[-1][1] == (32, 5, 7)  # 1120 features
    assert _shapes(model.cnn_tac, (160, 120))[-1][1] == (32, 10, 7)  # 2240 features
    assert (model.fc_img.in_features, model.fc_img.out_features) == (1120, 1)
    assert (model.fc_tac.in_features, model.fc_tac.out_features) == (2240, 1)
    assert (model.lstm.input_size, model.lstm.hidden_size) == (3360, 170)
    assert (model.fc_out.in_features, model.fc_out.out_features) == (170, 3)
    for conv in [m for m in model.modules() if isinstance(m, torch.nn.Conv2d)]:
        assert conv.kernel_size == (3, 3) and conv.stride == (1, 1) and conv.padding == (1, 1)


def test_paper_preset_parameter_count():
    cnn = (1 * 9 * 32 + 32 + 2 * 32) + 5 * (32 * 9 * 32 + 32 + 2 * 32)  # conv + BN affine
    gate = (1120 + 1) + (2240 + 1)
    lstm = 4 * 170 * (3360 + 170 + 2)  # torch keeps two bias vectors
    fc = 170 * 3 + 3
    counts = {v: count_parameters(build_model(ModelConfig(get_preset("paper"), variant=v)))
              for v in VARIANTS}
    assert counts["dgml"] == 2 * cnn + gate + lstm + fc == 2_499_523
    assert counts["nogate"] == 2_499_523 - gate
    assert counts["image"] == cnn + 4 * 170 * (1120 + 172) + fc
    assert counts["tactile"] == cnn + 4 * 170 * (2240 + 172) + fc


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_preset_feature_counts_match_the_network(name):
    p = PRESETS[name]
    model = build_model(ModelConfig(p, variant="nogate"))
    c_in = 2 if p.motion_input else 1  # motion presets: frame + frame difference
    with torch.no_grad():
        n_img = model.cnn_img(torch.zeros(1, c_in, *p.camera_hw)).shape[1]
        n_tac = model.cnn_tac(torch.zeros(1, c_in, *p.tactile_hw)).shape[1]
    assert (n_img, n_tac) == (p.features("camera"), p.features("tactile"))
    assert model.lstm.input_size == n_img + n_tac
    assert Preset.from_dict(p.to_dict()) == p


def _inputs(p, b=2, t=7):
    g = torch.Generator().manual_seed(1)
    return (torch.randint(0, 256, (b, t, *p.camera_hw), generator=g, dtype=torch.uint8),
            torch.randint(0, 256, (b, t, *p.tactile_hw), generator=g, dtype=torch.uint8))


@pytest.mark.parametrize("variant", VARIANTS)
def test_variants_outputs_and_gate_values(variant):
    p = get_preset("tiny")
    model = build_model(ModelConfig(p, variant=variant)).eval()
    cam, tac = _inputs(p)
    out, alpha, beta, (h, c) = model(cam if variant != "tactile" else None,
                                     tac if variant != "image" else None)
    assert out.shape == (2, 7, 3) and alpha.shape == beta.shape == (2, 7)
    assert h.shape == c.shape == (1, 2, p.hidden)
    expected = {"image": (1.0, 0.0), "tactile": (0.0, 1.0), "nogate": (1.0, 1.0)}
    if variant in expected:
        assert torch.all(alpha == expected[variant][0]) and torch.all(beta == expected[variant][1])
    else:
        assert torch.all((alpha > 0) & (alpha < 1))
        torch.testing.assert_close(alpha + beta, torch.ones_like(alpha))
    n_in = {"image": p.features("camera"), "tactile": p.features("tactile")}
    assert model.lstm.input_size == n_in.get(variant, p.features("camera") + p.features("tactile"))


@pytest.mark.parametrize("mode,gate_norm", [("paper", False), ("windowed", False),
                                            ("windowed", True)])
def test_streaming_step_matches_sequence_forward(mode, gate_norm):
    p = get_preset("tiny")
    model = build_model(ModelConfig(p, variant="dgml", mode=mode, window=3,
                                    gate_norm=gate_norm)).eval()
    model.set_normalisation(input_mean=(100.0, 80.0), input_std=(50.0, 40.0),
                            target_scale=(2.0, 3.0, 0.1))
    cam, tac = _inputs(p, t=8)
    with torch.no_grad():
        out, alpha, _, _ = model(cam, tac)
        state, steps, alphas = model.initial_state(2), [], []
        for t in range(8):
            if mode == "windowed" and t % 3 == 0:
                state = model.initial_state(2)
            o, a, _, state = model.step(cam[:, t], tac[:, t], state)
            steps.append(o)
            alphas.append(a)
    torch.testing.assert_close(torch.stack(steps, 1), out, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(torch.stack(alphas, 1), alpha)


def test_windowed_mode_resets_state_every_window():
    p = get_preset("tiny")
    model = build_model(ModelConfig(p, variant="dgml", mode="windowed", window=4)).eval()
    cam, tac = _inputs(p, t=8)
    with torch.no_grad():
        whole = model(cam, tac)[0]
        second = model(cam[:, 4:], tac[:, 4:])[0]
        paper = build_model(ModelConfig(p, mode="paper", window=4))
        paper.load_state_dict(model.state_dict())
        carried = paper.eval()(cam, tac)[0]
    torch.testing.assert_close(whole[:, 4:], second)
    assert not torch.allclose(carried[:, 4:], second)


def test_normalisation_travels_in_the_state_dict():
    p = get_preset("tiny")
    a = build_model(ModelConfig(p))
    a.set_normalisation(input_mean=(1.0, 2.0), input_std=(3.0, 4.0), target_scale=(5.0, 6.0, 0.5))
    b = build_model(ModelConfig.from_dict(a.config.to_dict()))
    b.load_state_dict(a.state_dict())
    assert b.target_scale.tolist() == [5.0, 6.0, 0.5] and b.input_std.tolist() == [3.0, 4.0]


def test_bad_names_give_clear_errors():
    with pytest.raises(DGMLError, match="variant"):
        ModelConfig(get_preset("tiny"), variant="both")
    with pytest.raises(DGMLError, match="mode"):
        ModelConfig(get_preset("tiny"), mode="sometimes")
    with pytest.raises(DGMLError, match="unknown preset 'huge'"):
        get_preset("huge")



class _Fixed(torch.nn.Module):
    """Stands in for a CNN: returns fixed features times ``scale`` for every frame."""

    def __init__(self, feats):
        super().__init__()
        self.feats, self.scale = feats, 1.0

    def forward(self, x):
        return self.scale * self.feats.expand(x.shape[0], -1)


def test_gate_norm_makes_the_gate_blind_to_feature_scale():
    """With ``gate_norm`` the gate sees layer-normalised features, so scaling the image
    features (as out-of-distribution inputs do) leaves alpha unchanged; without it alpha moves."""
    p = get_preset("tiny")
    g = torch.Generator().manual_seed(0)
    cam, tac = _inputs(p, b=1, t=1)
    alphas = {}
    for norm in (False, True):
        m = build_model(ModelConfig(p, gate_norm=norm)).eval()
        m.cnn_img = _Fixed(torch.rand(1, p.features("camera"), generator=g))
        m.cnn_tac = _Fixed(torch.rand(1, p.features("tactile"), generator=g))
        with torch.no_grad():
            m.fc_img.weight.fill_(0.05)
            a1 = m.fuse(cam[:, 0], tac[:, 0])[1]
            m.cnn_img.scale = 10.0
            a10 = m.fuse(cam[:, 0], tac[:, 0])[1]
        alphas[norm] = (a1, a10)
    assert not torch.allclose(*alphas[False])
    torch.testing.assert_close(*alphas[True])
