"""Statistics over seeds: percentile-bootstrap intervals, the interquartile mean, the
probability of improvement, and the Student-t interval as a named alternative.

Pure numpy, no I/O. Seeds are the unit of replication: a bootstrap resample draws seeds with
replacement. With strata (the models of one algorithm, Table 4.3) each stratum's seeds are
resampled on their own, to the stratum's own size (a stratified bootstrap, as `rliable`'s
``StratifiedBootstrap``), and the statistic is taken over the pooled resample.

Definitions (Agarwal et al., "Deep RL at the Edge of the Statistical Precipice", 2021, and
their `rliable` library, whose conventions these follow):

- interquartile mean (IQM): the mean of the middle half of the pooled values, sorted, after
  cutting ``floor(n / 4)`` from each end (``scipy.stats.trim_mean(x, 0.25)``); with fewer than
  four values nothing is cut and it is the mean.
- percentile interval: the ``(1 - c) / 2`` and ``(1 + c) / 2`` quantiles (numpy's default,
  linear interpolation) of the statistic over the resamples. A percentile interval of a mean
  or IQM never leaves the range of the data, so a quantity that cannot be negative (falls,
  seconds) never gets a negative bound; the declared range (`bounds`) is enforced as well.
- probability of improvement P(X < Y) (lower is better, e.g. falls): per stratum the
  Mann-Whitney statistic ``U / (n_x * n_y)`` with ``U`` the number of pairs (x, y) with
  ``x < y``, ties counted half; the mean of that over the strata. Its interval resamples X's
  and Y's seeds independently within each stratum. ``P(Y < X) = 1 - P(X < Y)``.

Resamples are drawn as counts (how often each unit is drawn), from a generator seeded by
``(seed, key, n)`` (`shared_counts`, cached): the same data give the same intervals, bit for
bit, whatever order the rows came in and whatever other groups are present. The counts of a
resample are exchangeable across its units, so every stratum of ``n`` units under one key
shares one ``resamples x n`` matrix, its j-th column given to the stratum's j-th smallest value;
the statistics of all groups of one size are then two matrix products (`bootstrap_many`).
Strata and the two sides of a probability of improvement get counts of their own keys, so they
are resampled independently of each other.
"""

from __future__ import annotations

import hashlib
import math
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import TypeVar, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

_T = TypeVar("_T")

RESAMPLES = 10_000
"""Bootstrap resamples per interval (the report's default)."""
CONFIDENCE = 0.95
"""Interval level (the report's default)."""
SEED = 0
"""Seed of the bootstrap generators (with each group's key)."""
FEW_SEEDS = 5
"""Fewer seeds than this behind an interval: the report warns that it is rough."""

BOOTSTRAP = "bootstrap"
"""Stratified percentile bootstrap (mean and IQM): the default."""
STUDENT_T = "student-t"
"""``mean ± t_{(1+c)/2, n-1} * std / sqrt(n)`` over seeds, clipped to the range: the mean only."""
METHODS: tuple[str, ...] = (BOOTSTRAP, STUDENT_T)

NONNEGATIVE: tuple[float, float] = (0.0, math.inf)
"""The range of a count or a duration."""
UNBOUNDED: tuple[float, float] = (-math.inf, math.inf)
PROBABILITY: tuple[float, float] = (0.0, 1.0)


@dataclass(frozen=True)
class Estimate:
    """A point estimate and its interval; ``low``/``high`` are None when there is none."""

    value: float | None
    low: float | None = None
    high: float | None = None

    @property
    def has_interval(self) -> bool:
        return self.low is not None and self.high is not None


def check_method(method: str) -> str:
    if method not in METHODS:
        raise ValueError(f"interval method must be one of {', '.join(METHODS)}, got {method!r}")
    return method


def check_confidence(confidence: float) -> float:
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    return confidence


def check_resamples(resamples: int) -> int:
    if isinstance(resamples, bool) or not isinstance(resamples, int) or resamples < 1:
        raise ValueError(f"resamples must be a positive integer, got {resamples!r}")
    return resamples


# --- generators and resamples ----------------------------------------------------------------


