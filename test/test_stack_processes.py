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

After the ilc learned the row, reliability case 7 (doc/reliability.md): ``REPETITIONS`` times the
controller is SIGKILLed in the middle of a trial and restarted with ``--params-file`` of the
saved table, then the bridge is SIGKILLed in the middle of a trial and restarted. The
checker opens its sniffing bus before the trial and prints ``MIDTRIAL`` when the poppet's
step shows on the bus; every kill must trip the emulator's watchdog (EMCY WATCHDOG, SAFE
heartbeat) within its timeout, every run after a controller restart starts with the learned
table, and the ilc must not learn from any interrupted trial (its log and the controller's
say what became of them). A last orderly restart from the file resumes with the learned
table: its first trial has the learned RMSE.
"""

import collections
import os
import re
import shutil
import signal
import time

import numpy as np
from poppet_valve_ros.controllers.table_file import read_table_file
from poppet_valve_ros.references import PAPER_REFERENCE
from poppet_valve_ros.testing.rig import read_line
from poppet_valve_ros.testing.rig import STALL_LOST_TIMEOUT_S
from poppet_valve_ros.testing.rig import script
from poppet_valve_ros.testing.rig import stop_process
from poppet_valve_ros.testing.rig import wait_for
import pytest
import stack_helpers

#: IPv4 multicast group of the udp_multicast bus (routed to lo inside the namespace).
GROUP = '239.74.163.2'
RATE = 2_000.0
P_MPA = 0.25
SUPPLY_PA = 101_325.0 + P_MPA * 1e6
TRIALS = 4
#: Command watchdog of valve_sim [s]: 0.5 rather than the lockstep default 0.2, so that a
#: scheduling stall of a loaded 2-core machine does not trip it while learning.
WATCHDOG_S = 0.5
# The bridge's heartbeat silence before it declares the valve lost is the rig's
# STALL_LOST_TIMEOUT_S (3 s) rather than the 0.35 s default, for the same reason (a loss
# latches the controller's safe state and ends the learning; heartbeat loss is reliability
# case 4, not this one). With 1 s, a run on this machine under 75 % CPU pressure
# (/proc/pressure/cpu) still saw 1 s without a heartbeat mid-learning (a stall of
# valve_sim, or of the bridge: it dates a heartbeat when it reads it, not by its receive
# stamp).
#: Allowance beyond the watchdog for scheduling on a loaded 2-core machine [s].
WATCHDOG_MARGIN_S = 0.1
#: Nice value change of valve_sim. It stands in for a valve, which runs its watchdog on a
#: processor of its own; among five busy processes on 2 cores at the default priority it was
#: starved for up to 0.3 s at the moment of a kill (trip 0.63 and 0.80 s after the last
#: command, watchdog 0.5 s, with a second test run loading the machine).
VALVE_SIM_NICE = -10
#: Longest checker run [s]: a guard against a checker that hangs; its waits are in the
#: valve's ticks (``stack_helpers.STALL_S``, ``TRIAL_BUDGET_S``), not in wall time.
CHECK_TIMEOUT = 600.0
#: Times the controller, then the bridge, is killed mid-trial and restarted (reliability case 7).
REPETITIONS = 5
#: Ticks of a trial after the step of the paper reference starts (a kill before the last of
#: them is mid-trial).
TICKS_AFTER_STEP = round((PAPER_REFERENCE['duration'] - PAPER_REFERENCE['delay']) * RATE)


def _write_params(tmp_path, interface, channel):
    return stack_helpers.write_params(tmp_path, {
        'can_bridge': {
            'can_interface': interface, 'can_channel': channel, 'tick_rate': RATE,
            'command_deadline': 1.0, 'diagnostics_period': 0.1,
            'valve_lost_timeout': STALL_LOST_TIMEOUT_S},
        'controller': {'sample_rate_hz': RATE},
        'ilc': {'table_file': str(tmp_path / 'learned.yaml'), 'patience': TRIALS + 2}})


def _kill_mid_trial(p, victim, checker_args):
    """SIGKILL ``victim`` (a process of ``p``) in the middle of a trial; return the trip."""
    args = ['watchdog', '--reset-fault'] + list(checker_args)
    if victim == 'can_bridge':  # the publisher of /diagnostics is dead: do not wait for it
        args += ['--diag-timeout', '0']
    proc = p.checker(*args, stream=True)
    try:
        read_line(proc, 'MIDTRIAL', CHECK_TIMEOUT)
    except TimeoutError as exc:     # say why: the checker's output and every log
        proc.kill()
        out, _ = proc.communicate()
        raise AssertionError('checker (%s kill) printed no MIDTRIAL: %s, exit %s:\n%s\n%s'
                             % (victim, exc, proc.returncode, out, p.logs())) from exc
    os.kill(p.procs[victim].pid, signal.SIGKILL)
    killed = time.time()
    p.procs[victim].wait(10.0)
    out, _ = proc.communicate(timeout=CHECK_TIMEOUT)
    trip = p.result(proc, out)
    trip['latency'] = trip['safe_after_kill'] = None
    if trip['emcy_watchdog'] is not None and trip['last_command'] is not None:
        trip['latency'] = trip['emcy_watchdog'] - trip['last_command']
    if trip['safe_heartbeat'] is not None:
        trip['safe_after_kill'] = trip['safe_heartbeat'] - killed
    return trip


#: A trial record in the controller's log: RMSE [mm], valid or INVALID.
CONTROLLER_RECORD = re.compile(r'\[controller\]: trial \d+ \(\w+\): dP_init \S+ MPa, RMSE '
                               r'(\S+) mm, (valid|INVALID)')
#: The ilc's outcome of a trial record in its log: action.
ILC_OUTCOME = re.compile(r'\[ilc\]: (?:refused )?trial \d+ at \S+ MPa, RMSE \S+ mm: (\w+):')


def _matches(path, offset, pattern):
    """Return the groups of ``pattern`` in the log at ``path`` from byte ``offset`` on."""
    with open(path, 'rb') as log:
        log.seek(offset)
        text = log.read().decode(errors='replace')
    return [m.groups() for m in pattern.finditer(text)]


def _ms(values):
    return ' '.join('%.0f' % (1e3 * x) for x in values) or '-'


def _judge_kills(interface, trips, reliability_figure):
    """Record the figure of each kind of kill, then assert every trip kept its deadline."""
    low, high = WATCHDOG_S - 0.01, WATCHDOG_S + WATCHDOG_MARGIN_S
    safe_limit = WATCHDOG_S + 0.1 + 2 * WATCHDOG_MARGIN_S
    for victim, runs in trips.items():
        latencies = [t['latency'] for t in runs if t['latency'] is not None]
        safe = [t['safe_after_kill'] for t in runs if t['safe_after_kill'] is not None]
        into = [t['ticks_after_trigger'] for t in runs if t['ticks_after_trigger'] is not None]
        diag = sum(t['diag_state'] == 'SAFE' for t in runs)
        print('%s killed mid-trial %d x: EMCY WATCHDOG %s ms after the last command '
              '(watchdog %.0f ms), SAFE heartbeat %s ms after the kill, killed %s ticks after '
              'the step' % (victim, len(runs), _ms(latencies), 1e3 * WATCHDOG_S, _ms(safe),
                            ' '.join(map(str, into))))
        measured = ('%d of %d tripped: EMCY WATCHDOG %s ms after the last command (worst %s '
                    'ms, watchdog_s %.0f ms); SAFE heartbeat at most %s ms after the kill; '
                    'killed %s ticks into the %d after the step'
                    % (len(latencies), len(runs), _ms(latencies),
                       _ms([max(latencies)] if latencies else []), 1e3 * WATCHDOG_S,
                       _ms([max(safe)] if safe else []),
                       '%d..%d' % (min(into), max(into)) if into else '-', TICKS_AFTER_STEP))
        if victim == 'controller':
            measured += '; /diagnostics SAFE %d of %d' % (diag, len(runs))
        reliability_figure(
            7, '%s SIGKILLed mid-trial, %d x (%s, 4 processes)' % (victim, len(runs),
                                                                   interface),
            measured, 'every kill trips within [%.0f, %.0f] ms of the last command, SAFE '
            'heartbeat within %.0f ms of the kill' % (1e3 * low, 1e3 * high, 1e3 * safe_limit))
    for victim, runs in trips.items():
        for t in runs:
            assert t['latency'] is not None and low <= t['latency'] <= high, (victim, t)
            assert t['safe_after_kill'] is not None and t['safe_after_kill'] <= safe_limit, \
                (victim, t)
            if victim == 'controller':
                assert t['diag_state'] == 'SAFE', (victim, t)
            # The test's premise: the node died before the trial's end.
            assert t['ticks_after_trigger'] is not None and \
                t['ticks_after_trigger'] < TICKS_AFTER_STEP, (victim, t)


def _stack(tmp_path, netns, interface, channel, reliability_figure):
    params = _write_params(tmp_path, interface, channel)
    p = stack_helpers.Processes(tmp_path, netns, CHECK_TIMEOUT)
    checker_args = ('--supply-pa', str(SUPPLY_PA), '--interface', interface,
                    '--channel', channel)
    try:
        p.start('valve_sim', [script('valve_sim'), '--interface', interface, '--channel',
                              channel, '--rate', str(RATE), '--seed', '5', '--supply-pa',
                              str(SUPPLY_PA), '--watchdog', str(WATCHDOG_S),
                              '--status-period', '1', '--nice', str(VALVE_SIM_NICE)],
                ros=False)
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

        # 2. REPETITIONS times: SIGKILL the controller in the middle of a trial and restart
        #    it with the saved table file, then SIGKILL the bridge in the middle of a trial
        #    and restart it. Every kill must trip the watchdog to SAFE within its timeout.
        restart = {
            'controller': [script('controller'), '--ros-args', '--params-file',
                           params['controller'], '--params-file', str(saved)],
            'can_bridge': [script('can_bridge'), '--ros-args', '--params-file',
                           params['can_bridge']]}
        logs = {name: tmp_path / ('%s.log' % name) for name in ('controller', 'ilc')}
        marks = {name: path.stat().st_size for name, path in logs.items()}
        trips = {'controller': [], 'can_bridge': []}
        for _ in range(REPETITIONS):
            for victim in ('controller', 'can_bridge'):
                trips[victim].append(_kill_mid_trial(p, victim, checker_args))
                p.start(victim, restart[victim])

        # 3. What became of the interrupted trials: the controller publishes the record of a
        #    trial it survived (stopped now, it publishes one still open); the ilc must not
        #    learn from any of them.
        stop_process(p.procs['controller'])
        records = _matches(logs['controller'], marks['controller'], CONTROLLER_RECORD)
        wait_for(  # the ilc logs its outcome of each record
            lambda: len(_matches(logs['ilc'], marks['ilc'], ILC_OUTCOME)) >= len(records), 5.0)
        outcomes = _matches(logs['ilc'], marks['ilc'], ILC_OUTCOME)

        # 4. Restarted with the saved table file, the controller resumes with the learned
        #    table (after each kill as after an orderly stop).
        p.start('controller', restart['controller'])
        resumed = p.checker('resume', '--reset-fault', *checker_args)
        print('restarted with --params-file %s: first trial RMSE %.5f mm (feedback only '
              '%.5f, learned %.5f)' % (saved.name, resumed['rmse_mm'][0], curve[0], curve[-1]))
        for name in ('can_bridge', 'ilc', 'valve_sim', 'controller'):
            assert p.procs[name].poll() is None, '%s died\n%s' % (name, p.logs())
        _judge_kills(interface, trips, reliability_figure)
        rows = table.rows.reshape(-1)
        # The runs that started right after a restart from the file (and the first run).
        with_table = [np.array_equal(np.asarray(t['table_rows']), rows)
                      for t in trips['controller'][:1] + trips['can_bridge'] + [resumed]]
        valid = [r for r in records if r[1] == 'valid']
        learned = [o for o in outcomes if o[0] == 'updated']
        reliability_figure(
            7, 'controller restarted %d x with the saved table file (%s)'
            % (REPETITIONS + 1, interface),
            '%d of %d runs after a restart started with the learned table; first trial after '
            'the last restart RMSE %.5f mm (feedback only %.5f, learned %.5f); of the %d '
            'interrupted trials %d records published (%d valid), the ilc %s'
            % (sum(with_table), len(with_table), resumed['rmse_mm'][0], curve[0], curve[-1],
               2 * REPETITIONS, len(records), len(valid),
               ', '.join('%s %d' % (action, n) for action, n in sorted(
                   collections.Counter(o[0] for o in outcomes).items())) or 'saw none'),
            'learned table after every restart, RMSE < 0.3 x feedback only, 0 interrupted '
            'trials learned from')
        assert all(with_table), with_table
        assert np.array_equal(np.asarray(resumed['table_rows']), rows)
        assert resumed['rmse_mm'][0] < 0.3 * curve[0]
        assert not learned, 'the ilc learned from a trial interrupted by a kill: %r' % learned
    finally:
        p.stop_all()


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.reliability
@pytest.mark.timeout(stack_helpers.TEST_TIMEOUT)
@pytest.mark.parametrize('transport', [
    pytest.param('udp_multicast', marks=pytest.mark.netns),
    pytest.param('vcan', marks=pytest.mark.vcan)])
def test_four_processes_learn_trip_watchdog_and_resume(transport, request, tmp_path,
                                                       reliability_figure):
    if transport == 'udp_multicast':
        _stack(tmp_path, request.getfixturevalue('netns'), 'udp_multicast', GROUP,
               reliability_figure)
    else:
        _stack(tmp_path, None, 'socketcan', request.getfixturevalue('vcan'), reliability_figure)
