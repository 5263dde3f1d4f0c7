"""
The paper's experiment through the full ROS and CAN stack.

The procedure is the offline one (:func:`~poppet_valve_ros.experiment.offline.learn_table`,
:func:`~poppet_valve_ros.experiment.offline.evaluate`); this module supplies its bench and
its learning through ROS:

- :class:`RosBench`: a driver node sets the supply (``supply/setpoint``, absolute Pa) and
  waits until ``supply/pressure`` settled (the offline tolerance for the offline time, counted
  in 10 ms SUPPLY_STATE samples of simulated time); a trial is ``controller/start_trial``
  and its record comes back on ``controller/trial``. A fixed feedforward row is set on the
  controller as a one-row table (a one-row table clamps to that row at every pressure), the
  table as the learned table (``set_parameters_atomically``). The waits for the supply and
  for a trial are bounded in the valve's ticks (the bridge's ``valve/tick`` diagnostic), not
  in wall time: they end on a stall of ``STALL_S`` or after the offline time of valve time
  without the event; a safe state the controller latched ends a trial's wait at once.
- :class:`RosLearning`: the ilc node learns; the driver switches its ``learning_enabled``
  parameter per trial (the last trial at each pressure is not learned from, as offline)
  and waits until the controller accepted the table the ilc node pushed.
- :class:`EmbeddedStack`: emulator thread, can_bridge, controller, ilc and driver in one
  process over python-can ``virtual`` (DDS between the nodes; the loop's nodes on an
  EventsExecutor, the driver on a SingleThreadedExecutor of its own);
  :class:`ProcessStack`: valve_sim, can_bridge, controller and ilc each a process of its own
  (:func:`~poppet_valve_ros.launcher.spawn_ros_process`), the driver in this one.
"""

import math
import os
import socket
import subprocess
import sys
import sysconfig
import threading
import time
import types
import uuid

import numpy as np
from poppet_valve_ros.controllers.lookup_table import LookupTable
from poppet_valve_ros.controllers.table_file import table_from_parameters
from poppet_valve_ros.controllers.table_file import table_to_parameters
from poppet_valve_ros.errors import ValveError
from poppet_valve_ros.errors import ValveTimeoutError
from poppet_valve_ros.launcher import ros_environment
from poppet_valve_ros.launcher import spawn_ros_process
from poppet_valve_ros.references import paper_reference
from poppet_valve_ros.tick_timing import TickProgress

#: SUPPLY_STATE period of simulated time in lockstep (DBC cycle time) [s].
SUPPLY_PERIOD_S = 0.01
#: Lockstep idle pace of the emulator in valve-loop mode: none, it runs only for its orders
#: and trials (so a run's ticks do not depend on how long the stack took to engage it).
VALVE_LOOP_IDLE_RATE_HZ = 0.0
#: Longest wall time to wait for one answer of the graph (service, parameters) [s].
CALL_TIMEOUT = 30.0
#: Longest wall time for a table push of the ilc node to reach the controller [s].
PUSH_TIMEOUT = 10.0
#: Longest wall time the valve's tick may stand still while the driver waits for the
#: supply or a trial [s]: a stall (the bridge reports the tick once a second).
STALL_S = 30.0
_POLL = 0.002


class StackError(ValveError):
    """The stack did not come up or did not answer."""


def wall_timeout(config):
    """
    Return the wall-clock limit [s] of one supply wait or trial in valve-loop mode.

    There the valve runs only for its orders (its ticks stand still between them), so the
    waits are bounded in wall time; ``config.max_wait`` is simulated time, and the stack runs
    at least about 300 ticks/s. In the host loop they are bounded in ticks
    (:meth:`RosBench.wait_ticking`).
    """
    return max(60.0, config.max_wait * config.sample_rate_hz / 300.0)


def _wait(predicate, timeout, what, alive=None):
    deadline = time.monotonic() + timeout
    while not predicate():
        if alive is not None:
            alive()
        if time.monotonic() > deadline:
            raise ValveTimeoutError(f'{what}: nothing within {timeout:.0f} s')
        time.sleep(_POLL)


