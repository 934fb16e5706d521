"""Dataset quality, statistics and plots: ``fump data quality|stats``."""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from experiments.kit.config import save_toml, write_atomic, write_json
from experiments.kit.tables import header
from sim.episode import run_episode
from sim.labels import check_intent, episode_labels, episode_quality
from sim.scenarios import ADVERSARIAL, FAMILIES, RARE_MANOEUVRES, ScenarioConfig, sample_scenario


@dataclass(frozen=True)
class QualityConfig:
    """Arguments of ``fump data quality``."""

    episodes: int = 10
    """Seeded episodes per family."""
    seed: int = 1000
    """Episode e of family f uses seed (seed + e) with that family forced."""
    families: tuple[str, ...] = ()
    """Families to run (empty: all)."""
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)


def quality(cfg: QualityConfig, progress: bool = True) -> dict:
    """Run seeded episodes of every family; collisions, off-road, comfort, manoeuvres."""
    fams = list(cfg.families) or sorted(FAMILIES)
    unknown = [f for f in fams if f not in FAMILIES]
    if unknown:
        raise ValueError(f"QualityConfig.families: unknown {unknown}; known {sorted(FAMILIES)}")
    rows = []
    t0 = time.perf_counter()
    for fam in tqdm(fams, desc="quality", disable=not progress):
        for e in range(cfg.episodes):
            scn = sample_scenario(cfg.scenario, cfg.seed + e, fam)
            log = run_episode(scn, cfg.scenario)
            q = episode_quality(log)
            intent = check_intent(log)
            others = episode_labels(log)[1:]
            rows.append({"family": fam, "seed": cfg.seed + e, "vehicles": log.n, **q,
                         "intent": intent, "other_labels": others})
    per_family = {}
    for fam in fams:
        r = [x for x in rows if x["family"] == fam]
        per_family[fam] = {
            "episodes": len(r),
            "collision_rate": float(np.mean([x["collision"] for x in r])),
            "offroad_episodes": int(sum(bool(x["offroad_vehicles"]) for x in r)),
            "comfort": float(np.mean([x["comfort_fraction"] for x in r])),
            "manoeuvre_ok": float(np.mean([x["intent"]["ok"] for x in r])),
            "adversarial": fam in ADVERSARIAL,
        }
    normal = [x for x in rows if x["family"] not in ADVERSARIAL]
    summary = {
        "episodes": len(rows),
        "collision_rate_normal": float(np.mean([x["collision"] for x in normal])) if normal
        else math.nan,
        "offroad_episodes": int(sum(bool(x["offroad_vehicles"]) for x in rows)),
        "comfort_min_family": float(min(v["comfort"] for v in per_family.values())),
        "wall_seconds": time.perf_counter() - t0,
    }
    return {"summary": summary, "families": per_family, "episodes": rows}


def quality_table(result: dict) -> str:
    lines = header("family", "episodes", "collision %", "off-road episodes", "comfort %",
                   "manoeuvre ok %")
    for fam, v in result["families"].items():
        tag = " (adversarial)" if v["adversarial"] else ""
        lines.append(f"| {fam}{tag} | {v['episodes']} | {100 * v['collision_rate']:.1f} | "
                     f"{v['offroad_episodes']} | {100 * v['comfort']:.1f} | "
                     f"{100 * v['manoeuvre_ok']:.0f} |")
    return "\n".join(lines) + "\n"


def run_quality(cfg: QualityConfig, out: Path, progress: bool = True) -> dict:
    result = quality(cfg, progress)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "quality.json", result)
    write_atomic(out / "quality.md", quality_table(result))
    save_toml(out / "config.toml", cfg)
    return result


# --- statistics of a generated dataset ---------------------------------------------------------


