"""
Study of the mass flow's errors with the simulated rig's true flow beside them; prints figures.

Run: ``.venv/bin/python benchmarks/study_flow_truth.py [--seed 1] [--pressures 0.2 0.3]
[--trials 3] [--learning-trials 3] [--row-trials 0] [--quiet | --no-drifts |
--no-noise]``. It learns as ``python -m
poppet_valve_ros.experiment.flow_tracking`` does (the table, the generalising
feedforward, the flow characteristic and the air force, the learning on the profiles and,
with ``--row-trials``, each profile's own rows), then runs each built-in profile at each
pressure: with feedback alone, then with the generalising feedforward, each one
anticipation trial, then ``--trials``. ``--quiet`` runs a rig without its slow drifts
(supply regulator, friction) and without sensor noise: what is left from trial to trial is
then the loop's own doing. ``--no-drifts`` and ``--no-noise`` take away one of the two.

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
position error makes of it), with the position error there (reference minus position:
negative where the poppet is above its reference) [um].

``dither mean`` is the overshoot of the true flow and of the estimate averaged over one
period of the loop's dither (400 Hz; centred): the dither moves the poppet by some
micrometres at its frequency, far above the loop's and the supply line's, and its ripple
averages out over its period; what is left is the flow's own response.

After the trials of a profile at a pressure, one line sums them up: the flow RMSE's cut
below feedback alone and the largest overshoot with the feedforward, by the readings, at
every sample and averaged over the dither period, and the position error's spread from
trial to trial (the largest standard deviation over the trials at any sample, against the
largest mean error): a spread far below the error says the error repeats, which a
learning method can take out.
"""

import argparse
import dataclasses
import time

import numpy as np

from poppet_valve_ros.controllers.flow_reference import flow_profile
from poppet_valve_ros.controllers.flow_reference import period_mean
from poppet_valve_ros.controllers.flow_reference import zero_phase_low_pass
from poppet_valve_ros.experiment.flow_tracking import BUILTIN_FLOW_PROFILES
from poppet_valve_ros.experiment.flow_tracking import ESTIMATE_CUTOFF_HZ
from poppet_valve_ros.experiment.flow_tracking import estimated_flow_errors
from poppet_valve_ros.experiment.flow_tracking import flow_errors
from poppet_valve_ros.experiment.flow_tracking import MPA
from poppet_valve_ros.experiment.flow_tracking import prepare
from poppet_valve_ros.experiment.offline import ExperimentConfig
from poppet_valve_ros.valve_model.params import ValveParams
from poppet_valve_ros.valve_model.params import VariationParams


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


def quiet_params(drifts=True, noise=True):
    """Return the rig's parameters without its slow drifts, its sensor noise, or both."""
    params = ValveParams()
    if noise:
        params = dataclasses.replace(params, sensors=dataclasses.replace(
            params.sensors, position_noise=0.0, pressure_noise=0.0, current_noise=0.0,
            flow_noise=0.0))
    if drifts:
        params = dataclasses.replace(params, variation=VariationParams(
            supply_drift=0.0, friction_drift=0.0))
    return params


def run_mode(bench, characteristic, profile, truth, feedforward, trials, rate):
    """Run an anticipation trial and ``trials`` more in a mode; return their figures."""
    bench.run_trial(feedforward=feedforward)          # anticipation
    dither_hz = bench.loop.dither.frequency_hz
    out = []
    for _ in range(trials):
        truth.trace = np.full(profile.size, np.nan)
        record = bench.run_trial(feedforward=feedforward)
        estimate = characteristic.mass_flow(record.position, record.upstream_pressure)
        out.append({
            'record': record,
            'true': flow_errors(truth.trace, profile)[1],
            'true_mean': flow_errors(period_mean(truth.trace, rate, dither_hz), profile)[1],
            'every': estimated_flow_errors(characteristic, record, profile),
            'mean': flow_errors(period_mean(estimate, rate, dither_hz), profile),
            'readings': flow_errors(bench.last_mass_flow, profile)})
    return out


