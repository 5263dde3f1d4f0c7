"""
Launch the simulated valve, the CAN bridge, the controller and the ILC node.

For a normal ROS 2 Jazzy install (``launch`` and ``launch_ros`` are not on PyPI, so the
tests never import this file)::

    ros2 launch poppet_valve_ros poppet_valve.launch.py interface:=socketcan channel:=vcan0

Several valves on one bus (``valves:=2``, or a list of node ids ``valves:=1,3``): each
gets its emulator, can_bridge, controller and ilc, the nodes in the namespace
``valve<node id>`` (``/valve2/controller/start_trial``, ...), and a regulator of its own
(node ids from :func:`poppet_valve_ros.bus_layout.bus_layout`)::

    ros2 launch poppet_valve_ros poppet_valve.launch.py channel:=vcan0 valves:=2

Valve-loop mode (``loop:=valve``): the valve runs eq. (8) and the feedforward itself and
the nodes move each trial's program and log (can_bridge and controller ``loop_mode``)::

    ros2 launch poppet_valve_ros poppet_valve.launch.py channel:=vcan0 loop:=valve

Each node reads ``share/poppet_valve_ros/config/<executable>.yaml`` when that file exists
(keyed ``/**/<node>``, so it applies in any namespace); the launch arguments override the
bus (``can_interface``, ``can_channel``, ``node_id`` and ``supply_node_id`` of can_bridge)
and the lockstep rate (valve_sim ``--rate``, can_bridge ``tick_rate``, controller
``sample_rate_hz``); with several valves each ilc saves its table to
``learned_table_valve<id>.yaml``. valve_sim is no ROS node: it runs as a plain process.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.actions import ExecuteProcess
from launch.actions import OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue
from launch_ros.substitutions import ExecutableInPackage

PACKAGE = 'poppet_valve_ros'


def _params_files(executable):
    """
    Return the parameter files of an executable that the package installs.

    Parameters
    ----------
    executable : str
        Name of the executable, e.g. ``'controller'``.

    Returns
    -------
    list of str
        ``[<share>/config/<executable>.yaml]`` if that file exists, else ``[]``.

    """
    path = os.path.join(get_package_share_directory(PACKAGE), 'config', executable + '.yaml')
    return [path] if os.path.isfile(path) else []


def _valve_nodes(context, *args, **kwargs):
    """Return the emulator and the three nodes of every valve of ``valves`` (bus_layout)."""
    from poppet_valve_ros.bus_layout import bus_layout
    interface = LaunchConfiguration('interface')
    channel = LaunchConfiguration('channel')
    rate = LaunchConfiguration('rate')
    loop = {'loop_mode': ParameterValue(LaunchConfiguration('loop'), value_type=str)}
    actions = []
    for slot in bus_layout(LaunchConfiguration('valves').perform(context),
                           LaunchConfiguration('node_id').perform(context)):
        # The node's parameter names (doc/nodes.md); typed, so that e.g. channel 1 or rate
        # 2000 do not reach a string or double parameter as an integer.
        can_params = {'can_interface': ParameterValue(interface, value_type=str),
                      'can_channel': ParameterValue(channel, value_type=str),
                      'node_id': slot.node_id, 'supply_node_id': slot.supply_node_id,
                      'tick_rate': ParameterValue(rate, value_type=float)}
        suffix = '_' + slot.namespace if slot.namespace else ''
        actions += [
            ExecuteProcess(
                cmd=[ExecutableInPackage(executable='valve_sim', package=PACKAGE),
                     '--interface', interface, '--channel', channel,
                     '--node-id', str(slot.node_id),
                     '--supply-node-id', str(slot.supply_node_id), '--rate', rate]
                + sum((['--params', p] for p in _params_files('valve_sim')), []),
                name='valve_sim' + suffix, output='screen'),
            Node(package=PACKAGE, executable='can_bridge', name='can_bridge',
                 namespace=slot.namespace, output='screen',
                 parameters=_params_files('can_bridge') + [can_params, loop]),
            Node(package=PACKAGE, executable='controller', name='controller',
                 namespace=slot.namespace, output='screen',
                 parameters=_params_files('controller')
                 + [{'sample_rate_hz': ParameterValue(rate, value_type=float)}, loop]),
            Node(package=PACKAGE, executable='ilc', name='ilc', namespace=slot.namespace,
                 output='screen', parameters=_params_files('ilc') + (
                     # One table file per valve: the files of two ilcs must not replace
                     # each other.
                     [{'table_file': 'learned_table_%s.yaml' % slot.namespace}]
                     if slot.namespace else [])),
        ]
    return actions


def generate_launch_description():
    """
    Build the launch description of one valve, or several, on one CAN bus.

    Returns
    -------
    launch.LaunchDescription
        The launch arguments ``interface``, ``channel``, ``node_id``, ``valves`` and
        ``rate`` and ``loop``; per valve the emulator process and the three nodes.

    """
    return LaunchDescription([
        DeclareLaunchArgument(
            'interface', default_value='socketcan',
            description='python-can interface name (socketcan, udp_multicast, ...)'),
        DeclareLaunchArgument(
            'channel', default_value='vcan0', description='python-can channel'),
        DeclareLaunchArgument(
            'node_id', default_value='1',
            description='CAN node id of the (first) valve (1..15, DBC)'),
        DeclareLaunchArgument(
            'valves', default_value='1',
            description='a count (node ids node_id, node_id + 1, ...) or a list of valve '
                        'node ids (e.g. 1,3); several valves run in namespaces valve<id>, '
                        'their regulators at node ids 15, 14, ... in order '
                        '(poppet_valve_ros.bus_layout)'),
        DeclareLaunchArgument(
            'rate', default_value='16000.0',
            description='lockstep control tick rate [Hz] of emulator, bridge and controller'),
        DeclareLaunchArgument(
            'loop', default_value='host', choices=['host', 'valve'],
            description='host: the controller closes the loop through the bus every tick; '
                        'valve: the valve runs it, the nodes move trial programs and logs'),
        OpaqueFunction(function=_valve_nodes),
    ])
