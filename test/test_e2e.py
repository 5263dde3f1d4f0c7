"""Tests of the E2E protection: CRC-8 SAE J1850, rolling counter and receiver state machine."""

import random

import can
from poppet_valve_ros.bridge import BridgeConfig
from poppet_valve_ros.bridge import BridgeCore
from poppet_valve_ros.bridge import ValveSample
from poppet_valve_ros.can_codec.e2e import COUNTER_MODULUS
from poppet_valve_ros.can_codec.e2e import CRC8_CHECK
from poppet_valve_ros.can_codec.e2e import crc8_sae_j1850
from poppet_valve_ros.can_codec.e2e import e2e_crc
from poppet_valve_ros.can_codec.e2e import E2EChecker
from poppet_valve_ros.can_codec.e2e import E2ECounter
from poppet_valve_ros.can_codec.e2e import E2EStatus
from poppet_valve_ros.can_codec.errors import FrameDecodeError
from poppet_valve_ros.can_codec.frames import DiagCounter
from poppet_valve_ros.can_codec.frames import ValveMode
from poppet_valve_ros.can_codec.protocol import ValveProtocol
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.firmware.emulator import FirmwareConfig
from poppet_valve_ros.firmware.emulator import ValveFirmware
import pytest

VALID = E2EStatus.VALID
INITIAL = E2EStatus.INITIAL
SYNC = E2EStatus.SYNC
REPEATED = E2EStatus.REPEATED
WRONG_SEQUENCE = E2EStatus.WRONG_SEQUENCE
WRONG_CRC = E2EStatus.WRONG_CRC
NO_DATA = E2EStatus.NO_DATA

#: CRC-8 SAE J1850 test vectors of AUTOSAR "Specification of CRC Routines"
#: (AUTOSAR_SWS_CRCLibrary, 8-bit SAE J1850 CRC calculation, check values).
AUTOSAR_VECTORS = [
    ('00 00 00 00', 0x59), ('F2 01 83', 0x37), ('0F AA 00 55', 0x79), ('00 FF 55 11', 0xB8),
    ('33 22 55 AA BB CC DD EE FF', 0xCB), ('92 6B 55', 0x8C), ('FF FF FF FF', 0x74),
]
#: Period of the simulated VALVE_STATE stream [s] and its NO_DATA timeout [s].
PERIOD_S = 1e-3
TIMEOUT_S = 10e-3


def _crc8_bitwise(data):
    """Bit-by-bit CRC-8 SAE J1850, independent of the table-driven implementation."""
    crc = 0xFF
    for byte in data:
        for bit in range(7, -1, -1):
            feedback = ((crc >> 7) & 1) ^ ((byte >> bit) & 1)
            crc = (crc << 1) & 0xFF
            if feedback:
                crc ^= 0x1D
    return crc ^ 0xFF


# -- CRC -----------------------------------------------------------------------------------


def test_crc8_check_value():
    value = crc8_sae_j1850(b'123456789')
    print('\nCRC-8 SAE J1850 of b"123456789": 0x%02X (catalogue check value 0x4B)' % value)
    assert value == CRC8_CHECK == 0x4B


@pytest.mark.parametrize('hex_data, expected', AUTOSAR_VECTORS)
def test_crc8_autosar_vectors(hex_data, expected):
    assert crc8_sae_j1850(bytes.fromhex(hex_data)) == expected


def test_crc8_table_matches_bitwise_reference():
    rng = random.Random(1)
    for _ in range(2000):
        data = rng.randbytes(rng.randint(0, 16))
        assert crc8_sae_j1850(data) == _crc8_bitwise(data)


def test_e2e_crc_covers_data_id_low_then_high_and_skips_the_crc_byte():
    rng = random.Random(2)
    for _ in range(500):
        data_id = rng.randrange(0x10000)
        data = bytearray(rng.randbytes(8))
        index = rng.randrange(8)
        expected = crc8_sae_j1850(bytes([data_id & 0xFF, data_id >> 8])
                                  + data[:index] + data[index + 1:])
        assert e2e_crc(data_id, data, index) == expected
        data[index] ^= 0xFF                       # the CRC byte itself is not covered
        assert e2e_crc(data_id, data, index) == expected
    assert e2e_crc(0x1234, b'\x00\x05') != e2e_crc(0x3412, b'\x00\x05')


