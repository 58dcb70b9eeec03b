# SPDX-License-Identifier: Apache-2.0
"""ROS message -> ordered dict / YAML, with the semantics of rosidl_runtime_py.

``message_to_yaml`` prints what ``ros2 topic echo`` prints (rosidl_runtime_py's
``message_to_yaml``): fields in .msg order, nested messages as indented mappings, arrays
as block sequences, sequences and strings longer than ``truncate_length`` cut with a
trailing ``'...'`` item (or suffix), ``no_arr`` / ``no_str`` abbreviations, float NaN as
``.nan`` so that ``yaml.safe_load`` reads every document back.
"""

import array
from collections import OrderedDict
import sys
from typing import Any, Optional

import numpy
import yaml

try:  # rosidl_parser ships with the rclpy wheels; guard anyway for the abbreviations.
    import rosidl_parser.definition as _defs
except ImportError:  # pragma: no cover
    _defs = None

#: ros2cli's default ``--truncate-length``.
DEFAULT_TRUNCATE_LENGTH = 128


class _OrderedDumper(yaml.SafeDumper):
    """A safe dumper that keeps the order of OrderedDict keys."""


def _represent_ordereddict(dumper: yaml.SafeDumper, data: OrderedDict) -> yaml.nodes.Node:
    items = [(dumper.represent_data(k), dumper.represent_data(v)) for k, v in data.items()]
    return yaml.nodes.MappingNode('tag:yaml.org,2002:map', items)


_OrderedDumper.add_representer(OrderedDict, _represent_ordereddict)


def _type_name(value_type: Any) -> str:
    if _defs is None:
        return 'unknown'
    if isinstance(value_type, _defs.BasicType):
        return value_type.typename
    if isinstance(value_type, _defs.AbstractString):
        return 'string'
    if isinstance(value_type, _defs.AbstractWString):
        return 'wstring'
    if isinstance(value_type, _defs.NamedType):
        return value_type.name
    if isinstance(value_type, _defs.NamespacedType):
        return '/'.join(value_type.namespaced_name())
    return 'unknown'


def _abbreviate_array(value: Any, field_type: Any) -> str:
    if _defs is None:
        return 'unknown'
    name = _type_name(field_type.value_type)
    if isinstance(field_type, _defs.Array):
        return f'<array type: {name}[{field_type.size}]>'
    if isinstance(field_type, _defs.BoundedSequence):
        return f'<sequence type: {name}[{field_type.maximum_size}], length: {len(value)}>'
    if isinstance(field_type, _defs.UnboundedSequence):
        return f'<sequence type: {name}, length: {len(value)}>'
    return 'unknown'


def _convert(
    value: Any,
    *,
    field_type: Any = None,
    truncate_length: Optional[int] = None,
    no_arr: bool = False,
    no_str: bool = False,
) -> Any:
    kw = {'truncate_length': truncate_length, 'no_arr': no_arr, 'no_str': no_str}
    if isinstance(value, bytes):
        if truncate_length is not None and len(value) > truncate_length:
            return ''.join(chr(c) for c in value[:truncate_length]) + '...'
        return ''.join(chr(c) for c in value)
    if isinstance(value, str):
        if no_str:
            return f'<string length: <{len(value)}>>'
        if truncate_length is not None and len(value) > truncate_length:
            return value[:truncate_length] + '...'
        return value
    if isinstance(value, (list, tuple, array.array, numpy.ndarray)):
        if no_arr and field_type is not None:
            return _abbreviate_array(value, field_type)
        if isinstance(value, numpy.ndarray):
            items = value.tolist()
        elif isinstance(value, array.array):
            items = value.tolist()
        else:
            items = list(value)
        if truncate_length is not None and len(items) > truncate_length:
            return [_convert(v, **kw) for v in items[:truncate_length]] + ['...']
        return [_convert(v, **kw) for v in items]
    if isinstance(value, dict):
        return OrderedDict((_convert(k), _convert(v, **kw)) for k, v in value.items())
    if isinstance(value, numpy.number):
        return value.item()
    if isinstance(value, numpy.bool_):
        return bool(value)
    if isinstance(value, (bool, float, int)) or value is None:
        return value
    return message_to_ordereddict(value, **kw)


def message_to_ordereddict(msg: Any, *, truncate_length: Optional[int] = None,
                           no_arr: bool = False, no_str: bool = False) -> OrderedDict:
    """Convert a ROS message to an OrderedDict in .msg field order.

    Parameters
    ----------
    msg : ROS message
        Any rosidl-generated Python message.
    truncate_length : int, optional
        Cut strings and sequences longer than this (``None``: no cut).
    no_arr : bool
        Replace array and sequence fields by ``<sequence type: ..., length: N>``.
    no_str : bool
        Replace string fields by ``<string length: <N>>``.

    Returns
    -------
    OrderedDict
        Field name -> converted value (nested messages are OrderedDicts).
    """
    result = OrderedDict()
    fields = msg.get_fields_and_field_types().keys()
    for name, field_type in zip(fields, msg.SLOT_TYPES):
        result[name] = _convert(
            getattr(msg, name, None), field_type=field_type,
            truncate_length=truncate_length, no_arr=no_arr, no_str=no_str)
    return result


def message_to_yaml(msg: Any, *, truncate_length: Optional[int] = None, no_arr: bool = False,
                    no_str: bool = False, flow_style: bool = False) -> str:
    """Convert a ROS message to the YAML text ``ros2 topic echo`` prints.

    Parameters
    ----------
    msg, truncate_length, no_arr, no_str
        As for :func:`message_to_ordereddict`.
    flow_style : bool
        Flow style instead of block style.

    Returns
    -------
    str
        The YAML document (ending in a newline, without the ``---`` separator).
    """
    return yaml.dump(
        message_to_ordereddict(
            msg, truncate_length=truncate_length, no_arr=no_arr, no_str=no_str),
        Dumper=_OrderedDumper, allow_unicode=True, width=sys.maxsize,
        default_flow_style=flow_style, sort_keys=False)


def message_to_csv(msg: Any, *, truncate_length: Optional[int] = None, no_arr: bool = False,
                   no_str: bool = False) -> str:
    """Convert a ROS message to one line of comma-separated values (``echo --csv``).

    Parameters
    ----------
    msg, truncate_length, no_arr, no_str
        As for :func:`message_to_ordereddict`.

    Returns
    -------
    str
        The values, depth first, in field order.
    """
    def to_string(val: Any, field_type: Any = None) -> str:
        if isinstance(val, (list, tuple, array.array, numpy.ndarray)):
            if no_arr and field_type is not None:
                return _abbreviate_array(val, field_type)
            parts = []
            for i, v in enumerate(val):
                if truncate_length is not None and i >= truncate_length:
                    parts.append('...')
                    break
                parts.append(to_string(v))
            return ','.join(parts)
        if isinstance(val, (bool, bytes, float, int, str, numpy.number)):
            if no_str and isinstance(val, str):
                val = f'<string length: <{len(val)}>>'
            elif isinstance(val, (bytes, str)):
                if truncate_length is not None and len(val) > truncate_length:
                    val = val[:truncate_length] + (b'...' if isinstance(val, bytes) else '...')
            return str(val)
        return message_to_csv(
            val, truncate_length=truncate_length, no_arr=no_arr, no_str=no_str)

    fields = msg.get_fields_and_field_types().keys()
    return ','.join(
        to_string(getattr(msg, name), field_type)
        for name, field_type in zip(fields, msg.SLOT_TYPES))
