"""Top-down pictures of maps, vehicles and trajectories (matplotlib, no display needed)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

from sim.geometry import box_corners  # noqa: E402
from sim.roads import LaneGraph, MapType  # noqa: E402

_STYLE = {
    MapType.CENTERLINE: dict(color="#9aa5b1", lw=0.5, ls=(0, (4, 4))),
    MapType.DASHED: dict(color="white", lw=1.0, ls=(0, (3, 6))),
    MapType.SOLID: dict(color="#f2c94c", lw=1.2, ls="-"),
    MapType.EDGE: dict(color="white", lw=1.4, ls="-"),
}


def draw_map(ax: plt.Axes, graph: LaneGraph, show_centerlines: bool = True,
             max_pixels: int | None = None) -> None:
    """Drivable area (grey raster), markings and optionally centerlines. ``max_pixels``
    subsamples the raster to at most that many pixels a side (animations redraw it on
    every frame)."""
    lo, hi = graph.bounds
    raster = graph._raster
    if max_pixels:
        k = max(1, -(-max(raster.shape) // max_pixels))
        raster = raster[::k, ::k]
    ax.imshow(raster.T, origin="lower", extent=(lo[0], hi[0], lo[1], hi[1]),
              cmap="Greys", vmin=-1.5, vmax=1.3, interpolation="nearest")
    for pts, kind in graph.polylines():
        if kind == MapType.CENTERLINE and not show_centerlines:
            continue
        ax.plot(pts[:, 0], pts[:, 1], **_STYLE[kind])
    ax.set_facecolor("#6b8e4e")
    ax.set_aspect("equal")


def draw_vehicles(ax: plt.Axes, xy: np.ndarray, yaw: np.ndarray, size: np.ndarray,
                  colors: list | None = None, labels: list[str] | None = None,
                  fontsize: float = 5) -> None:
    """Boxes (N,) with a heading tick; size (N, 2) length, width."""
    corners = box_corners(xy, yaw, size[:, 0], size[:, 1])
    for i, c in enumerate(corners):
        color = colors[i] if colors is not None else "tab:blue"
        ax.add_patch(Polygon(c, closed=True, fc=color, ec="black", lw=0.6, zorder=5))
        front = (c[0] + c[3]) / 2
        ax.plot([xy[i, 0], front[0]], [xy[i, 1], front[1]], color="black", lw=0.6, zorder=6)
        if labels is not None:
            ax.text(xy[i, 0], xy[i, 1], labels[i], fontsize=fontsize, ha="center",
                    va="center", zorder=7, color="white", weight="bold", clip_on=True)


def figure_for(graph: LaneGraph, width_in: float = 10.0) -> tuple[plt.Figure, plt.Axes]:
    lo, hi = graph.bounds
    aspect = (hi[1] - lo[1]) / (hi[0] - lo[0])
    fig, ax = plt.subplots(figsize=(width_in, max(2.5, min(width_in * aspect + 0.8, 14))))
    return fig, ax
