r"""
Nominal plant of the poppet drive, eq. (7) of the paper, and its discretisation.

.. math::

    G(s) = \frac{1}{s}\,\frac{1}{M s + D}\,e^{-\tau s}

with input coil current [A] and output poppet position [m]. The force constant is
taken as 1 N/A, so the identified ``M`` [kg] and ``D`` [N s/m] carry the gain.
"""

from dataclasses import dataclass
import math

import numpy as np

from poppet_valve_ros.errors import ValveConfigError

#: Paper's sampling frequency [Hz] (Sec. VI-A).
PAPER_SAMPLE_RATE_HZ = 16_000.0


@dataclass(frozen=True)
class NominalPlant:
    """
    Identified nominal plant of eq. (7).

    Parameters
    ----------
    mass : float
        Poppet mass ``M`` [kg]; paper: 2.7e-3.
    damping : float
        Viscous friction coefficient ``D`` [N s/m]; paper: 1.0.
    dead_time : float
        Dead time ``tau`` [s]; paper: 8.75e-4 (14 samples at 16 kHz).
    force_constant : float
        Electromagnetic force constant ``Kf`` [N/A]; 1.0 (assumption: the identified
        model has unit gain from current to force).

    """

    mass: float = 2.7e-3
    damping: float = 1.0
    dead_time: float = 8.75e-4
    force_constant: float = 1.0

    def __post_init__(self):
        for name in ('mass', 'damping', 'force_constant'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValveConfigError(f'{name} must be finite and > 0, got {value!r}')
        if not (math.isfinite(self.dead_time) and self.dead_time >= 0.0):
            raise ValveConfigError(f'dead_time must be finite and >= 0 s, got {self.dead_time!r}')

    def delay_samples(self, sample_rate_hz):
        """Dead time as a whole number of samples at ``sample_rate_hz`` [Hz]."""
        return int(round(self.dead_time * sample_rate_hz))

    def frequency_response(self, omega):
        """Continuous frequency response ``G(j omega)`` [m/A] at ``omega`` [rad/s]."""
        s = 1j * np.asarray(omega, dtype=float)
        return (self.force_constant * np.exp(-self.dead_time * s)
                / (s * (self.mass * s + self.damping)))

    def inverse_response(self, omega):
        """``1/G(j omega)`` [A/m] at ``omega`` [rad/s], non-causal (contains the advance)."""
        s = 1j * np.asarray(omega, dtype=float)
        return s * (self.mass * s + self.damping) * np.exp(self.dead_time * s) / (
            self.force_constant)

    def zoh_coefficients(self, sample_rate_hz):
        """
        Exact zero-order-hold discretisation of ``Kf / (s (M s + D))`` without delay.

        Returns
        -------
        num, den : tuple of float
            ``G(z) = (b1 z^-1 + b2 z^-2) / (1 + a1 z^-1 + a2 z^-2)`` as
            ``(b1, b2)`` and ``(a1, a2)``; multiply by ``z^-n`` with
            ``n = delay_samples(sample_rate_hz)`` for the dead time.

        """
        T = 1.0 / sample_rate_hz
        p = self.damping / self.mass
        e = math.exp(-p * T)
        k = self.force_constant / self.damping
        b1 = k * (T - (1.0 - e) / p)
        b2 = k * ((1.0 - e) / p - T * e)
        return (b1, b2), (-(1.0 + e), e)

    def transfer_function(self, sample_rate_hz):
        """
        Return ``z^-n G_zoh(z)`` with its dead time as ``(num, den)`` in powers of z^-1.

        ``num = [0] * (n + 1) + [b1, b2]``, ``den = [1, a1, a2]`` of
        :meth:`zoh_coefficients`, ``n`` = :meth:`delay_samples`.
        """
        (b1, b2), (a1, a2) = self.zoh_coefficients(sample_rate_hz)
        n = self.delay_samples(sample_rate_hz)
        return np.array([0.0] * (n + 1) + [b1, b2]), np.array([1.0, a1, a2])

    def discrete_response(self, omega, sample_rate_hz):
        """
        ZOH-discretised response with the dead time rounded to samples [m/A].

        Parameters
        ----------
        omega : array_like
            Frequencies [rad/s], below the Nyquist frequency.
        sample_rate_hz : float
            Sampling frequency [Hz].

        """
        (b1, b2), (a1, a2) = self.zoh_coefficients(sample_rate_hz)
        zi = np.exp(-1j * np.asarray(omega, dtype=float) / sample_rate_hz)
        n = self.delay_samples(sample_rate_hz)
        return (b1 * zi + b2 * zi ** 2) / (1.0 + a1 * zi + a2 * zi ** 2) * zi ** n
