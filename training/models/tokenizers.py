"""Observation tokenizers: observations -> a fixed-length token sequence for the trunk.

"slots" (HTD): each modality's features are compressed by learnable slot queries with
cross-attention: ResNet feature maps for the head pair and each wrist camera (separate
tokenizers), MLP features for proprio and force, region embeddings for tactile.
"flat" (ACT): every feature-map cell is a token, and each state stream one linear token.
All cameras go through ONE backbone pass, stacked along the batch.
"""

from __future__ import annotations

import torch
from safetensors.torch import load_file
from torch import Tensor, nn
from torchvision.models import resnet18
from torchvision.ops.misc import FrozenBatchNorm2d

from .config import (
    N_HANDS,
    OBS_HAND_FORCE,
    OBS_PROPRIO_BODY,
    OBS_PROPRIO_HAND,
    OBS_TACTILE,
    TAXELS,
    ModelConfig,
)
from .layers import MLP, CrossAttention, Queries, sine_pos_2d
from .tactile import TactileEncoder

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


class ImageBackbone(nn.Module):
    """torchvision ResNet-18 (weights=None), cut after `stages` residual stages."""

    mean: Tensor
    std: Tensor

    def __init__(self, stages: int, norm: str) -> None:
        super().__init__()
        norm_layer = FrozenBatchNorm2d if norm == "frozen_bn" else _group_norm
        r = resnet18(weights=None, norm_layer=norm_layer)
        self.conv1, self.bn1, self.relu, self.maxpool = r.conv1, r.bn1, r.relu, r.maxpool
        self.stage_names = [f"layer{i}" for i in range(1, stages + 1)]
        for name in self.stage_names:
            setattr(self, name, getattr(r, name))
        self.out_channels = 64 * 2 ** (stages - 1)
        self.register_buffer(
            "mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False
        )
        self.register_buffer("std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.to(memory_format=torch.channels_last)  # ~1.5x faster convolutions on CPU

    def forward(self, x: Tensor) -> Tensor:
        return self.features(self.normalize(x))  # (N, C, H/2^(stages+1), W/2^(stages+1))

    def normalize(self, x: Tensor) -> Tensor:
        """Images in [0, 1] -> ImageNet-normalized, channels-last."""
        return ((x - self.mean) / self.std).contiguous(memory_format=torch.channels_last)

    def features(self, x: Tensor) -> Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))  # (N, 64, H/4, W/4)
        for name in self.stage_names:
            x = getattr(self, name)(x)
        return x  # (N, C, H/2^(stages+1), W/2^(stages+1))

    def load_weights(self, path: str) -> None:
        """Load a local torchvision ResNet-18 state dict (.safetensors, or .pt/.pth read with
        weights_only=True); keys of the cut stages and of fc are ignored."""
        if path.endswith(".safetensors"):
            state = load_file(path)
        else:
            state = torch.load(path, map_location="cpu", weights_only=True)
        own = self.state_dict()
        missing = [k for k in own if k not in state]
        if missing:
            raise KeyError(f"{path}: not a ResNet-18 state dict, lacks {missing[:5]}")
        self.load_state_dict({k: state[k] for k in own}, strict=True)


def _group_norm(channels: int) -> nn.Module:
    return nn.GroupNorm(8, channels)


