"""
Gaps between consecutive control ticks of a loop: the stalls of a host, as a histogram.

A lockstep loop that stalls for longer than the valve's watchdog (0.2 s by default) loses
the valve to its safe state; a realtime loop that stalls misses ticks. :class:`TickGaps`
records the wall-clock gap between consecutive ticks of one loop, keeps the largest one
exactly and the rest in a logarithmic histogram (ten bins per decade from 10 us to 10 s),
from which percentiles are read to the resolution of a bin (a factor of 1.26).

It knows no ROS; the emulated firmware, the bridge and the controller each own one for the
ticks they handle.

:class:`TickProgress` measures a wait across processes in a lockstep valve's ticks instead
of wall time (the experiment's driver and the tests across processes), so that a slow
machine makes it longer, not failed; it unwraps the 16-bit tick of the CAN protocol.
"""

import bisect
import time

from poppet_valve_ros.can_codec.frames import tick_delta

#: Upper edges of the histogram bins [s]: ten per decade from 10 us to 10 s; a last bin
#: holds the gaps beyond.
BIN_EDGES_S = tuple(10.0 ** (-5.0 + i / 10.0) for i in range(61))


class TickGaps:
    """
    Wall-clock gaps between consecutive ticks of one loop [s].

    :meth:`tick` is called at each tick by one thread; :meth:`pause` (the loop stops on
    purpose: disabled, idle) makes the next tick start a new run, so the pause is not
    counted as a gap. :meth:`summary` may be called from another thread.

    Attributes
    ----------
    count : int
        Gaps recorded.
    max_s : float
        Largest gap [s] (0 before the first gap).

    Examples
    --------
    >>> gaps = TickGaps()
    >>> for t in (0.0, 0.001, 0.002, 0.052):
    ...     gaps.tick(t)
    >>> gaps.count, round(gaps.max_s, 3)
    (3, 0.05)

    """

    def __init__(self):
        self._last = None
        self._bins = [0] * (len(BIN_EDGES_S) + 1)
        self.count = 0
        self.max_s = 0.0

    def tick(self, now):
        """
        Record a tick.

        Parameters
        ----------
        now : float
            Wall-clock (monotonic) time of the tick [s].

        """
        last, self._last = self._last, now
        if last is None:
            return
        gap = now - last
        self.count += 1
        if gap > self.max_s:
            self.max_s = gap
        self._bins[bisect.bisect_left(BIN_EDGES_S, gap)] += 1

    def pause(self):
        """Forget the last tick: the next one starts a new run (no gap across a pause)."""
        self._last = None

    def percentile(self, q):
        """
        Return an upper bound of a percentile of the gaps [s] (None before any gap).

        Parameters
        ----------
        q : float within [0, 100]
            Percentile [%].

        Returns
        -------
        float or None
            Upper edge of the bin that holds the percentile, at most :attr:`max_s`.

        """
        bins, count = list(self._bins), self.count
        if count == 0:
            return None
        need = q / 100.0 * count
        seen = 0
        for index, n in enumerate(bins):
            seen += n
            if n and seen >= need:
                edge = BIN_EDGES_S[index] if index < len(BIN_EDGES_S) else self.max_s
                return min(edge, self.max_s)
        return self.max_s

    def longest(self, threshold_s):
        """
        Return how many gaps were longer than a threshold (to a bin's resolution).

        Parameters
        ----------
        threshold_s : float
            Threshold [s]; counted are the bins whose lower edge is at or above it.

        Returns
        -------
        int
            Number of gaps.

        """
        first = bisect.bisect_left(BIN_EDGES_S, threshold_s) + 1
        return sum(self._bins[first:])

    def summary(self):
        """
        Summarise the gaps.

        Returns
        -------
        dict
            ``count``, ``max_ms``, ``p99_ms``, ``p999_ms`` (None before the first gap) and
            ``over_10ms``, ``over_100ms`` (gaps longer than 10 ms and 100 ms).

        """
        def ms(seconds):
            return None if seconds is None else round(seconds * 1e3, 3)
        return {'count': self.count, 'max_ms': ms(self.max_s if self.count else None),
                'p99_ms': ms(self.percentile(99.0)), 'p999_ms': ms(self.percentile(99.9)),
                'over_10ms': self.longest(0.01), 'over_100ms': self.longest(0.1)}


class TickProgress:
    """
    How far a valve's control ticks advanced, and since when they stand still.

    A lockstep valve's ticks, and with them a trial or the supply's settling, advance only
    as fast as the processes around it answer: a wait across processes bounded in wall time
    fails on a slow machine what a fast one passes. This one is bounded in ticks. Feed it
    every 16-bit wire tick of the valve seen (:meth:`see`: a VALVE_STATE on the bus, the
    bridge's ``valve/tick`` diagnostic); :meth:`check` raises when the ticks stood still for
    ``stall_s`` of wall time (a process stopped answering: a stall) or advanced more than a
    budget since :meth:`mark` without the awaited event (it does not come, however fast the
    machine).

    Parameters
    ----------
    stall_s : float
        Longest wall time without a new tick [s].

    """

    def __init__(self, stall_s):
        self.stall_s = stall_s
        #: Ticks advanced since the first one seen (wire ticks unwrapped).
        self.ticks = 0
        self._wire = None
        self._moved = time.monotonic()

    def see(self, wire_tick):
        """Take one wire tick of the valve (an older or repeated one changes nothing)."""
        if self._wire is not None:
            step = tick_delta(wire_tick, self._wire)
            if step <= 0:
                return
            self.ticks += step
        self._wire = wire_tick
        self._moved = time.monotonic()

    def mark(self):
        """Start a wait: restart the stall clock; return :attr:`ticks` now."""
        self._moved = time.monotonic()
        return self.ticks

    def check(self, what, since, max_ticks):
        """
        Raise TimeoutError (saying ``what`` was awaited) on a stall or beyond the budget.

        ``since`` is the value :meth:`mark` returned when the wait began, ``max_ticks`` the
        ticks the awaited event may take at most.
        """
        stood = time.monotonic() - self._moved
        if stood > self.stall_s:
            raise TimeoutError(f'{what}: the valve\'s tick stood still for {stood:.1f} s '
                               f'(last tick seen {self._wire}): a stall')
        if self.ticks - since > max_ticks:
            raise TimeoutError(f'{what}: not within {max_ticks} ticks of the valve '
                               f'({self.ticks - since} passed)')
