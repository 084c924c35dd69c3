"""Throughput and memory of the egocentric training data path (not a test).

Generates its own shards (random-but-valid fisheye Samples: the xR-EgoPose lens on a 368 crop, 3D
joints in front of it, kp2d their projection, a real JPEG image with a black outside-the-circle area),
then measures in ONE process (what one DataLoader worker does, 1 thread):
  samples_per_s         MixedTrainStream: tar read + shuffle buffer + decode + fisheye and photometric
                        augmentation (defaults) + heatmap targets, assembled into batches of 16 as the
                        loaders deliver them (image (B, 3, H, W) uint8 channels-last; the
                        IMAGENET normalisation runs on the device in the stages'
                        on_after_batch_transfer, data/batch.py, and is not timed here)
  decode_samples_per_s  bare JPEG decode (data/sample.py decode_image: cv2.imdecode straight to RGB) of the same
                        shards' images
  ratio                 samples_per_s / decode_samples_per_s (target >= 0.5); also without photometric
  device_samples_per_s  the same stream with augment_on: device (the workers decode, draw and move the labels;
                        warp, photometric and targets are left to the device), and its ratio to decode
                        (target >= 0.9)
  floor_samples_per_s   the least any worker of this format does, unchecked: one read per shard, the tar headers
                        split (name, size), json.loads, the two arrays viewed, the image decoded and copied into a
                        batch buffer; no checksum, schema check, draw or label move. Its ratio to decode is the
                        most a Python worker reaching 0.9 could spend on nothing else (ratio_floor)
  device_decode_samples_per_s  the device path with decode_on: device (the workers read the JPEG bytes and decode
                        none), and its ratio to decode: not the 0.9 target's setting on a CPU, where the decode
                        then runs in the training process (device_decode_step_ms); on a GPU it is nvjpeg's
  device_step_ms        what the device half adds to each training step (data/device_augment.py finish_batch
                        on a batch of 16 of that stream, on --device: cpu, or cuda where there is a GPU), and
                        device_decode_step_ms the same with the JPEG decode in it (decode_on: device)
  photometric_part_ms   with --parts: what each photometric part adds at its default probability
                        (the path with all parts minus the path without that one), ms/sample
  albumentations_ms     with --parts and --albumentations: the same for each configured albumentations
                        transform (entry i of the list), at its configured probability
  peak_rss_mb           peak resident memory of a fresh process streaming the same number of batches
                        from 10 shards and from 100 shards (same samples, x10 shard count): flat is good
Last line: one JSON object.

    python benchmarks/data_pipeline.py [--samples 600] [--per-shard 40] [--repeats 3] [--parts] [--device cpu]
        [--albumentations "[{class_path: albumentations.CLAHE, init_args: {p: 0.2}}]" | FILE.yaml]
The albumentations list is `data.augment.albumentations` of a data config (inline YAML or a file holding it);
when given, every timed host path applies it after the built-in set ("without photometric": neither); the device
path runs the built-in set alone (albumentations transforms run on the host only).
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import yaml

from egopose_pl.camera import xr_egopose_camera
from egopose_pl.data.augment import AugmentConfig, PhotometricAugment, pixel_transforms
from egopose_pl.data.batching import shared_empty
from egopose_pl.data.datamodule import EgoPoseDataModule, SourceConfig
from egopose_pl.data.device_augment import finish_batch
from egopose_pl.data.heatmaps import HeatmapCodec
from egopose_pl.data.recipe_runner import ShardWriter
from egopose_pl.data.sample import Sample, decode_image, make_meta
from egopose_pl.data.shards import iter_raw_samples
from egopose_pl.skeleton import HEATMAP_TO_POSE

SIZE = 368


def fake_image(rng: np.random.Generator, camera) -> np.ndarray:
    """A 368x368 RGB frame with some structure (blobs, limbs, texture) inside the image circle."""
    img = np.full((SIZE, SIZE, 3), rng.integers(40, 120, 3), np.uint8)
    for _ in range(12):
        centre = tuple(int(v) for v in rng.integers(0, SIZE, 2))
        axes = tuple(int(v) for v in rng.integers(10, 90, 2))
        cv2.ellipse(img, centre, axes, float(rng.uniform(0, 180)), 0, 360,
                    tuple(int(c) for c in rng.integers(0, 255, 3)), -1)
    for _ in range(10):
        p, q = rng.integers(0, SIZE, (2, 2))
        cv2.line(img, tuple(int(v) for v in p), tuple(int(v) for v in q),
                 tuple(int(c) for c in rng.integers(0, 255, 3)), int(rng.integers(3, 15)))
    img = cv2.add(img, rng.integers(0, 12, img.shape, dtype=np.uint8))
    yy, xx = np.mgrid[:SIZE, :SIZE]
    img[np.hypot(xx - camera.cx, yy - camera.cy) > 0.55 * SIZE] = 0
    return img


def generate(directory: Path, n_shards: int, per_shard: int, seed: int = 0) -> list[str]:
    rng = np.random.default_rng(seed)
    cam = xr_egopose_camera(800, SIZE)
    with ShardWriter(directory, "bench", max_count=per_shard) as writer:
        for n in range(n_shards * per_shard):
            theta = rng.uniform(0, math.radians(70), 16)
            phi = rng.uniform(0, 2 * math.pi, 16)
            d = rng.uniform(0.15, 1.6, 16)
            pose = (np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
                    * d[:, None]).astype(np.float32)
            kp = np.concatenate([cam.project(pose[HEATMAP_TO_POSE].astype(np.float64)), np.full((15, 1), 2.0)], -1)
            writer.write(Sample(key=f"bench{n:06d}", kp2d=kp.astype(np.float32), image=fake_image(rng, cam),
                                pose3d=pose, meta=make_meta("bench", "train", cam, frame=n, action="Talking",
                                                            action_category=3)))
    return sorted(str(p) for p in directory.glob("bench-*.tar"))


PARTS = ("color_prob", "tint_prob", "noise_prob", "blur_prob", "jpeg_prob")  # PhotometricAugment probabilities
NO_PHOTOMETRIC = AugmentConfig(photometric=PhotometricAugment(**{part: 0.0 for part in PARTS}))


def load_albumentations(text: str) -> list[dict]:
    """The --albumentations list: inline YAML, or a YAML file holding the list."""
    specs = yaml.safe_load(Path(text).read_text() if Path(text).is_file() else text) or []
    if not isinstance(specs, list):
        raise SystemExit(f"--albumentations: expected a YAML list of transforms, got {specs!r}")
    return specs


def make_datamodule(shards: list[str], batch_size: int = 16, augment: AugmentConfig | None = None,
                    augment_on: str = "host", decode_on: str = "worker") -> EgoPoseDataModule:
    return EgoPoseDataModule(train_sources=[SourceConfig("bench", shards)], batch_size=batch_size, num_workers=0,
                             image_size=SIZE, batches_per_epoch=10**9, shuffle_buffer=200,
                             augment=augment or AugmentConfig(), augment_on=augment_on, decode_on=decode_on)


def pipeline_rate(shards: list[str], samples: int, warmup: int = 48, augment: AugmentConfig | None = None,
                  batch_size: int = 16, augment_on: str = "host", decode_on: str = "worker") -> float:
    """Samples/s of what one DataLoader worker does: the training stream's batches."""
    stream = iter(make_datamodule(shards, batch_size, augment, augment_on, decode_on).train_dataset(rank=0))
    batches = -(-samples // batch_size)
    for _ in range(warmup // batch_size):
        next(stream)
    t = time.perf_counter()
    for _ in range(batches):
        next(stream)
    return batches * batch_size / (time.perf_counter() - t)


def decode_rate(shards: list[str], samples: int) -> float:
    jpegs = []
    while len(jpegs) < samples:
        for shard in shards:
            jpegs.extend(raw["jpg"] for raw in iter_raw_samples(shard))
    jpegs = jpegs[:samples]
    t = time.perf_counter()
    for data in jpegs:
        decode_image(data)
    return samples / (time.perf_counter() - t)


def floor_rate(shards: list[str], samples: int, batch_size: int = 16) -> float:
    """Samples/s of the unchecked minimum of a worker (module docstring, floor_samples_per_s)."""
    done, row, t = 0, 0, time.perf_counter()
    image = shared_empty((batch_size, SIZE, SIZE, 3), torch.uint8).numpy()
    kp2d, pose3d = np.zeros((batch_size, 15, 3), np.float32), np.zeros((batch_size, 16, 3), np.float32)
    while done < samples:
        for shard in shards:
            data, pos, members = Path(shard).read_bytes(), 0, {}
            while data[pos] and done < samples:  # a header; a zero block ends the archive
                size = int(data[pos + 124:pos + 135], 8)
                member = data[pos:pos + 100].split(b"\0", 1)[0].decode()
                members[member.partition(".")[2]] = data[pos + 512:pos + 512 + size]
                pos += 512 + size + -size % 512
                if len(members) == 4:  # jpg, json, kp2d.npy, pose3d.npy: the sample is complete
                    json.loads(members["json"])
                    kp2d[row] = np.frombuffer(members["kp2d.npy"], np.float32, 45, 128).reshape(15, 3)
                    pose3d[row] = np.frombuffer(members["pose3d.npy"], np.float32, 48, 128).reshape(16, 3)
                    image[row] = decode_image(members["jpg"])
                    members, done, row = {}, done + 1, row + 1
                    if row == batch_size:
                        image, row = shared_empty((batch_size, SIZE, SIZE, 3), torch.uint8).numpy(), 0
    return done / (time.perf_counter() - t)


def device_step_ms(shards: list[str], batches: int, device: str, batch_size: int = 16,
                   decode_on: str = "worker") -> float:
    """Milliseconds per batch of the device half (finish_batch) of augment_on: device, the batch already on
    `device`; the fastest of `batches` timed calls after one warm-up."""
    stream = iter(make_datamodule(shards, batch_size, augment_on="device", decode_on=decode_on).train_dataset(rank=0))
    codec, times = HeatmapCodec(SIZE), []
    for _ in range(batches + 1):
        batch = {k: v.to(device) if torch.is_tensor(v) else v for k, v in next(stream).items()}
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t = time.perf_counter()
        finish_batch(batch, codec)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t)
    return 1e3 * min(times[1:])


def probe(directory: str, batches: int) -> None:
    """Child process: stream `batches` training batches from every shard in `directory`, print peak RSS."""
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    shards = sorted(str(p) for p in Path(directory).glob("*.tar"))
    loader = make_datamodule(shards, batch_size=16).train_dataloader()
    loader.batches = batches
    for _ in loader:
        pass
    print(json.dumps({"shards": len(shards), "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=600, help="samples timed per measurement")
    ap.add_argument("--per-shard", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=3, help="interleaved repeats; the best of each is kept")
    ap.add_argument("--shards", type=int, default=10, help="shards of the small set (the large one has x10)")
    ap.add_argument("--parts", action="store_true",
                    help="also time the training path without each photometric part in turn (its cost, ms/sample)")
    ap.add_argument("--albumentations", default="[]",
                    help="data.augment.albumentations: a YAML list inline or a file holding one (default: none)")
    ap.add_argument("--device", default="cpu", help="where the device half of augment_on: device is timed")
    ap.add_argument("--device-batches", type=int, default=5, help="batches of 16 timed on --device")
    ap.add_argument("--probe", help=argparse.SUPPRESS)
    ap.add_argument("--probe-batches", type=int, default=40, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.probe:
        probe(args.probe, args.probe_batches)
        return 0
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    work = Path(tempfile.mkdtemp(prefix="egopose_bench_"))
    try:
        t = time.perf_counter()
        small = generate(work / "small", args.shards, args.per_shard)
        large_dir = work / "large"
        large_dir.mkdir()
        for copy in range(10):  # the same samples under 10x as many shard files
            for shard in small:
                shutil.copy(shard, large_dir / f"c{copy}-{Path(shard).name}")
        print(f"generated {len(small)} shards x {args.per_shard} samples in {time.perf_counter() - t:.1f} s; "
              f"{sum(Path(s).stat().st_size for s in small) / len(small) / args.per_shard / 1e3:.1f} kB/sample")
        albu = load_albumentations(args.albumentations)
        names = [f"{i}:{type(t).__name__}" for i, t in enumerate(pixel_transforms(albu))]
        base = AugmentConfig(albumentations=albu)
        without = {part: AugmentConfig(photometric=PhotometricAugment(**{part: 0.0}), albumentations=albu)
                   for part in PARTS} if args.parts else {}
        if args.parts:
            without.update({name: AugmentConfig(albumentations=albu[:i] + albu[i + 1:])
                            for i, name in enumerate(names)})
        rates, decs, plains, devs, floors, dev_decodes = [], [], [], [], [], []
        part_rates: dict[str, list[float]] = {part: [] for part in without}
        for _ in range(args.repeats):  # interleaved, best of each: robust to other load on the machine
            rates.append(pipeline_rate(small, args.samples, augment=base))
            decs.append(decode_rate(small, args.samples))
            plains.append(pipeline_rate(small, args.samples, augment=NO_PHOTOMETRIC))
            devs.append(pipeline_rate(small, args.samples, augment_on="device"))
            floors.append(floor_rate(small, args.samples))
            dev_decodes.append(pipeline_rate(small, args.samples, augment_on="device", decode_on="device"))
            for part, augment in without.items():
                part_rates[part].append(pipeline_rate(small, args.samples, augment=augment))
        rate, dec, plain, dev, floor, dev_decode = (max(r) for r in (rates, decs, plains, devs, floors, dev_decodes))
        print(f"training path: {rate:.1f} samples/s ({plain:.1f} without photometric); "
              f"bare JPEG decode: {dec:.1f} samples/s; ratio {rate / dec:.2f} ({plain / dec:.2f})")
        step_ms = device_step_ms(small, args.device_batches, args.device)
        decode_step_ms = device_step_ms(small, args.device_batches, args.device, decode_on="device")
        print(f"augment_on device: host side {dev:.1f} samples/s, ratio {dev / dec:.2f} to decode; the device half "
              f"adds {step_ms:.1f} ms per batch of 16 on {args.device} ({torch.get_num_threads()} thread(s))")
        print(f"the unchecked floor of a worker: {floor:.1f} samples/s, ratio {floor / dec:.2f} to decode; 0.9 leaves "
              f"{1e6 / (0.9 * dec) - 1e6 / floor:.0f} us a sample beyond it, the device path spends "
              f"{1e6 / dev - 1e6 / floor:.0f}")
        print(f"decode_on device: host side {dev_decode:.1f} samples/s ({dev_decode / dec:.2f} of decode, which now "
              f"runs on {args.device}); the device half with the decode adds {decode_step_ms:.1f} ms per batch")
        part_ms = {part: round(1e3 / rate - 1e3 / max(r), 3) for part, r in part_rates.items()}
        for part, ms in part_ms.items():
            what = f"albumentations[{part}] at its configured" if part in names else f"{part} at its default"
            print(f"  {what} probability costs {ms:+.3f} ms/sample")
        memory = {}
        for name in ("small", "large"):
            out = subprocess.run([sys.executable, __file__, "--probe", str(work / name),
                                  "--probe-batches", str(args.probe_batches)],
                                 check=True, capture_output=True, text=True).stdout.strip().splitlines()[-1]
            probe_result = json.loads(out)
            memory[str(probe_result["shards"])] = round(probe_result["peak_rss_mb"], 1)
            print(f"peak RSS streaming {args.probe_batches} batches from {probe_result['shards']} shards: "
                  f"{probe_result['peak_rss_mb']:.1f} MB")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(json.dumps({"samples_per_s": round(rate, 1), "decode_samples_per_s": round(dec, 1),
                      "ratio": round(rate / dec, 3), "samples_per_s_no_photometric": round(plain, 1),
                      "ratio_no_photometric": round(plain / dec, 3), "device_samples_per_s": round(dev, 1),
                      "ratio_device": round(dev / dec, 3), "floor_samples_per_s": round(floor, 1),
                      "ratio_floor": round(floor / dec, 3), "device_decode_samples_per_s": round(dev_decode, 1),
                      "ratio_device_decode": round(dev_decode / dec, 3),
                      "device_decode_step_ms": round(decode_step_ms, 2), "device_step_ms": round(step_ms, 2),
                      "step_device": args.device, "peak_rss_mb": memory, "image_size": SIZE,
                      "samples": args.samples, "repeats": args.repeats, "threads": 1,
                      **({"photometric_part_ms": {p: part_ms[p] for p in PARTS}} if part_ms else {}),
                      **({"albumentations_ms": {p: part_ms[p] for p in names}} if part_ms and names else {}),
                      "albumentations": albu}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
