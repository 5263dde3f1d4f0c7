"""
Steadiness of the four-process stack: stalls, watchdog trips, late commands, lost valves.

Run: ``.venv/bin/python benchmarks/bench_soak.py [--mode lockstep|realtime] [--rate HZ]
[--seconds S]`` (root: a private network namespace for ``udp_multicast``). The launch
file's configuration: valve_sim (the firmware's default watchdog: 0.2 s lockstep, 0.05 s
realtime), can_bridge (default ``command_deadline`` 50 ms), controller trialling
(``auto_repeat``) and ilc learning from every trial and saving its table, all over
``udp_multicast`` in a namespace; a probe enables them and reads the bridge's
``/diagnostics`` at the end. Printed, each beside its target:

- ticks/s; the emulator's gaps between consecutive valid commands while ACTIVE (what its
  watchdog watches): maximum, p99.9 (to a 26 % histogram bin), count over 100 ms;
- watchdog trips, ``valve lost`` events (bridge), the bridge's gaps between samples and
  between commands;
- late commands: refused by the bridge (older than its deadline) plus refused by the
  firmware as stale, as a share of the commands; the bridge's latency state frame in ->
  command frame out (median, p99 of its last 4096 commands).
"""

import argparse
import os
import re
import sys
import tempfile
import time

from bench_tick_budget import FourProcessStack

#: Targets: (mode, rate) -> (largest late share, largest bridge p99 [ms] or None).
TARGETS = {('realtime', 1000.0): (0.001, 1.0), ('realtime', 2000.0): (0.01, None)}


def parse_status(line):
    """Return the figures of one emulator status line (dict), or None."""
    match = re.search(r' tick (\d+) state (\w+) .*wd_trips (\d+) rx (\d+) valid (\d+) '
                      r'(?:ignored \d+ )?rejects \{([^}]*)\}.*overruns (\d+) '
                      r'command_gaps (\d+) max_ms (\S+) p999_ms (\S+) over_100ms (\d+)', line)
    if match is None:
        return None
    rejects = dict((k, int(v)) for k, v in (item.split('=') for item in
                                            match.group(6).split(', ') if '=' in item))
    number = lambda text: None if text == 'None' else float(text)  # noqa: E731
    return {'tick': int(match.group(1)), 'state': match.group(2),
            'wd_trips': int(match.group(3)), 'valid': int(match.group(5)),
            'stale': rejects.get('rx_stale', 0), 'overruns': int(match.group(7)),
            'gaps': int(match.group(8)), 'gap_max_ms': number(match.group(9)),
            'gap_p999_ms': number(match.group(10)), 'over_100ms': int(match.group(11))}


def main(argv=None):
    """Run the soak and print its figures beside the targets."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--mode', choices=('lockstep', 'realtime'), default='lockstep')
    parser.add_argument('--rate', type=float, default=None,
                        help='tick rate [Hz] (2000 lockstep, 1000 realtime)')
    parser.add_argument('--seconds', type=float, default=60.0, help='measured window [s]')
    parser.add_argument('--composed', action='store_true',
                        help='can_bridge, controller and ilc in one valve_host process')
    parser.add_argument('--log-dir', help='write each ROS process log there')
    args = parser.parse_args(argv)
    rate = args.rate or (2000.0 if args.mode == 'lockstep' else 1000.0)
    watchdog_ms = 200.0 if args.mode == 'lockstep' else 50.0
    with tempfile.TemporaryDirectory() as tmp:
        table = os.path.join(tmp, 'learned_table.yaml')
        with FourProcessStack(rate, args.mode, table_file=table, composed=args.composed,
                              log_dir=args.log_dir) as stack:
            time.sleep(1.0)
            while not stack.status:
                time.sleep(0.1)
            first = parse_status(stack.status[-1])
            t0 = time.time()
            while time.time() - t0 < args.seconds:
                time.sleep(min(10.0, args.seconds - (time.time() - t0)))
                now = parse_status(stack.status[-1])
                print(f'  {time.time() - t0:5.0f} s: tick {now["tick"]}, state {now["state"]}'
                      f', command gap max {now["gap_max_ms"]} ms, watchdog trips '
                      f'{now["wd_trips"]}', flush=True)
            last = parse_status(stack.status[-1])
            diag = stack.finish()
    span = time.time() - t0
    ticks = last['tick'] - first['tick']
    commands = (last['valid'] - first['valid']) + (last['stale'] - first['stale'])
    bridge_late = float(diag.get('commands/rejected late', 0))
    late = (bridge_late + last['stale'] - first['stale']) / max(commands + bridge_late, 1.0)
    trips = last['wd_trips'] - first['wd_trips']
    losses = int(diag.get('valve/losses', 0))
    print(f'\n{args.mode} {rate:g} Hz, 4 processes (udp_multicast, netns), {span:.0f} s')
    print(f'  ticks/s                              {ticks / span:9.0f}')
    print(f'  command gap max (emulator)           {last["gap_max_ms"]:9.2f} ms   target < '
          f'{watchdog_ms:g} ms (watchdog) with margin')
    print(f'  command gap p99.9 (emulator)         {last["gap_p999_ms"]:9.2f} ms')
    print(f'  command gaps over 100 ms             {last["over_100ms"]:9d}')
    print(f'  watchdog trips                       {trips:9d}      target 0')
    print(f'  valve lost (bridge)                  {losses:9d}      target 0')
    print(f'  late commands (bridge + firmware)    {100 * late:9.3f} %', end='')
    target = TARGETS.get((args.mode, rate))
    print(f'    target <= {100 * target[0]:g} %' if target else '')
    print(f'  bridge latency median / p99          {diag.get("latency/median_us")} / '
          f'{diag.get("latency/p99_us")} us', end='')
    print(f'    target p99 <= {target[1] * 1e3:g} us' if target and target[1] else '')
    print(f'  bridge sample gap max / p99.9        {diag.get("tick gaps/state max_ms")} / '
          f'{diag.get("tick gaps/state p999_ms")} ms')
    print(f'  bridge command gap max / p99.9       {diag.get("tick gaps/command max_ms")} / '
          f'{diag.get("tick gaps/command p999_ms")} ms')
    return 0


if __name__ == '__main__':
    sys.exit(main())
