"""EgoPoseDataModule: YAML construction, mixing, seeding, exact eval splits, bad samples, batch contract."""

from __future__ import annotations

import io
import multiprocessing
import tarfile
from collections import Counter

import numpy as np
import pytest
import torch

from egopose_pl.camera import camera_from_dict, pixel_density
from egopose_pl.data.batch import CAMERA_MODEL_IDS
from egopose_pl.data.corruption import CorruptionConfig, corrupt_heatmaps
from egopose_pl.data.datamodule import EgoPoseDataModule, SourceConfig
from egopose_pl.data.heatmaps import HeatmapCodec
from egopose_pl.data.sample import Sample, SampleError, encode
from egopose_pl.data.streams import dist_info
from egopose_pl.errors import InputError
from egopose_pl.skeleton import HEATMAP_JOINTS, HEATMAP_TO_POSE, JOINTS, ROOT_IDX

SMALL = dict(batch_size=4, num_workers=0, image_size=64, batches_per_epoch=3, shuffle_buffer=4)


def keys_of(loader):
    return [k for batch in loader for k in batch["key"]]


def test_builds_from_yaml_with_jsonargparse(tmp_path):
    from jsonargparse import ArgumentParser

    parser = ArgumentParser()
    parser.add_class_arguments(EgoPoseDataModule, "data")
    cfg = parser.parse_string(f"""
data:
  train_sources:
    - {{name: ego, shards: ["{tmp_path}/ego-{{000000..000003}}.tar"], weight: 0.7}}
    - {{name: coco, shards: ["{tmp_path}/coco"], weight: 0.3, augmentation: topdown, use_3d: false}}
  val_sources: [{{name: ego, shards: ["{tmp_path}/val/*.tar"]}}]
  batch_size: 8
  pose_only: true
  augment: {{fisheye: {{rotate_prob: 0.9, zoom_range: [0.95, 1.05]}}, photometric: {{noise_prob: 0.0}}}}
  corruption: {{miss_prob: 0.1}}
""")
    dm = parser.instantiate(cfg).data
    assert isinstance(dm, EgoPoseDataModule)
    assert [s.name for s in dm.train_sources] == ["ego", "coco"] and dm.train_sources[1].use_3d is False
    assert dm.train_sources[1].augmentation == "topdown" and dm.train_sources[0].weight == 0.7
    assert dm.augment.fisheye.rotate_prob == 0.9 and tuple(dm.augment.fisheye.zoom_range) == (0.95, 1.05)
    assert dm.augment.photometric.noise_prob == 0.0 and dm.corruption.miss_prob == 0.1
    assert dm.source_names == ["ego", "coco"] and dm.batch_size == 8 and dm.pose_only


def test_a_source_augmentation_must_name_a_profile():
    with pytest.raises(ValueError,
                       match=r"source 'ego': augmentation 'flip' is none of \['fisheye', 'topdown', 'none'\]"):
        SourceConfig("ego", ["unused"], augmentation="flip")


def test_train_batches_follow_the_batch_contract(make_fisheye_shards):
    paths, keys = make_fisheye_shards("ego", n_shards=2, per_shard=6, size=96)
    dm = EgoPoseDataModule(train_sources=[SourceConfig("ego", paths)], **SMALL)
    loader = dm.train_dataloader()
    batches = list(loader)
    assert len(loader) == 3 and len(batches) == 3  # fixed batches per epoch
    b = batches[0]
    assert b["image"].shape == (4, 3, 64, 64) and b["image"].dtype == torch.uint8  # normalised on the device
    assert b["image"].is_contiguous(memory_format=torch.channels_last)
    assert b["image"].float().std() > 5  # real image content, not a constant
    assert dm.heatmap_size == 7 and dm.codec == HeatmapCodec(64)  # derived from image_size
    assert b["heatmaps"].shape == (4, 15, 7, 7) and b["joint_weight"].shape == (4, 15)
    assert b["kp2d"].shape == (4, 15, 3) and b["pose3d"].shape == (4, 16, 3)
    assert (b["pose3d"][:, ROOT_IDX] == 0).all() and b["has_3d"].all() and (b["pose3d_mask"] == 1).all()
    assert b["camera_model"].tolist() == [CAMERA_MODEL_IDS["equidistant"]] * 4
    assert b["action"].tolist() == [3] * 4 and b["source"].tolist() == [0] * 4
    assert set(b["key"]) <= set(keys)
    # a stored 96 px image resized to 64: the camera vector is the model-input camera and the 3D
    # projects onto kp2d through it (fisheye augmentation on)
    for i in range(4):
        fx, fy, cx, cy = b["camera"][i, :4].tolist()
        cam = camera_from_dict({"model": "equidistant", "params": {"fx": fx, "fy": fy, "cx": cx, "cy": cy},
                                "width": 64, "height": 64})
        pose = (b["pose3d"][i] + b["root3d"][i]).double().numpy()
        uv = cam.project(pose[HEATMAP_TO_POSE])
        assert np.abs(uv - b["kp2d"][i, :, :2].numpy()).max() < 0.5
    assert dm.state_dict() == {"batches_drawn": 3, "pass_start": 0}


