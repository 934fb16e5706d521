"""Closed-loop model selection: score a model on a small fixed set of training scenes.

Open-loop validation L2 cannot pick checkpoints for driving (it moved the other way as
closed-loop driving improved: docs/results/before-2026-12-18.md), so
``fump train --set select_every=N`` drives a few scenes of the dataset's *training* split
(rebuilt from the generator config stored in its manifest, never the closed-loop test
roots) through planner -> MPC -> MuJoCo every N steps and keeps ``best.pt`` by the mean
PDMS there. The scenes are chosen once, one per family in the order of the training scenes
(non-adversarial families first), and their expert reference runs are computed once and
reused.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from experiments.closedloop.cache import ReferenceCache
from experiments.closedloop.loop import ClosedLoopConfig, run_closed_loop
from experiments.kit.config import from_dict
from experiments.stages.generate import GenerateConfig
from sim.metrics import route_arclength
from sim.perception import route_polyline
from sim.scenarios import ADVERSARIAL, graph_for, sample_scenario, scene_seed
from sim.schema import COL
from sim.scores import keys

SELECT_KEYS = keys("pdms", "drivable_area", "success")
"""What a selection round logs (``select/pdms`` ...); best.pt follows the mean PDMS."""


class ClosedLoopSelector:
    """Scores models on ``n`` training scenes of dataset ``root`` (mean over scenes)."""

    def __init__(self, root: str | Path, n: int = 6, warmup: float = 2.0,
                 skip: frozenset[int] = frozenset()) -> None:
        """``skip``: training scenes (by index) never selected on (those whose ego
        demonstrations the run masks, experiments.stages.train.mask_ego)."""
        man = json.loads((Path(root) / "manifest.json").read_text())
        gen = from_dict(GenerateConfig, man["generator"], f"{root} generator config")
        goal = min(ClosedLoopConfig.goal_time, 0.75 * gen.scenario.duration)  # short scenes
        self.cl = ClosedLoopConfig(scenario=gen.scenario, sample=gen.sample, warmup=warmup,
                                   goal_time=goal, route=gen.route)
        train = [sample_scenario(gen.scenario, scene_seed(gen.seed, i))
                 for i in sorted(int(i) for i in man["splits"]["train"]) if i not in skip]
        if not train:
            raise ValueError(f"{root}: no training scene to select on")
        # One scene per family, in the order of the training scenes, non-adversarial first
        # (adversarial ones only where too few others exist).
        self.scenes, seen = [], set()
        for adversarial in (False, True):
            for scn in train:
                if (scn.family in ADVERSARIAL) != adversarial or scn.family in seen:
                    continue
                if len(self.scenes) < n:
                    seen.add(scn.family)
                    self.scenes.append(scn)
        self._refs = {}
        self._store = ReferenceCache.from_env()

    def _reference(self, scn):
        if scn.seed not in self._refs:
            ref = self._store.reference(scn, self.cl.scenario)
            line = route_polyline(graph_for(scn.map), list(scn.routes[0]))
            s = route_arclength(line, ref.states[:, 0, :2], ref.states[:, 0, COL["yaw"]])
            f0 = int(round(self.cl.warmup * self.cl.scenario.log_hz))
            self._refs[scn.seed] = (ref, float(s[-1] - s[f0]))
        return self._refs[scn.seed]

    def __call__(self, model) -> dict[str, float]:
        """Mean PDMS, DAC and success of ``model`` (a models.fump.FUMP) over the scenes."""
        from planners.learned import LearnedPlanner

        was_training = model.training
        planner = LearnedPlanner(model.eval())
        rows = []
        for scn in self.scenes:
            ref, progress = self._reference(scn)
            r = run_closed_loop(scn, planner, self.cl, reference=ref,
                                reference_progress=progress)
            rows.append([r.scores.value(k) for k in SELECT_KEYS])
        model.train(was_training)
        return dict(zip(SELECT_KEYS, np.mean(rows, axis=0).tolist(), strict=True))
