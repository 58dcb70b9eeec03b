r"""Layer-domain model of the paper, Section III (Eqs. recoat, AL, BL, CL, DL, G_s).

Index conventions (0-based, see :mod:`pbf_core.operators`): a path ``p(0) .. p(N_t)``;
``masks`` is ``(N_t, N1 N2)`` with row ``n`` = ``h(n)`` (the mask of ``u_t(n)``, at ``p(n)``);
``measurements`` is ``(N_t, num_states)`` with row ``r`` = ``f^T(r + 1)`` (``y_t(r + 1)``).
Then Eq. dLij reads, for ``r >= c``,

    ``D_L[r, c] = f^T(r + 1) A^(r - c) B h(c)``    (paper: ``d_{i j}``, ``i = r + 1, j = c + 1``)

so the diagonal (Theorem 1) is ``f^T(j) B h(j - 1)``, and ``G_s = Q D_L P`` (Eq. G_s).
``u_t`` is in W (see :mod:`pbf_core.thermal`), so ``D_L`` and ``G_s`` are in K/W (or K/W of
the surface sum for Example 1).

Two constructions of ``D_L``:

* :func:`d_l_dense` simulates every impulse on the whole window (exact up to round-off,
  ``O(N_t^2 num_states)`` time, for small cases and tests), for any linear ``f``;
* :func:`d_l_truncated` simulates each impulse on a crop of ``(2R + 1)^2 x L`` elements around
  its position, with the cut faces held at 0 K, until the energy left in the crop falls below
  ``tol`` times the energy the impulse deposited, and reuses the response for every impulse
  whose crop is identical (same material, mask, boundary and mask weights). Time and memory
  are linear in ``N_t`` (at most one crop per sample, each of bounded size and length).

Error bound of :func:`d_l_truncated`. The scheme is positive (``A >= 0``) and heat only
leaves (substrate or adiabatic), so the crop response ``z`` never exceeds the true one ``x``,
and the energy of ``x - z`` never exceeds ``S``, the heat absorbed by the cut faces. With
``E`` the energy left in the crop at the last kept lag, every entry of the column obeys

    ``|D_L[r, c] - D~_L[r, c]| <= (E + S) max_e f_e(r + 1) / C_e``,

kept entries and dropped ones alike (the true energy does not grow after the impulse). The
builder enlarges ``R`` (by 1.5) until ``S <= tol E_0`` and stops at ``E <= tol E_0`` (``E_0`` =
``absorptivity dt``, the energy of a 1 W sample), so every entry of ``D_L`` is within
``2 tol E_0 / C_min`` (``C_min`` the smallest top-element capacity; ``E_0 / C_min`` is the
adiabatic rise of one element after one 1 W sample; 224 K/W on the paper's 0.1 x 0.1 x 0.04
mm steel mesh at 2 kHz, so the default ``tol = 1e-6`` bounds every entry by 4.5e-4 K/W against
diagonal gains of order 10-100 K/W). The bound actually reached is returned.
"""

from __future__ import annotations

from dataclasses import dataclass
import hashlib
import math
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .operators import (average_operator, empty_voxels, lookup_operator,
                        validate_sample_sets)
from .thermal import (_check_positions, assemble_conductance, MASK_KINDS,
                      MEASUREMENT_KINDS, ThermalModel)

__all__ = [
    'BUILD_METHODS',
    'LayerGain',
    'LayerSimulation',
    'TruncatedDL',
    'a_l',
    'b_l',
    'b_tilde',
    'c_l',
    'd_l_dense',
    'd_l_truncated',
    'diagonal_gains',
    'layer_gain',
    'simulate_layer',
    'spatial_gain',
]

BUILD_METHODS = ('truncated', 'dense')
Matrix = Union[np.ndarray, sp.spmatrix]


# ----------------------------------------------------------------------------- checks

def _check_model(model) -> ThermalModel:
    if not isinstance(model, ThermalModel):
        raise ValueError('model must be a pbf_core.thermal.ThermalModel')
    return model


