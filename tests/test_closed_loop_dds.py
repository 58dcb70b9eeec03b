# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""The closed loop over DDS: bridge, sim plant, voxelizer and SILC as ``ros2 run`` processes.

Four layers of the prism on a cheap plant (0.2 mm mesh, 4-layer window), SILC from layer 2,
every node its own process on one ROS domain flock'ed by
:func:`pbf_tools.procs.allocate_domain`. A monitor node in this process (private Context,
bounded ``spin_once`` loops) takes every LayerJob, LayerDone, VoxelMap and PowerTable; the
files the nodes write are checked against them. The processes are stopped with SIGINT, then
SIGTERM and SIGKILL after bounded waits (:class:`pbf_tools.procs.ProcessGroup`).
"""

import hashlib
import os
from pathlib import Path

import numpy as np
from pbf_core import jobfile
from pbf_core.voxelize import load_layer_npz
from pbf_interfaces.msg import LayerDone, LayerJob, MeltPoolFrame, PowerTable, VoxelMap
from pbf_tools.procs import allocate_domain, ProcessGroup, tail
# The nodes' profiles: depth-10 latched subscriptions (several layers can queue up while
# this process takes frames), keep-all frames.
from pbf_tools.qos import LATCHED_SUB_QOS, STREAM_QOS
from pbf_tools.ros2cli.testing import ros2_cmd
from pbf_tools.testing import RosHarness
import pytest

pytestmark = [pytest.mark.ros, pytest.mark.slow]

LAYERS = 4
START = 2
NOMINAL, PMIN, PMAX, DMAX = 250.0, 150.0, 350.0, 25.0


class Monitor(RosHarness):
    """Takes the per-layer topics of the loop."""

    def __init__(self, domain_id: int) -> None:
        super().__init__(domain_id, 'closed_loop_monitor', spin_period=0.1)
        self.seen = {'job': {}, 'done': {}, 'map': {}, 'table': {}}
        self.repeats = []
        self.subs = {}
        for key, kind, topic in (('job', LayerJob, '/pbf/job'),
                                 ('done', LayerDone, '/pbf/layer_done'),
                                 ('map', VoxelMap, '/pbf/voxel_map'),
                                 ('table', PowerTable, '/pbf/power_table')):
            self.subs[key] = self.peer.create_subscription(kind, topic, self._taker(key),
                                                           LATCHED_SUB_QOS)
        self.frames = {}

    def watch_frames(self) -> None:
        """Subscribe to the frames too (a second frame subscriber, as the plant waits for)."""
        self.peer.create_subscription(MeltPoolFrame, '/pbf/melt_pool', self._on_frame,
                                      STREAM_QOS)

    def _on_frame(self, msg) -> None:
        self.frames.setdefault(msg.layer, []).append(msg.sample)

    def _taker(self, key):
        def take(msg):
            if msg.layer in self.seen[key]:
                self.repeats.append((key, msg.layer))
            self.seen[key][msg.layer] = msg
        return take

    def spin_while_alive(self, cond, group: ProcessGroup, timeout: float, what: str) -> None:
        """Spin until ``cond()``; fail with the log of a node that died, or on timeout."""
        def cond_or_dead():
            if cond():
                return True
            dead = group.dead()
            assert dead is None, \
                f'{dead.name} exited ({dead.popen.returncode}):\n{tail(dead.log_path)}'
            return False
        assert self.spin_until(cond_or_dead, timeout), \
            f'{what} within {timeout} s; got ' + \
            str({k: sorted(v) for k, v in self.seen.items()})

    def ready(self, subscribers, publishers) -> bool:
        """Return True when the graph has the subscribers and this node the publishers."""
        return (all(self.peer.count_subscribers(t) >= n for t, n in subscribers.items())
                and all(self.subs[k].get_publisher_count() >= n
                        for k, n in publishers.items()))


def node_cmd(pkg: str, exe: str, params: dict):
    args = []
    for key, value in params.items():
        args += ['-p', f'{key}:={value}']
    return ros2_cmd('run', pkg, exe, '--ros-args', *args)


def f32(values) -> np.ndarray:
    return np.frombuffer(values, dtype=np.float32).astype(float)


@pytest.fixture
def loop(tmp_path, monkeypatch):
    """Run the four nodes until every layer's messages are in; return (monitor, run dir)."""
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    lock = allocate_domain()
    env = dict(os.environ, ROS_DOMAIN_ID=str(lock.domain_id), PYTHONUNBUFFERED='1',
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    env.pop('ROS_LOCALHOST_ONLY', None)
    group = ProcessGroup(tmp_path / 'logs', env)
    monitor = Monitor(lock.domain_id)
    common = {'part': 'prism', 'nominal_power': NOMINAL, 'min_power': PMIN,
              'max_power': PMAX}
    stopped = {}
    try:
        group.start('silc', node_cmd('pbf_silc', 'silc_node', {
            **common, 'max_change': DMAX, 'start_layer': START,
            'state_dir': tmp_path / 'silc_state', 'output_dir': tmp_path / 'tables'}))
        group.start('voxelizer', node_cmd('pbf_voxelizer', 'voxelizer_node', {
            'output_dir': tmp_path / 'layers'}))
        group.start('sim_plant', node_cmd('pbf_sim_plant', 'sim_plant_node', {
            'part': 'prism', 'mesh_size': 0.2, 'window_layers': 4, 'max_power': 400.0,
            # Frames paced at the camera rate: a burst of a whole layer at once overflows the
            # monitor's transport, and a lost LayerDone is replaced (depth 1) before repair.
            'wait_for_subscribers': 2, 'wait_timeout': 60.0, 'realtime': True}))
        # The bridge publishes layer 0 as it starts, and the next job follows as soon as the
        # loop has run it: a late subscriber of a depth-1 latched topic would see only the
        # newest. So: every node up and matched with the monitor first; then the bridge;
        # then, once the monitor holds job 0, its frame subscription lets the plant start.
        monitor.spin_while_alive(lambda: monitor.ready(
            {'/pbf/voxel_map': 2, '/pbf/melt_pool': 1, '/pbf/job': 3, '/pbf/layer_done': 2},
            {'map': 1, 'done': 1, 'table': 1}), group, 60.0, 'the nodes did not subscribe')
        group.start('scanner_bridge', node_cmd('pbf_scanner_bridge', 'scanner_bridge_node', {
            **common, 'max_change': DMAX, 'num_layers': LAYERS, 'job_dir': tmp_path / 'jobs'}))
        monitor.spin_while_alive(lambda: 0 in monitor.seen['job'], group, 60.0, 'no job 0')
        assert monitor.seen['done'] == {}
        monitor.watch_frames()
        seen = monitor.seen
        monitor.spin_while_alive(
            lambda: (len(seen['map']) == LAYERS and LAYERS in seen['table']
                     and len(seen['job']) == LAYERS and len(seen['done']) == LAYERS
                     and all(len(monitor.frames.get(lay, ())) >= d.samples_sent
                             for lay, d in seen['done'].items())),
            group, 90.0, 'the loop did not close over every layer')
        stopped.update(group.stop_all(timeout=10.0))
        yield monitor, tmp_path, stopped, group
    finally:
        if not stopped:
            group.stop_all(timeout=10.0)
        monitor.close()
        lock.release()


def test_four_layers_close_the_loop_over_dds(loop):
    monitor, run, codes, group = loop
    seen = monitor.seen
    assert sorted(seen['job']) == sorted(seen['done']) == sorted(seen['map']) == \
        list(range(LAYERS))
    assert sorted(seen['table']) == list(range(1, LAYERS + 1))
    assert monitor.repeats == []

    tables = {lay: f32(msg.power) for lay, msg in seen['table'].items()}
    nvox = tables[1].size
    for layer in range(LAYERS):
        job_msg, done, vmap = seen['job'][layer], seen['done'][layer], seen['map'][layer]
        # The job file is the one announced, safe, and the plant ran exactly it.
        data = Path(job_msg.job_path).read_bytes()
        assert Path(job_msg.job_path).parent == run / 'jobs'
        assert hashlib.sha256(data).hexdigest() == job_msg.sha256 == done.job_sha256
        assert (run / 'jobs' / f'scan_{layer}.rtc5').is_file()
        job = jobfile.read_job(data, strict=True, power_range=(0.0, 400.0))
        seg = job.segments()
        marks = seg.power[~seg.jump]
        assert job.layer_num == layer and marks.min() >= PMIN and marks.max() <= PMAX
        if layer == 0:
            assert np.all(marks == NOMINAL)
        else:
            # Every marked piece carries a power of this layer's table (0.1 W steps).
            table = tables[layer]
            gap = np.min(np.abs(marks[:, None] - np.unique(table)[None, :]), axis=1)
            assert gap.max() <= 0.05 + 1e-6
        # Every frame went over DDS, in order, into the map; the map is the saved one.
        assert done.samples_sent == job_msg.num_samples > 0
        assert monitor.frames[layer] == list(range(job_msg.num_samples))
        assert vmap.samples_received == vmap.samples_expected == job_msg.num_samples
        counts = np.frombuffer(vmap.counts, dtype=np.uint32)
        values = f32(vmap.values)
        assert counts.sum() == job_msg.num_samples and counts.size == nvox
        assert np.all(np.isfinite(values[counts > 0])) and np.all(np.isnan(values[counts == 0]))
        saved = load_layer_npz(run / 'layers' / f'layer_{layer}.npz')
        np.testing.assert_array_equal(saved.y_s.astype(np.float32), values.astype(np.float32))
        np.testing.assert_array_equal(saved.counts, counts)
        assert 20.0 < np.median(values[counts > 0]) < 80.0    # a melt pool of tens of px

    # Open loop before the start layer, then the tables learn and keep moving, within the
    # bounds and the rate limit.
    part = np.frombuffer(seen['map'][1].counts, dtype=np.uint32) > 0
    assert np.all(tables[1] == NOMINAL)
    for layer in range(START, LAYERS + 1):
        assert not np.array_equal(tables[layer][part], tables[layer - 1][part]), layer
        assert tables[layer].min() >= PMIN and tables[layer].max() <= PMAX
        assert np.abs(tables[layer] - tables[layer - 1]).max() <= DMAX + 1e-4
    marks2 = jobfile.read_job(seen['job'][2].job_path).segments()
    assert len(np.unique(marks2.power[~marks2.jump])) > 1

    # Stopped with SIGINT: every process is gone, none needed SIGKILL.
    for proc in group.procs:
        assert proc.popen.poll() is not None, proc.name
        with pytest.raises(ProcessLookupError):
            os.killpg(proc.popen.pid, 0)
    bad = {p.name: (codes[p.name], tail(p.log_path)) for p in group.procs
           if codes[p.name] not in (0, -2, 130)}
    assert not bad, bad
