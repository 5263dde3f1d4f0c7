"""
The bridge between the valve CAN frames and ROS samples and commands, without ROS.

Threads. :meth:`BridgeCore.on_frame` and :meth:`BridgeCore.poll` run in the reader thread
only; :meth:`BridgeCore.command`, :meth:`BridgeCore.mode_frame` and
:meth:`BridgeCore.supply_frame` in the executor thread only. Each side has its own
:class:`~poppet_valve_ros.can_codec.ValveProtocol` (the codec is not thread-safe: receive
checkers on one side, send counters on the other); what they share (the stamp map, the
counters) is locked.

Command convention. A command answers a published VALVE_STATE sample, named by the sample's
stamp. It is rejected (never sent), with a cause counted in :attr:`BridgeCore.cmd_rejected`:
``bad_message`` (no current), ``not_finite`` (NaN or infinite current), ``unknown_stamp``
(not the stamp of one of the last ``stamp_map_size`` samples), ``late`` (the sample was
received more than ``command_deadline`` ago), ``superseded`` (a command for this tick or a
newer one was already sent: the newest command wins, one command per tick),
``out_of_range`` (outside the DBC range of ``current_setpoint``), ``inactive`` (the node
is not active: lifecycle), ``bus_gone`` and ``send_error`` (counted by the caller when the
bus refuses it).

Valve status. :meth:`BridgeCore.status` sums up what a controller must act on (liveness,
firmware state and fault, bus state) and the cumulative counts that make a trial invalid:
samples lost on the bus (VALVE_STATE tick steps beyond one) and commands too late to send
(``late``) or rejected as stale by the firmware (heartbeat counter ``rx_stale``).
"""

import dataclasses
import math
import typing

from poppet_valve_ros.bridge.bus_state import BusStateMonitor
from poppet_valve_ros.bridge.liveness import NodeLiveness
from poppet_valve_ros.bridge.stamps import StampTickMap
from poppet_valve_ros.bridge.stats import Counters
from poppet_valve_ros.bridge.stats import LatencyStats
from poppet_valve_ros.bridge.velocity import VelocityFilter
from poppet_valve_ros.can_codec import Emergency
from poppet_valve_ros.can_codec import FirmwareState
from poppet_valve_ros.can_codec import FrameDecodeError
from poppet_valve_ros.can_codec import FrameEncodeError
from poppet_valve_ros.can_codec import Heartbeat
from poppet_valve_ros.can_codec import SupplyState
from poppet_valve_ros.can_codec import tick_delta
from poppet_valve_ros.can_codec import ValveFlow
from poppet_valve_ros.can_codec import ValveMode
from poppet_valve_ros.can_codec import ValvePressure
from poppet_valve_ros.can_codec import ValveProtocol
from poppet_valve_ros.can_codec import ValveState
from poppet_valve_ros.can_codec.errors import DECODE_CAUSES
from poppet_valve_ros.tick_timing import TickGaps

#: Causes of a rejected received frame beyond the codec's :data:`DECODE_CAUSES`:
#: ``not_newer`` a VALID sample whose tick is not newer than the last published one;
#: ``remote_frame`` a remote (RTR) frame; ``error_frame`` a CAN error frame;
#: ``internal_error`` a frame whose handling raised (a bug; logged, the reader goes on).
RX_CAUSES = DECODE_CAUSES + ('not_newer', 'remote_frame', 'error_frame', 'internal_error')
#: VALID frames in a row, each one tick after the other but behind the tick held, that make
#: the bridge follow them again (counted in ``BridgeCore.tick_resyncs``): the held tick was
#: not the valve's but a forged or glitched frame's (1 in 4096 random frames passes CRC and
#: counter), which would otherwise mute the valve until its tick caught up.
RESYNC_FRAMES = 3
#: Causes of a rejected command (see the module docstring).
COMMAND_CAUSES = ('bad_message', 'not_finite', 'unknown_stamp', 'late', 'superseded',
                  'out_of_range', 'inactive', 'bus_gone', 'send_error')
#: Causes of a rejected supply setpoint.
SETPOINT_CAUSES = ('not_finite', 'out_of_range', 'no_regulator', 'inactive', 'bus_gone',
                   'send_error')


