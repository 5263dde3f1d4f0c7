"""
The experiment through ROS and CAN: ROS-free pieces, MCAP, short runs, shutdown.

The short runs learn two table pressures (0.00 and 0.25 MPa, two ILC updates each) and
evaluate only the extra pressures 0.25 and 0.275 MPa (one trial per row), through the
whole stack: emulator, CAN, can_bridge, controller and the ilc node learning, at 2 kHz
lockstep. They check the ordering of the cases, not timing.
"""

import json
import math
import os
import signal
import subprocess
import sys

import numpy as np
from poppet_valve_ros.controllers.lookup_table import LookupTable
from poppet_valve_ros.experiment.offline import conditions_of
from poppet_valve_ros.experiment.offline import ExperimentConfig
from poppet_valve_ros.experiment.offline import feedforward_row
from poppet_valve_ros.experiment.recording import message_definition
from poppet_valve_ros.experiment.recording import McapRecorder
from poppet_valve_ros.experiment.recording import RecorderProcess
from poppet_valve_ros.experiment.recording import TOPICS
from poppet_valve_ros.experiment.ros_run import compare_rows
from poppet_valve_ros.experiment.ros_run import n_progress_steps
from poppet_valve_ros.experiment.ros_run import render_comparison
from poppet_valve_ros.experiment.stack import _ros_args
from poppet_valve_ros.launcher import ros_environment
import pytest

SHORT = ['--table-pressures', '0', '0.25', '--iterations', '2', '--eval-trials', '1',
         '--eval-pressures', '0.25', '0.275', '--eval-only', '--no-progress']
PER_TICK = ('/valve/state', '/valve/current_command', '/controller/reference')
#: Longest run of an experiment process [s]: a guard against a run that hangs, not a limit
#: of its speed (the runs here take 80-210 s, the longest on this 2-core machine with two
#: studies beside the suite); each test that runs one has a pytest-timeout above it.
RUN_TIMEOUT_S = 900.0


def _experiment(out, *extra):
    """Return the command line of a short experiment run into ``out``, no figures."""
    return [sys.executable, '-m', 'poppet_valve_ros.experiment.experiment', '--output', out,
            '--no-figures'] + list(extra) + SHORT


def _row(table, p, ff, rmse):
    return {'table': table, 'dp_init_mpa': p, 'ff': ff, 'case': None, 'rmse_mm': rmse,
            'paper_rmse_mm': None}


def test_compare_rows_flags_rows_beyond_15_percent():
    ros = {'rows': [_row('II', 0.25, 'none', 0.060), _row('II', 0.25, 'table', 0.0050),
                    _row('eval', 0.1, 'none', 0.04)], 'sample_rate_hz': 2000.0, 'seed': 1,
           'learning': {}}
    offline = {'rows': [_row('II', 0.25, 'none', 0.055), _row('II', 0.25, 'table', 0.0040)]}
    pairs = compare_rows(ros, offline)
    assert [p['flagged'] for p in pairs] == [False, True, False]
    assert pairs[1]['diff'] == pytest.approx(0.25)
    assert pairs[2]['offline_mm'] is None and pairs[2]['diff'] is None
    text = render_comparison(ros, offline, {'learning_s': 1.0}, 'embedded')
    assert '2 of 3 rows within 15 %' in text and 'II 0.250 table' in text
    assert 'learning 1.0 s' in text


def test_a_flow_row_is_compared_from_the_sensor_and_at_every_sample():
    def flow(rel, every):
        return dict(_row('references', 0.2, 'general', 0.002), reference='q', rmse_rel=rel,
                    rmse_rel_estimated=every)
    ros = {'rows': [flow(0.050, 0.031), _row('II', 0.25, 'table', 0.0050)],
           'sample_rate_hz': 2000.0, 'seed': 1, 'learning': {}}
    offline = {'rows': [flow(0.030, 0.030), _row('II', 0.25, 'table', 0.0050)]}
    pairs = compare_rows(ros, offline)
    assert [(p['metric'], p['flagged']) for p in pairs] == [
        ('rmse_rel', True), ('rmse_rel_estimated', False), ('rmse_mm', False)]
    text = render_comparison(ros, offline)
    assert ('2 of 3 rows within 15 % of the offline run (flow from the sensor 0 of 1, flow at '
            'every sample 1 of 1, position 1 of 1)') in text
    assert 'references q (flow RMSE / amplitude, every sample) | 0.200' in text


