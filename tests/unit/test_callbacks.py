"""Callbacks driven by a real (tiny) Trainer run on a tiny LightningModule that follows the stage
forward contract; with the real stages too when they exist."""

import json

import cv2
import lightning.pytorch as pl
import numpy as np
import pytest
import torch
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger
from torch import nn
from torch.utils.data import DataLoader, Dataset

from egopose_pl.data.heatmaps import HeatmapCodec, encode
from egopose_pl.evaluation import viz
from egopose_pl.evaluation.callbacks import HeatmapReconstructionLogger, PoseFigureLogger, ResultsReport
from egopose_pl.evaluation.metrics import PoseMetrics, to_python
from egopose_pl.inference.writer import PosePredictionWriter
from egopose_pl.skeleton import JOINTS
from egopose_pl.stages import StageOutput

S, H, K, J = 64, 7, 15, 16  # tiny input 64 px -> 7x7 heatmaps


class TinyData(Dataset):
    def __init__(self, n=6):
        self.n = n

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        g = np.random.default_rng(i)
        kp = np.concatenate([g.uniform(5, S - 5, (K, 2)), np.full((K, 1), 2.0)], 1).astype(np.float32)
        hm, weight = encode(kp, S, H, 1.0)
        pose = g.normal(0, 0.3, (J, 3)).astype(np.float32)
        pose[0] = 0
        return {"image": torch.randn(3, S, S), "heatmaps": torch.from_numpy(hm),
                "joint_weight": torch.from_numpy(weight), "kp2d": torch.from_numpy(kp),
                "pose3d": torch.from_numpy(pose), "pose3d_mask": torch.ones(J),
                "has_3d": torch.tensor(i % 2 == 0), "action": torch.tensor(i % 3 - 1)}


class TinyStage(pl.LightningModule):
    """image -> heatmaps -> (pose3d, reconstructed heatmaps): the stages' forward contract in miniature."""

    def __init__(self):
        super().__init__()
        self.backbone = nn.Sequential(nn.Conv2d(3, K, 3, padding=1), nn.BatchNorm2d(K), nn.AdaptiveAvgPool2d(H))
        self.encoder = nn.Linear(K * H * H, 8)
        self.pose = nn.Linear(8, J * 3)
        self.recon = nn.Linear(8, K * H * H)
        self.test_metrics = PoseMetrics(pa=True)
        self.last_test_results = {}

    codec = HeatmapCodec(S)

    def forward(self, batch):
        hm = self.backbone(batch["image"])
        z = self.encoder(hm.flatten(1))
        return StageOutput(heatmaps=hm, lifter_input=hm, pose3d=self.pose(z).view(-1, J, 3),
                           reconstructed_heatmaps=self.recon(z).view(-1, K, H, H))

    def _loss(self, batch):
        out = self(batch)
        return (nn.functional.mse_loss(out.heatmaps, batch["heatmaps"])
                + nn.functional.mse_loss(out.pose3d, batch["pose3d"])), out

    def training_step(self, batch, batch_idx):
        return self._loss(batch)[0]

    def validation_step(self, batch, batch_idx):
        self.log("val/loss", self._loss(batch)[0])

    def test_step(self, batch, batch_idx):
        out = self(batch)
        self.test_metrics.update(out.pose3d, batch["pose3d"], batch["pose3d_mask"], batch["action"])

    def on_test_epoch_end(self):
        self.last_test_results = to_python(self.test_metrics.compute())
        self.test_metrics.reset()

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.01)


def _trainer(tmp_path, logger, callbacks):
    return pl.Trainer(max_steps=2, limit_val_batches=1, val_check_interval=2, logger=logger, callbacks=callbacks,
                      enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                      default_root_dir=tmp_path, accelerator="cpu", devices=1, num_sanity_val_steps=0)


def _loader():
    return DataLoader(TinyData(), batch_size=3)


def _read(path):
    img = cv2.imread(str(path))
    assert img is not None, path
    return img


