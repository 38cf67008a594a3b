"""Statistics of the comparison study (issue 7): IQM, bootstrap CIs, first crossings.

numpy only, deterministic given ``seed``. Follows rliable (Agarwal et al., 2021, "Deep RL at
the Edge of the Statistical Precipice"):

- IQM is ``scipy.stats.trim_mean(x, 0.25)`` over all runs (and tasks) pooled: sort, drop
  ``floor(0.25 n)`` values from each end, average the rest. With ``fractional=True`` the values
  straddling the 25 % / 75 % quantiles are kept with fractional weights instead (the two agree
  when ``n`` is a multiple of 4).
- 95 % CIs are percentile intervals of a stratified bootstrap: each replicate resamples the runs
  of every task with replacement (tasks are the strata) and recomputes the statistic.

Shapes: ``scores`` is ``[runs]`` or ``[runs, tasks]``; curves are ``[runs, points]`` or
``[runs, tasks, points]``. "Not reached" first crossings are NaN; aggregating them ranks them
as +inf (worse than any finite step), so an IQM is finite only when few enough runs are
censored, and ``inf`` reads "not reached".
"""

from __future__ import annotations

from typing import Callable

import numpy as np

Stat = Callable[[np.ndarray], float]


def iqm(x, fractional: bool = False) -> float:
    """Interquartile mean of all values of ``x`` (flattened); NaN is ranked as +inf.

    Args:
      x: any shape; pooled over all axes like rliable's ``aggregate_iqm``.
      fractional: weight the boundary values by their overlap with the middle 50 %.

    Returns:
      The IQM (``inf`` if an infinite value carries weight).
    """
    v = np.sort(np.where(np.isnan(np.asarray(x, np.float64)), np.inf, x).ravel())
    n = v.size
    if n == 0:
        return float("nan")
    if not fractional:
        k = int(0.25 * n)  # scipy.stats.trim_mean: floor(proportiontocut * n) from each end
        return float(np.mean(v[k:n - k]))
    lo, hi = np.arange(n) / n, np.arange(1, n + 1) / n
    w = np.clip(np.minimum(hi, 0.75) - np.maximum(lo, 0.25), 0.0, None) * n
    keep = w > 0  # 0 * inf would be NaN
    return float(np.sum(w[keep] * v[keep]) / np.sum(w[keep]))


def stratified_bootstrap_ci(scores, stat: Stat = iqm, reps: int = 2000, size: float = 0.95,
                            seed: int = 0) -> tuple[float, float, float]:
    """Point estimate and percentile bootstrap CI of ``stat`` (rliable's method).

    Args:
      scores: ``[runs]`` or ``[runs, tasks]``; runs are resampled with replacement within each
        task (stratified over tasks).
      stat: statistic of a resampled ``[runs, tasks]`` array, e.g. ``iqm`` or ``np.mean``.
      reps: bootstrap replicates.
      size: coverage of the interval (0.95 -> 2.5 and 97.5 percentiles).
      seed: numpy Generator seed; same seed -> same interval.

    Returns:
      ``(point, lo, hi)``.
    """
    s = np.asarray(scores, np.float64)
    s = s[:, None] if s.ndim == 1 else s
    runs, tasks = s.shape
    point = stat(s)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, runs, size=(reps, runs, tasks))
    resampled = np.take_along_axis(s[None], idx, axis=1)  # [reps, runs, tasks]
    vals = np.array([stat(r) for r in resampled])
    vals = np.where(np.isnan(vals), np.inf, vals)
    q = 100.0 * (1.0 - size) / 2.0
    # method="lower"/"higher" keeps inf endpoints inf instead of nan (inf - inf interpolation).
    lo = np.percentile(vals, q, method="lower")
    hi = np.percentile(vals, 100.0 - q, method="higher")
    return float(point), float(lo), float(hi)


