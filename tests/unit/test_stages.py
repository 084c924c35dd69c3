"""The three LightningModules: loss goes down, a real Trainer fits / validates / tests / predicts, checkpoints
round-trip through load_stage (weights_only), resume works, and EndToEnd starts as the two stages."""

import lightning.pytorch as pl
import pytest
import torch
from lightning.pytorch.callbacks import ModelCheckpoint

from egopose_pl.models import HeatmapNetConfig, LifterConfig
from egopose_pl.stages import EndToEnd, HeatmapStage, LiftingStage, OptimConfig, StageOutput, load_stage
from egopose_pl.training.checkpoints import STAGE_KEY, load_checkpoint

from helpers.stage_batches import loader, losses_before_after, make_batch

S = 64  # image px -> 7 x 7 heatmaps
H = 7


def small(cls, lifter="dual", scheduler="none", **kw):
    """A tiny stage: ResNet-18 with 32 head channels, lifter hidden width 64, 64 px input (7x7 heatmaps)."""
    kw["optim"] = OptimConfig(scheduler=scheduler)
    if cls is HeatmapStage:
        return HeatmapStage(image_size=S, heatmap_net=HeatmapNetConfig(18, 32), **kw)
    if cls is LiftingStage:
        return LiftingStage(image_size=S, lifter=LifterConfig(lifter, hidden=64), **kw)
    return EndToEnd(image_size=S, heatmap_net=HeatmapNetConfig(18, 32), lifter=LifterConfig(lifter, hidden=64), **kw)


def trainer(tmp_path, steps=2, **kw):
    kw.setdefault("enable_checkpointing", False)
    return pl.Trainer(accelerator="cpu", devices=1, max_steps=steps, logger=False, enable_progress_bar=False,
                      enable_model_summary=False, num_sanity_val_steps=0, default_root_dir=tmp_path, **kw)


@pytest.mark.parametrize("cls,kw", [(HeatmapStage, {}), (LiftingStage, {}), (LiftingStage, {"lifter": "single"}),
                                    (LiftingStage, {"lifter": "coordinate"}), (EndToEnd, {})])
def test_a_few_steps_lower_the_loss(cls, kw):
    torch.manual_seed(0)
    model = small(cls, **kw).train()
    before, after = losses_before_after(model, make_batch(8, S, n_3d=6))
    assert after < 0.9 * before


def test_forward_contract():
    batch = make_batch(2, S)
    out = small(EndToEnd).eval()(batch)
    assert isinstance(out, StageOutput) and out.batch_size == 2
    assert out.heatmaps.shape == (2, 15, H, H) and out.pose3d.shape == (2, 16, 3)
    assert out.lifter_input is out.heatmaps and out.reconstructed_heatmaps.shape == (2, 15, H, H)
    out = small(LiftingStage, lifter="single").eval()(batch)
    assert out.pose3d.shape == (2, 16, 3) and out.reconstructed_heatmaps is None and out.heatmaps is None
    assert out.lifter_input is batch["input_heatmaps"]
    out = small(HeatmapStage)(batch)
    assert out.heatmaps.shape == (2, 15, H, H) and out.pose3d is None and out.lifter_input is None
    with pytest.raises(KeyError, match="input_heatmaps"):
        small(LiftingStage)({"image": batch["image"]})


def _fit_and_save(model, tmp_path, name, steps=2, full=False):
    """Trainer.fit for `steps` steps (validation after every 2), then save_checkpoint (model weights, loops,
    hyper-parameters; with full=True also optimiser, scheduler and callback states)."""
    data = [make_batch(4, S, n_3d=3, seed=i) for i in range(3)]
    t = trainer(tmp_path, steps, limit_train_batches=2, limit_val_batches=2)
    t.fit(model, loader(data), loader(data[:2]))
    path = tmp_path / f"{name}.ckpt"
    t.save_checkpoint(path, weights_only=not full)
    return t, path, data


