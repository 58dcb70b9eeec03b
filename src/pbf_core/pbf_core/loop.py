"""The closed loop of the four nodes in one process: for tuning, and to check the nodes.

:func:`run_loop` runs what ``pbf demo`` runs as four ROS processes (scanner bridge, sim
plant, voxelizer, SILC), layer after layer, with the same core functions and in the same
order, without ROS:

1. **bridge**: plan the layer (:func:`pbf_core.scanpath.plan_layer`) and write its job from
   the last good powers (:func:`pbf_core.jobfile.build_job`, rendered to SCAN XML bytes);
2. **plant**: read the job back (strict, within the laser's range) and simulate it
   (:func:`pbf_core.plant.simulate_layer`, noise from :func:`pbf_core.plant.layer_rng`);
3. **voxelizer**: read the job (lenient), sample it at the camera rate, register the
   samples and give every frame, as the bytes of its ``Image.data``, to a
   :class:`pbf_core.voxelize.LayerAccumulator`;
4. **SILC**: update the table from the map (:class:`pbf_core.silc.SilcController`), whose
   values travel as ``float32`` as in ``VoxelMap``;
5. **bridge**: make the table, ``float32`` as in ``PowerTable``, safe
   (:func:`pbf_core.silc.safe_table`); then the plant recoats.

What the messages carry is what passes between the steps, so the loop gives the job files,
maps and tables of a demo with the same parameters (the tests compare them with a demo's:
the same bytes, differences of 0 in 4 layers and under 1e-6 in 30). It is the demo without
the transport: the prism's 30 layers take the plant's time, ~12 s on this machine, against
25-39 s for ``pbf demo`` (``bench/README.md``). ``pbf tune`` runs it for a list of gains.

Units: mm, s, W, px.
"""

from dataclasses import dataclass, field, replace
from pathlib import Path
import time
from typing import Callable, Dict, List, Mapping, Optional, Tuple, Union

import numpy as np

from . import jobfile, plant, run_files
from .control_model import ModelConfig, PlannedModels
from .geometry import Part
from .grid import VoxelGrid
from .render import FrameRenderer
from .scanpath import plan_layer, ScanParams
from .silc import PowerTable, safe_table, SilcConfig, SilcController
from .voxelize import job_accumulator, LayerResult, save_layer_npz

__all__ = ['LoopSetup', 'LoopLayer', 'run_loop']


@dataclass(frozen=True)
class LoopSetup:
    """Everything the four nodes' parameters fix for a run.

    Attributes
    ----------
    part : pbf_core.geometry.Part
        The part.
    scan : pbf_core.scanpath.ScanParams
        The bridge's scan plan parameters (its ``sample_rate`` is the camera's).
    grid : pbf_core.grid.VoxelGrid
        The bridge's voxel grid.
    plant : pbf_core.plant.PlantConfig
        The plant's configuration.
    silc : pbf_core.silc.SilcConfig
        The controller's configuration.
    job_options : mapping
        Keyword options of :func:`pbf_core.jobfile.build_job` (lookup, nominal, min and max
        power, power resolution, delays).
    max_change : float
        The bridge's rate limit [W].
    laser_range : tuple of float
        The plant's ``(min_power, max_power)`` [W]: a job outside is refused.
    accumulator : mapping
        Keyword options of :class:`pbf_core.voxelize.LayerAccumulator` (registration,
        frame shape, feature, threshold, batch size).
    sampling : str
        The voxelizer's camera clock over jumps (``'carry'`` or ``'restart'``).
    seed : int
        The plant's noise seed.
    first_layer, end_layer : int
        Layers ``first_layer .. end_layer - 1`` are run.
    model : pbf_core.control_model.ModelConfig, optional
        The control model's physics, for the model-based law (``silc.law == 'model'``).
    """

    part: Part
    scan: ScanParams
    grid: VoxelGrid
    plant: plant.PlantConfig
    silc: SilcConfig
    job_options: Mapping[str, object] = field(default_factory=dict)
    max_change: float = 25.0
    laser_range: Tuple[float, float] = (0.0, 400.0)
    accumulator: Mapping[str, object] = field(default_factory=dict)
    sampling: str = 'carry'
    seed: int = 0
    first_layer: int = 0
    end_layer: int = 1
    model: Optional[ModelConfig] = None

    def __post_init__(self) -> None:
        if not 0 <= self.first_layer < self.end_layer <= self.part.num_layers:
            raise ValueError(f'layers {self.first_layer}..{self.end_layer - 1} are not within '
                             f'the 0..{self.part.num_layers - 1} of {self.part.name}')
        if not self.max_change > 0:
            raise ValueError(f'max_change must be > 0 W, got {self.max_change!r}')


@dataclass(frozen=True)
class LoopLayer:
    """One layer of the loop.

    Attributes
    ----------
    layer : int
        Layer number.
    power : numpy.ndarray
        Powers per voxel [W] of the layer's job (the last good table).
    result : pbf_core.voxelize.LayerResult
        The voxelizer's map of the layer.
    table : pbf_core.silc.PowerTable or None
        The table SILC published from the map (for ``layer + 1``), None if it was rejected.
    note : str
        The controller's note or rejection reason ('' if none).
    plant_time, loop_time : float
        Seconds in the plant, and in the whole layer.
    """

    layer: int
    power: np.ndarray
    result: LayerResult
    table: Optional[PowerTable]
    note: str
    plant_time: float
    loop_time: float


