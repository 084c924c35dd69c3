import csv
import json

import pytest
import torch

from egopose_pl.actions import CATEGORIES
from egopose_pl.evaluation.metrics import PoseMetrics, to_python
from egopose_pl.evaluation.report import TABLE2_ORDER, format_table2, normalize_results, write_report
from egopose_pl.skeleton import JOINTS, LOWER_IDX

J = len(JOINTS)


def _results(pa=True):
    """Two samples: Greeting with 10 mm on the upper body and 30 mm on the lower, one unmapped at 20 mm."""
    target = torch.zeros(2, J, 3)
    pred = target.clone()
    pred[:, :, 0] = torch.tensor([[0.01], [0.02]])
    pred[0, LOWER_IDX, 0] = 0.03
    m = PoseMetrics(pa=pa)
    m.update(pred, target, torch.ones(2, J), torch.tensor([CATEGORIES.index("Greeting"), -1]))
    return to_python(m.compute())


def test_table2_layout():
    table = format_table2({"dual": _results(), "single": _results(pa=False)})
    lines = table.strip().splitlines()
    assert lines[0].split("|")[3:-1] == [f" {c} " for c in TABLE2_ORDER] + [" All "]
    assert TABLE2_ORDER[0] == "Gaming" and TABLE2_ORDER[-1] == "Walking"
    assert len(lines) == 2 + 2 * 3
    cells = [c.strip() for c in lines[2].split("|")[1:-1]]  # dual, upper
    assert cells[:2] == ["dual", "upper"]
    assert cells[2 + TABLE2_ORDER.index("Greeting")] == "10.0"
    assert cells[2 + TABLE2_ORDER.index("Gaming")] == "-"  # no samples
    assert cells[-1] == "15.0"  # (10 + 20) / 2
    lower = [c.strip() for c in lines[3].split("|")[1:-1]]
    assert lower[2 + TABLE2_ORDER.index("Greeting")] == "30.0" and lower[-1] == "25.0"
    avg = [c.strip() for c in lines[4].split("|")[1:-1]]
    assert avg[1] == "average" and avg[2 + TABLE2_ORDER.index("Greeting")] == "20.0" and avg[-1] == "20.0"


def test_write_report_files(tmp_path):
    res = _results()
    res["pck"] = 0.75
    paths = write_report(res, tmp_path / "out", title="tiny")
    data = json.loads(paths["json"].read_text())
    assert data["title"] == "tiny" and data["samples"] == 2 and data["pck"] == 0.75
    assert data["mpjpe_mm"] == pytest.approx(20.0) and data["upper_mm"] == pytest.approx(15.0)
    assert data["lower_mm"] == pytest.approx(25.0)
    assert data["pa_mpjpe_mm"] == pytest.approx(0.0, abs=1e-6)  # all-zero target: scale 0 fits exactly
    assert data["per_action"]["Greeting"] == pytest.approx(20.0) and data["per_action"]["Walking"] is None
    assert data["per_joint"]["Neck"] == pytest.approx(15.0) and data["per_joint"]["LeftFoot"] == pytest.approx(25.0)
    assert set(data["per_joint"]) == set(JOINTS) and set(data["per_action"]) == set(CATEGORIES)
    md = paths["md"].read_text()
    assert "# tiny" in md and "| Method | Body part | Gaming" in md and "| LeftToeBase | 25.0 |" in md
    rows = list(csv.DictReader(paths["csv"].open()))
    assert rows[0]["name"] == "All" and float(rows[0]["mpjpe_mm"]) == pytest.approx(20.0)
    greeting = next(r for r in rows if r["name"] == "Greeting")
    assert float(greeting["upper_mm"]) == pytest.approx(10.0) and float(greeting["lower_mm"]) == pytest.approx(30.0)
    assert len(rows) == 1 + len(CATEGORIES) + J
    # the JSON is a valid input again (idempotent)
    assert normalize_results(data) == {"title": "tiny", **normalize_results(res)}


def test_normalize_rejects_incomplete():
    with pytest.raises(ValueError, match="mpjpe_mm"):
        normalize_results({"upper_mm": 1.0})
    bad = _results()
    bad["per_joint_mm"] = bad["per_joint_mm"][:3]
    with pytest.raises(ValueError, match="expected 16"):
        normalize_results(bad)


def test_stage_results_nested_and_pck_only(tmp_path):
    from egopose_pl.skeleton import HEATMAP_JOINTS

    pck = {"pck": 0.5, "per_joint": [1.0] * 7 + [0.0] * 7 + [float("nan")]}
    paths = write_report({"pose": _results(pa=False), "pck": pck}, tmp_path / "both", title="e2e")
    data = json.loads(paths["json"].read_text())
    assert data["pck"] == 0.5 and data["mpjpe_mm"] == pytest.approx(20.0)
    assert data["pck_per_joint"]["Neck"] == 1.0 and data["pck_per_joint"][HEATMAP_JOINTS[-1]] is None
    md = paths["md"].read_text()
    assert "2D PCK: 50.0 %" in md and "| Head | 15.0 | - |" in md and "| Neck | 15.0 | 100.0 |" in md

    paths = write_report({"pck": pck, "samples": 3}, tmp_path / "hm", title="heatmap")
    data = json.loads(paths["json"].read_text())
    assert "mpjpe_mm" not in data and data["samples"] == 3
    md = paths["md"].read_text()
    assert "by action" not in md and "Head" not in md and "| Neck | 100.0 |" in md
    rows = list(csv.DictReader(paths["csv"].open()))
    assert [r["name"] for r in rows] == ["All", *HEATMAP_JOINTS] and rows[0]["pck"] == "0.5000"
    with pytest.raises(ValueError, match="neither"):
        write_report({"samples": 1}, tmp_path / "none")


def test_paper_rows_beside_ours():
    from egopose_pl.evaluation.report import PAPER_TABLE2

    table = format_table2({**PAPER_TABLE2, "ours": _results()})
    lines = table.strip().splitlines()
    assert len(lines) == 2 + 4 * 3
    dual_avg = [c.strip() for c in lines[2 + 2 * 3 + 2].split("|")[1:-1]]
    assert dual_avg[:2] == ["paper: dual-branch", "average"] and dual_avg[-1] == "58.2"
    assert dual_avg[2 + TABLE2_ORDER.index("Walking")] == "57.7"
    martinez_lower = [c.strip() for c in lines[3].split("|")[1:-1]]
    assert martinez_lower[-1] == "164.8" and martinez_lower[2] == "-"
