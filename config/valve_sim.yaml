# Parameters of the simulated valve (valve_sim and experiment --offline), SI units.
# Each value: unit, source (paper | assumption | calibration) and note.
# Calibrated values were tuned so that the feedback-only RMSE matches the paper
# (doc/method.md); nothing else was tuned. Load with ValveParams.from_yaml().
# Generated from poppet_valve_ros/valve_model/params.py; a test keeps the two equal.

poppet:
  mass: 0.0027  # [kg] paper: M of eq. (7), Sec. VI-B
  damping: 1.0  # [N s/m] paper: D of eq. (7), Sec. VI-B
  force_constant: 1.0  # [N/A] assumption: Kf; eq. (7) is identified with unit gain current->force
  dead_time: 0.000875  # [s] paper: tau of eq. (7): coil current loop and sensing latency
  current_limit: 2.0  # [A] assumption: coil driver saturation
  stroke: 0.001  # [m] assumption: mechanical end stop; seat at 0 m
  seat_radius: 0.00075  # [m] calibration: r of eq. (3); pressure area pi r^2
  flow_force_coefficient: 3.0  # [m/s] calibration: F_flow = c * mdot (jet momentum, closing)
  jet_thrust_coefficient: 0.22  # [1] calibration: share of the choked jet pressure thrust (p* - p_atm) A_eff that opens the poppet
  coulomb_friction: 0.008  # [N] assumption: sliding (Coulomb) friction
  static_friction: 0.014  # [N] assumption: break-away (stiction) force
  stribeck_velocity: 0.001  # [m/s] assumption: Stribeck decay velocity
  stick_velocity: 2e-06  # [m/s] assumption: Karnopp zero-velocity band for sticking

supply:
  ambient_pressure: 101325.0  # [Pa] assumption: downstream port open to air
  temperature: 293.15  # [K] assumption: isothermal gas at 20 degC
  tank_volume: 0.038  # [m^3] paper: buffer tank, Sec. VI-A
  regulator_gain: 1e-06  # [kg/(s Pa)] assumption: regulator flow per Pa below setpoint (droop)
  regulator_time_constant: 0.25  # [s] assumption: slow regulator response (Sec. I, [6], [11])
  regulator_max_flow: 0.05  # [kg/s] assumption: regulator capacity
  line_length: 1.5  # [m] assumption: tank to valve tube length
  line_diameter: 0.006  # [m] assumption: tube inner diameter
  line_friction_factor: 0.025  # [1] assumption: Darcy factor, turbulent
  filter_resistance: 2000000.0  # [Pa s/kg] calibration: linear (laminar) resistance of the supply filter
  gas_viscosity: 1.81e-05  # [Pa s] assumption: air at 20 degC
  inlet_volume: 6e-05  # [m^3] assumption: volume between tube and orifice, sensor block
  full_conductance: 6.3e-09  # [m^3/(s Pa)] assumption: ISO 6358 C of the open valve (0.38 L/(s bar) ANR)
  curtain_opening: 0.00018  # [m] calibration: opening y_c where the curtain area meets the port area
  conductance_exponent: 3.0  # [1] calibration: n: C grows as (y/y_c)^n below y_c (contoured trim)
  knee_sharpness: 2.0  # [1] assumption: k of C = C_full s^n / (1 + s^(n k))^(1/k), s = y/y_c
  leak_conductance: 1e-12  # [m^3/(s Pa)] assumption: seat leak
  critical_ratio: 0.4  # [1] assumption: ISO 6358 b of the valve

sensors:
  position_noise: 4e-07  # [m] assumption: RMS white noise of position
  position_resolution: 1e-07  # [m] assumption: position quantum (0.1 um)
  pressure_noise: 150.0  # [Pa] assumption: RMS noise of pressure sensors
  pressure_resolution: 10.0  # [Pa] assumption: pressure quantum
  current_noise: 0.001  # [A] assumption: RMS noise of current sense
  velocity_filter_hz: 500.0  # [Hz] assumption: first-order filter of the velocity estimate
  flow_time_constant: 0.001  # [s] assumption: first-order lag of the mass-flow sensor
  flow_noise: 5.0e-06  # [kg/s] assumption: RMS white noise of the mass-flow sensor
  flow_resolution: 1.0e-08  # [kg/s] assumption: mass-flow quantum

variation:
  supply_drift: 400.0  # [Pa] assumption: RMS drift of regulator setpoint
  supply_drift_time: 2.0  # [s] assumption: correlation time of that drift
  friction_drift: 0.1  # [1] assumption: RMS relative drift of friction
  friction_drift_time: 1.0  # [s] assumption: correlation time of that drift

physics_rate_hz: 16000.0  # [Hz] assumption: minimum internal integration rate
