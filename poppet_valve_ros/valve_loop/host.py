"""
The host's side of valve-loop trials on one CAN bus: download, start, upload.

:class:`ValveLoopHost` drives one valve in valve-loop mode through a python-can bus the
caller owns: it keeps the valve engaged (VALVE_COMMAND ``VALVE_LOOP``, the watchdog's
keep-alive), follows its heartbeat (boot id, state), telemetry (VALVE_STATE and
VALVE_PRESSURE every ``telemetry_decimation`` ticks) and the regulator's SUPPLY_STATE,
and moves the blocks of :mod:`~poppet_valve_ros.valve_loop.blocks` over ISO-TP. Every
order waits for the valve's answer, ``timeout_s`` after the last sign of progress (a frame
of a transfer under way: a slow bus or a starved process is no loss). A frame lost on the
way (an ISO-TP error, a CRC mismatch, no answer in time) costs the segment it was in: the
program's segments the valve did not acknowledge are sent again, the log's segments the
host lacks are asked for again, until ``retries`` + 1 rounds in a row bring none. A
refusal is raised at once with its cause, and a reboot of the valve (a new boot id) ends
whatever was in flight: nothing meant for the old boot is ever applied. No ROS.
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
#: Most answers "no log yet" (the trial still runs) :meth:`ValveLoopHost.wait_log` takes.
_EARLY_LIMIT = 100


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
        Longest wait for each answer after the last progress of a transfer [s].
    retries : int
        Rounds in a row of segments sent again (a program's) or asked for again (a log's)
        that may bring none before the transfer fails.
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
        self._segments = collections.deque()
        self._t_keepalive = 0.0
        self._t_progress = 0.0
        self._boot_changes = 0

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
            if self._service_link() or self.link.busy:
                self._t_progress = now   # a message moved: whatever waits on it waits on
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
                self._segments.clear()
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
        """Run the link; queue the statuses and log segments received; count the rest."""
        taken = 0
        for payload in self.link.process():
            kind = blocks.message_kind(payload)
            if kind is blocks.Kind.STATUS:
                try:
                    self._statuses.append(blocks.Status.decode(payload))
                    taken += 1
                except blocks.TransferError as exc:
                    self.stats['bad_status_' + exc.cause.name.lower()] += 1
            elif kind is blocks.Kind.LOG_SEGMENT:
                self._segments.append(payload)
                taken += 1
            else:
                self.stats['unexpected_messages'] += 1
        for cause in self.link.pop_errors():
            # A reception broken under way (a lost segment is asked for again).
            self.stats['transfer_error_' + cause.name.lower()] += 1
        return taken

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
        """
        Pump until ``predicate()`` is true; return its value.

        Raises ValveTimeoutError once ``timeout_s`` (the constructor's) passed since the
        call and since the last progress of a transfer, whichever is later.
        """
        boot_changes = self._boot_changes
        wait_s = self.timeout_s if timeout_s is None else timeout_s
        start = time.monotonic()
        while True:
            result = predicate()
            if result:
                return result
            if self._stop is not None and self._stop.is_set():
                raise HostStopped('stopped while waiting for %s' % what)
            if self._boot_changes != boot_changes:
                raise ValveRebooted('the valve booted again (boot id %s) while waiting for '
                                    '%s' % (self.boot_id, what))
            if time.monotonic() > max(start, self._t_progress) + wait_s:
                raise ValveTimeoutError('no %s from valve %d within %.1f s' % (
                    what, self.node_id, wait_s))
            self.pump(0.002)

    def _status(self, codes, program_id=None):
        """Return a predicate that takes the first status of ``codes`` (for ``program_id``)."""
        def find():
            while self._statuses:
                status = self._statuses.popleft()
                if status.code in codes and (program_id is None
                                             or status.program_id == program_id):
                    return status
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

        Every segment goes out; the valve acknowledges each it took intact, and answers
        the program once it has all. Once the last segment sent is acknowledged, or none
        came within ``timeout_s`` of the last progress, those not acknowledged are sent
        again (the last alone when all were but the answer did not come: the valve
        answers again).

        Raises
        ------
        TransferRefused
            The valve refused the program (its cause); the valve's program is unchanged.
        ValveTimeoutError
            ``retries + 1`` rounds in a row brought no acknowledgement.
        ValveRebooted
            The valve booted again meanwhile.

        """
        messages = blocks.program_segments(program)
        program_id = program.program_id
        taken = set()
        sending = list(range(len(messages)))
        idle = 0
        self._statuses.clear()
        while True:
            for index in sending:
                self.link.send(messages[index])
            self._service_link()
            before = len(taken)
            try:
                status = self._wait(lambda: self._take_acknowledgements(
                    program_id, taken, sending[-1], len(messages)),
                    'answer to program %d' % program_id)
            except ValveTimeoutError:
                self.stats['download_timeouts'] += 1
                self.link.abort_send()   # what is still queued goes again, once
                status = True
            if status is not True:
                if status.code is blocks.StatusCode.PROGRAM_ACCEPTED:
                    return
                raise TransferRefused(status.cause, 'valve %d refused program %d: %s' % (
                    self.node_id, program_id, status.cause.name))
            idle = 0 if len(taken) > before else idle + 1
            if idle > self.retries:
                raise ValveTimeoutError(
                    'program %d not accepted by valve %d: %d of %d segments taken after %d '
                    'rounds without one' % (program_id, self.node_id, len(taken),
                                            len(messages), idle))
            sending = [i for i in range(len(messages)) if i not in taken] or [
                len(messages) - 1]
            self.stats['download_retries'] += 1
            self.stats['segments_resent'] += len(sending)

    def _take_acknowledgements(self, program_id, taken, last, count):
        """
        Take the valve's answers to a program's segments; tell what follows.

        Returns the program's answer, True once ``last`` (the last segment sent) was
        acknowledged while some are not, and None meanwhile.
        """
        round_over = False
        while self._statuses:
            status = self._statuses.popleft()
            if status.program_id != program_id:
                self.stats['status_ignored'] += 1
            elif status.code is blocks.StatusCode.SEGMENT_TAKEN:
                taken.add(status.detail)
                round_over = round_over or status.detail == last
            elif status.code in (blocks.StatusCode.PROGRAM_ACCEPTED,
                                 blocks.StatusCode.PROGRAM_REFUSED):
                return status
            else:
                self.stats['status_ignored'] += 1
        return True if round_over and len(taken) < count else None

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
        self._segments.clear()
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

        The valve sends every segment of the log at the trial's end, then LOG_SENT. Once
        every request is answered (or none came within ``timeout_s`` of the last progress)
        the segments still missing are asked for again, each by its own UPLOAD (the whole
        log while none arrived); a request answered "no log yet" (the trial still runs) is
        followed by the log at the trial's end.

        Raises
        ------
        TransferRefused
            The trial was dropped before it ran (the valve left valve-loop mode).
        ValveTimeoutError
            ``retries + 1`` rounds of requests in a row brought no new segment.

        """
        assembly = blocks.Assembly(program_id, self.boot_id)
        asked = {blocks.ALL_SEGMENTS}    # the valve's own send at the trial's end
        idle = early = 0
        what = 'log of program %d' % program_id
        while True:
            before, early_before = assembly.received, self.stats['upload_before_the_end']
            try:
                result = self._wait(lambda: self._take_log(assembly, asked), what, timeout_s)
            except ValveTimeoutError:
                self.stats['upload_timeouts'] += 1
                result = None
            if isinstance(result, blocks.TrialLog):
                return result
            if isinstance(result, blocks.Status):
                raise TransferRefused(result.cause, 'valve %d has no log of program %d: %s'
                                      % (self.node_id, program_id, result.cause.name))
            if self.stats['upload_before_the_end'] > early_before:
                early += 1               # the valve is there; its trial runs on
                if early > _EARLY_LIMIT:
                    raise ValveTimeoutError('the trial of program %d on valve %d did not '
                                            'end within %d requests' % (
                                                program_id, self.node_id, early))
            elif assembly.received > before:
                idle = 0
            else:
                idle += 1
                if idle > self.retries:
                    raise ValveTimeoutError(
                        'no intact log of program %d from valve %d: %d of %s segments after '
                        '%d rounds of requests without one' % (
                            program_id, self.node_id, assembly.received,
                            assembly.count if assembly.count is not None else '?', idle))
            missing = assembly.missing() or [blocks.ALL_SEGMENTS]
            self.stats['upload_rounds'] += 1
            self.stats['upload_requests'] += len(missing)
            asked.clear()
            asked.update(missing)
            for index in missing:
                self._order(blocks.Kind.UPLOAD, program_id, index)

    def _take_log(self, assembly, asked):
        """
        Take the statuses and segments received for ``assembly``; tell what follows.

        Returns the log once whole, a refusing status, True once every request in
        ``asked`` was answered and segments are missing, and None meanwhile.
        """
        while self._statuses:
            status = self._statuses.popleft()
            if status.program_id != assembly.program_id:
                self.stats['status_ignored'] += 1
            elif status.code is blocks.StatusCode.LOG_SENT:
                asked.discard(status.detail)
            elif status.code is blocks.StatusCode.REFUSED:
                if status.cause is not blocks.TransferCause.NO_LOG:
                    return status        # a START dropped before it ran
                self.stats['upload_before_the_end'] += 1   # asked early: it comes
                asked.clear()
                asked.add(blocks.ALL_SEGMENTS)
            else:
                self.stats['status_ignored'] += 1   # TRIAL_DONE, a repeated TRIAL_STARTED
        while self._segments:
            try:
                segment = blocks.Segment.decode(self._segments.popleft(),
                                                blocks.Kind.LOG_SEGMENT)
                if not assembly.add(segment):
                    self.stats['segments_repeated'] += 1
            except blocks.TransferError as exc:
                self.stats['bad_segment_' + exc.cause.name.lower()] += 1
        if assembly.complete:
            try:
                return blocks.TrialLog.decode(assembly.block())
            except blocks.TransferError as exc:   # every segment intact, the whole not
                self.stats['bad_log_' + exc.cause.name.lower()] += 1
                assembly.clear()
                return True
        return True if not asked else None
