"""
``controller``: PID + interpolated lookup-table feedforward over ROS (issue 5).

Answers every ``valve/state`` sample with one ``valve/current_command`` whose stamp is the
sample's, computed by :class:`~poppet_valve_ros.controllers.control_loop.ControlLoop`
(hold, trial, settle) with the newest ``valve/upstream_pressure``. Topics, services and
parameters are tabled in the README section "Nodes"; the trial message layout is in
:mod:`poppet_valve_ros.nodes._messages`. A new table, gains, current limit or dither take
effect between trials, never inside one.
"""

import math
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
from poppet_valve_ros.controllers.control_loop import ControlLoop
from poppet_valve_ros.controllers.control_loop import Phase
from poppet_valve_ros.controllers.dither import Dither
from poppet_valve_ros.controllers.lookup_table import PAPER_PRESSURES_PA
from poppet_valve_ros.controllers.pid import PidController
from poppet_valve_ros.controllers.pid import PidGains
from poppet_valve_ros.controllers.table_file import table_from_parameters
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.nodes import _messages
from poppet_valve_ros.nodes._logging import Throttle
from poppet_valve_ros.nodes._runner import build_or_destroy
from poppet_valve_ros.nodes._runner import run_node
from poppet_valve_ros.references import from_spec
from poppet_valve_ros.references import PAPER_REFERENCE
from rclpy.exceptions import ParameterUninitializedException
from rclpy.lifecycle import LifecycleNode
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy
from rclpy.qos import QoSProfile
from rclpy.qos import ReliabilityPolicy
from rcl_interfaces.msg import SetParametersResult
from sensor_msgs.msg import FluidPressure
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from std_msgs.msg import Float64MultiArray
from std_msgs.msg import String
from std_srvs.srv import SetBool
from std_srvs.srv import Trigger

