"""
End-to-end (E2E) frame protection in the manner of AUTOSAR E2E profile 1.

Sender side: every protected frame carries a 4-bit rolling counter (+1 per frame of a
given message and node, wrapping 15 -> 0; unlike profile 1, which skips 15, all 16 values
are used) and a CRC-8 SAE J1850 computed over the 16-bit *data id* of the (message, node)
pair, low byte then high byte (profile 1 ``DATAID_BOTH``), followed by every data byte
except the CRC byte. A frame that is intact but was produced for another data id (another
message, node or protocol version) therefore fails the CRC -- with one caveat that the
choice of data ids removes: an 8-bit CRC has only 256 classes for 65536 data ids, and two
data ids give the same CRC for *all* data exactly when their XOR, read as a 16-bit
polynomial with the low byte (fed first) as the high-order coefficients, is a multiple of
the generator. Data ids that share their high byte and differ in
their low byte never do (the XOR has degree < 8), which is why the protocol gives all its
(message, node) pairs one high byte (the protocol version) and distinct low bytes.

Receiver side: one :class:`E2EChecker` per (message, node) classifies each received frame.
The rules, in order of evaluation (``delta = (counter - reference) mod 16``):

1. Timeout first: if ``timeout_s`` is set and no VALID frame has arrived for longer than
   ``timeout_s`` (counted from the last VALID frame, or from the INITIAL frame if none has
   been VALID since), the stream is NO_DATA and the reference counter is forgotten. This is
   evaluated by :meth:`E2EChecker.check_timeout` and at the start of every
   :meth:`E2EChecker.check`, so a frame arriving after a silent gap is never VALID (a 4-bit
   counter cannot tell one lost frame from seventeen). Nothing is declared NO_DATA before the
   first frame.
2. CRC mismatch -> WRONG_CRC. The state is left untouched (the counter of a corrupt frame
   means nothing).
3. No reference (after construction, :meth:`~E2EChecker.reset` or NO_DATA) -> INITIAL; the
   frame becomes the reference.
4. ``delta == 0`` -> REPEATED; the state is left untouched.
5. ``1 <= delta <= max_delta`` -> in sequence; the frame becomes the reference and
   ``delta - 1`` frames are counted as lost. It is VALID once the stream is synchronised:
   after INITIAL or WRONG_SEQUENCE, the ``resync_frames``-th consecutive in-sequence frame
   is the first VALID one, the ones before it are SYNC (with the default
   ``resync_frames=1`` the first in-sequence frame is VALID and SYNC never occurs).
6. Otherwise (a jump, a reordered or an old frame: ``delta > max_delta``) ->
   WRONG_SEQUENCE; the frame becomes the reference (this is how a rebooted sender is
   re-acquired) and synchronisation starts again.

Only VALID frames carry data to be used. A stuck counter yields INITIAL, REPEATED, ...,
then NO_DATA, and never VALID. The first frame after start or timeout is not used: it has no
predecessor that proves it new (a lockstep peer must therefore repeat an unanswered frame,
with a new counter). These rules have no randomness and no hidden clock: the same frames at
the same ``now`` always give the same statuses.

Limits, inherent to a 4-bit counter and an 8-bit CRC: a replay of a frame 16 counter steps
old looks new; since a WRONG_SEQUENCE frame becomes the reference, two consecutive replayed
frames in their original order make the second one VALID (``resync_frames=2`` closes this
at the cost of one more unused frame after every jump); a random corruption passes the CRC
with probability 1/256 once more than two bits are hit (every 1- and 2-bit error is
detected: the generator is primitive, period 255, longer than any of our codewords).

References
----------
.. [1] AUTOSAR, "Specification of SW-C End-to-End Communication Protection Library",
   AUTOSAR_SWS_E2ELibrary, E2E profile 1.
.. [2] AUTOSAR, "Specification of CRC Routines", AUTOSAR_SWS_CRCLibrary, section
   "8-bit SAE J1850 CRC Calculation" (check value 0x4B).

"""

import enum
import math
import numbers

from poppet_valve_ros.errors import ValveConfigError

#: CRC-8 SAE J1850 generator polynomial (x^8 + x^4 + x^3 + x^2 + 1), normal form.
CRC8_POLYNOMIAL = 0x1D
#: CRC-8 SAE J1850 initial register value.
CRC8_INITIAL = 0xFF
#: CRC-8 SAE J1850 final XOR value.
CRC8_XOR_OUT = 0xFF
#: CRC-8 SAE J1850 of the ASCII bytes ``b'123456789'`` (the catalogue check value).
CRC8_CHECK = 0x4B
#: Number of distinct E2E counter values (4 bits); counters wrap modulo this.
COUNTER_MODULUS = 16
#: Largest data id (16 bits).
DATA_ID_MAX = 0xFFFF
#: Largest allowed ``max_delta``: 15 would make an old frame (delta -1) look new.
MAX_DELTA_LIMIT = COUNTER_MODULUS - 2


def _crc8_table():
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ CRC8_POLYNOMIAL) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8_TABLE = _crc8_table()


