"""
Lookup tables as ROS parameter values and as ROS 2 parameter files, without ROS.

A table travels as three parameters (``table.pressures_pa``, ``table.rows`` row-major,
``table.sample_rate_hz``), the rows of references' own as four (``profile_rows.*``,
:func:`profile_rows_from_parameters`), and they are saved as a parameter file in the standard form
``<node>: ros__parameters: table: {...}`` that ``controller --ros-args --params-file``
loads. Files are written atomically (temporary file in the same directory, fsync,
rename, fsync of the directory), so a reader (or a restart after ``kill -9``) sees either
the previous complete file or the new complete one, never a torn one. The YAML is
written here with the standard library only; floats always carry a ``.`` so that YAML
1.1 loaders (PyYAML, rcl's libyaml parser) read them as floats, never as strings.
"""

import math

import numpy as np

from poppet_valve_ros.atomic_file import write_atomically
from poppet_valve_ros.controllers.lookup_table import LookupTable
from poppet_valve_ros.errors import ValveConfigError

#: Parameter names of a table (prefix ``table.``).
PRESSURES = 'table.pressures_pa'
ROWS = 'table.rows'
RATE = 'table.sample_rate_hz'


def table_from_parameters(pressures_pa, rows, sample_rate_hz, n_samples=None,
                          current_limit=None):
    """
    Build a table from its parameter values.

    Parameters
    ----------
    pressures_pa : sequence of float
        Row pressures [Pa], strictly increasing; empty means no table.
    rows : sequence of float
        Rows flattened row-major [A]; empty means all-zero rows of ``n_samples``.
    sample_rate_hz : float
        Rate of the rows [Hz].
    n_samples : int, optional
        Samples per row when ``rows`` is empty.
    current_limit : float, optional
        Largest allowed ``|value|`` [A].

    Returns
    -------
    LookupTable or None
        ``None`` when ``pressures_pa`` is empty, or ``rows`` is empty without ``n_samples``.

    Raises
    ------
    ValveConfigError
        With the reason: unsorted pressures, a row length that does not divide, NaN,
        a value beyond the current limit, a bad rate.

    """
    p = [float(x) for x in pressures_pa]
    flat = np.asarray(list(rows), dtype=float)
    if not p:
        if flat.size:
            raise ValveConfigError(f'{ROWS} holds {flat.size} values but {PRESSURES} is empty')
        return None
    if flat.size == 0:
        if n_samples is None:
            return None
        return LookupTable(p, np.zeros((len(p), int(n_samples))), float(sample_rate_hz),
                           current_limit=current_limit)
    if flat.size % len(p):
        raise ValveConfigError(f'{ROWS} holds {flat.size} values, not a multiple of the '
                               f'{len(p)} pressures of {PRESSURES}')
    return LookupTable(p, flat.reshape(len(p), -1), float(sample_rate_hz),
                       current_limit=current_limit)


def table_to_parameters(table):
    """
    Return ``{name: value}`` of the three table parameters (plain floats and lists).

    Parameters
    ----------
    table : LookupTable
        The table.

    Returns
    -------
    dict
        ``table.pressures_pa`` [Pa], ``table.rows`` [A] row-major, ``table.sample_rate_hz``.

    """
    return {PRESSURES: [float(x) for x in table.pressures_pa],
            ROWS: [float(x) for x in table.rows.reshape(-1)],
            RATE: float(table.sample_rate_hz)}


def yaml_float(value):
    """
    Format a float so YAML 1.1 reads it back as a float, exactly (``repr`` digits).

    Raises
    ------
    ValveConfigError
        For NaN or infinity (a table never holds them).

    """
    value = float(value)
    if not math.isfinite(value):
        raise ValveConfigError(f'cannot write the non-finite value {value!r}')
    text = repr(value)
    if 'e' in text and '.' not in text:
        mantissa, exponent = text.split('e')
        text = f'{mantissa}.0e{exponent}'
    elif '.' not in text and 'e' not in text:
        text += '.0'
    return text


def _yaml_value(value):
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return yaml_float(value)
    if isinstance(value, str):
        return "'" + value.replace("'", "''") + "'"
    values = list(value)
    if not values:
        raise ValveConfigError('an empty list has no parameter type; leave it out')
    return '[' + ', '.join(_yaml_value(v) for v in values) + ']'


