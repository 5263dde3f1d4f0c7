"""
Speed of the ROS-free core; prints figures, asserts nothing.

Run: ``.venv/bin/python benchmarks/bench_core.py`` (add ``--full`` for the whole offline
reproduction). Figures: one ILC update of a 3,200-sample trial [ms]; one fit of the
generalising feedforward's weights from such a trial, a new reference and the same one
again (the ilc node fits each improved trial) [ms]; its row of a trial, with the basis
built and from the basis built once (what the controller does at a trial's start) [ms];
the simulated
valve alone and valve plus control loop, in samples per second and as a multiple of
real time at 16 kHz; one sample of the control loop alone in a hold waiting to start a
trial, without and with the friction tracker's probe [ns]; the probe of a 0.1 s hold at a
trial's start [ms]; the offline reproduction [s].
"""

import argparse
import time

import numpy as np

from poppet_valve_ros.controllers.control_loop import ControlLoop
from poppet_valve_ros.controllers.friction_tracking import FrictionTracker
from poppet_valve_ros.controllers.ilc import IlcUpdate
from poppet_valve_ros.references import paper_reference
from poppet_valve_ros.valve_model.valve import SimulatedValve

RATE_HZ = 16_000.0


def bench_ilc(repeats=200):
    """Return the median time of one ILC update of a 3,200-sample trial [s]."""
    rng = np.random.default_rng(1)
    ilc = IlcUpdate(RATE_HZ)
    f = rng.normal(0, 0.01, 3200)
    e = rng.normal(0, 1e-5, 3200)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ilc.update(f, e)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def bench_basis_fit(repeats=50):
    """Return the median times of one weight fit [s]: a new reference, the same again."""
    from poppet_valve_ros.controllers.basis_feedforward import BasisFit
    from poppet_valve_ros.controllers.basis_feedforward import ProcessSensitivity
    from poppet_valve_ros.controllers.basis_feedforward import ReferenceBasis
    rng = np.random.default_rng(1)
    ref = paper_reference(RATE_HZ).positions
    f, e = rng.normal(0, 0.01, ref.size), rng.normal(0, 1e-5, ref.size)
    fit = BasisFit(ReferenceBasis(RATE_HZ), ProcessSensitivity(RATE_HZ))
    new, same = [], []
    for k in range(repeats):
        shifted = ref + 1e-9 * (k + 1)          # another reference each time
        t0 = time.perf_counter()
        fit.weights(shifted, f, e)
        t1 = time.perf_counter()
        fit.weights(shifted, f, e)
        new.append(t1 - t0)
        same.append(time.perf_counter() - t1)
    return float(np.median(new)), float(np.median(same))


def bench_general_row(repeats=50):
    """
    Return the median times of the generalising feedforward's row of a trial [s].

    ``(whole, at_start)``: built from the reference (basis and weights, what a loop paid
    at each trial's start when it built the basis there), and from the basis built once
    (:meth:`BasisFeedforward.rows_of`: one product at the trial's start).
    """
    from poppet_valve_ros.controllers.basis_feedforward import BasisFeedforward
    from poppet_valve_ros.controllers.basis_feedforward import ReferenceBasis
    basis = ReferenceBasis(RATE_HZ)
    rng = np.random.default_rng(1)
    general = BasisFeedforward(basis, (1.0e5, 3.0e5), rng.normal(0, 0.1, (2, basis.size)))
    ref = paper_reference(RATE_HZ).positions
    row_at = general.rows_of(ref)
    whole, at_start = [], []
    for k in range(repeats):
        t0 = time.perf_counter()
        general.row(ref, 2.0e5 + k)
        t1 = time.perf_counter()
        row_at(2.0e5 + k)
        whole.append(t1 - t0)
        at_start.append(time.perf_counter() - t1)
    return float(np.median(whole)), float(np.median(at_start))


