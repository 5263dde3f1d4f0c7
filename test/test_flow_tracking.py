"""Mass-flow profiles, their position references and the flow's errors against them."""

import numpy as np
from poppet_valve_ros.controllers.flow_characteristic import FlowCharacteristic
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.experiment.flow_tracking import BUILTIN_FLOW_PROFILES
from poppet_valve_ros.experiment.flow_tracking import flow_errors
from poppet_valve_ros.experiment.flow_tracking import flow_profile
from poppet_valve_ros.experiment.flow_tracking import position_reference
import pytest

RATE = 16_000.0
VALVE = FlowCharacteristic((0.0, 0.1e-3, 0.3e-3, 1.0e-3), (1e-12, 1e-9, 6e-9, 6.3e-9), 0.4)


def test_builtin_profiles_run_from_their_start_to_their_end():
    for spec in BUILTIN_FLOW_PROFILES:
        q = flow_profile(spec, RATE)
        assert q.size == 3200 and q[0] == pytest.approx(spec['start'])
        assert q[-1] == pytest.approx(spec['end']) and np.all(np.diff(q) >= -1e-15)


@pytest.mark.parametrize('spec, match', [
    ({'type': 'step', 'start': 0.0, 'end': 1e-3}, 'unknown mass-flow profile type'),
    ({'type': 'flow_step', 'start': 0.0, 'end': 0.5}, 'within'),
    ({'type': 'flow_step', 'start': 0.0, 'end': 1e-3, 'speed': 2}, 'unknown or missing'),
])
def test_a_bad_profile_is_refused_with_a_reason(spec, match):
    with pytest.raises(ValveConfigError, match=match):
        flow_profile(spec, RATE)


def test_the_position_reference_passes_the_profile_at_the_predicted_pressure():
    q = flow_profile(BUILTIN_FLOW_PROFILES[0], RATE)
    # A pressure that sags while the valve opens: the reference opens further there.
    sag = 3.0e5 - 4.0e4 * np.exp(-((np.arange(q.size) - 700) / 300.0) ** 2)
    flat = position_reference('s', q, 3.0e5, VALVE, RATE)
    sagging = position_reference('s', q, sag, VALVE, RATE)
    assert VALVE.mass_flow(sagging.positions, sag) == pytest.approx(q, rel=1e-9)
    assert np.all(sagging.positions >= flat.positions - 1e-15)
    assert sagging.positions[700] > flat.positions[700] * 1.05


def test_flow_errors_against_the_amplitude():
    profile = np.concatenate([np.full(100, 1e-4), np.full(100, 8e-4)])
    measured = profile.copy()
    measured[100:110] = 8.7e-4                 # 10 % of the 0.7 g/s step beyond its end
    rmse_rel, overshoot = flow_errors(measured, profile)
    assert overshoot == pytest.approx(0.1)
    assert rmse_rel == pytest.approx(np.sqrt(10 * 0.7e-4 ** 2 / 200) / 7e-4)
    assert flow_errors(profile, profile) == (0.0, 0.0)
