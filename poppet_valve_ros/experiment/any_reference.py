"""
Feedforward for references the table never learned: fit, evaluation, reference files.

After the table is learned on the paper's reference, the generalising feedforward of
:mod:`poppet_valve_ros.controllers.basis_feedforward` is fitted at every row from the best
of the trials the table learned from there (:func:`learned_trials`), then refined by
trials of a few training references at every table pressure (:data:`TRAINING_REFERENCES`,
:func:`train_general`: basis-function ILC over several references; the ilc node does the
same through ROS). No evaluated reference is among them. Every reference of a file
(or the built-in set) is then run at every evaluated pressure with feedback alone
(``ff: none``) and with the generalising feedforward (``ff: general``), with no learning
trial on it: rows ``{"table": "references", "reference": NAME, "dp_init_mpa": P,
"ff": ..., "rmse_mm": ...}`` of ``results.json``.

A reference file is a YAML list; each entry a ``name`` and the keys of
:func:`poppet_valve_ros.references.from_spec` (``type: step | ramp | multi | paper``), in
SI units, or a mass-flow profile (``type: flow_step | flow_ramp``, the keys of the step and
the ramp with ``start`` and ``end`` in kg/s; :mod:`~poppet_valve_ros.experiment.
flow_tracking`, whose rows add ``rmse_rel``)::

    - {name: end_0.36mm, type: step, start: 4.0e-5, end: 3.6e-4, rise_time: 4.0e-3}
    - {name: ramp_10ms, type: ramp, start: 4.0e-5, end: 3.2e-4, ramp_time: 0.01}
    - {name: flow_step, type: flow_step, start: 1.0e-4, end: 8.0e-4, rise_time: 8.0e-3}
"""

import numpy as np

from poppet_valve_ros.controllers.basis_feedforward import BasisFit
from poppet_valve_ros.controllers.basis_feedforward import BasisLearning
from poppet_valve_ros.controllers.basis_feedforward import DEFAULT_PRESSURE_KNOTS_M
from poppet_valve_ros.controllers.basis_feedforward import ProcessSensitivity
from poppet_valve_ros.controllers.basis_feedforward import ReferenceBasis
from poppet_valve_ros.controllers.ilc import IlcUpdate
from poppet_valve_ros.controllers.lookup_table import LookupTable
from poppet_valve_ros.controllers.pid import PidGains
from poppet_valve_ros.controllers.table_learning import TableLearner
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.controllers.flow_reference import flow_profile
from poppet_valve_ros.controllers.flow_reference import is_flow
from poppet_valve_ros.experiment.flow_tracking import BUILTIN_FLOW_PROFILES
from poppet_valve_ros.references import from_spec
from poppet_valve_ros.valve_model.nominal import NominalPlant

MPA = 1.0e6

#: The built-in references, none used in training: another end position (below and above
#: the paper's 0.32 mm), half and double the rise time, a ramp and a two-step profile.
BUILTIN_REFERENCES = (
    {'name': 'end_0.28mm', 'type': 'step', 'start': 4.0e-5, 'end': 2.8e-4,
     'rise_time': 4.0e-3},
    {'name': 'end_0.36mm', 'type': 'step', 'start': 4.0e-5, 'end': 3.6e-4,
     'rise_time': 4.0e-3},
    {'name': 'rise_2ms', 'type': 'step', 'start': 4.0e-5, 'end': 3.2e-4, 'rise_time': 2.0e-3},
    {'name': 'rise_8ms', 'type': 'step', 'start': 4.0e-5, 'end': 3.2e-4, 'rise_time': 8.0e-3},
    {'name': 'ramp_10ms', 'type': 'ramp', 'start': 4.0e-5, 'end': 3.2e-4, 'ramp_time': 0.01},
    {'name': 'two_step', 'type': 'multi', 'levels': [4.0e-5, 2.8e-4, 3.6e-4],
     'times': [0.02, 0.1], 'rise_time': 4.0e-3, 'duration': 0.2},
)
#: The references the generalising feedforward is trained on beside the paper's, none of
#: them evaluated: end positions below and above the evaluated ones, a two-step profile of
#: other levels and times, a slower ramp to a higher opening, and a small step and a slow
#: ramp where mass-flow profiles at high pressure dwell; together they cover the stroke the
#: evaluated references use (0.04-0.40 mm).
TRAINING_REFERENCES = (
    {'name': 'train_end_0.24mm', 'type': 'step', 'start': 4.0e-5, 'end': 2.4e-4,
     'rise_time': 4.0e-3},
    {'name': 'train_end_0.40mm', 'type': 'step', 'start': 4.0e-5, 'end': 4.0e-4,
     'rise_time': 4.0e-3},
    {'name': 'train_two_step', 'type': 'multi', 'levels': [4.0e-5, 2.2e-4, 4.0e-4],
     'times': [0.02, 0.1], 'rise_time': 4.0e-3, 'duration': 0.2},
    {'name': 'train_ramp_20ms', 'type': 'ramp', 'start': 4.0e-5, 'end': 4.0e-4,
     'ramp_time': 0.02},
    {'name': 'train_end_0.12mm', 'type': 'step', 'start': 4.0e-5, 'end': 1.2e-4,
     'rise_time': 4.0e-3},
    {'name': 'train_ramp_40ms', 'type': 'ramp', 'start': 4.0e-5, 'end': 2.4e-4,
     'ramp_time': 0.04},
)
#: What ``experiment --offline`` runs by default: those and the built-in mass-flow profiles.
BUILTIN_SET = BUILTIN_REFERENCES + BUILTIN_FLOW_PROFILES