def test_a_flagged_row_is_judged_against_the_spread_of_its_trials():
    """Beyond 15 %, but within twice the standard error of the difference of the means."""
    def flow(trials, p=0.2):
        return dict(_row('references', p, 'general', 0.002), reference='q',
                    rmse_rel=float(np.mean(trials)), rmse_rel_trials=trials,
                    rmse_rel_estimated=0.03)
    ros = {'rows': [flow([0.010, 0.020, 0.030]), flow([0.0300, 0.0310, 0.0320], 0.1),
                    _row('II', 0.25, 'table', 0.0050)],
           'sample_rate_hz': 2000.0, 'seed': 1, 'learning': {}}
    offline = {'rows': [flow([0.013, 0.016, 0.019]), flow([0.0200, 0.0205, 0.0210], 0.1),
                        _row('II', 0.25, 'table', 0.0040)]}
    pairs = compare_rows(ros, offline)
    noisy, clear = pairs[0], pairs[2]
    assert noisy['flagged'] and clear['flagged']
    # 0.020 vs 0.016: SE sqrt(0.01^2/3 + 0.003^2/3) = 0.00603, 0.377 of 0.016; +25 % < 2 SE.
    assert noisy['noise'] == pytest.approx(math.sqrt(1e-4 / 3 + 9e-6 / 3) / 0.016)
    assert noisy['beyond_noise'] is False
    assert clear['beyond_noise'] is True                     # +51 %, SE 3 %
    # No trials (every sample here, and the position row): not judged.
    assert pairs[1]['noise'] is None and pairs[1]['beyond_noise'] is None
    assert pairs[4]['flagged'] and pairs[4]['beyond_noise'] is None
    text = render_comparison(ros, offline)
    assert ('Of the 2 flagged rows with their trials, 1 differ by more than twice the standard '
            'error of the difference of the two means') in text
    assert ': references q (flow RMSE / amplitude) 0.100 general.' in text


def test_the_offline_runs_range_over_seeds_beside_the_flag():
    """A row beyond 15 % of the offline run can lie within the offline runs' own spread."""
    def flow(rel, every, p=0.2):
        return dict(_row('references', p, 'general', 0.002), reference='q', rmse_rel=rel,
                    rmse_rel_estimated=every)
    ros = {'rows': [flow(0.050, 0.031), flow(0.047, 0.080, 0.1),
                    _row('II', 0.25, 'table', 0.0050)],
           'sample_rate_hz': 2000.0, 'seed': 1, 'learning': {}}
    offline = {'rows': [flow(0.030, 0.030), flow(0.040, 0.040, 0.1),
                        _row('II', 0.25, 'table', 0.0050)]}
    others = [{'seed': 2, 'rows': [flow(0.044, 0.029), flow(0.041, 0.050, 0.1)]},
              {'seed': 3, 'rows': [flow(0.036, 0.033), flow(0.039, 0.045, 0.1),
                                   _row('II', 0.25, 'table', 0.0047)]}]
    pairs = compare_rows(ros, offline, others=others)
    assert [(p['metric'], p['flagged'], p['within_range']) for p in pairs] == [
        ('rmse_rel', True, True),                # 0.050 <= 0.044 x 1.15
        ('rmse_rel_estimated', False, True),
        ('rmse_rel', True, True),
        ('rmse_rel_estimated', True, False),     # 0.080 > 0.050 x 1.15
        ('rmse_mm', False, None)]                # seed 2 lacks the row: no range
    assert pairs[0]['offline_range'] == [0.030, 0.044]
    assert pairs[4]['offline_range'] is None
    assert all(p['offline_range'] is None for p in compare_rows(ros, offline))
    text = render_comparison(ros, offline, others=others)
    assert '| offline, seeds 1, 2, 3 [mm] |' in text
    assert '| 0.0300 to 0.0440 |' in text
    assert ('Over the offline runs at seeds 1, 2, 3: 3 of 4 rows through ROS within their '
            'range widened by 15 % either side') in text
    assert ('(flow from the sensor 2 of 2, flow at every sample 1 of 2); of the 3 rows '
            'flagged above, 1 beyond it: references q (flow RMSE / amplitude, every sample) '
            '0.100 general.') in text
    assert ('The offline runs at seeds 2, 3 against the one at seed 1: 2 of 4 and 4 of 5 '
            'rows within 15 % (the run through ROS: 2 of 5).') in text
    assert 'Over the offline runs' not in render_comparison(ros, offline)


def test_feedforward_rows_of_each_mode():
    rows = np.vstack([np.full(4, 0.1), np.full(4, 0.3)])
    table = LookupTable([0.0, 0.2e6], rows, 2000.0)
    assert np.array_equal(feedforward_row('none', table), np.zeros(4))
    assert np.allclose(feedforward_row('ilc_no_air', table), 0.1)
    assert np.allclose(feedforward_row('row_0.100', table), 0.2)   # eq. (6) midpoint
    assert feedforward_row('interpolated', table) is None
    with pytest.raises(Exception, match='unknown feedforward'):
        feedforward_row('bogus', table)


