"""
Reliability of restarts (case 5): the emulated valve reboots in the middle of a run.

One process, one rclpy context: the firmware emulator (:class:`ValveFirmware` in realtime
mode, 200 Hz) on a thread over a python-can ``virtual`` channel, the can_bridge and
controller nodes and a checker node on a SingleThreadedExecutor thread
(:class:`~poppet_valve_ros.testing.rig.InProcessStack` without its emulator), and an independent
listener on its own bus of the same channel that records every frame. The controller holds
the poppet at the reference start under feedback. Once the old firmware has
run ``OLD_BOOT_TICKS`` ticks ACTIVE, the bus of the new firmware is opened (its CAN controller
is up: commands answering the old boot queue for it), the old firmware is stopped and a new
:class:`ValveFirmware` (another boot id, ticks from 0) runs on that bus. The controller
latches its safe state on the reboot (0 A, DISABLE); once the new firmware applied
``RESYNC_COMMANDS`` commands the test, as an operator, calls ``controller/reset_fault`` and
``controller/enable``, and the run ends after ``RESUME_COMMANDS`` more.

The new firmware's bus is wrapped so that every VALVE_COMMAND it received is recorded with
the firmware's verdict (the counter that moved while it was handled: ``applied`` = a valid,
fresh command, else the reject counter such as ``rx_stale`` or ``rx_resync``). The listener's
frames are ordered by their bus timestamps (python-can ``virtual`` stamps a frame once, at
send, for every receiver) and attributed to a boot by the heartbeats: everything from the
first heartbeat with the new boot id on is the new firmware's (the old one was stopped
before the new one started). A command answers the newest VALVE_STATE of the tick it names
sent before it; it is stale for the new firmware if that state is the old boot's (ticks
alone cannot tell: both boots count from 0).

Realtime at 200 Hz, not the 1 kHz default: in one process a round trip through the stack
costs ~2 ms of CPU (lockstep runs ~500 ticks/s here). At 1 kHz (and 500 Hz) most ticks
overran and the loop rang at +-40 um; 250 Hz held within a micrometre on a quiet machine but
starved into a watchdog trip before the reboot when other jobs loaded the 2 cores. At 200 Hz
the emulator accepts commands up to 10 ticks (50 ms) old, the bridge sends them up to
0.1 s after their sample and the watchdog is 1 s (realtime default 0.05 s): the test is
about the reboot, not about scheduling stalls of a shared machine.
"""

import collections
import threading
import time
import uuid

import can
from poppet_valve_ros.can_codec import DiagCounter
from poppet_valve_ros.can_codec import FirmwareState
from poppet_valve_ros.can_codec import FrameDecodeError
from poppet_valve_ros.can_codec import Heartbeat
from poppet_valve_ros.can_codec import ValveCommand
from poppet_valve_ros.can_codec import ValveProtocol
from poppet_valve_ros.can_codec import ValveState
from poppet_valve_ros.firmware.emulator import FirmwareConfig
from poppet_valve_ros.firmware.emulator import REALTIME
from poppet_valve_ros.firmware.emulator import ValveFirmware
from poppet_valve_ros.references import paper_reference
from poppet_valve_ros.testing.rig import InProcessStack
from poppet_valve_ros.testing.rig import wait_for
import pytest

rclpy = pytest.importorskip('rclpy')

from sensor_msgs.msg import JointState  # noqa: E402,I100 (needs rclpy)
from std_srvs.srv import SetBool  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.reliability]

#: Row of these tests in the reliability table of doc/reliability.md.
RELIABILITY_ROW = 5
#: Realtime tick rate [Hz] (see the module docstring for why not 1 kHz).
RATE_HZ = 200.0
#: PID for 200 Hz: the paper's gains (16 kHz, crossover 64 Hz) are unstable with the ~8 ms
#: loop delay of 200 Hz; these put the crossover near 8 Hz (phase margin ~49 deg, gain
#: margin ~9 dB with that delay). The 400 Hz dither is above the Nyquist frequency: off.
CONTROLLER_PARAMS = {'kp': 50.0, 'ki': 400.0, 'kd': 0.0, 'dither_amplitude': 0.0,
                     'dither_frequency_hz': 50.0}
