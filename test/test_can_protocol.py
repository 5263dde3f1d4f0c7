"""Tests of the valve CAN protocol: the DBC, the codec's round trips and hostile input."""

import ast
import doctest
import json
import math
import pathlib
import random
import subprocess
import sys

import cantools
from poppet_valve_ros.can_codec import dbc as dbc_module
from poppet_valve_ros.can_codec import e2e as e2e_module
from poppet_valve_ros.can_codec import frames as frames_module
from poppet_valve_ros.can_codec import protocol as protocol_module
from poppet_valve_ros.can_codec.e2e import e2e_crc
from poppet_valve_ros.can_codec.errors import DECODE_CAUSES
from poppet_valve_ros.can_codec.errors import FrameDecodeError
from poppet_valve_ros.can_codec.errors import FrameEncodeError
from poppet_valve_ros.can_codec.errors import FrameError
from poppet_valve_ros.can_codec.frames import DiagCounter
from poppet_valve_ros.can_codec.frames import Emergency
from poppet_valve_ros.can_codec.frames import ErrorCode
from poppet_valve_ros.can_codec.frames import FirmwareState
from poppet_valve_ros.can_codec.frames import Heartbeat
from poppet_valve_ros.can_codec.frames import SupplyCommand
from poppet_valve_ros.can_codec.frames import SupplyState
from poppet_valve_ros.can_codec.frames import tick_delta
from poppet_valve_ros.can_codec.frames import ValveCommand
from poppet_valve_ros.can_codec.frames import ValveMode
from poppet_valve_ros.can_codec.frames import ValveFlow
from poppet_valve_ros.can_codec.frames import ValvePressure
from poppet_valve_ros.can_codec.frames import ValveState
from poppet_valve_ros.can_codec.frames import wrap_tick
from poppet_valve_ros.can_codec.protocol import default_dbc_path
from poppet_valve_ros.can_codec.protocol import ValveProtocol
from poppet_valve_ros.errors import ValveCommError
from poppet_valve_ros.errors import ValveConfigError
import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
DBC_PATH = REPO / 'config' / 'poppet_valve.dbc'
VALVE_NODE = 3
SUPPLY_NODE = 15

#: Physical fields of each frame class -> (DBC message, DBC signal). Written out here, not
#: taken from the codec, so the test checks the codec's mapping against an independent one.
NUMERIC_FIELDS = {
    ValveCommand: ('VALVE_COMMAND', {'current_a': 'current_setpoint', 'tick': 'tick'}),
    ValveState: ('VALVE_STATE', {'position_m': 'position', 'current_a': 'current',
                                 'tick': 'tick'}),
    ValvePressure: ('VALVE_PRESSURE', {'pressure_pa': 'upstream_pressure', 'tick': 'tick'}),
    ValveFlow: ('VALVE_FLOW', {'mass_flow_kg_s': 'mass_flow', 'tick': 'tick'}),
    SupplyCommand: ('SUPPLY_COMMAND', {'setpoint_pa': 'pressure_setpoint'}),
    SupplyState: ('SUPPLY_STATE', {'pressure_pa': 'supply_pressure',
                                   'setpoint_pa': 'pressure_setpoint'}),
    Heartbeat: ('NODE_HEARTBEAT', {'boot_id': 'boot_id', 'fault_code': 'fault_code',
                                   'diag_value': 'rx_bad_crc'}),
    Emergency: ('NODE_EMCY', {'error_code': 'error_code', 'error_register': 'error_register',
                              'error_tick': 'error_tick', 'error_info': 'error_info'}),
}
#: Resolution requirements of the brief: largest allowed LSB per (message, signal) [unit].
MAX_LSB = {
    ('VALVE_COMMAND', 'current_setpoint'): 1e-4,
    ('VALVE_STATE', 'position'): 1e-7,
    ('VALVE_STATE', 'current'): 1e-3,
    ('VALVE_PRESSURE', 'upstream_pressure'): 1.0,
    ('VALVE_FLOW', 'mass_flow'): 1e-7,
    ('SUPPLY_COMMAND', 'pressure_setpoint'): 1.0,
    ('SUPPLY_STATE', 'supply_pressure'): 1.0,
    ('SUPPLY_STATE', 'pressure_setpoint'): 1.0,
}
#: Ranges the brief requires each physical signal to cover [unit].
MIN_RANGE = {
    ('VALVE_COMMAND', 'current_setpoint'): (-3.0, 3.0),
    ('VALVE_STATE', 'position'): (-1e-3, 5e-3),
    ('VALVE_STATE', 'current'): (-3.0, 3.0),
    ('VALVE_PRESSURE', 'upstream_pressure'): (0.0, 1e6),
    ('VALVE_FLOW', 'mass_flow'): (0.0, 0.05),
    ('SUPPLY_COMMAND', 'pressure_setpoint'): (0.0, 1e6),
    ('SUPPLY_STATE', 'supply_pressure'): (0.0, 1e6),
    ('SUPPLY_STATE', 'pressure_setpoint'): (0.0, 1e6),
}
#: Base identifier of each message (CANopen-style function codes).
BASE_IDS = {'NODE_EMCY': 0x080, 'VALVE_STATE': 0x180, 'VALVE_COMMAND': 0x200,
            'VALVE_PRESSURE': 0x280, 'SUPPLY_COMMAND': 0x300, 'SUPPLY_STATE': 0x380,
            'VALVE_FLOW': 0x480, 'NODE_HEARTBEAT': 0x700}
