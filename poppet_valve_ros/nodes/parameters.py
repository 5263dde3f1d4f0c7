"""
Declarative parameter specs of the nodes, in the manner of generate_parameter_library.

Each node module holds one :class:`ParameterSpec` named ``PARAMETERS``: a list of
:class:`Param` (name, type, default, SI unit, range or choices, changeable at run time or
not, description), the only place where the node's parameters and their defaults are
written. The spec

- refuses, at start, an override the node does not declare (a typo such as
  ``-p kq:=5.0``, or an unknown key in ``--params-file``), naming the closest declared
  name (:meth:`ParameterSpec.check_overrides`);
- declares every parameter with a ``ParameterDescriptor`` (description with the unit,
  ``FloatingPointRange`` / ``IntegerRange``, ``read_only``), each with a value, so that
  the ``get_parameters`` service (``ros2 param dump``, ``ros2 param get``) answers every
  name (:meth:`ParameterSpec.declare`);
- validates a change in the on-set callback (type, finiteness, range, choices, and the
  node's cross-check), and hands it to the node only in the post-set callback, once the
  set succeeded (:meth:`ParameterSpec.attach`);
- renders the Markdown table of the node's parameters (:meth:`ParameterSpec.markdown_table`).

An empty list default (``table.rows``) is declared with its type and the value ``[]``.
rcl's parameter file parser reads ``[]`` as a parameter without a value: such an override
is taken as "not given", and the parameter keeps its default, so a dumped ``[]`` loads
back as ``[]``.
"""

from collections.abc import Mapping
from dataclasses import dataclass
import difflib

import numpy as np
from poppet_valve_ros.errors import ValveConfigError
from rcl_interfaces.msg import FloatingPointRange
from rcl_interfaces.msg import IntegerRange
from rcl_interfaces.msg import ParameterDescriptor
from rcl_interfaces.msg import SetParametersResult
from rclpy.parameter import Parameter

#: Upper bound of a range that has none (a ``FloatingPointRange`` needs one; finite, so
#: that an infinite value is out of range).
UNBOUNDED = 1.0e12
#: Parameter type name -> rclpy type.
TYPES = {
    'bool': Parameter.Type.BOOL,
    'int': Parameter.Type.INTEGER,
    'double': Parameter.Type.DOUBLE,
    'string': Parameter.Type.STRING,
    'bool_array': Parameter.Type.BOOL_ARRAY,
    'int_array': Parameter.Type.INTEGER_ARRAY,
    'double_array': Parameter.Type.DOUBLE_ARRAY,
    'string_array': Parameter.Type.STRING_ARRAY,
}
#: Parameters that rclpy declares on every node itself; overrides of them are allowed.
RCLPY_PARAMETERS = ('use_sim_time', 'start_type_description_service')
#: Prefixes of the parameters that rclpy reads itself (QoS overrides of topics).
RCLPY_PREFIXES = ('qos_overrides.',)
_ELEMENT = {'bool': 'bool', 'int': 'int', 'double': 'double', 'string': 'string',
            'bool_array': 'bool', 'int_array': 'int', 'double_array': 'double',
            'string_array': 'string'}


def _type_error(kind, value):
    """Return why ``value`` is not of the parameter type ``kind``, or None."""
    element = _ELEMENT[kind]

    def fits(v):
        if element == 'bool':
            return isinstance(v, bool)
        if element == 'int':
            return isinstance(v, int) and not isinstance(v, bool)
        if element == 'double':
            return isinstance(v, float)
        return isinstance(v, str)

    if kind.endswith('_array'):
        if isinstance(value, (str, bytes)) or not hasattr(value, '__len__'):
            return f'is not a list ({kind})'
        if not all(fits(v) for v in value):
            return f'holds values that are not {element}s ({kind})'
        return None
    return None if fits(value) else f'is not a {kind}'


