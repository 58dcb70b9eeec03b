# SPDX-License-Identifier: Apache-2.0
"""``ros2 topic list|echo|hz|info|type``."""

import argparse
import math
import sys
import time
from typing import Any, Callable, List, Optional

from pbf_tools.ros2cli.common import (
    cli_node, CliError, discover, get_message_class, hidden, LIST_SPIN_TIME, spin_time_arg)

DEFAULT_SPIN_TIME = 3.0
DEFAULT_TYPE_WAIT = 4.0


def add_parser(commands: Any) -> None:
    """Add the ``topic`` command and its verbs to the ``ros2`` parser.

    Parameters
    ----------
    commands : argparse._SubParsersAction
        The ``ros2`` sub-parsers.
    """
    from pbf_tools import msgyaml
    from pbf_tools import qos

    top = commands.add_parser('topic', help='Various topic related sub-commands')
    top.set_defaults(_parser=top)
    verbs = top.add_subparsers(
        dest='verb', metavar='Call `ros2 topic <command> -h` for more detailed usage.')

    p = verbs.add_parser('list', help='Output a list of available topics')
    p.add_argument('-t', '--show-types', action='store_true',
                   help='Additionally show the topic type')
    p.add_argument('-c', '--count-topics', action='store_true',
                   help='Only display the number of topics discovered')
    p.add_argument('--include-hidden-topics', action='store_true',
                   help='Consider hidden topics as well')
    spin_time_arg(p, LIST_SPIN_TIME, whole=True)
    p.set_defaults(func=list_main)

    p = verbs.add_parser('echo', help='Output messages from a topic')
    p.add_argument('topic_name', help="Name of the ROS topic to listen to (e.g. '/chatter')")
    p.add_argument('message_type', nargs='?',
                   help="Type of the ROS message (e.g. 'pbf_interfaces/msg/VoxelMap'); "
                        'discovered from the graph when omitted')
    p.add_argument('--qos-profile', choices=('sensor_data', 'default'), default=None,
                   help='Base QoS profile (default: sensor_data, adapted to the publishers)')
    p.add_argument('--qos-depth', type=int, help='Queue size setting to subscribe with')
    p.add_argument('--qos-history', choices=qos.HISTORY_CHOICES,
                   help='History of samples setting to subscribe with')
    p.add_argument('--qos-reliability', choices=qos.RELIABILITY_CHOICES,
                   help='Quality of service reliability setting to subscribe with '
                        '(default: reliable when every publisher is reliable)')
    p.add_argument('--qos-durability', choices=qos.DURABILITY_CHOICES,
                   help='Quality of service durability setting to subscribe with '
                        '(default: transient_local when every publisher is)')
    p.add_argument('--csv', action='store_true', help='Output all recursive fields separated '
                                                      'by commas (e.g. for plotting)')
    p.add_argument('--field', help="Echo a selected field of a message, e.g. 'grid.nx'")
    p.add_argument('-f', '--full-length', action='store_true',
                   help='Output all elements for arrays, bytes, and string with a length '
                        "> '--truncate-length', by default they are truncated after "
                        "'--truncate-length' elements with '...'")
    p.add_argument('-l', '--truncate-length', type=int,
                   default=msgyaml.DEFAULT_TRUNCATE_LENGTH,
                   help='The length to truncate arrays, bytes, and string to '
                        '(default: %(default)s)')
    p.add_argument('--no-arr', action='store_true', help="Don't print array fields of messages")
    p.add_argument('--no-str', action='store_true',
                   help="Don't print string fields of messages")
    p.add_argument('--flow-style', action='store_true',
                   help='Print collections in the block style (not available with csv format)')
    p.add_argument('--raw', action='store_true',
                   help='Echo the raw binary representation')
    spin_time_arg(p, DEFAULT_TYPE_WAIT)
    p.add_argument('--once', action='store_true',
                   help='Print the first message received and then exit')
    p.add_argument('--timeout', type=float, default=None,
                   help='(pbf addition) fail when no message arrives within TIMEOUT seconds')
    p.set_defaults(func=echo_main)

    p = verbs.add_parser('hz', help='Print the average publishing rate to screen')
    p.add_argument('topic_name', help="Name of the ROS topic to listen to (e.g. '/chatter')")
    p.add_argument('-w', '--window', type=int, default=10000,
                   help='window size, in # of messages, for calculating rate '
                        '(default: %(default)s)')
    p.add_argument('--qos-reliability', choices=qos.RELIABILITY_CHOICES,
                   help='Quality of service reliability setting to subscribe with')
    p.add_argument('--duration', type=float, default=None,
                   help='(pbf addition) stop after DURATION seconds')
    spin_time_arg(p, DEFAULT_TYPE_WAIT)
    p.set_defaults(func=hz_main)

    p = verbs.add_parser('info', help='Print information about a topic')
    p.add_argument('topic_name', help="Name of the ROS topic to get info (e.g. '/chatter')")
    p.add_argument('-v', '--verbose', action='store_true',
                   help='Prints detailed information like the node name, node namespace, '
                        'topic type, GUID and QoS Profile of the publishers and subscribers')
    spin_time_arg(p, LIST_SPIN_TIME, whole=True)
    p.set_defaults(func=info_main)

    p = verbs.add_parser('type', help="Print a topic's type")
    p.add_argument('topic_name', help="Name of the ROS topic to get type (e.g. '/chatter')")
    spin_time_arg(p, DEFAULT_SPIN_TIME)
    p.set_defaults(func=type_main)


