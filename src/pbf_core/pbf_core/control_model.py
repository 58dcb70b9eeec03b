"""Control model of one layer: own power and carried heat, as operators on voxel powers.

A melt-pool measure ``y_t(k)`` (frame ``k`` at ``p(k+1)``) owes its size to the power the
laser runs there and to the heat that earlier tracks left at the spot (DESIGN section 10).
Averaged within voxels (``Q``) and with the job's powers held per voxel (``P``, the forward
look-up), the layer's map is modelled as::

    y_s = c + k_own * O u_s + k_carried * B u_s        (O = Q P, B = Q D_c P)

* ``O`` [dimensionless] maps the voxel powers to the mean power of each voxel's frames; with
  the forward look-up it is the identity on the measured voxels.
* ``B`` [K/W] is the heat carried to each voxel's frames from the deposits of earlier tracks
  (``D_c[k, m]``: the rise at ``p(k+1)`` at its instant from interval ``m``'s deposit, for
  deposits not on frame ``k``'s own track), built from the plant-like thermal window
  (:mod:`pbf_core.plant`: graded 1 mm window, powder excluded, the job's scanner delays) in
  two parts: its carried heat at uniform power, simulated with the compiled engine
  (:func:`pbf_core.plant.carried_heat`, exact for the window, edges and plate included),
  gives each row's sum ``b1 = B 1``; the model's interior impulse response between every
  pair of frame and earlier deposit within ``radius`` and ``horizon`` gives how each row is
  shared among the voxels (the row is scaled to its simulated sum).
* ``c``, ``k_own`` [px/W] and ``k_carried`` [px/K] are not in the model: a law learns them
  from the measured maps (:mod:`pbf_core.model_law`).

The model depends only on the path (positions, timing, tracks), the part's window and the
model settings, never on the powers; :func:`layer_model` caches it by their hash, so layers
with the same path (the prism's) share one.

Units: mm, s, W, K, px.
"""

from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, replace
import hashlib
import math
import threading
import time
from typing import Dict, Optional

import numba as nb
import numpy as np
import scipy.sparse as sp

from . import jobfile, plant
from .geometry import Part
from .grid import VoxelGrid
from .operators import average_operator, lookup_operator
from .scanpath import sample_sets_from_voxels
from .thermal import Material, STEEL

__all__ = ['REACH_FLOOR', 'LayerControlModel', 'ModelConfig', 'PlannedModels',
           'SampleResponse', 'compile_kernels', 'impulse_response', 'layer_model',
           'model_cache_clear', 'sample_response']


@dataclass(frozen=True)
class ModelConfig:
    """Physics of the control model (its own guesses; the plant's may differ).

    Attributes
    ----------
    conductivity : float
        Thermal conductivity [W/(m K)] (default the paper's steel, 33.5).
    diffusivity : float
        Thermal diffusivity [m^2/s * 1e6, i.e. mm^2/s] (default 6.0).
    absorptivity : float
        Absorbed fraction of the laser power, in (0, 1] (default 0.35).
    mesh_size : float
        Lateral element [mm] of the window (default 0.2, the plant's).
    window_layers : int
        Depth of the window in layers (default 25, 1 mm of 40 um layers).
    radius : float
        Reach [mm] of the pair kernel that shares a row of ``B`` among voxels.
    horizon : float
        Time [s] over which the pair kernel follows a deposit.
    """

    conductivity: float = STEEL.conductivity * 1000.0
    diffusivity: float = STEEL.diffusivity
    absorptivity: float = 0.35
    mesh_size: float = 0.2
    window_layers: int = 25
    radius: float = 2.0
    horizon: float = 0.15

    def __post_init__(self) -> None:
        for name in ('conductivity', 'diffusivity', 'mesh_size', 'radius', 'horizon'):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f'{name} must be a finite number > 0, got {v!r}')
        if not (isinstance(self.absorptivity, (int, float)) and 0 < self.absorptivity <= 1):
            raise ValueError(f'absorptivity must be in (0, 1], got {self.absorptivity!r}')
        if int(self.window_layers) != self.window_layers or self.window_layers < 1:
            raise ValueError(f'window_layers must be a positive int, got {self.window_layers!r}')

    def plant_config(self, sample_rate: float, sampling: str = 'carry') -> plant.PlantConfig:
        """Return the thermal settings of the model as a :class:`pbf_core.plant.PlantConfig`."""
        material = Material('control model', self.conductivity / 1000.0, self.diffusivity,
                            'pbf_core.control_model.ModelConfig')
        return plant.PlantConfig(mesh_size=self.mesh_size, window_layers=self.window_layers,
                                 material=material, absorptivity=self.absorptivity,
                                 sample_rate=float(sample_rate), sampling=sampling)


