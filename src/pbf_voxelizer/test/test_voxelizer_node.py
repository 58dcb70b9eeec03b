# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Voxelizer node in-process: known per-sample areas give exactly Q y_t; bad frames never count.

The node runs in a private rclpy Context on a ROS domain of its own (flock'ed by
:func:`pbf_tools.procs.allocate_domain`); a peer node in the same SingleThreadedExecutor
publishes a real prism job, synthetic frames whose melt-pool area is known exactly, and
LayerDone, and receives the VoxelMaps. Every wait is a bounded ``spin_once`` loop. The
expected map is built here from the plan's own sample-to-voxel registration.
"""

from pathlib import Path
import time

import numpy as np
from pbf_core import jobfile
from pbf_core.geometry import make_part
from pbf_core.scanpath import part_grid, plan_layer, ScanParams
from pbf_core.voxelize import load_layer_npz
from pbf_interfaces.msg import FrameRequest, LayerDone, LayerJob, MeltPoolFrame, VoxelMap
from pbf_tools import qos
from pbf_tools.conversions import frame_msg, grid_to_msg
from pbf_tools.testing import private_domain, record_log, RosHarness
from pbf_voxelizer.node import Voxelizer
import pytest
import scipy.sparse as sp

pytestmark = pytest.mark.ros

PART = make_part('prism', layer_thickness=0.04)
SCAN = ScanParams(voxel_size=0.5, grid_margin=1.0)
GRID = part_grid(PART, 0.5, 1.0)
H = W = 64


class Layer:
    """A planned prism layer, its job file, and known per-sample melt-pool areas."""

    def __init__(self, directory: Path, layer: int) -> None:
        self.layer = layer
        self.plan = plan_layer(PART, layer, SCAN, GRID)
        self.n = self.plan.num_samples
        path = directory / f'scan_{layer}.xml'
        sha = jobfile.write_job(self.plan, np.full(GRID.num_voxels, 250.0), path,
                                lookup='forward', min_power=150.0, max_power=350.0)
        self.job = LayerJob(layer=layer, job_path=str(path), sha256=sha, num_samples=self.n,
                            sample_rate=2000.0, grid=grid_to_msg(GRID))
        # Frame k is taken at position p(k + 1) (Q's column j is y_t(j + 1)).
        self.voxel = self.plan.voxel[1:]
        self.area = 1 + (np.arange(self.n) * 37 + 11 * layer) % 90

    def frame(self, k: int, area=None) -> MeltPoolFrame:
        """Return frame ``k`` with exactly ``area`` pixels at or above the threshold (100)."""
        img = np.zeros(H * W, np.uint8)
        a = int(self.area[k] if area is None else area)
        img[:a] = 200
        img[a:a + 300] = 99     # dim, just below the threshold
        return frame_msg(self.layer, k, img.reshape(H, W))

    def q(self) -> sp.csr_matrix:
        """Return Q (num_voxels x N_t): 1 / c_i for the samples of voxel i."""
        c = np.bincount(self.voxel, minlength=GRID.num_voxels)
        return sp.csr_matrix((1.0 / c[self.voxel], (self.voxel, np.arange(self.n))),
                             shape=(GRID.num_voxels, self.n))

    def expected(self, received: np.ndarray):
        """Return (y_s, counts) over the received samples only (NaN where none)."""
        counts = np.bincount(self.voxel[received], minlength=GRID.num_voxels)
        sums = np.bincount(self.voxel[received], weights=self.area[received],
                           minlength=GRID.num_voxels)
        with np.errstate(invalid='ignore', divide='ignore'):
            y_s = np.where(counts > 0, sums / counts, np.nan)
        return y_s, counts

    def voxels_by_size(self):
        """Return the part voxels, most samples first."""
        c = np.bincount(self.voxel, minlength=GRID.num_voxels)
        order = np.argsort(-c, kind='stable')
        return order[c[order] > 0]


class Harness(RosHarness):
    """A private context with the voxelizer and a peer that feeds it and takes its maps."""

    def __init__(self, domain_id: int, out: Path, grace_period: float, **params) -> None:
        super().__init__(domain_id, 'voxelizer_test_peer', spin_timeout=30.0)
        self.maps = []
        self.job_pub = self.peer.create_publisher(LayerJob, 'pbf/job', qos.LATCHED_QOS)
        self.done_pub = self.peer.create_publisher(LayerDone, 'pbf/layer_done', qos.LATCHED_QOS)
        self.frame_pub = self.peer.create_publisher(MeltPoolFrame, 'pbf/melt_pool',
                                                    qos.STREAM_QOS)
        self.peer.create_subscription(VoxelMap, 'pbf/voxel_map', self.maps.append,
                                      qos.LATCHED_SUB_QOS)
        self.out = out
        self.requests = []
        self.peer.create_subscription(FrameRequest, 'pbf/frame_request', self.requests.append,
                                      qos.LATCHED_SUB_QOS)
        self.vox = self.node(Voxelizer, output_dir=str(out), grace_period=grace_period,
                             **params)
        self.log = record_log(self.vox)
        self.published = []
        real = self.vox.pub.publish
        self.vox.pub.publish = lambda msg: (self.published.append(msg.layer), real(msg))[1]
        # Count the frames the node's subscription delivers (to know when all are in).
        self.taken = 0
        (sub,) = [s for s in self.vox.subscriptions if s.msg_type is MeltPoolFrame]
        sub.callback = self._count(sub.callback)
        assert self.spin_until(lambda: self.frame_pub.get_subscription_count() > 0)

    def _count(self, callback):
        def counted(msg):
            self.taken += 1
            callback(msg)
        return counted

    def job(self, layer: Layer) -> None:
        """Publish a layer's job and wait until the voxelizer has prepared it."""
        self.job_pub.publish(layer.job)
        assert self.spin_until(lambda: layer.layer in self.vox.layers
                               or layer.layer in self.vox.published)

    def frames(self, msgs) -> None:
        """Publish frames and spin until the voxelizer's callback has taken every one."""
        want = self.taken
        for msg in msgs:
            self.frame_pub.publish(msg)
            want += 1
        assert self.spin_until(lambda: self.taken >= want), f'{self.taken} of {want} frames'

    def done(self, layer: Layer, sent=None) -> None:
        self.done_pub.publish(LayerDone(layer=layer.layer, job_sha256=layer.job.sha256,
                                        samples_sent=layer.n if sent is None else sent))

    def voxel_map(self, layer: int, timeout: float = 30.0) -> VoxelMap:
        assert self.spin_until(lambda: any(m.layer == layer for m in self.maps), timeout), \
            f'no map of layer {layer}'
        return [m for m in self.maps if m.layer == layer][0]