def test_conditions_and_progress_steps():
    config = ExperimentConfig(table_pressures_mpa=(0.0, 0.25), iterations=2, eval_trials=1,
                              eval_pressures_mpa=(0.25, 0.275), paper_tables=False)
    assert [(c.dp_init_mpa, c.ff) for c in conditions_of(config)][:3] == [
        (0.25, 'none'), (0.25, 'ilc_no_air'), (0.25, 'interpolated')]
    assert n_progress_steps(config) == 2 * 3 + 6
    assert len(conditions_of(ExperimentConfig())) == 12


def test_progress_steps_are_the_callbacks_of_a_run():
    """The progress bar's total is what a run reports: every trial learned, every row once."""
    from poppet_valve_ros.experiment.offline import run_offline
    config = ExperimentConfig(table_pressures_mpa=(0.0,), iterations=1, eval_trials=2,
                              eval_pressures_mpa=(0.25,), paper_tables=False,
                              sample_rate_hz=2000.0)
    calls = []
    run_offline(config, lambda phase, j, rmse, outcome: calls.append(phase))
    print(calls)
    assert len(calls) == n_progress_steps(config)
    assert sum(phase.startswith('eval') for phase in calls) == len(conditions_of(config))


def test_ros_args_of_node_parameters():
    args = _ros_args({'sample_rate_hz': 2000.0, 'table.pressures_pa': [0.0, 2.5e5],
                      'learning_enabled': False})
    assert args[:3] == ['--ros-args', '--log-level', 'warn']
    assert 'table.pressures_pa:=[0.0,250000.0]' in args and 'learning_enabled:=false' in args


def test_message_definitions_carry_their_dependencies():
    text = message_definition('sensor_msgs/msg/JointState')
    assert 'MSG: std_msgs/Header' in text and 'MSG: builtin_interfaces/Time' in text
    text = message_definition('std_msgs/msg/Float64MultiArray')
    assert 'MSG: std_msgs/MultiArrayLayout' in text
    assert 'MSG: std_msgs/MultiArrayDimension' in text


@pytest.mark.ros
def test_mcap_raw_messages_decode_with_mcap_ros2_reader(tmp_path):
    """What the recorder writes (raw CDR on ros2msg schemas) decodes as Foxglove does."""
    pytest.importorskip('rclpy')
    from mcap_ros2.reader import read_ros2_messages
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    from std_msgs.msg import MultiArrayDimension
    state = JointState(name=['poppet'], position=[1.5e-4], effort=[0.25])
    state.header.stamp.sec = 7
    trial = Float64MultiArray(data=[1.0, 2.0, 3.0])
    trial.layout.dim = [MultiArrayDimension(label='samples', size=3, stride=3)]
    path = str(tmp_path / 'run.mcap')
    recorder = McapRecorder(path, TOPICS)
    recorder.write('valve/state', serialize_message(state))
    recorder.write('controller/trial', serialize_message(trial))
    recorder.close()
    got = {m.channel.topic: m.ros_msg for m in read_ros2_messages(path)}
    assert got['/valve/state'].position == [1.5e-4] and got['/valve/state'].name == ['poppet']
    assert got['/valve/state'].header.stamp.sec == 7
    assert list(got['/controller/trial'].data) == [1.0, 2.0, 3.0]
    assert got['/controller/trial'].layout.dim[0].label == 'samples'


@pytest.mark.ros
def test_recorder_gets_trials_published_before_it_matched(ros, tmp_path):
    """A record the controller published before the recorder's reader matched is recorded."""
    import time
    import rclpy
    from mcap_ros2.reader import read_ros2_messages
    from poppet_valve_ros.nodes.controller import Controller
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile
    from std_msgs.msg import Float64MultiArray
    controller, probe = Controller(), rclpy.create_node('probe')
    executor = SingleThreadedExecutor()
    for node in (controller, probe):
        executor.add_node(node)
    recorder = RecorderProcess(str(tmp_path / 'run.mcap'))
    try:
        deadline = time.monotonic() + 30.0
        while not probe.get_publishers_info_by_topic('/controller/trial'):
            assert time.monotonic() < deadline, 'the controller\'s trial publisher not seen'
            executor.spin_once(timeout_sec=0.05)
        # The controller's own publisher's durability and reliability, as the graph has them.
        offered = probe.get_publishers_info_by_topic('/controller/trial')[0].qos_profile
        publisher = probe.create_publisher(
            Float64MultiArray, 'controller/trial',
            QoSProfile(depth=10, reliability=offered.reliability, durability=offered.durability))
        for k in range(3):
            publisher.publish(Float64MultiArray(data=[float(k)]))
        assert recorder.start()         # only now: nothing of it matched before
        assert recorder.wait_for_trials(3), recorder.trials
        publisher.publish(Float64MultiArray(data=[3.0]))
        assert recorder.wait_for_trials(4), recorder.trials
    finally:
        counts = recorder.stop()
        executor.shutdown()
        probe.destroy_node()
        controller.destroy_node()
    assert counts['controller/trial'] == 4, counts
    got = [list(m.ros_msg.data) for m in read_ros2_messages(str(tmp_path / 'run.mcap'))
           if m.channel.topic == '/controller/trial']
    assert got == [[0.0], [1.0], [2.0], [3.0]]


