"""
The paper's experiment offline: simulated valve and control loop in one Python loop.

One continuous bench session per seed, as on a real bench: the supply is raised to
each table pressure in turn and the table is learned there trial by trial (the first
trial of each pressure runs with the table as learned so far, which is zero for a new
row: feedback only), then every condition of Tables II and III (and any extra
pressures) is evaluated as the mean RMSE of ``eval_trials`` trials. No ROS, no CAN.

The procedure (:func:`learn_table`, :func:`evaluate`) talks to a *bench* with two methods,
``set_supply(dp_pa)`` and ``run_trial(table=None, feedforward=None)`` (``feedforward`` a
fixed row [A] used at every pressure, or ``None`` for the table), and to a *learning*
strategy, :class:`LocalLearning` here (the learner in this process); the run through ROS
(:mod:`poppet_valve_ros.experiment.stack`) plugs in its bench and lets the ilc node learn.
"""

from dataclasses import dataclass, field
import math

import numpy as np

from poppet_valve_ros.controllers.air_force import check_fade
from poppet_valve_ros.controllers.control_loop import ControlLoop
from poppet_valve_ros.controllers.flow_reference import FlowReference
from poppet_valve_ros.controllers.flow_reference import KeptFlowReferences
from poppet_valve_ros.controllers.friction_tracking import adds_change
from poppet_valve_ros.controllers.friction_tracking import FrictionTracker
from poppet_valve_ros.controllers.ilc import IlcUpdate
from poppet_valve_ros.controllers.lookup_table import LookupTable
from poppet_valve_ros.controllers.pid import PidGains
from poppet_valve_ros.controllers.table_learning import DEFAULT_MAX_ROWS, TableLearner
from poppet_valve_ros.errors import ValveConfigError, ValveTimeoutError
from poppet_valve_ros.experiment.paper import (
    eval_conditions, PAPER_CONDITIONS, TABLE_PRESSURES_MPA)
from poppet_valve_ros.references import paper_reference
from poppet_valve_ros.valve_model.nominal import PAPER_SAMPLE_RATE_HZ
from poppet_valve_ros.valve_model.params import ValveParams
from poppet_valve_ros.valve_model.valve import SimulatedValve

MPA = 1.0e6


