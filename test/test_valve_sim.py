"""
Tests of the firmware emulator ``valve_sim`` over python-can's ``virtual`` bus, in process.

The emulator runs in a thread on one virtual bus; a small host built on the codec
(:class:`~poppet_valve_ros.testing.echo_host.EchoHost`) talks to it on another bus of the
same channel. Figures (times, counts) are printed; run with ``-s`` to see them.
"""

import contextlib
import itertools
import math
import os
import random
import subprocess
import sys
import threading
import time

import can
import numpy as np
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
from poppet_valve_ros.firmware import emulator
from poppet_valve_ros.firmware import valve_sim
from poppet_valve_ros.firmware.emulator import FirmwareConfig
from poppet_valve_ros.firmware.emulator import ValveFirmware
from poppet_valve_ros.testing.echo_host import EchoHost
from poppet_valve_ros.testing.echo_host import sine_policy
import pytest

import hostile_frames  # noqa: I100 (test helper)

_channels = itertools.count()
#: Margin allowed beyond the watchdog timeout on this shared 2-core machine [s].
WATCHDOG_MARGIN_S = 0.05


def _idle_firmware(**config):
    """Return a firmware on a fresh virtual channel, its loop not running, and a host bus."""
    channel = 'valve_sim_test_%d' % next(_channels)
    fw_bus = can.Bus(interface='virtual', channel=channel)
    host_bus = can.Bus(interface='virtual', channel=channel)
    try:
        return ValveFirmware(fw_bus, FirmwareConfig(**config)), fw_bus, host_bus
    except BaseException:
        fw_bus.shutdown()
        host_bus.shutdown()
        raise


@contextlib.contextmanager
def rig(**config):
    """Yield (firmware, host) on a fresh virtual channel; stop and shut down afterwards."""
    firmware, fw_bus, host_bus = _idle_firmware(**config)
    try:
        thread = threading.Thread(target=firmware.run, daemon=True,
                                  name='valve_sim_rig_%d' % id(firmware))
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
    # Idle 2 Hz and a 10 s watchdog: the wall clock never decides a tick's command (at 20 Hz
    # and the default 0.2 s watchdog a host stalled by a loaded machine got 554 of 1200).
    with rig(seed=seed, idle_rate_hz=2.0, watchdog_s=10.0) as (firmware, host):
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
        assert resends >= 3             # after 5, 15, 35, 75 ms (backing off)
        assert firmware.state is FirmwareState.ACTIVE
        # Answering again resumes from that very tick.
        more = host.run_lockstep(50)
        assert more[0][0] == last + 1 and more[-1][0] == last + 50


def test_lockstep_resends_of_one_sample_back_off():
    """The waits between resends of one sample double up to RETRY_MAX_S; a new tick resets."""
    firmware, fw_bus, host_bus = _idle_firmware(seed=1, retry_s=0.005, idle_rate_hz=0.0)
    try:
        firmware._advance(0.0, 0.0)                 # tick 1 sent at t = 0
        times = []
        for k in range(1, 401):                     # 0.4 s in steps of 1 ms
            t = k * 1e-3
            before = firmware.stats['resends']
            firmware._lockstep_service(t)
            if firmware.stats['resends'] > before:
                times.append(round(t, 3))
        print('\nresends of one unanswered sample at %s s' % times)
        assert np.allclose(times[:5], [0.005, 0.015, 0.035, 0.075, 0.115], atol=1.01e-3)
        gaps = np.diff(times)
        assert np.all(gaps <= emulator.RETRY_MAX_S + 1.01e-3) and gaps[-1] == pytest.approx(
            emulator.RETRY_MAX_S, abs=1.01e-3)
        firmware._advance(0.0, 0.5)                 # the next tick: the first wait again
        firmware._lockstep_service(0.5045)
        assert firmware.stats['resends'] == len(times)
        firmware._lockstep_service(0.505)
        assert firmware.stats['resends'] == len(times) + 1
    finally:
        fw_bus.shutdown()
        host_bus.shutdown()


