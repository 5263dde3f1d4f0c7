"""
Reliability, case 8: bad ROS input never reaches the bus, each refused with a reason.

One process, one rclpy context, real rclpy and a python-can ``virtual`` channel: the
can_bridge, controller and ilc nodes (each in its own namespace, so that the controller
does not answer the bridge's samples) and a checker node on one SingleThreadedExecutor
thread; a peer bus plays the valve (VALVE_STATE frames built with
:class:`~poppet_valve_ros.can_codec.ValveProtocol`) and an independent listener bus on the
same channel records every host frame (VALVE_COMMAND, SUPPLY_COMMAND by arbitration id).

:func:`test_bad_ros_input_never_reaches_the_bus` feeds, in turn,

- bad commands on ``valve/current_command`` (NaN, +-inf, beyond the DBC range of
  ``current_setpoint``, no ``effort[0]``, unknown, evicted and stale stamps, and after a
  valid command a repeated and an older stamp), each counted by its cause in
  ``core.cmd_rejected``;
- bad setpoints on ``supply/setpoint`` (NaN, +-inf, negative, beyond the DBC range of
  ``pressure_setpoint``) before any valid one and after one (the repeated setpoint keeps
  the valid value), each counted by cause in ``core.setpoint_rejected``;
- bad parameters at run time on every node through its real parameter services (and a few
  through ``node.set_parameters``): wrong type, NaN/inf, out of the descriptor range,
  read-only, undeclared, inconsistent combinations (bridge backoff order; controller table
  rows of the wrong length or non-finite, pressures not increasing, a current limit below
  the table, dither above Nyquist; atomic sets that mix a good and a bad value), each
  refused with a non-empty reason while the node keeps its previous values;
- bad parameter overrides at construction on every node, each a clear exception, with no
  bus left open;

then checks that the nodes still work (a valid command and setpoint reach the bus, the
controller answers a sample, the ilc learns from a record) and records the figure.

Five node defects found while writing this test (ilc: broken table accepted at run time
and at construction, an unwritable table file killed it; controller: inconsistent
overrides constructed, a NaN upstream pressure made a valid trial) are fixed; their
regression tests are at the end of this file.
"""

import math
import threading
import time
import uuid

import can
from can.interfaces import virtual as can_virtual
import numpy as np
from poppet_valve_ros.can_codec import FrameDecodeError
from poppet_valve_ros.can_codec import ValveProtocol
from poppet_valve_ros.controllers.control_loop import TrialRecord
from poppet_valve_ros.nodes import _messages
from poppet_valve_ros.nodes import can_bridge
from poppet_valve_ros.nodes import controller as controller_module
from poppet_valve_ros.nodes import ilc as ilc_module
from poppet_valve_ros.nodes.can_bridge import CanBridge
from poppet_valve_ros.nodes.controller import Controller
from poppet_valve_ros.nodes.ilc import Ilc
from poppet_valve_ros.testing.rig import set_parameters
from poppet_valve_ros.testing.rig import wait_for
import pytest
import rclpy
from rclpy.exceptions import ParameterUninitializedException
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient

from sensor_msgs.msg import FluidPressure  # noqa: I100 (ROS messages last)
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import SetBool
from std_srvs.srv import Trigger

pytestmark = pytest.mark.ros

#: Row of this test in the reliability table of doc/reliability.md.
RELIABILITY_ROW = 8
NODE_ID, SUPPLY_NODE_ID = 1, 15
#: Bridge command deadline [s]: generous, so that a valid command on a shared 2-core
#: machine is fresh; the stale-stamp case waits longer than this.
COMMAND_DEADLINE_S = 0.25
#: Bridge stamp map size (small, so that a stamp can be evicted quickly).
STAMP_MAP_SIZE = 8
#: Quiet time after a phase before its frames are counted [s].
QUIET_S = 0.25
#: Longest wait for one answer (rejection counted, service reply, message) [s].
TIMEOUT_S = 5.0
#: Samples of a paper trial at 16 kHz (table rows, trial records).
N_SAMPLES = 3200
#: Valid current of the one good command [A] and valid absolute supply setpoint [Pa].
GOOD_CURRENT_A = 0.5
GOOD_SETPOINT_PA = 300_000.0
#: Node defects this test found, since fixed (regression tests at the end; in the figure).
FIXED_DEFECTS = 5


def _signal_range(message, signal):
    """Return the DBC range (minimum, maximum) of one signal of the package's DBC."""
    spec = ValveProtocol(NODE_ID).database.get_message_by_name(message).get_signal_by_name(
        signal)
    return float(spec.minimum), float(spec.maximum)


CURRENT_RANGE = _signal_range('VALVE_COMMAND', 'current_setpoint')
SETPOINT_RANGE = _signal_range('SUPPLY_COMMAND', 'pressure_setpoint')


def _double(name, value):
    return Parameter(name, Parameter.Type.DOUBLE, value)


def _doubles(name, values):
    return Parameter(name, Parameter.Type.DOUBLE_ARRAY, [float(v) for v in values])


def _table(pressures, rows):
    return [_doubles('table.pressures_pa', pressures),
            _doubles('table.rows', np.asarray(rows, dtype=float).reshape(-1))]


def _stamp(sec, nanosec=0):
    stamp = JointState().header.stamp
    stamp.sec, stamp.nanosec = sec, nanosec
    return stamp


def _snapshot(node, names):
    """Return ``{name: value}`` of declared parameters (lists for arrays, None if unset)."""
    out = {}
    for name in names:
        try:
            value = node.get_parameter(name).value
        except ParameterUninitializedException:
            value = None
        if value is not None and not isinstance(value, (str, bytes, bool, int, float)):
            value = list(value)
        out[name] = value
    return out


def _record(dp_pa, faults=(), n=N_SAMPLES):
    rng = np.random.default_rng(0)
    zeros = np.zeros(n)
    return TrialRecord(1, dp_pa, 16_000.0, 'paper', zeros, zeros.copy(),
                       rng.normal(0.0, 1e-5, n), zeros.copy(), zeros.copy(), zeros.copy(),
                       list(faults))


