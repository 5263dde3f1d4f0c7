"""
The ``experiment`` command: reproduce the paper's Tables II and III.

``experiment --offline --output DIR`` runs the offline reproduction (simulated valve
and control loop in one process, no ROS, no CAN) and writes ``DIR/results.json``,
``DIR/report.md`` and the figures. Without ``--offline`` the run through the full ROS
and CAN stack (issue 6) is meant; it is not implemented yet and says so.
"""

import argparse
import os
import sys
import time

from poppet_valve_ros.errors import ValveError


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
    parser.add_argument('--seed', type=int, default=1, help='seed (default: %(default)s)')
    parser.add_argument('--iterations', type=int, default=8,
                        help='ILC updates per table pressure (default: %(default)s)')
    parser.add_argument('--eval-trials', type=int, default=3,
                        help='trials averaged per evaluated row (default: %(default)s)')
    parser.add_argument('--config', default=None,
                        help='valve parameter YAML (default: the calibrated values)')
    parser.add_argument('--no-figures', action='store_true', help='skip the PNG figures')
    return parser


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
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    if not args.offline:
        print('experiment: the run through ROS and CAN is not implemented yet: see issue 6; '
              'use --offline', file=sys.stderr)
        return 2
    from poppet_valve_ros.experiment.figures import write_figures
    from poppet_valve_ros.experiment.offline import ExperimentConfig, run_offline
    from poppet_valve_ros.experiment.report import render_markdown, write_json
    from poppet_valve_ros.valve_model.params import ValveParams

    try:
        params = ValveParams.from_yaml(args.config) if args.config else ValveParams()
        config = ExperimentConfig(iterations=args.iterations, eval_trials=args.eval_trials,
                                  eval_pressures_mpa=tuple(args.eval_pressures),
                                  seed=args.seed, params=params)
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
    command = 'experiment ' + ' '.join(sys.argv[1:] if argv is None else argv)
    with open(os.path.join(args.output, 'report.md'), 'w', encoding='utf-8') as stream:
        stream.write(render_markdown(results, command, elapsed, figures))
    print(f'experiment: done in {elapsed:.1f} s; results in {os.path.abspath(args.output)}/ '
          '(results.json, report.md' + (', fig*.png)' if figures else ')'), file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
