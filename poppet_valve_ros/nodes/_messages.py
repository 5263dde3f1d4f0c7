"""
Message conversions shared by the controller and ilc nodes (no node, no maths).

Trial record on ``controller/trial`` (``std_msgs/Float64MultiArray``), one message per trial
(rclpy has no intra-process path or loaned messages)::

    data[0]  trial id                      layout.data_offset = 8 (these header values)
    data[1]  dP_init [Pa]                  layout.dim[0]: label 'reference:<name>', size 6
    data[2]  sample period [s]                         or 7, stride 6 n or 7 n (rows: f, e,
                                                       r, p, q, u and g)
    data[3]  valid flag (1.0 valid, 0.0)   layout.dim[1]: label 'samples' or
    data[4]  kp [A/m]                                     'samples;faults:<r1>; <r2>',
    data[5]  ki [A/(m s)]                                 size n, stride n
    data[6]  kd [A s/m]
    data[7]  td [s]
    data[8 : 8 + n]        feedforward f [A]
    data[8 + n : 8 + 2n]   error e = y_ref - y [m]
    data[8 + 2n : 8 + 3n]  reference y_ref [m]
    data[8 + 3n : 8 + 4n]  upstream pressure p [Pa] (absolute)
    data[8 + 4n : 8 + 5n]  mass flow q [kg/s], the flow sensor's reading (NaN: none)
    data[8 + 5n : 8 + 6n]  coil current command u [A]
    data[8 + 6n : 8 + 7n]  the part g of f that rows of the reference's own added [A]
                           (size 7 only: a trial that ran with them)

so ``data[8:]`` is the 6 x n (or 7 x n) row-major array of the trial (the reference lets
the ilc node fit the generalising feedforward of any reference; pressure, flow and current
serve the identification of the flow characteristic and the air force, and the mass-flow
evaluation; the flow sensor sends at its own rate, so most samples of q are NaN; g lets
the ilc node learn those rows from the part they added). A message of size 3 (without p,
q and u) or 2 (without the reference too) is read with those unknown (NaN). The faults
that made the trial invalid travel with it in the label of ``dim[1]``, and the PID gains
of eq. (8) the trial ran with (``data[4:8]``) tell the ilc node which ``C_FB`` enters its
learning filter L of eq. (10). A message of another header length (an older layout) is
refused.

Valve-loop mode: the controller's trial program on ``valve/trial_program`` and the valve's
log on ``valve/trial_log`` (both ``Float64MultiArray``, the fields of
:class:`~poppet_valve_ros.valve_loop.blocks.TrialProgram` and
:class:`~poppet_valve_ros.valve_loop.blocks.TrialLog` in SI units)::

    program: data_offset 13: program_id, sample_rate_hz, kp, ki, kd, td, current_limit_a,
             dither_amplitude_a, dither_frequency_hz, dp_init_pa, telemetry_decimation,
             log_mass_flow (1: the log is to carry the flow sensor's readings, else 0),
             follow_friction (1: the valve adds the friction's change its hold probed);
             dim[0] 'program' size 2 (rows: reference [m], feedforward [A]) or 4 (and
             stiffness [A/m], pressure gain [A/Pa]; a row all NaN: that term off),
             dim[1] 'samples' size n (the bridge adds the valve's boot id)
    log:     data_offset 6: program_id, boot_id, faults, trial_counter, sample_rate_hz,
             dp_init_pa; dim[0] 'log' size 5 (rows: reference [m], position [m],
             feedforward [A], current [A], upstream pressure [Pa]) or 6 (and the flow
             sensor's readings [kg/s], NaN where none arrived), dim[1] 'samples' size n
"""

import math

from diagnostic_msgs.msg import DiagnosticArray
from diagnostic_msgs.msg import DiagnosticStatus
from diagnostic_msgs.msg import KeyValue
import numpy as np
from poppet_valve_ros.controllers.control_loop import TrialRecord
from poppet_valve_ros.controllers.pid import PidGains
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.valve_loop import blocks
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_msgs.msg import MultiArrayDimension

