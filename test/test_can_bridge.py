"""
can_bridge node in one process over python-can ``virtual``: a codec-built peer plays the valve.

The bridge and the test's nodes share one SingleThreadedExecutor: rclpy 7.1.6's
EventsExecutor deadlocks when another thread of the same process publishes to a
subscription it serves (Fast DDS delivers intra-process data in the publisher's thread,
which holds the GIL), so the EventsExecutor is exercised across processes only.
"""

import math
import random
import threading
import time
import uuid

import can
from poppet_valve_ros.can_codec import FirmwareState
from poppet_valve_ros.can_codec import ValveMode
from poppet_valve_ros.can_codec import ValveProtocol
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.nodes.can_bridge import CanBridge
from poppet_valve_ros.testing.rig import wait_for  # noqa: F401 (also imported from here)
import pytest
import rclpy
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.exceptions import InvalidParameterValueException
from rclpy.exceptions import ParameterNotDeclaredException
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter

from diagnostic_msgs.msg import DiagnosticArray  # noqa: I100 (ROS messages last)
from geometry_msgs.msg import Vector3Stamped
from sensor_msgs.msg import FluidPressure
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool
from std_srvs.srv import Trigger

import hostile_frames  # noqa: I100 (test helper)

pytestmark = pytest.mark.ros


class Harness:
    """A bridge, a checker node, an executor thread and a peer bus playing the valve."""

    def __init__(self, context, echo=False, **params):
        self.channel = 'bridge_%s' % uuid.uuid4().hex[:8]
        overrides = [Parameter('can_channel', value=self.channel),
                     Parameter('diagnostics_period', value=0.1)]
        overrides += [Parameter(k, value=v) for k, v in params.items()]
        self.peer = can.Bus(interface='virtual', channel=self.channel)
        self.valve = ValveProtocol(1)
        self.bridge = CanBridge(context=context, parameter_overrides=overrides)
        self.node = rclpy.create_node('checker_%s' % uuid.uuid4().hex[:8], context=context)
        self.states, self.pressures, self.supplies, self.diags = [], [], [], []
        self.flows = []
        self.echo_current = 0.25 if echo else None
        self.node.create_subscription(JointState, 'valve/state', self._on_state, 100)
        self.node.create_subscription(FluidPressure, 'valve/upstream_pressure',
                                      self.pressures.append, 100)
        self.node.create_subscription(FluidPressure, 'supply/pressure',
                                      self.supplies.append, 100)
        self.node.create_subscription(Vector3Stamped, 'valve/mass_flow', self.flows.append,
                                      100)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self.diags.append, 10)
        self.commands = self.node.create_publisher(JointState, 'valve/current_command', 10)
        self.setpoints = self.node.create_publisher(FluidPressure, 'supply/setpoint', 10)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.bridge)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()
        wait_for(lambda: self.commands.get_subscription_count() > 0
                 and self.bridge.count_subscribers('valve/state') > 0)

    def _on_state(self, msg):
        self.states.append(msg)
        if self.echo_current is not None:
            out = JointState(effort=[self.echo_current])
            out.header.stamp = msg.header.stamp
            self.commands.publish(out)

    def send(self, encoded):
        self.peer.send(can.Message(arbitration_id=encoded[0], data=encoded[1],
                                   is_extended_id=False))

    def send_paced(self, encoded, received, timeout=2.0):
        """Send one frame and wait until ``received()`` grew (the bridge handled it)."""
        before = len(received())
        self.send(encoded)
        return wait_for(lambda: len(received()) > before, timeout)

    def received(self, timeout=0.3, duration=2.0):
        """Decode the frames the bridge sent, until ``timeout`` [s] of silence or ``duration``."""
        frames = []
        deadline = time.monotonic() + duration
        while time.monotonic() < deadline:
            msg = self.peer.recv(timeout)
            if msg is None:
                break
            frames.append(self.valve.decode(msg.arbitration_id, msg.data))
        return frames

    def close(self):
        self.executor.shutdown(timeout_sec=1.0)
        self.thread.join(timeout=2.0)
        self.bridge.destroy_node()
        self.node.destroy_node()
        self.peer.shutdown()