def test_training_seeds_per_rank_and_epoch_repeat_and_resume(make_fisheye_shards):
    paths, _ = make_fisheye_shards("ego", n_shards=3, per_shard=8, size=48)
    kw = dict(SMALL, image_size=48, pose_only=True)

    def run(passes=2, state=None):
        dm = EgoPoseDataModule(train_sources=[SourceConfig("ego", paths)], seed=7, **kw)
        if state:
            dm.load_state_dict(state)
        loader = dm.train_dataloader()
        out = [keys_of(loader) for _ in range(passes)]
        return dm, out

    dm, (epoch0, epoch1) = run()
    _, (again0, again1) = run()
    assert epoch0 == again0 and epoch1 == again1  # reruns repeat
    assert epoch0 != epoch1  # epochs differ
    dm, (resumed,) = run(passes=1, state={"batches_drawn": 3})  # a checkpoint of an older version: no pass_start
    assert resumed == epoch1  # a resumed run continues the stream where the checkpoint left it
    assert dm.state_dict() == {"batches_drawn": 6, "pass_start": 3}


@pytest.mark.parametrize("workers, persistent", [(0, False), (2, True), (3, False)])
def test_a_run_resumed_inside_a_pass_finishes_it_with_the_uninterrupted_batches(make_fisheye_shards, workers,
                                                                                persistent):
    """A checkpoint after 4 of an epoch's 5 batches (or 2, or 1): the resumed loader's first pass gives the
    uninterrupted pass's remaining batches, in order, whichever worker made each (batch j of a pass comes from
    worker j % workers), and its next pass the uninterrupted run's next epoch."""
    paths, _ = make_fisheye_shards("ego", n_shards=4, per_shard=8, size=48)
    kw = dict(SMALL, image_size=48, pose_only=True, batches_per_epoch=5, num_workers=workers,
              persistent_workers=persistent)

    def batches(state=None, passes=2):
        dm = EgoPoseDataModule(train_sources=[SourceConfig("ego", paths)], seed=7, **kw)
        if state:
            dm.load_state_dict(state)
        loader = dm.train_dataloader()
        return [[batch["key"] for batch in loader] for _ in range(passes)], dm

    (epoch0, epoch1), _ = batches()
    for done in (1, 2, 4):
        (rest, after), dm = batches({"batches_drawn": 5 + done, "pass_start": 5})
        assert rest == epoch1[done:] and len(after) == 5 and after != epoch1
        assert dm.state_dict() == {"batches_drawn": 15, "pass_start": 10}
    (again,), _ = batches({"batches_drawn": 10, "pass_start": 5}, passes=1)  # a pass's end: the next one
    assert again == after


@pytest.mark.parametrize("state, key", [({"batches_drawn": -1}, "'batches_drawn'"),
                                        ({"batches_drawn": 3, "pass_start": 2.5}, "'pass_start'"),
                                        ({"batches_drawn": "7"}, "'batches_drawn'"),
                                        ({"batches_drawn": 3, "pass_start": 5}, "pass_start 5 after batches_drawn 3")])
def test_a_damaged_stream_position_in_a_checkpoint_is_an_error_naming_the_key(state, key):
    dm = EgoPoseDataModule(train_sources=[SourceConfig("ego", ["unused-*.tar"])], **SMALL)
    with pytest.raises(InputError, match=key):
        dm.load_state_dict(state)
    assert dm.state_dict() == {"batches_drawn": 0, "pass_start": 0}  # nothing half-restored


