r"""
The valve's flow characteristic, identified on the rig: mass flow from opening and pressure.

ISO 6358-1:2013 sonic-conductance form, eq. (1) and (2) of the standard:

.. math::

    \dot m = C(y)\, \rho_0\, p_1 \sqrt{T_0 / T_1}\; \varphi(p_2 / p_1), \qquad
    \varphi = \begin{cases} 1 & p_2/p_1 \le b \\
    \sqrt{1 - \left(\frac{p_2/p_1 - b}{1 - b}\right)^2} & \text{otherwise}
    \end{cases}

with the sonic conductance ``C(y)`` [m^3/(s Pa)] a map of the poppet opening ``y``
(non-decreasing: a wider opening passes no less air) and the critical pressure ratio ``b``,
both fitted (:meth:`FlowCharacteristic.fit`) to steady samples the rig measures:
opening, upstream pressure ``p_1`` and the mass-flow sensor's reading. ``p_2`` is the
ambient pressure (the valve exhausts to atmosphere); ``T_1 = T_0`` (no temperature sensor:
the supply air at the reference temperature, an assumption). The fit knows nothing of the
simulator: :func:`identify` runs a staircase of openings through the control loop at each
supply pressure and averages the end of every plateau. Standard library, numpy and scipy.

Between its knots the map is the monotone piecewise cubic Hermite interpolant of the knots'
conductances (PCHIP: F. N. Fritsch and R. E. Carlson, "Monotone piecewise cubic
interpolation", SIAM J. Numer. Anal. 17 (2), 1980), which stays non-decreasing where the
knots are. Near the seat the conductance bends sharply (it grows about as ``y^3`` on the
emulated valve below 0.1 mm): straight lines between knots 25 um apart missed it there by 4
to 9 % between the knots and by about 20 % at 0.05 mm (the fit trading one stretch against
the next), the cubic by 2.1 to 4.1 % from 0.06 mm up and 2.3 to 3.1 % at 0.04 to 0.06 mm
(seeds 1 to 3, identified up and down at the six table pressures above 0, against the
simulated valve's conductance).
"""

import dataclasses
import math

import numpy as np
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.references import multi_step
from poppet_valve_ros.valve_model.pneumatics import iso6358_flow_factor
from poppet_valve_ros.valve_model.pneumatics import RHO_0
from scipy.interpolate import PchipInterpolator
from scipy.optimize import least_squares
from scipy.optimize import nnls
from scipy.signal import lfilter

#: Critical pressure ratios the fit tries (ISO 6358 values of valves lie within).
CRITICAL_RATIOS = tuple(np.round(np.linspace(0.10, 0.70, 61), 3))
#: Flow below which a sample's error counts against this floor, not its own flow [kg/s].
FLOW_FLOOR_KG_S = 2.0e-5
#: Largest drift of the opening over a plateau's averaging window, the mean of its second
#: half against its first, of a steady sample [m] (position noise and dither average out).
STEADY_DRIFT_M = 3.0e-6
#: Largest standard deviation of the opening over a plateau's averaging window of a sample
#: the flow characteristic is fitted to [m] (:meth:`FlowSamples.held`). The dither and the
#: sensor's noise make 1.4 to 2.6 um; with feedback alone the poppet oscillates at some
#: openings at the higher pressures (std 4 to 100 um at 0.1 to 0.2 mm, 0.2 to 0.3 MPa, on
#: the emulated valve), where the readings' mean is no flow of the mean opening (the
#: conductance bends: a wide swing passes more on average).
STEADY_SPREAD_M = 3.0e-6
#: Openings of the identification [m]: dense where the flow grows with the opening (the
#: curtain area below the seat's), a few beyond, where it no longer does.
OPENINGS_M = tuple(np.round(np.arange(0.02, 0.47, 0.02), 5) * 1e-3) + (0.6e-3, 0.8e-3)
#: The identification's staircases [m]: one up through ``OPENINGS_M`` from the seat, one
#: down through them from the top, each a trial of its own: every opening reached from below
#: and from above, so friction's share of the holding current averages out
#: (:class:`~poppet_valve_ros.controllers.air_force.AirForce`). Split, each trial of
#: ``PLATEAU_S`` plateaus is 41,680 samples at 16 kHz, within a valve-loop program's 65,535
#: (one staircase up and down again would be 80,080).
UP_DOWN_STAIRCASES_M = (OPENINGS_M, tuple(reversed(OPENINGS_M)))
#: Length of a plateau of the identification's staircase [s], and the end of it that is
#: averaged [s]: six of the flow sensor's 100 Hz readings. Plateaus of 50 ms averaged over
#: their last 15 ms (one or two readings) left the conductance at the openings a flow
#: profile starts from (0.06 to 0.08 mm) up to 5.3 % off the simulated valve's on some
#: seeds; these, within 2.1 % (seeds 1 to 3, the six table pressures above 0).
PLATEAU_S = 0.1
AVERAGE_S = 0.06
#: Knots of the conductance map [m]: every 25 um where the conductance bends most.
KNOTS_M = tuple(np.round(np.arange(0.0, 0.26, 0.025), 5) * 1e-3) + (
    0.3e-3, 0.35e-3, 0.4e-3, 0.5e-3, 0.7e-3, 1.0e-3)
