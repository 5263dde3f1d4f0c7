"""Lookup table of feedforward rows: eq. (6) interpolation, validation, resampling, I/O."""

import json
import math

import numpy as np
from poppet_valve_ros.controllers.lookup_table import LookupTable, PAPER_PRESSURES_PA
from poppet_valve_ros.errors import ValveConfigError
import pytest

FS = 16_000.0
N = 3200


def _rows(n_rows=2, n=N, seed=3):
    return np.random.default_rng(seed).uniform(-0.5, 0.5, (n_rows, n))


# -- eq. (6) ------------------------------------------------------------------------------

def test_midpoint_is_exact_mean_of_neighbours():
    rows = _rows()
    table = LookupTable([250e3, 300e3], rows, FS)
    # Eq. (6) of the paper: at 0.275 MPa the feedforward is the mean of both rows.
    np.testing.assert_array_equal(table.interpolate(275e3), (rows[0] + rows[1]) / 2.0)


def test_paper_table_midpoints_are_means():
    rows = _rows(7)
    table = LookupTable(PAPER_PRESSURES_PA, rows, FS)
    for k in range(6):
        mid = (PAPER_PRESSURES_PA[k] + PAPER_PRESSURES_PA[k + 1]) / 2.0
        np.testing.assert_array_equal(table.interpolate(mid), (rows[k] + rows[k + 1]) / 2.0)


@pytest.mark.parametrize('p, w', [(260e3, 0.2), (262.5e3, 0.25), (290e3, 0.8)])
def test_linear_weights_between_rows(p, w):
    rows = _rows()
    table = LookupTable([250e3, 300e3], rows, FS)
    # Linear interpolation (generalised eq. 6), weights by hand: w = (p - P1) / (P2 - P1).
    np.testing.assert_allclose(table.interpolate(p), (1 - w) * rows[0] + w * rows[1],
                               rtol=1e-12, atol=1e-15)


def test_at_table_pressure_returns_that_row():
    rows = _rows(3)
    table = LookupTable([0.0, 250e3, 300e3], rows, FS)
    for k, p in enumerate(table.pressures_pa):
        np.testing.assert_array_equal(table.interpolate(p), rows[k])


def test_outside_clamp_returns_end_rows():
    rows = _rows()
    table = LookupTable([100e3, 300e3], rows, FS)
    np.testing.assert_array_equal(table.interpolate(0.0), rows[0])
    np.testing.assert_array_equal(table.interpolate(-5.0), rows[0])
    np.testing.assert_array_equal(table.interpolate(450e3), rows[1])


def test_outside_error_policy_raises_inside_does_not():
    rows = _rows()
    table = LookupTable([100e3, 300e3], rows, FS, extrapolation='error')
    with pytest.raises(ValveConfigError, match='outside'):
        table.interpolate(50e3)
    with pytest.raises(ValveConfigError, match='outside'):
        table.interpolate(300_001.0)
    np.testing.assert_array_equal(table.interpolate(300e3), rows[1])
    np.testing.assert_array_equal(table.interpolate(100e3), rows[0])


@pytest.mark.parametrize('p', [math.nan, math.inf, -math.inf])
def test_interpolate_rejects_non_finite_pressure(p):
    table = LookupTable([0.0, 300e3], _rows(), FS)
    with pytest.raises(ValveConfigError):
        table.interpolate(p)


def test_interpolated_row_is_a_copy():
    rows = _rows()
    table = LookupTable([0.0, 300e3], rows, FS)
    out = table.interpolate(0.0)
    out[:] = 99.0
    np.testing.assert_array_equal(table.rows[0], rows[0])


# -- validation ---------------------------------------------------------------------------

@pytest.mark.parametrize('pressures', [[300e3, 250e3], [250e3, 250e3], [0.0, math.nan],
                                       [0.0, math.inf], [-1.0, 100e3], []],
                         ids=['unsorted', 'duplicate', 'nan', 'inf', 'negative', 'empty'])
def test_rejects_bad_pressures(pressures):
    with pytest.raises(ValveConfigError):
        LookupTable(pressures, np.zeros((len(pressures), 10)), FS)


@pytest.mark.parametrize('rows', [[[0.0, 1.0], [0.0]], np.zeros((3, 10)), np.zeros(10),
                                  np.zeros((2, 0)), np.zeros((2, 3, 4))],
                         ids=['ragged', 'too-many-rows', '1-d', 'no-samples', '3-d'])