def test_a_command_queued_while_the_firmware_loop_stalled_is_no_silence():
    """The watchdog judges the frames queued during a stall of its own loop first."""
    firmware, fw_bus, host_bus = _idle_firmware(seed=1, watchdog_s=0.2, idle_rate_hz=0.0)
    host = EchoHost(host_bus)
    try:
        firmware._advance(0.0, time.monotonic())
        firmware._t_heartbeat = firmware._t_supply = math.inf   # the watchdog alone
        firmware.state = FirmwareState.ACTIVE       # as after an ENABLE it took
        firmware._t_last_valid = time.monotonic()
        tick = firmware.tick
        # The host answers at once (its first frame primes the E2E stream, the second is
        # used); the firmware's loop then does not run for 0.3 s.
        host.send_command(tick, 0.1)
        host.send_command(tick, 0.1)
        time.sleep(0.3)
        firmware._housekeeping(time.monotonic())
        assert firmware.state is FirmwareState.ACTIVE and firmware.watchdog_trips == 0
        assert firmware.stats['drained_late'] == 2 and firmware.stats['rx_valid'] == 1
        # Silence of the host: nothing queued, the watchdog trips.
        firmware._housekeeping(time.monotonic() + 0.3)
        assert firmware.state is FirmwareState.SAFE and firmware.watchdog_trips == 1
        assert ' last_trip tick %d silent_ms ' % firmware.tick in firmware.status_line()
    finally:
        fw_bus.shutdown()
        host_bus.shutdown()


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


def test_lockstep_a_second_answer_to_a_tick_advances_nothing():
    # Not ACTIVE, no idle pace: a host that also answers a resend of a tick sends the same
    # answer twice; the second must not stand in for the next tick's answer, or the firmware
    # runs ahead of the host and an ENABLE meets another tick than the one it names.
    with rig(seed=1, retry_s=0.005, idle_rate_hz=0.0) as (firmware, host):
        host.run_lockstep(3, lambda state: (ValveMode.DISABLE, 0.0))   # E2E streams in step
        state = _wait_state(host, lambda f: f.tick == firmware.tick, 2.0)   # unanswered
        stale_before = firmware.rejects()['rx_stale']
        host.send_command(state.tick, 0.0, ValveMode.DISABLE)
        assert _wait_state(host, lambda f: f.tick == state.tick + 1, 2.0) is not None
        host.send_command(state.tick, 0.0, ValveMode.DISABLE)          # the repeat
        time.sleep(0.1)                                                # 20 resend periods
        assert firmware.tick == state.tick + 1
        assert firmware.rejects()['rx_stale'] == stale_before + 1


def _wait_state(host, predicate, timeout):
    return host.wait_for(lambda f: _is_state(f) and predicate(f), timeout)


def _answer_until(host, mode, done, current=0.0, timeout=5.0):
    """
    Answer every state with ``mode`` until ``done(state)`` of a state seen; return it.

    For a change of mode the test waits for, not a time it must take: a host that
    stalled answers the states queued meanwhile first, and those are stale. None when
    ``timeout`` [s] passed first.
    """
    seen = []
    host.run_lockstep(10 ** 9, _keeping(seen, mode, current), timeout=timeout,
                      until=lambda: bool(seen) and done(seen[-1]))
    return seen[-1] if seen and done(seen[-1]) else None


def _answer_for(host, seconds, mode, current=0.0):
    """Answer every state for some time, and one at least (within 5 s); return the last."""
    seen = []
    end = time.monotonic() + seconds
    host.run_lockstep(10 ** 9, _keeping(seen, mode, current), timeout=seconds + 5.0,
                      until=lambda: bool(seen) and time.monotonic() >= end)
    return seen[-1] if seen else None


def _keeping(seen, mode, current):
    """Return a lockstep policy answering ``mode``, ``current`` [A], keeping each state."""
    def policy(state):
        seen.append(state)
        return mode, current
    return policy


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
        # Until the valve's EMCY NO_ERROR (it sends it as it leaves SAFE) reached the host.
        _answer_until(host, rearm, lambda f: host.emcys[-1].error_code is ErrorCode.NO_ERROR)
        assert firmware.state is FirmwareState.READY
        state = _answer_until(host, ValveMode.ENABLE, lambda f: f.enabled, 0.01)
        assert state is not None and state.enabled and not state.watchdog_tripped
        assert firmware.watchdog_trips == 1
        assert [e.error_code for e in host.emcys] == [ErrorCode.WATCHDOG, ErrorCode.NO_ERROR]


