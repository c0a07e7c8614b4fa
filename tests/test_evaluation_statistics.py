"""The statistics of the evaluation (:mod:`safeplatoon.evaluation.statistics`): the Wilson score
interval, the seeded bootstrap interval of a mean, the Student-t interval across seeds and the exact
McNemar test, each against an independent derivation or reference values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from safeplatoon.evaluation.statistics import bootstrap_ci, t_interval, wilson_interval

Z95 = 1.959963984540054  # the 97.5 % quantile of N(0, 1)


@given(st.integers(1, 5000), st.data())
@settings(max_examples=60, deadline=None)
def test_wilson_interval_is_the_score_test_inversion(n: int, data: st.DataObject) -> None:
    """The Wilson interval is the set of p with (p_hat - p)^2 <= z^2 p (1 - p) / n: its ends are
    the roots of (1 + z^2/n) p^2 - (2 p_hat + z^2/n) p + p_hat^2 = 0 (solved here by numpy)."""
    k = data.draw(st.integers(0, n))
    lo, hi = wilson_interval(k, n, 0.95)
    p = k / n
    a = 1 + Z95**2 / n
    roots = np.sort(np.roots([a, -(2 * p + Z95**2 / n), p * p]).real)
    assert lo == pytest.approx(max(0.0, roots[0]), abs=1e-9)
    assert hi == pytest.approx(min(1.0, roots[1]), abs=1e-9)
    assert 0 <= lo <= p <= hi <= 1


def test_wilson_interval_known_values() -> None:
    # k = 0: [0, z^2 / (n + z^2)] (the "rule of three" neighbourhood: 3.84 / (n + 3.84))
    assert wilson_interval(0, 100) == pytest.approx((0.0, Z95**2 / (100 + Z95**2)))
    # symmetric around 1/2 for k = n/2
    lo, hi = wilson_interval(50, 100)
    assert lo + hi == pytest.approx(1.0) and hi - lo == pytest.approx(2 * Z95 * 0.5 / math.sqrt(100 + Z95**2))
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_bootstrap_ci_is_seeded_contains_the_mean_and_has_the_normal_width() -> None:
    g = torch.Generator().manual_seed(5)
    x = torch.randn(2000, generator=g, dtype=torch.float64) * 2.0 + 1.0
    a = bootstrap_ci(x, 0.95, 1000, seed=11)
    assert a == bootstrap_ci(x, 0.95, 1000, seed=11)  # same seed, same interval
    assert a != bootstrap_ci(x, 0.95, 1000, seed=12)
    lo, hi = a
    assert lo < float(x.mean()) < hi
    se = float(x.std()) / math.sqrt(x.numel())
    assert (hi - lo) == pytest.approx(2 * Z95 * se, rel=0.15)  # CLT width of the mean's interval


def test_mcnemar_exact_p_values() -> None:
    from safeplatoon.evaluation.uncertainty import mcnemar_p

    assert mcnemar_p(0, 19) == pytest.approx(2 * 0.5**19)
    assert mcnemar_p(3, 5) == pytest.approx(2 * sum(math.comb(8, i) for i in range(4)) / 2**8)  # 0.727
    assert mcnemar_p(4, 4) == 1.0 and mcnemar_p(0, 0) == 1.0
    assert mcnemar_p(2, 9) == mcnemar_p(9, 2)
    stats = pytest.importorskip("scipy.stats")  # an independent reference: the exact binomial test
    for b, c in ((0, 19), (3, 5), (2, 9), (7, 30), (12, 13)):
        assert mcnemar_p(b, c) == pytest.approx(stats.binomtest(b, b + c, 0.5).pvalue, rel=1e-9)


def test_t_interval_known_values() -> None:
    # t_{0.975, 2} = 4.302652729749464 (Student-t table); s = 1 for [1, 2, 3]
    mean, lo, hi = t_interval([1.0, 2.0, 3.0])
    assert mean == 2.0
    assert hi - mean == pytest.approx(4.302652729749464 / math.sqrt(3), rel=1e-9)
    assert mean - lo == pytest.approx(hi - mean)
    m1, lo1, hi1 = t_interval([5.0])
    assert m1 == 5.0 and math.isnan(lo1) and math.isnan(hi1)
    assert all(math.isnan(x) for x in t_interval([]))
