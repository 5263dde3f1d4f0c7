"""
Bus budget: how long a frame occupies a CAN bus, and what the valve's traffic costs.

Wire-level timing of ISO 11898-1 data frames, in bits and seconds:

- :func:`classic_frame_bits` builds the exact bit stream of one classic frame (base or
  extended identifier), computes its CRC-15 and inserts the stuff bits the frame really
  needs (a complementary bit after five equal ones, from the start of frame to the end of
  the CRC sequence). :func:`classic_frame_bits_worst` is the bound for a data length:
  ``47 + 8 n + floor((34 + 8 n - 1) / 4)`` bits for a base frame with its interframe space
  (135 bits for 8 data bytes, 111 without a single stuff bit).
- :func:`fd_frame_time` is the worst-case duration of a CAN FD frame with the bit rate
  switched (BRS) for the data phase: dynamic stuff bits bounded as for classic frames up to
  the end of the data field, the fixed stuff bits of the CRC field (6 with CRC-17, 7 with
  CRC-21), the 4-bit stuff count.

Every frame is counted with its 3-bit interframe space, the least gap before the next
frame can start, so that a sum of frames is a bus time.

The valve's traffic comes from the DBC (``config/poppet_valve.dbc``): its frame lengths and
``GenMsgCycleTime`` attributes give the periodic load (heartbeats every 100 ms, the supply
state every 10 ms, the supply command every 100 ms); one host-loop tick is VALVE_STATE and
VALVE_PRESSURE from the valve and VALVE_COMMAND back (:func:`host_loop_budget`). A
valve-loop trial moves blocks instead: the feedforward, reference and gains down before it,
the full-rate log up after it, in ISO 15765-2 (ISO-TP) segments (:func:`isotp_frames`).

Examples
--------
>>> classic_frame_bits_worst(8)
135
>>> classic_frame_bits(0x181, bytes(8)) <= 135
True
>>> round(fd_frame_time(64, 1_000_000, 5_000_000) * 1e6, 1)   # [us]
169.6

"""

from dataclasses import dataclass
import math

from poppet_valve_ros.can_codec import valve_loop_layout

#: Bit rates of the budget tables [bit/s]: the usual classic CAN rates.
CLASSIC_BITRATES = (125_000, 500_000, 1_000_000)
#: Data-phase bit rate of CAN FD assumed with a 1 Mbit/s arbitration phase [bit/s].
FD_DATA_BITRATE = 5_000_000
#: Payload sizes a CAN FD frame can carry [byte] (DLC 0..15).
FD_PAYLOAD_SIZES = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
#: Interframe space counted after every frame [bit].
INTERFRAME_BITS = 3
#: Generator polynomial of the classic CAN CRC-15 (x^15 + x^14 + x^10 + x^8 + x^7 + x^4
#: + x^3 + 1), without its x^15 term.
CRC15_POLY = 0x4599
#: Bytes an ISO-TP first frame carries (12-bit length), and a consecutive frame, in 8-byte
#: classic frames with normal addressing.
ISOTP_FIRST_FRAME_DATA = 6
ISOTP_CONSECUTIVE_DATA = 7
#: Largest message length of a 12-bit ISO-TP first frame [byte]; longer ones use the
#: 32-bit escape form, whose first frame carries 2 bytes.
ISOTP_SHORT_LIMIT = 4095
ISOTP_ESCAPED_FIRST_FRAME_DATA = 2


def crc15(bits):
    """
    Return the CRC-15 of CAN over a bit sequence (ISO 11898-1).

    Parameters
    ----------
    bits : iterable of int
        Bits 0/1, first transmitted first (start of frame to the end of the data field).

    Returns
    -------
    int within [0, 0x7FFF]
        The CRC sequence, most significant bit transmitted first.

    """
    crc = 0
    for bit in bits:
        feedback = ((crc >> 14) & 1) ^ bit
        crc = (crc << 1) & 0x7FFF
        if feedback:
            crc ^= CRC15_POLY
    return crc


def _int_bits(value, width):
    return [(value >> shift) & 1 for shift in range(width - 1, -1, -1)]


