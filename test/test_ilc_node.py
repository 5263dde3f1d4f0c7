"""
ilc node with real rclpy in one process: learning a row through ROS, refusals, table files.

The closed loop is the in-test lockstep valve of ``test_controller_node`` (16 kHz); the
learning curve over ROS is compared per iteration with ``learn_table`` offline, same seed.
"""

import os

import numpy as np
from poppet_valve_ros.controllers.control_loop import TrialRecord
from poppet_valve_ros.controllers.lookup_table import LookupTable
from poppet_valve_ros.controllers.table_file import read_table_file
from poppet_valve_ros.controllers.table_file import write_table_file
from poppet_valve_ros.experiment.offline import ExperimentConfig
from poppet_valve_ros.experiment.offline import learn_table
from poppet_valve_ros.experiment.offline import OfflineBench
import pytest

rclpy = pytest.importorskip('rclpy')

from poppet_valve_ros.nodes import _messages  # noqa: E402,I100 (needs rclpy)
from poppet_valve_ros.nodes.controller import Controller  # noqa: E402
from poppet_valve_ros.nodes.ilc import Ilc  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.parameter import parameter_dict_from_yaml_file  # noqa: E402
from std_srvs.srv import SetBool  # noqa: E402
from test_controller_node import LockstepValve  # noqa: E402
from test_controller_node import SEED  # noqa: E402
from test_controller_node import teardown_stack  # noqa: E402

pytestmark = pytest.mark.ros


@pytest.fixture
def ros():
    """Initialise rclpy for one test and shut it down afterwards."""
    rclpy.init()
    yield
    rclpy.try_shutdown()


def _array(name, values):
    return Parameter(name, Parameter.Type.DOUBLE_ARRAY, [float(v) for v in values])


def _record(dp_pa, faults=(), n=3200):
    rng = np.random.default_rng(0)
    err = rng.normal(0.0, 1e-5, n)
    return TrialRecord(7, dp_pa, 16_000.0, 'paper', np.zeros(n), np.zeros(n), err,
                       np.zeros(n), np.zeros(n), np.zeros(n), list(faults))


def test_trial_message_round_trip():
    record = _record(250_000.0, faults=['late command', 'gap'])
    back = _messages.unpack_trial(_messages.pack_trial(record))
    assert back.trial_id == 7 and back.dp_init_pa == 250_000.0
    assert back.sample_rate_hz == 16_000.0 and back.reference_name == 'paper'
    assert back.faults == ['late command', 'gap'] and not back.is_valid
    assert np.array_equal(back.error, record.error)
    assert np.array_equal(back.feedforward, record.feedforward)


@pytest.mark.parametrize('dp_pa, faults, action', [
    (250_000.0, ['late command (> 0.001 s after its sample)'], 'rejected'),
    (275_000.0, [], 'out_of_table'),
    (250_000.0, [], 'updated'),
])
def test_ilc_refuses_faulty_and_between_rows(ros, dp_pa, faults, action):
    ilc = Ilc()
    ilc.trial_callback(_messages.pack_trial(_record(dp_pa, faults)))
    outcome = ilc.outcomes[-1]
    print(f'\n{dp_pa:.0f} Pa {faults}: {outcome.action}: {outcome.message}')
    assert outcome.action == action
    if faults:
        assert faults[0] in outcome.message
    ilc.destroy_node()


def test_table_file_atomic_and_loads_with_params_file(tmp_path, monkeypatch):
    rng = np.random.default_rng(1)
    rows = rng.uniform(-1.5, 1.5, (7, 3200))
    rows[0, :4] = (0.0, 1e-05, -2e-17, 1.0)                # formats that YAML 1.1 trips on
    table = LookupTable.zeros(n_samples=3200)
    table = LookupTable(table.pressures_pa, rows, 16_000.0)
    path = str(tmp_path / 'learned.yaml')
    write_table_file(path, table)
    assert np.array_equal(read_table_file(path).rows, rows)
    # rclpy's own reader re-parses str(list): 1e-05 (no dot) makes the list a string.
    params = parameter_dict_from_yaml_file(path)
    print('\nparameter_dict_from_yaml_file gives table.rows of type',
          Parameter.from_parameter_msg(params['table.rows']).type_)
    # A failing save leaves the previous file whole, and no temporary file behind.
    good = open(path).read()

    def broken_fsync(fd):
        raise OSError('disk full')

    monkeypatch.setattr(os, 'fsync', broken_fsync)
    with pytest.raises(OSError):
        write_table_file(path, LookupTable(table.pressures_pa, rows * 0.5, 16_000.0))
    monkeypatch.undo()
    assert open(path).read() == good and os.listdir(tmp_path) == ['learned.yaml']
    # The controller starts from it through --ros-args --params-file.
    rclpy.init(args=['--ros-args', '--params-file', path])
    try:
        controller = Controller()
        assert np.array_equal(controller.loop.table.rows, rows)
        controller.destroy_node()
    finally:
        rclpy.try_shutdown()


@pytest.mark.slow
def test_ilc_through_ros_follows_offline_curve(ros, tmp_path):
    iterations, p_mpa = 5, 0.25
    config = ExperimentConfig(seed=SEED, table_pressures_mpa=(p_mpa,), iterations=iterations)
    _, curves, _ = learn_table(OfflineBench(config), config)
    offline = curves[f'{p_mpa:.3f}']
    table_file = str(tmp_path / 'learned.yaml')
    pressures = _array('table.pressures_pa', [p_mpa * 1e6])
    from rclpy.experimental import EventsExecutor
    executor = EventsExecutor()
    controller = Controller(parameter_overrides=[pressures])
    ilc = Ilc(parameter_overrides=[
        pressures, Parameter('patience', Parameter.Type.INTEGER, iterations + 1),
        Parameter('table_file', Parameter.Type.STRING, table_file)])
    valve = LockstepValve(executor, controller, config=config)
    for node in (controller, ilc, valve):
        executor.add_node(node)
    curve = []
    try:
        assert valve.call(valve.enable_client, SetBool.Request(data=True)).success
        valve.set_supply(p_mpa * 1e6)
        for j in range(iterations + 1):
            curve.append(valve.run_trial().rmse_mm)
            # As offline: the next trial runs with the table learned from this one.
            valve.spin_until(lambda: len(ilc.outcomes) == j + 1 and ilc.accepted == ilc.pushed)
    finally:
        teardown_stack(executor, controller, ilc, valve)
    print('\niteration  offline RMSE [mm]  ROS RMSE [mm]')
    for j, (a, b) in enumerate(zip(offline, curve)):
        print(f'{j:9d}  {a:17.5f}  {b:13.5f}')
    print('ILC actions:', [o.action for o in ilc.outcomes])
    assert len(curve) == len(offline)
    for a, b in zip(offline, curve):
        assert abs(b - a) <= 0.1 * a
    assert curve[-1] < 0.25 * curve[0]
    assert np.array_equal(read_table_file(table_file).rows, ilc.learner.table.rows)
