"""
CPU budget of one control tick, per process and by component, from py-spy.

Run: ``.venv/bin/pip install py-spy`` once (a development tool, not a dependency), then
``.venv/bin/python benchmarks/bench_tick_budget.py [--seconds S] [--rate R]``. Root is
needed (py-spy attaches with ptrace; the four-process stack runs in a private network
namespace). The script sets ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a
``ROS_DOMAIN_ID`` before anything starts rclpy.

Three stacks, all lockstep at ``--rate`` (default 16 kHz) with the controller trialling
(``auto_repeat``) and the ilc node learning from every trial:

1. four processes over python-can ``udp_multicast`` inside a private network namespace
   (valve_sim, can_bridge, controller, ilc) and a probe that enables them;
2. the same with can_bridge, controller and ilc composed in one ``valve_host`` process;
3. one process (``EmbeddedStack`` of the experiment: emulator thread, python-can
   ``virtual``, can_bridge, controller, ilc on one EventsExecutor).

``--no-spy`` prints the CPU per tick alone (no sampling overhead); ``--only`` runs one
stack. The line of each stack says whether the valve stayed ACTIVE (lockstep) and how often
its watchdog tripped.

For each process: the CPU time of all its threads over the window (``/proc/PID/stat``)
divided by the ticks the emulator made in it, and that figure split by component in the
proportions of py-spy's samples (``py-spy record --format raw --nonblocking``, active
threads only). A sample is given to the first component that matches its stack, walking
from the innermost frame out (:data:`COMPONENTS`); CPU that py-spy does not see (Fast DDS's
own threads, native code outside any Python frame) is the row ``native threads (DDS)``.
"""

import argparse
import collections
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time

from poppet_valve_ros import launcher

os.environ.update({k: v for k, v in launcher.ros_environment().items()
                   if k in (launcher.DISCOVERY_RANGE_VAR, launcher.DOMAIN_ID_VAR)})

from poppet_valve_ros.testing.rig import read_line  # noqa: E402

#: Longest wait for the probe (or the embedded stack) to say it enabled the stack [s].
PROBE_TIMEOUT = 120.0
SCRIPTS = os.path.dirname(sys.executable)
#: Multicast group of the udp_multicast bus inside the benchmark's namespace.
GROUP = '239.74.163.3'
#: py-spy sampling rate [samples/s per process].
SAMPLE_RATE = 250
#: (component, test on one frame 'function (file:line)') in the order they are tried at
#: each frame, innermost frame first.
COMPONENTS = (
    ('logging', lambda f: 'rcutils_logger' in f or '/logging/' in f or 'logging.py' in f),
    ('E2E (counter, CRC)', lambda f: 'can_codec/e2e.py' in f),
    ('CAN decode (cantools)', lambda f: 'cantools/' in f and 'decode' in f),
    ('CAN encode (cantools)', lambda f: 'cantools/' in f),
    ('CAN decode (cantools)', lambda f: 'can_codec/' in f and ('receive' in f
                                                               or 'decode' in f)),
    ('CAN encode (cantools)', lambda f: 'can_codec/' in f),
    ('CAN receive (python-can)', lambda f: ('can/' in f or 'msgpack' in f)
     and ('recv' in f or 'unpack' in f or 'receive' in f)),
    ('CAN send (python-can)', lambda f: 'can/' in f or 'msgpack' in f),
    ('message construction', lambda f: '/msg/_' in f or '/srv/_' in f),
    ('publish', lambda f: 'publish' in f and 'rclpy/' in f),
    ('control law', lambda f: 'controllers/' in f or 'references.py' in f),
    ('valve physics', lambda f: 'valve_model/' in f),
    ('bridge logic', lambda f: 'poppet_valve_ros/bridge/' in f),
    ('firmware logic', lambda f: 'poppet_valve_ros/firmware/' in f),
    ('node callbacks', lambda f: 'poppet_valve_ros/nodes/' in f
     or 'poppet_valve_ros/experiment/' in f),
    ('executor dispatch', lambda f: 'rclpy/' in f),
)
_FRAME = re.compile(r'^(.*) \((.*)\)$')


def classify(frames):
    """
    Return the component of one sampled stack.

    Parameters
    ----------
    frames : list of str
        Frames outermost first, each ``'function (file:line)'`` as py-spy writes them.

    Returns
    -------
    str
        A component name of :data:`COMPONENTS`, or ``'other Python'``.

    """
    for frame in reversed(frames):
        for name, test in COMPONENTS:
            if test(frame):
                return name
    return 'other Python'


