"""Recipe: synthetic egocentric shards (procedural or imported motion, head-mounted fisheye renders).

    python data_recipes/synthetic.py --out DIR --subjects N --frames-per-subject N [--seed S]
        [--pose-only] [--families default|wide|NAME ...] [--motion PATH ...] [--units m|cm|mm|inch|cmu]
        [--joint-map JSON] [--workers N] [--image-size 368] [--lens xr_egopose|equidistant] [--rig mono|stereo]

One chunk per subject; subjects are split train / val / test (~70 / 15 / 15, at least one subject per
split from 3 subjects on), and every procedural subject performs every family of the set in shuffled
sequences of at most --sequence-frames (family_schedule), so every split holds every motion (docs/synthetic.md).
Every sample follows data/sample.py: kp2d in stored-image pixels with
visibility (1 outside the image or image circle, x, y the true projection, or self-occluded; 2 visible),
pose3d absolute camera-frame metres, the stored camera (for the default lens the xR-EgoPose
Kannala-Brandt lens cropped 800x800 on the principal point and resized to --image-size; the renderer
draws directly through that camera), action = an official clip name (procedural), the motion file's
action (NPZ), the corpus's action (BVH named like a known corpus, motion_io.bvh_clip_info) or none, with
action_category from actions.action_category (null where no official category fits). With --motion, clips
are assigned to splits by clip group (data/synthetic/library.py) and summary.json lists them per split.
Imported motion without head orientation (BVH, NPZ without head_rot) gets its head frame from the joints
(body.head_frame_from_joints) pitched down by a per-subject 10-30 degrees (the wearer looks down a little,
like the procedural families' 5-35 degrees).
--rig stereo: glasses with two such fisheyes 12 cm apart (data/synthetic/rig.py), the per-subject slip
moving both; multi-view samples with views `left` (the wearer's left) and `right`, each with its image,
kp2d (visibility per view), camera and extrinsics (camera -> device), and pose3d in the device frame
(origin midway between the cameras, x toward the right camera, y down, z forward). Two renders per frame.
--pose-only writes no images; visibility uses the same sphere-chain depth test as with images.
Deterministic given --seed.
"""

from __future__ import annotations

import argparse
import functools
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from ..actions import action_category
from ..data.recipe_runner import Chunk, RecipeSummary, Skip, print_summary, run_recipe
from ..data.sample import Sample, View, make_meta, views_meta
from ..data.synthetic.body import FAMILIES, WIDE_FAMILIES, Motion, procedural_motion, random_body, rot_x, rot_y
from ..data.synthetic.library import load_clip, motion_library, split_subjects
from ..data.synthetic.motion_io import UNITS, floor_lift
from ..data.synthetic.render import (
    OCCLUSION_SPHERES,
    Renderer,
    joint_visibility,
    part_spheres,
    random_appearance,
    random_room,
)
from ..data.synthetic.rig import (
    LENSES,
    RIGS,
    camera_poses,
    device_poses,
    lens_camera,
    random_mount,
    stereo_extrinsics,
    view_poses,
    world_to_camera,
)
from ..errors import InputError
from ..skeleton import HEATMAP_TO_POSE, JOINTS
from .common import check_options, recipe_main

SOURCE = "synthetic"
SEQUENCE_FRAMES = 90  # longest procedural sequence (3 s at 30 fps); --sequence-frames
SCHEDULE = "every-family-v1"  # procedural subjects perform every family (family_schedule); recipe.json records it
MONO = "camera"  # the mono rig's one camera, among the per-camera labels and images


@functools.lru_cache(maxsize=4)
def _renderer(lens: str, image_size: int) -> Renderer:
    return Renderer(lens_camera(lens, image_size))


def _place(motion: Motion, rng: np.random.Generator) -> Motion:
    """Imported motion turned to a random heading about its mean floor position, moved to a random floor
    point, and lifted so the feet rest on the floor (motion_io.floor_lift)."""
    j = motion.joints
    centre = j[:, 0].mean(0) * [1, 0, 1]
    R = rot_y(rng.uniform(-np.pi, np.pi))
    shift = np.array([rng.uniform(-1, 1), 0.0, rng.uniform(-1, 1)])
    out = (j - centre) @ R.T + shift
    out[..., 1] += floor_lift(out)
    head = None if motion.head_rot is None else R @ motion.head_rot
    return Motion(out, motion.fps, motion.action, head, motion.name)


