"""
Supervisor rules without ROS: safe-state latch, trial faults, held records, sample timing.

A real :class:`ControlLoop` on a short step reference at 1 kHz, fed the start position (so a
requested trial starts after the hold); statuses are :class:`StatusSnapshot` values and the
wall time is passed in, so every test is deterministic.
"""

import dataclasses

from poppet_valve_ros.controllers.control_loop import ControlLoop
from poppet_valve_ros.controllers.control_loop import Phase
from poppet_valve_ros.controllers.supervision import StatusSnapshot
from poppet_valve_ros.controllers.supervision import Supervisor
from poppet_valve_ros.references import from_spec
from poppet_valve_ros.valve_model.pneumatics import P_ATM
import pytest

RATE_HZ = 1_000.0
START_M = 4e-5
#: Stamp of the first status [ns].
T0_NS = 1_000_000_000_000
OK = StatusSnapshot(T0_NS, 'ok', 'valve alive, bus active', 'alive', 'ACTIVE', 'NO_ERROR',
                    7, 0, 'active', 0, 0, 0, 0)


def _loop():
    reference = from_spec({'type': 'step', 'start': START_M, 'end': 5e-5, 'rise_time': 0.01,
                           'delay': 0.01, 'duration': 0.05}, RATE_HZ)
    return ControlLoop(reference, hold_time=0.01, pressure_window=0.005, settle_time=0.005,
                       hold_tolerance=1e-3, dither_amplitude=0.0)


def _step(loop, n=1):
    for _ in range(n):
        loop.step(START_M, P_ATM + 0.2e6)


def _in_trial(loop):
    loop.enable(True)
    loop.request_trial()
    for _ in range(1_000):
        _step(loop)
        if loop.phase is Phase.TRIAL:
            return loop
    raise AssertionError('no trial started')


def _finished(loop):
    """Run the loop's trial to its end and return its record."""
    for _ in range(1_000):
        _step(loop)
        done = loop.pop_completed()
        if done:
            return done[0]
    raise AssertionError('no trial finished')


def _status(base=OK, dt_ns=1_000_000, **changes):
    return dataclasses.replace(base, stamp_ns=base.stamp_ns + dt_ns, **changes)


@pytest.fixture
def rig():
    """Return a supervisor that has its baseline status, and an enabled loop in a trial."""
    supervisor = Supervisor()
    loop = _in_trial(_loop())
    assert supervisor.on_status(OK, loop, 0.0).latched is None
    return supervisor, loop


# -- safe-state latch --------------------------------------------------------------------

@pytest.mark.parametrize('change, words', [
    (dict(liveness='lost', level='error', message='valve lost: no heartbeat for 0.36 s'),
     'valve lost: no heartbeat for 0.36 s'),
    (dict(firmware_state='SAFE', fault_code='WATCHDOG', level='error'),
     'valve watchdog tripped: SAFE (fault WATCHDOG, was ACTIVE)'),
    (dict(firmware_state='FAULT', fault_code='OVER_CURRENT', level='error'),
     'valve fault: FAULT (fault OVER_CURRENT, was ACTIVE)'),
    (dict(reboots=1, boot_id=8), 'valve rebooted (boot_id 8)'),
])
def test_trouble_while_enabled_latches_and_stops_the_loop(rig, change, words):
    supervisor, loop = rig
    outcome = supervisor.on_status(_status(**change), loop, 0.0)
    assert outcome.latched == words == supervisor.safe_reason
    assert supervisor.safe_latches == 1
    assert loop.phase is Phase.DISABLED
    [record] = outcome.records                  # the running trial, cut
    assert f'safe state: {words}' in record.faults


def test_firmware_entering_safe_from_unknown_latches(rig):
    supervisor, loop = rig
    restarted = _status(firmware_state='UNKNOWN', boot_id=-1)
    supervisor.on_status(restarted, loop, 0.0)      # a restarted bridge: not heard yet
    assert supervisor.safe_reason is None
    outcome = supervisor.on_status(_status(restarted, firmware_state='SAFE'), loop, 0.0)
    assert 'SAFE' in outcome.latched and 'was UNKNOWN' in outcome.latched


@pytest.mark.parametrize('change', [
    dict(liveness='lost', message='valve lost'), dict(firmware_state='SAFE'),
    dict(firmware_state='FAULT'), dict(reboots=1, boot_id=8)])
def test_trouble_while_disabled_does_not_latch(change):
    supervisor, loop = Supervisor(), _loop()        # a new loop is disabled
    supervisor.on_status(OK, loop, 0.0)
    outcome = supervisor.on_status(_status(**change), loop, 0.0)
    assert outcome.latched is None and supervisor.safe_reason is None
    assert supervisor.safe_latches == 0


def test_a_state_kept_does_not_latch_again(rig):
    supervisor, loop = rig
    safe = _status(firmware_state='SAFE')
    supervisor.on_status(safe, loop, 0.0)
    assert supervisor.reset_fault().accepted
    loop.enable(True)
    outcome = supervisor.on_status(_status(safe), loop, 0.0)     # still SAFE: no transition
    assert outcome.latched is None and supervisor.safe_latches == 1


