"""Simulated PBF plant: runs one layer's SCAN job on the core thermal model, renders frames.

What one layer does (:func:`simulate_layer`)
--------------------------------------------
1. The job (:class:`pbf_core.jobfile.ScanJob`) is sampled at the camera rate with the
   project's convention (:func:`pbf_core.jobfile.job_samples`): positions ``p(0..N_t)``
   along the marks, inputs ``u_t(0..N_t - 1)`` (the power of the mark the laser runs over
   just after ``p(n)``). The laser follows the marks at their velocity; between two
   polylines it is off for the jumps (at their own velocity) plus the scanner delays the
   job's velocity profiles carry (:func:`laser_off_gaps`: mark, jump and laser delays, the
   RTC timing), the *idle time* between the two camera instants around them.
2. At every camera period the thermal state of the layer's window advances by the core
   model, :meth:`pbf_core.thermal.ThermalModel.step`, ``x(k+1) = A x(k) + B h(k) u_t(k)``
   with the model's own laser mask ``h(k)`` at ``p(k)`` (``'point'`` by default, the
   paper's), followed, when a jump lies in the interval, by laser-off cooling for exactly
   the idle time (:meth:`pbf_core.thermal.ThermalModel.cool`, sub-steps of
   ``idle / ceil(idle / h_max)``). With no jumps the state is exactly the core model's
   simulation of the same input.
3. Frame ``k`` (``y_t(k+1)``) is rendered at ``p(k+1)`` by :class:`pbf_core.render.FrameRenderer`
   from the background field: the top-layer temperature at ``p(k+1)`` (bilinear over the
   solid elements around it) and its gradient, plus the sub-mesh Rosenthal source of the
   power ``u_t(k)`` along the scan direction.
4. Between layers (:func:`recoat`): the window shifts down one layer (the bottom layer joins
   the substrate boundary), a new powder layer at ambient is added and, as in the paper's
   Assumption 2, the whole window restarts at ambient (``recoat_time=None``, default). With a
   finite ``recoat_time`` the shifted state cools for that long (backward Euler) instead.

The window
----------
The thermal window covers the part's footprint over all layers plus ``margin``; elements are
``mesh_size`` wide; in z it covers ``window_layers`` layers (default 25, 1 mm) as graded cells
(``z_cells='graded'``, :func:`graded_cells`: a single-layer top cell, the layer being
scanned, over cells of 2, 3, 5, 8, 6 layers; ``'uniform'`` keeps one layer per cell). A cell
is solid where the part's section of the layer at (or just below) its centre contains the
element's centre (the build plate, solid, below layer 0); powder is removed
(``powder_mode='excluded'``: adiabatic part edges).

Background and current track
----------------------------
The renderer gets the heat of every earlier track, ``x_bg = x - x_trk``, since its Rosenthal
source holds the current track's own heat (a track ends at a jump or a turn of more than 10
degrees); ``LayerResult.state`` and ``spot_temperature`` are the full ``x``.

Two engines (``PlantConfig.engine``). ``'reference'`` steps ``x_bg`` and ``x_trk`` over the
whole window with the core model, two model steps per frame. ``'fast'`` (default,
:mod:`pbf_core.plant_engine`, compiled with numba) steps ``x`` once and ``x_trk`` only on
the fast cells of a band of rows around the spot, takes the reference's sub-steps in the
thin top cells and the cell under them and one step a period in the cells below (conserving
heat), and renders with the same float32 chain and noise draws: about ten times faster,
with backgrounds within ~1 K and per-layer region means within 1 % of the reference
(``test_plant_engine.py``). :func:`carried_heat` runs the fast engine's heat alone.

Power dependence: ``PlantConfig.absorptivity`` enters the mesh and the melt-pool source
alike; ``absorptivity_curve`` (``'P:eta,...'``, :func:`parse_absorptivity_curve`) makes it a
function of power in front of the conduction model; :data:`PAPER_MACHINE_CURVE` is the plant
node's default. Why these choices, and the figures behind them: ``docs/design-notes.md``,
"Plant" and "Plant calibration".

Units: mm, s, W, K (rise over ambient).
"""

from collections import OrderedDict
from dataclasses import dataclass, field, replace
import math
import time
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import scipy.sparse as sp
from shapely import contains_xy

from . import jobfile
from .geometry import Part
from .render import FrameRenderer, RenderConfig
from .scanpath import mark_runs, sample_marks
from .thermal import Material, STEEL, ThermalModel

__all__ = [
    'PlantConfig', 'PlantState', 'LayerResult', 'LayerInputs', 'new_build', 'layer_inputs',
    'layer_rng', 'simulate_layer', 'recoat', 'run_layers', 'window_mask', 'graded_cells',
    'laser_off_gaps', 'short_turnarounds', 'MIN_TURNAROUND_OFF_TIME', 'NEIGHBOUR_DISTANCE',
    'Z_CELLS', 'ENGINES', 'TRACK_BOX', 'TRACK_BOX_RECENTRE',
    'check_absorptivity_curve', 'parse_absorptivity_curve', 'format_absorptivity_curve',
    'PAPER_MACHINE_CURVE', 'CarriedHeat', 'carried_heat', 'compile_engine',
]

MASK_KINDS = ('point', 'distributed', 'gaussian')
Z_CELLS = ('graded', 'uniform')
DTYPES = ('float32', 'float64')
ENGINES = ('fast', 'reference')
TRACK_BOX = 8
"""Half-width [elements] of the box on which the fast engine carries the current track's heat."""
TRACK_BOX_RECENTRE = 3
"""The box moves when the spot is more than ``TRACK_BOX - TRACK_BOX_RECENTRE`` from its centre."""
GRADING_RATIO = 1.6

#: The absorptivity curve of the simulated plant's calibration to the paper's machine, the
#: default of the plant node and of ``pbf demo`` (``PlantConfig`` itself stays the bare
#: conduction plant, ``absorptivity_curve=None``). With it the plant's interior melt-pool area
#: grows as ``A = A_250 (P / 250 W)^3``, an area elasticity ``d ln A / d ln P`` of 3 and a
#: gain of 0.48 px/W at 40 px, where the conduction physics alone gives about 1.5 and
#: 0.27 px/W. DESIGN section 9 asks for a plant with the gain of the paper's machine; the
#: paper gives no area-power curve, only the convergence of its prism experiment (gamma 0.2,
#: every region within 10 % ten layers after control starts). The elasticity of 3 is the
#: first-order estimate of what that convergence needs from the short-track region's
#: starting error on this plant, ``(1 - gamma g)^n`` (``docs/design-notes.md``, "Plant
#: calibration"). It is the fit of ``pbf plant-curve --measured`` to the points
#: ``40 (P / 250)^3`` at 150-350 W (``tests/test_demo_acceptance.py`` checks that it still
#: is); a machine's measured curve replaces it the same way.
PAPER_MACHINE_CURVE: Tuple[Tuple[float, float], ...] = (
    (150.0, 0.214061), (200.0, 0.282543), (250.0, 0.35), (300.0, 0.404669),
    (350.0, 0.458415))


