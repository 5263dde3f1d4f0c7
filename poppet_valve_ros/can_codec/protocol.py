"""
The valve CAN protocol: DBC-driven encoding and decoding of typed frames.

``config/poppet_valve.dbc`` is the single source of truth: identifiers, lengths, scaling,
ranges and enum tables come from it and bytes are produced and read only by cantools'
``Message.encode`` / ``Message.decode``. The one byte this module writes itself is the E2E
CRC, which can only be computed once the other bytes are encoded; its position is the DBC
signal ``e2e_crc``, checked at load time to be a whole byte, so writing it is the same as
encoding that signal.

Node ids. Each DBC message is defined at its base identifier; a frame travels at
``base + node_id`` with ``node_id`` within [NodeIdMin, NodeIdMax] = [1, 15] (DBC network
attributes; 0 is reserved as in CANopen). A :class:`ValveProtocol` serves one valve node and
optionally one supply regulator node: which messages belong to which kind of node follows
the DBC transmitters and receivers (``VALVE``, ``REGULATOR``; ``HOST`` is the bridge).

Range policy. On encode, every value is checked against its DBC [min, max] and rejected
with :class:`~poppet_valve_ros.can_codec.errors.FrameEncodeError` (cause ``out_of_range``)
if outside: nothing is clipped silently, saturation is the caller's decision. Values inside
are rounded to the nearest raw step (error at most half a step). On decode, a raw value
outside the DBC range or missing from an enum table is rejected (cause ``out_of_range``),
except the open error-code tables (``error_code``, ``fault_code``), whose unknown codes are
returned as plain ints because an unknown fault is still a fault.

Examples
--------
>>> from poppet_valve_ros.can_codec import ValveMode, ValveProtocol
>>> valve = ValveProtocol(node_id=3)
>>> arbitration_id, data = valve.encode_command(0.125, ValveMode.ENABLE, tick=41)
>>> hex(arbitration_id), len(data)
('0x203', 7)
>>> frame = valve.decode(arbitration_id, data)
>>> frame.current_a, frame.mode.name, frame.tick
(0.125, 'ENABLE', 41)

"""

import math
import numbers
import pathlib

from poppet_valve_ros.can_codec import frames
from poppet_valve_ros.can_codec import valve_loop_layout
from poppet_valve_ros.can_codec.dbc import default_dbc_path
from poppet_valve_ros.can_codec.dbc import E2E_COUNTER_SIGNAL
from poppet_valve_ros.can_codec.dbc import E2E_CRC_SIGNAL
from poppet_valve_ros.can_codec.dbc import KIND_BOOL
from poppet_valve_ros.can_codec.dbc import KIND_ENUM
from poppet_valve_ros.can_codec.dbc import KIND_FLOAT
from poppet_valve_ros.can_codec.dbc import KIND_OPEN_ENUM
from poppet_valve_ros.can_codec.dbc import load_definition
from poppet_valve_ros.can_codec.dbc import REGULATOR_NODE
from poppet_valve_ros.can_codec.dbc import VALVE_NODE
from poppet_valve_ros.can_codec.e2e import e2e_crc
from poppet_valve_ros.can_codec.e2e import E2EChecker
from poppet_valve_ros.can_codec.e2e import E2ECounter
from poppet_valve_ros.can_codec.e2e import E2EStatus
from poppet_valve_ros.can_codec.errors import FrameDecodeError
from poppet_valve_ros.can_codec.errors import FrameEncodeError
from poppet_valve_ros.errors import ValveConfigError

#: Default node id of the supply regulator (valves count up from 1).
DEFAULT_SUPPLY_NODE_ID = 15


class _Stream:
    """One (message, node) served: identifier, data id, sender counter, receiver checker."""

    __slots__ = ('spec', 'node_id', 'arbitration_id', 'data_id', 'counter', 'checker')

    def __init__(self, spec, node_id, checker):
        self.spec = spec
        self.node_id = node_id
        self.arbitration_id = spec.message.frame_id + node_id
        self.data_id = spec.data_id_base + node_id
        self.counter = E2ECounter()
        self.checker = checker


