"""``pbf plan``, ``pbf job inspect`` and ``pbf analyze``: scan plans and job files without ROS.

``pbf plan`` writes the same files as the scanner bridge (same options, same defaults);
``pbf job inspect`` reads a SCAN XML job (strict or lenient) and prints what is in it;
``pbf analyze`` prints the numbers behind the paper's controllability theorems for a layer.
Each exits non-zero with a one-line reason on bad arguments or files.
"""

import argparse
import json
import math
from pathlib import Path
import sys
from typing import Any, Dict, Tuple

import numpy as np


class CliError(RuntimeError):
    """A user error; its message is printed as one line."""


def add_scan_options(p: argparse.ArgumentParser) -> None:
    """Add the scan-plan options shared with the scanner bridge's parameters."""
    p.add_argument('--part', default='prism', help='prism, half_ellipsoid or an STL file')
    p.add_argument('--layer-thickness', type=float, default=0.04, help='[mm] (0.04)')
    p.add_argument('--hatch-spacing', type=float, default=0.1, help='[mm] (0.1)')
    p.add_argument('--hatch-angle', type=float, default=None,
                   help="track direction of layer 0 [deg from +x] (part's default)")
    p.add_argument('--layer-rotation', type=float, default=None,
                   help="rotation per layer [deg] (part's default: prism 0, ellipsoid 67)")
    p.add_argument('--speed', type=float, default=800.0, help='scan speed [mm/s] (800)')
    p.add_argument('--jump-speed', type=float, default=2000.0, help='[mm/s] (2000)')
    p.add_argument('--sample-rate', type=float, default=2000.0, help='camera rate [Hz] (2000)')
    p.add_argument('--sampling', choices=('carry', 'restart'), default='carry',
                   help='camera clock over jumps (carry)')
    p.add_argument('--voxel-size', type=float, default=0.5, help='[mm] (0.5)')
    p.add_argument('--grid-margin', type=float, default=1.0, help='[mm] (1.0)')
    p.add_argument('--lookup', choices=('backward', 'forward'), default='forward',
                   help='power look-up P (forward, as Theorem 3)')
    p.add_argument('--nominal-power', type=float, default=250.0, help='[W] (250)')
    p.add_argument('--min-power', type=float, default=150.0, help='[W] (150)')
    p.add_argument('--max-power', type=float, default=350.0, help='[W] (350)')


def add_delay_options(p: argparse.ArgumentParser) -> None:
    """Scanner and laser delays of the written jobs (``pbf_core.jobfile.DEFAULT_DELAYS``)."""
    from pbf_core.jobfile import DEFAULT_DELAYS, DELAY_FIELDS, DELAY_HELP
    for name in DELAY_FIELDS:
        p.add_argument('--' + name.replace('_', '-'), type=float, default=DEFAULT_DELAYS[name],
                       metavar='US', help=f'{DELAY_HELP[name]} [us] ({DEFAULT_DELAYS[name]:g})')


def make_plan_inputs(args: argparse.Namespace):
    """Return (part, ScanParams, grid) for the options, or raise CliError."""
    from pbf_core.geometry import make_part
    from pbf_core.scanpath import part_grid, ScanParams
    try:
        part = make_part(args.part, layer_thickness=args.layer_thickness)
        scan = ScanParams(hatch_spacing=args.hatch_spacing, hatch_angle=args.hatch_angle,
                          layer_rotation=args.layer_rotation, speed=args.speed,
                          jump_speed=args.jump_speed, sample_rate=args.sample_rate,
                          sampling=args.sampling, voxel_size=args.voxel_size,
                          grid_margin=args.grid_margin)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    return part, scan, part_grid(part, scan.voxel_size, scan.grid_margin)


def job_options(args: argparse.Namespace) -> Dict[str, Any]:
    """Return the :func:`pbf_core.jobfile.build_job` options of the scan and delay options."""
    from pbf_core.jobfile import DELAY_FIELDS
    return {'lookup': args.lookup, 'nominal_power': args.nominal_power,
            'min_power': args.min_power, 'max_power': args.max_power,
            'delays': {name: getattr(args, name) for name in DELAY_FIELDS}}


