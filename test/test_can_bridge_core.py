"""ROS-free logic of the can_bridge node (poppet_valve_ros.bridge), with plain pytest."""

import math
import random

import can
from poppet_valve_ros.bridge import BridgeConfig
from poppet_valve_ros.bridge import BridgeCore
from poppet_valve_ros.bridge import BusGone
from poppet_valve_ros.bridge import BusSupervisor
from poppet_valve_ros.bridge import CommandRejected
from poppet_valve_ros.bridge import FlowSample
from poppet_valve_ros.bridge import frame_stamp_ns
from poppet_valve_ros.bridge import LatencyStats
from poppet_valve_ros.bridge import StampTickMap
from poppet_valve_ros.bridge import ValveSample
from poppet_valve_ros.bridge import VelocityFilter
from poppet_valve_ros.bridge.core import RESYNC_FRAMES
from poppet_valve_ros.bridge.liveness import NodeLiveness
from poppet_valve_ros.can_codec import FirmwareState
from poppet_valve_ros.can_codec import tick_delta
from poppet_valve_ros.can_codec import ValveMode
from poppet_valve_ros.can_codec import ValveProtocol
import pytest

import hostile_frames  # noqa: I100 (test helper)


def test_stamp_map_unique_increasing_and_bounded():
    stamps = StampTickMap(size=3)
    assert stamps.add(100, 1, 0.0) == 100
    assert stamps.add(100, 2, 0.0) == 101  # equal stamp bumped by 1 ns
    assert stamps.add(50, 3, 0.0) == 102   # clock stepped back: still increasing
    stamps.add(200, 4, 0.0)
    assert stamps.lookup(100) is None      # evicted (size 3)
    assert stamps.lookup(101) == (2, 0.0)
    assert stamps.newest() == (200, 4, 0.0)


def test_frame_stamp_uses_frame_time_when_plausible():
    assert frame_stamp_ns(10.5, 10_000_000_000) == 10_500_000_000
    assert frame_stamp_ns(100.0, 10_000_000_000) == 10_000_000_000  # 90 s skew: node clock
    assert frame_stamp_ns(None, 7) == 7


def test_velocity_finite_difference_and_filter():
    vel = VelocityFilter(tick_rate=1000.0, cutoff=1e9)  # cutoff far above: raw difference
    assert math.isnan(vel.update(0.0, None))
    assert vel.update(1e-3, 1) == pytest.approx(1.0)     # 1 mm in 1 ms
    assert vel.update(3e-3, 2) == pytest.approx(1.0)     # 2 mm over 2 ticks
    assert math.isnan(vel.update(3e-3, 1000))           # gap beyond max_gap
    slow = VelocityFilter(tick_rate=1000.0, cutoff=10.0)
    slow.update(0.0, None)
    slow.update(1e-3, 1)
    alpha = 1 - math.exp(-2 * math.pi * 10.0 * 1e-3)
    assert slow.update(1e-3, 1) == pytest.approx(1.0 + alpha * (0.0 - 1.0))


def test_latency_stats_percentiles():
    stats = LatencyStats(size=1000)
    for k in range(101):
        stats.add(k * 1e-6)
    summary = stats.summary()
    assert summary['count'] == 101
    assert summary['median_s'] == pytest.approx(50e-6)
    assert summary['p99_s'] == pytest.approx(99e-6)


def test_liveness_nothing_lost_before_first_heartbeat():
    live = NodeLiveness(timeout=0.3)
    assert not live.check(100.0) and live.status == 'unknown'
    proto = ValveProtocol(1)
    beat = proto.decode(*proto.encode_heartbeat(FirmwareState.READY, 1))
    assert live.on_heartbeat(beat, 0.0) == 'first'
    assert not live.check(0.3)
    assert live.check(0.31) and live.status == 'lost' and live.losses == 1
    assert not live.check(0.5)  # declared once
    assert live.on_heartbeat(beat, 0.6) == 'recovered'


