"""Memory queue of hard motion samples (FUMP, CPTR).

Entries are other vehicles' ground-truth futures (T x 3: x, y, yaw) in *their own* frames,
with the motion loss the model had on them, so they compare directly with the ego's
stage-1 plan in the ego's frame. The rule, per training batch:

1. eps_t = gamma * eps_{t-1} + (1 - gamma) * mean(batch losses)   (eps_0 = 0);
2. every sample whose loss exceeds eps_t enters, in batch order: into a free slot while
   the queue is not full, otherwise in place of the entry with the lowest loss;
3. then one random entry is replaced by one random sample of the batch.

The queue lives in buffers (saved in the checkpoint) and is frozen outside training.
"""

from __future__ import annotations

import heapq

import torch
from torch import nn


class MemoryQueue(nn.Module):
    def __init__(self, capacity: int, T: int, gamma: float):
        super().__init__()
        if capacity < 1:
            raise ValueError(f"memory capacity must be >= 1, got {capacity}")
        if not 0.0 <= gamma < 1.0:
            raise ValueError(f"memory gamma must be in [0, 1), got {gamma}")
        self.capacity, self.gamma = capacity, gamma
        self.register_buffer("traj", torch.zeros(capacity, T, 3))
        self.register_buffer("loss", torch.zeros(capacity))
        self.register_buffer("size", torch.zeros((), dtype=torch.long))
        self.register_buffer("threshold", torch.zeros(()))

    def __len__(self) -> int:
        return int(self.size)

    @torch.no_grad()
    def update(self, traj: torch.Tensor, loss: torch.Tensor,
               generator: torch.Generator | None = None) -> int:
        """Offer samples ``traj`` (n, T, 3) with losses (n,): :meth:`admit`, then
        :meth:`refresh`. Returns how many were admitted."""
        n = self.admit(traj, loss)
        self.refresh(traj, loss, generator)
        return n

    @torch.no_grad()
    def admit(self, traj: torch.Tensor, loss: torch.Tensor) -> int:
        """Steps 1 and 2 of the rule; returns how many samples were admitted."""
        if traj.shape[0] != loss.shape[0] or traj.shape[1:] != self.traj.shape[1:]:
            raise ValueError(f"memory update: traj {tuple(traj.shape)} and loss "
                             f"{tuple(loss.shape)} do not match ({tuple(self.traj.shape[1:])} "
                             f"per entry)")
        if traj.shape[0] == 0:
            return 0
        self.threshold.mul_(self.gamma).add_((1.0 - self.gamma) * loss.mean())
        admitted = torch.nonzero(loss > self.threshold).flatten().tolist()
        size = int(self.size)
        heap = list(zip(self.loss[:size].tolist(), range(size), strict=True))
        heapq.heapify(heap)
        slot_of: dict[int, int] = {}  # slot -> candidate (a later candidate overwrites)
        cand_loss = loss.tolist()
        for c in admitted:
            if size < self.capacity:
                slot, size = size, size + 1
                heapq.heappush(heap, (cand_loss[c], slot))
            else:
                slot = heap[0][1]  # the lowest-loss entry
                heapq.heapreplace(heap, (cand_loss[c], slot))
            slot_of[slot] = c
        if slot_of:
            slots = torch.tensor(list(slot_of), dtype=torch.long)
            cands = torch.tensor(list(slot_of.values()), dtype=torch.long)
            self.traj[slots] = traj[cands].to(self.traj)
            self.loss[slots] = loss[cands].to(self.loss)
        self.size.fill_(size)
        return len(admitted)

    @torch.no_grad()
    def refresh(self, traj: torch.Tensor, loss: torch.Tensor,
                generator: torch.Generator | None = None) -> None:
        """Step 3: one random entry is replaced by one random sample of the batch."""
        size, n = int(self.size), traj.shape[0]
        if size == 0 or n == 0:
            return
        j = int(torch.randint(size, (1,), generator=generator))
        i = int(torch.randint(n, (1,), generator=generator))
        self.traj[j], self.loss[j] = traj[i], loss[i]

    def match(self, plan: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The entry nearest to each plan (..., T, 3) (mean xy distance), and whether the
        queue had any. Returns (..., T, 3) and a bool (...) mask."""
        lead = plan.shape[:-2]
        size = int(self.size)
        if size == 0:
            return torch.zeros_like(plan), torch.zeros(lead, dtype=torch.bool, device=plan.device)
        mem = self.traj[:size]  # (C, T, 3)
        flat = plan.reshape(-1, *plan.shape[-2:])  # (n, T, 3): every plan of every sample
        d = torch.sqrt(((flat[:, None, :, :2] - mem[None, :, :, :2]) ** 2).sum(-1) + 1e-6)
        best = d.mean(-1).argmin(-1)  # (n,)
        # The matched entries back in the plans' shape (..., T, 3).
        return mem[best].reshape(plan.shape), torch.ones(lead, dtype=torch.bool,
                                                         device=plan.device)
