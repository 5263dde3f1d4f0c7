"""
Write ``results.json`` and ``report.md``: our figures beside the paper's, in its units.

The report also checks the targets of the reproduction (the figures of the paper the run
must reach, listed in the report's Targets section) against the figures and says which
hold, so a reader sees at once what the run shows and what it does not.
"""

import json
import os

import numpy as np

from poppet_valve_ros.atomic_file import write_atomically
from poppet_valve_ros.experiment.any_reference import floor_at, floor_for, position_rows
from poppet_valve_ros.experiment.any_reference import reference_summary
from poppet_valve_ros.experiment.flow_tracking import DITHER_HZ
from poppet_valve_ros.experiment.flow_tracking import flow_rows
from poppet_valve_ros.experiment.flow_tracking import flow_summary
from poppet_valve_ros.valve_model.params import parameter_table


def _row(rows, table, dp, ff):
    for r in rows:
        if r['table'] == table and abs(r['dp_init_mpa'] - dp) < 1e-9 and r['ff'] == ff:
            return r['rmse_mm']
    return None


def check_targets(results):
    """
    Evaluate the reproduction targets.

    Returns
    -------
    list of (str, bool, str)
        ``(target, holds, figures)`` per target.

    """
    rows, learning = results['rows'], results['learning']
    out = []

    def add(name, ok, detail):
        out.append((name, bool(ok), detail))

    learning = {k: v for k, v in learning.items() if v}   # an interrupted run may have none
    fb = {float(k): v[0] for k, v in learning.items()}
    final = {float(k): v[-1] for k, v in learning.items()}
    bands = {0.0: (0.021, 0.032), 0.25: (0.040, 0.070), 0.3: (0.080, 0.130)}
    for p, (lo, hi) in bands.items():
        if p in fb:
            add(f'feedback only at {p:.3f} MPa within {lo}-{hi} mm', lo <= fb[p] <= hi,
                f'{fb[p]:.4f} mm')
    ps = sorted(fb)
    add('feedback-only RMSE rises with pressure over the table',
        all(fb[a] < fb[b] for a, b in zip(ps, ps[1:])),
        ', '.join(f'{p:.2f}: {fb[p]:.4f}' for p in ps))
    add('ILC floor within 0.002-0.010 mm at every table pressure',
        all(0.002 <= v <= 0.010 for v in final.values()),
        ', '.join(f'{p:.2f}: {final[p]:.4f}' for p in ps))
    cuts = {p: 1.0 - final[p] / fb[p] for p in ps}
    add('ILC cuts RMSE by >= 80 % at every table pressure', all(c >= 0.8 for c in cuts.values()),
        ', '.join(f'{p:.2f}: {100 * c:.0f} %' for p, c in cuts.items()))
    iters = {}
    for p in ps:
        curve = learning[f'{p:.3f}']
        iters[p] = next(j for j, v in enumerate(curve) if v <= 1.1 * curve[-1])
    add('each pressure within 10 % of its final RMSE in <= 8 iterations',
        all(v <= 8 for v in iters.values()),
        ', '.join(f'{p:.2f}: {v}' for p, v in iters.items()))
    r250 = _row(rows, 'II', 0.275, 'row_0.250')
    r300 = _row(rows, 'II', 0.275, 'row_0.300')
    rint = _row(rows, 'II', 0.275, 'interpolated')
    if None not in (r250, r300, rint):
        add('at 0.275 MPa the interpolated row beats both neighbours', rint < min(r250, r300),
            f'interpolated {rint:.4f}, row 0.250 {r250:.4f}, row 0.300 {r300:.4f} mm')
    c2 = _row(rows, 'III', 0.275, 'ilc_no_air')
    c3 = _row(rows, 'III', 0.275, 'interpolated')
    if None not in (c2, c3):
        add('Case 3 at least 70 % below Case 2 at 0.275 MPa', c3 <= 0.3 * c2,
            f'Case 2 {c2:.4f}, Case 3 {c3:.4f} mm ({100 * (1 - c3 / c2):.0f} % lower)')
    evals = [r for r in rows if r['table'] == 'eval' and r['ff'] == 'interpolated']
    for r in evals:
        p = r['dp_init_mpa']
        lower = max((q for q in ps if q <= p), default=None)
        upper = min((q for q in ps if q >= p), default=None)
        if lower is None or upper is None:
            continue
        floor = max(final[lower], final[upper])
        add(f'interpolated table at {p:.3f} MPa within 2x the neighbours\' floor',
            r['rmse_mm'] <= 2.0 * floor, f'{r["rmse_mm"]:.4f} mm against 2 x {floor:.4f} mm')
    for key, entry in results.get('growth', {}).items():
        curve, floor = entry['rmse_mm'], floor_at(learning, float(key))
        if curve and floor:
            add(f'grown table at {key} MPa within 1.5x the floor after <= '
                f'{trials_text(len(curve))} there', curve[-1] <= 1.5 * floor,
                f'{curve[-1]:.4f} mm against 1.5 x {floor:.4f} mm (first trial, the end row '
                f'clamped: {curve[0]:.4f} mm)')
    for ref in reference_summary(results):
        add(f'{ref["reference"]} (never learned): generalising FF within 2x the floor at '
            'every pressure', ref['worst_floor_ratio'] <= 2.0,
            f'worst {ref["worst_floor_ratio"]:.2f}x at {ref["at_mpa"]:.3f} MPa')
        add(f'{ref["reference"]} (never learned): generalising FF >= 70 % below feedback '
            'alone at every pressure', ref['least_cut'] >= 0.7,
            f'least {100 * ref["least_cut"]:.0f} % at {ref["cut_at_mpa"]:.3f} MPa')
    for ref in flow_summary(results):
        # Met when the readings and, where the run has it, the flow at every sample say so.
        full = 'least_cut_estimated' in ref
        add(f'{ref["reference"]} (mass flow): flow RMSE >= 70 % below feedback alone at '
            'every pressure',
            ref['least_cut'] >= 0.7 and (not full or ref['least_cut_estimated'] >= 0.7),
            f'least {100 * ref["least_cut"]:.0f} % at {ref["cut_at_mpa"]:.3f} MPa'
            + (f' (the estimate at every sample: least {100 * ref["least_cut_estimated"]:.0f} '
               f'% at {ref["cut_estimated_at_mpa"]:.3f} MPa)' if full else ''))
        add(f'{ref["reference"]} (mass flow): overshoot within 5 % of the step at every '
            'pressure', ref['worst_overshoot'] <= 0.05
            and (not full or ref['worst_overshoot_estimated'] <= 0.05),
            f'worst {100 * ref["worst_overshoot"]:.1f} % at {ref["overshoot_at_mpa"]:.3f} MPa'
            + (f' (the estimate at every sample: worst '
               f'{100 * ref["worst_overshoot_estimated"]:.1f} % at '
               f'{ref["overshoot_estimated_at_mpa"]:.3f} MPa)' if full else ''))
        if 'worst_overshoot_period' in ref:
            # The same flow without the dither's ripple: judged apart, the line above stays.
            add(f'{ref["reference"]} (mass flow): overshoot of the flow averaged over one '
                'dither period within 5 % of the step at every pressure',
                ref['worst_overshoot_period'] <= 0.05,
                f'worst {100 * ref["worst_overshoot_period"]:.1f} % at '
                f'{ref["overshoot_period_at_mpa"]:.3f} MPa (the estimate at every sample, '
                f'averaged over 1/{DITHER_HZ:.0f} s)')
        if 'worst_estimate' in ref:
            add(f'{ref["reference"]} (mass flow): estimate within 5 % of the sensor at every '
                'pressure', ref['worst_estimate'] <= 0.05,
                f'worst {100 * ref["worst_estimate"]:.1f} % at {ref["estimate_at_mpa"]:.3f} '
                'MPa')
    return out