def _check_masks(model: ThermalModel, masks) -> sp.csr_matrix:
    h = sp.csr_matrix(masks)
    if h.ndim != 2 or h.shape[1] != model.num_inputs or h.shape[0] < 1:
        raise ValueError(f'masks must have shape (N_t, {model.num_inputs}), got {h.shape}')
    if not np.all(np.isfinite(h.data)):
        raise ValueError('masks must be finite (NaN or inf given)')
    return h


def _check_measurements(model: ThermalModel, measurements, n_t: int) -> sp.csr_matrix:
    f = sp.csr_matrix(measurements)
    if f.shape != (n_t, model.num_states):
        raise ValueError(f'measurements must have shape ({n_t}, {model.num_states}) '
                         f'(rows f(1) .. f(N_t)), got {f.shape}')
    if not np.all(np.isfinite(f.data)):
        raise ValueError('measurements must be finite (NaN or inf given)')
    return f


def _check_reset(model: ThermalModel, reset) -> sp.csr_matrix:
    if isinstance(reset, str):
        return model.reset_operator(reset)
    r = sp.csr_matrix(reset)
    if r.shape != (model.num_states,) * 2:
        raise ValueError(f"reset must be 'ambient', 'none' or a ({model.num_states}, "
                         f'{model.num_states}) matrix, got shape {r.shape}')
    return r


# ----------------------------------------------------------------------------- simulation

@dataclass(frozen=True)
class LayerSimulation:
    """Step-by-step simulation of one layer.

    Attributes
    ----------
    y : numpy.ndarray
        ``y_t(1) .. y_t(N_t)``.
    x_final : numpy.ndarray
        ``x(N_t)``.
    """

    y: np.ndarray
    x_final: np.ndarray


def simulate_layer(model: ThermalModel, masks: Matrix, measurements: Matrix,
                   u_t: np.ndarray, x0: Optional[np.ndarray] = None) -> LayerSimulation:
    """Simulate Eq. SyeyemComp over a layer: ``x(n) = A x(n-1) + B h(n-1) u_t(n-1)``.

    Parameters
    ----------
    model : ThermalModel
        The window for this layer.
    masks : array_like or sparse
        ``(N_t, N1 N2)``, row ``n`` = ``h(n)``.
    measurements : array_like or sparse
        ``(N_t, num_states)``, row ``r`` = ``f^T(r + 1)``.
    u_t : numpy.ndarray
        ``(N_t,)`` laser power [W], ``u_t(0) .. u_t(N_t - 1)``.
    x0 : numpy.ndarray, optional
        ``x(0)`` (default 0, Assumption 2).

    Returns
    -------
    LayerSimulation
    """
    model = _check_model(model)
    h = _check_masks(model, masks)
    n_t = h.shape[0]
    f = _check_measurements(model, measurements, n_t)
    u = np.asarray(u_t, dtype=float)
    if u.shape != (n_t,) or not np.all(np.isfinite(u)):
        raise ValueError(f'u_t must be a finite array of shape ({n_t},), got {u.shape}')
    x = np.zeros(model.num_states) if x0 is None else model._check_x(x0).copy()
    y = np.empty(n_t)
    for n in range(n_t):
        x = model._advance(x, h.getrow(n).toarray().ravel() * u[n])
        y[n] = f.getrow(n).dot(x)[0]
    return LayerSimulation(y=y, x_final=x)


# ----------------------------------------------------------------------------- Eqs. AL..DL

def b_tilde(model: ThermalModel, masks: Matrix) -> np.ndarray:
    """``B~`` (Eq. Btilde): column ``c`` is ``A^(N_t - 1 - c) B h(c)``; dense, small cases."""
    model = _check_model(model)
    h = _check_masks(model, masks)
    n_t = h.shape[0]
    out = np.zeros((model.num_states, n_t))
    for c in range(n_t):
        if c:
            out[:, :c] = model.apply_A(out[:, :c])
        out[:, c] = model.apply_B(h.getrow(c).toarray().ravel())
    return out