def load_references(path):
    """
    Read a reference file: a YAML list of ``{name, type, ...}`` mappings.

    Returns
    -------
    list of dict
        The entries, checked (each builds a reference; names unique).

    Raises
    ------
    ValveConfigError
        Unreadable YAML, not a list, an entry without a name, a duplicate name, or an
        entry :func:`~poppet_valve_ros.references.from_spec` refuses (with its index).

    """
    import yaml

    try:
        with open(path, encoding='utf-8') as stream:
            data = yaml.safe_load(stream)
    except (OSError, yaml.YAMLError) as exc:
        raise ValveConfigError(f'cannot read reference file {path}: {exc}') from exc
    if not isinstance(data, list) or not data:
        raise ValveConfigError(f'reference file {path} must hold a non-empty YAML list, '
                               f'got {type(data).__name__}')
    check_references(data, source=str(path))
    return data


def check_references(specs, source='references', sample_rate_hz=16_000.0):
    """Raise :class:`ValveConfigError` unless every spec builds, with a unique name."""
    names = set()
    for k, spec in enumerate(specs):
        if not isinstance(spec, dict) or not isinstance(spec.get('name'), str) \
                or not spec['name']:
            raise ValveConfigError(f'{source}: entry {k} needs a mapping with a name, got '
                                   f'{spec!r}')
        if spec['name'] in names:
            raise ValveConfigError(f'{source}: entry {k}: name {spec["name"]!r} is used twice')
        names.add(spec['name'])
        try:
            if is_flow(spec):
                flow_profile(spec, sample_rate_hz)
            else:
                build_reference(spec, sample_rate_hz)
        except ValveConfigError as exc:
            raise ValveConfigError(f'{source}: entry {k} ({spec["name"]}): {exc}') from exc


def position_specs(specs):
    """Return the position references of ``specs`` (the mass-flow profiles left out)."""
    return [spec for spec in specs if not is_flow(spec)]


def flow_specs(specs):
    """Return the mass-flow profiles of ``specs``."""
    return [spec for spec in specs if is_flow(spec)]


def build_reference(spec, sample_rate_hz):
    """Return the reference of one entry (its ``name`` kept) at ``sample_rate_hz`` [Hz]."""
    spec = dict(spec)
    name = spec.pop('name')
    ref = from_spec(spec, sample_rate_hz)
    return type(ref)(name, ref.positions, ref.sample_rate_hz)


def learned_trials(records, config, growth=None, growth_records=None):
    """
    Return, per row, the trials the table learned from, as the ilc node sees them.

    ``records`` of :func:`~poppet_valve_ros.experiment.offline.learn_table`: all but the
    last at each table pressure (not learned from); ``growth`` and ``growth_records`` of
    :func:`~poppet_valve_ros.experiment.offline.grow_table`: at a grown row, the trial that
    added it and those after.
    """
    out = {key: (trials[:config.iterations] if config.iterations else trials)
           for key, trials in records.items()}
    for key, entry in (growth or {}).items():
        if entry['grown_at_trial'] is not None:
            out[key] = (growth_records or {}).get(key, [])[entry['grown_at_trial']:]
    return out


