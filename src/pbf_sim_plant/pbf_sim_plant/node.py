"""Simulated PBF plant node: runs each ``/pbf/job`` and publishes its melt-pool frames.

For every LayerJob the node reads the job file the bridge wrote, checks its SHA-256, reads
it with the strict reader and the laser's power range, and runs it through
:func:`pbf_core.plant.simulate_layer` (the core thermal model plus the melt-pool camera of
:mod:`pbf_core.render`). It then publishes every frame on ``/pbf/melt_pool`` (paced at the
sample rate with ``realtime``, else as fast as the subscribers take them) and a LayerDone.
Every n-th frame's image also goes out on ``/pbf/melt_pool/image_raw`` (the frame's own
``sensor_msgs/Image``, same stamp and frame_id) with its ``camera_info``, ``image_rate``
times a second of frame time (0: no such topics); the node's health is on ``/diagnostics``.
A job it must not run (missing or corrupt file, SHA-256 mismatch, rejected by the strict
reader, a power outside the laser's range) is logged with one error line and skipped; the
node keeps serving the next job. The job's bytes come with the LayerJob (``job_data``); the
file ``job_path`` names is read only when a message carries none.

Restart and resend: with ``state_dir`` the node saves its state after each layer it
finished (the next layer and the thermal window, atomically) and resumes from it, so a job
of a layer it already finished, published again, is ignored, and a node killed in the
middle of a layer runs that layer again from its job: the same frames, bit for bit, since
a layer's noise comes from ``(seed, layer)``. The frames of the last layer run are kept, and
a ``/pbf/frame_request`` for that layer and job (a voxelizer that lost frames) is answered by
publishing the requested frames again.
"""

from dataclasses import dataclass, replace
from pathlib import Path
import time
from typing import Any, Mapping, Optional, Tuple

import numpy as np
from pbf_core import jobfile, plant
from pbf_core.geometry import make_part, Part, part_spec_problem
from pbf_core.render import FrameRenderer, NoiseModel
from pbf_core.thermal import STEEL
from pbf_interfaces.msg import FrameRequest, LayerDone, LayerJob, MeltPoolFrame
from pbf_tools import diagnostics, qos
from pbf_tools.conversions import frame_msg
from pbf_tools.frameimages import FrameImages, IMAGE_RATE_PARAM
from pbf_tools.noderun import run_node
from pbf_tools.params import declare, Param
from pbf_tools.worker import Worker
from rclpy.node import Node
from rclpy.time import Time

MATERIALS = {'steel': STEEL}
_DEFAULT = plant.PlantConfig()


def _z_cells(value: str):
    """Return PlantConfig.z_cells of the parameter: a name or comma-separated layer counts."""
    if value in plant.Z_CELLS:
        return value
    return tuple(int(c) for c in value.split(','))


def _z_cells_check(value: str) -> Optional[str]:
    try:
        cells = _z_cells(value)
    except ValueError:
        cells = None
    if cells is None or (isinstance(cells, tuple) and min(cells, default=0) < 1):
        return (f"z_cells must be one of {', '.join(plant.Z_CELLS)} or comma-separated "
                f'positive layer counts (top first), got {value!r}')
    return None


def _curve_check(value: str) -> Optional[str]:
    try:
        plant.parse_absorptivity_curve(value)
    except ValueError as exc:
        return str(exc)
    return None


