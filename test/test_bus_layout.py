"""Tests of the layout of several valves on one bus (node ids, regulators, namespaces)."""

import doctest

from poppet_valve_ros import bus_layout as layout_module
from poppet_valve_ros.bus_layout import bus_layout
from poppet_valve_ros.can_codec import ValveProtocol
from poppet_valve_ros.errors import ValveConfigError
import pytest


def test_one_valve_keeps_the_plain_names():
    (slot,) = bus_layout('1')
    assert (slot.namespace, slot.node_id, slot.supply_node_id) == ('', 1, 15)
    assert slot.node_name('controller') == '/controller'
    assert bus_layout(1, first_node_id=4)[0].node_id == 4
    assert bus_layout('4,')[0].node_id == 4


def test_several_valves_get_namespaces_and_regulators_of_their_own():
    slots = bus_layout('3')
    assert [(s.namespace, s.node_id, s.supply_node_id) for s in slots] == [
        ('valve1', 1, 15), ('valve2', 2, 14), ('valve3', 3, 13)]
    assert slots[1].node_name('ilc') == '/valve2/ilc'
    assert [s.node_id for s in bus_layout('2', first_node_id='5')] == [5, 6]
    assert [s.node_id for s in bus_layout(' 1, 3 ')] == [1, 3]
    # Every node id on the bus once: no valve or regulator shares an identifier range.
    ids = [n for s in bus_layout('7') for n in (s.node_id, s.supply_node_id)]
    assert len(set(ids)) == len(ids) == 14
    for slot in bus_layout('7'):
        ValveProtocol(slot.node_id, supply_node_id=slot.supply_node_id)


@pytest.mark.parametrize('valves, first, reason', [
    ('0', 1, 'at least one valve'), ('two', 1, 'a count'), ('1,x', 1, 'not a list'),
    ('1,1', 1, 'twice'), ('8', 1, 'also serve as regulators'), ('1,16', 1, 'outside'),
    ('1', 'a', 'node_id must be an integer'), ('3', 14, 'outside'), ('3', 13, 'also serve'),
    ('1,2,14', 1, 'also serve')])
def test_bad_layouts_are_refused_with_a_reason(valves, first, reason):
    with pytest.raises(ValveConfigError, match=reason):
        bus_layout(valves, first_node_id=first)


def test_doctests():
    assert doctest.testmod(layout_module).failed == 0