@dataclass(frozen=True)
class ExperimentConfig:
    """
    Settings of a reproduction run.

    Attributes
    ----------
    table_pressures_mpa : tuple of float
        Pressures learned [MPa].
    iterations : int
        ILC updates per pressure (the first trial is feedback only).
    eval_trials : int
        Trials averaged per evaluated condition.
    eval_pressures_mpa : tuple of float
        Extra evaluation pressures [MPa].
    seed : int
        Seed of the simulated valve.
    sample_rate_hz : float
        Control rate [Hz].
    learning_gain : float
        ILC learning gain (see :class:`~poppet_valve_ros.controllers.ilc.IlcUpdate`).
    supply_tolerance_pa : float
        The supply counts as settled within this of its setpoint [Pa].
    supply_settle_time : float
        ... for this long [s].
    max_wait : float
        Longest wait for the supply or a trial start [s] before giving up.
    paper_tables : bool
        Evaluate the conditions of Tables II and III (``False``: only the extra pressures).
    references : tuple of dict
        References the table never learned, run with feedback alone and with the
        generalising feedforward (:mod:`~poppet_valve_ros.experiment.any_reference`); each
        a ``name`` and the keys of :func:`~poppet_valve_ros.references.from_spec`.
    grow_pressures_mpa : tuple of float
        Pressures beyond the table (or in a gap) where, after the evaluation, the table
        grows a row and learns it (:func:`grow_table`) [MPa].
    grow_trials : int
        Trials at each of them (the first ``grow_after`` ask for the row).
    grow_after : int
        Trials at an uncovered pressure that add a row there.
    reference_floors : bool
        Also learn a row on each of ``references`` alone at every table pressure, the
        floor its generalising feedforward is judged by (``iterations`` updates each).
    flow_period_s : float
        The flow sensor's reading reaches the host every this [s] (VALVE_FLOW's cycle time
        on the bus; one tick beside a valve-loop run, whose logs bring every tick's
        reading): the bench keeps the readings of those ticks only, as the host has them.
    training_iterations : int
        Rounds of the training references (:data:`~poppet_valve_ros.experiment.
        any_reference.TRAINING_REFERENCES`) at every table pressure that refine the
        generalising feedforward before the references are evaluated (0: the table's
        reference alone).
    flow_learning_trials : int
        Trials of each mass-flow profile at every table pressure above 0 that refine the
        generalising feedforward on the profile itself before it is evaluated
        (:func:`~poppet_valve_ros.experiment.flow_tracking.learn_profiles`; 0: none).
    stiffness_compensation : float
        Mass-flow profiles: the gain ``s`` on the air's identified negative stiffness that
        the feedback adds (:mod:`~poppet_valve_ros.controllers.air_force`; 1 cancels it as
        identified, 0 is eq. (8) alone; 5 measured best, doc/mass_flow.md) [1].
    pressure_feedforward : float
        Mass-flow profiles with a feedforward: the gain on the identified air force's change
        with the measured upstream pressure that the feedforward adds (``pressure_gain`` of
        :mod:`~poppet_valve_ros.controllers.air_force`; 1 as identified, 0 none) [1].
    pressure_feedforward_fade_mpa : tuple of float
        ``(start, full)``: the pressure feedforward off at a ``dP_init`` at or below
        ``start``, whole at or above ``full``, linear between (:func:`~poppet_valve_ros.
        controllers.air_force.fade_weight`), or ``()``: whole at every pressure [MPa].
        Default 0.05 to 0.10 MPa: off at the lowest table pressure above 0, where the jet
        is not choked and the term doubled the profiles' position error (doc/mass_flow.md).
    flow_row_trials : int
        Trials of each mass-flow profile at every table pressure above 0, after those of
        ``flow_learning_trials``, that learn the profile's own row there: the ILC of eq. (5)
        on what the generalising feedforward leaves, the rows interpolated over
        ``dP_init`` by eq. (6) (:func:`~poppet_valve_ros.experiment.flow_tracking.
        learn_profile_rows`; 0: none; through ROS the ilc node learns them, its ``profile_rows``).
        Default 6: with every trial meeting the dither at the same phase, the rows learn the
        error the feedforward leaves down to the rig's floor (doc/mass_flow.md).
    friction_tracking : bool
        Mass-flow profiles with the generalising feedforward: each trial adds the change
        of the friction since its hold's baseline, probed by the dither in the hold before
        it (:mod:`~poppet_valve_ros.controllers.friction_tracking`; the profiles' own rows
        learn with it on). The probe runs in every hold either way.
    learned_pressure : bool
        The generalising feedforward has pressure columns
        (:data:`~poppet_valve_ros.controllers.basis_feedforward.DEFAULT_PRESSURE_KNOTS_M`):
        the measured pressure's deviation fed forward with gains learned per row, in every
        trial with that feedforward (offline only: the controller's basis has none).

    """

    table_pressures_mpa: tuple = TABLE_PRESSURES_MPA
    iterations: int = 8
    eval_trials: int = 3
    eval_pressures_mpa: tuple = ()
    seed: int = 1
    sample_rate_hz: float = PAPER_SAMPLE_RATE_HZ
    learning_gain: float = 1.0
    supply_tolerance_pa: float = 1_500.0
    supply_settle_time: float = 0.3
    max_wait: float = 20.0
    paper_tables: bool = True
    params: ValveParams = field(default_factory=ValveParams)
    references: tuple = ()
    grow_pressures_mpa: tuple = ()
    grow_trials: int = 8
    grow_after: int = 2
    reference_floors: bool = False
    flow_period_s: float = 0.01
    stiffness_compensation: float = 5.0
    pressure_feedforward: float = 1.0
    pressure_feedforward_fade_mpa: tuple = (0.05, 0.10)
    training_iterations: int = 2
    flow_learning_trials: int = 3
    flow_row_trials: int = 6
    friction_tracking: bool = True
    learned_pressure: bool = False

    def __post_init__(self):
        if min(self.training_iterations, self.flow_learning_trials, self.flow_row_trials) < 0:
            raise ValveConfigError(f'training_iterations, flow_learning_trials and '
                                   f'flow_row_trials must be >= 0, got '
                                   f'{self.training_iterations}, {self.flow_learning_trials} '
                                   f'and {self.flow_row_trials}')
        if self.iterations < 0 or self.eval_trials < 1:
            raise ValveConfigError(f'iterations must be >= 0 and eval_trials >= 1, got '
                                   f'{self.iterations} and {self.eval_trials}')
        if not (math.isfinite(self.sample_rate_hz) and 500.0 <= self.sample_rate_hz <= 1e5):
            raise ValveConfigError(f'sample_rate_hz must be within [500, 100000] Hz, got '
                                   f'{self.sample_rate_hz!r}')
        for p in tuple(self.table_pressures_mpa) + tuple(self.eval_pressures_mpa):
            if not (math.isfinite(p) and 0.0 <= p <= 0.6):
                raise ValveConfigError(f'pressures must be within [0, 0.6] MPa, got {p!r}')
        if self.grow_trials < 1 or self.grow_after < 1 or self.grow_after > self.grow_trials:
            raise ValveConfigError(f'grow_after must be within [1, grow_trials], got '
                                   f'{self.grow_after} and {self.grow_trials}')
        if any(not (math.isfinite(p) and 0.0 <= p <= 0.6) for p in self.grow_pressures_mpa):
            raise ValveConfigError(f'grow pressures must be within [0, 0.6] MPa, got '
                                   f'{self.grow_pressures_mpa!r}')
        if not (math.isfinite(self.stiffness_compensation)
                and 0.0 <= self.stiffness_compensation <= 20.0):
            raise ValveConfigError(f'stiffness_compensation must be within [0, 20], got '
                                   f'{self.stiffness_compensation!r}')
        if not (math.isfinite(self.pressure_feedforward)
                and 0.0 <= self.pressure_feedforward <= 2.0):
            raise ValveConfigError(f'pressure_feedforward must be within [0, 2], got '
                                   f'{self.pressure_feedforward!r}')
        check_fade(self.pressure_fade_pa)
        if self.references:
            from poppet_valve_ros.experiment.any_reference import check_references
            check_references(self.references, sample_rate_hz=self.sample_rate_hz)

    @property
    def pressure_fade_pa(self):
        """``pressure_feedforward_fade_mpa`` in Pa (a tuple; () for none)."""
        return tuple(p * 1.0e6 for p in self.pressure_feedforward_fade_mpa)

    @property
    def max_rows(self):
        """Return the most rows the table grows to: room for every grow pressure (int)."""
        return max(DEFAULT_MAX_ROWS,
                   len(self.table_pressures_mpa) + len(self.grow_pressures_mpa))


