"""The synthetic recipe end to end: schema, splits, 2D = projection of 3D, determinism, pose-only,
imported motion, CLI."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from egopose_pl.actions import action_category
from egopose_pl.data.check import check_shards
from egopose_pl.data.sample import decode
from egopose_pl.data.shards import expand_paths, iter_raw_samples
from egopose_pl.data.synthetic.body import bone_lengths, procedural_motion, random_body
from egopose_pl.data.synthetic.motion_io import load_bvh
from egopose_pl.errors import InputError
from egopose_pl.recipes.synthetic import generate, main, split_subjects
from egopose_pl.skeleton import HEATMAP_TO_POSE

REPO = Path(__file__).resolve().parents[2]
CMU = REPO.parent / "shared" / "data" / "mocap" / "cmu"


def _samples(out, images=True):
    return [decode(raw, decode_images=images) for shard in expand_paths([str(out)]) for raw in iter_raw_samples(shard)]


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    out = tmp_path_factory.mktemp("synthetic")
    summary = generate(out, subjects=3, frames_per_subject=6, seed=1)
    return out, summary, _samples(out)


def test_recipe_output_passes_check(rendered):
    out, summary, samples = rendered
    report = check_shards([str(out)], progress=False)
    assert report.errors == [] and report.samples == 18
    assert dict(report.by_split) == {"train": 6, "val": 6, "test": 6}
    assert summary.to_dict()["samples"] == 18 and (out / "index.json").exists()
    assert "none" not in report.by_category


def test_samples_follow_the_schema(rendered):
    _, _, samples = rendered
    subjects_per_split = {}
    keys = set()
    for s in samples:
        m = s.meta
        assert m["source"] == "synthetic" and m["action_category"] == action_category(m["action"]) is not None
        assert s.image.shape == (368, 368, 3) and s.image_format == "jpg"
        assert m["camera"]["model"] == "kannala_brandt" and (m["camera"]["width"], m["camera"]["height"]) == (368, 368)
        subjects_per_split.setdefault(m["split"], set()).add(m["subject"])
        assert m["sequence"].startswith(m["subject"]) and s.key not in keys
        keys.add(s.key)
        # 2D labels are the camera model's projection of the stored (absolute, camera-frame) 3D
        uv = s.camera.project(s.pose3d[HEATMAP_TO_POSE].astype(np.float64))
        assert np.abs(uv - s.kp2d[:, :2]).max() < 1e-3
        inside = s.camera.in_image(s.kp2d[:, :2])
        assert np.all(s.kp2d[~inside, 2] == 1)  # off the image: labelled, not visible
        assert 0.1 < np.linalg.norm(s.pose3d[0]) < 0.5  # the neck is a few decimetres from the lens
        assert s.image[0, 0].max() < 10 and s.image[184, 184].max() > 0  # black outside the image circle
    # every subject in exactly one split
    all_subjects = [x for v in subjects_per_split.values() for x in v]
    assert len(all_subjects) == len(set(all_subjects)) == 3


def test_split_subjects():
    assert split_subjects(1) == ["train"] and split_subjects(2) == ["train", "val"]
    assert split_subjects(3) == ["train", "val", "test"]
    s = split_subjects(20)
    assert s.count("train") == 14 and s.count("val") == 3 and s.count("test") == 3


def test_deterministic_given_seed(tmp_path):
    for name, seed in (("a", 5), ("b", 5), ("c", 6)):
        generate(tmp_path / name, subjects=1, frames_per_subject=3, seed=seed, image_size=128)
    shard = lambda d: sorted((tmp_path / d).glob("*.tar"))[0].read_bytes()  # noqa: E731
    assert shard("a") == shard("b")
    assert shard("a") != shard("c")
    for workers in (1, 2):
        generate(tmp_path / f"w{workers}", subjects=2, frames_per_subject=3, seed=5, pose_only=True, workers=workers)
    tars = lambda d: {p.name: p.read_bytes() for p in (tmp_path / d).glob("*.tar")}  # noqa: E731
    assert tars("w1") == tars("w2") and len(tars("w1")) == 2


def test_pose_only_is_labelled_without_images(tmp_path):
    generate(tmp_path, subjects=3, frames_per_subject=400, pose_only=True)
    samples = _samples(tmp_path, images=False)
    assert len(samples) == 1200 and not any(s.extra["has_image"] for s in samples)
    kp = np.stack([s.kp2d for s in samples])
    vis, off = kp[..., 2], ~samples[0].camera.in_image(kp[..., :2])
    assert set(np.unique(vis).tolist()) == {1.0, 2.0}
    assert off.any() and (vis[off] == 1).all()  # off the image: labelled, not visible
    # the torso hides the legs more often than the arms
    hidden = (vis == 1) & ~off
    assert hidden[:, 7:].mean() > hidden[:, :7].mean()
    assert check_shards([str(tmp_path)], progress=False).errors == []


def test_equidistant_lens(tmp_path):
    generate(tmp_path, subjects=1, frames_per_subject=2, lens="equidistant", image_size=128)
    s = _samples(tmp_path)[0]
    assert s.meta["camera"]["model"] == "equidistant" and s.image.shape == (128, 128, 3)
    assert np.abs(s.camera.project(s.pose3d[HEATMAP_TO_POSE].astype(np.float64)) - s.kp2d[:, :2]).max() < 1e-3


def test_imported_motion(tmp_path):
    bvh = CMU / "131_01.bvh"
    if not bvh.exists():
        pytest.skip("CMU BVH not available")
    rng = np.random.default_rng(0)
    m = procedural_motion(random_body(rng), "patting", 20, rng)
    npz = tmp_path / "pat.npz"
    np.savez(npz, joints=m.joints, fps=30.0, action="Patting")
    generate(tmp_path / "out", subjects=3, frames_per_subject=25, motion=[str(bvh), str(npz)], pose_only=True)
    samples = _samples(tmp_path / "out", images=False)
    by_subject = {}
    for s in samples:
        by_subject.setdefault(s.meta["subject"], []).append(s)
    assert len(by_subject) == 3 and all(len(v) <= 25 for v in by_subject.values())
    motions = {s.meta["motion"] for s in samples}
    assert motions <= {"131_01", "pat"}
    for s in samples:
        assert s.meta["action"] == ("Patting" if s.meta["motion"] == "pat" else None)
    # the camera-frame pose keeps the file's limb lengths (a rigid move of the motion)
    ref = {"131_01": load_bvh(bvh).joints, "pat": m.joints}
    for s in samples[:10]:
        got = bone_lengths(s.pose3d[None].astype(np.float64))
        want = bone_lengths(ref[s.meta["motion"]][:1])
        assert all(abs(got[k][0] - want[k][0]) < 1e-3 for k in ("LeftForeArm", "LeftLeg", "RightFoot"))


def test_cli_and_bad_motion(tmp_path, capsys):
    assert main(["--out", str(tmp_path / "o"), "--subjects", "2", "--frames-per-subject", "3", "--pose-only"]) == 0
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["samples"] == 6
    bad = tmp_path / "bad.npz"
    np.savez(bad, joints=np.zeros((4, 15, 3)), fps=30)
    assert main(["--out", str(tmp_path / "b"), "--subjects", "1", "--frames-per-subject", "3",
                 "--motion", str(bad)]) == 2
    assert "bad.npz" in capsys.readouterr().err
    # the thin script runs the same main
    r = subprocess.run([sys.executable, str(REPO / "data_recipes" / "synthetic.py"), "--out", str(tmp_path / "s"),
                        "--subjects", "1", "--frames-per-subject", "2", "--pose-only"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "wrote 2 samples" in r.stdout


def test_resume_keeps_finished_subjects(tmp_path):
    generate(tmp_path, subjects=2, frames_per_subject=3, pose_only=True)
    again = generate(tmp_path, subjects=2, frames_per_subject=3, pose_only=True)
    assert again.resumed_chunks == 2 and sum(again.written.values()) == 6
    with pytest.raises(ValueError, match="seed"):  # other options would mix chunks of two runs
        generate(tmp_path, subjects=2, frames_per_subject=3, pose_only=True, seed=9)


def test_families_option(tmp_path):
    from egopose_pl.data.synthetic.body import FAMILIES, WIDE_FAMILIES
    from egopose_pl.recipes.synthetic import resolve_families

    assert resolve_families(["default"]) == list(FAMILIES)
    assert resolve_families(["wide"]) == list(WIDE_FAMILIES)
    assert resolve_families(["running", "default", "running"]) == ["running", *FAMILIES]
    with pytest.raises(InputError, match="unknown motion family 'flying'"):
        resolve_families(["flying"])
    assert main(["--out", str(tmp_path / "o"), "--subjects", "3", "--frames-per-subject", "4", "--pose-only",
                 "--families", "crawling", "dancing"]) == 0
    motions = {s.meta["motion"]: s.meta["action"] for s in _samples(tmp_path / "o", images=False)}
    assert motions == {"crawling": "crawling", "dancing": "dancing"}


@pytest.mark.parametrize("experiment, subjects_arg", [("demo", "subjects"), ("table2", "detector_subjects")])
def test_default_rendered_sets_hold_every_family_in_every_split(tmp_path, experiment, subjects_arg):
    """The demo's and Table 2's rendered sets at their default sizes (read from the functions' signatures), at
    64 px: every motion family in every split, in the samples' JSON and in summary.json alike."""
    import inspect

    from egopose_pl import experiments
    from egopose_pl.data.synthetic.body import FAMILIES

    run = experiments.demo if experiment == "demo" else experiments.EXPERIMENTS[experiment].run
    defaults = inspect.signature(run).parameters
    subjects, frames = defaults[subjects_arg].default, defaults["frames"].default
    summary = generate(tmp_path, subjects=subjects, frames_per_subject=frames, image_size=64, workers=2)
    seen: dict[str, dict[str, int]] = {}
    for s in _samples(tmp_path, images=False):
        counts = seen.setdefault(s.meta["split"], dict.fromkeys(FAMILIES, 0))
        counts[s.meta["motion"]] += 1
    assert set(seen) == {"train", "val", "test"}
    assert all(min(counts.values()) > 0 for counts in seen.values()), seen
    assert json.loads((tmp_path / "summary.json").read_text())["frames_per_family"] == seen
    assert summary.to_dict()["frames_per_family"] == seen


def test_family_schedule_covers_every_family_per_subject():
    from egopose_pl.recipes.synthetic import family_schedule

    families = ["a", "b", "c", "d"]
    schedule = family_schedule(families, 10, 90, seed=0, index=3)
    assert sorted(f for f, _ in schedule) == families and sum(n for _, n in schedule) == 10
    assert sorted(n for _, n in schedule) == [2, 2, 3, 3]  # near-equal lengths
    assert family_schedule(families, 10, 90, 0, 3) == schedule  # deterministic per (seed, subject)
    assert [f for f, _ in family_schedule(families, 10, 90, 0, 4)] != [f for f, _ in schedule] or \
        [f for f, _ in family_schedule(families, 10, 90, 0, 5)] != [f for f, _ in schedule]  # orders differ
    long = family_schedule(families, 1000, 90, 0, 0)  # 12 sequences of <= 90 frames: each family 3 times
    assert len(long) == 12 and max(n for _, n in long) <= 90 and sum(n for _, n in long) == 1000
    assert {f: sum(1 for g, _ in long if g == f) for f in families} == dict.fromkeys(families, 3)
    assert len(family_schedule(families, 2, 90, 0, 0)) == 2  # fewer frames than families: one frame each


def test_a_folder_of_the_old_schedule_refuses_to_resume(tmp_path):
    generate(tmp_path, subjects=1, frames_per_subject=2, pose_only=True)
    record = json.loads((tmp_path / "recipe.json").read_text())
    assert record["options"]["schedule"] == "every-family-v1"
    del record["options"]["schedule"], record["options"]["sequence_frames"]  # as a folder made before it
    (tmp_path / "recipe.json").write_text(json.dumps(record))
    with pytest.raises(InputError, match="schedule"):
        generate(tmp_path, subjects=1, frames_per_subject=2, pose_only=True)