def test_persistent_workers_live_across_passes_and_draw_the_same_batches(make_fisheye_shards):
    """With persistent workers (the default) the training loader's two workers are started once and serve both
    passes, each pass seeded by the batches drawn before it as with workers forked for every pass: the same
    batches, a resume included."""
    paths, _ = make_fisheye_shards("ego", n_shards=4, per_shard=8, size=48)

    def run(persistent, state=None, passes=2):
        dm = EgoPoseDataModule(train_sources=[SourceConfig("ego", paths)], seed=7, persistent_workers=persistent,
                               **dict(SMALL, image_size=48, pose_only=True, num_workers=2))
        if state:
            dm.load_state_dict(state)
        loader, out, workers = dm.train_dataloader(), [], []
        for _ in range(passes):
            out.append(keys_of(loader))
            workers.append({p.pid for p in multiprocessing.active_children()})
        return out, workers

    (kept0, kept1), (after0, after1) = run(True)
    (forked0, forked1), (gone0, gone1) = run(False)
    assert (kept0, kept1) == (forked0, forked1) and kept0 != kept1
    assert len(after0) >= 2 and after0 == after1  # the same worker processes after each pass
    assert not gone0 - after0 and not gone1 - after0  # non-persistent: each pass's workers ended with it
    assert run(True, {"batches_drawn": 3, "pass_start": 0}, passes=1)[0] == [kept1]