def test_figure_loggers_write_pngs_and_tensorboard(tmp_path):
    torch.manual_seed(0)
    hm_cb, pose_cb = HeatmapReconstructionLogger(every_n_steps=1, num_samples=2), PoseFigureLogger(every_n_steps=2)
    logger = TensorBoardLogger(tmp_path, name="tb")
    model = TinyStage()
    before = model.backbone[1].running_mean.clone()
    trainer = _trainer(tmp_path, logger, [hm_cb, pose_cb])
    trainer.fit(model, _loader(), _loader())
    names = sorted(p.relative_to(trainer.log_dir).as_posix() for p in hm_cb.written + pose_cb.written)
    assert names == sorted(
        [f"figures/heatmaps/train_{i}_step{s:07d}.png" for i in (0, 1) for s in (1, 2)]
        + [f"figures/heatmaps/val_{i}_step0000002.png" for i in (0, 1)]
        + ["figures/pose3d/train_0_step0000002.png", "figures/pose3d/val_0_step0000002.png",
           "figures/pose3d/val_1_step0000002.png", "figures/pose3d/train_1_step0000002.png"])
    hm_img = _read(hm_cb.written[0])
    # image panel (144 high) + 3 grids of 5x3 cells of 48 px, padded by 2
    assert hm_img.shape == (144, 144 + 3 * (2 + 240), 3)
    assert hm_img.std() > 10  # not blank
    assert _read(pose_cb.written[0]).shape == (192, 3 * 192, 3)
    events = list((tmp_path / "tb").rglob("events.out.tfevents.*"))
    assert events and max(e.stat().st_size for e in events) > 10_000  # images went to TensorBoard
    # the figure forward runs in eval mode: BatchNorm statistics move only through the training steps
    assert not torch.equal(before, model.backbone[1].running_mean)
    assert model.training


def test_figures_reach_mlflow_wandb_and_comet_loggers(tmp_path, monkeypatch):
    """The same figures as PNG files under the first logger's folder and as images in the real MLflow (a file
    store's run artifacts), W&B (an offline run's media) and Comet (an offline experiment's archive) loggers
    beside it."""
    import zipfile

    from lightning.pytorch.loggers import CometLogger, MLFlowLogger, WandbLogger

    monkeypatch.setenv("MLFLOW_ALLOW_FILE_STORE", "true")  # mlflow 3 wants a database unless told
    monkeypatch.setenv("WANDB_SILENT", "true")
    monkeypatch.setenv("COMET_START_ONLINE", "false")  # CometLogger(online=False) would disable the experiment
    torch.manual_seed(0)
    hm_cb = HeatmapReconstructionLogger(every_n_steps=1, num_samples=2)
    mlflow = MLFlowLogger(experiment_name="figures", tracking_uri=(tmp_path / "mlruns").as_uri())
    wandb = WandbLogger(save_dir=tmp_path, offline=True, project="figures")
    comet = CometLogger(project="figures", offline_directory=str(tmp_path / "comet"))
    trainer = _trainer(tmp_path, [CSVLogger(tmp_path, name="csv"), mlflow, wandb, comet], [hm_cb])
    trainer.fit(TinyStage(), _loader(), _loader())
    wandb.experiment.finish()
    comet.experiment.end()
    figures = tmp_path / "csv" / "version_0" / "figures"
    local = sorted(p.relative_to(figures).as_posix() for p in hm_cb.written)
    assert len(local) == 6 and all(p.is_file() for p in hm_cb.written)
    artifacts = next((tmp_path / "mlruns").glob(f"*/{mlflow.run_id}/artifacts/figures"))
    assert sorted(p.relative_to(artifacts).as_posix() for p in artifacts.rglob("*.png")) == local
    np.testing.assert_array_equal(_read(artifacts / local[0]), _read(hm_cb.written[0]))  # the same pixels
    media = sorted(tmp_path.glob("wandb/offline-run-*/files/media/images/heatmaps/*.png"))
    assert len(media) == 6 and {p.name.split("_")[0] for p in media} == {"train", "val"}
    with zipfile.ZipFile(next((tmp_path / "comet").glob("*.zip"))) as archive:
        uploads = [m["payload"] for m in map(json.loads, archive.read("messages.json").splitlines())
                   if m.get("type") == "file_upload" and m["payload"]["upload_type"] == "visualization"]
        names = {u["additional_params"]["figName"]: u["file_path"] for u in uploads}
        assert sorted(names) == local
        first = cv2.imdecode(np.frombuffer(archive.read(names[local[0]]), np.uint8), cv2.IMREAD_COLOR)
        np.testing.assert_array_equal(first, cv2.imread(str(hm_cb.written[0])))


