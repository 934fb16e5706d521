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

from experiments.kit.config import save_toml, to_dict, write_json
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


ZOOM_M = 70.0
"""Side of the zoomed panel [m]: cars about 40 px long, ids readable."""


def zoom_centre(xy: np.ndarray, side: float = ZOOM_M) -> np.ndarray:
    """The final position whose side × side square holds the most final positions (ties: the
    lower index), so the zoomed panel shows the densest part of the scene."""
    inside = (np.abs(xy[:, None, :] - xy[None, :, :]) <= side / 2 - 5).all(-1).sum(1)
    return xy[int(np.argmax(inside))]


def _plot(graph, world, log, path: Path, cfg: DemoConfig) -> None:
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Rectangle

    from sim.topdown import draw_map, draw_vehicles

    colors = [f"C{i % 10}" for i in range(world.n)]
    last = log[-1]
    fig, (whole, zoom) = plt.subplots(1, 2, figsize=(14, 7.2),
                                      gridspec_kw={"width_ratios": [1, 1]})
    c = zoom_centre(last[:, :2])
    half = ZOOM_M / 2
    for ax in (whole, zoom):
        draw_map(ax, graph, show_centerlines=ax is zoom)
        for i in range(world.n):
            ax.plot(log[:, i, 0], log[:, i, 1], color=colors[i], lw=1.4, alpha=0.9)
            ax.plot(log[0, i, 0], log[0, i, 1], "o", ms=4, mfc="white", mec=colors[i],
                    zorder=6)
    whole.scatter(last[:, 0], last[:, 1], s=30, c=colors, edgecolors="black", zorder=7)
    for i in range(world.n):
        whole.annotate(str(i), last[i, :2], xytext=(4, 4), textcoords="offset points",
                       fontsize=8, weight="bold", color="black", zorder=8)
    whole.add_patch(Rectangle(c - half, ZOOM_M, ZOOM_M, fill=False, ec="white", lw=1.2,
                              ls="--", zorder=8))
    whole.set_title("whole map: paths, final positions (id)")
    draw_vehicles(zoom, last[:, :2], last[:, 2], world.size, colors,
                  labels=[str(i) for i in range(world.n)], fontsize=9)
    zoom.set_xlim(c[0] - half, c[0] + half)
    zoom.set_ylim(c[1] - half, c[1] + half)
    zoom.set_title(f"zoom ({ZOOM_M:.0f} m): final poses at t = {cfg.duration:.0f} s")
    for ax in (whole, zoom):
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
    handles = [Line2D([], [], color="C0", lw=1.4, label=f"path over {cfg.duration:.0f} s"),
               Line2D([], [], marker="o", ls="", mfc="white", mec="C0", label="start"),
               Patch(fc="C0", ec="black", label="final pose (id; tick: heading)")]
    fig.legend(handles=handles, loc="lower center", ncol=3, fontsize=9, frameon=False)
    fig.suptitle(f"{cfg.map.family}: {world.n} vehicles, {cfg.duration:.0f} s, seed "
                 f"{cfg.seed} (colour = vehicle)")
    fig.tight_layout(rect=(0, 0.05, 1, 0.95))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def summary_text(res: dict, cfg: DemoConfig) -> str:
    """What ``fump demo`` prints of its summary."""
    return (f"{len(res['vehicles'])} vehicles, {cfg.duration:.0f} s simulated at "
            f"{res['real_time_factor']}x real time; contact pairs: {res['contact_pairs']}; "
            f"off-road vehicles: {res['offroad_vehicles']}")