def a_l(model: ThermalModel, num_samples: int, reset='ambient') -> sp.csr_matrix:
    """``A_L = Delta_1 A_r A^N_t`` (Eq. AL); zero for ``A_r = 0`` (Assumption 2).

    ``reset`` is ``'ambient'`` (``A_r = 0``), ``'none'`` (``A_r = I``) or a matrix; a non-zero
    ``A_r`` needs ``A^N_t`` explicitly, so it is for small windows only.
    """
    model = _check_model(model)
    if isinstance(num_samples, bool) or not isinstance(num_samples, (int, np.integer)) \
            or num_samples < 1:
        raise ValueError(f'num_samples must be a positive integer, got {num_samples!r}')
    r = _check_reset(model, reset)
    d1 = model.recoat_shift()
    if r.nnz == 0:
        return sp.csr_matrix((model.num_states, model.num_states))
    a = model.sparse_A()
    an = sp.identity(model.num_states, format='csr')
    for _ in range(int(num_samples)):
        an = a @ an
    return sp.csr_matrix(d1 @ r @ an)


def b_l(model: ThermalModel, masks: Matrix, reset='ambient') -> sp.csr_matrix:
    """``B_L = Delta_1 A_r B~`` (Eq. BL); zero for ``A_r = 0``."""
    model = _check_model(model)
    h = _check_masks(model, masks)
    r = _check_reset(model, reset)
    if r.nnz == 0:
        return sp.csr_matrix((model.num_states, h.shape[0]))
    return sp.csr_matrix(model.recoat_shift() @ (r @ b_tilde(model, h)))


def c_l(model: ThermalModel, measurements: Matrix) -> np.ndarray:
    """``C_L`` (Eq. CL): row ``r`` is ``f^T(r + 1) A^(r + 1)``; dense ``(N_t, num_states)``.

    Computed with the adjoint recursion ``A^T`` applied to ``f`` (``A^T`` of the explicit
    scheme is assembled; small windows only for the implicit one).
    """
    model = _check_model(model)
    f = sp.csr_matrix(measurements)
    n_t = f.shape[0]
    f = _check_measurements(model, f, n_t)
    at = model.sparse_A().T.tocsr()
    out = np.zeros((n_t, model.num_states))
    for r in range(n_t):
        w = f.getrow(r).toarray().ravel()
        for _ in range(r + 1):
            w = at @ w
        out[r] = w
    return out


def diagonal_gains(model: ThermalModel, masks: Matrix, measurements: Matrix) -> np.ndarray:
    """Diagonal of ``D_L``: ``f^T(j) B h(j - 1)``, ``j = 1 .. N_t`` (Theorem 1)."""
    model = _check_model(model)
    h = _check_masks(model, masks)
    f = _check_measurements(model, measurements, h.shape[0])
    bh = model.apply_B(h.T.toarray())  # (num_states, N_t)
    return np.asarray(f.multiply(bh.T).sum(axis=1)).ravel()


def d_l_dense(model: ThermalModel, masks: Matrix, measurements: Matrix) -> np.ndarray:
    """``D_L`` (Eqs. DL, dLij) by simulating every impulse on the whole window.

    All impulses run together as the columns of one state matrix; exact up to round-off.
    Time ``O(N_t^2 num_states)``, memory ``O(N_t num_states)``: for small cases and tests.

    Returns
    -------
    numpy.ndarray
        ``(N_t, N_t)`` lower triangular, ``D[r, c] = f^T(r + 1) A^(r - c) B h(c)``.
    """
    model = _check_model(model)
    h = _check_masks(model, masks)
    n_t = h.shape[0]
    f = _check_measurements(model, measurements, n_t)
    x = np.zeros((model.num_states, n_t))
    d = np.zeros((n_t, n_t))
    for s in range(n_t):
        if s:
            x[:, :s] = model.apply_A(x[:, :s])
        x[:, s] = model.apply_B(h.getrow(s).toarray().ravel())
        d[s, :s + 1] = f.getrow(s) @ x[:, :s + 1]
    return d


