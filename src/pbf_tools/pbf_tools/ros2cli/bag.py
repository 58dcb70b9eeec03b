# SPDX-License-Identifier: Apache-2.0
"""``ros2 bag record|play|info`` on rosbag2 bags in MCAP storage (see :mod:`pbf_tools.bag`)."""

import argparse
import signal
import sys
import threading
from typing import Any

from pbf_tools.ros2cli.common import CliError


def add_parser(commands: Any) -> None:
    """Add the ``bag`` command and its verbs to the ``ros2`` parser.

    Parameters
    ----------
    commands : argparse._SubParsersAction
        The ``ros2`` sub-parsers.
    """
    from pbf_tools import bag

    top = commands.add_parser('bag', help='Various rosbag related sub-commands')
    top.set_defaults(_parser=top)
    verbs = top.add_subparsers(
        dest='verb', metavar='Call `ros2 bag <command> -h` for more detailed usage.')

    p = verbs.add_parser('record', help='Record ROS data to a bag')
    p.add_argument('topics', nargs='*', help='List of topics to record')
    p.add_argument('-a', '--all', action='store_true',
                   help='Record all topics (hidden ones with --include-hidden-topics)')
    p.add_argument('--include-hidden-topics', action='store_true',
                   help='Record also hidden topics (with --all)')
    p.add_argument('-o', '--output',
                   help='Destination of the bag directory (default: rosbag2_<date>-<time>)')
    p.add_argument('-s', '--storage', default='mcap', choices=('mcap',),
                   help='Storage identifier (only mcap)')
    p.add_argument('--compression', default='zstd', choices=bag.COMPRESSION_CHOICES,
                   help='MCAP chunk compression (default: %(default)s)')
    p.add_argument('--node-name', default='rosbag2_recorder',
                   help='Name of the recorder node (default: %(default)s)')
    p.set_defaults(func=record_main)

    p = verbs.add_parser('play', help='Play back ROS data from a bag')
    p.add_argument('bag_path', help='Bag to open')
    p.add_argument('-r', '--rate', type=float, default=1.0,
                   help='Rate at which to play back messages; 0 = as fast as possible '
                        '(default: %(default)s)')
    p.add_argument('--max-rate', action='store_true',
                   help='(pbf addition) play as fast as possible (same as --rate 0)')
    p.add_argument('--topics', nargs='+', help='Topics to replay (default: all)')
    p.add_argument('--wait-for-subscribers', type=float, default=2.0, metavar='SECONDS',
                   help='(pbf addition) wait up to SECONDS for a subscriber on every played '
                        'topic before the first message; 0 = do not wait '
                        '(default: %(default)s)')
    p.add_argument('--wait-for-all-acked', type=float, default=5.0, metavar='SECONDS',
                   help='After the last message, wait up to SECONDS for reliable '
                        'subscribers to acknowledge everything (default: %(default)s)')
    p.add_argument('--linger', type=float, default=0.0, metavar='SECONDS',
                   help='(pbf addition) keep publishing latched (transient-local) topics for '
                        'late subscribers SECONDS after playback (default: %(default)s)')
    p.add_argument('--node-name', default='rosbag2_player',
                   help='Name of the player node (default: %(default)s)')
    p.set_defaults(func=play_main)

    p = verbs.add_parser('info', help='Print information about a bag to the screen')
    p.add_argument('bag_path', help='Bag to open')
    p.add_argument('-s', '--storage', default='mcap', choices=('mcap',),
                   help='Storage identifier (only mcap)')
    p.add_argument('-v', '--verbose', action='store_true',
                   help='(pbf addition) also print the offered QoS profiles stored per topic')
    p.set_defaults(func=info_main)


def _stop_on_signals(stop: threading.Event) -> None:
    def handler(_signum: int, _frame: Any) -> None:
        stop.set()
    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def record_main(args: argparse.Namespace) -> int:
    """Record until SIGINT / SIGTERM, then close the bag."""
    from pbf_tools import bag

    if not args.topics and not args.all:
        raise CliError('ros2 bag record: give topics to record or --all')
    out = args.output or bag.default_bag_name()
    stop = threading.Event()
    _stop_on_signals(stop)

    def subscribed(topic: str, msgtype: str) -> None:
        sys.stderr.write(f"[INFO] [{args.node_name}]: Subscribed to topic '{topic}' "
                         f'[{msgtype}]\n')
        sys.stderr.flush()

    sys.stderr.write(f"[INFO] [{args.node_name}]: Recording to '{out}'...\n")
    sys.stderr.flush()
    try:
        result = bag.record(
            args.topics, out, stop, all_topics=args.all, compression=args.compression,
            node_name=args.node_name, include_hidden=args.include_hidden_topics,
            on_subscribed=subscribed)
    except bag.BagError as exc:
        raise CliError(f'ros2 bag record: {exc}') from None
    sys.stderr.write(f'[INFO] [{args.node_name}]: Recording stopped; {result.message_count} '
                     f"messages written to '{out}'\n")
    return 0


def play_main(args: argparse.Namespace) -> int:
    """Play a bag."""
    from pbf_tools import bag

    rate = 0.0 if args.max_rate else args.rate
    if rate < 0:
        raise CliError('ros2 bag play: --rate must be >= 0')
    stop = threading.Event()
    _stop_on_signals(stop)
    try:
        result = bag.play(
            args.bag_path, rate=rate, topics=args.topics, stop_event=stop,
            wait_for_subscribers=args.wait_for_subscribers,
            ack_timeout=args.wait_for_all_acked, linger=args.linger,
            node_name=args.node_name)
    except bag.BagError as exc:
        raise CliError(f'ros2 bag play: {exc}') from None
    if result.waited_for:
        sys.stderr.write(f'[WARN] [{args.node_name}]: no subscriber appeared within '
                         f'{args.wait_for_subscribers:g} s on: {", ".join(result.waited_for)}\n')
    return 130 if result.stopped else 0


def info_main(args: argparse.Namespace) -> int:
    """Print a bag summary."""
    from pbf_tools import bag

    try:
        info = bag.bag_info(args.bag_path)
    except bag.BagError as exc:
        raise CliError(f'ros2 bag info: {exc}') from None
    print(bag.format_info(info))
    if args.verbose:
        for t in info.topics:
            print(f'{t.name}:')
            for q in t.offered_qos:
                print(f'  - {q.reliability.name} {q.durability.name} '
                      f'{q.history.name}({q.depth})')
    return 0
