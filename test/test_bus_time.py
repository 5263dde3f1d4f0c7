"""The emulator's model of the bus's bit time: waits, bookings, a lockstep run held to it."""

from poppet_valve_ros.can_codec.bus_budget import classic_frame_bits
from poppet_valve_ros.firmware.bus_time import BusTime
import pytest


class FakeClock:
    """A clock that only sleeping moves (the test's time)."""

    def __init__(self):
        self.now = 100.0
        self.slept = []

    def clock(self):
        return self.now

    def sleep(self, seconds):
        self.slept.append(seconds)
        self.now += seconds


FRAME = (0x181, bytes(range(8)))


def test_sends_wait_once_the_bus_is_booked_beyond_the_slack():
    t = FakeClock()
    bus = BusTime(125_000, slack_s=0.002, clock=t.clock, sleep=t.sleep)
    length = classic_frame_bits(*FRAME) / 125_000          # ~0.9 ms at 125 kbit/s
    for _ in range(10):
        bus.before_send(*FRAME)
    # Booked back to back from the start; no wait until more than 2 ms were ahead.
    assert bus.frames == 10 and bus.bits == 10 * classic_frame_bits(*FRAME)
    assert t.slept and all(s > 0.002 for s in t.slept)
    assert t.now + 0.002 >= 100.0 + 9 * length            # never more than the slack ahead
    assert bus.busy_until == pytest.approx(t.now + length, abs=0.0021)
    assert sum(t.slept) == pytest.approx(bus.waited_s)


def test_received_frames_hold_the_bus_and_delay_the_next_send():
    t = FakeClock()
    bus = BusTime(1_000_000, slack_s=0.0, clock=t.clock, sleep=t.sleep)
    bus.received(0x201, bytes(7))
    bus.received(0x201, bytes(7))
    bus.before_send(*FRAME)
    held = 2 * classic_frame_bits(0x201, bytes(7)) / 1e6
    assert t.slept == [pytest.approx(held)]
    assert bus.busy_until == pytest.approx(100.0 + held + classic_frame_bits(*FRAME) / 1e6)


def test_an_idle_bus_books_from_now():
    t = FakeClock()
    bus = BusTime(500_000, clock=t.clock, sleep=t.sleep)
    bus.before_send(*FRAME)
    t.now += 1.0                                           # the bus idles a second
    bus.before_send(*FRAME)
    assert t.slept == [] and bus.busy_until == pytest.approx(
        101.0 + classic_frame_bits(*FRAME) / 500_000)
    with pytest.raises(ValueError):
        BusTime(0)


def test_a_lockstep_run_is_held_to_the_modelled_bit_rate():
    """Echo host and emulator at a modelled 125 kbit/s: no more bits a second than that."""
    import time
    from poppet_valve_ros.testing.echo_host import emulated_valve
    from poppet_valve_ros.testing.echo_host import sine_policy
    ticks, bitrate = 300, 125_000
    with emulated_valve('bus_time_lockstep', 16_000.0, bus_bitrate=bitrate) as (host, fw):
        bits, start = fw.bus_time.bits, time.monotonic()
        host.run_lockstep(ticks, sine_policy(0), timeout=60.0)
        elapsed = time.monotonic() - start
        booked = fw.bus_time.bits - bits
    print('\n%d lockstep ticks at a modelled %d bit/s: %.0f ticks/s, %d bits booked = %.3f s '
          'of bus in %.3f s' % (ticks, bitrate, ticks / elapsed, booked, booked / bitrate,
                                elapsed))
    assert booked >= ticks * 3 * 100          # each tick's state, pressure and command
    # The bus is never booked more than the slack ahead (twice: at the start and the end).
    assert booked / bitrate <= elapsed + 2 * 0.002