#: E2E data id base of each message: high byte protocol version 1, then the message code.
DATA_ID_BASES = {'NODE_EMCY': 0x100, 'VALVE_STATE': 0x110, 'VALVE_COMMAND': 0x120,
                 'VALVE_PRESSURE': 0x130, 'SUPPLY_COMMAND': 0x140, 'SUPPLY_STATE': 0x150,
                 'NODE_HEARTBEAT': 0x160, 'VALVE_FLOW': 0x170}
#: Frames sent by the regulator node rather than the valve node.
SUPPLY_FRAMES = (SupplyCommand, SupplyState)
SUPPLY_NAMES = ('SUPPLY_COMMAND', 'SUPPLY_STATE')


@pytest.fixture(scope='module')
def database():
    """Return the protocol DBC loaded with cantools in strict mode."""
    return cantools.database.load_file(str(DBC_PATH), strict=True)


@pytest.fixture
def proto():
    """Return a protocol object for valve node 3 and regulator node 15."""
    return ValveProtocol(VALVE_NODE, DBC_PATH, supply_node_id=SUPPLY_NODE)


def _node_of(frame_type):
    return SUPPLY_NODE if frame_type in SUPPLY_FRAMES else VALVE_NODE


def _signal(database, frame_type, attr):
    message_name, mapping = NUMERIC_FIELDS[frame_type]
    return database.get_message_by_name(message_name).get_signal_by_name(mapping[attr])


def _defaults(frame_type):
    """Return valid values for every field of a frame class except node id and counter."""
    return {
        ValveCommand: dict(current_a=0.0, mode=ValveMode.ENABLE, tick=0),
        ValveState: dict(position_m=0.0, current_a=0.0, tick=0),
        ValvePressure: dict(pressure_pa=101_325.0, tick=0),
        ValveFlow: dict(mass_flow_kg_s=0.0, tick=0),
        SupplyCommand: dict(setpoint_pa=101_325.0),
        SupplyState: dict(pressure_pa=101_325.0, setpoint_pa=101_325.0),
        Heartbeat: dict(state=FirmwareState.READY, boot_id=0,
                        diag_select=DiagCounter.RX_BAD_CRC),
        Emergency: dict(error_code=ErrorCode.GENERIC),
    }[frame_type]


def _random_frame(rng, frame_type, database, node_id=None):
    """Return a frame with every numeric field uniform in its DBC range."""
    values = dict(_defaults(frame_type))
    for attr in NUMERIC_FIELDS[frame_type][1]:
        signal = _signal(database, frame_type, attr)
        if signal.conversion.scale == 1 and signal.conversion.offset == 0:
            values[attr] = rng.randint(int(signal.minimum), int(signal.maximum))
        else:
            values[attr] = rng.uniform(signal.minimum, signal.maximum)
    if frame_type is ValveCommand:
        values['mode'] = rng.choice(list(ValveMode))
    if frame_type is ValveState:
        for flag in ('enabled', 'saturated', 'watchdog_tripped', 'fault'):
            values[flag] = rng.random() < 0.5
    if frame_type is Heartbeat:
        values['state'] = rng.choice(list(FirmwareState))
        values['diag_select'] = rng.choice(list(DiagCounter))
    return frame_type(node_id=_node_of(frame_type) if node_id is None else node_id, **values)


def _valid_frames(proto, database, count, seed):
    """Return ``count`` encoded random frames of every kind, in turn: (frame, id, data)."""
    rng = random.Random(seed)
    result = []
    for index in range(count):
        frame_type = frames_module.FRAME_TYPES[index % len(frames_module.FRAME_TYPES)]
        node_id = proto.supply_node_id if frame_type in SUPPLY_FRAMES else proto.node_id
        frame = _random_frame(rng, frame_type, database, node_id)
        arbitration_id, data = proto.encode(frame)
        result.append((frame, arbitration_id, data))
    return result


# -- the DBC -------------------------------------------------------------------------------


def test_dbc_loads_in_strict_mode_and_documents_every_signal(database):
    names = sorted(m.name for m in database.messages)
    assert names == sorted(BASE_IDS)
    undocumented = []
    for message in database.messages:
        assert message.frame_id == BASE_IDS[message.name]
        assert not message.is_extended_frame and not message.is_fd
        assert message.length <= 8
        assert message.comment, message.name
        for signal in message.signals:
            assert signal.byte_order == 'little_endian', (message.name, signal.name)
            assert signal.minimum is not None and signal.maximum is not None
            if not signal.unit or not signal.comment:
                undocumented.append('%s.%s' % (message.name, signal.name))
    assert not undocumented, 'signals without unit or comment: %s' % undocumented
    bus_comment = database.buses[0].comment
    assert 'node id' in bus_comment.lower() and '1..15' in bus_comment
    assert 'CRC-8 SAE J1850' in bus_comment
    attributes = {name: a.value for name, a in database.dbc.attributes.items()}
    assert (attributes['NodeIdMin'], attributes['NodeIdMax']) == (1, 15)


def test_dbc_resolution_and_range_meet_the_brief(database):
    rows = []
    for (message_name, signal_name), lsb in MAX_LSB.items():
        signal = database.get_message_by_name(message_name).get_signal_by_name(signal_name)
        low, high = MIN_RANGE[(message_name, signal_name)]
        assert signal.conversion.scale <= lsb * (1 + 1e-12)
        assert signal.minimum <= low and signal.maximum >= high
        rows.append('%-15s %-18s LSB %-8g %-3s range [%g, %g]' % (
            message_name, signal_name, signal.conversion.scale, signal.unit, signal.minimum,
            signal.maximum))
    print('\nDBC resolution and range of the physical signals:\n' + '\n'.join(rows))


