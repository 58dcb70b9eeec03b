"""Spatial iterative learning control (SILC), paper Section V, Eqs. ILC1-ILC2.

    u_s(l + 1) = u_s(l) + gamma * e_s(l),    e_s(l) = y_d - y_s(l)

per build-plate voxel column: the table learned from the map of layer ``l`` is
the power table of the same x-y voxels in layer ``l + 1`` (the paper learns
vertically, through layers).

Rules of :meth:`SilcController.update`, in order:

1. A map for a layer not after the last accepted one (old or duplicate), with a
   grid that does not match the controller's, or of the wrong length, is
   rejected with a reason; the state does not change.
2. Before control starts (``layer + 1 < start_layer``) the table is the nominal
   power. Layers ``0 .. start_layer - 1`` are open loop; the first table that
   can differ from nominal is the one for ``start_layer``, learned from the map
   of layer ``start_layer - 1`` (the paper's "applied beginning at layer 10").
3. ``reference='auto'``: y_d is the median of the map over the *interior* part
   voxels (:func:`pbf_core.regions.interior_mask`, at least ``interior_depth``
   voxels from the edge) of the first map with ``layer + 1 >= start_layer``,
   i.e. the last open-loop layer; if the part has no interior, the median over
   all measured part voxels; then it is kept (and saved in the state).
4. A voxel is *measured* when it is in the part mask and its value is finite;
   NaN and +-inf are no measurement and keep their power. A voxel never
   measured keeps the nominal power, so a voxel new to a layer starts there.
5. The update ``gamma * e`` is optionally smoothed by a normalised Gaussian
   low-pass over the measured voxels (``lowpass_sigma`` voxels, 0 = off).
6. Safety: the change of every voxel is clipped to ``+-max_change`` and the
   result to ``[min_power, max_power]``. For a table inside the bounds both
   hold; if a reloaded table lies outside new bounds, the bounds win. Every
   output is finite, whatever the input.
"""

import dataclasses
import json
import math
from pathlib import Path
from typing import Callable, Dict, Optional, Tuple, TYPE_CHECKING, Union

import numpy as np

from scipy import ndimage

from . import regions
from .grid import VoxelGrid
from .model_law import LawSettings, model_update, ModelLawState

if TYPE_CHECKING:
    from .control_model import LayerControlModel
from .voxelize import atomic_write

__all__ = [
    'LAWS', 'REFERENCE_AUTO', 'STATE_FILENAME', 'CONFIG_DESCRIPTIONS', 'SilcConfig', 'SilcState',
    'PowerTable', 'SilcUpdate', 'SilcController', 'SafeTable', 'silc_step', 'limit_power',
    'safe_table', 'grids_match',
]

REFERENCE_AUTO = 'auto'
LAWS = ('p', 'model')
"""Learning laws: the paper's P-type and the model-based one (:mod:`pbf_core.model_law`)."""
"""Value of ``SilcConfig.reference`` that picks y_d from the last open-loop layer."""

STATE_FILENAME = 'silc_state.json'
"""File name of the controller state inside a state directory."""

_STATE_VERSION = 2
_READABLE_VERSIONS = (1, 2)

