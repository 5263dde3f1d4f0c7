"""
Tests of the firmware emulator ``valve_sim`` over python-can's ``virtual`` bus, in process.

The emulator runs in a thread on one virtual bus; a small host built on the codec
(:class:`~poppet_valve_ros.firmware.echo_host.EchoHost`) talks to it on another bus of the
same channel. Figures (times, counts) are printed; run with ``-s`` to see them.
"""

import contextlib
import itertools
import random
import threading
import time

import can
from poppet_valve_ros.can_codec import e2e_crc
from poppet_valve_ros.can_codec import E2EStatus
from poppet_valve_ros.can_codec import ErrorCode
from poppet_valve_ros.can_codec import FirmwareState
from poppet_valve_ros.can_codec import Heartbeat
from poppet_valve_ros.can_codec import SupplyState
from poppet_valve_ros.can_codec import ValveMode
from poppet_valve_ros.can_codec import ValveProtocol
from poppet_valve_ros.can_codec import ValveState
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.firmware import valve_sim
from poppet_valve_ros.firmware.echo_host import EchoHost
from poppet_valve_ros.firmware.echo_host import sine_policy
from poppet_valve_ros.firmware.emulator import FirmwareConfig
from poppet_valve_ros.firmware.emulator import ValveFirmware
import pytest

_channels = itertools.count()
#: Margin allowed beyond the watchdog timeout on this shared 2-core machine [s].
WATCHDOG_MARGIN_S = 0.05


@contextlib.contextmanager
def rig(**config):
    """Yield (firmware, host) on a fresh virtual channel; stop and shut down afterwards."""
    channel = 'valve_sim_test_%d' % next(_channels)
    fw_bus = can.Bus(interface='virtual', channel=channel)
    host_bus = can.Bus(interface='virtual', channel=channel)
    try:
        firmware = ValveFirmware(fw_bus, FirmwareConfig(**config))
        thread = threading.Thread(target=firmware.run, daemon=True)
        thread.start()
        try:
            yield firmware, EchoHost(host_bus)
        finally:
            firmware.stop()
            thread.join(5.0)
            assert not thread.is_alive(), 'firmware loop did not stop'
    finally:
        fw_bus.shutdown()
        host_bus.shutdown()


def _is_state(frame):
    return isinstance(frame, ValveState)


def _lockstep_trace(seed, enable_tick=20, n_ticks=1200):
    # idle 20 Hz: the host answers within 50 ms, so pacing never decides a tick's command.
    with rig(seed=seed, idle_rate_hz=20.0) as (firmware, host):
        stop_tick = enable_tick + n_ticks - 1
        trace = host.run_lockstep(stop_tick + 1, sine_policy(enable_tick), stop_tick=stop_tick)
        pressures = dict(host.pressures)
    rows = [row + (pressures.get(row[0]),) for row in trace if row[0] >= enable_tick]
    assert len(rows) == n_ticks
    return rows


def test_lockstep_same_seed_same_trace_bit_for_bit():
    first = _lockstep_trace(seed=7)
    second = _lockstep_trace(seed=7)
    other = _lockstep_trace(seed=8)
    assert first == second
    assert first != other
    assert all(row[3] for row in first[1:]), 'ACTIVE from the tick after the ENABLE'
    positions = [row[1] for row in first]
    print('\nlockstep trace: %d ticks, position %.1f..%.1f um, identical for seed 7'
          % (len(first), 1e6 * min(positions), 1e6 * max(positions)))
    assert max(positions) - min(positions) > 1e-5, 'the sine current moves the poppet'


