"""The Sample schema: one webdataset sample per frame, the same keys for every source.

Members of a sample `<key>` (keys contain no dots):
  <key>.jpg | <key>.png   RGB image as stored (absent in pose-only samples)
  <key>.kp2d.npy          float32 (15, 3): x, y in stored-image pixels, visibility 0 unlabelled,
                          1 labelled but not visible (occluded, or out of view: x, y outside the image),
                          2 visible (heatmap joint order, skeleton.HEATMAP_JOINTS)
  <key>.pose3d.npy        float32 (16, 3), metres, camera frame, absolute (skeleton.JOINTS); absent
                          when the source has no 3D
  <key>.pose3d_mask.npy   bool (16,): which joints of pose3d are known (absent = all known)
  <key>.pose3d_h36m.npy   float32 (17, 3), metres, camera frame, absolute: a Human3.6M sample's own 17 joints
                          (skeleton.H36M_JOINTS, pelvis root) for the literature's protocol (optional)
  <key>.heatmaps.npy      float16 (15, h, h), h >= 3, finite: a 2D detector's heatmaps of the stored image
                          (optional; heatmap joint order). The grid covers the stored W x H image: cell
                          (i, j) is centred at stored pixel x = (j + 0.5) * W / h - 0.5, y = (i + 0.5) * H / h - 0.5
                          (heatmaps.py's convention once the image is resized to the model input)
  <key>.pelvis3d.npy      float32 (3,), metres, the frame of pose3d: the pelvis, root of pelvis-relative
                          protocols (UnrealEgo) (optional; needs pose3d)
  <key>.json              source, split, subject, sequence, frame, action, action_category, camera
                          ({model, params, width, height} of the stored image) and source-specific extras

A multi-view (stereo) sample holds one image and one 2D label set per view instead, and its 3D in the device
(head) frame:
  <key>.<view>.jpg | .png     the view's RGB image as stored (absent in pose-only samples: all views or none)
  <key>.<view>.kp2d.npy       float32 (15, 3) as kp2d.npy, in that view's stored-image pixels
  <key>.pose3d.npy            float32 (16, 3), metres, device frame (with pose3d_mask / pelvis3d as above)
  <key>.json                  the fields above with `views` in place of `camera`: {view: {"camera": {...},
                              "extrinsics": (4, 4) camera -> device rigid transform, metres (the camera's pose in
                              the device frame: p_device = R p_camera + t)}}, at least 2 views
View names are lowercase letters, digits and '_' (e.g. left, right), not a member's name; a multi-view sample
has no kp2d.npy, image, heatmaps.npy or pose3d_h36m.npy of its own.
Arrays are plain .npy (never pickled); images decode with OpenCV. Every declared size (an array header's
dtype and shape, an image header's width and height) is checked against what the schema accepts and the
bytes present before anything is allocated.
"""

from __future__ import annotations

import ast
import functools
import io
import json
import math
import re
from dataclasses import dataclass, field
from typing import Any, Mapping

import cv2
import numpy as np

from ..actions import CATEGORIES
from ..camera import Camera, camera_from_dict, to_camera_frame
from ..errors import InputError
from ..skeleton import H36M_JOINTS, NUM_HEATMAP_JOINTS, NUM_JOINTS

KP2D_SHAPE = (NUM_HEATMAP_JOINTS, 3)
POSE3D_SHAPE = (NUM_JOINTS, 3)
IMAGE_EXTS = ("jpg", "png")
MEMBER_EXTS = IMAGE_EXTS + ("kp2d.npy", "pose3d.npy", "pose3d_mask.npy", "pose3d_h36m.npy", "heatmaps.npy",
                            "pelvis3d.npy", "json")
