"""Checkpoints saved before the package's modules moved (commit 288acd9, tests/fixtures/checkpoints/README.md) still
load: each stage rebuilt from its own checkpoint, the inference model from the end-to-end one, and a run resumed
from the stored lifter checkpoint through the real CLI (Lightning restores its callbacks' and loops' state)."""

from __future__ import annotations

import pytest
import torch

from egopose_pl.inference.model import inference_model
from egopose_pl.stages import EndToEnd, HeatmapStage, LiftingStage, load_stage
from egopose_pl.training.checkpoints import load_checkpoint

from helpers.cli import egopose, lifting_args, ok
from helpers.stored import stored_checkpoint as unpack

STAGES = {"heatmap": HeatmapStage, "lifting": LiftingStage, "end_to_end": EndToEnd}


@pytest.mark.parametrize("name", sorted(STAGES))
def test_a_stored_stage_checkpoint_rebuilds_its_stage(name, tmp_path):
    path = unpack(name, tmp_path)
    stage = load_stage(path)
    assert type(stage) is STAGES[name]
    stored = load_checkpoint(path)["state_dict"]
    assert stage.state_dict().keys() == stored.keys()  # every stored weight has its place, none is missing
    assert all(torch.equal(v, stored[k]) for k, v in stage.state_dict().items())


def test_the_stored_end_to_end_checkpoint_gives_the_inference_model(tmp_path):
    model = inference_model(unpack("end_to_end", tmp_path))
    pose = model(torch.zeros(1, 3, 64, 64))
    assert pose.shape == (1, 16, 3) and torch.isfinite(pose).all()


@pytest.mark.slow
def test_a_run_resumes_from_the_stored_lifter_checkpoint(shards, tmp_path):
    stored = unpack("lifting", tmp_path)
    run = tmp_path / "run"
    proc = ok(egopose("fit", *lifting_args(shards, run, "--data.batches_per_epoch", "1", "--trainer.max_epochs", "2",
                                           "--trainer.limit_val_batches", "1"), "--ckpt_path", str(stored),
                      cwd=tmp_path))
    assert "Restoring states from the checkpoint path" in proc.stdout + proc.stderr
    resumed, before = load_checkpoint(run / "checkpoints" / "last.ckpt"), load_checkpoint(stored)
    assert resumed["epoch"] == 1 and resumed["global_step"] == before["global_step"] + 1
    assert resumed["callbacks"].keys() == before["callbacks"].keys()  # the checkpoint callbacks' state carried on
    # its init arguments carried on; fields added since take their defaults (the behaviour of the time: sqrt)
    saved = before["hyper_parameters"]
    assert resumed["hyper_parameters"] == {**saved, "optim": {**saved["optim"], "lr_scaling": "sqrt", "fused": None}}
