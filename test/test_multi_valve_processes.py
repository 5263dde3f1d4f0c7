"""
Several valves on one CAN bus across processes, each learning its own table at its pressure.

The layout of ``launch/poppet_valve.launch.py valves:=2`` (``poppet_valve_ros.bus_layout``):
valve 1 with its regulator at node 15 and its can_bridge, controller and ilc under
``/valve1``; valve 2 with its regulator at node 14 under ``/valve2``. Per valve a valve_sim
and a ``valve_host`` (the three nodes composed, ``-r __ns:=/valve<id>``, parameter files
keyed by the nodes' full names), two checkers (``test/stack_helpers.py``, each in its
valve's namespace) and a sniffer on one ``udp_multicast`` bus inside the private network
namespace of the ``netns`` fixture, lockstep at 2 kHz as in ``test_stack_processes``. (With
the three nodes as processes of their own, eleven busy processes on 2 cores, the second
valve ran at about 80 ticks/s and a trial did not end within 40 s.) Each valve's supply is
set to its own pressure and both learn at the same time; then each valve alone on the bus
repeats its run (same seeds, namespaces and ids) as the reference.

What must hold: each valve learns (its last trial below 0.3 of its first, feedback-only
one, and that first trial within 15 % of its run alone); each learned table is its own (the
row of its pressure learned, the other valve's row untouched; each table file keyed by its
controller's full name); no frame of one valve is used by the other: each bridge counts the
other's frames as ``other_node`` and none with a cause a foreign frame taken for its own
would have (bad CRC: the data ids differ per node), each emulator ignores them. Printed:
both learning curves beside the runs alone and their largest difference, and, from a
sniffer on the bus, the frames per second and the bus load they would make at 1 Mbit/s.

In the host loop the curves are not asserted trial by trial: ``udp_multicast`` drops
datagrams when a receiver is starved of CPU for longer than its socket buffer lasts (about
0.2 s of this traffic), a trial that lost a state sample is invalid and not learned from,
and the learning of that valve is one trial behind from there on (seen in 3 of 5 runs: 2 to
10 % apart trial by trial when no trial was lost, up to 280 % one trial behind).

Three valves in valve-loop mode (``loop_mode: valve``, 16 kHz in each valve, the layout of
``valves:=3``: regulators 15, 14, 13): a lost telemetry datagram spoils nothing and a lost
frame of a program or log is sent again; the other valves' transfer frames count
``other_node`` at each bridge like their DBC frames. There the curves are asserted too: a
lockstep valve in valve-loop mode runs only for its orders (SETTLE, HOLD) and its trials
(``valve_sim --idle-rate 0``), so its ticks, and with them its noise and its learning, are
the same whatever the other valves cost its host in wall clock.
"""

import json
import subprocess
import sys
import textwrap

from poppet_valve_ros.bus_layout import bus_layout
from poppet_valve_ros.controllers.table_file import read_table_file
from poppet_valve_ros.experiment.paper import TABLE_PRESSURES_MPA
from poppet_valve_ros.testing.rig import script
from poppet_valve_ros.testing.rig import STALL_LOST_TIMEOUT_S
import pytest
import stack_helpers

#: IPv4 multicast group of the bus (routed to lo inside the namespace).
GROUP = '239.74.163.5'
RATE = 2_000.0
#: Valve-loop mode: the valve's own loop runs the paper's rate.
VALVE_LOOP_RATE = 16_000.0
#: Supply pressure of each valve [MPa gauge]: valves 1, 2, 3 (all table pressures).
PRESSURES_MPA = (0.25, 0.30, 0.20)
TRIALS = 4
#: Command watchdog of each valve_sim [s]. On 2 cores a valve's host loop was starved for
#: 0.51 s (valve_sim command_gaps max_ms 506: a 0.5 s watchdog tripped), and a command the
#: bus dropped is answered again only ``command_deadline`` (1 s here) later: two lost in a
#: row tripped a 2 s watchdog. The watchdog is not what this test is about (its trip is
#: test_stack_processes'); lockstep, the learning does not depend on it.
WATCHDOG_S = 5.0
#: Nice value change of each valve_sim (see test_stack_processes.VALVE_SIM_NICE); none in
#: valve-loop mode, where an emulator computes flat out while it has work and, ahead of the
#: others, starved the bridges' receivers until datagrams were dropped.
VALVE_SIM_NICE = {'host': -10, 'valve': 0}
#: Valve-loop mode: telemetry every this many ticks (every process reads every frame of the
#: bus: fewer frames, fewer datagrams dropped by a starved receiver); a lost block sent
#: again up to this many times.
VALVE_LOOP_DECIMATION = 64
VALVE_LOOP_RETRIES = 10
#: Valve-loop mode: the valves' slow random drifts (friction, regulator; Ornstein-Uhlenbeck
#: with 1-2 s correlation) off: what this test compares is isolation.
NO_DRIFT_YAML = 'variation:\n  supply_drift: 0.0\n  friction_drift: 0.0\n'
#: Longest checker run [s]: a guard against a checker that hangs, no more. Its waits last
#: as long as the valve's ticks advance (``tick_timing.TickProgress``): on a slow machine
#: the lockstep crawled at 25-50 ticks/s, and a run then takes minutes, not seconds.
CHECK_TIMEOUT = 900.0
#: Largest relative difference of a trial's RMSE from the valve's run alone.
CURVE_TOLERANCE = 0.15
#: Rejects that a frame of the other valve decoded as one's own would cause, at the bridge
#: and at the emulator (which filters by node id before it decodes).
FOREIGN_CAUSES = ('bad_crc', 'unknown_id', 'wrong_length', 'decode_error', 'out_of_range')
FIRMWARE_FOREIGN_CAUSES = ('rx_bad_crc', 'rx_unknown_id', 'rx_wrong_length',
                           'rx_decode_error', 'rx_out_of_range')