ARRAY_MEMBERS = ("kp2d.npy", "pose3d.npy", "pose3d_mask.npy", "pose3d_h36m.npy", "heatmaps.npy", "pelvis3d.npy")
VIEW_MEMBERS = IMAGE_EXTS + ("kp2d.npy",)  # a view's own members: <key>.<view>.<ext>
PER_VIEW = IMAGE_EXTS + ("kp2d.npy", "heatmaps.npy", "pose3d_h36m.npy")  # a multi-view sample's per view, or not at all
RESERVED_VIEW_NAMES = frozenset(e.split(".")[0] for e in MEMBER_EXTS)
_VIEW_MEMBER = re.compile(r"([a-z][a-z0-9_]*)\.(" + "|".join(map(re.escape, VIEW_MEMBERS)) + ")")
MAX_VIEW_OFFSET = 1.0  # m: a view's camera at most this far from the device origin
ROTATION_TOLERANCE = 1e-6  # max |R^T R - I| of a view's extrinsic rotation
# json field -> accepted types (bool is never accepted as an int)
META_FIELDS: dict[str, tuple[type, ...]] = {
    "source": (str,), "split": (str,), "subject": (str,), "sequence": (str,), "frame": (int,),
    "action": (str, type(None)), "action_category": (int, type(None)), "camera": (dict,)}
# array member -> (dtype, shape); heatmaps are (15, h, h) with any h >= 3
ARRAY_SPECS: dict[str, tuple[np.dtype, tuple[int, ...]]] = {
    "kp2d.npy": (np.dtype(np.float32), KP2D_SHAPE), "pose3d.npy": (np.dtype(np.float32), POSE3D_SHAPE),
    "pose3d_mask.npy": (np.dtype(np.bool_), (NUM_JOINTS,)),
    "pose3d_h36m.npy": (np.dtype(np.float32), (len(H36M_JOINTS), 3)),
    "heatmaps.npy": (np.dtype(np.float16), (NUM_HEATMAP_JOINTS,)),
    "pelvis3d.npy": (np.dtype(np.float32), (3,))}
MAX_IMAGE_SIDE = 8192  # px: a stored image's width / height at most (a decode allocates W x H x 3 bytes)
JPEG_QUALITY = 95


class SampleError(InputError):
    """A bad sample; the message names the shard, the key and the reason.

    SampleError(text) with one argument is how pickle and PyTorch's re-raise of a DataLoader worker's
    exception rebuild it (InputError keeps only the original message line of a worker's traceback): shard /
    key / reason are read back from that line.
    """

    def __init__(self, shard: str, key: str | None = None, reason: str | None = None):
        if key is None and reason is None:
            super().__init__(shard)
            found = _MESSAGE.match(str(self))
            shard, key, reason = (found[1], ast.literal_eval(found[2]), found[3]) if found else ("?", "?", str(self))
        else:
            super().__init__(f"{shard}: sample {key!r}: {reason}")
        self.shard, self.key, self.reason = shard, key, reason


_MESSAGE = re.compile(r"^(.*?): sample ('[^'\n]*'|\"[^\"\n]*\"): (.*)$")


@dataclass
class View:
    """One camera of a multi-view sample: kp2d (15, 3) in this view's stored-image px (as a mono sample's kp2d),
    image (H, W, 3) uint8 RGB or None, image_bytes its member as stored when decoded without images (as Sample's).
    Its camera and extrinsics are in the json's `views`."""

    kp2d: np.ndarray
    image: np.ndarray | None = None
    image_format: str = "jpg"
    image_bytes: bytes | None = None