@dataclass(frozen=True)
class LayerControlModel:
    """The operators of one layer (see the module docstring).

    Attributes
    ----------
    layer : int
        Layer the path is of.
    grid : VoxelGrid
        The build's voxel grid.
    path_hash : str
        SHA-256 of what the model depends on (the cache key).
    track_hash : str
        SHA-256 of the path alone (positions, tracks, timing): equal for two layers that
        scan the same path, whatever lies under it.
    counts : numpy.ndarray of int64
        Frames per voxel (``> 0``: the voxels the layer measures).
    own : scipy.sparse.csr_matrix
        ``O = Q P``, ``(num_voxels, num_voxels)``.
    carried : numpy.ndarray
        ``B`` [K/W], ``(num_voxels, num_voxels)``.
    carried_unit : numpy.ndarray
        ``b1 = B 1`` [K/W], the carried heat per watt at uniform power.
    build_time : float
        Seconds the build took (0 for a model from the cache).
    """

    layer: int
    grid: VoxelGrid
    path_hash: str
    track_hash: str
    counts: np.ndarray
    own: sp.csr_matrix
    carried: np.ndarray
    carried_unit: np.ndarray
    build_time: float

    @property
    def measured(self) -> np.ndarray:
        """Voxels the layer's frames fall in (bool)."""
        return self.counts > 0

    def predict(self, power: np.ndarray, offset: float, k_own: float,
                k_carried: float) -> np.ndarray:
        """Return ``c + k_own O u + k_carried B u`` [px] (NaN where nothing is measured)."""
        u = np.asarray(power, dtype=float)
        y = offset + k_own * (self.own @ u) + k_carried * (self.carried @ u)
        return np.where(self.measured, y, np.nan)


_CACHE_LOCK = threading.Lock()
_IMPULSES: 'OrderedDict[tuple, np.ndarray]' = OrderedDict()
_MODELS: 'OrderedDict[str, LayerControlModel]' = OrderedDict()
CACHE_SIZE = 128
"""Models kept in memory (a 100-layer build with every layer's own path fits)."""


def model_cache_clear(impulses: bool = True) -> None:
    """Forget the cached models and (``impulses``) the impulse responses."""
    with _CACHE_LOCK:
        if impulses:
            _IMPULSES.clear()
        _MODELS.clear()