# Counts every frame on the bus until SIGTERM, then prints a JSON summary: frames by
# identifier and the seconds counted; the exact bits (bus_budget.classic_frame_bits) of one
# frame in SAMPLE of each identifier, their mean times the count giving the bus bits (every
# frame would cost this process more than the valves' own loops).
_SNIFFER = textwrap.dedent('''
    import json, signal, sys
    import can
    from poppet_valve_ros.can_codec.bus_budget import classic_frame_bits
    from poppet_valve_ros.launcher import watch_parent
    watch_parent()
    SAMPLE = 16
    stop = []
    signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
    bus = can.Bus(interface='udp_multicast', channel=sys.argv[1])
    print('ready', flush=True)
    ids, sampled, first, last = {}, {}, None, None
    while not stop:
        msg = bus.recv(0.1)
        if msg is None or msg.is_error_frame:
            continue
        first = msg.timestamp if first is None else first
        last = msg.timestamp
        n = ids[msg.arbitration_id] = ids.get(msg.arbitration_id, 0) + 1
        if n % SAMPLE == 1:
            sampled.setdefault(msg.arbitration_id, []).append(
                classic_frame_bits(msg.arbitration_id, msg.data))
    bus.shutdown()
    bits = sum(count * sum(sampled[k]) / len(sampled[k]) for k, count in ids.items())
    print(json.dumps({'ids': {str(k): v for k, v in ids.items()}, 'bits': bits,
                      'seconds': (last - first) if first is not None else 0.0}), flush=True)
''')


def _start_valve(p, tmp_path, slot, supply_pa, loop):
    ns = slot.namespace
    rate = VALVE_LOOP_RATE if loop == 'valve' else RATE
    params = stack_helpers.write_params(tmp_path, {
        'can_bridge': {
            'can_interface': 'udp_multicast', 'can_channel': GROUP, 'tick_rate': rate,
            'node_id': slot.node_id, 'supply_node_id': slot.supply_node_id,
            'command_deadline': 1.0, 'diagnostics_period': 0.1,
            'valve_lost_timeout': STALL_LOST_TIMEOUT_S, 'loop_mode': loop,
            **({'transfer_retries': VALVE_LOOP_RETRIES} if loop == 'valve' else {})},
        'controller': {'sample_rate_hz': rate, 'loop_mode': loop,
                       **({'telemetry_decimation': VALVE_LOOP_DECIMATION}
                          if loop == 'valve' else {})},
        'ilc': {'table_file': str(tmp_path / ('%s_learned.yaml' % ns)),
                'patience': TRIALS + 2}}, ns)
    config = []
    if loop == 'valve':
        path = tmp_path / 'valve_sim_no_drift.yaml'
        path.write_text(NO_DRIFT_YAML)
        config = ['--config', str(path)]
    p.start('valve_sim_' + ns, [
        script('valve_sim'), '--interface', 'udp_multicast', '--channel', GROUP, *config,
        '--node-id', str(slot.node_id), '--supply-node-id', str(slot.supply_node_id),
        '--rate', str(rate), '--seed', '5', '--supply-pa', str(supply_pa),
        *(['--idle-rate', '0'] if loop == 'valve' else []),
        '--watchdog', str(WATCHDOG_S), '--status-period', '1', '--nice',
        str(VALVE_SIM_NICE[loop])],
        ros=False)
    files = sum((['--params-file', params[node]] for node in ('can_bridge', 'controller',
                                                              'ilc')), [])
    p.start('valve_host_' + ns, [script('valve_host'), '--ros-args', '-r', '__ns:=/' + ns]
            + files)