@pytest.mark.parametrize("cls", [HeatmapStage, LiftingStage, EndToEnd])
def test_trainer_fit_checkpoint_roundtrip(tmp_path, cls):
    model = small(cls, scheduler="step")
    t, path, data = _fit_and_save(model, tmp_path, cls.__name__)
    metric = "val/pck" if cls is HeatmapStage else "val/mpjpe_mm"
    assert metric in t.callback_metrics and torch.isfinite(t.callback_metrics[metric])
    ckpt = load_checkpoint(path)  # weights_only=True
    assert ckpt[STAGE_KEY] == cls.__name__
    loaded = load_stage(path, cls)
    assert type(loaded) is cls and not loaded.training
    model.eval()
    with torch.no_grad():
        a, b = model(data[0]), loaded(data[0])
    for x, y in zip(a.tensors(), b.tensors()):
        assert (x is None) == (y is None)
        if x is not None:
            torch.testing.assert_close(x, y)
    # test loop: scalars logged with units, breakdown kept for the report callback
    results = t.test(loaded, loader(data[:1]), verbose=False)[0]
    if cls is HeatmapStage:
        assert 0 <= results["test/pck"] <= 1 and set(loaded.last_test_results) == {"pck"}
    else:
        assert results["test/mpjpe_mm"] > 0 and "test/pa_mpjpe_mm" in results
        assert len(loaded.last_test_results["pose"]["per_joint_mm"]) == 16
        assert loaded.last_test_results["pose"]["samples"] == 3
    preds = t.predict(loaded, loader(data[:1]))
    assert preds[0].batch_size == len(data[0]["key"]) and preds[0].reconstructed_heatmaps is None


def test_wrong_or_foreign_checkpoint_is_a_clear_error(tmp_path):
    _, path, _ = _fit_and_save(small(HeatmapStage), tmp_path, "hm", steps=1)
    with pytest.raises(ValueError, match=r"hm\.ckpt.*HeatmapStage.*expected LiftingStage"):
        load_stage(path, LiftingStage)
    foreign = tmp_path / "foreign.ckpt"
    torch.save({"state_dict": {}, "epoch": 0}, foreign)
    with pytest.raises(ValueError, match="foreign.ckpt: not an egopose stage checkpoint"):
        load_stage(foreign)
    with pytest.raises(FileNotFoundError, match="nothere.ckpt"):
        load_stage(tmp_path / "nothere.ckpt")
    pickled = tmp_path / "pickled.ckpt"
    torch.save({"state_dict": {}, "obj": torch.nn.Linear(1, 1)}, pickled)
    with pytest.raises(ValueError, match="pickled.ckpt: cannot read as a weights-only"):
        load_checkpoint(pickled)
    # a diverged run's checkpoint: refused by every reader (test, evaluate, infer, export) with the tensor named
    ckpt = load_checkpoint(path)
    name = next(k for k, v in ckpt["state_dict"].items() if v.is_floating_point() and v.numel() > 1)
    ckpt["state_dict"][name].view(-1)[0] = float("nan")
    torch.save(ckpt, tmp_path / "diverged.ckpt")
    with pytest.raises(ValueError, match=rf"diverged.ckpt: non-finite weights in {name} \(1 of \d+ values"):
        load_stage(tmp_path / "diverged.ckpt")


def test_resume_with_ckpt_path_weights_only(tmp_path):
    """Lightning's own --ckpt_path resume of a full checkpoint (optimiser, scheduler, ModelCheckpoint state)
    with torch.load(weights_only=True)."""
    data = [make_batch(4, S, n_3d=3, seed=i) for i in range(2)]
    best = ModelCheckpoint(dirpath=tmp_path / "ck", monitor="val/mpjpe_mm", mode="min", save_last=True,
                           filename="best", auto_insert_metric_name=False)
    t = trainer(tmp_path, 2, callbacks=[best], enable_checkpointing=True, limit_val_batches=1)
    t.fit(small(LiftingStage, scheduler="step"), loader(data), loader(data[:1]))
    path = tmp_path / "ck" / "last.ckpt"
    ckpt = load_checkpoint(path)
    assert {"optimizer_states", "lr_schedulers", "callbacks"} <= set(ckpt) and ckpt[STAGE_KEY] == "LiftingStage"
    resumed = small(LiftingStage, scheduler="step")
    t = trainer(tmp_path, 4, limit_val_batches=1)
    t.fit(resumed, loader(data), loader(data[:1]), ckpt_path=path, weights_only=True)
    assert t.global_step == 4 and t.current_epoch == 2
    assert resumed.lr_schedulers().last_epoch == 2