@dataclass
class Sample:
    """One frame. Shapes: kp2d (15, 3) (None in a multi-view sample), pose3d (16, 3) metres or None, image
    (H, W, 3) uint8 RGB or None, heatmaps (15, h, h) float16 or None (a detector's maps on the stored image's
    grid), pose3d_h36m (17, 3) metres or None (Human3.6M's own joints), pelvis3d (3,) metres or None; views:
    {name: View} of a multi-view sample (pose3d then in the device frame), {} for a mono one; image_bytes: the image
    member as stored (its header checked), kept by `decode(..., decode_images=False)` in place of the image."""

    key: str
    kp2d: np.ndarray | None
    meta: dict[str, Any]
    image: np.ndarray | None = None
    pose3d: np.ndarray | None = None
    pose3d_mask: np.ndarray | None = None
    heatmaps: np.ndarray | None = None
    pose3d_h36m: np.ndarray | None = None
    image_format: str = "jpg"
    extra: dict[str, Any] = field(default_factory=dict)  # decoded-only info (e.g. shard url)
    origin: str = ""  # what a recipe made it from (input file and entry), named by errors; not stored
    pelvis3d: np.ndarray | None = None
    views: dict[str, View] = field(default_factory=dict)
    image_bytes: bytes | None = None

    @functools.cached_property
    def camera(self) -> Camera:
        """The stored image's camera, built from meta["camera"] on first use (ValueError if bad; a multi-view
        sample has one per view: `cameras`)."""
        if "views" in self.meta:
            raise ValueError(f"sample {self.key!r} is multi-view ({', '.join(self.meta['views'])}): one camera per "
                             "view (Sample.cameras)")
        return camera_from_dict(self.meta["camera"])

    @functools.cached_property
    def cameras(self) -> dict[str, Camera]:
        """A multi-view sample's stored-image camera per view ({} for a mono sample)."""
        return {name: camera_from_dict(v["camera"]) for name, v in self.meta.get("views", {}).items()}

    @property
    def extrinsics(self) -> dict[str, np.ndarray]:
        """A multi-view sample's (4, 4) camera -> device transform per view, metres ({} for a mono sample)."""
        return {name: np.array(v["extrinsics"], np.float64) for name, v in self.meta.get("views", {}).items()}

    def one_view(self, name: str) -> Sample:
        """View `name` of a multi-view sample as a mono sample: that view's image, kp2d and camera, its pose3d and
        pelvis3d moved from the device frame into that view's camera frame (metres); meta["view"] names it.
        ValueError naming the sample's views when it has no view `name` (or is mono)."""
        if name not in self.views:
            raise ValueError(f"no view {name!r} (the sample's views: {', '.join(self.views) or 'none, a mono sample'})")
        def moved(points: np.ndarray | None) -> np.ndarray | None:
            return None if points is None else to_camera_frame(self.extrinsics[name], points).astype(np.float32)

        meta = {k: v for k, v in self.meta.items() if k != "views"}
        meta.update(camera=self.meta["views"][name]["camera"], view=name)
        view = self.views[name]
        return Sample(key=self.key, kp2d=view.kp2d, meta=meta, image=view.image, pose3d=moved(self.pose3d),
                      pose3d_mask=self.pose3d_mask, image_format=view.image_format, extra=self.extra,
                      origin=self.origin, pelvis3d=moved(self.pelvis3d), image_bytes=view.image_bytes)

    @property
    def has_3d(self) -> bool:
        return self.pose3d is not None


def npy_bytes(array: np.ndarray) -> bytes:
    """An array as .npy bytes (never pickled)."""
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def array_problem(name: str, dtype, shape) -> str | None:
    """Why an array of `dtype` and `shape` cannot be the member `name` (ARRAY_SPECS; a view's `<view>.kp2d.npy`
    as kp2d.npy), or None."""
    spec = name if name in ARRAY_SPECS else name.partition(".")[2]
    want_dtype, want = ARRAY_SPECS[spec]
    shape = tuple(shape)
    if spec == "heatmaps.npy":
        ok, text = len(shape) == 3 and shape[0] == want[0] and shape[1] == shape[2] >= 3, "(15, h, h) with h >= 3"
    else:
        ok, text = shape == want, str(want)
    if ok and isinstance(dtype, np.dtype) and dtype == want_dtype:
        return None
    return f"{name} must be {want_dtype} {text}, got {dtype} {shape}"


def member_problem(name: str, array) -> str | None:
    """Why `array` cannot be the member `name`: its dtype or shape, or non-finite values; or None."""
    problem = array_problem(name, getattr(array, "dtype", type(array).__name__), getattr(array, "shape", ()))
    if problem is None and array.dtype.kind == "f" and not np.isfinite(array).all():
        problem = f"{name} has non-finite values"
    return problem


