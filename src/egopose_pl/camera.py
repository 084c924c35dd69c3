"""Camera models: Kannala-Brandt and equidistant fisheye, OCamCalib omnidirectional, pinhole with Human3.6M
distortion.

OpenCV camera frame (x right, y down, z forward), metres, pixel centres at integer coordinates.
`project` works on numpy arrays and torch tensors alike (same formula, array namespace picked from the
input). Every geometric image operation returns the new camera; the matching 2x3 affine for
`cv2.warpAffine` comes from the same method's `*_affine` twin, so images, 2D labels and intrinsics
cannot drift apart.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np


def _xp(a):
    """numpy or torch, whichever `a` belongs to."""
    if type(a).__module__.startswith("torch"):
        import torch

        return torch
    return np


@dataclass(frozen=True)
class Camera:
    """Common intrinsics: focal lengths and principal point in pixels, image size in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    model: ClassVar[str] = ""

    # -- projection ------------------------------------------------------------------------------
    def project(self, points):
        """(..., 3) camera-frame points -> (..., 2) pixels. numpy or torch."""
        raise NotImplementedError

    def unproject(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(..., 2) pixels -> (..., 3) unit rays and (...,) bool validity."""
        raise NotImplementedError

    def in_image(self, uv: np.ndarray) -> np.ndarray:
        """(..., 2) pixels -> (...,) bool, inside [-0.5, size - 0.5)."""
        uv = np.asarray(uv)
        return ((uv[..., 0] >= -0.5) & (uv[..., 0] < self.width - 0.5)
                & (uv[..., 1] >= -0.5) & (uv[..., 1] < self.height - 0.5))

    # -- intrinsics under image operations --------------------------------------------------------
    def crop(self, x0: int, y0: int, width: int, height: int) -> "Camera":
        """Camera of image[y0:y0+height, x0:x0+width]."""
        return dataclasses.replace(self, cx=self.cx - x0, cy=self.cy - y0, width=width, height=height)

    def resize(self, width: int, height: int) -> "Camera":
        """Camera of cv2.resize(image, (width, height)) (pixel-centre aligned)."""
        sx, sy = width / self.width, height / self.height
        return dataclasses.replace(self, fx=self.fx * sx, fy=self.fy * sy, cx=(self.cx + 0.5) * sx - 0.5,
                                   cy=(self.cy + 0.5) * sy - 0.5, width=width, height=height)

    def resize_affine(self, width: int, height: int) -> np.ndarray:
        sx, sy = width / self.width, height / self.height
        return np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5]])

    def zoom(self, scale: float) -> "Camera":
        """Zoom by `scale` about the principal point: focal lengths times scale, 3D labels unchanged."""
        return dataclasses.replace(self, fx=self.fx * scale, fy=self.fy * scale)

    def zoom_affine(self, scale: float) -> np.ndarray:
        return np.array([[scale, 0, (1 - scale) * self.cx], [0, scale, (1 - scale) * self.cy]])

    def flip(self) -> "Camera":
        """Horizontal mirror (u -> W - 1 - u). The 3D labels mirror x -> -x and swap left/right."""
        return dataclasses.replace(self, cx=self.width - 1 - self.cx)

    def flip_affine(self) -> np.ndarray:
        return np.array([[-1.0, 0, self.width - 1], [0, 1, 0]])

    def rotate(self, angle: float) -> tuple["Camera", np.ndarray]:
        """Rotate the image by `angle` radians counter-clockwise on screen about the principal point.

        Returns the new camera (intrinsics unchanged) and the (3, 3) rotation to apply to camera-frame
        3D points (Rz(-angle), image y points down). Exact for a radially symmetric lens (fx == fy).
        """
        if not math.isclose(self.fx, self.fy, rel_tol=1e-2):
            raise ValueError(f"rotation about the principal point needs fx ~ fy, got {self.fx}, {self.fy}")
        c, s = math.cos(angle), math.sin(angle)
        return self, np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])

    def rotate_affine(self, angle: float) -> np.ndarray:
        c, s = math.cos(angle), math.sin(angle)
        return np.array([[c, s, (1 - c) * self.cx - s * self.cy], [-s, c, s * self.cx + (1 - c) * self.cy]])

    # -- serialisation ----------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """{"model", "params": {...}, "width", "height"}: the Sample schema's `camera` field."""
        params = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in ("width", "height")}
        params = {k: (list(map(float, v)) if isinstance(v, tuple) else float(v)) for k, v in params.items()}
        return {"model": self.model, "params": params, "width": int(self.width), "height": int(self.height)}


