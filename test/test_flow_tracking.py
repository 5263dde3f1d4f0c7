"""Mass-flow profiles, their position references and the flow's errors against them."""

import dataclasses

import numpy as np
from poppet_valve_ros.controllers.control_loop import TrialRecord
from poppet_valve_ros.controllers.flow_characteristic import FlowCharacteristic
from poppet_valve_ros.controllers.flow_reference import flow_profile
from poppet_valve_ros.controllers.flow_reference import FlowReference
from poppet_valve_ros.controllers.flow_reference import smoothed_pressure
from poppet_valve_ros.controllers.flow_reference import position_reference
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.experiment.flow_tracking import BUILTIN_FLOW_PROFILES
from poppet_valve_ros.experiment.flow_tracking import estimated_flow_errors
from poppet_valve_ros.experiment.flow_tracking import flow_errors
from poppet_valve_ros.experiment.flow_tracking import flow_summary
import pytest

RATE = 16_000.0
VALVE = FlowCharacteristic((0.0, 0.1e-3, 0.3e-3, 1.0e-3), (1e-12, 1e-9, 6e-9, 6.3e-9), 0.4)


def test_builtin_profiles_run_from_their_start_to_their_end():
    for spec in BUILTIN_FLOW_PROFILES:
        q = flow_profile(spec, RATE)
        assert q.size == 3200 and q[0] == pytest.approx(spec['start'])
        assert q[-1] == pytest.approx(spec['end']) and np.all(np.diff(q) >= -1e-15)


@pytest.mark.parametrize('spec, match', [
    ({'type': 'step', 'start': 0.0, 'end': 1e-3}, 'unknown mass-flow profile type'),
    ({'type': 'flow_step', 'start': 0.0, 'end': 0.5}, 'within'),
    ({'type': 'flow_step', 'start': 0.0, 'end': 1e-3, 'speed': 2}, 'unknown or missing'),
])
def test_a_bad_profile_is_refused_with_a_reason(spec, match):
    with pytest.raises(ValveConfigError, match=match):
        flow_profile(spec, RATE)


def test_the_position_reference_passes_the_profile_at_the_predicted_pressure():
    q = flow_profile(BUILTIN_FLOW_PROFILES[0], RATE)
    # A pressure that sags while the valve opens: the reference opens further there.
    sag = 3.0e5 - 4.0e4 * np.exp(-((np.arange(q.size) - 700) / 300.0) ** 2)
    flat = position_reference('s', q, 3.0e5, VALVE, RATE)
    sagging = position_reference('s', q, sag, VALVE, RATE)
    assert VALVE.mass_flow(sagging.positions, sag) == pytest.approx(q, rel=1e-9)
    assert np.all(sagging.positions >= flat.positions - 1e-15)
    assert sagging.positions[700] > flat.positions[700] * 1.05


def test_flow_errors_against_the_amplitude():
    profile = np.concatenate([np.full(100, 1e-4), np.full(100, 8e-4)])
    measured = profile.copy()
    measured[100:110] = 8.7e-4                 # 10 % of the 0.7 g/s step beyond its end
    rmse_rel, overshoot = flow_errors(measured, profile)
    assert overshoot == pytest.approx(0.1)
    assert rmse_rel == pytest.approx(np.sqrt(10 * 0.7e-4 ** 2 / 200) / 7e-4)
    assert flow_errors(profile, profile) == (0.0, 0.0)


def test_flow_errors_leave_out_samples_without_a_reading():
    """Through ROS the sensor's 100 Hz leaves most samples of a 2 kHz trial without one."""
    profile = np.concatenate([np.full(100, 1e-4), np.full(100, 8e-4)])
    measured = np.full(200, np.nan)
    measured[::20] = profile[::20]
    measured[100] = 8.7e-4
    rmse_rel, overshoot = flow_errors(measured, profile)
    assert overshoot == pytest.approx(0.1)
    assert rmse_rel == pytest.approx(np.sqrt(0.7e-4 ** 2 / 10) / 7e-4)
    with pytest.raises(ValveConfigError, match='no flow sample'):
        flow_errors(np.full(200, np.nan), profile)


