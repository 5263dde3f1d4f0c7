"""
Valve-loop mode through real rclpy in one process: can_bridge and controller, emulator.

The controller sends each trial as a program (``valve/trial_program``), the bridge moves
it over ISO-TP and publishes the valve's log (``valve/trial_log``), the controller
publishes the record on ``controller/trial`` as in the host loop. Per-tick commands and
malformed or unfit programs are refused with a reason and reach nothing.
"""

import numpy as np
from poppet_valve_ros.controllers.pid import PidGains
from poppet_valve_ros.references import paper_reference
from poppet_valve_ros.testing.rig import InProcessStack
from poppet_valve_ros.testing.rig import offline_trial
from poppet_valve_ros.testing.rig import STALL_LOST_TIMEOUT_S
from poppet_valve_ros.testing.rig import wait_for
from poppet_valve_ros.valve_loop.records import program_for
import pytest

rclpy = pytest.importorskip('rclpy')

from diagnostic_msgs.msg import DiagnosticStatus  # noqa: E402,I100 (needs rclpy)
from poppet_valve_ros.nodes import _messages  # noqa: E402
from rclpy.qos import QoSProfile  # noqa: E402
from rclpy.qos import ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402
from std_msgs.msg import MultiArrayDimension  # noqa: E402

pytestmark = pytest.mark.ros

RATE = 16_000.0
VALVE_LOOP = {'loop_mode': 'valve'}
BRIDGE = dict(VALVE_LOOP, valve_lost_timeout=STALL_LOST_TIMEOUT_S)


class Heard:
    """What the checker node hears: trial records, trial statuses."""

    def __init__(self):
        self.trials, self.statuses = [], []

    def setup(self, node):
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        node.create_subscription(Float64MultiArray, 'controller/trial', self.trials.append, 10)
        node.create_subscription(DiagnosticStatus, 'valve/trial_status', self.statuses.append,
                                 reliable)
        self.program_pub = node.create_publisher(Float64MultiArray, 'valve/trial_program',
                                                 reliable)
        self.command_pub = node.create_publisher(JointState, 'valve/current_command', 10)

    def refusals(self):
        """Return the statuses that refuse or report a failure (level above OK)."""
        return [s for s in self.statuses if s.level != DiagnosticStatus.OK]


@pytest.fixture
def stack():
    heard = Heard()
    with InProcessStack(RATE, controller_params=VALVE_LOOP, bridge_params=BRIDGE,
                        checker_setup=heard.setup) as s:
        s.heard = heard
        yield s


def test_trial_in_the_valve_through_ros_matches_the_offline_trial(stack):
    stack.enable()
    rmse = stack.trial()
    offline = offline_trial()
    assert wait_for(lambda: stack.heard.trials, 5.0)
    record = _messages.unpack_trial(stack.heard.trials[-1])
    worker = stack.bridge.worker
    print(f'\nvalve loop through ROS: RMSE {rmse:.5f} mm, offline {offline:.5f} mm; worker '
          f'{dict(worker.counts)}; firmware programs {stack.firmware.stats["programs_accepted"]}'
          f', trials {stack.firmware.stats["trials_run"]}')
    assert record.is_valid and len(record.error) == len(paper_reference(RATE))
    assert abs(rmse - offline) <= 0.05 * offline
    assert worker.counts['programs'] == 1 and worker.counts['logs'] == 1
    assert stack.firmware.stats['trials_run'] == 1
    assert stack.controller._mode_name() == 'hold'
    # Telemetry comes every telemetry_decimation ticks: the ticks between are not lost.
    assert stack.bridge.core.lost_samples == 0 and stack.bridge.core.last_state.tick % 16 == 0


def test_per_tick_commands_and_bad_programs_are_refused(stack):
    stack.enable()
    heard, firmware = stack.heard, stack.firmware
    accepted = firmware.stats['programs_accepted']
    command = JointState(effort=[0.5])
    heard.command_pub.publish(command)
    assert wait_for(lambda: stack.bridge.core.cmd_rejected.snapshot().get(
        'valve_loop_mode', 0) >= 1, 5.0)

    broken = Float64MultiArray(data=[1.0, 2.0, 3.0])
    broken.layout.dim = [MultiArrayDimension(label='program', size=2, stride=2)]
    heard.program_pub.publish(broken)
    assert wait_for(lambda: heard.refusals(), 5.0), 'no valve/trial_status'
    assert heard.refusals()[-1].level == DiagnosticStatus.ERROR
    assert 'layout' in heard.refusals()[-1].message

    reference = paper_reference(RATE)
    beyond = program_for(9, 0, reference, np.full(len(reference), 1.9), 0.0, PidGains(), 1.0)
    heard.program_pub.publish(_messages.pack_program(beyond))
    assert wait_for(lambda: len(heard.refusals()) >= 2, 10.0), [
        s.message for s in heard.statuses]
    print('\n' + '\n'.join(s.message for s in heard.statuses))
    assert 'OUT_OF_RANGE' in heard.refusals()[-1].message
    assert firmware.stats['programs_accepted'] == accepted      # nothing was loaded
    assert firmware.stats['trials_run'] == 0


