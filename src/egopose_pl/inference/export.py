"""Export of the inference-only model (inference/model.py InferenceModel: image -> Neck-relative 3D pose).

`egopose export CKPT --format pt2|onnx --out FILE` takes an EndToEnd checkpoint, or a LiftingStage
checkpoint trained on stage-1 predictions (heatmap_source="stage1"), or a LiftingStage checkpoint plus
`--heatmap-checkpoint` (a HeatmapStage checkpoint). The exported graph maps a (B, 3, S, S) float32 image,
normalised with IMAGENET_MEAN / IMAGENET_STD, to a (B, 16, 3) pose in metres (camera frame, Neck-relative);
a stereo model (a lifter of V views) takes the V views' images (B, V, 3, S, S), in the view order it was
trained on, to the (B, 16, 3) pose in the device frame; the batch dimension is dynamic; an .onnx file holds
its weights (one file). `--check` reloads the file (torch.export.load / onnxruntime) and compares it with
eager PyTorch on a random image (max abs difference printed; exit 1 above --tolerance). Each step is a line
on stderr; the last line on stdout is a JSON report naming the files written.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch
from torch import nn

from .model import inference_model


def example_input(image_size: int, batch: int = 2, seed: int = 0, views: int = 1) -> torch.Tensor:
    """A random normalised image (batch, 3, S, S), with views > 1 (batch, views, 3, S, S)."""
    shape = (batch, 3, image_size, image_size) if views == 1 else (batch, views, 3, image_size, image_size)
    return torch.randn(shape, generator=torch.Generator().manual_seed(seed))


def _batch_dim():
    return torch.export.Dim("batch", min=1, max=4096)


def export_pt2(model: nn.Module, path: str | Path, image_size: int, views: int = 1) -> Path:
    """torch.export the model (dynamic batch; `views` images a sample where views > 1) and save the
    ExportedProgram to `path` (.pt2)."""
    program = torch.export.export(model.eval(), (example_input(image_size, views=views),),
                                  dynamic_shapes={"image": {0: _batch_dim()}})
    torch.export.save(program, str(path))
    return Path(path)


def export_onnx(model: nn.Module, path: str | Path, image_size: int, views: int = 1) -> Path:
    """torch.onnx.export (dynamo exporter, dynamic batch; `views` images a sample where views > 1) to `path`,
    weights inside the file (one file: the paper model is 201 MiB, far below protobuf's 2 GB, above which torch
    would write `<path>.data` beside it); input "image", output "pose3d"."""
    Path(f"{path}.data").unlink(missing_ok=True)  # a stale external-data file of an earlier export
    torch.onnx.export(model.eval(), (example_input(image_size, views=views),), str(path), input_names=["image"],
                      output_names=["pose3d"], dynamic_shapes={"image": {0: _batch_dim()}}, dynamo=True,
                      external_data=False, verbose=False)
    return Path(path)


def exported_files(path: str | Path) -> list[Path]:
    """The files an export wrote: `path`, and `<path>.data` where ONNX weights went beside it."""
    return [p for p in (Path(path), Path(f"{path}.data")) if p.is_file()]


def run_exported(path: str | Path, image: torch.Tensor) -> torch.Tensor:
    """Run an exported file (.pt2 via torch.export.load, .onnx via onnxruntime on CPU) on `image` ((B, 3, S, S),
    or (B, V, 3, S, S) for a stereo model) -> (B, 16, 3)."""
    path = Path(path)
    if path.suffix == ".onnx":
        import onnxruntime as ort

        session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        return torch.from_numpy(session.run(None, {session.get_inputs()[0].name: image.numpy()})[0])
    return torch.export.load(str(path)).module()(image)


def main(argv: list[str] | None = None) -> int:
    """egopose export ARGV: a checkpoint's inference model -> --out (.pt2 / .onnx), --check against eager PyTorch;
    one JSON report; exit status 0, 1 when --check differs by more than --tolerance, 2 with one line on stderr."""
    parser = argparse.ArgumentParser(prog="egopose export", description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", help="EndToEnd or LiftingStage checkpoint (.ckpt)")
    parser.add_argument("--format", choices=("pt2", "onnx"), required=True)
    parser.add_argument("--out", required=True, help="output file (.pt2 / .onnx)")
    parser.add_argument("--heatmap-checkpoint", help="HeatmapStage checkpoint to put in front of a LiftingStage")
    parser.add_argument("--check", action="store_true", help="reload the file and compare with eager PyTorch")
    parser.add_argument("--tolerance", type=float, default=1e-4, help="max abs difference for --check (m)")
    args = parser.parse_args(argv)
    start = time.time()

    def step(text: str) -> None:
        print(f"[export {time.time() - start:5.1f} s] {text}", file=sys.stderr, flush=True)

    step(f"loading {args.checkpoint}" + (f" + {args.heatmap_checkpoint}" if args.heatmap_checkpoint else ""))
    try:
        model = inference_model(args.checkpoint, args.heatmap_checkpoint)
    except (FileNotFoundError, ValueError) as e:
        print(f"egopose export: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    views = "" if model.views == 1 else f", {model.views} views"
    step(f"exporting to {args.format} ({model.image_size} px input{views}, dynamic batch)")
    (export_pt2 if args.format == "pt2" else export_onnx)(model, out, model.image_size, model.views)
    report = {"out": str(out), "files": [str(p) for p in exported_files(out)], "format": args.format,
              "image_size": model.image_size, "views": model.views}
    if args.check:
        step(f"checking {out} against eager PyTorch")
        image = example_input(model.image_size, batch=3, seed=1, views=model.views)
        with torch.no_grad():
            report["max_abs_diff"] = (run_exported(out, image) - model(image)).abs().max().item()
    step("done: " + ", ".join(report["files"]))
    print(json.dumps(report))
    return 0 if report.get("max_abs_diff", 0.0) <= args.tolerance else 1


if __name__ == "__main__":
    sys.exit(main())
