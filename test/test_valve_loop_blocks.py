"""Valve-loop blocks: round trips, quantisation, and every refusal with its cause."""

import struct
import zlib

import numpy as np
from poppet_valve_ros.can_codec import bus_budget
from poppet_valve_ros.can_codec import valve_loop_layout
from poppet_valve_ros.references import paper_reference
from poppet_valve_ros.valve_loop import blocks
from poppet_valve_ros.valve_loop.blocks import TransferCause
import pytest

REFERENCE = paper_reference(16_000.0).positions
LOG = blocks.Kind.LOG_SEGMENT
RNG = np.random.default_rng(7)
FEEDFORWARD = (0.4 * np.sin(np.arange(REFERENCE.size) / 90.0)
               + RNG.normal(0, 0.01, REFERENCE.size))


def program(**changes):
    values = dict(program_id=513, boot_id=77, sample_rate_hz=16_000.0, kp=442.0, ki=1.0e4,
                  kd=0.819, td=6.6e-4, current_limit_a=2.0, dither_amplitude_a=0.04,
                  dither_frequency_hz=400.0, dp_init_pa=250_000.0, reference=REFERENCE,
                  feedforward=FEEDFORWARD, telemetry_decimation=16)
    values.update(changes)
    return blocks.TrialProgram(**values)


def log(**changes):
    n = REFERENCE.size
    values = dict(program_id=513, boot_id=77, faults=blocks.LogFault.NONE, trial_counter=9,
                  sample_rate_hz=16_000.0, dp_init_pa=249_873.0, reference=REFERENCE,
                  position=REFERENCE + RNG.normal(0, 3e-6, n), feedforward=FEEDFORWARD,
                  current=FEEDFORWARD + 0.1, upstream_pressure=np.full(n, 351_325.0))
    values.update(changes)
    return blocks.TrialLog(**values)


def reseal(block):
    """Return ``block`` with its CRC-32 made right again (a consistent hostile block)."""
    body = bytes(block[:-4])
    return body + struct.pack('<I', zlib.crc32(body))


def test_program_round_trip_within_half_a_step_of_its_scale():
    block = program().encode()
    assert len(block) == blocks.program_size(REFERENCE.size) == 12_866
    back = blocks.TrialProgram.decode(block)
    assert (back.program_id, back.boot_id, back.telemetry_decimation) == (513, 77, 16)
    ref_step = np.max(np.abs(REFERENCE)) / blocks.RAW_MAX
    ff_step = np.max(np.abs(FEEDFORWARD)) / blocks.RAW_MAX
    assert np.max(np.abs(back.reference - REFERENCE)) <= 0.5 * ref_step * (1 + 1e-6)
    assert np.max(np.abs(back.feedforward - FEEDFORWARD)) <= 0.5 * ff_step * (1 + 1e-6)
    for name in ('kp', 'ki', 'kd', 'td', 'current_limit_a', 'dp_init_pa'):
        assert getattr(back, name) == pytest.approx(getattr(program(), name), rel=1e-7)


def test_log_round_trip_and_faults():
    original = log(faults=blocks.LogFault.CUT_SHORT | blocks.LogFault.SATURATED)
    block = original.encode()
    assert len(block) == blocks.log_size(REFERENCE.size) == 32_047
    back = blocks.TrialLog.decode(block)
    assert back.faults == blocks.LogFault.CUT_SHORT | blocks.LogFault.SATURATED
    for name in blocks.LOG_CHANNELS:
        values = getattr(original, name)
        step = np.max(np.abs(values)) / blocks.RAW_MAX
        assert np.max(np.abs(getattr(back, name) - values)) <= 0.5 * step * (1 + 1e-6)
    # The position error through the log: quantisation far below the 3 um floor.
    error = (back.reference - back.position) - (original.reference - original.position)
    assert np.sqrt(np.mean(error ** 2)) < 0.05e-6


#: The air-force terms of a mass-flow trial: a stiffness row [A/m] and a pressure gain [A/Pa].
STIFFNESS = 900.0 + 300.0 * np.cos(np.arange(REFERENCE.size) / 400.0)
PRESSURE_GAIN = -2.0e-6 * (1.0 + REFERENCE / np.max(REFERENCE))


