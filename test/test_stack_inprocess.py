"""
The whole stack in one process: emulator, can_bridge, controller and ilc over ``virtual``.

The firmware emulator (:class:`ValveFirmware`) runs on a thread of its own over a python-can
``virtual`` channel; the can_bridge, controller and ilc nodes and a checker node share one
SingleThreadedExecutor on another thread (rclpy 7.1.6's EventsExecutor deadlocks when the
bridge's reader thread publishes into subscriptions of its own process). Every sample goes
emulator -> CAN frame -> bridge -> ``valve/state`` -> controller -> ``valve/current_command``
-> bridge -> CAN frame -> emulator, in lockstep. In one process this runs at ~500 ticks/s,
so the 16 kHz test closes one trial only; learning runs the whole stack at 2 kHz.
"""

import math
import threading
import time
import uuid

import can
import numpy as np
from poppet_valve_ros.firmware.emulator import FirmwareConfig
from poppet_valve_ros.firmware.emulator import ValveFirmware
from poppet_valve_ros.references import paper_reference
import pytest

rclpy = pytest.importorskip('rclpy')

from poppet_valve_ros.nodes.can_bridge import CanBridge  # noqa: E402,I100 (needs rclpy)
from poppet_valve_ros.nodes.controller import Controller  # noqa: E402
from poppet_valve_ros.nodes.ilc import Ilc  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import FluidPressure  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402
from std_srvs.srv import SetBool  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402
from stack_helpers import offline_curve  # noqa: E402
from stack_helpers import offline_trial  # noqa: E402
from stack_helpers import wait_for  # noqa: E402

pytestmark = pytest.mark.ros

SEED = 3
AMBIENT_PA = 101_325.0
#: Longest wall time of one trial in one process at 16 kHz (5,600 ticks at ~500/s) [s].
TRIAL_TIMEOUT = 90.0


class Stack:
    """Emulator thread, bridge, controller, ilc and a checker node in one process."""

    def __init__(self, context, rate_hz, seed=SEED, supply_gauge_pa=0.0, ilc=False,
                 controller_params=(), ilc_params=(), watchdog_s=1.0):
        self.channel = 'stack_%s' % uuid.uuid4().hex[:8]
        self.bus = can.Bus(interface='virtual', channel=self.channel)
        # watchdog_s: lockstep waits for every command, and a stall of a loaded machine
        # must not trip the valve into SAFE (which latches the controller's safe state).
        self.firmware = ValveFirmware(self.bus, FirmwareConfig(
            rate_hz=rate_hz, seed=seed, initial_supply_pa=AMBIENT_PA + supply_gauge_pa,
            watchdog_s=watchdog_s,
            initial_position_m=paper_reference(rate_hz).start))
        self.nodes = [CanBridge(context=context, parameter_overrides=[
            Parameter('can_channel', value=self.channel),
            Parameter('tick_rate', value=float(rate_hz)),
            Parameter('command_deadline', value=1.0)])]  # lockstep: no late commands
        self.bridge = self.nodes[0]
        self.controller = Controller(context=context, parameter_overrides=[
            Parameter('sample_rate_hz', value=float(rate_hz))] + list(controller_params))
        self.nodes.append(self.controller)
        self.ilc = None
        if ilc:
            self.ilc = Ilc(context=context, parameter_overrides=list(ilc_params))
            self.nodes.append(self.ilc)
        self.checker = rclpy.create_node('checker_%s' % uuid.uuid4().hex[:8], context=context)
        self.nodes.append(self.checker)
        self.rmse_mm, self.supply = [], None
        self.checker.create_subscription(Float64, 'controller/trial_rmse',
                                         lambda m: self.rmse_mm.append(m.data * 1e3), 10)
        self.checker.create_subscription(FluidPressure, 'supply/pressure', self._on_supply, 10)
        self.setpoint = self.checker.create_publisher(FluidPressure, 'supply/setpoint', 10)
        self.executor = SingleThreadedExecutor(context=context)
        for node in self.nodes:
            self.executor.add_node(node)
        self.spinner = threading.Thread(target=self.executor.spin, daemon=True)
        self.spinner.start()
        self.emulator = threading.Thread(target=self.firmware.run, daemon=True)
        self.emulator.start()

    def _on_supply(self, msg):
        self.supply = msg.fluid_pressure

    def call(self, srv, name, request, timeout=10.0):
        """Call a service of the graph from the checker node."""
        client = self.checker.create_client(srv, name)
        assert client.wait_for_service(timeout_sec=timeout), name
        future = client.call_async(request)
        assert wait_for(future.done, timeout), 'no answer from %s' % name
        return future.result()

    def enable(self, supply_pa=AMBIENT_PA):
        """Enable the controller (it enables the valve) and set the supply [Pa abs.]."""
        valve_enable = self.checker.create_client(SetBool, 'valve/enable')
        assert valve_enable.wait_for_service(timeout_sec=10.0)
        assert wait_for(self.controller._valve_enable.service_is_ready, 10.0)
        assert self.call(SetBool, 'controller/enable', SetBool.Request(data=True)).success
        assert wait_for(lambda: self.bridge.core.last_state is not None
                        and self.bridge.core.last_state.enabled, 10.0), 'valve not enabled'
        self.setpoint.publish(FluidPressure(fluid_pressure=supply_pa))
        assert wait_for(lambda: self.supply is not None and abs(self.supply - supply_pa) < 1_500,
                        20.0), 'supply %r Pa, setpoint %r Pa' % (self.supply, supply_pa)

    def trial(self, timeout=TRIAL_TIMEOUT):
        """Start one trial over the service and return its RMSE [mm]."""
        n = len(self.rmse_mm)
        assert self.call(Trigger, 'controller/start_trial', Trigger.Request()).success
        assert wait_for(lambda: len(self.rmse_mm) > n, timeout, 0.02), 'no trial finished'
        return self.rmse_mm[-1]

    def close(self):
        self.firmware.stop()
        self.emulator.join(5.0)
        self.executor.shutdown(timeout_sec=2.0)
        self.spinner.join(5.0)
        for node in self.nodes:
            node.destroy_node()
        self.bus.shutdown()


