"""The Sample schema: one webdataset sample per frame, the same keys for every source.

Members of a sample `<key>` (keys contain no dots):
  <key>.jpg | <key>.png   RGB image as stored (absent in pose-only samples)
  <key>.kp2d.npy          float32 (15, 3): x, y in stored-image pixels, visibility 0 unlabelled,
                          1 labelled but not visible (occluded, or out of view: x, y outside the image),
                          2 visible (heatmap joint order, skeleton.HEATMAP_JOINTS)
  <key>.pose3d.npy        float32 (16, 3), metres, camera frame, absolute (skeleton.JOINTS); absent
                          when the source has no 3D
  <key>.pose3d_mask.npy   bool (16,): which joints of pose3d are known (absent = all known)
  <key>.heatmaps.npy      float16 (15, h, h), h >= 3, finite: a 2D detector's heatmaps of the stored image
                          (optional; heatmap joint order). The grid covers the stored W x H image: cell
                          (i, j) is centred at stored pixel x = (j + 0.5) * W / h - 0.5, y = (i + 0.5) * H / h - 0.5
                          (heatmaps.py's convention once the image is resized to the model input)
  <key>.json              source, split, subject, sequence, frame, action, action_category, camera
                          ({model, params, width, height} of the stored image) and source-specific extras
Arrays are plain .npy (never pickled); images decode with OpenCV.
"""

from __future__ import annotations

import ast
import functools
import io
import json
import re
from dataclasses import dataclass, field
from typing import Any, Mapping

import cv2
import numpy as np

from ..camera import Camera, camera_from_dict
from ..skeleton import NUM_HEATMAP_JOINTS, NUM_JOINTS

KP2D_SHAPE = (NUM_HEATMAP_JOINTS, 3)
POSE3D_SHAPE = (NUM_JOINTS, 3)
IMAGE_EXTS = ("jpg", "png")
MEMBER_EXTS = IMAGE_EXTS + ("kp2d.npy", "pose3d.npy", "pose3d_mask.npy", "heatmaps.npy", "json")
ARRAY_MEMBERS = ("kp2d.npy", "pose3d.npy", "pose3d_mask.npy", "heatmaps.npy")
META_FIELDS = ("source", "split", "subject", "sequence", "frame", "action", "action_category", "camera")
JPEG_QUALITY = 95


class SampleError(ValueError):
    """A bad sample; the message names the shard, the key and the reason.

    SampleError(text) with one argument is how PyTorch re-raises a DataLoader worker's exception in the
    main process (the worker's traceback as text, its last SampleError line the original message): the
    main process gets a SampleError too, with shard / key / reason read back from that line.
    """

    def __init__(self, shard: str, key: str | None = None, reason: str | None = None):
        if key is None and reason is None:
            text, found = shard, _ORIGINAL.findall(shard)
            shard, key, reason = (found[-1][0], ast.literal_eval(found[-1][1]), found[-1][2]) if found \
                else ("?", "?", text)
            super().__init__(text)
        else:
            super().__init__(f"{shard}: sample {key!r}: {reason}")
        self.shard, self.key, self.reason = shard, key, reason


_ORIGINAL = re.compile(r"SampleError: (.*): sample ('[^'\n]*'|\"[^\"\n]*\"): (.*)")  # a worker's message line


@dataclass
class Sample:
    """One frame. Shapes: kp2d (15, 3), pose3d (16, 3) metres or None, image (H, W, 3) uint8 RGB or None,
    heatmaps (15, h, h) float16 or None (a detector's maps on the stored image's grid)."""

    key: str
    kp2d: np.ndarray
    meta: dict[str, Any]
    image: np.ndarray | None = None
    pose3d: np.ndarray | None = None
    pose3d_mask: np.ndarray | None = None
    heatmaps: np.ndarray | None = None
    image_format: str = "jpg"
    extra: dict[str, Any] = field(default_factory=dict)  # decoded-only info (e.g. shard url)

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


# header -> dtype, shape, size, fortran, offset
_NPY_HEADERS: dict[bytes, tuple[np.dtype, tuple[int, ...], int, bool, int]] = {}


def _npy_load(data: bytes) -> np.ndarray:
    """.npy bytes -> array, never unpickling (np.load(..., allow_pickle=False), whose errors a new
    header gets). Headers repeat across samples: a header seen before skips numpy's parser and the data
    is read with np.frombuffer (copied: writable); a size mismatch raises ValueError."""
    if len(data) < 10 or data[:6] != b"\x93NUMPY":
        return np.load(io.BytesIO(data), allow_pickle=False)  # numpy's own error for non-npy bytes
    end = 10 + int.from_bytes(data[8:10], "little") if data[6] == 1 else 12 + int.from_bytes(data[8:12], "little")
    parsed = _NPY_HEADERS.get(data[:end])
    if parsed is None:  # numpy parses (and checks) this header once; the data starts right after it
        array = np.load(io.BytesIO(data), allow_pickle=False)
        if len(_NPY_HEADERS) < 256:
            _NPY_HEADERS[data[:end]] = (array.dtype, array.shape, array.size,
                                        array.flags.f_contiguous and not array.flags.c_contiguous, end)
        return array
    dtype, shape, count, fortran, offset = parsed
    if len(data) - offset != count * dtype.itemsize:
        raise ValueError(f"npy data is {len(data) - offset} bytes, header says {shape} {dtype}")
    array = np.frombuffer(data, dtype, count, offset)
    return array.reshape(shape[::-1]).T.copy() if fortran else array.reshape(shape).copy()


