# SPDX-License-Identifier: Apache-2.0
"""``ros2 topic echo|list|info|hz``, ``node list`` and ``interface show`` against live topics."""

import threading

from pbf_tools import qos
from pbf_tools.msgyaml import message_to_ordereddict, message_to_yaml
from pbf_tools.ros2cli.peers import sample_messages
from pbf_tools.ros2cli.testing import domain_id_for, plain, popen_ros2, run_ros2, same
import pytest
import rclpy
from rclpy.context import Context
import yaml

pytestmark = pytest.mark.ros  # starts ROS 2 processes or nodes


@pytest.fixture(scope='module')
def graph():
    """Latched VoxelMap and MeltPoolFrame publishers in a private context and domain."""
    domain = domain_id_for(__name__)
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    node = rclpy.create_node('echo_test_publisher', context=context)
    samples = sample_messages()
    pubs = {}
    for name, topic in (('VoxelMap', '/pbf/voxel_map'), ('MeltPoolFrame', '/pbf/frame')):
        pubs[name] = node.create_publisher(type(samples[name]), topic, qos.LATCHED_QOS)
        pubs[name].publish(samples[name])
    try:
        yield {'domain': domain, 'node': node, 'samples': samples}
    finally:
        node.destroy_node()
        context.try_shutdown()


def _echo(graph, *args):
    proc = run_ros2('topic', 'echo', '--once', '--timeout', '20', *args,
                    domain_id=graph['domain'], timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.endswith('---\n')
    docs = [d for d in yaml.safe_load_all(proc.stdout) if d is not None]
    assert len(docs) == 1
    return proc.stdout, docs[0]


def test_echo_voxel_map_full_length(graph):
    text, doc = _echo(graph, '--full-length', '/pbf/voxel_map')
    msg = graph['samples']['VoxelMap']
    assert same(doc, plain(message_to_ordereddict(msg)))
    assert text == message_to_yaml(msg) + '---\n'
    assert list(doc) == ['header', 'layer', 'feature', 'unit', 'grid', 'values', 'counts',
                         'samples_received', 'samples_expected']
    assert '- .nan\n' in text
    assert doc['grid'] == {'origin_x': -1.5, 'origin_y': 2.25, 'voxel_size': 0.5,
                           'nx': 4, 'ny': 3}


def test_echo_melt_pool_frame_with_type_and_truncation(graph):
    msg = graph['samples']['MeltPoolFrame']
    pixels = list(bytes(msg.image.data))
    _, full = _echo(graph, '/pbf/frame', 'pbf_interfaces/msg/MeltPoolFrame', '--full-length')
    assert same(full, plain(message_to_ordereddict(msg)))
    assert full['image']['data'] == pixels
    # Default truncate length 128, like ros2cli: 128 items then '...'.
    text, short = _echo(graph, '/pbf/frame')
    assert short['image']['data'] == pixels[:128] + ['...']
    assert "  - '...'\n" in text
    assert short['x'] != short['x']  # NaN
    assert short['power'] == 195.5
    _, tiny = _echo(graph, '/pbf/frame', '-l', '3', '--qos-reliability', 'reliable',
                    '--qos-durability', 'transient_local', '--qos-depth', '1')
    assert tiny['image']['data'] == pixels[:3] + ['...']
    assert tiny['image']['encoding'] == 'mon...'
    _, noarr = _echo(graph, '/pbf/frame', '--no-arr')
    assert noarr['image']['data'] == '<sequence type: uint8, length: 4096>'
    _, field = _echo(graph, '/pbf/frame', '--field', 'image.width')
    assert field == 64


def test_list_info_node_list(graph):
    # topic list, topic info and node list wait their whole --spin-time (no daemon: see
    # pbf_tools.ros2cli.common.discover; the old quiet-spell rule with 3 s at most once saw
    # no node at all during a CI run)
    proc = run_ros2('topic', 'list', '-t', '--spin-time', '6', domain_id=graph['domain'])
    assert proc.returncode == 0, proc.stderr
    assert '/pbf/voxel_map [pbf_interfaces/msg/VoxelMap]' in proc.stdout.splitlines()
    assert '/pbf/frame [pbf_interfaces/msg/MeltPoolFrame]' in proc.stdout.splitlines()
    proc = run_ros2('topic', 'info', '-v', '--spin-time', '6', '/pbf/voxel_map',
                    domain_id=graph['domain'])
    assert proc.returncode == 0, proc.stderr
    assert 'Type: pbf_interfaces/msg/VoxelMap' in proc.stdout
    assert 'Publisher count: 1' in proc.stdout
    assert 'Durability: TRANSIENT_LOCAL' in proc.stdout
    proc = run_ros2('node', 'list', '--spin-time', '6', domain_id=graph['domain'])
    assert proc.returncode == 0, proc.stderr
    assert '/echo_test_publisher' in proc.stdout.splitlines()


def test_node_list_waits_its_whole_spin_time(graph):
    # A node that joins while `ros2 node list` runs, after the graph has been quiet for a
    # while, is listed: a quiet spell is no sign that discovery is over (under load, nodes
    # were measured to appear up to 3 s late). The late node starts once the command's own
    # (hidden) node is in the graph, plus 1 s of quiet.
    import time
    node = graph['node']
    proc = popen_ros2('node', 'list', '-a', '--spin-time', '8', domain_id=graph['domain'])
    late = None
    try:
        deadline = time.monotonic() + 30.0
        while not any(n.startswith('_ros2cli_node_list') for n in node.get_node_names()):
            assert time.monotonic() < deadline and proc.poll() is None, 'no command node'
            time.sleep(0.02)
        time.sleep(1.0)  # the quiet spell, not synchronisation
        late = rclpy.create_node('late_joiner', context=node.context)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        if late is not None:
            late.destroy_node()
    assert proc.returncode == 0, err
    names = out.splitlines()
    assert '/echo_test_publisher' in names and '/late_joiner' in names, names


def test_hz(graph):
    from std_msgs.msg import UInt32
    node = graph['node']
    pub = node.create_publisher(UInt32, '/pbf/counter', qos.STREAM_QOS)
    stop = threading.Event()

    def publish() -> None:
        k = 0
        while not stop.wait(0.01):  # pacing ~100 Hz, not synchronisation
            pub.publish(UInt32(data=k))
            k += 1

    thread = threading.Thread(target=publish, daemon=True)
    thread.start()
    try:
        proc = run_ros2('topic', 'hz', '/pbf/counter', '--duration', '3.5',
                        domain_id=graph['domain'], timeout=60)
    finally:
        stop.set()
        thread.join()
        node.destroy_publisher(pub)
    assert proc.returncode == 0, proc.stderr
    rates = [float(line.split(':')[1]) for line in proc.stdout.splitlines()
             if line.startswith('average rate:')]
    assert rates, proc.stdout
    assert 20.0 < rates[-1] < 150.0


def test_interface_show_expands_nested():
    proc = run_ros2('interface', 'show', 'pbf_interfaces/msg/MeltPoolFrame', domain_id=0)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0].startswith('# One coaxial melt-pool camera frame')
    i = next(k for k, line in enumerate(lines) if line.startswith('sensor_msgs/Image image'))
    assert lines[i + 1] == '\tstd_msgs/Header header'
    assert lines[i + 2] == '\t\tbuiltin_interfaces/Time stamp'
    assert lines[i + 3] == '\t\t\tint32 sec'
    assert '\tuint8[] data' in lines
    proc = run_ros2('interface', 'show', '--no-comments', 'pbf_interfaces/msg/VoxelMap',
                    domain_id=0)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[:2] == ['std_msgs/Header header',
                                            '\tbuiltin_interfaces/Time stamp']
    assert 'VoxelGrid grid\n\tfloat32 origin_x\n' in proc.stdout
    assert '#' not in proc.stdout


