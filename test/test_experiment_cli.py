"""The ``experiment`` command end to end: offline run, outputs, bad arguments."""

import json
import os
import subprocess
import sys

import pytest

ROW_KEYS = {'table', 'dp_init_mpa', 'ff', 'case', 'rmse_mm', 'paper_rmse_mm'}
REFERENCE_KEYS = {'table', 'reference', 'dp_init_mpa', 'ff', 'rmse_mm'}


def run_experiment(*args, timeout=300):
    """Run ``python -m poppet_valve_ros.experiment.experiment ARGS``; return the process."""
    return subprocess.run([sys.executable, '-m', 'poppet_valve_ros.experiment.experiment',
                           *args], capture_output=True, text=True, timeout=timeout)


def png(path):
    """Assert that ``path`` is a PNG with something drawn in it."""
    data = path.read_bytes()
    assert data[:8] == b'\x89PNG\r\n\x1a\n' and len(data) > 10_000, path.name


def offline_run(tmp_path, refs_text, *args):
    """
    Run ``experiment --offline`` with a references file of ``refs_text`` and ``args``.

    Two updates per row and one evaluation trial; asserts it succeeded and the stderr has
    no matplotlib warning about empty legends (the panels of runs not made). Returns
    ``(output folder, results.json, report.md's text)``.
    """
    out = tmp_path / 'run'
    refs = tmp_path / 'refs.yaml'
    refs.write_text(refs_text)
    proc = run_experiment('--offline', '--output', str(out), '--iterations', '2',
                          '--eval-trials', '1', '--seed', '3', '--references', str(refs),
                          *args)
    print(proc.stderr[-600:])
    assert proc.returncode == 0, proc.stderr
    assert 'No artists with labels' not in proc.stderr
    return (out, json.loads((out / 'results.json').read_text()),
            (out / 'report.md').read_text())


# The whole run takes some 12 minutes; these two runs cover its parts with fewer pressures
# and trials (each pressure change waits some 2 s of simulated time for the tank to settle,
# which sets most of their run time).
@pytest.mark.slow
def test_offline_run_writes_results_report_and_figures(tmp_path):
    """The tables, a reference never learned, its own floors: four table pressures."""
    out, results, report = offline_run(
        tmp_path, '- {name: ramp_6ms, type: ramp, start: 4.0e-5, end: 3.0e-4, '
        'ramp_time: 6.0e-3}\n', '--eval-pressures', '0.125',
        '--table-pressures', '0', '0.1', '0.2', '0.3', '--reference-floors', '--grow-pressures')
    assert results['sample_rate_hz'] == 16_000.0
    assert set(results['learning']) == {'0.000', '0.100', '0.200', '0.300'}
    assert all(len(curve) == 3 for curve in results['learning'].values())
    tables = [r['table'] for r in results['rows']]
    assert tables.count('II') == 7 and tables.count('III') == 5 and tables.count('eval') == 3
    for row in results['rows']:
        assert (REFERENCE_KEYS if row['table'] == 'references' else ROW_KEYS) <= set(row)
        assert row['rmse_mm'] > 0.0
    # The reference of the file at the 4 table pressures, 0.125 and 0.275 MPa, both ways.
    refs = [(r['reference'], r['dp_init_mpa'], r['ff']) for r in results['rows']
            if r['table'] == 'references' and r['ff'] != 'specific']
    assert len(refs) == len(set(refs)) == 6 * 2
    assert {name for name, _, _ in refs} == {'ramp_6ms'}
    assert {p for _, p, _ in refs} == {0.0, 0.1, 0.125, 0.2, 0.275, 0.3}
    # --reference-floors: a row learned on the reference alone at each table pressure.
    own = [r for r in results['rows'] if r['ff'] == 'specific']
    assert sorted(r['dp_init_mpa'] for r in own) == [0.0, 0.1, 0.2, 0.3]
    assert all(len(r['rmse_trials_mm']) == 3 for r in own)
    # No mass-flow profile in the file, no pressure to grow the table at.
    assert not [r for r in results['rows'] if 'rmse_rel' in r]
    assert not results.get('growth')
    assert '0.0546' in report and 'Table III' in report and '## Targets' in report
    assert '| ramp_6ms | 0.275 |' in report and 'ramp_6ms (never learned)' in report
    for name in ('fig3.png', 'fig6.png', 'fig7.png', 'fig9.png', 'fig_references.png'):
        png(out / name)
    assert not (out / 'fig_flow.png').exists()
    assert not [f for f in os.listdir(out) if f.startswith('.tmp-')]


