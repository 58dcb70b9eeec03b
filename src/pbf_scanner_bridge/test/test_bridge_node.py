# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Scanner bridge node in-process: unsafe power tables give safe jobs; atomic job files.

Every test runs the node in a private rclpy Context on a ROS domain of its own (flock'ed by
:func:`pbf_tools.procs.allocate_domain`) and talks to it over DDS from a peer node in the
same SingleThreadedExecutor, with bounded ``spin_once`` loops. The written job is read back
with the strict reader and compared with the job of the expected safe table.
"""

from contextlib import closing
import hashlib
import math
import os
from pathlib import Path
import time

import numpy as np
from pbf_core import jobfile
from pbf_core.grid import VoxelGrid
from pbf_core.scanpath import plan_layer
from pbf_interfaces.msg import LayerDone, LayerJob, PowerTable
from pbf_scanner_bridge.node import ScannerBridge
from pbf_tools import qos
from pbf_tools.conversions import power_table_msg, to_float32_array
from pbf_tools.noderun import FatalError
from pbf_tools.testing import LogRecorder, private_domain, record_log, RosHarness
import pytest

pytestmark = pytest.mark.ros

NOMINAL, PMIN, PMAX, DMAX = 250.0, 150.0, 350.0, 25.0


class Ros(RosHarness):
    """A private context, an executor, and a peer node that feeds and watches the bridge."""

    def __init__(self, domain_id: int) -> None:
        super().__init__(domain_id, 'bridge_test_peer', spin_timeout=20.0)
        self.jobs = []
        self.table_pub = self.peer.create_publisher(PowerTable, 'pbf/power_table',
                                                    qos.LATCHED_QOS)
        self.done_pub = self.peer.create_publisher(LayerDone, 'pbf/layer_done', qos.LATCHED_QOS)
        self.peer.create_subscription(LayerJob, 'pbf/job', self.jobs.append, qos.LATCHED_SUB_QOS)

    def job(self, layer: int, timeout: float = 20.0) -> LayerJob:
        """Return the LayerJob of ``layer`` (waiting for it, bounded)."""
        assert self.spin_until(lambda: any(j.layer == layer for j in self.jobs), timeout), \
            f'no job for layer {layer}; got {[j.layer for j in self.jobs]}'
        return [j for j in self.jobs if j.layer == layer][-1]


@pytest.fixture
def ros(monkeypatch):
    with private_domain(monkeypatch) as lock, closing(Ros(lock.domain_id)) as r:
        yield r


def start_bridge(ros: Ros, job_dir: Path, **params):
    """Start a bridge (prism, layers 0..5, no table timeout) and record its log."""
    values = {'job_dir': str(job_dir), 'num_layers': 6, 'table_timeout': 0.0,
              'nominal_power': NOMINAL, 'min_power': PMIN, 'max_power': PMAX,
              'max_change': DMAX}
    values.update(params)
    node = ros.node(ScannerBridge, **values)
    return node, record_log(node)


def table_msg(bridge: ScannerBridge, layer: int, power) -> PowerTable:
    return power_table_msg(layer, bridge.grid, np.asarray(power, dtype=float), NOMINAL, PMIN,
                           PMAX)


def send(ros: Ros, log: LogRecorder, msg, expect=None, timeout: float = 20.0) -> None:
    """Publish ``msg`` and spin until the bridge's log has a new line (or ``expect()``)."""
    n = len(log.lines)
    pub = ros.table_pub if isinstance(msg, PowerTable) else ros.done_pub
    pub.publish(msg)
    cond = expect or (lambda: len(log.lines) > n)
    assert ros.spin_until(cond, timeout), f'the bridge did not react to {type(msg).__name__}'


def read_back(job_msg: LayerJob):
    """Check the file of a LayerJob (hash, strict read, layer) and return its job."""
    data = Path(job_msg.job_path).read_bytes()
    assert hashlib.sha256(data).hexdigest() == job_msg.sha256
    # Strict, with the laser's range (jumps are 0 W); marks are checked against the bounds.
    job = jobfile.read_job(data, strict=True, power_range=(0.0, PMAX))
    assert job.layer_num == job_msg.layer
    assert Path(job_msg.job_path).with_suffix('.rtc5').is_file()
    return job, data


def mark_powers(job) -> np.ndarray:
    seg = job.segments()
    return seg.power[~seg.jump]


def expected_bytes(bridge: ScannerBridge, layer: int, table: np.ndarray) -> bytes:
    """Return the job file the bridge must write for ``layer`` with the safe ``table``."""
    plan = plan_layer(bridge.part, layer, bridge.scan, bridge.grid)
    job = jobfile.build_job(plan, table, lookup=bridge.values['lookup'], nominal_power=NOMINAL,
                            min_power=PMIN, max_power=PMAX,
                            power_resolution=bridge.values['power_resolution'])
    return jobfile.render_job(job)


