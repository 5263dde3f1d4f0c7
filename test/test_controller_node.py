"""
Controller node with real rclpy in one process, closing the loop in lockstep at 16 kHz.

:class:`~poppet_valve_ros.testing.rig.LockstepValve` is a valve node around
``SimulatedValve``: it publishes a state sample (and the upstream pressure), spins until the
command answering that sample arrives, then steps the valve with it, exactly as
``OfflineBench`` steps the loop. It stands in for can_bridge + emulator in these tests; it
drives the same sequence as the offline bench (supply settling, trial requests between
samples), so the RMSE over ROS matches the offline one.
"""

import math
import time

import numpy as np
from poppet_valve_ros.controllers.control_loop import Phase
from poppet_valve_ros.references import paper_reference
from poppet_valve_ros.testing.rig import LockstepValve
from poppet_valve_ros.testing.rig import offline_trial
from poppet_valve_ros.testing.rig import SEED  # noqa: F401 (also imported from here)
import pytest

rclpy = pytest.importorskip('rclpy')

from poppet_valve_ros.nodes.controller import Controller  # noqa: E402,I100 (needs rclpy)
from rclpy.parameter import Parameter  # noqa: E402
from std_srvs.srv import SetBool  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

pytestmark = pytest.mark.ros

RATE = 16_000.0


def make_stack(overrides=()):
    """Return ``(executor, controller, valve)`` in one process."""
    from rclpy.experimental import EventsExecutor
    executor = EventsExecutor()
    controller = Controller()
    if overrides:
        assert all(r.successful for r in controller.set_parameters(list(overrides)))
    executor.add_node(controller)
    valve = LockstepValve(executor, controller)
    assert valve.call(valve.enable_client, SetBool.Request(data=True)).success
    return executor, controller, valve


def teardown_stack(executor, *nodes):
    """Destroy nodes and executor."""
    for node in nodes:
        executor.remove_node(node)
        node.destroy_node()
    executor.shutdown()


def test_trial_closes_loop_and_matches_offline(ros):
    executor, controller, valve = make_stack()
    try:
        start = time.perf_counter()
        valve.set_supply(0.0)
        record = valve.run_trial()
        elapsed = time.perf_counter() - start
    finally:
        teardown_stack(executor, controller, valve.node)
    offline = offline_trial()
    print(f'\nROS lockstep: {valve.ticks} samples in {elapsed:.2f} s '
          f'({valve.ticks / elapsed:.0f} steps/s); trial RMSE over ROS {record.rmse_mm:.5f} mm,'
          f' offline {offline:.5f} mm, topic {valve.rmse_m[-1] * 1e3:.5f} mm')
    assert record.is_valid and record.trial_id == 1
    assert record.error.size == len(paper_reference(RATE))
    assert math.isclose(valve.rmse_m[-1] * 1e3, record.rmse_mm, rel_tol=1e-9)
    assert abs(record.rmse_mm - offline) <= 0.1 * offline


def test_start_trial_refused_while_disabled(ros):
    controller = Controller()
    response = controller.start_trial_callback(Trigger.Request(), Trigger.Response())
    assert not response.success and 'disabled' in response.message
    controller.destroy_node()


def _table(rows, pressures=(0.0, 100_000.0)):
    return [Parameter('table.pressures_pa', Parameter.Type.DOUBLE_ARRAY, list(pressures)),
            Parameter('table.rows', Parameter.Type.DOUBLE_ARRAY,
                      [float(x) for x in np.asarray(rows).reshape(-1)])]


