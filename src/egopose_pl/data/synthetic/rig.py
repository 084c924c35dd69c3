"""Head-mounted downward fisheye: lens presets, the mount on the head, world -> camera, pixel density.

Camera frame: OpenCV (x right, y down, z along the optical axis). The camera sits about 2 cm in front
of the nose and looks down at the body; image "down" (+y) points the way the face points, so the
shoulders are at the top of the image, the feet at the bottom, and the wearer's left side appears on
the image's right (a real camera looking back at its wearer, not a mirror).

Stereo rig (`rig="stereo"`, glasses like UnrealEgo's): two such cameras, `left` (on the wearer's left)
and `right`, STEREO_BASELINE (12 cm) apart on one rigid glasses frame, each oriented as the mono camera.
Device frame (the frame of a stereo sample's pose3d and of its views' extrinsics), fixed to the glasses
frame: origin midway between the two camera centres, x from the left camera toward the right camera (the
wearer's right), y down, z forward (the way the face points): right-handed, an OpenCV camera looking ahead
from the bridge of the nose. The cameras sit at x = -6 / +6 cm, y = z = 0 (stereo_extrinsics). The rig is
symmetric about the device's y-z plane: with M = diag(-1, 1, 1, 1) (x -> -x), M T_left M = T_right for the
camera -> device transforms, so a horizontal image flip that swaps the views (the flipped view's camera
being camera.flip()) and mirrors the device-frame pose is exact. The per-subject slip (random_mount) moves
the whole glasses frame on the head: both cameras keep their extrinsics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...camera import KannalaBrandt, pixel_density, synthetic_equidistant_camera, xr_egopose_camera
from .body import rot_x, rot_y, rot_z

LENSES = ("xr_egopose", "equidistant")
RIGS = ("mono", "stereo")
MAX_THETA = math.radians(95.0)  # image circle: 190 degree field of view
NOMINAL_OFFSET = (0.0, 0.05, 0.14)  # m, head frame: the mount's nominal place (mono camera, stereo device origin)
NOMINAL_PITCH = math.radians(25.0)  # the optical axis' nominal forward lean from straight down
STEREO_BASELINE = 0.12  # m between the stereo cameras' centres
STEREO_VIEWS = ("left", "right")
# the device axes (right, down, forward) as columns in the head frame (left, up, forward); its own inverse
DEVICE_IN_HEAD = np.diag([-1.0, -1.0, 1.0])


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
    """Camera (mono) or glasses (stereo) pose on the head. offset: (3,) metres in the head frame (x left, y up,
    z forward) from the Head joint to the mono camera or the stereo device origin; pitch: how far the optical
    axis leans forward (away from the body) from straight down in the head frame (radians; nodding the head
    turns it back toward the chest; a stereo glasses frame turns by pitch - NOMINAL_PITCH about its x axis);
    yaw, roll: small slips."""

    offset: tuple[float, float, float] = NOMINAL_OFFSET
    pitch: float = NOMINAL_PITCH
    yaw: float = 0.0
    roll: float = 0.0


def random_mount(rng: np.random.Generator) -> Mount:
    """Nominal mount plus a per-subject headset slip: +-1 cm, +-8 degrees pitch, +-3 degrees yaw/roll."""
    off = np.array(NOMINAL_OFFSET) + rng.uniform(-0.01, 0.01, 3)
    return Mount(tuple(map(float, off)), math.radians(25.0 + rng.uniform(-8, 8)),
                 math.radians(rng.uniform(-3, 3)), math.radians(rng.uniform(-3, 3)))


def _camera_in_head(pitch: float) -> np.ndarray:
    """(3, 3) columns: the camera x, y, z axes in the head frame of a mount pitched `pitch` radians."""
    # z = down leaning forward by pitch, y = forward leaning up, x = y cross z = left
    return np.array([[1.0, 0.0, 0.0], [0.0, math.sin(pitch), -math.cos(pitch)],
                     [0.0, math.cos(pitch), math.sin(pitch)]])


def _slip(mount: Mount) -> np.ndarray:
    """(3, 3) the mount's yaw / roll slip, head frame."""
    return rot_y(mount.yaw) @ rot_z(mount.roll)


def _mount_origin(head_pos: np.ndarray, head_rot: np.ndarray, mount: Mount) -> np.ndarray:
    """Head joint (T, 3) and head frames (T, 3, 3) -> the mount's point (T, 3) in the world."""
    return head_pos + np.einsum("tij,j->ti", head_rot, np.asarray(mount.offset))


def camera_poses(head_pos: np.ndarray, head_rot: np.ndarray, mount: Mount) -> tuple[np.ndarray, np.ndarray]:
    """Head joint (T, 3) and head frames (T, 3, 3) -> mono camera centres (T, 3) and camera-to-world rotations
    (T, 3, 3) whose columns are the camera x, y, z axes in the world."""
    R = head_rot @ _slip(mount) @ _camera_in_head(mount.pitch)
    return _mount_origin(head_pos, head_rot, mount), R


def device_poses(head_pos: np.ndarray, head_rot: np.ndarray, mount: Mount) -> tuple[np.ndarray, np.ndarray]:
    """Head joint (T, 3) and head frames (T, 3, 3) -> stereo device origins (T, 3) and device-to-world rotations
    (T, 3, 3) whose columns are the device x, y, z axes in the world (module docstring). A camera fixed on the
    device with stereo_extrinsics gets camera_poses' orientation for the same mount."""
    in_head = _slip(mount) @ rot_x(NOMINAL_PITCH - mount.pitch) @ DEVICE_IN_HEAD
    return _mount_origin(head_pos, head_rot, mount), head_rot @ in_head


def stereo_extrinsics(baseline: float = STEREO_BASELINE) -> dict[str, np.ndarray]:
    """{view: (4, 4) camera -> device} of the glasses' cameras (STEREO_VIEWS), metres: `left` at x = -baseline / 2,
    `right` at x = +baseline / 2, both oriented as the nominal mono mount (mirror images of each other)."""
    out = {}
    for view, side in zip(STEREO_VIEWS, (-0.5, 0.5)):
        m = np.eye(4)
        m[:3, :3] = DEVICE_IN_HEAD.T @ _camera_in_head(NOMINAL_PITCH)
        m[0, 3] = side * baseline
        out[view] = m
    return out


def view_poses(origin: np.ndarray, rot: np.ndarray, extrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Device origins (T, 3), device-to-world rotations (T, 3, 3) and one camera's (4, 4) camera -> device ->
    that camera's centres (T, 3) and camera-to-world rotations (T, 3, 3)."""
    return origin + rot @ extrinsics[:3, 3], rot @ extrinsics[:3, :3]


def world_to_camera(points: np.ndarray, centre: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """(T, N, 3) world points, (T, 3) centres, (T, 3, 3) camera-to-world -> (T, N, 3) camera frame (or the
    device frame, given device origins and device-to-world rotations)."""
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
