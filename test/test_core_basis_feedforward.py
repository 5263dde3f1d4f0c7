"""The generalising feedforward: its basis, the lifted sensitivity, the fit, the weights."""

import numpy as np
from poppet_valve_ros.controllers.basis_feedforward import BasisFeedforward
from poppet_valve_ros.controllers.basis_feedforward import BasisFit
from poppet_valve_ros.controllers.basis_feedforward import BasisLearning
from poppet_valve_ros.controllers.basis_feedforward import ProcessSensitivity
from poppet_valve_ros.controllers.basis_feedforward import ReferenceBasis
from poppet_valve_ros.controllers.control_loop import ControlLoop
from poppet_valve_ros.controllers.lookup_table import LookupTable
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.metrics import rmse_mm
from poppet_valve_ros.references import paper_reference, ramp, smooth_step
import pytest
from test_core_ilc import NominalLoop

FS = 16_000.0
REF = paper_reference(FS)


def _smooth_noise(seed, n):
    rng = np.random.default_rng(seed)
    return np.convolve(rng.normal(size=n), np.ones(40) / 40, mode='same') * 0.05


def test_sensitivity_is_the_nominal_loops_response_to_a_feedforward():
    """``J f`` is what a feedforward moves the nominal closed loop (built apart) by."""
    zero = np.zeros(len(REF))
    loop = NominalLoop(zero, zero)
    f = _smooth_noise(1, len(REF))
    f[0] = 0.0                                   # that loop computes no command at tick 0
    moved = -loop.trial(f)                       # r = 0: the error is -y
    predicted = ProcessSensitivity(FS).apply(f)
    print(f'\nJ f against the loop: largest difference {np.max(np.abs(moved - predicted)):.2e}'
          f' m of {np.max(np.abs(moved)):.2e} m')
    np.testing.assert_allclose(predicted, moved, rtol=0, atol=1e-9 * np.max(np.abs(moved)))
    both = ProcessSensitivity(FS).apply(np.stack([f, 2 * f], axis=1))
    np.testing.assert_allclose(both[:, 1], 2 * predicted, atol=1e-15)


def test_basis_columns_names_and_the_dead_time_advance():
    basis = ReferenceBasis(FS)
    psi = basis.matrix(REF.positions)
    assert psi.shape == (len(REF), basis.size) == (len(REF), len(basis.names))
    # The acceleration column peaks the dead time (14 samples) before the reference's.
    accel = np.gradient(np.gradient(REF.positions))
    assert np.argmax(psi[:, 0]) == np.argmax(accel) - basis.delay_samples
    # An opening function is zero until the reference passes its knot, and 0 at the start.
    k = basis.names.index('opening_0.200mm')
    below = REF.positions[basis.delay_samples:] < 0.2e-3
    assert np.all(psi[:-basis.delay_samples][below, k] == 0.0) and psi[0, k] == 0.0
    assert np.max(psi[:, k]) > 0.0
    # Every column is 0 at the start (the hold), so the feedforward starts at 0 A.
    assert np.all(psi[0] == 0.0)


@pytest.mark.parametrize('kwargs', [
    {'knots_m': (0.0, 0.1e-3, 0.05e-3)}, {'knots_m': (0.0, float('nan'))},
    {'time_constants_s': (1e-3, 0.0)}, {'friction_velocity_m_s': 0.0},
    {'sample_rate_hz': -1.0}, {'dynamic_knots_m': (float('inf'),)},
    {'resonances_hz': (30.0, 9000.0)}, {'resonances_hz': (-1.0,)},
    {'resonance_damping': 1.0}, {'resonance_damping': 0.0}])
def test_basis_rejects_bad_settings(kwargs):
    with pytest.raises(ValveConfigError):
        ReferenceBasis(**kwargs)


@pytest.mark.parametrize('positions', [[0.0, 1e-4], [0.0, float('nan'), 1e-4, 1e-4],
                                       np.zeros((3, 3))])
def test_basis_rejects_bad_references(positions):
    with pytest.raises(ValveConfigError):
        ReferenceBasis(FS).matrix(positions)