#: Points the map is tabulated at between its first and last knot (0.25 um apart over 1 mm):
#: the cubic's values there, straight between them.
TABLE_POINTS = 4097
#: Critical pressure ratios on either side of the straight-line fit's best that the cubic's
#: fit tries again (:meth:`FlowCharacteristic.fit`).
REFINED_RATIOS = 3
#: Time constants of the flow sensor's lag that :func:`fit_sensor_lag` tries [s].
SENSOR_LAGS_S = tuple(np.round(np.arange(0.0, 5.01e-3, 1.0e-4), 6))


@dataclasses.dataclass(frozen=True)
class FlowCharacteristic:
    """
    Sonic conductance over the opening and the critical pressure ratio of the valve.

    Attributes
    ----------
    knots_m : tuple of float
        Openings of the conductance map [m], increasing, the first at the seat (0).
    conductances : tuple of float
        ``C`` at each knot [m^3/(s Pa)], non-negative and non-decreasing; between knots the
        monotone cubic (PCHIP) through them, tabulated at ``TABLE_POINTS`` openings.
    critical_ratio : float within (0, 1)
        ISO 6358 ``b`` [1].
    ambient_pressure_pa : float
        Downstream (exhaust) pressure [Pa] (absolute).
    sensor_time_constant_s : float
        First-order lag of the flow sensor the characteristic is compared with [s]
        (:meth:`sensed`, :func:`fit_sensor_lag`; 0: none). The characteristic itself is
        the steady flow through the valve; the lag only says how the sensor reads it.

    """

    knots_m: tuple
    conductances: tuple
    critical_ratio: float
    ambient_pressure_pa: float = 101_325.0
    sensor_time_constant_s: float = 0.0

    def __post_init__(self):
        y = np.asarray(self.knots_m, dtype=float)
        c = np.asarray(self.conductances, dtype=float)
        if y.ndim != 1 or y.size < 2 or c.shape != y.shape or not np.all(np.isfinite(y)) \
                or not np.all(np.isfinite(c)) or np.any(np.diff(y) <= 0.0):
            raise ValveConfigError(f'a flow characteristic needs >= 2 increasing knots and a '
                                   f'conductance at each, got {self.knots_m!r} and '
                                   f'{self.conductances!r}')
        if np.any(c < 0.0) or np.any(np.diff(c) < 0.0):
            raise ValveConfigError(f'conductances must be >= 0 and non-decreasing, got '
                                   f'{self.conductances!r}')
        if not 0.0 < self.critical_ratio < 1.0:
            raise ValveConfigError(f'critical_ratio must be within (0, 1), got '
                                   f'{self.critical_ratio!r}')
        if not (math.isfinite(self.ambient_pressure_pa) and self.ambient_pressure_pa > 0.0):
            raise ValveConfigError(f'ambient_pressure_pa must be > 0 Pa, got '
                                   f'{self.ambient_pressure_pa!r}')
        if not (math.isfinite(self.sensor_time_constant_s)
                and self.sensor_time_constant_s >= 0.0):
            raise ValveConfigError(f'sensor_time_constant_s must be >= 0 s, got '
                                   f'{self.sensor_time_constant_s!r}')
        object.__setattr__(self, 'knots_m', tuple(float(v) for v in y))
        object.__setattr__(self, 'conductances', tuple(float(v) for v in c))
        table_y, table_c = _tabulated(y, c)
        object.__setattr__(self, '_table_y', table_y)
        object.__setattr__(self, '_table_c', table_c)

    def conductance(self, position_m):
        """Return ``C(y)`` [m^3/(s Pa)] (the end knots' values beyond them)."""
        return np.interp(position_m, self._table_y, self._table_c)

    def _pressure_term(self, upstream_pressure_pa):
        """Return ``rho_0 p_1 phi(p_2/p_1)`` [kg/m^3 Pa]: 0 where no air flows out."""
        return _pressure_term(upstream_pressure_pa, self.critical_ratio,
                              self.ambient_pressure_pa)

    def mass_flow(self, position_m, upstream_pressure_pa):
        """Return the mass flow [kg/s] at the openings [m] and upstream pressures [Pa]."""
        return self.conductance(position_m) * self._pressure_term(upstream_pressure_pa)

    def flow_gain(self, position_m, upstream_pressure_pa):
        """
        Return ``d q_m / d y`` [kg/s per m] at the openings [m] and upstream pressures [Pa].

        The slope of the conductance map (of its table: the stretch that starts at or below
        the opening; 0 beyond the last knot) times the pressure term: how much flow a
        micrometre of position error costs there.
        """
        y, c = self._table_y, self._table_c
        slopes = np.append(np.diff(c) / np.diff(y), 0.0)
        at = np.clip(np.searchsorted(y, np.asarray(position_m, dtype=float), side='right') - 1,
                     0, y.size - 1)
        return slopes[at] * self._pressure_term(upstream_pressure_pa)

    def sensed(self, position_m, upstream_pressure_pa, sample_rate_hz):
        """
        Return the flow sensor's reading the characteristic predicts along a trace [kg/s].

        :meth:`mass_flow` at every sample of the openings [m] and upstream pressures [Pa]
        (sampled at ``sample_rate_hz`` [Hz]), through the sensor's first-order lag
        ``sensor_time_constant_s`` (steady at the first sample; no lag: the estimate).
        """
        flow = np.asarray(self.mass_flow(position_m, upstream_pressure_pa), dtype=float)
        return self.as_sensed(flow, sample_rate_hz)

    def as_sensed(self, mass_flow_kg_s, sample_rate_hz):
        """
        Return a flow trace [kg/s] as the sensor reads it: through its identified lag.

        The first-order lag ``sensor_time_constant_s``, steady at the first sample, over a
        trace sampled at ``sample_rate_hz`` [Hz] (no lag: the trace as it is). A flow
        profile through it is what a sensor with that lag would read of a flow that
        followed the profile exactly: what its readings are compared with.
        """
        return _lagged(np.asarray(mass_flow_kg_s, dtype=float), self.sensor_time_constant_s,
                       sample_rate_hz)

    def opening(self, mass_flow_kg_s, upstream_pressure_pa):
        """
        Return the opening [m] that passes ``mass_flow_kg_s`` at ``upstream_pressure_pa``.

        The inverse of :meth:`mass_flow` over the map: the smallest opening of the needed
        conductance, clipped to the knots (a flow beyond the widest opening asks for it);
        the seat where no air can flow.
        """
        term = self._pressure_term(upstream_pressure_pa)
        flow = np.maximum(np.asarray(mass_flow_kg_s, dtype=float), 0.0)
        needed = np.divide(flow, term, out=np.zeros(np.broadcast(flow, term).shape),
                           where=term > 0.0)
        c, y = self._table_c, self._table_y
        keep = np.concatenate([[True], np.diff(c) > 0.0])   # a flat stretch: its start
        return np.interp(needed, c[keep], y[keep])

    @classmethod
    def fit(cls, position_m, upstream_pressure_pa, mass_flow_kg_s, knots_m=KNOTS_M,
            ambient_pressure_pa=101_325.0, ratios=CRITICAL_RATIOS, smoothing=3e-4):
        """
        Fit the map and ``b`` to steady samples; return ``(characteristic, rms_rel)``.

        The error fitted is ``(estimate - measured) / max(measured, FLOW_FLOOR_KG_S)``,
        with a light penalty on the map's curvature. The map keeps the knots of
        ``knots_m`` that have a sample between their neighbours (the first and the last
        always): a stretch without samples (openings the loop could not hold steady) is
        bridged by the cubic between the knots on either side, not left to knots that
        nothing fixes (flat stretches, whose inverse would jump). First, for each ``b`` of
        ``ratios``, a map straight between the knots by non-negative least squares (the
        conductances' increments are the unknowns, so the map cannot fall); then, at the
        best ``b`` and the ``REFINED_RATIOS`` on either side of it, the monotone cubic
        through the knots (the class's map) by bounded least squares from that start. The
        ``b`` of the smallest error wins; ``rms_rel`` is its RMS of the relative error [1].

        Raises
        ------
        ValveConfigError
            For fewer samples than knots, non-finite samples, or knots out of order.

        """
        y, p1, q = (np.asarray(a, dtype=float).ravel()
                    for a in (position_m, upstream_pressure_pa, mass_flow_kg_s))
        knots = np.asarray(knots_m, dtype=float)
        if not (y.size == p1.size == q.size) or y.size < knots.size:
            raise ValveConfigError(f'need as many samples of opening, pressure and flow, at '
                                   f'least one per knot ({knots.size}), got {y.size}, '
                                   f'{p1.size} and {q.size}')
        if not all(np.all(np.isfinite(a)) for a in (y, p1, q)):
            raise ValveConfigError('flow samples must be finite')
        if knots.ndim != 1 or knots.size < 2 or not np.all(np.isfinite(knots)) \
                or np.any(np.diff(knots) <= 0.0):
            raise ValveConfigError(f'knots must be >= 2, finite and increasing, got '
                                   f'{knots_m!r}')
        knots = _supported(knots, y)
        # Hat functions of the knots, then their running sums: C = hats @ cumsum(d), d >= 0.
        hats = np.stack([np.interp(y, knots, np.eye(knots.size)[k])
                         for k in range(knots.size)], axis=1)
        ramps = hats @ np.tril(np.ones((knots.size, knots.size)))
        weight = 1.0 / np.maximum(q, FLOW_FLOOR_KG_S)
        # Smoothness: the increments per metre change little from one knot to the next
        # (a light penalty on the map's curvature), so a stretch with few samples follows
        # its neighbours instead of jumping.
        spans = np.diff(knots)
        per_span = np.diag(np.concatenate([[1.0], np.mean(spans) / spans]))
        curvature = smoothing * np.sqrt(y.size) * (
            np.eye(knots.size, k=1)[:-1] - np.eye(knots.size)[:-1]) @ per_span
        curvature[0] = 0.0               # the seat's leak: no slope before it
        ratios = [float(b) for b in ratios]
        straight = []
        for b in ratios:
            term = _pressure_term(p1, b, ambient_pressure_pa)
            a = ramps * (term * weight)[:, None]
            scale = np.max(np.abs(a)) or 1.0
            rows = np.vstack([a / scale, curvature])
            steps, _ = nnls(rows, np.concatenate([q * weight, np.zeros(knots.size - 1)]))
            steps = steps / scale
            err = float(np.sqrt(np.mean((ramps @ steps * term - q) ** 2 * weight ** 2)))
            straight.append((err, steps))
        first = int(np.argmin([err for err, _ in straight]))
        start = straight[first][1]
        unit = float(np.sum(start)) or 1.0       # the increments in units of the full map
        x0 = np.maximum(start / unit, 1e-9)      # none flat: every increment can move
        y_in = np.clip(y, knots[0], knots[-1])
        best = None
        for j in range(max(0, first - REFINED_RATIOS),
                       min(len(ratios), first + REFINED_RATIOS + 1)):
            term = _pressure_term(p1, ratios[j], ambient_pressure_pa)

            def residual(x, term=term):
                flow = PchipInterpolator(knots, np.cumsum(x) * unit)(y_in) * term
                return np.concatenate([(flow - q) * weight, curvature @ x])

            solved = least_squares(residual, x0, bounds=(0.0, np.inf), x_scale='jac')
            err = float(np.sqrt(np.mean(solved.fun[:y.size] ** 2)))
            if best is None or err < best[0]:
                best = (err, np.cumsum(solved.x) * unit, ratios[j])
        err, c, b = best
        return cls(tuple(knots), tuple(c), b, ambient_pressure_pa), err


