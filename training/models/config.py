"""Model configuration: batch keys, the validated `ModelConfig`, and the named presets.

The batch keys are the contract with the dataset: observations (`OBS_*`) and training
targets (`ACT_KEYS`, `FUTURE_*`, `PAD_MASK`). Shapes (B = batch, H = horizon):

    head_left, head_right, wrist_left, wrist_right  (B, 3, H_img, W_img) float in [0, 1]
    proprio_body (B, dim_body)   proprio_hand (B, dim_hand)   hand_force (B, dim_force)
    tactile      (B, 2, 1062) normalized to [0, 1], hands in SIDES order (left, right)
    act_wrist (B, H, dim_wrist)  act_torso (B, H, dim_torso)  act_base (B, H, dim_base)
    act_hand (B, H, dim_hand_act)  future_force (B, H, dim_force)
    future_tactile (B, H, 2, 1062)  pad_mask (B, H) bool, True past the episode end
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass
from typing import Any, Final

from common.g1.cameras import CAMERAS
from common.robot import N_TAXELS

OBS_PROPRIO_BODY: Final = "proprio_body"
OBS_PROPRIO_HAND: Final = "proprio_hand"
OBS_HAND_FORCE: Final = "hand_force"
OBS_TACTILE: Final = "tactile"

#: Action modalities in output order; the batch key of each is "act_" + name.
ACTIONS: Final = ("wrist", "torso", "base", "hand")
ACT_KEYS: Final = tuple(f"act_{m}" for m in ACTIONS)
FUTURE_FORCE: Final = "future_force"
FUTURE_TACTILE: Final = "future_tactile"
PAD_MASK: Final = "pad_mask"

#: Prediction keys that exist only in training (dream experts and their targets).
PRED_TACTILE_LATENT: Final = "future_tactile_latent"
PRED_TACTILE_TARGET: Final = "future_tactile_latent_target"

N_HANDS: Final = 2
TAXELS: Final = N_TAXELS  # per hand

_CHOICES: Final[dict[str, tuple[str, ...]]] = {
    "trunk": ("encoder_decoder", "decoder_only"),
    "tokenizer": ("slots", "flat"),
    "readout": ("experts", "chunk"),
    "dream_tactile": ("none", "latent", "raw"),
    "backbone_norm": ("group", "frozen_bn"),
    "backbone": ("resnet18", "cnn"),
}


@dataclass(frozen=True)
class ModelConfig:
    """Everything needed to rebuild a model; stored as config.json in every checkpoint."""

    # --- architecture switches (the presets differ only here) ---
    trunk: str = "encoder_decoder"  # or "decoder_only": inputs + queries in one stack
    tokenizer: str = "slots"  # slot cross-attention per modality; "flat": ACT-style tokens
    readout: str = "experts"  # per-modality output tokens + experts; "chunk": ACT head
    touch_inputs: bool = True  # hand_force and tactile as observations
    dream_force: bool = True  # predict future hand forces
    dream_tactile: str = "latent"  # future tactile: EMA-teacher latents, raw taxels or none
    # --- inputs ---
    cameras: tuple[str, ...] = CAMERAS
    image_hw: tuple[int, int] = (60, 80)  # half the sim's 120x160 cameras, same 4:3 aspect
    backbone: str = "resnet18"  # image encoder; "cnn": a plain 2-conv-per-stage CNN, same output
    backbone_stages: int = 2  # ResNet-18 residual stages kept: 2 = cut after layer2 (stride 8)
    backbone_norm: str = "group"  # GroupNorm(8) from scratch; "frozen_bn" for ImageNet weights
    backbone_weights: str | None = None  # local ResNet-18 state dict; nothing is downloaded
    dim_body: int = 35  # 29 body joint positions + base state (gravity, angular velocity)
    dim_hand: int = 24
    dim_force: int = 12
    # --- targets ---
    horizon: int = 60
    dim_wrist: int = 18  # two wrists: xyz + 6D rotation
    dim_torso: int = 4  # roll, pitch, yaw, height
    dim_base: int = 3  # vx, vy, wz
    dim_hand_act: int = 126  # two hands x 21 keypoints x xyz
    # --- trunk ---
    d_model: int = 128
    n_heads: int = 16
    d_ffn: int = 256
    enc_layers: int = 4
    dec_layers: int = 4  # decoder_only: one stack of enc_layers + dec_layers
    dropout: float = 0.1
    # --- tokens per modality (slots) and output tokens per action modality (experts) ---
    tokens_head: int = 16
    tokens_wrist: int = 8  # per wrist camera
    tokens_proprio: int = 4  # per proprio stream
    tokens_force: int = 4
    tokens_tactile: int = 8
    out_tokens_wrist: int = 8
    out_tokens_torso: int = 4
    out_tokens_base: int = 4
    out_tokens_hand: int = 8
    # --- tactile encoder ---
    latent_dim: int = 64  # one embedding per region; the tactile dream target
    tactile_channels: int = 16
    tactile_pool: int = 2  # adaptive pooling to pool x pool per patch
    # --- loss and teacher ---
    lambda_force: float = 1.0
    lambda_tactile: float = 1.0
    beta_mag: float = 1.0  # weight of the latent magnitude term
    smooth_l1_beta: float = 1.0  # transition point of every smooth-L1
    ema_decay: float = 0.99

    def __post_init__(self) -> None:
        hints = typing.get_type_hints(type(self))
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if hints[f.name] is float and type(value) is int:
                object.__setattr__(self, f.name, float(value))
            elif isinstance(value, list):
                object.__setattr__(self, f.name, tuple(value))
            _check_type(f.name, getattr(self, f.name), hints[f.name])
        for name, valid in _CHOICES.items():
            if getattr(self, name) not in valid:
                raise ValueError(f"{name}={getattr(self, name)!r}; valid: {', '.join(valid)}")
        self._check_values()

    def _check_values(self) -> None:
        bad = [c for c in self.cameras if c not in CAMERAS]
        if bad or not self.cameras or len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"cameras={self.cameras}; choose distinct ones from {CAMERAS}")
        if len(self.image_hw) != 2 or min(self.image_hw) < 32:
            raise ValueError(f"image_hw={self.image_hw}: two sizes, each >= 32")
        if self.backbone == "cnn" and (self.backbone_weights or self.backbone_norm != "group"):
            raise ValueError(
                "backbone='cnn' trains from scratch: backbone_norm='group', no weights"
            )
        if self.backbone_stages not in (1, 2, 3, 4):
            raise ValueError(f"backbone_stages={self.backbone_stages}; valid: 1, 2, 3, 4")
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if type(value) is int and value < (0 if f.name.startswith("dec_") else 1):
                raise ValueError(f"{f.name}={value} must be positive")
        if self.d_model % self.n_heads:
            raise ValueError(f"d_model={self.d_model} not divisible by n_heads={self.n_heads}")
        if not 0.0 <= self.dropout < 1.0 or not 0.0 < self.ema_decay < 1.0:
            raise ValueError("need 0 <= dropout < 1 and 0 < ema_decay < 1")
        if self.trunk == "encoder_decoder" and self.dec_layers < 1:
            raise ValueError("encoder_decoder trunk needs dec_layers >= 1")
        if self.dream_tactile == "latent" and not (self.touch_inputs and self.tokenizer == "slots"):
            raise ValueError(
                "dream_tactile='latent' needs the student tactile encoder: "
                "touch_inputs=True and tokenizer='slots'"
            )

    @property
    def action_dims(self) -> dict[str, int]:
        """Batch key -> per-step dimension of each action modality, in ACTIONS order."""
        dims = (self.dim_wrist, self.dim_torso, self.dim_base, self.dim_hand_act)
        return dict(zip(ACT_KEYS, dims, strict=True))

    @property
    def out_tokens(self) -> dict[str, int]:
        counts = (self.out_tokens_wrist, self.out_tokens_torso, self.out_tokens_base)
        return dict(zip(ACT_KEYS, (*counts, self.out_tokens_hand), strict=True))

    @property
    def dreams(self) -> bool:
        return self.dream_force or self.dream_tactile != "none"

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in vars(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        """Strict: an unknown key is an error that names it; types are checked."""
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(d) - set(names))
        if unknown:
            raise KeyError(f"unknown ModelConfig keys {unknown}; valid: {', '.join(names)}")
        return cls(**d)


def _check_type(name: str, value: Any, hint: Any) -> None:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        if any(_matches(value, h) for h in typing.get_args(hint)):
            return
    elif _matches(value, hint):
        return
    raise TypeError(f"ModelConfig.{name}: expected {hint}, got {type(value).__name__} {value!r}")


def _matches(value: Any, hint: Any) -> bool:
    if hint is type(None):
        return value is None
    if typing.get_origin(hint) is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, tuple):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_matches(v, args[0]) for v in value)
        return len(args) == len(value) and all(map(_matches, value, args))
    return type(value) is hint  # exact: a bool is not an int, an int not a str


_PRESETS: Final[dict[str, dict[str, Any]]] = {
    # Decoder-only ACT (no CVAE), as the paper's baselines: ResNet feature-map tokens and one
    # linear token per state stream, H action queries, one linear head to all action dims.
    # ResNet-18 cut after layer3: 4x5 cells per camera at 60x80 (after layer2 it would be
    # 8x10, and 4 x 80 flat tokens double ACT's latency; see docs/models.md).
    "act": dict(
        trunk="decoder_only",
        tokenizer="flat",
        readout="chunk",
        backbone_stages=3,
        touch_inputs=False,
        dream_force=False,
        dream_tactile="none",
    ),
    "act_touch": dict(
        trunk="decoder_only",
        tokenizer="flat",
        readout="chunk",
        backbone_stages=3,
        touch_inputs=True,
        dream_force=False,
        dream_tactile="none",
    ),
    "htd_no_touch_td": dict(touch_inputs=False, dream_force=False, dream_tactile="none"),
    "htd_no_td": dict(touch_inputs=True, dream_force=False, dream_tactile="none"),
    "htd_dream_raw": dict(touch_inputs=True, dream_force=True, dream_tactile="raw"),
    "htd": dict(touch_inputs=True, dream_force=True, dream_tactile="latent"),
}
PRESETS: Final = tuple(_PRESETS)


def preset(name: str, **overrides: Any) -> ModelConfig:
    """A fresh config for a baseline or ablation, e.g. preset("htd", horizon=8)."""
    if name not in _PRESETS:
        raise KeyError(f"unknown preset {name!r}; valid: {', '.join(PRESETS)}")
    return ModelConfig.from_dict({**_PRESETS[name], **overrides})