def test_lockstep_ticks_advance_only_when_answered():
    with rig(seed=1, retry_s=0.005) as (firmware, host):
        trace = host.run_lockstep(100)
        assert len(trace) == 100
        last = trace[-1][0]
        resends_before = firmware.stats['resends']
        seen = set()
        end = time.monotonic() + 0.1          # well inside the 0.2 s watchdog
        while time.monotonic() < end:
            frame = host.poll(0.01)
            if _is_state(frame):
                seen.add(frame.tick)
        resends = firmware.stats['resends'] - resends_before
        print('\nunanswered for 0.1 s: ticks seen %s, %d resends' % (sorted(seen), resends))
        assert seen == {last + 1}, 'no tick advances while unanswered'
        assert resends >= 10
        assert firmware.state is FirmwareState.ACTIVE
        # Answering again resumes from that very tick.
        more = host.run_lockstep(50)
        assert more[0][0] == last + 1 and more[-1][0] == last + 50


def test_lockstep_first_tick_resend_after_initial():
    with rig(seed=1, retry_s=0.005, idle_rate_hz=1.0) as (firmware, host):
        start = time.monotonic()
        trace = host.run_lockstep(2)
        elapsed = time.monotonic() - start
        used = {k: v for k, v in firmware.rejects().items() if v}
        print('\nfirst tick answered after %.1f ms; host rejects %s; firmware rejects %s'
              % (1e3 * elapsed, host.rejects, used))
        assert [row[0] for row in trace] == [1, 2]
        # The host dropped the first state (INITIAL), the firmware the first command.
        assert host.protocol.checker('VALVE_STATE').counts[E2EStatus.INITIAL] == 1
        assert firmware.rejects()['rx_resync'] == 1
        assert firmware.stats['resends'] >= 2
        assert elapsed < 0.5, 'the resends, not the 1 s idle pace, advanced the tick'


def _wait_state(host, predicate, timeout):
    return host.wait_for(lambda f: _is_state(f) and predicate(f), timeout)


def _answer_for(host, seconds, mode, current=0.0):
    """Answer every state for some time; return the last state seen."""
    last = None
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        frame = host.poll(0.01)
        if _is_state(frame):
            host.send_command(frame.tick, current, mode)
            last = frame
    return last


@pytest.mark.parametrize('mode, watchdog_s', [('lockstep', 0.2), ('realtime', 0.05)])
@pytest.mark.parametrize('rearm', [ValveMode.DISABLE, ValveMode.RESET_FAULT])
def test_watchdog_trips_and_needs_explicit_enable(mode, watchdog_s, rearm):
    rate = 16_000.0 if mode == 'lockstep' else 1_000.0
    with rig(seed=2, mode=mode, rate_hz=rate, watchdog_s=watchdog_s) as (firmware, host):
        state = _answer_for(host, 0.15, ValveMode.ENABLE, 0.01)
        assert state is not None and state.enabled
        t_stop = time.monotonic()            # the host stops answering here
        tripped = _wait_state(host, lambda f: f.watchdog_tripped, 2.0)
        t_seen = time.monotonic()
        assert tripped is not None and not tripped.enabled
        latency = firmware.last_watchdog_latency_s
        print('\n%s watchdog %.3f s: tripped %.1f ms after the last valid command, seen by '
              'the host %.1f ms after it stopped'
              % (mode, watchdog_s, 1e3 * latency, 1e3 * (t_seen - t_stop)))
        assert watchdog_s <= latency <= watchdog_s + WATCHDOG_MARGIN_S
        assert t_seen - t_stop <= watchdog_s + WATCHDOG_MARGIN_S + 0.02
        # The boot EMCY (NO_ERROR) primed the host's E2E stream, so this one is used.
        assert [e.error_code for e in host.emcys] == [ErrorCode.WATCHDOG]
        hb = host.wait_for(lambda f: isinstance(f, Heartbeat) and f.node_id == 1, 1.0)
        assert hb.state is FirmwareState.SAFE
        # ENABLE alone, however long, does not recover.
        state = _answer_for(host, 0.15, ValveMode.ENABLE, 0.01)
        assert state.watchdog_tripped and not state.enabled
        assert firmware.state is FirmwareState.SAFE
        # DISABLE (or RESET_FAULT) then ENABLE does.
        _answer_for(host, 0.03, rearm)
        assert firmware.state is FirmwareState.READY
        state = _answer_for(host, 0.03, ValveMode.ENABLE, 0.01)
        assert state.enabled and not state.watchdog_tripped
        assert firmware.watchdog_trips == 1
        assert [e.error_code for e in host.emcys] == [ErrorCode.WATCHDOG, ErrorCode.NO_ERROR]