@pytest.mark.parametrize('data_id', [-1, 0x10000, 1.0, None])
def test_e2e_crc_rejects_a_bad_data_id(data_id):
    with pytest.raises(ValveConfigError):
        e2e_crc(data_id, b'\x00\x00')


def test_a_frame_under_another_data_id_never_passes():
    """
    Count the data ids under which the same bytes carry the same CRC.

    An 8-bit CRC maps 65536 data ids onto 256 classes, whatever the data: 255 other ids
    share each id's CRC. The protocol's 105 data ids (one high byte, distinct low bytes) lie
    in 105 different classes, so a frame intact for one (message, node) fails every other.
    """
    rng = random.Random(3)
    ours = _protocol_data_ids()
    for _ in range(5):
        data = rng.randbytes(rng.randint(2, 8))
        right_id = rng.choice(ours)
        right = e2e_crc(right_id, data)
        same_class = sum(e2e_crc(other, data) == right for other in range(0x10000)
                         if other != right_id)
        protocol_collisions = sum(e2e_crc(d, data) == right for d in ours if d != right_id)
        assert same_class == 255 and protocol_collisions == 0
    print('\nsame bytes under each of the 65535 other data ids: %d share the CRC (%.3f %%, '
          'structural); among the %d data ids of the protocol: %d'
          % (same_class, 100.0 * same_class / 65535, len(ours), protocol_collisions))
    classes = {e2e_crc(d, b'') for d in ours}
    assert len(classes) == len(ours)


def _protocol_data_ids():
    bases = (0x100, 0x110, 0x120, 0x130, 0x140, 0x150, 0x160)
    return [base + node for base in bases for node in range(1, 16)]


# -- counter -------------------------------------------------------------------------------


def test_counter_rolls_over_all_sixteen_values():
    counter = E2ECounter(start=14)
    assert [counter.next_value() for _ in range(20)] == [(14 + k) % 16 for k in range(20)]
    assert counter.value == (14 + 20) % 16
    for bad in (-1, 16, 1.0, True):
        with pytest.raises(ValveConfigError):
            E2ECounter(bad)


# -- checker state machine -----------------------------------------------------------------


@pytest.mark.parametrize('kwargs', [
    dict(max_delta=0), dict(max_delta=15), dict(max_delta=True), dict(max_delta=1.0),
    dict(resync_frames=0), dict(resync_frames=1.5), dict(timeout_s=0.0), dict(timeout_s=-1.0),
    dict(timeout_s=float('nan')), dict(timeout_s=float('inf')), dict(timeout_s='1'),
])
def test_checker_rejects_bad_parameters(kwargs):
    with pytest.raises(ValveConfigError):
        E2EChecker(**kwargs)


def test_checker_basics():
    checker = E2EChecker(max_delta=3, timeout_s=TIMEOUT_S)
    assert checker.status is NO_DATA and checker.reference is None
    assert not checker.check_timeout(100.0)          # nothing is lost before the first frame
    assert checker.check(True, 4, 0.0) is INITIAL
    assert checker.check(True, 7, 0.001) is VALID     # two lost
    assert checker.lost_frames == 2
    assert checker.check(False, None, 0.002) is WRONG_CRC
    assert checker.reference == 7                     # a corrupt frame changes nothing
    assert checker.check(True, 8, 0.003) is VALID
    assert not checker.check_timeout(0.0029 + TIMEOUT_S)
    assert checker.check_timeout(0.0031 + TIMEOUT_S) and checker.timed_out
    assert checker.status is NO_DATA and checker.reference is None
    assert checker.check_timeout(1.0)                 # stays timed out, counted once
    assert checker.counts[NO_DATA] == 1
    assert checker.check(True, 9, 1.0) is INITIAL and not checker.timed_out
    checker.reset()
    assert checker.check(True, 3, 1.1) is INITIAL
    assert checker.counts[INITIAL] == 3 and checker.counts[VALID] == 2
    with pytest.raises(ValveConfigError):
        checker.check(True, 16, 1.2)


