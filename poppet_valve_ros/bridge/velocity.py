r"""
Poppet velocity from consecutive ticks' positions: finite difference and a low-pass.

.. math::

    v_{raw,k} = \frac{y_k - y_{k-n}}{n T_s}, \qquad
    v_k = v_{k-n} + \alpha (v_{raw,k} - v_{k-n}), \qquad
    \alpha = 1 - e^{-2 \pi f_c n T_s}

with ``n`` the tick difference of two consecutive published samples (1 without loss),
``T_s = 1 / tick_rate`` and ``f_c`` the cutoff: a first-order low-pass (exact
discretisation of ``1 / (1 + s / (2 pi f_c))`` for a held input), so quantisation of the
position (0.1 um) does not dominate the estimate. The first sample after a reset, or after a
gap of more than ``max_gap`` ticks, has no predecessor: its velocity is NaN (unknown).
"""

import math


class VelocityFilter:
    """
    Filtered finite-difference velocity of the poppet.

    Parameters
    ----------
    tick_rate : float > 0
        Control tick rate of the valve firmware [Hz] (16 kHz in lockstep for the paper).
    cutoff : float > 0
        Cutoff frequency of the first-order low-pass [Hz]; at or above ``tick_rate / 2``
        the raw finite difference is used (alpha close to 1).
    max_gap : int >= 1, optional
        Largest tick difference still differenced (default 100).

    """

    def __init__(self, tick_rate, cutoff, max_gap=100):
        if not (math.isfinite(tick_rate) and tick_rate > 0):
            raise ValueError('tick_rate=%r is not a finite number > 0 [Hz]' % (tick_rate,))
        if not (math.isfinite(cutoff) and cutoff > 0):
            raise ValueError('cutoff=%r is not a finite number > 0 [Hz]' % (cutoff,))
        self._period = 1.0 / tick_rate
        self._cutoff = float(cutoff)
        self._max_gap = int(max_gap)
        self.reset()

    def reset(self):
        """Forget the previous sample: the next velocity is NaN."""
        self._position = None
        self._velocity = None

    @property
    def value(self):
        """Return the last filtered velocity [m/s] (NaN without one)."""
        return math.nan if self._velocity is None else self._velocity

    def update(self, position_m, tick_step):
        """
        Add the position of the next sample and return the filtered velocity.

        Parameters
        ----------
        position_m : float
            Poppet position [m].
        tick_step : int or None
            Ticks since the previous sample (None: no previous sample).

        Returns
        -------
        float
            Velocity [m/s], NaN if there is no usable predecessor.

        """
        previous = self._position
        self._position = position_m
        if previous is None or tick_step is None or not 1 <= tick_step <= self._max_gap:
            self._velocity = None
            return math.nan
        dt = tick_step * self._period
        raw = (position_m - previous) / dt
        if self._velocity is None:
            self._velocity = raw
        else:
            alpha = 1.0 - math.exp(-2.0 * math.pi * self._cutoff * dt)
            self._velocity += alpha * (raw - self._velocity)
        return self._velocity
