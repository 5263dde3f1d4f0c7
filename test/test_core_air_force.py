"""The static air force identified from holding currents, and the stiffness gain of it."""

import numpy as np
from poppet_valve_ros.controllers.air_force import AirForce
from poppet_valve_ros.controllers.air_force import check_fade
from poppet_valve_ros.controllers.air_force import fade_weight
from poppet_valve_ros.controllers.air_force import NOZZLE_CRITICAL_RATIO
from poppet_valve_ros.controllers.air_force import SLOPE_STEP_M
from poppet_valve_ros.controllers.control_loop import ControlLoop
from poppet_valve_ros.controllers.flow_characteristic import FlowCharacteristic
from poppet_valve_ros.controllers.pid import PidGains
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.references import smooth_step
import pytest

P2 = 101_325.0
VALVE = FlowCharacteristic((0.0, 0.1e-3, 0.2e-3, 0.3e-3, 1.0e-3),
                           (1e-12, 1.5e-9, 4.5e-9, 6e-9, 6.3e-9), 0.4, P2)
#: A valve whose choked jet opens it: pressure force, jet momentum, jet thrust.
TRUE = (0.02, 7.0e-7, 3.0, -2.5e5)


def _samples(rng, noise=1e-4):
    y = np.tile(np.linspace(0.02e-3, 0.46e-3, 23), 6)
    p1 = P2 + np.repeat([0.05e6, 0.1e6, 0.15e6, 0.2e6, 0.25e6, 0.3e6], 23)
    i = AirForce(TRUE, VALVE).current(y, p1) + rng.normal(0.0, noise, y.size)
    return y, p1, i


def test_the_fit_recovers_the_coefficients_from_noisy_holding_currents():
    rng = np.random.default_rng(5)
    model, rms = AirForce.fit(VALVE, *_samples(rng))
    assert rms == pytest.approx(1e-4, rel=0.3)
    np.testing.assert_allclose(model.coefficients, TRUE, rtol=0.05)


def test_the_gain_cancels_the_negative_stiffness_and_nothing_else():
    air = AirForce(TRUE, VALVE)
    y = np.linspace(0.01e-3, 0.5e-3, 50)
    p1 = P2 + 0.3e6
    gain = air.stiffness_gain(y, p1)
    # At 0.11 mm the slope of the thrust minus the momentum: the conductance's slope (over
    # the same central difference) times the thrust's pressure term, plus the momentum's
    # (the flow at a choked p1 is the conductance times a constant of p1).
    slope_c = float(VALVE.conductance(y[10] + SLOPE_STEP_M)
                    - VALVE.conductance(y[10] - SLOPE_STEP_M)) / (2 * SLOPE_STEP_M)
    flow_per_c = VALVE.mass_flow(y[10], p1) / VALVE.conductance(y[10])
    expected = -(TRUE[2] * slope_c * flow_per_c
                 + TRUE[3] * slope_c * (NOZZLE_CRITICAL_RATIO * p1 - P2))
    print(f'\nstiffness gain at 0.11 mm, 0.30 MPa: {gain[10]:.0f} A/m (expected '
          f'{expected:.0f})')
    assert gain[10] == pytest.approx(expected, rel=1e-6)
    assert np.all(gain >= 0.0)
    assert gain[-1] < 0.1 * gain[10]               # flat map above 0.3 mm: little slope
    # At 0.05 MPa the jet is not choked (b* p1 < p2): the momentum stiffens, no gain.
    assert NOZZLE_CRITICAL_RATIO * (P2 + 0.05e6) < P2
    assert np.all(air.stiffness_gain(y, P2 + 0.05e6) == 0.0)


def test_the_pressure_gain_is_the_holding_currents_slope_in_the_upstream_pressure():
    air = AirForce(TRUE, VALVE)
    y = np.array([0.05e-3, 0.15e-3, 0.4e-3])
    p1 = P2 + 0.3e6
    gain = air.pressure_gain(y, p1)
    # Choked (p2/p1 below b), the flow is the conductance times rho_0 p_1: linear in p_1.
    # The slope is the seat's pressure force, the momentum's share and the thrust's.
    assert P2 / p1 < VALVE.critical_ratio
    flow_per_p = VALVE.mass_flow(y, p1) / p1
    expected = (TRUE[1] + TRUE[2] * flow_per_p
                + TRUE[3] * VALVE.conductance(y) * NOZZLE_CRITICAL_RATIO)
    print(f'\npressure gain at 0.05/0.15/0.40 mm, 0.30 MPa: {1e6 * gain} mA/kPa')
    np.testing.assert_allclose(gain, expected, rtol=1e-6)
    # Below the choke of the nozzle's thrust (b* p1 < p2) only the seat and the momentum.
    p_low = P2 + 0.05e6
    assert NOZZLE_CRITICAL_RATIO * (p_low + 1e3) < P2
    low = air.pressure_gain(y, p_low)
    delta = 1e3
    momentum = TRUE[2] * (VALVE.mass_flow(y, p_low + delta)
                          - VALVE.mass_flow(y, p_low - delta)) / (2 * delta)
    np.testing.assert_allclose(low, TRUE[1] + momentum, rtol=1e-9)


