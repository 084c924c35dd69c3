"""Shared pytest fixtures, the folder markers (tests/unit, recipes, cli and e2e mark their tests with the folder's
name: `-m unit`; `make test-fast` runs unit and recipes) and the order the parallel workers take the tests in."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from helpers.shards import write_fisheye_shards

FOLDER_MARKERS = ("unit", "recipes", "cli", "e2e")


@pytest.hookimpl(trylast=True)  # after a plugin that shuffles (pytest-randomly): its order kept within each group
def pytest_collection_modifyitems(config, items):
    """The folder markers; then the `slow` tests first, the other cli and e2e tests next: the parallel workers start
    on the long tests and end on short ones, rather than one of them finishing a minute-long test alone."""
    for item in items:
        folder = item.path.parent.name
        if folder in FOLDER_MARKERS:
            item.add_marker(getattr(pytest.mark, folder))
    items.sort(key=lambda item: (item.get_closest_marker("slow") is None, item.path.parent.name not in ("cli", "e2e")))


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One intra-op thread in each test process: xdist runs one process per core, and the models here are tiny."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def make_fisheye_shards(tmp_path):
    """Factory: make_fisheye_shards(name="train", **kw) -> (shard paths, keys) under tmp_path/name."""

    def make(name: str = "train", **kw):
        return write_fisheye_shards(tmp_path / name, **kw)

    return make


@pytest.fixture(scope="session")
def shards(tmp_path_factory) -> Path:
    """Generated once per test process for the tests that train or test on them: pose-only shards of 4 subjects
    x 41 frames (train 82, val 41, test 41 samples: an odd val count so two ranks get 21 / 20 samples) and image
    shards of 3 subjects x 4 frames at 64 px."""
    from egopose_pl.recipes.synthetic import generate

    root = tmp_path_factory.mktemp("shards")
    generate(root / "synthetic_pose", subjects=4, frames_per_subject=41, pose_only=True)
    generate(root / "synthetic", subjects=3, frames_per_subject=4, image_size=64)
    return root