def crc8_sae_j1850(data):
    """
    Compute the CRC-8 SAE J1850 of some bytes.

    Polynomial 0x1D, initial value 0xFF, final XOR 0xFF, no reflection; the check value for
    ``b'123456789'`` is :data:`CRC8_CHECK` (0x4B) [2]_.

    Parameters
    ----------
    data : bytes-like
        Bytes to protect.

    Returns
    -------
    int within [0, 255]
        The CRC.

    """
    crc = CRC8_INITIAL
    for byte in data:
        crc = _CRC8_TABLE[crc ^ byte]
    return crc ^ CRC8_XOR_OUT


def e2e_crc(data_id, data, crc_index=0):
    """
    Compute the E2E CRC of a frame: CRC-8 SAE J1850 over the data id and the data.

    The data id is fed low byte first, then high byte, then every byte of ``data`` except
    the one at ``crc_index`` (whose content is therefore irrelevant).

    Parameters
    ----------
    data_id : int within [0, 65535]
        Data id of the (message, node) pair.
    data : bytes-like
        The whole frame data, CRC byte included.
    crc_index : int, optional
        Index of the CRC byte in ``data`` (default 0, as in profile 1).

    Returns
    -------
    int within [0, 255]
        The CRC to put at ``data[crc_index]``.

    Raises
    ------
    poppet_valve_ros.errors.ValveConfigError
        If ``data_id`` is not an integer within [0, 65535].

    """
    if not isinstance(data_id, numbers.Integral) or not 0 <= data_id <= DATA_ID_MAX:
        raise ValveConfigError('data_id=%r is not an integer within [0, %d]'
                               % (data_id, DATA_ID_MAX))
    crc = _CRC8_TABLE[CRC8_INITIAL ^ (data_id & 0xFF)]
    crc = _CRC8_TABLE[crc ^ (data_id >> 8)]
    for index, byte in enumerate(data):
        if index != crc_index:
            crc = _CRC8_TABLE[crc ^ byte]
    return crc ^ CRC8_XOR_OUT


class E2EStatus(enum.Enum):
    """Classification of one received frame (or of a silent stream) by :class:`E2EChecker`."""

    #: CRC right, counter in sequence, stream synchronised: the only status whose data is used.
    VALID = 'valid'
    #: CRC right, first frame after start, reset or NO_DATA: becomes the reference, not used.
    INITIAL = 'initial'
    #: CRC right, in sequence, but fewer than ``resync_frames`` since INITIAL/WRONG_SEQUENCE.
    SYNC = 'sync'
    #: CRC right, same counter as the reference: a repetition, not new data.
    REPEATED = 'repeated'
    #: CRC right, counter jumped by more than ``max_delta`` (lost burst, reorder, reboot).
    WRONG_SEQUENCE = 'wrong_sequence'
    #: CRC wrong: corrupted, or produced for another data id.
    WRONG_CRC = 'wrong_crc'
    #: No VALID frame within ``timeout_s`` (or no frame yet).
    NO_DATA = 'no_data'


class E2ECounter:
    """
    Sender-side 4-bit rolling counter of one (message, node).

    Parameters
    ----------
    start : int within [0, 15], optional
        First value returned by :meth:`next_value` (default 0).

    Raises
    ------
    poppet_valve_ros.errors.ValveConfigError
        If ``start`` is out of range.

    """

    def __init__(self, start=0):
        _check_counter(start, 'start')
        self._value = int(start)

    @property
    def value(self):
        """Value the next call of :meth:`next_value` returns (int within [0, 15])."""
        return self._value

    def next_value(self):
        """
        Return the counter for the next frame and advance it by one, wrapping 15 -> 0.

        Returns
        -------
        int within [0, 15]
            Counter to send.

        """
        value = self._value
        self._value = (value + 1) % COUNTER_MODULUS
        return value


def _check_counter(value, name):
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) \
            or not 0 <= value < COUNTER_MODULUS:
        raise ValveConfigError('%s=%r is not an integer within [0, %d]'
                               % (name, value, COUNTER_MODULUS - 1))


