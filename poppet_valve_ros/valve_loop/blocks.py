"""
Blocks of the valve-loop mode: the trial program the host downloads, the log it uploads.

In valve-loop mode the valve runs eq. (8) plus the feedforward at its own rate; the host
sends it, before each trial, a :class:`TrialProgram` (gains, reference and feedforward
row interpolated at the measured ``dP_init``, eq. 6, and optionally the host loop's
air-force terms per sample) and gets back a :class:`TrialLog` (reference, position,
feedforward, current and upstream pressure of every sample, and optionally the flow
sensor's readings). Each
block travels as :class:`Segment` messages of 1 KiB, ISO-TP (ISO 15765-2) messages on a
pair of identifiers per node (:func:`transfer_ids`), that the receiver gathers
(:class:`Assembly`): the valve acknowledges each program segment it took, the host asks
for each log segment it lacks, so a lost frame costs one segment, not the block. The
short control messages (:class:`Control`) and the valve's answers (:class:`Status`) are
ISO-TP single frames on the same pair.

Layout, little-endian (:mod:`poppet_valve_ros.can_codec.valve_loop_layout`). A block is a
header (``PROGRAM_HEADER``, ``LOG_HEADER``), then each channel as int16 samples
(``value = raw * scale``, one scale per channel in the header, chosen so the largest
magnitude is 32767; -32768 marks a mass-flow sample without a reading), the optional
channels where the header's flags name them, then a CRC-32 (ISO-HDLC, ``zlib.crc32``)
of all the bytes before it. ISO-TP's 4-bit sequence numbers catch a lost or reordered
consecutive frame (the receiver drops the message), the CRC-32 a corrupted one, the
``boot_id`` a block meant for an earlier boot of the valve, the ``program_id`` a stale
program or log. Imports the standard library and numpy only.
"""

import dataclasses
import enum
import math
import struct
import zlib

import numpy as np
from poppet_valve_ros.can_codec.valve_loop_layout import ALL_SEGMENTS
from poppet_valve_ros.can_codec.valve_loop_layout import CONTROL
from poppet_valve_ros.can_codec.valve_loop_layout import CRC_BYTES
from poppet_valve_ros.can_codec.valve_loop_layout import DP_UNIT_PA
from poppet_valve_ros.can_codec.valve_loop_layout import FOLLOW_FRICTION
from poppet_valve_ros.can_codec.valve_loop_layout import LOG_CHANNELS
from poppet_valve_ros.can_codec.valve_loop_layout import LOG_HEADER
from poppet_valve_ros.can_codec.valve_loop_layout import LOG_MASS_FLOW
from poppet_valve_ros.can_codec.valve_loop_layout import LOG_OPTIONAL
from poppet_valve_ros.can_codec.valve_loop_layout import log_size  # noqa: F401 (re-export)
from poppet_valve_ros.can_codec.valve_loop_layout import MAX_SAMPLES
from poppet_valve_ros.can_codec.valve_loop_layout import PROGRAM_CHANNELS
from poppet_valve_ros.can_codec.valve_loop_layout import PROGRAM_HEADER
from poppet_valve_ros.can_codec.valve_loop_layout import PROGRAM_MODE_FLAGS
from poppet_valve_ros.can_codec.valve_loop_layout import PROGRAM_OPTIONAL
from poppet_valve_ros.can_codec.valve_loop_layout import program_size  # noqa: F401
from poppet_valve_ros.can_codec.valve_loop_layout import RAW_MAX
from poppet_valve_ros.can_codec.valve_loop_layout import RAW_NONE
from poppet_valve_ros.can_codec.valve_loop_layout import SAMPLE_BYTES
from poppet_valve_ros.can_codec.valve_loop_layout import SEGMENT_HEADER
from poppet_valve_ros.can_codec.valve_loop_layout import SEGMENT_BYTES
from poppet_valve_ros.can_codec.valve_loop_layout import STATUS
from poppet_valve_ros.can_codec.valve_loop_layout import transfer_ids  # noqa: F401
from poppet_valve_ros.can_codec.valve_loop_layout import VERSION
from poppet_valve_ros.errors import ValveCommError


class Kind(enum.IntEnum):
    """First byte of a message on the transfer identifiers."""

    PROGRAM = 1
    LOG = 2
    START = 3
    UPLOAD = 4
    RUN = 5
    STATUS = 6
    HOLD = 7
    SETTLE = 8
    LOG_SEGMENT = 9
    PROGRAM_SEGMENT = 10


