# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Run every ``bench/bench_*.py`` in turn (``make bench``).

Each benchmark prints JSON lines ``{"name", "value", "unit", "baseline", "ratio"}`` on
stdout; this runner passes them through, adds ``src/pbf_core`` to ``PYTHONPATH`` when
``pbf_core`` is not importable, and exits non-zero if any benchmark fails. Extra arguments
are passed to every benchmark; ``-k WORD`` runs only files whose name contains WORD.
"""

import argparse
import importlib.util
import os
import pathlib
import subprocess
import sys
import time

BENCH_DIR = pathlib.Path(__file__).resolve().parent
REPO = BENCH_DIR.parent


def main():
    """Run the benchmarks; return the process exit code."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('-k', default='', help='only benchmarks whose file name has this')
    args, extra = parser.parse_known_args()
    env = dict(os.environ)
    if importlib.util.find_spec('pbf_core') is None:
        src = str(REPO / 'src' / 'pbf_core')
        env['PYTHONPATH'] = src + (os.pathsep + env['PYTHONPATH']
                                   if env.get('PYTHONPATH') else '')
    failed = []
    for path in sorted(BENCH_DIR.glob('bench_*.py')):
        if args.k not in path.name:
            continue
        print(f'# {path.name}', file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        rc = subprocess.call([sys.executable, str(path)] + extra, cwd=str(REPO), env=env)
        print(f'# {path.name}: exit {rc} in {time.perf_counter() - t0:.1f} s',
              file=sys.stderr, flush=True)
        if rc:
            failed.append(path.name)
    if failed:
        print(f'# failed: {", ".join(failed)}', file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