def check_absorptivity_curve(points) -> Tuple[Tuple[float, float], ...]:
    """Return an absorptivity curve as a tuple of ``(P, eta)`` floats, or raise ValueError.

    Parameters
    ----------
    points : sequence of (float, float)
        ``(power [W], absorptivity)`` pairs: at least two, powers finite, >= 0 and strictly
        increasing, absorptivities in (0, 1].

    Returns
    -------
    tuple of (float, float)
        The same points.
    """
    try:
        pts = tuple((float(p), float(e)) for p, e in points)
    except (TypeError, ValueError):
        raise ValueError(f'absorptivity_curve must be (power, absorptivity) pairs, '
                         f'got {points!r}') from None
    if len(pts) < 2:
        raise ValueError(f'absorptivity_curve needs at least two points, got {len(pts)}')
    powers = [p for p, _ in pts]
    if not all(math.isfinite(p) and p >= 0 for p in powers) or any(
            b <= a for a, b in zip(powers, powers[1:])):
        raise ValueError(f'absorptivity_curve powers must be finite, >= 0 W and strictly '
                         f'increasing, got {powers}')
    bad = [e for _, e in pts if not 0 < e <= 1]
    if bad:
        raise ValueError(f'absorptivity_curve absorptivities must be in (0, 1], got {bad}')
    return pts


def parse_absorptivity_curve(text: str) -> Optional[Tuple[Tuple[float, float], ...]]:
    """Read the ``P:eta,P:eta,...`` form of an absorptivity curve (a node parameter).

    Parameters
    ----------
    text : str
        For example ``'150:0.30,250:0.35,350:0.45'``; empty (or only spaces) for none.

    Returns
    -------
    tuple of (float, float) or None
        The checked curve (:func:`check_absorptivity_curve`), None for an empty text.
    """
    text = text.strip()
    if not text:
        return None
    pairs = []
    for item in text.split(','):
        power, sep, eta = item.partition(':')
        if not sep:
            raise ValueError(f"absorptivity_curve must be 'P:eta' pairs separated by commas "
                             f"(e.g. '150:0.30,250:0.35'), got {item.strip()!r} in {text!r}")
        pairs.append((power, eta))
    return check_absorptivity_curve(pairs)


def format_absorptivity_curve(points) -> str:
    """Write an absorptivity curve in the ``P:eta,...`` form (:func:`parse_absorptivity_curve`)."""
    return ','.join(f'{p:.6g}:{e:.6g}' for p, e in check_absorptivity_curve(points))


def graded_cells(layers: int, ratio: float = GRADING_RATIO) -> Tuple[int, ...]:
    """Layer counts of a graded window, top cell first: ``1, 2, 3, 5, 8, ...``.

    The top cell is a single layer (the one being scanned); each next one is ``ratio`` times
    the one above it, rounded (at least one layer more), until ``layers`` are used; a
    remainder of at least half the last cell is a cell of its own, a smaller one joins the
    last cell. 25 layers give ``(1, 2, 3, 5, 8, 6)``, 12 give ``(1, 2, 3, 6)``.

    Parameters
    ----------
    layers : int
        Layers the window covers (``window_layers``).
    ratio : float
        Growth of the cell thickness from one cell to the next.

    Returns
    -------
    tuple of int
    """
    layers = int(layers)
    if layers < 1:
        raise ValueError(f'layers must be >= 1, got {layers!r}')
    # One single-layer top cell. Prism layer 0 with the default scanner delays: edge/interior
    # 1.17 against 1.16 on the uniform window and 1.18 with two single-layer top cells (which
    # were needed, 1.46 against 1.62, only while the jobs had no delays: design notes).
    cells = [1]
    while sum(cells) < layers:
        nxt = max(int(round(cells[-1] * ratio)), cells[-1] + 1)
        rest = layers - sum(cells)
        if rest <= nxt:
            if rest * 2 >= cells[-1] or len(cells) == 1:
                cells.append(rest)
            else:
                cells[-1] += rest
            break
        cells.append(nxt)
    return tuple(cells)


@dataclass(frozen=True)
class PlantConfig:
    """Settings of the simulated plant.

    Attributes
    ----------
    mesh_size : float
        Lateral element size dx = dy [mm].
    window_layers : int
        ``L``: layers in the thermal window (each one layer thick).
    margin : float
        Lateral margin of the window around the part's footprint [mm].
    material : pbf_core.thermal.Material
        Solid material of the part (and plate).
    absorptivity : float
        Absorbed fraction of the laser power, for the thermal model and the melt-pool source
        alike (the config sets ``render.pool.absorptivity`` to it). The camera's exposure
        stays the one calibrated for 0.35 (:func:`pbf_core.render.calibrate_exposure`), so
        another value gives larger or smaller pools at the same power, as it would on a
        machine.
    absorptivity_curve : tuple of (float, float), optional
        Power-dependent absorptivity: points ``(P [W], eta)``, powers increasing, joined by
        straight lines and constant beyond the ends. The plant then runs the commanded power
        ``u`` as the power ``u eta(u) / absorptivity`` (:meth:`effective_power`), in the
        thermal model and the melt-pool source alike: a static input nonlinearity (a
        Hammerstein plant), as the rise of absorptivity with power towards keyhole mode
        gives, or as fitted to a machine's measured area-power curve
        (:func:`pbf_core.calibration.absorptivity_from_area_curve`). None (default): constant
        ``absorptivity``, the bare conduction plant; the plant node and ``pbf demo`` use
        :data:`PAPER_MACHINE_CURVE`.
    mask_kind : {'point', 'distributed', 'gaussian'}
        Laser mask of the thermal model (:meth:`ThermalModel.laser_mask`).
    mask_sigma : float
        Spot sigma [mm] for ``mask_kind='gaussian'``.
    mask_subsamples : int
        The input of a camera period is spread over the model's masks at this many points
        along the path it covers (1: the paper's single mask at ``p(k)``).
    sample_rate : float
        Camera rate [Hz] (the model's sample period is its inverse).
    sampling : {'carry', 'restart'}
        Camera clock over jumps (see :mod:`pbf_core.scanpath`).
    jump_cooling : bool
        Add the laser-off time between marks (jumps and the job's scanner delays,
        :func:`laser_off_gaps`) as cooling (see the module docstring).
    recoat_time : float or None
        None: Assumption 2 (ambient at each new layer); else cooling time [s] after the shift.
    render : pbf_core.render.RenderConfig
        Camera and melt-pool source.
    z_cells : 'graded', 'uniform' or tuple of int
        Cells of the window in z, as numbers of layers, top cell first, summing to
        ``window_layers``: ``'uniform'`` is one layer per cell; ``'graded'`` (default) is
        :func:`graded_cells` (one 40-um top layer, then cells growing ~1.6x to the bottom).
    dtype : {'float32', 'float64'}
        Precision of the thermal state in the layer loop. ``'float32'`` (default): the
        core model's single-precision sub-steps (:meth:`ThermalModel.step_sparse` on float32
        states, ~1e-7 relative rounding per sub-step, ~1e-5 over a layer: far below the
        mesh's own error; about twice as fast). ``'float64'``: the exact arithmetic of
        :meth:`ThermalModel.step` (the tests that compare with the core model to 1e-9).
        Results (``state``, ``background``, ...) are float64 either way.
    """

    mesh_size: float = 0.2
    window_layers: int = 25
    margin: float = 0.3
    material: Material = STEEL
    absorptivity: float = 0.35
    absorptivity_curve: Optional[Tuple[Tuple[float, float], ...]] = None
    mask_kind: str = 'point'
    mask_sigma: float = 0.03
    mask_subsamples: int = 4
    sample_rate: float = 2000.0
    sampling: str = 'carry'
    jump_cooling: bool = True
    recoat_time: Optional[float] = None
    render: RenderConfig = field(default_factory=RenderConfig)
    z_cells: Union[str, Tuple[int, ...]] = 'graded'
    dtype: str = 'float32'
    engine: str = 'fast'

    def __post_init__(self) -> None:
        if self.dtype not in DTYPES:
            raise ValueError(f'dtype must be one of {DTYPES}, got {self.dtype!r}')
        if self.engine not in ENGINES:
            raise ValueError(f'engine must be one of {ENGINES}, got {self.engine!r}')
        if not self.mesh_size > 0:
            raise ValueError(f'mesh_size must be > 0 mm, got {self.mesh_size!r}')
        if int(self.window_layers) != self.window_layers or self.window_layers < 1:
            raise ValueError(f'window_layers must be a positive int, got {self.window_layers!r}')
        if int(self.mask_subsamples) != self.mask_subsamples or self.mask_subsamples < 1:
            raise ValueError(f'mask_subsamples must be a positive int, '
                             f'got {self.mask_subsamples!r}')
        if self.mask_kind not in MASK_KINDS:
            raise ValueError(f'mask_kind must be one of {MASK_KINDS}, got {self.mask_kind!r}')
        if not 0 < self.absorptivity <= 1:
            raise ValueError(f'absorptivity must be in (0, 1], got {self.absorptivity!r}')
        if self.absorptivity_curve is not None:
            object.__setattr__(self, 'absorptivity_curve',
                               check_absorptivity_curve(self.absorptivity_curve))
        pool = self.render.pool
        if pool.absorptivity != self.absorptivity:
            object.__setattr__(self, 'render', replace(
                self.render, pool=replace(pool, absorptivity=self.absorptivity)))
        if self.sampling not in ('carry', 'restart'):
            raise ValueError(f"sampling must be one of ('carry', 'restart'), "
                             f'got {self.sampling!r}')
        if self.recoat_time is not None and not self.recoat_time > 0:
            raise ValueError(f'recoat_time must be None or > 0 s, got {self.recoat_time!r}')
        if not self.sample_rate > 0:
            raise ValueError(f'sample_rate must be > 0 Hz, got {self.sample_rate!r}')
        if isinstance(self.z_cells, str):
            if self.z_cells not in Z_CELLS:
                raise ValueError(f'z_cells must be one of {Z_CELLS} or a tuple of layer '
                                 f'counts, got {self.z_cells!r}')
        else:
            try:
                cells = tuple(int(c) for c in self.z_cells)
                ok = all(int(c) == c for c in self.z_cells)
            except (TypeError, ValueError):
                cells, ok = (), False
            if not ok or not cells or min(cells) < 1 or sum(cells) != self.window_layers:
                raise ValueError(f'z_cells must be positive layer counts summing to '
                                 f'window_layers = {self.window_layers}, got {self.z_cells!r}')
            object.__setattr__(self, 'z_cells', cells)

    def effective_power(self, power):
        """Return the power the plant runs for a commanded ``power`` [W] (``absorptivity_curve``).

        Parameters
        ----------
        power : float or numpy.ndarray
            Commanded laser power [W].

        Returns
        -------
        float or numpy.ndarray
            ``power * eta(power) / absorptivity``; ``power`` itself (as float64) without a
            curve.
        """
        u = np.asarray(power, dtype=float)
        if self.absorptivity_curve is not None:
            pts = np.asarray(self.absorptivity_curve, dtype=float)
            u = u * np.interp(u, pts[:, 0], pts[:, 1]) / self.absorptivity
        return u if u.ndim else float(u)

    @property
    def cells(self) -> Tuple[int, ...]:
        """Layers per window cell in z, top cell first (see ``z_cells``)."""
        if self.z_cells == 'uniform':
            return (1,) * int(self.window_layers)
        if self.z_cells == 'graded':
            return graded_cells(int(self.window_layers))
        return tuple(self.z_cells)


