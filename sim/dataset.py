"""Demonstration datasets: samples from logged episodes (the files: sim.shards).

Layout of a dataset folder::

    manifest.json          format version, generator config, seeds, counts, checksums, splits
    config.json            the generator config (written first; resume checks it)
    shard-00000.npz        samples and scene logs of scenes [0, k)
    shard-00000.json       the shard's checksum and counts (written after the shard)
    ...

Shards are zip files of ``.npy`` arrays (readable by ``numpy.load(allow_pickle=False)``)
written with fixed timestamps, so the same scenes give the same bytes, and written to a
temporary file then renamed, so an interrupted run leaves no torn shard.
"""

from __future__ import annotations

import json

import numpy as np

from sim.episode import EpisodeLog
from sim.labels import classify, episode_labels, episode_quality, vehicle_lanes
from sim.perception import History, NoiseConfig, SampleConfig, build_sample
from sim.routes import current_lane, planner_route
from sim.scenarios import FAMILY_NAMES, MANOEUVRES, graph_for
from sim.schema import COL, FORMAT_VERSION, META_KEYS, SAMPLE_KEYS  # noqa: F401 (re-exported)
from sim.shards import (  # noqa: F401 (re-exported: the dataset's files)
    SPLITS,
    DatasetError,
    DatasetReader,
    ShardInfo,
    demonstration_counts,
    read_arrays,
    scene_split,
    write_arrays,
)

# --- samples from an episode ---------------------------------------------------------------


def episode_samples(log: EpisodeLog, cfg: SampleConfig, scene: int,
                    sample_hz: float = 2.0, only: np.ndarray | None = None,
                    noise: NoiseConfig | None = None, rng: np.random.Generator | None = None,
                    route: str = "road") -> dict[str, np.ndarray]:
    """Every ego sample of a logged episode, stacked: sample keys + meta keys. ``only``
    keeps the sampling instants at those frames (a closed-loop log's replanning frames);
    ``noise`` corrupts the other agents' observations (robustness studies; drawn from
    ``rng``), never the futures. ``route`` (sim.routes.ROUTE_MODES) is what each sample is
    told of the ego's route: the roadblocks of its scene route (``road``), the lane route
    its expert followed at that frame (``expert_lane``) or its initial lane route."""
    graph = graph_for(log.scenario.map)
    dt = float(log.time[1] - log.time[0])
    hist = History(log.states, log.valid, log.size, log.cls, dt)
    every = int(round(1.0 / (sample_hz * dt)))
    first = int(round(cfg.history * cfg.step / dt))
    last = len(log.time) - 1 - int(round(cfg.future * cfg.step / dt))
    frames = list(range(first, last + 1, every))
    if only is not None:
        keep = set(np.asarray(only, int).tolist())
        frames = [f for f in frames if f in keep]
    _, lanes = vehicle_lanes(log, every=int(round(cfg.step / dt)))
    step = int(round(cfg.step / dt))
    out: dict[str, list] = {k: [] for k in SAMPLE_KEYS + META_KEYS}
    family = FAMILY_NAMES.index(log.scenario.family)
    initial = log.scenario.ego_route
    for f in frames:
        expert = log.ego_route_at(f)
        smp = build_sample(hist, f, 0, graph, cfg,
                           route=planner_route(route, graph, initial, expert), noise=noise,
                           rng=rng)
        # Each agent's manoeuvre over the sample's window (history and future).
        lo, hi = (f - cfg.history * step) // step, (f + cfg.future * step) // step
        labels = np.full(cfg.max_agents, -1, np.int8)
        for a, vid in enumerate(smp["agent_id"]):
            if vid < 0:
                break
            w = slice(lo * step, hi * step + 1, step)
            labels[a] = MANOEUVRES.index(classify(
                graph, log.states[w, vid, :2], log.states[w, vid, COL["yaw"]],
                log.states[w, vid, COL["speed"]], lanes[lo:hi + 1, vid]))
        recovering = np.zeros(cfg.max_agents, bool)
        if log.disturbed is not None and log.disturbed.any():
            # A future step is a label only if no burst touched the vehicle between the
            # sample time and that step; a burst inside the history makes it a recovery.
            ids = smp["agent_id"]
            real = ids >= 0
            dist = log.disturbed[:, np.maximum(ids, 0)] & real[None]  # (F, A)
            ff = f + step * np.arange(1, cfg.future + 1)
            hit = np.stack([dist[f + 1:min(g, len(dist) - 1) + 1].any(0) for g in ff], 1)
            smp["agent_fut_valid"] &= ~hit
            smp["agent_fut"][~smp["agent_fut_valid"]] = 0.0
            past = dist[max(f - cfg.history * step, 0):f + 1].any(0)
            recovering = past & smp["agent_fut_valid"].all(1) & real
        for k in SAMPLE_KEYS:
            out[k].append(smp[k])
        out["agent_recovering"].append(recovering)
        out["agent_id"].append(smp["agent_id"])
        out["agent_label"].append(labels)
        out["scene"].append(scene)
        out["family"].append(family)
        out["time"].append(log.time[f])
        out["seed"].append(log.scenario.seed)
        out["frame"].append(f)
        out["expert_lane"].append(current_lane(graph, expert, log.states[f, 0, :2],
                                               float(log.states[f, 0, COL["yaw"]])))
    dtypes = {"scene": np.int32, "family": np.int8, "time": np.float32, "seed": np.uint64,
              "frame": np.int16, "expert_lane": np.int16}
    return {k: np.asarray(v, dtype=dtypes.get(k)) if k in dtypes else np.stack(v)
            for k, v in out.items()}


def scene_record(log: EpisodeLog) -> dict:
    """Scene-level arrays of one episode: its log, labels and quality figures."""
    q = episode_quality(log)
    return {
        "json": json.dumps(log.scenario.to_dict() | {"final_routes": log.routes},
                           sort_keys=True),
        "states": log.states.astype(np.float32), "valid": log.valid, "size": log.size,
        "cls": log.cls, "labels": np.array([MANOEUVRES.index(x) for x in episode_labels(log)],
                                           np.int8),
        "collision": q["collision"], "offroad": len(q["offroad_vehicles"]),
        "comfort": q["comfort_fraction"],
    }


def pack_scenes(scenes: list[dict], index: list[int]) -> dict[str, np.ndarray]:
    """Scene records padded to the largest vehicle count, as ``scene_*`` arrays."""
    n_max = max(s["states"].shape[1] for s in scenes)
    F = max(s["states"].shape[0] for s in scenes)
    k = len(scenes)
    C = scenes[0]["states"].shape[2]
    states = np.zeros((k, F, n_max, C), np.float32)
    valid = np.zeros((k, F, n_max), bool)
    size = np.zeros((k, n_max, 2), np.float32)
    cls = np.full((k, n_max), -1, np.int8)
    labels = np.full((k, n_max), -1, np.int8)
    for i, s in enumerate(scenes):
        f, n = s["states"].shape[:2]
        states[i, :f, :n], valid[i, :f, :n] = s["states"], s["valid"]
        size[i, :n], cls[i, :n], labels[i, :n] = s["size"], s["cls"], s["labels"]
    return {
        "scene_index": np.asarray(index, np.int32), "scene_json": np.array([s["json"] for s in
                                                                             scenes]),
        "scene_states": states, "scene_valid": valid, "scene_size": size, "scene_cls": cls,
        "scene_labels": labels,
        "scene_collision": np.array([s["collision"] for s in scenes], bool),
        "scene_offroad": np.array([s["offroad"] for s in scenes], np.int16),
        "scene_comfort": np.array([s["comfort"] for s in scenes], np.float32),
    }