PARAMS = (
    Param('part', 'prism', 'part being built (its sections give the solid/powder mask): '
          'prism, half_ellipsoid or an STL file', check=part_spec_problem, read_only=True),
    Param('layer_thickness', 0.04, 'layer thickness [mm]', 0.001, 1.0, read_only=True),
    Param('material', 'steel', 'solid material of the thermal model', choices=tuple(MATERIALS),
          read_only=True),
    Param('absorptivity', _DEFAULT.absorptivity, 'absorbed fraction of the laser power '
          '(used only with an empty absorptivity_curve)', 0.01, 1.0, read_only=True),
    Param('absorptivity_curve', plant.format_absorptivity_curve(plant.PAPER_MACHINE_CURVE),
          "power-dependent absorptivity as 'P:eta' pairs (straight between points, constant "
          "beyond). Default: the calibration to the paper's machine (interior area ~ P^3, "
          'pbf_core.plant.PAPER_MACHINE_CURVE); empty: the constant absorptivity, the bare '
          'conduction plant (area ~ P^1.5); pbf plant-curve --measured fits it to a '
          "machine's area-power curve", check=_curve_check, read_only=True),
    Param('mesh_size', _DEFAULT.mesh_size, 'lateral element size of the thermal model [mm]',
          0.01, 1.0, read_only=True),
    Param('window_layers', _DEFAULT.window_layers, 'layers in the thermal window (L)', 1, 400,
          read_only=True),
    Param('z_cells', _DEFAULT.z_cells if isinstance(_DEFAULT.z_cells, str)
          else ','.join(map(str, _DEFAULT.z_cells)),
          'layers per window cell in z, top first: graded, uniform or e.g. 1,2,3,5,8,6 '
          '(summing to window_layers)', check=_z_cells_check, read_only=True),
    Param('margin', _DEFAULT.margin, 'window margin around the part footprint [mm]', 0.0,
          10.0, read_only=True),
    Param('mask_kind', _DEFAULT.mask_kind, 'laser mask of the thermal model',
          choices=plant.MASK_KINDS, read_only=True),
    Param('engine', _DEFAULT.engine, 'how the plant computes a layer: fast (the compiled '
          'layer loop, ~10x the machine) or reference (the step-by-step loop it is checked '
          'against)', choices=plant.ENGINES, read_only=True),
    Param('recoat_time', 0.0, 'cooling time between layers [s]; 0 = ambient at every new '
          'layer (Assumption 2)', 0.0, 3600.0, read_only=True),
    Param('exposure_scale', 1.0, 'camera exposure (or aperture area) relative to the '
          'calibrated one, which gives a 40 px noise-free pool at 250 W in the prism '
          "interior; more light, larger pools above the camera's threshold (pbf demo's "
          'half ellipsoid uses 12: the paper re-set its aperture there, reference 75 px)',
          0.01, 100.0, read_only=True),
    Param('noise_level', 1.0, 'scale of the camera noise (read, shot, jitter, spatter); '
          '0 = noise-free frames', 0.0, 10.0, read_only=True),
    Param('seed', 0, 'noise seed (frames of layer l use the seed (seed, l))', 0, 2 ** 31 - 1,
          read_only=True),
    Param('realtime', False, 'pace frames at the sample rate (false: as fast as possible)'),
    Param('min_power', 0.0, "laser's lowest power; jobs below it are refused [W]", 0.0,
          10000.0, read_only=True),
    Param('max_power', 400.0, "laser's highest power; jobs above it are refused [W]", 0.0,
          10000.0, read_only=True),
    Param('wait_for_subscribers', 0, 'subscribers of both frames and LayerDone to wait for '
          'before running a job', 0, 100),
    Param('wait_timeout', 30.0, 'longest wait for those subscribers [s]', 0.0, 3600.0),
    Param('state_dir', '', "folder of the node's state after each finished layer, resumed on "
          "start ('' = none)", read_only=True),
    IMAGE_RATE_PARAM,
    diagnostics.PERIOD_PARAM,
)

STATE_FILE = 'plant_state.npz'
"""The node's state in ``state_dir``: the next layer and the thermal window's state."""


def _noise(level: float) -> NoiseModel:
    """Return the default camera noise scaled by ``level`` (0: off)."""
    if level == 0:
        return NoiseModel.off()
    base = NoiseModel()
    return replace(base, read_noise=base.read_noise * level,
                   power_jitter=base.power_jitter * level,
                   position_jitter=base.position_jitter * level,
                   spatter_rate=min(1.0, base.spatter_rate * level))