def _poly_theta(theta, k):
    t2 = theta * theta
    return theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))


@dataclass(frozen=True)
class KannalaBrandt(Camera):
    """OpenCV fisheye: r = f * theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8).

    theta = atan2(hypot(x, y), z): valid past 90 degrees off-axis (unlike cv2.fisheye.projectPoints).
    """

    k: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    model: ClassVar[str] = "kannala_brandt"

    def __post_init__(self):
        object.__setattr__(self, "k", tuple(float(v) for v in self.k))
        if len(self.k) != 4:
            raise ValueError(f"Kannala-Brandt needs 4 coefficients, got {len(self.k)}")

    def project(self, points):
        xp = _xp(points)
        x, y, z = points[..., 0], points[..., 1], points[..., 2]
        rho = xp.hypot(x, y)
        theta = xp.arctan2(rho, z)
        theta_d = _poly_theta(theta, self.k)
        # theta_d / rho -> 1 / z on the optical axis
        safe_rho = xp.where(rho > 1e-12, rho, xp.ones_like(rho))
        scale = xp.where(rho > 1e-12, theta_d / safe_rho, 1.0 / xp.where(z > 0, z, xp.full_like(z, float("nan"))))
        return xp.stack([self.cx + self.fx * scale * x, self.cy + self.fy * scale * y], -1)

    @functools.cached_property
    def theta_max(self) -> float:
        """Largest off-axis angle (radians, <= pi) up to which r(theta) keeps increasing."""
        theta = np.linspace(0, math.pi, 20001)
        grows = np.diff(_poly_theta(theta, self.k)) > 0
        return float(math.pi if grows.all() else theta[np.argmin(grows)])

    def unproject(self, uv):
        uv = np.asarray(uv, np.float64)
        mx, my = (uv[..., 0] - self.cx) / self.fx, (uv[..., 1] - self.cy) / self.fy
        theta_d = np.hypot(mx, my)
        theta_max = self.theta_max
        k1, k2, k3, k4 = self.k
        theta = np.minimum(theta_d, theta_max)
        for _ in range(30):  # Newton on theta_d(theta) = theta_d
            t2 = theta * theta
            f = _poly_theta(theta, self.k) - theta_d
            df = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
            theta = np.clip(theta - f / np.where(np.abs(df) > 1e-12, df, 1e-12), 0, theta_max)
        valid = np.abs(_poly_theta(theta, self.k) - theta_d) < 1e-9 * np.maximum(1, theta_d)
        ratio = np.where(theta_d > 1e-12, np.sin(theta) / np.where(theta_d > 1e-12, theta_d, 1), 1.0)
        rays = np.stack([mx * ratio, my * ratio, np.cos(theta)], -1)
        return rays, valid


@dataclass(frozen=True)
class Equidistant(KannalaBrandt):
    """Ideal fisheye r = f * theta (Kannala-Brandt with zero coefficients)."""

    model: ClassVar[str] = "equidistant"

    def __post_init__(self):
        super().__post_init__()
        if any(self.k):
            raise ValueError("an equidistant lens has no distortion coefficients")


