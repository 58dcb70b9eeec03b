# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""SILC node killed with SIGKILL between and during layers resumes with the same next table.

The node runs as a process (``ros2 run pbf_silc silc_node``, in a session of its own) on a
ROS domain flock'ed by :func:`pbf_tools.procs.allocate_domain`. This process feeds it
VoxelMaps one layer at a time from a transient-local publisher, as the voxelizer does, and
takes the PowerTables. An uninterrupted run gives the reference tables; runs killed at
different points and restarted on the same ``state_dir`` must publish bit-identical ones.
"""

import os
from pathlib import Path
import signal
import time

import numpy as np
from pbf_core import run_files
from pbf_core.grid import VoxelGrid
from pbf_interfaces.msg import PowerTable, VoxelMap
from pbf_tools import qos
from pbf_tools.conversions import voxel_map_msg
from pbf_tools.procs import allocate_domain, ProcessGroup, tail
from pbf_tools.ros2cli.testing import ros2_cmd
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions

pytestmark = pytest.mark.ros

GRID = VoxelGrid(origin_x=-1.0, origin_y=-3.0, voxel_size=0.5, nx=14, ny=12)
LAYERS = 5          # maps of layers 0..4 -> tables for layers 1..5
START_LAYER = 1


def layer_map(layer: int) -> VoxelMap:
    """Return a seeded synthetic map: hot edges and a hot corner over a 40 px interior."""
    rng = np.random.default_rng([7, layer])
    yy, xx = np.mgrid[0:GRID.ny, 0:GRID.nx]
    part = (xx >= 2) & (xx < GRID.nx - 2) & (yy >= 2) & (yy < GRID.ny - 1)
    edge = part & ~((xx >= 3) & (xx < GRID.nx - 3) & (yy >= 3) & (yy < GRID.ny - 2))
    y = 40.0 + 12.0 * edge + 20.0 * (part & (xx > GRID.nx - 5) & (yy < 5)) \
        + rng.normal(0.0, 2.0, part.shape) - 1.5 * layer
    y[~part] = np.nan
    counts = np.where(part, 5 + rng.integers(0, 3, part.shape), 0)
    return voxel_map_msg(layer, GRID, y.ravel(), counts.ravel(), int(counts.sum()),
                         int(counts.sum()), stamp=None)


class Feeder:
    """Publishes VoxelMaps and records PowerTables (layer, float32 bytes, stamp)."""

    def __init__(self, domain_id: int) -> None:
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node('silc_test_feeder', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.tables = []
        self.pub = self.node.create_publisher(VoxelMap, 'pbf/voxel_map', qos.LATCHED_QOS)
        self.node.create_subscription(PowerTable, 'pbf/power_table', self._on_table,
                                      qos.LATCHED_SUB_QOS)

    def _on_table(self, msg: PowerTable) -> None:
        stamp = msg.header.stamp.sec * 10 ** 9 + msg.header.stamp.nanosec
        power = np.frombuffer(msg.power, dtype=np.float32).copy()
        self.tables.append((int(msg.layer), power, stamp))
        assert (msg.grid.nx, msg.grid.ny) == (GRID.nx, GRID.ny)

    def table(self, layer: int, since_ns: int = 0, group=None, timeout: float = 30.0):
        """Return the first table for ``layer`` stamped after ``since_ns`` (bounded wait)."""
        deadline = time.monotonic() + timeout
        while True:
            found = [p for lay, p, st in self.tables if lay == layer and st >= since_ns]
            if found:
                return found[0]
            if group is not None:
                dead = group.dead()
                assert dead is None, f'{dead.name} died:\n{tail(dead.log_path)}'
            assert time.monotonic() < deadline, \
                f'no table for layer {layer}; got {[t[0] for t in self.tables]}'
            self.executor.spin_once(timeout_sec=0.05)

    def feed(self, layer: int, group=None, since_ns: int = 0):
        """Publish the map of ``layer``; return the table for ``layer + 1``."""
        self.pub.publish(layer_map(layer))
        return self.table(layer + 1, since_ns, group)

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        self.context.try_shutdown()


class Run:
    """One SILC state directory and the processes started on it."""

    def __init__(self, root: Path, domain_id: int) -> None:
        self.root = root
        self.state_dir = root / 'state'
        env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id), PYTHONUNBUFFERED='1',
                   ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
        env.pop('ROS_LOCALHOST_ONLY', None)
        self.group = ProcessGroup(root / 'logs', env)
        self.starts = 0
        self.stopped = False

    def start(self):
        self.starts += 1
        return self.group.start(f'silc_{self.starts}', ros2_cmd(
            'run', 'pbf_silc', 'silc_node', '--ros-args',
            '-p', f'state_dir:={self.state_dir}', '-p', f'output_dir:={self.root / "out"}',
            '-p', f'start_layer:={START_LAYER}'))

    def kill9(self, proc) -> None:
        """SIGKILL the process's whole group, as ``kill -9 -PGID``; wait for it."""
        os.killpg(proc.popen.pid, signal.SIGKILL)
        assert proc.popen.wait(10) == -signal.SIGKILL
        self.group.stop_one(proc)

    def stop(self) -> None:
        """Stop every process (SIGINT, then SIGTERM, SIGKILL) and check none is left."""
        if self.stopped:
            return
        self.stopped = True
        codes = self.group.stop_all(timeout=10.0)
        for proc in self.group.procs:
            assert proc.popen.poll() is not None, f'{proc.name} still running ({codes})'