def test_dbc_enums_agree_with_python(database):
    tables = [('VALVE_COMMAND', 'mode', ValveMode), ('NODE_HEARTBEAT', 'state', FirmwareState),
              ('NODE_HEARTBEAT', 'diag_select', DiagCounter),
              ('NODE_HEARTBEAT', 'fault_code', ErrorCode), ('NODE_EMCY', 'error_code', ErrorCode)]
    for message_name, signal_name, enum_type in tables:
        signal = database.get_message_by_name(message_name).get_signal_by_name(signal_name)
        assert {v: str(n) for v, n in signal.choices.items()} == \
            {m.value: m.name for m in enum_type}
    heartbeat = database.get_message_by_name('NODE_HEARTBEAT')
    for member in DiagCounter:
        signal = heartbeat.get_signal_by_name(member.name.lower())
        assert signal.multiplexer_ids == [member.value]


def _tampered(tmp_path, old, new):
    text = DBC_PATH.read_text()
    assert old in text
    path = tmp_path / 'tampered.dbc'
    path.write_text(text.replace(old, new, 1))
    return path


@pytest.mark.parametrize('old, new, reason', [
    ('2 "RESET_FAULT"', '2 "RESET"', 'VAL_ table'),
    (' SG_ error_info : 56|8@1+ (1,0) [0|255] "1" HOST', ' SG_ error_info : 63|8@0+ (1,0) '
     '[0|255] "1" HOST', 'little-endian'),
    ('BA_ "E2EDataId" BO_ 640 304;', 'BA_ "E2EDataId" BO_ 640 288;', 'data id'),
    ('BA_ "E2EDataId" BO_ 640 304;', 'BA_ "E2EDataId" BO_ 640 4400;', 'high byte'),
    (' SG_ e2e_crc : 0|8@1+ (1,0) [0|255] "1" VALVE', ' SG_ e2e_crc : 56|8@1+ (1,0) [0|255] '
     '"1" VALVE', None),
    ('[-3.2767|3.2767] "A" VALVE', '[-9|9] "A" VALVE', 'does not fit'),
])
def test_codec_refuses_a_dbc_that_disagrees(tmp_path, old, new, reason):
    path = _tampered(tmp_path, old, new)
    with pytest.raises(ValveConfigError) as info:
        ValveProtocol(1, path)
    if reason is not None:
        assert reason in str(info.value)
    with pytest.raises(ValveConfigError, match='not found|cannot read'):
        ValveProtocol(1, tmp_path / 'missing.dbc')


def test_default_dbc_path_is_the_repository_dbc():
    assert default_dbc_path() == DBC_PATH
    assert pathlib.Path(ValveProtocol(1).dbc_path) == DBC_PATH


# -- node ids and identifiers --------------------------------------------------------------


def test_identifiers_are_base_plus_node_id():
    for node in range(1, 15):
        proto = ValveProtocol(node, supply_node_id=15)
        for message_name, base in BASE_IDS.items():
            node_id = 15 if message_name.startswith('SUPPLY') else node
            assert proto.arbitration_id(message_name, node_id) == base + node_id
            assert proto.data_id(message_name, node_id) == DATA_ID_BASES[message_name] + node_id
    proto = ValveProtocol(2, supply_node_id=15)
    assert proto.arbitration_id('NODE_HEARTBEAT', 15) == 0x70F
    assert proto.node_id_range == (1, 15)


@pytest.mark.parametrize('kwargs', [
    dict(node_id=0), dict(node_id=16), dict(node_id=True), dict(node_id=1.0),
    dict(node_id='1'), dict(node_id=1, supply_node_id=1), dict(node_id=1, supply_node_id=16),
    dict(node_id=1, e2e_timeouts_s={'VALVE_STAT': 0.01}),
    dict(node_id=1, e2e_timeouts_s={'VALVE_STATE': -1.0}), dict(node_id=1, e2e_max_delta=15),
    dict(node_id=1, e2e_resync_frames=0),
])
def test_bad_configuration_is_rejected_with_a_reason(kwargs):
    with pytest.raises(ValveConfigError) as info:
        ValveProtocol(**kwargs)
    assert str(info.value)
    assert isinstance(info.value, ValueError)


def test_valves_sharing_a_bus_do_not_decode_each_others_frames():
    one = ValveProtocol(1, supply_node_id=15)
    two = ValveProtocol(2, supply_node_id=15)
    arbitration_id, data = two.encode_state(1e-3, 0.5, 7)
    with pytest.raises(FrameDecodeError) as info:
        one.decode(arbitration_id, data)
    assert info.value.cause == 'other_node'
    with pytest.raises(FrameDecodeError) as info:     # the same base at no node of the DBC
        one.decode(arbitration_id & ~0x7F, data)
    assert info.value.cause == 'unknown_id'
    with pytest.raises(FrameDecodeError) as info:     # no base id of the DBC
        one.decode(0x101, data)
    assert info.value.cause == 'unknown_id'
    # Both valves do see the shared regulator.
    arbitration_id, data = two.encode_supply_state(400_000.0, 401_325.0)
    assert one.decode(arbitration_id, data) == two.decode(arbitration_id, data)
    no_supply = ValveProtocol(1, supply_node_id=None)
    assert all(name not in ('SUPPLY_COMMAND', 'SUPPLY_STATE') for name, _ in no_supply.streams)
    with pytest.raises(FrameEncodeError) as info:
        no_supply.encode_supply_command(200_000.0)
    assert info.value.cause == 'unknown_node'


