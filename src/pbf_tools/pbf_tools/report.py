"""Report of a run directory: the figures of the paper's Section V and ``summary.json``.

``pbf report RUN_DIR [--compare OTHER_RUN_DIR] [--layers 0,9,19]`` writes
``RUN_DIR/summary.json`` (:func:`pbf_core.run_summary.write_summary`) and
``RUN_DIR/report/index.html`` with these PNGs:

``maps_layer_<l>.png`` (Fig. Result, Fig. Data10)
    voxel maps of the power table used for layer ``l`` [W] and of the error
    ``y_s - y_d`` [px] on the voxel grid (extent in mm, voxels outside the
    layer's part or without a sample transparent). With ``--compare`` the
    compared run comes first (left, as the paper's open loop), then this run;
    both share colour scales. Default layers: the first, the last open-loop
    layer (``control_start - 1``), ``control_start + 10`` and the last.
``regional_avg.png`` / ``regional_pwr.png`` (Fig. regional_avg, regional_pwr)
    mean melt-pool size and mean power of the regions ``all``, ``interior``,
    ``edge``, ``short`` (short tracks) and ``corner`` (the paper's: the last ten
    tracks) against layer, with the reference
    (and its +-10 % band) or the nominal power, and the control start marked;
    the compared run dashed.
``avg_all.png`` / ``avg_edge.png`` (Fig. DataAvgAll, DataAvgEdg)
    layer average of all outputs and of the edge outputs, this run (red)
    against the compared run (black).
``law_scales.png`` (a run of the model-based law)
    the scales the law learned from the maps, ``k_own`` and ``k_carried``, against layer.

Plots against layer mark the control start with the run's learning law and the first
layer of every gain set while the build ran.

Regions are those of :mod:`pbf_core.regions`, computed per layer from that
layer's map. The compared run's errors are measured against *this* run's
reference, and its totals over *this* run's evaluation window
(``summary['totals']['window_start']`` to its own last layer), so that both runs
are judged by the same y_d over the same layers.
"""

import argparse
import html
import math
import os
from pathlib import Path
import sys
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Union

from matplotlib import colormaps
from matplotlib.figure import Figure
import numpy as np
from pbf_core import regions, run_files, run_summary
from pbf_core.voxelize import atomic_write

__all__ = ['REPORT_DIRNAME', 'default_layers', 'render_report', 'main']

REPORT_DIRNAME = 'report'

_REGION_LABELS = {'all': 'all part voxels', 'interior': 'interior', 'edge': 'edge',
                  'short': 'short tracks', 'corner': 'corner (last 10 tracks)'}
_REGION_COLOURS = {'all': 'tab:grey', 'interior': 'tab:blue', 'edge': 'tab:red',
                   'short': 'tab:orange', 'corner': 'tab:purple'}
_DPI = 110
_LAW_LABELS = {'p': 'P-type law', 'model': 'model-based law'}

PathLike = Union[str, Path]


class _Run:
    """A loaded run: its data, summary and label."""

    def __init__(self, run_dir: PathLike, reference: Optional[float] = None,
                 window_start: Optional[int] = None) -> None:
        self.data = run_files.load_run(run_dir)
        self.summary = run_summary.summarize_run(run_dir, reference=reference,
                                                 window_start=window_start)
        self.by_layer = {e['layer']: e for e in self.summary['layers']}
        start = self.data.control_start
        loop = 'open loop' if start is None else f'closed loop from layer {start}'
        self.label = f'{self.data.run_dir.name} ({loop})'
        self.short = 'open loop' if start is None else 'closed loop'

    def series(self, key: str) -> Tuple[np.ndarray, np.ndarray]:
        """Layers and values of a per-layer summary key (None as NaN)."""
        layers = np.array(self.data.layers, dtype=float)
        vals = np.array([_num(self.by_layer[layer].get(key)) for layer in self.data.layers])
        return layers, vals

    def maps(self, layer: int) -> Tuple[np.ndarray, np.ndarray]:
        """Power (on part voxels) and error maps ``(ny, nx)`` of ``layer``."""
        shape = self.data.shape
        part = self.data.part_mask(layer)
        power = self.data.power_of_layer(layer).reshape(shape)
        power = np.where(part, power, np.nan)
        y = np.asarray(self.data.maps[layer].y_s, dtype=np.float64).reshape(shape)
        ref = self.summary['reference']
        err = np.where(part, y - ref, np.nan) if ref is not None else np.full(shape, np.nan)
        return power, err


