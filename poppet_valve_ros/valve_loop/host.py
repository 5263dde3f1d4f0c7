"""
The host's side of valve-loop trials on one CAN bus: download, start, upload.

:class:`ValveLoopHost` drives one valve in valve-loop mode through a python-can bus the
caller owns: it keeps the valve engaged (VALVE_COMMAND ``VALVE_LOOP``, the watchdog's
keep-alive), follows its heartbeat (boot id, state), telemetry (VALVE_STATE and
VALVE_PRESSURE every ``telemetry_decimation`` ticks) and the regulator's SUPPLY_STATE,
and moves the blocks of :mod:`~poppet_valve_ros.valve_loop.blocks` over ISO-TP. Every
order waits for the valve's answer; a block lost on the way (an ISO-TP error, a CRC
mismatch, no answer in time) is sent or asked for again up to ``retries`` times, a
refusal is raised at once with its cause, and a reboot of the valve (a new boot id)
ends whatever was in flight: nothing meant for the old boot is ever applied. No ROS.
"""

import collections
import time

import can
from poppet_valve_ros.can_codec import FirmwareState
from poppet_valve_ros.can_codec import FrameDecodeError
from poppet_valve_ros.can_codec import ValveMode
from poppet_valve_ros.can_codec import ValveProtocol
from poppet_valve_ros.can_codec import wrap_tick
from poppet_valve_ros.errors import ValveCommError
from poppet_valve_ros.errors import ValveTimeoutError
from poppet_valve_ros.valve_loop import blocks
from poppet_valve_ros.valve_loop.link import IsoTpLink

#: Period of the VALVE_LOOP keep-alive [s] (well inside the valve's watchdog).
DEFAULT_KEEPALIVE_S = 0.04
#: Most frames :meth:`ValveLoopHost.pump` takes in a row before it looks at the keep-alive.
_DRAIN_LIMIT = 256
#: Longest wait for an answer of the valve [s].
DEFAULT_TIMEOUT_S = 5.0
#: Repeats of a download or upload after a lost block.
DEFAULT_RETRIES = 3
#: Longest single wait in ``bus.recv`` [s].
_RECV_S = 0.01


class TransferRefused(ValveCommError):
    """
    The valve refused a program or an order; nothing was applied.

    Attributes
    ----------
    cause : TransferCause
        The valve's reason.

    """

    def __init__(self, cause, reason):
        super().__init__(reason)
        self.cause = blocks.TransferCause(cause)


class ValveRebooted(ValveCommError):
    """The valve booted again while an order was in flight; the order is void."""


class HostStopped(ValveCommError):
    """The host was stopped while it waited (its owner shuts down)."""