def test_lifting_on_frozen_stage1(tmp_path):
    _, hm_path, data = _fit_and_save(small(HeatmapStage), tmp_path, "hm", steps=1)
    model = small(LiftingStage, heatmap_source="stage1", heatmap_checkpoint=str(hm_path))
    frozen_before = {k: v.clone() for k, v in model.heatmap_net.state_dict().items()}
    t, path, _ = _fit_and_save(model, tmp_path, "lift1", steps=2)
    model.train()
    assert model.training and not model.heatmap_net.training
    for k, v in model.heatmap_net.state_dict().items():
        torch.testing.assert_close(v, frozen_before[k])  # weights and BN statistics untouched
    assert all(not p.requires_grad for p in model.heatmap_net.parameters())
    stage1 = load_stage(hm_path, HeatmapStage)
    with torch.no_grad():
        torch.testing.assert_close(model.eval()(data[0]).lifter_input, stage1(data[0]).heatmaps)
    with pytest.raises(ValueError, match="architecture differs"):
        small(LiftingStage, heatmap_source="stage1", heatmap_checkpoint=str(hm_path),
              heatmap_net=HeatmapNetConfig(34, 32))
    hm_path.unlink()  # the saved LiftingStage rebuilds its frozen net without the stage-1 file
    loaded = load_stage(path, LiftingStage)
    assert (loaded.hparams.heatmap_net == {"backbone_depth": 18, "head_channels": 32}
            and loaded.hparams.heatmap_checkpoint is None)
    with torch.no_grad():
        torch.testing.assert_close(loaded(data[0]).heatmaps, model(data[0]).heatmaps)
        torch.testing.assert_close(loaded(data[0]).pose3d, model(data[0]).pose3d)
    with pytest.raises(ValueError, match="needs heatmap_checkpoint"):
        small(LiftingStage, heatmap_source="stage1")


def test_end_to_end_starts_as_the_two_stages(tmp_path):
    _, hm_path, data = _fit_and_save(small(HeatmapStage), tmp_path, "hm")
    _, lift_path, _ = _fit_and_save(small(LiftingStage), tmp_path, "lift")
    e2e = small(EndToEnd, heatmap_checkpoint=str(hm_path), lifter_checkpoint=str(lift_path)).eval()
    stage1, stage2 = load_stage(hm_path, HeatmapStage), load_stage(lift_path, LiftingStage)
    batch = data[1]
    with torch.no_grad():
        out = e2e(batch)
        heatmaps = stage1(batch).heatmaps
        lifted = stage2({"input_heatmaps": heatmaps})
    torch.testing.assert_close(out.heatmaps, heatmaps)
    torch.testing.assert_close(out.pose3d, lifted.pose3d)
    torch.testing.assert_close(out.reconstructed_heatmaps, lifted.reconstructed_heatmaps)
    # fine-tune, save, rebuild without the stage files
    _, e2e_path, _ = _fit_and_save(e2e, tmp_path, "e2e", steps=1)
    hm_path.unlink(), lift_path.unlink()
    rebuilt = load_stage(e2e_path, EndToEnd)
    with torch.no_grad():
        torch.testing.assert_close(rebuilt(batch).pose3d, e2e.eval()(batch).pose3d)
    with pytest.raises(ValueError, match="architecture differs.*single"):
        _, single_path, _ = _fit_and_save(small(LiftingStage, lifter="single"), tmp_path, "single", steps=1)
        small(EndToEnd, lifter_checkpoint=str(single_path))


