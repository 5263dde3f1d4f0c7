"""
Valve-loop mode on a python-can virtual bus: emulated firmware thread and the host.

A trial in the valve is the offline trial (the same tick sequence); the block transfers
survive a lost, corrupted or reordered frame in either direction (repeated, counted),
refuse what does not fit with its cause (nothing is applied), and a reboot of the valve in
the middle of a download leaves it with no program at all.
"""

import dataclasses
import threading
import time
import uuid

import can
import numpy as np
from poppet_valve_ros.can_codec import FirmwareState
from poppet_valve_ros.can_codec import valve_loop_layout
from poppet_valve_ros.can_codec import ValveMode
from poppet_valve_ros.controllers.control_loop import ControlLoop
from poppet_valve_ros.controllers.control_loop import Phase
from poppet_valve_ros.controllers.pid import PidGains
from poppet_valve_ros.errors import ValveTimeoutError
from poppet_valve_ros.experiment.offline import ExperimentConfig
from poppet_valve_ros.experiment.offline import learn_table
from poppet_valve_ros.experiment.offline import OfflineBench
from poppet_valve_ros.firmware.emulator import FirmwareConfig
from poppet_valve_ros.firmware.emulator import ValveFirmware
from poppet_valve_ros.firmware.valve_loop import FirmwareLoop
from poppet_valve_ros.references import paper_reference
from poppet_valve_ros.valve_loop import blocks
from poppet_valve_ros.valve_loop.bench import ValveLoopBench
from poppet_valve_ros.valve_loop.blocks import TransferCause
from poppet_valve_ros.valve_loop.host import TransferRefused
from poppet_valve_ros.valve_loop.host import ValveLoopHost
from poppet_valve_ros.valve_loop.host import ValveRebooted
from poppet_valve_ros.valve_loop.records import beyond_limit
from poppet_valve_ros.valve_loop.records import program_for
from poppet_valve_ros.valve_model.params import ValveParams
from poppet_valve_ros.valve_model.params import VariationParams
from poppet_valve_ros.valve_model.valve import SimulatedValve
import pytest

RATE = 16_000.0
REFERENCE = paper_reference(RATE)
DOWN, UP = blocks.transfer_ids(1)


class Tamper:
    """Between the host and its bus: drop, flip a bit in, or swap chosen transfer frames."""

    def __init__(self, bus):
        self.bus = bus
        self.plans = {DOWN: {}, UP: {}}
        self.counts = {DOWN: 0, UP: 0}
        self.done = []
        self._held = {DOWN: None, UP: None}
        #: ``drop_if(message)``: True drops a transfer frame whatever the plans say.
        self.drop_if = None

    def _pass(self, message):
        """Return the frames to let through in place of ``message``."""
        key = message.arbitration_id
        if key not in self.plans:
            return [message]
        if self.drop_if is not None and self.drop_if(message):
            self.done.append((hex(key), None, 'drop_if'))
            return []
        if self._held[key] is not None:        # the second of a swapped pair
            held, self._held[key] = self._held[key], None
            return [message, held]
        self.counts[key] += 1
        action = self.plans[key].pop(self.counts[key], None)
        if action is None:
            return [message]
        self.done.append((hex(key), self.counts[key], action))
        if action == 'drop':
            return []
        if action == 'flip':
            data = bytearray(message.data)
            data[3] ^= 0x04
            return [can.Message(arbitration_id=key, data=bytes(data), is_extended_id=False)]
        if action == 'swap':
            self._held[key] = message
            return []
        action()                               # a callable: an event at that frame
        return [message]

    def send(self, message):
        for out in self._pass(message):
            self.bus.send(out)

    def recv(self, timeout):
        queued = getattr(self, '_queued', [])
        if queued:
            return queued.pop(0)
        message = self.bus.recv(timeout)
        if message is None:
            return None
        passed = self._pass(message)
        if not passed:
            return None
        self._queued = passed[1:]
        return passed[0]