# header bytes -> dtype, shape, fortran order, data offset
_NPY_HEADERS: dict[bytes, tuple[np.dtype, tuple[int, ...], bool, int]] = {}
_NPY_READERS = {1: np.lib.format.read_array_header_1_0, 2: np.lib.format.read_array_header_2_0}


def _npy_load(data: bytes, name: str) -> np.ndarray:
    """.npy bytes of the member `name` -> array, never unpickling. The header's dtype and shape are checked
    against the schema (array_problem) and the data's length against them before anything is allocated;
    the data is then read with np.frombuffer (copied: writable). A header seen before is not parsed again.
    ValueError gives the whole reason."""
    if len(data) < 10 or data[:6] != b"\x93NUMPY" or data[6] not in _NPY_READERS:
        raise ValueError(f"{name} does not load: not a .npy array (format version 1 or 2)")
    end = 10 + int.from_bytes(data[8:10], "little") if data[6] == 1 else 12 + int.from_bytes(data[8:12], "little")
    parsed = _NPY_HEADERS.get(data[:end])
    if parsed is None:
        header = io.BytesIO(data[:end])
        header.seek(8)
        try:
            shape, fortran, dtype = _NPY_READERS[data[6]](header)
        except ValueError as e:
            raise ValueError(f"{name} does not load: {e}") from None
        parsed = (dtype, shape, fortran, end)
        if len(_NPY_HEADERS) < 256:
            _NPY_HEADERS[data[:end]] = parsed
    dtype, shape, fortran, offset = parsed
    if dtype.hasobject:
        raise ValueError(f"{name} does not load: a pickled (object) array, refused")
    if problem := array_problem(name, dtype, shape):
        raise ValueError(problem)
    count = math.prod(shape)
    if len(data) - offset != count * dtype.itemsize:
        raise ValueError(f"{name} does not load: {len(data) - offset} data bytes, the header says {shape} {dtype}")
    array = np.frombuffer(data, dtype, count, offset)
    return array.reshape(shape[::-1]).T.copy() if fortran else array.reshape(shape).copy()


def meta_problem(meta: Mapping[str, Any]) -> str | None:
    """Why `meta` is not a valid json member (META_FIELDS' types, action_category 0-8 or null, a valid camera
    of at most MAX_IMAGE_SIDE px a side, or for a multi-view sample valid `views` instead), or None."""
    checked = _checked_meta(meta)
    return checked if isinstance(checked, str) else None


def extrinsics_problem(value: Any) -> str | None:
    """Why `value` is not a view's extrinsics, the (4, 4) camera -> device rigid transform in metres as nested
    lists (finite numbers, last row 0 0 0 1, a rotation within ROTATION_TOLERANCE with det +1, the camera at most
    MAX_VIEW_OFFSET from the device origin), or None."""
    if not (isinstance(value, list) and len(value) == 4 and all(
            isinstance(r, list) and len(r) == 4 and all(type(v) in (int, float) and v - v == 0 for v in r)
            for r in value)):
        return f"must be 4 rows of 4 finite numbers, got {value!r}"
    m = np.array(value, np.float64)
    if m[3].tolist() != [0.0, 0.0, 0.0, 1.0]:
        return f"the last row must be [0, 0, 0, 1], got {m[3].tolist()}"
    rot = m[:3, :3]
    off, det = np.abs(rot.T @ rot - np.eye(3)).max(), np.linalg.det(rot)
    if off > ROTATION_TOLERANCE or det <= 0:
        return f"the 3 x 3 part is not a rotation (|R^T R - I| = {off:.2g}, det {det:.3g})"
    if (offset := float(np.linalg.norm(m[:3, 3]))) > MAX_VIEW_OFFSET:
        return f"the camera is {offset:.3g} m from the device origin, more than {MAX_VIEW_OFFSET:g} m (not metres?)"
    return None