class OfflineBench:
    """
    A simulated valve and the control loop stepped together, sample by sample.

    Parameters
    ----------
    config : ExperimentConfig
        Run settings.

    """

    def __init__(self, config):
        self.config = config
        rate = config.sample_rate_hz
        self.reference = paper_reference(rate)
        self.valve = SimulatedValve(config.params, rate, seed=config.seed)
        self.valve.reset(supply_gauge_pa=0.0, position_m=self.reference.start)
        self.loop = ControlLoop(self.reference, gains=PidGains(),
                                current_limit=config.params.poppet.current_limit,
                                ambient_pressure_pa=config.params.supply.ambient_pressure)
        self.loop.friction = FrictionTracker(rate)
        self.loop.enable()
        self._m = self.valve.step(0.0)
        self._flow_ticks = max(1, int(round(config.flow_period_s * rate)))
        #: The flow sensor's readings per sample of the last trial [kg/s] (NaN between the
        #: samples it sends, ``config.flow_period_s``).
        self.last_mass_flow = np.zeros(0)
        #: The generalising feedforward of ``run_trial(feedforward='general')``
        #: (a BasisFeedforward; :func:`~poppet_valve_ros.experiment.any_reference.fit_general`).
        self.general = None
        #: The mass-flow profile followed (:meth:`set_flow_profile`), or None.
        self.flow_reference = None
        self._flow_references = KeptFlowReferences()    # as the controller keeps them
        #: Each profile's own rows (name -> LookupTable, :func:`~poppet_valve_ros.
        #: experiment.flow_tracking.learn_profile_rows`), added to the generalising
        #: feedforward in its trials, interpolated at their ``dP_init`` (eq. 6).
        self.profile_rows = {}
        #: Called as ``on_sample(k, valve)`` at each sample ``k`` of a trial, before the
        #: step that answers it (the simulated valve in the state the loop measured there:
        #: a study may read what the rig has no sensor for), or None.
        self.on_sample = None
        self._pressure_feedforward = None

    def set_reference(self, reference, spec=None):
        """
        Run the next trials on ``reference`` (without a table: a feedforward is given).

        Parameters
        ----------
        reference : poppet_valve_ros.references.Reference
            At the bench's rate.
        spec : dict, optional
            Its :func:`~poppet_valve_ros.references.from_spec` mapping (unused here; the
            bench through ROS sets the controller's parameters from it).

        """
        self.loop.set_table(None)
        self.loop.set_reference(reference)
        self.loop.stiffness = None
        self.reference = reference
        self.flow_reference = None
        self._pressure_feedforward = None

    def set_flow_profile(self, spec, characteristic, air_force=None, compensation=1.0,
                         pressure_feedforward=0.0, pressure_fade_pa=()):
        """
        Follow a mass-flow profile from the next trial on, as the controller does.

        Each trial's position reference is the profile through the inverse of
        ``characteristic`` at the pressure the last trial of the same feedforward mode
        measured at this pressure (:class:`~poppet_valve_ros.controllers.flow_reference.
        FlowReference`, kept with its traces while the profile and characteristic stay);
        with ``air_force`` (an :class:`~poppet_valve_ros.controllers.air_force.AirForce`)
        the feedback cancels ``compensation`` times the air's negative stiffness, and a
        trial with a feedforward adds ``pressure_feedforward`` times the air force's change
        with the measured upstream pressure (the loop's ``pressure_feedforward``), faded in
        over ``dP_init`` by ``pressure_fade_pa`` (``AirForce.pressure_feedforward``).
        """
        key = id(characteristic)        # alive while a FlowReference kept holds it
        flow = self._flow_references.find(
            FlowReference.from_spec(spec, characteristic, self.config.sample_rate_hz), key)
        self._flow_references.keep(flow, key)
        self.flow_reference = flow
        self.loop.stiffness = None if air_force is None or compensation <= 0.0 else (
            lambda y, p: compensation * air_force.stiffness_gain(y, p))
        self._pressure_feedforward = None if air_force is None else \
            air_force.pressure_feedforward(pressure_feedforward, pressure_fade_pa)

    def use_table(self, table):
        """Run the next trials with ``table`` (a learning run passes its own each trial)."""
        self.loop.set_table(table)

    def _step(self):
        m = self._m
        loop = self.loop
        if m.tick % self._flow_ticks == 0:      # the flow sensor's reading of this sample
            loop.record_flow(m.mass_flow_kg_s)
        self._m = self.valve.step(loop.step(m.position_m, m.upstream_pressure_pa,
                                            m.coil_current_a))
        return self._m

    def set_supply(self, dp_pa):
        """
        Set the regulator to ``dp_pa`` gauge [Pa] and hold until the tank settled.

        Raises
        ------
        ValveTimeoutError
            When the supply does not settle within ``max_wait``.

        """
        cfg = self.config
        self.valve.set_supply_setpoint(dp_pa)
        ambient = cfg.params.supply.ambient_pressure
        need = int(cfg.supply_settle_time * cfg.sample_rate_hz)
        ok = 0
        for _ in range(int(cfg.max_wait * cfg.sample_rate_hz)):
            m = self._step()
            ok = ok + 1 if abs(m.supply_pressure_pa - ambient - dp_pa) < cfg.supply_tolerance_pa \
                else 0
            if ok >= need:
                return
        raise ValveTimeoutError(f'supply did not settle at {dp_pa:.0f} Pa in {cfg.max_wait} s')

    def run_trial(self, table=None, feedforward=None):
        """
        Run one trial and return its :class:`TrialRecord`.

        Parameters
        ----------
        table : LookupTable, optional
            Table interpolated at the trial's measured ``dP_init``.
        feedforward : callable, array, 'general' or 'none', optional
            ``f(dp_init_pa) -> row``, one fixed row [A], ``'general'`` (``self.general``
            for the reference in use) or ``'none'`` (feedback alone), overriding the table.

        Raises
        ------
        ValveTimeoutError
            When the hold does not settle or the trial does not finish in ``max_wait``.

        """
        loop = self.loop
        loop.set_table(table)
        mode = feedforward if isinstance(feedforward, str) else 'table'
        if self.flow_reference is not None:
            self.reference = self.flow_reference.reference(mode, self._m.upstream_pressure_pa)
            loop.set_reference(self.reference)
        if mode == 'none':
            feedforward = np.zeros(len(self.reference))
        own = None
        if mode == 'general':
            if self.general is None:
                raise ValveConfigError('no generalising feedforward fitted yet')
            feedforward = self.general.rows_of(self.reference.positions)
            own = None if self.flow_reference is None else self.profile_rows.get(
                self.flow_reference.name)
        elif feedforward is not None and not callable(feedforward):
            row = np.asarray(feedforward, dtype=float)
            feedforward = lambda dp: row  # noqa: E731 (a fixed row at every pressure)
        loop.feedforward_override = feedforward
        loop.profile_rows = None if own is None else own.interpolate     # the record's part
        loop.pressure_feedforward = None if mode == 'none' else self._pressure_feedforward
        loop.learned_pressure_gain = self.general.pressure_gains_of(self.reference.positions) \
            if mode == 'general' else None
        loop.friction_feedforward = adds_change(self.config.friction_tracking, mode,
                                                self.flow_reference is not None)
        loop.request_trial()
        flow = np.full(len(self.reference), np.nan)
        flow_ticks = self._flow_ticks
        on_sample = self.on_sample
        for _ in range(int(self.config.max_wait * self.config.sample_rate_hz)):
            k, m = loop.trial_sample, self._m       # the sample this step answers
            if on_sample is not None and k >= 0:
                on_sample(k, self.valve)
            self._step()
            if k >= 0 and m.tick % flow_ticks == 0:
                flow[k] = m.mass_flow_kg_s        # the rig's flow sensor, as the host has it
            done = loop.pop_completed()
            if done:
                self.last_mass_flow = flow
                if self.flow_reference is not None:
                    self.flow_reference.observe(mode, done[0])
                return done[0]
        raise ValveTimeoutError('no trial finished: the hold never settled')


