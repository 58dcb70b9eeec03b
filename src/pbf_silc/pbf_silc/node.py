"""SILC node: ``/pbf/voxel_map`` of layer l in, ``/pbf/power_table`` for layer l + 1 out.

The law and its safety rules are :class:`pbf_core.silc.SilcController`; this node converts
messages and parameters and keeps the controller's state on disk. After every accepted map
the state (table, reference, last layer) is written atomically to ``state_dir`` *before*
the table is published; on start the node reloads it and republishes the table it holds,
so a node killed between or during layers resumes with the same next table.

Each accepted map's update (the law, the state save, the table's file and message) runs in
the node's worker thread (:class:`pbf_tools.worker.Worker`), so that its parameter services
answer during it. The map callback takes the live gain and the table's stamp before it
hands the update over: a parameter change stamped before a table was in effect for it, as
``pbf replay`` assumes. A stop during an update publishes nothing of it and saves no state:
the restarted node learns from the same (latched) map again. A state that cannot be saved
(a full disk) stops the node with one error line and publishes no table.

Each published table also goes out as ``/pbf/power_table/image`` (32FC1, W) and
``/pbf/power_table/preview`` (rgb8, viridis from the table's min_power to max_power), the
plate seen from above; the controller's law, reference, gain, layer, rejected maps and
waiting updates are on ``/diagnostics``.
"""

import math
from pathlib import Path
from typing import Any, Mapping, Optional, TYPE_CHECKING

import numpy as np
from pbf_core import imaging, run_files
from pbf_core.jobfile import DELAY_FIELDS
from pbf_core.silc import CONFIG_DESCRIPTIONS, grids_match, LAWS, SilcConfig, SilcController
from pbf_core.thermal import STEEL
from pbf_interfaces.msg import PowerTable, VoxelMap
from pbf_scanner_bridge import node as bridge
from pbf_tools import diagnostics, qos
from pbf_tools.conversions import float32_field, grid_from_msg, map_image_msgs, power_table_msg
from pbf_tools.noderun import FatalError, run_node
from pbf_tools.params import declare, Param
from pbf_tools.worker import Job, Worker
from rclpy.node import Node
from sensor_msgs.msg import Image

if TYPE_CHECKING:
    from pbf_core.control_model import ModelConfig, PlannedModels


def _reference_check(value: str) -> Optional[str]:
    if value == 'auto':
        return None
    try:
        ref = float(value)
    except ValueError:
        return f"reference must be 'auto' or a number >= 0, got {value!r}"
    if not math.isfinite(ref) or ref < 0:
        return f"reference must be 'auto' or a number >= 0, got {value!r}"
    return None


# The model law plans each next layer as the bridge will (its own parameters, so a run gives
# both the same values); the powers SILC publishes are its own min/max/nominal.
PLAN_PARAMS = tuple(p for p in bridge.PARAMS if p.name in (
    'part', 'num_layers', 'first_layer', 'layer_thickness', 'hatch_spacing', 'hatch_angle',
    'layer_rotation', 'serpentine', 'speed', 'jump_speed', 'sample_rate', 'sampling',
    'voxel_size', 'grid_margin', 'lookup', 'power_resolution', *DELAY_FIELDS))