def write_json(path, data):
    """Write ``data`` as JSON atomically (see :func:`poppet_valve_ros.atomic_file`)."""
    write_atomically(path, json.dumps(data, indent=1))


def _fmt(x, digits=4):
    return '-' if x is None else f'{x:.{digits}f}'


def render_markdown(results, command, elapsed_s=None, figures=()):
    """Return the text of ``report.md``."""
    rows, learning = results['rows'], results['learning']
    lines = ['# Reproduction of the paper\'s Tables II and III', '',
             f'Made by `{command}`' + (f' in {elapsed_s:.1f} s.' if elapsed_s else '.'), '',
             f'Control rate {results["sample_rate_hz"]:.0f} Hz, seed {results["seed"]}, '
             f'{results["iterations"]} ILC updates per table pressure, each evaluated RMSE the '
             f'mean of {trials_text(results["eval_trials"])}. RMSE of the measured poppet '
             'position over the 0.2 s trial, in mm (the paper\'s unit; SI inside).', '']
    for table, title in (('II', 'Table II: FF control with pressure dependency'),
                         ('III', 'Table III: three FF controllers'),
                         ('eval', 'Extra pressures')):
        sel = [r for r in rows if r['table'] == table]
        if not sel:
            continue
        lines += [f'## {title}', '',
                  '| dP_init [MPa] | FF | case | RMSE here [mm] | paper [mm] |',
                  '|---|---|---|---|---|']
        for r in sel:
            lines.append(f'| {r["dp_init_mpa"]:.3f} | {r["ff"]} | '
                         f'{r["case"] if r["case"] is not None else ""} | '
                         f'{_fmt(r["rmse_mm"])} | {_fmt(r["paper_rmse_mm"])} |')
        lines.append('')
    lines += _growth_lines(results)
    lines += _reference_lines(results)
    lines += _flow_lines(results)
    lines += ['## Learning curves', '',
              '| dP_init [MPa] | RMSE per trial [mm] (first: feedback only) |', '|---|---|']
    for key, curve in learning.items():
        lines.append(f'| {key} | ' + ' '.join(f'{v:.4f}' for v in curve) + ' |')
    lines += ['', '## Targets', '', '| target | holds | figures |', '|---|---|---|']
    for name, ok, detail in check_targets(results):
        lines.append(f'| {name} | {"yes" if ok else "NO"} | {detail} |')
    lines += ['', '## Simulated valve parameters', '',
              '| parameter | value | unit | source | note |', '|---|---|---|---|---|']
    for name, value, unit, source, note in parameter_table():
        lines.append(f'| {name} | {value:.6g} | {unit} | {source} | {note} |')
    if figures:
        lines += ['', '## Figures', '']
        lines += [f'![{os.path.basename(f)}]({os.path.basename(f)})' for f in figures]
    return '\n'.join(lines) + '\n'