def test_uint8_loader_images_are_normalised_on_the_device_before_the_steps(tmp_path):
    from egopose_pl.data.batch import normalise_images

    raw = torch.randint(0, 256, (2, 3, S, S), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    as_loaded = {**make_batch(2, image_size=S), "image": raw}
    normalised = {**as_loaded, "image": normalise_images(raw)}
    model = small(HeatmapStage)
    moved = model.on_after_batch_transfer(as_loaded, 0)
    assert moved["image"].dtype == torch.float32 and torch.equal(moved["image"], normalised["image"])
    assert as_loaded["image"].dtype == torch.uint8  # the loader's dict is not modified
    assert model.on_after_batch_transfer(normalised, 0)["image"] is normalised["image"]  # float: as is
    losses = []
    for batch in (as_loaded, normalised):  # a real Trainer applies the hook: same loss either way
        trainer(tmp_path).validate(model, loader([batch]), verbose=False)
        losses.append(model.trainer.callback_metrics["val/loss"].item())
    assert losses[0] == pytest.approx(losses[1], rel=1e-5)


def test_pck_counts_labelled_joints_in_view_only():
    from egopose_pl.data.heatmaps import encode

    model = small(HeatmapStage).eval()
    batch = make_batch(2, S)
    batch["kp2d"][:, 0, :2] = -20.0  # the Neck out of view, still labelled: trains an empty map
    target, batch["joint_weight"] = encode(batch["kp2d"], S, H)
    assert (batch["joint_weight"][:, 0] == 1).all() and (target[:, 0] == 0).all()
    model.update_metrics("val", batch, StageOutput(heatmaps=target))
    result = model.val_pck.compute()
    assert result["pck"] == 1.0 and torch.isnan(result["per_joint"][0])


def test_lifting_stage_starts_from_another_lifter(tmp_path):
    _, lift_path, data = _fit_and_save(small(LiftingStage), tmp_path, "lift", steps=1)
    finetune = small(LiftingStage, lifter_checkpoint=str(lift_path)).eval()
    with torch.no_grad():
        torch.testing.assert_close(finetune(data[0]).pose3d, load_stage(lift_path)(data[0]).pose3d)
    with pytest.raises(ValueError, match="architecture differs.*single"):
        small(LiftingStage, lifter="single", lifter_checkpoint=str(lift_path))


def test_a_new_lifter_is_one_class_and_one_registration(tmp_path, monkeypatch):
    """A lifter registered in models.LIFTERS works in every stage, checkpoint round trip included."""
    from torch import nn

    from egopose_pl.models import LIFTERS

    class MeanPoolLifter(nn.Module):
        def __init__(self, heatmap_size: int, hidden: int):
            super().__init__()
            self.heatmap_decoder = None
            self.net = nn.Sequential(nn.Flatten(), nn.Linear(15 * heatmap_size**2, hidden), nn.ReLU(),
                                     nn.Linear(hidden, 16 * 3))

        def forward(self, heatmaps, reconstruct=True):
            return self.net(heatmaps).view(-1, 16, 3), None

    monkeypatch.setitem(LIFTERS, "mlp", lambda size, c: MeanPoolLifter(size, c.hidden))
    _, path, data = _fit_and_save(small(LiftingStage, lifter="mlp"), tmp_path, "mlp", steps=1)
    loaded = load_stage(path, LiftingStage)
    assert isinstance(loaded.lifter, MeanPoolLifter) and loaded.hparams.lifter["kind"] == "mlp"
    e2e = small(EndToEnd, lifter="mlp", lifter_checkpoint=str(path)).eval()
    with torch.no_grad():
        assert e2e(data[0]).pose3d.shape == (4, 16, 3)
    with pytest.raises(ValueError, match="lifter kind must be one of"):
        small(LiftingStage, lifter="nope")


def test_cosine_schedule_decays_per_step_to_lr_times_gamma(tmp_path):
    """scheduler 'cosine': one step of the schedule per optimiser step, over the trainer's max_steps."""
    data = [make_batch(4, S, n_3d=3, seed=i) for i in range(2)]
    model = small(LiftingStage)
    model.optim = OptimConfig(lr=1e-3, scheduler="cosine", gamma=0.01)
    seen = []

    class Record(pl.Callback):
        def on_train_batch_start(self, trainer, module, batch, batch_idx):
            seen.append(trainer.optimizers[0].param_groups[0]["lr"])

    trainer(tmp_path, 6, callbacks=[Record()], limit_val_batches=0).fit(model, loader(data))
    assert seen[0] == pytest.approx(1e-3) and all(a > b for a, b in zip(seen, seen[1:]))
    assert model.lr_schedulers().get_last_lr()[0] == pytest.approx(1e-5)
    with pytest.raises(ValueError, match="finite number of steps"):
        unbounded = small(LiftingStage)
        unbounded.optim = OptimConfig(scheduler="cosine")
        pl.Trainer(accelerator="cpu", max_epochs=-1, logger=False, enable_progress_bar=False,
                   enable_model_summary=False).fit(unbounded, loader(data))


def test_warmup_rises_linearly_then_holds_or_decays():
    """optim.warmup_steps: (step + 1) / warmup of the rate over the first steps, times the cosine when it is on;
    with the 'step' scheduler (per epoch) or a negative count it is an error."""
    from egopose_pl.stages.base import cosine_factor, lr_factor

    assert [lr_factor(k, 4, None, 0.1) for k in range(6)] == [0.25, 0.5, 0.75, 1.0, 1.0, 1.0]
    assert lr_factor(1, 4, 10, 0.1) == pytest.approx(0.5 * cosine_factor(1, 10, 0.1))
    assert lr_factor(3, 0, None, 0.1) == 1.0
    for bad, message in ((OptimConfig(scheduler="step", warmup_steps=2), "not 'step'"),
                         (OptimConfig(warmup_steps=-1), "warmup_steps must be >= 0")):
        model = small(LiftingStage)
        model.optim = bad
        with pytest.raises(ValueError, match=message):
            model.configure_optimizers()


def test_end_to_end_stage1_rate_and_frozen_batchnorm(tmp_path):
    """heatmap_lr_scale gives the heatmap network its own Adam rate; freeze_batchnorm keeps its BatchNorm
    running statistics through training while its weights still move."""
    data = [make_batch(4, S, n_3d=3, seed=i) for i in range(2)]
    model = small(EndToEnd, heatmap_lr_scale=0.1, freeze_batchnorm=True)
    lifter_group, heatmap_group = model.configure_optimizers().param_groups
    assert lifter_group["lr"] == pytest.approx(1e-3) and heatmap_group["lr"] == pytest.approx(1e-4)
    assert len(lifter_group["params"]) + len(heatmap_group["params"]) == len(list(model.parameters()))
    bn = next(m for m in model.heatmap_net.modules() if isinstance(m, torch.nn.BatchNorm2d))
    stats, weight = bn.running_mean.clone(), bn.weight.detach().clone()
    # a validation after every step: Lightning's mode restore afterwards must keep the layers in eval
    trainer(tmp_path, 2, val_check_interval=1, limit_val_batches=1).fit(model, loader(data), loader(data[:1]))
    assert torch.equal(bn.running_mean, stats) and not torch.equal(bn.weight, weight)
    assert model.train().training and not bn.training
    moving = small(EndToEnd).train()
    bn = next(m for m in moving.heatmap_net.modules() if isinstance(m, torch.nn.BatchNorm2d))
    stats = bn.running_mean.clone()
    moving(make_batch(4, S))
    assert not torch.equal(bn.running_mean, stats)


def test_weight_average_is_what_the_checkpoint_serves(tmp_path):
    """With WarmupEMA (a trainer callback) a checkpoint saved during training holds the
    averaged weights and BatchNorm statistics in state_dict, which load_heatmap_net (EndToEnd, `egopose heatmaps`)
    reads; the raw weights sit under current_model_state, from which a resumed fit continues."""
    from egopose_pl.inference.model import load_heatmap_net
    from egopose_pl.training.callbacks import WarmupEMA
    data = [make_batch(4, S, seed=i) for i in range(3)]
    model = small(HeatmapStage)
    every_2 = ModelCheckpoint(dirpath=tmp_path, filename="step{step}", every_n_train_steps=2, save_top_k=-1)
    t = trainer(tmp_path, 3, enable_checkpointing=True, limit_val_batches=1,
                callbacks=[WarmupEMA(decay=0.5), every_2])
    t.fit(model, loader(data), loader(data[:1]))
    path = next(tmp_path.glob("step*.ckpt"))
    ckpt = torch.load(path, weights_only=True)
    saved = load_heatmap_net(path).net.state_dict()
    for name, value in saved.items():
        torch.testing.assert_close(value, ckpt["state_dict"]["heatmap_net." + name])
    moved = [k for k, v in ckpt["state_dict"].items() if not torch.equal(v, ckpt["current_model_state"][k])]
    assert any(k.endswith("running_mean") for k in moved) and any(k.endswith("weight") for k in moved)


@pytest.mark.parametrize("change, reason", [
    ({"image_size": "256"}, r"hyper-parameter image_size is '256': an integer in \[16, 4096\] expected"),
    ({"image_size": 10 ** 9}, r"hyper-parameter image_size is 1000000000: an integer in \[16, 4096\] expected"),
    ({"lifter": {"kind": "dual", "no_such_field": 1}}, r"hyper-parameter lifter: .*no_such_field"),
    ({"lifter": {"kind": "dual", "latent_dim": 7}}, r"its weights do not fit the LiftingStage its hyper-parameters "
                                                    r"describe: size mismatch for lifter\."),
], ids=["size_a_string", "size_absurd", "unknown_group_field", "weights_of_another_shape"])
def test_a_checkpoint_whose_hyper_parameters_are_wrong_is_refused_naming_file_and_key(change, reason, tmp_path):
    """`evaluate`, `infer`, `export` and the stages' init arguments rebuild a stage from its checkpoint's recorded
    hyper-parameters: a nonsense or disagreeing one is an InputError naming the file before anything large is
    allocated (an image_size of 1e9 would have been built)."""
    from egopose_pl.errors import InputError
    from egopose_pl.stages import load_stage

    from helpers.stored import stored_checkpoint

    path = stored_checkpoint("lifting", tmp_path)
    ckpt = torch.load(path, weights_only=True)
    ckpt["hyper_parameters"].update(change)
    torch.save(ckpt, path)
    with pytest.raises(InputError, match=rf"{path}: .*{reason}"):
        load_stage(path)


def test_compiled_networks_compute_what_the_eager_ones_do_and_keep_their_checkpoint(tmp_path):
    """CompileNetworks (torch.compile of the lifter, in place; the tracing backend, which generates no code, keeps the
    test quick) trains through the Trainer, keeps the state_dict keys, so its checkpoint loads as any other, and the
    compiled lifter computes what the eager one with the same weights does; a mode or backend torch.compile does not
    know is refused."""
    from egopose_pl.errors import InputError
    from egopose_pl.training.callbacks import CompileNetworks

    data = [make_batch(8, S, seed=i) for i in range(3)]
    for b in data:
        del b["image"]  # pose-only, as the datamodule's lifting batches
    torch.manual_seed(0)
    model, compile_networks = small(LiftingStage), CompileNetworks(backend="aot_eager")
    start = {k: v.clone() for k, v in model.state_dict().items()}
    t = trainer(tmp_path, 3, callbacks=[compile_networks])
    t.fit(model, loader(data))
    assert compile_networks.compiled == ["lifter"] and model.state_dict().keys() == start.keys()
    assert any(not torch.equal(v, start[k]) for k, v in model.state_dict().items())  # it trained
    t.save_checkpoint(tmp_path / "compiled.ckpt", weights_only=True)
    eager = load_stage(tmp_path / "compiled.ckpt").eval()
    model.eval()
    with torch.no_grad():
        torch.testing.assert_close(model(data[0]).pose3d, eager(data[0]).pose3d)
    with pytest.raises(InputError, match="CompileNetworks mode 'fast': one of default, reduce-overhead"):
        CompileNetworks("fast")
    with pytest.raises(InputError, match="CompileNetworks backend 'nosuch': one of .*inductor"):
        CompileNetworks(backend="nosuch")
