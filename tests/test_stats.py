"""experiments/stats.py on hand-made numbers with known answers."""

import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
from experiments import stats  # noqa: E402


def test_iqm_matches_trim_mean_definition():
    # n = 8: drop floor(0.25 * 8) = 2 from each end -> mean(3, 4, 5, 6) = 4.5
    assert stats.iqm(np.arange(1, 9)) == pytest.approx(4.5)
    # n = 5: drop 1 from each end -> mean(2, 3, 5) = 10/3; the outlier 100 has no influence
    assert stats.iqm([100, 1, 5, 3, 2]) == pytest.approx(10 / 3)
    # pooled over a [runs, tasks] array like rliable's aggregate_iqm
    assert stats.iqm(np.arange(1, 9).reshape(4, 2)) == pytest.approx(4.5)


def test_iqm_fractional_weights():
    # n = 5, quantile cells of width 0.2; overlap with [0.25, 0.75]: 0, .15, .2, .15, 0
    # -> weights .75, 1, .75 on 2, 3, 5: (1.5 + 3 + 3.75) / 2.5 = 3.3
    assert stats.iqm([1, 2, 3, 5, 100], fractional=True) == pytest.approx(3.3)
    # n a multiple of 4: identical to the trimmed mean
    x = np.array([4.0, -1.0, 7.0, 2.0, 9.0, 0.5, 3.0, 8.0])
    assert stats.iqm(x, fractional=True) == pytest.approx(stats.iqm(x))


def test_iqm_not_reached_ranks_last():
    # NaN -> +inf: [10, 20, 30, inf] drops 10 and inf -> 25; two of four censored -> inf
    assert stats.iqm([10, np.nan, 30, 20]) == pytest.approx(25.0)
    assert stats.iqm([10, np.nan, np.nan, 20]) == np.inf


def test_bootstrap_two_point_mean():
    # runs {0, 1}, stat = mean: a replicate's mean is 0, .5, 1 w.p. 1/4, 1/2, 1/4, so the
    # 2.5 % and 97.5 % percentiles of 2000 replicates are 0 and 1.
    point, lo, hi = stats.stratified_bootstrap_ci([0.0, 1.0], np.mean, reps=2000, seed=0)
    assert (point, lo, hi) == (0.5, 0.0, 1.0)


def test_bootstrap_is_stratified_and_deterministic():
    # task 0 all 0, task 1 all 10: resampling within each task keeps 5 + 5 -> every IQM is 5.
    scores = np.stack([np.zeros(5), np.full(5, 10.0)], axis=1)  # [runs=5, tasks=2]
    assert stats.stratified_bootstrap_ci(scores, np.mean, reps=500) == (5.0, 5.0, 5.0)
    x = np.random.default_rng(1).normal(size=10)
    a = stats.stratified_bootstrap_ci(x, reps=300, seed=3)
    b = stats.stratified_bootstrap_ci(x, reps=300, seed=3)
    assert a == b
    point, lo, hi = a
    assert lo < point < hi
    assert lo >= x.min() and hi <= x.max()


def test_first_crossing():
    steps = np.array([0, 10, 20, 30])
    curve = np.array([0.0, 0.3, 0.6, 0.2])
    assert stats.first_crossing(steps, curve, 0.5) == 20  # first >=, later dips ignored
    assert stats.first_crossing(steps, curve, 0.0) == 0
    assert stats.first_crossing(steps, curve, 0.3) == 10  # reaching counts (>=)
    assert np.isnan(stats.first_crossing(steps, curve, 0.7))
    runs = np.array([[0.0, 0.3, 0.6, 0.9], [0.5, 0.5, 0.5, 0.5], [np.nan, 0.8, 0.0, 0.0]])
    np.testing.assert_array_equal(stats.first_crossing(steps, runs, 0.5), [20, 0, 10])


