"""The paired difference the bench scripts report."""

import numpy as np
import pytest

from sim_world.evaluate import paired_difference


def test_paired_difference_and_its_interval():
    a, b = np.array([3.0, 5.0, 4.0, 6.0]), np.array([1.0, 4.0, 2.0, 5.0])
    mean, low, high = paired_difference(a, b)
    diff = a - b
    half = 1.96 * diff.std(ddof=1) / 2.0
    assert mean == pytest.approx(1.5)
    assert (low, high) == pytest.approx((1.5 - half, 1.5 + half))