def test_the_flow_at_every_sample_is_the_characteristics_at_the_measured_opening():
    """
    A trial that holds the reference: no error; 5 % of the step short of it: 5 %.

    (To the zero-phase low pass's smoothing of the 8 ms rise.) The low pass takes the
    position sensor's noise out of the largest excess.
    """
    spec = dict(BUILTIN_FLOW_PROFILES[0])
    q = flow_profile(spec, RATE)
    p = np.full(q.size, 3.0e5)
    ref = position_reference('s', q, p, VALVE, RATE).positions
    zeros = np.zeros(q.size)

    def record(position):
        return TrialRecord(1, 2e5, RATE, 's', ref, position, ref - position, zeros, zeros, p)
    rmse, over = estimated_flow_errors(VALVE, record(ref), q)
    assert rmse == pytest.approx(0.0, abs=1e-3) and over == pytest.approx(0.0, abs=1e-3)
    short = VALVE.opening(q - 0.05 * (q[-1] - q[0]), p)
    rmse, over = estimated_flow_errors(VALVE, record(short), q)
    assert rmse == pytest.approx(0.05, rel=0.05) and over == 0.0
    above = VALVE.opening(q + 0.05 * (q[-1] - q[0]), p)
    assert estimated_flow_errors(VALVE, record(above), q)[1] == pytest.approx(0.05, rel=0.05)
    noisy = ref + np.random.default_rng(5).normal(0.0, 0.4e-6, ref.size)
    raw = np.max(VALVE.mass_flow(noisy, p) - q[-1]) / (q[-1] - q[0])
    over = estimated_flow_errors(VALVE, record(noisy), q)[1]
    print(f'\nexcess of the noisy estimate: {100 * raw:.1f} % raw, {100 * over:.1f} % low-passed')
    assert over < 0.5 * raw


def test_the_flow_summary_takes_the_worst_pressure_of_each_profile():
    def row(p, ff, rmse, over):
        return {'table': 'references', 'reference': 'q', 'dp_init_mpa': p, 'ff': ff,
                'rmse_rel': rmse, 'overshoot_rel': over, 'estimate_rel': 0.01 * p,
                'rmse_mm': 0.01}
    results = {'rows': [row(0.1, 'none', 0.2, 0.3), row(0.1, 'general', 0.02, 0.01),
                        row(0.3, 'none', 1.0, 2.0), row(0.3, 'general', 0.5, 0.4),
                        {'table': 'references', 'reference': 'end', 'dp_init_mpa': 0.1,
                         'ff': 'none', 'rmse_mm': 0.03}]}
    (summary,) = flow_summary(results)
    assert summary['reference'] == 'q' and summary['cut_at_mpa'] == 0.3
    assert summary['least_cut'] == pytest.approx(0.5)
    assert summary['worst_overshoot'] == 0.4 and summary['overshoot_at_mpa'] == 0.3
    assert summary['worst_estimate'] == pytest.approx(0.003)
    assert 'least_cut_estimated' not in summary         # rows without the full-rate figures
    for r in results['rows'][:4]:
        r['rmse_rel_estimated'], r['overshoot_rel_estimated'] = 0.5 * r['rmse_rel'], 0.01
    results['rows'][1]['rmse_rel_estimated'] = 0.09     # at 0.1 MPa: 0.09 against 0.1
    (summary,) = flow_summary(results)
    assert summary['least_cut_estimated'] == pytest.approx(0.1)
    assert summary['cut_estimated_at_mpa'] == 0.1 and summary['least_cut'] == pytest.approx(0.5)
    assert summary['worst_overshoot_estimated'] == 0.01
    assert 'worst_overshoot_period' not in summary
    results['rows'][1]['overshoot_rel_period'] = 0.02
    results['rows'][3]['overshoot_rel_period'] = 0.03
    (summary,) = flow_summary(results)
    assert summary['worst_overshoot_period'] == 0.03 and summary['overshoot_period_at_mpa'] == 0.3


def test_averaged_over_a_dither_period_the_ripple_is_gone_and_the_step_left():
    """
    A 400 Hz ripple of 5 % of the step on a flow that holds its end: 3.5 % at every sample.

    Averaged over one period of the dither (40 samples at 16 kHz) it is gone: what is left
    is the response (here none beyond the end), and an overshoot of the response stays.
    """
    from poppet_valve_ros.controllers.flow_reference import period_mean
    from poppet_valve_ros.experiment.flow_tracking import DITHER_HZ, period_overshoot
    assert DITHER_HZ == 400.0
    spec = dict(BUILTIN_FLOW_PROFILES[0])
    q = flow_profile(spec, RATE)
    k = np.arange(q.size)
    ripple = 0.05 * (q[-1] - q[0]) * np.sin(2.0 * np.pi * DITHER_HZ * k / RATE)
    np.testing.assert_allclose(period_mean(q + ripple, RATE, DITHER_HZ)[100:-100],
                               period_mean(q, RATE, DITHER_HZ)[100:-100], atol=1e-12)
    p = np.full(q.size, 3.0e5)
    zeros = np.zeros(q.size)

    def record(flow):
        position = VALVE.opening(flow, p)
        return TrialRecord(1, 2e5, RATE, 's', position, position, zeros, zeros, zeros, p)
    # The 500 Hz low pass (filtfilt: 1 / (1 + (f / 500 Hz)^4) at f) keeps most of it.
    kept = 0.05 / (1.0 + (DITHER_HZ / 500.0) ** 4)
    every = estimated_flow_errors(VALVE, record(q + ripple), q)[1]
    assert every == pytest.approx(kept, rel=0.05)
    assert period_overshoot(VALVE, record(q + ripple), q) < 0.002
    bump = 0.04 * (q[-1] - q[0]) * np.exp(-((k - 700) / 80.0) ** 2)     # a slow overshoot
    assert period_overshoot(VALVE, record(q + ripple + bump), q) == pytest.approx(0.04,
                                                                                  rel=0.05)
    assert np.array_equal(period_mean(q[:60], RATE, DITHER_HZ), q[:60])    # too short


