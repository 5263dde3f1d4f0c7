"""The bus-state machine of the bridge (no ROS, no bus): error frames, send failures, timing."""

from poppet_valve_ros.bridge import bus_state as bs
from poppet_valve_ros.bridge.bus_state import BusStateMonitor
import pytest


def _crtl(status):
    return bs.CAN_ERR_CRTL, bytes([0, status, 0, 0, 0, 0, 0, 0])


def _counters(tec, rec):
    return bs.CAN_ERR_CNT, bytes([0, 0, 0, 0, 0, 0, tec, rec])


def test_starts_gone_and_opens_active():
    monitor = BusStateMonitor()
    assert monitor.state == 'gone'
    monitor.opened(0.0)
    assert monitor.state == 'active'
    monitor.gone()
    assert monitor.state == 'gone'


@pytest.mark.parametrize('frame, state', [
    (_crtl(bs.CAN_ERR_CRTL_RX_WARNING), 'warning'),
    (_crtl(bs.CAN_ERR_CRTL_TX_WARNING), 'warning'),
    (_crtl(bs.CAN_ERR_CRTL_RX_PASSIVE), 'passive'),
    (_crtl(bs.CAN_ERR_CRTL_TX_PASSIVE | bs.CAN_ERR_CRTL_TX_WARNING), 'passive'),
    ((bs.CAN_ERR_BUSOFF, bytes(8)), 'bus_off'),
    (_counters(95, 0), 'active'),
    (_counters(96, 0), 'warning'),
    (_counters(0, 127), 'warning'),
    (_counters(128, 0), 'passive'),
])
def test_reported_controller_states(frame, state):
    monitor = BusStateMonitor()
    monitor.opened(0.0)
    monitor.on_error_frame(frame[0], frame[1], 0.1)
    assert monitor.state == state


def test_counters_and_classes_are_recorded():
    monitor = BusStateMonitor()
    monitor.opened(0.0)
    monitor.on_error_frame(bs.CAN_ERR_CNT | bs.CAN_ERR_PROT | bs.CAN_ERR_ACK,
                           bytes([0, 0, 0, 0, 0, 0, 100, 7]), 0.1)
    snap = monitor.snapshot()
    assert (snap['tx_error_counter'], snap['rx_error_counter']) == (100, 7)
    assert snap['errors protocol'] == 1 and snap['errors no_ack'] == 1
    assert snap['state'] == 'warning'


def test_short_error_frame_data_is_tolerated():
    monitor = BusStateMonitor()
    monitor.opened(0.0)
    monitor.on_error_frame(bs.CAN_ERR_CRTL | bs.CAN_ERR_CNT, b'\x00', 0.0)
    assert monitor.state == 'active'


def test_reported_warning_decays_after_error_hold_with_traffic():
    monitor = BusStateMonitor(error_hold=1.0)
    monitor.opened(0.0)
    monitor.on_error_frame(*_crtl(bs.CAN_ERR_CRTL_RX_PASSIVE), 0.0)
    monitor.on_traffic(0.5)
    assert monitor.state == 'passive'
    monitor.on_traffic(1.2)
    assert monitor.state == 'active'


def test_controller_active_report_returns_to_active():
    monitor = BusStateMonitor()
    monitor.opened(0.0)
    monitor.on_error_frame(*_crtl(bs.CAN_ERR_CRTL_TX_WARNING), 0.0)
    monitor.on_error_frame(*_crtl(bs.CAN_ERR_CRTL_ACTIVE), 0.1)
    assert monitor.state == 'active'


def test_bus_off_restart_and_reopen_request():
    monitor = BusStateMonitor(bus_off_timeout=0.5)
    monitor.opened(0.0)
    monitor.on_error_frame(bs.CAN_ERR_BUSOFF, bytes(8), 1.0)
    assert not monitor.poll(1.4) and monitor.state == 'bus_off'
    assert monitor.poll(1.5)                  # reopen asked once
    assert not monitor.poll(1.6)
    monitor.on_error_frame(bs.CAN_ERR_RESTARTED, bytes(8), 1.7)
    assert monitor.state == 'active'


def test_bus_off_left_by_a_successful_send():
    monitor = BusStateMonitor()
    monitor.opened(0.0)
    monitor.on_error_frame(bs.CAN_ERR_BUSOFF, bytes(8), 0.0)
    assert monitor.on_send(True, 0.1) is False
    assert monitor.state == 'active'


def test_send_failures_warn_then_declare_gone_at_the_limit():
    monitor = BusStateMonitor(error_hold=1.0, send_failure_limit=3)
    monitor.opened(0.0)
    assert monitor.on_send(False, 0.0) is False
    assert monitor.state == 'warning'
    assert monitor.on_send(False, 0.1) is False
    assert monitor.on_send(False, 0.2) is True    # the caller reopens the bus
    assert monitor.on_send(True, 0.3) is False
    assert monitor.state == 'warning'             # within error_hold of the failures
    monitor.poll(1.3)
    assert monitor.state == 'active'
    assert monitor.counts['send_failure'] == 3


def test_error_frames_while_gone_are_counted_only():
    monitor = BusStateMonitor()
    monitor.on_error_frame(bs.CAN_ERR_BUSOFF, bytes(8), 0.0)
    assert monitor.state == 'gone' and monitor.counts['bus_off'] == 1


@pytest.mark.parametrize('kwargs', [dict(error_hold=0), dict(bus_off_timeout=-1),
                                    dict(send_failure_limit=0)])
def test_bad_settings_are_refused(kwargs):
    with pytest.raises(ValueError, match='error_hold'):
        BusStateMonitor(**kwargs)
