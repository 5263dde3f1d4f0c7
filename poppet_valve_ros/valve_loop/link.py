"""
One ISO-TP (ISO 15765-2) endpoint whose frames its owner moves.

can-isotp's :class:`isotp.TransportLayerLogic` holds the segmentation and flow-control
state machines; this class feeds it the frames the owner received (no thread, no bus of
its own: the firmware's loop and the bridge's reader each own their bus) and hands every
frame it must send to the owner's ``send``. Errors of the state machines (a lost or
reordered consecutive frame, a timeout, an unexpected frame) drop the partial message and
are counted by :class:`~poppet_valve_ros.valve_loop.blocks.TransferCause`.

A reception broken by a lost or reordered consecutive frame is answered at once with a
flow control of status overflow (OVFLW) when the sender would wait for a flow control
before the message's end: it drops the message and goes on with its next one, where it
would otherwise wait its flow control timeout (1 s) for every frame lost. In the last
block of a message the sender ends on its own, and a stop would hit its next message.
"""

import collections
import logging

import isotp
from poppet_valve_ros.can_codec.valve_loop_layout import BLOCK_SIZE
from poppet_valve_ros.valve_loop.blocks import TransferCause

#: Receiver block size: a flow control frame every this many consecutive frames, so a
#: sender bursts at most this many frames at a receiver.
DEFAULT_BLOCK_SIZE = BLOCK_SIZE
#: Longest wait for a flow control or the next consecutive frame [s].
DEFAULT_TIMEOUT_S = 1.0
#: Largest message [byte] (beyond 4095: the 32-bit length escape of ISO 15765-2:2016).
DEFAULT_MAX_SIZE = 1 << 16

#: can-isotp logs each stray frame of a broken message at WARNING; the errors are counted
#: (``IsoTpLink.errors``), so only its errors reach a log.
LOGGER_NAME = 'poppet_valve_ros.isotp'
logging.getLogger(LOGGER_NAME).setLevel(logging.ERROR)

_CAUSE_OF_ERROR = {
    isotp.WrongSequenceNumberError: TransferCause.SEQUENCE,
    isotp.ConsecutiveFrameTimeoutError: TransferCause.TIMEOUT,
    isotp.FlowControlTimeoutError: TransferCause.TIMEOUT,
    isotp.OverflowError: TransferCause.ABORTED,
    isotp.FrameTooLongError: TransferCause.WRONG_LENGTH,
}
#: Flow control frame, status overflow (PCI 0x32, block size and STmin 0), padded: the
#: receiver's "stop sending this message".
ABORT_FLOW_CONTROL = bytes([0x32, 0x00, 0x00]) + bytes([0xCC] * 5)


