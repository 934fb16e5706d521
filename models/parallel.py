"""Data-parallel training where a step's result does not depend on how the batch is split.

Under DDP (experiments.stages.train, launched by ``torchrun``) every process holds a contiguous
slice of the global batch and the gradients are averaged over processes. Three things would
still make a two-process step differ from a one-process step with the same global batch;
each has a helper here, and outside ``torch.distributed`` each helper is the identity:

- **per-sample random draws** (recovery perturbation, ego-state dropout, state mask):
  :class:`BatchGenerator` draws for the whole global batch on every process and hands out
  this process's rows, so sample i gets the same numbers whatever the split and every
  process's generator stays in step;
- **means over a variable count** (valid trajectories, agents): :func:`global_count` is the
  count over the whole batch divided by the world size, so that DDP's gradient average is
  the global mean (DETR's ``num_boxes`` all-reduce);
- **the memory queue** of hard samples, replicated on every process: :func:`gather_rows`
  concatenates every process's candidates in batch order, so each process updates its copy
  with the samples a single process would have seen.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.distributed as dist


def world() -> tuple[int, int]:
    """(rank, world size); (0, 1) outside an initialised process group."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


@dataclass(frozen=True)
class BatchGenerator:
    """A step's generator and this process's rows ``start : start + n`` of the global batch
    of ``total`` samples."""

    generator: torch.Generator
    total: int
    start: int = 0

    def rand(self, n: int, *shape: int, device: torch.device | str | None = None
             ) -> torch.Tensor:
        """Uniform [0, 1) draws (n, *shape) for this process's n samples (the global batch's
        rows ``start : start + n`` of one (total, *shape) draw), drawn on the CPU and moved
        to ``device``."""
        if self.start + n > self.total:
            raise ValueError(f"BatchGenerator: rows {self.start}:{self.start + n} of a "
                             f"{self.total}-sample batch")
        draw = torch.rand(self.total, *shape, generator=self.generator)
        return draw[self.start:self.start + n].to(device or "cpu")


Generator = torch.Generator | BatchGenerator | None


def rand(generator: Generator, n: int, *shape: int,
         device: torch.device | str | None = None) -> torch.Tensor:
    """Per-sample uniform draws (n, *shape): a plain generator draws n rows, a
    :class:`BatchGenerator` this process's rows of the global batch. The draws are made on
    the CPU (the generators are CPU generators) and moved to ``device``: the same numbers
    on every device."""
    if isinstance(generator, BatchGenerator):
        return generator.rand(n, *shape, device=device)
    return torch.rand(n, *shape, generator=generator).to(device or "cpu")


def base(generator: Generator) -> torch.Generator | None:
    """The underlying torch generator (for draws that are not per sample)."""
    return generator.generator if isinstance(generator, BatchGenerator) else generator


def global_count(n: torch.Tensor) -> torch.Tensor:
    """The denominator of a batch mean: max(count over the whole batch, 1) / world size."""
    n = n.detach()
    rank, size = world()
    if size == 1:
        return n.clamp(min=1.0)
    total = n.clone()
    dist.all_reduce(total)
    return total.clamp(min=1.0) / size


def gather_rows(x: torch.Tensor) -> torch.Tensor:
    """Every process's ``x`` (n_r, ...) concatenated in rank order (= batch order, the
    processes holding consecutive slices); ``x`` itself with one process."""
    rank, size = world()
    if size == 1:
        return x
    n = torch.tensor([x.shape[0]], dtype=torch.long)
    sizes = [torch.zeros_like(n) for _ in range(size)]
    dist.all_gather(sizes, n)
    most = int(max(int(s) for s in sizes))
    padded = x.new_zeros((most, *x.shape[1:]))
    padded[: x.shape[0]] = x
    parts = [torch.empty_like(padded) for _ in range(size)]
    dist.all_gather(parts, padded)
    return torch.cat([p[: int(s)] for p, s in zip(parts, sizes, strict=True)])


def mean_over_processes(values: dict[str, float]) -> dict[str, float]:
    """Each value averaged over the processes (the global batch's loss parts, every part
    being a mean whose denominator is :func:`global_count` or an equal-size slice)."""
    rank, size = world()
    if size == 1 or not values:
        return values
    keys = list(values)
    t = torch.tensor([values[k] for k in keys], dtype=torch.float64)
    dist.all_reduce(t)
    return {k: float(v) / size for k, v in zip(keys, t.tolist(), strict=True)}
