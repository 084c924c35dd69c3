"""Human3.6M recipe: the widely used npz (imgname, center, scale, part, S) + cameras -> front-facing Samples
with 3D.

`python data_recipes/h36m.py --npz h36m_train.npz [more.npz] --images DIR --cameras cameras.json|.pkl
 --protocol 1 --out DIR`

- npz members: imgname (N,) str (e.g. `images/S9_Directions_1.54138969_000001.jpg`: subject, action,
  camera id and frame are read from the name), center (N, 2) px, scale (N,) (box side = scale x 200 px),
  S (N, 17, 4) camera-frame metres + confidence, part (N, 17, 3) px + visibility (optional: without it
  the 2D is the projection of S). Pickled (object) members are refused.
- cameras: per (subject, camera id) intrinsics f (2), c (2), k (3 radial), p (2 tangential). Accepted:
  JSON {"S9": {"54138969": {"f": [..], "c": [..], "k": [..], "p": [..]}}}, or a pickle (read with
  egopose_pl.safe_pickle: numpy arrays and plain containers only) of the same nesting, of a dict keyed
  by (subject, camera) pairs, or of Martinez-style tuples (R, T, f, c, k, p, name) keyed by
  (subject number, camera index 1-4).
- camera model: camera.Pinhole with the dataset's distortion (the projection that reproduces the
  official 2D), image size read from the image (some are 1000x1002); cropped + resized with the person
  box, so stored_camera.project(pose3d) gives kp2d.
- 2D: `part` (checked against the projection of S: frames off by more than --max-2d-error px are
  counted skips) mapped through the crop; visibility 2 inside the stored image, 1 outside it (labelled,
  coordinates kept: the heatmap loss trains an empty map there), 0 unlabelled.
- 3D: the 17 H36M joints -> our 16 by name (skeleton.H36M_MAP: Neck <- thorax, Head <- head); H36M has
  no toes: their pose3d rows are zeros and pose3d_mask is False there (kp2d visibility 0). The 17 joints
  themselves (camera frame, metres, pelvis root) are kept as `pose3d_h36m.npy` for the literature's protocol
  (`egopose evaluate --protocol h36m`); a frame with a joint of unknown 3D lacks that member (counted:
  `counted.no_pose3d_h36m`).
- splits by subject, --protocol 1: train S1 S5 S6 S7 S8, test S9 S11 (MPJPE); --protocol 2: train
  S1 S5 S6 S7 S8 S9, test S11 (PA-MPJPE). Other subjects are counted skips. --test-stride N keeps every
  Nth test frame (the paper's protocol 1 uses every 64th); the rest are counted as subsampled.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from functools import partial
from pathlib import Path

import numpy as np

from .. import safe_pickle
from ..camera import Pinhole
from ..data.recipe_runner import Chunk, Count, Skip
from ..data.sample import Sample, make_meta
from ..errors import InputError
from ..images import read_image
from ..skeleton import H36M_JOINTS, H36M_MAP, HEATMAP_JOINTS, JOINTS, map_joints
from .common import (
    ABSURD_BOX,
    box_problem,
    crop_camera,
    person_crop,
    recipe_main,
    recipe_parser,
    run_recipe_main,
    sample_key,
)

SOURCE = "h36m"
CAMERA_IDS = ("54138969", "55011271", "58860488", "60457274")  # Martinez camera index 1-4
PROTOCOLS: dict[int, dict[str, tuple[str, ...]]] = {
    1: {"train": ("S1", "S5", "S6", "S7", "S8"), "test": ("S9", "S11")},
    2: {"train": ("S1", "S5", "S6", "S7", "S8", "S9"), "test": ("S11",)},
}
_NAME = re.compile(r"(?P<subject>S\d+)_(?P<action>.+)\.(?P<camera>\d{8})_(?P<frame>\d+)\.\w+$")
REQUIRED = ("imgname", "center", "scale", "S")


def _subject(key) -> str:
    s = str(key)
    return s if s.startswith("S") else f"S{int(s)}"


def _camera_id(key, name=None) -> str:
    if isinstance(name, str) and re.fullmatch(r"\d{8}", name):
        return name
    s = str(key)
    if re.fullmatch(r"\d{8}", s):
        return s
    return CAMERA_IDS[int(s) - 1]


def _intrinsics(value, where: str) -> dict[str, np.ndarray]:
    if isinstance(value, (tuple, list)) and len(value) >= 6:
        value = dict(zip(("R", "T", "f", "c", "k", "p", "name"), value))
    if not isinstance(value, dict):
        raise InputError(f"{where}: expected a dict with f, c, k, p or a tuple (R, T, f, c, k, p, name)")
    out = {}
    for name, n in (("f", 2), ("c", 2), ("k", 3), ("p", 2)):
        try:
            arr = np.asarray(value[name], np.float64).ravel()
        except KeyError:
            raise InputError(f"{where}: lacks {name!r}") from None
        if arr.shape != (n,) or not np.isfinite(arr).all():
            raise InputError(f"{where}: {name!r} must be {n} finite numbers, got {arr.tolist()}")
        out[name] = arr
    return out


def load_cameras(path: Path) -> dict[tuple[str, str], dict[str, np.ndarray]]:
    """Cameras file -> {(subject 'S9', camera id '54138969'): {f, c, k, p}}; errors name file and key."""
    path = Path(path)
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise InputError(f"{path}: cannot read the cameras: {e}") from None
    else:
        data = safe_pickle.load(path)
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a dict of cameras")
    out = {}
    for key, value in data.items():
        try:
            if isinstance(key, tuple) and len(key) == 2:
                name = value[6] if isinstance(value, (tuple, list)) and len(value) > 6 else None
                out[(_subject(key[0]), _camera_id(key[1], name))] = _intrinsics(value, f"{path}: camera {key}")
            elif isinstance(value, dict) and all(isinstance(v, (dict, tuple, list)) for v in value.values()):
                for cam, v in value.items():
                    out[(_subject(key), _camera_id(cam))] = _intrinsics(v, f"{path}: camera {key}/{cam}")
            else:
                raise InputError(f"{path}: camera entry {key!r}: "
                                 "expected (subject, camera) keys or subject -> camera dicts")
        except InputError:
            raise
        except (ValueError, TypeError, IndexError) as e:  # a subject / camera name or a value that is no number
            raise InputError(f"{path}: camera entry {key!r}: {e}") from None
    return out


def load_npz(path: Path) -> dict[str, np.ndarray]:
    """The npz members as arrays; pickled members, missing members and bad shapes raise naming file and key."""
    path = Path(path)
    try:
        npz = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: cannot read: {e}") from None
    with npz:
        missing = [k for k in REQUIRED if k not in npz.files]
        if missing:
            raise InputError(f"{path}: lacks {missing} (has {npz.files})")
        arrays = {}
        for k in REQUIRED + (("part",) if "part" in npz.files else ()):
            try:
                arrays[k] = npz[k]
            except ValueError as e:
                raise InputError(f"{path}: member {k!r} is a pickled object array ({e}); "
                                 "re-save it as a plain array") from None
    n = len(arrays["imgname"])
    for k, a in arrays.items():
        if k != "imgname" and a.dtype.kind not in "biuf":
            raise InputError(f"{path}: member {k!r} holds {a.dtype}, expected numbers")
    S = arrays["S"]
    want = {"center": (n, 2), "scale": (n,), "part": (n, 17, 3)}
    for k, shape in want.items():
        if k in arrays and arrays[k].shape != shape:
            raise InputError(f"{path}: member {k!r} has shape {arrays[k].shape}, expected {shape}")
    if S.shape not in ((n, 17, 3), (n, 17, 4)):
        raise InputError(f"{path}: member 'S' has shape {S.shape}, expected ({n}, 17, 4) (17 H36M joints)")
    if S.shape[2] == 3:
        arrays["S"] = np.concatenate([S, np.ones((n, 17, 1), S.dtype)], 2)
    arrays["imgname"] = arrays["imgname"].astype(str)
    return arrays


def _split_of(subject: str, protocol: int) -> str | None:
    for split, subjects in PROTOCOLS[protocol].items():
        if subject in subjects:
            return split
    return None


def produce(chunk: Chunk, images_dir: str, cameras: dict, size: int, box_scale: float, max_2d_error: float,
            image_format: str, protocol: int) -> Iterator[Sample | Skip | Count]:
    """A chunk's planned skips, then per npz row a size x size person-box crop Sample (pinhole camera, 3D,
    pose3d_h36m), or its Skip; InputError for a (subject, camera) without intrinsics."""
    for reason, detail in chunk.payload["skips"]:
        yield Skip(reason, detail)
    arrays = chunk.payload["rows"]
    for i in range(len(arrays.get("imgname", ()))):
        row = {k: a[i] for k, a in arrays.items()}
        name = str(row["imgname"])
        where = f"{chunk.payload['source']}: {name}"
        m = _NAME.search(name)
        subject, action, cam_id, frame = m["subject"], m["action"], m["camera"], int(m["frame"])
        intr = cameras.get((subject, cam_id))
        if intr is None:
            raise InputError(f"no camera for subject {subject} camera {cam_id} ({where}) in the cameras file")
        S = np.asarray(row["S"], np.float64)
        part = None if row.get("part") is None else np.asarray(row["part"], np.float64)
        center, scale = np.asarray(row["center"], np.float64), float(row["scale"])
        if not (np.isfinite(S).all() and np.isfinite(center).all() and np.isfinite(scale)
                and (part is None or np.isfinite(part).all())):
            yield Skip("non-finite values", where)
            continue
        known = S[:, 3] > 0
        if (S[known, 2] <= 0).any():
            yield Skip("joint behind the camera", where)
            continue
        if scale <= 0:
            yield Skip("bad scale", f"{where}: {scale}")
            continue
        path = Path(images_dir) / name
        image = read_image(path)
        if image is None:
            yield Skip("missing image" if not path.exists() else "unreadable image", str(path))
            continue
        if problem := box_problem(center, scale * 200.0 * box_scale, image.shape):
            yield Skip(ABSURD_BOX, f"{where}: {problem}")
            continue
        h, w = image.shape[:2]
        cam = Pinhole(fx=intr["f"][0], fy=intr["f"][1], cx=intr["c"][0], cy=intr["c"][1], k=tuple(intr["k"]),
                      p=tuple(intr["p"]), width=w, height=h)
        projected = cam.project(S[:, :3])
        if part is None:
            xy, labelled = projected, known
        else:
            xy, labelled = part[:, :2], (part[:, 2] > 0) & known
            err = np.where(labelled, np.linalg.norm(xy - projected, axis=-1), 0.0)
            if (err > max_2d_error).any():
                j = int(np.argmax(err))
                yield Skip("2D label disagrees with the projected 3D",
                           f"{where}: {H36M_JOINTS[j]} off by {err[j]:.1f} px")
                continue
        crop, crop_xy, box = person_crop(image, center, scale * 200.0 * box_scale, size, xy, labelled)
        stored = crop_camera(cam, *box, size)
        kp_xy, kp_ok = map_joints(crop_xy, H36M_JOINTS, H36M_MAP, HEATMAP_JOINTS, labelled)
        vis = np.where(kp_ok, np.where(stored.in_image(kp_xy), 2.0, 1.0), 0.0)
        kp2d = np.concatenate([np.where(kp_ok[:, None], kp_xy, 0.0), vis[:, None]], 1).astype(np.float32)
        pose3d, mask = map_joints(S[:, :3], H36M_JOINTS, H36M_MAP, JOINTS, known)
        meta = make_meta(SOURCE, chunk.split, stored, subject=subject, sequence=f"{action}_{cam_id}", frame=frame,
                         action=re.sub(r"[_ ]\d+$", "", action), action_category=None, camera_id=cam_id,
                         protocol=protocol, image_file=name, crop_box=box)
        if not known.all():
            yield Count("no_pose3d_h36m", "a joint without 3D")
        yield Sample(key=sample_key(Path(name).stem), kp2d=kp2d, meta=meta, image=crop,
                     pose3d=pose3d.astype(np.float32), pose3d_mask=mask, image_format=image_format, origin=where,
                     pose3d_h36m=S[:, :3].astype(np.float32) if known.all() else None)


def plan_chunks(npz_files: list[Path], protocol: int, test_stride: int, chunk_size: int,
                cameras: dict | None = None) -> list[Chunk]:
    """Rows of every npz -> chunks per (file, split) holding array slices {member: (n, ...)}. Rows skipped
    here (name, subject, subsampling, duplicates) go to one "skips" chunk per file (it writes no samples)
    so that summary.json counts them. Memory: about twice the npz arrays; images are streamed.
    With `cameras`, a kept row whose (subject, camera) has no intrinsics is an error, before any work."""
    chunks = []
    seen: set[str] = set()
    for fi, path in enumerate(npz_files):
        arrays = load_npz(path)
        keep: dict[str, list[int]] = {"train": [], "test": []}
        skips: list[tuple[str, str]] = []
        for i, name in enumerate(arrays["imgname"]):
            m = _NAME.search(name)
            split, reason = None, None
            if m is None:
                reason = "unrecognised image name"
            else:
                split = _split_of(m["subject"], protocol)
                if split is None:
                    reason = f"subject not in protocol {protocol}"
                elif split == "test" and int(m["frame"]) % test_stride:
                    reason = f"test frame subsampled (every {test_stride}th kept)"
                elif name in seen:
                    reason = "duplicate image name"
            if reason:
                skips.append((reason, f"{path}: {name}"))
                continue
            if cameras is not None and (m["subject"], m["camera"]) not in cameras:
                raise InputError(f"{path}: {name}: no camera for subject {m['subject']} camera {m['camera']} "
                                 f"in the cameras file (has {sorted(cameras)})")
            seen.add(name)
            keep[split].append(i)
        if skips:
            chunks.append(Chunk("train", f"p{protocol}f{fi}skips", {"source": path.name, "rows": {}, "skips": skips}))
        for split, idx in keep.items():
            for c, start in enumerate(range(0, len(idx), chunk_size)):
                sel = np.asarray(idx[start:start + chunk_size])
                rows = {k: a[sel] for k, a in arrays.items()}
                chunks.append(Chunk(split, f"p{protocol}f{fi}{split}{c:05d}",
                                    {"source": path.name, "rows": rows, "skips": []}))
    return chunks


@recipe_main("h36m.py")
def main(argv: list[str] | None = None) -> int:
    """h36m.py ARGV: Human3.6M npz files + images + cameras -> shards with 3D in --out, split by --protocol; exit
    status 0, or 2 on bad input (one line on stderr)."""
    p = recipe_parser("h36m.py", "Human3.6M npz + cameras -> front-facing shards with 3D (protocol splits).")
    p.add_argument("--npz", required=True, nargs="+", type=Path, help="npz files (imgname, center, scale, part, S)")
    p.add_argument("--images", required=True, type=Path, help="folder the imgname paths are relative to")
    p.add_argument("--cameras", required=True, type=Path, help="cameras .json or .pkl (see the module docstring)")
    p.add_argument("--protocol", type=int, choices=(1, 2), default=1,
                   help="1: train S1 S5 S6 S7 S8 / test S9 S11; 2: train S1 S5-S9 / test S11")
    p.add_argument("--test-stride", type=int, default=1, help="keep every Nth test frame (paper protocol 1: 64)")
    p.add_argument("--box-scale", type=float, default=1.0, help="crop side / (scale x 200 px)")
    p.add_argument("--max-2d-error", type=float, default=5.0,
                   help="skip frames whose 2D differs this much (px) from the projected 3D")
    args = p.parse_args(argv)
    cameras = load_cameras(args.cameras)
    chunks = plan_chunks(args.npz, args.protocol, max(1, args.test_stride), args.chunk_size, cameras)
    produce_fn = partial(produce, images_dir=str(args.images), cameras=cameras, size=args.size,
                         box_scale=args.box_scale, max_2d_error=args.max_2d_error,
                         image_format=args.image_format, protocol=args.protocol)
    return run_recipe_main(args, "h36m", chunks, produce_fn)
