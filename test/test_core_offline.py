"""A short offline reproduction: the results.json schema, orderings, atomic JSON."""

import json
import os

from poppet_valve_ros.experiment.offline import ExperimentConfig, run_offline
from poppet_valve_ros.experiment.report import check_targets, write_json
from poppet_valve_ros.errors import ValveConfigError
import pytest

#: Keys and values of a row of results.json (the rows of doc/results.md).
ROW_KEYS = {'table', 'dp_init_mpa', 'ff', 'case', 'rmse_mm', 'paper_rmse_mm'}
FF_VALUES = {'none', 'ilc_no_air', 'row_0.250', 'row_0.300', 'table', 'interpolated'}

#: The paper's RMSE [mm] (its Tables II and III; doc/results.md shows them beside ours).
PAPER = {('II', 0.250, 'none'): 0.0546, ('II', 0.250, 'table'): 0.0080,
         ('II', 0.300, 'none'): 0.1048, ('II', 0.300, 'table'): 0.0072,
         ('II', 0.275, 'row_0.250'): 0.0075, ('II', 0.275, 'row_0.300'): 0.0157,
         ('II', 0.275, 'interpolated'): 0.0058,
         ('III', 0.000, 'none'): 0.0263, ('III', 0.000, 'ilc_no_air'): 0.0040,
         ('III', 0.275, 'none'): 0.0480, ('III', 0.275, 'ilc_no_air'): 0.0291,
         ('III', 0.275, 'interpolated'): 0.0058}

CONFIG = ExperimentConfig(table_pressures_mpa=(0.0, 0.25, 0.3), iterations=3, eval_trials=1)


@pytest.fixture(scope='module')
def results():
    out = run_offline(CONFIG)
    res = out['results']
    print()
    for row in res['rows']:
        print(f"{row['table']:>4} {row['dp_init_mpa']:.3f} MPa {row['ff']:>13} "
              f"case {row['case']}: {row['rmse_mm']:.4f} mm (paper {row['paper_rmse_mm']})")
    for key, curve in res['learning'].items():
        print(f'learning {key} MPa:', ' '.join(f'{v:.4f}' for v in curve))
    return res


def _rmse(res, table, dp, ff):
    (row,) = [r for r in res['rows'] if r['table'] == table and r['ff'] == ff
              and abs(r['dp_init_mpa'] - dp) < 1e-9]
    return row['rmse_mm']


def test_results_schema(results):
    assert results['sample_rate_hz'] == 16_000.0
    rows = results['rows']
    assert len(rows) == len(PAPER)
    seen = set()
    for row in rows:
        # The keys of a row; the core adds 'rmse_trials_mm' (reported, allowed).
        assert ROW_KEYS <= set(row), row
        assert set(row) - ROW_KEYS <= {'rmse_trials_mm'}, row
        assert row['table'] in {'II', 'III', 'eval'}
        assert isinstance(row['dp_init_mpa'], float)
        assert row['ff'] in FF_VALUES
        assert row['case'] in {1, 2, 3, None}
        assert row['case'] is None if row['table'] == 'II' else row['case'] in {1, 2, 3}
        assert isinstance(row['rmse_mm'], float) and 0.0 < row['rmse_mm'] < 1.0
        key = (row['table'], round(row['dp_init_mpa'], 3), row['ff'])
        assert row['paper_rmse_mm'] == PAPER[key], key
        if 'rmse_trials_mm' in row:
            assert len(row['rmse_trials_mm']) == CONFIG.eval_trials
        seen.add(key)
    assert seen == set(PAPER)
    cases = {(r['dp_init_mpa'], r['ff']): r['case'] for r in rows if r['table'] == 'III'}
    assert cases[(0.275, 'none')] == 1 and cases[(0.275, 'ilc_no_air')] == 2
    assert cases[(0.275, 'interpolated')] == 3


def test_learning_curves_schema(results):
    learning = results['learning']
    assert list(learning) == ['0.000', '0.250', '0.300']
    for curve in learning.values():
        assert len(curve) == CONFIG.iterations + 1
        assert all(isinstance(v, float) and v > 0.0 for v in curve)


def test_results_are_json_serialisable(results):
    assert json.loads(json.dumps(results)) == results


def test_case_ordering_at_0275(results):
    c1 = _rmse(results, 'III', 0.275, 'none')
    c2 = _rmse(results, 'III', 0.275, 'ilc_no_air')
    c3 = _rmse(results, 'III', 0.275, 'interpolated')
    # Paper Table III: Case 3 (0.0058) < Case 2 (0.0291) < Case 1 (0.0480).
    assert c3 < c2 < c1


def test_ilc_reduces_rmse_at_each_learned_pressure(results):
    for key, curve in results['learning'].items():
        assert curve[-1] < 0.5 * curve[0], key
        assert all(v < curve[0] for v in curve[1:]), key     # every learned trial beats FB
    # Feedback only grows with pressure, as in the paper the valve is calibrated to.
    fb = [curve[0] for curve in results['learning'].values()]
    assert fb[0] < fb[1] < fb[2]


def test_check_targets_runs(results):
    targets = check_targets(results)
    for name, ok, detail in targets:
        print(f"{'yes' if ok else 'NO ':>3} {name}: {detail}")
        assert isinstance(name, str) and isinstance(ok, bool) and isinstance(detail, str)
    assert any('Case 3' in name for name, _, _ in targets)


def test_config_rejects_bad_values():
    with pytest.raises(ValveConfigError):
        ExperimentConfig(iterations=-1)
    with pytest.raises(ValveConfigError):
        ExperimentConfig(eval_trials=0)
    with pytest.raises(ValveConfigError):
        ExperimentConfig(table_pressures_mpa=(0.0, 0.7))


# -- write_json -------------------------------------------------------------------------

def test_write_json_valid_and_atomic(tmp_path):
    path = tmp_path / 'results.json'
    data = {'sample_rate_hz': 16_000.0, 'rows': [{'rmse_mm': 0.01, 'case': None}]}
    write_json(str(path), data)
    assert json.loads(path.read_text()) == data
    write_json(str(path), {'second': True})
    assert json.loads(path.read_text()) == {'second': True}
    assert os.listdir(tmp_path) == ['results.json']         # no temporary file left


def test_write_json_failure_keeps_old_file_and_no_temp(tmp_path):
    path = tmp_path / 'results.json'
    write_json(str(path), {'old': 1})
    with pytest.raises(TypeError):
        write_json(str(path), {'bad': object()})
    assert json.loads(path.read_text()) == {'old': 1}
    assert os.listdir(tmp_path) == ['results.json']