def test_position_limit_fault_latches_until_reset_fault():
    # A closing safe current brings the poppet (no spring) back within the limit in FAULT.
    with rig(seed=3, position_max_m=2e-4, safe_current_a=-0.2) as (firmware, host):
        state = _answer_for(host, 0.3, ValveMode.ENABLE, 0.5)
        assert state.fault and not state.enabled
        assert [e.error_code for e in host.emcys] == [ErrorCode.POSITION_LIMIT]
        assert firmware.fault_code is ErrorCode.POSITION_LIMIT
        for mode in (ValveMode.ENABLE, ValveMode.DISABLE, ValveMode.ENABLE):
            assert _answer_for(host, 0.03, mode, 0.0).fault
        hb = host.wait_for(lambda f: isinstance(f, Heartbeat) and f.node_id == 1, 1.0)
        assert hb.state is FirmwareState.FAULT and hb.fault_code is ErrorCode.POSITION_LIMIT
        _answer_for(host, 0.03, ValveMode.RESET_FAULT)
        assert firmware.state is FirmwareState.READY
        assert host.emcys[-1].error_code is ErrorCode.NO_ERROR
        state = _answer_for(host, 0.03, ValveMode.ENABLE, -0.2)   # closing: within limits
        assert state.enabled and not state.fault


def _craft_command(protocol, counter, *, mode=1, tick=0, current_raw=0):
    """Encode a VALVE_COMMAND from raw signals with the right CRC (any mode value)."""
    message = protocol.database.get_message_by_name('VALVE_COMMAND')
    data = bytearray(message.encode({'e2e_crc': 0, 'e2e_counter': counter, 'mode': mode,
                                     'tick': tick, 'current_setpoint': current_raw},
                                    scaling=False, strict=False))
    data[0] = e2e_crc(protocol.data_id('VALVE_COMMAND'), data)
    return bytes(data)


def test_every_reject_counted_by_cause_and_reported_in_heartbeats():
    with rig(seed=4, idle_rate_hz=1000.0) as (firmware, host):
        peer = ValveProtocol(1)
        cmd_id = peer.arbitration_id('VALVE_COMMAND')
        bogus_tick = 40_000

        def send(arbitration_id, data, **kwargs):
            kwargs.setdefault('is_extended_id', False)
            host.bus.send(can.Message(arbitration_id=arbitration_id, data=data, **kwargs))

        def command(counter, **kwargs):
            return _craft_command(peer, counter, tick=bogus_tick, **kwargs)

        send(cmd_id, command(0))                       # INITIAL: rx_resync
        send(cmd_id, command(1))                       # valid E2E, tick not sent: rx_stale
        send(cmd_id, command(1))                       # rx_repeated
        send(cmd_id, command(7))                       # rx_wrong_sequence
        send(cmd_id, command(8, mode=3))               # rx_out_of_range (mode 3 not in VAL_)
        bad = bytearray(command(9))
        bad[0] ^= 0x01
        send(cmd_id, bytes(bad))                       # rx_bad_crc
        send(cmd_id, command(9)[:3])                   # rx_wrong_length
        send(cmd_id, b'', is_remote_frame=True, dlc=7)  # rx_decode_error
        send(0x101, bytes(8))                          # rx_unknown_id (node 1, no such base)
        send(0x401, bytes(2))                          # rx_unknown_id
        send(0x202, command(0))                        # node 2: ignored silently
        send(0x701, bytes(8))                          # an id node 1 sends: own echo, ignored
        send(0x201, bytes(7), is_extended_id=True)     # extended: ignored
        supply = ValveProtocol(1, supply_node_id=15)
        send(*supply.encode_supply_command(300_000.0))  # INITIAL at the regulator
        send(*supply.encode_supply_command(1_500_000.0))  # gauge > 1 MPa: rx_out_of_range
        expected = {'rx_unknown_id': 2, 'rx_wrong_length': 1, 'rx_bad_crc': 1,
                    'rx_repeated': 1, 'rx_wrong_sequence': 1, 'rx_out_of_range': 1,
                    'rx_decode_error': 1, 'rx_resync': 1, 'rx_stale': 1}
        deadline = time.monotonic() + 2.0
        while firmware.stats['rx_frames'] < 15 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert firmware.rejects(1) == expected
        assert firmware.rejects(15) == dict.fromkeys(expected, 0) | {
            'rx_resync': 1, 'rx_out_of_range': 1}
        assert firmware.stats['rx_ignored'] == 3
        print('\nrejects by cause, valve: %s; regulator: %s' % (
            firmware.rejects(1), {k: v for k, v in firmware.rejects(15).items() if v}))
        # The heartbeats carry every counter in turn (10 heartbeats, 1 s).
        end = time.monotonic() + 1.5
        while time.monotonic() < end and len([k for k in host.counters if k[0] == 1]) < 10:
            host.poll(0.05)
        reported = {name: value for (node, name), value in host.counters.items() if node == 1}
        assert reported == dict(expected, watchdog_trips=0)


