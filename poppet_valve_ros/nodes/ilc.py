"""
``ilc``: learns the lookup table from the controller's trial records.

Each ``controller/trial`` record goes to
:meth:`~poppet_valve_ros.controllers.table_learning.TableLearner.learn` (eq. 5 on the row
of the trial's pressure):

- a trial farther than ``tolerance_pa`` from every table pressure is ``out_of_table`` and
  not learned from: it belongs to no row, the interpolation of eq. (6) serves it; once
  ``grow_after`` trials in a row came near one such pressure (beyond the table's ends, or in
  a gap), a row is added there, seeded by extrapolation of the end rows (eq. 6 in a gap),
  and learned from the next trial on, up to ``max_rows`` rows (``grow_after`` 0: never);
- a trial that saw a fault (lost sample, late command, disable...) is refused, and the
  log says why (the reasons travel in the record);
- a converged row is frozen at its best feedforward and no longer updated;
- an update that made the row worse by more than ``rollback_margin`` is rolled back.

The generalising feedforward (:mod:`~poppet_valve_ros.controllers.basis_feedforward`,
``general_feedforward``): at each row, the weights fitted from the best trial of the
table's reference there (no extra trial), pushed to the controller's ``general.*`` with
the table; a trial of another reference (the controller's ``reference.*`` changed, its
``feedforward`` ``general``) is not learned into the table but joins the fit of its row:
the weights fit the newest trial of every reference run there at once (the table's
reference: its best)
(:class:`~poppet_valve_ros.controllers.basis_feedforward.BasisLearning`), and move
``general_learning_gain`` of the way to that fit (basis-function ILC over references).

Rows of a reference's own (``profile_rows`` true): a trial of another reference (run, as
above, with the controller's ``feedforward`` ``general``) is not fitted into the
generalising feedforward but learned, by eq. (5), into rows of that reference's own (one
:class:`TableLearner` per reference name, zero rows at the table's pressures above 0 at
first: a mass flow needs a pressure difference) from the part those rows added to its
feedforward (the record's ``profile_part``; none: zeros). They take what the basis cannot
express on that one reference (on a mass-flow profile, the poppet pushed by the supply
line's ringing), are pushed as the controller's ``profile_rows.*`` (which adds them in
that reference's trials with feedforward ``general``) and saved in the table file, at
most ``max_profiles`` references.

The learning filter L of eq. (10) holds the controller's PID ``C_FB``: it is built from the
gains each trial record carries (the gains that trial ran with), so a controller retuned
at run time is learned for with its new gains from its next trial on; one law is built per
(rate, gains) and kept.

Whenever the table changed, the node sets it on itself (``table.*`` parameters), pushes it
to the controller with one atomic ``set_parameters_atomically`` call through its
parameter service (asynchronous: the executor never blocks) and saves it atomically as a
``'/<namespace>/<controller_node>': ros__parameters:`` file (``table_file``) that
``controller --ros-args --params-file`` loads: keyed by the controller's fully qualified
name, so a controller in a namespace (several valves on one bus) finds its table too.
Topics and parameters: ``doc/nodes.md``.
"""

import dataclasses
import inspect
import os
import sys

import numpy as np