class ValveProtocol:
    """
    Encoder and decoder of the frames of one valve node and, optionally, one regulator node.

    Parameters
    ----------
    node_id : int within [1, 15]
        Node id of the valve.
    dbc_path : str or os.PathLike, optional
        Protocol DBC; default :func:`default_dbc_path`.
    supply_node_id : int within [1, 15] or None, optional
        Node id of the supply regulator (default :data:`DEFAULT_SUPPLY_NODE_ID`, 15); must
        differ from ``node_id``. None: no regulator frames are served.
    e2e_max_delta : int within [1, 14], optional
        ``max_delta`` of every receive-side :class:`~poppet_valve_ros.can_codec.e2e.E2EChecker`
        (default 1).
    e2e_resync_frames : int >= 1, optional
        ``resync_frames`` of every checker (default 1).
    e2e_timeouts_s : mapping of str to float, optional
        NO_DATA timeout [s] per DBC message name (e.g. ``{'VALVE_STATE': 0.01}``); messages
        not named have no timeout.

    Raises
    ------
    poppet_valve_ros.errors.ValveConfigError
        If a node id is out of the DBC range, the two node ids are equal, a timeout names an
        unknown message or is not a positive number, or the DBC is missing, invalid or
        disagrees with the frame classes and enums.

    Notes
    -----
    Not thread-safe: the sender counters and the receiver checkers are plain state; use one
    object per thread (or a lock).

    """

    def __init__(self, node_id, dbc_path=None, *, supply_node_id=DEFAULT_SUPPLY_NODE_ID,
                 e2e_max_delta=1, e2e_resync_frames=1, e2e_timeouts_s=None):
        path = str(pathlib.Path(dbc_path if dbc_path is not None else default_dbc_path())
                   .resolve())
        self._definition = load_definition(path)
        low, high = self._definition.node_id_min, self._definition.node_id_max
        for name, value in (('node_id', node_id), ('supply_node_id', supply_node_id)):
            if value is None and name == 'supply_node_id':
                continue
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) \
                    or not low <= value <= high:
                raise ValveConfigError('%s=%r is not an integer within [%d, %d]'
                                       % (name, value, low, high))
        if supply_node_id == node_id:
            raise ValveConfigError('supply_node_id=%r equals node_id: every node needs its own '
                                   'id (pass another supply_node_id, or None)'
                                   % (supply_node_id,))
        timeouts = dict(e2e_timeouts_s or {})
        unknown = sorted(set(timeouts) - set(self._definition.specs))
        if unknown:
            raise ValveConfigError('e2e_timeouts_s names unknown messages %s; known: %s'
                                   % (unknown, sorted(self._definition.specs)))
        self._node_id = int(node_id)
        self._supply_node_id = None if supply_node_id is None else int(supply_node_id)
        self._rx = {}
        self._tx = {}
        nodes = {VALVE_NODE: self._node_id, REGULATOR_NODE: self._supply_node_id}
        for spec in self._definition.specs.values():
            for kind in sorted(spec.node_kinds):
                if nodes[kind] is None:
                    continue
                checker = E2EChecker(max_delta=e2e_max_delta, resync_frames=e2e_resync_frames,
                                     timeout_s=timeouts.get(spec.name))
                stream = _Stream(spec, nodes[kind], checker)
                self._rx[stream.arbitration_id] = stream
                self._tx[(spec.name, stream.node_id)] = stream
        # Frames of the DBC at node ids this object does not serve: other nodes of a shared
        # bus, told apart from identifiers that are no frame at all; with them the other
        # nodes' valve-loop transfers (ISO-TP, valve_loop_layout).
        served = {stream.node_id for stream in self._rx.values()}
        self._other_ids = frozenset(
            spec.message.frame_id + node for spec in self._definition.specs.values()
            for node in range(low, high + 1)) - set(self._rx) | frozenset(
            can_id for node in range(low, high + 1) if node not in served
            for can_id in valve_loop_layout.transfer_ids(node))

    # -- description -------------------------------------------------------------------

    @property
    def node_id(self):
        """Node id of the valve (int)."""
        return self._node_id

    @property
    def supply_node_id(self):
        """Node id of the supply regulator (int, or None if not served)."""
        return self._supply_node_id

    @property
    def dbc_path(self):
        """Absolute path of the DBC in use (str)."""
        return self._definition.path

    @property
    def database(self):
        """Cantools ``Database`` of the DBC (shared between objects: read it only)."""
        return self._definition.database

    @property
    def node_id_range(self):
        """Node id range (NodeIdMin, NodeIdMax) of the DBC, inclusive (tuple of int)."""
        return (self._definition.node_id_min, self._definition.node_id_max)

    @property
    def streams(self):
        """Every (message name, node id) this object serves (tuple of (str, int))."""
        return tuple(sorted(self._tx))

    def _stream(self, message_name, node_id):
        node_id = self._node_id if node_id is None else node_id
        try:
            return self._tx[(message_name, node_id)]
        except (KeyError, TypeError):
            raise ValveConfigError('(%r, node %r) is not served; served: %s'
                                   % (message_name, node_id, self.streams)) from None

    def arbitration_id(self, message_name, node_id=None):
        """
        CAN identifier of a message of a node: DBC base identifier + node id.

        Parameters
        ----------
        message_name : str
            DBC message name.
        node_id : int, optional
            Node id (default: the valve's).

        Returns
        -------
        int
            11-bit identifier.

        Raises
        ------
        poppet_valve_ros.errors.ValveConfigError
            If this object does not serve that (message, node).

        """
        return self._stream(message_name, node_id).arbitration_id

    def data_id(self, message_name, node_id=None):
        """
        E2E data id of a message of a node: DBC attribute E2EDataId + node id.

        Parameters and errors as :meth:`arbitration_id`.

        Returns
        -------
        int within [0, 65535]
            The data id the CRC covers.

        """
        return self._stream(message_name, node_id).data_id

    def checker(self, message_name, node_id=None):
        """
        Receive-side E2E checker of a message of a node (for its counts and status).

        Parameters and errors as :meth:`arbitration_id`.

        Returns
        -------
        poppet_valve_ros.can_codec.e2e.E2EChecker
            The checker :meth:`receive` uses for that stream.

        """
        return self._stream(message_name, node_id).checker

    # -- encoding ----------------------------------------------------------------------

    def encode(self, frame):
        """
        Encode a frame object into its identifier and bytes, E2E counter and CRC included.

        Parameters
        ----------
        frame : ValveCommand, ValveState, ValvePressure, ValveFlow, Heartbeat, Emergency,
            SupplyCommand or SupplyState
            The frame, in SI units; ``frame.e2e_counter`` None takes (and advances) this
            object's counter of that stream, an int within [0, 15] is sent as given.

        Returns
        -------
        arbitration_id : int
            11-bit CAN identifier.
        data : bytes
            Frame data, DBC message length.

        Raises
        ------
        poppet_valve_ros.can_codec.errors.FrameEncodeError
            ``out_of_range`` if a value lies outside its DBC [min, max] (never clipped);
            ``bad_value`` for a wrong type, NaN, infinity or an unknown enum value;
            ``unknown_node`` if the frame's node id is not served for its message.

        Notes
        -----
        The ``encode_*`` methods build the frame class their docstring names from their
        arguments and encode it with this method: each argument is the field of the same
        name (range and unit in the frame class), ``counter`` is ``e2e_counter`` and
        ``node_id`` None is the valve's; they return what this method returns.

        """
        spec = self._definition.specs.get(getattr(type(frame), 'MESSAGE', None))
        if spec is None or type(frame) is not spec.frame_type:
            raise FrameEncodeError('bad_value', '%r is not a frame of this protocol' % (frame,))
        stream = self._tx.get((spec.name, frame.node_id))
        if stream is None:
            raise FrameEncodeError('unknown_node', '%s for node %r is not served; served: %s'
                                   % (spec.name, frame.node_id, self.streams),
                                   message_name=spec.name, node_id=frame.node_id)
        signals = {}
        for field in spec.fields:
            signals[field.signal] = _to_wire(spec, field, getattr(frame, field.attr), stream)
        if spec.mux_signal is not None:
            field = spec.mux_fields[signals[spec.mux_signal]]
            signals[field.signal] = _to_wire(spec, field, getattr(frame, field.attr), stream)
        if frame.e2e_counter is None:
            counter = stream.counter.value
        else:
            counter = frame.e2e_counter
            if isinstance(counter, bool) or not isinstance(counter, numbers.Integral) \
                    or not 0 <= counter <= 15:
                raise _encode_error('bad_value', spec, stream, 'e2e_counter=%r is not an '
                                    'integer within [0, 15]' % (counter,))
        signals[E2E_COUNTER_SIGNAL] = int(counter)
        signals[E2E_CRC_SIGNAL] = 0
        try:
            # strict=False: every signal is given and was checked against its DBC range
            # above (load_definition proves the coverage), with a better reason than
            # cantools' strict check, which would double the cost of an encode.
            data = bytearray(spec.message.encode(signals, scaling=True, padding=False,
                                                 strict=False))
        except Exception as exc:  # safety net: the checks above should make this unreachable
            raise _encode_error('out_of_range', spec, stream, 'cantools refused: %s'
                                % exc) from exc
        data[spec.crc_index] = e2e_crc(stream.data_id, data, spec.crc_index)
        if frame.e2e_counter is None:
            stream.counter.next_value()
        return stream.arbitration_id, bytes(data)

    def encode_command(self, current_a, mode, tick, *, counter=None):
        """
        Encode a VALVE_COMMAND of the valve node.

        A :class:`~frames.ValveCommand`, see :meth:`encode`.

        """
        return self._encode_fields(frames.ValveCommand, None, counter, current_a=current_a,
                                   mode=mode, tick=tick)

    def encode_state(self, position_m, current_a, tick, *, enabled=False, saturated=False,
                     watchdog_tripped=False, fault=False, counter=None):
        """
        Encode a VALVE_STATE of the valve node.

        A :class:`~frames.ValveState`, see :meth:`encode`.

        """
        return self._encode_fields(frames.ValveState, None, counter, position_m=position_m,
                                   current_a=current_a, tick=tick, enabled=enabled,
                                   saturated=saturated, watchdog_tripped=watchdog_tripped,
                                   fault=fault)

    def encode_pressure(self, pressure_pa, tick, *, counter=None):
        """
        Encode a VALVE_PRESSURE of the valve node.

        A :class:`~frames.ValvePressure`, see :meth:`encode`.

        """
        return self._encode_fields(frames.ValvePressure, None, counter,
                                   pressure_pa=pressure_pa, tick=tick)

    def encode_flow(self, mass_flow_kg_s, tick, *, counter=None):
        """
        Encode a VALVE_FLOW of the valve node.

        A :class:`~frames.ValveFlow`, see :meth:`encode`.

        """
        return self._encode_fields(frames.ValveFlow, None, counter,
                                   mass_flow_kg_s=mass_flow_kg_s, tick=tick)

    def encode_heartbeat(self, state, boot_id, fault_code=frames.ErrorCode.NO_ERROR,
                         diag_select=frames.DiagCounter.WATCHDOG_TRIPS, diag_value=0, *,
                         node_id=None, counter=None):
        """
        Encode a NODE_HEARTBEAT of the valve (default) or of the regulator node.

        A :class:`~frames.Heartbeat`, see :meth:`encode`.

        """
        return self._encode_fields(frames.Heartbeat, node_id, counter, state=state,
                                   boot_id=boot_id, fault_code=fault_code,
                                   diag_select=diag_select, diag_value=diag_value)

    def encode_emcy(self, error_code, error_register=0, error_tick=0, error_info=0, *,
                    node_id=None, counter=None):
        """
        Encode a NODE_EMCY of the valve (default) or of the regulator node.

        A :class:`~frames.Emergency`, see :meth:`encode`.

        """
        return self._encode_fields(frames.Emergency, node_id, counter, error_code=error_code,
                                   error_register=error_register, error_tick=error_tick,
                                   error_info=error_info)

    def encode_supply_command(self, setpoint_pa, *, counter=None):
        """
        Encode a SUPPLY_COMMAND to the regulator node.

        A :class:`~frames.SupplyCommand`, see :meth:`encode`.

        """
        return self._encode_fields(frames.SupplyCommand, self._supply_node_id, counter,
                                   setpoint_pa=setpoint_pa)

    def encode_supply_state(self, pressure_pa, setpoint_pa, *, counter=None):
        """
        Encode a SUPPLY_STATE of the regulator node.

        A :class:`~frames.SupplyState`, see :meth:`encode`.

        """
        return self._encode_fields(frames.SupplyState, self._supply_node_id, counter,
                                   pressure_pa=pressure_pa, setpoint_pa=setpoint_pa)

    def _encode_fields(self, frame_type, node_id, counter, **fields):
        node_id = self._node_id if node_id is None else node_id
        return self.encode(frame_type(node_id=node_id, e2e_counter=counter, **fields))

    # -- decoding ----------------------------------------------------------------------

    def decode(self, arbitration_id, data, *, is_extended_id=False):
        """
        Decode one received frame, statelessly: identifier, length, CRC and ranges.

        Parameters
        ----------
        arbitration_id : int
            CAN identifier.
        data : bytes-like
            Frame data.
        is_extended_id : bool, optional
            True for a 29-bit identifier (never one of ours).

        Returns
        -------
        ValveCommand, ValveState, ValvePressure, ValveFlow, Heartbeat, Emergency, SupplyCommand or
        SupplyState
            The frame, in SI units, with its received ``e2e_counter``.

        Raises
        ------
        poppet_valve_ros.can_codec.errors.FrameDecodeError
            The only exception raised, whatever the input; ``cause`` is one of
            ``unknown_id``, ``other_node``, ``wrong_length``, ``bad_crc``, ``decode_error``,
            ``out_of_range`` (see :data:`~poppet_valve_ros.can_codec.errors.DECODE_CAUSES`).

        """
        stream, data = self._lookup(arbitration_id, data, is_extended_id)
        if not self._crc_ok(stream, data):
            raise _bad_crc_error(stream, data)
        return self._build(stream, self._signals(stream, data))

    def receive(self, arbitration_id, data, now, *, is_extended_id=False):
        """
        Decode one received frame and judge it with its stream's E2E checker.

        Only a frame classified VALID is returned; see :mod:`poppet_valve_ros.can_codec.e2e`
        for the rules. The E2E classification comes before the range check, so a frame
        that is VALID but out of range still advances the sequence.

        Parameters
        ----------
        arbitration_id, data, is_extended_id
            As for :meth:`decode`.
        now : float
            Receive time [s] (e.g. the frame's timestamp, monotonic).

        Returns
        -------
        ValveCommand, ValveState, ValvePressure, ValveFlow, Heartbeat, Emergency, SupplyCommand or
        SupplyState
            The VALID frame, in SI units.

        Raises
        ------
        poppet_valve_ros.can_codec.errors.FrameDecodeError
            The only exception raised; ``cause`` as for :meth:`decode` plus ``initial``,
            ``sync``, ``repeated`` and ``wrong_sequence``; ``e2e_status`` is set for every
            E2E cause (``bad_crc`` is WRONG_CRC).

        """
        stream, data = self._lookup(arbitration_id, data, is_extended_id)
        if not self._crc_ok(stream, data):
            stream.checker.check(False, None, now)
            raise _bad_crc_error(stream, data)
        signals = self._signals(stream, data)
        status = stream.checker.check(True, signals[E2E_COUNTER_SIGNAL], now)
        if status is not E2EStatus.VALID:
            raise _decode_error(status.value, stream, 'E2E counter %d after reference %r: %s'
                                % (signals[E2E_COUNTER_SIGNAL], stream.checker.reference,
                                   status.name), status)
        return self._build(stream, signals)

    def check_timeouts(self, now):
        """
        Run every stream's E2E timeout and list the streams without data.

        Parameters
        ----------
        now : float
            Current time [s], on the clock given to :meth:`receive`.

        Returns
        -------
        list of (str, int)
            (message name, node id) of every stream that is NO_DATA at ``now`` after having
            had a frame; streams without a timeout are never listed.

        """
        return [(stream.spec.name, stream.node_id) for stream in self._tx.values()
                if stream.checker.check_timeout(now)]

    def _lookup(self, arbitration_id, data, is_extended_id):
        stream = None
        if not is_extended_id and isinstance(arbitration_id, numbers.Integral):
            stream = self._rx.get(arbitration_id)
        if stream is None and not is_extended_id and arbitration_id in self._other_ids:
            raise FrameDecodeError('other_node', 'identifier %#x is a frame of another node '
                                   '(served: %s)' % (arbitration_id, sorted(
                                       {s.node_id for s in self._rx.values()})),
                                   arbitration_id=arbitration_id)
        if stream is None:
            raise FrameDecodeError('unknown_id', 'identifier %r%s is not a frame of node(s) %s'
                                   % (arbitration_id, ' (extended)' if is_extended_id else '',
                                      sorted({s.node_id for s in self._rx.values()})),
                                   arbitration_id=arbitration_id)
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise _decode_error('decode_error', stream, 'data of type %s is not bytes-like'
                                % type(data).__name__)
        data = bytes(data)
        if len(data) != stream.spec.message.length:
            raise _decode_error('wrong_length', stream, '%d data bytes, %s has %d'
                                % (len(data), stream.spec.name, stream.spec.message.length))
        return stream, data

    @staticmethod
    def _crc_ok(stream, data):
        index = stream.spec.crc_index
        return e2e_crc(stream.data_id, data, index) == data[index]

    @staticmethod
    def _signals(stream, data):
        try:
            return stream.spec.message.decode(data, decode_choices=False, scaling=True,
                                              allow_truncated=False, allow_excess=False)
        except Exception as exc:  # cantools raises several types on hostile bytes
            raise _decode_error('decode_error', stream, 'cantools cannot decode %s: %s'
                                % (data.hex(), exc)) from exc

    def _build(self, stream, signals):
        spec = stream.spec
        values = {}
        for field in spec.fields:
            values[field.attr] = _from_wire(stream, field, signals[field.signal])
        if spec.mux_signal is not None:
            field = spec.mux_fields[signals[spec.mux_signal]]
            values[field.attr] = _from_wire(stream, field, signals[field.signal])
        return spec.frame_type(node_id=stream.node_id, e2e_counter=signals[E2E_COUNTER_SIGNAL],
                               **values)