def general_learning(records, config, basis=None):
    """
    Start the generalising feedforward at every row from the trials the table learned from.

    Parameters
    ----------
    records : dict
        ``'0.250' -> [TrialRecord, ...]`` (:func:`learned_trials`); at each pressure the
        valid trial of least RMSE is used, as the ilc node does through ROS.
    config : ExperimentConfig
        Rate, current limit.
    basis : ReferenceBasis, optional
        The functions (default: :class:`ReferenceBasis` at the run's rate).

    Returns
    -------
    BasisLearning
        Its rows fitted to the table's reference; :func:`train_general` adds others.

    Raises
    ------
    ValveConfigError
        No valid trial at some pressure.

    """
    rate, ambient = config.sample_rate_hz, config.params.supply.ambient_pressure
    basis = basis if basis is not None else ReferenceBasis(
        rate, NominalPlant(),
        pressure_knots_m=DEFAULT_PRESSURE_KNOTS_M if config.learned_pressure else None)
    learning = BasisLearning(BasisFit(basis, ProcessSensitivity(rate, PidGains(), basis.plant)),
                             config.params.poppet.current_limit)
    for key, trials in sorted(records.items(), key=lambda item: float(item[0])):
        valid = [r for r in trials if r.is_valid]
        if not valid:
            raise ValveConfigError(f'no valid trial at {key} MPa to fit the feedforward')
        best = min(valid, key=lambda r: r.rmse_mm)
        learning.observe(float(key) * MPA, best.reference_name, best.reference,
                         best.feedforward, best.error, best.rmse_mm, keep_best=True,
                         pressure_deviation_pa=pressure_deviation(best, ambient))
    return learning


def fit_general(records, config, basis=None):
    """Return :func:`general_learning`'s feedforward: the table's reference alone."""
    return general_learning(records, config, basis).feedforward()


def train_general(bench, trainer, config, progress=None):
    """
    Refine the generalising feedforward on :data:`TRAINING_REFERENCES` at every table row.

    At each table pressure, ``config.training_iterations`` rounds of one trial of every
    training reference with the generalising feedforward as it stands; ``trainer.trial(
    bench, pressure_pa)`` runs one and learns from it (offline :class:`LocalGeneral`,
    through ROS the ilc node), then ``trainer.finish(bench)`` ends the learning (the
    bench's feedforward is the one learned; through ROS the ilc node learns no more).
    Returns the summary for ``results.json``: ``references`` (names), ``iterations``,
    ``trials`` (all of them, beside the table's) and ``rmse_mm`` (``name -> {p: [RMSE of
    each round]}``).
    """
    rate = config.sample_rate_hz
    references = [(build_reference(spec, rate), spec) for spec in TRAINING_REFERENCES]
    curves = {spec['name']: {} for spec in TRAINING_REFERENCES}
    trials = 0
    rounds = config.training_iterations
    for p_mpa in (sorted(config.table_pressures_mpa, reverse=True) if rounds else ()):
        bench.set_supply(p_mpa * MPA)
        for j in range(rounds):
            for ref, spec in references:
                bench.set_reference(ref, spec)
                learning_trial(bench, trainer, p_mpa, spec['name'], j, curves, progress,
                               'train')
                trials += 1
    if trials:
        trainer.finish(bench)
    return {'references': [spec['name'] for spec in TRAINING_REFERENCES],
            'iterations': rounds, 'trials': trials, 'rmse_mm': curves}


def learning_trial(bench, trainer, p_mpa, name, j, curves, progress=None, phase='train'):
    """
    Run one learning trial at ``p_mpa`` [MPa] through ``trainer``; keep its RMSE in ``curves``.

    ``curves[name]['%.3f' % p_mpa]`` gets the trial's position RMSE [mm]; ``progress`` (if
    given) a line ``'{phase} {name} {p} MPa'`` with the trial's index ``j``. Returns the
    record.
    """
    record = trainer.trial(bench, p_mpa * MPA)
    curves[name].setdefault(f'{p_mpa:.3f}', []).append(float(record.rmse_mm))
    if progress:
        progress(f'{phase} {name} {p_mpa:.3f} MPa', j, record.rmse_mm, None)
    return record