class Ledger:
    """Every bad input of the run: kind, node, case, refused, reason, as expected."""

    def __init__(self):
        self.cases = []

    def add(self, kind, node, what, refused, reason, expected):
        """Record one case; ``expected`` says whether the reason is the expected one."""
        self.cases.append({'kind': kind, 'node': node, 'what': what, 'refused': bool(refused),
                           'reason': str(reason or ''), 'expected': bool(expected)})

    def count(self, kind, node=None):
        """Return the number of cases of a kind (and node)."""
        return sum(1 for c in self.cases
                   if c['kind'] == kind and (node is None or c['node'] == node))

    def refused_with_reason(self):
        """Return the number of cases refused with a non-empty reason."""
        return sum(1 for c in self.cases if c['refused'] and c['reason'])

    def bad(self):
        """Return the cases accepted, refused without a reason, or for another reason."""
        return [c for c in self.cases if not (c['refused'] and c['reason'] and c['expected'])]

    def lines(self):
        """Return one line per case."""
        return ['%-9s %-10s %-58s %-8s %s' % (
            c['kind'], c['node'], c['what'][:58],
            'refused' if c['refused'] else 'ACCEPTED', c['reason'][:150]) for c in self.cases]


class Rig:
    """Bridge, controller and ilc nodes, a checker node, a peer valve and a bus listener."""

    def __init__(self, context):
        tag = uuid.uuid4().hex[:8]
        self.context = context
        self.base = '/rel8_%s' % tag
        self.channel = 'rel8_%s' % tag
        self.codec = ValveProtocol(NODE_ID, supply_node_id=SUPPLY_NODE_ID)
        self.decoder = ValveProtocol(NODE_ID, supply_node_id=SUPPLY_NODE_ID)
        self.host_ids = {
            self.codec.arbitration_id('VALVE_COMMAND'): 'VALVE_COMMAND',
            self.codec.arbitration_id('SUPPLY_COMMAND', SUPPLY_NODE_ID): 'SUPPLY_COMMAND'}
        self.peer = self.listener = None
        self.bridge = self.controller = self.ilc = self.node = None
        self.executor = self.thread = self._listen_thread = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        #: Host frames seen by the listener, in order: (message name, decoded or None).
        self.frames = []
        self.states, self.controller_commands = [], []
        self.tick = 0

    # -- set-up and tear-down --------------------------------------------------------

    def bridge_overrides(self):
        """Return the bridge's parameter overrides of this rig."""
        return [Parameter('can_channel', value=self.channel),
                Parameter('node_id', value=NODE_ID),
                Parameter('supply_node_id', value=SUPPLY_NODE_ID),
                Parameter('command_deadline', value=COMMAND_DEADLINE_S),
                Parameter('stamp_map_size', value=STAMP_MAP_SIZE),
                Parameter('state_timeout', value=60.0)]     # one E2E INITIAL, at the start

    def start(self):
        """Open the buses, build the nodes, spin them and wait for discovery."""
        context = self.context
        self.listener = can.Bus(interface='virtual', channel=self.channel)
        self.peer = can.Bus(interface='virtual', channel=self.channel)
        self._listen_thread = threading.Thread(target=self._listen, name='rel8_listener',
                                               daemon=True)
        self._listen_thread.start()
        self.bridge = CanBridge(context=context, namespace=self.base + '/bus',
                                parameter_overrides=self.bridge_overrides())
        assert self.bridge.is_active, 'bridge did not autostart'
        self.controller = Controller(context=context, namespace=self.base + '/ctl')
        assert self.controller.is_active, 'controller did not autostart'
        self.ilc = Ilc(context=context, namespace=self.base + '/ilc')
        node = self.node = rclpy.create_node('rel8_checker', namespace=self.base,
                                             context=context)
        node.create_subscription(JointState, self.base + '/bus/valve/state',
                                 self.states.append, 100)
        node.create_subscription(JointState, self.base + '/ctl/valve/current_command',
                                 self.controller_commands.append, 100)
        self.command_pub = node.create_publisher(
            JointState, self.base + '/bus/valve/current_command', 10)
        self.setpoint_pub = node.create_publisher(
            FluidPressure, self.base + '/bus/supply/setpoint', 10)
        self.controller_state_pub = node.create_publisher(
            JointState, self.base + '/ctl/valve/state', 10)
        self.trial_pub = node.create_publisher(
            Float64MultiArray, self.base + '/ilc/controller/trial', 10)
        self.clients = {
            'can_bridge': AsyncParameterClient(node, self.base + '/bus/can_bridge'),
            'controller': AsyncParameterClient(node, self.base + '/ctl/controller'),
            'ilc': AsyncParameterClient(node, self.base + '/ilc/ilc')}
        self.executor = SingleThreadedExecutor(context=context)
        for each in (self.bridge, self.controller, self.ilc, node):
            self.executor.add_node(each)
        self.thread = threading.Thread(target=self.executor.spin, name='rel8_executor',
                                       daemon=True)
        self.thread.start()
        for client in self.clients.values():
            assert client.wait_for_services(timeout_sec=TIMEOUT_S), client.remote_node_name
        assert wait_for(lambda: self.command_pub.get_subscription_count() > 0
                        and self.setpoint_pub.get_subscription_count() > 0
                        and self.controller_state_pub.get_subscription_count() > 0
                        and self.trial_pub.get_subscription_count() > 0
                        and node.count_publishers(self.base + '/bus/valve/state') > 0
                        and node.count_publishers(self.base + '/ctl/valve/current_command')
                        > 0, TIMEOUT_S)

    def close(self):
        """Stop everything that was started (also after a failed start)."""
        if self.executor is not None:
            self.executor.shutdown(timeout_sec=2.0)
        if self.thread is not None:
            self.thread.join(timeout=3.0)
        for each in (self.node, self.ilc, self.controller, self.bridge):
            if each is not None:
                each.destroy_node()
        self._stop.set()
        if self._listen_thread is not None:
            self._listen_thread.join(timeout=2.0)
        for bus in (self.peer, self.listener):
            if bus is not None:
                bus.shutdown()

    def _listen(self):
        while not self._stop.is_set():
            msg = self.listener.recv(0.02)
            if msg is None or msg.arbitration_id not in self.host_ids:
                continue
            try:
                decoded = self.decoder.decode(msg.arbitration_id, msg.data)
            except FrameDecodeError:
                decoded = None              # on the bus all the same: counted
            with self._lock:
                self.frames.append((self.host_ids[msg.arbitration_id], decoded))

    # -- the bus ------------------------------------------------------------------------

    def mark(self):
        """Return the number of host frames seen so far (after a quiet time)."""
        time.sleep(QUIET_S)
        with self._lock:
            return len(self.frames)

    def frames_between(self, start, end, name):
        """Return the decoded host frames ``name`` seen between two marks."""
        with self._lock:
            return [decoded for kind, decoded in self.frames[start:end] if kind == name]

    def sample(self):
        """Send the next VALVE_STATE; return ``(stamp, tick)`` of the published sample."""
        count = len(self.states)
        for _ in range(2):          # the first frame of the stream is E2E INITIAL
            self.tick += 1
            arbitration_id, data = self.codec.encode_state(1e-4, 0.0, self.tick)
            self.peer.send(can.Message(arbitration_id=arbitration_id, data=data,
                                       is_extended_id=False))
            if wait_for(lambda: len(self.states) > count, 1.0):
                return self.states[-1].header.stamp, self.tick
        raise AssertionError('no valve/state published for tick %d' % self.tick)

    def command(self, stamp, effort):
        """Publish one command: ``effort`` is the list of JointState.effort [A]."""
        msg = JointState(name=['poppet'], effort=list(effort))
        msg.header.stamp = stamp
        self.command_pub.publish(msg)

    # -- parameter services -------------------------------------------------------------

    def set_remote(self, node, parameters, atomically=False):
        """Set parameters through the node's real parameter service; return the results."""
        return set_parameters(self.clients[node], parameters, atomically, TIMEOUT_S)


