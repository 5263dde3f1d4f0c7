"""
Every parameter of the simulated valve, in SI units, each with its source.

Sources are one of ``paper`` (the seed paper, section or equation given),
``assumption`` (a stated engineering choice) or ``calibration`` (tuned so that the
feedback-only RMSE matches the paper's, see ``doc/method.md``; tuned values are marked and
nothing else was tuned). The same values ship as ``config/valve_sim.yaml``; load it
with :meth:`ValveParams.from_yaml`.
"""

from dataclasses import asdict, dataclass, field, fields, replace
import math

from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.valve_model.pneumatics import P_ATM, T_0


def _p(default, unit, source, note):
    """Declare a parameter with its unit, source and note (kept in field metadata)."""
    return field(default=default, metadata={'unit': unit, 'source': source, 'note': note})


@dataclass(frozen=True)
class PoppetParams:
    """Poppet, coil and friction (eq. 3-4 and 7)."""

    mass: float = _p(2.7e-3, 'kg', 'paper', 'M of eq. (7), Sec. VI-B')
    damping: float = _p(1.0, 'N s/m', 'paper', 'D of eq. (7), Sec. VI-B')
    force_constant: float = _p(1.0, 'N/A', 'assumption',
                               'Kf; eq. (7) is identified with unit gain current->force')
    dead_time: float = _p(8.75e-4, 's', 'paper',
                          'tau of eq. (7): coil current loop and sensing latency')
    current_limit: float = _p(2.0, 'A', 'assumption', 'coil driver saturation')
    stroke: float = _p(1.0e-3, 'm', 'assumption', 'mechanical end stop; seat at 0 m')
    seat_radius: float = _p(0.75e-3, 'm', 'calibration',
                            'r of eq. (3); pressure area pi r^2')
    flow_force_coefficient: float = _p(3.0, 'm/s', 'calibration',
                                       'F_flow = c * mdot (jet momentum, closing)')
    jet_thrust_coefficient: float = _p(0.22, '1', 'calibration',
                                       'share of the choked jet pressure thrust '
                                       '(p* - p_atm) A_eff that opens the poppet')
    coulomb_friction: float = _p(8.0e-3, 'N', 'assumption', 'sliding (Coulomb) friction')
    static_friction: float = _p(1.4e-2, 'N', 'assumption', 'break-away (stiction) force')
    stribeck_velocity: float = _p(1.0e-3, 'm/s', 'assumption', 'Stribeck decay velocity')
    stick_velocity: float = _p(2.0e-6, 'm/s', 'assumption',
                               'Karnopp zero-velocity band for sticking')


@dataclass(frozen=True)
class SupplyParams:
    """Regulator -> 38 L tank -> line -> inlet volume -> valve -> atmosphere (Fig. 8)."""

    ambient_pressure: float = _p(P_ATM, 'Pa', 'assumption', 'downstream port open to air')
    temperature: float = _p(T_0, 'K', 'assumption', 'isothermal gas at 20 degC')
    tank_volume: float = _p(0.038, 'm^3', 'paper', 'buffer tank, Sec. VI-A')
    regulator_gain: float = _p(1.0e-6, 'kg/(s Pa)', 'assumption',
                               'regulator flow per Pa below setpoint (droop)')
    regulator_time_constant: float = _p(0.25, 's', 'assumption',
                                        'slow regulator response (Sec. I, [6], [11])')
    regulator_max_flow: float = _p(5.0e-2, 'kg/s', 'assumption', 'regulator capacity')
    line_length: float = _p(1.5, 'm', 'assumption', 'tank to valve tube length')
    line_diameter: float = _p(6.0e-3, 'm', 'assumption', 'tube inner diameter')
    line_friction_factor: float = _p(0.025, '1', 'assumption', 'Darcy factor, turbulent')
    filter_resistance: float = _p(2.0e6, 'Pa s/kg', 'calibration',
                                  'linear (laminar) resistance of the supply filter')
    gas_viscosity: float = _p(1.81e-5, 'Pa s', 'assumption', 'air at 20 degC')
    inlet_volume: float = _p(6.0e-5, 'm^3', 'assumption',
                             'volume between tube and orifice, sensor block')
    full_conductance: float = _p(6.3e-9, 'm^3/(s Pa)', 'assumption',
                                 'ISO 6358 C of the open valve (0.38 L/(s bar) ANR)')
    curtain_opening: float = _p(1.8e-4, 'm', 'calibration',
                                'opening y_c where the curtain area meets the port area')
    conductance_exponent: float = _p(3.0, '1', 'calibration',
                                     'n: C grows as (y/y_c)^n below y_c (contoured trim)')
    knee_sharpness: float = _p(2.0, '1', 'assumption',
                               'k of C = C_full s^n / (1 + s^(n k))^(1/k), s = y/y_c')
    leak_conductance: float = _p(1.0e-12, 'm^3/(s Pa)', 'assumption', 'seat leak')
    critical_ratio: float = _p(0.40, '1', 'assumption', 'ISO 6358 b of the valve')


