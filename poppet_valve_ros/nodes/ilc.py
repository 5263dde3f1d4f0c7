"""
``ilc``: learns the lookup table from the controller's trial records (issue 5).

Each ``controller/trial`` record goes to
:meth:`~poppet_valve_ros.controllers.table_learning.TableLearner.learn` (eq. 5 on the row
of the trial's pressure):

- a trial farther than ``tolerance_pa`` from every table pressure is ``out_of_table`` and
  not learned from: it belongs to no row, the interpolation of eq. (6) serves it;
- a trial that saw a fault (lost sample, late command, disable...) is refused, and the
  log says why (the reasons travel in the record);
- a converged row is frozen at its best feedforward and no longer updated;
- an update that made the row worse by more than ``rollback_margin`` is rolled back.

Whenever the table changed, the node sets it on itself (``table.*`` parameters), pushes it
to the controller with one atomic ``set_parameters_atomically`` call through its
parameter service (asynchronous: the executor never blocks) and saves it atomically as a
``<controller_node>: ros__parameters:`` file (``table_file``) that
``controller --ros-args --params-file`` loads. Topics and parameters: README "Nodes".
"""

import inspect
import os
import sys

from poppet_valve_ros.controllers.ilc import IlcUpdate
from poppet_valve_ros.controllers.lookup_table import PAPER_PRESSURES_PA
from poppet_valve_ros.controllers.pid import PidGains
from poppet_valve_ros.controllers.table_file import read_table_file
from poppet_valve_ros.controllers.table_file import table_from_parameters
from poppet_valve_ros.controllers.table_file import table_to_parameters
from poppet_valve_ros.controllers.table_file import write_table_file
from poppet_valve_ros.controllers.table_learning import TableLearner
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.nodes import _messages
from poppet_valve_ros.nodes._runner import build_or_destroy
from poppet_valve_ros.nodes._runner import run_node
from rclpy.exceptions import ParameterUninitializedException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rcl_interfaces.msg import SetParametersResult
from std_msgs.msg import Float64MultiArray

_INF = 1.0e12
# Defaults are the core's, so the node learns as the offline reproduction does.
_ILC = {k: p.default for k, p in inspect.signature(IlcUpdate).parameters.items()}
_LEARNER = {k: p.default for k, p in inspect.signature(TableLearner).parameters.items()}
_GAINS = PidGains()
#: name -> (default or Parameter.Type, description, (low, high) or None).
PARAMETERS = {
    'tolerance_pa': (float(_LEARNER['tolerance_pa']), 'largest |dP_init - row pressure| of '
                     'a trial learned into that row [Pa]', (0.0, 1.0e7)),
    'convergence_tol': (float(_LEARNER['convergence_tol']), 'relative improvement of the '
                        'best RMSE under which a row is converged', (0.0, 0.999)),
    'patience': (int(_LEARNER['patience']), 'trials over which convergence is judged',
                 (1, 1_000_000)),
    'rollback_margin': (float(_LEARNER['rollback_margin']), 'relative RMSE increase over '
                        'the best that rolls a row back', (1.0e-6, 1.0e3)),
    'learning_gain': (float(_ILC['learning_gain']), 'scale of L e in eq. (5), within (0, 2)',
                      (1.0e-6, 1.999)),
    'q_cutoff_hz': (float(_ILC['q_cutoff_hz']), 'cut-off of the robustness filter Q, eq. (9) '
                    '[Hz]', (1.0, 1.0e5)),
    'kp': (_GAINS.kp, 'controller gain used in L, eq. (10) [A/m]', (0.0, _INF)),
    'ki': (_GAINS.ki, 'controller gain used in L [A/(m s)]', (0.0, _INF)),
    'kd': (_GAINS.kd, 'controller gain used in L [A s/m]', (0.0, _INF)),
    'td': (_GAINS.td, 'derivative filter time constant used in L [s]', (0.0, 1.0)),
    'current_limit': (2.0, 'largest |feedforward| a learned row may hold [A]', (1.0e-3, 100.0)),
    'table.pressures_pa': (list(PAPER_PRESSURES_PA), 'row pressures dP_init [Pa]', None),
    'table.rows': (Parameter.Type.DOUBLE_ARRAY, 'rows [A] row-major; unset: zeros (or the '
                   'table_file when it exists)', None),
    'table.sample_rate_hz': (16_000.0, 'rate of the rows [Hz]', (1.0, 1.0e6)),
    'table_file': ('', "learned table file (controller parameter form); '' = not saved",
                   None),
    'controller_node': ('controller', 'controller node whose parameters are set (its name, '
                        'or /namespace/name)', None),
    'learning_enabled': (True, 'learn from trial records; false: records are ignored (e.g. '
                         'while a table is evaluated); changeable at run time', None),
}
#: Parameters that may change while the node runs (besides the table it writes itself; the
#: other parameters are fixed at start).
_RUNTIME = ('learning_enabled',)


