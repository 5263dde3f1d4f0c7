"""ControlLoop trial manager driving the SimulatedValve at 16 kHz (fixed seeds)."""

import numpy as np
from poppet_valve_ros.controllers.control_loop import ControlLoop, Phase
from poppet_valve_ros.controllers.lookup_table import LookupTable
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.references import paper_reference
from poppet_valve_ros.valve_model.pneumatics import P_ATM
from poppet_valve_ros.valve_model.valve import SimulatedValve
import pytest

FS = 16_000.0
SEED = 11


class Bench:
    """Valve and loop stepped together; remembers phases and measured positions."""

    def __init__(self, gauge_pa=0.2e6, seed=SEED, table=None):
        self.reference = paper_reference(FS)
        self.valve = SimulatedValve(sample_rate_hz=FS, seed=seed)
        self.valve.reset(supply_gauge_pa=gauge_pa, position_m=self.reference.start)
        self.loop = ControlLoop(self.reference, table=table)
        self.m = self.valve.step(0.0)
        self.phases = []
        self.positions = []
        self.commands = []

    def step(self, n=1, readings=None):
        """Step ``n`` samples; ``readings(tick)`` True: the flow sensor reads that tick's."""
        for _ in range(n):
            if readings is not None and readings(self.m.tick):
                self.loop.record_flow(self.m.mass_flow_kg_s)
            u = self.loop.step(self.m.position_m, self.m.upstream_pressure_pa)
            self.commands.append(u)
            self.phases.append(self.loop.phase)
            self.positions.append(self.m.position_m)
            self.m = self.valve.step(u)

    def run_until_record(self, limit=20_000):
        for _ in range(limit):
            self.step()
            done = self.loop.pop_completed()
            if done:
                return done[0]
        raise AssertionError('no trial finished')


def _const_table(value, n=3200, rate=FS):
    return LookupTable([0.0, 0.15e6, 0.3e6], np.full((3, n), value), rate, current_limit=2.0)


def test_disabled_loop_outputs_zero():
    bench = Bench()
    bench.loop.request_trial()
    bench.step(2000)
    assert bench.loop.phase is Phase.DISABLED
    assert all(u == 0.0 for u in bench.commands)
    assert bench.loop.pop_completed() == []


def test_no_trial_without_request():
    bench = Bench()
    bench.loop.enable()
    bench.step(4000)
    assert all(p is Phase.HOLD for p in bench.phases)


def test_trial_starts_after_hold_time_and_settled_hold_and_records_3200_samples():
    bench = Bench(gauge_pa=0.2e6)
    loop = bench.loop
    loop.enable()
    loop.request_trial()
    record = bench.run_until_record()
    phases = bench.phases
    start = next(k for k, p in enumerate(phases) if p is Phase.TRIAL) - 1
    print('trial started at tick', start, 'dp_init', record.dp_init_pa, 'Pa,',
          f'RMSE {record.rmse_mm:.4f} mm')
    # hold_time 0.1 s at 16 kHz = 1600 ticks (ControlLoop default).
    assert start + 1 >= 1600
    # Settled hold: |y_ref - y| <= 12 um over the 0.05 s pressure window before it.
    window = np.array(bench.positions[start + 1 - 800:start + 1])
    assert np.max(np.abs(window - bench.reference.start)) <= loop.hold_tolerance
    assert len(record.position) == 3200 and len(record.error) == 3200
    assert len(record.feedforward) == 3200 and len(record.current) == 3200
    assert record.sample_rate_hz == FS and record.reference_name == 'paper'
    assert record.is_valid and record.faults == []
    # dP_init: mean upstream gauge pressure over the window, the supply 0.2 MPa gauge.
    assert record.dp_init_pa == pytest.approx(0.2e6, abs=2_000.0)
    np.testing.assert_allclose(record.error, record.reference - record.position)
    np.testing.assert_array_equal(record.feedforward, 0.0)    # no table: no feedforward
    assert np.max(np.abs(record.current)) <= 2.0
    # Then: settle, and back to hold.
    bench.step(900)
    assert loop.phase is Phase.HOLD


