"""
Several valves on one CAN bus: node ids, regulator ids and ROS namespaces.

Each valve on a shared bus has its own CAN node id, its own supply regulator (so that each
can run at its own supply pressure) and its own regulating nodes (can_bridge, controller,
ilc) in a ROS namespace of its own. One bridge per valve rather than one bridge serving
several: a bridge is the valve's driver (its E2E streams, liveness, lockstep deadline and
lifecycle are per valve), so a fault or restart of one valve's driver leaves the others
running, and every topic, service and parameter of a valve lives under its namespace. The
price is one reader of the bus per valve.

Frames of another valve reach every bridge on the bus: each decodes only the identifiers
of its own node ids and counts the others as ``other_node`` (see
:mod:`poppet_valve_ros.can_codec.errors`), never using them.

The launch file (``launch/poppet_valve.launch.py``, argument ``valves``) and the tests take
the layout from :func:`bus_layout`.

Examples
--------
>>> [(v.namespace, v.node_id, v.supply_node_id) for v in bus_layout('1')]
[('', 1, 15)]
>>> [(v.namespace, v.node_id, v.supply_node_id) for v in bus_layout('2')]
[('valve1', 1, 15), ('valve2', 2, 14)]
>>> [v.node_id for v in bus_layout('3,5')]
[3, 5]
>>> [(v.namespace, v.node_id) for v in bus_layout(1, first_node_id=3)]
[('', 3)]

"""

from dataclasses import dataclass

from poppet_valve_ros.can_codec.protocol import DEFAULT_SUPPLY_NODE_ID
from poppet_valve_ros.errors import ValveConfigError

#: Regulator node id of the first valve (the default regulator id); the next valves'
#: regulators count down from it.
FIRST_SUPPLY_NODE_ID = DEFAULT_SUPPLY_NODE_ID


def node_id_range():
    """Return the node ids (NodeIdMin, NodeIdMax) of the DBC, inclusive (tuple of int)."""
    from poppet_valve_ros.can_codec.dbc import default_dbc_path
    from poppet_valve_ros.can_codec.dbc import load_definition
    definition = load_definition(str(default_dbc_path()))
    return definition.node_id_min, definition.node_id_max


@dataclass(frozen=True)
class ValveSlot:
    """
    One valve of a bus and the ids of its nodes.

    Attributes
    ----------
    namespace : str
        ROS namespace of its can_bridge, controller and ilc (``''`` for a lone valve, which
        keeps the plain names; ``'valve<node id>'`` otherwise).
    node_id : int
        CAN node id of the valve.
    supply_node_id : int
        CAN node id of its supply regulator.

    """

    namespace: str
    node_id: int
    supply_node_id: int

    def node_name(self, name):
        """Return the fully qualified name of one of its nodes, e.g. ``/valve2/controller``."""
        return '/%s/%s' % (self.namespace, name) if self.namespace else '/' + name


def _node_ids(spec, first):
    text = str(spec).strip()
    if ',' not in text:
        try:
            count = int(text)
        except ValueError:
            raise ValveConfigError('valves must be a count (e.g. 2) or a list of node ids '
                                   '(e.g. 1,3), got %r' % (spec,)) from None
        if count < 1:
            raise ValveConfigError('valves: at least one valve, got %d' % count)
        return list(range(first, first + count))
    try:
        return [int(part) for part in text.split(',') if part.strip()]
    except ValueError:
        raise ValveConfigError('valves: %r is not a list of node ids' % (spec,)) from None


def bus_layout(valves='1', first_node_id=1):
    """
    Return the valves of one bus with their node ids, regulator ids and namespaces.

    Parameters
    ----------
    valves : str or int
        A count (``2``: node ids `first_node_id` and the next) or a comma-separated list
        of valve node ids (``'1,3'``; ``'3,'`` is the one valve 3).
    first_node_id : int or str, optional
        Node id of the first valve of a count.

    Returns
    -------
    list of ValveSlot
        In the order given; regulators 15, 14, ... in the same order.

    Raises
    ------
    ValveConfigError
        If `valves` cannot be read, names a node id twice or outside the DBC's node ids
        (1..15), or a valve's id collides with a regulator's (at most 7 valves with their
        regulators fit the 15 node ids).

    """
    low, high = node_id_range()
    try:
        first = int(str(first_node_id).strip())
    except ValueError:
        raise ValveConfigError('node_id must be an integer, got %r' % (first_node_id,)) from None
    ids = _node_ids(valves, first)
    if len(set(ids)) != len(ids):
        raise ValveConfigError('valves: node id given twice in %r' % (valves,))
    supplies = [FIRST_SUPPLY_NODE_ID - index for index in range(len(ids))]
    for node in ids + supplies:
        if not low <= node <= high:
            raise ValveConfigError('valves %r: node id %d outside [%d, %d] (%d valves and '
                                   'their regulators need %d ids)'
                                   % (valves, node, low, high, len(ids), 2 * len(ids)))
    clash = sorted(set(ids) & set(supplies))
    if clash:
        raise ValveConfigError('valves %r: node id(s) %s also serve as regulators (15, 14, '
                               '... in order); choose lower valve ids' % (valves, clash))
    single = len(ids) == 1
    return [ValveSlot('' if single else 'valve%d' % node, node, supply)
            for node, supply in zip(ids, supplies)]
