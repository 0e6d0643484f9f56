"""Tests for asabench.stats against independent references (hand examples, scipy, brute force)."""

import math

import numpy as np
import pytest

from asabench.stats import (
    iqm,
    median_seed,
    poi_with_ci,
    probability_of_improvement,
    relative_change,
    stratified_bootstrap_ci,
    worst_case,
)

try:
    import scipy.stats as sps
except ImportError:  # pragma: no cover - depends on the environment
    sps = None


# --------------------------------------------------------------------------- iqm
def test_iqm_hand_example():
    # n=8 -> trim int(2.0)=2 from each end -> mean(3, 4, 5, 6) = 4.5
    assert iqm(np.arange(1, 9)) == pytest.approx(4.5)
    # order must not matter
    assert iqm(np.array([8, 1, 7, 2, 6, 3, 5, 4])) == pytest.approx(4.5)
    # n=7 -> trim int(1.75)=1 from each end -> mean(2..6) = 4
    assert iqm(np.arange(1, 8)) == pytest.approx(4.0)
    # n=3 -> trim 0 -> plain mean; an outlier shows the difference to the median
    assert iqm([1.0, 2.0, 100.0]) == pytest.approx(103.0 / 3.0)
    # IQM ignores a huge outlier once n >= 4
    assert iqm([1.0, 2.0, 3.0, 1e9]) == pytest.approx(2.5)
    assert isinstance(iqm(np.arange(8)), float)


@pytest.mark.skipif(sps is None, reason="scipy not installed")
@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 9, 10, 37, 100, 1001])
def test_iqm_matches_scipy_trim_mean(n):
    rng = np.random.default_rng(n)
    x = rng.standard_cauchy(n)
    assert iqm(x) == pytest.approx(sps.trim_mean(x, 0.25), rel=1e-12, abs=1e-12)


@pytest.mark.skipif(sps is None, reason="scipy not installed")
def test_iqm_axis_matches_scipy():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(7, 13, 5))
    for axis in (0, 1, 2, -1):
        np.testing.assert_allclose(iqm(x, axis=axis), sps.trim_mean(x, 0.25, axis=axis), rtol=1e-12)


def test_iqm_nan_aware():
    x = np.array([np.nan, 1, 2, 3, 4, 5, 6, 7, 8, np.nan])
    assert iqm(x) == pytest.approx(4.5)  # NaNs dropped, not counted as 0
    assert math.isnan(iqm(np.array([np.nan, np.nan])))
    assert math.isnan(iqm(np.array([])))
    m = np.array([[1.0, 2.0, 3.0, 4.0], [np.nan, np.nan, np.nan, np.nan], [5.0, np.nan, 7.0, np.nan]])
    out = iqm(m, axis=1)
    assert out[0] == pytest.approx(2.5)
    assert math.isnan(out[1])
    assert out[2] == pytest.approx(6.0)


# --------------------------------------------------------------------------- bootstrap
def test_bootstrap_point_and_ordering():
    rng = np.random.default_rng(0)
    scores = rng.normal(loc=10.0, scale=3.0, size=(10, 5))
    point, lo, hi = stratified_bootstrap_ci(scores, reps=1000, seed=3)
    assert point == pytest.approx(iqm(scores.ravel()))
    assert lo <= point <= hi
    assert lo < hi


def test_bootstrap_interval_matches_a_brute_force_stratified_resampler():
    """Endpoints against an independent loop: per task, resample its runs with replacement, pool
    them, take scipy's 25% trimmed mean (the IQM); percentiles of 4000 replicates each."""
    from scipy.stats import trim_mean

    rng = np.random.default_rng(4)
    scores = np.concatenate([rng.normal(10, 3, size=(8, 1)), rng.exponential(5, size=(8, 1)),
                             rng.normal(-2, 1, size=(8, 1))], axis=1)
    _, lo, hi = stratified_bootstrap_ci(scores, reps=4000, seed=11)
    ref_rng = np.random.default_rng(99)
    reps = [trim_mean(np.concatenate([col[ref_rng.integers(0, len(col), len(col))] for col in scores.T]), 0.25)
            for _ in range(4000)]
    ref_lo, ref_hi = np.percentile(reps, [2.5, 97.5])
    # Monte Carlo error of a 2.5% percentile of 4000 draws is ~0.05 here; the interval is ~2.5 wide
    assert lo == pytest.approx(ref_lo, abs=0.15) and hi == pytest.approx(ref_hi, abs=0.15)
    # pooling all runs without strata gives a visibly different (wider) interval
    pooled = [trim_mean(scores.ravel()[ref_rng.integers(0, scores.size, scores.size)], 0.25) for _ in range(4000)]
    assert np.ptp(np.percentile(pooled, [2.5, 97.5])) > (ref_hi - ref_lo) + 0.3


