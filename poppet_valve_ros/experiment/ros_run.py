"""
Run the paper's plan through a stack and compare it with the offline run, row by row.

:func:`run_through_stack` mirrors :func:`~poppet_valve_ros.experiment.offline.run_offline`
with the bench and learning of :mod:`poppet_valve_ros.experiment.stack`; it fills a
caller-owned ``state`` as trials finish, so an interrupted run (Ctrl-C) still reports what
finished. :func:`render_comparison` is the report section of the ROS run beside the
offline run at the same rate and seed, and the paper.
"""

import math
import time

import numpy as np

from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.experiment.offline import conditions_of
from poppet_valve_ros.experiment.offline import evaluate
from poppet_valve_ros.experiment.offline import grow_table
from poppet_valve_ros.experiment.offline import learn_table
from poppet_valve_ros.experiment.offline import results_dict

#: Largest relative difference of a ROS row from its offline row before it is flagged.
ROW_TOLERANCE = 0.15


def new_state():
    """Return an empty run state (filled by :func:`run_through_stack`)."""
    return {'curves': {}, 'records': {}, 'rows': [], 'examples': {}, 'table': None,
            'growth': {}, 'training': None, 'flow': None, 'flow_examples': {}, 'phases': {},
            'transport': None, 'completed': False}


def check_runs_through_ros(config):
    """
    Refuse the settings of a run that only the offline run has.

    ``config`` is an :class:`~poppet_valve_ros.experiment.offline.ExperimentConfig`.

    Raises
    ------
    ValveConfigError
        ``learned_pressure`` (the controller's generalising feedforward has no pressure
        columns).

    """
    if config.learned_pressure:
        raise ValveConfigError("learned_pressure is offline only: the controller's "
                               'generalising feedforward has no pressure columns')


def run_through_stack(config, make_stack, state, progress=None, before_close=None):
    """
    Learn and evaluate the plan through a stack; fill ``state`` on the way.

    Parameters
    ----------
    config : ExperimentConfig
        Run settings (``sample_rate_hz`` is the lockstep rate of the whole stack).
    make_stack : callable
        ``make_stack() -> EmbeddedStack or ProcessStack`` (not yet open).
    state : dict
        From :func:`new_state`; ``phases`` gets the wall time of each phase [s].
    progress : callable, optional
        ``progress(phase, j, rmse_mm, outcome)`` after each trial or row.
    before_close : callable, optional
        ``before_close(n_trials)`` with the number of trial records the run received,
        once the plan completed, before the stack closes (the recorder waits for them
        there: a record still being repaired needs its publisher).

    """
    from poppet_valve_ros.experiment.stack import RosLearning
    from poppet_valve_ros.experiment.stack import RosProfileRows
    check_runs_through_ros(config)
    phases = state['phases']
    t = time.perf_counter()
    stack = make_stack()
    state['transport'] = stack.transport
    try:
        stack.open()
        phases['startup_s'] = time.perf_counter() - t
        t = time.perf_counter()
        bench = stack.bench
        learning = RosLearning(bench)
        learn_table(bench, config, progress, learning, state['curves'], state['records'])
        learning.enable(False)
        state['table'] = bench.learned_table()
        phases['learning_s'] = time.perf_counter() - t
        t = time.perf_counter()
        evaluate(bench, state['table'], conditions_of(config), config, progress, state['rows'],
                 state['examples'])
        phases['evaluation_s'] = time.perf_counter() - t
        if config.grow_pressures_mpa:
            t = time.perf_counter()
            grow_table(bench, learning, config, progress, state['growth'])
            learning.enable(False)      # no reference trial reaches the ilc node
            phases['growth_s'] = time.perf_counter() - t
        if config.references:
            t = time.perf_counter()
            from poppet_valve_ros.experiment.any_reference import train_general
            from poppet_valve_ros.experiment.stack import RosGeneralTraining
            trainer = RosGeneralTraining(learning)
            state['training'] = train_general(bench, trainer, config, progress)
            phases['training_s'] = time.perf_counter() - t
            t = time.perf_counter()
            from poppet_valve_ros.experiment.any_reference import evaluate_references
            evaluate_references(bench, config.references, config, progress, state['rows'])
            phases['references_s'] = time.perf_counter() - t
            from poppet_valve_ros.experiment.any_reference import flow_specs
            profiles = flow_specs(config.references)
            if profiles:
                t = time.perf_counter()
                from poppet_valve_ros.experiment.flow_tracking import run_flow
                _, state['flow'] = run_flow(bench, profiles, config, progress, state['rows'],
                                            state['flow_examples'], trainer,
                                            RosProfileRows(learning))
                phases['mass_flow_s'] = time.perf_counter() - t
        state['completed'] = True
        if before_close is not None:
            before_close(len(bench.records))
    finally:
        t = time.perf_counter()
        stack.close()
        phases['shutdown_s'] = time.perf_counter() - t


