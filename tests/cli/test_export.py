"""Inference-only export (torch.export .pt2 and ONNX via onnxruntime) equals eager within 1e-4."""

import json

import lightning.pytorch as pl
import pytest
import torch

from egopose_pl.inference import export
from egopose_pl.inference.export import example_input, export_onnx, export_pt2, run_exported
from egopose_pl.inference.model import InferenceModel, inference_model
from egopose_pl.models import HeatmapNetConfig, LifterConfig
from egopose_pl.stages import EndToEnd, HeatmapStage, LiftingStage

from helpers.stage_batches import loader, make_batch

S = 64


def _save(model, path):
    t = pl.Trainer(accelerator="cpu", max_steps=1, logger=False, enable_checkpointing=False,
                   enable_progress_bar=False, enable_model_summary=False, default_root_dir=path.parent)
    t.fit(model, loader([make_batch(4, S)]))
    t.save_checkpoint(path, weights_only=True)
    return path


@pytest.fixture(scope="module")
def e2e_ckpt(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("export") / "e2e.ckpt"
    return _save(EndToEnd(image_size=S, heatmap_net=HeatmapNetConfig(18, 32), lifter=LifterConfig(hidden=64)), path)


def test_inference_model_drops_heatmap_decoder_and_matches_stage(e2e_ckpt):
    from egopose_pl.stages import load_stage

    stage = load_stage(e2e_ckpt, EndToEnd)
    model = inference_model(e2e_ckpt)
    assert model.lifter.heatmap_decoder is None and stage.lifter.heatmap_decoder is not None
    n_dec = sum(p.numel() for p in stage.lifter.heatmap_decoder.parameters())
    assert sum(p.numel() for p in model.parameters()) == sum(p.numel() for p in stage.parameters()) - n_dec
    image = example_input(S, 3)
    with torch.no_grad():
        torch.testing.assert_close(model(image), stage({"image": image}).pose3d)


@pytest.mark.parametrize("fmt", ["pt2", pytest.param("onnx", marks=pytest.mark.slow)])
def test_export_equals_eager(e2e_ckpt, tmp_path, fmt):
    model = inference_model(e2e_ckpt)
    path = (export_pt2 if fmt == "pt2" else export_onnx)(model, tmp_path / f"m.{fmt}", S)
    for batch in (1, 5):  # dynamic batch dimension
        image = example_input(S, batch, seed=batch)
        with torch.no_grad():
            ref, got = model(image), run_exported(path, image)
        assert got.shape == (batch, 16, 3)
        assert (got - ref).abs().max().item() < 1e-4


def test_cli_export_with_check(e2e_ckpt, tmp_path, capsys):
    out = tmp_path / "sub" / "model.pt2"
    assert export.main([str(e2e_ckpt), "--format", "pt2", "--out", str(out), "--check"]) == 0
    printed = capsys.readouterr()
    report = json.loads(printed.out.strip().splitlines()[-1])
    assert out.is_file() and report["max_abs_diff"] < 1e-4 and report["image_size"] == S
    assert report["files"] == [str(out)]
    steps = [line.split("] ", 1)[1] for line in printed.err.splitlines() if line.startswith("[export ")]
    assert [s.split()[0] for s in steps] == ["loading", "exporting", "checking", "done:"], printed.err


@pytest.mark.slow
def test_cli_export_onnx_is_one_file(e2e_ckpt, tmp_path, capsys):
    """The weights are inside model.onnx: no model.onnx.data beside it (a stale one is removed), and the file
    alone, copied elsewhere, runs in onnxruntime."""
    out = tmp_path / "model.onnx"
    (tmp_path / "model.onnx.data").write_bytes(b"stale")
    assert export.main([str(e2e_ckpt), "--format", "onnx", "--out", str(out), "--check"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["files"] == [str(out)] and report["max_abs_diff"] < 1e-4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.onnx"]
    alone = tmp_path / "elsewhere" / "copy.onnx"
    alone.parent.mkdir()
    alone.write_bytes(out.read_bytes())
    image = example_input(S, 2, seed=3)
    with torch.no_grad():
        assert (run_exported(alone, image) - inference_model(e2e_ckpt)(image)).abs().max().item() < 1e-4


def test_cli_export_from_lifting_plus_heatmap_checkpoint(tmp_path):
    hm = _save(HeatmapStage(image_size=S, heatmap_net=HeatmapNetConfig(18, 32)), tmp_path / "hm.ckpt")
    lift = _save(LiftingStage(image_size=S, lifter=LifterConfig(hidden=64)), tmp_path / "lift.ckpt")
    assert export.main([str(lift), "--format", "pt2", "--out", str(tmp_path / "a.pt2")]) == 2  # no image net
    assert export.main([str(hm), "--format", "pt2", "--out", str(tmp_path / "a.pt2")]) == 2  # no 3D
    model = inference_model(lift, heatmap_checkpoint=hm)
    assert isinstance(model, InferenceModel)
    assert export.main([str(lift), "--heatmap-checkpoint", str(hm), "--format", "pt2",
                        "--out", str(tmp_path / "b.pt2"), "--check"]) == 0