def _checked_camera(d: Any, field_name: str) -> Camera | str:
    """The camera of a json camera object (field_name names it in the reason), or why it is not one."""
    try:
        camera = camera_from_dict(d)
    except ValueError as e:
        return f"json {field_name}: {e}"
    if max(camera.width, camera.height) > MAX_IMAGE_SIDE:
        return f"json {field_name}: {camera.width}x{camera.height} exceeds {MAX_IMAGE_SIDE} px a side"
    return camera


def _checked_views(views: Any) -> dict[str, Camera] | str:
    """The camera per view of a json `views` field, or why it is not one."""
    if not isinstance(views, dict) or len(views) < 2:
        return f"json 'views' must be an object of at least 2 views, got {views!r}"
    cameras = {}
    for name, view in views.items():
        if not _VIEW_MEMBER.fullmatch(f"{name}.jpg") or name in RESERVED_VIEW_NAMES:
            return f"json 'views': view name {name!r} must be lowercase letters, digits and '_', starting with a " \
                   "letter, and not a member's name"
        if not isinstance(view, dict) or set(view) != {"camera", "extrinsics"}:
            keys = sorted(view) if isinstance(view, dict) else type(view).__name__
            return f"json 'views' {name!r} must be an object with 'camera' and 'extrinsics', got {keys}"
        camera = _checked_camera(view["camera"], f"'views' {name!r} 'camera'")
        if isinstance(camera, str):
            return camera
        if reason := extrinsics_problem(view["extrinsics"]):
            return f"json 'views' {name!r} 'extrinsics': {reason}"
        cameras[name] = camera
    return cameras


def _checked_meta(meta: Mapping[str, Any]) -> Camera | dict[str, Camera] | str:
    """meta_problem's reason, or the camera of a valid json member (a multi-view one: the camera per view)."""
    multiview = "views" in meta
    fields = {f: t for f, t in META_FIELDS.items() if not (multiview and f == "camera")}
    missing = [f for f in fields if f not in meta]
    if missing:
        return f"json lacks {missing}"
    if multiview and "camera" in meta:
        return "json has both 'camera' and 'views' (a multi-view sample has one camera per view, in 'views')"
    for name, types in fields.items():
        value = meta[name]
        if not isinstance(value, types) or isinstance(value, bool):
            return f"json {name!r} must be {' or '.join('null' if t is type(None) else t.__name__ for t in types)}, " \
                   f"got {value!r}"
    category = meta["action_category"]
    if category is not None and not 0 <= category < len(CATEGORIES):
        return f"json 'action_category' must be 0-{len(CATEGORIES) - 1} or null, got {category}"
    return _checked_views(meta["views"]) if multiview else _checked_camera(meta["camera"], "'camera'")


def image_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) read from a PNG or JPEG header without decoding, or None when there is none."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR" and len(data) >= 24:
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    pos = 2 if data[:2] == b"\xff\xd8" else len(data)
    while pos + 9 <= len(data) and data[pos] == 0xFF:  # JPEG segments up to the frame header (SOFn)
        marker = data[pos + 1]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            return int.from_bytes(data[pos + 7:pos + 9], "big"), int.from_bytes(data[pos + 5:pos + 7], "big")
        pos += 1 if marker == 0xFF else 2 if 0xD0 <= marker <= 0xD8 or marker == 0x01 else \
            2 + int.from_bytes(data[pos + 2:pos + 4], "big")
    return None


def validate(sample: Sample, shard: str = "<memory>") -> None:
    """Raise SampleError unless the sample follows the schema: the json member (meta_problem), the arrays'
    dtypes, shapes and finite values, the image's size against the camera's (each view's against its own)."""
    if reason := meta_problem(sample.meta):
        raise SampleError(shard, sample.key, reason)
    _validate_members(sample, shard)