class _FakeClock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def test_supervisor_backoff_doubles_and_resets():
    clock = _FakeClock()
    attempts = []

    def factory():
        attempts.append(clock.now)
        if len(attempts) in (2, 3):
            raise can.CanInitializationError('no such device')
        return can.Bus(interface='virtual', channel='sup_test')

    sup = BusSupervisor(factory, 0.1, 0.3, clock=clock)
    bus = sup.ensure_open()
    assert bus is not None and sup.state == 'open'
    sup.lost('gone')
    assert sup.state == 'gone' and sup.bus is None and sup.bus_failures == 1
    with pytest.raises(BusGone):
        sup.send(can.Message(arbitration_id=1, data=b''))
    assert sup.ensure_open() is None             # not due before 0.1 s
    clock.now = 0.1
    assert sup.ensure_open() is None             # attempt 2 fails: next after 0.2 s
    clock.now = 0.29
    assert sup.ensure_open() is None and len(attempts) == 2
    clock.now = 0.31
    assert sup.ensure_open() is None             # attempt 3 fails: next after 0.3 s (max)
    assert sup.backoff == pytest.approx(0.3) and len(attempts) == 3
    clock.now = 0.62
    assert sup.ensure_open() is not None and sup.reconnects == 1
    sup.mark_healthy()
    assert sup.backoff == pytest.approx(0.1)
    sup.close()
    sup.close()


def _core(**kwargs):
    return BridgeCore(BridgeConfig(**kwargs)), ValveProtocol(1)


def _feed(core, encoded, now, stamp):
    return core.on_frame(encoded[0], encoded[1], now, stamp)


def test_core_publishes_only_newer_valid_samples():
    core, peer = _core()
    assert _feed(core, peer.encode_state(1e-4, 0.1, 5), 0.0, 1) is None  # INITIAL
    sample = _feed(core, peer.encode_state(2e-4, 0.1, 6), 0.001, 2)
    assert isinstance(sample, ValveSample) and sample.tick == 6
    core.command(sample.stamp_ns, 0.5, 0.0015)                          # tick 6 answered
    assert _feed(core, peer.encode_state(2e-4, 0.1, 6), 0.002, 3) is None  # same tick
    assert _feed(core, peer.encode_state(2e-4, 0.1, 4), 0.003, 4) is None  # older tick
    assert core.rx_rejected['not_newer'] == 2 and core.rx_rejected['initial'] == 1


def test_core_publishes_the_flow_sensor_on_its_own_cycle_newer_ticks_only():
    core, peer = _core()
    assert _feed(core, peer.encode_flow(1.0e-3, 16), 0.0, 1) is None    # INITIAL
    sample = _feed(core, peer.encode_flow(2.5e-3, 32), 0.001, 5)
    assert isinstance(sample, FlowSample) and sample.tick == 32
    assert sample.mass_flow_kg_s == pytest.approx(2.5e-3, abs=1e-8) and sample.stamp_ns == 5
    assert _feed(core, peer.encode_flow(2.6e-3, 32), 0.002, 6) is None  # same tick
    later = _feed(core, peer.encode_flow(2.6e-3, 48), 0.003, 5)         # stamp not newer
    assert later.stamp_ns == 6 and later.tick == 48
    assert core.rx_rejected['not_newer'] == 1
    # Its ticks are apart by its cycle: RESYNC_FRAMES frames behind a forged tick that
    # go on rising bring the stream back, whatever their step.
    _feed(core, peer.encode_flow(0.0, 30_000), 0.004, 7)                # a forged tick
    taken = [_feed(core, peer.encode_flow(1e-3, 64 + 16 * k), 0.005, 8 + k)
             for k in range(RESYNC_FRAMES)]
    assert taken[:-1] == [None] * (RESYNC_FRAMES - 1) and taken[-1].tick == 64 + 16 * (
        RESYNC_FRAMES - 1)
    assert core.tick_resyncs == 1


