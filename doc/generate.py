"""
Regenerate the tables of ``doc/*.md`` from their sources; ``--check`` lists stale ones.

Run: ``.venv/bin/python doc/generate.py`` rewrites every region between
``<!-- BEGIN GENERATED: NAME -->`` and ``<!-- END GENERATED: NAME -->``;
``.venv/bin/python doc/generate.py --check`` rewrites nothing and exits 1 listing each
table that is stale, each marker that is missing, unknown or unclosed, and each table
whose source cannot be read (``test/test_docs.py`` runs it).

Sources (one generator per name in :data:`GENERATORS`):

- the protocol DBC, through the package's own loader
  (``poppet_valve_ros.can_codec.dbc.load_definition(default_dbc_path())``), and the bus
  budget calculator (``poppet_valve_ros.can_codec.bus_budget``) over it;
- the parameter spec of each node (``<node module>.PARAMETERS.markdown_table()``);
- the committed output of measured runs in ``doc/data/``: ``demo.json`` is the
  ``results.json`` that ``make demo`` writes to ``results/ros/``, ``offline.json`` the
  ``results.json`` of ``experiment --offline``, ``tick_budget_before.json`` and
  ``tick_budget_after.json`` what ``benchmarks/bench_tick_budget.py --no-spy --json PATH``
  writes, ``reliability.json`` what ``pytest --reliability-json PATH`` writes (``make
  reliability`` writes it and runs this script), ``bus_budget.json`` what
  ``benchmarks/bench_bus_budget.py --json PATH`` writes. Copy a new run's file over the old one,
  then run this script.
"""

import argparse
import functools
import importlib
import json
import os
import re
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
DATA = os.path.join(HERE, 'data')

MARKER = re.compile(r'<!-- (BEGIN|END) GENERATED: ([a-z][a-z0-9_.-]*) -->')


class GenerationError(Exception):
    """A table whose source is missing or unusable (the message says why)."""


def _load(name):
    path = os.path.join(DATA, name)
    try:
        with open(path, encoding='utf-8') as stream:
            return json.load(stream)
    except (OSError, ValueError) as exc:
        raise GenerationError(f'cannot read doc/data/{name}: {exc}') from exc


def _trials(n):
    """Return ``'1 trial'`` or ``'N trials'``, as the experiment's report words it."""
    from poppet_valve_ros.experiment.report import trials_text
    return trials_text(n)


def _num(x):
    return f'{x:g}'


def _row(cells):
    return '| ' + ' | '.join(str(c).replace('|', '\\|') for c in cells) + ' |'


def _every(period_s):
    """Say how often a reading came: every N ms, or every sample (a valve-loop log)."""
    return f'every {1e3 * period_s:.0f} ms' if period_s >= 1e-3 else 'every sample'


def _table(header, rows):
    lines = [_row(header), '|' + '---|' * len(header)]
    lines += [_row(r) for r in rows]
    return '\n'.join(lines) + '\n'


# -- the CAN protocol ------------------------------------------------------------------------

def _signal_text(signal):
    unit = f' [{signal.unit}]' if signal.unit and signal.unit != '1' else ''
    if signal.length == 1 and signal.choices is None and signal.minimum == 0 \
            and signal.maximum == 1:
        return f'{signal.name} (bit)'
    text = f'{signal.name}{unit}'
    if signal.is_multiplexer:
        text += ' (multiplexer)'
    if signal.multiplexer_ids:
        text += ' (mux ' + ', '.join(str(i) for i in signal.multiplexer_ids) + ')'
    if signal.choices is not None and len(signal.choices) <= 6:
        return text + ' ' + ' / '.join(f'{int(k)} {v}' for k, v in signal.choices.items())
    text += f' {_num(signal.conversion.scale)}'
    if signal.conversion.offset:
        text += f', offset {_num(signal.conversion.offset)}'
    text += f', {_num(signal.minimum)}..{_num(signal.maximum)}'
    if signal.choices is not None:
        text += f' ({len(signal.choices)} named values)'
    return text


