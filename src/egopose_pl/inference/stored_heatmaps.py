"""`egopose heatmaps CKPT SHARDS... --out DIR`: a trained heatmap network's maps stored in the shards.

Every sample of the input shards is read once: its image decoded and resized to the network's input side S
exactly as the evaluation loaders do (batching.BatchBuilder, augmentation "none"), the network run (eval mode,
no grad) and its (15, h, h) output stored as the sample's `heatmaps.npy` (float16; the grid covers the stored
image, data/sample.py). Each input shard gives one output shard of the same file name in DIR (split prefixes
kept, so a data config's `train-*.tar` still matches) holding every input member byte for byte, plus
heatmaps.npy (one already there is replaced). A lifter then trains on the maps at pose-only speed
(SourceConfig lifter_input "stored", conf/data/synthetic_stage1.yaml). Batches never span two shards, so the
maps of a shard do not depend on --workers.

Resumable like the recipes: an output shard is written as `.tar.tmp`, renamed when complete, then marked in
DIR/.done/<shard>.json (its samples per split); a rerun keeps the shards with both and redoes the others
(the same bytes). DIR/recipe.json records the checkpoint (path and sha256), its image size, the input shards
and the options (--batch-size, --device); a rerun into DIR with other ones is refused.

Ranks (torchrun, or RANK / WORLD_SIZE set): rank r does the input shards i with i % WORLD_SIZE == r (on
cuda:LOCAL_RANK with --device cuda), without collectives. When its shards are done, each rank looks at the
markers of all shards; a rank that finds them all (the last to finish; several at once write the same bytes)
writes DIR/index.json and DIR/summary.json, the others leave that to it.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset
from tqdm import tqdm

from ..data.batch import normalise_images
from ..data.batching import SampleTransform
from ..data.datamodule import loader_worker_init
from ..data.heatmaps import HeatmapCodec
from ..data.recipe_runner import DONE_DIR, RecipeSummary, print_summary, write_index, write_json
from ..data.sample import SampleError, decode, member_problem, npy_bytes
from ..data.shards import expand_paths, indexed_counts, is_url, iter_raw_samples, shard_name
from ..data.sources import SourceConfig
from ..data.streams import dist_info, loader_worker
from ..data.tar import TarWriter
from ..recipes.common import check_options
from .model import load_heatmap_net


class ShardBatches(IterableDataset):
    """Batches of the given shards ((index, url) each) for the network: (index, raw samples, splits,
    (n, 3, S, S) uint8 images or None when n = 0, last batch of the shard). A batch never spans two shards;
    DataLoader workers take every workers-th shard."""

    def __init__(self, shards: list[tuple[int, str]], image_size: int, batch_size: int):
        self.shards, self.batch_size = shards, batch_size
        self.transform = SampleTransform(HeatmapCodec(image_size))
        self.source = SourceConfig("input", [], augmentation="none")

    def __iter__(self):
        worker, workers = loader_worker()
        rng = np.random.default_rng(0)  # unused: no augmentation
        for index, url in self.shards[worker::workers]:
            raws, splits, batch = [], [], self.transform.batch(self.batch_size)
            for raw in iter_raw_samples(url):
                sample = decode(raw, url)
                if sample.image is None:
                    raise SampleError(url, sample.key, "no image (a pose-only sample): heatmaps need images")
                batch.add(sample, self.source, 0, rng)
                raws.append(raw)
                splits.append(sample.meta["split"])
                if len(batch) == self.batch_size:
                    yield index, raws, splits, batch.build()["image"], False
                    raws, splits, batch = [], [], self.transform.batch(self.batch_size)
            yield index, raws, splits, batch.build()["image"] if len(batch) else None, True


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes (read in 1 MiB blocks)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _relative(path: str | os.PathLike, out: Path) -> str:
    """`path` relative to the output folder `out` (both resolved)."""
    return os.path.relpath(Path(path).resolve(), out.resolve())


def _marker(out: Path, name: str) -> Path:
    return out / DONE_DIR / f"{name}.json"


def _finished(out: Path, name: str) -> bool:
    return (out / name).is_file() and _marker(out, name).is_file()


def write_heatmaps(checkpoint: str | os.PathLike, shards: list[str], out: str | os.PathLike, batch_size: int = 16,
                   workers: int = 1, device: str = "cpu", progress: bool = True) -> RecipeSummary | None:
    """Write DIR (module docstring). Returns the summary written to summary.json, or None when other ranks'
    shards are not finished yet. Raises FileNotFoundError (checkpoint, shards), ValueError (not a heatmap
    checkpoint, other options in DIR, clashing shard names) and SampleError (a bad input sample)."""
    saved = load_heatmap_net(checkpoint)
    urls = expand_paths(shards)
    if not urls:
        raise FileNotFoundError(f"no shards in {shards}")
    out = Path(out)
    names = [shard_name(u) for u in urls]
    if len(set(names)) != len(names):
        clash = sorted({n for n in names if names.count(n) > 1})
        raise ValueError(f"input shards from different folders share the file names {clash[:5]}; one output "
                         "folder cannot hold them all")
    if any(not is_url(u) and Path(u).resolve().parent == out.resolve() for u in urls):
        raise ValueError(f"--out {out} holds input shards: the outputs would replace them")
    codec = HeatmapCodec(saved.image_size)
    # local paths relative to DIR: a copied or moved experiment folder (its data and checkpoints with it) resumes
    check_options(out, "heatmaps", argparse.Namespace(
        checkpoint={"path": _relative(checkpoint, out), "sha256": file_sha256(checkpoint)},
        image_size=codec.image_size, heatmap_size=codec.heatmap_size,
        shards=[u if is_url(u) else _relative(u, out) for u in urls],
        batch_size=batch_size, device=device))
    rank, world = dist_info()
    mine = [(i, u) for i, u in enumerate(urls) if i % world == rank]
    todo = [(i, u) for i, u in mine if not _finished(out, names[i])]
    dev = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0"))) if device == "cuda" else torch.device("cpu")
    net = saved.net.to(dev).eval()
    counts = indexed_counts([u for _, u in todo])
    total = None if None in counts.values() else sum(counts.values())
    loader = DataLoader(ShardBatches(todo, codec.image_size, batch_size), batch_size=None, num_workers=workers,
                        worker_init_fn=loader_worker_init(workers))
    writers: dict[int, TarWriter] = {}
    written: dict[int, Counter] = {}
    bar = tqdm(total=total, desc=f"heatmaps (rank {rank})" if world > 1 else "heatmaps", unit="sample",
               disable=not progress)
    (out / DONE_DIR).mkdir(parents=True, exist_ok=True)
    try:
        with torch.inference_mode():
            for index, raws, splits, images, last in loader:
                if index not in writers:
                    writers[index], written[index] = TarWriter(out / names[index]), Counter()
                if raws:
                    maps = net(normalise_images(images.to(dev))).float().cpu().numpy().astype(np.float16)
                    for raw, split, m in zip(raws, splits, maps):
                        if reason := member_problem("heatmaps.npy", m):
                            raise SampleError(urls[index], raw["__key__"], f"the network's output: {reason}")
                        members = {k: v for k, v in raw.items() if k != "heatmaps.npy"}
                        writers[index].add(raw["__key__"], {**members, "heatmaps.npy": npy_bytes(m)})
                        written[index][split] += 1
                    bar.update(len(raws))
                if last:
                    writers.pop(index).close()
                    write_json(_marker(out, names[index]), {"input": urls[index], "written": dict(written[index])})
    finally:
        bar.close()
        for writer in writers.values():  # an error or a kill mid-shard: no complete-looking shard is left
            writer.abort()
    if not all(_finished(out, n) for n in names):
        return None
    summary = RecipeSummary(resumed_chunks=len(mine) - len(todo))
    for name in names:
        split_counts = json.loads(_marker(out, name).read_text())["written"]
        summary.written.update(split_counts)
        summary.shards[name] = sum(split_counts.values())
    write_index(out, summary)
    return summary


def main(argv: list[str]) -> int:
    """egopose heatmaps ARGV: write_heatmaps into --out, then the summary (a rank that is not the last: a line saying
    so); exit status 0, or 2 with one line on stderr."""
    parser = argparse.ArgumentParser(prog="egopose heatmaps", description=(
        "Run a trained heatmap network over image shards and write the shards again with each sample's "
        "heatmaps.npy added (the lifter's input at pose-only speed: data source lifter_input: stored)."))
    parser.add_argument("checkpoint", help="a checkpoint holding a heatmap network (HeatmapStage, EndToEnd, "
                                           "stage-1-input LiftingStage)")
    parser.add_argument("shards", nargs="+", help="input shard files, directories, brace patterns or globs, or "
                                                  "webdataset URLs (pipe:CMD, http(s)://...; brace patterns only)")
    parser.add_argument("--out", required=True, help="output folder (resumable; one shard per input shard)")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--workers", type=int, default=1, help="DataLoader processes decoding the images "
                                                               "(0: in the main process)")
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                        help="where the network runs (cuda: cuda:LOCAL_RANK under torchrun)")
    args = parser.parse_args(argv)
    try:
        summary = write_heatmaps(args.checkpoint, args.shards, args.out, args.batch_size, args.workers, args.device)
    except SampleError as e:  # also one re-raised from a DataLoader worker: its shard, key and reason
        print(f"egopose heatmaps: {e.shard}: sample {e.key!r}: {e.reason}", file=sys.stderr)
        return 2
    except (FileNotFoundError, ValueError) as e:
        print(f"egopose heatmaps: {e}", file=sys.stderr)
        return 2
    if summary is None:
        print(f"rank {dist_info()[0]}: done; index.json and summary.json are left to the last rank to finish")
    else:
        print_summary(summary, args.out)
    return 0
