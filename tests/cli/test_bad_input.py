"""The bad inputs and faults of issue 16, each built here and run through the command that met it, with its
expected outcome: a one-line error naming the file (and shard / key) with a non-zero exit, or a counted skip
in training. docs/training.md "Bad input and faults" lists the same cases."""

from __future__ import annotations

import io
import json
import os
import pickle
import re
import shutil
import signal
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import cv2
import lightning.pytorch as pl
import numpy as np
import pytest
import torch

from egopose_pl import safe_pickle
from egopose_pl.camera import synthetic_equidistant_camera
from egopose_pl.cli.data import data_main
from egopose_pl.data import sample as S
from egopose_pl.data.datamodule import EgoPoseDataModule, SourceConfig
from egopose_pl.data.recipe_runner import ShardWriter
from egopose_pl.data.shards import iter_raw_samples
from egopose_pl.errors import InputError
from egopose_pl.evaluation import evaluate
from egopose_pl.models import HeatmapNetConfig, LifterConfig
from egopose_pl.recipes import coco, h36m
from egopose_pl.skeleton import COCO_JOINTS, HEATMAP_TO_POSE
from egopose_pl.stages import HeatmapStage, LiftingStage
from egopose_pl.training.checkpoints import load_checkpoint

from helpers.cli import egopose, lifting_args
from helpers.processes import live_members
from helpers.stage_batches import loader, make_batch
from helpers.tars import write_tar

REPO = Path(__file__).resolve().parents[2]
SIZE = 64


# -- the corpus ----------------------------------------------------------------------------------------
def good_members(key: str, seed: int = 0) -> dict:
    """The members {ext: bytes, "__key__": key} of a valid 64 px fisheye sample with an image and 3D."""
    rng = np.random.default_rng(seed)
    camera = synthetic_equidistant_camera(SIZE, 190.0)
    theta, phi = rng.uniform(0, 1.2, 16), rng.uniform(0, 2 * np.pi, 16)
    pose = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
    pose = (pose * rng.uniform(0.3, 1.5, (16, 1))).astype(np.float32)
    kp2d = np.concatenate([camera.project(pose[HEATMAP_TO_POSE].astype(np.float64)), np.full((15, 1), 2.0)], 1)
    image = rng.integers(0, 255, (SIZE, SIZE, 3), dtype=np.uint8)
    meta = S.make_meta("unit", "train", camera, frame=seed, action="Talking", action_category=3)
    return S.encode(S.Sample(key=key, kp2d=kp2d.astype(np.float32), meta=meta, image=image, pose3d=pose))




def with_meta(raw: dict, key: str, **changes) -> dict:
    meta = json.loads(raw["json"])
    for name, value in changes.items():
        if name == "width":
            meta["camera"]["width"] = value
        else:
            meta[name] = value
    return {**raw, "__key__": key, "json": json.dumps(meta).encode()}


def npy_header(descr: str, shape: tuple[int, ...]) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": False, "shape": shape})
    return buf.getvalue()


def huge_tar_member(path: Path) -> Path:
    """A tar whose first header declares a 2^50-byte member (GNU base-256 size field)."""
    info = tarfile.TarInfo("k0.json")
    info.size = 2 ** 50
    path.write_bytes(info.tobuf(format=tarfile.GNU_FORMAT) + b"{}" + bytes(510) + bytes(1024))
    return path


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> dict[str, Path]:
    """Shards of bad input, each beside the good samples it is mixed with (see the test of each)."""
    d = tmp_path_factory.mktemp("corpus")
    good = [good_members(f"good{i}", i) for i in range(2)]
    kp = good[0]["kp2d.npy"]
    bad = {
        "npy_huge_kp2d": {**good[0], "kp2d.npy": npy_header("<f4", (10 ** 12,)) + kp[128:]},
        "npy_huge_heatmaps": {**good[0], "heatmaps.npy": npy_header("<f2", (15, 10 ** 6, 10 ** 6)) + bytes(64)},
        "category99": with_meta(good[0], "category99", action_category=99),
        "source_list": with_meta(good[0], "source_list", source=["a"]),
        "width_minus5": with_meta(good[0], "width_minus5", width=-5),
        "png_header_huge": {**{k: v for k, v in good[0].items() if k not in ("jpg", "png")},
                            "png": b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + (60000).to_bytes(4, "big") * 2 + bytes(8)},
    }
    for name in (*bad, "tar_huge", "good", "empty"):
        (d / name).mkdir()
    c = {key: write_tar(d / key / "train-000000.tar", [good[0], {**raw, "__key__": key}, good[1]])
         for key, raw in bad.items()}
    c["tar_huge"] = huge_tar_member(d / "tar_huge" / "train-000000.tar")
    c["good"] = write_tar(d / "good" / "train-000000.tar", good)
    c["empty"] = write_tar(d / "empty" / "train-000000.tar", [])
    return c


