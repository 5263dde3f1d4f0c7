r"""
The poppet's friction followed from trial to trial: the hold's dither as its probe.

A feedforward learned on earlier trials (a table row, a profile's own rows) holds the
friction of the trials it learned from. A valve's friction wanders (seal temperature,
lubrication, wear; on the emulated rig 10 % RMS, correlated over about 1 s), and a row
learned at one friction overshoots at a lower one: the poppet gains on its reference over
a fast opening. Rows learned on earlier trials cannot follow that; a measurement just
before each trial can.

The hold before a trial keeps the poppet at the reference's start with the dither of the
loop (0.04 A at 400 Hz: about 2 um and 6 mm/s at the poppet, past the Stribeck velocity,
so it slides). Over the hold's last ``hold_time`` the first harmonics at the dither's
frequency ``omega`` of the measured position ``Y`` and the measured coil current ``I``
(phasors, fitted over a whole number of periods) give the current in phase with the
poppet's velocity,

.. math::

    g = \frac{\operatorname{Im}(I \bar{Y})}{|Y|}
      = \omega D |Y| + \frac{4}{\pi} F_c + \ldots \quad [A],

the describing function of a Coulomb friction ``F_c`` (the first harmonic of a square
wave in phase with the velocity, [1]_) beside the viscous and air damping ``omega D
|Y|``, with ``Kf`` = 1 N/A as eq. (7) has it. Position and current come from the same
sample of the valve, so no latency of the path between valve and host enters ``g``. The
damping's share is not known well (the air's part changes with the pressure and the
opening), but it does not change from one trial to the next where friction does: at each
hold (pressure and start position) the first :data:`BASELINE_PROBES` probes make a
baseline ``g_0``, and a trial starts with the change of the friction since then,

.. math::

    \Delta F = \frac{\pi}{4} (g - g_0) \quad [A],

filtered over the hold's probes by a scalar Kalman filter (an assumed drift,
:data:`DRIFT_A` over :data:`DRIFT_TIME_S`, against the probe's noise, which grows as a
probe fits fewer samples: at 2 kHz the 0.1 s hold is 200 samples, and a probe there was
as noisy as the drift itself), and added to its feedforward along its reference as the
friction column of the generalising feedforward's basis
(:meth:`~poppet_valve_ros.controllers.basis_feedforward.ReferenceBasis.friction_shape`,
``tanh(r' / v_f)`` of the reference advanced by the dead time). The trial's record keeps
its feedforward without it, so a row learns the feedforward of the baseline's friction
and each trial meets the friction of its own hold.

Assumptions: (1) the friction's change scales the whole friction curve (Coulomb and
break-away alike), so the change at the dither's velocity is the change along a fast
reference (on the emulated rig the probe read 0.97 to 1.09 times a change of the
Coulomb friction, at 16 and 2 kHz: the Stribeck share at 6 mm/s); (2) it changes slowly
against the hold and the trial (their 0.3 s against a correlation of about 1 s); (3) the
poppet slides in the hold (a poppet on its seat or stuck has no first harmonic: ``|Y|``
below :data:`MIN_AMPLITUDE_M`, no probe); (4) the hold is as steady as a trial's start
needs (the loop's ``hold_tolerance``). Where it fails: friction that changes within a
trial, a hold with the dither off, a hold not yet steady (the first trial at a pressure).

References
----------
.. [1] B. Armstrong-Helouvry, P. Dupont, C. Canudas de Wit, "A survey of models,
   analysis tools and compensation methods for the control of machines with friction",
   Automatica 30(7), 1994 (describing functions of friction, dither).

"""

from collections import Counter
from collections import namedtuple
from dataclasses import dataclass
import math

import numpy as np

from poppet_valve_ros.controllers.basis_feedforward import ReferenceBasis
from poppet_valve_ros.errors import ValveConfigError