def test_position_limit_fault_latches_until_reset_fault():
    # A closing safe current brings the poppet (no spring) back within the limit in FAULT.
    with rig(seed=3, position_max_m=2e-4, safe_current_a=-0.2) as (firmware, host):
        state = _answer_until(host, ValveMode.ENABLE, lambda f: f.fault, 0.5)
        assert state is not None and state.fault and not state.enabled
        assert [e.error_code for e in host.emcys] == [ErrorCode.POSITION_LIMIT]
        assert firmware.fault_code is ErrorCode.POSITION_LIMIT
        for mode in (ValveMode.ENABLE, ValveMode.DISABLE, ValveMode.ENABLE):
            assert _answer_for(host, 0.03, mode, 0.0).fault
        hb = host.wait_for(lambda f: isinstance(f, Heartbeat) and f.node_id == 1, 1.0)
        assert hb.state is FirmwareState.FAULT and hb.fault_code is ErrorCode.POSITION_LIMIT
        _answer_until(host, ValveMode.RESET_FAULT,      # until its EMCY NO_ERROR came
                      lambda f: host.emcys[-1].error_code is ErrorCode.NO_ERROR)
        assert firmware.state is FirmwareState.READY
        assert host.emcys[-1].error_code is ErrorCode.NO_ERROR
        state = _answer_until(host, ValveMode.ENABLE, lambda f: f.enabled, -0.2)  # closing
        assert state is not None and state.enabled and not state.fault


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
        send(cmd_id, command(8, mode=4))               # rx_out_of_range (mode 4 not in VAL_)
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


def _firmware_thread(firmware):
    return next(t for t in threading.enumerate() if t.name == 'valve_sim_rig_%d'
                % id(firmware))


def _settle(firmware, expected, timeout=20.0):
    """Wait until the firmware has received ``expected`` frames and no more arrive."""
    deadline = time.monotonic() + timeout
    while firmware.stats['rx_frames'] < expected and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(0.1)
    return firmware.stats['rx_frames']


def _buckets(firmware):
    """Every frame received, by the counter it went to (both nodes summed)."""
    counts = {'error_frame': firmware.stats['rx_error_frames'],
              'ignored': firmware.stats['rx_ignored'], 'valid': firmware.stats['rx_valid'],
              'transfer': firmware.stats['transfer_frames']}
    for node in (1, 15):
        for name, count in firmware.rejects(node).items():
            counts[name] = counts.get(name, 0) + count
    return counts


#: Where a frame whose E2E CRC is right can end at the emulator.
_CRC_OK_BUCKETS = ('rx_resync', 'rx_repeated', 'rx_wrong_sequence', 'rx_out_of_range',
                   'rx_stale', 'valid')