def test_the_fit_recovers_a_feedforward_of_the_basis_on_the_nominal_loop():
    """An input disturbance in the span of the basis: the fitted weights cancel it."""
    basis = ReferenceBasis(FS)
    truth = np.random.default_rng(2).normal(size=basis.size)
    needed = basis.matrix(REF.positions) @ truth       # what the feedforward must supply
    zero = np.zeros(len(REF))
    loop = NominalLoop(zero, -needed)
    fit = BasisFit(basis, ProcessSensitivity(FS), regularisation=0.0)
    e0 = loop.trial(zero)
    weights = fit.weights(REF.positions, zero, e0)
    after = loop.trial(basis.matrix(REF.positions) @ weights)
    print(f'\nfeedback alone {rmse_mm(e0):.5f} mm, fitted weights {rmse_mm(after):.2e} mm; '
          f'largest weight error {np.max(np.abs(weights - truth)):.2e}')
    assert rmse_mm(after) < 1e-6 * rmse_mm(e0)
    # From a trial with a feedforward already (the table's), the same weights.
    f1 = 0.5 * needed
    again = fit.weights(REF.positions, f1, loop.trial(f1))
    np.testing.assert_allclose(basis.matrix(REF.positions) @ again, needed,
                               atol=1e-6 * np.max(np.abs(needed)))


def test_the_fit_rejects_bad_trials():
    fit = BasisFit(ReferenceBasis(FS), ProcessSensitivity(FS))
    n = len(REF)
    with pytest.raises(ValveConfigError):
        fit.weights(REF.positions, np.zeros(n - 1), np.zeros(n))
    with pytest.raises(ValveConfigError):
        fit.weights(REF.positions, np.full(n, np.nan), np.zeros(n))
    with pytest.raises(ValveConfigError):
        BasisFit(ReferenceBasis(FS), ProcessSensitivity(FS), regularisation=-1.0)


def _general():
    basis = ReferenceBasis(FS)
    weights = np.zeros((3, basis.size))
    weights[:, 0] = [1.0, 2.0, 4.0]             # the acceleration weight per pressure
    return BasisFeedforward(basis, (0.1e6, 0.2e6, 0.3e6), weights, current_limit=2.0)


def test_weights_are_interpolated_over_pressure_by_eq_6():
    general = _general()
    assert general.weights_at(0.15e6)[0] == pytest.approx(1.5)
    assert general.weights_at(0.275e6)[0] == pytest.approx(3.5)
    assert general.weights_at(0.0)[0] == 1.0 and general.weights_at(0.5e6)[0] == 4.0
    psi = general.basis.matrix(REF.positions)
    np.testing.assert_allclose(general.row(REF.positions, 0.15e6), 1.5 * psi[:, 0])
    changed = general.with_weights(1, np.zeros(general.basis.size))
    assert changed.weights_at(0.2e6)[0] == 0.0 and general.weights_at(0.2e6)[0] == 2.0


def test_the_row_is_clipped_at_the_current_limit():
    general = _general()
    fast = smooth_step(4e-5, 4e-4, 2e-4, sample_rate_hz=FS)     # 0.2 ms: a huge r''
    row = general.row(fast.positions, 0.3e6)
    assert np.max(np.abs(row)) == pytest.approx(2.0)


@pytest.mark.parametrize('pressures, shape', [((0.2e6, 0.1e6), (2, 34)),
                                              ((0.1e6, 0.1e6), (2, 34)),
                                              ((0.1e6,), (1, 5)), ((), (0, 34))])
def test_weights_reject_bad_tables(pressures, shape):
    basis = ReferenceBasis(FS)
    assert basis.size == 34
    with pytest.raises(ValveConfigError):
        BasisFeedforward(basis, pressures, np.zeros(shape))
    with pytest.raises(ValveConfigError):
        BasisFeedforward(basis, (0.1e6,), np.full((1, 34), np.nan))
    with pytest.raises(ValveConfigError):
        _general().weights_at(float('nan'))