# -- classification matrix on the wire -----------------------------------------------------


class _Link:
    """A sender and a receiver of one stream of node 1 (VALVE_STATE or VALVE_COMMAND)."""

    #: A valid frame of another message of the same length, sent at the stream's identifier.
    SAME_LENGTH = {'VALVE_STATE': 'NODE_EMCY', 'VALVE_COMMAND': 'VALVE_PRESSURE'}

    def __init__(self, max_delta=1, resync_frames=1, message='VALVE_STATE'):
        self.message = message
        self.sender = ValveProtocol(1, supply_node_id=15)
        self.other_node = ValveProtocol(2, supply_node_id=15)
        self.receiver = ValveProtocol(1, supply_node_id=15, e2e_max_delta=max_delta,
                                      e2e_resync_frames=resync_frames,
                                      e2e_timeouts_s={'VALVE_STATE': TIMEOUT_S,
                                                      'VALVE_COMMAND': TIMEOUT_S})
        self.stream_id = self.receiver.arbitration_id(message)

    def _encode(self, protocol, counter, tick):
        if self.message == 'VALVE_STATE':
            return protocol.encode_state(1e-3, 0.5, tick, counter=counter)
        return protocol.encode_command(0.1, ValveMode.ENABLE, 0, counter=counter)

    def frame(self, kind, counter, tick=None):
        """
        Return (arbitration_id, data) of a frame of the given kind.

        ``tick`` (default: the counter) is the VALVE_STATE tick; commands name tick 0.
        """
        counter %= COUNTER_MODULUS
        tick = counter if tick is None else tick
        if kind == 'good':
            return self._encode(self.sender, counter, tick)
        if kind == 'other_node':         # valid frame of node 2, seen at node 1's identifier
            return self.stream_id, self._encode(self.other_node, counter, tick)[1]
        if kind == 'other_message':      # valid frame of a message of the same length
            if self.message == 'VALVE_STATE':
                data = self.sender.encode_emcy(0x1000, counter=counter)[1]
            else:
                data = self.sender.encode_pressure(2e5, counter, counter=counter)[1]
            return self.stream_id, data
        if kind == 'other_version':      # same layout, data id of a protocol version 2
            data = bytearray(self._encode(self.sender, counter, tick)[1])
            version_2_id = 0x200 | (self.receiver.data_id(self.message) & 0xFF)
            data[0] = e2e_crc(version_2_id, data)
            return self.stream_id, bytes(data)
        if kind == 'bit_flip':
            data = bytearray(self._encode(self.sender, counter, tick)[1])
            data[2 + counter % (len(data) - 2)] ^= 1 << (counter % 8)
            return self.stream_id, bytes(data)
        raise AssertionError(kind)

    def classify(self, arbitration_id, data, now):
        """Return the E2E status receive() gives the frame."""
        try:
            frame = self.receiver.receive(arbitration_id, data, now)
        except FrameDecodeError as error:
            assert error.e2e_status is not None, error
            assert error.cause in ('initial', 'sync', 'repeated', 'wrong_sequence', 'bad_crc')
            return error.e2e_status
        assert frame.e2e_counter == data[1] & 0x0F
        return VALID

    def poll(self, now):
        """Return NO_DATA if check_timeouts() declares the stream timed out, else None."""
        lost = self.receiver.check_timeouts(now)
        assert lost in ([], [(self.message, 1)]), lost
        return NO_DATA if lost else None


#: Bridge causes of a rejected VALVE_STATE -> the E2E status they stand for.
_BRIDGE_CAUSE_STATUS = {'initial': INITIAL, 'sync': SYNC, 'repeated': REPEATED,
                        'wrong_sequence': WRONG_SEQUENCE, 'bad_crc': WRONG_CRC}
