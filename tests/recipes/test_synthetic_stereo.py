"""The synthetic generator's stereo rig (`--rig stereo`): multi-view samples whose 2D is each view's projection
of the device-frame 3D, the glasses' geometry (baseline, mirror symmetry, the mono mount's orientation), left /
right not swapped, `data check`, determinism, resume refusing another rig, mono unchanged."""

from __future__ import annotations

import json

import numpy as np
import pytest

from egopose_pl.camera import transform_points
from egopose_pl.cli.data import data_main
from egopose_pl.data.sample import decode
from egopose_pl.data.shards import expand_paths, iter_raw_samples
from egopose_pl.data.synthetic.body import rot_x, rot_y
from egopose_pl.data.synthetic.rig import (
    STEREO_VIEWS,
    Mount,
    camera_poses,
    device_poses,
    random_mount,
    stereo_extrinsics,
    view_poses,
)
from egopose_pl.recipes.synthetic import generate, main
from egopose_pl.skeleton import FLIP_PERM, HEATMAP_FLIP_PERM, HEATMAP_JOINTS, HEATMAP_TO_POSE, JOINTS

SIZE = 96
MIRROR = np.diag([-1.0, 1.0, 1.0, 1.0])  # x -> -x, in the device frame and in a camera frame


def _samples(out, images=True):
    return [decode(raw, decode_images=images) for shard in expand_paths([str(out)]) for raw in iter_raw_samples(shard)]


@pytest.fixture(scope="module")
def pose_only(tmp_path_factory):
    out = tmp_path_factory.mktemp("stereo_pose")
    generate(out, subjects=2, frames_per_subject=30, seed=3, pose_only=True, rig="stereo")
    return out, _samples(out, images=False)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    out = tmp_path_factory.mktemp("stereo_images")
    generate(out, subjects=2, frames_per_subject=2, seed=4, image_size=SIZE, rig="stereo")
    return out, _samples(out)


def _in_view(s, view: str) -> np.ndarray:
    """A stereo sample's device-frame pose3d (16, 3) in the camera frame of `view`, via its stored extrinsics."""
    return transform_points(np.linalg.inv(s.extrinsics[view]), s.pose3d.astype(np.float64))


