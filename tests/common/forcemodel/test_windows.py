"""Windows of recent samples (common/forcemodel/windows.py)."""

from __future__ import annotations

import numpy as np
import pytest

from common.forcemodel.windows import window_of_recent, windows_at


@pytest.mark.parametrize(("window", "stride"), [(20, 33), (4, 1), (3, 7)])
def test_windows_at_equals_window_of_recent(window, stride):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(window * stride + 500, 5))
    ends = np.array([window * stride - 1, window * stride + 17, x.shape[0] - 1])
    batch = windows_at(x, ends, window, stride)  # (3, L, 5)
    for b, e in enumerate(ends):
        recent = x[e - window * stride + 1 : e + 1]
        np.testing.assert_allclose(batch[b], window_of_recent(recent, window, stride), atol=1e-12)


def test_windows_at_rejects_ends_without_a_full_history():
    x = np.zeros((100, 2))
    assert windows_at(x, np.array([8, 99]), 3, 3).shape == (2, 3, 2)  # L·S − 1 = 8: the first
    for bad in (7, 100):
        with pytest.raises(ValueError, match="outside the data"):
            windows_at(x, np.array([bad]), 3, 3)