@dataclass
class PlantState:
    """Thermal state of a build between layers.

    Attributes
    ----------
    part : pbf_core.geometry.Part
        The part (its sections give the solid mask).
    layer : int
        The next layer to run (0-based).
    origin : (float, float)
        Corner of the window [mm].
    shape : (int, int, int)
        ``(N1, N2, L)``.
    x : numpy.ndarray
        State vector of the window for ``layer`` (at its start), ``phi`` order.
    """

    part: Part
    layer: int
    origin: tuple
    shape: tuple
    x: np.ndarray


@dataclass
class LayerInputs:
    """A job sampled for the plant.

    Attributes
    ----------
    positions : numpy.ndarray, shape (N_t + 1, 2)
        ``p(0..N_t)`` [mm].
    power : numpy.ndarray, shape (N_t,)
        ``u_t(0..N_t - 1)`` [W].
    velocity : float
        Mark speed [mm/s].
    direction : numpy.ndarray, shape (N_t + 1,)
        Scan direction at each sample [rad from +x].
    idle : numpy.ndarray, shape (N_t,)
        Laser-off time (jumps and scanner delays, :func:`laser_off_gaps`) inside each
        camera interval [s].
    scan_time : float
        Mark time plus laser-off time of the layer [s].
    track : numpy.ndarray of int64, shape (N_t + 1,)
        Track id of each sample (a new track after a jump or a turn of more than 10 deg).
    sub_positions : numpy.ndarray, shape (N_t, m, 2)
        Laser positions at the middles of ``m`` equal parts of each camera interval's mark
        time (where the deposit of the interval goes).
    sub_track : numpy.ndarray of int64, shape (N_t, m)
        Track id of each sub-position.
    """

    positions: np.ndarray
    power: np.ndarray
    velocity: float
    direction: np.ndarray
    idle: np.ndarray
    scan_time: float
    track: np.ndarray
    sub_positions: np.ndarray
    sub_track: np.ndarray

    @property
    def num_samples(self) -> int:
        """``N_t``."""
        return len(self.power)


@dataclass
class LayerResult:
    """One layer run by the plant.

    Attributes
    ----------
    layer : int
        Layer index.
    frames : numpy.ndarray of uint8, shape (N_t, 64, 64)
        Frame ``k`` is ``y_t(k+1)`` at ``p(k+1)``.
    positions : numpy.ndarray, shape (N_t + 1, 2)
        ``p(0..N_t)`` [mm].
    powers : numpy.ndarray, shape (N_t,)
        ``u_t(0..N_t - 1)`` [W], as commanded by the job (before ``absorptivity_curve``).
    background : numpy.ndarray, shape (N_t,)
        Background rise at ``p(k+1)`` given to the renderer [K] (bilinear, solid elements).
    gradient : numpy.ndarray, shape (N_t, 2)
        Background gradient (d/dx, d/dy) [K/mm].
    spot_temperature : numpy.ndarray, shape (N_t,)
        ``x(k+1)`` of the top element holding ``p(k+1)`` (Example 2's point measurement).
    state : numpy.ndarray
        ``x(N_t)`` at the end of the layer (before recoat).
    scan_time : float
        Time the machine takes to scan the layer (marks and jumps) [s].
    thermal_time, render_time, wall_time : float
        Wall-clock seconds in the thermal steps, in rendering, and in total.
    """

    layer: int
    frames: np.ndarray
    positions: np.ndarray
    powers: np.ndarray
    background: np.ndarray
    gradient: np.ndarray
    spot_temperature: np.ndarray
    state: np.ndarray
    scan_time: float
    thermal_time: float
    render_time: float
    wall_time: float

    @property
    def num_samples(self) -> int:
        """``N_t``."""
        return len(self.powers)

    @property
    def realtime_factor(self) -> float:
        """Scan time over wall time (> 1: faster than the machine)."""
        return self.scan_time / self.wall_time if self.wall_time > 0 else math.inf


# --------------------------------------------------------------------------- window

def _window(part: Part, config: PlantConfig):
    x0, y0, x1, y1 = part.footprint
    m = config.margin
    d = config.mesh_size
    n1 = int(math.ceil((x1 - x0 + 2 * m) / d))
    n2 = int(math.ceil((y1 - y0 + 2 * m) / d))
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    origin = (cx - 0.5 * n1 * d, cy - 0.5 * n2 * d)
    return origin, (n1, n2, len(config.cells))