@pytest.fixture
def harness(context):
    made = []

    def make(**kwargs):
        made.append(Harness(context, **kwargs))
        return made[-1]
    yield make
    for item in made:
        item.close()


def test_state_pressure_supply_flow_published_with_units_and_stamps(harness):
    h = harness()
    h.send(h.valve.encode_heartbeat(FirmwareState.READY, 1))
    before = time.time()
    for tick in range(6):
        # One sample at a time: a burst would be published newest-first (test below).
        for frame, published in ((h.valve.encode_pressure(200_000.0 + tick, tick),
                                  lambda: h.pressures),
                                 (h.valve.encode_state(1e-4 + tick * 1e-6, 0.5, tick),
                                  lambda: h.states),
                                 (h.valve.encode_supply_state(300_000.0, 310_000.0),
                                  lambda: h.supplies),
                                 (h.valve.encode_flow(2.0e-3 + tick * 1e-5, 16 * tick),
                                  lambda: h.flows)):
            if tick == 0:
                h.send(frame)           # E2E INITIAL: judged, not published
            else:
                assert h.send_paced(frame, published), 'sample %d not published' % tick
    after = time.time()
    assert wait_for(lambda: len(h.states) == 5 and len(h.pressures) == 5
                    and len(h.supplies) == 5 and len(h.flows) == 5)
    first, last = h.states[0], h.states[-1]
    assert last.name == ['poppet']
    assert last.position[0] == pytest.approx(1e-4 + 5e-6, abs=1e-7)    # m
    assert last.effort[0] == pytest.approx(0.5)                        # A
    assert math.isnan(first.velocity[0])                               # no predecessor
    assert last.velocity[0] == pytest.approx(1e-6 * 16_000, rel=0.1)   # m/s at 16 kHz
    stamps = [m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in h.states]
    assert stamps == sorted(stamps) and before - 1e-3 <= stamps[0] <= after + 1e-3
    assert h.pressures[-1].fluid_pressure == pytest.approx(200_005.0, abs=0.1)  # Pa abs.
    assert h.pressures[-1].variance == 0.0
    assert h.supplies[-1].fluid_pressure == pytest.approx(300_000.0, abs=0.1)
    assert h.flows[-1].vector.x == pytest.approx(2.05e-3, abs=1e-8)           # kg/s
    flow_stamps = [m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in h.flows]
    assert flow_stamps == sorted(flow_stamps) and flow_stamps[0] >= before - 1e-3
    assert h.bridge.core.rx_rejected['initial'] == 5  # first of each stream not used


def test_command_answered_by_stamp_carries_the_tick(harness):
    h = harness(echo=True)
    for tick in range(100, 111):
        h.send(h.valve.encode_state(1e-4, 0.0, tick))
        wait_for(lambda: h.bridge.core.tx_frames['VALVE_COMMAND'] >= tick - 100, 2.0)
    frames = h.received()
    assert [f.tick for f in frames] == list(range(101, 111))
    assert all(f.current_a == pytest.approx(0.25) and f.mode is ValveMode.DISABLE
               for f in frames)
    client = h.node.create_client(SetBool, 'valve/enable')
    assert client.wait_for_service(timeout_sec=2.0)
    future = client.call_async(SetBool.Request(data=True))
    assert wait_for(future.done) and future.result().success
    h.send(h.valve.encode_state(1e-4, 0.0, 111))
    frames = h.received()
    assert [(f.tick, f.mode) for f in frames] == [(111, ValveMode.ENABLE)]
    assert h.bridge.core.latency.summary()['count'] == 11


def test_reset_fault_sends_one_frame_for_the_newest_tick(harness):
    h = harness()
    for tick in (7, 8):
        h.send(h.valve.encode_state(1e-4, 0.0, tick, fault=True))
    assert wait_for(lambda: len(h.states) == 1)
    client = h.node.create_client(Trigger, 'valve/reset_fault')
    assert client.wait_for_service(timeout_sec=2.0)
    future = client.call_async(Trigger.Request())
    assert wait_for(future.done) and future.result().success, future.result()
    frames = h.received()
    assert [(f.tick, f.mode, f.current_a) for f in frames] == [(8, ValveMode.RESET_FAULT, 0.0)]