@pytest.fixture
def rig(context):
    """Yield a started :class:`Rig`, closed afterwards."""
    made = Rig(context)
    try:
        made.start()
        yield made
    finally:
        made.close()


# -- the phases -------------------------------------------------------------------------

def _reject_command(rig, ledger, what, stamp, effort, expected):
    """Publish one bad command and record the cause it was counted under."""
    counters = rig.bridge.core.cmd_rejected
    before = counters.snapshot()
    rig.command(stamp, effort)
    counted = wait_for(lambda: counters.total() > sum(before.values()), TIMEOUT_S)
    after = counters.snapshot()
    causes = sorted(k for k in after if after[k] != before.get(k, 0))
    ledger.add('command', 'can_bridge', what, counted and len(causes) == 1,
               ','.join(causes), set(causes) <= set(expected) and len(causes) == 1)


def _reject_setpoint(rig, ledger, what, value, expected):
    """Publish one bad setpoint and record the cause it was counted under."""
    counters = rig.bridge.core.setpoint_rejected
    before = counters.snapshot()
    rig.setpoint_pub.publish(FluidPressure(fluid_pressure=value))
    counted = wait_for(lambda: counters.total() > sum(before.values()), TIMEOUT_S)
    after = counters.snapshot()
    causes = sorted(k for k in after if after[k] != before.get(k, 0))
    ledger.add('setpoint', 'can_bridge', what, counted and len(causes) == 1, ','.join(causes),
               causes == [expected])


def _bad_commands(rig, ledger):
    evicted, _ = rig.sample()
    for _ in range(STAMP_MAP_SIZE):
        stale, _ = rig.sample()
    time.sleep(COMMAND_DEADLINE_S + 0.1)    # every stamp in the map is now too old
    fresh, _ = rig.sample()
    low, high = CURRENT_RANGE
    after_newest = _stamp(fresh.sec, fresh.nanosec + 1) if fresh.nanosec < 999_999_999 \
        else _stamp(fresh.sec + 1, 0)
    cases = [
        ('current NaN', fresh, [math.nan], 'not_finite'),
        ('current +inf', fresh, [math.inf], 'not_finite'),
        ('current -inf', fresh, [-math.inf], 'not_finite'),
        ('current NaN first, valid second entry', fresh, [math.nan, 0.1], 'not_finite'),
        ('current %.4f A, above the DBC maximum' % (high + 1e-4), fresh, [high + 1e-4],
         'out_of_range'),
        ('current %.4f A, below the DBC minimum' % (low - 1e-4), fresh, [low - 1e-4],
         'out_of_range'),
        ('current 1e9 A', fresh, [1e9], 'out_of_range'),
        ('current -1e300 A', fresh, [-1e300], 'out_of_range'),
        ('no effort[0] (empty effort)', fresh, [], 'bad_message'),
        ('unknown stamp (12 s)', _stamp(12), [0.1], 'unknown_stamp'),
        ('zero stamp (header not set)', _stamp(0), [0.1], 'unknown_stamp'),
        ('stamp 1 ns after the newest sample', after_newest, [0.1], 'unknown_stamp'),
        ('stamp evicted from the map (%d samples ago)' % (STAMP_MAP_SIZE + 1), evicted,
         [0.1], 'unknown_stamp'),
        ('stale stamp (sample older than command_deadline)', stale, [0.1], 'late'),
    ]
    for what, stamp, effort, cause in cases:
        _reject_command(rig, ledger, what, stamp, effort, (cause,))


def _bad_setpoints(rig, ledger, label=''):
    low, high = SETPOINT_RANGE
    cases = [('NaN', math.nan, 'not_finite'), ('+inf', math.inf, 'not_finite'),
             ('-inf', -math.inf, 'not_finite'),
             ('%.1f Pa, below the DBC minimum' % (low - 0.1), low - 0.1, 'out_of_range'),
             ('-1e5 Pa', -1e5, 'out_of_range'),
             ('%.1f Pa, above the DBC maximum' % (high + 0.1), high + 0.1, 'out_of_range'),
             ('1e12 Pa', 1e12, 'out_of_range')]
    for what, value, cause in cases:
        _reject_setpoint(rig, ledger, 'setpoint %s%s' % (what, label), value, cause)


def _expect_refused(ledger, node, what, results, expected):
    """Record a parameter set: all results refused, reasons holding ``expected``."""
    refused = bool(results) and all(not r.successful for r in results)
    reason = ' | '.join(r.reason for r in results)
    ledger.add('parameter', node, what, refused and all(r.reason for r in results), reason,
               expected.lower() in reason.lower())


