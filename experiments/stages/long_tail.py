"""The long tail as the paper builds NuScenes-LT, open and closed loop (docs/metrics.md).

OPTICS (scikit-learn) on flattened expert ego futures (ego-frame positions, the samples'
``agent_fut[:, 0]``); clusters are extracted from the OPTICS ordering DBSCAN-style at
reachability ``eps`` and ranked by size; the *tail* is the k smallest clusters (never the
largest). Open loop (``fump eval-open``) the split's own samples are clustered and the tail
is their samples in those clusters. Closed loop (``fump eval-closed --tail-data D``) the
clusters are fitted once on the training split of D, and a scene is long-tail when a window
of its reference expert's ego trajectory falls in a tail cluster: one 3 s window every
0.5 s from the hand-over (the samples' horizon and rate), each assigned to the cluster of
its nearest core sample within ``eps`` (none beyond: noise, as DBSCAN labels it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.dataset import DatasetReader
from sim.files import write_atomic
from sim.geometry import to_frame
from sim.schema import COL


@dataclass(frozen=True)
class TailConfig:
    """How the closed loop's long-tail clusters are found (the open-loop split has its own
    fields, EvalOpenConfig's ``lt_clusters`` and ``optics_*``). The defaults were chosen on
    the dev scenes (root 7000, 10 per held-out family; tail data: 300 scenes of the default
    mix; docs/results/2026-12-24-later.md): the 4 smallest of 5 clusters at
    eps 1 m, min_samples 20 hold 18 % of the scenes (U-turns, roundabouts, left turns)."""

    clusters: int = 4
    """k: the tail is the k smallest OPTICS clusters."""
    min_samples: int = 20
    """OPTICS min_samples."""
    eps: float = 1.0
    """Reachability at which clusters are extracted from the OPTICS ordering [m, distance
    between flattened futures]."""
    max_samples: int = 20_000
    """The training futures clustered at most (a seeded draw beyond: OPTICS grows faster
    than linearly)."""

    def __post_init__(self) -> None:
        if self.clusters < 1 or self.min_samples < 2 or self.max_samples < 2 * self.min_samples:
            raise ValueError("TailConfig: clusters >= 1, min_samples >= 2 and max_samples >= "
                             "2 * min_samples are required")
        if not (math.isfinite(self.eps) and self.eps > 0):
            raise ValueError(f"TailConfig.eps must be positive, got {self.eps!r}")


@dataclass(frozen=True)
class TailModel:
    """Fitted clusters: the core samples (C, D) with their cluster labels, the kept (tail)
    clusters and every cluster's size."""

    core: np.ndarray
    core_label: np.ndarray
    kept: tuple[int, ...]
    sizes: dict[int, int]
    eps: float
    noise: int
    samples: int

    def assign(self, x: np.ndarray) -> np.ndarray:
        """(M,) the cluster of each flattened future (M, D): its nearest core sample's, if
        that lies within eps, else -1."""
        x = np.asarray(x, float).reshape(len(x), -1)
        if not len(x) or not len(self.core):
            return np.full(len(x), -1)
        # |x - c|^2 = |x|^2 + |c|^2 - 2 x.c: (M, C), never (M, C, D)
        d2 = ((x * x).sum(1)[:, None] + (self.core * self.core).sum(1)[None, :]
              - 2.0 * x @ self.core.T)
        j = np.argmin(d2, axis=1)
        near = d2[np.arange(len(x)), j] <= self.eps ** 2 + 1e-9
        return np.where(near, self.core_label[j], -1)

    def in_tail(self, windows: np.ndarray) -> bool:
        """A scene's windows (W, T, 2): whether any falls in a tail cluster."""
        return bool(np.isin(self.assign(windows), self.kept).any())

    def info(self) -> dict:
        return {"clusters": len(self.sizes), "noise": self.noise, "samples": self.samples,
                "cluster_sizes": sorted(self.sizes.values()),
                "kept": list(self.kept), "kept_sizes": [self.sizes[k] for k in self.kept]}

    def save(self, path: Path) -> None:
        import io

        buf = io.BytesIO()
        np.savez(buf, core=self.core, core_label=self.core_label,
                 kept=np.asarray(self.kept, int), size_ids=np.array(list(self.sizes), int),
                 size_counts=np.array(list(self.sizes.values()), int),
                 meta=np.array([self.eps, self.noise, self.samples], float))
        write_atomic(path, buf.getvalue())

    @classmethod
    def load(cls, path: Path) -> TailModel:
        with np.load(path) as z:
            eps, noise, samples = z["meta"]
            return cls(z["core"], z["core_label"], tuple(int(k) for k in z["kept"]),
                       dict(zip(z["size_ids"].tolist(), z["size_counts"].tolist(),
                                strict=True)), float(eps), int(noise), int(samples))


