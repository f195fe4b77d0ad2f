import numpy as np
import pytest

from warpface.frames import parse_frame_spec, select_times


def test_frame_spec_forms():
    assert parse_frame_spec("0:40x2") == [(0.0, 40.0, 2.0)]
    assert parse_frame_spec("1,5,10:20") == [(1, 1, 1), (5, 5, 1), (10, 20, 1)]
    times = np.arange(0, 50, dtype=float)
    assert list(select_times(times, "0:10x5")) == [0, 5, 10]
    assert list(select_times(times, "3,7")) == [3, 7]
    assert len(select_times(times, None)) == 50


@pytest.mark.parametrize("bad", ["", "a:b", "5:1", "0:10x0", "1,,2", "abc", "0:nan", "2xq"])
def test_bad_frame_specs(bad):
    with pytest.raises(ValueError, match="frame spec"):
        parse_frame_spec(bad)
