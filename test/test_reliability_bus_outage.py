"""
Reliability case 6: the CAN bus vanishes for 2 s under a running stack, then comes back.

The stack (emulator thread, can_bridge, controller, a checker that keeps publishing a
command naming the last sample before the outage, and a listener bus) runs in one process,
:mod:`bus_outage`, on a real python-can transport whose network device really goes down:
``lo`` of a private network namespace under ``udp_multicast``, or ``vcan0`` under
``socketcan`` where it exists. Figures: reconnect time after the device is back, node
restarts (0: the same lifecycle node reopens the bus), command frames sent after the
outage that name a sample older than the deadline (0), what the first frame was.
"""

import json
import os
import subprocess
import sys

from poppet_valve_ros.launcher import ros_environment
from poppet_valve_ros.launcher import spawn_ros_process
import pytest

pytestmark = [pytest.mark.ros, pytest.mark.reliability, pytest.mark.slow]

SCRIPT = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'bus_outage.py')
GROUP = '239.74.163.6'
OUTAGE_S = 2.0


def _run(interface, channel, down, up, netns=None):
    env = ros_environment()
    env['PYTHONPATH'] = os.pathsep.join(filter(None, [os.path.dirname(SCRIPT),
                                                      os.environ.get('PYTHONPATH')]))
    proc = spawn_ros_process([sys.executable, SCRIPT, '--interface', interface, '--channel',
                              channel, '--down', down, '--up', up, '--outage', str(OUTAGE_S)],
                             env, netns=netns, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    try:
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err[-3000:]
    return json.loads(out.strip().splitlines()[-1]), err


def _check(result, err, transport, reliability_figure):
    reliability_figure(
        6, 'bus vanishes for %.0f s (%s) while the controller keeps publishing'
        % (OUTAGE_S, transport),
        'state during: %s; reconnect %.0f ms after the device is back (%d failed opens); '
        'node restarts %d; %d command frames after, stale %d, first %s; %d stale commands '
        'published, refused %s; safe state latched (%s), reset and resumed %s'
        % (result['bus_state_during'], result['reconnect_s'] * 1e3, result['open_failures'],
           result['node_restarts'], result['commands_after'], result['stale_frames_sent'],
           result['first_command_after'], result['stale_commands_published'],
           result['rejected'], result['safe_reason'], result['resumed']),
        'reconnect without restart; 0 stale frames; first frame fresh or safe')
    assert result['bus_state_during'] == 'gone'
    assert result['reconnects'] >= 1 and result['node_restarts'] == 0
    assert result['stale_frames_sent'] == 0, result['stale_examples']
    assert result['first_command_after'] in ('fresh', 'safe')
    assert result['commands_after'] > 0
    assert result['safe_reason'] and 'lost' in result['safe_reason']
    print('after the resume:', result.get('after_resume'))
    assert result['reset_ok'] and result['enable_ok'] and result['resumed'], err[-2000:]


@pytest.mark.netns
def test_bus_vanishes_udp_multicast_in_netns(netns, reliability_figure):
    """``lo`` of the namespace goes down for 2 s: sends fail, the bridge reopens."""
    route = 'ip route add 224.0.0.0/4 dev lo'
    result, err = _run('udp_multicast', GROUP, 'ip link set lo down',
                       'ip link set lo up && %s' % route, netns=netns)
    _check(result, err, 'udp_multicast, lo down in a namespace', reliability_figure)


@pytest.mark.vcan
def test_bus_vanishes_vcan(vcan, reliability_figure):
    """``vcan0`` goes down for 2 s (needs root)."""
    result, err = _run('socketcan', vcan, 'ip link set %s down' % vcan,
                       'ip link set %s up' % vcan)
    _check(result, err, 'socketcan, vcan0 down', reliability_figure)