# ----------------------------------------------------------------------------- truncated

@dataclass(frozen=True)
class TruncatedDL:
    """Truncated impulse-response build of ``D_L``.

    Attributes
    ----------
    matrix : scipy.sparse.csr_matrix
        ``(N_t, N_t)`` lower-triangular ``D~_L``.
    tol : float
        Requested relative tolerance.
    error_bound : float
        Bound reached on ``|D_L - D~_L|`` entrywise [same unit as D_L].
    guaranteed_bound : float
        ``2 tol E_0 / C_min``, the bound the build guarantees.
    lags : numpy.ndarray
        Kept lags per column (``D[c .. c + lags[c] - 1, c]``).
    radius : numpy.ndarray
        Crop half-width per column [elements].
    unique_responses : int
        Impulse responses simulated (identical crops are shared; retries at a larger
        radius count again).
    """

    matrix: sp.csr_matrix
    tol: float
    error_bound: float
    guaranteed_bound: float
    lags: np.ndarray
    radius: np.ndarray
    unique_responses: int


def _window(arr: np.ndarray, i0: int, j0: int, ni: int, nj: int) -> np.ndarray:
    """``arr[i0:i0+ni, j0:j0+nj]`` with zeros outside ``arr``."""
    out = np.zeros((ni, nj) + arr.shape[2:])
    a0, a1 = max(i0, 0), min(i0 + ni, arr.shape[0])
    b0, b1 = max(j0, 0), min(j0 + nj, arr.shape[1])
    if a1 > a0 and b1 > b0:
        out[a0 - i0:a1 - i0, b0 - j0:b1 - j0] = arr[a0:a1, b0:b1]
    return out


class _Crop:
    """Stencil arrays of a ``(2R+1)^2 x L`` crop with the cut faces as 0 K sinks."""

    __slots__ = ('cap', 'gx', 'gy', 'gz', 'sink', 'side', 'src_idx', 'src_w', 'key')

    def __init__(self, model: ThermalModel, c1: int, c2: int, r: int,
                 src: Tuple[np.ndarray, np.ndarray, np.ndarray]):
        w = 2 * r + 1
        i0, j0 = c1 - r, c2 - r
        self.cap = _window(model.cap_field, i0, j0, w, w)
        gx_ext = _window(model.gx, i0 - 1, j0, w + 1, w)  # faces i0-1|i0 .. i0+w-1|i0+w
        gy_ext = _window(model.gy, i0, j0 - 1, w, w + 1)
        self.gx = gx_ext[1:-1]
        self.gy = gy_ext[:, 1:-1]
        self.gz = _window(model.gz, i0, j0, w, w)
        side = np.zeros((w, w, model.num_layers))
        side[0] += gx_ext[0]
        side[-1] += gx_ext[-1]
        side[:, 0] += gy_ext[:, 0]
        side[:, -1] += gy_ext[:, -1]
        self.side = side
        self.sink = _window(model.sink_field, i0, j0, w, w) + side
        d1, d2, wt = src
        self.src_idx = (d1 - i0, d2 - j0)
        self.src_w = wt
        hsh = hashlib.blake2b(digest_size=16)
        for a in (self.cap, self.gx, self.gy, self.gz, self.sink, self.side):
            hsh.update(np.ascontiguousarray(a).tobytes())
        hsh.update(np.asarray(self.src_idx).tobytes())
        hsh.update(wt.tobytes())
        hsh.update(str(r).encode())
        self.key = hsh.digest()


