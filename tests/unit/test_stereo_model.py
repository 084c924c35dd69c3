"""The stereo model (issue 21): the stages on batches of V = 2 views (one HeatmapNet on every view, the lifter
on both views' maps stacked), checkpoints recording the views, mono / stereo mismatches as clear errors, and
the V-image export equal to eager."""

import json

import lightning.pytorch as pl
import pytest
import torch

from egopose_pl.data.heatmaps import encode
from egopose_pl.errors import InputError
from egopose_pl.inference import export
from egopose_pl.inference.export import example_input, export_onnx, export_pt2, run_exported
from egopose_pl.inference.model import inference_model
from egopose_pl.models import HeatmapNet, LifterConfig
from egopose_pl.stages import EndToEnd, HeatmapStage, LiftingStage, StageOutput, load_stage
from egopose_pl.training.checkpoints import load_checkpoint

from helpers.cli import egopose
from helpers.stage_batches import loader, losses_before_after, make_batch
from helpers.stereo import S, V, fit_and_save, make_stereo_batch, small

H = 7








def assert_same_outputs(a: StageOutput, b: StageOutput) -> None:
    for x, y in zip(a.tensors(), b.tensors()):
        assert (x is None) == (y is None)
        if x is not None:
            torch.testing.assert_close(x, y)


# -- shapes -------------------------------------------------------------------------------------------
def test_shapes_through_each_stage(tmp_path):
    batch = make_stereo_batch(3)
    out = small(HeatmapStage).eval()(batch)
    assert out.heatmaps.shape == (3, V, 15, H, H) and out.pose3d is None
    for kind, recon in (("dual", (3, V, 15, H, H)), ("single", None), ("coordinate", None)):
        out = small(LiftingStage, kind).eval()(batch)
        assert out.pose3d.shape == (3, 16, 3) and out.heatmaps is None
        assert out.lifter_input is batch["input_heatmaps"]
        assert (out.reconstructed_heatmaps is None) if recon is None else out.reconstructed_heatmaps.shape == recon
    out = small(EndToEnd).eval()(batch)
    assert out.heatmaps.shape == (3, V, 15, H, H) and out.lifter_input is out.heatmaps
    assert out.pose3d.shape == (3, 16, 3) and out.reconstructed_heatmaps.shape == (3, V, 15, H, H)
    _, hm = fit_and_save(small(HeatmapStage, views=1), tmp_path, "hm", [make_batch(4, S)])  # a mono stage 1
    stage1 = small(LiftingStage, heatmap_source="stage1", heatmap_checkpoint=str(hm)).eval()
    with torch.no_grad():
        out = stage1(batch)
        per_view = [load_stage(hm)({"image": batch["image"][:, v]}).heatmaps for v in range(V)]
    torch.testing.assert_close(out.heatmaps, torch.stack(per_view, 1))
    assert out.lifter_input is out.heatmaps and out.pose3d.shape == (3, 16, 3)
    assert out.reconstructed_heatmaps.shape == (3, V, 15, H, H)


def test_lifters_read_both_views_stacked():
    """Every lifter kind reads V x 15 maps: the dual / single encoder's first convolution has 30 input channels,
    the dual decoder reconstructs 30, the coordinate lifter's MLP reads 30 2D joints."""
    for kind in ("dual", "single"):
        lifter = LifterConfig(kind, hidden=64, views=V).build(H)
        assert lifter.encoder[0].in_channels == V * 15
    assert LifterConfig("dual", hidden=64, views=V).build(H).heatmap_decoder[-1].out_channels == V * 15
    assert LifterConfig("coordinate", views=V).build(H).net[0].in_features == V * 15 * 2
    assert LifterConfig().channels == 15 and LifterConfig(views=3).channels == 45
    with pytest.raises(ValueError, match="lifter views must be a positive integer, got 0"):
        LifterConfig(views=0).build(H)
    with pytest.raises(ValueError, match="HeatmapStage views must be a positive integer, got 0"):
        small(HeatmapStage, views=0)


def test_one_heatmap_net_shared_by_the_views():
    """One HeatmapNet (the mono stage's parameter count) whose output for a view does not depend on its slot."""
    stereo, mono = small(HeatmapStage).eval(), small(HeatmapStage, views=1)
    assert sum(isinstance(m, HeatmapNet) for m in stereo.modules()) == 1
    assert sum(p.numel() for p in stereo.parameters()) == sum(p.numel() for p in mono.parameters())
    batch = make_stereo_batch(2)
    swapped = {**batch, "image": batch["image"].flip(1)}
    with torch.no_grad():
        out, out_swapped = stereo(batch).heatmaps, stereo(swapped).heatmaps
        alone = stereo.heatmap_net(batch["image"][:, 1])
    torch.testing.assert_close(out[:, 0], out_swapped[:, 1])
    torch.testing.assert_close(out[:, 1], out_swapped[:, 0])
    torch.testing.assert_close(out[:, 1], alone)


