# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Camera node in-process: emulated Basler, folder replay through voxelizer and SILC, loss.

Each test runs its nodes in a private rclpy Context on a ROS domain of its own (see
``conftest.py``), with a peer node that publishes the LayerJob and records what comes out,
all in one SingleThreadedExecutor with bounded ``spin_once`` loops. The camera node grabs in
its own capture thread. The pylon tests use pylon's camera emulation (``PYLON_CAMEMU``).
"""

import cv2
import numpy as np
from pbf_camera.node import CameraNode
from pbf_silc.node import SilcNode
from pbf_sim_plant.node import SimPlant
from pbf_tools.conversions import float32_field, frame_image
from pbf_voxelizer.node import Voxelizer
import pytest

pytestmark = pytest.mark.ros

FAST = {'frame_timeout': 2.0, 'reconnect_initial': 0.05, 'reconnect_max': 0.2}


def pylon_camera(ros, **params):
    values = {'source': 'pylon', 'frame_rate': 2000.0, 'exposure_us': 100.0, **FAST}
    values.update(params)
    return ros.node(CameraNode, **values)


def blobs(folder, n=8):
    """Write ``n`` 64x64 melt-pool-like images (a bright disc of growing radius)."""
    folder.mkdir()
    for k in range(n):
        img = np.full((64, 64), 5, np.uint8)
        cv2.circle(img, (32, 32), 3 + k, 230, -1)
        cv2.imwrite(str(folder / f'blob_{k}.png'), img)
    return folder


def test_emulated_basler_layer_to_voxel_map(ros, make_layer, tmp_path):
    images = blobs(tmp_path / 'emu_images')
    camera = pylon_camera(ros, emulation_images=str(images), serial_number='0815-0001')
    ros.node(Voxelizer, output_dir=str(tmp_path / 'layers'))
    ros.wait_matched(camera, frame_subscribers=2)
    layer = make_layer(0)
    expected = layer.msg.num_samples
    ros.job_pub.publish(layer.msg)
    done = ros.done_of(0)
    assert done.samples_sent == expected and done.job_sha256 == layer.msg.sha256
    assert ros.spin_until(lambda: len(ros.frames_of(0)) == expected)
    frames = ros.frames_of(0)
    assert [f.sample for f in frames] == list(range(expected))
    areas = set()
    for f in frames[:50]:
        img = frame_image(f)
        assert img is not None and img.shape == (64, 64) and f.image.encoding == 'mono8'
        assert np.isnan(f.x) and np.isnan(f.y)
        areas.add(int((img >= 100).sum()))
    assert len(areas) > 1   # the image-file mode's discs, not one test pattern
    assert ros.spin_until(lambda: any(m.layer == 0 for m in ros.maps))
    vmap = [m for m in ros.maps if m.layer == 0][0]
    assert vmap.samples_received == expected == vmap.samples_expected
    values = float32_field(vmap.values)
    assert np.isfinite(values).sum() > 100 and np.nanmax(values) > 0
    assert (tmp_path / 'layers' / 'layer_0.npz').is_file()
    assert camera.framer.camera_dropped == 0


def test_emulated_failed_buffers_are_counted_as_dropped(ros):
    camera = pylon_camera(ros, user_id='', device_index=0)
    ros.wait_matched(camera, frame_subscribers=1)
    from pbf_interfaces.msg import LayerJob
    with camera.capture.lock:   # fail 5 buffers once the layer is armed
        camera.source.camera.ForceFailedBufferCount.Value = 5
    ros.job_pub.publish(LayerJob(layer=4, num_samples=2000))
    assert ros.spin_until(lambda: camera.framer.armed_layer == 4)
    camera.source.camera.ForceFailedBuffer.Execute()
    done = ros.done_of(4)
    assert ros.spin_until(lambda: len(ros.frames_of(4)) == done.samples_sent)
    samples = [f.sample for f in ros.frames_of(4)]
    assert done.samples_sent == 1995 and len(set(range(2000)) - set(samples)) == 5
    assert camera.framer.camera_dropped == 5


def test_emulated_camera_lost_mid_layer_recovers(ros):
    camera = pylon_camera(ros, serial_number='0815-0000')
    ros.wait_matched(camera, frame_subscribers=1)
    from pbf_interfaces.msg import LayerJob
    ros.job_pub.publish(LayerJob(layer=0, num_samples=1_000_000, sha256='s0'))
    assert ros.spin_until(lambda: len(ros.frames_of(0)) >= 50)
    with camera.capture.lock:
        try:
            camera.source.camera.FirePnPCallback.Execute()   # the emulated device is removed
        except Exception:  # noqa: B902 - pylon reports the removal it just made
            pass
    done = ros.done_of(0)
    assert ros.spin_until(lambda: len(ros.frames_of(0)) == done.samples_sent)
    assert 50 <= done.samples_sent < 1_000_000 and done.job_sha256 == 's0'
    assert [f.sample for f in ros.frames_of(0)] == list(range(done.samples_sent))
    assert ros.spin_until(lambda: camera.capture.reconnects >= 1, 10.0)
    assert camera.capture.losses == 1
    ros.job_pub.publish(LayerJob(layer=1, num_samples=100))
    done = ros.done_of(1)
    assert done.samples_sent == 100
    assert ros.spin_until(lambda: len(ros.frames_of(1)) == 100)
    assert [f.sample for f in ros.frames_of(1)] == list(range(100))


def test_folder_replay_gives_the_sim_plants_power_table(ros_factory, make_layer, sim,
                                                        folder_writer, tmp_path):
    layer = make_layer(0)
    result = sim(layer, make_layer.part)
    folder = folder_writer(result, tmp_path / 'recorded')

    def run(name, feed):
        ros = ros_factory()
        ros.node(Voxelizer, output_dir=str(tmp_path / name / 'layers'))
        ros.node(SilcNode, state_dir=str(tmp_path / name / 'state'),
                 output_dir=str(tmp_path / name / 'tables'), start_layer=0)
        source = feed(ros)
        ros.wait_matched(source, frame_subscribers=2)
        ros.job_pub.publish(layer.msg)
        assert ros.spin_until(lambda: len(ros.tables) > 0, 30.0), f'{name}: no power table'
        # every sample once; a voxelizer that finds frames missing resend_after s after the
        # LayerDone (a loaded machine) asks the source again, whose repeats are seen here too
        assert sorted({f.sample for f in ros.frames_of(0)}) == list(range(result.num_samples))
        assert ros.spin_until(lambda: len(ros.maps) > 0, 30.0), f'{name}: no voxel map'
        assert ros.maps[0].samples_received == result.num_samples
        return ros

    camera = run('camera', lambda r: r.node(
        CameraNode, source='folder', folder_path=str(folder),
        csv_path=str(folder / 'frames.csv'), frame_timeout=2.0))
    plant = run('plant', lambda r: r.node(SimPlant, mesh_size=0.2, window_layers=4))
    assert camera.dones[0].samples_sent == plant.dones[0].samples_sent == result.num_samples
    for a, b in zip(camera.frames_of(0)[:100], plant.frames_of(0)[:100]):
        assert a.sample == b.sample and bytes(a.image.data) == bytes(b.image.data)
        assert (a.x, a.y, a.power) == (b.x, b.y, b.power)
    ta, tb = camera.tables[-1], plant.tables[-1]
    assert ta.layer == tb.layer == 1
    pa, pb = float32_field(ta.power), float32_field(tb.power)
    np.testing.assert_array_equal(pa, pb)
    ma, mb = camera.maps[0], plant.maps[0]
    np.testing.assert_array_equal(float32_field(ma.values), float32_field(mb.values))


@pytest.mark.parametrize('params, message', [
    ({'source': 'pylon', 'serial_number': '99999999'}, 'no Basler camera with serial number'),
    ({'source': 'pylon', 'user_id': 'nozzle_cam'}, 'no Basler camera with user id'),
    ({'source': 'pylon', 'pixel_format': 'Mono12'}, 'pixel_format'),
    ({'source': 'pylon', 'roi_offset_x': 8000}, 'OffsetX 8000'),
    ({'source': 'folder', 'folder_path': '/nonexistent/frames'}, 'not a readable directory'),
    ({'source': 'folder'}, 'needs folder_path'),
    ({'source': 'opencv', 'video_path': '/nonexistent.avi'}, 'not a readable file'),
    ({'source': 'usb'}, 'source must be one of pylon, opencv, folder'),
])
def test_startup_errors(ros, params, message):
    with pytest.raises(ValueError, match=message):
        CameraNode(context=ros.context, parameter_overrides=_params(params))


def _params(values):
    from rclpy.parameter import Parameter
    return [Parameter(k, value=v) for k, v in values.items()]


def test_lost_camera_is_an_error_on_diagnostics_within_2_s(ros):
    import time

    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from pbf_tools import qos
    got = []
    ros.peer.create_subscription(DiagnosticArray, '/diagnostics', got.append,
                                 qos.DIAGNOSTICS_QOS)

    def connection():
        named = [s for arr in got for s in arr.status if s.name == 'camera: connection']
        return named[-1] if named else None

    # a slow reconnection, so that the camera stays lost for a while
    camera = pylon_camera(ros, serial_number='0815-0000', reconnect_initial=5.0,
                          reconnect_max=5.0)
    ros.wait_matched(camera, frame_subscribers=1)
    assert ros.spin_until(lambda: connection() is not None, 5.0)
    assert connection().level == DiagnosticStatus.OK
    assert connection().hardware_id == camera.source.describe()
    with camera.capture.lock:
        try:
            camera.source.camera.FirePnPCallback.Execute()   # the emulated device is removed
        except Exception:  # noqa: B902 - pylon reports the removal it just made
            pass
    lost = time.monotonic()
    assert ros.spin_until(lambda: connection().level == DiagnosticStatus.ERROR, 2.0)
    assert time.monotonic() - lost < 2.0
    message = connection().message
    assert message.startswith('camera lost') and 'check its cable and power' in message
    assert {kv.key: kv.value for kv in connection().values}['losses'] == '1'
