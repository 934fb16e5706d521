"""Masking the ego's demonstrations (experiments.stages.train.mask_ego, the shot curve and the
scarce-data curve of protocol final-v2): which scenes keep them, that a masked sample
teaches the plan nothing while the other vehicles' futures stay, and on real generated
data."""

import numpy as np
import pytest
import torch

from experiments.stages.generate import GenerateConfig, generate
from experiments.stages.train import Split, TrainConfig, kept_scenes, mask_ego, train
from models.fump import FUMP, ModelConfig
from models.synthetic import synthetic_batch
from sim.dataset import DatasetReader
from sim.scenarios import FAMILY_NAMES, ScenarioConfig

UTURN = FAMILY_NAMES.index("uturn")
CRUISE = FAMILY_NAMES.index("cruise")


def test_kept_scenes_counts_nests_and_ignores_the_listing_order():
    scenes = np.arange(100, 140)
    fam = np.where(scenes < 110, UTURN, CRUISE)  # 10 U-turn scenes, 30 cruise scenes
    every = kept_scenes(scenes, fam)
    assert every.tolist() == scenes.tolist()
    for share, n in ((0.0, 0), (0.1, 1), (0.25, 3), (0.5, 5), (1.0, 10)):  # floor(10 s + 0.5)
        kept = kept_scenes(scenes, fam, keep_family={"uturn": share})
        assert np.isin(scenes[fam == CRUISE], kept).all()  # the other family untouched
        assert len(np.intersect1d(kept, scenes[fam == UTURN])) == n
    small = kept_scenes(scenes, fam, keep_family={"uturn": 0.25})
    large = kept_scenes(scenes, fam, keep_family={"uturn": 0.5})
    assert np.isin(small, large).all()  # nested points of the curve
    perm = np.random.default_rng(3).permutation(len(scenes))
    assert kept_scenes(scenes[perm], fam[perm], keep_family={"uturn": 0.5}).tolist() == \
        large.tolist()
    overall = kept_scenes(scenes, fam, keep=0.25)
    assert len(overall) == 10 and np.isin(kept_scenes(scenes, fam, keep=0.1), overall).all()
    both = kept_scenes(scenes, fam, keep=0.5, keep_family={"uturn": 0.0})
    assert not np.isin(scenes[fam == UTURN], both).any()
    assert set(both) <= set(kept_scenes(scenes, fam, keep=0.5))
    with pytest.raises(ValueError, match="twice"):
        kept_scenes(np.array([1, 1]), np.array([UTURN, UTURN]))


def test_bad_shares_are_refused_with_the_field_named():
    with pytest.raises(ValueError, match="ego_keep must"):
        TrainConfig(ego_keep=1.5)
    with pytest.raises(ValueError, match="unknown family 'u_turn'"):
        TrainConfig(ego_keep_family={"u_turn": 0.1})
    with pytest.raises(ValueError, match="ego_keep_family.uturn"):
        TrainConfig(ego_keep_family={"uturn": -0.1})


def _plan_outputs(out):
    return [out[k] for k in ("plan", "plan1", "plan_scores", "plan1_scores")]


@pytest.mark.parametrize("variant", ["fump", "ego_only"])
def test_a_masked_sample_contributes_zero_plan_gradient(variant):
    """With the ego's targets of samples 0 and 2 masked, the gradient of the training loss
    with respect to every plan output (modes, refined modes, their scores) is exactly zero
    in those samples and not in the others; FUMP still learns the others' motion there."""
    cfg = ModelConfig(variant=variant, d_model=16, heads=2, memory_capacity=50,
                      w_drivable=1.0)
    torch.manual_seed(0)
    model = FUMP(cfg).train()
    batch = synthetic_batch(4, seed=5)
    arrays = {k: v.numpy().copy() for k, v in batch.items()}
    arrays["scene"] = np.array([0, 1, 2, 3])
    arrays["family"] = np.array([UTURN, CRUISE, UTURN, CRUISE])
    info = mask_ego(arrays, keep_family={"uturn": 0.0})
    assert info["scenes_masked"] == 2 and info["by_family"]["uturn"] == {"scenes": 2, "kept": 0}
    masked = {k: torch.as_tensor(arrays[k]) for k in batch}
    assert not masked["agent_fut_valid"][[0, 2], 0].any()
    assert torch.equal(masked["agent_fut_valid"][:, 1:], batch["agent_fut_valid"][:, 1:])
    assert torch.equal(masked["agent_fut_valid"][[1, 3]], batch["agent_fut_valid"][[1, 3]])
    out = model(masked)
    loss, _ = model.loss(masked, out, update_memory=False)
    grads = torch.autograd.grad(loss, [*_plan_outputs(out), out["motion_full"]],
                                allow_unused=True)
    for g in grads[:-1]:
        assert g is not None
        assert torch.count_nonzero(g[[0, 2]]) == 0
        assert torch.count_nonzero(g[[1, 3]]) > 0
    if variant == "fump":  # the others' futures of the masked samples still teach motion
        assert torch.count_nonzero(grads[-1][[0, 2], 1:]) > 0