def _supported(knots, positions):
    """Return the knots with a sample strictly between their neighbours, and both ends."""
    below = np.concatenate([[-np.inf], knots[:-1]])
    above = np.concatenate([knots[1:], [np.inf]])
    y = np.sort(positions)
    count = np.searchsorted(y, above, side='left') - np.searchsorted(y, below, side='right')
    keep = count > 0
    keep[0] = keep[-1] = True
    return knots[keep]


def _pressure_term(upstream_pressure_pa, critical_ratio, ambient_pressure_pa):
    """Return ``rho_0 p_1 phi(p_2/p_1)`` [kg/m^3 Pa] for a ``b``: 0 where no air flows out."""
    p1 = np.maximum(np.asarray(upstream_pressure_pa, dtype=float), 1.0)
    ratio = ambient_pressure_pa / p1
    factor = iso6358_flow_factor(ratio, critical_ratio)
    return np.where(ratio < 1.0, RHO_0 * p1 * factor, 0.0)


def _tabulated(knots_m, conductances):
    """Return the map's table ``(openings [m], conductances)``: the PCHIP at TABLE_POINTS."""
    y = np.linspace(knots_m[0], knots_m[-1], TABLE_POINTS)
    c = np.asarray(PchipInterpolator(knots_m, conductances)(y), dtype=float)
    y[-1], c[0], c[-1] = knots_m[-1], conductances[0], conductances[-1]
    # PCHIP keeps the knots' order; the running maximum only irons out rounding.
    return y, np.maximum.accumulate(np.maximum(c, 0.0))


