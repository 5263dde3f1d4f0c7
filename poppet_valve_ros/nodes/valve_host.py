"""
``valve_host``: can_bridge, controller and ilc of one valve in one process, one executor.

The three nodes are the same as when each runs in a process of its own (their topics,
services and parameters are unchanged: a ``--params-file`` with ``can_bridge:``,
``controller:`` and ``ilc:`` sections configures each), composed as a component container
would compose them. The loop then crosses no process boundary on the host: the bridge's
reader thread publishes ``valve/state`` to the controller inside the process, and the
command comes back on the same EventsExecutor thread, which sends the CAN frame. This saves
the DDS transport hop and its thread wake-ups in both directions (``doc/performance.md``
has the figures). valve_sim (or the real valve) stays on the bus.
"""

import sys

from poppet_valve_ros.nodes._runner import run_nodes
from poppet_valve_ros.nodes.can_bridge import CanBridge
from poppet_valve_ros.nodes.controller import Controller
from poppet_valve_ros.nodes.ilc import Ilc

USAGE = ('usage: valve_host [--single-threaded-executor] [--ros-args --params-file '
         'FILE (can_bridge:, controller:, ilc: sections) -p node:name:=value ...]')


def main(args=None):
    """Run can_bridge, controller and ilc in this process until SIGINT or shutdown."""
    return run_nodes((CanBridge, Controller, Ilc), args, USAGE, 'valve_host')


if __name__ == '__main__':
    sys.exit(main())
