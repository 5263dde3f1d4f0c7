"""
The ``main()`` of every node: the Jazzy demo skeleton, written once.

``rclpy.init`` -> construct -> spin -> on ``KeyboardInterrupt`` or
``ExternalShutdownException`` stop quietly -> ``finally`` destroy the node and
``rclpy.try_shutdown()`` (demo_nodes_py/topics/talker.py on Jazzy).
"""

import gc
import sys

from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.launcher import watch_parent
import rclpy
from rclpy.exceptions import InvalidParameterValueException
from rclpy.executors import ExternalShutdownException
from rclpy.executors import SingleThreadedExecutor
from rclpy.utilities import remove_ros_args

#: Command-line flag that selects the SingleThreadedExecutor.
SINGLE_THREADED_FLAG = '--single-threaded-executor'


def make_executor(single_threaded=False, context=None):
    """
    Return an EventsExecutor (doc/performance.md) or, if asked or unavailable, a single one.

    Parameters
    ----------
    single_threaded : bool
        Force ``SingleThreadedExecutor``.
    context : rclpy.context.Context, optional
        Context of the executor.

    Returns
    -------
    rclpy.executors.Executor
        The executor.

    """
    if not single_threaded:
        try:
            from rclpy.experimental import EventsExecutor
            return EventsExecutor(context=context)
        except (ImportError, RuntimeError):  # not built in this rclpy: fall back
            pass
    return SingleThreadedExecutor(context=context)


def build_or_destroy(node, base, build, *args):
    """
    Run the build step of a node's constructor; if it raises, destroy the node, re-raise.

    A node whose construction failed is destroyed here, while its context lives: left to
    the garbage collector, ``rcl_node_fini`` ran at a random later time, after the
    context's shutdown, and Fast DDS spun in ``DomainParticipant::set_listener`` with the
    GIL held (a test run hung there for minutes).

    Parameters
    ----------
    node : rclpy.node.Node
        The node, its ``super().__init__`` done.
    base : type
        The node's base class (``rclpy.node.Node`` or ``rclpy.lifecycle.LifecycleNode``),
        whose ``destroy_node`` is called: the node's own may need what the build never made.
    build : callable
        The rest of the construction, called as ``build(*args)``.
    *args
        Its arguments.

    """
    try:
        build(*args)
    except BaseException:
        base.destroy_node(node)
        release_lifecycle(node)
        raise


def release_lifecycle(node):
    """
    Destroy the state machine of a lifecycle node now (call after its ``destroy_node``).

    rclpy 7.1's ``LifecycleNode.destroy_node`` leaves the node's
    ``_rclpy.LifecycleStateMachine`` alone, and it holds the rcl node: the node, its
    lifecycle services and DDS entities stayed in the graph after ``destroy_node`` until the
    garbage collector finalised the state machine, at a random later time, after the
    context's shutdown too (the Fast DDS spin with the GIL held that
    :func:`build_or_destroy` tells of). A node without a state machine is left as it is.
    """
    machine = getattr(node, '_state_machine', None)
    if machine is not None:
        machine.destroy_when_not_in_use()


def run_node(node_factory, args, usage, name):
    """
    Run one node until SIGINT or shutdown; ``--help`` prints ``usage``.

    Parameters
    ----------
    node_factory : callable
        Builds the node (called after ``rclpy.init``).
    args : list of str or None
        Command line including the program name; ``None`` reads ``sys.argv``.
    usage : str
        Usage line.
    name : str
        Program name for error messages.

    Returns
    -------
    int
        Exit status: 0, or 1 when a parameter value is refused at start (out of its
        descriptor, or inconsistent: ``ValveConfigError``), with the reason on stderr.

    """
    return run_nodes((node_factory,), args, usage, name)


def run_nodes(node_factories, args, usage, name):
    """
    Run several nodes in this process on one executor, as a component container does.

    Parameters
    ----------
    node_factories : sequence of callable
        Build the nodes, in this order (called after ``rclpy.init``).
    args, usage, name
        As for :func:`run_node`.

    Returns
    -------
    int
        As for :func:`run_node`.

    """
    argv = remove_ros_args(sys.argv if args is None else args)[1:]
    if '-h' in argv or '--help' in argv:
        print(usage)
        return 0
    watch_parent()          # started by the project: end with the process that did
    rclpy.init(args=args)
    nodes = []
    try:
        for factory in node_factories:
            nodes.append(factory())
        executor = make_executor(SINGLE_THREADED_FLAG in argv)
        for node in nodes:
            executor.add_node(node)
        # What start-up built lives as long as the nodes: out of the collector's sight, so
        # that a full collection in the loop scans only what the loop made.
        gc.freeze()
        # Not executor.spin(): with the rclpy 7.1.6 wheels, EventsExecutor.spin() busy-waits
        # at 100 % CPU and ignores SIGINT; spin_once in a loop blocks and stops on shutdown.
        while rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (InvalidParameterValueException, ValveConfigError) as exc:
        print(f'{name}: {exc}', file=sys.stderr)
        return 1
    finally:
        for node in reversed(nodes):
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
