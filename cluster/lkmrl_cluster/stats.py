"""The statistics conventions of the reports, in one place.

The same conventions as trainer/src (eval.rs, report.rs):

- a **rate** (k events in n trials: collisions per episode, overrides per
  decision) gets the 95 % **Wilson** score interval (z = 1.959964), as
  `lkmrl_trainer::eval::wilson`;
- a **mean over seeds** (a handful of independent training runs) gets the
  95 % **Student t** interval: mean ± t(0.975, n − 1) · s / √n with the
  sample standard deviation s (n − 1 in the denominator); with one seed
  there is no interval (NaN). The trainer's per-cell intervals over
  thousands of episodes use z = 1.96 where t and z agree to 3 digits.

Pure Python (no scipy): the t quantile is found by bisection on the t
distribution's CDF, written with the regularised incomplete beta function
(continued fraction, Numerical Recipes §6.4).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

Z95 = 1.959964


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """95 % Wilson score interval of k successes in n (0, 1 for n = 0)."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1.0 + z * z / n
    c = (p + z * z / (2.0 * n)) / d
    h = z * math.sqrt(p * (1.0 - p) / n + z * z / (4.0 * n * n)) / d
    return (max(c - h, 0.0), min(c + h, 1.0))


def _betacf(a: float, b: float, x: float) -> float:
    tiny, eps = 1e-300, 1e-15
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 400):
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


def _betai(a: float, b: float, x: float) -> float:
    """Regularised incomplete beta I_x(a, b)."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    lbeta = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b)
    front = math.exp(lbeta + a * math.log(x) + b * math.log1p(-x))
    if x < (a + 1.0) / (a + b + 2.0):
        return front * _betacf(a, b, x) / a
    return 1.0 - front * _betacf(b, a, 1.0 - x) / b


def t_cdf(t: float, df: int) -> float:
    """CDF of Student's t distribution with df degrees of freedom."""
    x = df / (df + t * t)
    tail = 0.5 * _betai(0.5 * df, 0.5, x)
    return 1.0 - tail if t >= 0 else tail


def t_quantile(p: float, df: int) -> float:
    """Quantile of Student's t (p in (0.5, 1)), by bisection to 1e-12."""
    if df < 1:
        raise ValueError(f"t quantile needs df >= 1, got {df}")
    lo, hi = 0.0, 1.0
    while t_cdf(hi, df) < p:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if t_cdf(mid, df) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-12:
            break
    return 0.5 * (lo + hi)


@dataclass(frozen=True)
class MeanInterval:
    """Mean of n values with the half-width of its 95 % t interval."""

    mean: float
    half_width: float
    n: int
    min: float
    max: float

    def as_dict(self) -> dict:
        return {
            "mean": self.mean,
            "ci95_half_width": self.half_width,
            "n": self.n,
            "min": self.min,
            "max": self.max,
        }


def mean_t_interval(values: list[float]) -> MeanInterval:
    """Mean and 95 % Student t half-width (NaN for fewer than 2 values)."""
    n = len(values)
    if n == 0:
        nan = float("nan")
        return MeanInterval(nan, nan, 0, nan, nan)
    m = sum(values) / n
    if n < 2:
        return MeanInterval(m, float("nan"), 1, values[0], values[0])
    s = math.sqrt(sum((v - m) ** 2 for v in values) / (n - 1))
    return MeanInterval(m, t_quantile(0.975, n - 1) * s / math.sqrt(n), n, min(values), max(values))