def _voxel_map(job_xml: bytes, layer: int, frames: np.ndarray, positions: np.ndarray,
               setup: LoopSetup) -> LayerResult:
    """Return the voxelizer's map of a layer's frames (its read of the job, its checks)."""
    job = jobfile.read_job(job_xml, strict=False, power_range=None)
    try:
        acc = job_accumulator(job, layer, setup.grid, setup.scan.sample_rate, setup.sampling,
                              **setup.accumulator)
    except ValueError as exc:
        raise ValueError(f'layer {layer}: {exc}') from None
    height, width = frames.shape[1:]
    # MeltPoolFrame.x, .y are float32.
    xy = positions[1:].astype(np.float32).astype(np.float64)
    for k in range(frames.shape[0]):
        acc.add(k, frames[k].tobytes(), layer, width, height, 'mono8', xy[k, 0], xy[k, 1])
    return acc.finish()


def run_loop(setup: LoopSetup, out_dir: Optional[Union[str, Path]] = None,
             progress: Optional[Callable[[LoopLayer], None]] = None) -> List[LoopLayer]:
    """Run the closed loop of ``setup`` in this process.

    Parameters
    ----------
    setup : LoopSetup
        Parts, plans and configurations (``pbf tune`` builds it from the demo's parameters).
    out_dir : str or Path, optional
        Run directory: ``jobs/scan_<l>.xml``, and in ``layers/`` the voxelizer's
        ``layer_<l>.npz`` and SILC's ``power_<l>.npz``, as a demo writes them, so that
        ``pbf report`` and :func:`pbf_core.run_summary.summarize_run` read it.
    progress : callable, optional
        Called with each :class:`LoopLayer` when it is done.

    Returns
    -------
    list of LoopLayer
        One per layer, in order.

    Raises
    ------
    ValueError
        A job the plant refuses (power outside ``laser_range``), or samples off the grid.
    """
    layers_dir = jobs_dir = None
    if out_dir is not None:
        layers_dir = Path(out_dir) / 'layers'
        jobs_dir = Path(out_dir) / 'jobs'
        layers_dir.mkdir(parents=True, exist_ok=True)
        jobs_dir.mkdir(parents=True, exist_ok=True)
    config = setup.plant
    if abs(config.sample_rate - setup.scan.sample_rate) > 1e-9:
        config = replace(config, sample_rate=float(setup.scan.sample_rate))
    renderer = FrameRenderer(config.render)
    state = plant.new_build(setup.part, config)
    if state.layer != setup.first_layer:
        state = replace(state, layer=setup.first_layer, x=np.zeros_like(state.x))
    controller = SilcController(setup.silc)
    models = None
    if setup.silc.law == 'model':
        models = PlannedModels(setup.part, setup.scan, setup.grid, setup.job_options,
                               setup.model)
    opts: Dict[str, object] = dict(setup.job_options)
    nominal = float(opts.get('nominal_power', 250.0))
    last_good = np.full(setup.grid.num_voxels, nominal)
    out: List[LoopLayer] = []
    try:
        for layer in range(setup.first_layer, setup.end_layer):
            t0 = time.perf_counter()
            if models is not None:            # built while the plant runs the layer
                models.prefetch(layer)
                models.prefetch(layer + 1)
            plan = plan_layer(setup.part, layer, setup.scan, setup.grid)
            job = jobfile.build_job(plan, last_good, **opts)
            xml = jobfile.render_job(job)
            if jobs_dir is not None:
                jobfile.atomic_write(jobs_dir / f'scan_{layer}.xml', xml)
            try:
                run = jobfile.read_job(xml, strict=True, power_range=tuple(setup.laser_range))
            except jobfile.JobFileError as exc:
                raise ValueError(f'layer {layer}: the plant refuses the job: {exc}') from None
            t1 = time.perf_counter()
            res = plant.simulate_layer(run, state, config, plant.layer_rng(setup.seed, layer),
                                       renderer)
            plant_time = time.perf_counter() - t1
            result = _voxel_map(xml, layer, res.frames, res.positions, setup)
            if layers_dir is not None:
                save_layer_npz(result, layers_dir)
            values = result.y_s.astype(np.float32).astype(np.float64)
            update = controller.update(layer, values, setup.grid, result.counts > 0, models)
            table = update.table if update.accepted else None
            used = last_good.copy()
            if table is not None:
                if layers_dir is not None:
                    run_files.save_power_npz(
                        run_files.power_npz_path(layers_dir, table.layer), table.power,
                        table.layer, table.grid, table.nominal_power, table.min_power,
                        table.max_power, reference=update.reference,
                        gamma=controller.config.gamma, law=controller.config.law,
                        scales=controller.scales)
                received = table.message_power().astype(np.float64)
                last_good = safe_table(received, last_good, nominal,
                                       float(opts.get('min_power', 0.0)),
                                       float(opts.get('max_power', np.inf)),
                                       setup.max_change).power
            state = plant.recoat(state, res, config)
            row = LoopLayer(layer, used, result, table,
                            update.note if update.accepted else update.reason, plant_time,
                            time.perf_counter() - t0)
            out.append(row)
            if progress is not None:
                progress(row)
    finally:
        if models is not None:
            models.close()
    return out
