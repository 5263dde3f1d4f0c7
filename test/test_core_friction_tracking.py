"""The friction tracker: the hold's dither probes the poppet's friction (plain pytest)."""

import dataclasses
import math

import numpy as np
import pytest

from poppet_valve_ros.controllers.basis_feedforward import ReferenceBasis
from poppet_valve_ros.controllers.friction_tracking import adds_change
from poppet_valve_ros.controllers.friction_tracking import FrictionTracker
from poppet_valve_ros.controllers.friction_tracking import MAX_BASELINES
from poppet_valve_ros.controllers.friction_tracking import quadrature_current
from poppet_valve_ros.controllers.ilc import IlcUpdate
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.experiment.offline import ExperimentConfig
from poppet_valve_ros.experiment.offline import OfflineBench
from poppet_valve_ros.valve_model.params import ValveParams
from poppet_valve_ros.valve_model.params import VariationParams

RATE = 16_000.0
DITHER = 400.0
P = 250_000.0


def hold(n=800, amplitude=2e-6, in_phase=0.03, quadrature=0.01, phase=0.3, rate=RATE):
    """
    Position and current of a dithered hold: ``quadrature`` in phase with the velocity.

    The current of a sample is the one of half a sample before its position (the current
    held over the tick that ended with the position's measurement).
    """
    t = np.arange(n) / rate
    ti = t - 0.5 / rate
    w = 2 * math.pi * DITHER
    y = 4e-5 + amplitude * np.sin(w * t + phase)
    i = 0.1 + in_phase * np.sin(w * ti + phase) + quadrature * np.cos(w * ti + phase)
    return y, i


@pytest.mark.parametrize('rate', [16_000.0, 2_000.0])
def test_quadrature_current_is_the_current_in_phase_with_the_velocity(rate):
    y, i = hold(n=int(0.05 * rate), rate=rate)
    g, amplitude = quadrature_current(y, i, DITHER, rate)
    assert g == pytest.approx(0.01, rel=1e-9)
    assert amplitude == pytest.approx(2e-6, rel=1e-9)
    # A creep of the hold (a linear trend) is no harmonic.
    ramp = np.linspace(0.0, 1.0, y.size)
    g, amplitude = quadrature_current(y + 1e-6 * ramp, i + 0.01 * ramp, DITHER, rate)
    assert g == pytest.approx(0.01, rel=1e-9)
    assert amplitude == pytest.approx(2e-6, rel=1e-9)
    # A current lagging the position (negative damping) reads negative.
    g, _ = quadrature_current(y, 0.1 - (i - 0.1), DITHER, rate)
    assert g == pytest.approx(-0.01, rel=1e-9)
    # Taken at the position's time, the current reads as the samples give it.
    i = 0.1 + 0.03 * (y - 4e-5) / 2e-6
    assert quadrature_current(y, i, DITHER, rate, current_delay_samples=0.0)[0] == \
        pytest.approx(0.0, abs=1e-12)
    assert quadrature_current(y, i, DITHER, rate)[0] == pytest.approx(
        0.03 * math.sin(2 * math.pi * DITHER / rate * 0.5), rel=1e-9)


def test_quadrature_current_takes_whole_periods_at_the_window_end():
    y, i = hold(n=830)                   # 20.75 periods: the first 30 samples are left out
    y[:30] = i[:30] = 1e3
    g, amplitude = quadrature_current(y, i, DITHER, RATE)
    assert g == pytest.approx(0.01, rel=1e-9)
    assert amplitude == pytest.approx(2e-6, rel=1e-9)


def test_quadrature_current_is_nan_without_a_period_or_with_nan():
    y, i = hold(n=39)
    assert all(math.isnan(v) for v in quadrature_current(y, i, DITHER, RATE))
    y, i = hold()
    i[-1] = math.nan
    assert all(math.isnan(v) for v in quadrature_current(y, i, DITHER, RATE))


def probe(tracker, quadrature, pressure=P, start=4e-5, time_s=0.0, **kwargs):
    y, i = hold(quadrature=quadrature, **kwargs)
    tracker.probe(pressure, start, y, i, DITHER, time_s)
    return tracker.last_probe_a


def test_the_change_is_pi_over_4_of_the_quadrature_current_above_the_baseline():
    tracker = FrictionTracker(RATE, baseline_probes=3)
    assert probe(tracker, 0.010) == 0.0          # the first probe makes the baseline
    assert probe(tracker, 0.012) == pytest.approx(0.25 * math.pi * 0.002)
    assert probe(tracker, 0.011) == pytest.approx(0.25 * math.pi * 0.0)
    assert tracker.baseline_a(P, 4e-5) == pytest.approx(0.011)
    # Three probes made it: it stays.
    assert probe(tracker, 0.013) == pytest.approx(0.25 * math.pi * 0.002)
    assert tracker.baseline_a(P, 4e-5) == pytest.approx(0.011)
    assert tracker.probes == 4 and not tracker.refused