#: Longest a SETTLE runs on the valve's clock before it answers UNSETTLED [s].
SETTLE_LIMIT_S = 60.0

#: Ticks between the flow sensor's readings a :class:`TrialLog` carries (the valve reads
#: its sensor every tick; the samples between readings, if any, hold none).
LOG_FLOW_TICKS = 1


class StatusCode(enum.IntEnum):
    """What a :class:`Status` reports (``detail`` carries a count or a cause)."""

    #: The program is loaded and checked; a START with its id runs it.
    PROGRAM_ACCEPTED = 0
    #: The program was refused (``detail``: :class:`TransferCause` value); nothing changed.
    PROGRAM_REFUSED = 1
    #: The trial of the started program is running.
    TRIAL_STARTED = 2
    #: The trial ended; its log follows (``detail``: samples recorded).
    TRIAL_DONE = 3
    #: A START or UPLOAD was refused (``detail``: :class:`TransferCause` value).
    REFUSED = 4
    #: A RUN ran its ticks and the valve waits (``detail``: ticks run, saturated).
    PARKED = 5
    #: An ISO-TP reception failed (``detail``: :class:`TransferCause` value); the partial
    #: message was dropped.
    TRANSFER_ERROR = 6
    #: A HOLD was met: the valve held at the reference's start for the ticks asked and
    #: waits (a lockstep valve) or holds on (``detail``: ``dP_init`` a trial starting now
    #: takes, in units of :data:`DP_UNIT_PA`).
    HELD = 7
    #: A SETTLE was met: the supply stayed within the tolerance for the time asked
    #: (``detail``: ms of the valve's clock it took, at most 65535).
    SETTLED = 8
    #: A SETTLE was not met within :data:`SETTLE_LIMIT_S` of the valve's clock (``detail``:
    #: ms it ran).
    UNSETTLED = 9
    #: The segments of a log asked for went out, before this status on the same link
    #: (``detail``: the UPLOAD's argument, a segment index or :data:`ALL_SEGMENTS`).
    LOG_SENT = 10
    #: A program segment was taken intact (``detail``: its index); the program's answer
    #: (PROGRAM_ACCEPTED or PROGRAM_REFUSED) follows its last one.
    SEGMENT_TAKEN = 11


class TransferCause(enum.IntEnum):
    """Why a block, a control message or a transfer was refused."""

    NONE = 0
    BAD_CRC = 1
    WRONG_LENGTH = 2
    WRONG_VERSION = 3
    WRONG_KIND = 4
    WRONG_BOOT = 5
    OUT_OF_RANGE = 6
    NO_PROGRAM = 7
    WRONG_PROGRAM = 8
    BUSY = 9
    NOT_ACTIVE = 10
    NO_LOG = 11
    SEQUENCE = 12
    TIMEOUT = 13
    FRAMING = 14
    #: The receiver stopped a message it could not take whole (its reception broke).
    ABORTED = 15


class LogFault(enum.IntFlag):
    """Faults a valve reports for a trial (log header ``faults``)."""

    NONE = 0
    #: The trial ended before its last sample.
    CUT_SHORT = 1
    #: The valve left valve-loop mode (DISABLE, watchdog, fault) during the trial.
    INTERRUPTED = 2
    #: A coil current was limited by the firmware's current limit.
    SATURATED = 4


class TransferError(ValveCommError):
    """
    A block or control message that must not be used.

    Attributes
    ----------
    cause : TransferCause
        Why (also the ``detail`` of a refusing :class:`Status`).

    """

    def __init__(self, cause, reason):
        super().__init__(reason)
        self.cause = TransferCause(cause)


def _scale(values, name, gaps=False):
    """Return the scale of a channel; ``gaps``: NaN samples are allowed (no value)."""
    values = np.asarray(values, dtype=float)
    if values.ndim != 1:
        raise TransferError(TransferCause.WRONG_LENGTH, '%s must be one row' % name)
    if gaps:
        if np.any(np.isinf(values)):
            raise TransferError(TransferCause.OUT_OF_RANGE, '%s has infinite samples' % name)
        values = values[np.isfinite(values)]
    elif not np.all(np.isfinite(values)):
        raise TransferError(TransferCause.OUT_OF_RANGE, '%s has non-finite samples' % name)
    peak = float(np.max(np.abs(values))) if values.size else 0.0
    scale = peak / RAW_MAX if peak > 0.0 else 1.0
    if not math.isfinite(np.float32(scale)) or (peak > 0.0 and np.float32(scale) == 0.0):
        raise TransferError(TransferCause.OUT_OF_RANGE, '%s: peak %g does not fit' % (
            name, peak))
    return float(np.float32(scale))