@pytest.fixture
def make(monkeypatch, tmp_path):
    made = []
    with private_domain(monkeypatch) as lock:

        def factory(grace_period=30.0, **params):
            h = Harness(lock.domain_id, tmp_path / 'layers', grace_period, **params)
            made.append(h)
            return h
        try:
            yield factory
        finally:
            for h in made:
                h.close()


def values(msg: VoxelMap) -> np.ndarray:
    return np.frombuffer(msg.values, dtype=np.float32)


def counts(msg: VoxelMap) -> np.ndarray:
    return np.frombuffer(msg.counts, dtype=np.uint32)


def test_complete_layer_gives_exactly_q_y_t(make, tmp_path):
    h = make()
    lay = Layer(tmp_path, 3)
    h.job(lay)
    h.frames(lay.frame(k) for k in range(lay.n))
    h.done(lay)
    msg = h.voxel_map(3)
    y_s = lay.q() @ lay.area.astype(float)
    part = np.bincount(lay.voxel, minlength=GRID.num_voxels) > 0
    y_s[~part] = np.nan
    saved = load_layer_npz(h.out / 'layer_3.npz')
    np.testing.assert_array_equal(saved.y_t, lay.area)
    np.testing.assert_allclose(saved.y_s, y_s, rtol=1e-12, atol=0)
    np.testing.assert_array_equal(np.isnan(saved.y_s), ~part)
    np.testing.assert_array_equal(values(msg), saved.y_s.astype(np.float32))
    np.testing.assert_array_equal(counts(msg), np.bincount(lay.voxel,
                                                           minlength=GRID.num_voxels))
    assert (msg.samples_received, msg.samples_expected) == (lay.n, lay.n)
    assert (msg.feature, msg.unit, msg.layer) == ('area', 'px', 3)
    assert (msg.grid.nx, msg.grid.ny) == (GRID.nx, GRID.ny)
    assert h.published == [3]
    assert not h.log.find('warning', '') and not h.log.find('error', '')