#: Emulator reject counters of a VALVE_COMMAND -> the E2E statuses they stand for (the
#: firmware counts INITIAL and SYNC together as a resynchronisation).
_FIRMWARE_COUNTER_STATUS = {DiagCounter.RX_RESYNC: (INITIAL, SYNC),
                            DiagCounter.RX_REPEATED: (REPEATED,),
                            DiagCounter.RX_WRONG_SEQUENCE: (WRONG_SEQUENCE,),
                            DiagCounter.RX_BAD_CRC: (WRONG_CRC,)}


class _BridgeLink(_Link):
    """The VALVE_STATE stream judged by BridgeCore.on_frame (valid = a sample published)."""

    def __init__(self):
        super().__init__(message='VALVE_STATE')
        self.core = BridgeCore(BridgeConfig(state_timeout=TIMEOUT_S))

    def classify(self, arbitration_id, data, now):
        before = self.core.rx_rejected.snapshot()
        out = self.core.on_frame(arbitration_id, data, now, int(now * 1e9) + 1)
        if isinstance(out, ValveSample):
            return VALID
        changed = [k for k, v in self.core.rx_rejected.snapshot().items() if v != before[k]]
        assert len(changed) == 1, changed
        return _BRIDGE_CAUSE_STATUS.get(changed[0], changed[0])

    def poll(self, now):
        self.core.poll(now)
        return NO_DATA if self.core.rx_protocol.checker('VALVE_STATE').timed_out else None


class _FirmwareLink(_Link):
    """
    The VALVE_COMMAND stream judged by the emulator's frame judge, on a simulated clock.

    ``ValveFirmware._on_message`` is what ``run()`` calls for every received frame; it is
    called directly here (no bus, no thread), in realtime mode, where a command naming tick
    0 before the first tick is fresh: every E2E-VALID command counts as ``rx_valid``.
    """

    def __init__(self):
        super().__init__(message='VALVE_COMMAND')
        self.firmware = ValveFirmware(None, FirmwareConfig(mode='realtime',
                                                           watchdog_s=TIMEOUT_S))

    def classify(self, arbitration_id, data, now):
        counts = dict(self.firmware.rx_counts[1])
        valid = self.firmware.stats['rx_valid']
        self.firmware._on_message(can.Message(arbitration_id=arbitration_id, data=data,
                                              is_extended_id=False), now)
        if self.firmware.stats['rx_valid'] == valid + 1:
            return VALID
        changed = [c for c, n in self.firmware.rx_counts[1].items() if n != counts[c]]
        assert len(changed) == 1, changed
        return _FIRMWARE_COUNTER_STATUS.get(changed[0], (changed[0].name,))

    def poll(self, now):
        lost = self.firmware.protocol.check_timeouts(now)
        return NO_DATA if ('VALVE_COMMAND', 1) in lost else None


def _good(counters, start=0.0):
    return [('good', c, start + k * PERIOD_S) for k, c in enumerate(counters)]