def _growth_lines(results):
    """Return the report's section on the table grown beyond its ends (none: no lines)."""
    growth = results.get('growth')
    if not growth:
        return []
    lines = ['## Beyond the table', '',
             'Trials at a pressure no row covers, the table growing: the first trials run '
             'with the end row (clamped), then a row is added there, seeded by '
             'extrapolation of the two end rows, and learned.', '',
             '| dP_init [MPa] | RMSE per trial [mm] | row added after trial |', '|---|---|---|']
    for key, entry in growth.items():
        at = entry['grown_at_trial']
        lines.append(f'| {key} | ' + ' '.join(f'{v:.4f}' for v in entry['rmse_mm'])
                     + f' | {"-" if at is None else at + 1} |')
    return lines + ['']


def _reference_lines(results):
    """Return the report's section on references the table never learned (or no lines)."""
    rows = position_rows(results)
    if not rows:
        return []
    by = {}
    for r in rows:
        by.setdefault((r['reference'], r['dp_init_mpa']), {})[r['ff']] = r['rmse_mm']
    lines = ['## References the table never learned', '',
             'Each run with no learning trial on it: feedback alone and the generalising '
             'feedforward (basis functions of the reference, weights fitted per table '
             'pressure to the table\'s own trials' + _training_text(results.get('training'))
             + ', interpolated by eq. (6); '
             '`doc/general_feedforward.md`). Floor: the RMSE a table learned on that '
             'reference alone reached (`--reference-floors`; `specific`), else the one the '
             'table reached on the paper\'s reference, at that pressure (between two table '
             'pressures, the larger of the two).', '',
             '| reference | dP_init [MPa] | feedback only [mm] | general FF [mm] | '
             'below FB | floor [mm] | x floor |', '|---|---|---|---|---|---|---|']
    for (name, p), mode in by.items():
        none, general = mode.get('none'), mode.get('general')
        if general is None and none is None:
            continue                    # a specific row only (at its table pressure)
        floor = floor_for(results, name, p)
        cut = (f'{100 * (1 - general / none):.0f} %' if none and general is not None
               else '-')
        ratio = f'{general / floor:.2f}' if floor and general is not None else '-'
        lines.append(f'| {name} | {p:.3f} | {_fmt(none)} | {_fmt(general)} | {cut} | '
                     f'{_fmt(floor)} | {ratio} |')
    return lines + ['']


