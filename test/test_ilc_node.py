"""
ilc node with real rclpy in one process: learning a row through ROS, refusals, table files.

The closed loop is the lockstep valve of :mod:`poppet_valve_ros.testing.rig` (16 kHz); the
learning curve over ROS is compared per iteration with ``learn_table`` offline, same seed.
"""

import os

import numpy as np
from poppet_valve_ros.controllers.control_loop import TrialRecord
from poppet_valve_ros.controllers.ilc import IlcUpdate
from poppet_valve_ros.controllers.lookup_table import LookupTable
from poppet_valve_ros.controllers.pid import PidGains
from poppet_valve_ros.controllers.table_file import read_table_file
from poppet_valve_ros.controllers.table_file import write_table_file
from poppet_valve_ros.experiment.offline import ExperimentConfig
from poppet_valve_ros.experiment.offline import learn_table
from poppet_valve_ros.experiment.offline import OfflineBench
from poppet_valve_ros.testing.rig import LockstepValve
from poppet_valve_ros.testing.rig import SEED
import pytest

rclpy = pytest.importorskip('rclpy')

from poppet_valve_ros.nodes import _messages  # noqa: E402,I100 (needs rclpy)
from poppet_valve_ros.nodes.controller import Controller  # noqa: E402
from poppet_valve_ros.nodes.ilc import Ilc  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.parameter import parameter_dict_from_yaml_file  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402
from std_srvs.srv import SetBool  # noqa: E402
from test_controller_node import teardown_stack  # noqa: E402

pytestmark = pytest.mark.ros


def _array(name, values):
    return Parameter(name, Parameter.Type.DOUBLE_ARRAY, [float(v) for v in values])


def _record(dp_pa, faults=(), n=3200):
    rng = np.random.default_rng(0)
    err = rng.normal(0.0, 1e-5, n)
    return TrialRecord(7, dp_pa, 16_000.0, 'paper', np.zeros(n), np.zeros(n), err,
                       np.zeros(n), np.zeros(n), np.zeros(n), list(faults))


def test_trial_message_round_trip():
    record = _record(250_000.0, faults=['late command', 'gap'])
    record.gains = PidGains(512.0, 2.0e4, 1.5, 1.0e-3)
    back = _messages.unpack_trial(_messages.pack_trial(record))
    assert back.gains == record.gains
    assert back.trial_id == 7 and back.dp_init_pa == 250_000.0
    assert back.sample_rate_hz == 16_000.0 and back.reference_name == 'paper'
    assert back.faults == ['late command', 'gap'] and not back.is_valid
    assert np.array_equal(back.error, record.error)
    assert np.array_equal(back.feedforward, record.feedforward)
    assert np.array_equal(back.upstream_pressure, record.upstream_pressure)
    assert np.array_equal(back.current, record.current)
    assert np.all(np.isnan(back.mass_flow))          # no flow reading kept: all NaN
    record.mass_flow = np.full(len(record.error), np.nan)
    record.mass_flow[::20] = 5.0e-4
    back = _messages.unpack_trial(_messages.pack_trial(record))
    assert np.array_equal(back.mass_flow, record.mass_flow, equal_nan=True)


def test_a_trial_message_of_three_rows_is_read_with_pressure_flow_current_unknown():
    record = _record(250_000.0)
    msg = _messages.pack_trial(record)
    n = len(record.error)
    msg.layout.dim[0].size, msg.layout.dim[0].stride = 3, 3 * n
    msg.data = msg.data[:_messages.HEADER_VALUES + 3 * n]
    back = _messages.unpack_trial(msg)
    assert np.array_equal(back.reference, record.reference)
    assert np.all(np.isnan(back.upstream_pressure)) and np.all(np.isnan(back.mass_flow))
    assert np.all(np.isnan(back.current))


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


