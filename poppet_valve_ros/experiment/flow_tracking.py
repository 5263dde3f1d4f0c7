"""
Mass-flow tracking: a flow profile [kg/s] followed at whatever pressure the supply has.

A mass-flow reference becomes a poppet position reference through the inverse of the
valve's identified flow characteristic (:class:`~poppet_valve_ros.controllers.
flow_characteristic.FlowCharacteristic`) at the upstream pressure the trial will see, and
the position reference is tracked with the generalising feedforward (any reference, no
learning trial on it). The upstream pressure drops and rings when the valve opens fast
(Fig. 3 (b) of the paper): the first trial of a profile predicts it as the supply's
setpoint, every later one as the pressure the last trial measured, sample by sample, so
the reference opens further exactly where the pressure will sag (anticipated, a trial
ahead, like the ILC itself), and feedback only corrects what is left.

Rows of ``results.json``: ``{"table": "references", "reference": NAME, "dp_init_mpa": P,
"ff": "none" | "general", "rmse_rel": ..., "overshoot_rel": ..., "rmse_mm": ...}``:
``rmse_rel`` the RMS of measured minus profile flow over the trial against the profile's
amplitude, ``overshoot_rel`` the flow's largest excess over the profile's end against the
amplitude (a step up; 0 when it stays below), ``rmse_mm`` the position tracking of the
position reference the profile became.
"""

import numpy as np

from poppet_valve_ros.controllers.basis_feedforward import BasisFeedforward
from poppet_valve_ros.controllers.basis_feedforward import BasisFit
from poppet_valve_ros.controllers.basis_feedforward import ProcessSensitivity
from poppet_valve_ros.controllers.pid import PidGains
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.references import ramp
from poppet_valve_ros.references import Reference
from poppet_valve_ros.references import smooth_step

MPA = 1.0e6

#: Built-in mass-flow profiles [kg/s]: a step and a ramp, from a small flow (the poppet just
#: off its seat) to 0.8 g/s, what the valve passes from 0.05 MPa up (0.96 g/s wide open
#: there, 2.9 g/s at 0.30 MPa).
BUILTIN_FLOW_PROFILES = (
    {'name': 'flow_step_0.8gs', 'type': 'flow_step', 'start': 0.1e-3, 'end': 0.8e-3,
     'rise_time': 8.0e-3, 'delay': 0.02, 'duration': 0.2},
    {'name': 'flow_ramp_0.8gs', 'type': 'flow_ramp', 'start': 0.1e-3, 'end': 0.8e-3,
     'ramp_time': 0.03, 'delay': 0.02, 'duration': 0.2},
)
#: Pressures of the mass-flow evaluation [MPa].
FLOW_PRESSURES_MPA = (0.05, 0.10, 0.15, 0.20, 0.25, 0.30)


def flow_profile(spec, sample_rate_hz):
    """
    Return the mass flow per sample [kg/s] of a profile entry (``flow_step``, ``flow_ramp``).

    The keys are those of :func:`~poppet_valve_ros.references.smooth_step` and
    :func:`~poppet_valve_ros.references.ramp`, ``start`` and ``end`` in kg/s.
    """
    spec = dict(spec)
    spec.pop('name', None)
    kind = spec.pop('type', None)
    builders = {'flow_step': smooth_step, 'flow_ramp': ramp}
    if kind not in builders:
        raise ValveConfigError(f'unknown mass-flow profile type {kind!r}; known: '
                               f'{sorted(builders)}')
    if not all(0.0 <= float(spec.get(k, 0.0)) < 0.1 for k in ('start', 'end')):
        raise ValveConfigError(f'a mass-flow profile runs within [0, 0.1) kg/s, got '
                               f'{spec.get("start")!r} to {spec.get("end")!r}')
    try:
        return builders[kind](sample_rate_hz=sample_rate_hz, **spec).positions
    except TypeError as exc:
        raise ValveConfigError(f'unknown or missing keys for {kind!r}: {exc}') from exc


def position_reference(name, flow_kg_s, upstream_pressure_pa, characteristic,
                       sample_rate_hz):
    """
    Return the position reference of a flow profile at a predicted upstream pressure.

    ``upstream_pressure_pa`` is a value or a trace per sample [Pa] (absolute).
    """
    positions = characteristic.opening(flow_kg_s, upstream_pressure_pa)
    return Reference(name, np.asarray(positions, dtype=float), sample_rate_hz)


def flow_errors(measured_kg_s, profile_kg_s):
    """Return ``(rmse_rel, overshoot_rel)`` of a measured flow against its profile [1]."""
    measured, profile = np.asarray(measured_kg_s), np.asarray(profile_kg_s)
    start, end = float(profile[0]), float(profile[-1])
    amplitude = abs(end - start) or 1.0
    rmse_rel = float(np.sqrt(np.mean((measured - profile) ** 2)) / amplitude)
    excess = (np.max(measured) - end) if end >= start else (end - np.min(measured))
    return rmse_rel, float(max(excess, 0.0) / amplitude)


