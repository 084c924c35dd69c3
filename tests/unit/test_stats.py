"""experiments/stats.py: mean +- std, paired per-seed differences and their verdict, the bar figure."""

import cv2
import pytest

from egopose_pl.experiments.stats import bar_figure, fmt_mean_std, mean_std, paired, t_interval


def test_mean_std_is_the_sample_std():
    assert mean_std([1.0, 2.0, 3.0]) == pytest.approx((2.0, 1.0))
    assert mean_std([5.0]) == (5.0, 0.0)
    assert fmt_mean_std([1.0, 2.0, 3.0]) == "2.0 +- 1.0"
    with pytest.raises(ValueError, match="no values"):
        mean_std([])


def test_paired_verdicts():
    arms = {"a": {0: 10.0, 1: 12.0, 2: 11.0}, "b": {0: 13.0, 1: 14.0, 2: 15.0},
            "mixed": {0: 9.0, 1: 14.0, 2: 11.5}, "one seed": {0: 1.0}}
    lower = paired("a", "b", arms)
    assert lower.differences == {0: -3.0, 1: -2.0, 2: -4.0} and lower.mean == pytest.approx(-3.0)
    assert lower.verdict == "lower" and lower.line().startswith("MPJPE: a lower than b: -3.0 +- 1.0 mm")
    assert lower.p == pytest.approx(0.0351, abs=1e-4) and "t-test p = 0.035" in lower.line()
    assert paired("b", "a", arms).verdict == "higher"
    # signs disagree across seeds: inside the spread
    assert paired("a", "mixed", arms).verdict == "no difference"
    # one shared seed cannot show a difference
    assert paired("one seed", "a", arms).verdict == "no difference"
    # same sign but the mean within one std
    arms["close"] = {0: 10.1, 1: 12.1, 2: 16.0}
    assert paired("a", "close", arms).verdict == "no difference"
    assert paired("a", "b", arms).as_dict()["differences"] == {"0": -3.0, "1": -2.0, "2": -4.0}
    # the sign rule holds (every seed, |mean| > std) but the t-test does not (t = 2.6, p = 0.12): no claim
    arms["sign only"] = {0: 12.0, 1: 12.5, 2: 15.0}
    assert paired("a", "sign only", arms).verdict == "no difference"
    pck = paired("b", "a", {"a": {0: 0.5, 1: 0.6, 2: 0.7}, "b": {0: 0.55, 1: 0.66, 2: 0.75}}, metric="PCK", unit="",
                 digits=3)
    assert pck.verdict == "higher" and pck.line().startswith("PCK: b higher than a: +0.053 +- 0.006 (per seed")
    with pytest.raises(ValueError, match="share no seed"):
        paired("a", "b", {"a": {0: 1.0}, "b": {1: 2.0}})


def test_t_interval_matches_the_t_distribution():
    p, low, high = t_interval([-3.0, -2.0, -4.0])  # mean -3, sem 1 / sqrt(3), t(2) 97.5 % = 4.303
    assert p == pytest.approx(0.0351, abs=1e-4)
    assert (low, high) == pytest.approx((-3.0 - 4.303 / 3 ** 0.5, -3.0 + 4.303 / 3 ** 0.5), abs=1e-3)
    assert t_interval([1.0])[0] == 1.0 and t_interval([2.0, 2.0]) == (0.0, 2.0, 2.0)


def test_bar_figure_writes_a_png(tmp_path):
    path = bar_figure(tmp_path / "fig" / "arms.png", {"a": {0: 10.0, 1: 12.0}, "b": {0: 13.0, 1: 14.0}}, "title")
    image = cv2.imread(str(path))
    assert image is not None and image.shape[0] > 50 and image.shape[1] > 200