def test_core_republishes_a_resent_unanswered_sample_under_its_stamp():
    # A lockstep firmware re-sends the sample it waits for; if no command answered it (a
    # late one was refused), it goes out again under its first stamp with a fresh age, so
    # the controller answers it again and the loop goes on.
    core, peer = _core(command_deadline=0.01)
    _feed(core, peer.encode_state(1e-4, 0.1, 5), 0.0, 1)                # INITIAL
    sample = _feed(core, peer.encode_state(2e-4, 0.1, 6), 0.001, 2)
    with pytest.raises(CommandRejected) as info:
        core.command(sample.stamp_ns, 0.5, 0.05)                        # 49 ms: late
    assert info.value.cause == 'late'
    assert _feed(core, peer.encode_state(2e-4, 0.1, 6), 0.005, 3) is None  # too young
    again = _feed(core, peer.encode_state(2e-4, 0.1, 6), 0.055, 3)      # re-sent
    assert isinstance(again, ValveSample) and again.stamp_ns == sample.stamp_ns
    assert again.tick == 6 and core.resent_samples == 1
    _, _, tick, age = core.command(again.stamp_ns, 0.5, 0.056)          # now in time
    assert tick == 6 and age == pytest.approx(0.001)
    assert _feed(core, peer.encode_state(2e-4, 0.1, 6), 0.06, 4) is None  # answered now
    assert core.rx_rejected['not_newer'] == 2


def test_core_answers_again_a_sample_whose_command_was_lost():
    # Answered, but the command never reached the firmware (a datagram bus dropped it): the
    # firmware keeps re-sending the tick. The command deadline (10 ms) after the command
    # the bridge republishes it under its stamp and takes one more answer to it; a second
    # one is superseded again.
    core, peer = _core(command_deadline=0.01)
    _feed(core, peer.encode_state(1e-4, 0.1, 5), 0.0, 1)                # INITIAL
    sample = _feed(core, peer.encode_state(2e-4, 0.1, 6), 0.001, 2)
    core.command(sample.stamp_ns, 0.5, 0.002)                           # answered, lost
    assert _feed(core, peer.encode_state(2e-4, 0.1, 6), 0.011, 3) is None  # on its way?
    again = _feed(core, peer.encode_state(2e-4, 0.1, 6), 0.025, 3)      # still waiting
    assert isinstance(again, ValveSample) and again.stamp_ns == sample.stamp_ns
    assert core.reanswered_samples == 1 and core.resent_samples == 1
    arbitration_id, data, tick, _ = core.command(again.stamp_ns, 0.5, 0.026)
    assert tick == 6 and peer.decode(arbitration_id, data).tick == 6
    with pytest.raises(CommandRejected) as info:
        core.command(again.stamp_ns, 0.5, 0.027)                        # once only
    assert info.value.cause == 'superseded'
    assert core.diagnostics(0.03)['valve']['re-answered samples'] == 1
    # The next tick goes on as usual.
    assert _feed(core, peer.encode_state(2e-4, 0.1, 7), 0.03, 4).tick == 7


def test_core_reboot_accepts_restarted_ticks():
    core, peer = _core()
    for k, tick in enumerate((1000, 1001)):
        _feed(core, peer.encode_state(0.0, 0.0, tick), 0.001 * k, k + 1)
    _feed(core, peer.encode_heartbeat(FirmwareState.READY, 1), 0.01, 10)
    _feed(core, peer.encode_heartbeat(FirmwareState.READY, 1), 0.02, 11)
    assert _feed(core, peer.encode_state(0.0, 0.0, 0), 0.03, 12) is None  # not newer
    _feed(core, peer.encode_heartbeat(FirmwareState.BOOT, 2), 0.04, 13)   # boot_id changed
    assert _feed(core, peer.encode_state(0.0, 0.0, 1), 0.05, 14).tick == 1


def test_core_command_gate_causes():
    core, peer = _core(command_deadline=0.01)
    _feed(core, peer.encode_state(0.0, 0.0, 1), 0.0, 1)
    sample = _feed(core, peer.encode_state(0.0, 0.0, 2), 0.0, 2)
    for stamp, current, now, cause in ((sample.stamp_ns, math.nan, 0.0, 'not_finite'),
                                       (sample.stamp_ns, math.inf, 0.0, 'not_finite'),
                                       (sample.stamp_ns, 5.0, 0.0, 'out_of_range'),
                                       # out of range however late: the value is judged first
                                       (sample.stamp_ns, -3.3, 0.5, 'out_of_range'),
                                       (999, 0.1, 0.0, 'unknown_stamp'),
                                       (sample.stamp_ns, 0.1, 0.02, 'late')):
        with pytest.raises(CommandRejected) as info:
            core.command(stamp, current, now)
        assert info.value.cause == cause, info.value
    arbitration_id, data, tick, _ = core.command(sample.stamp_ns, 0.1, 0.001)
    frame = ValveProtocol(1).decode(arbitration_id, data)
    assert (frame.tick, frame.mode) == (2, ValveMode.DISABLE)
    assert frame.current_a == pytest.approx(0.1)
    with pytest.raises(CommandRejected) as info:
        core.command(sample.stamp_ns, 0.1, 0.001)
    assert info.value.cause == 'superseded'
    assert core.cmd_rejected.total() == 7