def _run_batch(model: ThermalModel, crops: List[_Crop], r: int, max_lags: np.ndarray,
               e0: np.ndarray, tol: float, keep_fields: bool):
    """Simulate the impulses of ``crops`` side by side; return per-crop histories."""
    w = 2 * r + 1
    n_l = model.num_layers
    nb = len(crops)
    cap = np.concatenate([c.cap for c in crops], axis=0)
    gx = np.zeros((nb * w - 1, w, n_l))
    for b, c in enumerate(crops):
        gx[b * w:b * w + w - 1] = c.gx
    gy = np.concatenate([c.gy for c in crops], axis=0)
    gz = np.concatenate([c.gz for c in crops], axis=0)
    sink = np.concatenate([c.sink for c in crops], axis=0)
    side = np.concatenate([c.side for c in crops], axis=0).ravel(order='F')
    g = assemble_conductance(gx, gy, gz, sink)
    capv = cap.ravel(order='F')
    act = capv > 0
    inv_c = np.divide(1.0, capv, out=np.zeros_like(capv), where=act)
    hstep = model.substep
    shape = (nb * w, w, n_l)
    n = capv.size
    # source (absorbed W per element for 1 W laser), phi order in the batch box
    src_idx, src_val = [], []
    for b, c in enumerate(crops):
        i = c.src_idx[0] + b * w
        j = c.src_idx[1]
        src_idx.append(i + j * shape[0] + (n_l - 1) * shape[0] * shape[1])
        src_val.append(model.absorptivity * c.src_w)
    src_idx = np.concatenate(src_idx)
    src_val = np.concatenate(src_val)
    src_act = act[src_idx]
    src_idx, src_val = src_idx[src_act], src_val[src_act]
    if model.scheme == 'explicit':
        s_mat = sp.csr_matrix(sp.diags(act.astype(float)) + sp.diags(hstep * inv_c) @ g)
        lu = None
    else:
        mat = sp.csr_matrix(sp.diags(capv) - hstep * g)
        keep = sp.diags(act.astype(float))
        mat = keep @ mat @ keep + sp.diags((~act).astype(float))
        lu = spla.splu(sp.csc_matrix(mat))
    x = np.zeros(n)
    side_loss = np.zeros(nb)
    done_at = np.zeros(nb, dtype=np.int64)  # number of lags kept
    top_hist, sum_hist, energy_hist, loss_hist = [], [], [], []
    total_lags = int(max_lags.max())

    def per_crop(v: np.ndarray) -> np.ndarray:
        return v.reshape(shape, order='F').reshape(nb, w, w, n_l).sum(axis=(1, 2, 3))

    for k in range(total_lags):
        for _ in range(model.substeps):
            if lu is None:
                loss = hstep * side * x
                x = s_mat @ x
                if k == 0:
                    x[src_idx] += hstep * inv_c[src_idx] * src_val
            else:
                rhs = capv * x
                if k == 0:
                    rhs[src_idx] += hstep * src_val
                x = lu.solve(rhs)
                loss = hstep * side * x
            side_loss += per_crop(loss)
        field = x.reshape(shape, order='F')[:, :, n_l - 1].reshape(nb, w, w)
        if keep_fields:
            top_hist.append(field.copy())
        sum_hist.append(field.sum(axis=(1, 2)))
        en = per_crop(capv * x)
        energy_hist.append(en)
        loss_hist.append(side_loss.copy())
        active = done_at == 0
        finished = active & ((en <= tol * e0) | (k + 1 >= max_lags))
        done_at[finished] = k + 1
        if np.all(done_at > 0):
            break
    energy_hist = np.array(energy_hist)
    loss_hist = np.array(loss_hist)
    idx = done_at - 1
    e_end = energy_hist[idx, np.arange(nb)]
    s_end = loss_hist[idx, np.arange(nb)]
    tops = np.array(top_hist) if keep_fields else None
    return done_at, e_end, s_end, tops, np.array(sum_hist)


