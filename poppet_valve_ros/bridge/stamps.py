"""Receive stamps of valve samples and the map from a sample's stamp back to its tick."""

import collections
import threading

#: Nanoseconds per second.
NS_PER_S = 1_000_000_000


def frame_stamp_ns(frame_timestamp, clock_ns, max_skew_s=1.0):
    """
    Return the stamp of a received frame [ns]: its python-can timestamp if plausible.

    python-can stamps a received frame in seconds since the epoch (socketcan: kernel
    receive time; virtual and udp_multicast: time of the send). The stamp is that time
    when it lies within ``max_skew_s`` of the node clock at receive (a system clock on the
    same host), else the node clock at receive (e.g. ``use_sim_time``, or an interface
    that stamps on another clock).

    Parameters
    ----------
    frame_timestamp : float or None
        ``can.Message.timestamp`` [s since the epoch].
    clock_ns : int
        Node clock at receive [ns].
    max_skew_s : float, optional
        Largest accepted difference between the two [s] (default 1).

    Returns
    -------
    int
        Stamp [ns].

    """
    if frame_timestamp:
        stamp = int(frame_timestamp * NS_PER_S)
        if abs(stamp - clock_ns) <= max_skew_s * NS_PER_S:
            return stamp
    return int(clock_ns)


class StampTickMap:
    """
    Bounded map from the stamp of a published valve sample to its tick, thread-safe.

    The reader thread adds every published VALVE_STATE (:meth:`add`); the command callback
    looks up the stamp a command carries (:meth:`lookup`). Stamps are made strictly increasing
    (a stamp not above the previous one becomes previous + 1 ns), so each is unique.

    Parameters
    ----------
    size : int >= 1, optional
        Number of recent samples kept (default 64); older stamps are unknown.

    """

    def __init__(self, size=64):
        if size < 1:
            raise ValueError('size=%r is not >= 1' % (size,))
        self._size = int(size)
        self._lock = threading.Lock()
        self._entries = collections.OrderedDict()
        self._last_stamp = None

    def add(self, stamp_ns, tick, received):
        """
        Record one sample and return its unique stamp.

        Parameters
        ----------
        stamp_ns : int
            Proposed stamp [ns].
        tick : int within [0, 65535]
            Tick of the sample.
        received : float
            Monotonic receive time [s].

        Returns
        -------
        int
            The stamp to publish [ns] (``stamp_ns``, or previous + 1 if not above it).

        """
        with self._lock:
            if self._last_stamp is not None and stamp_ns <= self._last_stamp:
                stamp_ns = self._last_stamp + 1
            self._last_stamp = stamp_ns
            self._entries[stamp_ns] = (tick, received)
            while len(self._entries) > self._size:
                self._entries.popitem(last=False)
            return stamp_ns

    def lookup(self, stamp_ns):
        """
        Find the tick and receive time of a sample by its stamp.

        Parameters
        ----------
        stamp_ns : int
            Stamp [ns] of a published sample.

        Returns
        -------
        tuple of (int, float) or None
            (tick, monotonic receive time [s]), None if unknown or forgotten.

        """
        with self._lock:
            return self._entries.get(stamp_ns)

    def newest(self):
        """Return (stamp_ns, tick, received) of the newest sample, or None (tuple)."""
        with self._lock:
            if not self._entries:
                return None
            stamp, (tick, received) = next(reversed(self._entries.items()))
            return stamp, tick, received

    def refresh(self, tick, received, min_age):
        """
        Renew the receive time of the newest sample if it is of ``tick`` and old enough.

        Parameters
        ----------
        tick : int within [0, 65535]
            Tick of the re-sent sample.
        received : float
            Monotonic receive time of the re-sent frame [s].
        min_age : float
            Renew only if the sample was received more than this before ``received`` [s].

        Returns
        -------
        int or None
            The stamp of that sample [ns], None if the newest sample is of another tick or
            younger than ``min_age``.

        """
        with self._lock:
            if not self._entries:
                return None
            stamp, (newest_tick, first) = next(reversed(self._entries.items()))
            if newest_tick != tick or received - first <= min_age:
                return None
            self._entries[stamp] = (tick, received)
            return stamp

    def clear(self):
        """Forget every sample (e.g. after the valve rebooted: old ticks mean nothing)."""
        with self._lock:
            self._entries.clear()

    def __len__(self):
        """Return the number of samples kept."""
        with self._lock:
            return len(self._entries)