#: Joint name of the poppet, as in ``valve/state``.
JOINT = 'poppet'
#: Header values before the arrays of a trial message.
HEADER_VALUES = 8
_REFERENCE = 'reference:'
_SAMPLES = 'samples'
_FAULTS = ';faults:'


def pack_trial(record):
    """Return the ``Float64MultiArray`` of a :class:`TrialRecord` (layout above)."""
    n = len(record.error)
    rows = 6 if record.profile_part is None else 7
    msg = Float64MultiArray()
    msg.layout.data_offset = HEADER_VALUES
    faults = (_FAULTS + '; '.join(record.faults)) if record.faults else ''
    msg.layout.dim = [
        MultiArrayDimension(label=_REFERENCE + record.reference_name, size=rows,
                            stride=rows * n),
        MultiArrayDimension(label=_SAMPLES + faults, size=n, stride=n)]
    data = np.empty(HEADER_VALUES + rows * n)
    gains = record.gains
    data[:HEADER_VALUES] = (record.trial_id, record.dp_init_pa,
                            1.0 / record.sample_rate_hz, 1.0 if record.is_valid else 0.0,
                            gains.kp, gains.ki, gains.kd, gains.td)
    data[HEADER_VALUES:HEADER_VALUES + n] = record.feedforward
    data[HEADER_VALUES + n:HEADER_VALUES + 2 * n] = record.error
    data[HEADER_VALUES + 2 * n:HEADER_VALUES + 3 * n] = record.reference
    data[HEADER_VALUES + 3 * n:HEADER_VALUES + 4 * n] = record.upstream_pressure
    data[HEADER_VALUES + 4 * n:HEADER_VALUES + 5 * n] = (np.nan if record.mass_flow is None
                                                         else record.mass_flow)
    data[HEADER_VALUES + 5 * n:HEADER_VALUES + 6 * n] = record.current
    if rows == 7:
        data[HEADER_VALUES + 6 * n:] = record.profile_part
    msg.data = data.tolist()
    return msg


def unpack_trial(msg):
    """
    Rebuild a :class:`TrialRecord` from a trial message (the position not carried: NaN).

    Raises
    ------
    ValveConfigError
        When the layout is not the one above, or the gains are not valid gains.

    """
    dims = msg.layout.dim
    if (len(dims) != 2 or msg.layout.data_offset != HEADER_VALUES
            or dims[0].size not in (2, 3, 6, 7)
            or not dims[0].label.startswith(_REFERENCE)
            or not dims[1].label.startswith(_SAMPLES)):
        raise ValveConfigError('controller/trial message does not have the trial layout')
    n, rows = dims[1].size, dims[0].size
    data = np.asarray(msg.data, dtype=float)
    if data.size != HEADER_VALUES + rows * n or n == 0:
        raise ValveConfigError(f'trial message holds {data.size} values, expected '
                               f'{HEADER_VALUES} + {rows} * {n}')
    trial_id, dp_init, period, valid, kp, ki, kd, td = data[:HEADER_VALUES]
    gains = PidGains(float(kp), float(ki), float(kd), float(td))
    label = dims[1].label
    faults = label[label.index(_FAULTS) + len(_FAULTS):].split('; ') if _FAULTS in label \
        else []
    if valid < 0.5 and not faults:
        faults = ['marked invalid']
    ff = data[HEADER_VALUES:HEADER_VALUES + n].copy()
    err = data[HEADER_VALUES + n:HEADER_VALUES + 2 * n].copy()
    empty = np.full(n, np.nan)

    def row(i):
        return data[HEADER_VALUES + i * n:HEADER_VALUES + (i + 1) * n].copy() if i < rows \
            else empty.copy()
    return TrialRecord(int(trial_id), float(dp_init), 1.0 / float(period),
                       dims[0].label[len(_REFERENCE):], row(2), empty.copy(), err, ff,
                       row(5), row(3), faults, gains, row(4), row(6) if rows == 7 else None)


_PROGRAM_HEADER = ('program_id', 'sample_rate_hz', 'kp', 'ki', 'kd', 'td', 'current_limit_a',
                   'dither_amplitude_a', 'dither_frequency_hz', 'dp_init_pa',
                   'telemetry_decimation', 'log_mass_flow', 'follow_friction')
