"""``fump train``: train one model variant on a generated dataset, resumably.

AdamW with linear warm-up and a cosine schedule, gradient clipping, seeded and
deterministic on CPU. Every random draw of step k (batch order, ego-state masking, memory
refresh) is a function of (seed, k), and a checkpoint holds the model (memory queue
included), the optimiser and the log, so a resumed run continues exactly: the same loss
curve as an uninterrupted one. Outputs in the run folder:

* ``config.toml`` -- the resolved TrainConfig (model config inside);
* ``last.pt`` (every ``val_every`` steps and at the end); ``best.pt``: the highest mean
  closed-loop PDMS on the selection scenes when ``select_every`` > 0 (experiments.stages.selection;
  ``best_l2.pt`` then keeps the lowest val/l2_avg), else the lowest val/l2_avg;
* ``metrics.csv`` -- fixed column names (``train/loss_plan``, ``val/l2_avg``, ...);
* ``loss_curve.png``, ``summary.json``.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from experiments.kit.config import check_resume, save_toml, to_dict, write_atomic, write_json
from experiments.stages.open_metrics import motion_metrics, plan_l2
from models.augment import perturb_ego
from models.checkpoint import load_checkpoint, read_checkpoint, save_checkpoint
from models.data import to_tensors
from models.device import DEVICES, autocast, device_name, resolve_device, to_device
from models.fump import FUMP, ModelConfig, best_plan
from models.parallel import BatchGenerator, mean_over_processes, world
from sim.dataset import SAMPLE_KEYS, DatasetReader
from sim.scenarios import FAMILY_NAMES
from sim.scores import keys

TRAIN_KEYS = ("loss", "loss_plan", "loss_cls", "loss_motion", "loss_refine", "loss_dist",
              "loss_state", "loss_drivable")
VAL_KEYS = ("l2_1s", "l2_2s", "l2_3s", "l2_avg", "l2_at_3s", "min_ade", "min_fde",
            "miss_rate", "state_mae_speed")
SELECT_KEYS = keys("pdms", "drivable_area", "success")
"""Closed-loop selection columns (``select/pdms`` ...; experiments.stages.selection)."""


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on (saved with it)."""

    data: str = "data/demos-seed0-n200"
    """Dataset folder (fump generate); validation is on its val split."""
    extra_data: tuple[str, ...] = ()
    """More dataset folders whose train splits join the training set (the closed-loop
    samples of DAgger rounds, experiments.studies.dagger)."""
    train_scenes: int = 0
    """Use only the first this many scenes (by scene index) of ``data``'s train split; 0:
    all (the data-efficiency study)."""
    ego_keep: float = 1.0
    """Share of the training scenes whose ego demonstrations are kept (the other vehicles'
    always are); in the rest the ego's targets are masked (:func:`mask_ego`), so no loss
    reads the ego's future there. 1: every scene's (the scarce-data curve of protocol
    final-v2 sets less)."""
    ego_keep_family: dict[str, float] = field(default_factory=dict)
    """Per ego family, the share of its training scenes whose ego demonstrations are kept
    (the shot curve: ``{uturn = 0.1}``); a family left out keeps ``ego_keep``'s scenes."""
    init: str = ""
    """A checkpoint whose weights start the run (fine-tuning); its model config must be
    this run's. Empty: random initialisation from ``seed``."""
    steps: int = 2000
    """Optimiser steps."""
    batch_size: int = 32
    """Samples per step."""
    lr: float = 1e-3
    """Peak learning rate."""
    weight_decay: float = 0.01
    """AdamW weight decay."""
    warmup: int = 100
    """Linear warm-up steps."""
    clip: float = 5.0
    """Gradient-norm clip."""
    seed: int = 0
    """Seed of initialisation, batch order and training-time randomness."""
    log_every: int = 25
    """Steps per train row of metrics.csv."""
    val_every: int = 250
    """Steps between validations (and checkpoints)."""
    val_batches: int = 0
    """Validation batches (0: the whole validation split)."""
    threads: int = 1
    """torch threads (small models run fastest on one)."""
    device: str = "cpu"
    """Where the model trains: auto (CUDA where a GPU is visible, else the CPU), cpu or cuda
    (bf16 autocast; models.device)."""
    perturb: float = 0.5
    """Share of training samples whose ego is perturbed and recovers to the expert path
    (models.augment; for closed loop). 0 trains on the expert samples as they are."""
    perturb_offset: float = 1.0
    """Lateral offset of a perturbation, uniform in +- this [m]."""
    perturb_yaw: float = 0.1
    """Heading of a perturbation, uniform in +- this [rad]."""
    perturb_recover: float = 1.5
    """The perturbed ego's target is back on the expert path after this long [s] (a 3 s
    recovery does not survive 2 Hz receding-horizon execution:
    docs/results/before-2026-12-18.md, "Recovery")."""
    select_every: int = 0
    """Steps between closed-loop selection rounds (a multiple of val_every; 0: off, best.pt
    by validation L2)."""
    select_scenes: int = 6
    """Training scenes of the closed-loop selection (one per non-adversarial family)."""
    model: ModelConfig = field(default_factory=ModelConfig)
    """Architecture and loss weights; ``model.variant`` picks the variant."""

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "log_every", "val_every", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.train_scenes < 0:
            raise ValueError(f"TrainConfig.train_scenes must be >= 0, got {self.train_scenes}")
        if self.val_every % self.log_every:
            raise ValueError(f"TrainConfig.val_every ({self.val_every}) must be a multiple of "
                             f"log_every ({self.log_every})")
        if self.device not in DEVICES:
            raise ValueError(f"TrainConfig.device must be one of {DEVICES}, got {self.device!r}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"TrainConfig.lr must be > 0, got {self.lr}")
        if self.select_every < 0 or (self.select_every and self.select_every % self.val_every):
            raise ValueError(f"TrainConfig.select_every ({self.select_every}) must be 0 or a "
                             f"multiple of val_every ({self.val_every})")
        if self.select_scenes < 1:
            raise ValueError(f"TrainConfig.select_scenes must be >= 1, got "
                             f"{self.select_scenes}")
        if not 0.0 <= self.ego_keep <= 1.0:
            raise ValueError(f"TrainConfig.ego_keep must be in [0, 1], got {self.ego_keep}")
        for k, v in self.ego_keep_family.items():
            if k not in FAMILY_NAMES:
                raise ValueError(f"TrainConfig.ego_keep_family: unknown family {k!r}; known: "
                                 f"{', '.join(FAMILY_NAMES)}")
            if not (isinstance(v, int | float) and 0.0 <= v <= 1.0):
                raise ValueError(f"TrainConfig.ego_keep_family.{k} must be a share in [0, 1], "
                                 f"got {v!r}")
        if not 0.0 <= self.perturb <= 1.0:
            raise ValueError(f"TrainConfig.perturb must be in [0, 1], got {self.perturb}")
        if self.perturb_offset < 0 or self.perturb_yaw < 0 or not self.perturb_recover > 0:
            raise ValueError("TrainConfig.perturb_offset and perturb_yaw must be >= 0, "
                             "perturb_recover > 0")


def with_defaults(saved: dict) -> dict:
    """A stored training config with the fields it lacks (added to TrainConfig or
    ModelConfig since it was written) at their defaults, so older runs resume."""
    full = to_dict(TrainConfig())
    out = {**full, **saved}
    out["model"] = {**full["model"], **saved.get("model", {})}
    return out


def lr_at(cfg: TrainConfig, step: int) -> float:
    """Linear warm-up to ``lr``, then cosine decay to 0 at ``steps``."""
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    t = (step - cfg.warmup) / max(cfg.steps - cfg.warmup, 1)
    return cfg.lr * 0.5 * (1.0 + math.cos(math.pi * min(t, 1.0)))


def step_generator(seed: int, step: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed * 1_000_003 + step)


EGO_KEEP_SALT = 4_206_931
"""Seeds the order in which scenes keep their ego demonstrations (:func:`kept_scenes`)."""


def kept_scenes(scenes: np.ndarray, families: np.ndarray, keep: float = 1.0,
                keep_family: dict[str, float] | None = None) -> np.ndarray:
    """The scenes (of ``scenes``, one family index each in ``families``) whose ego
    demonstrations are kept, sorted.

    Each rule orders its scenes by one fixed permutation (seeded by EGO_KEEP_SALT and, per
    family, the family's index, never by the training seed: every variant and seed of a
    cell masks the same scenes) and keeps the first ``floor(share * n + 0.5)``: all scenes
    for ``keep``, a family's scenes for ``keep_family[family]``. A scene is kept where every
    rule keeps it. A smaller share keeps a subset of a larger one's scenes (a prefix of
    the same order), so the points of a shot curve are nested."""
    scenes = np.asarray(scenes)
    families = np.asarray(families)
    if scenes.shape != families.shape or scenes.ndim != 1:
        raise ValueError("kept_scenes: one family per scene (two 1-d arrays)")
    order = np.argsort(scenes, kind="stable")
    scenes, families = scenes[order], families[order]
    if np.any(scenes[1:] == scenes[:-1]):
        raise ValueError("kept_scenes: a scene is listed twice")

    def first(ids: np.ndarray, share: float, stream: list[int]) -> np.ndarray:
        perm = np.random.default_rng(np.random.SeedSequence(stream)).permutation(len(ids))
        return ids[perm[:int(np.floor(share * len(ids) + 0.5))]]

    keep_mask = np.isin(scenes, first(scenes, keep, [EGO_KEEP_SALT]))
    for name, share in (keep_family or {}).items():
        fam = FAMILY_NAMES.index(name)
        ids = scenes[families == fam]
        keep_mask &= ~np.isin(scenes, ids) | np.isin(scenes, first(ids, share,
                                                                   [EGO_KEEP_SALT, fam]))
    return scenes[keep_mask]


def mask_ego(arrays: dict[str, np.ndarray], keep: float = 1.0,
             keep_family: dict[str, float] | None = None) -> dict:
    """Mask the ego's targets in the samples of the scenes :func:`kept_scenes` drops, in
    place: ``agent_fut_valid[:, 0]`` False and ``agent_fut[:, 0]`` zero. Every ego loss
    (the plan, the refinement, the drivable area, FUMP's distribution loss: models.fump)
    is weighted by the ego's valid steps, so such a sample teaches the plan nothing; the
    other vehicles' futures in it are kept, and so are the inputs that carry the ego (its
    current state, its route and pose, its history where the recipe feeds it). Returns
    what was masked: scenes and samples in all and per family (by name)."""
    scene, family = arrays["scene"], arrays["family"]
    ids, first = np.unique(scene, return_index=True)
    kept = kept_scenes(ids, family[first], keep, keep_family)
    masked = ~np.isin(scene, kept)
    arrays["agent_fut_valid"][masked, 0] = False
    arrays["agent_fut"][masked, 0] = 0.0
    by_family = {}
    for f in np.unique(family[first]):
        in_f = family[first] == f
        by_family[FAMILY_NAMES[int(f)]] = {
            "scenes": int(in_f.sum()), "kept": int(np.isin(ids[in_f], kept).sum())}
    return {"scenes": len(ids), "scenes_masked": len(ids) - len(kept),
            "samples_masked": int(masked.sum()), "by_family": by_family,
            "masked": sorted(int(i) for i in np.setdiff1d(ids, kept))}


class Split:
    """One dataset split held in memory as tensors."""

    def __init__(self, root: str | Path, split: str, extra: tuple[str, ...] = (),
                 scenes: int = 0, device: torch.device | str = "cpu", ego_keep: float = 1.0,
                 ego_keep_family: dict[str, float] | None = None):
        """``scenes`` > 0: only the samples of the first that many scenes (by scene index)
        of ``root``'s split (the extra folders are kept whole). ``ego_keep`` < 1 or
        ``ego_keep_family``: the ego's targets masked in the scenes of ``root``'s split
        that :func:`mask_ego` drops (``self.ego_masked`` says which). The tensors are held
        on ``device`` (a GPU holds the whole split: no copy per step)."""
        parts = []
        self.ego_masked: dict | None = None
        self.route = ""
        """What the samples were told of the route (GenerateConfig.route), the same in
        every folder."""
        for r in (root, *extra):
            reader = DatasetReader(r, split)
            route = reader.manifest["generator"].get("route", "road")
            if self.route and route != self.route:
                raise ValueError(f"{r}: its samples were built with route = {route!r}, "
                                 f"{root}'s with {self.route!r}; one dataset, one route")
            self.route = route
            if len(reader) == 0:
                raise ValueError(f"{r}: the {split} split has no samples")
            a = reader.arrays(SAMPLE_KEYS + ("family", "agent_label", "scene"))
            if scenes and r == root:
                ids = np.unique(a["scene"])
                if scenes > len(ids):
                    raise ValueError(f"{r}: train_scenes = {scenes}, but the {split} split "
                                     f"has only {len(ids)} scenes")
                keep = np.isin(a["scene"], ids[:scenes])
                a = {k: v[keep] for k, v in a.items()}
            if r == root and (ego_keep < 1.0 or ego_keep_family):
                self.ego_masked = mask_ego(a, ego_keep, ego_keep_family)
            self.scenes = getattr(self, "scenes", 0) + len(np.unique(a.pop("scene")))
            parts.append(a)
        arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        self.device = torch.device(device)
        self.tensors = to_device(to_tensors(arrays), self.device)
        self.n = len(arrays["agent_hist"])

    def batch(self, idx: torch.Tensor) -> dict[str, torch.Tensor]:
        idx = idx.to(self.device)
        return {k: v[idx] for k, v in self.tensors.items()}


def batch_indices(n: int, batch_size: int, seed: int, step: int) -> torch.Tensor:
    """Sample indices of training step ``step``: consecutive slices of per-epoch random
    permutations, each seeded by (seed, epoch) -- no state to save, exact on resume."""
    start = step * batch_size
    out = []
    while len(out) < batch_size:
        epoch, pos = divmod(start + len(out), n)
        perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed * 7919 + epoch))
        out.extend(perm[pos: pos + batch_size - len(out)].tolist())
    return torch.tensor(out)


