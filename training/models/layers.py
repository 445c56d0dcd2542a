"""Building blocks shared by tokenizers, trunk and experts.

Attention goes through one `scaled_dot_product_attention` call per block: at batch 1 the
model is dominated by per-op overhead, not FLOPs, and `nn.MultiheadAttention` /
`nn.TransformerDecoderLayer` add ~10 Python-level ops per call (see docs/models.md,
"Latency"). Parameter names are those of the torch modules (`in_proj_weight`,
`self_attn`, `linear1`, `norm1`, ...), so state dicts of either load into the other.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class MLP(nn.Module):
    """Linear -> GELU -> Linear."""

    def __init__(self, d_in: int, d_hidden: int, d_out: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.fc1 = nn.Linear(d_in, d_hidden)
        self.fc2 = nn.Linear(d_hidden, d_out)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        return self.dropout(self.fc2(F.gelu(self.fc1(x))))


class Attention(nn.Module):
    """Multi-head attention, batch first, with nn.MultiheadAttention's parameters and
    initialization (packed `in_proj_weight` (3d, d), `in_proj_bias`, `out_proj`).

    forward(q) is self-attention (one packed projection); forward(q, kv) cross-attention.
    `dropout` drops attention weights in training, as nn.MultiheadAttention does.
    """

    def __init__(self, d: int, n_heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        assert d % n_heads == 0, f"d={d} not divisible by n_heads={n_heads}"
        self.d, self.n_heads, self.dropout = d, n_heads, dropout
        self.in_proj_weight = nn.Parameter(torch.empty(3 * d, d))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * d))
        self.out_proj = nn.Linear(d, d)
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.out_proj.bias)

    def forward(self, q: Tensor, kv: Tensor | None = None) -> Tensor:
        B, L, d = q.shape
        h = self.n_heads
        w, b = self.in_proj_weight, self.in_proj_bias
        if kv is not None:
            return self.attend(self.project_q(q), kv)
        qkv = F.linear(q, w, b).view(B, L, 3, h, d // h).permute(2, 0, 3, 1, 4)
        qh, k, v = qkv.unbind(0)  # each (B, h, L, d/h)
        return self._sdpa(qh, k, v)

    def project_q(self, q: Tensor) -> Tensor:
        """(B, L, d) queries -> (B, h, L, d/h) projected heads."""
        B, L, d = q.shape
        w, b = self.in_proj_weight[:d], self.in_proj_bias[:d]
        return F.linear(q, w, b).view(B, L, self.n_heads, d // self.n_heads).transpose(1, 2)

    def attend(self, qh: Tensor, kv: Tensor) -> Tensor:
        """Projected query heads (B, h, L, d/h) read the tokens kv (B, S, d): (B, L, d)."""
        B, S, d = kv.shape
        w, b = self.in_proj_weight[d:], self.in_proj_bias[d:]
        kvh = F.linear(kv, w, b).view(B, S, 2, self.n_heads, d // self.n_heads)
        k, v = kvh.permute(2, 0, 3, 1, 4).unbind(0)  # each (B, h, S, d/h)
        return self._sdpa(qh, k, v)

    def _sdpa(self, qh: Tensor, k: Tensor, v: Tensor) -> Tensor:
        p = self.dropout if self.training else 0.0
        o = F.scaled_dot_product_attention(qh, k, v, dropout_p=p)  # (B, h, L, d/h)
        B, h, L, dh = o.shape
        return self.out_proj(o.transpose(1, 2).reshape(B, L, h * dh))  # (B, L, d)


class EncoderLayer(nn.Module):
    """Pre-norm Transformer encoder layer (GELU), as nn.TransformerEncoderLayer(
    norm_first=True, activation="gelu", batch_first=True), same parameter names."""

    def __init__(self, d: int, n_heads: int, d_ffn: int, dropout: float) -> None:
        super().__init__()
        self.self_attn = Attention(d, n_heads, dropout)
        self.linear1, self.linear2 = nn.Linear(d, d_ffn), nn.Linear(d_ffn, d)
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.dropout = nn.Dropout(dropout)  # inside the FFN
        self.dropout1, self.dropout2 = nn.Dropout(dropout), nn.Dropout(dropout)

    def _ffn(self, x: Tensor) -> Tensor:
        return self.dropout2(self.linear2(self.dropout(F.gelu(self.linear1(x)))))

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.dropout1(self.self_attn(self.norm1(x)))
        return x + self._ffn(self.norm2(x))


class DecoderLayer(EncoderLayer):
    """Pre-norm Transformer decoder layer (self-attention, cross-attention, FFN), as
    nn.TransformerDecoderLayer(norm_first=True, activation="gelu", batch_first=True)."""

    def __init__(self, d: int, n_heads: int, d_ffn: int, dropout: float) -> None:
        super().__init__(d, n_heads, d_ffn, dropout)
        self.multihead_attn = Attention(d, n_heads, dropout)
        self.norm3 = nn.LayerNorm(d)
        self.dropout3 = nn.Dropout(dropout)

    def forward(self, x: Tensor, memory: Tensor | None = None) -> Tensor:  # type: ignore[override]
        assert memory is not None
        x = x + self.dropout1(self.self_attn(self.norm1(x)))
        x = x + self.dropout2(self.multihead_attn(self.norm2(x), memory))
        return x + self.dropout3(self.linear2(self.dropout(F.gelu(self.linear1(self.norm3(x))))))


class Stack(nn.Module):
    """n independently initialized layers and a final LayerNorm (nn.TransformerEncoder /
    nn.TransformerDecoder's `layers` and `norm`)."""

    def __init__(self, layers: list[EncoderLayer], d: int) -> None:
        super().__init__()
        self.layers = nn.ModuleList(layers)
        self.norm = nn.LayerNorm(d)

    def forward(self, x: Tensor, memory: Tensor | None = None) -> Tensor:
        for layer in self.layers:
            x = layer(x) if memory is None else layer(x, memory)
        return self.norm(x)


class CrossAttention(nn.Module):
    """Pre-norm cross-attention block: queries read a token set, then a feed-forward.

    x = q + Attn(LN(q), LN(kv)); x = x + FFN(LN(x)). The queries keep their identity
    through the residual, so learned queries give distinct, ordered outputs.
    """

    def __init__(self, d: int, n_heads: int, d_ffn: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.ln_q = nn.LayerNorm(d)
        self.ln_kv = nn.LayerNorm(d)
        self.attn = Attention(d, n_heads, dropout)
        self.ln_ffn = nn.LayerNorm(d)
        self.ffn = MLP(d, d_ffn, d, dropout)

    def forward(self, q: Tensor, kv: Tensor) -> Tensor:
        x = q + self.attn(self.ln_q(q), self.ln_kv(kv))  # (B, Q, d)
        return x + self.ffn(self.ln_ffn(x))  # (B, Q, d)


class Queries(nn.Module):
    """A fixed set of learned query (slot) tokens."""

    def __init__(self, n: int, d: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.randn(n, d) * 0.02)

    def forward(self, batch: int) -> Tensor:
        return self.weight.unsqueeze(0).expand(batch, -1, -1)  # (B, n, d)


class Readout(nn.Module):
    """n learned queries cross-attend to tokens; a linear map turns each into out_dim values.

    Used for the action experts (one query per chunk step) and the dream experts.
    """

    def __init__(self, n: int, d: int, n_heads: int, d_ffn: int, out_dim: int) -> None:
        super().__init__()
        self.queries = Queries(n, d)
        self.block = CrossAttention(d, n_heads, d_ffn)
        self.ln = nn.LayerNorm(d)
        self.head = nn.Linear(d, out_dim)

    def forward(self, tokens: Tensor) -> Tensor:
        x = self.block(self.queries(tokens.shape[0]), tokens)  # (B, n, d)
        return self.head(self.ln(x))  # (B, n, out_dim)


_SINE_CACHE: dict[tuple[int, int, int], Tensor] = {}


def sine_pos_2d(h: int, w: int, d: int) -> Tensor:
    """Fixed 2D sine/cosine position embedding of an h x w grid, (h*w, d), row-major."""
    key = (h, w, d)
    if key not in _SINE_CACHE:
        n = d // 4
        freq = torch.exp(-math.log(10000.0) * torch.arange(n) / n)  # (n,)
        ys = torch.arange(h, dtype=torch.float32)[:, None] * freq  # (h, n)
        xs = torch.arange(w, dtype=torch.float32)[:, None] * freq  # (w, n)
        pe_y = torch.cat([ys.sin(), ys.cos()], -1)[:, None].expand(h, w, 2 * n)
        pe_x = torch.cat([xs.sin(), xs.cos()], -1)[None].expand(h, w, 2 * n)
        pe = torch.cat([pe_y, pe_x], -1).reshape(h * w, 4 * n)  # (h*w, 4n)
        _SINE_CACHE[key] = F.pad(pe, (0, d - 4 * n))  # (h*w, d)
    return _SINE_CACHE[key]
