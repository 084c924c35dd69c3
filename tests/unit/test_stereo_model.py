"""The stereo model (issue 21): the stages on batches of V = 2 views (one HeatmapNet on every view, the lifter
on both views' maps stacked), checkpoints recording the views, mono / stereo mismatches as clear errors, and
the V-image export equal to eager."""

import json

import lightning.pytorch as pl
import pytest
import torch

from egopose_pl import export
from egopose_pl.checkpoints import load_checkpoint
from egopose_pl.data.heatmaps import encode, heatmap_size_for
from egopose_pl.errors import InputError
from egopose_pl.export import example_input, export_onnx, export_pt2, run_exported
from egopose_pl.models import HeatmapNet, HeatmapNetConfig, LifterConfig
from egopose_pl.networks import inference_model
from egopose_pl.skeleton import HEATMAP_TO_POSE, NUM_JOINTS
from egopose_pl.stages import EndToEnd, HeatmapStage, LiftingStage, OptimConfig, StageOutput, load_stage

from helpers.stage_batches import loader, losses_before_after, make_batch

S = 64  # image px -> 7 x 7 heatmaps
H = 7
V = 2
BASELINE_M = 0.12  # the two cameras' spacing along the device x axis


def make_stereo_batch(batch_size: int = 4, image_size: int = S, views: int = V, n_3d: int | None = None,
                      seed: int = 0) -> dict:
    """A batch of the stereo contract: one device-frame pose per sample seen by `views` pinhole cameras spaced
    BASELINE_M apart along x (extrinsics camera -> device: a translation), each view's 2D its projection,
    Gaussian target heatmaps per view, noisy input_heatmaps, random normalised images (B, V, 3, S, S)."""
    g = torch.Generator().manual_seed(seed)
    b, h = batch_size, heatmap_size_for(image_size)
    n_3d = b if n_3d is None else n_3d
    pose = torch.randn(b, NUM_JOINTS, 3, generator=g) * 0.3
    pose[:, 0] = 0.0
    pose[:, :, 2] += 1.0  # device frame, the Neck 1 m ahead
    extrinsics = torch.eye(4).repeat(b, views, 1, 1)
    extrinsics[..., 0, 3] = BASELINE_M * (torch.arange(views) - (views - 1) / 2)
    in_camera = pose[:, None] - extrinsics[:, :, None, :3, 3]  # (B, V, J, 3), rotation identity
    joints = in_camera[:, :, HEATMAP_TO_POSE]
    xy = (joints[..., :2] / joints[..., 2:]).clamp(-0.9, 0.9)
    kp2d = torch.cat([(xy + 1) / 2 * (image_size - 1), torch.full((b, views, 15, 1), 2.0)], -1)
    heatmaps, weight = encode(kp2d, image_size, h)
    has_3d = torch.arange(b) < n_3d
    pose = pose - pose[:, :1]
    return {
        "image": torch.randn(b, views, 3, image_size, image_size, generator=g),
        "heatmaps": heatmaps,
        "input_heatmaps": (heatmaps + 0.05 * torch.randn(heatmaps.shape, generator=g)).clamp_min(0),
        "joint_weight": weight,
        "kp2d": kp2d,
        "camera_model": torch.full((b, views), 2, dtype=torch.long),
        "camera": torch.zeros(b, views, 9),
        "extrinsics": extrinsics,
        "pose3d": pose * has_3d[:, None, None],
        "pose3d_mask": has_3d[:, None].float().expand(b, NUM_JOINTS).clone(),
        "root3d": torch.tensor([0.0, 0.0, 1.0]).repeat(b, 1),
        "has_3d": has_3d,
        "action": torch.arange(b) % 9,
        "source": torch.zeros(b, dtype=torch.long),
        "key": [f"st{seed}_{i}" for i in range(b)],
        "views": ["left", "right"][:views] if views <= 2 else [f"view{v}" for v in range(views)],
    }


def small(cls, lifter="dual", views=V, **kw):
    """A tiny stage of `views` views: ResNet-18 with 32 head channels, lifter hidden width 64, 64 px input."""
    kw.setdefault("optim", OptimConfig())
    if cls is HeatmapStage:
        return HeatmapStage(image_size=S, heatmap_net=HeatmapNetConfig(18, 32), views=views, **kw)
    config = LifterConfig(lifter, hidden=64, views=views)
    if cls is LiftingStage:
        return LiftingStage(image_size=S, lifter=config, **kw)
    return EndToEnd(image_size=S, heatmap_net=HeatmapNetConfig(18, 32), lifter=config, **kw)


def fit_and_save(model, tmp_path, name, batches, steps=1, full=False):
    """Trainer.fit on `batches` for `steps` steps, then save_checkpoint (weights only unless `full`)."""
    t = pl.Trainer(accelerator="cpu", max_steps=steps, logger=False, enable_checkpointing=False,
                   enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0,
                   default_root_dir=tmp_path)
    t.fit(model, loader(batches))
    path = tmp_path / f"{name}.ckpt"
    t.save_checkpoint(path, weights_only=not full)
    return t, path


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
    from egopose_pl.infer import InferError, load_model

    with pytest.raises(InferError, match=r"e2e\.ckpt: a stereo model \(2 views\).*one camera"):
        load_model(str(stereo_e2e), None, None)


def test_stereo_cpu_config_layers_two_views_over_the_mono_one(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    import yaml

    conf = Path(__file__).resolve().parents[2] / "conf"
    cmd = [sys.executable, "-m", "egopose_pl", "fit", "--config", str(conf / "lifting_cpu.yaml"), "--config",
           str(conf / "lifting_stereo_cpu.yaml"), "--config", str(conf / "data" / "synthetic_pose.yaml"),
           "--shards_root", str(tmp_path), "--print_config"]
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    cfg = yaml.safe_load(proc.stdout)
    model = cfg["model"]
    assert model["class_path"] == "egopose_pl.stages.LiftingStage" and model["init_args"]["lifter"]["views"] == 2
    assert model["init_args"]["lifter"]["kind"] == "dual" and model["init_args"]["heatmap_source"] == "pose_only"
    assert [c["class_path"] for c in cfg["trainer"]["callbacks"]] == [
        "egopose_pl.callbacks.HeatmapReconstructionLogger", "egopose_pl.callbacks.PoseFigureLogger"]