#: Emulator watchdog [s], oldest command it accepts [ticks], bridge command deadline [s].
WATCHDOG_S = 1.0
MAX_AGE_TICKS = 10
COMMAND_DEADLINE_S = 0.1
OLD_BOOT_ID, NEW_BOOT_ID = 0x11, 0x22
#: Ticks the old firmware runs ACTIVE before it reboots (2 s; more than any in-flight window).
OLD_BOOT_TICKS = 400
#: Time the new firmware's bus is open before the old firmware stops [s].
OVERLAP_S = 0.03
#: Commands the new firmware must apply before the operator resets the controller, and
#: after the reset and re-enable.
RESYNC_COMMANDS = 100
RESUME_COMMANDS = 200
#: Longest wait for the new boot to be answered [s].
RESYNC_TIMEOUT = 30.0
#: The first command the new firmware applies must name one of this many first ticks after
#: the reboot was detected (it accepts commands up to ``MAX_AGE_TICKS`` old; the old boot
#: ran ``OLD_BOOT_TICKS``).
FIRST_ACCEPT_TICKS = 100
_APPLIED = 'applied'


class _VerdictBus:
    """
    A bus of the firmware that records each VALVE_COMMAND received and its verdict.

    The firmware handles one received frame between two ``recv`` calls, so the counters
    that moved between them are that frame's verdict.
    """

    def __init__(self, bus, command_id):
        self._bus, self._command_id = bus, command_id
        self.firmware = None
        #: (frame timestamp, data, firmware tick at receive, verdict) per command received.
        self.commands = []
        self._pending = None

    def _counts(self):
        firmware = self.firmware
        counts = {c.name.lower(): n for c, n in firmware.rx_counts[firmware.config.node_id].items()
                  if c is not DiagCounter.WATCHDOG_TRIPS}
        counts[_APPLIED] = firmware.stats['rx_valid']
        return counts

    def settle(self):
        """Give the last command received its verdict (call after the firmware stopped)."""
        if self._pending is None:
            return
        msg, tick, before = self._pending
        self._pending = None
        after = self._counts()
        moved = sorted(name for name in after if after[name] != before[name])
        verdict = moved[0] if len(moved) == 1 else 'unclassified:%s' % ','.join(moved)
        self.commands.append((msg.timestamp, bytes(msg.data), tick, verdict))

    def recv(self, timeout=None):
        self.settle()
        msg = self._bus.recv(timeout)
        if msg is not None and msg.arbitration_id == self._command_id \
                and not msg.is_extended_id:
            self._pending = (msg, self.firmware.tick, self._counts())
        return msg

    def send(self, msg, timeout=None):
        return self._bus.send(msg, timeout)

    def shutdown(self):
        self._bus.shutdown()


class _Listener:
    """Every frame on the channel, on a thread of its own: (timestamp, id, data)."""

    def __init__(self, channel):
        self.bus = can.Bus(interface='virtual', channel=channel)
        self.frames = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            msg = self.bus.recv(0.02)
            if msg is not None:
                self.frames.append((msg.timestamp, msg.arbitration_id, bytes(msg.data)))

    def close(self):
        self._stop.set()
        self._thread.join(5.0)
        self.bus.shutdown()


def _firmware(channel, boot_id, seed):
    bus = can.Bus(interface='virtual', channel=channel)
    verdicts = _VerdictBus(bus, ValveProtocol(1).arbitration_id('VALVE_COMMAND'))
    firmware = ValveFirmware(verdicts, FirmwareConfig(
        mode=REALTIME, rate_hz=RATE_HZ, watchdog_s=WATCHDOG_S, max_age_ticks=MAX_AGE_TICKS,
        seed=seed, boot_id=boot_id, initial_position_m=paper_reference(RATE_HZ).start))
    verdicts.firmware = firmware
    return firmware, verdicts