def test_rejects_rows_of_wrong_shape(rows):
    with pytest.raises(ValveConfigError):
        LookupTable([0.0, 100e3], rows, FS)


@pytest.mark.parametrize('bad', [math.nan, math.inf, -math.inf])
def test_rejects_non_finite_values_and_names_the_row(bad):
    rows = np.zeros((3, 10))
    rows[1, 4] = bad
    with pytest.raises(ValveConfigError, match='row 1') as info:
        LookupTable([0.0, 100e3, 200e3], rows, FS)
    assert 'sample 4' in str(info.value)


def test_rejects_values_beyond_current_limit():
    rows = np.zeros((2, 10))
    rows[0, 3] = -2.5
    with pytest.raises(ValveConfigError, match='current limit'):
        LookupTable([0.0, 100e3], rows, FS, current_limit=2.0)
    rows[0, 3] = -2.0                         # on the limit is allowed
    LookupTable([0.0, 100e3], rows, FS, current_limit=2.0)


@pytest.mark.parametrize('rate', [0.0, -16e3, math.nan, math.inf])
def test_rejects_bad_rate(rate):
    with pytest.raises(ValveConfigError, match='sample_rate_hz'):
        LookupTable([0.0], np.zeros((1, 10)), rate)


def test_rejects_bad_policy():
    with pytest.raises(ValveConfigError, match='extrapolation'):
        LookupTable([0.0], np.zeros((1, 10)), FS, extrapolation='extrapolate')


def test_with_row_validates_and_returns_new_table():
    table = LookupTable.zeros((0.0, 100e3), n_samples=10)
    new = table.with_row(1, np.ones(10))
    np.testing.assert_array_equal(table.rows[1], np.zeros(10))
    np.testing.assert_array_equal(new.rows[1], np.ones(10))
    with pytest.raises(ValveConfigError):
        table.with_row(0, np.ones(9))
    with pytest.raises(ValveConfigError):
        table.with_row(0, np.full(10, math.nan))


# -- immutability ----------------------------------------------------------------------

def test_table_is_immutable_and_owns_its_data():
    rows = _rows()
    table = LookupTable([0.0, 100e3], rows, FS)
    with pytest.raises(ValueError):
        table.rows[0, 0] = 1.0
    with pytest.raises(ValueError):
        table.pressures_pa[0] = 1.0
    rows[0, 0] = 42.0                      # the caller's array is not the table's
    assert table.rows[0, 0] != 42.0


# -- resampling -----------------------------------------------------------------------------

def _smooth(t):
    # Smooth test row [A]: 5 Hz + 20 Hz, well below the lowest Nyquist frequency (500 Hz).
    return 0.3 * np.sin(2 * np.pi * 5.0 * t) + 0.1 * np.cos(2 * np.pi * 20.0 * t)


@pytest.mark.parametrize('src, dst', [(16e3, 1e3), (16e3, 2e3), (1e3, 16e3), (2e3, 16e3),
                                      (2e3, 1e3)])
def test_resampled_keeps_duration_constant_and_smooth_rows(src, dst):
    duration = 0.2
    n = int(round(duration * src))
    t = np.arange(n) / src
    table = LookupTable([0.0, 300e3], [np.full(n, 0.37), _smooth(t)], src)
    new = table.resampled(dst)
    assert new.sample_rate_hz == dst
    assert new.n_samples / dst == pytest.approx(duration)
    np.testing.assert_array_equal(new.pressures_pa, table.pressures_pa)
    np.testing.assert_allclose(new.rows[0], 0.37, rtol=1e-12)
    t_new = np.arange(new.n_samples) / dst
    err = np.abs(new.rows[1] - _smooth(t_new))
    # Interior: linear interpolation / box averaging of a 20 Hz signal; hand estimate of
    # the error < 1.5 % of the 0.4 A peak (it includes the half-old-sample shift of an
    # even-width box, see test_downsampling_is_zero_phase: 22 A/s * 0.25 ms = 5.5e-3 A
    # for 2 kHz -> 1 kHz). The last old period is held (up-sampling), so the tail may be
    # off by one old period of slope: 2 pi 5 Hz 0.3 A 1 ms ~ 0.01 A.
    tail = int(math.ceil(dst / src)) + 1
    print(f'{src:.0f} -> {dst:.0f} Hz: max interior error {err[:-tail].max():.2e} A, '
          f'tail {err[-tail:].max():.2e} A')
    assert err[:-tail].max() < 6e-3
    assert err.max() < 2e-2


