"""
Speed of the full stack over ROS and CAN, beside a bare rclpy round trip.

Run: ``.venv/bin/python benchmarks/bench_full_stack.py [--samples N] [--seconds S]``. It
sets ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a ``ROS_DOMAIN_ID`` (launcher) before
rclpy is imported, and starts every ROS process only through ``spawn_ros_process``.
Figures printed:

1. bare rclpy round trip (JointState out, JointState echoed back), one process;
2. lockstep control steps/s, one process: ``SimulatedValve`` (16 kHz physics) -> DDS ->
   controller node -> DDS -> valve, the controller enabled and trialling (auto_repeat);
3. the same with the controller in another process;
4. lockstep control steps/s through the full stack in one process: the ``ValveFirmware``
   emulator on a thread -> python-can ``virtual`` -> can_bridge -> DDS -> controller ->
   DDS -> can_bridge -> CAN -> emulator (one EventsExecutor);
5. the same across processes (valve_sim, can_bridge, controller and a probe) over
   ``udp_multicast`` inside a private network namespace this script makes with
   ``NetNamespace`` (skipped where it cannot: nothing is multicast outside one), and with
   can_bridge and controller composed in one ``valve_host`` process;
6. realtime mode across processes (``valve_sim --mode realtime --rate 1000`` and 2000,
   controller and bridge at that rate): the share of late commands (emulator: rejected as
   older than ``--max-age`` 5 ticks; bridge: older than its ``command_deadline``), the
   share of ticks answered, and the latency state frame in -> command frame out at the
   bridge (median, p99 of its last 4096 commands, from ``/diagnostics``).

The probe (this file run with ``--probe``) enables the controller and the valve, starts a
trial (auto_repeat) and reads the bridge's ``/diagnostics`` over the measuring window.
Each lockstep figure is printed with its ratio to the bare round trip of the same run and
its target.
"""

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import threading
import time

from poppet_valve_ros import launcher

os.environ.update({k: v for k, v in launcher.ros_environment().items()
                   if k in (launcher.DISCOVERY_RANGE_VAR, launcher.DOMAIN_ID_VAR)})

from poppet_valve_ros.testing.rig import call_service  # noqa: E402
from poppet_valve_ros.testing.rig import InProcessStack  # noqa: E402
from poppet_valve_ros.testing.rig import LockstepValve  # noqa: E402
import rclpy  # noqa: E402  (after the environment is set)
from rclpy.experimental import EventsExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_srvs.srv import SetBool  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

RATE = 16_000.0
#: Multicast group of the udp_multicast bus inside the benchmark's namespace.
GROUP = '239.74.163.2'
SCRIPTS = os.path.dirname(sys.executable)


class Echo(Node):
    """Answer every ``valve/state`` with a ``valve/current_command`` of the same stamp."""

    def __init__(self):
        super().__init__('echo')
        self.pub = self.create_publisher(JointState, 'valve/current_command', 10)
        self.create_subscription(JointState, 'valve/state', self.pub.publish, 10)


#: Steps/s of the bare rclpy round trip of this run: the other figures' yardstick.
BARE = {}
#: Targets of the lockstep figures [steps/s] (a 1 Mbit/s classic bus carries ~4,000 ticks/s
#: of this protocol for one valve).
TARGETS = {'one process': 3000.0, '4 processes': 2000.0}


def _versus(rate, target=None):
    text = f' ({rate / BARE["rate"]:.2f} x bare)' if BARE else ''
    if target is not None:
        text += f' target >= {target:.0f}: {"yes" if rate >= target else "NO"}'
    return text


def _report(name, result):
    lat, rate = sorted(result[0]), result[1]
    print(f'{name:58s} {rate:8.0f} steps/s   median {statistics.median(lat) * 1e6:6.0f} us'
          f'   p99 {lat[int(0.99 * (len(lat) - 1))] * 1e6:6.0f} us{_versus(rate)}')
    return rate


