"""
Wire layout of the valve-loop block transfers (ISO-TP messages on two identifiers per node).

The identifiers, the header structs, the CRC and the sizes; the encoders and decoders are
:mod:`poppet_valve_ros.valve_loop.blocks` (numpy), the frame counts and bus time
:mod:`~poppet_valve_ros.can_codec.bus_budget` (from these sizes). Standard library only.
"""

import struct

#: Version of the block layout (first-but-one byte of every block and control message).
#: Version 2: program and log travel in checked segments, each sent again on its own.
#: Version 3: optional channels (a program's air-force terms, a log's mass flow), named by
#: the header's flags, each with its scale in the header.
VERSION = 3
#: Base identifiers of the ISO-TP pair (plus node id): host to valve, valve to host. The
#: CANopen SDO identifiers (this protocol runs no SDO), so the pair sits in the free
#: 0x580/0x600 rows of the CANopen-style identifier plan.
HOST_TO_VALVE_BASE = 0x600
VALVE_TO_HOST_BASE = 0x580
#: Largest int16 sample magnitude.
RAW_MAX = 32767
#: The int16 sample that marks "no value" (a sample of the log's mass-flow channel where no
#: reading of the flow sensor arrived): outside ``[-RAW_MAX, RAW_MAX]``.
RAW_NONE = -32768
#: Bytes of the CRC-32 after each block.
CRC_BYTES = 4
#: Bytes of one sample of one channel.
SAMPLE_BYTES = 2
#: Most samples of a trial (16-bit count).
MAX_SAMPLES = 0xFFFF
#: ISO-TP block size each end grants: a flow control frame every this many consecutive
#: frames (a sender bursts at most this many at a receiver).
BLOCK_SIZE = 16

#: Program header: kind, version, program_id, boot_id, flags (bit ``i``: optional channel
#: ``i`` of :data:`PROGRAM_OPTIONAL` follows; :data:`LOG_MASS_FLOW`, :data:`FOLLOW_FRICTION`),
#: samples,
#: telemetry_decimation, then float32 sample_rate_hz, kp, ki, kd, td, current_limit_a,
#: dither_amplitude_a, dither_frequency_hz, dp_init_pa, and the scales of reference [m],
#: feedforward [A], stiffness [A/m] and pressure gain [A/Pa] (0 for a channel left out).
PROGRAM_HEADER = struct.Struct('<BBHBBHH13f')
#: Log header: kind, version, program_id, boot_id, faults (bits of
#: :class:`~poppet_valve_ros.valve_loop.blocks.LogFault`), flags (bit ``i``: optional
#: channel ``i`` of :data:`LOG_OPTIONAL` follows), samples, trial counter of the valve, then
#: float32 sample_rate_hz, dp_init_pa and the scales of reference [m], position [m],
#: feedforward [A], current [A], upstream pressure [Pa] and mass flow [kg/s] (0 when left
#: out).
LOG_HEADER = struct.Struct('<BBHBBBHH8f')
#: Segment header (a program's host to valve, a log's valve to host): kind, version,
#: program_id, boot_id, index, count; then up to :data:`SEGMENT_BYTES` bytes of the block,
#: then a CRC-32 of all before.
SEGMENT_HEADER = struct.Struct('<BBHBHH')
#: Bytes of a block each segment carries (the last one: the rest). A lost frame costs one
#: segment of 149 ISO-TP frames, not the block (the paper's log is 4,978 frames).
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
#: Channels of a program and of a log that every block has, in block order.
PROGRAM_CHANNELS = ('reference', 'feedforward')
LOG_CHANNELS = ('reference', 'position', 'feedforward', 'current', 'upstream_pressure')
#: Optional channels after those, in block order, each present where its flag bit is set:
#: a program's stiffness compensation [A/m] and pressure feedforward gain [A/Pa] per sample
#: (the host loop's air-force terms), a log's mass-flow readings [kg/s] (:data:`RAW_NONE`
#: where none arrived).
PROGRAM_OPTIONAL = ('stiffness', 'pressure_gain')
LOG_OPTIONAL = ('mass_flow',)
#: Program flag after those of its channels: the host asks for the log's mass-flow channel
#: (the valve's flow sensor's readings in the trial).
LOG_MASS_FLOW = 1 << len(PROGRAM_OPTIONAL)
#: Program flag after that: the valve follows the poppet's friction, the change its own
#: hold's dither probed since that hold's baseline added along the trial's reference
#: (:mod:`~poppet_valve_ros.controllers.friction_tracking`, as the host loop does).
FOLLOW_FRICTION = LOG_MASS_FLOW << 1
#: The program flags that name no channel.
PROGRAM_MODE_FLAGS = LOG_MASS_FLOW | FOLLOW_FRICTION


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


def program_size(samples, optional=0):
    """
    Return the bytes of a trial program of ``samples`` samples.

    Header, the 2 channels, ``optional`` of :data:`PROGRAM_OPTIONAL`, CRC.
    """
    channels = len(PROGRAM_CHANNELS) + optional
    return PROGRAM_HEADER.size + channels * SAMPLE_BYTES * samples + CRC_BYTES


def log_size(samples, optional=0):
    """
    Return the bytes of a trial log of ``samples`` samples.

    Header, the 5 channels, ``optional`` of :data:`LOG_OPTIONAL`, CRC.
    """
    channels = len(LOG_CHANNELS) + optional
    return LOG_HEADER.size + channels * SAMPLE_BYTES * samples + CRC_BYTES


def segment_sizes(size):
    """Return the bytes of each segment message of a block of ``size`` bytes."""
    overhead = SEGMENT_HEADER.size + CRC_BYTES
    return [overhead + min(SEGMENT_BYTES, size - start)
            for start in range(0, size, SEGMENT_BYTES)]