def _quantise(values, scale):
    """Return the int16 samples of a channel; a NaN sample becomes :data:`RAW_NONE`."""
    values = np.asarray(values, dtype=float)
    gap = np.isnan(values)
    raw = np.clip(np.rint(np.where(gap, 0.0, values) / scale), -RAW_MAX, RAW_MAX)
    raw[gap] = RAW_NONE
    return raw.astype('<i2')


def _flags(block, names):
    """Return the flag bits of the optional channels ``names`` a block has (not None)."""
    return sum(1 << i for i, name in enumerate(names) if getattr(block, name) is not None)


def _optional(flags, names, what):
    """Return the optional channels the flag bits name (TransferError on unknown bits)."""
    if flags >> len(names):
        raise TransferError(TransferCause.OUT_OF_RANGE, 'unknown %s flag bits 0x%02X'
                            % (what, flags))
    return [name for i, name in enumerate(names) if flags & (1 << i)]


def _seal(body):
    return body + struct.pack('<I', zlib.crc32(body))


def _open(block, kind, header, samples_field, channels):
    """
    Check CRC, kind, version and length; return (header fields, {channel: int16 row}).

    ``samples_field``: index of the sample count in the header; ``channels(fields)``:
    the block's channel names in their order (its optional ones from the flags).
    """
    block = bytes(block)
    if len(block) < header.size + CRC_BYTES:
        raise TransferError(TransferCause.WRONG_LENGTH, 'block of %d bytes is shorter '
                            'than its header' % len(block))
    body, (crc,) = block[:-CRC_BYTES], struct.unpack('<I', block[-CRC_BYTES:])
    if zlib.crc32(body) != crc:
        raise TransferError(TransferCause.BAD_CRC, 'CRC-32 0x%08X of the block does not '
                            'match its 0x%08X' % (zlib.crc32(body), crc))
    fields = header.unpack_from(body)
    if fields[0] != kind:
        raise TransferError(TransferCause.WRONG_KIND, 'kind %d where %s (%d) was expected'
                            % (fields[0], Kind(kind).name, kind))
    if fields[1] != VERSION:
        raise TransferError(TransferCause.WRONG_VERSION, 'layout version %d, this codec '
                            'reads %d' % (fields[1], VERSION))
    channels = channels(fields)
    samples = fields[samples_field]
    expected = header.size + len(channels) * SAMPLE_BYTES * samples
    if len(body) != expected:
        raise TransferError(TransferCause.WRONG_LENGTH, 'block of %d bytes for %d samples '
                            '(%d expected)' % (len(block), samples, expected + CRC_BYTES))
    raw = np.frombuffer(body, dtype='<i2', offset=header.size).reshape(len(channels), samples)
    return fields, dict(zip(channels, raw))


def _finite_positive(name, value, unit, allow_zero=False):
    if not math.isfinite(value) or value < 0.0 or (value == 0.0 and not allow_zero):
        raise TransferError(TransferCause.OUT_OF_RANGE, '%s=%r %s is not %s' % (
            name, value, unit, '>= 0' if allow_zero else '> 0'))


