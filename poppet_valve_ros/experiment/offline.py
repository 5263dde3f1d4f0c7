"""
The paper's experiment offline: simulated valve and control loop in one Python loop.

One continuous bench session per seed, as on a real bench: the supply is raised to
each table pressure in turn and the table is learned there trial by trial (the first
trial of each pressure runs with the table as learned so far, which is zero for a new
row: feedback only), then every condition of Tables II and III (and any extra
pressures) is evaluated as the mean RMSE of ``eval_trials`` trials. No ROS, no CAN.
"""

from dataclasses import dataclass, field
import math

import numpy as np

from poppet_valve_ros.controllers.control_loop import ControlLoop, Phase
from poppet_valve_ros.controllers.ilc import IlcUpdate
from poppet_valve_ros.controllers.lookup_table import LookupTable
from poppet_valve_ros.controllers.pid import PidGains
from poppet_valve_ros.controllers.table_learning import TableLearner
from poppet_valve_ros.errors import ValveConfigError, ValveTimeoutError
from poppet_valve_ros.experiment.paper import (
    eval_conditions, PAPER_CONDITIONS, TABLE_PRESSURES_MPA)
from poppet_valve_ros.references import paper_reference
from poppet_valve_ros.valve_model.params import ValveParams
from poppet_valve_ros.valve_model.valve import SimulatedValve

MPA = 1.0e6


@dataclass(frozen=True)
class ExperimentConfig:
    """
    Settings of a reproduction run.

    Attributes
    ----------
    table_pressures_mpa : tuple of float
        Pressures learned [MPa].
    iterations : int
        ILC updates per pressure (the first trial is feedback only).
    eval_trials : int
        Trials averaged per evaluated condition.
    eval_pressures_mpa : tuple of float
        Extra evaluation pressures [MPa].
    seed : int
        Seed of the simulated valve.
    sample_rate_hz : float
        Control rate [Hz].
    learning_gain : float
        ILC learning gain (see :class:`~poppet_valve_ros.controllers.ilc.IlcUpdate`).
    supply_tolerance_pa : float
        The supply counts as settled within this of its setpoint [Pa].
    supply_settle_time : float
        ... for this long [s].
    max_wait : float
        Longest wait for the supply or a trial start [s] before giving up.

    """

    table_pressures_mpa: tuple = TABLE_PRESSURES_MPA
    iterations: int = 8
    eval_trials: int = 3
    eval_pressures_mpa: tuple = ()
    seed: int = 1
    sample_rate_hz: float = 16_000.0
    learning_gain: float = 1.0
    supply_tolerance_pa: float = 1_500.0
    supply_settle_time: float = 0.3
    max_wait: float = 20.0
    params: ValveParams = field(default_factory=ValveParams)

    def __post_init__(self):
        if self.iterations < 0 or self.eval_trials < 1:
            raise ValveConfigError(f'iterations must be >= 0 and eval_trials >= 1, got '
                                   f'{self.iterations} and {self.eval_trials}')
        for p in tuple(self.table_pressures_mpa) + tuple(self.eval_pressures_mpa):
            if not (math.isfinite(p) and 0.0 <= p <= 0.6):
                raise ValveConfigError(f'pressures must be within [0, 0.6] MPa, got {p!r}')


class OfflineBench:
    """
    A simulated valve and the control loop stepped together, sample by sample.

    Parameters
    ----------
    config : ExperimentConfig
        Run settings.

    """

    def __init__(self, config):
        self.config = config
        rate = config.sample_rate_hz
        self.reference = paper_reference(rate)
        self.valve = SimulatedValve(config.params, rate, seed=config.seed)
        self.valve.reset(supply_gauge_pa=0.0, position_m=self.reference.start)
        self.loop = ControlLoop(self.reference, gains=PidGains(),
                                current_limit=config.params.poppet.current_limit,
                                ambient_pressure_pa=config.params.supply.ambient_pressure)
        self.loop.enable()
        self._m = self.valve.step(0.0)
        #: True mass flow through the valve during the last trial [kg/s].
        self.last_mass_flow = np.zeros(0)

    def _step(self):
        m = self._m
        self._m = self.valve.step(self.loop.step(m.position_m, m.upstream_pressure_pa))
        return self._m

    def set_supply(self, dp_pa):
        """
        Set the regulator to ``dp_pa`` gauge [Pa] and hold until the tank settled.

        Raises
        ------
        ValveTimeoutError
            When the supply does not settle within ``max_wait``.

        """
        cfg = self.config
        self.valve.set_supply_setpoint(dp_pa)
        ambient = cfg.params.supply.ambient_pressure
        need = int(cfg.supply_settle_time * cfg.sample_rate_hz)
        ok = 0
        for _ in range(int(cfg.max_wait * cfg.sample_rate_hz)):
            m = self._step()
            ok = ok + 1 if abs(m.supply_pressure_pa - ambient - dp_pa) < cfg.supply_tolerance_pa \
                else 0
            if ok >= need:
                return
        raise ValveTimeoutError(f'supply did not settle at {dp_pa:.0f} Pa in {cfg.max_wait} s')

    def run_trial(self, table=None, feedforward=None):
        """
        Run one trial and return its :class:`TrialRecord`.

        Parameters
        ----------
        table : LookupTable, optional
            Table interpolated at the trial's measured ``dP_init``.
        feedforward : callable, optional
            ``f(dp_init_pa) -> row`` overriding the table (fixed rows, no FF).

        Raises
        ------
        ValveTimeoutError
            When the hold does not settle or the trial does not finish in ``max_wait``.

        """
        loop = self.loop
        loop.set_table(table)
        loop.feedforward_override = feedforward
        loop.request_trial()
        flow = np.empty(len(self.reference))
        for _ in range(int(self.config.max_wait * self.config.sample_rate_hz)):
            k = loop._k if loop.phase is Phase.TRIAL else -1
            self._step()
            if k >= 0:
                flow[k] = self.valve.mass_flow_kg_s
            done = loop.pop_completed()
            if done:
                self.last_mass_flow = flow
                return done[0]
        raise ValveTimeoutError('no trial finished: the hold never settled')


