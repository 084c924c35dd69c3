import io
import json
import os
import tarfile

import numpy as np
import pytest

from egopose_pl.camera import xr_egopose_camera
from egopose_pl.data import sample as S
from egopose_pl.data.check import check_shards
from egopose_pl.data.recipe_runner import Chunk, ShardWriter, Skip, run_recipe
from egopose_pl.data.shards import expand_paths, iter_raw_samples
from egopose_pl.errors import InputError
from egopose_pl.recipes.common import sample_key

from helpers.cli import egopose


def make_sample(key="s0", seed=0, with_3d=True, with_image=True, split="train", source="unit", heatmaps=None):
    rng = np.random.default_rng(seed)
    cam = xr_egopose_camera(800, 64) if with_image else xr_egopose_camera()
    pose = (rng.normal(0, 0.3, (16, 3)) + [0, 0, 1.0]).astype(np.float32)
    kp = np.zeros((15, 3), np.float32)
    kp[:, :2] = cam.project(pose[1:].astype(np.float64))
    kp[:, 2] = 2
    image = rng.integers(0, 255, (64, 64, 3), dtype=np.uint8) if with_image else None
    meta = S.make_meta(source, split, cam, subject="subj", sequence="seq", frame=seed, action="walking",
                       action_category=8)
    return S.Sample(key=key, kp2d=kp, meta=meta, image=image, pose3d=pose if with_3d else None, image_format="png",
                    heatmaps=heatmaps)


def test_round_trip_is_exact():
    s = make_sample()
    back = S.decode(S.encode(s))
    assert back.key == s.key and back.meta == json.loads(json.dumps(s.meta))
    assert np.array_equal(back.kp2d, s.kp2d) and np.array_equal(back.pose3d, s.pose3d)
    assert np.array_equal(back.image, s.image)  # png is lossless
    pose_only = S.decode(S.encode(make_sample(with_image=False, with_3d=False)))
    assert pose_only.image is None and pose_only.pose3d is None and pose_only.heatmaps is None
    maps = np.random.default_rng(0).random((15, 5, 5)).astype(np.float16)
    with_maps = S.decode(S.encode(make_sample(heatmaps=maps)))
    assert with_maps.heatmaps.dtype == np.float16 and np.array_equal(with_maps.heatmaps, maps)
    h36m = make_sample()
    h36m.pose3d_h36m = np.random.default_rng(1).normal(0, 0.3, (17, 3)).astype(np.float32)
    assert np.array_equal(S.decode(S.encode(h36m)).pose3d_h36m, h36m.pose3d_h36m) and back.pose3d_h36m is None


@pytest.mark.parametrize("mutate,message", [
    (lambda s: setattr(s, "key", "a.b"), "contain no '.'"),
    (lambda s: setattr(s, "kp2d", s.kp2d[:14]), "kp2d.npy must be float32"),
    (lambda s: setattr(s, "kp2d", s.kp2d.astype(np.float64)), "kp2d.npy must be float32"),
    (lambda s: s.kp2d.__setitem__((3, 0), np.nan), "kp2d.npy has non-finite"),
    (lambda s: s.kp2d.__setitem__((3, 2), 5), "visibility must be 0, 1 or 2"),
    (lambda s: setattr(s, "pose3d", s.pose3d[:, :2].copy()), "pose3d.npy must be float32"),
    (lambda s: s.pose3d.__setitem__((0, 0), np.inf), "pose3d.npy has non-finite"),
    (lambda s: s.meta.pop("camera"), "json lacks \\['camera'\\]"),
    (lambda s: s.meta.__setitem__("camera", {"model": "nope"}), "json 'camera'"),
    (lambda s: setattr(s, "image", s.image[:, :32]), "but the camera says"),
    (lambda s: setattr(s, "pose3d_mask", np.ones(16, bool)[:5]), "pose3d_mask.npy must be bool"),
    (lambda s: setattr(s, "pose3d_h36m", np.zeros((16, 3), np.float32)), r"pose3d_h36m.npy must be float32 \(17, 3\)"),
    (lambda s: setattr(s, "heatmaps", np.zeros((15, 7, 6), np.float16)), r"heatmaps.npy must be float16 \(15, h, h\)"),
    (lambda s: setattr(s, "heatmaps", np.zeros((14, 7, 7), np.float16)), "heatmaps.npy must be float16"),
    (lambda s: setattr(s, "heatmaps", np.zeros((15, 2, 2), np.float16)), "with h >= 3"),
    (lambda s: setattr(s, "heatmaps", np.zeros((15, 7, 7), np.float32)), "heatmaps.npy must be float16.*float32"),
    (lambda s: setattr(s, "heatmaps", np.full((15, 7, 7), np.inf, np.float16)), "heatmaps.npy has non-finite"),
])
def test_validation_errors_name_the_reason(mutate, message):
    s = make_sample()
    mutate(s)
    with pytest.raises(S.SampleError, match=message):
        S.validate(s, "shard.tar")


