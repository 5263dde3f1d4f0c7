"""
The ``experiment`` command: reproduce the paper's Tables II and III.

``experiment --offline --output DIR`` runs the offline reproduction (simulated valve
and control loop in one process, no ROS, no CAN) and writes ``DIR/results.json``,
``DIR/report.md`` and the figures; offline, the run then serves references the table never
learned with the generalising feedforward (``--references FILE``, default a built-in set)
and lets the table grow beyond its ends (``--grow-pressures``, default 0.35 MPa). Without
``--offline`` it runs the same plan through
the full ROS and CAN stack: emulator, CAN bus, can_bridge, controller and ilc,
the ilc node learning the table; by default all in one process over python-can
``virtual`` (``--interface socketcan --channel vcan0``, or ``udp_multicast`` in a private
network namespace, runs each part as a process), in lockstep at ``--rate`` (2 kHz by
default). It also runs the offline reproduction at the same rate and seed and reports
both beside the paper, records the run's topics to ``DIR/run.mcap`` and prints the wall
time of each phase. ``--loop valve`` runs it in valve-loop mode: the emulated valve
closes the loop at its own rate (16 kHz by default) and the nodes move each trial's
program and log over ISO-TP.
"""

import argparse
import os
import sys
import time

from poppet_valve_ros.errors import ValveError


#: Offline, where the table grows beyond its ends by default [MPa].
DEFAULT_GROW_PRESSURES_MPA = (0.35,)


def build_parser():
    """Return the command-line parser."""
    parser = argparse.ArgumentParser(
        prog='experiment', description='Reproduce Tables II and III of the paper.')
    parser.add_argument('--offline', action='store_true',
                        help='simulate valve and controller in one process (no ROS, no CAN)')
    parser.add_argument('--output', default='results',
                        help='output directory (default: %(default)s)')
    parser.add_argument('--eval-pressures', type=float, nargs='*', default=[],
                        metavar='MPA', help='extra evaluation pressures [MPa]')
    parser.add_argument('--table-pressures', type=float, nargs='+', default=None,
                        metavar='MPA', help='table pressures learned [MPa] (default: the '
                        'paper\'s seven, 0.00 ... 0.30)')
    parser.add_argument('--eval-only', action='store_true',
                        help='evaluate only --eval-pressures, not Tables II and III')
    parser.add_argument('--seed', type=int, default=1, help='seed (default: %(default)s)')
    parser.add_argument('--iterations', type=int, default=None,
                        help='ILC updates per table pressure (default: 8 offline, 4 through '
                        'ROS, where learning converges within 2-4 and time counts)')
    parser.add_argument('--eval-trials', type=int, default=None,
                        help='trials averaged per evaluated row (default: 3 offline, 2 '
                        'through ROS)')
    parser.add_argument('--config', default=None,
                        help='valve parameter YAML (default: the calibrated values)')
    parser.add_argument('--no-figures', action='store_true', help='skip the PNG figures')
    parser.add_argument('--rate', type=float, default=None, metavar='HZ',
                        help='control (lockstep) rate [Hz] (default: 16000 offline, 2000 '
                        'through ROS)')
    parser.add_argument('--interface', default='virtual',
                        choices=('virtual', 'socketcan', 'udp_multicast'),
                        help='CAN through ROS: virtual = everything in this process '
                        '(default); socketcan or udp_multicast = one process per part '
                        '(udp_multicast only in a private network namespace, made if needed)')
    parser.add_argument('--channel', default=None,
                        help='CAN channel (default: vcan0 for socketcan, 239.74.163.2 for '
                        'udp_multicast)')
    parser.add_argument('--no-record', action='store_true', help='do not write run.mcap')
    parser.add_argument('--no-offline', action='store_true',
                        help='through ROS: skip the offline run beside it')
    parser.add_argument('--offline-seeds', type=int, nargs='+', default=[], metavar='SEED',
                        help='through ROS: offline runs of the same plan at these seeds too, '
                        'whose range over the seeds the comparison gives beside the run at '
                        '--seed (how far the method lands from itself with other noise)')
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')
    parser.add_argument('--references', default=None, metavar='FILE',
                        help='YAML list of references the table never learned ({name, type: '
                        'step|ramp|multi, ...}) and mass-flow profiles ({name, type: '
                        'flow_step|flow_ramp, start and end in kg/s, ...}), each run at the '
                        'table pressures and --eval-pressures (profiles above 0 MPa) with '
                        'feedback alone and with the generalising feedforward (default: '
                        'offline the built-in set, through ROS none; "none": skip; '
                        '"builtin": the built-in set; "flows": its mass-flow profiles)')
    parser.add_argument('--reference-floors', action='store_true',
                        help='offline: also learn a row on each reference alone at every '
                        'table pressure, the floor its generalising feedforward is judged by '
                        '(--iterations updates each)')
    parser.add_argument('--training-iterations', type=int, default=None, metavar='N',
                        help='with references: rounds of the training references at every '
                        'table pressure that refine the generalising feedforward before they '
                        'are evaluated (default 2; 0: the table\'s reference alone)')
    parser.add_argument('--flow-learning-trials', type=int, default=None, metavar='N',
                        help='with mass-flow profiles: trials of each at every table pressure '
                        'above 0 that refine the generalising feedforward on the profile '
                        'before it is evaluated (default 3; 0: none)')
    parser.add_argument('--flow-row-trials', type=int, default=None, metavar='N',
                        help="with mass-flow profiles: trials of each at every table "
                        "pressure above 0, after those, that learn the profile's own rows "
                        '(ILC on what the generalising feedforward leaves; default: 6; 0: '
                        'none)')
    parser.add_argument('--pressure-feedforward-fade', type=float, nargs='*', default=None,
                        metavar='MPA', help='with mass-flow profiles, START FULL: the pressure '
                        'feedforward off at a dP_init at or below START, whole at or above '
                        'FULL, linear between [MPa] (default: 0.05 0.1; no values: whole at '
                        'every pressure)')
    parser.add_argument('--grow-pressures', type=float, nargs='*', default=None,
                        metavar='MPA', help='pressures beyond the table where, after the '
                        'evaluation, 8 trials run and the table grows a row (default: '
                        f'offline {DEFAULT_GROW_PRESSURES_MPA[0]}, through ROS none; none: '
                        'give the option alone)')
    parser.add_argument('--loop', default='host', choices=('host', 'valve'),
                        help='through ROS: host = the controller closes the loop through '
                        'the bus every tick (default); valve = the valve runs eq. (8) and the '
                        'feedforward itself, the nodes download each trial and upload its '
                        'log (16 kHz by default)')
    return parser


