"""
Mass-flow tracking evaluated: a flow profile [kg/s] followed at whatever pressure the supply has.

The bench follows a profile as a position reference through the inverse of the valve's
identified flow characteristic, the upstream pressure anticipated from the last trial of
the same feedforward mode (:class:`~poppet_valve_ros.controllers.flow_reference.
FlowReference`: offline the bench, through ROS the controller), tracked with feedback
alone or with the generalising feedforward (any reference, no learning trial on it).

Rows of ``results.json``: ``{"table": "references", "reference": NAME, "dp_init_mpa": P,
"ff": "none" | "general", "rmse_rel": ..., "overshoot_rel": ..., "estimate_rel": ...,
"rmse_mm": ...}``: ``rmse_rel`` the RMS of the sensor's reading minus the profile as the
sensor reads it (through its identified lag,
:meth:`~poppet_valve_ros.controllers.flow_characteristic.FlowCharacteristic.as_sensed`:
what it would read of a flow that followed the profile exactly) over the trial against the
profile's amplitude, ``overshoot_rel`` the reading's largest excess over the profile's end
against the amplitude (a step up; 0 when it stays below), ``rmse_rel_raw`` and
``overshoot_rel_raw`` the same two against the profile itself (the sensor's lag counted as
an error of the flow),
``estimate_rel`` the RMS of the characteristic's estimate minus the reading against the
profile's end, ``rmse_rel_estimated`` and ``overshoot_rel_estimated`` the same two errors of
the characteristic's estimate at every sample instead of the sparse readings
(:func:`estimated_flow_errors`), ``overshoot_rel_period`` the overshoot of that estimate
averaged over one period of the dither instead (:func:`period_overshoot`: the flow's
response without the dither's ripple), ``rmse_mm`` the position tracking of the position
reference the profile became.
"""

import dataclasses
import inspect

import numpy as np

from poppet_valve_ros.controllers.air_force import AirForce
from poppet_valve_ros.controllers.air_force import fade_weight
from poppet_valve_ros.controllers.control_loop import ControlLoop
from poppet_valve_ros.controllers.flow_characteristic import fit_sensor_lag
from poppet_valve_ros.controllers.flow_characteristic import FlowCharacteristic
from poppet_valve_ros.controllers.flow_characteristic import identify
from poppet_valve_ros.controllers.flow_characteristic import UP_DOWN_STAIRCASES_M
from poppet_valve_ros.controllers.flow_reference import flow_profile
from poppet_valve_ros.controllers.flow_reference import period_mean
from poppet_valve_ros.controllers.flow_reference import zero_phase_low_pass
from poppet_valve_ros.controllers.friction_tracking import adds_change
from poppet_valve_ros.errors import ValveConfigError

MPA = 1.0e6

#: Built-in mass-flow profiles [kg/s]: a step and a ramp, from a small flow (the poppet just
#: off its seat) to 0.8 g/s, what the valve passes from 0.05 MPa up (0.96 g/s wide open
#: there, 2.9 g/s at 0.30 MPa).
BUILTIN_FLOW_PROFILES = (
    {'name': 'flow_step_0.8gs', 'type': 'flow_step', 'start': 0.1e-3, 'end': 0.8e-3,
     'rise_time': 8.0e-3, 'delay': 0.02, 'duration': 0.2},
    {'name': 'flow_ramp_0.8gs', 'type': 'flow_ramp', 'start': 0.1e-3, 'end': 0.8e-3,
     'ramp_time': 0.03, 'delay': 0.02, 'duration': 0.2},
)
#: Cutoff of the zero-phase low pass on the flow estimated at every sample [Hz]: the
#: position sensor's noise (0.4 um RMS on the emulated rig, some 5 mg/s of flow at
#: 0.30 MPa) would otherwise set a trial's largest excess (about 2 % of the step above the
#: simulated flow's, in a study at 0.20 and 0.30 MPa); the 8 ms rise and the supply line's
#: ringing near 30 Hz pass (the peak then about 1 % of the step below the simulated one).
ESTIMATE_CUTOFF_HZ = 500.0
#: Frequency of the loop's dither [Hz] (the paper's 400 Hz, ControlLoop's default, which
#: both benches run): over one of its periods :func:`period_overshoot` averages.
DITHER_HZ = float(inspect.signature(ControlLoop).parameters['dither_frequency_hz'].default)
#: Pressures of the mass-flow evaluation [MPa].
FLOW_PRESSURES_MPA = (0.05, 0.10, 0.15, 0.20, 0.25, 0.30)
#: Trials of each feedforward mode before those evaluated: their pressure traces predict
#: the next trial's.
ANTICIPATION_TRIALS = 1