def test_hostile_flood_keeps_emulator_up_and_ticking():
    rng = random.Random(12345)
    # A 2 s watchdog: the flood shares two cores with the host thread and may starve it for
    # longer than the default 0.2 s; this test is about rejects, the watchdog has its own.
    with rig(seed=5, watchdog_s=2.0) as (firmware, host):
        stop = threading.Event()
        sent = [0]
        attacker = can.Bus(interface='virtual', channel=host.bus.channel_id)

        def flood():
            ids = [0x201, 0x30F, 0x101, 0x181, 0x202, 0x000, 0x7FF, 0x701]
            while not stop.is_set() and sent[0] < 30_000:
                if rng.random() < 0.5:
                    arbitration_id = rng.choice(ids)
                else:
                    arbitration_id = rng.randrange(0x800)
                extended = rng.random() < 0.05
                if extended:
                    arbitration_id = rng.randrange(1 << 29)
                data = bytes(rng.randrange(256) for _ in range(rng.randrange(9)))
                attacker.send(can.Message(arbitration_id=arbitration_id, data=data,
                                          is_extended_id=extended))
                sent[0] += 1
                if sent[0] % 50 == 0:
                    time.sleep(0.0005)

        thread = threading.Thread(target=flood)
        thread.start()
        try:
            start = time.monotonic()
            trace = host.run_lockstep(1500, timeout=30.0)
            elapsed = time.monotonic() - start
        finally:
            stop.set()
            thread.join()
            attacker.shutdown()
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:   # let it drain the queue
            n = firmware.stats['rx_frames']
            time.sleep(0.1)
            if firmware.stats['rx_frames'] == n:
                break
        rejects = {k: v for k, v in firmware.rejects(1).items() if v}
        regulator = {k: v for k, v in firmware.rejects(15).items() if v}
        print('\nflood: %d hostile frames sent, %d frames received by the firmware, '
              '%d ignored (other nodes, own ids, extended); lockstep kept %d ticks in %.2f s; '
              'rejects valve %s, regulator %s; 0 crashes'
              % (sent[0], firmware.stats['rx_frames'], firmware.stats['rx_ignored'],
                 len(trace), elapsed, rejects, regulator))
        assert len(trace) == 1500
        assert trace[-1][0] - trace[0][0] == 1499
        assert firmware.state is FirmwareState.ACTIVE
        assert sum(rejects.values()) + sum(regulator.values()) > 1000
        assert rejects['rx_unknown_id'] > 0 and rejects['rx_wrong_length'] > 0
        assert rejects['rx_bad_crc'] > 0


