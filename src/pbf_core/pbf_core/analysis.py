"""Output controllability of one planned layer, and the control model's fit to a map.

:func:`analyze_layer` builds a layer's sample-level ``D_L`` and ``G_s = Q D_L P`` with one of
two models, then applies the checks of :mod:`pbf_core.controllability`:

* ``'control'`` (default): the control model of the layer's job as the scanner bridge plans
  it (:mod:`pbf_core.control_model`): the operators the model law runs on
  (:func:`~pbf_core.control_model.layer_model`, its build time and carried heat per watt
  reported), and the sample-level ``D_L`` of the same physics
  (:func:`~pbf_core.control_model.sample_response`): ``D_L[r, c]`` the rise at frame ``r``'s
  spot and instant from interval ``c``'s deposit, the frame's own track included, from the
  model's interior impulse response (plant-like window: 0.2 mm, 1 mm deep, powder excluded,
  the job's scanner delays) for the pairs within its reach (``radius``, ``horizon``, and at
  least ``floor`` of the frame's own deposit's rise); stored sparse, positive where stored;
* ``'fd'``: the paper's control-oriented finite-difference model over the layer's footprint
  (top ``L`` layers, powder as material, one sample period per step) and ``D_L`` by
  truncated crops (:func:`pbf_core.layer_model.layer_gain`).

The checks:

* Theorem 2 on ``G_s`` restricted to the voxels that hold samples (voxels the path never
  visits are neither controlled nor measured, so they are reported as ``empty_voxels`` and
  left out of the rank; a voxel with positions but no measurement is kept and makes the rank
  fall short, which is what Theorem 2 must flag);
* strict diagonal dominance of ``D_L`` and of ``G_s`` (Lemma, Corollary);
* Theorem 1 (``D_L`` lower triangular with a non-zero diagonal) and Theorem 3 (non-negative,
  dominant ``D_L``, forward P, average Q);
* the adjacent-ratio test of Eq. D_remark. For the control model a pair
  ``(d_{i, j-1}, d_{i, j})`` with an entry beyond the model's reach (a zero: farther than
  ``radius``, older than ``horizon`` or below the floor) is no comparison the model can
  make and is skipped, so the ratio is the largest over the adjacent pairs the model keeps,
  a finite number; the pairs compared and the share of them below 1/2 are reported.
  The FD model keeps the definition (a zero ``d_{i, j}`` beside a non-zero ``d_{i, j-1}``
  is an infinite ratio).

:func:`model_fit` fits the control model's scales to a measured map by least squares.
"""

import math
import time
from typing import Any, Dict, Mapping, Optional

import numpy as np
import scipy.sparse as sp

from . import controllability as ctl
from .control_model import (LayerControlModel, ModelConfig, PlannedModels, REACH_FLOOR,
                            sample_response)
from .geometry import Part
from .grid import VoxelGrid
from .layer_model import layer_gain
from .operators import average_operator, lookup_operator
from .plant import window_mask
from .scanpath import part_grid, plan_layer, sample_sets_from_voxels, ScanParams
from .thermal import STEEL, ThermalModel

__all__ = ['MODELS', 'analyze_layer', 'fd_model', 'model_fit']

MODELS = ('control', 'fd')
"""The models :func:`analyze_layer` builds ``D_L`` with."""


def fd_model(part: Part, layer: int, positions: np.ndarray, mesh_size: float,
             window_layers: int, sample_rate: float, margin: float = 0.3) -> ThermalModel:
    """Return the paper's control-oriented thermal model of ``layer`` around its path.

    Parameters
    ----------
    part : Part
        The part (its sections give the solid mask).
    layer : int
        Layer index.
    positions : numpy.ndarray
        The layer's sample positions ``(N_t + 1, 2)`` [mm].
    mesh_size : float
        Lateral element size [mm].
    window_layers : int
        ``L``.
    sample_rate : float
        Camera rate [Hz]; the model's step is one sample period.
    margin : float
        Lateral margin around the path [mm].

    Returns
    -------
    ThermalModel
    """
    if not mesh_size > 0 or window_layers < 1:
        raise ValueError(f'mesh_size must be > 0 and window_layers >= 1, got {mesh_size!r}, '
                         f'{window_layers!r}')
    lo = positions.min(axis=0) - margin
    hi = positions.max(axis=0) + margin
    shape = (int(np.ceil((hi[0] - lo[0]) / mesh_size)),
             int(np.ceil((hi[1] - lo[1]) / mesh_size)), int(window_layers))
    origin = (float(lo[0]), float(lo[1]))
    mask = window_mask(part, layer, origin, shape, mesh_size)
    return ThermalModel(shape, (mesh_size, mesh_size, part.layer_thickness), 1.0 / sample_rate,
                        material=STEEL, mask=mask, powder_mode='material', origin=origin)


