"""
Reliability cases 4 and 10: heartbeat loss drives the controller to its safe state; lifecycle.

Test 4 runs the whole stack in one process (emulator thread, can_bridge, controller over a
python-can ``virtual`` channel, lockstep at 2 kHz,
:class:`~poppet_valve_ros.testing.rig.InProcessStack`),
stops the emulator's heartbeats while its samples go on, and times the valve's loss and the
controller's safe state from the last heartbeat sent. Test 10 cycles the bridge and the
controller through their lifecycle 100 times over the real ``change_state`` services and
counts threads, file descriptors and command frames; a twin sends SIGINT to active node
processes.
"""

import os
import signal
import subprocess
import sys
import time
import uuid

import can
from poppet_valve_ros.bridge.core import BridgeConfig
from poppet_valve_ros.can_codec import ValveProtocol
from poppet_valve_ros.launcher import ros_environment
from poppet_valve_ros.launcher import spawn_ros_process
from poppet_valve_ros.testing.rig import InProcessStack
from poppet_valve_ros.testing.rig import wait_for
import pytest

rclpy = pytest.importorskip('rclpy')

from lifecycle_msgs.msg import Transition  # noqa: E402,I100 (needs rclpy)
from lifecycle_msgs.srv import ChangeState  # noqa: E402
from rclpy.qos import DurabilityPolicy  # noqa: E402
from rclpy.qos import QoSProfile  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import String  # noqa: E402
from std_srvs.srv import SetBool  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.reliability]

#: Heartbeat silence after which the bridge declares the valve lost [s]: its default, asked
#: for explicitly (the test stack's own is longer).
LOST_TIMEOUT = BridgeConfig.valve_lost_timeout
#: Margin for detection beyond the timeout: the bridge's poll period plus scheduling [s].
DETECT_MARGIN = 0.1
#: Margin from the loss declaration to the controller's safe state (one valve/status) [s].
SAFE_MARGIN = 0.25