# Scenario: (name, link options, events, expected statuses). An event is (kind, counter, t)
# for a frame, or ('poll', None, t) for check_timeouts at t (expected NO_DATA or None).
SCENARIOS = [
    ('in sequence', {}, _good(range(20)), [INITIAL] + [VALID] * 19),
    ('counter wrap', {}, _good([12, 13, 14, 15, 0, 1, 2, 3]), [INITIAL] + [VALID] * 7),
    ('duplicated', {}, _good([0, 1, 1, 2, 3, 3, 3, 4]),
     [INITIAL, VALID, REPEATED, VALID, VALID, REPEATED, REPEATED, VALID]),
    ('duplicated at the wrap', {}, _good([14, 15, 15, 0, 0, 1]),
     [INITIAL, VALID, REPEATED, VALID, REPEATED, VALID]),
    ('duplicated after a corrupt frame', {},
     _good([0, 1]) + [('bit_flip', 2, 0.002)] + _good([2, 2, 3], start=0.003),
     [INITIAL, VALID, WRONG_CRC, VALID, REPEATED, VALID]),
    ('stuck counter', {}, _good([5] * 8) + [('poll', None, 0.0075 + TIMEOUT_S)]
     + _good([5, 5, 6], start=0.02),
     [INITIAL] + [REPEATED] * 7 + [NO_DATA, INITIAL, REPEATED, VALID]),
    ('stuck counter, max_delta=3', dict(max_delta=3), _good([0, 1] + [2] * 5),
     [INITIAL, VALID, VALID] + [REPEATED] * 4),
    ('jump', {}, _good([0, 1, 2, 6, 7, 8]),
     [INITIAL, VALID, VALID, WRONG_SEQUENCE, VALID, VALID]),
    ('jump across the wrap', {}, _good([13, 14, 15, 3, 4]),
     [INITIAL, VALID, VALID, WRONG_SEQUENCE, VALID]),
    ('jump of -1 (old frame)', {}, _good([0, 1, 2, 1, 2, 3]),
     [INITIAL, VALID, VALID, WRONG_SEQUENCE, VALID, VALID]),
    ('losses within max_delta=3', dict(max_delta=3), _good([0, 1, 3, 6, 7, 11, 12]),
     [INITIAL, VALID, VALID, VALID, VALID, WRONG_SEQUENCE, VALID]),
    ('losses across the wrap, max_delta=3', dict(max_delta=3), _good([12, 15, 2, 3, 7]),
     [INITIAL, VALID, VALID, VALID, WRONG_SEQUENCE]),
    ('largest window, max_delta=14', dict(max_delta=14), _good([0, 14, 15, 14, 12]),
     [INITIAL, VALID, VALID, WRONG_SEQUENCE, VALID]),
    ('reordered', {}, _good([0, 1, 2, 4, 3, 5, 6]),
     [INITIAL, VALID, VALID, WRONG_SEQUENCE, WRONG_SEQUENCE, WRONG_SEQUENCE, VALID]),
    ('reordered across the wrap', {}, _good([14, 15, 1, 0, 2, 3]),
     [INITIAL, VALID, WRONG_SEQUENCE, WRONG_SEQUENCE, WRONG_SEQUENCE, VALID]),
    ('reordered, max_delta=2', dict(max_delta=2), _good([0, 1, 2, 4, 3, 5, 6]),
     [INITIAL, VALID, VALID, VALID, WRONG_SEQUENCE, VALID, VALID]),
    ('sender reboot', {}, _good(list(range(10)) + [0, 1, 2]),
     [INITIAL] + [VALID] * 9 + [WRONG_SEQUENCE, VALID, VALID]),
    ('valid frame of another node', {},
     [('good', 0, 0.0), ('good', 1, 0.001), ('other_node', 2, 0.002), ('good', 2, 0.003),
      ('other_node', 3, 0.004), ('good', 3, 0.005)],
     [INITIAL, VALID, WRONG_CRC, VALID, WRONG_CRC, VALID]),
    ('valid frame of another message, same length', {},
     _good([0, 1]) + [('other_message', 2, 0.002), ('other_message', 3, 0.0025)]
     + _good([2], start=0.003), [INITIAL, VALID, WRONG_CRC, WRONG_CRC, VALID]),
    ('valid frame of another protocol version', {},
     _good([0, 1]) + [('other_version', 2, 0.002)] + _good([2], start=0.003),
     [INITIAL, VALID, WRONG_CRC, VALID]),
    ('bit flips', {}, _good([0, 1]) + [('bit_flip', c, 0.002 + c * 1e-4) for c in range(2, 8)]
     + _good([2, 3], start=0.003), [INITIAL, VALID] + [WRONG_CRC] * 6 + [VALID, VALID]),
    ('silent gap', {}, _good([0, 1]) + _good([2, 3], start=0.05),
     [INITIAL, VALID, INITIAL, VALID]),
    ('timeout then resume', {}, _good([0, 1, 2]) + [('poll', None, 0.0021 + TIMEOUT_S)]
     + _good([3, 4], start=0.013), [INITIAL, VALID, VALID, NO_DATA, INITIAL, VALID]),
    ('nothing lost before the first frame', {}, [('poll', None, 5.0)] + _good([7, 8], 5.0),
     [None, INITIAL, VALID]),
    ('resync_frames=2', dict(resync_frames=2), _good([0, 1, 2, 3, 9, 10, 10, 11, 12]),
     [INITIAL, SYNC, VALID, VALID, WRONG_SEQUENCE, SYNC, REPEATED, VALID, VALID]),
]
#: The receivers judged: codec streams with any options, the bridge and the emulator with
#: the options they are built with (the defaults).
RECEIVERS = [
    ('ValveProtocol.receive VALVE_STATE', lambda options: _Link(**options), True),
    ('ValveProtocol.receive VALVE_COMMAND',
     lambda options: _Link(message='VALVE_COMMAND', **options), True),
    ('BridgeCore.on_frame VALVE_STATE', lambda options: _BridgeLink(), False),
    ('ValveFirmware frame judge VALVE_COMMAND', lambda options: _FirmwareLink(), False),
]


