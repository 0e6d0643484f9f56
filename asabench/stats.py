"""Robust aggregate statistics for RL results (numpy only).

Reimplements the aggregate metrics recommended by

    R. Agarwal, M. Schwarzer, P. S. Castro, A. Courville, M. G. Bellemare,
    "Deep Reinforcement Learning at the Edge of the Statistical Precipice",
    NeurIPS 2021 (arXiv:2108.13264), reference code: google-research/rliable,

because ``rliable`` 1.2.0 does not install cleanly next to current ``arch``.

Conventions
-----------
* Score matrices have shape ``(runs, tasks)``; a run is one training seed.
  A 1-D array is treated as a single task, ``(runs,) -> (runs, 1)``.
* Missing data is ``NaN`` and is never turned into 0.  Every function that
  accepts arrays drops NaN entries (per task, where tasks exist) and returns
  ``NaN`` when nothing is left.  Details are in each docstring.
* Randomness comes only from ``numpy.random.default_rng(seed)``, so results are
  deterministic for a fixed ``seed``.
"""

from __future__ import annotations

import inspect
import math
from typing import Callable, Mapping

import numpy as np

__all__ = [
    "median_seed",
    "iqm",
    "stratified_bootstrap_ci",
    "probability_of_improvement",
    "poi_with_ci",
    "worst_case",
    "relative_change",
]

# Upper bound on the number of floats materialised at once by the bootstraps.
_CHUNK_ELEMS = 2_000_000