class ValveLoopHost:
    """
    Host of one valve in valve-loop mode.

    Parameters
    ----------
    recv : callable
        ``recv(timeout_s)`` returns the next received ``can.Message`` or None (a bus's
        ``recv``, or a queue the owner of the bus fills); :meth:`for_bus` builds one.
    send : callable
        ``send(message)`` puts a ``can.Message`` on the bus.
    node_id : int
        Node id of the valve.
    supply_node_id : int or None
        Node id of its regulator (None: no regulator).
    keepalive_s : float
        Period of the VALVE_LOOP keep-alive while engaged [s].
    timeout_s : float
        Longest wait for each answer [s].
    retries : int
        Repeats of a lost download or upload.
    stop : threading.Event, optional
        When set, every wait ends at once with :class:`HostStopped`.

    Attributes
    ----------
    boot_id : int or None
        Boot id of the valve's newest heartbeat.
    state : FirmwareState or None
        State of the valve's newest heartbeat.
    position_m, upstream_pressure_pa, supply_pressure_pa : float or None
        Newest telemetry [m], [Pa] (absolute), [Pa] (absolute).
    pressures : collections.deque
        ``(tick, upstream_pressure_pa)`` of the newest telemetry samples.
    supply_states : int
        SUPPLY_STATE frames received.
    supply_setpoint_pa : float or None
        Setpoint sent to the regulator with every keep-alive [Pa] (absolute).
    stats : collections.Counter
        Frames, retries and rejects by cause.

    """

    def __init__(self, recv, send, node_id=1, supply_node_id=15, *,
                 keepalive_s=DEFAULT_KEEPALIVE_S, timeout_s=DEFAULT_TIMEOUT_S,
                 retries=DEFAULT_RETRIES, stop=None):
        self._recv, self._send = recv, send
        self._stop = stop
        self.protocol = ValveProtocol(node_id, supply_node_id=supply_node_id)
        self.node_id = node_id
        self.keepalive_s = float(keepalive_s)
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        tx, rx = blocks.transfer_ids(node_id)
        self.link = IsoTpLink(tx, rx, self._send_raw)
        self._transfer_rx = rx
        self.boot_id = None
        self.state = None
        self.position_m = None
        self.upstream_pressure_pa = None
        self.supply_pressure_pa = None
        self.last_tick = 0
        self.pressures = collections.deque(maxlen=64)
        self.supply_states = 0
        self.stats = collections.Counter()
        self.engaged = False
        self.supply_setpoint_pa = None
        self._statuses = collections.deque()
        self._logs = collections.deque()
        self._t_keepalive = 0.0
        self._boot_changes = 0
        self._rx_failed = False

    @classmethod
    def for_bus(cls, bus, node_id=1, supply_node_id=15, **kwargs):
        """Return a host reading and sending on ``bus`` itself (it owns the receiving)."""
        return cls(bus.recv, bus.send, node_id, supply_node_id, **kwargs)

    # -- frames ------------------------------------------------------------------------

    def _send_raw(self, arbitration_id, data):
        self._send(can.Message(arbitration_id=arbitration_id, data=data,
                               is_extended_id=False))
        self.stats['tx_frames'] += 1

    def _send_encoded(self, encoded):
        self._send_raw(*encoded)

    def on_frame(self, message, now):
        """Take one received frame (the owner of the bus calls this for every frame)."""
        if message.is_error_frame or message.is_remote_frame or message.is_extended_id:
            return
        if message.arbitration_id == self._transfer_rx:
            self.stats['transfer_frames'] += 1
            self.link.feed(message.arbitration_id, message.data)
            self._service_link()
            return
        try:
            frame = self.protocol.receive(message.arbitration_id, message.data, now)
        except FrameDecodeError as exc:
            self.stats['rx_' + exc.cause] += 1
            return
        name = frame.MESSAGE
        if name == 'NODE_HEARTBEAT' and frame.node_id == self.node_id:
            if self.boot_id is not None and frame.boot_id != self.boot_id:
                self._boot_changes += 1
                self.link.reset()            # whatever was in flight is void
                self._statuses.clear()
                self._logs.clear()
            self.boot_id, self.state = frame.boot_id, frame.state
        elif name == 'VALVE_STATE':
            self.position_m, self.last_tick = frame.position_m, frame.tick
        elif name == 'VALVE_PRESSURE':
            self.upstream_pressure_pa = frame.pressure_pa
            self.pressures.append((frame.tick, frame.pressure_pa))
        elif name == 'SUPPLY_STATE':
            self.supply_pressure_pa = frame.pressure_pa
            self.supply_states += 1

    def _service_link(self):
        for payload in self.link.process():
            kind = blocks.message_kind(payload)
            if kind is blocks.Kind.STATUS:
                try:
                    self._statuses.append(blocks.Status.decode(payload))
                except blocks.TransferError as exc:
                    self.stats['bad_status_' + exc.cause.name.lower()] += 1
            elif kind is blocks.Kind.LOG:
                self._logs.append(payload)
            else:
                self.stats['unexpected_messages'] += 1
        for cause in self.link.pop_errors():
            self.stats['transfer_error_' + cause.name.lower()] += 1
            # A reception broken under way; stray frames of it (FRAMING) are no new loss.
            if cause is not blocks.TransferCause.FRAMING:
                self._rx_failed = True

    def pump(self, duration_s):
        """Receive and act for ``duration_s`` [s]; keep the valve engaged meanwhile."""
        deadline = time.monotonic() + duration_s
        while True:
            now = time.monotonic()
            if self.engaged and now >= self._t_keepalive:
                self._keepalive(now)
            remaining = deadline - now
            message = self._recv(max(0.0, min(remaining, _RECV_S)))
            if message is not None:
                self.on_frame(message, time.monotonic())
                # Drain what is queued, a bounded number: a valve computing flat out sends
                # telemetry as fast as it is read, and the keep-alive must still go out.
                for _ in range(_DRAIN_LIMIT):
                    message = self._recv(0.0)
                    if message is None:
                        break
                    self.on_frame(message, time.monotonic())
            if self.link.busy:
                self._service_link()
            if remaining <= 0.0:
                return

    def _keepalive(self, now):
        self._t_keepalive = now + self.keepalive_s
        self._send_encoded(self.protocol.encode_command(0.0, ValveMode.VALVE_LOOP,
                                                        wrap_tick(self.last_tick)))
        if self.supply_setpoint_pa is not None:
            self._send_encoded(self.protocol.encode_supply_command(self.supply_setpoint_pa))

    def _wait(self, predicate, what, timeout_s=None):
        """Pump until ``predicate()`` is true; raise ValveTimeoutError after the timeout."""
        boot_changes = self._boot_changes
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        while True:
            result = predicate()
            if result:
                return result
            if self._stop is not None and self._stop.is_set():
                raise HostStopped('stopped while waiting for %s' % what)
            if self._boot_changes != boot_changes:
                raise ValveRebooted('the valve booted again (boot id %s) while waiting for '
                                    '%s' % (self.boot_id, what))
            if time.monotonic() > deadline:
                raise ValveTimeoutError('no %s from valve %d within %.1f s' % (
                    what, self.node_id, self.timeout_s if timeout_s is None else timeout_s))
            self.pump(0.002)

    def _status(self, codes, program_id=None, transfer_errors=False):
        """
        Return a predicate that takes the first status of ``codes`` (for ``program_id``).

        With ``transfer_errors`` a TRANSFER_ERROR status (the valve lost a frame of what it
        was receiving: the download) is taken too; otherwise it is counted and skipped.
        """
        def find():
            while self._statuses:
                status = self._statuses.popleft()
                if status.code in codes and (program_id is None
                                             or status.program_id == program_id):
                    return status
                if status.code is blocks.StatusCode.TRANSFER_ERROR:
                    self.stats['valve_transfer_errors'] += 1
                    if transfer_errors:
                        return status
                    continue
                self.stats['status_ignored'] += 1
            return None
        return find

    # -- orders ------------------------------------------------------------------------

    def wait_boot(self):
        """Wait for the valve's heartbeat; return its boot id."""
        return self._wait(lambda: self.boot_id is not None and self.state is not None
                          and self.state is not FirmwareState.BOOT, 'heartbeat') and \
            self.boot_id

    def engage(self):
        """Put the valve in valve-loop mode (state ACTIVE) and keep it there."""
        self.engaged = True
        self._keepalive(time.monotonic())
        self._wait(lambda: self.state is FirmwareState.ACTIVE, 'ACTIVE heartbeat')

    def disengage(self):
        """Leave valve-loop mode: DISABLE (the coil off), keep-alives stop."""
        self.engaged = False
        self.send_mode(ValveMode.DISABLE)
        self._wait(lambda: self.state is FirmwareState.READY, 'READY heartbeat')

    def send_mode(self, mode):
        """Send one VALVE_COMMAND of ``mode`` (DISABLE, RESET_FAULT, VALVE_LOOP)."""
        self._send_encoded(self.protocol.encode_command(0.0, mode, wrap_tick(self.last_tick)))

    def set_supply(self, setpoint_pa):
        """
        Give the regulator an absolute pressure setpoint [Pa], sent with every keep-alive.

        Cyclic, as a host sends a setpoint: the first frame of an E2E stream, and the first
        after a timeout, is not used by the receiver.
        """
        self.supply_setpoint_pa = float(setpoint_pa)
        self._send_encoded(self.protocol.encode_supply_command(self.supply_setpoint_pa))

    def download(self, program):
        """
        Send a program; return once the valve accepted it.

        Raises
        ------
        TransferRefused
            The valve refused the program (its cause); the valve's program is unchanged.
        ValveTimeoutError
            No acceptance after ``retries`` repeats.
        ValveRebooted
            The valve booted again meanwhile.

        """
        block = program.encode()
        for attempt in range(1 + self.retries):
            if attempt:
                self.stats['download_retries'] += 1
            self._statuses.clear()
            self.link.send(block)
            self._service_link()
            try:
                status = self._wait(self._status(
                    (blocks.StatusCode.PROGRAM_ACCEPTED, blocks.StatusCode.PROGRAM_REFUSED),
                    program.program_id, transfer_errors=True),
                    'answer to program %d' % program.program_id)
            except ValveTimeoutError:
                self.link.reset()
                continue
            if status.code is blocks.StatusCode.PROGRAM_ACCEPTED:
                return
            if status.code is blocks.StatusCode.TRANSFER_ERROR:
                self.link.abort_send()       # a frame was lost on the way: send again
                continue
            if status.cause is blocks.TransferCause.BAD_CRC:
                continue                     # corrupted on the way: send again
            raise TransferRefused(status.cause, 'valve %d refused program %d: %s' % (
                self.node_id, program.program_id, status.cause.name))
        raise ValveTimeoutError('program %d not accepted after %d attempts' % (
            program.program_id, 1 + self.retries))

    def _order(self, kind, program_id, ticks=0):
        self.link.send(blocks.Control(kind, program_id, self.boot_id, ticks).encode())
        self._service_link()

    def start(self, program_id):
        """
        Start the loaded program ``program_id``.

        A START or its answer lost on the way is sent again, up to ``retries`` times: the
        valve answers a START of the trial it already armed, ran or logged as it answered
        the first, and runs it once.

        Raises
        ------
        TransferRefused
            The valve refused (no such program, not engaged, busy, another boot).
        ValveTimeoutError
            No answer after the repeats.

        """
        self._statuses.clear()
        self._logs.clear()
        self._rx_failed = False
        for attempt in range(1 + self.retries):
            if attempt:
                self.stats['start_retries'] += 1
            self._order(blocks.Kind.START, program_id)
            try:
                status = self._wait(self._status((blocks.StatusCode.TRIAL_STARTED,
                                                  blocks.StatusCode.REFUSED), program_id),
                                    'answer to START %d' % program_id)
            except ValveTimeoutError:
                continue
            if status.code is not blocks.StatusCode.TRIAL_STARTED:
                raise TransferRefused(status.cause, 'valve %d refused START %d: %s' % (
                    self.node_id, program_id, status.cause.name))
            return
        raise ValveTimeoutError('no answer to START %d from valve %d after %d attempts' % (
            program_id, self.node_id, 1 + self.retries))

    def hold(self, ticks, timeout_s=None):
        """
        Return the valve's ``dP_init`` [Pa] once it held ``ticks`` ticks since its hold began.

        A lockstep valve runs the ticks still missing and parks, so that the trial a START
        then begins takes this ``dP_init``, and the ticks between two trials are the
        settle and ``ticks``, whatever the host's wall clock did. A lost answer is asked
        for again (a HOLD met is answered at once), up to ``retries`` times.

        Raises
        ------
        TransferRefused
            The valve refused (not engaged, no program ever loaded, another boot).
        ValveTimeoutError
            No answer after the repeats.

        """
        for attempt in range(1 + self.retries):
            self._statuses.clear()
            self._order(blocks.Kind.HOLD, 0, ticks)
            try:
                status = self._wait(self._status((blocks.StatusCode.HELD,
                                                  blocks.StatusCode.REFUSED), 0),
                                    'answer to HOLD', timeout_s)
            except ValveTimeoutError:
                self.stats['hold_timeouts'] += 1
                continue
            if status.code is not blocks.StatusCode.HELD:
                raise TransferRefused(status.cause, 'valve %d refused HOLD: %s' % (
                    self.node_id, status.cause.name))
            return status.dp_init_pa
        raise ValveTimeoutError('no answer to HOLD %d from valve %d after %d attempts' % (
            ticks, self.node_id, 1 + self.retries))

    def settle(self, tolerance_pa, time_s, timeout_s=None):
        """
        Return once the supply stayed within ``tolerance_pa`` of its setpoint for ``time_s``.

        A lockstep valve runs until then and parks, so the ticks a supply change takes are
        the valve's own, whatever the host's wall clock did. Returns the valve's time it
        took [s] (at most 65.535). Without an answer within ``timeout_s`` of the host (the
        constructor's) the SETTLE is sent again, until ``timeout_s`` of this call: the
        valve goes on with a SETTLE it is running and answers one it met (the supply
        within the tolerance since) at once, so a lost order or answer costs no tick.

        Raises
        ------
        TransferRefused
            The valve refused (not engaged, another boot).
        ValveTimeoutError
            The valve answered UNSETTLED (not within its limit), or no answer in time.

        """
        tolerance = int(round(tolerance_pa))
        if not 1 <= tolerance <= 0xFFFF or not 0.0 < time_s <= 65.535:
            raise ValueError('SETTLE takes a tolerance within [1, 65535] Pa and a time '
                             'within (0, 65.535] s, got %r Pa, %r s' % (tolerance_pa, time_s))
        self._statuses.clear()
        ms = max(1, int(round(time_s * 1e3)))
        answer = self._status((blocks.StatusCode.SETTLED, blocks.StatusCode.UNSETTLED,
                               blocks.StatusCode.REFUSED))
        total_s = self.timeout_s if timeout_s is None else float(timeout_s)
        deadline = time.monotonic() + total_s
        status = None
        while status is None:
            left = deadline - time.monotonic()
            if left <= 0.0:
                raise ValveTimeoutError('no answer to SETTLE from valve %d within %.1f s'
                                        % (self.node_id, total_s))
            self._order(blocks.Kind.SETTLE, tolerance, ms)
            try:
                status = self._wait(answer, 'answer to SETTLE', min(left, self.timeout_s))
            except ValveTimeoutError:
                self.stats['settle_repeats'] += 1
        if status.code is blocks.StatusCode.REFUSED:
            raise TransferRefused(status.cause, 'valve %d refused SETTLE: %s' % (
                self.node_id, status.cause.name))
        if status.code is blocks.StatusCode.UNSETTLED:
            raise ValveTimeoutError('the supply of valve %d did not settle within %.1f s of '
                                    'its clock' % (self.node_id, status.detail * 1e-3))
        return status.detail * 1e-3

    def wait_log(self, program_id, timeout_s=None):
        """
        Return the :class:`~poppet_valve_ros.valve_loop.blocks.TrialLog` of a started trial.

        A log lost or corrupted on the way is asked for again (UPLOAD) up to ``retries``
        times.

        Raises
        ------
        TransferRefused
            The trial was dropped before it ran (the valve left valve-loop mode).
        ValveTimeoutError
            No intact log after the repeats.

        """
        failures = 0
        while True:
            try:
                payload = self._wait(lambda: self._take_log(program_id),
                                     'log of program %d' % program_id, timeout_s)
            except (ValveTimeoutError, _LostBlock) as exc:
                failures += 1
                self.stats['upload_' + ('timeouts' if isinstance(exc, ValveTimeoutError)
                                        else 'losses')] += 1
                if failures > self.retries:
                    raise ValveTimeoutError('no intact log of program %d after %d attempts'
                                            % (program_id, failures)) from None
                self.link.reset()
                self._rx_failed = False
                self._order(blocks.Kind.UPLOAD, program_id)
                continue
            if isinstance(payload, blocks.Status):
                raise TransferRefused(payload.cause, 'valve %d dropped program %d: %s' % (
                    self.node_id, program_id, payload.cause.name))
            try:
                log = blocks.TrialLog.decode(payload)
            except blocks.TransferError as exc:
                self.stats['bad_log_' + exc.cause.name.lower()] += 1
                failures += 1
                if failures > self.retries:
                    raise
                self._rx_failed = False
                self._order(blocks.Kind.UPLOAD, program_id)
                continue
            if log.program_id == program_id and log.boot_id == self.boot_id:
                return log
            self.stats['stale_logs'] += 1

    def _take_log(self, program_id):
        while self._statuses:            # a START dropped before it ran
            status = self._statuses.popleft()
            if (status.code is blocks.StatusCode.REFUSED
                    and status.program_id == program_id):
                if status.cause is blocks.TransferCause.NO_LOG:
                    self.stats['upload_before_the_end'] += 1   # asked early: it comes
                    continue
                return status
        if self._logs:
            return self._logs.popleft()
        if self._rx_failed and not self.link.busy:
            self._rx_failed = False
            raise _LostBlock()
        return None


class _LostBlock(Exception):
    """A message from the valve was dropped by ISO-TP (lost or reordered frame)."""
