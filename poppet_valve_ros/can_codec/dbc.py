"""
Loading of the protocol DBC and its check against the frame classes and enums.

The DBC (``config/poppet_valve.dbc``) is loaded once per path with cantools in strict mode
and checked before any frame is encoded: classic CAN frames with 11-bit identifiers, every
signal little-endian with a [min|max] on its raw grid and representable in its bits, the
E2E signals where the codec expects them (``e2e_crc`` one whole byte, ``e2e_counter`` four
bits), a data id base per message, node id range attributes, identifier ranges that do not
overlap, data ids that share their high byte and differ in their low byte (which makes the
CRC of every (message, node) pair distinct), ``VAL_`` tables equal to the Python enums, and
no signal that no frame field maps. A DBC that fails any check raises
:class:`~poppet_valve_ros.errors.ValveConfigError` naming the file and the problem.
"""

import dataclasses
import functools
import os
import pathlib
import sys
import typing

import cantools

from poppet_valve_ros.can_codec import frames
from poppet_valve_ros.errors import ValveConfigError

#: File name of the protocol DBC.
DBC_FILE_NAME = 'poppet_valve.dbc'
#: ROS package whose ``share/<package>/config`` holds the installed DBC.
PACKAGE_NAME = 'poppet_valve_ros'
#: Largest classic CAN data length [byte].
CLASSIC_CAN_MAX_DLC = 8
#: Largest 11-bit identifier.
STANDARD_ID_MAX = 0x7FF
#: DBC name of the E2E CRC signal, present in every message.
E2E_CRC_SIGNAL = 'e2e_crc'
#: DBC name of the E2E counter signal, present in every message.
E2E_COUNTER_SIGNAL = 'e2e_counter'
#: DBC message attribute holding the E2E data id base (data id = base + node id).
DATA_ID_ATTRIBUTE = 'E2EDataId'
#: DBC network attributes bounding the node id.
NODE_ID_MIN_ATTRIBUTE = 'NodeIdMin'
NODE_ID_MAX_ATTRIBUTE = 'NodeIdMax'
#: DBC node names of the two kinds of node and of the host.
VALVE_NODE = 'VALVE'
REGULATOR_NODE = 'REGULATOR'
HOST_NODE = 'HOST'

# Kinds of frame field: how a Python value maps to a DBC signal value.
KIND_FLOAT = 'float'          # physical value, float [SI unit of the signal]
KIND_INT = 'int'              # integer count, scale 1 offset 0
KIND_BOOL = 'bool'            # 1-bit flag
KIND_ENUM = 'enum'            # closed VAL_ table: values outside are rejected
KIND_OPEN_ENUM = 'open_enum'  # open VAL_ table: unknown codes pass as plain ints
KIND_MUX_VALUE = 'mux_value'  # value of the multiplexed signal selected by the multiplexer
# Largest distance of a DBC bound from the raw grid [raw steps].
_GRID_TOLERANCE = 1e-6

# (attribute of the frame class, DBC signal, kind, enum class) per DBC message. The value of a
# multiplexed message (NODE_HEARTBEAT) travels in the signal named after the lower-case
# name of the DiagCounter member its multiplexer selects.
_LAYOUTS = {
    'NODE_EMCY': (frames.Emergency, (
        ('error_code', 'error_code', KIND_OPEN_ENUM, frames.ErrorCode),
        ('error_register', 'error_register', KIND_INT, None),
        ('error_tick', 'error_tick', KIND_INT, None),
        ('error_info', 'error_info', KIND_INT, None))),
    'VALVE_STATE': (frames.ValveState, (
        ('position_m', 'position', KIND_FLOAT, None),
        ('current_a', 'current', KIND_FLOAT, None),
        ('tick', 'tick', KIND_INT, None),
        ('enabled', 'enabled', KIND_BOOL, None),
        ('saturated', 'saturated', KIND_BOOL, None),
        ('watchdog_tripped', 'watchdog_tripped', KIND_BOOL, None),
        ('fault', 'fault', KIND_BOOL, None))),
    'VALVE_COMMAND': (frames.ValveCommand, (
        ('current_a', 'current_setpoint', KIND_FLOAT, None),
        ('mode', 'mode', KIND_ENUM, frames.ValveMode),
        ('tick', 'tick', KIND_INT, None))),
    'VALVE_PRESSURE': (frames.ValvePressure, (
        ('pressure_pa', 'upstream_pressure', KIND_FLOAT, None),
        ('tick', 'tick', KIND_INT, None))),
    'VALVE_FLOW': (frames.ValveFlow, (
        ('mass_flow_kg_s', 'mass_flow', KIND_FLOAT, None),
        ('tick', 'tick', KIND_INT, None))),
    'SUPPLY_COMMAND': (frames.SupplyCommand, (
        ('setpoint_pa', 'pressure_setpoint', KIND_FLOAT, None),)),
    'SUPPLY_STATE': (frames.SupplyState, (
        ('pressure_pa', 'supply_pressure', KIND_FLOAT, None),
        ('setpoint_pa', 'pressure_setpoint', KIND_FLOAT, None))),
    'NODE_HEARTBEAT': (frames.Heartbeat, (
        ('state', 'state', KIND_ENUM, frames.FirmwareState),
        ('boot_id', 'boot_id', KIND_INT, None),
        ('fault_code', 'fault_code', KIND_OPEN_ENUM, frames.ErrorCode),
        ('diag_select', 'diag_select', KIND_ENUM, frames.DiagCounter),
        ('diag_value', None, KIND_MUX_VALUE, None))),
}