def test_program_with_the_air_terms_round_trip_and_each_alone():
    both = program(stiffness=STIFFNESS, pressure_gain=PRESSURE_GAIN)
    block = both.encode()
    assert len(block) == blocks.program_size(REFERENCE.size, 2)
    back = blocks.TrialProgram.decode(block)
    for name, values in (('stiffness', STIFFNESS), ('pressure_gain', PRESSURE_GAIN)):
        step = np.max(np.abs(values)) / blocks.RAW_MAX
        assert np.max(np.abs(getattr(back, name) - values)) <= 0.5 * step * (1 + 1e-6)
    assert np.array_equal(back.reference, blocks.TrialProgram.decode(
        program().encode()).reference)
    for name, values in (('stiffness', STIFFNESS), ('pressure_gain', PRESSURE_GAIN)):
        alone = blocks.TrialProgram.decode(program(**{name: values}).encode())
        assert getattr(alone, name) is not None
        other = 'pressure_gain' if name == 'stiffness' else 'stiffness'
        assert getattr(alone, other) is None
    assert blocks.TrialProgram.decode(program().encode()).stiffness is None
    # Asking for the log's mass flow adds no channel.
    asked = program(log_mass_flow=True).encode()
    assert len(asked) == len(program().encode())
    assert blocks.TrialProgram.decode(asked).log_mass_flow
    assert not blocks.TrialProgram.decode(program().encode()).log_mass_flow
    # Asking the valve to follow the friction adds none either; the two flags stay apart.
    both = blocks.TrialProgram.decode(program(log_mass_flow=True,
                                              follow_friction=True).encode())
    assert both.follow_friction and both.log_mass_flow
    alone = blocks.TrialProgram.decode(program(follow_friction=True).encode())
    assert alone.follow_friction and not alone.log_mass_flow and alone.stiffness is None
    assert len(program(follow_friction=True).encode()) == len(program().encode())
    assert not blocks.TrialProgram.decode(program().encode()).follow_friction


def test_log_mass_flow_keeps_its_gaps():
    n = REFERENCE.size
    flow = np.full(n, np.nan)
    flow[::160] = np.linspace(1.0e-4, 8.0e-4, flow[::160].size)    # every 10 ms
    original = log(mass_flow=flow)
    block = original.encode()
    assert len(block) == blocks.log_size(n, 1)
    back = blocks.TrialLog.decode(block)
    assert np.array_equal(np.isnan(back.mass_flow), np.isnan(flow))
    step = np.nanmax(flow) / blocks.RAW_MAX
    assert np.nanmax(np.abs(back.mass_flow - flow)) <= 0.5 * step * (1 + 1e-6)
    # No reading at all: every sample marked, none invented.
    none = blocks.TrialLog.decode(log(mass_flow=np.full(n, np.nan)).encode())
    assert np.all(np.isnan(none.mass_flow))
    assert blocks.TrialLog.decode(log().encode()).mass_flow is None


def _hostile_flagged():
    with_terms = program(stiffness=STIFFNESS).encode()
    unknown = bytearray(program().encode())
    unknown[5] |= 0x10                          # a flag nothing answers to
    missing = bytearray(program().encode())
    missing[5] |= 0x01                          # stiffness named, its samples absent
    zero_scale = bytearray(with_terms)
    header = list(valve_loop_layout.PROGRAM_HEADER.unpack_from(zero_scale))
    header[-2] = 0.0                            # the stiffness scale
    zero_scale[:valve_loop_layout.PROGRAM_HEADER.size] = \
        valve_loop_layout.PROGRAM_HEADER.pack(*header)
    negative = program(stiffness=-STIFFNESS).encode()
    log_unknown = bytearray(log().encode())
    log_unknown[6] |= 0x02
    log_missing = bytearray(log().encode())
    log_missing[6] |= 0x01
    return [
        ('program: unknown flag bit', blocks.TrialProgram, reseal(unknown),
         TransferCause.OUT_OF_RANGE),
        ('program: a flagged channel missing', blocks.TrialProgram, reseal(missing),
         TransferCause.WRONG_LENGTH),
        ('program: a flagged channel of scale 0', blocks.TrialProgram, reseal(zero_scale),
         TransferCause.OUT_OF_RANGE),
        ('program: a negative stiffness', blocks.TrialProgram, negative,
         TransferCause.OUT_OF_RANGE),
        ('log: unknown flag bit', blocks.TrialLog, reseal(log_unknown),
         TransferCause.OUT_OF_RANGE),
        ('log: the mass flow flagged, missing', blocks.TrialLog, reseal(log_missing),
         TransferCause.WRONG_LENGTH),
    ]


@pytest.mark.parametrize('case, kind, block, cause', _hostile_flagged(),
                         ids=[c[0] for c in _hostile_flagged()])
def test_hostile_optional_channels_refused_with_their_cause(case, kind, block, cause):
    with pytest.raises(blocks.TransferError) as info:
        kind.decode(block)
    assert info.value.cause is cause, str(info.value)


def test_unencodable_optional_channels_refused():
    nan_at_5 = np.where(np.arange(REFERENCE.size) == 5, np.nan, STIFFNESS)
    for changes in ({'stiffness': nan_at_5}, {'pressure_gain': PRESSURE_GAIN[:-1]}):
        with pytest.raises(blocks.TransferError):
            program(**changes).encode()
    with pytest.raises(blocks.TransferError) as info:
        log(mass_flow=np.where(np.arange(REFERENCE.size) == 5, np.inf, np.nan)).encode()
    assert info.value.cause is TransferCause.OUT_OF_RANGE


