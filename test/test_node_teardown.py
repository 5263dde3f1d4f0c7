"""
A destroyed node leaves the graph at once, not when the garbage collector gets to it.

rclpy's ``LifecycleNode.destroy_node`` leaves the node's state machine, which holds the rcl
node, to the collector: the node stayed in the graph, and its ``rcl_node_fini`` ran at a
random later time, after the context's shutdown too (where Fast DDS once spun with the GIL
held and hung a test run). The lifecycle nodes of the package destroy theirs with the node.
"""

import gc
import time

import pytest

rclpy = pytest.importorskip('rclpy')

from poppet_valve_ros.nodes.can_bridge import CanBridge  # noqa: E402,I100 (needs rclpy)
from poppet_valve_ros.nodes.controller import Controller  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

pytestmark = pytest.mark.ros


def _names_seen(executor, watcher, prefix, seconds=1.5):
    """Return the node names starting with ``prefix`` the watcher sees after ``seconds``."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
    return [n for n in watcher.get_node_names() if n.startswith(prefix)]


@pytest.mark.parametrize('make', [
    lambda ctx: Controller(context=ctx),
    lambda ctx: CanBridge(context=ctx, parameter_overrides=[
        Parameter('can_interface', value='virtual'),
        Parameter('can_channel', value='teardown_probe')]),
], ids=['controller', 'can_bridge'])
def test_destroyed_lifecycle_node_leaves_the_graph_without_the_collector(context, make):
    watcher = rclpy.create_node('teardown_watcher', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(watcher)
    node = make(context)
    gc.disable()
    try:
        name = node.get_name()
        node.itself = node                  # a reference cycle: only the collector frees it
        assert _names_seen(executor, watcher, name) == [name]
        node.destroy_node()
        assert _names_seen(executor, watcher, name) == [], \
            'still in the graph after destroy_node'
    finally:
        gc.enable()
        node.destroy_node()                 # again: a no-op after the first
        executor.shutdown()
        watcher.destroy_node()
