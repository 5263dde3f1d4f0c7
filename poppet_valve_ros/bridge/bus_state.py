"""
CAN bus state of the bridge: active, warning, passive, bus-off or gone.

The states are those of ISO 11898-1 fault confinement, seen from the host, plus ``gone``:

- ``active``: error active (both error counters below 96), traffic flows.
- ``warning``: an error counter reached 96 (controller warning), or the host saw bus errors
  or send failures within the last ``error_hold`` seconds.
- ``passive``: an error counter reached 128 (error passive).
- ``bus_off``: the transmit error counter passed 255 (the controller left the bus); after
  ``bus_off_timeout`` seconds without a restart the bridge reopens the bus.
- ``gone``: no bus is open (it vanished, failed or could not be opened; the supervisor
  reopens it with backoff), or ``send_failure_limit`` sends in a row failed.

Inputs are Linux SocketCAN error frames (``linux/can/error.h``; python-can delivers them as
``is_error_frame`` messages whose ``arbitration_id`` holds the error class bits and whose
data holds the details), successful and failed sends, received frames and the
supervisor's open/lost events. Controllers that report a state (``CAN_ERR_CRTL``,
``CAN_ERR_BUSOFF``, the error counters of ``CAN_ERR_CNT``) set it; a reported warning or
passive state also decays to ``active`` after ``error_hold`` seconds without error frames
while traffic flows, since not every driver reports the way back. Interfaces without
error frames (virtual, udp_multicast) still show ``gone`` and the send failures.

Knows neither ROS nor the valve protocol; :class:`~poppet_valve_ros.bridge.core.BridgeCore`
and the node feed it.
"""

import threading

#: The states, from best to worst.
STATES = ('active', 'warning', 'passive', 'bus_off', 'gone')
#: Error class bits of an error frame's identifier (linux/can/error.h).
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CNT = 0x200
#: Controller status bits of data[1] with CAN_ERR_CRTL.
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40
#: Error counter thresholds of ISO 11898-1: warning, passive, bus-off (TEC only).
WARNING_LIMIT, PASSIVE_LIMIT, BUS_OFF_LIMIT = 96, 128, 256
#: Counted error classes (diagnostics keys).
ERROR_CLASSES = ('tx_timeout', 'lost_arbitration', 'controller', 'protocol', 'transceiver',
                 'no_ack', 'bus_off', 'bus_error', 'restarted', 'send_failure',
                 'recv_failure')
_CLASS_BITS = ((CAN_ERR_TX_TIMEOUT, 'tx_timeout'), (CAN_ERR_LOSTARB, 'lost_arbitration'),
               (CAN_ERR_CRTL, 'controller'), (CAN_ERR_PROT, 'protocol'),
               (CAN_ERR_TRX, 'transceiver'), (CAN_ERR_ACK, 'no_ack'),
               (CAN_ERR_BUSOFF, 'bus_off'), (CAN_ERR_BUSERROR, 'bus_error'),
               (CAN_ERR_RESTARTED, 'restarted'))