class RosBench:
    """
    The bench of the procedure through ROS: a driver node talking to the stack.

    The node is spun by another thread (:class:`EmbeddedStack`, :class:`ProcessStack`);
    the methods here block the calling thread only.

    Parameters
    ----------
    node : rclpy.node.Node
        The driver node.
    config : ExperimentConfig
        Run settings (rate, tolerances, ambient pressure).
    alive : callable, optional
        Called while waiting; raises when a part of the stack died.
    recorder : bool, optional
        An MCAP recorder runs: :meth:`prepare` waits until it subscribed to the trials.
    loop : {'host', 'valve'}, optional
        The stack's loop mode. In valve-loop mode a lockstep valve runs only for its
        orders: the supply settles on a SETTLE the bridge sends for each setpoint, whose
        answer (``supply settled`` on ``valve/trial_status``) ends :meth:`set_supply`.

    """

    def __init__(self, node, config, alive=None, recorder=False, loop='host'):
        from poppet_valve_ros.nodes import _messages
        from diagnostic_msgs.msg import DiagnosticArray
        from rcl_interfaces.msg import ParameterEvent
        from rclpy.parameter_client import AsyncParameterClient
        from rclpy.qos import DurabilityPolicy
        from rclpy.qos import QoSProfile
        from rclpy.qos import ReliabilityPolicy
        from sensor_msgs.msg import FluidPressure
        from std_msgs.msg import Float64MultiArray
        from std_msgs.msg import String
        from std_srvs.srv import SetBool
        from std_srvs.srv import Trigger
        self._messages, self._fluid, self._trigger, self._set_bool = \
            _messages, FluidPressure, Trigger, SetBool
        self.node, self.config, self._alive = node, config, alive
        self.recorder = recorder
        self.valve_loop = loop == 'valve'
        self._settled = None        # valve-loop mode: setpoints the bridge saw settle [Pa]
        #: Valve-loop mode: the controller's word on requested trials that did not run.
        self.not_run = []
        if self.valve_loop:
            from diagnostic_msgs.msg import DiagnosticStatus
            self._settled = []
            reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
            node.create_subscription(DiagnosticStatus, 'valve/trial_status',
                                     self._on_trial_status, reliable)
            node.create_subscription(String, 'controller/trial_not_run', self._on_not_run,
                                     reliable)
        self.reference = paper_reference(config.sample_rate_hz)
        self.ambient_pa = config.params.supply.ambient_pressure
        self.timeout = wall_timeout(config)
        #: The flow sensor's readings of the last trial, per sample [kg/s] (NaN: none; the
        #: sensor sends at 100 Hz).
        self.last_mass_flow = np.full(len(self.reference), np.nan)
        self._lock = threading.Lock()
        self.records, self.table_events, self._supply = [], 0, []
        self._table_key = None
        self._mode = 'table'        # the controller's feedforward parameter
        node.create_subscription(Float64MultiArray, 'controller/trial', self._on_trial, 10)
        #: The controller's last ``controller/mode`` (latched), or None before the first.
        self.controller_mode = None
        node.create_subscription(String, 'controller/mode', self._on_mode, QoSProfile(
            depth=1, reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL))
        node.create_subscription(FluidPressure, 'supply/pressure', self._on_supply, 100)
        #: The valve's ticks from the bridge's ``valve/tick`` diagnostic: what bounds the
        #: waits for the supply and for a trial (lockstep: they advance as fast as the
        #: machine lets the loop run, so wall time would fail a slow machine).
        self.progress = TickProgress(STALL_S)
        node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics, 10)
        node.create_subscription(ParameterEvent, '/parameter_events', self._on_event, 100)
        self._setpoint = node.create_publisher(FluidPressure, 'supply/setpoint', 10)
        self._enable = node.create_client(SetBool, 'controller/enable')
        self._start = node.create_client(Trigger, 'controller/start_trial')
        self._valve_enable = node.create_client(SetBool, 'valve/enable')
        self.controller_params = AsyncParameterClient(node, 'controller')
        self.ilc_params = AsyncParameterClient(node, 'ilc')

    # -- callbacks (executor thread) ------------------------------------------------------

    def _on_trial_status(self, msg):
        if msg.message == 'supply settled':
            values = {kv.key: kv.value for kv in msg.values}
            with self._lock:
                self._settled.append(float(values.get('setpoint_pa', 'nan')))

    def _on_trial(self, msg):
        with self._lock:
            self.records.append(msg)

    def _on_not_run(self, msg):
        with self._lock:
            self.not_run.append(msg.data)

    def _on_diagnostics(self, msg):
        for status in msg.status:
            if status.hardware_id.startswith('valve '):      # the bridge's (one valve)
                for kv in status.values:
                    if kv.key == 'valve/tick' and kv.value.isdigit():
                        with self._lock:
                            self.progress.see(int(kv.value))

    def _on_mode(self, msg):
        self.controller_mode = msg.data

    def _on_supply(self, msg):
        with self._lock:
            self._supply.append(msg.fluid_pressure)

    def _on_event(self, msg):
        if msg.node.rstrip('/').split('/')[-1] == 'controller' and any(
                p.name in ('table.rows', 'profile_rows.rows')
                for p in msg.changed_parameters + msg.new_parameters):
            with self._lock:
                self.table_events += 1

    # -- helpers --------------------------------------------------------------------------

    def wait(self, predicate, timeout, what):
        """Wait until ``predicate()`` (raises ValveTimeoutError, or when the stack died)."""
        _wait(predicate, timeout, what, self._alive)

    def wait_ticking(self, predicate, valve_s, what):
        """
        Wait until ``predicate()`` while the valve's ticks advance.

        Raises ValveTimeoutError when the tick stood still for :data:`STALL_S` of wall time
        (a stall: a part stopped answering) or advanced by more than ``valve_s`` of valve
        time [s] without the event (it does not come, however fast the machine); or when
        the stack died. In valve-loop mode, bounded by :attr:`timeout` of wall time instead.
        """
        if self.valve_loop:
            return self.wait(predicate, self.timeout, what)
        with self._lock:
            since = self.progress.mark()
        budget = int(valve_s * self.config.sample_rate_hz)

        def done():
            if predicate():
                return True
            with self._lock:
                try:
                    self.progress.check(what, since, budget)
                except TimeoutError as exc:
                    raise ValveTimeoutError(str(exc)) from None
            return False

        _wait(done, math.inf, what, self._alive)

    def result(self, future, what, timeout=CALL_TIMEOUT):
        """Wait for ``future`` and return its result."""
        self.wait(future.done, timeout, what)
        if future.exception() is not None:
            raise StackError(f'{what}: {future.exception()}')
        return future.result()

    def call(self, client, request, what):
        """Call a service and return the response."""
        self.wait(client.service_is_ready, CALL_TIMEOUT, f'service {client.srv_name}')
        return self.result(client.call_async(request), what)

    def set_parameters(self, client, parameters, what):
        """Set parameters atomically on another node; raise StackError when refused."""
        self.wait(client.services_are_ready, CALL_TIMEOUT, f'parameters of {what}')
        response = self.result(client.set_parameters_atomically(parameters), what)
        if not response.result.successful:
            raise StackError(f'{what} refused: {response.result.reason}')

    def get_parameters(self, client, names, what):
        """Return the values of parameters of another node (rcl_interfaces values)."""
        self.wait(client.services_are_ready, CALL_TIMEOUT, f'parameters of {what}')
        return self.result(client.get_parameters(names), what).values

    # -- the bench ------------------------------------------------------------------------

    def prepare(self):
        """Wait for the stack, enable the controller (and through it the valve)."""
        self.wait(self._valve_enable.service_is_ready, 60.0, 'service valve/enable')
        self.wait(self.controller_params.services_are_ready, 60.0, 'controller parameters')
        # An MCAP recorder (a node named 'recorder') must hear the first trial too: wait
        # until its subscription shows in the graph, then let matching settle. Told, not
        # looked up: a recorder not discovered yet when the graph was asked was skipped, and
        # the run's file then lacked a trial (a full test run).
        if self.recorder:
            self.wait(lambda: any(info.node_name == 'recorder' for info in
                                  self.node.get_subscriptions_info_by_topic(
                                      '/controller/trial')), 30.0, 'recorder subscription')
        time.sleep(0.5)
        # The controller discovers valve/enable on its own (another process may take a
        # while under load): until it has, its answer says so, and the call is repeated.
        deadline = time.monotonic() + 60.0
        while True:
            response = self.call(self._enable, self._set_bool.Request(data=True), 'enable')
            if response.success and 'valve/enable requested' in response.message:
                break
            if not response.success or time.monotonic() > deadline:
                raise StackError(f'controller/enable: {response.message}')
            time.sleep(0.2)
        if not self.valve_loop:     # a lockstep valve in valve-loop mode waits parked
            self.wait(lambda: self._supply, 60.0, 'first supply/pressure sample')

    def set_supply(self, dp_pa):
        """Set the supply to ``dp_pa`` gauge [Pa] and wait until it settled."""
        cfg = self.config
        target = self.ambient_pa + dp_pa
        need = max(1, int(round(cfg.supply_settle_time / SUPPLY_PERIOD_S)))
        with self._lock:
            self._supply.clear()
            if self._settled is not None:
                self._settled.clear()
        self._setpoint.publish(self._fluid(fluid_pressure=float(target)))
        state = {'ok': 0, 'seen': 0}

        def settled():
            with self._lock:
                if self._settled and self._settled[-1] == float(target):
                    return True         # the valve's SETTLE: it waits parked from here
                new, self._supply[:] = list(self._supply), []
            for value in new:
                state['ok'] = state['ok'] + 1 if abs(value - target) < cfg.supply_tolerance_pa \
                    else 0
            return state['ok'] >= need

        self.wait_ticking(settled, cfg.max_wait, f'supply settling at {dp_pa:.0f} Pa')

    def _set_table(self, table):
        key = (tuple(table.pressures_pa), table.rows.tobytes())
        if key == self._table_key:
            return
        params = self._messages.table_parameters(table_to_parameters(table))
        self.set_parameters(self.controller_params, params, 'controller table')
        self._table_key = key

    def _set_mode(self, mode):
        """Set the controller's ``feedforward`` (table, general, none) if it changes."""
        if mode != self._mode:
            from rclpy.parameter import Parameter
            self.set_parameters(self.controller_params, [Parameter('feedforward', value=mode)],
                                f'controller feedforward {mode}')
            self._mode = mode

    def use_table(self, table):
        """Put ``table`` on the controller (the ilc node replaces it with each push)."""
        self._set_table(table)
        self._set_mode('table')

    def set_reference(self, reference, spec):
        """
        Run the next trials on ``reference``: the controller's ``reference.*`` from ``spec``.

        Set in one atomic call with ``feedforward: none`` (a learned table of another
        length would refuse the change), no stiffness compensation and no pressure
        feedforward (eq. (8) alone, as the offline bench); :meth:`run_trial` picks the
        feedforward.
        """
        from poppet_valve_ros.nodes.controller import reference_parameters
        self._set_reference_values(dict(reference_parameters(spec), stiffness_compensation=0.0,
                                        pressure_feedforward=0.0),
                                   f'controller reference {reference.name}')
        self.reference = reference
        self.last_mass_flow = np.full(len(reference), np.nan)

    def set_flow_profile(self, spec, characteristic, air_force=None, compensation=1.0,
                         pressure_feedforward=0.0, pressure_fade_pa=()):
        """
        Follow a mass-flow profile from the next trial on: the controller's flow mode.

        The characteristic (``flow.*``), the air force (``air_force.coefficients``,
        ``stiffness_compensation``, ``pressure_feedforward``, ``pressure_feedforward_fade``
        from ``pressure_fade_pa`` [Pa]), ``friction_tracking`` as the run's config has it,
        and the profile
        (``reference.*`` of type ``flow_step`` or ``flow_ramp``) in one atomic call with
        ``feedforward: none``; the controller makes each trial's position reference from
        the pressure the last trial of the same feedforward mode measured, and the trial
        record carries it.
        """
        from poppet_valve_ros.nodes.controller import reference_parameters
        values = reference_parameters(spec)
        values.update({'flow.knots_m': [float(x) for x in characteristic.knots_m],
                       'flow.conductances': [float(x) for x in characteristic.conductances],
                       'flow.critical_ratio': float(characteristic.critical_ratio),
                       'flow.sensor_time_constant': float(
                           characteristic.sensor_time_constant_s),
                       'air_force.coefficients': [] if air_force is None
                       else [float(x) for x in air_force.coefficients],
                       'stiffness_compensation': 0.0 if air_force is None
                       else float(compensation),
                       'pressure_feedforward': 0.0 if air_force is None
                       else float(pressure_feedforward),
                       'pressure_feedforward_fade': [float(x) for x in pressure_fade_pa],
                       'friction_tracking': bool(self.config.friction_tracking)})
        self._set_reference_values(values, f'controller mass-flow profile {spec.get("name")}')
        self.reference = None           # each record carries its own

    def _set_reference_values(self, values, what):
        """Set reference values on the controller with ``feedforward: none``, atomically."""
        from rclpy.parameter import Parameter
        values = dict(values, feedforward='none')
        # Lists typed: an empty one would be taken for a byte array.
        self.set_parameters(self.controller_params, [
            Parameter(k, Parameter.Type.DOUBLE_ARRAY, v) if isinstance(v, list)
            else Parameter(k, value=v) for k, v in values.items()], what)
        self._mode, self._table_key = 'none', None

    def run_trial(self, table=None, feedforward=None):
        """
        Run one trial and return its :class:`TrialRecord` (position = reference - error).

        ``feedforward`` (a fixed row [A]) goes to the controller as a one-row table,
        ``table`` as itself; ``'general'`` runs the controller's generalising feedforward
        (the ilc node's weights), ``'none'`` feedback alone; with neither the controller
        keeps its table (the ilc's).
        """
        if isinstance(feedforward, str):
            self._set_mode(feedforward)
        elif feedforward is None and table is None:
            self._set_mode('table')             # the controller's own (the ilc's)
        elif feedforward is not None:
            row = np.asarray(feedforward, dtype=float)
            table = LookupTable([0.0], row[None, :], self.config.sample_rate_hz,
                                current_limit=self.config.params.poppet.current_limit)
        if table is not None:
            self._set_table(table)
            self._set_mode('table')
        with self._lock:
            n, refused = len(self.records), len(self.not_run)
        response = self.call(self._start, self._trigger.Request(), 'start_trial')
        if not response.success:
            raise StackError(f'controller/start_trial: {response.message}')
        # In valve-loop mode a trial the valve refused, or whose program was not made,
        # ends at once and says so: no record comes.
        self.wait_ticking(lambda: self._recorded(n) or len(self.not_run) > refused,
                          self.config.max_wait, 'trial record')
        if not self._recorded(n):
            with self._lock:
                reason = self.not_run[-1]
            raise StackError(f'controller: {reason}')
        with self._lock:
            msg = self.records[n]
        record = self._messages.unpack_trial(msg)
        if self.reference is not None:
            m = min(len(record.error), len(self.reference))
            record.reference = np.asarray(self.reference.positions[:m], dtype=float)
        record.position = record.reference - record.error[:len(record.reference)]
        self.last_mass_flow = (record.mass_flow if record.mass_flow is not None
                               else np.full(len(record.error), np.nan))
        return record

    def _recorded(self, n):
        """
        Tell whether record ``n`` came; raise StackError once the controller latched safe.

        A safe state latched before the trial started withdraws the request (no record
        ever comes); one latched during the trial cuts it short (an invalid record). Either
        way the run cannot go on until someone resets the fault.
        """
        with self._lock:
            if len(self.records) > n:
                return True
        if self.controller_mode == 'safe':
            raise StackError('controller latched its safe state while a trial was pending '
                             '(controller/mode safe; the controller\'s log says why)')
        return False

    def learned_table(self, node='controller'):
        """
        Return the table of the controller, or of the ``'ilc'``, as a LookupTable.

        The controller's is what the ilc node pushed last or the bench set since; the
        ilc node's what it learned.
        """
        names = ['table.pressures_pa', 'table.rows', 'table.sample_rate_hz']
        client = self.ilc_params if node == 'ilc' else self.controller_params
        p, rows, rate = self.get_parameters(client, names, f'{node} table')
        return table_from_parameters(
            list(p.double_array_value), list(rows.double_array_value), rate.double_value,
            n_samples=len(self.reference),
            current_limit=self.config.params.poppet.current_limit)


