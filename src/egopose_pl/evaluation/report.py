"""Results tables: results.json, results.md (the paper's Table 2 layout) and results.csv.

Input `results` is what `PoseMetrics.compute()` gives after `metrics.to_python` (python floats / lists:
`mpjpe_mm`, `upper_mm`, `lower_mm`, `per_joint_mm` (16), `per_action_mm` (9), `per_action_upper_mm`,
`per_action_lower_mm`, `samples`, optional `pa_*`), plus any other scalars (e.g. `pck`), or an already
normalised dict (the content of a results.json). NaN (no samples) is written as null / empty / "-".
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

from ..actions import CATEGORIES
from ..skeleton import HEATMAP_JOINTS, JOINTS

# Column order of the paper's Table 2 (alphabetical by display name).
TABLE2_ORDER: tuple[str, ...] = tuple(sorted(CATEGORIES))
# The paper's numbers (Tome et al. 2019, Table 2: xR-EgoPose test set, mm), as results dicts for
# format_table2 rows beside one's own. Only the dual-branch model has per-action (average) and per-joint values.
PAPER_TABLE2: dict[str, dict] = {
    "paper: Martinez": {"mpjpe_mm": 122.1, "upper_mm": 79.4, "lower_mm": 164.8},
    "paper: single-branch": {"mpjpe_mm": 130.4, "upper_mm": 112.5, "lower_mm": 148.3},
    "paper: dual-branch": {
        "mpjpe_mm": 58.2, "upper_mm": 50.5, "lower_mm": 65.9,
        "per_action": {"Gaming": 56.0, "Gesticulating": 50.2, "Greeting": 44.6, "LowerStretching": 51.1,
                       "Patting": 59.4, "Reacting": 60.8, "Talking": 43.9, "UpperStretching": 53.9, "Walking": 57.7},
        "per_joint": {"Neck": 6.6, "Head": 23.2, "LeftArm": 31.4, "LeftForeArm": 60.9, "LeftHand": 90.4,
                      "RightArm": 31.5, "RightForeArm": 50.1, "RightHand": 78.3, "LeftUpLeg": 34.3, "LeftLeg": 62.6,
                      "LeftFoot": 70.1, "LeftToeBase": 76.4, "RightUpLeg": 33.9, "RightLeg": 61.4, "RightFoot": 68.2,
                      "RightToeBase": 71.9},
    },
}
# What the 3D numbers compare (results.json `recentered`: `egopose evaluate --recenter`).
NECK_CONVENTION = {
    False: "Ground truth Neck-relative, prediction as the network outputs it (not re-centred on its own Neck, as in "
           "the paper's per-joint table): the Neck row is the predicted Neck's distance from the origin, and its "
           "offset is in every other joint's error.",
    True: "Prediction re-centred on its own Neck (`egopose evaluate --recenter`): the Neck row is 0 by construction "
          "and every other joint is measured from the predicted Neck.",
}
_PER_ACTION = {"per_action_mm": "per_action", "per_action_upper_mm": "per_action_upper",
               "per_action_lower_mm": "per_action_lower", "pa_per_action_mm": "pa_per_action"}
_PER_JOINT = {"per_joint_mm": "per_joint", "pa_per_joint_mm": "pa_per_joint"}


def _num(v) -> float | None:
    """float, or None for NaN / missing."""
    if v is None:
        return None
    v = float(v)
    return None if math.isnan(v) else v


def _named(values, names: tuple[str, ...], what: str) -> dict[str, float | None]:
    if isinstance(values, Mapping):
        return {n: _num(values.get(n)) for n in names}
    values = list(values)
    if len(values) != len(names):
        raise ValueError(f"{what}: expected {len(names)} values, got {len(values)}")
    return {n: _num(v) for n, v in zip(names, values)}


def flatten_results(results: Mapping[str, Any]) -> dict[str, Any]:
    """A stage's `last_test_results` ({"pose": PoseMetrics values, "pck": PCK values, ...}) -> one flat
    dict (pose keys at the top, `pck`, `pck_per_joint`); a flat dict is returned as a copy."""
    flat = {k: v for k, v in results.items() if k not in ("pose", "pck") or not isinstance(v, Mapping)}
    if isinstance(results.get("pose"), Mapping):
        flat.update(results["pose"])
    if isinstance(results.get("pck"), Mapping):
        flat["pck"] = results["pck"]["pck"]
        flat["pck_per_joint"] = results["pck"]["per_joint"]
        if "samples_2d" in results["pck"]:
            flat["samples_2d"] = results["pck"]["samples_2d"]
    return flat


def normalize_results(results: Mapping[str, Any]) -> dict[str, Any]:
    """Metric output, a stage's nested `last_test_results` or a results.json dict -> the results.json
    form (idempotent).

    Pose keys (when the results have a 3D pose; all three of mpjpe_mm, upper_mm, lower_mm needed):
    mpjpe_mm, upper_mm, lower_mm, [pa_mpjpe_mm], per_action {category: mm}, per_action_upper,
    per_action_lower, per_joint {joint: mm}, [pa_per_action, pa_per_joint]; 2D keys: pck,
    pck_per_joint {heatmap joint: fraction}; always samples; any other scalar passes through.
    Missing numbers are None.
    """
    results = flatten_results(results)
    has_pose = any(k in results for k in ("mpjpe_mm", "upper_mm", "lower_mm"))
    if not has_pose and "pck" not in results:
        raise ValueError(f"results have neither mpjpe_mm nor pck (have {sorted(results)})")
    for key in ("mpjpe_mm", "upper_mm", "lower_mm") if has_pose else ():
        if key not in results:
            raise ValueError(f"results lack {key!r} (have {sorted(results)})")
    out: dict[str, Any] = {}
    for key, value in results.items():
        if key in _PER_ACTION or key in _PER_ACTION.values():
            out[_PER_ACTION.get(key, key)] = _named(value, CATEGORIES, key)
        elif key in _PER_JOINT or key in _PER_JOINT.values():
            out[_PER_JOINT.get(key, key)] = _named(value, JOINTS, key)
        elif key == "pck_per_joint":
            out[key] = _named(value, HEATMAP_JOINTS, key)
        elif key in ("samples", "samples_2d"):
            out[key] = int(value)
        elif isinstance(value, (bool, str)):
            out[key] = value
        elif isinstance(value, (int, float)) or (hasattr(value, "ndim") and value.ndim == 0):
            out[key] = _num(value)
    out.setdefault("samples", 0 if has_pose else out.get("samples_2d", 0))
    if has_pose:
        for key in ("per_action", "per_action_upper", "per_action_lower"):
            out.setdefault(key, {c: None for c in CATEGORIES})
        out.setdefault("per_joint", {j: None for j in JOINTS})
    return out


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f}"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A markdown table (no trailing newline) of `rows` under `header`, cells as str()."""
    lines = ["| " + " | ".join(map(str, header)) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(map(str, r)) + " |" for r in rows])