def d_l_truncated(model: ThermalModel, positions: np.ndarray,
                  measurement: str = 'surface_sum', mask_kind: str = 'point',
                  tol: float = 1e-6, radius: Optional[int] = None, batch_size: int = 32,
                  **mask_kwargs) -> TruncatedDL:
    """``D_L`` from truncated, cropped impulse responses (linear in ``N_t``).

    Parameters
    ----------
    model : ThermalModel
        The window of the layer.
    positions : numpy.ndarray
        ``(N_t + 1, 2)`` path ``p(0) .. p(N_t)`` [mm].
    measurement : {'surface_sum', 'last_laser'}
        Example 1 or Example 2 (see :meth:`ThermalModel.measurement_vectors`).
    mask_kind : {'point', 'distributed', 'gaussian'}
        Laser mask, with ``mask_kwargs`` passed to :meth:`ThermalModel.laser_mask`.
    tol : float
        Relative truncation tolerance in ``(0, 1)``; see the module notes for the bound.
    radius : int, optional
        First crop half-width in elements (default from the diffusion length over the
        decay time of the window); grown by 1.5 per impulse until the cut faces absorb
        less than ``tol`` of its energy.
    batch_size : int
        Crops simulated side by side.

    Returns
    -------
    TruncatedDL
    """
    model = _check_model(model)
    if measurement not in MEASUREMENT_KINDS:
        raise ValueError(f'measurement must be one of {MEASUREMENT_KINDS}, got {measurement!r}')
    if mask_kind not in MASK_KINDS:
        raise ValueError(f'mask_kind must be one of {MASK_KINDS}, got {mask_kind!r}')
    try:
        tol = float(tol)
    except (TypeError, ValueError):
        raise ValueError(f'tol must be a number in (0, 1), got {tol!r}')
    if not (0 < tol < 1):
        raise ValueError(f'tol must be a number in (0, 1), got {tol!r}')
    if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) \
            or batch_size < 1:
        raise ValueError(f'batch_size must be a positive integer, got {batch_size!r}')
    pos = _check_positions(positions)
    n_t = pos.shape[0] - 1
    if n_t < 1:
        raise ValueError('positions must hold at least p(0) and p(1)')
    n1, n2, n_l = model.shape
    elems = np.array([model.element_of(p) for p in pos])  # validates every position
    e1, e2 = elems[:, 0], elems[:, 1]
    srcs = []
    spread = 0
    for c in range(n_t):
        hv = model.laser_mask(pos[c], mask_kind, **mask_kwargs).reshape((n1, n2), order='F')
        d1, d2 = np.nonzero(hv)
        srcs.append((d1, d2, hv[d1, d2]))
        spread = max(spread, int(np.abs(d1 - e1[c]).max()), int(np.abs(d2 - e2[c]).max()))
    e0 = model.absorptivity * model.dt  # J of a 1 W sample
    cap_top = model.cap_field[:, :, -1]
    c_min = float(cap_top[cap_top > 0].min())
    r_full = max(n1, n2)
    if radius is None:
        a_max = max(model.material.diffusivity,
                    model.powder.diffusivity if model.powder_mode == 'material' else 0.0)
        if model.bottom == 'substrate':
            depth = (n_l + 0.5) * model.spacing[2]
            lam = model.material.diffusivity * (math.pi / (2 * depth)) ** 2
            t_decay = math.log(1.0 / tol) / lam
            r0 = int(math.ceil(math.sqrt(4 * a_max * t_decay) / min(model.spacing[:2])))
        else:
            r0 = r_full
        radius = max(2, min(r0, r_full))
    elif isinstance(radius, bool) or not isinstance(radius, (int, np.integer)) or radius < 1:
        raise ValueError(f'radius must be a positive integer (elements), got {radius!r}')
    radius = int(min(max(radius, spread + 1), r_full))

    max_lag = n_t - np.arange(n_t)  # column c has rows c .. N_t - 1
    col_radius = np.full(n_t, radius, dtype=np.int64)
    col_lags = np.zeros(n_t, dtype=np.int64)
    col_bound = np.zeros(n_t)
    rows_out: List[np.ndarray] = []
    cols_out: List[np.ndarray] = []
    vals_out: List[np.ndarray] = []
    pending = np.arange(n_t)
    unique = 0
    keep_fields = measurement == 'last_laser'
    while pending.size:
        r = int(col_radius[pending[0]])
        this = pending[col_radius[pending] == r]
        groups: Dict[bytes, List[int]] = {}
        crops: Dict[bytes, _Crop] = {}
        for c in this:
            crop = _Crop(model, int(e1[c]), int(e2[c]), r, srcs[c])
            groups.setdefault(crop.key, []).append(int(c))
            crops.setdefault(crop.key, crop)
        keys = list(groups)
        retry: List[int] = []
        for b0 in range(0, len(keys), int(batch_size)):
            bkeys = keys[b0:b0 + int(batch_size)]
            bcrops = [crops[k] for k in bkeys]
            lag_need = np.array([max_lag[groups[k]].max() for k in bkeys])
            e_dep = np.array([e0 * cr.src_w[cr.cap[cr.src_idx[0], cr.src_idx[1], -1] > 0].sum()
                              for cr in bcrops])
            done, e_end, s_end, tops, sums = _run_batch(model, bcrops, r, lag_need,
                                                        np.maximum(e_dep, 1e-300), tol,
                                                        keep_fields)
            unique += len(bkeys)
            for b, key in enumerate(bkeys):
                cols = np.array(groups[key])
                if s_end[b] > tol * e0 and r < r_full:
                    retry.extend(cols.tolist())
                    continue
                nk = int(done[b])
                col_lags[cols] = np.minimum(nk, max_lag[cols])
                cut = max_lag[cols] > nk  # column stopped before the layer's end
                col_bound[cols] = (np.where(cut, e_end[b], 0.0) + s_end[b]) / c_min
                ks = np.arange(nk)
                rr = cols[:, None] + ks[None, :]
                ok = rr < n_t
                if keep_fields:
                    rr_c = np.where(ok, rr, 0)
                    li = e1[rr_c] - e1[cols][:, None] + r
                    lj = e2[rr_c] - e2[cols][:, None] + r
                    inside = ok & (li >= 0) & (li < 2 * r + 1) & (lj >= 0) & (lj < 2 * r + 1)
                    kk = np.broadcast_to(ks[None, :], rr.shape)
                    vals = tops[kk[inside], b, li[inside], lj[inside]]
                    sel = inside
                else:
                    vals = np.broadcast_to(sums[:nk, b][None, :], rr.shape)[ok]
                    sel = ok
                cc = np.broadcast_to(cols[:, None], rr.shape)[sel]
                rows_out.append(rr[sel])
                cols_out.append(cc)
                vals_out.append(vals)
        if retry:
            retry_a = np.array(retry)
            col_radius[retry_a] = np.minimum(int(math.ceil(1.5 * r)), r_full)
        pending = np.array(retry, dtype=np.int64)
    rows = np.concatenate(rows_out) if rows_out else np.zeros(0, dtype=np.int64)
    cols = np.concatenate(cols_out) if cols_out else np.zeros(0, dtype=np.int64)
    vals = np.concatenate(vals_out) if vals_out else np.zeros(0)
    nz = vals != 0
    mat = sp.csr_matrix((vals[nz], (rows[nz], cols[nz])), shape=(n_t, n_t))
    return TruncatedDL(matrix=mat, tol=tol, error_bound=float(col_bound.max()),
                       guaranteed_bound=2 * tol * e0 / c_min, lags=col_lags,
                       radius=col_radius, unique_responses=unique)


