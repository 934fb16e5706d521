"""``fump bench batching``: can one batched forward plan several closed-loop episodes?

A batched closed loop (episodes in lockstep, one forward for every episode's ego at each
replanning tick) gives the same episodes as the one-at-a-time loop only if (a) a sample's
outputs do not depend on the batch it is in, or (b) the closed loop does not amplify the
difference. This measures both, in one run:

- **batch invariance**: for every variant (default size, untrained weights: the same
  kernels), the largest difference between a sample's outputs alone (batch 1) and inside a
  batch of ``batch`` real closed-loop samples, and the time per sample at both sizes;
- **closed-loop sensitivity**: a FUMP episode per scene driven twice, once as is and once
  with every plan moved by Gaussian noise of ``eps`` metres (about the batch difference),
  and how far the two episodes' logs end up apart.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from experiments.kit.tables import header
from sim.scores import scores_of

SCENES = (("cruise", 101), ("merge", 102), ("cut_in", 103))


def _samples(n: int) -> list[dict]:
    from experiments.closedloop.loop import ClosedLoopConfig
    from sim.episode import run_episode
    from sim.perception import History, build_sample
    from sim.scenarios import graph_for, sample_scenario

    cfg = ClosedLoopConfig()
    out = []
    for k in range(n):
        fam, seed = SCENES[k % len(SCENES)]
        scn = sample_scenario(cfg.scenario, seed + 10 * (k // len(SCENES)), fam)
        ref = run_episode(scn, cfg.scenario)
        hist = History(ref.states, ref.valid, ref.size, ref.cls, 1.0 / cfg.scenario.log_hz)
        out.append(build_sample(hist, 30, 0, graph_for(scn.map), cfg.sample,
                                route=list(scn.routes[0])))
    return out


def batch_invariance(batch: int = 4, variants=("ego_only", "fump")) -> list[dict]:
    from models.fump import ModelConfig, build
    from planners.learned import LearnedPlanner

    samples = _samples(batch)
    stacked = {k: np.stack([np.asarray(s[k]) for s in samples]) for k in samples[0]}
    rows = []
    for v in variants:
        torch.manual_seed(0)
        p = LearnedPlanner(build(ModelConfig(variant=v)))
        t0 = time.perf_counter()
        one = [p.outputs({k: np.asarray(x)[None] for k, x in s.items()}) for s in samples]
        t1 = time.perf_counter()
        many = p.outputs(stacked)
        t2 = time.perf_counter()
        dev = {k: float(max(np.abs(one[i][k][0] - many[k][i]).max() for i in range(batch)))
               for k in ("plan", "plan_scores", "motion")}
        rows.append({"variant": v, "max_abs_diff": dev,
                     "identical": all(np.array_equal(one[i][k][0], many[k][i])
                                      for i in range(batch) for k in one[0]),
                     "ms_per_sample_1": (t1 - t0) / batch * 1e3,
                     "ms_per_sample_batch": (t2 - t1) / batch * 1e3})
    return rows


def sensitivity(eps: float = 5e-6) -> list[dict]:
    from experiments.closedloop.loop import ClosedLoopConfig, run_closed_loop
    from models.fump import ModelConfig, build
    from planners.learned import LearnedPlanner
    from sim.scenarios import sample_scenario

    class Nudged(LearnedPlanner):
        """The planner's plans moved by N(0, eps^2) per coordinate."""

        def __init__(self, inner: LearnedPlanner, eps: float) -> None:
            self.__dict__.update(inner.__dict__)
            self.eps, self.rng = eps, np.random.default_rng(0)

        def plan_batch(self, samples):
            p = super().plan_batch(samples)
            return p + self.eps * self.rng.standard_normal(p.shape).astype(p.dtype)

    torch.manual_seed(0)
    planner = LearnedPlanner(build(ModelConfig(variant="fump")))
    cfg = ClosedLoopConfig()
    rows = []
    for fam, seed in SCENES:
        scn = sample_scenario(cfg.scenario, seed, fam)
        a = run_closed_loop(scn, planner, cfg).summary()
        b = run_closed_loop(scn, Nudged(planner, eps), cfg).summary()
        la, lb = np.asarray(a["log"]["xy"]), np.asarray(b["log"]["xy"])
        n = min(len(la), len(lb))
        rows.append({"family": fam, "seed": seed, "same_scores": scores_of(a) == scores_of(b),
                     "max_log_diff_m": float(np.abs(la[:n] - lb[:n]).max()),
                     "numbers_differing": int((la[:n] != lb[:n]).sum()), "numbers": int(la.size)})
    return rows


def main(batch: int = 4, eps: float = 5e-6) -> dict:
    torch.set_num_threads(1)
    inv, sens = batch_invariance(batch), sensitivity(eps)
    print(f"Batch invariance: a sample alone vs inside a batch of {batch} real closed-loop "
          "samples (untrained default-size weights, one thread)")
    print(*header("variant", "outputs identical", "max |Δ plan| [m]", "max |Δ plan score|",
                  "max |Δ motion| [m]", "ms per sample, batch 1", f"batch {batch}"), sep="\n")
    for r in inv:
        d = r["max_abs_diff"]
        print(f"| {r['variant']} | {'yes' if r['identical'] else 'no'} | {d['plan']:.1e} | "
              f"{d['plan_scores']:.1e} | {d['motion']:.1e} | {r['ms_per_sample_1']:.1f} | "
              f"{r['ms_per_sample_batch']:.1f} |")
    print(f"\nClosed-loop sensitivity: FUMP (untrained) through the MPC, every plan moved by "
          f"N(0, ({eps:g} m)^2)")
    print(*header("scene", "same scores", "max |Δ| of the logged positions [m]",
                  "logged numbers that differ"), sep="\n")
    for r in sens:
        print(f"| {r['family']} (seed {r['seed']}) | {'yes' if r['same_scores'] else 'no'} | "
              f"{r['max_log_diff_m']:.3f} | {r['numbers_differing']} of {r['numbers']} |")
    return {"batch_invariance": inv, "sensitivity": sens}
