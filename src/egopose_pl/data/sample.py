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
  <key>.json              source, split, subject, sequence, frame, action, action_category, camera
                          ({model, params, width, height} of the stored image) and source-specific extras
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
from ..camera import Camera, camera_from_dict
from ..errors import InputError
from ..skeleton import H36M_JOINTS, NUM_HEATMAP_JOINTS, NUM_JOINTS

KP2D_SHAPE = (NUM_HEATMAP_JOINTS, 3)
POSE3D_SHAPE = (NUM_JOINTS, 3)
IMAGE_EXTS = ("jpg", "png")
MEMBER_EXTS = IMAGE_EXTS + ("kp2d.npy", "pose3d.npy", "pose3d_mask.npy", "pose3d_h36m.npy", "heatmaps.npy", "json")
ARRAY_MEMBERS = ("kp2d.npy", "pose3d.npy", "pose3d_mask.npy", "pose3d_h36m.npy", "heatmaps.npy")
# json field -> accepted types (bool is never accepted as an int)
META_FIELDS: dict[str, tuple[type, ...]] = {
    "source": (str,), "split": (str,), "subject": (str,), "sequence": (str,), "frame": (int,),
    "action": (str, type(None)), "action_category": (int, type(None)), "camera": (dict,)}
# array member -> (dtype, shape); heatmaps are (15, h, h) with any h >= 3
ARRAY_SPECS: dict[str, tuple[np.dtype, tuple[int, ...]]] = {
    "kp2d.npy": (np.dtype(np.float32), KP2D_SHAPE), "pose3d.npy": (np.dtype(np.float32), POSE3D_SHAPE),
    "pose3d_mask.npy": (np.dtype(np.bool_), (NUM_JOINTS,)),
    "pose3d_h36m.npy": (np.dtype(np.float32), (len(H36M_JOINTS), 3)),
    "heatmaps.npy": (np.dtype(np.float16), (NUM_HEATMAP_JOINTS,))}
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
class Sample:
    """One frame. Shapes: kp2d (15, 3), pose3d (16, 3) metres or None, image (H, W, 3) uint8 RGB or None,
    heatmaps (15, h, h) float16 or None (a detector's maps on the stored image's grid), pose3d_h36m (17, 3)
    metres or None (Human3.6M's own joints)."""

    key: str
    kp2d: np.ndarray
    meta: dict[str, Any]
    image: np.ndarray | None = None
    pose3d: np.ndarray | None = None
    pose3d_mask: np.ndarray | None = None
    heatmaps: np.ndarray | None = None
    pose3d_h36m: np.ndarray | None = None
    image_format: str = "jpg"
    extra: dict[str, Any] = field(default_factory=dict)  # decoded-only info (e.g. shard url)
    origin: str = ""  # what a recipe made it from (input file and entry), named by errors; not stored

    @functools.cached_property
    def camera(self) -> Camera:
        """The stored image's camera, built from meta["camera"] on first use (ValueError if bad)."""
        return camera_from_dict(self.meta["camera"])

    @property
    def has_3d(self) -> bool:
        return self.pose3d is not None