def reference_specs(args, default):
    """Return the references of ``--references``: ``default`` if not given (ValveError)."""
    from poppet_valve_ros.experiment.any_reference import BUILTIN_SET, load_references
    from poppet_valve_ros.experiment.flow_tracking import BUILTIN_FLOW_PROFILES
    if args.references is None:
        return tuple(default)
    if args.references == 'none':
        return ()
    if args.references == 'builtin':
        return BUILTIN_SET
    if args.references == 'flows':
        return BUILTIN_FLOW_PROFILES
    return tuple(load_references(args.references))


def training(args):
    """Return the ExperimentConfig keywords of ``--training-iterations`` and its kin."""
    out = {} if args.training_iterations is None else {
        'training_iterations': args.training_iterations}
    if args.flow_learning_trials is not None:
        out['flow_learning_trials'] = args.flow_learning_trials
    if args.flow_row_trials is not None:
        out['flow_row_trials'] = args.flow_row_trials
    if args.pressure_feedforward_fade is not None:
        out['pressure_feedforward_fade_mpa'] = tuple(args.pressure_feedforward_fade)
    return out


def grow_pressures(args, default):
    """Return the pressures of ``--grow-pressures`` [MPa]: ``default`` if not given."""
    return tuple(default if args.grow_pressures is None else args.grow_pressures)


def table_pressures(args):
    """Return the ExperimentConfig keywords of ``--table-pressures`` and ``--eval-only``."""
    out = {'paper_tables': not args.eval_only}
    if args.table_pressures is None:
        return out
    out['table_pressures_mpa'] = tuple(sorted(set(args.table_pressures)))
    return out


def main(argv=None):
    """
    Run the command.

    Parameters
    ----------
    argv : list of str, optional
        Arguments without the program name; ``None`` reads ``sys.argv``.

    Returns
    -------
    int
        0 on success, 1 on an error of the run, 2 on a usage error.

    """
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    if args.offline and args.loop != 'host':
        print('experiment: --loop valve runs through ROS and CAN; drop --offline',
              file=sys.stderr)
        return 2
    if args.offline_seeds and (args.offline or args.no_offline
                               or args.seed in args.offline_seeds
                               or len(set(args.offline_seeds)) < len(args.offline_seeds)):
        print('experiment: --offline-seeds runs offline beside a run through ROS and its '
              'offline run: drop --offline and --no-offline, and give seeds other than '
              '--seed, each once', file=sys.stderr)
        return 2
    if not args.offline:
        from poppet_valve_ros.experiment.ros_main import main_ros
        return main_ros(args, argv)
    from poppet_valve_ros.experiment.any_reference import BUILTIN_SET
    from poppet_valve_ros.experiment.figures import write_figures
    from poppet_valve_ros.experiment.offline import ExperimentConfig, run_offline
    from poppet_valve_ros.experiment.report import render_markdown, write_json
    from poppet_valve_ros.valve_model.params import ValveParams

    try:
        references = reference_specs(args, BUILTIN_SET)
        params = ValveParams.from_yaml(args.config) if args.config else ValveParams()
        config = ExperimentConfig(iterations=8 if args.iterations is None else args.iterations,
                                  eval_trials=3 if args.eval_trials is None
                                  else args.eval_trials,
                                  eval_pressures_mpa=tuple(args.eval_pressures),
                                  seed=args.seed, params=params,
                                  sample_rate_hz=args.rate or 16_000.0,
                                  references=references,
                                  reference_floors=args.reference_floors,
                                  grow_pressures_mpa=grow_pressures(
                                      args, DEFAULT_GROW_PRESSURES_MPA),
                                  **table_pressures(args), **training(args))
    except ValveError as exc:
        print(f'experiment: {exc}', file=sys.stderr)
        return 2
    os.makedirs(args.output, exist_ok=True)

    def progress(phase, j, rmse, outcome):
        action = f' {outcome.action}' if outcome is not None else ''
        print(f'{phase:<32} trial {j:2d}  RMSE {rmse:.4f} mm{action}', file=sys.stderr)

    start = time.perf_counter()
    try:
        run = run_offline(config, progress)
    except ValveError as exc:
        print(f'experiment: run failed: {exc}', file=sys.stderr)
        return 1
    elapsed = time.perf_counter() - start
    results = run['results']
    results['elapsed_s'] = elapsed
    write_json(os.path.join(args.output, 'results.json'), results)
    figures = [] if args.no_figures else write_figures(run, args.output)
    command = 'experiment ' + ' '.join(argv)
    with open(os.path.join(args.output, 'report.md'), 'w', encoding='utf-8') as stream:
        stream.write(render_markdown(results, command, elapsed, figures))
    print(f'experiment: done in {elapsed:.1f} s; results in {os.path.abspath(args.output)}/ '
          '(results.json, report.md' + (', fig*.png)' if figures else ')'), file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