def _validate_members(sample: Sample, shard: str) -> None:
    """validate() once the json member is known to be valid."""

    def fail(reason: str):
        raise SampleError(shard, sample.key, reason)

    if not sample.key or "." in sample.key or "/" in sample.key:
        fail("key must be non-empty and contain no '.' or '/'")
    multiview = "views" in sample.meta
    if multiview:
        _validate_views(sample, fail)
    else:
        if sample.views:
            fail(f"views {sorted(sample.views)} but the json lists no 'views'")
        camera = sample.camera
        if sample.kp2d is None:
            fail("missing kp2d.npy")
        _check_kp2d("kp2d.npy", sample.kp2d, fail)
    if sample.pose3d_mask is not None and sample.pose3d is None:
        fail("pose3d_mask.npy without pose3d.npy")
    if sample.pelvis3d is not None and sample.pose3d is None:
        fail("pelvis3d.npy without pose3d.npy")
    for name, array in (("pose3d.npy", sample.pose3d), ("pose3d_mask.npy", sample.pose3d_mask),
                        ("pose3d_h36m.npy", sample.pose3d_h36m), ("heatmaps.npy", sample.heatmaps),
                        ("pelvis3d.npy", sample.pelvis3d)):
        if array is not None and (reason := member_problem(name, array)):
            fail(reason)
    if not multiview and sample.image is not None:
        _check_image("image", sample.image, sample.image_format, camera, fail)


def _check_kp2d(name: str, kp2d: np.ndarray, fail) -> None:
    """A (15, 3) kp2d member `name`: dtype, shape, finite values, visibility 0 / 1 / 2."""
    if reason := member_problem(name, kp2d):
        fail(reason)
    if not set(kp2d[:, 2].tolist()) <= {0.0, 1.0, 2.0}:
        fail(f"{name} visibility must be 0, 1 or 2, got {sorted(set(kp2d[:, 2].tolist()))}")


def _check_image(label: str, img: np.ndarray, image_format: str, camera: Camera, fail) -> None:
    """An (H, W, 3) uint8 image of `camera`'s size, in a known format; `label` names it in the reason."""
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        fail(f"{label} must be uint8 (H, W, 3), got {img.dtype} {img.shape}")
    if (img.shape[1], img.shape[0]) != (camera.width, camera.height):
        fail(f"{label} is {img.shape[1]}x{img.shape[0]} but the camera says {camera.width}x{camera.height}")
    if image_format not in IMAGE_EXTS:
        fail(f"{label} format must be one of {IMAGE_EXTS}")


def _validate_views(sample: Sample, fail) -> None:
    """The views of a multi-view sample against its json's: the same names, each view's kp2d, all images or none,
    each image of its view camera's size; nothing per view held by the sample itself."""
    own = [name for name, v in (("kp2d.npy", sample.kp2d), ("image", sample.image), ("heatmaps.npy", sample.heatmaps),
                                ("pose3d_h36m.npy", sample.pose3d_h36m)) if v is not None]
    if own:
        fail(f"a multi-view sample holds its images and 2D per view: it has {own} of its own")
    listed = list(sample.meta["views"])
    if sorted(sample.views) != sorted(listed):
        fail(f"views {sorted(sample.views)} but the json lists {sorted(listed)}")
    with_image = [n for n in listed if sample.views[n].image is not None]
    if with_image and len(with_image) != len(listed):
        fail(f"only views {with_image} have an image: every view has one, or none does")
    for name in listed:
        view = sample.views[name]
        _check_kp2d(f"{name}.kp2d.npy", view.kp2d, fail)
        if view.image is not None:
            _check_image(f"{name} image", view.image, view.image_format, sample.cameras[name], fail)


