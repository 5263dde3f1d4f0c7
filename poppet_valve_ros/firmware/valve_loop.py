"""
The valve's own loop in valve-loop mode: eq. (8) plus a downloaded feedforward, per tick.

:class:`FirmwareLoop` is the firmware's side of a valve-loop trial, without CAN: it keeps
the one :class:`~poppet_valve_ros.valve_loop.blocks.TrialProgram` that was loaded and
checked, runs it when a START names it (the core's
:class:`~poppet_valve_ros.controllers.control_loop.ControlLoop`: hold at the reference's
start, the trial, the settle back, exactly as the host loop does, with the host loop's
air-force terms where the program carries them, and the friction's change its own hold
probed where the program asks for it), keeps the flow sensor's readings in the
running trial (:meth:`FirmwareLoop.record_flow`, in the log where the program asks for
them), and turns each finished trial into a
:class:`~poppet_valve_ros.valve_loop.blocks.TrialLog`. A program is
used by one trial at most; a program, START or UPLOAD that does not fit is refused with a
:class:`~poppet_valve_ros.valve_loop.blocks.TransferCause` and changes nothing.
"""

import math

import numpy as np
from poppet_valve_ros.controllers.control_loop import ControlLoop
from poppet_valve_ros.controllers.control_loop import Phase
from poppet_valve_ros.controllers.dither import Dither
from poppet_valve_ros.controllers.friction_tracking import FrictionTracker
from poppet_valve_ros.controllers.pid import PidController
from poppet_valve_ros.controllers.pid import PidGains
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.references import Reference
from poppet_valve_ros.valve_loop.blocks import LogFault
from poppet_valve_ros.valve_loop.blocks import TransferCause
from poppet_valve_ros.valve_loop.blocks import TrialLog

#: Relative tolerance of a program's sample rate against the valve's loop rate.
RATE_TOLERANCE = 1.0e-6