def format_table2(rows: Mapping[str, Mapping[str, Any]]) -> str:
    """Markdown table like the paper's Table 2: per model, rows upper / lower / average; columns the 9
    actions (paper order) and All. `rows` maps a model name to its results (any form
    `normalize_results` accepts)."""
    lines = []
    for name, res in rows.items():
        r = normalize_results(res)
        for part, per_action, total in (("upper", "per_action_upper", "upper_mm"),
                                        ("lower", "per_action_lower", "lower_mm"),
                                        ("average", "per_action", "mpjpe_mm")):
            lines.append([name, part, *(_fmt(r[per_action][c]) for c in TABLE2_ORDER), _fmt(r[total])])
    return markdown_table(["Method", "Body part", *TABLE2_ORDER, "All"], lines) + "\n"


def format_joint_table(results: Mapping[str, Any]) -> str:
    """Markdown table, one row per joint: MPJPE (mm), PA-MPJPE (mm) and PCK (%) where present."""
    r = normalize_results(results)
    cols = [(name, r[key], scale) for name, key, scale in
            (("MPJPE (mm)", "per_joint", 1.0), ("PA-MPJPE (mm)", "pa_per_joint", 1.0),
             ("PCK (%)", "pck_per_joint", 100.0))
            if key in r]
    head = ["Joint"] + [c[0] for c in cols]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for j in JOINTS:
        if any(j in values for _, values, _ in cols):
            cells = [j] + [_fmt(None if values.get(j) is None else scale * values[j]) for _, values, scale in cols]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_report(results: Mapping[str, Any], out_dir, title: str = "Results") -> dict[str, Path]:
    """Write results.json, results.md and results.csv into `out_dir` (created). Returns their paths.

    `results`: any form `normalize_results` accepts (pose metrics and / or PCK).
    """
    r = normalize_results(results)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    has_pose, pa, pck = "mpjpe_mm" in r, "pa_mpjpe_mm" in r, "pck" in r
    paths = {"json": out_dir / "results.json", "md": out_dir / "results.md", "csv": out_dir / "results.csv"}
    paths["json"].write_text(json.dumps({"title": title, **r}, indent=2) + "\n")

    summary = [f"# {title}", ""]
    if has_pose:
        summary.append(f"Samples with 3D labels: {r['samples']}.")
        summary.append(f"MPJPE on Neck-relative poses, no alignment: {_fmt(r['mpjpe_mm'])} mm "
                       f"(upper body {_fmt(r['upper_mm'])}, lower body {_fmt(r['lower_mm'])}).")
        summary.append(NECK_CONVENTION[bool(r.get("recentered"))])
    if pa:
        summary.append(f"PA-MPJPE (similarity Procrustes): {_fmt(r['pa_mpjpe_mm'])} mm.")
    if pck:
        summary.append(f"2D PCK: {_fmt(None if r['pck'] is None else 100 * r['pck'])} % "
                       f"({r.get('samples_2d', r['samples'])} samples with 2D labels).")
    shown = ("mpjpe_mm", "upper_mm", "lower_mm", "pa_mpjpe_mm", "pck", "samples", "samples_2d", "title", "recentered")
    extra = {k: v for k, v in r.items() if k not in shown and not isinstance(v, dict)}
    if extra:
        summary.append("Other: " + ", ".join(f"{k} = {v:.4g}" if isinstance(v, float) else f"{k} = {v}"
                                             for k, v in extra.items()) + ".")
    md = "\n".join(summary) + "\n"
    if has_pose:
        md += "\n## MPJPE (mm) by action\n\n" + format_table2({title: r})
    md += "\n## By joint\n\n" + format_joint_table(r)
    paths["md"].write_text(md)

    def cell(v):
        return "" if v is None else f"{v:.4f}"

    with paths["csv"].open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["group", "name", "mpjpe_mm", "upper_mm", "lower_mm"] + ["pa_mpjpe_mm"] * pa + ["pck"] * pck)
        get = lambda key, name=None: cell(r.get(key) if name is None else r.get(key, {}).get(name))  # noqa: E731
        w.writerow(["all", "All", get("mpjpe_mm"), get("upper_mm"), get("lower_mm")]
                   + [get("pa_mpjpe_mm")] * pa + [get("pck")] * pck)
        if has_pose:
            for c in TABLE2_ORDER:
                w.writerow(["action", c, get("per_action", c), get("per_action_upper", c), get("per_action_lower", c)]
                           + [get("pa_per_action", c)] * pa + [""] * pck)
        for j in JOINTS:
            if has_pose or j in HEATMAP_JOINTS:
                w.writerow(["joint", j, get("per_joint", j), "", ""] + [get("pa_per_joint", j)] * pa
                           + [get("pck_per_joint", j)] * pck)
    return paths
