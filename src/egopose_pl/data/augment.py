"""Training augmentation that keeps image, 2D labels, 3D labels and the camera consistent.

Every geometric step updates the camera with its `camera.py` method and the image with the matching
`*_affine`; all steps compose into ONE 2x3 affine for a single `cv2.warpAffine`. The 3D labels (camera
frame) get the matching 3x3 linear map (Rz for rotations, x -> -x for flips) and flips swap left/right
joints (skeleton.FLIP_PERM / HEATMAP_FLIP_PERM). Stored heatmaps (a sample's heatmaps.npy) take the same
affine expressed in heatmap cells (`Geometry.warp_heatmaps`), so every profile applies to them too.

Profiles (`PROFILES`, named by a training source's `augmentation`):
- fisheye: rotation about the principal point, horizontal flip, zoom as a focal change; no translations
  (the principal point stays where the lens put it). Flip is only exact on a crop centred on the
  principal point (how the recipes store fisheye images). Photometric, black area kept black.
- topdown (front-facing 2D crops): scale and rotation about the image centre, flip. The camera follows
  exactly (zoom + rotation about the principal point + a shift of the principal point), so a pinhole
  source with 3D stays consistent too. Photometric.
- none: nothing (the stored image is only resized to the model input).
A lens that cannot be rotated consistently (fx != fy, or tangential distortion such as Human3.6M's)
gets no rotation; the other parts still apply.

A multi-view (stereo) sample (RigGeometry, rig_geometry): each view gets its profile's steps but the flip on
its own draws (its camera frame turns with them: the 3D stays in the device frame and the view's extrinsics
take the inverse turn); the flip mirrors the whole rig at once, with the profile's probability: every view's
image and 2D, the device-frame 3D and the extrinsics about the rig's mirror plane (the perpendicular bisector
plane of the two camera centres), the two views swapped (the mirrored left image is a right view) and the
left / right joints swapped in 2D and 3D.

Photometric (OpenCV): tone (brightness and gamma as a lookup table), tint (white balance, hue, saturation
as a colour matrix), noise, blur, JPEG, with the black image-circle of a fisheye image re-applied
afterwards (pixels that were black stay black). The image stays uint8 (H, W, 3); the loaders deliver it
as a (3, H, W) channels-last view and normalisation happens on the device.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import cv2
import numpy as np

from ..camera import Camera, bisector_reflection, to_camera_frame, transform_points
from ..skeleton import FLIP_PERM, HEATMAP_FLIP_PERM
from .heatmaps import grid_affine


@dataclass(frozen=True)
class FisheyeAugment:
    """Lens-consistent geometry. Each part happens with its probability; angles in degrees."""

    rotate_prob: float = 0.5
    max_rotate_deg: float = 20.0
    flip_prob: float = 0.5
    zoom_prob: float = 0.5
    zoom_range: tuple[float, float] = (0.9, 1.1)  # focal-length factor; keep within ~+-10%


@dataclass(frozen=True)
class TopdownAugment:
    """Person-crop geometry about the image centre."""

    scale_prob: float = 0.5
    scale_range: tuple[float, float] = (0.75, 1.25)
    rotate_prob: float = 0.5
    max_rotate_deg: float = 30.0
    flip_prob: float = 0.5


@dataclass(frozen=True)
class PhotometricAugment:
    """Colour, noise, blur and JPEG on the (H, W, 3) uint8 RGB image; each part with its own
    probability (0 turns it off), in this order:

    - tone (color_prob): brightness gain and gamma, one lookup table for all channels;
    - tint (tint_prob): per-channel gain (white balance), hue rotation about the grey axis and a
      saturation factor that keeps luma, as one 3x3 colour matrix;
    - noise, blur, JPEG re-compression (changes that keep every label valid).
    Tone and tint map black to black; after noise, blur or JPEG the black area of a fisheye frame (outside
    the image circle, warp borders) is re-applied.
    """

    color_prob: float = 0.8
    brightness: float = 0.2  # gain in [1 - b, 1 + b]
    gamma: tuple[float, float] = (0.8, 1.25)
    tint_prob: float = 0.3
    channel_gain: float = 0.05  # per-channel gain in [1 - c, 1 + c]
    hue_deg: float = 10.0  # rotation about the grey axis in [-h, h] degrees
    saturation: tuple[float, float] = (0.8, 1.2)  # factor; 0 is grey, 1 unchanged
    noise_prob: float = 0.1
    noise_std: tuple[float, float] = (0.01, 0.03)  # fraction of 255
    blur_prob: float = 0.1
    jpeg_prob: float = 0.1
    jpeg_quality: tuple[int, int] = (60, 95)
    keep_black_mask: bool = True  # fisheye: pixels black before stay black after


@dataclass(frozen=True)
class AugmentConfig:
    """Each profile's settings, and `albumentations`: pixel-level albumentations transforms applied after the
    built-in photometric set (`pixel_transforms`; refused at construction when one is geometric)."""

    fisheye: FisheyeAugment = field(default_factory=FisheyeAugment)
    topdown: TopdownAugment = field(default_factory=TopdownAugment)
    photometric: PhotometricAugment = field(default_factory=PhotometricAugment)
    albumentations: tuple[dict[str, Any], ...] = ()

    def __post_init__(self):
        object.__setattr__(self, "albumentations", tuple(self.albumentations))
        pixel_transforms(self.albumentations)  # a wrong or geometric transform fails here, at configuration time


ALBUMENTATIONS_KEY = "data.augment.albumentations"


def pixel_transforms(specs: Sequence[Mapping[str, Any]]) -> list:
    """albumentations transforms from config entries, each `{class_path: albumentations.CLAHE, init_args:
    {p: 0.2}}` or albumentations' own serialised form (`A.to_dict(t)`, or its inner `{__class_fullname__: ...}`).
    Only pixel-level ones (ImageOnlyTransform, also inside Compose / OneOf / SomeOf): a geometric transform
    would move the pixels without moving the 2D / 3D labels and the lens. ValueError naming the entry."""
    if not specs:
        return []
    import importlib
    import os

    os.environ.setdefault("NO_ALBUMENTATIONS_UPDATE", "1")  # no PyPI query at import, in every worker
    import albumentations as A

    out = []
    for i, spec in enumerate(specs):
        where = f"{ALBUMENTATIONS_KEY}[{i}]"
        if not isinstance(spec, Mapping):
            raise ValueError(f"{where}: expected a mapping (class_path / init_args, or albumentations' serialised "
                             f"form), got {spec!r}")
        try:
            if "class_path" in spec:
                module, _, name = str(spec["class_path"]).rpartition(".")
                cls = getattr(importlib.import_module(module or "albumentations"), name)
                if not (isinstance(cls, type) and issubclass(cls, A.BasicTransform)):
                    raise ValueError(f"{spec['class_path']} is not an albumentations transform")
                transform = cls(**dict(spec.get("init_args") or {}))
            else:
                transform = A.from_dict(dict(spec) if "transform" in spec else {"transform": dict(spec)})
        except (ImportError, AttributeError, TypeError, ValueError, KeyError) as e:
            raise ValueError(f"{where}: cannot build {dict(spec)}: {e}") from None
        for leaf in _leaves(transform):
            if not isinstance(leaf, A.ImageOnlyTransform):
                kind = "a geometric (DualTransform)" if isinstance(leaf, A.DualTransform) else "not a pixel-level"
                raise ValueError(
                    f"{where}: {type(leaf).__name__} is {kind} transform: it would move the pixels without moving "
                    "the 2D / 3D labels and the lens (camera), so a fisheye sample's 3D would no longer project onto "
                    "its 2D; only pixel-level transforms (albumentations.ImageOnlyTransform) apply here. Lens-"
                    "consistent geometry is data.augment.fisheye / data.augment.topdown")
            _probe(leaf, where)
        out.append(transform)
    return out


PROBE_IMAGE = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)  # an RGB uint8 frame


def _probe(leaf, where: str) -> None:
    """Apply `leaf` (always, p = 1) to an RGB uint8 image: ValueError naming the entry unless it returns one of the
    same dtype and shape (ToFloat, Normalize and resizes would fail at the first sample they fire on, hours in)."""
    import copy

    probe = copy.deepcopy(leaf)
    probe.p = 1.0
    try:
        image = probe(image=PROBE_IMAGE.copy())["image"]
    except Exception as e:  # the transform's own error, named with the entry
        raise ValueError(f"{where}: {type(leaf).__name__} fails on an RGB uint8 image: {e}") from None
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.shape != PROBE_IMAGE.shape:
        got = f"{image.dtype} {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
        raise ValueError(f"{where}: {type(leaf).__name__} turns an RGB uint8 image of {PROBE_IMAGE.shape} into {got}: "
                         "only transforms that keep the image's dtype and shape apply here")


def _leaves(transform) -> list:
    """The transforms inside an albumentations Compose / OneOf / SomeOf (the transform itself otherwise)."""
    inner = getattr(transform, "transforms", None)
    return [transform] if inner is None else [leaf for t in inner for leaf in _leaves(t)]


_MIRROR_X = np.diag([-1.0, 1.0, 1.0])  # x -> -x in camera-frame 3D
_LAST_ROW = np.array([[0.0, 0.0, 1.0]])  # completes a 2x3 affine to 3x3


@dataclass
class Geometry:
    """Labels moving with the image: camera, kp2d (15, 3) px + visibility, pose3d (16, 3) metres
    camera frame (absolute) or None, pose3d_mask (16,) bool or None; `affine` (3, 3) maps stored-image
    pixels to current pixels and `linear3d` (3, 3) maps stored 3D to current 3D (flips not yet swapped:
    `flipped` says whether an odd number of flips happened; `resampled` whether any step other than a
    flip happened)."""

    camera: Camera
    kp2d: np.ndarray
    pose3d: np.ndarray | None = None
    pose3d_mask: np.ndarray | None = None
    affine: np.ndarray = field(default_factory=lambda: np.eye(3))
    linear3d: np.ndarray = field(default_factory=lambda: np.eye(3))
    flipped: bool = False
    resampled: bool = False

    def _image_op(self, affine2x3: np.ndarray, camera: Camera, linear3d: np.ndarray | None = None,
                  mirror: bool = False) -> None:
        self.affine = np.concatenate([affine2x3, _LAST_ROW]) @ self.affine
        self.camera = camera
        if linear3d is not None:
            self.linear3d = linear3d @ self.linear3d
        self.resampled = self.resampled or not mirror

    # -- steps, each one camera method and its *_affine twin -------------------------------------
    def resize(self, width: int, height: int) -> None:
        self._image_op(self.camera.resize_affine(width, height), self.camera.resize(width, height))

    def zoom(self, scale: float) -> None:
        """About the principal point: focal lengths times `scale`, 3D unchanged."""
        self._image_op(self.camera.zoom_affine(scale), self.camera.zoom(scale))

    def rotate(self, angle: float) -> None:
        """Counter-clockwise on screen by `angle` radians about the principal point."""
        camera, rot = self.camera.rotate(angle)
        self._image_op(self.camera.rotate_affine(angle), camera, rot)

    def flip(self) -> None:
        """Horizontal mirror: u -> W - 1 - u, x -> -x in 3D, left/right swapped (at `finish`)."""
        self._image_op(self.camera.flip_affine(), self.camera.flip(), _MIRROR_X, mirror=True)
        self.flipped = not self.flipped

    def shift(self, dx: float, dy: float) -> None:
        """Translate the image by (dx, dy) px: the principal point moves with it (a crop at -dx, -dy)."""
        cam = self.camera
        self._image_op(np.array([[1.0, 0, dx], [0, 1.0, dy]]), cam.crop(-dx, -dy, cam.width, cam.height))

    def about_point(self, centre: tuple[float, float], scale: float = 1.0, angle: float = 0.0) -> None:
        """Scale and rotate about an image point (not the principal point): zoom and rotation about the
        principal point followed by the shift that brings `centre` back to itself."""
        before = self.affine.copy()
        if scale != 1.0:
            self.zoom(scale)
        if angle != 0.0:
            self.rotate(angle)
        step = self.affine @ np.linalg.inv(before)
        moved = step[:2, :2] @ np.asarray(centre) + step[:2, 2]
        self.shift(centre[0] - moved[0], centre[1] - moved[1])

    # -- results ---------------------------------------------------------------------------------
    def labels(self) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """kp2d (15, 3) in current pixels, pose3d (16, 3) and pose3d_mask (16,) after all steps."""
        kp = self.kp2d.astype(np.float64).copy()
        kp[:, :2] = kp[:, :2] @ self.affine[:2, :2].T + self.affine[:2, 2]
        pose, mask = self.pose3d, self.pose3d_mask
        if pose is not None:
            pose = pose.astype(np.float64) @ self.linear3d.T
        if self.flipped:
            kp = kp[HEATMAP_FLIP_PERM]
            pose = None if pose is None else pose[FLIP_PERM]
            mask = None if mask is None else mask[FLIP_PERM]
        kp[kp[:, 2] == 0, :2] = 0.0  # unlabelled joints stay at the origin
        return kp.astype(np.float32), None if pose is None else pose.astype(np.float32), mask

    def warp(self, image: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The stored image through every step at once: (H, W, 3) uint8 of the current camera's size,
        written into `out` when given (an (H, W, 3) uint8 array of that size, else OpenCV would write a new
        one). No steps: the image itself (copied into `out`); a mirror only: cv2.flip (the same pixels as
        the warp, 30x cheaper)."""
        h, w = self.camera.height, self.camera.width
        if not self.resampled and image.shape[:2] == (h, w):
            if self.flipped:  # an odd number of mirrors and nothing else: the affine is one mirror
                return cv2.flip(image, 1, dst=out)
            if out is None:
                return image
            out[...] = image
            return out
        return cv2.warpAffine(image, self.affine[:2], (w, h), dst=out, flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def warp_heatmaps(self, maps: np.ndarray, stored_size: tuple[int, int], out: np.ndarray) -> np.ndarray:
        """Stored heatmaps (K, h, h), grid over the stored W x H image (`stored_size`; cell j centred at stored
        px (j + 0.5) * W / h - 0.5), through every step at once -> `out` (K, h', h') float32 on the current
        image's grid (the same convention): the affine of `warp` expressed in cells, one cv2.warpAffine of
        the K channels (bilinear, zero outside); a flip also swaps the left/right maps (HEATMAP_FLIP_PERM).
        Where that affine is the identity (a resize, no augmentation) the maps are copied."""
        h, h_out = maps.shape[-1], out.shape[-1]
        cells = np.linalg.inv(grid_affine(h_out, self.camera.width, self.camera.height)) @ self.affine \
            @ grid_affine(h, *stored_size)
        order = HEATMAP_FLIP_PERM if self.flipped else np.arange(len(maps))
        if h == h_out and np.allclose(cells, np.eye(3), atol=1e-9):
            out[...] = maps[order]
            return out
        warped = cv2.warpAffine(np.ascontiguousarray(maps.transpose(1, 2, 0), dtype=np.float32), cells[:2],
                                (h_out, h_out), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        out[...] = warped.reshape(h_out, h_out, -1).transpose(2, 0, 1)[order]
        return out


def _chance(rng: np.random.Generator, p: float) -> bool:
    return p > 0 and rng.random() < p


def can_rotate(camera: Camera) -> bool:
    """Whether the lens is radially symmetric enough (fx ~ fy, no tangential distortion) to rotate."""
    try:
        camera.rotate(0.0)
    except ValueError:
        return False
    return True


def fisheye_geometry(geo: Geometry, cfg: FisheyeAugment, rng: np.random.Generator, flip: bool = True) -> None:
    """Zoom, rotation and flip about the principal point, each with its probability (flip=False: no flip step;
    a multi-view sample flips all its views at once, RigGeometry.flip)."""
    if _chance(rng, cfg.zoom_prob):
        geo.zoom(float(rng.uniform(*cfg.zoom_range)))
    if _chance(rng, cfg.rotate_prob) and can_rotate(geo.camera):
        geo.rotate(math.radians(float(rng.uniform(-cfg.max_rotate_deg, cfg.max_rotate_deg))))
    if flip and _chance(rng, cfg.flip_prob):
        geo.flip()


def topdown_geometry(geo: Geometry, cfg: TopdownAugment, rng: np.random.Generator, flip: bool = True) -> None:
    """Scale and rotation about the image centre, then flip, each with its probability (flip=False: no flip
    step, as fisheye_geometry)."""
    scale = float(rng.uniform(*cfg.scale_range)) if _chance(rng, cfg.scale_prob) else 1.0
    angle = math.radians(float(rng.uniform(-cfg.max_rotate_deg, cfg.max_rotate_deg))) \
        if _chance(rng, cfg.rotate_prob) and can_rotate(geo.camera) else 0.0
    if scale != 1.0 or angle != 0.0:
        cam = geo.camera
        geo.about_point(((cam.width - 1) / 2, (cam.height - 1) / 2), scale, angle)
    if flip and _chance(rng, cfg.flip_prob):
        geo.flip()


ProfileName = Literal["fisheye", "topdown", "none"]


@dataclass(frozen=True)
class Profile:
    """One augmentation profile: `geometry(geo, augment, rng, flip=True)` (None: no geometric step) with its
    settings from the AugmentConfig (flip=False leaves its flip out), `flip_prob(augment)` that flip's
    probability (a multi-view sample's one flip of the whole rig), whether the photometric part runs, and
    whether it keeps the black area black (the outside of a fisheye image circle)."""

    geometry: Callable[..., None] | None
    photometric: bool
    keep_black: bool
    flip_prob: Callable[[AugmentConfig], float] | None = None


PROFILES: dict[ProfileName, Profile] = {
    "fisheye": Profile(lambda geo, augment, rng, flip=True: fisheye_geometry(geo, augment.fisheye, rng, flip),
                       photometric=True, keep_black=True, flip_prob=lambda augment: augment.fisheye.flip_prob),
    "topdown": Profile(lambda geo, augment, rng, flip=True: topdown_geometry(geo, augment.topdown, rng, flip),
                       photometric=True, keep_black=False, flip_prob=lambda augment: augment.topdown.flip_prob),
    "none": Profile(None, photometric=False, keep_black=False),
}


@dataclass
class RigGeometry:
    """A multi-view sample's labels moving with its views' images: `views` {view: Geometry} in the sample's view
    order (each the view's camera and kp2d, with the device-frame pose moved into that camera: its steps turn
    that camera's frame, never the device frame), `extrinsics` {view: (4, 4)} the stored camera -> device
    transforms (metres), pose3d (16, 3) metres device frame (absolute) or None, pose3d_mask (16,) bool or None;
    `mirror` (4, 4) the device-frame reflection applied so far (identity: none), `flipped` whether an odd number
    of flips happened (the two views then fill each other's slot)."""

    views: dict[str, Geometry]
    extrinsics: dict[str, np.ndarray]
    pose3d: np.ndarray | None = None
    pose3d_mask: np.ndarray | None = None
    mirror: np.ndarray = field(default_factory=lambda: np.eye(4))
    flipped: bool = False

    @classmethod
    def of(cls, cameras: Mapping[str, Camera], kp2d: Mapping[str, np.ndarray], extrinsics: Mapping[str, np.ndarray],
           pose3d: np.ndarray | None = None, pose3d_mask: np.ndarray | None = None) -> RigGeometry:
        """The rig of {view: stored camera} (in that order), {view: kp2d (15, 3)}, {view: (4, 4) camera -> device}
        and the device-frame pose3d (16, 3) / pose3d_mask (16,) (or None)."""
        stored = {name: np.asarray(extrinsics[name], np.float64) for name in cameras}
        pose = None if pose3d is None else np.asarray(pose3d, np.float64)
        views = {name: Geometry(camera, kp2d[name],
                                None if pose is None else to_camera_frame(stored[name], pose),
                                pose3d_mask) for name, camera in cameras.items()}
        return cls(views, stored, pose3d, pose3d_mask)

    def flip(self) -> None:
        """Horizontal mirror of the rig: every view's image and 2D (Geometry.flip), the device frame reflected
        about the perpendicular bisector plane of the two camera centres (camera.bisector_reflection: a flip
        keeps the pair of centres, so the plane is the stored one; a symmetric rig's extrinsics come out as
        stored), the views swapped, left / right joints swapped (at `slots` / `pose`). ValueError unless the
        sample has 2 views."""
        names = list(self.views)
        if len(names) != 2:
            raise ValueError(f"a horizontal flip swaps the two views of a stereo rig; this sample has {len(names)} "
                             f"({', '.join(names)})")
        self.mirror = bisector_reflection(*(self.extrinsics[n][:3, 3] for n in names)) @ self.mirror
        for geo in self.views.values():
            geo.flip()
        self.flipped = not self.flipped

    def slots(self) -> list[tuple[str, Geometry, np.ndarray]]:
        """Per slot (the sample's view order): the view whose image and labels fill it (the other one after a
        flip), its Geometry, and the slot's (4, 4) camera -> device extrinsics after every step:
        mirror @ stored @ inverse(linear3d) (the view's steps turned its camera frame by linear3d)."""
        names = list(self.views)
        out = []
        for name in names[::-1] if self.flipped else names:
            geo = self.views[name]
            undo = np.eye(4)
            undo[:3, :3] = np.linalg.inv(geo.linear3d)
            out.append((name, geo, self.mirror @ self.extrinsics[name] @ undo))
        return out

    def pose(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        """pose3d (16, 3) float32 metres, device frame, and pose3d_mask (16,) after every step: reflected by
        `mirror`, left / right joints swapped after a flip (None where absent)."""
        pose, mask = self.pose3d, self.pose3d_mask
        if pose is not None:
            pose = transform_points(self.mirror, np.asarray(pose, np.float64)).astype(np.float32)
        if self.flipped:
            pose = None if pose is None else pose[FLIP_PERM]
            mask = None if mask is None else mask[FLIP_PERM]
        return pose, mask


def rig_geometry(rig: RigGeometry, profile: Profile, augment: AugmentConfig, rng: np.random.Generator) -> None:
    """A profile's geometry on a multi-view sample: each view's steps but the flip on its own draws (view order),
    then one flip of the whole rig with the profile's flip probability."""
    if profile.geometry is None:
        return
    for geo in rig.views.values():
        profile.geometry(geo, augment, rng, flip=False)
    if _chance(rng, profile.flip_prob(augment)):
        rig.flip()


LUMA = np.array([0.299, 0.587, 0.114])  # Rec. 601 weights of R, G, B
NOISE_BANK_SCALE = 32.0  # noise bank levels per standard deviation (uint8 around 128, clipped at 4 sigma)


_GREY_AXIS = np.full(3, 1 / math.sqrt(3))
_GREY_CROSS = np.cross(np.eye(3), _GREY_AXIS)  # K with K v = u x v (u: the grey axis)
_GREY_OUTER = np.outer(_GREY_AXIS, _GREY_AXIS)
_LUMA_ROWS = np.tile(LUMA, (3, 1))
_LEVELS = np.linspace(0.0, 1.0, 256)  # v / 255 for every uint8 value


def tint_matrix(gains: np.ndarray, hue_rad: float, saturation: float) -> np.ndarray:
    """(3, 3) RGB colour matrix: diag(gains) @ saturation (about the luma grey) @ hue rotation (about the
    grey axis (1, 1, 1), Rodrigues). Linear, so black stays black; gains 1, hue 0, saturation 1 give the
    identity."""
    c = math.cos(hue_rad)
    hue = c * np.eye(3) + math.sin(hue_rad) * _GREY_CROSS + (1 - c) * _GREY_OUTER
    sat = saturation * np.eye(3) + (1 - saturation) * _LUMA_ROWS
    return np.asarray(gains)[:, None] * (sat @ hue)


# augment_on: device (data/device_augment.py): one image's photometric draw as a vector of DEVICE_PARAMS float32,
# each part's slots holding its parameters, or the identity where it did not happen; JPEG has no slot (it is not
# applied on the device); KEEP_BLACK_SLOT is 1 where the black area is re-applied afterwards
DEVICE_SLOTS = {"tone": slice(0, 2), "tint": slice(2, 11), "noise": slice(11, 14), "blur": slice(14, 16)}
KEEP_BLACK_SLOT = 16
DEVICE_PARAMS = 17
DEVICE_IDENTITY = np.array([1.0, 1.0, *np.eye(3).ravel(), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], np.float32)


class Photometric:
    """Photometric augmentation in OpenCV: which parts happen comes from the Generator given to each
    call, the parts' own parameters from a Generator seeded by `seed`. Then the configured albumentations
    transforms (`albumentations`: AugmentConfig.albumentations entries), one albumentations Compose seeded
    by `seed` that draws their probabilities and parameters itself.

    __call__(image (H, W, 3) uint8 RGB, rng, keep_black) changes the image in place; `device_params` makes the
    same draws for the device path and returns them instead.
    """

    def __init__(self, cfg: PhotometricAugment, seed: int | None = None,
                 albumentations: Sequence[Mapping[str, Any]] = ()):
        self.cfg = cfg
        self.params = np.random.default_rng(seed)
        extra = pixel_transforms(albumentations)
        if extra:
            import albumentations as A

            self.extra = A.Compose(extra, seed=seed, strict=True)
        else:
            self.extra = None
        # (probability, name, draw(h, w) -> parameters, apply(image, parameters), whether it can lift black
        # pixels: then the black area is re-applied)
        self.parts = [part for part in (
            (cfg.color_prob, "tone", self._draw_tone, self._tone, False),
            (cfg.tint_prob, "tint", self._draw_tint, self._tint, False),
            (cfg.noise_prob, "noise", self._draw_noise, self._noise, True),
            (cfg.blur_prob, "blur", self._draw_blur, self._blur, True),
            (cfg.jpeg_prob, "jpeg", self._draw_jpeg, self._jpeg, True)) if part[0] > 0]
        self._noise_banks: dict[tuple[int, int], np.ndarray] = {}

    # -- the parts: draw(h, w) -> parameters (from self.params); apply(image, parameters) changes the (H, W, 3)
    # uint8 RGB image in place ------------------------------------------------------------------------------
    def _draw_tone(self, h: int, w: int) -> tuple[float, float]:
        cfg, r = self.cfg, self.params
        return r.uniform(1 - cfg.brightness, 1 + cfg.brightness), r.uniform(*cfg.gamma)

    def _tone(self, image: np.ndarray, params: tuple[float, float]) -> None:
        """v -> gain * 255 * (v / 255) ** gamma, rounded and clipped, the same table for every channel."""
        gain, gamma = params
        table = np.clip(gain * 255.0 * _LEVELS ** gamma + 0.5, 0, 255).astype(np.uint8)
        cv2.LUT(image, table, dst=image)

    def _draw_tint(self, h: int, w: int) -> np.ndarray:
        """The (9,) row-major colour matrix of tint_matrix (float32)."""
        cfg, r = self.cfg, self.params
        matrix = tint_matrix(r.uniform(1 - cfg.channel_gain, 1 + cfg.channel_gain, 3),
                             math.radians(r.uniform(-cfg.hue_deg, cfg.hue_deg)), r.uniform(*cfg.saturation))
        return matrix.astype(np.float32).ravel()

    def _tint(self, image: np.ndarray, matrix: np.ndarray) -> None:
        """Per-channel gain, hue rotation and saturation as one colour matrix (cv2.transform, saturating)."""
        cv2.transform(image, matrix.reshape(3, 3), dst=image)

    def _noise_bank(self, h: int, w: int) -> np.ndarray:
        """(2h, 2w, 3) uint8: 128 + NOISE_BANK_SCALE * Gaussian noise drawn at half resolution and
        upsampled, made once per image size; each call adds a randomly placed (h, w) window of it."""
        if (h, w) not in self._noise_banks:
            noise = self.params.standard_normal((h, w, 3), dtype=np.float32)
            noise = np.clip(128 + NOISE_BANK_SCALE * noise + 0.5, 0, 255).astype(np.uint8)
            self._noise_banks[(h, w)] = cv2.resize(noise, (2 * w, 2 * h), interpolation=cv2.INTER_LINEAR)
        return self._noise_banks[(h, w)]

    def _draw_noise(self, h: int, w: int) -> tuple[float, int, int]:
        """(std in grey levels, window row, window column); the bank of this size is made on first use (the
        device path makes it too: its draws stay the host path's)."""
        y, x = int(self.params.integers(h + 1)), int(self.params.integers(w + 1))
        std = 255.0 * self.params.uniform(*self.cfg.noise_std)
        self._noise_bank(h, w)
        return std, y, x

    def _noise(self, image: np.ndarray, params: tuple[float, int, int]) -> None:
        """Additive Gaussian noise, std a fraction of 255 (a window of the noise bank, scaled)."""
        (h, w), (std, y, x) = image.shape[:2], params
        scale = std / NOISE_BANK_SCALE
        cv2.addWeighted(image, 1.0, self._noise_bank(h, w)[y:y + h, x:x + w], scale, -128.0 * scale, dst=image,
                        dtype=cv2.CV_8U)

    def _draw_blur(self, h: int, w: int) -> tuple[int, float]:
        """(kernel size 3 or 5, sigma 0.3..1.2 px)."""
        return 3 + 2 * int(self.params.integers(2)), float(self.params.uniform(0.3, 1.2))

    def _blur(self, image: np.ndarray, params: tuple[int, float]) -> None:
        """Gaussian blur."""
        k, sigma = params
        cv2.GaussianBlur(image, (k, k), sigma, dst=image)

    def _draw_jpeg(self, h: int, w: int) -> int:
        lo, hi = self.cfg.jpeg_quality
        return int(self.params.integers(lo, hi + 1))

    def _jpeg(self, image: np.ndarray, quality: int) -> None:
        """JPEG re-compression (encode + decode) at a quality drawn from jpeg_quality."""
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
        if ok:
            cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB, dst=image)

    def _chosen(self, rng: np.random.Generator, h: int, w: int) -> list[tuple[str, Callable, Any, bool]]:
        """The parts that happen (drawn from `rng`) on an h x w image, in order: (name, apply, parameters, lifts)."""
        return [(name, apply, draw(h, w), lifts) for p, name, draw, apply, lifts in self.parts if _chance(rng, p)]

    def _masks(self, chosen: list, keep_black: bool) -> bool:
        """Whether the black area is re-applied after the `chosen` parts (and the albumentations transforms)."""
        return keep_black and self.cfg.keep_black_mask and (self.extra is not None or any(c[3] for c in chosen))

    def __call__(self, image: np.ndarray, rng: np.random.Generator, keep_black: bool = False) -> np.ndarray:
        """Change the (H, W, 3) uint8 image in place (and return it). keep_black: pixels black before
        (every channel <= 3: the area outside a fisheye image circle, warp borders) are black after, also
        after the albumentations transforms."""
        chosen = self._chosen(rng, *image.shape[:2])
        black = cv2.inRange(image, (0, 0, 0), (3, 3, 3)) if self._masks(chosen, keep_black) else None
        for _, apply, params, _ in chosen:
            apply(image, params)
        if self.extra is not None:
            out = self.extra(image=image)["image"]
            if out.shape != image.shape or out.dtype != image.dtype:
                raise ValueError(f"{ALBUMENTATIONS_KEY} made {out.dtype} {out.shape} of a uint8 {image.shape} image: "
                                 "only transforms that keep a uint8 image's size apply")
            if out is not image:
                image[...] = out
        if black is not None:  # 255 where every channel was <= 3: those pixels go back to 0 (saturating)
            cv2.subtract(image, (255, 255, 255, 0), dst=image, mask=black)
        return image

    def device_params(self, rng: np.random.Generator, size: int, keep_black: bool = False) -> np.ndarray:
        """The draws __call__ makes on a size x size image, as the (DEVICE_PARAMS,) float32 vector of the device
        path (DEVICE_SLOTS; a JPEG draw is made and dropped). ValueError with albumentations transforms (they
        run on the host only)."""
        if self.extra is not None:
            raise ValueError(f"{ALBUMENTATIONS_KEY} runs on the host only (augment_on: host)")
        out = DEVICE_IDENTITY.copy()
        chosen = self._chosen(rng, size, size)
        for name, _, params, _ in chosen:
            if name in DEVICE_SLOTS:
                out[DEVICE_SLOTS[name]] = params
        out[KEEP_BLACK_SLOT] = self._masks(chosen, keep_black)
        return out
