r"""
Reliability case 6, run as a script: the CAN bus vanishes for a while under a running stack.

One process holds the emulator (a thread), the can_bridge and controller nodes, a checker
node (:class:`~poppet_valve_ros.testing.rig.InProcessStack`) that keeps publishing commands
naming the last sample seen before the outage, and a listener bus that records every frame.
The bus is the real python-can interface of the command line (``udp_multicast`` inside a
private network namespace, or ``socketcan`` on vcan); the outage is made by the real network
device going down (``--down``) for ``--outage`` seconds and coming back (``--up``). Prints
one JSON object with the figures.

Run by test/test_reliability_bus_outage.py; usable by hand inside a namespace::

    python test/bus_outage.py --interface udp_multicast --channel 239.74.163.4 \\
        --down 'ip link set lo down' --up 'ip link set lo up; ip route add 224.0.0.0/4 dev lo'
"""

import argparse
import json
import subprocess
import sys
import threading
import time

import can
from poppet_valve_ros.bridge.core import BridgeConfig
from poppet_valve_ros.can_codec import FrameDecodeError
from poppet_valve_ros.can_codec import ValveMode
from poppet_valve_ros.can_codec import ValveProtocol
from poppet_valve_ros.testing.rig import AMBIENT_PA
from poppet_valve_ros.testing.rig import InProcessStack
from poppet_valve_ros.testing.rig import wait_for
from sensor_msgs.msg import FluidPressure
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool
from std_srvs.srv import Trigger

RATE_HZ = 2_000.0
#: Command deadline of the bridge in this run [s] (lockstep in one process: generous).
DEADLINE_S = 0.2
#: Heartbeat silence after which the bridge declares the valve lost [s]: its default (the
#: test stack's own is longer), so that the outage is declared a loss.
LOST_TIMEOUT_S = BridgeConfig.valve_lost_timeout


class Recorder:
    """A listener bus: every VALVE_STATE tick and VALVE_COMMAND with its arrival time."""

    def __init__(self, bus):
        self.bus = bus
        self.protocol = ValveProtocol(1)
        self.state_id = self.protocol.arbitration_id('VALVE_STATE')
        self.command_id = self.protocol.arbitration_id('VALVE_COMMAND')
        self.states = []        # (time, tick)
        self.commands = []      # (time, tick, mode, current)
        self.undecodable = 0
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(0.05)
            except (can.CanError, OSError, ValueError):
                time.sleep(0.01)
                continue
            if msg is None:
                continue
            now = time.monotonic()
            if msg.arbitration_id not in (self.state_id, self.command_id):
                continue
            try:
                frame = self.protocol.decode(msg.arbitration_id, msg.data)
            except FrameDecodeError:
                self.undecodable += 1
                continue
            if msg.arbitration_id == self.state_id:
                self.states.append((now, frame.tick))
            else:
                self.commands.append((now, frame.tick, frame.mode, frame.current_a))

    def stop(self):
        self._stop.set()
        self.thread.join(2.0)


