"""Nominal plant (eq. 7), loop figures (Sec. VI-C), Tustin PID (eq. 8) and dither."""

import math

import numpy as np
from poppet_valve_ros.analysis.loop import loop_figures
from poppet_valve_ros.controllers.dither import Dither
from poppet_valve_ros.controllers.pid import PidController, PidGains
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.valve_model.nominal import NominalPlant
import pytest
from scipy.signal import cont2discrete, freqz

FS = 16_000.0
T = 1.0 / FS

#: Figures of the paper's loop (PID of Sec. VI-C on the nominal plant of eq. 7), computed
#: for the continuous loop in SI units and rounded; doc/method.md lists what
#: ``loop_figures`` gives, continuous and at 16 kHz.
LOOP_FIGURES = {
    'sensitivity_bandwidth_hz': 41.5,
    'gain_crossover_hz': 64.0,
    'phase_margin_deg': 51.0,
    'gain_margin_db': 9.9,
    'process_sensitivity_peak': 2.4e-3,
    'process_sensitivity_peak_hz': 18.0,
}


# -- nominal plant ----------------------------------------------------------------------

@pytest.mark.parametrize('rate', [None, FS], ids=['continuous', '16kHz'])
def test_loop_figures_match_the_paper_loop(rate):
    figures = loop_figures(sample_rate_hz=rate)
    print(rate, figures)
    for name, expected in LOOP_FIGURES.items():
        got = getattr(figures, name)
        # Within 5 %: the figures are rounded, and the 16 kHz loop differs by up to 2.4 %.
        assert got == pytest.approx(expected, rel=0.05), name


def test_discretised_loop_close_to_continuous():
    cont = loop_figures()
    disc = loop_figures(sample_rate_hz=FS)
    # The ZOH adds half a sample of phase lag: 360 * 64 Hz * T / 2 = 0.72 deg at crossover.
    assert 0.0 < cont.phase_margin_deg - disc.phase_margin_deg < 1.5
    assert disc.gain_crossover_hz == pytest.approx(cont.gain_crossover_hz, rel=1e-3)


def test_plant_delay_is_14_samples_at_16khz():
    # The paper's dead time tau = 8.75e-4 s is exactly 14 samples at 16 kHz.
    plant = NominalPlant()
    assert plant.delay_samples(FS) == 14
    assert plant.delay_samples(1_000.0) == 1  # 0.875 samples rounds to 1


def test_zoh_coefficients_equal_scipy():
    plant = NominalPlant()
    (b1, b2), (a1, a2) = plant.zoh_coefficients(FS)
    # Reference: scipy.signal.cont2discrete of 1 / (s (M s + D)), method 'zoh'.
    num, den, _ = cont2discrete(([1.0], [plant.mass, plant.damping, 0.0]), T, method='zoh')
    num = np.ravel(num)
    assert num[0] == pytest.approx(0.0, abs=1e-20)
    np.testing.assert_allclose([b1, b2], num[1:], rtol=1e-9)
    np.testing.assert_allclose([1.0, a1, a2], den, rtol=1e-12)


def test_discrete_response_equals_freqz_with_delay():
    plant = NominalPlant()
    (b1, b2), (a1, a2) = plant.zoh_coefficients(FS)
    f = np.array([1.0, 18.0, 64.0, 500.0, 5_000.0])
    b = np.zeros(17)
    b[15], b[16] = b1, b2       # z^-14 (dead time) times (b1 z^-1 + b2 z^-2)
    _, h = freqz(b, [1.0, a1, a2], worN=f, fs=FS)
    np.testing.assert_allclose(plant.discrete_response(2 * np.pi * f, FS), h, rtol=1e-9)


def test_continuous_plant_response_hand_computed():
    plant = NominalPlant()
    w = 2 * np.pi * 10.0
    g = plant.frequency_response(w)
    # |G| = 1 / (w sqrt((M w)^2 + D^2)); hand computation at 10 Hz.
    assert abs(g) == pytest.approx(1.0 / (w * math.hypot(2.7e-3 * w, 1.0)), rel=1e-12)
    assert plant.inverse_response(w) * g == pytest.approx(1.0, rel=1e-12)


@pytest.mark.parametrize('field', ['mass', 'damping', 'force_constant', 'dead_time'])
@pytest.mark.parametrize('value', [-1.0, math.nan, math.inf])
def test_plant_rejects_bad_values(field, value):
    with pytest.raises(ValveConfigError, match=field):
        NominalPlant(**{field: value})