def dataset_stats(root: Path) -> dict:
    """Counts, D_ego / D_agent, manoeuvre histograms of egos and other vehicles."""
    from sim.dataset import DatasetReader, demonstration_counts
    from sim.scenarios import MANOEUVRES

    reader = DatasetReader(root)
    man = reader.manifest
    counts = demonstration_counts(reader)
    a = reader.arrays(("agent_label", "agent_mask", "agent_fut_valid", "family", "scene"))
    full = a["agent_fut_valid"].all(axis=2) & a["agent_mask"]
    labels = a["agent_label"]
    ego_hist = {m: int(np.sum(full[:, 0] & (labels[:, 0] == k))) for k, m in enumerate(MANOEUVRES)}
    oth_hist = {m: int(np.sum(full[:, 1:] & (labels[:, 1:] == k)))
                for k, m in enumerate(MANOEUVRES)}
    n_ego, n_oth = max(sum(ego_hist.values()), 1), max(sum(oth_hist.values()), 1)
    rare = {}
    for m in RARE_MANOEUVRES:
        e, o = ego_hist[m], oth_hist[m]
        rare[m] = {"ego": e, "others": o,
                   "count_ratio": (o / e) if e else (math.inf if o else math.nan),
                   "rate_ratio": ((o / n_oth) / (e / n_ego)) if e else (math.inf if o
                                                                        else math.nan)}
    scenes = reader.scenes()
    fam_names = man["families"]
    scene_fam = [json.loads(j)["family"] for j in scenes["scene_json"]]
    ep_ego = {m: int(np.sum(scenes["scene_labels"][:, 0] == k)) for k, m in enumerate(MANOEUVRES)}
    ep_oth = {m: int(np.sum(scenes["scene_labels"][:, 1:] == k)) for k, m in enumerate(MANOEUVRES)}
    split_samples = {s: len(DatasetReader(root, s, verify=False)) for s in ("train", "val", "test")}
    must_act = must_act_counts(scenes)
    return {
        "root": str(root),
        "scenes": int(man["counts"]["scenes"]),
        "samples": counts["samples"],
        "split_scenes": {k: len(v) for k, v in man["splits"].items()},
        "split_samples": split_samples,
        "d_ego": counts["d_ego"], "d_agent": counts["d_agent"],
        "agent_to_ego": counts["d_agent"] / max(counts["d_ego"], 1),
        "ego_mix": man["ego_mix"],
        "scene_families": {f: scene_fam.count(f) for f in fam_names if scene_fam.count(f)},
        "sample_manoeuvres": {"ego": ego_hist, "others": oth_hist},
        "episode_manoeuvres": {"ego": ep_ego, "others": ep_oth},
        "rare": rare,
        "must_act": must_act,
        "expert_quality": {
            "collision_scenes": int(scenes["scene_collision"].sum()),
            "offroad_vehicles": int(scenes["scene_offroad"].sum()),
            "comfort": float(scenes["scene_comfort"].mean()),
        },
    }


def must_act_counts(scenes: dict[str, np.ndarray]) -> dict[str, dict]:
    """Per must-act manoeuvre (sim.labels.PASS_KINDS, ROUTE_CHANGE and LANE_DROP): the
    ego's and the others' passes and route-required lane changes in a dataset's scene logs
    (``DatasetReader.scenes()``), and others : ego."""
    from sim.labels import LANE_DROP, PASS_KINDS, ROUTE_CHANGE, passes, route_changes
    from sim.roads import MapConfig
    from sim.scenarios import graph_for

    counts = {k: {"ego": 0, "others": 0} for k in (*PASS_KINDS, ROUTE_CHANGE, LANE_DROP)}
    for k, text in enumerate(scenes["scene_json"]):
        scene = json.loads(str(text))
        n = int((scenes["scene_cls"][k] >= 0).sum())
        g = graph_for(MapConfig(**scene["map"]))
        states, valid = scenes["scene_states"][k, :, :n], scenes["scene_valid"][k, :, :n]
        found = [(kind, i) for kind, _, i in passes(g, scene, states, valid,
                                                     scenes["scene_size"][k, :n])]
        for kind, i in found + route_changes(g, scene, states, valid):
            counts[kind]["ego" if i == 0 else "others"] += 1
    for c in counts.values():
        c["ratio"] = c["others"] / c["ego"] if c["ego"] else (math.inf if c["others"] else
                                                               math.nan)
    return counts