@dataclass(frozen=True)
class SensorParams:
    """Sensors of the rig: position, upstream and supply pressure, coil current, mass flow."""

    position_noise: float = _p(4.0e-7, 'm', 'assumption', 'RMS white noise of position')
    position_resolution: float = _p(1.0e-7, 'm', 'assumption', 'position quantum (0.1 um)')
    pressure_noise: float = _p(150.0, 'Pa', 'assumption', 'RMS noise of pressure sensors')
    pressure_resolution: float = _p(10.0, 'Pa', 'assumption', 'pressure quantum')
    current_noise: float = _p(1.0e-3, 'A', 'assumption', 'RMS noise of current sense')
    velocity_filter_hz: float = _p(500.0, 'Hz', 'assumption',
                                   'first-order filter of the velocity estimate')
    flow_time_constant: float = _p(1.0e-3, 's', 'assumption',
                                   'first-order lag of the mass-flow sensor (a fast thermal '
                                   'MEMS sensor downstream of the valve, as in the paper\'s '
                                   'rig, Fig. 3)')
    flow_noise: float = _p(5.0e-6, 'kg/s', 'assumption', 'RMS white noise of the mass-flow '
                           'sensor (0.17 % of the 3 g/s of a full opening at 0.3 MPa)')
    flow_resolution: float = _p(1.0e-8, 'kg/s', 'assumption', 'mass-flow quantum')


@dataclass(frozen=True)
class VariationParams:
    """Slow random drifts that make trials differ (Ornstein-Uhlenbeck processes)."""

    supply_drift: float = _p(400.0, 'Pa', 'assumption', 'RMS drift of regulator setpoint')
    supply_drift_time: float = _p(2.0, 's', 'assumption', 'correlation time of that drift')
    friction_drift: float = _p(0.10, '1', 'assumption', 'RMS relative drift of friction')
    friction_drift_time: float = _p(1.0, 's', 'assumption', 'correlation time of that drift')