def _bridge_parameters(rig, ledger):
    bridge = rig.bridge
    names = list(can_bridge.PARAMETERS)
    before = _snapshot(bridge, names)
    internals = (bridge.core.command_deadline, bridge.core.valve.timeout,
                 bridge.supervisor.backoff_initial, bridge.supervisor.backoff_max)
    one_by_one = [
        ('command_deadline = "fast" (wrong type)', Parameter('command_deadline', value='fast'),
         'wrong parameter type'),
        ('command_deadline = 1 (integer for a double)', Parameter('command_deadline', value=1),
         'wrong parameter type'),
        ('command_deadline = NaN', _double('command_deadline', math.nan), 'out of range'),
        ('command_deadline = inf', _double('command_deadline', math.inf), 'out of range'),
        ('command_deadline = -1 s', _double('command_deadline', -1.0), 'out of range'),
        ('command_deadline = 100 s', _double('command_deadline', 100.0), 'out of range'),
        ('receive_timeout = 0 s', _double('receive_timeout', 0.0), 'out of range'),
        ('valve_lost_timeout = -inf', _double('valve_lost_timeout', -math.inf), 'out of range'),
        ('reconnect_backoff_initial = 10 s > max 5 s',
         _double('reconnect_backoff_initial', 10.0), 'exceeds reconnect_backoff_max'),
        ('reconnect_backoff_max = 0.01 s < initial 0.1 s',
         _double('reconnect_backoff_max', 0.01), 'exceeds reconnect_backoff_max'),
        ('reconnect_backoff_max = 1e4 s', _double('reconnect_backoff_max', 1e4),
         'out of range'),
        ('node_id = 2 (read-only)', Parameter('node_id', value=2), 'read-only'),
        ('supply_node_id = node_id (read-only)', Parameter('supply_node_id', value=NODE_ID),
         'read-only'),
        ('can_channel = "other" (read-only)', Parameter('can_channel', value='other'),
         'read-only'),
        ('can_interface = "nope" (read-only)', Parameter('can_interface', value='nope'),
         'read-only'),
        ('stamp_map_size = 0 (read-only)', Parameter('stamp_map_size', value=0), 'read-only'),
        ('tick_rate = NaN (read-only)', _double('tick_rate', math.nan), 'read-only'),
        ('fd = "yes" (read-only)', Parameter('fd', value='yes'), 'read-only'),
        ('undeclared parameter', Parameter('bogus_parameter', value=1), 'undeclared'),
    ]
    for what, parameter, expected in one_by_one:
        _expect_refused(ledger, 'can_bridge', what + ' [service]',
                        rig.set_remote('can_bridge', [parameter]), expected)
    atomic = [
        ('backoff initial 2 s > max 1 s, set together',
         [_double('reconnect_backoff_initial', 2.0), _double('reconnect_backoff_max', 1.0)],
         'exceeds reconnect_backoff_max'),
        ('valid command_deadline with NaN receive_timeout, set together',
         [_double('command_deadline', 0.5), _double('receive_timeout', math.nan)],
         'out of range'),
    ]
    for what, parameters, expected in atomic:
        _expect_refused(ledger, 'can_bridge', what + ' [service, atomically]',
                        rig.set_remote('can_bridge', parameters, atomically=True), expected)
    _expect_refused(ledger, 'can_bridge', 'receive_timeout = "x" [node.set_parameters]',
                    bridge.set_parameters([Parameter('receive_timeout', value='x')]),
                    'wrong parameter type')
    _expect_refused(ledger, 'can_bridge', 'valve_lost_timeout = inf [node.set_parameters]',
                    bridge.set_parameters([_double('valve_lost_timeout', math.inf)]),
                    'out of range')
    after = _snapshot(bridge, names)
    kept = (bridge.core.command_deadline, bridge.core.valve.timeout,
            bridge.supervisor.backoff_initial, bridge.supervisor.backoff_max)
    return before == after and kept == internals, {
        k: (before[k], after[k]) for k in names if before[k] != after[k]}


def _controller_parameters(rig, ledger):
    ctl = rig.controller
    names = list(controller_module.PARAMETERS)
    # A valid table first (0.5 A in both rows): then a current limit below it is bad.
    good = _table([0.0, 100_000.0], np.full((2, N_SAMPLES), 0.5))
    accepted = rig.set_remote('controller', good, atomically=True)[0]
    assert accepted.successful, accepted.reason
    before = _snapshot(ctl, names)
    loop = ctl.loop
    pending, in_use, gains = loop._pending_table, loop.table, loop.pid.gains
    zeros = np.zeros((2, N_SAMPLES))
    nan_rows, inf_rows = zeros.copy(), zeros.copy()
    nan_rows[1, 17], inf_rows[0, 3] = math.nan, math.inf
    one_by_one = [
        ('kp = "fast" (wrong type)', Parameter('kp', value='fast'), 'wrong parameter type'),
        ('kp = 1 (integer for a double)', Parameter('kp', value=1), 'wrong parameter type'),
        ('kp = NaN', _double('kp', math.nan), 'out of range'),
        ('ki = inf', _double('ki', math.inf), 'out of range'),
        ('kd = -1', _double('kd', -1.0), 'out of range'),
        ('td = 2 s', _double('td', 2.0), 'out of range'),
        ('current_limit = 0 A', _double('current_limit', 0.0), 'out of range'),
        ('current_limit = NaN', _double('current_limit', math.nan), 'out of range'),
        ('current_limit = 0.25 A, below the table (0.5 A)', _double('current_limit', 0.25),
         'current limit'),
        ('dither_amplitude = -0.01 A', _double('dither_amplitude', -0.01), 'out of range'),
        ('dither_frequency_hz = 9000 (above Nyquist at 16 kHz)',
         _double('dither_frequency_hz', 9000.0), 'dither frequency'),
        ('dither_frequency_hz = 0', _double('dither_frequency_hz', 0.0), 'dither frequency'),
        ('auto_repeat = "yes" (wrong type)', Parameter('auto_repeat', value='yes'),
         'wrong parameter type'),
        ('status_timeout = -1 s', _double('status_timeout', -1.0), 'out of range'),
        ('max_sample_gap = inf', _double('max_sample_gap', math.inf), 'out of range'),
        ('command_deadline = NaN', _double('command_deadline', math.nan), 'out of range'),
        ('table.sample_rate_hz = 0', _double('table.sample_rate_hz', 0.0), 'out of range'),
        ('table.rows as strings (wrong type)',
         Parameter('table.rows', Parameter.Type.STRING_ARRAY, ['0.1']), 'wrong parameter type'),
        ('table.rows of 6401 values (not a multiple of 2 pressures)',
         _doubles('table.rows', np.zeros(2 * N_SAMPLES + 1)), 'not a multiple'),
        ('table.pressures_pa = [1e5, 0] (not increasing)',
         _doubles('table.pressures_pa', [100_000.0, 0.0]), 'strictly increasing'),
        ('sample_rate_hz = 8000 (read-only)', _double('sample_rate_hz', 8000.0), 'read-only'),
        ('hold_time = 0.2 s (read-only)', _double('hold_time', 0.2), 'read-only'),
        ('reference.type = "multi" without levels', Parameter('reference.type', value='multi'),
         'len(levels) == len(times) + 1'),
        ('reference.rise_time = NaN', _double('reference.rise_time', math.nan), 'out of range'),
        ('feedforward = "general" without weights', Parameter('feedforward', value='general'),
         'needs general.pressures_pa'),
        ('feedforward = "learned" (not a choice)', Parameter('feedforward', value='learned'),
         'is not one of'),
        ('general.weights of 5 without pressures', _doubles('general.weights', np.zeros(5)),
         'general.weights must hold'),
        ('ambient_pressure_pa = -1 (read-only)', _double('ambient_pressure_pa', -1.0),
         'read-only'),
        ('start_enabled = true (read-only)', Parameter('start_enabled', value=True),
         'read-only'),
        ('autostart = false (read-only)', Parameter('autostart', value=False), 'read-only'),
        ('undeclared parameter', Parameter('kq', value=1.0), 'undeclared'),
    ]
    for what, parameter, expected in one_by_one:
        _expect_refused(ledger, 'controller', what + ' [service]',
                        rig.set_remote('controller', [parameter]), expected)
    tables = [
        ('table pressures [1e5, 0] (not increasing)', _table([100_000.0, 0.0], zeros),
         'strictly increasing'),
        ('table pressures [0, 0] (duplicate)', _table([0.0, 0.0], zeros),
         'strictly increasing'),
        ('table pressures [0, NaN]', _table([0.0, math.nan], zeros), 'finite'),
        ('table pressures [-1, 1e5] (negative)', _table([-1.0, 100_000.0], zeros), 'finite'),
        ('table rows 2 x 3199 (wrong length)', _table([0.0, 100_000.0],
                                                      np.zeros((2, N_SAMPLES - 1))), 'samples'),
        ('table rows of 6401 values (ragged)', _table([0.0, 100_000.0],
                                                      np.zeros(2 * N_SAMPLES + 1)),
         'not a multiple'),
        ('table rows with a NaN', _table([0.0, 100_000.0], nan_rows), 'non-finite'),
        ('table rows with +inf', _table([0.0, 100_000.0], inf_rows), 'non-finite'),
        ('table rows of 2.5 A (beyond current_limit 2 A)',
         _table([0.0, 100_000.0], np.full((2, N_SAMPLES), 2.5)), 'current limit'),
        ('valid kp with NaN table rows, set together',
         [_double('kp', 500.0)] + _table([0.0, 100_000.0], nan_rows), 'non-finite'),
        ('valid dither amplitude with dither 9 kHz, set together',
         [_double('dither_amplitude', 0.01), _double('dither_frequency_hz', 9000.0)],
         'dither frequency'),
    ]
    for what, parameters, expected in tables:
        _expect_refused(ledger, 'controller', what + ' [service, atomically]',
                        rig.set_remote('controller', parameters, atomically=True), expected)
    _expect_refused(ledger, 'controller', 'td = NaN [node.set_parameters]',
                    ctl.set_parameters([_double('td', math.nan)]), 'out of range')
    _expect_refused(ledger, 'controller',
                    'table rows 2 x 3199 [node.set_parameters_atomically]',
                    [ctl.set_parameters_atomically(
                        _table([0.0, 100_000.0], np.zeros((2, N_SAMPLES - 1))))], 'samples')
    after = _snapshot(ctl, names)
    kept = (ctl.loop is loop and loop._pending_table is pending and loop.table is in_use
            and loop.pid.gains == gains and ctl._pending_live is None)
    return before == after and kept, {
        k: 'changed' for k in names if before[k] != after[k]}