class E2EChecker:
    """
    Receiver-side E2E state machine of one (message, node); rules in the module docstring.

    Parameters
    ----------
    max_delta : int within [1, 14], optional
        Largest counter increment still in sequence (default 1: no frame may be lost);
        ``max_delta - 1`` frames may be lost between two accepted ones.
    resync_frames : int >= 1, optional
        Consecutive in-sequence frames needed after INITIAL or WRONG_SEQUENCE before a frame
        is VALID (default 1).
    timeout_s : float > 0, optional
        Time without a VALID frame after which the stream is NO_DATA [s]; None (default)
        disables the timeout.

    Attributes
    ----------
    status : E2EStatus
        Classification of the last frame, or NO_DATA after a timeout and before any frame.
    counts : dict of E2EStatus to int
        Number of frames given each status (NO_DATA: number of timeouts declared).
    lost_frames : int
        Frames the counter says were lost between VALID or SYNC frames (sum of
        ``delta - 1``).

    Raises
    ------
    poppet_valve_ros.errors.ValveConfigError
        If a parameter is out of range.

    Examples
    --------
    >>> checker = E2EChecker(timeout_s=0.01)
    >>> [checker.check(True, c, now=0.001 * c).name for c in (3, 4, 4, 6, 7)]
    ['INITIAL', 'VALID', 'REPEATED', 'WRONG_SEQUENCE', 'VALID']
    >>> checker.check(False, 8, now=0.008).name
    'WRONG_CRC'
    >>> checker.check_timeout(now=0.1)
    True

    """

    def __init__(self, *, max_delta=1, resync_frames=1, timeout_s=None):
        if isinstance(max_delta, bool) or not isinstance(max_delta, numbers.Integral) \
                or not 1 <= max_delta <= MAX_DELTA_LIMIT:
            raise ValveConfigError('max_delta=%r is not an integer within [1, %d]'
                                   % (max_delta, MAX_DELTA_LIMIT))
        if isinstance(resync_frames, bool) or not isinstance(resync_frames, numbers.Integral) \
                or resync_frames < 1:
            raise ValveConfigError('resync_frames=%r is not an integer >= 1' % (resync_frames,))
        if timeout_s is not None and (isinstance(timeout_s, bool)
                                      or not isinstance(timeout_s, numbers.Real)
                                      or not math.isfinite(timeout_s) or timeout_s <= 0):
            raise ValveConfigError('timeout_s=%r is not None or a finite number > 0 [s]'
                                   % (timeout_s,))
        self._max_delta = int(max_delta)
        self._resync_frames = int(resync_frames)
        self._timeout_s = None if timeout_s is None else float(timeout_s)
        self.counts = {status: 0 for status in E2EStatus}
        self.lost_frames = 0
        self.reset()

    @property
    def max_delta(self):
        """Largest counter increment still in sequence (int)."""
        return self._max_delta

    @property
    def resync_frames(self):
        """In-sequence frames needed after INITIAL or WRONG_SEQUENCE before VALID (int)."""
        return self._resync_frames

    @property
    def timeout_s(self):
        """NO_DATA timeout [s] (float, or None if disabled)."""
        return self._timeout_s

    @property
    def reference(self):
        """Counter the next frame is compared with (int within [0, 15], or None)."""
        return self._reference

    @property
    def timed_out(self):
        """Whether the stream is NO_DATA after having had a frame (bool)."""
        return self._timed_out

    def reset(self):
        """Forget the reference and the timer: the next frame is INITIAL (counts are kept)."""
        self._reference = None
        self._pending = 0
        self._t_ref = None
        self._timed_out = False
        self.status = E2EStatus.NO_DATA

    def check_timeout(self, now):
        """
        Declare NO_DATA if no VALID frame arrived for longer than ``timeout_s``.

        Parameters
        ----------
        now : float
            Current time on the clock the frames are stamped with [s] (e.g. monotonic).

        Returns
        -------
        bool
            True if the stream is timed out (NO_DATA) at ``now``; always False without a
            timeout or before the first frame.

        """
        if self._timeout_s is None or self._t_ref is None:
            return False
        if not self._timed_out and now - self._t_ref > self._timeout_s:
            self._timed_out = True
            self._reference = None
            self._pending = 0
            self.status = E2EStatus.NO_DATA
            self.counts[E2EStatus.NO_DATA] += 1
        return self._timed_out

    def check(self, crc_ok, counter, now):
        """
        Classify one received frame.

        Parameters
        ----------
        crc_ok : bool
            Whether the frame's E2E CRC matched the receiver's data id.
        counter : int within [0, 15] or None
            The frame's E2E counter; ignored (may be None) if ``crc_ok`` is False.
        now : float
            Receive time of the frame [s], on the clock of :meth:`check_timeout`.

        Returns
        -------
        E2EStatus
            The classification; only VALID frames carry data to be used.

        Raises
        ------
        poppet_valve_ros.errors.ValveConfigError
            If ``crc_ok`` is True and ``counter`` is not an integer within [0, 15].

        """
        self.check_timeout(now)
        if not crc_ok:
            status = E2EStatus.WRONG_CRC
        else:
            _check_counter(counter, 'counter')
            if self._reference is None:
                status = E2EStatus.INITIAL
                self._reference = counter
                self._pending = self._resync_frames
                self._t_ref = now
                self._timed_out = False
            else:
                delta = (counter - self._reference) % COUNTER_MODULUS
                if delta == 0:
                    status = E2EStatus.REPEATED
                elif delta <= self._max_delta:
                    self._reference = counter
                    self.lost_frames += delta - 1
                    if self._pending > 1:
                        self._pending -= 1
                        status = E2EStatus.SYNC
                    else:
                        self._pending = 0
                        status = E2EStatus.VALID
                        self._t_ref = now
                        self._timed_out = False
                else:
                    status = E2EStatus.WRONG_SEQUENCE
                    self._reference = counter
                    self._pending = self._resync_frames
        self.status = status
        self.counts[status] += 1
        return status
