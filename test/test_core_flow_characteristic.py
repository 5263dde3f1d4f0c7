"""The flow characteristic: ISO 6358 form, its fit, its inverse, and its identification."""

import dataclasses
import math

import numpy as np
from poppet_valve_ros.can_codec.valve_loop_layout import MAX_SAMPLES
from poppet_valve_ros.controllers.flow_characteristic import AVERAGE_S
from poppet_valve_ros.controllers.flow_characteristic import FlowCharacteristic
from poppet_valve_ros.controllers.flow_characteristic import identify
from poppet_valve_ros.controllers.flow_characteristic import KNOTS_M
from poppet_valve_ros.controllers.flow_characteristic import PLATEAU_S
from poppet_valve_ros.controllers.flow_characteristic import plateau_windows
from poppet_valve_ros.controllers.flow_characteristic import staircase
from poppet_valve_ros.controllers.flow_characteristic import UP_DOWN_STAIRCASES_M
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.experiment.offline import ExperimentConfig
from poppet_valve_ros.experiment.offline import OfflineBench
from poppet_valve_ros.valve_model.pneumatics import iso6358_mass_flow
import pytest

KNOWN = FlowCharacteristic((0.0, 0.1e-3, 0.3e-3, 1.0e-3), (1e-12, 1e-9, 6e-9, 6.3e-9), 0.35)


def _cubic_law():
    """Return a characteristic growing as y^3 near the seat, then saturating."""
    fine = np.linspace(0.0, 1.0e-3, 1001)
    grows = (fine / 0.15e-3) ** 3
    return FlowCharacteristic(tuple(fine),
                              tuple(1e-13 + 6e-9 * grows / (1 + grows ** 2) ** 0.5), 0.4)


def test_mass_flow_is_the_iso_6358_form():
    y, p1 = np.array([0.0, 0.05e-3, 0.2e-3, 0.5e-3]), np.array([1.5e5, 2.0e5, 3.0e5, 4.0e5])
    expected = [iso6358_mass_flow(float(KNOWN.conductance(a)), b, 101_325.0, 0.35)
                for a, b in zip(y, p1)]
    assert KNOWN.mass_flow(y, p1) == pytest.approx(expected, rel=1e-12)
    assert KNOWN.mass_flow(0.5e-3, 101_325.0) == 0.0 and KNOWN.mass_flow(0.5e-3, 9e4) == 0.0


def test_opening_inverts_the_characteristic_and_clips_at_its_ends():
    y = np.linspace(0.01e-3, 0.29e-3, 15)
    p1 = np.full(y.size, 2.5e5)
    assert KNOWN.opening(KNOWN.mass_flow(y, p1), p1) == pytest.approx(y, rel=1e-9)
    assert KNOWN.opening(1.0, 2.5e5) == pytest.approx(1.0e-3)      # beyond: widest
    assert KNOWN.opening(-1.0, 2.5e5) == 0.0 and KNOWN.opening(1e-3, 101_325.0) == 0.0


def test_the_flow_gain_is_the_slope_of_the_characteristic():
    y = np.array([0.02e-3, 0.15e-3, 0.6e-3])            # inside the first three stretches
    p1 = np.array([1.5e5, 2.5e5, 4.0e5])
    h = 1.0e-9                                          # within a stretch of the table
    slope = (KNOWN.mass_flow(y + h, p1) - KNOWN.mass_flow(y - h, p1)) / (2 * h)
    assert KNOWN.flow_gain(y, p1) == pytest.approx(slope, rel=1e-6)
    assert KNOWN.flow_gain(1.2e-3, 2.5e5) == 0.0            # beyond the last knot: flat
    assert KNOWN.flow_gain(0.15e-3, 101_325.0) == 0.0       # no air flows


