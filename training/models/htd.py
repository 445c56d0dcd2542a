"""The policy network: tokenizers -> Transformer trunk -> action experts (+ dream experts).

    pred, loss, terms = model(batch)  # training: loss is None without targets in batch
    chunks = model.act(obs)           # deployment: action experts only, no dream heads

One class covers HTD, its ablations and the decoder-only ACT baselines (config.preset).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .config import (
    ACT_KEYS,
    CAMERAS,
    FUTURE_FORCE,
    FUTURE_TACTILE,
    N_HANDS,
    PAD_MASK,
    PRED_TACTILE_LATENT,
    PRED_TACTILE_TARGET,
    TAXELS,
    ModelConfig,
)
from .ema import ema_update_, make_teacher
from .layers import DecoderLayer, EncoderLayer, Queries, Readout, Stack
from .losses import total_loss
from .tokenizers import ObsTokenizer


class Trunk(nn.Module):
    """Fixed-length input tokens -> fixed-length output tokens at learned query positions.

    encoder_decoder: the encoder contextualizes the inputs, the decoder's queries read them.
    decoder_only: inputs and queries go through one self-attention stack; the outputs at
    the query positions are returned.
    """

    def __init__(self, cfg: ModelConfig, n_queries: int) -> None:
        super().__init__()
        d, heads, ffn, p = cfg.d_model, cfg.n_heads, cfg.d_ffn, cfg.dropout
        self.queries = Queries(n_queries, d)
        n_stack = cfg.enc_layers
        if cfg.trunk == "decoder_only":
            n_stack += cfg.dec_layers
        self.encoder = Stack([EncoderLayer(d, heads, ffn, p) for _ in range(n_stack)], d)
        self.decoder: Stack | None = None
        if cfg.trunk == "encoder_decoder":
            self.decoder = Stack([DecoderLayer(d, heads, ffn, p) for _ in range(cfg.dec_layers)], d)

    def forward(self, tokens: Tensor) -> Tensor:
        q = self.queries(tokens.shape[0])  # (B, Q, d)
        if self.decoder is not None:
            memory = self.encoder(tokens)  # (B, N, d)
            return self.decoder(q, memory)  # (B, Q, d)
        x = self.encoder(torch.cat([tokens, q], dim=1))  # (B, N + Q, d)
        return x[:, -q.shape[1] :]  # (B, Q, d)


class HTD(nn.Module):
    """Humanoid Transformer with Touch Dreaming; the ACT baselines are configs of it too."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        cfg = self.config = config
        d, heads, ffn, H = cfg.d_model, cfg.n_heads, cfg.d_ffn, cfg.horizon
        self.tokenizer = ObsTokenizer(cfg)
        if cfg.readout == "experts":
            # each action modality owns out_tokens[k] decoder outputs and one expert
            self.trunk = Trunk(cfg, sum(cfg.out_tokens.values()))
            self.experts = nn.ModuleDict(
                {k: Readout(H, d, heads, ffn, n) for k, n in cfg.action_dims.items()}
            )
        else:
            # ACT: one query per chunk step, one linear head to the full action vector
            self.trunk = Trunk(cfg, H)
            self.chunk_head = nn.Linear(d, sum(cfg.action_dims.values()))
        dreams: dict[str, nn.Module] = {}
        if cfg.dream_force:
            dreams[FUTURE_FORCE] = Readout(H, d, heads, ffn, cfg.dim_force)
        if cfg.dream_tactile == "latent":
            dreams[PRED_TACTILE_LATENT] = Readout(H, d, heads, ffn, N_HANDS * 6 * cfg.latent_dim)
        elif cfg.dream_tactile == "raw":
            dreams[FUTURE_TACTILE] = Readout(H, d, heads, ffn, N_HANDS * TAXELS)
        self.dreams = nn.ModuleDict(dreams)  # attend to ALL output tokens; training only
        self.teacher: nn.Module | None = None
        if cfg.dream_tactile == "latent":
            assert self.tokenizer.tactile is not None
            self.teacher = make_teacher(self.tokenizer.tactile.encoder)

    @property
    def input_keys(self) -> tuple[str, ...]:
        return self.tokenizer.input_keys

    @property
    def target_keys(self) -> tuple[str, ...]:
        dream = (FUTURE_FORCE,) * self.config.dream_force
        dream += (FUTURE_TACTILE,) * (self.config.dream_tactile != "none")
        return (*ACT_KEYS, *dream)

    def num_params(self, with_teacher: bool = False) -> int:
        skip = set()
        if self.teacher is not None and not with_teacher:
            skip = {id(p) for p in self.teacher.parameters()}
        return sum(p.numel() for p in self.parameters() if id(p) not in skip)

    def _actions(self, out: Tensor) -> dict[str, Tensor]:
        if self.config.readout == "experts":
            counts = list(self.config.out_tokens.values())
            parts = torch.split(out, counts, dim=1)  # each (B, out_tokens[k], d)
            return {k: e(t) for (k, e), t in zip(self.experts.items(), parts, strict=True)}
        dims = list(self.config.action_dims.values())
        chunk = self.chunk_head(out)  # (B, H, sum(dims))
        return dict(zip(self.config.action_dims, chunk.split(dims, dim=-1), strict=True))

    @torch.inference_mode()
    def act(self, obs: dict[str, Tensor]) -> dict[str, Tensor]:
        """Action chunks {act_wrist: (B, H, dim_wrist), ...}; dream heads are not run."""
        if not self.training:  # the deployed case; toggling modes costs ~1 ms
            return self.action_chunks(obs)
        self.eval()
        try:
            return self.action_chunks(obs)
        finally:
            self.train()

    def action_chunks(self, obs: dict[str, Tensor]) -> dict[str, Tensor]:
        """act() without its inference-mode and eval wrapping (what torch.compile wraps)."""
        return self._actions(self.trunk(self.tokenizer(obs)))

    def forward(
        self, batch: dict[str, Tensor]
    ) -> tuple[dict[str, Tensor], Tensor | None, dict[str, float]]:
        out = self.trunk(self.tokenizer(batch))  # (B, Q, d)
        B, H = out.shape[0], self.config.horizon
        pred = self._actions(out)
        for k, head in self.dreams.items():
            y = head(out)  # (B, H, out_dim)
            if k == PRED_TACTILE_LATENT:
                y = y.view(B, H, N_HANDS * 6, self.config.latent_dim)  # (B, H, 12, latent)
            elif k == FUTURE_TACTILE:
                y = y.view(B, H, N_HANDS, TAXELS)  # (B, H, 2, 1062)
            pred[k] = y
        present = [k for k in self.target_keys if k in batch]
        if not present:
            return pred, None, {}
        if len(present) < len(self.target_keys):
            missing = sorted(set(self.target_keys) - set(present))
            raise KeyError(f"batch has some targets but not {missing}; needs {self.target_keys}")
        if self.teacher is not None:
            pred[PRED_TACTILE_TARGET] = self.teacher_latents(batch[FUTURE_TACTILE])
        c = self.config
        loss, terms = total_loss(
            pred,
            batch,
            lambda_force=c.lambda_force,
            lambda_tactile=c.lambda_tactile,
            beta_mag=c.beta_mag,
            beta=c.smooth_l1_beta,
        )
        return pred, loss, terms

    @torch.no_grad()
    def teacher_latents(self, future_tactile: Tensor) -> Tensor:
        """z* = stopgrad(T_T(s_{t+k})): (B, H, 2, 1062) -> (B, H, 12, latent)."""
        assert self.teacher is not None, "no EMA teacher: dream_tactile is not 'latent'"
        z = self.teacher(future_tactile)  # (B, H, 2, 6, latent)
        return z.flatten(2, 3).detach()  # (B, H, 12, latent)

    def ema_update(self) -> None:
        """Call after every optimizer step; a no-op without an EMA teacher."""
        if self.teacher is not None:
            assert self.tokenizer.tactile is not None
            ema_update_(self.teacher, self.tokenizer.tactile.encoder, self.config.ema_decay)