def test_decode_errors_name_shard_key_and_member():
    raw = S.encode(make_sample(key="frame7"))
    bad = dict(raw, png=b"not an image")
    with pytest.raises(S.SampleError, match=r"x.tar: sample 'frame7': png does not decode"):
        S.decode(bad, "x.tar")
    with pytest.raises(S.SampleError, match="missing kp2d.npy"):
        S.decode({k: v for k, v in raw.items() if k != "kp2d.npy"}, "x.tar")
    with pytest.raises(S.SampleError, match="does not load"):
        S.decode(dict(raw, **{"pose3d.npy": b"\x93NUMPY garbage"}), "x.tar")
    with pytest.raises(S.SampleError, match="unexpected members"):
        S.decode(dict(raw, **{"1.kp2d.npy": raw["kp2d.npy"]}), "x.tar")
    with pytest.raises(S.SampleError, match="json does not parse"):
        S.decode(dict(raw, json=b"{"), "x.tar")
    wide = S.npy_bytes(np.zeros((15, 7, 7), np.float32))
    with pytest.raises(S.SampleError, match=r"x.tar: sample 'frame7': heatmaps.npy must be float16"):
        S.decode(dict(raw, **{"heatmaps.npy": wide}), "x.tar")
    nan = S.npy_bytes(np.full((15, 7, 7), np.nan, np.float16))
    with pytest.raises(S.SampleError, match=r"x.tar: sample 'frame7': heatmaps.npy has non-finite"):
        S.decode(dict(raw, **{"heatmaps.npy": nan}), "x.tar", decode_images=False)