def test_no_frame_is_crc_valid_for_another_stream(database):
    """A valid frame of any (message, node) fails the CRC of every other of the same length."""
    streams = {}
    for node in range(1, 16):
        proto = ValveProtocol(node, supply_node_id=node % 15 + 1)
        for frame, arbitration_id, data in _valid_frames(proto, database, 7, seed=node):
            streams[(frame.MESSAGE, frame.node_id)] = (proto, arbitration_id, data)
    assert len(streams) == 7 * 15
    pairs = 0
    accepted = 0
    for (name, node), (_, _, data) in streams.items():
        for (other_name, other_node), (_, other_id, other_data) in streams.items():
            if (name, node) == (other_name, other_node) or len(data) != len(other_data):
                continue
            pairs += 1
            # A protocol object decoding ``other``'s identifier: the stream's own, or one
            # serving it, since a frame of a foreign node is refused by identifier first.
            receiver = ValveProtocol(other_node if other_name not in SUPPLY_NAMES else
                                     other_node % 15 + 1,
                                     supply_node_id=other_node if other_name in SUPPLY_NAMES
                                     else other_node % 15 + 1)
            try:
                receiver.decode(other_id, data)
                accepted += 1
            except FrameDecodeError as error:
                assert error.cause == 'bad_crc'
    print('\n%d (message, node) streams, %d ordered pairs of equal length: a valid frame of one '
          'at the identifier of the other was accepted %d times'
          % (len(streams), pairs, accepted))
    assert pairs > 2000 and accepted == 0


# -- round trips ---------------------------------------------------------------------------


def _assert_round_trip(proto, database, frame):
    arbitration_id, data = proto.encode(frame)
    decoded = proto.decode(arbitration_id, data)
    assert type(decoded) is type(frame) and decoded.node_id == frame.node_id
    worst = 0.0
    for attr in NUMERIC_FIELDS[type(frame)][1]:
        scale = _signal(database, type(frame), attr).conversion.scale
        error = abs(getattr(decoded, attr) - getattr(frame, attr))
        assert error <= scale / 2 * (1 + 1e-9) + 1e-15, (frame, attr, error)
        worst = max(worst, error / scale)
    for field in ('mode', 'state', 'diag_select', 'enabled', 'saturated', 'watchdog_tripped',
                  'fault'):
        if hasattr(frame, field):
            assert getattr(decoded, field) == getattr(frame, field)
    # Bytes are canonical: re-encoding the decoded frame with its counter gives them back.
    assert proto.encode(decoded) == (arbitration_id, data)
    return worst


@pytest.mark.parametrize('frame_type', frames_module.FRAME_TYPES, ids=lambda t: t.__name__)
def test_round_trip_at_edge_values(proto, database, frame_type):
    worst = 0.0
    count = 0
    for attr in NUMERIC_FIELDS[frame_type][1]:
        signal = _signal(database, frame_type, attr)
        lsb = signal.conversion.scale
        edges = {signal.minimum, signal.maximum, signal.minimum + lsb, signal.maximum - lsb}
        if signal.minimum <= 0 <= signal.maximum:
            edges |= {0, lsb, 0.4999 * lsb}
        if signal.minimum <= -lsb:
            edges.add(-lsb)
        if signal.conversion.scale == 1 and signal.conversion.offset == 0:
            edges = {int(round(v)) for v in edges}
        for value in sorted(edges):
            values = dict(_defaults(frame_type))
            values[attr] = value
            frame = frame_type(node_id=_node_of(frame_type), **values)
            worst = max(worst, _assert_round_trip(proto, database, frame))
            count += 1
    print('%s: %d edge values round-tripped, worst error %.4f LSB'
          % (frame_type.__name__, count, worst))
    assert worst <= 0.5 + 1e-9


def test_round_trip_of_every_enum_value_and_flag(proto, database):
    for mode in ValveMode:
        _assert_round_trip(proto, database, ValveCommand(node_id=VALVE_NODE, current_a=0.1,
                                                         mode=mode, tick=1))
    for state in FirmwareState:
        for select in DiagCounter:
            _assert_round_trip(proto, database, Heartbeat(
                node_id=VALVE_NODE, state=state, boot_id=255, diag_select=select,
                diag_value=65535))
    for code in list(ErrorCode) + [0x1234, 0xFFFF]:
        frame = Emergency(node_id=SUPPLY_NODE, error_code=code, error_register=0x91)
        decoded = proto.decode(*proto.encode(frame))
        assert decoded.error_code == code
        assert isinstance(decoded.error_code, ErrorCode) == (code in set(ErrorCode))
    for bits in range(16):
        flags = dict(enabled=bool(bits & 1), saturated=bool(bits & 2),
                     watchdog_tripped=bool(bits & 4), fault=bool(bits & 8))
        _assert_round_trip(proto, database, ValveState(node_id=VALVE_NODE, position_m=1e-3,
                                                       current_a=-0.2, tick=9, **flags))


@pytest.mark.parametrize('frame_type', frames_module.FRAME_TYPES, ids=lambda t: t.__name__)
def test_round_trip_at_random_values(proto, database, frame_type):
    rng = random.Random(20_240_611)
    count = 2000
    worst = max(_assert_round_trip(proto, database, _random_frame(rng, frame_type, database))
                for _ in range(count))
    print('%s: %d random frames round-tripped, worst quantisation error %.4f LSB '
          '(bound 0.5)' % (frame_type.__name__, count, worst))