def part_voxels(bridge: ScannerBridge, layer: int, k: int) -> np.ndarray:
    """Return ``k`` distinct voxels of the part with the most samples in ``layer``."""
    plan = plan_layer(bridge.part, layer, bridge.scan, bridge.grid)
    sizes = np.array([len(s) for s in plan.sample_sets])
    return np.argsort(-sizes, kind='stable')[:k]


def test_first_job_is_nominal(ros, tmp_path):
    bridge, log = start_bridge(ros, tmp_path)
    job, data = read_back(ros.job(0))
    assert np.all(mark_powers(job) == NOMINAL)
    assert data == expected_bytes(bridge, 0, np.full(bridge.grid.num_voxels, NOMINAL))
    assert bridge.next_layer == 1


def test_nan_inf_negative_out_of_range_replaced_and_rate_limited(ros, tmp_path):
    bridge, log = start_bridge(ros, tmp_path)
    ros.job(0)
    n = bridge.grid.num_voxels
    v = part_voxels(bridge, 1, 9)
    power = np.full(n, 260.0)
    power[v[0]] = math.nan          # nominal
    power[v[1]] = math.inf          # last good
    power[v[2]] = -math.inf         # last good
    power[v[3]] = -10.0             # negative: last good
    power[v[4]] = 1000.0            # above max_power: last good
    power[v[5]] = 100.0             # below min_power: last good
    power[v[6]] = 300.0             # +50 W: limited to +25
    power[v[7]] = 190.0             # -60 W: limited to -25
    power[v[8]] = 349.0             # +99 W: limited to +25
    expected = np.full(n, 260.0)
    expected[v[:6]] = NOMINAL
    expected[v[6]] = NOMINAL + DMAX
    expected[v[7]] = NOMINAL - DMAX
    expected[v[8]] = NOMINAL + DMAX
    send(ros, log, table_msg(bridge, 1, power), expect=lambda: bridge.next_layer == 2)
    job, data = read_back(ros.job(1))
    np.testing.assert_array_equal(bridge.last_good, expected)
    # The file is exactly the job of the safe table ...
    assert data == expected_bytes(bridge, 1, expected)
    # ... so every marked piece is in range and within max_change of the previous layer,
    # and the substituted and limited voxels really are in the job.
    p = mark_powers(job)
    assert p.min() >= PMIN and p.max() <= PMAX
    assert np.all(np.abs(p - NOMINAL) <= DMAX + 1e-9)
    assert set(np.round(p, 1)) == {225.0, 250.0, 260.0, 275.0}
    assert log.find('warning', '5 powers that are inf, negative or outside [150.0, 350.0] W')
    assert log.find('warning', '3 changes limited to 25.0 W')
    assert not log.find('error', '')


def test_max_change_holds_over_layers(ros, tmp_path):
    bridge, log = start_bridge(ros, tmp_path)
    previous = mark_powers(read_back(ros.job(0))[0])
    for layer in range(1, 6):
        send(ros, log, table_msg(bridge, layer, np.full(bridge.grid.num_voxels, PMAX)),
             expect=lambda: bridge.next_layer == layer + 1)
        p = mark_powers(read_back(ros.job(layer))[0])
        assert np.all(p == min(PMAX, NOMINAL + DMAX * layer)), (layer, np.unique(p))
        assert p.size == previous.size   # the prism's path is the same every layer
        assert np.all(np.abs(p - previous) <= DMAX + 1e-9)
        previous = p
    assert len(log.find('warning', 'changes limited to 25.0 W')) == 3