def flow_errors(measured_kg_s, profile_kg_s):
    """
    Return ``(rmse_rel, overshoot_rel)`` of a measured flow against its profile [1].

    Samples where the flow was not measured (NaN: through ROS the sensor's 100 Hz against
    the control rate) are left out.
    """
    measured, profile = np.asarray(measured_kg_s, dtype=float), np.asarray(profile_kg_s)
    start, end = float(profile[0]), float(profile[-1])
    amplitude = abs(end - start) or 1.0
    seen = np.isfinite(measured)
    if not np.any(seen):
        raise ValveConfigError('no flow sample in the trial: is the flow sensor on the bus?')
    measured, profile = measured[seen], profile[seen]
    rmse_rel = float(np.sqrt(np.mean((measured - profile) ** 2)) / amplitude)
    excess = (np.max(measured) - end) if end >= start else (end - np.min(measured))
    return rmse_rel, float(max(excess, 0.0) / amplitude)


def estimate_error(characteristic, record, measured_kg_s, profile_kg_s):
    """
    Return the RMS of the flow estimate minus the sensor over a trial, against the profile's end.

    The estimate of the characteristic at the trial's measured opening and upstream
    pressure, sample by sample, as the sensor reads it (through its identified lag,
    :meth:`~poppet_valve_ros.controllers.flow_characteristic.FlowCharacteristic.sensed`);
    samples without a reading (NaN) left out [1].
    """
    measured = np.asarray(measured_kg_s, dtype=float)
    n = min(measured.size, len(record.position))
    estimate = characteristic.sensed(record.position[:n], record.upstream_pressure[:n],
                                     record.sample_rate_hz)
    seen = np.isfinite(measured[:n]) & np.isfinite(estimate)
    if not np.any(seen):
        return float('nan')
    diff = estimate[seen] - measured[:n][seen]
    return float(np.sqrt(np.mean(diff ** 2)) / (abs(float(profile_kg_s[-1])) or 1.0))


def _estimated_flow(characteristic, record, profile_kg_s):
    """Return ``(flow, profile)``: the estimate at every sample [kg/s], the profile as long."""
    n = min(len(profile_kg_s), len(record.position))
    flow = characteristic.mass_flow(record.position[:n], record.upstream_pressure[:n])
    return flow, np.asarray(profile_kg_s)[:n]


def estimated_flow_errors(characteristic, record, profile_kg_s):
    """
    Return ``(rmse_rel, overshoot_rel)`` of the flow the characteristic gives at every sample.

    :func:`flow_errors` of the characteristic's estimate at the trial's measured opening
    and upstream pressure, sample by sample (the flow through the valve, not lagged),
    against the profile: what the sensor's sparse readings cannot resolve (at 100 Hz an
    8 ms rise falls between two readings, and where they fall decides much of the
    readings' RMSE and whether they catch the peak), as good as the estimate
    (:func:`estimate_error`). The estimate is low-passed without delay at
    :data:`ESTIMATE_CUTOFF_HZ` first (the zero-phase filter the pressure prediction uses
    too, :func:`~poppet_valve_ros.controllers.flow_reference.zero_phase_low_pass`) [1].
    """
    flow, profile = _estimated_flow(characteristic, record, profile_kg_s)
    return flow_errors(zero_phase_low_pass(flow, record.sample_rate_hz, ESTIMATE_CUTOFF_HZ),
                       profile)


def period_overshoot(characteristic, record, profile_kg_s, frequency_hz=DITHER_HZ):
    """
    Return the overshoot of the flow estimated at every sample, over one dither period [1].

    The characteristic's estimate at the trial's measured opening and upstream pressure
    (as :func:`estimated_flow_errors`), averaged over one period of ``frequency_hz``
    [Hz] (:func:`~poppet_valve_ros.controllers.flow_reference.period_mean`) instead of
    low-passed at :data:`ESTIMATE_CUTOFF_HZ`: the dither moves the 2.7 g poppet by a few
    micrometres at its frequency, a zero-mean ripple of the flow that the 500 Hz low pass
    keeps; averaged over its period, what is left is the flow's response to the profile.
    Its largest excess over the profile's end against the amplitude (:func:`flow_errors`).
    """
    flow, profile = _estimated_flow(characteristic, record, profile_kg_s)
    return flow_errors(period_mean(flow, record.sample_rate_hz, frequency_hz), profile)[1]