REASONS = {"npy_huge_kp2d": r"kp2d\.npy must be float32 \(15, 3\), got float32 \(1000000000000,\)",
           "npy_huge_heatmaps": r"heatmaps\.npy does not load: 64 data bytes, the header says \(15, 1000000, 1000000\)",
           "category99": r"json 'action_category' must be 0-8 or null, got 99",
           "source_list": r"json 'source' must be str, got \['a'\]",
           "width_minus5": r"json 'camera': camera width and height must be positive integers, got -5 x 64",
           "png_header_huge": r"png is 60000x60000 but the camera says 64x64",
           "tar_huge": r"damaged tar: a member header declares 1125899906842624 bytes"}


def datamodule(shards: Path) -> EgoPoseDataModule:
    src = SourceConfig("src", [str(shards)])
    return EgoPoseDataModule(train_sources=[src], val_sources=[src], batch_size=2, num_workers=0, image_size=SIZE,
                             batches_per_epoch=3, shuffle_buffer=1)


def check(capsys, *paths: Path) -> tuple[int, dict, str]:
    """`egopose data check --json PATHS`: (exit status, report, stderr)."""
    code = data_main(["check", *map(str, paths), "--json"])
    out, err = capsys.readouterr()
    return code, json.loads(out.strip().splitlines()[-1]) if out.strip() else {}, err


def one_line_error(err: str, prefix: str, *needles: str) -> str:
    """The last stderr line is the error (one line, starting with `prefix`, holding every needle); no traceback."""
    line = err.rstrip("\n").rsplit("\n", 1)[-1]
    assert "Traceback" not in err and line.startswith(prefix), err[-3000:]
    for needle in needles:
        assert re.search(needle, line), f"{needle!r} not in {line!r}"
    return line


# -- row 1: a source whose only shard holds no sample ---------------------------------------------------
def test_empty_source_is_an_error_naming_it_in_training_and_evaluation(corpus):
    dm = datamodule(corpus["empty"])
    for build in (dm.train_dataloader, dm.val_dataloader):
        with pytest.raises(InputError, match=r"source 'src': no samples in its 1 shard\(s\) \(.*train-000000\.tar\)"):
            build()


def test_fit_validate_test_on_an_empty_source_exit_2_at_once(tmp_path):
    root = tmp_path / "root"
    (root / "synthetic_pose").mkdir(parents=True)
    for split in ("train", "val", "test"):
        write_tar(root / "synthetic_pose" / f"{split}-000000.tar", [])
    for command in ("fit", "validate", "test"):
        proc = egopose(command, *lifting_args(root, tmp_path / command), cwd=tmp_path, timeout=120)
        assert proc.returncode == 2, proc.stderr[-2000:]
        one_line_error(proc.stderr, "egopose: error: source 'synthetic_pose': no samples in its 1 shard(s)")
        assert not (tmp_path / command / "results.json").exists()


# -- rows 2 and 4: declared sizes and metadata, checked before allocating -----------------------------------
@pytest.mark.parametrize("case", sorted(REASONS))
def test_data_check_reports_each_bad_sample_and_exits_1(corpus, capsys, case):
    code, report, _ = check(capsys, corpus[case])
    assert code == 1
    (error,) = report["errors"]
    assert re.search(REASONS[case], error["reason"]) and error["shard"] == str(corpus[case])
    if case != "tar_huge":
        assert error["key"] == case and report["samples"] == 2


@pytest.mark.parametrize("case", sorted(set(REASONS) - {"tar_huge"}))
def test_training_skips_and_counts_each_bad_sample(corpus, case):
    dm = datamodule(corpus[case])
    with pytest.warns(RuntimeWarning, match=rf"train-000000\.tar: sample '{case}': {REASONS[case]}"):
        keys = [k for batch in dm.train_dataloader() for k in batch["key"]]
    assert set(keys) == {"good0", "good1"} and dm.skipped["src"] >= 1


