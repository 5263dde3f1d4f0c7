r"""
A feedforward for any reference: functions of the reference, weighted per pressure.

The table of eq. (6) holds one learned row per pressure for *one* reference. Here the
feedforward of a trial is a combination of functions of its reference (basis-function
ILC [1]_, [2]_),

.. math::

    f = \Psi(r)\,\theta(P),

with one weight vector ``theta`` per table pressure, interpolated linearly over
``dP_init`` as eq. (6) (``f`` is linear in ``theta``: interpolating the weights is
interpolating the rows). The columns of ``Psi(r)`` are functions of the reference advanced
by the dead time of eq. (7), each scaled to about 0.05 A for a paper-sized trial:

- ``r''`` and ``r'``: the inverse of the nominal plant of eq. (7) (``M r'' + D r'``), with
  free weights;
- ``tanh(r' / v_f)``: Coulomb friction, smoothed;
- ``max(r - y_k, 0)`` for knots ``y_k`` over the stroke, minus its value at the start: the
  static force of the opening (flow force and jet thrust grow with the flow area, which
  the flow characteristic shapes), piecewise linear in the opening;
- first-order low passes, time constants ``T_i``, of ``r - r(0)``: the dynamic part, the
  inlet pressure dropping while the flow rises (Fig. 3 (b)) as a linear line and tank make
  it;
- second-order low passes of ``r - r(0)`` at a bank of frequencies ``f_i`` (damping
  ``zeta``), each in phase and in quadrature (its derivative over ``2 pi f_i``): the inlet
  pressure *ringing* after a fast opening. The supply tube and the volume at the valve form
  a Helmholtz resonator (1.5 m of 6 mm tube into 60 cm^3 ring near 30 Hz), which no sum of
  first-order lags reproduces; the bank spans 15-75 Hz so that the line need not be known.

Assumptions: (1) the air force along a trial is a causal, time-invariant function of the
path of the reference (the poppet tracks it; the flow it opens drives a linear supply line);
(2) each trial starts from a steady hold and supply, as eq. (6) assumes; (3) the weights
change smoothly with pressure between two table rows. Where it fails: a reference that
dwells where no training trial went (its knot weights stay near zero there: one reference
alone, the paper's, visits the openings above its end only in passing, so
:class:`BasisLearning` fits the weights of a row to trials of several training references
at once); and openings
where the air force grows with the opening faster than feedback holds (a negative
stiffness: in the emulated valve about 0.15-0.25 mm, where the reference-specific ILC
diverges as well).

The weights minimise the tracking error a trial would have left with them,

.. math::

    \theta = \arg\min_\theta \|e + J (f - \Psi\theta)\|^2 + \lambda \|\theta\|^2,

``J`` the lifted nominal process sensitivity ``G / (1 + C G)`` (eq. 7, 8 and 10; the
inverse of the learning filter ``L``), ``f`` and ``e`` the trial's feedforward and error:
from a converged trial of the table's ILC (no extra trial), or online from each trial with
this feedforward, ``theta_{j+1} = theta_j + beta (theta_fit - theta_j)`` (``beta`` the
learning gain; with ``lambda`` = 0 and ``beta`` = 1 this is the basis-function ILC update
``theta_j + (A^T A)^{-1} A^T e_j``, ``A = J Psi``). Over several references ``k`` at one
pressure (:class:`BasisLearning`) the sum of their squares, each relative to its trial's, is
minimised,

.. math::

    \theta = \arg\min_\theta \sum_k
    \frac{\|e_k + J (f_k - \Psi(r_k)\theta)\|^2}{\|e_k\|^2} + \lambda \|\theta\|^2,

from one trial of each: ``J f_k + e_k`` is what the loop would track without feedforward,
whatever feedforward the trial ran, so any trial of a reference serves.

References
----------
.. [1] J. van de Wijdeven, O. Bosgra, "Using basis functions in iterative learning
   control: analysis and design theory", International Journal of Control 83(4), 2010.
.. [2] J. Bolder, T. Oomen, S. Koekebakker, M. Steinbuch, "Using iterative learning
   control with basis functions to compensate medium deformation in a wide-format inkjet
   printer", Mechatronics 24(8), 2014.

"""

from dataclasses import dataclass
import math

import numpy as np
from scipy.signal import fftconvolve, lfilter