# -- PID ----------------------------------------------------------------------------------

def test_pid_first_samples_hand_computed():
    # Hand computation of the Tustin recursion for a constant error E from rest:
    #   I_k = I_{k-1} + Ki T / 2 (e_k + e_{k-1})
    #   D_k = (2 td - T) / (2 td + T) D_{k-1} + 2 Kd / (2 td + T) (e_k - e_{k-1})
    # with Kp = 442, Ki = 1e4, Kd = 0.819, td = 6.6e-4, T = 62.5 us, E = 1e-4 m:
    #   Kp E = 0.0442, Ki T E / 2 = 3.125e-5, 2 Kd E / (2 td + T) = 1.638e-4 / 1.3825e-3
    #   = 0.118481, pole = 1.2575e-3 / 1.3825e-3 = 0.909584.
    pid = PidController(current_limit=2.0)
    e = 1e-4
    out = [pid.update(e, 0.0) for _ in range(3)]
    d0 = 1.638e-4 / 1.3825e-3
    pole = 1.2575e-3 / 1.3825e-3
    expected = [0.0442 + 3.125e-5 + d0,
                0.0442 + 3 * 3.125e-5 + pole * d0,
                0.0442 + 5 * 3.125e-5 + pole ** 2 * d0]
    print('PID step samples', out)
    np.testing.assert_allclose(out, expected, rtol=1e-12)
    assert pid.integral == pytest.approx(5 * 3.125e-5, rel=1e-12)


def _impulse_response_of_update(n=4096):
    pid = PidController(current_limit=1e9)
    e = np.zeros(n)
    e[0] = 1.0
    return np.array([pid.update(x, 0.0) for x in e])


def test_pid_discrete_response_matches_update_recursion():
    # The impulse response h of update() has an integrator tail (Ki T); its first
    # difference g = (1 - z^-1) h decays (pole 0.91), so C(e^jwT) = G(w) / (1 - e^-jwT).
    h = _impulse_response_of_update()
    g = np.diff(np.concatenate([[0.0], h]))
    assert abs(g[-1]) < 1e-12
    f = np.array([2.0, 20.0, 64.0, 400.0, 3_000.0, 7_000.0])
    _, gw = freqz(g, [1.0], worN=f, fs=FS)
    c_rec = gw / (1.0 - np.exp(-2j * np.pi * f / FS))
    c_doc = PidGains().discrete_response(2 * np.pi * f, FS)
    np.testing.assert_allclose(c_doc, c_rec, rtol=1e-8)
    # Tustin keeps the continuous response at low frequency (within 1 % below 100 Hz).
    c_cont = PidGains().frequency_response(2 * np.pi * f[:3])
    np.testing.assert_allclose(c_doc[:3], c_cont, rtol=1e-2)


def test_filter_error_equals_update_in_linear_region():
    rng = np.random.default_rng(7)
    e = 2e-5 * np.cumsum(rng.standard_normal(2000)) / 40.0
    pid = PidController(current_limit=2.0)
    seq = np.array([pid.update(x, 0.0) for x in e])
    assert np.max(np.abs(seq)) < 2.0      # stayed linear
    np.testing.assert_allclose(pid.filter_error(e), seq, rtol=1e-10, atol=1e-14)


def _naive_pid_integral(error, limit=2.0):
    """Return the integral of a Tustin PID without anti-windup (reference for the test)."""
    ki_half_t = PidGains().ki * T / 2.0
    integral, last = 0.0, 0.0
    for e in error:
        integral += ki_half_t * (e + last)
        last = e
    return integral


def test_pid_saturation_and_no_windup():
    pid = PidController(current_limit=2.0)
    big = 0.01                                 # Kp e = 4.4 A > limit
    out = [pid.update(big, 0.0) for _ in range(8000)]   # 0.5 s in saturation
    assert max(out) == 2.0 and min(out) == 2.0
    assert pid.is_saturated
    # Without anti-windup the integral would reach Ki e t = 1e4 * 0.01 * 0.5 = 50 A.
    assert _naive_pid_integral([big] * 8000) == pytest.approx(50.0, rel=1e-3)
    assert abs(pid.integral) <= 2.0
    # Error reverses to -1 mm (Kp e = -0.44 A): the output leaves +limit at once and is
    # inside the limits once the derivative kick has decayed (0.91^k, ~50 samples).
    after = np.array([pid.update(-1e-3, 0.0) for _ in range(200)])
    assert after[0] < 2.0
    inside = np.flatnonzero(np.abs(after) < 2.0)
    print('samples until the output leaves the limit:', inside[0])
    assert inside[0] < 100
    assert np.all(after[100:] < 0.0) and np.all(after[100:] > -2.0)
    # A naive integrator (50 A) would hold +limit for 50 / (Ki 1e-3) = 5 s instead.