def test_training_skips_a_damaged_tar_and_validation_names_it(corpus):
    both = SourceConfig("src", [str(corpus["good"]), str(corpus["tar_huge"])])
    dm = EgoPoseDataModule(train_sources=[both], val_sources=[both], batch_size=2, num_workers=0, image_size=SIZE,
                           batches_per_epoch=4, shuffle_buffer=1)
    with pytest.warns(RuntimeWarning, match=REASONS["tar_huge"]):
        keys = [k for batch in dm.train_dataloader() for k in batch["key"]]
    assert set(keys) == {"good0", "good1"} and dm.skipped["src"] >= 1
    with pytest.raises(S.SampleError, match=rf"tar_huge/train-000000\.tar: sample '<start>': {REASONS['tar_huge']}"):
        list(dm.val_dataloader())


@pytest.mark.parametrize("case", ["npy_huge_heatmaps", "category99", "width_minus5"])
def test_validation_names_shard_and_key(corpus, case):
    with pytest.raises(S.SampleError, match=rf"{case}/train-000000\.tar: sample '{case}': {REASONS[case]}"):
        list(datamodule(corpus[case]).val_dataloader())


def test_schema_refuses_bad_metadata_in_memory():
    good = S.decode(good_members("k"))
    for field, value, reason in (("frame", True, "'frame' must be int"), ("split", None, "'split' must be str"),
                                 ("action_category", -1, "must be 0-8 or null")):
        bad = S.Sample(key="k", kp2d=good.kp2d, meta={**good.meta, field: value}, pose3d=good.pose3d)
        with pytest.raises(S.SampleError, match=reason):
            S.encode(bad)
    for camera, reason in (({**good.meta["camera"], "model": "fisheye9"}, "camera model 'fisheye9'"),
                           ({**good.meta["camera"], "params": {**good.meta["camera"]["params"], "fx": float("nan")}},
                            "fx must be finite"),
                           ({**good.meta["camera"], "width": 64.5}, "positive integers")):
        with pytest.raises(S.SampleError, match=reason):
            S.encode(S.Sample(key="k", kp2d=good.kp2d, meta={**good.meta, "camera": camera}, pose3d=good.pose3d))


# -- row 3: no samples in evaluate / validate / data check -------------------------------------------------
@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> dict[str, Path]:
    """A tiny LiftingStage and HeatmapStage checkpoint (64 px), saved by a real Trainer."""
    d = tmp_path_factory.mktemp("ckpt")
    torch.manual_seed(0)
    batch = make_batch(2, image_size=SIZE)
    out = {}
    for name, model in (("lift", LiftingStage(image_size=SIZE, lifter=LifterConfig(hidden=32))),
                        ("hm", HeatmapStage(image_size=SIZE, heatmap_net=HeatmapNetConfig(18, 16)))):
        trainer = pl.Trainer(max_steps=1, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                             enable_model_summary=False, accelerator="cpu", default_root_dir=d)
        trainer.fit(model, loader([batch]))
        trainer.save_checkpoint(d / f"{name}.ckpt")
        out[name] = d / f"{name}.ckpt"
    return out


def test_evaluate_with_no_samples_exits_2_and_writes_nothing(corpus, checkpoints, tmp_path, capsys):
    out = tmp_path / "eval"
    assert evaluate.main([str(checkpoints["lift"]), str(corpus["empty"]), "--out", str(out)]) == 2
    one_line_error(capsys.readouterr().err, "egopose evaluate: source 'eval': no samples", "train-000000.tar")
    assert not out.exists()


def test_data_check_with_no_samples_exits_non_zero(corpus, tmp_path, capsys):
    code, report, err = check(capsys, corpus["empty"])
    assert code == 1 and report["samples"] == 0 and "no samples in" in err
    (tmp_path / "nothing").mkdir()
    with pytest.raises(SystemExit) as exited:
        data_main(["check", str(tmp_path / "nothing")])
    assert exited.value.code == 2 and "no shards in" in capsys.readouterr().err
    unbalanced = f"{tmp_path}/train-{{0000..0001.tar"
    with pytest.raises(SystemExit) as exited:
        data_main(["check", unbalanced])
    err = capsys.readouterr().err
    assert exited.value.code == 2 and err == (f"egopose data check: shard pattern {unbalanced!r}: unbalanced braces "
                                              "(it matches no file)\n")