@torch.no_grad()
def evaluate(model: FUMP, split: Split, batch_size: int = 64, max_batches: int = 0
             ) -> dict[str, float]:
    """Open-loop validation metrics (experiments.stages.open_metrics) of the highest-scored plan
    (the model on the split's device, under its autocast)."""
    model.eval()

    def np_(x: torch.Tensor) -> np.ndarray:
        return (x.float() if x.is_floating_point() else x).cpu().numpy()

    plans, gts, valids, motions, mgts, mvalids, speed_err = [], [], [], [], [], [], []
    n = split.n
    for b, i in enumerate(range(0, n, batch_size)):
        if max_batches and b >= max_batches:
            break
        batch = split.batch(torch.arange(i, min(i + batch_size, n)))
        with autocast(split.device):
            out = model(batch)
        plans.append(np_(best_plan(out)))
        gts.append(np_(batch["agent_fut"][:, 0]))
        valids.append(np_(batch["agent_fut_valid"][:, 0]))
        others = batch["agent_mask"].clone()
        others[:, 0] = False
        motions.append(np_(out["motion"][others]))
        mgts.append(np_(batch["agent_fut"][others]))
        mvalids.append(np_(batch["agent_fut_valid"][others]))
        speed_err.append(np_((out["state"][:, 0].float() - batch["ego_state"][:, 0]).abs()))
    res = plan_l2(np.concatenate(plans), np.concatenate(gts), np.concatenate(valids))
    res.update(motion_metrics(np.concatenate(motions), np.concatenate(mgts),
                              np.concatenate(mvalids)))
    res["state_mae_speed"] = float(np.concatenate(speed_err).mean())
    return res