def test_wrong_grid_and_size_rejected_then_timeout_writes_last_good(ros, tmp_path):
    bridge, log = start_bridge(ros, tmp_path, table_timeout=0.5)
    ros.job(0)
    n = bridge.grid.num_voxels
    send(ros, log, table_msg(bridge, 1, np.full(n, 270.0)),
         expect=lambda: bridge.next_layer == 2)
    assert np.all(mark_powers(read_back(ros.job(1))[0]) == 270.0)

    g = bridge.grid
    shifted = VoxelGrid(g.origin_x + 0.5, g.origin_y, g.voxel_size, g.nx, g.ny)
    wrong_grid = power_table_msg(2, shifted, np.full(n, 290.0), NOMINAL, PMIN, PMAX)
    send(ros, log, wrong_grid)
    assert log.find('error', 'power table for layer 2 rejected: grid')
    wider = VoxelGrid(g.origin_x, g.origin_y, g.voxel_size, g.nx + 1, g.ny)
    send(ros, log, power_table_msg(2, wider, np.full(wider.num_voxels, 290.0), NOMINAL, PMIN,
                                   PMAX))
    assert len(log.find('error', 'power table for layer 2 rejected: grid')) == 2
    short = table_msg(bridge, 2, np.full(n, 290.0))
    short.power = to_float32_array(np.full(n - 1, 290.0))
    send(ros, log, short)
    assert log.find('error', f'{n - 1} powers for {n} voxels')
    assert bridge.next_layer == 2 and not any(j.layer == 2 for j in ros.jobs)

    # The layer ends without a usable table: after table_timeout the job is written with
    # the last good powers (270 W), and the log says so.
    t0 = time.monotonic()
    ros.done_pub.publish(LayerDone(layer=1, samples_sent=1))
    job, _ = read_back(ros.job(2, timeout=10.0))
    assert time.monotonic() - t0 >= 0.4
    assert np.all(mark_powers(job) == 270.0)
    assert log.find('info', 'layer 2: scan_2.xml')[0].endswith(
        'no table within 0.5 s: last good powers)')
    # The table of layer 2 arriving now is late: ignored, the job stays as written.
    written = Path(ros.job(2).job_path).read_bytes()
    send(ros, log, table_msg(bridge, 2, np.full(n, 290.0)))
    assert log.find('warning', 'power table for layer 2 ignored (stale)')
    assert Path(ros.job(2).job_path).read_bytes() == written
    assert bridge.next_layer == 3 and [j.layer for j in ros.jobs] == [0, 1, 2]


def test_stale_and_early_tables_ignored(ros, tmp_path):
    bridge, log = start_bridge(ros, tmp_path)
    ros.job(0)
    n = bridge.grid.num_voxels
    send(ros, log, table_msg(bridge, 1, np.full(n, 270.0)),
         expect=lambda: bridge.next_layer == 2)
    old = Path(ros.job(1).job_path).read_bytes()
    send(ros, log, table_msg(bridge, 1, np.full(n, 160.0)))
    assert log.find('warning', 'power table for layer 1 ignored (stale)')
    send(ros, log, table_msg(bridge, 4, np.full(n, 160.0)))
    assert log.find('warning', 'power table for layer 4 ignored (early)')
    assert bridge.next_layer == 2 and [j.layer for j in ros.jobs] == [0, 1]
    assert Path(ros.job(1).job_path).read_bytes() == old
    np.testing.assert_array_equal(bridge.last_good, 270.0)
    send(ros, log, table_msg(bridge, 2, np.full(n, 280.0)),
         expect=lambda: bridge.next_layer == 3)
    assert np.all(mark_powers(read_back(ros.job(2))[0]) == 280.0)


class Boom(OSError):
    """The simulated crash."""