def _run_reboot():
    """Run the stack through one reboot, the operator's reset and re-enable; return figures."""
    channel = 'reboot_%s' % uuid.uuid4().hex[:8]
    listener = _Listener(channel)
    old, old_bus = _firmware(channel, OLD_BOOT_ID, seed=1)
    new = new_bus = None
    threads, buses = [], [old_bus]
    out = {'published': []}
    stack = InProcessStack(RATE_HZ, firmware=False, channel=channel,
                           controller_params=CONTROLLER_PARAMS,
                           bridge_params={'command_deadline': COMMAND_DEADLINE_S},
                           checker_setup=lambda checker: checker.create_subscription(
                               JointState, 'valve/state',
                               lambda m: out['published'].append(time.time()), 100))
    try:
        threads.append(threading.Thread(target=old.run, daemon=True))
        threads[-1].start()
        stack.open()
        bridge, controller = stack.bridge, stack.controller
        assert wait_for(controller._valve_enable.service_is_ready, 10.0)
        assert stack.call(SetBool, 'controller/enable', SetBool.Request(data=True)).success
        assert wait_for(lambda: old.state is FirmwareState.ACTIVE
                        and old.tick >= OLD_BOOT_TICKS, 60.0), old.status_line()

        # The reboot. The new firmware's bus first (commands of the old boot queue for it).
        new, new_bus = _firmware(channel, NEW_BOOT_ID, seed=2)
        buses.append(new_bus)
        time.sleep(OVERLAP_S)
        out['old_state_at_stop'] = old.state
        old.stop()
        threads[0].join(5.0)
        out.update(old_tick=old.tick, old_trips=old.watchdog_trips)
        out['t_boot'] = time.time()
        threads.append(threading.Thread(target=new.run, daemon=True))
        threads[-1].start()
        detected = wait_for(lambda: bridge.core.valve.reboots > 0, 10.0, 0.001)
        out['t_detect'] = time.time() if detected else None
        out['tick_at_detect'] = new.tick
        out['cmd_rejected_at_detect'] = bridge.core.cmd_rejected.snapshot()
        # The new boot is answered (the controller latched its safe state: 0 A, DISABLE).
        wait_for(lambda: new.stats['rx_valid'] >= RESYNC_COMMANDS, RESYNC_TIMEOUT, 0.01)
        out.update(t_resync=time.time(), state_before_reset=new.state,
                   applied_before_reset=new.stats['rx_valid'],
                   safe_reason=controller.safe_reason, safe_latches=controller.safe_latches,
                   cmd_rejected_at_resync=bridge.core.cmd_rejected.snapshot())

        # The operator: controller/reset_fault, then controller/enable.
        out['t_reset'] = time.time()
        out['reset'] = stack.call(Trigger, 'controller/reset_fault', Trigger.Request())
        out['enable'] = stack.call(SetBool, 'controller/enable', SetBool.Request(data=True))
        active = wait_for(lambda: new.state is FirmwareState.ACTIVE, 10.0, 0.001)
        out['t_active'] = time.time() if active else None
        applied = new.stats['rx_valid']
        wait_for(lambda: new.stats['rx_valid'] >= applied + RESUME_COMMANDS, RESYNC_TIMEOUT,
                 0.01)
        out['t_end'] = time.time()
        out.update(reboots=bridge.core.valve.reboots, boot_id=bridge.core.valve.heartbeat.boot_id,
                   new_state=new.state, new_trips=new.watchdog_trips,
                   new_rejects=new.rejects(), new_overruns=new.stats['overruns'],
                   new_tick=new.tick)
    finally:
        for firmware in (old, new):
            if firmware is not None:
                firmware.stop()
        for thread in threads:
            thread.join(5.0)
        stack.close()
        for bus in buses:
            bus.shutdown()
        listener.close()
    new_bus.settle()
    out['received'] = new_bus.commands
    out['frames'] = sorted(listener.frames, key=lambda f: f[0])
    return out


