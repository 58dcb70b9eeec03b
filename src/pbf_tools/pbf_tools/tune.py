"""``pbf tune``: the demo's closed loop in one process, for a list of laws and gains.

For each run (the P-type law for each gain, the model law with ``--law model``, and the
open loop) it runs :func:`pbf_core.loop.run_loop` with the configuration ``pbf demo`` would
use (:func:`pbf_tools.demo.build_params`: the same defaults, part defaults, ``--params``
file and options, turned into each node's configuration by the node's own functions),
writes a run directory that ``pbf report`` reads (``params.yaml``, ``jobs/``, ``layers/``,
``summary.json``), and prints, per run, the paper's measures of its two experiments: each
region's error at layer ``control_start + 10`` ("by layer 20"), the layer from which each
region stays within 10 %, the RMS and the mean absolute value of the edge error from that
layer on against the open loop, and the final edge and interior powers. The runs are
independent and go to worker processes (:func:`run_all`, ``--jobs``); the open loop's
summary is then made against the first closed run's reference.

It is the demo without ROS: the maps and tables are the demo's (a test compares them), in
the plant's compiled time (the prism's 30 layers: ~5 s of CPU a run).
"""

import argparse
import json
import math
import os
from pathlib import Path
import sys
import time
from typing import Any, Dict, List, Optional, Tuple, TYPE_CHECKING

from pbf_core.run_config import RunConfig

from . import demo
from .planning import cli_command, CliError

if TYPE_CHECKING:  # imported where used: the CLI starts without scipy and rclpy
    from pbf_core.loop import LoopSetup

__all__ = ['add_parser', 'loop_setup', 'main', 'run_offline']

REGIONS = ('edge', 'short', 'corner', 'interior')


def _laws(text: str) -> List[str]:
    laws = [t.strip() for t in str(text).split(',') if t.strip()]
    from pbf_core.silc import LAWS
    bad = [t for t in laws if t not in LAWS]
    if bad or not laws:
        raise CliError(f'--law must be a comma-separated list of {", ".join(LAWS)}, got '
                       f'{text!r}')
    return list(dict.fromkeys(laws))


def _gammas(text: str) -> List[float]:
    try:
        values = [float(v) for v in text.split(',') if v.strip()]
    except ValueError:
        raise CliError(f'--gamma must be comma-separated numbers [W/px], got {text!r}') from None
    if not values or any(not (math.isfinite(v) and v > 0) for v in values):
        raise CliError(f'--gamma needs numbers > 0 W/px, got {text!r}')
    return values


def loop_setup(config: RunConfig, run_dir: Path) -> 'LoopSetup':
    """Return the :class:`pbf_core.loop.LoopSetup` of a demo's parameters.

    Each node's values are what ``pbf demo`` writes into its ``config/<node>.yaml``
    (:func:`pbf_tools.demo.node_parameters`), completed with the node's defaults and checked
    (:func:`pbf_tools.params.resolve`), and turned into core objects by the node module's own
    functions, so the loop runs what the nodes run.

    Parameters
    ----------
    config : RunConfig
        The run's configuration (a run's ``params.yaml``,
        :func:`pbf_core.run_config.read_run_config`, or :func:`pbf_tools.demo.build_params`).
    run_dir : Path
        The run directory (some node values name folders in it).

    Returns
    -------
    pbf_core.loop.LoopSetup
        The setup.

    Raises
    ------
    ValueError
        A parameter a node would refuse.
    """
    from pbf_core.loop import LoopSetup  # noqa: F811 - the run-time import
    from pbf_scanner_bridge import node as bridge
    from pbf_silc import node as silc
    from pbf_sim_plant import node as sim
    from pbf_voxelizer import node as vox

    from .params import resolve

    def values(name: str, module) -> Dict[str, Any]:
        return resolve(module.PARAMS, demo.node_parameters(config, name, run_dir))

    b = values('scanner_bridge', bridge)
    p = values('sim_plant', sim)
    v = values('voxelizer', vox)
    s = values('silc', silc)
    part, scan, grid, end_layer = bridge.bridge_setup(b)
    _, config = sim.plant_setup(p)
    return LoopSetup(part=part, scan=scan, grid=grid, plant=config,
                     silc=silc.silc_config(s), job_options=bridge.job_options(b),
                     max_change=b['max_change'], laser_range=(p['min_power'], p['max_power']),
                     accumulator=vox.accumulator_options(v), sampling=v['sampling'],
                     seed=p['seed'], first_layer=b['first_layer'], end_layer=end_layer,
                     model=silc.model_config(s))


