"""The files of a run directory: the power tables, and the run's maps and tables loaded whole.

A run directory holds ``params.yaml`` (:mod:`pbf_core.run_config`), ``layers/layer_<l>.npz``
(voxel maps, :func:`pbf_core.voxelize.save_layer_npz`) and ``layers/power_<l>.npz`` (the
power table used *for* layer ``l``, :func:`save_power_npz`), besides ``summary.json``
(:mod:`pbf_core.run_summary`). A layer with no power file ran at the nominal power. Powers
are in W; NaN in a table means the nominal power.
"""

from dataclasses import dataclass
import math
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple, Union

import numpy as np

from . import regions
from .grid import VoxelGrid
from .run_config import read_run_config, RunConfig
from .voxelize import atomic_save_npz, list_layer_npz, load_layer_npz

__all__ = ['PowerFile', 'power_npz_path', 'save_power_npz', 'load_power_npz', 'list_power_npz',
           'RunData', 'load_run']

PathLike = Union[str, Path]


@dataclass
class PowerFile:
    """Content of a ``power_<l>.npz`` file.

    Attributes
    ----------
    layer : int
        Layer the table is for.
    power : numpy.ndarray
        float64 powers [W], row-major ``ny * nx``, NaN = nominal.
    nominal_power, min_power, max_power : float
        [W].
    reference : float
        y_d the controller used (NaN before it is known).
    grid : VoxelGrid or None
        The voxel grid (None when the file has ``nx = ny = 0``).
    gamma : float
        Learning gain of the update that made the table (the live value: ``ros2 param set
        /silc gamma`` changes it during a build); NaN in a file without it.
    law : str
        The learning law that made the table (``'p'`` or ``'model'``; ``'p'`` in a file
        without it).
    k_own, k_carried : float
        The model law's scales when it made the table [px/W, px/K]; NaN otherwise.
    """

    layer: int
    power: np.ndarray
    nominal_power: float
    min_power: float
    max_power: float
    reference: float
    grid: Optional[VoxelGrid]
    gamma: float = math.nan
    law: str = 'p'
    k_own: float = math.nan
    k_carried: float = math.nan

    def filled(self) -> np.ndarray:
        """Return the powers with NaN replaced by the nominal power."""
        return np.where(np.isfinite(self.power), self.power, self.nominal_power)


def power_npz_path(directory: PathLike, layer: int) -> Path:
    """Path of the power file of ``layer``: ``<directory>/power_<layer>.npz``."""
    return Path(directory) / f'power_{int(layer)}.npz'


def save_power_npz(path: PathLike, power: np.ndarray, layer: int,
                   grid: Optional[VoxelGrid], nominal_power: float, min_power: float,
                   max_power: float, reference: Optional[float] = None,
                   gamma: Optional[float] = None, law: str = 'p',
                   scales: Optional[Tuple[float, float]] = None) -> Path:
    """Save the power table used for ``layer`` atomically (temp, fsync, os.replace).

    Parameters
    ----------
    path : str or Path
        File to write (conventionally :func:`power_npz_path`).
    power : array_like
        Powers [W], row-major ``ny * nx`` (or ``(ny, nx)``), NaN = nominal.
    layer : int
        Layer the table is for.
    grid : VoxelGrid or None
        Its grid; None writes ``nx = ny = 0``.
    nominal_power, min_power, max_power : float
        [W].
    reference : float, optional
        y_d in use; None or NaN before it is known.
    gamma : float, optional
        Learning gain of the update that made the table; None or NaN if unknown.
    law : str
        The learning law that made the table.
    scales : (float, float), optional
        ``(k_own, k_carried)`` of the model law [px/W, px/K].

    Returns
    -------
    Path
        The written file.
    """
    power = np.asarray(power, dtype=np.float64).ravel()
    if grid is not None and power.size != grid.num_voxels:
        raise ValueError(f'power has {power.size} voxels, the grid has {grid.num_voxels}')
    ref = math.nan if reference is None else float(reference)
    arrays = {
        'layer': np.int64(layer),
        'power': power,
        'nominal_power': np.float64(nominal_power),
        'min_power': np.float64(min_power),
        'max_power': np.float64(max_power),
        'reference': np.float64(ref),
        'gamma': np.float64(math.nan if gamma is None else float(gamma)),
        'law': np.array(str(law)),
        'k_own': np.float64(math.nan if scales is None or scales[0] is None else scales[0]),
        'k_carried': np.float64(math.nan if scales is None or scales[1] is None
                                else scales[1]),
        'origin_x': np.float64(grid.origin_x if grid else 0.0),
        'origin_y': np.float64(grid.origin_y if grid else 0.0),
        'voxel_size': np.float64(grid.voxel_size if grid else 0.0),
        'nx': np.int64(grid.nx if grid else 0),
        'ny': np.int64(grid.ny if grid else 0),
    }
    return atomic_save_npz(path, **arrays)