class Rig:
    """A firmware thread and a host behind a Tamper, one virtual channel."""

    def __init__(self, retries=3, timeout_s=3.0):
        self.channel = 'vl_%s' % uuid.uuid4().hex[:8]
        self.fw_bus = can.Bus(interface='virtual', channel=self.channel,
                              receive_own_messages=False)
        self.host_bus = can.Bus(interface='virtual', channel=self.channel,
                                receive_own_messages=False)
        self.firmware = self._boot(boot_id=11)
        self.tamper = Tamper(self.host_bus)
        self.host = ValveLoopHost(self.tamper.recv, self.tamper.send, timeout_s=timeout_s,
                                  retries=retries)
        self.host.wait_boot()
        self.gains = PidGains()
        self._id = 0

    def _boot(self, boot_id):
        firmware = ValveFirmware(self.fw_bus, FirmwareConfig(
            seed=3, watchdog_s=1.0, boot_id=boot_id, initial_position_m=REFERENCE.start))
        self.thread = threading.Thread(target=firmware.run, daemon=True)
        self.thread.start()
        return firmware

    def reboot(self):
        """Stop the firmware and boot a new one (new boot id, empty memory)."""
        self.firmware.stop()
        self.thread.join(5.0)
        self.firmware = self._boot(boot_id=12)

    def program(self, feedforward=None, **changes):
        self._id += 1
        ff = np.zeros(len(REFERENCE)) if feedforward is None else feedforward
        program = program_for(self._id, self.host.boot_id, REFERENCE, ff, 0.0, self.gains,
                              2.0)
        return blocks.TrialProgram(**dict(program.__dict__, **changes))

    def trial(self, feedforward=None):
        program = self.program(feedforward)
        self.host.download(program)
        self.host.start(program.program_id)
        return program, self.host.wait_log(program.program_id)

    def close(self):
        self.firmware.stop()
        self.thread.join(5.0)
        self.fw_bus.shutdown()
        self.host_bus.shutdown()


@pytest.fixture
def rig():
    made = []

    def make(**kwargs):
        made.append(Rig(**kwargs))
        return made[-1]
    yield make
    for r in made:
        r.close()


def test_learning_in_the_valve_follows_the_offline_run():
    config = ExperimentConfig(table_pressures_mpa=(0.0,), iterations=2, seed=1)
    _, offline, _ = learn_table(OfflineBench(config), config)
    with ValveLoopBench(config) as bench:
        _, in_valve, _ = learn_table(bench, config)
        stats = bench.firmware.stats
    print(f'\nRMSE per trial, offline {offline["0.000"]} mm, in the valve {in_valve["0.000"]}'
          f' mm; firmware {stats["programs_accepted"]} programs, {stats["logs_sent"]} logs, '
          f'{stats["transfer_errors"]} transfer errors')
    assert stats['transfer_errors'] == 0 and stats['logs_sent'] == 3
    for a, b in zip(offline['0.000'], in_valve['0.000']):
        assert b == pytest.approx(a, rel=0.05)
    assert in_valve['0.000'][-1] < 0.3 * in_valve['0.000'][0]


def test_the_trial_runs_the_downloaded_feedforward(rig):
    r = rig()
    r.host.download(r.program())
    r.host.engage()
    feedforward = 0.05 * np.sin(np.arange(len(REFERENCE)) / 50.0)
    program, log = r.trial(feedforward)
    assert log.program_id == program.program_id and log.boot_id == 11
    assert log.faults == blocks.LogFault.NONE
    step = np.max(np.abs(feedforward)) / blocks.RAW_MAX
    assert np.max(np.abs(log.feedforward - feedforward)) <= 1.5 * step
    # Quantised twice (down, up): within one int16 step of the reference's peak.
    ref_step = np.max(np.abs(REFERENCE.positions)) / blocks.RAW_MAX
    assert np.max(np.abs(log.reference - REFERENCE.positions)) <= 1.01 * ref_step


@pytest.mark.parametrize('direction, action', [
    (DOWN, 'drop'), (DOWN, 'flip'), (DOWN, 'swap'), (UP, 'drop'), (UP, 'flip'),
    (UP, 'swap')])
def test_a_damaged_block_frame_is_sent_again_and_never_used(rig, direction, action):
    r = rig()
    r.host.download(r.program())
    r.host.engage()
    program = r.program(np.full(len(REFERENCE), 0.02))
    # Frame 40 of the next block in that direction: a consecutive frame mid-program or
    # mid-log (the valve's flow-control frames of a download share its identifier).
    if direction == DOWN:
        r.tamper.plans[DOWN] = {r.tamper.counts[DOWN] + 40: action}
    r.host.download(program)
    r.host.start(program.program_id)
    if direction == UP:
        r.tamper.plans[UP] = {r.tamper.counts[UP] + 40: action}
    log = r.host.wait_log(program.program_id)
    stats, host = r.firmware.stats, r.host.stats
    print(f'\n{hex(direction)} {action}: tampered {r.tamper.done}; firmware programs '
          f'accepted {stats["programs_accepted"]} refused {stats["programs_refused"]} '
          f'transfer errors {stats["transfer_errors"]} logs {stats["logs_sent"]}; host '
          f'{dict(host)}')
    assert r.tamper.done, 'the planned frame was never seen'
    assert log.program_id == program.program_id
    assert np.allclose(log.feedforward, 0.02, atol=1e-6)
    assert stats['trials_run'] == 1
    if direction == DOWN:
        # One segment of the program lost or corrupted: that one sent again.
        assert host['download_retries'] == 1 and host['segments_resent'] == 1
        assert stats['programs_refused'] == 0 and stats['programs_accepted'] == 2
        if action == 'flip':
            assert stats['segments_refused'] == 1         # its CRC-32: never used
        else:
            assert stats['transfer_errors'] >= 1          # ISO-TP sequence number
    else:
        # One segment of the log lost or corrupted: that one asked for again, not the log.
        assert stats['logs_sent'] == 1 and stats['uploads'] == 1
        assert host['upload_requests'] == 1 and host['upload_rounds'] == 1
        assert stats['segments_sent'] == 32 + 1
        if action == 'flip':
            assert host['bad_segment_bad_crc'] == 1
        else:
            assert host['transfer_error_sequence'] >= 1