class BusStateMonitor:
    """
    The bus-state machine of one bus (thread-safe: reader and executor both feed it).

    Parameters
    ----------
    error_hold : float > 0
        Time a bus error or send failure keeps the state at least ``warning``, and a
        reported warning/passive state lasts without new error frames [s].
    bus_off_timeout : float > 0
        Bus-off lasting this long without a controller restart asks for a reopen [s].
    send_failure_limit : int >= 1
        Consecutive failed sends that declare the bus ``gone`` (the bridge reopens it).

    Attributes
    ----------
    counts : dict of str to int
        Error events by class (:data:`ERROR_CLASSES`).
    transitions : int
        State changes since construction.
    tx_errors, rx_errors : int or None
        Last error counters reported by the controller (``CAN_ERR_CNT``), None if never.

    """

    def __init__(self, error_hold=1.0, bus_off_timeout=0.5, send_failure_limit=10):
        if not (error_hold > 0 and bus_off_timeout > 0 and send_failure_limit >= 1):
            raise ValueError('need error_hold > 0 s, bus_off_timeout > 0 s and '
                             'send_failure_limit >= 1, got %r, %r, %r'
                             % (error_hold, bus_off_timeout, send_failure_limit))
        self.error_hold = float(error_hold)
        self.bus_off_timeout = float(bus_off_timeout)
        self.send_failure_limit = int(send_failure_limit)
        self._lock = threading.Lock()
        self._state = 'gone'
        self._reported = 'active'       # what the controller last reported
        self._reported_at = None
        self._host_error_at = None      # last host-side error (send failure, bus error)
        self._bus_off_at = None
        self._send_failures = 0
        self.counts = dict.fromkeys(ERROR_CLASSES, 0)
        self.transitions = 0
        self.tx_errors = self.rx_errors = None

    @property
    def state(self):
        """Get the current state, one of :data:`STATES` (str)."""
        return self._state

    def _set(self, state):
        if state != self._state:
            self._state = state
            self.transitions += 1

    def _evaluate(self, now):
        """Combine the reported state and the recent host errors (lock held)."""
        if self._state == 'gone':
            return
        reported = self._reported
        if reported in ('warning', 'passive') and self._reported_at is not None \
                and now - self._reported_at > self.error_hold:
            reported = self._reported = 'active'
        if reported == 'bus_off':
            self._set('bus_off')
            return
        host = self._host_error_at is not None and now - self._host_error_at <= self.error_hold
        if reported == 'active' and host:
            reported = 'warning'
        self._set(reported)

    # -- events ------------------------------------------------------------------------

    def opened(self, now):
        """Record that a (re)opened bus is in use: a fresh controller is error active."""
        with self._lock:
            self._reported, self._reported_at = 'active', None
            self._host_error_at = self._bus_off_at = None
            self._send_failures = 0
            self._set('active')

    def gone(self):
        """Record that no bus is open (vanished, failed to open, or closed)."""
        with self._lock:
            self._set('gone')

    def on_error_frame(self, arbitration_id, data, now):
        """
        Record one error frame.

        Parameters
        ----------
        arbitration_id : int
            Error class bits (``can_id & CAN_ERR_MASK``).
        data : bytes-like
            Error details (8 bytes on Linux; shorter data is tolerated).
        now : float
            Monotonic time [s].

        """
        data = bytes(data) + bytes(8)
        with self._lock:
            for bit, name in _CLASS_BITS:
                if arbitration_id & bit:
                    self.counts[name] += 1
            if self._state == 'gone':
                return
            level = None
            if arbitration_id & CAN_ERR_CNT:
                self.tx_errors, self.rx_errors = data[6], data[7]
                worst = max(data[6], data[7])
                level = ('passive' if worst >= PASSIVE_LIMIT else
                         'warning' if worst >= WARNING_LIMIT else 'active')
            if arbitration_id & CAN_ERR_CRTL:
                status = data[1]
                if status & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
                    level = 'passive'
                elif status & (CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING):
                    level = 'passive' if level == 'passive' else 'warning'
                elif status & CAN_ERR_CRTL_ACTIVE:
                    level = 'active'
            if arbitration_id & CAN_ERR_RESTARTED:
                level = 'active'
                self._bus_off_at = None
            if arbitration_id & CAN_ERR_BUSOFF:
                level = 'bus_off'
                if self._bus_off_at is None:
                    self._bus_off_at = now
            if arbitration_id & (CAN_ERR_PROT | CAN_ERR_BUSERROR | CAN_ERR_ACK |
                                 CAN_ERR_TX_TIMEOUT | CAN_ERR_TRX):
                self._host_error_at = now
            if level is not None:
                self._reported, self._reported_at = level, now
            self._evaluate(now)

    def on_send(self, ok, now):
        """
        Record one send attempt.

        Parameters
        ----------
        ok : bool
            Whether ``bus.send`` succeeded.
        now : float
            Monotonic time [s].

        Returns
        -------
        bool
            True when this failure completes ``send_failure_limit`` in a row: the caller
            should declare the bus lost (reopen it).

        """
        with self._lock:
            if ok:
                self._send_failures = 0
                if self._reported == 'bus_off':   # the controller is back on the bus
                    self._reported, self._bus_off_at = 'active', None
                self._evaluate(now)
                return False
            self.counts['send_failure'] += 1
            self._send_failures += 1
            self._host_error_at = now
            self._evaluate(now)
            return self._send_failures == self.send_failure_limit

    def on_recv_failure(self, now):
        """Record a failed ``bus.recv`` (the supervisor then declares the bus lost)."""
        with self._lock:
            self.counts['recv_failure'] += 1
            self._host_error_at = now

    def on_traffic(self, now):
        """Record a received data frame: re-evaluates timed-out warnings."""
        with self._lock:
            self._evaluate(now)

    def poll(self, now):
        """
        Re-evaluate the timed rules.

        ``now`` is the monotonic time [s].

        Returns
        -------
        bool
            True when bus-off has lasted ``bus_off_timeout``: the caller should reopen the
            bus (asked once per bus-off).

        """
        with self._lock:
            self._evaluate(now)
            if self._state == 'bus_off' and self._bus_off_at is not None \
                    and now - self._bus_off_at >= self.bus_off_timeout:
                self._bus_off_at = None
                return True
            return False

    def snapshot(self):
        """Return the state, transitions, error counters and counts (dict)."""
        with self._lock:
            out = {'state': self._state, 'transitions': self.transitions,
                   'tx_error_counter': self.tx_errors, 'rx_error_counter': self.rx_errors}
            out.update(('errors %s' % k, v) for k, v in self.counts.items() if v)
            return out