def _process_logs(out, lines=12):
    """
    Return the last ``lines`` lines of each process's log in ``out`` (for a failure).

    Fast DDS's complaints about shared memory (a read-only /dev/shm here) are left out.
    """
    text = []
    for name in ('valve_sim', 'can_bridge', 'controller', 'ilc'):
        try:
            with open(os.path.join(out, f'{name}.log'), errors='replace') as stream:
                kept = [line for line in stream if 'RTPS_' not in line]
        except OSError as exc:
            kept = [f'({exc})\n']
        text.append(f'\n--- {name}.log, last {lines} lines\n' + ''.join(kept[-lines:]))
    return ''.join(text)


def _check_short_run(out, rate=2000.0, per_tick=PER_TICK):
    """Check the ordering of the cases and the outputs of a short run in ``out``."""
    with open(os.path.join(out, 'results.json')) as stream:
        results = json.load(stream)
    assert results['completed'] and results['rate'] == rate and results['transport']
    curves = results['learning']
    assert set(curves) == {'0.000', '0.250'}
    for key, curve in curves.items():
        assert len(curve) == 3
        assert curve[-1] < 0.5 * curve[0], (key, curve)   # the ilc node learned
    rmse = {(r['dp_init_mpa'], r['ff']): r['rmse_mm'] for r in results['rows']
            if r['table'] != 'references'}
    for p in (0.25, 0.275):
        assert rmse[(p, 'interpolated')] < 0.5 * rmse[(p, 'none')], rmse
        assert rmse[(p, 'interpolated')] < rmse[(p, 'ilc_no_air')], rmse
    assert results['offline']['rows'] and len(results['comparison']) == len(results['rows'])
    from mcap.reader import make_reader
    with open(os.path.join(out, 'run.mcap'), 'rb') as stream:
        summary = make_reader(stream).get_summary()
    counts = {summary.channels[c].topic: n
              for c, n in summary.statistics.channel_message_counts.items()}
    for topic in per_tick + ('/controller/trial', '/supply/pressure'):
        assert counts.get(topic, 0) > 0, counts
    assert counts['/controller/trial'] >= 3 * 2 + 6
    with open(os.path.join(out, 'report.md')) as stream:
        assert 'Through ROS beside the offline run' in stream.read()
    return results