def _training_text(training):
    """Say which training trials the generalising feedforward took (none: no text)."""
    if not training or not training.get('trials'):
        return ' alone'
    return (f' and to {trials_text(training["trials"])} of {len(training["references"])} training '
            f'references ({", ".join(training["references"])}; '
            f'{training["iterations"]} round(s) at every table pressure) beside the paper\'s '
            '7 x 8 learning trials')


def _flow_lines(results):
    """Return the report's section on mass-flow profiles (no rows: no lines)."""
    by = flow_rows(results)
    if not by:
        return []
    flow = results.get('flow', {})
    lines = ['## Mass-flow profiles', '',
             'Each profile [kg/s] becomes a position reference through the inverse of the '
             'flow characteristic identified on the rig '
             f'({flow.get("trials", "-")} staircase trials, {flow.get("plateaus", "-")} '
             f'plateaus, fit RMS {100 * flow.get("fit_rms_rel", float("nan")):.2f} %), at '
             'the upstream pressure the last trial of the same mode measured (one '
             'anticipation trial per mode, profile and pressure), tracked with feedback '
             'alone and with the generalising feedforward' + _learning_text(flow) + ', '
             + _compensation_text(by, flow)
             + ' (`doc/mass_flow.md`). Flow RMSE and overshoot against the '
             "profile's amplitude, the sensor's readings against the profile as the sensor "
             'reads it (through its identified lag: what it would read of a flow that '
             "followed the profile exactly); estimate: RMS of the characteristic's estimate"
             + _lag_text(flow) + " minus the sensor against the profile's end; every "
             "sample: the flow RMSE (FB only / general FF) and overshoot of the "
             "characteristic's estimate at each sample instead of the sensor's readings, "
             'and its overshoot averaged over one period of the dither (without its '
             'ripple).',
             '', '| profile | dP_init [MPa] | flow RMSE, FB only | flow RMSE, general FF | '
             'below FB | overshoot, FB only | overshoot, general FF | estimate | '
             'every sample: RMSE, below FB, overshoot, over a dither period | position RMSE, '
             'general [mm] |',
             '|---|---|---|---|---|---|---|---|---|---|']
    for (name, p), mode in by.items():
        none, general = mode.get('none'), mode.get('general')
        if none is None or general is None:
            continue
        cut = 1.0 - general['rmse_rel'] / none['rmse_rel'] if none['rmse_rel'] else None
        lines.append(f'| {name} | {p:.3f} | {none["rmse_rel"]:.3f} | '
                     f'{general["rmse_rel"]:.3f} | '
                     f'{"-" if cut is None else f"{100 * cut:.0f} %"} | '
                     f'{100 * none["overshoot_rel"]:.1f} % | '
                     f'{100 * general["overshoot_rel"]:.1f} % | '
                     f'{100 * general["estimate_rel"]:.1f} % | {_every_sample(none, general)} | '
                     f'{_fmt(general["rmse_mm"])} |')
    if 'extra_trials' in flow:
        learned = flow.get('learning_trials', 0)
        rows = (flow.get('rows') or {}).get('trials', 0)
        lines += ['', f'Trials the mass flow took beyond the evaluation: '
                  f'{flow["extra_trials"]} ({flow["trials"]} identification, {learned} '
                  + (f'learning, {rows} for the profiles\' own rows, ' if rows else 'learning, ')
                  + f'{flow["extra_trials"] - flow["trials"] - learned - rows} '
                  "anticipation), beside the paper's 7 x 8 learning trials."]
    return lines + ['']


