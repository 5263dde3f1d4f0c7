"""
The stack across processes: its harness, and the checker process, run as a script.

:func:`write_params` and :class:`Processes` start and stop the processes of one run (logs
in the test's tmp dir) for ``test_stack_processes`` and ``test_multi_valve_processes``.
The checker is a ROS node in the test's network namespace (and in a valve's ROS namespace,
``--ros-args -r __ns:=/valve2``) that drives the controller and prints one JSON line (see
:func:`checker_main`); its waits and calls are those of :mod:`poppet_valve_ros.testing.rig`.
Imports no rclpy at module level.
"""

import json
import os
import signal
import subprocess
import sys
import time

from poppet_valve_ros.launcher import PARENT_PID_VAR
from poppet_valve_ros.launcher import ros_environment
from poppet_valve_ros.launcher import spawn_ros_process
from poppet_valve_ros.launcher import watch_parent
from poppet_valve_ros.testing.rig import call_client
from poppet_valve_ros.testing.rig import spin_until
from poppet_valve_ros.testing.rig import stop_process
from poppet_valve_ros.tick_timing import TickProgress


# -- the harness ---------------------------------------------------------------------------

def write_params(tmp_path, nodes, namespace=''):
    """
    Write one parameter file per node; return ``{node: path}``.

    ``nodes`` maps a node name to its parameters; each file is keyed by the node's fully
    qualified name in ``namespace`` (``/valve2/can_bridge``), or by the plain name.
    """
    paths = {}
    for node, params in nodes.items():
        key = '/%s/%s' % (namespace, node) if namespace else node
        lines = ['%s:' % key, '  ros__parameters:']
        lines += ['    %s: %s' % (k, json.dumps(v)) for k, v in params.items()]
        paths[node] = str(tmp_path / ('%s%s.yaml' % (namespace + '_' if namespace else '',
                                                     node)))
        with open(paths[node], 'w') as handle:
            handle.write('\n'.join(lines) + '\n')
    return paths


class Processes:
    """Start and stop the processes of one run, logs in the tmp dir."""

    def __init__(self, tmp_path, netns, check_timeout):
        self.tmp_path, self.netns, self.env = tmp_path, netns, ros_environment()
        self.check_timeout = check_timeout
        self.procs = {}

    def start(self, name, cmd, ros=True, **kwargs):
        log = open(self.tmp_path / ('%s.log' % name), 'a')
        kwargs.setdefault('stdout', log)
        kwargs.setdefault('stderr', subprocess.STDOUT if kwargs['stdout'] is log else log)
        if ros:
            proc = spawn_ros_process(cmd, self.env, netns=self.netns, **kwargs)
        else:
            # Told its parent, as spawn_ros_process tells it (watch_parent): a test run its
            # timeout killed leaves it behind no more than the ROS processes.
            kwargs.setdefault('env', dict(os.environ, **{PARENT_PID_VAR: str(os.getpid())}))
            proc = (self.netns.popen(cmd, **kwargs) if self.netns is not None
                    else subprocess.Popen(cmd, **kwargs))
        log.close()
        self.procs[name] = proc
        return proc

    def checker(self, *args, stream=False, name='checker', namespace=''):
        cmd = [sys.executable, __file__] + list(args)
        if namespace:
            cmd += ['--ros-args', '-r', '__ns:=/' + namespace]
        proc = self.start(name, cmd, stdout=subprocess.PIPE, text=True)
        if stream:
            return proc
        out, _ = proc.communicate(timeout=self.check_timeout)
        return self.result(proc, out)

    def result(self, proc, out):
        lines = [line for line in out.splitlines() if line.startswith('RESULT ')]
        assert proc.returncode == 0 and lines, 'checker failed (%s):\n%s\n%s' % (
            proc.returncode, out, self.logs())
        return json.loads(lines[-1][len('RESULT '):])

    def logs(self):
        text = []
        for path in sorted(self.tmp_path.glob('*.log')):
            text.append('--- %s\n%s' % (path.name, path.read_text()[-3000:]))
        return '\n'.join(text)

    def stop_all(self):
        for name, proc in reversed(list(self.procs.items())):
            stop_process(proc, signal.SIGTERM if name.startswith('valve_sim')
                         else signal.SIGINT)


