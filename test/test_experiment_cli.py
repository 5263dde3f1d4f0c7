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


@pytest.mark.slow
def test_offline_run_writes_results_report_and_figures(tmp_path):
    out = tmp_path / 'run'
    refs = tmp_path / 'refs.yaml'
    refs.write_text('- {name: ramp_6ms, type: ramp, start: 4.0e-5, end: 3.0e-4, '
                    'ramp_time: 6.0e-3}\n'
                    '- {name: flow_up, type: flow_ramp, start: 1.0e-4, end: 5.0e-4, '
                    'ramp_time: 0.03, delay: 0.02, duration: 0.2}\n')
    proc = run_experiment('--offline', '--output', str(out), '--iterations', '2',
                          '--eval-trials', '1', '--eval-pressures', '0.125', '--seed', '3',
                          '--references', str(refs), '--reference-floors')
    print(proc.stderr[-600:])
    assert proc.returncode == 0, proc.stderr
    results = json.loads((out / 'results.json').read_text())
    assert results['sample_rate_hz'] == 16_000.0
    assert set(results['learning']) == {'0.000', '0.050', '0.100', '0.150', '0.200',
                                        '0.250', '0.300'}
    assert all(len(curve) == 3 for curve in results['learning'].values())
    tables = [r['table'] for r in results['rows']]
    assert tables.count('II') == 7 and tables.count('III') == 5 and tables.count('eval') == 3
    for row in results['rows']:
        assert (REFERENCE_KEYS if row['table'] == 'references' else ROW_KEYS) <= set(row)
        assert row['rmse_mm'] > 0.0
    # The reference of the file at the 7 table pressures, 0.125 and 0.275 MPa, both ways.
    refs = [(r['reference'], r['dp_init_mpa'], r['ff']) for r in results['rows']
            if r['table'] == 'references' and r['ff'] != 'specific' and 'rmse_rel' not in r]
    assert len(refs) == len(set(refs)) == 9 * 2
    assert {name for name, _, _ in refs} == {'ramp_6ms'}
    # --reference-floors: a row learned on the reference alone at each table pressure.
    own = [r for r in results['rows'] if r['ff'] == 'specific']
    assert sorted(r['dp_init_mpa'] for r in own) == [0.0, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3]
    assert all(len(r['rmse_trials_mm']) == 3 for r in own)
    assert {p for _, p, _ in refs} == {0.0, 0.05, 0.1, 0.125, 0.15, 0.2, 0.25, 0.275, 0.3}
    # The mass-flow profile at every evaluated pressure above 0, both ways, after an
    # identification of the flow characteristic at the six table pressures above 0.
    flows = [r for r in results['rows'] if 'rmse_rel' in r]
    assert {(r['dp_init_mpa'], r['ff']) for r in flows} == {
        (p, ff) for p in (0.05, 0.1, 0.125, 0.15, 0.2, 0.25, 0.275, 0.3)
        for ff in ('none', 'general')}
    assert all(r['reference'] == 'flow_up' and r['rmse_rel'] > 0.0 and r['overshoot_rel'] >= 0
               and 0.0 < r['estimate_rel'] < 1.0 and r['rmse_rel_estimated'] > 0.0
               and r['overshoot_rel_estimated'] >= 0.0 for r in flows)
    flow = results['flow']
    # 3 trials of the profile at each of the six pressures refined the feedforward first.
    assert flow['learning_trials'] == flow['learning']['trials'] == 6 * 3
    assert sorted(flow['learning']['rmse_mm']['flow_up']) == [
        '0.050', '0.100', '0.150', '0.200', '0.250', '0.300']
    assert flow['trials'] == 6 and flow['extra_trials'] == 6 + 6 * 3 + 2 * 8
    assert flow['plateaus'] > 100 and 0.5e-3 < flow['sensor_time_constant_s'] < 2e-3
    assert len(flow['air_force']) == 4 and flow['air_force_error'] is None
    assert len(flow['knots_m']) == len(flow['conductances'])
    report = (out / 'report.md').read_text()
    assert '## Mass-flow profiles' in report and '| flow_up | 0.050 |' in report
    assert 'flow_up (mass flow): overshoot within 5 %' in report
    assert 'refined on each profile by 3 trials at every table pressure' in report
    assert "through the sensor's identified lag" in report
    assert '0.0546' in report and 'Table III' in report and '## Targets' in report
    assert '| ramp_6ms | 0.275 |' in report and 'ramp_6ms (never learned)' in report
    # Beyond the table (0.35 MPa by default): 8 trials, a row added after the second.
    growth = results['growth']['0.350']
    assert len(growth['rmse_mm']) == 8 and growth['grown_at_trial'] == 1
    assert growth['rmse_mm'][-1] < 0.5 * growth['rmse_mm'][0]
    assert '## Beyond the table' in report and 'grown table at 0.350 MPa' in report
    for name in ('fig3.png', 'fig6.png', 'fig7.png', 'fig9.png', 'fig_references.png',
                 'fig_flow.png'):
        data = (out / name).read_bytes()
        assert data[:8] == b'\x89PNG\r\n\x1a\n' and len(data) > 10_000, name
    assert not [f for f in os.listdir(out) if f.startswith('.tmp-')]


@pytest.mark.parametrize('args, message', [
    (['--offline', '--iterations', '-1'], 'iterations'),
    (['--offline', '--eval-pressures', '0.9'], 'pressures'),
    (['--offline', '--config', '/nonexistent/valve.yaml'], 'cannot read'),
    (['--offline', '--bogus'], 'unrecognized arguments'),
    (['--offline', '--loop', 'valve'], 'drop --offline'),
    (['--offline', '--references', '/nonexistent/refs.yaml'], 'cannot read reference file'),
    (['--references', '/nonexistent/refs.yaml'], 'cannot read reference file'),
    (['--loop', 'both'], 'invalid choice'),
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
