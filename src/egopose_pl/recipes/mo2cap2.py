"""Mo2Cap2 test set recipe (the paper's Table 5): the released TestSet folder -> test shards with 3D.

`python data_recipes/mo2cap2.py --root TestSet --calibration fisheye.calibration.json --out DIR`

Layout: ROOT/weipeng_studio/ (indoor) and ROOT/olek_outdoor/ (outdoor) image folders, ROOT/<sequence>_gt.mat
with `pose_gt` (N, 15, 3) millimetres in the fisheye camera frame (x right, y down, z forward), the 15 Mo2Cap2
joints (skeleton.MO2CAP2_JOINTS). Images 1280x1024, .jpg or .png, the file name ending in the frame number
(`frame_c_0_f_0387.png`, `fc2_save_2017-10-11-135418-0538.jpg`).
- pairing, --pairing frame (default, Ego-STAN's rule): GT row k is file frame k + first frame (weipeng 387,
  olek 158: --first-frame); a GT row without its image and an image without a GT row are counted skips, so a
  missing image shifts nothing. --pairing sorted (egowholemocap's): the images in frame order paired with the
  rows by position; refused (an error naming the .mat) when the counts disagree;
- 3D: mm -> metres, mapped by name onto our 16 joints (Head unknown: pose3d_mask); a non-finite row is a
  counted skip;
- action: the dataset's own 8 labels from the documented file-frame ranges (ACTIONS) in `action`, next to a
  null `action_category` (none of the official xR-EgoPose categories); a frame outside every range (olek
  2841-2901) keeps action null and is counted (`counted.frames_without_action`), or with --without-action skip
  is a counted skip (Ego-STAN drops them, egowholemocap evaluates them);
- image and camera: the MPI pipeline (recipes/mpi_fisheye.py): circle mask, centre crop, resize; kp2d is the
  projection of the 3D (the test set has no 2D labels). Everything goes to the test split.
"""

from __future__ import annotations

import re
from functools import partial
from pathlib import Path
from typing import Iterator

import numpy as np
import scipy.io

from ..data.recipe_runner import Chunk, Count, Skip
from ..data.sample import Sample
from ..errors import InputError
from .common import chunked, recipe_main, recipe_parser, run_recipe_main, sample_key
from .mpi_fisheye import MpiPipeline, add_mpi_arguments, parse_mpi_arguments, pose15

SOURCE = "mo2cap2"
FIRST_FRAME = {"weipeng_studio": 387, "olek_outdoor": 158}  # file frame of GT row 0 (Ego-STAN)
SUBJECT = {"weipeng_studio": "weipeng", "olek_outdoor": "olek"}
# inclusive file-frame ranges (Ego-STAN utils/extract_mo2cap2.py)
ACTIONS: dict[str, dict[str, tuple[tuple[int, int], ...]]] = {
    "olek_outdoor": {"walking": ((158, 817),), "sitting": ((1017, 1212),), "crawling": ((2432, 2840),),
                     "crouching": ((818, 1016),), "boxing": ((1469, 1638),), "dancing": ((1639, 2183),),
                     "stretching": ((2184, 2431),), "waving": ((1213, 1468),)},
    "weipeng_studio": {"walking": ((387, 653), (1086, 1460), (1867, 2039)), "sitting": ((654, 876), (1535, 1866)),
                       "crawling": ((877, 1085), (3019, 3167)), "crouching": ((2883, 3018),),
                       "boxing": ((1461, 1534), (2040, 2214)), "dancing": ((2215, 2740),),
                       "stretching": ((2741, 2882),), "waving": ((3168, 3288),)},
}
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
_FRAME = re.compile(r"(\d+)$")


def action_of(sequence: str, frame: int) -> str | None:
    """The Mo2Cap2 action label of a file frame, None outside every range."""
    return next((name for name, ranges in ACTIONS[sequence].items() for lo, hi in ranges if lo <= frame <= hi), None)


def load_gt(path: Path) -> np.ndarray:
    """`pose_gt` of a *_gt.mat -> (N, 15, 3) float64 mm; InputError naming the file and the key."""
    try:
        mat = scipy.io.loadmat(path, variable_names=["pose_gt"])
    except NotImplementedError:
        raise InputError(f"{path}: a MATLAB v7.3 (HDF5) file; re-save it with save(..., '-v7')") from None
    except (OSError, ValueError, TypeError) as e:
        raise InputError(f"{path}: not a readable .mat file: {e}") from None
    if "pose_gt" not in mat:
        raise InputError(f"{path}: lacks the variable 'pose_gt'")
    gt = mat["pose_gt"]
    if gt.dtype.kind not in "iuf" or gt.ndim != 3 or gt.shape[1:] != (15, 3):
        raise InputError(f"{path}: 'pose_gt' must be (N, 15, 3) numbers, got {gt.dtype} {gt.shape}")
    return gt.astype(np.float64)


def list_images(folder: Path) -> dict[int, Path]:
    """File frame number -> image (.jpg / .png) of a sequence folder; two images of one frame are an error."""
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: image folder not found")
    out: dict[int, Path] = {}
    for p in sorted(folder.iterdir()):
        m = _FRAME.search(p.stem)
        if p.suffix.lower() not in IMAGE_SUFFIXES or m is None:
            continue
        frame = int(m[1])
        if frame in out:
            raise InputError(f"{folder}: frame {frame} twice ({out[frame].name}, {p.name}); keep one")
        out[frame] = p
    return out


