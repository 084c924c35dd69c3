"""The notebooks: committed without outputs, and executed headless (nbclient, in memory) on tiny data.

Executing never writes back: each notebook is read into memory, run there, and the committed file is
checked to be byte-identical afterwards.
"""

from __future__ import annotations

import hashlib
import math
import re
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

ROOT = Path(__file__).resolve().parents[2]
NOTEBOOKS = ROOT / "notebooks"
NAMES = ["01_data_tour.ipynb", "02_results.ipynb"]


def _kernel_name() -> str:
    """The 'python3' kernel of this environment (ipykernel's own spec runs sys.executable)."""
    from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel

    try:
        KernelSpecManager().get_kernel_spec("python3")
    except NoSuchKernel:
        pytest.skip("no 'python3' Jupyter kernel in this environment (install ipykernel)")
    return "python3"


def _execute(name: str, parameters: str = "") -> tuple[object, str]:
    """Run notebook `name` in memory (cwd notebooks/) with `parameters` appended to its first code
    cell; returns (executed notebook, all stream text)."""
    path = NOTEBOOKS / name
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    nb = nbformat.read(path, as_version=4)
    if parameters:
        first = next(c for c in nb.cells if c.cell_type == "code")
        first.source += "\n" + parameters
    client = nbclient.NotebookClient(nb, timeout=300, kernel_name=_kernel_name(),
                                     resources={"metadata": {"path": str(NOTEBOOKS)}})
    client.execute()
    assert hashlib.sha256(path.read_bytes()).hexdigest() == digest, f"{name} was modified by executing it"
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs
                   if o.get("output_type") == "stream")
    return nb, text


def _number(text: str, pattern: str) -> float:
    m = re.search(pattern, text)
    assert m, f"no match for {pattern!r} in the notebook output:\n{text[-3000:]}"
    return float(m.group(1))


def _images(nb) -> int:
    return sum("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code" for o in c.outputs)


@pytest.mark.parametrize("name", NAMES)
def test_committed_notebook_is_clean(name):
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and code[0].source.startswith("# Parameters"), "the first code cell must hold the parameters"
    for i, cell in enumerate(code):
        assert cell.outputs == [], f"{name}: code cell {i} has outputs (clear them before committing)"
        assert cell.execution_count is None, f"{name}: code cell {i} has an execution count"


def test_data_tour_runs(tmp_path):  # ~7 s on 2 cores
    nb, text = _execute("01_data_tour.ipynb", f"WORK_DIR = {str(tmp_path)!r}")
    assert _number(text, r"stored labels reprojection error: max ([\d.]+) px") < 0.5
    assert _number(text, r"reprojection error after augmentation: ([\d.]+) px") < 0.5
    assert _number(text, r"heatmap round-trip error: max ([\d.]+) px") < 0.5
    # the lens gives the neck more pixels per cm than the feet
    assert _number(text, r"density Neck ([\d.]+) px/cm") > _number(text, r"LeftFoot ([\d.]+) px/cm")
    assert re.search(r"image\s+\(4, 3, 128, 128\) torch.uint8", text), "no batch of 4 uint8 images"
    assert _images(nb) >= 7
    assert sorted(p.name for p in (tmp_path / "synthetic").glob("*.tar")) == [
        "test-s0002-000000.tar", "train-s0000-000000.tar", "val-s0001-000000.tar"]


@pytest.mark.slow
def test_results_trains_then_evaluates_a_given_checkpoint(tmp_path, monkeypatch):
    monkeypatch.delenv("EGOPOSE_CHECKPOINT", raising=False)
    monkeypatch.delenv("EGOPOSE_SHARDS", raising=False)
    small = "FRAMES_PER_SUBJECT = 60\nTRAIN_BATCHES = 8"  # the notebook's own sizes, smaller
    nb, text = _execute("02_results.ipynb", f"WORK_DIR = {str(tmp_path)!r}\n{small}")
    mpjpe = _number(text, r"MPJPE: ([\d.]+) mm")
    samples = _number(text, r"samples: (\d+)")
    assert math.isfinite(mpjpe) and mpjpe > 0 and "trained 8 steps" in text
    assert samples == 60  # the test subject's frames, each once
    assert re.search(r"per-joint MPJPE \(mm\): \{.*\"RightToeBase\": [\d.]+\}", text)
    assert _images(nb) == 1
    ckpt = tmp_path / "run" / "checkpoints" / "best.ckpt"
    assert ckpt.is_file() and (tmp_path / "eval" / "results.json").is_file()

    # the same checkpoint and shards through the environment variables: the same numbers
    monkeypatch.setenv("EGOPOSE_CHECKPOINT", str(ckpt))
    monkeypatch.setenv("EGOPOSE_SHARDS", str(tmp_path / "shards" / "synthetic_pose" / "test-*.tar"))
    other = tmp_path / "again"
    _, again = _execute("02_results.ipynb", f"WORK_DIR = {str(other)!r}\n{small}")
    assert "trained" not in again
    assert _number(again, r"MPJPE: ([\d.]+) mm") == mpjpe
    assert (other / "eval" / "results.json").is_file()