#: Probes at one hold that make its baseline, after which it stays [1].
BASELINE_PROBES = 8
#: Smallest first-harmonic amplitude of the position a probe takes [m] (0.2 um: the
#: dither moves the poppet by about 2 um where it slides).
MIN_AMPLITUDE_M = 2.0e-7
#: Largest change of the friction a trial takes [A] (4 mA: half the emulated valve's
#: Coulomb friction, five times its RMS drift); a larger one is refused as no probe.
MAX_CHANGE_A = 4.0e-3
#: Holds whose pressures lie within this share of the absolute pressure (and whose start
#: positions within :data:`POSITION_TOLERANCE_M`) share a baseline [1].
PRESSURE_TOLERANCE = 0.05
#: Start positions within this share one baseline [m].
POSITION_TOLERANCE_M = 5.0e-6
#: Baselines kept (one per hold visited, the oldest dropped).
MAX_BASELINES = 32
#: The friction's drift the filter over probes assumes: RMS [A] and correlation time [s]
#: (an Ornstein-Uhlenbeck process; 0.8 mA: 10 % of the emulated valve's 8 mN Coulomb
#: friction over 1 s, as valve_model/params.py states its drift; for another valve, the
#: spread of its probes over a run less their noise, and how far apart they decorrelate).
DRIFT_A = 0.8e-3
DRIFT_TIME_S = 1.0
#: A probe's noise about the friction's own change [A] over this many samples [1]; it
#: scales as one over the root of the samples a probe fits (measured on the emulated rig:
#: 0.32 mA over 0.1 s at 16 kHz, 0.76 mA over 0.1 s at 2 kHz, a flow profile's hold at
#: 0.20 MPa, 52 probes each).
PROBE_NOISE_A = 0.32e-3
PROBE_NOISE_SAMPLES = 1600
#: How much earlier a sample's coil current is than its position [samples]: the current a
#: sample reports is the one the driver held over the tick that ended with the position's
#: measurement, centred half a tick before it. Unaligned, at 2 kHz the 400 Hz dither's
#: phase shifts by 36 degrees and a probe read 0.55 of a change of the friction, at 16 kHz
#: 0.95 (the emulated valve, a rig without drifts, the friction scaled by hand).
CURRENT_DELAY_SAMPLES = 0.5


def adds_change(enabled, feedforward_mode, flow_profile):
    """
    Tell whether a trial adds the friction's change its hold probed.

    Only a mass-flow profile's trial (``flow_profile``) with the generalising feedforward
    (``feedforward_mode`` ``'general'``) and the tracking ``enabled``: the change is a
    correction of the basis's friction column, and the position references keep the
    paper's method. The controller, the offline bench and the evaluation's rows decide by
    this one rule.
    """
    return bool(enabled and feedforward_mode == 'general' and flow_profile)


#: A probe's figures: ``current_a`` the current in phase with the velocity ``g`` [A],
#: ``amplitude_m`` the position's first harmonic ``|Y|`` [m].
Quadrature = namedtuple('Quadrature', ['current_a', 'amplitude_m'])
_NONE = Quadrature(float('nan'), float('nan'))


def quadrature_current(positions_m, currents_a, frequency_hz, sample_rate_hz,
                       current_delay_samples=CURRENT_DELAY_SAMPLES):
    """
    Return the :data:`Quadrature` of a dithered hold: ``g`` [A] and ``|Y|`` [m].

    The first harmonics at ``frequency_hz`` of ``positions_m`` and ``currents_a`` (the
    same samples, oldest first) over the largest whole number of periods at the window's
    end, fitted by least squares with a mean and a linear trend (the hold's slow creep is
    no harmonic), the current's taken ``current_delay_samples`` earlier than the
    position's (:data:`CURRENT_DELAY_SAMPLES`); ``g = Im(I conj(Y)) / |Y|`` (module
    docstring). NaN for both where the window holds less than one period or a value that
    is not finite. (The fit's residuals are no measure of a probe's noise: they hold the
    friction's own harmonics, repeatable; taken for white noise they made a probe's error
    seven to nine times what the probes' spread about the friction's change was, which
    :data:`PROBE_NOISE_A` states.)
    """
    y = np.asarray(positions_m, dtype=float)
    i = np.asarray(currents_a, dtype=float)
    period = sample_rate_hz / frequency_hz
    n = int(math.floor(y.size / period + 1e-9) * period + 0.5)
    if n < period or n < 5 or not (np.all(np.isfinite(y[-n:])) and np.all(np.isfinite(i[-n:]))):
        return _NONE
    t = np.arange(n) - 0.5 * (n - 1)
    w = 2.0 * math.pi * frequency_hz / sample_rate_hz * t
    basis = np.stack([np.ones(n), t / n, np.cos(w), np.sin(w)], axis=1)
    # Least squares of both on mean, trend, cosine and sine; a cos + b sin is a - jb.
    (cos_y, cos_i), (sin_y, sin_i) = np.linalg.lstsq(
        basis, np.stack([y[-n:], i[-n:]], axis=1), rcond=None)[0][2:]
    big_y, big_i = complex(cos_y, -sin_y), complex(cos_i, -sin_i)
    lead = 2.0 * math.pi * frequency_hz / sample_rate_hz * current_delay_samples
    big_i *= complex(math.cos(lead), math.sin(lead))    # the current at the position's time
    amplitude = abs(big_y)
    if amplitude == 0.0:
        return Quadrature(float('nan'), 0.0)
    return Quadrature(float((big_i * big_y.conjugate()).imag / amplitude), float(amplitude))


