"""Voxelizer node: a layer's melt-pool frames to its voxel feature map, y_s = Q y_t.

On each ``/pbf/job`` it reads the layer's job file (checking its SHA-256), samples it at the
camera rate (:func:`pbf_core.jobfile.job_samples`) and registers the samples to the job's
voxel grid, which gives Q. Frames on ``/pbf/melt_pool`` go to the
:class:`pbf_core.voxelize.LayerAccumulator` of their layer, which checks them (size,
encoding, layer, duplicates, order) and computes their features in batches. The layer ends
when its LayerDone has arrived and every expected frame is in, or ``grace_period`` s after
the LayerDone, whichever comes first; then the map is saved as ``layer_<l>.npz`` in
``output_dir`` and published once on ``/pbf/voxel_map``. The grace period (5 s) is longer
than Fast DDS's default heartbeat period (3 s): a reliable frame that the transport dropped
is sent again only after the writer's next heartbeat. A demo on this 2-core machine once had
346 of a layer's 1255 frames arrive 2.4 s after its LayerDone, when the grace period was 2 s,
and that layer's map lacked 60 voxels.

Frames that arrive before their job (a replay, a race between topics) are held, up to
``max_pending`` frames; frames of a layer already published are counted as late and dropped.
The job's bytes come with the LayerJob (``job_data``); ``job_path`` is read only when a
message carries none.

Lost frames and restarts: a layer still missing frames ``resend_after`` s after its
LayerDone asks its source for them once (``/pbf/frame_request``: the sim plant sends them
again; a camera cannot), and its grace period starts again from the request. A node started
on an ``output_dir`` that holds maps takes those layers as done and publishes the newest map
again (a node killed between the file and the message would otherwise leave SILC waiting);
a node restarted in the middle of a layer gets that layer's job again (latched) and asks for
the frames it missed at the layer's end.

For viewers: each map also goes out as ``/pbf/voxel_map/image`` (32FC1, the values) and
``/pbf/voxel_map/preview`` (rgb8, viridis from ``preview_min`` to ``preview_max``), the plate
seen from above (row 0 = largest y); while a layer is collected, its map so far goes out on
``/pbf/voxel_map/live`` every ``live_period`` s. Health (frames received, late, waiting,
rejected; the current layer; the LayerDone-to-map latency; frames that stopped mid-layer) is
on ``/diagnostics``.
"""

from pathlib import Path
import time
from typing import Any, Dict, List, Mapping, Optional

from pbf_core import imaging, jobfile, meltpool
from pbf_core.voxelize import (job_accumulator, LayerAccumulator, list_layer_npz,
                               load_layer_npz, save_layer_npz)
from pbf_interfaces.msg import FrameRequest, LayerDone, LayerJob, MeltPoolFrame, VoxelMap
from pbf_tools import diagnostics, qos
from pbf_tools.conversions import grid_from_msg, map_image_msgs, voxel_map_msg
from pbf_tools.noderun import run_node, stop_fatal
from pbf_tools.params import declare, Param
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from sensor_msgs.msg import Image

PARAMS = (
    Param('output_dir', 'layers', 'folder of the layer_<l>.npz files', read_only=True),
    Param('registration', 'sample', 'register frames by planned sample index or by their x, y',
          choices=('sample', 'xy'), read_only=True),
    Param('feature', 'area', 'melt-pool feature of the map', choices=tuple(meltpool.FEATURES),
          read_only=True),
    Param('threshold', 100, 'melt-pool intensity threshold (inclusive) [counts]', 0, 255,
          read_only=True),
    Param('sampling', 'carry', 'camera clock over jumps, as planned (see pbf_core.scanpath)',
          choices=('carry', 'restart'), read_only=True),
    Param('frame_width', 64, 'expected frame width [px]', 1, 4096, read_only=True),
    Param('frame_height', 64, 'expected frame height [px]', 1, 4096, read_only=True),
    Param('grace_period', 5.0, 'seconds after a LayerDone to wait for missing frames (more '
          "than Fast DDS's 3 s heartbeat, which repairs a frame lost in transport)", 0.0,
          3600.0),
    Param('resend_after', 1.0, 'seconds after a LayerDone after which a layer still missing '
          'frames asks its source for them again (0 = never)', 0.0, 3600.0),
    Param('max_pending', 200000, 'frames held while their job has not arrived', 0, 10000000),
    Param('batch_size', 256, 'frames per vectorised feature computation', 1, 65536,
          read_only=True),
    Param('map_images', True, 'publish each map as pbf/voxel_map/image (32FC1) and '
          'pbf/voxel_map/preview (rgb8)', read_only=True),
    Param('preview_min', 0.0, "value of the preview's first colour (viridis) [feature unit]",
          -1.0e6, 1.0e6, read_only=True),
    Param('preview_max', 100.0, "value of the preview's last colour [feature unit]",
          -1.0e6, 1.0e6, read_only=True),
    Param('live_period', 0.5, 'seconds between two partial maps of the layer being collected '
          'on pbf/voxel_map/live (0 = none)', 0.0, 3600.0, read_only=True),
    Param('stall_timeout', 1.0, 'seconds without a frame, mid-layer before its LayerDone, '
          'after which /diagnostics reports the frame stream stopped (ERROR)', 0.01, 3600.0),
    diagnostics.PERIOD_PARAM,
)


