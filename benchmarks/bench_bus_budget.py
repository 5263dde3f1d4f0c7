"""
Bus load of the valve's protocol, measured from the frames a run puts on the bus.

Two measurements, both over python-can's ``virtual`` interface with a tap bus that sees
every frame, each frame's exact length on the wire computed from its bits (stuffing
included, :func:`poppet_valve_ros.can_codec.bus_budget.classic_frame_bits`):

1. Host loop: the firmware emulator in lockstep with the echo host (``--ticks`` ticks at
   ``--rate``, a sine current). Per tick: the frames and bits of VALVE_STATE,
   VALVE_PRESSURE and VALVE_COMMAND, against the calculator's worst case; from them the
   highest host-loop rate of one valve at each bit rate (periodic frames at their DBC
   cycle times, as the calculator counts them). Then the same with the emulator modelling
   125 and 500 kbit/s (``FirmwareConfig.bus_bitrate``): the ticks per second the bus's bit
   time lets through.
2. Valve loop: ``--trials`` trials of the paper's reference in valve-loop mode, the
   emulated firmware in a thread and the host of
   :class:`~poppet_valve_ros.valve_loop.bench.ValveLoopBench` moving the program down and
   the log up over ISO-TP (can-isotp): the frames and bits of the download, the upload and
   the orders per trial, and the bus time at 1 Mbit/s against
   :func:`~poppet_valve_ros.can_codec.bus_budget.valve_loop_transfers`.

Run::

    .venv/bin/python benchmarks/bench_bus_budget.py [--ticks 4000] [--json PATH]

``--json doc/data/bus_budget.json`` writes the figures that ``doc/generate.py`` tabulates in
``doc/protocol.md``.
"""

import argparse
import json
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


def measure_paced_host_loop(ticks, rate_hz, bitrate):
    """Return the lockstep ticks per second of wall clock with the emulator's bit-time model."""
    with emulated_valve('bench_bus_budget_paced_%d' % bitrate, rate_hz,
                        bus_bitrate=bitrate) as (host, firmware):
        start, bits = time.perf_counter(), firmware.bus_time.bits
        host.run_lockstep(ticks, sine_policy(0), timeout=TIMEOUT)
        elapsed = time.perf_counter() - start
        booked = firmware.bus_time.bits - bits
    return {'bitrate': bitrate, 'ticks': ticks, 'ticks_per_s': ticks / elapsed,
            'bus_load': booked / bitrate / elapsed}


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


#: PCI types of ISO-TP frames (high nibble of the first byte).
_SINGLE, _FIRST, _CONSECUTIVE, _FLOW = 0, 1, 2, 3


def measure_valve_loop(trials):
    """
    Run valve-loop trials (firmware thread and host, virtual bus) and count their frames.

    Each trial: the host has the parked valve settle and hold (a HOLD), sends the program,
    starts it, gets the log (:class:`~poppet_valve_ros.valve_loop.bench.ValveLoopBench`).
    Frames on the two transfer identifiers are split into the download (the program
    segments' first and consecutive frames, the valve's flow control), the upload (the
    log segments', the host's flow control) and the orders and answers (single frames:
    the orders, the valve's answers and acknowledgements of program segments).

    Returns
    -------
    dict
        Per part: frames and exact bits per trial (mean over the trials), bytes; the wall
        time of a trial cycle on the virtual bus.

    """
    from poppet_valve_ros.experiment.offline import ExperimentConfig
    from poppet_valve_ros.valve_loop import blocks
    from poppet_valve_ros.valve_loop.bench import ValveLoopBench
    down_id, up_id = blocks.transfer_ids(1)
    config = ExperimentConfig(table_pressures_mpa=(0.0,), seed=1)
    channel = 'bench_bus_budget_valve_loop'
    parts = {'download': [0, 0], 'upload': [0, 0], 'orders and answers': [0, 0]}
    with ValveLoopBench(config, channel=channel) as bench:
        tap = can.Bus(interface='virtual', channel=channel)
        _drain(tap)
        start = time.perf_counter()
        for _ in range(trials):
            bench.run_trial()
        elapsed = time.perf_counter() - start
        time.sleep(0.05)
        for msg in _drain(tap):
            if msg.arbitration_id not in (down_id, up_id):
                continue
            kind = msg.data[0] >> 4
            if kind == _SINGLE:
                part = 'orders and answers'
            elif (msg.arbitration_id == down_id) == (kind != _FLOW):
                part = 'download'
            else:
                part = 'upload'
            parts[part][0] += 1
            parts[part][1] += bus_budget.classic_frame_bits(msg.arbitration_id, msg.data)
        tap.shutdown()
    samples = len(bench.reference)
    sizes = {name: transfer.length for name, transfer in zip(
        ('download', 'upload'), bus_budget.valve_loop_transfers(samples))}
    return {'trials': trials, 'samples': samples, 'cycle_wall_s': elapsed / trials,
            'parts': {name: {'frames': frames / trials, 'bits': bits / trials,
                             'bytes': sizes.get(name)}
                      for name, (frames, bits) in parts.items()}}