def test_the_loop_takes_a_new_reference_from_the_next_trial():
    loop = ControlLoop(REF, dither_amplitude=0.0)
    loop.enable()
    other = ramp(REF.start, 2.0e-4, 0.01, sample_rate_hz=FS)
    with pytest.raises(ValveConfigError):          # another rate
        loop.set_reference(ramp(REF.start, 2.0e-4, 0.01, sample_rate_hz=8_000.0))
    short = LookupTable([0.0], np.zeros((1, 100)), FS)
    loop.set_table(LookupTable([0.0], np.zeros((1, len(REF))), FS))
    loop.set_reference(other)                       # same length: the table still fits
    with pytest.raises(ValveConfigError):
        loop.set_table(short)
    loop.request_trial()
    y = REF.start
    while not loop.completed:
        loop.step(y, 101_325.0)
        if loop.trial_sample > 0:
            y = loop.last_reference_m                # a perfect poppet
    record = loop.pop_completed()[0]
    np.testing.assert_array_equal(record.reference, other.positions)


def test_the_resonant_columns_ring_at_their_frequency_and_settle_on_the_opening():
    """A second-order low pass of the opening: unit gain at DC, rings at f sqrt(1-zeta^2)."""
    basis = ReferenceBasis(FS, resonances_hz=(30.0,), resonance_damping=0.1)
    assert basis.names[-2:] == ['ring_30Hz_in_phase', 'ring_30Hz_quadrature']
    step = smooth_step(4e-5, 3.2e-4, 1e-4, duration=1.0, sample_rate_hz=FS)
    psi = basis.matrix(step.positions)
    opening = psi[:, basis.names.index('opening_0.000mm')]
    ring = psi[:, -2]
    assert ring[-1] == pytest.approx(opening[-1], rel=1e-3)        # DC gain 1
    assert np.max(ring) > 1.5 * opening[-1]                         # it overshoots, rings
    over = ring - opening[-1]
    crossings = np.flatnonzero(np.diff(np.sign(over[int(0.02 * FS):])) > 0)
    period = np.median(np.diff(crossings)) / FS
    expected = 1.0 / (30.0 * np.sqrt(1.0 - 0.1 ** 2))
    print(f'\nring period {1e3 * period:.2f} ms, expected {1e3 * expected:.2f} ms')
    assert period == pytest.approx(expected, rel=0.01)
    assert abs(psi[-1, -1]) < 1e-3 * opening[-1]                    # its rate settles at 0
    assert np.all(psi[0] == 0.0)


def _trial_pair(basis, truth):
    """
    Return two references with their loops and trials, feedback alone.

    The nominal loop with a disturbance in the span of the basis (the same weights
    ``truth`` of each reference's functions); it holds 0, so its error is the
    disturbance's alone.
    """
    out = []
    for ref in (paper_reference(FS), ramp(4e-5, 4e-4, 0.02, sample_rate_hz=FS)):
        needed = basis.matrix(ref.positions) @ truth
        zero = np.zeros(len(ref))
        loop = NominalLoop(zero, -needed)
        out.append((ref, loop, loop.trial(zero)))
    return out


def test_learning_over_two_references_serves_both_where_one_alone_does_not():
    """The weights of one row fitted to two references' trials at once."""
    basis = ReferenceBasis(FS)
    truth = np.random.default_rng(5).normal(size=basis.size)
    (ref_a, loop_a, e_a), (ref_b, loop_b, e_b) = _trial_pair(basis, truth)
    fit = BasisFit(basis, ProcessSensitivity(FS), regularisation=1e-9)
    learning = BasisLearning(fit, current_limit=1e3)
    assert learning.observe(0.2e6, 'paper', ref_a.positions, np.zeros(len(ref_a)), e_a,
                            rmse_mm(e_a), keep_best=True)
    alone = learning.feedforward()
    assert learning.observe(0.2e6, 'ramp', ref_b.positions, np.zeros(len(ref_b)), e_b,
                            rmse_mm(e_b))
    both = learning.feedforward()
    assert learning.references_at(0.2e6) == ('paper', 'ramp')
    assert both.pressures_pa == (0.2e6,)
    after = {name: rmse_mm(loop.trial(general.row(ref.positions, 0.2e6)))
             for name, general in (('alone', alone), ('both', both))
             for ref, loop in ((ref_b, loop_b),)}
    print(f'\nthe ramp: feedback alone {rmse_mm(e_b):.4f} mm, fitted to the paper\'s '
          f'reference alone {after["alone"]:.2e} mm, to both {after["both"]:.2e} mm')
    assert after['both'] < 1e-3 * rmse_mm(e_b)
    assert after['both'] < 1e-2 * after['alone']
    # The paper's reference is still served by the joint fit.
    a = rmse_mm(loop_a.trial(both.row(ref_a.positions, 0.2e6)))
    assert a < 1e-3 * rmse_mm(e_a)


