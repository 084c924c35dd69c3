"""What the MPI-dataset miniatures (Mo2Cap2, SceneEgo, EgoPW) share: the published MPI calibration as a JSON
file, 1280x1024 frames, random Mo2Cap2-order poses in front of the lens, the stored image and 2D the recipe must
produce (the MPI pipeline computed here by hand)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from egopose_pl.skeleton import HEATMAP_JOINTS, JOINTS, MO2CAP2_JOINTS

from .ocam_calibrations import MPI, ocam

W, H = 1280, 1024
CAMERA = ocam(MPI)
STORED = CAMERA.crop(128, 0, 1024, 1024).resize(256, 256)  # the MPI pipeline by hand
OURS_FROM_MO2CAP2 = {"Neck": "neck", **{f"{side}{ours}": f"{side.lower()}_{theirs}" for side in ("Left", "Right")
                                        for ours, theirs in (("Arm", "shoulder"), ("ForeArm", "elbow"),
                                                             ("Hand", "wrist"), ("UpLeg", "hip"), ("Leg", "knee"),
                                                             ("Foot", "ankle"), ("ToeBase", "toe"))}}


def write_calibration(path: Path) -> Path:
    path.write_text(json.dumps(MPI))
    return path


def random_pose(rng) -> np.ndarray:
    """(15, 3) metres, Mo2Cap2 order, 10-80 degrees off the optical axis, 0.3-1.5 m away."""
    theta = np.radians(rng.uniform(10, 80, 15))
    phi = rng.uniform(-np.pi, np.pi, 15)
    dist = rng.uniform(0.3, 1.5, 15)
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], 1) * dist[:, None]


def write_frame(path: Path, rng) -> np.ndarray:
    """A smooth 1280x1024 frame written to `path` (.jpg or .png); returns it as decoded, RGB."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    a, b = rng.uniform(0.05, 0.2, 2)
    base = 127 + 100 * np.sin(xx * a / 10 + yy * b / 10)
    bgr = np.stack([base, np.roll(base, 37, 1), 255 - base], -1).clip(0, 255).astype(np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), bgr, [cv2.IMWRITE_JPEG_QUALITY, 98] if path.suffix == ".jpg" else [])
    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)


def check_sample(s, pose_mo2cap2: np.ndarray, frame_rgb: np.ndarray) -> None:
    """A stored sample against its raw (15, 3) metres pose and 1280x1024 frame: 3D by name (Head unknown),
    the stored camera, kp2d = the stored camera's projection, the image masked (509 px), cropped and resized."""
    assert s.meta["camera"] == STORED.to_dict() and s.meta["kp2d_from_3d"] is True
    for ours, theirs in OURS_FROM_MO2CAP2.items():
        np.testing.assert_allclose(s.pose3d[JOINTS.index(ours)], pose_mo2cap2[MO2CAP2_JOINTS.index(theirs)], atol=1e-6)
    assert s.pose3d_mask.tolist() == [n != "Head" for n in JOINTS]
    uv = STORED.project(s.pose3d[[JOINTS.index(n) for n in HEATMAP_JOINTS]].astype(np.float64))
    np.testing.assert_allclose(s.kp2d[:, :2], uv, atol=1e-3)
    raw_uv = CAMERA.project(s.pose3d[[JOINTS.index(n) for n in HEATMAP_JOINTS]].astype(np.float64))
    seen = STORED.in_image(uv) & (np.hypot(*(raw_uv - [CAMERA.cx, CAMERA.cy]).T) <= 509)
    assert s.kp2d[:, 2].tolist() == np.where(seen, 2.0, 1.0).tolist()
    yy, xx = np.mgrid[0:H, 0:W]
    masked = np.where((np.hypot(xx - CAMERA.cx, yy - CAMERA.cy) <= 509)[..., None], frame_rgb, 0).astype(np.uint8)
    want = cv2.resize(masked[:, 128:1152], (256, 256), interpolation=cv2.INTER_AREA)
    assert s.image.shape == (256, 256, 3) and np.abs(s.image.astype(int) - want).mean() < 3