CONFIG_DESCRIPTIONS: Dict[str, str] = {
    'gamma': 'learning gain gamma [W/px], > 0',
    'reference': "reference y_d [feature unit], a number >= 0 or 'auto' (median of the "
                 'interior of the last open-loop layer)',
    'start_layer': 'first layer whose power table is learned (nominal power before), >= 0',
    'nominal_power': 'nominal laser power [W], min_power <= nominal_power <= max_power',
    'min_power': 'lowest power a table may hold [W], >= 0',
    'max_power': 'highest power a table may hold [W]',
    'max_change': 'largest change of a voxel power from one layer to the next [W], > 0 '
                  '(inf = no limit)',
    'lowpass_sigma': 'Gaussian low-pass of the update, sigma in voxels, >= 0 (0 = off)',
    'interior_depth': "voxels from the part edge to count as interior for 'auto', >= 0",
    'law': "learning law: 'p' (the paper's P-type, u + gamma e) or 'model' (norm-optimal on "
           "the layer's control model, scales learned from the maps)",
    'model_penalty': 'model law: penalty on the power change relative to the squared gain, '
                     '> 0 (0.25: 80 % of the predicted step a layer)',
    'model_first_penalty': 'model law: the penalty of the first update, made with the '
                           'prior gain alone, > 0',
    'model_prior_elasticity': 'model law: area elasticity that sets the prior own-power '
                              'gain (elasticity x median map / nominal power), > 0',
    'model_prior_weight': 'model law: weight of that prior in the gain regression '
                          '[voxel W^2], > 0',
    'model_forgetting': 'model law: forgetting factor of the scale estimates per layer, '
                        'in (0, 1]',
    'model_miss_gain': "model law: weight of a map's residual in the per-voxel estimate of "
                       'what the model misses, in (0, 1] (1: the latest map alone)',
}
"""One-line description of each :class:`SilcConfig` field (for parameter descriptors)."""


def _is_number(value) -> bool:
    return not isinstance(value, (bool, np.bool_)) and isinstance(value, (int, float, np.number))


def _is_int(value) -> bool:
    return not isinstance(value, (bool, np.bool_)) and isinstance(value, (int, np.integer))


def grids_match(a: VoxelGrid, b: VoxelGrid, rtol: float = 1e-6) -> bool:
    """Whether two grids are the same, tolerating float32 message fields.

    The tolerance is ``rtol`` times the largest of the origin magnitudes and
    the grid extent (float32 keeps about 7 significant digits).
    """
    scale = max(abs(a.origin_x), abs(a.origin_y), a.voxel_size * max(a.nx, a.ny), 1e-3)
    return a.same_as(b, tol=rtol * scale)


# --------------------------------------------------------------------------- config


