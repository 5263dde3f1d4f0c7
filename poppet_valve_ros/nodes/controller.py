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

from poppet_valve_ros.controllers.control_loop import ControlLoop
from poppet_valve_ros.controllers.control_loop import Phase
from poppet_valve_ros.controllers.dither import Dither
from poppet_valve_ros.controllers.lookup_table import PAPER_PRESSURES_PA
from poppet_valve_ros.controllers.pid import PidController
from poppet_valve_ros.controllers.pid import PidGains
from poppet_valve_ros.controllers.table_file import table_from_parameters
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.nodes import _messages
from poppet_valve_ros.nodes._runner import run_node
from poppet_valve_ros.references import from_spec
from poppet_valve_ros.references import PAPER_REFERENCE
from rclpy.exceptions import ParameterUninitializedException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rcl_interfaces.msg import SetParametersResult
from sensor_msgs.msg import FluidPressure
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from std_msgs.msg import Float64MultiArray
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
    'start_enabled': (False, 'enable the loop at start (else call controller/enable)', None,
                      False),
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
}
_GAINS = ('kp', 'ki', 'kd', 'td')
_LOOP_LIVE = _GAINS + ('current_limit', 'dither_amplitude', 'dither_frequency_hz')


class Controller(Node):
    """
    The controller node.

    ``qos_depth`` is the history depth of every topic; further keyword arguments go to
    :class:`rclpy.node.Node` (e.g. ``parameter_overrides``, ``namespace``).
    """

    def __init__(self, qos_depth=10, **node_kwargs):
        super().__init__('controller', **node_kwargs)
        for name, (default, text, bounds, live) in PARAMETERS.items():
            self.declare_parameter(
                name, default, _messages.parameter_descriptor(text, bounds, not live))
        values = {name: self._value(name) for name in PARAMETERS}
        self.reference = from_spec(self._reference_spec(values), values['sample_rate_hz'])
        self.loop = ControlLoop(
            self.reference, table=self._table(values), gains=self._gains(values),
            current_limit=values['current_limit'],
            dither_amplitude=values['dither_amplitude'],
            dither_frequency_hz=values['dither_frequency_hz'], hold_time=values['hold_time'],
            pressure_window=values['pressure_window'], settle_time=values['settle_time'],
            ambient_pressure_pa=values['ambient_pressure_pa'],
            hold_tolerance=values['hold_tolerance'])
        self.loop.auto_repeat = values['auto_repeat']
        self._values = values
        self._pending_live = None
        #: Tables accepted since start (tests and the ilc node wait on it).
        self.table_updates = 0
        self._pressure = values['ambient_pressure_pa']
        self._last_stamp = None
        self._last_command = 0.0
        self.create_subscription(FluidPressure, 'valve/upstream_pressure',
                                 self.pressure_callback, qos_depth)
        self.create_subscription(JointState, 'valve/state', self.state_callback, qos_depth)
        self._command_pub = self.create_publisher(JointState, 'valve/current_command',
                                                  qos_depth)
        self._reference_pub = self.create_publisher(JointState, 'controller/reference',
                                                    qos_depth)
        self._error_pub = self.create_publisher(JointState, 'controller/tracking_error',
                                                qos_depth)
        self._trial_pub = self.create_publisher(Float64MultiArray, 'controller/trial', qos_depth)
        self._rmse_pub = self.create_publisher(Float64, 'controller/trial_rmse', qos_depth)
        self.create_service(Trigger, 'controller/start_trial', self.start_trial_callback)
        self.create_service(SetBool, 'controller/enable', self.enable_callback)
        self._valve_enable = self.create_client(SetBool, 'valve/enable')
        self.add_on_set_parameters_callback(self.parameters_callback)
        if values['start_enabled']:
            self.loop.enable(True)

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
        try:
            gains = self._gains(values)
            table = self._table(values) if names & {'table.pressures_pa', 'table.rows',
                                                    'table.sample_rate_hz',
                                                    'current_limit'} else self.loop.table
            if names & set(_LOOP_LIVE):
                Dither(values['dither_amplitude'], values['dither_frequency_hz'],
                       values['sample_rate_hz'])
        except (ValveConfigError, ValueError) as exc:
            self.get_logger().warn(f'parameters rejected: {exc}')
            return SetParametersResult(successful=False, reason=str(exc))
        self._values = values
        if table is not self.loop.table:
            self.loop.set_table(table)
            self.table_updates += 1
            self.get_logger().info('new table queued: takes effect at the next trial')
        if names & set(_LOOP_LIVE):
            self._pending_live = (gains, values)
        self.loop.auto_repeat = values['auto_repeat']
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
        """Keep the newest upstream absolute pressure [Pa]."""
        self._pressure = msg.fluid_pressure

    def state_callback(self, msg):
        """Answer one state sample with one command stamped like it."""
        stamp = msg.header.stamp
        stamp_ns = stamp.sec * 1_000_000_000 + stamp.nanosec
        y = msg.position[0] if msg.position else math.nan
        if stamp_ns == self._last_stamp:        # a repeated sample: answer it again
            self._command_pub.publish(_messages.joint_state(stamp, 0.0, self._last_command))
            return
        loop = self.loop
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
        self._command_pub.publish(_messages.joint_state(stamp, 0.0, u))
        deadline = self._values['command_deadline']
        if deadline > 0.0 and time.time_ns() - stamp_ns > deadline * 1e9:
            loop.mark_fault(f'late command (> {deadline} s after its sample)')
        y_ref = loop.last_reference_m
        self._reference_pub.publish(_messages.joint_state(stamp, y_ref))
        self._error_pub.publish(_messages.joint_state(stamp, y_ref - y))
        if loop.completed:
            for record in loop.pop_completed():
                self._publish_trial(record)
        if self._pending_live is not None and loop.phase is not Phase.TRIAL:
            self._apply_live()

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
        if self.loop.phase is Phase.DISABLED:
            response.success, response.message = False, 'controller disabled: enable it first'
        else:
            self.loop.request_trial()
            response.success = True
            response.message = f'trial {self.loop.trial_id + 1} requested'
        return response

    def enable_callback(self, request, response):
        """Enable or disable the loop, and ask the bridge (``valve/enable``) to follow."""
        self.loop.enable(request.data)
        if self._valve_enable.service_is_ready():
            future = self._valve_enable.call_async(SetBool.Request(data=request.data))
            future.add_done_callback(self._valve_enable_done)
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
