"""
Typed frames and enums of the valve CAN protocol, in SI units.

Each dataclass is one DBC message of ``config/poppet_valve.dbc`` (named by its ``MESSAGE``
class attribute) with physical values; the codec
(:class:`~poppet_valve_ros.can_codec.protocol.ValveProtocol`) converts them to and from
bytes through cantools only. The enums mirror the DBC ``VAL_`` tables; the codec checks at
load time that names and values agree exactly, so the DBC stays the single source of truth.

Every frame has, besides the attributes its class lists, ``node_id`` (int within [1, 15]:
the node id of the sender, or for a command, of the node addressed) and ``e2e_counter`` (int
within [0, 15] or None): the E2E rolling counter on the wire; decoded frames carry the
received one; on encode, None means "the next value of this protocol object's counter".
"""

import dataclasses
import enum
import typing

#: Number of distinct tick values (16 bits); ticks on the wire wrap modulo this.
TICK_MODULUS = 1 << 16


def wrap_tick(tick):
    """
    Reduce an unbounded control tick count to its 16-bit value on the wire.

    Parameters
    ----------
    tick : int
        Control tick count (any integer).

    Returns
    -------
    int within [0, 65535]
        ``tick mod 65536``.

    """
    return int(tick) % TICK_MODULUS


def tick_delta(newer, older):
    """
    Signed difference of two wire ticks, ``newer - older``, modulo 2**16.

    Parameters
    ----------
    newer, older : int within [0, 65535]
        Wire ticks.

    Returns
    -------
    int within [-32768, 32767]
        Ticks from ``older`` to ``newer`` (negative if ``newer`` is in fact older).

    """
    return (int(newer) - int(older) + TICK_MODULUS // 2) % TICK_MODULUS - TICK_MODULUS // 2


class ValveMode(enum.IntEnum):
    """Mode requested by VALVE_COMMAND (DBC ``VAL_`` of VALVE_COMMAND.mode)."""

    #: Coil off (safe state); also arms re-enabling after a watchdog trip.
    DISABLE = 0
    #: Drive the coil with the current setpoint.
    ENABLE = 1
    #: Clear a latched fault, coil off.
    RESET_FAULT = 2
    #: Drive the coil from the valve's own loop (valve-loop mode); the frame is the host's
    #: keep-alive, its current setpoint is ignored.
    VALVE_LOOP = 3


class FirmwareState(enum.IntEnum):
    """Firmware state in NODE_HEARTBEAT (DBC ``VAL_`` of NODE_HEARTBEAT.state)."""

    #: Starting up.
    BOOT = 0
    #: Coil off, commands accepted.
    READY = 1
    #: Coil driven from the command.
    ACTIVE = 2
    #: Coil off after a watchdog trip (leaves on DISABLE then ENABLE).
    SAFE = 3
    #: Coil off with a latched fault (leaves on RESET_FAULT).
    FAULT = 4


class ErrorCode(enum.IntEnum):
    """
    Error codes of NODE_EMCY and NODE_HEARTBEAT (CANopen EMCY groups, DBC ``VAL_`` tables).

    The table is open: a code missing here is still decoded (as a plain int) and still
    means an error, as CANopen manufacturer-specific codes do.
    """

    #: No error; an EMCY with this code announces that the error was reset.
    NO_ERROR = 0x0000
    #: Generic error.
    GENERIC = 0x1000
    #: Coil over-current.
    OVER_CURRENT = 0x2310
    #: Electrical supply voltage out of range.
    SUPPLY_VOLTAGE = 0x3100
    #: Over-temperature.
    OVER_TEMPERATURE = 0x4210
    #: Position or pressure sensor fault.
    SENSOR = 0x7300
    #: CAN receive overrun (frames lost).
    CAN_OVERRUN = 0x8110
    #: CAN controller error passive.
    CAN_PASSIVE = 0x8120
    #: Command watchdog (CANopen life guard / heartbeat error code).
    WATCHDOG = 0x8130
    #: Recovered from CAN bus-off.
    BUS_OFF_RECOVERED = 0x8140
    #: Too many rejected frames (CANopen protocol error group).
    RX_ERRORS = 0x8200
    #: Position following error (CANopen DS402 code).
    FOLLOWING_ERROR = 0x8611
    #: Poppet position beyond its limits (CANopen DS402 reference limit).
    POSITION_LIMIT = 0x8612
    #: Pneumatic supply pressure out of range (manufacturer-specific).
    SUPPLY_PRESSURE = 0xFF01


class DiagCounter(enum.IntEnum):
    """
    Counter carried by a NODE_HEARTBEAT, selected by its multiplexer ``diag_select``.

    The DBC signal of each counter is the lower-case member name (e.g. ``rx_bad_crc``).
    Every counter saturates at 65535.
    """

    #: Command watchdog trips since boot.
    WATCHDOG_TRIPS = 0
    #: Frames at an identifier of this node that it does not receive.
    RX_UNKNOWN_ID = 1
    #: Frames with a wrong data length.
    RX_WRONG_LENGTH = 2
    #: Frames with a wrong E2E CRC.
    RX_BAD_CRC = 3
    #: Frames with a repeated E2E counter.
    RX_REPEATED = 4
    #: Frames whose E2E counter jumped.
    RX_WRONG_SEQUENCE = 5
    #: Frames with a signal out of range.
    RX_OUT_OF_RANGE = 6
    #: Frames that could not be decoded.
    RX_DECODE_ERROR = 7
    #: Frames not used while (re)synchronising (E2E INITIAL or SYNC).
    RX_RESYNC = 8
    #: Commands that answered a tick older than allowed.
    RX_STALE = 9


#: Heartbeat counter in which a receiver counts a frame rejected with a given
#: :class:`~poppet_valve_ros.can_codec.errors.FrameDecodeError` cause.
DIAG_COUNTER_OF_CAUSE = {
    'unknown_id': DiagCounter.RX_UNKNOWN_ID,
    'wrong_length': DiagCounter.RX_WRONG_LENGTH,
    'bad_crc': DiagCounter.RX_BAD_CRC,
    'decode_error': DiagCounter.RX_DECODE_ERROR,
    'out_of_range': DiagCounter.RX_OUT_OF_RANGE,
    'initial': DiagCounter.RX_RESYNC,
    'sync': DiagCounter.RX_RESYNC,
    'repeated': DiagCounter.RX_REPEATED,
    'wrong_sequence': DiagCounter.RX_WRONG_SEQUENCE,
}


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class ValveCommand:
    """
    VALVE_COMMAND, host -> valve, once per received VALVE_STATE.

    Attributes
    ----------
    current_a : float within [-3.2767, 3.2767]
        Coil current setpoint [A] (1 uA resolution).
    mode : ValveMode
        Requested mode.
    tick : int within [0, 65535]
        Tick of the VALVE_STATE this command answers (see :func:`wrap_tick`).

    """

    MESSAGE: typing.ClassVar[str] = 'VALVE_COMMAND'
    node_id: int
    current_a: float
    mode: ValveMode
    tick: int
    e2e_counter: typing.Optional[int] = None


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class ValveState:
    """
    VALVE_STATE, valve -> host, every control tick.

    Attributes
    ----------
    position_m : float within [-0.001, 0.0055535]
        Measured poppet position, 0 at the seat, positive opening [m] (0.1 um resolution).
    current_a : float within [-3.2767, 3.2767]
        Measured coil current [A] (0.1 mA resolution).
    tick : int within [0, 65535]
        Control tick of this sample.
    enabled : bool
        Coil driven from the command (firmware ACTIVE).
    saturated : bool
        Applied current limited by the firmware current limit in this tick.
    watchdog_tripped : bool
        Command watchdog tripped; coil off until DISABLE then ENABLE.
    fault : bool
        Fault latched; cleared only by RESET_FAULT.

    """

    MESSAGE: typing.ClassVar[str] = 'VALVE_STATE'
    node_id: int
    position_m: float
    current_a: float
    tick: int
    enabled: bool = False
    saturated: bool = False
    watchdog_tripped: bool = False
    fault: bool = False
    e2e_counter: typing.Optional[int] = None


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class ValvePressure:
    """
    VALVE_PRESSURE, valve -> host, sent with each VALVE_STATE.

    Attributes
    ----------
    pressure_pa : float within [0, 1.6e6]
        Absolute pressure upstream of the poppet [Pa] (0.1 Pa resolution).
    tick : int within [0, 65535]
        Control tick of this sample: that of the VALVE_STATE it goes with.

    """

    MESSAGE: typing.ClassVar[str] = 'VALVE_PRESSURE'
    node_id: int
    pressure_pa: float
    tick: int
    e2e_counter: typing.Optional[int] = None


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class ValveFlow:
    """
    VALVE_FLOW, valve -> host, every 10 ms of ticks: the rig's mass-flow sensor.

    Attributes
    ----------
    mass_flow_kg_s : float within [0, 0.16777215]
        Mass flow through the valve [kg/s] (0.01 mg/s resolution).
    tick : int within [0, 65535]
        Control tick of this sample.

    """

    MESSAGE: typing.ClassVar[str] = 'VALVE_FLOW'
    node_id: int
    mass_flow_kg_s: float
    tick: int
    e2e_counter: typing.Optional[int] = None


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class Heartbeat:
    """
    NODE_HEARTBEAT, valve or regulator -> host, every 100 ms.

    Attributes
    ----------
    state : FirmwareState
        Firmware state.
    boot_id : int within [0, 255]
        Boot counter, +1 at every start; a change means the node rebooted.
    fault_code : ErrorCode or int within [0, 65535]
        Latched fault (NO_ERROR if none); an int if the code is not in :class:`ErrorCode`.
    diag_select : DiagCounter
        Which counter ``diag_value`` is.
    diag_value : int within [0, 65535]
        Value of that counter (saturating).

    """

    MESSAGE: typing.ClassVar[str] = 'NODE_HEARTBEAT'
    node_id: int
    state: FirmwareState
    boot_id: int
    fault_code: int = ErrorCode.NO_ERROR
    diag_select: DiagCounter = DiagCounter.WATCHDOG_TRIPS
    diag_value: int = 0
    e2e_counter: typing.Optional[int] = None


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class Emergency:
    """
    NODE_EMCY, valve or regulator -> host, on an error and on its reset.

    Attributes
    ----------
    error_code : ErrorCode or int within [0, 65535]
        Error code; NO_ERROR announces the reset of the error. An int if not in the table.
    error_register : int within [0, 255]
        CANopen error register bits (0 generic, 1 current, 2 voltage, 3 temperature,
        4 communication, 5 device profile, 7 manufacturer-specific).
    error_tick : int within [0, 65535]
        Control tick at which the error was detected.
    error_info : int within [0, 255]
        Error-specific detail (0 if unused).

    """

    MESSAGE: typing.ClassVar[str] = 'NODE_EMCY'
    node_id: int
    error_code: int
    error_register: int = 0
    error_tick: int = 0
    error_info: int = 0
    e2e_counter: typing.Optional[int] = None


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class SupplyCommand:
    """
    SUPPLY_COMMAND, host -> regulator, on change and every 100 ms.

    Attributes
    ----------
    setpoint_pa : float within [0, 1.6e6]
        Absolute supply pressure setpoint [Pa] (0.1 Pa resolution); below ambient vents.

    """

    MESSAGE: typing.ClassVar[str] = 'SUPPLY_COMMAND'
    node_id: int
    setpoint_pa: float
    e2e_counter: typing.Optional[int] = None


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class SupplyState:
    """
    SUPPLY_STATE, regulator -> host, every 10 ms.

    Attributes
    ----------
    pressure_pa : float within [0, 1.6e6]
        Measured absolute supply (buffer tank) pressure [Pa] (0.1 Pa resolution).
    setpoint_pa : float within [0, 1.6e6]
        Echo of the absolute setpoint being applied [Pa].

    """

    MESSAGE: typing.ClassVar[str] = 'SUPPLY_STATE'
    node_id: int
    pressure_pa: float
    setpoint_pa: float
    e2e_counter: typing.Optional[int] = None


#: Every frame class, in identifier order of their DBC messages.
FRAME_TYPES = (Emergency, ValveState, ValveCommand, ValvePressure, ValveFlow, SupplyCommand,
               SupplyState, Heartbeat)