def test_dropped_duplicate_malformed_wrong_layer_out_of_order_and_late_frames(make, tmp_path):
    h = make(grace_period=0.3)
    lay = Layer(tmp_path, 2)
    n = lay.n
    vox = lay.voxels_by_size()
    sets = {v: np.flatnonzero(lay.voxel == v) for v in vox[:3]}
    received = np.ones(n, bool)
    received[sets[vox[0]]] = False                 # voxel A: every sample dropped -> NaN
    half = sets[vox[1]][::2]
    received[half] = False                         # voxel B: half of its samples dropped
    malformed = sets[vox[2]][:4]                   # voxel C: four samples only malformed
    received[malformed] = False
    late_order = sets[vox[2]][5]                   # arrives after a later sample: rejected
    received[late_order] = False
    duplicates = np.flatnonzero(received)[10:15]

    msgs = []
    for k in range(n):
        if k == late_order:
            continue
        if received[k]:
            msgs.append(lay.frame(k))
        if k in duplicates:
            msgs.append(lay.frame(k, area=4000))   # a second, different frame of k
        if k == late_order + 3:
            msgs.append(lay.frame(late_order))
    bad = []
    for j, k in enumerate(malformed):
        f = lay.frame(k, area=4000)
        if j == 0:
            f.image.width = f.image.step = 32      # wrong size (header)
        elif j == 1:
            f.image.encoding = 'rgb8'              # wrong encoding
        elif j == 2:
            f.image.data = bytes(H * W - 1)        # wrong size (data)
        else:
            f.image.encoding = 'mono16'            # wrong encoding
        bad.append(f)
    msgs[100:100] = bad
    other = lay.frame(7, area=4000)
    other.layer = 9                                # a layer without a job: held, never used
    msgs.insert(50, other)

    h.job(lay)
    h.frames(msgs)
    t0 = time.monotonic()
    h.done(lay)
    msg = h.voxel_map(2)
    assert time.monotonic() - t0 >= 0.25           # incomplete: published after the grace
    y_s, c = lay.expected(received)
    np.testing.assert_array_equal(counts(msg), c)
    np.testing.assert_array_equal(values(msg), y_s.astype(np.float32))
    assert np.isnan(values(msg)[vox[0]]) and counts(msg)[vox[0]] == 0
    assert counts(msg)[vox[1]] == len(sets[vox[1]]) - len(half) > 0
    assert values(msg)[vox[1]] == np.float32(lay.area[sets[vox[1]][1::2]].mean())
    assert counts(msg)[vox[2]] == len(sets[vox[2]]) - 5
    assert msg.samples_received == received.sum() < msg.samples_expected == n
    assert np.nanmax(values(msg)) < 100            # no 4000 px frame was averaged in
    saved = load_layer_npz(h.out / 'layer_2.npz')
    rejects = {k: v for k, v in saved.rejects.items() if v}
    assert rejects == {'duplicate': 5, 'wrong_size': 2, 'wrong_encoding': 2,
                       'out_of_order': 1}
    assert list(h.vox.pending) == [9] and len(h.vox.pending[9]) == 1
    line = h.log.find('warning', 'layer 2: map of')
    assert len(line) == 1 and f'from {received.sum()}/{n} frames, {n} sent' in line[0]

    # Late frames of the published layer are counted and dropped; no second map.
    before = (h.out / 'layer_2.npz').read_bytes()
    h.frames(lay.frame(k) for k in sets[vox[0]])
    assert h.vox.late == len(sets[vox[0]])
    assert h.published == [2]
    assert (h.out / 'layer_2.npz').read_bytes() == before