def key_rng(seed: int, *key: object) -> np.random.Generator:
    """A generator for one group: seeded by `seed` and the text of `key` (sha256, so the same
    key gives the same stream in every process; Python's ``hash`` is salted)."""
    text = "\x1f".join(str(k) for k in key).encode()
    digest = int.from_bytes(hashlib.sha256(text).digest()[:16], "little")
    return np.random.default_rng(np.random.SeedSequence([int(seed), digest]))


def resample_counts(rng: np.random.Generator, n: int, resamples: int) -> NDArray[np.int64]:
    """``(resamples, n)``: how often each of `n` units is drawn in each resample of size `n`
    with replacement (the draws are ``rng.integers(0, n, (resamples, n))``)."""
    if n < 1:
        return np.zeros((resamples, 0), np.int64)
    draws = rng.integers(0, n, size=(resamples, n))
    flat = (draws + n * np.arange(resamples)[:, None]).ravel()
    return np.bincount(flat, minlength=resamples * n).reshape(resamples, n).astype(np.int64)


@lru_cache(maxsize=128)
def shared_counts(seed: int, resamples: int, n: int, *key: object) -> NDArray[np.float64]:
    """The resample counts of every stratum of `n` units under `key` (read-only, cached, as
    floats: small integers, exact), from ``key_rng(seed, "counts", n, *key)``; column j
    belongs to the j-th smallest value."""
    counts = resample_counts(key_rng(seed, "counts", n, *key), n, resamples).astype(np.float64)
    counts.flags.writeable = False
    return counts


@lru_cache(maxsize=64)
def _joined_counts(
    seed: int, resamples: int, sizes: tuple[int, ...], keys: tuple[tuple[object, ...], ...]
) -> NDArray[np.float64]:
    """``(resamples, sum(sizes))``: the `shared_counts` of each stratum side by side."""
    joined = np.concatenate(
        [shared_counts(seed, resamples, n, *k) for n, k in zip(sizes, keys, strict=True)], axis=1
    )
    joined.flags.writeable = False
    return joined


@lru_cache(maxsize=64)
def _stacked_counts(
    seed: int, resamples: int, n: int, keys: tuple[tuple[object, ...], ...]
) -> NDArray[np.float64]:
    """``(strata, resamples, n)``: the `shared_counts` of equal-sized strata, stacked."""
    stacked = np.stack([shared_counts(seed, resamples, n, *k) for k in keys])
    stacked.flags.writeable = False
    return stacked


@dataclass(frozen=True)
class _Patterns:
    """The distinct rows of a counts matrix (few when `n` is small: 10 for three units, 126
    for five) with how often each occurs, and their IQM weights."""

    counts: NDArray[np.float64]
    times: NDArray[np.int64] | None
    """Occurrences of each row; None when the rows are the resamples themselves."""
    iqm: NDArray[np.float64]


@lru_cache(maxsize=128)
def _shared_patterns(seed: int, resamples: int, n: int, *key: object) -> _Patterns:
    counts = shared_counts(seed, resamples, n, *key)
    if 2 * math.comb(2 * n - 1, n) > resamples:  # as many distinct resamples as resamples
        return _Patterns(counts, None, iqm_weights(counts))
    rows, times = np.unique(counts, axis=0, return_counts=True)
    if 2 * rows.shape[0] > resamples:
        return _Patterns(counts, None, iqm_weights(counts))
    return _Patterns(rows, times.astype(np.int64), iqm_weights(rows))


def _weighted_row_quantiles(
    values: NDArray[np.float64], times: NDArray[np.int64], confidence: float
) -> NDArray[np.float64]:
    """``(rows, 2)``: `_row_quantiles` of rows whose j-th value occurs ``times[j]`` times,
    without expanding them (the same linear interpolation between order statistics)."""
    total = int(times.sum())
    order = np.argsort(values, axis=1, kind="stable")
    ranked = np.take_along_axis(values, order, axis=1)
    upto = np.cumsum(times[order], axis=1)  # expanded positions [upto - times, upto)
    out = np.empty((values.shape[0], 2))
    rows = np.arange(values.shape[0])
    for j, level in enumerate(((1.0 - confidence) / 2.0, (1.0 + confidence) / 2.0)):
        h = (total - 1) * level
        lo = math.floor(h)
        at_lo = (upto <= lo).sum(axis=1)  # sorted index of the value at expanded position lo
        at_hi = (upto <= min(lo + 1, total - 1)).sum(axis=1)
        out[:, j] = _lerp(ranked[rows, at_lo], ranked[rows, at_hi], h - lo)
    return out