PARAMS = (
    Param('gamma', 0.2, 'learning gain gamma [W/px] of u(l+1) = u(l) + gamma (y_d - y(l))',
          1e-6, 100.0),
    Param('reference', 'auto', "reference y_d [px]: a number, or 'auto' for the median of "
          'the interior voxels of the last open-loop layer', check=_reference_check,
          read_only=True),
    Param('start_layer', 10, 'first layer whose power table is learned (nominal before)',
          0, 100000, read_only=True),
    Param('nominal_power', 250.0, 'nominal laser power [W]', 0.0, 10000.0, read_only=True),
    Param('min_power', 150.0, 'lowest power ever published [W]', 0.0, 10000.0,
          read_only=True),
    Param('max_power', 350.0, 'highest power ever published [W]', 0.0, 10000.0,
          read_only=True),
    Param('max_change', 25.0, 'largest change of a voxel power from one layer to the next [W]',
          1e-6, 10000.0),
    Param('lowpass_sigma', 0.0, 'Gaussian low-pass of the update [voxels] (0 = off)',
          0.0, 100.0),
    Param('interior_depth', 3, "edge distance of the interior voxels used by 'auto' [voxels]",
          0, 1000, read_only=True),
    Param('law', 'p', CONFIG_DESCRIPTIONS['law'], choices=LAWS, read_only=True),
    Param('model_penalty', 0.25, CONFIG_DESCRIPTIONS['model_penalty'], 1e-6, 1e6),
    Param('model_first_penalty', 1.0, CONFIG_DESCRIPTIONS['model_first_penalty'], 1e-6, 1e6),
    Param('model_prior_elasticity', 2.0, CONFIG_DESCRIPTIONS['model_prior_elasticity'], 1e-3,
          100.0, read_only=True),
    Param('model_prior_weight', 25.0, CONFIG_DESCRIPTIONS['model_prior_weight'], 1e-6, 1e9,
          read_only=True),
    Param('model_forgetting', 0.9, CONFIG_DESCRIPTIONS['model_forgetting'], 1e-3, 1.0,
          read_only=True),
    Param('model_miss_gain', 0.5, CONFIG_DESCRIPTIONS['model_miss_gain'], 1e-3, 1.0,
          read_only=True),
    Param('model_conductivity', STEEL.conductivity * 1000.0, 'model law: thermal '
          "conductivity of the control model [W/(m K)] (the model's own guess, not the "
          "plant's)", 1e-3, 1e4, read_only=True),
    Param('model_diffusivity', STEEL.diffusivity, 'model law: thermal diffusivity of the '
          'control model [mm^2/s]', 1e-3, 1e4, read_only=True),
    Param('model_absorptivity', 0.35, 'model law: absorptivity of the control '
          'model', 1e-3, 1.0, read_only=True),
    *PLAN_PARAMS,
    Param('state_dir', 'silc_state', 'folder of the saved controller state (resumed on start)',
          read_only=True),
    Param('output_dir', '', "folder for power_<layer>.npz of every published table ('' = none)",
          read_only=True),
    Param('table_images', True, 'publish each table as pbf/power_table/image (32FC1) and '
          'pbf/power_table/preview (rgb8, min_power..max_power)', read_only=True),
    diagnostics.PERIOD_PARAM,
)


LAW_NAMES = {'p': 'P-type, u + gamma (y_d - y)',
             'model': 'model-based, scales k_own / k_carried learned from the maps'}
"""How /diagnostics names each law of :data:`pbf_core.silc.LAWS`."""


def silc_config(v: Mapping[str, Any]) -> SilcConfig:
    """Return the controller configuration of the values of PARAMS."""
    return SilcConfig(
        gamma=v['gamma'], reference=v['reference'], start_layer=v['start_layer'],
        nominal_power=v['nominal_power'], min_power=v['min_power'],
        max_power=v['max_power'], max_change=v['max_change'],
        lowpass_sigma=v['lowpass_sigma'], interior_depth=v['interior_depth'], law=v['law'],
        model_penalty=v['model_penalty'], model_first_penalty=v['model_first_penalty'],
        model_prior_elasticity=v['model_prior_elasticity'],
        model_prior_weight=v['model_prior_weight'], model_forgetting=v['model_forgetting'],
        model_miss_gain=v['model_miss_gain'])


def planned_models(v: Mapping[str, Any]) -> 'PlannedModels':
    """Return the control models of the layers the bridge will plan with the values."""
    from pbf_core.control_model import PlannedModels
    part, scan, grid, _ = bridge.bridge_setup(v)
    return PlannedModels(part, scan, grid, bridge.job_options(v), model_config(v))


def model_config(v: Mapping[str, Any]) -> 'ModelConfig':
    """Return the control model's physics of the values of PARAMS."""
    from pbf_core.control_model import ModelConfig
    return ModelConfig(conductivity=v['model_conductivity'],
                       diffusivity=v['model_diffusivity'],
                       absorptivity=v['model_absorptivity'])


