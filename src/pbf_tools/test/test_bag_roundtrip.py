# SPDX-License-Identifier: Apache-2.0
"""``ros2 bag record`` then ``ros2 bag play``: 2,000 MeltPoolFrames at 2 kHz, bytes identical."""

import math
import os
import shutil
import signal
import subprocess
import threading
import time

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
import numpy as np
from pbf_tools import bag
from pbf_tools import qos
from pbf_tools.ros2cli.peers import sample_messages
from pbf_tools.ros2cli.testing import domain_id_for, popen_ros2, run_ros2
import pytest
import rclpy
from rclpy.context import Context
from rclpy.duration import Duration
from rclpy.experimental import EventsExecutor
from rclpy.serialization import serialize_message

pytestmark = pytest.mark.ros  # starts ROS 2 processes or nodes

N_FRAMES = 2000
RATE_HZ = 2000.0
FRAME_TOPIC = '/pbf/melt_pool'
MAP_TOPIC = '/pbf/voxel_map'


def _frames():
    """Mostly dark 64x64 frames with a moving bright spot (like the melt-pool camera)."""
    base = sample_messages()['MeltPoolFrame']
    yy, xx = np.mgrid[0:64, 0:64]
    for k in range(N_FRAMES):
        cx, cy = 32 + 20 * math.cos(k / 50), 32 + 20 * math.sin(k / 50)
        img = np.clip(255 - 40 * ((xx - cx) ** 2 + (yy - cy) ** 2), 0, 255).astype(np.uint8)
        base.sample = k
        base.header.stamp.sec = k // 2000
        base.header.stamp.nanosec = (k % 2000) * 500_000
        base.x = float('nan') if k % 100 == 0 else cx * 0.02
        base.image.data = img.tobytes()
        yield base


def _spin_until(executor, predicate, timeout):
    deadline = time.monotonic() + timeout
    while not predicate() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
    return predicate()


@pytest.fixture
def ros(request):
    domain = domain_id_for(request.node.nodeid)
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    node = rclpy.create_node('bag_test', context=context)
    executor = EventsExecutor(context=context)
    executor.add_node(node)
    try:
        yield domain, node, executor
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        context.try_shutdown()


def _stop(proc, sig=signal.SIGINT, timeout=30):
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    return out, err