def evaluate_flow_profiles(bench, specs, characteristic, config, pressures_mpa=None,
                           anticipation_trials=ANTICIPATION_TRIALS, progress=None, rows=None,
                           examples=None, air_force=None, dither_hz=DITHER_HZ):
    """
    Track every profile at every pressure: feedback alone and the generalising feedforward.

    At each pressure and for each profile the bench takes the profile
    (``set_flow_profile(spec, characteristic, air_force, config.stiffness_compensation,
    config.pressure_feedforward, config.pressure_fade_pa)``: with ``air_force`` the
    feedback compensates the air's negative stiffness, and the feedforward mode feeds the
    measured upstream pressure's change of the air force forward, faded in over
    ``dP_init``; the row's ``pressure_feedforward`` is the gain at its pressure); for each
    mode (``ff: none``, feedback alone, and ``ff: general``) ``anticipation_trials`` trials
    run first (their pressure traces predict the next trial's, counted as
    ``anticipation_trials`` in the rows), then ``config.eval_trials`` trials, each
    predicted from the one before, their errors averaged (the largest overshoot kept). The
    sensor's readings are compared with the profile through the sensor's identified lag
    (``characteristic.as_sensed``), and, as ``*_raw``, with the profile itself.

    The bench takes ``set_supply``, ``set_flow_profile``, ``run_trial(feedforward=...)`` and
    gives ``last_mass_flow`` (the flow sensor per sample of the last trial, NaN where it
    sent none). Returns the rows (filled into ``rows`` when given); ``examples`` gets
    ``(name, p_mpa, ff) -> (TrialRecord, measured flow, profile)``. ``dither_hz`` [Hz]:
    the loop's dither frequency, over whose period ``overshoot_rel_period`` averages.
    """
    rows = [] if rows is None else rows
    examples = {} if examples is None else examples
    rate = config.sample_rate_hz
    for p_mpa in (FLOW_PRESSURES_MPA if pressures_mpa is None else pressures_mpa):
        bench.set_supply(p_mpa * MPA)
        for spec in specs:
            profile = flow_profile(spec, rate)
            read = characteristic.as_sensed(profile, rate)     # a perfect flow, as read
            bench.set_flow_profile(spec, characteristic, air_force,
                                   config.stiffness_compensation, config.pressure_feedforward,
                                   config.pressure_fade_pa)
            for ff in ('none', 'general'):
                for _ in range(anticipation_trials):
                    bench.run_trial(feedforward=ff)
                errors, raw, estimates, rmse_mm, through, period = [], [], [], [], [], []
                for _ in range(config.eval_trials):
                    record = bench.run_trial(feedforward=ff)
                    flow = np.array(bench.last_mass_flow, dtype=float)
                    errors.append(flow_errors(flow, read))
                    raw.append(flow_errors(flow, profile))
                    estimates.append(estimate_error(characteristic, record, flow, profile))
                    through.append(estimated_flow_errors(characteristic, record, profile))
                    period.append(period_overshoot(characteristic, record, profile, dither_hz))
                    rmse_mm.append(record.rmse_mm)
                examples[(spec['name'], p_mpa, ff)] = (record, flow, profile)
                rows.append({'table': 'references', 'reference': spec['name'],
                             'dp_init_mpa': p_mpa, 'ff': ff,
                             'rmse_rel': float(np.mean([e[0] for e in errors])),
                             'overshoot_rel': float(max(e[1] for e in errors)),
                             'rmse_rel_raw': float(np.mean([e[0] for e in raw])),
                             'overshoot_rel_raw': float(max(e[1] for e in raw)),
                             'estimate_rel': float(np.mean(estimates)),
                             'rmse_rel_estimated': float(np.mean([e[0] for e in through])),
                             'overshoot_rel_estimated': float(max(e[1] for e in through)),
                             'overshoot_rel_period': float(max(period)),
                             'rmse_mm': float(np.mean(rmse_mm)),
                             'rmse_rel_trials': [float(e[0]) for e in errors],
                             'rmse_rel_estimated_trials': [float(e[0]) for e in through],
                             'anticipation_trials': anticipation_trials,
                             'stiffness_compensation': config.stiffness_compensation
                             if air_force is not None else 0.0,
                             'pressure_feedforward': config.pressure_feedforward
                             * fade_weight(config.pressure_fade_pa, p_mpa * MPA)
                             if air_force is not None and ff != 'none' else 0.0,
                             'friction_tracking': adds_change(config.friction_tracking,
                                                              ff, True)})
                if progress:
                    progress(f'flow {spec["name"]} {p_mpa:.3f} MPa {ff}', 0,
                             rows[-1]['rmse_mm'], None)
    return rows


def flow_pressures(config):
    """Return the pressures mass-flow profiles are run at: the evaluated ones above 0 [MPa]."""
    from poppet_valve_ros.experiment.any_reference import evaluation_pressures
    return tuple(p for p in evaluation_pressures(config) if p > 0.0)