#: Lags of the flow sensor a :class:`SensedEstimate` keeps samples for: what it leaves out
#: of the history weighs exp(-8), 3e-4, of a change.
HISTORY_LAGS = 8
#: Longest history a :class:`SensedEstimate` keeps [samples].
MAX_HISTORY = 65_536


class SensedEstimate:
    """
    The reading the flow sensor should show now, from the newest samples [kg/s].

    A running :meth:`FlowCharacteristic.sensed`: :meth:`add` takes each sample of the
    opening and the upstream pressure as it comes (the loop's, or the valve's telemetry),
    :meth:`value` is the characteristic's estimate through the sensor's lag at the newest
    of them, what a reading of that moment is compared with. The history spans
    :data:`HISTORY_LAGS` lags; without a lag it is the newest sample's estimate.

    Parameters
    ----------
    characteristic : FlowCharacteristic
        The identified characteristic, with the sensor's lag
        (``sensor_time_constant_s`` [s]).
    sample_rate_hz : float
        Rate of the samples :meth:`add` takes [Hz].

    """

    def __init__(self, characteristic, sample_rate_hz):
        if not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0.0):
            raise ValveConfigError(f'sample_rate_hz must be > 0 Hz, got {sample_rate_hz!r}')
        self.characteristic = characteristic
        self.sample_rate_hz = float(sample_rate_hz)
        n = min(MAX_HISTORY, 1 + math.ceil(
            HISTORY_LAGS * characteristic.sensor_time_constant_s * sample_rate_hz))
        self._positions = np.full(n, math.nan)
        self._pressures = np.full(n, math.nan)
        self._next = 0
        self._count = 0

    def add(self, position_m, upstream_pressure_pa):
        """Take the newest sample: opening [m], upstream pressure [Pa] (absolute)."""
        i = self._next
        self._positions[i] = position_m
        self._pressures[i] = upstream_pressure_pa
        self._next = (i + 1) % self._positions.size
        if self._count < self._positions.size:
            self._count += 1

    def value(self):
        """
        Return the sensor's expected reading at the newest sample [kg/s].

        NaN before the first sample, or while a sample of the history is not finite.
        """
        n = self._positions.size
        if self._count == 0:
            return math.nan
        order = np.arange(self._next - self._count, self._next) % n
        y, p = self._positions[order], self._pressures[order]
        if not (np.all(np.isfinite(y)) and np.all(np.isfinite(p))):
            return math.nan
        return float(self.characteristic.sensed(y, p, self.sample_rate_hz)[-1])


