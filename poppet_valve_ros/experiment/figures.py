"""
Figures like the paper's Figs. 3, 6, 7 and 9, as PNG files (matplotlib, Agg backend).

Positions in mm, pressures in MPa, mass flow in g/s, time in ms: the paper's units.
"""

import os

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    return plt


def _t_ms(record):
    return np.arange(len(record.position)) / record.sample_rate_hz * 1e3


def _flow_line(ax, t, flow, **kwargs):
    """Plot the flow sensor's readings [g/s] (NaN between the samples it sends: left out)."""
    flow = np.asarray(flow, dtype=float)[:len(t)]
    seen = np.isfinite(flow)
    ax.plot(np.asarray(t)[:flow.size][seen], flow[seen] * 1e3, **kwargs)


def _position_panel(ax, examples, p_mpa, modes, title):
    ref_drawn = False
    for ff, label in modes:
        item = examples.get((p_mpa, ff))
        if item is None:
            continue
        rec = item[0]
        t = _t_ms(rec)
        if not ref_drawn:
            ax.plot(t, rec.reference * 1e3, 'k--', lw=1, label='reference')
            ref_drawn = True
        ax.plot(t, rec.position * 1e3, lw=1.2, label=f'{label} ({rec.rmse_mm:.4f} mm)')
    ax.set_title(title, fontsize=9)
    ax.set_ylabel('poppet position [mm]')
    _legend_or_note(ax, ref_drawn)
    ax.grid(alpha=0.3)


def _legend_or_note(ax, drawn):
    """Give a panel its legend, or say that its trials were not run (``--eval-only``)."""
    if drawn:
        ax.legend(fontsize=7)
    else:
        ax.text(0.5, 0.5, 'not run in this experiment', ha='center', va='center',
                transform=ax.transAxes, fontsize=8)


def write_figures(run, output_dir):
    """Write ``fig3.png``, ``fig6.png``, ``fig7.png``, ``fig9.png``; return their paths."""
    plt = _plt()
    examples, table = run['examples'], run['table']
    paths = []

    fig, axes = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    item = examples.get((0.3, 'none'))
    if item is not None:
        rec, flow = item
        t = _t_ms(rec)
        _flow_line(axes[0], t, flow)
        axes[1].plot(t, rec.upstream_pressure / 1e6)
    axes[0].set_ylabel('mass flow [g/s]')
    axes[1].set_ylabel('upstream pressure [MPa abs]')
    axes[1].set_xlabel('time [ms]')
    axes[0].set_title('Fig. 3: feedback only at 0.30 MPa: the supply drops and rings', fontsize=9)
    for ax in axes:
        ax.grid(alpha=0.3)
    paths.append(_save(fig, output_dir, 'fig3.png'))

    fig, ax = plt.subplots(figsize=(7, 4))
    t = np.arange(table.n_samples) / table.sample_rate_hz * 1e3
    for p, row in zip(table.pressures_pa, table.rows):
        ax.plot(t, row, lw=1, label=f'{p / 1e6:.2f} MPa')
    ax.set_xlabel('time [ms]')
    ax.set_ylabel('feedforward current [A]')
    ax.set_title('Fig. 6: feedforward rows learned by ILC', fontsize=9)
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    paths.append(_save(fig, output_dir, 'fig6.png'))

    fig, axes = plt.subplots(3, 1, figsize=(7, 9), sharex=True)
    _position_panel(axes[0], examples, 0.25, [('none', 'FB only'), ('table', 'table')],
                    'Fig. 7 (a): 0.250 MPa')
    _position_panel(axes[1], examples, 0.3, [('none', 'FB only'), ('table', 'table')],
                    'Fig. 7 (b): 0.300 MPa')
    _position_panel(axes[2], examples, 0.275, [('row_0.250', 'row 0.250'),
                                               ('row_0.300', 'row 0.300'),
                                               ('interpolated', 'interpolated')],
                    'Fig. 7 (c): 0.275 MPa')
    axes[2].set_xlabel('time [ms]')
    paths.append(_save(fig, output_dir, 'fig7.png'))

    fig, axes = plt.subplots(3, 1, figsize=(7, 9), sharex=True)
    _position_panel(axes[0], examples, 0.0, [('none', 'Case 1'), ('ilc_no_air', 'Case 2')],
                    'Fig. 9 (a): 0.000 MPa')
    cases = [('none', 'Case 1'), ('ilc_no_air', 'Case 2'), ('interpolated', 'Case 3')]
    _position_panel(axes[1], examples, 0.275, cases, 'Fig. 9 (b): 0.275 MPa')
    drawn = False
    for ff, label in cases:
        item = examples.get((0.275, ff))
        if item is not None:
            _flow_line(axes[2], _t_ms(item[0]), item[1], lw=1, label=label)
            drawn = True
    axes[2].set_ylabel('mass flow [g/s]')
    axes[2].set_xlabel('time [ms]')
    axes[2].set_title('Fig. 9 (c): mass flow at 0.275 MPa', fontsize=9)
    _legend_or_note(axes[2], drawn)
    axes[2].grid(alpha=0.3)
    paths.append(_save(fig, output_dir, 'fig9.png'))
    if run.get('reference_examples'):
        paths.append(_reference_figure(plt, run, output_dir))
    if run.get('flow_examples'):
        paths.append(_flow_figure(plt, run, output_dir))
    return paths