def _expand(topic: str) -> str:
    if not topic:
        raise CliError('the topic name must not be empty')
    return topic if topic.startswith('/') else '/' + topic


def _wait_for(predicate: Callable[[], bool], timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.02)
    return True


def _topic_types(node: Any, topic: str, timeout: float) -> List[str]:
    found: List[str] = []

    def present() -> bool:
        for name, types in node.get_topic_names_and_types():
            if name == topic and types:
                found[:] = types
                return True
        return False

    _wait_for(present, timeout)
    return found


def list_main(args: argparse.Namespace) -> int:
    """Print the topics of the graph."""
    with cli_node('_ros2cli_topic_list') as node:
        discover(args.spin_time)
        topics = sorted(
            (n, t) for n, t in node.get_topic_names_and_types()
            if args.include_hidden_topics or not hidden(n))
    if args.count_topics:
        print(len(topics))
        return 0
    for name, types in topics:
        print(f'{name} [{", ".join(types)}]' if args.show_types else name)
    return 0


def type_main(args: argparse.Namespace) -> int:
    """Print the type(s) of a topic."""
    topic = _expand(args.topic_name)
    with cli_node('_ros2cli_topic_type') as node:
        types = _topic_types(node, topic, args.spin_time)
    if not types:
        raise CliError(f"Unknown topic '{topic}'")
    for t in types:
        print(t)
    return 0


def info_main(args: argparse.Namespace) -> int:
    """Print type, publisher and subscription counts (and endpoints with ``-v``)."""
    topic = _expand(args.topic_name)
    with cli_node('_ros2cli_topic_info') as node:
        # the counts are a listing: the whole wait (common.discover; during a demo a count
        # taken once the topic was found said 0 publishers of /pbf/melt_pool)
        discover(args.spin_time)
        types = _topic_types(node, topic, 0.0)
        if not types:
            raise CliError(f"Unknown topic '{topic}'")

        def named() -> bool:
            infos = (node.get_publishers_info_by_topic(topic)
                     + node.get_subscriptions_info_by_topic(topic))
            return all(i.node_name != '_NODE_NAME_UNKNOWN_' for i in infos)

        if args.verbose:  # node names arrive after the endpoints
            _wait_for(named, min(args.spin_time, 1.5))
        pubs = node.get_publishers_info_by_topic(topic)
        subs = node.get_subscriptions_info_by_topic(topic)
    sep = '\n' if args.verbose else ''
    print(f'Type: {"; ".join(types)}{sep}')
    print(f'Publisher count: {len(pubs)}{sep}')
    if args.verbose:
        for info in pubs:
            print(info, end='\n\n')
    print(f'Subscription count: {len(subs)}{sep}')
    if args.verbose:
        for info in subs:
            print(info, end='\n\n')
    return 0


def _field(msg: Any, path: Optional[str]) -> Any:
    if not path:
        return msg
    value = msg
    for part in path.split('.'):
        try:
            value = getattr(value, part)
        except AttributeError:
            raise CliError(f"Invalid field value '{path}'") from None
    return value