def _image_bytes(image: np.ndarray, ext: str, key: str) -> bytes:
    """(H, W, 3) uint8 RGB -> JPEG (quality JPEG_QUALITY) or PNG bytes."""
    params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY] if ext == "jpg" else []
    ok, buf = cv2.imencode("." + ext, cv2.cvtColor(image, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise SampleError("<memory>", key, f"could not encode image as {ext}")
    return buf.tobytes()


def encode(sample: Sample) -> dict[str, Any]:
    """Sample -> webdataset dict {"__key__": key, ext: bytes}. Validates first."""
    validate(sample)
    out: dict[str, Any] = {"__key__": sample.key}
    if sample.kp2d is not None:
        out["kp2d.npy"] = npy_bytes(sample.kp2d)
    out["json"] = json.dumps(sample.meta, sort_keys=True).encode()
    if sample.image is not None:
        out[sample.image_format] = _image_bytes(sample.image, sample.image_format, sample.key)
    for name, view in sample.views.items():
        out[f"{name}.kp2d.npy"] = npy_bytes(view.kp2d)
        if view.image is not None:
            out[f"{name}.{view.image_format}"] = _image_bytes(view.image, view.image_format, sample.key)
    for name, array in (("pose3d.npy", sample.pose3d), ("pose3d_mask.npy", sample.pose3d_mask),
                        ("pose3d_h36m.npy", sample.pose3d_h36m), ("heatmaps.npy", sample.heatmaps),
                        ("pelvis3d.npy", sample.pelvis3d)):
        if array is not None:
            out[name] = npy_bytes(array)
    return out


def decode_image(data: bytes) -> np.ndarray | None:
    """JPEG/PNG bytes -> (H, W, 3) uint8 RGB, or None when undecodable."""
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR_RGB)  # the decoder writes RGB: no conversion


def _view_member(member: str) -> str | None:
    """The view name of a member `<view>.jpg`, `<view>.png` or `<view>.kp2d.npy`, else None."""
    found = _VIEW_MEMBER.fullmatch(member)
    return found[1] if found and found[1] not in RESERVED_VIEW_NAMES else None


def decode(raw: Mapping[str, Any], shard: str | None = None, decode_images: bool = True) -> Sample:
    """webdataset dict (bytes per member) -> validated Sample; SampleError names shard, key and reason.

    The json is checked first (meta_problem), then every declared size before it is allocated: array headers
    (_npy_load) and the image header's width and height against the camera's (a view's against its own).
    decode_images=False skips image decoding (pose-only use, or decoding later: the member's bytes are kept in
    `image_bytes`); the image header is still checked. A sample with
    view members (`<view>.kp2d.npy`, ...) is multi-view: its json lists the same views, each with its kp2d.
    """
    key = str(raw.get("__key__", "?"))
    shard = shard or str(raw.get("__url__", "<memory>"))

    def fail(reason: str):
        raise SampleError(shard, key, reason)

    members = {k for k in raw if not k.startswith("__")}
    view_members = {m for m in members - set(MEMBER_EXTS) if _view_member(m)}
    unknown = members - set(MEMBER_EXTS) - view_members
    if unknown:
        fail(f"unexpected members {sorted(unknown)} (a key with a dot, or a foreign file)")
    for required in ("json",) if view_members else ("json", "kp2d.npy"):
        if required not in members:
            fail(f"missing {required}")
    images = [e for e in IMAGE_EXTS if e in members]
    if len(images) > 1:
        fail("more than one image member")
    try:
        meta = json.loads(raw["json"])
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        fail(f"json does not parse: {e}")
    if not isinstance(meta, dict):
        fail("json is not an object")
    camera = _checked_meta(meta)
    if isinstance(camera, str):
        fail(camera)
    views: dict[str, View] = {}
    if "views" in meta:
        views = _decode_views(raw, members, view_members, camera, decode_images, fail)
    elif view_members:
        fail(f"unexpected members {sorted(view_members)} (view members, but the json lists no 'views')")
    arrays = {}
    for name in ARRAY_MEMBERS:
        if name in members:
            try:
                arrays[name] = _npy_load(raw[name], name)
            except ValueError as e:
                fail(str(e))
    image = _decode_image_member(raw, images[0], camera, decode_images, fail) if images else None
    has_image = bool(images) or any(m.endswith((".jpg", ".png")) for m in view_members)
    sample = Sample(key=key, kp2d=arrays.get("kp2d.npy"), meta=meta, image=image,
                    pose3d=arrays.get("pose3d.npy"), pose3d_mask=arrays.get("pose3d_mask.npy"),
                    heatmaps=arrays.get("heatmaps.npy"), pose3d_h36m=arrays.get("pose3d_h36m.npy"),
                    pelvis3d=arrays.get("pelvis3d.npy"), views=views,
                    image_format=images[0] if images else "jpg", extra={"shard": shard, "has_image": has_image},
                    image_bytes=raw[images[0]] if images and image is None else None)
    sample.__dict__["cameras" if views else "camera"] = camera  # the cached property, from the check above
    _validate_members(sample, shard)
    return sample


def _decode_image_member(raw: Mapping[str, Any], member: str, camera: Camera, decode_images: bool,
                         fail) -> np.ndarray | None:
    """The image member `member` (its header's size checked against `camera` first), decoded unless not asked."""
    size = image_size(raw[member])
    if size is None:
        fail(f"{member} does not decode (no PNG / JPEG header)")
    if size != (camera.width, camera.height):
        fail(f"{member} is {size[0]}x{size[1]} but the camera says {camera.width}x{camera.height}")
    image = decode_image(raw[member]) if decode_images else None
    if decode_images and image is None:
        fail(f"{member} does not decode")
    return image


def _decode_views(raw: Mapping[str, Any], members: set[str], view_members: set[str], cameras: dict[str, Camera],
                  decode_images: bool, fail) -> dict[str, View]:
    """The View per view the json lists: its kp2d (required) and image (every view has one, or none)."""
    own = sorted(m for m in members if m in PER_VIEW)
    if own:
        fail(f"a multi-view sample holds its images and 2D per view: unexpected members {own}")
    strays = sorted(m for m in view_members if _view_member(m) not in cameras)
    if strays:
        fail(f"unexpected members {strays} (views the json does not list: it lists {list(cameras)})")
    has_images = {name: [e for e in IMAGE_EXTS if f"{name}.{e}" in members] for name in cameras}
    with_image = [name for name, exts in has_images.items() if exts]
    views = {}
    for name, camera in cameras.items():
        if f"{name}.kp2d.npy" not in members:
            fail(f"missing {name}.kp2d.npy")
        if len(has_images[name]) > 1:
            fail(f"more than one image member of view {name!r}")
        if with_image and not has_images[name]:
            fail(f"missing {name}.jpg or {name}.png (views {with_image} have an image: every view has one, or none)")
        try:
            kp2d = _npy_load(raw[f"{name}.kp2d.npy"], f"{name}.kp2d.npy")
        except ValueError as e:
            fail(str(e))
        ext = has_images[name][0] if has_images[name] else "jpg"
        image = _decode_image_member(raw, f"{name}.{ext}", camera, decode_images, fail) if has_images[name] else None
        views[name] = View(kp2d=kp2d, image=image, image_format=ext,
                           image_bytes=raw[f"{name}.{ext}"] if has_images[name] and image is None else None)
    return views


def make_meta(source: str, split: str, camera: Camera | None, subject: str = "", sequence: str = "", frame: int = 0,
              action: str | None = None, action_category: int | None = None, **extra: Any) -> dict[str, Any]:
    """The json member, with every required field present: `camera` for a mono sample; None for a multi-view one,
    with views=views_meta(...) among `extra`."""
    meta = {"source": source, "split": split, "subject": subject, "sequence": sequence, "frame": int(frame),
            "action": action, "action_category": action_category, **extra}
    if camera is not None:
        meta["camera"] = camera.to_dict()
    return meta


def views_meta(views: Mapping[str, tuple[Camera, np.ndarray]]) -> dict[str, dict[str, Any]]:
    """{view: (stored-image camera, (4, 4) camera -> device extrinsics in metres)} -> the json's `views` field."""
    return {name: {"camera": camera.to_dict(), "extrinsics": np.asarray(ext, np.float64).tolist()}
            for name, (camera, ext) in views.items()}
