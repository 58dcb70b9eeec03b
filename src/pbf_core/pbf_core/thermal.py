"""Finite-difference conduction model of the paper, Section II (Eq. Heat_FD, Eq. system).

Units: mm, s, W, J, K; temperatures are rises above ambient (ambient = substrate = 0).

Grid and state
--------------
The window holds the top ``L`` layers of the part, ``N1 x N2 x L`` elements of
``dx x dy x dz`` (``dz`` = layer thickness). Element ``(d1, d2, d3)`` (0-based) covers
``[ox + d1 dx, ox + (d1 + 1) dx) x [oy + d2 dy, ...)``; ``d3 = 0`` is the bottom (oldest)
layer of the window and ``d3 = L - 1`` the top layer, the one being scanned. The state is
``x = V(T)`` with the paper's vectorisation (Eq. Vectorize)

* paper (1-based): ``phi(d1, d2, d3) = d1 + (d2 - 1) N1 + (d3 - 1) N1 N2``,
  inverse by Eq. InvVectorize (ceilings);
* code (0-based): ``phi(d1, d2, d3) = d1 + d2 N1 + d3 N1 N2``, i.e. ``T.ravel(order='F')``
  for ``T`` of shape ``(N1, N2, L)``; the top layer is the last ``N1 N2`` entries.

Boundaries: adiabatic on the sides and on the top surface; at the bottom the substrate
temperature 0 sits one ``dz`` below the centre of the bottom element (the layer that left the
window "becomes part of the bottom boundary", Fig. const), which is Eq. Heat_FD with
``T_{d1, d2, 0} = 0``: a slab of effective depth ``H = (L + 1/2) dz``. ``bottom='adiabatic'``
closes that face too (energy tests, semi-infinite-solid checks, the fast-cooling study).

Cells may have their own thicknesses in z (``thickness``, bottom first; e.g. one 40-um top
layer over cells growing ~1.6x, :func:`pbf_core.plant.graded_cells`); a uniform ``thickness``
is the uniform mesh. Each element is solid or powder (``mask``, per layer); powder is a
low-conductivity material (``powder_mode='material'``) or removed (``'excluded'``: zero
capacity and conductance, the laser deposits nothing on it). The face conductance between two
elements is the harmonic mean of their conductivities, ``k_face * area / distance``.

Time discretisation
-------------------
``scheme='explicit'`` (default): forward-Euler sub-steps of ``h = dt / m``, with ``m`` the
smallest integer such that ``h <= min_e C_e / sum_f G_ef``, so that every entry of the
sub-step matrix ``S = I + h C^-1 G`` is non-negative: stable, positive (``A, B, D_L >= 0``),
energy-conserving with adiabatic faces, first order in ``h`` at the diffusive limit. Pass
``substeps`` (a multiple of :attr:`ThermalModel.min_substeps`) for more.
``scheme='implicit'``: backward Euler with ``m`` sub-steps (default 1), a sparse LU of
``C - h G``; unconditionally stable, positive, conserving, first order in time.

The input is held over the sample period (zero-order hold): ``u_t(n)`` is the laser power
[W]; ``absorptivity`` of it enters the top layer, spread by the mask ``h(n)`` (Eq. ut2u; ``h``
sums to 1). One sample period is ``x(n+1) = A x(n) + B h(n) u_t(n)`` with ``A = S^m`` and
``B = sum_s S^s h C^-1 eta`` (explicit), exposed as
:class:`scipy.sparse.linalg.LinearOperator`; :meth:`ThermalModel.sparse_A` and
:meth:`ThermalModel.sparse_B` assemble them when needed. :meth:`ThermalModel.step_sparse` is
:meth:`ThermalModel.step` without the input checks, into caller-owned scratch; with a float32
state it runs on the sub-step matrix stored by diagonals. Accuracy and speed figures:
``docs/design-notes.md``, "Thermal model".
"""

from __future__ import annotations

from dataclasses import dataclass
import functools
import math
from typing import Optional, Sequence, Tuple, Union

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.special import erf

try:                                    # y += A x into a given y (no allocation)
    from scipy.sparse._sparsetools import csr_matvec as _csr_matvec
    from scipy.sparse._sparsetools import dia_matvec as _dia_matvec
except ImportError:                     # pragma: no cover - other scipy layouts
    _csr_matvec = None
    _dia_matvec = None


def _matvec_into(a: sp.csr_matrix, x: np.ndarray, y: np.ndarray) -> None:
    """Set ``y = a @ x`` for a CSR matrix ``a``, in place (scipy's kernel when available)."""
    if _csr_matvec is not None:
        y.fill(0.0)
        _csr_matvec(a.shape[0], a.shape[1], a.indptr, a.indices, a.data, x, y)
    else:
        y[:] = a @ x


__all__ = [
    'BOTTOM_CONDITIONS',
    'MASK_KINDS',
    'MEASUREMENT_KINDS',
    'Material',
    'POWDER_316L',
    'POWDER_MODES',
    'SCHEMES',
    'STEEL',
    'ThermalModel',
    'devectorize',
    'phi',
    'phi_inv',
    'phi_inv_paper',
    'phi_paper',
    'vectorize',
]

_F32_ONE = np.float32(1.0)
_F32_ZERO = np.float32(0.0)
SCHEMES = ('explicit', 'implicit')
POWDER_MODES = ('material', 'excluded')
BOTTOM_CONDITIONS = ('substrate', 'adiabatic')
MASK_KINDS = ('point', 'distributed', 'gaussian')
MEASUREMENT_KINDS = ('surface_sum', 'last_laser')
RESET_KINDS = ('ambient', 'none')