def learn_table(bench, config, progress=None):
    """
    Learn the table at every configured pressure on ``bench``.

    Returns
    -------
    learner : TableLearner
        Holds the learned ``table`` and each row's history.
    curves : dict
        ``'0.250' -> [rmse_mm, ...]``: the RMSE of every trial at that pressure [mm],
        the first being feedback only.
    records : dict
        ``'0.250' -> [TrialRecord, ...]``.

    """
    rate = config.sample_rate_hz
    n = len(bench.reference)
    pressures = [p * MPA for p in config.table_pressures_mpa]
    table = LookupTable(pressures, np.zeros((len(pressures), n)), rate,
                        current_limit=config.params.poppet.current_limit)
    ilc = IlcUpdate(rate, learning_gain=config.learning_gain)
    # Patience longer than the run: learning is stopped by the iteration count here,
    # so the curve shows the whole learning behaviour.
    learner = TableLearner(table, ilc, patience=config.iterations + 1)
    curves, records = {}, {}
    for p_mpa, p in zip(config.table_pressures_mpa, pressures):
        bench.set_supply(p)
        key = f'{p_mpa:.3f}'
        curves[key], records[key] = [], []
        for j in range(config.iterations + 1):
            record = bench.run_trial(table=learner.table)
            outcome = learner.learn(record) if j < config.iterations else None
            curves[key].append(record.rmse_mm)
            records[key].append(record)
            if progress:
                progress(f'learn {key} MPa', j, record.rmse_mm, outcome)
    return learner, curves, records


def _feedforward_for(ff, table):
    if ff == 'none':
        zero = np.zeros(table.n_samples)
        return lambda dp: zero
    if ff == 'ilc_no_air':
        row = table.interpolate(0.0)
        return lambda dp: row
    if ff.startswith('row_'):
        row = table.interpolate(float(ff[4:]) * MPA)
        return lambda dp: row
    if ff in ('table', 'interpolated'):
        return None
    raise ValveConfigError(f'unknown feedforward {ff!r}')


def evaluate(bench, table, conditions, config, progress=None):
    """Evaluate ``conditions`` with ``table``; returns result rows and example records."""
    rows, examples = [], {}
    by_pressure = {}
    for c in conditions:
        by_pressure.setdefault(c.dp_init_mpa, []).append(c)
    for p_mpa in sorted(by_pressure):
        bench.set_supply(p_mpa * MPA)
        for c in by_pressure[p_mpa]:
            ff = _feedforward_for(c.ff, table)
            rmses = []
            for _ in range(config.eval_trials):
                record = bench.run_trial(table=table, feedforward=ff)
                rmses.append(record.rmse_mm)
            examples[(p_mpa, c.ff)] = (record, bench.last_mass_flow.copy())
            rows.append({'table': c.table, 'dp_init_mpa': c.dp_init_mpa, 'ff': c.ff,
                         'case': c.case, 'rmse_mm': float(np.mean(rmses)),
                         'rmse_trials_mm': [float(x) for x in rmses],
                         'paper_rmse_mm': c.paper_rmse_mm})
            if progress:
                progress(f'eval {p_mpa:.3f} MPa {c.ff}', 0, rows[-1]['rmse_mm'], None)
    return rows, examples


def run_offline(config=ExperimentConfig(), progress=None):
    """
    Run the whole reproduction offline.

    Returns
    -------
    dict
        ``results`` (the ``results.json`` content), plus ``table`` (LookupTable),
        ``examples`` and ``learning_records`` for the figures.

    """
    bench = OfflineBench(config)
    learner, curves, records = learn_table(bench, config, progress)
    conditions = PAPER_CONDITIONS + eval_conditions(config.eval_pressures_mpa)
    rows, examples = evaluate(bench, learner.table, conditions, config, progress)
    results = {'sample_rate_hz': config.sample_rate_hz, 'seed': config.seed,
               'iterations': config.iterations, 'eval_trials': config.eval_trials,
               'rows': rows, 'learning': curves}
    return {'results': results, 'table': learner.table, 'examples': examples,
            'learning_records': records}
