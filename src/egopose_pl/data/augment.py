"""Training augmentation that keeps image, 2D labels, 3D labels and the camera consistent.

Every geometric step updates the camera with its `camera.py` method and the image with the matching
`*_affine`; all steps compose into ONE 2x3 affine for a single `cv2.warpAffine`. The 3D labels (camera
frame) get the matching 3x3 linear map (Rz for rotations, x -> -x for flips) and flips swap left/right
joints (skeleton.FLIP_PERM / HEATMAP_FLIP_PERM).

Profiles (reference/geometry-and-augmentation.md):
- fisheye: rotation about the principal point, horizontal flip, zoom as a focal change; no translations
  (the principal point stays where the lens put it). Flip is only exact on a crop centred on the
  principal point (how the recipes store fisheye images).
- topdown (front-facing 2D crops): scale and rotation about the image centre, flip. The camera follows
  exactly (zoom + rotation about the principal point + a shift of the principal point), so a pinhole
  source with 3D stays consistent too.
- A lens that cannot be rotated consistently (fx != fy, or tangential distortion such as Human3.6M's)
  gets no rotation; the other parts still apply.
- photometric (OpenCV): colour (gain, per-channel gain, gamma as a lookup table), hue / saturation,
  noise, blur, JPEG, with the black image-circle of a fisheye image re-applied afterwards (pixels that
  were black stay black). The image stays uint8; normalisation happens on the device.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..camera import Camera
from ..skeleton import FLIP_PERM, HEATMAP_FLIP_PERM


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
    """Colour, noise, blur and JPEG; each with its own probability (0 turns it off).

    The colour part (brightness gain, per-channel gain, gamma) is a per-channel uint8 lookup table
    applied while the image is laid out channel-first (no extra pass) and maps black to black. The rest
    (OpenCV: hue/saturation shift, Gaussian noise, Gaussian blur, JPEG re-compression, the safe set of
    reference/geometry-and-augmentation.md) is followed by re-applying the black area of a fisheye frame.
    """

    color_prob: float = 0.8
    brightness: float = 0.2  # gain in [1 - b, 1 + b]
    channel_gain: float = 0.05  # extra per-channel gain in [1 - c, 1 + c]
    gamma: tuple[float, float] = (0.8, 1.25)
    hsv_prob: float = 0.1
    hue_shift: float = 5.0  # OpenCV hue units (degrees / 2)
    saturation_shift: float = 20.0
    noise_prob: float = 0.1
    noise_std: tuple[float, float] = (0.01, 0.03)  # fraction of 255
    blur_prob: float = 0.1
    jpeg_prob: float = 0.1
    jpeg_quality: tuple[int, int] = (60, 95)
    keep_black_mask: bool = True  # fisheye: pixels black before stay black after


@dataclass(frozen=True)
class AugmentConfig:
    fisheye: FisheyeAugment = field(default_factory=FisheyeAugment)
    topdown: TopdownAugment = field(default_factory=TopdownAugment)
    photometric: PhotometricAugment = field(default_factory=PhotometricAugment)


@dataclass
class Geometry:
    """Labels moving with the image: camera, kp2d (15, 3) px + visibility, pose3d (16, 3) metres
    camera frame (absolute) or None, pose3d_mask (16,) bool or None; `affine` (3, 3) maps stored-image
    pixels to current pixels and `linear3d` (3, 3) maps stored 3D to current 3D (flips not yet swapped:
    `flipped` says whether an odd number of flips happened)."""

    camera: Camera
    kp2d: np.ndarray
    pose3d: np.ndarray | None = None
    pose3d_mask: np.ndarray | None = None
    affine: np.ndarray = field(default_factory=lambda: np.eye(3))
    linear3d: np.ndarray = field(default_factory=lambda: np.eye(3))
    flipped: bool = False

    def _image_op(self, affine2x3: np.ndarray, camera: Camera, linear3d: np.ndarray | None = None) -> None:
        self.affine = np.vstack([affine2x3, [0.0, 0.0, 1.0]]) @ self.affine
        self.camera = camera
        if linear3d is not None:
            self.linear3d = linear3d @ self.linear3d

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
        self._image_op(self.camera.flip_affine(), self.camera.flip(), np.diag([-1.0, 1.0, 1.0]))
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

    def warp(self, image: np.ndarray) -> np.ndarray:
        """The stored image through every step at once: (H, W, 3) uint8 of the current camera's size."""
        if np.allclose(self.affine, np.eye(3)) and image.shape[:2] == (self.camera.height, self.camera.width):
            return image
        return cv2.warpAffine(image, self.affine[:2], (self.camera.width, self.camera.height),
                              flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _chance(rng: np.random.Generator, p: float) -> bool:
    return p > 0 and rng.random() < p


def can_rotate(camera: Camera) -> bool:
    """Whether the lens is radially symmetric enough (fx ~ fy, no tangential distortion) to rotate."""
    try:
        camera.rotate(0.0)
    except ValueError:
        return False
    return True


def fisheye_geometry(geo: Geometry, cfg: FisheyeAugment, rng: np.random.Generator) -> None:
    """Zoom, rotation and flip about the principal point, each with its probability."""
    if _chance(rng, cfg.zoom_prob):
        geo.zoom(float(rng.uniform(*cfg.zoom_range)))
    if _chance(rng, cfg.rotate_prob) and can_rotate(geo.camera):
        geo.rotate(math.radians(float(rng.uniform(-cfg.max_rotate_deg, cfg.max_rotate_deg))))
    if _chance(rng, cfg.flip_prob):
        geo.flip()


def topdown_geometry(geo: Geometry, cfg: TopdownAugment, rng: np.random.Generator) -> None:
    """Scale and rotation about the image centre, then flip, each with its probability."""
    scale = float(rng.uniform(*cfg.scale_range)) if _chance(rng, cfg.scale_prob) else 1.0
    angle = math.radians(float(rng.uniform(-cfg.max_rotate_deg, cfg.max_rotate_deg))) \
        if _chance(rng, cfg.rotate_prob) and can_rotate(geo.camera) else 0.0
    if scale != 1.0 or angle != 0.0:
        cam = geo.camera
        geo.about_point(((cam.width - 1) / 2, (cam.height - 1) / 2), scale, angle)
    if _chance(rng, cfg.flip_prob):
        geo.flip()


IDENTITY_LEVELS = np.tile(np.arange(256, dtype=np.uint8), (3, 1))


class Photometric:
    """Photometric augmentation in OpenCV: which parts happen and the colour table come from the
    Generator given to each call; the parts' own parameters from a Generator seeded by `seed`.

    __call__(image, rng) -> (image, levels): the image after hue/saturation, noise, blur and JPEG, and
    the (3, 256) uint8 colour table (output level of each input value per RGB channel) that
    `chw_image` applies while laying the image out channel-first (no extra pass over the image).
    """

    def __init__(self, cfg: PhotometricAugment, seed: int | None = None):
        self.cfg = cfg
        self.params = np.random.default_rng(seed)
        self.parts = [(p, f) for p, f in ((cfg.hsv_prob, self._hsv), (cfg.noise_prob, self._noise),
                                          (cfg.blur_prob, self._blur), (cfg.jpeg_prob, self._jpeg)) if p > 0]

    def levels(self, rng: np.random.Generator) -> np.ndarray:
        """(3, 256) uint8 colour table: gain_c * 255 * (v / 255) ** gamma, rounded, clipped to [0, 255]."""
        cfg = self.cfg
        if not _chance(rng, cfg.color_prob):
            return IDENTITY_LEVELS
        gain = rng.uniform(1 - cfg.brightness, 1 + cfg.brightness) * rng.uniform(1 - cfg.channel_gain, 1 + cfg.channel_gain, 3)
        gamma = rng.uniform(*cfg.gamma)
        curve = 255.0 * (np.arange(256) / 255.0) ** gamma
        return np.clip(gain[:, None] * curve[None] + 0.5, 0, 255).astype(np.uint8)

    # -- the parts: (H, W, 3) uint8 RGB -> (H, W, 3) uint8 RGB -----------------------------------
    def _hsv(self, image: np.ndarray) -> np.ndarray:
        """Hue shift (OpenCV hue units, degrees / 2, cyclic) and saturation shift, value unchanged."""
        cfg, r = self.cfg, self.params
        dh = r.uniform(-cfg.hue_shift, cfg.hue_shift)
        ds = r.uniform(-cfg.saturation_shift, cfg.saturation_shift)
        v = np.arange(256, dtype=np.float64)
        table = np.stack([np.mod(np.rint(v + dh), 180), np.clip(np.rint(v + ds), 0, 255), v], -1)
        hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV)
        return cv2.cvtColor(cv2.LUT(hsv, table.astype(np.uint8).reshape(256, 1, 3)), cv2.COLOR_HSV2RGB)

    def _noise(self, image: np.ndarray) -> np.ndarray:
        """Additive Gaussian noise, std a fraction of 255, drawn at half resolution and upsampled."""
        h, w = image.shape[:2]
        std = 255.0 * self.params.uniform(*self.cfg.noise_std)
        noise = self.params.standard_normal(((h + 1) // 2, (w + 1) // 2, 3), dtype=np.float32)
        noise *= std
        noise = cv2.resize(noise, (w, h), interpolation=cv2.INTER_LINEAR)
        return cv2.add(image, noise, dtype=cv2.CV_8U)

    def _blur(self, image: np.ndarray) -> np.ndarray:
        """Gaussian blur, kernel 3 or 5, sigma 0.3..1.2 px."""
        k = int(self.params.choice((3, 5)))
        return cv2.GaussianBlur(image, (k, k), float(self.params.uniform(0.3, 1.2)))

    def _jpeg(self, image: np.ndarray) -> np.ndarray:
        """JPEG re-compression (encode + decode) at a quality drawn from jpeg_quality."""
        lo, hi = self.cfg.jpeg_quality
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, int(self.params.integers(lo, hi + 1))])
        return cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB) if ok else image

    def __call__(self, image: np.ndarray, rng: np.random.Generator, keep_black: bool = False):
        """(H, W, 3) uint8 -> ((H, W, 3) uint8, (3, 256) uint8 levels). keep_black: pixels black before
        (the area outside a fisheye image circle, warp borders) are black after."""
        levels = self.levels(rng)
        chosen = [part for p, part in self.parts if _chance(rng, p)]
        if not chosen:
            return image, levels
        keep = cv2.bitwise_not(cv2.inRange(image, (0, 0, 0), (3, 3, 3))) \
            if keep_black and self.cfg.keep_black_mask else None
        for part in chosen:
            image = part(image)
        if keep is not None:  # 0 where every channel was <= 3: those pixels go back to black
            image = cv2.bitwise_and(image, image, mask=keep)
        return image, levels


def chw_image(image: np.ndarray, levels: np.ndarray = IDENTITY_LEVELS) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (3, H, W) uint8 with the per-channel colour table `levels` (3, 256) uint8
    applied on the way. The model-input normalisation (IMAGENET mean/std, float) happens on the device
    (data/batch.py normalise_images, called by the stages' on_after_batch_transfer)."""
    out = np.ascontiguousarray(image.transpose(2, 0, 1))
    if levels is not IDENTITY_LEVELS:
        for c in range(3):
            cv2.LUT(out[c], levels[c], dst=out[c])
    return out
