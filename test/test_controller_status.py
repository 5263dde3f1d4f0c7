"""
The controller's reaction to ``valve/status``: safe-state latch, trial faults, held records.

Real rclpy in one process: an in-test bridge node publishes ``valve/state`` samples (the
poppet at the reference start, so every trial starts at once) and ``valve/status``
messages packed by the bridge's own :func:`~poppet_valve_ros.nodes._messages.pack_valve_status`.
The controller runs a short step reference at 1 kHz.
"""

import dataclasses
import time

from poppet_valve_ros.bridge import ValveStatus
from poppet_valve_ros.controllers.supervision import STATUS_FIELDS
from poppet_valve_ros.controllers.supervision import StatusSnapshot
from poppet_valve_ros.testing.rig import call_service
from poppet_valve_ros.testing.rig import spin_until
import pytest

rclpy = pytest.importorskip('rclpy')

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402,I100 (needs rclpy)
from diagnostic_msgs.msg import DiagnosticStatus  # noqa: E402
from poppet_valve_ros.nodes import _messages  # noqa: E402
from poppet_valve_ros.nodes.controller import Controller  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import DurabilityPolicy  # noqa: E402
from rclpy.qos import QoSProfile  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402
from std_srvs.srv import SetBool  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

pytestmark = pytest.mark.ros

START_M = 4e-5
OK = ValveStatus('ok', 'valve alive, bus active', 'alive', 'ACTIVE', 'NO_ERROR', 7, 0,
                 'active', 0, 0, 0, 0)


@pytest.fixture
def rig():
    context = rclpy.Context()
    rclpy.init(context=context)
    rig = Rig(context)
    yield rig
    rig.close()
    rclpy.try_shutdown(context=context)


class Rig:
    """Controller + an in-test bridge (samples, status, services) on one executor."""

    def __init__(self, context, status_timeout=0.3):
        self.controller = Controller(context=context, parameter_overrides=[
            Parameter('sample_rate_hz', value=1_000.0),
            Parameter('reference.type', value='step'),
            Parameter('reference.start', value=START_M), Parameter('reference.end', value=5e-5),
            Parameter('reference.duration', value=0.05), Parameter('reference.delay', value=0.01),
            Parameter('reference.rise_time', value=0.01), Parameter('hold_time', value=0.01),
            Parameter('pressure_window', value=0.005), Parameter('settle_time', value=0.005),
            Parameter('hold_tolerance', value=1e-3), Parameter('dither_amplitude', value=0.0),
            Parameter('status_timeout', value=status_timeout)])
        self.node = rclpy.create_node('fake_bridge', context=context)
        self.state_pub = self.node.create_publisher(JointState, 'valve/state', 10)
        self.status_pub = self.node.create_publisher(
            DiagnosticArray, 'valve/status',
            QoSProfile(depth=5, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.commands, self.records, self.valve_enable = [], [], []
        self.node.create_subscription(JointState, 'valve/current_command',
                                      lambda m: self.commands.append(m.effort[0]), 100)
        self.node.create_subscription(Float64MultiArray, 'controller/trial',
                                      lambda m: self.records.append(
                                          _messages.unpack_trial(m)), 10)
        self.node.create_service(SetBool, 'valve/enable', self._valve_enable)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.controller)
        self.executor.add_node(self.node)
        self.status = OK

    def _valve_enable(self, request, response):
        self.valve_enable.append(request.data)
        response.success = True
        return response

    def spin(self, seconds=0.05):
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.005)

    def spin_until(self, predicate, timeout=5.0):
        assert spin_until(self.executor, predicate, timeout, 0.005), 'condition not met'

    def publish_status(self, **changes):
        self.status = dataclasses.replace(self.status, **changes)
        self.status_pub.publish(_messages.pack_valve_status(
            self.status, time.time_ns(), 'test'))

    def sample(self, n=1):
        """Publish ``n`` samples at the start position, each answered before the next."""
        for _ in range(n):
            count = len(self.commands)
            msg = JointState(name=['poppet'], position=[START_M])
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(time.time_ns(), 10**9)
            self.state_pub.publish(msg)
            self.spin_until(lambda: len(self.commands) > count)

    def call(self, srv, name, request):
        return call_service(self.node, srv, name, request, 5.0, self.executor)

    def enable(self):
        assert self.call(SetBool, 'controller/enable', SetBool.Request(data=True)).success

    def close(self):
        self.executor.shutdown(timeout_sec=1.0)
        self.controller.destroy_node()
        self.node.destroy_node()


def _latch(rig, samples, **change):
    """Enable with an ok status, answer ``samples`` samples, then wait for the latch."""
    rig.publish_status()
    rig.enable()
    rig.sample(samples)
    rig.publish_status(**change)
    rig.spin_until(lambda: rig.controller.safe_reason is not None)


def _run_trial(rig, during=None):
    """Request a trial, step it to the end; ``during()`` runs in its middle."""
    assert rig.call(Trigger, 'controller/start_trial', Trigger.Request()).success
    rig.spin_until(lambda: (rig.sample(), rig.controller.loop.trial_sample >= 0)[1])
    rig.sample(20)
    if during is not None:
        during()
    rig.spin_until(lambda: (rig.sample(), rig.controller.loop.trial_sample < 0)[1])