def _lagged(signal, time_constant_s, sample_rate_hz):
    """Return ``signal`` through a first-order lag, steady at its first sample."""
    if time_constant_s <= 0.0 or signal.size == 0:
        return signal
    a = math.exp(-1.0 / (sample_rate_hz * time_constant_s))
    return lfilter([1.0 - a], [1.0, -a], signal, zi=[a * signal[0]])[0]


def fit_sensor_lag(characteristic, traces, sample_rate_hz, lags_s=SENSOR_LAGS_S):
    """
    Fit the flow sensor's first-order lag to whole trials; return ``(lag_s, rms_kg_s)``.

    For each lag of ``lags_s`` [s], the RMS over every reading of the trials of the
    characteristic's :meth:`~FlowCharacteristic.sensed` flow minus the reading; the lag of
    the least wins. The steady plateaus fitted the characteristic; the transients between
    them, where the flow changes faster than the sensor follows, fit the lag (the readings
    are sparse, 100 Hz on the bus, but each trial has dozens of steps at every phase).

    Parameters
    ----------
    characteristic : FlowCharacteristic
        The fitted characteristic (its own lag is ignored).
    traces : sequence of (position_m, upstream_pressure_pa, mass_flow_kg_s)
        Per trial, per sample: opening [m], upstream pressure [Pa], the sensor's reading
        [kg/s] (NaN where none reached the host).
    sample_rate_hz : float
        Rate of the traces [Hz].
    lags_s : sequence of float
        The lags tried [s], each >= 0.

    Raises
    ------
    ValveConfigError
        No reading in the traces.

    """
    estimates, readings = [], []
    for y, p1, q in traces:
        q = np.asarray(q, dtype=float)
        estimates.append(np.asarray(characteristic.mass_flow(y, p1), dtype=float))
        readings.append(q)
    if not any(np.any(np.isfinite(q)) for q in readings):
        raise ValveConfigError('no flow reading in the traces: the sensor lag is not '
                               'identified')
    best = None
    for lag in lags_s:
        err = np.concatenate([(_lagged(e, float(lag), sample_rate_hz) - q)[np.isfinite(q)]
                              for e, q in zip(estimates, readings)])
        rms = float(np.sqrt(np.mean(err ** 2)))
        if best is None or rms < best[1]:
            best = (float(lag), rms)
    return best


