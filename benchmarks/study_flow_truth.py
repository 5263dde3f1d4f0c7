"""
Study of the mass flow's errors with the simulated rig's true flow beside them; prints figures.

Run: ``.venv/bin/python benchmarks/study_flow_truth.py [--seed 1] [--pressures 0.2 0.3]
[--trials 3] [--learning-trials 3] [--row-trials 0]``. It learns as ``python -m
poppet_valve_ros.experiment.flow_tracking`` does (the table, the generalising
feedforward, the flow characteristic and the air force, the learning on the profiles and,
with ``--row-trials``, each profile's own rows), then runs each built-in profile with the
generalising feedforward at each pressure: one anticipation trial, then ``--trials``.

For each trial it prints the flow's overshoot against the profile's amplitude three ways:

- ``true``: the simulator's flow through the valve at every sample (what the package
  never reads: the rig has only its sensor);
- ``every sample``: the characteristic's estimate at the measured opening and pressure,
  low-passed at 500 Hz without delay (``flow_tracking.estimated_flow_errors``, what the
  evaluation reports);
- ``readings``: the flow sensor's readings, every 10 ms as the host has them;

and, where the estimate peaks, its error split in two (both low-passed the same way):
``reference``, the characteristic at the position reference and the measured pressure
against the profile (what the anticipated pressure got wrong), and ``tracking``, the
characteristic at the measured opening against that at the reference (what the poppet's
position error makes of it), with the position error there [um].
"""

import argparse
import time

import numpy as np

from poppet_valve_ros.controllers.flow_reference import flow_profile
from poppet_valve_ros.controllers.flow_reference import zero_phase_low_pass
from poppet_valve_ros.experiment.flow_tracking import BUILTIN_FLOW_PROFILES
from poppet_valve_ros.experiment.flow_tracking import ESTIMATE_CUTOFF_HZ
from poppet_valve_ros.experiment.flow_tracking import estimated_flow_errors
from poppet_valve_ros.experiment.flow_tracking import flow_errors
from poppet_valve_ros.experiment.flow_tracking import MPA
from poppet_valve_ros.experiment.flow_tracking import prepare
from poppet_valve_ros.experiment.offline import ExperimentConfig


def keep_true_flow(bench):
    """
    Make ``bench`` keep the simulator's flow per trial sample [kg/s]; return the holder.

    The holder's ``trace`` (reset it before a trial to NaN of the trial's length) gets, at
    each sample ``k``, the valve's true flow at the measurement the loop answers there
    (the one the bench reads its sensor's sample ``k`` from), through the bench's
    ``on_sample`` hook.
    """
    class Holder:
        trace = np.zeros(0)

    def keep(k, valve):
        if k < Holder.trace.size:
            Holder.trace[k] = valve.mass_flow_kg_s
    bench.on_sample = keep
    return Holder


def split_at_peak(characteristic, record, profile, rate_hz):
    """Return the estimate's peak sample, its reference and tracking parts [1] and error [m]."""
    amplitude = abs(float(profile[-1] - profile[0])) or 1.0
    p = record.upstream_pressure
    at_reference = characteristic.mass_flow(record.reference, p)
    estimate = characteristic.mass_flow(record.position, p)

    def low(x):
        return zero_phase_low_pass(x, rate_hz, ESTIMATE_CUTOFF_HZ)
    k = int(np.argmax(low(estimate)))
    reference_part = low(at_reference - profile)[k] / amplitude
    tracking_part = low(estimate - at_reference)[k] / amplitude
    return k, reference_part, tracking_part, float(low(record.error)[k])


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument('--seed', type=int, default=1)
    parser.add_argument('--pressures', type=float, nargs='+', default=(0.2, 0.3),
                        metavar='MPA')
    parser.add_argument('--trials', type=int, default=3)
    parser.add_argument('--learning-trials', type=int,
                        default=ExperimentConfig.flow_learning_trials)
    parser.add_argument('--row-trials', type=int, default=0)
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    config = ExperimentConfig(seed=args.seed, flow_learning_trials=args.learning_trials,
                              flow_row_trials=args.row_trials)
    bench, characteristic, air_force = prepare(config, print)
    truth = keep_true_flow(bench)
    rate = config.sample_rate_hz
    for p_mpa in args.pressures:
        bench.set_supply(p_mpa * MPA)
        for spec in BUILTIN_FLOW_PROFILES:
            profile = flow_profile(spec, rate)
            bench.set_flow_profile(spec, characteristic, air_force,
                                   config.stiffness_compensation, config.pressure_feedforward)
            bench.run_trial(feedforward='general')          # anticipation
            for j in range(args.trials):
                truth.trace = np.full(profile.size, np.nan)
                record = bench.run_trial(feedforward='general')
                true_over = flow_errors(truth.trace, profile)[1]
                every_over = estimated_flow_errors(characteristic, record, profile)[1]
                read_over = flow_errors(bench.last_mass_flow, profile)[1]
                k, ref_part, track_part, error = split_at_peak(characteristic, record,
                                                               profile, rate)
                print(f'{spec["name"]:<16} {p_mpa:.3f} MPa trial {j}: overshoot true '
                      f'{100 * true_over:5.1f} %, every sample {100 * every_over:5.1f} %, '
                      f'readings {100 * read_over:5.1f} %; at the peak ({1e3 * k / rate:5.1f}'
                      f' ms) reference {100 * ref_part:5.1f} %, tracking '
                      f'{100 * track_part:5.1f} %, position error {1e6 * error:5.2f} um; '
                      f'position RMSE {1e3 * record.rmse_mm:.2f} um', flush=True)
    print(f'{time.perf_counter() - t0:.0f} s')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