def test_sizes_agree_with_the_bus_budget():
    down, up = bus_budget.valve_loop_transfers(REFERENCE.size)
    assert up.length == sum(len(m) for m in blocks.log_segments(log()))
    assert down.length == sum(len(m) for m in blocks.program_segments(program()))
    assert up.length - len(log().encode()) == 32 * 13      # 32 segments: header, CRC
    assert down.length - len(program().encode()) == 13 * 13
    down, up = bus_budget.valve_loop_transfers(REFERENCE.size, optional=True)
    flow = np.where(np.arange(REFERENCE.size) % 160 == 0, 4e-4, np.nan)
    assert up.length == sum(len(m) for m in blocks.log_segments(log(mass_flow=flow)))
    assert down.length == sum(len(m) for m in blocks.program_segments(
        program(stiffness=STIFFNESS, pressure_gain=PRESSURE_GAIN)))
    assert valve_loop_layout.transfer_ids(3) == (0x603, 0x583)
    with pytest.raises(ValueError):
        valve_loop_layout.transfer_ids(0)


def _hostile_programs():
    good = program().encode()
    flipped = bytearray(good)
    flipped[1000] ^= 0x10
    version = bytearray(good)
    version[1] = blocks.VERSION + 1
    kind = bytearray(good)
    kind[0] = blocks.Kind.LOG
    long_count = bytearray(good)
    long_count[6:8] = struct.pack('<H', REFERENCE.size + 1)
    return [
        ('one flipped bit', bytes(flipped), TransferCause.BAD_CRC),
        ('truncated', good[:-7], TransferCause.BAD_CRC),
        ('shorter than a header', good[:20], TransferCause.WRONG_LENGTH),
        ('wrong version', reseal(version), TransferCause.WRONG_VERSION),
        ('a log where a program belongs', reseal(kind), TransferCause.WRONG_KIND),
        ('sample count beyond the data', reseal(long_count), TransferCause.WRONG_LENGTH),
        ('NaN gain', program(kp=float('nan')).encode(), TransferCause.OUT_OF_RANGE),
        ('zero filter time', program(td=0.0).encode(), TransferCause.OUT_OF_RANGE),
        ('feedforward beyond the limit', program(current_limit_a=0.2).encode(),
         TransferCause.OUT_OF_RANGE),
        ('zero rate', program(sample_rate_hz=0.0).encode(), TransferCause.OUT_OF_RANGE),
    ]


@pytest.mark.parametrize('case, block, cause', _hostile_programs(),
                         ids=[c[0] for c in _hostile_programs()])
def test_hostile_program_refused_with_its_cause(case, block, cause):
    with pytest.raises(blocks.TransferError) as info:
        blocks.TrialProgram.decode(block)
    assert info.value.cause is cause, str(info.value)
    assert str(info.value)