@dataclass(frozen=True)
class Pinhole(Camera):
    """Pinhole with Human3.6M distortion: 3 radial (k) and 2 tangential (p) coefficients.

    x = X/Z, y = Y/Z, r2 = x^2 + y^2, radial = 1 + k0 r2 + k1 r2^2 + k2 r2^3, tan = p1 x + p0 y,
    u = fx (x (radial + tan) + p1 r2) + cx, v = fy (y (radial + tan) + p0 r2) + cy.
    Points with Z <= 0 project to NaN.
    """

    k: tuple[float, float, float] = (0.0, 0.0, 0.0)
    p: tuple[float, float] = (0.0, 0.0)
    model: ClassVar[str] = "pinhole"

    def __post_init__(self):
        object.__setattr__(self, "k", tuple(float(v) for v in self.k))
        object.__setattr__(self, "p", tuple(float(v) for v in self.p))
        if len(self.k) != 3 or len(self.p) != 2:
            raise ValueError("pinhole distortion needs k of length 3 and p of length 2")

    def _distort(self, x, y):
        r2 = x * x + y * y
        radial = 1 + r2 * (self.k[0] + r2 * (self.k[1] + r2 * self.k[2]))
        tan = self.p[1] * x + self.p[0] * y
        return x * (radial + tan) + self.p[1] * r2, y * (radial + tan) + self.p[0] * r2

    def project(self, points):
        xp = _xp(points)
        z = points[..., 2]
        z = xp.where(z > 0, z, xp.full_like(z, float("nan")))
        xd, yd = self._distort(points[..., 0] / z, points[..., 1] / z)
        return xp.stack([self.fx * xd + self.cx, self.fy * yd + self.cy], -1)

    def unproject(self, uv):
        uv = np.asarray(uv, np.float64)
        xd, yd = (uv[..., 0] - self.cx) / self.fx, (uv[..., 1] - self.cy) / self.fy
        x, y = xd.copy(), yd.copy()
        for _ in range(50):  # fixed point on the distortion
            r2 = x * x + y * y
            radial = 1 + r2 * (self.k[0] + r2 * (self.k[1] + r2 * self.k[2]))
            tan = self.p[1] * x + self.p[0] * y
            x, y = (xd - self.p[1] * r2) / (radial + tan), (yd - self.p[0] * r2) / (radial + tan)
        ex, ey = self._distort(x, y)
        valid = np.hypot(ex - xd, ey - yd) < 1e-9
        rays = np.stack([x, y, np.ones_like(x)], -1)
        return rays / np.linalg.norm(rays, axis=-1, keepdims=True), valid

    def flip(self) -> "Pinhole":
        return dataclasses.replace(self, cx=self.width - 1 - self.cx, p=(self.p[0], -self.p[1]))

    def rotate(self, angle: float):
        if any(self.p):
            raise ValueError("a lens with tangential distortion is not symmetric under rotation")
        return super().rotate(angle)


def _polyval(coeffs, x):
    """sum_i coeffs[i] x^i (Horner; numpy or torch x)."""
    out = x * 0.0 + coeffs[-1]
    for c in coeffs[-2::-1]:
        out = out * x + c
    return out