@pytest.mark.reliability
def test_hostile_frames_and_wire_rate_flood_counted_by_cause(reliability_figure):
    """
    Reliability test 1 at the emulator: hostile frames at the bus's rate, each counted.

    Phase 1: 20,000 hostile frames (test/hostile_frames.py; the aimed kinds hit the two
    identifiers the firmware receives and three it sends) paced to a 1 Mbit/s classic bus
    while the firmware idles in READY: every frame lands in the counter that an independent
    oracle of the documented receive rules names (hostile_frames.emulator_bucket). Phase 2:
    20,000 more while a host runs the lockstep loop (2 s watchdog: the flood shares two
    cores with the host thread): the frames received are exactly the hostile ones plus the
    host's commands, each counted once, the stateless causes still match the oracle and the
    loop keeps every tick, ACTIVE. Afterwards the firmware thread is alive and serves 200
    more ticks.

    The valve is ACTIVE in lockstep before the flood starts, and the host answers until the
    firmware has taken every hostile frame: a lockstep valve waits for each answer then,
    however far behind the flood leaves it. (A flood that began while it idled in READY
    could hold back every ENABLE beyond the idle pace's 0.1 s: the valve then stayed READY,
    ticking at its idle pace, and the host answered stale states.)
    """
    rng = random.Random(12345)
    count = 20_000
    protocol = ValveProtocol(1, supply_node_id=15)
    # Not VALVE_STATE: the test's host trusts E2E too, and a forged state that passes its
    # CRC by chance (1/256) would enter the lockstep trace with a random tick.
    targets = [protocol.arbitration_id(name, node) for name, node in protocol.streams
               if name in ('VALVE_COMMAND', 'SUPPLY_COMMAND', 'VALVE_PRESSURE',
                           'NODE_HEARTBEAT')]
    targets += [protocol.arbitration_id('VALVE_COMMAND')] * 4 \
        + [protocol.arbitration_id('SUPPLY_COMMAND', 15)] * 2
    floods = [hostile_frames.hostile_messages(rng, count, targets) for _ in range(2)]
    oracle = [hostile_frames.tally(hostile_frames.emulator_bucket(m, protocol)
                                   for m in flood) for flood in floods]
    with rig(seed=5, watchdog_s=2.0) as (firmware, host):
        attacker = can.Bus(interface='virtual', channel=host.bus.channel_id)
        try:
            # Phase 1: the firmware idles (READY), only the attacker talks.
            assert host.wait_for(_is_state, 2.0) is not None
            wire_1, elapsed_1 = hostile_frames.send_paced(attacker, floods[0])
            received = _settle(firmware, count)
            phase_1 = _buckets(firmware)
            # Phase 2: the same while the host runs the lockstep loop, the valve ACTIVE.
            while host.bus.recv(0) is not None:
                pass
            host_sent = [0]
            host_send = host.bus.send

            def counting_send(message, timeout=None):
                host_sent[0] += 1
                host_send(message, timeout)

            host.bus.send = counting_send
            # Answered until 20 states of an ACTIVE valve were: a host that stalled answers
            # the idle pace's older states first (stale), and none of them is left queued.
            enable, active = sine_policy(), []

            def warming(state):
                if state.enabled:
                    active.append(state.tick)
                return enable(state)

            host.run_lockstep(10 ** 6, warming, timeout=30.0, until=lambda: len(active) >= 20)
            assert len(active) >= 20 and firmware.state is FirmwareState.ACTIVE, active
            before_2 = firmware.stats['rx_frames'] - host_sent[0]   # all but the flood's
            result, flooded, answered = {}, threading.Event(), []

            def paced(state):       # a host loop of about 1 kHz, not one spinning flat out
                answered.append(time.monotonic())
                time.sleep(1e-3)
                return enable(state)

            loop = threading.Thread(target=lambda: result.update(trace=host.run_lockstep(
                10 ** 9, paced, timeout=120.0, until=flooded.is_set)))
            loop.start()
            try:
                wire_2, elapsed_2 = hostile_frames.send_paced(attacker, floods[1])
                # Answer until every hostile frame was taken (with each command sent so far).
                deadline = time.monotonic() + 60.0
                while (firmware.stats['rx_frames'] - before_2 - host_sent[0] < count
                       and time.monotonic() < deadline):
                    time.sleep(0.01)
            finally:
                flooded.set()
                loop.join()
        finally:
            attacker.shutdown()
        trace = result['trace']
        longest_wait = float(np.max(np.diff(answered))) if len(answered) > 1 else math.nan
        received_2 = _settle(firmware, received + count + host_sent[0]) - received
        host_commands = host_sent[0]
        phase_2 = {k: v - phase_1.get(k, 0) for k, v in _buckets(firmware).items()}
        alive = _firmware_thread(firmware).is_alive()
        after = host.run_lockstep(200, timeout=10.0)
        state_after = firmware.state
    sent = 2 * count
    wire_s = wire_1 + wire_2
    rate = sent / wire_s
    rejects_1 = {k: v for k, v in phase_1.items()
                 if v and k not in ('ignored', 'error_frame', 'valid', 'transfer')}
    print('\nflood at the emulator: %d hostile frames, wire time %.2f s at 1 Mbit/s (%.0f '
          'frames/s, the most the bus carries for these frames), sent in %.2f s; phase 1 '
          'received %d, by cause %s (oracle %s); phase 2 received %d (the host sent %d '
          'commands), by cause %s (oracle of the hostile ones %s); lockstep kept %d ticks '
          'during the flood (the longest wait for the next tick %.3f s: the flood ahead of '
          'the command in the valve\'s queue; watchdog 2 s) and %d after'
          % (sent, wire_s, rate, elapsed_1 + elapsed_2, received,
             {k: v for k, v in phase_1.items() if v}, oracle[0], received_2, host_commands,
             {k: v for k, v in phase_2.items() if v}, oracle[1], len(trace), longest_wait,
             len(after)))
    reliability_figure(
        1, 'hostile frames at the emulator (ValveFirmware.run thread, virtual bus)',
        '%d frames paced to 1 Mbit/s classic CAN (%.0f frames/s, wire %.2f s); 0 crashes '
        '(thread alive, lockstep %d ticks during the flood, each ACTIVE, %d/200 after); idle '
        'flood of %d: %d rejected by cause %s + %d ignored by design (extended, other '
        'nodes, own ids) + %d error frames + %d to the valve-loop ISO-TP link + %d accepted '
        '= %d; flood during lockstep: %d hostile + %d host commands = %d counted; '
        'stateless causes = oracle'
        % (sent, rate, wire_s, len(trace), len(after), count, sum(rejects_1.values()),
           rejects_1, phase_1['ignored'], phase_1['error_frame'], phase_1['transfer'],
           phase_1['valid'], sum(phase_1.values()), count, host_commands,
           sum(phase_2.values())),
        '0 crashes; every frame counted once, by cause')
    assert alive and len(after) == 200 and state_after is FirmwareState.ACTIVE
    assert received == count and received_2 == count + host_commands
    assert sum(phase_1.values()) == received and sum(phase_2.values()) == received_2
    stateless = [{k: v for k, v in counts.items() if k != 'crc_ok'} for counts in oracle]
    crc_ok = [counts.get('crc_ok', 0) for counts in oracle]
    for phase, expected, ok, extra in ((phase_1, stateless[0], crc_ok[0], 0),
                                       (phase_2, stateless[1], crc_ok[1], host_commands)):
        assert {k: phase.get(k, 0) for k in expected} == expected
        assert sum(phase.get(k, 0) for k in _CRC_OK_BUCKETS) == ok + extra
    # Every tick of the flood answered, in order, the valve ACTIVE (enabled) throughout.
    assert len(trace) >= 2 and all(row[3] for row in trace)
    assert (trace[-1][0] - trace[0][0]) % 65536 == len(trace) - 1
    assert (after[-1][0] - after[0][0]) % 65536 == 199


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