def default_dbc_path():
    """
    Find the protocol DBC: in the source tree, then installed under ``share/``.

    Searched in order: ``<repository>/config/poppet_valve.dbc`` (source tree and editable
    install), then ``<prefix>/share/poppet_valve_ros/config/poppet_valve.dbc`` for each
    prefix of ``AMENT_PREFIX_PATH`` and for ``sys.prefix``.

    Returns
    -------
    pathlib.Path
        Path of the first DBC found.

    Raises
    ------
    poppet_valve_ros.errors.ValveConfigError
        If none of the candidates exists (the message lists them).

    """
    candidates = [pathlib.Path(__file__).resolve().parents[2] / 'config' / DBC_FILE_NAME]
    prefixes = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    for prefix in prefixes + [sys.prefix]:
        candidates.append(pathlib.Path(prefix) / 'share' / PACKAGE_NAME / 'config'
                          / DBC_FILE_NAME)
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise ValveConfigError('%s not found; looked at: %s'
                           % (DBC_FILE_NAME, ', '.join(str(c) for c in candidates)))


@dataclasses.dataclass(frozen=True)
class FieldSpec:
    """
    How one attribute of a frame class maps to one DBC signal.

    Attributes
    ----------
    attr : str
        Attribute of the frame class.
    signal : str
        DBC signal name.
    kind : str
        One of the ``KIND_*`` constants.
    enum : type or None
        Enum class of ``KIND_ENUM`` and ``KIND_OPEN_ENUM`` fields.
    minimum, maximum : float
        DBC [min|max] of the signal [its unit].
    unit : str
        DBC unit of the signal.
    tolerance : float
        Half a raw step [its unit]; decoded values lie on the raw grid, so a value beyond a
        bound by more than this is out of range.
    choices : frozenset of int
        Raw values of the signal's ``VAL_`` table (empty if none).

    """

    attr: str
    signal: str
    kind: str
    enum: typing.Optional[type]
    minimum: float
    maximum: float
    unit: str
    tolerance: float
    choices: frozenset


@dataclasses.dataclass(frozen=True)
class MessageSpec:
    """
    One DBC message, checked, with what the codec needs to encode and decode it.

    Attributes
    ----------
    name : str
        DBC message name.
    message : cantools.database.can.Message
        The cantools message (base identifier, length, signals).
    frame_type : type
        Frame class of :mod:`~poppet_valve_ros.can_codec.frames`.
    fields : tuple of FieldSpec
        Fields other than the E2E signals and the multiplexed value.
    crc_index : int
        Byte index of ``e2e_crc``.
    data_id_base : int
        DBC attribute E2EDataId; the data id of node n is ``data_id_base + n``.
    node_kinds : frozenset of str
        :data:`VALVE_NODE` and/or :data:`REGULATOR_NODE`: whose node id the frame carries.
    mux_signal : str or None
        Multiplexer signal, if the message is multiplexed.
    mux_fields : dict of int to FieldSpec
        Multiplexer value -> field of the signal it selects.

    """

    name: str
    message: typing.Any
    frame_type: type
    fields: tuple
    crc_index: int
    data_id_base: int
    node_kinds: frozenset
    mux_signal: typing.Optional[str]
    mux_fields: dict


@dataclasses.dataclass(frozen=True)
class Definition:
    """
    A loaded and checked protocol DBC.

    Attributes
    ----------
    path : str
        Absolute path of the DBC.
    database : cantools.database.can.Database
        The cantools database (shared: read it only).
    node_id_min, node_id_max : int
        Node id range (DBC attributes NodeIdMin, NodeIdMax), inclusive.
    specs : dict of str to MessageSpec
        Every message by name.

    """

    path: str
    database: typing.Any
    node_id_min: int
    node_id_max: int
    specs: dict


