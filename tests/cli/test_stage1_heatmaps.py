"""`egopose heatmaps` (inference/stored_heatmaps.py) on a tiny real HeatmapStage checkpoint and synthetic image shards:
outputs equal the network on the evaluation loader's images, every input member is kept byte for byte,
resume / refusals / ranks; stored heatmaps through the BatchBuilder move with the labels; a lifter fits on
them through the real CLI and `egopose evaluate --lifter-input stored` tests it."""

from __future__ import annotations

import hashlib
import json
import math
import shutil
from pathlib import Path

import lightning.pytorch as pl
import numpy as np
import pytest
import torch

from egopose_pl.camera import synthetic_equidistant_camera
from egopose_pl.data.augment import AugmentConfig, FisheyeAugment
from egopose_pl.data.batch import normalise_images
from egopose_pl.data.batching import SampleTransform
from egopose_pl.data.check import check_shards
from egopose_pl.data.datamodule import EgoPoseDataModule, SourceConfig
from egopose_pl.data.heatmaps import HeatmapCodec, encode
from egopose_pl.data.sample import Sample, SampleError, decode, make_meta
from egopose_pl.data.shards import iter_raw_samples
from egopose_pl.data.tar import TarWriter
from egopose_pl.evaluation import evaluate
from egopose_pl.inference import stored_heatmaps
from egopose_pl.inference.model import load_heatmap_net
from egopose_pl.models import HeatmapNetConfig
from egopose_pl.recipes.synthetic import generate
from egopose_pl.skeleton import HEATMAP_FLIP_PERM, HEATMAP_TO_POSE
from egopose_pl.stages import HeatmapStage
from egopose_pl.training.checkpoints import load_checkpoint

from helpers.cli import egopose
from helpers.stage_batches import loader, make_batch

REPO = Path(__file__).resolve().parents[2]
S = 64  # network input: 7x7 heatmaps; the shards store 80 px images (resized like the eval loader does)


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """Image shards (3 subjects x 3 frames at 80 px: one train, val and test shard), a tiny HeatmapStage
    checkpoint saved by a Trainer and a second one with other weights, and a first run's output."""
    torch.manual_seed(0)
    root = tmp_path_factory.mktemp("stage1")
    generate(root / "synthetic", subjects=3, frames_per_subject=3, seed=0, image_size=80, workers=1)
    model = HeatmapStage(image_size=S, heatmap_net=HeatmapNetConfig(18, 16))
    trainer = pl.Trainer(max_steps=1, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                         enable_model_summary=False, accelerator="cpu", default_root_dir=root)
    trainer.fit(model, loader([make_batch(2, S)]))
    trainer.save_checkpoint(root / "hm.ckpt", weights_only=True)
    other = load_checkpoint(root / "hm.ckpt")
    name = next(k for k in other["state_dict"] if k.endswith("weight"))
    other["state_dict"][name] = other["state_dict"][name] + 0.1
    torch.save(other, root / "other.ckpt")
    out = root / "synthetic_stage1"
    assert run(root / "hm.ckpt", root / "synthetic", out) == 0
    return {"root": root, "ckpt": root / "hm.ckpt", "other": root / "other.ckpt", "in": root / "synthetic", "out": out}


def run(ckpt, shards, out, *extra: str) -> int:
    return stored_heatmaps.main([str(ckpt), str(shards), "--out", str(out), "--batch-size", "2", "--workers", "0",
                                 *extra])


def shard_bytes(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.glob("*.tar"))}