def bench_round_trip(samples):
    executor = EventsExecutor()
    echo = Echo()
    executor.add_node(echo)
    valve = LockstepValve(executor, physics=False, seed=1, name='bench_valve')
    valve.run(200)
    BARE['rate'] = _report('bare rclpy round trip, one process (EventsExecutor)',
                           valve.run(samples))
    valve.destroy()
    executor.remove_node(echo)
    echo.destroy_node()
    executor.shutdown()


def bench_in_process(samples):
    from poppet_valve_ros.nodes.controller import Controller
    from rclpy.parameter import Parameter
    executor = EventsExecutor()
    controller = Controller(parameter_overrides=[
        Parameter('auto_repeat', Parameter.Type.BOOL, True),
        Parameter('start_enabled', Parameter.Type.BOOL, True)])
    executor.add_node(controller)
    valve = LockstepValve(executor, seed=1, name='bench_valve')
    valve.run(200)
    lat = valve.run(samples)
    _report('lockstep controller + valve physics, one process', lat)
    print(f'{"":58s} trials completed: {controller.loop.trial_id}')
    valve.destroy()
    executor.remove_node(controller)
    controller.destroy_node()
    executor.shutdown()


def bench_across_processes(samples):
    env = launcher.ros_environment()
    exe = os.path.join(os.path.dirname(sys.executable), 'controller')
    proc = launcher.spawn_ros_process(
        [exe, '--ros-args', '-p', 'auto_repeat:=true', '-p', 'start_enabled:=true'], env=env)
    executor = EventsExecutor()
    valve = LockstepValve(executor, seed=1, name='bench_valve')
    try:
        valve.call_service(Trigger, 'controller/start_trial', Trigger.Request(), timeout=20.0)
        valve.wait_matched()
        valve.run(200)
        _report('lockstep controller in another process + valve physics', valve.run(samples))
        valve.call_service(SetBool, 'controller/enable', SetBool.Request(data=False))
    finally:
        proc.terminate()
        try:
            proc.wait(5.0)
        except Exception:
            proc.kill()
        valve.destroy()
        executor.shutdown()


#: Calls that enable the controller and the valve and request a trial (auto_repeat goes on):
#: valve/enable first (once discovered the controller forwards enable), then again.
_ENABLE_AND_START = (
    (SetBool, 'valve/enable', SetBool.Request(data=True)),
    (SetBool, 'controller/enable', SetBool.Request(data=True)),
    (SetBool, 'valve/enable', SetBool.Request(data=True)),
    (Trigger, 'controller/start_trial', Trigger.Request()))


def _enable_and_start(node, executor, timeout=30.0):
    """Make the calls of ``_ENABLE_AND_START`` from ``node``, spinning ``executor``."""
    for srv, name, request in _ENABLE_AND_START:
        call_service(node, srv, name, request, timeout, executor)


def bench_stack_in_process(seconds):
    """Lockstep steps/s of emulator + virtual bus + bridge + controller in one process."""
    stack = InProcessStack(RATE, seed=1, controller_params={'auto_repeat': True},
                           firmware_config={'initial_position_m': 0.0, 'watchdog_s': None,
                                            'initial_supply_pa': None},
                           events_executor=True).open()
    firmware, bridge, controller = stack.firmware, stack.bridge, stack.controller
    try:
        for srv, name, request in _ENABLE_AND_START:
            stack.call(srv, name, request, timeout=30.0)
        time.sleep(1.0)                      # warm up
        ticks, start = firmware.tick, time.monotonic()
        time.sleep(seconds)
        rate = (firmware.tick - ticks) / (time.monotonic() - start)
        lat = bridge.core.latency.summary()
        print(f'{"full stack lockstep 16 kHz, one process (virtual bus)":58s} {rate:8.0f} '
              f'steps/s   bridge state in -> command out median {lat["median_s"] * 1e6:.0f} us'
              f'  p99 {lat["p99_s"] * 1e6:.0f} us; trials {controller.loop.trial_id}, '
              f'watchdog trips {firmware.watchdog_trips}, valve {firmware.state.name}'
              f'{_versus(rate, TARGETS["one process"])}')
    finally:
        stack.close()


