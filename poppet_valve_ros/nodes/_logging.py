"""
Logging that keeps off the control loop's time: a throttle in front of the rclpy logger.

rclpy 7.1.6 finds the caller of every enabled log call with ``inspect.getframeinfo``
(which reads the caller's source file) *before* its own throttle filter decides. Measured
here: a call that the throttle then suppresses costs ~0.4 ms (p99 ~1 ms), and the first
log call of a process ~100 ms (``inspect.getmodule`` scans ``sys.modules`` once). In a
loop that answers a sample every 0.5 ms, a warning throttled by rclpy on every rejected
command was a stall in itself. So the nodes throttle before they call the logger
(:class:`Throttle`: a clock read when suppressed), and each node logs one line when it is
built, which pays the first call's scan at start-up instead of in the loop.
"""

import time


class Throttle:
    """
    Let a message through at most once per period; count what it held back.

    Parameters
    ----------
    period_s : float > 0
        Shortest time between two messages [s].

    Attributes
    ----------
    suppressed : int
        Messages held back since the last one let through.

    Examples
    --------
    >>> throttle = Throttle(60.0)
    >>> throttle.due(), throttle.due(), throttle.suppressed
    (True, False, 1)

    """

    def __init__(self, period_s):
        if not period_s > 0:
            raise ValueError('period_s=%r is not > 0 s' % (period_s,))
        self.period_s = float(period_s)
        self.suppressed = 0
        self._next = 0.0

    def due(self):
        """Tell whether a message may go out now (bool); if not, count it."""
        now = time.monotonic()
        if now < self._next:
            self.suppressed += 1
            return False
        self._next = now + self.period_s
        return True

    def note(self):
        """Return ``' (N more since the last)'`` for the messages held back, and reset."""
        held, self.suppressed = self.suppressed, 0
        return f' ({held} more since the last)' if held else ''