@dataclass(frozen=True)
class Param:
    """
    One node parameter.

    Parameters
    ----------
    name : str
        Parameter name (dots nest it in a parameter file).
    type : str
        One of :data:`TYPES`.
    default : object
        Default value, of that type (floats for doubles); ``[]`` only for a parameter
        changeable at run time.
    description : str
        What it is, without the unit.
    unit : str
        SI unit, ``''`` where none.
    range : tuple of (float, float), optional
        Inclusive bounds of a number, or of every element of a number array.
    choices : tuple of str, optional
        Allowed values of a string.
    runtime : bool
        Changeable while the node runs; otherwise read-only after start.

    """

    name: str
    type: str
    default: object
    description: str
    unit: str = ''
    range: tuple = None
    choices: tuple = None
    runtime: bool = False

    def __post_init__(self):
        if self.type not in TYPES:
            raise ValveConfigError(f'parameter {self.name}: unknown type {self.type!r}')
        if self.is_empty_array and not self.runtime:
            # Declared as typed-and-unset, then set to []: a read-only one cannot be set.
            raise ValveConfigError(f'parameter {self.name}: an empty default needs runtime')
        reason = self.check(self.default)
        if reason is not None:
            raise ValveConfigError(f'default of {reason}')

    @property
    def rclpy_type(self):
        """Return the ``rclpy.parameter.Parameter.Type``."""
        return TYPES[self.type]

    @property
    def is_empty_array(self):
        """Tell whether the default is an empty list."""
        return self.type.endswith('_array') and len(self.default) == 0

    @property
    def text(self):
        """Return the description with the unit in brackets."""
        return f'{self.description} [{self.unit}]' if self.unit else self.description

    def descriptor(self):
        """Return the ``ParameterDescriptor`` (description, range, read-only)."""
        descriptor = ParameterDescriptor(description=self.text, read_only=not self.runtime)
        if self.choices:
            descriptor.additional_constraints = 'one of: ' + ', '.join(self.choices)
        if self.range is not None and self.type == 'int':
            descriptor.integer_range = [IntegerRange(
                from_value=int(self.range[0]), to_value=int(self.range[1]), step=1)]
        elif self.range is not None and self.type == 'double':
            descriptor.floating_point_range = [FloatingPointRange(
                from_value=float(self.range[0]), to_value=float(self.range[1]), step=0.0)]
        elif self.range is not None:
            descriptor.additional_constraints = (
                f'every value within [{self.range[0]:g}, {self.range[1]:g}]')
        return descriptor

    def check(self, value):
        """
        Return why ``value`` is refused (type, finiteness, range, choices), or None.

        The reason names the parameter and the value.
        """
        reason = _type_error(self.type, value)
        if reason is not None:
            return f'{self.name}={_short(value)} {reason}'
        if self.choices and value not in self.choices:
            return f'{self.name}={value!r} is not one of {", ".join(self.choices)}'
        if _ELEMENT[self.type] not in ('int', 'double'):
            return None
        values = np.asarray(value if self.type.endswith('_array') else [value], dtype=float)
        bad = ~np.isfinite(values)
        if bad.any():
            if self.type.endswith('_array'):
                at = int(np.argmax(bad))
                return (f'{self.name}={_short(value)} holds a non-finite value '
                        f'({values[at]!r} at index {at})')
            return f'{self.name}={value!r} is not finite'
        if self.range is not None:
            low, high = self.range
            out = (values < low) | (values > high)
            if out.any():
                at = int(np.argmax(out))
                where = f' (index {at}: {values[at]!r})' if self.type.endswith('_array') \
                    else ''
                return (f'{self.name}={_short(value)} is out of range '
                        f'[{low:g}, {high:g}]{where}')
        return None


def _short(value):
    """Return the repr of a value, shortened for a long list."""
    if isinstance(value, (str, bytes)) or not hasattr(value, '__len__'):
        return repr(value)
    items = list(value)
    if len(items) <= 6:
        return repr(items)
    return '[' + ', '.join(repr(v) for v in items[:3]) + f', ... ({len(items)} values)]'