def test_the_first_status_and_no_loop_only_set_the_baseline():
    supervisor, loop = Supervisor(), _in_trial(_loop())
    lost = dataclasses.replace(OK, liveness='lost', message='valve lost')
    assert supervisor.on_status(lost, loop, 0.0).latched is None
    assert supervisor.on_status(_status(lost, liveness='alive'), None, 0.0).records == []
    assert supervisor.status.liveness == 'alive' and supervisor.safe_reason is None


def test_a_second_cause_while_latched_keeps_the_first_reason(rig):
    supervisor, loop = rig
    supervisor.on_status(_status(firmware_state='SAFE'), loop, 0.0)
    loop.enable(True)       # as if enabled behind the supervisor's back
    outcome = supervisor.on_status(_status(reboots=1, boot_id=8), loop, 0.0)
    assert outcome.latched is None and 'SAFE' in supervisor.safe_reason


# -- requests ----------------------------------------------------------------------------

def test_latched_enable_and_start_trial_name_the_latch_and_the_way_out(rig):
    supervisor, loop = rig
    supervisor.on_status(_status(firmware_state='SAFE', fault_code='WATCHDOG'), loop, 0.0)
    for decision in (supervisor.enable_decision(True, True),
                     supervisor.start_trial_decision(True, loop)):
        assert not decision.accepted
        assert decision.message == ('latched safe (valve watchdog tripped: SAFE (fault '
                                    'WATCHDOG, was ACTIVE)): call controller/reset_fault, '
                                    'then controller/enable')
    assert supervisor.enable_decision(False, True).accepted     # disabling always is
    reset = supervisor.reset_fault()
    assert reset.accepted and 'WATCHDOG' in reset.message and supervisor.safe_reason is None
    assert supervisor.enable_decision(True, True).accepted


def test_start_trial_refusals_when_not_latched():
    supervisor, loop = Supervisor(), _loop()
    inactive = supervisor.start_trial_decision(False, loop)
    assert not inactive.accepted and 'not active (lifecycle)' in inactive.message
    disabled = supervisor.start_trial_decision(True, loop)
    assert not disabled.accepted and 'controller/enable' in disabled.message
    assert not supervisor.enable_decision(True, False).accepted
    loop.enable(True)
    assert supervisor.start_trial_decision(True, loop).accepted


def test_reset_is_refused_while_the_valve_is_still_lost(rig):
    supervisor, loop = rig
    lost = _status(liveness='lost', message='valve lost: no heartbeat')
    supervisor.on_status(lost, loop, 0.0)
    refused = supervisor.reset_fault()
    assert not refused.accepted and 'valve lost: no heartbeat' in refused.message
    assert supervisor.safe_reason == 'valve lost: no heartbeat'
    supervisor.on_status(_status(lost, liveness='alive', message='valve alive'), loop, 0.0)
    assert supervisor.reset_fault().accepted and supervisor.safe_reason is None


def test_reset_without_a_latch_says_so():
    decision = Supervisor().reset_fault()
    assert decision.accepted and decision.message == 'no safe state'


# -- trial faults ------------------------------------------------------------------------

@pytest.mark.parametrize('change, fault', [
    (dict(lost_samples=3), '3 state samples lost on the bus'),
    (dict(late_commands=2), '2 commands too late to send'),
    (dict(bus_state='bus_off'), 'CAN bus bus_off'),
    (dict(bus_state='gone'), 'CAN bus gone'),
    (dict(boot_id=9), 'valve status restarted (boot_id 7 -> 9: valve or bridge restarted)'),
])
def test_each_count_marks_the_running_trial(rig, change, fault):
    supervisor, loop = rig
    outcome = supervisor.on_status(_status(**change), loop, 0.0)
    assert outcome.latched is None and loop.phase is Phase.TRIAL
    assert _finished(loop).faults == [fault]


@pytest.mark.parametrize('change', [
    dict(stale_commands=5), dict(watchdog_trips=1), dict(level='warn'),
    dict(bus_state='error_passive')])
def test_other_changes_do_not_mark_the_trial(rig, change):
    supervisor, loop = rig
    supervisor.on_status(_status(**change), loop, 0.0)
    assert _finished(loop).is_valid


def test_counts_of_a_new_boot_are_not_compared(rig):
    supervisor, loop = rig
    supervisor.on_status(_status(boot_id=9, lost_samples=100, late_commands=4), loop, 0.0)
    assert _finished(loop).faults == [
        'valve status restarted (boot_id 7 -> 9: valve or bridge restarted)']


def test_a_bus_staying_off_marks_once(rig):
    supervisor, loop = rig
    off = _status(bus_state='bus_off')
    supervisor.on_status(off, loop, 0.0)
    loop.mark_fault('other')
    supervisor.on_status(_status(off), loop, 0.0)
    assert _finished(loop).faults == ['CAN bus bus_off', 'other']