from poppet_valve_ros.controllers.basis_feedforward import BasisFit
from poppet_valve_ros.controllers.basis_feedforward import BasisLearning
from poppet_valve_ros.controllers.basis_feedforward import ProcessSensitivity
from poppet_valve_ros.controllers.basis_feedforward import ReferenceBasis
from poppet_valve_ros.controllers.control_loop import ControlLoop
from poppet_valve_ros.controllers.ilc import IlcUpdate
from poppet_valve_ros.controllers.lookup_table import LookupTable
from poppet_valve_ros.controllers.lookup_table import PAPER_PRESSURES_PA
from poppet_valve_ros.controllers.table_file import general_to_parameters
from poppet_valve_ros.controllers.table_file import profile_rows_to_parameters
from poppet_valve_ros.controllers.table_file import read_profile_rows
from poppet_valve_ros.controllers.table_file import read_table_file
from poppet_valve_ros.controllers.table_file import table_from_parameters
from poppet_valve_ros.controllers.table_file import table_to_parameters
from poppet_valve_ros.controllers.table_file import write_table_file
from poppet_valve_ros.controllers.table_learning import LearnOutcome
from poppet_valve_ros.controllers.table_learning import TableLearner
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.nodes import _messages
from poppet_valve_ros.nodes._runner import build_or_destroy
from poppet_valve_ros.nodes._runner import run_node
from poppet_valve_ros.nodes.parameters import Param
from poppet_valve_ros.nodes.parameters import ParameterSpec
from rclpy.node import Node
from rclpy.parameter_client import AsyncParameterClient
from std_msgs.msg import Float64MultiArray

# Defaults are the core's, so the node learns as the offline reproduction does.
_ILC = {k: p.default for k, p in inspect.signature(IlcUpdate).parameters.items()}
_LEARNER = {k: p.default for k, p in inspect.signature(TableLearner).parameters.items()}
_LOOP = {k: p.default for k, p in inspect.signature(ControlLoop).parameters.items()}
#: The parameters (doc/nodes.md; ``PARAMETERS.markdown_table()``). No PID gains: L of
#: eq. (10) is built from the gains each trial record carries (the controller's).
PARAMETERS = ParameterSpec([
    Param('tolerance_pa', 'double', float(_LEARNER['tolerance_pa']), 'largest |dP_init - '
          'row pressure| of a trial learned into that row', 'Pa', (0.0, 1.0e7)),
    Param('convergence_tol', 'double', float(_LEARNER['convergence_tol']), 'relative '
          'improvement of the best RMSE under which a row is converged', range=(0.0, 0.999)),
    Param('patience', 'int', int(_LEARNER['patience']), 'trials over which convergence is '
          'judged', range=(1, 1_000_000)),
    Param('rollback_margin', 'double', float(_LEARNER['rollback_margin']), 'relative RMSE '
          'increase over the best that rolls a row back', range=(1.0e-6, 1.0e3)),
    Param('grow_after', 'int', 2, 'trials in a row near one pressure no row covers that add '
          'a row there (seeded by extrapolation); 0: the table never grows', range=(0, 1000)),
    Param('max_rows', 'int', int(_LEARNER['max_rows']), 'most rows the table grows to',
          range=(1, 64)),
    Param('general_feedforward', 'bool', True, 'fit the generalising feedforward at each '
          "row and push it to the controller's general.* (false: table only)"),
    Param('general_learning_gain', 'double', 1.0, 'share of the way to the joint fit of '
          'the trials of every reference run at a row that a trial of another reference '
          'moves its weights (1: the fit; basis-function ILC)',
          range=(1.0e-3, 1.0)),
    Param('profile_rows', 'bool', False, 'trials of a reference other than the table\'s '
          'learn rows of that reference\'s own (pushed as the controller\'s profile_rows.*) '
          'instead of refining the generalising feedforward', runtime=True),
    Param('max_profiles', 'int', 8, 'most references with rows of their own',
          range=(1, 64)),
    Param('learning_gain', 'double', float(_ILC['learning_gain']), 'scale of L e in eq. (5), '
          'within (0, 2); 1 is the paper\'s law', range=(1.0e-6, 1.999)),
    Param('q_cutoff_hz', 'double', float(_ILC['q_cutoff_hz']), 'cut-off of the robustness '
          'filter Q, eq. (9)', 'Hz', (1.0, 1.0e5)),
    Param('current_limit', 'double', float(_LOOP['current_limit']), 'largest |feedforward| '
          'a learned row may hold (the controller\'s current_limit)', 'A', (1.0e-3, 100.0)),
    Param('table.pressures_pa', 'double_array', list(PAPER_PRESSURES_PA), 'row pressures '
          'dP_init, >= 0 and strictly increasing', 'Pa', runtime=True),
    Param('table.rows', 'double_array', [], 'rows, row-major; [] means all-zero rows of the '
          'first trial\'s length (or the table_file when it exists)', 'A', runtime=True),
    Param('table.sample_rate_hz', 'double', 16_000.0, 'rate of the rows', 'Hz', (1.0, 1.0e6),
          runtime=True),
    Param('table_file', 'string', '', "learned table file (controller parameter form); '' = "
          'not saved'),
    Param('controller_node', 'string', 'controller', 'controller node whose parameters are '
          'set (its name, or /namespace/name)'),
    Param('learning_enabled', 'bool', True, 'learn from trial records; false: records are '
          'ignored (e.g. while a table is evaluated)', runtime=True),
])
#: Learning laws and weight fits kept, one per (rate, gains) (a controller retuned back
#: and forth).
LAW_CACHE_SIZE = 4