def test_between_knots_the_map_is_the_monotone_cubic_through_them():
    from scipy.interpolate import PchipInterpolator
    y = np.linspace(0.0, 1.0e-3, 2001)
    cubic = PchipInterpolator(KNOWN.knots_m, KNOWN.conductances)(y)
    assert KNOWN.conductance(np.array(KNOWN.knots_m)) == pytest.approx(KNOWN.conductances,
                                                                       rel=1e-12)
    above = y >= 20e-6
    assert KNOWN.conductance(y[above]) == pytest.approx(cubic[above], rel=1e-4)
    assert np.all(np.diff(KNOWN.conductance(y)) >= 0.0)
    assert KNOWN.conductance(-1e-3) == KNOWN.conductances[0]
    assert KNOWN.conductance(2e-3) == KNOWN.conductances[-1]
    # A conductance that grows as y^3 near the seat (as the emulated valve's does), sampled
    # every 20 um as the identification does, at two pressures: the fitted map is within
    # 2 % between the samples (1.4 %); straight lines between the same knots miss by over 4 %
    # (5.5 %).
    openings = np.tile(np.arange(0.02e-3, 0.30e-3, 0.02e-3), 2)
    p1 = np.repeat([2.0e5, 3.5e5], openings.size // 2)
    law = _cubic_law()
    fitted, _ = FlowCharacteristic.fit(openings, p1, law.mass_flow(openings, p1))
    between = np.arange(0.05e-3, 0.28e-3, 0.02e-3)
    rel = fitted.conductance(between) / law.conductance(between) - 1.0
    assert np.max(np.abs(rel)) <= 0.02
    straight = np.interp(between, fitted.knots_m, law.conductance(np.array(fitted.knots_m)))
    assert np.max(np.abs(straight / law.conductance(between) - 1.0)) > 0.04


def test_fit_recovers_a_known_characteristic_from_noisy_samples():
    rng = np.random.default_rng(2)
    y = rng.uniform(0.0, 0.9e-3, 400)
    p1 = rng.uniform(1.5e5, 4.0e5, 400)
    q = KNOWN.mass_flow(y, p1) * (1.0 + rng.normal(0.0, 0.002, 400))
    fitted, rms_rel = FlowCharacteristic.fit(y, p1, q, KNOWN.knots_m)
    assert fitted.critical_ratio == pytest.approx(0.35, abs=0.03)
    assert rms_rel < 0.01
    check = np.linspace(0.02e-3, 0.9e-3, 40)
    assert fitted.mass_flow(check, 3e5) == pytest.approx(KNOWN.mass_flow(check, 3e5),
                                                         rel=0.02)
    assert np.all(np.diff(fitted.conductances) >= 0.0)


def test_a_stretch_without_samples_is_bridged_not_left_flat():
    # One pressure whose plateaus from 0.08 to 0.22 mm swung and were left out (as at
    # 0.25 MPa with feedback alone): the knots there have no sample beside them and are
    # dropped, the cubic bridges the gap, the map rises through it, and the opening for a
    # flow ramp across it moves by a fraction of a micrometre per step instead of jumping.
    law = _cubic_law()
    openings = np.concatenate([np.arange(0.02e-3, 0.07e-3, 0.02e-3),
                               np.arange(0.24e-3, 0.47e-3, 0.02e-3), [0.6e-3, 0.8e-3]])
    p1 = np.full(openings.size, 3.5e5)
    fitted, _ = FlowCharacteristic.fit(openings, p1, law.mass_flow(openings, p1))
    gap = [k for k in KNOTS_M if 0.08e-3 <= k <= 0.22e-3]
    assert gap and not set(gap) & set(fitted.knots_m)
    assert fitted.knots_m[0] == 0.0 and fitted.knots_m[-1] == KNOTS_M[-1]
    across = np.linspace(0.07e-3, 0.23e-3, 161)
    assert np.all(np.diff(fitted.conductance(across)) > 0.0)
    flow = np.linspace(law.mass_flow(0.07e-3, 3.5e5), law.mass_flow(0.23e-3, 3.5e5), 2000)
    assert np.max(np.diff(fitted.opening(flow, 3.5e5))) < 0.5e-6
    # With every stretch up to 0.25 mm sampled, every knot there stays.
    dense = np.arange(0.02e-3, 0.47e-3, 0.02e-3)
    full, _ = FlowCharacteristic.fit(dense, np.full(dense.size, 3.5e5),
                                     law.mass_flow(dense, 3.5e5))
    assert full.knots_m[:11] == KNOTS_M[:11]


@pytest.mark.parametrize('args, match', [
    (((0.0,), (0.0,), 0.3), '>= 2 increasing knots'),
    (((0.0, 1e-3), (2e-9, 1e-9), 0.3), 'non-decreasing'),
    (((0.0, 1e-3), (0.0, 1e-9), 1.0), 'critical_ratio'),
    (((0.0, 1e-3), (0.0, float('nan')), 0.3), 'conductance at each'),
])
def test_a_broken_characteristic_is_refused_with_a_reason(args, match):
    with pytest.raises(ValveConfigError, match=match):
        FlowCharacteristic(*args)
    with pytest.raises(ValveConfigError, match='at least one per knot'):
        FlowCharacteristic.fit([1e-4], [2e5], [1e-3], KNOTS_M)


def test_the_sensor_lag_is_fitted_from_sparse_readings_of_steps():
    """
    A staircase of openings read at 100 Hz through a 1.5 ms lag: the fit finds the lag.

    Steps every 50 ms, so at 16 kHz the readings fall at every phase of their rises; the
    estimate through the fitted lag follows the readings better than the bare one.
    """
    from poppet_valve_ros.controllers.flow_characteristic import fit_sensor_lag
    rng = np.random.default_rng(5)
    rate = 16_000.0
    lagged = FlowCharacteristic(KNOWN.knots_m, KNOWN.conductances, 0.35,
                                sensor_time_constant_s=1.5e-3)
    traces = []
    for p1 in (2.0e5, 3.0e5):
        steps = np.repeat(rng.uniform(0.0, 0.3e-3, 30), 800)        # 50 ms plateaus
        y = np.convolve(steps, np.ones(48) / 48, mode='full')[:steps.size]   # 3 ms rises
        pressure = np.full(y.size, p1)
        reading = lagged.sensed(y, pressure, rate) + rng.normal(0.0, 2e-6, y.size)
        kept = np.full(y.size, np.nan)
        start = int(rng.integers(0, 160))
        kept[start::160] = reading[start::160]                       # every 10 ms
        traces.append((y, pressure, kept))
    lag, rms = fit_sensor_lag(KNOWN, traces, rate)
    assert lag == pytest.approx(1.5e-3, abs=0.2e-3)
    assert rms < 4e-6
    _, bare = fit_sensor_lag(KNOWN, traces, rate, lags_s=(0.0,))
    assert bare > 2 * rms
    np.testing.assert_allclose(KNOWN.sensed(y, pressure, rate), KNOWN.mass_flow(y, pressure))
    with pytest.raises(ValveConfigError, match='no flow reading'):
        fit_sensor_lag(KNOWN, [(y, pressure, np.full(y.size, np.nan))], rate)
    with pytest.raises(ValveConfigError, match='sensor_time_constant_s'):
        FlowCharacteristic(KNOWN.knots_m, KNOWN.conductances, 0.35,
                           sensor_time_constant_s=-1e-3)


def test_the_running_estimate_reads_as_the_sensor_over_the_newest_samples():
    """
    SensedEstimate, sample by sample, is the whole trace's sensed flow at each sample.

    Within the share of a change its history leaves out (exp(-8) of it); NaN before the
    first sample and while a non-finite sample is in its history; without a lag the
    newest sample's estimate.
    """
    from poppet_valve_ros.controllers.flow_characteristic import SensedEstimate
    rate = 2_000.0
    lagged = FlowCharacteristic(KNOWN.knots_m, KNOWN.conductances, 0.35,
                                sensor_time_constant_s=1e-3)
    y = np.concatenate([np.full(40, 0.05e-3), np.linspace(0.05e-3, 0.25e-3, 16),
                        np.full(40, 0.25e-3)])
    pressure = 3.0e5 + 2.0e3 * np.sin(np.arange(y.size) / 5.0)
    whole = lagged.sensed(y, pressure, rate)
    running = SensedEstimate(lagged, rate)
    assert np.isnan(running.value())
    values = []
    for position, p1 in zip(y, pressure):
        running.add(position, p1)
        values.append(running.value())
    change = np.ptp(whole)
    np.testing.assert_allclose(values, whole, rtol=0.0, atol=4e-4 * change)
    assert np.max(np.abs(np.asarray(values) - KNOWN.mass_flow(y, pressure))) > 0.1 * change
    running.add(math.nan, 3.0e5)
    assert np.isnan(running.value())
    bare = SensedEstimate(KNOWN, rate)
    bare.add(0.2e-3, 3.0e5)
    assert bare.value() == pytest.approx(float(KNOWN.mass_flow(0.2e-3, 3.0e5)))
    with pytest.raises(ValveConfigError, match='sample_rate_hz'):
        SensedEstimate(lagged, 0.0)


def test_each_staircase_is_a_trial_of_its_own_that_a_valve_loop_program_holds():
    # The experiment's staircases, up from the seat and down from the top, at the valve's
    # 16 kHz: each within the 65,535 samples of a program; one up and down again is not.
    for openings in UP_DOWN_STAIRCASES_M:
        assert len(staircase(openings, PLATEAU_S, 0.005, 16000.0)) <= MAX_SAMPLES
    joined = UP_DOWN_STAIRCASES_M[0] + UP_DOWN_STAIRCASES_M[1][1:]
    assert len(staircase(joined, PLATEAU_S, 0.005, 16000.0)) > MAX_SAMPLES
    # On the emulated valve: a trial per staircase and pressure, in that order, every plateau
    # a sample at its opening (or counted unsteady), the way up's and the way down's.
    bench = OfflineBench(ExperimentConfig(seed=1))
    up = (0.02e-3, 0.04e-3, 0.06e-3)
    down = tuple(reversed(up))
    samples = identify(bench, (0.05, 0.1), (up, down))
    assert samples.trials == 4 and len(samples.traces) == 4
    assert samples.position_m.size + samples.unsteady == 12
    assert samples.position_m.size >= 10
    assert np.sum(samples.position_m > 10e-6) >= 8
    # (a poppet that has not lifted off yet on the way up is a steady sample of the seat)
    targets = np.array([min((0.0,) + up, key=lambda o: abs(o - y))
                        for y in samples.position_m])
    np.testing.assert_allclose(samples.position_m, targets, atol=3e-6)
    assert set(samples.supply_mpa) == {0.05, 0.1}
    # Each sample says how far the poppet swung; held() keeps those within the bound.
    assert samples.swing_m.shape == samples.position_m.shape and np.all(samples.swing_m >= 0)
    wide = dataclasses.replace(samples, swing_m=np.where(np.arange(samples.swing_m.size) % 3,
                                                         1e-6, 5e-6))
    held = wide.held()
    assert held.position_m.size == int(np.sum(wide.swing_m <= 3e-6))
    assert wide.swinging == int(np.sum(wide.swing_m > 3e-6))
    np.testing.assert_array_equal(held.position_m, samples.position_m[wide.swing_m <= 3e-6])
    np.testing.assert_array_equal(held.current_a, samples.current_a[wide.swing_m <= 3e-6])
    assert held.traces == samples.traces and held.unsteady == samples.unsteady
    # The down trial went to the top first, and ends at the lowest opening.
    for _, trace in zip(range(2), samples.traces[1::2]):
        y = trace[0]
        assert np.argmax(y) < y.size // 2
        assert np.mean(y[-800:]) == pytest.approx(0.02e-3, abs=3e-6)
    with pytest.raises(ValveConfigError, match='staircase'):
        identify(bench, (0.1,), ())
    with pytest.raises(ValveConfigError, match='staircase'):
        identify(bench, (0.1,), ((),))


@pytest.mark.slow
def test_identified_on_the_rig_the_estimate_is_within_5_percent_of_the_sensor():
    # Identified as the experiment does, a staircase up and one down at each of the six
    # table pressures above 0 (the valve passes no air at 0 MPa); checked at openings
    # between the identified ones, on other trials, up and down too (on the way up at the
    # higher pressures the poppet lifts off the seat late: the way down reaches the openings
    # near it).
    bench = OfflineBench(ExperimentConfig(seed=3))
    samples = identify(bench, (0.05, 0.10, 0.15, 0.20, 0.25, 0.30), UP_DOWN_STAIRCASES_M)
    held = samples.held()
    fitted, rms_rel = FlowCharacteristic.fit(held.position_m, held.upstream_pressure_pa,
                                             held.mass_flow_kg_s)
    openings = tuple(np.array([0.03, 0.05, 0.07, 0.09, 0.11, 0.13, 0.17, 0.21, 0.27, 0.33,
                               0.39, 0.7]) * 1e-3)
    report = []
    windows = plateau_windows(len(openings), PLATEAU_S, AVERAGE_S,   # identify's defaults
                              bench.config.sample_rate_hz)
    for p in (0.05, 0.10, 0.15, 0.20, 0.25, 0.30):
        estimate, reading, truth = [], [], []
        for stairs in (openings, tuple(reversed(openings))):
            true = {}
            bench.on_sample = lambda k, valve: true.__setitem__(k, valve.mass_flow)
            check = identify(bench, (p,), (stairs,)).held()
            bench.on_sample = None
            estimate.append(fitted.mass_flow(check.position_m, check.upstream_pressure_pa))
            reading.append(check.mass_flow_kg_s)
            # The simulated flow over each kept plateau's window (a test may read it; the
            # package never does).
            position = check.traces[0][0]
            kept = {float(np.mean(position[w])): w for w in windows}
            truth.append([np.mean([true[k] for k in range(kept[y].start, kept[y].stop)])
                          for y in check.position_m])
        estimate, reading, truth = (np.concatenate(v) for v in (estimate, reading, truth))
        full = reading.max()
        large = reading >= 0.1 * full
        rel = np.abs(estimate - reading)[large] / reading[large]
        # Below 10 % of the full flow a plateau's six readings carry the sensor's 5 mg/s of
        # noise (2 mg/s in their mean, 0.2 % of the full flow at 0.05 MPa): there the
        # estimate is checked against the simulated flow, which the readings would bury.
        small = np.abs(estimate - truth)[~large] / full
        report.append((p, large.sum(), rel.max(), small.max() if small.size else 0.0))
    print('\nflow characteristic: %d samples (%d plateaus unsteady, %d swung), rms %.2f %%, '
          'b %.2f; '
          'worst per MPa (samples >= 10 %% FS, of reading; below, of FS against the '
          'simulated flow): %s' % (
              held.position_m.size, samples.unsteady, samples.swinging, 100 * rms_rel,
              fitted.critical_ratio,
              ', '.join('%.2f: %d %.2f %% %.2f %%' % (p, n, 100 * r, 100 * s)
                        for p, n, r, s in report)))
    for p, n, rel_max, small_max in report:
        assert n >= 3, p
        assert rel_max <= 0.05, p          # within 5 % of the reading, above 10 % FS
        # Below, within 1 % FS of the simulated flow: each conductance near the seat rests on
        # a few plateaus of six readings (2 mg/s RMS in their mean, 0.2 % FS at 0.05 MPa);
        # 1 % FS is five of those.
        assert small_max <= 0.01, p
    # The same trials' transients give the sensor's lag (the emulated sensor's is 1 ms).
    from poppet_valve_ros.controllers.flow_characteristic import fit_sensor_lag
    lag, _ = fit_sensor_lag(fitted, samples.traces, bench.config.sample_rate_hz)
    print(f'sensor lag fitted: {1e3 * lag:.1f} ms')
    assert lag == pytest.approx(1.0e-3, abs=0.3e-3)