def analyze_layer(part: Part, layer: int, params: Optional[ScanParams] = None,
                  grid: Optional[VoxelGrid] = None, lookup: str = 'forward',
                  model: str = 'control', job_options: Optional[Mapping[str, Any]] = None,
                  model_config: Optional[ModelConfig] = None, radius: Optional[float] = None,
                  horizon: Optional[float] = None, floor: float = REACH_FLOOR,
                  mesh_size: float = 0.1,
                  window_layers: int = 3, measurement: str = 'surface_sum',
                  tol: float = 1e-6) -> Dict[str, Any]:
    """Return the controllability numbers of one layer (JSON-ready dict).

    Parameters
    ----------
    part : Part
        The part.
    layer : int
        Layer index.
    params : ScanParams, optional
        Scan plan parameters (hatch, speed, sample rate, voxel size).
    grid : VoxelGrid, optional
        The build's fixed grid (default: the part's).
    lookup : {'backward', 'forward'}
        Look-up P used for ``G_s`` (Theorem 3 needs 'forward').
    model : {'control', 'fd'}
        The model of ``D_L`` (module docstring).
    job_options : mapping, optional
        ``'control'``: the bridge's :func:`pbf_core.jobfile.build_job` options (delays).
    model_config : ModelConfig, optional
        ``'control'``: the model's physics.
    radius, horizon : float, optional
        ``'control'``: the reach of ``D_L`` [mm], [s] (default the config's, 2 mm, 0.15 s).
    floor : float
        ``'control'``: the reach's floor relative to the frame's own deposit (1e-6).
    mesh_size, window_layers : float, int
        ``'fd'``: thermal model mesh [mm] and ``L``.
    measurement : {'surface_sum', 'last_laser'}
        ``'fd'``: linear measurement (Examples 1, 2).
    tol : float
        ``'fd'``: truncation tolerance of ``D_L`` (:func:`pbf_core.layer_model.d_l_truncated`).

    Returns
    -------
    dict
        ``model``, ``num_samples``, ``num_voxels``, ``empty_voxels``, ``rank_G_s``,
        ``G_s_full_row_rank``, ``D_L_diagonally_dominant``, ``D_L_dominance_margin``,
        ``G_s_diagonally_dominant``, ``G_s_dominance_margin``, ``worst_adjacent_ratio``,
        ``adjacent_pairs``, ``theorem1_holds``, ``theorem3_holds``, ``seconds`` (wall),
        ``cpu_seconds`` (this process's CPU) and, per model, its settings, the size of
        ``D_L`` and its build time ``D_L_build_s`` (``'control'``: ``D_L`` alone; ``'fd'``:
        the model and ``G_s``); ``'control'`` also the build time of the layer's
        :class:`~pbf_core.control_model.LayerControlModel` (``control_model_build_s``) and
        its carried heat per watt at uniform power over the measured voxels
        (``carried_K_per_W``: min, median, max, relative sd).
    """
    if model not in MODELS:
        raise ValueError(f'model must be one of {", ".join(MODELS)}, got {model!r}')
    t0 = time.perf_counter()
    c0 = time.process_time()
    params = ScanParams() if params is None else params
    grid = grid if grid is not None else part_grid(part, params.voxel_size, params.grid_margin)
    if model == 'control':
        planned = PlannedModels(part, params, grid, job_options, model_config)
        job = planned.job(layer)
        law_model = planned(layer)          # the operators the model law runs on
        b1 = law_model.carried_unit[law_model.measured]
        resp = sample_response(part, layer, job, grid, params.sample_rate, params.sampling,
                               planned.config, radius, horizon, floor)
        if resp.d_l.shape[0] < 1:
            raise ValueError(f'layer {layer} has no camera sample to analyse')
        sets = sample_sets_from_voxels(resp.voxels, grid.num_voxels)
        n_t = resp.d_l.shape[0]
        d_l = resp.d_l
        q = average_operator(sets, n_t)
        g_full = sp.csr_matrix(q @ d_l @ lookup_operator(sets, n_t, lookup))
        extra = {'radius_mm': resp.radius, 'horizon_s': resp.horizon, 'floor': resp.floor,
                 'D_L_nnz': int(d_l.nnz), 'D_L_MB': resp.nbytes / 1e6,
                 'D_L_build_s': resp.build_time,
                 'control_model_build_s': law_model.build_time,
                 'carried_K_per_W': _spread(b1)}
        beyond = 'skip'
    else:
        plan = plan_layer(part, layer, params, grid)
        if plan.num_samples < 1:
            raise ValueError(f'layer {layer} has no camera sample to analyse')
        t1 = time.perf_counter()
        fd = fd_model(part, layer, plan.positions, mesh_size, window_layers,
                      params.sample_rate)
        gain = layer_gain(fd, plan.positions, plan.sample_sets, measurement=measurement,
                          mode=lookup, tol=tol)
        built = time.perf_counter() - t1
        sets, d_l, q = plan.sample_sets, gain.d_l, gain.q
        n_t = plan.num_samples
        g_full = gain.g_s
        extra = {'mesh_size': mesh_size, 'window_layers': int(window_layers),
                 'D_L_error_bound': float(gain.error_bound), 'D_L_build_s': built}
        beyond = 'inf'
    counts = np.asarray(q.getnnz(axis=1)).ravel()
    visited = np.array([len(s) > 0 for s in sets])
    keep = np.flatnonzero(visited)
    g_s = g_full.tocsr()[keep][:, keep] if sp.issparse(g_full) \
        else np.asarray(g_full)[np.ix_(keep, keep)]
    rank = ctl.theorem2(g_s)
    d_dom = ctl.diagonal_dominance(d_l)
    g_dom = ctl.diagonal_dominance(g_s)
    t1 = ctl.theorem1(d_l)
    t3 = ctl.theorem3(d_l, sets)
    adj = ctl.adjacent_ratio(d_l, beyond_reach=beyond)
    return {
        'part': part.name,
        'layer': int(layer),
        'model': model,
        'lookup': lookup,
        'sample_rate': params.sample_rate,
        'voxel_size': grid.voxel_size,
        'num_samples': int(n_t),
        'num_voxels': int(keep.size),
        'grid_voxels': grid.num_voxels,
        'empty_voxels': int(np.sum(visited & (counts == 0))),
        'unvisited_voxels': int(np.sum(~visited)),
        'rank_G_s': int(rank.rank),
        'G_s_full_row_rank': bool(rank.holds),
        'G_s_sigma_min': float(rank.sigma_min),
        'theorem1_holds': bool(t1.holds),
        'D_L_diagonally_dominant': bool(d_dom.holds),
        'D_L_dominance_margin': float(d_dom.margin),
        'G_s_diagonally_dominant': bool(g_dom.holds),
        'G_s_dominance_margin': float(g_dom.margin),
        'worst_adjacent_ratio': float(adj.max_ratio),
        'worst_adjacent_pair': [int(adj.worst[0]), int(adj.worst[1])],
        'adjacent_pairs': int(adj.pairs),
        'adjacent_pairs_skipped': int(adj.skipped),
        'adjacent_share_below_half': float(adj.share_below),
        'theorem3_holds': bool(t3.holds),
        **extra,
        'seconds': time.perf_counter() - t0,
        'cpu_seconds': time.process_time() - c0,
    }