def test_core_enable_after_watchdog_trip_arms_with_disable():
    core, peer = _core()
    _feed(core, peer.encode_state(0.0, 0.0, 1, watchdog_tripped=True), 0.0, 1)
    _feed(core, peer.encode_state(0.0, 0.0, 2, watchdog_tripped=True), 0.0, 2)
    core.request_mode(ValveMode.ENABLE)
    frame = core.mode_frame(0.001)
    assert ValveProtocol(1).decode(frame[0], frame[1]).mode is ValveMode.DISABLE
    sample = _feed(core, peer.encode_state(0.0, 0.0, 3), 0.002, 3)
    arbitration_id, data, _, _ = core.command(sample.stamp_ns, 0.2, 0.003)
    command = ValveProtocol(1).decode(arbitration_id, data)
    assert command.mode is ValveMode.ENABLE and command.current_a == pytest.approx(0.2)


def test_core_rearms_disable_while_trip_persists_after_enable():
    # A lockstep DISABLE answering a tick the firmware already idled past is stale and lost:
    # while the states still report the trip, each command carries DISABLE again.
    core, peer = _core()
    _feed(core, peer.encode_state(0.0, 0.0, 1, watchdog_tripped=True), 0.0, 1)
    modes = []
    for tick in (2, 3):
        sample = _feed(core, peer.encode_state(0.0, 0.0, tick, watchdog_tripped=True),
                       0.001 * tick, tick)
        if tick == 2:
            core.request_mode(ValveMode.ENABLE)
        frame = core.command(sample.stamp_ns, 0.2, 0.001 * tick)
        modes.append(ValveProtocol(1).decode(frame[0], frame[1]).mode)
    sample = _feed(core, peer.encode_state(0.0, 0.0, 4), 0.004, 4)    # trip cleared: READY
    frame = core.command(sample.stamp_ns, 0.2, 0.004)
    modes.append(ValveProtocol(1).decode(frame[0], frame[1]).mode)
    sample = _feed(core, peer.encode_state(0.0, 0.0, 5, watchdog_tripped=True), 0.005, 5)
    frame = core.command(sample.stamp_ns, 0.2, 0.005)                 # a new trip: no re-arm
    modes.append(ValveProtocol(1).decode(frame[0], frame[1]).mode)
    assert modes == [ValveMode.DISABLE, ValveMode.DISABLE, ValveMode.ENABLE, ValveMode.ENABLE]


def test_core_supply_setpoint_validation():
    core, _ = _core()
    frame = core.supply_frame(300_000.0)
    assert ValveProtocol(1).decode(*frame).setpoint_pa == pytest.approx(300_000.0)
    for value, cause in ((math.nan, 'not_finite'), (-1.0, 'out_of_range'),
                         (2e6, 'out_of_range')):
        with pytest.raises(CommandRejected) as info:
            core.supply_frame(value)
        assert info.value.cause == cause
    none, _ = _core(supply_node_id=None)
    with pytest.raises(CommandRejected):
        none.supply_frame(1e5)


# -- reliability test 1 at the core: hostile frames at the bus's rate --------------------


class _GenuineValve:
    """The frames a valve node 1 and regulator 15 send, at their periods, on a wire clock."""

    def __init__(self):
        self.protocol = ValveProtocol(1, supply_node_id=15)
        self.tick = 0
        self.next_sample = 0.0
        self.next_supply = 0.0
        self.next_heartbeat = 0.0
        self.state_id = self.protocol.arbitration_id('VALVE_STATE')

    def due(self, now):
        """Return the frames due at wire time ``now`` [s] (1 kHz samples, 10 ms, 100 ms)."""
        frames = []
        if now >= self.next_heartbeat:
            self.next_heartbeat += 0.1
            frames.append(self.protocol.encode_heartbeat(FirmwareState.ACTIVE, 7))
            frames.append(self.protocol.encode_heartbeat(FirmwareState.READY, 7, node_id=15))
        if now >= self.next_supply:
            self.next_supply += 0.01
            frames.append(self.protocol.encode_supply_state(300_000.0, 300_000.0))
        if now >= self.next_sample:
            self.next_sample += 0.001
            self.tick += 1
            frames.append(self.protocol.encode_state(1e-4, 0.1, self.tick % 65536))
            frames.append(self.protocol.encode_pressure(200_000.0, self.tick % 65536))
        return [can.Message(arbitration_id=i, data=d, is_extended_id=False) for i, d in frames]