def test_open_shards_interleave_so_batches_mix_shards(make_fisheye_shards):
    """Each shard stands for one subject (the synthetic recipe) or one sequence: with one shard read at a time a
    batch holds one or two of them; with all six open, the iid expectation (8 of 48 frames drawn from 6
    shards of 8: 4.6 distinct shards)."""
    paths, keys = make_fisheye_shards("ego", n_shards=6, per_shard=8, size=48)
    shard_of = {k: i // 8 for i, k in enumerate(keys)}

    def distinct(open_shards):
        dm = EgoPoseDataModule(train_sources=[SourceConfig("ego", paths)], seed=3, open_shards=open_shards,
                               **dict(SMALL, image_size=48, pose_only=True, batch_size=8, batches_per_epoch=12,
                                      shuffle_buffer=1))
        return np.mean([len({shard_of[k] for k in batch["key"]}) for batch in dm.train_dataloader()])

    one, six = distinct(1), distinct(6)
    assert one <= 2.0 and six >= 0.8 * 4.6, (one, six)
    with pytest.raises(InputError, match="open_shards"):
        EgoPoseDataModule(train_sources=[SourceConfig("ego", paths)], open_shards=0, **SMALL).train_dataset()


def test_ranks_draw_different_streams(make_fisheye_shards, monkeypatch):
    paths, _ = make_fisheye_shards("ego", n_shards=3, per_shard=8, size=48)
    seen = []
    for rank in (0, 1):
        monkeypatch.setenv("RANK", str(rank))
        monkeypatch.setenv("WORLD_SIZE", "2")
        dm = EgoPoseDataModule(train_sources=[SourceConfig("ego", paths)], seed=7, **dict(SMALL, image_size=48))
        seen.append(keys_of(dm.train_dataloader()))
    assert seen[0] != seen[1]


def test_weighted_mixing_and_topdown_source(make_fisheye_shards):
    ego, _ = make_fisheye_shards("ego", n_shards=2, per_shard=8, size=48, source="ego")
    coco, _ = make_fisheye_shards("coco", n_shards=2, per_shard=8, size=48, pose3d=False, prefix="c")
    dm = EgoPoseDataModule(train_sources=[SourceConfig("ego", ego, 0.75),
                                          SourceConfig("coco", coco, 0.25, "topdown", use_3d=False)],
                           **dict(SMALL, image_size=48, pose_only=True, batch_size=50, batches_per_epoch=8))
    n = Counter()
    for batch in dm.train_dataloader():
        n.update(batch["source"].tolist())
        coco_rows = batch["source"] == 1
        assert not batch["has_3d"][coco_rows].any() and (batch["pose3d"][coco_rows] == 0).all()
        assert batch["has_3d"][~coco_rows].all()
    assert n[0] + n[1] == 400 and 0.68 < n[0] / 400 < 0.82


def test_batch_builder_rows_equal_the_per_sample_geometry(make_fisheye_shards):
    """Each row of a built batch is that sample's warped image, labels and targets; a partial batch
    has only the rows added; a bad sample leaves its row free for the next one."""
    from egopose_pl.data.augment import Geometry
    from egopose_pl.data.batching import SampleTransform
    from egopose_pl.data.sample import decode
    from egopose_pl.data.shards import iter_raw_samples

    paths, keys = make_fisheye_shards("ego", n_shards=1, per_shard=3, size=96)
    samples = [decode(raw) for raw in iter_raw_samples(paths[0])]
    source = SourceConfig("ego", paths)
    codec = HeatmapCodec(64)
    builder = SampleTransform(codec).batch(4)
    builder.add(samples[0], source, 0, np.random.default_rng(0))
    no_image = decode(next(iter_raw_samples(paths[0])), decode_images=False)
    with pytest.raises(SampleError, match="no image"):
        builder.add(no_image, source, 0, np.random.default_rng(0))
    for sample in samples[1:]:
        builder.add(sample, source, 0, np.random.default_rng(0))
    b = builder.build()
    assert len(builder) == 3 and b["key"] == keys and b["image"].shape == (3, 3, 64, 64)
    for i, sample in enumerate(samples):
        geo = Geometry(sample.camera, sample.kp2d, sample.pose3d)
        geo.resize(64, 64)
        kp, pose, _ = geo.labels()
        np.testing.assert_array_equal(b["image"][i].permute(1, 2, 0).numpy(), geo.warp(sample.image))
        np.testing.assert_allclose(b["kp2d"][i].numpy(), kp)
        np.testing.assert_allclose(b["pose3d"][i].numpy(), pose - pose[ROOT_IDX], atol=1e-6)
        maps, weight = codec.encode(kp)
        np.testing.assert_allclose(b["heatmaps"][i].numpy(), maps, atol=1e-7)
        np.testing.assert_array_equal(b["joint_weight"][i].numpy(), weight)


@pytest.mark.parametrize("n_shards,per_shard", [(8, 3), (2, 7)], ids=["by_shard", "by_sample"])
def test_eval_split_over_2_ranks_x_2_workers_is_exact(make_fisheye_shards, monkeypatch, n_shards, per_shard):
    paths, keys = make_fisheye_shards("val", n_shards=n_shards, per_shard=per_shard, size=32)
    per_rank = []
    for rank in (0, 1):
        monkeypatch.setenv("RANK", str(rank))
        monkeypatch.setenv("WORLD_SIZE", "2")
        assert dist_info() == (rank, 2)
        dm = EgoPoseDataModule(val_sources=[SourceConfig("ego", [str(paths[0].rsplit("/", 1)[0])])],
                               **dict(SMALL, num_workers=2, image_size=32, batch_size=2))
        per_rank.append(keys_of(dm.val_dataloader()))
    seen = per_rank[0] + per_rank[1]
    assert sorted(seen) == sorted(keys) and len(seen) == len(set(seen))  # each sample exactly once
    assert all(len(r) > 0 for r in per_rank)
    # the same split again gives the same order (deterministic)
    dm = EgoPoseDataModule(val_sources=[SourceConfig("ego", paths)], **dict(SMALL, num_workers=2, image_size=32,
                                                                           batch_size=2))
    assert keys_of(dm.test_dataloader()) == per_rank[1]  # RANK=1 still set


def test_eval_single_process_reads_everything_in_order(make_fisheye_shards):
    paths, keys = make_fisheye_shards("val", n_shards=3, per_shard=5, size=32)
    dm = EgoPoseDataModule(val_sources=[SourceConfig("ego", paths)], **dict(SMALL, image_size=32))
    batches = list(dm.val_dataloader())
    assert keys_of(batches) == keys
    assert all(not torch.is_tensor(b.get("image")) or b["image"].shape[-1] == 32 for b in batches)


def _bad_shard(path, good: Sample):
    """A tar with a good sample, a sample whose kp2d has the wrong shape, and another good one."""
    with tarfile.open(path, "w") as tar:
        for key, kp in (("good1", good.kp2d), ("bad", good.kp2d[:14]), ("good2", good.kp2d)):
            members = encode(Sample(key=key, kp2d=good.kp2d, meta=good.meta, image=good.image, pose3d=good.pose3d))
            buf = io.BytesIO()
            np.save(buf, kp, allow_pickle=False)
            members["kp2d.npy"] = buf.getvalue()
            for ext, data in members.items():
                if ext != "__key__":
                    info = tarfile.TarInfo(f"{key}.{ext}")
                    info.size = len(data)
                    tar.addfile(info, io.BytesIO(data))


def test_bad_samples_are_skipped_in_training_and_raise_in_validation(make_fisheye_shards, tmp_path):
    from egopose_pl.data.sample import decode
    from egopose_pl.data.shards import iter_raw_samples

    paths, _ = make_fisheye_shards("ego", n_shards=1, per_shard=1, size=32)
    good = decode(next(iter_raw_samples(paths[0])))
    bad = tmp_path / "bad-000000.tar"
    _bad_shard(bad, good)
    dm = EgoPoseDataModule(train_sources=[SourceConfig("ego", [str(bad)])],
                           val_sources=[SourceConfig("ego", [str(bad)])],
                           **dict(SMALL, image_size=32, shuffle_buffer=1))
    with pytest.warns(RuntimeWarning, match=r"bad-000000\.tar: sample 'bad'"):
        keys = keys_of(dm.train_dataloader())
    assert len(keys) == 12 and set(keys) == {"good1", "good2"}
    assert dm.skipped["ego"] >= 3
    with pytest.raises(SampleError, match=r"bad-000000\.tar: sample 'bad': kp2d\.npy must be"):
        keys_of(dm.val_dataloader())
    before = dm.skipped["ego"]
    dm.num_workers = 2  # worker processes add to the same counter
    keys_of(dm.train_dataloader())
    dm.teardown("fit")  # the persistent workers end, as after a fit
    assert dm.skipped["ego"] > before
    with pytest.raises(SampleError, match=r"bad-000000\.tar: sample 'bad'") as raised:
        keys_of(dm.val_dataloader())  # re-raised from a worker: the same class, shard, key and reason, one line
    assert (raised.value.shard, raised.value.key) == (str(bad), "bad") and "kp2d.npy must be" in raised.value.reason
    # its workers ended with the raise (streams.WorkerLoader), not at a later garbage collection that would stall 10 s
    # a worker: the traceback held here keeps the loader's iterator alive
    assert multiprocessing.active_children() == []
    assert "\n" not in str(raised.value) and "Traceback" not in str(raised.value)


def test_pose_only_batches_and_detector_like_corruption(make_fisheye_shards):
    paths, _ = make_fisheye_shards("ego", n_shards=1, per_shard=6, size=64, image=False)
    dm = EgoPoseDataModule(train_sources=[SourceConfig("ego", paths)], val_sources=[SourceConfig("ego", paths)],
                           **dict(SMALL, pose_only=True))
    b = next(iter(dm.train_dataloader()))
    assert "image" not in b and b["input_heatmaps"].shape == (4, 15, 7, 7)
    v1, v2 = list(dm.val_dataloader()), list(dm.val_dataloader())
    torch.testing.assert_close(v1[0]["input_heatmaps"], v2[0]["input_heatmaps"])  # deterministic outside training
    with pytest.raises(SampleError, match="no image"):
        list(EgoPoseDataModule(val_sources=[SourceConfig("ego", paths)], **SMALL).val_dataloader())


def test_corruption_sigma_grows_where_pixels_per_cm_are_few():
    from egopose_pl.camera import xr_egopose_camera

    cam = xr_egopose_camera(800, 368)
    near, far = np.array([[0.0, 0.05, 0.15]]), np.array([[0.0, 0.6, 1.4]])
    assert pixel_density(cam, near)[0] > 4 * pixel_density(cam, far)[0]
    rng = np.random.default_rng(0)
    pose = np.stack([rng.uniform(-0.3, 0.3, 16), rng.uniform(0.1, 0.4, 16), rng.uniform(0.4, 0.8, 16)], -1)
    pose[JOINTS.index("LeftFoot")] = far[0]
    pose[ROOT_IDX] = near[0]
    kp = np.concatenate([cam.project(pose[HEATMAP_TO_POSE]), np.full((15, 1), 2.0)], -1).astype(np.float32)
    fixed = {"density_prob": 1.0, "peak_range": (1.0, 1.0), "split_prob": 0.0, "jitter_prob": 0, "miss_prob": 0}
    clean = CorruptionConfig(**fixed, swap_prob=0)
    codec = HeatmapCodec(368, 1.5)
    maps = corrupt_heatmaps(kp, cam, pose, codec, clean, np.random.default_rng(0))
    foot, neck = HEATMAP_JOINTS.index("LeftFoot"), HEATMAP_JOINTS.index("Neck")
    assert (maps[foot] > 0.5).sum() > 2 * (maps[neck] > 0.5).sum()
    missed = corrupt_heatmaps(kp, cam, pose, codec, CorruptionConfig(miss_prob=1.0), np.random.default_rng(0))
    assert (missed == 0).all()
    swapped = corrupt_heatmaps(kp, cam, pose, codec, CorruptionConfig(**fixed, swap_prob=1.0),
                               np.random.default_rng(0))
    moved = [j for j in range(15) if not np.allclose(swapped[j], maps[j])]
    assert len(moved) == 2 and HEATMAP_JOINTS[moved[0]].replace("Left", "Right") == HEATMAP_JOINTS[moved[1]]


def test_lightning_fit_uses_fixed_epochs_and_checkpoints_the_stream_position(make_fisheye_shards, tmp_path):
    import lightning as L

    paths, _ = make_fisheye_shards("ego", n_shards=2, per_shard=4, size=32)

    class Tiny(L.LightningModule):
        def __init__(self):
            super().__init__()
            self.layer = torch.nn.Linear(15 * 3 * 3, 1)
            self.val_keys = []

        def training_step(self, batch, _):
            return self.layer(batch["input_heatmaps"].flatten(1)).pow(2).mean()

        def validation_step(self, batch, _):
            self.val_keys += batch["key"]

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=0.01)

    dm = EgoPoseDataModule(train_sources=[SourceConfig("ego", paths)], val_sources=[SourceConfig("ego", paths)],
                           **dict(SMALL, image_size=32, pose_only=True, num_workers=2))
    model = Tiny()
    trainer = L.Trainer(max_epochs=2, accelerator="cpu", devices=1, logger=False, enable_progress_bar=False,
                        enable_model_summary=False, num_sanity_val_steps=0, default_root_dir=tmp_path)
    before = set(multiprocessing.active_children())
    trainer.fit(model, dm)
    assert trainer.global_step == 6 and sorted(model.val_keys) == sorted(2 * model.val_keys[:8])
    ckpt = torch.load(next((tmp_path / "checkpoints").glob("*.ckpt")), weights_only=True)
    assert ckpt["EgoPoseDataModule"] == {"batches_drawn": 6, "pass_start": 3}
    # the persistent train and validation workers end with the fit (datamodule.teardown, Lightning's loop teardown)
    assert set(multiprocessing.active_children()) <= before