@pytest.mark.timeout(RUN_TIMEOUT_S + 60.0)
@pytest.mark.ros
@pytest.mark.slow
def test_short_embedded_run_orders_the_cases(tmp_path):
    """
    Whole stack in one process over virtual: ILC learns, interpolation beats none.

    And a reference the table never learned, set on the controller through its
    parameters, on the generalising feedforward the ilc node fitted: far below feedback
    alone at both table pressures, beside the offline run's rows; and the table grown by
    the ilc node beyond its end.
    """
    out = str(tmp_path / 'ros')
    refs = tmp_path / 'refs.yaml'
    refs.write_text('- {name: end_0.36mm, type: step, start: 4.0e-5, end: 3.6e-4, '
                    'rise_time: 4.0e-3}\n')
    proc = subprocess.run(_experiment(out, '--references', str(refs), '--grow-pressures',
                                      '0.3', '--training-iterations', '0',
                                      '--offline-seeds', '2'),
                          env=ros_environment(),
                          capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert 'benchmark: startup' in proc.stderr
    assert 'CAN bus state gone' not in proc.stderr   # the stack closed the bus itself
    results = _check_short_run(out)
    assert results['interface'] == 'virtual'
    pairs = {(p['dp_init_mpa'], p['ff']): p for p in results['comparison']
             if p['table'] == 'references'}
    print('\n' + '\n'.join('end_0.36mm %.3f MPa %s: ROS %.5f mm, offline %.5f mm (%+.0f %%)'
                           % (p, ff, r['ros_mm'], r['offline_mm'], 100 * r['diff'])
                           for (p, ff), r in sorted(pairs.items())))
    assert set(pairs) == {(p, ff) for p in (0.0, 0.25, 0.275) for ff in ('none', 'general')}
    for p in (0.0, 0.25, 0.275):
        assert pairs[(p, 'general')]['ros_mm'] < 0.3 * pairs[(p, 'none')]['ros_mm'], pairs
        assert pairs[(p, 'general')]['offline_mm'] is not None
    # Beyond the table (0.30 MPa, the table ends at 0.25): the ilc node adds a row there
    # after the second trial and learns it.
    # The offline run at seed 2 beside the one at seed 1: every row has its range.
    assert [o['seed'] for o in results['offline_seeds']] == [2]
    assert len(results['offline_seeds'][0]['rows']) == len(results['offline']['rows'])
    for p in results['comparison']:
        low, high = p['offline_range']
        assert low <= p['offline_mm'] <= high and isinstance(p['within_range'], bool), p
    assert results['offline_seeds'][0]['rows'] != results['offline']['rows']
    with open(os.path.join(out, 'report.md')) as stream:
        assert 'Over the offline runs at seeds 1, 2:' in stream.read()
    growth = results['growth']['0.300']
    print('0.300 MPa, the table growing:', ' '.join('%.4f' % v for v in growth['rmse_mm']))
    assert growth['grown_at_trial'] == 1 and len(growth['rmse_mm']) == 8
    assert growth['rmse_mm'][-1] < 0.5 * growth['rmse_mm'][0]


def _references_run(tmp_path, references, iterations, training_iterations, *extra):
    """
    Run a short experiment through ROS on one reference file; return (process, results).

    Table at 0 and 0.25 MPa, one trial per evaluated row, 0.25 MPa evaluated; ``extra``
    arguments go to ``experiment`` too.
    """
    out = str(tmp_path / 'ros')
    refs = tmp_path / 'refs.yaml'
    refs.write_text(references + '\n')
    cmd = [sys.executable, '-m', 'poppet_valve_ros.experiment.experiment', '--output', out,
           '--no-figures', '--no-record', '--table-pressures', '0', '0.25', '--iterations',
           str(iterations), '--eval-trials', '1', '--eval-pressures', '0.25', '--eval-only',
           '--no-progress', '--references', str(refs), '--training-iterations',
           str(training_iterations), *extra]
    proc = subprocess.run(cmd, env=ros_environment(), capture_output=True, text=True,
                          timeout=RUN_TIMEOUT_S)
    assert proc.returncode == 0, proc.stderr[-3000:]
    with open(os.path.join(out, 'results.json')) as stream:
        return proc, json.load(stream)


def _flow_up_run(tmp_path, *extra):
    """
    Run a flow ramp at 0.25 MPa through ROS (``_references_run``, one learned row of its own).

    Returns (process, results, its comparison rows by (pressure, mode, metric)), printed and
    checked to be each mode by the readings and at every sample.
    """
    proc, results = _references_run(tmp_path, '- {name: flow_up, type: flow_ramp, start: '
                                    '1.0e-4, end: 5.0e-4, ramp_time: 0.03, delay: 0.02, '
                                    'duration: 0.2}', 1, 0, '--flow-row-trials', '1', *extra)
    flows = {(p['dp_init_mpa'], p['ff'], p['metric']): p for p in results['comparison']
             if p['reference'] == 'flow_up'}
    print('\n' + '\n'.join('flow_up %.3f MPa %s %s: ROS %.4f, offline %.4f (%+.0f %%)'
                           % (p, ff, m, r['ros_mm'], r['offline_mm'], 100 * r['diff'])
                           for (p, ff, m), r in sorted(flows.items())))
    assert set(flows) == {(0.25, ff, m) for ff in ('none', 'general')
                          for m in ('rmse_rel', 'rmse_rel_estimated')}
    return proc, results, flows


@pytest.mark.timeout(RUN_TIMEOUT_S + 60.0)
@pytest.mark.ros
@pytest.mark.slow
def test_the_generalising_feedforward_trained_through_the_ilc_node(tmp_path):
    """
    Training references through ROS: the ilc node fits every reference's trial at its row.

    One round of the training references at each table pressure, each run by the
    controller with ``feedforward: general`` and learned by the ilc node, then a
    reference none of them is: its rows beside the offline run's, which trains the same.
    """
    proc, results = _references_run(tmp_path, '- {name: end_0.28mm, type: step, start: '
                                    '4.0e-5, end: 2.8e-4, rise_time: 4.0e-3}', 2, 1)
    training = results['training']
    print(f"\ntraining through ROS: {training['trials']} trials; RMSE [mm] "
          + '; '.join(f'{name} ' + ', '.join(f'{p} {v[0]:.4f}' for p, v in curves.items())
                      for name, curves in training['rmse_mm'].items()))
    assert training['trials'] == 2 * len(training['references']) >= 8
    # The bench waits for the ilc node's push after each training trial: the node took
    # every one into its fit (a trial it refused pushes nothing, and the bench warns).
    assert 'no push from the ilc node' not in proc.stderr, proc.stderr[-3000:]
    assert training['rmse_mm'].keys() == set(training['references'])
    pairs = {(p['dp_init_mpa'], p['ff']): p for p in results['comparison']
             if p['reference'] == 'end_0.28mm'}
    print('\n'.join('end_0.28mm %.3f MPa %s: ROS %.5f mm, offline %.5f mm (%+.0f %%)'
                    % (p, ff, r['ros_mm'], r['offline_mm'], 100 * r['diff'])
                    for (p, ff), r in sorted(pairs.items())))
    assert set(pairs) == {(p, ff) for p in (0.0, 0.25) for ff in ('none', 'general')}
    for p in (0.0, 0.25):
        assert pairs[(p, 'general')]['ros_mm'] < 0.3 * pairs[(p, 'none')]['ros_mm'], pairs
    assert results['offline']['training']['trials'] == training['trials']


@pytest.mark.timeout(RUN_TIMEOUT_S + 60.0)
@pytest.mark.ros
@pytest.mark.slow
def test_a_mass_flow_profile_through_ros(tmp_path):
    """
    A mass-flow profile through ROS: identified, followed, compared with the offline run.

    The flow characteristic identified through ROS (a staircase up and one down at
    0.25 MPa, the table's only pressure above 0), the profile followed by the controller at
    0.25 MPa, the sensor's readings in the controller's trial records, compared with the offline
    run by their flow RMSE. Before the evaluation, three trials of the profile at 0.25 MPa
    refine the generalising feedforward: the ilc node takes each into the row's fit and
    pushes the weights; then one learns the profile's own row there (the ilc node's
    ``profile_rows``), which the evaluation runs with. (One: without the air force, which
    one pressure leaves undetermined, the loop holding this opening at 0.25 MPa rings at
    some 13 Hz, which a second update only feeds, offline as through ROS.)
    """
    # Each row compared by the sensor's readings and by the flow at every sample.
    proc, results, flows = _flow_up_run(tmp_path)
    assert all(r['ros_mm'] > 0.0 and r['offline_mm'] > 0.0 for r in flows.values())
    assert results['flow']['trials'] == 2 and results['flow']['plateaus'] >= 10
    learning = results['flow']['learning']
    print('learning trials through ROS [mm]:', learning['rmse_mm'])
    assert learning['trials'] == 3 and list(learning['rmse_mm']['flow_up']) == ['0.250']
    assert 'no push from the ilc node' not in proc.stderr, proc.stderr[-3000:]
    assert results['offline']['flow']['learning']['trials'] == 3
    rows = results['flow']['rows']
    print('own rows\' trials through ROS / offline [mm]:', rows['rmse_mm'],
          results['offline']['flow']['rows']['rmse_mm'])
    assert rows['trials'] == 1 and list(rows['rmse_mm']['flow_up']) == ['0.250']
    assert results['offline']['flow']['rows']['trials'] == 1
    # The ilc node learned the row as the profile's own and pushed it to the controller,
    # which holds it under the profile's name, of the size of the offline run's (one
    # update, L e of a trial whose error is of the same size).
    peak, offline_peak = rows['peak_a']['flow_up'], \
        results['offline']['flow']['rows']['peak_a']['flow_up']
    print(f'its largest current through ROS {peak:.4f} A, offline {offline_peak:.4f} A')
    assert 0.2 * offline_peak < peak < 5.0 * offline_peak and offline_peak > 1e-3
    assert results['flow']['extra_trials'] == results['offline']['flow']['extra_trials']
    # One pressure leaves the air force undetermined: no stiffness compensation, and why.
    assert results['flow']['air_force'] is None
    assert 'undetermined' in results['flow']['air_force_error']
    rows = [r for r in results['rows'] if r.get('reference') == 'flow_up']
    assert len(rows) == 2 and all(r['estimate_rel'] > 0.0 for r in rows), rows
    assert all(r['rmse_rel_estimated'] > 0.0 and r['overshoot_rel_estimated'] >= 0.0
               for r in rows)
    assert all(r['stiffness_compensation'] == 0.0 for r in rows)
    with open(tmp_path / 'ros' / 'report.md') as stream:
        assert '## Mass-flow profiles' in stream.read()


@pytest.mark.timeout(RUN_TIMEOUT_S + 60.0)
@pytest.mark.ros
@pytest.mark.slow
def test_a_mass_flow_profile_through_ros_in_valve_loop_mode(tmp_path):
    """
    A mass-flow profile in valve-loop mode: identified and followed by the valve's loop.

    As above, with the valve running every trial at 16 kHz from the programs the
    controller downloads: the staircase's log brings the flow readings the
    identification fits, the profile's programs carry its reference at the pressure
    trace of the trial before, and the ilc node learns the profile's own row from the
    logs (the record's part of the row, as the controller kept it with the program).
    """
    proc, results, _ = _flow_up_run(tmp_path, '--loop', 'valve')
    assert '[ERROR]' not in proc.stderr, proc.stderr[-3000:]
    assert 'valve-loop mode' in results['transport'] and results['sample_rate_hz'] == 16000.0
    # The identification had the valve's flow readings: steady plateaus to fit.
    assert results['flow']['trials'] == 2 and results['flow']['plateaus'] >= 10
    assert results['flow']['learning']['trials'] == 3
    rows = results['flow']['rows']
    assert rows['trials'] == 1 and list(rows['rmse_mm']['flow_up']) == ['0.250']
    peak, offline_peak = rows['peak_a']['flow_up'], \
        results['offline']['flow']['rows']['peak_a']['flow_up']
    print(f'own row: its largest current through ROS {peak:.4f} A, offline '
          f'{offline_peak:.4f} A')
    assert 0.2 * offline_peak < peak < 5.0 * offline_peak and offline_peak > 1e-3
    evaluated = [r for r in results['rows'] if r.get('reference') == 'flow_up']
    assert len(evaluated) == 2, evaluated
    # The readings came back in the logs: the flow is judged from them and at every sample.
    assert all(r['rmse_rel'] > 0.0 and r['estimate_rel'] > 0.0
               and r['rmse_rel_estimated'] > 0.0 for r in evaluated), evaluated
    # The logs carry every tick's reading, and the offline run beside it keeps as many.
    assert results['flow']['flow_period_s'] == results['offline']['flow']['flow_period_s'] \
        == 1.0 / 16_000.0


@pytest.mark.timeout(RUN_TIMEOUT_S + 60.0)
@pytest.mark.ros
@pytest.mark.slow
def test_short_embedded_run_in_valve_loop_mode(tmp_path):
    """The valve closes the loop at 16 kHz; the nodes move programs and logs over ISO-TP."""
    out = str(tmp_path / 'ros')
    proc = subprocess.run(_experiment(out, '--loop', 'valve'), env=ros_environment(),
                          capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert '[ERROR]' not in proc.stderr and '[WARN]' not in proc.stderr, proc.stderr[-3000:]
    results = _check_short_run(out, rate=16_000.0, per_tick=('/valve/state',))
    assert 'valve-loop mode' in results['transport']
    for row in results['comparison']:     # no learned row: the trial is the offline one
        if row['ff'] == 'none':
            assert abs(row['diff']) < 0.02, row
    print('\n' + '\n'.join('%s %.3f %s: ROS %.5f mm, offline %.5f mm' % (
        r['table'], r['dp_init_mpa'], r['ff'], r['ros_mm'], r['offline_mm'])
        for r in results['comparison']))


def _run_script(script, timeout=240):
    """Run ``script`` in a Python process of its own (ROS environment); print its output."""
    proc = subprocess.run([sys.executable, '-c', script], env=ros_environment(),
                          capture_output=True, text=True, timeout=timeout)
    print(proc.stdout, proc.stderr[-3000:])
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


#: Opens the embedded stack, runs one trial and closes it: a normal shutdown.
_OPEN_AND_CLOSE = """
from poppet_valve_ros.experiment.offline import ExperimentConfig
from poppet_valve_ros.experiment.stack import EmbeddedStack
config = ExperimentConfig(table_pressures_mpa=(0.0,), iterations=1, eval_trials=1,
                          paper_tables=False, sample_rate_hz=2000.0)
with EmbeddedStack(config) as stack:
    print('RMSE', stack.bench.run_trial().rmse_mm, flush=True)
print('CLOSED', flush=True)
"""


@pytest.mark.ros
def test_normal_shutdown_of_the_embedded_stack_warns_nothing():
    """Closing the stack (the end of every run) logs no warning: no bus gone, no valve lost."""
    proc = _run_script(_OPEN_AND_CLOSE)
    assert 'RMSE' in proc.stdout and 'CLOSED' in proc.stdout
    # The nodes log at WARN and above during a run (EmbeddedStack.open).
    assert '[WARN]' not in proc.stderr and '[ERROR]' not in proc.stderr, proc.stderr


#: The embedded stack with a trial that cannot start soon (a hold of 60 s of valve time),
#: the bridge's parameters updated with BRIDGE, and the run's max_wait (valve time) MAX_WAIT.
_LONG_HOLD = """
import time
from poppet_valve_ros.errors import ValveTimeoutError
from poppet_valve_ros.experiment import stack as stack_mod
from poppet_valve_ros.experiment.offline import ExperimentConfig
base = stack_mod._node_parameters


def long_hold(config, loop='host'):
    controller, ilc, bridge = base(config, loop)
    controller['hold_time'] = 60.0
    bridge.update(BRIDGE)
    return controller, ilc, bridge


stack_mod._node_parameters = long_hold
config = ExperimentConfig(table_pressures_mpa=(0.0,), iterations=1, eval_trials=1,
                          paper_tables=False, sample_rate_hz=2000.0, max_wait=MAX_WAIT)
"""

#: The trial pending, the valve's heartbeat stops: the controller latches its safe state
#: (valve lost).
_SAFE_WHILE_PENDING = "BRIDGE, MAX_WAIT = {}, 20.0" + _LONG_HOLD + """
with stack_mod.EmbeddedStack(config) as stack:
    bench = stack.bench
    call = bench.call

    def call_then_silence(client, request, what):
        response = call(client, request, what)
        if what == 'start_trial':
            print('START', response.success, response.message, flush=True)
            stack.firmware.heartbeats_enabled = False
        return response

    bench.call = call_then_silence
    start = time.monotonic()
    try:
        bench.run_trial()
        print('RECORD', flush=True)
    except stack_mod.StackError as exc:
        print('RAISED after %.1f s (timeout %.0f s): %s' % (time.monotonic() - start,
                                                          bench.timeout, exc), flush=True)
"""

#: The wait for the pending trial's record ends after max_wait of valve time; then the
#: valve's ticks stop (its loop, heartbeat and watchdog go on; watchdog and valve-lost limits
#: of 60 s): the wait ends on the stall.
_TICK_BOUNDS = "BRIDGE, MAX_WAIT = {'valve_lost_timeout': 60.0}, 2.0" + _LONG_HOLD + """
stack_mod.STALL_S = 3.0
stack_mod.EXPERIMENT_WATCHDOG_S = 60.0
with stack_mod.EmbeddedStack(config) as stack:
    for case in ('budget', 'stall'):
        if case == 'stall':     # the lockstep service no longer advances
            stack.firmware._lockstep_service = lambda now: now + 0.01
        start = time.monotonic()
        try:
            stack.bench.run_trial()
            print(case.upper(), 'RECORD', flush=True)
        except ValveTimeoutError as exc:
            print(case.upper(), 'RAISED after %.1f s: %s' % (time.monotonic() - start, exc),
                  flush=True)
"""


@pytest.mark.ros
def test_the_driver_waits_in_the_valve_ticks():
    """A trial wait ends after its budget of valve time, or when the ticks stand still."""
    proc = _run_script(_TICK_BOUNDS)
    assert 'BUDGET RAISED' in proc.stdout and 'not within 4000 ticks' in proc.stdout, \
        proc.stdout
    assert 'STALL RAISED' in proc.stdout and 'stood still for' in proc.stdout, proc.stdout


@pytest.mark.ros
def test_a_safe_state_latched_while_a_trial_is_pending_ends_the_wait():
    """The driver stops waiting for a record that will never come, and says why."""
    proc = _run_script(_SAFE_WHILE_PENDING)
    assert 'START True' in proc.stdout, proc.stdout
    assert 'RAISED' in proc.stdout and 'while a trial was pending' in proc.stdout, proc.stdout
    assert 'safe state latched: valve lost' in proc.stderr


@pytest.mark.timeout(RUN_TIMEOUT_S + 60.0)
@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.netns
def test_short_run_across_processes_over_udp_multicast(netns, tmp_path):
    """Each part its own process over udp_multicast, inside the test's namespace."""
    out = str(tmp_path / 'ros')
    proc = netns.popen(_experiment(out, '--interface', 'udp_multicast'), env=ros_environment(),
                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _, err = proc.communicate(timeout=RUN_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err[-3000:] + _process_logs(out)
    results = _check_short_run(out)
    assert results['interface'] == 'udp_multicast' and 'processes' in results['transport']
    for name in ('valve_sim', 'can_bridge', 'controller', 'ilc'):
        assert os.path.exists(os.path.join(out, f'{name}.log'))


@pytest.mark.ros
@pytest.mark.slow
def test_ctrl_c_stops_cleanly_and_keeps_what_finished(tmp_path):
    """SIGINT during learning: exit 130, results marked incomplete, finished trials kept."""
    out = str(tmp_path / 'ros')
    proc = subprocess.Popen(_experiment(out, '--no-record'), env=ros_environment(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        learned = 0
        for line in proc.stderr:           # progress lines: 'learn 0.000 MPa #k ...'
            if line.startswith('learn'):
                learned += 1
                if learned == 2:
                    proc.send_signal(signal.SIGINT)
                    break
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert learned == 2
    assert proc.returncode == 130, err[-2000:]
    with open(os.path.join(out, 'results.json')) as stream:
        results = json.load(stream)
    assert results['completed'] is False
    assert len(results['learning']['0.000']) >= 2
    assert os.path.exists(os.path.join(out, 'report.md'))
