"""can_bridge + the valve_sim firmware emulator in one process over python-can ``virtual``."""

import threading
import time

import can
from poppet_valve_ros.firmware.emulator import FirmwareConfig
from poppet_valve_ros.firmware.emulator import ValveFirmware
import pytest

from std_srvs.srv import SetBool  # noqa: I100 (ROS messages last)
from test_can_bridge import Harness  # noqa: I100 (test helper)
from test_can_bridge import wait_for

pytestmark = pytest.mark.ros
#: Ticks the lockstep loop is closed for.
TICKS = 300


def test_lockstep_loop_closed_by_an_echo_subscriber(context):
    h = Harness(context, echo=True, command_deadline=1.0)
    h.echo_current = 0.0
    bus = can.Bus(interface='virtual', channel=h.channel)
    firmware = ValveFirmware(bus, FirmwareConfig(seed=3))
    thread = threading.Thread(target=firmware.run, daemon=True)
    thread.start()
    try:
        assert wait_for(lambda: h.bridge.core.valve.status == 'alive', 3.0)
        client = h.node.create_client(SetBool, 'valve/enable')
        assert client.wait_for_service(timeout_sec=2.0)
        future = client.call_async(SetBool.Request(data=True))
        assert wait_for(future.done, 3.0) and future.result().success
        assert wait_for(lambda: h.states and h.bridge.core.last_state.enabled, 5.0)
        # Answers in flight at the enable transition (the idle pace accepted an older tick,
        # the answer to the newer one then comes late) and idle ticks may go stale: not
        # counted; from here on, in lockstep, none may.
        time.sleep(0.1)
        start = len(h.states)
        rejects_before = firmware.rejects()
        started = time.monotonic()
        assert wait_for(lambda: len(h.states) >= start + TICKS, 60.0), len(h.states) - start
        elapsed = time.monotonic() - started
        stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
                  for m in h.states[start:start + TICKS]]
        core = h.bridge.core
        latency = core.latency.summary()
        print('lockstep over virtual: %d ticks in %.2f s (%.0f ticks/s); latency state in -> '
              'command out median %.0f us p99 %.0f us; firmware rejects %s'
              % (TICKS, elapsed, TICKS / elapsed, latency['median_s'] * 1e6,
                 latency['p99_s'] * 1e6, firmware.rejects()))
        time.sleep(0.05)
        assert stamps == sorted(stamps)
        assert core.last_state.enabled and not core.last_state.watchdog_tripped
        assert core.cmd_rejected.total() == 0
        assert firmware.rejects() == rejects_before
        assert firmware.watchdog_trips == 0
    finally:
        firmware.stop()
        thread.join(5.0)
        h.close()
        bus.shutdown()