@pytest.mark.slow
def test_offline_run_tracks_a_flow_profile_and_grows_the_table(tmp_path):
    """A mass-flow profile and the table grown beyond its end: three table pressures."""
    out, results, report = offline_run(
        tmp_path, '- {name: flow_up, type: flow_ramp, start: 1.0e-4, end: 5.0e-4, '
        'ramp_time: 0.03, delay: 0.02, duration: 0.2}\n', '--eval-only',
        '--eval-pressures', '0.15', '--table-pressures', '0.1', '0.2', '0.3',
        '--flow-learning-trials', '1')
    assert set(results['learning']) == {'0.100', '0.200', '0.300'}
    # --eval-only: no Table II or III, and no position reference in the file.
    assert {r['table'] for r in results['rows']} == {'eval', 'references'}
    # The mass-flow profile at every evaluated pressure, both ways, after an
    # identification of the flow characteristic at the three table pressures.
    flows = [r for r in results['rows'] if r['table'] == 'references']
    assert all('rmse_rel' in r for r in flows)
    assert {(r['dp_init_mpa'], r['ff']) for r in flows} == {
        (p, ff) for p in (0.1, 0.15, 0.2, 0.3) for ff in ('none', 'general')}
    assert all(r['reference'] == 'flow_up' and r['rmse_rel'] > 0.0 and r['overshoot_rel'] >= 0
               and 0.0 < r['estimate_rel'] < 1.0 and r['rmse_rel_estimated'] > 0.0
               and r['overshoot_rel_estimated'] >= 0.0 for r in flows)
    flow = results['flow']
    # 1 trial of the profile at each of the three pressures refined the feedforward first.
    assert flow['learning_trials'] == flow['learning']['trials'] == 3 * 1
    assert sorted(flow['learning']['rmse_mm']['flow_up']) == ['0.100', '0.200', '0.300']
    # By default then 6 trials at each of them learn the profile's own rows.
    assert flow['rows']['trials'] == 3 * 6 and flow['rows']['trials_per_profile'] == 6
    assert sorted(flow['rows']['rmse_mm']['flow_up']) == ['0.100', '0.200', '0.300']
    # (the identification: a staircase up and one down at each of the three)
    assert flow['trials'] == 2 * 3 and flow['extra_trials'] == 2 * 3 + 3 * 1 + 3 * 6 + 2 * 4
    assert flow['plateaus'] > 50 and 0.5e-3 < flow['sensor_time_constant_s'] < 2e-3
    assert len(flow['air_force']) == 4 and flow['air_force_error'] is None
    assert len(flow['knots_m']) == len(flow['conductances'])
    assert '## Mass-flow profiles' in report and '| flow_up | 0.150 |' in report
    assert 'flow_up (mass flow): overshoot within 5 %' in report
    assert 'refined on each profile by 1 trial at every table pressure' in report
    assert "plus each profile's own rows, learned by 6 more trials at every table" in report
    assert "through the sensor's identified lag" in report
    # Beyond the table (0.35 MPa by default): 8 trials, a row added after the second.
    growth = results['growth']['0.350']
    assert len(growth['rmse_mm']) == 8 and growth['grown_at_trial'] == 1
    assert growth['rmse_mm'][-1] < 0.5 * growth['rmse_mm'][0]
    assert '## Beyond the table' in report and 'grown table at 0.350 MPa' in report
    png(out / 'fig_flow.png')
    assert not [f for f in os.listdir(out) if f.startswith('.tmp-')]