def _analyse(run):
    """Attribute the listener's frames to the boots and judge every command received."""
    protocol = ValveProtocol(1)
    frames = []
    for stamp, arbitration_id, data in run['frames']:
        try:
            frames.append((stamp, data, protocol.decode(arbitration_id, data)))
        except FrameDecodeError:
            continue
    boot_index = next(i for i, (_, _, f) in enumerate(frames)
                      if isinstance(f, Heartbeat) and f.node_id == 1
                      and f.boot_id == NEW_BOOT_ID)
    t_new_heartbeat = frames[boot_index][0]
    # Newest VALVE_STATE per tick so far (which boot), and the boot of each command.
    newest_state, command_answers = {}, {}
    for index, (stamp, data, frame) in enumerate(frames):
        if isinstance(frame, ValveState):
            newest_state[frame.tick] = 'new' if index >= boot_index else 'old'
        elif isinstance(frame, ValveCommand):
            command_answers[(stamp, data)] = (frame, newest_state.get(frame.tick, 'none'))
    received = []
    for stamp, data, tick, verdict in run['received']:
        frame, answers = command_answers.get((stamp, data), (None, 'unseen'))
        received.append({'tick': tick, 'verdict': verdict, 'answers': answers,
                         'frame': frame, 'stamp': stamp})
    return {'t_new_heartbeat': t_new_heartbeat, 'received': received}


@pytest.fixture(scope='module')
def reboot():
    """Run the reboot once for the tests of this module (every bus closed at return)."""
    run = _run_reboot()
    run.update(_analyse(run))
    return run


def test_reboot_is_detected(reboot, reliability_figure):
    """The bridge sees the new boot id; the controller latches its safe state."""
    run = reboot
    detect_ms = None if run['t_detect'] is None else \
        1e3 * (run['t_detect'] - run['t_new_heartbeat'])
    reliability_figure(
        RELIABILITY_ROW, 'emulator reboots mid-run (realtime %.0f Hz, in-process): reboot detected'
        % RATE_HZ, 'bridge valve liveness reboots %d (boot_id 0x%02x -> 0x%02x), detected %s '
        'after the first new heartbeat (period 100 ms); controller safe state latched %d x '
        '(%s)' % (run['reboots'], OLD_BOOT_ID, run['boot_id'],
                  'never' if detect_ms is None else '%.0f ms' % detect_ms,
                  run['safe_latches'], run['safe_reason']),
        'reboots == 1, new boot_id, safe state latched')
    assert run['old_state_at_stop'] is FirmwareState.ACTIVE and run['old_trips'] == 0
    assert run['t_detect'] is not None, 'the bridge did not see the reboot'
    assert run['reboots'] == 1 and run['boot_id'] == NEW_BOOT_ID
    assert run['safe_latches'] == 1 and 'reboot' in (run['safe_reason'] or '')