@dataclasses.dataclass(frozen=True)
class BridgeConfig:
    """
    Settings of :class:`BridgeCore` (the ROS parameters of the same names).

    Attributes
    ----------
    node_id : int within [1, 15]
        Valve node id.
    supply_node_id : int within [1, 15] or None
        Regulator node id; None: no regulator.
    state_timeout : float > 0
        E2E NO_DATA timeout of VALVE_STATE, VALVE_PRESSURE and VALVE_FLOW [s].
    valve_lost_timeout : float > 0
        Heartbeat silence after which a node is lost [s].
    command_deadline : float > 0
        Largest age of the answered sample at send time [s].
    tick_rate : float > 0
        Firmware control tick rate, for the velocity [Hz].
    velocity_cutoff : float > 0
        Velocity low-pass cutoff [Hz].
    stamp_map_size : int >= 1
        Recent samples whose stamps commands may name.
    dbc_path : str or None
        Protocol DBC (None: the package's).
    error_hold, bus_off_timeout : float > 0
        Bus-state timing [s] (:class:`~poppet_valve_ros.bridge.bus_state.BusStateMonitor`).
    send_failure_limit : int >= 1
        Failed sends in a row that declare the bus gone.
    telemetry : bool
        VALVE_STATE is telemetry, every n-th tick (valve-loop mode): the ticks between two
        samples are not lost samples.

    """

    node_id: int = 1
    supply_node_id: typing.Optional[int] = 15
    state_timeout: float = 0.5
    valve_lost_timeout: float = 0.35
    command_deadline: float = 0.05
    tick_rate: float = 16_000.0
    velocity_cutoff: float = 1_000.0
    stamp_map_size: int = 64
    dbc_path: typing.Optional[str] = None
    error_hold: float = 1.0
    bus_off_timeout: float = 0.5
    send_failure_limit: int = 10
    telemetry: bool = False


@dataclasses.dataclass(frozen=True)
class ValveStatus:
    """
    What a controller must know of the valve and the bus (``valve/status``).

    Attributes
    ----------
    level : str
        ``'ok'``, ``'warn'`` (not heard yet, bus degraded) or ``'error'`` (lost, fault,
        watchdog safe state, bus off or gone).
    message : str
        One line saying why.
    liveness : str
        ``'unknown'``, ``'alive'`` or ``'lost'`` (heartbeats).
    firmware_state : str
        Last heartbeat's state name (``'UNKNOWN'`` before the first).
    fault_code : str
        Last heartbeat's fault code name.
    boot_id : int
        Last heartbeat's boot id (-1 before the first).
    reboots : int
        Changes of boot id seen.
    bus_state : str
        :data:`~poppet_valve_ros.bridge.bus_state.STATES`.
    lost_samples : int
        VALVE_STATE samples missing in the tick sequence since start, plus those received
        but skipped for a newer one (:attr:`BridgeCore.skipped_samples`): samples the
        controller never saw.
    late_commands : int
        Commands not sent because their sample was older than the deadline.
    stale_commands : int
        Commands the firmware rejected as stale (its heartbeat counter).
    watchdog_trips : int
        Firmware watchdog trips (its heartbeat counter).

    """

    level: str
    message: str
    liveness: str
    firmware_state: str
    fault_code: str
    boot_id: int
    reboots: int
    bus_state: str
    lost_samples: int
    late_commands: int
    stale_commands: int
    watchdog_trips: int

    def key(self):
        """Return the fields whose change is published at once (tuple)."""
        return (self.level, self.liveness, self.firmware_state, self.fault_code, self.boot_id,
                self.bus_state, self.lost_samples, self.late_commands, self.stale_commands,
                self.watchdog_trips)


@dataclasses.dataclass(frozen=True, slots=True)
class ValveSample:
    """A new VALVE_STATE sample: stamp [ns], tick, position [m], velocity [m/s], current [A]."""

    stamp_ns: int
    tick: int
    position_m: float
    velocity_mps: float
    current_a: float
    frame: ValveState