def _config_error(path, text):
    return ValveConfigError('%s: %s' % (path, text))


def _make_field(path, message, attr, signal_name, kind, enum_type):
    try:
        signal = message.get_signal_by_name(signal_name)
    except KeyError:
        raise _config_error(path, 'message %s has no signal %s' % (message.name, signal_name))
    if signal.byte_order != 'little_endian':
        raise _config_error(path, '%s.%s is not little-endian' % (message.name, signal_name))
    if signal.minimum is None or signal.maximum is None:
        raise _config_error(path, '%s.%s has no [min|max]' % (message.name, signal_name))
    scale = float(signal.conversion.scale)
    offset = float(signal.conversion.offset)
    if signal.is_signed:
        raw_low, raw_high = -(1 << (signal.length - 1)), (1 << (signal.length - 1)) - 1
    else:
        raw_low, raw_high = 0, (1 << signal.length) - 1
    for bound in (signal.minimum, signal.maximum):
        steps = (bound - offset) / scale
        if abs(steps - round(steps)) > _GRID_TOLERANCE:
            raise _config_error(path, '%s.%s bound %r is not on the raw grid'
                                % (message.name, signal_name, bound))
        if not raw_low <= round(steps) <= raw_high:
            raise _config_error(path, '%s.%s bound %r does not fit in %d bits'
                                % (message.name, signal_name, bound, signal.length))
    choices = frozenset(signal.choices or ())
    if kind in (KIND_INT, KIND_OPEN_ENUM, KIND_ENUM, KIND_BOOL) and (scale != 1 or offset != 0):
        raise _config_error(path, '%s.%s must have scale 1, offset 0'
                            % (message.name, signal_name))
    if kind == KIND_BOOL and signal.length != 1:
        raise _config_error(path, '%s.%s must be 1 bit' % (message.name, signal_name))
    if kind in (KIND_ENUM, KIND_OPEN_ENUM):
        table = {value: str(name) for value, name in (signal.choices or {}).items()}
        expected = {member.value: member.name for member in enum_type}
        if table != expected:
            raise _config_error(path, 'VAL_ table of %s.%s %r differs from %s %r'
                                % (message.name, signal_name, table, enum_type.__name__,
                                   expected))
    return FieldSpec(attr=attr, signal=signal_name, kind=kind, enum=enum_type,
                     minimum=float(signal.minimum), maximum=float(signal.maximum),
                     unit=signal.unit or '', tolerance=abs(scale) / 2, choices=choices)


def _message_spec(path, message, frame_type, layout):
    name = message.name
    if message.is_extended_frame or message.is_fd or message.length > CLASSIC_CAN_MAX_DLC:
        raise _config_error(path, '%s is not a classic CAN frame with an 11-bit id' % name)
    try:
        crc = message.get_signal_by_name(E2E_CRC_SIGNAL)
        counter = message.get_signal_by_name(E2E_COUNTER_SIGNAL)
    except KeyError:
        raise _config_error(path, '%s lacks %s or %s'
                            % (name, E2E_CRC_SIGNAL, E2E_COUNTER_SIGNAL))
    if (crc.length != 8 or crc.start % 8 or crc.is_signed or crc.byte_order != 'little_endian'
            or crc.conversion.scale != 1 or crc.conversion.offset != 0 or crc.multiplexer_ids):
        raise _config_error(path, '%s.%s must be one whole unsigned byte'
                            % (name, E2E_CRC_SIGNAL))
    if (counter.length != 4 or counter.is_signed or counter.conversion.scale != 1
            or counter.conversion.offset != 0 or counter.multiplexer_ids):
        raise _config_error(path, '%s.%s must be a 4-bit unsigned count'
                            % (name, E2E_COUNTER_SIGNAL))
    attribute = message.dbc.attributes.get(DATA_ID_ATTRIBUTE) if message.dbc else None
    if attribute is None:
        raise _config_error(path, '%s has no %s attribute' % (name, DATA_ID_ATTRIBUTE))
    senders = set(message.senders)
    receivers = {r for signal in message.signals for r in signal.receivers}
    kinds = frozenset((senders | receivers) - {HOST_NODE})
    if not kinds or not kinds <= {VALVE_NODE, REGULATOR_NODE}:
        raise _config_error(path, '%s: nodes %r are not HOST plus %s and/or %s'
                            % (name, sorted(senders | receivers), VALVE_NODE, REGULATOR_NODE))
    fields = []
    mux_signal = None
    mux_fields = {}
    for attr, signal_name, kind, enum_type in layout:
        if kind == KIND_MUX_VALUE:
            continue
        fields.append(_make_field(path, message, attr, signal_name, kind, enum_type))
    covered = {f.signal for f in fields} | {E2E_CRC_SIGNAL, E2E_COUNTER_SIGNAL}
    mux_layout = [entry for entry in layout if entry[2] == KIND_MUX_VALUE]
    if mux_layout:
        selector = next(f for f in fields if f.enum is frames.DiagCounter)
        mux_signal = selector.signal
        if not message.get_signal_by_name(mux_signal).is_multiplexer:
            raise _config_error(path, '%s.%s is not the multiplexer' % (name, mux_signal))
        for member in selector.enum:
            signal_name = member.name.lower()
            field = _make_field(path, message, mux_layout[0][0], signal_name, KIND_INT, None)
            signal = message.get_signal_by_name(signal_name)
            if list(signal.multiplexer_ids or ()) != [member.value]:
                raise _config_error(path, '%s.%s is not multiplexed by %s = %d'
                                    % (name, signal_name, mux_signal, member.value))
            mux_fields[member.value] = field
            covered.add(signal_name)
    missing = sorted({s.name for s in message.signals} - covered)
    if missing:
        raise _config_error(path, '%s has signals no frame field maps: %s' % (name, missing))
    return MessageSpec(name=name, message=message, frame_type=frame_type, fields=tuple(fields),
                       crc_index=crc.start // 8, data_id_base=int(attribute.value),
                       node_kinds=kinds, mux_signal=mux_signal, mux_fields=mux_fields)