def accumulator_options(v: Mapping[str, Any]) -> Dict[str, Any]:
    """Return the :class:`pbf_core.voxelize.LayerAccumulator` options of the values of PARAMS."""
    return {'registration': v['registration'],
            'frame_shape': (v['frame_height'], v['frame_width']), 'feature': v['feature'],
            'threshold': v['threshold'], 'batch_size': v['batch_size']}


class Voxelizer(Node):
    """Frames of a layer to its voxel feature map."""

    def __init__(self, **kwargs) -> None:
        super().__init__('voxelizer', **kwargs)
        self.values = v = declare(self, PARAMS)
        self.output_dir = Path(v['output_dir']).expanduser()
        self.output_dir.mkdir(parents=True, exist_ok=True)
        self.layers: Dict[int, LayerAccumulator] = {}
        self.done: Dict[int, LayerDone] = {}
        self.published: set = set()
        self.pending: Dict[int, List[MeltPoolFrame]] = {}
        self.num_pending = 0
        self.late = 0
        self.late_by_layer: Dict[int, int] = {}     # late frames not yet logged, by layer
        self.grace_timers = {}
        if v['preview_max'] <= v['preview_min']:
            raise ValueError(f"preview_max ({v['preview_max']}) must be above preview_min "
                             f"({v['preview_min']})")
        self.pub = self.create_publisher(VoxelMap, 'pbf/voxel_map', qos.LATCHED_QOS)
        self.image_pubs = None
        if v['map_images']:
            imaging.colour_table()   # loaded now, not at the first layer's end
            self.image_pubs = (
                self.create_publisher(Image, 'pbf/voxel_map/image', qos.LATCHED_QOS),
                self.create_publisher(Image, 'pbf/voxel_map/preview', qos.LATCHED_QOS))
        self.live_pub = None
        if v['live_period'] > 0:
            self.live_pub = self.create_publisher(VoxelMap, 'pbf/voxel_map/live', qos.IMAGE_QOS)
            self.create_timer(v['live_period'], self.publish_live)
        self.stats = {'received': 0, 'dropped': 0, 'maps': 0, 'incomplete': 0,
                      'latency_last': float('nan'), 'latency_max': 0.0, 'last_map': None,
                      'last_frame': None, 'last_frame_layer': None}
        self.done_times: Dict[int, float] = {}
        self.live_sent: Dict[int, int] = {}
        self.diagnostics = diagnostics.Updater(self, 'none', v['diagnostic_period'])
        self.diagnostics.add('frames', self._frames_status)
        self.diagnostics.add('layer', self._layer_status)
        self.resend_timers = {}
        self.job_sha: Dict[int, str] = {}
        self.request_pub = self.create_publisher(FrameRequest, 'pbf/frame_request',
                                                 qos.LATCHED_QOS)
        self.resume()
        self.create_subscription(LayerJob, 'pbf/job', self.on_job, qos.LATCHED_SUB_QOS)
        self.create_subscription(MeltPoolFrame, 'pbf/melt_pool', self.on_frame, qos.STREAM_QOS)
        self.create_subscription(LayerDone, 'pbf/layer_done', self.on_done, qos.LATCHED_SUB_QOS)

    # ------------------------------------------------------------------ diagnostics

    def _frames_status(self, stat: diagnostics.Status) -> None:
        st = self.stats
        rejected: Dict[str, int] = {}
        for acc in self.layers.values():
            for k, n in acc.rejects.items():
                rejected[k] = rejected.get(k, 0) + n
        for k, n in st.get('rejected', {}).items():
            rejected[k] = rejected.get(k, 0) + n
        bad = {k: n for k, n in rejected.items() if n}
        received = st['received'] + sum(acc.samples_received for acc in self.layers.values())
        stat.summary(diagnostics.OK, f'{received} frames received')
        if self.late or st['dropped'] or bad:
            stat.merge_summary(diagnostics.WARN, f'{self.late} late, {st["dropped"]} dropped '
                               f"(no job), rejected {bad or 0}: see the node's log")
        stat.add('frames received', received)
        stat.add('frames late (layer already published)', self.late)
        stat.add('frames dropped (too many waiting for their job)', st['dropped'])
        stat.add('frames waiting for their job (queue depth)', self.num_pending)
        for k, n in sorted(rejected.items()):
            stat.add(f'frames rejected: {k}', n)

    def _layer_status(self, stat: diagnostics.Status) -> None:
        st = self.stats
        now = time.monotonic()
        open_layers = sorted(self.layers)
        if open_layers:
            layer = open_layers[-1]
            acc = self.layers[layer]
            stat.summary(diagnostics.OK, f'collecting layer {layer}: {acc.samples_received} '
                         f'of {acc.num_samples} frames')
            since = None if st['last_frame'] is None else now - st['last_frame']
            if (st['last_frame_layer'] == layer and layer not in self.done and since is not None
                    and since > self.values['stall_timeout'] and not acc.complete):
                stat.summary(diagnostics.ERROR, f'frames of layer {layer} stopped {since:.1f} s '
                             f'ago at {acc.samples_received} of {acc.num_samples}: check that '
                             'the camera (or plant) is running and publishing (ros2 topic hz '
                             '/pbf/melt_pool)')
        else:
            stat.summary(diagnostics.OK, 'waiting for a job' if st['last_map'] is None
                         else f'layer {st["last_map"]} published, waiting for the next job')
        if st['incomplete']:
            stat.merge_summary(diagnostics.WARN, f"{st['incomplete']} map(s) published with "
                               'frames missing')
        stat.add('current layer', open_layers[-1] if open_layers else '-')
        stat.add('last map', '-' if st['last_map'] is None else st['last_map'])
        stat.add('maps published', st['maps'])
        stat.add('maps with frames missing', st['incomplete'])
        stat.add('layer-end latency, last [ms]', 1e3 * st['latency_last'])
        stat.add('layer-end latency, max [ms]', 1e3 * st['latency_max'])

    def resume(self) -> None:
        """Take the layers mapped in ``output_dir`` as done; publish the newest map again."""
        saved = list_layer_npz(self.output_dir)
        if not saved:
            return
        self.published.update(layer for layer, _ in saved)
        layer, path = saved[-1]
        try:
            result = load_layer_npz(path)
        except (OSError, ValueError, KeyError) as exc:
            raise ValueError(f'cannot resume from {path}: {exc}') from None
        self.publish_map(result)
        self.get_logger().info(f'resumed from {self.output_dir}: layers '
                               f'{saved[0][0]}..{layer} mapped, map of layer {layer} published '
                               'again')

    # ------------------------------------------------------------------ jobs

    def read_job(self, msg: LayerJob) -> Optional[LayerAccumulator]:
        """Return the accumulator of a job's layer, or None (logged) for a bad job."""
        v = self.values
        log = self.get_logger()
        path = Path(msg.job_path)
        try:
            data = jobfile.read_job_bytes(path, msg.sha256, require_sha=False,
                                          data=bytes(msg.job_data))
        except ValueError as exc:
            log.error(f'job of layer {msg.layer} not voxelised: {exc}')
            return None
        try:
            job = jobfile.read_job(data, strict=False, power_range=None)
            acc = job_accumulator(job, int(msg.layer), grid_from_msg(msg.grid),
                                  msg.sample_rate, v['sampling'], **accumulator_options(v))
        except ValueError as exc:
            log.error(f'job of layer {msg.layer} ({path}) not voxelised: {exc}')
            return None
        if acc.num_samples != msg.num_samples:
            log.warning(f'job of layer {msg.layer}: {acc.num_samples} samples in the file, '
                        f'{msg.num_samples} in the LayerJob; using the file')
        return acc

    def on_job(self, msg: LayerJob) -> None:
        """Prepare the layer of a job and feed it the frames that came first."""
        layer = int(msg.layer)
        if layer in self.published or layer in self.layers:
            return
        acc = self.read_job(msg)
        if acc is None:
            self.pending.pop(layer, None)
            return
        self.layers[layer] = acc
        self.job_sha[layer] = msg.sha256
        for frame in self.pending.pop(layer, []):
            self.num_pending -= 1
            self.add(acc, frame)
        self.log_late()
        self.get_logger().info(f'layer {layer}: expecting {acc.num_samples} frames')
        self.try_finish(layer)

    # ------------------------------------------------------------------ frames

    @staticmethod
    def add(acc: LayerAccumulator, msg: MeltPoolFrame) -> None:
        """Give one frame to its layer's accumulator."""
        img = msg.image
        acc.add(msg.sample, img.data, msg.layer, img.width, img.height, img.encoding,
                msg.x, msg.y, img.step)

    def on_frame(self, msg: MeltPoolFrame) -> None:
        """Route a frame to its layer."""
        layer = msg.layer
        acc = self.layers.get(layer)
        self.stats['last_frame'] = time.monotonic()
        self.stats['last_frame_layer'] = layer
        if acc is not None:
            self.add(acc, msg)
            if acc.complete and layer in self.done:
                self.finish(layer)
        elif layer in self.published:
            self.late += 1
            self.late_by_layer[layer] = self.late_by_layer.get(layer, 0) + 1
        elif self.num_pending < self.values['max_pending']:
            self.pending.setdefault(layer, []).append(msg)
            self.num_pending += 1
        else:
            self.stats['dropped'] += 1
            self.get_logger().error(f'frame of layer {layer} dropped: {self.num_pending} frames '
                                    'already wait for their job', throttle_duration_sec=5.0)

    def on_done(self, msg: LayerDone) -> None:
        """Note a layer's end; finish it now or after the grace period."""
        layer = int(msg.layer)
        if layer in self.published or layer in self.done:
            return
        self.done[layer] = msg
        self.done_times[layer] = time.monotonic()
        self.try_finish(layer)

    def try_finish(self, layer: int) -> None:
        """Finish ``layer`` if it is complete, else arm its grace timer."""
        acc = self.layers.get(layer)
        if acc is None or layer not in self.done:
            return
        if acc.complete:
            self.finish(layer)
        elif layer not in self.grace_timers:
            self.grace_timers[layer] = self.create_timer(self.values['grace_period'],
                                                         lambda: self.finish(layer))
            after = self.values['resend_after']
            if 0 < after < self.values['grace_period']:
                self.resend_timers[layer] = self.create_timer(after,
                                                              lambda: self.request(layer))

    def request(self, layer: int) -> None:
        """Ask the layer's source for the frames it still lacks; restart its grace period."""
        timer = self.resend_timers.pop(layer, None)
        if timer is not None:
            timer.cancel()
            self.destroy_timer(timer)
        acc = self.layers.get(layer)
        if acc is None or acc.complete:
            return
        missing = acc.missing()
        acc.expect_again(missing)
        msg = FrameRequest(layer=layer, job_sha256=self.job_sha.get(layer, ''))
        msg.samples = missing.astype('uint32').tolist()
        msg.header.stamp = self.get_clock().now().to_msg()
        qos.publish_acked(self.request_pub, msg, self.get_logger())
        self.get_logger().warning(f'layer {layer}: {missing.size} of {acc.num_samples} frames '
                                  'missing after its LayerDone: asked the source for them again')
        grace = self.grace_timers.pop(layer, None)
        if grace is not None:
            grace.cancel()
            self.destroy_timer(grace)
        self.grace_timers[layer] = self.create_timer(self.values['grace_period'],
                                                     lambda: self.finish(layer))

    def finish(self, layer: int) -> None:
        """Compute, save and publish the map of ``layer`` (once)."""
        for timers in (self.grace_timers, self.resend_timers):
            timer = timers.pop(layer, None)
            if timer is not None:
                timer.cancel()
                self.destroy_timer(timer)
        acc = self.layers.pop(layer, None)
        self.job_sha.pop(layer, None)
        if acc is None or layer in self.published:
            return
        result = acc.finish()
        self.published.add(layer)
        done = self.done.pop(layer, None)
        try:
            save_layer_npz(result, self.output_dir)
        except OSError as exc:
            stop_fatal(self, f'layer {layer}: cannot write its map in {self.output_dir}: '
                       f'{exc.strerror or exc}; no map published, the build stops')
            return
        self.publish_map(result)
        self.account(layer, result)
        rejected = {k: n for k, n in result.rejects.items() if n}
        sent = '' if done is None else f', {done.samples_sent} sent'
        text = (f'layer {layer}: map of {int((result.counts > 0).sum())} voxels from '
                f'{result.samples_received}/{result.samples_expected} frames{sent}'
                + (f', rejected {rejected}' if rejected else ''))
        if result.complete and not rejected:
            self.get_logger().info(text)
        else:
            self.get_logger().warning(text)

    def publish_map(self, result) -> None:
        """Publish the VoxelMap of a layer's result (acknowledged), then its images."""
        msg = voxel_map_msg(result.layer, result.grid, result.y_s, result.counts,
                            result.samples_received, result.samples_expected, result.feature,
                            result.unit, stamp=self.get_clock().now().to_msg())
        msg.header.frame_id = 'build_plate'
        qos.publish_acked(self.pub, msg, self.get_logger())
        if self.image_pubs is not None:
            v = self.values
            for pub, img in zip(self.image_pubs, map_image_msgs(
                    result.y_s, result.grid, v['preview_min'], v['preview_max'],
                    msg.header.stamp)):
                pub.publish(img)

    def log_late(self) -> None:
        """Log one line per layer for the frames that came after its map (then dropped)."""
        for layer, count in sorted(self.late_by_layer.items()):
            self.get_logger().warning(
                f'layer {layer}: {count} frame(s) came after its map was published and were '
                'dropped (the map has the frames received within the grace period)')
        self.late_by_layer.clear()

    def stop_work(self) -> Optional[str]:
        """Return the layers a stop leaves without a map (the node has no long work)."""
        self.log_late()
        texts = [f'layer {layer} unfinished: {acc.samples_received} of {acc.num_samples} '
                 'frames received, no voxel map published'
                 for layer, acc in sorted(self.layers.items())]
        return '; '.join(texts) or None

    def account(self, layer: int, result) -> None:
        """Count a published map for /diagnostics and publish them at once."""
        st = self.stats
        st['received'] += result.samples_received
        st['maps'] += 1
        st['incomplete'] += int(not result.complete)
        st['last_map'] = layer
        merged = st.setdefault('rejected', {})
        for k, n in result.rejects.items():
            merged[k] = merged.get(k, 0) + n
        done_at = self.done_times.pop(layer, None)
        if done_at is not None:
            st['latency_last'] = time.monotonic() - done_at
            st['latency_max'] = max(st['latency_max'], st['latency_last'])
        self.live_sent.pop(layer, None)
        self.diagnostics.force_update()

    def publish_live(self) -> None:
        """Publish the map so far of each layer being collected that got frames since."""
        for layer, acc in list(self.layers.items()):
            if acc.grid is None or acc.samples_received == self.live_sent.get(layer, 0):
                continue
            self.live_sent[layer] = acc.samples_received
            y_s, counts = acc.snapshot()
            msg = voxel_map_msg(layer, acc.grid, y_s, counts, acc.samples_received,
                                acc.num_samples, acc.feature, acc.unit,
                                stamp=self.get_clock().now().to_msg())
            msg.header.frame_id = 'build_plate'
            self.live_pub.publish(msg)


def main(args=None) -> None:
    """Run the voxelizer node (events executor: a fraction of the CPU at 2 kHz)."""
    run_node('voxelizer_node', Voxelizer, args, executor=EventsExecutor)
