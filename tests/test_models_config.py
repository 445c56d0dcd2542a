"""ModelConfig validation and presets."""

import json

import pytest

pytest.importorskip("torch")

from training.models.config import PRESETS, ModelConfig, preset  # noqa: E402


def test_defaults_follow_the_authors_model():
    c = ModelConfig()
    assert (c.d_model, c.n_heads, c.d_ffn, c.enc_layers, c.dec_layers) == (128, 16, 256, 4, 4)
    assert (c.tokens_head, c.tokens_wrist, c.tokens_proprio, c.latent_dim) == (16, 8, 4, 64)
    assert c.horizon == 60
    assert sum(c.action_dims.values()) == 18 + 4 + 3 + 126


def test_unknown_key_is_named():
    with pytest.raises(KeyError, match="hidden"):
        ModelConfig.from_dict({"hidden": 128})


@pytest.mark.parametrize(
    "key, value",
    [("d_model", "128"), ("d_model", True), ("touch_inputs", 1), ("cameras", ("head_left", 3))],
)
def test_wrong_types_are_rejected(key, value):
    with pytest.raises(TypeError, match=key):
        ModelConfig.from_dict({key: value})


@pytest.mark.parametrize(
    "kw",
    [
        {"trunk": "rnn"},
        {"d_model": 100, "n_heads": 16},
        {"cameras": ("head_left", "head_left")},
        {"cameras": ("belly",)},
        {"horizon": 0},
        {"dream_tactile": "latent", "touch_inputs": False},
        {"ema_decay": 1.0},
    ],
)
def test_bad_values_are_rejected(kw):
    with pytest.raises(ValueError):
        ModelConfig(**kw)


def test_float_accepts_int_and_json_round_trip():
    c = ModelConfig(lambda_force=2, image_hw=[64, 80])  # type: ignore[arg-type]
    assert c.lambda_force == 2.0 and isinstance(c.lambda_force, float)
    assert c.image_hw == (64, 80)
    again = ModelConfig.from_dict(json.loads(json.dumps(c.to_dict())))
    assert again == c


def test_presets_are_fresh_and_unknown_names_listed():
    assert set(PRESETS) == {
        "act",
        "act_touch",
        "htd_no_touch_td",
        "htd_no_td",
        "htd_dream_raw",
        "htd",
    }
    assert preset("htd", horizon=8).horizon == 8
    assert preset("htd").horizon == 60
    with pytest.raises(KeyError, match="htd_dream_raw"):
        preset("htd_full")
    act = preset("act")
    assert (act.trunk, act.tokenizer, act.readout, act.touch_inputs) == (
        "decoder_only",
        "flat",
        "chunk",
        False,
    )
    assert not act.dreams and preset("act_touch").touch_inputs
    assert preset("htd_dream_raw").dream_tactile == "raw"