def load_power_npz(path: PathLike) -> PowerFile:
    """Load a file written by :func:`save_power_npz`."""
    with np.load(path, allow_pickle=False) as z:
        nx, ny = int(z['nx']), int(z['ny'])
        grid = (VoxelGrid(float(z['origin_x']), float(z['origin_y']), float(z['voxel_size']),
                          nx, ny) if nx > 0 and ny > 0 else None)
        return PowerFile(layer=int(z['layer']),
                         power=np.asarray(z['power'], dtype=np.float64).ravel(),
                         nominal_power=float(z['nominal_power']),
                         min_power=float(z['min_power']), max_power=float(z['max_power']),
                         reference=float(z['reference']), grid=grid,
                         gamma=float(z['gamma']) if 'gamma' in z.files else math.nan,
                         law=str(z['law']) if 'law' in z.files else 'p',
                         k_own=float(z['k_own']) if 'k_own' in z.files else math.nan,
                         k_carried=(float(z['k_carried']) if 'k_carried' in z.files
                                    else math.nan))


def list_power_npz(directory: PathLike) -> List[Tuple[int, Path]]:
    """List ``(layer, path)`` of the ``power_<l>.npz`` files in ``directory``, by layer."""
    out = []
    for p in Path(directory).glob('power_*.npz'):
        stem = p.stem[len('power_'):]
        if stem.isdigit():
            out.append((int(stem), p))
    return sorted(out)


@dataclass
class RunData:
    """Maps, power tables and configuration of a run directory, loaded once.

    Attributes
    ----------
    run_dir : Path
    config : pbf_core.run_config.RunConfig
        Its ``params.yaml``.
    grid : VoxelGrid
    layers : list of int
        Layers with a map file, ascending.
    maps : dict of int to LayerResult
    powers : dict of int to PowerFile
        Power files (any layer, with or without a map).
    nominal_power : float or None
        [W], of the power files, else of the configuration.
    control_start : int or None
        First closed-loop layer (None for an open-loop run).
    part : pbf_core.geometry.Part or None
        The run's part (for the corner region's far side), None when it cannot be made.
    """

    run_dir: Path
    config: RunConfig
    grid: VoxelGrid
    layers: List[int]
    maps: Dict[int, Any]
    powers: Dict[int, PowerFile]
    nominal_power: Optional[float]
    control_start: Optional[int]
    part: Any = None

    @property
    def shape(self) -> Tuple[int, int]:
        """``(ny, nx)`` of the grid."""
        return (int(self.grid.ny), int(self.grid.nx))

    def part_mask(self, layer: int) -> np.ndarray:
        """Part mask ``(ny, nx)`` of ``layer`` (``counts > 0``)."""
        return (np.asarray(self.maps[layer].counts).reshape(self.shape) > 0)

    def power_of_layer(self, layer: int) -> np.ndarray:
        """Power table used for ``layer`` [W] ``(ny * nx,)``, nominal where NaN or no file."""
        pf = self.powers.get(layer)
        n = self.grid.num_voxels
        if pf is not None and pf.power.size == n:
            return pf.filled()
        nominal = self.nominal_power if self.nominal_power is not None else math.nan
        return np.full(n, nominal)

    def angle(self, layer: int) -> float:
        """Hatch direction of ``layer`` [deg] (:meth:`RunConfig.hatch_angle`)."""
        return self.config.hatch_angle(layer, self.part)

    @property
    def corner_width(self) -> float:
        """Width of the corner region [voxels] (:func:`pbf_core.regions.corner_width`)."""
        return regions.corner_width(self.config.hatch_spacing, self.grid.voxel_size)

    def far_side(self, layer: int) -> Optional[float]:
        """Far side of ``layer``'s section [voxels] (:func:`pbf_core.regions.layer_far_side`)."""
        return regions.layer_far_side(self.part, layer, self.angle(layer), self.grid)


def load_run(run_dir: PathLike) -> RunData:
    """Load the maps, power tables and configuration of a run directory.

    Raises
    ------
    FileNotFoundError
        If ``run_dir`` does not exist.
    ValueError
        If it holds no ``layers/layer_<l>.npz``, no voxel grid in them or in the power
        files, or no valid ``params.yaml`` (:class:`pbf_core.run_config.RunConfigError`).
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f'run directory {run_dir} does not exist')
    layer_dir = run_dir / 'layers'
    files = list_layer_npz(layer_dir) if layer_dir.is_dir() else []
    if not files:
        raise ValueError(f'no layer maps (layers/layer_<l>.npz) in {run_dir}')
    config = read_run_config(run_dir)
    maps = {layer: load_layer_npz(p) for layer, p in files}
    powers = {layer: load_power_npz(p) for layer, p in list_power_npz(layer_dir)}
    grid = next((m.grid for m in maps.values() if m.grid is not None), None)
    if grid is None:
        grid = next((p.grid for p in powers.values() if p.grid is not None), None)
    if grid is None:
        raise ValueError(f'no voxel grid in the layer or power files of {run_dir}')
    for layer, m in maps.items():
        if np.asarray(m.y_s).size != grid.num_voxels:
            raise ValueError(f'layer {layer} map has {np.asarray(m.y_s).size} voxels, '
                             f'the grid has {grid.num_voxels}')
    nominal = next((p.nominal_power for p in powers.values()), config.nominal_power)
    return RunData(run_dir=run_dir, config=config, grid=grid, layers=sorted(maps),
                   maps=maps, powers=powers, nominal_power=nominal,
                   control_start=config.first_controlled_layer, part=config.make_part())