def test_helpers_encode_the_same_bytes_as_frames(proto):
    assert proto.encode_command(0.5, ValveMode.ENABLE, 3, counter=4) == proto.encode(
        ValveCommand(node_id=VALVE_NODE, current_a=0.5, mode=ValveMode.ENABLE, tick=3,
                     e2e_counter=4))
    assert proto.encode_state(1e-3, 0.5, 3, fault=True, counter=4) == proto.encode(
        ValveState(node_id=VALVE_NODE, position_m=1e-3, current_a=0.5, tick=3, fault=True,
                   e2e_counter=4))
    assert proto.encode_pressure(3e5, 3, counter=4) == proto.encode(
        ValvePressure(node_id=VALVE_NODE, pressure_pa=3e5, tick=3, e2e_counter=4))
    assert proto.encode_heartbeat(FirmwareState.SAFE, 7, counter=4, node_id=SUPPLY_NODE) == \
        proto.encode(Heartbeat(node_id=SUPPLY_NODE, state=FirmwareState.SAFE, boot_id=7,
                               e2e_counter=4))
    assert proto.encode_emcy(ErrorCode.WATCHDOG, 0x10, 5, 1, counter=4) == proto.encode(
        Emergency(node_id=VALVE_NODE, error_code=ErrorCode.WATCHDOG, error_register=0x10,
                  error_tick=5, error_info=1, e2e_counter=4))
    assert proto.encode_supply_command(4e5, counter=4) == proto.encode(
        SupplyCommand(node_id=SUPPLY_NODE, setpoint_pa=4e5, e2e_counter=4))
    assert proto.encode_supply_state(4e5, 4e5, counter=4) == proto.encode(
        SupplyState(node_id=SUPPLY_NODE, pressure_pa=4e5, setpoint_pa=4e5, e2e_counter=4))


def test_crc_byte_equals_what_cantools_would_encode(proto, database):
    """Writing the CRC byte is the same as encoding signal e2e_crc through cantools."""
    for frame, arbitration_id, data in _valid_frames(proto, database, 70, seed=5):
        message = database.get_message_by_frame_id(arbitration_id - frame.node_id)
        signals = message.decode(data, decode_choices=False, scaling=False)
        assert message.encode(signals, scaling=False) == data
        assert signals['e2e_crc'] == e2e_crc(proto.data_id(message.name, frame.node_id), data)


def test_sender_counter_rolls_and_wraps(proto):
    counters = [proto.decode(*proto.encode_pressure(1e5, k)).e2e_counter for k in range(40)]
    assert counters == [k % 16 for k in range(40)]
    # An explicit counter neither uses nor advances the rolling one.
    assert proto.decode(*proto.encode_pressure(1e5, 0, counter=9)).e2e_counter == 9
    assert proto.decode(*proto.encode_pressure(1e5, 0)).e2e_counter == 40 % 16
    # Streams count independently.
    assert proto.decode(*proto.encode_state(0.0, 0.0, 0)).e2e_counter == 0


def test_tick_helpers():
    assert wrap_tick(65_536 + 5) == 5 and wrap_tick(-1) == 65_535
    assert tick_delta(2, 65_535) == 3 and tick_delta(65_535, 2) == -3
    assert tick_delta(7, 7) == 0


# -- encode rejects, never clips -----------------------------------------------------------


@pytest.mark.parametrize('call, cause', [
    (lambda p: p.encode_command(3.2768, ValveMode.ENABLE, 0), 'out_of_range'),
    (lambda p: p.encode_command(-3.3, ValveMode.ENABLE, 0), 'out_of_range'),
    (lambda p: p.encode_command(float('nan'), ValveMode.ENABLE, 0), 'bad_value'),
    (lambda p: p.encode_command(float('inf'), ValveMode.ENABLE, 0), 'bad_value'),
    (lambda p: p.encode_command('0.1', ValveMode.ENABLE, 0), 'bad_value'),
    (lambda p: p.encode_command(True, ValveMode.ENABLE, 0), 'bad_value'),
    (lambda p: p.encode_command(0.1, 4, 0), 'bad_value'),
    (lambda p: p.encode_command(0.1, ValveMode.ENABLE, 65_536), 'out_of_range'),
    (lambda p: p.encode_command(0.1, ValveMode.ENABLE, -1), 'out_of_range'),
    (lambda p: p.encode_command(0.1, ValveMode.ENABLE, 1.5), 'bad_value'),
    (lambda p: p.encode_command(0.1, ValveMode.ENABLE, 1, counter=16), 'bad_value'),
    (lambda p: p.encode_state(-0.0011, 0.0, 0), 'out_of_range'),
    (lambda p: p.encode_state(0.0056, 0.0, 0), 'out_of_range'),
    (lambda p: p.encode_state(0.001, 0.0, 0, enabled=2), 'bad_value'),
    (lambda p: p.encode_pressure(-1.0, 0), 'out_of_range'),
    (lambda p: p.encode_pressure(1_600_000.1, 0), 'out_of_range'),
    (lambda p: p.encode_supply_command(2e6), 'out_of_range'),
    (lambda p: p.encode_heartbeat(9, 0), 'bad_value'),
    (lambda p: p.encode_heartbeat(FirmwareState.READY, 256), 'out_of_range'),
    (lambda p: p.encode_heartbeat(FirmwareState.READY, 0, diag_value=65_536), 'out_of_range'),
    (lambda p: p.encode_emcy(0x10000), 'out_of_range'),
    (lambda p: p.encode_heartbeat(FirmwareState.READY, 0, node_id=4), 'unknown_node'),
    (lambda p: p.encode(object()), 'bad_value'),
])
def test_encode_rejects_bad_values_with_a_reason(proto, call, cause):
    before = proto.checker('VALVE_STATE').counts.copy()
    with pytest.raises(FrameEncodeError) as info:
        call(proto)
    error = info.value
    assert error.cause == cause
    assert isinstance(error, ValueError) and isinstance(error, ValveCommError)
    assert str(error)
    if cause == 'out_of_range':
        assert 'not clipped' in str(error)
    assert proto.checker('VALVE_STATE').counts == before
    # A failed encode does not consume a counter value.
    assert proto.decode(*proto.encode_command(0.0, ValveMode.DISABLE, 0)).e2e_counter == 0