@dataclasses.dataclass(frozen=True)
class TrialProgram:
    """
    What the valve needs to run one trial on its own (host to valve).

    Attributes
    ----------
    program_id : int within [0, 65535]
        The host's number of this program; a START names it.
    boot_id : int within [0, 255]
        Boot id of the valve the program is meant for (its heartbeat's).
    sample_rate_hz : float
        Rate of the rows [Hz]; must be the valve's loop rate.
    kp, ki, kd, td : float
        Gains of eq. (8) [A/m, A/(m s), A s/m, s].
    current_limit_a : float
        Output limit of the PID [A].
    dither_amplitude_a, dither_frequency_hz : float
        Dither added to the command [A], [Hz].
    dp_init_pa : float
        Initial pressure difference the host measured and interpolated the row at [Pa].
    reference : numpy.ndarray
        Position reference per sample [m]; its first sample is the hold position.
    feedforward : numpy.ndarray
        Feedforward current per sample [A], the table row at ``dp_init_pa`` (eq. 6).
    telemetry_decimation : int within [1, 65535]
        The valve sends VALVE_STATE and VALVE_PRESSURE every this many ticks.
    stiffness : numpy.ndarray or None
        Stiffness compensation per sample [A/m], >= 0, added to the command times the error
        ``y_ref - y`` (the host loop's ``ControlLoop.stiffness`` at the reference and
        ``dP_init``; its first sample also while the valve holds); None: eq. (8) alone.
    pressure_gain : numpy.ndarray or None
        Pressure feedforward per sample [A/Pa], added to the feedforward times the measured
        upstream pressure's change since the trial's start (the host loop's
        ``ControlLoop.pressure_feedforward``); None: none.
    log_mass_flow : bool
        Ask the valve to log its flow sensor's readings in the trial (the log's
        ``mass_flow``; a sixth channel on the bus).
    follow_friction : bool
        Ask the valve to follow the poppet's friction: its hold's dither probes the
        friction's change since that hold's baseline, added along the reference for this
        trial (:mod:`~poppet_valve_ros.controllers.friction_tracking`, the host loop's
        ``ControlLoop.friction_feedforward``); the log's feedforward is without it.

    """

    program_id: int
    boot_id: int
    sample_rate_hz: float
    kp: float
    ki: float
    kd: float
    td: float
    current_limit_a: float
    dither_amplitude_a: float
    dither_frequency_hz: float
    dp_init_pa: float
    reference: np.ndarray
    feedforward: np.ndarray
    telemetry_decimation: int = 16
    stiffness: np.ndarray = None
    pressure_gain: np.ndarray = None
    log_mass_flow: bool = False
    follow_friction: bool = False

    def encode(self):
        """
        Return the block (bytes, :func:`program_size` of the samples).

        Raises
        ------
        TransferError
            If a value does not fit the layout (cause OUT_OF_RANGE or WRONG_LENGTH).

        """
        n = len(self.reference)
        rows = [getattr(self, name) for name in PROGRAM_CHANNELS + PROGRAM_OPTIONAL]
        if any(r is not None and len(r) != n for r in rows) or not 1 <= n <= MAX_SAMPLES:
            raise TransferError(TransferCause.WRONG_LENGTH, 'reference (%d), feedforward and '
                                'the optional channels must have the same 1..%d samples'
                                % (n, MAX_SAMPLES))
        if not (0 <= self.program_id <= 0xFFFF and 0 <= self.boot_id <= 0xFF
                and 1 <= self.telemetry_decimation <= 0xFFFF):
            raise TransferError(TransferCause.OUT_OF_RANGE, 'program_id, boot_id or '
                                'telemetry_decimation out of range')
        names = PROGRAM_CHANNELS + PROGRAM_OPTIONAL
        scales = [0.0 if r is None else _scale(r, name) for r, name in zip(rows, names)]
        header = PROGRAM_HEADER.pack(
            Kind.PROGRAM, VERSION, self.program_id, self.boot_id,
            _flags(self, PROGRAM_OPTIONAL) | (LOG_MASS_FLOW if self.log_mass_flow else 0)
            | (FOLLOW_FRICTION if self.follow_friction else 0),
            n, self.telemetry_decimation,
            self.sample_rate_hz, self.kp, self.ki, self.kd, self.td, self.current_limit_a,
            self.dither_amplitude_a, self.dither_frequency_hz, self.dp_init_pa, *scales)
        return _seal(header + b''.join(_quantise(r, scale).tobytes()
                                       for r, scale in zip(rows, scales) if r is not None))

    @classmethod
    def decode(cls, block):
        """
        Return the program of a block, checked.

        Raises
        ------
        TransferError
            On a bad CRC, a wrong kind, version or length, or values out of range.

        """
        fields, raw = _open(block, Kind.PROGRAM, PROGRAM_HEADER, 5, lambda f: (
            PROGRAM_CHANNELS + tuple(_optional(f[4] & ~PROGRAM_MODE_FLAGS, PROGRAM_OPTIONAL,
                                               'program'))))
        (_, _, program_id, boot_id, flags, _n, decimation, rate, kp, ki, kd, td, limit,
         dither_a, dither_f, dp_init, ref_scale, ff_scale) = fields[:18]
        optional = {'log_mass_flow': bool(flags & LOG_MASS_FLOW),
                    'follow_friction': bool(flags & FOLLOW_FRICTION)}
        for name, scale in zip(PROGRAM_OPTIONAL, fields[18:]):
            if name in raw:
                _finite_positive('%s scale' % name, scale, '')
                optional[name] = raw[name] * scale
        _finite_positive('sample_rate_hz', rate, 'Hz')
        for name, value in (('kp', kp), ('ki', ki), ('kd', kd)):
            _finite_positive(name, value, '', allow_zero=True)
        _finite_positive('td', td, 's')
        _finite_positive('current_limit_a', limit, 'A')
        _finite_positive('dither_amplitude_a', dither_a, 'A', allow_zero=True)
        _finite_positive('dither_frequency_hz', dither_f, 'Hz', allow_zero=True)
        _finite_positive('dp_init_pa', dp_init, 'Pa', allow_zero=True)
        _finite_positive('reference scale', ref_scale, 'm')
        _finite_positive('feedforward scale', ff_scale, 'A')
        if decimation < 1:
            raise TransferError(TransferCause.OUT_OF_RANGE, 'telemetry_decimation 0')
        feedforward = raw['feedforward'] * ff_scale
        if np.max(np.abs(feedforward)) > limit * (1.0 + 1e-6):
            raise TransferError(TransferCause.OUT_OF_RANGE, 'feedforward peak %.4f A beyond '
                                'the current limit %.4f A' % (
                                    np.max(np.abs(feedforward)), limit))
        stiffness = optional.get('stiffness')
        if stiffness is not None and np.min(stiffness) < 0.0:
            raise TransferError(TransferCause.OUT_OF_RANGE, 'stiffness %.4g A/m < 0: it '
                                'would weaken eq. (8)' % np.min(stiffness))
        return cls(program_id, boot_id, rate, kp, ki, kd, td, limit, dither_a, dither_f,
                   dp_init, raw['reference'] * ref_scale, feedforward, decimation, **optional)