def test_a_lost_download_without_retries_leaves_the_old_program(rig):
    r = rig(retries=0, timeout_s=1.5)
    first = r.program()
    r.host.download(first)
    r.host.engage()
    # Every frame to the valve from the 40th of the download on lost: no segment taken.
    r.tamper.plans[DOWN] = {r.tamper.counts[DOWN] + n: 'drop' for n in range(40, 4000)}
    second = r.program(np.full(len(REFERENCE), 0.3))
    with pytest.raises(ValveTimeoutError):
        r.host.download(second)
    r.tamper.plans[DOWN].clear()
    with pytest.raises(TransferRefused) as info:
        r.host.start(second.program_id)
    assert info.value.cause is TransferCause.WRONG_PROGRAM
    assert r.firmware.valve_loop.program.program_id == first.program_id
    assert r.firmware.stats['trials_run'] == 0


def test_refusals_name_their_cause_and_change_nothing(rig):
    r = rig()
    loaded = r.program()
    r.host.download(loaded)
    cases = [
        (r.program(sample_rate_hz=8_000.0), TransferCause.OUT_OF_RANGE),
        (r.program(reference=np.full(len(REFERENCE), 0.02)), TransferCause.OUT_OF_RANGE),
        (r.program(boot_id=99), TransferCause.WRONG_BOOT),
    ]
    for program, cause in cases:
        with pytest.raises(TransferRefused) as info:
            r.host.download(program)
        assert info.value.cause is cause, info.value
    assert r.firmware.valve_loop.program is loaded or \
        r.firmware.valve_loop.program.program_id == loaded.program_id
    with pytest.raises(TransferRefused) as info:
        r.host.start(loaded.program_id)             # not engaged yet
    assert info.value.cause is TransferCause.NOT_ACTIVE
    r.host.engage()
    with pytest.raises(TransferRefused) as info:
        r.host.start(loaded.program_id + 100)
    assert info.value.cause is TransferCause.WRONG_PROGRAM
    r.host.start(loaded.program_id)
    r.host.wait_log(loaded.program_id)
    r.host.start(loaded.program_id)     # a program runs once: a repeat is answered only
    assert r.firmware.stats['start_repeated'] == 1
    assert r.firmware.stats['trials_run'] == 1
    with pytest.raises(TransferRefused) as info:    # nothing loaded for another
        r.host.start(loaded.program_id + 1)
    assert info.value.cause is TransferCause.NO_PROGRAM


def test_reboot_in_the_middle_of_a_download_applies_nothing(rig):
    r = rig(retries=1, timeout_s=2.0)
    r.host.download(r.program())
    r.host.engage()
    r.tamper.plans[DOWN] = {r.tamper.counts[DOWN] + 600: r.reboot}
    program = r.program(np.full(len(REFERENCE), 0.1))
    with pytest.raises((ValveRebooted, TransferRefused)) as info:
        r.host.download(program)
    print(f'\nreboot mid-download: {type(info.value).__name__}: {info.value}; new firmware '
          f'stats {r.firmware.stats}')
    r.host.wait_boot()
    assert r.host.boot_id == 12
    assert r.firmware.valve_loop.program is None
    assert r.firmware.stats['programs_accepted'] == 0
    with pytest.raises(TransferRefused):
        r.host.start(program.program_id)
    assert r.firmware.stats['trials_run'] == 0


def test_disable_after_start_drops_the_armed_trial(rig):
    r = rig()
    r.host.download(r.program())
    r.host.engage()
    program = r.program()
    r.host.download(program)
    # START and DISABLE back to back (start() would wait for the answer first): the valve
    # takes both before its hold of 1,600 ticks can end, however loaded the machine (a host
    # starved between the answer and the DISABLE let a trial begin: an interrupted log).
    r.host._order(blocks.Kind.START, program.program_id)
    r.host.send_mode(ValveMode.DISABLE)
    with pytest.raises(TransferRefused) as info:
        r.host.wait_log(program.program_id)
    assert info.value.cause is TransferCause.NOT_ACTIVE
    assert r.firmware.stats['trials_run'] == 0


def test_silent_host_trips_the_watchdog_in_valve_loop_mode(rig):
    r = rig()
    r.host.download(r.program())
    r.host.engage()
    r.host.engaged = False                  # keep-alives stop
    r.host._wait(lambda: r.host.state is FirmwareState.SAFE, 'SAFE heartbeat', 5.0)
    assert r.firmware.watchdog_trips == 1 and not r.firmware.valve_loop_engaged


