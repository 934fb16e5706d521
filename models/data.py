"""torch ``Dataset`` and collate over the demonstration shards (sim.shards, sim.schema: no
simulator import)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from sim.schema import META, META_KEYS, SAMPLE, SAMPLE_KEYS
from sim.shards import DatasetReader

# From the schema: floats stay float32, integers become int64 indices, bools masks.
_FLOAT = {k for k, f in {**SAMPLE, **META}.items() if f.dtype.startswith("float")}
_LONG = {k for k, f in {**SAMPLE, **META}.items() if f.dtype.startswith("int")}


def to_tensors(sample: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """numpy sample -> tensors: float32 features, int64 indices, bool masks."""
    out = {}
    for k, v in sample.items():
        if k in _FLOAT:
            out[k] = torch.as_tensor(np.asarray(v, np.float32))
        elif k in _LONG:
            out[k] = torch.as_tensor(np.asarray(v, np.int64))
        elif k == "seed":
            out[k] = torch.as_tensor(np.asarray(v).astype(np.int64))  # wraps above 2**63
        else:
            out[k] = torch.as_tensor(np.asarray(v, bool))
    return out


class DemoDataset(Dataset):
    """Samples of one split of a generated dataset, as dicts of tensors.

    The shards are checked (manifest, format version, checksums) when the dataset opens.
    """

    def __init__(self, root: Path | str, split: str | None = "train", verify: bool = True):
        self.reader = DatasetReader(root, split, verify=verify)

    def __len__(self) -> int:
        return len(self.reader)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return to_tensors(self.reader[i])


def collate(batch: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Stack samples into a batch (every array has a fixed, padded shape)."""
    if not batch:
        raise ValueError("collate: empty batch")
    keys = SAMPLE_KEYS + META_KEYS
    missing = [k for k in keys if k not in batch[0]]
    if missing:
        raise ValueError(f"collate: samples lack {missing}")
    return {k: torch.stack([b[k] for b in batch]) for k in keys}