class RosLearning:
    """
    Learning by the ilc node: ``learning_enabled`` per trial, wait for its table push.

    Parameters
    ----------
    bench : RosBench
        The bench through ROS.

    """

    def __init__(self, bench):
        self.bench = bench
        self._enabled = None

    def enable(self, on):
        """Switch the ilc node's learning (only when it changes)."""
        if on != self._enabled:
            from rclpy.parameter import Parameter
            self.bench.set_parameters(self.bench.ilc_params,
                                      [Parameter('learning_enabled', value=bool(on))],
                                      'ilc learning_enabled')
            self._enabled = on

    @property
    def table(self):
        """LookupTable: the table the ilc node learned so far."""
        return self.bench.learned_table('ilc')

    def trial(self, bench, learn, feedforward=None):
        """
        Run one trial; the ilc node learns if ``learn``; wait for its push to the controller.

        ``feedforward`` is the controller's kind for this trial (None: as set); the trial
        record and the outcome (``action``: pushed, not pushed, rejected) are returned.
        """
        self.enable(learn)
        events = bench.table_events
        record = bench.run_trial(feedforward=feedforward)
        if not learn:
            return record, None
        if not record.is_valid:
            return record, types.SimpleNamespace(action='rejected (faulty trial)')
        try:
            bench.wait(lambda: bench.table_events > events, PUSH_TIMEOUT, 'ilc table push')
        except ValveTimeoutError:
            bench.node.get_logger().warn('no push from the ilc node after a trial of '
                                         f'{record.reference_name}')
            return record, types.SimpleNamespace(action='not pushed')
        return record, types.SimpleNamespace(action='pushed')