# ----------------------------------------------------------------------------- G_s

def spatial_gain(d_l: Matrix, p: Matrix, q: Matrix) -> Matrix:
    """``G_s = Q D_L P`` (Eq. G_s); sparse if ``d_l`` is sparse, else dense."""
    n_t = d_l.shape[0]
    if d_l.shape != (n_t, n_t):
        raise ValueError(f'd_l must be square (N_t, N_t), got {d_l.shape}')
    if p.shape[0] != n_t:
        raise ValueError(f'p must have {n_t} rows (u_t(0) .. u_t(N_t - 1)), got {p.shape}')
    if q.shape[1] != n_t:
        raise ValueError(f'q must have {n_t} columns (y_t(1) .. y_t(N_t)), got {q.shape}')
    if q.shape[0] != p.shape[1]:
        raise ValueError(f'q rows ({q.shape[0]}) and p columns ({p.shape[1]}) must both be '
                         'the number of voxels')
    if sp.issparse(d_l):
        return sp.csr_matrix(sp.csr_matrix(q) @ sp.csr_matrix(d_l) @ sp.csr_matrix(p))
    qd = q @ d_l if not sp.issparse(q) else np.asarray(q @ d_l)
    return np.asarray(qd @ (p.toarray() if sp.issparse(p) else p))


