"""
Firmware of the emulated valve: state machine, tick loop and protocol behind one CAN bus.

:class:`ValveFirmware` owns a :class:`~poppet_valve_ros.valve_model.valve.SimulatedValve`
(poppet, coil and the regulator/tank supply) and a
:class:`~poppet_valve_ros.can_codec.protocol.ValveProtocol`, and takes its ``can.BusABC``
from the caller (the one hardware seam; ``valve_sim`` builds it with ``can.Bus``). It knows
no ROS. Everything runs in the caller's thread: ``bus.recv(timeout)`` is the only wait, no
python-can ``Notifier`` is used (a Notifier hand-off to another thread costs ~90 us here).

State machine (NODE_HEARTBEAT ``state``)::

    BOOT --(first heartbeat sent)--> READY
    READY  --ENABLE--> ACTIVE                 coil driven by the command
    ACTIVE --DISABLE or RESET_FAULT--> READY
    ACTIVE --no valid command for watchdog_s--> SAFE     EMCY WATCHDOG
    SAFE   --DISABLE or RESET_FAULT--> READY             EMCY NO_ERROR (error cleared)
    (boot)                                               EMCY NO_ERROR (primes E2E)
    any    --position or current beyond its limit--> FAULT   EMCY POSITION_LIMIT/OVER_CURRENT
    FAULT  --RESET_FAULT--> READY                        EMCY NO_ERROR

ENABLE in SAFE or FAULT is ignored, so a stream of ENABLE commands resumed after an outage
never restarts the coil by itself (DBC comment of VALVE_COMMAND ``mode``). Outside ACTIVE
the coil gets ``safe_current_a`` (0 A by default).

Timing rules.

- Lockstep: the sample of tick k (VALVE_PRESSURE, then VALVE_STATE) is sent, the firmware waits
  for the VALVE_COMMAND naming tick k, applies it for one tick (zero-order hold) and
  advances the physics. A sample left unanswered for ``retry_s`` is sent again with new E2E
  counters (a receiver does not use the first frame after start or timeout, E2E INITIAL);
  each further resend of it waits twice as long, up to ``RETRY_MAX_S`` (40 ms).
  While not ACTIVE the firmware does not wait forever: it advances with the safe current
  after ``1 / idle_rate_hz`` of wall clock (default min(rate, 1 kHz)), or at once when the
  host answers, so pressures keep evolving and the host sees fresh states; a command then
  may name a tick of the last ``IDLE_ACCEPT_S`` (0.1 s) of idle pace, so that a host slower
  than the idle pace still gets its DISABLE, ENABLE or RESET_FAULT through (a command for
  an older tick than the newest sets the mode only; the next tick gets the safe current).
  ACTIVE ticks advance only when answered, and a command naming any other tick than the
  newest is rejected as stale.
- Realtime: the physics advances one tick every ``1 / rate_hz`` of wall clock, whatever the
  host does; the newest valid command is held. A command is accepted if it names a tick
  at most ``max_age_ticks`` older than the newest sample sent and not older than the command
  held; otherwise it is rejected as stale. A tick late by more than a period is skipped and
  counted as an overrun (as a timer interrupt would), never caught up in a burst; the
  periods it skipped are counted too (``missed_ticks``), so that the ticks run and missed
  add up to the wall time.
- Watchdog, both modes: ACTIVE with no valid command for ``watchdog_s`` of wall clock ->
  SAFE (default 0.2 s lockstep, 0.05 s realtime). The command E2E stream times out after the
  same time, so the first command after such a gap is E2E INITIAL and not used.
- NODE_HEARTBEAT of the valve and of the regulator every 100 ms of wall clock (DBC
  GenMsgCycleTime); the multiplexed counter advances by one per heartbeat.
- SUPPLY_STATE every 10 ms (DBC GenMsgCycleTime): of wall clock in realtime, of simulated
  time in lockstep (every ``round(0.01 * rate_hz)`` ticks), so a lockstep trace is the same
  frame sequence for a seed and the supply pressure is sampled on the simulation's clock;
  in lockstep also after 100 ms of wall clock without one (the simulation idling).
- VALVE_FLOW, the rig's mass-flow sensor, every 10 ms of simulated time (DBC
  GenMsgCycleTime: every ``round(0.01 * rate_hz)`` ticks), in every mode, before the
  tick's VALVE_PRESSURE and VALVE_STATE. In valve-loop mode a trial's log keeps the
  sensor's reading of every tick besides (the valve reads it each tick).

Receive rules: a frame whose node id (the low 7 bits of the identifier) is neither the
valve's nor the regulator's is ignored silently; so are extended identifiers and frames at
identifiers this node transmits (udp_multicast loops every datagram back to its sender, so
they are taken as its own echo). Any other identifier of its node ids that it does not
receive counts as ``rx_unknown_id``; every rejected frame is counted by cause
(:data:`~poppet_valve_ros.can_codec.frames.DIAG_COUNTER_OF_CAUSE`, plus ``rx_stale`` and
``rx_out_of_range`` for a supply setpoint the regulator cannot apply). Bus errors (send
failures, ``can.CanError`` on receive) are counted, retried and never fatal.
"""

import dataclasses
import math
import numbers
import os
import threading
import time
import typing

import can
from poppet_valve_ros.can_codec import DiagCounter
from poppet_valve_ros.can_codec import ErrorCode
from poppet_valve_ros.can_codec import FirmwareState
from poppet_valve_ros.can_codec import FrameDecodeError
from poppet_valve_ros.can_codec import FrameEncodeError
from poppet_valve_ros.can_codec import tick_delta
from poppet_valve_ros.can_codec import ValveMode
from poppet_valve_ros.can_codec import ValveProtocol
from poppet_valve_ros.can_codec import wrap_tick
from poppet_valve_ros.can_codec.frames import DIAG_COUNTER_OF_CAUSE
from poppet_valve_ros.can_codec.protocol import DEFAULT_SUPPLY_NODE_ID
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.firmware.bus_time import BusTime
from poppet_valve_ros.firmware.valve_loop import FirmwareLoop
from poppet_valve_ros.tick_timing import TickGaps
from poppet_valve_ros.valve_loop import blocks
from poppet_valve_ros.valve_loop.link import IsoTpLink
from poppet_valve_ros.valve_model.params import ValveParams
from poppet_valve_ros.valve_model.valve import SimulatedValve

