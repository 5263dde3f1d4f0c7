"""
Valve-loop mode through real rclpy in one process: can_bridge and controller, emulator.

The controller sends each trial as a program (``valve/trial_program``), the bridge moves
it over ISO-TP and publishes the valve's log (``valve/trial_log``), the controller
publishes the record on ``controller/trial`` as in the host loop. Per-tick commands and
malformed or unfit programs are refused with a reason and reach nothing.
"""

import dataclasses

import numpy as np
from poppet_valve_ros.controllers.pid import PidGains
from poppet_valve_ros.references import paper_reference
from poppet_valve_ros.testing.rig import AMBIENT_PA
from poppet_valve_ros.testing.rig import InProcessStack
from poppet_valve_ros.testing.rig import offline_trial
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


class Heard:
    """What the checker node hears: trial records, trial statuses."""

    def __init__(self):
        self.trials, self.statuses, self.not_run = [], [], []

    def setup(self, node):
        from std_msgs.msg import String
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        node.create_subscription(Float64MultiArray, 'controller/trial', self.trials.append, 10)
        node.create_subscription(String, 'controller/trial_not_run', self.not_run.append,
                                 reliable)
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
    with InProcessStack(RATE, controller_params=VALVE_LOOP, bridge_params=VALVE_LOOP,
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


def test_the_flow_readings_come_in_the_log_only_when_asked_for(stack):
    """``log_mass_flow`` false: the program does not ask, the log and record carry none."""
    from rclpy.parameter import Parameter
    stack.enable()
    assert stack.controller.set_parameters(
        [Parameter('log_mass_flow', value=False)])[0].successful
    stack.trial()
    assert stack.controller.set_parameters(
        [Parameter('log_mass_flow', value=True)])[0].successful
    stack.trial()
    assert wait_for(lambda: len(stack.heard.trials) >= 2, 5.0)
    without, asked = (_messages.unpack_trial(m) for m in stack.heard.trials[-2:])
    assert without.is_valid and asked.is_valid
    n = len(asked.reference)
    print(f'\nflow readings in the record: {np.sum(np.isfinite(without.mass_flow))} not '
          f'asked for, {np.sum(np.isfinite(asked.mass_flow))} asked for ({n} samples)')
    assert not np.any(np.isfinite(without.mass_flow))
    assert np.all(np.isfinite(asked.mass_flow))            # every tick's, the valve's own


def test_a_feedforward_beyond_the_current_limit_goes_clipped_to_it(stack):
    """The valve refuses a program whose row exceeds the limit: the controller clips it."""
    stack.enable()
    loop = stack.controller.loop
    n = len(loop.reference)
    limit = loop.pid.current_limit
    row = np.zeros(n)
    row[n // 3] = 1.3 * limit            # a peak the valve would refuse, and one below
    row[n // 2] = -0.5 * limit
    loop.feedforward_override = lambda dp: row
    stack.trial()
    assert wait_for(lambda: stack.heard.trials, 5.0)
    record = _messages.unpack_trial(stack.heard.trials[-1])
    assert record.is_valid and not stack.heard.refusals()
    np.testing.assert_allclose(record.feedforward, np.clip(row, -limit, limit), atol=1e-4)
    assert stack.firmware.stats['programs_refused'] == 0


def test_a_trial_the_valve_refuses_ends_unrun_and_says_so(stack):
    """A program the valve refuses: no record, and ``controller/trial_not_run`` says why."""
    from std_srvs.srv import Trigger
    stack.enable()
    loop = stack.controller.loop
    row = np.zeros(len(loop.reference))
    row[10] = np.nan                     # no finite feedforward: the program cannot go
    loop.feedforward_override = lambda dp: row
    assert stack.call(Trigger, 'controller/start_trial', Trigger.Request()).success
    assert wait_for(lambda: stack.heard.not_run, 10.0)
    print(f'\ncontroller/trial_not_run: {stack.heard.not_run[-1].data}')
    assert 'not run' in stack.heard.not_run[-1].data
    assert not stack.heard.trials and stack.controller._mode_name() != 'trial'
    # The next trial runs as ever.
    loop.feedforward_override = None
    stack.trial()
    assert wait_for(lambda: stack.heard.trials, 5.0)
    assert len(stack.heard.not_run) == 1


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
    # Not from program_for, which clips to the limit: a host that does not.
    beyond = dataclasses.replace(program_for(9, 0, reference, np.zeros(len(reference)), 0.0,
                                             PidGains(), 1.0),
                                 feedforward=np.full(len(reference), 1.9))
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

    Between two trials it runs exactly the settle, the hold and the trial, up to the next
    start of a dither period, whether the host asked for the next one at once or a second
    later; the trial takes the dP_init the valve reported when it held.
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
    # A trial starts at the first tick of a dither period (400 Hz, the default: 40 ticks),
    # so the cycle is the least whole number of periods that holds the rest.
    period = round(RATE / 400.0)
    least = hold + 1 + n + settle
    cycle = -(-least // period) * period
    print(f'\nticks between trials: {gaps.tolist()} (hold {hold} + 1 + trial {n} + settle '
          f'{settle} = {least}, up to a whole number of {period}-tick dither periods: '
          f'{cycle})')
    assert gaps.tolist() == [cycle] * 3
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


def test_program_and_log_messages_carry_the_optional_rows():
    """The air-force rows and the log's flow readings through the ROS messages, and back."""
    from poppet_valve_ros.valve_loop import blocks
    reference = paper_reference(RATE)
    n = len(reference)
    stiffness = np.linspace(50.0, 350.0, n)
    program = program_for(4, 0, reference, np.zeros(n), 2.5e5, PidGains(), 2.0,
                          stiffness=stiffness, log_mass_flow=True, follow_friction=True)
    back = _messages.unpack_program(_messages.pack_program(program), boot_id=9)
    assert back.boot_id == 9 and back.log_mass_flow and back.pressure_gain is None
    assert back.follow_friction
    np.testing.assert_array_equal(back.stiffness, stiffness)
    plain = _messages.unpack_program(_messages.pack_program(
        program_for(5, 0, reference, np.zeros(n), 2.5e5, PidGains(), 2.0)), boot_id=9)
    assert plain.stiffness is None and plain.pressure_gain is None and not plain.log_mass_flow
    assert not plain.follow_friction
    for index, flag in ((11, 'log_mass_flow'), (12, 'follow_friction')):
        msg = _messages.pack_program(program)
        msg.data[index] = 2.0                           # neither 0 nor 1
        with pytest.raises(ValueError, match=flag):
            _messages.unpack_program(msg, boot_id=9)
    flow = np.where(np.arange(n) % 160 == 0, 4.0e-4, np.nan)
    log = blocks.TrialLog(4, 9, blocks.LogFault.NONE, 1, RATE, 2.5e5, reference.positions,
                          reference.positions, np.zeros(n), np.zeros(n), np.full(n, 3.5e5),
                          flow)
    back = _messages.unpack_log(_messages.pack_log(log))
    np.testing.assert_array_equal(back.mass_flow, flow)
    assert _messages.unpack_log(_messages.pack_log(
        dataclasses.replace(log, mass_flow=None))).mass_flow is None


#: A flow characteristic and an air force of the size the identification finds on the
#: emulated valve (rounded from a run's), and a mass-flow step from 0.1 to 0.8 g/s.
FLOW_PARAMS = {'flow.knots_m': [0.0, 50e-6, 100e-6, 150e-6, 200e-6, 300e-6],
               'flow.conductances': [0.0, 1.3e-10, 1.06e-9, 3.16e-9, 5.1e-9, 6.18e-9],
               'flow.critical_ratio': 0.39,
               'air_force.coefficients': [-0.0087, 1.70e-6, 14.4, -120.2],
               'reference.type': 'flow_step', 'reference.flow_start': 1.0e-4,
               'reference.flow_end': 8.0e-4, 'reference.rise_time': 8.0e-3,
               'stiffness_compensation': 2.0, 'pressure_feedforward': 0.8,
               'feedforward': 'table'}


def _set_at_once(controller, values):
    """Set ``values`` (name -> value, a list a double array) on ``controller`` atomically."""
    from rclpy.parameter import Parameter
    results = controller.set_parameters_atomically([
        Parameter(name, Parameter.Type.DOUBLE_ARRAY, value) if isinstance(value, list)
        else Parameter(name, value=value) for name, value in values.items()])
    assert results.successful, results.reason


def test_a_mass_flow_profile_runs_in_the_valve_with_the_air_force_terms(stack):
    """
    The controller follows a mass-flow profile in valve-loop mode, as in the host loop.

    Its program carries the stiffness compensation and the pressure feedforward's gain
    along the trial's reference at the dP_init the valve reported when it held, and asks
    for the flow readings: the record has the sensor's reading of every tick, and
    the next trial's reference comes from this one's pressure trace.
    """
    controller, firmware = stack.controller, stack.firmware
    stack.enable(supply_pa=AMBIENT_PA + 0.25e6)     # the profile is made at this pressure
    _set_at_once(controller, FLOW_PARAMS)
    stack.trial()
    assert wait_for(lambda: stack.heard.trials, 5.0)
    first = _messages.unpack_trial(stack.heard.trials[-1])
    # The second trial goes at the dP_init the valve reported once it held (the first, no
    # program loaded yet, at the newest telemetry pressure).
    stack.trial()
    assert wait_for(lambda: len(stack.heard.trials) >= 2, 5.0)
    second = _messages.unpack_trial(stack.heard.trials[-1])
    held = [s for s in stack.heard.statuses if s.message == 'held']
    reported = float({kv.key: kv.value for kv in held[-1].values}['dp_init_pa'])
    loop = controller.loop
    stiffness = loop.stiffness(second.reference, AMBIENT_PA + reported)
    pressure_gain = loop.pressure_feedforward(second.reference, AMBIENT_PA + reported)
    assert 10.0 < np.max(stiffness) < 1e3 and np.all(pressure_gain > 0.0)
    # What the valve ran: the rows of the program, as the bus carried them (int16). The
    # record's reference came back quantised too (and the program's went quantised), so
    # every sample's gain is that of a reference within two of its quanta, to the gain's
    # own quantum: where the gain climbs steeply with the opening a quantum of the
    # reference is worth more than one of the gain (the map is a cubic between knots, so
    # the gain bends everywhere: how many samples match to the gain's quantum alone
    # depends on the trial's reference, which the measured pressure makes).
    ran = firmware.valve_loop._stiffness
    quantum = np.max(np.abs(second.reference)) / 32767
    bounds = [loop.stiffness(second.reference + d, AMBIENT_PA + reported)
              for d in (-2.0 * quantum, 2.0 * quantum)] + [stiffness]
    slack = np.max(stiffness) / 32767
    outside = (ran < np.min(bounds, axis=0) - slack) | (ran > np.max(bounds, axis=0) + slack)
    assert not np.any(outside), (np.flatnonzero(outside)[:10], ran[outside][:10],
                                 stiffness[outside][:10])
    assert firmware.valve_loop.loop.pressure_feedforward is not None
    readings = np.isfinite(first.mass_flow)
    print(f'\nflow step in the valve at {first.dp_init_pa * 1e-6:.3f} MPa: RMSE '
          f'{first.rmse_mm * 1e3:.1f} um, {np.sum(readings)} flow readings, the largest '
          f'{np.nanmax(first.mass_flow) * 1e3:.3f} g/s; stiffness up to '
          f'{np.max(stiffness):.0f} A/m')
    assert first.is_valid and second.is_valid
    assert stack.bridge.worker.counts['logs'] == 2
    n = len(first.reference)
    assert np.sum(readings) == n          # the valve's reading of every tick of the trial
    # The readings rise toward the step's end (the rounded characteristic is not the
    # valve's: its flow there is larger than the profile's 0.8 g/s).
    assert 5e-4 < np.nanmax(first.mass_flow) < 2e-3
    assert np.nanmax(first.mass_flow) > 3 * np.nanmin(first.mass_flow)
    # The second trial's reference: the profile at the first one's pressure trace.
    assert not np.allclose(second.reference, first.reference)


def test_a_general_flow_profile_asks_the_valve_to_follow_the_friction(stack):
    """
    ``friction_tracking`` in valve-loop mode: the program asks the valve to follow it.

    A mass-flow profile with feedforward ``general`` and ``friction_tracking`` on sends
    programs with ``follow_friction``; the valve probes each hold from its own position and
    coil current (the probe runs and has a current), and adds the change only where asked.
    """
    from poppet_valve_ros.controllers.basis_feedforward import ReferenceBasis
    from rclpy.parameter import Parameter
    controller, firmware = stack.controller, stack.firmware
    stack.enable(supply_pa=AMBIENT_PA + 0.25e6)
    values = dict(FLOW_PARAMS, feedforward='general', friction_tracking=True, **{
        'general.pressures_pa': [0.0], 'general.weights': [0.0] * ReferenceBasis(RATE).size})
    _set_at_once(controller, values)
    asked = []
    for on in (True, False):
        if not on:
            assert controller.set_parameters([Parameter('friction_tracking', value=False)])[
                0].successful
        before = len(stack.heard.trials)
        stack.trial()
        assert wait_for(lambda: len(stack.heard.trials) > before, 5.0)
        loop = firmware.valve_loop.loop
        asked.append((loop.friction_feedforward, loop._kc is not None,
                      loop.friction.probes + sum(loop.friction.refused.values())))
        assert _messages.unpack_trial(stack.heard.trials[-1]).is_valid
    assert [a[:2] for a in asked] == [(True, True), (False, False)], asked
    assert asked[1][2] == asked[0][2] + 1 >= 2          # a probe in every hold
    assert not any('finite' in reason for reason in firmware.valve_loop.loop.friction.refused)


def test_the_experiments_bench_stops_on_a_trial_that_did_not_run():
    """
    The experiment's bench (RosBench) ends a trial the controller says did not run.

    In valve-loop mode a refused or unmade program brings no record: the bench takes
    ``controller/trial_not_run`` as the trial's end and raises with its reason (instead of
    waiting out its timeout for a record); the next trial runs as ever.
    """
    import time
    from poppet_valve_ros.experiment.offline import ExperimentConfig
    from poppet_valve_ros.experiment.stack import RosBench
    from poppet_valve_ros.experiment.stack import StackError
    made = {}

    def setup(node):
        made['bench'] = RosBench(node, ExperimentConfig(sample_rate_hz=RATE), loop='valve')

    with InProcessStack(RATE, controller_params=VALVE_LOOP, bridge_params=VALVE_LOOP,
                        checker_setup=setup) as stack:
        stack.enable()
        bench, loop = made['bench'], stack.controller.loop
        row = np.zeros(len(loop.reference))
        row[10] = np.nan                 # no finite feedforward: the program cannot go
        loop.feedforward_override = lambda dp: row
        start = time.monotonic()
        with pytest.raises(StackError, match='not run') as raised:
            bench.run_trial()
        print(f'\n{raised.value} ({time.monotonic() - start:.2f} s; the bench would wait '
              f'{bench.timeout:.0f} s for a record)')
        assert bench.not_run and not bench.records
        loop.feedforward_override = None
        record = bench.run_trial()
        assert record.is_valid and len(bench.records) == 1