def test_the_learning_options_reach_the_run_settings():
    from poppet_valve_ros.experiment.experiment import build_parser, training
    args = build_parser().parse_args(['--offline', '--training-iterations', '0',
                                      '--flow-learning-trials', '1', '--flow-row-trials', '4',
                                      '--pressure-feedforward-fade', '0.05', '0.1'])
    assert training(args) == {'training_iterations': 0, 'flow_learning_trials': 1,
                              'flow_row_trials': 4, 'pressure_feedforward_fade_mpa': (0.05, 0.1)}
    assert training(build_parser().parse_args(['--offline'])) == {}
    # No values: the pressure feedforward whole at every pressure; the help names the default.
    assert training(build_parser().parse_args(['--pressure-feedforward-fade'])) == {
        'pressure_feedforward_fade_mpa': ()}
    from poppet_valve_ros.experiment.offline import ExperimentConfig
    assert ExperimentConfig.pressure_feedforward_fade_mpa == (0.05, 0.10)
    assert 'default: 0.05 0.1;' in ' '.join(build_parser().format_help().split())
    assert ExperimentConfig.flow_row_trials == 6
    assert 'leaves; default: 6; 0: none' in ' '.join(build_parser().format_help().split())


def test_the_reference_keywords_name_the_built_in_sets():
    from poppet_valve_ros.experiment.any_reference import BUILTIN_SET
    from poppet_valve_ros.experiment.experiment import build_parser, reference_specs
    from poppet_valve_ros.experiment.flow_tracking import BUILTIN_FLOW_PROFILES

    def specs(*args):
        return reference_specs(build_parser().parse_args(list(args)), ('default',))
    assert specs() == ('default',)
    assert specs('--references', 'none') == ()
    assert specs('--references', 'builtin') == BUILTIN_SET
    assert specs('--references', 'flows') == BUILTIN_FLOW_PROFILES
    assert all(spec['type'].startswith('flow_') for spec in BUILTIN_FLOW_PROFILES)


@pytest.mark.parametrize('args, message', [
    (['--offline', '--iterations', '-1'], 'iterations'),
    (['--offline', '--eval-pressures', '0.9'], 'pressures'),
    (['--offline', '--config', '/nonexistent/valve.yaml'], 'cannot read'),
    (['--offline', '--bogus'], 'unrecognized arguments'),
    (['--offline', '--loop', 'valve'], 'drop --offline'),
    (['--offline', '--references', '/nonexistent/refs.yaml'], 'cannot read reference file'),
    (['--references', '/nonexistent/refs.yaml'], 'cannot read reference file'),
    (['--loop', 'both'], 'invalid choice'),
    (['--offline', '--offline-seeds', '2'], 'drop --offline and --no-offline'),
    (['--no-offline', '--offline-seeds', '2'], 'drop --offline and --no-offline'),
    (['--seed', '2', '--offline-seeds', '2'], 'seeds other than --seed'),
    (['--offline-seeds', '2', '3', '2'], 'each once'),
])
def test_bad_arguments_are_rejected_with_a_reason(tmp_path, args, message):
    proc = run_experiment(*args, '--output', str(tmp_path / 'x'), timeout=60)
    assert proc.returncode == 2
    assert message in proc.stderr
    assert not (tmp_path / 'x' / 'results.json').exists()


def test_without_offline_runs_through_ros_and_rejects_bad_settings(tmp_path):
    """Without --offline the run goes through ROS (test_experiment_stack); bad values stop it."""
    proc = run_experiment('--output', str(tmp_path), '--rate', '10', timeout=60)
    assert proc.returncode == 2 and 'sample_rate_hz must be within' in proc.stderr
    config = os.path.join(os.path.dirname(__file__), '..', 'config', 'valve_sim.yaml')
    proc = run_experiment('--output', str(tmp_path), '--interface', 'socketcan', '--config',
                          config, timeout=60)
    assert proc.returncode == 2 and 'embedded run only' in proc.stderr
    assert not os.path.exists(os.path.join(str(tmp_path), 'results.json'))
