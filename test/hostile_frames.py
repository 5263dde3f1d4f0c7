"""
Hostile CAN traffic for reliability case 1 (doc/reliability.md), and the wire time it takes.

:func:`hostile_messages` builds a seeded list of ``can.Message``: random identifiers
(11-bit, extended, and values no real bus carries), random lengths (0..8, and the 9..64
byte payloads that python-can lets one build for a classic frame), random payloads,
mangled and resized valid frames, remote and error frames. :func:`send_paced` sends them no
faster than a classic CAN bus at 1 Mbit/s could carry them, and :func:`emulator_bucket` and
:func:`bridge_bucket` say, independently of the code under test, where each receiver must
count each frame: every receiver's counters by cause must add up to the frames sent.

Wire time. A classic data or remote frame with an 11-bit identifier takes
SOF 1 + identifier 11 + RTR 1 + IDE 1 + r0 1 + DLC 4 + 8 per data byte + CRC 15 + CRC
delimiter 1 + ACK slot 1 + ACK delimiter 1 + EOF 7 + intermission 3 = 47 + 8 n bits; with a
29-bit identifier (SRR 1 and 18 more identifier bits, r1) 67 + 8 n bits; an error frame at
least 6 flag + 8 delimiter + 3 intermission = 17 bits. Stuff bits (up to one per 4 bits of
SOF..CRC) are left out: they only lengthen a frame, so pacing to the unstuffed length is
the fastest any bus at that bit rate can deliver (for empty frames 1e6 / 47 = 21,277
frames/s, for 8-byte frames 9,009 frames/s). A classic frame never carries more than 8
bytes, so longer python-can payloads are timed as 8 bytes.
"""

import time

import can
from poppet_valve_ros.can_codec import e2e_crc
from poppet_valve_ros.can_codec import ErrorCode
from poppet_valve_ros.can_codec import FirmwareState
from poppet_valve_ros.can_codec import ValveMode
from poppet_valve_ros.can_codec import valve_loop_layout
from poppet_valve_ros.can_codec import ValveProtocol

#: Bit rate the floods are paced to [bit/s] (classic CAN, the valve bus).
BITRATE = 1_000_000
#: Unstuffed bits of a classic frame without data, 11-bit identifier, intermission included.
BASE_FRAME_BITS = 47
#: The same with a 29-bit identifier.
EXTENDED_FRAME_BITS = 67
#: Shortest error frame: flag, delimiter, intermission.
ERROR_FRAME_BITS = 17
#: Longest data field of a classic frame [bytes].
CLASSIC_MAX_DATA = 8
#: Valve and regulator node ids the emulator and the bridge under test serve.
VALVE_NODE = 1
SUPPLY_NODE = 15
#: Kinds of hostile frame and their weights in :func:`hostile_messages`.
KINDS = (('any_id', 4), ('served_id_any_length', 3), ('served_id_right_length', 4),
         ('mangled_valid', 3), ('resized_valid', 2), ('remote', 1), ('error', 1),
         ('extended', 1), ('odd_id', 1))
#: Bus-off bit of an error frame's error class (linux/can/error.h).
CAN_ERR_BUSOFF = 0x040
#: Payload lengths python-can accepts for a frame built without checks, beyond 0..8.
ODD_LENGTHS = (9, 12, 15, 16, 20, 32, 48, 64)


def wire_bits(message):
    """Return the unstuffed bits a frame takes on a classic CAN bus (module docstring)."""
    if message.is_error_frame:
        return ERROR_FRAME_BITS
    data_bytes = 0 if message.is_remote_frame else min(len(message.data), CLASSIC_MAX_DATA)
    base = EXTENDED_FRAME_BITS if message.is_extended_id else BASE_FRAME_BITS
    return base + 8 * data_bytes


def max_frame_rate(data_bytes, extended=False):
    """Return the most frames per second of one length a classic bus carries [1/s]."""
    base = EXTENDED_FRAME_BITS if extended else BASE_FRAME_BITS
    return BITRATE / (base + 8 * data_bytes)


def valid_frames(rng, count, protocol=None):
    """
    Return ``count`` (arbitration id, data) of valid frames of every stream, in turn.

    Values are random within their ranges; E2E counters roll as a sender's would.
    """
    peer = protocol if protocol is not None else ValveProtocol(VALVE_NODE,
                                                               supply_node_id=SUPPLY_NODE)
    makers = (
        lambda: peer.encode_state(rng.uniform(0.0, 5e-3), rng.uniform(-3.0, 3.0),
                                  rng.randrange(65536), enabled=rng.random() < 0.5),
        lambda: peer.encode_pressure(rng.uniform(0.0, 1.6e6), rng.randrange(65536)),
        lambda: peer.encode_command(rng.uniform(-3.0, 3.0), rng.choice(list(ValveMode)),
                                    rng.randrange(65536)),
        lambda: peer.encode_heartbeat(rng.choice(list(FirmwareState)), rng.randrange(256)),
        lambda: peer.encode_heartbeat(FirmwareState.READY, rng.randrange(256),
                                      node_id=SUPPLY_NODE),
        lambda: peer.encode_emcy(rng.choice(list(ErrorCode)), rng.randrange(256),
                                 rng.randrange(65536)),
        lambda: peer.encode_supply_command(rng.uniform(0.0, 1.6e6)),
        lambda: peer.encode_supply_state(rng.uniform(0.0, 1.6e6), rng.uniform(0.0, 1.6e6)),
    )
    return [makers[index % len(makers)]() for index in range(count)]