def test_map_published_once_per_layer(make, tmp_path):
    h = make()
    lay = Layer(tmp_path, 4)
    h.job(lay)
    h.frames(lay.frame(k) for k in range(lay.n))
    h.done(lay)
    first = h.voxel_map(4)
    # The same job, LayerDone and frames again: nothing new.
    h.job(lay)
    h.done(lay)
    h.frames(lay.frame(k) for k in range(0, lay.n, 50))
    # The next layer's frames arrive before its job (held), its LayerDone before the last
    # frame: it is published as soon as it is complete, long before the 30 s grace.
    nxt = Layer(tmp_path, 5)
    h.frames(nxt.frame(k) for k in range(nxt.n - 10))
    assert h.vox.num_pending == nxt.n - 10
    t0 = time.monotonic()
    h.job(nxt)
    h.done(nxt)
    h.frames(nxt.frame(k) for k in range(nxt.n - 10, nxt.n))
    second = h.voxel_map(5)
    assert time.monotonic() - t0 < 10.0
    assert h.published == [4, 5]
    assert [m.layer for m in h.maps] == [4, 5]
    assert first.samples_received == lay.n and second.samples_received == nxt.n
    y_s, c = nxt.expected(np.ones(nxt.n, bool))
    np.testing.assert_array_equal(values(second), y_s.astype(np.float32))
    assert h.vox.late == len(range(0, lay.n, 50))
    assert sorted(p.name for p in h.out.iterdir()) == ['layer_4.npz', 'layer_5.npz']
    # the late frames of layer 4 are one line, logged as the next layer starts
    assert len(h.log.find('warning', 'came after its map')) == 1
    assert h.log.find('warning', f'layer 4: {len(range(0, lay.n, 50))} frame(s) came after')


def test_grace_period_publishes_without_all_frames(make, tmp_path):
    h = make(grace_period=0.5)
    lay = Layer(tmp_path, 1)
    h.job(lay)
    keep = np.zeros(lay.n, bool)
    keep[:lay.n // 3] = True                       # the plant stopped a third of the way
    # The frames are all taken before the LayerDone starts the grace period, so the map
    # holds exactly them however slowly a loaded machine delivers them.
    h.frames(lay.frame(k) for k in np.flatnonzero(keep))
    t0 = time.monotonic()
    h.done(lay, sent=int(keep.sum()))
    msg = h.voxel_map(1, timeout=10.0)
    assert time.monotonic() - t0 >= 0.45
    y_s, c = lay.expected(keep)
    np.testing.assert_array_equal(values(msg), y_s.astype(np.float32))
    np.testing.assert_array_equal(counts(msg), c)
    assert (msg.samples_received, msg.samples_expected) == (keep.sum(), lay.n)
    assert np.isnan(values(msg)[c == 0]).all() and (c == 0).sum() > (counts(msg) > 0).sum() / 4
    assert h.log.find('warning', f'from {keep.sum()}/{lay.n} frames, {keep.sum()} sent')
    assert h.published == [1]
    assert (h.out / 'layer_1.npz').is_file()


def test_frames_missing_after_the_layer_done_are_asked_for_again(make, tmp_path):
    """A voxelizer that lost frames (restarted mid-layer) gets them again from the source."""
    h = make(grace_period=20.0, resend_after=0.3)
    lay = Layer(tmp_path, 2)
    lay.job.job_data = Path(lay.job.job_path).read_bytes()   # bytes, as the bridge sends them
    Path(lay.job.job_path).unlink()
    h.job(lay)
    lost = np.arange(lay.n // 3, 2 * lay.n // 3)
    h.frames(lay.frame(k) for k in np.setdiff1d(np.arange(lay.n), lost))
    t0 = time.monotonic()
    h.done(lay)
    assert h.spin_until(lambda: h.requests, timeout=10.0)
    (req,) = h.requests
    assert (req.layer, req.job_sha256) == (2, lay.job.sha256)
    np.testing.assert_array_equal(np.asarray(req.samples), lost)
    h.frames(lay.frame(k) for k in req.samples)         # sent again, after later ones
    msg = h.voxel_map(2, timeout=10.0)
    assert time.monotonic() - t0 < 10.0                   # complete: no grace period waited
    y_s, c = lay.expected(np.ones(lay.n, bool))
    np.testing.assert_array_equal(values(msg), y_s.astype(np.float32))
    assert (msg.samples_received, msg.samples_expected) == (lay.n, lay.n)
    assert h.log.find('warning', f'layer 2: {lost.size} of {lay.n} frames missing')


def test_a_restarted_voxelizer_publishes_its_newest_map_again(make, tmp_path):
    h = make()
    lay = Layer(tmp_path, 3)
    h.job(lay)
    h.frames(lay.frame(k) for k in range(lay.n))
    h.done(lay)
    first = h.voxel_map(3)
    h.close()
    again = make()                      # the same output_dir: its maps are the done layers
    msg = again.voxel_map(3)
    np.testing.assert_array_equal(values(msg), values(first))
    assert 3 in again.vox.published
    again.job(lay)                      # the latched job of a mapped layer is not taken again
    assert 3 not in again.vox.layers
