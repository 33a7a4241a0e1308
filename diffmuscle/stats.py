"""The paper's pairwise sign test (Veltink et al. 1992, Results: controllers
compared trial by trial), exact and without scipy.

For paired scores ``x_i``, ``y_i`` (the rms errors of two controllers on the
same trials) the test counts ``n_plus = #{x_i > y_i}`` and ``n_minus =
#{x_i < y_i}``; ties (``x_i == y_i``) are dropped. Under the null hypothesis
(neither controller better) ``n_plus ~ Binomial(n, 1/2)`` with ``n = n_plus
+ n_minus``, and the two-sided exact p-value is

    p = min(1, 2 * sum_{k=0}^{min(n_plus, n_minus)} C(n, k) / 2^n).

Pure Python integers (``math.comb``) keep the tail exact for any n.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from fractions import Fraction
from typing import NamedTuple

import numpy as np

__all__ = ["SignTest", "binomial_two_sided_p", "sign_test", "pairwise_sign_tests", "ALPHA"]

ALPHA = 0.05  # the paper's significance level


class SignTest(NamedTuple):
    """One pairwise sign test of `a` against `b`.

    - `a`, `b`: the names compared.
    - `n_plus`: trials where a's score is larger than b's (a worse, for rms).
    - `n_minus`: trials where a's score is smaller.
    - `n_ties`: trials with equal scores (left out of the test).
    - `p_value`: two-sided exact binomial p-value.
    - `significant`: ``p_value < alpha``.
    - `alpha`: the level used.
    """

    a: str
    b: str
    n_plus: int
    n_minus: int
    n_ties: int
    p_value: float
    significant: bool
    alpha: float

    def as_dict(self) -> dict:
        return self._asdict()


def binomial_two_sided_p(n_plus: int, n_minus: int) -> float:
    """Two-sided exact p-value of the sign test for the counts given.

    ``p = min(1, 2*P(X <= min(n_plus, n_minus)))`` with ``X ~ Binomial(n, 1/2)``,
    ``n = n_plus + n_minus``; 1 when n = 0 (no evidence either way).

    ```python
    binomial_two_sided_p(9, 1)   # 2*(1 + 10)/1024 = 0.021484375
    ```
    """
    n_plus, n_minus = int(n_plus), int(n_minus)
    if n_plus < 0 or n_minus < 0:
        raise ValueError(f"sign-test counts must be >= 0, got {n_plus}, {n_minus}")
    n = n_plus + n_minus
    if n == 0:
        return 1.0
    k = min(n_plus, n_minus)
    tail = Fraction(sum(math.comb(n, i) for i in range(k + 1)), 2**n)
    return float(min(Fraction(1), 2 * tail))


def sign_test(x: Sequence[float], y: Sequence[float], a: str = "x", b: str = "y", alpha: float = ALPHA) -> SignTest:
    """The sign test of paired scores `x` against `y` (see the module docstring).

    **Arguments:** `x`, `y`: shape `(n,)`, finite; `a`, `b`: their names;
    `alpha`: the significance level.

    **Returns:** a [`SignTest`][].
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    if x.ndim != 1 or x.shape != y.shape:
        raise ValueError(f"sign_test needs two paired 1-d sequences of equal length, got shapes {x.shape} and {y.shape}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError(f"sign_test {a} vs {b}: scores must be finite")
    n_plus = int(np.sum(x > y))
    n_minus = int(np.sum(x < y))
    n_ties = int(x.size - n_plus - n_minus)
    p = binomial_two_sided_p(n_plus, n_minus)
    return SignTest(a, b, n_plus, n_minus, n_ties, p, bool(p < alpha), float(alpha))


def pairwise_sign_tests(scores: dict[str, Sequence[float]], alpha: float = ALPHA) -> list[SignTest]:
    """Sign tests of every pair of `scores` (name -> paired scores), in the
    dict's order: (A, B), (A, C), ..., (C, D) for four names."""
    names = list(scores)
    return [sign_test(scores[a], scores[b], a, b, alpha) for i, a in enumerate(names) for b in names[i + 1 :]]