def stuff_bit_count(bits):
    """
    Return how many stuff bits a transmitter inserts into a bit sequence.

    After five consecutive bits of equal value a bit of the opposite value is inserted;
    it counts as the first bit of the next run (ISO 11898-1 bit stuffing).

    Parameters
    ----------
    bits : sequence of int
        Unstuffed bits 0/1 of the stuffed region.

    Returns
    -------
    int
        Number of stuff bits.

    """
    count = 0
    run_value, run_length = None, 0
    for bit in bits:
        if bit == run_value:
            run_length += 1
        else:
            run_value, run_length = bit, 1
        if run_length == 5:
            count += 1
            run_value, run_length = 1 - bit, 1   # the stuff bit starts the next run
    return count


def _check_classic(arbitration_id, data, extended):
    if len(data) > 8:
        raise ValueError('a classic CAN frame carries at most 8 data bytes, got %d'
                         % len(data))
    limit = 1 << (29 if extended else 11)
    if not 0 <= arbitration_id < limit:
        raise ValueError('identifier 0x%X does not fit %s bits'
                         % (arbitration_id, 29 if extended else 11))


def classic_frame_bits(arbitration_id, data, extended=False):
    """
    Return the exact length of a classic CAN data frame on the wire [bit].

    The frame's bits are built (start of frame, identifier, RTR, IDE, reserved bits, DLC,
    data), its CRC-15 computed and the stuff bits of that stream counted; the fixed-form
    tail (CRC delimiter, ACK slot and delimiter, 7-bit end of frame) and the 3-bit
    interframe space are added.

    Parameters
    ----------
    arbitration_id : int
        Identifier (11 bits, or 29 with `extended`).
    data : bytes
        Data field, 0..8 bytes.
    extended : bool, optional
        Extended (29-bit) identifier format.

    Returns
    -------
    int
        Bits from the start of frame to the end of the interframe space.

    Raises
    ------
    ValueError
        If the identifier does not fit or the data are longer than 8 bytes.

    """
    data = bytes(data)
    _check_classic(arbitration_id, data, extended)
    if extended:
        bits = ([0] + _int_bits(arbitration_id >> 18, 11) + [1, 1]
                + _int_bits(arbitration_id & 0x3FFFF, 18) + [0, 0, 0])
    else:
        bits = [0] + _int_bits(arbitration_id, 11) + [0, 0, 0]
    bits += _int_bits(len(data), 4)
    for byte in data:
        bits += _int_bits(byte, 8)
    bits += _int_bits(crc15(bits), 15)
    return len(bits) + stuff_bit_count(bits) + 10 + INTERFRAME_BITS


def classic_frame_bits_worst(length, extended=False):
    """
    Return the longest a classic data frame of `length` data bytes can be [bit].

    Parameters
    ----------
    length : int
        Data bytes, 0..8.
    extended : bool, optional
        Extended (29-bit) identifier format.

    Returns
    -------
    int
        ``47 + 8 n + floor((34 + 8 n - 1) / 4)`` for a base frame, ``67 + 8 n +
        floor((54 + 8 n - 1) / 4)`` for an extended one (interframe space included).

    """
    if not 0 <= length <= 8:
        raise ValueError('a classic CAN frame carries 0..8 data bytes, got %r' % (length,))
    stuffed = (54 if extended else 34) + 8 * length
    return stuffed + 10 + INTERFRAME_BITS + (stuffed - 1) // 4


def fd_payload_size(length):
    """
    Return the payload a CAN FD frame must carry for `length` bytes of data [byte].

    Parameters
    ----------
    length : int
        Data bytes, 0..64.

    Returns
    -------
    int
        The smallest size of :data:`FD_PAYLOAD_SIZES` not below `length` (the rest is
        padding).

    """
    for size in FD_PAYLOAD_SIZES:
        if size >= length:
            return size
    raise ValueError('a CAN FD frame carries at most 64 data bytes, got %r' % (length,))