def parameter_file_text(node_name, parameters):
    """
    Render ``{dotted.name: value}`` as a ROS 2 parameter file for ``node_name``.

    Parameters
    ----------
    node_name : str
        Key of the node, e.g. ``controller``, ``/ns/controller`` or ``/**/controller``.
    parameters : dict
        Dotted parameter names to bool, int, float, str or non-empty lists of those.

    Returns
    -------
    str
        The YAML text, nested by the dots of the names.

    """
    tree = {}
    for name, value in parameters.items():
        node = tree
        *path, leaf = name.split('.')
        for part in path:
            node = node.setdefault(part, {})
        node[leaf] = value
    lines = [f"'{node_name}':", '  ros__parameters:']

    def emit(mapping, indent):
        for key in sorted(mapping):
            value = mapping[key]
            if isinstance(value, dict):
                lines.append(f'{" " * indent}{key}:')
                emit(value, indent + 2)
            else:
                lines.append(f'{" " * indent}{key}: {_yaml_value(value)}')

    emit(tree, 4)
    return '\n'.join(lines) + '\n'


def general_to_parameters(general):
    """
    Return the controller's ``general.*`` values of a generalising feedforward.

    ``general.pressures_pa`` [Pa] and ``general.weights`` (row-major, one row of
    ``basis.size`` weights per pressure) of a
    :class:`~poppet_valve_ros.controllers.basis_feedforward.BasisFeedforward`.
    """
    return {'general.pressures_pa': [float(p) for p in general.pressures_pa],
            'general.weights': [float(w) for w in np.asarray(general.weights).ravel()]}


#: Parameter names of the rows of references' own (prefix ``profile_rows.``).
PROFILE_REFERENCES = 'profile_rows.references'
PROFILE_PRESSURES = 'profile_rows.pressures_pa'
PROFILE_SAMPLES = 'profile_rows.samples'
PROFILE_ROWS = 'profile_rows.rows'


def profile_rows_from_parameters(references, pressures_pa, samples, rows, sample_rate_hz,
                                 current_limit=None):
    """
    Build the rows of references' own from their parameter values.

    Each named reference has a :class:`LookupTable` of its own over the shared pressures,
    learned by eq. (5) on what the generalising feedforward leaves in that reference's
    trials and interpolated by eq. (6).

    Parameters
    ----------
    references : sequence of str
        Names of the references (as in their trial records), unique; empty means none.
    pressures_pa : sequence of float
        Row pressures [Pa], strictly increasing, shared by every reference.
    samples : sequence of int
        Samples per row of each reference.
    rows : sequence of float
        For each reference in turn, its ``len(pressures_pa) x samples[i]`` rows row-major [A].
    sample_rate_hz : float
        Rate of the rows [Hz].
    current_limit : float, optional
        Largest allowed ``|value|`` [A].

    Returns
    -------
    dict
        ``name -> LookupTable`` (empty without references).

    Raises
    ------
    ValveConfigError
        With the reason: names repeated or empty, lengths that do not add up, and what
        :class:`LookupTable` refuses (unsorted pressures, NaN, beyond the current limit).

    """
    names = [str(name) for name in references]
    counts = [int(n) for n in samples]
    flat = np.asarray(list(rows), dtype=float)
    if not names:
        if counts or flat.size or list(pressures_pa):
            raise ValveConfigError(f'{PROFILE_REFERENCES} is empty but {PROFILE_SAMPLES}, '
                                   f'{PROFILE_ROWS} or {PROFILE_PRESSURES} are not')
        return {}
    if len(set(names)) != len(names) or not all(names):
        raise ValveConfigError(f'{PROFILE_REFERENCES} must name each reference once: {names}')
    if len(counts) != len(names) or min(counts) < 1:
        raise ValveConfigError(f'{PROFILE_SAMPLES} must give a length >= 1 for each of the '
                               f'{len(names)} references, got {counts}')
    p = [float(x) for x in pressures_pa]
    if not p:
        raise ValveConfigError(f'{PROFILE_PRESSURES} is empty')
    expected = len(p) * sum(counts)
    if flat.size != expected:
        raise ValveConfigError(f'{PROFILE_ROWS} holds {flat.size} values, expected '
                               f'{len(p)} pressures x {sum(counts)} samples = {expected}')
    out, start = {}, 0
    for name, n in zip(names, counts):
        block = flat[start:start + len(p) * n].reshape(len(p), n)
        start += len(p) * n
        try:
            out[name] = LookupTable(p, block, float(sample_rate_hz), current_limit=current_limit)
        except ValveConfigError as exc:
            raise ValveConfigError(f'the rows of {name}: {exc}') from exc
    return out