class LocalLearning:
    """
    The table learned in this process: :class:`TableLearner` on the bench's records.

    Parameters
    ----------
    bench : OfflineBench or compatible
        Bench with a ``reference`` (its length sets the rows).
    config : ExperimentConfig
        Run settings.

    """

    def __init__(self, bench, config):
        pressures = [p * MPA for p in config.table_pressures_mpa]
        table = LookupTable(pressures, np.zeros((len(pressures), len(bench.reference))),
                            config.sample_rate_hz,
                            current_limit=config.params.poppet.current_limit)
        ilc = IlcUpdate(config.sample_rate_hz, learning_gain=config.learning_gain)
        # Patience longer than the run: learning is stopped by the iteration count here,
        # so the curve shows the whole learning behaviour.
        self.learner = TableLearner(table, ilc, patience=config.iterations + 1,
                                    grow_after=config.grow_after, max_rows=config.max_rows)

    @property
    def table(self):
        """LookupTable: the table as learned so far."""
        return self.learner.table

    def trial(self, bench, learn):
        """Run one trial with the current table; learn from it if ``learn``."""
        record = bench.run_trial(table=self.learner.table)
        return record, (self.learner.learn(record) if learn else None)


def learn_table(bench, config, progress=None, learning=None, curves=None, records=None):
    """
    Learn the table at every configured pressure on ``bench``.

    ``learning`` (default :class:`LocalLearning`) runs each trial and learns from it:
    ``learning.trial(bench, learn) -> (record, outcome)``, ``learning.table``. ``curves``
    and ``records``, when given, are filled as the trials finish (an interrupted run keeps
    what finished).

    Returns
    -------
    learning : LocalLearning or compatible
        Holds the learned ``table`` (and, locally, the ``learner`` with each row's history).
    curves : dict
        ``'0.250' -> [rmse_mm, ...]``: the RMSE of every trial at that pressure [mm],
        the first being feedback only.
    records : dict
        ``'0.250' -> [TrialRecord, ...]``.

    """
    learning = learning if learning is not None else LocalLearning(bench, config)
    curves = {} if curves is None else curves
    records = {} if records is None else records
    for p_mpa in config.table_pressures_mpa:
        bench.set_supply(p_mpa * MPA)
        key = f'{p_mpa:.3f}'
        curves[key], records[key] = [], []
        for j in range(config.iterations + 1):
            record, outcome = learning.trial(bench, learn=j < config.iterations)
            curves[key].append(record.rmse_mm)
            records[key].append(record)
            if progress:
                progress(f'learn {key} MPa', j, record.rmse_mm, outcome)
    return learning, curves, records