def fd_frame_time(length, nominal_bitrate, data_bitrate, extended=False):
    """
    Return the worst-case duration of a CAN FD data frame with bit-rate switching [s].

    Arbitration phase (start of frame to BRS) and the tail (CRC delimiter to the end of
    the interframe space) at `nominal_bitrate`; ESI, DLC, data, stuff count and CRC at
    `data_bitrate`. Dynamic stuff bits are bounded by ``floor((L - 1) / 4)`` over the L
    bits up to the end of the data field, those of the arbitration phase counted at the
    nominal rate.

    Parameters
    ----------
    length : int
        Data bytes, 0..64 (padded to the next FD size).
    nominal_bitrate, data_bitrate : float
        Bit rates of the two phases [bit/s].
    extended : bool, optional
        Extended (29-bit) identifier format.

    Returns
    -------
    float
        Duration [s].

    """
    if not nominal_bitrate > 0 or not data_bitrate > 0:
        raise ValueError('bit rates must be > 0 bit/s')
    size = fd_payload_size(length)
    arbitration = 36 if extended else 17           # SOF .. BRS
    data_phase = 1 + 4 + 8 * size                  # ESI, DLC, data
    crc_bits = 17 if size <= 16 else 21
    fixed_stuff = 6 if size <= 16 else 7
    data_phase += 4 + crc_bits + fixed_stuff       # stuff count (with parity), CRC
    stuff_total = (arbitration + 1 + 4 + 8 * size - 1) // 4
    stuff_arbitration = (arbitration - 1) // 4
    tail = 1 + 1 + 1 + 7 + INTERFRAME_BITS
    nominal_bits = arbitration + stuff_arbitration + tail
    data_bits = data_phase + stuff_total - stuff_arbitration
    return nominal_bits / nominal_bitrate + data_bits / data_bitrate


def isotp_frames(length, block_size=0):
    """
    Return the frames of one ISO-TP message in 8-byte classic frames.

    Parameters
    ----------
    length : int
        Message length [byte], > 0.
    block_size : int, optional
        The receiver's block size BS: a flow-control frame after every BS consecutive
        frames (0: one flow control after the first frame only).

    Returns
    -------
    tuple of int
        ``(data_frames, flow_control_frames)``: single, first and consecutive frames of
        the sender, flow-control frames of the receiver. All are 8-byte frames (padded).

    """
    if length <= 0:
        raise ValueError('an ISO-TP message has at least one byte, got %r' % (length,))
    if block_size < 0:
        raise ValueError('block_size must be >= 0, got %r' % (block_size,))
    if length <= ISOTP_CONSECUTIVE_DATA:
        return 1, 0
    first = (ISOTP_FIRST_FRAME_DATA if length <= ISOTP_SHORT_LIMIT
             else ISOTP_ESCAPED_FIRST_FRAME_DATA)
    consecutive = math.ceil((length - first) / ISOTP_CONSECUTIVE_DATA)
    flow = 1 if block_size == 0 else 1 + (consecutive - 1) // block_size
    return 1 + consecutive, flow


@dataclass(frozen=True)
class Transfer:
    """
    One block transfer of a valve-loop trial over classic CAN with ISO-TP.

    Attributes
    ----------
    name : str
        What is moved.
    length : int
        Message length [byte].
    frames : int
        Frames on the bus, flow control included.
    bits : int
        Bus bits, worst case (8-byte frames with full stuffing) [bit].

    """

    name: str
    length: int
    frames: int
    bits: int

    def seconds(self, bitrate):
        """Return the bus time of the transfer at `bitrate` [bit/s] -> [s]."""
        return self.bits / float(bitrate)


def isotp_transfer(name, length, block_size=0):
    """
    Return the worst-case bus cost of one ISO-TP message (classic frames, 11-bit ids).

    Parameters
    ----------
    name : str
        What is moved.
    length : int
        Message length [byte].
    block_size : int, optional
        Receiver block size, as for :func:`isotp_frames`.

    Returns
    -------
    Transfer
        Frames and worst-case bits.

    """
    data_frames, flow_frames = isotp_frames(length, block_size)
    frames = data_frames + flow_frames
    return Transfer(name, int(length), frames, frames * classic_frame_bits_worst(8))