def test_table_file_of_a_namespaced_controller_loads_in_its_namespace(tmp_path):
    """Several valves on one bus: each ilc saves under its controller's full name."""
    path = str(tmp_path / 'learned.yaml')
    rclpy.init()
    try:
        ilc = Ilc(namespace='valve2',
                  parameter_overrides=[Parameter('table_file', value=path)])
        ilc.trial_callback(_messages.pack_trial(_record(250_000.0)))
        assert ilc.outcomes[-1].action == 'updated'
        rows = ilc.learner.table.rows
        ilc.destroy_node()
    finally:
        rclpy.try_shutdown()
    with open(path) as stream:
        assert stream.readline().strip() == "'/valve2/controller':"
    assert np.array_equal(read_table_file(path, '/valve2/controller').rows, rows)
    rclpy.init(args=['--ros-args', '--params-file', path])
    try:
        mine, other = Controller(namespace='valve2'), Controller(namespace='valve1')
        assert np.array_equal(mine.loop.table.rows, rows) and np.any(rows != 0.0)
        assert not np.any(other.loop.table.rows)     # not valve1's table
        mine.destroy_node()
        other.destroy_node()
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
    for node in (controller, ilc):
        executor.add_node(node)
    valve = LockstepValve(executor, controller, config=config)
    curve = []
    try:
        assert valve.call(valve.enable_client, SetBool.Request(data=True)).success
        valve.set_supply(p_mpa * 1e6)
        for j in range(iterations + 1):
            curve.append(valve.run_trial().rmse_mm)
            # As offline: the next trial runs with the table learned from this one.
            valve.spin_until(lambda: len(ilc.outcomes) == j + 1 and ilc.accepted == ilc.pushed)
    finally:
        teardown_stack(executor, controller, ilc, valve.node)
    print('\niteration  offline RMSE [mm]  ROS RMSE [mm]')
    for j, (a, b) in enumerate(zip(offline, curve)):
        print(f'{j:9d}  {a:17.5f}  {b:13.5f}')
    print('ILC actions:', [o.action for o in ilc.outcomes])
    assert len(curve) == len(offline)
    for a, b in zip(offline, curve):
        assert abs(b - a) <= 0.1 * a
    assert curve[-1] < 0.25 * curve[0]
    assert np.array_equal(read_table_file(table_file).rows, ilc.learner.table.rows)


#: A short trial for the retuning test: 2 kHz, a 50 ms step, one table row at 0 Pa.
SHORT = {'table.sample_rate_hz': 2_000.0, 'table.pressures_pa': [0.0]}
SHORT_CONTROLLER = dict(SHORT, **{
    'sample_rate_hz': 2_000.0, 'reference.type': 'step', 'reference.duration': 0.05,
    'reference.delay': 0.01,
    'hold_time': 0.01, 'pressure_window': 0.005, 'settle_time': 0.005,
    'dither_amplitude': 0.0, 'start_enabled': True})


#: Most samples a hold and trial of SHORT_CONTROLLER take (a hang guard).
MAX_SAMPLES = 10_000


def _overrides(values):
    return [Parameter(k, value=v) for k, v in values.items()]


