"""
Benchmark of the firmware emulator: lockstep ticks per second with a minimal echo host.

In one process over python-can's ``virtual`` interface: the emulator in a thread, the
:class:`~poppet_valve_ros.testing.echo_host.EchoHost` in the main thread answering every
state. Also times the pieces of one tick in isolation (physics step, encoding, decoding,
the valve's own loop over one program) to show where the time goes. Run::

    .venv/bin/python benchmarks/bench_valve_sim.py [--ticks 5000] [--rate 16000]
"""

import argparse
import time

import can
import numpy as np
from poppet_valve_ros.can_codec import FrameDecodeError
from poppet_valve_ros.can_codec import ValveMode
from poppet_valve_ros.can_codec import ValveProtocol
from poppet_valve_ros.controllers.pid import PidGains
from poppet_valve_ros.firmware.emulator import FirmwareConfig
from poppet_valve_ros.firmware.emulator import ValveFirmware
from poppet_valve_ros.firmware.valve_loop import FirmwareLoop
from poppet_valve_ros.references import paper_reference
from poppet_valve_ros.testing.echo_host import emulated_valve
from poppet_valve_ros.testing.echo_host import sine_policy
from poppet_valve_ros.valve_loop.records import program_for
from poppet_valve_ros.valve_model.params import ValveParams
from poppet_valve_ros.valve_model.valve import SimulatedValve


def _per_call_us(function, repeat):
    start = time.perf_counter()
    for index in range(repeat):
        function(index)
    return 1e6 * (time.perf_counter() - start) / repeat


def bench_pieces(rate_hz, repeat=5000):
    """
    Time the pieces of one lockstep tick in isolation.

    Parameters
    ----------
    rate_hz : float
        Simulated tick rate [Hz].
    repeat : int, optional
        Calls per piece.

    Returns
    -------
    dict of str to float
        Microseconds per call of each piece.

    """
    valve = SimulatedValve(sample_rate_hz=rate_hz, seed=1)
    protocol = ValveProtocol(1)
    peer = ValveProtocol(1)
    commands = [peer.encode_command(0.01, ValveMode.ENABLE, i % 65536)[1] for i in range(repeat)]
    command_id = peer.arbitration_id('VALVE_COMMAND')

    def receive(index):
        try:
            protocol.receive(command_id, commands[index], float(index))
        except FrameDecodeError:   # the first is INITIAL
            pass

    pieces = {
        'physics step': _per_call_us(lambda i: valve.step(0.01), repeat),
        'encode state + pressure': _per_call_us(
            lambda i: (protocol.encode_state(1e-4, 0.01, i % 65536),
                       protocol.encode_pressure(2e5, i % 65536)), repeat),
        'receive command (decode + E2E)': _per_call_us(receive, repeat),
    }
    pieces.update(bench_valve_tick(rate_hz, repeat))
    pieces['valve loop step, one program'] = bench_firmware_loop(rate_hz)
    return pieces


def bench_firmware_loop(rate_hz, repeats=15):
    """
    Time the valve's own loop (``FirmwareLoop.step``) over one program of the paper's trial.

    The inputs (position, pressure, coil current of each tick) are those of one run closed
    on the simulated valve at 0.15 MPa, from the program's start through its settle, hold
    (the friction probe keeping each sample) and trial to its log; each repeat replays them
    into a fresh loop with the program loaded, so only the loop's own work is timed.

    Returns
    -------
    float
        Median microseconds per tick over ``repeats`` replays.

    """
    reference = paper_reference(rate_hz)
    params = ValveParams()
    program = program_for(1, 5, reference, np.zeros(len(reference)), 0.15e6, PidGains(), 2.0)

    def started():
        loop = FirmwareLoop(rate_hz, 5, params.supply.ambient_pressure, (-2e-4, 5e-3))
        loop.load(program, engaged=True)
        loop.engage()
        loop.start(program.program_id, 5, engaged=True)
        return loop

    valve = SimulatedValve(params, rate_hz, seed=3)
    valve.reset(supply_gauge_pa=0.15e6, position_m=reference.start)
    m, loop, inputs = valve.step(0.0), started(), []
    while loop.finished() is None:
        inputs.append((m.position_m, m.upstream_pressure_pa, m.coil_current_a))
        m = valve.step(loop.step(*inputs[-1]))
    times = []
    for _ in range(repeats):
        loop = started()
        start = time.perf_counter()
        for position, pressure, current in inputs:
            loop.step(position, pressure, current)
        times.append((time.perf_counter() - start) / len(inputs))
    return 1e6 * float(np.median(times))


def bench_valve_tick(rate_hz, repeat=5000):
    """
    Time the valve's own tick (physics, limits, flow sensor) without sending its state.

    Host-loop mode and valve-loop mode with no trial running (a hold or settle between
    trials, where the flow sensor's readings are kept by nobody).

    Returns
    -------
    dict of str to float
        Microseconds per tick of each mode.

    """
    bus = can.Bus(interface='virtual', channel='bench_valve_tick')
    try:
        firmware = ValveFirmware(bus, FirmwareConfig(seed=1, rate_hz=rate_hz))
        figures = {}
        for name, engaged in (('valve tick, host-loop mode', False),
                              ('valve tick, valve loop, no trial', True)):
            firmware.valve_loop_engaged = engaged
            figures[name] = _per_call_us(
                lambda i: firmware._advance(0.0, float(i), send=False), repeat)
        firmware.valve_loop_engaged = False
        return figures
    finally:
        bus.shutdown()


def bench_lockstep(ticks, rate_hz):
    """
    Measure lockstep ticks per second, emulator thread + echo host, virtual bus.

    Parameters
    ----------
    ticks : int
        Ticks to run (after the ENABLE).
    rate_hz : float
        Simulated tick rate [Hz].

    Returns
    -------
    tuple of (float, str)
        Ticks per wall-clock second, and the firmware's final status line.

    """
    with emulated_valve('bench_valve_sim', rate_hz) as (host, firmware):
        start = time.perf_counter()
        trace = host.run_lockstep(ticks, sine_policy(0), timeout=120.0)
        elapsed = time.perf_counter() - start
    return len(trace) / elapsed, firmware.status_line()


def main(argv=None):
    """Print the benchmark figures for ``argv`` (without the program name); return 0."""
    parser = argparse.ArgumentParser(description='lockstep ticks/s of valve_sim')
    parser.add_argument('--ticks', type=int, default=5000)
    parser.add_argument('--rate', type=float, default=16_000.0, help='simulated rate [Hz]')
    args = parser.parse_args(argv)
    for name, us in bench_pieces(args.rate).items():
        print('%-34s %7.1f us' % (name, us))
    rate, status = bench_lockstep(args.ticks, args.rate)
    print('lockstep, emulator thread + echo host, virtual bus: %.0f ticks/s '
          '(%.1f us per tick; %.3f x real time at %g Hz)'
          % (rate, 1e6 / rate, rate / args.rate, args.rate))
    print(status)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