def _ilc_parameters(rig, ledger):
    ilc = rig.ilc
    names = list(ilc_module.PARAMETERS)
    before = _snapshot(ilc, names)
    one_by_one = [
        ('current_limit = 0 A (read-only)', _double('current_limit', 0.0), 'read-only'),
        ('learning_gain = 2.5 (read-only)', _double('learning_gain', 2.5), 'read-only'),
        ('q_cutoff_hz = 0 (read-only)', _double('q_cutoff_hz', 0.0), 'read-only'),
        ('tolerance_pa = -1 (read-only)', _double('tolerance_pa', -1.0), 'read-only'),
        ('patience = 0 (read-only)', Parameter('patience', value=0), 'read-only'),
        ('rollback_margin = inf (read-only)', _double('rollback_margin', math.inf),
         'read-only'),
        ('convergence_tol = 1.5 (read-only)', _double('convergence_tol', 1.5), 'read-only'),
        ('table_file = "/nonexistent/x.yaml" (read-only)',
         Parameter('table_file', value='/nonexistent/x.yaml'), 'read-only'),
        ('controller_node = "bad name!" (read-only)',
         Parameter('controller_node', value='bad name!'), 'read-only'),
        ('learning_enabled = "yes" (wrong type)', Parameter('learning_enabled', value='yes'),
         'wrong parameter type'),
        ('learning_enabled = 1 (wrong type)', Parameter('learning_enabled', value=1),
         'wrong parameter type'),
        ('table.sample_rate_hz = inf', _double('table.sample_rate_hz', math.inf),
         'out of range'),
        ('table.sample_rate_hz = 0', _double('table.sample_rate_hz', 0.0), 'out of range'),
        ('table.pressures_pa as strings (wrong type)',
         Parameter('table.pressures_pa', Parameter.Type.STRING_ARRAY, ['0']),
         'wrong parameter type'),
        ('undeclared parameter', Parameter('gain', value=1.0), 'undeclared'),
    ]
    for what, parameter, expected in one_by_one:
        _expect_refused(ledger, 'ilc', what + ' [service]',
                        rig.set_remote('ilc', [parameter]), expected)
    _expect_refused(ledger, 'ilc', 'patience = 2.5 [node.set_parameters]',
                    ilc.set_parameters([_double('patience', 2.5)]), 'read-only')
    after = _snapshot(ilc, names)
    return before == after and ilc.learner is None, {
        k: (before[k], after[k]) for k in names if before[k] != after[k]}


def _construction_error(factory, context, overrides, inspect=None):
    """
    Build a node in a namespace of its own; return ``(exception, None)`` or ``(None, seen)``.

    ``seen`` is ``inspect(node)`` of a node built without an exception (then destroyed).
    """
    try:
        node = factory(context=context, namespace='/rel8_%s' % uuid.uuid4().hex[:8],
                       parameter_overrides=overrides)
    except Exception as exc:    # any clear exception
        return exc, None
    seen = inspect(node) if inspect is not None else None
    node.destroy_node()
    return None, seen


def _construct(ledger, node, what, factory, kwargs, expected):
    """Build a node that must fail; record the exception (or that it was built)."""
    try:
        built = factory(**kwargs)
    except Exception as exc:    # any exception, as long as its text names the problem
        reason = '%s: %s' % (type(exc).__name__, exc)
        ledger.add('override', node, what, True, reason, expected.lower() in reason.lower())
        return
    built.destroy_node()
    ledger.add('override', node, what, False, 'constructed without an error', False)


