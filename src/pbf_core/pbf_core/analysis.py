"""Output controllability of one planned layer: the numbers behind ``pbf analyze``.

:func:`analyze_layer` plans the layer (:func:`pbf_core.scanpath.plan_layer`), builds the
paper's control-oriented thermal model over the layer's footprint (top ``L`` layers, the
substrate below, powder excluded, one sample period per step) and its layer-domain gain
``G_s = Q D_L P`` (:func:`pbf_core.layer_model.layer_gain`, truncated build), then applies the
checks of :mod:`pbf_core.controllability`:

* Theorem 2 on ``G_s`` restricted to the voxels that hold samples (voxels the path never
  visits are neither controlled nor measured, so they are reported as ``empty_voxels`` and
  left out of the rank; a voxel with positions but no measurement is kept and makes the rank
  fall short, which is what Theorem 2 must flag);
* strict diagonal dominance of ``D_L`` and of ``G_s`` (Lemma, Corollary);
* Theorem 3 (non-negative, dominant ``D_L``, forward P, average Q);
* the adjacent-ratio test of Eq. D_remark.
"""

from typing import Any, Dict, Optional

import numpy as np

from . import controllability as ctl
from .geometry import Part
from .grid import VoxelGrid
from .layer_model import layer_gain
from .plant import window_mask
from .scanpath import plan_layer, ScanParams
from .thermal import STEEL, ThermalModel


def layer_model(part: Part, layer: int, positions: np.ndarray, mesh_size: float,
                window_layers: int, sample_rate: float, margin: float = 0.3) -> ThermalModel:
    """Return the control-oriented thermal model of ``layer`` around its path.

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
                  mesh_size: float = 0.1, window_layers: int = 3,
                  measurement: str = 'surface_sum', tol: float = 1e-6) -> Dict[str, Any]:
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
    mesh_size, window_layers : float, int
        Thermal model mesh [mm] and ``L``.
    measurement : {'surface_sum', 'last_laser'}
        Linear measurement (Examples 1, 2).
    tol : float
        Truncation tolerance of ``D_L`` (see :func:`pbf_core.layer_model.d_l_truncated`).

    Returns
    -------
    dict
        ``num_samples``, ``num_voxels``, ``empty_voxels``, ``rank_G_s``,
        ``G_s_full_row_rank``, ``D_L_diagonally_dominant``, ``D_L_dominance_margin``,
        ``G_s_diagonally_dominant``, ``G_s_dominance_margin``, ``worst_adjacent_ratio``,
        ``theorem1_holds``, ``theorem3_holds`` and a few more.
    """
    params = ScanParams() if params is None else params
    plan = plan_layer(part, layer, params, grid)
    if plan.num_samples < 1:
        raise ValueError(f'layer {layer} has no camera sample to analyse')
    model = layer_model(part, layer, plan.positions, mesh_size, window_layers,
                        params.sample_rate)
    gain = layer_gain(model, plan.positions, plan.sample_sets, measurement=measurement,
                      mode=lookup, tol=tol)
    counts = np.asarray(gain.q.getnnz(axis=1)).ravel()
    visited = np.array([len(s) > 0 for s in plan.sample_sets])
    keep = np.flatnonzero(visited)
    g_s = gain.g_s.tocsr()[keep][:, keep] if hasattr(gain.g_s, 'tocsr') \
        else np.asarray(gain.g_s)[np.ix_(keep, keep)]
    rank = ctl.theorem2(g_s)
    d_dom = ctl.diagonal_dominance(gain.d_l)
    g_dom = ctl.diagonal_dominance(g_s)
    t1 = ctl.theorem1(gain.d_l)
    t3 = ctl.theorem3(gain.d_l, plan.sample_sets)
    adj = ctl.adjacent_ratio(gain.d_l)
    return {
        'part': part.name,
        'layer': int(layer),
        'lookup': lookup,
        'sample_rate': params.sample_rate,
        'voxel_size': plan.grid.voxel_size,
        'num_samples': plan.num_samples,
        'num_voxels': int(keep.size),
        'grid_voxels': plan.grid.num_voxels,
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
        'theorem3_holds': bool(t3.holds),
        'D_L_error_bound': float(gain.error_bound),
    }
