"""Camera node: a coaxial melt-pool camera into the ``/pbf/melt_pool`` frame stream.

The node feeds the voxelizer exactly as the sim plant does. It arms on each ``/pbf/job``
(layer, expected samples), numbers that layer's frames from 0, publishes them as
MeltPoolFrame on ``/pbf/melt_pool`` (x, y and power NaN unless the source gives them) and
publishes LayerDone when the expected count is reached, when frames stop for
``frame_timeout`` s, or when the camera is lost (then with the count it got). Frames that
arrive while not armed are counted and dropped with a throttled warning.

Sources (``source``): ``pylon`` (Basler cameras through pypylon, also pylon's emulation
with ``PYLON_CAMEMU``), ``opencv`` (a V4L2 device or a video file) and ``folder`` (image
files in name order, optionally with a CSV of per-frame x, y, power). The grabbing, framing
and reconnection run in the node's worker thread (:mod:`pbf_camera.capture` run by a
:class:`pbf_tools.worker.Worker`), so the executor serves jobs and parameter services
whatever the camera does; a stop ends the armed layer without its LayerDone and says how
many of its frames were sent. The framing rules are
:class:`pbf_camera.framing.Framer`. A source that cannot be opened as configured (wrong
serial number, unsupported pixel format, unreadable folder) is a one-line start-up error.

Every n-th frame of a layer (``image_rate`` a second of the job's sample rate) also goes out
on ``/pbf/melt_pool/image_raw`` with its ``camera_info``, as the sim plant does. The camera's
connection and frame counts are on ``/diagnostics``; a lost camera is reported (ERROR) at
once, with what to check.
"""

import time
from typing import Optional

from pbf_interfaces.msg import LayerDone, LayerJob, MeltPoolFrame
from pbf_tools import diagnostics, qos
from pbf_tools.conversions import frame_msg
from pbf_tools.frameimages import FrameImages, IMAGE_RATE_PARAM
from pbf_tools.noderun import run_node
from pbf_tools.params import declare, Param
from pbf_tools.worker import Worker
from rclpy.node import Node
from rclpy.time import Time

from .capture import Capture
from .framing import Frame, Framer, LayerClosed
from .sources import FolderSource, FrameSource, OpenCvSource, PylonSource, ROI_MODES, \
    SourceError, TRIGGERS

SOURCES = ('pylon', 'opencv', 'folder')
"""Values of the ``source`` parameter."""


def _pixel_format_check(value: str) -> Optional[str]:
    if value == 'Mono8':
        return None
    return (f'pixel_format {value!r} is not supported: the frames are mono8 '
            '(set pixel_format:=Mono8)')


PARAMS = (
    Param('source', 'pylon', 'frame source', choices=SOURCES, read_only=True),
    Param('serial_number', '', 'pylon: serial number of the camera (empty: not used)',
          read_only=True),
    Param('user_id', '', 'pylon: user-defined name (DeviceUserID) of the camera (empty: not '
          'used)', read_only=True),
    Param('device_index', 0, 'pylon: index in the device list when no serial number or user '
          'id is given; opencv: V4L2 device index (/dev/video<N>)', 0, 255, read_only=True),
    Param('video_path', '', 'opencv: video file to replay (empty: the V4L2 device)',
          read_only=True),
    Param('folder_path', '', 'folder: directory of image files, replayed in name order',
          read_only=True),
    Param('csv_path', '', 'folder: CSV of per-frame x, y [mm], power [W] (header names the '
          'columns; optional file column); empty: none', read_only=True),
    Param('loop', False, 'folder: start again at the first image after the last',
          read_only=True),
    Param('replay_rate', 0.0, 'folder and video file: replay rate [Hz] (0: as fast as '
          'published)', 0.0, 100000.0, read_only=True),
    Param('roi_width', 64, 'ROI width [px]', 1, 4096, read_only=True),
    Param('roi_height', 64, 'ROI height [px]', 1, 4096, read_only=True),
    Param('roi_offset_x', 0, 'ROI left edge [px] on the sensor or image (-1: centred)',
          -1, 8192, read_only=True),
    Param('roi_offset_y', 0, 'ROI top edge [px] on the sensor or image (-1: centred)',
          -1, 8192, read_only=True),
    Param('roi_mode', 'crop', 'opencv and folder: fit images of another size by cropping the '
          'ROI or resizing', choices=ROI_MODES, read_only=True),
    Param('pixel_format', 'Mono8', 'pylon: pixel format (Mono8 only)',
          check=_pixel_format_check, read_only=True),
    Param('exposure_us', 100.0, 'pylon: exposure time [us]', 1.0, 1.0e7, read_only=True),
    Param('gain_db', 0.0, 'pylon: gain [dB]', 0.0, 48.0, read_only=True),
    Param('trigger', 'free_run', 'pylon: free-run at frame_rate, or one frame per rising '
          'edge on trigger_line', choices=TRIGGERS, read_only=True),
    Param('trigger_line', 1, 'pylon: hardware trigger input line (Line<N>)', 1, 4,
          read_only=True),
    Param('frame_rate', 2000.0, 'pylon (free run) and opencv device: frame rate [Hz]',
          0.01, 100000.0, read_only=True),
    Param('buffers', 64, 'pylon: stream buffers (MaxNumBuffer)', 2, 4096, read_only=True),
    Param('emulation_images', '', 'pylon emulation: folder or file of images for the emulated '
          "camera's image-file mode (empty: its test pattern)", read_only=True),
    Param('frame_timeout', 1.0, 'close an armed layer this long after its last frame [s]',
          0.001, 3600.0),
    Param('start_timeout', 0.0, 'close an armed layer that got no frame this long after its '
          'job [s] (0: wait for the first frame forever)', 0.0, 86400.0),
    Param('reconnect_initial', 0.5, 'first wait between reconnection attempts [s] (doubles)',
          0.01, 600.0, read_only=True),
    Param('reconnect_max', 10.0, 'longest wait between reconnection attempts [s]', 0.01,
          3600.0, read_only=True),
    Param('frame_id', 'melt_pool_camera', 'frame_id of the published frames', read_only=True),
    IMAGE_RATE_PARAM,
    diagnostics.PERIOD_PARAM,
)