def _law(run: _Run) -> str:
    """Return the run's learning law (``'p'`` or ``'model'``; its params.yaml's silc law)."""
    return str(run.data.config.node_values('silc').get('law', 'p'))


def law_history(run_dir: PathLike) -> List[Dict[str, Any]]:
    """Return the model law's per-map scales saved in ``RUN/silc_state`` (empty if none)."""
    from pbf_core.silc import SilcState, STATE_FILENAME
    path = Path(run_dir) / 'silc_state' / STATE_FILENAME
    try:
        return list(SilcState.load(path).law.history)
    except (OSError, ValueError, KeyError):
        return []


def _num(value: Any) -> float:
    return math.nan if value is None else float(value)


def default_layers(layers: Sequence[int], control_start: Optional[int]) -> List[int]:
    """Layers of the map figures: first, last open-loop, ``control_start + 10``, last.

    Parameters
    ----------
    layers : sequence of int
        Layers of the run, ascending.
    control_start : int or None
        First closed-loop layer (None for open loop).

    Returns
    -------
    list of int
        The wanted layers that exist, ascending, without repeats.
    """
    if not layers:
        return []
    want = [layers[0], layers[-1]]
    if control_start is not None:
        want += [control_start - 1, control_start + 10]
    have = set(layers)
    return sorted({w for w in want if w in have})


# --------------------------------------------------------------------------- figures


def _imshow(fig: Figure, ax, data: np.ndarray, grid, cmap_name: str, vmin: float,
            vmax: float, label: str):
    cmap = colormaps[cmap_name].copy()
    cmap.set_bad((0.0, 0.0, 0.0, 0.0))
    x0, y0, x1, y1 = grid.bounds
    im = ax.imshow(np.ma.masked_invalid(data), origin='lower', extent=(x0, x1, y0, y1),
                   cmap=cmap, vmin=vmin, vmax=vmax, interpolation='nearest')
    ax.set_xlabel('x [mm]')
    ax.set_ylabel('y [mm]')
    ax.set_aspect('equal')
    fig.colorbar(im, ax=ax, label=label, shrink=0.85)


def _limits(arrays: List[np.ndarray], symmetric: bool) -> Tuple[float, float]:
    vals = np.concatenate([a[np.isfinite(a)].ravel() for a in arrays] + [np.zeros(0)])
    if vals.size == 0:
        return (-1.0, 1.0) if symmetric else (0.0, 1.0)
    if symmetric:
        m = float(np.percentile(np.abs(vals), 99))
        m = m if m > 0 else 1.0
        return -m, m
    lo, hi = float(vals.min()), float(vals.max())
    if hi - lo < 1e-9:
        lo, hi = lo - 1.0, hi + 1.0
    return lo, hi


