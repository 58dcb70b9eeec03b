"""The ``pbf`` command: plan, job, analyze, demo, report, replay, plant-curve, tune, view.

Every subcommand exits non-zero with a one-line reason on bad arguments or files; none
prints a traceback for a user error.
"""

import argparse
import sys
from typing import List, Optional


def _parser() -> argparse.ArgumentParser:
    from . import demo, plantcurve, planning, replay, tune
    parser = argparse.ArgumentParser(
        prog='pbf', description='PBF layer-to-layer spatial control: plan layers, inspect '
        'job files, check controllability, run the closed-loop demo, report, replay bags, '
        "measure or fit the simulated plant's area-power curve, tune the learning gain.")
    sub = parser.add_subparsers(dest='command', metavar='COMMAND')
    sub.required = True
    planning.add_plan_parser(sub)
    planning.add_job_parser(sub)
    planning.add_analyze_parser(sub)
    p = sub.add_parser('demo', help='closed loop on the simulated plant (every node a process)')
    demo.add_arguments(p)
    p.set_defaults(func=demo.main)
    p = sub.add_parser('report', help='render the report of a run directory')
    p.add_argument('run_dir')
    p.add_argument('--compare', help='another run directory (e.g. the open-loop run)')
    p.add_argument('--layers', help='comma-separated layers for the voxel-map figures')
    p.set_defaults(func=_report)
    p = sub.add_parser('replay', help='replay a recorded bag into fresh voxelizer and SILC')
    replay.add_arguments(p)
    p.set_defaults(func=replay.main)
    plantcurve.add_parser(sub)
    tune.add_parser(sub)
    p = sub.add_parser('view', help='serve a running build to Foxglove (WebSocket server)')
    p.add_argument('--host', default='127.0.0.1', help='address to listen on (127.0.0.1)')
    p.add_argument('--port', type=int, default=8765,
                   help='port (8765; 0: any free one, printed)')
    p.add_argument('--write-layout', metavar='FILE',
                   help='write the Foxglove layout (config/foxglove_layout.json) and exit')
    p.set_defaults(func=_view)
    return parser


def _view(args: argparse.Namespace) -> int:
    from . import liveview
    return liveview.main(args)


def _report(args: argparse.Namespace) -> int:
    from . import report
    argv = [args.run_dir]
    if args.compare:
        argv += ['--compare', args.compare]
    if args.layers:
        argv += ['--layers', args.layers]
    return report.main(argv)


def main(argv: Optional[List[str]] = None) -> int:
    """Run the ``pbf`` command line."""
    parser = _parser()
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print('pbf: interrupted', file=sys.stderr)
        return 130


if __name__ == '__main__':
    sys.exit(main())