def _fail_write(real):
    def write(fd, data):
        real(fd, bytes(data[:len(data) // 2]))   # half a chunk reaches the disk
        raise Boom('disk gone mid-write')
    return write


def _fail(*args, **kwargs):
    raise Boom('crash')


@pytest.mark.parametrize('where', ['write', 'fsync', 'replace'])
def test_crash_while_writing_keeps_old_file(ros, tmp_path, monkeypatch, where):
    bridge, log = start_bridge(ros, tmp_path)
    ros.job(0)
    xml = tmp_path / 'scan_1.xml'
    # scan_1.xml of an earlier run of the build (nominal powers).
    jobfile.write_job(plan_layer(bridge.part, 1, bridge.scan, bridge.grid),
                      np.full(bridge.grid.num_voxels, NOMINAL), xml)
    old = xml.read_bytes()
    before = sorted(p.name for p in tmp_path.iterdir())
    n = bridge.grid.num_voxels
    with monkeypatch.context() as m:
        m.setattr(os, where, _fail_write(os.write) if where == 'write' else _fail)
        ros.table_pub.publish(table_msg(bridge, 1, np.full(n, 270.0)))
        with pytest.raises(FatalError, match='layer 1: cannot write its job files in .*: '
                           '(disk gone mid-write|crash); no job published, the build stops'):
            ros.spin_until(lambda: False, timeout=20.0)
    # The node stops while writing: the old file is intact, no temporary file is left, and
    # no LayerJob went out for a file that was not written.
    assert xml.read_bytes() == old
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    assert not list(tmp_path.glob('.*tmp'))
    assert not any(j.layer == 1 for j in ros.jobs)
    # Written without the fault, the same table gives the complete new file.
    send(ros, log, table_msg(bridge, 1, np.full(n, 270.0)),
         expect=lambda: bridge.next_layer == 2)
    job, data = read_back(ros.job(1))
    assert data != old and np.all(mark_powers(job) == 270.0)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(before + ['scan_1.rtc5'])


def test_first_job_waits_for_its_subscribers(ros, tmp_path):
    bridge, log = start_bridge(ros, tmp_path, wait_for_subscribers=2, wait_timeout=60.0)
    # One subscriber (the peer) is not enough: nothing is written or published meanwhile.
    assert not ros.spin_until(lambda: bool(ros.jobs), timeout=1.5)
    assert not (tmp_path / 'scan_0.xml').exists() and bridge.next_layer == 0
    late = []
    ros.peer.create_subscription(LayerJob, 'pbf/job', late.append, qos.LATCHED_SUB_QOS)
    assert ros.job(0).layer == 0
    assert ros.spin_until(lambda: bool(late))
    assert (tmp_path / 'scan_0.xml').is_file() and not log.find('warning', 'starting anyway')


def test_first_job_goes_out_after_the_wait_times_out(ros, tmp_path):
    _, log = start_bridge(ros, tmp_path, wait_for_subscribers=5, wait_timeout=0.5)
    assert ros.job(0).layer == 0
    assert log.find('warning', 'only 1 of 5 job subscribers')


def _restart(ros: Ros, bridge: ScannerBridge, job_dir: Path, table=None, **params):
    """Destroy ``bridge`` (as a kill would end it) and start another on the same job_dir.

    ``table`` is published in between: the latched table the new node gets first.
    """
    ros.executor.remove_node(bridge)
    ros.nodes.remove(bridge)
    bridge.destroy_node()
    ros.jobs.clear()
    if table is not None:
        ros.table_pub.publish(table)
    return start_bridge(ros, job_dir, **params)


def test_job_bytes_travel_with_the_layer_job(ros, tmp_path):
    bridge, log = start_bridge(ros, tmp_path)
    job = ros.job(0)
    assert bytes(job.job_data) == Path(job.job_path).read_bytes()
    assert hashlib.sha256(bytes(job.job_data)).hexdigest() == job.sha256


def test_a_restarted_bridge_resumes_and_writes_no_job_twice(ros, tmp_path):
    """Killed after a job, a bridge publishes that job again and writes the next one once."""
    bridge, log = start_bridge(ros, tmp_path)
    n = bridge.grid.num_voxels
    ros.job(0)
    send(ros, log, table_msg(bridge, 1, np.full(n, 270.0)), expect=lambda: bridge.next_layer == 2)
    job1 = ros.job(1)
    stat1 = (tmp_path / 'scan_1.xml').stat()
    bridge, log = _restart(ros, bridge, tmp_path)
    again = ros.job(1)
    assert (again.sha256, bytes(again.job_data)) == (job1.sha256, bytes(job1.job_data))
    assert bridge.next_layer == 2 and not any(j.layer == 0 for j in ros.jobs)
    np.testing.assert_array_equal(bridge.last_good, 270.0)   # max_change from the resumed table
    send(ros, log, table_msg(bridge, 2, np.full(n, 310.0)), expect=lambda: bridge.next_layer == 3)
    assert np.all(mark_powers(read_back(ros.job(2))[0]) == 295.0)
    assert (tmp_path / 'scan_1.xml').stat().st_ino == stat1.st_ino      # never rewritten
    # Killed after the job file of layer 3 but before its state: the restarted node computes
    # the same job from the same table and finds it written; it publishes it, writes nothing.
    state = (tmp_path / 'bridge_state.json').read_bytes()
    send(ros, log, table_msg(bridge, 3, np.full(n, 310.0)), expect=lambda: bridge.next_layer == 4)
    stat3 = (tmp_path / 'scan_3.xml').stat()
    (tmp_path / 'bridge_state.json').write_bytes(state)
    bridge, log = _restart(ros, bridge, tmp_path)
    assert bridge.next_layer == 3
    send(ros, log, table_msg(bridge, 3, np.full(n, 310.0)), expect=lambda: bridge.next_layer == 4)
    assert log.find('info', 'layer 3: scan_3.xml published again')
    assert (tmp_path / 'scan_3.xml').stat().st_ino == stat3.st_ino
    # A job file with other bytes than the resumed node computes is kept, and the node stops.
    (tmp_path / 'bridge_state.json').write_bytes(state)
    bridge, log = _restart(ros, bridge, tmp_path, table=table_msg(bridge, 3, np.full(n, 300.0)))
    with pytest.raises(FatalError, match='layer 3: .*scan_3.xml exists with other content'):
        ros.spin_until(lambda: False, timeout=20.0)
    assert (tmp_path / 'scan_3.xml').stat().st_ino == stat3.st_ino