# --- statistics -------------------------------------------------------------------------------


def trim_count(n: int) -> int:
    """Values cut from each end by the IQM of `n` values: ``floor(n / 4)``."""
    return n // 4


def iqm(values: ArrayLike) -> float:
    """The interquartile mean: mean of the sorted values without ``floor(n/4)`` at each end."""
    x = np.sort(np.asarray(values, np.float64).ravel())
    if x.size == 0:
        raise ValueError("the IQM of no values")
    k = trim_count(x.size)
    return float(x[k : x.size - k].mean())


def mean_replicates(
    values: NDArray[np.float64], counts: NDArray[np.int64] | NDArray[np.float64]
) -> NDArray[np.float64]:
    """The mean of each resample: ``counts @ values / n`` (`counts` as `resample_counts`)."""
    return (np.asarray(counts, np.float64) @ values) / values.size


def iqm_weights(sorted_counts: NDArray[np.int64] | NDArray[np.float64]) -> NDArray[np.float64]:
    """Per resample, the weight of each value (in sorted order) in the resample's IQM: value
    j fills the positions ``[C_{j-1}, C_j)`` of the sorted resample (C the running count), of
    which those in ``[k, n - k)`` count; divided by ``n - 2k``. The weights of a row sum to 1."""
    n = sorted_counts.shape[1]
    k = trim_count(n)
    upto = np.cumsum(np.asarray(sorted_counts, np.float64), axis=1)
    before = upto - sorted_counts  # in place from here: these are resamples x units
    np.maximum(before, k, out=before)
    np.minimum(upto, n - k, out=upto)
    upto -= before
    np.maximum(upto, 0.0, out=upto)
    upto /= max(n - 2 * k, 1)
    return upto


def iqm_replicates(
    values: NDArray[np.float64], counts: NDArray[np.int64] | NDArray[np.float64]
) -> NDArray[np.float64]:
    """The IQM of each resample (`counts` of `values`, in any order), without expanding it."""
    order = np.argsort(values, kind="stable")
    return iqm_weights(counts[:, order]) @ values[order]


def _lerp(a: NDArray[np.float64], b: NDArray[np.float64], t: float) -> NDArray[np.float64]:
    """numpy's linear interpolation between neighbouring order statistics (``np.quantile``'s
    default method, with its rounding: from the nearer end)."""
    return b - (b - a) * (1.0 - t) if t >= 0.5 else a + (b - a) * t


def _row_quantiles(replicates: NDArray[np.float64], confidence: float) -> NDArray[np.float64]:
    """``(rows, 2)``: the two percentile bounds of each row of replicates, as ``np.quantile``
    (linear) gives them; rows sorted in one go (numpy's vectorised sort beats a partition
    for these sizes)."""
    ranked = np.sort(replicates, axis=1)
    last = ranked.shape[1] - 1
    out = np.empty((ranked.shape[0], 2))
    for j, level in enumerate(((1.0 - confidence) / 2.0, (1.0 + confidence) / 2.0)):
        h = last * level
        lo = math.floor(h)
        out[:, j] = _lerp(ranked[:, lo], ranked[:, min(lo + 1, last)], h - lo)
    return out


def percentile_interval(
    replicates: NDArray[np.float64],
    confidence: float = CONFIDENCE,
    bounds: tuple[float, float] = UNBOUNDED,
) -> tuple[float, float]:
    """The ``(1 - c)/2`` and ``(1 + c)/2`` quantiles of `replicates`, inside `bounds`."""
    check_confidence(confidence)
    low, high = np.quantile(replicates, [(1.0 - confidence) / 2.0, (1.0 + confidence) / 2.0])
    lo, hi = bounds
    return float(min(max(low, lo), hi)), float(min(max(high, lo), hi))


STATISTICS = ("mean", "iqm")


_MEMO: OrderedDict[tuple, object] = OrderedDict()
_MEMO_SIZE = 20_000
"""Results by their exact inputs (the values' bytes among them): a report asks for the same
interval several times (a table and its figure, falls in two tables); an input is a handful
of numbers, so the key is small and a hit is exact."""


