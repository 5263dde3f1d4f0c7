"""
Speed of the can_bridge node: CAN round trip through ROS, throughput, CPU.

Run: ``.venv/bin/python benchmarks/bench_can_bridge.py [--samples N] [--frames M]``. It sets
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a ``ROS_DOMAIN_ID`` (launcher) before rclpy
is imported and starts its echo process only through ``spawn_ros_process``. Figures printed
(no assertions):

1. round trip: a VALVE_STATE frame sent on a python-can ``virtual`` bus -> the bridge (this
   process, EventsExecutor) publishes ``valve/state`` -> a minimal echo subscriber in another
   process answers on ``valve/current_command`` -> the bridge sends VALVE_COMMAND -> received
   on the bus: median and p99 [us];
2. the bare rclpy round trip between the same two processes (JointState out and echoed
   back, EventsExecutor on both sides), and the ratio of the two medians;
3. throughput: M state frames sent back to back, every one judged, frames/s while none is
   lost (each published), and process CPU per frame (``time.process_time``), with the
   peer's own send cost measured alone and subtracted.
"""

import argparse
import os
import statistics
import sys
import threading
import time

from poppet_valve_ros import launcher

os.environ.update({k: v for k, v in launcher.ros_environment().items()
                   if k in (launcher.DISCOVERY_RANGE_VAR, launcher.DOMAIN_ID_VAR)})

import can  # noqa: E402
from poppet_valve_ros.can_codec import ValveProtocol  # noqa: E402
import rclpy  # noqa: E402  (after the environment is set)
from rclpy.experimental import EventsExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

CHANNEL = 'bench_can_bridge'


def echo_main():
    """Echo ``valve/state`` -> ``valve/current_command`` and ``ping`` -> ``pong`` (child)."""
    rclpy.init()
    node = rclpy.create_node('bench_echo')
    command = node.create_publisher(JointState, 'valve/current_command', 10)
    pong = node.create_publisher(JointState, 'pong', 10)

    def on_state(msg):
        out = JointState(effort=[0.0])
        out.header.stamp = msg.header.stamp
        command.publish(out)
    node.create_subscription(JointState, 'valve/state', on_state, 10)
    node.create_subscription(JointState, 'ping', pong.publish, 10)
    executor = EventsExecutor()
    executor.add_node(node)
    try:
        while rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def _stats(samples_s):
    data = sorted(samples_s)
    return statistics.median(data) * 1e6, data[int(0.99 * (len(data) - 1))] * 1e6


def main():
    """Run the benchmark and print its figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--samples', type=int, default=2000, help='round trips')
    parser.add_argument('--frames', type=int, default=20000, help='throughput frames')
    args = parser.parse_args()
    from poppet_valve_ros.nodes.can_bridge import CanBridge
    rclpy.init()
    bridge = CanBridge(parameter_overrides=[Parameter('can_channel', value=CHANNEL),
                                            Parameter('state_timeout', value=5.0)])
    node = rclpy.create_node('bench_ping')
    ping = node.create_publisher(JointState, 'ping', 10)
    got = threading.Event()
    node.create_subscription(JointState, 'pong', lambda msg: got.set(), 10)
    executor = EventsExecutor()
    executor.add_node(bridge)
    executor.add_node(node)
    spinning = True

    def spin():
        while spinning and rclpy.ok():
            executor.spin_once(timeout_sec=0.05)
    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    peer = can.Bus(interface='virtual', channel=CHANNEL)
    valve = ValveProtocol(1)
    echo = launcher.spawn_ros_process([sys.executable, __file__, 'echo'],
                                      launcher.ros_environment())
    try:
        deadline = time.monotonic() + 30
        while (bridge.count_subscribers('valve/state') < 1 or ping.get_subscription_count() < 1
               or bridge.count_publishers('valve/current_command') < 1) \
                and time.monotonic() < deadline:
            time.sleep(0.05)

        def send_state(tick):
            arbitration_id, data = valve.encode_state(1e-4, 0.0, tick % 65536)
            peer.send(can.Message(arbitration_id=arbitration_id, data=data,
                                  is_extended_id=False))

        trips, tick = [], 0
        send_state(tick)  # E2E INITIAL, not used
        for k in range(args.samples + 50):
            tick += 1
            start = time.perf_counter()
            send_state(tick)
            while True:
                msg = peer.recv(1.0)
                if msg is None:
                    break
                frame = valve.decode(msg.arbitration_id, msg.data)
                if getattr(frame, 'tick', None) == tick % 65536:
                    if k >= 50:
                        trips.append(time.perf_counter() - start)
                    break
        bare = []
        for k in range(args.samples + 50):
            got.clear()
            start = time.perf_counter()
            ping.publish(JointState(effort=[float(k)]))
            if got.wait(1.0) and k >= 50:
                bare.append(time.perf_counter() - start)
        can_med, can_p99 = _stats(trips)
        bare_med, bare_p99 = _stats(bare)
        print('round trip state frame -> bridge -> echo process -> command frame: '
              'median %.0f us, p99 %.0f us (%d samples)' % (can_med, can_p99, len(trips)))
        print('bare rclpy round trip between the two processes: median %.0f us, '
              'p99 %.0f us (%d samples)' % (bare_med, bare_p99, len(bare)))
        print('ratio bridge / bare (medians): %.2f' % (can_med / bare_med))
    finally:
        echo.send_signal(2)
        echo.wait(10)
    # Throughput: no echo any more, the bridge reads and publishes every frame.
    core = bridge.core
    listener = can.Bus(interface='virtual', channel=CHANNEL + '_cost')
    cost_peer = can.Bus(interface='virtual', channel=CHANNEL + '_cost')
    start_cpu = time.process_time()
    for k in range(args.frames):
        arbitration_id, data = valve.encode_state(1e-4, 0.0, k % 65536)
        cost_peer.send(can.Message(arbitration_id=arbitration_id, data=data,
                                   is_extended_id=False))
    send_cpu = time.process_time() - start_cpu
    listener.shutdown()
    cost_peer.shutdown()
    published_before = core.rx_frames['VALVE_STATE']
    rejected_before = core.rx_rejected.total()
    start, start_cpu = time.perf_counter(), time.process_time()
    for _ in range(args.frames):
        tick += 1
        send_state(tick)
    deadline = time.monotonic() + 120
    while core.rx_frames['VALVE_STATE'] - published_before < args.frames \
            and time.monotonic() < deadline:
        time.sleep(0.001)
    elapsed, cpu = time.perf_counter() - start, time.process_time() - start_cpu
    done = core.rx_frames['VALVE_STATE'] - published_before
    lost = args.frames - done + (core.rx_rejected.total() - rejected_before)
    print('throughput: %d state frames judged and published in %.2f s: %.0f frames/s, '
          '%d lost or rejected' % (done, elapsed, done / elapsed, lost))
    print('CPU per frame: %.1f us (process), %.1f us of it the peer sending, bridge %.1f us'
          % (cpu / args.frames * 1e6, send_cpu / args.frames * 1e6,
             (cpu - send_cpu) / args.frames * 1e6))
    spinning = False
    thread.join(2.0)
    bridge.destroy_node()
    node.destroy_node()
    peer.shutdown()
    rclpy.try_shutdown()


if __name__ == '__main__':
    if sys.argv[1:2] == ['echo']:
        echo_main()
    else:
        main()
