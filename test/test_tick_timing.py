"""Tick gaps and tick progress (poppet_valve_ros.tick_timing), the log throttle of the nodes."""

import time

from poppet_valve_ros.nodes._logging import Throttle
from poppet_valve_ros.tick_timing import BIN_EDGES_S
from poppet_valve_ros.tick_timing import TickGaps
from poppet_valve_ros.tick_timing import TickProgress
import pytest


def test_gaps_count_max_and_percentiles_to_a_bin():
    gaps = TickGaps()
    t = 0.0
    for _ in range(999):                # 998 gaps of 0.5 ms, then one of 150 ms
        gaps.tick(t)
        t += 0.0005
    gaps.tick(t + 0.1495)
    assert gaps.count == 999
    assert gaps.max_s == pytest.approx(0.15)
    # 0.5 ms falls in the bin (0.398, 0.501] ms: a percentile is that bin's upper edge.
    assert 0.0005 <= gaps.percentile(50.0) <= 0.0005 * 1.26
    assert 0.0005 <= gaps.percentile(99.0) <= 0.0005 * 1.26
    assert gaps.percentile(100.0) == pytest.approx(0.15)
    summary = gaps.summary()
    assert summary['over_100ms'] == 1 and summary['over_10ms'] == 1
    assert summary['max_ms'] == pytest.approx(150.0)


def test_pause_starts_a_new_run_without_a_gap():
    gaps = TickGaps()
    gaps.tick(0.0)
    gaps.tick(0.001)
    gaps.pause()
    gaps.tick(10.0)                     # ten seconds later, after a pause: no gap
    gaps.tick(10.002)
    assert gaps.count == 2 and gaps.max_s == pytest.approx(0.002)


def test_no_gap_yet_and_beyond_the_last_bin():
    gaps = TickGaps()
    assert gaps.percentile(99.9) is None and gaps.summary()['max_ms'] is None
    gaps.tick(0.0)
    gaps.tick(BIN_EDGES_S[-1] * 3)      # beyond 10 s: the overflow bin, reported as max
    assert gaps.percentile(50.0) == pytest.approx(BIN_EDGES_S[-1] * 3)


def test_throttle_lets_one_through_per_period_and_counts_the_rest():
    throttle = Throttle(0.05)
    assert throttle.due()
    assert not throttle.due() and not throttle.due()
    assert throttle.note() == ' (2 more since the last)' and throttle.note() == ''
    time.sleep(0.06)
    assert throttle.due()
    with pytest.raises(ValueError, match='period_s'):
        Throttle(0.0)


def test_tick_progress_unwraps_the_wire_tick_and_ignores_old_ones():
    progress = TickProgress(stall_s=60.0)
    since = progress.mark()
    for tick in (65_530, 65_534, 2, 2, 65_535, 10):     # wraps at 2**16; a stale one
        progress.see(tick)
    assert progress.ticks == 16 and since == 0
    progress.check('a trial', since, max_ticks=16)      # within the budget: no error
    with pytest.raises(TimeoutError, match='not within 15 ticks of the valve'):
        progress.check('a trial', since, max_ticks=15)


def test_tick_progress_calls_ticks_that_stand_still_a_stall():
    # Long stall limits where a check follows at once (a loaded machine may pause there).
    progress = TickProgress(stall_s=3600.0)
    progress.see(100)
    since = progress.mark()
    progress.check('the supply', since, max_ticks=10)
    progress.stall_s = 0.05
    time.sleep(0.1)                                     # at least 0.1 s: beyond the limit
    progress.see(100)                                   # the same tick: no progress
    with pytest.raises(TimeoutError, match='the supply: the valve.s tick stood still'):
        progress.check('the supply', since, max_ticks=10)
    progress.stall_s = 3600.0
    progress.see(101)                                   # it moves again
    progress.check('the supply', since, max_ticks=10)
