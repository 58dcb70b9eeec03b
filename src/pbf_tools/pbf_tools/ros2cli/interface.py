# SPDX-License-Identifier: Apache-2.0
"""``ros2 interface show TYPE``: the .msg text with nested types expanded, as ros2cli."""

import argparse
import re
import sys
from typing import Any, Optional, Tuple

from pbf_tools.ros2cli.common import CliError, interface_path, split_type

_BUILTIN = {
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
    'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring'}
_SEPARATORS = ('---',)
_TYPE_RE = re.compile(r'^([A-Za-z][A-Za-z0-9_]*(?:/[A-Za-z][A-Za-z0-9_]*)?)')


def add_parser(commands: Any) -> None:
    """Add the ``interface`` command to the ``ros2`` parser.

    Parameters
    ----------
    commands : argparse._SubParsersAction
        The ``ros2`` sub-parsers.
    """
    top = commands.add_parser('interface', help='Show information about ROS interfaces')
    top.set_defaults(_parser=top)
    verbs = top.add_subparsers(
        dest='verb', metavar='Call `ros2 interface <command> -h` for more detailed usage.')
    p = verbs.add_parser('show', help='Output the interface definition')
    group = p.add_mutually_exclusive_group()
    group.add_argument('--all-comments', action='store_true',
                       help='Show all comments, including for nested interface definitions')
    group.add_argument('--no-comments', action='store_true',
                       help='Show no comments or whitespace')
    p.add_argument('type', help="Show an interface definition (e.g. 'pbf_interfaces/msg/"
                                "VoxelMap'); '-' reads it from stdin")
    p.set_defaults(func=show_main)


def _split_line(line: str) -> Tuple[str, Optional[str]]:
    """Split a definition line into (content, trailing comment or None)."""
    idx = line.find('#')
    if idx < 0:
        return line, None
    return line[:idx], line[idx:]


def _nested_type(content: str, package: str) -> Optional[str]:
    tokens = content.split()
    if len(tokens) < 2 or '=' in content:
        return None
    m = _TYPE_RE.match(tokens[0])
    if not m:
        return None
    base = m.group(1)
    if base in _BUILTIN:
        return None
    if base == 'Header':
        return 'std_msgs/msg/Header'
    if '/' in base:
        pkg, name = base.split('/')
        return f'{pkg}/msg/{name}'
    return f'{package}/msg/{base}'


def _show(type_name: str, comments: bool, nested_comments: bool, indent: int) -> None:
    package = split_type(type_name)[0]
    with open(interface_path(type_name), encoding='utf-8') as f:
        lines = [line.rstrip() for line in f]
    for line in lines:
        content, comment = _split_line(line)
        text = line
        if not comments:
            if not line.strip() or not content.strip():
                continue
            text = content.strip() if comment is not None else line
        if text:
            print('\t' * indent + text)
        else:
            print()
        nested = None if line.strip() in _SEPARATORS else _nested_type(content, package)
        if nested:
            _show(nested, nested_comments, nested_comments, indent + 1)


def show_main(args: argparse.Namespace) -> int:
    """Print an interface definition."""
    type_name = args.type
    if type_name == '-':
        type_name = sys.stdin.readline().strip()
    if not type_name:
        raise CliError('the passed value is empty')
    split_type(type_name)
    _show(type_name, not args.no_comments, args.all_comments, 0)
    return 0