def test_results_report_after_test_with_csv_logger(tmp_path):
    torch.manual_seed(0)
    report = ResultsReport()
    trainer = _trainer(tmp_path, CSVLogger(tmp_path, name="csv"), [report])
    model = TinyStage()
    trainer.test(model, _loader())
    data = json.loads((report.paths["json"]).read_text())
    assert report.paths["json"].parent == tmp_path / "csv" / "version_0"
    assert data["samples"] == 6 and data["title"] == "TinyStage"
    assert data["mpjpe_mm"] == pytest.approx(model.last_test_results["mpjpe_mm"])
    assert "pa_mpjpe_mm" in data and set(data["per_joint"]) == set(JOINTS)
    assert (tmp_path / "csv" / "version_0" / "results.md").read_text().startswith("# TinyStage")


def test_results_report_warns_without_results(tmp_path):
    class NoResults(TinyStage):
        def on_test_epoch_end(self):
            self.test_metrics.reset()

    report = ResultsReport(out_dir=str(tmp_path / "r"))
    with pytest.warns(UserWarning, match="no results files"):
        _trainer(tmp_path, False, [report]).test(NoResults(), _loader())
    assert not (tmp_path / "r").exists()


def test_viz_primitives():
    img = viz.to_uint8_image(torch.zeros(3, 8, 8))
    assert img.dtype == np.uint8 and img.shape == (8, 8, 3) and abs(int(img[0, 0, 0]) - 124) <= 1  # mean red
    loader_image = torch.arange(3 * 4 * 5, dtype=torch.uint8).reshape(3, 4, 5)  # as the loaders deliver it
    np.testing.assert_array_equal(viz.to_uint8_image(loader_image), loader_image.permute(1, 2, 0).numpy())
    kp = np.array([[2, 2, 2], [6, 6, 0]] + [[np.nan, np.nan, 2]] * 13, np.float64)
    drawn = viz.draw_skeleton_2d(np.zeros((8, 8, 3), np.uint8), kp, (255, 0, 0), thickness=1)
    assert drawn[2, 2, 0] == 255 and drawn[6, 6].sum() == 0  # invisible joint skipped
    grid = viz.heatmap_grid(np.zeros((15, 5, 5)), cols=5, cell=10, names=None)
    assert grid.shape == (30, 50, 3)
    with pytest.raises(ValueError, match="at least one pose"):
        viz.pose3d_image([None])