from poppet_valve_ros.controllers.pid import PidController, PidGains
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.valve_model.nominal import NominalPlant

#: Knots of the static opening functions [m]: every 0.04 mm over 0-0.48 mm.
DEFAULT_KNOTS_M = tuple(round(k * 0.04e-3, 12) for k in range(13))
#: Time constants of the dynamic (pressure) functions [s].
DEFAULT_TIME_CONSTANTS_S = (0.5e-3, 1e-3, 2e-3, 4e-3, 8e-3, 16e-3, 32e-3, 64e-3)
#: Frequencies of the resonant (pressure ringing) functions [Hz].
DEFAULT_RESONANCES_HZ = (15.0, 22.0, 33.0, 50.0, 75.0)
#: Damping ratio of the resonant functions [1].
DEFAULT_RESONANCE_DAMPING = 0.3
#: Velocity of the friction function's smoothing [m/s].
DEFAULT_FRICTION_VELOCITY_M_S = 1.0e-3
#: Column scale: this much current [A] ...
_SCALE_A = 0.05
#: ... per this much opening [m] (the paper reference's step); friction [A].
_SCALE_M = 0.28e-3
_FRICTION_A = 0.01
#: Smallest mean square error a trial's share is divided by [m^2] (0.1 um RMS).
MIN_MEAN_SQUARE_M2 = 1.0e-14
#: Default regularisation ``lambda``, relative to the mean of ``diag(A^T A)``.
DEFAULT_REGULARISATION = 1.0e-3
#: Knots of the opening functions that multiply the pressure's deviation [m] (besides the
#: constant), when a basis has pressure columns.
DEFAULT_PRESSURE_KNOTS_M = (0.0, 0.1e-3, 0.2e-3)
#: Pressure column scale: this much current [A] per unit weight per pascal of deviation
#: (0.05 A for 10 kPa, about the inlet's sag at 0.15 MPa) [A/Pa].
_PRESSURE_SCALE_A_PA = 0.05 / 10.0e3