#: Lockstep mode: one tick per answered command.
LOCKSTEP = 'lockstep'
#: Realtime mode: one tick per period of the wall clock.
REALTIME = 'realtime'
#: Firmware modes.
MODES = (LOCKSTEP, REALTIME)
#: Default control tick rate per mode [Hz] (16 kHz: the paper's sampling).
DEFAULT_RATE_HZ = {LOCKSTEP: 16_000.0, REALTIME: 1_000.0}
#: Default command watchdog per mode [s] (wall clock in both).
DEFAULT_WATCHDOG_S = {LOCKSTEP: 0.2, REALTIME: 0.05}
#: Upper bound of the default lockstep pace while not ACTIVE [ticks per wall-clock s].
DEFAULT_IDLE_RATE_HZ = 1_000.0
#: Lockstep while not ACTIVE: oldest answered sample still taken for its mode [s of idle
#: pace] (a host slower than the idle pace must still get DISABLE/ENABLE/RESET through).
IDLE_ACCEPT_S = 0.1
#: Default lockstep resend interval of an unanswered sample [s]: the first resend's delay.
DEFAULT_RETRY_S = 0.005
#: Longest lockstep resend interval [s]. Each resend of the same sample doubles the wait
#: before the next (5, 10, 20, 40, 40 ms ...): a lost frame is recovered after retry_s,
#: while a host that is only slow (a loaded machine) is not sent a copy every retry_s:
#: those copies, each received, decoded and judged by the host, made it slower still.
RETRY_MAX_S = 0.04
#: Default largest age of an accepted realtime command [ticks].
DEFAULT_MAX_AGE_TICKS = 5
#: Default margin of the position limits beyond seat and stroke [m].
DEFAULT_POSITION_MARGIN_M = 2.0e-4
#: Default over-current fault threshold as a multiple of the current limit.
DEFAULT_OVER_CURRENT_FACTOR = 1.5
#: Fallback periods if the DBC has no GenMsgCycleTime [s].
FALLBACK_HEARTBEAT_PERIOD_S = 0.1
FALLBACK_SUPPLY_PERIOD_S = 0.01
FALLBACK_FLOW_PERIOD_S = 0.01
#: Extra send attempts after a failed ``bus.send``.
SEND_RETRIES = 2
#: Timeout of one ``bus.send`` [s].
SEND_TIMEOUT_S = 0.01
#: Pause after a receive error, so a dead bus does not spin the loop [s].
RECV_ERROR_BACKOFF_S = 0.01
#: Longest single wait in ``bus.recv`` [s] (bounds the reaction to ``stop``).
MAX_WAIT_S = 0.05
#: Most queued frames handled in one go between two services of the tick (a valve-loop
#: trial computing flat out once took one frame per batch of ticks, fell seconds behind a
#: shared bus and tripped its watchdog on keep-alives still queued).
RECV_DRAIN_LIMIT = 256
#: Largest value of a heartbeat counter (16 bit, saturating).
COUNTER_MAX = 0xFFFF
#: Base identifiers are multiples of 0x80; the low 7 bits are the node id.
NODE_ID_MASK = 0x7F
#: Valve-loop lockstep: most ticks run between two looks at the bus.
VALVE_LOOP_BATCH = 32
#: Telemetry decimation before a program names one [ticks].
DEFAULT_TELEMETRY_DECIMATION = 16
#: CANopen error register bits (object 0x1001).
ERR_REG_GENERIC = 0x01
ERR_REG_CURRENT = 0x02
ERR_REG_COMMUNICATION = 0x10
ERR_REG_DEVICE_PROFILE = 0x20


def _check_number(name, value, low=None, high=None, *, open_low=False, integer=False,
                  optional=False, unit=''):
    if value is None and optional:
        return
    bad = isinstance(value, bool) or not isinstance(
        value, numbers.Integral if integer else numbers.Real)
    if not bad and not integer:
        bad = not math.isfinite(value)
    if not bad and low is not None:
        bad = value <= low if open_low else value < low
    if not bad and high is not None:
        bad = value > high
    if bad:
        bounds = '%s%s, %s]' % ('(' if open_low else '[', low, high if high is not None
                                else 'inf')
        raise ValveConfigError('%s=%r is not %s within %s%s' % (
            name, value, 'an integer' if integer else 'a finite number', bounds,
            ' %s' % unit if unit else ''))


@dataclasses.dataclass(frozen=True)
class FirmwareConfig:
    """
    Settings of the emulated firmware (no physics: that is :class:`ValveParams`).

    Attributes
    ----------
    node_id : int within [1, 15]
        CAN node id of the valve (default 1).
    supply_node_id : int within [1, 15] or None
        CAN node id of the emulated regulator (default 15); None: no regulator node.
    mode : str, 'lockstep' or 'realtime'
        Tick pacing (default 'lockstep'; module docstring).
    rate_hz : float > 0 or None
        Control tick rate, the simulated sample rate [Hz]; None: 16 kHz in lockstep,
        1 kHz in realtime. In realtime also the wall-clock tick rate.
    watchdog_s : float > 0 or None
        Command watchdog [s] of wall clock; None: 0.2 s lockstep, 0.05 s realtime.
    idle_rate_hz : float >= 0 or None
        Lockstep pace while not ACTIVE and unanswered [ticks/s of wall clock]; None:
        min(rate_hz, 1000); 0: none (a valve in valve-loop mode, which then runs only for
        its orders and trials: the ticks of a run do not depend on how long the host took
        to engage it).
    retry_s : float > 0
        Lockstep wait before the first resend of an unanswered sample [s] (default 0.005);
        each further resend of it waits twice as long, up to :data:`RETRY_MAX_S`.
    max_age_ticks : int >= 0
        Realtime: oldest accepted command, in ticks before the newest sample (default 5).
    safe_current_a : float
        Coil current outside ACTIVE [A] (default 0); clipped to the current limit.
    current_limit_a : float > 0 or None
        Firmware current limit [A]; commands beyond it are clipped and flagged
        ``saturated``. None: the physics' ``poppet.current_limit``.
    over_current_a : float > 0 or None
        Measured coil current magnitude that latches FAULT OVER_CURRENT [A]; None: 1.5 x
        the current limit (the ideal simulated driver then never trips it).
    position_min_m, position_max_m : float or None
        Measured position outside [min, max] latches FAULT POSITION_LIMIT [m]; None: 0.2 mm
        beyond the seat (0) and the stroke.
    seed : int
        Seed of the simulation's noise and drifts (default 0).
    initial_supply_pa : float or None
        Absolute regulator setpoint at boot [Pa]; None: ambient (no air force).
    initial_position_m : float
        Poppet position at boot [m] (default 0, on the seat).
    boot_id : int within [0, 255] or None
        Heartbeat boot id; None: drawn at random at construction.
    dbc_path : str or None
        Protocol DBC; None: the installed ``poppet_valve.dbc``.
    bus_bitrate : int > 0 or None
        Model this bus bit rate [bit/s]: every frame sent or received holds the bus for its
        length, and a send waits for the bus
        (:class:`~poppet_valve_ros.firmware.bus_time.BusTime`), so a lockstep run over a
        python-can bus without bit time puts no more bits per second on it than a real bus
        would carry. None (default): no model.

    Raises
    ------
    poppet_valve_ros.errors.ValveConfigError
        If a value is outside its range; the message quotes value and range.

    """

    node_id: int = 1
    supply_node_id: typing.Optional[int] = DEFAULT_SUPPLY_NODE_ID
    mode: str = LOCKSTEP
    rate_hz: typing.Optional[float] = None
    watchdog_s: typing.Optional[float] = None
    idle_rate_hz: typing.Optional[float] = None
    retry_s: float = DEFAULT_RETRY_S
    max_age_ticks: int = DEFAULT_MAX_AGE_TICKS
    safe_current_a: float = 0.0
    current_limit_a: typing.Optional[float] = None
    over_current_a: typing.Optional[float] = None
    position_min_m: typing.Optional[float] = None
    position_max_m: typing.Optional[float] = None
    seed: int = 0
    initial_supply_pa: typing.Optional[float] = None
    initial_position_m: float = 0.0
    boot_id: typing.Optional[int] = None
    dbc_path: typing.Optional[str] = None
    bus_bitrate: typing.Optional[int] = None

    def __post_init__(self):
        """Validate every value (ranges in the class docstring)."""
        if self.mode not in MODES:
            raise ValveConfigError('mode=%r is not one of %s' % (self.mode, MODES))
        _check_number('rate_hz', self.rate_hz, 0, open_low=True, optional=True, unit='Hz')
        _check_number('watchdog_s', self.watchdog_s, 0, open_low=True, optional=True,
                      unit='s')
        _check_number('idle_rate_hz', self.idle_rate_hz, 0, optional=True, unit='Hz')
        _check_number('retry_s', self.retry_s, 0, open_low=True, unit='s')
        _check_number('max_age_ticks', self.max_age_ticks, 0, 30_000, integer=True,
                      unit='ticks')
        _check_number('safe_current_a', self.safe_current_a, unit='A')
        for name in ('current_limit_a', 'over_current_a'):
            _check_number(name, getattr(self, name), 0, open_low=True, optional=True,
                          unit='A')
        for name in ('position_min_m', 'position_max_m'):
            _check_number(name, getattr(self, name), optional=True, unit='m')
        _check_number('seed', self.seed, integer=True)
        _check_number('initial_supply_pa', self.initial_supply_pa, 0, optional=True,
                      unit='Pa')
        _check_number('initial_position_m', self.initial_position_m, unit='m')
        _check_number('boot_id', self.boot_id, 0, 255, integer=True, optional=True)
        _check_number('bus_bitrate', self.bus_bitrate, 0, 10_000_000, open_low=True,
                      integer=True, optional=True, unit='bit/s')


