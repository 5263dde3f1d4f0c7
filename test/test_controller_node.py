"""
Controller node with real rclpy in one process, closing the loop in lockstep at 16 kHz.

:class:`LockstepValve` is an in-test valve node around ``SimulatedValve``: it publishes a
state sample (and the upstream pressure), spins until the command answering that sample
arrives, then steps the valve with it, exactly as ``OfflineBench`` steps the loop. It
stands in for can_bridge + emulator in these tests; it drives the same sequence as the
offline bench (supply settling, trial requests between samples), so the RMSE over ROS
matches the offline one.
"""

import math
import time

import numpy as np
from poppet_valve_ros.controllers.control_loop import Phase
from poppet_valve_ros.experiment.offline import ExperimentConfig
from poppet_valve_ros.experiment.offline import OfflineBench
from poppet_valve_ros.references import paper_reference
from poppet_valve_ros.valve_model.valve import SimulatedValve
import pytest

rclpy = pytest.importorskip('rclpy')

from poppet_valve_ros.nodes import _messages  # noqa: E402,I100 (needs rclpy)
from poppet_valve_ros.nodes.controller import Controller  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import FluidPressure  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402
from std_srvs.srv import SetBool  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

pytestmark = pytest.mark.ros

RATE = 16_000.0
SEED = 3
#: Longest wall time a single answer may take in one process [s].
ANSWER_TIMEOUT = 5.0


class LockstepValve(Node):
    """In-test valve: one state sample out, wait for its command, step the simulation."""

    def __init__(self, executor, controller, seed=SEED, config=ExperimentConfig()):
        super().__init__('lockstep_valve')
        self.executor, self.controller, self.config = executor, controller, config
        self.reference = paper_reference(RATE)
        self.valve = SimulatedValve(config.params, RATE, seed=seed)
        self.valve.reset(supply_gauge_pa=0.0, position_m=self.reference.start)
        self._state_pub = self.create_publisher(JointState, 'valve/state', 10)
        self._pressure_pub = self.create_publisher(FluidPressure, 'valve/upstream_pressure', 10)
        self.create_subscription(JointState, 'valve/current_command', self._command_cb, 10)
        self.create_subscription(Float64MultiArray, 'controller/trial', self._trial_cb, 10)
        self.create_subscription(Float64, 'controller/trial_rmse', self._rmse_cb, 10)
        self.start_client = self.create_client(Trigger, 'controller/start_trial')
        self.enable_client = self.create_client(SetBool, 'controller/enable')
        self._answer = None
        self.records, self.rmse_m = [], []
        self.ticks = 0
        self._m = self.valve.step(0.0)

    def _command_cb(self, msg):
        self._answer = msg

    def _trial_cb(self, msg):
        self.records.append(_messages.unpack_trial(msg))

    def _rmse_cb(self, msg):
        self.rmse_m.append(msg.data)

    def spin_until(self, predicate, timeout=ANSWER_TIMEOUT):
        """Spin the shared executor until ``predicate()`` holds."""
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                raise TimeoutError('no answer within %.1f s' % timeout)
            self.executor.spin_once(timeout_sec=0.05)

    def call(self, client, request):
        """Call a service and wait for the answer (no tick passes meanwhile)."""
        assert client.wait_for_service(timeout_sec=ANSWER_TIMEOUT)
        future = client.call_async(request)
        self.spin_until(future.done)
        return future.result()

    def tick(self):
        """Publish one sample, wait for the command answering it, step the valve."""
        m = self._m
        stamp = rclpy.time.Time(nanoseconds=1_000_000_000 + round(m.tick * 1e9 / RATE))
        stamp = stamp.to_msg()
        self._pressure_pub.publish(FluidPressure(fluid_pressure=m.upstream_pressure_pa))
        state = _messages.joint_state(stamp, m.position_m, m.coil_current_a)
        state.velocity = [m.velocity_m_s]
        self._answer = None
        self._state_pub.publish(state)
        self.spin_until(lambda: self._answer is not None
                        and self._answer.header.stamp == stamp)
        loop = self.controller.loop
        done = loop.trial_id - (1 if loop.phase is Phase.TRIAL else 0)
        if done > len(self.records):              # a record was published: take it now
            self.spin_until(lambda: len(self.records) >= done and len(self.rmse_m) >= done)
        self.ticks += 1
        self._m = self.valve.step(self._answer.effort[0])
        return self._m

    def set_supply(self, dp_pa):
        """Set the supply and hold until settled, as ``OfflineBench.set_supply``."""
        cfg = self.config
        self.valve.set_supply_setpoint(dp_pa)
        ambient = cfg.params.supply.ambient_pressure
        need, ok = int(cfg.supply_settle_time * RATE), 0
        for _ in range(int(cfg.max_wait * RATE)):
            m = self.tick()
            ok = ok + 1 if abs(m.supply_pressure_pa - ambient - dp_pa) < \
                cfg.supply_tolerance_pa else 0
            if ok >= need:
                return
        raise TimeoutError('supply did not settle')

    def run_trial(self):
        """Request a trial over the service and tick until its record arrived."""
        n = len(self.records)
        assert self.call(self.start_client, Trigger.Request()).success
        for _ in range(int(self.config.max_wait * RATE)):
            self.tick()
            if len(self.records) > n:
                return self.records[-1]
        raise TimeoutError('no trial finished')


@pytest.fixture
def ros():
    """Initialise rclpy for one test and shut it down afterwards."""
    rclpy.init()
    yield
    rclpy.try_shutdown()


def make_stack(overrides=()):
    """Return ``(executor, controller, valve)`` in one process."""
    from rclpy.experimental import EventsExecutor
    executor = EventsExecutor()
    controller = Controller()
    if overrides:
        assert all(r.successful for r in controller.set_parameters(list(overrides)))
    valve = LockstepValve(executor, controller)
    executor.add_node(controller)
    executor.add_node(valve)
    assert valve.call(valve.enable_client, SetBool.Request(data=True)).success
    return executor, controller, valve


def teardown_stack(executor, *nodes):
    """Destroy nodes and executor."""
    for node in nodes:
        executor.remove_node(node)
        node.destroy_node()
    executor.shutdown()


def offline_trial(seed=SEED, dp_pa=0.0):
    """RMSE [mm] of the first feedback-only trial on the offline bench."""
    bench = OfflineBench(ExperimentConfig(seed=seed))
    bench.set_supply(dp_pa)
    return bench.run_trial().rmse_mm


def test_trial_closes_loop_and_matches_offline(ros):
    executor, controller, valve = make_stack()
    try:
        start = time.perf_counter()
        valve.set_supply(0.0)
        record = valve.run_trial()
        elapsed = time.perf_counter() - start
    finally:
        teardown_stack(executor, controller, valve)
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
        teardown_stack(executor, controller, valve)
    print(f'\nfeedforward of the running trial {np.max(np.abs(first.feedforward)):.3f} A, '
          f'of the next {np.max(np.abs(second.feedforward)):.3f} A')
    assert np.all(first.feedforward == 0.0)
    assert np.allclose(second.feedforward, 0.05)
