"""The flow characteristic: ISO 6358 form, its fit, its inverse, and its identification."""

import math

import numpy as np
from poppet_valve_ros.controllers.flow_characteristic import FlowCharacteristic
from poppet_valve_ros.controllers.flow_characteristic import identify
from poppet_valve_ros.controllers.flow_characteristic import KNOTS_M
from poppet_valve_ros.controllers.flow_characteristic import plateau_windows
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.experiment.offline import ExperimentConfig
from poppet_valve_ros.experiment.offline import OfflineBench
from poppet_valve_ros.valve_model.pneumatics import iso6358_mass_flow
import pytest

KNOWN = FlowCharacteristic((0.0, 0.1e-3, 0.3e-3, 1.0e-3), (1e-12, 1e-9, 6e-9, 6.3e-9), 0.35)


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
    h = 1.0e-9
    slope = (KNOWN.mass_flow(y + h, p1) - KNOWN.mass_flow(y - h, p1)) / (2 * h)
    assert KNOWN.flow_gain(y, p1) == pytest.approx(slope, rel=1e-6)
    assert KNOWN.flow_gain(0.1e-3, 2.5e5) == pytest.approx(     # at a knot: the stretch above
        float(KNOWN.flow_gain(0.2e-3, 2.5e5)))
    assert KNOWN.flow_gain(1.2e-3, 2.5e5) == 0.0            # beyond the last knot: flat
    assert KNOWN.flow_gain(0.15e-3, 101_325.0) == 0.0       # no air flows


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


@pytest.mark.slow
def test_identified_on_the_rig_the_estimate_is_within_5_percent_of_the_sensor():
    # Identified with staircases at the six table pressures above 0 (the valve passes no
    # air at 0 MPa); checked at openings between the identified ones, on other trials.
    bench = OfflineBench(ExperimentConfig(seed=3))
    samples = identify(bench, (0.05, 0.10, 0.15, 0.20, 0.25, 0.30))
    fitted, rms_rel = FlowCharacteristic.fit(samples.position_m, samples.upstream_pressure_pa,
                                             samples.mass_flow_kg_s)
    openings = tuple(np.array([0.03, 0.05, 0.07, 0.09, 0.11, 0.13, 0.17, 0.21, 0.27, 0.33,
                               0.39, 0.7]) * 1e-3)
    report = []
    windows = plateau_windows(len(openings), 0.05, 0.015,        # identify's defaults
                              bench.config.sample_rate_hz)
    for p in (0.05, 0.10, 0.15, 0.20, 0.25, 0.30):
        true = {}
        bench.on_sample = lambda k, valve: true.__setitem__(k, valve.mass_flow)
        check = identify(bench, (p,), openings)
        bench.on_sample = None
        estimate = fitted.mass_flow(check.position_m, check.upstream_pressure_pa)
        full = check.mass_flow_kg_s.max()
        large = check.mass_flow_kg_s >= 0.1 * full
        rel = np.abs(estimate - check.mass_flow_kg_s)[large] / check.mass_flow_kg_s[large]
        # Below 10 % of the full flow a plateau's one or two readings carry the sensor's
        # 5 mg/s of noise, 0.5 % of the full flow at 0.05 MPa: there the estimate is
        # checked against the simulated flow over the same window (a test may read it; the
        # package never does), which the readings would bury.
        position = check.traces[0][0]
        kept = {float(np.mean(position[w])): w for w in windows}
        truth = np.array([np.mean([true[k] for k in range(kept[y].start, kept[y].stop)])
                          for y in check.position_m])
        small = np.abs(estimate - truth)[~large] / full
        report.append((p, large.sum(), rel.max(), small.max() if small.size else 0.0))
    print('\nflow characteristic: %d samples (%d plateaus unsteady), rms %.2f %%, b %.2f; '
          'worst per MPa (samples >= 10 %% FS, of reading; below, of FS against the '
          'simulated flow): %s' % (
              samples.position_m.size, samples.unsteady, 100 * rms_rel, fitted.critical_ratio,
              ', '.join('%.2f: %d %.2f %% %.2f %%' % (p, n, 100 * r, 100 * s)
                        for p, n, r, s in report)))
    for p, n, rel_max, small_max in report:
        assert n >= 3, p
        assert rel_max <= 0.05, p          # within 5 % of the reading, above 10 % FS
        # Below, within 1 % FS of the simulated flow: each conductance near the seat rests on
        # a few plateaus of one or two readings (5 mg/s RMS each, 0.5 % FS at 0.05 MPa), so
        # the fit's own noise there is some 0.25 % FS; 1 % FS is 4 of those.
        assert small_max <= 0.01, p
    # The same trials' transients give the sensor's lag (the emulated sensor's is 1 ms).
    from poppet_valve_ros.controllers.flow_characteristic import fit_sensor_lag
    lag, _ = fit_sensor_lag(fitted, samples.traces, bench.config.sample_rate_hz)
    print(f'sensor lag fitted: {1e3 * lag:.1f} ms')
    assert lag == pytest.approx(1.0e-3, abs=0.3e-3)