# --------------------------------------------------------------------------- #
# Point statistics
# --------------------------------------------------------------------------- #
def median_seed(returns_by_seed: Mapping[int, np.ndarray]) -> int:
    """Return the seed whose mean return is the median across seeds.

    The paper reports "mean ± std of 20 evaluation episodes of the
    median-performing seed"; this picks that seed.

    Each seed's returns are reduced with ``nanmean``; seeds whose returns are
    empty or all NaN are ignored.  Seeds are ordered by ``(mean, seed)`` and
    the element at index ``(k - 1) // 2`` is returned, i.e. the middle seed for
    an odd count ``k`` and the *lower*-middle seed for an even count (a real
    seed is always returned, never an average).  Ties in mean are broken by the
    smaller seed id, so the result is deterministic.

    Raises ``ValueError`` if no seed has any finite data.
    """
    means: list[tuple[float, int]] = []
    for seed, returns in returns_by_seed.items():
        arr = np.asarray(returns, dtype=float).ravel()
        arr = arr[~np.isnan(arr)]
        if arr.size == 0:
            continue
        means.append((float(arr.mean()), int(seed)))
    if not means:
        raise ValueError("median_seed: no seed has non-NaN returns")
    means.sort()
    return means[(len(means) - 1) // 2][1]


def iqm(x: np.ndarray, axis: int | None = None) -> float | np.ndarray:
    """Interquartile mean (IQM): the mean of the middle 50% of the values.

    Same definition as ``scipy.stats.trim_mean(x, 0.25)``: after sorting the
    ``n`` values, ``int(0.25 * n)`` are removed from each end and the rest is
    averaged (Agarwal et al. 2021, Sec. 4.1 "Robust and efficient aggregate
    metrics").

    NaN-aware: NaN entries are dropped before trimming, per slice when
    ``axis`` is given (so ``n`` is the number of non-NaN values of that slice).
    An empty (or all-NaN) input/slice gives NaN.

    ``axis=None`` flattens the input and returns a Python ``float``; otherwise
    the reduction is along ``axis`` and an ``ndarray`` is returned.
    """
    a = np.asarray(x, dtype=float)
    if axis is None:
        return float(_iqm_last(a.reshape(1, -1))[0])
    a = np.moveaxis(a, axis, -1)
    return _iqm_last(a)


def _iqm_last(a: np.ndarray) -> np.ndarray:
    """NaN-aware IQM along the last axis (vectorised over leading axes)."""
    s = np.sort(a, axis=-1)  # NaNs sort to the end
    length = s.shape[-1]
    n = np.sum(~np.isnan(s), axis=-1)
    k = n // 4  # == int(0.25 * n) for n >= 0
    idx = np.arange(length)
    keep = (idx >= k[..., None]) & (idx < (n - k)[..., None])
    total = np.sum(np.where(keep, s, 0.0), axis=-1)  # 0.0 only fills dropped slots
    count = n - 2 * k
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    return out


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """Probability of improvement ``P(X > Y)``, ties counted half.

    For one task with ``n`` runs of X and ``m`` runs of Y this is the
    Mann-Whitney U statistic divided by ``n * m``::

        P(X > Y) = 1/(n m) * sum_i sum_j [ 1{x_i > y_j} + 0.5 * 1{x_i == y_j} ]

    (Agarwal et al. 2021, Sec. 4.3 "Probability of improvement").

    Given 2-D ``(runs, tasks)`` arrays (the number of runs may differ between
    ``x`` and ``y``, the number of tasks must match) the per-task values are
    averaged over tasks.  1-D inputs are one task.  NaN runs are dropped per
    task; a task where ``x`` or ``y`` has no data is left out of the average;
    NaN is returned if no task has data on both sides.
    """
    xs, ys = _as_runs_tasks(x), _as_runs_tasks(y)
    _check_tasks(xs, ys)
    per_task = []
    for t in range(xs.shape[1]):
        xt = xs[:, t][~np.isnan(xs[:, t])]
        yt = ys[:, t][~np.isnan(ys[:, t])]
        if xt.size == 0 or yt.size == 0:
            continue
        ysort = np.sort(yt)
        below = np.searchsorted(ysort, xt, side="left")
        upto = np.searchsorted(ysort, xt, side="right")
        u = np.sum(below) + 0.5 * np.sum(upto - below)
        per_task.append(u / (xt.size * yt.size))
    if not per_task:
        return float("nan")
    return float(np.mean(per_task))


def worst_case(returns_by_attack: Mapping[str, float]) -> tuple[str, float]:
    """Return ``(attack, value)`` for the attack with the lowest value.

    NaN values (missing results) are ignored, never treated as 0.  Ties are
    broken by insertion order (the first attack with the minimum wins).
    Raises ``ValueError`` if the mapping is empty or every value is NaN.
    """
    best: tuple[str, float] | None = None
    for name, value in returns_by_attack.items():
        v = float(value)
        if math.isnan(v):
            continue
        if best is None or v < best[1]:
            best = (name, v)
    if best is None:
        raise ValueError("worst_case: no attack has a non-NaN value")
    return best


def relative_change(value: float, reference: float) -> float:
    """Percent change ``100 * (value - reference) / abs(reference)``.

    Returns NaN if ``reference`` is 0 or either argument is NaN.
    """
    v, r = float(value), float(reference)
    if math.isnan(v) or math.isnan(r) or r == 0.0:
        return float("nan")
    return 100.0 * (v - r) / abs(r)


# --------------------------------------------------------------------------- #
# Stratified bootstrap confidence intervals
# --------------------------------------------------------------------------- #
def stratified_bootstrap_ci(
    scores: np.ndarray,
    statistic: Callable[..., float] = iqm,
    reps: int = 2000,
    alpha: float = 0.05,
    seed: int = 0,
) -> tuple[float, float, float]:
    """Point estimate and percentile stratified-bootstrap CI of ``statistic``.

    ``scores`` has shape ``(runs, tasks)`` (runs = seeds); a 1-D array is a
    single task.  Each bootstrap replicate resamples, *independently within
    each task* (stratified by task), as many runs with replacement as that
    task has, and evaluates ``statistic`` on all resampled scores flattened
    together (Agarwal et al. 2021, Sec. 4.1 / App. A.4; rliable's
    ``StratifiedBootstrap``).  The interval is the ``alpha/2`` and
    ``1 - alpha/2`` percentiles of the ``reps`` replicates.

    Returns ``(point, lo, hi)`` where ``point = statistic(observed scores)``.

    ``statistic`` receives a 1-D array of the flattened scores.  If it accepts
    an ``axis`` keyword (``iqm``, ``np.mean``, ``np.median`` ...) it is called
    vectorised as ``statistic(batch, axis=1)`` on a ``(chunk_of_reps, N)``
    batch; otherwise it is called once per replicate.

    NaN scores are dropped per task before resampling (each task resamples
    among its non-NaN runs only); a task with no data contributes nothing.
    ``(nan, nan, nan)`` is returned if there is no data at all.
    """
    s = _as_runs_tasks(scores)
    columns = [s[:, t][~np.isnan(s[:, t])] for t in range(s.shape[1])]
    columns = [c for c in columns if c.size > 0]
    if not columns:
        nan = float("nan")
        return nan, nan, nan

    observed = np.concatenate(columns)
    point = float(statistic(observed))

    rng = np.random.default_rng(seed)
    total = observed.size
    vectorised = _accepts_axis(statistic)
    chunk = max(1, _CHUNK_ELEMS // total)
    boots = np.empty(reps, dtype=float)
    for start in range(0, reps, chunk):
        r = min(chunk, reps - start)
        # One block per task; draws are independent within each task.
        batch = np.concatenate(
            [c[rng.integers(0, c.size, size=(r, c.size))] for c in columns], axis=1
        )
        if vectorised:
            boots[start : start + r] = np.asarray(statistic(batch, axis=1), dtype=float)
        else:
            boots[start : start + r] = [float(statistic(row)) for row in batch]
    lo, hi = _percentile_interval(boots, alpha)
    return point, lo, hi


def poi_with_ci(
    x: np.ndarray,
    y: np.ndarray,
    reps: int = 2000,
    alpha: float = 0.05,
    seed: int = 0,
) -> tuple[float, float, float]:
    """Probability of improvement ``P(X > Y)`` with a stratified bootstrap CI.

    The point estimate is ``probability_of_improvement(x, y)``.  Each
    replicate resamples, independently within each task, the runs of ``x``
    and (independently) the runs of ``y`` with replacement, and recomputes the
    task-averaged probability of improvement (rliable's
    ``get_interval_estimates`` with ``probability_of_improvement``).  The
    interval is the ``alpha/2`` / ``1 - alpha/2`` percentiles.

    NaN handling is as in :func:`probability_of_improvement` (NaN runs dropped
    per task, tasks with no data on either side left out); ``(nan, nan, nan)``
    if no task has data on both sides.

    Implementation: for each task the pairwise score matrix
    ``C[i, j] = 1{x_i > y_j} + 0.5 * 1{x_i == y_j}`` is computed once; a
    replicate with resample counts ``a`` (of x runs) and ``b`` (of y runs)
    has ``P = a @ C @ b / (n m)``, so the bootstrap is fully vectorised.
    """
    xs, ys = _as_runs_tasks(x), _as_runs_tasks(y)
    _check_tasks(xs, ys)
    point = probability_of_improvement(xs, ys)
    if math.isnan(point):
        nan = float("nan")
        return nan, nan, nan

    rng = np.random.default_rng(seed)
    acc = np.zeros(reps, dtype=float)
    n_tasks = 0
    for t in range(xs.shape[1]):
        xt = xs[:, t][~np.isnan(xs[:, t])]
        yt = ys[:, t][~np.isnan(ys[:, t])]
        if xt.size == 0 or yt.size == 0:
            continue
        n, m = xt.size, yt.size
        c = (xt[:, None] > yt[None, :]) + 0.5 * (xt[:, None] == yt[None, :])
        chunk = max(1, _CHUNK_ELEMS // (n + m))
        for start in range(0, reps, chunk):
            r = min(chunk, reps - start)
            a = _resample_counts(rng, n, r)
            b = _resample_counts(rng, m, r)
            acc[start : start + r] += np.einsum("ri,ij,rj->r", a, c, b) / (n * m)
        n_tasks += 1
    boots = acc / n_tasks
    lo, hi = _percentile_interval(boots, alpha)
    return point, lo, hi


# --------------------------------------------------------------------------- #
# Helpers
# --------------------------------------------------------------------------- #
def _as_runs_tasks(a: np.ndarray) -> np.ndarray:
    arr = np.asarray(a, dtype=float)
    if arr.ndim == 1:
        return arr[:, None]
    if arr.ndim != 2:
        raise ValueError(f"expected a (runs,) or (runs, tasks) array, got shape {arr.shape}")
    return arr


def _check_tasks(xs: np.ndarray, ys: np.ndarray) -> None:
    if xs.shape[1] != ys.shape[1]:
        raise ValueError(
            f"x and y must have the same number of tasks, got {xs.shape[1]} and {ys.shape[1]}"
        )


def _resample_counts(rng: np.random.Generator, n: int, reps: int) -> np.ndarray:
    """Counts of each of ``n`` items in ``reps`` draws of size n with replacement."""
    idx = rng.integers(0, n, size=(reps, n))
    rows = np.repeat(np.arange(reps), n)
    counts = np.zeros((reps, n), dtype=float)
    np.add.at(counts, (rows, idx.ravel()), 1.0)
    return counts


def _percentile_interval(boots: np.ndarray, alpha: float) -> tuple[float, float]:
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    finite = boots[~np.isnan(boots)]
    if finite.size == 0:
        return float("nan"), float("nan")
    lo, hi = np.percentile(finite, [100.0 * alpha / 2.0, 100.0 * (1.0 - alpha / 2.0)])
    return float(lo), float(hi)


def _accepts_axis(fn: Callable) -> bool:
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False
    if "axis" in params:
        return params["axis"].kind in (
            inspect.Parameter.POSITIONAL_OR_KEYWORD,
            inspect.Parameter.KEYWORD_ONLY,
        )
    return False
