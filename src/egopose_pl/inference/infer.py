"""`egopose infer INPUT... --checkpoint CKPT [--camera PRESET|FILE] [--out DIR] [--overlay]`.

Images, folders of images or videos (OpenCV) -> per-frame 3D poses: Neck-relative, metres, in the
camera frame of the input (OpenCV axes: x right, y down, z forward), 16 joints in skeleton.JOINTS order.

Model (inference/model.py inference_model): `--checkpoint` an EndToEnd checkpoint (or a LiftingStage trained on stage-1
heatmaps, which holds its heatmap net), or `--heatmap-checkpoint` (HeatmapStage) with `--lifter-checkpoint`
(LiftingStage).
Camera: a preset name (camera.CAMERA_PRESETS) or a JSON file in `Camera.to_dict` form; every frame must
have the camera's size. Each frame is cropped to the largest square centred on the principal point and
resized to the model's input size, the camera following (as the xR-EgoPose recipe prepares its data).

Writes into DIR: poses.npz (pose3d (N, 16, 3) float32 m; kp2d (N, 15, 3) x, y in input-frame pixels and
the heatmap peak; names (N,); joints (16,); heatmap_joints (15,)), poses.json (the same per frame, plus
both cameras), and with --overlay figures/<name>.png for images and <video>_overlay.mp4 for videos
(input with the predicted 2D skeleton, beside front / side / top views of the 3D pose).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np
import torch
from tqdm import tqdm

from ..camera import CAMERA_PRESETS, Camera, camera_from_dict, centered_crop_box, ocam_from_json
from ..data.batch import normalise_images
from ..images import crop_and_resize, read_image
from ..skeleton import HEATMAP_JOINTS, JOINTS
from .model import InferenceModel, inference_model, resolve_checkpoint

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}
VIDEO_SUFFIXES = {".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v"}


class InferError(ValueError):
    """Bad input for `egopose infer`; the message names the file and the problem."""


# -- inputs ------------------------------------------------------------------------------------------
@dataclass
class Frame:
    """One input frame: its unique output name, source file, index in its video (0 for an image) and (H, W, 3) uint8
    RGB image."""

    name: str       # unique output name: image stem, or <video stem>_<frame index>
    source: str     # the file it came from
    index: int      # frame index in a video, 0 for an image
    image: np.ndarray  # (H, W, 3) uint8 RGB


def load_camera(spec: str) -> tuple[Camera, str]:
    """A preset name, a JSON file (Camera.to_dict form) or an OCamCalib calibration JSON (camera.ocam_from_json)
    -> (camera, description)."""
    if spec in CAMERA_PRESETS:
        return CAMERA_PRESETS[spec](), f"preset {spec!r}"
    path = Path(spec)
    if not path.is_file():
        raise InferError(f"--camera {spec!r}: neither a preset ({', '.join(sorted(CAMERA_PRESETS))}) nor a file")
    try:
        d = json.loads(path.read_text())
        if isinstance(d, dict) and "polynomialW2C" in d:
            return ocam_from_json(path), f"OCamCalib calibration {path}"
        return camera_from_dict(d), f"file {path}"
    except (json.JSONDecodeError, ValueError, TypeError) as e:
        raise InferError(f"{path}: not a camera JSON (Camera.to_dict form): {e}") from None


def input_files(inputs: list[str]) -> list[Path]:
    """Image and video files of the inputs (folders: their image and video files, sorted)."""
    files: list[Path] = []
    for item in inputs:
        path = Path(item)
        if path.is_dir():
            found = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES | VIDEO_SUFFIXES)
            if not found:
                raise InferError(f"{path}: folder holds no images or videos ({', '.join(sorted(IMAGE_SUFFIXES))})")
            files.extend(found)
        elif path.is_file():
            files.append(path)
        else:
            raise InferError(f"{path}: no such file or folder")
    return files


def read_frames(path: Path) -> Iterator[Frame]:
    """The frames of one image or video file, RGB; InferError when OpenCV cannot read it."""
    if path.suffix.lower() in VIDEO_SUFFIXES:
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise InferError(f"{path}: cannot open as a video")
        try:
            n = 0
            while True:
                ok, bgr = cap.read()
                if not ok:
                    break
                yield Frame(f"{path.stem}_{n:06d}", str(path), n, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
                n += 1
            if n == 0:
                raise InferError(f"{path}: video has no readable frames")
        finally:
            cap.release()
        return
    rgb = read_image(path)
    if rgb is None:
        raise InferError(f"{path}: cannot read as an image")
    yield Frame(path.stem, str(path), 0, rgb)


def frame_count(path: Path) -> int:
    """Frames in one input file: 1 for an image, the count OpenCV reports for a video (for the progress bar)."""
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        return 1
    cap = cv2.VideoCapture(str(path))
    try:
        return max(int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), 0) if cap.isOpened() else 0
    finally:
        cap.release()


def video_fps(path: Path, default: float = 30.0) -> float:
    """The frame rate OpenCV reports for a video, else `default`."""
    cap = cv2.VideoCapture(str(path))
    try:
        fps = cap.get(cv2.CAP_PROP_FPS) if cap.isOpened() else 0.0
    finally:
        cap.release()
    return float(fps) if fps and 0 < fps < 1000 else default


class Preprocess:
    """Camera-consistent centred square crop + resize to the model input; the inverse for 2D points."""

    def __init__(self, camera: Camera, size: int):
        self.camera, self.size = camera, size
        self.side = min(camera.width, camera.height)
        self.x0, self.y0 = centered_crop_box(camera, self.side)
        self.model_camera = camera.crop(self.x0, self.y0, self.side, self.side).resize(size, size)

    def check(self, frame: Frame, camera_desc: str) -> None:
        h, w = frame.image.shape[:2]
        if (w, h) != (self.camera.width, self.camera.height):
            video = Path(frame.source).suffix.lower() in VIDEO_SUFFIXES
            where = f"{frame.source} frame {frame.index}" if video else frame.source
            raise InferError(f"{where}: image is {w}x{h} but the camera ({camera_desc}) is "
                             f"{self.camera.width}x{self.camera.height}; pass the camera of these images (--camera)")

    def image(self, rgb: np.ndarray) -> torch.Tensor:
        """(H, W, 3) uint8 -> (3, S, S) float normalised like the training data."""
        resized, _ = crop_and_resize(rgb, self.x0, self.y0, self.side, self.size)
        return normalise_images(torch.from_numpy(resized).permute(2, 0, 1))

    def to_input_pixels(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) model-input pixels -> pixels of the original frame (pixel-centre aligned, as cv2.resize)."""
        scale = self.side / self.size
        return (xy + 0.5) * scale - 0.5 + np.array([self.x0, self.y0])


