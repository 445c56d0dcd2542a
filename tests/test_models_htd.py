"""The policy network: every preset, inference without dreams, EMA teacher, learning."""

import pytest

torch = pytest.importorskip("torch")

from tests.helpers import TINY  # noqa: E402
from training.models import HTD, PRESETS, preset  # noqa: E402
from training.models.ema import ema_update_  # noqa: E402
from training.models.htd import example_batch, example_obs  # noqa: E402

TOUCH_KEYS = {"tactile", "hand_force"}


@pytest.fixture(autouse=True)
def _threads():
    torch.set_num_threads(2)
    torch.manual_seed(0)


def tiny(name: str, **kw) -> HTD:
    return HTD(preset(name, **{**TINY, **kw}))


@pytest.mark.parametrize("name", PRESETS)
def test_preset_forward_backward(name):
    model = tiny(name)
    batch = example_batch(model, batch=2, pad_last=1)
    if not model.config.touch_inputs:
        for k in TOUCH_KEYS:
            batch.pop(k, None)
    pred, loss, terms = model(batch)
    assert loss is not None and torch.isfinite(loss)
    loss.backward()
    H = model.config.horizon
    for k, n in model.config.action_dims.items():
        assert pred[k].shape == (2, H, n)
    assert ("force" in terms) == model.config.dream_force
    assert ("tactile" in terms) == (model.config.dream_tactile != "none")
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)


@pytest.mark.parametrize("name", ["act", "htd_no_touch_td"])
def test_no_touch_presets_neither_need_nor_have_touch(name):
    model = tiny(name)
    assert TOUCH_KEYS.isdisjoint(model.input_keys)
    assert not any("tactile" in n or "hand_force" in n for n, _ in model.named_parameters())
    obs = {k: v for k, v in example_obs(model).items() if k not in TOUCH_KEYS}
    assert set(model.act(obs)) == set(model.config.action_dims)


def test_touch_presets_require_touch():
    model = tiny("htd_no_td")
    obs = example_obs(model)
    obs.pop("tactile")
    with pytest.raises(KeyError, match="tactile"):
        model.act(obs)


@pytest.mark.parametrize("name", ["htd", "htd_dream_raw"])
def test_act_does_not_run_dream_heads(name):
    model = tiny(name).train()
    called = []
    dream_modules = [*model.dreams.values()] + ([model.teacher] if model.teacher else [])
    for m in dream_modules:
        m.register_forward_hook(lambda *_: called.append(1))
    chunks = model.act(example_obs(model))
    assert called == [] and model.training  # mode restored
    assert set(chunks) == set(model.config.action_dims)
    assert all(not v.requires_grad for v in chunks.values())
    model(example_batch(model))
    assert len(called) == len(dream_modules)


def test_act_matches_forward_in_eval():
    model = tiny("htd").eval()
    batch = example_batch(model)
    pred, _, _ = model(batch)
    chunks = model.act(batch)
    for k, v in chunks.items():
        torch.testing.assert_close(v, pred[k])


def test_ema_update_math():
    student, teacher = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)
    s0, t0 = student.weight.detach().clone(), teacher.weight.detach().clone()
    ema_update_(teacher, student, 0.9)
    torch.testing.assert_close(teacher.weight, 0.9 * t0 + 0.1 * s0)
    ema_update_(teacher, student, 0.0)
    assert torch.equal(teacher.weight, s0)


def test_teacher_gets_no_gradient_and_tracks_student():
    model = tiny("htd", ema_decay=0.5)
    assert model.tokenizer.tactile is not None and model.teacher is not None
    student, teacher = model.tokenizer.tactile.encoder, model.teacher
    assert all(not p.requires_grad for p in teacher.parameters())
    for ps, pt in zip(student.parameters(), teacher.parameters(), strict=True):
        assert torch.equal(ps, pt)  # theta_T = theta at initialization
    pred, loss, _ = model(example_batch(model))
    target = pred["future_tactile_latent_target"]
    assert not target.requires_grad and target.shape == (2, 3, 12, 8)
    loss.backward()
    assert all(p.grad is None for p in teacher.parameters())
    assert any(p.grad is not None for p in student.parameters())
    before = [p.detach().clone() for p in teacher.parameters()]
    with torch.no_grad():
        for p in student.parameters():
            p.add_(1.0)
    model.ema_update()
    for b, ps, pt in zip(before, student.parameters(), teacher.parameters(), strict=True):
        torch.testing.assert_close(pt, 0.5 * b + 0.5 * ps)


@pytest.mark.parametrize("name", ["htd", "act"])
def test_a_few_steps_lower_the_loss(name):
    model = tiny(name)
    batch = example_batch(model, batch=2)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=3e-3)
    losses = []
    for _ in range(15):
        _, loss, _ = model(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        model.ema_update()
        losses.append(loss.item())
    assert losses[-1] < 0.85 * losses[0]


def test_wrong_image_size_and_partial_targets_are_refused():
    model = tiny("htd")
    batch = example_batch(model)
    batch.pop("future_force")
    with pytest.raises(KeyError, match="future_force"):
        model(batch)
    obs = example_obs(model)
    obs["head_left"] = torch.rand(1, 3, 40, 32)
    with pytest.raises(ValueError, match="head_left"):
        model.act(obs)
    _, loss, terms = model(example_obs(model))
    assert loss is None and terms == {}
