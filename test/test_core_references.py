"""Reference trajectories and tracking metrics (RMSE in mm, overshoot, settling time)."""

import math

import numpy as np
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.metrics import overshoot, rmse_mm, settling_time
from poppet_valve_ros.references import (
    from_spec, multi_step, paper_reference, ramp, smooth_step)
import pytest

FS = 16_000.0


# -- references ---------------------------------------------------------------------------

def test_smooth_step_minimum_jerk():
    ref = smooth_step(0.1e-3, 0.5e-3, rise_time=4e-3, delay=0.02, duration=0.1)
    y = ref.positions
    assert len(ref) == 1600 and ref.sample_rate_hz == FS
    assert ref.start == 0.1e-3
    assert y[-1] == pytest.approx(0.5e-3, abs=1e-15)
    dy = np.diff(y)
    assert np.all(dy >= 0.0)                                   # monotonic
    k0, k1 = int(0.02 * FS), int(0.024 * FS)
    np.testing.assert_array_equal(y[:k0 + 1], 0.1e-3)          # still before the step
    np.testing.assert_allclose(y[k1:], 0.5e-3, atol=1e-15)     # reached, at rest
    # Minimum jerk s^3 (10 - 15 s + 6 s^2): zero velocity at both ends of the rise (the
    # first difference is O(h^3): 10 (1/64)^3 h = 4e-5 h against a peak step of
    # 15/8 h / 64 = 3e-2 h), half way at s = 1/2, peak speed 15/8 h / rise_time.
    assert dy[k0] < 2e-3 * dy.max() and dy[k1 - 1] < 2e-3 * dy.max()
    assert y[(k0 + k1) // 2] == pytest.approx(0.3e-3, rel=1e-12)
    assert dy.max() * FS == pytest.approx(15.0 / 8.0 * 0.4e-3 / 4e-3, rel=1e-3)


def test_smooth_step_down():
    y = smooth_step(0.3e-3, 0.0, rise_time=2e-3).positions
    # Monotonic up to float rounding of 0.3e-3 - 0.3e-3 * 1.0 (2.7e-19 m seen).
    assert np.all(np.diff(y) <= 1e-18)
    assert y[0] == 0.3e-3 and abs(y[-1]) < 1e-15


def test_paper_reference():
    ref = paper_reference()
    # 0.2 s at 16 kHz (references.py PAPER_REFERENCE, the paper's Sec. VI trial length).
    assert len(ref) == 3200 and ref.sample_rate_hz == FS and ref.name == 'paper'
    assert ref.duration == pytest.approx(0.2)
    assert ref.start == pytest.approx(0.04e-3)
    assert ref.positions[-1] == pytest.approx(0.32e-3)
    assert np.all(np.diff(ref.positions) >= 0.0)
    assert len(paper_reference(1_000.0)) == 200


def test_ramp():
    ref = ramp(0.0, 0.2e-3, ramp_time=0.01, delay=0.02, duration=0.05)
    y = ref.positions
    t = np.arange(len(y)) / FS
    inside = (t > 0.02) & (t < 0.03)
    # Slope 0.2 mm / 10 ms = 0.02 m/s, by hand.
    np.testing.assert_allclose(np.diff(y)[inside[:-1] & inside[1:]] * FS, 0.02, rtol=1e-9)
    assert y[0] == 0.0 and y[-1] == pytest.approx(0.2e-3)


def test_multi_step_reaches_each_level():
    levels = [0.0, 0.2e-3, 0.1e-3, 0.4e-3]
    times = [0.01, 0.05, 0.1]
    ref = multi_step(levels, times, rise_time=5e-3, duration=0.15)
    y = ref.positions
    for level, t_end in zip(levels, [0.01, 0.05, 0.1, 0.15]):
        assert y[int(t_end * FS) - 1] == pytest.approx(level, abs=1e-15)


@pytest.mark.parametrize('kwargs', [
    {'levels': [0.0, 1e-4], 'times': [0.01, 0.02]},          # one time too many
    {'levels': [0.0, math.nan], 'times': [0.01]},
    {'levels': [0.0, 1e-4, 0.0], 'times': [0.05, 0.01]},      # not increasing
    {'levels': [0.0, 1e-4], 'times': [0.5]},                  # beyond the duration
    {'levels': [0.0, 1e-4], 'times': [0.01], 'rise_time': 0.0},
])
def test_multi_step_rejects_bad_input(kwargs):
    args = {'rise_time': 1e-3, 'duration': 0.1, **kwargs}
    with pytest.raises(ValveConfigError):
        multi_step(**args)


def test_from_spec_builds_each_type():
    assert from_spec({'type': 'paper'}).name == 'paper'
    assert from_spec({}).name == 'paper'
    step = from_spec({'type': 'step', 'start': 0.0, 'end': 1e-4, 'rise_time': 2e-3})
    assert step.positions[-1] == pytest.approx(1e-4)
    assert len(from_spec({'type': 'ramp', 'start': 0.0, 'end': 1e-4, 'ramp_time': 0.01},
                         sample_rate_hz=1_000.0)) == 200
    multi = from_spec({'type': 'multi', 'levels': [0.0, 1e-4], 'times': [0.01],
                       'rise_time': 1e-3, 'duration': 0.05})
    assert len(multi) == 800


def test_from_spec_rejects_unknown_type():
    with pytest.raises(ValveConfigError, match='unknown'):
        from_spec({'type': 'sawtooth'})


@pytest.mark.parametrize('spec', [{'type': 'paper', 'amplitude': 1.0},
                                  {'type': 'step', 'start': 0.0, 'end': 1e-4,
                                   'rise_time': 1e-3, 'rise': 1e-3}])
def test_from_spec_rejects_unknown_keys(spec):
    with pytest.raises(ValveConfigError) as info:
        from_spec(spec)
    print(info.value)
    assert 'amplitude' in str(info.value) or "'rise'" in str(info.value)


def test_from_spec_unknown_key_message_says_unknown():
    with pytest.raises(ValveConfigError, match='unknown'):
        from_spec({'type': 'paper', 'amplitude': 1.0})


def test_from_spec_rejects_missing_keys():
    with pytest.raises(ValveConfigError):
        from_spec({'type': 'step', 'start': 0.0})


# -- metrics ------------------------------------------------------------------------------

def test_rmse_mm_of_known_signals():
    t = np.arange(1600) / FS
    # A sine of amplitude A over whole periods has RMS A / sqrt(2): 10 um -> 7.071 um.
    assert rmse_mm(1e-5 * np.sin(2 * np.pi * 100.0 * t)) == pytest.approx(
        1e-2 / math.sqrt(2.0), rel=1e-9)
    assert rmse_mm(np.full(10, -2e-6)) == pytest.approx(2e-3, rel=1e-12)
    assert rmse_mm([3e-6, 4e-6]) == pytest.approx(math.sqrt(12.5) * 1e-3, rel=1e-12)


@pytest.mark.parametrize('bad', [[], [0.0, math.nan], [math.inf]])
def test_rmse_rejects_empty_or_non_finite(bad):
    with pytest.raises(ValveConfigError):
        rmse_mm(bad)


def _step_response():
    # Hand-made: reference steps 0 -> 0.1 mm at sample 100; the response rises linearly
    # to 0.11 mm (10 % overshoot) at sample 200, then is 0.1015 mm (inside a 2 % band)
    # from sample 300 on.
    n = 1000
    ref = np.where(np.arange(n) >= 100, 1e-4, 0.0)
    y = np.zeros(n)
    y[100:200] = np.linspace(0.0, 1.1e-4, 100)
    y[200:300] = 1.1e-4
    y[300:] = 1.015e-4
    return ref, y


def test_overshoot_and_settling_time_hand_made():
    ref, y = _step_response()
    assert overshoot(ref, y) == pytest.approx(0.10, rel=1e-9)
    # Last sample outside the 2 % band is 299: settled (300 - 100) / 16 kHz = 12.5 ms.
    assert settling_time(ref, y, FS) == pytest.approx(200 / FS)
    # With a 1 % band the 1.5 % offset never settles: up to the end (900 samples).
    assert settling_time(ref, y, FS, band=0.01) == pytest.approx(900 / FS)


def test_overshoot_zero_and_downward_step():
    ref, y = _step_response()
    assert overshoot(ref, np.minimum(y, 0.9e-4)) == 0.0
    # Downward step 0.1 mm -> 0 with an undershoot to -0.02 mm: 20 %.
    ref_down = 1e-4 - ref
    y_down = 1e-4 - y * (0.12 / 0.11)
    y_down[200:300] = -2e-5
    assert overshoot(ref_down, y_down) == pytest.approx(0.2, rel=1e-6)


def test_metrics_reject_flat_reference():
    flat = np.zeros(100)
    with pytest.raises(ValveConfigError):
        overshoot(flat, flat)
    with pytest.raises(ValveConfigError):
        settling_time(flat, flat, FS)


def test_a_specs_name_tells_it_apart_by_its_type_and_keys():
    from poppet_valve_ros.references import spec_name
    ramp_10 = {'type': 'ramp', 'start': 4e-05, 'end': 0.00032, 'ramp_time': 0.01}
    assert spec_name(ramp_10) == 'ramp(end=0.00032, ramp_time=0.01, start=4e-05)'
    assert spec_name(dict(ramp_10, name='mine')) == spec_name(ramp_10)
    assert spec_name(dict(ramp_10, ramp_time=0.02)) != spec_name(ramp_10)
    assert spec_name({'type': 'paper'}) == 'paper'
    assert spec_name({'type': 'multi', 'levels': [1e-4, 2e-4], 'times': [0.02],
                      'rise_time': 4e-3, 'duration': 0.2}) == \
        'multi(duration=0.2, levels=[0.0001 0.0002], rise_time=0.004, times=[0.02])'