def make_source(v: dict) -> FrameSource:
    """Return the (not yet opened) source of a node's parameter values."""
    roi = {'width': v['roi_width'], 'height': v['roi_height'],
           'offset_x': v['roi_offset_x'], 'offset_y': v['roi_offset_y']}
    if v['source'] == 'folder':
        if not v['folder_path']:
            raise SourceError('source folder needs folder_path')
        return FolderSource(v['folder_path'], roi_mode=v['roi_mode'], csv_path=v['csv_path'],
                            rate=v['replay_rate'], loop=v['loop'], **roi)
    if v['source'] == 'opencv':
        rate = v['replay_rate'] if v['video_path'] else v['frame_rate']
        return OpenCvSource(v['device_index'], v['video_path'], roi_mode=v['roi_mode'],
                            frame_rate=rate, **roi)
    return PylonSource(v['serial_number'], v['user_id'], v['device_index'],
                       pixel_format=v['pixel_format'], exposure_us=v['exposure_us'],
                       gain_db=v['gain_db'], trigger=v['trigger'],
                       trigger_line=v['trigger_line'], frame_rate=v['frame_rate'],
                       buffers=v['buffers'], emulation_images=v['emulation_images'], **roi)


class CameraNode(Node):
    """Publishes a camera's frames of each armed layer, then its LayerDone."""

    def __init__(self, **kwargs) -> None:
        super().__init__('camera', **kwargs)
        self.values = v = declare(self, PARAMS)
        if v['source'] == 'pylon' and v['serial_number'] and v['user_id']:
            raise ValueError('give serial_number or user_id, not both')
        self.source = make_source(v)
        self.source.open()
        try:
            self._setup(v)
        except BaseException:
            self.source.close()
            raise

    def _setup(self, v: dict) -> None:
        self.frame_pub = self.create_publisher(MeltPoolFrame, 'pbf/melt_pool', qos.STREAM_QOS)
        self.done_pub = self.create_publisher(LayerDone, 'pbf/layer_done', qos.LATCHED_QOS)
        self.images = FrameImages(self, v['image_rate'])
        self.stats = {'frames': 0, 'layers': 0, 'lost_reason': ''}
        self.diagnostics = diagnostics.Updater(self, self.source.describe(),
                                               v['diagnostic_period'])
        self.diagnostics.add('connection', self._connection_status)
        self.diagnostics.add('frames', self._frames_status)
        self.framer = Framer(v['frame_timeout'], v['start_timeout'])
        self.worker = Worker(self, 'camera_capture')
        self.capture = Capture(self.source, self.framer, self.publish_frame, self.publish_done,
                               self.log, v['reconnect_initial'], v['reconnect_max'],
                               stop_event=self.worker.stop_event)
        self.add_post_set_parameters_callback(self._on_params_set)
        self.create_subscription(LayerJob, 'pbf/job', self.on_job, qos.LATCHED_SUB_QOS)
        settings = getattr(self.source, 'settings', None)
        self.get_logger().info(f'{self.source.describe()}'
                               + (f', {settings}' if settings else '')
                               + f', ROI {v["roi_width"]}x{v["roi_height"]}')
        self.worker.submit('capture', self.capture.run)

    def _on_params_set(self, changes) -> None:
        for change in changes:
            if change.name in ('frame_timeout', 'start_timeout'):
                with self.capture.lock:
                    setattr(self.framer, change.name, float(change.value))

    def _connection_status(self, stat: diagnostics.Status) -> None:
        capture = self.capture
        v = self.values
        if capture.connected:
            stat.summary(diagnostics.OK, f'connected to {self.source.describe()}')
        else:
            stat.summary(diagnostics.ERROR, f"camera lost ({self.stats['lost_reason']}); "
                         'reconnecting every '
                         f"{v['reconnect_initial']:g}..{v['reconnect_max']:g} s: check its cable "
                         'and power, and that no other program holds it')
        stat.add('connected', capture.connected)
        stat.add('losses', capture.losses)
        stat.add('reconnections', capture.reconnects)

    def _frames_status(self, stat: diagnostics.Status) -> None:
        framer = self.framer
        latency = self.capture.latency()
        layer = framer.armed_layer
        stat.summary(diagnostics.OK, f"{self.stats['frames']} frames published"
                     + ('' if layer is None else f', armed for layer {layer}'))
        if framer.camera_dropped:
            stat.merge_summary(diagnostics.WARN, f'{framer.camera_dropped} frames lost by the '
                               'camera (raise buffers, check the link bandwidth)')
        stat.add('current layer', '-' if layer is None else layer)
        stat.add('layers closed', self.stats['layers'])
        stat.add('frames published', self.stats['frames'])
        stat.add('images published', self.images.sent)
        stat.add('frames lost by the camera', framer.camera_dropped)
        stat.add('frames dropped (not armed)', framer.unarmed_dropped)
        stat.add('capture-to-publish latency, mean [ms]', 1e3 * latency['mean'])
        stat.add('capture-to-publish latency, max [ms]', 1e3 * latency['max'])

    def log(self, level: str, text: str, throttle: bool) -> None:
        """Log from the capture loop; a lost camera is on /diagnostics at once too."""
        self._log(level, text, throttle)
        if level == 'error' and text.startswith('camera lost'):
            self.stats['lost_reason'] = text[len('camera lost: '):].split('; reconnecting')[0]
            self.diagnostics.force_update()

    def _log(self, level: str, text: str, throttle: bool) -> None:
        """Log from the capture loop (throttled for per-frame messages)."""
        # One call site per severity and throttling: rclpy keys a logging call's settings by
        # its call site and refuses a severity change there.
        logger = self.get_logger()
        if level == 'error':
            logger.error(text)
        elif level == 'info':
            logger.info(text)
        elif throttle:
            logger.warning(text, throttle_duration_sec=5.0)
        else:
            logger.warning(text)

    def on_job(self, msg: LayerJob) -> None:
        """Arm for a job's layer."""
        self.images.start_layer(msg.sample_rate or self.values['frame_rate'])
        result = self.capture.arm(int(msg.layer), int(msg.num_samples), msg.sha256)
        if result.armed:
            self.get_logger().info(f'layer {msg.layer}: armed for {msg.num_samples} frames')
        else:
            self.get_logger().info(f'job ignored: {result.reason}')

    def publish_frame(self, layer: int, sample: int, frame: Frame) -> None:
        """Publish one frame as a MeltPoolFrame stamped with its capture time."""
        clock = self.get_clock()
        age_ns = int(1e9 * (time.monotonic() - frame.capture_time))
        stamp = Time(nanoseconds=clock.now().nanoseconds - age_ns).to_msg()
        msg = frame_msg(layer, sample, frame.image, frame.x, frame.y, frame.power, stamp=stamp,
                        frame_id=self.values['frame_id'])
        self.frame_pub.publish(msg)
        self.stats['frames'] += 1
        self.images.offer(msg)

    def publish_done(self, closed: LayerClosed) -> None:
        """Publish a layer's LayerDone."""
        done = LayerDone(layer=closed.layer, samples_sent=closed.samples_sent,
                         job_sha256=closed.job_sha256)
        done.header.stamp = self.get_clock().now().to_msg()
        stop = self.worker.stop_event
        qos.publish_acked(self.frame_pub, None, self.get_logger(), stop=stop)
        qos.publish_acked(self.done_pub, done, self.get_logger(), stop=stop)
        self.stats['layers'] += 1
        self.diagnostics.force_update()

    def stop_work(self) -> Optional[str]:
        """Stop the capture loop at its next safe point; return the armed layer's account."""
        worker = getattr(self, 'worker', None)
        if worker is None:
            return None
        worker.stop()
        return self.capture.unfinished()

    def destroy_node(self) -> None:
        """Stop the capture loop and release the camera, then destroy the node."""
        worker = getattr(self, 'worker', None)
        if worker is not None:
            worker.stop()
        if getattr(self, 'source', None) is not None:
            self.source.close()
        super().destroy_node()


def main(args=None) -> None:
    """Run the camera node."""
    run_node('camera_node', CameraNode, args)
