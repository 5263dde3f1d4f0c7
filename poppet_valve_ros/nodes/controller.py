"""
``controller``: PID + interpolated lookup-table feedforward over ROS.

Answers every ``valve/state`` sample with one ``valve/current_command`` whose stamp is the
sample's, computed by :class:`~poppet_valve_ros.controllers.control_loop.ControlLoop`
(hold, trial, settle) with the newest ``valve/upstream_pressure``. Topics, services and
parameters are tabled in ``doc/nodes.md``; the trial message layout is in
:mod:`poppet_valve_ros.nodes._messages`. A new table, gains, current limit or dither take
effect between trials, never inside one.
"""

import inspect
import math
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import Vector3Stamped
import numpy as np
from poppet_valve_ros.controllers.air_force import AirForce
from poppet_valve_ros.controllers.air_force import check_fade
from poppet_valve_ros.controllers.basis_feedforward import BasisFeedforward
from poppet_valve_ros.controllers.basis_feedforward import ReferenceBasis
from poppet_valve_ros.controllers.control_loop import ControlLoop
from poppet_valve_ros.controllers.control_loop import Phase
from poppet_valve_ros.controllers.dither import Dither
from poppet_valve_ros.controllers.flow_characteristic import FlowCharacteristic
from poppet_valve_ros.controllers.flow_characteristic import SensedEstimate
from poppet_valve_ros.controllers.flow_reference import FLOW_TYPES
from poppet_valve_ros.controllers.flow_reference import FlowReference
from poppet_valve_ros.controllers.flow_reference import KeptFlowReferences
from poppet_valve_ros.controllers.flow_reference import MAX_FLOW_KG_S
from poppet_valve_ros.controllers.friction_tracking import adds_change
from poppet_valve_ros.controllers.friction_tracking import FrictionTracker
from poppet_valve_ros.controllers.lookup_table import PAPER_PRESSURES_PA
from poppet_valve_ros.controllers.pid import PidController
from poppet_valve_ros.controllers.pid import PidGains
from poppet_valve_ros.controllers.supervision import StatusSnapshot
from poppet_valve_ros.controllers.supervision import Supervisor
from poppet_valve_ros.controllers.table_file import profile_rows_from_parameters
from poppet_valve_ros.controllers.table_file import table_from_parameters
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.nodes import _messages
from poppet_valve_ros.nodes._logging import Throttle
from poppet_valve_ros.nodes._runner import build_or_destroy
from poppet_valve_ros.nodes._runner import release_lifecycle
from poppet_valve_ros.nodes._runner import run_node
from poppet_valve_ros.nodes.parameters import Param
from poppet_valve_ros.nodes.parameters import ParameterSpec
from poppet_valve_ros.nodes.parameters import UNBOUNDED
from poppet_valve_ros.references import from_spec
from poppet_valve_ros.references import multi_step
from poppet_valve_ros.references import PAPER_REFERENCE
from poppet_valve_ros.references import ramp
from poppet_valve_ros.references import Reference
from poppet_valve_ros.references import smooth_step
from poppet_valve_ros.references import spec_name
from poppet_valve_ros.valve_loop.records import beyond_limit
from poppet_valve_ros.valve_loop.records import program_for
from poppet_valve_ros.valve_loop.records import record_of
from rclpy.lifecycle import LifecycleNode
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.qos import DurabilityPolicy
from rclpy.qos import QoSProfile
from rclpy.qos import ReliabilityPolicy
from sensor_msgs.msg import FluidPressure
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from std_msgs.msg import Float64MultiArray
from std_msgs.msg import String
from std_msgs.msg import UInt32
from std_srvs.srv import SetBool
from std_srvs.srv import Trigger