def impulse_response(config: plant.PlantConfig, layer_thickness: float, lags: int,
                     reach: int) -> np.ndarray:
    """Top-surface rise [K] of an all-solid window after 1 W held for one period.

    The deposit goes into the top element at the centre of a window ``4 reach + 1``
    elements wide (far enough that its sides do not matter within ``reach``); entry
    ``[n, j, i]`` is the rise at lag ``n + 1`` periods at the element ``(i - reach,
    j - reach)`` from it. Cached per settings.
    """
    key = (config.mesh_size, config.window_layers, config.cells, config.material,
           config.absorptivity, config.sample_rate, float(layer_thickness), int(lags),
           int(reach))
    with _CACHE_LOCK:
        got = _IMPULSES.get(key)
    if got is not None:
        return got
    from .thermal import ThermalModel
    from . import plant_engine
    side = 4 * reach + 1
    cells = config.cells
    thickness = None if all(c == 1 for c in cells) else (
        np.asarray(cells[::-1], float) * layer_thickness)
    model = ThermalModel((side, side, len(cells)),
                         (config.mesh_size, config.mesh_size, layer_thickness),
                         1.0 / config.sample_rate, material=config.material,
                         mask=np.ones((side, side), bool), powder_mode='excluded',
                         absorptivity=config.absorptivity, thickness=thickness)
    rates, kf, limits = plant._engine_rates(model)
    x = np.zeros((len(cells) + 2) * (side + 2) ** 2, np.float32)
    centre = model.top_indices[2 * reach + 2 * reach * side]
    at = plant._padded_index(model, np.array([centre])).astype(np.int64)
    val = np.array([model.absorptivity * model.inv_capacity[centre]], np.float32)
    out = plant_engine.impulse_top(x, rates, (len(cells), side, side), kf, limits, model.dt,
                                   at, val, int(lags), 2 * reach, int(reach))
    out.flags.writeable = False
    with _CACHE_LOCK:
        _IMPULSES[key] = out
        while len(_IMPULSES) > 8:
            _IMPULSES.popitem(last=False)
    return out


@nb.njit(cache=True, nogil=True)
def _deposit_rise(g, spacing, px, py, tau, sub_pos, sub_track, m, skip_track, r2):
    """Rise [K/W] at ``(px, py)``, ``tau`` periods after interval ``m``'s deposit began.

    The mean over the deposit's sub-positions of the impulse response ``g``, bilinear in
    space and linear in the lag; sub-positions on track ``skip_track`` (none: -1), farther
    than ``sqrt(r2)`` or outside ``g``'s square are left out.
    """
    n_lags = g.shape[0]
    reach = (g.shape[1] - 1) // 2
    m_sub = sub_pos.shape[1]
    lag = max(tau - 1.0, 0.0)
    l0 = int(lag)
    f = lag - l0
    l1 = min(l0 + 1, n_lags - 1)
    acc = 0.0
    for s in range(m_sub):
        if sub_track[m, s] == skip_track:
            continue
        dx = px - sub_pos[m, s, 0]
        dy = py - sub_pos[m, s, 1]
        if dx * dx + dy * dy > r2:
            continue
        # bilinear between the element centres around the offset
        fx = dx / spacing + reach
        fy = dy / spacing + reach
        ix = int(math.floor(fx))
        iy = int(math.floor(fy))
        if ix < 0 or iy < 0 or ix >= 2 * reach or iy >= 2 * reach:
            continue
        tx = fx - ix
        ty = fy - iy
        v0 = ((1 - tx) * (1 - ty) * g[l0, iy, ix] + tx * (1 - ty) * g[l0, iy, ix + 1]
              + (1 - tx) * ty * g[l0, iy + 1, ix] + tx * ty * g[l0, iy + 1, ix + 1])
        v1 = ((1 - tx) * (1 - ty) * g[l1, iy, ix] + tx * (1 - ty) * g[l1, iy, ix + 1]
              + (1 - tx) * ty * g[l1, iy + 1, ix] + tx * ty * g[l1, iy + 1, ix + 1])
        acc += (1 - f) * v0 + f * v1
    return acc / m_sub


@nb.njit(cache=True, nogil=True)
def _first_deposit(frame_time, start_time, k, dt, n_lags):
    """Earliest interval whose deposit began at most ``n_lags`` periods before frame ``k``.

    ``k + 1`` (none) when even interval ``k``'s began earlier.
    """
    if (frame_time[k] - start_time[k]) / dt > n_lags:
        return k + 1
    m = k
    while m > 0 and (frame_time[k] - start_time[m - 1]) / dt <= n_lags:
        m -= 1
    return m