def valve_loop_transfers(samples, block_size=valve_loop_layout.BLOCK_SIZE, optional=False):
    """
    Return the two block transfers of one valve-loop trial (ISO-TP over classic CAN).

    Parameters
    ----------
    samples : int
        Samples of the trial (3,200 for the paper's 0.2 s at 16 kHz).
    block_size : int, optional
        Receiver block size, as for :func:`isotp_frames` (default: the valve-loop link's).
    optional : bool, optional
        With every optional channel (a mass-flow profile's trial: the program's air-force
        terms, the log's mass flow); default: none (the paper's trial).

    Returns
    -------
    tuple of Transfer
        ``(download, upload)``: the trial program before the trial (header with gains,
        reference and feedforward, and the optional channels), the log after it (its
        segments, each an ISO-TP message); sizes from
        :mod:`~poppet_valve_ros.can_codec.valve_loop_layout`.

    """
    if samples < 1:
        raise ValueError('a trial has at least one sample, got %r' % (samples,))
    layout = valve_loop_layout
    down = layout.PROGRAM_OPTIONAL if optional else ()
    up = layout.LOG_OPTIONAL if optional else ()
    return (_segmented('download: program (gains, %s)' % ', '.join(
                           name.replace('_', ' ') for name in layout.PROGRAM_CHANNELS + down),
                       layout.program_size(samples, len(down)), block_size),
            _segmented('upload: log of %d channels' % (len(layout.LOG_CHANNELS) + len(up)),
                       layout.log_size(samples, len(up)), block_size))


def _segmented(name, size, block_size):
    """Return the transfer of a block of ``size`` bytes in segments, one message each."""
    parts = [isotp_transfer(name, length, block_size)
             for length in valve_loop_layout.segment_sizes(size)]
    return Transfer('%s, %d segments' % (name, len(parts)), sum(p.length for p in parts),
                    sum(p.frames for p in parts), sum(p.bits for p in parts))


@dataclass(frozen=True)
class TrafficItem:
    """
    One frame of the valve's traffic.

    Attributes
    ----------
    name : str
        DBC message name.
    length : int
        Data length [byte].
    period_s : float or None
        Cycle time of a periodic frame [s]; ``None`` for a frame sent once per host-loop
        tick.
    per_valve : bool
        ``True`` if every valve sends one (or is sent one).
    per_bus : int
        How many are sent besides the valves' (the regulator's heartbeat, the supply
        frames).

    """

    name: str
    length: int
    period_s: object
    per_valve: bool
    per_bus: int

    def count(self, valves):
        """Return how many such frames `valves` valves and the rest of the bus send."""
        return (valves if self.per_valve else 0) + self.per_bus


#: Frames of one host-loop tick of one valve (the DBC's event-driven, per-tick frames).
TICK_FRAMES = ('VALVE_STATE', 'VALVE_PRESSURE', 'VALVE_COMMAND')


def valve_traffic(definition=None):
    """
    Return the valve's traffic read from the DBC.

    Parameters
    ----------
    definition : ProtocolDefinition, optional
        Loaded DBC (:func:`poppet_valve_ros.can_codec.dbc.load_definition`); ``None``
        loads the default DBC.

    Returns
    -------
    list of TrafficItem
        The per-tick frames of :data:`TICK_FRAMES` and every frame with a cycle time
        (``GenMsgCycleTime``), each counted by its senders: one per valve for a ``VALVE``
        sender, one per bus for the ``REGULATOR`` and the ``HOST`` (the supply frames).

    """
    from poppet_valve_ros.can_codec.dbc import default_dbc_path
    from poppet_valve_ros.can_codec.dbc import load_definition
    if definition is None:
        definition = load_definition(str(default_dbc_path()))
    items = []
    for message in sorted(definition.database.messages, key=lambda m: m.frame_id):
        senders = set(message.senders)
        if message.name in TICK_FRAMES:
            items.append(TrafficItem(message.name, message.length, None, True, 0))
        elif message.cycle_time:
            items.append(TrafficItem(message.name, message.length,
                                     message.cycle_time / 1000.0, 'VALVE' in senders,
                                     len(senders - {'VALVE'})))
    return items