def test_record_play_roundtrip(ros, tmp_path):
    domain, node, executor = ros
    samples = sample_messages()
    # The recorded publishers live in their own context, shut down before the playback so
    # that the only latched VoxelMap the subscribers see then is the player's.
    pub_context = Context()
    rclpy.init(context=pub_context, domain_id=domain)
    pub_node = rclpy.create_node('bag_test_publisher', context=pub_context)
    frame_pub = pub_node.create_publisher(
        type(samples['MeltPoolFrame']), FRAME_TOPIC, qos.STREAM_QOS)
    map_pub = pub_node.create_publisher(type(samples['VoxelMap']), MAP_TOPIC, qos.LATCHED_QOS)
    map_bytes = serialize_message(samples['VoxelMap'])
    map_pub.publish(map_bytes)  # latched before the recorder exists
    bag_dir = str(tmp_path / 'run_bag')

    # --- record
    rec = popen_ros2('bag', 'record', '-o', bag_dir, FRAME_TOPIC, MAP_TOPIC, domain_id=domain)
    try:
        assert _spin_until(executor, lambda: frame_pub.get_subscription_count() > 0
                           and map_pub.get_subscription_count() > 0, 40), 'recorder absent'
        sent = []
        start = time.perf_counter()
        for k, msg in enumerate(_frames()):
            delay = start + k / RATE_HZ - time.perf_counter()
            if delay > 0:
                time.sleep(delay)  # pacing at 2 kHz
            data = serialize_message(msg)  # publish these exact CDR bytes (CDR padding
            frame_pub.publish(data)        # bytes of a fresh serialization are not zeroed)
            sent.append(data)
        publish_time = time.perf_counter() - start
        assert frame_pub.wait_for_all_acked(Duration(seconds=20))
    finally:
        out, err = _stop(rec)
        pub_node.destroy_node()
        pub_context.try_shutdown()
    assert rec.returncode == 0, err
    assert 'Traceback' not in err
    assert publish_time < 1.5

    # --- the bag, read back with pbf_tools.bag
    frames = list(bag.read_messages(bag_dir, [FRAME_TOPIC]))
    assert len(frames) == N_FRAMES
    assert [m.data for m in frames] == sent
    maps = list(bag.read_messages(bag_dir, [MAP_TOPIC]))
    assert len(maps) == 1 and maps[0].data == map_bytes
    info = bag.bag_info(bag_dir)
    assert info.message_count == N_FRAMES + 1
    stored = {t.name: t.offered_qos for t in info.topics}
    assert stored[MAP_TOPIC][0].durability.name == 'TRANSIENT_LOCAL'
    assert stored[FRAME_TOPIC][0].reliability.name == 'RELIABLE'
    raw_size = sum(len(d) for d in sent)
    assert info.size < raw_size / 3, 'zstd chunk compression expected'
    proc = run_ros2('bag', 'info', bag_dir, domain_id=domain)
    assert proc.returncode == 0 and f'Count: {N_FRAMES}' in proc.stdout
    # the distro of the definitions, in metadata.yaml and in the MCAP file's copy of it
    assert info.ros_distro == 'jazzy' and 'ROS Distro:        jazzy\n' in proc.stdout
    import yaml
    meta = yaml.safe_load((tmp_path / 'run_bag' / 'metadata.yaml').read_text())
    assert meta['rosbag2_bagfile_information']['ros_distro'] == 'jazzy'

    # --- an independent reader: mcap + mcap-ros2-support decode from the stored schemas
    mcap_files = [f for f in os.listdir(bag_dir) if f.endswith('.mcap')]
    assert len(mcap_files) == 1
    with open(os.path.join(bag_dir, mcap_files[0]), 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        decoded = {}
        for schema, channel, message, ros_msg in reader.iter_decoded_messages():
            assert schema.encoding == 'ros2msg'
            decoded.setdefault(channel.topic, []).append((schema.name, message, ros_msg))
        stored_meta = [m for m in reader.iter_metadata() if m.name == 'rosbag2']
    assert len(stored_meta) == 1
    assert yaml.safe_load(stored_meta[0].metadata['serialized_metadata'])['ros_distro'] == \
        'jazzy'
    assert len(decoded[FRAME_TOPIC]) == N_FRAMES
    name, message, frame = decoded[FRAME_TOPIC][7]
    assert name == 'pbf_interfaces/msg/MeltPoolFrame'
    assert message.data == sent[7]
    assert frame.sample == 7 and frame.layer == 3 and frame.image.width == 64
    assert bytes(frame.image.data) == bytes(next(m for i, m in enumerate(_frames())
                                                 if i == 7).image.data)
    assert math.isnan(decoded[FRAME_TOPIC][0][2].x)
    name, _, vmap = decoded[MAP_TOPIC][0]
    assert name == 'pbf_interfaces/msg/VoxelMap'
    assert vmap.grid.nx == 4 and vmap.feature == 'area' and math.isnan(vmap.values[5])

    # --- play into subscribers that exist before the player (it waits for them)
    got, got_map, stamps = [], [], []
    node.create_subscription(type(samples['MeltPoolFrame']), FRAME_TOPIC,
                             lambda d: (got.append(d), stamps.append(time.perf_counter())),
                             qos.STREAM_QOS, raw=True)
    node.create_subscription(type(samples['VoxelMap']), MAP_TOPIC, got_map.append,
                             qos.LATCHED_QOS, raw=True)
    player = popen_ros2('bag', 'play', bag_dir, '--wait-for-subscribers', '30',
                        domain_id=domain)
    try:
        _spin_until(executor, lambda: len(got) >= N_FRAMES and got_map, 60)
    finally:
        out, err = _stop(player, timeout=30) if player.poll() is None else player.communicate()
    assert player.returncode == 0, err
    assert len(got) == N_FRAMES, f'{N_FRAMES - len(got)} frames lost'
    assert got == sent
    assert got_map == [map_bytes]
    play_time = stamps[-1] - stamps[0]
    assert 0.7 < play_time < 3.0, play_time  # recorded timing (~1 s at 2 kHz)


def test_play_truncated_and_missing_bag(ros, tmp_path):
    domain, node, executor = ros
    samples = sample_messages()
    bag_dir = str(tmp_path / 'small')
    stop = threading.Event()
    # a small bag through the API: a recorder thread and a latched publisher; the recorder
    # stops itself once it has the message
    pub = node.create_publisher(type(samples['VoxelMap']), MAP_TOPIC, qos.LATCHED_QOS)
    pub.publish(samples['VoxelMap'])
    result = {}
    t = threading.Thread(target=lambda: result.setdefault('r', bag.record(
        [MAP_TOPIC], bag_dir, stop, domain_id=domain, compression='none',
        on_message=lambda _topic: stop.set())))
    t.start()
    assert stop.wait(40), 'recorder got no message'
    t.join(timeout=30)
    assert not t.is_alive()
    assert result['r'].counts == {MAP_TOPIC: 1}
    truncated = str(tmp_path / 'truncated')
    shutil.copytree(bag_dir, truncated)
    mcap = os.path.join(truncated, 'small.mcap')
    with open(mcap, 'r+b') as f:
        f.truncate(os.path.getsize(mcap) // 2)
    for path in (truncated, str(tmp_path / 'missing')):
        proc = run_ros2('bag', 'play', path, '--wait-for-subscribers', '0', domain_id=domain)
        assert proc.returncode != 0
        assert 'Traceback' not in proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    with pytest.raises(bag.BagError):
        bag.check_bag(truncated)
    bag.check_bag(bag_dir)