@nb.njit(cache=True, nogil=True)
def _pair_kernel(g, spacing, frame_pos, frame_time, frame_track, frame_voxel, sub_pos,
                 sub_track, start_time, dt, power_voxel, inv_count, radius, out):
    """Add ``D_c[k, m] / |S_i|`` of every frame and earlier deposit into ``out[i, j]``.

    ``D_c`` leaves out the deposits on frame ``k``'s own track.
    """
    r2 = radius * radius
    for k in range(frame_pos.shape[0]):
        i = frame_voxel[k]
        if i < 0:
            continue
        for m in range(k, _first_deposit(frame_time, start_time, k, dt, g.shape[0]) - 1, -1):
            j = power_voxel[m]
            if j >= 0:
                out[i, j] += inv_count[i] * _deposit_rise(
                    g, spacing, frame_pos[k, 0], frame_pos[k, 1],
                    (frame_time[k] - start_time[m]) / dt, sub_pos, sub_track, m,
                    frame_track[k], r2)


@nb.njit(cache=True, nogil=True)
def _sample_kernel(g, spacing, frame_pos, frame_time, sub_pos, sub_track, start_time, dt,
                   radius, floor):
    """``D_L`` of the frames as CSR ``(indptr, indices, data)``: the pairs within reach.

    ``D_L[k, m]`` is the rise at frame ``k``'s spot and instant from interval ``m``'s
    deposit, ``m <= k``, the frame's own track included; kept when positive and at least
    ``floor`` times the frame's own deposit's ``D_L[k, k]``. Columns ascend within a row.
    """
    r2 = radius * radius
    n = frame_pos.shape[0]
    indptr = np.zeros(n + 1, np.int64)
    cap = max(1024, n * 16)
    cols = np.empty(cap, np.int64)
    vals = np.empty(cap, np.float64)
    row_c = np.empty(g.shape[0] + 2, np.int64)
    row_v = np.empty(g.shape[0] + 2, np.float64)
    at = 0
    for k in range(n):
        got = 0
        least = 0.0
        for m in range(k, _first_deposit(frame_time, start_time, k, dt, g.shape[0]) - 1, -1):
            v = _deposit_rise(g, spacing, frame_pos[k, 0], frame_pos[k, 1],
                              (frame_time[k] - start_time[m]) / dt, sub_pos, sub_track, m,
                              -1, r2)
            if m == k:
                least = floor * v
            if v > 0.0 and v >= least:
                row_c[got] = m
                row_v[got] = v
                got += 1
        if at + got > cap:
            cap = max(2 * cap, at + got)
            grown_c = np.empty(cap, np.int64)
            grown_v = np.empty(cap, np.float64)
            grown_c[:at] = cols[:at]
            grown_v[:at] = vals[:at]
            cols = grown_c
            vals = grown_v
        for q in range(got):                  # ascending columns
            cols[at + q] = row_c[got - 1 - q]
            vals[at + q] = row_v[got - 1 - q]
        at += got
        indptr[k + 1] = at
    return indptr, cols[:at].copy(), vals[:at].copy()


