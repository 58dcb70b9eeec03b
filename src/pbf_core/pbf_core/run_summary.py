"""Per-layer metrics of a run and its ``summary.json``; the gains a run showed; the bag check.

Each layer with a map gets, per region of :mod:`pbf_core.regions` (computed from that
layer's own map: the part is the voxels with ``counts > 0``, what a ``VoxelMap`` carries, so
that the summary can be checked against a bag with :func:`check_summary_against_maps`), the
voxel count, the mean melt-pool size, the RMS error and the mean power (:func:`layer_metrics`);
a run gets totals over an evaluation window (:func:`summarize_run`).

Errors are ``e = y_s - y_d`` (positive = melt pool too large), the sign of the report's error
maps; RMS values do not depend on the sign. Means ignore NaN (voxels with no sample); a power
NaN is the nominal power. Sizes are in the feature's unit (px), powers in W.
"""

import json
import math
from pathlib import Path
from typing import Any, Dict, Iterable, List, Optional, Sequence, Tuple, Union

import numpy as np

from . import regions
from .regions import CORNER_TRACKS, DEFAULT_DEPTH, REGIONS, SHORT_TRACK_FRACTION
from .run_files import load_run, RunData
from .voxelize import atomic_write

__all__ = ['WITHIN_FRACTION', 'SUMMARY_FILENAME', 'MIN_POWER_RANGE', 'layer_metrics',
           'summarize_run', 'write_summary', 'read_summary', 'region_gains',
           'check_summary_against_maps']

WITHIN_FRACTION = 0.1
"""Tolerance of the "within 10 % of the reference" metric."""

SUMMARY_FILENAME = 'summary.json'

_SUMMARY_VERSION = 2

PathLike = Union[str, Path]


def _mean(values: np.ndarray) -> float:
    v = values[np.isfinite(values)]
    return float(v.mean()) if v.size else math.nan


def _rms(values: np.ndarray) -> float:
    v = values[np.isfinite(values)]
    return float(np.sqrt(np.mean(v * v))) if v.size else math.nan


def layer_metrics(y_s: np.ndarray, counts: np.ndarray, shape: Tuple[int, int],
                  angle_deg: float, reference: Optional[float],
                  power: Optional[np.ndarray] = None, corner: Optional[float] = None,
                  far: Optional[float] = None) -> Dict[str, Any]:
    """Metrics of one layer (the per-layer entry of ``summary.json``, map and power parts).

    Parameters
    ----------
    y_s : array_like
        Voxel map, row-major ``ny * nx``, NaN = no sample.
    counts : array_like
        Samples per voxel; ``counts > 0`` is the part mask.
    shape : tuple of int
        ``(ny, nx)``.
    angle_deg : float
        Hatch direction of the layer [deg], for the short-track region.
    reference : float or None
        y_d; None or NaN gives NaN errors.
    power : array_like, optional
        Power table used for the layer, NaN already replaced by nominal; None
        leaves the power metrics out.
    corner : float, optional
        Width of the corner region [voxels] (:func:`corner_width`); without it the
        ``corner`` keys are left out.
    far : float, optional
        Far side of the layer's section [voxels] (:func:`far_side`); default from the map
        (:func:`corner_mask`).

    Returns
    -------
    dict
        ``n_<region>`` voxel counts, ``n_measured`` (part voxels with a finite
        value), ``y_<region>`` means, ``rms_error_<region>`` (RMS of
        ``y_s - y_d`` over the region's measured voxels) and, with ``power``,
        ``u_<region>`` means [W]. Region ``all`` is written without suffix
        (``y_mean``, ``u_mean``, ``rms_error``).
    """
    ny, nx = int(shape[0]), int(shape[1])
    y = np.asarray(y_s, dtype=np.float64).ravel()
    c = np.asarray(counts).ravel()
    if y.size != ny * nx or c.size != ny * nx:
        raise ValueError(f'map has {y.size} values and {c.size} counts, grid needs {ny * nx}')
    y = y.reshape(ny, nx)
    part = (c > 0).reshape(ny, nx)
    masks = regions.region_masks(part, angle_deg, corner=corner, far=far)
    ref = _as_float(reference)
    err = y - ref if ref is not None else np.full_like(y, np.nan)
    out: Dict[str, Any] = {'n_measured': int(np.count_nonzero(part & np.isfinite(y)))}
    u = None
    if power is not None:
        u = np.asarray(power, dtype=np.float64).ravel()
        if u.size != ny * nx:
            raise ValueError(f'power has {u.size} values, grid needs {ny * nx}')
        u = u.reshape(ny, nx)
    for region in (r for r in REGIONS if r in masks):
        m = masks[region]
        suffix = '' if region == 'all' else '_' + region
        out['n' + (suffix or '_part')] = int(np.count_nonzero(m))
        out['y' + (suffix or '_mean')] = _mean(y[m])
        out['rms_error' + suffix] = _rms(err[m])
        if u is not None:
            out['u' + (suffix or '_mean')] = _mean(u[m])
    return out


