"""The paper's sign test against hand-computed exact binomial values."""

import math

import numpy as np
import pytest

from diffmuscle.stats import ALPHA, binomial_two_sided_p, pairwise_sign_tests, sign_test


@pytest.mark.parametrize(
    ("n_plus", "n_minus", "expected"),
    [
        (9, 1, 2 * (1 + 10) / 1024),  # 2*(C(10,0)+C(10,1))/2^10
        (1, 9, 2 * (1 + 10) / 1024),  # symmetric
        (10, 0, 2 / 1024),
        (6, 0, 2 / 64),  # 0.03125: the smallest n giving p < 0.05 with no minus signs
        (5, 0, 2 / 32),  # 0.0625: not significant
        (7, 3, 2 * (1 + 10 + 45 + 120) / 1024),  # 0.34375
        (5, 5, 1.0),  # 2*P(X <= 5) > 1 is capped
        (0, 0, 1.0),  # no evidence
        (15, 5, 2 * sum(math.comb(20, k) for k in range(6)) / 2**20),  # 0.041389...
    ],
)
def test_binomial_two_sided_p_hand_values(n_plus, n_minus, expected):
    assert binomial_two_sided_p(n_plus, n_minus) == pytest.approx(expected, rel=1e-15, abs=0)


def test_binomial_p_decimal_values():
    # values worked out by hand to the digits given
    assert binomial_two_sided_p(15, 5) == pytest.approx(0.0413894653, abs=1e-10)
    assert binomial_two_sided_p(7, 3) == pytest.approx(0.34375, abs=1e-15)


def test_binomial_p_large_n_is_exact_and_tiny():
    # n = 200, all plus: exactly 2/2^200 (integer arithmetic, no rounding in the tail)
    assert binomial_two_sided_p(200, 0) == pytest.approx(2.0 / 2.0**200, rel=1e-15)


def test_binomial_p_against_scipy():
    stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(0)
    for _ in range(20):
        n = int(rng.integers(1, 60))
        k = int(rng.integers(0, n + 1))
        assert binomial_two_sided_p(k, n - k) == pytest.approx(stats.binomtest(k, n, 0.5).pvalue, rel=1e-12)


def test_sign_test_counts_ties_and_significance():
    x = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]
    y = [0.0, 2.0, 5.0, 1.0, 4.0, 5.0, 6.0]
    t = sign_test(x, y, "A", "B")
    assert (t.a, t.b, t.n_plus, t.n_minus, t.n_ties) == ("A", "B", 5, 1, 1)
    assert t.p_value == pytest.approx(2 * (1 + 6) / 64)  # 0.21875
    assert not t.significant and t.alpha == ALPHA
    t = sign_test(np.arange(1.0, 11.0), np.zeros(10))
    assert t.n_plus == 10 and t.significant and t.p_value == pytest.approx(2 / 1024)


def test_pairwise_order_and_errors():
    scores = {"A": [3.0, 3.0, 3.0], "B": [2.0, 2.0, 2.0], "C": [1.0, 1.0, 4.0]}
    tests = pairwise_sign_tests(scores)
    assert [(t.a, t.b) for t in tests] == [("A", "B"), ("A", "C"), ("B", "C")]
    assert (tests[1].n_plus, tests[1].n_minus) == (2, 1)
    with pytest.raises(ValueError, match="equal length"):
        sign_test([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="finite"):
        sign_test([1.0, np.nan], [1.0, 2.0])
    with pytest.raises(ValueError, match=">= 0"):
        binomial_two_sided_p(-1, 3)