def stats_markdown(st: dict) -> str:
    from experiments.kit.tables import cell

    lines = [f"# Dataset {st['root']}", "",
             f"{st['scenes']} scenes, {st['samples']} samples "
             f"(train / val / test samples: {st['split_samples']['train']} / "
             f"{st['split_samples']['val']} / {st['split_samples']['test']}).", "",
             f"D_ego = {st['d_ego']}, D_agent = {st['d_agent']} "
             f"(other-vehicle : ego demonstrations = {st['agent_to_ego']:.1f} : 1).", "",
             "Ego family mix (weights): " + ", ".join(f"{k} {v:g}" for k, v in
                                                      sorted(st["ego_mix"].items())), "",
             *header("manoeuvre (sample window)", "ego", "others", "others / ego",
                     "rate ratio")]
    for m, e in st["sample_manoeuvres"]["ego"].items():
        o = st["sample_manoeuvres"]["others"][m]
        r = st["rare"].get(m)
        ratio = cell(r["count_ratio"], 1) if r else (f"{o / e:.1f}" if e else "–")
        rate = cell(r["rate_ratio"], 1) if r else "–"
        lines.append(f"| {m}{' (rare)' if r else ''} | {e} | {o} | {ratio} | {rate} |")
    lines += ["", "\"–\": undefined (no ego sample of that manoeuvre, so no ratio to it); "
              "rate ratio: the manoeuvre's share among the others' samples over its share "
              "among the ego's."]
    if "must_act" in st:
        lines += ["", *header("must-act manoeuvre (whole episode)", "ego", "others",
                              "others / ego")]
        for kind, c in st["must_act"].items():
            lines.append(f"| {kind} | {c['ego']} | {c['others']} | {cell(c['ratio'], 1)} |")
        lines += ["", "A pass: a vehicle that starts behind a stalled (pass_stalled), slow "
                  "(pass_slow) or edge-parked (pass_parked) vehicle in its lane, or a "
                  "stalled one on a road with one lane per direction (pass_oncoming), and "
                  "ends ahead of it (sim.labels.passes). A route change: a lane change that "
                  "the route's turn needs (route_change) or out of a lane that ends "
                  "(lane_drop), made, and the next roadblock entered "
                  "(sim.labels.route_changes). Each counts where the vehicle is within "
                  "60 m of the ego at that moment or in the 3 s before (a sample then "
                  "holds it in its future)."]
    q = st["expert_quality"]
    lines += ["", f"Expert quality: {q['collision_scenes']} scenes with a collision, "
              f"{q['offroad_vehicles']} off-road vehicles, comfort held "
              f"{100 * q['comfort']:.1f} % of the time."]
    return "\n".join(lines) + "\n"


_COLORS = {"stationary": "#7f7f7f", "cruise": "#1f77b4", "stop_and_go": "#17becf",
           "lane_change": "#2ca02c", "overtake": "#bcbd22", "merge": "#9467bd",
           "turn_left": "#d62728", "turn_right": "#ff7f0e", "uturn": "#e377c2",
           "roundabout": "#8c564b"}


def plot_gallery(root: Path, path: Path, n: int = 12) -> None:
    """Top-down views of the first ``n`` scenes, 110 m wide around the ego at mid-episode:
    every vehicle's logged path and final pose, ego in red."""
    import matplotlib.pyplot as plt

    from sim.dataset import DatasetReader
    from sim.roads import MapConfig
    from sim.scenarios import MANOEUVRES, graph_for
    from sim.topdown import draw_map, draw_vehicles

    reader = DatasetReader(root, verify=False)
    sc = reader.scenes()
    n = min(n, len(sc["scene_json"]))
    cols = 4
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.6 * rows), squeeze=False)
    for k in range(rows * cols):
        ax = axes[k // cols, k % cols]
        if k >= n:
            ax.axis("off")
            continue
        meta = json.loads(sc["scene_json"][k])
        graph = graph_for(MapConfig(**meta["map"]))
        draw_map(ax, graph, show_centerlines=False)
        st, valid = sc["scene_states"][k], sc["scene_valid"][k]
        nv = int((sc["scene_cls"][k] >= 0).sum())
        for i in range(nv):
            ok = valid[:, i]
            ax.plot(st[ok, i, 0], st[ok, i, 1], color="red" if i == 0 else "#1f3a93",
                    lw=1.6 if i == 0 else 0.7, zorder=4)
        draw_vehicles(ax, st[-1, :nv, :2], st[-1, :nv, 2], sc["scene_size"][k, :nv],
                      colors=["red"] + ["#1f3a93"] * (nv - 1))
        c = st[len(st) // 2, 0, :2]  # around the ego at mid-episode
        half = 55.0
        ax.set_xlim(c[0] - half, c[0] + half)
        ax.set_ylim(c[1] - half, c[1] + half)
        ego_label = MANOEUVRES[int(sc["scene_labels"][k, 0])]
        ax.set_title(f"scene {int(sc['scene_index'][k])}: {meta['family']}\nego: {ego_label}",
                     fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def legend_label(manoeuvre: str, drawn: int, total: int) -> str:
    """'turn_left (4,512)', or '(300 drawn of 4,512)' where the plot draws fewer."""
    count = f"{total:,}" if drawn == total else f"{drawn:,} drawn of {total:,}"
    return f"{manoeuvre} ({count})"


def plot_ego_futures(root: Path, path: Path, max_per_label: int = 300) -> None:
    """Ego future trajectories (ego frame) overlaid, coloured by the sample's manoeuvre."""
    import matplotlib.pyplot as plt

    from sim.dataset import DatasetReader
    from sim.scenarios import MANOEUVRES

    reader = DatasetReader(root, verify=False)
    a = reader.arrays(("agent_fut", "agent_label", "agent_fut_valid", "agent_hist"))
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.5))
    for ax, who, title in ((axes[0], "ego", "ego futures"),
                           (axes[1], "others", "other vehicles' futures (own frame)")):
        for k, m in enumerate(MANOEUVRES):
            if who == "ego":
                sel = np.flatnonzero((a["agent_label"][:, 0] == k)
                                     & a["agent_fut_valid"][:, 0].all(1))
                total = len(sel)
                trajs = a["agent_fut"][sel[:max_per_label], 0, :, :2]
            else:
                s_i, a_i = np.nonzero((a["agent_label"][:, 1:] == k)
                                      & a["agent_fut_valid"][:, 1:].all(2))
                total = len(s_i)
                s_i, a_i = s_i[:max_per_label], a_i[:max_per_label] + 1
                trajs = _own_frame(a["agent_fut"][s_i, a_i, :, :2], a["agent_hist"][s_i, a_i, -1])
            for t in trajs:
                ax.plot(np.r_[0, t[:, 0]], np.r_[0, t[:, 1]], color=_COLORS[m], lw=0.6,
                        alpha=0.5)
            if total:
                ax.plot([], [], color=_COLORS[m], label=legend_label(m, len(trajs), total))
        ax.set_title(title)
        ax.set_xlabel("x [m] (forward)")
        ax.set_ylabel("y [m] (left)")
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=3,
                  frameon=False)
    fig.suptitle(f"Futures by manoeuvre: at most {max_per_label} drawn per manoeuvre, the "
                 f"legend counts all")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _own_frame(fut: np.ndarray, hist: np.ndarray) -> np.ndarray:
    """Futures (n, T, 2) in the frame of each agent's current pose (hist (n, 7) rows)."""
    from sim.geometry import to_frame

    yaw = np.arctan2(hist[:, 3], hist[:, 2])
    return to_frame(fut, hist[:, None, :2], yaw[:, None])