def test_each_mode_anticipates_from_its_own_last_valid_trial():
    spec = dict(BUILTIN_FLOW_PROFILES[0])
    flow = FlowReference.from_spec(spec, VALVE, RATE)
    now = 3.0e5
    first = flow.reference('general', now)
    assert first.name == spec['name'] and len(first) == len(flow) == 3200
    assert VALVE.mass_flow(first.positions, now) == pytest.approx(flow.profile, rel=1e-9)
    sag = now - 4.0e4 * np.exp(-((np.arange(3200) - 700) / 300.0) ** 2)
    zeros = np.zeros(3200)
    record = TrialRecord(1, 2e5, RATE, spec['name'], first.positions, zeros, zeros, zeros,
                         zeros, sag)
    assert flow.observe('general', record)
    assert flow.reference('general', now).positions[700] > first.positions[700] * 1.05
    assert flow.reference('none', now).positions == pytest.approx(first.positions)
    # A faulty trial, or one cut short, predicts nothing: the last good trace stays.
    faulty = TrialRecord(2, 2e5, RATE, spec['name'], first.positions, zeros, zeros, zeros,
                         zeros, np.full(3200, 2.0e5), ['lost sample'])
    short = TrialRecord(3, 2e5, RATE, spec['name'], first.positions[:10], zeros[:10],
                        zeros[:10], zeros[:10], zeros[:10], np.full(10, 2.0e5))
    assert not flow.observe('general', faulty) and not flow.observe('general', short)
    assert flow.predicted_pressure('general', now) == pytest.approx(sag, abs=0.01 * 4.0e4)
    flow.forget()
    assert flow.predicted_pressure('general', now) == pytest.approx(np.full(3200, now))


def test_a_trace_predicts_at_its_own_pressure_only():
    from poppet_valve_ros.controllers.flow_reference import MAX_TRACES, TRACE_TOLERANCE
    spec = dict(BUILTIN_FLOW_PROFILES[0])
    flow = FlowReference.from_spec(spec, VALVE, RATE)
    k, zeros = np.arange(3200), np.zeros(3200)

    def observe(level, depth, trial_id=1):
        sag = level - depth * np.exp(-((k - 700) / 300.0) ** 2)
        assert flow.observe('general', TrialRecord(trial_id, level - 1e5, RATE, spec['name'],
                                                   zeros, zeros, zeros, zeros, zeros, sag))
        return smoothed_pressure(sag, RATE)
    high, low = observe(3.0e5, 4.0e4), observe(2.0e5, 2.0e4)
    np.testing.assert_allclose(flow.predicted_pressure('general', 3.0e5), high)
    np.testing.assert_allclose(flow.predicted_pressure('general', 2.0e5), low)
    # Within the tolerance of where a trace started (a trial's end still sagged, say) ...
    sagged = 3.0e5 * (1.0 - 0.9 * TRACE_TOLERANCE)
    np.testing.assert_allclose(flow.predicted_pressure('general', sagged), high)
    # ... but not between the two: the pressure now, flat.
    assert flow.trace('general', 2.5e5) is None
    np.testing.assert_array_equal(flow.predicted_pressure('general', 2.5e5), 2.5e5)
    assert flow.trace('none', 3.0e5) is None                  # another mode: its own
    # The last reference made says which trace it came from.
    flow.reference('general', 3.0e5)
    assert flow.predicts_as_made('general', 3.0e5)
    assert not flow.predicts_as_made('general', 2.0e5)       # another trace predicts there
    assert not flow.predicts_as_made('general', 2.5e5)       # none does
    # A new trial at a pressure replaces that pressure's trace, and no other.
    deeper = observe(3.02e5, 6.0e4, 2)
    np.testing.assert_allclose(flow.predicted_pressure('general', 3.0e5), deeper)
    np.testing.assert_allclose(flow.predicted_pressure('general', 2.0e5), low)
    assert not flow.predicts_as_made('general', 3.0e5)       # made from the one replaced
    # At most MAX_TRACES pressures: the oldest go.
    for j in range(MAX_TRACES):
        observe(5.0e5 + 1.0e5 * j, 1.0e4, 3 + j)
    assert flow.trace('general', 3.0e5) is None and flow.trace('general', 2.0e5) is None
    assert flow.trace('general', 5.0e5 + 1.0e5 * (MAX_TRACES - 1)) is not None