_LOG_HEADER = ('program_id', 'boot_id', 'faults', 'trial_counter', 'sample_rate_hz',
               'dp_init_pa')
_INTEGER_FIELDS = ('program_id', 'boot_id', 'faults', 'trial_counter', 'telemetry_decimation',
                   'log_mass_flow', 'follow_friction')


def _pack_rows(label, header, rows):
    n = len(rows[0])
    msg = Float64MultiArray()
    msg.layout.data_offset = len(header)
    msg.layout.dim = [MultiArrayDimension(label=label, size=len(rows), stride=len(rows) * n),
                      MultiArrayDimension(label=_SAMPLES, size=n, stride=n)]
    data = np.empty(len(header) + len(rows) * n)
    data[:len(header)] = header
    data[len(header):] = np.concatenate([np.asarray(r, dtype=float) for r in rows])
    msg.data = data.tolist()
    return msg


def _unpack_rows(msg, label, names, sizes):
    """Return ``(header, rows)`` of a message of ``label`` with one of ``sizes`` rows."""
    dims = msg.layout.dim
    if (len(dims) != 2 or dims[0].label != label or dims[0].size not in sizes
            or dims[1].label != _SAMPLES or msg.layout.data_offset != len(names)):
        raise ValveConfigError(f'message does not have the {label} layout')
    rows, n = dims[0].size, dims[1].size
    data = np.asarray(msg.data, dtype=float)
    if data.size != len(names) + rows * n or n == 0:
        raise ValveConfigError(f'{label} message holds {data.size} values, expected '
                               f'{len(names)} + {rows} * {n}')
    header = dict(zip(names, data[:len(names)].tolist()))
    for name in _INTEGER_FIELDS:
        if name in header:
            value = header[name]
            if not (math.isfinite(value) and value == int(value) and value >= 0):
                raise ValveConfigError(f'{label} {name}={value!r} is not a count')
            header[name] = int(value)
    return header, data[len(names):].reshape(rows, n)


def pack_program(program):
    """Return the ``valve/trial_program`` message of a TrialProgram (boot id left out)."""
    rows = [program.reference, program.feedforward]
    optional = [getattr(program, name) for name in blocks.PROGRAM_OPTIONAL]
    if any(row is not None for row in optional):
        rows += [np.full(len(program.reference), np.nan) if row is None else row
                 for row in optional]
    return _pack_rows('program', [float(getattr(program, name)) for name in _PROGRAM_HEADER],
                      rows)


def unpack_program(msg, boot_id):
    """
    Return the TrialProgram of a ``valve/trial_program`` message, meant for ``boot_id``.

    Raises
    ------
    ValveConfigError
        When the layout is not the one above or a count is not one.

    """
    header, rows = _unpack_rows(msg, 'program', _PROGRAM_HEADER,
                                (2, 2 + len(blocks.PROGRAM_OPTIONAL)))
    for flag in ('log_mass_flow', 'follow_friction'):
        if header[flag] > 1:
            raise ValveConfigError(f'program {flag}={header[flag]} is not 0 or 1')
        header[flag] = bool(header[flag])
    optional = {name: None if np.all(np.isnan(row)) else row
                for name, row in zip(blocks.PROGRAM_OPTIONAL, rows[2:])}
    return blocks.TrialProgram(boot_id=boot_id, reference=rows[0], feedforward=rows[1],
                               **header, **optional)


def pack_log(log):
    """Return the ``valve/trial_log`` message of a TrialLog."""
    header = [log.program_id, log.boot_id, int(log.faults), log.trial_counter,
              log.sample_rate_hz, log.dp_init_pa]
    names = blocks.LOG_CHANNELS + (() if log.mass_flow is None else blocks.LOG_OPTIONAL)
    return _pack_rows('log', header, [getattr(log, name) for name in names])


def unpack_log(msg):
    """
    Return the TrialLog of a ``valve/trial_log`` message.

    Raises
    ------
    ValveConfigError
        When the layout is not the one above, a count is not one or the fault bits unknown.

    """
    n_fixed = len(blocks.LOG_CHANNELS)
    header, rows = _unpack_rows(msg, 'log', _LOG_HEADER,
                                (n_fixed, n_fixed + len(blocks.LOG_OPTIONAL)))
    try:
        header['faults'] = blocks.LogFault(header['faults'])
    except ValueError:
        raise ValveConfigError(f'log fault bits {header["faults"]} unknown') from None
    return blocks.TrialLog(**header, **dict(zip(blocks.LOG_CHANNELS + blocks.LOG_OPTIONAL,
                                                rows)))


