r"""
The static air force on the poppet, identified on the rig, and the feedback it asks for.

The air pushes on the poppet with the pressure force of eq. (3) and the flow force of eq. (4):
the jet's momentum, closing, and, above about 0.09 MPa, the thrust of the choked jet in the
seat gap, opening. Both parts of the flow force grow with the flow area, so with the
opening: where the opening force grows with the opening faster than the feedback's
stiffness ``K_f K_P`` holds it, the poppet is statically unstable (a negative stiffness)
and runs off; where it grows nearly that fast, the loop rings. On the emulated rig that
happens between about 0.05 and 0.25 mm from 0.2 MPa up: the openings a small mass flow at
a high pressure needs.

The coil current that holds the poppet still at ``y`` against the air, per unit of the
coil's force constant (:class:`AirForce`, a linear model in four coefficients):

.. math::

    i_s(y, p_1) = a_0 + a_1 (p_1 - p_2) + a_2\, \hat{\dot m}(y, p_1)
                  + a_3\, C(y) \max(0,\ b^* p_1 - p_2)

with ``\hat{\dot m}`` and ``C`` the identified flow characteristic's mass flow and sonic
conductance (ISO 6358), ``b* = 0.528`` the ideal nozzle's critical pressure ratio, ``p_2``
the ambient pressure: ``a_1`` the seat area of the pressure force of eq. (3), ``a_2`` the
jet's momentum per unit mass flow, ``a_3`` the share of the choked jet's thrust, ``a_0``
the offset (friction's share on a staircase run upward, a bias of the current). The
coefficients are fitted by least squares to the steady coil current at the plateaus of the
flow identification, where the poppet held still on feedback alone (:meth:`AirForce.fit`);
the model's form carries them to the openings the loop could not hold.

:meth:`AirForce.stiffness_gain` is the slope ``-di_s/dy`` where it is positive [A/m]:
added to the proportional gain of eq. (8) along the reference, ``s`` times (``u = C_FB e +
f + s k_s(r, p) e``), it cancels the negative stiffness at ``s = 1`` as identified, so the
loop keeps the stiffness ``K_f K_P`` the paper's gains give at low pressure, and stiffens
it beyond where the air destabilises it at ``s > 1`` (stiffness compensation, a gain
scheduled on the reference and the pressure; feedback, not feedforward: it acts on the
error). Off unless asked for: the paper's loop is eq. (8) alone.

:meth:`AirForce.pressure_gain` is ``di_s/dp_1`` [A/Pa]: the pressure feedforward adds
``g (di_s/dp_1)(r, p_init) (p_1 - p_init)`` to the feedforward of a trial, from the upstream
pressure measured at each sample (a measured disturbance, fed forward: the pressure sags
and rings at the supply line's resonance as the valve opens, Fig. 3 (b), and moved the
poppet by tens of micrometres at 0.15 MPa before the feedback answered).
"""

import dataclasses
import math

import numpy as np
from poppet_valve_ros.errors import ValveConfigError

#: Critical pressure ratio of an ideal nozzle (air, kappa = 1.4): a choked jet's exit
#: pressure is this share of the upstream pressure [1].
NOZZLE_CRITICAL_RATIO = 0.528
#: Step of the numerical slope of the model [m].
SLOPE_STEP_M = 2.0e-6
#: Half step of the central difference of the holding current in the upstream pressure [Pa].
PRESSURE_STEP_PA = 1.0e3
#: Upstream pressures this close count as one level of the fit [Pa].
PRESSURE_LEVEL_PA = 20_000.0