@pytest.mark.parametrize('synchronised', [True, False])
def test_every_trial_starts_at_the_same_phase_of_the_dither(synchronised):
    bench = Bench(gauge_pa=0.2e6)
    loop = bench.loop
    loop.dither_synchronised = synchronised
    loop.enable()
    loop.auto_repeat = True
    phases = []
    while len(phases) < 4:
        before = loop.phase
        bench.step()
        if before is not Phase.TRIAL and loop.phase is Phase.TRIAL:
            phases.append(loop.dither.phase)    # that of the trial's first sample
    step = 2.0 * np.pi * loop.dither.frequency_hz / FS
    print('dither phase at each trial start [samples]', np.array(phases) / step)
    if synchronised:
        # Started at a period's first sample: the trial's first sample is the next one.
        np.testing.assert_allclose(phases, step, atol=1e-9)
    else:
        # Any 16th sample of the hold: the phase wanders (16 of the period's 40 samples).
        assert np.ptp(phases) > step


def _trial_starts(bench, trials, readings, wait=40_000):
    """Run ``trials`` trials; return their records and first samples' ticks and phases."""
    loop = bench.loop
    loop.enable()
    loop.auto_repeat = True
    records, ticks, phases = [], [], []
    for _ in range(wait * trials):
        before = loop.phase
        tick = bench.m.tick
        bench.step(readings=readings)
        if before is not Phase.TRIAL and loop.phase is Phase.TRIAL:
            ticks.append(tick + 1)              # the trial's first sample
            phases.append(loop.dither.phase)
        records += loop.pop_completed()
        if len(records) == trials:
            return records, np.array(ticks), np.array(phases)
    raise AssertionError(f'{len(records)} of {trials} trials finished')


def test_with_the_flow_sensors_readings_every_trial_has_one_at_its_first_sample():
    # 100 Hz readings at 16 kHz: every 160th tick, 4 dither periods (a 10 ms frame).
    bench = Bench(gauge_pa=0.2e6)
    records, ticks, phases = _trial_starts(bench, 4, lambda tick: tick % 160 == 37)
    print('first ticks of the trials', ticks, 'mod 160:', ticks % 160)
    np.testing.assert_array_equal(ticks % 160, 37)
    step = 2.0 * np.pi * bench.loop.dither.frequency_hz / FS
    np.testing.assert_allclose(phases, step, atol=1e-9)     # and a dither period's start
    for record in records:
        read = np.flatnonzero(np.isfinite(record.mass_flow))
        np.testing.assert_array_equal(read, np.arange(0, 3200, 160))
        assert record.is_valid


def test_a_lost_reading_keeps_the_period_and_other_intervals_drop_it():
    bench = Bench(gauge_pa=0.2e6)
    lost = {160 * k + 5 for k in range(3, 400, 7)}      # every 7th reading lost
    records, ticks, _ = _trial_starts(
        bench, 3, lambda tick: tick % 160 == 5 and tick not in lost)
    np.testing.assert_array_equal(ticks % 160, 5)
    assert bench.loop.reading_period == 160
    # Readings that come at no steady interval: no period, trials wait for the dither only.
    bench2 = Bench(gauge_pa=0.2e6)
    irregular = set(np.cumsum(np.random.default_rng(3).integers(90, 230, size=400)).tolist())
    records, ticks, phases = _trial_starts(bench2, 3, lambda tick: tick in irregular)
    assert bench2.loop.reading_period == 0
    step = 2.0 * np.pi * bench2.loop.dither.frequency_hz / FS
    np.testing.assert_allclose(phases, step, atol=1e-9)
    assert len(records) == 3


def test_readings_in_trials_only_align_the_dither_at_the_start_and_never_stall_it():
    # The valve logs its readings in a trial only: the period comes from the first trial,
    # the dither (at some other phase in the hold) is aligned at the next trial's start.
    bench = Bench(gauge_pa=0.2e6)
    records, ticks, phases = _trial_starts(
        bench, 3, lambda tick: bench.loop.phase is Phase.TRIAL and tick % 160 == 3)
    print('first ticks of the trials mod 160:', ticks % 160)
    np.testing.assert_array_equal(ticks[1:] % 160, 3)
    step = 2.0 * np.pi * bench.loop.dither.frequency_hz / FS
    np.testing.assert_allclose(phases, step, atol=1e-9)
    for record in records[1:]:
        np.testing.assert_array_equal(np.flatnonzero(np.isfinite(record.mass_flow)),
                                      np.arange(0, 3200, 160))


def test_readings_at_no_whole_number_of_dither_periods_leave_the_start_to_the_dither():
    # Every 100th tick: 2.5 periods of the 400 Hz dither. Aligning both cannot hold, so
    # trials start at the dither's period (and do start: no wait for what never comes).
    bench = Bench(gauge_pa=0.2e6)
    records, ticks, phases = _trial_starts(bench, 3, lambda tick: tick % 100 == 0)
    step = 2.0 * np.pi * bench.loop.dither.frequency_hz / FS
    np.testing.assert_allclose(phases, step, atol=1e-9)
    assert bench.loop.reading_period == 0 and len(records) == 3