def test_kept_flow_references_serve_a_profile_set_again_under_the_same_key():
    from poppet_valve_ros.controllers.flow_reference import KeptFlowReferences
    kept = KeptFlowReferences(limit=2)
    step, ramp = (dict(spec) for spec in BUILTIN_FLOW_PROFILES)
    first = FlowReference.from_spec(step, VALVE, RATE)
    kept.keep(first, 'A')
    assert kept.find(FlowReference.from_spec(step, VALVE, RATE), 'A') is first
    fresh = FlowReference.from_spec(step, VALVE, RATE)
    assert kept.find(fresh, 'B') is fresh                    # another characteristic
    other = FlowReference.from_spec(dict(step, end=step['end'] / 2), VALVE, RATE)
    assert kept.find(other, 'A') is other                    # same name, another profile
    kept.keep(FlowReference.from_spec(ramp, VALVE, RATE), 'A')
    kept.keep(FlowReference.from_spec(dict(ramp, name='third'), VALVE, RATE), 'A')
    assert len(kept) == 2                                    # the oldest went
    assert kept.find(FlowReference.from_spec(step, VALVE, RATE), 'A') is not first
    kept.keep(fresh, 'B')                                    # another key drops the rest
    assert len(kept) == 1
    with pytest.raises(ValveConfigError):
        KeptFlowReferences(limit=0)


def test_the_predicting_trace_keeps_the_sag_and_drops_the_sensors_noise():
    rng = np.random.default_rng(4)
    k = np.arange(3200)
    sag = 3.0e5 - 4.0e4 * np.exp(-((k - 700) / 300.0) ** 2)    # ~10 Hz wide at 16 kHz
    measured = sag + rng.normal(0.0, 150.0, k.size)             # the sensor's noise
    smooth = smoothed_pressure(measured, RATE)
    # No delay: the deepest point stays where it was; the sag within 1 % of its depth ...
    assert abs(int(np.argmin(smooth)) - 700) <= 5
    assert np.max(np.abs(smoothed_pressure(sag, RATE) - sag)) < 0.01 * 4.0e4
    # ... and the noise nearly all gone (the filter is linear: what is left of it).
    assert np.std(smooth - smoothed_pressure(sag, RATE)) < 0.15 * np.std(measured - sag)
    # A trial's record predicts with the smoothed trace.
    spec = dict(BUILTIN_FLOW_PROFILES[0])
    flow = FlowReference.from_spec(spec, VALVE, RATE)
    zeros = np.zeros(3200)
    assert flow.observe('general', TrialRecord(1, 2e5, RATE, spec['name'], zeros, zeros,
                                               zeros, zeros, zeros, measured))
    np.testing.assert_allclose(flow.predicted_pressure('general', 3.0e5), smooth)


def test_the_offline_bench_keeps_the_flow_readings_the_bus_carries():
    import cantools
    from poppet_valve_ros.can_codec.dbc import default_dbc_path
    from poppet_valve_ros.experiment.offline import ExperimentConfig
    cycle = cantools.database.load_file(default_dbc_path()).get_message_by_name(
        'VALVE_FLOW').cycle_time
    assert ExperimentConfig().flow_period_s == pytest.approx(cycle * 1e-3)


def test_the_offline_benchs_trials_have_a_reading_at_their_first_sample():
    from poppet_valve_ros.experiment.offline import ExperimentConfig, OfflineBench
    config = ExperimentConfig(seed=2)
    bench = OfflineBench(config)
    bench.set_supply(0.2e6)
    every = round(config.flow_period_s * config.sample_rate_hz)
    for _ in range(3):
        record = bench.run_trial(feedforward='none')
        read = np.flatnonzero(np.isfinite(bench.last_mass_flow))
        np.testing.assert_array_equal(read, np.arange(0, len(record.position), every))
        # The loop kept the same readings in the trial's record.
        np.testing.assert_array_equal(record.mass_flow[read], bench.last_mass_flow[read])
    assert bench.loop.reading_period == every


def test_a_study_sees_the_simulated_valve_at_every_sample_of_a_trial():
    from poppet_valve_ros.experiment.offline import ExperimentConfig, OfflineBench
    bench = OfflineBench(ExperimentConfig(seed=2))
    bench.set_supply(0.2e6)
    seen = []
    bench.on_sample = lambda k, valve: seen.append((k, valve.mass_flow_kg_s))
    record = bench.run_trial(feedforward='none')
    assert [k for k, _ in seen] == list(range(len(record.position)))
    true = np.array([q for _, q in seen])
    read = np.isfinite(bench.last_mass_flow)
    assert 10 <= np.count_nonzero(read) and np.all(true >= 0.0)
    # The sensor reads the valve's flow through its lag and noise: close, not equal.
    diff = bench.last_mass_flow[read] - true[read]
    assert np.any(diff != 0.0) and np.max(np.abs(diff)) < 0.2 * np.max(true)
    bench.on_sample = None
    bench.run_trial(feedforward='none')
    assert len(seen) == len(record.position)


