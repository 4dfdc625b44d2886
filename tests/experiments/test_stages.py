"""The run's time-and-memory table: per-stage peaks, the total row, and the report section."""

import sys

import numpy as np
import pytest

from btfbench.experiments.stages import StageClock, StageTime, peak_rss_bytes, reset_peak_rss, stage_table

linux_peaks = pytest.mark.skipif(not sys.platform.startswith("linux") or not reset_peak_rss(),
                                 reason="per-stage peaks need Linux's resettable VmHWM")


def test_stage_table_sums_steps_and_adds_a_total_row():
    times = [StageTime("fit", "a", 2.0, 1 << 30), StageTime("score", "a", 0.5, 2 << 30),
             StageTime("fit", "b", 3.0, 3 << 30)]
    df = stage_table(times, total_seconds=9.0)
    assert list(df["stage"]) == ["fit", "score", "total"]
    assert list(df["steps"]) == [2, 1, 3]
    assert df["seconds"].tolist() == pytest.approx([5.0, 0.5, 9.0])
    assert df["peak_gib"].tolist() == pytest.approx([3.0, 2.0, 3.0])
    assert stage_table(times)["seconds"].iloc[-1] == pytest.approx(5.5)  # no wall time: the sum


@linux_peaks
def test_each_stage_reports_its_own_peak_not_the_process_maximum():
    clock = StageClock()
    with clock.stage("big"):
        block = np.ones(64 << 20, np.uint8)  # 64 MiB touched
        del block
    with clock.stage("small"):
        pass
    big, small = clock.times
    assert clock.per_stage
    assert big.peak_bytes - small.peak_bytes > 48 << 20
    assert small.peak_bytes <= peak_rss_bytes() + (8 << 20)


def test_a_stage_that_raises_is_still_timed():
    clock = StageClock()
    with pytest.raises(KeyError), clock.stage("fit", "broken"):
        raise KeyError("x")
    assert [(t.stage, t.item) for t in clock.times] == [("fit", "broken")]