def test_echo_format_is_ros2clis_written_out():
    # The format pinned in text, not by the module that produces it: ros2cli (Jazzy) prints
    # rosidl_runtime_py's message_to_yaml, a block-style YAML dump of the fields in
    # declaration order, nested messages indented by two, sequences as '- ' items, floats
    # in YAML's spelling (.nan), '' for an empty string, and a sequence longer than the
    # truncate length (128 by default) cut there with a quoted '...' item.
    import array
    from pbf_interfaces.msg import VoxelMap
    msg = VoxelMap(layer=3, feature='area', unit='px')
    msg.values = array.array('f', [1.0, 2.5, float('nan')])
    msg.counts = array.array('I', [1, 2, 0])
    assert message_to_yaml(msg) == (
        'header:\n'
        '  stamp:\n'
        '    sec: 0\n'
        '    nanosec: 0\n'
        "  frame_id: ''\n"
        'layer: 3\n'
        'feature: area\n'
        'unit: px\n'
        'grid:\n'
        '  origin_x: 0.0\n'
        '  origin_y: 0.0\n'
        '  voxel_size: 0.0\n'
        '  nx: 0\n'
        '  ny: 0\n'
        'values:\n'
        '- 1.0\n'
        '- 2.5\n'
        '- .nan\n'
        'counts:\n'
        '- 1\n'
        '- 2\n'
        '- 0\n'
        'samples_received: 0\n'
        'samples_expected: 0\n')
    msg.values = array.array('f', [1.0] * 130)
    text = message_to_yaml(msg, truncate_length=128)
    assert text.count('- 1.0\n') == 128
    assert "- 1.0\n- '...'\ncounts:\n" in text