def echo_main(args: argparse.Namespace) -> int:
    """Subscribe to a topic and print each message as a YAML document."""
    from rclpy.experimental import EventsExecutor
    import yaml

    from pbf_tools import msgyaml
    from pbf_tools import qos

    topic = _expand(args.topic_name)
    cls = get_message_class(args.message_type) if args.message_type else None
    truncate = None if args.full_length else args.truncate_length
    if truncate is not None and truncate < 0:
        raise CliError('--truncate-length must be >= 0')
    with cli_node('_ros2cli_echo') as node:
        if cls is None:
            types = _topic_types(node, topic, args.spin_time)
            if not types:
                raise CliError(f"Could not determine the type for the passed topic '{topic}'")
            cls = get_message_class(types[0])
        else:
            # Give discovery a bounded chance so the QoS can follow the publishers.
            _wait_for(lambda: bool(node.get_publishers_info_by_topic(topic)), args.spin_time)
        offered = [i.qos_profile for i in node.get_publishers_info_by_topic(topic)]
        base = qos.PLAY_DEFAULT_QOS if args.qos_profile == 'default' else qos.ECHO_QOS
        try:
            profile = qos.profile_from_args(
                base, offered, reliability=args.qos_reliability,
                durability=args.qos_durability, history=args.qos_history,
                depth=args.qos_depth)
        except ValueError as exc:
            raise CliError(str(exc)) from None
        state = {'count': 0}
        out = sys.stdout

        def callback(msg: Any) -> None:
            if args.once and state['count']:
                return
            state['count'] += 1
            if args.raw:
                out.write(f'{msg!r}\n---\n')
            else:
                value = _field(msg, args.field)
                if args.csv:
                    if hasattr(value, 'get_fields_and_field_types'):
                        text = msgyaml.message_to_csv(
                            value, truncate_length=truncate, no_arr=args.no_arr,
                            no_str=args.no_str)
                    else:
                        text = str(value)
                    out.write(text + '\n')
                else:
                    if hasattr(value, 'get_fields_and_field_types'):
                        text = msgyaml.message_to_yaml(
                            value, truncate_length=truncate, no_arr=args.no_arr,
                            no_str=args.no_str, flow_style=args.flow_style)
                    else:
                        text = yaml.safe_dump(
                            msgyaml._convert(value, truncate_length=truncate),
                            width=sys.maxsize, default_flow_style=args.flow_style)
                    out.write(text + '---\n')
            out.flush()

        node.create_subscription(cls, topic, callback, profile, raw=args.raw)
        executor = EventsExecutor(context=node.context)
        executor.add_node(node)
        start = time.monotonic()
        try:
            while node.context.ok():
                if args.once and state['count']:
                    break
                if args.timeout is not None and not state['count'] \
                        and time.monotonic() - start > args.timeout:
                    raise CliError(f"No message received on '{topic}' within "
                                   f'{args.timeout:g} s')
                executor.spin_once(timeout_sec=0.1)
        finally:
            executor.shutdown(timeout_sec=1.0)
    return 0


def hz_main(args: argparse.Namespace) -> int:
    """Print the average rate of a topic every second."""
    from rclpy.experimental import EventsExecutor

    from pbf_tools import qos

    topic = _expand(args.topic_name)
    if args.window < 2:
        raise CliError('--window must be >= 2')
    with cli_node('_ros2cli_hz') as node:
        types = _topic_types(node, topic, args.spin_time)
        if not types:
            raise CliError(f"Could not determine the type for the passed topic '{topic}'")
        cls = get_message_class(types[0])
        offered = [i.qos_profile for i in node.get_publishers_info_by_topic(topic)]
        profile = qos.profile_from_args(qos.ECHO_QOS, offered,
                                        reliability=args.qos_reliability)
        stamps: List[float] = []

        def callback(_data: bytes) -> None:
            stamps.append(time.monotonic())
            if len(stamps) > args.window + 1:
                del stamps[:len(stamps) - args.window - 1]

        node.create_subscription(cls, topic, callback, profile, raw=True)
        executor = EventsExecutor(context=node.context)
        executor.add_node(node)
        start = time.monotonic()
        next_print = start + 1.0
        try:
            while node.context.ok():
                now = time.monotonic()
                if args.duration is not None and now - start >= args.duration:
                    break
                if now >= next_print:
                    next_print = now + 1.0
                    _print_rate(stamps)
                executor.spin_once(timeout_sec=0.05)
        finally:
            executor.shutdown(timeout_sec=1.0)
    return 0


def _print_rate(stamps: List[float]) -> None:
    if len(stamps) < 2:
        print('no new messages', flush=True)
        return
    deltas = [b - a for a, b in zip(stamps, stamps[1:])]
    mean = sum(deltas) / len(deltas)
    if mean <= 0:
        return
    std = math.sqrt(sum((d - mean) ** 2 for d in deltas) / len(deltas))
    print(f'average rate: {1.0 / mean:.3f}\n'
          f'\tmin: {min(deltas):.3f}s max: {max(deltas):.3f}s std dev: {std:.5f}s '
          f'window: {len(stamps)}', flush=True)