@dataclass(frozen=True)
class Material:
    """Thermal properties in model units.

    Attributes
    ----------
    name : str
        Label.
    conductivity : float
        ``k`` [W/(mm K)].
    diffusivity : float
        ``alpha`` [mm^2/s].
    source : str
        Where the numbers come from.
    """

    name: str
    conductivity: float
    diffusivity: float
    source: str = ''

    def __post_init__(self):
        for attr in ('conductivity', 'diffusivity'):
            v = getattr(self, attr)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f'{attr} must be a positive finite number, got {v!r}')

    @property
    def volumetric_heat_capacity(self) -> float:
        """``rho c = k / alpha`` [J/(mm^3 K)]."""
        return self.conductivity / self.diffusivity

    @classmethod
    def from_si(cls, name: str, conductivity: float, diffusivity: float,
                source: str = '') -> 'Material':
        """Build from SI values: ``conductivity`` [W/(m K)], ``diffusivity`` [m^2/s]."""
        return cls(name, conductivity * 1e-3, diffusivity * 1e6, source)


STEEL = Material.from_si(
    'solid steel (paper)', 33.5, 6e-6,
    'paper, Section IV: k = 33.5 W/(m K), alpha = 6e-6 m^2/s; rho c = k/alpha = 5.58 MJ/(m^3 K)')

_POWDER_PACKING = 0.55
POWDER_316L = Material.from_si(
    '316L powder (assumed)', 0.25,
    0.25 / (_POWDER_PACKING * STEEL.volumetric_heat_capacity * 1e9),
    'assumption: k = 0.25 W/(m K), inside the 0.1-0.3 W/(m K) range reported for loose '
    'stainless-steel powder in argon/nitrogen; rho c = 0.55 (packing) x the solid steel '
    'rho c above, so alpha = 8.1e-8 m^2/s')


# ----------------------------------------------------------------------------- phi

def _check_shape(shape) -> Tuple[int, int, int]:
    try:
        n1, n2, n3 = (int(v) for v in shape)
        ok = all(int(v) == v for v in shape)
    except (TypeError, ValueError):
        raise ValueError(f'shape must be three positive integers (N1, N2, L), got {shape!r}')
    if not ok or min(n1, n2, n3) < 1:
        raise ValueError(f'shape must be three positive integers (N1, N2, L), got {shape!r}')
    return n1, n2, n3


def phi(d1, d2, d3, shape) -> np.ndarray:
    """0-based vector index ``d1 + d2 N1 + d3 N1 N2`` of element ``(d1, d2, d3)``."""
    n1, n2, n3 = _check_shape(shape)
    d1, d2, d3 = (np.asarray(v) for v in (d1, d2, d3))
    if (np.any(d1 < 0) or np.any(d1 >= n1) or np.any(d2 < 0) or np.any(d2 >= n2)
            or np.any(d3 < 0) or np.any(d3 >= n3)):
        raise ValueError(f'index outside 0-based ranges of shape {(n1, n2, n3)}')
    return d1 + d2 * n1 + d3 * n1 * n2


def phi_inv(index, shape) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`phi` (0-based): ``(d1, d2, d3)``."""
    n1, n2, n3 = _check_shape(shape)
    index = np.asarray(index)
    if np.any(index < 0) or np.any(index >= n1 * n2 * n3):
        raise ValueError(f'index must lie in 0 .. {n1 * n2 * n3 - 1}')
    d3, rest = np.divmod(index, n1 * n2)
    d2, d1 = np.divmod(rest, n1)
    return d1, d2, d3


def phi_paper(d1, d2, d3, shape) -> np.ndarray:
    """Return the paper's Eq. Vectorize, 1-based: ``d1 + (d2 - 1) N1 + (d3 - 1) N1 N2``."""
    n1, n2, _ = _check_shape(shape)
    return np.asarray(d1) + (np.asarray(d2) - 1) * n1 + (np.asarray(d3) - 1) * n1 * n2


