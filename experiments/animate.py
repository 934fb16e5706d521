"""Top-down GIF of a closed-loop episode: map, vehicles, the ego's current plan and the
tracker's predicted path (matplotlib + Pillow, no display)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sim.topdown import draw_map, draw_vehicles, figure_for, plt


def animate_episode(record: dict, cfg, path: Path, every: int = 2, fps: int = 5,
                    view: float = 45.0) -> Path:
    """Write ``path`` (GIF) from an episode record (``EpisodeResult.summary()`` + the
    predictions eval-closed stores); one frame per ``every`` log frames, centred on the
    ego with ``view`` m either side."""
    from matplotlib.animation import FuncAnimation, PillowWriter

    from sim.scenarios import graph_for, sample_scenario

    scn = sample_scenario(cfg.scenario, record["seed"], record["family"])
    graph = graph_for(scn.map)
    log = record["log"]
    t = np.asarray(log["time"])
    xy, yaw = np.asarray(log["xy"]), np.asarray(log["yaw"])
    size = np.asarray(log["size"])
    plans = [(p["time"], np.asarray(p["poses"])) for p in record.get("plans", [])]
    preds = [(p["time"], np.asarray(p["xy"])) for p in record.get("predictions", [])]
    frames = list(range(record["start_frame"], len(t), every))
    fig, ax = figure_for(graph, 7.0)
    fig.set_size_inches(7.0, 7.0)
    colors = ["tab:red"] + ["tab:blue"] * (len(size) - 1)
    s = record["scores"]

    def latest(items, now):
        cand = [x for tt, x in items if tt <= now + 1e-9]
        return cand[-1] if cand else None

    def draw(f: int):
        ax.clear()
        draw_map(ax, graph, show_centerlines=False)
        ax.plot(xy[record["start_frame"]:f + 1, 0, 0], xy[record["start_frame"]:f + 1, 0, 1],
                color="tab:red", lw=1.0, alpha=0.6)
        plan = latest(plans, t[f])
        if plan is not None:
            ax.plot(plan[:, 0], plan[:, 1], "o-", color="gold", ms=3, lw=1.5, zorder=8,
                    label="plan")
        pred = latest(preds, t[f])
        if pred is not None:
            ax.plot(pred[:, 0], pred[:, 1], color="magenta", lw=1.2, zorder=9,
                    label="MPC prediction")
        draw_vehicles(ax, xy[f], yaw[f], size, colors=colors)
        cx, cy = xy[f, 0]
        ax.set_xlim(cx - view, cx + view)
        ax.set_ylim(cy - view, cy + view)
        ax.set_title(f"{record['planner']} on {record['family']} (seed {record['seed']})  "
                     f"t = {t[f]:.1f} s   PDMS {s['pdms']:.2f}  RC {s['rc']:.0f} %",
                     fontsize=8)
        ax.legend(loc="upper right", fontsize=7)
        return []

    anim = FuncAnimation(fig, draw, frames=frames, blit=False)
    path = Path(path)
    tmp = path.with_suffix(".tmp.gif")
    anim.save(tmp, writer=PillowWriter(fps=fps))
    tmp.replace(path)
    plt.close(fig)
    return path
