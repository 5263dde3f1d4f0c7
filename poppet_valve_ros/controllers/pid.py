r"""
Discrete PID feedback controller of eq. (8), with current limit and anti-windup.

.. math::

    C_{FB}(s) = K_p + \frac{K_i}{s} + \frac{K_d s}{\tau_d s + 1}

discretised with the bilinear (Tustin) transform, :math:`s \to \frac{2}{T}\frac{z-1}{z+1}`,
term by term. Input: position error [m]; output: coil current [A].
"""

from dataclasses import dataclass
import math

import numpy as np
# At import, not in filter_error: a first import inside a trial's learning took ~0.3 s of
# the process's executor thread.
from scipy.signal import lfilter

from poppet_valve_ros.errors import ValveConfigError


@dataclass(frozen=True)
class PidGains:
    """
    Gains of eq. (8) (paper Sec. VI-C).

    Parameters
    ----------
    kp : float
        Proportional gain [A/m]; paper 442.
    ki : float
        Integral gain [A/(m s)]; paper 1.00e4.
    kd : float
        Derivative gain [A s/m]; paper 0.819.
    td : float
        Derivative filter time constant [s]; paper 6.60e-4.

    """

    kp: float = 442.0
    ki: float = 1.0e4
    kd: float = 0.819
    td: float = 6.6e-4

    def __post_init__(self):
        for name in ('kp', 'ki', 'kd', 'td'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValveConfigError(f'PID gain {name} must be finite and >= 0, got {value!r}')

    def frequency_response(self, omega):
        """Continuous ``C(j omega)`` [A/m] at ``omega`` [rad/s]."""
        s = 1j * np.asarray(omega, dtype=float)
        return self.kp + self.ki / s + self.kd * s / (self.td * s + 1.0)

    def discrete_response(self, omega, sample_rate_hz):
        """Response of the Tustin-discretised controller [A/m] at ``omega`` [rad/s]."""
        T = 1.0 / sample_rate_hz
        z = np.exp(1j * np.asarray(omega, dtype=float) * T)
        w = 2.0 / T * (z - 1.0) / (z + 1.0)
        return self.kp + self.ki / w + self.kd * w / (self.td * w + 1.0)


class PidController:
    """
    Tustin PID with output limit and clamping anti-windup.

    Parameters
    ----------
    gains : PidGains
        Gains of eq. (8).
    sample_rate_hz : float
        Control rate [Hz], > 0.
    current_limit : float
        Symmetric limit of the commanded coil current [A], > 0.

    Notes
    -----
    ``update`` is the template method: it evaluates the terms, adds the feedforward,
    saturates the sum at ``current_limit`` and, when saturated in the direction the
    error pushes, undoes that step's integration (conditional integration), so the
    integrator never winds up against the limit.

    """

    def __init__(self, gains=PidGains(), sample_rate_hz=16_000.0, current_limit=2.0):
        if not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0.0):
            raise ValveConfigError(f'sample_rate_hz must be > 0 Hz, got {sample_rate_hz!r}')
        if not (math.isfinite(current_limit) and current_limit > 0.0):
            raise ValveConfigError(f'current_limit must be > 0 A, got {current_limit!r}')
        self.gains = gains
        self.sample_rate_hz = float(sample_rate_hz)
        self.current_limit = float(current_limit)
        T = 1.0 / self.sample_rate_hz
        self._ki_half_t = gains.ki * T / 2.0
        self._d_pole = (2.0 * gains.td - T) / (2.0 * gains.td + T)
        self._d_gain = 2.0 * gains.kd / (2.0 * gains.td + T)
        self.reset()

    def reset(self, integral=0.0):
        """Clear the state; ``integral`` presets the integrator output [A]."""
        #: Integrator output [A].
        self.integral = float(integral)
        self._derivative = 0.0
        self._last_error = 0.0
        #: True when the last output was clipped at the current limit.
        self.is_saturated = False

    def update(self, setpoint, measurement, feedforward=0.0):
        """
        One control step.

        Parameters
        ----------
        setpoint : float
            Reference position ``y_ref`` [m].
        measurement : float
            Measured position ``y`` [m].
        feedforward : float
            Feedforward current ``f`` [A] added before the limit (Fig. 5).

        Returns
        -------
        float
            Coil current command [A] within ``[-current_limit, current_limit]``.

        """
        error = setpoint - measurement
        integral = self.integral + self._ki_half_t * (error + self._last_error)
        self._derivative = self._d_pole * self._derivative + self._d_gain * (
            error - self._last_error)
        self._last_error = error
        raw = self.gains.kp * error + integral + self._derivative + feedforward
        limit = self.current_limit
        if raw > limit:
            self.is_saturated = True
            if error < 0.0:
                self.integral = integral
            return limit
        if raw < -limit:
            self.is_saturated = True
            if error > 0.0:
                self.integral = integral
            return -limit
        self.is_saturated = False
        self.integral = integral
        return raw

    def transfer_function(self):
        """
        Return the linear controller ``C(z)`` (no limit) as ``(num, den)`` in powers of z^-1.

        ``C(z) = kp + (ki T / 2) (1 + z^-1) / (1 - z^-1) + D(z)`` with the filtered
        derivative ``D(z) = g (1 - z^-1) / (1 - a z^-1)`` of :meth:`update`.
        """
        ki, g, a = self._ki_half_t, self._d_gain, self._d_pole
        den = np.convolve([1.0, -1.0], [1.0, -a])
        num = (self.gains.kp * den + np.convolve([ki, ki], [1.0, -a])
               + np.convolve([g, -g], [1.0, -1.0]))
        return num, den

    def filter_error(self, error):
        """
        Apply the linear controller to a whole error sequence from rest, no limit.

        Parameters
        ----------
        error : array_like
            Error samples [m].

        Returns
        -------
        numpy.ndarray
            ``C(z) e`` [A], the same length; used by the ILC learning filter.

        """
        e = np.asarray(error, dtype=float)
        integ = lfilter([self._ki_half_t, self._ki_half_t], [1.0, -1.0], e)
        deriv = lfilter([self._d_gain, -self._d_gain], [1.0, -self._d_pole], e)
        return self.gains.kp * e + integ + deriv
