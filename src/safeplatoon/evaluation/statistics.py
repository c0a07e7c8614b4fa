"""The interval estimates and the paired test the evaluation reports (one module for all of them).

- :func:`wilson_interval`: a binomial rate ``k / n`` (collision, violation, relaxation rates of the
  stress runs and the SUMO evaluation; Wilson 1927);
- :func:`bootstrap_ci`: the mean of a sample, seeded percentile bootstrap (time headway, AAVE);
- :func:`t_interval`: the mean over seeds, two-sided 95 % Student-t (sweeps, seed statistics);
- :func:`mcnemar_p`: the exact two-sided McNemar test on paired binary outcomes (M5 against its
  ablation on the same episodes, "Under uncertainty").
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Sequence

import torch
from torch import Tensor


def normal_quantile(level: float) -> float:
    """``z`` of a two-sided interval at ``level``: the ``1 - (1 - level) / 2`` quantile of N(0, 1)."""
    return statistics.NormalDist().inv_cdf(1.0 - (1.0 - level) / 2.0)


def wilson_interval(k: int, n: int, level: float = 0.95, *, z: float | None = None) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion ``k / n`` at ``level`` (Wilson 1927):
    ``(p + z^2/2n +- z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)``, clipped to ``[0, 1]``, with
    the exact ends ``0`` at ``k = 0`` and ``1`` at ``k = n`` (no rounding past them). ``z``: the
    normal quantile to use instead of :func:`normal_quantile` of ``level`` (the SUMO evaluation
    keeps its 17-digit constant, one ulp above, so that its intervals stay as published)."""
    if n < 1 or not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n and n >= 1, got k={k}, n={n}")
    z = normal_quantile(level) if z is None else z
    p = k / n
    den = 1.0 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    lo = 0.0 if k == 0 else max(0.0, mid - half)
    hi = 1.0 if k == n else min(1.0, mid + half)
    return lo, hi


def bootstrap_ci(
    x: Tensor, level: float = 0.95, resamples: int = 1000, *, seed: int = 0
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``x (N,)``: ``resamples`` resamples with
    replacement from a generator seeded with ``seed`` (the same seed gives the same interval)."""
    x = x.reshape(-1).to(torch.float64)
    N = x.numel()
    if N == 0:
        raise ValueError("bootstrap of an empty sample")
    g = torch.Generator().manual_seed(int(seed))
    means = torch.empty(resamples, dtype=torch.float64)
    chunk = max(1, 4_000_000 // N)
    for lo in range(0, resamples, chunk):
        hi = min(resamples, lo + chunk)
        idx = torch.randint(0, N, (hi - lo, N), generator=g)
        means[lo:hi] = x[idx].mean(dim=1)
    q = torch.tensor([(1 - level) / 2, 1 - (1 - level) / 2], dtype=torch.float64)
    lo_q, hi_q = torch.quantile(means, q).tolist()
    return float(lo_q), float(hi_q)


def t_interval(values: Sequence[float]) -> tuple[float, float, float]:
    """``(mean, lo, hi)``: two-sided 95 % Student-t interval ``mean +- t_{0.975, n-1} s / sqrt(n)``
    over the finite values (``s`` the sample standard deviation); NaN ends for n < 2."""
    from scipy import stats

    v = [float(x) for x in values if math.isfinite(float(x))]
    n = len(v)
    if n == 0:
        return math.nan, math.nan, math.nan
    mean = sum(v) / n
    if n < 2:
        return mean, math.nan, math.nan
    sd = math.sqrt(sum((x - mean) ** 2 for x in v) / (n - 1))
    half = float(stats.t.ppf(0.975, n - 1)) * sd / math.sqrt(n)
    return mean, mean - half, mean + half


def mcnemar_p(b: int, c: int) -> float:
    """Exact two-sided McNemar test on the discordant pairs of paired binary outcomes: ``b``
    episodes with the event under one controller only, ``c`` under the other only; under the null
    ``b ~ Binomial(b + c, 1/2)``, ``p = min(1, 2 P(X <= min(b, c)))``."""
    n = b + c
    if n == 0:
        return 1.0
    k = min(b, c)
    return min(1.0, 2.0 * sum(math.comb(n, i) for i in range(k + 1)) / 2.0**n)