@pytest.fixture
def domain(monkeypatch):
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    lock = allocate_domain()
    try:
        yield lock.domain_id
    finally:
        lock.release()


@pytest.fixture(scope='module')
def reference(tmp_path_factory):
    """Return the tables for layers 1..LAYERS of an uninterrupted run."""
    lock = allocate_domain()
    feeder = Feeder(lock.domain_id)
    run = Run(tmp_path_factory.mktemp('silc_reference'), lock.domain_id)
    try:
        run.start()
        tables = {layer + 1: feeder.feed(layer, run.group) for layer in range(LAYERS)}
        run.stop()
    finally:
        run.stop()
        feeder.close()
        lock.release()
    return tables


def now_ns() -> int:
    return time.time_ns()


def test_reference_run_learns_after_start_layer(reference):
    nominal = np.full(GRID.num_voxels, 250.0, np.float32)
    # Table 1 is the first learned one (start_layer 1, reference from map 0): the hot
    # edges get less power than the interior, and every later table moves again.
    assert not np.array_equal(reference[1], nominal)
    for layer in range(2, LAYERS + 1):
        assert not np.array_equal(reference[layer], reference[layer - 1])
        step = np.abs(reference[layer].astype(float) - reference[layer - 1])
        assert np.nanmax(step) <= 25.0 + 1e-4
    for table in reference.values():
        finite = table[np.isfinite(table)]
        assert finite.min() >= 150.0 and finite.max() <= 350.0


def test_kill_between_layers(reference, domain, tmp_path):
    feeder = Feeder(domain)
    run = Run(tmp_path, domain)
    try:
        run.start()
        for layer in range(2):
            np.testing.assert_array_equal(feeder.feed(layer, run.group), reference[layer + 1])
        first = run.group.procs[0]
        run.kill9(first)
        t = now_ns()
        run.start()
        # The restarted node republishes the table it holds (layer 2), and the latched map
        # of layer 1 it receives again is a duplicate: nothing else is published.
        np.testing.assert_array_equal(feeder.table(2, t, run.group), reference[2])
        for layer in range(2, LAYERS):
            np.testing.assert_array_equal(feeder.feed(layer, run.group, t),
                                          reference[layer + 1])
        new = [lay for lay, _, st in feeder.tables if st >= t]
        assert new == [2, 3, 4, 5]
        run.stop()
    finally:
        run.stop()
        feeder.close()


@pytest.mark.parametrize('when', ['map_in_flight', 'state_saved'])
def test_kill_during_layer(reference, domain, tmp_path, when):
    feeder = Feeder(domain)
    run = Run(tmp_path, domain)
    state = run.state_dir / 'silc_state.json'
    try:
        proc = run.start()
        for layer in range(3):
            np.testing.assert_array_equal(feeder.feed(layer, run.group), reference[layer + 1])
        saved = state.stat().st_mtime_ns
        feeder.pub.publish(layer_map(3))
        if when == 'state_saved':
            # Kill as soon as the state of layer 3 is on disk: the table may or may not
            # have been published (the test accepts both; which one a run covers is up to
            # the scheduler). Polled every millisecond, not spun, so that the SILC process
            # has the cores.
            deadline = time.monotonic() + 20.0
            while state.stat().st_mtime_ns == saved:
                assert time.monotonic() < deadline, 'the state of layer 3 was never saved'
                time.sleep(0.001)
        run.kill9(proc)
        # What a crash in the middle of saving leaves behind: a partial temporary file.
        (run.state_dir / '.silc_state.json.999999.tmp').write_bytes(state.read_bytes()[:40])
        if when == 'state_saved':
            # ... and a crash after the state save but before the table file was written.
            run_files.power_npz_path(run.root / 'out', 4).unlink(missing_ok=True)
        t = now_ns()
        run.start()
        # Either the state of layer 3 was saved (the table for 4 is republished) or not (the
        # latched map of layer 3 arrives again and is learned): the same table for 4.
        np.testing.assert_array_equal(feeder.table(4, t, run.group), reference[4])
        np.testing.assert_array_equal(feeder.feed(4, run.group, t), reference[5])
        for lay, power, st in feeder.tables:
            np.testing.assert_array_equal(power, reference[lay], err_msg=f'table {lay}')
        # Every published table is also in output_dir, as published.
        for lay in range(1, LAYERS + 1):
            saved = run_files.load_power_npz(run_files.power_npz_path(run.root / 'out', lay))
            assert saved.layer == lay
            np.testing.assert_array_equal(saved.power.astype(np.float32), reference[lay],
                                          err_msg=f'power_{lay}.npz')
        run.stop()
    finally:
        run.stop()
        feeder.close()
