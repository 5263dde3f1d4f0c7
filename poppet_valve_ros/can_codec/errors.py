"""Errors of the CAN codec: every rejected frame is a :class:`FrameError` with a ``cause``."""

from poppet_valve_ros.errors import ValveCommError

#: Causes of :class:`FrameDecodeError`, in the order the receive path checks them.
#: ``unknown_id``: the identifier is not one of the frames of the nodes served (or it is an
#: extended identifier); ``other_node``: it is a DBC frame of a node id not served (another
#: valve or regulator on a shared bus: counted, never used); ``wrong_length``: the data
#: length differs from the DBC message length; ``bad_crc``: the E2E CRC does not match (E2E
#: status WRONG_CRC); ``decode_error``:
#: the data is not bytes-like or cantools cannot decode it; ``out_of_range``: a signal lies
#: outside its DBC [min, max] or an enum signal has a value missing from its VAL_ table.
#: Only :meth:`~poppet_valve_ros.can_codec.protocol.ValveProtocol.receive` (stateful) adds
#: ``initial``, ``sync``, ``repeated`` and ``wrong_sequence`` (the E2E statuses of the same
#: names, see :mod:`poppet_valve_ros.can_codec.e2e`).
DECODE_CAUSES = ('unknown_id', 'other_node', 'wrong_length', 'bad_crc', 'decode_error',
                 'out_of_range', 'initial', 'sync', 'repeated', 'wrong_sequence')

#: Causes of :class:`FrameEncodeError`. ``out_of_range``: a value outside its DBC
#: [min, max] (values are never clipped); ``bad_value``: wrong type, NaN or infinite, or a
#: value missing from the signal's VAL_ table; ``unknown_node``: the frame's node id is not
#: one this protocol object serves for that message.
ENCODE_CAUSES = ('out_of_range', 'bad_value', 'unknown_node')


class FrameError(ValveCommError):
    """
    A CAN frame was rejected; ``cause`` says why.

    Parameters
    ----------
    cause : str
        Machine-readable reason, one of :data:`DECODE_CAUSES` or :data:`ENCODE_CAUSES`.
    reason : str
        Human-readable explanation quoting the offending value and its allowed range.
    arbitration_id : int, optional
        CAN identifier of the frame, if known.
    message_name : str, optional
        DBC message name of the frame, if known.
    node_id : int, optional
        Node id of the frame, if known.

    Attributes
    ----------
    cause : str
        As the parameter.
    arbitration_id : int or None
        As the parameter.
    message_name : str or None
        As the parameter.
    node_id : int or None
        As the parameter.

    """

    def __init__(self, cause, reason, *, arbitration_id=None, message_name=None,
                 node_id=None):
        super().__init__(reason)
        self.cause = cause
        self.arbitration_id = arbitration_id
        self.message_name = message_name
        self.node_id = node_id


class FrameDecodeError(FrameError):
    """
    A received frame was rejected by ``decode`` or ``receive``; ``cause`` in DECODE_CAUSES.

    Parameters
    ----------
    cause : str
        One of :data:`DECODE_CAUSES`.
    reason : str
        Human-readable explanation.
    e2e_status : poppet_valve_ros.can_codec.e2e.E2EStatus, optional
        E2E classification of the frame when the cause is an E2E one.
    **kwargs
        ``arbitration_id``, ``message_name``, ``node_id``, as for :class:`FrameError`.

    Attributes
    ----------
    e2e_status : poppet_valve_ros.can_codec.e2e.E2EStatus or None
        As the parameter.

    """

    def __init__(self, cause, reason, *, e2e_status=None, **kwargs):
        super().__init__(cause, reason, **kwargs)
        self.e2e_status = e2e_status


class FrameEncodeError(FrameError, ValueError):
    """
    A frame could not be encoded from the given values; ``cause`` in ENCODE_CAUSES.

    Also a ``ValueError``: the caller passed a bad value. Values outside the DBC range are
    rejected, never clipped.
    """