def _track_hash(inp: plant.LayerInputs) -> str:
    h = hashlib.sha256()
    for arr in (inp.positions, inp.idle, inp.track):
        h.update(np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()


def _path_hash(inp: plant.LayerInputs, mask: np.ndarray, grid: VoxelGrid,
               config: plant.PlantConfig, model_config: ModelConfig, layer_thickness: float,
               origin) -> str:
    h = hashlib.sha256()
    for arr in (inp.positions, inp.idle, inp.track, inp.sub_positions, inp.sub_track, mask):
        h.update(np.ascontiguousarray(arr).tobytes())
    h.update(repr((inp.velocity, grid.to_dict(), config.sample_rate, config.sampling,
                   model_config, layer_thickness, tuple(origin))).encode())
    return h.hexdigest()


def _pair_inputs(inp: plant.LayerInputs, pc: plant.PlantConfig, layer_thickness: float,
                 radius: float, horizon: float):
    """``(g, end, start, dt)`` of the pair kernels: impulse response and interval timing.

    ``end[k]`` is frame ``k``'s instant, ``start[k]`` when interval ``k`` begins [s].
    """
    dt = 1.0 / pc.sample_rate
    lags = max(2, int(math.ceil(horizon / dt)))
    reach = max(2, int(math.ceil(radius / pc.mesh_size)) + 1)
    g = impulse_response(pc, layer_thickness, lags, reach)
    end = np.cumsum(dt + np.asarray(inp.idle, float))
    start = np.concatenate([[0.0], end[:-1]])
    return g, end, start, dt


def layer_model(part: Part, layer: int, job: jobfile.ScanJob, grid: VoxelGrid,
                sample_rate: float, sampling: str = 'carry',
                config: Optional[ModelConfig] = None) -> LayerControlModel:
    """Build (or take from the cache) the control model of a layer's planned job.

    Parameters
    ----------
    part : pbf_core.geometry.Part
        The part (its sections make the window's solid mask).
    layer : int
        Layer index of the job.
    job : pbf_core.jobfile.ScanJob
        The layer's job as the bridge plans it (its path and scanner delays; the powers do
        not matter).
    grid : VoxelGrid
        The build's voxel grid.
    sample_rate : float
        Camera rate [Hz].
    sampling : {'carry', 'restart'}
        Camera clock over jumps.
    config : ModelConfig, optional
        The model's physics.

    Returns
    -------
    LayerControlModel
    """
    t0 = time.perf_counter()
    config = config if config is not None else ModelConfig()
    pc = config.plant_config(sample_rate, sampling)
    state = replace(plant.new_build(part, pc), layer=int(layer))
    inp = plant.layer_inputs(job, pc)
    n_t = inp.num_samples
    mask = plant.window_mask(part, int(layer), state.origin, state.shape, pc.mesh_size,
                             pc.cells)
    key = _path_hash(inp, mask, grid, pc, config, part.layer_thickness, state.origin)
    with _CACHE_LOCK:
        got = _MODELS.get(key)
        if got is not None:
            _MODELS.move_to_end(key)
    if got is not None:
        return replace(got, layer=int(layer), build_time=0.0)
    n = grid.num_voxels
    voxel = grid.voxel_of(inp.positions)
    if n_t == 0:
        empty = np.zeros(n, np.int64)
        return _remember(key, LayerControlModel(int(layer), grid, key, _track_hash(inp), empty,
                                                sp.csr_matrix((n, n)), np.zeros((n, n)),
                                                np.zeros(n), time.perf_counter() - t0))
    sets = sample_sets_from_voxels(voxel, n)
    q = average_operator(sets, n_t)
    p = lookup_operator(sets, n_t, 'forward')
    counts = np.asarray(q.getnnz(axis=1)).ravel().astype(np.int64)
    own = sp.csr_matrix(q @ p)
    # row sums: the window's carried heat at 1 W everywhere (edges, plate, delays)
    b1 = q @ plant.carried_heat(job, state, pc).background
    # how each row is shared: the interior impulse response between frames and deposits
    g, end, start, dt = _pair_inputs(inp, pc, part.layer_thickness, config.radius,
                                     config.horizon)
    power_voxel = np.full(n_t, -1, np.int64)
    rows, cols = p.nonzero()
    power_voxel[rows] = cols
    inv = np.where(counts > 0, 1.0 / np.maximum(counts, 1), 0.0)
    w = np.zeros((n, n))
    _pair_kernel(g, pc.mesh_size, inp.positions[1:], end, inp.track[1:].astype(np.int64),
                 voxel[1:].astype(np.int64), inp.sub_positions, inp.sub_track.astype(np.int64),
                 start, dt, power_voxel, inv, config.radius, w)
    rs = w.sum(axis=1)
    scale = np.where(rs > 0, b1 / np.where(rs > 0, rs, 1.0), 0.0)
    carried = w * scale[:, None]
    lone = (rs <= 0) & (b1 > 0)                 # heat from beyond the reach only: its own
    carried[lone, lone] = b1[lone]
    return _remember(key, LayerControlModel(int(layer), grid, key, _track_hash(inp), counts,
                                            own, carried, np.asarray(b1),
                                            time.perf_counter() - t0))


def _remember(key: str, model: LayerControlModel) -> LayerControlModel:
    with _CACHE_LOCK:
        _MODELS[key] = model
        while len(_MODELS) > CACHE_SIZE:
            _MODELS.popitem(last=False)
    return model


REACH_FLOOR = 1e-6
"""Relative floor of the sample-level ``D_L``: what it leaves out is ~3e-7 of its sum."""


@dataclass(frozen=True)
class SampleResponse:
    """The control model's sample-level ``D_L`` of one layer's planned job.

    ``d_l[r, c]`` [K/W] is the rise at frame ``r``'s spot ``p(r + 1)`` at its instant from
    interval ``c``'s deposit (1 W held over its mark time at the deposit's sub-positions),
    ``c <= r``, the frame's own track included: the model's interior impulse response
    (all-solid window) between the pair, as :func:`layer_model` shares the rows of ``B``.
    The model reaches the pairs within ``radius`` and ``horizon`` whose rise is at least
    ``floor`` times the frame's own deposit's ``d_l[r, r]`` (below it, the explicit scheme's
    front and float32's underflow, down to 1e-16 of it); only those are stored, all
    positive, so the zeros of ``d_l`` are the pairs beyond the reach.

    Attributes
    ----------
    layer : int
        Layer the path is of.
    positions : numpy.ndarray
        ``p(0..N_t)`` [mm].
    voxels : numpy.ndarray of int64
        Voxel of each position (-1 off the grid).
    d_l : scipy.sparse.csr_matrix
        ``(N_t, N_t)``, lower triangular.
    radius, horizon, floor : float
        The reach [mm], [s] and the relative floor.
    build_time : float
        Seconds the build took.
    """

    layer: int
    positions: np.ndarray
    voxels: np.ndarray
    d_l: sp.csr_matrix
    radius: float
    horizon: float
    floor: float
    build_time: float

    @property
    def nbytes(self) -> int:
        """Bytes of ``d_l`` (data, indices, row pointers)."""
        return int(self.d_l.data.nbytes + self.d_l.indices.nbytes + self.d_l.indptr.nbytes)


def sample_response(part: Part, layer: int, job: jobfile.ScanJob, grid: VoxelGrid,
                    sample_rate: float, sampling: str = 'carry',
                    config: Optional[ModelConfig] = None, radius: Optional[float] = None,
                    horizon: Optional[float] = None, floor: float = REACH_FLOOR
                    ) -> SampleResponse:
    """Build the sample-level ``D_L`` of a layer's planned job (see :class:`SampleResponse`).

    Parameters
    ----------
    part, layer, job, grid, sample_rate, sampling, config
        As for :func:`layer_model`.
    radius, horizon : float, optional
        Reach [mm] and [s] of the pairs (default the config's).
    floor : float
        Pairs whose rise is below ``floor`` times the frame's own deposit's are beyond the
        reach too (default :data:`REACH_FLOOR`).

    Returns
    -------
    SampleResponse
    """
    t0 = time.perf_counter()
    config = config if config is not None else ModelConfig()
    config = replace(config, radius=config.radius if radius is None else radius,
                     horizon=config.horizon if horizon is None else horizon)
    pc = config.plant_config(sample_rate, sampling)
    inp = plant.layer_inputs(job, pc)
    n_t = inp.num_samples
    g, end, start, dt = _pair_inputs(inp, pc, part.layer_thickness, config.radius,
                                     config.horizon)
    if not (isinstance(floor, (int, float)) and 0 <= floor < 1):
        raise ValueError(f'floor must be a number in [0, 1), got {floor!r}')
    indptr, cols, vals = _sample_kernel(g, pc.mesh_size, inp.positions[1:], end,
                                        inp.sub_positions, inp.sub_track.astype(np.int64),
                                        start, dt, config.radius, float(floor))
    index = np.int32 if cols.size < 2 ** 31 else np.int64
    d_l = sp.csr_matrix((vals, cols.astype(index), indptr.astype(index)), shape=(n_t, n_t))
    return SampleResponse(int(layer), inp.positions, grid.voxel_of(inp.positions),
                          d_l, config.radius, config.horizon, float(floor),
                          time.perf_counter() - t0)


def compile_kernels() -> float:
    """Compile the model's kernels (numba, cached on disk) on a prism layer; seconds.

    The pair and sample kernels, the impulse response's engine and the adjacent-ratio test
    of :mod:`pbf_core.controllability`. ``make setup`` runs it once after the build, with the
    plant's :func:`pbf_core.plant.compile_engine`, so that no node, ``pbf analyze`` or test
    pays the compile time (~10 s CPU on first use).
    """
    from . import controllability
    from .geometry import prism
    from .scanpath import part_grid, ScanParams
    t0 = time.perf_counter()
    part = prism()
    scan = ScanParams()
    grid = part_grid(part, scan.voxel_size, scan.grid_margin)
    planned = PlannedModels(part, scan, grid)
    job = planned.job(0)
    layer_model(part, 0, job, grid, scan.sample_rate)
    resp = sample_response(part, 0, job, grid, scan.sample_rate)
    controllability.adjacent_ratio(resp.d_l, beyond_reach='skip')
    return time.perf_counter() - t0


class PlannedModels:
    """The control models of a build's planned layers, as the scanner bridge plans them.

    ``models(l)`` plans layer ``l`` (:func:`pbf_core.scanpath.plan_layer`), writes its job
    with the bridge's options at nominal power (:func:`pbf_core.jobfile.build_job`: the
    path and the scanner delays) and returns :func:`layer_model` of it, or None for a
    layer the part does not have.

    Parameters
    ----------
    part : pbf_core.geometry.Part
        The part.
    scan : pbf_core.scanpath.ScanParams
        The bridge's scan parameters (its ``sample_rate`` and ``sampling`` are the camera's).
    grid : VoxelGrid
        The build's grid.
    job_options : mapping
        The bridge's :func:`pbf_core.jobfile.build_job` options (delays, look-up, powers).
    config : ModelConfig, optional
        The model's physics.
    """

    def __init__(self, part: Part, scan, grid: VoxelGrid, job_options=None,
                 config: Optional[ModelConfig] = None) -> None:
        self.part = part
        self.scan = scan
        self.grid = grid
        self.job_options = dict(job_options or {})
        self.config = config if config is not None else ModelConfig()
        self._pool: Optional[ThreadPoolExecutor] = None
        self._pending: Dict[int, Future] = {}
        self._lock = threading.Lock()

    def prefetch(self, layer: int) -> None:
        """Build the model of ``layer`` in a background thread, for a later ``models(layer)``.

        The compiled parts of the build release the GIL, so it overlaps the caller's work.
        """
        with self._lock:
            if layer in self._pending or not 0 <= int(layer) < self.part.num_layers:
                return
            if self._pool is None:
                self._pool = ThreadPoolExecutor(1, thread_name_prefix='control-model')
            self._pending[int(layer)] = self._pool.submit(self._build, int(layer))

    def close(self) -> None:
        """Drop the builds not started and wait for the running one."""
        with self._lock:
            pool, self._pool = self._pool, None
            self._pending.clear()
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)

    def _build(self, layer: int) -> LayerControlModel:
        return layer_model(self.part, layer, self.job(layer), self.grid,
                           self.scan.sample_rate, self.scan.sampling, self.config)

    def job(self, layer: int) -> jobfile.ScanJob:
        """Return the planned job of ``layer`` at nominal power."""
        from .scanpath import plan_layer
        plan = plan_layer(self.part, int(layer), self.scan, self.grid)
        nominal = float(self.job_options.get('nominal_power', 250.0))
        return jobfile.build_job(plan, np.full(self.grid.num_voxels, nominal),
                                 **self.job_options)

    def __call__(self, layer: int) -> Optional[LayerControlModel]:
        """Return the model of ``layer`` (None outside the part); waits for a prefetch."""
        if not 0 <= int(layer) < self.part.num_layers:
            return None
        with self._lock:
            pending = self._pending.pop(int(layer), None)
        if pending is not None:
            return pending.result()
        return self._build(int(layer))
