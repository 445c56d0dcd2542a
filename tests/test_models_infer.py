"""The deployment fast path (`training.models.Actor`) and the SDPA attention layers."""

import pytest

torch = pytest.importorskip("torch")

from torch import nn  # noqa: E402

from tests.helpers import TINY  # noqa: E402
from training.models import HTD, Actor, preset  # noqa: E402
from training.models.htd import example_obs  # noqa: E402
from training.models.infer import (  # noqa: E402
    Bf16Backbone,
    ConstQueryCrossAttention,
    ConstQueryDecoderLayer,
)
from training.models.layers import Attention, DecoderLayer, EncoderLayer, Stack  # noqa: E402


@pytest.fixture(autouse=True)
def _threads():
    torch.set_num_threads(1)
    torch.manual_seed(0)


def tiny(name: str, **kw) -> HTD:
    return HTD(preset(name, **{**TINY, **kw})).eval()


def test_layers_equal_the_torch_modules_they_replace():
    """Same parameter names, same function as nn.Transformer* / nn.MultiheadAttention, so
    state dicts of either load into the other."""
    d, h, f = 32, 4, 64
    kw = dict(activation="gelu", batch_first=True, norm_first=True)
    ref_enc = nn.TransformerEncoder(
        nn.TransformerEncoderLayer(d, h, f, 0.1, **kw), 2, norm=nn.LayerNorm(d),
        enable_nested_tensor=False,
    )  # fmt: skip
    ref_dec = nn.TransformerDecoder(nn.TransformerDecoderLayer(d, h, f, 0.1, **kw), 2,
                                    norm=nn.LayerNorm(d))  # fmt: skip
    ref_mha = nn.MultiheadAttention(d, h, batch_first=True)
    enc = Stack([EncoderLayer(d, h, f, 0.1) for _ in range(2)], d)
    dec = Stack([DecoderLayer(d, h, f, 0.1) for _ in range(2)], d)
    att = Attention(d, h)
    for ours, ref in ((enc, ref_enc), (dec, ref_dec), (att, ref_mha)):
        ours.load_state_dict(ref.state_dict(), strict=True)
        ours.eval(), ref.eval()
    x, q = torch.randn(3, 7, d), torch.randn(3, 5, d)
    for ctx in (torch.enable_grad(), torch.inference_mode()):
        with ctx:
            torch.testing.assert_close(enc(x), ref_enc(x))
            torch.testing.assert_close(dec(q, x), ref_dec(q, x))
            torch.testing.assert_close(att(q, x), ref_mha(q, x, x, need_weights=False)[0])
            torch.testing.assert_close(att(x), ref_mha(x, x, x, need_weights=False)[0])


@pytest.mark.parametrize("name", ["htd", "act_touch"])
def test_float32_actor_is_the_model(name):
    model = tiny(name)
    actor = Actor(model, backbone_bf16=False)
    assert actor.traced is not None
    obs = example_obs(model)
    want, got = model.act(obs), actor(obs)
    assert list(got) == list(want)
    for k in want:
        torch.testing.assert_close(got[k], want[k], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("stages", [2, 3])
def test_cnn_backbone_has_the_resnet_cut_shape(stages):
    """backbone="cnn" gives the same feature map (channels, stride) as the ResNet-18 cut
    it replaces, with fewer parameters, and runs through the deployment path."""
    models = {b: tiny("htd", image_hw=(48, 64), backbone_stages=stages, backbone=b)
              for b in ("resnet18", "cnn")}  # fmt: skip
    x = torch.rand(2, 3, 48, 64)
    with torch.inference_mode():
        a, b = (models[k].tokenizer.backbone(x) for k in ("resnet18", "cnn"))
    assert a.shape == b.shape == (2, 64 * 2 ** (stages - 1), 48 >> stages + 1, 64 >> stages + 1)
    count = {
        k: sum(p.numel() for p in m.tokenizer.backbone.parameters()) for k, m in models.items()
    }
    assert count["cnn"] < count["resnet18"] / 2
    model = models["cnn"]
    obs = example_obs(model)
    want, got = model.act(obs), Actor(model, backbone_bf16=False)(obs)
    for k in want:
        torch.testing.assert_close(got[k], want[k], rtol=1e-4, atol=1e-5)


def test_cnn_backbone_refuses_imagenet_settings():
    for bad in (dict(backbone_norm="frozen_bn"), dict(backbone_weights="r18.safetensors")):
        with pytest.raises(ValueError, match="backbone='cnn'"):
            preset("htd", backbone="cnn", **bad)
    with pytest.raises(ValueError, match="valid: resnet18, cnn"):
        preset("htd", backbone="vit")


@pytest.mark.parametrize("name", ["htd", "act"])
def test_bf16_backbone_stays_close(name):
    model = tiny(name, image_hw=(48, 64), backbone_stages=2)
    obs = example_obs(model)
    want = model.act(obs)
    got = Actor(model, backbone_bf16=True)(obs)
    for k in want:
        rel = (got[k] - want[k]).norm() / want[k].norm()
        assert rel < 0.02, (k, float(rel))
    bb = model.tokenizer.backbone
    x = torch.rand(2, 3, 48, 64)
    with torch.inference_mode():
        a, b = bb(x), Bf16Backbone(bb)(x)
    assert b.dtype == torch.float32 and ((a - b).norm() / a.norm()) < 0.02


def test_actor_is_a_snapshot_without_dream_heads():
    model = tiny("htd")
    actor = Actor(model, backbone_bf16=False)
    assert len(actor.model.dreams) == 0 and actor.model.teacher is None
    folded = [type(m) for m in actor.model.modules()]
    # 7 slot tokenizers + 4 action experts; the first decoder layer
    assert folded.count(ConstQueryCrossAttention) == 11
    assert folded.count(ConstQueryDecoderLayer) == 1
    assert len(model.dreams) > 0 and model.teacher is not None  # the model is untouched
    obs = example_obs(model)
    before = actor(obs)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
    after = actor(obs)
    for k in before:
        assert torch.equal(before[k], after[k])


def test_other_batch_sizes_and_bad_inputs_run_eagerly():
    model = tiny("htd")
    actor = Actor(model, backbone_bf16=False)
    obs2 = example_obs(model, batch=2)
    want = model.act(obs2)
    got = actor(obs2)
    for k in want:
        assert got[k].shape[0] == 2
        torch.testing.assert_close(got[k], want[k], rtol=1e-4, atol=1e-5)
    obs = example_obs(model)
    obs.pop("tactile")
    with pytest.raises(KeyError, match="tactile"):
        actor(obs)
    obs = example_obs(model)
    obs["head_left"] = torch.rand(1, 3, 40, 32)
    with pytest.raises(ValueError, match="head_left"):
        actor(obs)


def test_eager_actor_without_jit():
    model = tiny("htd_no_touch_td")
    actor = Actor(model, jit=False, backbone_bf16=False)
    assert actor.traced is None
    obs = example_obs(model)
    want = model.act(obs)
    for k, v in actor(obs).items():
        torch.testing.assert_close(v, want[k])
