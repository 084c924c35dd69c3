"""The restricted unpickler admits numpy arrays and plain containers only."""

from __future__ import annotations

import collections
import os
import pickle

import numpy as np
import pytest

from egopose_pl import safe_pickle


class Point:
    def __init__(self, x):
        self.x = x


class RunsCode:
    def __reduce__(self):
        return (os.system, ("echo should-never-run",))


@pytest.mark.parametrize("protocol", range(0, pickle.HIGHEST_PROTOCOL + 1))
def test_numpy_and_containers_round_trip(protocol, tmp_path):
    data = {
        ("S1", 1): (np.eye(3), np.arange(3, dtype=np.float32)[:, None], "54138969"),
        "nested": {"list": [1, 2.5, None, True, b"raw"], "set": {1, 2}, "scalar": np.float64(2.5),
                   "ints": np.arange(6, dtype=np.int16).reshape(2, 3), "bools": np.array([True, False])},
        "ordered": collections.OrderedDict(a=1),
        "complex": 1 + 2j,
    }
    path = tmp_path / "cams.pkl"
    path.write_bytes(pickle.dumps(data, protocol=protocol))
    back = safe_pickle.load(path)
    assert back.keys() == data.keys()
    R, T, name = back[("S1", 1)]
    np.testing.assert_array_equal(R, np.eye(3))
    assert T.dtype == np.float32 and T.shape == (3, 1) and name == "54138969"
    assert back["nested"]["list"] == [1, 2.5, None, True, b"raw"] and back["nested"]["set"] == {1, 2}
    assert back["nested"]["scalar"] == 2.5 and back["nested"]["ints"].dtype == np.int16
    np.testing.assert_array_equal(back["nested"]["bools"], [True, False])
    assert back["ordered"] == {"a": 1} and back["complex"] == 1 + 2j


@pytest.mark.parametrize("payload, name", [(RunsCode(), "system"), (Point(1), "Point"),
                                           (np.array([Point(1)], dtype=object), "object"),
                                           (pickle.loads, "loads")])
def test_everything_else_is_refused(payload, name, tmp_path, capfd):
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"camera": payload}))
    with pytest.raises(pickle.UnpicklingError, match=rf"evil\.pkl: refusing to unpickle .*{name}"):
        safe_pickle.load(path)
    assert "should-never-run" not in capfd.readouterr().out


def test_garbage_names_the_file(tmp_path):
    path = tmp_path / "broken.pkl"
    path.write_bytes(pickle.dumps({"a": np.ones(3)})[:-7])
    with pytest.raises(pickle.UnpicklingError, match="broken.pkl"):
        safe_pickle.load(path)
    with pytest.raises(pickle.UnpicklingError, match="<bytes>"):
        safe_pickle.loads(pickle.dumps(Point(2)))