def phi_inv_paper(dhat, shape) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return the paper's Eq. InvVectorize, 1-based, with its ceilings (integer exact)."""
    n1, n2, _ = _check_shape(shape)
    dhat = np.asarray(dhat, dtype=np.int64)
    d3 = -(-dhat // (n1 * n2))
    d2 = -(-(dhat - (d3 - 1) * n1 * n2) // n1)
    d1 = dhat - (d2 - 1) * n1 - (d3 - 1) * n1 * n2
    return d1, d2, d3


def vectorize(field: np.ndarray) -> np.ndarray:
    """``V``: a ``(N1, N2, L)`` field to the state vector (``order='F'``)."""
    field = np.asarray(field)
    if field.ndim != 3:
        raise ValueError(f'field must be 3-D (N1, N2, L), got shape {field.shape}')
    return field.ravel(order='F')


def devectorize(x: np.ndarray, shape) -> np.ndarray:
    """``V^-1``: a state vector to the ``(N1, N2, L)`` field."""
    n1, n2, n3 = _check_shape(shape)
    x = np.asarray(x)
    if x.shape != (n1 * n2 * n3,):
        raise ValueError(f'x must have shape ({n1 * n2 * n3},), got {x.shape}')
    return x.reshape((n1, n2, n3), order='F')


# ----------------------------------------------------------------------------- assembly

def _harmonic(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    s = a + b
    return np.divide(2.0 * a * b, s, out=np.zeros_like(s), where=s > 0)


def assemble_conductance(gx: np.ndarray, gy: np.ndarray, gz: np.ndarray,
                         sink: np.ndarray) -> sp.csr_matrix:
    """Symmetric conductance matrix ``G`` [W/K] of a box of elements.

    ``gx`` ``(n1-1, n2, n3)``, ``gy`` ``(n1, n2-1, n3)``, ``gz`` ``(n1, n2, n3-1)`` are face
    conductances, ``sink`` ``(n1, n2, n3)`` the conductance of each element to a 0 K node.
    ``(G x)_e`` is the net heat flow into element ``e``; states are in ``phi`` order.
    """
    n1, n2, n3 = sink.shape
    n = n1 * n2 * n3
    idx = np.arange(n).reshape((n1, n2, n3), order='F')
    rows, cols, vals = [], [], []
    diag = -np.asarray(sink, dtype=float).ravel(order='F').copy()
    for g, a, b in ((gx, idx[:-1], idx[1:]), (gy, idx[:, :-1], idx[:, 1:]),
                    (gz, idx[:, :, :-1], idx[:, :, 1:])):
        if g.size == 0:
            continue
        gf = g.ravel(order='F')
        af = a.ravel(order='F')
        bf = b.ravel(order='F')
        keep = gf > 0
        gf, af, bf = gf[keep], af[keep], bf[keep]
        rows += [af, bf]
        cols += [bf, af]
        vals += [gf, gf]
        np.subtract.at(diag, af, gf)
        np.subtract.at(diag, bf, gf)
    rows.append(np.arange(n))
    cols.append(np.arange(n))
    vals.append(diag)
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(n, n))


def _positive_finite(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f'{name} must be a positive finite number, got {value!r}')
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f'{name} must be a positive finite number, got {value!r}')
    return v


def _choice(name: str, value, choices) -> str:
    if value not in choices:
        raise ValueError(f'{name} must be one of {choices}, got {value!r}')
    return value


# ----------------------------------------------------------------------------- model

class ThermalModel:
    """Conduction model of the top ``L`` layers for one sample period (Eq. system).

    Parameters
    ----------
    shape : (int, int, int)
        ``(N1, N2, L)`` elements.
    spacing : (float, float, float)
        ``(dx, dy, dz)`` [mm]; ``dz`` is the layer thickness.
    dt : float
        Sample period [s] (1 / camera rate).
    material : Material
        Solid material (default :data:`STEEL`).
    mask : array_like of bool, optional
        ``True`` = solid, ``False`` = powder; shape ``(N1, N2)`` (all layers alike) or
        ``(N1, N2, L)``. Default: all solid.
    powder : Material
        Powder material when ``powder_mode == 'material'`` (default :data:`POWDER_316L`).
    powder_mode : {'material', 'excluded'}
        Powder as a low-conductivity material, or removed from the model.
    bottom : {'substrate', 'adiabatic'}
        Bottom boundary: substrate at 0 K one ``dz`` below the bottom element centres, or
        adiabatic.
    scheme : {'explicit', 'implicit'}
        Forward-Euler sub-steps at the positivity limit (default) or backward Euler.
    substeps : int, optional
        Sub-steps per sample. Explicit: default and minimum is the stability count
        :attr:`min_substeps`. Implicit: default 1.
    absorptivity : float
        Fraction of the laser power absorbed, in ``(0, 1]`` (default 1: ``u_t`` is absorbed
        power).
    origin : (float, float)
        ``(x, y)`` [mm] of the corner of element ``(0, 0)``.
    thickness : sequence of float, optional
        Graded mesh in z: the ``L`` cell thicknesses [mm], bottom (``d3 = 0``) first.
        Default: every cell ``dz`` thick (the uniform mesh above, unchanged). With a graded
        mesh the vertical face conductance is the series one, ``dx dy / (t_a / (2 k_a) +
        t_b / (2 k_b))`` (the harmonic mean for equal cells), and the substrate sits
        ``(t_0 + dz) / 2`` below the bottom cell's centre (the centre of the layer under the
        window, as in the uniform case). :meth:`recoat_shift` shifts by one cell.
    """

    def __init__(self, shape: Sequence[int], spacing: Sequence[float], dt: float,
                 material: Material = STEEL, mask: Optional[np.ndarray] = None,
                 powder: Material = POWDER_316L, powder_mode: str = 'material',
                 bottom: str = 'substrate', scheme: str = 'explicit',
                 substeps: Optional[int] = None, absorptivity: float = 1.0,
                 origin: Sequence[float] = (0.0, 0.0),
                 thickness: Optional[Sequence[float]] = None):
        self.shape = _check_shape(shape)
        n1, n2, n3 = self.shape
        try:
            dx, dy, dz = (float(v) for v in spacing)
        except (TypeError, ValueError):
            raise ValueError(f'spacing must be three positive lengths (dx, dy, dz) in mm, '
                             f'got {spacing!r}')
        for name, v in (('spacing[0] (dx)', dx), ('spacing[1] (dy)', dy),
                        ('spacing[2] (dz)', dz)):
            _positive_finite(name, v)
        self.spacing = (dx, dy, dz)
        self.dt = _positive_finite('dt', dt)
        if not isinstance(material, Material):
            raise ValueError('material must be a pbf_core.thermal.Material')
        if not isinstance(powder, Material):
            raise ValueError('powder must be a pbf_core.thermal.Material')
        self.material = material
        self.powder = powder
        self.powder_mode = _choice('powder_mode', powder_mode, POWDER_MODES)
        self.bottom = _choice('bottom', bottom, BOTTOM_CONDITIONS)
        self.scheme = _choice('scheme', scheme, SCHEMES)
        self.absorptivity = _positive_finite('absorptivity', absorptivity)
        if self.absorptivity > 1:
            raise ValueError(f'absorptivity must lie in (0, 1], got {absorptivity!r}')
        try:
            ox, oy = (float(v) for v in origin)
        except (TypeError, ValueError):
            raise ValueError(f'origin must be two finite coordinates (x, y) in mm, '
                             f'got {origin!r}')
        if not (math.isfinite(ox) and math.isfinite(oy)):
            raise ValueError(f'origin must be two finite coordinates (x, y) in mm, '
                             f'got {origin!r}')
        self.origin = (ox, oy)
        self.thickness = None
        if thickness is not None:
            try:
                tz = np.array([float(v) for v in thickness])
            except (TypeError, ValueError):
                raise ValueError(f'thickness must be {n3} positive lengths in mm, '
                                 f'got {thickness!r}')
            if tz.shape != (n3,) or not np.all(np.isfinite(tz)) or np.any(tz <= 0):
                raise ValueError(f'thickness must be {n3} positive lengths in mm, '
                                 f'got {thickness!r}')
            self.thickness = tz

        if mask is None:
            solid = np.ones(self.shape, dtype=bool)
        else:
            m = np.asarray(mask)
            if m.dtype.kind == 'f' and np.any(~np.isfinite(m)):
                raise ValueError('mask must be boolean (True = solid), it holds NaN')
            if m.shape == (n1, n2):
                m = np.repeat(m[:, :, None], n3, axis=2)
            if m.shape != self.shape:
                raise ValueError(f'mask must have shape {(n1, n2)} or {self.shape}, '
                                 f'got {np.asarray(mask).shape}')
            solid = m.astype(bool)
        if not solid.any():
            raise ValueError('mask must mark at least one solid element (True); it is empty')
        if substeps is not None and (isinstance(substeps, bool) or not isinstance(
                substeps, (int, np.integer)) or substeps < 1):
            raise ValueError(f'substeps must be a positive integer or None, got {substeps!r}')
        self._substeps_arg = None if substeps is None else int(substeps)
        self.solid = solid
        self._build(solid)

    # ------------------------------------------------------------------ construction
    def _build(self, solid: np.ndarray) -> None:
        n1, n2, n3 = self.shape
        dx, dy, dz = self.spacing
        vol = dx * dy * dz
        if self.powder_mode == 'material':
            kf = np.where(solid, self.material.conductivity, self.powder.conductivity)
            rc = np.where(solid, self.material.volumetric_heat_capacity,
                          self.powder.volumetric_heat_capacity)
        else:
            kf = np.where(solid, self.material.conductivity, 0.0)
            rc = np.where(solid, self.material.volumetric_heat_capacity, 0.0)
        self.active = rc > 0
        if self.thickness is None:
            self.cap_field = rc * vol
            self.gx = _harmonic(kf[:-1], kf[1:]) * (dy * dz / dx)
            self.gy = _harmonic(kf[:, :-1], kf[:, 1:]) * (dx * dz / dy)
            self.gz = _harmonic(kf[:, :, :-1], kf[:, :, 1:]) * (dx * dy / dz)
            self.sink_field = np.zeros(self.shape)
            if self.bottom == 'substrate':
                self.sink_field[:, :, 0] = kf[:, :, 0] * (dx * dy / dz)
        else:
            tz = self.thickness
            self.cap_field = rc * (dx * dy) * tz
            self.gx = _harmonic(kf[:-1], kf[1:]) * (dy * tz / dx)
            self.gy = _harmonic(kf[:, :-1], kf[:, 1:]) * (dx * tz / dy)
            # series resistance of the two half cells
            ka, kb = kf[:, :, :-1], kf[:, :, 1:]
            res = tz[:-1] * kb + tz[1:] * ka
            self.gz = np.divide(2.0 * ka * kb * (dx * dy), res, out=np.zeros_like(res),
                                where=(ka > 0) & (kb > 0))
            self.sink_field = np.zeros(self.shape)
            if self.bottom == 'substrate':
                self.sink_field[:, :, 0] = kf[:, :, 0] * (dx * dy / (0.5 * (tz[0] + dz)))
        cap = self.cap_field.ravel(order='F')
        self.capacity = cap
        act = self.active.ravel(order='F')
        self._act = act
        self.inv_capacity = np.divide(1.0, cap, out=np.zeros_like(cap), where=act)
        outflow = self.sink_field.copy()
        for g, axis in ((self.gx, 0), (self.gy, 1), (self.gz, 2)):
            lo = [slice(None)] * 3
            hi = [slice(None)] * 3
            lo[axis] = slice(None, -1)
            hi[axis] = slice(1, None)
            outflow[tuple(lo)] += g
            outflow[tuple(hi)] += g
        self.outflow = outflow.ravel(order='F')
        """Conductance of each element to its neighbours and the substrate [W/K] (``-diag G``)."""
        with np.errstate(divide='ignore'):
            lim = np.where(act & (self.outflow > 0),
                           cap / np.where(self.outflow > 0, self.outflow, 1.0), np.inf)
        self.max_substep = float(lim.min())
        self.min_substeps = max(1, int(math.ceil(self.dt / self.max_substep * (1 - 1e-12))))
        n = self.num_states
        top = np.arange(n1 * n2) + (n3 - 1) * n1 * n2
        self.top_indices = top
        if self.scheme == 'explicit':
            m = self.min_substeps if self._substeps_arg is None else self._substeps_arg
            if m < self.min_substeps:
                raise ValueError(f'substeps must be >= {self.min_substeps} for the explicit '
                                 f'scheme at this mesh and dt (stability/positivity), got {m}')
        else:
            m = 1 if self._substeps_arg is None else self._substeps_arg
        self.substeps = m
        self.substep = self.dt / m
        # absorbed power [W] per top element -> source in K/s
        self._src_scale = self.absorptivity * self.inv_capacity[top]
        self.A = spla.LinearOperator((n, n), matvec=self.apply_A, matmat=self.apply_A,
                                     dtype=float)
        self.B = spla.LinearOperator((n, n1 * n2), matvec=self.apply_B, matmat=self.apply_B,
                                     dtype=float)

    # ------------------------------------------------------------------ matrices (lazy)
    @functools.cached_property
    def G(self) -> sp.csr_matrix:
        """Conductance matrix [W/K] (:func:`assemble_conductance`), assembled on first use."""
        return assemble_conductance(self.gx, self.gy, self.gz, self.sink_field)

    @functools.cached_property
    def _S(self) -> Optional[sp.csr_matrix]:
        """Explicit sub-step matrix ``diag(active) + h C^-1 G`` (None for the implicit scheme)."""
        if self.scheme != 'explicit':
            return None
        s = sp.diags(self._act.astype(float)) + sp.diags(self.substep * self.inv_capacity) @ self.G
        s = sp.csr_matrix(s)
        s.eliminate_zeros()
        return s

    @functools.cached_property
    def _lu(self):
        """LU factors of the implicit scheme's matrix (None for the explicit scheme)."""
        if self.scheme == 'explicit':
            return None
        mat = sp.csr_matrix(sp.diags(self.capacity) - self.substep * self.G)
        act = self._act
        if np.any(~act):
            keep = sp.diags(act.astype(float))
            mat = keep @ mat @ keep + sp.diags((~act).astype(float))
        self._M = sp.csc_matrix(mat)
        return spla.splu(self._M)

    # ------------------------------------------------------------------ sizes
    @property
    def num_states(self) -> int:
        """``N1 N2 L``."""
        return self.shape[0] * self.shape[1] * self.shape[2]

    @property
    def num_inputs(self) -> int:
        """``N1 N2`` (top-layer elements, the length of a mask ``h``)."""
        return self.shape[0] * self.shape[1]

    @property
    def num_layers(self) -> int:
        """``L``."""
        return self.shape[2]

    def with_mask(self, mask: np.ndarray) -> 'ThermalModel':
        """Return the same model with another element mask (e.g. the next layer)."""
        return ThermalModel(self.shape, self.spacing, self.dt, self.material, mask,
                            self.powder, self.powder_mode, self.bottom, self.scheme,
                            self._substeps_arg, self.absorptivity, self.origin,
                            self.thickness)

    # ------------------------------------------------------------------ dynamics
    def _check_x(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if x.ndim not in (1, 2) or x.shape[0] != self.num_states:
            raise ValueError(f'x must have shape ({self.num_states},) or '
                             f'({self.num_states}, k), got {x.shape}')
        if not np.all(np.isfinite(x)):
            raise ValueError('x must be finite (it holds NaN or inf)')
        return x

    def _advance(self, x: np.ndarray, q_top: Optional[np.ndarray]) -> np.ndarray:
        """One sample period; ``q_top`` absorbed-power source per top element [W] or None."""
        src = None
        if q_top is not None:
            src = q_top * (self._src_scale if q_top.ndim == 1 else self._src_scale[:, None])
        top = self.top_indices
        if self._S is not None:
            h = self.substep
            for _ in range(self.substeps):
                x = self._S @ x
                if src is not None:
                    x[top] += h * src
            return x
        cap = self.capacity if x.ndim == 1 else self.capacity[:, None]
        for _ in range(self.substeps):
            rhs = cap * x
            if src is not None:
                rhs[top] += self.substep * src * (self.capacity[top] if src.ndim == 1
                                                  else self.capacity[top][:, None])
            x = self._lu.solve(np.ascontiguousarray(rhs))
        return x

    def apply_A(self, x: np.ndarray) -> np.ndarray:
        """Return ``A x``: one sample period with the laser off."""
        return self._advance(np.array(x, dtype=float), None)

    def apply_B(self, q: np.ndarray) -> np.ndarray:
        """``B q``: state after one period from 0 with top-layer laser power ``q`` [W]."""
        q = np.asarray(q, dtype=float)
        x = np.zeros((self.num_states,) + q.shape[1:])
        return self._advance(x, q)

    def step(self, x: np.ndarray, h: Optional[np.ndarray] = None,
             u: Union[float, np.ndarray] = 0.0) -> np.ndarray:
        """``x(n+1) = A x(n) + B h(n) u_t(n)`` (Eq. system with Eq. ut2u).

        Parameters
        ----------
        x : numpy.ndarray
            ``(num_states,)`` or ``(num_states, k)`` (k independent states).
        h : numpy.ndarray, optional
            Laser mask ``(N1 N2,)`` (see :meth:`laser_mask`), or ``(N1 N2, k)``.
        u : float or numpy.ndarray
            Laser power [W] held over the period (scalar or ``(k,)``).

        Returns
        -------
        numpy.ndarray
            The state one sample later (a new array).
        """
        x = self._check_x(x).copy()
        if h is None:
            return self._advance(x, None)
        h = np.asarray(h, dtype=float)
        if h.shape[0] != self.num_inputs or h.ndim > 2:
            raise ValueError(f'h must have shape ({self.num_inputs},) or '
                             f'({self.num_inputs}, k), got {h.shape}')
        u = np.asarray(u, dtype=float)
        if not np.all(np.isfinite(u)) or not np.all(np.isfinite(h)):
            raise ValueError('h and u must be finite (NaN or inf given)')
        q = h * u
        if q.ndim == 1 and x.ndim == 2:
            q = np.repeat(q[:, None], x.shape[1], axis=1)
        return self._advance(x, q)

    def step_sparse(self, x: np.ndarray, cols: Optional[np.ndarray] = None,
                    weights: Optional[np.ndarray] = None, u: float = 0.0,
                    work: Optional[np.ndarray] = None) -> np.ndarray:
        """Fast :meth:`step` of one state with the mask given by its non-zero entries.

        The same arithmetic as ``step(x, h, u)`` for ``h[cols] = weights`` (zero elsewhere),
        without the input checks; for loops that have checked their inputs once (the plant).

        Parameters
        ----------
        x : numpy.ndarray
            ``(num_states,)`` float64 state (not modified), or float32 for the single-
            precision path (see the module docstring; ``work`` then float32 too).
        cols : numpy.ndarray of int, optional
            Top-layer elements (``0 .. N1 N2 - 1``) where the mask is non-zero, distinct.
        weights : numpy.ndarray, optional
            The mask values there.
        u : float
            Laser power [W].
        work : numpy.ndarray, optional
            ``(2, num_states)`` scratch of ``x``'s dtype; the result is one of its rows (a
            view, so copy it before the next call with the same ``work``).

        Returns
        -------
        numpy.ndarray
            The state one sample later.
        """
        if self._S is not None and x.dtype == np.float32:
            src = None
            if cols is not None and len(cols) and u != 0.0:
                src = ((self.substep * float(u)) * (self._src_scale[cols] * weights)).astype(
                    np.float32)
            return self._run_dia(self._dia(None), self.substeps, x, self.top_indices[cols]
                                 if src is not None else None, src, work)
        if self._S is None:
            h = None
            if cols is not None and len(cols):
                h = np.zeros(self.num_inputs)
                h[cols] = weights
            return self.step(x, h, u)
        src = None
        if cols is not None and len(cols) and u != 0.0:
            at = self.top_indices[cols]
            src = (self.substep * float(u)) * (self._src_scale[cols] * weights)
        a = self._S
        n = self.num_states
        if work is None:
            work = np.empty((2, n))
        for s in range(self.substeps):
            y = work[s % 2]
            _matvec_into(a, x, y)
            if src is not None:
                y[at] += src
            x = y
        return x

    def cool(self, x: np.ndarray, duration: float,
             work: Optional[np.ndarray] = None) -> np.ndarray:
        """Laser-off evolution of one state over ``duration`` [s] (e.g. a jump's time).

        Explicit scheme: ``n = ceil(duration / max_substep)`` forward-Euler sub-steps of
        ``duration / n`` (each within the positivity limit, so the result stays >= 0 and
        conserves energy on adiabatic faces), with the sub-step matrices cached per
        ``(n, duration)``. Implicit scheme: one backward-Euler solve of a model of period
        ``duration``. No input checks (see :meth:`step_sparse`; ``work`` likewise).
        """
        duration = float(duration)
        if not duration > 0:
            return np.array(x, dtype=np.float32 if x.dtype == np.float32 else float)
        if self._S is not None and x.dtype == np.float32:
            n = max(1, int(math.ceil(duration / self.max_substep * (1 - 1e-12))))
            return self._run_dia(self._dia((n, round(duration, 12))), n, x, None, None, work)
        if self._S is None:
            m = ThermalModel(self.shape, self.spacing, duration, self.material, self.solid,
                             self.powder, self.powder_mode, self.bottom, 'implicit', 1,
                             self.absorptivity, self.origin, self.thickness)
            return m.step(x)
        n, _, a = self._cool_matrix(duration)
        m = self.num_states
        if work is None:
            work = np.empty((2, m))
        for s in range(n):
            y = work[s % 2]
            _matvec_into(a, x, y)
            x = y
        return x

    def _cool_matrix(self, duration: float):
        """Sub-step count, cache key and sub-step matrix of a laser-off ``duration``."""
        n = max(1, int(math.ceil(duration / self.max_substep * (1 - 1e-12))))
        key = (n, round(duration, 12))
        cache = self.__dict__.setdefault('_cool_cache', {})
        a = cache.get(key)
        if a is None:
            if len(cache) > 64:
                cache.clear()
            h = duration / n
            a = sp.csr_matrix(sp.diags(self._act.astype(float))
                              + sp.diags(h * self.inv_capacity) @ self.G)
            a.eliminate_zeros()
            cache[key] = a
        return n, key, a

    # float32 states run with an offset: the stored vector is z = x + c (c = 1 K), stepped as
    # z' = S z + c (1 - S 1) (exactly S x + c by linearity), so that no entry approaches the
    # float32 subnormal range (a state diffusing from 0 has entries down to 1e-40, which the
    # FPU handles ~40x slower); the absolute rounding is ~1e-7 K.
    _F32_OFFSET = 1.0

    def _dia(self, key):
        """float32 diagonal storage of the sub-step (``key`` None) or a cooling matrix.

        ``key`` is ``(n, duration)`` of a laser-off interval of ``n`` sub-steps. The
        sub-step matrix ``diag(active) + h C^-1 G`` is linear in ``h``: it is made from the
        stored diagonals of ``C^-1 G`` (no assembly per duration). Returns the matrix and its
        offset correction ``c (1 - S 1)``.
        """
        cache = self.__dict__.setdefault('_dia_cache', {})
        d = cache.get(key)
        if d is None:
            if len(cache) > 64:
                cache.clear()
            gen = self.__dict__.get('_dia_gen')
            if gen is None:
                m = sp.dia_matrix(sp.csr_matrix(sp.diags(self.inv_capacity) @ self.G))
                offs = m.offsets.astype(np.int32)
                data = np.zeros((len(offs), self.num_states))    # column j: entry (j - k, j)
                data[:, :m.data.shape[1]] = m.data
                if 0 not in offs:                   # pragma: no cover - no faces at all
                    offs = np.append(offs, np.int32(0))
                    data = np.vstack([data, np.zeros(data.shape[1])])
                gen = (offs, data, int(np.flatnonzero(offs == 0)[0]),
                       np.asarray(m @ np.ones(self.num_states)))
                self._dia_gen = gen
            offs, data, k0, rowsum = gen
            h = self.substep if key is None else key[1] / key[0]
            n = self.num_states
            act = self._act.astype(float)
            diags = h * data
            diags[k0, :n] += act
            dia = sp.dia_matrix((diags.astype(np.float32), offs), shape=(n, n))
            c = self._F32_OFFSET
            corr = (c * (1.0 - act) - (c * h) * rowsum).astype(np.float32)
            d = (dia, corr)
            cache[key] = d
        return d

    def _run_dia(self, d, count: int, x: np.ndarray, at, src, work) -> np.ndarray:
        """``count`` float32 sub-steps ``y = D x (+ src at at)`` into ``work`` (offset z)."""
        dia, corr = d
        n = dia.shape[0]
        if work is None:
            work = np.empty((2, n), dtype=np.float32)
        c = _F32_ONE * self._F32_OFFSET
        data, offsets = dia.data, dia.offsets
        nd, length = data.shape
        z = work[1]
        np.add(x, c, out=z)                         # x may be work[1] itself
        for s in range(count):
            y = work[s % 2]
            if _dia_matvec is not None:
                np.copyto(y, corr)
                _dia_matvec(n, n, nd, length, offsets, data, z, y)
            else:                                   # pragma: no cover
                np.add(dia @ z, corr, out=y)
            if src is not None:
                y[at] += src
            z = y
        z -= c
        np.maximum(z, _F32_ZERO, out=z)             # rounding below 0 (~1e-7 K)
        return z

    def energy(self, x: np.ndarray) -> Union[float, np.ndarray]:
        """Thermal energy ``sum_e C_e x_e`` [J] above ambient."""
        return self.capacity @ np.asarray(x, dtype=float)

    def sparse_A(self) -> sp.csr_matrix:
        """Assemble ``A`` for one sample period.

        Explicit: ``S^m``, exact and sparse (each element couples to neighbours up to ``m``
        faces away). Implicit: ``A`` is dense in principle; it is assembled column by column
        and only for ``num_states <= 5000``.
        """
        if self._S is not None:
            a = sp.identity(self.num_states, format='csr')
            for _ in range(self.substeps):
                a = self._S @ a
            return sp.csr_matrix(a)
        if self.num_states > 5000:
            raise ValueError('sparse_A of the implicit scheme is dense; num_states must be '
                             '<= 5000 (use apply_A / A instead)')
        return sp.csr_matrix(self.apply_A(np.eye(self.num_states)))

    def sparse_B(self) -> sp.csr_matrix:
        """Assemble ``B`` (``num_states x N1 N2``, W -> K) for one sample period."""
        n1n2 = self.num_inputs
        top = self.top_indices
        if self._S is not None:
            d = sp.csr_matrix((self.substep * self._src_scale, (top, np.arange(n1n2))),
                              shape=(self.num_states, n1n2))
            acc = d
            total = d
            for _ in range(self.substeps - 1):
                acc = self._S @ acc
                total = total + acc
            return sp.csr_matrix(total)
        if self.num_states > 5000:
            raise ValueError('sparse_B of the implicit scheme is dense; num_states must be '
                             '<= 5000 (use apply_B / B instead)')
        return sp.csr_matrix(self.apply_B(np.eye(n1n2)))

    # ------------------------------------------------------------------ laser masks
    def element_of(self, position: Sequence[float]) -> Tuple[int, int]:
        """Top-layer element ``(d1, d2)`` holding ``position`` (x, y) [mm]."""
        try:
            x, y = (float(v) for v in position)
        except (TypeError, ValueError):
            raise ValueError(f'position must be (x, y) in mm, got {position!r}')
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f'position must be finite (x, y) in mm, got {position!r}')
        d1 = int(math.floor((x - self.origin[0]) / self.spacing[0]))
        d2 = int(math.floor((y - self.origin[1]) / self.spacing[1]))
        if not (0 <= d1 < self.shape[0] and 0 <= d2 < self.shape[1]):
            raise ValueError(f'position {tuple(position)} mm lies outside the model window '
                             f'x in [{self.origin[0]}, '
                             f'{self.origin[0] + self.shape[0] * self.spacing[0]}), '
                             f'y in [{self.origin[1]}, '
                             f'{self.origin[1] + self.shape[1] * self.spacing[1]})')
        return d1, d2

    def laser_mask(self, position: Sequence[float], kind: str = 'point', *,
                   weights: Sequence[float] = (0.125, 0.75, 0.125), axis: str = 'x',
                   sigma: Optional[float] = None) -> np.ndarray:
        """Laser mask ``h`` (Eq. ut2u) over the top layer for a spot at ``position`` [mm].

        Parameters
        ----------
        position : (float, float)
            Laser position (x, y) [mm].
        kind : {'point', 'distributed', 'gaussian'}
            ``'point'``: all power in the element holding the spot (paper's first example).
            ``'distributed'``: ``weights`` over consecutive elements along ``axis`` centred on
            that element (the paper's 1/8, 3/4, 1/8).
            ``'gaussian'``: a Gaussian spot of standard deviation ``sigma`` [mm] integrated
            exactly over each element (``erf``), cut at 3 sigma.
        weights : sequence of float
            Odd-length non-negative weights for ``'distributed'``.
        axis : {'x', 'y'}
            Direction of the distributed weights.
        sigma : float
            Spot standard deviation [mm] for ``'gaussian'``.

        Returns
        -------
        numpy.ndarray
            ``(N1 N2,)``, summing to 1: weights falling outside the window are renormalised
            onto the elements inside. (With ``powder_mode='excluded'`` weight on excluded
            elements is lost power: the model has no element there.)
        """
        _choice('kind', kind, MASK_KINDS)
        d1, d2 = self.element_of(position)
        n1, n2, _ = self.shape
        h = np.zeros((n1, n2))
        if kind == 'point':
            h[d1, d2] = 1.0
        elif kind == 'distributed':
            w = np.asarray(weights, dtype=float)
            if (w.ndim != 1 or w.size % 2 == 0 or np.any(~np.isfinite(w)) or np.any(w < 0)
                    or w.sum() <= 0):
                raise ValueError('weights must be an odd number of non-negative finite values '
                                 f'with a positive sum, got {tuple(weights)!r}')
            _choice('axis', axis, ('x', 'y'))
            half = w.size // 2
            for k, wk in enumerate(w):
                off = k - half
                a, b = (d1 + off, d2) if axis == 'x' else (d1, d2 + off)
                if 0 <= a < n1 and 0 <= b < n2:
                    h[a, b] += wk
        else:
            s = _positive_finite('sigma', sigma)
            x, y = (float(v) for v in position)
            dx, dy = self.spacing[:2]
            ox, oy = self.origin
            i0 = max(0, int(math.floor((x - 3 * s - ox) / dx)))
            i1 = min(n1 - 1, int(math.floor((x + 3 * s - ox) / dx)))
            j0 = max(0, int(math.floor((y - 3 * s - oy) / dy)))
            j1 = min(n2 - 1, int(math.floor((y + 3 * s - oy) / dy)))
            ex = ox + dx * np.arange(i0, i1 + 2)
            ey = oy + dy * np.arange(j0, j1 + 2)
            wx = np.diff(erf((ex - x) / (s * math.sqrt(2.0))))
            wy = np.diff(erf((ey - y) / (s * math.sqrt(2.0))))
            h[i0:i1 + 1, j0:j1 + 1] = np.outer(wx, wy)
        h /= h.sum()
        return h.ravel(order='F')

    def laser_masks(self, positions: np.ndarray, kind: str = 'point',
                    **kwargs) -> sp.csr_matrix:
        """Stack masks: row ``n`` is ``h(n)`` for ``positions[n]``; ``(len, N1 N2)`` csr."""
        pos = _check_positions(positions)
        rows = [sp.csr_matrix(self.laser_mask(p, kind, **kwargs)) for p in pos]
        return sp.csr_matrix(sp.vstack(rows, format='csr'))

    # ------------------------------------------------------------------ measurements
    def surface_sum_vector(self) -> np.ndarray:
        """Return Example 1's ``f = [0; 1]``, ones on the top layer (photodiode-like sum)."""
        f = np.zeros(self.num_states)
        f[self.top_indices] = 1.0
        return f

    def point_vector(self, position: Sequence[float]) -> np.ndarray:
        """Return Example 2's ``f`` with a 1 at the top element holding ``position`` [mm]."""
        d1, d2 = self.element_of(position)
        f = np.zeros(self.num_states)
        f[self.top_indices[d1 + d2 * self.shape[0]]] = 1.0
        return f

    def measurement_vectors(self, positions: np.ndarray,
                            kind: str = 'surface_sum') -> sp.csr_matrix:
        """Rows ``f^T(1) .. f^T(N_t)`` (Eq. MeasureLin) for a path ``p(0) .. p(N_t)``.

        Parameters
        ----------
        positions : numpy.ndarray
            ``(N_t + 1, 2)`` [mm].
        kind : {'surface_sum', 'last_laser'}
            Example 1, or Example 2 in the paper's approximation (Eq. MaxTempAprx):
            ``y_t(n)`` is the temperature of the element of the last laser position
            ``p(n - 1)``, so row ``r`` (``y_t(r + 1)``) picks the element of ``p(r)``.

        Returns
        -------
        scipy.sparse.csr_matrix
            ``(N_t, num_states)``.
        """
        _choice('kind', kind, MEASUREMENT_KINDS)
        pos = _check_positions(positions)
        n_t = pos.shape[0] - 1
        if n_t < 1:
            raise ValueError('positions must hold at least two positions p(0), p(1)')
        if kind == 'surface_sum':
            f = sp.csr_matrix(self.surface_sum_vector())
            return sp.csr_matrix(sp.vstack([f] * n_t, format='csr'))
        cols = np.array([self.top_indices[d1 + d2 * self.shape[0]]
                         for d1, d2 in (self.element_of(p) for p in pos[:-1])])
        return sp.csr_matrix((np.ones(n_t), (np.arange(n_t), cols)),
                             shape=(n_t, self.num_states))

    def max_surface_temperature(self, x: np.ndarray) -> float:
        """Return Example 2 exactly: the maximum top-layer temperature (Eq. MaxTemp)."""
        return float(np.max(self._check_x(x)[self.top_indices]))

    def threshold_measure(self, x: np.ndarray, threshold: float,
                          statistic: str = 'sum') -> float:
        """Measure Example 3 (nonlinear): top elements at or above ``threshold`` [K].

        ``statistic='sum'`` returns ``f^T x`` with ``f`` of Eq. Ex3bin (the sum of melt-pool
        temperatures, as in the paper); ``'count'`` returns the number of such elements
        (a melt-pool area in elements).
        """
        _choice('statistic', statistic, ('sum', 'count'))
        th = float(threshold)
        if not math.isfinite(th):
            raise ValueError(f'threshold must be finite, got {threshold!r}')
        top = self._check_x(x)[self.top_indices]
        hit = top >= th
        return float(top[hit].sum()) if statistic == 'sum' else float(hit.sum())

    # ------------------------------------------------------------------ recoat
    def recoat_shift(self) -> sp.csr_matrix:
        """``Delta_1`` (Eq. Delta1): old layers move down one, the new top layer is 0."""
        n = self.num_states
        n1n2 = self.num_inputs
        return sp.csr_matrix(sp.eye(n, n, k=n1n2, format='csr'))

    def reset_operator(self, kind: str = 'ambient') -> sp.csr_matrix:
        """``A_r``: ``'ambient'`` is ``0`` (Assumption 2, Eq. reset_x); ``'none'`` is ``I``."""
        _choice('kind', kind, RESET_KINDS)
        n = self.num_states
        if kind == 'ambient':
            return sp.csr_matrix((n, n))
        return sp.identity(n, format='csr')

    def recoat(self, x: np.ndarray, reset: str = 'ambient') -> np.ndarray:
        """Return the next layer's start ``x(0, l+1) = Delta_1 A_r x(N_t, l)`` (Eq. recoat)."""
        x = self._check_x(x)
        return self.recoat_shift() @ (self.reset_operator(reset) @ x)


def _check_positions(positions) -> np.ndarray:
    pos = np.asarray(positions, dtype=float)
    if pos.ndim != 2 or pos.shape[1] != 2 or pos.shape[0] < 1:
        raise ValueError(f'positions must have shape (n, 2) in mm, got {pos.shape}')
    if not np.all(np.isfinite(pos)):
        raise ValueError('positions must be finite (they hold NaN or inf)')
    return pos