class IsoTpLink:
    """
    ISO-TP endpoint on classic CAN, 11-bit normal addressing, frames padded to 8 bytes.

    Parameters
    ----------
    txid, rxid : int
        Identifier this end sends on and the one it receives on.
    send : callable
        ``send(arbitration_id, data)`` puts one frame on the bus.
    block_size : int, optional
        Block size this end grants a sender (0: no flow control after the first).
    timeout_s : float, optional
        Flow-control and consecutive-frame timeout [s].
    max_size : int, optional
        Largest message accepted [byte].

    Attributes
    ----------
    errors : collections.Counter
        Receptions and transmissions dropped, by :class:`TransferCause` (ABORTED: a
        message this end sent, stopped by the receiver).
    aborts_sent : int
        Overflow flow controls this end sent to stop a message it could not take whole.

    """

    def __init__(self, txid, rxid, send, *, block_size=DEFAULT_BLOCK_SIZE,
                 timeout_s=DEFAULT_TIMEOUT_S, max_size=DEFAULT_MAX_SIZE):
        self.txid, self.rxid = int(txid), int(rxid)
        self._send = send
        self._rx = collections.deque()
        self._events = []
        self.errors = collections.Counter()
        self.aborts_sent = 0
        params = {'blocksize': int(block_size), 'stmin': 0, 'tx_data_length': 8,
                  'tx_data_min_length': 8, 'tx_padding': 0xCC, 'max_frame_size': max_size,
                  'wftmax': 0, 'rx_flowcontrol_timeout': int(timeout_s * 1000),
                  'rx_consecutive_frame_timeout': int(timeout_s * 1000),
                  'blocking_send': False, 'logger_name': LOGGER_NAME}
        address = isotp.Address(isotp.AddressingMode.Normal_11bits, txid=self.txid,
                                rxid=self.rxid)
        self._logic = isotp.TransportLayerLogic(self._rxfn, self._txfn, address,
                                                error_handler=self._on_error, params=params)
        self._busy = False
        self._block_size = int(block_size)
        # The reception as can-isotp takes it, frame by frame: (first-frame data bytes,
        # message length) and consecutive frames since its first frame.
        self._rx_message = None
        self._rx_consecutive = 0

    def _rxfn(self, timeout):
        if not self._rx:
            return None
        message = self._rx.popleft()
        data = message.data
        kind = data[0] >> 4 if data else None
        if kind == 1 and len(data) >= 2:
            length = ((data[0] & 0x0F) << 8) | data[1]
            if length == 0 and len(data) >= 6:    # the 32-bit length escape
                self._rx_message = (2, int.from_bytes(data[2:6], 'big'))
            else:
                self._rx_message = (6, length)
            self._rx_consecutive = 0
        elif kind == 2:
            self._rx_consecutive += 1
        return message

    def _sender_waits_for_flow_control(self):
        """Tell whether the sender of a reception that broke at the last frame will wait."""
        if self._rx_message is None or self._block_size <= 0:
            return False
        first, length = self._rx_message
        total = -(-(length - first) // 7)                  # consecutive frames
        block = (self._rx_consecutive - 1) // self._block_size
        return total > (block + 1) * self._block_size

    def _txfn(self, message):
        self._send(message.arbitration_id, bytes(message.data))

    def _on_error(self, error):
        cause = next((c for t, c in _CAUSE_OF_ERROR.items() if isinstance(error, t)),
                     TransferCause.FRAMING)
        self.errors[cause] += 1
        self._events.append(cause)
        if cause is TransferCause.SEQUENCE and self._sender_waits_for_flow_control():
            self._send(self.txid, ABORT_FLOW_CONTROL)
            self.aborts_sent += 1

    def feed(self, arbitration_id, data):
        """Queue a received frame (call :meth:`process` to act on it); others ignored."""
        if arbitration_id == self.rxid:
            self._rx.append(isotp.CanMessage(arbitration_id=arbitration_id,
                                             dlc=len(data), data=bytes(data)))

    def send(self, payload):
        """Queue a message for sending (sent by :meth:`process`)."""
        self._logic.send(bytes(payload))
        self._busy = True

    def process(self):
        """
        Run the state machines on the frames fed; send what is due.

        Returns
        -------
        list of bytes
            Messages received complete since the last call, oldest first.

        """
        self._logic.process()
        self._busy = self._logic.transmitting() or self._logic.is_rx_active()
        received = []
        while self._logic.available():
            received.append(bytes(self._logic.recv()))
        return received

    def pop_errors(self):
        """Return and forget the errors since the last call (list of TransferCause)."""
        events, self._events = self._events, []
        return events

    @property
    def busy(self):
        """Tell whether a message was being sent or received at the last :meth:`process`."""
        return self._busy

    def abort_send(self):
        """Drop the message being sent and those queued (the receiver gets no more)."""
        self._logic.stop_sending()
        self._logic.clear_tx_queue()

    def reset(self):
        """Drop every partial message in both directions and every queued frame."""
        self._rx.clear()
        self._rx_message = None
        self._logic.reset()
        self._busy = False