class Ilc(Node):
    """
    The ilc node; the learner starts on the first record (its length and rate).

    ``qos_depth`` is the history depth of the trial subscription; further keyword
    arguments go to :class:`rclpy.node.Node` (e.g. ``parameter_overrides``).
    """

    def __init__(self, qos_depth=10, **node_kwargs):
        super().__init__('ilc', **node_kwargs)
        build_or_destroy(self, Node, self._build, qos_depth)

    def _build(self, qos_depth):
        for name, (default, text, bounds) in PARAMETERS.items():
            self.declare_parameter(name, default, _messages.parameter_descriptor(
                text, bounds, read_only=not (name.startswith('table.') or name in _RUNTIME),
                integer=isinstance(default, int) and not isinstance(default, bool)))
        self.values = {name: self._value(name) for name in PARAMETERS}
        v = self.values
        self._check_table(v)        # raises ValveConfigError: a broken table fails at start
        self.gains = PidGains(v['kp'], v['ki'], v['kd'], v['td'])
        self.learner = None
        #: LearnOutcome of every record, in order (tests read it).
        self.outcomes = []
        #: Tables pushed to the controller, and accepted by it.
        self.pushed = self.accepted = 0
        #: Records ignored while ``learning_enabled`` was false.
        self.ignored = 0
        #: Table saves that failed (the table stays in memory and on the controller).
        self.save_failures = 0
        self._own_change = False
        self.add_on_set_parameters_callback(self._parameters_callback)
        self._controller = AsyncParameterClient(self, v['controller_node'])
        self.create_subscription(Float64MultiArray, 'controller/trial', self.trial_callback,
                                 qos_depth)
        # The first log call of a process costs ~100 ms (_logging): paid here, at start.
        self.get_logger().info(f'learning the table of {v["controller_node"]} '
                               f'({len(v["table.pressures_pa"])} rows)')

    @staticmethod
    def _check_table(v):
        """Raise ValveConfigError if the ``table.*`` values do not make a table."""
        rows, pressures = v['table.rows'], v['table.pressures_pa']
        n = len(rows) // len(pressures) if rows and pressures else 1
        table_from_parameters(pressures, rows, v['table.sample_rate_hz'], n_samples=n,
                              current_limit=v['current_limit'])

    def _parameters_callback(self, parameters):
        """Refuse a table that is broken, or set by hand once learning has begun."""
        names = {p.name for p in parameters}
        if not any(name.startswith('table.') for name in names) or self._own_change:
            return SetParametersResult(successful=True)
        if self.learner is not None:
            return SetParametersResult(successful=False, reason=(
                'the table is being learned: it is set by this node only (start the node '
                'with table.* or table_file to begin from another table)'))
        values = dict(self.values, **{p.name: p.value for p in parameters})
        try:
            self._check_table(values)
        except ValveConfigError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        self.values = values
        return SetParametersResult(successful=True)

    def _value(self, name):
        try:
            return self.get_parameter(name).value
        except ParameterUninitializedException:
            return []

    def _initial_table(self, n_samples, rate):
        v, path = self.values, self.values['table_file']
        pressures, rows, rows_rate = v['table.pressures_pa'], v['table.rows'], \
            v['table.sample_rate_hz']
        table = None
        if not rows and path and os.path.exists(path):
            table = read_table_file(path, v['controller_node'], v['current_limit'])
            self.get_logger().info(f'resuming from the learned table {path}')
        if table is None:
            table = table_from_parameters(pressures, rows, rows_rate if rows else rate,
                                          n_samples=n_samples, current_limit=v['current_limit'])
        if abs(table.sample_rate_hz - rate) > 1e-9 * rate:
            table = table.resampled(rate)
        table.check_compatible(n_samples, rate)
        return table

    def trial_callback(self, msg):
        """Learn from one trial record; push and save the table if it changed."""
        if not self.get_parameter('learning_enabled').value:
            self.ignored += 1
            self.get_logger().debug('trial record ignored: learning_enabled is false')
            return
        try:
            record = _messages.unpack_trial(msg)
            if self.learner is None:
                v = self.values
                table = self._initial_table(record.error.size, record.sample_rate_hz)
                ilc = IlcUpdate(record.sample_rate_hz, self.gains, q_cutoff_hz=v['q_cutoff_hz'],
                                learning_gain=v['learning_gain'])
                self.learner = TableLearner(table, ilc, v['tolerance_pa'], v['convergence_tol'],
                                            v['patience'], v['rollback_margin'])
            before = self.learner.table
            outcome = self.learner.learn(record)
        except (ValveConfigError, RuntimeError, KeyError) as exc:
            self.get_logger().error(f'trial record not learned: {exc}')
            return
        log = self.get_logger()
        text = (f'trial {record.trial_id} at {record.dp_init_pa * 1e-6:.4f} MPa, RMSE '
                f'{outcome.rmse_mm:.4f} mm: {outcome.action}: {outcome.message}')
        if outcome.action == 'rejected':
            log.warn('refused ' + text)
        elif outcome.action == 'rolled_back':
            log.warn(text)
        else:
            log.info(text)
        if self.learner.table is not before:
            self._publish_table(self.learner.table)
        # Recorded last, so that an observer who sees this outcome also sees its push in
        # ``pushed`` (an executor thread may run this while another thread reads both).
        self.outcomes.append(outcome)

    def _publish_table(self, table):
        parameters = _messages.table_parameters(table_to_parameters(table))
        self._own_change = True
        try:
            self.set_parameters(parameters)
        finally:
            self._own_change = False
        if self._controller.services_are_ready():
            self.pushed += 1
            self._controller.set_parameters_atomically(parameters, self._pushed_callback)
        else:
            self.get_logger().warn(f'{self.values["controller_node"]} parameter services not '
                                   f'available: table not pushed (kept for the next one)')
        path = self.values['table_file']
        if path:
            try:
                write_table_file(path, table, self.values['controller_node'])
            except OSError as exc:  # keep learning; the last good file stays as it was
                self.save_failures += 1
                self.get_logger().error(f'table not saved to {path}: {exc} (the last good '
                                        f'file is unchanged)')

    def _pushed_callback(self, future):
        result = future.result()
        if result is None:
            self.get_logger().error(f'table push failed: {future.exception()}')
        elif result.result.successful:
            self.accepted += 1
        else:
            self.get_logger().error(f'controller refused the table: {result.result.reason}')


USAGE = ('usage: ilc [--ros-args --params-file config/ilc.yaml -p name:=value ...]')


def main(args=None):
    """Run the ilc node (``--ros-args --params-file config/ilc.yaml``)."""
    return run_node(Ilc, args, USAGE, 'ilc')


if __name__ == '__main__':
    sys.exit(main())