class FrictionTracker:
    """
    The friction's change since a baseline, probed in each hold (module docstring).

    Parameters
    ----------
    sample_rate_hz : float
        The loop's rate [Hz].
    baseline_probes : int
        Probes that make a hold's baseline.
    max_change_a : float
        Largest change taken [A]; a larger one is refused.
    basis : ReferenceBasis, optional
        Whose :meth:`~poppet_valve_ros.controllers.basis_feedforward.ReferenceBasis.
        friction_shape` the change follows along a reference (default: the basis of the
        nominal plant at ``sample_rate_hz``).
    drift_a, drift_time_s : float
        The drift the filter over a hold's probes assumes: RMS [A], correlation time [s].
    probe_noise_a : float
        A probe's noise over :data:`PROBE_NOISE_SAMPLES` samples [A] (scaled to the
        samples each probe fits).

    Attributes
    ----------
    last_change_a : float or None
        The change the last probe gave, filtered [A] (None: that probe was refused).
    last_probe_a : float or None
        The same probe's change before the filter [A].
    refused : collections.Counter
        Probes refused, by reason.
    probes : int
        Probes taken.

    """

    def __init__(self, sample_rate_hz, baseline_probes=BASELINE_PROBES,
                 max_change_a=MAX_CHANGE_A, basis=None, drift_a=DRIFT_A,
                 drift_time_s=DRIFT_TIME_S, probe_noise_a=PROBE_NOISE_A):
        if not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0.0):
            raise ValveConfigError(f'sample_rate_hz must be > 0 Hz, got {sample_rate_hz!r}')
        if not (isinstance(baseline_probes, int) and baseline_probes >= 1):
            raise ValveConfigError(f'baseline_probes must be an int >= 1, got '
                                   f'{baseline_probes!r}')
        if not (math.isfinite(max_change_a) and max_change_a > 0.0):
            raise ValveConfigError(f'max_change_a must be > 0 A, got {max_change_a!r}')
        for name, value in (('drift_a', drift_a), ('drift_time_s', drift_time_s),
                            ('probe_noise_a', probe_noise_a)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValveConfigError(f'{name} must be > 0, got {value!r}')
        self.drift_a, self.drift_time_s = float(drift_a), float(drift_time_s)
        self.probe_noise_a = float(probe_noise_a)
        self.basis = ReferenceBasis(sample_rate_hz) if basis is None else basis
        self.sample_rate_hz = float(sample_rate_hz)
        self.baseline_probes = baseline_probes
        self.max_change_a = float(max_change_a)
        self._holds = []                # _Hold per hold visited, the newest last
        self.last_change_a = None
        self.last_probe_a = None
        self.refused = Counter()
        self.probes = 0

    def probe(self, upstream_pressure_pa, start_m, positions_m, currents_a, dither_hz,
              time_s):
        """
        Take the hold that just ended; return the friction's change since its baseline [A].

        ``positions_m`` and ``currents_a``: the hold's last samples, measured position [m]
        and coil current [A] of the same samples, oldest first, with a dither of
        ``dither_hz`` [Hz] (0: none); ``upstream_pressure_pa`` the hold's mean [Pa,
        absolute] and ``start_m`` the position held [m] key the baseline; ``time_s`` [s]
        the hold's end on the loop's clock. The probe adds to its baseline while that has
        fewer than ``baseline_probes``. Its change ``pi/4 (g - g_0)`` is filtered with the
        hold's earlier ones (a scalar Kalman filter [2]_ on the drift ``drift_a``,
        ``drift_time_s`` and the probe's noise ``probe_noise_a``, a probe over fewer
        samples noisier): what is returned. Returns None (and counts the reason in
        :attr:`refused`) where the window tells nothing: no dither, a value that is not
        finite (no current measured), a poppet that did not move with the dither, a change
        beyond ``max_change_a``.

        References
        ----------
        .. [2] R. E. Kalman, "A new approach to linear filtering and prediction problems",
           Journal of Basic Engineering 82(1), 1960.

        """
        self.last_probe_a = self.last_change_a = None
        if not 0.0 < dither_hz < 0.5 * self.sample_rate_hz:
            return self._refuse('no dither in the hold (or one at or above half the rate)')
        g, amplitude = quadrature_current(positions_m, currents_a, dither_hz,
                                          self.sample_rate_hz)
        if not math.isfinite(g):
            return self._refuse('no finite current and position over a dither period')
        if amplitude < MIN_AMPLITUDE_M:
            return self._refuse('the poppet did not move with the dither (stuck or on its seat)')
        hold = self._hold(float(upstream_pressure_pa), float(start_m))
        change = 0.25 * math.pi * (g - hold.baseline_a) if hold.count else 0.0
        if abs(change) > self.max_change_a:
            return self._refuse(f'a change beyond {self.max_change_a * 1e3:g} mA')
        self.probes += 1
        if hold.count < self.baseline_probes:
            hold.total_a += g
            hold.count += 1
        self.last_probe_a = change
        self.last_change_a = hold.filtered(change, float(time_s), self._noise_a2(
            len(positions_m)), self.drift_a, self.drift_time_s)
        return self.last_change_a

    def _noise_a2(self, samples):
        """Return a probe's noise variance over ``samples`` samples [A^2]."""
        return self.probe_noise_a ** 2 * PROBE_NOISE_SAMPLES / max(samples, 1)

    def feedforward(self, change_a, positions_m):
        """Return the feedforward of a change ``change_a`` [A] along a reference [A]."""
        return change_a * self.basis.friction_shape(positions_m)

    def baseline_a(self, upstream_pressure_pa, start_m):
        """Return the baseline ``g_0`` of a hold [A], or None before its first probe."""
        for hold in self._holds:
            if hold.matches(float(upstream_pressure_pa), float(start_m)) and hold.count:
                return hold.baseline_a
        return None

    def _hold(self, p, y):
        """Return the hold of pressure ``p`` and start ``y`` (the nearest; a new one)."""
        near = [h for h in self._holds if h.matches(p, y)]
        if near:
            return min(near, key=lambda h: abs(h.pressure_pa - p))
        hold = _Hold(p, y)
        self._holds.append(hold)
        if len(self._holds) > MAX_BASELINES:
            self._holds.pop(0)
        return hold

    def _refuse(self, reason):
        """Count a refused probe by ``reason``; return None (no change)."""
        self.refused[reason] += 1
        return None


@dataclass
class _Hold:
    """One hold's baseline and its drift estimate (the Kalman filter's state)."""

    pressure_pa: float
    start_m: float
    total_a: float = 0.0          # sum of the baseline's probes g [A]
    count: int = 0                # probes in the baseline
    estimate_a: float = 0.0       # the drift's estimate [A]
    variance_a2: float = 0.0      # its variance [A^2]
    time_s: float = None          # of the last probe [s]; None: none yet

    @property
    def baseline_a(self):
        """Return ``g_0``, the mean of the baseline's probes [A]."""
        return self.total_a / self.count

    def matches(self, p, y):
        """Tell whether a hold at pressure ``p`` [Pa] and start ``y`` [m] is this one."""
        return (abs(self.pressure_pa - p) <= PRESSURE_TOLERANCE * p
                and abs(self.start_m - y) <= POSITION_TOLERANCE_M)

    def filtered(self, change_a, time_s, noise_a2, drift_a, drift_time_s):
        """Return the drift estimate after a probe ``change_a``: predict, then update."""
        if self.time_s is None:
            estimate, variance = 0.0, drift_a ** 2
        else:
            a = math.exp(-max(0.0, time_s - self.time_s) / drift_time_s)
            estimate = a * self.estimate_a
            variance = a * a * self.variance_a2 + drift_a ** 2 * (1.0 - a * a)
        gain = variance / (variance + noise_a2)
        self.estimate_a = estimate + gain * (change_a - estimate)
        self.variance_a2 = (1.0 - gain) * variance
        self.time_s = time_s
        return self.estimate_a