# -- decode: hostile input -----------------------------------------------------------------


def _frame_with_crc(proto, message_name, node_id, raw_signals):
    """Encode raw values (bypassing range checks) and give the frame a correct CRC."""
    message = proto.database.get_message_by_name(message_name)
    data = bytearray(message.encode(raw_signals, scaling=False, strict=False))
    data[0] = e2e_crc(proto.data_id(message_name, node_id), data)
    return proto.arbitration_id(message_name, node_id), bytes(data)


_RAW_BASE = dict(e2e_crc=0, e2e_counter=1, tick=0)


@pytest.mark.parametrize('message_name, raw', [
    ('VALVE_COMMAND', dict(_RAW_BASE, mode=7, current_setpoint=0)),
    ('VALVE_COMMAND', dict(_RAW_BASE, mode=1, current_setpoint=-3_276_800)),
    ('VALVE_COMMAND', dict(_RAW_BASE, mode=1, current_setpoint=8_000_000)),
    ('VALVE_STATE', dict(_RAW_BASE, enabled=0, saturated=0, watchdog_tripped=0, fault=0,
                         position=0, current=-32768)),
    ('VALVE_PRESSURE', dict(_RAW_BASE, upstream_pressure=16_000_001)),
    ('NODE_HEARTBEAT', dict(e2e_crc=0, e2e_counter=0, state=9, boot_id=0, fault_code=0,
                            diag_select=0, watchdog_trips=0)),
], ids=['command mode 7', 'command current low', 'command current high', 'state current',
        'pressure high', 'heartbeat state 9'])
def test_decode_rejects_out_of_range_raw_values_with_a_valid_crc(proto, message_name, raw):
    arbitration_id, data = _frame_with_crc(proto, message_name, VALVE_NODE, raw)
    with pytest.raises(FrameDecodeError) as info:
        proto.decode(arbitration_id, data)
    assert info.value.cause == 'out_of_range', (message_name, raw, info.value)


def test_decode_rejects_a_multiplexer_value_without_a_signal(proto):
    """A multiplexer value without a signal cannot be decoded at all."""
    arbitration_id, data = _frame_with_crc(proto, 'NODE_HEARTBEAT', VALVE_NODE, dict(
        e2e_crc=0, e2e_counter=0, state=1, boot_id=0, fault_code=0, diag_select=0,
        watchdog_trips=0))
    data = bytearray(data)
    data[5] = 200
    data[0] = e2e_crc(proto.data_id('NODE_HEARTBEAT'), data)
    with pytest.raises(FrameDecodeError) as info:
        proto.decode(arbitration_id, bytes(data))
    assert info.value.cause == 'decode_error'


def _hostile_inputs(proto, database, count, seed):
    """Yield (arbitration_id, data, is_extended_id): random and mangled frames."""
    rng = random.Random(seed)
    ours = sorted(proto.arbitration_id(name, node) for name, node in proto.streams)
    valid = _valid_frames(proto, database, 200, seed + 1)
    for index in range(count):
        kind = index % 6
        if kind == 0:       # any 11-bit id, any classic length
            arbitration_id = rng.randrange(0x800)
            data = rng.randbytes(rng.randint(0, 8))
        elif kind == 1:     # one of our ids, any length including FD-shaped ones
            arbitration_id = rng.choice(ours)
            data = rng.randbytes(rng.choice([0, 1, 5, 7, 8, 9, 12, 16, 20, 24, 32, 48, 64]))
        elif kind == 2:     # one of our ids, right length, random bytes
            arbitration_id = rng.choice(ours)
            length = database.get_message_by_frame_id(arbitration_id & 0x780).length
            data = rng.randbytes(length)
        elif kind == 3:     # a valid frame with random bytes overwritten
            _, arbitration_id, data = rng.choice(valid)
            data = bytearray(data)
            for _ in range(rng.randint(1, 3)):
                data[rng.randrange(len(data))] = rng.randrange(256)
            data = bytes(data)
        elif kind == 4:     # a valid frame truncated or padded
            _, arbitration_id, data = rng.choice(valid)
            data = data[:rng.randrange(len(data))] if rng.random() < 0.5 else \
                data + rng.randbytes(rng.randint(1, 56))
        else:               # odd types, extended ids, huge and negative ids
            arbitration_id = rng.choice([-1, 0x800, 2**29 - 1, 2**64, rng.choice(ours), None,
                                         1.5, 'x'])
            data = rng.choice([b'', rng.randbytes(8), bytearray(7), memoryview(b'\x00' * 8),
                               None, 'abcdefgh', [0] * 8, 12345])
            yield arbitration_id, data, rng.random() < 0.5
            continue
        yield arbitration_id, data, False