def test_outputs_are_the_network_on_the_eval_images_and_keep_every_member(work):
    inputs, outputs = sorted(work["in"].glob("*.tar")), sorted(work["out"].glob("*.tar"))
    assert [p.name for p in outputs] == [p.name for p in inputs]  # split prefixes kept
    assert not list(work["out"].glob("*.tmp"))
    for src, dst in zip(inputs, outputs):
        before, after = list(iter_raw_samples(str(src))), list(iter_raw_samples(str(dst)))
        assert [r["__key__"] for r in after] == [r["__key__"] for r in before]
        for a, b in zip(before, after):
            assert list(b) == list(a) + ["heatmaps.npy"]
            assert all(b[k] == a[k] for k in a if not k.startswith("__"))  # byte for byte
    # the reference: the evaluation loader's images at the network's input side, the net in eval mode
    net = load_heatmap_net(work["ckpt"])
    assert net.image_size == S
    dm = EgoPoseDataModule(test_sources=[SourceConfig("x", [str(p) for p in inputs], augmentation="none")],
                           batch_size=9, num_workers=0, image_size=S)
    batch = next(iter(dm.test_dataloader()))
    with torch.no_grad():
        expected = net.net(normalise_images(batch["image"])).numpy()
    stored = {}
    for dst in outputs:
        for raw in iter_raw_samples(str(dst)):
            sample = decode(raw, str(dst), decode_images=False)
            stored[sample.key] = sample.heatmaps
    assert all(m.dtype == np.float16 and m.shape == (15, 7, 7) for m in stored.values())
    got = np.stack([stored[k] for k in batch["key"]]).astype(np.float32)
    np.testing.assert_allclose(got, expected, rtol=1e-3, atol=1e-4)  # float16 precision
    report = check_shards([str(work["out"])], progress=False)
    assert report.errors == [] and report.samples == 9 and report.by_split == {"train": 3, "val": 3, "test": 3}
    assert json.loads((work["out"] / "index.json").read_text())["shards"] == {p.name: 3 for p in outputs}
    assert json.loads((work["out"] / "summary.json").read_text())["written"] == {"train": 3, "val": 3, "test": 3}
    options = json.loads((work["out"] / "recipe.json").read_text())["options"]
    assert options["checkpoint"] == {"path": "../hm.ckpt",  # relative to the output folder
                                     "sha256": hashlib.sha256(work["ckpt"].read_bytes()).hexdigest()}
    assert options["image_size"] == S and options["shards"] == [f"../synthetic/{p.name}" for p in inputs]
    assert options["batch_size"] == 2 and options["device"] == "cpu"


def test_a_copied_experiment_folder_resumes(work, tmp_path):
    """The checkpoint and the input shards are recorded relative to the output folder: a copy of the whole folder
    (inputs, checkpoint, outputs) resumes with nothing redone, where absolute paths made it refuse."""
    copy = tmp_path / "copy"
    shutil.copytree(work["root"], copy)
    before = {p.name: p.stat().st_mtime_ns for p in (copy / "synthetic_stage1").glob("*.tar")}
    assert run(copy / "hm.ckpt", copy / "synthetic", copy / "synthetic_stage1") == 0
    assert {p.name: p.stat().st_mtime_ns for p in (copy / "synthetic_stage1").glob("*.tar")} == before


def test_killed_or_damaged_runs_resume_to_the_same_bytes(work, tmp_path, monkeypatch):
    out = tmp_path / "out"
    add, calls = TarWriter.add, []

    def dying_add(self, key, members):
        calls.append(key)
        if len(calls) == 5:  # the middle of the second shard
            raise RuntimeError("killed")
        return add(self, key, members)

    monkeypatch.setattr(TarWriter, "add", dying_add)
    with pytest.raises(RuntimeError, match="killed"):
        run(work["ckpt"], work["in"], out)
    monkeypatch.setattr(TarWriter, "add", add)
    assert len(list(out.glob("*.tar"))) == 1 and not list(out.glob("*.tmp")) and not (out / "index.json").exists()
    assert run(work["ckpt"], work["in"], out) == 0
    assert shard_bytes(out) == shard_bytes(work["out"])
    assert json.loads((out / "summary.json").read_text())["resumed_chunks"] == 1
    (out / "val-s0001-000000.tar").unlink()  # a lost output shard is redone
    assert run(work["ckpt"], work["in"], out) == 0
    assert shard_bytes(out) == shard_bytes(work["out"])
    assert json.loads((out / "summary.json").read_text())["resumed_chunks"] == 2
    assert (out / "index.json").read_bytes() == (work["out"] / "index.json").read_bytes()