def window_mask(part: Part, layer: int, origin: Sequence[float], shape: Sequence[int],
                mesh_size: float, cells: Optional[Sequence[int]] = None) -> np.ndarray:
    """Solid mask ``(N1, N2, L)`` of the window while ``layer`` is scanned.

    Uniform window (``cells`` None): window layer ``d`` (0 = bottom) holds part layer
    ``layer - (L - 1 - d)``. Graded window: ``cells`` are the layers of each cell, top
    first (:attr:`PlantConfig.cells`), and a cell takes the section of the part layer at
    (or just below) its centre. Below part layer 0 lies the build plate (solid).
    """
    n1, n2, n_l = shape
    if cells is None:
        cells = (1,) * n_l
    if len(cells) != n_l:
        raise ValueError(f'cells must have {n_l} entries (shape[2]), got {tuple(cells)!r}')
    below = np.concatenate([[0], np.cumsum(cells[:-1])])    # layers above each cell's top
    xs = origin[0] + (np.arange(n1) + 0.5) * mesh_size
    ys = origin[1] + (np.arange(n2) + 0.5) * mesh_size
    gx, gy = np.meshgrid(xs, ys, indexing='ij')
    out = np.ones((n1, n2, n_l), dtype=bool)
    for d in range(n_l):
        c = n_l - 1 - d                                     # cell index from the top
        lay = layer - int(below[c]) - int(cells[c]) // 2
        if lay >= 0:
            out[:, :, d] = contains_xy(part.section(lay), gx, gy)
    return out


def _thickness(part: Part, config: PlantConfig) -> Optional[np.ndarray]:
    """Cell thicknesses bottom first (None for the uniform window)."""
    cells = config.cells
    if all(c == 1 for c in cells):
        return None
    return np.asarray(cells[::-1], dtype=float) * part.layer_thickness


_MODELS: 'OrderedDict[tuple, ThermalModel]' = OrderedDict()
_MODEL_CACHE_SIZE = 8


def _model(part: Part, layer: int, origin, shape, config: PlantConfig,
           dt: Optional[float] = None, scheme: str = 'explicit',
           substeps: Optional[int] = None) -> ThermalModel:
    """Return the window's model while ``layer`` is scanned (shared by equal masks)."""
    mask = window_mask(part, layer, origin, shape, config.mesh_size, config.cells)
    thickness = _thickness(part, config)
    dt = 1.0 / config.sample_rate if dt is None else dt
    key = (mask.tobytes(), tuple(shape), tuple(origin), config.mesh_size, part.layer_thickness,
           dt, config.material, config.absorptivity, scheme, substeps,
           None if thickness is None else thickness.tobytes())
    model = _MODELS.get(key)
    if model is None:
        model = ThermalModel(shape, (config.mesh_size, config.mesh_size, part.layer_thickness),
                             dt, material=config.material, mask=mask, powder_mode='excluded',
                             scheme=scheme, substeps=substeps, absorptivity=config.absorptivity,
                             origin=origin, thickness=thickness)
        _MODELS[key] = model
        while len(_MODELS) > _MODEL_CACHE_SIZE:
            _MODELS.popitem(last=False)
    else:
        _MODELS.move_to_end(key)
    return model


def new_build(part: Part, config: Optional[PlantConfig] = None) -> PlantState:
    """Start a build: layer 0, the window at ambient.

    Parameters
    ----------
    part : pbf_core.geometry.Part
        The part.
    config : PlantConfig, optional
        Plant settings.

    Returns
    -------
    PlantState
    """
    config = config if config is not None else PlantConfig()
    origin, shape = _window(part, config)
    return PlantState(part, 0, origin, shape, np.zeros(int(np.prod(shape))))


# --------------------------------------------------------------------------- inputs

def layer_inputs(job: jobfile.ScanJob, config: Optional[PlantConfig] = None) -> LayerInputs:
    """Sample a job for the plant (positions, powers, directions, idle time).

    Parameters
    ----------
    job : pbf_core.jobfile.ScanJob
        One layer's job (as read by :func:`pbf_core.jobfile.read_job`).
    config : PlantConfig, optional
        For the sample rate and sampling mode.

    Returns
    -------
    LayerInputs

    Raises
    ------
    ValueError
        If the marks have no single known velocity, or a jump has no positive velocity.
    """
    config = config if config is not None else PlantConfig()
    m_sub = int(config.mask_subsamples)
    js = jobfile.job_samples(job, config.sample_rate, config.sampling)
    seg = job.segments()
    marks = ~seg.jump
    mi = np.flatnonzero(marks)
    if mi.size == 0 or js.num_samples < 1:
        z = np.zeros(0)
        n = len(js.positions)
        return LayerInputs(np.zeros((n, 2)), z, 0.0, np.zeros(n), z, 0.0,
                           np.zeros(n, np.int64), np.zeros((0, m_sub, 2)),
                           np.zeros((0, m_sub), np.int64))
    vel = float(seg.velocity[mi[0]])
    lengths = np.hypot(*(seg.ends - seg.starts).T)
    jumps = np.flatnonzero(seg.jump)
    if jumps.size and not np.all(seg.velocity[jumps] > 0):
        raise ValueError('jump segments need a positive velocity')
    # the same sampling as jobfile.job_samples, keeping arc and vector
    starts, ends = seg.starts[mi], seg.ends[mi]
    after_jump, runs = _polylines(seg, mi)
    s = sample_marks(starts, ends, vel / config.sample_rate, config.sampling, runs)
    if not np.array_equal(s.positions, js.positions):
        raise RuntimeError('plant sampling disagrees with pbf_core.jobfile.job_samples')
    off_before = np.concatenate([[0.0], np.cumsum(laser_off_gaps(seg, mi, runs))])
    idle = np.diff(off_before[s.vector])           # laser-off time between two camera instants
    d = ends[s.vector] - starts[s.vector]
    direction = np.arctan2(d[:, 1], d[:, 0])
    scan_time = float(lengths[mi].sum() / vel + off_before[-1])
    # track ids of the marks: new after a jump (or a path break) or a turn > 10 deg
    ang = np.arctan2((ends - starts)[:, 1], (ends - starts)[:, 0])
    turn = np.abs(np.angle(np.exp(1j * np.diff(ang)))) > math.radians(10.0)
    chained = np.all(np.isclose(starts[1:], ends[:-1], rtol=0.0, atol=1e-9), axis=1)
    new = np.concatenate([[True], after_jump[1:] | turn | ~chained])
    track_of = np.cumsum(new) - 1
    # deposit points: middles of m equal parts of each interval's arc
    cum = np.concatenate([[0.0], np.cumsum(lengths[mi])])
    frac = (np.arange(m_sub) + 0.5) / m_sub
    sub_arc = s.arc[:-1, None] + frac[None, :] * np.diff(s.arc)[:, None]
    j = np.clip(np.searchsorted(cum, sub_arc, side='right') - 1, 0, len(mi) - 1)
    t = (sub_arc - cum[j]) / np.where(lengths[mi][j] > 0, lengths[mi][j], 1.0)
    sub_pos = starts[j] + t[..., None] * (ends[j] - starts[j])
    return LayerInputs(js.positions, np.asarray(js.power, dtype=float), vel, direction, idle,
                       scan_time, track_of[s.vector], sub_pos, track_of[j])