def _auto_reference(y: np.ndarray, part: np.ndarray) -> Optional[float]:
    """Median of the interior (depth 3) finite values, else of the part (SILC's 'auto')."""
    interior = regions.interior_mask(part, depth=DEFAULT_DEPTH)
    for m in (interior, part):
        v = y[m & np.isfinite(y)]
        if v.size:
            return float(np.median(v))
    return None


def _finite_or_none(value: float) -> Optional[float]:
    return float(value) if value is not None and math.isfinite(value) else None


def _as_float(value: Any) -> Optional[float]:
    """Return a summary value as a finite float, else None (null, NaN, text, booleans)."""
    if isinstance(value, bool) or value is None:
        return None
    try:
        out = float(value)
    except (TypeError, ValueError):
        return None
    return out if math.isfinite(out) else None


def _run_reference(run: RunData, override: Optional[float]) -> Tuple[Optional[float], str]:
    """Return the reference y_d of a run and where it came from."""
    if _as_float(override) is not None:
        return float(override), 'given'
    refs = [p.reference for _, p in sorted(run.powers.items()) if math.isfinite(p.reference)]
    if refs:
        return float(refs[-1]), 'power tables'
    if run.config.reference is not None:
        return run.config.reference, 'params.yaml'
    layers = run.layers
    # control_start of params.yaml even for an open-loop run, so that an open-loop run
    # gets the reference its closed-loop twin would pick
    start = run.config.control_start
    if (start - 1) in run.maps:
        base = start - 1
    else:
        before = [layer for layer in layers if layer < start]
        base = before[-1] if before else layers[-1]
    y = np.asarray(run.maps[base].y_s, dtype=np.float64).reshape(run.shape)
    ref = _auto_reference(y, run.part_mask(base))
    return ref, f'auto: interior median of layer {base}'


def _settling_layer(layers: List[int], means: List[float], reference: Optional[float],
                    start: Optional[int]) -> Optional[int]:
    """First layer (>= start) from which every later region mean is within 10 % of y_d."""
    if reference is None or not layers:
        return None
    first = None
    for layer, mean in zip(layers, means):
        if start is not None and layer < start:
            continue
        ok = math.isfinite(mean) and abs(mean - reference) <= WITHIN_FRACTION * abs(reference)
        if ok and first is None:
            first = layer
        elif not ok:
            first = None
    return first