def run(args):
    stale = {'stamp': None, 'sent': 0}

    def make_checker(checker):
        publisher = checker.create_publisher(JointState, 'valve/current_command', 10)

        def keep_publishing():
            if stale['stamp'] is not None:
                msg = JointState(effort=[0.3])
                msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stale['stamp'], 10**9)
                publisher.publish(msg)
                stale['sent'] += 1
        checker.create_timer(0.005, keep_publishing)

    # Watchdog 1 s: it trips within the outage, and no host stall of a loaded machine trips
    # it after the recovery (the default 0.2 s did once, in a full test run).
    # Idle pace 200 Hz: after the outage the valve waits in READY for the host, which runs
    # emulator, bridge, controller, checker and recorder in this one process. At the default
    # 1 kHz idle pace that host fell ever further behind and the firmware refused its answers
    # as stale (older than its 0.1 s idle window): the valve never re-enabled. The test is of
    # the bus outage, not of a one-process host's speed; this gives the host that slack.
    # One EventsExecutor, as the nodes' own mains use: a SingleThreadedExecutor rebuilding the
    # wait set of three nodes held the GIL so much that the emulator thread of this process
    # missed heartbeats (valve lost at start, in a full test run).
    stack = InProcessStack(RATE_HZ, interface=args.interface, channel=args.channel,
                           firmware_config={'watchdog_s': 1.0, 'idle_rate_hz': 200.0},
                           bridge_params={'command_deadline': DEADLINE_S,
                                          'valve_lost_timeout': LOST_TIMEOUT_S},
                           events_executor=True, checker_setup=make_checker)
    listener = can.Bus(interface=args.interface, channel=args.channel)
    recorder = Recorder(listener)
    stack.open()
    firmware, bridge, controller = stack.firmware, stack.bridge, stack.controller
    call = stack.call
    setpoint = stack.setpoint

    out = {}
    try:
        assert call(SetBool, 'controller/enable', SetBool.Request(data=True)).success
        setpoint.publish(FluidPressure(fluid_pressure=AMBIENT_PA + 50_000.0))
        assert wait_for(lambda: firmware.state.name == 'ACTIVE'
                        and bridge.core.valve.status == 'alive', 10.0), 'not running'
        time.sleep(0.5)
        core = bridge.core
        configures = bridge.transitions['configure']
        stale['stamp'] = core.stamps.newest()[0]       # from now on: a stale command stream
        t_down = time.monotonic()
        subprocess.run(args.down, shell=True, check=True)
        time.sleep(args.outage)
        during = core.bus_state.state
        subprocess.run(args.up, shell=True, check=True)
        t_up = time.monotonic()
        assert wait_for(lambda: bridge.supervisor.state == 'open'
                        and core.bus_state.state == 'active'
                        and core.valve.status == 'alive', 15.0), (
            bridge.supervisor.state, core.bus_state.state, core.valve.status)
        t_open = time.monotonic()
        # The first sample after the outage, seen by the bridge.
        n_states = sum(1 for t, _ in recorder.states if t > t_up)
        assert wait_for(lambda: any(t > t_up for t, _ in recorder.states), 10.0), (
            recorder.thread.is_alive(), len(recorder.states), recorder.states[-1:], t_up)
        t_first_state = next(t for t, _ in recorder.states if t > t_up)
        time.sleep(0.5)
        out['safe_reason'] = controller.safe_reason
        # Recover: reset the latched safe state and enable again.
        reset = call(Trigger, 'controller/reset_fault', Trigger.Request())
        enable = call(SetBool, 'controller/enable', SetBool.Request(data=True))
        resumed = wait_for(lambda: firmware.state.name == 'ACTIVE', 10.0)
        out['after_resume'] = {
            'firmware': firmware.state.name, 'fault': str(firmware.fault_code),
            'firmware_rejects': {k: v for k, v in firmware.rejects().items() if v},
            'bridge_mode': core.mode.name, 'pending': str(core._pending_mode),
            'rearming': core._rearming, 'controller': controller._mode_name(),
            'safe_reason': controller.safe_reason,
            'last_state': str(core.last_state)}
        time.sleep(0.3)
        stale['stamp'] = None
        # Judge every command frame after the outage began.
        states = list(recorder.states)
        after = [c for c in recorder.commands if c[0] > t_down]
        stale_frames, first, examples = 0, None, []
        for t, tick, mode, current in after:
            # Fresh: the sample it names was on the bus within the deadline before it (the
            # listener's receive times stand for the bridge's).
            seen = [ts for ts, k in states if k == tick and ts <= t]
            fresh = bool(seen) and t - seen[-1] <= DEADLINE_S
            safe = mode is ValveMode.DISABLE and current == 0.0
            if first is None:
                first = 'fresh' if fresh else 'safe' if safe else 'STALE'
            if not fresh:
                stale_frames += 1
                examples.append((round(t - t_up, 4), tick, mode.name, current))
        out.update({
            'interface': args.interface, 'outage_s': args.outage, 'bus_state_during': during,
            'reconnect_s': t_open - t_up, 'first_state_after_s': t_first_state - t_up,
            'states_before_open': n_states, 'reconnects': bridge.supervisor.reconnects,
            'bus_failures': bridge.supervisor.bus_failures,
            'open_failures': bridge.supervisor.open_failures,
            'node_restarts': bridge.transitions['configure'] - configures,
            'commands_after': len(after), 'first_command_after': first,
            'stale_frames_sent': stale_frames, 'stale_examples': examples[:5],
            'stale_commands_published': stale['sent'],
            'rejected': {k: v for k, v in core.cmd_rejected.snapshot().items() if v},
            'firmware_stale': firmware.rejects()['rx_stale'],
            'reset_ok': reset.success, 'enable_ok': enable.success, 'resumed': resumed,
        })
    finally:
        stack.close()
        recorder.stop()
        listener.shutdown()
    print(json.dumps(out))
    return 0


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--interface', required=True)
    parser.add_argument('--channel', required=True)
    parser.add_argument('--down', required=True, help='shell command that removes the bus')
    parser.add_argument('--up', required=True, help='shell command that restores it')
    parser.add_argument('--outage', type=float, default=2.0, help='[s]')
    return run(parser.parse_args(argv))


if __name__ == '__main__':
    sys.exit(main())