@dataclasses.dataclass(frozen=True)
class AirForce:
    """
    The holding current's model ``i_s(y, p_1)`` (module docstring) and its stiffness gain.

    Attributes
    ----------
    coefficients : tuple of float
        ``(a_0 [A], a_1 [A/Pa], a_2 [A s/kg], a_3 [A/(m^3/s)])``.
    characteristic : FlowCharacteristic
        The valve's identified flow characteristic.

    """

    coefficients: tuple
    characteristic: object

    def __post_init__(self):
        c = tuple(float(v) for v in self.coefficients)
        if len(c) != 4 or not all(math.isfinite(v) for v in c):
            raise ValveConfigError(f'the air force model needs 4 finite coefficients, got '
                                   f'{self.coefficients!r}')
        object.__setattr__(self, 'coefficients', c)

    def _columns(self, position_m, upstream_pressure_pa):
        flow = self.characteristic
        y = np.asarray(position_m, dtype=float)
        p1 = np.broadcast_to(np.asarray(upstream_pressure_pa, dtype=float), y.shape)
        p2 = flow.ambient_pressure_pa
        return np.stack([np.ones(y.shape), p1 - p2, flow.mass_flow(y, p1),
                         flow.conductance(y) * np.maximum(NOZZLE_CRITICAL_RATIO * p1 - p2,
                                                          0.0)], axis=-1)

    def current(self, position_m, upstream_pressure_pa):
        """Return the current that holds the poppet at the openings [m] [A]."""
        return self._columns(position_m, upstream_pressure_pa) @ np.asarray(self.coefficients)

    def stiffness_gain(self, position_m, upstream_pressure_pa):
        """
        Return the gain that cancels the air's negative stiffness there [A/m], >= 0.

        ``-di_s/dy`` (a central difference over ``SLOPE_STEP_M``) where positive, else 0:
        where the air already stiffens the poppet nothing is added.
        """
        y = np.asarray(position_m, dtype=float)
        low = np.maximum(y - SLOPE_STEP_M, 0.0)
        high = y + SLOPE_STEP_M
        slope = (self.current(high, upstream_pressure_pa)
                 - self.current(low, upstream_pressure_pa)) / (high - low)
        return np.maximum(-slope, 0.0)

    def pressure_gain(self, position_m, upstream_pressure_pa):
        """
        Return the holding current's sensitivity to the upstream pressure there [A/Pa].

        ``di_s/dp_1`` (a central difference over ``PRESSURE_STEP_PA``): the pressure force of
        eq. (3) and the jet's terms as the upstream pressure moves at a fixed opening. The
        controller's pressure feedforward adds it times the measured pressure's change.
        """
        p1 = np.asarray(upstream_pressure_pa, dtype=float)
        return (self.current(position_m, p1 + PRESSURE_STEP_PA)
                - self.current(position_m, p1 - PRESSURE_STEP_PA)) / (2.0 * PRESSURE_STEP_PA)

    def pressure_feedforward(self, gain, fade_pa=()):
        """
        Return the loop's pressure feedforward ``(r, p_init) -> g_k`` [A/Pa], or None if off.

        ``g_k = gain w(dP_init) (di_s/dp_1)(r_k, p_init)`` along the reference ``r`` [m] at
        the trial's absolute pressure ``p_init`` [Pa] (``ControlLoop.pressure_feedforward``);
        ``w`` is :func:`fade_weight` of ``fade_pa``, 1 at every pressure when it is empty.
        ``gain`` [1]: 1 as identified, 0 (or below) off.
        """
        fade = check_fade(fade_pa)
        if not math.isfinite(gain):
            raise ValveConfigError(f'the pressure feedforward gain must be finite, got {gain!r}')
        if gain <= 0.0:
            return None
        ambient = self.characteristic.ambient_pressure_pa

        def term(positions, p_init):
            weight = gain * fade_weight(fade, float(p_init) - ambient)
            return weight * self.pressure_gain(positions, p_init)
        return term

    @classmethod
    def fit(cls, characteristic, position_m, upstream_pressure_pa, current_a):
        """
        Fit the coefficients to steady samples; return ``(model, rms_a)``.

        Parameters
        ----------
        characteristic : FlowCharacteristic
            The flow characteristic identified from the same samples.
        position_m, upstream_pressure_pa, current_a : array_like
            Per steady plateau: opening [m], upstream pressure [Pa] (absolute), mean coil
            current [A].

        Raises
        ------
        ValveConfigError
            Fewer than 8 samples, or samples that leave a coefficient undetermined: the
            pressure force needs three pressure levels (``PRESSURE_LEVEL_PA`` apart), the
            thrust two of them with a choked jet (``b* p_1 > p_2``), besides the momentum.

        """
        y, p1, i = (np.asarray(a, dtype=float).ravel()
                    for a in (position_m, upstream_pressure_pa, current_a))
        if not (y.size == p1.size == i.size) or y.size < 8:
            raise ValveConfigError(f'the air force fit needs >= 8 samples of opening, '
                                   f'pressure and current, got {y.size}')
        p2 = characteristic.ambient_pressure_pa
        levels, choked = _levels(p1), _levels(p1[NOZZLE_CRITICAL_RATIO * p1 > p2])
        if levels < 3 or choked < 2:
            raise ValveConfigError(
                f'the samples leave the air force model undetermined: they hold {levels} '
                f'pressure levels, {choked} with a choked jet (above '
                f'{(p2 / NOZZLE_CRITICAL_RATIO - p2) / 1e6:.3f} MPa gauge); the fit needs 3 '
                'and 2')
        probe = cls((0.0, 0.0, 0.0, 0.0), characteristic)
        a = probe._columns(y, p1)
        scale = np.max(np.abs(a), axis=0)
        scale[scale == 0.0] = 1.0
        if np.linalg.matrix_rank(a / scale) < 4:
            raise ValveConfigError('the samples leave the air force model undetermined: '
                                   'they need several pressures above 0.09 MPa and openings')
        coefficients, *_ = np.linalg.lstsq(a / scale, i, rcond=None)
        model = cls(tuple(coefficients / scale), characteristic)
        rms = float(np.sqrt(np.mean((model.current(y, p1) - i) ** 2)))
        return model, rms


