"""References the table never learned: reference files, the fit from the table's trials."""

import numpy as np
from poppet_valve_ros.controllers.basis_feedforward import BasisFit
from poppet_valve_ros.controllers.basis_feedforward import DEFAULT_PRESSURE_KNOTS_M
from poppet_valve_ros.controllers.basis_feedforward import ProcessSensitivity
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.experiment import any_reference
from poppet_valve_ros.experiment.offline import ExperimentConfig
from poppet_valve_ros.experiment.offline import learn_table
from poppet_valve_ros.experiment.offline import OfflineBench
from poppet_valve_ros.experiment.report import check_targets, render_markdown
import pytest

GOOD = '''\
- {name: end_0.36mm, type: step, start: 4.0e-5, end: 3.6e-4, rise_time: 4.0e-3}
- name: two_step
  type: multi
  levels: [4.0e-5, 2.8e-4, 3.6e-4]
  times: [0.02, 0.1]
  rise_time: 4.0e-3
  duration: 0.2
'''


def test_a_reference_file_is_read_and_each_entry_builds(tmp_path):
    path = tmp_path / 'refs.yaml'
    path.write_text(GOOD)
    specs = any_reference.load_references(str(path))
    assert [s['name'] for s in specs] == ['end_0.36mm', 'two_step']
    ref = any_reference.build_reference(specs[1], 16_000.0)
    assert ref.name == 'two_step' and len(ref) == 3200
    assert ref.positions[-1] == pytest.approx(3.6e-4)
    any_reference.check_references(any_reference.BUILTIN_SET)


def test_a_file_mixes_position_references_and_mass_flow_profiles(tmp_path):
    path = tmp_path / 'refs.yaml'
    path.write_text(GOOD + '- {name: flow, type: flow_step, start: 1.0e-4, end: 8.0e-4, '
                    'rise_time: 8.0e-3}\n')
    specs = any_reference.load_references(str(path))
    names = [s['name'] for s in any_reference.position_specs(specs)]
    assert names == ['end_0.36mm', 'two_step']
    assert [s['name'] for s in any_reference.flow_specs(specs)] == ['flow']


@pytest.mark.parametrize('text, message', [
    ('{name: a, type: step}', 'must hold a non-empty YAML list'),
    ('[]', 'must hold a non-empty YAML list'),
    ('- {type: step, start: 0.0, end: 1.0e-4, rise_time: 1.0e-3}', 'entry 0 needs'),
    ('- {name: a, type: ramp, start: 0.0, end: 1.0e-4, ramp_time: 1.0e-2}\n'
     '- {name: a, type: ramp, start: 0.0, end: 2.0e-4, ramp_time: 1.0e-2}',
     "entry 1: name 'a' is used twice"),
    ('- {name: a, type: spiral}', "entry 0 (a): unknown reference type 'spiral'"),
    ('- {name: a, type: step, start: 0.0, end: 1.0e-4, rise: 1.0e-3}',
     'entry 0 (a): unknown or missing keys'),
    ('- {name: a, type: step, start: 0.0, end: 1.0e-4, rise_time: -1.0}',
     'entry 0 (a): rise_time must be'),
    ('- [unclosed', 'cannot read reference file'),
    ('- {name: q, type: flow_step, start: 1.0e-4, end: 0.2}', 'entry 0 (q): a mass-flow '
     'profile runs within'),
    ('- {name: q, type: flow_ramp, start: 1.0e-4, end: 8.0e-4, rise_time: 0.01}',
     'entry 0 (q): unknown or missing keys'),
])
def test_a_broken_reference_file_is_refused_with_its_entry(tmp_path, text, message):
    path = tmp_path / 'refs.yaml'
    path.write_text(text)
    with pytest.raises(ValveConfigError) as info:
        any_reference.load_references(str(path))
    assert message in str(info.value)


def test_a_missing_file_is_refused():
    with pytest.raises(ValveConfigError, match='cannot read reference file'):
        any_reference.load_references('/nonexistent/refs.yaml')


