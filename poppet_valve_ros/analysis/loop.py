"""
Frequency-domain figures of the feedback loop ``C G`` (paper Sec. VI-C).

Works in rad/s internally and reports Hz, as python-control does. The figures (listed
in ``doc/method.md``): the -3 dB crossing of |S| (the paper's "42 Hz
bandwidth" in the sense of its ref. [18]), gain crossover, phase and gain margins and
the peak of the process sensitivity ``G / (1 + C G)``.
"""

from dataclasses import dataclass

import numpy as np

from poppet_valve_ros.controllers.pid import PidGains
from poppet_valve_ros.valve_model.nominal import NominalPlant

_MINUS_3_DB = 10.0 ** (-3.0 / 20.0)


@dataclass(frozen=True)
class LoopFigures:
    """Figures of the loop; frequencies [Hz], margins [deg] and [dB], peak [m/A]."""

    sensitivity_bandwidth_hz: float
    gain_crossover_hz: float
    phase_margin_deg: float
    phase_crossover_hz: float
    gain_margin_db: float
    process_sensitivity_peak: float
    process_sensitivity_peak_hz: float


def _first_crossing(freq, values, level, rising):
    above = values >= level if rising else values <= level
    idx = np.flatnonzero(above[1:] & ~above[:-1])
    if idx.size == 0:
        raise ValueError(f'no crossing of {level!r} in the frequency grid')
    i = idx[0]
    # Linear interpolation on the log-frequency axis between the two grid points.
    t = (level - values[i]) / (values[i + 1] - values[i])
    return float(np.exp(np.log(freq[i]) + t * (np.log(freq[i + 1]) - np.log(freq[i]))))


def loop_figures(gains=PidGains(), plant=NominalPlant(), sample_rate_hz=None,
                 f_min_hz=0.5, f_max_hz=2_000.0, points=40_000):
    """
    Compute the loop figures.

    Parameters
    ----------
    gains : PidGains
        Controller of eq. (8).
    plant : NominalPlant
        Plant of eq. (7).
    sample_rate_hz : float or None
        ``None`` for the continuous loop; otherwise the Tustin PID and the ZOH plant
        (dead time rounded to samples) at this rate [Hz].
    f_min_hz, f_max_hz : float
        Frequency grid [Hz].
    points : int
        Number of logarithmically spaced grid points.

    Returns
    -------
    LoopFigures

    """
    freq = np.logspace(np.log10(f_min_hz), np.log10(f_max_hz), points)
    omega = 2.0 * np.pi * freq
    if sample_rate_hz is None:
        c = gains.frequency_response(omega)
        g = plant.frequency_response(omega)
    else:
        c = gains.discrete_response(omega, sample_rate_hz)
        g = plant.discrete_response(omega, sample_rate_hz)
    loop = c * g
    mag = np.abs(loop)
    phase = np.unwrap(np.angle(loop))
    sens = np.abs(1.0 / (1.0 + loop))
    proc = np.abs(g / (1.0 + loop))
    f_bw = _first_crossing(freq, sens, _MINUS_3_DB, rising=True)
    f_gc = _first_crossing(freq, mag, 1.0, rising=False)
    pm = 180.0 + np.degrees(np.interp(np.log(f_gc), np.log(freq), phase))
    f_pc = _first_crossing(freq, phase, -np.pi, rising=False)
    gm = -20.0 * np.log10(np.interp(np.log(f_pc), np.log(freq), mag))
    k = int(np.argmax(proc))
    return LoopFigures(f_bw, f_gc, float(pm), f_pc, float(gm), float(proc[k]), float(freq[k]))