# -- held records ------------------------------------------------------------------------

def _held_record(supervisor, loop, now_s=10.0, timeout_s=0.5):
    """Finish the loop's trial, hand it to the supervisor; return it and its end stamp."""
    record = _finished(loop)
    end_ns = supervisor.status.stamp_ns + 5_000_000
    assert not supervisor.finish(record, end_ns, now_s, timeout_s)
    assert supervisor.held
    return record, end_ns


def test_without_any_status_a_record_is_published_at_once():
    supervisor, loop = Supervisor(), _in_trial(_loop())
    record = _finished(loop)
    assert supervisor.finish(record, T0_NS, 0.0, 0.5)
    assert not supervisor.held and record.is_valid


def test_a_held_record_is_released_by_a_status_covering_its_end(rig):
    supervisor, loop = rig
    record, end_ns = _held_record(supervisor, loop)
    early = dataclasses.replace(OK, stamp_ns=end_ns - 1)
    assert supervisor.on_status(early, loop, 10.1).records == []
    outcome = supervisor.on_status(dataclasses.replace(OK, stamp_ns=end_ns), loop, 10.2)
    assert outcome.records == [record] and record.is_valid
    assert not supervisor.held


def test_a_held_record_goes_out_invalid_at_its_deadline(rig):
    supervisor, loop = rig
    record, _ = _held_record(supervisor, loop, now_s=10.0, timeout_s=0.5)
    assert supervisor.release(10.49) == []
    assert supervisor.release(10.5) == [record]
    assert record.faults == ['no valve/status newer than the trial within 0.5 s']
    assert not supervisor.held and supervisor.release(11.0) == []


def test_a_fault_reported_after_the_trial_still_counts(rig):
    supervisor, loop = rig
    record, end_ns = _held_record(supervisor, loop)
    # Counted before the trial ended (the older status is older than its end), reported
    # after: the held record gets the fault, and the status covering it releases it.
    outcome = supervisor.on_status(dataclasses.replace(OK, stamp_ns=end_ns + 1, lost_samples=2),
                                   loop, 10.1)
    assert outcome.records == [record]
    assert record.faults == ['2 state samples lost on the bus']


def test_a_fault_counted_after_the_trial_does_not_count(rig):
    supervisor, loop = rig
    record, end_ns = _held_record(supervisor, loop)
    supervisor.on_status(dataclasses.replace(OK, stamp_ns=end_ns + 1), loop, 10.1)
    assert record.is_valid                   # released by that status
    record2 = _finished(_in_trial(loop))
    assert not supervisor.finish(record2, end_ns + 1_000, 10.2, 0.5)
    supervisor.on_status(dataclasses.replace(OK, stamp_ns=end_ns + 2_000, late_commands=1),
                         loop, 10.3)
    assert record.is_valid and record2.faults == ['1 commands too late to send']


def test_latching_releases_the_held_records_as_they_are(rig):
    supervisor, loop = rig
    record, end_ns = _held_record(supervisor, loop)
    loop.enable(True)
    outcome = supervisor.on_status(dataclasses.replace(OK, stamp_ns=end_ns - 1,
                                                       firmware_state='SAFE'), loop, 10.1)
    assert outcome.latched and outcome.records == [record] and record.is_valid
    assert not supervisor.held


def test_stop_cuts_the_trial_and_releases_held(rig):
    supervisor, loop = rig
    record, _ = _held_record(supervisor, loop)
    _in_trial(loop)
    cut, held = supervisor.stop(loop, 'controller deactivated')
    assert held is record and 'controller deactivated' in cut.faults
    assert loop.phase is Phase.DISABLED and not supervisor.held
    assert supervisor.stop(None, 'no loop') == []


def test_the_held_list_is_never_rebound(rig):
    supervisor, loop = rig
    held = supervisor.held
    _held_record(supervisor, loop)
    supervisor.release(100.0)
    assert supervisor.held is held and not held


# -- sample timing -----------------------------------------------------------------------

def test_sample_gap():
    gap = Supervisor.sample_gap_fault
    assert gap(None, T0_NS, 0.001) is None                  # the first sample
    assert gap(T0_NS, T0_NS + 1_000_000, 0.001) is None     # exactly the limit
    assert gap(T0_NS, T0_NS + 1_000_001, 0.001) == \
        'state sample gap of 0.001000 s (> 0.001 s)'
    assert gap(T0_NS, T0_NS + 10**12, 0.0) is None          # 0: off


def test_command_deadline():
    late = Supervisor.command_deadline_fault
    assert late(T0_NS, T0_NS + 2_000_000, 0.002) is None
    assert late(T0_NS, T0_NS + 2_000_001, 0.002) == 'late command (> 0.002 s after its sample)'
    assert late(T0_NS, T0_NS + 10**12, 0.0) is None         # 0: off