@dataclasses.dataclass(frozen=True)
class SilcConfig:
    """Parameters of the SILC law (see :data:`CONFIG_DESCRIPTIONS`).

    Attributes
    ----------
    gamma : float
        Learning gain [W/px], > 0. Default 0.2 (paper, prism experiment).
    reference : float or 'auto'
        y_d in the feature's unit, >= 0, or ``'auto'`` (default). A numeric
        string (a ROS string parameter such as ``'40'``) is converted.
    start_layer : int
        First layer whose table is learned, >= 0. Default 10.
    nominal_power, min_power, max_power : float
        [W], ``0 <= min <= nominal <= max``. Defaults 250, 150, 350.
    max_change : float
        Largest change per voxel per layer [W], > 0 (``inf`` = no limit).
        Default 25 W (10 % of nominal; the paper's law moves a few W a layer).
    lowpass_sigma : float
        Gaussian low-pass of the update [voxels], >= 0; 0 (default) is off.
    interior_depth : int
        Edge distance of interior voxels for ``'auto'``, >= 0. Default 3.

    Raises
    ------
    ValueError
        Naming the argument and its valid values, for an invalid field.
    """

    gamma: float = 0.2
    reference: Union[float, str] = REFERENCE_AUTO
    start_layer: int = 10
    nominal_power: float = 250.0
    min_power: float = 150.0
    max_power: float = 350.0
    max_change: float = 25.0
    lowpass_sigma: float = 0.0
    interior_depth: int = regions.DEFAULT_DEPTH
    law: str = 'p'
    model_penalty: float = 0.25
    model_first_penalty: float = 1.0
    model_prior_elasticity: float = 2.0
    model_prior_weight: float = 25.0
    model_forgetting: float = 0.9
    model_miss_gain: float = 0.5

    def __post_init__(self) -> None:
        """Validate and normalise the fields."""
        def setf(name, value):
            object.__setattr__(self, name, value)

        if not _is_number(self.gamma) or not math.isfinite(self.gamma) or self.gamma <= 0:
            raise ValueError(f'gamma must be a finite number > 0 [W/px], got {self.gamma!r}')
        setf('gamma', float(self.gamma))
        ref = self.reference
        if isinstance(ref, str) and ref != REFERENCE_AUTO:
            try:
                ref = float(ref)
            except ValueError:
                ref = None
        if ref != REFERENCE_AUTO:
            if not _is_number(ref) or not math.isfinite(ref) or ref < 0:
                raise ValueError("reference must be a finite number >= 0 or 'auto', "
                                 f'got {self.reference!r}')
            ref = float(ref)
        setf('reference', ref)
        if not _is_int(self.start_layer) or self.start_layer < 0:
            raise ValueError(f'start_layer must be an integer >= 0, got {self.start_layer!r}')
        setf('start_layer', int(self.start_layer))
        for name in ('nominal_power', 'min_power', 'max_power'):
            value = getattr(self, name)
            if not _is_number(value) or not math.isfinite(value) or value < 0:
                raise ValueError(f'{name} must be a finite number >= 0 [W], got {value!r}')
            setf(name, float(value))
        if not self.min_power <= self.nominal_power <= self.max_power:
            raise ValueError(
                'min_power, nominal_power, max_power must satisfy min_power <= nominal_power '
                f'<= max_power, got {self.min_power!r}, {self.nominal_power!r}, '
                f'{self.max_power!r}')
        mc = self.max_change
        if not _is_number(mc) or math.isnan(mc) or mc <= 0:
            raise ValueError(f'max_change must be a number > 0 [W] (inf = no limit), got {mc!r}')
        setf('max_change', float(mc))
        sig = self.lowpass_sigma
        if not _is_number(sig) or not math.isfinite(sig) or sig < 0:
            raise ValueError(
                f'lowpass_sigma must be a finite number >= 0 [voxels] (0 = off), got {sig!r}')
        setf('lowpass_sigma', float(sig))
        if not _is_int(self.interior_depth) or self.interior_depth < 0:
            raise ValueError(
                f'interior_depth must be an integer >= 0, got {self.interior_depth!r}')
        setf('interior_depth', int(self.interior_depth))
        if self.law not in LAWS:
            raise ValueError(f'law must be one of {LAWS}, got {self.law!r}')
        for name in ('model_penalty', 'model_first_penalty', 'model_prior_elasticity',
                     'model_prior_weight'):
            value = getattr(self, name)
            if not _is_number(value) or not math.isfinite(value) or value <= 0:
                raise ValueError(f'{name} must be a finite number > 0, got {value!r}')
            setf(name, float(value))
        for name in ('model_forgetting', 'model_miss_gain'):
            value = getattr(self, name)
            if not _is_number(value) or not 0 < value <= 1:
                raise ValueError(f'{name} must be in (0, 1], got {value!r}')
            setf(name, float(value))

    def law_settings(self) -> LawSettings:
        """Return the settings of the model-based law."""
        return LawSettings(penalty=self.model_penalty, first_penalty=self.model_first_penalty,
                           prior_elasticity=self.model_prior_elasticity,
                           prior_weight=self.model_prior_weight,
                           forgetting=self.model_forgetting,
                           miss_gain=self.model_miss_gain, nominal_power=self.nominal_power,
                           min_power=self.min_power, max_power=self.max_power,
                           max_change=self.max_change)

    @property
    def auto_reference(self) -> bool:
        """Return True when y_d is picked from the data."""
        return self.reference == REFERENCE_AUTO

    def to_dict(self) -> Dict:
        """Fields as a JSON-serialisable dict (``max_change`` inf as ``'inf'``)."""
        d = dataclasses.asdict(self)
        if math.isinf(d['max_change']):
            d['max_change'] = 'inf'
        return d

    @classmethod
    def from_dict(cls, data: Dict) -> 'SilcConfig':
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        data = dict(data)
        unknown = set(data) - set(CONFIG_DESCRIPTIONS)
        if unknown:
            raise ValueError(f'unknown SilcConfig fields {sorted(unknown)}; valid: '
                             f'{sorted(CONFIG_DESCRIPTIONS)}')
        if data.get('max_change') == 'inf':
            data['max_change'] = math.inf
        return cls(**data)