def parse_layers(text: str, num_layers: int) -> Tuple[int, int]:
    """Parse ``A:B`` (B exclusive; either side may be empty) against the part's layers."""
    try:
        a, b = (text.split(':') + [''])[:2] if ':' in text else (text, str(int(text) + 1))
        lo = int(a) if a else 0
        hi = int(b) if b else num_layers
    except ValueError:
        raise CliError(f'--layers must be A:B (layers A to B-1), got {text!r}') from None
    if not 0 <= lo < hi <= num_layers:
        raise CliError(f'--layers {text}: need 0 <= A < B <= {num_layers} (the part has '
                       f'{num_layers} layers)')
    return lo, hi


def cmd_plan(args: argparse.Namespace) -> int:
    """Write scan_<layer>.xml / .rtc5 for a range of layers, and plan.json."""
    from pbf_core import jobfile, rtc5
    from pbf_core.scanpath import plan_layer
    part, scan, grid = make_plan_inputs(args)
    lo, hi = parse_layers(args.layers, part.num_layers)
    if not args.min_power <= args.nominal_power <= args.max_power:
        raise CliError('need --min-power <= --nominal-power <= --max-power')
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    table = np.full(grid.num_voxels, args.nominal_power)
    options = job_options(args)
    delays = options['delays']
    layers = []
    for layer in range(lo, hi):
        plan = plan_layer(part, layer, scan, grid)
        try:            # build_job checks the delays (finite, >= 0)
            job = jobfile.build_job(plan, table, **options)
        except ValueError as exc:
            raise CliError(str(exc)) from None
        sha = jobfile.save_job(job, out / f'scan_{layer}.xml')
        rtc5.write_rtc5(job, out / f'scan_{layer}.rtc5')
        layers.append({'layer': layer, 'num_samples': plan.num_samples, 'sha256': sha,
                       'hatch_angle': plan.hatch_angle, 'mark_length_mm': plan.mark_length})
        print(f'layer {layer}: {plan.num_samples} samples, {plan.mark_length:.1f} mm marked, '
              f'hatch {plan.hatch_angle:.0f} deg', file=sys.stderr)
    info = {'part': part.name, 'layer_thickness': part.layer_thickness,
            'grid': grid.to_dict(), 'sample_rate': scan.sample_rate, 'speed': scan.speed,
            'hatch_spacing': scan.hatch_spacing, 'lookup': args.lookup, 'delays_us': delays,
            'layers': layers}
    (out / 'plan.json').write_text(json.dumps(info, indent=1))
    print(str(out))
    return 0


def cmd_job_inspect(args: argparse.Namespace) -> int:
    """Print what a job file holds, and its problems."""
    from pbf_core import jobfile, plant
    path = Path(args.file)
    if not path.is_file():
        raise CliError(f'no such job file: {path}')
    try:
        job = jobfile.read_job(path, strict=args.strict,
                               power_range=(args.min_power, args.max_power))
    except jobfile.JobFileError as exc:
        raise CliError(str(exc)) from None
    summary = jobfile.job_summary(job, args.sample_rate)
    summary['velocity_profiles'] = {
        pid: {'velocity': vp.velocity, **{k: getattr(vp, k) for k in jobfile.DELAY_FIELDS}}
        for pid, vp in job.velocity_profiles.items()}
    try:
        short, turns, shortest = plant.short_turnarounds(job)
    except ValueError:                  # unknown profiles: already among the problems
        short, turns, shortest = None, None, None
    summary['turnarounds'] = {
        'count': turns, 'below_plant_resolution': short,
        'shortest_laser_off_us': (shortest * 1e6 if shortest is not None
                                  and math.isfinite(shortest) else None),
        'plant_resolution_us': plant.MIN_TURNAROUND_OFF_TIME * 1e6}
    if args.json:
        print(json.dumps(summary, indent=1))
        return 0
    print(f'{path}: layer {summary["layer"]}, {summary["num_paths"]} paths, '
          f'{summary["num_segments"]} segments ({summary["num_marks"]} marks, '
          f'{summary["num_jumps"]} jumps)')
    print(f'  marked {summary["mark_length_mm"]:.3f} mm, jumps '
          f'{summary["jump_length_mm"]:.3f} mm, '
          f'{summary["num_samples"]} camera samples at {args.sample_rate:g} Hz')
    print(f'  power {summary["power_min"]} .. {summary["power_max"]} W; marked length per '
          'power level:')
    for level, length in sorted(summary['power_histogram'].items(), key=lambda kv: kv[0]):
        print(f'    {level:>9} W  {length:10.3f} mm')
    for pid, vp in summary['velocity_profiles'].items():
        print(f'  velocity profile {pid}: {vp["velocity"]:g} mm/s, delays [us] '
              + ', '.join(f'{k.replace("_delay", "")} {vp[k]:g}' for k in jobfile.DELAY_FIELDS))
    turn = summary['turnarounds']
    if turn['count']:
        print(f'  turnarounds (jumps <= {plant.NEIGHBOUR_DISTANCE:g} mm): {turn["count"]}, '
              f'shortest laser-off {turn["shortest_laser_off_us"]:.0f} us; '
              f'{turn["below_plant_resolution"]} below the '
              f'{turn["plant_resolution_us"]:.0f} us the simulated plant resolves')
    print(f'  problems: {len(summary["problems"])}')
    for problem in summary['problems']:
        print(f'    {problem}')
    return 0