def test_leaving_valve_loop_mid_trial_gives_an_interrupted_log():
    loop = FirmwareLoop(RATE, 5, 101_325.0, (-2e-4, 5e-3))
    program = program_for(1, 5, REFERENCE, np.zeros(len(REFERENCE)), 0.0, PidGains(), 2.0)
    assert loop.load(program, engaged=True) is TransferCause.NONE
    loop.engage()
    assert loop.start(1, 5, engaged=True) is TransferCause.NONE
    position = REFERENCE.start
    for _ in range(40_000):
        loop.step(position, 101_325.0)
        if loop.loop.phase is Phase.TRIAL and loop.loop.trial_sample > 100:
            break
    log, dropped = loop.disengage()
    assert dropped is None
    assert log.faults & blocks.LogFault.INTERRUPTED and log.faults & blocks.LogFault.CUT_SHORT
    assert 100 < len(log.reference) < len(REFERENCE)
    # Its START repeated is answered as it was, and runs nothing; another has no program.
    assert loop.start(1, 5, engaged=True) is TransferCause.NONE and loop.busy is False
    assert loop.start(2, 5, engaged=True) is TransferCause.NO_PROGRAM


def _host_trial(stiffness, pressure_gain, supply_gauge_pa=0.2e6, flow_ticks=160):
    """
    Run one trial of the host loop with the air-force terms on a simulated valve.

    Returns ``(inputs, commands, flows, record)``: every tick's ``(position, pressure)`` the
    loop took from its start, its command, the flow readings it was given (tick -> kg/s,
    every ``flow_ticks`` ticks, before that tick's step) and the trial's record.
    """
    params = ValveParams()
    valve = SimulatedValve(params, RATE, seed=3)
    valve.reset(supply_gauge_pa=supply_gauge_pa, position_m=REFERENCE.start)
    loop = ControlLoop(REFERENCE, gains=PidGains(), current_limit=2.0,
                       ambient_pressure_pa=params.supply.ambient_pressure)
    loop.stiffness = lambda positions, pressure: stiffness(np.asarray(positions))
    loop.pressure_feedforward = lambda positions, pressure: pressure_gain(
        np.asarray(positions))
    # The valve's loop keeps a reading at every tick of a trial and none in its hold, so it
    # has no readings to start a trial on (the host loop's readings_synchronised): off here,
    # both start on the dither alone.
    loop.readings_synchronised = False
    loop.enable()
    loop.request_trial()
    m = valve.step(0.0)
    inputs, commands, flows = [], [], {}
    for tick in range(40_000):
        if tick % flow_ticks == 0:
            flows[tick] = m.mass_flow_kg_s
            loop.record_flow(m.mass_flow_kg_s)
        inputs.append((m.position_m, m.upstream_pressure_pa))
        commands.append(loop.step(m.position_m, m.upstream_pressure_pa))
        m = valve.step(commands[-1])
        done = loop.pop_completed()
        if done:
            return inputs, np.array(commands), flows, done[-1]
    raise AssertionError('the host loop ran no trial')


def _replay(program, inputs, flows):
    """Feed the valve's loop the host loop's inputs; return its commands and its log."""
    loop = FirmwareLoop(RATE, 5, ValveParams().supply.ambient_pressure, (-2e-4, 5e-3))
    assert loop.load(blocks.TrialProgram.decode(program.encode()), engaged=True) \
        is TransferCause.NONE                   # as the valve has it: through its block
    loop.engage()
    assert loop.start(program.program_id, 5, engaged=True) is TransferCause.NONE
    commands = []
    for tick, (position, pressure) in enumerate(inputs):
        if tick in flows:
            loop.record_flow(flows[tick])
        commands.append(loop.step(position, pressure))
    return np.array(commands), loop.finished()


