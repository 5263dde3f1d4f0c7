"""
Learning a lookup table trial by trial: which row, when to stop, when to roll back.

A trial updates the row whose pressure is within ``tolerance_pa`` of the trial's
initial pressure difference (eq. 5 applied to the feedforward the trial actually
used); a trial between table pressures (farther than the tolerance from every row) is
not learned from, since it belongs to no row: the interpolation of eq. (6) serves it.
A row stops learning once converged (its best RMSE improved by less than
``convergence_tol`` over the last ``patience`` trials) and is then frozen at its best
feedforward. A trial whose RMSE exceeds the row's best by more than
``rollback_margin`` rolls the row back to that best feedforward. Faulty trials are
refused. None of this knows ROS; the ilc node and the offline experiment use it.

The table grows where the valve is used (``grow_after`` > 0): once ``grow_after`` trials in
a row landed within ``tolerance_pa`` of one pressure that no row covers (beyond the table's
ends, where the end row is clamped, or in a gap wider than twice the tolerance), a row is
added at their mean ``dP_init``, seeded by eq. (6) between its neighbours or by linear
extrapolation of the two end rows beyond the table (clipped to the current limit), and is
learned from the next trial on (the trials that asked for it ran with another feedforward,
so none is learned into it). At most ``max_rows`` rows.
"""

from dataclasses import dataclass, field

import numpy as np

from poppet_valve_ros.errors import ValveConfigError


@dataclass
class RowState:
    """Learning state of one table row."""

    best_rmse_mm: float = float('inf')
    best_row: np.ndarray = None
    history_mm: list = field(default_factory=list)
    is_converged: bool = False
    updates: int = 0


@dataclass(frozen=True)
class LearnOutcome:
    """
    What one trial did to the table.

    Attributes
    ----------
    action : str
        ``'updated'``, ``'converged'`` (row frozen, not updated), ``'rolled_back'``,
        ``'rejected'`` (faulty trial or an update beyond the current limit),
        ``'out_of_table'`` or ``'grown'`` (a row was added: ``row_index``).
    row_index : int or None
        Row concerned.
    rmse_mm : float
        RMSE of the trial [mm].
    message : str
        Human-readable reason.

    """

    action: str
    row_index: object
    rmse_mm: float
    message: str


#: Most rows a table grows to, unless told otherwise.
DEFAULT_MAX_ROWS = 12