@dataclasses.dataclass(frozen=True)
class TrialLog:
    """
    The full-rate record of one trial the valve ran (valve to host).

    Attributes
    ----------
    program_id : int
        Program the trial ran.
    boot_id : int
        Boot id of the valve that ran it.
    faults : LogFault
        What went wrong (``LogFault.NONE`` for a clean trial).
    trial_counter : int
        The valve's count of trials run since boot (16 bit, wrapping).
    sample_rate_hz : float
        Rate of the channels [Hz].
    dp_init_pa : float
        Initial pressure difference the valve measured at the trial's start [Pa].
    reference, position, feedforward, current, upstream_pressure : numpy.ndarray
        Per sample [m], [m], [A], [A] (total command), [Pa] (absolute).
    mass_flow : numpy.ndarray or None
        The flow sensor's reading per sample [kg/s], NaN where none arrived (the sensor
        sends at its own, lower rate); None: the valve kept none.

    """

    program_id: int
    boot_id: int
    faults: LogFault
    trial_counter: int
    sample_rate_hz: float
    dp_init_pa: float
    reference: np.ndarray
    position: np.ndarray
    feedforward: np.ndarray
    current: np.ndarray
    upstream_pressure: np.ndarray
    mass_flow: np.ndarray = None

    def encode(self):
        """Return the block (bytes, :func:`log_size` of the samples)."""
        names = LOG_CHANNELS + LOG_OPTIONAL
        channels = [None if getattr(self, name) is None
                    else np.asarray(getattr(self, name), dtype=float) for name in names]
        n = len(channels[0])
        if any(c is not None and len(c) != n for c in channels) or not n <= MAX_SAMPLES:
            raise TransferError(TransferCause.WRONG_LENGTH, 'log channels must have the '
                                'same 0..%d samples' % MAX_SAMPLES)
        scales = [0.0 if c is None else _scale(c, name, gaps=name in LOG_OPTIONAL)
                  for c, name in zip(channels, names)]
        header = LOG_HEADER.pack(Kind.LOG, VERSION, self.program_id, self.boot_id,
                                 int(self.faults), _flags(self, LOG_OPTIONAL), n,
                                 self.trial_counter & 0xFFFF, self.sample_rate_hz,
                                 self.dp_init_pa, *scales)
        return _seal(header + b''.join(_quantise(c, s).tobytes()
                                       for c, s in zip(channels, scales) if c is not None))

    @classmethod
    def decode(cls, block):
        """
        Return the log of a block, checked.

        Raises
        ------
        TransferError
            On a bad CRC, a wrong kind, version or length, or values out of range.

        """
        fields, raw = _open(block, Kind.LOG, LOG_HEADER, 6, lambda f: (
            LOG_CHANNELS + tuple(_optional(f[5], LOG_OPTIONAL, 'log'))))
        _, _, program_id, boot_id, faults, _layout, _n, counter, rate, dp_init = fields[:10]
        scales = {name: scale for name, scale in zip(LOG_CHANNELS + LOG_OPTIONAL, fields[10:])
                  if name in raw}
        _finite_positive('sample_rate_hz', rate, 'Hz')
        _finite_positive('dp_init_pa', dp_init, 'Pa', allow_zero=True)
        for name, scale in scales.items():
            _finite_positive('%s scale' % name, scale, '')
        try:
            faults = LogFault(faults)
        except ValueError:
            raise TransferError(TransferCause.OUT_OF_RANGE, 'unknown fault bits 0x%02X'
                                % faults) from None
        rows = {name: np.where(row == RAW_NONE, np.nan, row * scales[name])
                if name in LOG_OPTIONAL else row * scales[name]
                for name, row in raw.items()}
        return cls(program_id, boot_id, faults, counter, rate, dp_init, **rows)