def test_no_mask_is_byte_for_byte_the_unmasked_loss():
    """The distribution loss's weight is 1 for every sample with an ego target: an unmasked
    batch's loss is bit-identical with or without it."""
    from models.fump import agent_poses, to_local
    from models.losses import candidate_endpoints, distribution_loss

    torch.manual_seed(1)
    model = FUMP(ModelConfig(variant="fump", d_model=16, heads=2, memory_capacity=50)).train()
    batch = synthetic_batch(4, seed=2)
    out = model(batch)
    pos, cs, vel = agent_poses(batch["agent_hist"][:, :1])
    radius = torch.linalg.vector_norm(vel[:, 0], dim=-1) * 6 * 0.5
    cand, cmask = candidate_endpoints(batch["map_polylines"], batch["map_type"].long(),
                                      batch["map_mask"].bool(), pos[:, 0], cs[:, 0], radius)
    ends = to_local(out["plan1"][:, :, -1, :2], pos[:, :1], cs[:, :1])
    ones = torch.ones(4)
    a = distribution_loss(ends, cand, cmask, radius)
    b = distribution_loss(ends, cand, cmask, radius, ones)
    assert torch.equal(a, b)
    half = distribution_loss(ends, cand, cmask, radius, torch.tensor([1.0, 0.0, 1.0, 0.0]))
    kept = distribution_loss(ends[[0, 2]], cand[[0, 2]], cmask[[0, 2]], radius[[0, 2]])
    assert torch.allclose(half, kept)


@pytest.fixture(scope="module")
def uturn_data(tmp_path_factory):
    """Six short real scenes, U-turns and cruises, all in the train split."""
    out = tmp_path_factory.mktemp("uturn") / "data"
    generate(GenerateConfig(scenes=6, scenes_per_shard=3, seed=11, split=(1.0, 0.0, 0.0),
                            scenario=ScenarioConfig(duration=6.0,
                                                    ego_mix={"uturn": 1.0, "cruise": 1.0})),
             out, progress=False)
    return out


def test_split_masks_the_ego_of_a_family_in_real_data(uturn_data):
    whole = Split(uturn_data, "train")
    raw = DatasetReader(uturn_data, "train").arrays(("scene", "family", "agent_fut_valid"))
    fam_of = {int(s): int(f) for s, f in zip(raw["scene"], raw["family"], strict=True)}
    uturns = sorted(s for s, f in fam_of.items() if f == UTURN)
    assert uturns and len(uturns) < len(fam_of)  # both families drawn
    none = Split(uturn_data, "train", ego_keep_family={"uturn": 0.0})
    assert whole.ego_masked is None
    assert none.ego_masked["masked"] == uturns
    assert none.ego_masked["samples_masked"] == int(np.isin(raw["scene"], uturns).sum())
    fv = none.tensors["agent_fut_valid"]
    in_uturn = torch.as_tensor(np.isin(raw["scene"], uturns))
    assert not fv[in_uturn, 0].any() and fv[~in_uturn, 0].any()
    assert torch.equal(fv[:, 1:], whole.tensors["agent_fut_valid"][:, 1:])  # others kept
    assert torch.count_nonzero(none.tensors["agent_fut"][in_uturn, 0]) == 0
    for k in ("agent_hist", "ego_state", "route_ref", "map_polylines"):  # inputs untouched
        assert torch.equal(none.tensors[k], whole.tensors[k])
    assert whole.n == none.n  # the samples stay: only the ego's targets go


def test_the_selection_drives_no_masked_scene(uturn_data):
    from experiments.stages.selection import ClosedLoopSelector

    masked = Split(uturn_data, "train", ego_keep_family={"uturn": 0.0}).ego_masked["masked"]
    sel = ClosedLoopSelector(uturn_data, n=6, skip=frozenset(masked))
    assert sel.scenes and all(s.family != "uturn" for s in sel.scenes)
    assert any(s.family == "uturn" for s in ClosedLoopSelector(uturn_data, n=6).scenes)


def test_a_masked_training_run_records_what_it_masked(tiny_data, tmp_path):
    model = ModelConfig(variant="fump", d_model=16, heads=2, memory_capacity=50,
                        w_drivable=1.0)
    cfg = TrainConfig(data=str(tiny_data), steps=2, batch_size=4, warmup=1, log_every=2,
                      val_every=2, model=model, ego_keep=0.0)
    res = train(cfg, tmp_path / "run", progress=False)
    info = res["ego_masked"]
    assert info["scenes_masked"] == info["scenes"] == res["train_scenes"]
    assert info["samples_masked"] == res["train_samples"] and "masked" not in info
    # Nothing teaches the plan: its losses are zero at every logged step.
    for part in ("plan", "cls", "refine", "dist", "drivable"):
        assert res["final"][f"train/loss_{part}"] == 0.0
    assert res["final"]["train/loss_motion"] > 0.0  # the others' futures still teach