def evaluate_flow_profiles(bench, specs, characteristic, config, pressures_mpa=None,
                           anticipation_trials=1, refine=False, progress=None, rows=None):
    """
    Track every profile at every pressure: feedback alone and the generalising feedforward.

    At each pressure the profile's position reference is first made for the supply's
    setpoint and run with the generalising feedforward; ``anticipation_trials`` times the
    reference is made again from the upstream pressure that trial measured (counted as
    ``anticipation_trials`` in the rows). With ``refine`` each of those trials also refits
    the weights of the feedforward at that pressure, for that profile alone
    (:meth:`BasisFit.weights`, basis-function ILC). The reference then made is run with
    feedback alone (``ff: none``) and with the generalising feedforward (``ff: general``).

    The bench takes ``set_supply``, ``set_reference``, ``run_trial(feedforward=...)`` and
    gives ``last_mass_flow`` (the flow sensor per sample of the last trial) and
    ``ambient_pressure_pa``. Returns the rows (filled into ``rows`` when given).
    """
    rows = [] if rows is None else rows
    rate = config.sample_rate_hz
    ambient = config.params.supply.ambient_pressure
    general = bench.general
    fit = BasisFit(general.basis, ProcessSensitivity(rate, PidGains(), general.basis.plant))
    for p_mpa in (FLOW_PRESSURES_MPA if pressures_mpa is None else pressures_mpa):
        bench.set_supply(p_mpa * MPA)
        for spec in specs:
            profile = flow_profile(spec, rate)
            predicted = ambient + p_mpa * MPA
            local = BasisFeedforward(general.basis, (p_mpa * MPA,),
                                     general.weights_at(p_mpa * MPA)[None, :],
                                     general.current_limit)
            bench.general = local
            for _ in range(anticipation_trials):
                ref = position_reference(spec['name'], profile, predicted, characteristic,
                                         rate)
                bench.set_reference(ref, spec)
                record = bench.run_trial(feedforward='general')
                predicted = record.upstream_pressure.copy()
                if refine and record.is_valid:
                    bench.general = local = local.with_weights(0, fit.weights(
                        record.reference, record.feedforward, record.error))
            ref = position_reference(spec['name'], profile, predicted, characteristic, rate)
            bench.set_reference(ref, spec)
            for ff, feedforward in (('none', np.zeros(len(ref))), ('general', 'general')):
                record = bench.run_trial(feedforward=feedforward)
                rmse_rel, overshoot = flow_errors(bench.last_mass_flow, profile)
                rows.append({'table': 'references', 'reference': spec['name'],
                             'dp_init_mpa': p_mpa, 'ff': ff, 'rmse_rel': rmse_rel,
                             'overshoot_rel': overshoot, 'rmse_mm': record.rmse_mm,
                             'anticipation_trials': anticipation_trials})
                if progress:
                    progress(f'flow {spec["name"]} {p_mpa:.3f} MPa {ff}', 0, rmse_rel, None)
    bench.general = general
    return rows


def main(argv=None):
    """
    Learn the table offline, identify the flow characteristic, track the built-in profiles.

    ``python -m poppet_valve_ros.experiment.flow_tracking [--seed N] [--anticipation K]
    [--refine]``: prints the identification and one line per row (about 100 s).
    """
    import argparse
    import time

    from poppet_valve_ros.controllers.flow_characteristic import FlowCharacteristic
    from poppet_valve_ros.controllers.flow_characteristic import identify
    from poppet_valve_ros.experiment import any_reference
    from poppet_valve_ros.experiment.offline import ExperimentConfig
    from poppet_valve_ros.experiment.offline import learn_table
    from poppet_valve_ros.experiment.offline import OfflineBench

    parser = argparse.ArgumentParser(description=main.__doc__.strip().splitlines()[0])
    parser.add_argument('--seed', type=int, default=3)
    parser.add_argument('--anticipation', type=int, default=1,
                        help='trials that predict the upstream pressure (default 1)')
    parser.add_argument('--refine', action='store_true',
                        help='refit the feedforward weights on each anticipation trial')
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    config = ExperimentConfig(seed=args.seed)
    bench = OfflineBench(config)
    _, _, records = learn_table(bench, config)
    bench.general = any_reference.fit_general(any_reference.learned_trials(records, config),
                                              config)
    samples = identify(bench, FLOW_PRESSURES_MPA)
    characteristic, rms_rel = FlowCharacteristic.fit(
        samples.position_m, samples.upstream_pressure_pa, samples.mass_flow_kg_s)
    print(f'flow characteristic: {samples.trials} trials, {samples.position_m.size} steady '
          f'plateaus ({samples.unsteady} left out), RMS {100 * rms_rel:.2f} %, '
          f'b {characteristic.critical_ratio:.2f}')
    rows = evaluate_flow_profiles(bench, BUILTIN_FLOW_PROFILES, characteristic, config,
                                  anticipation_trials=args.anticipation, refine=args.refine)
    for row in rows:
        print(f'{row["reference"]:<16} {row["dp_init_mpa"]:.2f} MPa {row["ff"]:<8} rmse_rel '
              f'{row["rmse_rel"]:.4f} overshoot {row["overshoot_rel"]:.4f} position RMSE '
              f'{row["rmse_mm"]:.4f} mm')
    print(f'{time.perf_counter() - t0:.0f} s')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