_SEGMENT_KINDS = (Kind.LOG_SEGMENT, Kind.PROGRAM_SEGMENT)


@dataclasses.dataclass(frozen=True)
class Segment:
    """
    One segment of a block: its own CRC-32, so it is checked alone.

    Attributes
    ----------
    kind : Kind
        LOG_SEGMENT (valve to host) or PROGRAM_SEGMENT (host to valve).
    program_id, boot_id : int
        Program and boot of the block.
    index, count : int
        Which of how many segments (``count`` within [1, 65534]).
    data : bytes
        ``SEGMENT_BYTES`` bytes of the block from ``index * SEGMENT_BYTES`` (the last
        segment: the rest, at least one byte).

    """

    kind: Kind
    program_id: int
    boot_id: int
    index: int
    count: int
    data: bytes

    def encode(self):
        """Return the message (bytes)."""
        return _seal(SEGMENT_HEADER.pack(self.kind, VERSION, self.program_id, self.boot_id,
                                         self.index, self.count) + bytes(self.data))

    @classmethod
    def decode(cls, message, kind):
        """
        Return the segment of a message of ``kind``, checked.

        Raises
        ------
        TransferError
            On a bad CRC, another kind or version, an index beyond the count, or no data
            or more than a segment's.

        """
        message = bytes(message)
        low = SEGMENT_HEADER.size + CRC_BYTES
        if not low < len(message) <= low + SEGMENT_BYTES:
            raise TransferError(TransferCause.WRONG_LENGTH, 'segment of %d bytes, %d to %d '
                                'expected' % (len(message), low + 1, low + SEGMENT_BYTES))
        body, (crc,) = message[:-CRC_BYTES], struct.unpack('<I', message[-CRC_BYTES:])
        if zlib.crc32(body) != crc:
            raise TransferError(TransferCause.BAD_CRC, 'CRC-32 0x%08X of the segment does '
                                'not match its 0x%08X' % (zlib.crc32(body), crc))
        got, version, program_id, boot_id, index, count = SEGMENT_HEADER.unpack_from(body)
        if got != kind:
            raise TransferError(TransferCause.WRONG_KIND, 'kind %d where %s (%d) was '
                                'expected' % (got, Kind(kind).name, kind))
        if version != VERSION:
            raise TransferError(TransferCause.WRONG_VERSION, 'layout version %d, this codec '
                                'reads %d' % (version, VERSION))
        if not index < count < ALL_SEGMENTS:
            raise TransferError(TransferCause.OUT_OF_RANGE, 'segment %d of %d' % (
                index, count))
        return cls(Kind(kind), program_id, boot_id, index, count,
                   body[SEGMENT_HEADER.size:])