#: Longest wait of the checker's ``--reset-fault`` for the controller to leave a trial [s].
MODE_TIMEOUT = 30.0
#: Longest wait for the bridge to send the controller's answers (discovery after a restart) [s].
LOOP_TIMEOUT = 60.0
#: pytest-timeout of a test of the stack across processes [s]: a guard against a test that
#: hangs, not a limit of its speed (the pytest.ini default, 300 s, ended a whole run on a
#: slowed machine while every process still made progress). The checker's waits are in
#: the valve's ticks and fail within STALL_S of a stall.
TEST_TIMEOUT = 1200.0
#: Waits that last as long as the valve's ticks take (a trial, the supply settling): the
#: longest wall time without a new tick of the valve [s] (a stall) ...
STALL_S = 30.0
#: ... and the valve time the awaited event may take at most [s of ticks]: a trial of the
#: paper reference with its hold and settling takes 0.35 s of it, the supply's settling
#: about as long. On a slow machine the lockstep loop crawled at 25-50 ticks/s (2 kHz): a
#: trial then took 20 s and more of wall time, which a wall-clock limit took for a failure.
TRIAL_BUDGET_S = 5.0


# -- the checker process ----------------------------------------------------------------

class _Checker:
    """ROS side of the checker: clients of the controller, table events, CAN sniffer."""

    def __init__(self, args):
        import rclpy
        from rcl_interfaces.msg import ParameterEvent
        from rcl_interfaces.srv import GetParameters
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import FluidPressure
        from rclpy.qos import DurabilityPolicy
        from rclpy.qos import QoSProfile
        from rclpy.qos import ReliabilityPolicy
        from std_msgs.msg import Float64
        from std_msgs.msg import String
        from std_srvs.srv import SetBool
        from std_srvs.srv import Trigger
        from diagnostic_msgs.msg import DiagnosticArray
        self.args = args
        rclpy.init()
        self.node = rclpy.create_node('stack_checker')
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.rmse_mm, self.table_events, self.supply = [], 0, None
        namespace = self.node.get_namespace().rstrip('/')
        self._controller_name = namespace + '/controller'
        self.diag_state = self.mode = self.commands_out = None
        self.progress = TickProgress(STALL_S)     # the valve's ticks, from /diagnostics
        self.budget_ticks = int(TRIAL_BUDGET_S * args.rate)
        self.diag_values = {}           # the bridge's last /diagnostics, key -> value
        node = self.node
        node.create_subscription(Float64, 'controller/trial_rmse',
                                 lambda m: self.rmse_mm.append(m.data * 1e3), 10)
        node.create_subscription(ParameterEvent, '/parameter_events', self._on_event, 10)
        node.create_subscription(FluidPressure, 'supply/pressure', self._on_supply, 10)
        node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 10)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        node.create_subscription(String, 'controller/mode', self._on_mode, latched)
        self.setpoint_pub = node.create_publisher(FluidPressure, 'supply/setpoint', 10)
        self.enable = node.create_client(SetBool, 'controller/enable')
        self.reset_fault = node.create_client(Trigger, 'controller/reset_fault')
        self.start = node.create_client(Trigger, 'controller/start_trial')
        self.valve_enable = node.create_client(SetBool, 'valve/enable')
        self.get_params = node.create_client(GetParameters, 'controller/get_parameters')
        self._types = (SetBool, Trigger, FluidPressure, GetParameters)

    def _on_event(self, msg):
        # /parameter_events is one topic for every namespace: only this valve's controller.
        if msg.node == self._controller_name and any(
                p.name == 'table.rows' for p in msg.changed_parameters + msg.new_parameters):
            self.table_events += 1

    def _on_supply(self, msg):
        self.supply = msg.fluid_pressure

    def _on_mode(self, msg):
        self.mode = msg.data

    def _on_diag(self, msg):
        for status in msg.status:
            if not status.hardware_id.startswith('valve %d ' % self.args.node_id):
                continue    # another valve's bridge on the same bus
            for kv in status.values:
                self.diag_values[kv.key] = kv.value
                if kv.key == 'valve/firmware state':
                    self.diag_state = kv.value
                elif kv.key == 'frames/out VALVE_COMMAND':
                    self.commands_out = int(kv.value)
                elif kv.key == 'valve/tick' and kv.value.isdigit():
                    self.progress.see(int(kv.value))

    def spin_until(self, predicate, timeout):
        return bool(spin_until(self.executor, predicate, timeout, 0.02))

    def spin_while_ticking(self, predicate, what):
        """
        Spin until ``predicate()``, as long as the valve's ticks advance (:class:`TickProgress`).

        Raises TimeoutError, with the controller's mode and the bridge's last
        ``/diagnostics``, on a stall or when the trial budget of ticks passed first.
        """
        since = self.progress.mark()
        while not predicate():
            self.executor.spin_once(timeout_sec=0.02)
            try:
                self.progress.check(what, since, self.budget_ticks)
            except TimeoutError as exc:
                raise TimeoutError('%s; controller/mode %r, the bridge\'s /diagnostics: %s'
                                   % (exc, self.mode, self.diag_values)) from None

    def call(self, client, request, timeout=20.0):
        return call_client(client, request, timeout, self.executor)

    def prepare(self):
        """Enable the controller (and with it the valve) and set the supply."""
        set_bool, _, pressure, _ = self._types
        # The controller forwards enable to valve/enable once it sees that service.
        if not self.spin_until(self.valve_enable.service_is_ready, 30.0):
            raise TimeoutError('valve/enable not available')
        self.spin_until(lambda: False, 0.5)  # let the controller discover it too
        if not self.args.valve_loop:         # the valve closes its own loop
            self._wait_loop_closed()
        if self.args.reset_fault:
            self._reset_after_restart()
        response = self.call(self.enable, set_bool.Request(data=True))
        assert response.success, response.message
        # Also directly, in case the controller had not discovered valve/enable yet.
        assert self.call(self.valve_enable, set_bool.Request(data=True)).success
        target = self.args.supply_pa
        self.setpoint_pub.publish(pressure(fluid_pressure=target))
        self.spin_while_ticking(lambda: self.supply is not None
                                and abs(self.supply - target) < 1_500.0,
                                'the supply to reach %.0f Pa' % target)

    def _wait_loop_closed(self):
        """
        Wait until the bridge sends the controller's answers (its VALVE_COMMAND count grows).

        A node restarted by the test is discovered by the others within seconds; enabled
        before the controller's answers reach the bus, the valve (lockstep) waits for them
        and its watchdog trips. An operator would look at the same count on /diagnostics.
        """
        if not self.spin_until(lambda: self.commands_out is not None, LOOP_TIMEOUT):
            raise TimeoutError('no /diagnostics of the bridge within %g s' % LOOP_TIMEOUT)
        first = self.commands_out
        if not self.spin_until(lambda: self.commands_out > first, LOOP_TIMEOUT):
            raise TimeoutError('the bridge sent no controller command within %g s (%d sent); '
                               'its /diagnostics: %s' % (LOOP_TIMEOUT, first, self.diag_values))

    def _reset_after_restart(self):
        """
        Clear a safe state latched while a node was down, as an operator would.

        A trial interrupted by a bridge kill ends when the restarted bridge's valve/status
        or samples reach the controller (DDS discovery: seconds): wait until the controller
        is out of that trial, then reset if it latched its safe state.
        """
        if not self.spin_until(lambda: self.mode not in (None, 'trial'), MODE_TIMEOUT):
            raise TimeoutError('controller/mode still %r after %g s'
                               % (self.mode, MODE_TIMEOUT))
        if self.mode == 'safe':
            response = self.call(self.reset_fault, self._types[1].Request())
            assert response.success, response.message

    def trial(self):
        """Start one trial and return its RMSE [mm]."""
        _, trigger, _, _ = self._types
        n = len(self.rmse_mm)
        response = self.call(self.start, trigger.Request())
        assert response.success, response.message
        self.spin_while_ticking(lambda: len(self.rmse_mm) > n, 'a trial RMSE')
        return self.rmse_mm[-1]

    def learn(self, trials):
        """Run trials, each after the table the ilc learned from the one before."""
        curve = []
        for j in range(trials):
            events = self.table_events
            curve.append(self.trial())
            if j + 1 < trials:  # the ilc pushes its new table: wait for the controller
                self.spin_until(lambda: self.table_events > events, 10.0)
        return curve

    def row_peaks(self):
        """Return the largest magnitude of each row of the controller's table [A]."""
        request = self._types[3].Request(names=['table.pressures_pa', 'table.rows'])
        pressures, rows = self.call(self.get_params, request).values
        rows = list(rows.double_array_value)
        n = len(pressures.double_array_value)
        width = len(rows) // n if n else 0
        return [max((abs(x) for x in rows[k * width:(k + 1) * width]), default=0.0)
                for k in range(n)]

    def table_rows(self):
        """Return the controller's ``table.rows`` parameter (list of float)."""
        request = self._types[3].Request(names=['table.rows'])
        return list(self.call(self.get_params, request).values[0].double_array_value)

    def close(self):
        import rclpy
        self.node.destroy_node()
        rclpy.try_shutdown()