def _reference_figure(plt, run, output_dir):
    """``fig_references.png``: RMSE over pressure per reference; traces at one pressure."""
    from poppet_valve_ros.experiment.any_reference import position_rows
    rows = position_rows(run['results'])
    names = list(dict.fromkeys(r['reference'] for r in rows))
    fig, axes = plt.subplots(2, 1, figsize=(7, 8))
    for k, name in enumerate(names):
        color = 'C%d' % (k % 10)
        for ff, style in (('none', ':'), ('general', '-')):
            sel = sorted((r['dp_init_mpa'], r['rmse_mm']) for r in rows
                         if r['reference'] == name and r['ff'] == ff)
            label = f'{name} ({"FB only" if ff == "none" else "general FF"})'
            axes[0].plot([p for p, _ in sel], [v for _, v in sel], style, color=color,
                         marker='o', ms=3, label=label)
    axes[0].set_yscale('log')
    axes[0].set_xlabel('dP_init [MPa]')
    axes[0].set_ylabel('RMSE [mm]')
    axes[0].set_title('References the table never learned: feedback only (dotted) and the '
                      'generalising feedforward (solid)', fontsize=9)
    axes[0].legend(fontsize=6, ncol=2)
    axes[0].grid(alpha=0.3)
    examples = run['reference_examples']
    p_show = max(p for _, p, _ in examples) if 0.25 not in {p for _, p, _ in examples} \
        else 0.25
    for k, name in enumerate(names):
        rec = examples.get((name, p_show, 'general'))
        if rec is None:
            continue
        t = _t_ms(rec)
        axes[1].plot(t, rec.reference * 1e3, 'k--', lw=0.8)
        axes[1].plot(t, rec.position * 1e3, color='C%d' % (k % 10), lw=1,
                     label=f'{name} ({rec.rmse_mm:.4f} mm)')
    axes[1].set_xlabel('time [ms]')
    axes[1].set_ylabel('poppet position [mm]')
    axes[1].set_title(f'Generalising feedforward at {p_show:.3f} MPa (references dashed)',
                      fontsize=9)
    axes[1].legend(fontsize=7)
    axes[1].grid(alpha=0.3)
    return _save(fig, output_dir, 'fig_references.png')


def _flow_figure(plt, run, output_dir):
    """``fig_flow.png``: flow RMSE over pressure per profile; flow traces at two pressures."""
    rows = [r for r in run['results']['rows'] if r['table'] == 'references' and 'rmse_rel' in r]
    names = list(dict.fromkeys(r['reference'] for r in rows))
    examples = run['flow_examples']
    pressures = sorted({p for _, p, _ in examples})
    shown = [pressures[0], pressures[-1]] if len(pressures) > 1 else pressures
    fig, axes = plt.subplots(1 + len(shown), 1, figsize=(7, 3 + 3 * len(shown)))
    for k, name in enumerate(names):
        for ff, style in (('none', ':'), ('general', '-')):
            sel = sorted((r['dp_init_mpa'], r['rmse_rel']) for r in rows
                         if r['reference'] == name and r['ff'] == ff)
            axes[0].plot([p for p, _ in sel], [v for _, v in sel], style, color='C%d' % k,
                         marker='o', ms=3,
                         label=f'{name} ({"FB only" if ff == "none" else "general FF"})')
    axes[0].set_xlabel('dP_init [MPa]')
    axes[0].set_ylabel('flow RMSE / amplitude [1]')
    axes[0].set_title('Mass-flow profiles: feedback only (dotted), generalising FF (solid)',
                      fontsize=9)
    axes[0].legend(fontsize=7)
    axes[0].grid(alpha=0.3)
    name = names[0]
    for ax, p in zip(axes[1:], shown):
        drawn = False
        for ff, label in (('none', 'FB only'), ('general', 'general FF')):
            item = examples.get((name, p, ff))
            if item is None:
                continue
            rec, flow, profile = item
            t = np.arange(len(profile)) / rec.sample_rate_hz * 1e3
            if not drawn:
                ax.plot(t, profile * 1e3, 'k--', lw=1, label='profile')
                drawn = True
            _flow_line(ax, t, flow, lw=1, label=label)
        ax.set_title(f'{name} at {p:.3f} MPa', fontsize=9)
        ax.set_ylabel('mass flow [g/s]')
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel('time [ms]')
    return _save(fig, output_dir, 'fig_flow.png')


def _save(fig, output_dir, name):
    path = os.path.join(output_dir, name)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path
