"""
Bus supervisor: opens a python-can bus, notices when it vanishes, reopens with backoff.

States (:attr:`BusSupervisor.state`): ``closed`` (not opened yet or closed on purpose),
``open`` (a bus is in use), ``gone`` (the bus failed or could not be opened; the next
attempt is due after the current backoff). The backoff starts at ``backoff_initial``,
doubles after every failed attempt or every bus that failed before it delivered a frame, up
to ``backoff_max``, and returns to ``backoff_initial`` once a reopened bus delivers a frame
(:meth:`BusSupervisor.mark_healthy`), so a bus that opens but fails at once is not retried
in a hot loop.
"""

import threading
import time

import can


class BusGone(can.CanOperationError):
    """No bus is open (it vanished and is being reopened): nothing was sent."""


#: Exceptions that mean the bus is unusable: python-can's own tree plus what backends raise
#: on a closed socket or device (OSError, ValueError on a closed file descriptor).
BUS_FAILURES = (can.CanError, OSError, ValueError, AttributeError)


class BusSupervisor:
    """
    Owner of the python-can bus of the bridge.

    Parameters
    ----------
    factory : callable
        ``factory() -> can.BusABC``; e.g. ``lambda: can.Bus(interface=..., channel=...)``.
    backoff_initial : float > 0
        First reopen delay [s].
    backoff_max : float >= backoff_initial
        Largest reopen delay [s].
    log : callable, optional
        ``log(level, text)`` with level ``'info'``, ``'warn'`` or ``'error'``.
    clock : callable, optional
        Monotonic clock [s] (default :func:`time.monotonic`).

    Attributes
    ----------
    reconnects : int
        Buses opened successfully after a failure.
    open_failures : int
        Attempts to open that raised.
    bus_failures : int
        Open buses that failed (vanished).
    last_error : str or None
        Text of the last failure.

    """

    def __init__(self, factory, backoff_initial, backoff_max, log=None, clock=time.monotonic):
        if not 0 < backoff_initial <= backoff_max:
            raise ValueError('backoff must satisfy 0 < initial (%r) <= max (%r) [s]'
                             % (backoff_initial, backoff_max))
        self._factory = factory
        self.backoff_initial = float(backoff_initial)
        self.backoff_max = float(backoff_max)
        self._log = log or (lambda level, text: None)
        self._clock = clock
        self._lock = threading.Lock()
        self._bus = None
        self._backoff = self.backoff_initial
        self._next_attempt = 0.0
        self._failed_before = False
        self._healthy = False
        self.state = 'closed'
        self.reconnects = 0
        self.open_failures = 0
        self.bus_failures = 0
        self.last_error = None

    @property
    def bus(self):
        """Get the open bus, or None (can.BusABC)."""
        return self._bus

    @property
    def backoff(self):
        """Delay before the next attempt after a failure [s] (float)."""
        return self._backoff

    def seconds_to_next_attempt(self):
        """Return the time until the next open attempt is due [s] (0 if due or open)."""
        if self._bus is not None:
            return 0.0
        return max(0.0, self._next_attempt - self._clock())

    def ensure_open(self):
        """
        Return the open bus, opening one if an attempt is due.

        Returns
        -------
        can.BusABC or None
            The bus, or None if it is not open (attempt failed or not due yet).

        """
        if self._bus is not None:
            return self._bus
        if self._clock() < self._next_attempt:
            return None
        try:
            bus = self._factory()
        except Exception as exc:  # any backend error while opening: retry later
            self.open_failures += 1
            self._fail('cannot open the CAN bus: %s: %s' % (type(exc).__name__, exc))
            return None
        with self._lock:
            self._bus = bus
            self.state = 'open'
            self._healthy = False
        if self._failed_before:
            self.reconnects += 1
            self._log('info', 'CAN bus reopened (reconnect %d)' % self.reconnects)
        return bus

    def mark_healthy(self):
        """Tell that the open bus delivered a frame: the backoff returns to its start."""
        if not self._healthy:
            self._healthy = True
            self._backoff = self.backoff_initial

    def lost(self, exc):
        """
        Declare the open bus failed: shut it down and schedule a reopen after the backoff.

        Parameters
        ----------
        exc : BaseException or str
            What failed (for the log and diagnostics).

        """
        with self._lock:
            bus, self._bus = self._bus, None
        if bus is None:
            return
        self.bus_failures += 1
        _shutdown_quietly(bus)
        self._fail('CAN bus failed: %s' % (exc,))

    def _fail(self, text):
        self.last_error = text
        self._failed_before = True
        self.state = 'gone'
        delay = self._backoff
        self._next_attempt = self._clock() + delay
        self._backoff = min(self._backoff * 2.0, self.backoff_max)
        self._log('warn', '%s; reopening in %.3g s' % (text, delay))

    def send(self, msg):
        """
        Send one frame on the open bus.

        Parameters
        ----------
        msg : can.Message
            Frame.

        Raises
        ------
        BusGone
            If no bus is open.
        can.CanError
            As raised by the backend.

        """
        bus = self._bus
        if bus is None:
            raise BusGone('no CAN bus open (%s)' % self.state)
        bus.send(msg)

    def close(self):
        """Shut the bus down for good (safe to call twice)."""
        with self._lock:
            bus, self._bus = self._bus, None
        self.state = 'closed'
        if bus is not None:
            _shutdown_quietly(bus)


def _shutdown_quietly(bus):
    try:
        bus.shutdown()
    except Exception:  # a vanished bus may fail to shut down; it is dropped anyway
        pass