def test_the_fit_from_the_tables_trials_serves_a_reference_it_never_saw():
    """0 MPa (no supply to settle: fast): table learned on the paper's reference only."""
    config = ExperimentConfig(table_pressures_mpa=(0.0,), iterations=3, eval_trials=1,
                              seed=3, paper_tables=False,
                              references=(any_reference.BUILTIN_REFERENCES[1],))
    bench = OfflineBench(config)
    _, curves, records = learn_table(bench, config)
    general = bench.general = any_reference.fit_general(
        any_reference.learned_trials(records, config), config)
    assert general.pressures_pa == (0.0,)
    rows, examples = any_reference.evaluate_references(bench, config.references, config)
    by = {r['ff']: r for r in rows}
    print(f'\nend_0.36mm at 0 MPa: feedback {by["none"]["rmse_mm"]:.4f} mm, general '
          f'{by["general"]["rmse_mm"]:.4f} mm; the paper reference learned to '
          f'{curves["0.000"][-1]:.4f} mm')
    assert set(by) == {'none', 'general'}
    for row in rows:
        assert row['table'] == 'references' and row['reference'] == 'end_0.36mm'
        assert row['dp_init_mpa'] == 0.0 and row['rmse_mm'] > 0.0
    assert by['general']['rmse_mm'] < 0.3 * by['none']['rmse_mm']
    assert examples[('end_0.36mm', 0.0, 'general')].reference[-1] == pytest.approx(3.6e-4)
    results = {'rows': rows, 'learning': curves}
    targets = {name: ok for name, ok, _ in check_targets(results)}
    assert 'end_0.36mm (never learned): generalising FF >= 70 % below feedback alone at ' \
        'every pressure' in targets
    text = render_markdown(dict(results, sample_rate_hz=16_000.0, seed=3, iterations=3,
                                eval_trials=1), 'experiment --offline')
    assert '## References the table never learned' in text and '| end_0.36mm | 0.000 |' in text


def test_the_trials_fitted_are_those_the_table_learned_from():
    config = ExperimentConfig(table_pressures_mpa=(0.0,), iterations=3)
    records = {'0.000': ['t0', 't1', 't2', 't3'], '0.350': ['g0', 'g1', 'g2', 'g3']}
    growth = {'0.350': {'rmse_mm': [0.0] * 4, 'grown_at_trial': 1}}
    assert any_reference.learned_trials({'0.000': records['0.000']}, config) == {
        '0.000': ['t0', 't1', 't2']}
    assert any_reference.learned_trials(records, config, growth, records) == {
        '0.000': ['t0', 't1', 't2'], '0.350': ['g1', 'g2', 'g3']}


def test_a_reference_learned_alone_gives_its_own_floor():
    config = ExperimentConfig(table_pressures_mpa=(0.0,), iterations=2, eval_trials=1,
                              seed=3, paper_tables=False,
                              references=(any_reference.BUILTIN_REFERENCES[4],))
    bench = OfflineBench(config)
    rows = any_reference.learn_floors(bench, config.references, config)
    (row,) = rows
    print(f'\nramp_10ms learned alone at 0 MPa: {row["rmse_trials_mm"]}')
    assert row['ff'] == 'specific' and row['reference'] == 'ramp_10ms'
    assert len(row['rmse_trials_mm']) == 3 and row['rmse_mm'] == row['rmse_trials_mm'][-1]
    assert row['rmse_mm'] < 0.3 * row['rmse_trials_mm'][0]       # it learned
    results = {'rows': rows + [{'table': 'references', 'reference': 'ramp_10ms',
                                'dp_init_mpa': 0.0, 'ff': 'general', 'rmse_mm': 0.005},
                               {'table': 'references', 'reference': 'ramp_10ms',
                                'dp_init_mpa': 0.0, 'ff': 'none', 'rmse_mm': 0.02}],
               'learning': {'0.000': [0.03, 0.001]}}
    assert any_reference.floor_for(results, 'ramp_10ms', 0.0) == row['rmse_mm']
    assert any_reference.floor_for(results, 'other', 0.0) == 0.001     # the paper's table
    (summary,) = any_reference.reference_summary(results)
    assert summary['worst_floor_ratio'] == pytest.approx(0.005 / row['rmse_mm'])


def test_without_a_valid_trial_there_is_nothing_to_fit():
    config = ExperimentConfig(table_pressures_mpa=(0.0,))

    class Broken:
        is_valid = False
    with pytest.raises(ValveConfigError, match='no valid trial at 0.000 MPa'):
        any_reference.fit_general({'0.000': [Broken()]}, config)


def test_the_floor_is_the_tables_own_and_the_larger_neighbour_between():
    curves = {'0.250': [0.06, 0.004], '0.300': [0.08, 0.003]}
    assert any_reference.floor_at(curves, 0.25) == 0.004
    assert any_reference.floor_at(curves, 0.275) == 0.004
    assert any_reference.floor_at(curves, 0.35) == 0.003
    assert any_reference.floor_at({}, 0.25) is None
    assert np.isclose(any_reference.floor_at(curves, 0.3), 0.003)


