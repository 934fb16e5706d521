"""Top-down animation of a closed-loop episode -- map, vehicles, the ego's driven path, its
current plan and the tracker's predicted path -- as a GIF (Pillow) and an MP4 (the ffmpeg
binary that imageio-ffmpeg ships), each frame drawn once by matplotlib (no display)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sim.scores import scores_of
from sim.topdown import draw_map, draw_vehicles, figure_for, plt


def animate_episode(record: dict, cfg, path: Path, every: int = 2, fps: int = 5,
                    view: float = 45.0, mp4: bool = True) -> Path:
    """Write ``path`` (GIF) and, with ``mp4``, the same frames as ``path`` with the suffix
    .mp4 (H.264), from an episode record (``EpisodeResult.summary()`` + the predictions
    eval-closed stores); one frame per ``every`` log frames, centred on the ego with ``view``
    m either side."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    from PIL import Image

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
    fig.set_dpi(100)
    colors = ["tab:red"] + ["tab:blue"] * (len(size) - 1)
    s = scores_of(record)

    def latest(items, now):
        cand = [x for tt, x in items if tt <= now + 1e-9]
        return cand[-1] if cand else None

    # The map and the legend once; each frame redraws only the moving parts.
    draw_map(ax, graph, show_centerlines=False, max_pixels=1200)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(handles=[Patch(color="tab:red", label="ego"),
                       Patch(color="tab:blue", label="other vehicles"),
                       Line2D([], [], color="tab:red", lw=1.0, alpha=0.6, label="driven path"),
                       Line2D([], [], color="gold", marker="o", ms=3, lw=1.5,
                              label="plan (planner output)"),
                       Line2D([], [], color="magenta", lw=1.2, label="MPC prediction")],
              loc="upper right", fontsize=7, framealpha=0.85)
    dynamic: list = []

    def draw(f: int) -> np.ndarray:
        for a in dynamic:
            a.remove()
        dynamic.clear()
        patches0, lines0 = len(ax.patches), len(ax.lines)
        ax.plot(xy[record["start_frame"]:f + 1, 0, 0], xy[record["start_frame"]:f + 1, 0, 1],
                color="tab:red", lw=1.0, alpha=0.6)
        plan = latest(plans, t[f])
        ax.plot(*(plan[:, :2].T if plan is not None else ([], [])), "o-", color="gold", ms=3,
                lw=1.5, zorder=8)
        pred = latest(preds, t[f])
        ax.plot(*(pred.T if pred is not None else ([], [])), color="magenta", lw=1.2, zorder=9)
        draw_vehicles(ax, xy[f], yaw[f], size, colors=colors)
        dynamic.extend(ax.patches[patches0:])
        dynamic.extend(ax.lines[lines0:])
        cx, cy = xy[f, 0]
        ax.set_xlim(cx - view, cx + view)
        ax.set_ylim(cy - view, cy + view)
        ax.set_title(f"{record['planner']} on {record['family']} (seed {record['seed']})  "
                     f"t = {t[f]:.1f} s   PDMS {s.pdms:.2f}  RC {s.route_completion:.0f} %",
                     fontsize=8)
        fig.canvas.draw()
        rgb = np.asarray(fig.canvas.buffer_rgba())[..., :3]
        return rgb[: rgb.shape[0] // 2 * 2, : rgb.shape[1] // 2 * 2]  # even sides (H.264)

    path = Path(path)
    images = []
    writer = None
    tmp_mp4 = path.with_suffix(".tmp.mp4")
    try:
        for f in frames:
            rgb = draw(f)
            images.append(Image.fromarray(rgb).quantize(colors=128))
            if mp4:
                if writer is None:
                    import imageio_ffmpeg

                    writer = imageio_ffmpeg.write_frames(
                        str(tmp_mp4), (rgb.shape[1], rgb.shape[0]), fps=fps, codec="libx264",
                        pix_fmt_out="yuv420p", macro_block_size=2,
                        output_params=["-loglevel", "error"])
                    writer.send(None)
                writer.send(np.ascontiguousarray(rgb))
    finally:
        if writer is not None:
            writer.close()
        plt.close(fig)
    tmp = path.with_suffix(".tmp.gif")
    images[0].save(tmp, save_all=True, append_images=images[1:], duration=int(1000 / fps),
                   loop=0)
    tmp.replace(path)
    if mp4:
        tmp_mp4.replace(path.with_suffix(".mp4"))
    return path