class SilcNode(Node):
    """Spatial iterative learning control of the per-voxel power table."""

    def __init__(self, **kwargs) -> None:
        super().__init__('silc', **kwargs)
        self.values = declare(self, PARAMS)
        v = self.values
        self.config = silc_config(v)
        self.state_dir = Path(v['state_dir']).expanduser()
        self.state_dir.mkdir(parents=True, exist_ok=True)
        self.output_dir = Path(v['output_dir']).expanduser() if v['output_dir'] else None
        if self.output_dir is not None:
            self.output_dir.mkdir(parents=True, exist_ok=True)
        self.controller = SilcController.resume(self.state_dir, self.config)
        self.models = planned_models(v) if self.config.law == 'model' else None
        self.pub = self.create_publisher(PowerTable, 'pbf/power_table', qos.LATCHED_QOS)
        self.worker = Worker(self, 'silc_updates')
        self.image_pubs = None
        if v['table_images']:
            imaging.colour_table()   # loaded now, not in the first update
            self.image_pubs = (
                self.create_publisher(Image, 'pbf/power_table/image', qos.LATCHED_QOS),
                self.create_publisher(Image, 'pbf/power_table/preview', qos.LATCHED_QOS))
        self.stats = {'maps': 0, 'rejected': 0, 'last_rejection': '', 'tables': 0,
                      'error_rms': float('nan'), 'controlled': False}
        self.diagnostics = diagnostics.Updater(self, 'none', v['diagnostic_period'])
        self.diagnostics.add('controller', self._controller_status)
        self.sub = self.create_subscription(VoxelMap, 'pbf/voxel_map', self.on_map,
                                            qos.LATCHED_SUB_QOS)
        st = self.controller.state
        if self.models is not None:         # the first maps' models, built in the background
            self.models.prefetch(st.table_layer)
            self.models.prefetch(st.table_layer + 1)
        if st.grid is not None and st.last_layer is not None and st.last_layer >= 0:
            self.get_logger().info(
                f'resumed from {self.state_dir}: last map layer {st.last_layer}, '
                f'republishing the table for layer {st.table_layer}')
            table = self.controller.table()
            # A kill between the state save and this file would otherwise leave it missing.
            self.save_table(table, st.reference)
            self.publish(table)
        else:
            self.get_logger().info(f'fresh controller (state in {self.state_dir})')

    def _controller_status(self, stat: diagnostics.Status) -> None:
        st = self.stats
        state = self.controller.state
        c = self.config
        law = c.law
        ref = state.reference
        if state.last_layer is None or state.last_layer < 0:
            stat.summary(diagnostics.OK, f'waiting for the first map (control from layer '
                         f'{c.start_layer})')
        else:
            mode = 'control' if st['controlled'] else 'open loop'
            stat.summary(diagnostics.OK, f'map of layer {state.last_layer} -> table for layer '
                         f'{state.table_layer}, {mode}')
        running = self.worker.current
        if running is not None:
            stat.merge_summary(diagnostics.OK, f'learning from the map of {running.name}')
        if st['rejected']:
            stat.merge_summary(diagnostics.WARN, f"{st['rejected']} map(s) rejected, the last: "
                               f"{st['last_rejection']}")
        stat.add('law', LAW_NAMES.get(law, law))
        if law == 'model':
            learned = state.law
            for key, unit in (('k_own', 'px/W'), ('k_carried', 'px per model unit'),
                              ('offset', 'px')):
                value = getattr(learned, key)
                stat.add(f'model {key} [{unit}]', 'not yet learned' if value is None else value)
            stat.add('model updates', learned.updates)
        stat.add('gamma [W/px]', c.gamma)
        stat.add('reference y_d [px]', 'not yet known' if ref is None else ref)
        stat.add('control start layer', c.start_layer)
        stat.add('last map layer', '-' if state.last_layer is None else state.last_layer)
        stat.add('maps accepted', st['maps'])
        stat.add('maps rejected', st['rejected'])
        stat.add('maps waiting (queue depth)', len(self.worker.queued))
        stat.add('tables published', st['tables'])
        stat.add('rms error of the last map [px]', st['error_rms'])

    def reject(self, layer: int, reason: str, level: str) -> None:
        """Log a rejected map and count it for /diagnostics."""
        self.stats['rejected'] += 1
        self.stats['last_rejection'] = f'layer {layer}: {reason}'
        text = f'voxel map of layer {layer} rejected: {reason}'
        if level == 'error':
            self.get_logger().error(text)
        else:
            self.get_logger().warning(text)
        self.diagnostics.force_update()

    def _tunable_config(self) -> SilcConfig:
        """Return the config with the live values of the tunable parameters."""
        v = self.values
        if (v['gamma'], v['max_change'], v['lowpass_sigma']) != (
                self.config.gamma, self.config.max_change, self.config.lowpass_sigma):
            d = self.config.to_dict()
            d.update(gamma=v['gamma'], max_change=v['max_change'],
                     lowpass_sigma=v['lowpass_sigma'])
            self.config = SilcConfig.from_dict(d)
        return self.config

    def on_map(self, msg: VoxelMap) -> Optional[Job]:
        """Check one layer's voxel map and hand its update to the worker; return that job.

        The live configuration and the table's stamp are taken here, in the executor
        thread, which also runs the parameter callbacks.
        """
        config = self._tunable_config()
        stamp = self.get_clock().now().to_msg()
        grid = grid_from_msg(msg.grid)
        values = float32_field(msg.values)
        counts = np.frombuffer(msg.counts, dtype=np.uint32) if len(msg.counts) else None
        if counts is not None and counts.size != values.size:
            self.reject(msg.layer, f'{values.size} values but {counts.size} counts', 'error')
            return None
        part = counts > 0 if counts is not None else None
        return self.worker.submit(f'layer {msg.layer}', self.learn, int(msg.layer), values,
                                  grid, part, config, stamp,
                                  on_done=lambda _: self.diagnostics.force_update())

    def learn(self, layer: int, values: np.ndarray, grid, part: Optional[np.ndarray],
              config: SilcConfig, stamp) -> None:
        """Update the controller from a map, save the state, publish the table (worker)."""
        self.controller.config = config
        models = self.models
        if models is not None and not grids_match(models.grid, grid):
            self.get_logger().error(
                f'layer {layer}: the map grid {grid} is not the planned grid {models.grid} '
                "(give SILC the bridge's part and grid parameters); P-type step")
            models = None
        update = self.controller.update(layer, values, grid, part, models)
        if self.models is not None:
            self.models.prefetch(layer + 2)   # built while the next layer runs
        if not update.accepted:
            self.reject(layer, update.reason, 'warning')
            return
        if self.worker.stopping:
            return
        self.stats.update(maps=self.stats['maps'] + 1, error_rms=float(update.error_rms),
                          controlled=bool(update.controlled))
        table = update.table
        try:
            self.controller.save(self.state_dir)
            self.save_table(table, update.reference, config.gamma)
        except OSError as exc:
            raise FatalError(f'layer {layer}: cannot save the state or the table for layer '
                             f'{table.layer}: {exc.strerror or exc}; no table published, the '
                             'build stops (the state saved before is intact)') from None
        self.publish(table, stamp)
        if self.worker.stopping:
            return
        ref = 'unknown' if update.reference is None else f'{update.reference:.2f}'
        self.get_logger().info(
            f'layer {layer}: {update.num_measured} voxels, y_d {ref}, '
            f'rms error {update.error_rms:.2f}, max change {update.max_abs_change:.2f} W, '
            f"{'control' if update.controlled else 'open loop'} -> table for layer "
            f'{table.layer}' + (f' ({update.note})' if update.note else ''))

    def save_table(self, table, reference, gamma: Optional[float] = None) -> None:
        """Write ``power_<layer>.npz`` of a table to ``output_dir`` (if one is set)."""
        if self.output_dir is None or table.grid is None:
            return
        run_files.save_power_npz(
            run_files.power_npz_path(self.output_dir, table.layer), table.power, table.layer,
            table.grid, table.nominal_power, table.min_power, table.max_power,
            reference=reference, gamma=self.config.gamma if gamma is None else gamma,
            law=self.config.law, scales=self.controller.scales)

    def publish(self, table, stamp=None) -> None:
        """Publish a core power table (stamped now unless ``stamp`` is given)."""
        if table.grid is None:
            return
        stamp = stamp if stamp is not None else self.get_clock().now().to_msg()
        if self.image_pubs is not None:
            # Before the table, which ends the update: the 32FC1 image holds the powers as
            # written (nominal where the message has NaN).
            for pub, img in zip(self.image_pubs, map_image_msgs(
                    table.power, table.grid, table.min_power, table.max_power, stamp)):
                pub.publish(img)
        qos.publish_acked(self.pub, power_table_msg(
            table.layer, table.grid, table.message_power(), table.nominal_power,
            table.min_power, table.max_power, stamp=stamp),
            self.get_logger(), stop=self.worker.stop_event)
        self.stats['tables'] += 1

    def stop_work(self) -> Optional[str]:
        """Stop the worker at its next safe point; return where the node was."""
        undone = self.worker.stop()
        if undone:
            names = [j.name for j in undone]
            return (f'{names[0]} unfinished: its voxel map is in, the next table not '
                    'published' + (f'; maps not learned from: {", ".join(names[1:])}'
                                   if len(names) > 1 else ''))
        st = self.controller.state
        if st.grid is None:
            return 'no voxel map received'
        return (f'layer {st.table_layer}: its table is published, its voxel map not yet in')

    def destroy_node(self) -> None:
        """Stop the worker thread and the model builds, then destroy the node."""
        self.worker.stop()
        if self.models is not None:
            self.models.close()
        super().destroy_node()


def main(args=None) -> None:
    """Run the node."""
    run_node('silc_node', SilcNode, args)