def hostile_messages(rng, count, targets=None, bus_off=True):
    """
    Return ``count`` hostile ``can.Message`` objects drawn with ``rng`` (a random.Random).

    The kinds and their weights are :data:`KINDS`. The kinds aimed at served ids hit
    ``targets`` (default: every id of the valve node 1 and the regulator node 15, received
    or sent), and mangle valid frames of those ids. Error frames carry random SocketCAN
    error-class bits (``linux/can/error.h``) and details; ``bus_off=False`` clears the
    bus-off bit, which makes a bridge node reopen its bus after a while (and drop what the
    old one had queued: the bus-outage tests' subject, not this one's).
    """
    protocol = ValveProtocol(VALVE_NODE, supply_node_id=SUPPLY_NODE)
    lengths = {protocol.arbitration_id(name, node):
               protocol.database.get_message_by_name(name).length
               for name, node in protocol.streams}
    served = sorted(lengths) if targets is None else sorted(targets)
    valid = [frame for frame in valid_frames(rng, 800) if frame[0] in served]
    kinds = [kind for kind, weight in KINDS for _ in range(weight)]
    messages = []
    for _ in range(count):
        kind = rng.choice(kinds)
        fields = {'is_extended_id': False}
        if kind == 'any_id':
            fields.update(arbitration_id=rng.randrange(0x800),
                          data=rng.randbytes(rng.randint(0, 8)))
        elif kind == 'served_id_any_length':
            length = rng.choice(list(range(9)) + list(ODD_LENGTHS))
            fields.update(arbitration_id=rng.choice(served), data=rng.randbytes(length),
                          is_fd=length > 8 and rng.random() < 0.5)
        elif kind == 'served_id_right_length':
            arbitration_id = rng.choice(served)
            fields.update(arbitration_id=arbitration_id,
                          data=rng.randbytes(lengths[arbitration_id]))
        elif kind == 'mangled_valid':
            arbitration_id, data = rng.choice(valid)
            data = bytearray(data)
            for index in rng.sample(range(len(data)), rng.randint(1, 3)):
                data[index] ^= rng.randrange(1, 256)
            fields.update(arbitration_id=arbitration_id, data=bytes(data))
        elif kind == 'resized_valid':
            arbitration_id, data = rng.choice(valid)
            if rng.random() < 0.5:
                data = data[:rng.randrange(len(data))]
            else:
                data = data + rng.randbytes(rng.randint(1, 8))
            fields.update(arbitration_id=arbitration_id, data=data)
        elif kind == 'remote':
            arbitration_id = rng.choice(served) if rng.random() < 0.7 else rng.randrange(0x800)
            fields.update(arbitration_id=arbitration_id, is_remote_frame=True,
                          dlc=rng.choice((0, 5, 7, 8, 15)))
        elif kind == 'error':
            classes = rng.choice((0, rng.randrange(0x400)))
            fields.update(arbitration_id=classes if bus_off else classes & ~CAN_ERR_BUSOFF,
                          is_error_frame=True, data=rng.randbytes(rng.choice((0, 8))))
        elif kind == 'extended':
            arbitration_id = rng.choice(served) if rng.random() < 0.5 \
                else rng.randrange(1 << 29)
            fields.update(arbitration_id=arbitration_id, is_extended_id=True,
                          data=rng.randbytes(rng.randint(0, 8)))
        else:  # identifiers no bus carries: beyond 11 bits without the extended flag
            arbitration_id = rng.choice((0x800, 0x801, 0x88F, 0xFFFF, (1 << 29) + 1))
            fields.update(arbitration_id=arbitration_id, data=rng.randbytes(rng.randint(0, 8)))
        message = can.Message(check=False, **fields)
        if kind != 'remote' and rng.random() < 0.05:
            message.dlc = rng.randrange(16)      # a DLC that disagrees with the payload
        messages.append(message)
    return messages