def test_the_report_says_how_the_profiles_ran():
    from poppet_valve_ros.experiment.report import check_targets, render_markdown

    def row(ff, s):
        return {'table': 'references', 'reference': 'q', 'dp_init_mpa': 0.3, 'ff': ff,
                'rmse_rel': 0.5 if ff == 'none' else 0.1, 'overshoot_rel': 0.2,
                'estimate_rel': 0.03, 'rmse_mm': 0.01, 'stiffness_compensation': s}
    base = {'learning': {}, 'sample_rate_hz': 16_000.0, 'seed': 1, 'iterations': 0,
            'eval_trials': 1}
    flow = {'trials': 6, 'plateaus': 200, 'fit_rms_rel': 0.07, 'extra_trials': 10,
            'air_force_error': None}
    text = render_markdown(dict(base, rows=[row('none', 5.0), row('general', 5.0)],
                                flow=flow), 'experiment')
    assert 'with stiffness compensation s = 5 on the identified air force' in text
    assert '| q | 0.300 | 0.500 | 0.100 | 80 % |' in text
    assert '| 3.0 % | - |' in text          # rows without the estimate at every sample
    full = [dict(row(ff, 5.0), rmse_rel_estimated=0.4 if ff == 'none' else 0.1,
                 overshoot_rel_estimated=0.07) for ff in ('none', 'general')]
    text = render_markdown(dict(base, rows=full, flow=flow), 'experiment')
    assert '| 3.0 % | 0.400 / 0.100, 75 %, 7.0 % |' in text
    (_, _, detail), = [t for t in check_targets(dict(base, rows=full, flow=flow))
                       if 'overshoot' in t[0]]
    assert detail.endswith('(the estimate at every sample: worst 7.0 % at 0.300 MPa)')
    # Met only when the readings and the flow at every sample say so.
    within = [dict(r, overshoot_rel=0.01) for r in full]
    targets = {name: ok for name, ok, _ in check_targets(dict(base, rows=within, flow=flow))}
    assert not targets['q (mass flow): overshoot within 5 % of the step at every pressure']
    assert targets['q (mass flow): flow RMSE >= 70 % below feedback alone at every pressure']
    within = [dict(r, overshoot_rel_estimated=0.03) for r in within]
    targets = {name: ok for name, ok, _ in check_targets(dict(base, rows=within, flow=flow))}
    assert targets['q (mass flow): overshoot within 5 % of the step at every pressure']
    # The overshoot over a dither period is a target line of its own, and a column.
    period = 'q (mass flow): overshoot of the flow averaged over one dither period within 5 % ' \
        'of the step at every pressure'
    assert period not in targets
    rows = [dict(r, overshoot_rel_period=0.06) for r in within]
    results = dict(base, rows=rows, flow=flow)
    checked = {name: (ok, why) for name, ok, why in check_targets(results)}
    assert not checked[period][0] and checked[period][1].startswith('worst 6.0 % at 0.300')
    assert checked['q (mass flow): overshoot within 5 % of the step at every pressure'][0]
    text = render_markdown(dict(base, rows=rows, flow=flow), 'experiment')
    assert '| 0.400 / 0.100, 75 %, 3.0 %, 6.0 % |' in text
    # The trials beyond the evaluation, the profiles' own rows among them.
    assert '10 (6 identification, 0 learning, 4 anticipation)' in text
    own = dict(flow, rows={'trials': 3, 'trials_per_profile': 3})
    assert '10 (6 identification, 0 learning, 3 for the profiles\' own rows, 1 anticipation)' \
        in render_markdown(dict(base, rows=rows, flow=own), 'experiment')
    why = dict(flow, air_force_error='the samples leave the air force model undetermined')
    results = dict(base, rows=[row('none', 0.0), row('general', 0.0)], flow=why)
    assert 'on eq. (8) alone (no air force: the samples leave' in render_markdown(
        results, 'experiment')
    targets = {name: ok for name, ok, _ in check_targets(results)}
    assert targets['q (mass flow): flow RMSE >= 70 % below feedback alone at every pressure']
    assert not targets['q (mass flow): overshoot within 5 % of the step at every pressure']
    # The profiles' own rows, where they were learned, are said with their trials.
    assert 'own rows' not in text
    rows = {'trials': 4, 'trials_per_profile': 2, 'rmse_mm': {}}
    for learning, said in (({'trials': 6, 'trials_per_profile': 3},
                            'refined on each profile by 3 trials at every table pressure '
                            'above 0 (basis-function ILC online)'),
                           (None, 'not refined on the profiles)')):
        text = render_markdown(dict(base, rows=full, flow=dict(flow, learning=learning,
                                                               rows=rows)), 'experiment')
        assert said + ", plus each profile's own rows, learned by 2 more trials" in text
    # One trial is said in the singular.
    one = dict(flow, learning={'trials': 2, 'trials_per_profile': 1},
               rows=dict(rows, trials_per_profile=1))
    text = render_markdown(dict(base, rows=full, flow=one), 'experiment')
    assert ('refined on each profile by 1 trial at every table pressure above 0 '
            "(basis-function ILC online), plus each profile's own rows, learned by 1 more "
            'trial at') in text