# -- rows 5 and 6: COCO keys and boxes; the writer refuses a duplicate key ------------------------------------
def coco_person(image_id: int, ann_id: int | None, bbox=(20.0, 10.0, 40.0, 60.0)) -> dict:
    """A person of image `image_id` (90x80 px), its 17 keypoints labelled inside the image; no id when None."""
    rng = np.random.default_rng(ann_id or 0)
    kp = np.stack([rng.uniform(20, 60, 17), rng.uniform(10, 70, 17), np.full(17, 2.0)], 1)
    ann = {"image_id": image_id, "keypoints": kp.ravel().tolist(), "num_keypoints": 17, "bbox": list(bbox),
           "iscrowd": 0}
    return ann if ann_id is None else {**ann, "id": ann_id}


@pytest.fixture
def coco_files(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    cv2.imwrite(str(images / "a.jpg"), np.random.default_rng(0).integers(0, 255, (80, 90, 3), dtype=np.uint8))

    def write(annotations, image_entries=None, name="person_keypoints_val.json") -> Path:
        data = {"images": image_entries or [{"id": 2, "file_name": "a.jpg", "width": 90, "height": 80}],
                "annotations": annotations, "categories": [{"id": 1, "name": "person", "keypoints": list(COCO_JOINTS)}]}
        (tmp_path / name).write_text(json.dumps(data))
        return tmp_path / name

    return tmp_path, images, write


def test_coco_annotations_without_id_get_keys_from_their_position(coco_files, capsys):
    root, images, write = coco_files
    ann = write([coco_person(2, None), coco_person(2, None), coco_person(2, 7)])
    out = root / "out"
    assert coco.main(["--annotations", str(ann), "--images", str(images), "--out", str(out), "--size", "32"]) == 0
    assert json.loads((out / "summary.json").read_text())["written"] == {"val": 3}
    code, report, _ = check(capsys, out)
    assert code == 0 and report["samples"] == 3
    keys = {raw["__key__"] for raw in iter_raw_samples(str(next(out.glob("*.tar"))))}
    assert keys == {"coco_2_n0", "coco_2_n1", "coco_2_7"}


def test_coco_duplicate_ids_are_an_error_naming_both_annotations(coco_files, capsys):
    root, images, write = coco_files
    ann = write([coco_person(2, 7), coco_person(2, 7)])
    assert coco.main(["--annotations", str(ann), "--images", str(images), "--out", str(root / "o")]) == 2
    one_line_error(capsys.readouterr().err, "coco.py: error: sample key 'coco_2_7' twice in one run",
                   r"annotations\[0\] \(id 7, image a\.jpg\)", r"annotations\[1\] \(id 7, image a\.jpg\)")


def test_shard_writer_refuses_a_duplicate_key(tmp_path):
    good = S.decode(good_members("k"))
    with pytest.raises(InputError, match=r"sample key 'k' twice in one run: from first\.json and from second\.json"):
        with ShardWriter(tmp_path, "x") as writer:
            for origin in ("first.json", "second.json"):
                writer.write(S.Sample(key="k", kp2d=good.kp2d, meta=good.meta, pose3d=good.pose3d, origin=origin))
    assert not list(tmp_path.iterdir())


def test_coco_absurd_boxes_are_counted_skips(coco_files):
    root, images, write = coco_files
    ann = write([coco_person(2, 1, (0.0, 0.0, 1e9, 1e9)), coco_person(2, 2, (5000.0, 5000.0, 10.0, 10.0)),
                 coco_person(2, 3)])
    out = root / "out"
    assert coco.main(["--annotations", str(ann), "--images", str(images), "--out", str(out), "--size", "32"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["written"] == {"val": 1}
    assert summary["skipped"] == {"absurd box (not finite, far larger than the image, or centred outside it)": 2}


# -- row 7: a checkpoint of another stage as --ckpt_path -------------------------------------------------
@pytest.fixture(scope="module")
def pose_shards(tmp_path_factory) -> Path:
    from egopose_pl.recipes.synthetic import generate

    root = tmp_path_factory.mktemp("pose")
    generate(root / "synthetic_pose", subjects=3, frames_per_subject=6, pose_only=True)
    return root


def test_ckpt_path_of_another_stage_is_an_error_naming_file_and_classes(pose_shards, checkpoints, tmp_path):
    hm = checkpoints["hm"]
    proc = egopose("fit", *lifting_args(pose_shards, tmp_path / "file"), "--ckpt_path", str(hm), cwd=tmp_path)
    assert proc.returncode == 2
    one_line_error(proc.stderr, f"egopose: error: {hm}: checkpoint of HeatmapStage, expected LiftingStage")
    run = tmp_path / "last"
    (run / "checkpoints").mkdir(parents=True)
    shutil.copy(hm, run / "checkpoints" / "last.ckpt")
    proc = egopose("fit", *lifting_args(pose_shards, run), "--ckpt_path", "last", cwd=tmp_path)
    assert proc.returncode == 2
    one_line_error(proc.stderr, f"egopose: error: {run / 'checkpoints' / 'last.ckpt'}: checkpoint of HeatmapStage, "
                                "expected LiftingStage")


# -- rows 8 and 9: SIGTERM / SIGINT; weights-only whatever the environment says -----------------------------
@pytest.mark.slow
@pytest.mark.parametrize("name, code", [("SIGTERM", 143), ("SIGINT", 130)])
def test_a_stopped_fit_exits_non_zero_with_its_checkpoint(pose_shards, tmp_path, name, code):
    run = tmp_path / "run"
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "egopose_pl", "fit", *lifting_args(
        pose_shards, run, "--data.batches_per_epoch", "100000", "--checkpoint_every_n_steps", "2")],
        cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        # a job started in the background (nohup, `&`) inherits SIGINT ignored, and Python keeps it so: give the
        # child the default handling a terminal's Ctrl-C meets
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    last = run / "checkpoints" / "last.ckpt"
    try:
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None and not last.is_file():
            time.sleep(0.1)
        time.sleep(0.5)
        proc.send_signal(signal.Signals[name])
        err = proc.communicate(timeout=60)[1]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == code, err[-3000:]
    assert load_checkpoint(last)["global_step"] >= 2
    one_line_error(err, f"egopose: stopped by {name}")


@pytest.mark.slow
@pytest.mark.parametrize("command", ["data check", "evaluate", "heatmaps", "test"])
def test_sigterm_ends_a_command_stalled_on_a_stream_at_once(command, tmp_path):
    """Commands that train nothing, waiting on a `pipe:` that sends nothing (STREAM_TIMEOUT is minutes away), end
    within seconds of SIGTERM with one line and 143 (evaluate and test inside Lightning's test loop, whose own
    handler only flags SIGTERM for the next step), and the `pipe:` command's shell and `sleep` end with them
    (before, they lived on, orphaned)."""
    from helpers.stored import stored_checkpoint

    group_file = tmp_path / "group"
    stalled = f"pipe:echo $$ > {group_file}; sleep 120"
    args = {"data check": ["data", "check", stalled],
            "evaluate": ["evaluate", str(stored_checkpoint("lifting", tmp_path)), stalled, "--out",
                         str(tmp_path / "out")],
            "heatmaps": ["heatmaps", str(stored_checkpoint("heatmap", tmp_path)), stalled, "--out",
                         str(tmp_path / "out")],
            "test": ["test", *lifting_args(tmp_path, tmp_path / "run"), "--ckpt_path",
                     str(stored_checkpoint("lifting", tmp_path)),
                     "--data.test_sources", json.dumps([{"name": "stalled", "shards": [stalled]}])]}[command]
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "egopose_pl", *args], cwd=tmp_path, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while not (group_file.exists() and group_file.read_text().strip()) and time.monotonic() < deadline:
            time.sleep(0.1)  # imports done, the read waiting on the stalled command
        assert proc.poll() is None, proc.stderr.read()[-2000:]
        group = int(group_file.read_text())
        assert live_members(group=group)
        start = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=60)
        assert time.monotonic() - start < 30  # seconds of teardown on a loaded machine; STREAM_TIMEOUT is 120
        deadline = time.monotonic() + 10
        while live_members(group=group) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert live_members(group=group) == []
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()
    err = proc.stderr.read()
    assert proc.returncode == 128 + signal.SIGTERM and "Traceback" not in err
    assert "egopose: stopped by SIGTERM\n" in err  # (data check's progress bar closes after it)


