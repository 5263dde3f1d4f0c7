"""
Wire layout of the valve-loop block transfers (ISO-TP messages on two identifiers per node).

The identifiers, the header structs, the CRC and the sizes; the encoders and decoders are
:mod:`poppet_valve_ros.valve_loop.blocks` (numpy), the frame counts and bus time
:mod:`~poppet_valve_ros.can_codec.bus_budget` (from these sizes). Standard library only.
"""

import struct

#: Version of the block layout (first-but-one byte of every block and control message).
#: Version 2: program and log travel in checked segments, each sent again on its own.
VERSION = 2
#: Base identifiers of the ISO-TP pair (plus node id): host to valve, valve to host. The
#: CANopen SDO identifiers (this protocol runs no SDO), so the pair sits in the free
#: 0x580/0x600 rows of the CANopen-style identifier plan.
HOST_TO_VALVE_BASE = 0x600
VALVE_TO_HOST_BASE = 0x580
#: Largest int16 sample magnitude.
RAW_MAX = 32767
#: Bytes of the CRC-32 after each block.
CRC_BYTES = 4
#: Bytes of one sample of one channel.
SAMPLE_BYTES = 2
#: Most samples of a trial (16-bit count).
MAX_SAMPLES = 0xFFFF
#: ISO-TP block size each end grants: a flow control frame every this many consecutive
#: frames (a sender bursts at most this many at a receiver).
BLOCK_SIZE = 16

#: Program header: kind, version, program_id, boot_id, flags, samples,
#: telemetry_decimation, then float32 sample_rate_hz, kp, ki, kd, td, current_limit_a,
#: dither_amplitude_a, dither_frequency_hz, dp_init_pa, reference scale [m], feedforward
#: scale [A].
PROGRAM_HEADER = struct.Struct('<BBHBBHH11f')
#: Log header: kind, version, program_id, boot_id, faults (bits of
#: :class:`~poppet_valve_ros.valve_loop.blocks.LogFault`), samples, trial counter of the
#: valve, then float32 sample_rate_hz, dp_init_pa and the scales of reference [m], position
#: [m], feedforward [A], current [A] and upstream pressure [Pa].
LOG_HEADER = struct.Struct('<BBHBBHH7f')
#: Segment header (a program's host to valve, a log's valve to host): kind, version,
#: program_id, boot_id, index, count; then up to :data:`SEGMENT_BYTES` bytes of the block,
#: then a CRC-32 of all before.
SEGMENT_HEADER = struct.Struct('<BBHBHH')
#: Bytes of a block each segment carries (the last one: the rest). A lost frame costs one
#: segment of 149 ISO-TP frames, not the block (the paper's log is 4,600 frames).
SEGMENT_BYTES = 1024
#: UPLOAD's argument asking for every segment (any other: the segment of that index).
ALL_SEGMENTS = 0xFFFF
#: Control message (host to valve, single frame): kind, version, program_id, boot_id,
#: argument (ticks of a RUN).
CONTROL = struct.Struct('<BBHBH')
#: Status message (valve to host, single frame): kind, version, program_id, code, detail.
STATUS = struct.Struct('<BBHBH')
#: Unit of the ``dP_init`` a HELD status carries in its 16-bit detail [Pa] (up to 524 kPa).
DP_UNIT_PA = 8.0
#: Channels of a program and of a log, in block order.
PROGRAM_CHANNELS = ('reference', 'feedforward')
LOG_CHANNELS = ('reference', 'position', 'feedforward', 'current', 'upstream_pressure')


def transfer_ids(node_id):
    """
    Return the ISO-TP identifiers of a valve: ``(host_to_valve, valve_to_host)``.

    Parameters
    ----------
    node_id : int within [1, 127]
        Node id of the valve.

    """
    if not 1 <= int(node_id) <= 0x7F:
        raise ValueError('node id must be within [1, 127], got %r' % (node_id,))
    return HOST_TO_VALVE_BASE + int(node_id), VALVE_TO_HOST_BASE + int(node_id)


def program_size(samples):
    """Return the bytes of a trial program of ``samples`` samples (header, 2 channels, CRC)."""
    return PROGRAM_HEADER.size + len(PROGRAM_CHANNELS) * SAMPLE_BYTES * samples + CRC_BYTES


def log_size(samples):
    """Return the bytes of a trial log of ``samples`` samples (header, 5 channels, CRC)."""
    return LOG_HEADER.size + len(LOG_CHANNELS) * SAMPLE_BYTES * samples + CRC_BYTES


def segment_sizes(size):
    """Return the bytes of each segment message of a block of ``size`` bytes."""
    overhead = SEGMENT_HEADER.size + CRC_BYTES
    return [overhead + min(SEGMENT_BYTES, size - start)
            for start in range(0, size, SEGMENT_BYTES)]