def as_run(config, state):
    """Return the ``run`` mapping of the figures (and ``results``) from a state."""
    results = results_dict(config, state['rows'], state['curves'])
    if state['growth']:
        results['growth'] = state['growth']
    if state.get('training'):
        results['training'] = state['training']
    if state.get('flow'):
        results['flow'] = state['flow']
    return {'results': results,
            'table': state['table'], 'examples': state['examples'],
            'learning_records': state['records'],
            'flow_examples': state.get('flow_examples') or {}}


def n_progress_steps(config):
    """
    Return the number of progress callbacks of a full run (trials learned + rows).

    :func:`~poppet_valve_ros.experiment.offline.learn_table` reports every trial,
    :func:`~poppet_valve_ros.experiment.offline.evaluate` every row once (the mean of its
    ``eval_trials`` trials), so the rows count once whatever ``eval_trials``.
    """
    from poppet_valve_ros.experiment.any_reference import evaluation_pressures, flow_specs
    from poppet_valve_ros.experiment.any_reference import position_specs
    from poppet_valve_ros.experiment.any_reference import TRAINING_REFERENCES
    from poppet_valve_ros.experiment.flow_tracking import flow_pressures, flow_table_pressures
    profiles = flow_specs(config.references)
    references = (2 * len(position_specs(config.references)) * len(evaluation_pressures(config))
                  + 2 * len(profiles) * len(flow_pressures(config))
                  + (1 if profiles else 0)
                  + len(profiles) * len(flow_table_pressures(config))
                  * (config.flow_learning_trials + config.flow_row_trials))
    if config.references:
        references += (len(config.table_pressures_mpa) * config.training_iterations
                       * len(TRAINING_REFERENCES))
    return (len(config.table_pressures_mpa) * (config.iterations + 1)
            + len(conditions_of(config)) + references
            + len(config.grow_pressures_mpa) * config.grow_trials)


def _key(row):
    return (row['table'], row.get('reference'), round(row['dp_init_mpa'], 6), row['ff'])


#: What a mass-flow row is compared by, where it has it: the readings' and every sample's.
_FLOW_METRICS = ('rmse_rel', 'rmse_rel_estimated')


def compare_rows(ros, offline, tolerance=ROW_TOLERANCE, others=()):
    """
    Pair the rows of two results by (table, reference, pressure, ff).

    A mass-flow row is compared by its relative flow RMSE (``rmse_rel``, from the sensor's
    readings) and, where it has it, by that of the characteristic's estimate at every
    sample (``rmse_rel_estimated``, a pair of its own); every other row by its position
    RMSE.

    ``others`` are offline results of the same plan at other seeds. Two offline runs differ
    by their noise (sensors, drifts) and so by what they learned from it, and a row's figure
    can differ between seeds by more than the tolerance: the range of the offline runs over
    all their seeds says how far the same method, run again, lands from itself.

    Returns
    -------
    list of dict
        ``table, dp_init_mpa, ff, case, ros_mm, offline_mm, paper_mm, diff`` (relative
        difference ROS - offline over offline, ``None`` without an offline row),
        ``metric`` (``'rmse_mm'``, ``'rmse_rel'`` or ``'rmse_rel_estimated'``: what
        ``ros_mm`` and ``offline_mm`` hold), ``flagged`` (``|diff| > tolerance``),
        ``offline_range`` (``[least, largest]`` of the row over the offline run and
        ``others``; ``None`` without ``others`` or where one of them lacks the row) and
        ``within_range`` (the ROS figure within that range widened by the tolerance on
        either side; ``None`` without a range), ``noise`` (the standard error of the
        difference of the two means, relative to the offline figure, from the rows' trials
        ``<metric>_trials``; ``None`` where either row lacks two) and ``beyond_noise``
        (``|diff|`` above twice ``noise``: a difference the trials' spread does not explain;
        ``None`` without ``noise``).

    """
    off = {_key(r): r for r in (offline or {}).get('rows', [])}
    other_rows = [{_key(r): r for r in other.get('rows', [])} for other in others]
    out = []
    for r in ros['rows']:
        o = off.get(_key(r))
        metrics = [m for m in _FLOW_METRICS if m in r] if 'rmse_rel' in r else ['rmse_mm']
        for metric in metrics:
            value = None if o is None else o.get(metric)
            diff = None if not value else (r[metric] - value) / value
            span = _offline_range(value, [rows.get(_key(r), {}).get(metric)
                                          for rows in other_rows])
            noise = None if not value else _difference_noise(r, o, metric, value)
            out.append({'table': r['table'], 'dp_init_mpa': r['dp_init_mpa'], 'ff': r['ff'],
                        'case': r.get('case'), 'reference': r.get('reference'),
                        'metric': metric, 'ros_mm': r[metric], 'offline_mm': value,
                        'paper_mm': r.get('paper_rmse_mm'), 'diff': diff,
                        'flagged': diff is not None and abs(diff) > tolerance,
                        'offline_range': span,
                        'within_range': None if span is None else bool(
                            span[0] * (1.0 - tolerance) <= r[metric]
                            <= span[1] * (1.0 + tolerance)),
                        'noise': noise,
                        'beyond_noise': None if noise is None or diff is None
                        else bool(abs(diff) > 2.0 * noise)})
    return out