class ReferenceBasis:
    """
    The basis functions ``Psi(r)`` of a reference (module docstring).

    Parameters
    ----------
    sample_rate_hz : float
        Rate of the references [Hz].
    plant : NominalPlant
        Nominal plant of eq. (7): its dead time advances the reference, ``M`` and ``D``
        scale the inverse-plant columns.
    knots_m : sequence of float
        Knots of the static opening functions [m], increasing.
    time_constants_s : sequence of float
        Time constants of the dynamic functions [s], > 0.
    friction_velocity_m_s : float
        Smoothing velocity of the friction function [m/s], > 0.
    dynamic_knots_m : sequence of float
        Knots whose opening function gets the low passes (default: 0, the opening
        ``r - r(0)`` itself for references above the seat).
    resonances_hz : sequence of float
        Natural frequencies of the second-order low passes of ``r - r(0)`` [Hz], each
        below half the rate (none: no resonant columns).
    resonance_damping : float
        Their damping ratio, in (0, 1).
    pressure_knots_m : sequence of float or None
        None (the default): no pressure columns. Otherwise the knots [m] of the opening
        functions that multiply the measured pressure's deviation, beside the constant
        (e.g. :data:`DEFAULT_PRESSURE_KNOTS_M`); the last columns of the basis.

    """

    def __init__(self, sample_rate_hz=16_000.0, plant=NominalPlant(),
                 knots_m=DEFAULT_KNOTS_M, time_constants_s=DEFAULT_TIME_CONSTANTS_S,
                 friction_velocity_m_s=DEFAULT_FRICTION_VELOCITY_M_S, dynamic_knots_m=(0.0,),
                 resonances_hz=DEFAULT_RESONANCES_HZ,
                 resonance_damping=DEFAULT_RESONANCE_DAMPING, pressure_knots_m=None):
        if not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0.0):
            raise ValveConfigError(f'sample_rate_hz must be > 0 Hz, got {sample_rate_hz!r}')
        knots = [float(k) for k in knots_m]
        if any(not math.isfinite(k) for k in knots) or knots != sorted(set(knots)):
            raise ValveConfigError(f'knots_m must be finite and increasing, got {knots_m!r}')
        taus = [float(t) for t in time_constants_s]
        if any(not (math.isfinite(t) and t > 0.0) for t in taus):
            raise ValveConfigError(f'time constants must be > 0 s, got {time_constants_s!r}')
        if not (math.isfinite(friction_velocity_m_s) and friction_velocity_m_s > 0.0):
            raise ValveConfigError(f'friction_velocity_m_s must be > 0 m/s, got '
                                   f'{friction_velocity_m_s!r}')
        freqs = [float(f) for f in resonances_hz]
        if any(not (math.isfinite(f) and 0.0 < f < 0.5 * sample_rate_hz) for f in freqs):
            raise ValveConfigError(f'resonances must be in (0, {0.5 * sample_rate_hz:g}) Hz, '
                                   f'got {resonances_hz!r}')
        if not (math.isfinite(resonance_damping) and 0.0 < resonance_damping < 1.0):
            raise ValveConfigError(f'resonance_damping must be in (0, 1), got '
                                   f'{resonance_damping!r}')
        self.sample_rate_hz = float(sample_rate_hz)
        self.resonances_hz = tuple(freqs)
        self.resonance_damping = float(resonance_damping)
        self.plant = plant
        self.knots_m = tuple(knots)
        self.time_constants_s = tuple(taus)
        self.friction_velocity_m_s = float(friction_velocity_m_s)
        self.dynamic_knots_m = tuple(float(k) for k in dynamic_knots_m)
        if any(not math.isfinite(k) for k in self.dynamic_knots_m):
            raise ValveConfigError(f'dynamic_knots_m must be finite, got {dynamic_knots_m!r}')
        if pressure_knots_m is None:
            self.pressure_knots_m = None
        else:
            pk = [float(k) for k in pressure_knots_m]
            if any(not math.isfinite(k) for k in pk) or pk != sorted(set(pk)):
                raise ValveConfigError(f'pressure_knots_m must be finite and increasing, got '
                                       f'{pressure_knots_m!r}')
            self.pressure_knots_m = tuple(pk)
        self.delay_samples = plant.delay_samples(sample_rate_hz)

    @property
    def names(self):
        """Return the names of the columns, in order (str)."""
        return (['acceleration', 'velocity', 'friction']
                + ['opening_%.3fmm' % (k * 1e3) for k in self.knots_m]
                + ['lag_%.1fms_%.3fmm' % (t * 1e3, k * 1e3) for k in self.dynamic_knots_m
                   for t in self.time_constants_s]
                + ['ring_%gHz_%s' % (f, part) for f in self.resonances_hz
                   for part in ('in_phase', 'quadrature')]
                + ([] if self.pressure_knots_m is None else
                   ['pressure'] + ['pressure_opening_%.3fmm' % (k * 1e3)
                                   for k in self.pressure_knots_m]))

    @property
    def pressure_size(self):
        """Return the number of pressure columns, the last of the basis (int, 0 without)."""
        return 0 if self.pressure_knots_m is None else 1 + len(self.pressure_knots_m)

    @property
    def size(self):
        """Return the number of columns (int)."""
        return (3 + len(self.knots_m) + len(self.dynamic_knots_m) * len(self.time_constants_s)
                + 2 * len(self.resonances_hz) + self.pressure_size)

    def pressure_gains(self, positions):
        """
        Return the pressure columns' gains along a reference, shape ``(n, pressure_size)``.

        Column ``j`` at sample ``k`` times the deviation ``p_1 - p_init`` [Pa] is the
        column's current per unit weight [A]: the constant, then ``max(r_k - y_j, 0)`` of
        each pressure knot (the reference as it is, not advanced: the pressure is fed
        forward as it is measured) [A/Pa per unit weight].
        """
        r = np.asarray(positions, dtype=float)
        gains = [np.ones(r.size)] + [np.maximum(r - k, 0.0) / _SCALE_M
                                     for k in (self.pressure_knots_m or ())]
        return np.stack(gains, axis=1)[:, :self.pressure_size] * _PRESSURE_SCALE_A_PA

    def matrix(self, positions, pressure_deviation_pa=None):
        """
        Return ``Psi(r)``, shape ``(len(positions), size)`` [A per unit weight].

        The pressure columns (if any) are those of ``pressure_deviation_pa``, the measured
        ``p_1 - p_init`` of a trial per sample [Pa], or zeros without it (the part of the
        feedforward known before the trial: :meth:`BasisFeedforward.rows_of`).

        Raises
        ------
        ValveConfigError
            For fewer than 3 samples, non-finite positions, or a pressure deviation of
            another length or not finite.

        """
        r = np.asarray(positions, dtype=float)
        if r.ndim != 1 or r.size < 3 or not np.all(np.isfinite(r)):
            raise ValveConfigError(f'a reference needs >= 3 finite samples, got {r.shape}')
        pressure = self.pressure_columns(r, pressure_deviation_pa)
        fs = self.sample_rate_hz
        r = self._advanced(r)
        velocity = np.gradient(r) * fs
        acceleration = np.gradient(velocity) * fs
        columns = [acceleration * self.plant.mass / self.plant.force_constant,
                   velocity * self.plant.damping / self.plant.force_constant,
                   self._friction(velocity) * _FRICTION_A]
        for knot in self.knots_m:
            columns.append(self._opening(r, knot))
        for knot in self.dynamic_knots_m:
            opening = self._opening(r, knot)
            for tau in self.time_constants_s:
                a = math.exp(-1.0 / (fs * tau))
                columns.append(lfilter([1.0 - a], [1.0, -a], opening))
        opening, zeta = self._opening(r, 0.0), self.resonance_damping
        for f in self.resonances_hz:
            # The poles of zeta and 2 pi f mapped by z = exp(s T); unit gain at DC.
            w, t = 2.0 * math.pi * f, 1.0 / fs
            a1 = -2.0 * math.exp(-zeta * w * t) * math.cos(w * math.sqrt(1.0 - zeta ** 2) * t)
            a2 = math.exp(-2.0 * zeta * w * t)
            ring = lfilter([1.0 + a1 + a2], [1.0, a1, a2], opening)
            columns += [ring, np.gradient(ring) * (fs / w)]
        matrix = np.stack(columns, axis=1)
        return matrix if pressure is None else np.concatenate([matrix, pressure], axis=1)

    def friction_shape(self, positions):
        """
        Return the friction function along a reference, ``tanh(r' / v_f)`` [1].

        ``r'`` the velocity of the reference advanced by the dead time, as the friction
        column of :meth:`matrix` has it (that column is this times 0.01 A): the sign of the
        friction the poppet meets along the reference, smoothed over ``v_f``.
        """
        r = self._advanced(np.asarray(positions, dtype=float))
        return self._friction(np.gradient(r) * self.sample_rate_hz)

    def _advanced(self, r):
        """Return the reference ``r`` advanced by the dead time, its end held."""
        n = min(self.delay_samples, r.size - 1)
        return np.concatenate([r[n:], np.full(n, r[-1])])

    def _friction(self, velocity):
        return np.tanh(velocity / self.friction_velocity_m_s)

    def pressure_columns(self, positions, pressure_deviation_pa):
        """
        Return the pressure columns of a trial, shape ``(n, pressure_size)``, or None.

        :meth:`pressure_gains` of ``positions`` [m] times the measured deviation
        ``pressure_deviation_pa`` [Pa] per sample (zeros when it is None); None for a
        basis without pressure columns.
        """
        r = np.asarray(positions, dtype=float)
        if not self.pressure_size:
            return None
        if pressure_deviation_pa is None:
            return np.zeros((r.size, self.pressure_size))
        dp = np.asarray(pressure_deviation_pa, dtype=float)
        if dp.shape != r.shape or not np.all(np.isfinite(dp)):
            raise ValveConfigError(f'the pressure deviation must be finite, {r.shape}, got '
                                   f'{dp.shape}')
        return self.pressure_gains(r) * dp[:, None]

    @staticmethod
    def _opening(r, knot):
        """``max(r - knot, 0)`` minus its start value, scaled [A per unit weight]."""
        ramp = np.maximum(r - knot, 0.0)
        return (ramp - ramp[0]) * (_SCALE_A / _SCALE_M)


