"""Tests of the bus budget: exact classic frame lengths, bounds, FD, ISO-TP, the DBC traffic."""

import doctest
import random
import time

import can
import isotp
from poppet_valve_ros.can_codec import bus_budget
from poppet_valve_ros.can_codec import ValveMode
from poppet_valve_ros.can_codec import ValveProtocol
import pytest

#: Time an ISO-TP transfer of the cross-check gets [s] (it takes well under 1 s).
ISOTP_TIMEOUT = 30.0


def _bits_of(data):
    return [(byte >> shift) & 1 for byte in data for shift in range(7, -1, -1)]


def test_crc15_check_value_of_the_crc_catalogue():
    # CRC-15/CAN of the ASCII digits 1..9 (Greg Cook's CRC catalogue: check=0x059e).
    assert bus_budget.crc15(_bits_of(b'123456789')) == 0x059E
    assert bus_budget.crc15([]) == 0


def test_stuff_bits_after_five_equal_bits_the_stuff_bit_starting_the_next_run():
    assert bus_budget.stuff_bit_count([0] * 4) == 0
    assert bus_budget.stuff_bit_count([0] * 5) == 1
    # 00000 s(1) 1111 -> the stuff bit and four ones make five: a second stuff bit.
    assert bus_budget.stuff_bit_count([0] * 5 + [1] * 4) == 2
    assert bus_budget.stuff_bit_count([0, 1] * 20) == 0
    assert bus_budget.stuff_bit_count([1] * 21) == 4   # constant bits: one in six
    # The worst case: after the first five, runs of four of the stuff bit's own value.
    assert bus_budget.stuff_bit_count([0] * 5 + [1] * 4 + [0] * 4 + [1] * 4 + [0] * 4) == 5


def test_classic_frame_without_data_of_a_known_length():
    # Identifier 0x000, DLC 0: SOF..DLC are 19 zeros, CRC-15 of 19 zeros is 0.
    # 34 zero bits -> a stuff bit (a one) after every five zeros: 6.
    assert bus_budget.classic_frame_bits(0x000, b'') == 34 + 6 + 13
    assert bus_budget.classic_frame_bits(0x555, b'') <= bus_budget.classic_frame_bits_worst(0)


def test_worst_case_bounds_and_is_reached():
    assert [bus_budget.classic_frame_bits_worst(n) for n in (0, 7, 8)] == [55, 125, 135]
    assert bus_budget.classic_frame_bits_worst(8, extended=True) == 67 + 64 + 29
    rng = random.Random(7)
    for _ in range(2000):
        n = rng.randint(0, 8)
        ident = rng.randrange(1 << 11)
        data = bytes(rng.randrange(256) for _ in range(n))
        bits = bus_budget.classic_frame_bits(ident, data)
        assert 47 + 8 * n <= bits <= bus_budget.classic_frame_bits_worst(n)
        ext = rng.randrange(1 << 29)
        assert (67 + 8 * n <= bus_budget.classic_frame_bits(ext, data, extended=True)
                <= bus_budget.classic_frame_bits_worst(n, extended=True))


def test_bad_frames_are_refused_with_a_reason():
    with pytest.raises(ValueError, match='at most 8'):
        bus_budget.classic_frame_bits(0x100, bytes(9))
    with pytest.raises(ValueError, match='does not fit 11 bits'):
        bus_budget.classic_frame_bits(0x800, b'')
    with pytest.raises(ValueError, match='0..8'):
        bus_budget.classic_frame_bits_worst(9)
    with pytest.raises(ValueError, match='at most 64'):
        bus_budget.fd_payload_size(65)
    with pytest.raises(ValueError, match='at least one byte'):
        bus_budget.isotp_frames(0)
    with pytest.raises(ValueError, match='at least one valve'):
        bus_budget.host_loop_budget(0, 1_000_000)