@pytest.mark.parametrize('src, dst', [(2e3, 1e3), (16e3, 1e3)])
def test_downsampling_is_zero_phase(src, dst):
    # The docstring promises a zero-phase moving average: a zero-phase average of a
    # straight line is that line, so a ramp row must come back exactly (away from the
    # edge-padded ends). Found: shifted by 0.5 / src s (5 A/s * 0.25 ms = 1.25e-3 A).
    n = int(round(0.2 * src))
    t = np.arange(n) / src
    new = LookupTable([0.0], [5.0 * t], src).resampled(dst)
    t_new = np.arange(new.n_samples) / dst
    err = (new.rows[0] - 5.0 * t_new)[5:-5]
    print(f'ramp {src:.0f} -> {dst:.0f} Hz: error {err.min():.3e} .. {err.max():.3e} A')
    np.testing.assert_allclose(err, 0.0, atol=1e-9)


def test_resample_round_trip_16k_1k_16k():
    t = np.arange(N) / FS
    table = LookupTable([0.0], [_smooth(t)], FS)
    back = table.resampled(1_000.0).resampled(FS)
    assert back.n_samples == N
    err = np.abs(back.rows[0] - table.rows[0])[:-16]
    print(f'round trip 16k -> 1k -> 16k: max error {err.max():.2e} A')
    assert err.max() < 5e-3


def test_resampled_rejects_bad_rate():
    table = LookupTable.zeros((0.0,), n_samples=10)
    for rate in (0.0, math.nan, -1.0):
        with pytest.raises(ValveConfigError):
            table.resampled(rate)


def test_check_compatible():
    table = LookupTable.zeros((0.0, 100e3), n_samples=N, sample_rate_hz=FS)
    table.check_compatible(N, FS)
    with pytest.raises(ValveConfigError, match='resample'):
        table.check_compatible(N, 1_000.0)
    with pytest.raises(ValveConfigError, match='samples'):
        table.check_compatible(N - 1, FS)


# -- serialisation ----------------------------------------------------------------------

def test_dict_round_trip_through_json():
    rows = _rows(3, 50)
    table = LookupTable([0.0, 150e3, 300e3], rows, 2_000.0)
    data = json.loads(json.dumps(table.to_dict()))
    back = LookupTable.from_dict(data)
    np.testing.assert_array_equal(back.rows, table.rows)
    np.testing.assert_array_equal(back.pressures_pa, table.pressures_pa)
    assert back.sample_rate_hz == table.sample_rate_hz
    assert back.n_samples == 50


def test_from_dict_rejects_unknown_missing_and_inconsistent():
    good = LookupTable.zeros((0.0, 100e3), n_samples=5).to_dict()
    with pytest.raises(ValveConfigError, match='keys'):
        LookupTable.from_dict({**good, 'colour': 'red'})
    for key in good:
        bad = dict(good)
        del bad[key]
        with pytest.raises(ValveConfigError, match='keys'):
            LookupTable.from_dict(bad)
    with pytest.raises(ValveConfigError, match='n_samples'):
        LookupTable.from_dict({**good, 'n_samples': 4})
    with pytest.raises(ValveConfigError):
        LookupTable.from_dict({**good, 'n_samples': 0})
    with pytest.raises(ValveConfigError):
        LookupTable.from_dict({**good, 'rows': good['rows'][:-1]})
    with pytest.raises(ValveConfigError):
        LookupTable.from_dict([1, 2, 3])


# -- growth: rows added beyond the ends or in a gap ---------------------------------------

def _two_rows():
    return LookupTable([0.25e6, 0.30e6], [[0.0, 0.2, -0.1], [0.1, 0.4, -0.3]], 16_000.0,
                       current_limit=0.5)


def test_extrapolate_is_the_line_through_the_end_rows_and_eq_6_inside():
    t = _two_rows()
    np.testing.assert_allclose(t.extrapolate(0.35e6), [0.2, 0.5, -0.5])   # 0.6, -0.5 clipped
    np.testing.assert_allclose(t.extrapolate(0.20e6), [-0.1, 0.0, 0.1])
    np.testing.assert_allclose(t.extrapolate(0.275e6), t.interpolate(0.275e6))
    one = LookupTable([0.1e6], [[0.3, 0.1, 0.0]], 16_000.0)
    np.testing.assert_allclose(one.extrapolate(0.4e6), [0.3, 0.1, 0.0])
    with pytest.raises(ValveConfigError):
        t.extrapolate(float('nan'))