def grow_table(bench, learning, config, progress=None, curves=None, records=None):
    """
    Run ``grow_trials`` trials at each of ``config.grow_pressures_mpa``, the table growing.

    The table's learner (set up with ``config.grow_after`` and ``config.max_rows``: the
    learning's own, or the ilc node's through ROS) adds a row at a pressure no row covers
    after ``grow_after`` trials there (seeded by extrapolation of the end rows,
    :class:`TableLearner`) and learns it from the next trial on. Returns ``curves``:
    ``'0.350' -> {'rmse_mm': [...], 'grown_at_trial': j or None}``; ``records``, when
    given, gets the trials there.
    """
    curves = {} if curves is None else curves
    records = {} if records is None else records
    bench.set_reference(paper_reference(config.sample_rate_hz), {'type': 'paper'})
    bench.use_table(learning.table)
    for p_mpa in config.grow_pressures_mpa:
        bench.set_supply(p_mpa * MPA)
        entry = curves[f'{p_mpa:.3f}'] = {'rmse_mm': [], 'grown_at_trial': None}
        trials = records[f'{p_mpa:.3f}'] = []
        for j in range(config.grow_trials):
            rows = len(learning.table.pressures_pa)
            record, outcome = learning.trial(bench, learn=True)
            entry['rmse_mm'].append(record.rmse_mm)
            trials.append(record)
            if len(learning.table.pressures_pa) > rows:
                entry['grown_at_trial'] = j
            if progress:
                progress(f'grow {p_mpa:.3f} MPa', j, record.rmse_mm, outcome)
    return curves


