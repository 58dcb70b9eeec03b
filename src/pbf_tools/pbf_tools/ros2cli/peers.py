# SPDX-License-Identifier: Apache-2.0
"""Test peers ``pbf_msg_talker`` / ``pbf_msg_listener``: every pbf_interfaces message type.

The talker publishes one deterministic sample of each type (:func:`sample_messages`) on
``pbf_test/<type>`` (relative names, so ``--ros-args -r __ns:=/x`` moves them) with
:data:`pbf_tools.qos.LATCHED_QOS`; the listener receives them, prints each as a YAML
document (full length) preceded by a ``# type: pkg/msg/Name`` line, checks the values
against the same samples and exits 0 only when every type arrived intact.
"""

import argparse
import math
import sys
import time
from typing import Any, Callable, Dict, List, Optional

TYPES = ('VoxelGrid', 'MeltPoolFrame', 'LayerJob', 'LayerDone', 'VoxelMap', 'PowerTable')
NAN = float('nan')


def topic_for(name: str) -> str:
    """Return the (relative) test topic of a type name, e.g. ``pbf_test/voxel_map``."""
    snake = ''.join('_' + c.lower() if c.isupper() else c for c in name).lstrip('_')
    return f'pbf_test/{snake}'


def sample_messages() -> Dict[str, Any]:
    """Return one deterministic message of every pbf_interfaces type, NaNs included.

    Returns
    -------
    dict
        Type name (e.g. ``'VoxelMap'``) -> message.
    """
    from builtin_interfaces.msg import Time
    from pbf_interfaces.msg import (
        LayerDone, LayerJob, MeltPoolFrame, PowerTable, VoxelGrid, VoxelMap)
    from sensor_msgs.msg import Image
    from std_msgs.msg import Header

    def header(sec: int, frame: str) -> Header:
        return Header(stamp=Time(sec=sec, nanosec=123456789), frame_id=frame)

    grid = VoxelGrid(origin_x=-1.5, origin_y=2.25, voxel_size=0.5, nx=4, ny=3)
    values = [0.25 * i for i in range(12)]
    values[5] = NAN
    pixels = bytes((7 * i + i // 64) % 256 for i in range(64 * 64))
    image = Image(header=header(10, 'camera'), height=64, width=64, encoding='mono8',
                  is_bigendian=0, step=64, data=pixels)
    power = [150.0 + i for i in range(12)]
    power[0] = NAN
    return {
        'VoxelGrid': grid,
        'MeltPoolFrame': MeltPoolFrame(
            header=header(10, 'camera'), layer=3, sample=41, image=image, x=NAN, y=-0.75,
            power=195.5),
        'LayerJob': LayerJob(
            header=header(11, 'plate'), layer=3, job_path='/tmp/run/jobs/layer_0003.xml',
            sha256='ab' * 32, num_samples=2000, sample_rate=2000.0, grid=grid),
        'LayerDone': LayerDone(
            header=header(12, 'plate'), layer=3, samples_sent=2000, job_sha256='cd' * 32),
        'VoxelMap': VoxelMap(
            header=header(13, 'plate'), layer=3, feature='area', unit='px', grid=grid,
            values=values, counts=list(range(100, 112)), samples_received=1990,
            samples_expected=2000),
        'PowerTable': PowerTable(
            header=header(14, 'plate'), layer=4, grid=grid, power=power,
            nominal_power=195.0, min_power=100.0, max_power=300.0),
    }


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def same_message(a: Any, b: Any) -> bool:
    """Compare two messages field by field (NaN equals NaN)."""
    from pbf_tools.msgyaml import message_to_ordereddict
    return _same(_plain(message_to_ordereddict(a)), _plain(message_to_ordereddict(b)))


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_plain(v) for v in value]
    return value


def _parse(argv: Optional[List[str]], description: str) -> argparse.Namespace:
    from rclpy.utilities import remove_ros_args
    p = argparse.ArgumentParser(description=description)
    p.add_argument('--timeout', type=float, default=30.0,
                   help='give up after this many seconds (default: %(default)s)')
    return p.parse_args(remove_ros_args(argv if argv is not None else sys.argv)[1:])


def _run_peer(argv: Optional[List[str]], node_name: str, body: Callable[[Any, Any], int]) -> int:
    """Run ``body(node, context)`` on a node of its own context; return its exit code.

    130 on Ctrl-C or an external shutdown; the node and the context are closed in any case.
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import ExternalShutdownException

    context = Context()
    rclpy.init(args=argv if argv is not None else sys.argv, context=context)
    node = None
    try:
        node = rclpy.create_node(node_name, context=context)
        return body(node, context)
    except (KeyboardInterrupt, ExternalShutdownException):
        return 130
    finally:
        if node is not None:
            node.destroy_node()
        context.try_shutdown()


def talker_main(argv: Optional[List[str]] = None) -> int:
    """Publish every sample once a subscriber is matched on every topic, then exit."""
    from rclpy.duration import Duration

    from pbf_tools import qos

    args = _parse(argv, 'Publish one sample of every pbf_interfaces message type.')

    def talk(node, context) -> int:
        samples = sample_messages()
        pubs = {name: node.create_publisher(type(msg), topic_for(name), qos.LATCHED_QOS)
                for name, msg in samples.items()}
        deadline = time.monotonic() + args.timeout
        while not all(p.get_subscription_count() > 0 for p in pubs.values()):
            if time.monotonic() > deadline:
                sys.stderr.write('pbf_msg_talker: no listener on every topic\n')
                return 1
            time.sleep(0.01)
        for name, msg in samples.items():
            pubs[name].publish(msg)
        for p in pubs.values():
            p.wait_for_all_acked(Duration(seconds=args.timeout))
        print(f'published {len(samples)} messages', flush=True)
        return 0

    return _run_peer(argv, 'pbf_msg_talker', talk)


def listener_main(argv: Optional[List[str]] = None) -> int:
    """Receive every sample, print it as YAML and check it; exit 0 when all match."""
    from rclpy.executors import SingleThreadedExecutor

    from pbf_tools import qos
    from pbf_tools.msgyaml import message_to_yaml

    args = _parse(argv, 'Receive and check one sample of every pbf_interfaces type.')

    def listen(node, context) -> int:
        received: Dict[str, Any] = {}
        samples = sample_messages()
        for name, msg in samples.items():
            node.create_subscription(
                type(msg), topic_for(name),
                lambda m, n=name: received.setdefault(n, m), qos.LATCHED_QOS)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        deadline = time.monotonic() + args.timeout
        while len(received) < len(samples) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
        bad = []
        for name in TYPES:
            if name not in received:
                bad.append(f'{name}: not received')
                continue
            print(f'# type: pbf_interfaces/msg/{name}')
            print(message_to_yaml(received[name]), end='---\n')
            if not same_message(received[name], samples[name]):
                bad.append(f'{name}: values differ')
        sys.stdout.flush()
        if bad:
            sys.stderr.write('pbf_msg_listener: ' + '; '.join(bad) + '\n')
            return 1
        return 0

    return _run_peer(argv, 'pbf_msg_listener', listen)