@dataclass(frozen=True)
class OCam(Camera):
    """Scaramuzza / OCamCalib omnidirectional polynomial lens (MPI's EgoPW / SceneEgo / Mo2Cap2 rigs, UnrealEgo).

    Projection of X = (x, y, z), r = hypot(x, y): theta = atan(-z / r) (-pi/2 on the axis, 0 at 90 degrees
    off-axis, valid past it), rho = sum w2c[i] theta^i (calibration pixels), (x', y') = (x, y) rho / r,
    u = cx + sx (c x' + d y'), v = cy + sy (e x' + y') with (c, d, e) = `affine` and sx = fx / f0,
    sy = fy / f0, f0 = -c2w[0]. fx, fy are the focal lengths at the optical axis (px / rad): f0 as calibrated,
    scaled by resize and zoom. Unprojection: (x', y') from the inverse affine, rho = hypot(x', y'),
    ray = normalise(x', y', -sum c2w[i] rho^i).
    """

    c2w: tuple[float, ...] = ()
    w2c: tuple[float, ...] = ()
    affine: tuple[float, float, float] = (1.0, 0.0, 0.0)
    model: ClassVar[str] = "ocam"

    def __post_init__(self):
        for name in ("c2w", "w2c", "affine"):
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))
        if len(self.c2w) < 2 or len(self.w2c) < 2 or len(self.affine) != 3:
            raise ValueError(f"ocam needs c2w and w2c polynomials and 3 affine terms, got {len(self.c2w)}, "
                             f"{len(self.w2c)}, {len(self.affine)}")
        if not self.c2w[0] < 0:
            raise ValueError(f"ocam c2w[0] must be negative (z of the optical axis ray), got {self.c2w[0]}")

    @property
    def _matrix(self) -> np.ndarray:
        """(2, 2) calibration-pixel offsets (x', y') -> image pixel offsets."""
        c, d, e = self.affine
        f0 = -self.c2w[0]
        return np.array([[self.fx / f0 * c, self.fx / f0 * d], [self.fy / f0 * e, self.fy / f0]])

    def project(self, points):
        xp = _xp(points)
        x, y, z = points[..., 0], points[..., 1], points[..., 2]
        r = xp.hypot(x, y)
        on_axis = r <= 1e-12
        safe_r = xp.where(on_axis, xp.ones_like(r), r)
        scale = _polyval(self.w2c, xp.arctan2(-z, safe_r)) / safe_r
        # on the axis: the principal point in front, NaN behind
        scale = xp.where(on_axis, xp.where(z > 0, xp.zeros_like(z), xp.full_like(z, float("nan"))), scale)
        xd, yd = x * scale, y * scale
        m = self._matrix.tolist()
        return xp.stack([self.cx + m[0][0] * xd + m[0][1] * yd, self.cy + m[1][0] * xd + m[1][1] * yd], -1)

    @functools.cached_property
    def rho_max(self) -> float:
        """Largest calibration-pixel radius up to which the unprojected angle keeps growing (below pi)."""
        rho = np.linspace(0, 20 * -self.c2w[0], 200001)
        angle = np.arctan2(rho, -_polyval(self.c2w, rho))
        grows = np.diff(angle) > 0
        return float(rho[-1] if grows.all() else rho[np.argmin(grows)])

    def unproject(self, uv):
        xp = _xp(uv)
        uv = uv if xp is not np else np.asarray(uv, np.float64)
        m_inv = np.linalg.inv(self._matrix).tolist()
        du, dv = uv[..., 0] - self.cx, uv[..., 1] - self.cy
        xd, yd = m_inv[0][0] * du + m_inv[0][1] * dv, m_inv[1][0] * du + m_inv[1][1] * dv
        rho = xp.hypot(xd, yd)
        rays = xp.stack([xd, yd, -_polyval(self.c2w, rho)], -1)
        rays = rays / xp.sqrt((rays * rays).sum(-1, keepdims=True))
        return rays, rho <= self.rho_max

    def flip(self) -> "OCam":
        c, d, e = self.affine
        return dataclasses.replace(self, cx=self.width - 1 - self.cx, affine=(c, -d, -e))

    def rotate(self, angle: float):
        m = self._matrix
        s = (m[0, 0] + m[1, 1]) / 2
        if np.abs(m - s * np.eye(2)).max() > 1e-2 * s:
            raise ValueError(f"rotation about the principal point needs a near-isotropic affine, got {m.tolist()}")
        return super().rotate(angle)


CAMERA_MODELS: dict[str, type[Camera]] = {c.model: c for c in (KannalaBrandt, Equidistant, Pinhole, OCam)}


@functools.cache
def _param_defaults(cls: type[Camera]) -> dict[str, Any]:
    """A camera model's parameters (all but width and height) -> their defaults (MISSING where required)."""
    return {f.name: f.default for f in dataclasses.fields(cls) if f.name not in ("width", "height")}


def camera_from_dict(d: Any) -> Camera:
    """Inverse of `Camera.to_dict`; raises ValueError naming what is wrong: an unknown model, a parameter the
    model does not have or lacks, a value that is not finite (a tuple parameter: its length), a focal length
    that is not positive, a width or height that is not a positive integer."""
    if not isinstance(d, dict) or not isinstance(d.get("params"), dict):
        raise ValueError("camera dict lacks 'model' / 'params' (an object {model, params, width, height})")
    model = d.get("model")
    cls = CAMERA_MODELS.get(model) if isinstance(model, str) else None
    if cls is None:
        raise ValueError(f"camera model {model!r} is none of the models {sorted(CAMERA_MODELS)}")
    fields = _param_defaults(cls)
    params = {}
    for name, value in d["params"].items():
        if name not in fields:
            raise ValueError(f"bad camera parameters: {model} has no parameter {name!r}")
        is_tuple = type(fields[name]) is tuple
        n = len(fields[name]) if is_tuple else 0  # 0 for a tuple: any length (ocam polynomials)
        values = (value if type(value) in (list, tuple) and len(value) == (n or len(value)) and value else None) \
            if is_tuple else (value,)
        if values is None or not all(type(v) in (int, float) and v - v == 0 for v in values):  # finite, not bool
            want = f"{n or 'some'} finite numbers" if is_tuple else "finite"
            raise ValueError(f"bad camera parameters: {name} must be {want}, got {value!r}")
        params[name] = tuple(map(float, values)) if is_tuple else float(value)
    width, height = d.get("width"), d.get("height")
    if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in (width, height)):
        raise ValueError(f"camera width and height must be positive integers, got {width!r} x {height!r}")
    if not (params.get("fx", 1.0) > 0 and params.get("fy", 1.0) > 0):
        raise ValueError(f"camera focal lengths must be positive, got fx {params.get('fx')}, fy {params.get('fy')}")
    try:
        return cls(**params, width=width, height=height)
    except TypeError as e:  # a required parameter missing
        raise ValueError(f"bad camera parameters: {e}") from None