def test_the_flow_sensor_goes_out_every_10_ms_of_ticks():
    with rig(seed=6, idle_rate_hz=20.0) as (firmware, host):
        assert firmware.flow_ticks == 160          # 10 ms at 16 kHz (DBC cycle time)
        host.run_lockstep(3220, sine_policy(20), stop_tick=3219)
        flows = dict(host.flows)
    ticks = sorted(t for t in flows if 20 <= t < 3220)
    # Every 160th tick, the first of the stream (E2E INITIAL) not used.
    assert ticks in (list(range(160, 3220, 160)), list(range(320, 3220, 160)))
    values = np.array([flows[t] for t in ticks])
    print('\nVALVE_FLOW: %d frames, %.3f..%.3f g/s' % (len(values), 1e3 * values.min(),
                                                       1e3 * values.max()))
    assert np.all(values >= 0.0) and values.max() > 2 * values.min() + 1e-5


def test_realtime_ticks_on_clock_newest_command_wins_stale_rejected():
    with rig(seed=7, mode='realtime', rate_hz=1000.0, watchdog_s=0.5,
             max_age_ticks=5) as (firmware, host):
        host.wait_for(_is_state, 1.0)
        tick0, t0 = firmware.tick, time.monotonic()
        missed0, overruns0 = firmware.stats['missed_ticks'], firmware.stats['overruns']
        answered = 0
        while time.monotonic() - t0 < 0.5:
            frame = host.poll(0.01)
            if _is_state(frame):
                host.send_command(frame.tick, 0.1)
                answered += 1
        ticks, missed = firmware.tick - tick0, firmware.stats['missed_ticks'] - missed0
        overruns = firmware.stats['overruns'] - overruns0
        elapsed = time.monotonic() - t0
        print('\nrealtime 1 kHz: %d ticks in %.3f s (%.0f Hz), %d answered, %d overruns '
              '(%d ticks missed)' % (ticks, elapsed, ticks / elapsed, answered, overruns,
                                     missed))
        # On the clock: never more ticks than periods (no burst to catch up), and every
        # period either ticked or counted missed (each overrun moves the phase by < 1
        # period); a loaded machine misses ticks, it does not hide them.
        assert 0 < ticks <= elapsed * 1000 + 2
        assert abs(ticks + missed - elapsed * 1000) <= overruns + 3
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


def test_nice_option_changes_the_priority():
    code = ('import os, sys; from poppet_valve_ros.firmware import valve_sim; '
            'before = os.nice(0); valve_sim._renice(int(sys.argv[1])); '
            'print(os.nice(0) - before)')
    done = subprocess.run([sys.executable, '-c', code, '3'], capture_output=True, text=True,
                          timeout=60, check=True)
    assert done.stdout.strip() == '3' and 'nice value now' in done.stderr
    assert valve_sim.build_parser().parse_args(
        ['--interface', 'virtual', '--channel', 'x', '--nice', '-10']).nice == -10


def test_nice_refused_is_said_and_not_fatal(monkeypatch, capsys):
    def refuse(increment):
        raise PermissionError(1, 'Operation not permitted')

    monkeypatch.setattr(os, 'nice', refuse)
    valve_sim._renice(-5)
    assert 'nice -5 refused' in capsys.readouterr().err
