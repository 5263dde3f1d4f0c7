"""
``valve_sim`` as a process, with a host process, over udp_multicast in a namespace and vcan0.

udp_multicast runs only inside the private network namespace of the ``netns`` fixture, so
nothing leaves its loopback. Both processes are ROS-free and started with plain
subprocess (``netns.popen`` / ``netns.run``). Figures are printed; run with ``-s``.
"""

import json
import os
import signal
import subprocess
import sys
import sysconfig

from poppet_valve_ros.testing.rig import stop_process
import pytest

#: The installed console script.
VALVE_SIM = os.path.join(sysconfig.get_path('scripts'), 'valve_sim')
#: Multicast group of the udp_multicast bus (python-can's default IPv4 group).
GROUP = '239.74.163.2'
#: Longest run of one host session [s].
SESSION_TIMEOUT = 90.0
#: Ticks traced per lockstep session.
TICKS = 1000
#: Command watchdog of the lockstep sessions [s]. The traces of two sessions are compared bit
#: for bit, so a watchdog trip inside one (a host stalled by a loaded machine: the firmware's
#: watchdog runs on the wall clock) would spoil the comparison: the host gets 1 s of slack,
#: and the trip at the end, when the host goes silent, is checked against it.
SESSION_WATCHDOG_S = 1.0


def _start_sim(popen, interface, channel, *extra):
    cmd = [VALVE_SIM, '--interface', interface, '--channel', channel, '--seed', '11',
           '--status-period', '1'] + list(extra)
    return popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _stop_sim(sim):
    err = stop_process(sim, signal.SIGTERM, 10.0)   # stdout: DEVNULL
    assert sim.returncode == 0, 'valve_sim exited %s on SIGTERM (-9: killed after 10 s):\n%s' \
        % (sim.returncode, err)
    lines = [line for line in err.splitlines() if line.startswith('valve_sim node')]
    assert lines, err
    return lines[-1]


def _host(run, interface, channel, *extra):
    cmd = [sys.executable, '-m', 'poppet_valve_ros.testing.echo_host', '--interface',
           interface, '--channel', channel] + list(extra)
    result = run(cmd, capture_output=True, text=True, timeout=SESSION_TIMEOUT)
    assert result.returncode == 0, result.stdout + result.stderr
    return json.loads(result.stdout.strip().splitlines()[-1])


def _sessions(popen, run, interface, channel):
    digests, statuses = [], []
    for _ in range(2):
        # No idle pace: every tick, those before the ENABLE took effect too, waits for the
        # host's answer. At a 5 Hz pace a host slower than 200 ms at its start (a loaded
        # machine) let the firmware advance by itself: one CI run had 6 such ticks in one
        # session and 3 in the other (1046 and 1049 valid commands to tick 1052), so the
        # traces differed though both were right.
        sim = _start_sim(popen, interface, channel, '--idle-rate', '0',
                         '--watchdog', str(SESSION_WATCHDOG_S))
        try:
            summary = _host(run, interface, channel, '--ticks', str(TICKS))
        finally:
            status = _stop_sim(sim)
        statuses.append(status)
        print('\n%s lockstep across processes: %d ticks at %.0f ticks/s, SAFE %.0f ms after '
              'the host went silent (heartbeat %s)\n  %s'
              % (interface, summary['ticks'], summary['ticks_per_s'],
                 1e3 * summary['safe_after_s'], summary['heartbeat_state'], status))
        assert summary['ticks'] == TICKS
        assert summary['safe_after_s'] is not None \
            and summary['safe_after_s'] < SESSION_WATCHDOG_S + 0.1, summary
        assert summary['heartbeat_state'] == 'SAFE'
        digests.append(summary['digest'])
    assert digests[0] == digests[1], \
        'same seed, same commands: the same trace; valve_sim said:\n%s' % '\n'.join(statuses)
    sim = _start_sim(popen, interface, channel, '--mode', 'realtime', '--rate', '1000')
    try:
        summary = _host(run, interface, channel, '--session', 'supply', '--supply-pa',
                        '301325', '--supply-wait', '0.8')
    finally:
        status = _stop_sim(sim)
    print('%s supply: %.0f -> %.0f Pa (setpoint echo %.1f Pa)\n  %s'
          % (interface, summary['supply_before_pa'], summary['supply_after_pa'],
             summary['supply_setpoint_pa'], status))
    assert summary['supply_setpoint_pa'] == pytest.approx(301_325.0, abs=0.1)
    assert summary['supply_after_pa'] > summary['supply_before_pa'] + 5_000.0


@pytest.mark.slow
@pytest.mark.netns
def test_valve_sim_process_over_udp_multicast_in_namespace(netns):
    _sessions(netns.popen, netns.run, 'udp_multicast', GROUP)


@pytest.mark.slow
@pytest.mark.vcan
def test_valve_sim_process_over_vcan(vcan):
    _sessions(subprocess.Popen, subprocess.run, 'socketcan', vcan)
