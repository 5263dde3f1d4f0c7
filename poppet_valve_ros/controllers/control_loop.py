"""
The 2-DOF control loop of Fig. 5 with its trial manager.

``u = C_FB (y_ref - y) + f + dither`` every sample, where the feedforward ``f`` of a
trial is interpolated from the lookup table at the trial's initial pressure
difference. Phases: ``HOLD`` at the reference's start position (the upstream pressure
is averaged over the last ``pressure_window`` s), ``TRIAL`` along the reference,
``SETTLE`` back to the start (a minimum-jerk return while ``f`` fades linearly to 0),
then ``HOLD`` again. A trial starts at the first sample of a dither period, so that
every trial meets the dither at the same phase (a repeating disturbance, as the ILC
assumes). A new table takes effect at the start of the next trial, never
inside one. This class knows neither ROS nor CAN; the controller node and the offline
experiment both drive it.
"""

from dataclasses import dataclass, field
import enum
import math

import numpy as np

from poppet_valve_ros.controllers.dither import Dither
from poppet_valve_ros.controllers.lookup_table import LookupTable
from poppet_valve_ros.controllers.pid import PidController, PidGains
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.metrics import rmse_mm
from poppet_valve_ros.valve_model.pneumatics import P_ATM


class Phase(enum.Enum):
    """Phase of the trial manager."""

    DISABLED = 0
    HOLD = 1
    TRIAL = 2
    SETTLE = 3


@dataclass
class TrialRecord:
    """
    Everything the ILC needs from one trial (and what a plot needs).

    Attributes
    ----------
    trial_id : int
        Counter of trials started by this loop.
    dp_init_pa : float
        Initial pressure difference, mean upstream minus ambient [Pa].
    sample_rate_hz : float
        Sample rate of the arrays [Hz].
    reference_name : str
        Name of the reference followed.
    reference, position, error, feedforward, current : numpy.ndarray
        Per sample: ``y_ref`` [m], measured ``y`` [m], ``e = y_ref - y`` [m],
        feedforward ``f`` [A] (with the learned pressure part, ``learned_pressure_gain``;
        without the identified ``pressure_feedforward``) and total commanded current [A].
    upstream_pressure : numpy.ndarray
        Measured upstream absolute pressure [Pa] per sample.
    faults : list of str
        Why the trial must not be learned from (empty when valid).
    gains : PidGains
        Feedback gains of eq. (8) the trial ran with (they enter the ILC's L, eq. 10).
    mass_flow : numpy.ndarray or None
        The flow sensor's reading per sample [kg/s], NaN where none arrived (the sensor
        sends at its own, lower rate); None where no reading is kept.
    profile_part : numpy.ndarray or None
        The part of ``feedforward`` that rows of the reference's own added [A]
        (:attr:`ControlLoop.profile_rows`); None where the trial ran without them.

    """

    trial_id: int
    dp_init_pa: float
    sample_rate_hz: float
    reference_name: str
    reference: np.ndarray
    position: np.ndarray
    error: np.ndarray
    feedforward: np.ndarray
    current: np.ndarray
    upstream_pressure: np.ndarray
    faults: list = field(default_factory=list)
    gains: PidGains = PidGains()
    mass_flow: np.ndarray = None
    profile_part: np.ndarray = None

    @property
    def is_valid(self):
        """Tell whether the trial saw no fault."""
        return not self.faults

    @property
    def rmse_mm(self):
        """Return the RMSE of the position error [mm] (paper units); NaN if empty."""
        return rmse_mm(self.error) if self.error.size else float('nan')