def heatmaps_problem(maps) -> str | None:
    """Why `maps` is not a valid heatmaps.npy member (float16 (15, h, h), h >= 3, finite), or None."""
    shape, dtype = getattr(maps, "shape", ()), getattr(maps, "dtype", type(maps))
    if dtype != np.float16 or len(shape) != 3 or shape[0] != NUM_HEATMAP_JOINTS or shape[1] != shape[2] \
            or shape[1] < 3:
        return f"heatmaps.npy must be float16 ({NUM_HEATMAP_JOINTS}, h, h) with h >= 3, got {dtype} {shape}"
    if not np.isfinite(maps).all():
        return "heatmaps.npy has non-finite values"
    return None


def validate(sample: Sample, shard: str = "<memory>") -> None:
    """Raise SampleError unless the sample follows the schema (shapes, dtypes, finite values, camera)."""

    def fail(reason: str):
        raise SampleError(shard, sample.key, reason)

    if not sample.key or "." in sample.key or "/" in sample.key:
        fail("key must be non-empty and contain no '.' or '/'")
    missing = [f for f in META_FIELDS if f not in sample.meta]
    if missing:
        fail(f"json lacks {missing}")
    try:
        camera = sample.camera
    except (ValueError, TypeError) as e:
        fail(f"json 'camera': {e}")
    kp = sample.kp2d
    if not isinstance(kp, np.ndarray) or kp.shape != KP2D_SHAPE or kp.dtype != np.float32:
        fail(f"kp2d.npy must be float32 {KP2D_SHAPE}, got {getattr(kp, 'dtype', type(kp))} {getattr(kp, 'shape', '')}")
    if not np.isfinite(kp).all():
        fail("kp2d.npy has non-finite values")
    if not set(kp[:, 2].tolist()) <= {0.0, 1.0, 2.0}:
        fail(f"kp2d.npy visibility must be 0, 1 or 2, got {sorted(set(kp[:, 2].tolist()))}")
    if sample.pose3d is not None:
        p = sample.pose3d
        if not isinstance(p, np.ndarray) or p.shape != POSE3D_SHAPE or p.dtype != np.float32:
            fail(f"pose3d.npy must be float32 {POSE3D_SHAPE}, "
                 f"got {getattr(p, 'dtype', type(p))} {getattr(p, 'shape', '')}")
        if not np.isfinite(p).all():
            fail("pose3d.npy has non-finite values")
    if sample.pose3d_mask is not None:
        m = sample.pose3d_mask
        if sample.pose3d is None:
            fail("pose3d_mask.npy without pose3d.npy")
        if m.shape != (NUM_JOINTS,) or m.dtype != np.bool_:
            fail(f"pose3d_mask.npy must be bool ({NUM_JOINTS},), got {m.dtype} {m.shape}")
    if sample.heatmaps is not None and (reason := heatmaps_problem(sample.heatmaps)):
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
    if sample.heatmaps is not None:
        out["heatmaps.npy"] = npy_bytes(sample.heatmaps)
    return out


def decode_image(data: bytes) -> np.ndarray | None:
    """JPEG/PNG bytes -> (H, W, 3) uint8 RGB, or None when undecodable."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return None if img is None else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def decode(raw: Mapping[str, Any], shard: str | None = None, decode_images: bool = True) -> Sample:
    """webdataset dict (bytes per member) -> validated Sample; SampleError names shard, key and reason.

    decode_images=False skips image decoding (pose-only use); the image bytes are still required to
    be absent or present consistently with nothing else.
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
    arrays = {}
    for name in ARRAY_MEMBERS:
        if name in members:
            try:
                arrays[name] = _npy_load(raw[name])
            except (ValueError, OSError, EOFError) as e:
                fail(f"{name} does not load: {e}")
    image = None
    if images and decode_images:
        image = decode_image(raw[images[0]])
        if image is None:
            fail(f"{images[0]} does not decode")
    sample = Sample(key=key, kp2d=arrays["kp2d.npy"], meta=meta, image=image,
                    pose3d=arrays.get("pose3d.npy"), pose3d_mask=arrays.get("pose3d_mask.npy"),
                    heatmaps=arrays.get("heatmaps.npy"),
                    image_format=images[0] if images else "jpg", extra={"shard": shard, "has_image": bool(images)})
    validate(sample, shard)
    return sample


def make_meta(source: str, split: str, camera: Camera, subject: str = "", sequence: str = "", frame: int = 0,
              action: str | None = None, action_category: int | None = None, **extra: Any) -> dict[str, Any]:
    """The json member, with every required field present."""
    return {"source": source, "split": split, "subject": subject, "sequence": sequence, "frame": int(frame),
            "action": action, "action_category": action_category, "camera": camera.to_dict(), **extra}
