"""SimulatedValve physics (doc/method.md), pneumatics helpers and the parameter set."""

import math
import os
import re

import numpy as np
from poppet_valve_ros.controllers.pid import PidController
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.references import paper_reference
from poppet_valve_ros.valve_model.params import parameter_table, ValveParams
from poppet_valve_ros.valve_model.pneumatics import (
    choked_flux_per_area, iso6358_mass_flow, P_ATM, RHO_0, T_0)
from poppet_valve_ros.valve_model.valve import SimulatedValve
import pytest
import yaml

FS = 16_000.0
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
YAML_PATH = os.path.join(ROOT, 'config', 'valve_sim.yaml')


def _commands(n=600, seed=0):
    rng = np.random.default_rng(seed)
    return 0.3 * rng.standard_normal(n)


def _run(seed, commands, gauge_pa=0.1e6):
    valve = SimulatedValve(sample_rate_hz=FS, seed=seed)
    valve.reset(supply_gauge_pa=gauge_pa, position_m=1e-4)
    return [valve.step(u) for u in commands]


# -- determinism --------------------------------------------------------------------------

def test_same_seed_same_measurements_different_seed_differs():
    cmds = _commands()
    a, b, c = _run(4, cmds), _run(4, cmds), _run(5, cmds)
    assert a == b
    assert [m.position_m for m in a] != [m.position_m for m in c]


def test_reset_restarts_the_generators():
    cmds = _commands(200)
    valve = SimulatedValve(seed=9)
    valve.reset(supply_gauge_pa=0.1e6, position_m=1e-4)
    first = [valve.step(u) for u in cmds]
    valve.reset(supply_gauge_pa=0.1e6, position_m=1e-4)
    assert [valve.step(u) for u in cmds] == first


# -- inputs ---------------------------------------------------------------------------------

@pytest.mark.parametrize('bad', [math.nan, math.inf, -math.inf])
def test_non_finite_command_raises(bad):
    valve = SimulatedValve(seed=0)
    with pytest.raises(ValveConfigError, match='finite'):
        valve.step(bad)


def test_bad_settings_raise():
    with pytest.raises(ValveConfigError):
        SimulatedValve(sample_rate_hz=0.0)
    valve = SimulatedValve(seed=0)
    with pytest.raises(ValveConfigError):
        valve.reset(position_m=2e-3)            # beyond the 1 mm stroke
    with pytest.raises(ValveConfigError):
        valve.reset(position_m=-1e-6)
    for gauge in (-1.0, math.nan, 2e6):
        with pytest.raises(ValveConfigError):
            valve.set_supply_setpoint(gauge)


def _trace(seed, gauge_pa, commands, read):
    """Step a valve from mid-stroke; return it and ``read(valve)`` after every step."""
    valve = SimulatedValve(seed=seed)
    valve.reset(supply_gauge_pa=gauge_pa, position_m=5e-4)
    values = []
    for u in commands:
        valve.step(u)
        values.append(read(valve))
    return valve, values


def test_current_is_clipped_and_delayed_14_ticks():
    valve, currents = _trace(0, 0.0, [10.0] * 15 + [-10.0] * 15, lambda v: v.coil_current)
    limit = valve.params.poppet.current_limit
    # Eq. (7): dead time 8.75e-4 s = 14 ticks; the driver clips at +-2 A (params.py).
    assert currents[:14] == [0.0] * 14
    assert currents[14:29] == [limit] * 15
    assert currents[29] == -limit


