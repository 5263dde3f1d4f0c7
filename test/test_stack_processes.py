"""
The stack as four processes: valve_sim, can_bridge, controller and ilc, and a checker.

Over ``udp_multicast`` every process runs inside the private network namespace of the
``netns`` fixture (ROS ones through ``spawn_ros_process(..., netns=netns)`` with the test's
localhost-only environment), so neither DDS nor the CAN datagrams leave its loopback; over
``vcan0`` (the ``vcan`` fixture; skips where absent) the same runs outside a namespace.
Parameters go in files of the test's tmp dir. The checker (``test/stack_helpers.py`` run
as a script) enables the controller, sets the supply through ``supply/setpoint`` and starts
trials through ``controller/start_trial``, and prints a JSON line.

The whole stack runs at 2 kHz lockstep (``valve_sim --rate 2000``, bridge ``tick_rate``,
controller ``sample_rate_hz``; the PID is stable there, phase margin 42 deg): several trials
at 16 kHz would take minutes across processes (``test_stack_inprocess`` closes a 16 kHz
trial through the real bridge). valve_sim boots with its supply at the trial pressure.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
from poppet_valve_ros.controllers.table_file import read_table_file
from poppet_valve_ros.launcher import ros_environment
from poppet_valve_ros.launcher import spawn_ros_process
import pytest
import stack_helpers
from stack_helpers import read_line
from stack_helpers import script
from stack_helpers import stop_process

#: IPv4 multicast group of the udp_multicast bus (routed to lo inside the namespace).
GROUP = '239.74.163.2'
RATE = 2_000.0
P_MPA = 0.25
SUPPLY_PA = 101_325.0 + P_MPA * 1e6
TRIALS = 4
#: Command watchdog of valve_sim [s]: 0.5 rather than the lockstep default 0.2, so that a
#: scheduling stall of a loaded 2-core machine does not trip it while learning.
WATCHDOG_S = 0.5
#: Allowance beyond the watchdog for scheduling on a loaded 2-core machine [s].
WATCHDOG_MARGIN_S = 0.1
#: Longest checker run [s].
CHECK_TIMEOUT = 120.0


def _write_params(tmp_path, interface, channel):
    files = {
        'can_bridge.yaml': ('can_bridge', {
            'can_interface': interface, 'can_channel': channel, 'tick_rate': RATE,
            'command_deadline': 1.0, 'diagnostics_period': 0.1}),
        'controller.yaml': ('controller', {'sample_rate_hz': RATE}),
        'ilc.yaml': ('ilc', {'table_file': str(tmp_path / 'learned.yaml'),
                             'patience': TRIALS + 2}),
    }
    paths = {}
    for name, (node, params) in files.items():
        lines = ['%s:' % node, '  ros__parameters:']
        lines += ['    %s: %s' % (k, json.dumps(v)) for k, v in params.items()]
        paths[node] = str(tmp_path / name)
        with open(paths[node], 'w') as handle:
            handle.write('\n'.join(lines) + '\n')
    return paths


class _Processes:
    """Start and stop the processes of one run, logs in the tmp dir."""

    def __init__(self, tmp_path, netns):
        self.tmp_path, self.netns, self.env = tmp_path, netns, ros_environment()
        self.procs = {}

    def start(self, name, cmd, ros=True, **kwargs):
        log = open(self.tmp_path / ('%s.log' % name), 'a')
        kwargs.setdefault('stdout', log)
        kwargs.setdefault('stderr', subprocess.STDOUT if kwargs['stdout'] is log else log)
        if ros:
            proc = spawn_ros_process(cmd, self.env, netns=self.netns, **kwargs)
        elif self.netns is not None:
            proc = self.netns.popen(cmd, **kwargs)
        else:
            proc = subprocess.Popen(cmd, **kwargs)
        log.close()
        self.procs[name] = proc
        return proc

    def checker(self, *args, stream=False):
        cmd = [sys.executable, stack_helpers.__file__] + list(args)
        proc = self.start('checker', cmd, stdout=subprocess.PIPE, text=True)
        if stream:
            return proc
        out, _ = proc.communicate(timeout=CHECK_TIMEOUT)
        return self.result(proc, out)

    def result(self, proc, out):
        lines = [line for line in out.splitlines() if line.startswith('RESULT ')]
        assert proc.returncode == 0 and lines, 'checker failed (%s):\n%s\n%s' % (
            proc.returncode, out, self.logs())
        return json.loads(lines[-1][len('RESULT '):])

    def logs(self):
        text = []
        for path in sorted(self.tmp_path.glob('*.log')):
            text.append('--- %s\n%s' % (path.name, path.read_text()[-3000:]))
        return '\n'.join(text)

    def stop_all(self):
        for name, proc in reversed(list(self.procs.items())):
            stop_process(proc, signal.SIGTERM if name == 'valve_sim' else signal.SIGINT)


def _stack(tmp_path, netns, interface, channel):
    params = _write_params(tmp_path, interface, channel)
    p = _Processes(tmp_path, netns)
    checker_args = ('--supply-pa', str(SUPPLY_PA), '--interface', interface,
                    '--channel', channel)
    try:
        p.start('valve_sim', [script('valve_sim'), '--interface', interface, '--channel',
                              channel, '--rate', str(RATE), '--seed', '5', '--supply-pa',
                              str(SUPPLY_PA), '--watchdog', str(WATCHDOG_S),
                              '--status-period', '1'], ros=False)
        p.start('can_bridge', [script('can_bridge'), '--ros-args', '--params-file',
                               params['can_bridge']])
        p.start('controller', [script('controller'), '--ros-args', '--params-file',
                               params['controller']])
        p.start('ilc', [script('ilc'), '--ros-args', '--params-file', params['ilc']])

        # 1. The ilc learns the row of 0.25 MPa, trial by trial.
        started = time.monotonic()
        curve = p.checker('learn', '--trials', str(TRIALS), *checker_args)['rmse_mm']
        learn_s = time.monotonic() - started
        table_file = tmp_path / 'learned.yaml'
        assert table_file.exists(), 'the ilc wrote no table file\n' + p.logs()
        saved = tmp_path / 'saved_table.yaml'
        shutil.copy(table_file, saved)
        table = read_table_file(str(saved))
        row = int(np.argmin(np.abs(np.asarray(table.pressures_pa) - P_MPA * 1e6)))
        print('\n%s, 4 processes + checker at %.0f Hz lockstep: RMSE per trial [mm] %s '
              '(%.1f s)' % (interface, RATE, ' '.join('%.5f' % r for r in curve), learn_s))
        assert curve[-1] < 0.5 * curve[0], curve
        assert all(r < curve[0] for r in curve[1:]), curve
        assert np.any(table.rows[row] != 0.0) and table.sample_rate_hz == RATE

        # 2. SIGKILL the controller in the middle of a trial: the watchdog trips to SAFE.
        proc = p.checker('watchdog', *checker_args, stream=True)
        read_line(proc, 'MIDTRIAL', CHECK_TIMEOUT)
        os.kill(p.procs['controller'].pid, signal.SIGKILL)
        killed = time.time()
        p.procs['controller'].wait(10.0)
        out, _ = proc.communicate(timeout=CHECK_TIMEOUT)
        trip = p.result(proc, out)
        assert trip['emcy_watchdog'] is not None, 'no EMCY WATCHDOG frame:\n' + p.logs()
        assert trip['safe_heartbeat'] is not None, 'no SAFE heartbeat:\n' + p.logs()
        latency = trip['emcy_watchdog'] - trip['last_command']
        print('controller killed mid-trial: EMCY WATCHDOG %.0f ms after the last command '
              '(watchdog %.0f ms), SAFE heartbeat %.0f ms after the kill, /diagnostics '
              'firmware state %s' % (1e3 * latency, 1e3 * WATCHDOG_S,
                                     1e3 * (trip['safe_heartbeat'] - killed),
                                     trip['diag_state']))
        assert trip['diag_state'] == 'SAFE'
        assert WATCHDOG_S - 0.01 <= latency <= WATCHDOG_S + WATCHDOG_MARGIN_S
        assert trip['safe_heartbeat'] - killed <= WATCHDOG_S + 0.1 + 2 * WATCHDOG_MARGIN_S

        # 3. Restart it with the saved table file: it resumes with the learned table.
        p.start('controller', [script('controller'), '--ros-args', '--params-file',
                               params['controller'], '--params-file', str(saved)])
        resumed = p.checker('resume', *checker_args)
        print('restarted with --params-file %s: first trial RMSE %.5f mm (feedback only '
              '%.5f, learned %.5f)' % (saved.name, resumed['rmse_mm'][0], curve[0], curve[-1]))
        assert np.array_equal(np.asarray(resumed['table_rows']), table.rows.reshape(-1))
        assert resumed['rmse_mm'][0] < 0.3 * curve[0]
        for name in ('can_bridge', 'ilc', 'valve_sim'):
            assert p.procs[name].poll() is None, '%s died\n%s' % (name, p.logs())
    finally:
        p.stop_all()


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize('transport', [
    pytest.param('udp_multicast', marks=pytest.mark.netns),
    pytest.param('vcan', marks=pytest.mark.vcan)])
def test_four_processes_learn_trip_watchdog_and_resume(transport, request, tmp_path):
    if transport == 'udp_multicast':
        _stack(tmp_path, request.getfixturevalue('netns'), 'udp_multicast', GROUP)
    else:
        _stack(tmp_path, None, 'socketcan', request.getfixturevalue('vcan'))