def test_with_pressure_inserts_a_seeded_row_in_order():
    t = _two_rows()
    grown = t.with_pressure(0.35e6).with_pressure(0.1e6)
    assert grown.pressures_pa.tolist() == [0.1e6, 0.25e6, 0.30e6, 0.35e6]
    np.testing.assert_allclose(grown.rows[3], t.extrapolate(0.35e6))
    np.testing.assert_allclose(grown.rows[0], t.extrapolate(0.1e6))
    np.testing.assert_allclose(grown.rows[1:3], t.rows)
    assert t.pressures_pa.tolist() == [0.25e6, 0.30e6]     # the old table is unchanged
    for bad in (0.25e6, -1.0, float('inf')):
        with pytest.raises(ValveConfigError):
            t.with_pressure(bad)


def test_rows_of_references_own_round_trip_as_parameters_and_in_a_file(tmp_path):
    from poppet_valve_ros.controllers import table_file as tf
    rng = np.random.default_rng(5)
    rows = {'ramp(end=0.0003)': LookupTable([0.1e6, 0.2e6], rng.uniform(-1, 1, (2, 5)), 2e3),
            'paper': LookupTable([0.1e6, 0.2e6], rng.uniform(-1, 1, (2, 3)), 2e3)}
    values = tf.profile_rows_to_parameters(rows)
    assert values[tf.PROFILE_REFERENCES] == ['ramp(end=0.0003)', 'paper']
    assert values[tf.PROFILE_SAMPLES] == [5, 3] and len(values[tf.PROFILE_ROWS]) == 16
    back = tf.profile_rows_from_parameters(
        values[tf.PROFILE_REFERENCES], values[tf.PROFILE_PRESSURES], values[tf.PROFILE_SAMPLES],
        values[tf.PROFILE_ROWS], 2e3, current_limit=1.0)
    assert list(back) == list(rows)
    for name, table in rows.items():
        np.testing.assert_array_equal(back[name].rows, table.rows)
    path = str(tmp_path / 'learned.yaml')
    table = LookupTable([0.0], np.zeros((1, 4)), 2e3)
    tf.write_table_file(path, table)
    assert tf.read_profile_rows(path, 'controller', 2e3) == {}
    tf.write_table_file(path, table, profile_rows=rows)
    again = tf.read_profile_rows(path, 'controller', 2e3)
    for name, table in rows.items():
        np.testing.assert_array_equal(again[name].rows, table.rows)
    with pytest.raises(ValveConfigError, match='has no other'):
        tf.read_profile_rows(path, 'other', 2e3)
    with pytest.raises(ValveConfigError, match='not at the pressures'):
        tf.profile_rows_to_parameters({'a': rows['paper'], 'b': LookupTable([0.0], [[0.0]], 2e3)})


@pytest.mark.parametrize('references, pressures, samples, rows, reason', [
    ([], [], [], [1.0], 'is empty but'),
    (['a', 'a'], [0.0], [1, 1], [0.0, 0.0], 'name each reference once'),
    ([''], [0.0], [1], [0.0], 'name each reference once'),
    (['a'], [0.0], [], [0.0], 'length >= 1 for each'),
    (['a'], [0.0], [0], [], 'length >= 1 for each'),
    (['a'], [], [1], [0.0], 'pressures_pa is empty'),
    (['a', 'b'], [0.0, 1.0], [2, 1], [0.0] * 5, 'expected 2 pressures x 3 samples = 6'),
    (['a'], [1.0, 0.0], [1], [0.0, 0.0], 'the rows of a'),
    (['a'], [0.0], [2], [0.0, 3.0], 'current limit'),
])
def test_broken_rows_of_references_own_are_refused_with_the_reason(references, pressures,
                                                                   samples, rows, reason):
    from poppet_valve_ros.controllers.table_file import profile_rows_from_parameters
    with pytest.raises(ValveConfigError, match=reason):
        profile_rows_from_parameters(references, pressures, samples, rows, 2e3,
                                     current_limit=2.0)
