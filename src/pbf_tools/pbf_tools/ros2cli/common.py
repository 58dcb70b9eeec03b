# SPDX-License-Identifier: Apache-2.0
"""Shared pieces of the ``ros2`` verbs: errors, ament index, message types, nodes."""

from contextlib import contextmanager
import importlib
import os
import re
import time
from typing import Any, Callable, Iterator, List, Optional, Tuple

_TYPE_RE = re.compile(r'^([A-Za-z][A-Za-z0-9_]*)/(msg|srv|action)/([A-Za-z][A-Za-z0-9_]*)$')


class CliError(Exception):
    """A user-facing error: printed as one line on stderr, exit code 1."""


def ament_prefixes() -> List[str]:
    """Return the prefixes of ``AMENT_PREFIX_PATH``, in order.

    Returns
    -------
    list of str
        Existing directories only.
    """
    return [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep)
            if p and os.path.isdir(p)]


def package_prefix(package: str) -> str:
    """Find the install prefix of the ament package named ``package``.

    Returns
    -------
    str
        The first prefix holding ``share/ament_index/resource_index/packages/<package>``.

    Raises
    ------
    CliError
        When the package is in no prefix.
    """
    for prefix in ament_prefixes():
        marker = os.path.join(
            prefix, 'share', 'ament_index', 'resource_index', 'packages', package)
        if os.path.isfile(marker):
            return prefix
    raise CliError(f"Package '{package}' not found")


def list_packages() -> List[str]:
    """Return the names of every package in the ament index.

    Returns
    -------
    list of str
        Sorted, unique names.
    """
    names = set()
    for prefix in ament_prefixes():
        d = os.path.join(prefix, 'share', 'ament_index', 'resource_index', 'packages')
        if os.path.isdir(d):
            names.update(n for n in os.listdir(d) if not n.startswith('.'))
    return sorted(names)


def split_type(type_name: str) -> Tuple[str, str, str]:
    """Split ``pkg/msg/Name`` (``pkg/Name`` is accepted as ``pkg/msg/Name``).

    Parameters
    ----------
    type_name : str
        Interface type string.

    Returns
    -------
    tuple of str
        ``(package, kind, name)``.

    Raises
    ------
    CliError
        On a malformed type string.
    """
    parts = type_name.split('/')
    if len(parts) == 2:
        parts = [parts[0], 'msg', parts[1]]
    m = _TYPE_RE.match('/'.join(parts))
    if not m:
        raise CliError(
            f"Invalid type '{type_name}': expected 'package/msg/Name', "
            "e.g. 'pbf_interfaces/msg/VoxelMap'")
    return m.group(1), m.group(2), m.group(3)


def get_message_class(type_name: str) -> Any:
    """Import the Python class of a message type.

    Parameters
    ----------
    type_name : str
        ``pkg/msg/Name``.

    Returns
    -------
    type
        The rosidl-generated message class.

    Raises
    ------
    CliError
        When the type is malformed or cannot be imported.
    """
    package, kind, name = split_type(type_name)
    if kind != 'msg':
        raise CliError(f"'{type_name}' is not a message type")
    try:
        module = importlib.import_module(f'{package}.msg')
        cls = getattr(module, name)
    except (ImportError, AttributeError):
        raise CliError(f"The message type '{type_name}' is invalid") from None
    if not hasattr(cls, 'get_fields_and_field_types'):
        raise CliError(f"The message type '{type_name}' is invalid")
    return cls


def interface_path(type_name: str) -> str:
    """Return the path of an interface definition file (``share/PKG/msg/Name.msg``).

    Parameters
    ----------
    type_name : str
        ``pkg/msg/Name`` (or srv / action).

    Returns
    -------
    str
        The file path.

    Raises
    ------
    CliError
        When the package or file does not exist.
    """
    package, kind, name = split_type(type_name)
    prefix = package_prefix(package)
    path = os.path.join(prefix, 'share', package, kind, f'{name}.{kind}')
    if not os.path.isfile(path):
        raise CliError(f"Could not find the interface '{path}'")
    return path