@pytest.mark.parametrize('case, rows, pressures, reason', [
    ('unsorted', np.zeros((2, 3200)), (100_000.0, 0.0), 'strictly increasing'),
    ('wrong length', np.zeros((2, 3199)), (0.0, 100_000.0), 'samples'),
    ('ragged', np.zeros(6401), (0.0, 100_000.0), 'not a multiple'),
    ('nan', np.where(np.arange(6400) == 17, np.nan, 0.0), (0.0, 100_000.0), 'non-finite'),
    ('beyond limit', np.full((2, 3200), 2.5), (0.0, 100_000.0), 'current limit'),
])
def test_bad_table_rejected_with_reason(ros, case, rows, pressures, reason):
    controller = Controller()
    before = controller.loop.table
    result = controller.set_parameters_atomically(_table(rows, pressures))
    print(f'\n{case}: rejected: {result.reason}')
    assert not result.successful and reason in result.reason
    assert controller.loop.table is before and controller.loop._pending_table is before
    assert controller.get_parameter('table.pressures_pa').value == list(
        controller.loop.table.pressures_pa)
    controller.destroy_node()


@pytest.mark.parametrize('name, value', [('kp', -1.0), ('td', math.nan), ('ki', math.inf)])
def test_bad_gain_rejected(ros, name, value):
    controller = Controller()
    result = controller.set_parameters([Parameter(name, Parameter.Type.DOUBLE, value)])[0]
    print(f'\n{name}={value}: {result.reason}')
    assert not result.successful and result.reason
    assert controller.get_parameter(name).value == controller.loop.pid.gains.__dict__[name]
    controller.destroy_node()


def test_table_at_other_rate_is_resampled(ros):
    controller = Controller()
    rows = np.tile(np.linspace(0.0, 0.1, 1600), (2, 1))
    result = controller.set_parameters_atomically(
        _table(rows) + [Parameter('table.sample_rate_hz', Parameter.Type.DOUBLE, 8_000.0)])
    assert result.successful, result.reason
    assert controller.loop._pending_table.n_samples == 3200
    controller.destroy_node()


def test_table_set_during_trial_applies_at_next(ros):
    executor, controller, valve = make_stack()
    try:
        valve.call(valve.start_client, Trigger.Request())
        valve.spin_until(lambda: True)
        while controller.loop.phase is not Phase.TRIAL:
            valve.tick()
        for _ in range(100):
            valve.tick()
        row = np.full(3200, 0.05)
        result = controller.set_parameters_atomically(_table([row, row]))
        assert result.successful, result.reason
        while len(valve.records) < 1:
            valve.tick()
        first = valve.records[0]
        second = valve.run_trial()
    finally:
        teardown_stack(executor, controller, valve.node)
    print(f'\nfeedforward of the running trial {np.max(np.abs(first.feedforward)):.3f} A, '
          f'of the next {np.max(np.abs(second.feedforward)):.3f} A')
    assert np.all(first.feedforward == 0.0)
    assert np.allclose(second.feedforward, 0.05)


def test_flow_estimate_published_beside_each_sensor_reading(ros):
    from geometry_msgs.msg import Vector3Stamped
    from poppet_valve_ros.controllers.flow_characteristic import FlowCharacteristic
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import FluidPressure
    from sensor_msgs.msg import JointState
    valve = FlowCharacteristic((0.0, 0.1e-3, 0.3e-3, 1.0e-3), (1e-12, 1e-9, 6e-9, 6.3e-9),
                               0.4)
    controller = Controller()
    bad = controller.set_parameters_atomically([
        Parameter('flow.knots_m', value=[0.0, 1e-3]),
        Parameter('flow.conductances', value=[2e-9, 1e-9])])
    assert not bad.successful and 'non-decreasing' in bad.reason
    assert controller.flow is None
    assert controller.set_parameters_atomically([
        Parameter('flow.knots_m', value=list(valve.knots_m)),
        Parameter('flow.conductances', value=list(valve.conductances)),
        Parameter('flow.critical_ratio', value=0.4)]).successful
    assert controller.flow == valve
    node = rclpy.create_node('flow_checker')
    got = []
    node.create_subscription(Vector3Stamped, 'controller/mass_flow_estimate', got.append, 10)
    states = node.create_publisher(JointState, 'valve/state', 10)
    pressures = node.create_publisher(FluidPressure, 'valve/upstream_pressure', 10)
    flows = node.create_publisher(Vector3Stamped, 'valve/mass_flow', 10)
    executor = SingleThreadedExecutor()
    executor.add_node(controller)
    executor.add_node(node)
    try:
        deadline = time.monotonic() + 10.0
        while not got and time.monotonic() < deadline:
            pressures.publish(FluidPressure(fluid_pressure=3.0e5))
            state = JointState(position=[0.2e-3], velocity=[0.0], effort=[0.0])
            states.publish(state)          # active, loop disabled: answered with 0 A
            reading = Vector3Stamped()
            reading.header.stamp.sec = 7
            reading.vector.x = 1.5e-3
            flows.publish(reading)
            for _ in range(20):
                executor.spin_once(timeout_sec=0.01)
    finally:
        teardown_stack(executor, node, controller)
    assert got, 'no estimate published'
    out = got[-1]
    expected = float(valve.mass_flow(0.2e-3, 3.0e5))
    assert out.vector.x == pytest.approx(expected, rel=1e-9)
    assert out.vector.y == 1.5e-3 and out.vector.z == pytest.approx(expected - 1.5e-3)
    assert out.header.stamp.sec == 7


