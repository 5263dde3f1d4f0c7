"""
The whole stack in one process: emulator, can_bridge, controller and ilc over ``virtual``.

The firmware emulator (:class:`ValveFirmware`) runs on a thread of its own over a python-can
``virtual`` channel; the can_bridge, controller and ilc nodes and a checker node share one
SingleThreadedExecutor on another thread (:class:`~poppet_valve_ros.testing.rig.InProcessStack`;
rclpy 7.1.6's EventsExecutor deadlocked when the bridge's reader thread published into
subscriptions of its own process). Every sample goes
emulator -> CAN frame -> bridge -> ``valve/state`` -> controller -> ``valve/current_command``
-> bridge -> CAN frame -> emulator, in lockstep. In one process this runs at ~500 ticks/s,
so the 16 kHz test closes one trial only; learning runs the whole stack at 2 kHz.
"""

import math
import time

import numpy as np
from poppet_valve_ros.testing.rig import AMBIENT_PA
from poppet_valve_ros.testing.rig import InProcessStack
from poppet_valve_ros.testing.rig import offline_curve
from poppet_valve_ros.testing.rig import offline_trial
from poppet_valve_ros.testing.rig import SEED
from poppet_valve_ros.testing.rig import wait_for
import pytest

pytest.importorskip('rclpy')

pytestmark = pytest.mark.ros


@pytest.mark.slow
def test_trial_through_bridge_at_16khz_matches_offline():
    """One feedback-only trial at 16 kHz through emulator, CAN, bridge and DDS."""
    stack = InProcessStack(16_000.0).open()
    try:
        stack.enable()
        ticks, started = stack.firmware.tick, time.monotonic()
        rmse = stack.trial()
        ticks, elapsed = stack.firmware.tick - ticks, time.monotonic() - started
        trips, rejects = stack.firmware.watchdog_trips, stack.firmware.rejects()
        cmd_rejected = stack.bridge.core.cmd_rejected.total()
        record_ok = stack.controller.loop.trial_id == 1
    finally:
        stack.close()
    offline = offline_trial(SEED)
    print(f'\n16 kHz through the bridge: {ticks} ticks in {elapsed:.1f} s '
          f'({ticks / elapsed:.0f}/s); RMSE {rmse:.5f} mm, offline bench (seed {SEED}) '
          f'{offline:.5f} mm ({100 * (rmse - offline) / offline:+.1f} %); '
          f'firmware rejects {rejects}')
    assert record_ok and math.isfinite(rmse)
    assert trips == 0 and cmd_rejected == 0
    assert abs(rmse - offline) <= 0.15 * offline


@pytest.mark.slow
def test_ilc_node_learns_a_row_through_bridge_at_2khz(tmp_path):
    """
    The ilc node learns the 0.25 MPa row through the real bridge; the RMSE falls.

    The whole stack runs at 2 kHz lockstep (emulator, bridge ``tick_rate``, controller
    ``sample_rate_hz``; the PID is stable there, phase margin 42 deg) so that four trials
    stay short; the emulator boots with its supply at the pressure and the checker sets the
    same setpoint through ``supply/setpoint``.
    """
    rate, p_mpa, trials = 2_000.0, 0.25, 4
    table_file = str(tmp_path / 'learned.yaml')
    stack = InProcessStack(rate, supply_gauge_pa=p_mpa * 1e6, ilc=True, ilc_params={
        'table_file': table_file, 'patience': trials + 1}).open()
    curve = []
    try:
        stack.enable(AMBIENT_PA + p_mpa * 1e6)
        ilc = stack.ilc
        for j in range(trials):
            curve.append(stack.trial())
            # The next trial runs with the table learned from this one.
            assert wait_for(lambda: len(ilc.outcomes) == j + 1 and ilc.accepted == ilc.pushed,
                            10.0)
        actions = [o.action for o in ilc.outcomes]
        learned = ilc.learner.table
        applied = np.asarray(stack.controller.get_parameter('table.rows').value)
    finally:
        stack.close()
    offline = offline_curve(SEED, p_mpa, trials - 1, rate)
    print('\ntrial  through the bridge RMSE [mm]  offline bench [mm] (2 kHz, seed %d)' % SEED)
    for j, (a, b) in enumerate(zip(curve, offline)):
        print(f'{j:5d}  {a:27.5f}  {b:18.5f}')
    print('ilc actions:', actions)
    assert actions[:trials - 1] == ['updated'] * (trials - 1)
    assert curve[-1] < 0.5 * curve[0]
    assert all(b < curve[0] for b in curve[1:])
    row = int(np.argmin(np.abs(np.asarray(learned.pressures_pa) - p_mpa * 1e6)))
    assert np.any(learned.rows[row] != 0.0)
    assert np.array_equal(applied, learned.rows.reshape(-1))  # pushed to the controller