def _feed_message(core, message, now):
    return core.on_frame(message.arbitration_id, message.data, now, int(now * 1e9) + 1,
                         is_extended_id=message.is_extended_id,
                         is_remote_frame=message.is_remote_frame,
                         is_error_frame=message.is_error_frame)


@pytest.mark.reliability
def test_core_hostile_frames_at_wire_rate_counted_by_cause(reliability_figure):
    """
    Reliability test 1 at BridgeCore: a bus full of hostile frames beside a genuine valve.

    30,000 hostile frames (test/hostile_frames.py, aimed at every identifier of nodes 1 and
    15) fill a simulated 1 Mbit/s classic bus between the frames of a genuine valve (1 kHz
    VALVE_STATE and VALVE_PRESSURE, 10 ms SUPPLY_STATE, 100 ms heartbeats): each frame is
    judged at the summed wire time of the frames before it, the bus's maximum rate. No
    exception escapes ``on_frame``; the stateless causes equal an independent oracle of the
    documented rules (hostile_frames.bridge_bucket); the rest (CRC right: E2E, range, tick)
    plus the valid frames add up to the CRC-right hostile frames and the genuine ones.

    A random payload passes the 8-bit CRC with probability 1/256 and the 4-bit counter
    with 1/16: such hostile frames are accepted as valid, and counted here. A forged
    VALVE_STATE accepted with a tick ahead of the valve's makes the bridge refuse the
    genuine states as ``not_newer`` until ``RESYNC_FRAMES`` of them in a row continue each
    other (then it follows the valve again, ``tick_resyncs``). After the flood the genuine
    valve goes on until 200 consecutive states are published: every genuine state refused
    before that must be explained by a forged tick ahead of it, and at most
    ``RESYNC_FRAMES - 1`` genuine states are refused per forged tick.
    """
    rng = random.Random(777)
    count = 30_000
    hostile = hostile_frames.hostile_messages(rng, count)
    core = BridgeCore(BridgeConfig(tick_rate=1000.0))
    oracle_protocol = ValveProtocol(1, supply_node_id=15)
    oracle = hostile_frames.tally(hostile_frames.bridge_bucket(m, oracle_protocol)
                                  for m in hostile)
    valve = _GenuineValve()
    now = 0.0
    genuine = 0
    published_during = 0
    accepted = {}              # hostile frames accepted as valid, by message
    forged_ticks = []          # ticks of the forged VALVE_STATE samples published

    def judge(message):
        nonlocal now
        out = _feed_message(core, message, now)
        now += hostile_frames.wire_bits(message) / hostile_frames.BITRATE
        return out

    for message in hostile:
        for frame in valve.due(now):
            genuine += 1
            published_during += isinstance(judge(frame), ValveSample)
        before = core.rx_frames.snapshot()
        out = judge(message)
        for name, value in core.rx_frames.snapshot().items():
            if value != before.get(name, 0):
                accepted[name] = accepted.get(name, 0) + 1
        if isinstance(out, ValveSample):
            forged_ticks.append(out.tick)
        if rng.random() < 0.01:
            core.poll(now)
    flood_s = now
    flood_frames = count + genuine
    states_during = valve.tick
    published_after = []       # genuine ticks published after the flood
    blinded = []               # genuine ticks refused after the flood
    while len(published_after) < 200 and now < flood_s + 40.0:
        for frame in valve.due(now):
            genuine += 1
            refused = core.rx_rejected['not_newer']
            out = judge(frame)
            if isinstance(out, ValveSample):
                published_after.append(out.tick)
            elif frame.arbitration_id != valve.state_id:
                continue
            elif core.rx_rejected['not_newer'] > refused:
                blinded.append(valve.tick % 65536)
            elif published_after:
                published_after = []      # not consecutive: start again
        now = max(now, valve.next_sample)
        core.poll(now)
    rejected = core.rx_rejected.snapshot()
    valid = core.rx_frames.total()
    accounted = sum(rejected.values()) + valid - rejected['not_newer']
    stateless = {k: v for k, v in oracle.items() if k != 'crc_ok'}
    crc_ok_causes = ('initial', 'sync', 'repeated', 'wrong_sequence', 'out_of_range',
                     'decode_error')
    crc_ok = sum(rejected[k] for k in crc_ok_causes) + valid
    causes = {k: v for k, v in rejected.items() if v}
    print('\nBridgeCore: %d hostile + %d genuine frames in %.2f s of 1 Mbit/s wire time '
          '(%.0f frames/s), then %d genuine in %.2f s; rejected by cause %s; valid %d (%s); '
          'oracle of the hostile '
          'frames %s; hostile frames accepted as valid %s, forged state ticks %s; genuine '
          'states published %d/%d during the flood; after it %d genuine states refused as '
          'not newer (ticks %s..%s), then %d consecutive published'
          % (count, flood_frames - count, flood_s, flood_frames / flood_s,
             count + genuine - flood_frames, now - flood_s, causes, valid,
             core.rx_frames.snapshot(), oracle, accepted, forged_ticks, published_during,
             states_during, len(blinded), blinded[:1], blinded[-1:], len(published_after)))
    reliability_figure(
        1, 'hostile frames at BridgeCore.on_frame (simulated 1 Mbit/s bus, genuine valve '
        'beside)',
        '%d hostile + %d genuine frames at %.0f frames/s of wire time (then %d genuine); '
        '0 exceptions; '
        'rejects by cause %s + %d valid = %d = all frames; stateless causes = oracle; '
        '%d hostile accepted as valid (CRC and counter right by chance) %s; genuine states '
        'published %d/%d during the flood; after it %d refused behind a forged tick, then '
        '%d consecutive published'
        % (count, flood_frames - count, flood_frames / flood_s, genuine - flood_frames + count,
           causes, valid - rejected['not_newer'],
           accounted, sum(accepted.values()), accepted, published_during, states_during,
           len(blinded), len(published_after)),
        '0 crashes; every frame counted once, by cause')
    assert accounted == count + genuine
    assert {k: rejected[k] for k in stateless} == stateless
    assert crc_ok == oracle.get('crc_ok', 0) + genuine
    assert rejected['internal_error'] == 0
    assert sum(accepted.values()) <= oracle.get('crc_ok', 0)
    assert len(published_after) == 200, 'genuine traffic served after the flood'
    assert published_after == list(range(published_after[0], published_after[0] + 200))
    for tick in blinded:       # every refusal is explained by a forged tick ahead of it
        assert any(tick_delta(forged, tick) >= 0 for forged in forged_ticks), tick
    assert rejected['not_newer'] <= (RESYNC_FRAMES - 1) * len(forged_ticks)


def test_a_forged_tick_ahead_mutes_the_valve_for_three_samples_only():
    """A VALID-looking state far ahead is followed; three genuine ones in a row win back."""
    core = BridgeCore(BridgeConfig())
    valve = ValveProtocol(1)
    published = []
    for tick in range(1, 6):
        published.append(core.on_frame(*valve.encode_state(1e-4, 0.0, tick), 0.001 * tick,
                                       tick))
    # A frame with the stream's next counter and a right CRC, as a random one is by chance.
    forged = core.on_frame(*valve.encode_state(9e-4, 0.0, 30_000), 0.006, 6)
    assert forged is not None and forged.tick == 30_000
    after = [core.on_frame(*valve.encode_state(1e-4, 0.0, tick), 0.001 * tick, tick)
             for tick in range(6, 12)]
    assert [a is None for a in after] == [True] * (RESYNC_FRAMES - 1) + [False] * (
        len(after) - RESYNC_FRAMES + 1)
    assert core.tick_resyncs == 1
    assert [a.tick for a in after if a is not None] == list(range(5 + RESYNC_FRAMES, 12))