def dbc_frames():
    """Return the table of the DBC's frames (E2E fields left out: every frame has them)."""
    from poppet_valve_ros.can_codec.dbc import default_dbc_path
    from poppet_valve_ros.can_codec.dbc import load_definition
    definition = load_definition(str(default_dbc_path()))
    rows = []
    for message in sorted(definition.database.messages, key=lambda m: m.frame_id):
        spec = definition.specs[message.name]
        signals = [s for s in message.signals if not s.name.startswith('e2e_')]
        cycle = message.cycle_time
        rows.append([message.name, f'0x{message.frame_id:03X}', message.length,
                     ', '.join(message.senders) + ' -> ' + ', '.join(
                         sorted({r for s in message.signals for r in s.receivers})),
                     f'{cycle} ms' if cycle else '-', f'0x{spec.data_id_base:04X}',
                     '; '.join(_signal_text(s) for s in signals)])
    return _table(['Frame', 'Base id', 'DLC', 'Sender -> receiver', 'Cycle time',
                   'E2E data id base', 'Signals: name [unit] scale, range'], rows)


# -- node parameters -------------------------------------------------------------------------

def node_parameters(node):
    """Return a generator of the parameter table of ``poppet_valve_ros.nodes.<node>``."""
    def generate():
        module = importlib.import_module(f'poppet_valve_ros.nodes.{node}')
        spec = getattr(module, 'PARAMETERS', None)
        if not hasattr(spec, 'markdown_table'):
            raise GenerationError(f'poppet_valve_ros.nodes.{node}.PARAMETERS has no '
                                  'markdown_table() (the node has no parameter spec yet)')
        return spec.markdown_table()
    return generate


# -- results of measured runs ----------------------------------------------------------------

def _mm(x):
    return '-' if x is None else f'{x:.4f}'


def _case(row):
    return '' if row.get('case') is None else row['case']


def demo_rows(name='demo.json'):
    """Return the table of ``make demo`` (or another run): ROS beside offline and the paper."""
    results = _load(name)
    rows = []
    for p in results['comparison']:
        diff = '-' if p['diff'] is None else f'{100 * p["diff"]:+.0f} %'
        rows.append([p['table'], f'{p["dp_init_mpa"]:.3f}', p['ff'], _case(p),
                     _mm(p['ros_mm']), _mm(p['offline_mm']),
                     f'**{diff}**' if p['flagged'] else diff, _mm(p['paper_mm'])])
    within = sum(not p['flagged'] for p in results['comparison'])
    diffs = [abs(p['diff']) for p in results['comparison'] if p['diff'] is not None]
    largest = f', largest difference {100 * max(diffs):.0f} %' if diffs else ''
    close = sum(d <= 0.05 for d in diffs)
    return (_table(['Table', 'dP_init [MPa]', 'FF', 'case', 'ROS [mm]', 'offline [mm]',
                    'ROS vs offline', 'paper [mm]'], rows)
            + f'\n{within} of {len(results["comparison"])} rows within 15 % of the offline '
            f'run ({close} within 5 %){largest}.\n')


def demo_phases(name='demo.json'):
    """Return the table of the wall time of each phase of ``make demo`` (or a run) [s]."""
    results = _load(name)
    phases = results['phases_s']
    return _table(['Phase', 'Wall time [s]'],
                  [[k[:-2], f'{v:.1f}'] for k, v in phases.items()]) + (
        f'\n{results["transport"]}; lockstep at {results["rate"]:.0f} Hz, seed '
        f'{results["seed"]}, {results["iterations"]} ILC updates per table pressure, each '
        f'row the mean of {_trials(results["eval_trials"])}; completed: '
        f'{"yes" if results["completed"] else "no"}.\n')