def test_trials_are_counted_in_words():
    from poppet_valve_ros.experiment.report import learning_phrase, trials_text
    assert [trials_text(n) for n in (0, 1, 2)] == ['0 trials', '1 trial', '2 trials']
    assert trials_text(1, 'more') == '1 more trial' and trials_text(3, 'more') == '3 more trials'
    assert learning_phrase({'learning': None}) is None and learning_phrase({}) is None
    assert learning_phrase({'learning': {'trials': 6, 'trials_per_profile': 3}}) == (
        'refined on each profile by 3 trials at every table pressure above 0')


def tracked(bench, spec, characteristic, air_force, config, trials=3):
    """Return the position RMSE [mm] of ``trials`` trials of a profile, feedforward 'general'."""
    bench.set_flow_profile(spec, characteristic, air_force, config.stiffness_compensation,
                           config.pressure_feedforward, config.pressure_fade_pa)
    bench.run_trial(feedforward='general')      # anticipation: the pressure's trace
    return [bench.run_trial(feedforward='general').rmse_mm for _ in range(trials)]


@pytest.mark.slow
def test_the_profiles_learn_at_each_table_pressure_above_zero_in_turn():
    from poppet_valve_ros.experiment.flow_tracking import profile_trials
    from poppet_valve_ros.experiment.offline import ExperimentConfig

    class Bench:
        def __init__(self):
            self.calls = []

        def set_supply(self, pa):
            self.calls.append(('supply', round(pa)))

        def set_flow_profile(self, spec, *args):
            self.calls.append(('profile', spec['name'], args))

    bench, specs = Bench(), [{'name': 'a'}, {'name': 'b'}]
    config = ExperimentConfig(table_pressures_mpa=(0.2, 0.0, 0.1), stiffness_compensation=2.0,
                              pressure_feedforward=0.5, pressure_feedforward_fade_mpa=(0.05, 0.1))
    got = [(p, spec['name'], j) for p, spec, j in profile_trials(bench, specs, 'C', 'A',
                                                                 config, 2)]
    assert got == [(p, n, j) for p in (0.1, 0.2) for n in 'ab' for j in range(2)]
    settings = ('C', 'A', 2.0, 0.5, (50_000.0, 100_000.0))
    assert bench.calls == [('supply', 100_000), ('profile', 'a', settings),
                           ('profile', 'b', settings), ('supply', 200_000),
                           ('profile', 'a', settings), ('profile', 'b', settings)]


def test_the_feedforward_learns_a_profile_online_and_the_rows_stay_counted():
    """
    The flow step at 0.05 MPa, before and after three trials of it at each table pressure.

    A table at 0.05, 0.10 and 0.15 MPa (three pressures, two with a choked jet: the air
    force is identified, and the profile runs with the pressure feedforward, whose static
    slope the generalising feedforward fitted to the paper's reference does not know to
    correct). After the profile's trials joined each row's fit (basis-function ILC), trials
    with the refined feedforward track the step's position reference better than trials
    with the one before, and the summary counts the trials.
    """
    from poppet_valve_ros.experiment import any_reference
    from poppet_valve_ros.experiment.flow_tracking import identify_on, learn_profiles
    from poppet_valve_ros.experiment.offline import ExperimentConfig, learn_table
    from poppet_valve_ros.experiment.offline import OfflineBench
    spec = BUILTIN_FLOW_PROFILES[0]
    config = ExperimentConfig(table_pressures_mpa=(0.05, 0.1, 0.15), iterations=3,
                              eval_trials=1, seed=3, paper_tables=False,
                              training_iterations=0, flow_learning_trials=3)
    bench = OfflineBench(config)
    _, _, records = learn_table(bench, config)
    trainer, _ = any_reference.learn_general_locally(
        bench, any_reference.learned_trials(records, config), config)
    before = bench.general
    characteristic, air_force, _ = identify_on(bench, config)
    assert air_force is not None
    summary = learn_profiles(bench, [spec], characteristic, air_force, trainer, config)
    assert summary['trials'] == 9 and summary['trials_per_profile'] == 3
    curves = summary['rmse_mm'][spec['name']]
    assert sorted(curves) == ['0.050', '0.100', '0.150']
    assert all(len(curve) == 3 for curve in curves.values())
    for p in (0.05e6, 0.1e6, 0.15e6):
        assert trainer.learning.references_at(p) == ('paper', spec['name'])
    assert bench.general is not before      # finish() left the bench with the refined one
    bench.set_supply(0.05e6)
    rmse = {}
    for name, general in (('before', before), ('learned', bench.general)):
        bench.general = general
        rmse[name] = tracked(bench, spec, characteristic, air_force, config)
    print(f'\nflow step at 0.05 MPa: learning trials {curves["0.050"]} mm; after '
          f'{rmse["learned"]} mm, before {rmse["before"]} mm')
    assert np.mean(rmse['learned']) < 0.7 * np.mean(rmse['before'])
    with pytest.raises(ValveConfigError, match='flow_learning_trials'):
        ExperimentConfig(flow_learning_trials=-1)


