"""Scanner bridge node: ``/pbf/power_table`` in, job files and ``/pbf/job`` out.

For every layer it plans the scan (:func:`pbf_core.scanpath.plan_layer`), turns the power
table into per-segment powers with the chosen look-up (:func:`pbf_core.jobfile.build_job`),
writes ``scan_<layer>.xml`` and ``scan_<layer>.rtc5`` atomically into ``job_dir`` and
publishes a LayerJob with the file's SHA-256 and its bytes (``job_data``: a plant, camera or
voxelizer on another computer reads those, not the file).

Restart: after each job the node writes ``bridge_state.json`` (the layer, the job's SHA-256
and the last good powers) atomically into ``job_dir``. A node started on a ``job_dir`` that
holds one resumes there: it publishes the last job again from its file (checked against the
recorded SHA-256) and waits for the next layer's table. A resumed node never writes a job
file twice: one that exists is kept if it holds the bytes the node computed (a crash after
the file, before the state) and stops the node with an error if not. A node started without
a state owns its ``job_dir`` and replaces the files of earlier builds. A job it cannot write
(a full disk) is not published: the node stops with one error line
(:class:`pbf_tools.noderun.FatalError`), so no layer runs without its job file.

Safety: the job of layer l is written with the table for layer l when a valid one arrives;
with the last good powers (nominal before any table) when the table is missing (open-loop
layers, or no table ``table_timeout`` s after the previous layer ended), late (for a layer
already written), or invalid (wrong grid or size; entries that are inf, negative or outside
``[min_power, max_power]`` are replaced by the last good power of their voxel). Every change
from the last good table is limited to ``max_change``; NaN means nominal, as in the message.
No power outside ``[min_power, max_power]`` is ever written, and the reason for every
substitution is logged.
"""

import hashlib
import json
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Tuple

import numpy as np
from pbf_core import jobfile, rtc5
from pbf_core.geometry import make_part, Part, part_spec_problem
from pbf_core.grid import VoxelGrid
from pbf_core.scanpath import part_grid, plan_layer, ScanParams
from pbf_core.silc import grids_match, safe_table
from pbf_interfaces.msg import LayerDone, LayerJob, PowerTable
from pbf_tools import diagnostics, qos
from pbf_tools.conversions import float32_field, grid_from_msg, grid_to_msg
from pbf_tools.noderun import FatalError, run_node
from pbf_tools.params import declare, Param
from rclpy.node import Node