@contextmanager
def cli_node(name: str, *, args: Optional[List[str]] = None) -> Iterator[Any]:
    """Host a node in a private rclpy Context for the length of one command.

    Parameters
    ----------
    name : str
        Node name (a unique suffix is added so concurrent commands do not clash).
    args : list of str, optional
        ROS arguments for the context.

    Yields
    ------
    rclpy.node.Node
        The node; destroyed and its context shut down on exit.
    """
    import rclpy

    from ..contexts import private_context

    context = private_context(args=args)
    node = None
    try:
        node = rclpy.create_node(
            f'{name}_{os.getpid()}', context=context, start_parameter_services=False,
            enable_rosout=False)
        yield node
    finally:
        if node is not None:
            node.destroy_node()
        context.try_shutdown()


def wait_until(predicate: Callable[[], bool], timeout: float, period: float = 0.02) -> bool:
    """Poll ``predicate`` until it is true or ``timeout`` seconds have passed.

    Parameters
    ----------
    predicate : callable
        Condition to wait for.
    timeout : float
        Upper bound in seconds.
    period : float
        Polling period in seconds.

    Returns
    -------
    bool
        The last value of the predicate.
    """
    deadline = time.monotonic() + timeout
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(period)


def hidden(name: str) -> bool:
    """Return True for a hidden topic or node name (a token starting with ``_``).

    Parameters
    ----------
    name : str
        Fully qualified name.

    Returns
    -------
    bool
        True when any token starts with an underscore.
    """
    return any(tok.startswith('_') for tok in name.split('/') if tok)


def spin_time_arg(p: Any, default: float, whole: bool = False, what: str = 'topic') -> None:
    """Add a verb's ``--spin-time`` option (the bounded discovery wait, no ros2 daemon here).

    Parameters
    ----------
    p : argparse.ArgumentParser
        The verb's parser.
    default : float
        Default seconds.
    whole : bool
        True for the verbs that wait all of it (:func:`discover`), False for those that stop
        once ``what`` is found.
    what : str
        What the verb looks for, for the help text.
    """
    p.add_argument(
        '--spin-time', type=float, default=default, metavar='SPIN_TIME',
        help=('Seconds to wait for discovery, all of which the command waits'
              if whole else f'Upper bound in seconds of the wait for the {what} to be discovered')
        + ' (there is no ros2 daemon here; default: %(default)s)')


def absolute_node_name(name: str) -> str:
    """Return ``name`` with a leading slash (ros2cli's node name convention).

    Parameters
    ----------
    name : str
        Node name as typed (``silc`` or ``/silc``).

    Returns
    -------
    str
        The fully qualified name.
    """
    return name if name.startswith('/') else '/' + name


def node_names(node: Any, include_hidden: bool = False) -> List[str]:
    """Return the sorted fully qualified names of the nodes in the graph.

    Parameters
    ----------
    node : rclpy.node.Node
        The command's node.
    include_hidden : bool
        Keep hidden names (a token starting with ``_``, :func:`hidden`).

    Returns
    -------
    list of str
        Unique names such as ``/silc``.
    """
    names = set()
    for name, namespace in node.get_node_names_and_namespaces():
        full = (namespace.rstrip('/') + '/' + name) if namespace else '/' + name
        if include_hidden or not hidden(full):
            names.add(full)
    return sorted(names)


LIST_SPIN_TIME = 4.0
"""Default ``--spin-time`` of ``ros2 node list`` and ``ros2 topic list`` [s] (:func:`discover`)."""


def discover(spin_time: float) -> None:
    """Give discovery the whole of ``spin_time`` seconds (the list verbs' bounded wait).

    Without a ros2 daemon a command sees only what it discovers itself. A quiet spell is no
    sign that discovery is complete: measured during a running ``pbf demo`` (2 busy cores),
    nodes kept appearing until 3.0 s after the command started (Fast DDS announces
    participants every 3 s; a missed first exchange waits for the next), and a command that
    returned after 0.3 s without a change listed all six nodes in 1 of 8 tries (1.0 s: 4 of
    8). So ``ros2 node list`` and ``ros2 topic list`` wait the full ``--spin-time``.

    Parameters
    ----------
    spin_time : float
        Seconds to wait (the graph is updated by the middleware's threads meanwhile).
    """
    time.sleep(max(0.0, float(spin_time)))
