"""`egopose experiment motion --quick` end to end on a mocap folder the test writes (bandai1/, cmu/ of small
BVH rigs): the four arms trained and tested on the three sets, the report, results.json, the figure, resume."""

from __future__ import annotations

import json
import subprocess

import pytest

from helpers.bvh_rigs import write_corpus
from helpers.cli import egopose


def _experiment(*args: str, cwd) -> subprocess.CompletedProcess:
    return egopose("experiment", "motion", *args, cwd=cwd, timeout=900)


@pytest.mark.slow
def test_motion_experiment_quick(tmp_path):
    mocap = write_corpus(tmp_path / "mocap", bandai="bandai1")
    out = tmp_path / "motion"
    args = ("--quick", "--seeds", "1", "--mocap", str(mocap), "--out", str(out))
    proc = _experiment(*args, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "[motion] 4/4 wide procedural, seed 0:" in proc.stdout
    results = json.loads((out / "results.json").read_text())
    arms = ["procedural", "bandai", "procedural + bandai", "wide procedural"]
    sets = ["procedural subjects", "Bandai-Namco clips", "CMU clips"]
    assert list(results["mpjpe_mm"]) == arms and all(list(v) == sets for v in results["mpjpe_mm"].values())
    assert results["clips"]["bandai"] == {"train": 7, "val": 1, "test": 1}  # 9 clips, clip-level split
    assert results["clips"]["cmu"]["test"] == 4  # two CMU subjects: every clip (broken.bvh skipped)
    for t in sets:
        assert [c["a"] for c in results["claims"][t]] == arms[1:]
        for claim in results["claims"][t]:
            (mine,), (base,) = results["mpjpe_mm"][claim["a"]][t], results["mpjpe_mm"]["procedural"][t]
            assert claim["b"] == "procedural" and claim["differences"] == {"0": pytest.approx(mine - base)}
            assert claim["verdict"] == "no difference"  # one seed never makes a finding
    for arm_dir in ("procedural", "bandai", "procedural_and_bandai", "wide_procedural"):
        for t in ("procedural_subjects", "Bandai-Namco_clips", "CMU_clips"):
            assert (out / "runs" / arm_dir / "seed0" / "eval" / t / "results.json").is_file()
    report = (out / "report.md").read_text()
    assert report.startswith("# What real motion buys a lifter")
    assert "egopose experiment motion --quick --seeds 1" in report and "Paired differences" in report
    ledger = json.loads((out / "run_seconds.json").read_text())  # each arm's fit + evaluations, in seconds
    assert sorted(ledger) == sorted(str(out / "runs" / a / "seed0") for a in
                                    ("procedural", "bandai", "procedural_and_bandai", "wide_procedural"))
    assert "its 4 training / test runs took" in report and not list(out.rglob("last.ckpt"))
    assert "| procedural + bandai |" in report and (out / "figures" / "motion.png").stat().st_size > 1000
    assert "- CMU clips: MPJPE: no difference between wide procedural and procedural" in report
    # a rerun finds every run done: no training, the same numbers
    again = _experiment(*args, cwd=tmp_path)
    assert again.returncode == 0 and "$ egopose fit" not in again.stdout and "$ egopose evaluate" not in again.stdout
    rerun = json.loads((out / "results.json").read_text())
    assert rerun["mpjpe_mm"] == results["mpjpe_mm"] and rerun["run_minutes"] == results["run_minutes"]
    # the corpus must be there
    missing = _experiment("--quick", "--mocap", str(tmp_path / "nowhere"), "--out", str(tmp_path / "m2"), cwd=tmp_path)
    assert missing.returncode == 2 and "nowhere/bandai1: motion corpus not found" in missing.stderr
    assert "Traceback" not in missing.stderr