_INF = 1.0e12
#: name -> (default or Parameter.Type, description, (low, high) or None, runtime changeable).
PARAMETERS = {
    'kp': (442.0, 'proportional gain [A/m] (eq. 8)', (0.0, _INF), True),
    'ki': (1.0e4, 'integral gain [A/(m s)]', (0.0, _INF), True),
    'kd': (0.819, 'derivative gain [A s/m]', (0.0, _INF), True),
    'td': (6.6e-4, 'derivative filter time constant [s]', (0.0, 1.0), True),
    'current_limit': (2.0, 'symmetric coil current limit [A]', (1.0e-3, 100.0), True),
    'dither_amplitude': (0.04, 'dither amplitude [A]; 0 disables', (0.0, 10.0), True),
    'dither_frequency_hz': (400.0, 'dither frequency [Hz]', (0.0, 1.0e5), True),
    'reference.type': ('paper', "trial reference: 'paper' (start..duration ignored), "
                       "'step' (minimum jerk) or 'ramp' (rise_time = ramp time)", None, False),
    'reference.start': (PAPER_REFERENCE['start'], 'start (hold) position [m]',
                        (0.0, 0.01), False),
    'reference.end': (PAPER_REFERENCE['end'], 'end position [m]', (0.0, 0.01), False),
    'reference.rise_time': (PAPER_REFERENCE['rise_time'], 'rise (or ramp) time [s]',
                            (1.0e-5, 10.0), False),
    'reference.delay': (PAPER_REFERENCE['delay'], 'step start within the trial [s]',
                        (0.0, 10.0), False),
    'reference.duration': (PAPER_REFERENCE['duration'], 'trial length [s]', (1.0e-3, 60.0),
                           False),
    'sample_rate_hz': (16_000.0, 'rate of the valve/state stream [Hz] (16000 in lockstep)',
                       (1.0, 1.0e6), False),
    'hold_time': (0.1, 'minimum hold before a trial [s]', (1.0e-4, 60.0), False),
    'pressure_window': (0.05, 'averaging window of the upstream pressure for dP_init [s] '
                        '(<= hold_time)', (1.0e-4, 60.0), False),
    'settle_time': (0.05, 'return time after a trial [s]', (1.0e-4, 60.0), False),
    'hold_tolerance': (1.2e-5, 'a trial starts once |y_ref - y| stayed below this over the '
                       'pressure window [m]', (1.0e-9, 0.01), False),
    'ambient_pressure_pa': (101_325.0, 'downstream (atmospheric) absolute pressure [Pa]',
                            (0.0, 1.0e7), False),
    'auto_repeat': (False, 'start the next trial as soon as the hold settles', None, True),
    'start_enabled': (False, 'enable the loop at activation (else call controller/enable)',
                      None, False),
    'autostart': (True, 'configure and activate at start (false: wait for lifecycle '
                  'transitions)', None, False),
    'status_timeout': (0.5, 'longest wait for a valve/status newer than a finished trial '
                       'before its record is published as invalid [s] (no wait if no '
                       'valve/status was ever received)', (0.0, 60.0), True),
    'max_sample_gap': (0.0, 'largest stamp gap between state samples in a trial [s] before '
                       'the trial is marked faulty; 0 disables (lockstep: stamps are wall '
                       'clock)', (0.0, 10.0), True),
    'command_deadline': (0.0, 'largest age of the answered sample when the command is '
                         'published [s] before the trial is marked faulty; 0 disables',
                         (0.0, 10.0), True),
    'table.pressures_pa': (list(PAPER_PRESSURES_PA), 'row pressures dP_init [Pa], strictly '
                           'increasing; [] would be no table', None, True),
    'table.rows': (Parameter.Type.DOUBLE_ARRAY, 'feedforward rows [A], row-major '
                   '(n_pressures x n_samples); unset: all zero', None, True),
    'table.sample_rate_hz': (16_000.0, 'rate of the rows [Hz]; resampled to sample_rate_hz '
                             'if different', (1.0, 1.0e6), True),
    'monitor_decimation': (1, 'publish controller/reference and controller/tracking_error '
                           'every N-th sample, and only while they have a subscriber (0: '
                           'never); the trial record on controller/trial has every sample',
                           (0, 1_000_000), True),
}
#: Period of the check whether the monitor topics have subscribers [s] (a subscriber that
#: comes is served within this).
MONITOR_CHECK_PERIOD = 0.2
_GAINS = ('kp', 'ki', 'kd', 'td')
_LOOP_LIVE = _GAINS + ('current_limit', 'dither_amplitude', 'dither_frequency_hz')