def test_the_readings_phase_wanders_without_the_synchronisation():
    bench = Bench(gauge_pa=0.2e6)
    bench.loop.readings_synchronised = False
    _, ticks, phases = _trial_starts(bench, 4, lambda tick: tick % 160 == 0)
    print('first ticks of the trials mod 160:', ticks % 160)
    assert len(set((ticks % 160).tolist())) > 1
    step = 2.0 * np.pi * bench.loop.dither.frequency_hz / FS
    np.testing.assert_allclose(phases, step, atol=1e-9)     # the dither's still holds


def test_table_set_during_a_trial_applies_to_the_next():
    bench = Bench(gauge_pa=0.0, table=_const_table(0.01))
    loop = bench.loop
    loop.enable()
    loop.request_trial()
    while loop.phase is not Phase.TRIAL:
        bench.step()
    bench.step(100)
    loop.set_table(_const_table(-0.01))
    assert loop.table.rows[0, 0] == 0.01                 # still the old one in use
    first = bench.run_until_record()
    np.testing.assert_allclose(first.feedforward, 0.01, rtol=1e-12)
    loop.request_trial()
    second = bench.run_until_record()
    np.testing.assert_allclose(second.feedforward, -0.01, rtol=1e-12)
    assert second.trial_id == first.trial_id + 1
    assert loop.table.rows[0, 0] == -0.01


def test_pressure_feedforward_adds_the_measured_pressures_change_times_its_gain():
    """
    Feed two loops the same samples, one with the pressure feedforward.

    Their commands differ by ``gain(r, p_init) (p_k - p_init)`` at every trial sample, and
    by nothing before.
    """
    reference = paper_reference(FS)
    plain, fed = ControlLoop(reference), ControlLoop(reference)
    fed.pressure_feedforward = lambda y, p: 1.0e-6 * (1.0 + y / 1.0e-4) * (p / 3.0e5)
    p_hold = P_ATM + 0.2e6
    for loop in (plain, fed):
        loop.enable()
        loop.request_trial()
    u_plain, u_fed, pressures = [], [], []
    k = 0
    while not plain.completed:
        trial = plain.phase is Phase.TRIAL
        p = p_hold - (3.0e3 * np.sin(k / 20.0) if trial else 0.0)   # it rings in the trial
        y = reference.start if not trial else reference.positions[plain.trial_sample]
        u_plain.append(plain.step(y, p))
        u_fed.append(fed.step(y, p))
        pressures.append((trial, p, y))
        k += 1
    assert fed.completed and plain.completed[0].dp_init_pa == fed.completed[0].dp_init_pa
    trial = np.array([t for t, _, _ in pressures])
    p = np.array([q for _, q, _ in pressures])
    r = reference.positions
    gain = fed.pressure_feedforward(r, p_hold)
    np.testing.assert_allclose((np.array(u_fed) - np.array(u_plain))[trial],
                               gain * (p[trial] - p_hold), rtol=1e-6, atol=1e-12)
    np.testing.assert_array_equal(np.array(u_fed)[~trial], np.array(u_plain)[~trial])
    # The record keeps the learned feedforward alone (the ILC learns the row, not this term).
    np.testing.assert_array_equal(fed.completed[0].feedforward, plain.completed[0].feedforward)