def test_training_references_make_the_feedforward_serve_a_new_profile_at_high_pressure():
    """
    At 0.30 MPa: the two-step profile (0.28 then 0.36 mm), never trained on.

    Fitted to the paper's reference alone the weights extrapolate the air force to the
    openings the profile dwells at; one round of the training references (steps to 0.24
    and 0.40 mm, another two-step profile, a ramp) fitted with it serves the profile.
    """
    spec = any_reference.BUILTIN_REFERENCES[5]
    config = ExperimentConfig(table_pressures_mpa=(0.3,), iterations=4, eval_trials=1,
                              seed=3, paper_tables=False, references=(spec,),
                              training_iterations=1)
    bench = OfflineBench(config)
    _, _, records = learn_table(bench, config)
    learning = any_reference.general_learning(
        any_reference.learned_trials(records, config), config)
    alone = learning.feedforward()
    summary = any_reference.train_general(bench, any_reference.LocalGeneral(learning), config)
    trained = learning.feedforward()
    assert summary['trials'] == len(any_reference.TRAINING_REFERENCES) >= 4
    assert summary['references'] == [s['name'] for s in any_reference.TRAINING_REFERENCES]
    assert set(summary['rmse_mm']['train_two_step']) == {'0.300'}
    assert learning.references_at(0.3e6) == ('paper',) + tuple(summary['references'])
    ref = any_reference.build_reference(spec, config.sample_rate_hz)
    bench.set_reference(ref, spec)
    rmse = {}
    for name, general in (('alone', alone), ('trained', trained)):
        bench.general = general
        rmse[name] = bench.run_trial(feedforward='general').rmse_mm
    print(f'\ntwo_step at 0.30 MPa: fitted to the paper reference alone {rmse["alone"]:.4f} '
          f'mm, with the training references {rmse["trained"]:.4f} mm')
    assert rmse['trained'] < 0.5 * rmse['alone']


def test_learned_pressure_gains_are_fitted_and_fed_forward_in_the_trial():
    """
    With ``learned_pressure`` the row has pressure columns, fitted from the table's trials.

    A trial with that feedforward adds their gains times the measured pressure's deviation
    from its start to the row at every sample, and its record keeps the sum (what the fit
    takes).
    """
    config = ExperimentConfig(table_pressures_mpa=(0.3,), iterations=2, eval_trials=1,
                              seed=3, paper_tables=False, learned_pressure=True)
    bench = OfflineBench(config)
    _, _, records = learn_table(bench, config)
    general = bench.general = any_reference.fit_general(
        any_reference.learned_trials(records, config), config)
    m = general.basis.pressure_size
    assert m == 1 + len(DEFAULT_PRESSURE_KNOTS_M)
    assert general.basis.names[-m] == 'pressure' and np.any(general.weights[0, -m:] != 0.0)
    # The learned gain is the pressure force's: about the seat area of eq. (3) over K_f
    # (1.8 mA/kPa on the emulated rig; the jet's terms move it once open), 1.6-2.4 mA/kPa
    # along the reference here. A wrong sign or scale of the columns would miss it.
    gain = general.pressure_gains_of(bench.reference.positions)(0.3e6)
    poppet = config.params.poppet
    seat = np.pi * poppet.seat_radius ** 2 / poppet.force_constant
    assert np.all((0.5 * seat < gain) & (gain < 2.0 * seat))
    record = bench.run_trial(feedforward='general')
    positions = bench.reference.positions
    deviation = any_reference.pressure_deviation(
        record, config.params.supply.ambient_pressure)
    fed = general.pressure_gains_of(positions)(record.dp_init_pa) * deviation
    print(f'\npressure weights at 0.30 MPa {np.round(general.weights[0, -m:], 3)}; the '
          f'pressure part of the trial up to {1e3 * np.max(np.abs(fed)):.1f} mA')
    assert np.max(np.abs(fed)) > 1e-3                       # the inlet rings: it acts
    np.testing.assert_allclose(record.feedforward,
                               general.row(positions, record.dp_init_pa) + fed, atol=1e-12)
    with pytest.raises(ValveConfigError, match='pressure columns'):
        BasisFit(general.basis, ProcessSensitivity(config.sample_rate_hz)).weights(
            record.reference, record.feedforward, record.error)


def test_no_training_leaves_the_tables_fit():
    config = ExperimentConfig(table_pressures_mpa=(0.0,), training_iterations=0)

    class Bench:
        def set_supply(self, p):
            raise AssertionError('no trial without training rounds')
    summary = any_reference.train_general(Bench(), None, config)
    assert summary['trials'] == 0 and summary['iterations'] == 0
    with pytest.raises(ValveConfigError, match='training_iterations'):
        ExperimentConfig(training_iterations=-1)
    with pytest.raises(ValveConfigError, match='flow_row_trials must be >= 0'):
        ExperimentConfig(flow_row_trials=-1)


def test_offline_only_options_are_refused_through_ros():
    from poppet_valve_ros.experiment.ros_run import new_state, run_through_stack

    def make_stack():
        raise AssertionError('no stack is started for a plan it cannot run')
    with pytest.raises(ValveConfigError, match='learned_pressure is offline only'):
        run_through_stack(ExperimentConfig(learned_pressure=True), make_stack, new_state())
