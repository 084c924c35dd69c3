"""EgoPW in-the-wild recipe: pseudo ground truth -> training shards with 3D flagged as pseudo.

`python data_recipes/egopw.py --root ROOT --calibration fisheye.calibration.json --out DIR`

Layout: ROOT/<identity>/<sequence>/pseudo_gt.pkl, a list of dicts with `image_path` and
`optimized_local_pose` (15, 3) metres, egocentric camera frame, Mo2Cap2 joint order: EgoPW's optimised pseudo
labels, not measured ground truth.
- the pickle is read only through the restricted unpickler (safe_pickle: plain containers, numbers and numpy
  arrays; anything else is refused naming the file); an entry that is not a dict, or whose `image_path` is not
  a string, is an error naming the file and the entry;
- `image_path` is used as written when that file exists (relative paths from the sequence folder), otherwise
  its file name under `<sequence>/imgs/` (the released paths are the authors' own absolute paths); a missing
  image, and a pose that is not 15 x 3 finite numbers, are counted skips;
- every sample goes to the train split, with `pseudo_gt: true` in its json; the frame is the image name's
  trailing number (the entry index when it has none);
- image and camera: the MPI pipeline (recipes/mpi_fisheye.py); kp2d is the projection of the 3D.
"""

from __future__ import annotations

import re
from functools import partial
from pathlib import Path
from typing import Iterator

from ..data.recipe_runner import Chunk, Skip
from ..data.sample import Sample
from ..errors import InputError
from .common import chunked, recipe_main, recipe_parser, run_recipe_main, sample_key
from .mpi_fisheye import MpiPipeline, add_mpi_arguments, load_entries, parse_mpi_arguments, pose15

SOURCE = "egopw"
LABELS = "pseudo_gt.pkl"
_FRAME = re.compile(r"(\d+)$")


def image_file(folder: Path, image_path: str) -> Path:
    """Where an entry's image is: `image_path` as written (relative to the sequence folder) when it exists,
    else its file name under `<sequence>/imgs/`."""
    given = folder / image_path
    return given if given.is_file() else folder / "imgs" / Path(image_path).name


def plan_chunks(root: Path, chunk_size: int) -> list[Chunk]:
    """Chunks of (sequence folder, identity, [(entry index, image path, pose)]) per sequence."""
    files = sorted(root.glob(f"*/*/{LABELS}"))
    if not files:
        raise FileNotFoundError(f"{root}: no <identity>/<sequence>/{LABELS}")
    chunks = []
    for path in files:
        folder = path.parent
        rows = []
        for i, e in enumerate(load_entries(path)):
            if not isinstance(e.get("image_path"), str):
                raise InputError(f"{path}: entry {i}: 'image_path' must be a string, got {e.get('image_path')!r}")
            rows.append((i, str(image_file(folder, e["image_path"])), e.get("optimized_local_pose")))
        for c, part in enumerate(chunked(rows, chunk_size)):
            chunks.append(Chunk("train", sample_key(folder.parent.name, folder.name, f"{c:04d}"),
                                (str(folder), folder.parent.name, list(part))))
    return chunks


def produce(chunk: Chunk, pipeline: MpiPipeline) -> Iterator[Sample | Skip]:
    """A chunk's entries -> train Samples (MPI pipeline, kp2d the projection of the 3D, pseudo_gt), or the Skip of a
    malformed pose or a bad image."""
    folder, identity, rows = chunk.payload
    folder = Path(folder)
    for i, image, pose in rows:
        where = f"{folder / LABELS}: entry {i}"
        pose = pose15(pose)
        if pose is None:
            yield Skip("malformed optimized_local_pose (not 15 x 3 finite numbers)", where)
            continue
        image = Path(image)
        m = _FRAME.search(image.stem)
        frame = int(m[1]) if m else i
        yield pipeline.sample(sample_key(identity, folder.name, image.stem), image, pose, SOURCE, "train", where,
                              subject=identity, sequence=folder.name, frame=frame, pseudo_gt=True, entry=i,
                              image_file=str(image.relative_to(folder.parent.parent)) if image.is_relative_to(
                                  folder.parent.parent) else str(image))


@recipe_main("egopw.py")
def main(argv: list[str] | None = None) -> int:
    """egopw.py ARGV: the pseudo_gt.pkl files under --root + images -> train shards with pseudo 3D in --out; exit
    status 0, or 2 on bad input (one line on stderr)."""
    p = recipe_parser("egopw.py", "EgoPW in-the-wild pseudo ground truth -> training shards with 3D.")
    p.add_argument("--root", required=True, type=Path, help="folder holding <identity>/<sequence>/pseudo_gt.pkl")
    add_mpi_arguments(p)
    args, pipeline = parse_mpi_arguments(p, argv)
    chunks = plan_chunks(args.root, args.chunk_size)
    return run_recipe_main(args, SOURCE, chunks, partial(produce, pipeline=pipeline))