def first_crossing(steps, curve, threshold: float, hold: int = 1,
                   after: int | None = None) -> np.ndarray:
    """First env step at which a curve reaches ``threshold`` (``curve >= threshold``) and,
    with ``hold > 1``, stays there for ``hold`` consecutive evaluation points.

    ``hold = 1`` is the paper's Table 5 statistic (the first evaluation that touches the
    level; later dips are ignored). A curve that oscillates around a level touches it early
    and often, so ``hold = k`` asks for ``k`` evaluations in a row at or above it (a run
    whose last ``k - 1`` points are the only ones above has not held it: the window must lie
    inside the curve). A supplementary, stricter reading, not a replacement.

    Args:
      steps: ``[points]`` env steps of the evaluation points (increasing).
      curve: ``[..., points]`` values at those steps.
      threshold: level to reach.
      hold: consecutive evaluation points the level must be held (>= 1).
      after: when given, evaluations at env steps ``<= after`` never count (e.g. the
        warm-up, where no update has run and a score over the level is the untrained
        actor's luck); a held window must then lie wholly after it. Another supplementary
        reading; ``None`` (default) counts every evaluation.

    Returns:
      ``[...]`` float array of steps (the first point of the held window); NaN where the
      curve never reaches (or never holds) the threshold.
    """
    if isinstance(hold, bool) or not isinstance(hold, (int, np.integer)) or hold < 1:
        raise ValueError(f"hold must be an integer >= 1, got {hold!r}")
    if after is not None and (isinstance(after, bool) or not isinstance(after, (int, np.integer))
                              or after < 0):
        raise ValueError(f"after must be None or an integer >= 0, got {after!r}")
    steps = np.asarray(steps, np.float64)
    c = np.asarray(curve, np.float64)
    hit = c >= threshold  # NaN compares False: a NaN eval never counts as reached
    if after is not None:
        hit = np.logical_and(hit, steps > after)
    n = hit.shape[-1] - hold + 1  # windows [i, i + hold) inside the curve
    if n <= 0:
        return np.full(hit.shape[:-1], np.nan)
    held = np.logical_and.reduce([hit[..., i:i + n] for i in range(hold)])
    first = np.argmax(held, axis=-1)
    return np.where(held.any(axis=-1), steps[first], np.nan)


def normalized_score(ret, random_ret, oracle_ret):
    """``(ret - random) / (oracle - random)``: 0 = random policy, 1 = oracle (DESIGN.md note 9).

    Broadcasts; ``random_ret`` and ``oracle_ret`` may be per task.
    """
    ret, r, o = (np.asarray(a, np.float64) for a in (ret, random_ret, oracle_ret))
    if np.any(o == r):
        raise ValueError("oracle and random returns must differ to normalise")
    return (ret - r) / (o - r)


def aggregate_curves(curves, reps: int = 2000, size: float = 0.95, seed: int = 0,
                     stat: Stat = iqm) -> dict[str, np.ndarray]:
    """IQM (or ``stat``) and stratified-bootstrap CI at every evaluation point.

    Args:
      curves: ``[runs, points]`` or ``[runs, tasks, points]``.

    Returns:
      ``{"point": [points], "lo": [points], "hi": [points]}``.
    """
    c = np.asarray(curves, np.float64)
    c = c[:, None, :] if c.ndim == 2 else c
    res = [stratified_bootstrap_ci(c[..., j], stat, reps, size, seed) for j in range(c.shape[-1])]
    point, lo, hi = (np.array(a) for a in zip(*res, strict=True))
    return {"point": point, "lo": lo, "hi": hi}


def crossing_table(steps, curves, thresholds, reps: int = 2000, seed: int = 0,
                   hold: int = 1, after: int | None = None) -> list[dict[str, float]]:
    """Table 5 rows: IQM + CI over runs of the first-crossing step for each threshold.

    Args:
      steps: ``[points]``; curves: ``[runs, points]`` or ``[runs, strata, points]``
        (normalised scores).
      hold: consecutive evaluations the level must be held (``first_crossing``; 1 = the
        paper's first touch).
      after: evaluations at env steps ``<= after`` never count (``first_crossing``).

    Returns:
      One dict per threshold with ``threshold``, ``iqm``, ``lo``, ``hi`` (``inf`` = not reached)
      and ``reached`` (fraction of runs that reached it).
    """
    rows = []
    for th in thresholds:
        x = first_crossing(steps, curves, th, hold, after)
        point, lo, hi = stratified_bootstrap_ci(x, iqm, reps, seed=seed)
        rows.append({"threshold": float(th), "iqm": point, "lo": lo, "hi": hi,
                     "reached": float(np.mean(~np.isnan(x)))})
    return rows