#: Data-phase bit rate assumed for CAN FD at each arbitration bit rate [bit/s]: the
#: common pairings (a data phase 4 to 8 times faster).
FD_DATA_BITRATES = {125_000: 1_000_000, 500_000: 2_000_000, 1_000_000: 5_000_000}


def frame_time(length, bitrate, fd=False):
    """
    Return the worst-case bus time of one data frame with an 11-bit identifier [s].

    Parameters
    ----------
    length : int
        Data bytes.
    bitrate : float
        (Arbitration) bit rate [bit/s].
    fd : bool, optional
        A CAN FD frame with bit-rate switching, its data phase at
        :data:`FD_DATA_BITRATES` of `bitrate` (4x `bitrate` for a rate not listed).

    Returns
    -------
    float
        Duration [s], interframe space included.

    """
    if fd:
        return fd_frame_time(length, bitrate, FD_DATA_BITRATES.get(bitrate, 4 * bitrate))
    return classic_frame_bits_worst(length) / float(bitrate)


@dataclass(frozen=True)
class HostLoopBudget:
    """
    Bus budget of the host loop for some valves at one bit rate.

    Attributes
    ----------
    valves : int
        Valves on the bus.
    bitrate : float
        (Arbitration) bit rate [bit/s].
    fd : bool
        CAN FD frames with bit-rate switching, else classic frames.
    tick_time_s : float
        Worst-case bus time of one tick of all valves [s]: also the least delay the bus
        adds to one host-loop round trip when all valves tick together.
    periodic_load : float
        Share of the bus the periodic frames take, worst case (1.0 = full).
    max_rate_hz : float
        Highest host-loop rate the bus can carry at 100 % load [Hz].

    """

    valves: int
    bitrate: float
    fd: bool
    tick_time_s: float
    periodic_load: float
    max_rate_hz: float

    def load(self, rate_hz):
        """Return the bus load at a host-loop rate `rate_hz` [Hz] (1.0 = full)."""
        return self.tick_time_s * rate_hz + self.periodic_load


def host_loop_budget(valves, bitrate, fd=False, traffic=None):
    """
    Return the worst-case bus budget of the host loop (eq. (8) closed through the bus).

    Parameters
    ----------
    valves : int
        Valves on the bus, >= 1, each with its own loop at the same rate.
    bitrate : float
        (Arbitration) bit rate [bit/s].
    fd : bool, optional
        The same frames sent as CAN FD frames with bit-rate switching.
    traffic : list of TrafficItem, optional
        The traffic; ``None`` reads it from the default DBC (:func:`valve_traffic`).

    Returns
    -------
    HostLoopBudget
        Bus time of one tick, periodic load and the highest rate.

    """
    if valves < 1:
        raise ValueError('at least one valve, got %r' % (valves,))
    if not bitrate > 0:
        raise ValueError('bitrate must be > 0 bit/s, got %r' % (bitrate,))
    traffic = valve_traffic() if traffic is None else traffic
    tick = 0.0
    periodic = 0.0
    for item in traffic:
        seconds = item.count(valves) * frame_time(item.length, bitrate, fd)
        if item.period_s is None:
            tick += seconds
        else:
            periodic += seconds / item.period_s
    max_rate = (1.0 - periodic) / tick if periodic < 1.0 else 0.0
    return HostLoopBudget(int(valves), float(bitrate), bool(fd), tick, periodic, max_rate)


def phase_lag_deg(delay_s, frequency_hz):
    """
    Return the phase a pure delay costs at a frequency [deg]: ``360 f T``.

    Parameters
    ----------
    delay_s : float
        Delay [s].
    frequency_hz : float
        Frequency, e.g. the loop's gain crossover [Hz].

    Returns
    -------
    float
        Phase lag [deg].

    """
    return 360.0 * frequency_hz * delay_s
