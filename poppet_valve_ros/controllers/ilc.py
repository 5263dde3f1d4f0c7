r"""
Iterative learning control of the feedforward, eq. (5), (9) and (10) of the paper.

.. math::

    f_{j+1} = Q\,(f_j + L\,e_j), \qquad
    Q(s) = \left|\frac{1}{1 + s/\omega_0}\right|^2, \qquad
    L(s) = \left(\frac{G(s)}{1 + C_{FB}(s) G(s)}\right)^{-1} = G(s)^{-1} + C_{FB}(s)

Both filters act on whole trials, non-causally:

- ``L e = C e + G^{-1} e``; ``C e`` runs the discrete PID over the error from rest;
  ``G^{-1} e = M e'' + D e'`` of the error advanced by the dead time (a shift of
  ``round(tau fs)`` samples, the end padded with the last value), with central
  differences (zero phase).
- ``Q`` is a first-order low pass at ``omega_0`` run forwards and backwards
  (``scipy.signal.filtfilt``), whose magnitude is exactly ``|1/(1 + j w/w0)|^2`` up to
  the bilinear warping, with zero phase.

References
----------
.. [1] D. A. Bristow, M. Tharayil, A. G. Alleyne, "A survey of iterative learning
   control", IEEE Control Systems Magazine, 26(3), 2006 (the paper's [17]).

"""

import math

import numpy as np
from scipy.signal import butter, filtfilt

from poppet_valve_ros.controllers.pid import PidController, PidGains
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.valve_model.nominal import NominalPlant

#: Shortest trial the update accepts [samples].
MIN_TRIAL_SAMPLES = 3


class IlcUpdate:
    """
    The ILC update law for one control rate.

    Parameters
    ----------
    sample_rate_hz : float
        Rate of the trial samples [Hz].
    gains : PidGains
        Feedback controller ``C_FB`` used in ``L`` (eq. 10).
    plant : NominalPlant
        Nominal model ``G`` used in ``L`` (eq. 7).
    q_cutoff_hz : float
        ``omega_0 / 2 pi`` of eq. (9) [Hz]; paper 300 Hz.
    learning_gain : float within (0, 2)
        Scale of ``L e``; 1 (default) is the paper's law. Below 1 learning is slower but
        more robust to a process sensitivity that differs from the nominal one.

    """

    def __init__(self, sample_rate_hz=16_000.0, gains=PidGains(), plant=NominalPlant(),
                 q_cutoff_hz=300.0, learning_gain=1.0):
        if not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0):
            raise ValveConfigError(f'sample_rate_hz must be > 0 Hz, got {sample_rate_hz!r}')
        if not (math.isfinite(q_cutoff_hz) and 0 < q_cutoff_hz < sample_rate_hz / 2):
            raise ValveConfigError(f'q_cutoff_hz must be in (0, {sample_rate_hz / 2}) Hz, '
                                   f'got {q_cutoff_hz!r}')
        if not (math.isfinite(learning_gain) and 0 < learning_gain < 2):
            raise ValveConfigError(f'learning_gain must be in (0, 2), got {learning_gain!r}')
        self.sample_rate_hz = float(sample_rate_hz)
        self.plant = plant
        self.q_cutoff_hz = float(q_cutoff_hz)
        self.learning_gain = float(learning_gain)
        self._pid = PidController(gains, sample_rate_hz, current_limit=1e9)
        self._q_b, self._q_a = butter(1, q_cutoff_hz, fs=sample_rate_hz)
        self.delay_samples = plant.delay_samples(sample_rate_hz)
        # Padding [samples]: several time constants of Q and the dead-time advance.
        self._pad = 4 * self.delay_samples + int(math.ceil(10.0 * sample_rate_hz / (
            2.0 * math.pi * q_cutoff_hz))) + 2

    def q_filter(self, signal):
        """Zero-phase robustness filter Q of eq. (9) over a whole trial."""
        x = np.asarray(signal, dtype=float)
        padlen = min(3 * max(len(self._q_a), len(self._q_b)), x.size - 1)
        return filtfilt(self._q_b, self._q_a, x, padlen=padlen)

    def learning_filter(self, error):
        """
        Non-causal learning filter L of eq. (10) over a whole trial [A].

        Parameters
        ----------
        error : array_like
            Tracking error ``e = y_ref - y`` [m].

        """
        e = np.asarray(error, dtype=float)
        fs = self.sample_rate_hz
        n = self.delay_samples
        advanced = np.concatenate([e[n:], np.full(min(n, e.size), e[-1])])
        padded = np.concatenate([[advanced[0]], advanced, [advanced[-1]]])
        d1 = (padded[2:] - padded[:-2]) * (fs / 2.0)
        d2 = (padded[2:] - 2.0 * padded[1:-1] + padded[:-2]) * (fs * fs)
        inverse_plant = (self.plant.mass * d2 + self.plant.damping * d1) / (
            self.plant.force_constant)
        return self._pid.filter_error(e) + inverse_plant

    def update(self, feedforward, error):
        """
        One ILC iteration, eq. (5).

        Parameters
        ----------
        feedforward : array_like
            ``f_j`` used in the trial [A].
        error : array_like
            ``e_j`` measured in the trial [m], same length.

        Returns
        -------
        numpy.ndarray
            ``f_{j+1}`` [A].

        Raises
        ------
        ValveConfigError
            Different lengths, fewer than ``MIN_TRIAL_SAMPLES`` samples, or non-finite
            values.

        """
        f = np.asarray(feedforward, dtype=float)
        e = np.asarray(error, dtype=float)
        if f.ndim != 1 or f.shape != e.shape:
            raise ValveConfigError(f'feedforward and error must be 1-D of equal length, got '
                                   f'{f.shape} and {e.shape}')
        if f.size < MIN_TRIAL_SAMPLES:
            raise ValveConfigError(f'a trial needs >= {MIN_TRIAL_SAMPLES} samples, got {f.size}')
        if not (np.all(np.isfinite(f)) and np.all(np.isfinite(e))):
            raise ValveConfigError('feedforward and error must be finite')
        # Before the trial the loop held still with f = 0 and e ~ 0: pad with zeros on the
        # left; after it, the signals stay at their last values: pad with edge values.
        # Both filters then act on a signal without artificial jumps at the trial edges.
        pad = self._pad
        f_ext = np.concatenate([np.zeros(pad), f, np.full(pad, f[-1])])
        e_ext = np.concatenate([np.zeros(pad), e, np.full(pad, e[-1])])
        out = self.q_filter(f_ext + self.learning_gain * self.learning_filter(e_ext))
        return out[pad:pad + f.size]