@dataclasses.dataclass(frozen=True, slots=True)
class PressureSample:
    """A new VALVE_PRESSURE sample: stamp [ns], tick, absolute upstream pressure [Pa]."""

    stamp_ns: int
    tick: int
    pressure_pa: float


@dataclasses.dataclass(frozen=True, slots=True)
class FlowSample:
    """A new VALVE_FLOW sample: stamp [ns], tick, mass flow through the valve [kg/s]."""

    stamp_ns: int
    tick: int
    mass_flow_kg_s: float


@dataclasses.dataclass(frozen=True, slots=True)
class SupplySample:
    """A new SUPPLY_STATE sample: stamp [ns], absolute supply pressure and setpoint [Pa]."""

    stamp_ns: int
    pressure_pa: float
    setpoint_pa: float


@dataclasses.dataclass(frozen=True, slots=True)
class Event:
    """Something to log: level ``'info'``, ``'warn'`` or ``'error'`` and a text."""

    level: str
    text: str


class CommandRejected(ValueError):
    """
    A command or setpoint was not sent; ``cause`` says why, the message quotes the value.

    Parameters
    ----------
    cause : str
        One of :data:`COMMAND_CAUSES` or :data:`SETPOINT_CAUSES`.
    reason : str
        Explanation.

    """

    def __init__(self, cause, reason):
        super().__init__(reason)
        self.cause = cause