def evil_checkpoint(path: Path, marker: Path) -> Path:
    class Evil:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    torch.save({"state_dict": {}, "payload": Evil()}, path)
    return path


def test_weights_only_whatever_the_environment_says(pose_shards, tmp_path, monkeypatch):
    marker = tmp_path / "code-ran"
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    last = evil_checkpoint(run / "checkpoints" / "last.ckpt", marker)
    env = {"TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD": "1"}
    proc = egopose("fit", *lifting_args(pose_shards, run), "--ckpt_path", "last", cwd=tmp_path, env=env)
    assert proc.returncode == 2 and not marker.exists()
    one_line_error(proc.stderr, f"egopose: error: {last}: cannot read as a weights-only checkpoint", "GLOBAL")
    monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    with pytest.raises(InputError, match="cannot read as a weights-only checkpoint"):
        load_checkpoint(last)
    assert not marker.exists()


# -- row 10: a tiny pickle that would allocate gigabytes ---------------------------------------------------
BYTEARRAY_6E9 = b"\x80\x02c__builtin__\nbytearray\n" + pickle.dumps(6 * 10 ** 9, 2)[2:-1] + b"\x85R."  # 35 bytes

def test_restricted_unpickler_caps_what_it_builds(tmp_path):
    tiny = BYTEARRAY_6E9
    state = b"\x80\x02cnumpy\ndtype\nX\x02\x00\x00\x00V8\x89\x88\x87R(K\x03X\x01\x00\x00\x00|NNNK\x08K\x01K?tb."
    huge_array = pickle.dumps(np.zeros(1), 2).replace(b"K\x01\x85", b"J\x00\xca\x9a;\x85")  # shape (10^9,), 8 bytes
    for name, data, reason in (("bytearray.pkl", tiny, r"refusing to build a bytearray of 6000000000 bytes"),
                               ("flags.pkl", state, r"refusing to unpickle a dtype state other than a byte order"),
                               ("array.pkl", huge_array, r"refusing to unpickle an array of \(1000000000,\)")):
        (tmp_path / name).write_bytes(data)
        with pytest.raises(pickle.UnpicklingError, match=rf"{name}: {reason}"):
            safe_pickle.load(tmp_path / name)