def _remember(key: tuple, value: _T) -> _T:
    _MEMO[key] = value
    if len(_MEMO) > _MEMO_SIZE:
        _MEMO.popitem(last=False)
    return value


def _remembered(key: tuple, compute: Callable[[], _T]) -> _T:
    if key in _MEMO:
        _MEMO.move_to_end(key)
        return cast(_T, _MEMO[key])  # stored by this key's compute
    return _remember(key, compute())


def _estimate(point: float, low: float, high: float, bounds: tuple[float, float]) -> Estimate:
    lo, hi = bounds
    return Estimate(min(max(point, lo), hi), min(max(low, lo), hi), min(max(high, lo), hi))


def _check_values(values: NDArray[np.float64]) -> None:
    if not np.isfinite(values).all():
        raise ValueError("bootstrap values must be finite (leave missing values out)")


def bootstrap_many(
    samples: Sequence[ArrayLike],
    bounds: Sequence[tuple[float, float]] | None = None,
    *,
    seed: int = SEED,
    key: Sequence[object] = (),
    resamples: int = RESAMPLES,
    confidence: float = CONFIDENCE,
) -> list[dict[str, Estimate]]:
    """Mean and IQM, each with its percentile-bootstrap interval, of many samples at once
    (each sample: one value per unit, one stratum). Samples of one size share the counts of
    `key`: their replicates are two matrix products. No interval for a sample of one unit;
    `Estimate(None)` for an empty one. `bounds` per sample (default: unbounded)."""
    check_resamples(resamples)
    check_confidence(confidence)
    arrays = [np.sort(np.asarray(x, np.float64).ravel()) for x in samples]
    limits = list(bounds) if bounds is not None else [UNBOUNDED] * len(arrays)
    if len(limits) != len(arrays):
        raise ValueError(f"{len(arrays)} samples but {len(limits)} bounds")
    out: list[dict[str, Estimate]] = [{} for _ in arrays]
    by_size: dict[int, list[int]] = {}
    setting = ("many", seed, resamples, confidence, tuple(key))
    for i, x in enumerate(arrays):
        _check_values(x)
        hit = _MEMO.get((*setting, limits[i], x.tobytes()))
        if hit is not None:
            out[i] = cast(dict[str, Estimate], hit)  # stored below for this key
        elif x.size == 0:
            out[i] = {"mean": Estimate(None), "iqm": Estimate(None)}
        elif x.size == 1:
            lo, hi = limits[i]
            v = min(max(float(x[0]), lo), hi)
            out[i] = {"mean": Estimate(v), "iqm": Estimate(v)}
        else:
            by_size.setdefault(x.size, []).append(i)
    for n, members in sorted(by_size.items()):
        patterns = _shared_patterns(seed, resamples, n, *key)
        table = np.stack([arrays[i] for i in members])  # (members, n), each row sorted
        mean_reps = table @ patterns.counts.T / n
        iqm_reps = mean_reps if trim_count(n) == 0 else table @ patterns.iqm.T  # n < 4: same
        if patterns.times is None:
            means, iqms = (
                _row_quantiles(mean_reps, confidence),
                _row_quantiles(iqm_reps, confidence),
            )
        else:  # few distinct resamples: their replicates once each, weighted
            means = _weighted_row_quantiles(mean_reps, patterns.times, confidence)
            iqms = _weighted_row_quantiles(iqm_reps, patterns.times, confidence)
        for row, i in enumerate(members):
            x = arrays[i]
            out[i] = {
                "mean": _estimate(float(x.mean()), means[row, 0], means[row, 1], limits[i]),
                "iqm": _estimate(iqm(x), iqms[row, 0], iqms[row, 1], limits[i]),
            }
            _remember((*setting, limits[i], x.tobytes()), out[i])
    return out