def npy_bytes(array: np.ndarray) -> bytes:
    """An array as .npy bytes (never pickled)."""
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def array_problem(name: str, dtype, shape) -> str | None:
    """Why an array of `dtype` and `shape` cannot be the member `name` (ARRAY_SPECS), or None."""
    want_dtype, want = ARRAY_SPECS[name]
    shape = tuple(shape)
    if name == "heatmaps.npy":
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
    of at most MAX_IMAGE_SIDE px a side), or None."""
    checked = _checked_meta(meta)
    return checked if isinstance(checked, str) else None


def _checked_meta(meta: Mapping[str, Any]) -> Camera | str:
    """meta_problem's reason, or the camera of a valid json member."""
    missing = [f for f in META_FIELDS if f not in meta]
    if missing:
        return f"json lacks {missing}"
    for name, types in META_FIELDS.items():
        value = meta[name]
        if not isinstance(value, types) or isinstance(value, bool):
            return f"json {name!r} must be {' or '.join('null' if t is type(None) else t.__name__ for t in types)}, " \
                   f"got {value!r}"
    category = meta["action_category"]
    if category is not None and not 0 <= category < len(CATEGORIES):
        return f"json 'action_category' must be 0-{len(CATEGORIES) - 1} or null, got {category}"
    try:
        camera = camera_from_dict(meta["camera"])
    except ValueError as e:
        return f"json 'camera': {e}"
    if max(camera.width, camera.height) > MAX_IMAGE_SIDE:
        return f"json 'camera': {camera.width}x{camera.height} exceeds {MAX_IMAGE_SIDE} px a side"
    return camera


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
    dtypes, shapes and finite values, the image's size against the camera's."""
    if reason := meta_problem(sample.meta):
        raise SampleError(shard, sample.key, reason)
    _validate_members(sample, shard)


def _validate_members(sample: Sample, shard: str) -> None:
    """validate() once the json member is known to be valid."""

    def fail(reason: str):
        raise SampleError(shard, sample.key, reason)

    if not sample.key or "." in sample.key or "/" in sample.key:
        fail("key must be non-empty and contain no '.' or '/'")
    camera = sample.camera
    if reason := member_problem("kp2d.npy", sample.kp2d):
        fail(reason)
    if not set(sample.kp2d[:, 2].tolist()) <= {0.0, 1.0, 2.0}:
        fail(f"kp2d.npy visibility must be 0, 1 or 2, got {sorted(set(sample.kp2d[:, 2].tolist()))}")
    if sample.pose3d_mask is not None and sample.pose3d is None:
        fail("pose3d_mask.npy without pose3d.npy")
    for name, array in (("pose3d.npy", sample.pose3d), ("pose3d_mask.npy", sample.pose3d_mask),
                        ("pose3d_h36m.npy", sample.pose3d_h36m), ("heatmaps.npy", sample.heatmaps)):
        if array is not None and (reason := member_problem(name, array)):
            fail(reason)
    if sample.image is not None:
        img = sample.image
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            fail(f"image must be uint8 (H, W, 3), got {img.dtype} {img.shape}")
        if (img.shape[1], img.shape[0]) != (camera.width, camera.height):
            fail(f"image is {img.shape[1]}x{img.shape[0]} but the camera says {camera.width}x{camera.height}")
        if sample.image_format not in IMAGE_EXTS:
            fail(f"image format must be one of {IMAGE_EXTS}")


def encode(sample: Sample) -> dict[str, Any]:
    """Sample -> webdataset dict {"__key__": key, ext: bytes}. Validates first."""
    validate(sample)
    out: dict[str, Any] = {"__key__": sample.key, "kp2d.npy": npy_bytes(sample.kp2d),
                           "json": json.dumps(sample.meta, sort_keys=True).encode()}
    if sample.image is not None:
        ext = sample.image_format
        params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY] if ext == "jpg" else []
        ok, buf = cv2.imencode("." + ext, cv2.cvtColor(sample.image, cv2.COLOR_RGB2BGR), params)
        if not ok:
            raise SampleError("<memory>", sample.key, f"could not encode image as {ext}")
        out[ext] = buf.tobytes()
    if sample.pose3d is not None:
        out["pose3d.npy"] = npy_bytes(sample.pose3d)
    if sample.pose3d_mask is not None:
        out["pose3d_mask.npy"] = npy_bytes(sample.pose3d_mask)
    if sample.pose3d_h36m is not None:
        out["pose3d_h36m.npy"] = npy_bytes(sample.pose3d_h36m)
    if sample.heatmaps is not None:
        out["heatmaps.npy"] = npy_bytes(sample.heatmaps)
    return out


def decode_image(data: bytes) -> np.ndarray | None:
    """JPEG/PNG bytes -> (H, W, 3) uint8 RGB, or None when undecodable."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return None if img is None else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def decode(raw: Mapping[str, Any], shard: str | None = None, decode_images: bool = True) -> Sample:
    """webdataset dict (bytes per member) -> validated Sample; SampleError names shard, key and reason.

    The json is checked first (meta_problem), then every declared size before it is allocated: array headers
    (_npy_load) and the image header's width and height against the camera's. decode_images=False skips
    image decoding (pose-only use); the image header is still checked.
    """
    key = str(raw.get("__key__", "?"))
    shard = shard or str(raw.get("__url__", "<memory>"))

    def fail(reason: str):
        raise SampleError(shard, key, reason)

    members = {k for k in raw if not k.startswith("__")}
    unknown = members - set(MEMBER_EXTS)
    if unknown:
        fail(f"unexpected members {sorted(unknown)} (a key with a dot, or a foreign file)")
    for required in ("json", "kp2d.npy"):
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
    arrays = {}
    for name in ARRAY_MEMBERS:
        if name in members:
            try:
                arrays[name] = _npy_load(raw[name], name)
            except ValueError as e:
                fail(str(e))
    image = None
    if images:
        size = image_size(raw[images[0]])
        if size is None:
            fail(f"{images[0]} does not decode (no PNG / JPEG header)")
        if size != (camera.width, camera.height):
            fail(f"{images[0]} is {size[0]}x{size[1]} but the camera says {camera.width}x{camera.height}")
        image = decode_image(raw[images[0]]) if decode_images else None
        if decode_images and image is None:
            fail(f"{images[0]} does not decode")
    sample = Sample(key=key, kp2d=arrays["kp2d.npy"], meta=meta, image=image,
                    pose3d=arrays.get("pose3d.npy"), pose3d_mask=arrays.get("pose3d_mask.npy"),
                    heatmaps=arrays.get("heatmaps.npy"), pose3d_h36m=arrays.get("pose3d_h36m.npy"),
                    image_format=images[0] if images else "jpg", extra={"shard": shard, "has_image": bool(images)})
    sample.__dict__["camera"] = camera  # the cached property, from the check above
    _validate_members(sample, shard)
    return sample


def make_meta(source: str, split: str, camera: Camera, subject: str = "", sequence: str = "", frame: int = 0,
              action: str | None = None, action_category: int | None = None, **extra: Any) -> dict[str, Any]:
    """The json member, with every required field present."""
    return {"source": source, "split": split, "subject": subject, "sequence": sequence, "frame": int(frame),
            "action": action, "action_category": action_category, "camera": camera.to_dict(), **extra}