def test_the_flow_estimates_error_is_taken_through_the_sensors_lag(ros):
    """
    With ``flow.sensor_time_constant``, a reading is compared with what the sensor reads.

    The poppet opens by 0.1 mm two samples before a reading: the estimate (``vector.x``)
    is the flow at the new opening, the error (``vector.z``) the sensed flow (the lag over
    the samples the controller answered) minus the reading, as the offline evaluation
    compares them.
    """
    from geometry_msgs.msg import Vector3Stamped
    from poppet_valve_ros.controllers.flow_characteristic import FlowCharacteristic
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import FluidPressure
    from sensor_msgs.msg import JointState
    rate, lag = 16_000.0, 1e-3
    valve = FlowCharacteristic((0.0, 0.1e-3, 0.3e-3, 1.0e-3), (1e-12, 1e-9, 6e-9, 6.3e-9),
                               0.4, sensor_time_constant_s=lag)
    controller = Controller()
    assert controller.set_parameters_atomically([
        Parameter('flow.knots_m', value=list(valve.knots_m)),
        Parameter('flow.conductances', value=list(valve.conductances)),
        Parameter('flow.sensor_time_constant', value=lag)]).successful
    assert controller.flow == valve
    bad = controller.set_parameters([Parameter('flow.sensor_time_constant', value=-1e-3)])
    assert not bad[0].successful
    node = rclpy.create_node('flow_lag_checker')
    got = []
    node.create_subscription(Vector3Stamped, 'controller/mass_flow_estimate', got.append, 10)
    executor = SingleThreadedExecutor()
    executor.add_node(controller)
    executor.add_node(node)
    positions = [0.1e-3] * 200 + [0.2e-3] * 2
    try:
        # In this order, as the callbacks come (the executor's order across topics is not).
        controller.pressure_callback(FluidPressure(fluid_pressure=3.0e5))
        for k, y in enumerate(positions):
            state = JointState(position=[y], velocity=[0.0], effort=[0.0])
            state.header.stamp.nanosec = 1000 + k * 62_500
            controller.state_callback(state)
        reading = Vector3Stamped()
        reading.vector.x = 1.0e-3
        controller.flow_callback(reading)
        deadline = time.monotonic() + 10.0
        while not got and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
    finally:
        teardown_stack(executor, node, controller)
    assert got, 'no estimate published'
    out = got[-1]
    y = np.array(positions)
    sensed = float(valve.sensed(y, np.full(y.size, 3.0e5), rate)[-1])
    estimate = float(valve.mass_flow(0.2e-3, 3.0e5))
    print(f'\nestimate {estimate * 1e3:.4f} g/s, through the lag {sensed * 1e3:.4f} g/s, '
          f'error {out.vector.z * 1e3:.4f} g/s')
    assert out.vector.x == pytest.approx(estimate, rel=1e-9)
    assert out.vector.z == pytest.approx(sensed - 1.0e-3, rel=1e-6)
    assert sensed < estimate - 0.5 * (estimate - float(valve.mass_flow(0.1e-3, 3.0e5)))