@dataclass(frozen=True)
class LayerGain:
    """Spatial input-output model of one layer (Eq. us2ys).

    Attributes
    ----------
    g_s : scipy.sparse.csr_matrix or numpy.ndarray
        ``(num_voxels, num_voxels)``, ``y_s = G_s u_s``.
    d_l : scipy.sparse.csr_matrix or numpy.ndarray
        ``D_L`` used.
    p, q : scipy.sparse.csr_matrix
        Look-up and average operators.
    empty_voxels : numpy.ndarray
        Voxels without measurement (zero rows of Q and G_s).
    error_bound : float
        Entrywise bound on ``D_L`` (0 for the dense build).
    method : str
        ``'truncated'`` or ``'dense'``.
    """

    g_s: Matrix
    d_l: Matrix
    p: sp.csr_matrix
    q: sp.csr_matrix
    empty_voxels: np.ndarray
    error_bound: float
    method: str


def layer_gain(model: ThermalModel, positions: np.ndarray, sample_sets: Sequence,
               measurement: str = 'surface_sum', mode: str = 'forward',
               method: str = 'truncated', mask_kind: str = 'point', tol: float = 1e-6,
               **mask_kwargs) -> LayerGain:
    """Build ``G_s = Q D_L P`` for a path and its voxel sample sets.

    Parameters
    ----------
    model : ThermalModel
        The window of the layer.
    positions : numpy.ndarray
        ``(N_t + 1, 2)`` path [mm].
    sample_sets : sequence
        Position indices per voxel (see :mod:`pbf_core.operators`).
    measurement : {'surface_sum', 'last_laser'}
        Linear measurement (Example 1 or 2).
    mode : {'backward', 'forward'}
        Look-up P (Eq. pij or pij2).
    method : {'truncated', 'dense'}
        :func:`d_l_truncated` or :func:`d_l_dense`.
    mask_kind : {'point', 'distributed', 'gaussian'}
        Laser mask.
    tol : float
        Truncation tolerance (truncated build).
    **mask_kwargs
        Passed to :meth:`ThermalModel.laser_mask`.

    Returns
    -------
    LayerGain
    """
    if method not in BUILD_METHODS:
        raise ValueError(f'method must be one of {BUILD_METHODS}, got {method!r}')
    pos = _check_positions(positions)
    n_t = pos.shape[0] - 1
    sets = validate_sample_sets(sample_sets, n_t)
    p = lookup_operator(sets, n_t, mode)
    q = average_operator(sets, n_t)
    if method == 'dense':
        h = model.laser_masks(pos[:-1], mask_kind, **mask_kwargs)
        f = model.measurement_vectors(pos, measurement)
        d = d_l_dense(model, h, f)
        bound = 0.0
    else:
        res = d_l_truncated(model, pos, measurement, mask_kind, tol, **mask_kwargs)
        d = res.matrix
        bound = res.error_bound
    return LayerGain(g_s=spatial_gain(d, p, q), d_l=d, p=p, q=q,
                     empty_voxels=empty_voxels(sets, n_t), error_bound=bound, method=method)
