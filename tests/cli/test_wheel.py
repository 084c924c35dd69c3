"""The package as a wheel: built from the checkout, installed into a fresh virtual environment, its shipped configs
found by name from a folder that is no checkout (`egopose fit --config lifting_cpu`), and the `--config` name
errors. The dependencies are not reinstalled (a minute of downloads-free but slow torch install): the fresh
environment sees this one's site-packages through a .pth file, which adds their path only, so egopose_pl itself
can come only from the wheel."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

from helpers.cli import REPO, egopose


def test_configs_by_name_and_the_errors(tmp_path, monkeypatch):
    from egopose_pl.configs import CONF, expand_config_names, shipped_names

    assert {"heatmap", "heatmap_cpu", "lifting_cpu", "data/synthetic_pose", "trainer/ddp"} <= set(shipped_names())
    assert expand_config_names(["fit", "--config", "lifting_cpu", "-c", "data/synthetic_pose.yaml",
                                "--config=trainer/ddp", "--x", "1"]) == [
        "fit", "--config", str(CONF / "lifting_cpu.yaml"), "--config", str(CONF / "data/synthetic_pose.yaml"),
        "--config", str(CONF / "trainer/ddp.yaml"), "--x", "1"]
    own = tmp_path / "lifting_cpu"
    own.write_text("trainer: {}\n")
    monkeypatch.chdir(tmp_path)  # a file of that name in the working directory wins; inline YAML is left alone
    assert expand_config_names(["--config", "lifting_cpu", "--config", "{trainer: {max_steps: 1}}"]) == [
        "--config", "lifting_cpu", "--config", "{trainer: {max_steps: 1}}"]
    bad = egopose("fit", "--config", "lifting_gpu", cwd=tmp_path)
    assert bad.returncode == 2
    assert bad.stderr.strip().splitlines() == [
        "egopose: error: --config lifting_gpu: no such file and no shipped config of that name (shipped: "
        + ", ".join(shipped_names()) + ")"]
    assert (REPO / "conf").resolve() == CONF  # the checkout's conf/ is the shipped folder


@pytest.mark.slow
def test_the_wheel_fits_with_a_shipped_config_outside_a_checkout(shards, tmp_path):
    source, wheels = tmp_path / "source", tmp_path / "wheels"  # a copy: the build writes build/ and egg-info
    shutil.copytree(REPO / "src", source / "src", ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, source / name)
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w",
                            str(wheels), str(source)], cwd=tmp_path, capture_output=True, text=True)
    assert built.returncode == 0, built.stderr[-3000:]
    (wheel,) = wheels.glob("egopose_pl-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {"egopose_pl/conf/lifting_cpu.yaml", "egopose_pl/conf/data/synthetic_pose.yaml",
            "egopose_pl/conf/trainer/ddp.yaml"} <= names
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin/python"
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps", str(wheel)],
                   cwd=tmp_path, check=True, capture_output=True)
    site = Path(subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               check=True, capture_output=True, text=True).stdout.strip())
    (site / "dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"} | {"PYTHONWARNINGS": "ignore",
                                                                       "OMP_NUM_THREADS": "1"}
    where = subprocess.run([str(python), "-c", "import egopose_pl; print(egopose_pl.__file__)"], cwd=elsewhere,
                           env=env, check=True, capture_output=True, text=True).stdout.strip()
    assert Path(where).is_relative_to(site), where
    run = elsewhere / "runs/lifting"
    fit = subprocess.run([str(venv / "bin/egopose"), "fit", "--config", "lifting_cpu",
                          "--config", "data/synthetic_pose", "--shards_root", str(shards),
                          "--trainer.default_root_dir", str(run),
                          "--data.image_size", "64", "--data.batch_size", "8", "--data.num_workers", "0",
                          "--data.batches_per_epoch", "2", "--trainer.max_epochs", "1",
                          "--trainer.limit_val_batches", "1", "--trainer.enable_progress_bar", "false"],
                         cwd=elsewhere, env=env, capture_output=True, text=True, timeout=300)
    assert fit.returncode == 0, fit.stderr[-3000:]
    assert (run / "checkpoints/last.ckpt").is_file() and (run / "metrics.csv").is_file()


def test_the_ci_lock_pins_every_dependency_inside_its_range():
    """.ci/requirements.lock (the versions CI installs) names one version of every package pyproject.toml asks for
    (the runtime, test, export and loggers lists), each inside its range."""
    import tomllib
    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name

    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]
    asked = [Requirement(r) for r in [*project["dependencies"], *extras["test"], *extras["export"],
                                      *extras["loggers"]]]
    lines = [line for line in (REPO / ".ci/requirements.lock").read_text().splitlines() if line and line[0] != "#"]
    pinned = {canonicalize_name(name): version for name, version in (line.split("==") for line in lines)}
    assert len(pinned) == len(lines)
    outside = {str(r): pinned.get(canonicalize_name(r.name)) for r in asked if r.name != project["name"]
               and pinned.get(canonicalize_name(r.name)) not in r.specifier}
    assert not outside, f"locked versions outside pyproject.toml's ranges: {outside}"