def test_decode_survives_hostile_frames_and_names_every_cause(proto, database):
    count = 12_000
    causes = {}
    accepted = 0
    for arbitration_id, data, is_extended_id in _hostile_inputs(proto, database, count, 7):
        try:
            proto.decode(arbitration_id, data, is_extended_id=is_extended_id)
            accepted += 1
        except FrameDecodeError as error:   # anything else fails the test
            assert error.cause in DECODE_CAUSES
            causes[error.cause] = causes.get(error.cause, 0) + 1
    print('\ndecode: %d hostile frames, %d accepted (a random payload can carry a right CRC), '
          'rejected by cause: %s' % (count, accepted, dict(sorted(causes.items()))))
    assert accepted + sum(causes.values()) == count
    assert accepted < count * 0.01
    for cause in ('unknown_id', 'wrong_length', 'bad_crc', 'decode_error'):
        assert causes.get(cause, 0) > 0


def test_receive_survives_hostile_frames(database):
    proto = ValveProtocol(VALVE_NODE, supply_node_id=SUPPLY_NODE,
                          e2e_timeouts_s={'VALVE_STATE': 0.01, 'NODE_HEARTBEAT': 0.3})
    count = 12_000
    causes = {}
    for index, (arbitration_id, data, is_extended_id) in enumerate(
            _hostile_inputs(proto, database, count, 11)):
        try:
            proto.receive(arbitration_id, data, now=index * 1e-4, is_extended_id=is_extended_id)
        except FrameDecodeError as error:
            assert error.cause in DECODE_CAUSES
            causes[error.cause] = causes.get(error.cause, 0) + 1
        if index % 100 == 0:
            proto.check_timeouts(index * 1e-4)
    print('\nreceive: %d hostile frames, rejected by cause: %s'
          % (count, dict(sorted(causes.items()))))
    assert sum(causes.values()) >= count * 0.99


def test_frame_errors_carry_context(proto):
    arbitration_id, data = proto.encode_state(1e-3, 0.5, 7)
    with pytest.raises(FrameDecodeError) as info:
        proto.decode(arbitration_id, data[:5])
    error = info.value
    assert isinstance(error, FrameError) and isinstance(error, ValveCommError)
    assert (error.cause, error.arbitration_id, error.message_name, error.node_id) == \
        ('wrong_length', 0x180 + VALVE_NODE, 'VALVE_STATE', VALVE_NODE)
    assert '5 data bytes' in str(error)


# -- single bit flips ----------------------------------------------------------------------


def _receiver_of(arbitration_id):
    """Return a protocol object that serves ``arbitration_id`` (any node), or None."""
    node = arbitration_id & 0x7F
    names = [name for name, base in BASE_IDS.items() if base == arbitration_id & ~0x7F]
    if not names or not 1 <= node <= 15 or arbitration_id > 0x7FF:
        return None
    if names[0] in SUPPLY_NAMES:
        return ValveProtocol(node % 15 + 1, supply_node_id=node)
    return ValveProtocol(node, supply_node_id=node % 15 + 1)