def bootstrap_estimates(
    strata: Sequence[ArrayLike],
    *,
    seed: int = SEED,
    key: Sequence[object] = (),
    stratum_keys: Sequence[object] | None = None,
    resamples: int = RESAMPLES,
    confidence: float = CONFIDENCE,
    bounds: tuple[float, float] = UNBOUNDED,
) -> dict[str, Estimate]:
    """Mean and IQM of the pooled values with stratified percentile-bootstrap intervals.

    `strata`: the values of each stratum, one per unit (seed). The point estimates are over
    all values; the interval resamples each stratum's units on their own, to the stratum's
    size, with the counts of ``(*key, stratum key)`` (`stratum_keys`, default the position).
    No interval unless every non-empty stratum has at least two units.
    """
    check_resamples(resamples)
    names = list(stratum_keys) if stratum_keys is not None else list(range(len(strata)))
    if len(names) != len(strata):
        raise ValueError(f"{len(strata)} strata but {len(names)} stratum keys")
    arrays = [np.asarray(x, np.float64).ravel() for x in strata]
    memo = ("strata", seed, resamples, confidence, tuple(key), tuple(names), bounds,
            tuple(x.tobytes() for x in arrays))  # fmt: skip
    return _remembered(
        memo,
        lambda: _stratified(arrays, names, seed, key, resamples, confidence, bounds),
    )


def _stratified(
    strata: Sequence[NDArray[np.float64]],
    names: Sequence[object],
    seed: int,
    key: Sequence[object],
    resamples: int,
    confidence: float,
    bounds: tuple[float, float],
) -> dict[str, Estimate]:
    parts = [
        (np.sort(np.asarray(x, np.float64).ravel()), k) for x, k in zip(strata, names, strict=True)
    ]
    parts = [(x, k) for x, k in parts if x.size]
    if len(parts) <= 1:
        single = [parts[0][0]] if parts else [np.zeros(0)]
        stratum = [*key, parts[0][1]] if parts else list(key)
        return bootstrap_many(single, [bounds], seed=seed, key=stratum, resamples=resamples,
                              confidence=confidence)[0]  # fmt: skip
    values = np.concatenate([x for x, _ in parts])
    _check_values(values)
    lo, hi = bounds
    point = {"mean": float(values.mean()), "iqm": iqm(values)}
    if min(x.size for x, _ in parts) < 2:
        return {s: Estimate(min(max(v, lo), hi)) for s, v in point.items()}
    counts = _joined_counts(
        seed, resamples, tuple(x.size for x, _ in parts), tuple((*key, k) for _, k in parts)
    )
    reps = np.stack([mean_replicates(values, counts), iqm_replicates(values, counts)])
    (m_lo, m_hi), (i_lo, i_hi) = _row_quantiles(reps, confidence)
    return {
        "mean": _estimate(point["mean"], m_lo, m_hi, bounds),
        "iqm": _estimate(point["iqm"], i_lo, i_hi, bounds),
    }


# --- Student t --------------------------------------------------------------------------------


def _betacf(a: float, b: float, x: float) -> float:
    """Continued fraction of the regularized incomplete beta function (modified Lentz)."""
    tiny = 1e-300
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 400):
        m2 = 2 * m
        for aa in (
            m * (b - m) * x / ((qam + m2) * (a + m2)),
            -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2)),
        ):
            d = 1.0 + aa * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + aa / c
            c = c if abs(c) > tiny else tiny
            h *= d * c
        if abs(d * c - 1.0) < 1e-15:
            break
    return h


def _betainc(a: float, b: float, x: float) -> float:
    """Regularized incomplete beta I_x(a, b) for 0 <= x <= 1."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    log_front = (
        math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    )
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(log_front) * _betacf(a, b, x) / a
    return 1.0 - math.exp(log_front) * _betacf(b, a, 1.0 - x) / b


def student_t_cdf(t: float, df: float) -> float:
    """P(T <= t) for Student's t with `df` degrees of freedom."""
    if df <= 0:
        raise ValueError(f"degrees of freedom must be positive, got {df!r}")
    tail = 0.5 * _betainc(df / 2.0, 0.5, df / (df + t * t))
    return 1.0 - tail if t >= 0 else tail