def test_the_valves_loop_runs_a_programs_air_force_terms_as_the_host_loop():
    """
    The valve's loop runs a program's stiffness and pressure-gain rows as the host's loop.

    Tick for tick it commands what the host's loop commanded with those terms, and logs the
    flow readings it was asked for where they arrived.
    """
    def stiffness(y):
        return 300.0 + 1.0e6 * y                        # [A/m]

    def pressure_gain(y):
        return -1.0e-6 * (1.0 + y / 3.2e-4)             # [A/Pa]

    inputs, host, flows, record = _host_trial(stiffness, pressure_gain)
    positions = REFERENCE.positions
    terms = program_for(1, 5, REFERENCE, np.zeros(len(REFERENCE)), record.dp_init_pa,
                        PidGains(), 2.0, stiffness=stiffness(positions),
                        pressure_gain=pressure_gain(positions), log_mass_flow=True)
    valve, log = _replay(terms, inputs, flows)
    print(f'\nlargest command difference {np.max(np.abs(valve - host)):.2e} A over '
          f'{len(host)} ticks')
    assert np.max(np.abs(valve - host)) < 1e-4
    assert log.dp_init_pa == pytest.approx(record.dp_init_pa)
    assert np.allclose(log.current, record.current, atol=1e-4)
    # The readings of the trial's samples, where they arrived, and nothing between.
    assert np.array_equal(np.isnan(log.mass_flow), np.isnan(record.mass_flow))
    assert np.allclose(log.mass_flow[np.isfinite(log.mass_flow)],
                       record.mass_flow[np.isfinite(record.mass_flow)])
    assert 10 <= np.sum(np.isfinite(log.mass_flow)) <= 30
    # Without the rows the same inputs give other commands: the terms are what differs.
    plain = program_for(1, 5, REFERENCE, np.zeros(len(REFERENCE)), record.dp_init_pa,
                        PidGains(), 2.0)
    without, plain_log = _replay(plain, inputs, flows)
    assert np.max(np.abs(without - host)) > 1e-2
    assert plain_log.mass_flow is None              # not asked for


def test_program_for_clips_a_feedforward_beyond_the_limit_and_tells_its_peak():
    """The maker of programs keeps them within the limit the valve checks; a caller can say so."""
    row = np.zeros(len(REFERENCE))
    row[100], row[200] = 2.6, -0.4
    program = program_for(1, 5, REFERENCE, row, 0.0, PidGains(), 2.0)
    np.testing.assert_array_equal(program.feedforward, np.clip(row, -2.0, 2.0))
    assert blocks.TrialProgram.decode(program.encode()).feedforward[100] == pytest.approx(2.0)
    assert beyond_limit(row, 2.0) == pytest.approx(2.6)
    assert beyond_limit(np.clip(row, -2.0, 2.0), 2.0) is None
    assert beyond_limit(np.zeros(0), 2.0) is None


def _valve_trials(loop, valve, m, programs):
    """
    Run ``programs`` one after the other in the valve's own loop, closed on ``valve``.

    Each is loaded and started as soon as the trial before it is logged (the valve then
    settles, holds and runs it); returns ``(logs, m)``, ``m`` the valve's last measurement.
    """
    logs = []
    for program in programs:
        assert loop.load(program, engaged=True) is TransferCause.NONE
        assert loop.start(program.program_id, 5, engaged=True) is TransferCause.NONE
        for _ in range(int(2.0 * RATE)):
            m = valve.step(loop.step(m.position_m, m.upstream_pressure_pa, m.coil_current_a))
            log = loop.finished()
            if log is not None:
                logs.append(log)
                break
        else:
            raise AssertionError(f'program {program.program_id} ran no trial')
    return logs, m


def test_the_valves_loop_follows_the_friction_its_hold_probed_where_the_program_asks():
    """
    A program's ``follow_friction``: the valve probes its hold as the host loop does.

    On a rig without slow drifts the valve's own probe reads a change of the poppet's
    friction, and the trial adds it along the reference (the log's feedforward without it);
    a program that does not ask adds nothing.
    """
    params = dataclasses.replace(ValveParams(), variation=VariationParams(
        supply_drift=0.0, friction_drift=0.0))
    valve = SimulatedValve(params, RATE, seed=3)
    valve.reset(supply_gauge_pa=0.15e6, position_m=REFERENCE.start)
    m = valve.step(0.0)
    loop = FirmwareLoop(RATE, 5, params.supply.ambient_pressure, (-2e-4, 5e-3))
    zeros = np.zeros(len(REFERENCE))
    ids = iter(range(1, 100))

    def programs(n, follow):
        return [program_for(next(ids), 5, REFERENCE, zeros, 0.15e6, PidGains(), 2.0,
                            follow_friction=follow) for _ in range(n)]

    first = programs(1, True)[0]
    assert loop.load(first, engaged=True) is TransferCause.NONE
    loop.engage()
    logs, m = _valve_trials(loop, valve, m, [first] + programs(8, True))
    tracker = loop.loop.friction
    assert tracker.probes == 9 and not tracker.refused
    assert abs(tracker.last_change_a) < 0.05 * params.poppet.coulomb_friction
    valve._friction_scale = 0.8
    logs, m = _valve_trials(loop, valve, m, programs(1, True))  # the first hold at 0.8
    probes = []
    for _ in range(3):
        logs, m = _valve_trials(loop, valve, m, programs(1, True))
        probes.append(tracker.last_probe_a)
    change = tracker.last_change_a
    coulomb = params.poppet.coulomb_friction            # [N], 1 A per N (eq. 7's Kf)
    print(f'\nprobes {np.round(np.array(probes) * 1e3, 2)} mA, filtered {change * 1e3:.2f} mA '
          f'against {-0.2 * coulomb * 1e3:.2f} mA')
    assert np.mean(probes) == pytest.approx(-0.2 * coulomb, rel=0.3)
    assert change < -0.1 * coulomb
    np.testing.assert_allclose(loop.loop._kc, tracker.feedforward(change, REFERENCE.positions))
    np.testing.assert_array_equal(logs[-1].feedforward, zeros)
    logs, m = _valve_trials(loop, valve, m, programs(1, False))
    assert loop.loop._kc is None and tracker.probes == 14