def _map_figure(runs: List[_Run], layer: int, path: Path) -> Path:
    """Power and error maps of ``layer`` for each run, side by side."""
    panels = []
    for run in runs:
        if layer in run.data.maps:
            panels.append((run, *run.maps(layer)))
        else:
            panels.append((run, None, None))
    p_lim = _limits([p for _, p, _ in panels if p is not None], symmetric=False)
    e_lim = _limits([e for _, _, e in panels if e is not None], symmetric=True)
    fig = Figure(figsize=(4.6 * 2 * len(runs), 4.0), dpi=_DPI)
    axes = fig.subplots(1, 2 * len(runs), squeeze=False)[0]
    unit = runs[-1].data.maps[layer].unit or 'px'
    for k, (run, power, err) in enumerate(panels):
        ax_p, ax_e = axes[2 * k], axes[2 * k + 1]
        angle = run.data.angle(layer)
        if power is None:
            for ax in (ax_p, ax_e):
                ax.text(0.5, 0.5, f'no map of layer {layer}', ha='center', va='center',
                        transform=ax.transAxes)
                ax.set_axis_off()
            continue
        _imshow(fig, ax_p, power, run.data.grid, 'viridis', *p_lim, 'power [W]')
        _imshow(fig, ax_e, err, run.data.grid, 'RdBu_r', *e_lim, f'error y_s - y_d [{unit}]')
        ax_p.set_title(f'{run.short}: power, layer {layer}\npath angle {angle:.0f} deg',
                       fontsize=9)
        ax_e.set_title(f'{run.short}: error, layer {layer}\npath angle {angle:.0f} deg',
                       fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    return path


def _mark_start(ax, run: _Run) -> None:
    """Mark the control start and, when the gain was changed live, each new gain's first layer."""
    start = run.data.control_start
    if start is not None:
        law = _law(run)
        ax.axvline(start, color='k', linestyle=':', linewidth=1.0,
                   label=f'control start (layer {start}, {_LAW_LABELS.get(law, law)})')
    for gamma, first, _ in gamma_changes(run.summary)[1:]:
        # the first layer built with a table of the new gain (its map shows the effect)
        ax.axvline(first, color='0.45', linestyle='--', linewidth=1.0,
                   label=f'gamma {_fmt(gamma)} (tables from layer {first})')


def _regional_figure(runs: List[_Run], prefix: str, ylabel: str, title: str,
                     level: Optional[float], level_label: str, band: bool,
                     path: Path) -> Path:
    """Region means of ``prefix`` ('y' or 'u') against layer; compared run dashed."""
    fig = Figure(figsize=(9.0, 4.2), dpi=_DPI)
    ax = fig.subplots()
    main = runs[-1]
    for run in runs:
        dashed = run is not main
        for region in regions.REGIONS:
            key = f'{prefix}_mean' if region == 'all' else f'{prefix}_{region}'
            x, v = run.series(key)
            label = _REGION_LABELS[region] + (f' ({run.short})' if len(runs) > 1 else '')
            ax.plot(x, v, marker='.' if not dashed else None,
                    linestyle='--' if dashed else '-', color=_REGION_COLOURS[region],
                    linewidth=1.0 if dashed else 1.6, alpha=0.7 if dashed else 1.0,
                    label=label)
    if level is not None:
        ax.axhline(level, color='k', linewidth=1.0, label=level_label)
        if band:
            ax.axhspan(level * (1 - run_summary.WITHIN_FRACTION),
                       level * (1 + run_summary.WITHIN_FRACTION), color='k', alpha=0.07,
                       label='+-10 %')
    _mark_start(ax, main)
    ax.set_xlabel('layer')
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    # Beside the axes, not over the curves (they fill the plot where control acts).
    ax.legend(fontsize=7, loc='upper left', bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    fig.savefig(path)
    return path


def _average_figure(runs: List[_Run], key: str, title: str, unit: str,
                    path: Path) -> Path:
    """Layer average ``key`` of this run (red) and the compared run (black)."""
    fig = Figure(figsize=(7.0, 3.6), dpi=_DPI)
    ax = fig.subplots()
    main = runs[-1]
    for run in runs:
        x, v = run.series(key)
        colour = 'tab:red' if run is main else 'k'
        ax.plot(x, v, color=colour, marker='.', linewidth=1.4, label=run.label)
    ref = main.summary['reference']
    if ref is not None:
        ax.axhline(ref, color='tab:green', linestyle='--', linewidth=1.0,
                   label=f'reference {ref:.4g} {unit}')
    _mark_start(ax, main)
    ax.set_xlabel('layer')
    ax.set_ylabel(f'melt-pool area [{unit}]')
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    return path


def _gains_of(run: _Run) -> List[float]:
    """Return the learning gains the run's tables were made with (params.yaml's if one)."""
    changed = gamma_changes(run.summary)
    if changed:
        return list(dict.fromkeys(g for g, _, _ in changed))
    gamma = run.data.config.gamma
    return [] if gamma is None else [gamma]


def _gain_text(entry: dict, gammas: Sequence[float], unit: str) -> str:
    if entry['gain'] is None:
        return f'not determined ({entry["reason"]})'
    text = f'{entry["gain"]:.3g} +- {entry["gain_stderr"]:.2g} {unit}/W'
    if len(gammas) == 1:
        text += f', 1 - gamma gain = {1.0 - gammas[0] * entry["gain"]:.3f} per layer'
    elif gammas:
        text += ', 1 - gamma gain = ' + ' / '.join(
            f'{1.0 - g * entry["gain"]:.3f} (gamma {_fmt(g)})' for g in gammas) + ' per layer'
    return text


def _gain_figure(run: _Run, unit: str, path: Path) -> Path:
    """Region mean size against region mean power, layer by layer, with the fitted gains."""
    gains = run_summary.region_gains(run.summary)
    gammas = _gains_of(run)
    fig = Figure(figsize=(7.0, 4.2), dpi=_DPI)
    ax = fig.subplots()
    for region in regions.REGIONS:
        g = gains[region]
        if not g['layers']:
            continue
        u, y = np.array(g['powers']), np.array(g['sizes'])
        label = f'{_REGION_LABELS[region]}: {_gain_text(g, gammas, unit)}'
        colour = _REGION_COLOURS[region]
        ax.plot(u, y, '.', color=colour, label=label)
        if g['gain'] is not None:
            line = np.array([u.min(), u.max()])
            ax.plot(line, g['intercept'] + g['gain'] * line, '-', color=colour, linewidth=1.0)
    ax.set_xlabel('region mean power [W]')
    ax.set_ylabel(f'region mean melt-pool size [{unit}]')
    first = gains['all']['first_layer']
    ax.set_title(f'Gain seen by SILC (layers {first} on, least squares per region)')
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc='upper left')
    fig.tight_layout()
    fig.savefig(path)
    return path


def _law_figure(run: _Run, history: List[Dict[str, Any]], path: Path) -> Path:
    """Plot the model law's learned scales against layer (axes px/W, px per model unit)."""
    fig = Figure(figsize=(7.0, 3.6), dpi=_DPI)
    ax = fig.subplots()
    layers = [h['layer'] for h in history]
    own = [_num(h.get('k_own')) for h in history]
    carried = [_num(h.get('k_carried')) for h in history]
    ax.plot(layers, own, marker='.', color='tab:blue', label='k_own [px/W]')
    ax.set_ylabel('k_own [px/W]', color='tab:blue')
    right = ax.twinx()
    right.plot(layers, carried, marker='.', color='tab:orange', label='k_carried')
    right.set_ylabel('k_carried [px per model unit]', color='tab:orange')
    _mark_start(ax, run)
    ax.set_xlabel('layer (of the map)')
    ax.set_title('Scales the model-based law learned from the maps')
    ax.grid(alpha=0.3)
    handles = ax.get_legend_handles_labels()
    more = right.get_legend_handles_labels()
    ax.legend(handles[0] + more[0], handles[1] + more[1], fontsize=7, loc='best')
    fig.tight_layout()
    fig.savefig(path)
    return path


# --------------------------------------------------------------------------- html


def _flatten(data: Any, prefix: str = '') -> List[Tuple[str, str]]:
    if isinstance(data, dict):
        out = []
        for k, v in data.items():
            out += _flatten(v, f'{prefix}.{k}' if prefix else str(k))
        return out
    return [(prefix, str(data))]


def _fmt(value: Any, digits: int = 4) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return '-'
    if isinstance(value, float):
        return f'{value:.{digits}g}'
    return str(value)


def _reduction(ours: Any, theirs: Any) -> Optional[float]:
    if ours is None or theirs is None or not theirs:
        return None
    return 100.0 * (1.0 - float(ours) / float(theirs))


def gamma_changes(summary: Dict[str, Any]) -> List[Tuple[float, int, int]]:
    """Return the learning gains a run's tables were made with, when there were several.

    Parameters
    ----------
    summary : dict
        ``summary.json`` of the run (per-layer ``gamma``).

    Returns
    -------
    list of (float, int, int)
        ``(gamma, first layer, last layer)`` spans in layer order; empty when every recorded
        table used one gain (or none is recorded).
    """
    spans: List[List[Any]] = []
    for row in summary.get('layers', []):
        g = row.get('gamma')
        if g is None:
            continue
        if spans and spans[-1][0] == g and spans[-1][2] == row['layer'] - 1:
            spans[-1][2] = row['layer']
        else:
            spans.append([g, row['layer'], row['layer']])
    if len({s[0] for s in spans}) < 2:
        return []
    return [tuple(s) for s in spans]


def _key_numbers(runs: List[_Run]) -> List[Tuple[str, str]]:
    main = runs[-1]
    t = main.summary['totals']
    rows = [('reference y_d', f"{_fmt(main.summary['reference'])} "
                              f"({main.summary['reference_source']})"),
            ('evaluation window', f"layers {t['window_start']} to {t['window_end']}")]
    for region in ('interior', 'edge', 'short', 'corner', 'all'):
        settled = t[f'settling_layer_{region}']
        unsettled = ('-' if main.summary['reference'] is None
                     else f"not within 10 % at the last layer ({t['window_end']})")
        rows.append((f'{_REGION_LABELS[region]}: mean within 10 % of y_d from layer '
                     '(and after)', unsettled if settled is None else _fmt(settled)))
    rows.append(('simulated plant', main.data.config.plant_description()))
    rows += [('RMS error, all voxels (window)', _fmt(t['rms_error'])),
             ('RMS error, edge voxels (window)', _fmt(t['rms_error_edge'])),
             ('mean |edge average - y_d| (window)', _fmt(t['mean_abs_edge_error'])),
             ('last layer: edge / interior power [W]',
              f"{_fmt(t['final_u_edge'])} / {_fmt(t['final_u_interior'])}")]
    law = _law(main)
    if law == 'model':
        history = law_history(main.data.run_dir)
        last = history[-1] if history else {}
        text = 'model-based' + ('' if not last else (
            f", last scales (map of layer {last['layer']}): k_own {_fmt(last.get('k_own'))} "
            f"px/W, k_carried {_fmt(last.get('k_carried'))}"))
    else:
        text = f'P-type, gamma {_fmt(main.data.config.gamma)}'
    rows.append(('learning law', text))
    gammas = _gains_of(main)
    changed = gamma_changes(main.summary)
    if changed:
        rows.append(('learning gain changed during the build (ros2 param set)',
                     '; '.join(f'{_fmt(g)} for the tables of layers {a}-{b}'
                               for g, a, b in changed)))
    gains = run_summary.region_gains(main.summary)
    unit = main.data.maps[main.data.layers[0]].unit or 'px'
    for region in ('interior', 'edge', 'short', 'corner'):
        rows.append((f'{_REGION_LABELS[region]}: gain d y / d u seen by SILC',
                     _gain_text(gains[region], gammas, unit)))
    if len(runs) > 1:
        other = runs[0].summary['totals']
        rows += [
            (f'compared run ({runs[0].label}): RMS error, edge (window)',
             _fmt(other['rms_error_edge'])),
            ('edge RMS error reduction vs compared run [%]',
             _fmt(_reduction(t['rms_error_edge'], other['rms_error_edge']), 3)),
            ('RMS error reduction, all voxels, vs compared run [%]',
             _fmt(_reduction(t['rms_error'], other['rms_error']), 3)),
            ('edge-average error reduction vs compared run [%]',
             _fmt(_reduction(t['mean_abs_edge_error'], other['mean_abs_edge_error']), 3)),
        ]
    return rows


def _table(rows: List[Tuple[str, str]]) -> str:
    body = '\n'.join(f'<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>'
                     for k, v in rows)
    return f'<table>\n{body}\n</table>'


_CSS = ('body{font-family:sans-serif;max-width:1100px;margin:1em auto;padding:0 1em}'
        'table{border-collapse:collapse;margin:0.5em 0}'
        'th,td{border:1px solid #ccc;padding:2px 8px;text-align:left;font-size:90%}'
        'th{background:#f4f4f4;font-weight:normal}img{max-width:100%}'
        'figure{margin:1em 0}figcaption{font-size:90%;color:#444}')


def _write_html(path: Path, runs: List[_Run], figures: List[Tuple[str, str]]) -> Path:
    main = runs[-1]
    title = f'PBF run report: {main.label}'
    if len(runs) > 1:
        title += f' vs {runs[0].label}'
    parts = [f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
             f'<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>',
             f'<h1>{html.escape(title)}</h1>',
             f'<p>Run directory: <code>{html.escape(str(main.data.run_dir.resolve()))}</code>; '
             f'part <b>{html.escape(main.summary["part"] or "?")}</b>, '
             f'{len(main.data.layers)} layers with maps. Regions per layer: edge = part '
             f'voxels with a 4-neighbour outside the part; interior = at least '
             f'{regions.DEFAULT_DEPTH} voxels from the edge; short tracks = chord along '
             f'the hatch at most {regions.SHORT_TRACK_FRACTION:.2g} of the longest. '
             f'Error = y_s - y_d.</p>',
             '<h2>Key numbers</h2>', _table(_key_numbers(runs)),
             '<h2>Figures</h2>']
    for name, caption in figures:
        parts.append(f'<figure><img src="{html.escape(name)}" alt="{html.escape(caption)}">'
                     f'<figcaption>{html.escape(caption)}</figcaption></figure>')
    parts.append('<h2>Parameters</h2>')
    for run in reversed(runs):
        parts.append(f'<h3>{html.escape(run.label)}</h3>')
        rows = _flatten(run.data.config.to_mapping())
        parts.append(_table(rows))
    parts.append('</body></html>\n')
    text = '\n'.join(parts)
    atomic_write(path, lambda f: f.write(text.encode('utf-8')))
    return path


# --------------------------------------------------------------------------- entry points


def render_report(run_dir: PathLike, compare_dir: Optional[PathLike] = None,
                  layers: Optional[Sequence[int]] = None, jobs: Optional[int] = None) -> Path:
    """Write ``RUN/summary.json`` and ``RUN/report/index.html`` with its PNGs.

    Parameters
    ----------
    run_dir : str or Path
        The run directory (normally the closed-loop run).
    compare_dir : str or Path, optional
        A run to compare with (normally the open-loop run of the same part);
        its errors are measured against this run's reference.
    layers : sequence of int, optional
        Layers of the map figures; default :func:`default_layers`.
    jobs : int, optional
        Processes drawing the figures (:func:`draw_all`); default one per core.

    Returns
    -------
    Path
        The ``index.html`` written.

    Raises
    ------
    FileNotFoundError
        If a run directory does not exist.
    ValueError
        If a run has no layer maps or no grid, or a requested layer has no map.
    """
    main = _Run(run_dir)
    run_summary.write_summary(run_dir, main.summary)
    runs = [main]
    if compare_dir is not None:
        runs = [_Run(compare_dir, reference=main.summary['reference'],
                     window_start=main.summary['totals']['window_start']), main]
    if layers is None:
        layers = default_layers(main.data.layers, main.data.control_start)
    else:
        missing = [layer for layer in layers if layer not in main.data.maps]
        if missing:
            raise ValueError(f'no map of layer(s) {", ".join(map(str, missing))} in '
                             f'{main.data.run_dir} (layers {main.data.layers[0]}..'
                             f'{main.data.layers[-1]})')
    out = Path(run_dir) / REPORT_DIRNAME
    out.mkdir(parents=True, exist_ok=True)
    figures: List[Tuple[str, str]] = []
    draws: List[Tuple[Callable[..., Any], tuple]] = []    # (figure function, arguments)
    for layer in layers:
        name = f'maps_layer_{layer}.png'
        draws.append((_map_figure, (runs, layer, out / name)))
        figures.append((name, f'Layer {layer}: power table [W] and error y_s - y_d'
                              + (' (left: compared run, right: this run)'
                                 if len(runs) > 1 else '')))
    ref = main.summary['reference']
    unit = main.data.maps[main.data.layers[0]].unit or 'px'
    draws.append((_regional_figure, (runs, 'y', f'mean melt-pool area [{unit}]',
                                     'Average melt-pool size in different regions', ref,
                                     f'reference y_d = {_fmt(ref)}', True,
                                     out / 'regional_avg.png')))
    figures.append(('regional_avg.png', 'Average melt-pool size per region against layer'))
    draws.append((_regional_figure, (runs, 'u', 'mean power [W]',
                                     'Average laser power in different regions',
                                     main.data.nominal_power,
                                     f'nominal {_fmt(main.data.nominal_power)} W', False,
                                     out / 'regional_pwr.png')))
    figures.append(('regional_pwr.png', 'Average laser power per region against layer'))
    draws.append((_average_figure, (runs, 'y_mean', 'Average of all outputs in each layer',
                                    unit, out / 'avg_all.png')))
    figures.append(('avg_all.png', 'Layer average of all outputs'))
    draws.append((_average_figure, (runs, 'y_edge', 'Average of edge outputs in each layer',
                                    unit, out / 'avg_edge.png')))
    figures.append(('avg_edge.png', 'Layer average of the edge outputs'))
    history = law_history(main.data.run_dir) if _law(main) == 'model' else []
    if history:
        draws.append((_law_figure, (main, history, out / 'law_scales.png')))
        figures.append(('law_scales.png', 'The scales of the model-based law against layer: '
                        "k_own, the melt-pool size per watt of the voxel's own power, and "
                        'k_carried, per unit of the heat carried from earlier inputs'))
    draws.append((_gain_figure, (main, unit, out / 'gain_seen.png')))
    figures.append(('gain_seen.png', 'Region mean size against region mean power, one point '
                    'per layer from the last nominal one: the slope is the gain the controller '
                    'met, and SILC takes about 1 - gamma x gain of a region error per layer '
                    "(pbf plant-curve prints the plant's own curve)"))
    draw_all(draws, jobs)
    return _write_html(out / 'index.html', runs, figures)


_DRAWS: List[Tuple[Callable[..., Any], tuple]] = []


def _draw(index: int) -> None:
    fn, args = _DRAWS[index]
    fn(*args)


def draw_all(draws: List[Tuple[Callable[..., Any], tuple]], jobs: Optional[int] = None) -> None:
    """Call each ``(figure function, arguments)``; in ``jobs`` forked processes if > 1.

    The figures are independent files, so forked workers (which inherit the loaded runs)
    draw them side by side; where the platform cannot fork, or with one job, in this process.
    """
    import multiprocessing
    jobs = (os.cpu_count() or 1) if jobs is None else jobs
    if jobs <= 1 or len(draws) <= 1 or 'fork' not in multiprocessing.get_all_start_methods():
        for fn, args in draws:
            fn(*args)
        return
    from concurrent.futures import ProcessPoolExecutor
    global _DRAWS
    _DRAWS = draws
    try:
        with ProcessPoolExecutor(min(jobs, len(draws)),
                                 mp_context=multiprocessing.get_context('fork')) as pool:
            list(pool.map(_draw, range(len(draws))))
    finally:
        _DRAWS = []


class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # noqa: D102 - argparse hook
        raise _UsageError(message)


def _parse_layers(text: str) -> List[int]:
    try:
        out = [int(t) for t in text.split(',') if t.strip()]
    except ValueError:
        raise _UsageError(f'--layers must be comma-separated integers, got {text!r}')
    if not out or any(v < 0 for v in out):
        raise _UsageError(f'--layers must be comma-separated integers >= 0, got {text!r}')
    return out


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run ``pbf report RUN_DIR [--compare OTHER_RUN_DIR] [--layers 0,9,19]``.

    Parameters
    ----------
    argv : sequence of str, optional
        Arguments after ``report``; default ``sys.argv[1:]``.

    Returns
    -------
    int
        0 on success (the index.html path is printed), 1 when the report cannot
        be made, 2 on a usage error; errors are one line on stderr.
    """
    parser = _Parser(prog='pbf report',
                     description='Render the per-layer metrics and the figures of a run.')
    parser.add_argument('run_dir', help='run directory written by pbf demo')
    parser.add_argument('--compare', metavar='OTHER_RUN_DIR',
                        help='run to compare with (e.g. the open-loop run)')
    parser.add_argument('--layers', help='layers of the map figures, e.g. 0,9,19')
    try:
        args = parser.parse_args(argv)
        layers = _parse_layers(args.layers) if args.layers is not None else None
    except _UsageError as exc:
        print(f'pbf report: error: {exc}', file=sys.stderr)
        return 2
    except SystemExit as exc:  # --help
        return int(exc.code or 0)
    try:
        index = render_report(args.run_dir, args.compare, layers)
    except (OSError, ValueError, KeyError) as exc:
        msg = str(exc).replace('\n', ' ') or type(exc).__name__
        print(f'pbf report: error: {msg}', file=sys.stderr)
        return 1
    print(index)
    return 0


if __name__ == '__main__':
    sys.exit(main())