def test_a_fit_that_fails_with_persistent_workers_still_exits(make_fisheye_shards, tmp_path):
    """A training command's loader workers ignore SIGTERM; when an exception ends it with its persistent workers
    alive, the interpreter's exit kills them (processes.end_children_at_exit) instead of joining them forever."""
    import subprocess
    import sys

    paths, _ = make_fisheye_shards("ego", n_shards=2, per_shard=4, size=32)
    script = (
        "from egopose_pl.data.datamodule import EgoPoseDataModule, SourceConfig\n"
        f"dm = EgoPoseDataModule(train_sources=[SourceConfig('ego', {paths!r})], batch_size=4, num_workers=2,"
        " image_size=32, pose_only=True, batches_per_epoch=3, shuffle_buffer=4)\n"
        "next(iter(dm.train_dataloader()))\n"
        "raise RuntimeError('planted')\n")
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and proc.stderr.strip().endswith("RuntimeError: planted"), proc.stderr[-2000:]


def test_augmented_batch_images_move_with_their_labels():
    """Through the real training path (BatchBuilder, fisheye geometry and photometric parts on): a bright dot
    drawn at the Neck of the stored image lands on the batch's Neck label."""
    import math

    from egopose_pl.camera import synthetic_equidistant_camera
    from egopose_pl.data.augment import AugmentConfig, FisheyeAugment, Photometric, PhotometricAugment
    from egopose_pl.data.batching import SampleTransform
    from egopose_pl.data.sample import make_meta

    size, neck = 96, HEATMAP_JOINTS.index("Neck")
    cam = synthetic_equidistant_camera(size, 190.0)
    augment = AugmentConfig(fisheye=FisheyeAugment(rotate_prob=1.0, max_rotate_deg=40.0, flip_prob=0.5, zoom_prob=1.0),
                            photometric=PhotometricAugment(color_prob=1.0, tint_prob=1.0, noise_prob=0.0, blur_prob=1.0,
                                                           jpeg_prob=1.0))
    transform = SampleTransform(HeatmapCodec(size), augment=augment, train=True)
    rng = np.random.default_rng(0)
    photometric = Photometric(augment.photometric, seed=0)
    checked = 0
    for n in range(20):
        theta, phi = rng.uniform(0, math.radians(60), 16), rng.uniform(0, 2 * math.pi, 16)
        pose = (np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
                * rng.uniform(0.3, 1.2, 16)[:, None]).astype(np.float32)
        kp = np.concatenate([cam.project(pose[HEATMAP_TO_POSE].astype(np.float64)), np.full((15, 1), 2.0)], -1)
        u, v = kp[neck, :2]
        image = np.full((size, size, 3), 40, np.uint8)
        yy, xx = np.mgrid[:size, :size]
        image[np.hypot(xx - u, yy - v) <= 2.5] = 255
        sample = Sample(key=f"k{n}", kp2d=kp.astype(np.float32), image=image, pose3d=pose,
                        meta=make_meta("synthetic", "train", cam, frame=n))
        builder = transform.batch(1)
        builder.add(sample, SourceConfig("ego", ["unused"]), 0, rng, photometric)
        b = builder.build()
        target = b["kp2d"][0, neck, :2].numpy()
        if not (6 < target[0] < size - 6 and 6 < target[1] < size - 6):
            continue
        out = b["image"][0].permute(1, 2, 0).numpy()
        w = out[..., 0].astype(np.float64)
        w = np.where(w > 0.6 * w.max(), w, 0)
        centre = np.array([(w * xx).sum(), (w * yy).sum()]) / w.sum()
        np.testing.assert_allclose(centre, target, atol=0.7)
        checked += 1
    assert checked >= 8


