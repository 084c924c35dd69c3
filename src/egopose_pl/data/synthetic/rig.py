"""Head-mounted downward fisheye: lens presets, the mount on the head, world -> camera, pixel density.

Camera frame: OpenCV (x right, y down, z along the optical axis). The camera sits about 2 cm in front
of the nose and looks down at the body; image "down" (+y) points the way the face points, so the
shoulders are at the top of the image, the feet at the bottom, and the wearer's left side appears on
the image's right (a real camera looking back at its wearer, not a mirror).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...camera import KannalaBrandt, pixel_density, synthetic_equidistant_camera, xr_egopose_camera
from .body import rot_y, rot_z

LENSES = ("xr_egopose", "equidistant")
MAX_THETA = math.radians(95.0)  # image circle: 190 degree field of view


def lens_camera(lens: str = "xr_egopose", image_size: int = 368) -> KannalaBrandt:
    """The stored camera: xR-EgoPose Kannala-Brandt 1280x800 cropped 800x800 on the principal point and
    resized to image_size, or an equidistant 1024x1024 190-degree lens resized to image_size."""
    if lens == "xr_egopose":
        return xr_egopose_camera(800, image_size)
    if lens == "equidistant":
        return synthetic_equidistant_camera(1024).resize(image_size, image_size)
    raise ValueError(f"unknown lens {lens!r} (choose from {LENSES})")


def image_circle_theta(camera: KannalaBrandt) -> float:
    """Largest off-axis angle (radians) inside the image circle."""
    return min(MAX_THETA, camera.theta_max)


@dataclass(frozen=True)
class Mount:
    """Camera pose on the head. offset: (3,) metres in the head frame (x left, y up, z forward) from the
    Head joint; pitch: how far the optical axis leans forward (away from the body) from straight down in
    the head frame (radians; nodding the head turns it back toward the chest); yaw, roll: small slips."""

    offset: tuple[float, float, float] = (0.0, 0.05, 0.14)
    pitch: float = math.radians(25.0)
    yaw: float = 0.0
    roll: float = 0.0


def random_mount(rng: np.random.Generator) -> Mount:
    """Nominal mount plus a per-subject headset slip: +-1 cm, +-8 degrees pitch, +-3 degrees yaw/roll."""
    off = np.array([0.0, 0.05, 0.14]) + rng.uniform(-0.01, 0.01, 3)
    return Mount(tuple(map(float, off)), math.radians(25.0 + rng.uniform(-8, 8)),
                 math.radians(rng.uniform(-3, 3)), math.radians(rng.uniform(-3, 3)))


def camera_poses(head_pos: np.ndarray, head_rot: np.ndarray, mount: Mount) -> tuple[np.ndarray, np.ndarray]:
    """Head joint (T, 3) and head frames (T, 3, 3) -> camera centres (T, 3) and camera-to-world rotations
    (T, 3, 3) whose columns are the camera x, y, z axes in the world."""
    b = mount.pitch
    # in the head frame: z = down leaning forward by b, y = forward leaning up, x = y cross z = left
    cam_in_head = np.array([[1.0, 0.0, 0.0], [0.0, math.sin(b), -math.cos(b)], [0.0, math.cos(b), math.sin(b)]])
    slip = rot_y(mount.yaw) @ rot_z(mount.roll)
    R = head_rot @ slip @ cam_in_head
    C = head_pos + np.einsum("tij,j->ti", head_rot, np.asarray(mount.offset))
    return C, R


def world_to_camera(points: np.ndarray, centre: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """(T, N, 3) world points, (T, 3) centres, (T, 3, 3) camera-to-world -> (T, N, 3) camera frame."""
    return np.einsum("tji,tnj->tni", rot, points - centre[:, None, :])


def density_table(camera: KannalaBrandt, pose3d: np.ndarray) -> dict[str, tuple[float, float]]:
    """Per heatmap joint: (median radial, median tangential) px/cm over camera-frame poses (N, 16, 3)
    of the stored camera, counting only joints in front of the lens (theta < 90 degrees)."""
    from ...skeleton import HEATMAP_JOINTS, HEATMAP_TO_POSE

    pts = np.asarray(pose3d, np.float64)[:, HEATMAP_TO_POSE]
    radial, tangential = pixel_density(camera, pts)
    front = pts[..., 2] > 0
    return {name: (float(np.median(radial[front[:, k], k])), float(np.median(tangential[front[:, k], k])))
            for k, name in enumerate(HEATMAP_JOINTS)}