def plant_setup(v: Mapping[str, Any]) -> Tuple[Part, plant.PlantConfig]:
    """Return ``(part, config)``: the part and plant configuration of the values of PARAMS.

    A ValueError says that ``absorptivity`` was changed while an ``absorptivity_curve`` is
    set, which would leave it without effect.
    """
    if v['absorptivity_curve'] and v['absorptivity'] != _DEFAULT.absorptivity:
        raise ValueError(f"absorptivity {v['absorptivity']} has no effect while "
                         'absorptivity_curve is set (the curve gives the absorptivity at every '
                         "power): set absorptivity_curve:='' for a constant absorptivity, or "
                         'give a curve')
    part = make_part(v['part'], layer_thickness=v['layer_thickness'])
    base = plant.PlantConfig()
    config = replace(
        base, mesh_size=v['mesh_size'], window_layers=v['window_layers'],
        z_cells=_z_cells(v['z_cells']),
        margin=v['margin'], material=MATERIALS[v['material']],
        absorptivity=v['absorptivity'],
        absorptivity_curve=plant.parse_absorptivity_curve(v['absorptivity_curve']),
        mask_kind=v['mask_kind'], engine=v['engine'],
        recoat_time=v['recoat_time'] or None,
        render=replace(base.render, noise=_noise(v['noise_level']),
                       camera=replace(base.render.camera, exposure=base.render.camera.exposure
                                      * v['exposure_scale'])))
    return part, config


@dataclass
class LayerProgress:
    """Where the layer in the worker is: what a stop leaves unfinished."""

    layer: int
    expected: int
    sent: int = 0
    phase: str = 'loading'

    def unfinished(self) -> str:
        """Return ``'layer 7 unfinished: 412 of 1255 frames sent'`` (and the phase)."""
        text = f'layer {self.layer} unfinished: {self.sent} of {self.expected} frames sent'
        return text if self.phase == 'publishing' else f'{text} (stopped while {self.phase})'