class RosGeneralTraining:
    """
    Training of the generalising feedforward by the ilc node (basis-function ILC).

    Each trial runs the controller's ``feedforward: general`` on the reference set on it,
    with the ilc node's learning on; the node fits the trial into the row nearest its
    ``dP_init`` and pushes the weights, which are on the controller before the next trial.

    Parameters
    ----------
    learning : RosLearning
        Switches the ilc node's learning and waits for its pushes.

    """

    def __init__(self, learning):
        self.learning = learning

    def trial(self, bench, pressure_pa):
        """Run one trial with the generalising feedforward; the ilc node learns from it."""
        return self.learning.trial(bench, True, feedforward='general')[0]

    def finish(self, bench):
        """Switch the ilc node's learning off: no later trial reaches it."""
        self.learning.enable(False)


class RosProfileRows:
    """
    The profiles' own rows learned by the ilc node (its ``profile_rows``), through ROS.

    Each trial runs the controller's ``feedforward: general`` on the profile set on it, with
    the ilc node's learning on: the node learns the rows of the trial's reference from the
    part they added and pushes them as the controller's ``profile_rows.*``, which are on
    the controller before the next trial (the offline twin:
    :class:`~poppet_valve_ros.experiment.flow_tracking.LocalProfileRows`). ``learning``, a
    :class:`RosLearning`, switches the ilc node's learning and waits for its pushes.
    """

    def __init__(self, learning):
        self.learning = learning
        self._names = {}            # the controller's name of each profile -> the entry's

    def _rows_mode(self, bench, on):
        from rclpy.parameter import Parameter
        bench.set_parameters(bench.ilc_params, [Parameter('profile_rows', value=bool(on))],
                             'ilc profile_rows')

    def start(self, bench, specs):
        """Switch the ilc node to learning rows of the references' own."""
        from poppet_valve_ros.nodes.controller import reference_name
        self._names = {reference_name(spec): spec['name'] for spec in specs}
        self._rows_mode(bench, True)

    def trial(self, bench, name):
        """Run one trial with the generalising feedforward; the ilc node learns its rows."""
        return self.learning.trial(bench, True, feedforward='general')

    def finish(self, bench):
        """
        Switch the ilc node's learning off, and back to refining the feedforward.

        Returns the profiles' rows on the controller (name -> LookupTable, the entries'
        names): what the ilc node pushed.
        """
        from poppet_valve_ros.controllers.table_file import profile_rows_from_parameters
        self.learning.enable(False)
        self._rows_mode(bench, False)
        names = ['profile_rows.references', 'profile_rows.pressures_pa',
                 'profile_rows.samples', 'profile_rows.rows']
        refs, pressures, samples, rows = bench.get_parameters(
            bench.controller_params, names, 'controller profile_rows')
        tables = profile_rows_from_parameters(
            list(refs.string_array_value), list(pressures.double_array_value),
            list(samples.integer_array_value), list(rows.double_array_value),
            bench.config.sample_rate_hz)
        return {self._names[name]: table for name, table in tables.items()
                if name in self._names}


