"""ILC of eq. (5), (9), (10) and the table learner (row choice, roll-back, convergence)."""

import math

import numpy as np
from poppet_valve_ros.controllers.control_loop import TrialRecord
from poppet_valve_ros.controllers.ilc import IlcUpdate
from poppet_valve_ros.controllers.lookup_table import LookupTable, PAPER_PRESSURES_PA
from poppet_valve_ros.controllers.pid import PidController
from poppet_valve_ros.controllers.table_learning import TableLearner
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.metrics import rmse_mm
from poppet_valve_ros.references import paper_reference
import pytest
from scipy.signal import cont2discrete

FS = 16_000.0


# -- Q filter (eq. 9) -----------------------------------------------------------------------

@pytest.mark.parametrize('f', [50.0, 300.0, 1_000.0])
def test_q_filter_magnitude_and_zero_phase(f):
    ilc = IlcUpdate(FS)
    n = 16_000                                # 1 s: an integer number of periods
    t = np.arange(n) / FS
    out = ilc.q_filter(np.sin(2 * np.pi * f * t))
    # Least-squares fit a sin + b cos over the middle half (away from the edges).
    mid = slice(n // 4, 3 * n // 4)
    basis = np.column_stack([np.sin(2 * np.pi * f * t[mid]), np.cos(2 * np.pi * f * t[mid])])
    (a, b), *_ = np.linalg.lstsq(basis, out[mid], rcond=None)
    gain, phase = math.hypot(a, b), math.atan2(b, a)
    expected = 1.0 / (1.0 + (f / 300.0) ** 2)    # |1 / (1 + j f / 300)|^2, eq. (9)
    print(f'Q at {f:.0f} Hz: gain {gain:.4f} (eq. 9: {expected:.4f}), phase {phase:.2e} rad')
    # Bilinear warping makes the 1 kHz gain 2.2 % low (tan(pi f / fs) ratio, by hand).
    assert gain == pytest.approx(expected, rel=0.03)
    assert abs(phase) < 1e-6


def test_q_filter_passes_dc():
    ilc = IlcUpdate(FS)
    np.testing.assert_allclose(ilc.q_filter(np.full(500, 0.3)), 0.3, rtol=1e-9)


# -- update: input checks and lengths -------------------------------------------------------

def test_update_rejects_different_lengths():
    with pytest.raises(ValveConfigError, match='length'):
        IlcUpdate(FS).update(np.zeros(100), np.zeros(99))


@pytest.mark.parametrize('n', [0, 1, 2])
def test_update_rejects_short_trials(n):
    with pytest.raises(ValveConfigError, match='samples'):
        IlcUpdate(FS).update(np.zeros(n), np.zeros(n))


@pytest.mark.parametrize('bad', [math.nan, math.inf])
@pytest.mark.parametrize('which', ['feedforward', 'error'])
def test_update_rejects_non_finite(bad, which):
    f, e = np.zeros(50), np.zeros(50)
    (f if which == 'feedforward' else e)[10] = bad
    with pytest.raises(ValveConfigError, match='finite'):
        IlcUpdate(FS).update(f, e)


def test_update_rejects_2d():
    with pytest.raises(ValveConfigError):
        IlcUpdate(FS).update(np.zeros((2, 10)), np.zeros((2, 10)))


@pytest.mark.parametrize('n', [3, 4, 17, 3200, 10007])
def test_update_any_length(n):
    rng = np.random.default_rng(n)
    f = 0.01 * rng.standard_normal(n)
    e = 1e-5 * rng.standard_normal(n)
    out = IlcUpdate(FS).update(f, e)
    assert out.shape == (n,)
    assert np.all(np.isfinite(out))


def test_update_of_zero_is_zero():
    out = IlcUpdate(FS).update(np.zeros(300), np.zeros(300))
    np.testing.assert_array_equal(out, 0.0)


@pytest.mark.parametrize('kwargs', [{'learning_gain': 0.0}, {'learning_gain': 2.0},
                                    {'q_cutoff_hz': 8_000.0}, {'q_cutoff_hz': 0.0},
                                    {'sample_rate_hz': math.nan}])
def test_ilc_rejects_bad_settings(kwargs):
    with pytest.raises(ValveConfigError):
        IlcUpdate(**kwargs)


# -- convergence on the nominal linear loop ----------------------------------------------

class NominalLoop:
    """
    Discrete closed loop: ZOH plant of eq. (7) with 14 samples of delay and the Tustin PID.

    The plant comes from ``scipy.signal.cont2discrete`` (an independent reference), the
    controller is the package's ``PidController`` with its limit out of the way.
    """

    DELAY = 14                                  # tau fs = 8.75e-4 * 16e3 (the paper's tau)

    def __init__(self, reference, disturbance):
        num, den, _ = cont2discrete(([1.0], [2.7e-3, 1.0, 0.0]), 1.0 / FS, method='zoh')
        self.b = np.ravel(num)
        self.a = np.ravel(den)
        self.r = reference
        self.d = disturbance

    def trial(self, feedforward):
        """Run one trial from rest and return the error ``r - y`` [m]."""
        pid = PidController(current_limit=1e9)
        n, lag = self.r.size, self.DELAY
        (_, b1, b2), (_, a1, a2) = self.b, self.a
        u = np.zeros(n)
        y = np.zeros(n)
        for k in range(1, n):
            u1 = u[k - 1 - lag] if k - 1 - lag >= 0 else 0.0
            u2 = u[k - 2 - lag] if k - 2 - lag >= 0 else 0.0
            y[k] = -a1 * y[k - 1] - (a2 * y[k - 2] if k >= 2 else 0.0) + b1 * u1 + b2 * u2
            u[k] = pid.update(self.r[k], y[k], feedforward[k] + self.d[k])
        u[0] = 0.0
        return self.r - y


def _nominal_loop():
    ref = paper_reference(FS)
    r = ref.positions - ref.start
    t = np.arange(r.size) / FS
    # Repeatable input disturbance [A], like the air force when the valve opens: a
    # -0.3 A ramp from 21 ms over 4 ms plus a decaying 30 Hz ripple.
    opening = t > 0.021
    d = (-0.3 * np.clip((t - 0.021) / 0.004, 0.0, 1.0)
         + 0.05 * np.sin(2 * np.pi * 30.0 * t) * np.exp(-(t - 0.021) / 0.05) * opening)
    return NominalLoop(r, d)


def _learning_curve(loop, gain, iterations=5):
    ilc = IlcUpdate(FS, learning_gain=gain)
    f = np.zeros(loop.r.size)
    curve = []
    for j in range(iterations + 1):
        e = loop.trial(f)
        curve.append(rmse_mm(e))
        if j < iterations:
            f = ilc.update(f, e)
    return curve


def test_ilc_converges_on_nominal_loop_gain_1():
    curve = _learning_curve(_nominal_loop(), 1.0)
    print('ILC gain 1.0, RMSE [mm]:', ' '.join(f'{c:.5f}' for c in curve))
    # L = (G / (1 + C G))^-1 is the exact inverse for the nominal loop (eq. 10), so one
    # iteration removes all but what Q (300 Hz) and the discretisation leave.
    assert curve[-1] < 0.1 * curve[0]
    assert curve[1] < 0.05 * curve[0]


def test_ilc_converges_on_nominal_loop_default_gain():
    curve = _learning_curve(_nominal_loop(), 0.5)
    print('ILC gain 0.5, RMSE [mm]:', ' '.join(f'{c:.5f}' for c in curve))
    ratios = np.array(curve[1:4]) / np.array(curve[:3])
    # With the nominal inverse the error contracts by 1 - 0.5 per iteration (eq. 5).
    np.testing.assert_allclose(ratios, 0.5, atol=0.05)
    assert all(b < a for a, b in zip(curve, curve[1:]))
    assert curve[-1] < 0.1 * curve[0]


# -- table learner ----------------------------------------------------------------------

N = 400


def _table():
    return LookupTable(PAPER_PRESSURES_PA, np.zeros((7, N)), FS, current_limit=2.0)


def _record(dp_pa, scale=1e-5, feedforward=None, faults=(), trial_id=1):
    t = np.arange(N) / FS
    error = scale * np.sin(2 * np.pi * 50.0 * t)
    ff = np.zeros(N) if feedforward is None else np.asarray(feedforward, dtype=float)
    return TrialRecord(trial_id, dp_pa, FS, 'test', np.zeros(N), -error, error, ff,
                       ff.copy(), np.full(N, 101_325.0 + dp_pa), list(faults))


def test_learner_updates_the_row_within_tolerance():
    learner = TableLearner(_table(), IlcUpdate(FS))
    out = learner.learn(_record(248e3))
    assert out.action == 'updated'
    assert out.row_index == 5                       # 0.25 MPa, 2 kPa < 12.5 kPa away
    assert np.any(learner.table.rows[5] != 0.0)
    assert np.all(np.delete(learner.table.rows, 5, axis=0) == 0.0)


def test_learner_out_of_table_between_rows():
    learner = TableLearner(_table(), IlcUpdate(FS))
    table = learner.table
    out = learner.learn(_record(275e3))             # 25 kPa from both neighbours
    assert out.action == 'out_of_table' and out.row_index is None
    assert learner.table is table


def test_learner_rejects_faulty_trial_and_keeps_table():
    learner = TableLearner(_table(), IlcUpdate(FS))
    table = learner.table
    out = learner.learn(_record(250e3, faults=['lost sample 17']))
    assert out.action == 'rejected'
    assert 'lost sample 17' in out.message
    assert learner.table is table
    np.testing.assert_array_equal(learner.table.rows, 0.0)


def test_learner_rejects_wrong_length():
    learner = TableLearner(_table(), IlcUpdate(FS))
    rec = _record(250e3)
    rec.feedforward = np.zeros(N - 1)
    assert learner.learn(rec).action == 'rejected'


def test_learner_rolls_back_a_much_worse_trial():
    learner = TableLearner(_table(), IlcUpdate(FS), rollback_margin=0.5)
    first = _record(250e3, scale=1e-5)
    assert learner.learn(first).action == 'updated'
    learned = learner.table.rows[5].copy()
    worse = _record(250e3, scale=3e-5, feedforward=learned)     # RMSE 3x the best
    out = learner.learn(worse)
    assert out.action == 'rolled_back'
    # Restored to the feedforward of the best trial (the first one: zeros).
    np.testing.assert_array_equal(learner.table.rows[5], first.feedforward)


def test_learner_freezes_a_converged_row():
    learner = TableLearner(_table(), IlcUpdate(FS), convergence_tol=0.03, patience=2)
    actions = []
    ffs = []
    for j in range(5):
        ff = learner.table.rows[5].copy()
        ffs.append(ff)
        # Same RMSE every trial: no improvement over `patience` trials -> converged.
        actions.append(learner.learn(_record(250e3, feedforward=ff, trial_id=j)).action)
    print('learner actions:', actions)
    assert actions == ['updated', 'updated', 'converged', 'converged', 'converged']
    assert learner.rows[5].is_converged
    frozen = learner.table.rows[5].copy()
    np.testing.assert_array_equal(frozen, ffs[0])          # best row (first, by tie)
    learner.learn(_record(250e3, scale=1e-6, feedforward=frozen))
    np.testing.assert_array_equal(learner.table.rows[5], frozen)


def test_learner_rejects_rate_mismatch():
    with pytest.raises(ValveConfigError, match='rate'):
        TableLearner(_table(), IlcUpdate(1_000.0))


# -- table growth ---------------------------------------------------------------------------

def test_repeated_trials_beyond_the_table_add_a_row_seeded_by_extrapolation():
    table = _table().with_row(5, np.full(N, 0.1)).with_row(6, np.full(N, 0.2))
    learner = TableLearner(table, IlcUpdate(FS), grow_after=2, max_rows=8)
    first = learner.learn(_record(351e3))
    assert first.action == 'out_of_table' and '1 of 2 trials there' in first.message
    grown = learner.learn(_record(349e3))
    print('\n' + grown.message)
    assert grown.action == 'grown' and grown.row_index == 7
    assert learner.table.pressures_pa[7] == pytest.approx(350e3)
    np.testing.assert_allclose(learner.table.rows[7], 0.3)   # 0.2 + (0.2 - 0.1)
    assert 'extrapolation of the rows at 250000 and 300000 Pa' in grown.message
    # The next trial there is learned into the new row (from the feedforward it ran with).
    nxt = learner.learn(_record(350e3, feedforward=np.full(N, 0.3)))
    assert nxt.action == 'updated' and nxt.row_index == 7
    assert not np.allclose(learner.table.rows[7], 0.3)
    # The bound: a full table adds no row, and says so.
    for dp in (500e3, 500e3, 500e3):
        outcome = learner.learn(_record(dp))
    assert outcome.action == 'out_of_table' and 'max_rows = 8' in outcome.message
    assert len(learner.table.pressures_pa) == 8


def test_growth_needs_trials_in_a_row_at_one_pressure_and_fills_wide_gaps():
    table = LookupTable([0.0, 100e3, 300e3], np.zeros((3, N)), FS, current_limit=2.0)
    learner = TableLearner(table, IlcUpdate(FS), grow_after=2)
    # Alternating pressures never repeat: no row; a covered trial between breaks the count.
    for dp in (200e3, 400e3, 200e3, 100e3, 200e3):
        assert learner.learn(_record(dp)).action in ('out_of_table', 'updated')
    assert len(learner.table.pressures_pa) == 3
    outcome = learner.learn(_record(201e3))
    assert outcome.action == 'grown' and outcome.row_index == 2
    assert 'by eq. (6) between its neighbours' in outcome.message
    assert learner.table.pressures_pa.tolist() == [0.0, 100e3, 200.5e3, 300e3]


def test_growth_is_off_by_default_and_checked():
    learner = TableLearner(_table(), IlcUpdate(FS))
    for _ in range(5):
        assert learner.learn(_record(400e3)).action == 'out_of_table'
    assert len(learner.table.pressures_pa) == 7
    with pytest.raises(ValveConfigError):
        TableLearner(_table(), IlcUpdate(FS), grow_after=-1)
    with pytest.raises(ValveConfigError):
        TableLearner(_table(), IlcUpdate(FS), max_rows=0)
