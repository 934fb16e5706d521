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

    # The map once; each frame redraws only the moving parts.
    draw_map(ax, graph, show_centerlines=False, max_pixels=1200)
    dynamic: list = []

    def draw(f: int):
        for a in dynamic:
            a.remove()
        dynamic.clear()
        patches0, lines0 = len(ax.patches), len(ax.lines)
        ax.plot(xy[record["start_frame"]:f + 1, 0, 0], xy[record["start_frame"]:f + 1, 0, 1],
                color="tab:red", lw=1.0, alpha=0.6)
        plan = latest(plans, t[f])
        ax.plot(*(plan[:, :2].T if plan is not None else ([], [])), "o-", color="gold", ms=3,
                lw=1.5, zorder=8, label="plan")
        pred = latest(preds, t[f])
        ax.plot(*(pred.T if pred is not None else ([], [])), color="magenta", lw=1.2, zorder=9,
                label="MPC prediction")
        draw_vehicles(ax, xy[f], yaw[f], size, colors=colors)
        dynamic.extend(ax.patches[patches0:])
        dynamic.extend(ax.lines[lines0:])
        cx, cy = xy[f, 0]
        ax.set_xlim(cx - view, cx + view)
        ax.set_ylim(cy - view, cy + view)
        ax.set_title(f"{record['planner']} on {record['family']} (seed {record['seed']})  "
                     f"t = {t[f]:.1f} s   PDMS {s['pdms']:.2f}  RC {s['rc']:.0f} %",
                     fontsize=8)
        if f == frames[0]:
            ax.legend(loc="upper right", fontsize=7)
        return []

    anim = FuncAnimation(fig, draw, frames=frames, blit=False)
    path = Path(path)
    tmp = path.with_suffix(".tmp.gif")
    anim.save(tmp, writer=PillowWriter(fps=fps))
    tmp.replace(path)
    plt.close(fig)
    return path
