"""
Study of the dither's amplitude on the mass-flow profiles; prints figures.

Run: ``.venv/bin/python benchmarks/study_flow_dither.py [--seed 1] [--amplitudes 0.04 0.02]
[--pressures 0.05 0.15 0.3]``. It learns as ``python -m
poppet_valve_ros.experiment.flow_tracking`` does, with the loop's dither (400 Hz, 0.04 A,
the controller's default) for the table, the generalising feedforward and the
identification; then, for each amplitude [A] from the same learned state, the dither of
the loop is that amplitude for the learning on the profiles (``flow_learning_trials``) and
for their evaluation (``flow_tracking.evaluate_flow_profiles``: feedback alone and the
generalising feedforward, each one anticipation trial, then 3 trials averaged).

One line per row: the flow RMSE against the profile's amplitude and the overshoot from the
sensor's readings, the position RMSE, and at every sample (the characteristic's estimate
at the measured opening and pressure) the flow RMSE, the overshoot, and the overshoot
averaged over one dither period. The dither moves the poppet at 400 Hz against stick-slip
friction; what it costs in ripple and what it buys against friction both show here.
"""

import argparse
import copy
import time

from poppet_valve_ros.controllers.dither import Dither
from poppet_valve_ros.experiment import any_reference
from poppet_valve_ros.experiment.flow_tracking import BUILTIN_FLOW_PROFILES
from poppet_valve_ros.experiment.flow_tracking import evaluate_flow_profiles
from poppet_valve_ros.experiment.flow_tracking import identify_on
from poppet_valve_ros.experiment.flow_tracking import learn_profiles
from poppet_valve_ros.experiment.offline import ExperimentConfig
from poppet_valve_ros.experiment.offline import learn_table
from poppet_valve_ros.experiment.offline import OfflineBench


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument('--seed', type=int, default=1)
    parser.add_argument('--amplitudes', type=float, nargs='+', default=[0.04, 0.02, 0.01],
                        metavar='A', help='dither amplitudes of the profiles [A]')
    parser.add_argument('--pressures', type=float, nargs='+', default=[0.05, 0.15, 0.3],
                        metavar='MPA', help='pressures of the profiles [MPa]')
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    config = ExperimentConfig(seed=args.seed)
    bench = OfflineBench(config)
    _, _, records = learn_table(bench, config)
    trainer, _ = any_reference.learn_general_locally(
        bench, any_reference.learned_trials(records, config), config)
    characteristic, air_force, _ = identify_on(bench, config)
    learned = copy.deepcopy((bench, trainer))       # every amplitude from the same state
    for amplitude in args.amplitudes:
        bench, trainer = copy.deepcopy(learned)
        bench.loop.dither = Dither(amplitude, bench.loop.dither.frequency_hz,
                                   config.sample_rate_hz)
        learn_profiles(bench, BUILTIN_FLOW_PROFILES, characteristic, air_force, trainer,
                       config)
        rows = evaluate_flow_profiles(bench, BUILTIN_FLOW_PROFILES, characteristic, config,
                                      pressures_mpa=tuple(args.pressures),
                                      air_force=air_force)
        for row in rows:
            print(f'dither {amplitude:.3f} A {row["reference"]:<16} {row["dp_init_mpa"]:.2f} '
                  f'MPa {row["ff"]:<8} readings: RMSE {row["rmse_rel"]:.4f} overshoot '
                  f'{100 * row["overshoot_rel"]:.1f} %; position RMSE '
                  f'{1e3 * row["rmse_mm"]:.1f} um; every sample: RMSE '
                  f'{row["rmse_rel_estimated"]:.4f} overshoot '
                  f'{100 * row["overshoot_rel_estimated"]:.1f} %, over a dither period '
                  f'{100 * row["overshoot_rel_period"]:.1f} %', flush=True)
    print(f'{time.perf_counter() - t0:.0f} s')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