def _polylines(seg: jobfile.JobSegments, marks: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """``(after_jump, runs)`` of the marks: a jump segment before each, and polyline ids."""
    after_jump = np.concatenate([[True], np.diff(marks) > 1])
    return after_jump, mark_runs(seg.starts[marks], seg.ends[marks], breaks=after_jump)


def laser_off_gaps(seg: jobfile.JobSegments, marks: np.ndarray, runs: np.ndarray) -> np.ndarray:
    """Laser-off time between consecutive marks, with the scanner's delays [s].

    The timing of a SCANLAB RTC board (RTC5 manual, "Scanner delays"): after the last mark
    of a polyline the board waits the mark delay, the laser going off ``laser_off_delay``
    after the mark's end; each jump takes its length over the jump speed plus the jump
    delay; the laser goes on ``laser_on_delay`` after the next mark starts. With laser
    delays tuned to the mirrors' lag (the usual state) the laser marks each vector exactly,
    and the laser is off between two polylines for::

        mark_delay - laser_off_delay + sum(jump time + jump_delay) + laser_on_delay

    (mark and laser delays of the marks before and after, jump delays of the jump
    segments; a new polyline with no jump segment before it, an implicit jump, takes the
    next mark's jump delay), never less than 0. Chained marks (one polyline) have no gap:
    the polygon delay, with the laser on, is not modelled.

    Parameters
    ----------
    seg : pbf_core.jobfile.JobSegments
        The job's segments.
    marks : numpy.ndarray of int
        Indices of the marked segments, in order.
    runs : numpy.ndarray of int
        Polyline (run) id of each mark (:func:`pbf_core.scanpath.mark_runs`).

    Returns
    -------
    numpy.ndarray, shape (len(marks) - 1,)
        Laser-off time before marks ``1 ..`` [s].

    Raises
    ------
    ValueError
        If a segment between or at the marks has an unknown velocity profile (no delays).
    """
    if len(marks) < 2:
        return np.zeros(0)
    lengths = seg.lengths
    with np.errstate(divide='ignore', invalid='ignore'):
        travel = np.where(seg.jump, lengths / np.where(seg.jump, seg.velocity, 1.0), 0.0)
    jd = np.where(seg.jump, seg.delay('jump_delay'), 0.0) * 1e-6
    if not (np.all(np.isfinite(jd)) and np.all(np.isfinite(travel))):
        raise ValueError('a jump segment has an unknown velocity profile (speed, delays)')
    c_travel = np.concatenate([[0.0], np.cumsum(travel)])
    c_jd = np.concatenate([[0.0], np.cumsum(jd)])
    c_jumps = np.concatenate([[0], np.cumsum(seg.jump)])
    a, b = marks[:-1] + 1, marks[1:]               # segments strictly between two marks
    between = c_travel[b] - c_travel[a]
    n_jumps = c_jumps[b] - c_jumps[a]
    new_run = np.asarray(runs)[1:] != np.asarray(runs)[:-1]
    md = seg.delay('mark_delay')[marks] * 1e-6
    off = seg.delay('laser_off_delay')[marks] * 1e-6
    on = seg.delay('laser_on_delay')[marks] * 1e-6
    own_jd = seg.delay('jump_delay')[marks] * 1e-6
    jump_delay = np.where(n_jumps > 0, c_jd[b] - c_jd[a], own_jd[1:])
    delays = md[:-1] - off[:-1] + jump_delay + on[1:]
    if not np.all(np.isfinite(delays[new_run])):
        raise ValueError('a mark has an unknown velocity profile (no delays)')
    gap = between + np.where(new_run, np.nan_to_num(delays), 0.0)
    return np.maximum(gap, 0.0)


MIN_TURNAROUND_OFF_TIME = 300e-6
"""Shortest laser-off time [s] between neighbouring tracks that the plant resolves.

From the mesh study in docs/design-notes.md ("Scanner delays"): prism layer 0, hot-region
means on 0.2 and 0.1 mm meshes differ by 12 % at 200 us, 7 % at 250 us, 1-2 % at 356 us and
more than a factor of 2 at 56 us (no delays).
"""

NEIGHBOUR_DISTANCE = 0.5
"""Jumps up to this long [mm] join neighbouring tracks (turnarounds of a hatch)."""


def short_turnarounds(job: jobfile.ScanJob,
                      min_off_time: float = MIN_TURNAROUND_OFF_TIME) -> Tuple[int, int, float]:
    """Count the turnarounds whose laser-off time is below what the plant resolves.

    A turnaround is a gap between two polylines whose ends are at most
    :data:`NEIGHBOUR_DISTANCE` apart; its off time is :func:`laser_off_gaps`.

    Parameters
    ----------
    job : pbf_core.jobfile.ScanJob
        The layer's job.
    min_off_time : float
        Threshold [s].

    Returns
    -------
    (int, int, float)
        Turnarounds below ``min_off_time``, all turnarounds, and the shortest off time [s]
        (``inf`` without turnarounds).
    """
    seg = job.segments()
    mi = np.flatnonzero(~seg.jump)
    if mi.size < 2:
        return 0, 0, math.inf
    starts, ends = seg.starts[mi], seg.ends[mi]
    runs = _polylines(seg, mi)[1]
    gaps = laser_off_gaps(seg, mi, runs)
    new = np.asarray(runs)[1:] != np.asarray(runs)[:-1]
    dist = np.hypot(*(starts[1:] - ends[:-1]).T)
    turn = new & (dist <= NEIGHBOUR_DISTANCE)
    if not np.any(turn):
        return 0, 0, math.inf
    return (int(np.count_nonzero(gaps[turn] < min_off_time)), int(np.count_nonzero(turn)),
            float(gaps[turn].min()))


def _laser_masks(model: ThermalModel, points: np.ndarray, kind: str, kwargs) -> sp.csr_matrix:
    """Rows ``h`` of the model's masks at ``points`` (vectorised for ``'point'``)."""
    if kind != 'point':
        return model.laser_masks(points, kind, **kwargs)
    for p in (points[np.argmin(points[:, 0])], points[np.argmax(points[:, 0])],
              points[np.argmin(points[:, 1])], points[np.argmax(points[:, 1])]):
        model.element_of(p)                       # the model's range check
    d1 = np.floor((points[:, 0] - model.origin[0]) / model.spacing[0]).astype(np.int64)
    d2 = np.floor((points[:, 1] - model.origin[1]) / model.spacing[1]).astype(np.int64)
    n = len(points)
    return sp.csr_matrix((np.ones(n), (np.arange(n), d1 + d2 * model.shape[0])),
                         shape=(n, model.num_inputs))


def _surface_stencil(model: ThermalModel, points: np.ndarray):
    """Bilinear weights over solid top elements: value and gradient at each point."""
    n1, n2, _ = model.shape
    dx, dy = model.spacing[:2]
    ox, oy = model.origin
    fx = (points[:, 0] - ox) / dx - 0.5
    fy = (points[:, 1] - oy) / dy - 0.5
    i0 = np.clip(np.floor(fx).astype(np.int64), 0, n1 - 2)
    j0 = np.clip(np.floor(fy).astype(np.int64), 0, n2 - 2)
    tx = np.clip(fx - i0, 0.0, 1.0)
    ty = np.clip(fy - j0, 0.0, 1.0)
    top = model.top_indices
    act = model.active[:, :, -1]
    idx = np.empty((len(points), 4), dtype=np.int64)
    w = np.empty((len(points), 4))
    gxw = np.zeros((len(points), 4))
    gyw = np.zeros((len(points), 4))
    corners = ((0, 0), (1, 0), (0, 1), (1, 1))
    on = np.empty((len(points), 4), dtype=bool)
    for c, (a, b) in enumerate(corners):
        ii, jj = i0 + a, j0 + b
        idx[:, c] = top[ii + jj * n1]
        on[:, c] = act[ii, jj]
        w[:, c] = (tx if a else 1 - tx) * (ty if b else 1 - ty)
        gxw[:, c] = (1 if a else -1) * (ty if b else 1 - ty) / dx
        gyw[:, c] = (1 if b else -1) * (tx if a else 1 - tx) / dy
    w = w * on
    s = w.sum(axis=1, keepdims=True)
    w = np.divide(w, s, out=np.zeros_like(w), where=s > 0)
    full = on.all(axis=1, keepdims=True)
    return idx, w, gxw * full, gyw * full


# --------------------------------------------------------------------------- layer

def layer_rng(seed: int, layer: int) -> np.random.Generator:
    """Return the noise generator of one layer: seeded with ``(seed, layer)``.

    The sim plant node and :func:`pbf_core.loop.run_loop` draw a layer's noise from it, so
    a layer's frames do not depend on which layers ran before it.
    """
    return np.random.default_rng([int(seed), int(layer)])


def simulate_layer(job: jobfile.ScanJob, state: PlantState,
                   config: Optional[PlantConfig] = None,
                   rng: Optional[np.random.Generator] = None,
                   renderer: Optional[FrameRenderer] = None) -> LayerResult:
    """Run one layer's job: thermal steps of the core model and rendered frames.

    Parameters
    ----------
    job : pbf_core.jobfile.ScanJob
        The layer's job.
    state : PlantState
        Build state at the start of ``state.layer`` (see :func:`new_build`, :func:`recoat`).
    config : PlantConfig, optional
        Plant settings (the same for the whole build).
    rng : numpy.random.Generator, optional
        Noise source; required when the renderer's noise is enabled.
    renderer : pbf_core.render.FrameRenderer, optional
        Reuse a renderer (its kernel cache) across layers; default one from ``config``.

    Returns
    -------
    LayerResult
        ``state`` itself is not modified; the end state is ``result.state``.
    """
    t_wall = time.perf_counter()
    config = config if config is not None else PlantConfig()
    ren = renderer if renderer is not None else FrameRenderer(config.render)
    part = state.part
    inp = layer_inputs(job, config)
    model = _model(part, state.layer, state.origin, state.shape, config)
    if config.engine == 'fast' and config.dtype == 'float32' and model.scheme == 'explicit':
        return _simulate_fast(inp, model, state, config, rng, ren, t_wall)
    cooling = config.jump_cooling and np.any(inp.idle > 0)
    n_t = inp.num_samples
    ny, nx = config.render.camera.shape
    frames = np.empty((n_t, ny, nx), dtype=np.uint8)
    bg = np.zeros(n_t)
    grad = np.zeros((n_t, 2))
    spot = np.zeros(n_t)
    n = model.num_states
    # superposition: x = x_bg (heat of every earlier track, the renderer's background)
    #                  + x_trk (the track the frame is on, drawn by the sub-mesh source)
    if n_t:
        idx, w, gxw, gyw = _surface_stencil(model, inp.positions[1:])
        kwargs = {'sigma': config.mask_sigma} if config.mask_kind == 'gaussian' else {}
        m_sub = inp.sub_positions.shape[1]
        sub = _laser_masks(model, inp.sub_positions.reshape(-1, 2), config.mask_kind, kwargs)
        own = (inp.sub_track == inp.track[1:, None]).ravel().astype(float)
        group = sp.csr_matrix((np.full(n_t * m_sub, 1.0 / m_sub),
                               (np.repeat(np.arange(n_t), m_sub), np.arange(n_t * m_sub))),
                              shape=(n_t, n_t * m_sub))
        m_own = sp.csr_matrix(group @ sp.diags(own) @ sub)
        m_old = sp.csr_matrix(group @ sp.diags(1.0 - own) @ sub)
        m_own.sum_duplicates()
        m_old.sum_duplicates()
        spot_idx = np.array([model.top_indices[a + b * model.shape[0]] for a, b in
                             (model.element_of(p) for p in inp.positions[1:])])
    t_th = 0.0
    t_rd = 0.0
    dtype = np.dtype(config.dtype)
    x_bg = np.array(state.x, dtype=dtype)
    x_trk = np.zeros(n, dtype=dtype)
    work = np.empty((2, n), dtype=dtype)
    cur = -1
    power = np.atleast_1d(config.effective_power(inp.power))  # absorptivity_curve
    for k in range(n_t):
        t0 = time.perf_counter()
        trk = inp.track[k + 1]
        if trk != cur:                      # the frame is on a new track
            x_bg += x_trk
            x_trk.fill(0.0)
            cur = trk
        u = float(power[k])
        a, b = m_own.indptr[k], m_own.indptr[k + 1]
        x_trk[:] = model.step_sparse(x_trk, m_own.indices[a:b], m_own.data[a:b], u, work)
        a, b = m_old.indptr[k], m_old.indptr[k + 1]
        x_bg[:] = model.step_sparse(x_bg, m_old.indices[a:b], m_old.data[a:b], u, work)
        if cooling and inp.idle[k] > 0:
            x_bg[:] = model.cool(x_bg, inp.idle[k], work)
            x_trk[:] = model.cool(x_trk, inp.idle[k], work)
        xs = x_bg[idx[k]]
        b = float(xs @ w[k])
        g = (float(xs @ gxw[k]), float(xs @ gyw[k]))
        bg[k] = b
        grad[k] = g
        spot[k] = float(x_bg[spot_idx[k]]) + float(x_trk[spot_idx[k]])
        t1 = time.perf_counter()
        frames[k] = ren.render(u, inp.velocity, inp.direction[k + 1], b, g, rng=rng)
        t_rd += time.perf_counter() - t1
        t_th += t1 - t0
    x = x_bg.astype(float) + x_trk
    return LayerResult(state.layer, frames, inp.positions, inp.power, bg, grad, spot, x,
                       inp.scan_time, t_th, t_rd, time.perf_counter() - t_wall)


def _padded_index(model: ThermalModel, phi_index: np.ndarray) -> np.ndarray:
    """Index in the fast engine's padded ``(L + 2, N2 + 2, N1 + 2)`` grid of phi indices."""
    n1, n2, _ = model.shape
    i = phi_index % n1
    j = (phi_index // n1) % n2
    k = phi_index // (n1 * n2)
    return (k + 1) * (n1 + 2) * (n2 + 2) + (j + 1) * (n1 + 2) + (i + 1)


def _engine_rates(model: ThermalModel):
    """Rates [1/s] of the explicit sub-step on the padded grid, and the two time steps.

    Returns ``(rates, kf, limits)``: the seven float32 arrays (centre, -x, +x, -y, +y, -z,
    +z) of ``C^-1 G``, the first fast plane (padded index) and the positivity limits [s] of
    the fast and the medium planes (cached on the model).
    """
    cached = model.__dict__.get('_engine_rates')
    if cached is not None:
        return cached
    n1, n2, n_l = model.shape
    inv_c = model.inv_capacity.reshape((n1, n2, n_l), order='F')
    shape = (n_l + 2, n2 + 2, n1 + 2)

    def pad(field):
        out = np.zeros(shape, np.float32)
        out[1:-1, 1:-1, 1:-1] = np.transpose(field, (2, 1, 0))
        return out.ravel()

    zero = np.zeros((n1, n2, n_l))
    rw, re_, rs, rn, rd, ru = (zero.copy() for _ in range(6))
    rw[1:] = model.gx * inv_c[1:]
    re_[:-1] = model.gx * inv_c[:-1]
    rs[:, 1:] = model.gy * inv_c[:, 1:]
    rn[:, :-1] = model.gy * inv_c[:, :-1]
    rd[:, :, 1:] = model.gz * inv_c[:, :, 1:]
    ru[:, :, :-1] = model.gz * inv_c[:, :, :-1]
    r0 = (-model.inv_capacity * model.outflow).reshape((n1, n2, n_l), order='F')
    rates = tuple(pad(f) for f in (r0, rw, re_, rs, rn, rd, ru))
    with np.errstate(divide='ignore'):
        lim = np.where(r0 < 0, -1.0 / np.where(r0 < 0, r0, -1.0), np.inf)
    plane_lim = lim.min(axis=(0, 1))                       # bottom plane first
    # fast: the planes whose limit is below the period (they take the reference's
    # sub-steps) and the plane under them; medium: the planes below, one step a period
    # (each within its limit). The buffer plane keeps the coarser step away from the heated
    # planes: background errors of ~1 K at the hottest spots against ~6 K without it. A
    # period within every plane's limit (a fast camera: 20 kHz) makes every plane fast,
    # one step a period, as the reference steps (the deposits and the current track's heat
    # are in the fast planes).
    dt = model.dt * (1 - 1e-9)
    need = np.flatnonzero(plane_lim < dt)
    kf = max(0, int(need.min()) - 1) if need.size else 0
    limits = np.array([plane_lim[kf:].min() if kf < n_l else np.inf,
                       plane_lim[:kf].min() if kf > 0 else np.inf])
    out = (rates, kf + 1, limits)
    model._engine_rates = out
    return out


def _deposits(model: ThermalModel, inp: LayerInputs, config: PlantConfig):
    """Per-frame deposits: CSR pointers, padded top indices, K/s per W, own-track flags.

    Frame ``k`` deposits its power over the ``m`` sub-positions of its interval (weight
    ``1 / m`` each, on the model's masks there), flagged when the sub-position is on the
    frame's own track.
    """
    n_t = inp.num_samples
    m_sub = inp.sub_positions.shape[1]
    own = (inp.sub_track == inp.track[1:, None]).ravel()
    pts = inp.sub_positions.reshape(-1, 2)
    if config.mask_kind == 'point':
        cols = _laser_masks(model, pts, 'point', {}).indices
        vals = np.full(cols.size, 1.0 / m_sub)
        ptr = np.arange(0, n_t * m_sub + 1, m_sub, dtype=np.int64)
        flags = own
    else:
        kwargs = {'sigma': config.mask_sigma} if config.mask_kind == 'gaussian' else {}
        sub = sp.csr_matrix(_laser_masks(model, pts, config.mask_kind, kwargs))
        counts = np.diff(sub.indptr)
        cols = sub.indices
        vals = sub.data / m_sub
        flags = np.repeat(own, counts)
        ptr = np.concatenate([[0], np.cumsum(counts.reshape(n_t, m_sub).sum(axis=1))])
    top = model.top_indices[cols]
    scale = model.absorptivity * model.inv_capacity[top]
    return (ptr.astype(np.int64), _padded_index(model, top).astype(np.int64),
            (scale * vals).astype(np.float32), np.asarray(flags, dtype=bool))


def _padded_state(model: ThermalModel, x: np.ndarray) -> np.ndarray:
    """Return a phi-ordered state on the engine's padded grid (flat float32)."""
    n1, n2, n_l = model.shape
    out = np.zeros((n_l + 2, n2 + 2, n1 + 2), np.float32)
    out[1:-1, 1:-1, 1:-1] = np.asarray(x, dtype=np.float32).reshape((n_l, n2, n1))
    return out.ravel()


def _heat_arguments(inp: LayerInputs, model: ThermalModel, config: PlantConfig,
                    power: np.ndarray) -> tuple:
    """Arguments of the engine's thermal part (after the state): model, path, deposits."""
    n1, n2, n_l = model.shape
    rates, kf, limits = _engine_rates(model)
    ptr, dep_at, dep_val, dep_own = _deposits(model, inp, config)
    idx, w, gxw, gyw = _surface_stencil(model, inp.positions[1:])
    pos = inp.positions[1:]
    for p in (pos[np.argmin(pos[:, 0])], pos[np.argmax(pos[:, 0])],
              pos[np.argmin(pos[:, 1])], pos[np.argmax(pos[:, 1])]):
        model.element_of(p)                   # the model's range check
    d1 = np.floor((pos[:, 0] - model.origin[0]) / model.spacing[0]).astype(np.int64)
    d2 = np.floor((pos[:, 1] - model.origin[1]) / model.spacing[1]).astype(np.int64)
    spot_at = _padded_index(model, model.top_indices[d1 + d2 * n1]).astype(np.int64)
    return (rates, (n_l, n2, n1), kf, limits, model.dt, TRACK_BOX, TRACK_BOX_RECENTRE,
            inp.track[1:].astype(np.int64), d2 + 1, np.asarray(inp.idle, float), ptr, dep_at,
            dep_val, dep_own, _padded_index(model, idx).astype(np.int64), w, gxw, gyw,
            spot_at, np.asarray(power, dtype=float))


def _simulate_fast(inp: LayerInputs, model: ThermalModel, state: PlantState,
                   config: PlantConfig, rng: Optional[np.random.Generator],
                   ren: FrameRenderer, t_wall: float) -> LayerResult:
    """:func:`simulate_layer` by the compiled engine (:mod:`pbf_core.plant_engine`)."""
    from . import plant_engine
    n_t = inp.num_samples
    ny, nx = config.render.camera.shape
    frames = np.empty((n_t, ny, nx), dtype=np.uint8)
    bg = np.zeros(n_t)
    grad = np.zeros((n_t, 2))
    spot = np.zeros(n_t)
    x = _padded_state(model, state.x)
    nz = config.render.noise
    if nz.enabled and rng is None:
        raise ValueError('rng (numpy.random.Generator) is required when noise is enabled')
    t_setup = 0.0
    if n_t:
        t0 = time.perf_counter()
        heat = _heat_arguments(inp, model, config,
                               np.atleast_1d(config.effective_power(inp.power)))
        if nz.enabled:
            draws, blobs = plant_engine.draw_noise(
                rng, n_t, nz.subpixel, nz.bank_size, nz.spatter_rate,
                np.asarray(nz.spatter_radius, float), np.asarray(nz.spatter_peak, float),
                (ny, nx))
            cells = draws[:, 3].astype(np.int64)
        else:
            draws, blobs = np.zeros((n_t, plant_engine.NOISE_FIELDS)), np.zeros((0, 4))
            cells = np.zeros(n_t, np.int64)
        directions = inp.direction[1:]
        # one kernel per (direction, sub-pixel cell), as the renderer keys its cache
        keys = np.stack([np.round(directions % (2 * math.pi), 4), cells], axis=1)
        _, first, kern_of = np.unique(keys, axis=0, return_index=True, return_inverse=True)
        stack = []
        for q in first:
            off = ren.cell_offset(int(cells[q])) if nz.enabled else (0.0, 0.0)
            stack.append((ren.kernel(inp.velocity, float(directions[q]), off),)
                         + ren.lit_boxes(inp.velocity, float(directions[q]), off))
        tab = ren.tables()
        cam = config.render.camera
        t_setup = time.perf_counter() - t0
        plant_engine.run_frames(
            x, *heat, nz.enabled, draws, blobs, nz.power_jitter, nz.position_jitter,
            nz.shot_noise, float((cam.dn_per_electron * nz.read_noise) ** 2), cam.black_level,
            cam.dn_per_electron, tab['bank'], np.stack([q[0] for q in stack]),
            np.asarray(kern_of, dtype=np.int64).ravel(), np.stack([q[1] for q in stack]),
            np.stack([q[2] for q in stack]), tab['margin'], np.cos(directions),
            np.sin(directions), config.render.orientation == 'scan', tab['fx'], tab['fy'],
            float(config.render.gradient_radius), tab['t_lo'], tab['inv_step'],
            tab['lut_dn'], tab['lut_slope'], ren.dark_values(), frames, bg, grad, spot)
    x = _engine_state(model, x)
    wall = time.perf_counter() - t_wall
    # one compiled loop does both: its time counts as thermal, the set-up as rendering
    return LayerResult(state.layer, frames, inp.positions, inp.power, bg, grad, spot, x,
                       inp.scan_time, wall - t_setup, t_setup, wall)


def _engine_state(model: ThermalModel, x: np.ndarray) -> np.ndarray:
    """Return the engine's padded state as a phi-ordered float64 vector."""
    n1, n2, n_l = model.shape
    return x.reshape((n_l + 2, n2 + 2, n1 + 2))[1:-1, 1:-1, 1:-1].astype(float).ravel()


@dataclass
class CarriedHeat:
    """Heat of earlier tracks at each frame's spot, per watt (:func:`carried_heat`).

    Attributes
    ----------
    inputs : LayerInputs
        The sampled job.
    background : numpy.ndarray, shape (N_t,)
        Background rise at ``p(k+1)`` [K] with every interval at 1 W (the renderer's
        background of the plant: all heat but the frame's own track's).
    gradient : numpy.ndarray, shape (N_t, 2)
        Its gradient [K/mm].
    """

    inputs: LayerInputs
    background: np.ndarray
    gradient: np.ndarray


def carried_heat(job: jobfile.ScanJob, state: PlantState,
                 config: Optional[PlantConfig] = None,
                 power: Optional[np.ndarray] = None) -> CarriedHeat:
    """Run a layer's heat only (no frames) with the compiled engine.

    Parameters
    ----------
    job : pbf_core.jobfile.ScanJob
        The layer's job (its path and timing; its powers unless ``power`` is given).
    state : PlantState
        State at the start of the layer.
    config : PlantConfig, optional
        The thermal settings (render settings unused).
    power : array_like, optional
        Power of each camera interval [W], as run (after any absorptivity curve); default 1.

    Returns
    -------
    CarriedHeat
    """
    from . import plant_engine
    config = config if config is not None else PlantConfig()
    inp = layer_inputs(job, config)
    n_t = inp.num_samples
    bg = np.zeros(n_t)
    grad = np.zeros((n_t, 2))
    if n_t:
        model = _model(state.part, state.layer, state.origin, state.shape, config)
        power = np.ones(n_t) if power is None else np.broadcast_to(
            np.asarray(power, dtype=float), (n_t,))
        plant_engine.run_heat(_padded_state(model, state.x),
                              *_heat_arguments(inp, model, config, power), bg, grad,
                              np.zeros(n_t))
    return CarriedHeat(inp, bg, grad)


def compile_engine() -> float:
    """Compile the fast engine (numba, cached on disk) by running a small layer; seconds.

    ``make setup`` runs it once after the build, so that no node or test pays the compile
    time (~10-20 s on first use) and concurrent processes find the cache.
    """
    from shapely.geometry import box
    t0 = time.perf_counter()
    sec = box(0.0, 0.0, 1.0, 1.0)
    part = Part(name='compile', num_layers=1, layer_thickness=0.04, hatch_angle=0.0,
                layer_rotation=0.0, footprint=(0.0, 0.0, 1.0, 1.0), section_at=lambda z: sec)
    from .scanpath import plan_layer
    plan = plan_layer(part, 0)
    job = jobfile.build_job(plan, np.full(plan.num_voxels, np.nan), nominal_power=250.0)
    for noise in (True, False):
        config = PlantConfig()
        if not noise:
            config = replace(config, render=replace(config.render,
                                                    noise=replace(config.render.noise,
                                                                  enabled=False)))
        simulate_layer(job, new_build(part, config), config, layer_rng(0, 0))
    carried_heat(job, new_build(part, PlantConfig()))
    return time.perf_counter() - t0


def recoat(state: PlantState, result: LayerResult,
           config: Optional[PlantConfig] = None) -> PlantState:
    """State at the start of the next layer.

    Assumption 2 (``recoat_time=None``): the window restarts at ambient. Otherwise the
    layer-end state is shifted down one layer (Eq. recoat, ``Delta_1``; the new top layer at
    ambient) and cools for ``recoat_time`` with the core model (backward Euler, 20 steps).

    Parameters
    ----------
    state : PlantState
        State the layer started from.
    result : LayerResult
        The layer just run.
    config : PlantConfig, optional
        Plant settings of the build (default ``PlantConfig()``).

    Returns
    -------
    PlantState
    """
    config = config if config is not None else PlantConfig()
    nxt = state.layer + 1
    n = int(np.prod(state.shape))
    if config.recoat_time is None:
        return replace(state, layer=nxt, x=np.zeros(n))
    model = _model(state.part, min(nxt, state.part.num_layers - 1), state.origin, state.shape,
                   config, dt=config.recoat_time, scheme='implicit', substeps=20)
    if model.thickness is None:
        x = model.recoat(result.state, reset='none')
    else:
        x = _shift_graded(result.state, state.shape, config.cells)
    x = x * model.active.ravel(order='F')
    return replace(state, layer=nxt, x=model.step(x))


def _shift_graded(x: np.ndarray, shape: Sequence[int], cells: Sequence[int]) -> np.ndarray:
    """Shift a graded window's state down one layer (the new top layer at ambient).

    Each cell's value is spread over its layers, the layers move down one (the bottom one
    leaves the window), and each cell takes the mean of the layers it then holds: the
    uniform window's ``Delta_1`` when every cell is one layer.
    """
    n1, n2, n_l = shape
    per = np.asarray(cells[::-1])                       # bottom first
    field = np.asarray(x, dtype=float).reshape((n1, n2, n_l), order='F')
    layers = np.repeat(field, per, axis=2)              # (n1, n2, window_layers), bottom first
    shifted = np.zeros_like(layers)
    shifted[:, :, :-1] = layers[:, :, 1:]
    starts = np.concatenate([[0], np.cumsum(per)[:-1]])
    out = np.add.reduceat(shifted, starts, axis=2) / per
    return out.ravel(order='F')


def run_layers(part: Part, layers: int, config: Optional[PlantConfig] = None,
               power: float = 250.0, seed: int = 0, scan_params=None,
               grid=None, delays: Optional[Dict[str, float]] = None) -> List[LayerResult]:
    """Open loop at constant power for layers ``0 .. layers - 1`` (tests, benchmarks).

    Parameters
    ----------
    part : pbf_core.geometry.Part
        The part.
    layers : int
        Number of layers from layer 0.
    config : PlantConfig, optional
        Plant settings.
    power : float
        Constant laser power [W].
    seed : int
        Seed of the noise generator.
    scan_params : pbf_core.scanpath.ScanParams, optional
        Scan plan parameters.
    grid : pbf_core.grid.VoxelGrid, optional
        Voxel grid of the jobs.
    delays : dict, optional
        Scanner delays of the jobs [us] (:func:`pbf_core.jobfile.build_job`; default
        :data:`pbf_core.jobfile.DEFAULT_DELAYS`).

    Returns
    -------
    list of LayerResult
    """
    from .scanpath import plan_layer
    config = config if config is not None else PlantConfig()
    rng = np.random.default_rng(seed)
    ren = FrameRenderer(config.render)
    state = new_build(part, config)
    out = []
    for lay in range(layers):
        plan = plan_layer(part, lay, scan_params, grid)
        job = jobfile.build_job(plan, np.full(plan.num_voxels, np.nan), nominal_power=power,
                                max_power=max(400.0, power), delays=delays)
        res = simulate_layer(job, state, config, rng, ren)
        out.append(res)
        state = recoat(state, res, config)
    return out