class Controller(LifecycleNode):
    """
    The controller node.

    A lifecycle node: ``configure`` builds the loop from the parameters, ``activate`` starts
    answering ``valve/state`` (nothing is commanded while inactive), ``deactivate`` aborts a
    running trial (published as invalid) and stops answering, ``cleanup`` drops the loop.
    With ``autostart`` (default) it configures and activates itself at construction.

    Safe state. While the loop is enabled, the valve leaving ACTIVE for SAFE or FAULT, the
    valve declared lost (no heartbeat), or a valve reboot (all seen on ``valve/status``)
    latch the safe state: the loop is disabled (a running trial is invalid), every sample
    is answered with 0 A, the bridge is asked to disable the valve, and ``controller/enable``
    is refused until ``controller/reset_fault`` clears the latch.

    ``qos_depth`` is the history depth of every topic; further keyword arguments go to
    :class:`rclpy.lifecycle.LifecycleNode` (e.g. ``parameter_overrides``, ``namespace``).
    """

    def __init__(self, qos_depth=10, **node_kwargs):
        super().__init__('controller', **node_kwargs)
        build_or_destroy(self, LifecycleNode, self._build, qos_depth)

    def _build(self, qos_depth):
        for name, (default, text, bounds, live) in PARAMETERS.items():
            integer = type(default) is int
            self.declare_parameter(
                name, default, _messages.parameter_descriptor(text, bounds, not live, integer))
        values = {name: self._value(name) for name in PARAMETERS}
        self.reference = from_spec(self._reference_spec(values), values['sample_rate_hz'])
        self._values = values
        self._build_loop()          # inconsistent parameters are an error at start
        self.loop = None
        self._active = False
        self._pending_live = None
        #: Tables accepted since start (tests and the ilc node wait on it).
        self.table_updates = 0
        #: Samples not answered because the node was not active.
        self.dropped_inactive = 0
        #: Why the safe state is latched, or None.
        self.safe_reason = None
        #: Times the safe state was latched.
        self.safe_latches = 0
        #: valve/status messages that could not be read.
        self.bad_status = 0
        #: Upstream pressures refused (non-finite or negative).
        self.bad_pressure = 0
        self._pressure_fault = None
        self._good_pressures = 0
        self._status = None             # (stamp_ns, level, message, fields) of the last
        self._held = []                 # [record, end stamp [ns], wall deadline [s]]
        self._futures = set()           # service calls in flight
        self._mode_sent = None
        self._pressure = values['ambient_pressure_pa']
        self._last_stamp = None
        self._last_command = 0.0
        # Messages of the hot path, built once and filled per sample (publish serializes
        # them at once, so refilling the same object is safe).
        self._command_msg = _messages.joint_state(None, 0.0, 0.0)
        self._reference_msg = _messages.joint_state(None, 0.0)
        self._error_msg = _messages.joint_state(None, 0.0)
        self._monitor_count = 0
        self._monitor_check = 0.0
        self._monitor_subscribed = False
        self._pressure_throttle, self._status_throttle = Throttle(1.0), Throttle(1.0)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.create_subscription(FluidPressure, 'valve/upstream_pressure',
                                 self.pressure_callback, qos_depth)
        self.create_subscription(JointState, 'valve/state', self.state_callback, qos_depth)
        self.create_subscription(DiagnosticArray, 'valve/status', self.status_callback,
                                 QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE,
                                            durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self._command_pub = self.create_lifecycle_publisher(JointState, 'valve/current_command',
                                                            qos_depth)
        self._reference_pub = self.create_publisher(JointState, 'controller/reference',
                                                    qos_depth)
        self._error_pub = self.create_publisher(JointState, 'controller/tracking_error',
                                                qos_depth)
        self._trial_pub = self.create_publisher(Float64MultiArray, 'controller/trial', qos_depth)
        self._rmse_pub = self.create_publisher(Float64, 'controller/trial_rmse', qos_depth)
        self._mode_pub = self.create_publisher(String, 'controller/mode', latched)
        self.create_service(Trigger, 'controller/start_trial', self.start_trial_callback)
        self.create_service(SetBool, 'controller/enable', self.enable_callback)
        self.create_service(Trigger, 'controller/reset_fault', self.reset_fault_callback)
        self._valve_enable = self.create_client(SetBool, 'valve/enable')
        self._valve_reset = self.create_client(Trigger, 'valve/reset_fault')
        self.create_timer(0.05, self._release_held)
        self.add_on_set_parameters_callback(self.parameters_callback)
        self._publish_mode()
        # The first log call of a process costs ~100 ms (_logging): paid here, not in the loop.
        self.get_logger().info(f'{values["sample_rate_hz"]:g} Hz, reference '
                               f'{self.reference.name}, {len(self.reference)} samples')
        if values['autostart']:
            self.trigger_configure()
            if self.loop is not None:
                self.trigger_activate()

    @property
    def is_active(self):
        """Tell whether the node is in the lifecycle state ``active`` (bool)."""
        return self._active

    # -- lifecycle -----------------------------------------------------------------------

    def on_configure(self, state):
        """Build the loop from the parameters; FAILURE with the reason if they are bad."""
        values = self._values
        try:
            loop = self._build_loop()
        except (ValveConfigError, ValueError) as exc:
            self.get_logger().error(f'configure failed: {exc}')
            return TransitionCallbackReturn.FAILURE
        loop.auto_repeat = values['auto_repeat']
        self.loop = loop
        self._pending_live = None
        self._last_stamp, self._last_command = None, 0.0
        self._publish_mode()
        return TransitionCallbackReturn.SUCCESS

    def _build_loop(self):
        """Return a ControlLoop of the parameter values (raises ValveConfigError)."""
        values = self._values
        return ControlLoop(
            self.reference, table=self._table(values), gains=self._gains(values),
            current_limit=values['current_limit'],
            dither_amplitude=values['dither_amplitude'],
            dither_frequency_hz=values['dither_frequency_hz'],
            hold_time=values['hold_time'], pressure_window=values['pressure_window'],
            settle_time=values['settle_time'], ambient_pressure_pa=values['ambient_pressure_pa'],
            hold_tolerance=values['hold_tolerance'])

    def on_activate(self, state):
        """Start answering samples; enable the loop if ``start_enabled``."""
        result = super().on_activate(state)
        self._active = True
        if self._values['start_enabled'] and self.safe_reason is None:
            self.loop.enable(True)
        self._publish_mode()
        return result

    def on_deactivate(self, state):
        """Abort a running trial (published invalid) and stop answering samples."""
        self._stop_loop('controller deactivated')
        self._active = False
        self._publish_mode()
        return super().on_deactivate(state)

    def on_cleanup(self, state):
        """Drop the loop (parameters stay)."""
        self.loop = None
        self._held.clear()
        self._publish_mode()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state):
        """Stop whatever the state."""
        if self.loop is not None:
            self._stop_loop('controller shut down')
        self._active = False
        return TransitionCallbackReturn.SUCCESS

    def _stop_loop(self, reason):
        loop = self.loop
        if loop is None:
            return
        loop.mark_fault(reason)
        loop.enable(False)
        for record in loop.pop_completed():
            self._publish_trial(record)
        for held in self._held:
            self._publish_trial(held[0])
        self._held.clear()

    def _mode_name(self):
        if self.loop is None:
            return 'unconfigured'
        if not self._active:
            return 'inactive'
        if self.safe_reason is not None:
            return 'safe'
        return self.loop.phase.name.lower()

    def _publish_mode(self):
        mode = self._mode_name()
        if mode != self._mode_sent:
            self._mode_sent = mode
            self._mode_pub.publish(String(data=mode))

    # -- parameters ---------------------------------------------------------------------

    def _value(self, name):
        try:
            return self.get_parameter(name).value
        except ParameterUninitializedException:
            return []

    @staticmethod
    def _reference_spec(v):
        if v['reference.type'] == 'paper':
            return {'type': 'paper'}
        spec = {'type': v['reference.type'], 'start': v['reference.start'],
                'end': v['reference.end'], 'delay': v['reference.delay'],
                'duration': v['reference.duration']}
        spec['ramp_time' if v['reference.type'] == 'ramp' else 'rise_time'] = \
            v['reference.rise_time']
        return spec

    @staticmethod
    def _gains(v):
        return PidGains(*(float(v[name]) for name in _GAINS))

    def _table(self, v):
        """Build the table of the values at the loop rate (raises ValveConfigError)."""
        rate, n = v['sample_rate_hz'], len(self.reference)
        table_rate = v['table.sample_rate_hz'] if v['table.rows'] else rate
        table = table_from_parameters(
            v['table.pressures_pa'], v['table.rows'], table_rate,
            n_samples=round(n * table_rate / rate), current_limit=v['current_limit'])
        if table is not None and abs(table.sample_rate_hz - rate) > 1e-9 * rate:
            table = table.resampled(rate)
        if table is not None:
            table.check_compatible(n, rate)
        return table

    def parameters_callback(self, parameters):
        """Validate a change; queue a good table or loop settings for the next trial."""
        values = dict(self._values)
        values.update({p.name: p.value for p in parameters})
        names = {p.name for p in parameters}
        loop = self.loop
        try:
            gains = self._gains(values)
            table_names = {'table.pressures_pa', 'table.rows', 'table.sample_rate_hz',
                           'current_limit'}
            if loop is None:            # unconfigured: validate; configure builds the loop
                if names & table_names:
                    self._table(values)
                table = None
            else:
                table = self._table(values) if names & table_names else loop.table
            if names & set(_LOOP_LIVE):
                Dither(values['dither_amplitude'], values['dither_frequency_hz'],
                       values['sample_rate_hz'])
        except (ValveConfigError, ValueError) as exc:
            self.get_logger().warn(f'parameters rejected: {exc}')
            return SetParametersResult(successful=False, reason=str(exc))
        self._values = values
        if loop is None:
            if names & table_names:
                self.table_updates += 1
            return SetParametersResult(successful=True)
        if table is not loop.table:
            loop.set_table(table)
            self.table_updates += 1
            self.get_logger().info('new table queued: takes effect at the next trial')
        if names & set(_LOOP_LIVE):
            self._pending_live = (gains, values)
        loop.auto_repeat = values['auto_repeat']
        return SetParametersResult(successful=True)

    def _apply_live(self):
        gains, v = self._pending_live
        self._pending_live = None
        integral = self.loop.pid.integral
        self.loop.pid = PidController(gains, self.loop.sample_rate_hz, v['current_limit'])
        self.loop.pid.reset(integral)
        self.loop.dither = Dither(v['dither_amplitude'], v['dither_frequency_hz'],
                                  self.loop.sample_rate_hz)

    # -- the sample ---------------------------------------------------------------------

    def pressure_callback(self, msg):
        """Keep the newest upstream absolute pressure [Pa]; refuse non-finite or negative."""
        value = msg.fluid_pressure
        if not (math.isfinite(value) and value >= 0.0):
            # Refused; the trial now running, or the next one (whose dP_init averages this
            # window), is invalid until a pressure window of good values has arrived.
            self.bad_pressure += 1
            self._pressure_fault = f'upstream pressure {value!r} Pa refused'
            self._good_pressures = 0
            if self._pressure_throttle.due():   # throttled here: see _logging
                self.get_logger().warn(f'upstream pressure {value!r} Pa refused (not finite '
                                       f'or negative); keeping {self._pressure} Pa'
                                       + self._pressure_throttle.note())
            return
        self._pressure = value
        if self._pressure_fault is not None:
            self._good_pressures += 1

    def state_callback(self, msg):
        """Answer one state sample with one command stamped like it (only while active)."""
        if not self._active:
            self.dropped_inactive += 1
            return
        stamp = msg.header.stamp
        stamp_ns = stamp.sec * 1_000_000_000 + stamp.nanosec
        position = msg.position
        y = position[0] if len(position) else math.nan
        command = self._command_msg
        command.header.stamp = stamp
        if stamp_ns == self._last_stamp:        # a repeated sample: answer it again
            command.effort[0] = self._last_command
            self._command_pub.publish(command)
            return
        loop = self.loop
        if self._pressure_fault is not None:
            if loop.phase is Phase.TRIAL:
                loop.mark_fault(self._pressure_fault)
            elif self._good_pressures >= self._values['pressure_window'] * \
                    self._values['sample_rate_hz']:
                self._pressure_fault = None
        if not math.isfinite(y):
            loop.mark_fault('non-finite position sample')
            u = 0.0 if loop.phase is Phase.DISABLED else self._last_command
        else:
            gap = self._values['max_sample_gap']
            if gap > 0.0 and self._last_stamp is not None and \
                    stamp_ns - self._last_stamp > gap * 1e9:
                loop.mark_fault(f'state sample gap of {(stamp_ns - self._last_stamp) * 1e-9:.6f}'
                                f' s (> {gap} s)')
            u = loop.step(y, self._pressure)
        self._last_stamp, self._last_command = stamp_ns, u
        command.effort[0] = u
        self._command_pub.publish(command)
        deadline = self._values['command_deadline']
        if deadline > 0.0 and time.time_ns() - stamp_ns > deadline * 1e9:
            loop.mark_fault(f'late command (> {deadline} s after its sample)')
        if self._monitor_due():
            y_ref = loop.last_reference_m
            reference, error = self._reference_msg, self._error_msg
            reference.header.stamp = error.header.stamp = stamp
            reference.position[0] = y_ref
            error.position[0] = y_ref - y
            self._reference_pub.publish(reference)
            self._error_pub.publish(error)
        if loop.completed:
            for record in loop.pop_completed():
                self._finish(record, stamp_ns)
        if self._held:
            self._release_held()
        self._publish_mode()
        if self._pending_live is not None and loop.phase is not Phase.TRIAL:
            self._apply_live()

    def _monitor_due(self):
        """Tell whether this sample goes to the monitor topics (decimation, subscribers)."""
        every = self._values['monitor_decimation']
        if every <= 0:
            return False
        count = self._monitor_count + 1
        if count < every:
            self._monitor_count = count
            return False
        self._monitor_count = 0
        now = time.monotonic()
        if now >= self._monitor_check:
            self._monitor_check = now + MONITOR_CHECK_PERIOD
            self._monitor_subscribed = (self._reference_pub.get_subscription_count()
                                        + self._error_pub.get_subscription_count()) > 0
        return self._monitor_subscribed

    # -- valve status: safe state and trial faults ------------------------------------

    def status_callback(self, msg):
        """Latch the safe state on a valve fault, loss or reboot; mark trial faults."""
        try:
            status = _messages.unpack_valve_status(msg)
        except ValueError as exc:
            self.bad_status += 1
            if self._status_throttle.due():
                self.get_logger().warn(f'valve/status ignored: {exc}'
                                       + self._status_throttle.note())
            return
        stamp, level, message, fields = status
        previous, self._status = self._status, status
        if previous is None or self.loop is None:
            return
        p_stamp, _, _, before = previous
        faults = []
        # The bridge's own counts, exact and at once. The firmware's (stale commands,
        # watchdog trips) come through the multiplexed heartbeat about a second late, so
        # they would judge the wrong trial; a trip shows at once as the SAFE state anyway.
        for name, text in (('lost_samples', 'state samples lost on the bus'),
                           ('late_commands', 'commands too late to send')):
            grew = fields[name] - before[name]
            if grew > 0 and fields['boot_id'] == before['boot_id']:
                faults.append(f'{grew} {text}')
        if fields['bus_state'] in ('bus_off', 'gone') and before['bus_state'] != \
                fields['bus_state']:
            faults.append(f'CAN bus {fields["bus_state"]}')
        if fields['boot_id'] != before['boot_id']:     # -1: a bridge that has not heard it
            faults.append(f'valve status restarted (boot_id {before["boot_id"]} -> '
                          f'{fields["boot_id"]}: valve or bridge restarted)')
        for fault in faults:
            self.loop.mark_fault(fault)
            for held in self._held:
                if p_stamp <= held[1] and fault not in held[0].faults:
                    held[0].faults.append(fault)
        enabled = self.loop.phase is not Phase.DISABLED
        reason = None
        if fields['liveness'] == 'lost' and before['liveness'] != 'lost':
            reason = message
        elif fields['firmware_state'] in ('SAFE', 'FAULT') and \
                before['firmware_state'] not in ('SAFE', 'FAULT'):
            # From ACTIVE, or from UNKNOWN (a restarted bridge's first heartbeat); enabling
            # a valve already in SAFE is the bridge's re-arm, no transition here.
            reason = f'valve in {fields["firmware_state"]} (fault {fields["fault_code"]}, ' \
                     f'was {before["firmware_state"]})'
        elif fields['reboots'] > before['reboots']:
            reason = f'valve rebooted (boot_id {fields["boot_id"]})'
        if reason is not None and enabled and self.safe_reason is None:
            self._enter_safe(reason)
        self._release_held(stamp)

    def _enter_safe(self, reason):
        self.safe_reason = reason
        self.safe_latches += 1
        self.get_logger().error(f'safe state latched: {reason}; commanding 0 A until '
                                f'controller/reset_fault')
        self._stop_loop(f'safe state: {reason}')
        if self._valve_enable.service_is_ready():
            self._keep(self._valve_enable.call_async(SetBool.Request(data=False)))
        self._publish_mode()

    def _keep(self, future):
        """Hold a service future until it is done (its response must find it alive)."""
        self._futures.add(future)
        future.add_done_callback(self._futures.discard)

    def _finish(self, record, end_stamp_ns):
        """Publish a finished trial, or hold it until the valve status covers its end."""
        if self._status is None:
            self._publish_trial(record)
        else:
            self._held.append([record, end_stamp_ns,
                               time.monotonic() + self._values['status_timeout']])

    def _release_held(self, status_stamp_ns=None):
        """Publish held trials that a valve/status now covers, or that waited too long."""
        if not self._held:
            return
        now, keep = time.monotonic(), []
        for held in self._held:
            record, end, deadline = held
            if status_stamp_ns is not None and status_stamp_ns >= end:
                self._publish_trial(record)
            elif now >= deadline:
                record.faults.append(f'no valve/status newer than the trial within '
                                     f'{self._values["status_timeout"]} s')
                self._publish_trial(record)
            else:
                keep.append(held)
        self._held = keep

    def reset_fault_callback(self, request, response):
        """Clear the safe state (refused while the valve is lost); ask the bridge to reset."""
        status = self._status
        if status is not None and status[3]['liveness'] == 'lost':
            response.success = False
            response.message = f'valve still lost ({status[2]}): safe state kept'
            return response
        was = self.safe_reason
        self.safe_reason = None
        note = ''
        if self._valve_reset.service_is_ready():
            self._keep(self._valve_reset.call_async(Trigger.Request()))
            note = '; valve/reset_fault requested'
        response.success = True
        response.message = (f'safe state cleared (was: {was})' if was else 'no safe state') \
            + note + '; enable to resume'
        self._publish_mode()
        return response

    def _publish_trial(self, record):
        self._trial_pub.publish(_messages.pack_trial(record))
        self._rmse_pub.publish(Float64(data=record.rmse_mm * 1e-3))
        note = 'valid' if record.is_valid else 'INVALID: ' + '; '.join(record.faults)
        self.get_logger().info(f'trial {record.trial_id} ({record.reference_name}): dP_init '
                               f'{record.dp_init_pa * 1e-6:.4f} MPa, RMSE '
                               f'{record.rmse_mm:.4f} mm, {note}')

    # -- services -----------------------------------------------------------------------

    def start_trial_callback(self, request, response):
        """Request a trial; it starts once the hold has settled."""
        if not self._active:
            response.success, response.message = False, 'controller not active (lifecycle)'
        elif self.loop.phase is Phase.DISABLED:
            response.success, response.message = False, 'controller disabled: enable it first'
        else:
            self.loop.request_trial()
            response.success = True
            response.message = f'trial {self.loop.trial_id + 1} requested'
        return response

    def enable_callback(self, request, response):
        """Enable or disable the loop, and ask the bridge (``valve/enable``) to follow."""
        if request.data and not self._active:
            response.success, response.message = False, 'controller not active (lifecycle)'
            return response
        if request.data and self.safe_reason is not None:
            response.success = False
            response.message = (f'safe state latched ({self.safe_reason}): call '
                                f'controller/reset_fault first')
            return response
        if self.loop is not None:
            if request.data:
                self.loop.enable(True)
            else:
                self._stop_loop('disabled during the trial')
            self._publish_mode()
        if self._valve_enable.service_is_ready():
            future = self._valve_enable.call_async(SetBool.Request(data=request.data))
            future.add_done_callback(self._valve_enable_done)
            self._keep(future)
            note = '; valve/enable requested'
        else:
            note = '; no valve/enable service'
        response.success = True
        response.message = ('enabled' if request.data else 'disabled') + note
        return response

    def _valve_enable_done(self, future):
        result = future.result()
        if result is not None and not result.success:
            self.get_logger().warn(f'valve/enable refused: {result.message}')


USAGE = ('usage: controller [--ros-args --params-file config/controller.yaml -p name:=value ...]')


def main(args=None):
    """Run the controller node (``--ros-args --params-file config/controller.yaml``)."""
    return run_node(Controller, args, USAGE, 'controller')


if __name__ == '__main__':
    sys.exit(main())
