"""
The simulated valve: poppet, coil, friction, pneumatic supply and sensors.

State ``x`` and its units (integrated with semi-implicit Euler at
``ValveParams.physics_rate_hz`` or faster, in whole sub-steps of a control tick):

======================  =========  ==================================================
state                   unit       equation / source
======================  =========  ==================================================
``y``                   m          poppet position, eq. (3); seat at 0, stop at stroke
``v``                   m/s        poppet velocity, eq. (3)
``p_tank``              Pa (abs)   38 L buffer tank (Sec. VI-A), isothermal mass balance
``q_line``              kg/s       tank-to-valve line flow, lumped inertance + friction
``p_in``                Pa (abs)   inlet volume at the valve = sensed upstream pressure
``mdot_reg``            kg/s       regulator flow, first-order lag (slow regulator)
======================  =========  ==================================================

Input ``u``: coil current command [A], applied after the dead time of eq. (7) and
clipped at the current limit (the current loop itself is taken as ideal, Sec. VI-B).

Forces on the poppet (eq. 3-4, opening positive):

- ``Kf i``: coil force;
- ``-(p_in - p_atm) pi r^2``: pressure force ``dP pi r^2`` of eq. (3), computed from
  the *instantaneous* inlet pressure, so its static part is ``dP_init pi r^2`` and the
  drop and ringing of the supply when the valve opens fast form the dynamic part;
- ``-c mdot``: jet momentum (flow) force, part of ``F_flow`` of eq. (4);
- ``+kappa max(0, b* p_in - p_atm) A_eff(y)``: pressure thrust of the choked,
  under-expanded jet in the seat gap (``b*`` the ideal-nozzle critical ratio, ``A_eff``
  the effective area of the sonic conductance); zero below about 0.09 MPa and growing
  with pressure above, the other part of ``F_flow``;
- friction: viscous ``D v`` plus Coulomb/Stribeck stick-slip (Karnopp model).

Nothing in here is scripted in time: every disturbance the controller sees comes from
these equations.
"""

from collections import namedtuple
import math
import random

from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.valve_model.params import ValveParams
from poppet_valve_ros.valve_model.pneumatics import (
    choked_flux_per_area, iso6358_mass_flow, line_pressure_drop, NOZZLE_CRITICAL_RATIO,
    R_AIR, RHO_0, T_0)

#: One sample of the firmware's sensors, as the valve reports it.
ValveMeasurement = namedtuple('ValveMeasurement', [
    'tick',                  # control tick index (int)
    'position_m',            # measured poppet position [m]
    'velocity_m_s',          # firmware velocity estimate [m/s]
    'coil_current_a',        # measured coil current [A]
    'upstream_pressure_pa',  # measured absolute pressure at the valve inlet [Pa]
    'supply_pressure_pa',    # measured absolute tank pressure [Pa]
    'mass_flow_kg_s',        # measured mass flow through the valve [kg/s]
])