def test_the_pressure_feedforward_fades_in_over_the_trials_pressure_difference():
    air = AirForce(TRUE, VALVE)
    y = np.array([0.05e-3, 0.15e-3, 0.4e-3])
    whole = air.pressure_feedforward(0.8)
    faded = air.pressure_feedforward(0.8, (0.05e6, 0.10e6))
    for dp, weight in ((0.0, 0.0), (0.05e6, 0.0), (0.06e6, 0.2), (0.075e6, 0.5),
                       (0.10e6, 1.0), (0.3e6, 1.0)):
        expected = 0.8 * air.pressure_gain(y, P2 + dp)
        np.testing.assert_allclose(whole(y, P2 + dp), expected, rtol=1e-12)
        np.testing.assert_allclose(faded(y, P2 + dp), weight * expected, rtol=1e-9, atol=0.0)
        assert fade_weight((0.05e6, 0.10e6), dp) == pytest.approx(weight)
    assert np.all(np.abs(air.pressure_gain(y, P2 + 0.3e6)) > 1.0e-6)   # [A/Pa]
    assert fade_weight((), 0.0) == 1.0
    assert air.pressure_feedforward(0.0, (0.05e6, 0.10e6)) is None


@pytest.mark.parametrize('fade', [[1.0], [2.0e5, 1.0e5], [1.0e5, 1.0e5], [-1.0, 1.0e5],
                                  [float('nan'), 1.0e5], [0.0, float('inf')], ['a', 'b'],
                                  [1.0, 2.0, 3.0]])
def test_a_broken_fade_is_refused_with_its_reason(fade):
    with pytest.raises(ValveConfigError, match='fade must be'):
        check_fade(fade)
    with pytest.raises(ValveConfigError, match='fade must be'):
        AirForce(TRUE, VALVE).pressure_feedforward(1.0, fade)


@pytest.mark.parametrize('args, match', [
    (((1.0, 2.0), VALVE), '4 finite coefficients'),
    (((1.0, 2.0, float('nan'), 0.0), VALVE), '4 finite coefficients'),
])
def test_a_broken_model_is_refused(args, match):
    with pytest.raises(ValveConfigError, match=match):
        AirForce(*args)


def test_samples_of_too_few_pressures_leave_the_model_undetermined():
    y = np.linspace(0.02e-3, 0.46e-3, 23)
    rng = np.random.default_rng(1)
    # One pressure, sagging a little with the flow: a fit would run, and mean nothing.
    sag = P2 + 0.25e6 - 3e3 * rng.random(y.size)
    with pytest.raises(ValveConfigError, match='1 pressure levels, 1 with a choked jet'):
        AirForce.fit(VALVE, y, sag, rng.random(y.size))
    # Three pressures, one of them choked (0.1 MPa is not): the thrust is undetermined.
    p1 = P2 + np.repeat([0.03e6, 0.06e6, 0.2e6], 23)
    with pytest.raises(ValveConfigError, match='3 pressure levels, 1 with a choked jet'):
        AirForce.fit(VALVE, np.tile(y, 3), p1, np.zeros(p1.size))
    with pytest.raises(ValveConfigError, match='>= 8 samples'):
        AirForce.fit(VALVE, y[:4], y[:4], y[:4])


def test_the_loop_adds_the_gain_times_the_error_along_the_reference():
    rate = 2_000.0
    ref = smooth_step(4e-5, 3.2e-4, 4e-3, 0.02, 0.05, rate)
    gains = PidGains(0.0, 0.0, 0.0, 1e-3)          # no PID: what is added shows alone

    def run(stiffness):
        loop = ControlLoop(ref, gains=gains, dither_amplitude=0.0, hold_time=0.005,
                           pressure_window=0.005, settle_time=0.005)
        loop.stiffness = stiffness
        loop.enable()
        loop.request_trial()
        out = {}
        for _ in range(400):
            k = loop.trial_sample
            y = loop.last_reference_m - 1e-5
            u = loop.step(y, P2 + 0.2e6)
            if k >= 0:
                out[k] = (u, ref.positions[k] - y)
        return out

    plain = run(None)
    ks = run(lambda y, p: np.full(np.shape(y), 100.0) * (p > P2 + 0.1e6))
    assert len(plain) == len(ref) and set(plain) == set(ks)
    assert all(u == 0.0 for u, _ in plain.values())
    np.testing.assert_allclose([u for u, _ in ks.values()],
                               [100.0 * e for _, e in ks.values()], rtol=1e-12)