def _every_sample(none, general):
    """Return the estimate at every sample: ``'FB / FF, cut, FF overshoot'`` (``-`` without)."""
    if 'rmse_rel_estimated' not in general or not none.get('rmse_rel_estimated'):
        return '-'
    cut = 1.0 - general['rmse_rel_estimated'] / none['rmse_rel_estimated']
    period = general.get('overshoot_rel_period')
    return (f'{none["rmse_rel_estimated"]:.3f} / {general["rmse_rel_estimated"]:.3f}, '
            f'{100 * cut:.0f} %, {100 * general["overshoot_rel_estimated"]:.1f} %'
            + ('' if period is None else f', {100 * period:.1f} %'))


def _lag_text(flow):
    """Say through which identified sensor lag the estimate is compared (none: nothing)."""
    lag = flow.get('sensor_time_constant_s')
    return f' (through the sensor\'s identified lag, {1e3 * lag:.1f} ms)' if lag else ''


def trials_text(n, qualifier=''):
    """Return ``'1 trial'`` or ``'N trials'`` (``'N more trials'`` with ``qualifier`` more)."""
    return f'{n} {qualifier + " " if qualifier else ""}trial{"" if n == 1 else "s"}'


def learning_phrase(flow):
    """
    Say how the generalising feedforward learned on the profiles, or return None.

    From a run's ``"flow"`` summary, e.g. ``'refined on each profile by 3 trials at every
    table pressure above 0'``; None when it was not refined on them.
    """
    learning = flow.get('learning')
    if not learning:
        return None
    return (f'refined on each profile by {trials_text(learning["trials_per_profile"])} at '
            'every table pressure above 0')


def _learning_text(flow):
    """Say how many trials of each profile refined the generalising feedforward."""
    phrase = learning_phrase(flow)
    if phrase is None:
        return ' (not refined on the profiles)' + _rows_text(flow)
    return f' {phrase} (basis-function ILC online)' + _rows_text(flow)


def rows_phrase(flow):
    """
    Say how many trials of each profile learned its own rows, or return None.

    From a run's ``"flow"`` summary, e.g. ``"each profile's own rows, learned by 6 more
    trials at every table pressure above 0"``; None when the profiles had none.
    """
    rows = flow.get('rows')
    if not rows:
        return None
    return (f"each profile's own rows, learned by "
            f"{trials_text(rows['trials_per_profile'], 'more')} at every table pressure above 0")


def _rows_text(flow):
    """Say how many trials of each profile learned its own rows (nothing without)."""
    phrase = rows_phrase(flow)
    if phrase is None:
        return ''
    return f', plus {phrase} (ILC, eq. (5), on what the feedforward left)'


def _compensation_text(by, flow):
    """Say with which stiffness compensation the profiles ran (and why none)."""
    gains = {mode.get('stiffness_compensation', 0.0) for per in by.values()
             for mode in per.values()}
    if gains == {0.0}:
        why = flow.get('air_force_error')
        return 'on eq. (8) alone' + (f' (no air force: {why})' if why else '')
    fed = {mode.get('pressure_feedforward', 0.0) for per in by.values()
           for mode in per.values()} - {0.0}
    return ('with stiffness compensation s = ' + ', '.join(f'{g:g}' for g in sorted(gains))
            + ' on the identified air force'
            + (', the feedforward with the pressure feedforward of gain '
               + ', '.join(f'{g:g}' for g in sorted(fed)) if fed else ''))


def learning_table_dict(table):
    """Plain mapping of a learned table for ``results.json`` consumers."""
    return {'pressures_mpa': (np.asarray(table.pressures_pa) / 1e6).tolist(),
            'sample_rate_hz': table.sample_rate_hz, 'n_samples': int(table.n_samples)}