#: Poppet travel beyond the hold reference that tells the sniffer a trial's step is under way
#: (the paper reference opens from 0.04 to 0.32 mm) [m].
TRIGGER_M = 5e-5


def _sniff_watchdog(args, checker, bus, on_trigger, timeout=10.0):
    """
    Watch the bus (and ``/diagnostics``) from the step of a trial until the valve is SAFE.

    ``bus`` was opened before the trial was started, so the sniffer sees the loop from the
    start. ``on_trigger()`` is called at the first VALVE_STATE whose position is more than
    :data:`TRIGGER_M` beyond ``args.start`` (the trial's step is under way: the test kills a
    node then); until then the wait lasts as long as the valve's ticks on the bus advance
    (:class:`TickProgress`, as :meth:`_Checker.spin_while_ticking`); after it, ``timeout``
    [s] of wall time for the watchdog, which trips in wall time. Returns the epoch times of
    the last VALVE_COMMAND seen and of the first EMCY WATCHDOG frame and SAFE heartbeat
    after the trigger, ``ticks_after_trigger`` (ticks from the trigger to the last tick a
    command answered: how far the trial got) and the firmware state the bridge's diagnostics
    reported.
    """
    from poppet_valve_ros.can_codec import Emergency
    from poppet_valve_ros.can_codec import ErrorCode
    from poppet_valve_ros.can_codec import FirmwareState
    from poppet_valve_ros.can_codec import Heartbeat
    from poppet_valve_ros.can_codec import tick_delta
    from poppet_valve_ros.can_codec import ValveCommand
    from poppet_valve_ros.can_codec import ValveProtocol
    from poppet_valve_ros.can_codec import ValveState
    protocol = ValveProtocol(1)
    out = {'last_command': None, 'emcy_watchdog': None, 'safe_heartbeat': None,
           'diag_state': None, 'ticks_after_trigger': None}
    trigger_tick = last_tick = None
    progress = TickProgress(STALL_S)
    since = progress.mark()
    deadline = None
    while out['safe_heartbeat'] is None:
        if deadline is None:
            progress.check('the step of the trial on the bus', since, checker.budget_ticks)
        elif time.monotonic() > deadline:
            break
        msg = bus.recv(0.01)
        if msg is None:
            continue
        try:
            frame = protocol.decode(msg.arbitration_id, msg.data)
        except Exception:
            continue
        stamp = msg.timestamp or time.time()
        if isinstance(frame, ValveCommand):
            out['last_command'], last_tick = stamp, frame.tick
        elif trigger_tick is None:
            if isinstance(frame, ValveState):
                progress.see(frame.tick)
                if frame.position_m > args.start + TRIGGER_M:
                    trigger_tick = frame.tick
                    deadline = time.monotonic() + timeout
                    on_trigger()
        elif isinstance(frame, Emergency) and frame.error_code == ErrorCode.WATCHDOG:
            out['emcy_watchdog'] = out['emcy_watchdog'] or stamp
        elif isinstance(frame, Heartbeat) and frame.node_id == 1 and \
                frame.state == FirmwareState.SAFE:
            out['safe_heartbeat'] = stamp
    if last_tick is not None:
        out['ticks_after_trigger'] = tick_delta(last_tick, trigger_tick)
    checker.spin_until(lambda: checker.diag_state == 'SAFE', args.diag_timeout)
    out['diag_state'] = checker.diag_state
    return out