@lru_cache(maxsize=256)
def student_t_ppf(p: float, df: float) -> float:
    """The p-quantile of Student's t with `df` degrees of freedom (bisection on the CDF).

    No SciPy needed; accurate to about 1e-12 (df = 2, p = 0.975: 4.30265272975).
    """
    if not 0.0 < p < 1.0:
        raise ValueError(f"quantile level must be in (0, 1), got {p!r}")
    if df <= 0:
        raise ValueError(f"degrees of freedom must be positive, got {df!r}")
    if p < 0.5:
        return -student_t_ppf(1.0 - p, df)
    if p == 0.5:
        return 0.0
    hi = 1.0
    while student_t_cdf(hi, df) < p:
        hi *= 2.0
    lo = 0.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if student_t_cdf(mid, df) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-13 * hi:
            break
    return 0.5 * (lo + hi)


def ci_half_width(std: float | None, n: int, confidence: float = CONFIDENCE) -> float | None:
    """Half-width of the Student-t confidence interval of a mean of `n` samples.

    None when there is no interval: fewer than two samples or no standard deviation.
    """
    if n < 2 or std is None or not math.isfinite(std):
        return None
    return student_t_ppf(0.5 + confidence / 2.0, n - 1) * std / math.sqrt(n)


def student_t_estimate(
    unit_values: ArrayLike,
    confidence: float = CONFIDENCE,
    bounds: tuple[float, float] = UNBOUNDED,
) -> Estimate:
    """The mean of the units (seeds) and its Student-t interval, clipped to `bounds` (a
    truncated t interval: the part of it the quantity can take)."""
    check_confidence(confidence)
    x = np.asarray(unit_values, np.float64).ravel()
    if x.size == 0:
        return Estimate(None)
    mean = float(x.mean())
    half = ci_half_width(float(x.std(ddof=1)) if x.size > 1 else None, x.size, confidence)
    if half is None:
        return Estimate(mean)
    lo, hi = bounds
    return Estimate(mean, min(max(mean - half, lo), hi), min(max(mean + half, lo), hi))


# --- probability of improvement ---------------------------------------------------------------


