"""
ROS-free logic of the ``can_bridge`` node: sample tracking, command gate, bus supervision.

Imports python-can, the codec and the standard library only (no rclpy), so every rule of
the bridge is tested with plain pytest; :mod:`poppet_valve_ros.nodes.can_bridge` is the thin
ROS adapter around :class:`BridgeCore` and :class:`BusSupervisor`.
"""

from poppet_valve_ros.bridge.core import BridgeConfig
from poppet_valve_ros.bridge.bus_state import BusStateMonitor
from poppet_valve_ros.bridge.core import BridgeCore
from poppet_valve_ros.bridge.core import CommandRejected
from poppet_valve_ros.bridge.core import FlowSample
from poppet_valve_ros.bridge.core import PressureSample
from poppet_valve_ros.bridge.core import SupplySample
from poppet_valve_ros.bridge.core import ValveSample
from poppet_valve_ros.bridge.core import ValveStatus
from poppet_valve_ros.bridge.stats import Counters
from poppet_valve_ros.bridge.stats import LatencyStats
from poppet_valve_ros.bridge.stamps import StampTickMap
from poppet_valve_ros.bridge.stamps import frame_stamp_ns
from poppet_valve_ros.bridge.supervisor import BusGone
from poppet_valve_ros.bridge.supervisor import BusSupervisor
from poppet_valve_ros.bridge.velocity import VelocityFilter

__all__ = [
    'BridgeConfig', 'BridgeCore', 'BusGone', 'BusStateMonitor', 'BusSupervisor',
    'CommandRejected', 'Counters', 'FlowSample',
    'frame_stamp_ns', 'LatencyStats', 'PressureSample', 'StampTickMap', 'SupplySample',
    'ValveSample', 'ValveStatus', 'VelocityFilter',
]