def ocam_from_json(path: str | Path) -> OCam:
    """An OCamCalib calibration JSON -> OCam at the calibrated size. Keys: `size` [w, h], the principal point
    as `image_center` [cx, cy] (UnrealEgo) or `intrinsic[0][2]`, `intrinsic[1][2]` (MPI), `polynomialC2W`,
    `polynomialW2C` (ascending powers), `affine` [c, d, e]. ValueError naming the file and the key."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a readable calibration JSON: {e}") from None

    def numbers(key, value, n=None):
        ok = isinstance(value, list) and value and (n is None or len(value) == n) \
            and all(type(v) in (int, float) and v - v == 0 for v in value)
        if not ok:
            raise ValueError(f"{path}: key {key!r} must be {n or 'a list of'} finite numbers, got {value!r}")
        return [float(v) for v in value]

    if not isinstance(d, dict):
        raise ValueError(f"{path}: a calibration JSON is an object")
    for key in ("size", "polynomialC2W", "polynomialW2C", "affine"):
        if key not in d:
            raise ValueError(f"{path}: calibration lacks key {key!r}")
    if "image_center" in d:
        cx, cy = numbers("image_center", d["image_center"], 2)
    elif "intrinsic" in d:
        rows = d["intrinsic"]
        if not (isinstance(rows, list) and len(rows) >= 2
                and all(isinstance(r, list) and len(r) >= 3 for r in rows[:2])):
            raise ValueError(f"{path}: key 'intrinsic' must be a matrix of at least 2 rows of 3, got {rows!r}")
        cx, cy = numbers("intrinsic", [rows[0][2], rows[1][2]], 2)
    else:
        raise ValueError(f"{path}: calibration lacks the principal point: key 'image_center' or 'intrinsic'")
    width, height = numbers("size", d["size"], 2)
    if not (width == int(width) > 0 and height == int(height) > 0):
        raise ValueError(f"{path}: key 'size' must be two positive integers, got {d['size']!r}")
    c2w, w2c = numbers("polynomialC2W", d["polynomialC2W"]), numbers("polynomialW2C", d["polynomialW2C"])
    if not c2w[0] < 0:
        raise ValueError(f"{path}: key 'polynomialC2W' must start negative (the optical axis), got {c2w[0]}")
    f0 = -c2w[0]
    return OCam(fx=f0, fy=f0, cx=cx, cy=cy, width=int(width), height=int(height), c2w=tuple(c2w), w2c=tuple(w2c),
                affine=tuple(numbers("affine", d["affine"], 3)))


# -- presets ---------------------------------------------------------------------------------------
XR_EGOPOSE_RAW = KannalaBrandt(
    fx=352.59619801644876, fy=352.70276325061578, cx=654.6810228318458, cy=400.952228031277,
    k=(-0.05631891929412012, -0.0038333424842925286, -0.00024681888617308917, -0.00012153386798050158),
    width=1280, height=800,
)


def centered_crop_box(camera: Camera, size: int) -> tuple[int, int]:
    """Top-left (x0, y0) of a size x size crop centred on the principal point, kept inside the image."""
    x0 = int(np.clip(round(camera.cx - size / 2), 0, camera.width - size))
    y0 = int(np.clip(round(camera.cy - size / 2), 0, camera.height - size))
    return x0, y0


def xr_egopose_camera(crop: int | None = 800, size: int | None = 368) -> Camera:
    """The xR-EgoPose lens, optionally as the recipe stores it: centred crop, then resize to `size`."""
    cam: Camera = XR_EGOPOSE_RAW
    if crop:
        cam = cam.crop(*centered_crop_box(cam, crop), crop, crop)
    if size:
        cam = cam.resize(size, size)
    return cam


def synthetic_equidistant_camera(size: int = 1024, fov_deg: float = 190.0) -> Equidistant:
    """An ideal size x size fisheye whose image circle spans `fov_deg` (f = size/2 / half-FOV)."""
    f = (size / 2) / math.radians(fov_deg / 2)
    return Equidistant(fx=f, fy=f, cx=(size - 1) / 2, cy=(size - 1) / 2, width=size, height=size)


CAMERA_PRESETS = {"xr_egopose_raw": lambda: XR_EGOPOSE_RAW, "xr_egopose": xr_egopose_camera,
                  "equidistant_1024": synthetic_equidistant_camera}


# -- extrinsics ------------------------------------------------------------------------------------
def euler_sxyz(rx: float, ry: float, rz: float) -> np.ndarray:
    """(3, 3) rotation for static-axes xyz Euler angles in radians: Rz @ Ry @ Rx."""
    cx, sx, cy, sy, cz, sz = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry), math.cos(rz), math.sin(rz)
    rot_x = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    rot_y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rot_z = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rot_z @ rot_y @ rot_x


def xr_egopose_world_to_camera(trans, rot_deg) -> np.ndarray:
    """(4, 4) world -> OpenCV camera for an xR-EgoPose JSON `camera` block.

    M = diag(1, -1, -1, 1)^T . inv(T(trans) . R_sxyz(rot)); output in the unit of `trans` (cm in the
    dataset).
    """
    pose = np.eye(4)
    pose[:3, :3] = euler_sxyz(*np.radians(np.asarray(rot_deg, np.float64)))
    pose[:3, 3] = np.asarray(trans, np.float64)
    return np.diag([1.0, -1.0, -1.0, 1.0]).T @ np.linalg.inv(pose)


def transform_points(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) rigid transform to (..., 3) points."""
    return points @ matrix[:3, :3].T + matrix[:3, 3]