def test_ilc_learns_with_the_gains_of_a_retuned_controller(context):
    """The controller's kp set between trials: the ilc's next update is L of the new gains."""
    controller = Controller(context=context, parameter_overrides=_overrides(SHORT_CONTROLLER))
    ilc = Ilc(context=context, parameter_overrides=_overrides(dict(
        SHORT, patience=100, rollback_margin=1.0e3)))
    probe = rclpy.create_node('probe', context=context)
    records = []
    probe.create_subscription(Float64MultiArray, 'controller/trial',
                              lambda m: records.append(_messages.unpack_trial(m)), 10)
    executor = SingleThreadedExecutor(context=context)
    for node in (controller, ilc, probe):
        executor.add_node(node)
    state = JointState(name=['poppet'], position=[0.0])
    k = 0

    def run_trial():
        nonlocal k
        n = len(records)
        controller.loop.request_trial()
        for _ in range(MAX_SAMPLES):
            if controller.loop.trial_id > n and controller.loop.trial_sample < 0:
                break
            # The poppet lags the reference by 10 %: the trial has an error to learn from.
            state.position[0] = 0.9 * controller.loop.last_reference_m
            state.header.stamp.sec, state.header.stamp.nanosec = divmod(
                1_000_000_000 + 500_000 * k, 1_000_000_000)
            controller.state_callback(state)      # the sample as valve/state delivers it
            k += 1
        assert controller.loop.trial_id == n + 1 and controller.loop.trial_sample < 0
        deadline_spins = 2000
        while (len(records) <= n or len(ilc.outcomes) <= n) and deadline_spins:
            executor.spin_once(timeout_sec=0.05)
            deadline_spins -= 1
        assert len(records) == n + 1 and len(ilc.outcomes) == n + 1
        return records[-1]

    try:
        first = run_trial()
        before = ilc.learner.table.rows[0].copy()
        retuned = PidGains(kp=900.0)
        assert controller.set_parameters([Parameter('kp', value=900.0)])[0].successful
        second = run_trial()
        after = ilc.learner.table.rows[0].copy()
    finally:
        teardown_stack(executor, controller, ilc, probe)
    assert first.gains == PidGains() and second.gains == retuned
    assert [o.action for o in ilc.outcomes] == ['updated', 'updated']
    law = ilc.laws[(2_000.0, retuned)]
    assert ilc.learner.ilc is law and len(ilc.laws) == 2
    expected = IlcUpdate(2_000.0, retuned).update(second.feedforward, second.error)
    stale = IlcUpdate(2_000.0, PidGains()).update(second.feedforward, second.error)
    assert np.array_equal(after, expected)
    assert not np.allclose(after, stale)
    learned_first = IlcUpdate(2_000.0, PidGains()).update(first.feedforward, first.error)
    assert np.array_equal(before, learned_first)


def _learn_pushed(executor, ilc, record):
    """Give the ilc one record; spin until its outcome and any push are done."""
    n = len(ilc.outcomes)
    ilc.trial_callback(_messages.pack_trial(record))
    for _ in range(400):
        if len(ilc.outcomes) > n and ilc.accepted == ilc.pushed:
            break
        executor.spin_once(timeout_sec=0.05)
    return ilc.outcomes[-1]


def test_repeated_trials_beyond_the_table_grow_it_push_and_save_it(context, tmp_path):
    """Two trials at 0.35 MPa (the paper's table ends at 0.30): a row is added there."""
    path = str(tmp_path / 'learned.yaml')
    controller = Controller(context=context)
    ilc = Ilc(context=context, parameter_overrides=_overrides({
        'table_file': path, 'grow_after': 2, 'max_rows': 8}))
    executor = SingleThreadedExecutor(context=context)
    for node in (controller, ilc):
        executor.add_node(node)

    def learn(dp_pa):
        return _learn_pushed(executor, ilc, _record(dp_pa))

    try:
        assert learn(351_000.0).action == 'out_of_table'
        grown = learn(349_000.0)
        print('\n' + grown.message)
        assert grown.action == 'grown' and grown.row_index == 7
        pressures = list(controller.get_parameter('table.pressures_pa').value)
        assert len(pressures) == 8 and pressures[-1] == pytest.approx(350_000.0)
        assert ilc.pushed == ilc.accepted >= 1
        saved = read_table_file(path, '/controller')
        assert saved.pressures_pa.tolist() == pressures
        assert learn(350_000.0).action == 'updated' and ilc.outcomes[-1].row_index == 7
        for _ in range(3):                 # the bound: 8 rows, no ninth
            outcome = learn(500_000.0)
        assert outcome.action == 'out_of_table' and 'max_rows = 8' in outcome.message
    finally:
        teardown_stack(executor, controller, ilc)