def cmd_analyze(args: argparse.Namespace) -> int:
    """Print the controllability numbers of one layer (and, with --run, the model's fit)."""
    from pbf_core.analysis import analyze_layer
    fit = None
    if args.run:
        if args.model != 'control':
            raise CliError('--run fits the control model: --model fd does not apply')
        planned, lookup, fit = _run_fit(Path(args.run), args.layer)
        part, scan, grid = planned.part, planned.scan, planned.grid
        options, model_config = planned.job_options, planned.config
    else:
        part, scan, grid = make_plan_inputs(args)
        lookup = args.lookup
        options = job_options(args)
        model_config = None
    if not 0 <= args.layer < part.num_layers:
        raise CliError(f'--layer must be in 0..{part.num_layers - 1}, got {args.layer}')
    for name in ('radius', 'horizon', 'mesh_size'):
        value = getattr(args, name)
        if value is not None and not (math.isfinite(value) and value > 0):
            raise CliError(f'--{name.replace("_", "-")} must be a number > 0, got {value!r}')
    if not (math.isfinite(args.floor) and 0 <= args.floor < 1):
        raise CliError(f'--floor must be in [0, 1), got {args.floor!r}')
    if args.window_layers < 1:
        raise CliError(f'--window-layers must be >= 1, got {args.window_layers}')
    print(f'pbf analyze: {part.name} layer {args.layer}, {args.model} model, '
          f'{scan.sample_rate:g} Hz', file=sys.stderr, flush=True)
    try:
        result = analyze_layer(part, args.layer, scan, grid, lookup=lookup, model=args.model,
                               job_options=options, model_config=model_config,
                               radius=args.radius, horizon=args.horizon, floor=args.floor,
                               mesh_size=args.mesh_size, window_layers=args.window_layers)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if fit is not None:
        result['run'] = str(Path(args.run).resolve())
        result['fit'] = fit
    if args.json:
        print(json.dumps(_jsonable(result), indent=1))
        return 0
    for key, value in result.items():
        if isinstance(value, dict):
            for sub, v in value.items():
                print(f'{key + "." + sub:28s} {v}')
        else:
            print(f'{key:28s} {value}')
    return 0


def _run_fit(run_dir: Path, layer: int):
    """``(planned models, lookup, fit)`` of a run's layer with its SILC node's model."""
    from pbf_core import run_files, voxelize
    from pbf_core.analysis import model_fit
    from pbf_core.run_config import read_run_config, RunConfigError
    from pbf_core.silc import grids_match
    from pbf_silc import node as silc

    from . import demo
    from .params import resolve
    if not run_dir.is_dir():
        raise CliError(f'--run: no such run directory: {run_dir}')
    try:
        config = read_run_config(run_dir)
        values = resolve(silc.PARAMS, demo.node_parameters(config, 'silc', run_dir))
        planned = silc.planned_models(values)
    except (RunConfigError, ValueError) as exc:
        raise CliError(f'--run {run_dir}: {exc}') from None
    if not 0 <= layer < planned.part.num_layers:
        raise CliError(f'--layer must be in 0..{planned.part.num_layers - 1}, got {layer}')
    map_path = run_dir / 'layers' / f'layer_{layer}.npz'
    if not map_path.is_file():
        raise CliError(f'--run {run_dir}: no map of layer {layer} ({map_path.name})')
    try:
        measured = voxelize.load_layer_npz(map_path)
    except (OSError, ValueError, KeyError) as exc:
        raise CliError(f'{map_path}: not a voxel map file ({exc})') from None
    if measured.grid is None or not grids_match(measured.grid, planned.grid):
        raise CliError(f'{map_path}: its grid is not the grid the run plans')
    power_path = run_files.power_npz_path(run_dir / 'layers', layer)
    power = np.full(planned.grid.num_voxels, values['nominal_power'])
    source = 'nominal'
    if power_path.is_file():
        power = run_files.load_power_npz(power_path).filled()
        source = power_path.name
    model = planned(layer)
    try:
        fit = model_fit(model, measured.y_s, power, measured.counts > 0)
    except ValueError as exc:
        raise CliError(f'{map_path}: {exc}') from None
    fit = {'law': values['law'], 'power': source, **fit}
    after = run_files.power_npz_path(run_dir / 'layers', layer + 1)
    if after.is_file():                 # what the run's own law had learned from this map
        table = run_files.load_power_npz(after)
        if table.law == 'model':
            fit['law_k_own_px_per_W'] = table.k_own
            fit['law_k_carried_px_per_K'] = table.k_carried
    return planned, values['lookup'], fit