def flow_table_pressures(config):
    """
    Return the table pressures above 0 [MPa], ascending.

    Where the flow characteristic is identified and the profiles learn: at 0 MPa no air
    flows.
    """
    return sorted(p for p in config.table_pressures_mpa if p > 0.0)


def identify_on(bench, config, progress=None):
    """
    Identify the flow characteristic on a bench at the table pressures above 0.

    Two staircase trials per pressure: up through the openings from the seat, and down
    through them from the top.

    The characteristic is fitted to the plateaus where the poppet held still
    (:meth:`~poppet_valve_ros.controllers.flow_characteristic.FlowSamples.held`); their
    coil currents, and those where it swung (the mean current still balances the mean
    force), then fit the static air force
    (:class:`~poppet_valve_ros.controllers.air_force.AirForce`); where they cannot (no
    current in the records, a single pressure) there is none, and ``air_force_error`` says
    why: the profiles then run without stiffness compensation.

    Returns
    -------
    (FlowCharacteristic, AirForce or None, dict)
        The characteristic, the air force and their summary for ``results.json``:
        ``trials``, ``plateaus`` (those the characteristic is fitted to), ``left_out``
        (still drifting, unread or swinging), ``swinging`` (fitted by the air force
        only), ``fit_rms_rel``, ``critical_ratio``,
        ``knots_m``, ``conductances``, ``sensor_time_constant_s`` (the sensor's lag,
        fitted to the same trials: :func:`~poppet_valve_ros.controllers.
        flow_characteristic.fit_sensor_lag`), ``sensor_lag_rms_kg_s`` (its residual),
        ``air_force`` (coefficients), ``air_force_rms_a`` and ``air_force_error``.

    """
    pressures = flow_table_pressures(config)
    if not pressures:
        raise ValveConfigError('the flow characteristic needs a table pressure above 0')
    samples = identify(bench, pressures, UP_DOWN_STAIRCASES_M)
    held = samples.held()
    characteristic, rms_rel = FlowCharacteristic.fit(
        held.position_m, held.upstream_pressure_pa, held.mass_flow_kg_s,
        ambient_pressure_pa=config.params.supply.ambient_pressure)
    lag_s, lag_rms = fit_sensor_lag(characteristic, samples.traces, config.sample_rate_hz)
    characteristic = dataclasses.replace(characteristic, sensor_time_constant_s=lag_s)
    air_force, air_rms, air_error = None, None, None
    if samples.current_a is None or not np.all(np.isfinite(samples.current_a)):
        air_error = 'the records carry no coil current'
    else:
        try:
            air_force, air_rms = AirForce.fit(characteristic, samples.position_m,
                                              samples.upstream_pressure_pa, samples.current_a)
        except ValveConfigError as exc:     # e.g. one pressure: no stiffness compensation
            air_error = str(exc)
    if progress:
        progress('flow identification', samples.trials, 0.0, None)
    return characteristic, air_force, {
        'trials': samples.trials, 'plateaus': int(held.position_m.size),
        'left_out': samples.unsteady + samples.swinging, 'swinging': samples.swinging,
        'fit_rms_rel': float(rms_rel),
        'critical_ratio': characteristic.critical_ratio,
        'sensor_time_constant_s': lag_s, 'sensor_lag_rms_kg_s': lag_rms,
        'knots_m': [float(x) for x in characteristic.knots_m],
        'conductances': [float(x) for x in characteristic.conductances],
        'air_force': None if air_force is None else list(air_force.coefficients),
        'air_force_rms_a': air_rms, 'air_force_error': air_error}


def profile_trials(bench, specs, characteristic, air_force, config, trials):
    """
    Yield ``(p_mpa, spec, j)`` for ``trials`` trials of each profile at each table pressure.

    The table pressures above 0, in ascending order [MPa]: before the first trial of a
    pressure the bench's supply is set to it, before the first of a profile the bench takes
    the profile (``set_flow_profile(spec, characteristic, air_force,
    config.stiffness_compensation, config.pressure_feedforward, config.pressure_fade_pa)``);
    ``j`` counts the trials of that profile at that pressure from 0. The caller runs the
    trial.
    """
    for p_mpa in flow_table_pressures(config):
        bench.set_supply(p_mpa * MPA)
        for spec in specs:
            bench.set_flow_profile(spec, characteristic, air_force,
                                   config.stiffness_compensation, config.pressure_feedforward,
                                   config.pressure_fade_pa)
            for j in range(trials):
                yield p_mpa, spec, j