# --------------------------------------------------------------------------- pure law


def limit_power(old: np.ndarray, target: np.ndarray, min_power: float, max_power: float,
                max_change: float) -> np.ndarray:
    """Clip a proposed table to the rate limit around ``old`` and to the bounds.

    Parameters
    ----------
    old : array_like
        Current (finite) table [W].
    target : array_like
        Proposed table [W]; NaN means "keep ``old``", +-inf saturates.
    min_power, max_power : float
        Bounds [W].
    max_change : float
        Largest change [W] (may be inf).

    Returns
    -------
    numpy.ndarray
        ``clip(old + clip(target - old, -max_change, max_change), min, max)``, finite.
    """
    old = np.asarray(old, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    with np.errstate(invalid='ignore', over='ignore'):
        step = np.where(np.isnan(target), 0.0, target - old)
        step = np.nan_to_num(step, nan=0.0, posinf=math.inf, neginf=-math.inf)
        step = np.clip(step, -max_change, max_change)
        new = np.clip(old + step, min_power, max_power)
    return np.where(np.isfinite(new), new, np.clip(old, min_power, max_power))


@dataclasses.dataclass(frozen=True)
class SafeTable:
    """A received power table made safe to run (:func:`safe_table`).

    Attributes
    ----------
    power : numpy.ndarray
        float64 powers [W], finite, within the bounds and the rate limit.
    num_bad : int
        Entries that were inf, negative or outside the bounds (replaced by the last good).
    num_limited : int
        Entries whose change was limited to ``max_change``.
    """

    power: np.ndarray
    num_bad: int
    num_limited: int


def safe_table(power: np.ndarray, last_good: np.ndarray, nominal_power: float,
               min_power: float, max_power: float, max_change: float) -> SafeTable:
    """Return the powers a scanner may run for a received table (the bridge's safety rules).

    NaN means nominal, as in ``pbf_interfaces/PowerTable``; an entry that is inf, negative or
    outside ``[min_power, max_power]`` is replaced by the last good power of its voxel; every
    change from ``last_good`` is then limited to ``max_change``.

    Parameters
    ----------
    power : array_like
        Received table [W] (NaN = nominal).
    last_good : array_like
        Powers of the last job written [W], same size.
    nominal_power, min_power, max_power : float
        [W].
    max_change : float
        Largest change of a voxel power between layers [W].

    Returns
    -------
    SafeTable
        The powers, and how many entries were replaced or limited (for the log).
    """
    last_good = np.asarray(last_good, dtype=np.float64)
    power = np.asarray(power, dtype=np.float64)
    if power.shape != last_good.shape:
        raise ValueError(f'table of {power.size} powers for {last_good.size} voxels')
    power = np.where(np.isnan(power), nominal_power, power)
    bad = ~np.isfinite(power) | (power < min_power) | (power > max_power)
    power = np.where(bad, last_good, power)
    step = np.clip(power - last_good, -max_change, max_change)
    limited = np.abs(step) < np.abs(power - last_good)
    return SafeTable(np.clip(last_good + step, min_power, max_power), int(bad.sum()),
                     int(limited.sum()))


def silc_step(u: np.ndarray, y_s: np.ndarray, reference: float, gamma: float) -> np.ndarray:
    """One unconstrained SILC step, ``u + gamma (y_d - y_s)``; NaN ``y_s`` keeps ``u``.

    Parameters
    ----------
    u : array_like
        Current table [W].
    y_s : array_like
        Voxel map [px]; non-finite entries are no measurement.
    reference : float
        y_d [px].
    gamma : float
        Gain [W/px].

    Returns
    -------
    numpy.ndarray
        The next table without limits (the paper's Eqs. ILC1-ILC2).
    """
    u = np.asarray(u, dtype=np.float64)
    y_s = np.asarray(y_s, dtype=np.float64)
    ok = np.isfinite(y_s)
    with np.errstate(over='ignore', invalid='ignore'):
        return np.where(ok, u + gamma * (reference - np.where(ok, y_s, 0.0)), u)


# --------------------------------------------------------------------------- state


@dataclasses.dataclass
class SilcState:
    """What the controller must remember between layers and across restarts.

    Attributes
    ----------
    power : numpy.ndarray
        float64 table [W] for layer :attr:`table_layer`, row-major, finite.
    learned : numpy.ndarray
        bool, voxels whose power was learned from a measurement at least once.
    reference : float or None
        y_d in use (None until 'auto' has found it).
    last_layer : int or None
        Layer of the last accepted map (None before the first).
    grid : VoxelGrid or None
        The grid of the table (None until the first map).
    config : dict
        :meth:`SilcConfig.to_dict` of the run that wrote the state (informative).
    law : ModelLawState
        The model-based law's memory (scales, regression sums, the last map).
    """

    power: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    learned: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, dtype=bool))
    reference: Optional[float] = None
    last_layer: Optional[int] = None
    grid: Optional[VoxelGrid] = None
    config: Dict = dataclasses.field(default_factory=dict)
    law: ModelLawState = dataclasses.field(default_factory=ModelLawState)

    @property
    def table_layer(self) -> int:
        """Layer the current table is for (``last_layer + 1``, or 0)."""
        return 0 if self.last_layer is None else self.last_layer + 1

    def to_dict(self) -> Dict:
        """JSON-serialisable dict (floats round-trip exactly)."""
        return {
            'version': _STATE_VERSION,
            'last_layer': self.last_layer,
            'table_layer': self.table_layer,
            'reference': self.reference,
            'grid': None if self.grid is None else self.grid.to_dict(),
            'power': [float(v) for v in np.asarray(self.power, dtype=np.float64)],
            'learned': [bool(v) for v in np.asarray(self.learned, dtype=bool)],
            'config': self.config,
            'law': self.law.to_dict(),
        }

    @classmethod
    def from_dict(cls, data: Dict) -> 'SilcState':
        """Inverse of :meth:`to_dict`; raises ``ValueError`` on an inconsistent state."""
        version = data.get('version')
        if version not in _READABLE_VERSIONS:
            raise ValueError(f'SILC state version must be one of {_READABLE_VERSIONS}, got '
                             f'{version!r}')
        grid = None if data.get('grid') is None else VoxelGrid.from_dict(data['grid'])
        power = np.asarray(data['power'], dtype=np.float64)
        learned = np.asarray(data['learned'], dtype=bool)
        sizes = (0,) if grid is None else (0, grid.num_voxels)
        if power.shape != learned.shape or power.size not in sizes:
            raise ValueError('SILC state power, learned and grid sizes do not agree')
        if not np.all(np.isfinite(power)):
            raise ValueError('SILC state power table must be finite')
        ref = data.get('reference')
        last = data.get('last_layer')
        return cls(power=power, learned=learned, reference=None if ref is None else float(ref),
                   last_layer=None if last is None else int(last), grid=grid,
                   config=dict(data.get('config') or {}),
                   law=ModelLawState.from_dict(data.get('law')))

    def save(self, path: Union[str, Path]) -> Path:
        """Write the state as JSON atomically (temp file, fsync, ``os.replace``)."""
        text = json.dumps(self.to_dict(), indent=1, allow_nan=False).encode()
        return atomic_write(path, lambda f: f.write(text))

    @classmethod
    def load(cls, path: Union[str, Path]) -> 'SilcState':
        """Read a state written by :meth:`save`."""
        return cls.from_dict(json.loads(Path(path).read_text()))


