"""Building blocks shared by tokenizers, trunk and experts."""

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


class CrossAttention(nn.Module):
    """Pre-norm cross-attention block: queries read a token set, then a feed-forward.

    x = q + Attn(LN(q), LN(kv)); x = x + FFN(LN(x)). The queries keep their identity
    through the residual, so learned queries give distinct, ordered outputs.
    """

    def __init__(self, d: int, n_heads: int, d_ffn: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.ln_q = nn.LayerNorm(d)
        self.ln_kv = nn.LayerNorm(d)
        self.attn = nn.MultiheadAttention(d, n_heads, dropout=dropout, batch_first=True)
        self.ln_ffn = nn.LayerNorm(d)
        self.ffn = MLP(d, d_ffn, d, dropout)

    def forward(self, q: Tensor, kv: Tensor) -> Tensor:
        kv = self.ln_kv(kv)  # (B, N, d)
        x = q + self.attn(self.ln_q(q), kv, kv, need_weights=False)[0]  # (B, Q, d)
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