def _difference_noise(ros_row, offline_row, metric, value):
    """Return the standard error of the ROS mean minus the offline mean, over ``value``."""
    variance = 0.0
    for row in (ros_row, offline_row):
        trials = [t for t in row.get(metric + '_trials') or () if t is not None]
        if len(trials) < 2:
            return None
        variance += float(np.var(trials, ddof=1)) / len(trials)
    return math.sqrt(variance) / value


def _offline_range(value, others):
    """Return ``[least, largest]`` of a row's offline figures over the seeds, or None."""
    values = [value] + list(others)
    if len(values) < 2 or any(v is None for v in values):
        return None
    return [min(values), max(values)]


def _by_metric(pairs, good=lambda p: not p['flagged']):
    """Say, for runs with mass-flow rows, how many of each metric are ``good``."""
    names = {'rmse_mm': 'position', 'rmse_rel': 'flow from the sensor',
             'rmse_rel_estimated': 'flow at every sample'}
    counts = {}
    for p in pairs:
        ok, n = counts.get(p['metric'], (0, 0))
        counts[p['metric']] = (ok + bool(good(p)), n + 1)
    if set(counts) <= {'rmse_mm'}:
        return ''
    return ' (' + ', '.join(f'{names[m]} {ok} of {n}' for m, (ok, n) in counts.items()) + ')'


def _range_text(pairs, flagged, seeds):
    """Say how the ROS rows fall within the offline runs' range over the seeds."""
    ranged = [p for p in pairs if p['within_range'] is not None]
    inside = [p for p in ranged if p['within_range']]
    beyond = [p for p in flagged if p['within_range'] is False]
    text = (f'Over the offline runs at seeds {seeds}: {len(inside)} of {len(ranged)} rows '
            f'through ROS within their range widened by {100 * ROW_TOLERANCE:.0f} % either '
            'side (the same method run again with other noise)'
            + _by_metric(ranged, lambda p: p['within_range'])
            + f'; of the {len(flagged)} rows flagged above, {len(beyond)} beyond it')
    if beyond:
        text += ': ' + ', '.join(f'{_table_name(p)} {p["dp_init_mpa"]:.3f} {p["ff"]}'
                                 for p in beyond)
    return text + '.'


def _table_name(pair):
    """Return the table of a row, with the reference of a references row (and its metric)."""
    flow = {'rmse_rel': ' (flow RMSE / amplitude)',
            'rmse_rel_estimated': ' (flow RMSE / amplitude, every sample)'}.get(
                pair.get('metric'), '')
    return pair['table'] + (f' {pair["reference"]}' if pair.get('reference') else '') + flow


def _fmt(x, digits=4):
    return '-' if x is None else f'{x:.{digits}f}'


