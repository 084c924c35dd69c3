"""CPU latency of the exported inference model (image -> 3D pose) vs the heatmap network alone (not a test).

Both are exported the same way (torch.export .pt2 run through ExportedProgram.module(), or ONNX run with
onnxruntime) and timed in the same process, alternating call by call (median per call), so the ratio shows
what the lifter adds on top of stage 1. Weights: Xavier-initialised (latency does not depend on them) or
--checkpoint (an EndToEnd checkpoint). Last line: one JSON object with ms_per_frame (full model),
backbone_ms_per_frame (heatmap net alone), ratio (target < 1.10) and the settings.

    python benchmarks/inference.py                    # ResNet-18, 256 px, batch 1, 2 threads, pt2
    python benchmarks/inference.py --paper            # ResNet-101, 368 px (the paper's network)
    python benchmarks/inference.py --runtime onnx
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from egopose_pl.data.heatmaps import heatmap_size_for  # noqa: E402
from egopose_pl.inference.export import example_input
from egopose_pl.inference.model import InferenceModel, inference_model
from egopose_pl.models import DualBranchLifter, HeatmapNet  # noqa: E402


def compile_runtime(module: torch.nn.Module, image_size: int, runtime: str, workdir: Path, name: str):
    """Export `module` and return a callable image -> output running the exported artefact."""
    example = (example_input(image_size),)
    dims = {"image": {0: torch.export.Dim("batch", min=1, max=4096)}}
    if runtime == "pt2":
        program = torch.export.export(module.eval(), example, dynamic_shapes=dims)
        path = workdir / f"{name}.pt2"
        torch.export.save(program, str(path))
        run = torch.export.load(str(path)).module()
        return lambda x: run(x)
    import onnxruntime as ort

    path = workdir / f"{name}.onnx"
    torch.onnx.export(module.eval(), example, str(path), input_names=["image"], dynamic_shapes=dims, dynamo=True)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = torch.get_num_threads()
    session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    return lambda x: session.run(None, {"image": x.numpy()})[0]


def time_per_frame(fn, image: torch.Tensor) -> float:
    """Milliseconds per frame of one call."""
    start = time.perf_counter()
    fn(image)
    return (time.perf_counter() - start) * 1000 / image.shape[0]


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--depth", type=int, default=18, choices=(18, 34, 50, 101))
    parser.add_argument("--image-size", type=int, default=256)
    parser.add_argument("--paper", action="store_true", help="ResNet-101 at 368 px (overrides depth / size)")
    parser.add_argument("--checkpoint", help="EndToEnd checkpoint (its architecture overrides depth / size)")
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--calls", type=int, default=40, help="timed calls per model (median reported)")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--runtime", choices=("pt2", "onnx"), default="pt2")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    if args.paper:
        args.depth, args.image_size = 101, 368
    if args.checkpoint:
        model = inference_model(args.checkpoint)
        args.image_size = model.image_size
    else:
        model = InferenceModel(HeatmapNet(args.depth), DualBranchLifter(heatmap_size_for(args.image_size)),
                               args.image_size)
    backbone = model.heatmap_net
    image = example_input(args.image_size, args.batch, seed=1)
    with tempfile.TemporaryDirectory() as tmp, torch.no_grad():
        full = compile_runtime(model, args.image_size, args.runtime, Path(tmp), "full")
        net = compile_runtime(backbone, args.image_size, args.runtime, Path(tmp), "backbone")
        for _ in range(args.warmup):
            full(image), net(image)
        calls_full, calls_net = [], []
        for _ in range(args.calls):  # alternate call by call: both see the same load on a shared machine
            calls_full.append(time_per_frame(full, image))
            calls_net.append(time_per_frame(net, image))
    ms, ms_net = statistics.median(calls_full), statistics.median(calls_net)
    result = {"ms_per_frame": round(ms, 3), "backbone_ms_per_frame": round(ms_net, 3), "ratio": round(ms / ms_net, 4),
              "runtime": args.runtime, "depth": args.depth, "image_size": args.image_size,
              "heatmap_size": heatmap_size_for(args.image_size), "batch": args.batch, "threads": args.threads,
              "calls": args.calls, "min_ms_per_frame": round(min(calls_full), 3),
              "min_backbone_ms_per_frame": round(min(calls_net), 3),
              "lifter_params": sum(p.numel() for p in model.lifter.parameters())}
    print(f"full model {ms:.2f} ms/frame, heatmap net alone {ms_net:.2f} ms/frame, ratio {ms / ms_net:.3f}",
          file=sys.stderr)
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