def pressure_deviation(record, ambient_pressure_pa):
    """
    Return a trial's measured ``p_1 - p_init`` per sample [Pa] (``p_init`` of its dP_init).

    What the pressure columns of the generalising feedforward multiply
    (:meth:`~poppet_valve_ros.controllers.basis_feedforward.ReferenceBasis.matrix`), as the
    loop does: ``p_init = ambient + dP_init``, ``ambient_pressure_pa`` [Pa].
    """
    return np.asarray(record.upstream_pressure, dtype=float) - (
        ambient_pressure_pa + record.dp_init_pa)


class LocalGeneral:
    """
    Training in this process: each trial with the feedforward as learned, then learned from.

    The bench's ``general`` is set from ``learning`` (a
    :class:`~poppet_valve_ros.controllers.basis_feedforward.BasisLearning`) before every
    trial; a valid trial refines the row of the table pressure it ran at (the row the ilc
    node takes too: the nearest to the trial's measured ``dP_init``).
    """

    def __init__(self, learning):
        self.learning = learning

    def trial(self, bench, pressure_pa):
        """Run one trial of the bench's reference and learn from it at ``pressure_pa`` [Pa]."""
        bench.general = self.learning.feedforward()
        record = bench.run_trial(feedforward='general')
        if record.is_valid:
            self.learning.observe(
                pressure_pa, record.reference_name, record.reference, record.feedforward,
                record.error, record.rmse_mm, pressure_deviation_pa=pressure_deviation(
                    record, bench.config.params.supply.ambient_pressure))
        return record

    def finish(self, bench):
        """Leave the bench with the feedforward as learned."""
        bench.general = self.learning.feedforward()


def learn_general_locally(bench, records, config, progress=None):
    """
    Fit the generalising feedforward to the table's trials, train it on ``bench`` here.

    ``records`` are the learned trials (:func:`learned_trials`); the fit is
    :func:`general_learning`'s, the training :func:`train_general`'s through
    :class:`LocalGeneral`. Sets ``bench.general`` to the result and returns ``(trainer,
    training summary)``: the :class:`LocalGeneral` that goes on learning (the mass-flow
    profiles, :func:`~poppet_valve_ros.experiment.flow_tracking.run_flow`).
    """
    trainer = LocalGeneral(general_learning(records, config))
    training = train_general(bench, trainer, config, progress)
    trainer.finish(bench)       # also without training rounds: the table's fit
    return trainer, training


def evaluation_pressures(config):
    """Return the pressures the references are run at [MPa]: table, extra, 0.275."""
    extra = tuple(config.eval_pressures_mpa) + ((0.275,) if config.paper_tables else ())
    return tuple(sorted(set(config.table_pressures_mpa) | set(extra), reverse=True))


def evaluate_references(bench, specs, config, progress=None, rows=None, examples=None):
    """
    Run every position reference at every evaluated pressure: feedback alone and general.

    The bench (offline or through ROS) takes ``set_reference(reference, spec)`` and
    ``run_trial(feedforward=...)`` with a fixed row (zeros: feedback alone) or
    ``'general'`` (its generalising feedforward: offline the one :func:`fit_general`
    made, through ROS the controller's, fitted by the ilc node). Returns the rows (filled
    into ``rows`` when given, as they finish) and example records ``(reference name, p_mpa,
    ff) -> TrialRecord`` in ``examples``.
    """
    rows = [] if rows is None else rows
    examples = {} if examples is None else examples
    references = [(build_reference(spec, config.sample_rate_hz), spec)
                  for spec in position_specs(specs)]
    for p_mpa in (evaluation_pressures(config) if references else ()):
        bench.set_supply(p_mpa * MPA)
        for ref, spec in references:
            bench.set_reference(ref, spec)
            for ff, feedforward in (('none', np.zeros(len(ref))), ('general', 'general')):
                records = [bench.run_trial(feedforward=feedforward)
                           for _ in range(config.eval_trials)]
                rmses = [r.rmse_mm for r in records]
                examples[(ref.name, p_mpa, ff)] = records[-1]
                rows.append({'table': 'references', 'reference': ref.name,
                             'dp_init_mpa': p_mpa, 'ff': ff,
                             'rmse_mm': float(np.mean(rmses)),
                             'rmse_trials_mm': [float(x) for x in rmses]})
                if progress:
                    progress(f'ref {ref.name} {p_mpa:.3f} MPa {ff}', 0, rows[-1]['rmse_mm'],
                             None)
    return rows, examples