@pytest.mark.parametrize("stage", [pytest.param("EndToEnd", marks=pytest.mark.slow), "LiftingStage"])
def test_callbacks_with_real_stages(tmp_path, stage):
    from egopose_pl.models import HeatmapNetConfig, LifterConfig
    from egopose_pl.stages import EndToEnd, LiftingStage

    from helpers.stage_batches import loader, make_batch

    torch.manual_seed(0)
    lifter = LifterConfig(hidden=32)
    model = (EndToEnd(image_size=S, heatmap_net=HeatmapNetConfig(18, 16), lifter=lifter) if stage == "EndToEnd"
             else LiftingStage(image_size=S, lifter=lifter))
    hm_cb, pose_cb, report = (HeatmapReconstructionLogger(every_n_steps=2, num_samples=1), PoseFigureLogger(0, 1),
                              ResultsReport())
    trainer = _trainer(tmp_path, CSVLogger(tmp_path, name="csv"), [hm_cb, pose_cb, report])
    batches = [make_batch(2, image_size=S, seed=i) for i in range(2)]
    if stage == "LiftingStage":  # pose-only batches, as the datamodule makes them
        for b in batches:
            del b["image"]
    trainer.fit(model, loader(batches), loader(batches[:1]))
    assert [p.name for p in hm_cb.written] == ["train_0_step0000002.png", "val_0_step0000002.png"]
    assert [p.name for p in pose_cb.written] == ["val_0_step0000002.png"]  # every_n_steps=0: validation only
    width = _read(hm_cb.written[0]).shape[1]
    # EndToEnd: image + GT / stage-1 / reconstructed grids; LiftingStage: no image panel
    assert width == (144 + 3 * (2 + 240) if stage == "EndToEnd" else 3 * 240 + 2 * 2)
    trainer.test(model, loader(batches))
    data = json.loads(report.paths["json"].read_text())
    assert data["samples"] == 4 and data["title"] == stage and data["mpjpe_mm"] > 0
    assert ("pck" in data) == (stage == "EndToEnd")
    # `egopose predict`: the writer stores what predict_step returned
    writer = PosePredictionWriter()
    trainer = _trainer(tmp_path, CSVLogger(tmp_path, name="pred"), [writer])
    returned = trainer.predict(model, loader(batches))
    saved = np.load(writer.path, allow_pickle=False)
    assert writer.path == tmp_path / "pred" / "version_0" / "predictions.npz"
    assert list(saved["keys"]) == [k for b in batches for k in b["key"]]
    np.testing.assert_allclose(saved["pose3d"], torch.cat([r.pose3d for r in returned]).numpy())
    assert saved["kp2d"].shape == (4, 15, 3)


def test_warmup_ema_step_follows_the_warmed_up_decay():
    """Averaging a constant sequence 0, 1, 1, ...: after the first copy each update moves the average by
    (1 - d_n) towards 1 with d_n = min(decay, (1 + n) / (10 + n)), so 1 - average is the product of the d_n."""
    from egopose_pl.training.callbacks import warmup_ema_step
    average, remaining = torch.zeros(3), 1.0
    for n in range(1, 400):
        average = warmup_ema_step(average, torch.ones(3), torch.tensor(n), decay=0.99)
        remaining *= min(0.99, (1 + n) / (10 + n))
        torch.testing.assert_close(1 - average, torch.full((3,), remaining))
    assert remaining < 1e-3  # the initial value has faded after 400 steps
    buffer = warmup_ema_step(torch.tensor([10]), torch.tensor([20]), torch.tensor(1), decay=0.99)
    assert buffer.item() == pytest.approx(10 + 10 * 9 / 11)  # integer buffers (num_batches_tracked) average too


def test_heatmap_figure_of_a_stereo_batch_stacks_one_named_row_per_view():
    """A stereo batch (data/batch.py: a view axis) gives one figure per sample, the views' rows stacked, each row
    the mono figure of that view's slices."""
    from egopose_pl.data.batch import PER_VIEW_FIELDS
    from egopose_pl.evaluation.callbacks import _first

    from helpers.stereo import make_stereo_batch

    batch = _first(make_stereo_batch(3), 2)
    assert batch["views"] == ["left", "right"]
    h = batch["heatmaps"].shape[-1]
    g = torch.Generator().manual_seed(0)
    out = StageOutput(heatmaps=torch.rand(2, 2, 15, h, h, generator=g), pose3d=torch.zeros(2, 16, 3),
                      reconstructed_heatmaps=torch.rand(2, 2, 15, h, h, generator=g))
    cb, codec = HeatmapReconstructionLogger(cell=16), HeatmapCodec(batch["image"].shape[-1])
    images = cb.figure(batch, out, codec)
    assert len(images) == 2
    right = cb.figure({k: (t[:, 1] if k in PER_VIEW_FIELDS else t) for k, t in batch.items() if k != "views"},
                      StageOutput(heatmaps=out.heatmaps[:, 1], pose3d=out.pose3d,
                                  reconstructed_heatmaps=out.reconstructed_heatmaps[:, 1]), codec)
    rows = right[0].shape[0]
    for stacked, mono in zip(images, right):
        assert stacked.shape == (2 * rows + 2, mono.shape[1], 3)
        np.testing.assert_array_equal(stacked[rows + 2 + 20:], mono[20:])  # below the view's label
        assert not np.array_equal(stacked[20:rows], mono[20:])  # the left view's row is another
