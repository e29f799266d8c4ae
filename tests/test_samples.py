"""Per-event figures in bounded memory (services/samples.py): a camera's edge runs for days."""

from __future__ import annotations

import pytest

from services.samples import Samples


def test_samples_keep_the_count_and_sum_of_all_and_only_the_latest_values() -> None:
    s = Samples(keep=4)
    assert not s and len(s) == 0 and s.last(3) == [] and s.values() == []
    for v in range(10):
        s.append(float(v))
    assert s and len(s) == 10 and s.total == 45.0
    assert s.values() == [6.0, 7.0, 8.0, 9.0]
    assert s.last(2) == [8.0, 9.0] and s.last(9) == [6.0, 7.0, 8.0, 9.0] and s.last(0) == []
    with pytest.raises(ValueError, match="at least 1"):
        Samples(keep=0)