def test_poppet_stays_within_seat_and_stroke():
    bang_bang = [2.0 if (k // 1000) % 2 == 0 else -2.0 for k in range(6000)]   # 8 Hz
    valve, ys = _trace(1, 0.3e6, bang_bang, lambda v: v.y)
    stroke = valve.params.poppet.stroke
    ys = np.array(ys)
    assert ys.min() >= 0.0 and ys.max() <= stroke
    assert ys.max() == stroke and ys.min() == 0.0       # both stops were hit


# -- pneumatics ---------------------------------------------------------------------------

def test_zero_supply_keeps_atmospheric_within_a_trial():
    ref = paper_reference(FS)
    valve = SimulatedValve(seed=2)
    valve.reset(supply_gauge_pa=0.0, position_m=ref.start)
    pid = PidController()
    m = valve.step(0.0)
    p = []
    for r in ref.positions:
        m = valve.step(pid.update(r, m.position_m))
        p.append(valve.p_in)
    dev = np.abs(np.array(p) - P_ATM)
    print(f'0 MPa, one trial: |p_in - p_atm| <= {dev.max():.1f} Pa')
    # No air force to speak of: 50 Pa * pi (0.75 mm)^2 = 9e-5 N against 8e-3 N friction.
    assert dev.max() < 50.0
    assert valve.mass_flow_kg_s == 0.0 or valve.p_in > P_ATM


def test_zero_supply_stays_atmospheric_over_seconds():
    valve = SimulatedValve(seed=0)
    valve.reset(supply_gauge_pa=0.0, position_m=0.0)
    low = high = 0.0
    for _ in range(32_000):                 # 2 s, the drift correlation time
        valve.step(0.0)
        low = min(low, valve.p_in - P_ATM)
        high = max(high, valve.p_in - P_ATM)
    print(f'0 MPa over 2 s: p_in - p_atm in [{low:.1f}, {high:.1f}] Pa')
    # A regulator set to 0 gauge cannot make a vacuum, and 0 means "ports open, no air".
    assert low > -1.0 and high < 1.0


def test_fast_opening_at_03mpa_drops_and_rings_the_upstream_pressure():
    ref = paper_reference(FS)
    valve = SimulatedValve(seed=3)
    valve.reset(supply_gauge_pa=0.3e6, position_m=ref.start)
    pid = PidController()                       # feedback only, no dither: pure physics
    m = valve.step(0.0)
    p = []
    for r in ref.positions:
        m = valve.step(pid.update(r, m.position_m))
        p.append(valve.p_in)
    p = np.array(p)
    k_open = int(0.02 * FS)                     # the opening starts at 20 ms
    before = p[:k_open].mean()
    drop = before - p[k_open:].min()
    dp = np.diff(p[k_open:])
    signs = np.sign(dp[dp != 0.0])
    changes = int(np.count_nonzero(np.diff(signs)))
    print(f'0.3 MPa opening: drop {drop / 1e3:.1f} kPa, derivative sign changes {changes}')
    print('p_in - p_before [kPa] every 5 ms:', np.round((p[::80] - before) / 1e3, 2))
    assert drop > 5_000.0                       # several kPa (the paper, Fig. 3 (b))
    assert changes >= 2                         # rings: falls, recovers, falls again


def test_the_flow_sensor_follows_the_mass_flow_with_its_lag_and_noise():
    valve = SimulatedValve(seed=4)
    valve.reset(supply_gauge_pa=0.3e6, position_m=0.0)
    readings, truth = [], []
    for _ in range(8000):                         # 0.5 s: opened, the supply settled
        m = valve.step(1.2)
        readings.append(m.mass_flow_kg_s)
        truth.append(valve.mass_flow_kg_s)
    readings, truth = np.array(readings[-3200:]), np.array(truth[-3200:])
    sn = valve.params.sensors
    assert np.mean(truth) > 1e-3                  # open: above 1 g/s
    assert abs(np.mean(readings) - np.mean(truth)) < 0.005 * np.mean(truth)
    assert np.std(readings - truth) == pytest.approx(sn.flow_noise, rel=0.2)
    # A step of the flow shows in the reading after the sensor's time constant: at the
    # opening from the seat, 63 % of the first steady flow about 1 ms after the valve's.
    valve.reset(supply_gauge_pa=0.3e6, position_m=0.0)
    trace = [(valve.mass_flow_kg_s, valve.step(2.0).mass_flow_kg_s) for _ in range(400)]
    true_flow, read_flow = np.array(trace).T
    level = 0.3 * true_flow.max()
    lag_ticks = np.argmax(read_flow > level) - np.argmax(true_flow > level)
    assert 4 <= lag_ticks <= 40                   # 0.25 .. 2.5 ms at 16 kHz


def test_the_flow_sensor_leaves_every_other_reading_as_it_was():
    # Its noise has a generator of its own: position, current and pressures of a seed are
    # those of a rig whose flow sensor is noiseless.
    quiet = ValveParams.from_dict({'sensors': {'flow_noise': 0.0}})
    a, b = SimulatedValve(seed=9), SimulatedValve(params=quiet, seed=9)
    for valve in (a, b):
        valve.reset(supply_gauge_pa=0.2e6, position_m=0.0)
    for k in range(3000):
        ma, mb = a.step(0.8 + 0.3 * (k % 400 < 200)), b.step(0.8 + 0.3 * (k % 400 < 200))
        assert ma[:6] == mb[:6]
    assert ma.mass_flow_kg_s != mb.mass_flow_kg_s


def test_iso6358_flow_hand_computed():
    c, b = 6.3e-9, 0.4
    # Choked (p_d / p_u = 0.25 <= b): mdot = C rho0 p_u sqrt(T0 / T) (ISO 6358).
    choked = iso6358_mass_flow(c, 4e5, 1e5, b)
    assert choked == pytest.approx(c * RHO_0 * 4e5, rel=1e-12)
    # Subsonic: ratio 0.7: x = (0.7 - 0.4) / 0.6 = 0.5, factor sqrt(1 - 0.25).
    sub = iso6358_mass_flow(c, 1e5 / 0.7, 1e5, b)
    assert sub == pytest.approx(c * RHO_0 * 1e5 / 0.7 * math.sqrt(0.75), rel=1e-12)
    assert iso6358_mass_flow(c, 1e5, 1e5, b) == 0.0
    assert iso6358_mass_flow(c, 1e5, 2e5, b) == 0.0
    assert iso6358_mass_flow(0.0, 4e5, 1e5, b) == 0.0


def test_choked_flux_hand_computed():
    # Ideal nozzle, gamma 1.4, R 287.05, T 293.15 K, by hand:
    # sqrt(1.4 / 84_149) = 4.0789e-3, (2 / 2.4)^3 = 0.5787: 2.3605e-3 s/m.
    assert choked_flux_per_area(T_0) == pytest.approx(2.3605e-3, rel=1e-3)


# -- parameters -------------------------------------------------------------------------

def test_yaml_equals_dataclass_defaults():
    assert ValveParams.from_yaml(YAML_PATH) == ValveParams()


def test_yaml_lists_every_parameter_with_its_unit_and_source():
    with open(YAML_PATH, encoding='utf-8') as stream:
        text = stream.read()
    data = yaml.safe_load(text)
    defaults = ValveParams().to_dict()
    assert set(data) == set(defaults)
    for group, values in defaults.items():
        if isinstance(values, dict):
            assert set(data[group]) == set(values), group
    # Every YAML comment "# [unit] source: note" agrees with the dataclass metadata.
    comments = dict(re.findall(r'^\s*(\w+):\s*\S+\s*#\s*(\[[^\]]*\]\s*\w+)', text, re.M))
    for name, _, unit, source, _ in parameter_table():
        key = name.split('.')[-1]
        assert comments[key] == f'[{unit}] {source}', name


def test_every_parameter_has_unit_and_source():
    rows = parameter_table()
    groups = [v for v in ValveParams().to_dict().values() if isinstance(v, dict)]
    assert len(rows) == 1 + sum(len(g) for g in groups)      # + physics_rate_hz
    for name, value, unit, source, note in rows:
        assert unit, name
        assert source in {'paper', 'assumption', 'calibration'}, name
        assert note, name
        assert math.isfinite(value), name
    sources = {r[3] for r in rows}
    assert sources == {'paper', 'assumption', 'calibration'}
    print(f'{len(rows)} parameters:', {s: sum(r[3] == s for r in rows) for s in sources})


def test_from_dict_rejects_unknown_group_and_key_with_the_name():
    with pytest.raises(ValveConfigError, match='poppit'):
        ValveParams.from_dict({'poppit': {'mass': 1e-3}})
    with pytest.raises(ValveConfigError, match='masss'):
        ValveParams.from_dict({'poppet': {'masss': 1e-3}})
    with pytest.raises(ValveConfigError):
        ValveParams.from_dict([1, 2])
    with pytest.raises(ValveConfigError):
        ValveParams.from_dict({'poppet': {'mass': 'heavy'}})


@pytest.mark.parametrize('group, key', [('poppet', 'mass'), ('supply', 'tank_volume'),
                                        ('sensors', 'position_noise'),
                                        ('variation', 'supply_drift')])
@pytest.mark.parametrize('value', [-1.0, math.nan, math.inf])
def test_negative_or_nan_values_raise(group, key, value):
    with pytest.raises(ValveConfigError, match=key):
        ValveParams.from_dict({group: {key: value}})
    with pytest.raises(ValveConfigError):
        ValveParams().replace(**{group: {key: value}})


def test_other_invalid_values_raise():
    with pytest.raises(ValveConfigError):
        ValveParams.from_dict({'physics_rate_hz': 0.0})
    with pytest.raises(ValveConfigError):
        ValveParams.from_dict({'supply': {'critical_ratio': 1.0}})
    with pytest.raises(ValveConfigError):
        ValveParams.from_dict({'poppet': {'static_friction': 1e-3}})   # < Coulomb
    with pytest.raises(ValveConfigError):
        ValveParams.from_yaml(os.path.join(ROOT, 'config', 'no_such_file.yaml'))


def test_partial_mapping_keeps_defaults():
    params = ValveParams.from_dict({'poppet': {'mass': 3e-3}})
    assert params.poppet.mass == 3e-3
    assert params.supply == ValveParams().supply