def test_backlog_publishes_the_newest_sample_and_counts_the_skipped(harness):
    # A reader that fell behind (here: frames queued before it looks) judges every frame
    # but publishes only the newest sample; the skipped ones count as lost for a trial.
    h = harness()
    h.send(h.valve.encode_state(1e-4, 0.0, 1))          # E2E INITIAL
    assert wait_for(lambda: h.bridge.core.rx_rejected['initial'] == 1)
    assert h.send_paced(h.valve.encode_state(1e-4 + 2e-6, 0.0, 2), lambda: h.states)
    core = h.bridge.core
    with core.stamps._lock:     # hold the reader in BridgeCore while the backlog queues
        for tick in range(3, 13):
            h.send(h.valve.encode_state(1e-4 + tick * 1e-6, 0.0, tick))
        time.sleep(0.1)
    assert wait_for(lambda: core.last_state is not None and core.last_state.tick == 12)
    time.sleep(0.1)
    ticks = [round((m.position[0] - 1e-4) / 1e-6) for m in h.states]
    print('published ticks', ticks, 'skipped', core.skipped_samples)
    assert ticks[0] == 2 and ticks[-1] == 12 and len(ticks) < 11
    assert core.skipped_samples == 11 - len(ticks)
    assert core.lost_samples == 0
    assert core.status(time.monotonic()).lost_samples == core.skipped_samples


def test_bad_commands_never_reach_the_bus_and_are_counted(harness):
    h = harness()
    for tick in (1, 2):
        h.send(h.valve.encode_state(1e-4, 0.0, tick))
    assert wait_for(lambda: len(h.states) == 1)
    stamp = h.states[0].header.stamp

    def command(current, stamp=stamp, effort=True):
        msg = JointState(effort=[current] if effort else [])
        msg.header.stamp = stamp
        h.commands.publish(msg)

    for value in (math.nan, math.inf, -math.inf, 5.0, -3.3):
        command(value)
    command(0.1, effort=False)
    unknown = JointState().header.stamp
    unknown.sec = 12
    command(0.1, stamp=unknown)
    rejected = h.bridge.core.cmd_rejected
    assert wait_for(lambda: rejected.total() == 7)
    assert h.received() == []
    h.bridge.set_parameters([Parameter('command_deadline', value=5.0)])
    command(0.1)                    # the one good command
    command(0.2)                    # same stamp again: the tick is already answered
    assert wait_for(lambda: rejected['superseded'] == 1)
    assert [f.current_a for f in h.received()] == [pytest.approx(0.1)]
    h.bridge.set_parameters([Parameter('command_deadline', value=0.001)])
    for tick in (3, 4):             # after > state_timeout: the first is E2E INITIAL again
        h.send(h.valve.encode_state(1e-4, 0.0, tick))
    assert wait_for(lambda: len(h.states) == 2)
    time.sleep(0.01)
    command(0.1, stamp=h.states[1].header.stamp)
    assert wait_for(lambda: rejected['late'] == 1), rejected.snapshot()
    assert h.received() == []
    counts = rejected.snapshot()
    print('rejected commands by cause:', counts)
    assert counts['not_finite'] == 3 and counts['out_of_range'] == 2
    assert counts['bad_message'] == 1 and counts['unknown_stamp'] == 1


