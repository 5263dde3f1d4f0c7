"""
Lockstep speed of the controller over ROS, beside a bare rclpy round trip (issue 5).

Run: ``.venv/bin/python benchmarks/bench_full_stack.py [--samples N]``. It sets
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a ``ROS_DOMAIN_ID`` (launcher) before
rclpy is imported, and starts the cross-process controller only through
``spawn_ros_process``. Figures printed:

1. bare rclpy round trip (JointState out, JointState echoed back), one process;
2. lockstep control steps/s, one process: ``SimulatedValve`` (16 kHz physics) -> DDS ->
   controller node -> DDS -> valve, the controller enabled and trialling (auto_repeat);
3. the same with the controller in another process.

Not covered yet: the CAN bridge and emulator in the loop, and realtime mode at 1 / 2 kHz
(late-command share, p99 latency): they need the can_bridge node (issue 4).
"""

import argparse
import os
import statistics
import sys
import time

from poppet_valve_ros import launcher

os.environ.update({k: v for k, v in launcher.ros_environment().items()
                   if k in (launcher.DISCOVERY_RANGE_VAR, launcher.DOMAIN_ID_VAR)})

import rclpy  # noqa: E402  (after the environment is set)
from rclpy.experimental import EventsExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from sensor_msgs.msg import FluidPressure  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_srvs.srv import SetBool  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

RATE = 16_000.0


class Echo(Node):
    """Answer every ``valve/state`` with a ``valve/current_command`` of the same stamp."""

    def __init__(self):
        super().__init__('echo')
        self.pub = self.create_publisher(JointState, 'valve/current_command', 10)
        self.create_subscription(JointState, 'valve/state', self.pub.publish, 10)


class Valve(Node):
    """Lockstep valve: publish a sample, spin until its command, step the physics."""

    def __init__(self, executor, physics=True):
        super().__init__('bench_valve')
        from poppet_valve_ros.references import paper_reference
        from poppet_valve_ros.valve_model.valve import SimulatedValve
        self.executor = executor
        self.sim = SimulatedValve(sample_rate_hz=RATE, seed=1) if physics else None
        if self.sim is not None:
            self.sim.reset(position_m=paper_reference(RATE).start)
            self.m = self.sim.step(0.0)
        self.state_pub = self.create_publisher(JointState, 'valve/state', 10)
        self.pressure_pub = self.create_publisher(FluidPressure, 'valve/upstream_pressure', 10)
        self.create_subscription(JointState, 'valve/current_command', self._answer, 10)
        self.answer = None

    def _answer(self, msg):
        self.answer = msg

    def call(self, srv, name, request, timeout=10.0):
        client = self.create_client(srv, name)
        if not client.wait_for_service(timeout_sec=timeout):
            raise TimeoutError(f'{name} not available')
        future = client.call_async(request)
        deadline = time.monotonic() + timeout
        while not future.done() and time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.05)
        return future.result()

    def wait_matched(self, timeout=20.0):
        """Wait until the controller's subscription and publisher are matched."""
        deadline = time.monotonic() + timeout
        while (self.state_pub.get_subscription_count() == 0
               or self.count_publishers('valve/current_command') < 1):
            if time.monotonic() > deadline:
                raise TimeoutError('controller topics not matched')
            self.executor.spin_once(timeout_sec=0.05)
        time.sleep(0.5)  # let the remote endpoints finish matching in both directions

    def run(self, samples):
        """Return per-step latencies [s] of ``samples`` lockstep steps, and steps/s."""
        lat = []
        start = time.perf_counter()
        msg = JointState(name=['poppet'], position=[4e-5], velocity=[0.0], effort=[0.0])
        pressure = FluidPressure(fluid_pressure=101_325.0)
        for k in range(samples):
            if self.sim is not None:
                msg.position[0] = self.m.position_m
                pressure.fluid_pressure = self.m.upstream_pressure_pa
            msg.header.stamp.sec = 1 + k // 16_000
            msg.header.stamp.nanosec = (k % 16_000) * 62_500
            stamp = msg.header.stamp
            self.answer = None
            t0 = time.perf_counter()
            self.pressure_pub.publish(pressure)
            self.state_pub.publish(msg)
            deadline = t0 + 5.0
            while self.answer is None or self.answer.header.stamp != stamp:
                self.executor.spin_once(timeout_sec=0.05)
                if time.perf_counter() > deadline:
                    raise TimeoutError(f'no answer to sample {k}')
            lat.append(time.perf_counter() - t0)
            if self.sim is not None:
                effort = self.answer.effort[0] if self.answer.effort else 0.0
                self.m = self.sim.step(effort)
        return lat, samples / (time.perf_counter() - start)


def _report(name, result):
    lat, rate = sorted(result[0]), result[1]
    print(f'{name:58s} {rate:8.0f} steps/s   median {statistics.median(lat) * 1e6:6.0f} us'
          f'   p99 {lat[int(0.99 * (len(lat) - 1))] * 1e6:6.0f} us')


def bench_round_trip(samples):
    executor = EventsExecutor()
    echo, valve = Echo(), Valve(executor, physics=False)
    for node in (echo, valve):
        executor.add_node(node)
    valve.run(200)
    _report('bare rclpy round trip, one process (EventsExecutor)', valve.run(samples))
    for node in (echo, valve):
        executor.remove_node(node)
        node.destroy_node()
    executor.shutdown()


def bench_in_process(samples):
    from poppet_valve_ros.nodes.controller import Controller
    from rclpy.parameter import Parameter
    executor = EventsExecutor()
    controller = Controller(parameter_overrides=[
        Parameter('auto_repeat', Parameter.Type.BOOL, True),
        Parameter('start_enabled', Parameter.Type.BOOL, True)])
    valve = Valve(executor)
    for node in (controller, valve):
        executor.add_node(node)
    valve.run(200)
    lat = valve.run(samples)
    _report('lockstep controller + valve physics, one process', lat)
    print(f'{"":58s} trials completed: {controller.loop.trial_id}')
    for node in (controller, valve):
        executor.remove_node(node)
        node.destroy_node()
    executor.shutdown()


def bench_across_processes(samples):
    env = launcher.ros_environment()
    exe = os.path.join(os.path.dirname(sys.executable), 'controller')
    proc = launcher.spawn_ros_process(
        [exe, '--ros-args', '-p', 'auto_repeat:=true', '-p', 'start_enabled:=true'], env=env)
    executor = EventsExecutor()
    valve = Valve(executor)
    executor.add_node(valve)
    try:
        valve.call(Trigger, 'controller/start_trial', Trigger.Request(), timeout=20.0)
        valve.wait_matched()
        valve.run(200)
        _report('lockstep controller in another process + valve physics', valve.run(samples))
        valve.call(SetBool, 'controller/enable', SetBool.Request(data=False))
    finally:
        proc.terminate()
        try:
            proc.wait(5.0)
        except Exception:
            proc.kill()
        executor.remove_node(valve)
        valve.destroy_node()
        executor.shutdown()


def main(argv=None):
    """Run the benchmarks and print the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--samples', type=int, default=8000, help='steps per figure')
    args = parser.parse_args(argv)
    rclpy.init()
    try:
        print(f'ROS_DOMAIN_ID={os.environ[launcher.DOMAIN_ID_VAR]}, {args.samples} steps each')
        bench_round_trip(args.samples)
        bench_in_process(args.samples)
        bench_across_processes(args.samples)
    finally:
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
