"""The foundation demo: a dozen vehicles driven headless on a procedural map.

Writes ``topdown.png`` (map, trajectories, final poses), ``summary.json`` and
``config.toml`` (the resolved config) to the run folder.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from experiments.config import save_toml, to_dict, write_json
from sim.episode import run_episode
from sim.experts import random_route
from sim.roads import MapConfig
from sim.scenarios import Scenario, ScenarioConfig, graph_for
from sim.world import World, WorldConfig, sample_spawns


@dataclass(frozen=True)
class DemoConfig:
    """Arguments of ``fump demo``."""

    map: MapConfig = field(default_factory=lambda: MapConfig(family="curve", length=400.0))
    """The procedural map."""
    world: WorldConfig = field(default_factory=WorldConfig)
    """Physics and control periods."""
    vehicles: int = 12
    """Number of vehicles (cars, with a van and a truck among them from 6 on)."""
    duration: float = 20.0
    """Simulated time [s]."""
    seed: int = 0
    """Seed of spawns and routes."""
    log_hz: float = 10.0
    """Logging rate [Hz]."""

    def __post_init__(self) -> None:
        # The demo is the scene rollout (sim.episode.run_episode): ScenarioConfig's range.
        if not 5.0 <= self.duration <= 600.0:
            raise ValueError(f"DemoConfig.duration must be in [5, 600] s, got {self.duration}")


def vehicle_classes(n: int) -> list[str]:
    classes = ["car"] * n
    if n >= 6:
        classes[n // 3], classes[2 * n // 3] = "van", "truck"
    return classes


def demo_scenario(cfg: DemoConfig) -> Scenario:
    """The demo's scene: random spawns and routes on the map of ``cfg``."""
    rng = np.random.default_rng(cfg.seed)
    graph = graph_for(cfg.map)
    classes = vehicle_classes(cfg.vehicles)
    spawns = sample_spawns(graph, classes, rng)
    routes = [random_route(graph, sp.lane, rng, min_length=cfg.duration * 25) for sp in spawns]
    return Scenario(family="demo", intent="cruise", map=cfg.map, classes=classes,
                    spawns=spawns, routes=routes, seed=cfg.seed)


def run_demo(cfg: DemoConfig, out: Path, progress: bool = True) -> dict:
    scn = demo_scenario(cfg)
    graph = graph_for(cfg.map)
    t0 = time.perf_counter()
    world = World(graph, scn.classes, cfg.world)  # built once more to time it and to draw
    build_s = time.perf_counter() - t0
    sc = ScenarioConfig(duration=cfg.duration, log_hz=cfg.log_hz, world=cfg.world)
    frames = int(round(cfg.duration * cfg.log_hz)) + 1
    full: list[np.ndarray] = []  # every physics field, not only the log's columns
    bar = tqdm(total=frames, desc="demo", unit="frame", disable=not progress)

    def frame(i: int, st) -> None:
        full.append(st.as_array())
        bar.update()

    t0 = time.perf_counter()
    ep = run_episode(scn, sc, on_frame=frame)
    wall = time.perf_counter() - t0
    bar.close()
    log = np.stack(full)  # (T, N, 17)
    out.mkdir(parents=True, exist_ok=True)
    save_toml(out / "config.toml", cfg)
    np.save(out / "states.npy", log)
    _plot(graph, world, log, out / "topdown.png", cfg)
    dist = np.sum(np.linalg.norm(np.diff(log[:, :, :2], axis=0), axis=2), axis=0)
    offroad = ep.offroad.sum(axis=0)
    contacts = [(round(float(ep.time[f]), 3), int(i), int(j)) for f, i, j in ep.contacts]
    pairs = sorted({(i, j) for _, i, j in contacts})
    summary = {
        "config": to_dict(cfg),
        "vehicles": [{"id": i, "class": c, "distance_m": round(float(dist[i]), 2),
                      "mean_speed_mps": round(float(dist[i] / cfg.duration), 2),
                      "offroad_log_steps": int(offroad[i]), "route_lanes": ep.routes[i]}
                     for i, c in enumerate(scn.classes)],
        "contact_pairs": [list(p) for p in pairs],
        "first_contacts": [{"time": t, "pair": [i, j]} for t, i, j in contacts[:20]],
        "offroad_vehicles": int(np.sum(offroad > 0)),
        "upright": bool(np.all(log[:, :, 4] > 0.9)),
        "build_seconds": round(build_s, 3),
        "wall_seconds": round(wall, 3),
        "real_time_factor": round(cfg.duration / wall, 1),
    }
    write_json(out / "summary.json", summary)
    return summary


def _plot(graph, world, log, path: Path, cfg: DemoConfig) -> None:
    from sim.topdown import draw_map, draw_vehicles, figure_for

    fig, ax = figure_for(graph)
    draw_map(ax, graph)
    colors = [f"C{i % 10}" for i in range(world.n)]
    for i in range(world.n):
        ax.plot(log[:, i, 0], log[:, i, 1], color=colors[i], lw=1.2, alpha=0.9)
    last = log[-1]
    draw_vehicles(ax, last[:, :2], last[:, 2], world.size, colors,
                  labels=[str(i) for i in range(world.n)])
    ax.set_title(f"{cfg.map.family}: {world.n} vehicles, {cfg.duration:.0f} s, seed {cfg.seed}")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
