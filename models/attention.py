"""Building blocks: an MLP and multi-head attention with relative encodings (QCNet / HiVT).

:class:`RelAttention` lets every *receiver* i hold its own set of keys: queries
``q`` (B, I, Q, D) attend to keys ``kv`` (B, J, D) shared by all receivers, or
(B, I, J, D) per receiver, and an optional relative encoding ``rel`` (B, I, J, R) of each
key seen from the receiver is added to keys and values. With ``rel`` built in the
receiver's frame (models.geometry) the attention is invariant to rigid motions of the scene.
"""

from __future__ import annotations

import torch
from torch import nn


def mlp(d_in: int, d_hidden: int, d_out: int, layers: int = 2) -> nn.Sequential:
    """Linear -> (LayerNorm, ReLU, Linear) * (layers - 1)."""
    mods: list[nn.Module] = [nn.Linear(d_in, d_hidden if layers > 1 else d_out)]
    for i in range(1, layers):
        mods += [nn.LayerNorm(d_hidden), nn.ReLU(),
                 nn.Linear(d_hidden, d_out if i == layers - 1 else d_hidden)]
    return nn.Sequential(*mods)


class RelAttention(nn.Module):
    """Pre-norm attention block (attention + feed-forward, both residual)."""

    def __init__(self, d: int, heads: int, rel_dim: int | None = None):
        super().__init__()
        if d % heads:
            raise ValueError(f"d_model {d} must be a multiple of heads {heads}")
        self.h, self.dh = heads, d // heads
        self.norm_q, self.norm_kv, self.norm_ff = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.wq, self.wk, self.wv, self.wo = (nn.Linear(d, d) for _ in range(4))
        self.rel = None if rel_dim is None else mlp(rel_dim, d, 2 * d)
        self.ff = mlp(d, 2 * d, d)

    def forward(self, q: torch.Tensor, kv: torch.Tensor, mask: torch.Tensor,
                rel: torch.Tensor | None = None) -> torch.Tensor:
        """q (B, I, Q, D); kv (B, J, D) or (B, I, J, D); mask (B, J) or (B, I, J), True where
        a key exists; rel (B, I, J, R) or None. Returns the updated q."""
        B, I, Q, D = q.shape
        kvn = self.norm_kv(kv)
        k, v = self.wk(kvn), self.wv(kvn)
        if k.dim() == 3:
            k, v, mask = k[:, None], v[:, None], mask[:, None]  # (B, 1, J, D)
        if rel is not None:
            if self.rel is None:
                raise ValueError("RelAttention built without rel_dim got relative encodings")
            rk, rv = self.rel(rel).chunk(2, -1)  # (B, I, J, D)
            k, v = k + rk, v + rv
        J = k.shape[-2]
        qh = self.wq(self.norm_q(q)).view(B, I, Q, self.h, self.dh)
        kh = k.reshape(B, k.shape[1], J, self.h, self.dh).expand(B, I, J, self.h, self.dh)
        vh = v.reshape(B, v.shape[1], J, self.h, self.dh).expand(B, I, J, self.h, self.dh)
        logits = torch.einsum("biqhd,bijhd->biqhj", qh, kh) / self.dh**0.5  # (B, I, Q, h, J)
        m = mask[:, :, None, None, :]
        logits = logits.masked_fill(~m, -1e9)
        att = torch.softmax(logits, -1) * m  # rows without keys give zeros, not NaN
        out = torch.einsum("biqhj,bijhd->biqhd", att, vh).reshape(B, I, Q, D)
        q = q + self.wo(out)
        return q + self.ff(self.norm_ff(q))
