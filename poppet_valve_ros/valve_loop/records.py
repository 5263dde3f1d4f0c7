"""
Trial programs and logs of the valve-loop mode from and to the core's trial types.

:func:`program_for` makes the program of one trial (the host loop's gains, limit and
dither, the reference, the feedforward row interpolated at ``dP_init``, eq. 6, and the
air-force terms the host loop would add);
:func:`record_of` makes of a valve's log the
:class:`~poppet_valve_ros.controllers.control_loop.TrialRecord` the host loop would have
made, so the ILC learns from it unchanged.
"""

import numpy as np
from poppet_valve_ros.controllers.control_loop import TrialRecord
from poppet_valve_ros.valve_loop import blocks

#: Dither of the host loop's defaults (ControlLoop) [A], [Hz].
DITHER_A, DITHER_HZ = 0.04, 400.0
#: Telemetry decimation of a program unless given [ticks].
DEFAULT_DECIMATION = 16


def program_for(program_id, boot_id, reference, feedforward, dp_init_pa, gains,
                current_limit_a, telemetry_decimation=DEFAULT_DECIMATION,
                dither_amplitude_a=DITHER_A, dither_frequency_hz=DITHER_HZ, stiffness=None,
                pressure_gain=None, log_mass_flow=False, follow_friction=False):
    """
    Return the :class:`~poppet_valve_ros.valve_loop.blocks.TrialProgram` of one trial.

    ``stiffness`` [A/m] and ``pressure_gain`` [A/Pa], per sample or None: the host loop's
    stiffness compensation and pressure feedforward for this trial (``ControlLoop.
    stiffness`` and ``pressure_feedforward`` at the reference and the absolute pressure
    of ``dp_init_pa``), which the valve then applies as the host loop would.
    ``log_mass_flow``: the log is to carry the valve's flow sensor's readings;
    ``follow_friction``: the valve adds the friction's change its hold probed (the host
    loop's ``ControlLoop.friction_feedforward``). A feedforward beyond ``current_limit_a``
    is clipped to it: the valve refuses a program beyond its limit, and the loop saturates
    its output there anyway, as the host loop does (:func:`beyond_limit` tells a caller
    that wants to say so).
    """
    def row(values):
        return None if values is None else np.asarray(values, dtype=float)
    feedforward = np.clip(np.asarray(feedforward, dtype=float), -current_limit_a,
                          current_limit_a)
    return blocks.TrialProgram(
        program_id, boot_id, reference.sample_rate_hz, gains.kp, gains.ki, gains.kd,
        gains.td, current_limit_a, dither_amplitude_a, dither_frequency_hz,
        max(0.0, dp_init_pa), np.asarray(reference.positions, dtype=float),
        feedforward, telemetry_decimation, row(stiffness),
        row(pressure_gain), bool(log_mass_flow), bool(follow_friction))


def beyond_limit(feedforward, current_limit_a):
    """Return the peak of a feedforward beyond ``current_limit_a`` [A], or None within it."""
    values = np.asarray(feedforward, dtype=float)
    peak = float(np.max(np.abs(values))) if values.size else 0.0
    return peak if peak > current_limit_a else None


def record_of(log, program_id, reference_name, gains, extra_faults=()):
    """Return the :class:`TrialRecord` of a trial log (the host loop's record)."""
    faults = [name.lower().replace('_', ' ') for name in ('CUT_SHORT', 'INTERRUPTED')
              if log.faults & blocks.LogFault[name]]
    faults += list(extra_faults)
    return TrialRecord(program_id, log.dp_init_pa, log.sample_rate_hz, reference_name,
                       log.reference, log.position, log.reference - log.position,
                       log.feedforward, log.current, log.upstream_pressure, faults, gains,
                       None if log.mass_flow is None else np.asarray(log.mass_flow))