class ControlLoop:
    """
    PID + interpolated feedforward + dither, with hold/trial/settle phases.

    Parameters
    ----------
    reference : poppet_valve_ros.references.Reference
        Trial reference; its rate is the loop rate.
    table : LookupTable, optional
        Feedforward table at the loop rate; ``None`` means no feedforward.
    gains : PidGains
        Feedback gains (eq. 8).
    current_limit : float
        Output limit [A].
    dither_amplitude : float
        400 Hz dither amplitude [A]; 0 disables it.
    dither_frequency_hz : float
        Dither frequency [Hz].
    hold_time : float
        Minimum hold before a trial [s].
    pressure_window : float
        Averaging window of the upstream pressure for ``dP_init`` [s], <= ``hold_time``.
    settle_time : float
        Return time after a trial [s].
    ambient_pressure_pa : float
        Downstream (atmospheric) pressure [Pa] subtracted to get ``dP_init``.
    hold_tolerance : float
        A trial starts only once ``|y_ref - y|`` stayed below this [m] over the whole
        pressure window, so every trial starts from the same steady state.

    """

    def __init__(self, reference, table=None, gains=PidGains(), current_limit=2.0,
                 dither_amplitude=0.04, dither_frequency_hz=400.0, hold_time=0.1,
                 pressure_window=0.05, settle_time=0.05, ambient_pressure_pa=P_ATM,
                 hold_tolerance=1.2e-5):
        rate = reference.sample_rate_hz
        for name, value in (('hold_time', hold_time), ('pressure_window', pressure_window),
                            ('settle_time', settle_time)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValveConfigError(f'{name} must be > 0 s, got {value!r}')
        if not (math.isfinite(hold_tolerance) and hold_tolerance > 0.0):
            raise ValveConfigError(f'hold_tolerance must be > 0 m, got {hold_tolerance!r}')
        if pressure_window > hold_time:
            raise ValveConfigError(f'pressure_window ({pressure_window} s) must not exceed '
                                   f'hold_time ({hold_time} s)')
        self.reference = reference
        self.sample_rate_hz = rate
        self.pid = PidController(gains, rate, current_limit)
        self.dither = Dither(dither_amplitude, dither_frequency_hz, rate)
        #: True: a trial starts at the first sample of a dither period (every trial meets the
        #: dither at the same phase); False: at any 16th sample of the hold, the phase
        #: wandering from trial to trial (what a study of its effect compares with).
        self.dither_synchronised = True
        #: True: once the flow sensor's readings (:meth:`record_flow`) come at a steady
        #: period that is a whole number of dither periods, a trial starts so that its first
        #: sample brings a reading, the dither's periods aligned to the readings: every trial
        #: meets the sensor's sampling at the same phase as it meets the dither (a 10 ms
        #: sensor samples an 8 ms rise once or not at all, so where its readings fall decided
        #: a trial's flow error by the readings). False, or no such readings: as above.
        self.readings_synchronised = True
        self._n = 0                     # samples stepped: the index of the next one
        self._reading_at = None         # sample of the newest reading
        self._reading_interval = 0      # samples between the last two readings
        self._reading_period = 0        # the readings' steady period [samples]; 0: none
        self.ambient_pressure_pa = float(ambient_pressure_pa)
        self._hold_ticks = max(1, int(round(hold_time * rate)))
        self._window = max(1, int(round(pressure_window * rate)))
        self._settle = max(1, int(round(settle_time * rate)))
        self._pressures = np.zeros(self._window)
        self._hold_errors = np.zeros(self._window)
        self.hold_tolerance = float(hold_tolerance)
        self._table = None
        self._pending_table = None
        self.feedforward_override = None
        #: Rows of the reference's own: None, or ``rows(dp_init_pa) -> row`` [A] added to the
        #: feedforward of a trial at its start (eq. 6 on a table learned for this one
        #: reference on top of the generalising feedforward). The record keeps the sum in
        #: ``feedforward`` and this part in ``profile_part``, so the rows learn from the
        #: part they added (eq. 5).
        self.profile_rows = None
        #: The part the rows added to the last trial's feedforward [A] (None: none).
        self.last_profile_part = None
        self._stiffness = None
        self._ks = None
        self._ks_hold = 0.0
        #: Pressure feedforward: None, or ``gain(positions_m, upstream_pressure_pa) -> [A/Pa]``,
        #: the holding current's sensitivity to the upstream pressure along the reference. A
        #: trial takes it at its start, at its dP_init, and adds ``gain_k (p_k - p_init)`` to
        #: its feedforward at every sample: the change of the air force the measured pressure
        #: makes (it sags and rings as the valve opens, Fig. 3 (b)) is met as it comes, not
        #: after it moved the poppet. The trial's record keeps the feedforward without it (the
        #: ILC learns the row, not this term).
        self.pressure_feedforward = None
        self._kp = None
        #: Learned pressure feedforward: None, or ``gain(dp_init_pa) -> [A/Pa]`` per sample
        #: (:meth:`~poppet_valve_ros.controllers.basis_feedforward.BasisFeedforward.
        #: pressure_gains_of`): like :attr:`pressure_feedforward` it adds ``gain_k (p_k -
        #: p_init)`` at every sample, but it is part of the learned feedforward, so the
        #: trial's record keeps it in its feedforward (the fit learns its gains).
        self.learned_pressure_gain = None
        self._kl = None
        #: Friction tracking: None, or a :class:`~poppet_valve_ros.controllers.
        #: friction_tracking.FrictionTracker` that the dither probes in every hold (the
        #: measured coil current handed to :meth:`step`); a trial with
        #: :attr:`friction_feedforward` on adds the change of the friction since the
        #: tracker's baseline along its reference. The trial's record keeps its feedforward
        #: without it (a row learns the baseline's friction; each trial meets its own).
        self.friction = None
        #: True: the next trials add the friction tracker's change (see :attr:`friction`).
        self.friction_feedforward = False
        self._kc = None
        self._probe_y = np.zeros(self._hold_ticks)      # the hold's last hold_time
        self._probe_i = np.zeros(self._hold_ticks)
        #: The trial's feedforward as recorded (with the learned term): None without one.
        self._rec_f = None
        self._p_init = 0.0
        #: The command of the hold and the settle: eq. (8), or with the hold's compensation.
        self._hold_command = self._command
        self.set_table(table)
        self._table = self._pending_table
        self.trial_id = 0
        self.completed = []
        self.auto_repeat = False
        self._requested = False
        self.phase = Phase.DISABLED
        self._k = 0
        #: Reference of the last sample [m] (what the controller publishes).
        self.last_reference_m = reference.start
        #: Feedforward of the last sample [A], without the dither.
        self.last_feedforward_a = 0.0

    # -- configuration (takes effect between trials) ---------------------------------

    @property
    def stiffness(self):
        """
        Return the stiffness compensation: ``gain(positions_m, upstream_pressure_pa) -> [A/m]``.

        Added to the proportional action of eq. (8) along the reference (``u = C_FB e + f +
        k_s e``, :mod:`~poppet_valve_ros.controllers.air_force`), or None (eq. (8) alone,
        the paper's loop). A trial takes it at its start, along its reference at its
        ``dP_init``; the hold (and the settle after a trial) at the start position, every
        256 ticks at the newest pressure.
        """
        return self._stiffness

    @stiffness.setter
    def stiffness(self, gain):
        self._stiffness = gain
        self._ks_hold = 0.0
        self._hold_command = self._command if gain is None else self._stiff_hold_command

    def set_table(self, table):
        """Queue a new table (or ``None``); it applies at the start of the next trial."""
        if table is not None:
            if not isinstance(table, LookupTable):
                raise ValveConfigError(f'table must be a LookupTable, got {type(table)!r}')
            table.check_compatible(len(self.reference), self.sample_rate_hz)
        self._pending_table = table

    def set_reference(self, reference):
        """
        Use ``reference`` from the next trial on.

        A trial under way keeps its own; the hold and the settle after a trial go to the
        new start (a trial starts only once the poppet held there, ``hold_tolerance``).

        Raises
        ------
        ValveConfigError
            A rate other than the loop's, or a next trial's table of another length.

        """
        if not math.isclose(reference.sample_rate_hz, self.sample_rate_hz, rel_tol=1e-9):
            raise ValveConfigError(f'reference rate {reference.sample_rate_hz} Hz differs '
                                   f'from the loop rate {self.sample_rate_hz} Hz')
        if self._pending_table is not None:     # the table the next trial takes
            self._pending_table.check_compatible(len(reference), self.sample_rate_hz)
        self.reference = reference

    @property
    def reading_period(self):
        """int: the flow sensor's readings' steady period [samples]; 0: none (yet)."""
        return self._reading_period

    @property
    def table(self):
        """Return the table in use (a queued one replaces it at the next trial)."""
        return self._table

    @property
    def trial_sample(self):
        """Return the index of the next trial sample, or -1 outside a trial."""
        return self._k if self.phase is Phase.TRIAL else -1

    @property
    def held_ticks(self):
        """Return the samples held since the hold began (0 outside the hold)."""
        return self._k if self.phase is Phase.HOLD else 0

    def hold_dp_init(self):
        """
        Return the ``dP_init`` a trial starting now would take [Pa], or None.

        The mean upstream pressure over the last ``pressure_window`` of the hold minus the
        ambient pressure, as at a trial's start; None before a whole window was held.
        """
        if self.phase is not Phase.HOLD or self._k < self._window:
            return None
        return self._window_dp()

    def _window_dp(self):
        return max(0.0, float(np.mean(self._pressures)) - self.ambient_pressure_pa)

    def request_trial(self):
        """Start a trial as soon as the hold has lasted ``hold_time``."""
        self._requested = True

    def cancel_request(self):
        """Withdraw a trial request that has not started (a running trial goes on)."""
        self._requested = False

    def enable(self, enabled=True):
        """
        Enable (start holding) or disable (zero current, trial aborted).

        Disabling also withdraws a trial requested and not started: enabled again, the
        loop holds until the next request.
        """
        if enabled and self.phase is Phase.DISABLED:
            self.pid.reset()
            self._enter_hold()
        elif not enabled:
            if self.phase is Phase.TRIAL:
                self.mark_fault('disabled during the trial')
                self._finish_trial(self._k)
            self._requested = False
            self.phase = Phase.DISABLED

    def record_flow(self, mass_flow_kg_s, steps_back=0):
        """
        Keep a reading of the flow sensor in the running trial's record; note its sample.

        ``steps_back`` 0: the reading is of the sample the next :meth:`step` takes; 1: of
        the sample the last one took. Outside a trial (or before its first sample) it is
        not kept, but its sample is noted in every phase: two equal intervals between
        readings make their period, which :attr:`readings_synchronised` starts trials on
        (a multiple of it between two readings, a lost one, keeps it; any other interval
        drops it until two agree again).
        """
        if self.phase is Phase.TRIAL:
            k = self._k - steps_back
            if 0 <= k < self._rec_q.size:
                self._rec_q[k] = mass_flow_kg_s
        at = self._n - steps_back
        last = self._reading_at
        if last is not None:
            if at <= last:
                return                  # of a sample already noted
            interval = at - last
            period = self._reading_period
            if not (period and interval % period == 0):
                self._reading_period = interval if (
                    interval == self._reading_interval and self._fits_dither(interval)) else 0
            self._reading_interval = interval
        self._reading_at = at
        if (self._reading_period and self.readings_synchronised and self._dithered()
                and self.phase is not Phase.TRIAL):
            # The sample before a reading starts a dither period (phase 0 there), so the
            # trial that starts there has a reading at its first sample (as trials start
            # at a period's first sample, :meth:`_at_start_sample`).
            self.dither.set_phase((self._n - at + 1) * self.dither.phase_step)

    def _dithered(self):
        """Tell whether trials wait for the dither's period (a dither, synchronised)."""
        return self.dither_synchronised and self.dither.amplitude > 0.0

    def _fits_dither(self, period):
        """Tell whether ``period`` samples are a whole number of dither periods (or none)."""
        if not self._dithered():
            return True
        cycles = period * self.dither.frequency_hz / self.sample_rate_hz
        return abs(cycles - round(cycles)) < 1e-6

    def mark_fault(self, reason):
        """Mark the running trial invalid (a fault, a lost sample, a late command)."""
        if self.phase is Phase.TRIAL and reason not in self._faults:
            self._faults.append(reason)

    # -- the sample -------------------------------------------------------------------

    def step(self, position_m, upstream_pressure_pa, current_a=math.nan):
        """
        One control sample.

        Parameters
        ----------
        position_m : float
            Measured poppet position [m].
        upstream_pressure_pa : float
            Measured upstream absolute pressure [Pa].
        current_a : float
            Measured coil current of the same sample [A] (NaN: none); the hold's friction
            probe (:attr:`friction`) takes it.

        Returns
        -------
        float
            Coil current command [A].

        """
        phase = self.phase
        self._n += 1
        if phase is Phase.DISABLED:
            return 0.0
        k = self._k
        if phase is Phase.HOLD:
            y_ref, f = self.reference.start, 0.0
            slot = k % self._window
            self._pressures[slot] = upstream_pressure_pa
            self._hold_errors[slot] = y_ref - position_m
            if self.friction is not None:
                j = k % self._hold_ticks
                self._probe_y[j] = position_m
                self._probe_i[j] = current_a
            if self._stiffness is not None and k % 256 == 0:
                self._ks_hold = float(self._stiffness(np.array([y_ref]),
                                                      upstream_pressure_pa)[0])
            if (k + 1 >= self._hold_ticks and (self._requested or self.auto_repeat)
                    and self._at_start_sample(slot)
                    and np.max(np.abs(self._hold_errors)) <= self.hold_tolerance):
                self._start_trial(k)
                return self._hold_command(y_ref, position_m, f)
        elif phase is Phase.TRIAL:
            y_ref = self._ref_array[k]
            f = self._ff[k]
            if self._kl is not None:
                f += self._kl[k] * (upstream_pressure_pa - self._p_init)
                self._rec_f[k] = f
            if self._kp is not None:
                f += self._kp[k] * (upstream_pressure_pa - self._p_init)
            if self._kc is not None:
                f += self._kc[k]
            ks = self._ks
            u = self._command(y_ref, position_m, f) if ks is None else \
                self._stiff_command(y_ref, position_m, f, ks[k])
            self._rec_y[k] = position_m
            self._rec_u[k] = u
            self._rec_p[k] = upstream_pressure_pa
            if k + 1 >= self._ref_array.size:
                self._finish_trial(k + 1)
            else:
                self._k = k + 1
            return u
        else:
            s = min(1.0, (k + 1) / self._settle)
            blend = s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
            y_ref = self._settle_from + (self.reference.start - self._settle_from) * blend
            f = self._settle_ff * (1.0 - s)
            if k + 1 >= self._settle:
                self._enter_hold()
                return self._hold_command(y_ref, position_m, f)
        self._k = k + 1
        return self._hold_command(y_ref, position_m, f)

    def _at_start_sample(self, slot):
        """
        Tell whether a trial may start at this sample of the hold.

        With a dither, at the first sample of its period only: every trial then meets the
        dither at the same phase along its reference (within half a sample where the rate is
        no whole multiple of its frequency; at 16 kHz and at 2 kHz a 400 Hz dither's period
        is 40 and 5 samples), a disturbance that repeats from trial to trial as the ILC of
        eq. (5) assumes (with the phase wandering, the position error of a learned row grew
        from 1.1 to 1.9 um over 12 trials on the emulated rig at 0.30 MPa, its drifts off;
        ``benchmarks/study_dither_phase.py``). It costs at most one period of the dither
        (2.5 ms at 400 Hz). Without one, every 16th sample, so that the test of the hold's errors
        does not run at every sample (and so with :attr:`dither_synchronised` off).

        With the flow sensor's readings at a steady period (:attr:`readings_synchronised`),
        only where the trial's first sample brings a reading as well: the readings fall at
        the same samples of every trial's reference (at most one period of the readings
        later, 10 ms at the VALVE_FLOW frame's 100 Hz). The dither's periods are aligned to
        the readings, so the two coincide: in :meth:`record_flow` at a reading outside a
        trial, or here, where readings came in trials only.
        """
        period = self._reading_period
        if period and self.readings_synchronised:
            if (self._n - self._reading_at) % period:
                return False
            if self._dithered() and not self.dither.at_period_start():
                # Not aligned yet (readings that came in trials only): align it here.
                self.dither.set_phase(0.0)
            return True
        if self._dithered():
            return self.dither.at_period_start()
        return slot % 16 == 0

    def _command(self, y_ref, y, f):
        self.last_reference_m = y_ref
        self.last_feedforward_a = f
        return self.pid.update(y_ref, y, f + self.dither.next())

    def _stiff_hold_command(self, y_ref, y, f):
        return self._stiff_command(y_ref, y, f, self._ks_hold)

    def _stiff_command(self, y_ref, y, f, ks):
        """Return the command with the stiffness compensation ``ks`` [A/m] on the error."""
        self.last_reference_m = y_ref
        self.last_feedforward_a = f
        return self.pid.update(y_ref, y, f + ks * (y_ref - y) + self.dither.next())

    # -- phase changes ------------------------------------------------------------------

    def _enter_hold(self):
        self.phase = Phase.HOLD
        self._hold_errors.fill(np.inf)
        self._k = 0

    def next_feedforward(self, dp_init_pa):
        """
        Begin the next trial's bookkeeping: take a queued table into use, count the trial.

        Returns the trial's feedforward row [A] at ``dp_init_pa`` [Pa] (eq. 6): the
        override's, the table's interpolation, or zeros, plus the :attr:`profile_rows`
        where set (that part kept in :attr:`last_profile_part`). The host loop calls it at the
        start of a trial; in valve-loop mode the controller calls it before it sends the
        row to the valve.
        """
        self._requested = False
        self._table = self._pending_table
        n = len(self.reference)
        if self.feedforward_override is not None:
            ff = np.asarray(self.feedforward_override(dp_init_pa), dtype=float)
        elif self._table is not None:
            ff = self._table.interpolate(dp_init_pa)
        else:
            ff = np.zeros(n)
        if ff.shape != (n,):
            raise ValveConfigError(f'feedforward must have {n} samples, got {ff.shape}')
        part = None
        if self.profile_rows is not None:
            part = np.asarray(self.profile_rows(dp_init_pa), dtype=float)
            if part.shape != (n,):
                raise ValveConfigError(f'the rows of the reference must have {n} samples, '
                                       f'got {part.shape}')
            ff = ff + part
        self.last_profile_part = part
        self.trial_id += 1
        return ff

    def _start_trial(self, held):
        """Start a trial after ``held`` + 1 samples of hold (its last one this sample)."""
        n = len(self.reference)
        self._dp_init = self._window_dp()
        ff = self.next_feedforward(self._dp_init)
        self._ref_array = self.reference.positions
        self._ref_name = self.reference.name
        self._ff = ff
        p_init = self.ambient_pressure_pa + self._dp_init
        self._ks = None if self.stiffness is None else np.asarray(
            self.stiffness(self._ref_array, p_init), dtype=float)
        gain = self.pressure_feedforward
        self._kp = None if gain is None else np.asarray(gain(self._ref_array, p_init),
                                                        dtype=float)
        learned = self.learned_pressure_gain
        self._kl = None if learned is None else np.asarray(learned(self._dp_init),
                                                           dtype=float)
        if self._kl is not None and self._kl.shape != (n,):
            raise ValveConfigError(f'the learned pressure gain must have {n} samples, got '
                                   f'{self._kl.shape}')
        self._rec_f = None if self._kl is None else ff.astype(float)
        self._kc = None
        if self.friction is not None:
            # The hold's last hold_time (it held at least that long), oldest sample first.
            n_probe = self._hold_ticks
            order = np.arange(held + 1, held + 1 + n_probe) % n_probe
            dither = self.dither
            change = self.friction.probe(
                p_init, self.reference.start, self._probe_y[order], self._probe_i[order],
                dither.frequency_hz if dither.amplitude > 0.0 else 0.0,
                self._n / self.sample_rate_hz)
            if change is not None and self.friction_feedforward:
                self._kc = self.friction.feedforward(change, self._ref_array)
        self._p_init = p_init
        self._rec_y = np.empty(n)
        self._rec_u = np.empty(n)
        self._rec_p = np.empty(n)
        self._rec_q = np.full(n, np.nan)
        self._faults = []
        self.phase = Phase.TRIAL
        self._k = 0

    def _finish_trial(self, k):
        """Close the trial after its first ``k`` recorded samples."""
        ref = self._ref_array[:k]
        y = self._rec_y[:k]
        if k < self._ref_array.size:
            self.mark_fault(f'trial cut short after {k} of {self._ref_array.size} samples')
        self.completed.append(TrialRecord(
            self.trial_id, self._dp_init, self.sample_rate_hz, self._ref_name,
            ref.copy(), y.copy(), ref - y,
            (self._ff if self._rec_f is None else self._rec_f)[:k].copy(),
            self._rec_u[:k].copy(),
            self._rec_p[:k].copy(), list(self._faults), self.pid.gains,
            self._rec_q[:k].copy(),
            None if self.last_profile_part is None else self.last_profile_part[:k].copy()))
        self._settle_from = float(ref[-1]) if k else self.reference.start
        self._settle_ff = float(self._ff[k - 1]) if k else 0.0
        self.phase = Phase.SETTLE
        self._k = 0

    def pop_completed(self):
        """Return and forget the trial records finished since the last call."""
        done, self.completed = self.completed, []
        return done
