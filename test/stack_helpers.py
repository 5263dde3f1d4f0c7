"""
The checker process of ``test_stack_processes``, run as a script.

A ROS node in the test's namespace that drives the controller and prints one JSON line
(see :func:`checker_main`); its waits and calls are those of
:mod:`poppet_valve_ros.testing.rig`. Imports no rclpy at module level.
"""

import json
import sys
import time

from poppet_valve_ros.testing.rig import call_client
from poppet_valve_ros.testing.rig import spin_until

#: Longest wait of the checker's ``--reset-fault`` for the controller to leave a trial [s].
MODE_TIMEOUT = 30.0
#: Longest wait for the bridge to send the controller's answers (discovery after a restart) [s].
LOOP_TIMEOUT = 60.0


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
        self.diag_state = self.mode = self.commands_out = None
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
        if msg.node.rstrip('/').endswith('controller') and any(
                p.name == 'table.rows' for p in msg.changed_parameters + msg.new_parameters):
            self.table_events += 1

    def _on_supply(self, msg):
        self.supply = msg.fluid_pressure

    def _on_mode(self, msg):
        self.mode = msg.data

    def _on_diag(self, msg):
        for status in msg.status:
            for kv in status.values:
                self.diag_values[kv.key] = kv.value
                if kv.key == 'valve/firmware state':
                    self.diag_state = kv.value
                elif kv.key == 'frames/out VALVE_COMMAND':
                    self.commands_out = int(kv.value)

    def spin_until(self, predicate, timeout):
        return bool(spin_until(self.executor, predicate, timeout, 0.02))

    def call(self, client, request, timeout=20.0):
        return call_client(client, request, timeout, self.executor)

    def prepare(self):
        """Enable the controller (and with it the valve) and set the supply."""
        set_bool, _, pressure, _ = self._types
        # The controller forwards enable to valve/enable once it sees that service.
        if not self.spin_until(self.valve_enable.service_is_ready, 30.0):
            raise TimeoutError('valve/enable not available')
        self.spin_until(lambda: False, 0.5)  # let the controller discover it too
        self._wait_loop_closed()
        if self.args.reset_fault:
            self._reset_after_restart()
        response = self.call(self.enable, set_bool.Request(data=True))
        assert response.success, response.message
        # Also directly, in case the controller had not discovered valve/enable yet.
        assert self.call(self.valve_enable, set_bool.Request(data=True)).success
        target = self.args.supply_pa
        self.setpoint_pub.publish(pressure(fluid_pressure=target))
        if not self.spin_until(lambda: self.supply is not None
                               and abs(self.supply - target) < 1_500.0, 30.0):
            raise TimeoutError('supply %r Pa did not reach %r Pa' % (self.supply, target))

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

    def trial(self, timeout=40.0):
        """Start one trial and return its RMSE [mm]."""
        _, trigger, _, _ = self._types
        n = len(self.rmse_mm)
        response = self.call(self.start, trigger.Request())
        assert response.success, response.message
        if not self.spin_until(lambda: len(self.rmse_mm) > n, timeout):
            raise TimeoutError('no trial RMSE within %g s' % timeout)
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


def _sniff_watchdog(args, checker, bus, on_trigger, trigger_timeout=60.0, timeout=10.0):
    """
    Watch the bus (and ``/diagnostics``) from the step of a trial until the valve is SAFE.

    ``bus`` was opened before the trial was started, so the sniffer sees the loop from the
    start. ``on_trigger()`` is called at the first VALVE_STATE whose position is more than
    :data:`TRIGGER_M` beyond ``args.start`` (the trial's step is under way: the test kills a
    node then). Returns the epoch times of the last VALVE_COMMAND seen and of the first
    EMCY WATCHDOG frame and SAFE heartbeat after the trigger, ``ticks_after_trigger`` (ticks
    from the trigger to the last tick a command answered: how far the trial got) and the
    firmware state the bridge's diagnostics reported.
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
    deadline = time.monotonic() + trigger_timeout
    while time.monotonic() < deadline and out['safe_heartbeat'] is None:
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
            if isinstance(frame, ValveState) and frame.position_m > args.start + TRIGGER_M:
                trigger_tick = frame.tick
                deadline = time.monotonic() + timeout
                on_trigger()
        elif isinstance(frame, Emergency) and frame.error_code == ErrorCode.WATCHDOG:
            out['emcy_watchdog'] = out['emcy_watchdog'] or stamp
        elif isinstance(frame, Heartbeat) and frame.node_id == 1 and \
                frame.state == FirmwareState.SAFE:
            out['safe_heartbeat'] = stamp
    if trigger_tick is None:
        raise TimeoutError('the trial did not start (no step seen on the bus)')
    if last_tick is not None:
        out['ticks_after_trigger'] = tick_delta(last_tick, trigger_tick)
    checker.spin_until(lambda: checker.diag_state == 'SAFE', args.diag_timeout)
    out['diag_state'] = checker.diag_state
    return out


def checker_main(argv=None):
    """
    Run the checker: ``learn`` trials, ``watchdog`` (mid-trial kill) or ``resume``.

    ``learn N``: enable, set the supply, N trials, print ``{"rmse_mm": [...]}``.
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
    args = parser.parse_args(argv)
    checker = _Checker(args)
    try:
        checker.prepare()
        result = {}
        if args.action == 'learn':
            result['rmse_mm'] = checker.learn(args.trials)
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