def test_learning_keeps_the_newest_or_the_best_trial_and_moves_by_its_gain():
    basis = ReferenceBasis(FS)
    truth = np.random.default_rng(6).normal(size=basis.size)
    (ref_a, _, e_a), (ref_b, _, e_b) = _trial_pair(basis, truth)
    fit = BasisFit(basis, ProcessSensitivity(FS))
    learning = BasisLearning(fit)
    zero = np.zeros(len(ref_a))
    assert learning.observe(0.1e6, 'paper', ref_a.positions, zero, e_a, 0.01, keep_best=True)
    first = learning.feedforward().weights[0].copy()
    # A worse trial of a reference kept at its best: nothing changes.
    assert not learning.observe(0.1e6, 'paper', ref_a.positions, zero, 2 * e_a, 0.02,
                                keep_best=True)
    np.testing.assert_array_equal(learning.feedforward().weights[0], first)
    # Newest: the same worse trial replaces the share; half the gain, half the way.
    target = fit.weights(ref_a.positions, zero, 2 * e_a)
    assert learning.observe(0.1e6, 'paper', ref_a.positions, zero, 2 * e_a, 0.02, gain=0.5)
    np.testing.assert_allclose(learning.feedforward().weights[0], 0.5 * (first + target),
                               rtol=1e-9, atol=1e-12)
    # Rows at other pressures are their own.
    learning.observe(0.3e6, 'ramp', ref_b.positions, np.zeros(len(ref_b)), e_b, 0.01)
    assert learning.pressures_pa == (0.1e6, 0.3e6)
    assert learning.references_at(0.3e6) == ('ramp',) and learning.references_at(0.2e6) == ()


def test_each_reference_counts_by_its_relative_error():
    """A share is divided by its trial's mean square error: a large error does not rule."""
    fit = BasisFit(ReferenceBasis(FS), ProcessSensitivity(FS))
    n = len(REF)
    error = _smooth_noise(4, n) * 1e-3
    alone = fit.weights(REF.positions, np.zeros(n), error)
    learning = BasisLearning(fit)
    learning.observe(0.1e6, 'small', REF.positions, np.zeros(n), error, 0.01)
    # The same reference with 10 times the error: its own fit is 10 times the weights;
    # by mean square error, it weighs 1/100 of the other: (1 + 10/100) / (1 + 1/100).
    learning.observe(0.1e6, 'large', REF.positions, np.zeros(n), 10 * error, 0.1)
    np.testing.assert_allclose(learning.feedforward().weights[0], alone * 1.1 / 1.01,
                               rtol=1e-6, atol=1e-9 * np.max(np.abs(alone)))


@pytest.mark.parametrize('change', [{'pressure_pa': float('nan')}, {'rmse_mm': float('inf')},
                                    {'gain': 0.0}, {'gain': 1.5},
                                    {'error': np.full(len(REF), np.nan)},
                                    {'feedforward': np.zeros(3)}])
def test_learning_rejects_bad_trials_and_keeps_its_rows(change):
    fit = BasisFit(ReferenceBasis(FS), ProcessSensitivity(FS))
    learning = BasisLearning(fit)
    with pytest.raises(ValveConfigError):
        learning.feedforward()                  # nothing fitted yet
    n = len(REF)
    good = {'pressure_pa': 0.1e6, 'key': 'paper', 'reference': REF.positions,
            'feedforward': np.zeros(n), 'error': _smooth_noise(3, n) * 1e-3, 'rmse_mm': 0.01}
    learning.observe(**good)
    before = learning.feedforward().weights.copy()
    with pytest.raises(ValveConfigError):
        learning.observe(**dict(good, **change))
    np.testing.assert_array_equal(learning.feedforward().weights, before)
    assert learning.references_at(0.1e6) == ('paper',)


def _ringing(n, amplitude_pa=8.0e3):
    """Return a pressure deviation that sags and rings at 30 Hz, as the inlet after an opening."""
    t = np.arange(n) / FS
    return -amplitude_pa * (1.0 - np.exp(-t / 5e-3) * np.cos(2 * np.pi * 30.0 * t))