def send_paced(bus, messages, bitrate=BITRATE, burst_s=1e-3):
    """
    Send messages no faster than the wire carries them; return (wire time, elapsed) [s].

    Frame k leaves no earlier than the summed wire time of frames 0..k-1 after the start;
    when ahead of that schedule by more than ``burst_s`` the sender sleeps (releasing the
    GIL to the receivers), so the average rate is the wire's and bursts last at most
    ``burst_s`` of wire time. When Python is slower than the wire it sends as fast as it
    can; compare the two times returned.
    """
    start = time.perf_counter()
    wire_s = 0.0
    for message in messages:
        ahead = start + wire_s - time.perf_counter()
        if ahead > burst_s:
            time.sleep(ahead)
        bus.send(message)
        wire_s += wire_bits(message) / bitrate
    return wire_s, time.perf_counter() - start


def _crc_ok(protocol, message_name, node_id, data):
    return e2e_crc(protocol.data_id(message_name, node_id), data) == data[0]


def _stream_of(protocol, arbitration_id):
    for name, node in protocol.streams:
        if protocol.arbitration_id(name, node) == arbitration_id:
            return name, node
    return None


def _other_node(protocol, message):
    """
    Tell whether a frame is one of another node.

    A DBC message, or a valve-loop transfer frame (ISO-TP identifiers, doc/protocol.md), at
    a node id of the DBC's range not served.
    """
    if message.is_extended_id:
        return False
    low, high = protocol.node_id_range
    served = {node for _, node in protocol.streams}
    if any(message.arbitration_id in valve_loop_layout.transfer_ids(node)
           for node in range(low, high + 1) if node not in served):
        return True
    return any(message.arbitration_id - m.frame_id in range(low, high + 1)
               for m in protocol.database.messages)


def emulator_bucket(message, protocol):
    """
    Return where the emulator (valve node 1, regulator 15) must count a received frame.

    From its documented receive rules: ``error_frame``; ``ignored`` (extended, a node id it
    does not serve, an id it sends, its valve-loop transfer answers among them);
    ``transfer`` (a data frame at its valve-loop transfer identifier: to the ISO-TP link);
    ``rx_unknown_id``; ``rx_decode_error`` (remote frame at a command or transfer id);
    ``rx_wrong_length``; ``rx_bad_crc``; otherwise ``crc_ok`` (then judged by the E2E
    counter, the ranges and the tick: ``rx_resync``, ``rx_repeated``, ``rx_wrong_sequence``,
    ``rx_out_of_range``, ``rx_stale`` or valid).
    """
    if message.is_error_frame:
        return 'error_frame'
    arbitration_id = message.arbitration_id
    received = {protocol.arbitration_id('VALVE_COMMAND'): ('VALVE_COMMAND', VALVE_NODE),
                protocol.arbitration_id('SUPPLY_COMMAND', SUPPLY_NODE):
                    ('SUPPLY_COMMAND', SUPPLY_NODE)}
    transfer_in, transfer_out = valve_loop_layout.transfer_ids(VALVE_NODE)
    sent = {protocol.arbitration_id(name, node) for name, node in protocol.streams} \
        - set(received) | {transfer_out}
    if message.is_extended_id or arbitration_id & 0x7F not in (VALVE_NODE, SUPPLY_NODE) \
            or arbitration_id in sent:
        return 'ignored'
    if arbitration_id == transfer_in:
        return 'rx_decode_error' if message.is_remote_frame else 'transfer'
    if arbitration_id not in received:
        return 'rx_unknown_id'
    if message.is_remote_frame:
        return 'rx_decode_error'
    name, node = received[arbitration_id]
    if len(message.data) != protocol.database.get_message_by_name(name).length:
        return 'rx_wrong_length'
    return 'crc_ok' if _crc_ok(protocol, name, node, bytes(message.data)) else 'rx_bad_crc'


def bridge_bucket(message, protocol):
    """
    Return where ``BridgeCore.on_frame`` must count a received frame.

    From its documented causes: ``error_frame``; ``remote_frame``; ``other_node`` (a DBC
    frame of another node id); ``unknown_id`` (extended, or no DBC frame); ``wrong_length``;
    ``bad_crc``; otherwise
    ``crc_ok`` (then ``initial``, ``sync``, ``repeated``, ``wrong_sequence``,
    ``out_of_range``, ``decode_error``, ``not_newer``, or accepted as valid).
    """
    if message.is_error_frame:
        return 'error_frame'
    if message.is_remote_frame:
        return 'remote_frame'
    stream = None if message.is_extended_id else _stream_of(protocol, message.arbitration_id)
    if stream is None:
        return 'other_node' if _other_node(protocol, message) else 'unknown_id'
    if len(message.data) != protocol.database.get_message_by_name(stream[0]).length:
        return 'wrong_length'
    return 'crc_ok' if _crc_ok(protocol, stream[0], stream[1], bytes(message.data)) \
        else 'bad_crc'


def tally(buckets):
    """Count a list of bucket names (dict of name to count, sorted)."""
    counts = {}
    for bucket in buckets:
        counts[bucket] = counts.get(bucket, 0) + 1
    return dict(sorted(counts.items()))