def init_weights(model: FUMP, path: str | Path) -> None:
    """Load a checkpoint's weights (and memory buffers) into ``model``; its model config
    must be the model's."""
    start, _ = load_checkpoint(path)
    if start.cfg != model.cfg:
        diff = sorted(k for k, v in model.cfg.to_dict().items() if start.cfg.to_dict()[k] != v)
        raise ValueError(f"TrainConfig.init: {path} has another model config (differs in "
                         f"{diff})")
    model.load_state_dict(start.state_dict())


def write_csv(path: Path, rows: list[dict]) -> None:
    cols = (["step", "lr"] + [f"train/{k}" for k in TRAIN_KEYS] + [f"val/{k}" for k in VAL_KEYS]
            + [f"select/{k}" for k in SELECT_KEYS])
    s = io.StringIO()
    w = csv.DictWriter(s, fieldnames=cols, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({c: r.get(c, "") for c in cols})
    write_atomic(path, s.getvalue())


def plot_curves(path: Path, rows: list[dict], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    tr = [r for r in rows if "train/loss" in r]
    for k in ("loss", "loss_plan", "loss_motion", "loss_refine", "loss_drivable"):
        pts = [(r["step"], r[f"train/{k}"]) for r in tr if f"train/{k}" in r]
        if pts:
            a.plot(*zip(*pts, strict=True), label=f"train/{k}")
    a.set_yscale("log")
    a.set_xlabel("step")
    a.set_title("training losses")
    a.legend(fontsize=8)
    va = [r for r in rows if "val/l2_avg" in r]
    for k in ("l2_avg", "l2_3s", "min_ade"):
        pts = [(r["step"], r[f"val/{k}"]) for r in va if f"val/{k}" in r]
        if pts:
            b.plot(*zip(*pts, strict=True), marker="o", label=f"val/{k} [m]")
    b.set_xlabel("step")
    b.set_ylabel("open-loop [m]")
    b.set_title("validation")
    sel = [(r["step"], r["select/pdms"], r["select/success"]) for r in rows
           if "select/pdms" in r]
    if sel:
        c = b.twinx()
        st, pd, su = zip(*sel, strict=True)
        c.plot(st, pd, "k-s", label="select/pdms (closed loop)")
        c.plot(st, su, "k:^", label="select/success")
        c.set_ylim(0, 1.05)
        c.set_ylabel("closed-loop score")
        c.legend(fontsize=8, loc="upper right")
    b.legend(fontsize=8, loc="upper left")
    fig.suptitle(title)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    write_atomic(path, buf.getvalue())


def _tensorboard(out: Path):
    """A TensorBoard writer under ``out/tb`` when tensorboard is installed, else None."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(out / "tb"))


class StopRequest:
    """The first Ctrl-C (SIGINT) of a training run asks it to stop after the step under way
    and save ``last.pt``; a second one interrupts at once. Only the main thread can take
    signals; elsewhere Ctrl-C interrupts at once, as without this."""

    def __init__(self) -> None:
        self.asked = False
        self._old = None

    def _handler(self, signum, frame) -> None:
        if self.asked:
            raise KeyboardInterrupt
        self.asked = True

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)

    def agreed(self, size: int) -> bool:
        """Whether any process was asked to stop (all of them stop at the same step)."""
        if size == 1:
            return self.asked
        flag = torch.tensor([float(self.asked)])
        torch.distributed.all_reduce(flag)
        return bool(flag.item() > 0)


@contextlib.contextmanager
def process_group():
    """Join the DDP process group that ``torchrun`` describes (WORLD_SIZE > 1 in the
    environment), over gloo: training runs on CPU. Yields (rank, world size); (0, 1) and
    nothing to join outside torchrun."""
    import torch.distributed as dist

    size = int(os.environ.get("WORLD_SIZE", "1"))
    if size == 1 or dist.is_initialized():
        yield world()
        return
    dist.init_process_group("gloo")
    try:
        yield world()
    finally:
        dist.destroy_process_group()


def train(cfg: TrainConfig, out: Path, progress: bool = True, stop_after: int | None = None,
          selector=None) -> dict:
    """Train (or resume from ``out/last.pt``); ``stop_after`` stops early after that many
    steps of this call, as an interruption would (for tests). ``selector`` (model -> dict of
    SELECT_KEYS) replaces the closed-loop selector of ``select_every`` (for tests).

    Under ``torchrun --nproc_per_node N`` the run is data-parallel (DDP, gloo): each process
    takes a contiguous 1/N of every step's global batch of ``batch_size`` samples, with the
    same per-sample draws, loss denominators and memory updates as one process
    (models.parallel), so the loss curve is one process's up to float rounding; rank 0
    validates, selects and writes. A run resumes under any process count."""
    with process_group() as (rank, size):
        return _train(cfg, Path(out), progress and rank == 0, stop_after, selector, rank, size)


def _train(cfg: TrainConfig, out: Path, progress: bool, stop_after: int | None, selector,
           rank: int, size: int) -> dict:
    if cfg.batch_size % size:
        raise ValueError(f"TrainConfig.batch_size ({cfg.batch_size}) must be a multiple of the "
                         f"number of processes ({size})")
    device = resolve_device(cfg.device)  # a missing GPU is refused before any work
    if device.type == "cuda" and size > 1:
        raise ValueError("TrainConfig.device: DDP runs on the CPU (gloo); train on a GPU in "
                         "one process")
    lead = rank == 0  # the process that validates, selects and writes
    local = cfg.batch_size // size
    rows_of_rank = slice(rank * local, (rank + 1) * local)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.threads)
    if device.type == "cuda":
        # Deterministic where CUDA has such kernels (cuBLAS needs its workspace fixed),
        # a warning where it has none: bf16 training is not bit-reproducible anyway.
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.use_deterministic_algorithms(True, warn_only=True)
    else:
        torch.use_deterministic_algorithms(True)
    # Deterministic kernels, but without the NaN fill of every new tensor that comes with
    # them (a debugging aid): it changes no result (weights bit-identical) and costs time.
    torch.utils.deterministic.fill_uninitialized_memory = False
    train_split = Split(cfg.data, "train", cfg.extra_data, cfg.train_scenes, device,
                        cfg.ego_keep, cfg.ego_keep_family)
    val_split = Split(cfg.data, "val", device=device)
    torch.manual_seed(cfg.seed)
    model = FUMP(cfg.model)  # initialised on the CPU: the same weights on every device
    if cfg.init:
        init_weights(model, cfg.init)
    model.to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rows: list[dict] = []
    start, best, best_cl = 0, math.inf, -math.inf
    if cfg.select_every and selector is None and lead:
        from experiments.stages.selection import ClosedLoopSelector

        # The selection drives no scene whose ego demonstrations are masked: a family the
        # ego never showed is not chosen for either.
        selector = ClosedLoopSelector(cfg.data, cfg.select_scenes, skip=frozenset(
            (train_split.ego_masked or {}).get("masked", ())))
    last = out / "last.pt"
    if last.exists():
        ck = read_checkpoint(last)
        check_resume(with_defaults(ck.get("train_config", {})), to_dict(cfg), str(last),
                     fix="use another --out or the same config")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        start, rows, best = int(ck["step"]), list(ck["rows"]), float(ck["best"])
        best_cl = float(ck.get("best_cl", -math.inf))
        pending = {k: list(v) for k, v in ck.get("pending", {}).items()}
    else:
        pending = {}
    if lead:
        save_toml(out / "config.toml", cfg)
    n_params = sum(p.numel() for p in model.parameters())
    if start >= cfg.steps and (out / "summary.json").exists():  # finished: read, not redone
        if lead:
            print(f"{out}: already finished ({cfg.steps} steps), nothing to train",
                  file=sys.stderr)
        stored = json.loads((out / "summary.json").read_text())
        stored.setdefault("train_scenes", train_split.scenes)
        return stored
    # The memory queue is updated identically on every process (models.parallel): no
    # buffer broadcast. Every parameter takes part in every step (checked for all variants).
    forward = model if size == 1 else torch.nn.parallel.DistributedDataParallel(
        model, forward_sync_buffers=False)

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=start, desc=f"train {cfg.model.variant}",
                   unit="step", dynamic_ncols=True)
    if start and lead:
        print(f"{out}: resuming from step {start} of {cfg.steps} (last.pt)", file=sys.stderr)
    tb = _tensorboard(out) if lead else None
    acc: dict[str, list[float]] = pending
    t0, done, interrupted = time.perf_counter(), 0, False
    with StopRequest() as stop:
        for step in range(start, cfg.steps):
            if stop_after is not None and done >= stop_after:
                break
            if stop.agreed(size):
                interrupted = True
                break
            model.train()
            for g in opt.param_groups:
                g["lr"] = lr_at(cfg, step)
            gen = BatchGenerator(step_generator(cfg.seed, step), cfg.batch_size, rows_of_rank.start)
            idx = batch_indices(train_split.n, cfg.batch_size, cfg.seed, step)[rows_of_rank]
            batch = train_split.batch(idx)
            if cfg.perturb > 0:
                batch = perturb_ego(batch, gen, cfg.perturb, cfg.perturb_offset, cfg.perturb_yaw,
                                    cfg.perturb_recover)
            with autocast(device):
                result = forward(batch, gen)
                loss, parts = model.loss(batch, result, gen)
            opt.zero_grad(set_to_none=True)
            loss.backward()  # DDP: the gradients are averaged over the processes here
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.clip)
            opt.step()
            parts = mean_over_processes(parts)
            done += 1
            for k, v in parts.items():
                acc.setdefault(k, []).append(v)
            s = step + 1
            if s % cfg.log_every == 0 or s == cfg.steps:
                row = {"step": s, "lr": lr_at(cfg, step)}
                row.update({f"train/{k}": float(np.mean(v)) for k, v in acc.items()})
                acc = {}
                if (s % cfg.val_every == 0 or s == cfg.steps) and lead:
                    val = evaluate(model, val_split, max_batches=cfg.val_batches)
                    row.update({f"val/{k}": v for k, v in val.items() if k in VAL_KEYS})
                    selecting = bool(cfg.select_every) and (s % cfg.select_every == 0
                                                            or s == cfg.steps)
                    if selecting:
                        cl = selector(model)
                        row.update({f"select/{k}": float(cl[k]) for k in SELECT_KEYS})
                    rows.append(row)
                    l2_name = "best_l2.pt" if cfg.select_every else "best.pt"
                    paths = []
                    if val.get("l2_avg", math.inf) < best:
                        best = val["l2_avg"]
                        paths.append(out / l2_name)
                    if selecting and row["select/pdms"] > best_cl:
                        best_cl = row["select/pdms"]
                        paths.append(out / "best.pt")
                    for path in (*paths, last):  # each with this step's best values
                        save_checkpoint(path, model, opt, to_dict(cfg), s, rows, best, best_cl,
                                        sample_route=train_split.route)
                    write_csv(out / "metrics.csv", rows)
                else:
                    rows.append(row)
                if tb is not None:
                    for k, v in row.items():
                        if k != "step":
                            tb.add_scalar(k, v, s)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{parts['loss']:.3f}", plan=f"{parts['loss_plan']:.3f}")
    if bar is not None:
        bar.close()
    if tb is not None:
        tb.close()
    if interrupted:
        if lead:  # the steps since the last checkpoint are kept, with their losses
            save_checkpoint(last, model, opt, to_dict(cfg), start + done, rows, best, best_cl,
                            pending=acc, sample_route=train_split.route)
            write_csv(out / "metrics.csv", rows)
            print(f"{out}: interrupted, saved last.pt at step {start + done}", file=sys.stderr)
        raise KeyboardInterrupt
    wall = time.perf_counter() - t0
    summary = {"variant": cfg.model.variant, "steps_done": rows[-1]["step"] if rows else 0,
               "finished": bool(rows) and rows[-1]["step"] == cfg.steps,
               "parameters": n_params, "best_val_l2_avg": best,
               "samples_per_s_this_call": done * cfg.batch_size / max(wall, 1e-9),
               "train_samples": train_split.n, "train_scenes": train_split.scenes,
               "ego_masked": ({k: v for k, v in train_split.ego_masked.items() if k != "masked"}
                              if train_split.ego_masked else None),
               "val_samples": val_split.n,
               "final": {k: v for k, v in (rows[-1] if rows else {}).items()},
               "best_select_pdms": best_cl if cfg.select_every else None,
               "threads": cfg.threads, "processes": size, "device": device_name(device)}
    if lead:
        write_csv(out / "metrics.csv", rows)
        plot_curves(out / "loss_curve.png", rows, f"{cfg.model.variant} on {cfg.data}")
        write_json(out / "summary.json", summary)
    if size > 1:
        torch.distributed.barrier()  # the others return once rank 0 has written
    return summary


def summary_text(res: dict, cfg: TrainConfig) -> str:
    """What ``fump train`` prints of a run's summary."""
    f = res["final"]
    return (f"{cfg.model.variant}: {res['parameters']:,} parameters, step {res['steps_done']}, "
            f"val/l2_avg {f.get('val/l2_avg', float('nan')):.3f} m, val/min_ade "
            f"{f.get('val/min_ade', float('nan')):.3f} m, "
            f"{res['samples_per_s_this_call']:.0f} samples/s")


def train_job(job: tuple) -> tuple[str, dict]:
    """(name, TrainConfig, run folder) -> (name, its summary): one training run, for a pool
    (the study's and the protocol's)."""
    name, tc, run = job
    return name, train(tc, Path(run), progress=False)