def test_hold_reports_the_valves_dp_init_and_parks():
    """HOLD: a lockstep valve runs the ticks still missing, reports dP_init, then waits."""
    config = ExperimentConfig(table_pressures_mpa=(0.15,), seed=2)
    with ValveLoopBench(config) as bench:
        firmware, host = bench.firmware, bench.host
        bench.set_supply(0.15e6)
        bench.run_trial()
        parked = firmware.tick              # at the trial's end
        time.sleep(0.2)
        assert firmware.tick == parked, 'the valve ran on after its trial'
        dp = host.hold(1600)                # its settle, then 1600 ticks of hold
        settle = round(0.05 * config.sample_rate_hz)
        assert firmware.tick == parked + settle + 1600
        expected = firmware.valve_loop.loop.hold_dp_init()
        assert abs(dp - expected) <= blocks.DP_UNIT_PA / 2 and dp > 1.0e5, (dp, expected)
        assert host.hold(1600) == dp and firmware.tick == parked + settle + 1600  # at once
        # Its HOLD is met: the trial starts at the first tick the hold allows (its pressure
        # window a few samples on, in a tank still recovering from the last trial).
        record = bench.run_trial()
        assert abs(record.dp_init_pa - dp) <= 1.0e-3 * dp, (record.dp_init_pa, dp)


def test_hold_refusals_name_their_cause(rig):
    r = rig()
    with pytest.raises(TransferRefused) as info:
        r.host.hold(1600)
    assert info.value.cause is TransferCause.NOT_ACTIVE
    with pytest.raises(TransferRefused) as info:
        r.host.settle(1500.0, 0.3)
    assert info.value.cause is TransferCause.NOT_ACTIVE
    for tolerance, time_s in ((0.0, 0.3), (70_000.0, 0.3), (1500.0, 0.0), (1500.0, 70.0)):
        with pytest.raises(ValueError):        # not representable in the order
            r.host.settle(tolerance, time_s)
    r.host.engage()
    with pytest.raises(TransferRefused) as info:     # no program: no hold position
        r.host.hold(1600)
    assert info.value.cause is TransferCause.NO_PROGRAM


def test_a_lost_held_answer_is_asked_again_without_more_ticks(rig):
    r = rig()
    r.host.download(r.program())
    r.host.engage()
    r.trial()
    parked = r.firmware.tick            # at the trial's end: the settle comes with the HOLD
    r.tamper.plans[UP] = {r.tamper.counts[UP] + 1: 'drop'}    # the HELD answer
    r.host.hold(1600, timeout_s=1.0)    # the first wait ends by its timeout
    assert r.tamper.done and r.tamper.done[-1][2] == 'drop'
    assert r.host.stats['hold_timeouts'] >= 1
    assert r.firmware.tick == parked + round(0.05 * r.firmware.rate_hz) + 1600


@pytest.mark.parametrize('direction', [DOWN, UP])
def test_a_lost_start_or_its_answer_is_sent_again_and_the_trial_runs_once(rig, direction):
    r = rig(timeout_s=1.0)
    r.host.download(r.program())
    r.host.engage()
    program = r.program(np.full(len(REFERENCE), 0.02))
    r.host.download(program)
    # The next frame that way: the START (a single frame), or the valve's TRIAL_STARTED.
    r.tamper.plans[direction] = {r.tamper.counts[direction] + 1: 'drop'}
    r.host.start(program.program_id)
    log = r.host.wait_log(program.program_id)
    assert r.tamper.done and r.tamper.done[-1][2] == 'drop'
    assert r.host.stats['start_retries'] == 1
    assert log.program_id == program.program_id
    assert np.allclose(log.feedforward, 0.02, atol=1e-6)
    assert r.firmware.stats['trials_run'] == 1
    # The valve saw the repeat only when its first START had come through.
    assert r.firmware.stats['start_repeated'] == (1 if direction == UP else 0)