def _jsonable(d: Dict[str, Any]) -> Dict[str, Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            v = _jsonable(v)
        elif isinstance(v, (np.floating, float)):
            v = None if not math.isfinite(float(v)) else float(v)
        elif isinstance(v, (np.integer,)):
            v = int(v)
        elif isinstance(v, np.bool_):
            v = bool(v)
        out[k] = v
    return out


def cli_command(func):
    """Return ``func`` run as a ``pbf`` subcommand: a user error is one line on stderr."""

    def run(args: argparse.Namespace) -> int:
        try:
            return func(args)
        except CliError as exc:
            print(f'pbf {args.command}: {exc}', file=sys.stderr)
            return 2
        except OSError as exc:
            print(f'pbf {args.command}: {exc}', file=sys.stderr)
            return 1
    return run


def add_plan_parser(sub) -> None:
    """Register ``pbf plan``."""
    p = sub.add_parser('plan', help='write job files for a range of layers (no ROS)')
    add_scan_options(p)
    add_delay_options(p)
    p.add_argument('--layers', required=True, help='A:B, layers A to B-1')
    p.add_argument('--out', required=True, help='output folder')
    p.set_defaults(func=cli_command(cmd_plan))


def add_job_parser(sub) -> None:
    """Register ``pbf job inspect``."""
    p = sub.add_parser('job', help='job file tools')
    jsub = p.add_subparsers(dest='job_command', metavar='JOB_COMMAND')
    jsub.required = True
    q = jsub.add_parser('inspect', help='print paths, segments, powers and problems of a job')
    q.add_argument('file')
    q.add_argument('--strict', action='store_true', help='reject what a machine must not run')
    q.add_argument('--sample-rate', type=float, default=2000.0, help='camera rate [Hz]')
    q.add_argument('--min-power', type=float, default=0.0, help="laser's lowest power [W]")
    q.add_argument('--max-power', type=float, default=400.0, help="laser's highest power [W]")
    q.add_argument('--json', action='store_true', help='print JSON')
    q.set_defaults(func=cli_command(cmd_job_inspect))


def add_analyze_parser(sub) -> None:
    """Register ``pbf analyze``."""
    p = sub.add_parser('analyze', help="controllability numbers of a layer (paper's theorems) "
                       "on the control model, and its fit to a run's map")
    add_scan_options(p)
    add_delay_options(p)
    p.add_argument('--layer', type=int, default=0, help='layer (0)')
    p.add_argument('--model', choices=('control', 'fd'), default='control',
                   help="D_L of the control model (default) or of the paper's FD model")
    p.add_argument('--radius', type=float, default=None,
                   help="control model: reach of D_L [mm] (the model's, 2)")
    p.add_argument('--horizon', type=float, default=None,
                   help="control model: horizon of D_L [s] (the model's, 0.15)")
    p.add_argument('--floor', type=float, default=1e-6,
                   help="control model: pairs below this fraction of the frame's own "
                   'deposit are beyond the reach (1e-6)')
    p.add_argument('--mesh-size', type=float, default=0.1, help='fd: thermal mesh [mm] (0.1)')
    p.add_argument('--window-layers', type=int, default=3, help='fd: L, layers in the model (3)')
    p.add_argument('--run', help="a demo's or tune's run directory: its part, plan and SILC "
                   'model, and the fit to its map of --layer (the scan options are not used)')
    p.add_argument('--json', action='store_true', help='print JSON')
    p.set_defaults(func=cli_command(cmd_analyze))