def to_camera_frame(camera_to_device: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(..., 3) points of the device (rig) frame in the frame of the camera whose (4, 4) camera -> device
    transform (a view's extrinsics) is given; metres in, metres out."""
    return transform_points(np.linalg.inv(camera_to_device), points)


def bisector_reflection(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(4, 4) reflection about the perpendicular bisector plane of the points a and b (3,) (normal along b - a,
    through their midpoint): it swaps a and b and is its own inverse (det -1). ValueError when they coincide."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    length = float(np.linalg.norm(b - a))
    if not length > 1e-9:
        raise ValueError(f"the points {a.tolist()} and {b.tolist()} coincide: no plane bisects them")
    normal = (b - a) / length
    m = np.eye(4)
    m[:3, :3] -= 2.0 * np.outer(normal, normal)
    m[:3, 3] = normal * float(normal @ (a + b))  # 2 n (n . midpoint)
    return m


def rigid_fit(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The (4, 4) rigid transform M (a rotation, det +1, and a translation; no scale) that best maps (N, 3) points
    `source` onto `target` in least squares (Kabsch): transform_points(M, source) ~ target, in their unit."""
    src, dst = np.asarray(source, np.float64), np.asarray(target, np.float64)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    u, _, vt = np.linalg.svd((dst - mu_d).T @ (src - mu_s))
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt)) or 1.0])
    m = np.eye(4)
    m[:3, :3] = u @ d @ vt
    m[:3, 3] = mu_d - m[:3, :3] @ mu_s
    return m


def pixel_density(camera: Camera, points, step: float = 1e-4) -> tuple[np.ndarray, np.ndarray]:
    """(..., 3) camera-frame points (metres) -> radial and tangential pixels per centimetre, (...,) each.

    Radial: along the direction of growing off-axis angle, (dr/dtheta) / d for a fisheye; tangential:
    around the optical axis, (r / sin theta) / d. Central differences of `project`, so any model works.
    NaN where the point does not project.
    """
    p = np.asarray(points, np.float64)
    ray = p / np.maximum(np.linalg.norm(p, axis=-1, keepdims=True), 1e-12)
    around = np.cross(np.array([0.0, 0.0, 1.0]), ray)
    norm = np.linalg.norm(around, axis=-1, keepdims=True)
    around = np.where(norm > 1e-9, around / np.maximum(norm, 1e-12), np.array([0.0, 1.0, 0.0]))
    outward = np.cross(around, ray)

    def moved(direction):
        uv = camera.project(np.stack([p + step * direction, p - step * direction]))
        return np.linalg.norm(uv[0] - uv[1], axis=-1) / (2 * step * 100.0)

    return moved(outward), moved(around)
