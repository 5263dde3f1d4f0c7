"""Dither added to the coil current against stick-slip friction (paper Sec. VI-C, [19])."""

import math

from poppet_valve_ros.errors import ValveConfigError


class Dither:
    """
    Sinusoidal dither ``a sin(2 pi f k / fs)``, continuous across trials.

    A trial starts at the first sample of a dither period (:meth:`at_period_start`, which
    :class:`~poppet_valve_ros.controllers.control_loop.ControlLoop` waits for), so every
    trial meets the same dither along its reference: a disturbance that repeats from trial
    to trial, which the ILC learns, rather than one whose phase wanders from trial to
    trial, which it cannot.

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
        # A period's first sample: its phase within half a step of 0, modulo 2 pi.
        self._start_below = 0.5 * self._phase_step
        self._start_from = 2.0 * math.pi - 0.5 * self._phase_step

    def next(self):
        """Dither current of the next sample [A]."""
        value = self.amplitude * math.sin(self._phase)
        self._phase = (self._phase + self._phase_step) % (2.0 * math.pi)
        return value

    @property
    def phase(self):
        """Phase of the next sample [rad], in [0, 2 pi)."""
        return self._phase

    def set_phase(self, phase):
        """Set the phase of the next sample [rad] (taken modulo 2 pi)."""
        if not math.isfinite(phase):
            raise ValveConfigError(f'dither phase must be finite, got {phase!r}')
        self._phase = phase % (2.0 * math.pi)

    @property
    def phase_step(self):
        """Phase advance of one sample [rad]."""
        return self._phase_step

    def at_period_start(self):
        """
        Tell whether the next sample is the first of a dither period.

        Its phase then lies within half a sample's step of 0 (modulo 2 pi): one sample in
        every period, the one nearest the period's start where the rate is no whole
        multiple of the frequency, and robust to the rounding of the accumulated phase.
        Always True when the amplitude is 0: there is no period to wait for.
        """
        phase = self._phase
        return (phase < self._start_below or phase >= self._start_from
                or self.amplitude == 0.0)
