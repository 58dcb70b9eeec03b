# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Every node, started with ``ros2 run``, stops cleanly mid-layer and answers services then.

Each case starts one node as a process (:class:`pbf_tools.testing.NodeProcess`) on a ROS
domain of its own, and a peer node in this process (:class:`pbf_tools.testing.RosHarness`)
puts it in the middle of a layer: the plant publishing a layer's frames paced at the sample
rate, the camera (pylon's emulation) grabbing an armed layer, the voxelizer collecting a
layer's frames, SILC and the bridge waiting for the layer they have published for. The
signal goes out on evidence (the first frames, a log line, a message), never after a sleep.
The plant's layer is made long on purpose: a prism job scanned at 200 mm/s and sampled at
500 Hz has 1255 frames over 2.5 s of real time. The processes use the project's Fast DDS
profile (a 100 ms heartbeat), as the README says for nodes started by hand: with the default
3 s one, a reliable sample the transport dropped under a 2 kHz frame stream waits up to 3 s
for its repair, whatever the node does (docs/design-notes.md).
"""

from contextlib import closing
import os
import re
import signal
import time

import numpy as np
from pbf_core import jobfile
from pbf_core.geometry import make_part
from pbf_core.grid import VoxelGrid
from pbf_core.scanpath import part_grid, plan_layer, ScanParams
from pbf_interfaces.msg import LayerDone, LayerJob, MeltPoolFrame, PowerTable, VoxelMap
from pbf_tools import qos
from pbf_tools.conversions import frame_msg, grid_to_msg, voxel_map_msg
from pbf_tools.demo import FASTDDS_PROFILES, FASTDDS_PROFILES_ENV
from pbf_tools.testing import NodeProcess, private_domain, RosHarness
import pytest
from rcl_interfaces.srv import GetParameters

pytestmark = pytest.mark.ros

PART = make_part('prism', layer_thickness=0.04)
GRID = part_grid(PART, 0.5, 1.0)
SLOW_SCAN = ScanParams(voxel_size=0.5, grid_margin=1.0, speed=200.0, sample_rate=500.0)
"""A prism layer of 1255 frames over 2.5 s at the sample rate."""

CHEAP_PLANT = {'mesh_size': 0.2, 'window_layers': 4}
STOP_BOUND = 2.0
"""Longest time [s] from the signal to the process's exit."""

SIGNALS = {'SIGTERM': (signal.SIGTERM,), 'SIGINT': (signal.SIGINT,),
           'SIGHUP_then_SIGTERM': (signal.SIGHUP, signal.SIGTERM)}


class Peer(RosHarness):
    """Feeds the node under test and records what it publishes."""

    def __init__(self, domain_id: int) -> None:
        super().__init__(domain_id, 'stop_test_peer', spin_timeout=30.0, spin_period=0.02)
        self.frames, self.dones, self.jobs, self.tables = [], [], [], []
        node = self.peer
        self.job_pub = node.create_publisher(LayerJob, 'pbf/job', qos.LATCHED_QOS)
        self.frame_pub = node.create_publisher(MeltPoolFrame, 'pbf/melt_pool', qos.STREAM_QOS)
        self.map_pub = node.create_publisher(VoxelMap, 'pbf/voxel_map', qos.LATCHED_QOS)
        node.create_subscription(MeltPoolFrame, 'pbf/melt_pool',
                                 lambda m: self.frames.append((m.layer, time.monotonic())),
                                 qos.STREAM_QOS)
        node.create_subscription(LayerDone, 'pbf/layer_done', self.dones.append,
                                 qos.LATCHED_SUB_QOS)
        node.create_subscription(LayerJob, 'pbf/job', self.jobs.append, qos.LATCHED_SUB_QOS)
        node.create_subscription(PowerTable, 'pbf/power_table', self.tables.append,
                                 qos.LATCHED_SUB_QOS)

    def matched(self, pub, timeout: float = 30.0) -> None:
        """Wait until the node under test subscribes to ``pub`` (beside the peer itself)."""
        own = int(pub.topic_name in ('/pbf/job', '/pbf/melt_pool'))
        assert self.spin_until(lambda: pub.get_subscription_count() > own, timeout), \
            f'no subscriber of {pub.topic_name}'


@pytest.fixture
def peer(monkeypatch, tmp_path):
    """The peer on a domain of its own; the processes it starts get the project's profile."""
    if not os.environ.get(FASTDDS_PROFILES_ENV):
        profiles = tmp_path / 'fastdds_profiles.xml'
        profiles.write_text(FASTDDS_PROFILES)
        monkeypatch.setenv(FASTDDS_PROFILES_ENV, str(profiles))
    with private_domain(monkeypatch) as lock, closing(Peer(lock.domain_id)) as p:
        yield p


def job_msg(directory, layer: int, scan: ScanParams) -> LayerJob:
    """Write the prism's nominal job of ``layer``; return its LayerJob."""
    plan = plan_layer(PART, layer, scan, GRID)
    path = directory / f'scan_{layer}.xml'
    sha = jobfile.write_job(plan, np.full(GRID.num_voxels, 250.0), path, lookup='forward',
                            nominal_power=250.0, min_power=150.0, max_power=350.0)
    return LayerJob(layer=layer, job_path=str(path), sha256=sha, num_samples=plan.num_samples,
                    sample_rate=scan.sample_rate, grid=grid_to_msg(GRID))


def start(name: str, peer: Peer, **params) -> NodeProcess:
    pkg, exe = {'sim_plant': ('pbf_sim_plant', 'sim_plant_node'),
                'camera': ('pbf_camera', 'camera_node'),
                'voxelizer': ('pbf_voxelizer', 'voxelizer_node'),
                'silc': ('pbf_silc', 'silc_node'),
                'scanner_bridge': ('pbf_scanner_bridge', 'scanner_bridge_node')}[name]
    env = {'PYLON_CAMEMU': '1'} if name == 'camera' else None
    return NodeProcess(pkg, exe, params, peer.domain_id, env=env)


def plant_mid_layer(peer: Peer, tmp_path, jobs: int = 1) -> NodeProcess:
    proc = start('sim_plant', peer, realtime=True, wait_for_subscribers=1, seed=7,
                 **CHEAP_PLANT)
    peer.matched(peer.job_pub)
    for layer in range(jobs):
        assert qos.publish_acked(peer.job_pub, job_msg(tmp_path, layer, SLOW_SCAN))
    assert peer.spin_until(lambda: peer.frames, 60.0), proc.output
    return proc


def camera_mid_layer(peer: Peer, tmp_path, frame_rate: float = 2000.0) -> NodeProcess:
    proc = start('camera', peer, source='pylon', frame_rate=frame_rate, exposure_us=100.0,
                 frame_timeout=2.0)
    peer.matched(peer.job_pub)
    assert qos.publish_acked(peer.job_pub, LayerJob(layer=3, num_samples=1_000_000,
                                                    sha256='s3'))
    assert peer.spin_until(lambda: peer.frames, 30.0), proc.output
    return proc


def voxelizer_mid_layer(peer: Peer, tmp_path) -> NodeProcess:
    proc = start('voxelizer', peer, output_dir=str(tmp_path / 'layers'))
    peer.matched(peer.job_pub)
    job = job_msg(tmp_path, 0, ScanParams(voxel_size=0.5, grid_margin=1.0))
    assert qos.publish_acked(peer.job_pub, job)
    assert proc.wait_for(r'layer 0: expecting 1255 frames', 30.0), proc.output
    peer.matched(peer.frame_pub)
    image = np.zeros((64, 64), np.uint8)
    for k in range(100):
        peer.frame_pub.publish(frame_msg(0, k, image))
    assert qos.publish_acked(peer.frame_pub, None)
    return proc


def silc_mid_layer(peer: Peer, tmp_path) -> NodeProcess:
    proc = start('silc', peer, state_dir=str(tmp_path / 'state'), start_layer=1)
    peer.matched(peer.map_pub)
    part = np.zeros(GRID.num_voxels, bool)
    part[GRID.num_voxels // 3: 2 * GRID.num_voxels // 3] = True
    y = np.where(part, 40.0, np.nan)
    counts = np.where(part, 4, 0)
    assert qos.publish_acked(peer.map_pub, voxel_map_msg(
        0, GRID, y, counts, int(counts.sum()), int(counts.sum())))
    assert peer.spin_until(lambda: any(t.layer == 1 for t in peer.tables)), proc.output
    return proc


def bridge_mid_layer(peer: Peer, tmp_path) -> NodeProcess:
    proc = start('scanner_bridge', peer, part='prism', num_layers=3, wait_for_subscribers=1,
                 job_dir=str(tmp_path / 'jobs'))
    assert peer.spin_until(lambda: peer.jobs), proc.output
    return proc


MID_LAYER = {
    'sim_plant': (plant_mid_layer, r'layer 0 unfinished: \d+ of 1255 frames sent$'),
    'camera': (camera_mid_layer, r'layer 3 unfinished: \d+ of 1000000 frames sent$'),
    'voxelizer': (voxelizer_mid_layer,
                  r'layer 0 unfinished: \d+ of 1255 frames received, no voxel map published$'),
    'silc': (silc_mid_layer, r'layer 1: its table is published, its voxel map not yet in$'),
    'scanner_bridge': (bridge_mid_layer,
                       r'layer 0: its job is published, its LayerDone not yet in$'),
}


@pytest.mark.parametrize('sig', ['SIGTERM', 'SIGINT'])
@pytest.mark.parametrize('name', list(MID_LAYER))
def test_a_stop_in_the_middle_of_a_layer_is_clean_and_says_what_is_unfinished(
        peer, tmp_path, name, sig):
    _stop_case(peer, tmp_path, name, sig)


def test_a_second_signal_during_the_stop_changes_nothing(peer, tmp_path):
    _stop_case(peer, tmp_path, 'sim_plant', 'SIGHUP_then_SIGTERM')


def _stop_case(peer, tmp_path, name, sig):
    mid_layer, pattern = MID_LAYER[name]
    proc = mid_layer(peer, tmp_path)
    try:
        code, seconds = proc.stop(*SIGNALS[sig])
    finally:
        proc.close()
    out = proc.output
    print(f'{name} {sig}: exit {code} after {seconds:.3f} s')
    assert code == 0, out
    assert seconds < STOP_BOUND, out
    assert 'Traceback' not in out, out
    stops = [line for line in proc.lines if 'stopped (' in line]
    first = SIGNALS[sig][0].name
    assert len(stops) == 1, out
    assert re.search(rf'stopped \({first}\): {pattern}', stops[0]), stops[0]
    if name == 'sim_plant':   # a layer cut short is not announced as done
        assert peer.dones == []


def round_trip(peer: Peer, client, name: str) -> float:
    """Return the seconds one get_parameters call takes, from its request to its answer."""
    request = GetParameters.Request(names=[name])
    t0 = time.monotonic()
    future = client.call_async(request)
    assert peer.spin_until(future.done, 10.0), 'no answer within 10 s'
    seconds = time.monotonic() - t0
    assert future.result().values, 'no value'
    return seconds


@pytest.mark.parametrize('name, param, printed', [
    ('sim_plant', 'seed', 'Integer value is: 7'),
    ('camera', 'frame_rate', 'Double value is: 500.0'),
])
def test_parameter_services_answer_in_the_middle_of_a_layer(peer, tmp_path, name, param,
                                                            printed):
    from pbf_tools.ros2cli.testing import popen_ros2
    # 500 frames/s into this process, which also measures: at 2 kHz this Python peer lags
    # behind the stream, and its own DDS traffic waits for repairs (its heartbeat is 3 s)
    if name == 'sim_plant':   # four layers in the queue: busy for ~14 s, cut by the stop
        proc = plant_mid_layer(peer, tmp_path, jobs=4)
    else:
        proc = camera_mid_layer(peer, tmp_path, frame_rate=500.0)
    try:
        client = peer.peer.create_client(GetParameters, f'/{name}/get_parameters')
        assert peer.spin_until(lambda: client.service_is_ready(), 30.0), proc.output
        cli = popen_ros2('param', 'get', f'/{name}', param, '--spin-time', '20',
                         domain_id=peer.domain_id)
        times = []
        while cli.poll() is None and len(times) < 200:
            times.append(round_trip(peer, client, param))
            peer.spin_until(lambda: False, 0.05)
        out, err = cli.communicate(timeout=60)
        cli_done = time.monotonic()
        # the node was in a layer all along: its frames go on after the command's answer
        assert peer.spin_until(lambda: peer.frames[-1][1] > cli_done, 10.0), proc.output
        assert len(peer.dones) < (1 if name == 'camera' else 4)
        print(f'{name}: {len(times)} get_parameters round trips during a layer, '
              f'median {1e3 * float(np.median(times)):.1f} ms, max {1e3 * max(times):.1f} ms')
        assert cli.returncode == 0, err
        assert out.strip() == printed
        assert len(times) >= 3 and max(times) < 1.0, times
        code, _ = proc.stop(signal.SIGTERM)
        assert code == 0, proc.output
    finally:
        proc.close()
