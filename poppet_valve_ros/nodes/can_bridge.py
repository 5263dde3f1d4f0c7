"""
``can_bridge``: ROS 2 node between the valve CAN bus and the ROS graph.

Topics, services and parameters are tabled in ``doc/nodes.md``. The logic lives
in :mod:`poppet_valve_ros.bridge` (no ROS); this file only converts messages and owns the
threads: a reader thread that blocks in ``bus.recv``, judges every queued frame and
publishes the newest sample at once (no python-can Notifier: its hand-off to another thread
costs ~90 us), and the executor thread whose command callback
encodes and sends at once. Header stamps are the frames' python-can receive timestamps
(epoch seconds, as the ROS system clock) when within 1 s of the node clock, else the node
clock at receive; a sample's age at the command deadline counts from that stamp too, so
time a frame spent queued (behind a flood, or a slow reader) counts.
"""

import sys
import threading
import time

import can
from diagnostic_msgs.msg import DiagnosticArray
from diagnostic_msgs.msg import DiagnosticStatus
from diagnostic_msgs.msg import KeyValue
from geometry_msgs.msg import Vector3Stamped
from poppet_valve_ros.bridge import BridgeConfig
from poppet_valve_ros.bridge import BridgeCore
from poppet_valve_ros.bridge import BusGone
from poppet_valve_ros.bridge import BusSupervisor
from poppet_valve_ros.bridge import CommandRejected
from poppet_valve_ros.bridge import frame_stamp_ns
from poppet_valve_ros.bridge import FlowSample
from poppet_valve_ros.bridge import PressureSample
from poppet_valve_ros.bridge import SupplySample
from poppet_valve_ros.bridge import ValveSample
from poppet_valve_ros.bridge.supervisor import BUS_FAILURES
from poppet_valve_ros.bridge.valve_loop_worker import ValveLoopWorker
from poppet_valve_ros.can_codec import ValveMode
from poppet_valve_ros.nodes import _messages
from poppet_valve_ros.nodes._logging import Throttle
from poppet_valve_ros.nodes._runner import build_or_destroy
from poppet_valve_ros.nodes._runner import release_lifecycle
from poppet_valve_ros.nodes._runner import run_node
from poppet_valve_ros.nodes.parameters import Param
from poppet_valve_ros.nodes.parameters import ParameterSpec
from poppet_valve_ros.valve_loop.blocks import transfer_ids
from rclpy.lifecycle import LifecycleNode
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.qos import DurabilityPolicy
from rclpy.qos import QoSProfile
from rclpy.qos import ReliabilityPolicy
from sensor_msgs.msg import FluidPressure
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_msgs.msg import String
from std_msgs.msg import UInt32
from std_srvs.srv import SetBool
from std_srvs.srv import Trigger

USAGE = ('usage: can_bridge [--single-threaded-executor] [--ros-args -p can_interface:=... '
         '-p can_channel:=... -p node_id:=N ... | --params-file config/can_bridge.yaml]')
#: Joint name of the poppet in ``valve/state``.
JOINT = 'poppet'
#: Period of the E2E and heartbeat timeout checks in the reader thread [s].
POLL_PERIOD = 0.01
#: Re-send period of the supply setpoint (DBC GenMsgCycleTime of SUPPLY_COMMAND) [s].
SUPPLY_PERIOD = 0.1
#: Most frames the reader handles in one go before it publishes the newest sample.
DRAIN_LIMIT = 256
#: Command rejections logged at info, not warn, while the valve is not enabled.
QUIET_CAUSES = ('late', 'superseded', 'unknown_stamp')
#: Values of ``loop_mode``.
LOOP_MODES = ('host', 'valve')


def check_parameters(values):
    """
    Return why a set of parameter values is inconsistent, or None.

    The cross-check of :data:`PARAMETERS` (types, finiteness and ranges are the spec's).

    Parameters
    ----------
    values : dict of str to object
        Parameter values.

    Returns
    -------
    str or None
        Reason quoting the bad value, None if valid.

    """
    interface = values.get('can_interface')
    if interface is not None and interface not in can.VALID_INTERFACES:
        return 'can_interface=%r is not a python-can interface: %s' % (
            interface, ', '.join(sorted(can.VALID_INTERFACES)))
    if values.get('can_channel', 'x') == '':
        return 'can_channel must not be empty'
    if values.get('supply_node_id') and values.get('supply_node_id') == values.get('node_id'):
        return 'supply_node_id=%r equals node_id: each node needs its own id (0: no ' \
            'regulator)' % values['supply_node_id']
    initial, high = values.get('reconnect_backoff_initial'), values.get('reconnect_backoff_max')
    if initial is not None and high is not None and initial > high:
        return 'reconnect_backoff_initial=%r s exceeds reconnect_backoff_max=%r s' % (
            initial, high)
    return None


