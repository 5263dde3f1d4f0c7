"""
Several short experiments across processes at once: the lockstep chain on an overloaded machine.

Run: ``.venv/bin/python benchmarks/bench_loaded_stacks.py [--stacks N] [--rounds R]`` (root:
each run makes its own private network namespace for ``udp_multicast``). Each round starts
``N`` (default 3) copies of the short run the test suite makes across processes
(``experiment --interface udp_multicast``: valve_sim, can_bridge, controller, ilc, a driver
and an MCAP recorder, six processes each) at the same time on this 2-core machine, about
three times the load of one run, and waits for them. The experiment's own settings hold:
valve watchdog 2 s, bridge ``command_deadline`` 1 s. Printed per run and in sum:

- the exit code (0: every trial ran; a watchdog trip ends the run with exit 1);
- from the emulator's last status line: ticks, watchdog trips, resends of unanswered
  samples, the largest gap between valid commands while ACTIVE and the count over 100 ms.

The figures say how far a loaded machine is from tripping the chain's wall-clock limits
(a gap beyond 2 s trips the watchdog); they are printed, never asserted.
"""

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time

from bench_soak import parse_status
from poppet_valve_ros.launcher import ros_environment

#: The test suite's short run (test/test_experiment_stack.py SHORT), without figures.
SHORT = ['--no-figures', '--table-pressures', '0', '0.25', '--iterations', '2',
         '--eval-trials', '1', '--eval-pressures', '0.25', '0.275', '--eval-only',
         '--no-progress', '--interface', 'udp_multicast']


def _last_status(path):
    try:
        with open(path, errors='replace') as stream:
            lines = [line for line in stream if line.startswith('valve_sim node')]
    except OSError:
        return None, None
    if not lines:
        return None, None
    resends = re.search(r' resends (\d+) ', lines[-1])
    return parse_status(lines[-1]), int(resends.group(1)) if resends else None


def run_round(index, stacks, root):
    """Start ``stacks`` short runs at once; return one row of figures per run."""
    procs = []
    for k in range(stacks):
        out = os.path.join(root, f'round{index}_stack{k}')
        env = ros_environment(domain_id=60 + k)
        cmd = [sys.executable, '-m', 'poppet_valve_ros.experiment.experiment', '--output',
               out] + SHORT
        procs.append((out, time.monotonic(), subprocess.Popen(
            cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)))
    rows = []
    for out, start, proc in procs:
        _, err = proc.communicate()
        status, resends = _last_status(os.path.join(out, 'valve_sim.log'))
        failure = next((line for line in err.splitlines() if 'run failed' in line), '')
        rows.append({'rc': proc.returncode, 'wall_s': time.monotonic() - start,
                     'status': status, 'resends': resends, 'failure': failure})
    return rows


def main(argv=None):
    """Run the rounds and print the figures of every run."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--stacks', type=int, default=3, help='runs at once (3)')
    parser.add_argument('--rounds', type=int, default=2, help='rounds (2)')
    args = parser.parse_args(argv)
    print(f'{args.stacks} short runs at once across processes, {args.rounds} rounds '
          f'(watchdog 2 s, command_deadline 1 s)', flush=True)
    rows = []
    with tempfile.TemporaryDirectory() as root:
        for r in range(args.rounds):
            for k, row in enumerate(run_round(r, args.stacks, root)):
                s = row['status'] or {}
                print(f'  round {r} run {k}: exit {row["rc"]} after {row["wall_s"]:.0f} s; '
                      f'ticks {s.get("tick")}, watchdog trips {s.get("wd_trips")}, '
                      f'resends {row["resends"]}, command gap max {s.get("gap_max_ms")} ms, '
                      f'over 100 ms {s.get("over_100ms")} {row["failure"]}', flush=True)
                rows.append(row)
    ok = sum(1 for row in rows if row['rc'] == 0)
    gaps = [row['status']['gap_max_ms'] for row in rows
            if row['status'] and row['status']['gap_max_ms'] is not None]
    print(f'runs completed: {ok} of {len(rows)}; largest command gap {max(gaps, default=None)}'
          f' ms (watchdog 2000 ms)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