# -- row 11: the recipes' one error path ------------------------------------------------------------------
def test_recipes_report_bad_input_in_one_line_naming_the_file(coco_files, tmp_path, capsys):
    root, images, write = coco_files
    cases = [
        (write([coco_person(2, 1)], [{"id": 2, "width": 90, "height": 80}], "no_name.json"),
         r"no_name\.json: images\[0\] lacks an integer 'id' or a 'file_name'"),
        (write([coco_person(2, 1)], [{"file_name": "a.jpg"}], "no_id.json"),
         r"no_id\.json: images\[0\] lacks an integer 'id'"),
        (write([coco_person(2, 1), 5], None, "ann5.json"), r"ann5\.json: annotations\[1\] is not an object"),
    ]
    (root / "broken.json").write_text('{"images": [')
    cases.append((root / "broken.json", r"broken\.json: cannot read the annotations"))
    for path, reason in cases:
        assert coco.main(["--annotations", str(path), "--images", str(images), "--out", str(root / "o")]) == 2
        one_line_error(capsys.readouterr().err, "coco.py: error: ", reason)
    good = write([coco_person(2, 1)])
    assert coco.main(["--annotations", str(good), "--images", str(images), "--out", str(root / "o")]) == 0
    capsys.readouterr()
    assert coco.main(["--annotations", str(good), "--images", str(images), "--out", str(root / "o"), "--size",
                      "32"]) == 2
    one_line_error(capsys.readouterr().err, "coco.py: error: ", r"recipe\.json: .* other options \(differs in "
                                                                r"\['size'\]")

    class RunsCode:
        def __reduce__(self):
            return (os.system, ("echo should-never-run",))

    for name, data, reason in (("evil.pkl", pickle.dumps({"S1": RunsCode()}), r"refusing to unpickle posix\.system"),
                               ("big.pkl", BYTEARRAY_6E9, "refusing to build a bytearray"),
                               ("bad.json", b'{"S9": {"1": {"f": ["a", 1]}}}', r"camera entry 'S9'")):
        (tmp_path / name).write_bytes(data)
        assert h36m.main(["--npz", str(tmp_path / "none.npz"), "--images", str(tmp_path), "--cameras",
                          str(tmp_path / name), "--out", str(tmp_path / "h")]) == 2
        one_line_error(capsys.readouterr().err, "h36m.py: error: ", rf"{name}: .*{reason}")