def test_held_crossing_needs_consecutive_points():
    # An oscillating curve touches 0.5 at 10, holds it two points from 30, three never.
    steps = np.array([0, 10, 20, 30, 40])
    curve = np.array([0.0, 0.6, 0.2, 0.6, 0.7])
    assert stats.first_crossing(steps, curve, 0.5, hold=1) == 10
    assert stats.first_crossing(steps, curve, 0.5, hold=2) == 30
    assert np.isnan(stats.first_crossing(steps, curve, 0.5, hold=3))  # 30, 40 only: no window
    assert np.isnan(stats.first_crossing(steps, curve, 0.0, hold=6))  # longer than the curve
    runs = np.array([[[0.6, 0.6, 0.0, 0.0, 0.0]], [[0.0, 0.6, np.nan, 0.6, 0.6]]])
    np.testing.assert_array_equal(stats.first_crossing(steps, runs, 0.5, hold=2), [[0], [30]])
    rows = stats.crossing_table(steps, curve[None], [0.5], reps=10, hold=2)
    assert rows[0]["iqm"] == 30 and rows[0]["reached"] == 1.0
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="hold must be an integer >= 1"):
            stats.first_crossing(steps, curve, 0.5, hold=bad)


def test_crossing_after_ignores_early_evaluations():
    # The curve touches 0.5 at 10 (the "warm-up" luck), dips, and comes back from 30 on.
    steps = np.array([0, 10, 20, 30, 40])
    curve = np.array([0.0, 0.6, 0.2, 0.6, 0.7])
    assert stats.first_crossing(steps, curve, 0.5, after=None) == 10
    assert stats.first_crossing(steps, curve, 0.5, after=9) == 10  # 10 > 9 still counts
    assert stats.first_crossing(steps, curve, 0.5, after=10) == 30  # <= after never counts
    assert stats.first_crossing(steps, curve, 0.65, after=10) == 40
    assert np.isnan(stats.first_crossing(steps, curve, 0.5, after=40))  # nothing after 40
    # with hold, a window may not start inside the ignored part: [0.6 @ 0, 0.6 @ 10] held
    # twice, but after=0 leaves only 30-40 as a two-point window
    held = np.array([0.6, 0.6, 0.0, 0.6, 0.6])
    assert stats.first_crossing(steps, held, 0.5, hold=2) == 0
    assert stats.first_crossing(steps, held, 0.5, hold=2, after=0) == 30
    rows = stats.crossing_table(steps, curve[None], [0.5], reps=10, after=10)
    assert rows[0]["iqm"] == 30 and rows[0]["reached"] == 1.0
    for bad in (-1, 1.5, True, "10"):
        with pytest.raises(ValueError, match="after must be None or an integer >= 0"):
            stats.first_crossing(steps, curve, 0.5, after=bad)


def test_normalized_score():
    assert stats.normalized_score(5.0, 0.0, 10.0) == pytest.approx(0.5)
    # negative returns (costs): random -100, oracle -20; -40 is 60/80 of the way
    assert stats.normalized_score(-40.0, -100.0, -20.0) == pytest.approx(0.75)
    with pytest.raises(ValueError):
        stats.normalized_score(1.0, 2.0, 2.0)


def test_aggregate_curves_and_crossing_table():
    # 4 runs identical up to a constant shift: IQM per point = mean of the middle two runs
    base = np.array([0.0, 0.5, 1.0])
    curves = base[None] + np.array([0.0, 0.1, 0.2, 0.3])[:, None]  # [4, 3]
    agg = stats.aggregate_curves(curves, reps=200, seed=0)
    np.testing.assert_allclose(agg["point"], base + 0.15)
    assert np.all(agg["lo"] <= agg["point"]) and np.all(agg["point"] <= agg["hi"])
    steps = np.array([0, 100, 200])
    table = stats.crossing_table(steps, curves, [0.5, 1.25], reps=200)
    # threshold .5: crossings [100, 100, 100, 100] -> 100; 1.25: [nan, nan, nan, 200] -> inf
    assert table[0]["iqm"] == 100 and table[0]["reached"] == 1.0
    assert table[1]["iqm"] == np.inf and table[1]["reached"] == 0.25