def learn_profiles(bench, specs, characteristic, air_force, trainer, config, progress=None):
    """
    Refine the generalising feedforward on the profiles themselves at every table pressure.

    Basis-function ILC online, as the ilc node does for any reference that is not the
    table's: at each table pressure above 0 and for each profile,
    ``config.flow_learning_trials`` trials with the generalising feedforward as it stands
    (the first anticipated from the pressure now, the others from the trial before), each
    fitted into the row of that pressure with the references it already holds
    (``trainer.trial(bench, pressure_pa)``: offline
    :class:`~poppet_valve_ros.experiment.any_reference.LocalGeneral`, through ROS the ilc
    node), then ``trainer.finish(bench)``. Pressures between two rows are served by the
    interpolation of eq. (6), with no trial there.

    Returns the summary for ``results.json`` ``"flow"`` ``"learning"``: ``trials``,
    ``trials_per_profile`` and ``rmse_mm`` (``name -> {p: [position RMSE of each trial]}``).
    """
    from poppet_valve_ros.experiment.any_reference import learning_trial
    curves = {spec['name']: {} for spec in specs}
    trials = 0
    for p_mpa, spec, j in profile_trials(bench, specs, characteristic, air_force, config,
                                         config.flow_learning_trials):
        learning_trial(bench, trainer, p_mpa, spec['name'], j, curves, progress, 'learn')
        trials += 1
    trainer.finish(bench)
    return {'trials': trials, 'trials_per_profile': config.flow_learning_trials,
            'rmse_mm': curves}


class LocalProfileRows:
    """
    The profiles' own rows learned in this process, on an offline bench.

    Each profile gets a :class:`~poppet_valve_ros.controllers.lookup_table.LookupTable` of
    zeros over the table pressures above 0 (a mass flow needs a pressure difference), put
    in ``bench.profile_rows``; each trial's record keeps the part they added
    (``profile_part``), which :class:`~poppet_valve_ros.controllers.table_learning.
    TableLearner` updates by eq. (5), with its roll-back and convergence, as the ilc node
    does with ``profile_rows`` (:class:`~poppet_valve_ros.experiment.stack.RosProfileRows`).

    Parameters
    ----------
    config : ExperimentConfig
        Rate, learning gain, current limit and table pressures.

    """

    def __init__(self, config):
        from poppet_valve_ros.controllers.ilc import IlcUpdate
        self.config = config
        self.ilc = IlcUpdate(config.sample_rate_hz, learning_gain=config.learning_gain)
        self.learners = {}

    def start(self, bench, specs):
        """Give each profile zero rows of its own, in ``bench.profile_rows``."""
        from poppet_valve_ros.controllers.lookup_table import LookupTable
        from poppet_valve_ros.controllers.table_learning import TableLearner
        rate = self.config.sample_rate_hz
        pressures = [p * MPA for p in flow_table_pressures(self.config)]
        for spec in specs:
            rows = LookupTable.zeros(pressures, len(flow_profile(spec, rate)), rate,
                                     current_limit=self.config.params.poppet.current_limit)
            self.learners[spec['name']] = TableLearner(rows, self.ilc)
            bench.profile_rows[spec['name']] = rows

    def trial(self, bench, name):
        """Run a trial of profile ``name``; learn its rows; return (record, outcome)."""
        learner = self.learners[name]
        record = bench.run_trial(feedforward='general')
        outcome = learner.learn(dataclasses.replace(record, feedforward=record.profile_part))
        bench.profile_rows[name] = learner.table        # a new table after each update
        return record, outcome

    def finish(self, bench):
        """Return the rows learned (name -> LookupTable); they stay in ``bench.profile_rows``."""
        return {name: learner.table for name, learner in self.learners.items()}


