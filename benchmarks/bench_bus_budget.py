"""
Bus load of the valve's protocol, measured from the frames a run puts on the bus.

Two measurements, both over python-can's ``virtual`` interface with a tap bus that sees
every frame, each frame's exact length on the wire computed from its bits (stuffing
included, :func:`poppet_valve_ros.can_codec.bus_budget.classic_frame_bits`):

1. Host loop: the firmware emulator in lockstep with the echo host (``--ticks`` ticks at
   ``--rate``, a sine current). Per tick: the frames and bits of VALVE_STATE,
   VALVE_PRESSURE and VALVE_COMMAND, against the calculator's worst case; from them the
   highest host-loop rate of one valve at each bit rate (periodic frames at their DBC
   cycle times, as the calculator counts them).
2. Valve loop: one download and one upload of a trial of ``--samples`` samples, in the
   block layout of :func:`~poppet_valve_ros.can_codec.bus_budget.valve_loop_transfers`,
   sent through the can-isotp package (the ISO 15765-2 implementation a valve-loop mode
   would use) and counted on the tap: frames and bus time at 1 Mbit/s against the
   calculator.

Run::

    .venv/bin/python benchmarks/bench_bus_budget.py [--ticks 4000] [--json PATH]

``--json doc/data/bus_budget.json`` writes the figures that ``doc/generate.py`` tabulates in
``doc/protocol.md``.
"""

import argparse
import json
import random
import statistics
import time

import can
from poppet_valve_ros.can_codec import bus_budget
from poppet_valve_ros.can_codec import ValveProtocol
from poppet_valve_ros.testing.echo_host import emulated_valve
from poppet_valve_ros.testing.echo_host import sine_policy

#: Time a lockstep run or a transfer gets before the benchmark gives up [s].
TIMEOUT = 300.0
#: Base identifiers of the per-tick frames (DBC), for a valve of node id 1.
TICK_IDS = {0x181: 'VALVE_STATE', 0x201: 'VALVE_COMMAND', 0x281: 'VALVE_PRESSURE'}


def _drain(tap):
    frames = []
    while True:
        msg = tap.recv(timeout=0)
        if msg is None:
            return frames
        frames.append(msg)


def measure_host_loop(ticks, rate_hz):
    """
    Count the bits of the per-tick frames of a lockstep run.

    Parameters
    ----------
    ticks : int
        Lockstep ticks to run.
    rate_hz : float
        Simulated tick rate [Hz].

    Returns
    -------
    dict
        Per frame name: count, mean and largest bits; per tick: mean and largest bits.

    """
    channel = 'bench_bus_budget_loop'
    with emulated_valve(channel, rate_hz) as (host, _):
        tap = can.Bus(interface='virtual', channel=channel)   # sees the frames from here on
        protocol = ValveProtocol(node_id=1)
        bits = {name: [] for name in TICK_IDS.values()}
        per_tick = {}
        done = 0
        while done < ticks:
            step = min(500, ticks - done)
            host.run_lockstep(step, sine_policy(0), timeout=TIMEOUT)
            done += step
            for msg in _drain(tap):
                name = TICK_IDS.get(msg.arbitration_id)
                if name is None:
                    continue                           # heartbeats, supply frames
                frame_bits = bus_budget.classic_frame_bits(msg.arbitration_id, msg.data)
                bits[name].append(frame_bits)
                tick = protocol.decode(msg.arbitration_id, msg.data).tick
                per_tick[tick] = per_tick.get(tick, 0) + frame_bits
        tap.shutdown()
    # A tick is complete when all three of its frames were seen (the first and last may
    # straddle a drain).
    full = sum(sorted(max(v) for v in bits.values()))
    complete = [v for v in per_tick.values() if v >= 3 * 47 + 8 * 22 and v <= full]
    return {
        'ticks': ticks,
        'frames': {name: {'count': len(v), 'mean_bits': statistics.fmean(v),
                          'max_bits': max(v)} for name, v in bits.items() if v},
        'tick_mean_bits': statistics.fmean(complete),
        'tick_max_bits': max(complete),
    }