class BridgeCore:
    """
    Frame-to-sample and command-to-frame logic of one valve and its regulator.

    Parameters
    ----------
    config : BridgeConfig
        Settings.

    """

    def __init__(self, config):
        self.config = config
        timeouts = dict.fromkeys(('VALVE_STATE', 'VALVE_PRESSURE', 'VALVE_FLOW'),
                                 config.state_timeout)
        self._rx = ValveProtocol(config.node_id, config.dbc_path,
                                 supply_node_id=config.supply_node_id, e2e_timeouts_s=timeouts)
        self._tx = ValveProtocol(config.node_id, config.dbc_path,
                                 supply_node_id=config.supply_node_id)
        signal = self._tx.database.get_message_by_name('VALVE_COMMAND').get_signal_by_name(
            'current_setpoint')
        #: Range of the current setpoint in the DBC [A].
        self._current_range = (float(signal.minimum), float(signal.maximum))
        self.command_deadline = config.command_deadline
        self.rx_frames = Counters()
        self.tx_frames = Counters()
        self.rx_rejected = Counters(RX_CAUSES)
        self.cmd_rejected = Counters(COMMAND_CAUSES)
        self.setpoint_rejected = Counters(SETPOINT_CAUSES)
        self.bus_errors = Counters(('recv', 'send', 'error_frame'))
        self.bus_state = BusStateMonitor(config.error_hold, config.bus_off_timeout,
                                         config.send_failure_limit)
        #: VALVE_STATE samples missing in the tick sequence (reader thread).
        self.lost_samples = 0
        #: Re-sent VALVE_STATE samples of an unanswered tick published again (reader thread).
        self.resent_samples = 0
        #: VALVE_STATE samples received but not published because a newer one was already
        #: queued behind them (the reader caught up after a stall; reader thread).
        self.skipped_samples = 0
        self.latency = LatencyStats()
        #: Gaps between consecutive VALVE_STATE samples received (reader thread) and
        #: between consecutive commands sent (executor thread) [s]: the host's stalls.
        self.state_gaps = TickGaps()
        self.command_gaps = TickGaps()
        self.stamps = StampTickMap(config.stamp_map_size)
        self.velocity = VelocityFilter(config.tick_rate, config.velocity_cutoff)
        self.valve = NodeLiveness(config.valve_lost_timeout)
        self.supply = None if config.supply_node_id is None \
            else NodeLiveness(config.valve_lost_timeout)
        self.last_emergency = {}
        self.last_state = None
        self.mode = ValveMode.DISABLE
        self._pending_mode = None
        # An explicit ENABLE after a watchdog trip: re-arm DISABLE until the trip clears.
        self._rearming = False
        self._answered_tick = None      # (boot generation, tick) of the newest command sent
        self._reanswer = None           # (generation, tick) whose command was lost: answer again
        self._answered_at = 0.0         # monotonic time the newest command was sent [s]
        #: Answered samples re-sent because the firmware still waited for them
        #: ``command_deadline`` after the command (it was lost), each answered once more.
        self.reanswered_samples = 0
        self._generation = 0            # + 1 at each valve reboot (reader thread)
        self._state_tick = None
        self._pressure = _SampleStream(step=1)
        self._flow = _SampleStream(step=None)
        self._no_data = []
        #: Times a stream followed the valve again after a forged tick (reader thread).
        self.tick_resyncs = 0
        self._behind = _TickResync()

    @property
    def rx_protocol(self):
        """Codec of the reader thread (its checkers hold the E2E states)."""
        return self._rx

    # -- reader thread -----------------------------------------------------------------

    def on_frame(self, arbitration_id, data, now, stamp_ns, *, is_extended_id=False,
                 is_remote_frame=False, is_error_frame=False):
        """
        Judge one received frame.

        Parameters
        ----------
        arbitration_id, data
            As for :meth:`~poppet_valve_ros.can_codec.protocol.ValveProtocol.decode`.
        now : float
            Monotonic receive time [s].
        stamp_ns : int
            Receive stamp for ROS headers [ns] (see :func:`~stamps.frame_stamp_ns`).
        is_extended_id, is_remote_frame, is_error_frame : bool, optional
            python-can flags of the frame.

        Returns
        -------
        ValveSample, PressureSample, FlowSample, SupplySample, Event or None
            What to publish or log; None for a rejected frame (counted by cause) or one
            that only updates state (heartbeat).

        """
        if is_error_frame:
            self.rx_rejected.inc('error_frame')
            self.bus_errors.inc('error_frame')
            self.bus_state.on_error_frame(arbitration_id, data, now)
            return None
        if is_remote_frame:
            self.rx_rejected.inc('remote_frame')
            return None
        try:
            frame = self._rx.receive(arbitration_id, data, now, is_extended_id=is_extended_id)
        except FrameDecodeError as exc:
            self.rx_rejected.inc(exc.cause)
            return None
        self.rx_frames.inc(frame.MESSAGE)
        if isinstance(frame, ValveState):
            return self._on_state(frame, now, stamp_ns)
        if isinstance(frame, (ValvePressure, ValveFlow)):
            pressure = isinstance(frame, ValvePressure)
            stream = self._pressure if pressure else self._flow
            stamp_ns, resynced = stream.take(frame.tick, stamp_ns)
            if stamp_ns is None:
                self.rx_rejected.inc('not_newer')
                return None
            self.tick_resyncs += resynced
            if pressure:
                return PressureSample(stamp_ns, frame.tick, frame.pressure_pa)
            return FlowSample(stamp_ns, frame.tick, frame.mass_flow_kg_s)
        if isinstance(frame, SupplyState):
            return SupplySample(stamp_ns, frame.pressure_pa, frame.setpoint_pa)
        if isinstance(frame, Heartbeat):
            return self._on_heartbeat(frame, now)
        if isinstance(frame, Emergency):
            self.last_emergency[frame.node_id] = frame
            code = getattr(frame.error_code, 'name', '0x%04x' % frame.error_code)
            return Event('warn' if frame.error_code else 'info',
                         'EMCY from node %d: %s (register 0x%02x, tick %d, info %d)'
                         % (frame.node_id, code, frame.error_register, frame.error_tick,
                            frame.error_info))
        return None  # a host frame echoed on the bus (another host?): valid, not ours

    def _on_state(self, frame, now, stamp_ns):
        step = None
        if self._state_tick is not None:
            step = tick_delta(frame.tick, self._state_tick)
            if step == 0:
                resent = self._resent(frame, now)
                if resent is not None:
                    return resent
            if step <= 0 and not self._behind.resync(frame.tick):
                self.rx_rejected.inc('not_newer')
                return None
            if step <= 0:          # the tick held was a forgery or a glitch: back in line
                self.tick_resyncs += 1
                step = 1
                self.stamps.clear()
            self._behind.reset()
            if not self.config.telemetry:
                self.lost_samples += step - 1
        self._state_tick = frame.tick
        self.last_state = frame
        self.state_gaps.tick(now)
        if self._rearming:
            if not frame.watchdog_tripped:
                self._rearming = False
            elif self._pending_mode is None and self.mode is ValveMode.ENABLE:
                # The DISABLE sent did not reach the firmware in time (a lockstep answer
                # that came after an idle tick is stale): send it again.
                self._pending_mode = ValveMode.DISABLE
        velocity = self.velocity.update(frame.position_m, step)
        stamp_ns = self.stamps.add(stamp_ns, frame.tick, now)
        return ValveSample(stamp_ns, frame.tick, frame.position_m, velocity, frame.current_a,
                           frame)

    def _resent(self, frame, now):
        """
        Handle a VALVE_STATE of the tick held that no command answered yet: a re-send.

        A lockstep firmware re-sends a sample it waits for (every ``retry_s``): the answer
        was lost, or refused here as late. Once the first copy is past the command deadline
        (any answer to it still on its way would be refused as late), the sample goes out
        again under its first stamp with a fresh receive time, so the controller answers it
        again (a repeated stamp: the same command) and a command in time is sent. Returns
        None (no re-send: ``not_newer``) if the tick is not the newest sample's or its first
        copy is younger than the deadline. A tick already answered is re-sent too once its
        command went out more than ``command_deadline`` before (an answer that old is
        useless anyway): that command was lost, and the controller's new answer may go out
        (:attr:`reanswered_samples`). A command that was only slow then arrives twice; the
        firmware refuses the second as stale (counted), which costs nothing.
        """
        key = (self._generation, frame.tick)
        answered = self._answered_tick is not None and self._answered_tick == key
        if answered and now - self._answered_at <= self.command_deadline:
            return None             # the command may still be on its way
        stamp = self.stamps.refresh(frame.tick, now,
                                    0.0 if answered else self.command_deadline)
        if stamp is None:
            return None
        if answered:
            # Answered, yet the firmware still waits for it: the command was lost on its
            # way (a datagram bus drops frames under load, a receiver can overrun). Without
            # a new answer the lockstep loop would stall for good.
            self._reanswer = key
            self.reanswered_samples += 1
        self.resent_samples += 1
        self.last_state = frame
        return ValveSample(stamp, frame.tick, frame.position_m, self.velocity.value,
                           frame.current_a, frame)

    def _on_heartbeat(self, frame, now):
        monitor = self.valve if frame.node_id == self.config.node_id else self.supply
        what = monitor.on_heartbeat(frame, now)
        name = 'valve %d' % frame.node_id if monitor is self.valve \
            else 'regulator %d' % frame.node_id
        if what == 'rebooted' and monitor is self.valve:
            # Ticks restart with the firmware: forget them, so new samples are not "old"
            # and the newest answered tick of the old boot does not supersede new ones; and
            # a rebooted valve is never re-enabled by commands that were meant for the old
            # boot: DISABLE until the next explicit ENABLE (valve/enable).
            self._generation += 1
            self._state_tick = None
            self._pressure.tick = self._flow.tick = None
            self.stamps.clear()
            self.velocity.reset()
            self.mode = ValveMode.DISABLE
            self._rearming = False
        if what is None:
            return None
        state = FirmwareState(frame.state).name
        level = 'warn' if what == 'rebooted' else 'info'
        note = '; commands DISABLE until valve/enable' \
            if what == 'rebooted' and monitor is self.valve else ''
        return Event(level, '%s heartbeat %s: state %s, boot_id %d%s'
                     % (name, what, state, frame.boot_id, note))

    def poll(self, now):
        """
        Run the timeouts: E2E NO_DATA and heartbeat loss.

        ``now`` is the monotonic time [s].

        Returns
        -------
        list of Event
            Nodes declared lost by this call.

        """
        self._no_data = self._rx.check_timeouts(now)
        events = []
        for name, monitor in (('valve', self.valve), ('regulator', self.supply)):
            if monitor is not None and monitor.check(now):
                events.append(Event('error', '%s lost: no heartbeat for %.3g s (limit %.3g s)'
                                    % (name, monitor.age(now), monitor.timeout)))
        return events

    def status(self, now):
        """
        Sum up the valve and the bus for a controller.

        ``now`` is the monotonic time [s].

        Returns
        -------
        ValveStatus
            Level, reason and counts (class docstring).

        """
        valve, bus = self.valve, self.bus_state.state
        beat, last = valve.heartbeat, self.last_state
        state = 'UNKNOWN' if beat is None else _name(FirmwareState, beat.state)
        fault = 'NO_ERROR' if beat is None \
            else getattr(beat.fault_code, 'name', str(beat.fault_code))
        errors, warnings = [], []
        if valve.status == 'lost':
            errors.append('valve lost: no heartbeat for %.3g s' % valve.age(now))
        elif valve.status == 'unknown':
            warnings.append('no valve heartbeat yet')
        if state == 'FAULT' or (last is not None and last.fault):
            errors.append('valve fault %s' % fault)
        if state == 'SAFE' or (last is not None and last.watchdog_tripped):
            errors.append('valve in watchdog safe state')
        if bus in ('bus_off', 'gone'):
            errors.append('CAN bus %s' % bus)
        elif bus != 'active':
            warnings.append('CAN bus error %s' % bus)
        level = 'error' if errors else 'warn' if warnings else 'ok'
        return ValveStatus(
            level, '; '.join(errors + warnings) or 'valve alive, bus active', valve.status,
            state, fault, -1 if beat is None else beat.boot_id, valve.reboots, bus,
            self.lost_samples + self.skipped_samples, self.cmd_rejected['late'],
            valve.diag.get('rx_stale', 0), valve.diag.get('watchdog_trips', 0))

    # -- executor thread ---------------------------------------------------------------

    def command(self, stamp_ns, current_a, now):
        """
        Turn a current command into a VALVE_COMMAND frame, or reject it.

        Parameters
        ----------
        stamp_ns : int
            Stamp of the sample answered [ns].
        current_a : float
            Coil current [A].
        now : float
            Monotonic time [s].

        Returns
        -------
        tuple of (int, bytes, int, float)
            Arbitration id, data, tick answered and age of the sample [s].

        Raises
        ------
        CommandRejected
            With a cause of :data:`COMMAND_CAUSES` (counted here).

        """
        try:
            if not isinstance(current_a, float) or not math.isfinite(current_a):
                raise CommandRejected('not_finite', 'current %r A is not finite' % (current_a,))
            entry = self.stamps.lookup(stamp_ns)
            if entry is None:
                raise CommandRejected('unknown_stamp', 'stamp %d ns is not one of the last %d '
                                      'valve/state samples' % (stamp_ns,
                                                               self.config.stamp_map_size))
            return self._frame_for(entry[0], entry[1], current_a, now)
        except CommandRejected as exc:
            self.cmd_rejected.inc(exc.cause)
            raise

    def _frame_for(self, tick, received, current_a, now):
        # The value first: a current outside the DBC range is out_of_range however fresh
        # (encode_command would say so too, but only after the age check below).
        low, high = self._current_range
        if not low <= current_a <= high:
            raise CommandRejected('out_of_range', 'current %.6g A is outside the DBC range '
                                  '[%.6g, %.6g] A' % (current_a, low, high))
        age = now - received
        if age > self.command_deadline:
            raise CommandRejected('late', 'sample of tick %d is %.3g ms old, deadline %.3g ms'
                                  % (tick, age * 1e3, self.command_deadline * 1e3))
        generation = self._generation
        answered = self._answered_tick
        if answered is not None and answered[0] == generation and \
                tick_delta(tick, answered[1]) <= 0:
            if self._reanswer != (generation, tick):
                raise CommandRejected('superseded', 'tick %d already answered (newest '
                                      'answered %d)' % (tick, answered[1]))
            self._reanswer = None       # the one answer again that a lost command needs
        mode = self.mode
        if self._pending_mode is not None:
            mode, current_a = self._pending_mode, 0.0
        try:
            arbitration_id, data = self._tx.encode_command(current_a, mode, tick)
        except FrameEncodeError as exc:
            raise CommandRejected('out_of_range' if exc.cause == 'out_of_range'
                                  else 'not_finite', str(exc)) from None
        self._pending_mode = None
        self._answered_tick = (generation, tick)
        self._answered_at = now
        self.command_gaps.tick(now)
        return arbitration_id, data, tick, age

    def request_mode(self, mode):
        """
        Set the mode of the commands: ENABLE or DISABLE (kept), RESET_FAULT (one frame).

        ENABLE after a watchdog trip (last VALVE_STATE ``watchdog_tripped``) first sends a
        DISABLE frame: the firmware re-enables only on an ENABLE that follows a DISABLE. It
        is sent again with each command while the valve's states still report the trip (a
        DISABLE that arrived stale was lost), and never without such a request.
        One-shot modes (DISABLE arming, RESET_FAULT) go with a current of 0 A on the next
        frame, sent by :meth:`mode_frame` or riding on the next command.

        Parameters
        ----------
        mode : poppet_valve_ros.can_codec.ValveMode
            Requested mode.

        """
        mode = ValveMode(mode)
        if mode is ValveMode.RESET_FAULT:
            self._pending_mode = mode
            return
        self.mode = mode
        state = self.last_state
        self._rearming = False
        if mode is ValveMode.ENABLE and state is not None and state.watchdog_tripped:
            self._pending_mode = ValveMode.DISABLE
            self._rearming = True
        elif mode is ValveMode.DISABLE:
            self._pending_mode = ValveMode.DISABLE

    def mode_frame(self, now):
        """
        Send a pending one-shot mode now, answering the newest sample if still unanswered.

        ``now`` is the monotonic time [s].

        Returns
        -------
        tuple of (int, bytes, int, float) or None
            As :meth:`command`; None if nothing is pending or no fresh unanswered sample
            exists (the mode then rides on the next command).

        """
        newest = self.stamps.newest()
        if self._pending_mode is None or newest is None:
            return None
        try:
            return self._frame_for(newest[1], newest[2], 0.0, now)
        except CommandRejected:
            return None

    def supply_frame(self, setpoint_pa):
        """
        Turn an absolute supply setpoint into a SUPPLY_COMMAND frame, or reject it.

        Parameters
        ----------
        setpoint_pa : float
            Absolute pressure setpoint [Pa].

        Returns
        -------
        tuple of (int, bytes)
            Arbitration id and data.

        Raises
        ------
        CommandRejected
            With a cause of :data:`SETPOINT_CAUSES` (counted here).

        """
        try:
            if self.config.supply_node_id is None:
                raise CommandRejected('no_regulator', 'no regulator node (supply_node_id 0)')
            if not isinstance(setpoint_pa, float) or not math.isfinite(setpoint_pa):
                raise CommandRejected('not_finite', 'setpoint %r Pa is not finite'
                                      % (setpoint_pa,))
            try:
                return self._tx.encode_supply_command(setpoint_pa)
            except FrameEncodeError as exc:
                raise CommandRejected('out_of_range', str(exc)) from None
        except CommandRejected as exc:
            self.setpoint_rejected.inc(exc.cause)
            raise

    # -- diagnostics -------------------------------------------------------------------

    def diagnostics(self, now):
        """
        Collect the figures of the bridge.

        ``now`` is the monotonic time [s].

        Returns
        -------
        dict of str to dict
            Sections ``frames``, ``rejected``, ``commands``, ``bus errors``, ``bus state``,
            ``e2e``, ``latency``, ``tick gaps``, ``valve``, ``regulator``: each a dict of
            str to a plain value.

        """
        e2e = {}
        for name, node in self._rx.streams:
            if name in ('VALVE_COMMAND', 'SUPPLY_COMMAND'):
                continue
            checker = self._rx.checker(name, node)
            e2e['%s/%d status' % (name, node)] = checker.status.name
            e2e['%s/%d lost_frames' % (name, node)] = checker.lost_frames
            for status, count in checker.counts.items():
                if count:
                    e2e['%s/%d %s' % (name, node, status.name)] = count
        latency = self.latency.summary()
        valve = self._liveness_section(self.valve, now)
        state = self.last_state
        if state is not None:
            valve.update(tick=state.tick, enabled=state.enabled, saturated=state.saturated,
                         watchdog_tripped=state.watchdog_tripped, fault=state.fault)
        valve['command mode'] = self.mode.name
        valve['lost samples'] = self.lost_samples
        valve['skipped samples'] = self.skipped_samples
        valve['resent samples'] = self.resent_samples
        valve['re-answered samples'] = self.reanswered_samples
        valve['tick resyncs'] = self.tick_resyncs
        emcy = self.last_emergency.get(self.config.node_id)
        if emcy is not None:
            valve['last emcy'] = getattr(emcy.error_code, 'name', emcy.error_code)
        return {
            'frames': dict({'in %s' % k: v for k, v in self.rx_frames.snapshot().items()},
                           **{'out %s' % k: v for k, v in self.tx_frames.snapshot().items()}),
            'rejected': self.rx_rejected.snapshot(),
            'commands': dict({'rejected %s' % k: v
                              for k, v in self.cmd_rejected.snapshot().items()},
                             **{'setpoint rejected %s' % k: v
                                for k, v in self.setpoint_rejected.snapshot().items()}),
            'bus errors': self.bus_errors.snapshot(),
            'bus state': self.bus_state.snapshot(),
            'e2e': e2e,
            'latency': {'count': latency['count'],
                        'median_us': _us(latency['median_s']),
                        'p99_us': _us(latency['p99_s']), 'max_us': _us(latency['max_s'])},
            'tick gaps': dict(
                {'state %s' % k: v for k, v in self.state_gaps.summary().items()},
                **{'command %s' % k: v for k, v in self.command_gaps.summary().items()}),
            'valve': valve,
            'regulator': self._liveness_section(self.supply, now),
        }

    @staticmethod
    def _liveness_section(monitor, now):
        if monitor is None:
            return {'liveness': 'not served'}
        section = {'liveness': monitor.status, 'losses': monitor.losses,
                   'reboots': monitor.reboots}
        beat = monitor.heartbeat
        if beat is not None:
            section.update({'firmware state': FirmwareState(beat.state).name,
                            'boot_id': beat.boot_id,
                            'fault_code': getattr(beat.fault_code, 'name', beat.fault_code),
                            'heartbeat age_s': round(monitor.age(now), 4)})
            section.update({'firmware %s' % k: v for k, v in sorted(monitor.diag.items())})
        return section