def learn_floors(bench, specs, config, progress=None, rows=None):
    """
    Learn a reference-specific row for every position reference at every table pressure.

    The paper's ILC (eq. 5) on that reference alone, ``config.iterations`` updates from
    feedback alone, as the table was learned on the paper's reference: rows ``{"table":
    "references", "reference": NAME, "dp_init_mpa": P, "ff": "specific", "rmse_mm": the
    last trial's, "rmse_trials_mm": the curve}``; what the generalising feedforward is
    compared with (:func:`floor_for`). Costs ``len(specs) x len(table pressures) x
    (iterations + 1)`` trials, none of them used by the generalising feedforward.
    """
    rows = [] if rows is None else rows
    rate = config.sample_rate_hz
    references = [(build_reference(spec, rate), spec) for spec in position_specs(specs)]
    for p_mpa in sorted(config.table_pressures_mpa, reverse=True):
        bench.set_supply(p_mpa * MPA)
        for ref, spec in references:
            bench.set_reference(ref, spec)
            table = LookupTable([p_mpa * MPA], np.zeros((1, len(ref))), rate,
                                current_limit=config.params.poppet.current_limit)
            learner = TableLearner(table, IlcUpdate(rate, learning_gain=config.learning_gain),
                                   patience=config.iterations + 1)
            curve = []
            for j in range(config.iterations + 1):
                record = bench.run_trial(table=learner.table)
                curve.append(record.rmse_mm)
                if j < config.iterations:
                    learner.learn(record)
                if progress:
                    progress(f'floor {ref.name} {p_mpa:.3f} MPa', j, record.rmse_mm, None)
            rows.append({'table': 'references', 'reference': ref.name, 'dp_init_mpa': p_mpa,
                         'ff': 'specific', 'rmse_mm': float(curve[-1]),
                         'rmse_trials_mm': [float(x) for x in curve]})
    return rows


def floor_for(results, reference, p_mpa):
    """
    Return the floor a reference's generalising feedforward is judged by at ``p_mpa`` [mm].

    Its own learned floor (the ``specific`` rows of :func:`learn_floors`) where the run has
    them, else the paper reference's table (:func:`floor_at` of the learning curves).
    """
    own = {f'{r["dp_init_mpa"]:.3f}': [r['rmse_mm']] for r in results['rows']
           if r['table'] == 'references' and r['reference'] == reference
           and r['ff'] == 'specific'}
    return floor_at(own or results['learning'], p_mpa)


def floor_at(curves, p_mpa):
    """
    Return the learned floor at ``p_mpa`` [mm]: the paper reference's table there.

    The last RMSE of the learning curve at a table pressure; between two, the larger of
    the neighbours'; outside the table, the end's. None without curves.
    """
    finals = {float(k): v[-1] for k, v in curves.items() if v}
    if not finals:
        return None
    ps = sorted(finals)
    lower = max((q for q in ps if q <= p_mpa + 1e-9), default=ps[0])
    upper = min((q for q in ps if q >= p_mpa - 1e-9), default=ps[-1])
    return max(finals[lower], finals[upper])


def position_rows(results):
    """Return the ``references`` rows of the position references (no ``rmse_rel``)."""
    return [r for r in results['rows'] if r['table'] == 'references' and 'rmse_rel' not in r]


def reference_summary(results):
    """
    Return, per reference, its worst ratio to the floor and its least cut below feedback.

    Returns
    -------
    list of dict
        ``{'reference', 'worst_floor_ratio', 'at_mpa', 'least_cut', 'cut_at_mpa'}`` in the
        order of the rows.

    """
    rows = position_rows(results)
    by = {}
    for r in rows:
        by.setdefault(r['reference'], {}).setdefault(r['dp_init_mpa'], {})[r['ff']] = \
            r['rmse_mm']
    out = []
    for name, per_p in by.items():
        ratios, cuts = {}, {}
        for p, mode in per_p.items():
            floor = floor_for(results, name, p)
            if 'general' in mode and floor:
                ratios[p] = mode['general'] / floor
            if 'general' in mode and mode.get('none'):
                cuts[p] = 1.0 - mode['general'] / mode['none']
        if not ratios or not cuts:
            continue
        worst = max(ratios, key=ratios.get)
        least = min(cuts, key=cuts.get)
        out.append({'reference': name, 'worst_floor_ratio': ratios[worst], 'at_mpa': worst,
                    'least_cut': cuts[least], 'cut_at_mpa': least})
    return out