def test_the_learned_pressure_gain_is_fed_forward_and_kept_in_the_record():
    """
    The learned pressure feedforward adds ``gain_k (p_k - p_init)`` like the identified one.

    Unlike the identified one it is part of the learned feedforward: the record's
    feedforward holds the row plus it, what a fit of its gains needs.
    """
    reference = paper_reference(FS)
    plain, fed = ControlLoop(reference), ControlLoop(reference)
    n = len(reference)
    asked = []
    fed.learned_pressure_gain = lambda dp: asked.append(dp) or np.linspace(1e-6, 3e-6, n)
    p_hold = P_ATM + 0.2e6
    for loop in (plain, fed):
        loop.enable()
        loop.request_trial()
    u_plain, u_fed, trial, p = [], [], [], []
    k = 0
    while not plain.completed:
        in_trial = plain.phase is Phase.TRIAL
        pk = p_hold - (3.0e3 * np.sin(k / 20.0) if in_trial else 0.0)
        y = reference.start if not in_trial else reference.positions[plain.trial_sample]
        u_plain.append(plain.step(y, pk))
        u_fed.append(fed.step(y, pk))
        trial.append(in_trial)
        p.append(pk)
        k += 1
    trial, p = np.array(trial), np.array(p)
    assert asked == [pytest.approx(0.2e6)]      # asked once, at the trial's dP_init
    term = np.linspace(1e-6, 3e-6, n) * (p[trial] - p_hold)
    np.testing.assert_allclose((np.array(u_fed) - np.array(u_plain))[trial], term,
                               rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(fed.completed[0].feedforward,
                               plain.completed[0].feedforward + term, atol=1e-15)
    fed.learned_pressure_gain = lambda dp: np.zeros(n - 1)       # a gain of another length
    fed.request_trial()
    with pytest.raises(ValveConfigError, match='learned pressure gain'):
        for _ in range(4 * n):
            fed.step(reference.start, p_hold)


def test_the_rows_of_the_references_own_add_to_the_feedforward_and_their_part_is_kept():
    """``profile_rows``: added at the trial's start, the sum recorded, the part beside it."""
    bench = Bench(gauge_pa=0.2e6, table=_const_table(0.05))
    loop = bench.loop
    own = LookupTable([0.1e6, 0.3e6], [np.full(3200, 0.01), np.full(3200, 0.03)], FS)
    loop.profile_rows = own.interpolate
    loop.enable()
    loop.request_trial()
    record = bench.run_until_record()
    part = 0.01 + 0.02 * (record.dp_init_pa - 0.1e6) / 0.2e6          # eq. (6)
    np.testing.assert_allclose(record.profile_part, part)
    np.testing.assert_allclose(record.feedforward, 0.05 + part)
    np.testing.assert_array_equal(loop.last_profile_part, record.profile_part)
    loop.profile_rows = None
    loop.request_trial()
    record = bench.run_until_record()
    assert record.profile_part is None and loop.last_profile_part is None
    np.testing.assert_allclose(record.feedforward, 0.05)
    loop.profile_rows = lambda dp: np.zeros(100)
    with pytest.raises(ValveConfigError, match='rows of the reference must have 3200'):
        loop.next_feedforward(0.2e6)


def test_disable_mid_trial_gives_faulty_record():
    bench = Bench(gauge_pa=0.0)
    loop = bench.loop
    loop.enable()
    loop.request_trial()
    while loop.phase is not Phase.TRIAL:
        bench.step()
    bench.step(500)
    loop.enable(False)
    records = loop.pop_completed()
    assert len(records) == 1
    record = records[0]
    print('faults:', record.faults)
    assert not record.is_valid
    assert any('disabled' in f for f in record.faults)
    assert len(record.position) < 3200
    assert loop.step(1e-4, P_ATM) == 0.0
    assert loop.phase is Phase.DISABLED


def test_disable_withdraws_a_trial_request_not_started():
    """A request pending when the loop is disabled (a safe state) does not start later."""
    bench = Bench(gauge_pa=0.0)
    loop = bench.loop
    loop.enable()
    loop.request_trial()
    bench.step(100)                     # holding: the hold time is not over yet
    assert loop.phase is Phase.HOLD
    loop.enable(False)
    assert loop.pop_completed() == []
    loop.enable()
    bench.phases.clear()
    bench.step(4000)                    # well past the hold time
    assert all(p is Phase.HOLD for p in bench.phases)
    loop.request_trial()                # asked again: it starts
    assert bench.run_until_record().is_valid


@pytest.mark.parametrize('table', [_const_table(0.0, n=1600),
                                   _const_table(0.0, n=200, rate=1_000.0),
                                   _const_table(0.0, n=3200, rate=1_000.0)],
                         ids=['wrong-length', 'wrong-rate', 'wrong-rate-same-length'])
def test_set_table_rejects_incompatible_table(table):
    loop = ControlLoop(paper_reference(FS))
    with pytest.raises(ValveConfigError):
        loop.set_table(table)
    with pytest.raises(ValveConfigError):
        ControlLoop(paper_reference(FS), table=table)


def test_set_table_rejects_non_table():
    loop = ControlLoop(paper_reference(FS))
    with pytest.raises(ValveConfigError):
        loop.set_table(np.zeros((3, 3200)))


@pytest.mark.parametrize('kwargs', [{'hold_time': 0.0}, {'settle_time': -1.0},
                                    {'pressure_window': 0.2, 'hold_time': 0.1},
                                    {'hold_tolerance': 0.0}])
def test_control_loop_rejects_bad_settings(kwargs):
    with pytest.raises(ValveConfigError):
        ControlLoop(paper_reference(FS), **kwargs)