@pytest.mark.parametrize('fade', [(0.1, 0.05), (0.05,), (-0.01, 0.05)])
def test_a_broken_pressure_feedforward_fade_is_refused_by_the_run_settings(fade):
    from poppet_valve_ros.experiment.offline import ExperimentConfig
    with pytest.raises(ValveConfigError, match='fade must be'):
        ExperimentConfig(pressure_feedforward_fade_mpa=fade)
    assert ExperimentConfig(pressure_feedforward_fade_mpa=(0.05, 0.1)).pressure_fade_pa == (
        50_000.0, 100_000.0)


@pytest.mark.slow
def test_each_profile_learns_rows_of_its_own_over_the_generalising_feedforward():
    """
    The flow ramp's own rows at 0.10 and 0.20 MPa, learned by three trials at each.

    A table at 0.10, 0.15 and 0.20 MPa; the generalising feedforward is fitted to the
    paper's reference alone. The ramp learns rows of its own at each table pressure (the
    ILC of eq. (5) on what the feedforward leaves); then, at 0.15 MPa, trials with the rows
    track the ramp's position reference better than trials without them, the rows
    counted, and the generalising feedforward itself is left as it was.
    """
    from poppet_valve_ros.experiment import any_reference
    from poppet_valve_ros.experiment.flow_tracking import identify_on, learn_profile_rows
    from poppet_valve_ros.experiment.offline import ExperimentConfig, learn_table
    from poppet_valve_ros.experiment.offline import OfflineBench
    spec = BUILTIN_FLOW_PROFILES[1]
    config = ExperimentConfig(table_pressures_mpa=(0.1, 0.15, 0.2), iterations=3,
                              eval_trials=1, seed=3, paper_tables=False,
                              training_iterations=0, flow_learning_trials=0,
                              flow_row_trials=3)
    bench = OfflineBench(config)
    _, _, records = learn_table(bench, config)
    any_reference.learn_general_locally(
        bench, any_reference.learned_trials(records, config), config)
    general = bench.general
    characteristic, air_force, _ = identify_on(bench, config)
    summary = learn_profile_rows(bench, [spec], characteristic, air_force, config)
    assert summary['trials'] == 9 and summary['trials_per_profile'] == 3
    curves = summary['rmse_mm'][spec['name']]
    assert sorted(curves) == ['0.100', '0.150', '0.200']
    assert all(len(curve) == 3 for curve in curves.values())
    assert bench.general is general
    rows = bench.profile_rows[spec['name']]
    assert rows.pressures_pa.tolist() == [0.1e6, 0.15e6, 0.2e6]
    assert np.all(np.abs(rows.rows).max(axis=1) > 0.0)     # every row learned
    bench.set_supply(0.15e6)
    rmse = {}
    for name, own in (('without', {}), ('with', {spec['name']: rows})):
        bench.profile_rows = own
        rmse[name] = tracked(bench, spec, characteristic, air_force, config)
    print(f'\nflow ramp at 0.15 MPa: row trials {curves} mm; with the rows {rmse["with"]} '
          f'mm, without {rmse["without"]} mm')
    assert np.mean(rmse['with']) < 0.8 * np.mean(rmse['without'])


