"""Synthetic renderer throughput on one core, pose-only recipe rate, and the per-joint px/cm table.

    .venv/bin/python benchmarks/renderer.py [--frames 200] [--image-size 368] [--lens xr_egopose]

frames_per_s: rendered RGB frames per second of wall time on one core (background + body + visibility,
no encoding); frames_per_cpu_s: the same per second of this process's CPU time (what one uncontended
core gives when the machine is shared);
samples_per_s: the full image recipe (render + JPEG + shard writing); pose_only_samples_per_s: the
--pose-only recipe. The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from egopose_pl.data.sample import decode  # noqa: E402
from egopose_pl.data.shards import expand_paths, iter_raw_samples  # noqa: E402
from egopose_pl.data.synthetic.body import FAMILIES, procedural_motion, random_body  # noqa: E402
from egopose_pl.data.synthetic.render import (  # noqa: E402
    OCCLUSION_SPHERES,
    Renderer,
    joint_visibility,
    part_spheres,
    random_appearance,
    random_room,
)
from egopose_pl.data.synthetic.rig import camera_poses, density_table, lens_camera, random_mount, world_to_camera  # noqa: E402
from egopose_pl.recipes.synthetic import generate  # noqa: E402
from egopose_pl.skeleton import HEATMAP_TO_POSE  # noqa: E402


def render_rate(frames: int, image_size: int, lens: str) -> float:
    cv2.setNumThreads(1)
    rng = np.random.default_rng(0)
    camera = lens_camera(lens, image_size)
    renderer = Renderer(camera)
    body, mount = random_body(rng), random_mount(rng)
    appearance = random_appearance(rng, (image_size, image_size))
    fams = list(FAMILIES)
    motions = [procedural_motion(body, fams[i % len(fams)], 30, rng) for i in range(-(-frames // 30))]
    start, cpu = time.perf_counter(), time.process_time()
    n = 0
    for m in motions:
        C, R = camera_poses(m.joints[:, 1], m.head_frames(), mount)
        sph, rad, own = part_spheres(m.joints, body)
        sph = world_to_camera(sph, C, R)
        dense, drad, down = part_spheres(m.joints, body, OCCLUSION_SPHERES)
        kp = world_to_camera(m.joints, C, R)[:, HEATMAP_TO_POSE]
        joint_visibility(kp, world_to_camera(dense, C, R), drad, down, camera, camera.project(kp))
        room = random_room(rng, m.joints[:, 0, [0, 2]].mean(0), 3.0)
        for t in range(m.joints.shape[0]):
            renderer.render(room, C[t], R[t], sph[t], rad, own, appearance)
            n += 1
    return n / (time.perf_counter() - start), n / (time.process_time() - cpu)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--image-size", type=int, default=368)
    parser.add_argument("--lens", default="xr_egopose")
    args = parser.parse_args()
    fps, fps_cpu = render_rate(args.frames, args.image_size, args.lens)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        generate(os.path.join(tmp, "img"), 1, args.frames, image_size=args.image_size, lens=args.lens)
        sps = args.frames / (time.perf_counter() - t0)
        t0 = time.perf_counter()
        n_pose = 4 * 1500
        generate(os.path.join(tmp, "pose"), 4, 1500, pose_only=True, lens=args.lens, image_size=args.image_size)
        pps = n_pose / (time.perf_counter() - t0)
        poses = np.stack([decode(raw, decode_images=False).pose3d
                          for shard in expand_paths([os.path.join(tmp, "pose")]) for raw in iter_raw_samples(shard)])
    table = density_table(lens_camera(args.lens, args.image_size), poses)
    print(f"px/cm at {args.image_size} px ({args.lens}), median over {len(poses)} pose-only frames:")
    print("| joint | radial | tangential |\n|---|---|---|")
    for name, (r, t) in table.items():
        print(f"| {name} | {r:.2f} | {t:.2f} |")
    print(json.dumps({"frames_per_s": round(fps, 1), "frames_per_cpu_s": round(fps_cpu, 1),
                      "samples_per_s": round(sps, 1), "pose_only_samples_per_s": round(pps, 1),
                      "image_size": args.image_size, "lens": args.lens,
                      "px_per_cm": {k: [round(r, 2), round(t, 2)] for k, (r, t) in table.items()}}))


if __name__ == "__main__":
    main()