def segments(kind, block, program_id, boot_id):
    """
    Return the segment messages of a block, in order (list of bytes).

    Parameters
    ----------
    kind : Kind
        LOG_SEGMENT or PROGRAM_SEGMENT.
    block : bytes
        The encoded block (:meth:`TrialLog.encode`, :meth:`TrialProgram.encode`), cut
        into ``SEGMENT_BYTES`` pieces.
    program_id, boot_id : int
        Program and boot the block is of.

    """
    if kind not in _SEGMENT_KINDS:
        raise ValueError('no segment kind: %r' % (kind,))
    pieces = [block[i:i + SEGMENT_BYTES] for i in range(0, len(block), SEGMENT_BYTES)]
    if not 0 < len(pieces) < ALL_SEGMENTS:
        raise TransferError(TransferCause.WRONG_LENGTH, 'a block of %d bytes does not fit '
                            'in segments' % len(block))
    return [Segment(kind, program_id, boot_id, index, len(pieces), piece).encode()
            for index, piece in enumerate(pieces)]


def log_segments(log):
    """Return the segment messages of a :class:`TrialLog` (list of bytes)."""
    return segments(Kind.LOG_SEGMENT, log.encode(), log.program_id, log.boot_id)


def program_segments(program):
    """Return the segment messages of a :class:`TrialProgram` (list of bytes)."""
    return segments(Kind.PROGRAM_SEGMENT, program.encode(), program.program_id,
                    program.boot_id)


class Assembly:
    """
    The segments of one block gathered, in any order, each once, until the block is whole.

    Parameters
    ----------
    program_id, boot_id : int
        The block wanted; segments of another are refused.

    Attributes
    ----------
    count : int or None
        Segments of the block (None until the first arrives).
    duplicates : int
        Segments received again.

    """

    def __init__(self, program_id, boot_id):
        self.program_id, self.boot_id = int(program_id), int(boot_id)
        self.count = None
        self.duplicates = 0
        self._pieces = {}

    def add(self, segment):
        """
        Take a checked :class:`Segment`; return True if it was new.

        Raises
        ------
        TransferError
            WRONG_PROGRAM or WRONG_BOOT for another block's segment; WRONG_LENGTH for a
            count other than the first segment's, or a short segment that is not the last.

        """
        if segment.program_id != self.program_id:
            raise TransferError(TransferCause.WRONG_PROGRAM, 'segment of program %d, not %d'
                                % (segment.program_id, self.program_id))
        if segment.boot_id != self.boot_id:
            raise TransferError(TransferCause.WRONG_BOOT, 'segment of boot %d, not %d' % (
                segment.boot_id, self.boot_id))
        if self.count is not None and segment.count != self.count:
            raise TransferError(TransferCause.WRONG_LENGTH, 'segment of %d, the block has '
                                '%d' % (segment.count, self.count))
        if segment.index < segment.count - 1 and len(segment.data) != SEGMENT_BYTES:
            raise TransferError(TransferCause.WRONG_LENGTH, 'segment %d of %d carries %d '
                                'bytes, not %d' % (segment.index, segment.count,
                                                   len(segment.data), SEGMENT_BYTES))
        self.count = segment.count
        if segment.index in self._pieces:
            self.duplicates += 1
            return False
        self._pieces[segment.index] = segment.data
        return True

    def repeats(self, segment):
        """Tell whether ``segment`` is one of those gathered, the same bytes again."""
        return (segment.program_id == self.program_id and segment.boot_id == self.boot_id
                and segment.count == self.count
                and self._pieces.get(segment.index) == segment.data)

    def clear(self):
        """Forget every segment received."""
        self.count = None
        self._pieces = {}

    @property
    def received(self):
        """Return the number of distinct segments received."""
        return len(self._pieces)

    def missing(self):
        """Return the indices not received yet (empty before the first segment)."""
        if self.count is None:
            return []
        return [i for i in range(self.count) if i not in self._pieces]

    @property
    def complete(self):
        """Tell whether every segment is there."""
        return self.count is not None and len(self._pieces) == self.count

    def block(self):
        """Return the bytes gathered, once every segment is there."""
        if not self.complete:
            raise TransferError(TransferCause.WRONG_LENGTH, '%d of %s segments' % (
                len(self._pieces), self.count))
        return b''.join(self._pieces[i] for i in range(self.count))