@pytest.mark.parametrize("kind", ["dual", "single", "coordinate"])
def test_swapping_the_views_changes_the_lifted_pose(kind):
    """The lifter knows which view is which (it is not view-symmetric): swapping the two views' maps moves the
    pose, and the dual lifter's reconstruction is not the swapped reconstruction."""
    torch.manual_seed(0)
    model = small(LiftingStage, kind).eval()
    batch = make_stereo_batch(4)
    swapped = {**batch, "input_heatmaps": batch["input_heatmaps"].flip(1)}
    with torch.no_grad():
        out, out_swapped = model(batch), model(swapped)
    assert (out.pose3d - out_swapped.pose3d).abs().max() > 1e-3
    if kind == "dual":
        assert (out.reconstructed_heatmaps.flip(1) - out_swapped.reconstructed_heatmaps).abs().max() > 1e-4


# -- training -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("cls,kw", [(HeatmapStage, {}), (LiftingStage, {}), (LiftingStage, {"lifter": "single"}),
                                    (LiftingStage, {"lifter": "coordinate"}), (EndToEnd, {})])
def test_a_few_steps_on_stereo_batches_lower_the_loss(cls, kw):
    torch.manual_seed(0)
    model = small(cls, **kw).train()
    before, after = losses_before_after(model, make_stereo_batch(8, n_3d=6))
    assert after < 0.9 * before


def test_losses_cover_both_views():
    """The stage-1 loss is the heatmap MSE over all views' labelled maps; EndToEnd's 2D term and the lifter's
    reconstruction sum over both views' maps of a sample."""
    from egopose_pl.models.losses import heatmap_mse, heatmap_sse, reconstruction_loss

    batch = make_stereo_batch(3)
    hm = small(HeatmapStage).eval()
    with torch.no_grad():
        out = hm(batch)
    flat = [x.flatten(1, 2) for x in (out.heatmaps, batch["heatmaps"], batch["joint_weight"])]
    torch.testing.assert_close(hm.loss(batch, out)[0], heatmap_mse(*flat))
    e2e = small(EndToEnd).eval()
    with torch.no_grad():
        out = e2e(batch)
        _, parts = e2e.loss(batch, out)
    per_view = [heatmap_sse(out.heatmaps[:, v], batch["heatmaps"][:, v], batch["joint_weight"][:, v])
                for v in range(V)]
    torch.testing.assert_close(parts["heatmap_sse"], sum(per_view))  # every sample labelled in both views
    recon = [reconstruction_loss(out.reconstructed_heatmaps[:, v], out.heatmaps[:, v]) for v in range(V)]
    torch.testing.assert_close(parts["recon"], sum(recon))


def test_pck_over_all_views_and_per_view():
    """val_pck counts every view's joints; val_pck_views[v] only view v's."""
    model = small(HeatmapStage).eval()
    batch = make_stereo_batch(2)
    far = batch["kp2d"].clone()
    far[:, 1, :, :2] = (far[:, 1, :, :2] + S / 2) % S  # view 1 predicted half an image away from its labels
    predicted, _ = encode(far, S, H)
    model.update_metrics("val", batch, StageOutput(heatmaps=predicted))
    views = [m.compute()["pck"].item() for m in model.val_pck_views]
    assert views == [1.0, 0.0] and model.val_pck.compute()["pck"].item() == pytest.approx(0.5)
    assert not hasattr(small(HeatmapStage, views=1), "val_pck_views")