def _learning(curves, other=None):
    rows = []
    for key, curve in curves.items():
        row = [key, ' '.join(f'{v:.4f}' for v in curve)]
        if other is not None:
            row.append(' '.join(f'{v:.4f}' for v in other.get(key, [])))
        rows.append(row)
    return rows


def demo_learning(name='demo.json'):
    """Return the learning curves of ``make demo`` (or a run; ROS and offline) [mm]."""
    results = _load(name)
    offline = (results.get('offline') or {}).get('learning', {})
    return _table(['Table pressure [MPa]', 'ROS: RMSE per trial [mm]',
                   'offline: RMSE per trial [mm]'],
                  _learning(results['learning'], offline))


def offline_rows():
    """Return the table of the offline reproduction beside the paper [mm]."""
    results = _load('offline.json')
    rows = [[r['table'], f'{r["dp_init_mpa"]:.3f}', r['ff'], _case(r), _mm(r['rmse_mm']),
             _mm(r['paper_rmse_mm'])] for r in results['rows'] if r['table'] != 'references']
    return _table(['Table', 'dP_init [MPa]', 'FF', 'case', 'here [mm]', 'paper [mm]'],
                  rows) + (
        f'\nSeed {results["seed"]}, {results["sample_rate_hz"]:.0f} Hz, '
        f'{results["iterations"]} ILC updates per table pressure, each row the mean of '
        f'{_trials(results["eval_trials"])}; this run took {results["elapsed_s"]:.1f} s.\n')


def offline_references():
    """Return the references the table never learned, offline: per reference and pressure."""
    from poppet_valve_ros.experiment.any_reference import floor_for, position_rows
    from poppet_valve_ros.experiment.any_reference import reference_summary
    results = _load('offline.json')
    by = {}
    for r in position_rows(results):
        by.setdefault(r['reference'], {}).setdefault(r['dp_init_mpa'], {})[r['ff']] = \
            r['rmse_mm']
    if not by:
        raise GenerationError('doc/data/offline.json has no references rows (a run with '
                              '--references none?)')
    pressures = sorted({p for per in by.values() for p in per})
    own = any('specific' in mode for per in by.values() for mode in per.values())
    floors = ('of a table learned on that reference alone' if own
              else "of the table on the paper's reference")
    rows = []
    for name, per in by.items():
        cells = [name]
        for p in pressures:
            mode = per.get(p, {})
            floor = floor_for(results, name, p)
            general, none = mode.get('general'), mode.get('none')
            cells.append('-' if general is None or none is None else
                         f'{1e3 * none:.1f} / {1e3 * general:.1f} ({general / floor:.1f}x)')
        rows.append(cells)
    summary = reference_summary(results)
    met = [s['reference'] for s in summary if s['worst_floor_ratio'] <= 2.0]
    cut = [s['reference'] for s in summary if s['least_cut'] >= 0.7]
    return (_table(['reference'] + [f'{p:.3f} MPa' for p in pressures], rows)
            + f'\nEach cell: feedback alone / generalising feedforward [um] (its ratio to '
            f'the floor {floors}). Within 2x the floor at every pressure: {len(met)} of '
            f'{len(summary)} ({", ".join(met) or "none"}); at least 70 % below feedback alone '
            f'at every '
            f'pressure: {len(cut)} of {len(summary)}. Seed {results["seed"]}, each cell the '
            f'mean of {_trials(results["eval_trials"])}.\n')