def test_counts_that_grow_during_a_trial_mark_it_invalid(rig):
    rig.publish_status()
    rig.enable()
    rig.sample(5)
    _run_trial(rig, lambda: (rig.publish_status(lost_samples=2, late_commands=1),
                             rig.spin(0.05)))
    rig.publish_status()              # newer than the trial's end: the record is released
    rig.spin_until(lambda: rig.records)
    faults = rig.records[0].faults
    assert '2 state samples lost on the bus' in faults
    assert '1 commands too late to send' in faults
    assert rig.controller.safe_reason is None


def test_a_clean_trial_is_released_by_a_newer_status(rig):
    rig.publish_status()
    rig.enable()
    rig.sample(5)
    _run_trial(rig)
    rig.spin(0.05)
    assert not rig.records            # held: no status newer than its end yet
    rig.publish_status()
    rig.spin_until(lambda: rig.records)
    assert rig.records[0].is_valid, rig.records[0].faults


def test_without_a_newer_status_the_record_goes_out_invalid_after_the_timeout(rig):
    rig.publish_status()
    rig.enable()
    rig.sample(5)
    _run_trial(rig)
    started = time.monotonic()
    rig.spin_until(lambda: rig.records, timeout=5.0)
    waited = time.monotonic() - started
    assert any('no valve/status newer than the trial' in f for f in rig.records[0].faults)
    assert waited >= 0.2


@pytest.mark.parametrize('change, words', [
    (dict(firmware_state='FAULT', fault_code='OVER_CURRENT', level='error'), 'FAULT'),
    (dict(firmware_state='SAFE', level='error'), 'SAFE'),
    (dict(liveness='lost', level='error', message='valve lost: no heartbeat for 0.36 s'),
     'lost'),
    (dict(reboots=1, boot_id=8), 'rebooted'),
])
def test_valve_trouble_while_enabled_latches_safe_until_reset(rig, change, words):
    _latch(rig, 5, **change)
    assert words in rig.controller.safe_reason
    rig.sample(3)
    assert rig.commands[-3:] == [0.0, 0.0, 0.0]
    assert rig.valve_enable and rig.valve_enable[-1] is False
    refused = rig.call(SetBool, 'controller/enable', SetBool.Request(data=True))
    assert not refused.success and 'reset_fault' in refused.message
    rig.publish_status(**dataclasses.asdict(OK))
    rig.spin(0.05)
    assert rig.call(Trigger, 'controller/reset_fault', Trigger.Request()).success
    assert rig.controller.safe_reason is None
    rig.enable()


def test_reset_is_refused_while_the_valve_is_lost(rig):
    _latch(rig, 2, liveness='lost', level='error', message='valve lost')
    answer = rig.call(Trigger, 'controller/reset_fault', Trigger.Request())
    assert not answer.success and 'lost' in answer.message
    assert rig.controller.safe_reason is not None


def test_trouble_while_disabled_does_not_latch(rig):
    rig.publish_status(firmware_state='READY')
    rig.spin(0.05)
    rig.publish_status(firmware_state='SAFE', level='error')
    rig.spin(0.05)
    assert rig.controller.safe_reason is None
    rig.enable()


def test_a_malformed_status_is_counted_and_ignored(rig):
    msg = DiagnosticArray(status=[DiagnosticStatus(name='valve', level=DiagnosticStatus.OK)])
    rig.status_pub.publish(msg)
    rig.status_pub.publish(DiagnosticArray())
    rig.spin_until(lambda: rig.controller.bad_status == 2)
    rig.enable()
    rig.sample(2)


def test_refusals_while_latched_name_the_latch_and_the_way_out(rig):
    _latch(rig, 5, firmware_state='SAFE', fault_code='WATCHDOG', level='error')
    for srv, name, request in ((Trigger, 'controller/start_trial', Trigger.Request()),
                               (SetBool, 'controller/enable', SetBool.Request(data=True))):
        answer = rig.call(srv, name, request)
        assert not answer.success, name
        assert 'latched safe' in answer.message and 'SAFE' in answer.message, answer.message
        assert 'controller/reset_fault' in answer.message, answer.message
    rig.publish_status(**dataclasses.asdict(OK))
    rig.spin(0.05)
    assert rig.call(Trigger, 'controller/reset_fault', Trigger.Request()).success
    refused = rig.call(Trigger, 'controller/start_trial', Trigger.Request())
    assert not refused.success and 'controller/enable' in refused.message
    rig.enable()
    assert rig.call(Trigger, 'controller/start_trial', Trigger.Request()).success


def test_status_snapshot_fields_are_the_bridge_status_fields():
    """The controller's status snapshot is the bridge's ValveStatus plus its stamp."""
    names = [f.name for f in dataclasses.fields(StatusSnapshot)]
    assert names[0] == 'stamp_ns'
    assert [(f.name, f.type) for f in dataclasses.fields(ValveStatus)] == list(STATUS_FIELDS)
    assert names[1:] == [name for name, _ in STATUS_FIELDS]
