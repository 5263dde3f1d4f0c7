"""
The bit time of a CAN bus, for an emulator that must not send faster than the bus carries.

A real bus serialises every frame: at ``bitrate`` a frame of n bits (stuffing included,
:func:`~poppet_valve_ros.can_codec.bus_budget.classic_frame_bits`) holds the bus for
n / bitrate seconds, and a node with a frame to send waits until the bus is free. A
python-can ``virtual`` or ``udp_multicast`` bus has no bit time: a lockstep run over it
goes as fast as the processes do, faster than the paper's valve on a 1 Mbit/s bus could.
:class:`BusTime` restores the bit time for one emulator: every frame it sends or receives
occupies the bus for its length in turn, and a send waits until the bus is free, so a
lockstep run never puts more bits on the bus per second than ``bitrate``. Frames between
other nodes that the emulator does not see are not counted (an emulator sees every frame of
a shared bus, and counts them too).
"""

import time

from poppet_valve_ros.can_codec.bus_budget import classic_frame_bits

#: A send waits only once the bus is booked this far ahead [s]: a sleep costs more than a
#: frame's time at 1 Mbit/s, so short waits are owed and paid together (the long-run rate
#: stays at or below the bit rate; at no time is the bus booked more than this ahead).
DEFAULT_SLACK_S = 0.002


class BusTime:
    """
    The time a CAN bus is booked until, and the waits that keep frames within its bit rate.

    Parameters
    ----------
    bitrate : float > 0
        Nominal bit rate [bit/s] (classic CAN).
    slack_s : float >= 0, optional
        Booking ahead of the clock allowed before a send waits [s].
    clock, sleep : callable, optional
        ``clock() -> s`` and ``sleep(s)`` (``time.monotonic``, ``time.sleep``).

    Attributes
    ----------
    busy_until : float
        Clock time until which the frames counted so far hold the bus [s].
    bits : int
        Bits of every frame counted.
    frames : int
        Frames counted.
    waited_s : float
        Time the sends waited for the bus [s].

    """

    def __init__(self, bitrate, slack_s=DEFAULT_SLACK_S, clock=time.monotonic,
                 sleep=time.sleep):
        if not bitrate > 0:
            raise ValueError('bit rate must be > 0 bit/s, got %r' % (bitrate,))
        self.bitrate = float(bitrate)
        self.slack_s = float(slack_s)
        self._clock, self._sleep = clock, sleep
        self.busy_until = 0.0
        self.bits = self.frames = 0
        self.waited_s = 0.0

    def _book(self, arbitration_id, data, now):
        bits = classic_frame_bits(arbitration_id, bytes(data))
        self.bits += bits
        self.frames += 1
        self.busy_until = max(self.busy_until, now) + bits / self.bitrate

    def before_send(self, arbitration_id, data):
        """Wait until the bus can take the frame (beyond the slack), then book it."""
        now = self._clock()
        ahead = self.busy_until - now
        if ahead > self.slack_s:
            self._sleep(ahead)
            self.waited_s += ahead
            now = self._clock()
        self._book(arbitration_id, data, now)

    def received(self, arbitration_id, data):
        """Book a frame another node sent (error and remote frames hold the bus too)."""
        self._book(arbitration_id, data, self._clock())

    def summary(self):
        """Return the counts: frames, bits, waited seconds (dict)."""
        return {'frames': self.frames, 'bits': self.bits, 'waited_s': self.waited_s}