#: The parameters (doc/nodes.md; ``PARAMETERS.markdown_table()``).
PARAMETERS = ParameterSpec([
    Param('can_interface', 'string', 'virtual',
          'python-can interface (socketcan, udp_multicast, virtual, pcan, ...)'),
    Param('can_channel', 'string', 'vcan0',
          'python-can channel (vcan0, can0, a multicast group, ...)'),
    Param('node_id', 'int', 1, 'CAN node id of the valve', range=(1, 15)),
    Param('supply_node_id', 'int', 15, 'CAN node id of the supply regulator; 0: none',
          range=(0, 15)),
    Param('bitrate', 'int', 0, 'CAN bitrate; 0: leave the interface as configured', 'bit/s',
          (0, 8_000_000)),
    Param('fd', 'bool', False, 'open the bus in CAN FD mode (protocol frames stay classic)'),
    Param('receive_timeout', 'double', 0.05, 'bus.recv timeout of the reader thread', 's',
          (0.001, 1.0), runtime=True),
    Param('valve_lost_timeout', 'double', 0.35, 'heartbeat silence (period 0.1 s) after '
          'which a node is lost', 's', (0.01, 60.0), runtime=True),
    Param('state_timeout', 'double', 0.5, 'E2E NO_DATA timeout of VALVE_STATE and '
          'VALVE_PRESSURE', 's', (0.001, 60.0)),
    Param('reconnect_backoff_initial', 'double', 0.1, 'first delay before reopening a '
          'vanished bus', 's', (0.001, 60.0), runtime=True),
    Param('reconnect_backoff_max', 'double', 5.0, 'largest reopen delay (the delay doubles '
          'per failure)', 's', (0.001, 600.0), runtime=True),
    Param('command_deadline', 'double', 0.05, 'largest age of the answered sample when a '
          'command is sent', 's', (0.0001, 10.0), runtime=True),
    Param('diagnostics_period', 'double', 1.0, 'period of /diagnostics', 's', (0.05, 60.0)),
    Param('tick_rate', 'double', 16_000.0, 'firmware control tick rate (velocity finite '
          'difference)', 'Hz', (1.0, 100_000.0)),
    Param('velocity_cutoff', 'double', 1_000.0, 'cut-off of the first-order velocity '
          'low-pass', 'Hz', (0.1, 100_000.0)),
    Param('stamp_map_size', 'int', 64, 'recent valve/state stamps a command may answer',
          range=(1, 4096)),
    Param('status_period', 'double', 0.02, 'largest period of valve/status (also sent on '
          'every change)', 's', (0.001, 60.0)),
    Param('error_hold', 'double', 1.0, 'a bus error or send failure keeps the bus state at '
          'least warning this long', 's', (0.001, 600.0)),
    Param('bus_off_timeout', 'double', 0.5, 'bus-off lasting this long without a controller '
          'restart reopens the bus', 's', (0.001, 600.0)),
    Param('send_failure_limit', 'int', 10, 'failed sends in a row that declare the bus gone '
          '(reopen)', range=(1, 1_000_000)),
    Param('autostart', 'bool', True, 'configure and activate at start (false: wait for '
          'lifecycle transitions)'),
    Param('loop_mode', 'string', 'host', "'host': the controller closes the loop through the "
          "bus every tick; 'valve': the valve runs its own loop, the bridge moves trial "
          'programs and logs (valve/trial_hold, valve/trial_program, valve/trial_log)',
          choices=LOOP_MODES),
    Param('supply_settle_tolerance', 'double', 1_500.0, 'valve-loop mode: after each new '
          'supply/setpoint the valve is asked (SETTLE) to report once the supply stayed '
          'within this of it for supply_settle_time (a lockstep valve runs only until then)',
          'Pa', (1.0, 65_535.0)),
    Param('supply_settle_time', 'double', 0.3, 'valve-loop mode: see supply_settle_tolerance',
          's', (0.001, 65.535)),
    Param('transfer_timeout', 'double', 5.0, 'valve-loop mode: longest wait for each answer '
          'of the valve after the last progress of a transfer', 's', (0.01, 600.0)),
    Param('transfer_retries', 'int', 3, 'valve-loop mode: rounds in a row of lost program or '
          'log segments sent again that may bring none', range=(0, 100)),
], check=check_parameters)