# --------------------------------------------------------------------------- results


@dataclasses.dataclass
class PowerTable:
    """A power table, the core side of ``pbf_interfaces/PowerTable``.

    Attributes
    ----------
    layer : int
        Layer the table is for.
    grid : VoxelGrid or None
        Its grid (None before the first map: a nominal table of unknown size).
    power : numpy.ndarray
        float64 powers [W], row-major, finite, within ``[min_power, max_power]``.
    learned : numpy.ndarray
        bool, voxels whose power was learned (others hold the nominal power).
    nominal_power, min_power, max_power : float
        [W].
    """

    layer: int
    grid: Optional[VoxelGrid]
    power: np.ndarray
    learned: np.ndarray
    nominal_power: float
    min_power: float
    max_power: float

    def message_power(self, nan_for_nominal: bool = False) -> np.ndarray:
        """float32 powers for ``PowerTable.power``; NaN (= nominal) where not learned."""
        out = np.asarray(self.power, dtype=np.float32).copy()
        if nan_for_nominal:
            out[~np.asarray(self.learned, dtype=bool)] = np.nan
        return out


@dataclasses.dataclass
class SilcUpdate:
    """Outcome of :meth:`SilcController.update`.

    Attributes
    ----------
    accepted : bool
        False when the map was rejected; then ``table`` is the unchanged current table.
    reason : str
        Why the map was rejected ('' when accepted).
    map_layer : int
        Layer of the map.
    table : PowerTable
        The table to publish (for ``map_layer + 1`` when accepted).
    controlled : bool
        True when the law was applied (control started and a reference known).
    reference : float or None
        y_d used.
    num_measured : int
        Part voxels with a finite value.
    num_invalid : int
        Part voxels (or, without a part mask, voxels) holding +-inf.
    error_rms : float
        RMS of ``y_d - y_s`` over the measured voxels (NaN if none or no reference).
    max_abs_change : float
        Largest ``|u(l+1) - u(l)|`` [W].
    note : str
        Informative text (e.g. how the reference was found).
    """

    accepted: bool
    reason: str
    map_layer: int
    table: PowerTable
    controlled: bool = False
    reference: Optional[float] = None
    num_measured: int = 0
    num_invalid: int = 0
    error_rms: float = math.nan
    max_abs_change: float = 0.0
    note: str = ''