@functools.lru_cache(maxsize=8)
def load_definition(path):
    """
    Load a protocol DBC with cantools (strict mode) and check it; cached per path.

    Parameters
    ----------
    path : str
        Absolute path of the DBC.

    Returns
    -------
    Definition
        The checked definition (shared between callers: read it only).

    Raises
    ------
    poppet_valve_ros.errors.ValveConfigError
        If the file cannot be read or parsed, or fails a check of the module docstring.

    """
    try:
        database = cantools.database.load_file(path, database_format='dbc', strict=True)
    except OSError as exc:
        raise _config_error(path, 'cannot read the DBC: %s' % exc) from exc
    except Exception as exc:  # cantools raises parser-specific errors of many types
        raise _config_error(path, 'not a valid DBC: %s' % exc) from exc
    attributes = database.dbc.attributes if database.dbc else {}
    try:
        node_id_min = int(attributes[NODE_ID_MIN_ATTRIBUTE].value)
        node_id_max = int(attributes[NODE_ID_MAX_ATTRIBUTE].value)
    except KeyError:
        raise _config_error(path, 'network attributes %s and %s are required'
                            % (NODE_ID_MIN_ATTRIBUTE, NODE_ID_MAX_ATTRIBUTE))
    if not 0 <= node_id_min <= node_id_max:
        raise _config_error(path, 'node id range [%d, %d] is empty' % (node_id_min,
                                                                       node_id_max))
    names = {m.name for m in database.messages}
    if names != set(_LAYOUTS):
        raise _config_error(path, 'messages %s expected, found %s'
                            % (sorted(_LAYOUTS), sorted(names)))
    specs = {}
    for message in database.messages:
        frame_type, layout = _LAYOUTS[message.name]
        specs[message.name] = _message_spec(path, message, frame_type, layout)
    # Identifier ranges [base + min, base + max] and data id ranges must not overlap.
    for what, base_of in (('identifier', lambda s: s.message.frame_id),
                          ('data id', lambda s: s.data_id_base)):
        spans = sorted((base_of(s) + node_id_min, base_of(s) + node_id_max, s.name)
                       for s in specs.values())
        limit = STANDARD_ID_MAX if what == 'identifier' else 0xFFFF
        for (lo, hi, name), following in zip(spans, spans[1:] + [(limit + 1, 0, None)]):
            if hi >= following[0] or hi > limit:
                raise _config_error(path, '%s range [%#x, %#x] of %s overlaps %s or exceeds '
                                    '%#x' % (what, lo, hi, name, following[2], limit))
    # Same high byte, distinct low bytes: then no two (message, node) pairs share a CRC class
    # (e2e module docstring), so a frame intact for one is never CRC-valid for another.
    data_ids = [s.data_id_base + node for s in specs.values()
                for node in range(node_id_min, node_id_max + 1)]
    if len({d >> 8 for d in data_ids}) != 1 or len(set(data_ids)) != len(data_ids):
        raise _config_error(path, 'the data ids (E2EDataId + node id) must share their high '
                            'byte and differ in their low byte; they span %#06x..%#06x'
                            % (min(data_ids), max(data_ids)))
    return Definition(path=path, database=database, node_id_min=node_id_min,
                      node_id_max=node_id_max, specs=specs)