@pytest.mark.reliability
def test_hostile_frames_flood_counted_and_node_stays_up(harness, reliability_figure):
    """
    Reliability test 1 at the CanBridge node: a wire-rate hostile flood, then genuine data.

    20,000 hostile frames (test/hostile_frames.py; error frames without the bus-off bit,
    which would make the node reopen its bus) paced to a 1 Mbit/s classic bus reach the
    node's reader thread over python-can ``virtual``. Every one is counted once: by cause,
    or as valid (a random payload passes the CRC and the counter by chance); the stateless
    causes equal an independent oracle (hostile_frames.bridge_bucket) and reach
    ``/diagnostics``. The reader thread is alive, the bus open, no internal error, and
    genuine states are published afterwards. Their ticks start after the last state the
    node published during the flood (a forged one: only the attacker talked), as the
    bridge publishes only newer ticks (BridgeCore test 1 measures that).
    """
    h = harness()
    rng = random.Random(4)
    count = 20_000
    hostile = hostile_frames.hostile_messages(rng, count, bus_off=False)
    oracle = hostile_frames.tally(hostile_frames.bridge_bucket(m, h.valve) for m in hostile)
    wire_s, elapsed_s = hostile_frames.send_paced(h.peer, hostile)
    core = h.bridge.core
    rejected = core.rx_rejected

    def accounted():
        return rejected.total() + core.rx_frames.total() - rejected['not_newer']

    assert wait_for(lambda: accounted() >= count, 30.0), accounted()
    time.sleep(0.2)
    total = accounted()
    counts = rejected.snapshot()
    accepted = core.rx_frames.snapshot()
    forged = list(h.states)
    reader_alive = h.bridge._reader.is_alive()
    reconnects = h.bridge.supervisor.reconnects
    start = core.last_state.tick + 1 if forged else 1000
    for tick in range(start, start + 20):   # paced: a burst is published newest only
        h.send_paced(h.valve.encode_state(2e-4, 0.0, tick % 65536), lambda: h.states, 0.1)
    # The first is E2E INITIAL, unless the last forged frame left the counter just behind.
    assert wait_for(lambda: len(h.states) >= len(forged) + 19, 5.0)
    time.sleep(0.1)
    genuine = [round(m.position[0], 7) for m in h.states[len(forged):]]
    causes = {k: v for k, v in counts.items() if v}
    stateless = {k: v for k, v in oracle.items() if k != 'crc_ok'}
    print('\nCanBridge node: %d hostile frames, %.2f s of wire time at 1 Mbit/s (%.0f '
          'frames/s), sent in %.2f s; rejected by cause %s; valid %s (%d states published '
          'during the flood); oracle %s; genuine states published after: %d of 20'
          % (count, wire_s, count / wire_s, elapsed_s, causes, accepted, len(forged),
             oracle, len(genuine)))
    reliability_figure(
        1, 'hostile frames at the CanBridge node (reader thread, virtual bus)',
        '%d frames paced to 1 Mbit/s (%.0f frames/s, wire %.2f s); 0 crashes (reader '
        'alive, bus open, %d reopens, 0 internal errors, %d/20 genuine states published '
        'after, the first E2E INITIAL); rejects by cause %s + %d valid = %d; stateless '
        'causes = oracle'
        % (count, count / wire_s, wire_s, reconnects, len(genuine), causes,
           sum(accepted.values()) - counts['not_newer'], total),
        '0 crashes; every frame counted once, by cause')
    assert total == count
    assert {k: counts[k] for k in stateless} == stateless
    assert counts['internal_error'] == 0 and reader_alive
    assert h.bridge.supervisor.state == 'open' and reconnects == 0
    assert len(genuine) in (19, 20) and set(genuine) == {2e-4}
    assert wait_for(lambda: h.diags and any(
        kv.key == 'rejected/bad_crc' and int(kv.value) == counts['bad_crc']
        for s in h.diags[-1].status for kv in s.values), 3.0)


def test_heartbeat_loss_after_timeout_not_before_first(harness):
    h = harness(valve_lost_timeout=0.2)
    time.sleep(0.4)
    assert h.bridge.core.valve.status == 'unknown'     # nothing lost before any heartbeat
    for _ in range(3):
        time.sleep(0.05)
        h.send(h.valve.encode_heartbeat(FirmwareState.READY, 1))
        stopped = time.monotonic()
    assert h.bridge.core.valve.status in ('alive', 'unknown')
    assert wait_for(lambda: h.bridge.core.valve.status == 'lost', 2.0)
    elapsed = time.monotonic() - stopped
    print('valve declared lost %.3f s after the last heartbeat (limit 0.2 s)' % elapsed)
    assert 0.2 <= elapsed + 0.005 and elapsed < 0.35
    assert wait_for(lambda: any(s.message == 'valve lost' for s in h.diags[-1].status), 1.0)


