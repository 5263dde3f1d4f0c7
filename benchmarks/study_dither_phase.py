"""
Study of the dither's phase at a trial's start: a learned row, trial after trial; prints figures.

Run: ``.venv/bin/python benchmarks/study_dither_phase.py [--seed 1] [--pressure 0.3]
[--trials 12] [--row-trials 6] [--drifts]``. Twice, with the loop's
``dither_synchronised`` off and on for all of it: it learns as ``python -m
poppet_valve_ros.experiment.flow_tracking --row-trials N`` does (the table, the
generalising feedforward, the identification, the learning on the profiles and each
profile's own rows), then runs ``--trials`` trials of the built-in flow ramp at
``--pressure`` [MPa] with the generalising feedforward and the rows as learned, nothing
learned any more. The emulated rig's supply and friction drifts are off unless
``--drifts``, so that between those trials only the dither's phase at the trial's start can
change (off: it moves by a sample's share of the dither period every trial; on: it stays).

One line per setting: the position RMSE of each trial [um] and the flow's overshoot at
every sample of each (the characteristic's estimate at the measured opening and pressure,
against the step's amplitude [%]).
"""

import argparse
import dataclasses
import time

from poppet_valve_ros.experiment.flow_tracking import BUILTIN_FLOW_PROFILES
from poppet_valve_ros.experiment.flow_tracking import estimated_flow_errors
from poppet_valve_ros.experiment.flow_tracking import flow_profile
from poppet_valve_ros.experiment.flow_tracking import MPA
from poppet_valve_ros.experiment.flow_tracking import prepare
from poppet_valve_ros.experiment.offline import ExperimentConfig


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument('--seed', type=int, default=1)
    parser.add_argument('--pressure', type=float, default=0.3, metavar='MPA',
                        help='supply pressure of the trials [MPa]')
    parser.add_argument('--trials', type=int, default=12, help='trials after the learning')
    parser.add_argument('--row-trials', type=int, default=6,
                        help="trials of each profile at every table pressure that learn its "
                        "own rows (default %(default)s)")
    parser.add_argument('--drifts', action='store_true',
                        help="keep the emulated rig's supply and friction drifts")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    config = ExperimentConfig(seed=args.seed, flow_row_trials=args.row_trials)
    if not args.drifts:
        variation = dataclasses.replace(config.params.variation, supply_drift=0.0,
                                        friction_drift=0.0)
        config = dataclasses.replace(config, params=dataclasses.replace(
            config.params, variation=variation))
    spec = BUILTIN_FLOW_PROFILES[1]
    profile = flow_profile(spec, config.sample_rate_hz)
    lines = []
    for synchronised in (False, True):
        bench, characteristic, air_force = prepare(config, synchronised=synchronised)
        bench.set_supply(args.pressure * MPA)
        bench.set_flow_profile(spec, characteristic, air_force, config.stiffness_compensation,
                               config.pressure_feedforward, config.pressure_fade_pa)
        rmse_um, overshoot = [], []
        for _ in range(args.trials):
            record = bench.run_trial(feedforward='general')
            rmse_um.append(1e3 * record.rmse_mm)
            overshoot.append(100.0 * estimated_flow_errors(characteristic, record, profile)[1])
        lines.append(f'dither_synchronised {synchronised}: {spec["name"]} at '
                     f'{args.pressure:.2f} MPa, position RMSE '
                     + ' '.join(f'{v:.2f}' for v in rmse_um) + ' um; overshoot at every '
                     'sample ' + ' '.join(f'{v:.1f}' for v in overshoot) + ' %')
    for line in lines:
        print(line)
    print(f'{time.perf_counter() - t0:.0f} s')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