class ProcessSensitivity:
    """
    The lifted nominal process sensitivity ``J = G / (1 + C G)`` (eq. 7, 8).

    The causal map from a feedforward ``f`` [A] to the position it moves the closed loop
    by [m], from rest; ``L`` of eq. (10) is its inverse.

    Parameters
    ----------
    sample_rate_hz : float
        Rate [Hz].
    gains : PidGains
        Feedback of eq. (8).
    plant : NominalPlant
        Nominal plant of eq. (7) (ZOH, dead time in whole samples).

    """

    def __init__(self, sample_rate_hz=16_000.0, gains=PidGains(), plant=NominalPlant()):
        b, a = plant.transfer_function(sample_rate_hz)
        nc, dc = PidController(gains, sample_rate_hz, current_limit=1e9).transfer_function()
        num = np.convolve(b, dc)
        den = _poly_sum(np.convolve(a, dc), np.convolve(b, nc))
        self.sample_rate_hz = float(sample_rate_hz)
        self.num, self.den = num / den[0], den / den[0]
        self._impulse = np.zeros(0)

    def impulse(self, n):
        """Return the first ``n`` samples of the impulse response [m/A]."""
        if self._impulse.size < n:
            x = np.zeros(max(n, 2 * self._impulse.size))
            x[0] = 1.0
            self._impulse = lfilter(self.num, self.den, x)
        return self._impulse[:n]

    def apply(self, signal):
        """Return ``J f`` for one signal, or for each column of a 2-D array [m]."""
        f = np.asarray(signal, dtype=float)
        h = self.impulse(f.shape[0])
        if f.ndim == 1:
            return fftconvolve(f, h)[:f.size]
        return fftconvolve(f, h[:, None], axes=0)[:f.shape[0]]