def test_the_valves_real_frames_are_shorter_than_the_bound():
    valve = ValveProtocol(node_id=1)
    worst = bus_budget.classic_frame_bits_worst
    for tick in range(0, 65536, 997):
        ident, data = valve.encode_command((tick % 200 - 100) * 0.01, ValveMode.ENABLE,
                                           tick=tick)
        assert 47 + 8 * len(data) <= bus_budget.classic_frame_bits(ident, data) <= worst(7)


def test_fd_payload_sizes_and_frame_times():
    assert [bus_budget.fd_payload_size(n) for n in (0, 8, 9, 13, 33, 64)] == [
        0, 8, 12, 16, 48, 64]
    # Without bit-rate switching an 8-byte FD frame is longer than a classic one
    # (stuff count, fixed stuff bits, CRC-17); switched at 5x it is shorter.
    slow = bus_budget.fd_frame_time(8, 1e6, 1e6)
    fast = bus_budget.fd_frame_time(8, 1e6, 5e6)
    assert slow > bus_budget.classic_frame_bits_worst(8) / 1e6 > fast
    # 64 bytes: 34 arbitration and tail bits at 1 Mbit/s, 678 data-phase bits at 5 Mbit/s.
    assert bus_budget.fd_frame_time(64, 1e6, 5e6) == pytest.approx(34e-6 + 678 / 5e6)


@pytest.mark.parametrize('length, block_size, expected', [
    (1, 0, (1, 0)), (7, 0, (1, 0)), (8, 0, (2, 1)), (13, 0, (2, 1)), (14, 0, (3, 1)),
    (4095, 0, (586, 1)), (4096, 0, (586, 1)), (4100, 0, (587, 1)), (100, 4, (15, 4))])
def test_isotp_frames(length, block_size, expected):
    assert bus_budget.isotp_frames(length, block_size) == expected


@pytest.mark.parametrize('length, block_size', [(5, 0), (62, 0), (300, 8), (4095, 0),
                                                (5000, 16)])
def test_isotp_frames_match_can_isotp_on_a_virtual_bus(length, block_size):
    """The frame count is the one the can-isotp package puts on the bus."""
    channel = 'isotp_%d_%d' % (length, block_size)
    tx_bus = can.Bus(interface='virtual', channel=channel, receive_own_messages=False)
    rx_bus = can.Bus(interface='virtual', channel=channel)
    tap = can.Bus(interface='virtual', channel=channel)
    params = {'blocksize': block_size, 'stmin': 0, 'tx_data_length': 8,
              'tx_data_min_length': 8, 'tx_padding': 0xCC, 'max_frame_size': 1 << 16,
              'wftmax': 0, 'rx_flowcontrol_timeout': 5000,
              'rx_consecutive_frame_timeout': 5000}
    address_tx = isotp.Address(isotp.AddressingMode.Normal_11bits, txid=0x601, rxid=0x581)
    address_rx = isotp.Address(isotp.AddressingMode.Normal_11bits, txid=0x581, rxid=0x601)
    sender = isotp.CanStack(tx_bus, address=address_tx, params=params)
    receiver = isotp.CanStack(rx_bus, address=address_rx, params=params)
    payload = bytes(random.Random(length).randrange(256) for _ in range(length))
    try:
        sender.start()
        receiver.start()
        sender.send(payload)
        received = receiver.recv(block=True, timeout=ISOTP_TIMEOUT)
        deadline = time.monotonic() + ISOTP_TIMEOUT
        while sender.transmitting() and time.monotonic() < deadline:
            time.sleep(0.001)
    finally:
        sender.stop()
        receiver.stop()
    assert received == payload
    frames = []
    while True:
        msg = tap.recv(timeout=0)
        if msg is None:
            break
        frames.append(msg)
    for bus in (tx_bus, rx_bus, tap):
        bus.shutdown()
    data_frames = sum(1 for f in frames if f.arbitration_id == 0x601)
    flow_frames = sum(1 for f in frames if f.arbitration_id == 0x581)
    assert all(f.dlc == 8 for f in frames)
    assert (data_frames, flow_frames) == bus_budget.isotp_frames(length, block_size)
    transfer = bus_budget.isotp_transfer('x', length, block_size)
    assert transfer.frames == len(frames)
    assert transfer.bits >= sum(bus_budget.classic_frame_bits(f.arbitration_id, f.data)
                                for f in frames)