def offline_flow():
    """Return the mass-flow profiles, offline: flow RMSE and overshoot per pressure."""
    from poppet_valve_ros.experiment.flow_tracking import DITHER_HZ, flow_rows, flow_summary
    results = _load('offline.json')
    by = flow_rows(results)
    if not by or 'flow' not in results:
        raise GenerationError('doc/data/offline.json has no mass-flow rows (a run without '
                              'flow profiles?)')
    rows = []
    for (name, p), mode in by.items():
        none, general = mode['none'], mode['general']
        cut = 1.0 - general['rmse_rel'] / none['rmse_rel']
        if 'rmse_rel_estimated' not in general:
            raise GenerationError('doc/data/offline.json has no flow at every sample (a run '
                                  'of before rmse_rel_estimated?): run it again')
        if 'overshoot_rel_period' not in general:
            raise GenerationError('doc/data/offline.json has no overshoot over a dither period '
                                  '(a run of before overshoot_rel_period?): run it again')
        every = 1.0 - general['rmse_rel_estimated'] / none['rmse_rel_estimated']
        rows.append([name, f'{p:.3f}', f'{none["rmse_rel"]:.3f}', f'{general["rmse_rel"]:.3f}',
                     f'{100 * cut:.0f} %', f'{100 * none["overshoot_rel"]:.0f} %',
                     f'{100 * general["overshoot_rel"]:.0f} %',
                     f'{100 * general["estimate_rel"]:.1f} %',
                     f'{none["rmse_rel_estimated"]:.3f} / {general["rmse_rel_estimated"]:.3f}',
                     f'{100 * every:.0f} %', f'{100 * general["overshoot_rel_estimated"]:.0f} %',
                     f'{100 * general["overshoot_rel_period"]:.0f} %'])
    flow = results['flow']
    summary = flow_summary(results)
    cut = [s['reference'] for s in summary if s['least_cut'] >= 0.7]
    over = [s['reference'] for s in summary if s['worst_overshoot'] <= 0.05]
    cut_e = [s['reference'] for s in summary if s['least_cut_estimated'] >= 0.7]
    over_e = [s['reference'] for s in summary if s['worst_overshoot_estimated'] <= 0.05]
    over_p = [s['reference'] for s in summary if s['worst_overshoot_period'] <= 0.05]
    return (_table(['profile', 'dP_init [MPa]', 'flow RMSE, FB only', 'flow RMSE, general',
                    'below FB', 'overshoot, FB only', 'overshoot, general',
                    'estimate vs sensor', 'every sample: FB / general', 'below FB',
                    'overshoot, general', 'over a dither period'], rows)
            + f'\nFlow RMSE and overshoot against the profile\'s amplitude, from the sensor\'s '
            f'readings as the host has them ({_every(flow["flow_period_s"])}) against the '
            f'profile as the sensor reads it (through its identified lag: what it would read '
            f'of a flow that followed the profile exactly); '
            f'estimate: RMS of the characteristic\'s estimate, through the sensor\'s lag '
            f'identified on the same trials ({1e3 * flow["sensor_time_constant_s"]:.1f} ms), '
            f'minus the reading against the profile\'s end; every sample: the same errors of '
            f'the characteristic\'s estimate at every sample (the flow through the valve at '
            f'the measured opening and pressure) instead of the readings; over a dither '
            f'period: that estimate\'s overshoot averaged over one period of the dither '
            f'(1/{DITHER_HZ:.0f} s, without its ripple). At every sample, at '
            f'least 70 % below feedback alone at every pressure: {len(cut_e)} of '
            f'{len(summary)}; overshoot within 5 %: {len(over_e)} of {len(summary)}, '
            f'over a dither period: {len(over_p)} of {len(summary)}. '
            f'Identification: '
            f'{flow["trials"]} staircase trials, '
            f'{flow["plateaus"]} plateaus ({flow["left_out"]} left out), fit RMS '
            f'{100 * flow["fit_rms_rel"]:.1f} %, b {flow["critical_ratio"]:.2f}; '
            f'{_flow_learning(flow)}{flow["extra_trials"]} trials beyond the evaluation in all. '
            f'At least 70 % below '
            f'feedback alone at every pressure: {len(cut)} of {len(summary)}; overshoot within '
            f'5 % at every pressure: {len(over)} of {len(summary)}. Seed {results["seed"]}, each '
            f'row the mean of {_trials(results["eval_trials"])}.\n')