def test_ranks_split_the_shards_and_the_last_writes_the_index(work, tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    assert run(work["ckpt"], work["in"], out) == 0
    assert [p.name for p in out.glob("*.tar")] == ["train-s0000-000000.tar"]  # shard 1 of test, train, val
    assert not (out / "index.json").exists() and "left to the last rank" in capsys.readouterr().out
    monkeypatch.setenv("RANK", "0")
    assert run(work["ckpt"], work["in"], out) == 0
    assert shard_bytes(out) == shard_bytes(work["out"])
    assert (out / "index.json").read_bytes() == (work["out"] / "index.json").read_bytes()


def test_other_options_and_bad_inputs_are_refused(work, tmp_path, capsys):
    assert run(work["other"], work["in"], work["out"]) == 2
    err = capsys.readouterr().err
    assert "recipe.json" in err and "checkpoint" in err
    assert run(work["ckpt"], work["in"], work["out"], "--batch-size", "3") == 2  # the later --batch-size wins
    assert "batch_size" in capsys.readouterr().err
    assert run(tmp_path / "missing.ckpt", work["in"], tmp_path / "a") == 2
    err = capsys.readouterr().err
    assert "checkpoint not found" in err and err.count("\n") == 1
    assert run(work["ckpt"], tmp_path / "nope-*.tar", tmp_path / "b") == 2
    assert "no shards match" in capsys.readouterr().err
    assert run(work["ckpt"], work["in"], work["in"]) == 2
    assert "would replace them" in capsys.readouterr().err
    generate(tmp_path / "pose", subjects=1, frames_per_subject=2, seed=0, pose_only=True)
    assert run(work["ckpt"], tmp_path / "pose", tmp_path / "c") == 2
    err = capsys.readouterr().err
    assert "train-s0000-000000.tar: sample 'synth_0000_000_00000': no image" in err
    assert not list((tmp_path / "c").glob("*.tar*"))


# -- stored heatmaps as the lifter's input ---------------------------------------------------------
def stored_sample(rng, key: str, stored_size: int, heatmap_size: int) -> Sample:
    """A pose-only sample on an equidistant stored_size px lens whose heatmaps.npy holds a Gaussian at every
    joint's 2D label (the stored image's grid: heatmaps.encode with the stored size)."""
    cam = synthetic_equidistant_camera(stored_size, 190.0)
    theta, phi = rng.uniform(0, math.radians(60), 16), rng.uniform(0, 2 * math.pi, 16)
    pose = (np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
            * rng.uniform(0.3, 1.2, 16)[:, None]).astype(np.float32)
    kp = np.concatenate([cam.project(pose[HEATMAP_TO_POSE].astype(np.float64)), np.full((15, 1), 2.0)], -1)
    kp = kp.astype(np.float32)
    maps, _ = encode(kp, stored_size, heatmap_size, sigma=1.5)
    return Sample(key=key, kp2d=kp, pose3d=pose, heatmaps=maps.astype(np.float16),
                  meta=make_meta("synthetic", "train", cam), extra={"shard": "s.tar"})


STORED = SourceConfig("ego", ["unused"], lifter_input="stored")


def test_stored_heatmaps_move_with_the_labels_under_rotation_zoom_and_flip():
    size = 128  # 15x15 heatmaps; stored at 160 px
    codec = HeatmapCodec(size)
    augment = AugmentConfig(fisheye=FisheyeAugment(rotate_prob=1.0, max_rotate_deg=40.0, flip_prob=1.0,
                                                   zoom_prob=1.0))
    transform = SampleTransform(codec, pose_only=True, augment=augment, train=True)
    rng = np.random.default_rng(0)
    errors, swapped_errors = [], []
    for n in range(20):
        builder = transform.batch(1)
        builder.add(stored_sample(rng, f"k{n}", 160, codec.heatmap_size), STORED, 0, rng)
        b = builder.build()
        coords, _ = codec.decode(b["input_heatmaps"][0].numpy())
        kp = b["kp2d"][0].numpy()
        cells = codec.to_heatmap(kp[:, :2])
        inside = (cells >= 1).all(-1) & (cells <= codec.heatmap_size - 2).all(-1)  # a full 3x3 window
        for j in np.flatnonzero(inside):
            errors.append(np.linalg.norm(coords[j] - kp[j, :2]) / codec.stride)
            if HEATMAP_FLIP_PERM[j] != j:  # what a warp without the channel swap would be compared with
                swapped_errors.append(np.linalg.norm(coords[j] - kp[HEATMAP_FLIP_PERM[j], :2]) / codec.stride)
    assert len(errors) > 100
    assert max(errors) < 0.5 and np.median(errors) < 0.15, (max(errors), np.median(errors))  # heatmap px
    assert np.median(swapped_errors) > 1.0


def test_stored_heatmaps_without_augmentation_are_the_stored_maps_and_errors_name_the_sample():
    codec = HeatmapCodec(128)
    sample = stored_sample(np.random.default_rng(1), "k0", 160, codec.heatmap_size)
    builder = SampleTransform(codec, pose_only=True).batch(2)
    builder.add(sample, STORED, 0, np.random.default_rng(0))
    assert np.array_equal(builder.build()["input_heatmaps"][0].numpy(), sample.heatmaps.astype(np.float32))
    sample.heatmaps = None
    with pytest.raises(SampleError, match=r"s.tar: sample 'k0': no heatmaps.npy"):
        builder.add(sample, STORED, 0, np.random.default_rng(0))
    small = stored_sample(np.random.default_rng(1), "k1", 160, 7)
    with pytest.raises(SampleError, match=r"s.tar: sample 'k1': heatmaps.npy is 7x7, a 128 px model input takes 15x15"):
        builder.add(small, STORED, 0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="lifter_input"):
        SourceConfig("x", ["a"], lifter_input="detector")


@pytest.mark.slow
def test_lifter_fits_and_evaluates_on_the_stored_heatmaps(work, tmp_path, capsys):
    """`egopose fit` with conf/data/synthetic_stage1.yaml (real CLI, a subprocess), then `egopose evaluate
    --lifter-input stored` on the test shard; the same on the input shards (no heatmaps.npy) is refused."""
    run_dir = tmp_path / "run"
    if not (work["root"] / "synthetic_pose").exists():  # the config's pose-only half of each batch
        generate(work["root"] / "synthetic_pose", subjects=3, frames_per_subject=3, seed=1, pose_only=True, workers=1)
    cmd = ["fit", "--config", str(REPO / "conf/lifting_cpu.yaml"),
           "--config", str(REPO / "conf/data/synthetic_stage1.yaml"), "--shards_root", str(work["root"]),
           "--trainer.default_root_dir", str(run_dir), "--data.image_size", str(S), "--data.batch_size", "2",
           "--data.num_workers", "0", "--data.shuffle_buffer", "4", "--data.batches_per_epoch", "3",
           "--trainer.max_epochs", "1", "--trainer.enable_progress_bar", "false",
           "--trainer.enable_model_summary", "false"]
    proc = egopose(*cmd, cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert load_checkpoint(run_dir / "checkpoints/last.ckpt")["global_step"] == 3
    config = (run_dir / "config.yaml").read_text()
    assert "lifter_input: stored" in config and "synthetic_stage1/train-*.tar" in config
    assert "val/mpjpe_mm" in (run_dir / "metrics.csv").read_text()
    lifter = str(run_dir / "checkpoints/last.ckpt")
    test_shard = str(work["out"] / "test-s0002-000000.tar")
    assert evaluate.main([lifter, test_shard, "--lifter-input", "stored", "--out", str(tmp_path / "ev")]) == 0
    results = json.loads((tmp_path / "ev/results.json").read_text())
    assert results["samples"] == 3 and math.isfinite(results["mpjpe_mm"])
    capsys.readouterr()
    assert evaluate.main([lifter, str(work["in"]), "--lifter-input", "stored", "--out", str(tmp_path / "ev2")]) == 2
    assert "no heatmaps.npy" in capsys.readouterr().err