def test_bootstrap_1d_equals_single_task():
    rng = np.random.default_rng(1)
    x = rng.normal(size=20)
    assert stratified_bootstrap_ci(x, seed=5) == stratified_bootstrap_ci(x[:, None], seed=5)


def test_bootstrap_deterministic_for_fixed_seed():
    rng = np.random.default_rng(2)
    scores = rng.normal(size=(8, 3))
    a = stratified_bootstrap_ci(scores, reps=500, seed=11)
    b = stratified_bootstrap_ci(scores, reps=500, seed=11)
    c = stratified_bootstrap_ci(scores, reps=500, seed=12)
    assert a == b
    assert a[1:] != c[1:]


def test_bootstrap_ci_shrinks_with_n():
    rng = np.random.default_rng(3)
    widths = []
    for n in (10, 100, 1000):
        x = rng.normal(size=(n, 2))
        _, lo, hi = stratified_bootstrap_ci(x, reps=1000, seed=0)
        widths.append(hi - lo)
    assert widths[0] > widths[1] > widths[2]
    # roughly 1/sqrt(n): 100x more data -> ~10x narrower
    assert widths[0] / widths[2] > 5


def test_bootstrap_is_stratified_by_task():
    runs = 6
    rng = np.random.default_rng(4)
    task_small = rng.uniform(0.0, 1.0, size=runs)
    task_big = rng.uniform(1000.0, 1001.0, size=runs)
    scores = np.stack([task_small, task_big], axis=1)

    # Each replicate must hold exactly `runs` scores of each task. Unstratified
    # resampling of the 12 pooled scores would make this count vary.
    def n_big(s, axis=None):
        return np.sum(np.asarray(s) > 500.0, axis=axis)

    point, lo, hi = stratified_bootstrap_ci(scores, statistic=n_big, reps=500, seed=0)
    assert point == lo == hi == runs

    # Same check through the non-vectorised (no axis keyword) code path, recording shapes.
    seen = []

    def record(s):
        s = np.asarray(s)
        seen.append((s.shape, int(np.sum(s > 500.0))))
        return float(np.mean(s))

    point, lo, hi = stratified_bootstrap_ci(scores, statistic=record, reps=200, seed=0)
    assert len(seen) == 201  # point + 200 replicates
    assert all(shape == (2 * runs,) and k == runs for shape, k in seen)
    # mean of every replicate is bounded by the per-task extremes averaged
    lo_bound = (task_small.min() + task_big.min()) / 2
    hi_bound = (task_small.max() + task_big.max()) / 2
    assert lo_bound <= lo <= point <= hi <= hi_bound


def test_bootstrap_nan_dropped_not_zero():
    x = np.array([[1.0, 100.0], [2.0, 101.0], [np.nan, 102.0], [3.0, np.nan]])
    point, lo, hi = stratified_bootstrap_ci(x, statistic=np.mean, reps=300, seed=0)
    assert point == pytest.approx(np.mean([1, 2, 3, 100, 101, 102]))
    assert lo >= np.mean([1, 1, 1, 100, 100, 100]) - 1e-9  # a zero would pull below this
    assert all(math.isnan(v) for v in stratified_bootstrap_ci(np.full((3, 2), np.nan)))


# --------------------------------------------------------------------------- probability of improvement
def _poi_brute(x, y):
    total = 0.0
    for xi in x:
        for yj in y:
            total += 1.0 if xi > yj else (0.5 if xi == yj else 0.0)
    return total / (len(x) * len(y))


def test_poi_extremes():
    x = np.array([5.0, 6.0, 7.0])
    y = np.array([1.0, 2.0])
    assert probability_of_improvement(x, y) == 1.0
    assert probability_of_improvement(y, x) == 0.0
    assert probability_of_improvement(x, x) == 0.5
    z = np.array([3.0, 3.0, 3.0])
    assert probability_of_improvement(z, z) == 0.5


def test_poi_hand_example():
    # pairs (x, y): (1,2)=0 (1,4)=0 (3,2)=1 (3,4)=0 (4,2)=1 (4,4)=0.5 -> 2.5/6
    assert probability_of_improvement([1.0, 3.0, 4.0], [2.0, 4.0]) == pytest.approx(2.5 / 6.0)


def test_poi_against_brute_force_and_task_average():
    rng = np.random.default_rng(5)
    # integers so that ties occur
    x = rng.integers(0, 6, size=(9, 4)).astype(float)
    y = rng.integers(0, 6, size=(7, 4)).astype(float)
    per_task = [_poi_brute(x[:, t], y[:, t]) for t in range(4)]
    assert probability_of_improvement(x, y) == pytest.approx(np.mean(per_task), abs=1e-12)
    for t in range(4):
        assert probability_of_improvement(x[:, t], y[:, t]) == pytest.approx(per_task[t], abs=1e-12)
    xc, yc = rng.normal(size=50), rng.normal(0.3, size=40)
    assert probability_of_improvement(xc, yc) == pytest.approx(_poi_brute(xc, yc), abs=1e-12)
    # P(X>Y) + P(Y>X) = 1 with ties split
    assert probability_of_improvement(x, y) + probability_of_improvement(y, x) == pytest.approx(1.0)