class _TickResync:
    """
    Counts VALID frames behind the held tick that continue each other (one stream).

    ``step``: the ticks between two frames of the stream (None: any number, a stream on a
    cycle of its own).
    """

    def __init__(self, step=1):
        self.step = step
        self.reset()

    def reset(self):
        self._run, self._last = 0, None

    def resync(self, tick):
        """Record a frame behind the held tick; True once RESYNC_FRAMES continue."""
        delta = None if self._last is None else tick_delta(tick, self._last)
        if delta is not None and (delta == self.step if self.step else delta > 0):
            self._run += 1
        else:
            self._run = 1
        self._last = tick
        return self._run >= RESYNC_FRAMES


class _SampleStream:
    """
    A telemetry stream of ticks (VALVE_PRESSURE, VALVE_FLOW): newer ticks only, stamps rising.

    A frame at or behind the newest tick is refused, unless ``RESYNC_FRAMES`` of them
    continue each other (the held tick was a forgery or a glitch: the stream follows the
    valve again).
    """

    def __init__(self, step):
        self.tick = None
        self._stamp = None
        self._behind = _TickResync(step)

    def take(self, tick, stamp_ns):
        """Return ``(stamp_ns, resynced)``: the stamp to publish (None: refused), 0 or 1."""
        resynced = 0
        if self.tick is not None and tick_delta(tick, self.tick) <= 0:
            if not self._behind.resync(tick):
                return None, 0
            resynced = 1
        self._behind.reset()
        self.tick = tick
        if self._stamp is not None and stamp_ns <= self._stamp:
            stamp_ns = self._stamp + 1
        self._stamp = stamp_ns
        return stamp_ns, resynced


def _name(enum_type, value):
    try:
        return enum_type(value).name
    except ValueError:
        return str(value)


def _us(seconds):
    return None if seconds is None else round(seconds * 1e6, 1)