def _poly_sum(p, q):
    out = np.zeros(max(p.size, q.size))
    out[:p.size] += p
    out[:q.size] += q
    return out


@dataclass(frozen=True)
class BasisFeedforward:
    """
    Weights of :class:`ReferenceBasis` per pressure, interpolated by eq. (6).

    Attributes
    ----------
    basis : ReferenceBasis
        The functions.
    pressures_pa : tuple of float
        Pressures of the weight rows [Pa], increasing; outside them the end row is used.
    weights : numpy.ndarray
        Shape ``(len(pressures_pa), basis.size)``, dimensionless.
    current_limit : float
        The feedforward is clipped to ``[-current_limit, current_limit]`` [A].

    """

    basis: ReferenceBasis
    pressures_pa: tuple
    weights: np.ndarray
    current_limit: float = 2.0

    def __post_init__(self):
        p = tuple(float(x) for x in self.pressures_pa)
        w = np.array(self.weights, dtype=float)
        if not p or any(not math.isfinite(x) for x in p) or list(p) != sorted(set(p)):
            raise ValveConfigError(f'pressures must be finite and increasing, got {p!r}')
        if w.shape != (len(p), self.basis.size) or not np.all(np.isfinite(w)):
            raise ValveConfigError(f'weights must be finite, shape {(len(p), self.basis.size)},'
                                   f' got {w.shape}')
        if not (math.isfinite(self.current_limit) and self.current_limit > 0.0):
            raise ValveConfigError(f'current_limit must be > 0 A, got {self.current_limit!r}')
        w.setflags(write=False)
        object.__setattr__(self, 'pressures_pa', p)
        object.__setattr__(self, 'weights', w)

    @classmethod
    def zeros(cls, basis, pressures_pa, current_limit=2.0):
        """Return weights of zero at ``pressures_pa`` [Pa]: feedback alone."""
        return cls(basis, tuple(pressures_pa), np.zeros((len(pressures_pa), basis.size)),
                   current_limit)

    def weights_at(self, pressure_pa):
        """Return the weights at ``pressure_pa`` [Pa], eq. (6) (end rows outside)."""
        if not math.isfinite(pressure_pa):
            raise ValveConfigError(f'pressure must be finite, got {pressure_pa!r}')
        p, w = self.pressures_pa, self.weights
        if pressure_pa <= p[0] or pressure_pa >= p[-1]:
            return w[0 if pressure_pa <= p[0] else -1].copy()
        k = int(np.searchsorted(p, pressure_pa)) - 1
        s = (pressure_pa - p[k]) / (p[k + 1] - p[k])
        return (1.0 - s) * w[k] + s * w[k + 1]

    def row(self, positions, pressure_pa):
        """Return the feedforward [A] of the reference ``positions`` [m] at ``pressure_pa``."""
        return self.rows_of(positions)(pressure_pa)

    def rows_of(self, positions):
        """
        Return ``row_at(pressure_pa)``, the feedforward [A] of one reference at a pressure.

        ``Psi(r)`` of the reference ``positions`` [m] is built once, here; each call then
        costs one product with the weights of eq. (6), so a loop asks for its trial's row
        at the trial's start without building the basis in its tick.
        """
        psi = self.basis.matrix(positions)
        limit = self.current_limit

        def row_at(pressure_pa):
            return np.clip(psi @ self.weights_at(pressure_pa), -limit, limit)
        return row_at

    def pressure_gains_of(self, positions):
        """
        Return ``gain_at(pressure_pa)``, the pressure columns' gain per sample [A/Pa], or None.

        None for a basis without pressure columns. A trial at ``dP_init`` adds
        ``gain_k (p_k - p_init)`` to the row of :meth:`rows_of` at every sample ``k``, ``p_k``
        the measured upstream pressure (``ControlLoop.learned_pressure_gain``).
        """
        m = self.basis.pressure_size
        if not m:
            return None
        gains = self.basis.pressure_gains(positions)

        def gain_at(pressure_pa):
            return gains @ self.weights_at(pressure_pa)[-m:]
        return gain_at

    def with_weights(self, index, weights):
        """Return a copy with row ``index`` replaced by ``weights``."""
        w = np.array(self.weights)
        w[index] = weights
        return BasisFeedforward(self.basis, self.pressures_pa, w, self.current_limit)