class FirmwareLoop:
    """
    Program store, trial runner and log store of a valve in valve-loop mode.

    Parameters
    ----------
    rate_hz : float
        The valve's loop rate [Hz]; programs at another rate are refused.
    boot_id : int
        The valve's boot id; blocks naming another are refused.
    ambient_pressure_pa : float
        Downstream pressure subtracted from the upstream one for ``dP_init`` [Pa].
    position_range_m : tuple of float
        ``(low, high)``: a reference outside it is refused [m].

    Attributes
    ----------
    program : TrialProgram or None
        The loaded program no trial has used yet.
    running : TrialProgram or None
        The program of the trial armed or running (until its log is made).
    log : TrialLog or None
        The log of the last trial (sent again on UPLOAD).
    trials : int
        Trials run since boot.

    """

    def __init__(self, rate_hz, boot_id, ambient_pressure_pa, position_range_m):
        self.rate_hz = float(rate_hz)
        self.position_range_m = tuple(float(x) for x in position_range_m)
        self.boot_id = int(boot_id)
        self.ambient_pressure_pa = float(ambient_pressure_pa)
        self.program = None
        self.running = None
        self.log = None
        self.trials = 0
        self.loop = None
        self._reference = None
        self._saturated = False
        self._stiffness = None      # the running program's stiffness row [A/m], or None

    # -- orders of the host ----------------------------------------------------------

    def load(self, program, engaged):
        """
        Take a checked program unless it cannot run here; return the refusal cause.

        Returns
        -------
        TransferCause
            NONE if loaded (it replaces a loaded program no trial used), else why not.

        """
        if program.boot_id != self.boot_id:
            return TransferCause.WRONG_BOOT
        if not math.isclose(program.sample_rate_hz, self.rate_hz, rel_tol=RATE_TOLERANCE):
            return TransferCause.OUT_OF_RANGE
        low, high = self.position_range_m
        if not (low <= float(np.min(program.reference))
                and float(np.max(program.reference)) <= high):
            return TransferCause.OUT_OF_RANGE
        try:
            PidController(_gains(program), self.rate_hz, program.current_limit_a)
            if program.dither_amplitude_a > 0.0:
                Dither(program.dither_amplitude_a, program.dither_frequency_hz, self.rate_hz)
        except ValveConfigError:
            return TransferCause.OUT_OF_RANGE
        if self.running is not None:
            return TransferCause.BUSY
        self.program = program
        if self.loop is None and engaged:
            self._build(program)
        return TransferCause.NONE

    def start(self, program_id, boot_id, engaged):
        """
        Arm the loaded program ``program_id``; return the refusal cause (NONE if armed).

        Idempotent: a START of the trial already armed, running or logged (the host did
        not get the answer to its first START) is answered NONE again and changes nothing.
        """
        if boot_id != self.boot_id:
            return TransferCause.WRONG_BOOT
        if self.started(program_id):
            return TransferCause.NONE
        if not engaged:
            return TransferCause.NOT_ACTIVE
        if self.running is not None:
            return TransferCause.BUSY
        if self.program is None:
            return TransferCause.NO_PROGRAM
        if self.program.program_id != program_id:
            return TransferCause.WRONG_PROGRAM
        program, self.program = self.program, None
        if self.loop is None:
            self._build(program)
        self._configure(program)
        self.running = program
        self._saturated = False
        self.loop.request_trial()
        return TransferCause.NONE

    def started(self, program_id):
        """Tell whether the trial of ``program_id`` is armed, running or logged."""
        if self.running is not None:
            return self.running.program_id == program_id
        loaded = self.program is not None and self.program.program_id == program_id
        return not loaded and self.log is not None and self.log.program_id == program_id

    def upload(self, program_id, boot_id):
        """Return ``(cause, log)``: the last trial's log if it is ``program_id``'s."""
        if boot_id != self.boot_id:
            return TransferCause.WRONG_BOOT, None
        if self.log is None or self.log.program_id != program_id:
            return TransferCause.NO_LOG, None
        return TransferCause.NONE, self.log

    def held_dp_init(self, ticks):
        """
        Return the ``dP_init`` a trial starting now takes [Pa] once held ``ticks`` ticks.

        None while the valve still settles, or has held fewer ticks (and less than one
        pressure window) since its hold began.
        """
        if self.loop is None or self.running is not None or self.loop.held_ticks < ticks:
            return None
        return self.loop.hold_dp_init()

    # -- the tick ----------------------------------------------------------------------

    def engage(self):
        """Enter valve-loop mode: hold at the loaded program's start (if any)."""
        if self.loop is None and self.program is not None:
            self._build(self.program)
        if self.loop is not None:
            self.loop.enable(True)

    def disengage(self):
        """
        Leave valve-loop mode; a trial in progress ends, marked interrupted.

        Returns
        -------
        tuple
            ``(log, dropped)``: the log of the interrupted trial (or None), and the id of
            a program that was armed but had not started (or None): it will not run.

        """
        if self.loop is None:
            return None, None
        self.loop.enable(False)
        self.loop.cancel_request()
        log = self.finished()
        dropped = None
        if self.running is not None:
            dropped, self.running = self.running.program_id, None
        return log, dropped

    def step(self, position_m, upstream_pressure_pa, current_a=math.nan):
        """
        Return the coil current of this tick [A] (None before any program).

        ``current_a``: the coil current measured with the position [A] (NaN: none), which
        the hold's friction probe takes.
        """
        if self.loop is None:
            return None
        return self.loop.step(position_m, upstream_pressure_pa, current_a)

    @property
    def keeps_flow(self):
        """Tell whether a trial whose program logs the flow is running (its samples)."""
        return (self.running is not None and self.running.log_mass_flow
                and self.loop is not None and self.loop.phase is Phase.TRIAL)

    def record_flow(self, mass_flow_kg_s):
        """Keep a reading of the flow sensor of the sample the next :meth:`step` takes."""
        if self.keeps_flow:
            self.loop.record_flow(mass_flow_kg_s)

    def note_saturated(self):
        """Record that the firmware limited a command of the running trial."""
        if self.loop is not None and self.loop.phase is Phase.TRIAL:
            self._saturated = True

    @property
    def busy(self):
        """
        Tell whether a trial is armed or running (a lockstep valve has work of its own).

        Its settle is not: a lockstep valve parks at a trial's end, and the settle runs with
        the ticks of the next order, as the offline bench goes on from a trial's end.
        """
        return self.running is not None

    def finished(self):
        """Return the log of a trial finished since the last call, or None."""
        if self.loop is None:
            return None
        done = self.loop.pop_completed()
        if not done or self.running is None:
            return None
        record, program = done[-1], self.running
        self.running = None
        self.trials += 1
        faults = LogFault.NONE
        if record.error.size < len(program.reference):
            faults |= LogFault.CUT_SHORT
        if any('disabled' in f for f in record.faults):
            faults |= LogFault.INTERRUPTED
        if self._saturated:
            faults |= LogFault.SATURATED
        self.log = TrialLog(program.program_id, self.boot_id, faults, self.trials,
                            self.rate_hz, record.dp_init_pa, record.reference,
                            record.position, record.feedforward, record.current,
                            record.upstream_pressure,
                            record.mass_flow if program.log_mass_flow else None)
        return self.log

    # -- helpers -----------------------------------------------------------------------

    def _reference_of(self, program):
        positions = np.asarray(program.reference, dtype=float)
        if self._reference is not None and np.array_equal(self._reference.positions,
                                                          positions):
            return self._reference
        return Reference('valve loop program', positions, self.rate_hz)

    def _build(self, program):
        self._reference = self._reference_of(program)
        self.loop = ControlLoop(self._reference, gains=_gains(program),
                                current_limit=program.current_limit_a,
                                ambient_pressure_pa=self.ambient_pressure_pa)
        self.loop.dither = _dither(program, self.rate_hz)
        # The valve's own probe of the friction in every hold (its baselines stay while it
        # runs); a program's follow_friction decides whether its trial adds the change.
        self.loop.friction = FrictionTracker(self.rate_hz)
        self._air_terms(program)
        self.loop.enable(True)

    def _configure(self, program):
        """Give the loop the program's reference, gains, limit and feedforward."""
        loop = self.loop
        reference = self._reference_of(program)
        if reference is not self._reference:
            self._reference = reference
            loop.reference = reference
        gains = _gains(program)
        if gains != loop.pid.gains or program.current_limit_a != loop.pid.current_limit:
            integral = loop.pid.integral      # as the host loop does: no bump
            loop.pid = PidController(gains, self.rate_hz, program.current_limit_a)
            loop.pid.reset(integral)
        if (program.dither_amplitude_a, program.dither_frequency_hz) != (
                loop.dither.amplitude, loop.dither.frequency_hz):
            loop.dither = _dither(program, self.rate_hz)
        feedforward = np.asarray(program.feedforward, dtype=float)
        loop.set_table(None)
        loop.feedforward_override = lambda dp_init_pa: feedforward
        loop.friction_feedforward = program.follow_friction
        self._air_terms(program)

    def _air_terms(self, program):
        """
        Give the loop the program's stiffness compensation and pressure feedforward.

        The rows are the host's, along the reference at the trial's ``dP_init``; the hold
        takes the stiffness row's first sample. The loop's stiffness changes only where a
        program turns it on or off (setting it restarts the hold's value).
        """
        loop = self.loop
        self._stiffness = None if program.stiffness is None else np.asarray(
            program.stiffness, dtype=float)
        gain = None if self._stiffness is None else self._stiffness_row
        if (loop.stiffness is None) != (gain is None):
            loop.stiffness = gain
        pressure_gain = None if program.pressure_gain is None else np.asarray(
            program.pressure_gain, dtype=float)
        loop.pressure_feedforward = None if pressure_gain is None else (
            lambda positions_m, pressure_pa: pressure_gain)

    def _stiffness_row(self, positions_m, pressure_pa):
        """Return the loop's stiffness gain [A/m]: the program's row (the host computed it)."""
        return self._stiffness


def _gains(program):
    return PidGains(kp=program.kp, ki=program.ki, kd=program.kd, td=program.td)


def _dither(program, rate_hz):
    if program.dither_amplitude_a > 0.0:
        return Dither(program.dither_amplitude_a, program.dither_frequency_hz, rate_hz)
    return Dither(0.0, rate_hz / 4.0, rate_hz)    # off (a frequency it accepts)
