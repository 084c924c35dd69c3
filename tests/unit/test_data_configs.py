"""conf/data for the MPI datasets: each parses into SourceConfigs that read the splits its recipe writes."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from egopose_pl.data.sources import SourceConfig
from egopose_pl.recipes import egopw, mo2cap2, sceneego

from helpers.cli import egopose

CONF = Path(__file__).resolve().parents[2] / "conf"
# source -> the splits its recipe writes
RECIPE_SPLITS = {mo2cap2.SOURCE: {"test"}, sceneego.SOURCE: set(sceneego.SPLITS), egopw.SOURCE: {"train"},
                 "xr_egopose": {"train", "val", "test"}}


def sources(name: str) -> dict[str, list[SourceConfig]]:
    data = yaml.safe_load((CONF / "data" / name).read_text())["data"]
    return {k: [SourceConfig(**s) for s in v] for k, v in data.items()}


def pointed(cfgs: list[SourceConfig]) -> list[tuple[str, str]]:
    """(source name, split) each config's shard pattern reads: ${shards_root}/<source>/<split>-*.tar."""
    out = []
    for c in cfgs:
        for pattern in c.shards:
            root, source, split = pattern.split("/")
            assert root == "${shards_root}" and source == c.name and split.endswith("-*.tar"), pattern
            split = split.removesuffix("-*.tar")
            assert split in RECIPE_SPLITS[source], f"{pattern}: the {source} recipe writes no {split} split"
            out.append((source, split))
    return out


@pytest.mark.parametrize("name, want", [
    ("mo2cap2.yaml", {"test_sources": [("mo2cap2", "test")]}),
    ("sceneego.yaml", {"train_sources": [("sceneego", "train")], "val_sources": [("sceneego", "test")],
                       "test_sources": [("sceneego", "test")]}),
    ("egopw.yaml", {"train_sources": [("egopw", "train")]}),
    ("egocentric_mix.yaml", {"train_sources": [("xr_egopose", "train"), ("egopw", "train")],
                             "val_sources": [("xr_egopose", "val")],
                             "test_sources": [("mo2cap2", "test"), ("sceneego", "test")]}),
])
def test_configs_point_to_their_recipes_splits(name, want):
    got = sources(name)
    assert {k: pointed(v) for k, v in got.items()} == want
    assert all(c.augmentation == "fisheye" and c.use_3d for c in got.get("train_sources", []))


def test_mix_config_resolves_through_the_cli(tmp_path):
    proc = egopose("fit", "--config", str(CONF / "end_to_end_cpu.yaml"), "--config",
                   str(CONF / "data" / "egocentric_mix.yaml"), "--shards_root", str(tmp_path), "--print_config",
                   cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    data = yaml.safe_load(proc.stdout)["data"]
    assert [s["shards"] for s in data["test_sources"]] == [[f"{tmp_path}/mo2cap2/test-*.tar"],
                                                          [f"{tmp_path}/sceneego/test-*.tar"]]
    assert [(s["name"], s["weight"]) for s in data["train_sources"]] == [("xr_egopose", 0.7), ("egopw", 0.3)]


def _job_for(data: str) -> str:
    """A job config each data config is written for (pose-only and stored-heatmap sets train the lifter)."""
    return "lifting_cpu.yaml" if "pose" in data or "stage1" in data or data == "h36m.yaml" else "end_to_end_cpu.yaml"


JOBS = sorted(p.name for p in CONF.glob("*.yaml") if p.name != "lifting_stereo_cpu.yaml")  # a layer: see below
DATA = sorted(p.name for p in (CONF / "data").glob("*.yaml"))


def _data_for(job: str) -> str:
    return "synthetic_stereo_pose.yaml" if "stereo" in job else \
        "synthetic_pose.yaml" if job.startswith("lifting") else "synthetic.yaml"


@pytest.mark.parametrize("configs", [(j, f"data/{_data_for(j)}") for j in JOBS]
                         + [(_job_for(d), f"data/{d}") for d in DATA]
                         + [("lifting_cpu.yaml", "lifting_stereo_cpu.yaml", "data/synthetic_stereo_pose.yaml"),
                            ("lifting_cpu.yaml", "data/synthetic_pose.yaml", "trainer/ddp.yaml")], ids=str)
def test_every_config_in_conf_parses_through_the_cli(configs, tmp_path, capsys):
    """Each YAML under conf/ resolves through LightningCLI (class paths, keys, types, interpolation), in process."""
    from egopose_pl.cli.lightning import run_lightning_cli

    args = [a for c in configs for a in ("--config", str(CONF / c))]
    with pytest.raises(SystemExit) as done:
        run_lightning_cli(["fit", *args, "--shards_root", str(tmp_path), "--print_config"])
    captured = capsys.readouterr()
    assert done.value.code in (0, None), captured.err[-2000:]
    assert yaml.safe_load(captured.out)["model"]["class_path"].startswith("egopose_pl.stages.")
