"""The training benchmark runs end to end at a tiny size (its numbers are not checked: benchmarks measure,
tests do not time)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "benchmarks/training.py"


def test_training_benchmark_runs_model_only_and_fit(capsys):
    spec = importlib.util.spec_from_file_location("training_benchmark", BENCH)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    assert bench.main(["--size", "64", "--batch", "2", "--steps", "2", "--warmup", "1", "--frames", "4", "--fit",
                       "--workers", "0", "--precision", "32", "bf16-mixed", "--device", "cpu"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["image_size"] == 64 and out["batch_size"] == 2 and set(out["results"]) == {"32", "bf16-mixed"}
    for r in out["results"].values():
        assert r["model_images_per_s"] > 0 and r["fit_images_per_s"] > 0
    assert out["results"]["32"]["speedup_vs_32"] == 1.0