def measure_transfer(length, block_size=0):
    """
    Send one ISO-TP message through can-isotp and count what it put on the bus.

    Parameters
    ----------
    length : int
        Message length [byte].
    block_size : int, optional
        Receiver block size.

    Returns
    -------
    dict
        Frames, exact bits, and the wall time of the transfer on the virtual bus.

    """
    import isotp
    channel = 'bench_bus_budget_isotp_%d' % length
    buses = [can.Bus(interface='virtual', channel=channel) for _ in range(3)]
    params = {'blocksize': block_size, 'stmin': 0, 'tx_data_length': 8,
              'tx_data_min_length': 8, 'tx_padding': 0xCC, 'max_frame_size': 1 << 20,
              'rx_flowcontrol_timeout': 5000, 'rx_consecutive_frame_timeout': 5000}
    sender = isotp.CanStack(buses[0], address=isotp.Address(
        isotp.AddressingMode.Normal_11bits, txid=0x601, rxid=0x581), params=params)
    receiver = isotp.CanStack(buses[1], address=isotp.Address(
        isotp.AddressingMode.Normal_11bits, txid=0x581, rxid=0x601), params=params)
    payload = bytes(random.Random(length).randrange(256) for _ in range(length))
    try:
        sender.start()
        receiver.start()
        start = time.perf_counter()
        sender.send(payload)
        received = receiver.recv(block=True, timeout=TIMEOUT)
        elapsed = time.perf_counter() - start
    finally:
        sender.stop()
        receiver.stop()
    frames = _drain(buses[2])
    for bus in buses:
        bus.shutdown()
    if received != payload:
        raise RuntimeError('the ISO-TP transfer of %d bytes did not arrive intact' % length)
    return {'length': length, 'frames': len(frames),
            'bits': sum(bus_budget.classic_frame_bits(f.arbitration_id, f.data)
                        for f in frames),
            'wall_s': elapsed}


def main(argv=None):
    """Print the figures for ``argv`` (without the program name); return 0."""
    parser = argparse.ArgumentParser(description='bus load of the valve protocol')
    parser.add_argument('--ticks', type=int, default=4000, help='lockstep ticks')
    parser.add_argument('--rate', type=float, default=16_000.0, help='tick rate [Hz]')
    parser.add_argument('--samples', type=int, default=3200,
                        help='samples of a valve-loop trial')
    parser.add_argument('--json', help='also write the figures to this JSON file')
    args = parser.parse_args(argv)

    loop = measure_host_loop(args.ticks, args.rate)
    worst = {item.name: bus_budget.classic_frame_bits_worst(item.length)
             for item in bus_budget.valve_traffic() if item.period_s is None}
    print('host loop, %d lockstep ticks (emulator + echo host, virtual bus):' % args.ticks)
    for name, figures in loop['frames'].items():
        print('  %-15s %6d frames, %6.1f bits mean, %3d max (worst case %d)'
              % (name, figures['count'], figures['mean_bits'], figures['max_bits'],
                 worst[name]))
    calculated = sum(worst.values())
    print('  one tick: %.1f bits mean, %d max; calculator (worst case) %d'
          % (loop['tick_mean_bits'], loop['tick_max_bits'], calculated))
    rates = {}
    for bitrate in bus_budget.CLASSIC_BITRATES:
        budget = bus_budget.host_loop_budget(1, bitrate)
        measured = (1.0 - budget.periodic_load) * bitrate / loop['tick_mean_bits']
        rates[str(bitrate)] = {'measured_hz': measured, 'calculated_hz': budget.max_rate_hz}
        print('  highest rate of one valve at %7d bit/s: %5.0f Hz from the measured bits, '
              '%5.0f Hz worst case' % (bitrate, measured, budget.max_rate_hz))
    loop['rates'] = rates

    transfers = []
    for planned in bus_budget.valve_loop_transfers(args.samples):
        measured = measure_transfer(planned.length)
        measured.update(name=planned.name, calculated_frames=planned.frames,
                        calculated_bits=planned.bits)
        transfers.append(measured)
        print('valve loop, %s: %d bytes in %d frames (calculator %d), %d bits = %.3f s at '
              '1 Mbit/s (calculator, worst case, %.3f s); can-isotp took %.2f s of wall time'
              % (planned.name, planned.length, measured['frames'], planned.frames,
                 measured['bits'], measured['bits'] / 1e6, planned.seconds(1e6),
                 measured['wall_s']))
    if args.json:
        with open(args.json, 'w', encoding='utf-8') as stream:
            json.dump({'host_loop': loop, 'transfers': transfers, 'samples': args.samples,
                       'rate_hz': args.rate}, stream, indent=1)
            stream.write('\n')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