def run_offline(config: RunConfig, run_dir: Path, label: str = '',
                reference: Optional[float] = None, out=sys.stderr) -> Dict[str, Any]:
    """Run the loop of ``config`` into ``run_dir``; return its summary.

    Parameters
    ----------
    config : RunConfig
        The run's configuration, as ``pbf demo`` runs it.
    run_dir : Path
        New run directory (``params.yaml``, ``jobs/``, ``layers/``, ``summary.json``).
    label : str
        Name of the run in the progress lines.
    reference : float, optional
        y_d for the summary (give the closed loop's to an open-loop run).
    out : file
        Where the progress lines go.

    Returns
    -------
    dict
        :func:`pbf_core.run_summary.summarize_run` of the run.
    """
    from pbf_core import loop
    if (run_dir / 'layers').exists() and any((run_dir / 'layers').iterdir()):
        raise CliError(f'{run_dir / "layers"} holds files already: choose a new --out')
    run_dir.mkdir(parents=True, exist_ok=True)
    config = demo.pin_part(config, run_dir)
    demo.write_run_config(run_dir, config)
    try:
        setup = loop_setup(config, run_dir)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    n = setup.end_layer - setup.first_layer
    t0 = time.monotonic()

    def progress(row) -> None:
        k = row.layer - setup.first_layer + 1
        elapsed = time.monotonic() - t0
        print(f'{label}: layer {row.layer} ({k}/{n}), {elapsed:.0f} s, estimate '
              f'{elapsed / k * n:.0f} s', file=out, flush=True)

    try:
        loop.run_loop(setup, run_dir, progress)
    except ValueError as exc:
        raise CliError(f'{label}: {exc}') from None
    return summarize(run_dir, reference)


def summarize(run_dir: Path, reference: Optional[float] = None) -> Dict[str, Any]:
    """Write and return the summary of a finished run (errors against ``reference``)."""
    from pbf_core import run_summary
    summary = run_summary.summarize_run(run_dir, reference=reference)
    run_summary.write_summary(run_dir, summary)
    return summary


def run_all(runs: List[Tuple[str, Path, RunConfig]], jobs: int) -> Dict[str, Dict[str, Any]]:
    """Run each ``(name, run_dir, config)`` with :func:`run_offline`; summaries by name.

    With ``jobs`` > 1 the runs go to that many worker processes (forked where the platform
    has it): the runs are independent and each is deterministic, so the results are those of
    one process, in the wall time of the longest run on a machine with the cores for them.
    """
    if jobs <= 1 or len(runs) <= 1:
        return {name: run_offline(config, path, name) for name, path, config in runs}
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    methods = multiprocessing.get_all_start_methods()
    context = multiprocessing.get_context('fork' if 'fork' in methods else 'spawn')
    with ProcessPoolExecutor(max_workers=min(jobs, len(runs)), mp_context=context) as pool:
        futures = {name: pool.submit(run_offline, config, path, name)
                   for name, path, config in runs}
        return {name: future.result() for name, future in futures.items()}


def _pct(value: Optional[float], ref: Optional[float]) -> Optional[float]:
    if value is None or ref is None or not ref:
        return None
    return 100.0 * (value - ref) / ref


def _edge_errors(summary: Dict[str, Any], ref: float, first: int) -> Dict[str, float]:
    """RMS and mean absolute value of the edge-mean error over layers ``>= first``."""
    errs = [row['y_edge'] - ref for row in summary['layers']
            if row['layer'] >= first and row.get('y_edge') is not None]
    if not errs:
        return {}
    return {'rms': math.sqrt(sum(e * e for e in errs) / len(errs)),
            'mean_abs': sum(abs(e) for e in errs) / len(errs)}


