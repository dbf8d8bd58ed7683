"""The loop's ring of joint readings (delay compensation's Δq)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cell.core.delay import joints_at
from cell.runtime.joint_history import JointHistory


@settings(max_examples=80, deadline=None)
@given(st.integers(2, 6), st.integers(1, 20), st.floats(-0.05, 0.3), st.integers(0, 10**6))
def test_the_ring_reads_like_the_last_readings_it_holds(
    size: int, n: int, t: float, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    times = np.cumsum(rng.uniform(0.005, 0.02, n))
    joints = rng.normal(size=(n, 6))
    ring = JointHistory(size)
    for ti, qi in zip(times, joints, strict=True):
        ring.append(float(ti), qi)
    assert len(ring) == min(n, size)
    keep = slice(max(0, n - size), n)
    assert np.allclose(ring.at(t), joints_at(times[keep], joints[keep], t))


def test_a_reading_not_newer_than_the_last_replaces_it() -> None:
    ring = JointHistory(4)
    ring.append(1.0, np.zeros(6))
    ring.append(1.0, np.ones(6))
    assert len(ring) == 1
    assert np.array_equal(ring.at(0.5), np.ones(6))
    with pytest.raises(ValueError, match="empty"):
        JointHistory(4).at(0.0)