def _bad_overrides(rig, ledger):
    context = rig.context
    base = rig.bridge_overrides()
    bridge_cases = [
        ('node_id = 0', [Parameter('node_id', value=0)], 'out of range'),
        ('node_id = 16', [Parameter('node_id', value=16)], 'out of range'),
        ('node_id = 15 (= default supply_node_id)',
         [Parameter('node_id', value=15), Parameter('supply_node_id', value=15)],
         'equals node_id'),
        ('supply_node_id = node_id', [Parameter('supply_node_id', value=NODE_ID)],
         'equals node_id'),
        ('supply_node_id = 16', [Parameter('supply_node_id', value=16)], 'out of range'),
        ('can_interface = "nope"', [Parameter('can_interface', value='nope')],
         'not a python-can interface'),
        ('can_channel = ""', [Parameter('can_channel', value='')], 'must not be empty'),
        ('bitrate = -1', [Parameter('bitrate', value=-1)], 'out of range'),
        ('receive_timeout = NaN', [_double('receive_timeout', math.nan)], 'out of range'),
        ('command_deadline = inf', [_double('command_deadline', math.inf)], 'out of range'),
        ('valve_lost_timeout = 0 s', [_double('valve_lost_timeout', 0.0)], 'out of range'),
        ('reconnect_backoff_initial 9 s > max 1 s',
         [_double('reconnect_backoff_initial', 9.0), _double('reconnect_backoff_max', 1.0)],
         'exceeds reconnect_backoff_max'),
        ('tick_rate = 0 Hz', [_double('tick_rate', 0.0)], 'out of range'),
        ('stamp_map_size = 0', [Parameter('stamp_map_size', value=0)], 'out of range'),
        ('fd = "yes" (wrong type)', [Parameter('fd', value='yes')], 'type'),
        ('autostart = 1 (wrong type)', [Parameter('autostart', value=1)], 'type'),
    ]
    for what, overrides, expected in bridge_cases:
        with can_virtual.channels_lock:
            buses = len(can_virtual.channels.get(rig.channel, []))
        namespace = '%s/bad_bridge_%s' % (rig.base, uuid.uuid4().hex[:6])
        _construct(ledger, 'can_bridge', what, CanBridge, dict(
            context=context, namespace=namespace, parameter_overrides=base + overrides),
            expected)
        with can_virtual.channels_lock:
            left = len(can_virtual.channels.get(rig.channel, [])) - buses
        if left:
            ledger.add('override', 'can_bridge', what + ': buses left open', False,
                       '%d bus(es) of the channel left open' % left, False)
    zeros = np.zeros((2, N_SAMPLES))
    nan_rows = zeros.copy()
    nan_rows[0, 5] = math.nan
    controller_cases = [
        ('kp = -1', [_double('kp', -1.0)], 'out of range'),
        ('td = NaN', [_double('td', math.nan)], 'out of range'),
        ('current_limit = inf', [_double('current_limit', math.inf)], 'out of range'),
        ('kp = "x" (wrong type)', [Parameter('kp', value='x')], 'type'),
        ('reference.type = "bogus"', [Parameter('reference.type', value='bogus')],
         'not one of'),
        ('sample_rate_hz = 0', [_double('sample_rate_hz', 0.0)], 'out of range'),
        ('table pressures [1e5, 0]', _table([100_000.0, 0.0], zeros), 'strictly increasing'),
        ('table rows 2 x 3199', _table([0.0, 100_000.0], np.zeros((2, N_SAMPLES - 1))),
         'samples'),
        ('table rows with a NaN', _table([0.0, 100_000.0], nan_rows), 'non-finite'),
        ('table rows of 2.5 A (beyond current_limit)',
         _table([0.0, 100_000.0], np.full((2, N_SAMPLES), 2.5)), 'current limit'),
        ('autostart = "yes" (wrong type)', [Parameter('autostart', value='yes')], 'type'),
    ]
    for what, overrides, expected in controller_cases:
        namespace = '%s/bad_controller_%s' % (rig.base, uuid.uuid4().hex[:6])
        _construct(ledger, 'controller', what, Controller, dict(
            context=context, namespace=namespace, parameter_overrides=overrides), expected)
    ilc_cases = [
        ('learning_gain = 2.5', [_double('learning_gain', 2.5)], 'out of range'),
        ('learning_gain = 0', [_double('learning_gain', 0.0)], 'out of range'),
        ('q_cutoff_hz = 0', [_double('q_cutoff_hz', 0.0)], 'out of range'),
        ('patience = 0', [Parameter('patience', value=0)], 'out of range'),
        ('tolerance_pa = -1', [_double('tolerance_pa', -1.0)], 'out of range'),
        ('kp (not an ilc parameter: the gains come with the records)',
         [_double('kp', 442.0)], 'unknown parameter'),
        ('current_limit = 0 A', [_double('current_limit', 0.0)], 'out of range'),
        ('convergence_tol = 1', [_double('convergence_tol', 1.0)], 'out of range'),
        ('table.sample_rate_hz = 0', [_double('table.sample_rate_hz', 0.0)], 'out of range'),
        ('controller_node = "bad name!"', [Parameter('controller_node', value='bad name!')],
         'invalid service name'),
        ('learning_enabled = "x" (wrong type)', [Parameter('learning_enabled', value='x')],
         'type'),
    ]
    for what, overrides, expected in ilc_cases:
        namespace = '%s/bad_ilc_%s' % (rig.base, uuid.uuid4().hex[:6])
        _construct(ledger, 'ilc', what, Ilc, dict(
            context=context, namespace=namespace, parameter_overrides=overrides), expected)


# -- the test -------------------------------------------------------------------------