class CanBridge(LifecycleNode):
    """
    Bridge of one valve (and its supply regulator) on one CAN bus; see the module.

    A lifecycle node: ``configure`` opens the bus and starts the reader thread (it fails,
    leaving the node unconfigured, if the bus cannot be opened), ``activate`` lets samples
    out and commands in, ``deactivate`` sends one DISABLE frame and stops both, ``cleanup``
    stops the reader and closes the bus. With ``autostart`` (default) the node configures
    and activates itself at construction, as ``ros2 run`` users expect.
    """

    def __init__(self, **kwargs):
        super().__init__('can_bridge', **kwargs)
        build_or_destroy(self, LifecycleNode, self._build)

    def _build(self):
        self._reject_throttle, self._quiet_throttle = Throttle(1.0), Throttle(10.0)
        self._reader_throttle = Throttle(1.0)
        # Unknown overrides, bad values and inconsistent sets raise here: the node is not built.
        self._params = PARAMETERS.declare(self)
        PARAMETERS.attach(self, self._params, apply=self._apply_callback)
        p = self._params
        self.core = None
        self.supervisor = None
        self._reader = None
        self._active = False
        self._stop = threading.Event()
        self._setpoint = None
        self._open_bus = None
        self._status_key = None
        self._status_due = 0.0
        self._bus_state_sent = None
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self._state_msg = JointState(name=[JOINT], position=[0.0], velocity=[0.0],
                                     effort=[0.0])
        self._pressure_msg = FluidPressure(fluid_pressure=0.0, variance=0.0)
        self._state_pub = self.create_lifecycle_publisher(JointState, 'valve/state', 10)
        self._pressure_pub = self.create_lifecycle_publisher(FluidPressure,
                                                             'valve/upstream_pressure', 10)
        self._supply_pub = self.create_lifecycle_publisher(FluidPressure, 'supply/pressure',
                                                           10)
        # No message of common_interfaces is a mass flow: vector.x carries it [kg/s].
        self._flow_msg = Vector3Stamped()
        self._flow_pub = self.create_lifecycle_publisher(Vector3Stamped, 'valve/mass_flow', 10)
        # Visible in every state, so that a controller and an operator see an inactive or
        # lost bridge: diagnostics, valve status and bus state.
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._status_pub = self.create_publisher(DiagnosticArray, 'valve/status', latched)
        self._bus_state_pub = self.create_publisher(String, 'can/bus_state', latched)
        self.create_subscription(JointState, 'valve/current_command', self.command_callback, 10)
        #: Valve-loop mode: the worker thread (built at configure) and its topics.
        self.worker = None
        self._valve_loop = p['loop_mode'] == 'valve'
        #: This valve's transfer identifiers (its frames and the echo of the bridge's own,
        #: which udp_multicast loops back): the worker's, never the core's.
        self._transfer_ids = frozenset(transfer_ids(p['node_id']))
        #: Node ids whose frames the worker needs: the valve's and its regulator's (on a
        #: shared bus the other valves' frames would only cost it time).
        self._worker_nodes = frozenset(n for n in (p['node_id'], p['supply_node_id']) if n)
        if self._valve_loop:
            reliable = QoSProfile(depth=4, reliability=ReliabilityPolicy.RELIABLE)
            self._log_pub = self.create_publisher(Float64MultiArray, 'valve/trial_log',
                                                  reliable)
            self._trial_status_pub = self.create_publisher(DiagnosticStatus,
                                                           'valve/trial_status', reliable)
            self.create_subscription(Float64MultiArray, 'valve/trial_program',
                                     self.program_callback, reliable)
            self.create_subscription(UInt32, 'valve/trial_hold', self.hold_callback, reliable)
        self.create_subscription(FluidPressure, 'supply/setpoint', self.setpoint_callback, 10)
        self.create_service(SetBool, 'valve/enable', self.enable_callback)
        self.create_service(Trigger, 'valve/reset_fault', self.reset_fault_callback)
        self.create_timer(p['diagnostics_period'], self.diagnostics_callback)
        self.create_timer(SUPPLY_PERIOD, self.supply_timer_callback)
        self._hardware_id = 'valve %d on %s:%s' % (p['node_id'], p['can_interface'],
                                                   p['can_channel'])
        #: Commands, setpoints refused while not active (all states).
        self.rejected_inactive = 0
        self.transitions = {'configure': 0, 'activate': 0, 'deactivate': 0, 'cleanup': 0}
        # The first log call of a process costs ~100 ms (_logging): paid here, not in the loop.
        self.get_logger().info('%s, tick rate %g Hz, %s loop' % (
            self._hardware_id, p['tick_rate'], p['loop_mode']))
        if p['autostart']:
            self.trigger_configure()
            if self.core is not None:
                self.trigger_activate()

    @property
    def is_active(self):
        """Tell whether the node is in the lifecycle state ``active`` (bool)."""
        return self._active

    # -- lifecycle -----------------------------------------------------------------------

    def on_configure(self, state):
        """Open the bus and start the reader thread; FAILURE if the bus cannot be opened."""
        p = self._params
        core = BridgeCore(BridgeConfig(
            node_id=p['node_id'], supply_node_id=p['supply_node_id'] or None,
            state_timeout=p['state_timeout'], valve_lost_timeout=p['valve_lost_timeout'],
            command_deadline=p['command_deadline'], tick_rate=p['tick_rate'],
            velocity_cutoff=p['velocity_cutoff'], stamp_map_size=p['stamp_map_size'],
            error_hold=p['error_hold'], bus_off_timeout=p['bus_off_timeout'],
            send_failure_limit=p['send_failure_limit'], telemetry=self._valve_loop))
        bus_kwargs = {'interface': p['can_interface'], 'channel': p['can_channel']}
        bus_kwargs.update({'bitrate': p['bitrate']} if p['bitrate'] else {})
        bus_kwargs.update({'fd': True} if p['fd'] else {})
        supervisor = BusSupervisor(lambda: can.Bus(**bus_kwargs),
                                   p['reconnect_backoff_initial'],
                                   p['reconnect_backoff_max'], log=self._log)
        bus = supervisor.ensure_open()
        if bus is None:
            self.get_logger().error('configure failed: %s' % supervisor.last_error)
            return TransitionCallbackReturn.FAILURE
        core.bus_state.opened(time.monotonic())
        self.core, self.supervisor, self._open_bus = core, supervisor, bus
        self._setpoint = None
        self._status_key = None
        self._stop.clear()
        if self._valve_loop:
            self.worker = ValveLoopWorker(
                self._worker_send, p['node_id'], p['supply_node_id'] or None,
                timeout_s=p['transfer_timeout'], retries=p['transfer_retries'],
                on_log=self._on_trial_log, on_event=self._on_trial_event,
                on_held=self._on_held, on_settled=self._on_settled)
            self.worker.start()
        self._reader = threading.Thread(target=self._reader_loop, name='can_bridge_reader',
                                        daemon=True)
        self._reader.start()
        self.transitions['configure'] += 1
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state):
        """Let samples out (lifecycle publishers) and commands in."""
        result = super().on_activate(state)
        self._active = True
        self.transitions['activate'] += 1
        return result

    def on_deactivate(self, state):
        """Send one DISABLE frame (coil to its safe current), then refuse commands."""
        if self.worker is not None:
            self.worker.request_engage(False)
        elif self.core is not None:
            self._mode_request(ValveMode.DISABLE)
        self._active = False
        self.transitions['deactivate'] += 1
        return super().on_deactivate(state)

    def on_cleanup(self, state):
        """Stop the reader thread and close the bus."""
        self._teardown()
        self.transitions['cleanup'] += 1
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state):
        """Release the bus whatever the state."""
        self._active = False
        self._teardown()
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state):
        """Release the bus; the node returns to unconfigured."""
        self._active = False
        self._teardown()
        return TransitionCallbackReturn.SUCCESS

    def _teardown(self):
        self._stop.set()
        worker, self.worker = self.worker, None
        if worker is not None:
            worker.stop()
        reader, self._reader = self._reader, None
        if reader is not None and reader.is_alive() and reader is not threading.current_thread():
            reader.join(timeout=2.0)
        if self.supervisor is not None:
            self.supervisor.close()
        if self.core is not None:
            self.core.bus_state.gone()
            if self.context.ok():       # not after SIGINT: the context is already shut down
                self._publish_status(time.monotonic(), force=True, closed=True)
        self.core = self.supervisor = self._open_bus = None

    # -- parameters --------------------------------------------------------------------

    def _apply_callback(self, names):
        """Take accepted changes into use (post-set; ``self._params`` already holds them)."""
        if self.core is not None:
            self.core.command_deadline = self._params['command_deadline']
            self.core.valve.timeout = self._params['valve_lost_timeout']
            if self.core.supply is not None:
                self.core.supply.timeout = self._params['valve_lost_timeout']
            self.supervisor.backoff_initial = self._params['reconnect_backoff_initial']
            self.supervisor.backoff_max = self._params['reconnect_backoff_max']

    # -- reader thread (hot path in) ---------------------------------------------------

    def _reader_loop(self):
        next_poll = 0.0
        while not self._stop.is_set():
            polled = next_poll
            try:
                next_poll = self._reader_step(next_poll)
            except Exception as exc:  # the reader must never die; count and go on
                if not self.context.ok():
                    break               # shut down (SIGINT) while publishing: just stop
                core = self.core
                if core is not None:
                    core.rx_rejected.inc('internal_error')
                if self._reader_throttle.due():
                    self.get_logger().error('reader: %s: %s%s' % (
                        type(exc).__name__, exc, self._reader_throttle.note()))
            if next_poll != polled and not self.context.ok():
                break                   # checked once per poll period (it takes a lock)

    def _clock_ns(self):
        """Return the node clock [ns]: the system clock unless ROS time (sim time) is on."""
        clock = self.get_clock()
        if getattr(clock, 'ros_time_is_active', False):
            return clock.now().nanoseconds
        return time.time_ns()

    def _reader_step(self, next_poll):
        """
        Receive (or reopen), handle every frame already queued, publish the newest samples.

        A host that fell behind (a stall, a flood) catches up at once: every queued frame
        is judged (E2E counters, lost-sample counts, heartbeats), but of the valve samples
        only the newest VALVE_STATE and VALVE_PRESSURE are published, so the controller
        answers the valve's present tick and not a backlog. Returns the next poll time.
        """
        core, supervisor = self.core, self.supervisor
        if core is None:
            self._stop.wait(POLL_PERIOD)
            return next_poll
        bus = supervisor.ensure_open()
        msg = None
        if bus is None:
            core.bus_state.gone()
            self._stop.wait(min(max(supervisor.seconds_to_next_attempt(), 0.001),
                                self._params['receive_timeout']))
        else:
            if bus is not self._open_bus:      # reopened after a failure
                self._open_bus = bus
                core.bus_state.opened(time.monotonic())
            msg = self._recv(bus, self._params['receive_timeout'])
        state = pressure = None
        drained = 0
        while msg is not None:
            now = time.monotonic()
            if not msg.is_error_frame:
                supervisor.mark_healthy()   # bus-state timing: core.bus_state.poll below
            clock_ns = self._clock_ns()
            stamp = frame_stamp_ns(msg.timestamp, clock_ns)
            # The frame's age counts from its receive stamp: time queued behind other frames
            # (a flood, a slow reader) is part of a sample's age at the command deadline.
            received = now - min(max(clock_ns - stamp, 0) * 1e-9, 1.0)
            worker = self.worker
            if worker is not None and (msg.arbitration_id & 0x7F) in self._worker_nodes:
                worker.feed(msg)
                if msg.arbitration_id in self._transfer_ids and not msg.is_extended_id:
                    core.rx_frames.inc('VALVE_LOOP_TRANSFER')
                    drained += 1
                    msg = self._recv(bus, 0.0) if drained < DRAIN_LIMIT else None
                    continue
            out = core.on_frame(msg.arbitration_id, msg.data, received, stamp,
                                is_extended_id=msg.is_extended_id,
                                is_remote_frame=msg.is_remote_frame,
                                is_error_frame=msg.is_error_frame)
            kind = type(out)
            if kind is ValveSample:
                if state is not None and state.tick != out.tick:    # not a re-send
                    core.skipped_samples += 1
                state = out
            elif kind is PressureSample:
                pressure = out
            elif out is not None:
                self._publish(out)
            drained += 1
            msg = self._recv(bus, 0.0) if drained < DRAIN_LIMIT else None
        if pressure is not None:        # first: the controller answers the state at once
            self._publish(pressure)
        if state is not None:
            self._publish(state)
        now = time.monotonic()
        if now >= next_poll:
            for event in core.poll(now):
                self._publish(event)
            if core.bus_state.poll(now):
                supervisor.lost('bus-off for more than %g s without a controller restart'
                                % core.bus_state.bus_off_timeout)
                core.bus_state.gone()
            self._publish_status(now)
            return now + POLL_PERIOD
        return next_poll

    def _recv(self, bus, timeout):
        """Return the next frame within ``timeout`` [s], or None (a failure is counted)."""
        try:
            return bus.recv(timeout)
        except BUS_FAILURES as exc:
            core = self.core
            core.bus_errors.inc('recv')
            core.bus_state.on_recv_failure(time.monotonic())
            self.supervisor.lost('%s: %s' % (type(exc).__name__, exc))
            core.bus_state.gone()
            return None

    def _publish_status(self, now, force=False, closed=False):
        """
        Publish ``valve/status`` when it changed or every ``status_period``.

        ``closed``: the node closed the bus itself (cleanup, shutdown), so ``gone`` is
        published but logged at info: a deliberate close is no fault.
        """
        core = self.core
        status = core.status(now)
        key = status.key()
        if not force and key == self._status_key and now < self._status_due:
            return
        self._status_key, self._status_due = key, now + self._params['status_period']
        self._status_pub.publish(_messages.pack_valve_status(
            status, self.get_clock().now().nanoseconds, self._hardware_id))
        if status.bus_state != self._bus_state_sent:
            self._bus_state_sent = status.bus_state
            self._bus_state_pub.publish(String(data=status.bus_state))
            self._log('warn' if status.bus_state != 'active' and not closed else 'info',
                      'CAN bus state %s' % status.bus_state + (' (closed)' if closed else ''))

    def _publish(self, out):
        # The messages of the reader thread are built once and refilled (publish serializes
        # them at once); only the reader thread publishes samples.
        kind = type(out)
        if kind is ValveSample:
            msg = self._state_msg
            msg.position[0], msg.velocity[0], msg.effort[0] = \
                out.position_m, out.velocity_mps, out.current_a
            _stamp(msg, out.stamp_ns)
            self._state_pub.publish(msg)
        elif kind is PressureSample or kind is SupplySample:
            msg = self._pressure_msg
            msg.fluid_pressure = out.pressure_pa
            _stamp(msg, out.stamp_ns)
            (self._pressure_pub if kind is PressureSample else self._supply_pub).publish(msg)
        elif kind is FlowSample:
            msg = self._flow_msg
            msg.vector.x = out.mass_flow_kg_s
            _stamp(msg, out.stamp_ns)
            self._flow_pub.publish(msg)
        else:
            self._log(out.level, out.text)

    def _log(self, level, text):
        # One call site per severity: rclpy loggers refuse a severity change at one site.
        logger = self.get_logger()
        if level == 'error':
            logger.error(text)
        elif level == 'warn':
            logger.warning(text)
        else:
            logger.info(text)

    # -- executor thread (hot path out) ------------------------------------------------

    def _send(self, arbitration_id, data, counters):
        core, supervisor = self.core, self.supervisor
        try:
            supervisor.send(can.Message(arbitration_id=arbitration_id, data=data,
                                        is_extended_id=False))
            core.bus_state.on_send(True, time.monotonic())
            return True
        except BusGone:
            counters.inc('bus_gone')
        except BUS_FAILURES as exc:
            core.bus_errors.inc('send')
            counters.inc('send_error')
            if core.bus_state.on_send(False, time.monotonic()):
                supervisor.lost('%d sends failed in a row, last: %s: %s' % (
                    core.bus_state.send_failure_limit, type(exc).__name__, exc))
                core.bus_state.gone()
        return False

    def _inactive(self, counters, what):
        """Count and refuse something that arrived while the node is not active."""
        if self._active and self.core is not None:
            return False
        if self.core is not None:
            counters.inc('inactive')
        self.rejected_inactive += 1
        self._reject('%s refused: node not active (lifecycle state %s)'
                     % (what, self._state_machine.current_state[1]))
        return True

    def command_callback(self, msg):
        """Send the coil current ``effort[0]`` [A] answering the sample ``header.stamp``."""
        core = self.core
        if self._inactive(core.cmd_rejected if core else None, 'command'):
            return
        if self._valve_loop:
            core.cmd_rejected.inc('valve_loop_mode')
            return self._reject('command refused: loop_mode valve (the valve runs its own '
                                'loop)')
        if len(msg.effort) < 1:
            core.cmd_rejected.inc('bad_message')
            return self._reject('command without effort[0] (coil current [A])')
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        start = time.monotonic()
        try:
            arbitration_id, data, _, age = core.command(stamp, msg.effort[0], start)
        except CommandRejected as exc:
            return self._reject('command rejected (%s): %s' % (exc.cause, exc), exc.cause)
        if self._send(arbitration_id, data, core.cmd_rejected):
            core.latency.add(age + time.monotonic() - start)  # state frame in -> command out
            core.tx_frames.inc('VALVE_COMMAND')

    def _reject(self, text, cause=None):
        # A late or superseded command while the valve is not enabled (lockstep idle pace,
        # a controller catching up) harms nothing: counted in valve/status, logged at info
        # now and then. While the valve is enabled it spoils a trial: a warning. Throttled
        # here, not by rclpy (see _logging: a call rclpy throttles still costs ~0.4 ms).
        state = self.core.last_state if self.core is not None else None
        if cause in QUIET_CAUSES and (state is None or not state.enabled):
            if self._quiet_throttle.due():
                self.get_logger().info(text + self._quiet_throttle.note())
        elif self._reject_throttle.due():
            self.get_logger().warning(text + self._reject_throttle.note())

    def setpoint_callback(self, msg):
        """Send the absolute supply pressure setpoint ``fluid_pressure`` [Pa]."""
        if self._inactive(self.core.setpoint_rejected if self.core else None, 'setpoint'):
            return
        try:
            frame = self.core.supply_frame(msg.fluid_pressure)
        except CommandRejected as exc:
            return self._reject('supply setpoint rejected (%s): %s' % (exc.cause, exc))
        self._setpoint = msg.fluid_pressure
        if self._send(*frame, self.core.setpoint_rejected):
            self.core.tx_frames.inc('SUPPLY_COMMAND')
        if self.worker is not None:     # a lockstep valve runs until the supply settled
            self.worker.request_settle(msg.fluid_pressure,
                                       self._params['supply_settle_tolerance'],
                                       self._params['supply_settle_time'])

    def supply_timer_callback(self):
        """Repeat the last valid supply setpoint (DBC cycle time 100 ms)."""
        if self._active and self._setpoint is not None and self.supervisor is not None \
                and self.supervisor.bus is not None:
            if self._send(*self.core.supply_frame(self._setpoint), self.core.setpoint_rejected):
                self.core.tx_frames.inc('SUPPLY_COMMAND')

    def _mode_request(self, mode):
        self.core.request_mode(mode)
        frame = self.core.mode_frame(time.monotonic())
        if frame is not None and self._send(frame[0], frame[1], self.core.cmd_rejected):
            self.core.tx_frames.inc('VALVE_COMMAND')
            return True, '%s sent answering tick %d' % (mode.name, frame[2])
        return True, '%s set; it goes with the next command' % mode.name

    def enable_callback(self, request, response):
        """Set the mode of the commands: ENABLE (true) or DISABLE (false)."""
        mode = ValveMode.ENABLE if request.data else ValveMode.DISABLE
        if not self._active:
            response.success = False
            response.message = 'node not active (lifecycle): nothing sent'
        elif self.worker is not None:
            self.worker.request_engage(request.data)
            response.success = True
            response.message = ('VALVE_LOOP (valve-loop mode) requested' if request.data
                                else 'DISABLE requested')
        else:
            response.success, response.message = self._mode_request(mode)
        return response

    def reset_fault_callback(self, request, response):
        """Send one RESET_FAULT frame (coil off) to clear a latched fault."""
        if not self._active:
            response.success = False
            response.message = 'node not active (lifecycle): nothing sent'
        elif self.worker is not None:
            self.worker.request_mode(ValveMode.RESET_FAULT)
            response.success, response.message = True, 'RESET_FAULT requested'
        else:
            response.success, response.message = self._mode_request(ValveMode.RESET_FAULT)
        return response

    # -- valve-loop mode -----------------------------------------------------------------

    def program_callback(self, msg):
        """Hand a trial program to the worker (it adds the valve's boot id and sends it)."""
        if not self._active or self.worker is None:
            self.rejected_inactive += 1
            return self._on_trial_event('warn', None, 'trial program refused: node not '
                                                      'active')
        try:
            program_id = int(msg.data[0]) if msg.data else None
            _messages.unpack_program(msg, 0)          # the layout is checked here, now
        except (ValueError, TypeError) as exc:
            return self._on_trial_event('error', None, 'trial program refused: %s' % exc)
        self.worker.submit(lambda boot_id: _messages.unpack_program(msg, boot_id))
        self.get_logger().debug('trial program %s queued' % program_id)

    def hold_callback(self, msg):
        """Ask the valve for the next trial's ``dP_init`` once it held ``data`` ticks."""
        if not self._active or self.worker is None:
            self.rejected_inactive += 1
            return self._on_trial_event('warn', None, 'trial hold refused: node not active')
        self.worker.request_hold(msg.data)

    def _on_held(self, dp_init_pa, ticks):
        """Publish that the valve held (worker thread): its ``dP_init`` for the program."""
        self._publish_trial_status(DiagnosticStatus.OK, 'held', None,
                                   dp_init_pa=repr(float(dp_init_pa)), ticks=str(int(ticks)))

    def _on_settled(self, setpoint_pa, seconds):
        """Publish that the supply settled at ``setpoint_pa`` (worker thread)."""
        self._publish_trial_status(DiagnosticStatus.OK, 'supply settled', None,
                                   setpoint_pa=repr(float(setpoint_pa)),
                                   valve_time_s=repr(float(seconds)))

    def _publish_trial_status(self, level, message, program_id, **values):
        """Publish one ``valve/trial_status`` (key ``program_id``, then ``values``)."""
        if self.context.ok():
            self._trial_status_pub.publish(DiagnosticStatus(
                level=level, name='%s: valve loop' % self.get_name(), message=message,
                hardware_id=self._hardware_id,
                values=[KeyValue(key='program_id', value=str(program_id))]
                + [KeyValue(key=k, value=v) for k, v in values.items()]))

    def _worker_send(self, message):
        """Send a frame of the worker; a failure is counted as any send's (never raises)."""
        core = self.core
        if core is not None and self.supervisor is not None:
            if self._send(message.arbitration_id, message.data, core.cmd_rejected):
                core.tx_frames.inc('VALVE_LOOP')

    def _on_trial_log(self, log):
        """Publish a trial's log (worker thread)."""
        if self.context.ok():
            self._log_pub.publish(_messages.pack_log(log))

    def _on_trial_event(self, level, program_id, text, cause=None):
        """Publish and log a refusal or failure of valve-loop mode (worker thread)."""
        if not self.context.ok():
            return
        self._publish_trial_status(
            {'error': DiagnosticStatus.ERROR, 'warn': DiagnosticStatus.WARN}.get(
                level, DiagnosticStatus.OK), text, program_id,
            **({} if cause is None else {'cause': cause.name}))
        self._log(level, text)

    def diagnostics_callback(self):
        """Publish the counters, E2E states, latency, bus and valve state."""
        if self.core is None:
            return
        sections = self.core.diagnostics(time.monotonic())
        supervisor = self.supervisor
        bus = {'state': supervisor.state, 'reconnects': supervisor.reconnects,
               'open failures': supervisor.open_failures,
               'bus failures': supervisor.bus_failures,
               'backoff_s': supervisor.backoff, 'last error': supervisor.last_error}
        bus['lifecycle'] = self._state_machine.current_state[1]
        bus_level = {'active': DiagnosticStatus.OK, 'warning': DiagnosticStatus.WARN,
                     'passive': DiagnosticStatus.WARN}.get(self.core.bus_state.state,
                                                           DiagnosticStatus.ERROR)
        valve = sections['valve']
        if self.worker is not None:
            valve['valve loop'] = 'engaged' if self.worker.engaged else 'not engaged'
            valve['valve loop counts'] = dict(sorted(self.worker.counts.items()))
            valve['valve loop host'] = dict(sorted(
                (k, v) for k, v in self.worker.host.stats.items() if k != 'tx_frames'))
        valve_level = {'alive': DiagnosticStatus.OK, 'unknown': DiagnosticStatus.WARN}.get(
            valve['liveness'], DiagnosticStatus.ERROR)
        if valve.get('fault') or valve.get('firmware state') == 'FAULT':
            valve_level = DiagnosticStatus.ERROR
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [
            _status('%s: CAN bus' % self.get_name(), bus_level,
                    'bus %s' % self.core.bus_state.state, self._hardware_id,
                    dict(bus=bus, **{k: sections[k] for k in (
                        'bus state', 'frames', 'rejected', 'commands', 'bus errors', 'e2e',
                        'latency', 'tick gaps')})),
            _status('%s: valve' % self.get_name(), valve_level, 'valve %s' % valve['liveness'],
                    self._hardware_id, {'valve': valve, 'regulator': sections['regulator']}),
        ]
        self._diag_pub.publish(array)

    def destroy_node(self):
        """Stop the reader thread and close the bus, then destroy the node (now, wholly)."""
        self._active = False
        self._teardown()
        result = super().destroy_node()
        release_lifecycle(self)
        return result


def _stamp(msg, stamp_ns):
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)


def _status(name, level, message, hardware_id, sections):
    values = [KeyValue(key='%s/%s' % (section, key), value=str(value))
              for section, items in sections.items() for key, value in items.items()]
    return DiagnosticStatus(level=level, name=name, message=message, hardware_id=hardware_id,
                            values=values)


def main(args=None):
    """Run the node until SIGINT or shutdown (Jazzy demo skeleton); ``--help``: usage."""
    return run_node(CanBridge, args, USAGE, 'can_bridge')


if __name__ == '__main__':
    sys.exit(main())
