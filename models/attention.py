"""Building blocks: an MLP and multi-head attention with relative encodings (QCNet / HiVT).

:class:`RelAttention` lets every *receiver* i hold its own set of keys: queries
``q`` (B, I, Q, D) attend to keys ``kv`` (B, J, D) shared by all receivers, or
(B, I, J, D) per receiver, and an optional relative encoding ``rel`` (B, I, J, R) of each
key seen from the receiver is added to keys and values. With ``rel`` built in the
receiver's frame (models.geometry) the attention is invariant to rigid motions of the scene.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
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
                rel: torch.Tensor | None = None, rows: torch.Tensor | None = None
                ) -> torch.Tensor:
        """q (B, I, Q, D); kv (B, J, D) or (B, I, J, D); mask (B, J) or (B, I, J), True where
        a key exists; rel (B, I, J, R) or None. Returns the updated q (a receiver without
        keys gets a zero attention output, not NaN).

        ``rows`` (B,) packs receivers of several samples into q's first dimension: q's row
        b reads the keys kv[rows[b]] (kv (B', J, D), mask (B', J)), projected once per
        sample and then gathered."""
        B, I, Q, D = q.shape
        kvn = self.norm_kv(kv)
        k, v = self.wk(kvn), self.wv(kvn)
        if rows is not None:
            k, v, mask = k[rows], v[rows], mask[rows]
        qh = self.wq(self.norm_q(q)).view(B, I, Q, self.h, self.dh)  # heads split off D
        if rel is None:
            out = self._fused(qh, k, v, mask)
        else:
            if self.rel is None:
                raise ValueError("RelAttention built without rel_dim got relative encodings")
            out = self._relative(qh, k, v, mask, rel)
        q = q + self.wo(out.reshape(B, I, Q, D))  # heads joined: (B, I, Q, D)
        return q + self.ff(self.norm_ff(q))

    def _fused(self, qh: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor
               ) -> torch.Tensor:
        """Plain attention through torch's fused kernel. Returns (B, I, Q, h, dh)."""
        B, I, Q, h, dh = qh.shape
        if k.dim() == 3:  # keys shared by all receivers: the receivers join the queries
            J = k.shape[1]
            qs = qh.reshape(B, I * Q, h, dh).transpose(1, 2)  # (B, h, I Q, dh)
            ks, vs = (x.view(B, J, h, dh).transpose(1, 2) for x in (k, v))  # (B, h, J, dh)
            m = mask.view(B, 1, 1, J)  # broadcast over heads and queries
        else:
            J = k.shape[2]
            qs = qh.reshape(B * I, Q, h, dh).transpose(1, 2)  # (B I, h, Q, dh)
            ks, vs = (x.reshape(B * I, J, h, dh).transpose(1, 2) for x in (k, v))  # (B I, h, J, dh)
            m = mask.reshape(B * I, 1, 1, J)  # one key set per receiver
        has = m.any(-1, keepdim=True)  # a row without keys attends to all, then is zeroed
        out = F.scaled_dot_product_attention(qs, ks, vs, attn_mask=m | ~has)
        out = out * has.to(out.dtype)
        return out.transpose(1, 2).reshape(B, I, Q, h, dh)  # receivers back out of the batch

    def _relative(self, qh: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor,
                  rel: torch.Tensor) -> torch.Tensor:
        """Attention with the relative encoding added to keys and values. Its MLP's last
        linear layer is folded into the queries and the attention weights
        (``q . (W r + b) = (W^T q) . r + q . b``), so the per-pair keys and values
        (B, I, J, D) are never built, only the hidden layer r (B, I, J, E) is. Returns
        (B, I, Q, h, dh)."""
        B, I, Q, h, dh = qh.shape
        D = h * dh
        if mask.dim() == 2:
            mask = mask[:, None]  # (B, 1, J)
        if k.dim() == 3:  # shared keys: the receivers join the queries
            J = k.shape[1]
            kh, vh = k.view(B, J, h, dh), v.view(B, J, h, dh)  # heads split off D
            logits = torch.einsum("bnhd,bjhd->bnhj", qh.reshape(B, I * Q, h, dh), kh)
            logits = logits.view(B, I, Q, h, J)  # receivers out of the query axis
        else:
            J = k.shape[2]
            kh, vh = k.view(B, I, J, h, dh), v.view(B, I, J, h, dh)  # per receiver, per head
            logits = torch.einsum("biqhd,bijhd->biqhj", qh, kh)  # (B, I, Q, h, J)
        r = self.rel[:-1](rel)  # (B, I, J, E): hidden layer of the relative encoding
        last = self.rel[-1]
        E = r.shape[-1]
        # The last layer's (2 D, E) weight and (2 D,) bias, split into keys' and values'
        # halves and per head: (h, dh, E) and (h, dh).
        wk, wv = last.weight[:D].view(h, dh, E), last.weight[D:].view(h, dh, E)
        bk, bv = last.bias[:D].view(h, dh), last.bias[D:].view(h, dh)
        qr = torch.einsum("biqhd,hde->biqhe", qh, wk)  # queries seen by the hidden layer
        # r @ qr^T (not qr @ r^T): r's gradient then comes back in r's own layout.
        lr = torch.matmul(r, qr.reshape(B, I, Q * h, E).transpose(-1, -2))  # (B, I, J, Q h)
        lr = lr.view(B, I, J, Q, h).permute(0, 1, 3, 4, 2)  # (B, I, Q, h, J), as logits
        logits = (logits + lr + torch.einsum("biqhd,hd->biqh", qh, bk)[..., None]) / dh**0.5
        m = mask[:, :, None, None, :]
        att = torch.softmax(logits.masked_fill(~m, -1e9), -1) * m  # no keys: zeros, not NaN
        if vh.dim() == 4:
            out = torch.einsum("bnhj,bjhd->bnhd", att.reshape(B, I * Q, h, J), vh)  # n = I Q
            out = out.view(B, I, Q, h, dh)
        else:
            out = torch.einsum("biqhj,bijhd->biqhd", att, vh)
        ar = torch.matmul(att.reshape(B, I, Q * h, J), r).view(B, I, Q, h, E)  # weighted r
        return out + torch.einsum("biqhe,hde->biqhd", ar, wv) + att.sum(-1)[..., None] * bv