def test_heartbeat_loss_latches_the_controller_safe_until_reset(reliability_figure):
    """Heartbeats stop (samples go on): valve lost, controller safe at 0 A, reset resumes."""
    stack = InProcessStack(2_000.0, bridge_params={'valve_lost_timeout': LOST_TIMEOUT}).open()
    modes = []
    stack.checker.create_subscription(
        String, 'controller/mode', lambda m: modes.append((time.monotonic(), m.data)),
        QoSProfile(depth=10, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    commands = []
    stack.checker.create_subscription(
        JointState, 'valve/current_command',
        lambda m: commands.append((time.monotonic(), m.effort[0])), 100)
    lost, safe, valve_safe, refused = [], [], [], []
    try:
        stack.enable()
        for _ in range(3):
            assert wait_for(lambda: modes and modes[-1][1] == 'hold', 10.0), modes[-3:]
            assert wait_for(lambda: stack.firmware.state.name == 'ACTIVE', 10.0)
            # Nothing is declared lost before the first heartbeat: wait for one.
            assert wait_for(lambda: stack.bridge.core.valve.status == 'alive', 5.0)
            assert wait_for(lambda: stack.controller.supervisor.status.liveness == 'alive', 5.0)
            losses = stack.bridge.core.valve.losses
            n_modes = len(modes)
            stack.firmware.heartbeats_enabled = False
            assert wait_for(lambda: stack.bridge.core.valve.losses > losses, 5.0), 'not lost'
            assert wait_for(lambda: any(m == 'safe' for _, m in modes[n_modes:]), 5.0), \
                modes[n_modes:]
            last_beat = stack.firmware.last_heartbeat_s
            lost.append(stack.bridge.core.valve.lost_at - last_beat)
            t_safe = next(t for t, m in modes[n_modes:] if m == 'safe')
            safe.append(t_safe - last_beat)
            # The controller answers with 0 A and the bridge disables the valve.
            assert wait_for(lambda: stack.firmware.state.name == 'READY', 5.0), \
                stack.firmware.state
            valve_safe.append(time.monotonic() - last_beat)
            assert wait_for(lambda: any(t > t_safe + 0.05 for t, _ in commands), 5.0)
            after = [u for t, u in commands if t > t_safe + 0.05]
            assert after and all(u == 0.0 for u in after), after[:5]
            # Latched: enable is refused until reset, even once heartbeats are back.
            stack.firmware.heartbeats_enabled = True
            assert wait_for(lambda: stack.bridge.core.valve.status == 'alive', 5.0)
            assert wait_for(lambda: stack.controller.supervisor.status.liveness == 'alive', 5.0)
            answer = stack.call(SetBool, 'controller/enable', SetBool.Request(data=True))
            refused.append(not answer.success and 'reset_fault' in answer.message)
            assert stack.call(Trigger, 'controller/reset_fault', Trigger.Request()).success
            assert stack.call(SetBool, 'controller/enable', SetBool.Request(data=True)).success
            assert wait_for(lambda: stack.firmware.state.name == 'ACTIVE', 10.0)
    finally:
        stack.close()
    limit = LOST_TIMEOUT + DETECT_MARGIN
    reliability_figure(4, 'heartbeat stops (3 times): valve lost after / controller safe '
                       'after the last heartbeat',
                       'worst %.0f ms / %.0f ms; valve out of ACTIVE after %.0f ms; enable '
                       'refused until reset %d/3' % (max(lost) * 1e3, max(safe) * 1e3,
                                                     max(valve_safe) * 1e3, sum(refused)),
                       'lost <= %.0f ms (valve_lost_timeout %.0f ms + %.0f ms), safe <= '
                       'lost + %.0f ms' % (limit * 1e3, LOST_TIMEOUT * 1e3,
                                           DETECT_MARGIN * 1e3, SAFE_MARGIN * 1e3))
    assert all(LOST_TIMEOUT < t <= limit for t in lost), lost
    assert all(s - t <= SAFE_MARGIN for s, t in zip(safe, lost)), (safe, lost)
    assert all(refused)
    assert stack.controller.safe_latches == 3


# -- lifecycle ---------------------------------------------------------------------------


def _fds():
    """Return the open file descriptors of this process as (number, target) pairs."""
    fds = set()
    for name in os.listdir('/proc/self/fd'):
        try:
            fds.add((name, os.readlink('/proc/self/fd/' + name)))
        except OSError:     # the listing's own descriptor, closed meanwhile
            pass
    return fds


def _threads():
    """Return the thread ids of this process (native threads: Python's and DDS's)."""
    return set(os.listdir('/proc/self/task'))


class LifecycleRig:
    """Bridge and controller (autostart off), an emulator thread and a frame listener."""

    def __init__(self):
        self.stack = InProcessStack(2_000.0, bridge_params={'autostart': False},
                                    controller_params={'autostart': False}).open()
        self.bridge, self.controller = self.stack.bridge, self.stack.controller
        self.checker = self.stack.checker
        self.listener = can.Bus(interface='virtual', channel=self.stack.channel)
        self.commands = self.checker.create_publisher(JointState, 'valve/current_command', 10)
        self.stamps = []
        self.checker.create_subscription(JointState, 'valve/state', self._on_state, 10)
        self.protocol = ValveProtocol(1)
        self._command_id = self.protocol.arbitration_id('VALVE_COMMAND')

    def _on_state(self, msg):
        self.stamps.append(msg.header.stamp)

    def change(self, node, transition):
        request = ChangeState.Request(transition=Transition(id=transition))
        return self.stack.call(ChangeState, '%s/change_state' % node, request).success

    def drain_commands(self):
        """Return the VALVE_COMMAND frames received since the last call."""
        frames = []
        while True:
            msg = self.listener.recv(0.0)
            if msg is None:
                return frames
            if msg.arbitration_id == self._command_id:
                frames.append(msg)

    def close(self):
        self.stack.close()
        self.listener.shutdown()


def test_100_lifecycle_cycles_leave_threads_and_fds_flat(reliability_figure):
    """configure/activate/deactivate/cleanup x 100: no leak, no command while inactive."""
    rig = LifecycleRig()
    sent_inactive = cycles = 0
    try:
        def cycle(probe_inactive):
            nonlocal sent_inactive
            for node in ('can_bridge', 'controller'):
                assert rig.change(node, Transition.TRANSITION_CONFIGURE)
            # Configured but inactive: a command naming a live sample must not leave.
            if probe_inactive:
                assert wait_for(lambda: rig.bridge.core.stamps.newest() is not None, 5.0)
                rig.drain_commands()
                n = rig.bridge.rejected_inactive
                stamp = rig.bridge.core.stamps.newest()[0]
                msg = JointState(effort=[0.1])
                msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 10**9)
                rig.commands.publish(msg)
                assert wait_for(lambda: rig.bridge.rejected_inactive > n, 5.0)
                sent_inactive += len(rig.drain_commands())
            for node in ('can_bridge', 'controller'):
                assert rig.change(node, Transition.TRANSITION_ACTIVATE)
            assert rig.bridge.is_active and rig.controller.is_active
            for node in ('controller', 'can_bridge'):
                assert rig.change(node, Transition.TRANSITION_DEACTIVATE)
            rig.drain_commands()                  # the bridge's DISABLE on deactivate
            for node in ('controller', 'can_bridge'):
                assert rig.change(node, Transition.TRANSITION_CLEANUP)
            assert rig.bridge.core is None and rig.controller.loop is None
        cycle(True)                               # warm up: first-use allocations
        # What the cycles leave behind: threads and descriptors alive after them that were
        # not before (earlier tests' threads may end meanwhile: not counted either way).
        fds, threads = _fds(), _threads()
        for j in range(100):
            cycle(j % 10 == 0)
            cycles += 1
        time.sleep(0.2)
        fds_after, threads_after = _fds(), _threads()
        new_threads, new_fds = threads_after - threads, fds_after - fds
        commands_unconfigured = rig.bridge.rejected_inactive
    finally:
        rig.close()
    reliability_figure(10, '100 lifecycle cycles of can_bridge and controller (change_state '
                       'services)', 'threads %d -> %d (%d new left), fds %d -> %d (%d new '
                       'left); command frames while inactive %d (of 11 probes; %d refused in '
                       'all)' % (len(threads), len(threads_after), len(new_threads), len(fds),
                                 len(fds_after), len(new_fds), sent_inactive,
                                 commands_unconfigured), 'flat (0 new left); 0 frames')
    assert cycles == 100
    assert not new_threads and not new_fds, (new_threads, new_fds)
    assert sent_inactive == 0


@pytest.mark.parametrize('node', ['can_bridge', 'controller'])
def test_sigint_while_active_exits_cleanly(node, reliability_figure):
    """An active node process stops on SIGINT with status 0 and no traceback."""
    env = ros_environment()
    env['PYTHONUNBUFFERED'] = '1'
    script = os.path.join(os.path.dirname(sys.executable), node)
    args = [script, '--ros-args', '-p', 'can_channel:=sigint_%s' % uuid.uuid4().hex[:6]] \
        if node == 'can_bridge' else [script]
    proc = spawn_ros_process(args, env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             text=True)
    try:
        # Up once it says so: its first log line comes when it is built (imports done, which
        # a loaded machine may take seconds for); autostart configures and activates it
        # right after, in the same constructor. A fixed wait sent SIGINT into an import.
        first = proc.stdout.readline()
        assert first and proc.poll() is None, first + proc.stdout.read()
        time.sleep(1.0)
        assert proc.poll() is None, proc.stdout.read()
        started = time.monotonic()
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=15.0)
        elapsed = time.monotonic() - started
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    reliability_figure(10, 'SIGINT to an active %s process' % node,
                       'exit %d after %.2f s, traceback %s' % (
                           proc.returncode, elapsed, 'Traceback' in out), 'exit 0, none')
    assert proc.returncode == 0, out
    assert 'Traceback' not in out, out