@pytest.mark.reliability
def test_every_single_bit_flip_is_detected(proto, database, reliability_figure):
    """
    Reliability test 2: one flipped bit in each of N valid frames is always detected.

    7,000 valid frames, 1,000 of each E2E-protected frame type (all seven), random values.
    A data bit (CRC byte included) flipped at random: ``decode`` rejects it as bad_crc, and
    a stateful receiver that gets the corrupt copy just before the genuine frame rejects the
    copy and still takes the genuine one as VALID (the corrupt frame changed nothing). An
    identifier bit flipped at random (which classic CAN's own CRC-15 would catch first):
    no receiver of any node accepts the frame at its new identifier. Exhaustively, too,
    every data bit of one frame per type.
    """
    frames_count = 7000
    rng = random.Random(99)
    detected = 0
    as_bad_crc = 0
    by_type = {}
    receiver = ValveProtocol(VALVE_NODE, supply_node_id=SUPPLY_NODE)
    stream_detected = 0
    genuine_valid = 0
    genuine_initial = 0
    id_rejected = 0
    id_causes = {}
    missed = []     # every frame whose flipped bit went through: (case, type, bit, cause)
    for index, (frame, arbitration_id, data) in enumerate(
            _valid_frames(proto, database, frames_count, 3)):
        corrupt = bytearray(data)
        bit = rng.randrange(len(data) * 8)
        corrupt[bit // 8] ^= 1 << (bit % 8)
        name = type(frame).__name__
        try:
            proto.decode(arbitration_id, bytes(corrupt))
            missed.append((index, name, 'data bit %d' % bit, 'accepted'))
        except FrameDecodeError as error:
            detected += 1
            as_bad_crc += error.cause == 'bad_crc'
            by_type[name] = by_type.get(name, 0) + 1
            if error.cause != 'bad_crc':
                missed.append((index, name, 'data bit %d' % bit, error.cause))
        try:
            receiver.receive(arbitration_id, bytes(corrupt), now=0.0)
        except FrameDecodeError as error:
            stream_detected += error.cause == 'bad_crc'
        try:
            receiver.receive(arbitration_id, data, now=0.0)
            genuine_valid += 1
        except FrameDecodeError as error:
            genuine_initial += error.cause == 'initial'
        flipped_id = arbitration_id ^ (1 << rng.randrange(11))
        other = _receiver_of(flipped_id)
        try:
            (other or proto).decode(flipped_id, data)
            missed.append((index, name, 'identifier 0x%03x -> 0x%03x'
                           % (arbitration_id, flipped_id), 'accepted'))
        except FrameDecodeError as error:
            id_rejected += 1
            id_causes[error.cause] = id_causes.get(error.cause, 0) + 1
    # Exhaustively, too: every bit of one frame of each message.
    exhaustive = 0
    exhaustive_detected = 0
    for frame, arbitration_id, data in _valid_frames(proto, database, 7, 4):
        for bit in range(len(data) * 8):
            corrupt = bytearray(data)
            corrupt[bit // 8] ^= 1 << (bit % 8)
            exhaustive += 1
            try:
                proto.decode(arbitration_id, bytes(corrupt))
                missed.append(('exhaustive', type(frame).__name__, 'data bit %d' % bit,
                               'accepted'))
            except FrameDecodeError:
                exhaustive_detected += 1
    streams = len(frames_module.FRAME_TYPES)
    print('\none flipped bit in each of %d valid frames: %d detected (%.2f %%), %d as bad_crc, '
          'by type %s; stateful receiver: %d corrupt copies rejected as bad_crc, genuine after '
          'them %d VALID (+%d INITIAL, the first of each stream); identifier bit flipped: '
          '%d rejected by cause %s; every bit of one frame per message: %d/%d detected'
          % (frames_count, detected, 100.0 * detected / frames_count, as_bad_crc, by_type,
             stream_detected, genuine_valid, genuine_initial, id_rejected, id_causes,
             exhaustive_detected, exhaustive))
    reliability_figure(
        2, 'one flipped bit in each of N valid frames (all %d E2E-protected frame types)'
        % len(frames_module.FRAME_TYPES),
        'data bit: %d/%d detected (%.2f %%; decode and the stateful receiver, which still '
        'takes the genuine frame after the corrupt one); identifier bit: %d/%d rejected; '
        'every data bit of one frame per type: %d/%d'
        % (detected, frames_count, 100.0 * detected / frames_count, id_rejected,
           frames_count, exhaustive_detected, exhaustive),
        '100 % detected')
    assert not missed, '%d flipped frames not rejected as expected (case, type, flip, ' \
        'outcome): %r' % (len(missed), missed[:20])
    assert detected == frames_count and as_bad_crc == frames_count
    assert len(by_type) == streams
    assert stream_detected == frames_count
    assert genuine_valid == frames_count - streams and genuine_initial == streams
    assert id_rejected == frames_count
    assert exhaustive_detected == exhaustive


def test_two_bit_flips_are_detected_and_three_bit_flips_mostly(proto, database):
    """
    Print the detection of 2- and 3-bit errors.

    x^8 + x^4 + x^3 + x^2 + 1 is primitive (period 255), so every 2-bit error in a codeword
    shorter than 255 bits (ours: 16-bit data id + at most 64 frame bits) is detected. It has
    no (x + 1) factor, so its Hamming distance is 3: about 1/256 of 3-bit errors pass the
    CRC (and then only the range and sequence checks may catch them).
    """
    rng = random.Random(123)
    rows = []
    detected_by_flips = {}
    for flips in (2, 3):
        trials = 3000
        detected = 0
        for frame, arbitration_id, data in _valid_frames(proto, database, trials, flips):
            corrupt = bytearray(data)
            for bit in rng.sample(range(len(data) * 8), flips):
                corrupt[bit // 8] ^= 1 << (bit % 8)
            try:
                proto.decode(arbitration_id, bytes(corrupt))
            except FrameDecodeError:
                detected += 1
        detected_by_flips[flips] = detected
        rows.append('%d flipped bits: %d/%d detected (%.2f %%)'
                    % (flips, detected, trials, 100.0 * detected / trials))
    print('\n' + '; '.join(rows))
    assert detected_by_flips[2] == 3000
    assert detected_by_flips[3] >= 3000 * (1 - 3 / 256)


# -- hygiene -------------------------------------------------------------------------------


def test_codec_imports_only_stdlib_cantools_and_the_package():
    allowed = set(sys.stdlib_module_names) | {'cantools', 'poppet_valve_ros'}
    package = REPO / 'poppet_valve_ros' / 'can_codec'
    for path in sorted(package.glob('*.py')):
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                roots = [alias.name.split('.')[0] for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                roots = [(node.module or '').split('.')[0]]
            else:
                continue
            assert set(roots) <= allowed, '%s imports %s' % (path.name, roots)
    # At run time the package adds nothing beyond what cantools itself imports (cantools
    # 45.1 imports python-can from cantools/__init__.py, for its tester), and no ROS.
    code = ('import json, sys; import cantools; before = set(sys.modules); '
            'import poppet_valve_ros.can_codec; '
            'new = {m.split(".")[0] for m in set(sys.modules) - before}; '
            'print(json.dumps([sorted(new), "rclpy" in sys.modules]))')
    output = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                            check=True, cwd=REPO).stdout
    new_modules, has_rclpy = json.loads(output)
    assert not has_rclpy
    assert set(new_modules) - {'poppet_valve_ros'} <= set(sys.stdlib_module_names), new_modules


@pytest.mark.parametrize('module', [protocol_module, frames_module, e2e_module, dbc_module],
                         ids=lambda m: m.__name__)
def test_doctests(module):
    result = doctest.testmod(module)
    assert result.failed == 0


def test_decoded_values_are_plain_python_types(proto):
    frame = proto.decode(*proto.encode_state(1e-3, 0.25, 12, enabled=True))
    assert type(frame.position_m) is float and type(frame.tick) is int
    assert frame.enabled is True and frame.saturated is False
    assert math.isclose(frame.position_m, 1e-3, abs_tol=5e-8)