def _less_kernel(x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
    """``K[i, j] = 1`` if ``x_i < y_j``, ``0.5`` if equal, else 0."""
    return (x[:, None] < y[None, :]) + 0.5 * (x[:, None] == y[None, :])


def improvement_probability(x_strata: Sequence[ArrayLike], y_strata: Sequence[ArrayLike]) -> float:
    """P(X < Y): per stratum ``U / (n_x n_y)`` (ties half), averaged over the strata."""
    if len(x_strata) != len(y_strata) or not x_strata:
        raise ValueError("probability of improvement: X and Y need the same, non-empty strata")
    probs = []
    for xs, ys in zip(x_strata, y_strata, strict=True):
        x, y = np.asarray(xs, np.float64).ravel(), np.asarray(ys, np.float64).ravel()
        if x.size == 0 or y.size == 0:
            raise ValueError("probability of improvement: a stratum without values")
        probs.append(float(_less_kernel(x, y).mean()))
    return float(np.mean(probs))


def improvement_replicates(
    x_strata: Sequence[NDArray[np.float64]],
    y_strata: Sequence[NDArray[np.float64]],
    x_counts: Sequence[NDArray[np.int64]] | Sequence[NDArray[np.float64]] | NDArray[np.float64],
    y_counts: Sequence[NDArray[np.int64]] | Sequence[NDArray[np.float64]] | NDArray[np.float64],
) -> NDArray[np.float64]:
    """P(X < Y) of each resample, given each stratum's resample counts of X and of Y (a list,
    or stacked ``(strata, resamples, n)``): per stratum ``(c_x K c_y) / (n_x n_y)``, a sum of
    halves and so exact in floating point."""
    shapes = {(x.size, y.size) for x, y in zip(x_strata, y_strata, strict=True)}
    if len(shapes) == 1:  # one batched product over the strata
        (nx, ny), t = shapes.pop(), len(x_strata)
        kernel = np.stack([_less_kernel(x, y) for x, y in zip(x_strata, y_strata, strict=True)])
        cx = np.asarray(x_counts, np.float64)  # (t, resamples, nx); no copy when stacked
        cy = np.asarray(y_counts, np.float64)
        pairs = (np.matmul(cx, kernel) * cy).sum(axis=2)  # (t, resamples)
        return pairs.sum(axis=0) / (nx * ny * t)
    total = np.zeros(x_counts[0].shape[0], np.float64)
    for x, y, cx, cy in zip(x_strata, y_strata, x_counts, y_counts, strict=True):
        pairs = ((np.asarray(cx, np.float64) @ _less_kernel(x, y)) * cy).sum(axis=1)
        total += pairs / (x.size * y.size)
    return total / len(x_strata)


def probability_of_improvement(
    x_strata: Sequence[ArrayLike],
    y_strata: Sequence[ArrayLike],
    *,
    seed: int = SEED,
    key: Sequence[object] = (),
    stratum_keys: Sequence[object] | None = None,
    resamples: int = RESAMPLES,
    confidence: float = CONFIDENCE,
) -> Estimate:
    """P(X < Y) with its percentile-bootstrap interval: X's and Y's units resampled on their
    own within each stratum (the counts of ``(*key, "x" or "y", stratum key)``); no interval
    unless each stratum has two units on each side."""
    check_resamples(resamples)
    xs = [np.sort(np.asarray(v, np.float64).ravel()) for v in x_strata]
    ys = [np.sort(np.asarray(v, np.float64).ravel()) for v in y_strata]
    names = list(stratum_keys) if stratum_keys is not None else list(range(len(xs)))
    memo = ("improvement", seed, resamples, confidence, tuple(key), tuple(names),
            tuple(x.tobytes() for x in xs), tuple(y.tobytes() for y in ys))  # fmt: skip
    return _remembered(memo, lambda: _improvement(xs, ys, names, seed, key, resamples, confidence))


def _improvement(
    xs: Sequence[NDArray[np.float64]],
    ys: Sequence[NDArray[np.float64]],
    names: Sequence[object],
    seed: int,
    key: Sequence[object],
    resamples: int,
    confidence: float,
) -> Estimate:
    point = improvement_probability(xs, ys)
    if min(min(x.size for x in xs), min(y.size for y in ys)) < 2:
        return Estimate(point)
    nx, ny = {x.size for x in xs}, {y.size for y in ys}
    if len(nx) == 1 and len(ny) == 1:  # equal strata: counts stacked once and cached
        cx: Sequence[NDArray[np.float64]] | NDArray[np.float64] = _stacked_counts(
            seed, resamples, nx.pop(), tuple((*key, "x", k) for k in names)
        )
        cy: Sequence[NDArray[np.float64]] | NDArray[np.float64] = _stacked_counts(
            seed, resamples, ny.pop(), tuple((*key, "y", k) for k in names)
        )
    else:
        zx, zy = zip(xs, names, strict=True), zip(ys, names, strict=True)
        cx = [shared_counts(seed, resamples, x.size, *key, "x", k) for x, k in zx]
        cy = [shared_counts(seed, resamples, y.size, *key, "y", k) for y, k in zy]
    low, high = percentile_interval(improvement_replicates(xs, ys, cx, cy), confidence, PROBABILITY)
    return Estimate(point, low, high)


# --- the report's choice ----------------------------------------------------------------------


@dataclass(frozen=True)
class IntervalSpec:
    """How the report's intervals over seeds are made (`aggregate_seeds`'s keywords)."""

    method: str = BOOTSTRAP
    confidence: float = CONFIDENCE
    resamples: int = RESAMPLES
    seed: int = SEED

    def __post_init__(self) -> None:
        check_method(self.method)
        check_confidence(self.confidence)
        check_resamples(self.resamples)

    @property
    def percent(self) -> int:
        """The level in percent (95 for 0.95)."""
        return round(self.confidence * 100)

    def describe(self) -> str:
        """E.g. "95% percentile-bootstrap intervals (10,000 resamples of the seeds)"."""
        if self.method == STUDENT_T:
            return f"{self.percent}% Student-t intervals of the mean"
        return (
            f"{self.percent}% percentile-bootstrap intervals "
            f"({self.resamples:,} resamples of the seeds)"
        )


DEFAULT_INTERVALS = IntervalSpec()
"""The report's intervals: 95% percentile bootstrap, `RESAMPLES` resamples, seed `SEED`."""


def clear_caches() -> None:
    """Forget the remembered results and the shared counts (benchmarks time a cold start)."""
    _MEMO.clear()
    for cached in (shared_counts, _joined_counts, _stacked_counts, _shared_patterns):
        cached.cache_clear()
