"""Statistics over seeds: mean with a Student-t interval, the interquartile mean, and curves.

Pure functions on plain sequences of floats, each tested against hand-computed values
(tests/test_stats.py). No scipy: the t quantile comes from the regularized incomplete beta
function (continued fraction, as in Numerical Recipes section 6.4) and bisection.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Interval:
    """A mean over n samples and its confidence interval; low and high are NaN when n < 2."""

    mean: float
    low: float
    high: float
    n: int

    @property
    def half_width(self) -> float:
        return (self.high - self.low) / 2


def _betacf(a: float, b: float, x: float, iterations: int = 300, eps: float = 1e-15) -> float:
    """Continued fraction of the incomplete beta function (modified Lentz)."""
    tiny = 1e-300
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, iterations + 1):
        m2 = 2 * m
        aa = m * (b - m) * x / ((qam + m2) * (a + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        h *= d * c
        aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < eps:
            break
    return h


def regularized_beta(x: float, a: float, b: float) -> float:
    """I_x(a, b), the regularized incomplete beta function, for 0 <= x <= 1."""
    if not 0.0 <= x <= 1.0:
        raise ValueError(f"x must be in [0, 1], got {x}")
    if x in (0.0, 1.0):
        return x
    log_front = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(log_front) * _betacf(a, b, x) / a
    return 1.0 - math.exp(log_front) * _betacf(b, a, 1.0 - x) / b


def t_cdf(t: float, df: float) -> float:
    """P(T <= t) for Student's t with df degrees of freedom."""
    tail = 0.5 * regularized_beta(df / (df + t * t), df / 2.0, 0.5)
    return 1.0 - tail if t >= 0 else tail


def t_quantile(p: float, df: float) -> float:
    """The p-quantile of Student's t (e.g. p = 0.975, df = 9 gives 2.262)."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"p must be in (0, 1), got {p}")
    if df <= 0:
        raise ValueError(f"df must be positive, got {df}")
    if p < 0.5:
        return -t_quantile(1.0 - p, df)
    lo, hi = 0.0, 1.0
    while t_cdf(hi, df) < p:
        lo, hi = hi, hi * 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if t_cdf(mid, df) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-12 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


def t_interval(values: Sequence[float], confidence: float = 0.95) -> Interval:
    """Mean and the Student-t confidence interval of the mean (sample std, n - 1 degrees of freedom)."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        raise ValueError("t_interval needs at least one value")
    mean = float(x.mean())
    if x.size < 2:
        return Interval(mean, math.nan, math.nan, 1)
    half = t_quantile(0.5 + confidence / 2.0, x.size - 1) * float(x.std(ddof=1)) / math.sqrt(x.size)
    return Interval(mean, mean - half, mean + half, int(x.size))


def iqm(values: Sequence[float]) -> float:
    """Interquartile mean: the mean after cutting floor(n/4) values from each end of the sorted sample
    (scipy.stats.trim_mean(x, 0.25), as rliable computes it); the plain mean when n < 4."""
    x = np.sort(np.asarray(values, dtype=np.float64))
    if x.size == 0:
        raise ValueError("iqm needs at least one value")
    cut = x.size // 4
    return float(x[cut: x.size - cut].mean())


def ranks(values: Sequence[float]) -> np.ndarray:
    """1-based ranks, ties sharing the mean of the ranks they span."""
    _, inverse, counts = np.unique(np.asarray(values, dtype=np.float64), return_inverse=True, return_counts=True)
    last = np.cumsum(counts)  # each distinct value spans ranks last - count + 1 .. last
    return (last - (counts - 1) / 2.0)[inverse]


def spearman(x: Sequence[float], y: Sequence[float]) -> float:
    """Spearman's rank correlation: Pearson's on the ranks (robust to a few huge observer errors early in
    training, which would dominate Pearson's on the values); NaN where either side is constant."""
    if len(x) != len(y) or len(x) < 2:
        raise ValueError(f"spearman needs two samples of one length >= 2, got {len(x)} and {len(y)}")
    rx, ry = ranks(x) - (len(x) + 1) / 2.0, ranks(y) - (len(y) + 1) / 2.0
    denom = math.sqrt(float(rx @ rx) * float(ry @ ry))
    return float(rx @ ry) / denom if denom > 0 else math.nan


@dataclass(frozen=True)
class Curve:
    """One run's values at increasing x (env steps or iterations)."""

    x: tuple[float, ...]
    y: tuple[float, ...]
    # Whether the run ended for good (complete, or stopped early on purpose): its last value then
    # stands for every later x. A run still going contributes nothing beyond its last point.
    hold_last: bool = False


@dataclass(frozen=True)
class Band:
    """Curves over seeds on one x grid: mean, interval (NaN where n < 2) and how many runs count at each x."""

    x: np.ndarray
    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray
    n: np.ndarray


def aggregate_curves(curves: Sequence[Curve], confidence: float = 0.95) -> Band:
    """Mean and t-interval at every x where some run has a point (the union of their x).

    Each run's value at x is its latest point at or before x (a step function: the evaluation that
    was current then); before its first point the run does not count; after its last point it counts
    only when `hold_last` (a run that stopped at the target keeps its score, so the mean does not
    fall to the seeds still learning)."""
    grid = np.array(sorted({float(v) for c in curves for v in c.x}), dtype=np.float64)
    means, lows, highs, ns = [], [], [], []
    for x in grid:
        values = []
        for c in curves:
            if not c.x or x < c.x[0] or (x > c.x[-1] and not c.hold_last):
                continue
            i = int(np.searchsorted(np.asarray(c.x, dtype=np.float64), x, side="right")) - 1
            values.append(c.y[i])
        iv = t_interval(values, confidence)
        means.append(iv.mean)
        lows.append(iv.low)
        highs.append(iv.high)
        ns.append(iv.n)
    return Band(grid, np.array(means), np.array(lows), np.array(highs), np.array(ns, dtype=np.int64))


def first_reaching(x: Sequence[float], y: Sequence[float], target: float) -> float | None:
    """The first x whose y is at or above target, or None."""
    for xi, yi in zip(x, y):
        if yi >= target:
            return xi
    return None
