"""The deployment fast path: `Actor(model)(obs)` gives what `model.act(obs)` gives, faster.

The policy service and `bench_inference` both run this; measured choices are in
docs/models.md ("Latency"):

- **Snapshot.** The actor holds a deep copy of the model in eval mode, without dream
  experts and teacher (they never run at inference). Later changes to `model` do not reach
  it: build a new Actor after loading new weights.
- **Constant queries folded.** What depends only on learned queries (the LayerNorm and
  query projection of every slot tokenizer and readout, the first decoder layer's
  self-attention over the trunk's queries) is computed once, at build time.
- **bf16 backbone** (`backbone_bf16`, default: where the CPU has native bf16, AMX or
  AVX512-BF16). The ResNet convolutions run in bfloat16, channels-last (~1.7x faster on
  this CPU). The ImageNet normalization before and everything after the backbone stay
  float32. The backbone features differ from float32 by ~0.7% (relative norm), the
  actions by ~0.1-0.2%. CUDA training under bf16 autocast sees the same rounding.
- **TorchScript** (`jit`). The act graph is traced at the given batch size. At
  batch 1 the model is per-op overhead more than FLOPs: tracing removes the Python side
  (~5 ms of ~22 ms at 1 thread), and a traced call runs without the GIL, so a busy Python
  thread (the policy's checkpoint loader) does not stretch it. The trace is checked against
  the eager snapshot when it is built. torch.jit is deprecated upstream but works in the
  pinned torch; `jit=False`, or a failed trace, runs the eager snapshot.
- Inputs whose shapes or dtypes differ from the traced ones (another batch size) run the
  eager snapshot, which also raises the model's own errors for wrong inputs. A model on a
  GPU gets neither choice (they were measured on CPU only): the actor is its eager snapshot.
- **Refit** (`refit(model)`): the weights of another model of the same config go into the
  snapshot in place. The trace is not frozen (freezing would bake the weights into the
  graph as constants; unfrozen it reads the snapshot's parameters, ~1-3 % slower), so it
  runs the new weights at once: a hot swap builds no trace (~2 s of CPU that would compete
  with the running policy) and keeps the graph the profiling executor already optimized.
"""

from __future__ import annotations

import copy
import logging
import sys
import warnings
from collections.abc import Mapping
from functools import cache
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .htd import HTD, example_obs
from .layers import CrossAttention, DecoderLayer, Readout
from .tokenizers import ImageBackbone, SlotTokenizer

log = logging.getLogger("htd.models")


@cache
def bf16_native() -> bool:
    """Whether this CPU has native bfloat16 matrix instructions (AMX-BF16 or AVX512-BF16)."""
    if not torch.ops.mkldnn._is_mkldnn_bf16_supported():
        return False
    if sys.platform != "linux":
        return False
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    flags = next((line.split(":", 1)[1].split() for line in text.splitlines()
                  if line.startswith("flags")), [])  # fmt: skip
    return "amx_bf16" in flags or "avx512_bf16" in flags


class _Float32GroupNorm(nn.Module):
    """GroupNorm of a bfloat16 tensor computed in float32 (torch's channels-last bf16
    GroupNorm kernel is ~5x slower than the float32 one at layer1's 15x20 maps)."""

    def __init__(self, gn: nn.GroupNorm) -> None:
        super().__init__()
        self.groups, self.eps = gn.num_groups, gn.eps
        self.weight = nn.Parameter(gn.weight.detach().float(), requires_grad=False)
        self.bias = nn.Parameter(gn.bias.detach().float(), requires_grad=False)

    def forward(self, x: Tensor) -> Tensor:
        y = F.group_norm(x.float(), self.groups, self.weight, self.bias, self.eps)
        return y.to(x.dtype)


class Bf16Backbone(nn.Module):
    """A bfloat16 copy of an ImageBackbone: float32 images in, float32 features out; the
    convolutions run in bf16, the normalizations in float32."""

    def __init__(self, backbone: ImageBackbone) -> None:
        super().__init__()
        self.net = copy.deepcopy(backbone).to(torch.bfloat16)
        self.net.mean, self.net.std = backbone.mean.clone(), backbone.std.clone()  # float32
        for mod in list(self.net.modules()):
            for name, child in list(mod.named_children()):
                if isinstance(child, nn.GroupNorm):
                    setattr(mod, name, _Float32GroupNorm(child))
        self.out_channels = backbone.out_channels

    def forward(self, x: Tensor) -> Tensor:
        return self.net.features(self.net.normalize(x).to(torch.bfloat16)).float()