def feedforward_row(ff, table):
    """
    Return the fixed feedforward row [A] of an evaluated ``ff`` mode, or ``None``.

    ``'none'``: zeros; ``'ilc_no_air'``: the learned 0 MPa row; ``'row_0.250'``: the row
    at that pressure; ``'table'``, ``'interpolated'``: ``None`` (the table, eq. 6).

    Raises
    ------
    ValveConfigError
        For an unknown mode.

    """
    if ff == 'none':
        return np.zeros(table.n_samples)
    if ff == 'ilc_no_air':
        return table.interpolate(0.0)
    if ff.startswith('row_'):
        return table.interpolate(float(ff[4:]) * MPA)
    if ff in ('table', 'interpolated'):
        return None
    raise ValveConfigError(f'unknown feedforward {ff!r}')


def evaluate(bench, table, conditions, config, progress=None, rows=None, examples=None):
    """
    Evaluate ``conditions`` with ``table``; return result rows and example records.

    ``rows`` (list) and ``examples`` (dict), when given, are filled as conditions finish.
    """
    rows = [] if rows is None else rows
    examples = {} if examples is None else examples
    by_pressure = {}
    for c in conditions:
        by_pressure.setdefault(c.dp_init_mpa, []).append(c)
    # From the highest pressure down: learning ends at the top of the table, so the supply
    # then only steps down between neighbours (refilling or venting the 38 L tank across
    # the whole range costs seconds of simulated time per change).
    for p_mpa in sorted(by_pressure, reverse=True):
        bench.set_supply(p_mpa * MPA)
        for c in by_pressure[p_mpa]:
            ff = feedforward_row(c.ff, table)
            rmses = []
            for _ in range(config.eval_trials):
                record = bench.run_trial(table=table, feedforward=ff)
                rmses.append(record.rmse_mm)
            examples[(p_mpa, c.ff)] = (record, bench.last_mass_flow.copy())
            rows.append({'table': c.table, 'dp_init_mpa': c.dp_init_mpa, 'ff': c.ff,
                         'case': c.case, 'rmse_mm': float(np.mean(rmses)),
                         'rmse_trials_mm': [float(x) for x in rmses],
                         'paper_rmse_mm': c.paper_rmse_mm})
            if progress:
                progress(f'eval {p_mpa:.3f} MPa {c.ff}', 0, rows[-1]['rmse_mm'], None)
    order = {(c.table, c.dp_init_mpa, c.ff): k for k, c in enumerate(conditions)}
    rows.sort(key=lambda r: order.get((r['table'], r['dp_init_mpa'], r['ff']), len(order)))
    return rows, examples