def profile_rows_to_parameters(profile_rows):
    """
    Return the four ``profile_rows.*`` values of ``{name: LookupTable}`` (shared pressures).

    Raises
    ------
    ValveConfigError
        When the tables do not share their pressures.

    """
    tables = list(profile_rows.values())
    pressures = [float(x) for x in tables[0].pressures_pa] if tables else []
    for name, table in profile_rows.items():
        if [float(x) for x in table.pressures_pa] != pressures:
            raise ValveConfigError(f'the rows of {name} are not at the pressures {pressures}')
    return {PROFILE_REFERENCES: [str(name) for name in profile_rows],
            PROFILE_PRESSURES: pressures,
            PROFILE_SAMPLES: [int(t.n_samples) for t in tables],
            PROFILE_ROWS: [float(x) for t in tables for x in t.rows.reshape(-1)]}


def write_table_file(path, table, node_name='controller', general=None, profile_rows=None):
    """
    Save ``table`` (and a generalising feedforward, rows of references' own) atomically.

    Parameters
    ----------
    path : str
        Target file; its directory must exist.
    table : LookupTable
        The table to save.
    node_name : str
        Key of the node in the file (the controller's name).
    general : BasisFeedforward, optional
        Saved as the controller's ``general.*`` too.
    profile_rows : dict, optional
        ``name -> LookupTable``, saved as the controller's ``profile_rows.*`` (none if empty).

    """
    parameters = table_to_parameters(table)
    if general is not None:
        parameters.update(general_to_parameters(general))
    if profile_rows:
        parameters.update(profile_rows_to_parameters(profile_rows))
    write_atomically(path, parameter_file_text(node_name, parameters))


def read_table_file(path, node_name=None, current_limit=None):
    """
    Load the table of a parameter file written by :func:`write_table_file`.

    ``rclpy.parameter.parameter_dict_from_yaml_file`` is not used: rclpy 7.1.6 turns each
    value back into text with ``str()`` and parses it again, so a list holding ``1e-05``
    (Python's spelling, not a YAML 1.1 float) comes back as one string. rcl's parser
    behind ``--params-file`` reads these files correctly.

    Parameters
    ----------
    path : str
        The file.
    node_name : str, optional
        Key of the node; ``None`` takes the only node in the file.
    current_limit : float, optional
        Largest allowed ``|value|`` [A].

    Returns
    -------
    LookupTable or None
        ``None`` when the file holds no ``table.rows``.

    Raises
    ------
    ValveConfigError
        When the file is not a parameter file of one node, or the table is invalid.

    """
    import yaml  # PyYAML comes with rclpy; imported here so the core needs only numpy

    with open(path, encoding='utf-8') as stream:
        content = yaml.safe_load(stream)
    if not isinstance(content, dict) or not content:
        raise ValveConfigError(f'{path} is not a ROS 2 parameter file')
    if node_name is None:
        if len(content) != 1:
            raise ValveConfigError(f'{path} holds several nodes {sorted(content)}: name one')
        node_name = next(iter(content))
    try:
        table = content[node_name]['ros__parameters']['table']
    except (KeyError, TypeError) as exc:
        raise ValveConfigError(f'{path} has no {node_name}: ros__parameters: table') from exc
    if not isinstance(table, dict) or 'rows' not in table:
        return None
    return table_from_parameters(table.get('pressures_pa', []), table['rows'],
                                 float(table.get('sample_rate_hz', 16_000.0)),
                                 current_limit=current_limit)


def read_profile_rows(path, node_name, sample_rate_hz, current_limit=None):
    """
    Load the rows of references' own of a file written by :func:`write_table_file`.

    Returns ``name -> LookupTable`` at ``sample_rate_hz`` [Hz] (empty when the file holds
    none); raises ValveConfigError when they are broken (or the file is not one of
    ``node_name``).
    """
    import yaml

    with open(path, encoding='utf-8') as stream:
        content = yaml.safe_load(stream)
    try:
        rows = content[node_name]['ros__parameters'].get('profile_rows') or {}
    except (KeyError, TypeError, AttributeError) as exc:
        raise ValveConfigError(f'{path} has no {node_name}: ros__parameters') from exc
    if not isinstance(rows, dict):
        raise ValveConfigError(f'{path}: profile_rows is not a mapping')
    return profile_rows_from_parameters(rows.get('references', []), rows.get('pressures_pa', []),
                                        rows.get('samples', []), rows.get('rows', []),
                                        sample_rate_hz, current_limit)