class ConstQueryCrossAttention(nn.Module):
    """A CrossAttention block whose queries are learned constants (slot tokenizers and
    readouts): their LayerNorm and query projection are computed once."""

    q: Tensor
    qh: Tensor

    def __init__(self, block: CrossAttention, queries: Tensor) -> None:
        super().__init__()
        self.block = block
        q = queries.detach()[None]  # (1, n, d)
        self.register_buffer("q", q.clone())
        self.register_buffer("qh", block.attn.project_q(block.ln_q(q)).detach().clone())

    def forward(self, q: Tensor, kv: Tensor) -> Tensor:  # q: the same constant queries
        b = self.block
        qh = self.qh.expand(kv.shape[0], -1, -1, -1)
        x = self.q + b.attn.attend(qh, b.ln_kv(kv))  # (B, n, d)
        return x + b.ffn(b.ln_ffn(x))


class ConstQueryDecoderLayer(nn.Module):
    """The first decoder layer, whose input is the trunk's learned queries: its
    self-attention block and its cross-attention query projection are computed once."""

    x: Tensor
    qh: Tensor

    def __init__(self, layer: DecoderLayer, queries: Tensor) -> None:
        super().__init__()
        self.layer = layer
        q = queries.detach()[None]  # (1, Q, d)
        x = q + layer.self_attn(layer.norm1(q))
        self.register_buffer("x", x.detach().clone())
        self.register_buffer("qh", layer.multihead_attn.project_q(layer.norm2(x)).detach().clone())

    def forward(self, x: Tensor, memory: Tensor) -> Tensor:  # x: the same constant queries
        la = self.layer
        qh = self.qh.expand(memory.shape[0], -1, -1, -1)
        x = self.x + la.multihead_attn.attend(qh, memory)  # (B, Q, d)
        return x + la.linear2(F.gelu(la.linear1(la.norm3(x))))


@torch.no_grad()
def fold_constant_queries(model: HTD) -> None:
    """In place, for an eval-mode model that will not be trained again: precompute what
    depends only on learned queries (see the two classes above)."""
    assert not model.training
    for mod in list(model.modules()):
        if isinstance(mod, SlotTokenizer):
            mod.block = ConstQueryCrossAttention(mod.block, mod.slots.weight)  # type: ignore[assignment]
        elif isinstance(mod, Readout):
            mod.block = ConstQueryCrossAttention(mod.block, mod.queries.weight)  # type: ignore[assignment]
    dec = model.trunk.decoder
    if dec is not None:
        first = dec.layers[0]
        assert isinstance(first, DecoderLayer)
        dec.layers[0] = ConstQueryDecoderLayer(first, model.trunk.queries.weight)


class _Positional(nn.Module):
    """action_chunks with positional tensor inputs and a tuple output (what trace takes)."""

    def __init__(self, model: HTD) -> None:
        super().__init__()
        self.model = model
        self.keys = model.input_keys

    def forward(self, *xs: Tensor) -> tuple[Tensor, ...]:
        out = self.model.action_chunks(dict(zip(self.keys, xs, strict=True)))
        return tuple(out.values())