def test_a_holds_changes_are_filtered_by_the_drift_and_the_probes_noise():
    """The scalar Kalman filter: the gain of the drift's variance against the noise's."""
    # Noise over the hold's 800 samples equal to the drift: R = 1e-6 A^2 = drift_a^2.
    tracker = FrictionTracker(RATE, drift_a=1e-3, drift_time_s=1.0,
                              probe_noise_a=math.sqrt(0.5e-6))
    y, i = hold(quadrature=0.010)
    assert tracker.probe(P, 4e-5, y, i, DITHER, 0.0) == 0.0     # prior 0, variance 0.5e-6
    # Long after (the drift forgotten: variance 1e-6 again): half of the probe's change.
    y, i = hold(quadrature=0.012)
    first = tracker.probe(P, 4e-5, y, i, DITHER, 100.0)
    raw = tracker.last_probe_a
    assert raw == pytest.approx(0.25 * math.pi * 0.002)          # above the first
    assert first == pytest.approx(0.5 * raw)
    # At once after (nothing drifted, variance 0.5e-6): a third of the way to the next.
    y, i = hold(quadrature=0.013)
    second = tracker.probe(P, 4e-5, y, i, DITHER, 100.0)
    assert second == pytest.approx(first + (tracker.last_probe_a - first) / 3.0)
    assert tracker.last_change_a == second
    # A quiet probe (tiny noise) is taken nearly as it is.
    quiet = FrictionTracker(RATE, probe_noise_a=1e-9)
    for q, t in ((0.010, 0.0), (0.012, 0.3)):
        y, i = hold(quadrature=q)
        quiet.probe(P, 4e-5, y, i, DITHER, t)
    assert quiet.last_change_a == pytest.approx(quiet.last_probe_a, rel=1e-6)


def test_holds_at_other_pressures_or_positions_have_baselines_of_their_own():
    tracker = FrictionTracker(RATE)
    probe(tracker, 0.010)
    assert probe(tracker, 0.011, pressure=1.04 * P) == pytest.approx(0.25 * math.pi * 0.001)
    assert probe(tracker, 0.012, pressure=1.2 * P) == 0.0      # another pressure
    assert probe(tracker, 0.013, start=5e-5) == 0.0            # another start position
    assert tracker.baseline_a(1.2 * P, 4e-5) == pytest.approx(0.012)
    assert tracker.baseline_a(2.0 * P, 4e-5) is None
    for k in range(MAX_BASELINES + 2):
        probe(tracker, 0.01, pressure=P * 1.5 ** (k + 1))
    assert len(tracker._holds) == MAX_BASELINES
    assert tracker.baseline_a(P, 4e-5) is None                 # the oldest dropped


def test_probes_that_tell_nothing_are_refused_with_a_reason():
    tracker = FrictionTracker(RATE)
    probe(tracker, 0.010)
    y, i = hold()
    assert tracker.probe(P, 4e-5, y, i, 0.0, 0.1) is None
    assert probe(tracker, 0.010, amplitude=1e-7) is None        # stuck
    i[5] = math.nan
    assert tracker.probe(P, 4e-5, y, i, DITHER, 0.2) is None
    assert probe(tracker, 0.020) is None                         # 7.9 mA: beyond 4 mA
    assert tracker.last_change_a is None and tracker.last_probe_a is None
    assert sorted(tracker.refused.values()) == [1, 1, 1, 1]
    assert any('stuck' in reason for reason in tracker.refused)
    # Nothing refused entered the baseline.
    assert tracker.baseline_a(P, 4e-5) == pytest.approx(0.010)
    assert tracker.probes == 1


def test_only_a_flow_profiles_general_trials_add_the_change():
    assert adds_change(True, 'general', True)
    for enabled, mode, flow in ((False, 'general', True), (True, 'table', True),
                                (True, 'none', True), (True, 'general', False)):
        assert not adds_change(enabled, mode, flow)


def test_wrong_settings_are_refused():
    for kwargs in ({'sample_rate_hz': 0.0}, {'sample_rate_hz': RATE, 'baseline_probes': 0},
                   {'sample_rate_hz': RATE, 'max_change_a': -1.0},
                   {'sample_rate_hz': RATE, 'drift_a': 0.0},
                   {'sample_rate_hz': RATE, 'drift_time_s': math.nan},
                   {'sample_rate_hz': RATE, 'probe_noise_a': -1e-3}):
        with pytest.raises(ValveConfigError):
            FrictionTracker(**kwargs)