def summary_line(none, general, rate):
    """Return the cut below feedback alone, the overshoot and the error's spread [text]."""
    parts = []
    for key in ('readings', 'every', 'mean'):
        fb = np.mean([t[key][0] for t in none])
        ff = np.mean([t[key][0] for t in general])
        parts.append(f'{key} cut {100 * (1 - ff / fb):3.0f} % over '
                     f'{100 * max(t[key][1] for t in general):4.1f} %')
    errors = np.array([zero_phase_low_pass(t['record'].error, rate, ESTIMATE_CUTOFF_HZ)
                       for t in general])
    spread = float(np.max(np.std(errors, axis=0))) if len(general) > 1 else float('nan')
    largest = float(np.max(np.abs(np.mean(errors, axis=0))))
    return ('; '.join(parts) + f'; position error: largest mean {1e6 * largest:.2f} um, '
            f'largest spread over trials {1e6 * spread:.2f} um')


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument('--seed', type=int, default=1)
    parser.add_argument('--pressures', type=float, nargs='+', default=(0.2, 0.3),
                        metavar='MPA')
    parser.add_argument('--trials', type=int, default=3)
    parser.add_argument('--learning-trials', type=int,
                        default=ExperimentConfig.flow_learning_trials)
    parser.add_argument('--row-trials', type=int, default=0)
    parser.add_argument('--quiet', action='store_true',
                        help='a rig without slow drifts and without sensor noise')
    parser.add_argument('--no-drifts', action='store_true',
                        help='a rig without slow drifts (its sensors as they are)')
    parser.add_argument('--no-noise', action='store_true',
                        help='a rig without sensor noise (its drifts as they are)')
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    drifts, noise = args.quiet or args.no_drifts, args.quiet or args.no_noise
    config = ExperimentConfig(seed=args.seed, flow_learning_trials=args.learning_trials,
                              flow_row_trials=args.row_trials,
                              params=quiet_params(drifts, noise) if drifts or noise
                              else ValveParams())
    bench, characteristic, air_force = prepare(config, print)
    truth = keep_true_flow(bench)
    rate = config.sample_rate_hz
    for p_mpa in args.pressures:
        bench.set_supply(p_mpa * MPA)
        for spec in BUILTIN_FLOW_PROFILES:
            profile = flow_profile(spec, rate)
            bench.set_flow_profile(spec, characteristic, air_force,
                                   config.stiffness_compensation, config.pressure_feedforward)
            none = run_mode(bench, characteristic, profile, truth, 'none', args.trials,
                            rate)
            general = run_mode(bench, characteristic, profile, truth, 'general',
                               args.trials, rate)
            for j, trial in enumerate(general):
                record = trial['record']
                k, ref_part, track_part, error = split_at_peak(characteristic, record,
                                                               profile, rate)
                print(f'{spec["name"]:<16} {p_mpa:.3f} MPa trial {j}: overshoot true '
                      f'{100 * trial["true"]:5.1f} %, every sample '
                      f'{100 * trial["every"][1]:5.1f} %, readings '
                      f'{100 * trial["readings"][1]:5.1f} %, dither mean true '
                      f'{100 * trial["true_mean"]:5.1f} % estimate '
                      f'{100 * trial["mean"][1]:5.1f} %; at the peak ({1e3 * k / rate:5.1f}'
                      f' ms) reference {100 * ref_part:5.1f} %, tracking '
                      f'{100 * track_part:5.1f} %, position error {1e6 * error:5.2f} um; '
                      f'position RMSE {1e3 * record.rmse_mm:.2f} um', flush=True)
            print(f'{spec["name"]:<16} {p_mpa:.3f} MPa: ' + summary_line(none, general, rate),
                  flush=True)
    print(f'{time.perf_counter() - t0:.0f} s')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