def test_reboot_resynchronises(reboot, reliability_figure):
    """
    New samples are published and answered by commands the new firmware applies.

    Until the operator's ``controller/reset_fault`` they are the latched safe command (0 A,
    DISABLE) and the valve stays READY: nothing re-enables a rebooted valve by itself.
    After the reset and ``controller/enable`` the loop runs ACTIVE again.
    """
    run = reboot
    applied = [c for c in run['received'] if c['verdict'] == _APPLIED]
    before = [c for c in applied if c['stamp'] < run['t_reset']]
    after = [c for c in applied if c['stamp'] >= run['t_reset']]
    published = [t for t in run['published'] if t >= run['t_detect']]
    first_ms = detect_ms = active_ms = None
    if applied:
        first_ms = 1e3 * (applied[0]['stamp'] - run['t_boot'])
        detect_ms = first_ms - 1e3 * (run['t_detect'] - run['t_boot'])
    if run['t_active'] is not None:
        active_ms = 1e3 * (run['t_active'] - run['t_reset'])
    # ENABLE is what could drive the coil; in DISABLE the firmware applies its safe current
    # whatever current the frame carries (the controller's last one, until its latch).
    unsafe = [c for c in before if c['frame'].mode.name == 'ENABLE']
    enabled = [c for c in after if c['frame'].mode.name == 'ENABLE']
    text = (lambda ms: 'never' if ms is None else '%.0f ms' % ms)
    reliability_figure(
        RELIABILITY_ROW, 'emulator reboots mid-run: resynchronised',
        '%d new samples published after detection; first command applied by the new firmware '
        'sent %s after its boot (%s after detection); %d applied before the reset (%d ENABLE), '
        'valve %s until controller/reset_fault; ACTIVE %s after reset + enable, '
        '%d ENABLE commands applied, %d watchdog trips (%d of %d ticks overran)'
        % (len(published), text(first_ms), text(detect_ms), len(before), len(unsafe),
           run['state_before_reset'].name, text(active_ms), len(enabled), run['new_trips'],
           run['new_overruns'], run['new_tick']),
        'new samples answered, READY until the reset, then ACTIVE with >= %d commands, '
        '0 watchdog trips' % RESUME_COMMANDS)
    assert published, 'no sample of the new boot was published'
    assert len(before) >= RESYNC_COMMANDS, (len(before), run['new_rejects'])
    assert run['state_before_reset'] is FirmwareState.READY and not unsafe, unsafe[:3]
    assert run['reset'].success and run['enable'].success, (run['reset'], run['enable'])
    assert run['t_active'] is not None and len(enabled) >= RESUME_COMMANDS
    assert run['new_state'] is FirmwareState.ACTIVE and run['new_trips'] == 0


def test_reboot_is_answered_at_once(reboot, reliability_figure):
    """The first command the new firmware applies answers one of its first new samples."""
    run = reboot
    superseded = run['cmd_rejected_at_resync']['superseded'] - \
        run['cmd_rejected_at_detect']['superseded']
    applied = [c for c in run['received'] if c['verdict'] == _APPLIED]
    first_tick = applied[0]['frame'].tick if applied else None
    reliability_figure(
        RELIABILITY_ROW, 'emulator reboots mid-run: new boot answered at once',
        'first command applied by the new firmware names tick %s, its tick at detection %d '
        '(the old boot ended at tick %d); %d commands rejected by the bridge as superseded '
        'between detection and the reset'
        % (first_tick, run['tick_at_detect'], run['old_tick'], superseded),
        'first applied tick < tick at detection + %d' % FIRST_ACCEPT_TICKS)
    assert first_tick is not None and first_tick < run['tick_at_detect'] + FIRST_ACCEPT_TICKS


def test_reboot_applies_no_stale_command(reboot, reliability_figure):
    """Every command the new firmware applied answers one of its own VALVE_STATE frames."""
    run = reboot
    received = run['received']
    applied = [c for c in received if c['verdict'] == _APPLIED]
    stale = [c for c in applied if c['answers'] != 'new']
    old_boot = [c for c in received if c['answers'] == 'old']
    verdicts = collections.Counter(c['verdict'] for c in old_boot)
    unseen = [c for c in received if c['answers'] in ('unseen', 'none')]
    unclassified = [c for c in received if c['verdict'].startswith('unclassified')]
    reliability_figure(
        RELIABILITY_ROW, 'emulator reboots mid-run: stale commands applied',
        '%d stale of %d applied (each checked against the listener\'s VALVE_STATE of the new '
        'boot); %d commands of the old boot reached the new firmware, classified %s'
        % (len(stale), len(applied), len(old_boot),
           ', '.join('%s %d' % item for item in sorted(verdicts.items())) or '-'),
        '0 stale applied')
    assert not unseen, 'commands the listener did not see or that answer no state: %r' % unseen
    assert not unclassified, unclassified
    assert old_boot, 'no command of the old boot reached the new firmware: nothing tested'
    assert applied and not stale, stale