@dataclasses.dataclass(frozen=True)
class FlowSamples:
    """
    Steady samples of an identification: one per plateau and pressure.

    Attributes
    ----------
    position_m, upstream_pressure_pa, mass_flow_kg_s : numpy.ndarray
        Mean over the end of each plateau of the measured opening [m], upstream pressure
        [Pa] (absolute) and the flow sensor's reading [kg/s].
    supply_mpa : numpy.ndarray
        Supply pressure (gauge) the sample was taken at [MPa].
    trials : int
        Trials the identification ran.
    unsteady : int
        Plateaus left out: the opening still drifted by more than ``STEADY_DRIFT_M`` at
        their end, or the sensor sent no reading there.
    current_a : numpy.ndarray or None
        Mean coil current over the same window [A] (what holds the poppet there: the
        :class:`~poppet_valve_ros.controllers.air_force.AirForce` fit); NaN where the
        bench's records do not carry it.
    traces : tuple
        Per trial ``(position_m, upstream_pressure_pa, mass_flow_kg_s)``, every sample
        (the readings NaN where none came): the transients that fit the sensor's lag
        (:func:`fit_sensor_lag`).
    swing_m : numpy.ndarray or None
        Standard deviation of the opening over each sample's window [m]: beyond
        ``STEADY_SPREAD_M`` the poppet swung there (:meth:`held` leaves it out).

    """

    position_m: np.ndarray
    upstream_pressure_pa: np.ndarray
    mass_flow_kg_s: np.ndarray
    supply_mpa: np.ndarray
    trials: int
    unsteady: int = 0
    current_a: np.ndarray = None
    traces: tuple = ()
    swing_m: np.ndarray = None

    def held(self, max_swing_m=STEADY_SPREAD_M):
        """
        Return the samples where the poppet held still: a swing within ``max_swing_m`` [m].

        What the flow characteristic is fitted to: where the poppet swings the readings'
        mean is no flow of the mean opening (the conductance bends). The coil current's
        mean there still balances the mean force, so the air force keeps them (the whole
        samples). Without ``swing_m``, all of them.
        """
        if self.swing_m is None:
            return self
        keep = np.asarray(self.swing_m) <= max_swing_m
        current = None if self.current_a is None else np.asarray(self.current_a)[keep]
        return dataclasses.replace(
            self, position_m=self.position_m[keep],
            upstream_pressure_pa=self.upstream_pressure_pa[keep],
            mass_flow_kg_s=self.mass_flow_kg_s[keep], supply_mpa=self.supply_mpa[keep],
            current_a=current, swing_m=np.asarray(self.swing_m)[keep])

    @property
    def swinging(self):
        """int: samples where the poppet swung beyond ``STEADY_SPREAD_M``."""
        return 0 if self.swing_m is None else int(np.sum(np.asarray(self.swing_m)
                                                         > STEADY_SPREAD_M))