def main(argv=None):
    """Print the figures for ``argv`` (without the program name); return 0."""
    parser = argparse.ArgumentParser(description='bus load of the valve protocol')
    parser.add_argument('--ticks', type=int, default=4000, help='lockstep ticks')
    parser.add_argument('--rate', type=float, default=16_000.0, help='tick rate [Hz]')
    parser.add_argument('--trials', type=int, default=3,
                        help='valve-loop trials (the paper\'s, 3,200 samples at 16 kHz)')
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
        measured = max(0.0, 1.0 - budget.periodic_load) * bitrate / loop['tick_mean_bits']
        rates[str(bitrate)] = {'measured_hz': measured, 'calculated_hz': budget.max_rate_hz}
        print('  highest rate of one valve at %7d bit/s: %5.0f Hz from the measured bits, '
              '%5.0f Hz worst case' % (bitrate, measured, budget.max_rate_hz))
    loop['rates'] = rates
    loop['paced'] = []
    for bitrate in (125_000, 500_000):
        paced = measure_paced_host_loop(min(args.ticks, 1000), args.rate, bitrate)
        paced['calculated_hz'] = rates[str(bitrate)]['measured_hz']
        loop['paced'].append(paced)
        print('  with the emulator modelling %7d bit/s: %5.0f ticks/s (the measured bits '
              'allow %5.0f), bus %.0f %% booked'
              % (bitrate, paced['ticks_per_s'], paced['calculated_hz'],
                 100 * paced['bus_load']))

    valve_loop = measure_valve_loop(args.trials)
    planned = dict(zip(('download', 'upload'),
                       bus_budget.valve_loop_transfers(valve_loop['samples'])))
    print('valve loop, %d trials of %d samples (firmware thread + host, virtual bus; %.2f s '
          'of wall time per trial cycle):'
          % (args.trials, valve_loop['samples'], valve_loop['cycle_wall_s']))
    total = 0.0
    for name, part in valve_loop['parts'].items():
        total += part['bits']
        plan = planned.get(name)
        if plan is not None:
            part.update(calculated_frames=plan.frames, calculated_bits=plan.bits)
        print('  %-18s %7.1f frames, %9.0f bits = %.3f s at 1 Mbit/s%s' % (
            name, part['frames'], part['bits'], part['bits'] / 1e6,
            '' if plan is None else ' (calculator, worst case: %d frames, %.3f s)'
            % (plan.frames, plan.seconds(1e6))))
    worst = sum(p.bits for p in planned.values())
    print('  per trial %.0f bits = %.3f s of a 1 Mbit/s bus (calculator %.3f s, ratio %.2f)'
          % (total, total / 1e6, worst / 1e6, worst / max(total, 1.0)))
    if args.json:
        with open(args.json, 'w', encoding='utf-8') as stream:
            json.dump({'host_loop': loop, 'valve_loop': valve_loop, 'rate_hz': args.rate},
                      stream, indent=1)
            stream.write('\n')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
