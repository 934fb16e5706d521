"""Where a model runs: ``--device auto|cpu|cuda``, one helper for every command.

The CPU is the default and CI's path. On CUDA the model and its batches live on the GPU and
the forward passes run under bf16 autocast (the losses and the optimiser stay float32);
physics, MPC and the data pipeline stay on the CPU. Random draws are made on the CPU
whatever the device (models.parallel), so a run's batch order, perturbations and masks do
not depend on it; its float results do (bf16, other kernels), so a device is part of a
training recipe and of a closed-loop run's config.
"""

from __future__ import annotations

import contextlib

import torch

DEVICES = ("auto", "cpu", "cuda")


def resolve_device(name: str) -> torch.device:
    """``auto`` (CUDA where a GPU is visible, else the CPU), ``cpu`` or ``cuda``; a
    ValueError in one line for an unknown name or ``cuda`` without a GPU."""
    if name not in DEVICES:
        raise ValueError(f"device must be one of {DEVICES}, got {name!r}")
    if name == "cuda" and not torch.cuda.is_available():
        build = f"CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
        raise ValueError(f"device 'cuda': no CUDA GPU is visible to torch ({torch.__version__}, "
                         f"{build}); use --device cpu or auto")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(name)


def autocast(device: torch.device):
    """bf16 autocast on CUDA; nothing on the CPU (bf16 there is slower on machines without
    AMX / AVX-512-BF16, and would change CI's numbers)."""
    if device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def to_device(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    """Every tensor of a batch on ``device`` (a no-op for tensors already there)."""
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def device_name(device: torch.device) -> str:
    """The device in words, for results: ``cpu`` or the GPU's name."""
    if device.type == "cuda":
        return f"cuda ({torch.cuda.get_device_name(device)})"
    return "cpu"
