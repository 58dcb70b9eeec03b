# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""The viewer topics in-process: image streams, map and table images, /diagnostics.

One layer of the prism runs through the plant, voxelizer and SILC nodes (cheap plant, SILC
from layer 0) in a private context; a peer records every topic. The images are decoded and
compared with what they come from: the frames (by stamp), the voxelizer's ``layer_0.npz`` and
SILC's ``power_1.npz``; the preview with matplotlib's own viridis.
"""

from contextlib import closing

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from matplotlib import colormaps
import numpy as np
from pbf_core import jobfile, run_files, voxelize
from pbf_core.geometry import make_part
from pbf_core.scanpath import part_grid, plan_layer, ScanParams
from pbf_interfaces.msg import LayerJob, MeltPoolFrame, PowerTable, VoxelMap
from pbf_silc.node import SilcNode
from pbf_sim_plant.node import SimPlant
from pbf_tools import qos
from pbf_tools.conversions import float32_field, frame_image, grid_to_msg, image_pixels
from pbf_tools.testing import private_domain, RosHarness
from pbf_voxelizer.node import Voxelizer
import pytest
from sensor_msgs.msg import CameraInfo, Image

pytestmark = pytest.mark.ros

PART = make_part('prism', layer_thickness=0.04)
SCAN = ScanParams(voxel_size=0.5, grid_margin=1.0)
GRID = part_grid(PART, 0.5, 1.0)
IMAGE_TOPICS = {'pbf/melt_pool/image_raw': Image, 'pbf/melt_pool/camera_info': CameraInfo,
                'pbf/voxel_map/image': Image, 'pbf/voxel_map/preview': Image,
                'pbf/voxel_map/live': VoxelMap, 'pbf/power_table/image': Image,
                'pbf/power_table/preview': Image}


class Harness(RosHarness):
    """A private context; the peer records frames, maps, tables, images and diagnostics."""

    def __init__(self, domain_id: int) -> None:
        super().__init__(domain_id, 'view_test_peer', spin_timeout=60.0)
        self.got = {name: [] for name in IMAGE_TOPICS}
        self.frames, self.maps, self.tables, self.diagnostics = [], [], [], []
        self.job_pub = self.peer.create_publisher(LayerJob, 'pbf/job', qos.LATCHED_QOS)
        sub = self.peer.create_subscription
        sub(MeltPoolFrame, 'pbf/melt_pool', self.frames.append, qos.STREAM_QOS)
        sub(VoxelMap, 'pbf/voxel_map', self.maps.append, qos.LATCHED_SUB_QOS)
        sub(PowerTable, 'pbf/power_table', self.tables.append, qos.LATCHED_SUB_QOS)
        sub(DiagnosticArray, '/diagnostics', self.diagnostics.append, qos.DIAGNOSTICS_QOS)
        for name, kind in IMAGE_TOPICS.items():
            # Reliable and keep all, to count what is sent: the plant sends its layer in a
            # burst, which a viewer's keep-last-5 best-effort reader would thin out.
            profile = qos.LATCHED_SUB_QOS if name.endswith(('/image', '/preview')) \
                else qos.STREAM_QOS
            sub(kind, name, self.got[name].append, profile)

    def statuses(self) -> dict:
        """Return the latest status of every name seen on /diagnostics."""
        out = {}
        for arr in self.diagnostics:
            for st in arr.status:
                out[st.name] = st
        return out


def values(status: DiagnosticStatus) -> dict:
    return {kv.key: kv.value for kv in status.values}


@pytest.fixture(scope='module')
def layer_run(tmp_path_factory):
    """One layer through plant, voxelizer and SILC; the harness after the table is in."""
    tmp = tmp_path_factory.mktemp('view')
    plan = plan_layer(PART, 0, SCAN, GRID)
    job = jobfile.build_job(plan, np.full(GRID.num_voxels, 250.0), lookup='forward',
                            nominal_power=250.0, min_power=150.0, max_power=350.0)
    path = tmp / 'scan_0.xml'
    sha = jobfile.save_job(job, path)
    msg = LayerJob(layer=0, job_path=str(path), sha256=sha, num_samples=plan.num_samples,
                   sample_rate=SCAN.sample_rate, grid=grid_to_msg(GRID))
    mp = pytest.MonkeyPatch()
    with private_domain(mp) as lock, closing(Harness(lock.domain_id)) as h:
        h.node(Voxelizer, output_dir=str(tmp / 'layers'), live_period=0.05)
        h.node(SilcNode, state_dir=str(tmp / 'state'), output_dir=str(tmp / 'layers'),
               start_layer=0)
        h.node(SimPlant, mesh_size=0.2, window_layers=4, wait_for_subscribers=2,
               wait_timeout=20.0)
        h.job_pub.publish(msg)
        assert h.spin_until(lambda: h.tables and h.got['pbf/power_table/preview'])
        # bounded generously: each wait ends as soon as its condition holds
        h.spin_until(lambda: len(h.got['pbf/melt_pool/image_raw']) * 200 >= plan.num_samples,
                     timeout=60.0)
        # and SILC's status from after its table (the two topics arrive in either order)
        t = h.tables[-1].header.stamp
        h.spin_until(lambda: any(
            a.status and a.status[0].name.startswith('silc:')
            and (a.header.stamp.sec, a.header.stamp.nanosec) >= (t.sec, t.nanosec)
            for a in h.diagnostics), timeout=60.0)
        yield h, tmp, plan.num_samples
    mp.undo()


def test_melt_pool_images_are_the_frames_at_the_throttled_rate(layer_run):
    h, _, n = layer_run
    frames = {(f.header.stamp.sec, f.header.stamp.nanosec): f for f in h.frames}
    images = h.got['pbf/melt_pool/image_raw']
    # 10 Hz of a 2 kHz stream: every 200th frame, from frame 0
    assert len(images) == len(range(0, n, 200))
    for img in images:
        frame = frames[(img.header.stamp.sec, img.header.stamp.nanosec)]
        assert frame.sample % 200 == 0
        assert img.encoding == 'mono8' and img.header.frame_id == frame.header.frame_id
        np.testing.assert_array_equal(image_pixels(img), frame_image(frame))
    infos = h.got['pbf/melt_pool/camera_info']
    assert [(i.header.stamp.sec, i.header.stamp.nanosec) for i in infos] == \
        [(i.header.stamp.sec, i.header.stamp.nanosec) for i in images]
    assert all((i.width, i.height) == (64, 64) for i in infos)


def test_map_and_table_images_hold_the_saved_values(layer_run):
    h, tmp, _ = layer_run
    saved = voxelize.load_layer_npz(voxelize.layer_npz_path(tmp / 'layers', 0))
    image = image_pixels(h.got['pbf/voxel_map/image'][-1])
    assert image.shape == (GRID.ny, GRID.nx) and image.dtype == np.float32
    # row 0 of the picture is the grid's last row (the plate seen from above)
    np.testing.assert_array_equal(image[::-1].ravel(), saved.y_s.astype(np.float32))
    np.testing.assert_array_equal(image[::-1].ravel(), float32_field(h.maps[-1].values))
    table = run_files.load_power_npz(run_files.power_npz_path(tmp / 'layers', 1))
    power = image_pixels(h.got['pbf/power_table/image'][-1])
    np.testing.assert_array_equal(power[::-1].ravel(), table.power.astype(np.float32))
    assert np.nanmin(power) < 250.0 < np.nanmax(power)   # SILC acted on layer 0's map


@pytest.mark.parametrize('topic, lo, hi', [('pbf/voxel_map', 0.0, 100.0),
                                           ('pbf/power_table', 150.0, 350.0)])
def test_previews_are_viridis_on_the_stated_scale(layer_run, topic, lo, hi):
    h, _, _ = layer_run
    values = image_pixels(h.got[f'{topic}/image'][-1]).astype(np.float64)
    preview = image_pixels(h.got[f'{topic}/preview'][-1])
    assert preview.shape == values.shape + (3,)
    finite = np.isfinite(values)
    expect = colormaps['viridis'](np.clip((values[finite] - lo) / (hi - lo), 0, 1))[:, :3]
    assert np.abs(preview[finite].astype(float) - 255 * expect).max() <= 3.0
    assert (preview[~finite] == 0).all()


def test_live_map_fills_in_towards_the_final_one(layer_run):
    h, _, n = layer_run
    live = h.got['pbf/voxel_map/live']
    received = [m.samples_received for m in live]
    assert live and received == sorted(received) and received[-1] <= n
    final = float32_field(h.maps[-1].values)
    last = float32_field(live[-1].values)
    seen = np.isfinite(last)
    assert 0 < seen.sum() <= np.isfinite(final).sum()
    if received[-1] == n:
        np.testing.assert_array_equal(last, final)


def test_every_node_reports_its_counts_on_diagnostics(layer_run):
    h, _, n = layer_run
    st = h.statuses()
    assert {'sim_plant: frames', 'sim_plant: layer', 'voxelizer: frames', 'voxelizer: layer',
            'silc: controller'} <= set(st)
    assert values(st['sim_plant: frames'])['frames published'] == str(n)
    assert values(st['sim_plant: frames'])['images published'] == str(len(range(0, n, 200)))
    assert values(st['voxelizer: frames'])['frames received'] == str(n)
    assert values(st['voxelizer: layer'])['maps published'] == '1'
    assert float(values(st['voxelizer: layer'])['layer-end latency, last [ms]']) >= 0
    ctrl = values(st['silc: controller'])
    assert ctrl['maps accepted'] == '1' and ctrl['maps rejected'] == '0'
    assert ctrl['law'].startswith('P-type') and float(ctrl['gamma [W/px]']) == 0.2
    assert st['sim_plant: frames'].hardware_id == 'simulated plant (prism)'
    assert all(s.level == DiagnosticStatus.OK for s in st.values()), \
        {k: s.message for k, s in st.items() if s.level != DiagnosticStatus.OK}


def test_turning_the_images_off_removes_their_topics(monkeypatch, tmp_path):
    with private_domain(monkeypatch) as lock, closing(Harness(lock.domain_id)) as h:
        nodes = [h.node(SimPlant, mesh_size=0.2, window_layers=4, image_rate=0.0,
                        diagnostic_period=0.0),
                 h.node(Voxelizer, output_dir=str(tmp_path), map_images=False, live_period=0.0),
                 h.node(SilcNode, state_dir=str(tmp_path / 's'), table_images=False)]

        def published():
            return [{t for t, _ in n.get_publisher_names_and_types_by_node(n.get_name(), '/')}
                    for n in nodes]
        assert h.spin_until(lambda: all('/parameter_events' in t for t in published()), 10.0)
        names = published()
    for topics in names:
        assert not {'/' + t for t in IMAGE_TOPICS} & topics
    assert '/diagnostics' not in names[0] and '/pbf/melt_pool' in names[0]
    assert '/diagnostics' in names[1] and '/diagnostics' in names[2]


def test_silc_reports_the_model_laws_scales(monkeypatch, tmp_path):
    with private_domain(monkeypatch) as lock, closing(Harness(lock.domain_id)) as h:
        silc = h.node(SilcNode, state_dir=str(tmp_path / 's'), law='model')
        status = {s.name: s for s in silc.diagnostics.statuses()}['silc: controller']
        silc.controller.state.law.k_own = 0.42
        learned = {s.name: s for s in silc.diagnostics.statuses()}['silc: controller']
    kv = values(status)
    assert kv['law'].startswith('model-based')
    assert kv['model k_own [px/W]'] == kv['model k_carried [px per model unit]'] == \
        'not yet learned'
    assert values(learned)['model k_own [px/W]'] == '0.42'


def test_frames_that_stop_mid_layer_are_an_error_with_what_to_check(monkeypatch, tmp_path):
    import time

    from pbf_tools.conversions import frame_msg
    plan = plan_layer(PART, 0, SCAN, GRID)
    job = jobfile.build_job(plan, np.full(GRID.num_voxels, 250.0), lookup='forward',
                            nominal_power=250.0, min_power=150.0, max_power=350.0)
    path = tmp_path / 'scan_0.xml'
    msg = LayerJob(layer=0, job_path=str(path), sha256=jobfile.save_job(job, path),
                   num_samples=plan.num_samples, sample_rate=SCAN.sample_rate,
                   grid=grid_to_msg(GRID))
    with private_domain(monkeypatch) as lock, closing(Harness(lock.domain_id)) as h:
        vox = h.node(Voxelizer, output_dir=str(tmp_path / 'layers'), stall_timeout=0.2)
        frames = h.peer.create_publisher(MeltPoolFrame, 'pbf/melt_pool', qos.STREAM_QOS)
        h.job_pub.publish(msg)
        assert h.spin_until(lambda: 0 in vox.layers and frames.get_subscription_count(), 20.0)

        def layer_status():
            return {s.name: s for s in vox.diagnostics.statuses()}['voxelizer: layer']
        image = np.zeros((64, 64), np.uint8)
        for k in range(50):
            frames.publish(frame_msg(0, k, image))
        assert h.spin_until(lambda: vox.layers[0].samples_received == 50, 10.0)
        assert layer_status().level == DiagnosticStatus.OK
        stopped = time.monotonic()
        assert h.spin_until(lambda: layer_status().level == DiagnosticStatus.ERROR, 5.0)
        assert time.monotonic() - stopped >= 0.2
        text = layer_status().message
    assert text.startswith('frames of layer 0 stopped') and f'at 50 of {plan.num_samples}' in text
    assert 'check that the camera (or plant) is running' in text