class Actor:
    """Batch-`batch` inference of a snapshot of `model` (see the module docstring)."""

    def __init__(
        self,
        model: HTD,
        *,
        backbone_bf16: bool | None = None,
        jit: bool = True,
        batch: int = 1,
        warmup: int = 3,
    ) -> None:
        on_cpu = all(p.device.type == "cpu" for p in model.parameters())
        if not on_cpu:  # the choices below were measured on CPU only
            backbone_bf16, jit = False, False
        self.backbone_bf16 = bf16_native() if backbone_bf16 is None else backbone_bf16
        self.warmup, self.batch = warmup, batch
        snap = self._snapshot(model)
        self.model = snap
        self.input_keys = snap.input_keys
        self.action_keys = tuple(snap.config.action_dims)
        example = example_obs(snap, batch)
        self._shapes = {k: (v.shape, v.dtype) for k, v in example.items()}
        self.traced: torch.jit.ScriptModule | None = None
        self._refittable = True  # the eager snapshot always is; a trace is checked in _trace
        if jit:
            try:
                self.traced = self._trace(example, warmup)
            except Exception as e:  # a model this torch cannot trace still runs, eagerly
                log.warning("TorchScript trace failed, running eagerly: %s", e)

    def _snapshot(self, model: HTD) -> HTD:
        """An eval copy of `model` without dream heads and teacher, constant queries folded,
        the backbone in bf16 if chosen: what runs."""
        # dream heads and teacher never run: the memo makes deepcopy skip them
        memo: dict[int, Any] = {id(model.dreams): nn.ModuleDict(), id(model.teacher): None}
        snap = copy.deepcopy(model, memo).eval()
        for p in snap.parameters():
            p.requires_grad_(False)
        fold_constant_queries(snap)
        if self.backbone_bf16:
            snap.tokenizer.backbone = Bf16Backbone(snap.tokenizer.backbone)  # type: ignore[assignment]
        return snap

    def _trace(self, example: dict[str, Tensor], warmup: int) -> torch.jit.ScriptModule:
        xs = tuple(example[k] for k in self.input_keys)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # deprecation and tracer warnings
            with torch.no_grad():
                traced = torch.jit.trace(_Positional(self.model).eval(), xs, check_trace=False)
        with torch.inference_mode():
            for _ in range(max(1, warmup)):  # the first calls profile and optimize the graph
                traced(*xs)
        self._check(traced, example)
        # refit writes into the snapshot's tensors: the trace must read every one of them
        shared = {t.data_ptr() for t in traced.state_dict().values()}
        self._refittable = all(t.data_ptr() in shared for t in self.model.state_dict().values())
        return traced

    def _check(self, traced: torch.jit.ScriptModule, example: dict[str, Tensor]) -> None:
        """The trace gives what the eager snapshot gives."""
        with torch.inference_mode():
            want = self.model.action_chunks(example)
            got = traced(*(example[k] for k in self.input_keys))
        for (k, w), g in zip(want.items(), got, strict=True):
            torch.testing.assert_close(g, w, rtol=1e-4, atol=1e-5, msg=f"traced {k} differs")

    @torch.no_grad()
    def refit(self, model: HTD) -> None:
        """Run `model`'s weights from now on (in place; see the module docstring).

        `model` must have this actor's config. Raises ValueError, with the actor unchanged,
        if its snapshot's tensors do not match, or if the trace does not read every tensor
        of the snapshot (checked when it was built), so that it would not see new weights.
        No inference runs here: the copy is the whole cost (~50 ms for the 4.9 M HTD).
        """
        if model.config != self.model.config:
            raise ValueError("refit: the model's config differs from the actor's")
        if not self._refittable:
            raise ValueError("refit: the trace holds weights of its own (built anew instead)")
        new = self._snapshot(model).state_dict()
        own = self.model.state_dict()
        if new.keys() != own.keys():
            raise ValueError("refit: the snapshots have different tensors")
        for k, v in new.items():
            if v.shape != own[k].shape or v.dtype != own[k].dtype:
                raise ValueError(f"refit: {k} is {v.dtype}{list(v.shape)}, "
                                 f"the actor has {own[k].dtype}{list(own[k].shape)}")  # fmt: skip
        for k, v in new.items():
            own[k].copy_(v)

    def _fits(self, obs: Mapping[str, Tensor]) -> bool:
        return all(k in obs and (obs[k].shape, obs[k].dtype) == s for k, s in self._shapes.items())

    @torch.inference_mode()
    def __call__(self, obs: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """Action chunks {act_wrist: (B, H, dim_wrist), ...}, as model.act(obs)."""
        if self.traced is not None and self._fits(obs):
            out = self.traced(*(obs[k] for k in self.input_keys))
            return dict(zip(self.action_keys, out, strict=True))
        return self.model.action_chunks(dict(obs))

    def num_params(self) -> int:
        return self.model.num_params()