# -- row 12: a recipe killed with SIGKILL: no orphaned workers, the rerun succeeds ------------------------------
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="workers follow their parent through prctl")
@pytest.mark.parametrize("victim", ["recipe", "worker"])
def test_recipe_killed_leaves_no_worker_and_a_rerun_succeeds(tmp_path, capsys, victim):
    out = tmp_path / "out"
    cmd = [sys.executable, str(REPO / "data_recipes/synthetic.py"), "--out", str(out), "--subjects", "6",
           "--frames-per-subject", "40", "--image-size", "48", "--workers", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None and not list(out.glob("*.tar*")):
        time.sleep(0.02)
    assert proc.poll() is None, "finished before it could be killed"
    workers = [pid for pid in live_members(session=proc.pid) if pid != proc.pid]
    assert len(workers) >= 2  # the recipe's two workers
    os.kill(proc.pid if victim == "recipe" else workers[0], signal.SIGKILL)
    err = proc.communicate(timeout=60)[1]
    if victim == "worker":  # the recipe notices, ends the other worker and says so
        assert proc.returncode == 2
        one_line_error(err, "synthetic.py: error: ", rf"{out}: a recipe worker died")
    deadline = time.time() + 10
    while live_members(session=proc.pid) and time.time() < deadline:
        time.sleep(0.05)
    assert live_members(session=proc.pid) == []
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    assert sum(json.loads((out / "index.json").read_text())["shards"].values()) == 240
    code, report, _ = check(capsys, out)
    assert code == 0 and report["samples"] == 240


LOADER_SCRIPT = """
import sys
from egopose_pl.data.datamodule import EgoPoseDataModule, SourceConfig
dm = EgoPoseDataModule(train_sources=[SourceConfig("ego", [sys.argv[1]])], batch_size=2, num_workers=2,
                       image_size=64, batches_per_epoch=1000000)
for batch in dm.train_dataloader():
    print("batch", flush=True)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="workers follow their parent through prctl")
def test_loader_workers_die_with_a_killed_trainer(shards, tmp_path):
    """A training process killed with SIGKILL (a node's OOM killer, `kill -9`) leaves no DataLoader worker
    behind (they held ~540 MB each after a killed `egopose heatmaps`)."""
    cmd = [sys.executable, "-c", LOADER_SCRIPT, str(shards / "synthetic" / "train-*.tar")]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, start_new_session=True)
    assert proc.stdout.readline() == "batch\n"  # the workers are up and loading
    workers = [pid for pid in live_members(session=proc.pid) if pid != proc.pid]
    assert len(workers) >= 2
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    deadline = time.time() + 2  # the kernel ends them at once; torch's own watchdog only polls every 5 s, when idle
    while live_members(session=proc.pid) and time.time() < deadline:
        time.sleep(0.05)
    assert live_members(session=proc.pid) == []


# -- row 13: a malformed index.json, an empty checkpoint, a bad sample in an evaluate worker -----------------
def test_malformed_index_json_is_reported_by_data_check(corpus, tmp_path, capsys):
    folder = tmp_path / "shards"
    folder.mkdir()
    shutil.copy(corpus["good"], folder / "train-000000.tar")
    for text, reason in (("{not json", "not a readable index.json"),
                         ('{"shards": {"train-000000.tar": "2"}}', "'shards' must map shard names to sample counts")):
        (folder / "index.json").write_text(text)
        code, report, _ = check(capsys, folder)
        assert code == 1 and report["samples"] == 2
        assert report["errors"] == [{"shard": str(folder / "index.json"), "key": "<index>",
                                     "reason": report["errors"][0]["reason"]}]
        assert reason in report["errors"][0]["reason"]


def test_empty_checkpoint_names_the_reason(corpus, tmp_path, capsys):
    empty = tmp_path / "empty.ckpt"
    empty.write_bytes(b"")
    assert evaluate.main([str(empty), str(corpus["good"])]) == 2
    one_line_error(capsys.readouterr().err, f"egopose evaluate: {empty}: cannot read as a weights-only checkpoint: "
                                            "an empty file")


def test_a_bad_sample_in_an_evaluate_worker_is_one_line(corpus, checkpoints, tmp_path, capsys):
    out = tmp_path / "eval"
    assert evaluate.main([str(checkpoints["lift"]), str(corpus["category99"]), "--out", str(out),
                          "--num-workers", "1"]) == 2
    err = capsys.readouterr().err
    line = one_line_error(err, "egopose evaluate: ", r"category99/train-000000\.tar: sample 'category99': "
                                                      + REASONS["category99"])
    assert err.strip() == line and not out.exists()