@pytest.mark.reliability
def test_classification_matrix(reliability_figure):
    """
    Reliability test 3: counter faults and foreign frames, classified without a mistake.

    Each scenario (stuck, jumping, wrapping, duplicated, reordered counters; valid frames of
    another node, message or protocol version, i.e. under another data id; bit flips;
    timeouts) runs through the codec's receiver for a state and a command stream, and the
    default-option ones also through BridgeCore.on_frame (valid = a sample published) and
    the emulator's frame judge (valid = ``rx_valid``; its INITIAL and SYNC are one
    ``rx_resync``). A VALVE_STATE frame's tick is its event's index, always newer, so the
    bridge's tick rule never decides.
    """
    order = [VALID, INITIAL, SYNC, REPEATED, WRONG_SEQUENCE, WRONG_CRC, NO_DATA, None]
    confusion = {(e, o): 0 for e in order for o in order + ['other']}
    lines = []
    misclassified = 0
    events_judged = 0
    for receiver, make, any_options in RECEIVERS:
        for name, options, events, expected in SCENARIOS:
            if options and not any_options:
                continue
            assert len(events) == len(expected), name
            link = make(options)
            observed = []
            for index, (kind, counter, now) in enumerate(events):
                if kind == 'poll':
                    observed.append(link.poll(now))
                else:
                    observed.append(link.classify(*link.frame(kind, counter, tick=index + 1),
                                                  now))
            wrong = 0
            for e, o in zip(expected, observed):
                match = e in o if isinstance(o, tuple) else e is o
                wrong += not match
                confusion[(e, e if match else (o if o in order else 'other'))] += 1
            misclassified += wrong
            events_judged += len(events)
            lines.append('  %-40s %-40s %3d events, %d misclassified: %s' % (
                receiver, name, len(events), wrong,
                ' '.join('-' if o is None else o.name if isinstance(o, E2EStatus)
                         else '/'.join(getattr(x, 'name', str(x)) for x in o)
                         for o in observed)))
    label = {s: ('none' if s is None else s if isinstance(s, str) else s.name)[:8]
             for s in order + ['other']}
    header = '  %-14s' % 'expected\\got' + ''.join('%9s' % label[s] for s in order + ['other'])
    rows = ['  %-14s' % label[e] + ''.join('%9d' % confusion[(e, o)]
                                           for o in order + ['other']) for e in order]
    print('\nE2E classification of %d scenarios through %d receivers (%d events):\n%s\n'
          'confusion matrix:\n%s\n%s\nmisclassified: %d'
          % (len(SCENARIOS), len(RECEIVERS), events_judged, '\n'.join(lines), header,
             '\n'.join(rows), misclassified))
    per_status = ', '.join('%s %d' % (e.name, sum(confusion[(e, o)] for o in order + ['other']))
                           for e in order[:-1])
    reliability_figure(
        3, 'counter stuck/jumping/wrapping/duplicated/reordered, valid frame under another '
        'data id: classification matrix',
        '%d events (%d scenarios; codec state and command streams, BridgeCore, emulator): '
        '%d misclassified; expected %s' % (events_judged, len(SCENARIOS), misclassified,
                                           per_status),
        '0 misclassified')
    assert misclassified == 0