def check_fade(fade_pa):
    """
    Return the pressure feedforward's fade ``(start, full)`` [Pa], or () for none.

    Two pressure differences ``0 <= start < full``: the term is off at a ``dP_init`` at or
    below ``start`` and whole at or above ``full``, linear between (:func:`fade_weight`).
    Raises ValveConfigError for anything else, with the reason.
    """
    try:
        fade = tuple(float(v) for v in fade_pa)
    except (TypeError, ValueError):
        fade = (math.nan,)
    if not fade:
        return ()
    if len(fade) != 2 or not all(math.isfinite(v) for v in fade) \
            or not 0.0 <= fade[0] < fade[1]:
        raise ValveConfigError(f'the pressure feedforward fade must be [] or two pressure '
                               f'differences 0 <= start < full [Pa], got {list(fade_pa)!r}')
    return fade


def fade_weight(fade_pa, dp_init_pa):
    """
    Return the pressure feedforward's weight at ``dP_init`` [Pa]: 0 to 1 [1].

    0 at or below ``fade_pa[0]``, 1 at or above ``fade_pa[1]``, linear between; 1 when
    ``fade_pa`` is empty. Where the jet is not choked (below about 0.09 MPa on the emulated
    rig) and the supply line barely rings, the identified slope ``di_s/dp_1`` is not the
    air's, and the term doubled the position error of the mass-flow profiles at 0.05 MPa
    (doc/mass_flow.md): a fade scheduled on ``dP_init`` leaves it out there.
    """
    if not fade_pa:
        return 1.0
    start, full = fade_pa
    return float(min(max((dp_init_pa - start) / (full - start), 0.0), 1.0))


def _levels(pressures_pa):
    """Return how many levels the pressures form: runs apart by over ``PRESSURE_LEVEL_PA``."""
    p = np.sort(np.asarray(pressures_pa, dtype=float))
    return 0 if p.size == 0 else 1 + int(np.count_nonzero(np.diff(p) > PRESSURE_LEVEL_PA))
