"""Tracking metrics of a trial: RMSE, overshoot, settling time."""

import numpy as np

from poppet_valve_ros.errors import ValveConfigError


def rmse_mm(error_m):
    """Root-mean-square of a position error given in metres, in millimetres (paper units)."""
    e = np.asarray(error_m, dtype=float)
    if e.size == 0 or not np.all(np.isfinite(e)):
        raise ValveConfigError('rmse needs a non-empty, finite error sequence')
    return float(np.sqrt(np.mean(e * e)) * 1e3)


def overshoot(reference_m, position_m):
    """
    Largest excursion beyond the final reference, as a fraction of the step height.

    Returns 0 when the response never passes the final value.
    """
    ref = np.asarray(reference_m, dtype=float)
    y = np.asarray(position_m, dtype=float)
    step = ref[-1] - ref[0]
    if step == 0.0:
        raise ValveConfigError('overshoot needs a reference with a non-zero step')
    beyond = (y - ref[-1]) / step
    return float(max(0.0, beyond.max()))


def settling_time(reference_m, position_m, sample_rate_hz, band=0.02):
    """
    Time [s] after which ``|y - ref_end|`` stays within ``band`` times the step height.

    Measured from the first sample at which the reference starts to move.
    """
    ref = np.asarray(reference_m, dtype=float)
    y = np.asarray(position_m, dtype=float)
    step = ref[-1] - ref[0]
    if step == 0.0:
        raise ValveConfigError('settling_time needs a reference with a non-zero step')
    moving = np.flatnonzero(np.abs(ref - ref[0]) > 1e-12)
    start = moving[0] if moving.size else 0
    outside = np.flatnonzero(np.abs(y - ref[-1]) > band * abs(step))
    last = outside[-1] + 1 if outside.size else start
    return max(0.0, (last - start) / sample_rate_hz)