# -- checkpoints --------------------------------------------------------------------------------------
@pytest.mark.parametrize("cls", [HeatmapStage, LiftingStage, EndToEnd])
def test_stereo_checkpoint_roundtrip_and_test_metrics(tmp_path, cls):
    """A real Trainer on stereo batches with uint8 images (normalised per view on the device), checkpoint
    saved and rebuilt by load_stage with its views; the test loop logs PCK per view where the stage has PCK."""
    raw = torch.randint(0, 256, (4, V, 3, S, S), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    data = [{**make_stereo_batch(4, n_3d=3, seed=i), "image": raw} for i in range(2)]
    model = small(cls)
    t, path = fit_and_save(model, tmp_path, cls.__name__, data, steps=2)
    saved = load_checkpoint(path)["hyper_parameters"]
    assert (saved["views"] if cls is HeatmapStage else saved["lifter"]["views"]) == V
    loaded = load_stage(path, cls)
    assert loaded.views == V
    from egopose_pl.data.batch import normalise_images

    batch = {**data[0], "image": normalise_images(raw)}
    with torch.no_grad():
        assert_same_outputs(model.eval()(batch), loaded(batch))
    results = t.test(loaded, loader(data[:1]), verbose=False)[0]
    if cls is not LiftingStage:
        assert {"test/pck", "test/pck_view0", "test/pck_view1"} <= set(results)
        assert {"pck_view0", "pck_view1"} <= set(loaded.last_test_results)
    if cls is not HeatmapStage:
        assert results["test/mpjpe_mm"] > 0 and loaded.last_test_results["pose"]["samples"] == 3


def test_mono_stereo_lifter_mismatch_names_both(tmp_path):
    _, stereo = fit_and_save(small(LiftingStage), tmp_path, "stereo", [make_stereo_batch(4)])
    _, mono = fit_and_save(small(LiftingStage, views=1), tmp_path, "mono", [make_batch(4, S)])
    for cls in (LiftingStage, EndToEnd):
        with pytest.raises(ValueError, match=r"stereo\.ckpt: architecture differs.*views: checkpoint 2 vs 1"):
            small(cls, views=1, lifter_checkpoint=str(stereo))
        with pytest.raises(ValueError, match=r"mono\.ckpt: architecture differs.*views: checkpoint 1 vs 2"):
            small(cls, lifter_checkpoint=str(mono))
    # the same lifter of the same views does load, from a LiftingStage into an EndToEnd
    e2e = small(EndToEnd, lifter_checkpoint=str(stereo))
    torch.testing.assert_close(e2e.lifter.encoder[0].weight, load_stage(stereo).lifter.encoder[0].weight)
    # Lightning's --ckpt_path resume into a stage of other views: an InputError before any weight is copied
    _, full = fit_and_save(small(LiftingStage), tmp_path, "full", [make_stereo_batch(4)], full=True)
    t = pl.Trainer(accelerator="cpu", max_steps=2, logger=False, enable_checkpointing=False,
                   enable_progress_bar=False, enable_model_summary=False, default_root_dir=tmp_path)
    with pytest.raises(InputError, match=r"full\.ckpt: its lifter reads 2 view\(s\), this LiftingStage's lifter 1"):
        t.fit(small(LiftingStage, views=1), loader([make_batch(4, S)]), ckpt_path=full, weights_only=True)


def test_mono_checkpoint_without_views_loads_as_mono(tmp_path):
    """A checkpoint written before stages recorded `views` (no such key) rebuilds as the same mono stage."""
    batch = make_batch(4, S)
    for cls in (HeatmapStage, LiftingStage, EndToEnd):
        torch.manual_seed(0)
        model = small(cls, views=1)
        _, path = fit_and_save(model, tmp_path, cls.__name__, [batch])
        ckpt = load_checkpoint(path)
        hparams = ckpt["hyper_parameters"]
        (hparams if cls is HeatmapStage else hparams["lifter"]).pop("views")
        old = tmp_path / f"old_{cls.__name__}.ckpt"
        torch.save(ckpt, old)
        loaded = load_stage(old, cls)
        assert loaded.views == 1
        with torch.no_grad():
            assert_same_outputs(model.eval()(batch), loaded(batch))


# -- batches of the other kind ------------------------------------------------------------------------
@pytest.mark.parametrize("cls,key", [(HeatmapStage, "image"), (LiftingStage, "input_heatmaps"), (EndToEnd, "image")])
def test_a_batch_of_the_other_kind_is_a_clear_error(cls, key):
    mono_batch, stereo_batch = make_batch(4, S), make_stereo_batch(4)
    three = make_stereo_batch(4, views=3)
    name = cls.__name__
    shape = {"image": (3, S, S), "input_heatmaps": (15, H, H)}[key]
    with pytest.raises(InputError, match=rf"{name}\(views=2\) batch\['{key}'\]: expected \(B, 2, C, H, W\) "
                                         rf"\(2 views\), got \(4, {', '.join(map(str, shape))}\) \(a mono batch\)"):
        small(cls)(mono_batch)
    with pytest.raises(InputError, match=rf"{name}\(views=1\) batch\['{key}'\]: expected \(B, C, H, W\) \(mono\), "
                                         r"got \(4, 2, .*\) \(a batch of 2 views\)"):
        small(cls, views=1)(stereo_batch)
    with pytest.raises(InputError, match=r"expected \(B, 2, C, H, W\) \(2 views\), got \(4, 3, .*\) \(a batch of 3"):
        small(cls)(three)


def test_stage1_lifter_checks_the_images(tmp_path):
    _, hm = fit_and_save(small(HeatmapStage), tmp_path, "hm", [make_stereo_batch(4)])  # a stereo stage 1
    stage = small(LiftingStage, heatmap_source="stage1", heatmap_checkpoint=str(hm))
    with pytest.raises(InputError, match=r"LiftingStage\(views=2\) batch\['image'\].*\(a mono batch\)"):
        stage(make_batch(4, S))
    mono = small(LiftingStage, views=1, heatmap_source="stage1", heatmap_checkpoint=str(hm)).eval()
    assert mono(make_batch(4, S)).heatmaps.shape == (4, 15, H, H)  # a stereo-trained net serves a mono lifter


# -- export -------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def stereo_e2e(tmp_path_factory):
    torch.manual_seed(0)
    root = tmp_path_factory.mktemp("stereo_export")
    return fit_and_save(small(EndToEnd), root, "e2e", [make_stereo_batch(4)])[1]


def test_stereo_inference_model_matches_the_stage(stereo_e2e):
    model = inference_model(stereo_e2e)
    assert model.views == V and model.lifter.heatmap_decoder is None
    image = example_input(S, 3, views=V)
    assert image.shape == (3, V, 3, S, S)
    with torch.no_grad():
        torch.testing.assert_close(model(image), load_stage(stereo_e2e)({"image": image}).pose3d)
        heatmaps, _ = model.predict(image)
    assert heatmaps.shape == (3, V, 15, H, H)
    with pytest.raises(InputError, match=r"InferenceModel\(views=2\) image: expected \(B, 2, C, H, W\).*"
                                         r"got \(3, 3, 64, 64\) \(a mono batch\)"):
        model(example_input(S, 3))


@pytest.mark.parametrize("fmt", ["pt2", pytest.param("onnx", marks=pytest.mark.slow)])
def test_stereo_export_equals_eager(stereo_e2e, tmp_path, fmt):
    model = inference_model(stereo_e2e)
    path = (export_pt2 if fmt == "pt2" else export_onnx)(model, tmp_path / f"m.{fmt}", S, V)
    for batch in (1, 5):  # dynamic batch dimension
        image = example_input(S, batch, seed=batch, views=V)
        with torch.no_grad():
            ref, got = model(image), run_exported(path, image)
        assert got.shape == (batch, 16, 3)
        assert (got - ref).abs().max().item() < 1e-4


def test_cli_export_stereo_with_check(stereo_e2e, tmp_path, capsys):
    out = tmp_path / "stereo.pt2"
    assert export.main([str(stereo_e2e), "--format", "pt2", "--out", str(out), "--check"]) == 0
    printed = capsys.readouterr()
    report = json.loads(printed.out.strip().splitlines()[-1])
    assert report["views"] == V and report["image_size"] == S and report["max_abs_diff"] < 1e-4
    assert "64 px input, 2 views" in printed.err


def test_stereo_lifter_behind_a_heatmap_checkpoint(tmp_path):
    """`egopose export LIFT --heatmap-checkpoint HM`: a stereo pose-only lifter behind a mono HeatmapStage."""
    _, hm = fit_and_save(small(HeatmapStage, views=1), tmp_path, "hm", [make_batch(4, S)])
    _, lift = fit_and_save(small(LiftingStage), tmp_path, "lift", [make_stereo_batch(4)])
    model = inference_model(lift, heatmap_checkpoint=hm)
    image = example_input(S, 2, views=V)
    with torch.no_grad():
        per_view = torch.stack([load_stage(hm)({"image": image[:, v]}).heatmaps for v in range(V)], 1)
        torch.testing.assert_close(model(image), load_stage(lift)({"input_heatmaps": per_view}).pose3d)


def test_infer_refuses_a_stereo_model(stereo_e2e):
    from egopose_pl.inference.infer import InferError, load_model

    with pytest.raises(InferError, match=r"e2e\.ckpt: a stereo model \(2 views\).*one camera"):
        load_model(str(stereo_e2e), None, None)


def test_stereo_cpu_config_layers_two_views_over_the_mono_one(tmp_path):
    from pathlib import Path

    import yaml

    conf = Path(__file__).resolve().parents[2] / "conf"
    proc = egopose("fit", "--config", str(conf / "lifting_cpu.yaml"), "--config", str(conf / "lifting_stereo_cpu.yaml"),
                   "--config", str(conf / "data" / "synthetic_pose.yaml"), "--shards_root", str(tmp_path),
                   "--print_config", cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    cfg = yaml.safe_load(proc.stdout)
    model = cfg["model"]
    assert model["class_path"] == "egopose_pl.stages.LiftingStage" and model["init_args"]["lifter"]["views"] == 2
    assert model["init_args"]["lifter"]["kind"] == "dual" and model["init_args"]["heatmap_source"] == "pose_only"
    assert [c["class_path"] for c in cfg["trainer"]["callbacks"]] == [
        "egopose_pl.callbacks.HeatmapReconstructionLogger", "egopose_pl.callbacks.PoseFigureLogger"]