def plot_manoeuvres(st: dict, path: Path) -> None:
    import matplotlib.pyplot as plt

    ego, oth = st["sample_manoeuvres"]["ego"], st["sample_manoeuvres"]["others"]
    names = list(ego)
    x = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(10, 4))
    ne, no = max(sum(ego.values()), 1), max(sum(oth.values()), 1)
    ax.bar(x - 0.2, [100 * ego[m] / ne for m in names], 0.4, label=f"ego (n={ne})")
    ax.bar(x + 0.2, [100 * oth[m] / no for m in names], 0.4, label=f"others (n={no})")
    ax.set_xticks(x, names, rotation=30, ha="right")
    ax.set_ylabel("% of demonstrations")
    ax.set_yscale("log")
    ax.set_title("Manoeuvre mix of ego and other-vehicle demonstrations (sample windows)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run_stats(root: Path, out: Path | None = None) -> dict:
    out = Path(out) if out is not None else Path(root) / "stats"
    out.mkdir(parents=True, exist_ok=True)
    st = dataset_stats(Path(root))
    write_json(out / "stats.json", st)
    write_atomic(out / "stats.md", stats_markdown(st))
    plot_gallery(Path(root), out / "gallery.png")
    plot_ego_futures(Path(root), out / "ego_futures.png")
    plot_manoeuvres(st, out / "manoeuvres.png")
    return st


def default_out(cfg: QualityConfig, action: str, dataset: Path | None) -> Path:
    """``fump data``'s folder without ``--out``: the dataset's ``stats/``, or
    ``runs/quality-<episodes>``."""
    if action == "stats":
        if dataset is None:
            raise ValueError("fump data stats needs a dataset folder")
        return Path(dataset) / "stats"
    return Path("runs") / f"quality-{cfg.episodes}"


def run_data(cfg: QualityConfig, out: Path, action: str, dataset: Path | None,
             progress: bool = True) -> dict:
    """``fump data stats`` (of ``dataset``) or ``fump data quality`` (``cfg``)."""
    if action == "stats":
        return run_stats(dataset, out)
    return run_quality(cfg, out, progress=progress)


def summary_text(res: dict, action: str) -> str:
    """What ``fump data`` prints: the statistics, or the quality table and its summary."""
    if action == "stats":
        return stats_markdown(res)
    summary = {k: round(v, 4) if isinstance(v, float) else v
               for k, v in res["summary"].items()}
    return f"{quality_table(res)}\n{summary}"