def _node_parameters(config, loop='host'):
    """Return ``(controller, ilc, bridge)`` parameter dicts for the run's settings."""
    rate = float(config.sample_rate_hz)
    pressures = [float(p) * 1e6 for p in config.table_pressures_mpa]
    controller = {'sample_rate_hz': rate, 'table.pressures_pa': pressures,
                  'table.sample_rate_hz': rate,
                  'current_limit': float(config.params.poppet.current_limit),
                  'ambient_pressure_pa': float(config.params.supply.ambient_pressure)}
    ilc = {'patience': int(config.iterations) + 1, 'learning_gain': float(config.learning_gain),
           'table.pressures_pa': pressures, 'table.sample_rate_hz': rate,
           'current_limit': float(config.params.poppet.current_limit),
           'grow_after': int(config.grow_after),
           'max_rows': config.max_rows}
    # Lockstep: the simulated poppet waits for each command, so a late one harms nothing;
    # the deadline (50 ms by default, for a realtime valve) is 1 s here, half the valve's
    # watchdog, which leaves the bridge time to have a refused sample answered again. A
    # host stall is no danger either, so heartbeat loss (which latches the controller's
    # safe state) waits as long as the valve's watchdog (EXPERIMENT_WATCHDOG_S).
    bridge = {'tick_rate': rate, 'command_deadline': 1.0,
              'valve_lost_timeout': EXPERIMENT_WATCHDOG_S}
    if loop == 'valve':                 # the valve closes the loop; the nodes move trials
        controller['loop_mode'] = bridge['loop_mode'] = 'valve'
        # The valve's SETTLE asks what set_supply asks: the supply settles on its clock.
        bridge.update(supply_settle_tolerance=float(config.supply_tolerance_pa),
                      supply_settle_time=float(config.supply_settle_time))
    return controller, ilc, bridge