def _ratio(a: Optional[float], b: Optional[float]) -> Optional[float]:
    return None if a is None or not b else a / b


def _row(name: str, summary: Dict[str, Any], ref: float, at: int, first: int,
         open_edge: Dict[str, float]) -> Dict[str, Any]:
    layers = {row['layer']: row for row in summary['layers']}
    at_row = layers.get(at, {})
    edge = _edge_errors(summary, ref, first)
    totals = summary.get('totals', {})
    last = summary['layers'][-1]
    return {
        'run': name,
        'error_pct_at_layer': {r: _pct(at_row.get(f'y_{r}'), ref) for r in REGIONS},
        'settling_layer': {r: totals.get(f'settling_layer_{r}') for r in REGIONS},
        'edge_rms_px': edge.get('rms'),
        'edge_rms_vs_open_loop': _ratio(edge.get('rms'), open_edge.get('rms')),
        'edge_mean_abs_px': edge.get('mean_abs'),
        'edge_mean_abs_vs_open_loop': _ratio(edge.get('mean_abs'), open_edge.get('mean_abs')),
        'final_u_edge': last.get('u_edge'), 'final_u_interior': last.get('u_interior'),
    }


def _fmt(value: Optional[float], spec: str, none: str = '-') -> str:
    return none if value is None else format(value, spec)


def main(args: argparse.Namespace) -> int:
    """Run ``pbf tune``."""
    gammas = _gammas(args.gamma)
    try:
        base = demo.build_params(args)
    except demo.DemoError as exc:
        raise CliError(str(exc)) from None
    if base.open_loop:
        raise CliError('--open-loop: pbf tune always runs the open loop as its baseline')
    # As summarize_run's window: the last layer of a run shorter than control start + 10.
    first = min(base.control_start + 10, base.layers - 1)
    at = args.at_layer if args.at_layer is not None else first
    if not 0 <= at < base.layers:
        raise CliError(f"--at-layer {at} is not one of the run's layers 0..{base.layers - 1}")
    out_dir = Path(args.out) if args.out else Path('runs') / (
        f'tune-{Path(base.part).stem}-{time.strftime("%Y%m%d-%H%M%S")}')
    out_dir = out_dir.resolve()
    laws = _laws(args.laws)
    closed = []
    if 'p' in laws:
        closed += [(f'gamma {g:g}', out_dir / f'gamma_{g:g}',
                    base.with_sections({'silc': {'gamma': g, 'law': 'p'}})) for g in gammas]
    if 'model' in laws:
        closed.append(('model law', out_dir / 'model', base.with_sections(
            {'silc': {'law': 'model'}})))
    open_run = ('open loop', out_dir / 'open_loop',
                base.with_sections({'run': {'open_loop': True}}))
    t0 = time.monotonic()
    jobs = args.jobs if args.jobs is not None else min(os.cpu_count() or 1, len(closed) + 1)
    if jobs < 1:
        raise CliError(f'--jobs {jobs}: give at least 1')
    summaries = run_all(closed + [open_run], jobs)
    # the open loop's errors are against the closed loop's y_d (as for pbf report --compare)
    ref = summaries[closed[0][0]]['reference']
    summaries[open_run[0]] = summarize(open_run[1], reference=ref)
    runs = [open_run] + closed
    open_edge = _edge_errors(summaries['open loop'], ref, first)
    rows = [_row(name, summaries[name], ref, at, first, open_edge) for name, _, _ in runs]
    result = {'part': base.part, 'layers': base.layers,
              'control_start': base.control_start, 'reference': ref, 'at_layer': at,
              'edge_errors_from_layer': first, 'out': str(out_dir), 'runs': rows,
              'run_dirs': {name: str(path) for name, path, _ in runs},
              'seconds': time.monotonic() - t0}
    (out_dir / 'tune.json').write_text(json.dumps(result, indent=1))
    if args.plot:
        _plot(out_dir / 'tune.png', runs, summaries, ref, base.control_start)
    if args.json:
        print(json.dumps(result, indent=1))
        return 0
    print(f'pbf tune: {base.part}, {base.layers} layers, control from layer '
          f'{base.control_start}, y_d {ref:.2f} px; {result["seconds"]:.0f} s')
    groups = [(f'error at layer {at} [%]', REGIONS, 9),
              ('within 10 % from layer', REGIONS, 9),
              (f'edge error from layer {first}', ('RMS px', '/ open', '|e| /open'), 10),
              ('final power [W]', ('edge', 'interior'), 9)]
    print(' | '.join([f'{"":>11}'] + [t.ljust(w * len(c)) for t, c, w in groups]).rstrip())
    heads = [''.join(f'{h:>{w}}' for h in c) for _, c, w in groups]
    print(' | '.join([f'{"run":>11}'] + heads))
    for r in rows:
        e, s = r['error_pct_at_layer'], r['settling_layer']
        cells = [[_fmt(e[k], '+.1f') for k in REGIONS], [_fmt(s[k], 'd') for k in REGIONS],
                 [_fmt(r['edge_rms_px'], '.2f'), _fmt(r['edge_rms_vs_open_loop'], '.2f'),
                  _fmt(r['edge_mean_abs_vs_open_loop'], '.2f')],
                 [_fmt(r['final_u_edge'], '.1f'), _fmt(r['final_u_interior'], '.1f')]]
        texts = [''.join(f'{v:>{w}}' for v in vals) for vals, (_, _, w) in zip(cells, groups)]
        print(' | '.join([f'{r["run"]:>11}'] + texts))
    print(f'run directories (pbf report DIR): {out_dir}')
    return 0