def _encode_error(cause, spec, stream, text):
    return FrameEncodeError(cause, '%s node %d: %s' % (spec.name, stream.node_id, text),
                            arbitration_id=stream.arbitration_id, message_name=spec.name,
                            node_id=stream.node_id)


def _decode_error(cause, stream, text, e2e_status=None):
    return FrameDecodeError(cause, '%s node %d (id %#x): %s'
                            % (stream.spec.name, stream.node_id, stream.arbitration_id, text),
                            e2e_status=e2e_status, arbitration_id=stream.arbitration_id,
                            message_name=stream.spec.name, node_id=stream.node_id)


def _bad_crc_error(stream, data):
    return _decode_error('bad_crc', stream, 'E2E CRC 0x%02x does not match data id 0x%04x'
                         % (data[stream.spec.crc_index], stream.data_id), E2EStatus.WRONG_CRC)


def _to_wire(spec, field, value, stream):
    """Check one frame value against its DBC signal and return the value cantools encodes."""
    name = '%s=%r' % (field.attr, value)
    if field.kind == KIND_BOOL:
        if value is True or value is False or (isinstance(value, numbers.Integral)
                                               and value in (0, 1)):
            return int(value)
        raise _encode_error('bad_value', spec, stream, '%s is not a bool' % name)
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise _encode_error('bad_value', spec, stream, '%s is not a number' % name)
    if field.kind == KIND_FLOAT:
        value = float(value)
        if not math.isfinite(value):
            raise _encode_error('bad_value', spec, stream, '%s is not finite' % name)
    elif not isinstance(value, numbers.Integral):
        raise _encode_error('bad_value', spec, stream, '%s is not an integer' % name)
    else:
        value = int(value)
        if field.kind == KIND_ENUM and value not in field.choices:
            raise _encode_error('bad_value', spec, stream, '%s is not one of %s of signal %s'
                                % (name, sorted(field.choices), field.signal))
    if not field.minimum <= value <= field.maximum:
        raise _encode_error('out_of_range', spec, stream,
                            '%s outside [%r, %r] %s of signal %s (values are not clipped)'
                            % (name, field.minimum, field.maximum, field.unit, field.signal))
    return value


def _from_wire(stream, field, value):
    """Check one decoded signal value against its DBC range and return the frame value."""
    if not field.minimum - field.tolerance <= value <= field.maximum + field.tolerance:
        raise _decode_error('out_of_range', stream, '%s=%r outside [%r, %r] %s'
                            % (field.signal, value, field.minimum, field.maximum, field.unit))
    if field.kind == KIND_FLOAT:
        return float(value)
    if field.kind == KIND_BOOL:
        return bool(value)
    if field.kind == KIND_ENUM:
        if value not in field.choices:
            raise _decode_error('out_of_range', stream, '%s=%r is not one of %s'
                                % (field.signal, value, sorted(field.choices)))
        return field.enum(value)
    if field.kind == KIND_OPEN_ENUM and value in field.choices:
        return field.enum(value)
    return int(value)
