"""ECSA: Equivariant Context-Sharing Scene Adapter.

Nodes are the scene's elements (agents and map polylines, models.encoders). They are split
into four zones around the ego -- forward (bearing within +-60 deg, the ego itself included),
left (60..120 deg), right (-60..-120 deg) and rear (beyond +-120 deg) -- and inside each zone
every node is joined to its K nearest neighbours. EGNN layers (Satorras et al., 2021) pass
messages on these zone subgraphs: the message is built from both node features and the
invariant relative features of the sender in the receiver's frame, the node position moves
along the (normalised) differences to its neighbours by a bounded step whose gain starts
small, and features are updated residually. Each zone is then pooled into a zone node
(PointNet max-pool; centre = mean of the members' positions, velocity = sum of their
velocities), the four zone nodes exchange messages on a fully connected graph, and every
node reads the zone nodes back through set cross-attention with relative encodings.

Every input to every layer is either a feature or a relative quantity in a receiver's frame,
so the node features are invariant, and the node positions equivariant, under any rigid
motion of the whole scene (tested numerically). Angles are signed: a mirror image is a
different scene.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from models.attention import RelAttention, mlp
from models.encoders import Elements
from models.geometry import EPS, REL_DIM, relative_features, to_local

ZONES = ("forward", "left", "right", "rear")


def zones(el: Elements) -> torch.Tensor:
    """Zone index (B, N) of every node by its bearing in the ego's frame (node 0 = ego,
    which belongs to the forward zone); -1 for padding."""
    d = to_local(el.pos, el.pos[:, :1], el.cs[:, :1])
    ang = torch.atan2(d[..., 1], d[..., 0])
    z = torch.full_like(ang, 3, dtype=torch.long)
    z = torch.where(ang.abs() <= math.pi / 3, 0, z)
    z = torch.where((ang > math.pi / 3) & (ang <= 2 * math.pi / 3), 1, z)
    z = torch.where((ang < -math.pi / 3) & (ang >= -2 * math.pi / 3), 2, z)
    z[:, 0] = 0
    return torch.where(el.mask, z, -1)


TIE_DISTANCE = 1e-3
"""K-NN distances are compared in buckets of this size [m] ..."""
TIE_BEARING = 1e-3
"""... and equal ones ordered by the sender's bearing in the receiver's frame, in buckets of
this size [rad]: regular procedural maps have exact ties, which float rounding after a
rigid motion would otherwise break differently (the choice stays rigid-motion invariant)."""


def knn_in_zone(pos: torch.Tensor, cs: torch.Tensor, zone: torch.Tensor, k: int
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices (B, N, k) of the k nearest other nodes of the same zone, and which exist.
    Ties (to TIE_DISTANCE) go to the smaller bearing in the receiver's frame (cs: headings)."""
    B, N, _ = pos.shape
    k = max(min(k, N - 1), 1)
    rel = to_local(pos[:, None], pos[:, :, None], cs[:, :, None])  # (B, N, N, 2): j seen by i
    dist = torch.sqrt((rel * rel).sum(-1) + 1e-12)
    bearing = torch.atan2(rel[..., 1], rel[..., 0])
    nb = 2 * round(math.pi / TIE_BEARING) + 2
    order = (torch.round(bearing.double() / TIE_BEARING) + nb / 2) / nb  # in (0, 1)
    # float64: a bucket index of ~1e5 leaves float32 no room for the bearing order.
    key = torch.round(dist.double() / TIE_DISTANCE) + 0.5 * order.double()
    ok = (zone[:, :, None] == zone[:, None]) & (zone[:, None] >= 0)
    ok &= ~torch.eye(N, dtype=torch.bool, device=pos.device)
    key = torch.where(ok, key, torch.inf)
    vals, idx = torch.topk(-key, k, dim=-1)
    return idx, torch.isfinite(vals)