@dataclass(frozen=True)
class ValveParams:
    """All parameters of the simulated valve and supply."""

    poppet: PoppetParams = field(default_factory=PoppetParams)
    supply: SupplyParams = field(default_factory=SupplyParams)
    sensors: SensorParams = field(default_factory=SensorParams)
    variation: VariationParams = field(default_factory=VariationParams)
    physics_rate_hz: float = _p(16_000.0, 'Hz', 'assumption',
                                'minimum internal integration rate (sub-steps)')

    def __post_init__(self):
        for group in (self.poppet, self.supply, self.sensors, self.variation):
            for f in fields(group):
                value = getattr(group, f.name)
                if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                    raise ValveConfigError(
                        f'{type(group).__name__}.{f.name} must be a finite number >= 0 '
                        f'[{f.metadata["unit"]}], got {value!r}')
        for name in ('mass', 'damping', 'force_constant', 'current_limit', 'stroke',
                     'seat_radius'):
            if getattr(self.poppet, name) <= 0.0:
                raise ValveConfigError(f'poppet.{name} must be > 0, got '
                                       f'{getattr(self.poppet, name)!r}')
        if self.poppet.static_friction < self.poppet.coulomb_friction:
            raise ValveConfigError('poppet.static_friction must be >= coulomb_friction')
        for name in ('tank_volume', 'line_length', 'line_diameter', 'inlet_volume',
                     'temperature', 'ambient_pressure', 'regulator_time_constant'):
            if getattr(self.supply, name) <= 0.0:
                raise ValveConfigError(f'supply.{name} must be > 0, got '
                                       f'{getattr(self.supply, name)!r}')
        if not 0.0 < self.supply.critical_ratio < 1.0:
            raise ValveConfigError(
                f'supply.critical_ratio must be in (0, 1), got {self.supply.critical_ratio!r}')
        if not (math.isfinite(self.physics_rate_hz) and self.physics_rate_hz > 0):
            raise ValveConfigError(f'physics_rate_hz must be > 0, got {self.physics_rate_hz!r}')

    def to_dict(self):
        """Nested plain ``dict`` of all values (the YAML layout)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data):
        """
        Build from a nested mapping; unknown groups or keys raise ValveConfigError.

        Parameters
        ----------
        data : dict
            ``{'poppet': {...}, 'supply': {...}, 'sensors': {...}, 'variation': {...},
            'physics_rate_hz': float}``; missing keys keep their defaults.

        """
        if not isinstance(data, dict):
            raise ValveConfigError(f'valve parameters must be a mapping, got {type(data)!r}')
        groups = {'poppet': PoppetParams, 'supply': SupplyParams, 'sensors': SensorParams,
                  'variation': VariationParams}
        unknown = set(data) - set(groups) - {'physics_rate_hz'}
        if unknown:
            raise ValveConfigError(f'unknown valve parameter group(s): {sorted(unknown)}; '
                                   f'expected {sorted(groups) + ["physics_rate_hz"]}')
        kwargs = {}
        for name, group_cls in groups.items():
            values = data.get(name) or {}
            if not isinstance(values, dict):
                raise ValveConfigError(f'{name} must be a mapping, got {values!r}')
            known = {f.name for f in fields(group_cls)}
            bad = set(values) - known
            if bad:
                raise ValveConfigError(f'unknown {name} parameter(s): {sorted(bad)}; '
                                       f'known: {sorted(known)}')
            try:
                kwargs[name] = group_cls(**{k: float(v) for k, v in values.items()})
            except (TypeError, ValueError) as exc:
                raise ValveConfigError(f'bad value in {name}: {exc}') from exc
        if 'physics_rate_hz' in data:
            kwargs['physics_rate_hz'] = float(data['physics_rate_hz'])
        return cls(**kwargs)

    @classmethod
    def from_yaml(cls, path):
        """Load from a YAML file laid out like ``config/valve_sim.yaml``."""
        import yaml

        try:
            with open(path, encoding='utf-8') as stream:
                data = yaml.safe_load(stream)
        except (OSError, yaml.YAMLError) as exc:
            raise ValveConfigError(f'cannot read valve parameters from {path}: {exc}') from exc
        return cls.from_dict(data or {})

    def replace(self, **groups):
        """Return a copy with some fields replaced, e.g. poppet={'mass': 3e-3}."""
        kwargs = {}
        known = {'poppet', 'supply', 'sensors', 'variation', 'physics_rate_hz'}
        for name, changes in groups.items():
            if name not in known:
                raise ValveConfigError(f'unknown valve parameter group {name!r}; known: '
                                       f'{sorted(known)}')
            if name == 'physics_rate_hz':
                kwargs[name] = changes
                continue
            try:
                kwargs[name] = replace(getattr(self, name), **changes)
            except TypeError as exc:
                raise ValveConfigError(f'unknown {name} parameter: {exc}') from exc
        return replace(self, **kwargs)


def parameter_table(params=None):
    """Rows ``(name, value, unit, source, note)`` of every parameter, for documentation."""
    params = params or ValveParams()
    rows = []
    for group_name in ('poppet', 'supply', 'sensors', 'variation'):
        group = getattr(params, group_name)
        for f in fields(group):
            rows.append((f'{group_name}.{f.name}', getattr(group, f.name), f.metadata['unit'],
                         f.metadata['source'], f.metadata['note']))
    f = next(f for f in fields(params) if f.name == 'physics_rate_hz')
    rows.append(('physics_rate_hz', params.physics_rate_hz, f.metadata['unit'],
                 f.metadata['source'], f.metadata['note']))
    return rows