def test_pressure_columns_come_from_the_measured_deviation_not_the_reference():
    basis = ReferenceBasis(FS, pressure_knots_m=(0.0, 0.1e-3))
    plain = ReferenceBasis(FS)
    assert basis.pressure_size == 3 and plain.pressure_size == 0
    assert basis.size == plain.size + 3 and basis.names[-3:] == [
        'pressure', 'pressure_opening_0.000mm', 'pressure_opening_0.100mm']
    dp = _ringing(len(REF))
    known = basis.matrix(REF.positions)
    measured = basis.matrix(REF.positions, dp)
    np.testing.assert_array_equal(known[:, :plain.size], plain.matrix(REF.positions))
    assert np.all(known[:, -3:] == 0.0)          # before the trial: no pressure yet
    gains = basis.pressure_gains(REF.positions)
    np.testing.assert_allclose(measured[:, -3:], gains * dp[:, None])
    assert gains[0, 0] == pytest.approx(0.05 / 10e3)        # 0.05 A per 10 kPa
    assert gains[0, 2] == 0.0 and gains[-1, 2] > 0.0        # above its knot only
    weights = np.zeros((2, basis.size))
    weights[:, -3:] = [[1.0, 0.0, 0.0], [3.0, 0.0, 2.0]]
    general = BasisFeedforward(basis, (0.1e6, 0.3e6), weights)
    np.testing.assert_array_equal(general.row(REF.positions, 0.2e6), 0.0)
    np.testing.assert_allclose(general.pressure_gains_of(REF.positions)(0.2e6),
                               2.0 * gains[:, 0] + 1.0 * gains[:, 2])
    assert BasisFeedforward.zeros(plain, (0.1e6,)).pressure_gains_of(REF.positions) is None
    for bad in (dp[:-1], np.full(len(REF), np.nan)):
        with pytest.raises(ValveConfigError, match='pressure deviation'):
            basis.matrix(REF.positions, bad)
    with pytest.raises(ValveConfigError, match='pressure_knots_m'):
        ReferenceBasis(FS, pressure_knots_m=(0.1e-3, 0.0))


def test_the_fit_learns_the_pressure_gains_from_the_trials_measured_pressure():
    """
    A disturbance that follows the measured pressure: the fit finds its gains.

    The nominal loop is disturbed by the pressure columns of a known deviation times known
    weights (and reference columns); fitted from one trial with that deviation, the
    weights cancel it, and a fit without the deviation is refused.
    """
    basis = ReferenceBasis(FS, pressure_knots_m=(0.0, 0.1e-3))
    truth = np.random.default_rng(4).normal(size=basis.size)
    dp = _ringing(len(REF))
    needed = basis.matrix(REF.positions, dp) @ truth
    zero = np.zeros(len(REF))
    loop = NominalLoop(zero, -needed)
    fit = BasisFit(basis, ProcessSensitivity(FS), regularisation=0.0)
    e0 = loop.trial(zero)
    weights = fit.weights(REF.positions, zero, e0, dp)
    after = loop.trial(basis.matrix(REF.positions, dp) @ weights)
    print(f'\nfeedback alone {rmse_mm(e0):.5f} mm, fitted weights {rmse_mm(after):.2e} mm; '
          f'pressure weights {weights[-3:]} of {truth[-3:]}')
    assert rmse_mm(after) < 1e-6 * rmse_mm(e0)
    np.testing.assert_allclose(basis.matrix(REF.positions, dp) @ weights, needed,
                               atol=1e-4 * np.max(np.abs(needed)))
    # Without the pressure columns the reference's ring columns approximate it only.
    plain = ReferenceBasis(FS)
    w_plain = BasisFit(plain, ProcessSensitivity(FS), regularisation=0.0).weights(
        REF.positions, zero, e0)
    left = rmse_mm(loop.trial(plain.matrix(REF.positions) @ w_plain))
    print(f'without the pressure columns {left:.2e} mm')
    assert left > 1e3 * rmse_mm(after)
    with pytest.raises(ValveConfigError, match='pressure deviation'):
        fit.weights(REF.positions, zero, e0)
