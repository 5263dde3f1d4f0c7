"""Dither added to the coil current against stick-slip friction (paper Sec. VI-C, [19])."""

import math

from poppet_valve_ros.errors import ValveConfigError


class Dither:
    """
    Sinusoidal dither ``a sin(2 pi f k / fs)``, continuous across trials.

    Parameters
    ----------
    amplitude : float
        Current amplitude [A], >= 0.
    frequency_hz : float
        Dither frequency [Hz]; paper 400 Hz. Must be below the Nyquist frequency.
    sample_rate_hz : float
        Control rate [Hz].

    """

    def __init__(self, amplitude=0.04, frequency_hz=400.0, sample_rate_hz=16_000.0):
        if not (math.isfinite(amplitude) and amplitude >= 0.0):
            raise ValveConfigError(f'dither amplitude must be >= 0 A, got {amplitude!r}')
        if not (math.isfinite(frequency_hz) and 0.0 < frequency_hz < sample_rate_hz / 2.0):
            raise ValveConfigError(f'dither frequency must be in (0, {sample_rate_hz / 2}) Hz, '
                                   f'got {frequency_hz!r}')
        self.amplitude = float(amplitude)
        self.frequency_hz = float(frequency_hz)
        self._phase_step = 2.0 * math.pi * frequency_hz / sample_rate_hz
        self._phase = 0.0

    def next(self):
        """Dither current of the next sample [A]."""
        value = self.amplitude * math.sin(self._phase)
        self._phase = (self._phase + self._phase_step) % (2.0 * math.pi)
        return value