def checker_main(argv=None):
    """
    Run the checker: ``learn`` trials, ``watchdog`` (mid-trial kill) or ``resume``.

    ``learn N``: enable, set the supply, N trials, print ``{"rmse_mm": [...],
    "row_peaks": [...], "diagnostics": {...}}`` (the largest magnitude of each row of the
    controller's table, the last /diagnostics of the bridge of ``--node-id``).
    ``watchdog``: enable, set the supply, open a sniffing bus, start a trial, print
    ``MIDTRIAL <epoch>`` once the poppet's step shows on the bus, then sniff the bus for the
    watchdog trip (the test kills the controller or the bridge meanwhile) and print the
    times and the controller's ``table.rows`` read before the trial. ``resume``: the
    controller's ``table.rows`` and one trial. ``--reset-fault`` waits until
    ``controller/mode`` is out of a trial interrupted by a kill and calls
    ``controller/reset_fault`` if it is ``safe``; ``--diag-timeout`` bounds the wait for
    ``/diagnostics`` to report SAFE after the trip (0 when the bridge, its publisher, was
    killed).
    """
    import argparse
    parser = argparse.ArgumentParser(prog='stack_checker')
    parser.add_argument('action', choices=('learn', 'watchdog', 'resume'))
    parser.add_argument('--trials', type=int, default=4)
    parser.add_argument('--supply-pa', type=float, required=True)
    parser.add_argument('--interface', default='udp_multicast')
    parser.add_argument('--channel', default='239.74.163.2')
    parser.add_argument('--start', type=float, default=4e-5, help='hold reference [m]')
    parser.add_argument('--reset-fault', action='store_true',
                        help='call controller/reset_fault before controller/enable')
    parser.add_argument('--diag-timeout', type=float, default=3.0,
                        help='longest wait for /diagnostics to report SAFE [s]')
    parser.add_argument('--node-id', type=int, default=1,
                        help='valve whose bridge diagnostics count (1)')
    parser.add_argument('--valve-loop', action='store_true',
                        help='the nodes run in valve-loop mode (no per-tick commands)')
    parser.add_argument('--rate', type=float, default=2_000.0,
                        help='control tick rate of the valve [Hz] (its ticks measure waits)')
    if argv is None:
        from rclpy.utilities import remove_ros_args
        argv = remove_ros_args(sys.argv)[1:]
    args = parser.parse_args(argv)
    watch_parent()          # started by Processes: it ends with the test run
    checker = _Checker(args)
    try:
        checker.prepare()
        result = {}
        if args.action == 'learn':
            result['rmse_mm'] = checker.learn(args.trials)
            result['row_peaks'] = checker.row_peaks()
            checker.spin_until(lambda: False, 0.3)   # a fresh /diagnostics of its bridge
            result['diagnostics'] = checker.diag_values
        elif args.action == 'watchdog':
            import can
            _, trigger, _, _ = checker._types
            result['table_rows'] = checker.table_rows()
            bus = can.Bus(interface=args.interface, channel=args.channel)
            try:
                assert checker.call(checker.start, trigger.Request()).success
                result.update(_sniff_watchdog(
                    args, checker, bus,
                    lambda: print('MIDTRIAL %.6f' % time.time(), flush=True)))
            finally:
                bus.shutdown()
        else:
            result['table_rows'] = checker.table_rows()
            result['rmse_mm'] = [checker.trial()]
        print('RESULT ' + json.dumps(result), flush=True)
    finally:
        checker.close()
    return 0


if __name__ == '__main__':
    sys.exit(checker_main())