_PID = PidGains()
# The loop's defaults are the core's (ControlLoop), so the node runs as the offline bench.
_LOOP = {k: p.default for k, p in inspect.signature(ControlLoop).parameters.items()}
#: The parameters (doc/nodes.md; ``PARAMETERS.markdown_table()``).
PARAMETERS = ParameterSpec([
    Param('kp', 'double', _PID.kp, 'proportional gain of eq. (8)', 'A/m', (0.0, UNBOUNDED),
          runtime=True),
    Param('ki', 'double', _PID.ki, 'integral gain', 'A/(m s)', (0.0, UNBOUNDED), runtime=True),
    Param('kd', 'double', _PID.kd, 'derivative gain', 'A s/m', (0.0, UNBOUNDED), runtime=True),
    Param('td', 'double', _PID.td, 'derivative filter time constant', 's', (0.0, 1.0),
          runtime=True),
    Param('current_limit', 'double', float(_LOOP['current_limit']), 'symmetric coil current '
          'limit', 'A', (1.0e-3, 100.0), runtime=True),
    Param('dither_amplitude', 'double', float(_LOOP['dither_amplitude']), 'dither amplitude; '
          '0 disables', 'A', (0.0, 10.0), runtime=True),
    Param('dither_frequency_hz', 'double', float(_LOOP['dither_frequency_hz']),
          'dither frequency (below half of sample_rate_hz)', 'Hz', (0.0, 1.0e5), runtime=True),
    Param('reference.type', 'string', 'paper', "trial reference: 'paper' (start..duration "
          "ignored), 'step' (minimum jerk), 'ramp' (rise_time = ramp time), 'multi' "
          '(minimum-jerk steps between reference.levels at reference.times), or a mass-flow '
          "profile 'flow_step' or 'flow_ramp' from reference.flow_start to reference.flow_end "
          '(followed through the inverse of the flow characteristic flow.*, the upstream '
          'pressure predicted from the last valid trial of the same feedforward mode); '
          'changed between trials',
          choices=('paper', 'step', 'ramp', 'multi', 'flow_step', 'flow_ramp'), runtime=True),
    Param('reference.start', 'double', PAPER_REFERENCE['start'], 'start (hold) position', 'm',
          (0.0, 0.01), runtime=True),
    Param('reference.end', 'double', PAPER_REFERENCE['end'], 'end position', 'm', (0.0, 0.01),
          runtime=True),
    Param('reference.rise_time', 'double', PAPER_REFERENCE['rise_time'], 'rise (or ramp) '
          'time', 's', (1.0e-5, 10.0), runtime=True),
    Param('reference.delay', 'double', PAPER_REFERENCE['delay'], 'step start within the '
          'trial', 's', (0.0, 10.0), runtime=True),
    Param('reference.duration', 'double', PAPER_REFERENCE['duration'], 'trial length', 's',
          (1.0e-3, 60.0), runtime=True),
    Param('reference.levels', 'double_array', [], "'multi': the positions, the first the "
          'start', 'm', runtime=True),
    Param('reference.times', 'double_array', [], "'multi': the start of each step within the "
          'trial, one fewer than the levels', 's', runtime=True),
    Param('reference.flow_start', 'double', 1.0e-4, "'flow_step', 'flow_ramp': start (hold) "
          'mass flow', 'kg/s', (0.0, MAX_FLOW_KG_S), runtime=True),
    Param('reference.flow_end', 'double', 8.0e-4, "'flow_step', 'flow_ramp': end mass flow",
          'kg/s', (0.0, MAX_FLOW_KG_S), runtime=True),
    Param('feedforward', 'string', 'table', "'table': the row of eq. (6) for the trial's "
          "dP_init; 'general': the generalising feedforward of any reference (general.*); "
          "'none': feedback only", choices=('table', 'general', 'none'), runtime=True),
    Param('general.pressures_pa', 'double_array', [], 'pressures of the generalising '
          "feedforward's weight rows ([]: none yet; the ilc node fits them)", 'Pa',
          runtime=True),
    Param('general.weights', 'double_array', [], 'its weights, row-major (one row of '
          'ReferenceBasis.size per pressure)', runtime=True),
    Param('profile_rows.references', 'string_array', [], "names of references (as in their "
          "trial records) with rows of their own, added to feedforward 'general' in their "
          'trials ([]: none; the ilc node learns them with its profile_rows)', runtime=True),
    Param('profile_rows.pressures_pa', 'double_array', [], 'pressures of those rows, shared '
          'by every reference', 'Pa', runtime=True),
    Param('profile_rows.samples', 'int_array', [], 'samples per row of each reference (its '
          'length at sample_rate_hz)', runtime=True),
    Param('profile_rows.rows', 'double_array', [], 'the rows: for each reference in turn, '
          'n_pressures x samples row-major', 'A', runtime=True),
    Param('flow.knots_m', 'double_array', [], "openings of the valve's identified flow "
          "characteristic (ISO 6358 form; []: no flow estimate)", 'm', runtime=True),
    Param('flow.conductances', 'double_array', [], 'its sonic conductance at each knot, '
          '>= 0 and non-decreasing', 'm^3/(s Pa)', runtime=True),
    Param('flow.critical_ratio', 'double', 0.4, 'its critical pressure ratio b', '1',
          (0.01, 0.99), runtime=True),
    Param('flow.sensor_time_constant', 'double', 0.0, "the flow sensor's first-order lag, "
          'identified with the characteristic: controller/mass_flow_estimate compares each '
          'reading with the estimate through it (0: with the estimate itself)', 's',
          (0.0, 1.0), runtime=True),
    Param('air_force.coefficients', 'double_array', [], "the holding current's model "
          'a_0 [A], a_1 [A/Pa], a_2 [A s/kg], a_3 [A s/m^3] (air_force.py; identified with '
          'the flow characteristic; []: none)', runtime=True),
    Param('stiffness_compensation', 'double', 0.0, "gain s on the air's identified negative "
          'stiffness added to eq. (8) along the reference (1: cancels it as identified; '
          'needs flow.* and air_force.coefficients; in valve-loop mode the program carries '
          "it per sample); 0: eq. (8) alone, the paper's loop", '1', (0.0, 20.0),
          runtime=True),
    Param('pressure_feedforward', 'double', 0.0, "gain on the identified air force's change "
          'with the measured upstream pressure, added to the feedforward of a trial '
          "(feedforward 'table' or 'general'; 1: as identified; needs flow.* and "
          'air_force.coefficients; in valve-loop mode the program carries it per sample); '
          '0: none', '1', (0.0, 2.0), runtime=True),
    Param('friction_tracking', 'bool', False, "mass-flow profiles with feedforward "
          "'general': each trial adds the change of the poppet's friction since its hold's "
          'baseline, probed by the dither in the hold before it from valve/state position '
          'and effort (the measured coil current; in valve-loop mode the valve probes its own '
          'hold, asked by the program); the record keeps the feedforward without it',
          runtime=True),
    Param('pressure_feedforward_fade', 'double_array', [], 'the pressure feedforward faded in '
          'over dP_init: [start, full], off at or below start, whole at or above full, '
          'linear between (0 <= start < full); []: whole at every pressure', 'Pa',
          runtime=True),
    Param('sample_rate_hz', 'double', 16_000.0, 'rate of the valve/state stream (16000 in '
          'lockstep)', 'Hz', (1.0, 1.0e6)),
    Param('hold_time', 'double', float(_LOOP['hold_time']), 'minimum hold before a trial',
          's', (1.0e-4, 60.0)),
    Param('pressure_window', 'double', float(_LOOP['pressure_window']), 'averaging window of '
          'the upstream pressure for dP_init (<= hold_time)', 's', (1.0e-4, 60.0)),
    Param('settle_time', 'double', float(_LOOP['settle_time']), 'return time after a trial',
          's', (1.0e-4, 60.0)),
    Param('hold_tolerance', 'double', float(_LOOP['hold_tolerance']), 'a trial starts once '
          '|y_ref - y| stayed below this over the pressure window', 'm', (1.0e-9, 0.01)),
    Param('ambient_pressure_pa', 'double', float(_LOOP['ambient_pressure_pa']), 'downstream '
          '(atmospheric) absolute pressure', 'Pa', (0.0, 1.0e7)),
    Param('auto_repeat', 'bool', False, 'start the next trial as soon as the hold settles',
          runtime=True),
    Param('start_enabled', 'bool', False, 'enable the loop at activation (else call '
          'controller/enable)'),
    Param('autostart', 'bool', True, 'configure and activate at start (false: wait for '
          'lifecycle transitions)'),
    Param('status_timeout', 'double', 0.5, 'longest wait for a valve/status newer than a '
          'finished trial before its record is published as invalid (no wait if no '
          'valve/status was ever received)', 's', (0.0, 60.0), runtime=True),
    Param('max_sample_gap', 'double', 0.0, 'largest stamp gap between state samples in a '
          'trial before the trial is marked faulty; 0 disables (lockstep: stamps are wall '
          'clock)', 's', (0.0, 10.0), runtime=True),
    Param('command_deadline', 'double', 0.0, 'largest age of the answered sample when the '
          'command is published before the trial is marked faulty; 0 disables', 's',
          (0.0, 10.0), runtime=True),
    Param('table.pressures_pa', 'double_array', list(PAPER_PRESSURES_PA), 'row pressures '
          'dP_init, >= 0 and strictly increasing; [] would be no table', 'Pa', runtime=True),
    Param('table.rows', 'double_array', [], 'feedforward rows, row-major (n_pressures x '
          'n_samples); [] means all-zero rows (feedback only)', 'A', runtime=True),
    Param('table.sample_rate_hz', 'double', 16_000.0, 'rate of the rows; resampled to '
          'sample_rate_hz if different', 'Hz', (1.0, 1.0e6), runtime=True),
    Param('monitor_decimation', 'int', 1, 'publish controller/reference and '
          'controller/tracking_error every N-th sample, and only while they have a subscriber '
          '(0: never); the trial record on controller/trial has every sample',
          range=(0, 1_000_000), runtime=True),
    Param('loop_mode', 'string', 'host', "'host': answer every valve/state with a command; "
          "'valve': the valve runs eq. (8) itself, each trial is a program sent on "
          'valve/trial_program and its log comes back on valve/trial_log (the can_bridge '
          'must run with the same loop_mode)', choices=('host', 'valve')),
    Param('telemetry_decimation', 'int', 16, 'valve-loop mode: the valve sends valve/state '
          'and valve/upstream_pressure every this many ticks (during a trial too)', 'ticks',
          (1, 65_535)),
    Param('log_mass_flow', 'bool', True, "valve-loop mode: each trial's program asks the "
          "valve for its flow sensor's readings in the log, the valve's reading of every "
          "tick (the host loop's records have those VALVE_FLOW brought, every 10 ms) "
          '(false: a sixth less to upload, for a valve without a flow sensor or '
          'where nobody reads the flow; the records then have none, so a flow profile can '
          'be neither identified nor judged by its readings)', runtime=True),
])
#: Period of the check whether the monitor topics have subscribers [s] (a subscriber that
#: comes is served within this).
MONITOR_CHECK_PERIOD = 0.2
_GAINS = ('kp', 'ki', 'kd', 'td')
_LOOP_LIVE = frozenset(_GAINS + ('current_limit', 'dither_amplitude', 'dither_frequency_hz'))
#: Parameters that make a new table (the current limit bounds its values).
_TABLE_NAMES = frozenset(('table.pressures_pa', 'table.rows', 'table.sample_rate_hz',
                          'current_limit'))