def test_supply_command_moves_tank_pressure_and_supply_state_reports_it():
    with rig(seed=6, mode='realtime', rate_hz=1000.0) as (firmware, host):
        first = host.wait_for(lambda f: isinstance(f, SupplyState), 1.0)
        assert first is not None
        setpoint = firmware.ambient_pa + 200_000.0
        times = []
        end = time.monotonic() + 0.8
        while time.monotonic() < end:
            host.send_supply(setpoint)
            t0 = time.monotonic()
            while time.monotonic() - t0 < 0.05:
                frame = host.poll(0.01)
                if isinstance(frame, SupplyState):
                    times.append(time.monotonic())
        last = host.supply
        period = (times[-1] - times[0]) / (len(times) - 1)
        print('\nsupply: setpoint %.0f Pa abs, tank %.0f -> %.0f Pa in 0.8 s; '
              'SUPPLY_STATE period %.1f ms' % (setpoint, first.pressure_pa, last.pressure_pa,
                                               1e3 * period))
        assert last.setpoint_pa == pytest.approx(setpoint, abs=0.1)
        assert last.pressure_pa > first.pressure_pa + 5_000.0
        assert 0.007 < period < 0.02


def test_realtime_ticks_on_clock_newest_command_wins_stale_rejected():
    with rig(seed=7, mode='realtime', rate_hz=1000.0, watchdog_s=0.5,
             max_age_ticks=5) as (firmware, host):
        host.wait_for(_is_state, 1.0)
        tick0, t0 = firmware.tick, time.monotonic()
        answered = 0
        while time.monotonic() - t0 < 0.5:
            frame = host.poll(0.01)
            if _is_state(frame):
                host.send_command(frame.tick, 0.1)
                answered += 1
        ticks = firmware.tick - tick0
        elapsed = time.monotonic() - t0
        print('\nrealtime 1 kHz: %d ticks in %.3f s (%.0f Hz), %d answered, %d overruns'
              % (ticks, elapsed, ticks / elapsed, answered, firmware.stats['overruns']))
        assert 0.7 * elapsed * 1000 <= ticks <= 1.05 * elapsed * 1000 + 2
        assert firmware.state is FirmwareState.ACTIVE
        assert firmware.command_current_a == pytest.approx(0.1, abs=1e-6)
        # Newest wins: a later command for the newest tick replaces the held one.
        state = host.wait_for(_is_state, 0.1)
        host.send_command(state.tick, 0.2)
        host.send_command(state.tick, 0.3)
        time.sleep(0.01)
        assert firmware.command_current_a == pytest.approx(0.3, abs=1e-6)
        stale_before = firmware.rejects()['rx_stale']
        host.send_command((state.tick - 50) % 65536, 0.4)    # 50 ticks old > max age 5
        host.send_command((state.tick - 1) % 65536, 0.5)     # older than the held command
        time.sleep(0.01)
        assert firmware.rejects()['rx_stale'] == stale_before + 2
        assert firmware.command_current_a == pytest.approx(0.3, abs=1e-6)


def test_config_rejects_bad_values_with_reason():
    with pytest.raises(ValveConfigError, match='mode'):
        FirmwareConfig(mode='fast')
    with pytest.raises(ValveConfigError, match=r'rate_hz=-1'):
        FirmwareConfig(rate_hz=-1)
    with pytest.raises(ValveConfigError, match='watchdog_s'):
        FirmwareConfig(watchdog_s=float('nan'))
    with pytest.raises(ValveConfigError, match='node_id'):
        ValveFirmware(None, FirmwareConfig(node_id=16))


def test_cli_help_and_bad_arguments(capsys):
    with pytest.raises(SystemExit) as exit_info:
        valve_sim.main(['--help'])
    assert exit_info.value.code == 0
    assert 'usage: valve_sim' in capsys.readouterr().out
    assert valve_sim.main(['--interface', 'virtual', '--channel', 'x', '--rate', '0']) == 2
    assert 'rate_hz' in capsys.readouterr().err