@pytest.mark.parametrize('direction', [DOWN, UP])
def test_a_lost_settle_or_its_answer_is_sent_again_without_more_ticks(rig, direction):
    r = rig(timeout_s=1.0)
    r.host.download(r.program())
    r.host.engage()
    r.trial()
    r.host.set_supply(101_325.0 + 0.2e6)
    r.host.pump(0.2)                    # the setpoint reaches the valve, parked
    parked = r.firmware.tick
    r.tamper.plans[direction] = {r.tamper.counts[direction] + 1: 'drop'}
    took_s = r.host.settle(1500.0, 0.3, timeout_s=30.0)
    assert r.tamper.done and r.tamper.done[-1][2] == 'drop'
    # Repeated every second of the host's: the valve took every repeat but the one that
    # replaced the lost order as a repeat (of the settle running, or of the one it met).
    repeats = r.host.stats['settle_repeats']
    assert repeats >= 1
    assert r.firmware.stats['settle_repeated'] == (repeats if direction == UP else repeats - 1)
    # The settle ran once: the valve's ticks since it parked are the time it reported, in
    # its whole milliseconds (rounded; a tolerance of half of one would sit on the rounding's
    # own bound, where a tick count of n + 0.5 ms fails by the float error of n + 1 ms).
    ticks = r.firmware.tick - parked
    assert round(took_s * 1e3) == round(ticks * 1e3 / r.firmware.rate_hz)
    assert took_s >= 0.3
    assert r.host.settle(1500.0, 0.3) == took_s and r.firmware.tick == parked + ticks