def learn_profile_rows(bench, specs, characteristic, air_force, config, progress=None,
                       learning=None):
    """
    Learn each profile's own row at every table pressure above 0: ILC on what is left.

    The generalising feedforward serves any reference, but what its basis cannot express
    stays in every trial: on a flow profile, the position error where the supply line
    rings after the opening and at the end of the rise, which (at some 12 mg/s per
    micrometre of opening at 0.30 MPa) overshoots the flow. Here each profile gets rows of
    its own over the table pressures above 0, added to the generalising feedforward in its
    trials and interpolated at the trial's ``dP_init`` by eq. (6). At each pressure
    ``config.flow_row_trials`` trials run; after each, the row takes the update of eq. (5),
    ``r_{j+1} = Q (r_j + L e_j)``, of the part it added. The generalising feedforward
    itself does not change. ``learning`` learns them: :class:`LocalProfileRows` (the
    default, in this process) or :class:`~poppet_valve_ros.experiment.stack.
    RosProfileRows` (the ilc node, through ROS).

    The paper's method (one row per pressure for one reference) on each profile: the
    profile must be the one evaluated, and a changed profile needs rows of its own.

    Returns the summary for ``results.json`` ``"flow"`` ``"rows"``: ``trials``,
    ``trials_per_profile``, ``rmse_mm`` (``name -> {p: [position RMSE of each trial]}``)
    and ``peak_a`` (name -> the largest ``|current|`` its rows hold at the end [A], as the
    bench adds them: offline its own, through ROS the controller's).
    """
    learning = learning or LocalProfileRows(config)
    curves = {spec['name']: {} for spec in specs}
    trials = 0
    learning.start(bench, specs)
    for p_mpa, spec, j in profile_trials(bench, specs, characteristic, air_force, config,
                                         config.flow_row_trials):
        record, outcome = learning.trial(bench, spec['name'])
        curves[spec['name']].setdefault(f'{p_mpa:.3f}', []).append(float(record.rmse_mm))
        trials += 1
        if progress:
            progress(f'row {spec["name"]} {p_mpa:.3f} MPa', j, record.rmse_mm, outcome)
    learned = learning.finish(bench)
    return {'trials': trials, 'trials_per_profile': config.flow_row_trials, 'rmse_mm': curves,
            'peak_a': {name: float(np.max(np.abs(rows.rows)))
                       for name, rows in learned.items()}}


def run_flow(bench, specs, config, progress=None, rows=None, examples=None, trainer=None,
             row_learning=None):
    """
    Identify the characteristic, learn the profiles, track each at :func:`flow_pressures`.

    The bench's ``general`` feedforward must be fitted. With a ``trainer`` (the one that
    trained the generalising feedforward) and ``config.flow_learning_trials``, the
    feedforward is first refined on the profiles (:func:`learn_profiles`); with
    ``config.flow_row_trials``, each profile then learns rows of its own
    (:func:`learn_profile_rows` with ``row_learning``, by default in this process).
    Returns ``(characteristic, summary)``: the summary of :func:`identify_on` with
    ``learning`` (None without), ``learning_trials``, ``rows`` (the profiles' own rows,
    None without) and ``extra_trials``, every trial the mass flow took beyond the
    evaluation itself (identification, learning, the profiles' rows and the anticipation
    trials of each mode).
    """
    characteristic, air_force, summary = identify_on(bench, config, progress)
    learning = None
    if trainer is not None and config.flow_learning_trials:
        learning = learn_profiles(bench, specs, characteristic, air_force, trainer, config,
                                  progress)
    own_rows = None
    if config.flow_row_trials:
        own_rows = learn_profile_rows(bench, specs, characteristic, air_force, config,
                                      progress, row_learning)
    pressures = flow_pressures(config)
    evaluate_flow_profiles(bench, specs, characteristic, config, pressures_mpa=pressures,
                           progress=progress, rows=rows, examples=examples,
                           air_force=air_force)
    summary['pressures_mpa'] = list(pressures)
    summary['flow_period_s'] = config.flow_period_s
    summary['learning'] = learning
    summary['learning_trials'] = learning['trials'] if learning else 0
    summary['rows'] = own_rows
    summary['extra_trials'] = summary['trials'] + summary['learning_trials'] \
        + (own_rows['trials'] if own_rows else 0) \
        + 2 * ANTICIPATION_TRIALS * len(pressures) * len(specs)
    return characteristic, summary


def flow_rows(results):
    """Return the mass-flow rows of a run: ``(reference, dp_init_mpa) -> {ff: row}``."""
    by = {}
    for r in results['rows']:
        if r['table'] == 'references' and 'rmse_rel' in r:
            by.setdefault((r['reference'], r['dp_init_mpa']), {})[r['ff']] = r
    return by