PARAMS = (
    Param('part', 'prism', 'part to build: prism, half_ellipsoid or an STL file path',
          check=part_spec_problem, read_only=True),
    Param('num_layers', 30, 'layers to write (0 .. num_layers - 1); 0 = every layer of the part',
          0, 1000000, read_only=True),
    Param('first_layer', 0, 'first layer to write', 0, 1000000, read_only=True),
    Param('layer_thickness', 0.04, 'layer thickness [mm]', 0.001, 1.0, read_only=True),
    Param('hatch_spacing', 0.1, 'distance between tracks [mm]', 0.001, 10.0, read_only=True),
    Param('hatch_angle', -1.0, "track direction of layer 0 [deg from +x]; -1 = the part's "
          'default (prism 90)', -1.0, 180.0, read_only=True),
    Param('layer_rotation', -1.0, "hatch rotation per layer [deg]; -1 = the part's default "
          '(prism 0, half ellipsoid 67)', -1.0, 360.0, read_only=True),
    Param('serpentine', True, 'alternate the direction of successive tracks', read_only=True),
    Param('speed', 800.0, 'scan speed [mm/s]', 1.0, 20000.0, read_only=True),
    Param('jump_speed', 2000.0, 'jump speed [mm/s]', 1.0, 50000.0, read_only=True),
    Param('sample_rate', 2000.0, 'camera sample rate [Hz]', 1.0, 1.0e6, read_only=True),
    Param('sampling', 'carry', 'camera clock over jumps (see pbf_core.scanpath)',
          choices=('carry', 'restart'), read_only=True),
    Param('voxel_size', 0.5, 'edge of the build-plate voxels [mm]', 0.01, 100.0,
          read_only=True),
    Param('grid_margin', 1.0, 'margin of the voxel grid around the part footprint [mm]',
          0.0, 100.0, read_only=True),
    Param('lookup', 'forward', 'power look-up P: one-step forward (Theorem 3) or backward',
          choices=jobfile.LOOKUP_MODES, read_only=True),
    Param('nominal_power', 250.0, 'nominal laser power [W]', 0.0, 10000.0, read_only=True),
    Param('min_power', 150.0, 'lowest power ever written [W]', 0.0, 10000.0, read_only=True),
    Param('max_power', 350.0, 'highest power ever written [W]', 0.0, 10000.0, read_only=True),
    Param('max_change', 25.0, 'largest change of a voxel power between layers [W]',
          1e-6, 10000.0),
    Param('power_resolution', 0.1, 'power quantisation of the job file [W]', 1e-3, 10.0,
          read_only=True),
    *(Param(name, jobfile.DEFAULT_DELAYS[name], f'{jobfile.DELAY_HELP[name]} [us]', 0.0, 1.0e5,
            read_only=True) for name in jobfile.DELAY_FIELDS),
    Param('wait_for_subscribers', 0, 'LayerJob subscribers (plant, voxelizer, recorder ...) to '
          'wait for before the first job goes out', 0, 100),
    Param('wait_timeout', 30.0, 'longest wait for those subscribers [s]', 0.0, 3600.0),
    Param('table_timeout', 30.0, 'seconds after a LayerDone to wait for the next table before '
          'writing the job with the last good powers (0 = wait forever)', 0.0, 86400.0),
    Param('job_dir', 'jobs', 'folder of the written job files (and bridge_state.json, from '
          'which a restarted node resumes)', read_only=True),
    diagnostics.PERIOD_PARAM,
)

STATE_FILE = 'bridge_state.json'
"""The node's state in ``job_dir``: last job written (layer, SHA-256) and the last good powers."""


def bridge_setup(v: Mapping[str, Any]) -> Tuple[Part, ScanParams, VoxelGrid, int]:
    """Return ``(part, scan, grid, end_layer)`` of the values of PARAMS.

    Layers ``first_layer .. end_layer - 1`` are written. A ValueError says that
    ``min_power <= nominal_power <= max_power`` does not hold.
    """
    if not v['min_power'] <= v['nominal_power'] <= v['max_power']:
        raise ValueError('min_power <= nominal_power <= max_power must hold, got '
                         f"{v['min_power']}, {v['nominal_power']}, {v['max_power']}")
    part = make_part(v['part'], layer_thickness=v['layer_thickness'])
    scan = ScanParams(
        hatch_spacing=v['hatch_spacing'],
        hatch_angle=None if v['hatch_angle'] < 0 else v['hatch_angle'],
        layer_rotation=None if v['layer_rotation'] < 0 else v['layer_rotation'],
        serpentine=v['serpentine'], speed=v['speed'], jump_speed=v['jump_speed'],
        sample_rate=v['sample_rate'], sampling=v['sampling'], voxel_size=v['voxel_size'],
        grid_margin=v['grid_margin'])
    grid = part_grid(part, v['voxel_size'], v['grid_margin'])
    n = v['num_layers'] or part.num_layers
    return part, scan, grid, min(v['first_layer'] + n, part.num_layers)


def job_options(v: Mapping[str, Any]) -> Dict[str, Any]:
    """Return the keyword options of :func:`pbf_core.jobfile.build_job` of the values."""
    return {'lookup': v['lookup'], 'nominal_power': v['nominal_power'],
            'min_power': v['min_power'], 'max_power': v['max_power'],
            'power_resolution': v['power_resolution'],
            'delays': {k: v[k] for k in jobfile.DELAY_FIELDS}}


