"""The stages learn: on a small fixed generated set, the heatmap stage's PCK and the lifter's MPJPE after a few
hundred steps beat what a model without any per-frame knowledge scores (each joint at its mean 2D position /
the mean 3D pose of the set) by a margin that a broken training misses. Each planted fault must fail the same
check: a sign-flipped loss (broken loss), targets taken from other samples (wrong target), a learning rate of
0 (frozen optimiser), left / right labels swapped (flipped label).

The set: 2 training subjects of the synthetic recipe, every motion family; batches drawn once, shuffled across
subjects, scored on the same frames (this tests learning, not generalisation)."""

from __future__ import annotations

import pytest
import torch

from egopose_pl.data.corruption import CorruptionConfig
from egopose_pl.data.datamodule import EgoPoseDataModule, SourceConfig
from egopose_pl.models import HeatmapNetConfig, LifterConfig
from egopose_pl.recipes.synthetic import generate
from egopose_pl.skeleton import FLIP_PERM, HEATMAP_FLIP_PERM
from egopose_pl.stages import HeatmapStage, LiftingStage
from egopose_pl.stages.base import OptimConfig

FAULTS = ("sign-flipped loss", "targets of other samples", "lr 0", "left / right labels swapped")
# stage -> (image px, batch, steps, lr); the lifter's 128 px gives 15 x 15 maps (at 64 px it learns no more than
# the mean pose in this budget)
SETUP = {"heatmap": (64, 8, 80, 1e-3), "lifter": (128, 16, 200, 2e-3)}
CLEAN = CorruptionConfig(split_prob=0, occluded_split_prob=0, jitter_prob=0, miss_prob=0, swap_prob=0)


def _shuffled_batches(stage: str, root) -> list[dict]:
    """The training split as evaluation batches (no augmentation), re-batched in a fixed random order so each
    batch mixes subjects and frames (a target of another sample is then another pose)."""
    size, batch_size, _, _ = SETUP[stage]
    pose_only = stage == "lifter"
    data = EgoPoseDataModule(val_sources=[SourceConfig("set", [str(root / "train-*.tar")], augmentation="none")],
                             batch_size=batch_size, num_workers=0, image_size=size, pose_only=pose_only,
                             sigma=2.0, corruption=CLEAN)
    batches = list(data.val_dataloader())
    joined = {k: torch.cat([b[k] for b in batches]) if torch.is_tensor(batches[0][k]) else
              [x for b in batches for x in b[k]] for k in batches[0]}
    n = len(joined["key"])
    order = torch.randperm(n, generator=torch.Generator().manual_seed(0))
    return [{k: v[idx] if torch.is_tensor(v) else [v[i] for i in idx] for k, v in joined.items()}
            for idx in order[: n - n % batch_size].split(batch_size)]


@pytest.fixture(scope="module")
def learning_sets(tmp_path_factory):
    root = tmp_path_factory.mktemp("learning")
    generate(root / "rendered", subjects=4, frames_per_subject=24, seed=3, image_size=64, workers=2)
    generate(root / "pose", subjects=4, frames_per_subject=200, seed=3, pose_only=True, workers=2)
    return {"heatmap": _shuffled_batches("heatmap", root / "rendered"),
            "lifter": _shuffled_batches("lifter", root / "pose")}


def _trained_score(stage: str, batches: list[dict], fault: str | None) -> float:
    """PCK (heatmap stage) or MPJPE in mm (lifter) on `batches` after SETUP's steps on them, with `fault` planted.
    The stage's own pieces, without a Trainer (seconds, not a minute): on_after_batch_transfer, forward, loss,
    configure_optimizers; then its validation metrics."""
    size, _, steps, lr = SETUP[stage]
    torch.manual_seed(0)
    optim = OptimConfig(lr=0.0 if fault == "lr 0" else lr)
    if stage == "heatmap":
        model = HeatmapStage(image_size=size, heatmap_net=HeatmapNetConfig(backbone_depth=18, head_channels=64),
                             optim=optim)
        target, flip = "heatmaps", HEATMAP_FLIP_PERM
    else:
        model = LiftingStage(image_size=size, lifter=LifterConfig(kind="dual", latent_dim=20), optim=optim)
        target, flip = "pose3d", FLIP_PERM
    optimiser = model.configure_optimizers()
    model.train()
    for step in range(steps):
        batch = model.on_after_batch_transfer(batches[step % len(batches)], 0)
        if fault == "targets of other samples":
            batch = {**batch, target: batch[target].roll(1, 0)}
        if fault == "left / right labels swapped":
            batch = {**batch, target: batch[target][:, flip]}
        loss, _ = model.loss(batch, model(batch))
        optimiser.zero_grad()
        (-loss if fault == "sign-flipped loss" else loss).backward()
        optimiser.step()
    model.eval()
    with torch.no_grad():
        for batch in batches:
            batch = model.on_after_batch_transfer(batch, 0)
            model.update_metrics("val", batch, model(batch))
    if stage == "heatmap":
        return float(model.val_pck.compute()["pck"])
    return float(model.val_pose_metrics.compute()["mpjpe_mm"])


def _no_knowledge_score(stage: str, batches: list[dict]) -> float:
    """What every frame's mean answer scores: PCK@0.1 of each joint at its mean in-view 2D position (model-input
    px), or MPJPE (mm) of the set's mean Neck-relative pose."""
    if stage == "lifter":
        pose = torch.cat([b["pose3d"] for b in batches])
        return float((pose - pose.mean(0)).norm(dim=-1).mean() * 1000)
    kp = torch.cat([b["kp2d"] for b in batches])
    visible = kp[..., 2] == 2
    mean_xy = (kp[..., :2] * visible[..., None]).sum(0) / visible.sum(0).clamp_min(1)[:, None]
    hit = (kp[..., :2] - mean_xy).norm(dim=-1) <= 0.1 * SETUP["heatmap"][0]
    return float(hit[visible].float().mean())


def _learned(stage: str, score: float, baseline: float) -> bool:
    """The check: PCK at least 0.05 above the mean-position baseline (~0.81: the body sits in much the same place
    under a head-mounted camera; trained 0.91, the nearest fault 0.68), MPJPE at most 0.85 x the mean pose's
    (trained ~0.72 x, the nearest fault ~1.05 x)."""
    return score >= baseline + 0.05 if stage == "heatmap" else score <= 0.85 * baseline


@pytest.mark.parametrize("stage", list(SETUP))
def test_the_stage_learns_beyond_the_mean_answer(learning_sets, stage):
    batches = learning_sets[stage]
    score, baseline = _trained_score(stage, batches, None), _no_knowledge_score(stage, batches)
    assert _learned(stage, score, baseline), (score, baseline)


@pytest.mark.parametrize("fault", FAULTS)
@pytest.mark.parametrize("stage", list(SETUP))
def test_the_learning_check_fails_on_a_planted_fault(learning_sets, stage, fault):
    batches = learning_sets[stage]
    score, baseline = _trained_score(stage, batches, fault), _no_knowledge_score(stage, batches)
    assert not _learned(stage, score, baseline), (score, baseline)
