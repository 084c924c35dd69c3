"""SceneEgo recipe: the released sequences -> shards with 3D.

`python data_recipes/sceneego.py --root ROOT --calibration fisheye.calibration_05_08.json --out DIR`

Layout: ROOT/<sequence>/ with `imgs/img_%06d.jpg`, `local_pose_gt.pkl` and `syn.json` {"ego": int, "ext": int}.
Sequences: test new_jian1 new_jian2 new_diogo1 new_diogo2, train jian1 jian2 diogo1 diogo2 pranay2 (--splits).
- labels: `local_pose_gt.pkl`, a list of dicts, read only through the restricted unpickler (safe_pickle: plain
  containers, numbers and numpy arrays; anything else is refused naming the file); each entry's `ext_id` (the
  external camera's frame) gives the egocentric frame ego_id = ext_id - syn["ext"] + syn["ego"], the image
  `imgs/img_<ego_id:06d>.jpg`; `ego_pose_gt` (15, 3) metres, egocentric camera frame, Mo2Cap2 joint order;
- an entry with a null `ego_pose_gt` (no ground truth for that frame) is a counted skip, as is one whose pose is
  not 15 x 3 finite numbers, and a missing image; an entry that is not a dict or lacks an integer `ext_id` is
  an error naming the file and the entry;
- image and camera: the MPI pipeline (recipes/mpi_fisheye.py); kp2d is the projection of the 3D.
"""

from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import Iterator

from ..data.recipe_runner import Chunk, Skip
from ..data.sample import Sample
from ..errors import InputError
from .common import chunked, recipe_main, recipe_parser, run_recipe_main, sample_key
from .mpi_fisheye import MpiPipeline, add_mpi_arguments, load_entries, parse_mpi_arguments, pose15, read_json_ints

SOURCE = "sceneego"
SPLITS: dict[str, tuple[str, ...]] = {"test": ("new_jian1", "new_jian2", "new_diogo1", "new_diogo2"),
                                      "train": ("jian1", "jian2", "diogo1", "diogo2", "pranay2")}
LABELS, SYNC = "local_pose_gt.pkl", "syn.json"


def plan_chunks(root: Path, splits: list[str], chunk_size: int) -> list[Chunk]:
    """Chunks of (sequence folder, [(entry index, ego frame, ego_pose_gt or None)]) per sequence."""
    chunks = []
    for split in splits:
        for seq in SPLITS[split]:
            folder = root / seq
            if not folder.is_dir():
                raise FileNotFoundError(f"{folder}: sequence folder not found (--splits picks the splits to read)")
            sync = read_json_ints(folder / SYNC, ("ego", "ext"))
            rows = []
            for i, e in enumerate(load_entries(folder / LABELS)):
                ext_id = e.get("ext_id")
                if type(ext_id) is not int:
                    raise InputError(f"{folder / LABELS}: entry {i}: 'ext_id' must be an integer, got {ext_id!r}")
                rows.append((i, ext_id - sync["ext"] + sync["ego"], e.get("ego_pose_gt")))
            for c, part in enumerate(chunked(rows, chunk_size)):
                chunks.append(Chunk(split, sample_key(seq, f"{c:04d}"), (str(folder), list(part))))
    return chunks


def produce(chunk: Chunk, pipeline: MpiPipeline) -> Iterator[Sample | Skip]:
    """A chunk's entries -> per frame a Sample (MPI pipeline, imgs/img_<frame>.jpg), or the Skip of a missing or
    malformed ego_pose_gt or a bad image."""
    folder, rows = chunk.payload
    folder = Path(folder)
    for i, frame, gt in rows:
        where = f"{folder / LABELS}: entry {i} (frame {frame})"
        if gt is None:
            yield Skip("no ego_pose_gt", where)
            continue
        pose = pose15(gt)
        if pose is None:
            yield Skip("malformed ego_pose_gt (not 15 x 3 finite numbers)", where)
            continue
        name = f"img_{frame:06d}.jpg"
        yield pipeline.sample(sample_key(folder.name, f"{frame:06d}"), folder / "imgs" / name, pose, SOURCE,
                              chunk.split, where, subject=folder.name.removeprefix("new_").rstrip("0123456789"),
                              sequence=folder.name, frame=frame, entry=i, image_file=f"{folder.name}/imgs/{name}")


@recipe_main("sceneego.py")
def main(argv: list[str] | None = None) -> int:
    """sceneego.py ARGV: the SceneEgo sequences of --splits under --root -> shards with 3D in --out; exit status 0,
    or 2 on bad input (one line on stderr)."""
    p = recipe_parser("sceneego.py", "SceneEgo sequences -> shards with 3D (test and train sequences).")
    p.add_argument("--root", required=True, type=Path, help="folder holding the sequence folders")
    add_mpi_arguments(p)
    p.add_argument("--splits", nargs="+", choices=list(SPLITS), default=list(SPLITS))
    args, pipeline = parse_mpi_arguments(p, argv)
    chunks = plan_chunks(args.root, args.splits, args.chunk_size)
    return run_recipe_main(args, SOURCE, chunks, partial(produce, pipeline=pipeline))