class SimPlant(Node):
    """Runs job files through the simulated plant."""

    def __init__(self, **kwargs) -> None:
        super().__init__('sim_plant', **kwargs)
        self.values = v = declare(self, PARAMS)
        self.part, self.config = plant_setup(v)
        self.renderer = FrameRenderer(self.config.render)
        self.state = plant.new_build(self.part, self.config)
        self.state_dir = Path(v['state_dir']).expanduser() if v['state_dir'] else None
        self.resumed_from = self.resume()
        self.last_sent = None
        self.run_layers = set()
        self.frame_pub = self.create_publisher(MeltPoolFrame, 'pbf/melt_pool', qos.STREAM_QOS)
        self.done_pub = self.create_publisher(LayerDone, 'pbf/layer_done', qos.LATCHED_QOS)
        self.progress: Optional[LayerProgress] = None
        self.worker = Worker(self, 'sim_plant_layers')
        self.create_subscription(LayerJob, 'pbf/job', self.on_job, qos.LATCHED_SUB_QOS)
        self.images = FrameImages(self, v['image_rate'])
        self.stats = {'frames': 0, 'layers': 0, 'refused': 0, 'last_layer': None,
                      'realtime_factor': float('nan'), 'last_refusal': ''}
        self.diagnostics = diagnostics.Updater(
            self, f'simulated plant ({self.part.name})', v['diagnostic_period'])
        self.diagnostics.add('frames', self._frames_status)
        self.diagnostics.add('layer', self._layer_status)
        self.create_subscription(FrameRequest, 'pbf/frame_request', self.on_frame_request,
                                 qos.LATCHED_SUB_QOS)
        curve = v['absorptivity_curve']
        self.get_logger().info(
            f'{self.part.name}: window {self.state.shape} elements of {v["mesh_size"]} mm x '
            f'{v["layer_thickness"]} mm, noise level {v["noise_level"]}, seed {v["seed"]}, '
            f'absorptivity {"curve " + curve if curve else v["absorptivity"]}')

    def _frames_status(self, stat: diagnostics.Status) -> None:
        st = self.stats
        stat.summary(diagnostics.OK, f"{st['frames']} frames published")
        stat.add('frames published', st['frames'])
        stat.add('images published', self.images.sent)
        stat.add('image rate [Hz]', self.values['image_rate'])
        stat.add('real-time factor (last layer)', st['realtime_factor'])

    def _layer_status(self, stat: diagnostics.Status) -> None:
        st = self.stats
        progress = self.progress
        if progress is not None:
            stat.summary(diagnostics.OK, f'layer {progress.layer}: {progress.phase}, '
                         f'{progress.sent} of {progress.expected} frames sent')
        elif st['last_layer'] is None:
            stat.summary(diagnostics.OK, 'waiting for a job')
        else:
            stat.summary(diagnostics.OK, f"layer {st['last_layer']} done, waiting for the next "
                         'job')
        if st['refused']:
            stat.merge_summary(diagnostics.WARN, f"{st['refused']} job(s) refused, the last: "
                               f"{st['last_refusal']} (see the node's log)")
        stat.add('current layer', '-' if progress is None else progress.layer)
        stat.add('layers run', st['layers'])
        stat.add('jobs waiting (queue depth)', len(self.worker.queued))
        stat.add('jobs refused', st['refused'])

    def refuse(self, layer: int, reason: str) -> None:
        """Log a refused job (one error line) and count it for /diagnostics."""
        self.stats['refused'] += 1
        self.stats['last_refusal'] = f'layer {layer}: {reason}'
        self.get_logger().error(f'job for layer {layer} refused: {reason}')

    def resume(self) -> Optional[int]:
        """Load the state of ``state_dir`` if there is one; return its next layer, or None.

        A state that does not fit this part and window is a ValueError (start-up error).
        """
        path = None if self.state_dir is None else self.state_dir / STATE_FILE
        if path is None or not path.exists():
            return None
        try:
            with np.load(path, allow_pickle=False) as z:
                layer, x = int(z['layer']), np.array(z['x'], dtype=np.float64)
        except (OSError, ValueError, KeyError) as exc:
            raise ValueError(f'cannot resume from {path}: {exc}') from None
        if x.shape != self.state.x.shape:
            raise ValueError(f'cannot resume from {path}: its window has {x.size} elements, '
                             f'this part and plant {self.state.x.size}')
        self.state = replace(self.state, layer=layer, x=x)
        self.get_logger().info(f'resumed from {path}: next layer {layer}')
        return layer

    def save_state(self) -> None:
        """Write the state (next layer, window) to ``state_dir`` atomically (if set)."""
        if self.state_dir is None:
            return
        from pbf_core.voxelize import atomic_save_npz
        self.state_dir.mkdir(parents=True, exist_ok=True)
        atomic_save_npz(self.state_dir / STATE_FILE, layer=np.int64(self.state.layer),
                        x=np.asarray(self.state.x, dtype=np.float64))

    def load(self, msg: LayerJob) -> Optional[jobfile.ScanJob]:
        """Return the job to run, or None with one line (an error, unless already run)."""
        v = self.values
        if msg.layer in self.run_layers or (self.resumed_from is not None
                                            and msg.layer < self.state.layer):
            self.get_logger().info(f'job for layer {msg.layer} ignored: that layer was '
                                   'already run')
            return None
        path = Path(msg.job_path)
        try:
            data = jobfile.read_job_bytes(path, msg.sha256, data=bytes(msg.job_data))
        except ValueError as exc:
            self.refuse(msg.layer, str(exc))
            return None
        try:
            job = jobfile.read_job(data, strict=True,
                                   power_range=(v['min_power'], v['max_power']))
        except jobfile.JobFileError as exc:
            self.refuse(msg.layer, f'{path}: {exc}')
            return None
        if job.layer_num != msg.layer:
            self.refuse(msg.layer, f'{path} is for layer {job.layer_num}')
            return None
        return job

    def wait_for_subscribers(self) -> bool:
        """Wait (bounded) until the frame and LayerDone subscribers are matched.

        Returns False when the node is stopping.

        With ``wait_for_subscribers`` > 0, each publisher waits until DDS has matched at
        least that many subscriptions and every one the ROS graph already lists (the graph
        can list a subscription before DDS matches it). LayerDone too: a reader matched late
        misses a layer's LayerDone once the next one has replaced it (depth 1); a bag of the
        fast test demo lacked layer 0's while the plant counted only the voxelizer and the
        demo's monitor, not the recorder.
        """
        need = self.values['wait_for_subscribers']
        if need <= 0:
            return True
        deadline = time.monotonic() + self.values['wait_timeout']
        pubs = (('frame', self.frame_pub), ('LayerDone', self.done_pub))

        def missing() -> list:
            out = []
            for name, pub in pubs:
                want = max(need, self.count_subscribers(pub.topic_name))
                if pub.get_subscription_count() < want:
                    out.append(f'{pub.get_subscription_count()} of {want} {name}')
            return out

        while missing():
            if time.monotonic() > deadline:
                self.get_logger().warning(
                    f'only {" and ".join(missing())} subscribers matched after the wait; '
                    'running anyway')
                return True
            if self.worker.wait(0.01):
                return False
        return True

    def on_job(self, msg: LayerJob) -> None:
        """Hand a job to the worker thread (the executor stays free for services)."""
        self.worker.submit(f'layer {msg.layer}', self.run_job, msg)

    def run_job(self, msg: LayerJob) -> None:
        """Run one layer's job and publish its frames and LayerDone (worker thread)."""
        layer = int(msg.layer)
        progress = self.progress = LayerProgress(layer, int(msg.num_samples))
        job = self.load(msg)
        if job is None:
            self.progress = None
            return
        progress.phase = 'waiting for subscribers'
        if not self.wait_for_subscribers():
            return
        config = self.config
        if abs(config.sample_rate - msg.sample_rate) > 1e-9:
            config = self.config = replace(config, sample_rate=float(msg.sample_rate))
        if self.state.layer != layer:
            self.state = replace(self.state, layer=layer, x=np.zeros_like(self.state.x))
        rng = plant.layer_rng(self.values['seed'], layer)
        progress.phase = 'simulating'
        try:
            short, turns, shortest = plant.short_turnarounds(job)
            if short:
                self.get_logger().warning(
                    f'layer {layer}: {short} of {turns} turnarounds have the laser off for '
                    f'less than {plant.MIN_TURNAROUND_OFF_TIME * 1e6:.0f} us (shortest '
                    f'{shortest * 1e6:.0f} us); the plant does not resolve those, their melt '
                    'pools depend on the mesh: give the job scanner delays (JumpDelay, '
                    'MarkDelay; docs/design-notes.md, "Scanner delays")')
            result = plant.simulate_layer(job, self.state, config, rng, self.renderer)
        except ValueError as exc:
            if not self.worker.stopping:
                self.refuse(layer, str(exc))
            self.progress = None
            return
        if self.worker.stopping:
            return
        self.run_layers.add(layer)
        progress.expected = result.num_samples
        self.last_sent = (layer, msg.sha256, result, self.get_clock().now().nanoseconds,
                          int(round(1e9 / msg.sample_rate)))
        if not self.publish_layer(layer, result, msg.sha256, msg.sample_rate, progress):
            return
        self.state = plant.recoat(self.state, result, config)
        self.save_state()
        self.progress = None

    def on_frame_request(self, msg: FrameRequest) -> None:
        """Hand a request for frames of the last layer run to the worker."""
        self.worker.submit(f'frames of layer {msg.layer} again', self.resend, msg)

    def resend(self, msg: FrameRequest) -> None:
        """Publish again the frames a FrameRequest asks for, if that layer was run last."""
        last = self.last_sent
        if last is None or last[0] != msg.layer or last[1] != msg.job_sha256:
            self.get_logger().warning(
                f'frame request for layer {msg.layer} not answered: the frames kept are '
                + ('none' if last is None else f'those of layer {last[0]}')
                + ('' if last is None or last[0] != msg.layer else ' of another job'))
            return
        layer, _, result, t0, period_ns = last
        wanted = np.asarray(msg.samples, dtype=np.int64)
        samples = np.arange(result.num_samples) if wanted.size == 0 else wanted[
            (wanted >= 0) & (wanted < result.num_samples)]
        pos = result.positions
        stop = self.worker.stop_event
        for k in samples.tolist():
            if stop.is_set():
                return
            self.frame_pub.publish(frame_msg(
                layer, k, result.frames[k], pos[k + 1, 0], pos[k + 1, 1], result.powers[k],
                stamp=Time(nanoseconds=t0 + (k + 1) * period_ns).to_msg()))
        qos.publish_acked(self.frame_pub, None, self.get_logger(), stop=stop)
        self.get_logger().info(f'layer {layer}: {samples.size} frames sent again on request')

    def publish_layer(self, layer: int, result, sha: str, sample_rate: float,
                      progress: LayerProgress) -> bool:
        """Publish the frames of a simulated layer, then its LayerDone; False if stopped."""
        t_pub = time.perf_counter()
        realtime = self.values['realtime']
        period = 1.0 / sample_rate
        start = time.monotonic()
        pos = result.positions
        t0, period_ns = self.last_sent[3], self.last_sent[4]
        stop = self.worker.stop_event
        progress.phase = 'publishing'
        self.get_logger().info(f'layer {layer}: publishing {result.num_samples} frames')
        self.images.start_layer(sample_rate)
        for k in range(result.num_samples):
            if realtime:
                delay = start + (k + 1) * period - time.monotonic()
                if delay > 0 and stop.wait(delay):
                    return False
            if stop.is_set():
                return False
            frame = frame_msg(
                layer, k, result.frames[k], pos[k + 1, 0], pos[k + 1, 1], result.powers[k],
                stamp=Time(nanoseconds=t0 + (k + 1) * period_ns).to_msg())
            self.frame_pub.publish(frame)
            self.images.offer(frame)
            progress.sent = k + 1
        # every frame acknowledged before the layer's end, which must not be replaced unread
        progress.phase = 'waiting for the frames to be acknowledged'
        qos.publish_acked(self.frame_pub, None, self.get_logger(), stop=stop)
        if stop.is_set():
            return False
        done = LayerDone(layer=layer, samples_sent=result.num_samples, job_sha256=sha)
        done.header.stamp = self.get_clock().now().to_msg()
        progress.phase = 'waiting for its LayerDone to be acknowledged'
        qos.publish_acked(self.done_pub, done, self.get_logger(), stop=stop)
        if stop.is_set():
            return False
        t_pub = time.perf_counter() - t_pub
        self.stats['frames'] += result.num_samples
        self.stats['layers'] += 1
        self.stats.update(realtime_factor=float(result.realtime_factor), last_layer=layer)
        self.progress = None
        self.diagnostics.force_update()
        self.get_logger().info(
            f'layer {layer}: {result.num_samples} frames, scan {result.scan_time:.3f} s, '
            f'thermal {result.thermal_time:.3f} s, render {result.render_time:.3f} s, '
            f'publish {t_pub:.3f} s (real-time factor {result.realtime_factor:.2f})')
        return True

    def stop_work(self) -> Optional[str]:
        """Stop the worker at its next safe point; return what is left unfinished."""
        undone = self.worker.stop()
        if not undone:
            return None
        progress = self.progress
        parts = []
        if progress is not None and undone[0].state != 'dropped':
            parts.append(progress.unfinished())
            undone = undone[1:]
        if undone:
            parts.append('jobs not started: ' + ', '.join(j.name for j in undone))
        return '; '.join(parts) or None

    def destroy_node(self) -> None:
        """Stop the worker thread, then destroy the node."""
        self.worker.stop()
        super().destroy_node()


def main(args=None) -> None:
    """Run the sim plant node."""
    run_node('sim_plant_node', SimPlant, args)