def test_repeated_command_stream_through_receive():
    """The valve side: commands from the host are judged the same way."""
    host = ValveProtocol(4)
    valve = ValveProtocol(4, e2e_timeouts_s={'VALVE_COMMAND': 0.005})
    sent = [host.encode_command(0.01 * k, ValveMode.ENABLE, k) for k in range(5)]
    statuses = []
    for k, (arbitration_id, data) in enumerate(sent + sent[-1:]):
        try:
            frame = valve.receive(arbitration_id, data, now=k * 1e-3)
            statuses.append(('valid', frame.tick))
        except FrameDecodeError as error:
            statuses.append((error.cause, None))
    assert statuses == [('initial', None), ('valid', 1), ('valid', 2), ('valid', 3),
                        ('valid', 4), ('repeated', None)]
    assert valve.check_timeouts(0.0051 + 4e-3) == [('VALVE_COMMAND', 4)]
    assert valve.checker('VALVE_COMMAND').counts[VALID] == 4


# -- random streams ------------------------------------------------------------------------


def test_random_stream_with_losses_duplicates_and_replays():
    """
    A genuine stream with random losses, duplicates and isolated replays of old frames.

    With max_delta=3, a genuine frame after at most 2 lost ones, a duplicate or a
    replay is VALID, and neither a duplicate nor a replay of a frame at most
    16 - max_delta - 1 = 12 counter steps old is ever VALID. (Older replays can alias:
    a 4-bit counter cannot tell them from new frames.)
    """
    rng = random.Random(2024)
    max_delta = 3
    checker = E2EChecker(max_delta=max_delta)
    sequence = []                    # absolute sequence numbers of the genuine frames sent
    counts = {'genuine': 0, 'genuine valid': 0, 'duplicate': 0, 'replay': 0,
              'duplicate or replay accepted': 0, 'genuine rejected after a clean one': 0}
    seq = 0
    now = 0.0
    previous = None
    for _ in range(50_000):
        now += PERIOD_S
        event = rng.random()
        if previous == 'genuine' and event < 0.05:
            status = checker.check(True, sequence[-1] % COUNTER_MODULUS, now)
            counts['duplicate'] += 1
            counts['duplicate or replay accepted'] += status is VALID
            previous = 'duplicate'
            continue
        if previous == 'genuine' and event < 0.08:
            window = [s for s in sequence[-14:-1]
                      if sequence[-1] - s <= COUNTER_MODULUS - max_delta - 1]
            if window:
                status = checker.check(True, rng.choice(window) % COUNTER_MODULUS, now)
                counts['replay'] += 1
                counts['duplicate or replay accepted'] += status is VALID
                previous = 'replay'
                continue
        seq += 1 + rng.choice([0] * 12 + [1, 2])
        status = checker.check(True, seq % COUNTER_MODULUS, now)
        counts['genuine'] += 1
        counts['genuine valid'] += status is VALID
        if previous in ('genuine', 'duplicate') and status is not VALID:
            counts['genuine rejected after a clean one'] += 1
        sequence.append(seq)
        previous = 'genuine'
    print('\nrandom stream, max_delta=3, 50000 events: %s; lost frames counted %d (sent %d)'
          % (counts, checker.lost_frames, seq - counts['genuine']))
    assert counts['duplicate or replay accepted'] == 0
    assert counts['genuine rejected after a clean one'] == 0
    assert counts['replay'] > 1000 and counts['duplicate'] > 1000
