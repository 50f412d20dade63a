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

Every resample is drawn from a generator seeded by ``(seed, key)`` (`key_rng`): the same data
give the same intervals, bit for bit, whatever order the rows came in and whatever other groups
are present. Resamples are drawn as counts (how often each unit is drawn), so a statistic over
all resamples is one matrix product: ``resamples x units`` numbers per group.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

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


def stratified_counts(
    rng: np.random.Generator, sizes: Sequence[int], resamples: int
) -> NDArray[np.int64]:
    """``(resamples, sum(sizes))``: each stratum resampled to its own size, strata in order."""
    parts = [resample_counts(rng, int(n), resamples) for n in sizes]
    return np.concatenate(parts, axis=1) if parts else np.zeros((resamples, 0), np.int64)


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


def mean_replicates(values: NDArray[np.float64], counts: NDArray[np.int64]) -> NDArray[np.float64]:
    """The mean of each resample: ``counts @ values / n`` (`counts` from `resample_counts`)."""
    return (counts.astype(np.float64) @ values) / values.size


def iqm_replicates(values: NDArray[np.float64], counts: NDArray[np.int64]) -> NDArray[np.float64]:
    """The IQM of each resample, without expanding it: in sorted order, unit j fills the
    positions ``[C_{j-1}, C_j)`` of the resample (C the running count), of which those in
    ``[k, n - k)`` count."""
    n = values.size
    k = trim_count(n)
    order = np.argsort(values, kind="stable")
    v, c = values[order], counts[:, order]
    upto = np.cumsum(c, axis=1)
    before = upto - c
    weight = np.clip(np.minimum(upto, n - k) - np.maximum(before, k), 0, None)
    return (weight.astype(np.float64) @ v) / (n - 2 * k)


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


def bootstrap_estimates(
    strata: Sequence[ArrayLike],
    rng: np.random.Generator,
    *,
    statistics: Sequence[str] = STATISTICS,
    resamples: int = RESAMPLES,
    confidence: float = CONFIDENCE,
    bounds: tuple[float, float] = UNBOUNDED,
) -> dict[str, Estimate]:
    """Mean and/or IQM of the pooled values with stratified percentile-bootstrap intervals.

    `strata`: the values of each stratum, one per unit (seed). The point estimates are over
    all values; the interval resamples each stratum's units, to its own size. No interval
    (``low``/``high`` None) unless every non-empty stratum has at least two units.
    """
    check_resamples(resamples)
    parts = [np.asarray(s, np.float64).ravel() for s in strata]
    parts = [p for p in parts if p.size]
    if not parts:
        return {s: Estimate(None) for s in statistics}
    values = np.concatenate(parts)
    if not np.isfinite(values).all():
        raise ValueError("bootstrap values must be finite (leave missing values out)")
    point = {"mean": float(values.mean()), "iqm": iqm(values)}
    unknown = set(statistics) - set(point)
    if unknown:
        raise ValueError(f"unknown statistic(s) {sorted(unknown)}; known: {', '.join(point)}")
    lo, hi = bounds
    if min(p.size for p in parts) < 2:
        return {s: Estimate(min(max(point[s], lo), hi)) for s in statistics}
    counts = stratified_counts(rng, [p.size for p in parts], resamples)
    replicate = {"mean": mean_replicates, "iqm": iqm_replicates}
    out = {}
    for s in statistics:
        low, high = percentile_interval(replicate[s](values, counts), confidence, bounds)
        out[s] = Estimate(min(max(point[s], lo), hi), low, high)
    return out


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
    x_counts: Sequence[NDArray[np.int64]],
    y_counts: Sequence[NDArray[np.int64]],
) -> NDArray[np.float64]:
    """P(X < Y) of each resample, given each stratum's resample counts of X and of Y: per
    stratum ``(c_x K c_y) / (n_x n_y)``, a sum of halves and so exact in floating point."""
    total = np.zeros(x_counts[0].shape[0], np.float64)
    for x, y, cx, cy in zip(x_strata, y_strata, x_counts, y_counts, strict=True):
        pairs = ((cx.astype(np.float64) @ _less_kernel(x, y)) * cy).sum(axis=1)
        total += pairs / (x.size * y.size)
    return total / len(x_strata)


def probability_of_improvement(
    x_strata: Sequence[ArrayLike],
    y_strata: Sequence[ArrayLike],
    x_rng: np.random.Generator,
    y_rng: np.random.Generator,
    *,
    resamples: int = RESAMPLES,
    confidence: float = CONFIDENCE,
) -> Estimate:
    """P(X < Y) with its percentile-bootstrap interval (X's and Y's units resampled on their
    own, within each stratum); no interval unless each stratum has two units on each side."""
    check_resamples(resamples)
    xs = [np.asarray(s, np.float64).ravel() for s in x_strata]
    ys = [np.asarray(s, np.float64).ravel() for s in y_strata]
    point = improvement_probability(xs, ys)
    if min(min(x.size for x in xs), min(y.size for y in ys)) < 2:
        return Estimate(point)
    cx = [resample_counts(x_rng, x.size, resamples) for x in xs]
    cy = [resample_counts(y_rng, y.size, resamples) for y in ys]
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