@pytest.mark.slow
def test_trial_through_bridge_at_16khz_matches_offline(context):
    """One feedback-only trial at 16 kHz through emulator, CAN, bridge and DDS."""
    stack = Stack(context, 16_000.0)
    try:
        stack.enable()
        ticks, started = stack.firmware.tick, time.monotonic()
        rmse = stack.trial()
        ticks, elapsed = stack.firmware.tick - ticks, time.monotonic() - started
        trips, rejects = stack.firmware.watchdog_trips, stack.firmware.rejects()
        cmd_rejected = stack.bridge.core.cmd_rejected.total()
        record_ok = stack.controller.loop.trial_id == 1
    finally:
        stack.close()
    offline = offline_trial(SEED)
    print(f'\n16 kHz through the bridge: {ticks} ticks in {elapsed:.1f} s '
          f'({ticks / elapsed:.0f}/s); RMSE {rmse:.5f} mm, offline bench (seed {SEED}) '
          f'{offline:.5f} mm ({100 * (rmse - offline) / offline:+.1f} %); '
          f'firmware rejects {rejects}')
    assert record_ok and math.isfinite(rmse)
    assert trips == 0 and cmd_rejected == 0
    assert abs(rmse - offline) <= 0.15 * offline


@pytest.mark.slow
def test_ilc_node_learns_a_row_through_bridge_at_2khz(context, tmp_path):
    """
    The ilc node learns the 0.25 MPa row through the real bridge; the RMSE falls.

    The whole stack runs at 2 kHz lockstep (emulator, bridge ``tick_rate``, controller
    ``sample_rate_hz``; the PID is stable there, phase margin 42 deg) so that four trials
    stay short; the emulator boots with its supply at the pressure and the checker sets the
    same setpoint through ``supply/setpoint``.
    """
    rate, p_mpa, trials = 2_000.0, 0.25, 4
    table_file = str(tmp_path / 'learned.yaml')
    stack = Stack(context, rate, supply_gauge_pa=p_mpa * 1e6, ilc=True, ilc_params=[
        Parameter('table_file', value=table_file),
        Parameter('patience', value=trials + 1)])
    curve = []
    try:
        stack.enable(AMBIENT_PA + p_mpa * 1e6)
        ilc = stack.ilc
        for j in range(trials):
            curve.append(stack.trial())
            # The next trial runs with the table learned from this one.
            assert wait_for(lambda: len(ilc.outcomes) == j + 1 and ilc.accepted == ilc.pushed,
                            10.0)
        actions = [o.action for o in ilc.outcomes]
        learned = ilc.learner.table
        applied = np.asarray(stack.controller.get_parameter('table.rows').value)
    finally:
        stack.close()
    offline = offline_curve(SEED, p_mpa, trials - 1, rate)
    print('\ntrial  through the bridge RMSE [mm]  offline bench [mm] (2 kHz, seed %d)' % SEED)
    for j, (a, b) in enumerate(zip(curve, offline)):
        print(f'{j:5d}  {a:27.5f}  {b:18.5f}')
    print('ilc actions:', actions)
    assert actions[:trials - 1] == ['updated'] * (trials - 1)
    assert curve[-1] < 0.5 * curve[0]
    assert all(b < curve[0] for b in curve[1:])
    row = int(np.argmin(np.abs(np.asarray(learned.pressures_pa) - p_mpa * 1e6)))
    assert np.any(learned.rows[row] != 0.0)
    assert np.array_equal(applied, learned.rows.reshape(-1))  # pushed to the controller
