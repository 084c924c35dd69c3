"""CPU renderer: body parts as tapered capsules seen through the fisheye, textured rooms, visibility.

Body parts are chains of spheres (tapered capsules). A piece between two spheres is drawn as the convex
hull of the two spheres' projected silhouette circles (exact for a pinhole, and close for a fisheye
when pieces are short, which is why limbs are split into pieces), far to near (painter's order).
The room is an axis-aligned box (floor y = 0, walls, ceiling): each pixel's ray (the camera's unprojected
pixel grid, computed once per camera) is intersected with the box and textured from procedural images.

Visibility of a joint (`joint_visibility`) is a depth test along the ray to the joint against dense
sphere chains of every body part: visible (2), or labelled but not visible (1) when another part's
surface is nearer than the joint's own parts' surface or when off the image or outside the image circle
(x, y stay the true projection); 0 only where the projection is not finite. The same test runs with and
without images (pose-only mode).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ...camera import KannalaBrandt
from ...skeleton import HEATMAP_JOINTS, JOINTS
from .body import BodyShape
from .rig import image_circle_theta

J = {n: i for i, n in enumerate(JOINTS)}

# name, start, end, radius key, pieces, colour group, joints it belongs to (side templated with {s})
_PART_SPECS = [
    ("torso", "Neck", "pelvis", "chest/torso", 3, "top", ("Neck", "LeftArm", "RightArm")),
    ("torso{s}", "chest{s}", "{s}UpLeg", "torso", 3, "top", ("{s}Arm", "Neck")),
    ("shoulder{s}", "Neck", "{s}Arm", "shoulder", 1, "top", ("Neck", "{s}Arm")),
    ("upper_arm{s}", "{s}Arm", "{s}ForeArm", "upper_arm", 2, "top", ("{s}Arm", "{s}ForeArm")),
    ("forearm{s}", "{s}ForeArm", "{s}Hand", "forearm", 2, "sleeve", ("{s}ForeArm", "{s}Hand")),
    ("hand{s}", "{s}Hand", "fingers{s}", "hand", 1, "skin", ("{s}Hand",)),
    ("pelvis", "LeftUpLeg", "RightUpLeg", "pelvis", 1, "bottom", ("LeftUpLeg", "RightUpLeg")),
    ("thigh{s}", "{s}UpLeg", "{s}Leg", "thigh", 2, "bottom", ("{s}UpLeg", "{s}Leg")),
    ("shin{s}", "{s}Leg", "{s}Foot", "shin", 2, "leg", ("{s}Leg", "{s}Foot")),
    ("foot{s}", "heel{s}", "toes{s}", "foot", 1, "shoes", ("{s}Foot", "{s}ToeBase")),
]


def _expand_parts():
    parts = []
    for name, a, b, rad, pieces, group, owners in _PART_SPECS:
        sides = ("Left", "Right") if "{s}" in name else ("",)
        for s in sides:
            parts.append((name.format(s=s), a.format(s=s), b.format(s=s), rad, pieces, group,
                          tuple(o.format(s=s) for o in owners)))
    return parts


PARTS = _expand_parts()
PART_NAMES = tuple(p[0] for p in PARTS)  # label image value = index + 1 (0 = background)
# (15 heatmap joints, n_parts) bool: which parts a joint belongs to
JOINT_PARTS = np.array([[hj in p[6] for p in PARTS] for hj in HEATMAP_JOINTS])
OCCLUSION_SPHERES = 8  # spheres per part in the visibility test


def _unit(v):
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)


def _anchor(name: str, joints: np.ndarray, body: BodyShape) -> np.ndarray:
    """(T, 3) position of a part end: a joint or a derived point (pelvis, chest, fingers, heel, toes)."""
    if name in J:
        return joints[:, J[name]]
    s = body.height / 1.75
    if name == "pelvis":
        return 0.5 * (joints[:, J["LeftUpLeg"]] + joints[:, J["RightUpLeg"]])
    side = "Left" if name.endswith("Left") else "Right"
    if name.startswith("chest"):  # top of the torso column under the shoulder
        neck, arm = joints[:, J["Neck"]], joints[:, J[f"{side}Arm"]]
        hip = joints[:, J[f"{side}UpLeg"]]
        return neck + 0.55 * (arm - neck) + 0.08 * _unit(hip - neck)
    if name.startswith("fingers"):
        hand, fore = joints[:, J[f"{side}Hand"]], joints[:, J[f"{side}ForeArm"]]
        return hand + 0.085 * s * _unit(hand - fore)
    foot, toe = joints[:, J[f"{side}Foot"]], joints[:, J[f"{side}ToeBase"]]
    if name.startswith("heel"):
        return foot - 0.03 * s * _unit(toe - foot)
    if name.startswith("toes"):
        return toe + 0.05 * s * _unit(toe - foot)
    raise KeyError(name)


def _radii(key: str, body: BodyShape) -> tuple[float, float]:
    if "/" in key:
        a, b = key.split("/")
        return body.radii[a], body.radii[b]
    r = body.radii[key]
    return (r, r) if np.isscalar(r) else tuple(r)


def part_spheres(joints: np.ndarray, body: BodyShape, per_part: int | None = None):
    """Sphere chains of all parts. joints (T, 16, 3) -> centres (T, S, 3), radii (S,), part index (S,).

    per_part=None: each part gets pieces + 1 spheres (drawing); an int: that many (visibility test).
    """
    centres, radii, owner = [], [], []
    for k, (_, a, b, rad, pieces, _, _) in enumerate(PARTS):
        pa, pb = _anchor(a, joints, body), _anchor(b, joints, body)
        ra, rb = _radii(rad, body)
        n = pieces + 1 if per_part is None else per_part
        w = np.linspace(0.0, 1.0, n)
        centres.append(pa[:, None] + w[None, :, None] * (pb - pa)[:, None])
        radii.append(ra + w * (rb - ra))
        owner.append(np.full(n, k))
    return np.concatenate(centres, 1), np.concatenate(radii), np.concatenate(owner)


def joint_visibility(kp_cam: np.ndarray, spheres: np.ndarray, radii: np.ndarray, owner: np.ndarray,
                     camera: KannalaBrandt, uv: np.ndarray) -> np.ndarray:
    """Visibility 0/1/2 of the 15 heatmap joints.

    kp_cam (T, 15, 3) camera-frame joints, spheres (T, S, 3) camera-frame sphere centres with radii (S,)
    and part index owner (S,), uv (T, 15, 2) their projections. 0: uv not finite; 1: outside the image or
    the image circle, or another part's surface is nearer along the joint's ray than the joint's own parts'
    surface (1 mm tolerance); 2: visible.
    """
    dist = np.linalg.norm(kp_cam, axis=-1)  # (T, K)
    u = kp_cam / np.maximum(dist, 1e-9)[..., None]
    proj = np.einsum("tkc,tsc->tks", u, spheres)  # along-ray position of each sphere centre
    c2 = (spheres ** 2).sum(-1)[:, None, :]  # (T, 1, S)
    disc = proj ** 2 - (c2 - radii ** 2)
    entry = proj - np.sqrt(np.maximum(disc, 0))
    hit = (disc > 0) & (entry > 0) & (c2 > radii ** 2)  # spheres containing the camera are ignored
    entry = np.where(hit, entry, np.inf)
    own = JOINT_PARTS[:, owner]  # (K, S)
    own_entry = np.minimum(np.where(own, entry, np.inf).min(-1), dist)
    other_entry = np.where(~own, entry, np.inf).min(-1)
    theta = np.arctan2(np.hypot(kp_cam[..., 0], kp_cam[..., 1]), kp_cam[..., 2])
    finite = np.isfinite(uv).all(-1)
    inside = finite & camera.in_image(uv) & (theta <= image_circle_theta(camera))
    vis = np.where(inside & (other_entry >= own_entry - 1e-3), 2, 1)
    return np.where(finite, vis, 0).astype(np.float32)


# -- appearance ----------------------------------------------------------------------------------------
SKIN_TONES = np.array([[255, 224, 196], [234, 192, 160], [214, 164, 126], [176, 124, 88], [130, 88, 60],
                       [92, 62, 44]], np.float32)


@dataclass
class Appearance:
    """Per-subject colours (RGB 0-255) per colour group and an image-space cloth texture (H, W) factor."""

    colours: dict
    texture: np.ndarray


def random_appearance(rng: np.random.Generator, size: tuple[int, int]) -> Appearance:
    """Skin tone, top / bottom / shoe colours (the same on both sides), sleeve and trouser length."""
    skin = SKIN_TONES[rng.integers(len(SKIN_TONES))] * rng.uniform(0.9, 1.05)
    hsv = lambda: cv2.cvtColor(np.uint8([[[rng.integers(0, 180), rng.integers(40, 230), rng.integers(50, 240)]]]),  # noqa: E731
                               cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32)
    top, bottom, shoes = hsv(), hsv() * 0.8, hsv() * 0.5
    colours = {"top": top, "bottom": bottom, "shoes": shoes, "skin": skin,
               "sleeve": top if rng.random() < 0.6 else skin, "leg": bottom if rng.random() < 0.8 else skin}
    h, w = size
    kind = rng.integers(3)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    if kind == 0:  # stripes
        f, a = rng.uniform(0.1, 0.5), rng.uniform(0, np.pi)
        tex = 0.92 + 0.12 * (np.sin(f * (np.cos(a) * xx + np.sin(a) * yy)) > 0)
    elif kind == 1:  # checks
        f = rng.uniform(0.08, 0.3)
        tex = 0.92 + 0.12 * ((np.sin(f * xx) > 0) ^ (np.sin(f * yy) > 0))
    else:  # fabric noise
        tex = 0.9 + 0.2 * cv2.resize(rng.random((h // 6, w // 6)).astype(np.float32), (w, h))
    return Appearance({k: np.clip(v, 0, 255) for k, v in colours.items()}, tex.astype(np.float32))


@dataclass
class Room:
    """Axis-aligned box: x0 x1 z0 z1 walls, floor y = 0, ceiling y = height; textures 256x256 RGB covering
    2 m; a point light (3,) with intensity."""

    bounds: tuple[float, float, float, float]
    height: float
    floor: np.ndarray
    wall: np.ndarray
    ceiling: np.ndarray
    light: np.ndarray
    intensity: float


def _smooth_noise(rng, n, cells):
    return cv2.resize(rng.random((cells, cells)).astype(np.float32), (n, n), interpolation=cv2.INTER_CUBIC)


def _texture(rng, kind: str, n: int = 256) -> np.ndarray:
    base = cv2.cvtColor(np.uint8([[[rng.integers(0, 180), rng.integers(10, 160), rng.integers(70, 230)]]]),
                        cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32)
    yy, xx = np.mgrid[0:n, 0:n]
    fine = _smooth_noise(rng, n, 64)
    if kind == "tiles":
        tiles = int(rng.choice([2, 4, 8]))
        cell = n // tiles
        jitter = rng.uniform(0.85, 1.1, (tiles, tiles))[yy // cell, xx // cell]
        grout = ((xx % cell) < 3) | ((yy % cell) < 3)
        shade = np.where(grout, 0.55, jitter * (0.95 + 0.1 * fine))
    elif kind == "planks":
        rows = int(rng.choice([4, 8, 16]))
        cell = n // rows
        jitter = rng.uniform(0.8, 1.15, rows)[yy // cell]
        grain = 0.9 + 0.2 * cv2.resize(rng.random((rows * 4, 8)).astype(np.float32), (n, n))
        shade = np.where((yy % cell) < 2, 0.5, jitter * grain)
    else:  # plain / carpet
        shade = 0.85 + 0.3 * _smooth_noise(rng, n, 8) + 0.1 * fine
    return np.clip(base[None, None] * shade[..., None], 0, 255).astype(np.uint8)


def random_room(rng: np.random.Generator, centre: np.ndarray, extent: float) -> Room:
    """A room around floor point `centre` (2,) whose walls stay >= extent / 2 + 1 m away."""
    half = extent / 2 + rng.uniform(1.0, 3.0, 4)
    x, z = float(centre[0]), float(centre[1])
    height = float(rng.uniform(2.4, 3.2))
    light = np.array([x + rng.uniform(-2, 2), height - 0.1, z + rng.uniform(-2, 2)])
    return Room((x - half[0], x + half[1], z - half[2], z + half[3]), height,
                _texture(rng, str(rng.choice(["tiles", "planks", "carpet"]))),
                _texture(rng, str(rng.choice(["plain", "plain", "tiles", "planks"]))),
                _texture(rng, "plain"), light, float(rng.uniform(0.7, 1.2)))


# -- renderer ------------------------------------------------------------------------------------------
TEX_PX_PER_M = 128.0


class Renderer:
    """Renders frames for one camera (its pixel rays are computed once)."""

    def __init__(self, camera: KannalaBrandt):
        self.camera = camera
        h, w = camera.height, camera.width
        v, u = np.mgrid[0:h, 0:w].astype(np.float64)
        rays, ok = camera.unproject(np.stack([u, v], -1))
        theta = np.arccos(np.clip(rays[..., 2], -1, 1))
        self.valid = ok & (theta <= image_circle_theta(camera))
        self.rays = np.where(self.valid[..., None], rays, [0.0, 0.0, 1.0]).reshape(-1, 3).astype(np.float32)
        self.mask = self.valid.astype(np.uint8)[..., None]
        self.theta_limit = min(camera.theta_max, np.radians(104.0))
        phi = np.linspace(0, 2 * np.pi, 12, endpoint=False)
        self._cos, self._sin = np.cos(phi), np.sin(phi)

    def background(self, room: Room, centre: np.ndarray, rot: np.ndarray) -> np.ndarray:
        """(H, W, 3) float32 view of the room from a camera at `centre` (3,) with camera-to-world `rot`."""
        h, w = self.camera.height, self.camera.width
        f32 = np.float32
        rx, ry, rz = self.rays[:, 0], self.rays[:, 1], self.rays[:, 2]
        m = rot.astype(f32)
        d = [m[i, 0] * rx + m[i, 1] * ry + m[i, 2] * rz for i in range(3)]  # world ray directions
        x0, x1, z0, z1 = room.bounds
        lo = [f32(x0 - centre[0]), f32(-centre[1]), f32(z0 - centre[2])]
        hi = [f32(x1 - centre[0]), f32(room.height - centre[1]), f32(z1 - centre[2])]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = [np.where(d[i] > 0, hi[i], lo[i]) / d[i] for i in range(3)]  # > 0 inside the room
        for ti in t:
            ti[~np.isfinite(ti)] = np.inf
        tmin = np.minimum(np.minimum(t[0], t[1]), t[2])
        tmin[~np.isfinite(tmin)] = 0
        on_x, on_y = t[0] <= tmin, t[1] <= tmin
        px, py, pz = (f32(centre[i]) + tmin * d[i] for i in range(3))
        # texture coordinates (metres): walls x -> (z, y), floor / ceiling -> (x, z), walls z -> (x, y)
        scale = f32(TEX_PX_PER_M)
        mapx = (np.where(on_x, pz, px) * scale).reshape(h, w)
        mapy = (np.where(on_y, pz, f32(room.height) - py) * scale).reshape(h, w)
        floor = cv2.remap(room.floor, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        wall = cv2.remap(room.wall, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        is_floor = (on_y & (d[1] < 0)).reshape(h, w)
        is_ceiling = (on_y & (d[1] > 0)).reshape(h, w)
        wall[is_floor] = floor[is_floor]
        wall[is_ceiling] = room.ceiling[0, 0]
        # lighting: per-plane tint times a soft point light
        lx, ly, lz = (f32(v) for v in room.light)
        dl = (px - lx) ** 2 + (py - ly) ** 2 + (pz - lz) ** 2
        shade = np.exp(dl * f32(-1 / 18.0)) * f32(0.6) + f32(0.55)
        shade *= np.where(on_x, f32(0.8), np.where(on_y, f32(1.0), f32(0.9))) * f32(room.intensity)
        return wall.astype(f32) * shade.reshape(h, w, 1)

    def draw_body(self, img: np.ndarray, spheres: np.ndarray, radii: np.ndarray, owner: np.ndarray,
                  appearance: Appearance, light: float) -> np.ndarray:
        """Draw the parts (camera-frame drawing spheres (S, 3), radii (S,), part index (S,)) into img
        (H, W, 3) float32 in place, far to near; returns the (H, W) uint8 part label (index + 1)."""
        cam = self.camera
        label = np.zeros((cam.height, cam.width), np.uint8)
        dist = np.linalg.norm(spheres, axis=-1)
        inside = dist <= radii * 1.02 + 0.01
        v = spheres / np.maximum(dist, 1e-9)[:, None]
        helper = np.where(np.abs(v[:, 1:2]) < 0.9, [[0.0, 1.0, 0.0]], [[1.0, 0.0, 0.0]])
        a = _unit(np.cross(v, helper))
        b = np.cross(v, a)
        d2 = np.maximum(dist ** 2 - radii ** 2, 1e-6)
        along = d2 / np.maximum(dist, 1e-9)
        rho = radii * np.sqrt(d2) / np.maximum(dist, 1e-9)
        ring = self._cos[None, :, None] * a[:, None] + self._sin[None, :, None] * b[:, None]  # (S, 12, 3)
        outlines = []
        for scale in (1.0, 0.5):
            pts = v[:, None] * along[:, None, None] + ring * (rho * scale)[:, None, None]
            theta = np.arctan2(np.hypot(pts[..., 0], pts[..., 1]), pts[..., 2])
            uv = cam.project(pts)
            ok = (theta < self.theta_limit).all(1) & np.isfinite(uv).all((1, 2)) & ~inside
            outlines.append((np.round(uv * 16).astype(np.int32), ok))
        pieces = [(i, i + 1) for i in range(len(owner) - 1) if owner[i] == owner[i + 1]]
        order = sorted(pieces, key=lambda p: -(dist[p[0]] + dist[p[1]]))
        for i, j in order:
            part = owner[i]
            colour = appearance.colours[PARTS[part][5]] * light
            for (uv, ok), shade in zip(outlines, (0.72, 1.0)):
                if not (ok[i] and ok[j]):
                    break
                hull = cv2.convexHull(np.concatenate([uv[i], uv[j]]))
                cv2.fillConvexPoly(img, hull, (colour * shade).tolist(), lineType=cv2.LINE_8, shift=4)
                if shade < 1.0:
                    cv2.fillConvexPoly(label, hull, int(part) + 1, lineType=cv2.LINE_8, shift=4)
        return label

    def render(self, room: Room, centre: np.ndarray, rot: np.ndarray, spheres: np.ndarray, radii: np.ndarray,
               owner: np.ndarray, appearance: Appearance, light: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """One frame -> (H, W, 3) uint8 RGB image (black outside the image circle), (H, W) uint8 label."""
        img = self.background(room, centre, rot)
        body = np.zeros_like(img)
        label = self.draw_body(body, spheres, radii, owner, appearance, light)
        on = label > 0
        img[on] = body[on] * appearance.texture[on][:, None]
        np.clip(img, 0, 255, out=img)
        return img.astype(np.uint8) * self.mask, label * self.mask[..., 0]