def test_the_flow_summary_counts_the_profiles_own_rows(monkeypatch):
    """run_flow's wiring: the rows' trials join the extra trials, and the summary has them."""
    from poppet_valve_ros.experiment import flow_tracking
    from poppet_valve_ros.experiment.offline import ExperimentConfig
    calls = []
    monkeypatch.setattr(flow_tracking, 'identify_on',
                        lambda bench, config, progress=None: (VALVE, None, {'trials': 6}))
    monkeypatch.setattr(flow_tracking, 'learn_profiles', lambda *a, **k: calls.append(
        'learn') or {'trials': 12, 'trials_per_profile': 3})
    monkeypatch.setattr(flow_tracking, 'learn_profile_rows', lambda *a, **k: calls.append(
        'rows') or {'trials': 8, 'trials_per_profile': 2})
    monkeypatch.setattr(flow_tracking, 'evaluate_flow_profiles',
                        lambda *a, **k: calls.append('evaluate'))
    specs = BUILTIN_FLOW_PROFILES
    config = ExperimentConfig(table_pressures_mpa=(0.1, 0.2), flow_row_trials=2)
    _, summary = flow_tracking.run_flow(object(), specs, config, trainer=object())
    assert calls == ['learn', 'rows', 'evaluate']
    assert summary['rows']['trials'] == 8 and summary['learning_trials'] == 12
    # 2 pressures (0.1, 0.2; the paper's evaluation ones besides), 2 profiles, 2 modes.
    n = len(summary['pressures_mpa'])
    assert summary['extra_trials'] == 6 + 12 + 8 + 2 * n * len(specs)
    _, summary = flow_tracking.run_flow(object(), specs, dataclasses.replace(
        config, flow_row_trials=0), trainer=object())
    assert summary['rows'] is None and calls[-2:] == ['learn', 'evaluate']
    assert summary['extra_trials'] == 6 + 12 + 2 * n * len(specs)


def test_the_readings_are_judged_against_the_profile_as_the_sensor_reads_it():
    """
    A flow that follows the profile exactly, read through a 1 ms lag: no error.

    Against the profile itself the lag alone would count as an error of the flow (the
    ``*_raw`` keys keep that); the sensor's identified lag is the characteristic's.
    """
    from poppet_valve_ros.experiment.flow_tracking import evaluate_flow_profiles
    from poppet_valve_ros.experiment.offline import ExperimentConfig
    valve = dataclasses.replace(VALVE, sensor_time_constant_s=1.0e-3)
    spec = dict(BUILTIN_FLOW_PROFILES[0])
    q = flow_profile(spec, RATE)
    p = np.full(q.size, 3.0e5)
    ref = position_reference('s', q, p, valve, RATE).positions
    zeros = np.zeros(q.size)
    every = np.arange(q.size) % 160 == 0              # readings every 10 ms
    # The 10 ms readings would miss the rise: one falls 2 ms into it, where the lag shows.
    shift = int(round((spec['delay'] + 0.002) * RATE)) % 160

    class Bench:
        last_mass_flow = None

        def set_supply(self, pa):
            pass

        def set_flow_profile(self, *args):
            pass

        def run_trial(self, feedforward):
            true = q if feedforward == 'general' else q * 1.1
            read = valve.as_sensed(true, RATE)
            self.last_mass_flow = np.where(np.roll(every, shift), read, np.nan)
            return TrialRecord(1, 2e5, RATE, 's', ref, ref, zeros, zeros, zeros, p)

    config = ExperimentConfig(sample_rate_hz=RATE, eval_trials=2)
    rows = evaluate_flow_profiles(Bench(), [spec], valve, config, pressures_mpa=(0.2,))
    general = next(r for r in rows if r['ff'] == 'general')
    none = next(r for r in rows if r['ff'] == 'none')
    assert general['rmse_rel'] == pytest.approx(0.0, abs=1e-12)
    assert general['overshoot_rel'] == pytest.approx(0.0, abs=1e-12)
    # The profile itself against the lagged readings: the lag's error in the rise.
    assert general['rmse_rel_raw'] > 0.01
    lagged = valve.as_sensed(q, RATE)
    assert np.max(np.abs(lagged - q)) / (q[-1] - q[0]) > 0.1    # 1 ms of an 8 ms rise
    # Feedback alone 10 % above the profile: 10 % of its end, both ways.
    assert none['rmse_rel'] > 0.1 and none['rmse_rel_raw'] > 0.1


def test_the_sensor_reads_a_flow_through_its_identified_lag():
    valve = dataclasses.replace(VALVE, sensor_time_constant_s=1.0e-3)
    step = np.r_[np.zeros(100), np.ones(400)]
    read = valve.as_sensed(step, RATE)
    assert read[100 + 16] == pytest.approx(1.0 - np.exp(-1.0), abs=0.03)   # 1 ms: 63 %
    assert read[0] == 0.0 and read[-1] == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_array_equal(VALVE.as_sensed(step, RATE), step)        # no lag
    y = np.linspace(0.0, 0.5e-3, 500)
    pressure = np.full(500, 3.0e5)
    np.testing.assert_allclose(valve.sensed(y, pressure, RATE),
                               valve.as_sensed(valve.mass_flow(y, pressure), RATE))