def conditions_of(config):
    """Return the evaluated conditions: Tables II and III (unless off), extra pressures."""
    paper = PAPER_CONDITIONS if config.paper_tables else ()
    return paper + eval_conditions(config.eval_pressures_mpa)


def results_dict(config, rows, curves):
    """Return the ``results.json`` content of a run (rows and learning curves)."""
    return {'sample_rate_hz': config.sample_rate_hz, 'seed': config.seed,
            'iterations': config.iterations, 'eval_trials': config.eval_trials,
            'rows': rows, 'learning': curves}


def run_offline(config=ExperimentConfig(), progress=None):
    """
    Run the whole reproduction offline.

    Returns
    -------
    dict
        ``results`` (the ``results.json`` content), plus ``table`` (LookupTable),
        ``examples`` and ``learning_records`` for the figures; with ``config.references``
        also ``general`` (the fitted BasisFeedforward), ``reference_examples`` and, with
        mass-flow profiles among them, ``flow_examples`` (``results['flow']`` the
        identified characteristic).

    """
    bench = OfflineBench(config)
    learning, curves, records = learn_table(bench, config, progress)
    rows, examples = evaluate(bench, learning.table, conditions_of(config), config, progress)
    table = learning.table
    growth_records = {}
    growth = (grow_table(bench, learning, config, progress, records=growth_records)
              if config.grow_pressures_mpa else {})
    general, reference_examples, flow_examples, flow = None, {}, {}, None
    if config.references:
        from poppet_valve_ros.experiment import any_reference
        from poppet_valve_ros.experiment import flow_tracking
        trainer, training = any_reference.learn_general_locally(
            bench, any_reference.learned_trials(records, config, growth, growth_records),
            config, progress)
        general = bench.general     # what the references ran; the flow profiles refine it
        any_reference.evaluate_references(bench, config.references, config, progress, rows,
                                          reference_examples)
        profiles = any_reference.flow_specs(config.references)
        if profiles:
            _, flow = flow_tracking.run_flow(bench, profiles, config, progress, rows,
                                             flow_examples, trainer)
        if config.reference_floors:
            any_reference.learn_floors(bench, config.references, config, progress, rows)
    results = results_dict(config, rows, curves)
    if growth:
        results['growth'] = growth
    if config.references:
        results['training'] = training
    if flow:
        results['flow'] = flow
    return {'results': results, 'table': table, 'examples': examples,
            'learning_records': records, 'general': general,
            'reference_examples': reference_examples, 'flow_examples': flow_examples}