def test_valve_loop_transfers_of_the_papers_trial():
    down, up = bus_budget.valve_loop_transfers(3200, block_size=0)
    # Blocks: headers of 62 and 43 bytes, int16 channels (2 down, 5 up), CRC-32; in
    # segments of 1,024 bytes, each with a 9-byte header and a CRC-32 of its own.
    program, log = 62 + 2 * 2 * 3200 + 4, 43 + 5 * 2 * 3200 + 4
    assert (-(-program // 1024), -(-log // 1024)) == (13, 32)
    assert down.length == program + 13 * 13 and up.length == log + 32 * 13
    # A full segment, 1,037 bytes: a first frame of 6 bytes, 148 consecutive frames of 7.
    full = 1 + -(-(1037 - 6) // 7)
    last = 1 + -(-(program - 12 * 1024 + 13 - 6) // 7)
    assert down.frames == 12 * (full + 1) + last + 1        # one flow control each
    # The link's block size 16: a flow control before every 16 consecutive frames.
    linked, _ = bus_budget.valve_loop_transfers(3200)
    assert linked.frames == 12 * (full + -(-(full - 1) // 16)) + last + -(-(last - 1) // 16)
    assert up.bits == up.frames * 135
    # A mass-flow trial: two more channels down (the air-force terms), one more up.
    down, up = bus_budget.valve_loop_transfers(3200, block_size=0, optional=True)
    program, log = program + 2 * 2 * 3200, log + 2 * 3200
    assert down.length == program + -(-program // 1024) * 13
    assert up.length == log + -(-log // 1024) * 13
    assert 'stiffness, pressure gain' in down.name and 'log of 6 channels' in up.name
    assert up.seconds(1_000_000) == pytest.approx(up.bits * 1e-6)
    with pytest.raises(ValueError, match='at least one sample'):
        bus_budget.valve_loop_transfers(0)


def test_valve_traffic_from_the_dbc():
    traffic = {item.name: item for item in bus_budget.valve_traffic()}
    assert set(bus_budget.TICK_FRAMES) <= set(traffic)
    assert [traffic[n].length for n in bus_budget.TICK_FRAMES] == [8, 7, 7]
    assert traffic['NODE_HEARTBEAT'].period_s == pytest.approx(0.1)
    assert traffic['NODE_HEARTBEAT'].count(3) == 4            # 3 valves + the regulator
    assert traffic['SUPPLY_STATE'].count(3) == 1
    assert traffic['SUPPLY_STATE'].period_s == pytest.approx(0.01)
    assert 'NODE_EMCY' not in traffic                         # event-driven, no budget


def test_host_loop_budget_one_valve_at_1_mbit():
    budget = bus_budget.host_loop_budget(1, 1_000_000)
    assert budget.tick_time_s == pytest.approx((135 + 125 + 125) * 1e-6)
    # Heartbeats, supply state and command, the flow sensor's VALVE_FLOW every 10 ms.
    periodic = (2 * 135 / 0.1 + 135 / 0.01 + 105 / 0.1 + 125 / 0.01) * 1e-6
    assert budget.periodic_load == pytest.approx(periodic)
    assert budget.max_rate_hz == pytest.approx((1 - periodic) / 385e-6)
    assert 2_500 < budget.max_rate_hz < 2_600
    assert budget.load(budget.max_rate_hz) == pytest.approx(1.0)
    three = bus_budget.host_loop_budget(3, 1_000_000)
    assert three.max_rate_hz < budget.max_rate_hz / 2.9
    assert bus_budget.host_loop_budget(1, 1_000_000, fd=True).max_rate_hz > budget.max_rate_hz


def test_phase_lag_of_a_delay():
    assert bus_budget.phase_lag_deg(1e-3, 64.0) == pytest.approx(23.04)


def test_doctests():
    assert doctest.testmod(bus_budget).failed == 0