@pytest.mark.parametrize("weight", [float("nan"), float("inf"), -1.0])
def test_a_non_finite_or_negative_source_weight_is_refused_naming_the_source(weight):
    """A NaN weight made every cumulative weight NaN, so every batch came from the last source, silently."""
    with pytest.raises(ValueError, match=r"source 'ego': weight must be a finite number >= 0"):
        SourceConfig("ego", ["x.tar"], weight=weight)


def test_all_zero_source_weights_are_an_input_error_naming_them(make_fisheye_shards):
    """An InputError (one line from `egopose fit`), not a bare ValueError's traceback."""
    paths, _ = make_fisheye_shards("ego", n_shards=1, per_shard=2, size=48)
    zero = [SourceConfig("ego", paths, weight=0.0), SourceConfig("coco", paths, weight=0)]
    dm = EgoPoseDataModule(train_sources=zero, **SMALL)
    with pytest.raises(InputError, match=r"positive sum, got \{'ego': 0.0, 'coco': 0\}"):
        next(iter(dm.train_dataloader()))


def test_a_shard_listed_twice_in_a_source_is_refused(make_fisheye_shards):
    """Listed twice, its samples would be scored twice in evaluation (and drawn twice as often in training)."""
    paths, _ = make_fisheye_shards("ego", n_shards=2, per_shard=2, size=48)
    dm = EgoPoseDataModule(val_sources=[SourceConfig("ego", [paths[0], *paths])], **SMALL)
    with pytest.raises(InputError, match=r"source 'ego': shard\(s\) listed more than once .*s-000000.tar$"):
        dm.val_dataloader()