class BasisFit:
    """
    Weights from one trial: the least-squares problem of the module docstring.

    Parameters
    ----------
    basis : ReferenceBasis
        The functions.
    sensitivity : ProcessSensitivity
        ``J`` at the basis's rate.
    regularisation : float
        ``lambda`` relative to the mean of ``diag(A^T A)``, >= 0.

    """

    def __init__(self, basis, sensitivity, regularisation=DEFAULT_REGULARISATION):
        if not (math.isfinite(regularisation) and regularisation >= 0.0):
            raise ValveConfigError(f'regularisation must be >= 0, got {regularisation!r}')
        self.basis, self.sensitivity = basis, sensitivity
        self.regularisation = float(regularisation)
        self._last = None       # (reference, A = J Psi, A^T A) of the last trial

    def weights(self, reference, feedforward, error, pressure_deviation_pa=None):
        """
        Return the weights that would have left the least error in this trial.

        Parameters
        ----------
        reference, feedforward, error : array_like
            The trial's reference [m], feedforward [A] (all it applied, the pressure
            columns' part included) and error ``r - y`` [m].
        pressure_deviation_pa : array_like, optional
            The trial's measured ``p_1 - p_init`` [Pa]; needed when the basis has pressure
            columns.

        Raises
        ------
        ValveConfigError
            Different lengths, non-finite values, or no pressure deviation for a basis
            with pressure columns.

        """
        return self.solve(*self.normal_equations(reference, feedforward, error,
                                                 pressure_deviation_pa))

    def normal_equations(self, reference, feedforward, error, pressure_deviation_pa=None):
        """
        Return ``(A^T A, A^T (J f + e))`` of one trial, ``A = J Psi(r)``.

        The trial's share of the least-squares problem: sums of them over trials of
        several references go to :meth:`solve` (:class:`BasisLearning`). Raises as
        :meth:`weights`.
        """
        m = self.basis.pressure_size
        if m and pressure_deviation_pa is None:
            raise ValveConfigError("this basis has pressure columns: the fit needs the "
                                   "trial's pressure deviation")
        r, f, e = (np.asarray(x, dtype=float) for x in (reference, feedforward, error))
        if not (r.shape == f.shape == e.shape and r.ndim == 1):
            raise ValveConfigError(f'reference, feedforward and error must be 1-D of equal '
                                   f'length, got {r.shape}, {f.shape}, {e.shape}')
        if not (np.all(np.isfinite(f)) and np.all(np.isfinite(e))):
            raise ValveConfigError('feedforward and error must be finite')
        if self._last is not None and np.array_equal(self._last[0], r):
            a, normal = self._last[1:]          # the same reference as the last trial
        else:
            a = self.sensitivity.apply(self.basis.matrix(r))
            normal = a.T @ a
            self._last = (r.copy(), a, normal)
        if m:       # the pressure columns change with every trial's measured pressure
            a = a.copy()
            a[:, -m:] = self.sensitivity.apply(self.basis.pressure_columns(
                r, pressure_deviation_pa))
            normal = a.T @ a
        return normal, a.T @ (self.sensitivity.apply(f) + e)

    def solve(self, normal, rhs):
        """Return the regularised least-squares weights of summed normal equations."""
        lam = self.regularisation * float(np.mean(np.diag(normal)))
        if lam > 0.0:
            # Positive definite: a column no reference excites (a knot above them all)
            # gets weight 0.
            return np.linalg.solve(normal + lam * np.eye(normal.shape[0]), rhs)
        return np.linalg.lstsq(normal, rhs, rcond=None)[0]