@pytest.mark.reliability
def test_bad_ros_input_never_reaches_the_bus(rig, reliability_figure):
    """
    Reliability test 8: every bad input is refused with a reason, nothing bad is sent.

    Bad commands, bridge parameters and setpoints come first, before any valid command
    or setpoint: the listener must see no VALVE_COMMAND and no SUPPLY_COMMAND frame. Then
    one valid command (exactly one frame, its current and tick) and one valid setpoint
    (frames repeated every 100 ms); then bad setpoints again (every later SUPPLY_COMMAND
    still carries the valid setpoint) and commands naming an answered or older sample (no
    second VALVE_COMMAND). The controller and ilc parameters and the bad overrides at
    construction follow; the controller then answers a sample and the ilc learns a record.
    """
    start = time.monotonic()
    ledger = Ledger()
    bridge = rig.bridge
    first = rig.mark()

    _bad_commands(rig, ledger)
    bridge_kept, bridge_changed = _bridge_parameters(rig, ledger)
    _bad_setpoints(rig, ledger)
    bad_phase = rig.mark()
    early_commands = rig.frames_between(first, bad_phase, 'VALVE_COMMAND')
    early_setpoints = rig.frames_between(first, bad_phase, 'SUPPLY_COMMAND')

    # The bridge still works: one valid command answering a fresh sample, one frame.
    previous, _ = rig.sample()
    good_stamp, good_tick = rig.sample()
    sent = bridge.core.tx_frames['VALVE_COMMAND']
    rig.command(good_stamp, [GOOD_CURRENT_A])
    assert wait_for(lambda: bridge.core.tx_frames['VALVE_COMMAND'] > sent, TIMEOUT_S), \
        'the valid command was not sent: rejected %s' % bridge.core.cmd_rejected.snapshot()
    for what, stamp in (('stamp of the sample just answered', good_stamp),
                        ('stamp of an older sample than the answered one', previous)):
        _reject_command(rig, ledger, what, stamp, [0.1], ('superseded', 'late'))
    good_phase = rig.mark()
    good_commands = rig.frames_between(bad_phase, good_phase, 'VALVE_COMMAND')

    rig.setpoint_pub.publish(FluidPressure(fluid_pressure=GOOD_SETPOINT_PA))
    assert wait_for(lambda: bridge.core.tx_frames['SUPPLY_COMMAND'] > 0, TIMEOUT_S)
    setpoint_mark = rig.mark()
    _bad_setpoints(rig, ledger, ' (after a valid one)')
    time.sleep(0.3)                                  # >= 2 repeats of the 100 ms cycle
    late_mark = rig.mark()
    held = rig.frames_between(bad_phase, late_mark, 'SUPPLY_COMMAND')
    held_after_bad = rig.frames_between(setpoint_mark, late_mark, 'SUPPLY_COMMAND')
    other_setpoints = [f for f in held if f is None or
                       f.setpoint_pa != pytest.approx(GOOD_SETPOINT_PA, abs=0.1)]

    controller_kept, controller_changed = _controller_parameters(rig, ledger)
    ilc_kept, ilc_changed = _ilc_parameters(rig, ledger)
    _bad_overrides(rig, ledger)
    end_mark = rig.mark()
    extra_commands = rig.frames_between(good_phase, end_mark, 'VALVE_COMMAND')

    # The controller still answers a sample, the ilc still learns a record.
    answered = len(rig.controller_commands)
    rig.controller_state_pub.publish(_messages.joint_state(_stamp(5, 1234), 4e-5))
    controller_answers = wait_for(lambda: any(
        m.header.stamp == _stamp(5, 1234) for m in rig.controller_commands[answered:]),
        TIMEOUT_S)
    rig.trial_pub.publish(_messages.pack_trial(_record(250_000.0)))
    ilc_learns = wait_for(lambda: len(rig.ilc.outcomes) == 1, TIMEOUT_S)
    elapsed = time.monotonic() - start

    commands, setpoints = ledger.count('command'), ledger.count('setpoint')
    parameters, overrides = ledger.count('parameter'), ledger.count('override')
    total = len(ledger.cases)
    bad_frames = len(early_commands) + len(early_setpoints) + len(extra_commands) \
        + len(other_setpoints) + max(0, len(good_commands) - 1)
    with_reason = ledger.refused_with_reason()
    print('\n' + '\n'.join(ledger.lines()))
    print('command rejects by cause %s; setpoint rejects by cause %s; %.1f s'
          % ({k: v for k, v in bridge.core.cmd_rejected.snapshot().items() if v},
             {k: v for k, v in bridge.core.setpoint_rejected.snapshot().items() if v},
             elapsed))
    reliability_figure(
        RELIABILITY_ROW, 'bad ROS inputs (NaN/inf/out-of-range commands and setpoints, bad '
        'parameters on can_bridge, controller, ilc)',
        '%d commands, %d setpoints, %d runtime parameter sets (can_bridge %d, controller '
        '%d, ilc %d), %d bad overrides at construction; frames from bad input on the bus '
        '%d; rejected with a reason %d/%d; afterwards 1 valid command -> %d frame, valid '
        'setpoint held, controller answered %s, ilc learned %s; %d node defects it found '
        'fixed (regression tests)'
        % (commands, setpoints, parameters, ledger.count('parameter', 'can_bridge'),
           ledger.count('parameter', 'controller'), ledger.count('parameter', 'ilc'),
           overrides, bad_frames, with_reason, total, len(good_commands),
           'yes' if controller_answers else 'NO', 'yes' if ilc_learns else 'NO',
           FIXED_DEFECTS),
        '0 frames from bad input; every one refused with a reason; nodes keep working')
    assert not ledger.bad(), 'accepted, refused without a reason, or for another ' \
        'reason:\n' + '\n'.join(str(c) for c in ledger.bad())
    assert bad_frames == 0, (early_commands, early_setpoints, extra_commands, other_setpoints,
                             good_commands)
    assert len(good_commands) == 1 and good_commands[0] is not None
    assert good_commands[0].current_a == pytest.approx(GOOD_CURRENT_A, abs=1e-6)
    assert good_commands[0].tick == good_tick
    assert held_after_bad, 'the valid setpoint was not repeated after the bad ones'
    assert bridge_kept, 'can_bridge changed: %s' % bridge_changed
    assert controller_kept, 'controller changed: %s' % controller_changed
    assert ilc_kept, 'ilc changed: %s' % ilc_changed
    assert controller_answers and ilc_learns
    assert rig.ilc.outcomes[0].action == 'updated', rig.ilc.outcomes[0]
    assert bridge.is_active and bridge.supervisor.state == 'open'
    assert bridge.core.rx_rejected['internal_error'] == 0


# -- node defects found by this test, fixed: their regression tests ----------------------