def parse_raw(path):
    """Return ``Counter(component -> samples)`` of a py-spy ``--format raw`` file."""
    counts = collections.Counter()
    with open(path) as f:
        for line in f:
            stack, _, n = line.rstrip('\n').rpartition(' ')
            if not stack or not n.isdigit():
                continue
            counts[classify(stack.split(';'))] += int(n)
    return counts


def cpu_seconds(pid):
    """Return user + system CPU time of all threads of a process [s]."""
    with open(f'/proc/{pid}/stat') as f:
        fields = f.read().rpartition(')')[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


class Ticks:
    """Tick counts of the emulator with their wall times, to interpolate over a window."""

    def __init__(self):
        self.points = []
        self.last_line = ''
        self._lock = threading.Lock()

    def add(self, tick):
        """Record the emulator's tick count now."""
        with self._lock:
            self.points.append((time.time(), tick))

    def between(self, t0, t1, wait=2.0):
        """Return the ticks made between wall times ``t0`` and ``t1`` (linear)."""
        deadline = time.time() + wait
        while time.time() < deadline:       # the status line after t1 may be on its way
            with self._lock:
                if self.points and self.points[-1][0] >= t1:
                    break
            time.sleep(0.05)
        with self._lock:
            points = list(self.points)

        def at(t):
            before = [p for p in points if p[0] <= t]
            after = [p for p in points if p[0] >= t]
            if not before or not after:
                raise RuntimeError('the emulator reported no ticks around the window')
            (ta, ka), (tb, kb) = before[-1], after[0]
            return ka if tb == ta else ka + (kb - ka) * (t - ta) / (tb - ta)
        return at(t1) - at(t0)


def profile(pids, seconds, ticks, out_dir, spy=True):
    """
    Sample ``pids`` (name -> pid) for ``seconds``; return the budget rows per process.

    Returns
    -------
    dict
        ``{'ticks': n, 'processes': {name: {'us_per_tick': x, 'components': {c: us}}}}``.

    """
    exe = shutil.which('py-spy', path=SCRIPTS) or shutil.which('py-spy')
    if spy and exe is None:
        raise SystemExit('py-spy not found: .venv/bin/pip install py-spy')
    cpu0 = {name: cpu_seconds(pid) for name, pid in pids.items()}
    t0 = time.time()
    spies = {} if not spy else {name: subprocess.Popen(
        [exe, 'record', '-p', str(pid), '-d', str(int(seconds)), '-r', str(SAMPLE_RATE),
         '--nonblocking', '--gil', '-f', 'raw', '-o', os.path.join(out_dir, f'{name}.txt')],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for name, pid in pids.items()}
    time.sleep(seconds)
    t1 = time.time()
    cpu1 = {name: cpu_seconds(pid) for name, pid in pids.items()}
    for proc in spies.values():
        proc.wait(30)
    n = ticks.between(t0, t1)
    state = re.search(r' state (\w+) .*wd_trips (\d+)', ticks.last_line)
    result = {'ticks': n, 'seconds': t1 - t0, 'processes': {},
              'valve': f'{state.group(1)}, {state.group(2)} watchdog trips' if state
              else 'no status'}
    for name in pids:
        total_us = (cpu1[name] - cpu0[name]) * 1e6 / max(n, 1)
        counts = parse_raw(os.path.join(out_dir, f'{name}.txt')) if spy else {}
        seen_us = {c: k / SAMPLE_RATE * 1e6 / max(n, 1) for c, k in counts.items()}
        python_us = sum(seen_us.values())
        components = dict(sorted(seen_us.items(), key=lambda kv: -kv[1]))
        if spy:
            components['outside the GIL (DDS threads, syscalls, waits)'] = max(
                total_us - python_us, 0.0)
        result['processes'][name] = {'us_per_tick': total_us, 'components': components}
    return result


def print_budget(title, result):
    """Print one stack's budget: a line per process, then its components."""
    print(f'\n{title}: {result["ticks"]:.0f} ticks in {result["seconds"]:.1f} s = '
          f'{result["ticks"] / result["seconds"]:.0f} ticks/s (valve {result["valve"]})')
    for name, row in result['processes'].items():
        print(f'  {name:12s} {row["us_per_tick"]:7.1f} us CPU per tick')
        for component, us in row['components'].items():
            if us >= 0.5:
                print(f'      {component:28s} {us:7.1f} us')


class FourProcessStack:
    """
    valve_sim, can_bridge, controller and ilc over ``udp_multicast`` in a private netns.

    The launch file's configuration (the firmware's default watchdog, the bridge's default
    deadline unless ``bridge_args`` say otherwise), the controller trialling
    (``auto_repeat``), the ilc node learning from every trial and saving its table, and a
    probe that enables the valve and the controller. Use as a context manager; the
    emulator's status lines are parsed into :attr:`ticks` and :attr:`status` as they come.

    Parameters
    ----------
    rate : float
        Tick rate [Hz].
    mode : str
        ``'lockstep'`` or ``'realtime'``.
    bridge_args, sim_args : list of str
        Extra ``-p name:=value`` arguments of can_bridge, extra valve_sim arguments.
    table_file : str or None
        Table file of the ilc node (None: not saved).
    composed : bool
        can_bridge, controller and ilc in one ``valve_host`` process instead of three.

    """

    def __init__(self, rate, mode='lockstep', bridge_args=(), sim_args=(), table_file=None,
                 composed=False, log_dir=None):
        self.log_dir = log_dir
        self.rate, self.mode, self.composed = float(rate), mode, composed
        self.bridge_args, self.sim_args, self.table_file = list(bridge_args), \
            list(sim_args), table_file
        self.ticks = Ticks()
        self.status = []
        self.procs = {}
        self._ns = self._probe = None

    def __enter__(self):
        """Start the processes and enable the loop; raise SystemExit if it fails."""
        from poppet_valve_ros.launcher import NetNamespace
        env = launcher.ros_environment()
        rate = repr(self.rate)
        self._ns = ns = NetNamespace().__enter__()
        sim = ns.popen([os.path.join(SCRIPTS, 'valve_sim'), '--interface', 'udp_multicast',
                        '--channel', GROUP, '--mode', self.mode, '--rate', rate, '--seed',
                        '1', '--status-period', '0.25'] + self.sim_args,
                       stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)

        def read_status():
            for line in sim.stderr:
                match = re.search(r' tick (\d+) ', line)
                if match:
                    self.ticks.add(int(match.group(1)))
                    self.ticks.last_line = line.strip()
                    self.status.append(line.strip())
        threading.Thread(target=read_status, daemon=True).start()
        self.procs['valve_sim'] = sim

        def ros(name):
            out = subprocess.DEVNULL
            if self.log_dir:
                out = open(os.path.join(self.log_dir, f'{name}.log'), 'w')
            return dict(env=env, netns=ns, stdout=out, stderr=subprocess.STDOUT)
        bridge = ['-p', 'can_interface:=udp_multicast', '-p', f'can_channel:={GROUP}', '-p',
                  f'tick_rate:={rate}'] + self.bridge_args
        controller = ['-p', 'auto_repeat:=true', '-p', f'sample_rate_hz:={rate}', '-p',
                      f'table.sample_rate_hz:={rate}']
        ilc = ['-p', f'table.sample_rate_hz:={rate}']
        if self.table_file:
            ilc += ['-p', f'table_file:={self.table_file}']
        if self.composed:
            # One process, three nodes: each -p names its node (a node refuses the others').
            def own(node, args):
                return [f'{node}:{a}' if a != '-p' else a for a in args]
            self.procs['valve_host'] = launcher.spawn_ros_process(
                [os.path.join(SCRIPTS, 'valve_host'), '--ros-args'] + own('can_bridge', bridge)
                + own('controller', controller) + own('ilc', ilc), **ros('valve_host'))
        else:
            for name, args in (('can_bridge', bridge), ('controller', controller),
                               ('ilc', ilc)):
                self.procs[name] = launcher.spawn_ros_process(
                    [os.path.join(SCRIPTS, name), '--ros-args'] + args, **ros(name))
        self._probe = launcher.spawn_ros_process(
            [sys.executable, os.path.abspath(__file__), '--probe'], env=env, netns=ns,
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        try:    # Fast DDS may print first (no shared memory in the namespace)
            read_line(self._probe, 'enabled', PROBE_TIMEOUT)
        except TimeoutError:
            self.__exit__()
            raise SystemExit('probe failed to enable the stack') from None
        return self

    def finish(self):
        """Stop the probe; return the last ``/diagnostics`` of the bridge it heard (dict)."""
        self._probe.stdin.close()
        lines = [line for line in self._probe.stdout if line.startswith('{')]
        self._probe.wait(20)
        return json.loads(lines[-1]) if lines else {}

    def __exit__(self, *exc):
        """Stop every process of the namespace."""
        if self._ns is not None:
            self._ns.close()
            self._ns = None


def run_processes(seconds, rate, out_dir, spy=True, composed=False):
    """Budget of the four-process (or composed) stack in a private network namespace."""
    from poppet_valve_ros.launcher import NetNamespace
    reason = NetNamespace.unavailable_reason()
    if reason is not None:
        print(f'four-process stack skipped: no private network namespace ({reason})')
        return None
    with FourProcessStack(rate, bridge_args=['-p', 'command_deadline:=1.0'],
                          composed=composed) as stack:
        time.sleep(2.0)                       # warm up: the first trials, the first pushes
        result = profile({name: p.pid for name, p in stack.procs.items()}, seconds,
                         stack.ticks, out_dir, spy)
        stack.finish()
    return result


def probe_main():
    """Inside the namespace: enable valve and controller, start trials; report at EOF."""
    from bench_full_stack import _enable_and_start
    from bench_full_stack import diagnostics_probe
    import rclpy
    latest = {}

    def on_values(values):
        if 'latency/count' in values:
            latest.update(values)
    node, executor = diagnostics_probe('budget_probe', on_values)

    done = threading.Event()
    try:
        _enable_and_start(node, executor)
        print('enabled', flush=True)
        threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
        while not done.is_set():
            executor.spin_once(timeout_sec=0.05)
        end = time.monotonic() + 1.5           # one more /diagnostics after the window
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        print(json.dumps(latest), flush=True)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def embedded_main(rate):
    """Child process: the one-process stack, trials repeating; prints its tick counts."""
    from poppet_valve_ros.experiment.offline import ExperimentConfig
    from poppet_valve_ros.experiment.stack import EmbeddedStack
    from rclpy.parameter import Parameter
    config = ExperimentConfig(sample_rate_hz=rate)
    with EmbeddedStack(config) as stack:
        stack.bench.set_parameters(stack.bench.controller_params,
                                   [Parameter('auto_repeat', value=True)], 'auto_repeat')
        stack.bench.call(stack.bench._start, stack.bench._trigger.Request(), 'start_trial')
        print('enabled', flush=True)
        while True:
            firmware = stack.firmware
            print(json.dumps({'tick': firmware.tick, 'line': f' state {firmware.state.name} '
                              f'wd_trips {firmware.watchdog_trips}'}), flush=True)
            time.sleep(0.25)


def run_embedded(seconds, rate, out_dir, spy=True):
    """Budget of the one-process stack (a child process of this script)."""
    ticks = Ticks()
    child = subprocess.Popen([sys.executable, os.path.abspath(__file__), '--embedded',
                              '--rate', repr(float(rate))], stdout=subprocess.PIPE,
                             text=True, env=launcher.ros_environment())
    try:
        try:
            read_line(child, 'enabled', PROBE_TIMEOUT)
        except TimeoutError:
            raise SystemExit('embedded stack failed to start') from None

        def read():
            for line in child.stdout:
                if line.startswith('{'):
                    point = json.loads(line)
                    ticks.add(point['tick'])
                    ticks.last_line = point['line']
        threading.Thread(target=read, daemon=True).start()
        time.sleep(2.0)
        return profile({'stack': child.pid}, seconds, ticks, out_dir, spy)
    finally:
        child.kill()
        child.wait()


def main(argv=None):
    """Run the budgets and print them."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--seconds', type=float, default=8.0, help='profiled window [s]')
    parser.add_argument('--rate', type=float, default=16_000.0, help='lockstep rate [Hz]')
    parser.add_argument('--json', help='also write the budgets to this JSON file')
    parser.add_argument('--keep', help='keep the py-spy raw files in this folder')
    parser.add_argument('--only', choices=('processes', 'composed', 'embedded'),
                        help='one stack only (composed: can_bridge, controller and ilc in '
                        'one valve_host process)')
    parser.add_argument('--no-spy', action='store_true',
                        help='CPU per tick only, without py-spy (no sampling overhead)')
    parser.add_argument('--probe', action='store_true', help=argparse.SUPPRESS)
    parser.add_argument('--embedded', action='store_true', help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.probe:
        return probe_main()
    if args.embedded:
        return embedded_main(args.rate)
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        if args.keep:
            os.makedirs(args.keep, exist_ok=True)
            tmp = args.keep
        if args.only in (None, 'processes'):
            result = run_processes(args.seconds, args.rate, tmp, not args.no_spy)
            if result is not None:
                print_budget('four processes (udp_multicast, netns), lockstep', result)
                out['processes'] = result
        if args.only in (None, 'composed'):
            result = run_processes(args.seconds, args.rate, tmp, not args.no_spy, True)
            if result is not None:
                print_budget('valve_sim + valve_host (composed; udp_multicast, netns), '
                             'lockstep', result)
                out['composed'] = result
        if args.only in (None, 'embedded'):
            result = run_embedded(args.seconds, args.rate, tmp, not args.no_spy)
            print_budget('one process (python-can virtual), lockstep', result)
            out['embedded'] = result
    if args.json:
        with open(args.json, 'w') as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == '__main__':
    sys.exit(main())