@pytest.mark.skipif(sps is None, reason="scipy not installed")
def test_poi_matches_mann_whitney():
    rng = np.random.default_rng(6)
    x = rng.integers(0, 10, size=30).astype(float)
    y = rng.integers(0, 10, size=25).astype(float)
    u = sps.mannwhitneyu(x, y, alternative="two-sided").statistic
    assert probability_of_improvement(x, y) == pytest.approx(u / (30 * 25))


def test_poi_nan_handling():
    x = np.array([[5.0, np.nan], [6.0, np.nan]])
    y = np.array([[1.0, 1.0], [np.nan, 2.0]])
    # task 1 has no x data -> excluded; task 0: x={5,6} vs y={1} -> 1.0
    assert probability_of_improvement(x, y) == 1.0
    assert math.isnan(probability_of_improvement([np.nan], [1.0]))
    with pytest.raises(ValueError):
        probability_of_improvement(np.zeros((3, 2)), np.zeros((3, 3)))


def test_poi_with_ci():
    rng = np.random.default_rng(7)
    x = rng.normal(0.5, 1.0, size=(10, 3))
    y = rng.normal(0.0, 1.0, size=(8, 3))
    point, lo, hi = poi_with_ci(x, y, reps=1000, seed=0)
    assert point == pytest.approx(probability_of_improvement(x, y))
    assert 0.0 <= lo <= point <= hi <= 1.0
    assert lo < hi
    assert poi_with_ci(x, y, reps=1000, seed=0) == (point, lo, hi)
    # complete separation: every resample still gives 1.0
    assert poi_with_ci(x + 100.0, y, reps=200) == (1.0, 1.0, 1.0)


def test_poi_with_ci_bootstrap_distribution_matches_brute_force():
    # The count-matrix shortcut must agree with explicit index resampling in distribution.
    rng = np.random.default_rng(8)
    x = rng.normal(0.2, 1.0, size=6)
    y = rng.normal(0.0, 1.0, size=5)
    reps = 4000
    _, lo, hi = poi_with_ci(x, y, reps=reps, seed=1)
    r2 = np.random.default_rng(2)
    brute = [_poi_brute(x[r2.integers(0, 6, 6)], y[r2.integers(0, 5, 5)]) for _ in range(reps)]
    blo, bhi = np.percentile(brute, [2.5, 97.5])
    assert abs(lo - blo) < 0.06 and abs(hi - bhi) < 0.06


# --------------------------------------------------------------------------- median seed / worst case / relative change
def test_median_seed_odd():
    returns = {0: np.array([1.0, 1.0]), 1: np.array([10.0, 12.0]), 2: np.array([5.0, 5.0])}
    assert median_seed(returns) == 2


def test_median_seed_even_picks_lower_middle():
    returns = {7: np.array([4.0]), 3: np.array([1.0]), 9: np.array([3.0]), 5: np.array([2.0])}
    # sorted means: 1 (seed 3), 2 (seed 5), 3 (seed 9), 4 (seed 7) -> lower-middle = seed 5
    assert median_seed(returns) == 5
    assert median_seed({1: np.array([2.0]), 0: np.array([3.0])}) == 1


def test_median_seed_ties_and_nan():
    # equal means: tie broken by smaller seed id
    assert median_seed({4: np.array([1.0]), 2: np.array([1.0]), 8: np.array([1.0])}) == 4
    # NaN episodes ignored within a seed; all-NaN seed ignored entirely
    returns = {0: np.array([np.nan, 2.0]), 1: np.array([np.nan]), 2: np.array([3.0]), 3: np.array([1.0])}
    assert median_seed(returns) == 0
    with pytest.raises(ValueError):
        median_seed({0: np.array([np.nan])})


def test_worst_case():
    assert worst_case({"none": 100.0, "fgsm": 40.0, "pgd": 12.5, "rand": 80.0}) == ("pgd", 12.5)
    assert worst_case({"a": 3.0, "b": np.nan, "c": -1.0}) == ("c", -1.0)
    assert worst_case({"a": 2.0, "b": 2.0}) == ("a", 2.0)
    with pytest.raises(ValueError):
        worst_case({})
    with pytest.raises(ValueError):
        worst_case({"a": float("nan")})


def test_relative_change():
    assert relative_change(150.0, 100.0) == pytest.approx(50.0)
    assert relative_change(50.0, 100.0) == pytest.approx(-50.0)
    # negative reference: uses abs(reference) so "higher is better" keeps its sign
    assert relative_change(-50.0, -100.0) == pytest.approx(50.0)
    assert math.isnan(relative_change(1.0, 0.0))
    assert math.isnan(relative_change(np.nan, 1.0))
    assert math.isnan(relative_change(1.0, np.nan))