def offline_flow_gain():
    """Return what 5 % of the built-in flow step asks of the position, per pressure."""
    from poppet_valve_ros.controllers.flow_characteristic import FlowCharacteristic
    from poppet_valve_ros.experiment.flow_tracking import BUILTIN_FLOW_PROFILES, flow_rows
    from poppet_valve_ros.valve_model.params import ValveParams
    results = _load('offline.json')
    step = next(s for s in BUILTIN_FLOW_PROFILES if s['type'] == 'flow_step')
    by = {p: modes for (name, p), modes in flow_rows(results).items() if name == step['name']}
    flow = results.get('flow') or {}
    if not by or 'conductances' not in flow:
        raise GenerationError(f'doc/data/offline.json has no rows of {step["name"]} or no '
                              'identified characteristic (a run without the built-in set?)')
    characteristic = FlowCharacteristic(tuple(flow['knots_m']), tuple(flow['conductances']),
                                        flow['critical_ratio'],
                                        ValveParams().supply.ambient_pressure)
    amplitude = step['end'] - step['start']
    rows = []
    for p, modes in sorted(by.items()):
        upstream = characteristic.ambient_pressure_pa + p * 1e6
        opening = float(characteristic.opening(step['end'], upstream))
        gain = float(characteristic.flow_gain(opening, upstream)) * 1e-6   # kg/s per um
        general = modes['general']
        over = general['overshoot_rel_period'] * amplitude / gain
        rows.append([f'{p:.3f}', f'{1e3 * opening:.3f}', f'{1e6 * gain:.1f}',
                     f'{0.05 * amplitude / gain:.1f}', f'{1e3 * general["rmse_mm"]:.1f}',
                     f'{100 * general["overshoot_rel_period"]:.1f} % ({over:.1f} um)'])
    return (_table(['dP_init [MPa]', f'opening at {1e3 * step["end"]:g} g/s [mm]',
                    'flow gain there [mg/s per um]', '5 % of the step as position [um]',
                    'position RMSE, general [um]',
                    'overshoot over a dither period (as position)'], rows)
            + f'\nThe identified characteristic of the run of doc/data/offline.json (seed '
            f'{results["seed"]}) at the step\'s end ({1e3 * step["end"]:g} g/s, amplitude '
            f'{1e3 * amplitude:g} g/s) and dP_init; the position RMSE and the overshoot of '
            f'the same run\'s rows with the generalising feedforward (mean of '
            f'{_trials(results["eval_trials"])}); as position: the overshoot over the flow '
            f'gain.\n')


def _flow_learning(flow):
    """Say how the generalising feedforward learned on the profiles (the run's summary)."""
    from poppet_valve_ros.experiment.report import learning_phrase, rows_phrase
    phrase, rows = learning_phrase(flow), rows_phrase(flow)
    own = '' if rows is None else f'{rows} ({_trials(flow["rows"]["trials"])}); '
    if phrase is None:
        return 'the feedforward not refined on the profiles; ' + own
    return f'the feedforward {phrase} ({_trials(flow["learning"]["trials"])}); ' + own


def offline_growth():
    """Return the trials beyond the table, offline: the clamped end row, then the new row."""
    from poppet_valve_ros.experiment.any_reference import floor_at
    results = _load('offline.json')
    growth = results.get('growth')
    if not growth:
        raise GenerationError('doc/data/offline.json has no growth (a run without '
                              '--grow-pressures?)')
    rows = []
    for key, entry in growth.items():
        curve, at = entry['rmse_mm'], entry['grown_at_trial']
        floor = floor_at(results['learning'], float(key))
        rows.append([key, ' '.join(f'{v:.4f}' for v in curve),
                     '-' if at is None else at + 1,
                     f'{curve[-1] / floor:.2f}x the floor ({floor:.4f} mm)'])
    return _table(['dP_init [MPa]', 'RMSE per trial [mm]', 'row added after trial',
                   'last trial'], rows)