def staircase_spec(openings_m, plateau_s, rise_s):
    """
    Return the identification reference as a ``multi`` reference mapping (SI units).

    From the seat up through ``openings_m`` [m], a plateau of ``plateau_s`` [s] each, rises
    of ``rise_s`` [s]: what the controller's ``reference.*`` take through ROS.
    """
    levels = [0.0] + [float(v) for v in openings_m]
    times = [plateau_s * (i + 1) for i in range(len(openings_m))]
    return {'type': 'multi', 'levels': levels, 'times': times, 'rise_time': float(rise_s),
            'duration': plateau_s * len(levels) + rise_s}


def staircase(openings_m, plateau_s, rise_s, sample_rate_hz):
    """Return the identification reference: from the seat up through ``openings_m`` [m]."""
    spec = staircase_spec(openings_m, plateau_s, rise_s)
    return multi_step(spec['levels'], spec['times'], spec['rise_time'], spec['duration'],
                      sample_rate_hz, name='flow identification')


def plateau_windows(n_openings, plateau_s, average_s, sample_rate_hz):
    """
    Return the samples a staircase's plateaus are averaged over: one slice per plateau.

    The last ``average_s`` [s] (at least a sample) of each plateau of ``plateau_s`` [s] of
    :func:`staircase` (which holds the start for one plateau first), at ``sample_rate_hz``
    [Hz]: what :func:`identify` averages, and what a check of it compares over.
    """
    n_avg = max(1, int(round(average_s * sample_rate_hz)))
    ends = (int(round(plateau_s * (i + 2) * sample_rate_hz)) for i in range(n_openings))
    return [slice(end - n_avg, end) for end in ends]