def _step_record(dp_pa, name, end, rmse_scale, trial_id=1):
    """Return a trial record of a step (0.04 mm to ``end``), its error a lagged copy."""
    from poppet_valve_ros.references import smooth_step
    ref = smooth_step(4e-5, end, 4e-3, sample_rate_hz=16_000.0).positions
    error = rmse_scale * (ref - np.roll(ref, 40))
    return TrialRecord(trial_id, dp_pa, 16_000.0, name, ref, ref - error, error,
                       np.zeros(ref.size), np.zeros(ref.size), np.zeros(ref.size), [])


def test_the_generalising_feedforward_is_fitted_pushed_saved_and_refined(context, tmp_path):
    path = str(tmp_path / 'learned.yaml')
    controller = Controller(context=context)
    ilc = Ilc(context=context, parameter_overrides=_overrides({'table_file': path}))
    executor = SingleThreadedExecutor(context=context)
    for node in (controller, ilc):
        executor.add_node(node)

    def learn(record):
        return _learn_pushed(executor, ilc, record)

    try:
        assert learn(_step_record(250_000.0, 'paper', 3.2e-4, 1.0)).action == 'updated'
        assert ilc.table_reference == 'paper'
        pressures = list(controller.get_parameter('general.pressures_pa').value)
        weights = np.array(controller.get_parameter('general.weights').value)
        assert pressures == [250_000.0] and weights.size == ilc.general.basis.size
        np.testing.assert_allclose(weights, ilc.general.weights[0])
        # A worse trial of the table's reference at that row: the fit stays.
        learn(_step_record(250_000.0, 'paper', 3.2e-4, 2.0, trial_id=2))
        np.testing.assert_array_equal(ilc.general.weights[0], weights)
        # A trial of another reference: the table is not learned from, the weights move.
        rows = ilc.learner.table.rows.copy()
        outcome = learn(_step_record(251_000.0, 'end_0.36mm', 3.6e-4, 1.0, trial_id=3))
        print('\n' + outcome.message)
        assert outcome.action == 'general_updated'
        np.testing.assert_array_equal(ilc.learner.table.rows, rows)
        refined = np.array(controller.get_parameter('general.weights').value)
        assert not np.allclose(refined, weights)
        # The row is fitted to both references' trials at once.
        assert ilc.general_learning.references_at(250_000.0) == ('paper', 'end_0.36mm')
        # The fit cache evicting that fit (other gains came and went) keeps the rows.
        ilc.fits.clear()
        assert learn(_step_record(250_000.0, 'end_0.28mm', 2.8e-4, 1.0, trial_id=4)).action \
            == 'general_updated'
        assert ilc.general_learning.references_at(250_000.0) == (
            'paper', 'end_0.36mm', 'end_0.28mm')
        refined = np.array(controller.get_parameter('general.weights').value)
        # ... and one far from every fitted row changes nothing.
        assert learn(_step_record(100_000.0, 'end_0.36mm', 3.6e-4, 1.0)).action == \
            'out_of_table'
        # The file holds both: a controller started from it has the same weights.
        text = open(path).read()
        assert 'general:' in text and 'weights:' in text
    finally:
        teardown_stack(executor, controller, ilc)
    rclpy_args = ['--ros-args', '--params-file', path]
    ctx = rclpy.Context()
    rclpy.init(args=rclpy_args, context=ctx)
    try:
        again = Controller(context=ctx)
        np.testing.assert_allclose(again.get_parameter('general.weights').value, refined)
        again.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def test_rows_of_a_references_own_are_learned_pushed_saved_and_resumed(context, tmp_path):
    """
    ``profile_rows``: a trial of another reference learns rows of that reference's own.

    From the part its rows added (none yet: zeros), by eq. (5) with the L of the record's
    gains, at the table's pressures above 0; pushed as the controller's
    ``profile_rows.*``, saved in the table file, resumed by a restarted ilc node; the
    generalising feedforward and the table do not move; ``max_profiles`` bounds them.
    """
    path = str(tmp_path / 'learned.yaml')
    controller = Controller(context=context)
    ilc = Ilc(context=context, parameter_overrides=_overrides({
        'table_file': path, 'profile_rows': True, 'max_profiles': 1}))
    executor = SingleThreadedExecutor(context=context)
    for node in (controller, ilc):
        executor.add_node(node)
    flow = 'flow_step(delay=0.02, duration=0.2, end=0.0008, rise_time=0.004, start=0.0001)'

    def learn(record):
        return _learn_pushed(executor, ilc, record)

    try:
        assert learn(_step_record(250_000.0, 'paper', 3.2e-4, 1.0)).action == 'updated'
        general, table = ilc.general, ilc.learner.table
        first = _step_record(251_000.0, flow, 3.6e-4, 1.0, trial_id=2)
        outcome = learn(first)
        print('\n' + outcome.message)
        assert outcome.action == 'updated' and outcome.row_index == 4
        assert outcome.message.startswith(f'rows of reference {flow}')
        assert ilc.general is general and ilc.learner.table is table
        rows = ilc.profile_learners[flow].table
        assert rows.pressures_pa.tolist() == list(ilc.learner.table.pressures_pa[1:])
        law = ilc.law(16_000.0, PidGains())
        learned = law.update(np.zeros(first.error.size), first.error)
        np.testing.assert_array_equal(rows.rows[4], learned)
        assert not np.any(np.delete(rows.rows, 4, axis=0))
        assert list(controller.get_parameter('profile_rows.references').value) == [flow]
        assert list(controller.get_parameter('profile_rows.samples').value) == [3200]
        np.testing.assert_array_equal(controller.get_parameter('profile_rows.rows').value,
                                      rows.rows.ravel())
        # The next trial ran with them: it learns from the part they added.
        second = _step_record(249_000.0, flow, 3.6e-4, 0.5, trial_id=3)
        second.profile_part = rows.interpolate(249_000.0)
        assert learn(second).action == 'updated'
        np.testing.assert_array_equal(ilc.profile_learners[flow].table.rows[4],
                                      law.update(second.profile_part, second.error))
        assert ilc.general is general and ilc.learner.table is table
        # A second reference is beyond max_profiles = 1: refused, with the reason.
        outcome = learn(_step_record(250_000.0, 'ramp(end=0.0003)', 3.0e-4, 1.0, trial_id=4))
        assert outcome.action == 'rejected' and 'max_profiles = 1' in outcome.message
        saved = ilc.profile_learners[flow].table
    finally:
        teardown_stack(executor, controller, ilc)
    from poppet_valve_ros.controllers.table_file import read_profile_rows
    np.testing.assert_array_equal(read_profile_rows(path, '/controller', 16_000.0)[flow].rows,
                                  saved.rows)
    # A controller started from the file has them; a restarted ilc node resumes them.
    ctx = rclpy.Context()
    rclpy.init(args=['--ros-args', '--params-file', path], context=ctx)
    try:
        again = Controller(context=ctx)
        assert list(again.get_parameter('profile_rows.references').value) == [flow]
        np.testing.assert_array_equal(again.get_parameter('profile_rows.rows').value,
                                      saved.rows.ravel())
        again.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    resumed = Ilc(context=context, parameter_overrides=_overrides({'table_file': path}))
    try:
        resumed.trial_callback(_messages.pack_trial(_record(250_000.0)))
        np.testing.assert_array_equal(resumed.profile_learners[flow].table.rows, saved.rows)
    finally:
        resumed.destroy_node()


def test_a_trial_message_carries_the_part_of_the_references_own_rows():
    record = _record(250_000.0)
    record.profile_part = np.linspace(0.0, 0.1, len(record.error))
    msg = _messages.pack_trial(record)
    assert msg.layout.dim[0].size == 7
    np.testing.assert_array_equal(_messages.unpack_trial(msg).profile_part, record.profile_part)
    assert _messages.unpack_trial(_messages.pack_trial(_record(250_000.0))).profile_part is None