def _overrides(values):
    from rclpy.parameter import Parameter
    return [Parameter(k, value=v) for k, v in values.items()]


class EmbeddedStack:
    """
    Emulator thread, can_bridge, controller, ilc and the driver node in one process.

    Over a python-can ``virtual`` channel of its own; the nodes talk DDS. One
    EventsExecutor thread serves can_bridge, controller and ilc, a SingleThreadedExecutor
    thread the driver node.
    Use as a context manager; :meth:`close` stops everything and is safe to call twice.

    Parameters
    ----------
    config : ExperimentConfig
        Run settings.
    recorder : bool, optional
        An MCAP recorder runs (see :class:`RosBench`).
    loop : str, optional
        ``'host'`` (default): the controller closes the loop through the bus every tick;
        ``'valve'``: the valve runs it, the nodes move trial programs and logs.

    """

    transport = 'embedded (python-can virtual, one process, DDS between the nodes)'

    def __init__(self, config, recorder=False, loop='host'):
        self.config = config
        self.recorder = recorder
        self.loop = loop
        if loop == 'valve':
            self.transport = self.transport[:-1] + '; valve-loop mode)'
        self._closed = False
        self.context = self.executor = self._driver_executor = self.bus = None
        self.firmware = None
        self.nodes, self._threads = [], []

    def __enter__(self):
        """Bring the stack up; see :meth:`open`."""
        return self.open()

    def __exit__(self, *exc):
        """Stop the stack; see :meth:`close`."""
        self.close()

    def open(self):
        """Start emulator and nodes; return this stack with ``bench`` ready."""
        import can
        from poppet_valve_ros.firmware.emulator import FirmwareConfig
        from poppet_valve_ros.firmware.emulator import ValveFirmware
        from poppet_valve_ros.nodes.can_bridge import CanBridge
        from poppet_valve_ros.nodes.controller import Controller
        from poppet_valve_ros.nodes._runner import make_executor
        from poppet_valve_ros.nodes.ilc import Ilc
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.logging import LoggingSeverity
        from rclpy.parameter import Parameter
        from rclpy.signals import SignalHandlerOptions
        cfg = self.config
        try:
            self.context = rclpy.Context()
            rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
            channel = 'experiment_%s' % uuid.uuid4().hex[:8]
            self.bus = can.Bus(interface='virtual', channel=channel)
            self.firmware = ValveFirmware(self.bus, FirmwareConfig(
                rate_hz=cfg.sample_rate_hz, seed=cfg.seed, watchdog_s=EXPERIMENT_WATCHDOG_S,
                idle_rate_hz=VALVE_LOOP_IDLE_RATE_HZ if self.loop == 'valve' else None,
                initial_position_m=paper_reference(cfg.sample_rate_hz).start), cfg.params)
            controller, ilc, bridge = _node_parameters(cfg, self.loop)
            ctx = self.context
            self.nodes.append(CanBridge(context=ctx, parameter_overrides=[
                Parameter('can_channel', value=channel)] + _overrides(bridge)))
            self.nodes.append(Controller(context=ctx, parameter_overrides=_overrides(controller)))
            self.ilc = Ilc(context=ctx, parameter_overrides=_overrides(ilc))
            self.nodes.append(self.ilc)
            self.driver = rclpy.create_node('experiment', context=ctx)
            self.nodes.append(self.driver)
            for node in self.nodes:  # the per-trial INFO lines would bury the progress bar
                node.get_logger().set_level(LoggingSeverity.WARN)
            self.bench = RosBench(self.driver, cfg, self._alive, self.recorder, self.loop)
            # The loop's nodes on an EventsExecutor (one dispatch costs ~20 us, the
            # SingleThreadedExecutor's rebuilt wait set of four nodes ~1 ms); the driver,
            # whose waits and parameter clients are no part of the loop, on its own.
            self.executor = make_executor(context=ctx)
            for node in self.nodes:
                if node is not self.driver:
                    self.executor.add_node(node)
            self._driver_executor = SingleThreadedExecutor(context=ctx)
            self._driver_executor.add_node(self.driver)
            self._threads = [
                threading.Thread(target=self._spin, args=(self.executor,), daemon=True,
                                 name='executor'),
                threading.Thread(target=self._spin, args=(self._driver_executor,),
                                 daemon=True, name='driver executor'),
                threading.Thread(target=self.firmware.run, daemon=True, name='valve_sim')]
            for thread in self._threads:
                thread.start()
            self.bench.prepare()
        except BaseException:
            self.close()
            raise
        return self

    def _spin(self, executor):
        from rclpy.executors import ExternalShutdownException
        try:
            while self.context.ok() and not self._closed:
                executor.spin_once(timeout_sec=0.05)
        except ExternalShutdownException:
            pass

    def _alive(self):
        for thread in self._threads:
            if not thread.is_alive():
                raise StackError(f'the {thread.name} thread stopped')

    def close(self):
        """Stop the executors and the nodes, then the emulator; shut rclpy's context down."""
        if self._closed:
            return
        self._closed = True
        import rclpy
        # The nodes go first: a bridge still reading a stopped emulator would declare the
        # valve lost (and the controller latch safe) on a normal shutdown of a slow host.
        for thread in self._threads:
            if thread.name != 'valve_sim':
                thread.join(5.0)
        for executor in (self.executor, self._driver_executor):
            if executor is not None:
                executor.shutdown(timeout_sec=2.0)
        for node in self.nodes:
            node.destroy_node()
        if self.firmware is not None:
            self.firmware.stop()
        for thread in self._threads:
            thread.join(5.0)
        if self.bus is not None:
            self.bus.shutdown()
        if self.context is not None:
            rclpy.try_shutdown(context=self.context)


