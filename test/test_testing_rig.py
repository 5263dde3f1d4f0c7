"""The test rig's own parts that the tests across processes rely on (no ROS, no CAN)."""

import time

from poppet_valve_ros.testing.rig import TickProgress
import pytest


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
