"""
Reliability case 11: a flood of higher-priority traffic during a trial.

The whole stack runs in one process (:class:`~poppet_valve_ros.testing.rig.InProcessStack`:
emulator thread, can_bridge, controller and ilc over a python-can ``virtual`` channel,
lockstep at 2 kHz),
with a bridge command deadline of 20 ms. A baseline trial runs undisturbed; during the next
trial a thread floods the channel with frames at identifiers below every valve frame's
(higher CAN priority; node 0x10, which nobody serves) as fast as it can send, for at most
1 s. A ``virtual`` bus has no arbitration, so the flood delays the valve's frames the way
it can here: they queue behind it in every receiver. The bridge counts the commands whose
sample was older than the deadline (``late``), the controller marks the trial invalid from
``valve/status``, and the ilc node refuses to learn from it.
"""

import threading
import time

import can
from poppet_valve_ros.testing.rig import InProcessStack
from poppet_valve_ros.testing.rig import wait_for
import pytest

rclpy = pytest.importorskip('rclpy')

from rclpy.parameter import Parameter  # noqa: E402,I100 (needs rclpy)
from std_srvs.srv import Trigger  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.reliability, pytest.mark.slow]

#: Bridge command deadline of this test [s].
DEADLINE_S = 0.02
#: Command deadline of the baseline trial [s].
BASELINE_S = 0.5
#: Longest flood [s] (it stops earlier if the trial ends).
FLOOD_S = 1.0
#: Identifiers of the flood: function codes 0x000..0x100 of node 0x10 (all below 0x181).
FLOOD_IDS = tuple(base + 0x10 for base in (0x000, 0x080, 0x100))


class Flood:
    """A thread sending 8-byte frames at :data:`FLOOD_IDS` as fast as it can."""

    def __init__(self, channel):
        self.bus = can.Bus(interface='virtual', channel=channel)
        self.sent = 0
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        payload = bytes(range(8))
        while not self._stop.is_set():
            for arbitration_id in FLOOD_IDS:
                self.bus.send(can.Message(arbitration_id=arbitration_id, data=payload,
                                          is_extended_id=False))
                self.sent += 1

    def start(self):
        self.started = time.monotonic()
        self.thread.start()

    def stop(self):
        self._stop.set()
        self.thread.join(5.0)
        self.elapsed = time.monotonic() - self.started
        self.bus.shutdown()


def test_flood_during_a_trial_marks_it_invalid(tmp_path, reliability_figure):
    """Baseline trial learned from; the flooded one has late commands and is refused."""
    p_mpa = 0.25
    stack = InProcessStack(2_000.0, supply_gauge_pa=p_mpa * 1e6, ilc=True, ilc_params={
        'table_file': str(tmp_path / 'learned.yaml')}).open()
    bridge = stack.bridge
    flood = None
    try:
        # The baseline must see no late command: it gets a deadline a loaded host keeps
        # (a 20 ms stall of this 2-core machine is no fault of the loop); the flooded
        # trial gets the tight one, which the flood's queueing must break.
        result = bridge.set_parameters([Parameter('command_deadline', value=BASELINE_S)])
        assert result[0].successful
        stack.enable(101_325.0 + p_mpa * 1e6)
        ilc = stack.ilc
        late_before = bridge.core.cmd_rejected['late']
        stack.trial()
        assert wait_for(lambda: len(ilc.outcomes) == 1, 10.0)
        baseline_late = bridge.core.cmd_rejected['late'] - late_before
        baseline = ilc.outcomes[0]
        table_after_baseline = ilc.learner.table
        result = bridge.set_parameters([Parameter('command_deadline', value=DEADLINE_S)])
        assert result[0].successful
        flood = Flood(stack.channel)
        unknown_before = bridge.core.rx_rejected['unknown_id']
        late_before = bridge.core.cmd_rejected['late']
        n = len(stack.rmse_mm)
        assert stack.call(Trigger, 'controller/start_trial', Trigger.Request()).success
        assert wait_for(lambda: stack.controller.loop.trial_sample >= 0, 30.0), (
            'no trial; safe state: %s' % stack.controller.safe_reason)
        flood.start()
        # At most FLOOD_S of flood: an endless one can starve the lockstep loop for good.
        wait_for(lambda: len(stack.rmse_mm) > n, FLOOD_S, 0.02)
        flood.stop()
        assert wait_for(lambda: len(stack.rmse_mm) > n, 120.0, 0.02), 'no trial finished'
        assert wait_for(lambda: len(ilc.outcomes) == 2, 10.0)
        flooded = ilc.outcomes[1]
        late = bridge.core.cmd_rejected['late'] - late_before
        flood_rejected = bridge.core.rx_rejected['unknown_id'] - unknown_before
        table_after_flood = ilc.learner.table
    finally:
        if flood is not None and flood.thread.is_alive():
            flood.stop()
        elif flood is not None:
            flood.bus.shutdown()
        stack.close()
    reliability_figure(
        11, 'flood of higher-priority frames during a trial (virtual bus, deadline %.0f ms)'
        % (DEADLINE_S * 1e3),
        'baseline trial: %d late commands, ILC %s; flooded trial: %d flood frames '
        '(%.0f frames/s; %d counted unknown_id by the bridge), %d late commands, ILC %s '
        '(%s)' % (baseline_late, baseline.action, flood.sent, flood.sent / flood.elapsed,
                  flood_rejected, late, flooded.action, flooded.message),
        'late commands counted; trial invalid, not learned from')
    assert baseline.action == 'updated', baseline
    assert late > 0
    assert flooded.action == 'rejected' and 'late' in flooded.message, flooded
    assert table_after_flood is table_after_baseline      # not learned from