def _firmware_counts(p, ns):
    """Return (ignored, rejects text) of the last status line of a valve_sim's log."""
    lines = [line for line in (p.tmp_path / ('valve_sim_%s.log' % ns)).read_text().splitlines()
             if line.startswith('valve_sim node')]
    words = lines[-1].split()
    ignored = int(words[words.index('ignored') + 1])
    rejects = lines[-1].split('rejects {', 1)[1].split('}', 1)[0]
    return ignored, rejects


def _run(tmp_path, netns, slots, loop='host'):
    """Run the valves of ``slots`` together on one bus; return their results, the bus's."""
    p = stack_helpers.Processes(tmp_path, netns, CHECK_TIMEOUT)
    pressures = {slot.node_id: PRESSURES_MPA[slot.node_id - 1] for slot in slots}
    sniffer = p.start('sniffer', [sys.executable, '-c', _SNIFFER, GROUP], ros=False,
                      stdout=subprocess.PIPE, text=True)
    try:
        assert sniffer.stdout.readline().strip() == 'ready'
        for slot in slots:
            _start_valve(p, tmp_path, slot, 101_325.0 + pressures[slot.node_id] * 1e6, loop)
        checkers = [p.checker('learn', '--trials', str(TRIALS), '--supply-pa',
                              str(101_325.0 + pressures[slot.node_id] * 1e6),
                              '--node-id', str(slot.node_id), '--interface', 'udp_multicast',
                              '--channel', GROUP, '--rate',
                              str(VALVE_LOOP_RATE if loop == 'valve' else RATE),
                              *(['--valve-loop'] if loop == 'valve' else []),
                              stream=True, name='checker_' + slot.namespace,
                              namespace=slot.namespace)
                    for slot in slots]
        results = {}
        for slot, proc in zip(slots, checkers):
            out, _ = proc.communicate(timeout=CHECK_TIMEOUT)
            results[slot.node_id] = p.result(proc, out)
    finally:
        sniffer.terminate()
        bus_out, _ = sniffer.communicate(timeout=30)
        p.stop_all()
    for slot in slots:
        results[slot.node_id]['firmware'] = _firmware_counts(p, slot.namespace)
    return results, json.loads(bus_out.strip().splitlines()[-1])


def _run_together_and_alone(tmp_path, netns, slots, loop):
    together_dir = tmp_path / 'together'
    together_dir.mkdir()
    together, bus = _run(together_dir, netns, slots, loop)
    alone = {}
    for slot in slots:
        alone_dir = tmp_path / ('alone_' + slot.namespace)
        alone_dir.mkdir()
        alone[slot.node_id] = _run(alone_dir, netns, [slot], loop)[0][slot.node_id]
    return together_dir, together, alone, bus