_REFERENCE_NAMES = frozenset(('reference.type', 'reference.start', 'reference.end',
                              'reference.rise_time', 'reference.delay', 'reference.duration',
                              'reference.levels', 'reference.times', 'reference.flow_start',
                              'reference.flow_end'))
_FLOW_NAMES = frozenset(('flow.knots_m', 'flow.conductances', 'flow.critical_ratio'))
#: The sensor's lag: how the estimate is compared with the readings, nothing else (the
#: flow reference, feedforward and stiffness stay).
_SENSOR_NAMES = frozenset(('flow.sensor_time_constant',))
_STIFFNESS_NAMES = _FLOW_NAMES | {'air_force.coefficients', 'stiffness_compensation'}
_PRESSURE_FF_NAMES = _FLOW_NAMES | {'air_force.coefficients', 'pressure_feedforward',
                                    'pressure_feedforward_fade', 'feedforward'}
#: Parameters that make a new feedforward choice.
_FEEDFORWARD_NAMES = frozenset(('feedforward', 'general.pressures_pa', 'general.weights',
                                'current_limit')) | _REFERENCE_NAMES
#: Parameters of the rows of references' own.
_PROFILE_NAMES = frozenset(('profile_rows.references', 'profile_rows.pressures_pa',
                            'profile_rows.samples', 'profile_rows.rows'))


def reference_parameters(spec):
    """
    Return the ``reference.*`` values of a reference mapping, the defaults filled in.

    The mapping is one :func:`~poppet_valve_ros.references.from_spec` takes; the result is
    what the node builds that reference from (its builder's defaults for missing keys).

    Raises
    ------
    ValveConfigError
        A type or key the node's parameters cannot hold.

    """
    spec = {k: v for k, v in dict(spec).items() if k != 'name'}
    kind = spec.pop('type', 'paper')
    if kind == 'paper':
        return {'reference.type': 'paper'}
    builders = {'step': smooth_step, 'ramp': ramp, 'multi': multi_step,
                'flow_step': smooth_step, 'flow_ramp': ramp}
    if kind not in builders:
        raise ValveConfigError(f'reference type {kind!r} has no controller parameters')
    defaults = {k: p.default for k, p in inspect.signature(builders[kind]).parameters.items()
                if p.default is not inspect.Parameter.empty}
    values = dict(defaults, **spec)
    values.pop('sample_rate_hz', None)
    values.pop('name', None)
    if 'ramp_time' in values:
        values['rise_time'] = values.pop('ramp_time')
    unknown = set(values) - {'start', 'end', 'rise_time', 'delay', 'duration', 'levels',
                             'times'}
    if unknown:
        raise ValveConfigError(f'reference keys {sorted(unknown)} have no controller '
                               'parameters')
    out = {'reference.type': kind}
    for key, value in values.items():
        if kind in FLOW_TYPES and key in ('start', 'end'):
            key = 'flow_' + key             # kg/s, not m
        out['reference.' + key] = ([float(x) for x in value] if key in ('levels', 'times')
                                   else float(value))
    return out