def _cached(cache, key, make):
    """Return ``cache[key]``, made by ``make()`` if missing; the oldest of LAW_CACHE_SIZE goes."""
    value = cache.get(key)
    if value is None:
        if len(cache) >= LAW_CACHE_SIZE:
            cache.pop(next(iter(cache)))
        value = cache[key] = make()
    return value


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
        # Unknown overrides and bad values raise here (ValveConfigError: exit status 1).
        self.values = PARAMETERS.declare(self)
        v = self.values
        self._check_table(v)        # raises ValveConfigError: a broken table fails at start
        self.learner = None
        #: (rate [Hz], PidGains) -> IlcUpdate: L of eq. (10) for the gains of the records.
        self.laws = {}
        #: LearnOutcome of every record, in order (tests read it).
        self.outcomes = []
        #: Tables pushed to the controller, and accepted by it.
        self.pushed = self.accepted = 0
        #: Records ignored while ``learning_enabled`` was false.
        self.ignored = 0
        #: Table saves that failed (the table stays in memory and on the controller).
        self.save_failures = 0
        #: Name of the reference the table learns (the first record's).
        self.table_reference = None
        #: Generalising feedforward: the rows' fits to one trial of every reference run
        #: there (BasisLearning of the last record's rate and gains, None before the first),
        #: and the BasisFeedforward made of them (None before the first fit).
        self.general_learning = None
        self._general_key = None            # (rate [Hz], PidGains) of general_learning
        self.general = None
        #: (rate [Hz], PidGains) -> BasisFit (J of eq. 7, 8 with those gains).
        self.fits = {}
        #: Rows of references' own: reference name -> TableLearner (``profile_rows``).
        self.profile_learners = {}
        self._own_change = False
        PARAMETERS.attach(self, self.values, check=self._parameters_callback)
        self._controller = AsyncParameterClient(self, v['controller_node'])
        #: Key of the controller in the table file: its fully qualified name.
        name = v['controller_node']
        self.table_key = name if name.startswith('/') else \
            self.get_namespace().rstrip('/') + '/' + name
        self.create_subscription(Float64MultiArray, 'controller/trial', self.trial_callback,
                                 qos_depth)
        # The first log call of a process costs ~100 ms (_logging): paid here, at start.
        self.get_logger().info(f'learning the table of {v["controller_node"]} '
                               f'({len(v["table.pressures_pa"])} rows)')

    def _file_key(self, path):
        """Return the key of the table in a file: the fully qualified name, or the bare one."""
        import yaml
        try:
            with open(path, encoding='utf-8') as stream:
                content = yaml.safe_load(stream)
        except (OSError, yaml.YAMLError):
            return self.table_key   # read_table_file says what is wrong with it
        bare = self.values['controller_node']
        if isinstance(content, dict) and self.table_key not in content and bare in content:
            return bare         # a file written under the relative name
        return self.table_key

    @staticmethod
    def _check_table(v):
        """Raise ValveConfigError if the ``table.*`` values do not make a table."""
        rows, pressures = v['table.rows'], v['table.pressures_pa']
        n = len(rows) // len(pressures) if rows and pressures else 1
        table_from_parameters(pressures, rows, v['table.sample_rate_hz'], n_samples=n,
                              current_limit=v['current_limit'])

    def _parameters_callback(self, values, names):
        """Return why a table change is refused (broken, or by hand while learning), or None."""
        if not any(name.startswith('table.') for name in names) or self._own_change:
            return None
        if self.learner is not None:
            return ('the table is being learned: it is set by this node only (start the node '
                    'with table.* or table_file to begin from another table)')
        try:
            self._check_table(values)
        except ValveConfigError as exc:
            return str(exc)
        return None

    def law(self, sample_rate_hz, gains):
        """
        Return the ILC update (L of eq. 10, Q of eq. 9) for a rate and controller gains.

        Built once per (rate, gains) and kept: a record with the gains of the last one
        costs a dictionary look-up.
        """
        v = self.values
        return _cached(self.laws, (float(sample_rate_hz), gains), lambda: IlcUpdate(
            sample_rate_hz, gains, q_cutoff_hz=v['q_cutoff_hz'],
            learning_gain=v['learning_gain']))

    def _initial_table(self, n_samples, rate):
        v, path = self.values, self.values['table_file']
        pressures, rows, rows_rate = v['table.pressures_pa'], v['table.rows'], \
            v['table.sample_rate_hz']
        table = None
        if not rows and path and os.path.exists(path):
            table = read_table_file(path, self._file_key(path), v['current_limit'])
            self.get_logger().info(f'resuming from the learned table {path}')
        if table is None:
            table = table_from_parameters(pressures, rows, rows_rate if rows else rate,
                                          n_samples=n_samples, current_limit=v['current_limit'])
        if abs(table.sample_rate_hz - rate) > 1e-9 * rate:
            table = table.resampled(rate)
        table.check_compatible(n_samples, rate)
        return table

    def _initial_profiles(self, rate):
        """
        Return the rows of references' own in the table file (``name -> LookupTable``).

        Empty without a file to resume from (or with ``table.rows`` given); broken rows raise
        ValveConfigError, so that nothing is learned (and the file not overwritten) until
        they are mended.
        """
        v, path = self.values, self.values['table_file']
        if v['table.rows'] or not path or not os.path.exists(path):
            return {}
        rows = read_profile_rows(path, self._file_key(path), rate, v['current_limit'])
        if rows:
            self.get_logger().info(f'resuming the rows of {len(rows)} references of their '
                                   f'own from {path}')
        return rows

    def _profile_learner(self, table, law):
        v = self.values
        return TableLearner(table, law, v['tolerance_pa'], v['convergence_tol'],
                            v['patience'], v['rollback_margin'], 0, v['max_rows'])

    def trial_callback(self, msg):
        """Learn from one trial record; push and save the table if it changed."""
        if not self.get_parameter('learning_enabled').value:
            self.ignored += 1
            self.get_logger().debug('trial record ignored: learning_enabled is false')
            return
        try:
            record = _messages.unpack_trial(msg)
            law = self.law(record.sample_rate_hz, record.gains)
            if self.learner is None:
                v = self.values
                table = self._initial_table(record.error.size, record.sample_rate_hz)
                profiles = self._initial_profiles(record.sample_rate_hz)
                self.profile_learners = {name: self._profile_learner(rows, law)
                                         for name, rows in profiles.items()}
                self.learner = TableLearner(table, law, v['tolerance_pa'], v['convergence_tol'],
                                            v['patience'], v['rollback_margin'],
                                            v['grow_after'], v['max_rows'])
                self.table_reference = record.reference_name
            elif self.learner.ilc is not law:
                self.learner.ilc = law      # the controller was retuned: L of its new gains
                self.get_logger().info(f'trial {record.trial_id}: learning filter L of the '
                                       f'controller gains {record.gains}')
            before, general_before = self.learner.table, self.general
            profiles_before = self._profile_tables()
            if record.reference_name != self.table_reference and self.values['profile_rows']:
                outcome = self._learn_profile(record, law)
            elif record.reference_name != self.table_reference:
                outcome = self._refine_general(record)
            else:
                outcome = self.learner.learn(record)
                self._fit_general(record, outcome)
        except (ValveConfigError, RuntimeError, KeyError) as exc:
            self.get_logger().error(f'trial record not learned: {exc}')
            return
        log = self.get_logger()
        text = (f'trial {record.trial_id} at {record.dp_init_pa * 1e-6:.4f} MPa, RMSE '
                f'{outcome.rmse_mm:.4f} mm: {outcome.action}: {outcome.message}')
        if outcome.action == 'rejected':
            log.warn('refused ' + text)
        elif outcome.action == 'grown':
            log.warn(text + (f' (saved to {self.values["table_file"]})'
                             if self.values['table_file'] else ''))
        elif outcome.action == 'rolled_back':
            log.warn(text)
        else:
            log.info(text)
        profiles_changed = self._profile_tables() != profiles_before
        if self.learner.table is not before or self.general is not general_before:
            self._publish_table(self.learner.table, self.general is not general_before,
                                profiles_changed)
        elif profiles_changed:
            self._publish_table(self.learner.table, table_changed=False, profiles_changed=True)
        # Recorded last, so that an observer who sees this outcome also sees its push in
        # ``pushed`` (an executor thread may run this while another thread reads both).
        self.outcomes.append(outcome)

    # -- the generalising feedforward ----------------------------------------------------

    def _fitter(self, record):
        """Return the weight fit of the record's rate and gains (kept as :meth:`law`)."""
        rate = float(record.sample_rate_hz)
        return _cached(self.fits, (rate, record.gains), lambda: BasisFit(
            ReferenceBasis(rate), ProcessSensitivity(rate, record.gains)))

    def _general_learning(self, record):
        """Return the rows' fits for the record's rate and gains (new ones: start again)."""
        key = (float(record.sample_rate_hz), record.gains)
        learning = self.general_learning
        if learning is None or self._general_key != key:
            # By rate and gains, not by the fit object: the fit cache may have evicted and
            # rebuilt the same fit, which must not throw the fitted rows away.
            if learning is not None and learning.pressures_pa:
                self.get_logger().warn(
                    f'trial {record.trial_id}: the controller runs other gains or another '
                    'rate: the generalising feedforward is fitted again from the trials to '
                    'come (the controller keeps the weights it has until then)')
            learning = self.general_learning = BasisLearning(self._fitter(record),
                                                             self.values['current_limit'])
            self._general_key = key
        return learning

    def _fit_general(self, record, outcome):
        """Fit the weights of the trial's row from its best trial of the table's reference."""
        if not self.values['general_feedforward'] or outcome.row_index is None \
                or not record.is_valid or not np.all(np.isfinite(record.reference)):
            return
        pressure = float(self.learner.table.pressures_pa[outcome.row_index])
        learning = self._general_learning(record)
        if learning.observe(pressure, record.reference_name, record.reference,
                            record.feedforward, record.error, record.rmse_mm, keep_best=True):
            self.general = learning.feedforward()

    def _refine_general(self, record):
        """Take a trial of another reference into the fit of its row (no table update)."""
        rmse = record.rmse_mm
        other = (f'a trial of reference {record.reference_name}; the table learns '
                 f'{self.table_reference}')
        if not record.is_valid:
            return LearnOutcome('rejected', None, rmse,
                                'trial saw a fault: ' + '; '.join(record.faults))
        if not self.values['general_feedforward'] or not np.all(np.isfinite(record.reference)):
            return LearnOutcome('rejected', None, rmse, other + ': not learned')
        learning = self._general_learning(record)
        pressures = learning.pressures_pa
        if not pressures:
            return LearnOutcome('rejected', None, rmse, other + ': not learned (no row fitted '
                                'with these gains yet)')
        nearest = min(pressures, key=lambda p: abs(p - record.dp_init_pa))
        if abs(nearest - record.dp_init_pa) > self.values['tolerance_pa']:
            return LearnOutcome('out_of_table', None, rmse, other + f': dP_init '
                                f'{record.dp_init_pa:.0f} Pa is farther than '
                                f'{self.values["tolerance_pa"]:.0f} Pa from every row of '
                                'the generalising feedforward')
        learning.observe(nearest, record.reference_name, record.reference, record.feedforward,
                         record.error, rmse, gain=self.values['general_learning_gain'])
        self.general = learning.feedforward()
        return LearnOutcome('general_updated', pressures.index(nearest), rmse, other + ': the '
                            f'generalising feedforward at {nearest:.0f} Pa refined (fitted to '
                            f'{len(learning.references_at(nearest))} references)')

    # -- rows of references' own ---------------------------------------------------------

    def _profile_tables(self):
        """Return ``name -> LookupTable`` of the rows of references' own (in learning order)."""
        return {name: learner.table for name, learner in self.profile_learners.items()}

    def _learn_profile(self, record, law):
        """Learn a trial of another reference into rows of its own (eq. 5 on their part)."""
        name, rmse = record.reference_name, record.rmse_mm
        if not record.is_valid:
            return LearnOutcome('rejected', None, rmse,
                                'trial saw a fault: ' + '; '.join(record.faults))
        learner = self.profile_learners.get(name)
        if learner is None:
            if len(self.profile_learners) >= self.values['max_profiles']:
                return LearnOutcome('rejected', None, rmse, f'a trial of reference {name}: '
                                    f'max_profiles = {self.values["max_profiles"]} references '
                                    'have rows of their own already: not learned')
            shared = next(iter(self.profile_learners.values()), None)
            pressures = shared.table.pressures_pa if shared is not None else [
                p for p in self.learner.table.pressures_pa if p > 0.0]
            if len(pressures) == 0:
                return LearnOutcome('rejected', None, rmse, f'a trial of reference {name}: '
                                    'the table has no pressure above 0 for its own rows')
            learner = self._profile_learner(LookupTable.zeros(
                pressures, record.error.size, record.sample_rate_hz,
                current_limit=self.values['current_limit']), law)
            self.profile_learners[name] = learner
            self.get_logger().info(f'reference {name}: rows of its own at '
                                   f'{len(pressures)} pressures')
        rate = learner.table.sample_rate_hz
        if abs(rate - record.sample_rate_hz) > 1e-9 * rate:
            return LearnOutcome('rejected', None, rmse, f'a trial of reference {name} at '
                                f'{record.sample_rate_hz} Hz; its rows are at {rate} Hz')
        part = record.profile_part if record.profile_part is not None \
            else np.zeros(record.error.size)          # the controller added none
        learner.ilc = law
        outcome = learner.learn(dataclasses.replace(record, feedforward=part))
        return dataclasses.replace(outcome, message=f'rows of reference {name}: '
                                   + outcome.message)

    def _publish_table(self, table, general_changed=False, profiles_changed=False,
                       table_changed=True):
        parameters = []
        if table_changed:
            parameters = _messages.table_parameters(table_to_parameters(table))
            self._own_change = True
            try:
                self.set_parameters(parameters)
            finally:
                self._own_change = False
        if general_changed:
            parameters = parameters + _messages.table_parameters(
                general_to_parameters(self.general))
        if profiles_changed:
            parameters = parameters + _messages.table_parameters(
                profile_rows_to_parameters(self._profile_tables()))
        if self._controller.services_are_ready():
            self.pushed += 1
            self._controller.set_parameters_atomically(parameters, self._pushed_callback)
        else:
            self.get_logger().warn(f'{self.values["controller_node"]} parameter services not '
                                   f'available: table not pushed (kept for the next one)')
        path = self.values['table_file']
        if path:
            try:
                write_table_file(path, table, self.table_key, self.general,
                                 self._profile_tables())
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