def _check(slots, together_dir, together, alone, bus, what, curves_asserted):
    """Check isolation and learning of every valve; print curves and the bus load."""
    seconds = bus['seconds']
    frames = sum(bus['ids'].values())
    load = bus['bits'] / seconds / 1e6
    print('\n%s on one udp_multicast bus: %d frames in %.1f s (%.0f frames/s), %.1f %% of a '
          '1 Mbit/s bus (exact bits of the frames seen)'
          % (what, frames, seconds, frames / seconds, 100 * load))
    for slot in slots:
        mine, solo = together[slot.node_id], alone[slot.node_id]
        diag = mine['diagnostics']
        other = int(diag.get('rejected/other_node', 0))
        # What a frame of another valve taken for one's own would cause: a CRC that
        # fails (the data ids differ per node), an identifier refused, a wrong length.
        foreign = {k: int(diag.get('rejected/' + k, 0)) for k in FOREIGN_CAUSES}
        timing = {k[len('rejected/'):]: v for k, v in diag.items()
                  if k.startswith('rejected/') and int(v)
                  and k[len('rejected/'):] not in FOREIGN_CAUSES + ('other_node',)}
        ignored, fw_rejects = mine['firmware']
        print('%s (node %d, regulator %d, %.2f MPa): RMSE per trial [mm] together %s, alone '
              '%s; bridge: %d frames of the other valves counted other_node, %s; other '
              'rejects (lockstep re-sends, datagrams the loaded bus dropped) %s; re-answered '
              'samples %s; valve_sim: %d frames ignored, rejects {%s}; valve-loop host %s'
              % (slot.namespace, slot.node_id, slot.supply_node_id,
                 PRESSURES_MPA[slot.node_id - 1],
                 ' '.join('%.5f' % x for x in mine['rmse_mm']),
                 ' '.join('%.5f' % x for x in solo['rmse_mm']), other, foreign,
                 timing or 'none', diag.get('valve/re-answered samples'), ignored,
                 fw_rejects, diag.get('valve/valve loop host', 'none')))
        assert other > 0, 'the bridge never saw another valve: not one shared bus'
        assert not any(foreign.values()), foreign
        assert not any(cause in fw_rejects for cause in FIRMWARE_FOREIGN_CAUSES), fw_rejects
        assert ignored > 0
        assert mine['rmse_mm'][-1] < 0.3 * mine['rmse_mm'][0]      # it learned
        assert mine['rmse_mm'][0] == pytest.approx(solo['rmse_mm'][0], rel=CURVE_TOLERANCE)
        worst = max(abs(a - b) / b for a, b in zip(mine['rmse_mm'], solo['rmse_mm']))
        print('  largest difference of a trial from the run alone: %.0f %%%s'
              % (100 * worst, '' if worst <= CURVE_TOLERANCE else
                 ' (more than %.0f %%; see the docstring of this test)'
                 % (100 * CURVE_TOLERANCE)))
        if curves_asserted:
            assert worst <= CURVE_TOLERANCE, (mine['rmse_mm'], solo['rmse_mm'])
        saved = str(together_dir / ('%s_learned.yaml' % slot.namespace))
        assert read_table_file(saved, slot.node_name('controller')) is not None
    # Each valve learned at its own pressure only: its row there moved, the others' stayed.
    nodes = [slot.node_id for slot in slots]
    peaks = {node: together[node]['row_peaks'] for node in nodes}
    row_of = {node: TABLE_PRESSURES_MPA.index(PRESSURES_MPA[node - 1]) for node in nodes}
    for node in nodes:
        assert len(peaks[node]) == len(TABLE_PRESSURES_MPA)
        assert peaks[node][row_of[node]] > 0.0
        for other in nodes:
            if other != node:
                assert peaks[node][row_of[other]] == 0.0, (node, other, peaks[node])


@pytest.mark.netns
@pytest.mark.slow
@pytest.mark.timeout(stack_helpers.TEST_TIMEOUT)
def test_two_valves_on_one_bus_learn_their_own_tables(tmp_path, netns):
    slots = bus_layout('2')
    assert [(s.namespace, s.node_id, s.supply_node_id) for s in slots] == [
        ('valve1', 1, 15), ('valve2', 2, 14)]
    together_dir, together, alone, bus = _run_together_and_alone(tmp_path, netns, slots,
                                                                 'host')
    _check(slots, together_dir, together, alone, bus,
           'two valves, %g Hz lockstep host loop' % RATE, curves_asserted=False)


@pytest.mark.netns
@pytest.mark.slow
@pytest.mark.timeout(stack_helpers.TEST_TIMEOUT)
def test_two_valves_in_valve_loop_mode_learn_their_own_tables(tmp_path, netns):
    """The two valves of the host-loop case in valve-loop mode: every trial within 15 %."""
    slots = bus_layout('2')
    together_dir, together, alone, bus = _run_together_and_alone(tmp_path, netns, slots,
                                                                 'valve')
    _check(slots, together_dir, together, alone, bus,
           'two valves, valve-loop mode at %g Hz' % VALVE_LOOP_RATE, curves_asserted=True)


@pytest.mark.netns
@pytest.mark.slow
@pytest.mark.timeout(stack_helpers.TEST_TIMEOUT)
def test_three_valves_in_valve_loop_mode_learn_their_own_tables(tmp_path, netns):
    """
    Learn in valve-loop mode: isolation and learning as above, every trial within 15 %.

    A dropped datagram spoils nothing there (a lost block frame is sent again), and the
    valve's ticks are its own (module docstring): each curve is its run alone's (equal to
    the last digit in every run so far).
    """
    slots = bus_layout('3')
    assert [(s.node_id, s.supply_node_id) for s in slots] == [(1, 15), (2, 14), (3, 13)]
    together_dir, together, alone, bus = _run_together_and_alone(tmp_path, netns, slots,
                                                                 'valve')
    _check(slots, together_dir, together, alone, bus,
           'three valves, valve-loop mode at %g Hz' % VALVE_LOOP_RATE, curves_asserted=True)