# -- figures -----------------------------------------------------------------------------------------
def overlay_image(rgb: np.ndarray, kp2d: np.ndarray, pose3d: np.ndarray, height: int = 360) -> np.ndarray:
    """The frame with the predicted 2D skeleton beside the 3D views, `height` pixels tall."""
    from ..evaluation import viz

    drawn = viz.draw_skeleton_2d(rgb, kp2d[:, :2], viz.PRED_COLOR, thickness=max(2, rgb.shape[0] // 200))
    left = viz.fit_height(drawn, height)
    views = viz.pose3d_image([pose3d], colors=(viz.PRED_COLOR,), size=height // 2, cols=2)
    return viz.hconcat([left, views])


def load_model(checkpoint: str | None, heatmap_checkpoint: str | None, lifter_checkpoint: str | None,
               device: str = "cpu") -> tuple[InferenceModel, dict[str, str]]:
    """The inference model of `checkpoint`, or of `lifter_checkpoint` behind `heatmap_checkpoint` (each a file or a
    released checkpoint's name, model.resolve_checkpoint), on `device`, with the checkpoint names to record in
    poses.json. A stereo model (a lifter of several views) is an InferError: each frame here is one camera's."""
    if checkpoint is not None:
        if heatmap_checkpoint or lifter_checkpoint:
            raise InferError("give --checkpoint, or --heatmap-checkpoint with --lifter-checkpoint, not both")
        checkpoint = resolve_checkpoint(checkpoint)
        model, names = inference_model(checkpoint), {"checkpoint": str(checkpoint)}
    elif not (heatmap_checkpoint and lifter_checkpoint):
        raise InferError("give --checkpoint (EndToEnd), or both --heatmap-checkpoint and --lifter-checkpoint")
    else:
        heatmap_checkpoint, lifter_checkpoint = map(resolve_checkpoint, (heatmap_checkpoint, lifter_checkpoint))
        model = inference_model(lifter_checkpoint, heatmap_checkpoint)
        names = {"heatmap_checkpoint": str(heatmap_checkpoint), "lifter_checkpoint": str(lifter_checkpoint)}
    if model.views != 1:
        raise InferError(f"{checkpoint or lifter_checkpoint}: a stereo model ({model.views} views) reads "
                         f"{model.views} images a frame; egopose infer reads one camera's frames (egopose export "
                         "gives a model of (B, V, 3, S, S) images)")
    return model.to(device), names


def _finite_or_none(values: np.ndarray, digits: int) -> list | None:
    """`values` rounded, as lists, or None when any is NaN or infinite (JSON has no NaN)."""
    return values.round(digits).tolist() if np.isfinite(values).all() else None


def infer(inputs: list[str], out_dir: str | Path, model: InferenceModel, camera: Camera, camera_desc: str = "",
          overlay: bool = False, batch_size: int = 8, fps: float | None = None,
          checkpoints: dict[str, str] | None = None) -> dict[str, Path]:
    """Run `model` on every frame of `inputs`; write poses.npz / poses.json (+ overlays). Returns paths.
    `checkpoints`: the files the model came from, recorded in poses.json."""
    from ..evaluation import viz

    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InferError(f"--out {out_dir}: a file; --out names the folder poses.json and poses.npz go into")
    files = input_files(inputs)
    out_dir.mkdir(parents=True, exist_ok=True)
    prep = Preprocess(camera, model.image_size)
    device = next(model.parameters()).device
    names, sources, indices, poses, kps = [], [], [], [], []
    written: dict[str, Path] = {}
    writers: dict[str, cv2.VideoWriter] = {}
    bar = tqdm(total=sum(frame_count(p) for p in files), desc="infer", unit="frame")

    def flush(batch: list[Frame]) -> None:
        with torch.no_grad():
            heatmaps, pose3d = model.predict(torch.stack([prep.image(f.image) for f in batch]).to(device))
        xy, peak = model.codec.decode(heatmaps.float().cpu().numpy())
        kp = np.concatenate([prep.to_input_pixels(xy), peak[..., None]], -1).astype(np.float32)
        for f, pose, k in zip(batch, pose3d.float().cpu().numpy(), kp):
            names.append(f.name), sources.append(f.source), indices.append(f.index)
            poses.append(pose.astype(np.float32)), kps.append(k)
            if overlay:
                img = overlay_image(f.image, k, pose)
                if Path(f.source).suffix.lower() in VIDEO_SUFFIXES:
                    if f.source not in writers:
                        path = out_dir / f"{Path(f.source).stem}_overlay.mp4"
                        rate = fps or video_fps(Path(f.source))
                        writers[f.source] = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), rate,
                                                            (img.shape[1], img.shape[0]))
                        if not writers[f.source].isOpened():
                            raise InferError(f"{path}: OpenCV cannot write mp4 video here")
                        written[f"overlay:{f.source}"] = path
                    writers[f.source].write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
                else:
                    path = out_dir / "figures" / f"{f.name}.png"
                    viz.save_png(path, img)
                    written[f"figure:{f.name}"] = path
        bar.update(len(batch))
        batch.clear()

    try:
        pending: list[Frame] = []
        seen: set[str] = set()
        for path in files:
            for frame in read_frames(path):
                prep.check(frame, camera_desc or "given")
                if frame.name in seen:  # same stem in two folders: keep names unique
                    frame.name = f"{frame.name}_{len(seen)}"
                seen.add(frame.name)
                pending.append(frame)
                if len(pending) >= batch_size:
                    flush(pending)
        if pending:
            flush(pending)
    finally:
        bar.close()
        for w in writers.values():
            w.release()

    npz = out_dir / "poses.npz"
    np.savez(npz, pose3d=np.stack(poses), kp2d=np.stack(kps), names=np.array(names), sources=np.array(sources),
             frame_index=np.array(indices, np.int64), joints=np.array(JOINTS), heatmap_joints=np.array(HEATMAP_JOINTS))
    doc = {
        "units": "metres", "frame": "input camera (OpenCV: x right, y down, z forward), Neck-relative",
        "joints": list(JOINTS), "heatmap_joints": list(HEATMAP_JOINTS), **(checkpoints or {}),
        "camera": camera.to_dict(), "model_camera": prep.model_camera.to_dict(),
        "crop": {"x0": prep.x0, "y0": prep.y0, "side": prep.side, "resize": model.image_size},
        "frames": [{"name": n, "source": s, "frame_index": i, "pose3d": _finite_or_none(p, 6),
                    "kp2d": _finite_or_none(k, 3)} for n, s, i, p, k in zip(names, sources, indices, poses, kps)],
    }
    doc["non_finite_frames"] = [f["name"] for f in doc["frames"] if f["pose3d"] is None or f["kp2d"] is None]
    if doc["non_finite_frames"]:
        print(f"egopose infer: {len(doc['non_finite_frames'])} frame(s) with a non-finite prediction, written as "
              f"null: {', '.join(doc['non_finite_frames'][:5])}", file=sys.stderr)
    js = out_dir / "poses.json"
    js.write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")  # valid JSON: no NaN tokens
    return {"npz": npz, "json": js, **written}


def main(argv: list[str]) -> int:
    """egopose infer ARGV: images, folders or videos -> Neck-relative 3D poses (metres, camera frame) in OUT/poses.json,
    poses.npz (--overlay: figures, videos), one summary line; exit status 0, or 2 with one line on stderr."""
    parser = argparse.ArgumentParser(prog="egopose infer", description=(
        "Images, folders of images or videos -> per-frame Neck-relative 3D poses (metres, camera frame) in "
        "poses.json and poses.npz; --overlay adds figures / overlay videos."),
                                     epilog="camera presets: " + ", ".join(sorted(CAMERA_PRESETS)))
    parser.add_argument("inputs", nargs="+", help="image files, folders of images, or videos")
    parser.add_argument("--checkpoint", help="EndToEnd (or stage1-input LiftingStage) checkpoint: a file, or the name "
                        "of a released one in $EGOPOSE_MODELS (default ~/.cache/egopose_pl/models/NAME.ckpt)")
    parser.add_argument("--heatmap-checkpoint", help="HeatmapStage checkpoint (with --lifter-checkpoint)")
    parser.add_argument("--lifter-checkpoint", help="LiftingStage checkpoint (with --heatmap-checkpoint)")
    parser.add_argument("--camera", default="xr_egopose_raw",
                        help="preset name or camera JSON file (default: xr_egopose_raw, 1280x800 frames)")
    parser.add_argument("--out", default="infer_out", help="output folder (default: infer_out)")
    parser.add_argument("--overlay", action="store_true", help="also write overlay figures / videos")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--fps", type=float, default=None,
                        help="frame rate of overlay videos (default: the input video's, else 30)")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = parser.parse_args(argv)
    try:
        camera, desc = load_camera(args.camera)
        model, files = load_model(args.checkpoint, args.heatmap_checkpoint, args.lifter_checkpoint, args.device)
        paths = infer(args.inputs, args.out, model, camera, desc, args.overlay, args.batch_size, args.fps, files)
    except (InferError, FileNotFoundError, ValueError) as e:
        print(f"egopose infer: {e}", file=sys.stderr)
        return 2
    n = len(json.loads(paths["json"].read_text())["frames"])
    print(f"{n} frames -> {paths['npz']}, {paths['json']}"
          + (f", {len(paths) - 2} overlay files in {args.out}" if len(paths) > 2 else ""))
    return 0