def offline_learning():
    """Return the learning curves of the offline reproduction [mm]."""
    results = _load('offline.json')
    return _table(['Table pressure [MPa]', 'RMSE per trial [mm], the first feedback only'],
                  _learning(results['learning']))


#: Rows of the tick budget: the stack's key in the benchmark's JSON and its title.
BUDGET_STACKS = (
    ('processes', 'four processes (`udp_multicast` in a netns)'),
    ('composed', 'can_bridge, controller, ilc composed in `valve_host`'),
    ('embedded', 'one process (`virtual`; the stack of `make demo`)'))


def _ticks_per_s(result):
    return '-' if result is None else f'{result["ticks"] / result["seconds"]:.0f}'


def tick_budget():
    """Return the ticks/s and CPU per tick of each stack, before and after."""
    before, after = _load('tick_budget_before.json'), _load('tick_budget_after.json')
    rows = []
    for key, title in BUDGET_STACKS:
        b, a = before.get(key), after.get(key)
        names = list((a or b or {}).get('processes', {}))
        cpu = []
        for name in names:
            old = (b or {}).get('processes', {}).get(name)
            new = (a or {}).get('processes', {}).get(name)
            text = ' -> '.join(f'{x["us_per_tick"]:,.0f}' for x in (old, new) if x)
            cpu.append(text if len(names) == 1 else f'{name} {text}')
        rows.append([title, _ticks_per_s(b), _ticks_per_s(a), ', '.join(cpu),
                     (a or {}).get('valve', '-')])
    return _table(['Stack', 'ticks/s before', 'after', 'CPU per tick before -> after [us]',
                   'valve (after)'], rows)


def reliability():
    """Tabulate the reliability figures of the last run (``make reliability`` writes them)."""
    rows = _load('reliability.json')['rows']
    return _table(['#', 'case', 'measured', 'limit', 'test'],
                  [[r['number'], r['what'], r['measured'], r['limit'], r['outcome']]
                   for r in rows])


# -- the bus budget --------------------------------------------------------------------------

#: Valve counts of the host-loop budget table.
BUDGET_VALVES = (1, 2, 3)
#: Samples of one trial in valve-loop mode: the paper's 0.2 s at 16 kHz.
TRIAL_SAMPLES = 3200
#: Time in the valve per trial [s]: the 0.2 s trial, its 0.05 s settle and the 0.1 s hold
#: before the next (ControlLoop's defaults).
TRIAL_CYCLE_S = 0.35


def _rate(bitrate):
    return f'{bitrate / 1e6:g} Mbit/s' if bitrate >= 1e6 else f'{bitrate / 1e3:g} kbit/s'


def bus_budget_host():
    """Tabulate the host loop's highest rate per bus and valve count (worst case)."""
    from poppet_valve_ros.analysis.loop import loop_figures
    from poppet_valve_ros.can_codec import bus_budget
    crossover = loop_figures().gain_crossover_hz
    rows = []
    for fd in (False, True):
        for bitrate in bus_budget.CLASSIC_BITRATES:
            bus = _rate(bitrate) + (
                f' FD, data {_rate(bus_budget.FD_DATA_BITRATES[bitrate])}' if fd
                else ' classic')
            cells = [bus]
            for valves in BUDGET_VALVES:
                budget = bus_budget.host_loop_budget(valves, bitrate, fd=fd)
                lag = bus_budget.phase_lag_deg(budget.tick_time_s, crossover)
                cells.append(f'{budget.max_rate_hz:,.0f} Hz; {budget.tick_time_s * 1e6:,.0f}'
                             f' us, {lag:.1f} deg')
                if valves == 1:
                    periodic = f'{100 * budget.periodic_load:.1f} %'
            rows.append(cells + [periodic])
    return _table(['Bus'] + [f'{n} valve{"s" if n > 1 else ""}' for n in BUDGET_VALVES]
                  + ['periodic frames (1 valve)'], rows)