def fit(futures: np.ndarray, cfg: TailConfig) -> tuple[np.ndarray, TailModel]:
    """OPTICS on flattened futures (N, T, 2): (labels (N,), the model). Fewer than
    2 * min_samples futures give no clusters."""
    from sklearn.cluster import OPTICS

    x = np.asarray(futures, float).reshape(len(futures), -1)
    if len(x) < 2 * cfg.min_samples:
        return np.full(len(x), -1), TailModel(np.zeros((0, x.shape[1])), np.zeros(0, int),
                                              (), {}, cfg.eps, len(x), len(x))
    optics = OPTICS(min_samples=cfg.min_samples, cluster_method="dbscan", eps=cfg.eps)
    labels = optics.fit(x).labels_
    ids, counts = np.unique(labels[labels >= 0], return_counts=True)
    order = ids[np.argsort(counts, kind="stable")]
    kept = tuple(int(k) for k in order[: min(cfg.clusters, len(order) - 1)])
    core = (optics.core_distances_ <= cfg.eps) & (labels >= 0)
    model = TailModel(x[core], labels[core], kept,
                      {int(i): int(c) for i, c in zip(ids, counts, strict=True)}, cfg.eps,
                      int((labels < 0).sum()), len(x))
    return labels, model


def fit_on_data(data: Path | str, cfg: TailConfig, split: str = "train", seed: int = 0
                ) -> TailModel:
    """The closed-loop tail model: clusters of the ego futures of ``data``'s ``split`` (the
    complete ones; at most ``max_samples``, a seeded draw)."""
    reader = DatasetReader(data, split)
    if len(reader) == 0:
        raise ValueError(f"{data}: the {split} split has no samples to find the tail in")
    arr = reader.arrays(("agent_fut", "agent_fut_valid"))
    fut = np.asarray(arr["agent_fut"])[:, 0, :, :2]
    full = np.asarray(arr["agent_fut_valid"])[:, 0].all(-1)
    fut = fut[full]
    if len(fut) > cfg.max_samples:
        pick = np.random.default_rng(seed).choice(len(fut), cfg.max_samples, replace=False)
        fut = fut[np.sort(pick)]
    return fit(fut, cfg)[1]


def ego_windows(states: np.ndarray, start: int, step: int, horizon: int) -> np.ndarray:
    """(W, horizon, 2) the ego's future positions in its own frame at frames start,
    start + step, ... (every window complete within ``states`` (F, N, C) at the log rate;
    ``step`` log frames between future points and between windows), as a sample's
    ``agent_fut[0]`` holds them (sim.perception.build_sample)."""
    F = len(states)
    frames = np.arange(start, F - step * horizon, step)
    out = np.zeros((len(frames), horizon, 2))
    for w, f in enumerate(frames):
        fut = states[f + step * np.arange(1, horizon + 1), 0, :2]
        out[w] = to_frame(fut, states[f, 0, :2], float(states[f, 0, COL["yaw"]]))
    return out