def flow_summary(results):
    """
    Return, per profile, its least cut below feedback alone and its largest overshoot.

    Returns
    -------
    list of dict
        ``{'reference', 'least_cut', 'cut_at_mpa', 'worst_overshoot', 'overshoot_at_mpa',
        'worst_estimate', 'estimate_at_mpa'}`` in the order of the rows; where the rows have
        them, the same of the estimate at every sample: ``'least_cut_estimated',
        'cut_estimated_at_mpa', 'worst_overshoot_estimated', 'overshoot_estimated_at_mpa'``,
        and of it over one dither period: ``'worst_overshoot_period',
        'overshoot_period_at_mpa'``.

    """
    by = {}
    for (name, p), modes in flow_rows(results).items():
        by.setdefault(name, {})[p] = modes
    out = []
    for name, per_p in by.items():
        cuts, over = _cuts_and_overshoots(per_p, 'rmse_rel', 'overshoot_rel')
        est = {p: m['general']['estimate_rel'] for p, m in per_p.items()
               if 'general' in m and np.isfinite(m['general'].get('estimate_rel', np.nan))}
        if not cuts or not over:
            continue
        least, worst = min(cuts, key=cuts.get), max(over, key=over.get)
        entry = {'reference': name, 'least_cut': cuts[least], 'cut_at_mpa': least,
                 'worst_overshoot': over[worst], 'overshoot_at_mpa': worst}
        if est:
            w = max(est, key=est.get)
            entry.update(worst_estimate=est[w], estimate_at_mpa=w)
        cut_e, over_e = _cuts_and_overshoots(per_p, 'rmse_rel_estimated',
                                             'overshoot_rel_estimated')
        if cut_e and over_e:
            c, o = min(cut_e, key=cut_e.get), max(over_e, key=over_e.get)
            entry.update(least_cut_estimated=cut_e[c], cut_estimated_at_mpa=c,
                         worst_overshoot_estimated=over_e[o], overshoot_estimated_at_mpa=o)
        _, over_p = _cuts_and_overshoots(per_p, 'rmse_rel_estimated', 'overshoot_rel_period')
        if over_p:
            o = max(over_p, key=over_p.get)
            entry.update(worst_overshoot_period=over_p[o], overshoot_period_at_mpa=o)
        out.append(entry)
    return out


def _cuts_and_overshoots(per_p, rmse_key, overshoot_key):
    """
    Return ``({p: cut}, {p: overshoot})`` of one profile's rows, by one pair of keys [1].

    ``per_p`` maps a pressure to the rows ``{ff: row}``; the cut of the feedforward's
    flow RMSE below feedback alone where both have ``rmse_key`` (and feedback alone's is
    not 0), the feedforward's ``overshoot_key`` where it has one.
    """
    cuts = {p: 1.0 - m['general'][rmse_key] / m['none'][rmse_key] for p, m in per_p.items()
            if rmse_key in m.get('general', {}) and m.get('none', {}).get(rmse_key)}
    over = {p: m['general'][overshoot_key] for p, m in per_p.items()
            if overshoot_key in m.get('general', {})}
    return cuts, over


def prepare_general(config, dither=None, synchronised=True):
    """
    Make an offline bench with the generalising feedforward and the flow identified.

    Learns the table (:func:`~poppet_valve_ros.experiment.offline.learn_table`) and the
    generalising feedforward from its trials, and identifies the characteristic and the
    air force (:func:`identify_on`). Returns ``(bench, trainer, characteristic, air_force,
    summary)``: ``trainer`` the one that trained the feedforward (for
    :func:`learn_profiles`), ``summary`` that of :func:`identify_on`. ``dither``: the
    loop's :class:`~poppet_valve_ros.controllers.dither.Dither` for all of it (default:
    the loop's own, 400 Hz and 0.04 A); ``synchronised``: the loop's
    ``dither_synchronised`` (False: every trial meets the dither at a phase of its own).
    """
    from poppet_valve_ros.experiment import any_reference
    from poppet_valve_ros.experiment.offline import learn_table
    from poppet_valve_ros.experiment.offline import OfflineBench
    bench = OfflineBench(config)
    if dither is not None:
        bench.loop.dither = dither
    bench.loop.dither_synchronised = synchronised
    _, _, records = learn_table(bench, config)
    trainer, _ = any_reference.learn_general_locally(
        bench, any_reference.learned_trials(records, config), config)
    characteristic, air_force, summary = identify_on(bench, config)
    return bench, trainer, characteristic, air_force, summary


def prepare(config, say=None, synchronised=True):
    """
    Make an offline bench ready for the built-in profiles, as a study of them needs it.

    :func:`prepare_general`, then the feedforward refined on the profiles
    (``config.flow_learning_trials``, :func:`learn_profiles`) and their own rows
    (``config.flow_row_trials``, :func:`learn_profile_rows`). ``say`` (e.g. ``print``)
    gets a line on each step; ``synchronised`` as :func:`prepare_general`'s. Returns
    ``(bench, characteristic, air_force)``.
    """
    say = say or (lambda line: None)
    bench, trainer, characteristic, air_force, summary = prepare_general(
        config, synchronised=synchronised)
    learned = []
    if config.flow_learning_trials:
        learned.append(('learned', learn_profiles(bench, BUILTIN_FLOW_PROFILES, characteristic,
                                                  air_force, trainer, config)))
    if config.flow_row_trials:
        learned.append(('own rows of', learn_profile_rows(
            bench, BUILTIN_FLOW_PROFILES, characteristic, air_force, config)))
    for what, learning in learned:
        for name, per_p in learning['rmse_mm'].items():
            say(f'{what} {name}: ' + ', '.join(
                f'{p} MPa ' + ' '.join(f'{1e3 * v:.1f}' for v in curve) + ' um'
                for p, curve in per_p.items()))
    say(f'flow characteristic: {summary["trials"]} trials, {summary["plateaus"]} steady '
        f'plateaus ({summary["left_out"]} left out), RMS {100 * summary["fit_rms_rel"]:.2f} '
        f'%, b {characteristic.critical_ratio:.2f}')
    if air_force is not None:
        say(f'air force: coefficients {air_force.coefficients}, RMS '
            f'{1e3 * summary["air_force_rms_a"]:.2f} mA')
    return bench, characteristic, air_force