def joint_state(stamp, position, effort=None):
    """Return a one-joint ``JointState`` (joint ``poppet``) with ``stamp`` (None: zero)."""
    msg = JointState()
    if stamp is not None:
        msg.header.stamp = stamp
    msg.name = [JOINT]
    msg.position = [float(position)]
    if effort is not None:
        msg.effort = [float(effort)]
    return msg


def table_parameters(values):
    """
    Return rclpy ``Parameter`` objects of ``{name: value}``.

    Values are floats, or lists of floats, of ints or of strings (typed by their first
    element; an empty list is a double array).
    """
    out = []
    for name, value in values.items():
        if isinstance(value, (list, tuple)):
            first = value[0] if len(value) else 0.0
            if isinstance(first, str):
                out.append(Parameter(name, Parameter.Type.STRING_ARRAY, [str(v) for v in value]))
            elif isinstance(first, (int, np.integer)) and not isinstance(first, bool):
                out.append(Parameter(name, Parameter.Type.INTEGER_ARRAY,
                                     [int(v) for v in value]))
            else:
                out.append(Parameter(name, Parameter.Type.DOUBLE_ARRAY,
                                     [float(v) for v in value]))
        else:
            out.append(Parameter(name, Parameter.Type.DOUBLE, float(value)))
    return out


#: ``valve/status`` level names -> diagnostic_msgs/DiagnosticStatus levels.
STATUS_LEVELS = {'ok': DiagnosticStatus.OK, 'warn': DiagnosticStatus.WARN,
                 'error': DiagnosticStatus.ERROR}
#: Integer fields of ``valve/status`` (KeyValue pairs).
STATUS_COUNTS = ('boot_id', 'reboots', 'lost_samples', 'late_commands', 'stale_commands',
                 'watchdog_trips')
#: Text fields of ``valve/status`` (KeyValue pairs).
STATUS_TEXTS = ('liveness', 'firmware_state', 'fault_code', 'bus_state')


def pack_valve_status(status, stamp_ns, hardware_id):
    """
    Pack a :class:`~poppet_valve_ros.bridge.ValveStatus` as a ``valve/status`` message.

    One ``DiagnosticStatus`` named ``valve`` in a ``DiagnosticArray`` whose header stamp
    [ns, ROS system clock] says when the counts were taken.
    """
    values = [KeyValue(key=name, value=str(getattr(status, name)))
              for name in STATUS_TEXTS + STATUS_COUNTS]
    msg = DiagnosticArray(status=[DiagnosticStatus(
        level=STATUS_LEVELS[status.level], name='valve', message=status.message,
        hardware_id=hardware_id, values=values)])
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    return msg


def unpack_valve_status(msg):
    """
    Read a ``valve/status`` message.

    Returns
    -------
    tuple of (int, str, str, dict)
        Stamp [ns], level (``'ok'``, ``'warn'``, ``'error'``), message, and the fields of
        :data:`STATUS_TEXTS` (str) and :data:`STATUS_COUNTS` (int).

    Raises
    ------
    ValueError
        If the message is not a valve status (no ``valve`` entry, a missing or
        non-integer count).

    """
    entry = next((s for s in msg.status if s.name == 'valve'), None)
    if entry is None:
        raise ValueError('valve/status without a "valve" entry')
    values = {kv.key: kv.value for kv in entry.values}
    fields = {}
    for name in STATUS_TEXTS:
        fields[name] = values.get(name, '')
    for name in STATUS_COUNTS:
        try:
            fields[name] = int(values[name])
        except (KeyError, ValueError):
            raise ValueError(f'valve/status field {name!r} missing or not an integer: '
                             f'{values.get(name)!r}') from None
    level = {v: k for k, v in STATUS_LEVELS.items()}.get(entry.level, 'error')
    stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
    return stamp, level, entry.message, fields
