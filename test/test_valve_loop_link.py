"""The ISO-TP link: a broken reception stops its sender only where the sender would wait."""

import itertools

from poppet_valve_ros.valve_loop.blocks import TransferCause
from poppet_valve_ros.valve_loop.link import ABORT_FLOW_CONTROL
from poppet_valve_ros.valve_loop.link import IsoTpLink
import pytest

TX, RX = 0x581, 0x601
#: 1,037 bytes: a log segment, a first frame and 148 consecutive frames (10 blocks of 16).
MESSAGE = bytes(range(256)) * 4 + bytes(13)
NEXT = b'\x09' * 300


class Wire:
    """Two links joined frame by frame; frames of the sender numbered from 1, some lost."""

    def __init__(self, lose=()):
        self.lose = set(lose)
        self.sent = itertools.count(1)
        self.to_receiver, self.to_sender = [], []
        self.sender = IsoTpLink(TX, RX, self._from_sender)
        self.receiver = IsoTpLink(RX, TX, self._from_receiver)

    def _from_sender(self, arbitration_id, data):
        if next(self.sent) not in self.lose:
            self.to_receiver.append((arbitration_id, data))

    def _from_receiver(self, arbitration_id, data):
        self.to_sender.append((arbitration_id, data))

    def run(self, rounds=2000):
        received = []
        for _ in range(rounds):
            self.sender.process()
            if not (self.to_receiver or self.to_sender) and not self.sender.busy:
                break
            while self.to_receiver:
                self.receiver.feed(*self.to_receiver.pop(0))
                received += self.receiver.process()
            while self.to_sender:
                self.sender.feed(*self.to_sender.pop(0))
        return received


def test_a_message_and_the_next_pass_whole():
    wire = Wire()
    wire.sender.send(MESSAGE)
    wire.sender.send(NEXT)
    assert wire.run() == [MESSAGE, NEXT]
    assert wire.receiver.aborts_sent == 0 and not wire.sender.errors


@pytest.mark.parametrize('lost', [2, 40, 131])
def test_a_frame_lost_before_the_last_block_stops_the_sender_at_once(lost):
    # Frame 1 is the first frame, 2 the first consecutive frame, 131 the 130th, in the
    # ninth block of sixteen; the tenth, the last, is frames 146 to 149.
    wire = Wire(lose=[lost])
    wire.sender.send(MESSAGE)
    wire.sender.send(NEXT)
    received = wire.run()
    # The next message follows without the sender's 1 s wait for a flow control.
    assert received == [NEXT]
    assert wire.receiver.aborts_sent == 1
    assert wire.receiver.errors[TransferCause.SEQUENCE] == 1
    assert wire.sender.errors == {TransferCause.ABORTED: 1}


@pytest.mark.parametrize('lost', [147, 149])
def test_a_frame_lost_in_the_last_block_lets_the_sender_end_on_its_own(lost):
    # No stop: the sender waits for no flow control there, and one would hit NEXT.
    wire = Wire(lose=[lost])
    wire.sender.send(MESSAGE)
    wire.sender.send(NEXT)
    received = wire.run()
    assert wire.receiver.aborts_sent == 0 and not wire.sender.errors
    assert received == [NEXT]
    assert wire.receiver.errors[TransferCause.SEQUENCE] == (1 if lost < 149 else 0)


def test_the_stop_is_a_flow_control_of_status_overflow():
    assert ABORT_FLOW_CONTROL[0] == 0x32 and len(ABORT_FLOW_CONTROL) == 8