def bench_valve(seconds=2.0, with_loop=False):
    """Return samples per second of the valve (optionally with the control loop)."""
    ref = paper_reference(RATE_HZ)
    valve = SimulatedValve(seed=1)
    valve.reset(supply_gauge_pa=300_000.0, position_m=ref.start)
    loop = ControlLoop(ref)
    loop.enable()
    loop.auto_repeat = True
    n = int(seconds * RATE_HZ)
    m = valve.step(0.0)
    t0 = time.perf_counter()
    if with_loop:
        for _ in range(n):
            m = valve.step(loop.step(m.position_m, m.upstream_pressure_pa))
    else:
        for k in range(n):
            m = valve.step(0.3 + 0.01 * (k % 40 < 20))
    return n / (time.perf_counter() - t0)


def bench_hold(seconds=2.0, friction=False):
    """
    Return the time of one control-loop sample in a hold that waits to start a trial [s].

    The loop alone, a trial requested and the poppet held 20 um off the reference's start,
    so the hold never settles: every sample runs the whole test for a trial's start (the
    hold time passed, a request, the start sample, the hold's errors on that sample), the
    path a waiting hold takes at every sample; with ``friction`` the friction tracker's
    probe keeps each sample's position and current as well.
    """
    ref = paper_reference(RATE_HZ)
    loop = ControlLoop(ref)
    if friction:
        loop.friction = FrictionTracker(RATE_HZ)
    loop.enable()
    loop.request_trial()
    y, p, i = ref.start + 20e-6, 400_000.0, 0.1
    for _ in range(int(0.2 * RATE_HZ)):               # past the hold time
        loop.step(y, p, i)
    n = int(seconds * RATE_HZ)
    t0 = time.perf_counter()
    for _ in range(n):
        loop.step(y, p, i)
    return (time.perf_counter() - t0) / n


def bench_probe(repeats=200):
    """Return the median time of the friction probe of a 0.1 s hold at 16 kHz [s]."""
    tracker = FrictionTracker(RATE_HZ)
    t = np.arange(int(0.1 * RATE_HZ)) / RATE_HZ
    y = 4e-5 + 2e-6 * np.sin(2 * np.pi * 400.0 * t)
    i = 0.1 + 0.03 * np.sin(2 * np.pi * 400.0 * t) + 0.01 * np.cos(2 * np.pi * 400.0 * t)
    times = []
    for k in range(repeats):
        t0 = time.perf_counter()
        tracker.probe(2.5e5, 4e-5, y, i, 400.0, 0.35 * k)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main():
    """Print the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--full', action='store_true', help='also time the offline run')
    args = parser.parse_args()
    print(f'ILC update, 3,200 samples:          {bench_ilc() * 1e3:8.2f} ms (median)')
    new, same = bench_basis_fit()
    print(f'general FF fit, 3,200 samples:      {new * 1e3:8.2f} ms a new reference, '
          f'{same * 1e3:.2f} ms the same again (median)')
    whole, at_start = bench_general_row()
    print(f'general FF row of a trial:          {whole * 1e3:8.2f} ms with its basis, '
          f'{at_start * 1e3:.3f} ms from the basis built once (median)')
    for with_loop in (False, True):
        rate = bench_valve(with_loop=with_loop)
        name = 'valve + control loop' if with_loop else 'simulated valve alone'
        print(f'{name:<34} {rate:8.0f} samples/s = {rate / RATE_HZ:5.1f} x real time at 16 kHz')
    print(f'control loop alone, waiting hold:   {bench_hold() * 1e9:8.0f} ns a sample, '
          f'{bench_hold(friction=True) * 1e9:.0f} ns with the friction probe')
    print(f'friction probe of a 0.1 s hold:     {bench_probe() * 1e3:8.2f} ms (median)')
    if args.full:
        from poppet_valve_ros.experiment.offline import ExperimentConfig, run_offline

        t0 = time.perf_counter()
        run_offline(ExperimentConfig())
        print(f'offline reproduction (defaults):    {time.perf_counter() - t0:8.1f} s')


if __name__ == '__main__':
    main()