#: Watchdog of the emulated valve during an experiment [s]. In lockstep the simulation waits
#: for every command, so a stall of the host (a loaded 2-core machine, a process starting)
#: is no danger to a simulated poppet; the firmware default of 0.2 s tripped the valve into
#: SAFE in such stalls and ended runs. The watchdog itself is tested with its defaults.
EXPERIMENT_WATCHDOG_S = 2.0


def in_private_netns():
    """
    Tell whether this process sees no network interface but loopback.

    That is the property that matters for ``udp_multicast``: with ``lo`` alone nothing can
    leave the machine. ``socket.if_nameindex`` asks the kernel for the interfaces of the
    calling process's network namespace (``/sys/class/net`` would show the namespace of the
    sysfs mount, and ``/proc/1/ns/net`` may be unreadable or differ in a container).
    """
    try:
        return [name for _, name in socket.if_nameindex()] == ['lo']
    except OSError:
        return False


def _script(name):
    return os.path.join(sysconfig.get_path('scripts'), name)


def _ros_args(values):
    out = ['--ros-args', '--log-level', 'warn']
    for k, v in values.items():
        if isinstance(v, list):
            v = '[' + ','.join(repr(float(x)) for x in v) + ']'
        elif isinstance(v, bool):
            v = 'true' if v else 'false'
        out += ['-p', f'{k}:={v}']
    return out