class ParameterSpec(Mapping):
    """
    The parameters of one node: a mapping name -> :class:`Param`, in declaration order.

    Parameters
    ----------
    parameters : sequence of Param
        The parameters.
    check : callable, optional
        Cross-check of a whole set of values, ``check(values) -> reason or None`` (e.g.
        the bridge's ``check_parameters``); runs at start and on every change.

    """

    def __init__(self, parameters, check=None):
        self._parameters = {}
        for param in parameters:
            if param.name in self._parameters:
                raise ValveConfigError(f'parameter {param.name} listed twice')
            self._parameters[param.name] = param
        self._check = check

    def __getitem__(self, name):
        return self._parameters[name]

    def __iter__(self):
        return iter(self._parameters)

    def __len__(self):
        return len(self._parameters)

    def defaults(self):
        """Return ``{name: default}`` (lists copied)."""
        return {name: list(p.default) if isinstance(p.default, list) else p.default
                for name, p in self._parameters.items()}

    def validate(self, values, names=None):
        """
        Return why a set of values is refused, or None.

        Parameters
        ----------
        values : dict
            Values by name (parameters missing from it are not checked).
        names : iterable of str, optional
            The names to check one by one (default: all in ``values``); the cross-check
            always sees every value.

        """
        for name in (values if names is None else names):
            param = self._parameters.get(name)
            if param is not None and name in values:
                reason = param.check(values[name])
                if reason is not None:
                    return reason
        if self._check is not None:
            return self._check(values)
        return None

    def closest(self, name):
        """Return the declared name closest to ``name`` (difflib), or None."""
        close = difflib.get_close_matches(name, list(self._parameters), n=1, cutoff=0.5)
        return close[0] if close else None

    def unknown_reason(self, names, node_name):
        """Return why overrides of ``names`` are refused (unknown to the node), or None."""
        unknown = [n for n in names if n not in self._parameters
                   and n not in RCLPY_PARAMETERS and not n.startswith(RCLPY_PREFIXES)]
        if not unknown:
            return None
        parts = []
        for name in sorted(unknown):
            close = self.closest(name)
            parts.append(f'{name!r}' + (f' (did you mean {close!r}?)' if close else ''))
        return (f'{node_name}: unknown parameter {", ".join(parts)}: not declared by this '
                f'node (its parameters: {", ".join(self._parameters)})')

    def check_overrides(self, node):
        """
        Refuse the node's overrides that it does not declare, or that have the wrong type.

        The overrides are rclpy's ``node._parameter_overrides``: global ``--ros-args -p``,
        the ``--params-file`` entries for this node, and ``parameter_overrides=``.

        Raises
        ------
        ValveConfigError
            Naming the unknown key and the closest declared name, or the key whose value
            has the wrong type.

        """
        overrides = node._parameter_overrides
        name = node.get_fully_qualified_name()
        reason = self.unknown_reason(overrides, name)
        if reason is not None:
            raise ValveConfigError(reason)
        for key, override in overrides.items():
            param = self._parameters.get(key)
            if param is None:
                continue
            if override.type_ == Parameter.Type.NOT_SET:
                if param.type.endswith('_array'):
                    continue            # '[]' in a file: the default
                raise ValveConfigError(f'{name}: parameter {key} is given without a value')
            if override.type_ != param.rclpy_type:
                raise ValveConfigError(
                    f'{name}: parameter {key}={_short(override.value)} has the wrong type '
                    f'{override.type_.name}, expected {param.rclpy_type.name} ({param.type})')

    def declare(self, node):
        """
        Check the overrides, declare every parameter with its descriptor; return the values.

        Returns
        -------
        dict
            ``{name: value}`` of every parameter (overrides applied).

        Raises
        ------
        ValveConfigError
            An unknown or mistyped override (:meth:`check_overrides`), or values refused
            by the checks or the cross-check.
        rclpy.exceptions.InvalidParameterValueException
            A value outside its descriptor's range.

        """
        self.check_overrides(node)
        overrides = node._parameter_overrides
        values = {}
        for name, param in self._parameters.items():
            unset = name in overrides and overrides[name].type_ == Parameter.Type.NOT_SET
            if param.is_empty_array:
                declared = node.declare_parameter(name, param.rclpy_type, param.descriptor(),
                                                  ignore_override=unset)
                if declared.type_ == Parameter.Type.NOT_SET:
                    node.set_parameters([Parameter(name, param.rclpy_type, [])])
            else:
                node.declare_parameter(name, param.default, param.descriptor(),
                                       ignore_override=unset)
            values[name] = node.get_parameter(name).value
        reason = self.validate(values)
        if reason is not None:
            raise ValveConfigError(f'{node.get_fully_qualified_name()}: {reason}')
        return values

    def attach(self, node, values, check=None, apply=None):
        """
        Register the node's on-set (validation) and post-set (application) callbacks.

        Parameters
        ----------
        node : rclpy.node.Node
            The node, its parameters declared by :meth:`declare`.
        values : dict
            The node's current values (from :meth:`declare`); updated in place once a
            change succeeded, before ``apply`` is called.
        check : callable, optional
            The node's own check, ``check(candidate, names) -> reason or None``, with the
            values the change would give and the set of changed names; it must not change
            the node's state.
        apply : callable, optional
            ``apply(names)``: take the changed parameters into use (post-set: the change
            is already accepted and stored).

        """
        def on_set(parameters):
            changed = {p.name: p.value for p in parameters if p.name in self._parameters}
            if not changed:
                return SetParametersResult(successful=True)
            candidate = dict(values)
            candidate.update(changed)
            reason = self.validate(candidate, changed)
            if reason is None and check is not None:
                reason = check(candidate, set(changed))
            if reason is not None:
                return SetParametersResult(successful=False, reason=reason)
            return SetParametersResult(successful=True)

        def post_set(parameters):
            changed = {p.name: p.value for p in parameters if p.name in self._parameters}
            if not changed:
                return
            values.update(changed)
            if apply is not None:
                apply(set(changed))

        node.add_on_set_parameters_callback(on_set)
        node.add_post_set_parameters_callback(post_set)
        return on_set, post_set

    def markdown_table(self):
        """Return the Markdown table of the parameters (one row each, declaration order)."""
        lines = ['| Parameter | Type | Default | Unit | Range | Run time changeable | '
                 'Description |', '|---|---|---|---|---|---|---|']
        for param in self._parameters.values():
            if param.choices:
                bounds = ', '.join(f'`{c}`' for c in param.choices)
            elif param.range is not None:
                bounds = f'[{_number(param.range[0])}, {_number(param.range[1])}]'
            else:
                bounds = ''
            cells = [f'`{param.name}`', param.type, _markdown_default(param.default),
                     param.unit, bounds, 'yes' if param.runtime else 'no',
                     param.description]
            lines.append('| ' + ' | '.join(c.replace('|', '\\|') for c in cells) + ' |')
        return '\n'.join(lines) + '\n'


def _number(value):
    return str(value) if isinstance(value, int) else f'{value:g}'


def _markdown_default(value):
    if isinstance(value, bool):
        return '`true`' if value else '`false`'
    if isinstance(value, str):
        return f"`'{value}'`" if value else "`''`"
    if isinstance(value, (int, float)):
        return f'`{value!r}`'
    return '`[' + ', '.join(repr(v) for v in value) + ']`'