def test_bus_vanishes_reconnects_with_backoff(harness):
    h = harness(reconnect_backoff_initial=0.05)
    supervisor = h.bridge.supervisor
    supervisor.bus.shutdown()                  # the bridge's bus vanishes under the reader
    assert wait_for(lambda: supervisor.reconnects == 1 and supervisor.state == 'open', 3.0)
    assert h.bridge.core.bus_errors['recv'] >= 1
    for tick in (1, 2):
        h.send(h.valve.encode_state(1e-4, 0.0, tick))
    assert wait_for(lambda: len(h.states) == 1), 'no sample after the reconnect'
    assert wait_for(lambda: any(kv.key == 'bus/reconnects' and kv.value == '1'
                                for s in h.diags[-1].status for kv in s.values), 2.0)


def test_supply_setpoint_sent_and_bad_rejected(harness):
    h = harness()
    h.setpoints.publish(FluidPressure(fluid_pressure=300_000.0))
    h.setpoints.publish(FluidPressure(fluid_pressure=math.nan))
    h.setpoints.publish(FluidPressure(fluid_pressure=-5.0))
    frames = h.received(timeout=0.3, duration=0.5)
    assert frames and all(f.setpoint_pa == pytest.approx(300_000.0) for f in frames)
    rejected = h.bridge.core.setpoint_rejected.snapshot()
    assert rejected['not_finite'] == 1 and rejected['out_of_range'] == 1


@pytest.mark.parametrize('name, value, reason', [
    ('node_id', 0, 'out of range'), ('node_id', 16, 'out of range'),
    ('supply_node_id', 1, 'equals node_id'), ('can_interface', 'nope', 'not a python-can'),
    ('can_channel', '', 'must not be empty'), ('bitrate', -1, 'out of range'),
    ('receive_timeout', 0.0, 'out of range'), ('valve_lost_timeout', math.nan, 'out of range'),
    ('state_timeout', -1.0, 'out of range'), ('command_deadline', 100.0, 'out of range'),
    ('reconnect_backoff_initial', 9.0, 'exceeds reconnect_backoff_max'),
    ('reconnect_backoff_max', 0.0, 'out of range'), ('diagnostics_period', 0.0, 'out of range'),
    ('fd', 'yes', 'type'),
])
def test_bad_parameter_rejected_at_start_with_reason(context, name, value, reason):
    overrides = [Parameter(name, value=value)]
    if name == 'reconnect_backoff_initial':
        overrides.append(Parameter('reconnect_backoff_max', value=1.0))
    with pytest.raises((InvalidParameterValueException, InvalidParameterTypeException,
                        ValveConfigError)) as info:
        CanBridge(context=context, parameter_overrides=overrides)
    print('%s=%r rejected: %s' % (name, value, info.value))
    assert reason in str(info.value).lower(), str(info.value)


def test_bad_parameter_rejected_at_runtime_with_reason(harness):
    h = harness()
    results = h.bridge.set_parameters([
        Parameter('command_deadline', value=-1.0), Parameter('node_id', value=3),
        Parameter('reconnect_backoff_initial', value=50.0),
        Parameter('valve_lost_timeout', value=math.inf), Parameter('command_deadline', value=0.1)])
    reasons = [r.reason for r in results]
    print('runtime rejections:', reasons)
    assert [r.successful for r in results] == [False, False, False, False, True]
    assert 'read-only' in reasons[1] and 'exceeds' in reasons[2] and 'range' in reasons[3]
    assert h.bridge.core.command_deadline == 0.1
    with pytest.raises(ParameterNotDeclaredException):
        h.bridge.set_parameters([Parameter('undeclared_thing', value=1)])