def reference_name(spec):
    """
    Return the name the controller gives the reference of a mapping (in its trial records).

    :func:`~poppet_valve_ros.references.spec_name` of the ``reference.*`` values the
    mapping makes (:func:`reference_parameters`), the builders' defaults filled in: the
    name under which ``profile_rows.*`` hold the reference's own rows.
    """
    return spec_name(Controller._reference_spec(reference_parameters(spec)))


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
    and ``controller/start_trial`` are refused, with the reason, until
    ``controller/reset_fault`` clears the latch. These rules, the trial faults and the held
    trial records are :class:`~poppet_valve_ros.controllers.supervision.Supervisor`'s; this
    node converts messages to its inputs and its decisions to publishes and responses.

    ``qos_depth`` is the history depth of every topic; further keyword arguments go to
    :class:`rclpy.lifecycle.LifecycleNode` (e.g. ``parameter_overrides``, ``namespace``).
    """

    def __init__(self, qos_depth=10, **node_kwargs):
        super().__init__('controller', **node_kwargs)
        build_or_destroy(self, LifecycleNode, self._build, qos_depth)

    def _build(self, qos_depth):
        # Unknown overrides and bad values raise here (ValveConfigError: exit status 1).
        values = PARAMETERS.declare(self)
        self._pressure = values['ambient_pressure_pa']
        #: The mass-flow profile followed (reference.type flow_*), or None.
        self.flow_reference = None
        #: The profiles followed last, their pressure traces with them (under
        #: :meth:`_flow_key`): a profile set again anticipates from its first trial.
        self._flow_references = KeptFlowReferences()
        self.reference, self.flow_reference = self._make_reference(values)
        self._keep_flow_reference(values)
        self._values = values
        self._basis = ReferenceBasis(values['sample_rate_hz'])
        self._build_loop()          # inconsistent parameters are an error at start
        self.loop = None
        self._active = False
        self._pending_live = None
        self._checked = None            # (values, table) of the last change checked
        #: Tables accepted since start (tests and the ilc node wait on it).
        self.table_updates = 0
        #: Samples not answered because the node was not active.
        self.dropped_inactive = 0
        #: Safe-state latch, trial faults from valve/status, held records (the rules).
        self.supervisor = Supervisor()
        #: valve/status messages that could not be read.
        self.bad_status = 0
        #: Upstream pressures refused (non-finite or negative).
        self.bad_pressure = 0
        self._pressure_fault = None
        self._good_pressures = 0
        # The supervisor's held records (a list mutated in place, never rebound): the hot
        # path tests it for emptiness without a call.
        self._held = self.supervisor.held
        self._futures = set()           # service calls in flight
        self._mode_sent = None
        self._pending_flow = None       # a flow reading newer than the last state sample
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
        # Transient local: a recorder that matched late still gets the last qos_depth records.
        self._trial_pub = self.create_publisher(
            Float64MultiArray, 'controller/trial',
            QoSProfile(depth=qos_depth, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self._rmse_pub = self.create_publisher(Float64, 'controller/trial_rmse', qos_depth)
        #: The identified flow characteristic (flow.*), or None; the newest position [m].
        self.flow = self._flow(values)
        self._sensed = self._sensed_estimate(values)
        self._position = math.nan
        self._flow_msg = Vector3Stamped()
        self._flow_pub = self.create_publisher(Vector3Stamped, 'controller/mass_flow_estimate',
                                               qos_depth)
        self.create_subscription(Vector3Stamped, 'valve/mass_flow', self.flow_callback,
                                 qos_depth)
        self._mode_pub = self.create_publisher(String, 'controller/mode', latched)
        self.create_service(Trigger, 'controller/start_trial', self.start_trial_callback)
        self.create_service(SetBool, 'controller/enable', self.enable_callback)
        self.create_service(Trigger, 'controller/reset_fault', self.reset_fault_callback)
        self._valve_enable = self.create_client(SetBool, 'valve/enable')
        self._valve_reset = self.create_client(Trigger, 'valve/reset_fault')
        self.create_timer(0.05, self._release_held)
        #: Valve-loop mode: a trial requested (its HOLD asked for), the program in flight.
        self.valve_loop = values['loop_mode'] == 'valve'
        self._trial_requested = False
        self._program = None
        if self.valve_loop:
            reliable = QoSProfile(depth=4, reliability=ReliabilityPolicy.RELIABLE)
            self._program_pub = self.create_publisher(Float64MultiArray, 'valve/trial_program',
                                                      reliable)
            self.create_subscription(Float64MultiArray, 'valve/trial_log', self.log_callback,
                                     reliable)
            self._hold_pub = self.create_publisher(UInt32, 'valve/trial_hold', reliable)
            #: A requested trial that ended without running says so here, with the reason.
            self._not_run_pub = self.create_publisher(String, 'controller/trial_not_run',
                                                      reliable)
            self.create_subscription(DiagnosticStatus, 'valve/trial_status',
                                     self.trial_status_callback, reliable)
        PARAMETERS.attach(self, self._values, check=self.parameters_callback,
                          apply=self._apply_parameters)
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

    @property
    def safe_reason(self):
        """Tell why the safe state is latched (str), or None."""
        return self.supervisor.safe_reason

    @property
    def safe_latches(self):
        """Count the times the safe state was latched (int)."""
        return self.supervisor.safe_latches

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
        loop = ControlLoop(
            self.reference, table=self._table_for(values, self.reference),
            gains=self._gains(values),
            current_limit=values['current_limit'],
            dither_amplitude=values['dither_amplitude'],
            dither_frequency_hz=values['dither_frequency_hz'],
            hold_time=values['hold_time'], pressure_window=values['pressure_window'],
            settle_time=values['settle_time'], ambient_pressure_pa=values['ambient_pressure_pa'],
            hold_tolerance=values['hold_tolerance'])
        loop.feedforward_override = self._feedforward(values, self.reference)
        loop.profile_rows = self._profile_rows_for(values, self.reference)
        loop.stiffness = self._stiffness(values)
        loop.pressure_feedforward = self._pressure_feedforward(values)
        loop.friction = FrictionTracker(loop.sample_rate_hz)
        loop.friction_feedforward = self._friction_on(values)
        return loop

    def _friction_on(self, v):
        """Tell whether trials add the friction's change: a flow profile, 'general'."""
        return adds_change(v['friction_tracking'], v['feedforward'],
                           self.flow_reference is not None)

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
        for record in self.supervisor.stop(self.loop, reason):
            self._publish_trial(record)

    def _mode_name(self):
        if self.loop is None:
            return 'unconfigured'
        if not self._active:
            return 'inactive'
        if self.safe_reason is not None:
            return 'safe'
        if self._program is not None:
            return 'trial'
        return self.loop.phase.name.lower()

    def _publish_mode(self):
        mode = self._mode_name()
        if mode != self._mode_sent:
            self._mode_sent = mode
            self._mode_pub.publish(String(data=mode))

    # -- parameters ---------------------------------------------------------------------

    @staticmethod
    def _reference_spec(v):
        if v['reference.type'] == 'paper':
            return {'type': 'paper'}
        if v['reference.type'] == 'multi':
            return {'type': 'multi', 'levels': list(v['reference.levels']),
                    'times': list(v['reference.times']),
                    'rise_time': v['reference.rise_time'], 'duration': v['reference.duration']}
        flow = v['reference.type'] in FLOW_TYPES
        spec = {'type': v['reference.type'],
                'start': v['reference.flow_start' if flow else 'reference.start'],
                'end': v['reference.flow_end' if flow else 'reference.end'],
                'delay': v['reference.delay'], 'duration': v['reference.duration']}
        spec['ramp_time' if v['reference.type'] in ('ramp', 'flow_ramp') else 'rise_time'] = \
            v['reference.rise_time']
        return spec

    def _make_reference(self, v, flow_reference=None):
        """
        Return ``(reference, flow_reference)`` of the values (raises ValveConfigError).

        A position reference: it, None. A mass-flow profile: the position reference of
        its next trial in the ``feedforward`` mode, and the FlowReference (``flow_reference``
        when given, else the one this profile had while the characteristic was the same:
        their traces kept).
        """
        spec = self._reference_spec(v)
        if spec['type'] not in FLOW_TYPES:
            reference = from_spec(spec, v['sample_rate_hz'])
            return Reference(spec_name(spec), reference.positions,
                             reference.sample_rate_hz), None
        if flow_reference is None:
            characteristic = self._flow(v)
            if characteristic is None:
                raise ValveConfigError(f"reference type {spec['type']!r} needs the valve's "
                                       'flow characteristic (flow.knots_m, flow.conductances)')
            flow_reference = self._flow_references.find(
                FlowReference.from_spec(dict(spec, name=spec_name(spec)), characteristic,
                                        v['sample_rate_hz']), self._flow_key(v))
        return flow_reference.reference(v['feedforward'], self._pressure), flow_reference

    @staticmethod
    def _flow_key(v):
        """Key of the characteristic a FlowReference is made with (its lag aside), the rate."""
        return (v['sample_rate_hz'], tuple(v['flow.knots_m']), tuple(v['flow.conductances']),
                v['flow.critical_ratio'], v['ambient_pressure_pa'])

    def _keep_flow_reference(self, v):
        """Keep the profile followed (and its traces); drop those of another characteristic."""
        if self.flow_reference is not None:
            self._flow_references.keep(self.flow_reference, self._flow_key(v))

    def _feedforward(self, v, reference):
        """
        Return the loop's feedforward override for the values (None: the table's rows).

        Raises ValveConfigError for ``general`` without weights, or broken ones.
        """
        general = self._general(v)       # checked whenever given, used or not
        if v['feedforward'] == 'table':
            return None
        if v['feedforward'] == 'none':
            zeros = np.zeros(len(reference))
            return lambda dp_init_pa: zeros
        if general is None:
            raise ValveConfigError("feedforward 'general' needs general.pressures_pa and "
                                   'general.weights (the ilc node fits them from the table\'s '
                                   'trials)')
        return general.rows_of(reference.positions)     # Psi(r) now, not at a trial's start

    @staticmethod
    def _profile_rows(v):
        """Return ``name -> LookupTable`` of ``profile_rows.*`` (or ValveConfigError)."""
        return profile_rows_from_parameters(
            v['profile_rows.references'], v['profile_rows.pressures_pa'],
            v['profile_rows.samples'], v['profile_rows.rows'], v['sample_rate_hz'],
            v['current_limit'])

    def _profile_rows_for(self, v, reference):
        """
        Return the loop's ``profile_rows`` for ``reference``: its own rows' eq. (6), or None.

        Only with feedforward ``general`` and rows under the reference's name; rows of
        another length than the reference raise ValveConfigError.
        """
        rows = self._profile_rows(v)    # checked whenever given, used or not
        table = rows.get(reference.name) if v['feedforward'] == 'general' else None
        if table is None:
            return None
        if table.n_samples != len(reference):
            raise ValveConfigError(f'the rows of {reference.name} have {table.n_samples} '
                                   f'samples, the reference {len(reference)}')
        return table.interpolate

    def _general(self, v):
        """Return the BasisFeedforward of ``general.*``, None if empty (or ValveConfigError)."""
        pressures, weights = list(v['general.pressures_pa']), list(v['general.weights'])
        if not pressures and not weights:
            return None
        m = self._basis.size
        if len(weights) != m * len(pressures):
            raise ValveConfigError(f'general.weights must hold {m} weights per pressure of '
                                   f'general.pressures_pa ({m * len(pressures)}), got '
                                   f'{len(weights)}')
        return BasisFeedforward(self._basis, tuple(pressures),
                                np.reshape(weights, (len(pressures), m)), v['current_limit'])

    @staticmethod
    def _flow(v):
        """Return the FlowCharacteristic of ``flow.*``, None if empty (or ValveConfigError)."""
        if not v['flow.knots_m'] and not v['flow.conductances']:
            return None
        return FlowCharacteristic(tuple(v['flow.knots_m']), tuple(v['flow.conductances']),
                                  v['flow.critical_ratio'], v['ambient_pressure_pa'],
                                  v['flow.sensor_time_constant'])

    def _sensed_estimate(self, v):
        """
        Return the running estimate through the sensor's lag, or None (no lag, no flow.*).

        Its samples are the loop's (host loop) or the valve's telemetry (valve-loop mode).
        """
        if self.flow is None or self.flow.sensor_time_constant_s <= 0.0:
            return None
        rate = v['sample_rate_hz']
        if v['loop_mode'] == 'valve':
            rate /= v['telemetry_decimation']
        return SensedEstimate(self.flow, rate)

    def _air_force(self, v):
        """Return the AirForce of the values, or None (ValveConfigError)."""
        coefficients = list(v['air_force.coefficients'])
        if not coefficients:
            return None
        flow = self._flow(v)
        if flow is None:
            raise ValveConfigError('air_force.coefficients need the flow characteristic '
                                   '(flow.knots_m, flow.conductances)')
        return AirForce(tuple(coefficients), flow)

    def _air_scale(self, v, name):
        """
        Return ``(AirForce, scale)`` of the air-force term ``name``, or None when it is off.

        Raises ValveConfigError when it is on without the air force.
        """
        air = self._air_force(v)
        scale = v[name]
        if scale <= 0.0:
            return None
        if air is None:
            raise ValveConfigError(f'{name} needs air_force.coefficients and the flow '
                                   'characteristic (flow.*)')
        return air, scale

    def _pressure_feedforward(self, v):
        """Return the loop's pressure feedforward of the values, or None (ValveConfigError)."""
        fade = check_fade(v['pressure_feedforward_fade'])
        term = self._air_scale(v, 'pressure_feedforward')
        if term is None or v['feedforward'] == 'none':    # off, or feedback alone
            return None
        air, scale = term
        return air.pressure_feedforward(scale, fade)

    def _stiffness(self, v):
        """Return the loop's stiffness compensation of the values, or None (ValveConfigError)."""
        term = self._air_scale(v, 'stiffness_compensation')
        if term is None:
            return None
        air, scale = term
        return lambda y, p: scale * air.stiffness_gain(y, p)

    @staticmethod
    def _gains(v):
        return PidGains(*(float(v[name]) for name in _GAINS))

    def _table(self, v, reference=None):
        """Build the table of the values at the loop rate (raises ValveConfigError)."""
        reference = self.reference if reference is None else reference
        rate, n = v['sample_rate_hz'], len(reference)
        table_rate = v['table.sample_rate_hz'] if v['table.rows'] else rate
        table = table_from_parameters(
            v['table.pressures_pa'], v['table.rows'], table_rate,
            n_samples=round(n * table_rate / rate), current_limit=v['current_limit'])
        if table is not None and abs(table.sample_rate_hz - rate) > 1e-9 * rate:
            table = table.resampled(rate)
        if table is not None:
            table.check_compatible(n, rate)
        return table

    def _table_for(self, v, reference):
        """
        Return the loop's table for the values and ``reference`` (raises ValveConfigError).

        None when a learned table of another length is not in use (``feedforward`` other
        than ``table``); its rows must still make a table.
        """
        try:
            return self._table(v, reference)
        except ValveConfigError:
            if v['feedforward'] == 'table' or not v['table.rows'] \
                    or not v['table.pressures_pa']:
                raise
            table_from_parameters(v['table.pressures_pa'], v['table.rows'],
                                  v['table.sample_rate_hz'],
                                  n_samples=len(v['table.rows']) // len(v['table.pressures_pa']),
                                  current_limit=v['current_limit'])
            return None

    def parameters_callback(self, values, names):
        """
        Check a change (on-set callback): return why it is refused, or None.

        ``values`` are the values the change would give, ``names`` the changed ones. It
        builds the table and dither the change makes, and changes nothing: the post-set
        :meth:`_apply_parameters` takes an accepted change into use.
        """
        try:
            self._gains(values)
            reference, flow_reference = self.reference, self.flow_reference
            if names & _REFERENCE_NAMES or (names & _FLOW_NAMES and flow_reference):
                reference, flow_reference = self._make_reference(values)
            elif 'feedforward' in names and flow_reference is not None:
                reference, _ = self._make_reference(values, flow_reference)
            table = (self._table_for(values, reference)
                     if names & (_TABLE_NAMES | _REFERENCE_NAMES | {'feedforward'}) else None)
            feedforward = (self._feedforward(values, reference) if names & _FEEDFORWARD_NAMES
                           else None)
            if names & (_FEEDFORWARD_NAMES | _PROFILE_NAMES):
                self._profile_rows_for(values, reference)
            if names & (_FLOW_NAMES | _SENSOR_NAMES):
                self._flow(values)
            if names & _STIFFNESS_NAMES:
                self._stiffness(values)
            if names & _PRESSURE_FF_NAMES:
                self._pressure_feedforward(values)
            if names & _LOOP_LIVE:
                Dither(values['dither_amplitude'], values['dither_frequency_hz'],
                       values['sample_rate_hz'])
        except (ValveConfigError, ValueError) as exc:
            self.get_logger().warn(f'parameters rejected: {exc}')
            return str(exc)
        self._checked = (values, table, reference, feedforward, flow_reference)
        return None

    def _apply_parameters(self, names):
        """Take an accepted change into use (post-set): queue the table, the loop settings."""
        values, loop = self._values, self.loop
        checked, self._checked = self._checked, None
        fresh = checked is not None and all(checked[0][n] is values[n] for n in names)
        new_flow = names & _FLOW_NAMES and self.flow_reference is not None
        if names & _REFERENCE_NAMES or new_flow or (
                'feedforward' in names and self.flow_reference is not None):
            if fresh:
                self.reference, self.flow_reference = checked[2], checked[4]
            else:
                self.reference, self.flow_reference = self._make_reference(
                    values, None if names & _REFERENCE_NAMES or new_flow
                    else self.flow_reference)
            self._keep_flow_reference(values)
            if loop is not None:
                loop.set_table(None)              # the table's length may change with it
                loop.set_reference(self.reference)
            self.get_logger().info(f'reference {self.reference.name} '
                                   f'({len(self.reference)} samples): from the next trial')
        if names & (_TABLE_NAMES | _REFERENCE_NAMES | {'feedforward'}):
            if loop is not None:        # unconfigured: configure builds the loop from values
                table = checked[1] if fresh else self._table_for(values, self.reference)
                loop.set_table(table)
                if names & _TABLE_NAMES:
                    self.get_logger().info('new table queued: takes effect at the next trial')
            if names & _TABLE_NAMES:
                self.table_updates += 1
        if names & (_FLOW_NAMES | _SENSOR_NAMES):
            self.flow = self._flow(values)
            self._sensed = self._sensed_estimate(values)
        if names & _STIFFNESS_NAMES and loop is not None:
            loop.stiffness = self._stiffness(values)       # from the next trial (or hold)
        if names & _PRESSURE_FF_NAMES and loop is not None:
            loop.pressure_feedforward = self._pressure_feedforward(values)  # next trial
        if loop is not None:
            loop.friction_feedforward = self._friction_on(values)           # next trial
        if (names & _FEEDFORWARD_NAMES or new_flow) and loop is not None:
            loop.feedforward_override = checked[3] if fresh and checked[3] is not None \
                else self._feedforward(values, self.reference)
        if (names & (_FEEDFORWARD_NAMES | _PROFILE_NAMES) or new_flow) and loop is not None:
            loop.profile_rows = self._profile_rows_for(values, self.reference)  # next trial
        if loop is None:
            return
        if names & _LOOP_LIVE:
            self._pending_live = (self._gains(values), dict(values))
        loop.auto_repeat = values['auto_repeat']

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
            # window), is invalid until a pressure window of good values has arrived. In
            # valve-loop mode it is telemetry only: the valve measures its own dP_init.
            self.bad_pressure += 1
            if not self.valve_loop:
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

    def flow_callback(self, msg):
        """
        Keep each reading of the flow sensor in the trial's record; publish the estimate.

        ``controller/mass_flow_estimate``: ``vector.x`` the estimate of the identified
        characteristic at the newest position and upstream pressure [kg/s] (the flow
        through the valve), ``vector.y`` the sensor's reading, ``vector.z`` the reading's
        error: the estimate through the sensor's lag (``flow.sensor_time_constant``, over
        the newest samples; 0: the estimate itself) minus the reading; stamped like the
        reading. Nothing without a characteristic (``flow.*``) or samples.
        """
        if self._active and not self.valve_loop and self.loop is not None:
            # Kept in the running trial's record at its sample: the sensor's frame of a tick
            # comes before the tick's state, so the reading of a stamp above the last state
            # sample's is of the next sample, else of the last one.
            stamp = msg.header.stamp
            stamp_ns = stamp.sec * 1_000_000_000 + stamp.nanosec
            if self._last_stamp is not None and stamp_ns < self._last_stamp:
                self.loop.record_flow(msg.vector.x, steps_back=1)
            else:
                self._pending_flow = msg.vector.x
        flow = self.flow
        if flow is None or not (math.isfinite(self._position) and self._pressure):
            return
        out = self._flow_msg
        out.header.stamp = msg.header.stamp
        out.vector.x = float(flow.mass_flow(self._position, self._pressure))
        out.vector.y = msg.vector.x
        sensed = out.vector.x if self._sensed is None else self._sensed.value()
        out.vector.z = sensed - out.vector.y
        self._flow_pub.publish(out)

    def state_callback(self, msg):
        """Answer one state sample with one command stamped like it (only while active)."""
        if not self._active:
            self.dropped_inactive += 1
            return
        if self.valve_loop:         # telemetry: the valve closes the loop itself
            self._position = msg.position[0] if len(msg.position) else math.nan
            if self._sensed is not None:
                self._sensed.add(self._position, self._pressure)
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
        if self._pending_flow is not None:
            loop.record_flow(self._pending_flow)
            self._pending_flow = None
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
            if gap > 0.0:       # 0: off (Supervisor's rule; tested here to spare the call)
                fault = self.supervisor.sample_gap_fault(self._last_stamp, stamp_ns, gap)
                if fault is not None:
                    loop.mark_fault(fault)
            u = loop.step(y, self._pressure, msg.effort[0] if len(msg.effort) else math.nan)
        self._last_stamp, self._last_command, self._position = stamp_ns, u, y
        command.effort[0] = u
        self._command_pub.publish(command)
        if self._sensed is not None:
            self._sensed.add(y, self._pressure)
        deadline = self._values['command_deadline']
        if deadline > 0.0:      # 0: off (as above)
            fault = self.supervisor.command_deadline_fault(stamp_ns, time.time_ns(), deadline)
            if fault is not None:
                loop.mark_fault(fault)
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
        """Hand a ``valve/status`` to the supervisor; act on a latch, publish released trials."""
        try:
            stamp, level, message, fields = _messages.unpack_valve_status(msg)
        except ValueError as exc:
            self.bad_status += 1
            if self._status_throttle.due():
                self.get_logger().warn(f'valve/status ignored: {exc}'
                                       + self._status_throttle.note())
            return
        outcome = self.supervisor.on_status(
            StatusSnapshot(stamp, level, message, **fields), self.loop, time.monotonic())
        if outcome.latched is not None:
            self._enter_safe(outcome.latched)
        for record in outcome.records:
            self._publish_trial(record)
        if outcome.latched is not None:
            self._publish_mode()

    def _enter_safe(self, reason):
        """Report a latched safe state and ask the bridge to disable the valve."""
        self.get_logger().error(f'safe state latched: {reason}; commanding 0 A until '
                                f'controller/reset_fault, then controller/enable')
        if self._valve_enable.service_is_ready():
            self._keep(self._valve_enable.call_async(SetBool.Request(data=False)))

    def _keep(self, future):
        """Hold a service future until it is done (its response must find it alive)."""
        self._futures.add(future)
        future.add_done_callback(self._futures.discard)

    def _finish(self, record, end_stamp_ns):
        """Publish a finished trial, or hold it until the valve status covers its end."""
        if self.supervisor.finish(record, end_stamp_ns, time.monotonic(),
                                  self._values['status_timeout']):
            self._publish_trial(record)

    def _release_held(self):
        """Publish held trials whose wait for a covering valve/status is over (timer)."""
        if self._held:
            for record in self.supervisor.release(time.monotonic()):
                self._publish_trial(record)

    def reset_fault_callback(self, request, response):
        """Clear the safe state (refused while the valve is lost); ask the bridge to reset."""
        decision = self.supervisor.reset_fault()
        response.success = decision.accepted
        if not decision.accepted:
            response.message = decision.message
            return response
        note = ''
        if self._valve_reset.service_is_ready():
            self._keep(self._valve_reset.call_async(Trigger.Request()))
            note = '; valve/reset_fault requested'
        response.message = decision.message + note + '; call controller/enable to resume'
        self._publish_mode()
        return response

    def _publish_trial(self, record):
        self._trial_pub.publish(_messages.pack_trial(record))
        self._rmse_pub.publish(Float64(data=record.rmse_mm * 1e-3))
        note = 'valid' if record.is_valid else 'INVALID: ' + '; '.join(record.faults)
        self.get_logger().info(f'trial {record.trial_id} ({record.reference_name}): dP_init '
                               f'{record.dp_init_pa * 1e-6:.4f} MPa, RMSE '
                               f'{record.rmse_mm:.4f} mm, {note}')
        self._anticipate(record)

    def _anticipate(self, record):
        """Make the next trial's reference from this trial's pressure trace (a flow profile)."""
        flow, values = self.flow_reference, self._values
        if flow is None or record.reference_name != flow.name \
                or not flow.observe(values['feedforward'], record):
            return
        self._use_flow_reference(flow)

    def _refresh_flow_reference(self):
        """
        Make a flow profile's next reference anew where the pressure now asks for another.

        The reference of a mode without a trace at the pressure of then was made from that
        pressure (the supply may have been off), and one made from a trace holds only at
        that trace's pressure: a requested trial takes the trace that predicts at the
        newest upstream pressure, else that pressure itself.
        """
        flow = self.flow_reference
        if flow is not None and not flow.predicts_as_made(self._values['feedforward'],
                                                          self._pressure):
            self._use_flow_reference(flow)

    def _use_flow_reference(self, flow):
        """Follow the flow profile's next reference (its mode's trace, else the pressure now)."""
        values = self._values
        self.reference, _ = self._make_reference(values, flow)
        if self.loop is not None:
            self.loop.set_reference(self.reference)
            self.loop.feedforward_override = self._feedforward(values, self.reference)
            self.loop.profile_rows = self._profile_rows_for(values, self.reference)

    # -- services -----------------------------------------------------------------------

    def start_trial_callback(self, request, response):
        """Request a trial; it starts once the hold has settled."""
        decision = self.supervisor.start_trial_decision(self._active, self.loop)
        response.success = decision.accepted
        if decision.accepted and self.valve_loop:
            if self._program is not None:
                response.success = False
                response.message = f'trial {self._program[1]} is still running in the valve'
            else:
                self._refresh_flow_reference()
                self._trial_requested = True
                ticks = max(1, round(self._values['hold_time'] * self._values['sample_rate_hz']))
                self._hold_pub.publish(UInt32(data=min(ticks, 0xFFFF)))
                response.message = (f'trial {self.loop.trial_id + 1} requested; sent to the '
                                    f'valve once it held {ticks} ticks (hold_time) and '
                                    'reported its dP_init')
        elif decision.accepted:
            self._refresh_flow_reference()
            self.loop.request_trial()
            response.message = f'trial {self.loop.trial_id + 1} requested'
        else:
            response.message = decision.message
        return response

    # -- valve-loop mode -------------------------------------------------------------------

    def _send_program(self, dp):
        """
        Send the requested trial to the valve: the row at its ``dP_init`` (eq. 6), gains.

        ``dp`` [Pa] is what the valve reported once it held (its mean upstream pressure over
        its pressure window, minus the ambient pressure): the ``dP_init`` its trial takes
        (a lockstep valve waits parked until the START; the record carries the valve's).
        """
        self._trial_requested = False
        if self._pending_live is not None:
            self._apply_live()
        loop, values = self.loop, self._values
        trial = loop.trial_id + 1           # the one next_feedforward counts
        try:
            feedforward = np.asarray(loop.next_feedforward(dp), dtype=float)
            # The program clips a feedforward beyond the current limit to it (the valve
            # refuses one beyond; the loop saturates there, as the host loop does).
            peak = beyond_limit(feedforward, loop.pid.current_limit)
            if peak is not None:
                self.get_logger().warn(
                    f'trial {trial}: feedforward peak {peak:.4f} A beyond the current limit '
                    f'{loop.pid.current_limit:.4f} A, clipped to it in the program')
            # The air-force terms as the host loop takes them at a trial's start: along the
            # reference at the absolute pressure of dP_init.
            positions, p_init = self.reference.positions, loop.ambient_pressure_pa + dp
            program = program_for(
                loop.trial_id & 0xFFFF, 0, self.reference, feedforward, dp, loop.pid.gains,
                loop.pid.current_limit, values['telemetry_decimation'],
                loop.dither.amplitude, loop.dither.frequency_hz,
                None if loop.stiffness is None else loop.stiffness(positions, p_init),
                None if loop.pressure_feedforward is None
                else loop.pressure_feedforward(positions, p_init),
                log_mass_flow=values['log_mass_flow'],
                follow_friction=loop.friction_feedforward)
            message = _messages.pack_program(program)
        except (ValveConfigError, ValueError) as exc:
            self._trial_not_run(f'trial {trial} not run: its program not made: {exc}')
            return
        self._program = (program.program_id, loop.trial_id, loop.pid.gains,
                         self.reference.name, loop.last_profile_part)
        self._program_pub.publish(message)
        self._publish_mode()

    def _trial_not_run(self, text):
        """Log and publish (``controller/trial_not_run``) a requested trial that did not run."""
        self.get_logger().error(text)
        self._not_run_pub.publish(String(data=text))

    def log_callback(self, msg):
        """Publish the trial record of the valve's log of the program in flight."""
        try:
            log = _messages.unpack_log(msg)
        except ValveConfigError as exc:
            self.get_logger().warn(f'valve/trial_log ignored: {exc}')
            return
        if self._program is None or log.program_id != self._program[0]:
            self.get_logger().warn(f'valve/trial_log of program {log.program_id} ignored: '
                                   'not the trial in flight')
            return
        _, trial_id, gains, reference_name, part = self._program
        self._program = None
        record = record_of(log, trial_id, reference_name, gains)
        if part is not None:
            record.profile_part = part[:len(record.error)].copy()
        self._publish_trial(record)
        self._publish_mode()

    def trial_status_callback(self, msg):
        """
        Send the requested trial once the valve held; end one that was refused or failed.

        ``held`` (level OK) carries the valve's ``dP_init``; a HOLD refused with NO_PROGRAM
        (the valve's first trial) sends the program at once; other news at level OK (the
        supply settled) changes nothing; any other status names the program it concerns
        (``None``: the HOLD or no program), whose trial did not run.
        """
        values = {kv.key: kv.value for kv in msg.values}
        program_id = values.get('program_id', 'None')
        if msg.level == DiagnosticStatus.OK and msg.message == 'held':
            try:
                dp = float(values['dp_init_pa'])
            except (KeyError, ValueError):
                dp = math.nan
            if not (math.isfinite(dp) and dp >= 0.0):
                self.get_logger().warn(f'valve/trial_status held ignored: dp_init_pa '
                                       f'{values.get("dp_init_pa")!r} is no pressure')
            elif self._trial_requested and self._program is None and self._active \
                    and self.safe_reason is None:
                self._send_program(dp)
            return
        if program_id == 'None' and values.get('cause') == 'NO_PROGRAM':
            # No program ever loaded, so no hold position: the first trial goes at the
            # newest telemetry pressure, and the valve holds hold_time before it starts.
            if self._program is None and self._trial_requested:
                self._send_program(max(0.0, self._pressure - self.loop.ambient_pressure_pa))
            return
        if msg.level == DiagnosticStatus.OK:
            return                  # news (the supply settled), not a refusal
        if self._program is not None and program_id in ('None', str(self._program[0])):
            self._trial_not_run(f'trial {self._program[1]} not run: {msg.message}')
            self._program = None
            self._publish_mode()
        elif self._program is None and self._trial_requested and program_id == 'None':
            self._trial_not_run(f'trial {self.loop.trial_id + 1} not run: {msg.message}')
            self._trial_requested = False
            self._publish_mode()

    def enable_callback(self, request, response):
        """Enable or disable the loop, and ask the bridge (``valve/enable``) to follow."""
        decision = self.supervisor.enable_decision(request.data, self._active)
        if not decision.accepted:
            response.success, response.message = False, decision.message
            return response
        if self.loop is not None:
            if request.data:
                self.loop.enable(True)
            else:
                self._stop_loop('disabled during the trial')
                self._program, self._trial_requested = None, False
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

    def destroy_node(self):
        """Destroy the node now, wholly (its lifecycle state machine too)."""
        result = super().destroy_node()
        release_lifecycle(self)
        return result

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
