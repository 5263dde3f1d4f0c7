"""
Study of the dither's amplitude and frequency on the mass-flow profiles; prints figures.

Run: ``.venv/bin/python benchmarks/study_flow_dither.py [--seed 1] [--amplitudes 0.04 0.02
0.01] [--frequencies 400] [--pressures 0.05 0.15 0.3] [--row-trials 0] [--whole]``. It
learns as ``python -m poppet_valve_ros.experiment.flow_tracking`` does, with the loop's
dither (400 Hz, 0.04 A, the controller's default) for the table, the generalising
feedforward and the identification; then, for each frequency [Hz] and amplitude [A] from
the same learned state, the dither of the loop is that one for the learning on the
profiles (``flow_learning_trials``), for the profiles' own rows (``--row-trials``, none by
default) and for their evaluation (``flow_tracking.evaluate_flow_profiles``: feedback
alone and the generalising feedforward, each one anticipation trial, then 3 trials
averaged). ``--whole``: each setting learns all of it with its own dither instead, the
table, the generalising feedforward and the identification included (a run as long as
the first part per setting).

One line per row: the flow RMSE against the profile's amplitude and the overshoot from the
sensor's readings, the position RMSE, and at every sample (the characteristic's estimate
at the measured opening and pressure) the flow RMSE, the overshoot, and the overshoot
averaged over one dither period. The dither moves the poppet at its frequency against stick-slip
friction; what it costs in ripple and what it buys against friction both show here.
"""

import argparse
import copy
import time

from poppet_valve_ros.controllers.dither import Dither
from poppet_valve_ros.experiment.flow_tracking import BUILTIN_FLOW_PROFILES
from poppet_valve_ros.experiment.flow_tracking import evaluate_flow_profiles
from poppet_valve_ros.experiment.flow_tracking import learn_profile_rows
from poppet_valve_ros.experiment.flow_tracking import learn_profiles
from poppet_valve_ros.experiment.flow_tracking import prepare_general
from poppet_valve_ros.experiment.offline import ExperimentConfig


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument('--seed', type=int, default=1)
    parser.add_argument('--amplitudes', type=float, nargs='+', default=[0.04, 0.02, 0.01],
                        metavar='A', help='dither amplitudes of the profiles [A]')
    parser.add_argument('--frequencies', type=float, nargs='+', default=[400.0],
                        metavar='HZ', help='dither frequencies of the profiles [Hz]')
    parser.add_argument('--pressures', type=float, nargs='+', default=[0.05, 0.15, 0.3],
                        metavar='MPA', help='pressures of the profiles [MPa]')
    parser.add_argument('--row-trials', type=int, default=ExperimentConfig.flow_row_trials,
                        help="trials of each profile at every table pressure that learn the "
                        "profile's own rows after the learning on the profiles (default "
                        "%(default)s)")
    parser.add_argument('--whole', action='store_true',
                        help='each setting learns the table, the generalising feedforward '
                        'and the identification with its own dither too')
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    config = ExperimentConfig(seed=args.seed, flow_row_trials=args.row_trials)
    learned = None if args.whole else prepare_general(config)[:4]
    for frequency in args.frequencies:
        for amplitude in args.amplitudes:
            dither = Dither(amplitude, frequency, config.sample_rate_hz)
            if args.whole:
                bench, trainer, characteristic, air_force = prepare_general(
                    config, dither)[:4]
            else:       # every setting from the same learned state
                bench, trainer, characteristic, air_force = copy.deepcopy(learned)
                bench.loop.dither = dither
            learn_profiles(bench, BUILTIN_FLOW_PROFILES, characteristic, air_force, trainer,
                           config)
            if config.flow_row_trials:
                learn_profile_rows(bench, BUILTIN_FLOW_PROFILES, characteristic, air_force,
                                   config)
            rows = evaluate_flow_profiles(bench, BUILTIN_FLOW_PROFILES, characteristic, config,
                                          pressures_mpa=tuple(args.pressures),
                                          air_force=air_force, dither_hz=frequency)
            for row in rows:
                print(f'dither {amplitude:.3f} A {frequency:.0f} Hz {row["reference"]:<16} '
                      f'{row["dp_init_mpa"]:.2f} MPa {row["ff"]:<8} readings: RMSE '
                      f'{row["rmse_rel"]:.4f} overshoot {100 * row["overshoot_rel"]:.1f} %; '
                      f'position RMSE {1e3 * row["rmse_mm"]:.1f} um; every sample: RMSE '
                      f'{row["rmse_rel_estimated"]:.4f} overshoot '
                      f'{100 * row["overshoot_rel_estimated"]:.1f} %, over a dither period '
                      f'{100 * row["overshoot_rel_period"]:.1f} %', flush=True)
    print(f'{time.perf_counter() - t0:.0f} s')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