class SimulatedValve:
    """
    Simulated position-controlled poppet valve with its pneumatic supply.

    Parameters
    ----------
    params : ValveParams, optional
        Physical parameters; defaults are the calibrated ones.
    sample_rate_hz : float
        Control tick rate [Hz]; each :meth:`step` advances ``1/sample_rate_hz`` s.
    seed : int
        Seed of the noise and drift generators; equal seeds give equal traces.

    Examples
    --------
    >>> valve = SimulatedValve(seed=1)
    >>> valve.reset(supply_gauge_pa=250_000.0, position_m=5e-5)
    >>> m = valve.step(0.0)
    >>> round(m.upstream_pressure_pa / 1e5, 1)
    3.5

    """

    def __init__(self, params=None, sample_rate_hz=16_000.0, seed=0):
        self.params = params if params is not None else ValveParams()
        if not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0):
            raise ValveConfigError(f'sample_rate_hz must be > 0 Hz, got {sample_rate_hz!r}')
        self.sample_rate_hz = float(sample_rate_hz)
        self.substeps = max(1, math.ceil(self.params.physics_rate_hz / self.sample_rate_hz
                                         - 1e-9))
        self.delay_ticks = int(round(self.params.poppet.dead_time * self.sample_rate_hz))
        self.seed = seed
        self._derive_constants()
        self.reset()

    # -- set-up --------------------------------------------------------------------------

    def _derive_constants(self):
        pp, sp = self.params.poppet, self.params.supply
        self._area = math.pi * pp.seat_radius ** 2
        line_area = math.pi * sp.line_diameter ** 2 / 4.0
        self._line_inertance_inv = line_area / sp.line_length        # [m]
        # Hagen-Poiseuille on mass flow: dp = r_lam q / rho  [Pa kg/m^3 per kg/s].
        self._r_lam = 32.0 * sp.gas_viscosity * sp.line_length / (
            sp.line_diameter ** 2 * line_area)
        self._k_turb = sp.line_friction_factor * sp.line_length / (
            2.0 * sp.line_diameter * line_area ** 2)                 # [1/m^4]
        self._rt = R_AIR * sp.temperature
        self._flow_scale = RHO_0 * math.sqrt(T_0 / sp.temperature)
        # Effective area per sonic conductance [m^2 per m^3/(s Pa)].
        self._area_per_conductance = self._flow_scale / choked_flux_per_area(sp.temperature)

    def reset(self, supply_gauge_pa=0.0, position_m=0.0, seed=None):
        """
        Put the valve at rest at ``position_m`` with the supply in steady state.

        Parameters
        ----------
        supply_gauge_pa : float
            Regulator setpoint, gauge [Pa] (0 = ports open, no air force).
        position_m : float
            Initial poppet position [m] within the stroke.
        seed : int, optional
            New seed; by default the generators restart from the constructor's seed.

        """
        pp = self.params.poppet
        if not 0.0 <= position_m <= pp.stroke:
            raise ValveConfigError(f'position_m must be within [0, {pp.stroke}] m, got '
                                   f'{position_m!r}')
        if seed is not None:
            self.seed = seed
        self._rng = random.Random(self.seed)
        self.tick = 0
        self.supply_setpoint_gauge_pa = float(supply_gauge_pa)
        self._supply_offset = 0.0
        self._friction_scale = 1.0
        self.y = float(position_m)
        self.v = 0.0
        self._commands = [0.0] * (self.delay_ticks + 1)
        self._cmd_index = 0
        self.coil_current = 0.0
        self.p_tank, self.q_line, self.p_in = self._steady_supply(position_m)
        self.mdot_reg = self.q_line
        self.mass_flow = self.q_line
        self._v_est = 0.0
        self._y_meas_last = self._measure_position()
        # The flow sensor draws its noise from a generator of its own: the other sensors'
        # and the drifts' draws, and so every trial, are those of a rig without it.
        self._flow_rng = random.Random('%s flow sensor' % (self.seed,))
        self._flow_lagged = self.mass_flow
        self._flow_beta = math.exp(-1.0 / (self.sample_rate_hz
                                           * self.params.sensors.flow_time_constant))

    def _conductance(self, y):
        sp = self.params.supply
        sn = (y / sp.curtain_opening) ** sp.conductance_exponent
        return sp.leak_conductance + sp.full_conductance * sn / (
            1.0 + sn ** sp.knee_sharpness) ** (1.0 / sp.knee_sharpness)

    def _steady_supply(self, y):
        """Steady tank pressure, line flow and inlet pressure at opening ``y`` [m]."""
        from scipy.optimize import brentq

        sp = self.params.supply
        p_atm = sp.ambient_pressure
        p_set = p_atm + self.supply_setpoint_gauge_pa
        if self.supply_setpoint_gauge_pa <= 0.0:
            return p_atm, 0.0, p_atm
        c = self._conductance(y)

        def residual(p_in):
            q = iso6358_mass_flow(c, p_in, p_atm, sp.critical_ratio, sp.temperature)
            rho = p_in / self._rt
            resistance = self._r_lam / rho + sp.filter_resistance
            p_tank = p_in + line_pressure_drop(q, rho, resistance, self._k_turb)
            return sp.regulator_gain * (p_set - p_tank) - q

        p_in = brentq(residual, p_atm, p_set, xtol=1e-6)
        q = iso6358_mass_flow(c, p_in, p_atm, sp.critical_ratio, sp.temperature)
        return p_set - q / sp.regulator_gain, q, p_in

    def set_supply_setpoint(self, gauge_pa):
        """Change the regulator setpoint, gauge [Pa]; the tank follows physically."""
        if not (math.isfinite(gauge_pa) and 0.0 <= gauge_pa <= 1.0e6):
            raise ValveConfigError(f'supply setpoint must be within [0, 1e6] Pa gauge, '
                                   f'got {gauge_pa!r}')
        self.supply_setpoint_gauge_pa = float(gauge_pa)

    # -- the tick ----------------------------------------------------------------------

    def step(self, current_command_a):
        """
        Apply a coil current command for one tick and return the tick's measurement.

        Parameters
        ----------
        current_command_a : float
            Commanded coil current [A]; non-finite values raise, values beyond the
            limit are clipped by the driver (as hardware does).

        Returns
        -------
        ValveMeasurement
            Sensors at the end of the tick.

        """
        if not math.isfinite(current_command_a):
            raise ValveConfigError(f'current command must be finite, got {current_command_a!r}')
        pp, sp = self.params.poppet, self.params.supply
        # Dead time of eq. (7): the command of tick k acts from tick k + delay.
        cmds = self._commands
        idx = self._cmd_index
        cmds[idx] = current_command_a
        idx = (idx + 1) % len(cmds)
        self._cmd_index = idx
        limit = pp.current_limit
        i = min(max(cmds[idx], -limit), limit)
        self.coil_current = i

        h = 1.0 / (self.sample_rate_hz * self.substeps)
        m, d, kf = pp.mass, pp.damping, pp.force_constant
        area, c_jet = self._area, pp.flow_force_coefficient
        thrust = pp.jet_thrust_coefficient * self._area_per_conductance
        b_star = NOZZLE_CRITICAL_RATIO
        fs = pp.static_friction * self._friction_scale
        fc = pp.coulomb_friction * self._friction_scale
        vs, v_stick, stroke = pp.stribeck_velocity, pp.stick_velocity, pp.stroke
        p_atm, b, rt = sp.ambient_pressure, sp.critical_ratio, self._rt
        lam, kt, inert = self._r_lam, self._k_turb, self._line_inertance_inv
        rf = sp.filter_resistance
        k_tank, k_in = rt / sp.tank_volume, rt / sp.inlet_volume
        # The drift acts on a set regulator only; a regulator never goes below ambient.
        gauge = self.supply_setpoint_gauge_pa
        p_set = p_atm + (max(0.0, gauge + self._supply_offset) if gauge > 0.0 else 0.0)
        reg_gain, reg_max = sp.regulator_gain, sp.regulator_max_flow
        reg_alpha = h / sp.regulator_time_constant
        cond0, c_full, flow_scale = sp.leak_conductance, sp.full_conductance, self._flow_scale
        expo, knee, inv_knee = sp.conductance_exponent, sp.knee_sharpness, 1.0 / sp.knee_sharpness
        inv_curtain = 1.0 / sp.curtain_opening
        y, v = self.y, self.v
        p_tank, q, p_in, mdot_reg = self.p_tank, self.q_line, self.p_in, self.mdot_reg
        f_coil = kf * i
        mdot = 0.0
        for _ in range(self.substeps):
            # ISO 6358 flow through the opening: C grows progressively with y (contoured
            # trim) and saturates once the curtain area meets the port area.
            if p_in > p_atm:
                ratio = p_atm / p_in
                sn = (y * inv_curtain) ** expo
                cond = cond0 + c_full * sn / (1.0 + sn ** knee) ** inv_knee
                mdot = cond * flow_scale * p_in
                if ratio > b:
                    x = (ratio - b) / (1.0 - b)
                    mdot *= math.sqrt(1.0 - x * x)
                f_thrust = thrust * cond * max(0.0, b_star * p_in - p_atm)
            else:
                mdot = f_thrust = 0.0
            # Regulator: droop law with a first-order lag, relieving when above setpoint.
            target = min(max(reg_gain * (p_set - p_tank), -reg_max), reg_max)
            mdot_reg += reg_alpha * (target - mdot_reg)
            # Line: inertance (A/l) dq/dt = dp - friction (filter, laminar, turbulent).
            rho = (p_tank + p_in) / (2.0 * rt)
            q += h * inert * (p_tank - p_in - (lam / rho + rf) * q - kt * q * abs(q) / rho)
            # Isothermal mass balances of tank and inlet volume.
            p_tank += h * k_tank * (mdot_reg - q)
            p_in += h * k_in * (q - mdot)
            # Poppet, eq. (3)-(4): coil, pressure force dP pi r^2, flow force F_flow.
            f_drive = f_coil - (p_in - p_atm) * area - c_jet * mdot + f_thrust
            if v == 0.0:
                if abs(f_drive) <= fs:
                    continue                     # stuck: friction balances the drive
                f_fric = -math.copysign(fc, f_drive)
            else:
                z = v / vs
                f_fric = -math.copysign(fc + (fs - fc) * math.exp(-z * z), v)
            v_new = (v + h / m * (f_drive + f_fric)) / (1.0 + h * d / m)
            if v != 0.0 and (v_new > 0.0) != (v > 0.0) or abs(v_new) < v_stick:
                v_new = 0.0                      # friction stops it within the sub-step
            y += h * v_new
            if y <= 0.0:
                y = 0.0
                v_new = max(v_new, 0.0) if f_drive > 0.0 else 0.0
            elif y >= stroke:
                y = stroke
                v_new = min(v_new, 0.0) if f_drive < 0.0 else 0.0
            v = v_new
        self.y, self.v = y, v
        self.p_tank, self.q_line, self.p_in, self.mdot_reg = p_tank, q, p_in, mdot_reg
        self.mass_flow = mdot
        self._drift()
        self.tick += 1
        return self._measure()

    def _drift(self):
        """Advance the Ornstein-Uhlenbeck drifts by one tick (exact discretisation)."""
        var = self.params.variation
        dt = 1.0 / self.sample_rate_hz
        gauss = self._rng.gauss
        if var.supply_drift > 0.0:
            a = math.exp(-dt / var.supply_drift_time)
            self._supply_offset = (a * self._supply_offset
                                   + var.supply_drift * math.sqrt(1.0 - a * a) * gauss(0, 1))
        if var.friction_drift > 0.0:
            a = math.exp(-dt / var.friction_drift_time)
            dev = self._friction_scale - 1.0
            dev = a * dev + var.friction_drift * math.sqrt(1.0 - a * a) * gauss(0, 1)
            self._friction_scale = 1.0 + max(dev, -0.9)

    def _quantise(self, value, noise, resolution):
        if noise > 0.0:
            value += self._rng.gauss(0.0, noise)
        if resolution > 0.0:
            value = round(value / resolution) * resolution
        return value

    def _measure_position(self):
        sn = self.params.sensors
        return self._quantise(self.y, sn.position_noise, sn.position_resolution)

    def _measure(self):
        sn = self.params.sensors
        y_meas = self._measure_position()
        alpha = math.exp(-2.0 * math.pi * sn.velocity_filter_hz / self.sample_rate_hz)
        self._v_est = alpha * self._v_est + (1.0 - alpha) * (
            y_meas - self._y_meas_last) * self.sample_rate_hz
        self._y_meas_last = y_meas
        beta = self._flow_beta
        self._flow_lagged = beta * self._flow_lagged + (1.0 - beta) * self.mass_flow
        flow = self._flow_lagged + self._flow_rng.gauss(0.0, sn.flow_noise)
        return ValveMeasurement(
            self.tick, y_meas, self._v_est,
            self._quantise(self.coil_current, sn.current_noise, 0.0),
            self._quantise(self.p_in, sn.pressure_noise, sn.pressure_resolution),
            self._quantise(self.p_tank, sn.pressure_noise, sn.pressure_resolution),
            round(flow / sn.flow_resolution) * sn.flow_resolution)

    # -- truth, for tests and figures ------------------------------------------------

    @property
    def pressure_force_n(self):
        """Return the true pressure force ``-(p_in - p_atm) pi r^2`` on the poppet [N]."""
        return -(self.p_in - self.params.supply.ambient_pressure) * self._area

    @property
    def mass_flow_kg_s(self):
        """Return the true mass flow through the valve [kg/s]."""
        return self.mass_flow