class ProcessStack(EmbeddedStack):
    """
    valve_sim, can_bridge, controller and ilc as processes; the driver node here.

    On ``interface``/``channel`` (``socketcan``/``vcan0``, or ``udp_multicast`` only inside a
    private network namespace: this process must already run in one, see
    :func:`in_private_netns`). Every process gets :func:`ros_environment` (LOCALHOST
    discovery, this process's ROS_DOMAIN_ID).

    Parameters
    ----------
    config : ExperimentConfig
        Run settings.
    interface, channel : str
        python-can interface and channel of the bus.
    log_dir : str, optional
        Folder for each process's log (``<name>.log``); ``None``: discard.
    recorder : bool, optional
        An MCAP recorder runs (see :class:`RosBench`).
    loop : str, optional
        As for :class:`EmbeddedStack`.

    """

    def __init__(self, config, interface, channel, log_dir=None, recorder=False,
                 loop='host'):
        super().__init__(config, recorder, loop)
        if interface == 'udp_multicast' and not in_private_netns():
            raise StackError('udp_multicast only inside a private network namespace')
        self.interface, self.channel, self.log_dir = interface, channel, log_dir
        self.transport = f'processes ({interface} {channel}, one process per part, DDS' + (
            '; valve-loop mode)' if loop == 'valve' else ')')
        self.processes = {}

    def open(self):
        """Start the processes and the driver node; return this stack with ``bench``."""
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions
        cfg = self.config
        env = ros_environment()
        controller, ilc, bridge = _node_parameters(cfg, self.loop)
        bridge.update({'can_interface': self.interface, 'can_channel': self.channel})
        commands = {
            'valve_sim': [_script('valve_sim'), '--interface', self.interface, '--channel',
                          self.channel, '--rate', repr(float(cfg.sample_rate_hz)), '--seed',
                          str(cfg.seed), '--watchdog', repr(EXPERIMENT_WATCHDOG_S)]
            + (['--idle-rate', repr(VALVE_LOOP_IDLE_RATE_HZ)] if self.loop == 'valve' else []),
            'can_bridge': [_script('can_bridge')] + _ros_args(bridge),
            'controller': [_script('controller')] + _ros_args(controller),
            'ilc': [_script('ilc')] + _ros_args(ilc)}
        try:
            for name, cmd in commands.items():
                log = subprocess.DEVNULL
                if self.log_dir:
                    log = open(os.path.join(self.log_dir, f'{name}.log'), 'w')
                self.processes[name] = spawn_ros_process(
                    cmd, env, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                    start_new_session=True)
                if log is not subprocess.DEVNULL:
                    log.close()
            self.context = rclpy.Context()
            rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
            self.driver = rclpy.create_node('experiment', context=self.context)
            self.nodes.append(self.driver)
            self.bench = RosBench(self.driver, cfg, self._alive, self.recorder, self.loop)
            self._driver_executor = SingleThreadedExecutor(context=self.context)
            self._driver_executor.add_node(self.driver)
            self._threads = [threading.Thread(target=self._spin, args=(self._driver_executor,),
                                              daemon=True, name='driver executor')]
            self._threads[0].start()
            self.bench.prepare()
        except BaseException:
            self.close()
            raise
        return self

    def _alive(self):
        super()._alive()
        for name, proc in self.processes.items():
            if proc.poll() is not None:
                raise StackError(f'{name} exited with {proc.returncode}')

    def close(self):
        """Stop the driver, then every process (SIGINT, SIGKILL after 10 s)."""
        if self._closed:
            return
        super().close()
        import signal
        for proc in self.processes.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        deadline = time.monotonic() + 10.0
        for proc in self.processes.values():
            try:
                proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def python_command(module, *args):
    """Return the command line running ``python -m module args`` with this interpreter."""
    return [sys.executable, '-m', module] + list(args)
