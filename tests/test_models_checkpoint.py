"""Checkpoints: safetensors + config.json, atomic, bit-exact round trip."""

import json

import pytest

torch = pytest.importorskip("torch")

from tests.helpers import TINY  # noqa: E402
from training.models import (  # noqa: E402
    HTD,
    build_model,
    load_checkpoint,
    preset,
    save_checkpoint,
)
from training.models.htd import example_batch  # noqa: E402


@pytest.mark.parametrize("name", ["htd", "act_touch"])
def test_round_trip_is_bit_exact(tmp_path, name):
    torch.manual_seed(0)
    cfg = preset(name, **TINY)
    model = HTD(cfg)
    opt = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=0.1)
    batch = example_batch(model)
    _, loss, _ = model(batch)
    loss.backward()
    opt.step()
    model.ema_update()  # teacher now differs from its initialization
    extra = {"norm": {"proprio_body": [0.0, 1.0]}, "source": "test"}
    path = save_checkpoint(tmp_path / "ckpt", model, cfg, extra)
    assert sorted(p.name for p in path.iterdir()) == ["config.json", "model.safetensors"]
    loaded, cfg2, extra2 = load_checkpoint(path)
    assert cfg2 == cfg and extra2 == extra and not loaded.training
    model.eval()
    a, b = model.act(batch), loaded.act(batch)
    for k in a:
        assert torch.equal(a[k], b[k])
    pa, la, _ = model(batch)
    pb, lb, _ = loaded(batch)
    assert torch.equal(la, lb)
    for k in pa:
        assert torch.equal(pa[k], pb[k])


def test_overwrite_leaves_no_temp_dirs(tmp_path):
    cfg = preset("act", **TINY)
    save_checkpoint(tmp_path / "ckpt", HTD(cfg), cfg, {"step": 1})
    save_checkpoint(tmp_path / "ckpt", HTD(cfg), cfg, {"step": 2})
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt"]
    assert load_checkpoint(tmp_path / "ckpt")[2] == {"step": 2}


def test_bad_checkpoints_are_refused(tmp_path):
    cfg = preset("act", **TINY)
    model = HTD(cfg)
    with pytest.raises(ValueError, match="config"):
        save_checkpoint(tmp_path / "x", model, preset("act"), {})
    with pytest.raises(TypeError):
        save_checkpoint(tmp_path / "x", model, cfg, {"bad": object()})
    assert not (tmp_path / "x").exists()
    path = save_checkpoint(tmp_path / "ckpt", model, cfg, {})
    meta = json.loads((path / "config.json").read_text())
    meta["model"]["d_model"] = 64  # weights no longer fit the config
    (path / "config.json").write_text(json.dumps(meta))
    with pytest.raises(RuntimeError, match="size mismatch"):
        load_checkpoint(path)
    meta["model"]["widht"] = 3
    (path / "config.json").write_text(json.dumps(meta))
    with pytest.raises(KeyError, match="widht"):
        load_checkpoint(path)


@pytest.mark.parametrize("norm", ["frozen_bn", "group"])
def test_local_backbone_weights_are_loaded(tmp_path, norm):
    from safetensors.torch import save_file
    from torchvision.models import resnet18

    state = {k: v.contiguous() for k, v in resnet18(weights=None).state_dict().items()}
    save_file(state, tmp_path / "r18.safetensors")
    cfg = preset(
        "act", **TINY, backbone_norm=norm, backbone_weights=str(tmp_path / "r18.safetensors")
    )
    model = build_model(cfg)
    own = model.tokenizer.backbone.state_dict()
    assert torch.equal(own["conv1.weight"], state["conv1.weight"])
    assert torch.equal(own["bn1.weight"], state["bn1.weight"])
    # a checkpoint of it loads without the weights file
    (tmp_path / "r18.safetensors").unlink()
    loaded, _, _ = load_checkpoint(save_checkpoint(tmp_path / "ckpt", model, cfg))
    assert torch.equal(loaded.tokenizer.backbone.conv1.weight, state["conv1.weight"])
