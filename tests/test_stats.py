"""Statistics over seeds, against values worked out by hand (and the t table every textbook prints)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vgaifoso_experiments.stats import (Curve, aggregate_curves, first_reaching, iqm, ranks, regularized_beta, spearman, t_cdf,
                                 t_interval, t_quantile)


@pytest.mark.parametrize("x,a,b,expected", [
    (0.3, 1.0, 1.0, 0.3),            # I_x(1, 1) = x
    (0.3, 2.0, 1.0, 0.09),           # I_x(a, 1) = x^a
    (0.5, 2.0, 2.0, 0.5),            # symmetric
    (0.25, 1.0, 2.0, 1 - 0.75 ** 2),  # I_x(1, b) = 1 - (1 - x)^b
    (0.0, 3.0, 4.0, 0.0),
    (1.0, 3.0, 4.0, 1.0),
])
def test_regularized_beta_closed_forms(x, a, b, expected):
    assert regularized_beta(x, a, b) == pytest.approx(expected, abs=1e-12)


def test_t_cdf_is_the_cauchy_cdf_at_one_degree_of_freedom():
    for t in (-3.0, -0.5, 0.0, 1.0, 7.0):
        assert t_cdf(t, 1) == pytest.approx(0.5 + math.atan(t) / math.pi, abs=1e-12)


@pytest.mark.parametrize("p,df,expected", [
    (0.975, 1, 12.7062), (0.975, 2, 4.3027), (0.975, 3, 3.1824), (0.975, 4, 2.7764), (0.975, 9, 2.2622),
    (0.975, 29, 2.0452), (0.95, 10, 1.8125), (0.995, 5, 4.0321), (0.975, 10**6, 1.9600),
])
def test_t_quantile_matches_the_table(p, df, expected):
    assert t_quantile(p, df) == pytest.approx(expected, abs=1e-4)
    assert t_quantile(1 - p, df) == pytest.approx(-expected, abs=1e-4)


def test_t_interval_by_hand():
    # [1, 2, 3, 4]: mean 2.5, sample std sqrt(5/3), standard error sqrt(5/3)/2, t(0.975, 3) = 3.182446.
    iv = t_interval([1.0, 2.0, 3.0, 4.0])
    half = 3.182446305 * math.sqrt(5 / 3) / 2
    assert (iv.mean, iv.n) == (2.5, 4)
    assert iv.low == pytest.approx(2.5 - half, abs=1e-8) and iv.high == pytest.approx(2.5 + half, abs=1e-8)
    assert iv.half_width == pytest.approx(half, abs=1e-8)
    # Two seeds: 12.706 standard errors either side; one seed: no interval at all.
    two = t_interval([0.2, 0.6])
    assert two.half_width == pytest.approx(12.7062047 * (math.sqrt(0.08) / math.sqrt(2)), abs=1e-6)
    one = t_interval([0.7])
    assert one.mean == 0.7 and one.n == 1 and math.isnan(one.low) and math.isnan(one.high)
    assert t_interval([5.0, 5.0, 5.0]).half_width == 0.0
    with pytest.raises(ValueError):
        t_interval([])


def test_iqm_cuts_a_quarter_from_each_end():
    assert iqm([1, 2, 3, 4, 5, 6, 7, 8]) == 4.5                   # mean of 3, 4, 5, 6
    assert iqm([0, 0, 1, 2, 3, 4, 100, 100]) == 2.5               # the outliers are cut
    assert iqm([9, 1, 5, 3, 7]) == 5.0                            # n = 5: one cut each end, mean of 3, 5, 7
    assert iqm(list(range(10))) == 4.5                            # n = 10: two cut each end, mean of 2..7
    assert iqm([1.0, 2.0, 6.0]) == 3.0                            # n < 4: the plain mean


def test_aggregate_curves_steps_holds_and_counts():
    a = Curve((1.0, 2.0, 3.0), (0.0, 10.0, 20.0), hold_last=True)   # finished: holds 20 after x = 3
    b = Curve((2.0, 4.0), (4.0, 8.0), hold_last=False)              # still running
    band = aggregate_curves([a, b])
    assert band.x.tolist() == [1.0, 2.0, 3.0, 4.0]
    assert band.n.tolist() == [1, 2, 2, 2]
    # x=1: A alone; x=2: (10 + 4)/2; x=3: A's 20 and B's latest (4); x=4: A held at 20, B's 8.
    assert band.mean.tolist() == [0.0, 7.0, 12.0, 14.0]
    assert math.isnan(band.low[0])
    assert band.high[1] - band.mean[1] == pytest.approx(12.7062047 * 3.0, abs=1e-5)  # std sqrt(18), se 3
    # Without the hold, a run that is not finished stops counting after its last point.
    c = Curve((1.0, 2.0, 3.0), (0.0, 10.0, 20.0), hold_last=False)
    band = aggregate_curves([c, b])
    assert band.n.tolist() == [1, 2, 2, 1] and band.mean[-1] == 8.0


def test_first_reaching():
    assert first_reaching([10, 20, 30], [0.5, 0.96, 0.9], 0.95) == 20
    assert first_reaching([10, 20], [0.5, 0.6], 0.95) is None
    assert first_reaching(np.array([5.0]), np.array([1.0]), 1.0) == 5.0


def test_ranks_share_ties():
    assert list(ranks([3.0, 1.0, 2.0, 1.0])) == [4.0, 1.5, 3.0, 1.5]
    assert list(ranks([5.0, 5.0, 5.0])) == [2.0, 2.0, 2.0]


def test_spearman_by_hand():
    assert spearman([1, 2, 3, 4], [10, 20, 30, 1000]) == pytest.approx(1.0)  # monotone: 1 whatever the scale
    assert spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    # ranks x: 1 2 3 4 5, y: 2 1 4 3 5; d^2 sums to 4; 1 - 6*4 / (5 * 24) = 0.8
    assert spearman([1, 2, 3, 4, 5], [2, 1, 4, 3, 5]) == pytest.approx(0.8)
    # with ties, Pearson's on the mean ranks: x ranks 1.5 1.5 3 4, y ranks 1 2 3 4 -> 0.9486832980505138
    assert spearman([1, 1, 2, 3], [1, 2, 3, 4]) == pytest.approx(3.0 / math.sqrt(10.0))
    assert math.isnan(spearman([1, 1, 1], [1, 2, 3]))
    with pytest.raises(ValueError):
        spearman([1, 2], [1, 2, 3])