def _spread(values: np.ndarray) -> Dict[str, float]:
    """``min``, ``median``, ``max`` and ``relative_sd`` (sd / mean) of ``values``."""
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return {'min': math.nan, 'median': math.nan, 'max': math.nan, 'relative_sd': math.nan}
    mean = float(v.mean())
    return {'min': float(v.min()), 'median': float(np.median(v)), 'max': float(v.max()),
            'relative_sd': float(v.std() / mean) if mean else math.nan}


def model_fit(model: LayerControlModel, y: np.ndarray, power: np.ndarray,
              valid: Optional[np.ndarray] = None) -> Dict[str, Any]:
    """Least-squares scales of the control model for a measured map, and how well it fits.

    Fits ``y = c + k_own O u + k_carried B u`` over the voxels measured both in the map and
    by the model; ``k_own`` only when ``O u`` varies over them (at uniform power it is one
    with the offset, and is reported as None).

    Parameters
    ----------
    model : LayerControlModel
        The model of the map's layer.
    y : numpy.ndarray
        The map [px] (NaN where not measured).
    power : numpy.ndarray
        The table the layer ran with [W].
    valid : numpy.ndarray of bool, optional
        Voxels to use (default: those with a finite value).

    Returns
    -------
    dict
        ``voxels``, ``offset_px``, ``k_own_px_per_W``, ``k_carried_px_per_K``,
        ``correlation`` (of the prediction with the map), ``rms_residual_px``,
        ``map_sd_px``.
    """
    y = np.asarray(y, dtype=float)
    u = np.asarray(power, dtype=float)
    ok = model.measured & np.isfinite(y) & np.isfinite(u)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    if np.count_nonzero(ok) < 3:
        raise ValueError(f'the map has {np.count_nonzero(ok)} voxels the model measures; '
                         'a fit needs 3')
    own = np.asarray(model.own @ np.where(np.isfinite(u), u, 0.0))[ok]
    carried = np.asarray(model.carried @ np.where(np.isfinite(u), u, 0.0))[ok]
    varies = np.ptp(own) > 1e-9 * max(1.0, float(np.abs(own).max()))
    cols = [np.ones(own.size), carried] + ([own] if varies else [])
    a = np.column_stack(cols)
    coef, *_ = np.linalg.lstsq(a, y[ok], rcond=None)
    pred = a @ coef
    res = y[ok] - pred
    sd = float(np.std(y[ok]))
    r = float(np.corrcoef(pred, y[ok])[0, 1]) if np.ptp(pred) > 0 and sd > 0 else math.nan
    return {'voxels': int(np.count_nonzero(ok)), 'offset_px': float(coef[0]),
            'k_carried_px_per_K': float(coef[1]),
            'k_own_px_per_W': float(coef[2]) if varies else None,
            'correlation': r, 'rms_residual_px': float(np.sqrt(np.mean(res ** 2))),
            'map_sd_px': sd}