@dataclasses.dataclass(frozen=True)
class Control:
    """
    A short order of the host (single frame): START, UPLOAD, RUN, HOLD or SETTLE.

    Attributes
    ----------
    kind : Kind
        START runs the loaded program ``program_id``; UPLOAD sends a segment of its log
        again (``ticks``: the index, or :data:`ALL_SEGMENTS` for the whole log); RUN
        lets a valve in lockstep advance ``ticks`` ticks holding, then park; HOLD asks for
        the ``dP_init`` once the valve held for ``ticks`` ticks since its hold began (a
        lockstep valve runs the ticks still missing, then parks): answered HELD; SETTLE
        asks to be told once the supply pressure stayed within ``program_id`` Pa of its
        setpoint for ``ticks`` ms (a lockstep valve runs until then, then parks): answered
        SETTLED, or UNSETTLED after :data:`SETTLE_LIMIT_S`. START and SETTLE may be
        repeated: a repeat is answered as the first and changes nothing.
    program_id : int
        Program named (START, UPLOAD); 0 for RUN and HOLD; the tolerance [Pa] of a
        SETTLE.
    boot_id : int
        Boot id of the valve meant.
    ticks : int within [0, 65535]
        Ticks of a RUN or a HOLD; the time [ms] of a SETTLE; the segment of an UPLOAD.

    """

    kind: Kind
    program_id: int
    boot_id: int
    ticks: int = 0

    def encode(self):
        """Return the message (bytes)."""
        return CONTROL.pack(self.kind, VERSION, self.program_id & 0xFFFF, self.boot_id & 0xFF,
                            self.ticks & 0xFFFF)

    @classmethod
    def decode(cls, data):
        """Return the control message, or raise :class:`TransferError`."""
        data = bytes(data)
        if len(data) != CONTROL.size:
            raise TransferError(TransferCause.WRONG_LENGTH, 'control message of %d bytes, '
                                '%d expected' % (len(data), CONTROL.size))
        kind, version, program_id, boot_id, ticks = CONTROL.unpack(data)
        if kind not in (Kind.START, Kind.UPLOAD, Kind.RUN, Kind.HOLD, Kind.SETTLE):
            raise TransferError(TransferCause.WRONG_KIND, 'kind %d is no control message'
                                % kind)
        if version != VERSION:
            raise TransferError(TransferCause.WRONG_VERSION, 'layout version %d, this codec '
                                'reads %d' % (version, VERSION))
        return cls(Kind(kind), program_id, boot_id, ticks)


@dataclasses.dataclass(frozen=True)
class Status:
    """
    The valve's answer (single frame).

    Attributes
    ----------
    code : StatusCode
        What happened.
    program_id : int
        Program concerned (0 for a RUN).
    detail : int
        A count (samples, ticks) or a :class:`TransferCause` value, by ``code``.

    """

    code: StatusCode
    program_id: int
    detail: int = 0

    @property
    def dp_init_pa(self):
        """Return the ``dP_init`` of a HELD status [Pa] (None for any other code)."""
        return self.detail * DP_UNIT_PA if self.code is StatusCode.HELD else None

    @property
    def cause(self):
        """Return the :class:`TransferCause` of a refusing status (NONE otherwise)."""
        if self.code in (StatusCode.PROGRAM_REFUSED, StatusCode.REFUSED,
                         StatusCode.TRANSFER_ERROR):
            try:
                return TransferCause(self.detail)
            except ValueError:
                return TransferCause.NONE
        return TransferCause.NONE

    def encode(self):
        """Return the message (bytes)."""
        return STATUS.pack(Kind.STATUS, VERSION, self.program_id & 0xFFFF, self.code,
                           min(int(self.detail), 0xFFFF))

    @classmethod
    def decode(cls, data):
        """Return the status, or raise :class:`TransferError`."""
        data = bytes(data)
        if len(data) != STATUS.size:
            raise TransferError(TransferCause.WRONG_LENGTH, 'status of %d bytes, %d expected'
                                % (len(data), STATUS.size))
        kind, version, program_id, code, detail = STATUS.unpack(data)
        if kind != Kind.STATUS or version != VERSION:
            raise TransferError(TransferCause.WRONG_KIND, 'kind %d version %d is no status'
                                % (kind, version))
        try:
            code = StatusCode(code)
        except ValueError:
            raise TransferError(TransferCause.OUT_OF_RANGE, 'unknown status code %d'
                                % code) from None
        return cls(code, program_id, detail)


def message_kind(data):
    """Return the :class:`Kind` of a received message, or None if unknown or empty."""
    if not data:
        return None
    try:
        return Kind(data[0])
    except ValueError:
        return None