def test_pickled_arrays_are_refused():
    import io

    buf = io.BytesIO()
    np.save(buf, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    raw = dict(S.encode(make_sample()), **{"kp2d.npy": buf.getvalue()})
    with pytest.raises(S.SampleError, match="kp2d.npy does not load"):
        S.decode(raw, "x.tar")


def test_writer_shards_by_count_and_size_atomically(tmp_path):
    with ShardWriter(tmp_path, "train", max_count=3) as w:
        for i in range(7):
            w.write(make_sample(f"k{i}", i))
    assert w.counts == {"train-000000.tar": 3, "train-000001.tar": 3, "train-000002.tar": 1}
    assert not list(tmp_path.glob("*.tmp"))
    keys = [raw["__key__"] for p in sorted(tmp_path.glob("*.tar")) for raw in iter_raw_samples(str(p))]
    assert keys == [f"k{i}" for i in range(7)]
    with ShardWriter(tmp_path / "big", "x", max_count=100, max_size=30_000) as w:
        for i in range(5):
            w.write(make_sample(f"k{i}", i))
    assert len(w.counts) > 1 and sum(w.counts.values()) == 5


def test_writer_killed_midway_leaves_no_complete_looking_shard(tmp_path):
    with pytest.raises(RuntimeError):
        with ShardWriter(tmp_path, "train", max_count=100) as w:
            w.write(make_sample("a"))
            raise RuntimeError("killed")
    assert not list(tmp_path.iterdir())


def produce(chunk):
    for i in range(chunk.payload):
        if i == 1:
            yield Skip("odd frame", f"{chunk.name}/{i}")
        else:
            yield make_sample(f"{chunk.name}_{i}", i, split=chunk.split)


def test_two_inputs_of_one_chunk_name_are_refused_before_anything_is_written(tmp_path):
    """EgoPW's 'a_b/c' and 'a/b_c', UnrealEgo's 'Lab Scene' and 'Lab_Scene' become one sample key: the recipe
    would write and resume one chunk's shards for both."""
    keys = [sample_key("a_b", "c", "0000"), sample_key("a", "b_c", "0000")]
    with pytest.raises(InputError, match=rf"{tmp_path}: two inputs map to the chunk name 'a_b_c_0000'"):
        run_recipe(tmp_path, [Chunk("train", k, 1) for k in keys], produce)
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("damage", ['{"split": "train", "sha', '[1, 2]', '\xff\xfe'], ids=["cut", "shape", "bytes"])
def test_a_damaged_done_marker_redoes_its_chunk(tmp_path, damage):
    """A `.done/<chunk>.json` cut short, of another shape, or not text: the chunk is redone (its shards rewritten
    to the same samples), not a traceback."""
    chunks = [Chunk("train", "a", 4), Chunk("val", "c", 2)]
    first = run_recipe(tmp_path, chunks, produce, max_count=2)
    (tmp_path / ".done" / "a.json").write_bytes(damage.encode("latin-1"))
    again = run_recipe(tmp_path, chunks, produce, max_count=2)
    assert again.resumed_chunks == 1 and again.written == first.written
    assert check_shards([str(tmp_path)], progress=False).samples == sum(first.written.values())


def test_run_recipe_resumes_and_summarises(tmp_path):
    chunks = [Chunk("train", "a", 4), Chunk("train", "b", 3), Chunk("val", "c", 2)]
    s1 = run_recipe(tmp_path, chunks, produce, workers=2, max_count=2)
    assert s1.written == {"train": 5, "val": 1} and s1.skipped == {"odd frame": 3}
    index = json.loads((tmp_path / "index.json").read_text())["shards"]
    assert sum(index.values()) == 6
    # simulate a kill during chunk b: its marker and a shard are gone, a partial tmp lies around
    (tmp_path / ".done" / "b.json").unlink()
    (tmp_path / "train-b-000000.tar").unlink()
    (tmp_path / "train-b-000001.tar.tmp").write_bytes(b"partial")
    s2 = run_recipe(tmp_path, chunks, produce, workers=1, max_count=2)
    assert s2.resumed_chunks == 2 and s2.written == s1.written
    assert not list(tmp_path.glob("*.tmp"))
    report = check_shards([str(tmp_path)], progress=False)
    assert report.samples == 6 and report.errors == []
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["written"] == {"train": 5, "val": 1}


def test_expand_paths(tmp_path):
    for i in range(3):
        (tmp_path / f"x-{i:06d}.tar").write_bytes(b"")
    pattern = str(tmp_path / "x-{000000..000002}.tar")
    assert len(expand_paths([pattern])) == 3
    assert len(expand_paths([str(tmp_path)])) == 3
    assert len(expand_paths([str(tmp_path / "x-*.tar")])) == 3
    with pytest.raises(FileNotFoundError, match="x-000009.tar"):
        expand_paths([str(tmp_path / "x-000009.tar")])


@pytest.fixture
def damaged_shards(tmp_path):
    """good.tar (3 samples), truncated.tar, bad.tar with a corrupt image, a NaN pose, a missing key and
    heatmaps.npy of the wrong shape, dtype or with an infinity."""
    with ShardWriter(tmp_path, "good", max_count=10) as w:
        for i in range(3):
            w.write(make_sample(f"g{i}", i))
    good = tmp_path / "good-000000.tar"
    data = good.read_bytes()
    (tmp_path / "truncated.tar").write_bytes(data[: len(data) // 2 + 100])
    members = []
    for key, mutate in (("corrupt", lambda r: r.update(png=b"\xff\xd8 broken")),
                        ("nanpose", None), ("nokp", lambda r: r.pop("kp2d.npy")), ("fine", lambda r: None),
                        ("mapshape", lambda r: r.update({"heatmaps.npy": S.npy_bytes(np.zeros((15, 7), np.float16))})),
                        ("mapdtype", lambda r: r.update({"heatmaps.npy": S.npy_bytes(np.zeros((15, 7, 7)))})),
                        ("mapinf", lambda r: r.update({"heatmaps.npy": S.npy_bytes(np.full((15, 7, 7), np.inf,
                                                                                           np.float16))}))):
        s = make_sample(key)
        if mutate is None:
            raw = S.encode(s)
            p = s.pose3d.copy()
            p[3, 1] = np.nan
            raw["pose3d.npy"] = S.npy_bytes(p)
        else:
            raw = S.encode(s)
            mutate(raw)
        members.append(raw)
    with tarfile.open(tmp_path / "bad.tar", "w") as tar:
        import io

        for raw in members:
            for ext, blob in raw.items():
                if ext == "__key__":
                    continue
                info = tarfile.TarInfo(f"{raw['__key__']}.{ext}")
                info.size = len(blob)
                tar.addfile(info, io.BytesIO(blob))
    return tmp_path


def test_check_reports_each_damage(damaged_shards):
    report = check_shards([str(damaged_shards / n) for n in ("good-000000.tar", "truncated.tar", "bad.tar")],
                          progress=False)
    reasons = {(os.path.basename(e["shard"]), e["key"]): e["reason"] for e in report.errors}
    assert "png does not decode" in reasons[("bad.tar", "corrupt")]
    assert "pose3d.npy has non-finite" in reasons[("bad.tar", "nanpose")]
    assert "missing kp2d.npy" in reasons[("bad.tar", "nokp")]
    assert "heatmaps.npy must be float16 (15, h, h) with h >= 3, got float16 (15, 7)" in reasons[("bad.tar",
                                                                                                  "mapshape")]
    assert "got float64 (15, 7, 7)" in reasons[("bad.tar", "mapdtype")]
    assert "heatmaps.npy has non-finite" in reasons[("bad.tar", "mapinf")]
    assert any(shard == "truncated.tar" and "damaged tar" in r for (shard, _), r in reasons.items())
    assert report.by_source["unit"] == report.samples
    assert report.samples >= 3 + 1  # good shard + "fine" (+ any complete samples before the truncation)


def test_data_check_cli_json_and_exit_status(damaged_shards):
    ok = egopose("data", "check", str(damaged_shards / "good-000000.tar"), "--json", cwd=damaged_shards)
    assert ok.returncode == 0, ok.stderr
    out = json.loads(ok.stdout.strip().splitlines()[-1])
    assert out["samples"] == 3 and out["by_source"] == {"unit": 3} and out["errors"] == []
    bad = egopose("data", "check", str(damaged_shards / "bad.tar"), cwd=damaged_shards)
    assert bad.returncode == 1 and "BAD" in bad.stdout and "nanpose" in bad.stdout
    assert "bad.tar mapinf: heatmaps.npy has non-finite values" in bad.stdout
    missing = egopose("data", "check", str(damaged_shards / "nope.tar"), cwd=damaged_shards)
    assert missing.returncode == 2 and "nope.tar" in missing.stderr


@pytest.mark.parametrize("fmt", [tarfile.USTAR_FORMAT, tarfile.GNU_FORMAT, tarfile.PAX_FORMAT])
def test_tar_reader_matches_tarfile_for_every_header_format(tmp_path, fmt):
    """iter_raw_samples' own tar reader: long names (GNU 'L' / pax 'path' / ustar prefix), pax headers,
    directories and empty members, as tarfile reads them; a truncation anywhere is a damaged tar."""
    path = tmp_path / "x.tar"
    deep = "d" * 90 + "/" + "e" * 60  # > 100 chars: ustar prefix, GNU long name or pax path
    members = [(f"{deep}/k0.json", b"{}"), (f"{deep}/k0.kp2d.npy", bytes(range(256)) * 3),
               ("k1.json", b""), ("k1.jpg", b"\xff" * 512), ("k2." + "j" * 120 if fmt != tarfile.USTAR_FORMAT
                                                            else "k2.json", b"x" * 1000)]
    with tarfile.open(path, "w", format=fmt) as tar:
        tar.addfile(_dir_info("adir"))
        for name, data in members:
            info = tarfile.TarInfo(name)
            info.size = len(data)
            if fmt == tarfile.PAX_FORMAT:
                info.pax_headers = {"comment": "é ünïcode"}
            tar.addfile(info, io.BytesIO(data))
    expected = {}
    with tarfile.open(path, "r|") as tar:
        for m in tar:
            if m.isfile():
                key, _, ext = os.path.basename(m.name).partition(".")
                expected.setdefault(key, {"__key__": key, "__url__": str(path)})[ext] = tar.extractfile(m).read()
    got = list(iter_raw_samples(str(path)))
    assert got == list(expected.values()) and len(got) == 3
    data = path.read_bytes()
    last = -(-len(data.rstrip(b"\0")) // 512) * 512  # end of the last member's padded data
    for cut in (last, 512 * 3, 700):  # no end block, at a header boundary, inside a member
        (tmp_path / "cut.tar").write_bytes(data[:cut])
        with pytest.raises(S.SampleError, match="damaged tar"):
            list(iter_raw_samples(str(tmp_path / "cut.tar")))
    broken = bytearray(data)
    broken[10] ^= 0xFF  # first header's name: checksum no longer matches
    (tmp_path / "bad.tar").write_bytes(bytes(broken))
    with pytest.raises(S.SampleError, match="checksum"):
        list(iter_raw_samples(str(tmp_path / "bad.tar")))


def _one_member_tar(path, pax: dict | None = None, data: bytes = b"{}") -> bytes:
    info = tarfile.TarInfo("k0.json")
    info.size = len(data)
    with tarfile.open(path, "w", format=tarfile.PAX_FORMAT if pax else tarfile.GNU_FORMAT) as tar:
        if pax:
            info.pax_headers = pax
        tar.addfile(info, io.BytesIO(data))
    return path.read_bytes()


def test_a_bad_pax_record_is_a_damaged_shard_not_a_hang(tmp_path):
    """A pax record's length frames it: 0 (which looped forever before), past the header's data or off its
    newline is a damaged shard; a well-formed pax header reads."""
    path = tmp_path / "x.tar"
    data = _one_member_tar(path, pax={"comment": "abc"})
    assert [raw["json"] for raw in iter_raw_samples(str(path))] == [b"{}"]
    record = data.index(b" comment=abc\n")
    start = data.rindex(b"\0", 0, record) + 1  # the record's length digits start after the padding
    for length in (b"0", b"9", b"99"):  # 0: no progress; 9: off the newline; 99: past the data
        bad = bytearray(data)
        bad[start:record] = length.rjust(record - start, b"0")
        header = bytearray(bad[:512])  # re-checksum the pax header block so only the record is wrong
        header[148:156] = b" " * 8
        header[148:156] = f"{sum(header):06o}\0 ".encode()
        bad[:512] = header
        (tmp_path / "bad.tar").write_bytes(bytes(bad))
        with pytest.raises(S.SampleError, match="bad pax header record"):
            list(iter_raw_samples(str(tmp_path / "bad.tar")))


def test_data_after_the_end_of_archive_is_a_damaged_shard(tmp_path):
    """Two archives in one file (or one pipe: a shell glob inside pipe:) used to lose the second silently; trailing
    non-zero bytes are damage too; zero padding of any record size is fine."""
    one = _one_member_tar(tmp_path / "a.tar")
    (tmp_path / "padded.tar").write_bytes(one + bytes(10240 * 3))
    assert len(list(iter_raw_samples(str(tmp_path / "padded.tar")))) == 1
    for name, content in (("two.tar", one + one), ("junk.tar", one + b"garbage")):
        (tmp_path / name).write_bytes(content)
        with pytest.raises(S.SampleError, match="data after end of archive"):
            list(iter_raw_samples(str(tmp_path / name)))
        piped = f"pipe:cat {tmp_path / name}"
        with pytest.raises(S.SampleError, match="data after end of archive"):
            list(iter_raw_samples(piped))


def _dir_info(name: str) -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.type = tarfile.DIRTYPE
    return info


def test_check_flags_a_count_that_disagrees_with_index_json(tmp_path):
    chunks = [Chunk("train", "a", 3)]
    run_recipe(tmp_path, chunks, produce, max_count=10)
    index = json.loads((tmp_path / "index.json").read_text())
    name = next(iter(index["shards"]))
    index["shards"][name] += 1
    (tmp_path / "index.json").write_text(json.dumps(index))
    report = check_shards([str(tmp_path)], progress=False)
    assert report.samples == 2
    assert report.errors == [{"shard": str(tmp_path / name), "key": "<index>",
                              "reason": "index.json says 3 samples, found 2"}]


def test_sample_error_rebuilds_from_its_message():
    """One-argument SampleError(text): how pickle and PyTorch's worker re-raise rebuild it; a worker's
    re-raise keeps only the original message line, not the worker's traceback."""
    import pickle

    err = S.SampleError("/d/x-000001.tar", "k7", "json lacks ['split']")
    back = pickle.loads(pickle.dumps(err))
    assert (back.shard, back.key, back.reason, str(back)) == (err.shard, err.key, err.reason, str(err))
    worker_text = f"Caught SampleError in DataLoader worker process 1.\nOriginal Traceback ...\n" \
                  f"egopose_pl.data.sample.SampleError: {err}\n"
    again = S.SampleError(worker_text)
    assert (again.shard, again.key, again.reason) == (err.shard, err.key, err.reason) and str(again) == str(err)
    other = S.SampleError("some text without the pattern")
    assert (other.shard, other.key, other.reason) == ("?", "?", "some text without the pattern")