def identify(bench, supply_mpa, staircases_m=(OPENINGS_M,), plateau_s=PLATEAU_S,
             average_s=AVERAGE_S, rise_s=0.005):
    """
    Run the identification on a bench: one trial per staircase and supply pressure.

    The bench (:class:`~poppet_valve_ros.experiment.offline.OfflineBench`, the ROS bench
    of :mod:`poppet_valve_ros.experiment.stack`, or one with their interface:
    ``set_supply``, ``set_reference``, ``run_trial`` and ``last_mass_flow``, the flow
    sensor's reading per sample of the last trial, NaN where it sent none) follows each
    staircase of ``staircases_m`` (a sequence of sequences of openings [m], each from the
    seat through its openings: :func:`staircase`) with feedback alone; the last
    ``average_s`` of every plateau gives one sample: the means of the opening, the upstream
    pressure, the readings and the coil current there, and the opening's swing (its
    standard deviation: :meth:`FlowSamples.held`). A plateau whose opening still drifts
    (``STEADY_DRIFT_M``), or without a reading, is left out. The whole trials are kept too
    (``traces``: the sensor's lag), in the order they ran: per pressure, each staircase.

    Returns
    -------
    FlowSamples

    """
    rate = bench.config.sample_rate_hz
    stairs = [tuple(openings) for openings in staircases_m]
    if not stairs or not all(stairs):
        raise ValveConfigError('the identification needs at least one staircase of openings')
    rows, unsteady, traces = [], 0, []
    for p in supply_mpa:
        bench.set_supply(p * 1e6)
        for openings in stairs:
            reference = staircase(openings, plateau_s, rise_s, rate)
            bench.set_reference(reference, staircase_spec(openings, plateau_s, rise_s))
            record = bench.run_trial(table=None, feedforward=np.zeros(len(reference)))
            flow = np.asarray(bench.last_mass_flow, dtype=float)
            n = min(flow.size, len(record.position))
            traces.append((np.asarray(record.position[:n]),
                           np.asarray(record.upstream_pressure[:n]), flow[:n]))
            for window in plateau_windows(len(openings), plateau_s, average_s, rate):
                first, second = np.array_split(record.position[window], 2)
                readings = flow[window][np.isfinite(flow[window])]
                drift = abs(float(np.mean(second) - np.mean(first))) if second.size else 0.0
                if drift > STEADY_DRIFT_M or readings.size == 0:
                    unsteady += 1        # still moving (flow and opening out of step), unread
                    continue
                rows.append((float(np.mean(record.position[window])),
                             float(np.mean(record.upstream_pressure[window])),
                             float(np.mean(readings)), float(p),
                             float(np.mean(record.current[window])),
                             float(np.std(record.position[window]))))
    y, p1, q, supply, i, swing = (np.array(col) for col in zip(*rows)) if rows \
        else [np.zeros(0)] * 6
    return FlowSamples(y, p1, q, supply, len(traces), unsteady, i, tuple(traces), swing)