def test_a_refused_telemetry_pressure_leaves_the_valves_trial_alone(stack):
    """The valve measures its own dP_init: a bad telemetry pressure is counted, no more."""
    import math
    from sensor_msgs.msg import FluidPressure
    stack.enable()
    publisher = stack.checker.create_publisher(FluidPressure, 'valve/upstream_pressure', 10)
    assert wait_for(lambda: publisher.get_subscription_count() >= 1, 5.0)
    publisher.publish(FluidPressure(fluid_pressure=math.nan))
    assert wait_for(lambda: stack.controller.bad_pressure == 1, 5.0)
    rmse = stack.trial()
    record = _messages.unpack_trial(stack.heard.trials[-1])
    assert record.is_valid and abs(rmse - offline_trial()) <= 0.05 * offline_trial()
    assert stack.controller._pressure_fault is None


def test_the_ticks_between_trials_do_not_depend_on_the_wall_clock(stack):
    """
    A lockstep valve parks at each trial's end; the next HOLD runs its settle and hold_time.

    Between two trials it runs exactly the settle, the hold and the trial, whether the
    host asked for the next one at once or a second later; the trial takes the dP_init
    the valve reported when it held.
    """
    import time
    firmware = stack.firmware
    stack.enable()
    ticks, held = [], []
    for pause in (0.0, 0.0, 1.0, 0.0):
        time.sleep(pause)
        stack.trial()
        assert wait_for(lambda: not firmware.valve_loop.busy, 10.0)
        parked = firmware.tick
        time.sleep(0.3)
        assert firmware.tick == parked, 'the valve ran on after its trial'
        ticks.append(parked)
        held.append([s for s in stack.heard.statuses if s.message == 'held'])
    gaps = np.diff(ticks)
    n = len(paper_reference(RATE))
    hold, settle = round(0.1 * RATE), round(0.05 * RATE)    # the controller's defaults
    print(f'\nticks between trials: {gaps.tolist()} (hold {hold} + 1 + trial {n} + settle '
          f'{settle} = {hold + 1 + n + settle})')
    assert gaps.tolist() == [hold + 1 + n + settle] * 3
    statuses = held[-1]
    assert len(statuses) == 3          # the first trial: no program yet, so no HOLD met
    record = _messages.unpack_trial(stack.heard.trials[-1])
    reported = float({kv.key: kv.value for kv in statuses[-1].values}['dp_init_pa'])
    assert abs(record.dp_init_pa - reported) <= 100.0, (record.dp_init_pa, reported)


def test_a_held_status_without_a_pressure_is_refused(stack):
    """A ``held`` whose dp_init_pa is no pressure sends nothing; the next trial runs."""
    from diagnostic_msgs.msg import KeyValue
    stack.enable()
    stack.trial()                        # the valve has a program, so its HOLDs are met
    worker = stack.bridge.worker
    programs = worker.counts['programs']
    publisher = stack.checker.create_publisher(
        DiagnosticStatus, 'valve/trial_status',
        QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    assert wait_for(lambda: publisher.get_subscription_count() >= 2, 5.0)
    stack.controller._trial_requested = True    # as if a trial waited for its HOLD
    for bad in ('nan', '-5.0', 'many'):
        publisher.publish(DiagnosticStatus(level=DiagnosticStatus.OK, message='held', values=[
            KeyValue(key='program_id', value='None'), KeyValue(key='dp_init_pa', value=bad)]))
    # Then a good one: delivered after the bad ones (one publisher, one topic, in order).
    n = len(stack.rmse_mm)
    publisher.publish(DiagnosticStatus(level=DiagnosticStatus.OK, message='held', values=[
        KeyValue(key='program_id', value='None'), KeyValue(key='dp_init_pa', value='1.0e5')]))
    assert wait_for(lambda: len(stack.rmse_mm) > n, 90.0), 'the good one sent no trial'
    assert worker.counts['programs'] == programs + 1    # the bad ones sent nothing
