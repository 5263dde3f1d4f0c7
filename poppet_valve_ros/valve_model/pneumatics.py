"""
Pneumatic relations of the supply path: ISO 6358 flow and line friction.

All pressures are absolute [Pa], mass flows [kg/s], temperatures [K].
"""

import math

import numpy as np

#: Specific gas constant of air [J/(kg K)].
R_AIR = 287.05
#: ISO 6358 reference density of air [kg/m^3] (ISO 8778 standard reference atmosphere).
RHO_0 = 1.185
#: ISO 6358 reference temperature [K].
T_0 = 293.15
#: Standard atmospheric pressure [Pa].
P_ATM = 101_325.0
#: Ratio of specific heats of air [1].
GAMMA_AIR = 1.4
#: Critical pressure ratio of an ideal nozzle, (2 / (gamma + 1))^(gamma / (gamma - 1)).
NOZZLE_CRITICAL_RATIO = (2.0 / (GAMMA_AIR + 1.0)) ** (GAMMA_AIR / (GAMMA_AIR - 1.0))


def choked_flux_per_area(temperature=T_0):
    """
    Choked mass flux of an ideal nozzle per upstream pressure [kg/(s m^2 Pa)] = [s/m].

    ``mdot = A p_u sqrt(gamma / (R T)) (2 / (gamma + 1))^((gamma + 1) / (2 (gamma - 1)))``;
    used to turn a sonic conductance into an effective flow area.
    """
    g = GAMMA_AIR
    return math.sqrt(g / (R_AIR * temperature)) * (2.0 / (g + 1.0)) ** (
        (g + 1.0) / (2.0 * (g - 1.0)))


def iso6358_mass_flow(conductance, p_up, p_down, critical_ratio, temperature=T_0):
    r"""
    Mass flow through a restriction in the sonic-conductance form of ISO 6358.

    .. math::

        \dot m = C \rho_0 p_u \sqrt{T_0 / T}\,
        \begin{cases} 1 & p_d/p_u \le b \\
        \sqrt{1 - \left(\frac{p_d/p_u - b}{1 - b}\right)^2} & \text{otherwise}
        \end{cases}

    Parameters
    ----------
    conductance : float
        Sonic conductance ``C`` [m^3/(s Pa)], >= 0.
    p_up, p_down : float
        Upstream and downstream absolute pressures [Pa]; flow is zero when
        ``p_down >= p_up`` (the valve exhausts to atmosphere, no reverse flow).
    critical_ratio : float within (0, 1)
        Critical pressure ratio ``b``.
    temperature : float
        Upstream temperature [K].

    Returns
    -------
    float
        Mass flow [kg/s], >= 0.

    """
    if conductance <= 0.0 or p_up <= p_down:
        return 0.0
    ratio = p_down / p_up
    flow = conductance * RHO_0 * p_up * math.sqrt(T_0 / temperature)
    if ratio <= critical_ratio:
        return flow
    x = (ratio - critical_ratio) / (1.0 - critical_ratio)
    return flow * math.sqrt(1.0 - x * x)


def iso6358_flow_factor(pressure_ratio, critical_ratio):
    """
    Return the ISO 6358 flow factor of a pressure ratio ``p_d / p_u`` [1] (arrays welcome).

    1 where the flow is choked (``ratio <= b``), the ellipse of :func:`iso6358_mass_flow`
    above, 0 from ``ratio >= 1`` on.
    """
    x = np.clip((np.asarray(pressure_ratio, dtype=float) - critical_ratio)
                / (1.0 - critical_ratio), 0.0, 1.0)
    return np.sqrt(1.0 - x * x)


def line_pressure_drop(mass_flow, density, laminar_resistance, turbulent_coefficient):
    """
    Friction pressure drop along the supply line [Pa], signed like ``mass_flow``.

    ``dp = R_lam q + K_turb q |q| / rho``: Hagen-Poiseuille plus a Darcy-Weisbach
    term written on mass flow (``K_turb = f l / (2 d A^2)``).

    Parameters
    ----------
    mass_flow : float
        Line mass flow ``q`` [kg/s].
    density : float
        Mean gas density in the line [kg/m^3], > 0.
    laminar_resistance : float
        ``R_lam`` [Pa s/kg].
    turbulent_coefficient : float
        ``K_turb`` [1/m^4].

    """
    return (laminar_resistance * mass_flow
            + turbulent_coefficient * mass_flow * abs(mass_flow) / density)