class ScannerBridge(Node):
    """Power tables and the scan plan to SCAN XML / RTC5 job files."""

    def __init__(self, **kwargs) -> None:
        super().__init__('scanner_bridge', **kwargs)
        self.values = v = declare(self, PARAMS)
        self.part, self.scan, self.grid, self.end_layer = bridge_setup(v)
        self.job_dir = Path(v['job_dir']).expanduser().resolve()
        self.job_dir.mkdir(parents=True, exist_ok=True)
        self.last_good = np.full(self.grid.num_voxels, v['nominal_power'])
        self.next_layer = v['first_layer']
        self.last_done: Optional[int] = None
        self._plan = None
        self._timer = None
        self.pub = self.create_publisher(LayerJob, 'pbf/job', qos.LATCHED_QOS)
        self.create_subscription(PowerTable, 'pbf/power_table', self.on_table,
                                 qos.LATCHED_SUB_QOS)
        self.create_subscription(LayerDone, 'pbf/layer_done', self.on_done, qos.LATCHED_SUB_QOS)
        self.stats = {'jobs': 0, 'tables': 0, 'tables_refused': 0, 'last_good_jobs': 0,
                      'powers_replaced': 0, 'changes_limited': 0, 'last_why': ''}
        self.diagnostics = diagnostics.Updater(self, 'none', v['diagnostic_period'])
        self.diagnostics.add('jobs', self._jobs_status)
        # Before any callback runs (they run once the node spins): a resumed node must not
        # take the next table for an early one.
        self.resumed = resumed = self.resume()
        self.get_logger().info(
            f'{self.part.name}: layers {v["first_layer"]}..{self.end_layer - 1}, grid '
            f'{self.grid.nx} x {self.grid.ny} voxels of {self.grid.voxel_size} mm, jobs in '
            f'{self.job_dir}')
        if resumed:
            return
        # The first job waits (bounded, without blocking the executor) for its listeners: a
        # recorder sees a new publisher only after discovery, and the job topic keeps one
        # message, so a fast loop could otherwise replace job 0 before it is recorded.
        self._start_deadline = self.get_clock().now().nanoseconds + int(v['wait_timeout'] * 1e9)
        self._start_timer = self.create_timer(0.05, self.start)

    def resume(self) -> bool:
        """Resume from ``job_dir/bridge_state.json`` if there is one; return True if so.

        The last job is published again from its file; the next job is the layer after it.
        A state or job file that cannot be used is a ValueError (a one-line start-up error).
        """
        path = self.job_dir / STATE_FILE
        if not path.exists():
            return False
        try:
            state = json.loads(path.read_text())
            layer, sha = int(state['layer']), str(state['sha256'])
            last_good = np.asarray(state['last_good'], dtype=np.float64)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ValueError(f'cannot resume from {path}: {exc}') from None
        if last_good.shape != (self.grid.num_voxels,) or not np.all(np.isfinite(last_good)):
            raise ValueError(f'cannot resume from {path}: its powers do not fit the grid of '
                             f'{self.grid.num_voxels} voxels')
        xml = self.job_dir / f'scan_{layer}.xml'
        try:
            data = xml.read_bytes()
        except OSError as exc:
            raise ValueError(f'cannot resume from {path}: {exc}') from None
        if hashlib.sha256(data).hexdigest() != sha:
            raise ValueError(f'cannot resume from {path}: {xml} is not the job it recorded '
                             '(SHA-256 differs)')
        self.last_good = last_good
        self.next_layer = layer + 1
        plan = plan_layer(self.part, layer, self.scan, self.grid)
        self.publish_job(layer, xml, data, sha, plan.num_samples)
        self.get_logger().info(
            f'resumed from {path}: layer {layer}: {xml.name} published again (unchanged); '
            f'next job layer {self.next_layer}')
        if self.next_layer < self.end_layer:
            self._plan = plan_layer(self.part, self.next_layer, self.scan, self.grid)
        return True

    def start(self) -> None:
        """Write the first job once enough subscribers listen (or the wait timed out)."""
        need = self.values['wait_for_subscribers']
        have = self.pub.get_subscription_count()
        if have < need and self.get_clock().now().nanoseconds < self._start_deadline:
            return
        self._start_timer.cancel()
        self.destroy_timer(self._start_timer)
        if have < need:
            self.get_logger().warning(f'only {have} of {need} job subscribers after the wait; '
                                      'starting anyway')
        self.write_next('first layer: nominal power')

    def _jobs_status(self, stat: diagnostics.Status) -> None:
        st = self.stats
        if self.next_layer >= self.end_layer:
            stat.summary(diagnostics.OK, f'all {self.end_layer} layers written')
        else:
            stat.summary(diagnostics.OK, f'next job: layer {self.next_layer}')
        if st['tables_refused']:
            stat.merge_summary(diagnostics.WARN, f"{st['tables_refused']} power table(s) "
                               "refused (see the node's log)")
        stat.add('next layer', self.next_layer)
        stat.add('jobs written', st['jobs'])
        stat.add('tables used', st['tables'])
        stat.add('tables refused', st['tables_refused'])
        stat.add('jobs with the last good powers (no table in time)', st['last_good_jobs'])
        stat.add('powers replaced (bad values)', st['powers_replaced'])
        stat.add('changes limited to max_change', st['changes_limited'])
        stat.add('last job', st['last_why'])

    # ------------------------------------------------------------------ tables

    def check_table(self, msg: PowerTable) -> Optional[np.ndarray]:
        """Return the safe powers of a table, or None (with a log line) if it is unusable."""
        v = self.values
        log = self.get_logger()
        if msg.layer != self.next_layer:
            kind = 'stale' if msg.layer < self.next_layer else 'early'
            log.warning(f'power table for layer {msg.layer} ignored ({kind}): the next job is '
                        f'layer {self.next_layer}')
            self.stats['tables_refused'] += 1
            return None
        grid = grid_from_msg(msg.grid)
        if not grids_match(grid, self.grid):
            log.error(f'power table for layer {msg.layer} rejected: grid {grid} is not the '
                      f'plan grid {self.grid}')
            self.stats['tables_refused'] += 1
            return None
        power = float32_field(msg.power)
        if power.size != self.grid.num_voxels:
            log.error(f'power table for layer {msg.layer} rejected: {power.size} powers for '
                      f'{self.grid.num_voxels} voxels')
            self.stats['tables_refused'] += 1
            return None
        safe = safe_table(power, self.last_good, v['nominal_power'], v['min_power'],
                          v['max_power'], v['max_change'])
        self.stats['tables'] += 1
        self.stats['powers_replaced'] += int(safe.num_bad)
        self.stats['changes_limited'] += int(safe.num_limited)
        if safe.num_bad:
            log.warning(f'power table for layer {msg.layer}: {safe.num_bad} powers that are '
                        f'inf, negative or outside [{v["min_power"]}, {v["max_power"]}] W '
                        'replaced by the last good powers')
        if safe.num_limited:
            log.warning(f'power table for layer {msg.layer}: {safe.num_limited} changes '
                        f'limited to {v["max_change"]} W')
        return safe.power

    def on_table(self, msg: PowerTable) -> None:
        """Write the next job from a received power table."""
        if self.next_layer >= self.end_layer:
            return
        power = self.check_table(msg)
        if power is None:
            return
        self.last_good = power
        self.write_next(f'table for layer {msg.layer}')

    def on_done(self, msg: LayerDone) -> None:
        """Start the wait for the next table once a layer has been run."""
        if msg.layer + 1 == self.next_layer:
            self.last_done = int(msg.layer)
        timeout = self.values['table_timeout']
        if msg.layer + 1 != self.next_layer or timeout <= 0 or self.next_layer >= self.end_layer:
            return
        if self._timer is not None:
            self._timer.cancel()
        self._timer = self.create_timer(timeout, self.on_timeout)

    def on_timeout(self) -> None:
        """Write the next job with the last good powers: its table is late."""
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        if self.next_layer < self.end_layer:
            self.stats['last_good_jobs'] += 1
            self.write_next(f'no table within {self.values["table_timeout"]} s: last good '
                            'powers')

    # ------------------------------------------------------------------ jobs

    def plan(self, layer: int):
        """Return the plan of ``layer`` (planned ahead after the previous job)."""
        if self._plan is not None and self._plan.layer == layer:
            return self._plan
        return plan_layer(self.part, layer, self.scan, self.grid)

    def write_next(self, why: str) -> None:
        """Write and publish the job of ``next_layer``."""
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        v = self.values
        layer = self.next_layer
        plan = self.plan(layer)
        job = jobfile.build_job(plan, self.last_good, **job_options(v))
        data = jobfile.render_job(job)
        xml = self.job_dir / f'scan_{layer}.xml'
        sha = hashlib.sha256(data).hexdigest()
        written = self.write_files(layer, job, xml, data)
        self.publish_job(layer, xml, data, sha, plan.num_samples)
        self.get_logger().info(
            f'layer {layer}: {xml.name} {"written" if written else "published again"} '
            f'({plan.num_samples} samples, powers {self.last_good.min():.1f}..'
            f'{self.last_good.max():.1f} W; {why})')
        self.next_layer += 1
        self.stats['jobs'] += 1
        self.stats['last_why'] = f'layer {layer}: {why}'
        self.diagnostics.force_update()
        if self.next_layer < self.end_layer:
            self._plan = plan_layer(self.part, self.next_layer, self.scan, self.grid)
        else:
            self.get_logger().info(f'all {self.end_layer} layers written')

    def write_files(self, layer: int, job: jobfile.ScanJob, xml: Path, data: bytes) -> bool:
        """Write a layer's RTC5 list, SCAN XML and the node's state; False if already there.

        The RTC5 list first, the SCAN XML (the file the LayerJob names) next, the state last:
        a crash in between leaves a new list beside the old job, never a new job beside an old
        list, and a job file whose state was not yet written is found again, identical, by the
        restarted node (which then writes nothing). Raises FatalError when a file cannot be
        written, or when a resumed node finds a job file that holds other bytes.
        """
        state = {'layer': layer, 'sha256': hashlib.sha256(data).hexdigest(),
                 'last_good': [float(p) for p in self.last_good]}
        try:
            old = xml.read_bytes() if xml.exists() else None
            if old is not None and old != data and self.resumed:
                raise FatalError(
                    f'layer {layer}: {xml} exists with other content (SHA-256 '
                    f'{hashlib.sha256(old).hexdigest()[:12]}, this job '
                    f'{state["sha256"][:12]}): kept, no job published; the build stops')
            if old != data:
                rtc5.write_rtc5(job, self.job_dir / f'scan_{layer}.rtc5')
                jobfile.atomic_write(xml, data)
            jobfile.atomic_write(self.job_dir / STATE_FILE, json.dumps(state).encode())
        except OSError as exc:
            raise FatalError(f'layer {layer}: cannot write its job files in {self.job_dir}: '
                             f'{exc.strerror or exc}; no job published, the build stops '
                             '(the files written before are intact)') from None
        return old != data

    def publish_job(self, layer: int, xml: Path, data: bytes, sha: str,
                    num_samples: int) -> None:
        """Publish the LayerJob of a written job file, its bytes with it (acknowledged)."""
        msg = LayerJob(layer=layer, job_path=str(xml), sha256=sha, num_samples=num_samples,
                       sample_rate=float(self.values['sample_rate']),
                       grid=grid_to_msg(self.grid))
        msg.job_data = data
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.header.frame_id = 'build_plate'
        qos.publish_acked(self.pub, msg, self.get_logger())

    def stop_work(self) -> Optional[str]:
        """Return where the build is (the node has no long work: a job is written at once)."""
        written = self.next_layer - 1
        if written < self.values['first_layer']:
            return None
        if self.last_done != written:
            return f'layer {written}: its job is published, its LayerDone not yet in'
        if self.next_layer < self.end_layer:
            return (f'layer {self.next_layer} unfinished: no job written yet (waiting for its '
                    'power table)')
        return None


def main(args=None) -> None:
    """Run the node."""
    run_node('scanner_bridge_node', ScannerBridge, args)