# --------------------------------------------------------------------------- controller


class SilcController:
    """SILC law with limits, reference selection, rejection rules and a saved state.

    Parameters
    ----------
    config : SilcConfig, optional
        Parameters; default ``SilcConfig()``.
    grid : VoxelGrid, optional
        The build-plate grid; if None, the grid of the first accepted map.
    state : SilcState, optional
        State to resume from (e.g. :meth:`SilcState.load`).

    Raises
    ------
    ValueError
        If ``grid`` and the state's grid disagree.
    """

    def __init__(self, config: Optional[SilcConfig] = None, grid: Optional[VoxelGrid] = None,
                 state: Optional[SilcState] = None) -> None:
        """Set up the controller; see the class docstring."""
        self.config = SilcConfig() if config is None else config
        st = SilcState() if state is None else state
        if grid is not None and st.grid is not None and not grids_match(grid, st.grid):
            raise ValueError(f'grid {grid} does not match the state grid {st.grid}')
        if st.grid is None and grid is not None:
            st.grid = grid
        if st.grid is not None and st.power.size == 0:
            st.power = np.full(st.grid.num_voxels, self.config.nominal_power)
            st.learned = np.zeros(st.grid.num_voxels, dtype=bool)
        if not self.config.auto_reference:
            st.reference = self.config.reference
        st.config = self.config.to_dict()
        self._state = st

    @classmethod
    def resume(cls, state_dir: Union[str, Path], config: Optional[SilcConfig] = None,
               grid: Optional[VoxelGrid] = None) -> 'SilcController':
        """Load ``<state_dir>/silc_state.json`` if present, else start a fresh controller."""
        path = Path(state_dir) / STATE_FILENAME
        state = SilcState.load(path) if path.exists() else None
        return cls(config, grid, state)

    def save(self, state_dir: Union[str, Path]) -> Path:
        """Write the state atomically to ``<state_dir>/silc_state.json``."""
        return self._state.save(Path(state_dir) / STATE_FILENAME)

    @property
    def state(self) -> SilcState:
        """Return the live controller state; do not modify it."""
        return self._state

    @property
    def scales(self) -> Optional[Tuple[float, float]]:
        """``(k_own, k_carried)`` the model law holds [px/W, px/K] (None for the P-type)."""
        law = self._state.law
        if self.config.law != 'model' or law.k_own is None:
            return None
        return (law.k_own, law.k_carried)

    def table(self) -> PowerTable:
        """Return the current table, for layer ``state.table_layer``."""
        st = self._state
        c = self.config
        return PowerTable(layer=st.table_layer, grid=st.grid, power=st.power.copy(),
                          learned=st.learned.copy(), nominal_power=c.nominal_power,
                          min_power=c.min_power, max_power=c.max_power)

    def _reject(self, layer: int, reason: str) -> SilcUpdate:
        return SilcUpdate(accepted=False, reason=reason, map_layer=layer, table=self.table(),
                          reference=self._state.reference)

    def _auto_reference(self, y_s: np.ndarray, part: np.ndarray, valid: np.ndarray,
                        grid: VoxelGrid) -> Tuple[Optional[float], str]:
        inner = regions.interior_mask(part, self.config.interior_depth,
                                      shape=(grid.ny, grid.nx)) & valid
        if inner.any():
            return float(np.median(y_s[inner])), \
                f'auto reference: median of {int(inner.sum())} interior voxels'
        if valid.any():
            return float(np.median(y_s[valid])), \
                f'auto reference: no interior voxel, median of {int(valid.sum())} part voxels'
        return None, 'auto reference: no measured voxel, table kept'

    def update(self, layer: int, y_s: np.ndarray, grid: Optional[VoxelGrid] = None,
               part_mask: Optional[np.ndarray] = None,
               models: Optional[Callable[[int], Optional['LayerControlModel']]] = None
               ) -> SilcUpdate:
        """Learn the table of layer ``layer + 1`` from the voxel map of ``layer``.

        Parameters
        ----------
        layer : int
            Layer of the map.
        y_s : array_like
            Voxel map, row-major ``(num_voxels,)`` or ``(ny, nx)``; NaN = no sample.
        grid : VoxelGrid, optional
            Grid of the map (``VoxelMap.grid``); must match the controller's.
        part_mask : array_like of bool, optional
            Voxels of the part in this layer, row-major or ``(ny, nx)``; default
            the voxels with a finite value. Used for the 'auto' reference and to
            ignore values outside the part.
        models : callable, optional
            ``models(l)``: the control model of layer ``l``'s path
            (:func:`pbf_core.control_model.layer_model`), or None when unknown. The
            model-based law needs it for this layer and the next; without it (or when it
            returns None for this layer) the update is the P-type one, and the note says so.

        Returns
        -------
        SilcUpdate
            ``accepted`` and the table to publish, or the reason for rejection.
        """
        st = self._state
        c = self.config
        if not _is_int(layer) or layer < 0:
            return self._reject(-1, f'invalid layer {layer!r}: must be an integer >= 0')
        layer = int(layer)
        if st.last_layer is not None and layer < st.last_layer:
            return self._reject(layer, f'old layer {layer}: last accepted layer is '
                                       f'{st.last_layer}')
        if st.last_layer is not None and layer == st.last_layer:
            return self._reject(layer, f'duplicate layer {layer}: already learned')
        g = st.grid
        if grid is not None and g is not None and not grids_match(grid, g):
            return self._reject(layer, f'grid mismatch: map grid {grid} is not the '
                                       f'controller grid {g}')
        if g is None:
            g = grid
        if g is None:
            return self._reject(layer, 'grid unknown: give the map grid')
        try:
            y = np.asarray(y_s, dtype=np.float64).ravel()
        except (TypeError, ValueError):
            return self._reject(layer, 'map values are not numbers')
        if y.size != g.num_voxels:
            return self._reject(layer, f'map has {y.size} values, grid has '
                                       f'{g.num_voxels} voxels')
        if part_mask is None:
            part = np.isfinite(y) | np.isinf(y)
        else:
            part = np.asarray(part_mask, dtype=bool).ravel()
            if part.size != g.num_voxels:
                return self._reject(layer, f'part mask has {part.size} values, grid has '
                                           f'{g.num_voxels} voxels')
        if st.grid is None:
            st.grid = g
        if st.power.size != g.num_voxels:
            st.power = np.full(g.num_voxels, c.nominal_power)
            st.learned = np.zeros(g.num_voxels, dtype=bool)

        valid = part & np.isfinite(y)
        num_invalid = int(np.count_nonzero(part & np.isinf(y)))
        old = st.power
        note = ''
        controlled = False
        error_rms = math.nan
        target = np.full(g.num_voxels, np.nan)
        reference = st.reference
        model_now = models(layer) if (c.law == 'model' and models is not None) else None
        if layer + 1 < c.start_layer:
            target[:] = c.nominal_power
            note = f'open loop: control starts at layer {c.start_layer}'
            if model_now is not None:       # the open-loop maps teach the model's scales
                law = model_update(st.law, c.law_settings(), layer,
                                   np.where(valid, y, np.nan), valid, old, model_now, None,
                                   None, control=False)
                note = f'{note}; {law.note}'
        else:
            if reference is None:
                reference, note = self._auto_reference(y, part, valid, g)
            if reference is not None and valid.any():
                with np.errstate(over='ignore', invalid='ignore'):
                    e = np.where(valid, reference - np.where(valid, y, 0.0), 0.0)
                    error_rms = float(np.sqrt(np.mean(e[valid] ** 2)))
                if model_now is not None:
                    law = model_update(st.law, c.law_settings(), layer,
                                       np.where(valid, y, np.nan), valid, old, model_now,
                                       models(layer + 1), reference, control=True)
                    target = law.target
                    controlled = law.controlled
                    note = f'{note}; {law.note}' if note else law.note
                else:
                    with np.errstate(over='ignore', invalid='ignore'):
                        du = self._lowpass(c.gamma * e, valid, g)
                        target = np.where(valid, old + du, np.nan)
                    controlled = True
                    if c.law == 'model':
                        note = (f'{note}; ' if note else '') + (
                            f'model law: no model of layer {layer}, P-type step')
        new = limit_power(old, target, c.min_power, c.max_power, c.max_change)
        st.power = new
        if controlled:
            st.learned = st.learned | (np.isfinite(target) & part)
        st.reference = reference
        st.last_layer = layer
        return SilcUpdate(
            accepted=True, reason='', map_layer=layer, table=self.table(),
            controlled=controlled, reference=reference,
            num_measured=int(np.count_nonzero(valid)), num_invalid=num_invalid,
            error_rms=error_rms, max_abs_change=float(np.max(np.abs(new - old), initial=0.0)),
            note=note)

    def _lowpass(self, du: np.ndarray, valid: np.ndarray, grid: VoxelGrid) -> np.ndarray:
        """Normalised Gaussian smoothing of the update over the measured voxels."""
        sigma = self.config.lowpass_sigma
        if sigma <= 0:
            return du
        shape = (grid.ny, grid.nx)
        w = valid.reshape(shape).astype(np.float64)
        with np.errstate(over='ignore', invalid='ignore'):
            d = np.clip(np.where(valid, du, 0.0), -1e12, 1e12).reshape(shape)
            num = ndimage.gaussian_filter(d * w, sigma, mode='constant')
            den = ndimage.gaussian_filter(w, sigma, mode='constant')
            out = np.where(den > 1e-12, num / np.maximum(den, 1e-300), d).ravel()
        return np.where(valid & np.isfinite(out), out, 0.0)