def test_pid_negative_limit_and_feedforward_before_limit():
    pid = PidController(current_limit=1.5)
    assert pid.update(-1.0, 0.0) == -1.5
    pid.reset()
    assert pid.update(0.0, 0.0, feedforward=5.0) == 1.5
    assert pid.is_saturated
    pid.reset()
    assert pid.update(0.0, 0.0, feedforward=0.25) == 0.25
    assert not pid.is_saturated


@pytest.mark.parametrize('kwargs', [{'sample_rate_hz': 0.0}, {'sample_rate_hz': math.nan},
                                    {'current_limit': 0.0}, {'current_limit': math.inf}])
def test_pid_rejects_bad_settings(kwargs):
    with pytest.raises(ValveConfigError):
        PidController(**kwargs)


@pytest.mark.parametrize('name', ['kp', 'ki', 'kd', 'td'])
def test_pid_gains_reject_negative_and_nan(name):
    with pytest.raises(ValveConfigError, match=name):
        PidGains(**{name: -1.0})
    with pytest.raises(ValveConfigError, match=name):
        PidGains(**{name: math.nan})


# -- dither -------------------------------------------------------------------------------

def test_dither_amplitude_and_400hz_peak():
    dither = Dither(amplitude=0.04, frequency_hz=400.0, sample_rate_hz=FS)
    n = 1600                                  # 0.1 s: exactly 40 periods of 400 Hz
    x = np.array([dither.next() for _ in range(n)])
    spectrum = np.abs(np.fft.rfft(x)) * 2.0 / n
    freq = np.fft.rfftfreq(n, T)
    k = int(np.argmax(spectrum))
    print('dither peak', freq[k], 'Hz', spectrum[k], 'A')
    assert freq[k] == pytest.approx(400.0)
    assert spectrum[k] == pytest.approx(0.04, rel=1e-6)
    assert np.max(np.abs(x)) == pytest.approx(0.04, rel=1e-6)
    # Continuous across calls: the next sample starts the 41st period (sin 0 = 0).
    assert dither.next() == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize('rate, frequency, period', [(16_000.0, 400.0, 40),
                                                     (2_000.0, 400.0, 5),
                                                     (1_000.0, 400.0, 2.5)])
def test_dither_marks_one_sample_per_period_nearest_its_start(rate, frequency, period):
    dither = Dither(amplitude=0.04, frequency_hz=frequency, sample_rate_hz=rate)
    step = 2.0 * math.pi * frequency / rate
    starts, phases = [], []
    for k in range(4000):
        if dither.at_period_start():
            starts.append(k)
            phases.append(dither.phase)
        dither.next()
    # One sample in every period (over 4000 samples 4000 / period of them) ...
    assert len(starts) == pytest.approx(4000 / period, abs=1)
    assert np.all(np.diff(starts) >= math.floor(period))
    assert np.all(np.diff(starts) <= math.ceil(period))
    # ... the one within half a step of the period's start (the phase's 0 modulo 2 pi).
    distance = np.minimum(np.array(phases), 2.0 * math.pi - np.array(phases))
    assert np.all(distance <= 0.5 * step + 1e-9)
    if float(period).is_integer():      # a whole period: always its first sample
        assert starts == list(range(0, 4000, int(period)))


def test_dither_without_amplitude_has_no_period_to_wait_for():
    dither = Dither(amplitude=0.0)
    for _ in range(41):               # every sample of a 400 Hz period at 16 kHz, and one
        assert dither.at_period_start()
        dither.next()


def test_dither_zero_amplitude_is_silent():
    dither = Dither(amplitude=0.0)
    assert all(dither.next() == 0.0 for _ in range(100))


@pytest.mark.parametrize('kwargs', [{'amplitude': -0.01}, {'amplitude': math.nan},
                                    {'frequency_hz': 0.0}, {'frequency_hz': 8_000.0},
                                    {'frequency_hz': 9_000.0}, {'frequency_hz': math.inf}])
def test_dither_rejects_bad_values(kwargs):
    with pytest.raises(ValveConfigError):
        Dither(**kwargs)
