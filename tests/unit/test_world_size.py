"""The recipe at any world size (data/datamodule.py split_epoch_over_ranks, stages/base.py lr_scaling): at N = 1, 2
and 8 ranks, the steps per epoch (so the validation points: each epoch's end) and the checkpoint points (every
`--checkpoint_every_n_steps` global steps) are equal without the split, and the learning rate follows the named
rule. Processes are too many for 8 ranks here, so the rank count is set (dist_info / world_size), not started;
tests/cli/test_cli.py runs 2 gloo ranks and checks the logged lr."""

from __future__ import annotations

import math

import pytest

from egopose_pl.data import datamodule
from egopose_pl.models import LifterConfig
from egopose_pl.stages import LiftingStage
from egopose_pl.stages.base import OptimConfig, lr_scale


def schedule(split: bool, ranks: int, monkeypatch, batches: int = 1000, epochs: int = 3, every: int = 500) -> dict:
    monkeypatch.setattr(datamodule, "dist_info", lambda: (0, ranks))
    per_epoch = datamodule.EgoPoseDataModule(batches_per_epoch=batches, split_epoch_over_ranks=split
                                             ).rank_batches_per_epoch
    steps = per_epoch * epochs
    return {"steps": steps, "validation": [per_epoch * (e + 1) for e in range(epochs)],
            "checkpoints": [s for s in range(1, steps + 1) if s % every == 0 or s % per_epoch == 0]}


def test_without_the_split_the_schedule_is_the_same_at_1_2_and_8_ranks(monkeypatch):
    one, two, eight = (schedule(False, n, monkeypatch) for n in (1, 2, 8))
    assert one == two == eight
    assert one["steps"] == 3000 and one["validation"] == [1000, 2000, 3000]


def test_with_the_split_an_epoch_holds_the_same_samples_in_fewer_steps(monkeypatch):
    for n in (1, 2, 8):
        plan = schedule(True, n, monkeypatch)
        assert plan["steps"] == 3 * math.ceil(1000 / n)
        assert plan["steps"] * n >= 3000 > (plan["steps"] - 3) * n  # the samples of 3 x 1000 batches, rounded up


@pytest.mark.parametrize("rule", ["none", "linear", "sqrt"])
def test_the_lr_follows_the_rule(rule, monkeypatch):
    expected = {"none": lambda n: 1.0, "linear": float, "sqrt": math.sqrt}[rule]
    for n in (1, 2, 8):
        stage = LiftingStage(image_size=64, lifter=LifterConfig(hidden=16), optim=OptimConfig(lr=1e-3, lr_scaling=rule))
        monkeypatch.setattr(LiftingStage, "world_size", property(lambda self, n=n: n))
        optimiser = stage.configure_optimizers()
        assert optimiser.param_groups[0]["lr"] == pytest.approx(1e-3 * expected(n))
    assert lr_scale(rule, 8) == pytest.approx(expected(8))


def test_an_unknown_rule_is_named():
    with pytest.raises(ValueError, match="optim.lr_scaling must be 'none', 'linear' or 'sqrt', got 'cubic'"):
        lr_scale("cubic", 2)


@pytest.mark.parametrize("fused", [None, True, False])
def test_fused_adam_is_an_option_and_steps(fused):
    """optim.fused: None is on only on CUDA (off here); True runs torch's fused Adam, on the CPU too."""
    import torch

    from helpers.stage_batches import make_batch

    stage = LiftingStage(image_size=64, lifter=LifterConfig(hidden=16), optim=OptimConfig(fused=fused))
    optimiser = stage.configure_optimizers()
    assert bool(optimiser.defaults["fused"]) is bool(fused)
    before = [p.detach().clone() for p in stage.parameters()]
    batch = make_batch(2)
    loss, _ = stage.loss(batch, stage(batch))
    loss.backward()
    optimiser.step()
    assert any(not torch.equal(a, b) for a, b in zip(before, stage.parameters()))
