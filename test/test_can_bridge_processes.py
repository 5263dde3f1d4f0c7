"""
can_bridge as a process with valve_sim and a checker process: udp_multicast in a netns, vcan0.

All three processes run inside the private network namespace of the ``netns`` fixture (the
ROS ones through :func:`~poppet_valve_ros.launcher.spawn_ros_process` with the test's
localhost-only environment), so neither DDS nor udp_multicast leaves its loopback. The
bridge runs its default EventsExecutor. The checker (this file run as a script) enables the
valve, answers every ``valve/state`` for N ticks and prints a JSON summary.
"""

import json
import signal
import subprocess
import sys
import time

from poppet_valve_ros.launcher import ros_environment
from poppet_valve_ros.launcher import spawn_ros_process
from poppet_valve_ros.testing.rig import call_service
from poppet_valve_ros.testing.rig import script
from poppet_valve_ros.testing.rig import spin_until
import pytest

#: IPv4 multicast group of the udp_multicast bus (routed to lo inside the namespace).
GROUP = '239.74.163.2'
#: Ticks the checker closes the loop for.
TICKS = 300
#: Longest checker run [s].
CHECK_TIMEOUT = 90.0


def run_checker(ticks):
    """Enable the valve, echo ``ticks`` ACTIVE samples, print a JSON summary (subprocess)."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState
    from std_srvs.srv import SetBool
    rclpy.init()
    node = rclpy.create_node('bridge_checker')
    seen = []
    pub = node.create_publisher(JointState, 'valve/current_command', 10)

    def on_state(msg):
        out = JointState(effort=[0.0])
        out.header.stamp = msg.header.stamp
        pub.publish(out)
        seen.append((msg.header.stamp.sec, msg.header.stamp.nanosec, msg.position[0]))
    node.create_subscription(JointState, 'valve/state', on_state, 10)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    deadline = time.monotonic() + CHECK_TIMEOUT
    try:            # discovery, then the answer: 30 s each at most
        enabled = call_service(node, SetBool, 'valve/enable', SetBool.Request(data=True),
                               30.0, executor).success
    except TimeoutError:
        enabled = False
    start = len(seen)
    started = time.monotonic()
    spin_until(executor, lambda: len(seen) >= start + ticks, deadline - started, 0.1)
    elapsed = time.monotonic() - started
    stamps = [s * 10**9 + ns for s, ns, _ in seen[start:]]
    print(json.dumps({'enabled': bool(enabled),
                      'samples': len(seen) - start, 'seconds': elapsed,
                      'increasing': stamps == sorted(stamps)}))
    node.destroy_node()
    rclpy.try_shutdown()


def _loop(popen, interface, channel):
    env = ros_environment()
    sim = popen([script('valve_sim'), '--interface', interface, '--channel',
                 channel, '--seed', '5'], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                text=True)
    bridge = popen([script('can_bridge'), '--ros-args', '-p',
                    'can_interface:=%s' % interface, '-p', 'can_channel:=%s' % channel,
                    '-p', 'command_deadline:=1.0'], env=env, stdout=subprocess.PIPE,
                   stderr=subprocess.STDOUT, text=True)
    try:
        checker = popen([sys.executable, __file__, 'checker', str(TICKS)], env=env,
                        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        out, err = checker.communicate(timeout=CHECK_TIMEOUT + 30)
        assert checker.returncode == 0, out + err
        summary = json.loads(out.strip().splitlines()[-1])
        print('%s: %d ticks closed across 3 processes in %.2f s (%.0f ticks/s)'
              % (interface, summary['samples'], summary['seconds'],
                 summary['samples'] / summary['seconds']))
        assert summary['enabled'] and summary['increasing']
        assert summary['samples'] >= TICKS
        assert bridge.poll() is None, 'can_bridge died'
    finally:
        for proc in (bridge, sim):
            proc.send_signal(signal.SIGINT if proc is bridge else signal.SIGTERM)
            try:
                proc.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate()
    assert bridge.returncode in (0, -signal.SIGINT), 'can_bridge exit %s' % bridge.returncode


@pytest.mark.ros
@pytest.mark.netns
def test_bridge_emulator_checker_over_udp_multicast_in_namespace(netns):
    def popen(cmd, env=None, **kwargs):
        if env is not None:
            return spawn_ros_process(cmd, env, netns=netns, **kwargs)
        return netns.popen(cmd, **kwargs)
    _loop(popen, 'udp_multicast', GROUP)


@pytest.mark.ros
@pytest.mark.vcan
def test_bridge_emulator_checker_over_vcan(vcan):
    def popen(cmd, env=None, **kwargs):
        if env is not None:
            return spawn_ros_process(cmd, env, **kwargs)
        return subprocess.Popen(cmd, **kwargs)
    _loop(popen, 'socketcan', vcan)


if __name__ == '__main__' and sys.argv[1:2] == ['checker']:
    run_checker(int(sys.argv[2]))