_STATUS = re.compile(r'tick (\d+) state (\w+).* wd_trips (\d+) rx (\d+) valid (\d+) '
                     r'rejects \{([^}]*)\}.*overruns (\d+)')


def _parse_status(line):
    match = _STATUS.search(line)
    if match is None:
        return None
    rejects = dict((k, int(v)) for k, v in (item.split('=') for item in
                                            match.group(6).split(', ') if '=' in item))
    return {'tick': int(match.group(1)), 'state': match.group(2),
            'trips': int(match.group(3)), 'valid': int(match.group(5)),
            'stale': rejects.get('rx_stale', 0), 'overruns': int(match.group(7))}


def bench_stack_processes(mode, rate, seconds, warmup=2.0, composed=False):
    """Full stack as valve_sim, can_bridge, controller and a probe in a private netns."""
    from poppet_valve_ros.launcher import NetNamespace
    reason = NetNamespace.unavailable_reason()
    name = f'full stack {mode} {rate / 1e3:g} kHz, ' + (
        'valve_host composed (udp_multicast)' if composed
        else '4 processes (udp_multicast, netns)')
    if reason is not None:
        print(f'{name:58s} skipped: no private network namespace ({reason})')
        return
    env = launcher.ros_environment()
    lockstep = mode == 'lockstep'
    status = []
    with NetNamespace() as ns:
        sim = ns.popen([os.path.join(SCRIPTS, 'valve_sim'), '--interface', 'udp_multicast',
                        '--channel', GROUP, '--mode', mode, '--rate', str(rate), '--seed',
                        '1', '--status-period', '0.5'], stdout=subprocess.DEVNULL,
                       stderr=subprocess.PIPE, text=True)

        def read_status():
            for line in sim.stderr:
                status.append((time.time(), line))
        reader = threading.Thread(target=read_status, daemon=True)
        reader.start()
        ros = dict(env=env, netns=ns, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        bridge = ['-p', 'can_interface:=udp_multicast', '-p', f'can_channel:={GROUP}', '-p',
                  f'tick_rate:={float(rate)}', '-p', 'diagnostics_period:=0.25'] + (
                      ['-p', 'command_deadline:=1.0'] if lockstep else [])
        controller = ['-p', 'auto_repeat:=true', '-p', f'sample_rate_hz:={float(rate)}']
        if composed:
            launcher.spawn_ros_process([os.path.join(SCRIPTS, 'valve_host'), '--ros-args']
                                       + bridge + controller, **ros)
        else:
            launcher.spawn_ros_process([os.path.join(SCRIPTS, 'can_bridge'), '--ros-args']
                                       + bridge, **ros)
            launcher.spawn_ros_process([os.path.join(SCRIPTS, 'controller'), '--ros-args']
                                       + controller, **ros)
        probe = launcher.spawn_ros_process(
            [sys.executable, os.path.abspath(__file__), '--probe', '--seconds', str(seconds),
             '--warmup', str(warmup)], env=env, netns=ns, stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True)
        out, err = probe.communicate(timeout=seconds + warmup + 90)
        lines = [line for line in out.splitlines() if line.startswith('{')]
        if probe.returncode != 0 or not lines:
            print(f'{name:58s} probe failed: {err.strip()[-500:]}')
            return
        result = json.loads(lines[-1])
    # NetNamespace.close stopped every process; the emulator's counters over the window.
    reader.join(2.0)
    window = [(t, _parse_status(line)) for t, line in status if _parse_status(line)]
    before = [s for t, s in window if t <= result['t0']]
    after = [s for t, s in window if t <= result['t1']]
    sim_text = ''
    if before and after:
        a, b = before[-1], after[-1]
        commands = (b['valid'] - a['valid']) + (b['stale'] - a['stale'])
        stale = (b['stale'] - a['stale']) / commands if commands else float('nan')
        sim_text = (f'; emulator: {b["tick"] - a["tick"]} ticks, late (stale) commands '
                    f'{100 * stale:.2f} %, overruns {b["overruns"] - a["overruns"]}, '
                    f'watchdog trips {b["trips"] - a["trips"]}, state {b["state"]}')
    target = TARGETS['4 processes'] if lockstep and not composed else None
    print(f'{name:58s} {result["commands_per_s"]:8.0f} steps/s   bridge state in -> command '
          f'out median {result["median_us"]:.0f} us  p99 {result["p99_us"]:.0f} us  max '
          f'{result["max_us"]:.0f} us; ticks answered {100 * result["answered"]:.1f} %, '
          f'bridge late rejects {100 * result["bridge_late"]:.2f} %{sim_text}'
          f'{_versus(result["commands_per_s"], target)}')


def diagnostics_probe(name, on_values):
    """
    Start rclpy and a node that passes every ``/diagnostics`` message on as a dict.

    Parameters
    ----------
    name : str
        Node name.
    on_values : callable
        Called with ``{key: value}`` of all the statuses of each message.

    Returns
    -------
    tuple of (rclpy.node.Node, rclpy.executors.SingleThreadedExecutor)
        The node and the executor that spins it (in the caller's thread).

    """
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    rclpy.init()
    node = rclpy.create_node(name)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    node.create_subscription(
        DiagnosticArray, '/diagnostics',
        lambda msg: on_values({kv.key: kv.value for status in msg.status
                               for kv in status.values}), 10)
    return node, executor


def probe_main(seconds, warmup):
    """Inside the namespace: enable, start trials, read the bridge's diagnostics."""
    latest = {}

    def on_values(values):
        if 'frames/out VALVE_COMMAND' in values or 'latency/count' in values:
            values['t'] = time.time()
            latest.clear()
            latest.update(values)
    node, executor = diagnostics_probe('bench_probe', on_values)
    try:
        _enable_and_start(node, executor)

        def spin_for(duration):
            end = time.monotonic() + duration
            while time.monotonic() < end:
                executor.spin_once(timeout_sec=0.05)
        spin_for(warmup)
        a = dict(latest)
        spin_for(seconds)
        b = dict(latest)

        def delta(key):
            return float(b.get(key, 0)) - float(a.get(key, 0))
        span = b['t'] - a['t']
        commands = delta('frames/out VALVE_COMMAND')
        late = delta('commands/rejected late')
        result = {'t0': a['t'], 't1': b['t'], 'commands_per_s': commands / span,
                  'answered': commands / max(delta('frames/in VALVE_STATE'), 1.0),
                  'bridge_late': late / max(commands + late, 1.0),
                  'median_us': float(b['latency/median_us']),
                  'p99_us': float(b['latency/p99_us']), 'max_us': float(b['latency/max_us'])}
        print(json.dumps(result), flush=True)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def main(argv=None):
    """Run the benchmarks and print the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--samples', type=int, default=8000, help='steps per figure')
    parser.add_argument('--seconds', type=float, default=5.0,
                        help='measuring window of the full-stack figures [s]')
    parser.add_argument('--only-floor', action='store_true',
                        help='figures 1 and 2 only: the bare round trip, and the controller '
                        'node with the valve physics and no CAN (the floor of figure 4)')
    parser.add_argument('--probe', action='store_true', help=argparse.SUPPRESS)
    parser.add_argument('--warmup', type=float, default=2.0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.probe:
        return probe_main(args.seconds, args.warmup)
    rclpy.init()
    try:
        print(f'ROS_DOMAIN_ID={os.environ[launcher.DOMAIN_ID_VAR]}, {args.samples} steps each, '
              f'full-stack windows {args.seconds:g} s')
        bench_round_trip(args.samples)
        bench_in_process(args.samples)
        if args.only_floor:
            return 0
        bench_across_processes(args.samples)
        bench_stack_in_process(args.seconds)
    finally:
        rclpy.try_shutdown()
    bench_stack_processes('lockstep', 16_000.0, args.seconds)
    bench_stack_processes('lockstep', 16_000.0, args.seconds, composed=True)
    for rate in (1_000.0, 2_000.0):
        bench_stack_processes('realtime', rate, args.seconds)
        bench_stack_processes('realtime', rate, args.seconds, composed=True)
    print('(realtime over 60 s, the 10-minute lockstep soak and their targets: '
          'benchmarks/bench_soak.py)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