def _jsonable(value: Any) -> Any:
    """Plain JSON types, NaN and inf as None."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if value is None or isinstance(value, str):
        return value
    return str(value)


def summarize_run(run_dir: PathLike, reference: Optional[float] = None,
                  window_start: Optional[int] = None) -> Dict[str, Any]:
    """Per-layer metrics of a run directory (the content of ``summary.json``).

    Parameters
    ----------
    run_dir : str or Path
        The run directory.
    reference : float, optional
        y_d to measure errors against. Default: the reference in the power
        tables, else ``reference`` of ``params.yaml`` if a number, else the
        SILC 'auto' rule (median over the interior of the map of layer
        ``control_start - 1`` of ``params.yaml``, for an open-loop run too, else
        of the last layer).
        Give the closed-loop run's y_d when summarising an open-loop run for
        comparison.
    window_start : int, optional
        First layer of the evaluation window of the run totals; default
        ``control_start + 10`` (the paper's "by layer 20"), or the last layer
        when the run is shorter, or 0 for an open-loop run.

    Returns
    -------
    dict
        ``version``, ``run_dir``, ``part``, ``grid``, ``control_start``,
        ``nominal_power``, ``reference``, ``reference_source``, ``regions``
        (definitions), ``layers`` (one dict per layer with a map: ``layer``,
        ``hatch_angle``, ``corner_far_side`` (:func:`far_side`, null without the part),
        ``controlled``, ``has_power_table``, ``gamma`` (the learning gain that made the
        layer's power table, from its file; null without one or in a file without it),
        ``law``, ``k_own`` and ``k_carried`` (the law that made the table and, for the
        model law, its scales [px/W, px/K]; null without them),
        ``samples_received``, ``samples_expected`` and the keys of
        :func:`layer_metrics`, power included, plus ``within_10pct_<region>``)
        and ``totals`` (over the window: pooled ``rms_error`` and
        ``rms_error_edge``, ``mean_abs_edge_error`` = mean over layers of
        ``|y_edge - y_d|``, ``settling_layer_<region>`` = first layer from
        ``control_start`` on after which the region mean stays within 10 %,
        final ``u_edge`` and ``u_interior``).

    Raises
    ------
    FileNotFoundError, ValueError
        As :func:`load_run`.
    """
    run = load_run(run_dir)
    ref, source = _run_reference(run, reference)
    shape = run.shape
    entries = []
    pooled: Dict[str, List[np.ndarray]] = {'all': [], 'edge': []}
    start = run.control_start
    last = run.layers[-1]
    if window_start is None:
        window_start = 0 if start is None else min(start + 10, last)
    for layer in run.layers:
        m = run.maps[layer]
        angle = run.angle(layer)
        far = run.far_side(layer)
        entry: Dict[str, Any] = {
            'layer': layer, 'hatch_angle': angle, 'corner_far_side': far,
            'controlled': start is not None and layer >= start,
            'has_power_table': layer in run.powers,
            'gamma': _finite_or_none(run.powers[layer].gamma) if layer in run.powers else None,
            'law': run.powers[layer].law if layer in run.powers else None,
            'k_own': (_finite_or_none(run.powers[layer].k_own) if layer in run.powers
                      else None),
            'k_carried': (_finite_or_none(run.powers[layer].k_carried) if layer in run.powers
                          else None),
            'samples_received': int(m.samples_received),
            'samples_expected': int(m.samples_expected),
        }
        entry.update(layer_metrics(m.y_s, m.counts, shape, angle, ref,
                                   run.power_of_layer(layer), corner=run.corner_width,
                                   far=far))
        for region in REGIONS:
            key = 'y_mean' if region == 'all' else f'y_{region}'
            mean = entry[key]
            entry[f'within_10pct_{region}'] = (
                None if ref is None or not math.isfinite(mean)
                else bool(abs(mean - ref) <= WITHIN_FRACTION * abs(ref)))
        if layer >= window_start and ref is not None:
            y = np.asarray(m.y_s, dtype=np.float64).reshape(shape)
            part = run.part_mask(layer)
            err = (y - ref)
            pooled['all'].append(err[part])
            pooled['edge'].append(err[regions.edge_mask(part)])
        entries.append(entry)
    window = [e for e in entries if e['layer'] >= window_start]
    totals: Dict[str, Any] = {'window_start': window_start, 'window_end': last}
    for region, key in (('all', 'rms_error'), ('edge', 'rms_error_edge')):
        vals = np.concatenate(pooled[region]) if pooled[region] else np.zeros(0)
        totals[key] = _rms(vals)
    edge_errs = [abs(e['y_edge'] - ref) for e in window
                 if ref is not None and math.isfinite(e['y_edge'])]
    totals['mean_abs_edge_error'] = float(np.mean(edge_errs)) if edge_errs else math.nan
    layers = [e['layer'] for e in entries]
    for region in REGIONS:
        key = 'y_mean' if region == 'all' else f'y_{region}'
        totals[f'settling_layer_{region}'] = _settling_layer(
            layers, [e[key] for e in entries], ref, start if start is not None else 0)
    settled = [totals[f'settling_layer_{r}'] for r in ('interior', 'edge', 'short', 'corner')]
    totals['settling_layer_regions'] = (None if any(s is None for s in settled)
                                        else max(settled))
    totals['final_u_edge'] = entries[-1]['u_edge']
    totals['final_u_interior'] = entries[-1]['u_interior']
    return _jsonable({
        'version': _SUMMARY_VERSION,
        'run_dir': str(run.run_dir),
        'part': run.config.part,
        'grid': run.grid.to_dict(),
        'control_start': start,
        'nominal_power': run.nominal_power,
        'reference': ref,
        'reference_source': source,
        'regions': {
            'part': 'voxels with counts > 0 in the layer',
            'edge': 'part voxels with a 4-neighbour outside the part',
            'interior': f'part voxels at least {DEFAULT_DEPTH} voxels from the edge',
            'short': (f'part voxels whose chord along the hatch direction is at most '
                      f"{SHORT_TRACK_FRACTION:.3g} of the layer's longest"),
            'corner': (f"part voxels of the layer's last {CORNER_TRACKS} hatch tracks "
                       '(centre within that many hatch spacings of the far side along '
                       'the raster direction; far side from the '
                       + ('part geometry' if run.part is not None else 'voxel map') + ')'),
            'interior_depth': DEFAULT_DEPTH,
            'short_track_fraction': SHORT_TRACK_FRACTION,
            'corner_tracks': CORNER_TRACKS,
            'corner_width_voxels': run.corner_width,
            'error': 'y_s - y_d',
        },
        'layers': entries,
        'totals': totals,
    })


MIN_POWER_RANGE = 2.0
"""Least spread of a region's mean power [W] over the layers for :func:`region_gains`."""


def region_gains(summary: Dict[str, Any], first_layer: Optional[int] = None,
                 min_power_range: float = MIN_POWER_RANGE) -> Dict[str, Dict[str, Any]]:
    """Gain ``dy/du`` of each region's mean that a run shows, by least squares over its layers.

    Each layer gives one point per region: its mean power ``u_<region>`` [W] and its mean
    melt-pool size ``y_<region>``. A straight line through the points of the layers from
    ``first_layer`` on has the slope the controller met: SILC's error in that region shrinks
    by about ``1 - gamma * gain`` per layer. It includes the heat a region's own power leaves
    in its background (the whole region's power moves together). The line only means that
    when every point is the same region, so a region whose voxel count changes over those
    layers (a part whose sections change, like the half ellipsoid) gets no gain.

    Parameters
    ----------
    summary : dict
        A run's summary (:func:`summarize_run`).
    first_layer : int, optional
        First layer used; default ``control_start - 1`` (the last nominal layer and every
        controlled one), or 0 without a ``control_start``.
    min_power_range : float
        A region whose mean power spans less than this [W] gets no gain (an open-loop run,
        or a region SILC left alone).

    Returns
    -------
    dict
        Per region (:data:`REGIONS`): ``gain`` [unit/W] and ``gain_stderr`` (None when not
        determined, and then ``reason`` says why), ``intercept``, ``layers`` (points used),
        ``power_range`` [W], ``first_layer`` and the points themselves, ``powers`` [W] and
        ``sizes``.
    """
    start = summary.get('control_start')
    if first_layer is None:
        first_layer = max(int(start) - 1, 0) if start is not None else 0
    out: Dict[str, Dict[str, Any]] = {}
    for region in REGIONS:
        suffix = 'mean' if region == 'all' else region
        count = 'n_part' if region == 'all' else f'n_{region}'
        rows = [row for row in summary['layers'] if row['layer'] >= first_layer
                and all(_as_float(row.get(k)) is not None
                        for k in (f'u_{suffix}', f'y_{suffix}'))]
        u = np.array([row[f'u_{suffix}'] for row in rows], dtype=float)
        y = np.array([row[f'y_{suffix}'] for row in rows], dtype=float)
        sizes = {row.get(count) for row in rows}
        spread = float(np.ptp(u)) if u.size else 0.0
        entry: Dict[str, Any] = {'gain': None, 'gain_stderr': None, 'intercept': None,
                                 'layers': int(u.size), 'power_range': spread, 'reason': None,
                                 'first_layer': int(first_layer), 'powers': u.tolist(),
                                 'sizes': y.tolist()}
        if u.size < 3:
            entry['reason'] = f'{u.size} layers with a size and a power'
        elif len(sizes) > 1:
            entry['reason'] = 'the region changes from layer to layer'
        elif spread < min_power_range:
            entry['reason'] = f'power spans {spread:.2g} W'
        else:
            slope, intercept = np.polyfit(u, y, 1)
            resid = y - (slope * u + intercept)
            sxx = float(np.sum((u - u.mean()) ** 2))
            entry.update(gain=float(slope), intercept=float(intercept),
                         gain_stderr=float(math.sqrt(float(resid @ resid) / (u.size - 2)
                                                     / sxx)))
        out[region] = entry
    return out


def write_summary(run_dir: PathLike, summary: Optional[Dict[str, Any]] = None,
                  **kwargs) -> Path:
    """Write ``RUN/summary.json`` atomically (NaN written as null).

    Parameters
    ----------
    run_dir : str or Path
        The run directory.
    summary : dict, optional
        A summary from :func:`summarize_run`; computed (with ``kwargs``) if None.
    **kwargs
        Passed to :func:`summarize_run`.

    Returns
    -------
    Path
        The written file.
    """
    if summary is None:
        summary = summarize_run(run_dir, **kwargs)
    text = json.dumps(_jsonable(summary), indent=1, allow_nan=False) + '\n'
    return atomic_write(Path(run_dir) / SUMMARY_FILENAME, lambda f: f.write(text.encode()))


def read_summary(path: PathLike) -> Dict[str, Any]:
    """Read a ``summary.json`` (a run directory or the file itself)."""
    path = Path(path)
    if path.is_dir():
        path = path / SUMMARY_FILENAME
    return json.loads(path.read_text())


# --------------------------------------------------------------------------- bag check

_MAP_KEYS = ('n_part', 'n_measured', 'n_interior', 'n_edge', 'n_short', 'n_corner',
             'y_mean', 'y_interior', 'y_edge', 'y_short', 'y_corner',
             'rms_error', 'rms_error_interior', 'rms_error_edge', 'rms_error_short',
             'rms_error_corner')
"""Map-derived keys of a summary layer entry, checked by :func:`check_summary_against_maps`."""


def _diff(a: Any, b: Any) -> float:
    fa = _as_float(a)
    fb = _as_float(b)
    if fa is None and fb is None:
        return 0.0
    if fa is None or fb is None:
        return math.inf
    return abs(fa - fb)


def check_summary_against_maps(summary: Dict[str, Any],
                               maps: Iterable[Tuple[int, Sequence[float], Sequence[int]]]
                               ) -> float:
    """Largest absolute difference between ``summary.json`` and voxel maps from the bag.

    Every map-derived metric (region voxel counts, measured voxels, region
    means and RMS errors) of each ``(layer, values, counts)`` is recomputed with
    the summary's grid, hatch angle, corner width and reference and compared with the
    summary's entry of that layer.

    Parameters
    ----------
    summary : dict
        From :func:`summarize_run` or :func:`read_summary`.
    maps : iterable of (int, array_like, array_like)
        ``(VoxelMap.layer, VoxelMap.values, VoxelMap.counts)``; if a layer
        occurs more than once, the last one counts (the node's final map).

    Returns
    -------
    float
        The largest difference; ``inf`` when a map's layer is not in the
        summary, a summary layer has no map, or one side is null and the other
        a number. ``0.0`` for two empty sets.
    """
    grid = summary['grid']
    shape = (int(grid['ny']), int(grid['nx']))
    ref = summary.get('reference')
    entries = {int(e['layer']): e for e in summary.get('layers', [])}
    # a version 1 summary (before the corner region) is checked on the other regions
    width = _as_float(summary.get('regions', {}).get('corner_width_voxels'))
    keys = _MAP_KEYS if width is not None else tuple(k for k in _MAP_KEYS if 'corner' not in k)
    last = {int(layer): (values, counts) for layer, values, counts in maps}
    if set(last) != set(entries):
        return math.inf
    worst = 0.0
    for layer, (values, counts) in last.items():
        e = entries[layer]
        angle = e.get('hatch_angle')
        got = layer_metrics(np.asarray(values, dtype=np.float64), np.asarray(counts), shape,
                            0.0 if angle is None else float(angle), ref, corner=width,
                            far=_as_float(e.get('corner_far_side')))
        for key in keys:
            worst = max(worst, _diff(got[key], e.get(key)))
    return worst
