"""The benchmarks run end to end at tiny sizes (their numbers are not checked: benchmarks measure, tests do
not time)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[2] / "benchmarks"


def load(name: str):
    spec = importlib.util.spec_from_file_location(f"{name}_benchmark", BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_data_pipeline_benchmark_reports_ratio_and_memory(capsys):
    bench = load("data_pipeline")
    albu = "[{class_path: albumentations.CLAHE, init_args: {p: 0.2}}, {__class_fullname__: GaussNoise, p: 0.1}]"
    assert bench.main(["--samples", "32", "--per-shard", "8", "--shards", "2", "--repeats", "1", "--parts",
                       "--probe-batches", "2", "--albumentations", albu, "--device-batches", "1"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["ratio"] == pytest.approx(out["samples_per_s"] / out["decode_samples_per_s"], abs=2e-3)  # JSON rounds
    assert out["ratio_device"] == pytest.approx(out["device_samples_per_s"] / out["decode_samples_per_s"], abs=2e-3)
    assert out["ratio_floor"] == pytest.approx(out["floor_samples_per_s"] / out["decode_samples_per_s"], abs=2e-3)
    assert out["ratio_device_decode"] == pytest.approx(out["device_decode_samples_per_s"] / out["decode_samples_per_s"],
                                                       abs=2e-3)
    assert out["device_step_ms"] > 0 and out["device_decode_step_ms"] > 0 and out["step_device"] == "cpu"
    assert set(out["peak_rss_mb"]) == {"2", "20"} and set(out["photometric_part_ms"]) == set(bench.PARTS)
    assert set(out["albumentations_ms"]) == {"0:CLAHE", "1:GaussNoise"} and len(out["albumentations"]) == 2


def test_batch_mixing_benchmark_reports_distinct_groups_against_iid(capsys):
    bench = load("batch_mixing")
    assert bench.iid_distinct([5, 5], 1) == pytest.approx(1.0) and bench.iid_distinct([1, 1], 2) == pytest.approx(2.0)
    assert bench.main(["--batches", "2", "--open-shards", "1", "16", "--frames-scale", "0.05"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(out) == set(bench.LAYOUTS)
    for row in out.values():
        for k in ("open_shards_1", "open_shards_16"):
            assert row[k]["ratio"] == pytest.approx(row[k]["distinct"] / row["iid"], abs=0.01)


def test_training_benchmark_runs_model_only_and_fit(capsys):
    bench = load("training")
    assert bench.main(["--size", "64", "--batch", "2", "--steps", "2", "--warmup", "1", "--frames", "4", "--fit",
                       "--workers", "0", "--precision", "32", "bf16-mixed", "--device", "cpu",
                       "--peak-tflops", "2"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["image_size"] == 64 and out["batch_size"] == 2 and set(out["results"]) == {"32", "bf16-mixed"}
    for r in out["results"].values():
        assert r["model_images_per_s"] > 0 and r["fit_images_per_s"] > 0
        assert r["mfu"] == pytest.approx(out["gflops_per_image"] * 1e9 * r["model_images_per_s"] / 2e12, rel=0.02)
    assert out["results"]["32"]["speedup_vs_32"] == 1.0
    assert 0.5 < out["gflops_per_image"] < 1.0  # ResNet-18 at 64 px: ~0.15 GFLOP forward, x ~3 with backward


def test_training_benchmark_runs_exactly_a_config(capsys):
    """--config: `egopose fit` of the job config itself (here the CPU lifting config, shrunk by arguments after --)."""
    bench = load("training")
    conf = BENCHMARKS.parent / "conf/lifting_cpu.yaml"
    assert bench.main(["--config", str(conf), "--steps", "3", "--warmup", "1", "--frames", "8", "--",
                       "--data.image_size", "64", "--data.batch_size", "4", "--data.num_workers", "0",
                       "--data.shuffle_buffer", "4", "--trainer.enable_progress_bar", "false"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["timed_steps"] == 3 and out["batch_size"] == 4 and out["precision"] == "32-true"
    assert out["fit_images_per_s"] > 0 and out["gflops_per_image"] > 0 and out["mfu"] is None


def test_loss_balance_measures_both_end_to_end_terms(tmp_path, capsys):
    import lightning.pytorch as pl

    from egopose_pl.models import HeatmapNetConfig, LifterConfig
    from egopose_pl.recipes.synthetic import generate
    from egopose_pl.stages import HeatmapStage, LiftingStage

    from helpers.stage_batches import loader, make_batch

    generate(tmp_path / "data", 2, 3, seed=0, image_size=64, workers=1)
    paths = {}
    for name, model in (("hm", HeatmapStage(image_size=64, heatmap_net=HeatmapNetConfig(18, 16))),
                        ("lift", LiftingStage(image_size=64, lifter=LifterConfig(hidden=32)))):
        trainer = pl.Trainer(max_steps=1, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                             enable_model_summary=False, accelerator="cpu", default_root_dir=tmp_path)
        trainer.fit(model, loader([make_batch(2, image_size=64)]))
        paths[name] = tmp_path / f"{name}.ckpt"
        trainer.save_checkpoint(paths[name], weights_only=True)
    load("loss_balance").main(["--heatmap-checkpoint", str(paths["hm"]), "--lifter-checkpoint", str(paths["lift"]),
                               "--shards", str(tmp_path / "data" / "*.tar"), "--batches", "2", "--gradients"])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["batches"] >= 1 and out["heatmap_size"] == 7 and out["heatmap_sse"] > 0 and out["loss_3d"] != 0
    assert out["balanced_lambda_2d"] == pytest.approx(out["loss_3d"] / out["heatmap_sse"])
    assert out["grad_2d"] > 0 and out["grad_3d"] > 0
    assert out["gradient_balanced_lambda_2d"] == pytest.approx(out["grad_3d"] / out["grad_2d"])


def test_motion_distribution_benchmark_on_a_written_corpus(tmp_path, capsys):
    """A corpus of procedural walking (NPZ, action "walk"): the walking family is close to it, crawling far."""
    import numpy as np

    from egopose_pl.data.synthetic.body import WIDE_FAMILIES, procedural_motion, random_body

    bench = load("motion_distribution")
    for k in range(3):
        rng = np.random.default_rng(100 + k)
        m = procedural_motion(random_body(rng), "walking", 60, rng)
        np.savez(tmp_path / f"walk_{k}.npz", joints=m.joints, fps=30.0, action="walk")
    assert bench.main(["--corpus", str(tmp_path), "--subjects", "3", "--frames", "60"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(out["families"]) == set(WIDE_FAMILIES) and set(out["mixes"]) == {"default", "wide"}
    walking, crawling = out["families"]["walking"], out["families"]["crawling"]
    assert walking["actions"] == ["walk"] and walking["real_frames"] == 180 and crawling["matched"] is None
    assert walking["matched"]["pose_mm"] < 40 < crawling["corpus"]["pose_mm"]
    assert walking["matched"]["angle_deg"] < crawling["corpus"]["angle_deg"]
    assert len(walking["matched"]["per_joint"]) == 15 and "knee_L" in walking["matched"]["per_angle"]


def test_checkpoint_benchmark_reports_size_save_time_and_cadence_shares(capsys):
    bench = load("checkpoint")
    assert bench.cadence_share(1.0, 100, 10.0) == pytest.approx(1 / 11)
    assert bench.main(["--depth", "18", "--saves", "1", "--size", "32", "--every", "10", "1000"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["size_mb"] > 50  # ResNet-18's weights and Adam's two moments: 3 x 4 bytes x ~12 M parameters
    assert set(out["share_of_run"]) == {"10", "1000"} and out["share_of_run"]["10"] > out["share_of_run"]["1000"]

