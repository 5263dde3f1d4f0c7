"""
Benchmark of the firmware emulator: lockstep ticks per second with a minimal echo host.

In one process over python-can's ``virtual`` interface: the emulator in a thread, the
:class:`~poppet_valve_ros.testing.echo_host.EchoHost` in the main thread answering every
state. Also times the pieces of one tick in isolation (physics step, encoding, decoding)
to show where the time goes. Run::

    .venv/bin/python benchmarks/bench_valve_sim.py [--ticks 5000] [--rate 16000]
"""

import argparse
import time

import can
from poppet_valve_ros.can_codec import FrameDecodeError
from poppet_valve_ros.can_codec import ValveMode
from poppet_valve_ros.can_codec import ValveProtocol
from poppet_valve_ros.firmware.emulator import FirmwareConfig
from poppet_valve_ros.firmware.emulator import ValveFirmware
from poppet_valve_ros.testing.echo_host import emulated_valve
from poppet_valve_ros.testing.echo_host import sine_policy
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
    return pieces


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