def main(argv=None):
    """
    Learn the table offline, identify the flow characteristic, track the built-in profiles.

    ``python -m poppet_valve_ros.experiment.flow_tracking [--seed N] [--anticipation K]
    [--compensation S] [--pressure-feedforward G] [--learning-trials N] [--row-trials N]
    [--learned-pressure] [--no-friction-tracking] [--pressures MPA ...]``: prints the
    identification, the learning and one line per row (each the mean of 3 trials).
    """
    import argparse
    import time

    from poppet_valve_ros.experiment.offline import ExperimentConfig

    parser = argparse.ArgumentParser(description=main.__doc__.strip().splitlines()[0])
    parser.add_argument('--seed', type=int, default=3)
    parser.add_argument('--anticipation', type=int, default=ANTICIPATION_TRIALS,
                        help='trials of each mode before those evaluated (default '
                        '%(default)s)')
    parser.add_argument('--compensation', type=float,
                        default=ExperimentConfig.stiffness_compensation,
                        help="gain s on the air's identified negative stiffness (default "
                        '%(default)s; 0: eq. (8) alone)')
    parser.add_argument('--pressure-feedforward', type=float,
                        default=ExperimentConfig.pressure_feedforward,
                        help="gain on the air force's change with the measured upstream "
                        'pressure, fed forward (default %(default)s; 0: none)')
    parser.add_argument('--pressure-feedforward-fade', type=float, nargs='*',
                        default=ExperimentConfig.pressure_feedforward_fade_mpa, metavar='MPA',
                        help='START FULL: the pressure feedforward off at a dP_init at or '
                        'below START, whole at or above FULL, linear between [MPa] (default '
                        '%(default)s; no values: whole at every pressure)')
    parser.add_argument('--pressures', type=float, nargs='+', default=FLOW_PRESSURES_MPA,
                        metavar='MPA', help='pressures of the profiles')
    parser.add_argument('--learning-trials', type=int,
                        default=ExperimentConfig.flow_learning_trials,
                        help='trials of each profile at every table pressure that refine the '
                        'generalising feedforward before the evaluation (default '
                        '%(default)s; 0: none)')
    parser.add_argument('--row-trials', type=int, default=ExperimentConfig.flow_row_trials,
                        help="trials of each profile at every table pressure that learn the "
                        "profile's own rows after those (default %(default)s; 0: none)")
    parser.add_argument('--learned-pressure', action='store_true',
                        help="the generalising feedforward's pressure columns: the measured "
                        "pressure's deviation fed forward with gains learned per row")
    parser.add_argument('--no-friction-tracking', action='store_true',
                        help="trials without the friction's change probed in the hold")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    config = ExperimentConfig(seed=args.seed, stiffness_compensation=args.compensation,
                              friction_tracking=not args.no_friction_tracking,
                              pressure_feedforward=args.pressure_feedforward,
                              pressure_feedforward_fade_mpa=tuple(
                                  args.pressure_feedforward_fade),
                              flow_learning_trials=args.learning_trials,
                              flow_row_trials=args.row_trials,
                              learned_pressure=args.learned_pressure)
    bench, characteristic, air_force = prepare(config, print)
    rows = evaluate_flow_profiles(bench, BUILTIN_FLOW_PROFILES, characteristic, config,
                                  pressures_mpa=tuple(args.pressures),
                                  anticipation_trials=args.anticipation,
                                  air_force=air_force)
    for row in rows:
        print(f'{row["reference"]:<16} {row["dp_init_mpa"]:.2f} MPa {row["ff"]:<8} rmse_rel '
              f'{row["rmse_rel"]:.4f} overshoot {row["overshoot_rel"]:.4f} estimate '
              f'{row["estimate_rel"]:.4f} position RMSE {row["rmse_mm"]:.4f} mm; every sample: '
              f'rmse_rel {row["rmse_rel_estimated"]:.4f} overshoot '
              f'{row["overshoot_rel_estimated"]:.4f} over a dither period '
              f'{row["overshoot_rel_period"]:.4f}')
    print(f'{time.perf_counter() - t0:.0f} s')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