def test_every_view_is_the_projection_of_the_device_pose(pose_only, rendered):
    samples = pose_only[1] + rendered[1]
    visible = 0
    for s in samples:
        assert list(s.views) == list(STEREO_VIEWS) and s.kp2d is None and s.image is None
        for view, v in s.views.items():
            uv = s.cameras[view].project(_in_view(s, view)[HEATMAP_TO_POSE])
            shown = v.kp2d[:, 2] == 2
            assert np.abs(uv - v.kp2d[:, :2])[shown].max() < 1e-3, (s.key, view)
            assert (v.kp2d[:, 2] > 0).all()  # every joint labelled; 1 off the image or occluded
            assert np.all(v.kp2d[~s.cameras[view].in_image(v.kp2d[:, :2]), 2] == 1)
            visible += shown.sum()
    assert visible > 0.5 * len(samples) * 2 * len(HEATMAP_JOINTS)
    for s in pose_only[1]:
        assert not s.extra["has_image"]
    for s in rendered[1]:
        for view, v in s.views.items():
            assert v.image.shape == (SIZE, SIZE, 3) and v.image_format == "jpg"
            assert s.cameras[view].to_dict() == s.meta["views"][view]["camera"]
            assert v.image[0, 0].max() < 10 and v.image[SIZE // 2, SIZE // 2].max() > 0  # black outside the circle
        assert not np.array_equal(s.views["left"].image, s.views["right"].image)


def test_nominal_rig_baseline_and_mirror_symmetry(pose_only):
    ext = stereo_extrinsics()
    left, right = ext["left"], ext["right"]
    assert abs(np.linalg.norm(left[:3, 3] - right[:3, 3]) - 0.12) < 0.01
    assert left[0, 3] < 0 < right[0, 3] and np.allclose(left[:3, 3], -right[:3, 3])  # origin midway, on x
    assert np.allclose(MIRROR @ left @ MIRROR, right, atol=1e-12)  # mirror image of the left camera's pose
    s = pose_only[1][0]
    for view in STEREO_VIEWS:  # the slip moves the glasses, not the cameras on them
        assert np.allclose(s.extrinsics[view], ext[view], atol=1e-12)
    # a horizontal flip of the right view is the left view of the mirrored body (exact for the nominal rig)
    camera = s.cameras["right"]
    mirrored = transform_points(MIRROR, s.pose3d.astype(np.float64))[FLIP_PERM]
    seen = camera.flip().project(transform_points(np.linalg.inv(left), mirrored)[HEATMAP_TO_POSE])
    flipped = s.views["right"].kp2d[HEATMAP_FLIP_PERM, :2] * [-1, 1] + [camera.width - 1, 0]
    assert np.abs(seen - flipped).max() < 1e-3


def test_glasses_move_rigidly_with_the_mono_mounts_orientation():
    rng = np.random.default_rng(0)
    head_pos = rng.normal(size=(4, 3))
    head_rot = rot_y(rng.uniform(-3, 3, 4)) @ rot_x(rng.uniform(0, 0.5, 4))
    for mount in (Mount(), random_mount(rng), random_mount(rng)):
        mono_c, mono_r = camera_poses(head_pos, head_rot, mount)
        origin, rot = device_poses(head_pos, head_rot, mount)
        assert np.allclose(origin, mono_c)
        centres = {}
        for view, e in stereo_extrinsics().items():
            centres[view], r = view_poses(origin, rot, e)
            assert np.allclose(r, mono_r, atol=1e-12)  # each camera looks as the mono camera does
        assert np.allclose(np.linalg.norm(centres["right"] - centres["left"], axis=-1), 0.12)
        assert np.allclose((centres["left"] + centres["right"]) / 2, origin)
        # x from the left camera toward the right one, y down, z forward in the (slipped) head frame
        wearer_left, up, forward = (head_rot[..., k] for k in range(3))
        assert ((rot[..., 0] * wearer_left).sum(-1) < -0.99).all()
        assert ((rot[..., 1] * up).sum(-1) < -0.95).all() and ((rot[..., 2] * forward).sum(-1) > 0.95).all()
        assert np.allclose(np.cross(rot[..., 0], rot[..., 1]), rot[..., 2])  # right-handed


def test_left_view_is_the_wearers_left(pose_only):
    samples = pose_only[1]
    pose = np.stack([s.pose3d for s in samples])
    hand = {side: pose[:, JOINTS.index(f"{side}Hand")] for side in ("Left", "Right")}
    assert np.median(hand["Left"][:, 0]) < 0 < np.median(hand["Right"][:, 0])  # device x: the wearer's right
    ext = stereo_extrinsics()
    near = {view: np.linalg.norm(hand["Left"] - ext[view][:3, 3], axis=-1) for view in STEREO_VIEWS}
    assert np.median(near["left"] - near["right"]) < 0  # the left camera is nearer the left hand
    kp = {view: np.stack([s.views[view].kp2d for s in samples]) for view in STEREO_VIEWS}
    both = (kp["left"][..., 2] == 2) & (kp["right"][..., 2] == 2)
    # the left camera sits left of the right one: every joint seen by both lies further left in its image
    assert both.sum() > 100 and (kp["left"][..., 0] < kp["right"][..., 0])[both].all()
    for view in STEREO_VIEWS:  # each camera looks back at its wearer: the wearer's left on the image's right
        lh, rh = (kp[view][:, HEATMAP_JOINTS.index(f"{side}Hand"), 0] for side in ("Left", "Right"))
        assert np.median(lh - rh) > 0


def test_data_check_passes_on_stereo_shards(rendered, pose_only, capsys):
    for out, n in ((rendered[0], 4), (pose_only[0], 60)):
        assert data_main(["check", str(out), "--json"]) == 0
        report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert report["samples"] == n and report["errors"] == []


def test_deterministic_given_seed(tmp_path):
    for name, seed in (("a", 7), ("b", 7), ("c", 8)):
        generate(tmp_path / name, subjects=1, frames_per_subject=2, seed=seed, image_size=SIZE, rig="stereo")
    shard = lambda d: sorted((tmp_path / d).glob("*.tar"))[0].read_bytes()  # noqa: E731
    assert shard("a") == shard("b") and shard("a") != shard("c")


def test_resume_with_another_rig_is_refused(tmp_path, capsys):
    out = str(tmp_path / "o")
    args = ["--out", out, "--subjects", "2", "--frames-per-subject", "3", "--pose-only"]
    assert main([*args, "--rig", "stereo"]) == 0
    assert main([*args, "--rig", "stereo"]) == 0  # the same options resume
    assert main(args) == 2 and "differs in ['rig']" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown rig 'trinocular'"):
        generate(tmp_path / "t", subjects=1, frames_per_subject=1, rig="trinocular")


def test_mono_samples_have_no_views_and_pinned_values(tmp_path):
    """Mono samples hold no views; their values are pinned at the every-family schedule (recipe.json schedule
    every-family-v1: 3 frames, so 3 one-frame sequences), so any change to the generator shows here."""
    generate(tmp_path, subjects=1, frames_per_subject=3, seed=2, pose_only=True)
    s = _samples(tmp_path, images=False)[-1]
    assert s.key == "synth_0000_002_00000" and not s.views and "views" not in s.meta
    assert json.loads((tmp_path / "recipe.json").read_text())["options"]["rig"] == "mono"
    want_pose = [[0.004, -0.185, 0.0744], [-0.0006, -0.1544, -0.0195], [0.1803, -0.1807, 0.1082],
                 [0.2358, -0.1323, 0.3736], [0.2608, 0.0121, 0.5468], [-0.169, -0.1892, 0.1224],
                 [-0.1757, -0.1417, 0.3936], [-0.17, -0.0525, 0.6022], [0.1132, -0.1846, 0.5789],
                 [0.1644, -0.0943, 0.9593], [0.2154, -0.0377, 1.3468], [0.2222, 0.0923, 1.3672],
                 [-0.0643, -0.1846, 0.5772], [-0.1229, -0.0943, 0.9565], [-0.1814, -0.0377, 1.343],
                 [-0.1886, 0.0923, 1.3633]]
    want_kp2d = [[187.35, 8.41, 2], [306.15, 61.26, 2], [270.2, 135.56, 2], [254.94, 187.49, 2], [71.84, 59.04, 2],
                 [118.87, 131.96, 2], [139.26, 170.48, 2], [213.71, 135.01, 1], [210.97, 168.45, 2],
                 [209.26, 179.67, 2], [209.63, 194.99, 2], [166.25, 134.43, 1], [162.95, 168.33, 2],
                 [161.84, 179.64, 2], [161.35, 195.05, 2]]
    assert np.abs(s.pose3d - want_pose).max() < 1e-4
    assert np.abs(s.kp2d - want_kp2d).max() < 1e-2
