"""ROS-free logic of the can_bridge node (poppet_valve_ros.bridge), with plain pytest."""

import math

import can
from poppet_valve_ros.bridge import BridgeConfig
from poppet_valve_ros.bridge import BridgeCore
from poppet_valve_ros.bridge import BusGone
from poppet_valve_ros.bridge import BusSupervisor
from poppet_valve_ros.bridge import CommandRejected
from poppet_valve_ros.bridge import frame_stamp_ns
from poppet_valve_ros.bridge import LatencyStats
from poppet_valve_ros.bridge import StampTickMap
from poppet_valve_ros.bridge import ValveSample
from poppet_valve_ros.bridge import VelocityFilter
from poppet_valve_ros.bridge.liveness import NodeLiveness
from poppet_valve_ros.can_codec import FirmwareState
from poppet_valve_ros.can_codec import ValveMode
from poppet_valve_ros.can_codec import ValveProtocol
import pytest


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
    assert _feed(core, peer.encode_state(2e-4, 0.1, 6), 0.002, 3) is None  # same tick
    assert _feed(core, peer.encode_state(2e-4, 0.1, 4), 0.003, 4) is None  # older tick
    assert core.rx_rejected['not_newer'] == 2 and core.rx_rejected['initial'] == 1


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
