"""Reading checkpoints safely: torch.load(weights_only=True) explicitly (so TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD
does not turn it off), no pickled classes; every error is one line naming the file.

Stages record their class name in `checkpoint["egopose_stage"]` (stages/base.py) and their init arguments as
plain values (`hyper_parameters`), so a stage (stages.load_stage) or one of its networks (networks.py) is
rebuilt from a checkpoint without unpickling anything but tensors and plain containers.
"""

from __future__ import annotations

import collections
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from .errors import InputError

STAGE_KEY = "egopose_stage"


def _safe_types() -> list:
    """Types beyond torch's default weights-only allowlist that a Lightning checkpoint may hold: Lightning's
    AttributeDict (hyper-parameters saved by older versions / other paths) and defaultdict (loop state)."""
    from lightning.fabric.utilities.data import AttributeDict

    return [AttributeDict, collections.defaultdict]


def _why(error: Exception) -> str:
    """The one line of a torch.load error that says why (a weights-only load: the refused global)."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    refused = [line for line in lines if "GLOBAL" in line]
    return (refused or lines or [f"{type(error).__name__} (a truncated file?)"])[0]


def load_checkpoint(path: str | Path) -> dict:
    """torch.load(path, weights_only=True) on CPU with Lightning's AttributeDict allow-listed.

    Raises FileNotFoundError / InputError naming the file when it is missing, empty, refused by the
    weights-only unpickler, not a checkpoint dict, or holding non-finite weights (a diverged run: test, evaluate,
    infer and export would crash in the Procrustes SVD or write NaN poses).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    if path.stat().st_size == 0:
        raise InputError(f"{path}: cannot read as a weights-only checkpoint: an empty file")
    try:
        with torch.serialization.safe_globals(_safe_types()):
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # unpickling errors name the refused global; keep the file in the message
        raise InputError(f"{path}: cannot read as a weights-only checkpoint: {_why(e)}") from e
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise InputError(f"{path}: not a Lightning checkpoint (no 'state_dict' entry)")
    for name, value in ckpt["state_dict"].items():
        if torch.is_tensor(value) and value.is_floating_point() and not torch.isfinite(value).all():
            bad = int((~torch.isfinite(value)).sum())
            raise InputError(f"{path}: non-finite weights in {name} ({bad} of {value.numel()} values NaN or inf): "
                             "a diverged run; use an earlier checkpoint")
    return ckpt


def check_stage(path: str | Path, saved: str | None, expected: Sequence[str]) -> None:
    """InputError naming the file and both classes unless `saved` (a checkpoint's STAGE_KEY) is in `expected`."""
    if saved not in expected:
        raise InputError(f"{path}: checkpoint of {saved or 'no egopose stage'}, expected {' or '.join(expected)}")


def saved_stage(ckpt: dict) -> tuple[str | None, dict[str, Any]]:
    """(stage class name, init arguments) recorded in a checkpoint of an egopose stage. The arguments are
    plain values (argument groups as dicts); LightningCLI's `_class_path` / `_instantiator` entries dropped."""
    hparams = {k: v for k, v in ckpt.get("hyper_parameters", {}).items() if not k.startswith("_")}
    return ckpt.get(STAGE_KEY), hparams