class ValveFirmware:
    """
    Emulated valve firmware (and regulator node) on a python-can bus.

    Parameters
    ----------
    bus : can.BusABC
        Open bus; the caller owns it and shuts it down (never closed here).
    config : FirmwareConfig, optional
        Firmware settings (default ``FirmwareConfig()``).
    params : ValveParams, optional
        Physics of the simulated valve (default ``ValveParams()``).

    Attributes
    ----------
    state : FirmwareState
        Current firmware state of the valve node.
    fault_code : ErrorCode or int
        Latched fault (NO_ERROR if none).
    tick : int
        Unbounded tick count of the newest sample (the wire carries it modulo 2**16).
    boot_id : int within [0, 255]
        Boot id sent in the heartbeats.
    rate_hz, watchdog_s, idle_rate_hz, heartbeat_period_s, supply_period_s : float
        Resolved timing [Hz] / [s].
    last_watchdog_latency_s : float or None
        Wall-clock time from the last valid command to the latest watchdog trip [s].
    heartbeats_enabled : bool
        Fault injection: False stops the heartbeats of both nodes (a firmware whose
        heartbeat task died) while samples go on; may be set from another thread.
    last_heartbeat_s : float or None
        ``time.monotonic()`` just before the last valve heartbeat was sent [s] (no receiver
        can have it earlier).
    command_gaps : poppet_valve_ros.tick_timing.TickGaps
        Wall-clock gaps between consecutive valid commands while ACTIVE [s]: what the
        watchdog watches (a gap that tripped it is recorded too).

    Raises
    ------
    poppet_valve_ros.errors.ValveConfigError
        If the settings or the physics are invalid.

    """

    def __init__(self, bus, config=None, params=None):
        self._bus = bus
        self.config = config if config is not None else FirmwareConfig()
        self.params = params if params is not None else ValveParams()
        cfg = self.config
        self.rate_hz = float(cfg.rate_hz or DEFAULT_RATE_HZ[cfg.mode])
        self.watchdog_s = float(cfg.watchdog_s or DEFAULT_WATCHDOG_S[cfg.mode])
        self.idle_rate_hz = float(min(self.rate_hz, DEFAULT_IDLE_RATE_HZ)
                                  if cfg.idle_rate_hz is None else cfg.idle_rate_hz)
        self._idle_accept_ticks = max(cfg.max_age_ticks,
                                      int(round(IDLE_ACCEPT_S * self.idle_rate_hz)))
        self.protocol = ValveProtocol(cfg.node_id, cfg.dbc_path,
                                      supply_node_id=cfg.supply_node_id,
                                      e2e_timeouts_s={'VALVE_COMMAND': self.watchdog_s})
        db = self.protocol.database
        self.heartbeat_period_s = _cycle_s(db, 'NODE_HEARTBEAT', FALLBACK_HEARTBEAT_PERIOD_S)
        self.supply_period_s = _cycle_s(db, 'SUPPLY_STATE', FALLBACK_SUPPLY_PERIOD_S)
        self._supply_ticks = max(1, int(round(self.supply_period_s * self.rate_hz)))
        #: VALVE_FLOW goes every this many ticks (its cycle time of ticks).
        self.flow_ticks = max(1, int(round(
            _cycle_s(db, 'VALVE_FLOW', FALLBACK_FLOW_PERIOD_S) * self.rate_hz)))
        self._ranges = {name: _signal_range(db, message, name) for message, name in (
            ('VALVE_STATE', 'position'), ('VALVE_STATE', 'current'),
            ('VALVE_PRESSURE', 'upstream_pressure'), ('SUPPLY_STATE', 'supply_pressure'),
            ('VALVE_FLOW', 'mass_flow'))}
        poppet = self.params.poppet
        self.current_limit_a = float(cfg.current_limit_a or poppet.current_limit)
        self.over_current_a = float(cfg.over_current_a
                                    or DEFAULT_OVER_CURRENT_FACTOR * self.current_limit_a)
        self.position_min_m = (-DEFAULT_POSITION_MARGIN_M if cfg.position_min_m is None
                               else float(cfg.position_min_m))
        self.position_max_m = (poppet.stroke + DEFAULT_POSITION_MARGIN_M
                               if cfg.position_max_m is None else float(cfg.position_max_m))
        self.safe_current_a = _clip(cfg.safe_current_a, self.current_limit_a)
        self.ambient_pa = float(self.params.supply.ambient_pressure)
        supply_pa = self.ambient_pa if cfg.initial_supply_pa is None else cfg.initial_supply_pa
        self._supply_gauge_pa = max(0.0, float(supply_pa) - self.ambient_pa)
        self.valve = SimulatedValve(self.params, sample_rate_hz=self.rate_hz, seed=cfg.seed)
        self.valve.reset(supply_gauge_pa=self._supply_gauge_pa,
                         position_m=cfg.initial_position_m, seed=cfg.seed)
        self.boot_id = (int.from_bytes(os.urandom(1), 'little') if cfg.boot_id is None
                        else cfg.boot_id)
        self._node_ids = {cfg.node_id} | ({cfg.supply_node_id} if cfg.supply_node_id else set())
        self._cmd_id = self.protocol.arbitration_id('VALVE_COMMAND')
        self._supply_cmd_id = (self.protocol.arbitration_id('SUPPLY_COMMAND', cfg.supply_node_id)
                               if cfg.supply_node_id else None)
        self._xfer_rx_id, self._xfer_tx_id = blocks.transfer_ids(cfg.node_id)
        self._tx_ids = {self.protocol.arbitration_id(name, node)
                        for name, node in self.protocol.streams
                        if name not in ('VALVE_COMMAND', 'SUPPLY_COMMAND')}
        self._tx_ids.add(self._xfer_tx_id)
        self.rx_counts = {node: {c: 0 for c in DiagCounter} for node in self._node_ids}
        self.stats = dict.fromkeys((
            'rx_frames', 'rx_valid', 'rx_ignored', 'rx_error_frames', 'rx_bus_errors', 'tx_frames',
            'tx_errors', 'tx_dropped', 'tx_encode_errors', 'resends', 'idle_ticks', 'overruns',
            'missed_ticks', 'emcy_sent', 'heartbeats_sent', 'supply_states_sent',
            'transfer_frames', 'transfer_errors', 'programs_accepted', 'programs_refused',
            'orders_refused', 'trials_run', 'logs_sent', 'uploads', 'segments_sent',
            'sends_aborted', 'segments_refused', 'start_repeated', 'settle_repeated',
            'drained_late'), 0)
        self.state = FirmwareState.BOOT
        self.fault_code = ErrorCode.NO_ERROR
        self.last_watchdog_latency_s = None
        self.heartbeats_enabled = True
        self.last_heartbeat_s = None
        self._stop = threading.Event()
        self._sample = None
        self._saturated = False
        self._held_current = self.safe_current_a
        self._held_tick = None
        self._answer = None
        self._answered_tick = None       # lockstep: the tick named by the last answer taken
        self._retry_interval_s = self.config.retry_s   # lockstep: the wait before a resend
        self._trip_tick = None           # the tick of the last watchdog trip
        self._t_last_valid = None
        self._diag_index = {node: 0 for node in self._node_ids}
        self.command_gaps = TickGaps()
        #: The bus's bit time (``bus_bitrate``), or None.
        self.bus_time = BusTime(cfg.bus_bitrate) if cfg.bus_bitrate else None
        #: Valve-loop mode: the ISO-TP endpoint of the block transfers and the valve's loop.
        self.link = IsoTpLink(self._xfer_tx_id, self._xfer_rx_id, self._send_raw)
        self.valve_loop = FirmwareLoop(self.rate_hz, self.boot_id, self.ambient_pa,
                                       (self.position_min_m, self.position_max_m))
        self.valve_loop_engaged = False
        self._run_ticks = 0
        self._ran_ticks = 0
        #: Ticks of the HOLD waiting for its answer (None: none).
        self._hold_ticks = None
        #: The SETTLE running: [tolerance Pa, ticks needed, ticks within, ticks run] or None.
        self._settle = None
        #: The last SETTLE met, while the supply stays within its tolerance since:
        #: (tolerance Pa, ticks needed, setpoint Pa, ms it took), or None. A repeat of it
        #: (its answer was lost) is answered at once.
        self._settled = None
        self._decimation = DEFAULT_TELEMETRY_DECIMATION
        self._link_failed = False
        self._segments = None            # (log, its segment messages) of the last upload
        self._program_assembly = None    # the program being gathered
        self._program_answer = None      # (assembly, status code, cause) answered last

    # -- public ------------------------------------------------------------------------

    @property
    def tick(self):
        """Unbounded tick count of the newest sample (int; the wire carries it mod 2**16)."""
        return self._sample.tick if self._sample is not None else 0

    @property
    def sample(self):
        """Newest :class:`~poppet_valve_ros.valve_model.valve.ValveMeasurement`, or None."""
        return self._sample

    @property
    def command_current_a(self):
        """Coil current the held command asks for [A] (realtime; safe current if none)."""
        return self._held_current

    @property
    def supply_setpoint_pa(self):
        """Absolute regulator setpoint being applied [Pa] (float)."""
        return self.ambient_pa + self._supply_gauge_pa

    def stop(self):
        """Ask :meth:`run` to return (thread-safe, also from a signal handler)."""
        self._stop.set()

    def rejects(self, node_id=None):
        """
        Return the rejected-frame counters of a node, by heartbeat counter name.

        Parameters
        ----------
        node_id : int, optional
            Valve (default) or regulator node id.

        Returns
        -------
        dict of str to int
            ``{'rx_unknown_id': n, ...}`` without ``watchdog_trips`` (unsaturated counts).

        """
        counts = self.rx_counts[self.config.node_id if node_id is None else node_id]
        return {c.name.lower(): n for c, n in counts.items()
                if c is not DiagCounter.WATCHDOG_TRIPS}

    @property
    def watchdog_trips(self):
        """Return the number of watchdog trips since boot (int)."""
        return self.rx_counts[self.config.node_id][DiagCounter.WATCHDOG_TRIPS]

    def status_line(self):
        """
        Return a one-line summary: tick, state, frames, rejects by cause, bus errors.

        ``ignored`` counts the frames not for it: extended ids, other nodes', its own. After a
        watchdog trip the line ends with the tick of the last one and the silence of the host
        before it [ms].

        Returns
        -------
        str
            Human-readable status (no trailing newline).

        """
        rejects = {}
        for node in sorted(self._node_ids):
            for name, count in self.rejects(node).items():
                if count:
                    rejects[name] = rejects.get(name, 0) + count
        text = ', '.join('%s=%d' % item for item in sorted(rejects.items())) or 'none'
        stats = self.stats
        gaps = self.command_gaps.summary()
        return ('valve_sim node %d %s: tick %d state %s fault %s wd_trips %d rx %d valid %d '
                'ignored %d rejects {%s} tx %d tx_err %d resends %d overruns %d command_gaps '
                '%d max_ms %s p999_ms %s over_100ms %d'
                % (self.config.node_id, self.config.mode, self.tick, self.state.name,
                   getattr(self.fault_code, 'name', self.fault_code), self.watchdog_trips,
                   stats['rx_frames'], stats['rx_valid'], stats['rx_ignored'], text,
                   stats['tx_frames'],
                   stats['tx_errors'] + stats['rx_bus_errors'], stats['resends'],
                   stats['overruns'], gaps['count'], gaps['max_ms'], gaps['p999_ms'],
                   gaps['over_100ms'])
                + ('' if self.last_watchdog_latency_s is None else
                   ' last_trip tick %d silent_ms %.1f'
                   % (self._trip_tick, 1e3 * self.last_watchdog_latency_s)))

    def run(self, duration_s=None, status_callback=None, status_period_s=2.0):
        """
        Run the firmware until :meth:`stop` (or for ``duration_s``).

        Parameters
        ----------
        duration_s : float, optional
            Wall-clock run time [s]; None runs until :meth:`stop`.
        status_callback : callable, optional
            Called as ``status_callback(self)`` every ``status_period_s``.
        status_period_s : float, optional
            Period of ``status_callback`` [s] (default 2).

        Notes
        -----
        Returns normally whatever peers send; only a bug or ``KeyboardInterrupt`` escapes.
        Can be called once per object (the tick count and E2E state are not reset).

        """
        now = time.monotonic()
        t_end = None if duration_s is None else now + duration_s
        self._t_heartbeat = now
        self._t_supply = now
        self._t_status = now + status_period_s
        self._send_heartbeats()          # BOOT, then straight to READY
        # EMCY NO_ERROR at boot: announces "no error" and primes every receiver's E2E
        # stream of this event-driven frame, whose first frame would be INITIAL and unused.
        self._send_emcy(ErrorCode.NO_ERROR, 0)
        self.state = FirmwareState.READY
        self._t_heartbeat = now + self.heartbeat_period_s
        self._advance(self.safe_current_a, now)
        self._t_next_tick = now + 1.0 / self.rate_hz
        lockstep = self.config.mode == LOCKSTEP
        while not self._stop.is_set():
            now = time.monotonic()
            if t_end is not None and now >= t_end:
                break
            deadline = self._housekeeping(now)
            if status_callback is not None and now >= self._t_status:
                self._t_status = now + status_period_s
                status_callback(self)
            if self.valve_loop_engaged:
                deadline = min(deadline, self._valve_loop_service(now, lockstep))
            elif lockstep:
                deadline = min(deadline, self._lockstep_service(now))
            else:
                deadline = min(deadline, self._realtime_service(now))
            if t_end is not None:
                deadline = min(deadline, t_end)
            message = self._recv(min(max(deadline - time.monotonic(), 0.0), MAX_WAIT_S))
            # Valve-loop mode: every frame queued (a trial computing flat out must not leave
            # them behind); the host loop takes one a turn, its frames come one a tick.
            limit = RECV_DRAIN_LIMIT if self.valve_loop_engaged else 1
            drained = 0
            while message is not None:
                self._on_message(message, time.monotonic())
                drained += 1
                message = self._recv(0.0) if drained < limit else None
            if self.link.busy:
                self._service_link()     # flow-control waits and timeouts

    # -- the loop ----------------------------------------------------------------------

    def _housekeeping(self, now):
        """Send due heartbeats and supply states, run the watchdog; return next deadline."""
        if now >= self._t_heartbeat:
            self._send_heartbeats()
            self._t_heartbeat += self.heartbeat_period_s
            if self._t_heartbeat <= now:
                self._t_heartbeat = now + self.heartbeat_period_s
        deadline = self._t_heartbeat
        if self._supply_cmd_id is not None:
            if now >= self._t_supply:
                self._send_supply_state()
            deadline = min(deadline, self._t_supply)
        if self.state is FirmwareState.ACTIVE:
            t_trip = self._t_last_valid + self.watchdog_s
            if now > t_trip:
                # A firmware takes each frame in its receive interrupt; this loop takes them
                # when it runs. Frames queued while it did not (its process descheduled on a
                # loaded machine) are judged before the host is blamed for our silence.
                self._drain_queued()
                t_trip = self._t_last_valid + self.watchdog_s
            if now > t_trip and self.state is FirmwareState.ACTIVE:
                self._trip_watchdog(now)
            else:
                deadline = min(deadline, t_trip + 1e-4)
        return deadline

    def _drain_queued(self):
        """Handle the frames already queued on the bus (up to RECV_DRAIN_LIMIT)."""
        for _ in range(RECV_DRAIN_LIMIT):
            message = self._recv(0.0)
            if message is None:
                return
            self.stats['drained_late'] += 1
            self._on_message(message, time.monotonic())

    def _lockstep_service(self, now):
        answer = self._answer
        if answer is not None:
            self._answer = None
            self._advance(answer, now)
            return now
        if self.state is not FirmwareState.ACTIVE and self.idle_rate_hz > 0.0:
            t_idle = self._t_sample + 1.0 / self.idle_rate_hz
            if now >= t_idle:
                self.stats['idle_ticks'] += 1
                self._advance(self.safe_current_a, now)
                return now
        else:
            t_idle = math.inf
        t_retry = self._t_sent + self._retry_interval_s
        if now >= t_retry:
            self.stats['resends'] += 1
            self._send_sample(now, resend=True)
            t_retry = now + self._retry_interval_s
        return min(t_idle, t_retry)

    def _realtime_service(self, now):
        if now >= self._t_next_tick:
            current = (self._held_current if self.state is FirmwareState.ACTIVE
                       else self.safe_current_a)
            self._advance(current, now)
            self._next_tick_after(now)
        return self._t_next_tick

    def _next_tick_after(self, now):
        """Schedule the next realtime tick; a late one is skipped, counted, not caught up."""
        period = 1.0 / self.rate_hz
        self._t_next_tick += period
        if self._t_next_tick <= now:
            self.stats['overruns'] += 1
            self.stats['missed_ticks'] += int((now - self._t_next_tick) / period) + 1
            self._t_next_tick = now + period

    def _valve_loop_service(self, now, lockstep):
        """
        Valve-loop mode: the valve's own loop computes every tick's current.

        Realtime: one tick per period of wall clock. Lockstep: ticks run back to back
        while the valve has work (a trial armed, running or settling, or ticks of a RUN
        left), up to :data:`VALVE_LOOP_BATCH` between two looks at the bus; then it parks
        until the host orders more, as a lockstep valve waits for a command.
        """
        if not lockstep:
            if now >= self._t_next_tick:
                self._valve_loop_tick(now)
                self._next_tick_after(now)
            return self._t_next_tick
        for _ in range(VALVE_LOOP_BATCH):
            if not (self.valve_loop_engaged and (self.valve_loop.busy or self._run_ticks
                                                 or self._hold_ticks is not None
                                                 or self._settle is not None)):
                return math.inf
            self._valve_loop_tick(now)
        return now

    def _valve_loop_tick(self, now):
        sample = self._sample
        current = self.valve_loop.step(sample.position_m, sample.upstream_pressure_pa,
                                       sample.coil_current_a)
        send = (sample.tick + 1) % self._decimation == 0
        self._advance(self.safe_current_a if current is None else current, now, send)
        if self._saturated:
            self.valve_loop.note_saturated()
        self._send_finished_log()
        if self._run_ticks:
            self._run_ticks -= 1
            self._ran_ticks += 1
            if not self._run_ticks:
                self._send_status(blocks.StatusCode.PARKED, 0, self._ran_ticks)
                self._ran_ticks = 0
        if self._hold_ticks is not None:
            self._answer_hold()
        if self._settle is not None:
            self._check_settle(self._sample)     # the sample this tick made
        elif self._settled is not None and not self._within(self._sample, self._settled[0]):
            self._settled = None

    def _within(self, sample, tolerance_pa):
        return abs(sample.supply_pressure_pa - self.supply_setpoint_pa) < tolerance_pa

    def _on_settle(self, tolerance_pa, need):
        """
        Take a SETTLE order; idempotent, so that a host may repeat one it got no answer to.

        The SETTLE running goes on unchanged; the one met last, with the supply within its
        tolerance since and the same setpoint, is answered at once (a lockstep valve runs
        no tick for it); anything else starts a new count.
        """
        if self._settle is not None and self._settle[:2] == [tolerance_pa, need]:
            self.stats['settle_repeated'] += 1
            return
        if (self._settled is not None and self._settled[:3]
                == (tolerance_pa, need, self.supply_setpoint_pa)):
            self.stats['settle_repeated'] += 1
            self._send_status(blocks.StatusCode.SETTLED, 0, self._settled[3])
            return
        self._settled = None
        self._settle = [tolerance_pa, need, 0, 0]

    def _check_settle(self, sample):
        """Count the ticks the supply stayed within the SETTLE's tolerance; answer when met."""
        settle = self._settle
        settle[3] += 1
        if self._within(sample, settle[0]):
            settle[2] += 1
        else:
            settle[2] = 0
        ms = min(0xFFFF, int(round(settle[3] * 1000.0 / self.rate_hz)))
        if settle[2] >= settle[1]:
            self._settle = None
            self._settled = (settle[0], settle[1], self.supply_setpoint_pa, ms)
            self._send_status(blocks.StatusCode.SETTLED, 0, ms)
        elif settle[3] >= blocks.SETTLE_LIMIT_S * self.rate_hz:
            self._settle = None
            self._send_status(blocks.StatusCode.UNSETTLED, 0, ms)

    def _answer_hold(self):
        """Answer a HOLD once the valve held its ticks: HELD with the ``dP_init`` of now."""
        dp = self.valve_loop.held_dp_init(self._hold_ticks)
        if dp is not None:
            self._hold_ticks = None
            self._send_status(blocks.StatusCode.HELD, 0,
                              min(0xFFFF, int(round(dp / blocks.DP_UNIT_PA))))

    def _send_finished_log(self):
        log = self.valve_loop.finished()
        if log is not None:
            self.stats['trials_run'] += 1
            self._send_log(log)

    def _send_log(self, log):
        self._send_status(blocks.StatusCode.TRIAL_DONE, log.program_id, len(log.reference))
        self._send_segments(log, blocks.ALL_SEGMENTS)
        self.stats['logs_sent'] += 1

    def _send_segments(self, log, which):
        """Queue the log's segment ``which`` (or all), then LOG_SENT; False if none such."""
        if self._segments is None or self._segments[0] is not log:
            self._segments = (log, blocks.log_segments(log))
        segments = self._segments[1]
        if which != blocks.ALL_SEGMENTS:
            if which >= len(segments):
                return False
            segments = segments[which:which + 1]
        for segment in segments:
            self.link.send(segment)
        self.stats['segments_sent'] += len(segments)
        self._send_status(blocks.StatusCode.LOG_SENT, log.program_id, which)
        return True

    def _advance(self, current_a, now, send=True):
        """Apply a coil current for one tick, check the limits, send the new sample."""
        applied = _clip(current_a, self.current_limit_a)
        self._saturated = bool(applied != current_a)
        sample = self.valve.step(applied)
        self._sample = sample
        self._t_sample = now
        if self.state is not FirmwareState.FAULT:
            if not self.position_min_m <= sample.position_m <= self.position_max_m:
                self._enter_fault(ErrorCode.POSITION_LIMIT,
                                  ERR_REG_GENERIC | ERR_REG_DEVICE_PROFILE)
            elif abs(sample.coil_current_a) > self.over_current_a:
                self._enter_fault(ErrorCode.OVER_CURRENT, ERR_REG_GENERIC | ERR_REG_CURRENT)
        flow_due = sample.tick % self.flow_ticks == 0
        # The valve reads its sensor every tick: a running trial that logs the flow keeps
        # a reading every LOG_FLOW_TICKS (the log's channel has a sample for every tick).
        keep_flow = (self.valve_loop_engaged and self.valve_loop.keeps_flow
                     and sample.tick % blocks.LOG_FLOW_TICKS == 0)
        if flow_due or keep_flow:
            flow = _bound(sample.mass_flow_kg_s, self._ranges['mass_flow'])
            if flow_due:       # the sensor streams on its own cycle, before VALVE_STATE
                self._encode_and_send(self.protocol.encode_flow, flow, wrap_tick(sample.tick))
            if keep_flow:
                self.valve_loop.record_flow(flow)
        if send:
            self._send_sample(now)
        if (self.config.mode == LOCKSTEP and self._supply_cmd_id is not None
                and sample.tick % self._supply_ticks == 0):
            self._send_supply_state()

    # -- state machine -----------------------------------------------------------------

    def _engage_valve_loop(self):
        self.valve_loop_engaged = True
        self._answer = None
        self._run_ticks = self._ran_ticks = 0
        self._hold_ticks = self._settle = self._settled = None
        self.valve_loop.engage()

    def _disengage_valve_loop(self):
        """Leave valve-loop mode; a trial in progress ends and its log (interrupted) goes."""
        if not self.valve_loop_engaged:
            return
        self.valve_loop_engaged = False
        self._run_ticks = self._ran_ticks = 0
        self._hold_ticks = self._settle = self._settled = None
        log, dropped = self.valve_loop.disengage()
        if log is not None:
            self.stats['trials_run'] += 1
            self._send_log(log)
        if dropped is not None:
            self._send_status(blocks.StatusCode.REFUSED, dropped,
                              blocks.TransferCause.NOT_ACTIVE)

    def _trip_watchdog(self, now):
        self._disengage_valve_loop()
        self.last_watchdog_latency_s = now - self._t_last_valid
        self._trip_tick = self.tick
        self.command_gaps.tick(now)      # the gap that tripped it
        self.command_gaps.pause()
        self.state = FirmwareState.SAFE
        self._held_current = self.safe_current_a
        self._held_tick = None
        counts = self.rx_counts[self.config.node_id]
        counts[DiagCounter.WATCHDOG_TRIPS] += 1
        self._send_emcy(ErrorCode.WATCHDOG, ERR_REG_GENERIC | ERR_REG_COMMUNICATION)

    def _enter_fault(self, code, register):
        self._disengage_valve_loop()
        self.state = FirmwareState.FAULT
        self.command_gaps.pause()
        self.fault_code = code
        self._held_current = self.safe_current_a
        self._held_tick = None
        self._send_emcy(code, register)

    def _apply_mode(self, command, now):
        """Run the state machine on a valid, fresh command; return the coil current [A]."""
        state, mode = self.state, command.mode
        if state is FirmwareState.ACTIVE:
            if mode is ValveMode.VALVE_LOOP:
                if not self.valve_loop_engaged:
                    self._engage_valve_loop()
                return self.safe_current_a
            self._disengage_valve_loop()
            if mode is ValveMode.ENABLE:
                return command.current_a
            self.state = FirmwareState.READY
        elif state is FirmwareState.READY:
            if mode is ValveMode.ENABLE:
                self.state = FirmwareState.ACTIVE
                return command.current_a
            if mode is ValveMode.VALVE_LOOP:
                self.state = FirmwareState.ACTIVE
                self._engage_valve_loop()
        elif state is FirmwareState.SAFE:
            if mode not in (ValveMode.ENABLE, ValveMode.VALVE_LOOP):
                self.state = FirmwareState.READY
                self._send_emcy(ErrorCode.NO_ERROR, 0)
        elif state is FirmwareState.FAULT and mode is ValveMode.RESET_FAULT:
            self.state = FirmwareState.READY
            self.fault_code = ErrorCode.NO_ERROR
            self._send_emcy(ErrorCode.NO_ERROR, 0)
        return self.safe_current_a

    # -- receiving ---------------------------------------------------------------------

    def _recv(self, timeout):
        try:
            return self._bus.recv(timeout)
        except (can.CanError, OSError, ValueError):
            # A backend error, or a datagram udp_multicast cannot unpack: count, go on.
            self.stats['rx_bus_errors'] += 1
            time.sleep(min(timeout, RECV_ERROR_BACKOFF_S))
            return None

    def _on_message(self, message, now):
        """Judge one received frame; count every reject by cause; never raise."""
        self.stats['rx_frames'] += 1
        arbitration_id = message.arbitration_id
        if self.bus_time is not None and (message.is_extended_id
                                          or arbitration_id not in self._tx_ids):
            self.bus_time.received(arbitration_id, message.data)   # not its own echo
        if message.is_error_frame:
            self.stats['rx_error_frames'] += 1
            return
        node = arbitration_id & NODE_ID_MASK
        if message.is_extended_id or node not in self._node_ids \
                or arbitration_id in self._tx_ids:
            self.stats['rx_ignored'] += 1
            return
        counts = self.rx_counts[node]
        if arbitration_id == self._xfer_rx_id:
            if message.is_remote_frame:
                counts[DiagCounter.RX_DECODE_ERROR] += 1
                return
            self.stats['transfer_frames'] += 1
            self.link.feed(arbitration_id, message.data)
            self._service_link()
            return
        if arbitration_id != self._cmd_id and arbitration_id != self._supply_cmd_id:
            counts[DiagCounter.RX_UNKNOWN_ID] += 1
            return
        if message.is_remote_frame:
            counts[DiagCounter.RX_DECODE_ERROR] += 1
            return
        try:
            frame = self.protocol.receive(arbitration_id, message.data, now)
        except FrameDecodeError as exc:
            counts[DIAG_COUNTER_OF_CAUSE.get(exc.cause, DiagCounter.RX_DECODE_ERROR)] += 1
            return
        if arbitration_id == self._cmd_id:
            self._on_command(frame, counts, now)
        else:
            self._on_supply_command(frame, counts)

    def _on_command(self, command, counts, now):
        tick = wrap_tick(self.tick)
        if self.valve_loop_engaged or command.mode is ValveMode.VALVE_LOOP:
            # Valve-loop mode: the frame is a keep-alive (or leaves the mode); the valve
            # does not wait for it, so its tick names whatever telemetry the host saw last.
            fresh = True
        elif self.config.mode == LOCKSTEP and self.state is FirmwareState.ACTIVE:
            fresh = command.tick == tick and self._answer is None
        elif self.config.mode == LOCKSTEP:
            # Idle pace: the firmware did not wait for this answer, so a host slower than
            # the idle pace answers an older tick; within IDLE_ACCEPT_S it still counts for
            # its mode (an older one's current is not applied: the safe current instead).
            # A second answer to a tick already answered (the host answered a resend of it
            # too) is no answer to the next tick: taken, it let the firmware run ahead of
            # the host on repeats, and an ENABLE then met another tick than the one named.
            age = tick_delta(tick, command.tick)
            fresh = (0 <= age <= self._idle_accept_ticks and self._answer is None
                     and command.tick != self._answered_tick)
        else:
            age = tick_delta(tick, command.tick)
            fresh = 0 <= age <= self.config.max_age_ticks and (
                self._held_tick is None or tick_delta(command.tick, self._held_tick) >= 0)
        if not fresh:
            counts[DiagCounter.RX_STALE] += 1
            return
        self.stats['rx_valid'] += 1
        self._t_last_valid = now
        current = self._apply_mode(command, now)
        if self.state is FirmwareState.ACTIVE:
            self.command_gaps.tick(now)
        else:
            self.command_gaps.pause()
        if self.valve_loop_engaged:
            return
        if self.config.mode == LOCKSTEP and command.mode is ValveMode.VALVE_LOOP:
            return                       # refused (SAFE, FAULT): nothing to answer
        if self.config.mode == LOCKSTEP:
            self._answer = current if command.tick == tick else self.safe_current_a
            self._answered_tick = command.tick
        else:
            self._held_current = current
            self._held_tick = command.tick

    # -- valve-loop transfers ---------------------------------------------------------

    def _service_link(self):
        for payload in self.link.process():
            self._link_failed = False
            self._on_transfer(payload)
        for cause in self.link.pop_errors():
            if cause is blocks.TransferCause.ABORTED:
                self.stats['sends_aborted'] += 1   # the host stopped a segment it lost
                continue
            self.stats['transfer_errors'] += 1
            # One report per broken message: the consecutive frames still on their way
            # after a failed reception each raise an unexpected-frame error.
            if cause is not blocks.TransferCause.FRAMING or not self._link_failed:
                self._send_status(blocks.StatusCode.TRANSFER_ERROR, 0, cause)
            self._link_failed = True

    def _on_transfer(self, payload):
        """Act on one complete ISO-TP message; refuse what does not fit, with its cause."""
        kind = blocks.message_kind(payload)
        if kind is blocks.Kind.PROGRAM_SEGMENT:
            self._on_program_segment(payload)
            return
        try:
            order = blocks.Control.decode(payload)
        except blocks.TransferError as exc:
            self.stats['orders_refused'] += 1
            self._send_status(blocks.StatusCode.REFUSED, 0, exc.cause)
            return
        if order.kind is blocks.Kind.START:
            if self.valve_loop.started(order.program_id):
                self.stats['start_repeated'] += 1
            cause = self.valve_loop.start(order.program_id, order.boot_id,
                                          self.valve_loop_engaged)
            if cause is blocks.TransferCause.NONE:
                self._send_status(blocks.StatusCode.TRIAL_STARTED, order.program_id)
                return
        elif order.kind is blocks.Kind.UPLOAD:
            cause, log = self.valve_loop.upload(order.program_id, order.boot_id)
            if log is not None:
                if self._send_segments(log, order.ticks):
                    self.stats['uploads'] += 1
                    return
                cause = blocks.TransferCause.OUT_OF_RANGE
        else:                            # RUN, HOLD, SETTLE
            cause = (blocks.TransferCause.WRONG_BOOT if order.boot_id != self.boot_id
                     else blocks.TransferCause.NOT_ACTIVE if not self.valve_loop_engaged
                     else blocks.TransferCause.NO_PROGRAM
                     if order.kind is blocks.Kind.HOLD and self.valve_loop.loop is None
                     else blocks.TransferCause.NONE)
            if cause is blocks.TransferCause.NONE and order.kind is blocks.Kind.HOLD:
                self._hold_ticks = order.ticks
                self._answer_hold()      # held long enough already: at once
                return
            if cause is blocks.TransferCause.NONE and order.kind is blocks.Kind.SETTLE:
                self._on_settle(float(order.program_id),
                                max(1, int(round(order.ticks * 1e-3 * self.rate_hz))))
                return
            if cause is blocks.TransferCause.NONE:
                if order.ticks == 0 or self.config.mode == REALTIME:
                    self._send_status(blocks.StatusCode.PARKED, 0, 0)
                else:
                    self._run_ticks = order.ticks
                    self._ran_ticks = 0
                return
        self.stats['orders_refused'] += 1
        self._send_status(blocks.StatusCode.REFUSED, order.program_id, cause)

    def _on_program_segment(self, payload):
        """
        Take one segment of a program: acknowledge it, and answer the program once whole.

        A segment of another program than the one gathered starts a new one; a segment of
        the program answered last is acknowledged and the answer sent again (the host lost
        it). A refused segment is counted and not acknowledged (the host sends it again).
        """
        try:
            segment = blocks.Segment.decode(payload, blocks.Kind.PROGRAM_SEGMENT)
        except blocks.TransferError:
            self.stats['segments_refused'] += 1
            return
        if segment.boot_id != self.boot_id:
            self.stats['programs_refused'] += 1
            self._send_status(blocks.StatusCode.PROGRAM_REFUSED, segment.program_id,
                              blocks.TransferCause.WRONG_BOOT)
            return
        answered = self._program_answer
        if answered is not None and answered[0].program_id == segment.program_id:
            if answered[0].repeats(segment):
                self._send_status(blocks.StatusCode.SEGMENT_TAKEN, segment.program_id,
                                  segment.index)
                self._send_status(answered[1], segment.program_id, answered[2])
                return
            self._program_answer = None  # the same id, another program: a new one
        if self._program_assembly is None or \
                self._program_assembly.program_id != segment.program_id:
            self._program_assembly = blocks.Assembly(segment.program_id, self.boot_id)
        assembly = self._program_assembly
        try:
            assembly.add(segment)
        except blocks.TransferError:
            self.stats['segments_refused'] += 1
            return
        self._send_status(blocks.StatusCode.SEGMENT_TAKEN, segment.program_id, segment.index)
        if not assembly.complete:
            return
        self._program_assembly = None
        try:
            program = blocks.TrialProgram.decode(assembly.block())
            cause = self.valve_loop.load(program, self.valve_loop_engaged)
        except blocks.TransferError as exc:
            cause = exc.cause
        if cause is blocks.TransferCause.NONE:
            self.stats['programs_accepted'] += 1
            self._decimation = program.telemetry_decimation
            code = blocks.StatusCode.PROGRAM_ACCEPTED
        else:
            self.stats['programs_refused'] += 1
            code = blocks.StatusCode.PROGRAM_REFUSED
        self._program_answer = (assembly, code, int(cause))
        self._send_status(code, segment.program_id, cause)

    def _send_status(self, code, program_id, detail=0):
        self.link.send(blocks.Status(code, program_id, int(detail)).encode())
        self.link.process()

    def _on_supply_command(self, command, counts):
        gauge_pa = max(0.0, command.setpoint_pa - self.ambient_pa)  # below ambient: vent
        try:
            self.valve.set_supply_setpoint(gauge_pa)
        except ValveConfigError:
            counts[DiagCounter.RX_OUT_OF_RANGE] += 1
            return
        self.stats['rx_valid'] += 1
        self._supply_gauge_pa = gauge_pa

    # -- sending -----------------------------------------------------------------------

    def _send_raw(self, arbitration_id, data):
        self._send((arbitration_id, data))

    def _send(self, encoded):
        arbitration_id, data = encoded
        message = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
        if self.bus_time is not None:
            self.bus_time.before_send(arbitration_id, data)
        for _ in range(1 + SEND_RETRIES):
            try:
                self._bus.send(message, timeout=SEND_TIMEOUT_S)
            except (can.CanError, OSError):
                self.stats['tx_errors'] += 1
                continue
            self.stats['tx_frames'] += 1
            return True
        self.stats['tx_dropped'] += 1
        return False

    def _encode_and_send(self, encode, *args, **kwargs):
        try:
            encoded = encode(*args, **kwargs)
        except FrameEncodeError:
            self.stats['tx_encode_errors'] += 1
            return False
        return self._send(encoded)

    def _send_sample(self, now, resend=False):
        # VALVE_PRESSURE first: a host that answers each VALVE_STATE at once then has the
        # upstream pressure of the same tick (and reads both frames in one wake-up).
        sample, ranges, state = self._sample, self._ranges, self.state
        tick = wrap_tick(sample.tick)
        self._encode_and_send(
            self.protocol.encode_pressure,
            _bound(sample.upstream_pressure_pa, ranges['upstream_pressure']), tick)
        self._encode_and_send(
            self.protocol.encode_state, _bound(sample.position_m, ranges['position']),
            _bound(sample.coil_current_a, ranges['current']), tick,
            enabled=state is FirmwareState.ACTIVE, saturated=self._saturated,
            watchdog_tripped=state is FirmwareState.SAFE, fault=state is FirmwareState.FAULT)
        self._t_sent = now
        # A new sample waits retry_s for its answer; each resend of it doubles the wait.
        self._retry_interval_s = (max(self.config.retry_s, min(2.0 * self._retry_interval_s,
                                                               RETRY_MAX_S))
                                  if resend else self.config.retry_s)

    def _send_supply_state(self):
        # Realtime: every supply period of wall clock. Lockstep: every supply period of
        # simulated time (from _advance), and at least once per heartbeat period of wall
        # clock, so a host still hears the regulator while the simulation idles.
        period = (self.supply_period_s if self.config.mode == REALTIME
                  else self.heartbeat_period_s)
        self._t_supply = time.monotonic() + period
        pressure = self._sample.supply_pressure_pa if self._sample is not None \
            else self.ambient_pa
        bounds = self._ranges['supply_pressure']
        if self._encode_and_send(self.protocol.encode_supply_state, _bound(pressure, bounds),
                                 _bound(self.supply_setpoint_pa, bounds)):
            self.stats['supply_states_sent'] += 1

    def _send_heartbeats(self):
        if not self.heartbeats_enabled:
            return
        for node in sorted(self._node_ids):
            counts = self.rx_counts[node]
            select = DiagCounter(self._diag_index[node])
            self._diag_index[node] = (self._diag_index[node] + 1) % len(DiagCounter)
            if node == self.config.node_id:
                state, fault = self.state, self.fault_code
            else:  # the regulator has no watchdog and no faults of its own
                state = (FirmwareState.BOOT if self.state is FirmwareState.BOOT
                         else FirmwareState.READY)
                fault = ErrorCode.NO_ERROR
            # Stamped before the send: a receiver in another thread may take the frame
            # before this thread runs on, and no receiver can take it before it is sent.
            sending_at = time.monotonic()
            if self._encode_and_send(self.protocol.encode_heartbeat, state, self.boot_id,
                                     fault, select, min(counts[select], COUNTER_MAX),
                                     node_id=node):
                self.stats['heartbeats_sent'] += 1
                if node == self.config.node_id:
                    self.last_heartbeat_s = sending_at

    def _send_emcy(self, code, register):
        if self._encode_and_send(self.protocol.encode_emcy, code, register,
                                 wrap_tick(self.tick)):
            self.stats['emcy_sent'] += 1


def _clip(value, limit):
    return min(max(float(value), -limit), limit)


def _bound(value, bounds):
    """Saturate a sensor reading to its DBC range, as an ADC would."""
    return min(max(value, bounds[0]), bounds[1])


def _signal_range(database, message_name, signal_name):
    signal = database.get_message_by_name(message_name).get_signal_by_name(signal_name)
    return (float(signal.minimum), float(signal.maximum))


def _cycle_s(database, message_name, fallback):
    cycle_ms = database.get_message_by_name(message_name).cycle_time
    return cycle_ms / 1000.0 if cycle_ms else fallback