def bus_budget_valve_loop():
    """Tabulate the block transfers of one valve-loop trial and the trials per minute."""
    from poppet_valve_ros.can_codec import bus_budget
    rows = []
    for optional, what in ((False, "the paper's trial"), (True, 'a mass-flow trial')):
        transfers = bus_budget.valve_loop_transfers(TRIAL_SAMPLES, optional=optional)
        rows += [[t.name, f'{t.length:,}', f'{t.frames:,}', f'{t.bits:,}']
                 + [f'{t.seconds(r):.3f} s' for r in bus_budget.CLASSIC_BITRATES]
                 for t in transfers]
        per_minute = [60.0 / (TRIAL_CYCLE_S + sum(t.seconds(r) for t in transfers))
                      for r in bus_budget.CLASSIC_BITRATES]
        rows.append([f'{what}: trials per minute (transfers + 0.35 s of trial, settle and '
                     'hold)', '', '', ''] + [f'{x:.0f}' for x in per_minute])
    return _table(['Transfer', 'bytes', 'frames', 'bits (worst)']
                  + [f'at {_rate(r)}' for r in bus_budget.CLASSIC_BITRATES], rows)


def bus_measured():
    """Tabulate the bus load ``benchmarks/bench_bus_budget.py`` measured, and the worst case."""
    from poppet_valve_ros.can_codec import bus_budget
    data = _load('bus_budget.json')
    loop = data['host_loop']
    worst = {item.name: bus_budget.classic_frame_bits_worst(item.length)
             for item in bus_budget.valve_traffic() if item.period_s is None}
    rows = [[f'{name} ({f["count"]:,} frames)', f'{f["mean_bits"]:.1f}', f['max_bits'],
             worst[name]] for name, f in loop['frames'].items()]
    rows.append([f'one tick of the host loop ({loop["ticks"]:,} lockstep ticks)',
                 f'{loop["tick_mean_bits"]:.1f}', loop['tick_max_bits'], sum(worst.values())])
    for paced in loop.get('paced', []):
        rows.append([f'host loop, the emulator modelling {_rate(paced["bitrate"])} '
                     f'({paced["ticks"]:,} ticks): {paced["ticks_per_s"]:,.0f} ticks/s, bus '
                     f'{100 * paced["bus_load"]:.0f} % booked', '-', '-',
                     f'{paced["calculated_hz"]:,.0f} ticks/s (measured bits)'])
    valve_loop = data['valve_loop']
    for name, part in valve_loop['parts'].items():
        size = f'{part["bytes"]:,} bytes, ' if part.get('bytes') else ''
        calculated = (f'; calculated {part["calculated_frames"]:,}'
                      if 'calculated_frames' in part else '')
        rows.append([f'valve loop {name} per trial ({size}{part["frames"]:,.0f} frames'
                     f'{calculated})', '-', f'{part["bits"]:,.0f}',
                     f'{part["calculated_bits"]:,}' if 'calculated_bits' in part else '-'])
    total = sum(p['bits'] for p in valve_loop['parts'].values())
    worst = sum(p.get('calculated_bits', 0) for p in valve_loop['parts'].values())
    rows.append([f'valve loop, all of one trial ({valve_loop["trials"]} trials): '
                 f'{total / 1e6:.3f} s of a 1 Mbit/s bus', '-', f'{total:,.0f}',
                 f'{worst:,} (transfers)'])
    return _table(['What', 'bits, mean', 'bits, largest or total', 'worst case'], rows)