class BasisLearning:
    """
    The weights of each row fitted to trials of several references at once.

    One reference, the paper's, passes through the openings above and below its end only
    on its way: weights fitted to it alone extrapolate the static and dynamic air force
    to where other references dwell. Here each row keeps the share (normal equations,
    :meth:`BasisFit.normal_equations`) of one trial of every reference run there, keyed by
    the reference's name, and its weights minimise their sum (module docstring), each
    share divided by its trial's mean square error: every reference counts by its relative
    error, so that one the nominal model of ``J`` serves worst (a large error, the air's
    negative stiffness) does not take the weights from the others. That is
    basis-function ILC over a set of training references, each new trial of one of them
    refining the row it ran at. The share kept is the reference's newest trial (a step of
    basis-function ILC with the weights as they stood), or with ``keep_best`` its best (the
    table's reference: its ILC ran many trials before it converged).

    Parameters
    ----------
    fit : BasisFit
        The functions, ``J`` and the regularisation.
    current_limit : float
        Clip of the feedforward [A].

    """

    def __init__(self, fit, current_limit=2.0):
        self.fit = fit
        self.current_limit = float(current_limit)
        self._shares = {}       # pressure [Pa] -> {reference key: (rmse [mm], A^T A, A^T t)}
        self._weights = {}      # pressure [Pa] -> weights

    @property
    def pressures_pa(self):
        """Return the pressures of the rows fitted so far [Pa], increasing."""
        return tuple(sorted(self._weights))

    def references_at(self, pressure_pa):
        """Return the keys of the references a row is fitted to, in order of arrival."""
        return tuple(self._shares.get(float(pressure_pa), {}))

    def observe(self, pressure_pa, key, reference, feedforward, error, rmse_mm, gain=1.0,
                keep_best=False, pressure_deviation_pa=None):
        """
        Take one trial of reference ``key`` at the row of ``pressure_pa`` [Pa].

        ``pressure_deviation_pa``: the trial's measured ``p_1 - p_init`` per sample [Pa]
        (needed by a basis with pressure columns, :meth:`BasisFit.normal_equations`).

        It replaces that reference's share (with ``keep_best`` only when its RMSE
        ``rmse_mm`` [mm] is lower than the kept trial's); the row's weights then move
        ``gain`` of the way (0, 1] to the joint fit (1: the fit itself). Returns True if
        the row changed.

        Raises
        ------
        ValveConfigError
            A non-finite pressure or RMSE, a gain outside (0, 1], or a trial the fit
            refuses (lengths, non-finite values).

        """
        p = float(pressure_pa)
        if not (math.isfinite(p) and math.isfinite(rmse_mm)):
            raise ValveConfigError(f'pressure and RMSE must be finite, got {pressure_pa!r}, '
                                   f'{rmse_mm!r}')
        if not (math.isfinite(gain) and 0.0 < gain <= 1.0):
            raise ValveConfigError(f'gain must be in (0, 1], got {gain!r}')
        kept = self._shares.get(p, {}).get(key)
        if keep_best and kept is not None and kept[0] <= rmse_mm:
            return False
        normal, rhs = self.fit.normal_equations(reference, feedforward, error,
                                                pressure_deviation_pa)
        weight = 1.0 / max(float(np.mean(np.square(error))), MIN_MEAN_SQUARE_M2)
        shares = self._shares.setdefault(p, {})
        shares[key] = (float(rmse_mm), weight * normal, weight * rhs)
        fitted = self.fit.solve(sum(s[1] for s in shares.values()),
                                sum(s[2] for s in shares.values()))
        before = self._weights.get(p)
        self._weights[p] = fitted if before is None else before + gain * (fitted - before)
        return True

    def feedforward(self):
        """
        Return the rows fitted so far as a :class:`BasisFeedforward`.

        Raises
        ------
        ValveConfigError
            No row fitted yet.

        """
        p = self.pressures_pa
        if not p:
            raise ValveConfigError('no row of the generalising feedforward fitted yet')
        return BasisFeedforward(self.fit.basis, p, np.array([self._weights[x] for x in p]),
                                self.current_limit)