class TableLearner:
    """
    Apply the ILC update of eq. (5) to the rows of a :class:`LookupTable`.

    Parameters
    ----------
    table : LookupTable
        Initial table (e.g. zeros).
    ilc : IlcUpdate
        Update law at the table's rate.
    tolerance_pa : float
        Largest distance [Pa] between a trial's ``dP_init`` and a row's pressure.
    convergence_tol : float within [0, 1)
        Relative improvement of the best RMSE below which a row counts as converged.
    patience : int
        Trials over which that improvement is judged, >= 1.
    rollback_margin : float
        Relative RMSE increase over the best that triggers a roll-back, > 0.
    grow_after : int
        Trials in a row near one uncovered pressure that add a row there; 0: never.
    max_rows : int
        Largest number of rows the table grows to.

    """

    def __init__(self, table, ilc, tolerance_pa=12_500.0, convergence_tol=0.03, patience=4,
                 rollback_margin=0.5, grow_after=0, max_rows=DEFAULT_MAX_ROWS):
        if abs(ilc.sample_rate_hz - table.sample_rate_hz) > 1e-9 * table.sample_rate_hz:
            raise ValveConfigError(f'ILC rate {ilc.sample_rate_hz} Hz differs from the table '
                                   f'rate {table.sample_rate_hz} Hz')
        if not tolerance_pa >= 0.0:
            raise ValveConfigError(f'tolerance_pa must be >= 0 Pa, got {tolerance_pa!r}')
        if not 0.0 <= convergence_tol < 1.0:
            raise ValveConfigError(f'convergence_tol must be in [0, 1), got {convergence_tol!r}')
        if int(patience) < 1:
            raise ValveConfigError(f'patience must be >= 1, got {patience!r}')
        if not rollback_margin > 0.0:
            raise ValveConfigError(f'rollback_margin must be > 0, got {rollback_margin!r}')
        if int(grow_after) < 0 or int(max_rows) < 1:
            raise ValveConfigError(f'grow_after must be >= 0 and max_rows >= 1, got '
                                   f'{grow_after!r} and {max_rows!r}')
        self.table = table
        self.ilc = ilc
        self.tolerance_pa = float(tolerance_pa)
        self.convergence_tol = float(convergence_tol)
        self.patience = int(patience)
        self.rollback_margin = float(rollback_margin)
        self.grow_after = int(grow_after)
        self.max_rows = int(max_rows)
        self.rows = [RowState() for _ in table.pressures_pa]
        #: dP_init [Pa] of the last trials in a row near one uncovered pressure.
        self._uncovered = []

    def learn(self, record):
        """
        Learn from one :class:`~poppet_valve_ros.controllers.control_loop.TrialRecord`.

        Returns
        -------
        LearnOutcome
            The action taken; ``self.table`` holds the (possibly) new table.

        """
        rmse = record.rmse_mm
        if not record.is_valid:
            return LearnOutcome('rejected', None, rmse,
                                'trial saw a fault: ' + '; '.join(record.faults))
        idx = self.table.index_of(record.dp_init_pa, self.tolerance_pa)
        if idx is None:
            return self._out_of_table(record.dp_init_pa, rmse)
        self._uncovered = []
        ff = np.asarray(record.feedforward, dtype=float)
        if ff.size != self.table.n_samples:
            return LearnOutcome('rejected', idx, rmse, f'trial has {ff.size} samples, the '
                                f'table {self.table.n_samples}')
        state = self.rows[idx]
        state.history_mm.append(rmse)
        if state.is_converged:
            return LearnOutcome('converged', idx, rmse, 'row converged; not updated')
        if rmse > state.best_rmse_mm * (1.0 + self.rollback_margin):
            self.table = self.table.with_row(idx, state.best_row)
            return LearnOutcome('rolled_back', idx, rmse,
                                f'RMSE {rmse:.4f} mm is worse than the best '
                                f'{state.best_rmse_mm:.4f} mm by more than '
                                f'{self.rollback_margin:.0%}: row restored')
        if rmse < state.best_rmse_mm:
            state.best_rmse_mm = rmse
            state.best_row = ff.copy()
        recent = state.history_mm[-(self.patience + 1):]
        if (len(state.history_mm) > self.patience
                and min(recent[1:]) > recent[0] * (1.0 - self.convergence_tol)):
            state.is_converged = True
            self.table = self.table.with_row(idx, state.best_row)
            return LearnOutcome('converged', idx, rmse,
                                f'best RMSE {state.best_rmse_mm:.4f} mm; row frozen')
        new_row = self.ilc.update(ff, record.error)
        limit = self.table.current_limit
        if limit is not None and np.max(np.abs(new_row)) > limit:
            return LearnOutcome('rejected', idx, rmse, 'update exceeds the current limit')
        self.table = self.table.with_row(idx, new_row)
        state.updates += 1
        return LearnOutcome('updated', idx, rmse, f'row {idx} updated')

    def _out_of_table(self, dp_pa, rmse):
        """Count a trial no row covers toward a new row there (``grow_after``)."""
        reason = (f'dP_init {dp_pa:.0f} Pa is farther than {self.tolerance_pa:.0f} Pa from '
                  'every row')
        if not self.grow_after:
            return LearnOutcome('out_of_table', None, rmse, reason)
        if self._uncovered and abs(np.mean(self._uncovered) - dp_pa) > self.tolerance_pa:
            self._uncovered = []         # another pressure: count again
        self._uncovered.append(dp_pa)
        if len(self.table.pressures_pa) >= self.max_rows:
            return LearnOutcome('out_of_table', None, rmse, reason + f'; the table has '
                                f'max_rows = {self.max_rows} rows: no row added')
        if len(self._uncovered) < self.grow_after:
            return LearnOutcome('out_of_table', None, rmse, reason + f' ({len(self._uncovered)}'
                                f' of {self.grow_after} trials there before a row is added)')
        pressure = float(np.mean(self._uncovered))
        self._uncovered = []
        old = self.table
        self.table = old.with_pressure(pressure)
        idx = self.table.index_of(pressure)
        self.rows.insert(idx, RowState())
        p = old.pressures_pa
        if len(p) == 1:
            how = 'with the only row'
        elif p[0] < pressure < p[-1]:
            how = 'by eq. (6) between its neighbours'
        else:
            ends = (p[-2], p[-1]) if pressure > p[-1] else (p[0], p[1])
            how = 'by extrapolation of the rows at %.0f and %.0f Pa' % ends
        return LearnOutcome('grown', idx, rmse, f'row {idx} added at {pressure:.0f} Pa, '
                            f'seeded {how}; the table has {len(self.table.pressures_pa)} rows')