def build_model(config: ModelConfig) -> HTD:
    """A fresh model for training; loads config.backbone_weights (a local file) if set.

    Checkpoints are loaded with load_checkpoint, which never reads backbone_weights.
    """
    model = HTD(config)
    if config.backbone_weights is not None:
        model.tokenizer.backbone.load_weights(config.backbone_weights)
    return model


def example_obs(model: HTD, batch: int = 1) -> dict[str, torch.Tensor]:
    """Random observations with the shapes `model` expects."""
    cfg = model.config
    dims = {"proprio_body": cfg.dim_body, "proprio_hand": cfg.dim_hand, "hand_force": cfg.dim_force}
    obs: dict[str, torch.Tensor] = {}
    for k in model.input_keys:
        if k in CAMERAS:
            obs[k] = torch.rand(batch, 3, *cfg.image_hw)
        elif k == "tactile":
            obs[k] = torch.rand(batch, N_HANDS, TAXELS)
        else:
            obs[k] = torch.randn(batch, dims[k])
    return obs


def example_batch(model: HTD, batch: int = 2, pad_last: int = 0) -> dict[str, torch.Tensor]:
    """Random observations and targets for every head of `model`; the last `pad_last`
    chunk steps of each sample are marked as padding."""
    cfg, H = model.config, model.config.horizon
    out = example_obs(model, batch)
    for k, n in cfg.action_dims.items():
        out[k] = torch.randn(batch, H, n)
    out[FUTURE_FORCE] = torch.randn(batch, H, cfg.dim_force)
    out[FUTURE_TACTILE] = torch.rand(batch, H, N_HANDS, TAXELS)
    mask = torch.zeros(batch, H, dtype=torch.bool)
    mask[:, H - pad_last :] = pad_last > 0
    out[PAD_MASK] = mask
    return out