#: Every generated table: its name in the markers -> the function that renders it.
GENERATORS = {
    'dbc-frames': dbc_frames,
    'bus-budget-host': bus_budget_host,
    'bus-budget-valve-loop': bus_budget_valve_loop,
    'bus-measured': bus_measured,
    'parameters-can_bridge': node_parameters('can_bridge'),
    'parameters-controller': node_parameters('controller'),
    'parameters-ilc': node_parameters('ilc'),
    'offline-references': offline_references,
    'offline-flow': offline_flow,
    'offline-flow-gain': offline_flow_gain,
    'offline-growth': offline_growth,
    'demo-rows': demo_rows,
    'demo-phases': demo_phases,
    'demo-learning': demo_learning,
    'valve-loop-rows': functools.partial(demo_rows, 'valve_loop.json'),
    'valve-loop-phases': functools.partial(demo_phases, 'valve_loop.json'),
    'valve-loop-learning': functools.partial(demo_learning, 'valve_loop.json'),
    'offline-rows': offline_rows,
    'offline-learning': offline_learning,
    'tick-budget': tick_budget,
    'reliability': reliability,
}


def _regions(text, path):
    """Return ``[(name, start, end)]`` (the span between each BEGIN and its END), problems."""
    regions, problems, open_name, open_end = [], [], None, 0
    for match in MARKER.finditer(text):
        kind, name = match.groups()
        if kind == 'BEGIN':
            if open_name is not None:
                problems.append(f'{path}: BEGIN {open_name} without its END (before BEGIN '
                                f'{name})')
            open_name, open_end = name, match.end()
        elif open_name != name:
            problems.append(f'{path}: END {name} without its BEGIN')
        else:
            regions.append((name, open_end, match.start()))
            open_name = None
    if open_name is not None:
        problems.append(f'{path}: BEGIN {open_name} without its END')
    return regions, problems


def run(doc_dir=HERE, check=False):
    """
    Regenerate (or check) every table in ``doc_dir/*.md``.

    Returns
    -------
    list of str
        The problems: stale tables (``check``), missing, unknown or unclosed markers,
        tables whose source failed. Empty when every table is current.

    """
    problems, seen, cache, marked = [], {}, {}, set()
    for name in sorted(os.listdir(doc_dir)):
        if not name.endswith('.md'):
            continue
        path = os.path.join(doc_dir, name)
        with open(path, encoding='utf-8') as stream:
            text = stream.read()
        regions, found = _regions(text, name)
        problems += found
        marked.update(MARKER.findall(text))
        out, last = [], 0
        for region, start, end in regions:
            if region in seen:
                problems.append(f'{name}: {region} is also generated in {seen[region]}')
            seen[region] = name
            if region not in GENERATORS:
                problems.append(f'{name}: unknown generated table {region}')
                continue
            if region not in cache:
                try:
                    cache[region] = '\n' + GENERATORS[region]() + '\n'
                except GenerationError as exc:
                    cache[region] = None
                    problems.append(f'{name}: {region}: {exc}')
            if cache[region] is None:
                continue
            out += [text[last:start], cache[region]]
            last = end
            if check and text[start:end] != cache[region]:
                problems.append(f'{name}: {region} is stale (run .venv/bin/python '
                                'doc/generate.py)')
        new = ''.join(out) + text[last:]
        if not check and new != text:
            with open(path, 'w', encoding='utf-8') as stream:
                stream.write(new)
    named = {name for _, name in marked}
    for region in GENERATORS:
        if region not in named:
            problems.append(f'marker missing: <!-- BEGIN GENERATED: {region} --> in no '
                            'doc page')
    return problems


def main(argv=None):
    """Regenerate the tables (or check them); return 1 when a problem remains."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--check', action='store_true',
                        help='rewrite nothing; exit 1 listing stale tables and bad markers')
    parser.add_argument('--doc-dir', default=HERE, help='folder of the pages (default: doc/)')
    args = parser.parse_args(argv)
    problems = run(args.doc_dir, args.check)
    for problem in problems:
        print(problem, file=sys.stderr)
    if not problems:
        print('doc: every generated table is current' if args.check
              else 'doc: tables regenerated')
    return 1 if problems else 0


if __name__ == '__main__':
    sys.exit(main())