def render_comparison(ros, offline, phases=None, transport=None, others=()):
    """
    Return the markdown section: ROS beside the offline run and the paper.

    ``others``: offline results of the same plan at other seeds (each with its ``seed``),
    whose range over the seeds a column and a count give (:func:`compare_rows`).
    """
    lines = ['## Through ROS beside the offline run and the paper', '']
    if transport:
        lines += [f'Transport: {transport}. Lockstep control rate '
                  f'{ros["sample_rate_hz"]:.0f} Hz (the paper: 16 kHz; the method and the '
                  'targets hold at this rate, see doc/results.md), seed ' + str(ros['seed']) + '. '
                  'The offline run uses the same rate, seed, iterations and trials.', '']
    if phases:
        lines += ['Benchmark (wall time): ' + ', '.join(
            f'{k[:-2]} {v:.1f} s' for k, v in phases.items()) + '.', '']
    pairs = compare_rows(ros, offline, others=others)
    flagged = [p for p in pairs if p['flagged']]
    seeds = ', '.join(str(s) for s in [ros['seed']] + [o.get('seed') for o in others])
    spread = (f' offline, seeds {seeds} [mm] |', '---|') if others else ('', '')
    lines += ['| Table | dP_init [MPa] | FF | case | ROS [mm] | offline [mm] | ROS vs offline '
              f'|{spread[0]} paper [mm] |', f'|---|---|---|---|---|---|---|{spread[1]}---|']
    for p in pairs:
        diff = '-' if p['diff'] is None else f'{100 * p["diff"]:+.0f} %'
        if p['flagged']:
            diff = f'**{diff} (> {100 * ROW_TOLERANCE:.0f} %)**'
        span = ''
        if others:
            span = ' - |' if p['offline_range'] is None else (
                f' {_fmt(p["offline_range"][0])} to {_fmt(p["offline_range"][1])} |')
        lines.append(f'| {_table_name(p)} | {p["dp_init_mpa"]:.3f} | {p["ff"]} | '
                     f'{p["case"] if p["case"] is not None else ""} | {_fmt(p["ros_mm"])} | '
                     f'{_fmt(p["offline_mm"])} | {diff} |{span} {_fmt(p["paper_mm"])} |')
    lines += ['', f'{len(pairs) - len(flagged)} of {len(pairs)} rows within '
              f'{100 * ROW_TOLERANCE:.0f} % of the offline run' + _by_metric(pairs)
              + (': flagged ' + ', '.join(f'{_table_name(p)} {p["dp_init_mpa"]:.3f} {p["ff"]}'
                                          for p in flagged) if flagged else '') + '.', '']
    judged = [p for p in flagged if p['beyond_noise'] is not None]
    if judged:
        beyond = [p for p in judged if p['beyond_noise']]
        lines += [f'Of the {len(judged)} flagged rows with their trials, {len(beyond)} differ '
                  'by more than twice the standard error of the difference of the two means '
                  '(the spread of their trials; the others lie within what that many trials '
                  'tell apart)' + (': ' + ', '.join(
                      f'{_table_name(p)} {p["dp_init_mpa"]:.3f} {p["ff"]}' for p in beyond)
                      if beyond else '') + '.', '']
    if others:
        lines += [_range_text(pairs, flagged, seeds), '']
        itself = [compare_rows(other, offline) for other in others]
        lines += [f'The offline runs at seeds {", ".join(str(o.get("seed")) for o in others)} '
                  f'against the one at seed {ros["seed"]}: '
                  + ' and '.join(f'{sum(not p["flagged"] for p in c)} of {len(c)}'
                                 for c in itself)
                  + f' rows within {100 * ROW_TOLERANCE:.0f} % (the run through ROS: '
                  f'{len(pairs) - len(flagged)} of {len(pairs)}).', '']
    if ros.get('growth'):
        lines += ['Beyond the table, the table growing (RMSE per trial [mm]), ROS / offline:', '']
        for key, entry in ros['growth'].items():
            other = ((offline or {}).get('growth') or {}).get(key, {})
            at = entry['grown_at_trial']
            lines.append(f'- {key} MPa (row added after trial '
                         f'{"-" if at is None else at + 1}): '
                         + ' '.join(f'{v:.4f}' for v in entry['rmse_mm']) + ' / '
                         + ' '.join(f'{v:.4f}' for v in other.get('rmse_mm', [])))
        lines.append('')
    if offline and offline.get('learning'):
        lines += ['Learning curves (RMSE per trial [mm], first feedback only), ROS / offline:',
                  '']
        for key, curve in ros['learning'].items():
            other = offline['learning'].get(key, [])
            lines.append(f'- {key} MPa: ' + ' '.join(f'{v:.4f}' for v in curve) + ' / '
                         + ' '.join(f'{v:.4f}' for v in other))
        lines.append('')
    return '\n'.join(lines) + '\n'