def test_the_feedforward_follows_the_basis_friction_function():
    tracker = FrictionTracker(RATE)
    r = np.concatenate([np.full(100, 4e-5), np.linspace(4e-5, 3e-4, 200), np.full(100, 3e-4)])
    shape = ReferenceBasis(RATE).friction_shape(r)
    np.testing.assert_allclose(tracker.feedforward(-2e-3, r), -2e-3 * shape)
    column = ReferenceBasis(RATE).matrix(r)[:, 2]
    np.testing.assert_allclose(shape * 0.01, column)
    assert shape.max() > 0.99 and abs(shape[0]) < 1e-9 and abs(shape[-1]) < 1e-9


def quiet_bench():
    """Return an offline bench at 0.15 MPa on a rig without slow drifts (noise kept)."""
    params = dataclasses.replace(ValveParams(), variation=VariationParams(
        supply_drift=0.0, friction_drift=0.0))
    bench = OfflineBench(ExperimentConfig(params=params, seed=3))
    bench.set_supply(0.15e6)
    return bench


def trial(bench, row, friction_on):
    """Run one trial of ``row`` on the bench's loop, the friction's change added or not."""
    loop = bench.loop
    loop.set_table(None)
    loop.feedforward_override = lambda dp_init_pa: row
    loop.friction_feedforward = friction_on
    loop.request_trial()
    for _ in range(int(2.0 * RATE)):
        bench._step()
        if loop.completed:
            return loop.pop_completed()[0]
    raise AssertionError('no trial finished')


def test_on_the_emulated_valve_the_probe_follows_the_friction_and_the_trial_meets_it():
    bench = quiet_bench()
    loop, valve = bench.loop, bench.valve
    tracker = loop.friction
    zeros = np.zeros(len(bench.reference))
    for _ in range(tracker.baseline_probes):
        trial(bench, zeros, False)
    assert tracker.probes == tracker.baseline_probes and not tracker.refused
    coulomb = valve.params.poppet.coulomb_friction      # [N], 1 A per N (eq. 7's Kf)
    changes = {}
    for scale in (0.8, 1.0, 1.2):
        valve._friction_scale = scale
        trial(bench, zeros, False)              # the first hold at the new scale
        probes = []
        for _ in range(3):
            trial(bench, zeros, False)
            probes.append(tracker.last_change_a)
        changes[scale] = np.mean(probes)
    # The probe reads the change of the Coulomb friction (measured, 3 probes after a step:
    # raw 1.24 to 1.72 mA, filtered 1.18 to 1.48 mA for 1.6): within 30 %, near 0 at the
    # baseline.
    assert changes[0.8] == pytest.approx(-0.2 * coulomb, rel=0.3)
    assert changes[1.2] == pytest.approx(0.2 * coulomb, rel=0.3)
    assert abs(changes[1.0]) < 0.05 * coulomb
    # The trial adds it along its reference when friction_feedforward is on; the record
    # keeps the feedforward without it.
    valve._friction_scale = 0.8
    trial(bench, zeros, False)
    record = trial(bench, zeros, True)
    change = tracker.last_change_a
    assert change < -0.1 * coulomb
    np.testing.assert_array_equal(record.feedforward, zeros)
    np.testing.assert_allclose(loop._kc, tracker.feedforward(change, record.reference))
    trial(bench, zeros, False)
    assert loop._kc is None


def test_a_row_learned_at_one_friction_tracks_nearer_to_it_at_another_with_the_change():
    bench = quiet_bench()
    valve = bench.valve
    ilc = IlcUpdate(RATE)
    row = np.zeros(len(bench.reference))
    for _ in range(8):                        # the row learns the baseline's friction
        record = trial(bench, row, True)
        row = ilc.update(record.feedforward, record.error)
    learned = np.mean([trial(bench, row, True).error for _ in range(3)], axis=0)
    valve._friction_scale = 0.7
    trial(bench, row, True)                   # the hold settles at the new scale
    away = {}
    for on in (False, True, False, True):
        error = np.mean([trial(bench, row, on).error for _ in range(2)], axis=0)
        away.setdefault(on, []).append(float(np.sqrt(np.mean((error - learned) ** 2))))
        assert bench.loop.friction.last_change_a < -0.1 * valve.params.poppet.coulomb_friction
    # Measured: 1.08 and 1.10 um from the learned trials' error without, 0.82 and 0.78 with.
    assert max(away[True]) < 0.8 * min(away[False])