class SmallCNN(ImageBackbone):
    """A plain CNN sized for 48x64-96x128 images, with the ResNet cut's output shape:
    `stages` + 1 blocks, each a stride-2 3x3 convolution (and, after the first, a 3x3
    convolution), with GroupNorm(8) and ReLU, 32, 64, 128, ... channels: stride 2^(stages+1) and
    64 x 2^(stages-1) channels, as ResNet-18 cut after `stages` stages. From scratch only
    (no ImageNet weights to load)."""

    def __init__(self, stages: int, norm: str) -> None:  # noqa: ARG002 (norm: always group)
        nn.Module.__init__(self)
        layers: list[nn.Module] = []
        c_in = 3
        for i in range(stages + 1):
            c = 32 * 2**i
            layers += [
                nn.Conv2d(c_in, c, 3, stride=2, padding=1, bias=False),
                _group_norm(c),
                nn.ReLU(inplace=True),
            ]
            if i:  # a second convolution after the first block (full-resolution cost)
                layers += [nn.Conv2d(c, c, 3, padding=1, bias=False), _group_norm(c), nn.ReLU()]
            c_in = c
        self.net = nn.Sequential(*layers)
        self.out_channels = c_in
        self.register_buffer(
            "mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False
        )
        self.register_buffer("std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.to(memory_format=torch.channels_last)

    def features(self, x: Tensor) -> Tensor:
        return self.net(x)

    def load_weights(self, path: str) -> None:
        raise ValueError(f"backbone=cnn has no pretrained weights to load ({path})")


def image_backbone(cfg: ModelConfig) -> ImageBackbone:
    """The configured image encoder: `resnet18` (cut) or `cnn` (SmallCNN)."""
    cls = SmallCNN if cfg.backbone == "cnn" else ImageBackbone
    return cls(cfg.backbone_stages, cfg.backbone_norm)


class SlotTokenizer(nn.Module):
    """n learnable slot queries cross-attend to a projected feature sequence."""

    def __init__(self, d_in: int, n_slots: int, cfg: ModelConfig) -> None:
        super().__init__()
        self.proj = nn.Linear(d_in, cfg.d_model)
        self.slots = Queries(n_slots, cfg.d_model)
        self.block = CrossAttention(cfg.d_model, cfg.n_heads, cfg.d_ffn, cfg.dropout)

    def forward(self, feats: Tensor, pos: Tensor | None = None) -> Tensor:
        x = self.proj(feats)  # (B, N, d)
        if pos is not None:
            x = x + pos
        return self.block(self.slots(x.shape[0]), x)  # (B, n_slots, d)


class StateTokenizer(nn.Module):
    """A state vector -> MLP features as a short sequence -> slot tokens."""

    def __init__(self, d_in: int, n_tokens: int, cfg: ModelConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.n, self.d = n_tokens, d
        self.mlp = MLP(d_in, cfg.d_ffn, n_tokens * d)
        self.pos = nn.Parameter(torch.randn(n_tokens, d) * 0.02)
        self.slots = SlotTokenizer(d, n_tokens, cfg)

    def forward(self, x: Tensor) -> Tensor:
        feats = self.mlp(x).view(x.shape[0], self.n, self.d)  # (B, n, d)
        return self.slots(feats, self.pos)  # (B, n, d)


class CameraGroup(nn.Module):
    """Slot tokenizer over the feature maps of one or more cameras (the head pair)."""

    def __init__(self, n_cams: int, d_in: int, n_slots: int, cfg: ModelConfig) -> None:
        super().__init__()
        self.cam_embed = nn.Parameter(torch.randn(n_cams, 1, cfg.d_model) * 0.02)
        self.tok = SlotTokenizer(d_in, n_slots, cfg)

    def forward(self, feats: Tensor, h: int, w: int) -> Tensor:
        # feats: (B, n_cams * h * w, C), cameras concatenated along tokens
        pos = sine_pos_2d(h, w, self.cam_embed.shape[-1]).to(feats)  # (h*w, d)
        pos = (self.cam_embed + pos).flatten(0, 1)  # (n_cams * h*w, d)
        return self.tok(feats, pos)  # (B, n_slots, d)


class TactileTokenizer(nn.Module):
    """(B, 2, 1062) -> 12 region embeddings -> projected -> tokens_tactile slot tokens."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.encoder = TactileEncoder(cfg.latent_dim, cfg.tactile_channels, cfg.tactile_pool)
        n_regions = N_HANDS * 6
        self.pos = nn.Parameter(torch.randn(n_regions, cfg.d_model) * 0.02)
        self.slots = SlotTokenizer(cfg.latent_dim, cfg.tokens_tactile, cfg)

    def forward(self, tactile: Tensor) -> Tensor:
        z = self.encoder(tactile).flatten(1, 2)  # (B, 12, latent)
        return self.slots(z, self.pos)  # (B, tokens_tactile, d)


def camera_groups(cameras: tuple[str, ...]) -> dict[str, tuple[str, ...]]:
    """Tokenizer name -> its cameras: one for the head pair, one per wrist camera."""
    head = tuple(c for c in cameras if c.startswith("head_"))
    groups = {"head": head} if head else {}
    groups.update({c: (c,) for c in cameras if c.startswith("wrist_")})
    return groups


class ObsTokenizer(nn.Module):
    """Observation dict -> (B, N_tokens, d_model)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d, slots = cfg.d_model, cfg.tokenizer == "slots"
        self.backbone = image_backbone(cfg)
        c = self.backbone.out_channels
        self.state_keys = {OBS_PROPRIO_BODY: cfg.dim_body, OBS_PROPRIO_HAND: cfg.dim_hand}
        if cfg.touch_inputs:
            self.state_keys[OBS_HAND_FORCE] = cfg.dim_force
        n_state = {OBS_HAND_FORCE: cfg.tokens_force}
        if slots:
            n_slots = {"head": cfg.tokens_head}
            self.cams = nn.ModuleDict(
                {
                    g: CameraGroup(len(cs), c, n_slots.get(g, cfg.tokens_wrist), cfg)
                    for g, cs in camera_groups(cfg.cameras).items()
                }
            )
            self.states = nn.ModuleDict(
                {
                    k: StateTokenizer(n, n_state.get(k, cfg.tokens_proprio), cfg)
                    for k, n in self.state_keys.items()
                }
            )
            self.tactile = TactileTokenizer(cfg) if cfg.touch_inputs else None
        else:
            self.cam_proj = nn.Linear(c, d)
            self.cam_embed = nn.Parameter(torch.randn(len(cfg.cameras), 1, d) * 0.02)
            self.states = nn.ModuleDict({k: nn.Linear(n, d) for k, n in self.state_keys.items()})
            self.state_embed = nn.Parameter(torch.randn(len(self.state_keys), d) * 0.02)
            self.tactile_flat = nn.Linear(TAXELS, d) if cfg.touch_inputs else None
            if cfg.touch_inputs:
                self.tactile_embed = nn.Parameter(torch.randn(N_HANDS, d) * 0.02)

    @property
    def input_keys(self) -> tuple[str, ...]:
        touch = (OBS_TACTILE,) if self.cfg.touch_inputs else ()
        return (*self.cfg.cameras, *self.state_keys, *touch)

    def forward(self, obs: dict[str, Tensor]) -> Tensor:
        missing = [k for k in self.input_keys if k not in obs]
        if missing:
            raise KeyError(f"missing observation keys {missing}; needs {list(self.input_keys)}")
        feats, h, w = self._camera_features(obs)  # {cam: (B, h*w, C)}
        if self.cfg.tokenizer == "slots":
            tokens = [
                tok(torch.cat([feats[c] for c in cams], dim=1), h, w)
                for tok, cams in zip(
                    self.cams.values(), camera_groups(self.cfg.cameras).values(), strict=True
                )
            ]
            tokens += [tok(obs[k]) for k, tok in self.states.items()]
            if self.tactile is not None:
                tokens.append(self.tactile(obs[OBS_TACTILE]))
        else:
            pos = sine_pos_2d(h, w, self.cfg.d_model).to(self.cam_embed)  # (h*w, d)
            cam = torch.stack([feats[c] for c in self.cfg.cameras], 1)  # (B, n_cam, h*w, C)
            tokens = [(self.cam_proj(cam) + pos + self.cam_embed).flatten(1, 2)]
            states = [lin(obs[k]) for k, lin in self.states.items()]  # each (B, d)
            tokens.append(torch.stack(states, 1) + self.state_embed)  # (B, n_state, d)
            if self.tactile_flat is not None:
                tokens.append(self.tactile_flat(obs[OBS_TACTILE]) + self.tactile_embed)
        return torch.cat(tokens, dim=1)  # (B, N_tokens, d)

    def _camera_features(self, obs: dict[str, Tensor]) -> tuple[dict[str, Tensor], int, int]:
        cams = self.cfg.cameras
        for c in cams:
            if tuple(obs[c].shape[-2:]) != self.cfg.image_hw:
                raise ValueError(f"{c}: image {tuple(obs[c].shape)}, want {self.cfg.image_hw}")
        x = torch.cat([obs[c] for c in cams], dim=0)  # (n_cam*B, 3, H, W), one pass
        fmap = self.backbone(x)  # (n_cam*B, C, h, w)
        (_, C, h, w), B = fmap.shape, obs[cams[0]].shape[0]
        f = fmap.flatten(2).transpose(1, 2).reshape(len(cams), B, h * w, C)
        return dict(zip(cams, f.unbind(0), strict=True)), h, w