def _gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (B, N, C), idx (B, N, k) -> (B, N, k, C)."""
    B, N, k = idx.shape
    # Flatten the neighbour lists to (B, N k) rows, gather their features, regroup per node.
    return torch.gather(x, 1, idx.reshape(B, N * k, 1).expand(B, N * k, x.shape[-1])).view(
        B, N, k, x.shape[-1])


class EGNNLayer(nn.Module):
    """One E(n)-equivariant message-passing layer on the zone subgraphs."""

    def __init__(self, d: int, max_step: float):
        super().__init__()
        self.max_step = max_step
        self.msg = mlp(2 * d + REL_DIM + 1, d, d)
        self.coord = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, 1))
        # Small-gain initialisation: coordinates start (almost) still and learn to move.
        nn.init.xavier_uniform_(self.coord[-1].weight, gain=1e-3)
        nn.init.zeros_(self.coord[-1].bias)
        self.node = mlp(2 * d, d, d)

    def forward(self, h: torch.Tensor, pos: torch.Tensor, el: Elements, nbr: torch.Tensor,
                emask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pj = _gather(pos, nbr)  # (B, N, k, 2)
        csj, vj = _gather(el.cs, nbr), _gather(el.vel, nbr)
        shape = pj.shape
        rel = relative_features(pos[:, :, None].expand(shape), el.cs[:, :, None].expand(shape),
                                el.vel[:, :, None].expand(shape), pj, csj, vj)
        diff = pos[:, :, None] - pj  # (B, N, k, 2) [m]
        r2 = (diff * diff).sum(-1, keepdim=True)
        e = emask[..., None].to(h.dtype)
        # The message MLP's first layer on cat(h_i, h_j, rel, r2), split by input block: the
        # node terms are projected once per node (B, N, D), not once per edge (B, N, k, D).
        first, D = self.msg[0], h.shape[-1]
        w_i, w_j, w_e = first.weight.split((D, D, first.in_features - 2 * D), 1)
        pre = ((h @ w_i.T + first.bias)[:, :, None] + _gather(h @ w_j.T, nbr)
               + torch.cat((rel, r2 / 900.0), -1) @ w_e.T)  # (B, N, k, D)
        m = self.msg[1:](pre) * e
        deg = e.sum(2).clamp(min=1.0)  # (B, N, 1)
        w = torch.tanh(self.coord(m)) * e  # (B, N, k, 1), bounded
        step = (diff / torch.sqrt(r2 + EPS) * w).sum(2) / deg  # |step| <= 1
        pos = torch.where(el.mask[..., None], pos + self.max_step * step, pos)
        h = h + self.node(torch.cat((h, m.sum(2) / deg), -1)) * el.mask[..., None]
        return h, pos


class ECSA(nn.Module):
    """Zones, K-NN EGNN layers, global zone graph, set cross-attention back to the nodes."""

    def __init__(self, d: int, heads: int, knn: int, layers: int, global_layers: int,
                 max_step: float):
        super().__init__()
        self.knn = knn
        self.egnn = nn.ModuleList(EGNNLayer(d, max_step) for _ in range(layers))
        self.pool = mlp(d, d, d)
        self.zone_emb = nn.Embedding(len(ZONES), d)
        self.empty = nn.Parameter(torch.zeros(len(ZONES), d))
        self.gmsg = nn.ModuleList(mlp(2 * d + REL_DIM, d, d) for _ in range(global_layers))
        self.gnode = nn.ModuleList(mlp(2 * d, d, d) for _ in range(global_layers))
        self.back = RelAttention(d, heads, REL_DIM)

    def forward(self, el: Elements) -> tuple[Elements, dict[str, torch.Tensor]]:
        zone = zones(el)  # (B, N)
        nbr, emask = knn_in_zone(el.pos, el.cs, zone, self.knn)
        h, pos = el.h, el.pos
        for layer in self.egnn:
            h, pos = layer(h, pos, el, nbr, emask)

        # Zone nodes: PointNet pooling, centre = mean position, velocity = sum.
        Z = len(ZONES)
        member = zone[:, None, :] == torch.arange(Z, device=zone.device)[None, :, None]  # (B,Z,N)
        count = member.sum(-1, keepdim=True)  # (B, Z, 1)
        present = count.squeeze(-1) > 0  # (B, Z)
        g = self.pool(h)[:, None].masked_fill(~member[..., None], -1e4).amax(2)  # (B, Z, D)
        g = torch.where(present[..., None], g, self.empty[None])
        g = g + self.zone_emb.weight[None]
        mf = member[..., None].to(h.dtype)
        centre = (mf * pos[:, None]).sum(2) / count.clamp(min=1)
        centre = torch.where(present[..., None], centre, pos[:, :1])  # empty: at the ego
        vel = (mf * el.vel[:, None]).sum(2)  # (B, Z, 2)
        cs = el.cs[:, :1].expand(-1, Z, -1)  # zone nodes take the ego's heading
        gshape = (centre.shape[0], Z, Z, 2)
        grel = relative_features(centre[:, :, None].expand(gshape), cs[:, :, None].expand(gshape),
                                 vel[:, :, None].expand(gshape), centre[:, None].expand(gshape),
                                 cs[:, None].expand(gshape), vel[:, None].expand(gshape))
        eye = torch.eye(Z, dtype=torch.bool, device=h.device)
        gmask = (present[:, None, :] & ~eye)[..., None].to(h.dtype)  # (B, Z, Z, 1)
        for msg, node in zip(self.gmsg, self.gnode, strict=True):
            m = msg(torch.cat((g[:, :, None].expand(-1, -1, Z, -1),
                               g[:, None].expand(-1, Z, -1, -1), grel), -1)) * gmask
            g = g + node(torch.cat((g, m.sum(2) / gmask.sum(2).clamp(min=1.0)), -1))

        # Set cross-attention: every node reads the zone nodes, seen from its own frame.
        N = h.shape[1]
        rshape = (h.shape[0], N, Z, 2)
        rel = relative_features(pos[:, :, None].expand(rshape), el.cs[:, :, None].expand(rshape),
                                el.vel[:, :, None].expand(rshape), centre[:, None].expand(rshape),
                                cs[:, None].expand(rshape), vel[:, None].expand(rshape))
        # The zone nodes are the same keys for every node of a sample: shared, not expanded.
        h2 = self.back(h[:, :, None], g, present, rel)[:, :, 0]
        h = torch.where(el.mask[..., None], h2, h)
        # The decoders keep the true element poses; the EGNN coordinates are returned beside.
        out = Elements(h, el.pos, el.cs, el.vel, el.mask, el.n_agents)
        return out, {"zone": zone, "coords": pos, "zone_centre": centre, "zone_present": present}