def pair(sequence: str, gt_path: Path, images: dict[int, Path], pairing: str,
         first_frame: int) -> tuple[list[tuple[int, int, str, np.ndarray]], list[tuple[str, str]]]:
    """(GT row, file frame, image path, (15, 3) mm row) per pair and (reason, detail) per unpaired row / image."""
    gt = load_gt(gt_path)
    if pairing == "sorted":
        frames = sorted(images)
        if len(frames) != len(gt):
            raise InputError(f"{gt_path}: 'pose_gt' has {len(gt)} rows but {sequence}/ has "
                             f"{len(frames)} images: --pairing sorted pairs them by position and would misalign; "
                             f"use --pairing frame")
        return [(k, f, str(images[f]), gt[k]) for k, f in enumerate(frames)], []
    pairs, unpaired = [], []
    for k in range(len(gt)):
        frame = first_frame + k
        if frame in images:
            pairs.append((k, frame, str(images[frame]), gt[k]))
        else:
            unpaired.append(("GT row without an image", f"{gt_path}: row {k} (frame {frame}) in {sequence}/"))
    for frame, path in sorted(images.items()):
        if not 0 <= frame - first_frame < len(gt):
            unpaired.append(("image without a GT row", f"{path}: frame {frame}, {gt_path} rows cover "
                                                       f"{first_frame}-{first_frame + len(gt) - 1}"))
    return pairs, unpaired


def plan_chunks(root: Path, pairing: str, first_frames: dict[str, int], chunk_size: int) -> list[Chunk]:
    """Chunks of (sequence, [(row, frame, image, pose mm)], [(skip reason, detail)]) over both sequences."""
    chunks = []
    for seq in FIRST_FRAME:
        pairs, unpaired = pair(seq, root / f"{seq}_gt.mat", list_images(root / seq), pairing, first_frames[seq])
        if unpaired:
            chunks.append(Chunk("test", sample_key(seq, "unpaired"), (seq, [], unpaired)))
        for i, part in enumerate(chunked(pairs, chunk_size)):
            chunks.append(Chunk("test", sample_key(seq, f"{i:04d}"), (seq, list(part), [])))
    return chunks


def produce(chunk: Chunk, pipeline: MpiPipeline, without_action: str) -> Iterator[Sample | Skip | Count]:
    """A chunk's unpaired skips, then per (GT row, frame, image, pose mm) a test Sample (MPI pipeline; a frame
    without action counted) or its Skip."""
    seq, pairs, unpaired = chunk.payload
    for reason, detail in unpaired:
        yield Skip(reason, detail)
    for row, frame, image, gt in pairs:
        where = f"{image} (GT row {row})"
        pose = pose15(gt, 1e-3)
        if pose is None:
            yield Skip("non-finite 3D", where)
            continue
        action = action_of(seq, frame)
        if action is None and without_action == "skip":
            yield Skip("frame outside every action range", where)
            continue
        item = pipeline.sample(sample_key(seq, f"{frame:04d}"), Path(image), pose, SOURCE, "test", where,
                               subject=SUBJECT[seq], sequence=seq, frame=frame, action=action, action_category=None,
                               gt_row=row, image_file=f"{seq}/{Path(image).name}")
        if action is None and isinstance(item, Sample):
            yield Count("frames_without_action", seq)
        yield item


def _first_frames(values: list[str]) -> dict[str, int]:
    out = dict(FIRST_FRAME)
    for v in values:
        seq, _, frame = v.partition("=")
        if seq not in FIRST_FRAME or not frame.isdigit():
            raise InputError(f"--first-frame {v!r}: expected SEQUENCE=FRAME with SEQUENCE one of {list(FIRST_FRAME)}")
        out[seq] = int(frame)
    return out


@recipe_main("mo2cap2.py")
def main(argv: list[str] | None = None) -> int:
    """mo2cap2.py ARGV: the Mo2Cap2 TestSet under --root -> test shards with 3D in --out (GT rows paired by
    --pairing); exit status 0, or 2 on bad input (one line on stderr)."""
    p = recipe_parser("mo2cap2.py", "Mo2Cap2 test set (weipeng_studio, olek_outdoor) -> test shards with 3D.")
    p.add_argument("--root", required=True, type=Path, help="the TestSet folder (sequence folders and *_gt.mat)")
    add_mpi_arguments(p)
    p.add_argument("--pairing", choices=("frame", "sorted"), default="frame",
                   help="frame: GT row k = file frame k + first frame (Ego-STAN); sorted: frame-ordered images by "
                        "position (egowholemocap; refused when the counts disagree)")
    p.add_argument("--first-frame", nargs="*", default=[], metavar="SEQUENCE=FRAME",
                   help=f"file frame of GT row 0 (default {' '.join(f'{k}={v}' for k, v in FIRST_FRAME.items())})")
    p.add_argument("--without-action", choices=("keep", "skip"), default="keep",
                   help="frames outside every action range: keep (action null, counted) or skip (Ego-STAN)")
    args, pipeline = parse_mpi_arguments(p, argv)
    chunks = plan_chunks(args.root, args.pairing, _first_frames(args.first_frame), args.chunk_size)
    work = partial(produce, pipeline=pipeline, without_action=args.without_action)
    return run_recipe_main(args, SOURCE, chunks, work)