def _plot(path: Path, runs, summaries, ref: float, control_start: int) -> None:
    import matplotlib
    matplotlib.use('Agg')
    from matplotlib import pyplot as plt
    fig, axes = plt.subplots(1, len(REGIONS), figsize=(15, 3.8), dpi=100, sharey=True)
    for ax, region in zip(axes, REGIONS):
        for name, _, _ in runs:
            rows = [row for row in summaries[name]['layers']
                    if row.get(f'y_{region}') is not None]
            ax.plot([row['layer'] for row in rows],
                    [_pct(row[f'y_{region}'], ref) for row in rows],
                    'k--' if name == 'open loop' else '-', label=name)
        ax.axhspan(-10, 10, color='tab:green', alpha=0.1)
        ax.axvline(control_start, color='0.6', lw=0.8)
        ax.set_title({'short': 'short-track', 'corner': 'corner (last 10 tracks)'}.get(
            region, region) + ' region')
        ax.set_xlabel('layer')
        ax.grid(alpha=0.3)
    axes[0].set_ylabel('mean melt-pool area against y_d [%]')
    axes[-1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def add_parser(sub) -> None:
    """Register ``pbf tune``."""
    p = sub.add_parser('tune', help="the demo's closed loop in one process, for a list of "
                       'learning gains, against the open loop')
    p.add_argument('--gamma', default='0.2', help='learning gains [W/px], comma-separated '
                   '(0.2), of the P-type law')
    p.add_argument('--law', dest='laws', default='p',
                   help="learning laws, comma-separated: p (the paper's P-type, for each "
                   '--gamma), model (the model-based law); default p')
    p.add_argument('--part', help='prism (default), half_ellipsoid or an STL file')
    p.add_argument('--layers', type=int, help='layers to build (prism: 30)')
    p.add_argument('--control-start', type=int, help='first controlled layer (10)')
    p.add_argument('--params', help='YAML of parameter sections, as for pbf demo')
    p.add_argument('--at-layer', type=int,
                   help='layer of the error columns (control start + 10, or the last)')
    p.add_argument('--out', help='folder of the run directories (runs/tune-<part>-<time>)')
    p.add_argument('--plot', action='store_true', help='draw OUT/tune.png')
    p.add_argument('--json', action='store_true', help='print JSON')
    p.add_argument('--jobs', type=int, help='runs at once, in worker processes (default: one '
                   'per core, at most one per run; 1: all in this process)')
    p.set_defaults(func=cli_command(main), open_loop=False)