def test_the_log_keeps_the_flow_reading_of_every_tick_and_the_bus_every_tenth_ms(rig):
    """
    A program that asks for the flow: its log has the valve's reading of every tick.

    The readings VALVE_FLOW carried on the bus during the trial, every 160 ticks, are
    those of the log's samples 160 apart (to the log's int16 and the frame's quanta).
    """
    from poppet_valve_ros.can_codec.errors import FrameDecodeError
    from poppet_valve_ros.can_codec.frames import ValveFlow
    r = rig()
    tap = can.Bus(interface='virtual', channel=r.channel, receive_own_messages=False)
    try:
        r.host.download(r.program())
        r.host.engage()
        program = r.program(log_mass_flow=True)
        r.host.download(program)
        r.host.start(program.program_id)
        log = r.host.wait_log(program.program_id)
        frames = []
        while (message := tap.recv(0.0)) is not None:
            try:
                frame = r.host.protocol.decode(message.arbitration_id, message.data)
            except FrameDecodeError:
                continue
            if isinstance(frame, ValveFlow):
                frames.append(frame.mass_flow_kg_s)
    finally:
        tap.shutdown()
    flow = log.mass_flow
    n = flow.size
    assert n == len(REFERENCE) and np.all(np.isfinite(flow))
    assert np.std(np.diff(flow)) > 1e-6         # the sensor's noise: each tick its own
    # Where in the frames and at which sample of the log the trial's readings line up.
    quantum = np.max(np.abs(flow)) / 32767 + 1e-8
    frames = np.array(frames)
    found = [(s, k) for k in range(160) for s in range(frames.size - (n - k - 1) // 160)
             if np.all(np.abs(frames[s:s + len(flow[k::160])] - flow[k::160]) <= quantum)]
    print(f'\n{n} readings in the log, {frames.size} VALVE_FLOW frames; lined up at '
          f'(frame, sample) {found}')
    assert len(found) == 1 and len(flow[found[0][1]::160]) >= n // 160


def test_a_log_through_a_lossy_link_arrives_whole_by_its_lost_segments(rig):
    # One frame in 60 of the valve's dropped (seeded): 76 of the log's 4,800 frames, so
    # hardly one segment in a row of 149 frames comes through the first time.
    r = rig(retries=2)
    r.host.download(r.program())
    r.host.engage()
    program = r.program(np.full(len(REFERENCE), 0.02))
    r.host.download(program)
    r.host.start(program.program_id)
    first = r.tamper.counts[UP] + 1
    drops = np.random.default_rng(5).choice(np.arange(first, first + 6000), 100,
                                            replace=False)
    r.tamper.plans[UP] = {int(n): 'drop' for n in drops}
    log = r.host.wait_log(program.program_id)
    host, stats = r.host.stats, r.firmware.stats
    print('\ndropped %d frames; host %s; valve uploads %d, segments sent %d' % (
        len(r.tamper.done), dict(host), stats['uploads'], stats['segments_sent']))
    assert len(r.tamper.done) >= 50
    assert np.allclose(log.feedforward, 0.02, atol=1e-6) and log.program_id == 2
    assert stats['trials_run'] == 1 and stats['logs_sent'] == 1
    # Only lost segments were asked for: every request is one segment the host lacked.
    assert host['upload_rounds'] >= 2 and stats['uploads'] == host['upload_requests']
    assert stats['segments_sent'] == 32 + host['upload_requests']
    assert host['upload_requests'] < 4 * 32


def test_a_lost_log_sent_is_followed_by_a_request_after_the_timeout(rig):
    r = rig(retries=1, timeout_s=1.0)
    r.host.download(r.program())
    r.host.engage()
    program = r.program()
    r.host.download(program)
    r.host.start(program.program_id)
    # The valve's log: TRIAL_DONE (1), 32 segments of 149 frames but the last (a first frame
    # and 7 bytes a consecutive frame), then LOG_SENT: dropping the end of the last segment
    # and LOG_SENT leaves the host waiting.
    sizes = valve_loop_layout.segment_sizes(blocks.log_size(len(program.reference)))
    assert len(sizes) == 32
    end = r.tamper.counts[UP] + 1 + 31 * 149 + 1 + -(-(sizes[-1] - 6) // 7)
    r.tamper.plans[UP] = {end: 'drop', end + 1: 'drop'}
    log = r.host.wait_log(program.program_id)
    host = r.host.stats
    print('\nhost %s' % dict(host))
    assert len(r.tamper.done) == 2
    assert host['upload_timeouts'] == 1 and host['upload_requests'] == 1
    assert log.program_id == program.program_id


def test_a_slow_host_gets_its_log_without_a_request_while_it_comes(rig):
    # A host that stalls 0.3 s every 300 frames of the log takes far longer than its
    # timeout for the whole log; each stall is within ISO-TP's 1 s, so nothing is lost and
    # the wait, counted from the last progress, never runs out.
    r = rig(retries=0, timeout_s=0.8)
    r.host.download(r.program())
    r.host.engage()
    program = r.program()
    r.host.download(program)
    r.host.start(program.program_id)
    start = r.tamper.counts[UP]
    r.tamper.plans[UP] = {start + n: (lambda: time.sleep(0.3)) for n in range(50, 4800, 300)}
    t0 = time.monotonic()
    log = r.host.wait_log(program.program_id)
    took = time.monotonic() - t0
    print('\nlog in %.1f s with a timeout of 0.8 s; host %s' % (took, dict(r.host.stats)))
    assert len(r.tamper.done) == 16 and took > 16 * 0.3
    assert r.host.stats['upload_requests'] == 0 and r.firmware.stats['uploads'] == 0
    assert log.program_id == program.program_id


def test_a_host_stalled_past_the_isotp_timeout_loses_only_segments(rig):
    # 1.5 s without reading, mid-log: the valve gives up the segment it was sending (no
    # flow control within 1 s) and goes on with the next; the host asks for what it lacks.
    r = rig(retries=0)
    r.host.download(r.program())
    r.host.engage()
    program = r.program()
    r.host.download(program)
    r.host.start(program.program_id)
    r.tamper.plans[UP] = {r.tamper.counts[UP] + 1000: lambda: time.sleep(1.5)}
    log = r.host.wait_log(program.program_id)
    host, stats = r.host.stats, r.firmware.stats
    print('\nhost %s; valve transfer errors %d, uploads %d' % (
        dict(host), stats['transfer_errors'], stats['uploads']))
    assert r.tamper.done and log.program_id == program.program_id
    assert 1 <= host['upload_requests'] <= 3 and stats['uploads'] == host['upload_requests']


def test_a_program_through_a_lossy_link_is_taken_by_its_lost_segments(rig):
    r = rig(retries=2)
    r.host.download(r.program())
    r.host.engage()
    program = r.program(np.full(len(REFERENCE), 0.05))
    first = r.tamper.counts[DOWN] + 1
    drops = np.random.default_rng(8).choice(np.arange(first, first + 2500), 40,
                                            replace=False)
    r.tamper.plans[DOWN] = {int(n): 'drop' for n in drops}
    r.host.download(program)
    host, stats = r.host.stats, r.firmware.stats
    print('\ndropped %d frames; host %s; valve accepted %d, refused segments %d' % (
        len(r.tamper.done), dict(host), stats['programs_accepted'], stats['segments_refused']))
    assert len(r.tamper.done) >= 25
    assert stats['programs_accepted'] == 2 and stats['programs_refused'] == 0
    assert host['download_retries'] >= 1 and host['segments_resent'] < 4 * 13
    r.host.start(program.program_id)
    assert np.allclose(r.host.wait_log(program.program_id).feedforward, 0.05, atol=1e-6)


def test_a_lost_program_answer_is_given_again_and_the_program_loaded_once(rig):
    r = rig(retries=1, timeout_s=1.0)
    r.host.download(r.program())
    r.host.engage()
    accepted = blocks.Status(blocks.StatusCode.PROGRAM_ACCEPTED, 2).encode()
    lost = []

    def first_answer(message):
        if message.arbitration_id == UP and bytes(message.data[1:8]) == accepted and not lost:
            lost.append(message)
            return True
        return False
    r.tamper.drop_if = first_answer
    program = r.program()
    r.host.download(program)
    host, stats = r.host.stats, r.firmware.stats
    print('\nhost %s' % dict(host))
    assert lost and host['download_timeouts'] == 1 and host['segments_resent'] == 1
    assert stats['programs_accepted'] == 2
    r.host.start(program.program_id)
    assert r.host.wait_log(program.program_id).program_id == program.program_id