def family_schedule(families: Sequence[str], frames: int, sequence_frames: int, seed: int, index: int
                    ) -> list[tuple[str, int]]:
    """A procedural subject's (family, frames) sequences: max(len(families), ceil(frames / sequence_frames))
    sequences (at most `frames`) of near-equal length, their families repeated shuffled cycles of `families`
    (an order per subject, from (seed, index)), so a subject with at least as many frames as families performs
    every family and every split holds every family whatever its subjects."""
    count = min(frames, max(len(families), -(-frames // sequence_frames)))
    rng = np.random.default_rng([seed, index, 1])  # apart from the subject's render stream
    order = [families[i] for _ in range(-(-count // len(families))) for i in rng.permutation(len(families))]
    lengths = np.full(count, frames // count) + (np.arange(count) < frames % count)
    return list(zip(order[:count], lengths.tolist()))


def _sequences(p: dict, body, rng) -> Iterator[tuple[str, Motion]]:
    """(family or file name, Motion) pieces totalling p["frames"] frames."""
    n = p["frames"]
    if not p["motion"]:
        for fam, length in family_schedule(p["families"], n, p["sequence_frames"], p["seed"], p["index"]):
            yield fam, procedural_motion(body, fam, length, rng)
        return
    files = [p["motion"][i] for i in rng.permutation(len(p["motion"]))]
    for f_i, path in enumerate(files):
        if n <= 0:
            break
        m = load_clip(path, p["units"], p["joint_map"])
        start = int(rng.integers(max(1, m.joints.shape[0] - n + 1))) if f_i == 0 else 0  # a full window fits
        take = min(n, m.joints.shape[0] - start)
        piece = Motion(m.joints[start:start + take], m.fps, m.action,
                       None if m.head_rot is None else m.head_rot[start:start + take], m.name)
        n -= take
        yield m.name, _place(piece, rng)


def _camera_labels(joints: np.ndarray, dense: tuple[np.ndarray, np.ndarray, np.ndarray], centre: np.ndarray,
                   rot: np.ndarray, camera) -> tuple[np.ndarray, np.ndarray]:
    """One camera's labels: world joints (T, 16, 3), the visibility test's sphere chains (part_spheres: world
    centres (T, S, 3), radii (S,), part (S,)), camera centres (T, 3) and camera-to-world (T, 3, 3) -> the
    camera-frame pose (T, 16, 3) float32 metres and kp2d (T, 15, 3) float32, the projection of that stored pose
    in stored-image px with visibility (render.joint_visibility)."""
    pose = world_to_camera(joints, centre, rot).astype(np.float32)
    kp_cam = pose[:, HEATMAP_TO_POSE].astype(np.float64)
    uv = camera.project(kp_cam)
    spheres, radii, owner = dense
    vis = joint_visibility(kp_cam, world_to_camera(spheres, centre, rot), radii, owner, camera, uv)
    kp2d = np.concatenate([np.where(vis[..., None] > 0, uv, 0.0), vis[..., None]], -1)
    return pose, kp2d.astype(np.float32)


def produce(chunk: Chunk) -> Iterator[Sample | Skip]:
    """All samples of one subject (chunk.payload: index, seed, frames, pose_only, motion, lens, image_size, rig):
    mono samples, or multi-view ones (views STEREO_VIEWS, pose3d in the device frame: rig.py) for rig stereo."""
    p = chunk.payload
    rng = np.random.default_rng([p["seed"], p["index"]])
    subject = f"synth_{p['index']:04d}"
    camera = lens_camera(p["lens"], p["image_size"])
    renderer = None if p["pose_only"] else _renderer(p["lens"], p["image_size"])
    body = random_body(rng)
    appearance = random_appearance(rng, (camera.height, camera.width))
    mount = random_mount(rng)
    gaze = rot_x(np.radians(rng.uniform(10, 30)))  # head pitch for motion without head orientation
    extrinsics = stereo_extrinsics() if p["rig"] == "stereo" else None
    for seq, (name, motion) in enumerate(_sequences(p, body, rng)):
        joints = motion.joints
        head = motion.head_rot if motion.head_rot is not None else motion.head_frames() @ gaze
        head_pos = joints[:, JOINTS.index("Head")]
        if extrinsics is None:
            poses = {MONO: camera_poses(head_pos, head, mount)}
        else:
            origin, device_rot = device_poses(head_pos, head, mount)
            poses = {view: view_poses(origin, device_rot, e) for view, e in extrinsics.items()}
        dense = part_spheres(joints, body, OCCLUSION_SPHERES)
        labels = {view: _camera_labels(joints, dense, C, R, camera) for view, (C, R) in poses.items()}
        pose3d = labels[MONO][0] if extrinsics is None else \
            world_to_camera(joints, origin, device_rot).astype(np.float32)
        if renderer is not None:
            spheres, rad, own = part_spheres(joints, body)
            view_spheres = {view: world_to_camera(spheres, C, R) for view, (C, R) in poses.items()}
            root = joints[:, 0, [0, 2]]
            extent = float(np.ptp(root, axis=0).max())
            room = random_room(rng, root.mean(0), extent)
            light = float(rng.uniform(0.75, 1.15))
        sequence = f"{subject}_{seq:03d}"
        for t in range(joints.shape[0]):
            images = dict.fromkeys(poses)
            if renderer is not None:
                frame_light = light * float(rng.uniform(0.97, 1.03))
                for view, (C, R) in poses.items():
                    images[view], _ = renderer.render(room, C[t], R[t], view_spheres[view][t], rad, own, appearance,
                                                      frame_light)
            info = dict(subject=subject, sequence=sequence, frame=t, action=motion.action,
                        action_category=action_category(motion.action), motion=name, lens=p["lens"],
                        body_height=round(body.height, 3), build=body.build)
            key = f"{sequence}_{t:05d}"
            if extrinsics is None:
                yield Sample(key=key, kp2d=labels[MONO][1][t], meta=make_meta(SOURCE, chunk.split, camera, **info),
                             image=images[MONO], pose3d=pose3d[t])
            else:
                meta = make_meta(SOURCE, chunk.split, None, views=views_meta(
                    {view: (camera, e) for view, e in extrinsics.items()}), **info)
                yield Sample(key=key, kp2d=None, meta=meta, pose3d=pose3d[t],
                             views={view: View(kp2d=labels[view][1][t], image=images[view]) for view in poses})


def resolve_families(names: Sequence[str]) -> list[str]:
    """Family names (WIDE_FAMILIES keys) and the sets "default" (FAMILIES, the generator's default) and "wide"
    (WIDE_FAMILIES) -> the ordered list of families, each once."""
    out: list[str] = []
    for name in names:
        group = {"default": list(FAMILIES), "wide": list(WIDE_FAMILIES)}.get(name, [name])
        for family in group:
            if family not in WIDE_FAMILIES:
                raise InputError(f"unknown motion family {family!r} (choose from default, wide, "
                                 f"{', '.join(WIDE_FAMILIES)})")
            if family not in out:
                out.append(family)
    if not out:
        raise InputError("no motion family given")
    return out


def generate(out, subjects: int, frames_per_subject: int, seed: int = 0, pose_only: bool = False,
             motion: Sequence[str] = (), workers: int = 1, image_size: int = 368,
             lens: str = "xr_egopose", units: str | None = None, joint_map: str | None = None,
             families: Sequence[str] = ("default",), rig: str = "mono",
             sequence_frames: int = SEQUENCE_FRAMES) -> RecipeSummary:
    """Write the shards (see the module docstring) and return the run's summary.

    `motion`: files, directories and globs (data.synthetic.library), loaded once here first, so a bad file
    named directly fails before any work (MotionError); each subject draws clips from its own split.
    `units` / `joint_map`: for BVH files (motion_io.load_bvh). `families`: the procedural families every subject
    performs (resolve_families, family_schedule; `sequence_frames` the longest sequence). `rig`: mono (one
    camera) or stereo (glasses, multi-view samples; rig.py). Rerunning into the same `out` resumes (finished
    subjects are kept) only with the same options (else ValueError).
    """
    if subjects < 1 or frames_per_subject < 1 or sequence_frames < 1:
        raise InputError("subjects, frames_per_subject and sequence_frames must be >= 1")
    if lens not in LENSES:
        raise InputError(f"unknown lens {lens!r} (choose from {LENSES})")
    if rig not in RIGS:
        raise InputError(f"unknown rig {rig!r} (choose from {RIGS})")
    joint_map = str(Path(joint_map).resolve()) if joint_map else None
    families = resolve_families(families)
    library = motion_library(motion, units, joint_map) if motion else None
    check_options(Path(out), "synthetic", argparse.Namespace(
        subjects=subjects, frames_per_subject=frames_per_subject, seed=seed, pose_only=pose_only,
        motion=library.clips if library else [], units=units, joint_map=joint_map, families=families,
        image_size=image_size, lens=lens, rig=rig,
        **({} if library else {"schedule": SCHEDULE, "sequence_frames": sequence_frames})))  # a resumed run must
    # not mix chunks made with other options; folders made before SCHEDULE lack its keys and refuse to resume
    splits = split_subjects(subjects)
    chunks = [Chunk(splits[i], f"s{i:04d}", {"index": i, "seed": seed, "frames": frames_per_subject,
                                               "pose_only": pose_only,
                                               "motion": library.clips[splits[i]] if library else [],
                                               "units": units, "joint_map": joint_map, "families": families,
                                               "lens": lens, "rig": rig, "sequence_frames": sequence_frames,
                                               "image_size": image_size})
              for i in range(subjects)]
    info = {"motion": library.summary()} if library else \
        {"frames_per_family": frames_per_family(splits, families, frames_per_subject, sequence_frames, seed)}
    return run_recipe(out, chunks, produce, workers=workers, max_count=2000 if pose_only else 500,
                      desc="synthetic", info=info)


def frames_per_family(splits: Sequence[str], families: Sequence[str], frames: int, sequence_frames: int,
                      seed: int) -> dict[str, dict[str, int]]:
    """{split: {family: frames}} of procedural subjects with these splits (family_schedule), for summary.json."""
    out: dict[str, dict[str, int]] = {}
    for index, split in enumerate(splits):
        counts = out.setdefault(split, dict.fromkeys(families, 0))
        for family, length in family_schedule(families, frames, sequence_frames, seed, index):
            counts[family] += length
    return out


@recipe_main("synthetic.py")
def main(argv: list[str] | None = None) -> int:
    """data_recipes/synthetic.py ARGV: generate() the synthetic shards into --out, print the summary; exit status 0,
    or 2 on bad input (one line on stderr)."""
    parser = argparse.ArgumentParser(prog="data_recipes/synthetic.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="output directory (resumable)")
    parser.add_argument("--subjects", type=int, required=True)
    parser.add_argument("--frames-per-subject", type=int, required=True)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--pose-only", action="store_true", help="2D + 3D + camera only, no images")
    parser.add_argument("--motion", nargs="+", action="extend", default=[], metavar="PATH",
                        help="BVH / NPZ files, directories (recursive) or globs to take the frames from instead "
                             "of procedural motion; clips are split train / val / test by clip (CMU: by subject)")
    parser.add_argument("--families", nargs="+", default=["default"], metavar="FAMILY",
                        help="procedural families: default (the original 11), wide (those plus sitting, crawling, "
                             "running, jumping, kicking, dancing) or names")
    parser.add_argument("--sequence-frames", type=int, default=SEQUENCE_FRAMES, metavar="N",
                        help="longest procedural sequence; a subject performs every family (in a shuffled order) "
                             "in max(#families, frames / N) sequences of near-equal length")
    parser.add_argument("--units", choices=sorted(UNITS), default=None,
                        help="BVH length unit (default: detected from the skeleton's height, with a warning)")
    parser.add_argument("--joint-map", default=None, metavar="JSON",
                        help="JSON {our joint: BVH joint} for rigs outside the known namings (docs/synthetic.md)")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--image-size", type=int, default=368)
    parser.add_argument("--lens", choices=LENSES, default="xr_egopose")
    parser.add_argument("--rig", choices=RIGS, default="mono",
                        help="mono: one head-mounted fisheye; stereo: two on glasses 12 cm apart, multi-view samples "
                             "(views left / right, pose3d in the device frame)")
    args = parser.parse_args(argv)
    summary = generate(args.out, args.subjects, args.frames_per_subject, args.seed, args.pose_only,
                       args.motion, args.workers, args.image_size, args.lens, args.units, args.joint_map,
                       args.families, args.rig, args.sequence_frames)
    print_summary(summary, args.out)
    return 0