def test_every_single_bit_flip_of_a_log_is_refused():
    good = bytearray(log(reference=REFERENCE[:200], position=REFERENCE[:200],
                         feedforward=FEEDFORWARD[:200], current=FEEDFORWARD[:200],
                         upstream_pressure=np.full(200, 2e5)).encode())
    refused = 0
    for bit in range(len(good) * 8):
        block = bytearray(good)
        block[bit // 8] ^= 1 << (bit % 8)
        try:
            blocks.TrialLog.decode(bytes(block))
        except blocks.TransferError:
            refused += 1
    assert refused == len(good) * 8


def test_unencodable_values_refused():
    with pytest.raises(blocks.TransferError) as info:
        program(feedforward=np.where(np.arange(REFERENCE.size) == 5, np.inf, 0.0)).encode()
    assert info.value.cause is TransferCause.OUT_OF_RANGE
    with pytest.raises(blocks.TransferError) as info:
        program(feedforward=FEEDFORWARD[:-1]).encode()
    assert info.value.cause is TransferCause.WRONG_LENGTH
    with pytest.raises(blocks.TransferError):
        program(program_id=70_000).encode()


def test_control_and_status_round_trip_and_refusals():
    order = blocks.Control(blocks.Kind.RUN, 0, 77, 160)
    data = order.encode()
    assert len(data) == 7          # one ISO-TP single frame of classic CAN
    assert blocks.Control.decode(data) == order
    status = blocks.Status(blocks.StatusCode.PROGRAM_REFUSED, 513, TransferCause.BAD_CRC)
    assert blocks.Status.decode(status.encode()).cause is TransferCause.BAD_CRC
    assert blocks.Status(blocks.StatusCode.TRIAL_DONE, 1, 3200).cause is TransferCause.NONE
    for data, cause in ((data[:6], TransferCause.WRONG_LENGTH),
                        (bytes([blocks.Kind.PROGRAM]) + data[1:], TransferCause.WRONG_KIND),
                        (data[:1] + b'\x07' + data[2:], TransferCause.WRONG_VERSION)):
        with pytest.raises(blocks.TransferError) as info:
            blocks.Control.decode(data)
        assert info.value.cause is cause
    with pytest.raises(blocks.TransferError) as info:
        blocks.Status.decode(blocks.STATUS.pack(blocks.Kind.STATUS, blocks.VERSION, 0, 99,
                                                0))
    assert info.value.cause is TransferCause.OUT_OF_RANGE
    assert blocks.message_kind(b'') is None and blocks.message_kind(b'\xee') is None


def test_log_segments_gathered_in_any_order_give_the_log():
    original = log()
    messages = blocks.log_segments(original)
    assert len(messages) == 32
    assert all(len(m) <= blocks.SEGMENT_BYTES + 13 for m in messages)
    assembly = blocks.Assembly(513, 77)
    order = np.random.default_rng(3).permutation(len(messages))
    for n, index in enumerate(order):
        assert assembly.add(blocks.Segment.decode(messages[index], LOG))
        assert not assembly.add(blocks.Segment.decode(messages[index], LOG))   # a repeat
        assert assembly.received == n + 1 and len(assembly.missing()) == 31 - n
    assert assembly.complete and assembly.duplicates == 32
    back = blocks.TrialLog.decode(assembly.block())
    assert back.encode() == original.encode()
    # A program the same way, host to valve: 13 segments.
    messages = blocks.program_segments(program())
    assembly = blocks.Assembly(513, 77)
    for message in reversed(messages):
        assert assembly.add(blocks.Segment.decode(message, blocks.Kind.PROGRAM_SEGMENT))
    assert len(messages) == 13 and assembly.repeats(
        blocks.Segment.decode(messages[4], blocks.Kind.PROGRAM_SEGMENT))
    assert blocks.TrialProgram.decode(assembly.block()).encode() == program().encode()


def _hostile_segments():
    good = blocks.log_segments(log())
    segment = blocks.Segment.decode(good[3], LOG)
    flipped = bytearray(good[3])
    flipped[100] ^= 0x01
    header = blocks.SEGMENT_HEADER.size

    def made(**changes):
        return blocks.Segment(**dict(segment.__dict__, **changes)).encode()
    return [
        ('one flipped bit', bytes(flipped), TransferCause.BAD_CRC),
        ('no data', made(data=b''), TransferCause.WRONG_LENGTH),
        ('more than a segment', made(data=bytes(blocks.SEGMENT_BYTES + 1)),
         TransferCause.WRONG_LENGTH),
        ('wrong version', reseal(good[3][:1] + bytes([blocks.VERSION + 1]) + good[3][2:]),
         TransferCause.WRONG_VERSION),
        ('a status kind', reseal(bytes([blocks.Kind.STATUS]) + good[3][1:]),
         TransferCause.WRONG_KIND),
        ('a program segment where a log one belongs',
         blocks.program_segments(program())[0], TransferCause.WRONG_KIND),
        ('index beyond the count', made(index=32), TransferCause.OUT_OF_RANGE),
        ('count of all segments', made(count=blocks.ALL_SEGMENTS), TransferCause.OUT_OF_RANGE),
        ('shorter than its header', good[3][:header], TransferCause.WRONG_LENGTH),
    ]


@pytest.mark.parametrize('case, message, cause', _hostile_segments(),
                         ids=[c[0] for c in _hostile_segments()])
def test_hostile_segment_refused_with_its_cause(case, message, cause):
    with pytest.raises(blocks.TransferError) as info:
        blocks.Segment.decode(message, LOG)
    assert info.value.cause is cause, str(info.value)


def test_a_segment_of_another_log_changes_nothing_gathered():
    messages = blocks.log_segments(log())
    segment = blocks.Segment.decode(messages[0], LOG)
    assembly = blocks.Assembly(513, 77)
    assembly.add(segment)
    for changes, cause in (({'program_id': 514}, TransferCause.WRONG_PROGRAM),
                           ({'boot_id': 78}, TransferCause.WRONG_BOOT),
                           ({'count': 31, 'index': 1}, TransferCause.WRONG_LENGTH),
                           ({'index': 1, 'data': b'short'}, TransferCause.WRONG_LENGTH)):
        with pytest.raises(blocks.TransferError) as info:
            assembly.add(blocks.Segment(**dict(segment.__dict__, **changes)))
        assert info.value.cause is cause
    assert assembly.received == 1 and assembly.missing() == list(range(1, 32))
    assembly.clear()
    assert assembly.count is None and assembly.missing() == [] and not assembly.complete