def test_ilc_refuses_bad_table_parameters_at_runtime(context):
    """
    The ilc must refuse a broken ``table.*`` at run time, as the controller does.

    Fixed defect, it was:
    the ilc node has no on-set-parameters callback. ``table.pressures_pa = [3.0,
    1.0]`` (not increasing) and ``table.rows = [nan, 1.0]`` set through its parameter
    service answer ``successful=True`` and the parameters then read the bad values, while
    the learner keeps the table it built (the parameters no longer say what it uses).
    Expected: refused with a reason, previous values kept.
    """
    ilc = Ilc(context=context, namespace='/rel8_%s' % uuid.uuid4().hex[:8])
    checker = rclpy.create_node('rel8_ilc_checker', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(ilc)
    executor.add_node(checker)
    client = AsyncParameterClient(checker, ilc.get_fully_qualified_name())
    try:
        assert client.wait_for_services(timeout_sec=TIMEOUT_S)
        before = _snapshot(ilc, ['table.pressures_pa', 'table.rows'])
        results = [set_parameters(client, [parameter], timeout=TIMEOUT_S, executor=executor)[0]
                   for parameter in (_doubles('table.pressures_pa', [3.0, 1.0]),
                                     _doubles('table.rows', [math.nan, 1.0]))]
        after = _snapshot(ilc, ['table.pressures_pa', 'table.rows'])
        print('\nilc table.* at run time:', [(r.successful, r.reason) for r in results],
              'before', before, 'after', {k: str(v)[:40] for k, v in after.items()})
        assert all(not r.successful and r.reason for r in results), results
        assert after == before
    finally:
        executor.shutdown()
        ilc.destroy_node()
        checker.destroy_node()


@pytest.mark.parametrize('what, overrides', [
    ('pressures [2, 1]', [_doubles('table.pressures_pa', [2.0, 1.0])]),
    ('rows 7 x NaN', [_doubles('table.rows', [math.nan] * 7)]),
])
def test_ilc_constructed_with_bad_table_fails(context, what, overrides):
    """
    A bad table override must fail the ilc's construction.

    Fixed defect, it was:
    ``Ilc(parameter_overrides=[table.pressures_pa = [2.0, 1.0]])`` (or ``table.rows
    = 7 x NaN``) constructs without an error; the table is built only at the first trial
    record, which logs ``trial record not learned: pressures must be strictly increasing``
    (every record: nothing is ever learned). Expected: a clear exception at construction,
    as the controller raises for the same override.
    """
    raised, _ = _construction_error(Ilc, context, overrides)
    print('\nilc with table %s: %r' % (what, raised))
    assert raised is not None, 'ilc constructed with table %s' % what


def test_ilc_survives_an_unwritable_table_file(context, tmp_path):
    """
    A ``table_file`` that cannot be written must not kill the ilc node.

    Fixed defect, it was:
    ``table_file`` = a path in a missing directory is accepted at construction;
    the first learned record raises FileNotFoundError out of ``trial_callback``
    (``_publish_table`` -> ``write_table_file`` is outside its ``try``), so the executor's
    spin raises and the ilc process dies, after having set and pushed the table and
    without recording the outcome. Expected: the save failure logged (or the parameter
    refused at construction) and the node keeps learning.
    """
    namespace = '/rel8_%s' % uuid.uuid4().hex[:8]
    path = str(tmp_path / 'missing_dir' / 'learned.yaml')
    ilc = Ilc(context=context, namespace=namespace,
              parameter_overrides=[Parameter('table_file', value=path)])
    checker = rclpy.create_node('rel8_ilc_checker', namespace=namespace, context=context)
    publisher = checker.create_publisher(Float64MultiArray, 'controller/trial', 10)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(ilc)
    executor.add_node(checker)
    try:
        assert wait_for(lambda: publisher.get_subscription_count() > 0, TIMEOUT_S)
        for _ in range(2):
            publisher.publish(_messages.pack_trial(_record(250_000.0)))
        deadline = time.monotonic() + TIMEOUT_S
        while len(ilc.outcomes) < 2 and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)    # the OSError comes out of here
        assert [o.action for o in ilc.outcomes] == ['updated', 'updated']
    finally:
        executor.shutdown()
        ilc.destroy_node()
        checker.destroy_node()


@pytest.mark.parametrize('what, overrides', [
    ('pressure_window 0.2 s > hold_time 0.1 s', [_double('pressure_window', 0.2)]),
    ('dither_frequency_hz 9000 Hz >= Nyquist 8000 Hz',
     [_double('dither_frequency_hz', 9000.0)]),
])
def test_controller_constructed_inconsistent_fails(context, what, overrides):
    """
    An inconsistent combination of controller overrides must fail the construction.

    Fixed defect, it was:
    ``Controller(parameter_overrides=[pressure_window = 0.2 s])`` (> ``hold_time``
    0.1 s) or ``[dither_frequency_hz = 9000 Hz]`` (above Nyquist at 16 kHz) constructs
    without an exception: the autostart configure fails (``configure failed: ...``
    logged) and leaves an unconfigured node that answers nothing. Safe (no command is
    published), but unlike a bad table, which raises at construction. Expected: a clear
    exception at construction.
    """
    raised, state = _construction_error(Controller, context, overrides,
                                        lambda n: n._state_machine.current_state[1])
    print('\ncontroller with %s: raised %r, lifecycle state %s' % (what, raised, state))
    assert raised is not None, 'controller constructed (%s) with %s' % (state, what)


def test_controller_nan_upstream_pressure_makes_the_trial_invalid(context):
    """
    A trial whose upstream pressure was NaN throughout must not be a valid record.

    Fixed defect, it was:
    ``pressure_callback`` keeps a NaN ``valve/upstream_pressure`` as is and
    ``ControlLoop._start_trial`` computes ``dP_init = max(0.0, nan) = 0.0``: a trial whose
    pressure was never measured is recorded VALID at dP_init 0 Pa, and the ilc would learn
    it into the 0 Pa row. Expected: the non-finite pressure refused (counted, logged) and
    such a trial marked faulty.
    """
    namespace = '/rel8_%s' % uuid.uuid4().hex[:8]
    ctl = Controller(context=context, namespace=namespace, parameter_overrides=[
        _double('dither_amplitude', 0.0), _double('hold_time', 0.01),
        _double('pressure_window', 0.005), _double('settle_time', 0.005),
        Parameter('reference.type', value='step'), _double('reference.duration', 0.01),
        _double('reference.delay', 0.002), _double('reference.rise_time', 0.004)])
    checker = rclpy.create_node('rel8_trial_checker', namespace=namespace, context=context)
    records = []
    checker.create_subscription(Float64MultiArray, 'controller/trial',
                                lambda m: records.append(_messages.unpack_trial(m)), 10)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(ctl)
    executor.add_node(checker)
    try:
        assert ctl.enable_callback(SetBool.Request(data=True), SetBool.Response()).success
        assert ctl.start_trial_callback(Trigger.Request(), Trigger.Response()).success
        start = ctl.reference.start
        for k in range(2000):
            ctl.pressure_callback(FluidPressure(fluid_pressure=math.nan))
            ctl.state_callback(_messages.joint_state(_stamp(10, k * 62_500), start))
            if ctl.loop.trial_id and ctl.loop.phase.name != 'TRIAL':
                break
        deadline = time.monotonic() + TIMEOUT_S
        while not records and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        assert records, 'no trial record'
        record = records[0]
        print('\nNaN upstream pressure: trial %d dP_init %r Pa, valid %s, faults %s'
              % (record.trial_id, record.dp_init_pa, record.is_valid, record.faults))
        assert not record.is_valid, 'trial with NaN pressure recorded valid at dP_init ' \
            '%r Pa' % record.dp_init_pa
    finally:
        executor.shutdown()
        ctl.destroy_node()
        checker.destroy_node()
