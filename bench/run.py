# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Run the benchmarks (``make bench``) and write their figures into ``bench/README.md``.

Every ``bench/bench_*.py`` runs in turn, sorted by name, and prints JSON lines ``{"name",
"value", "unit", "baseline", "ratio"}`` on stdout; this runner passes them through and
collects them. After a full run it rewrites the table between :data:`BEGIN` and :data:`END`
in ``bench/README.md``: a header line with the machine (CPU model, cores) and the date, then
one row per measurement, grouped by benchmark file in name order and in each file's print
order, so that a rerun changes the figures and the header only. A benchmark added to
``bench/`` appears without further work.

``-k WORD`` runs only the files whose name contains WORD; other arguments are passed to
every benchmark (``--quick`` to those that have it). Either leaves the README alone
(``--readme FILE`` writes the table of that run into FILE instead), but ``-k WORD --update``
puts the rows of the files it ran into the README's table in place of theirs (the others
kept as they were), and says in the header line when they were measured. The runner adds
``src/pbf_core`` to ``PYTHONPATH`` when ``pbf_core`` is not importable, and exits non-zero,
without touching the README, if any benchmark fails.
"""

import argparse
import datetime
import importlib.util
import json
import os
import pathlib
import platform
import re
import subprocess
import sys
import time
from typing import Dict, List, Optional, Sequence

BENCH_DIR = pathlib.Path(__file__).resolve().parent
REPO = BENCH_DIR.parent
README = BENCH_DIR / 'README.md'
BEGIN = '<!-- bench table: written by bench/run.py, do not edit -->'
END = '<!-- end of bench table -->'
FIELDS = ('name', 'value', 'unit', 'baseline', 'ratio')


def machine() -> str:
    """Return the CPU model and the number of cores, as one phrase."""
    model = ''
    try:
        text = pathlib.Path('/proc/cpuinfo').read_text()
        found = re.search(r'^model name\s*:\s*(.+)$', text, re.MULTILINE)
        model = found.group(1).strip() if found else ''
    except OSError:
        pass
    model = re.sub(r'\s+', ' ', model or platform.processor() or platform.machine())
    return f'{model}, {os.cpu_count()} cores'


def parse_lines(stdout: str) -> List[Dict[str, object]]:
    """Return the measurement records among a benchmark's output lines."""
    rows = []
    for line in stdout.splitlines():
        line = line.strip()
        if not line.startswith('{'):
            continue
        try:
            record = json.loads(line)
        except ValueError:
            continue
        if isinstance(record, dict) and 'name' in record and 'value' in record:
            rows.append(record)
    return rows


def _figure(value: object, digits: int) -> str:
    if value is None:
        return '-'
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return str(value)
    return f'{value:.{digits}g}'


def table(results: Dict[str, List[Dict[str, object]]], host: str, date: str) -> str:
    """Return the README's table of ``results`` (benchmark file -> records), header first."""
    lines = [f'Measured on {host}, {date}, by `make bench`.', '',
             '| benchmark | measurement | value | unit | baseline | ratio |',
             '| --- | --- | ---: | --- | ---: | ---: |']
    for path in sorted(results):
        for r in results[path]:
            lines.append(f"| `{path}` | `{r['name']}` | {_figure(r.get('value'), 4)} | "
                         f"{r.get('unit', '')} | {_figure(r.get('baseline'), 4)} | "
                         f"{_figure(r.get('ratio'), 3)} |")
    return '\n'.join(lines)


def table_rows(text: str) -> Dict[str, List[Dict[str, object]]]:
    """Return the rows of a README's table, by benchmark file (the figures as written)."""
    rows: Dict[str, List[Dict[str, object]]] = {}
    if BEGIN not in text or END not in text:
        return rows
    for line in text.split(BEGIN, 1)[1].split(END, 1)[0].splitlines():
        cells = [c.strip() for c in line.strip().strip('|').split('|')]
        if len(cells) == len(FIELDS) + 1 and cells[0].startswith('`'):
            rows.setdefault(cells[0].strip('`'), []).append(
                dict(zip(FIELDS, [cells[1].strip('`')] + cells[2:])))
    return rows


def updated_table(readme: pathlib.Path, results: Dict[str, List[Dict[str, object]]],
                  host: str, date: str) -> str:
    """Return the README's table with the rows of ``results`` in place of their files'."""
    old = readme.read_text() if readme.is_file() else ''
    rows = {**table_rows(old), **results}
    head = old.split(BEGIN, 1)[1].split(END, 1)[0].strip().splitlines()[0] if BEGIN in old \
        else f'Measured on {host}, {date}, by `make bench`.'
    head = re.sub(r' \(rows of .*\)\.$', '.', head)
    names = ', '.join(f'`{n}`' for n in sorted(results))
    text = table(rows, host, date).split('\n', 1)[1]
    return f'{head[:-1]} (rows of {names}: {date}, `bench/run.py -k ... --update`).\n' + text


def write_table(readme: pathlib.Path, text: str) -> None:
    """Put ``text`` between the markers of ``readme`` (appended with them when absent)."""
    old = readme.read_text() if readme.is_file() else ''
    block = f'{BEGIN}\n{text}\n{END}'
    if BEGIN in old and END in old:
        head, rest = old.split(BEGIN, 1)
        new = head + block + rest.split(END, 1)[1]
    else:
        new = old + ('\n' if old and not old.endswith('\n') else '') + block + '\n'
    readme.write_text(new)


def run_one(path: pathlib.Path, extra: Sequence[str], env: Dict[str, str]):
    """Run one benchmark; return ``(exit code, records)``, its output passed through."""
    print(f'# {path.name}', file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, str(path)] + list(extra), cwd=str(REPO), env=env,
                            stdout=subprocess.PIPE, text=True)
    out = []
    for line in proc.stdout:
        sys.stdout.write(line)
        sys.stdout.flush()
        out.append(line)
    rc = proc.wait()
    print(f'# {path.name}: exit {rc} in {time.perf_counter() - t0:.1f} s', file=sys.stderr,
          flush=True)
    return rc, parse_lines(''.join(out))


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the benchmarks; return the process exit code."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('-k', default='', help='only benchmarks whose file name has this; '
                        'the README is left alone')
    parser.add_argument('--readme', type=pathlib.Path, default=None,
                        help='file to write the table into (default: bench/README.md after '
                        'a full run with no other arguments; none otherwise)')
    parser.add_argument('--update', action='store_true',
                        help="with -k: put the rows of the benchmarks run into the README's "
                        'table, in place of theirs')
    args, extra = parser.parse_known_args(argv)
    if args.update and not args.k:
        parser.error('--update goes with -k (a full run writes the whole table)')
    readme = args.readme if args.readme is not None else (
        README if args.update or not (args.k or extra) else None)
    env = dict(os.environ)
    if importlib.util.find_spec('pbf_core') is None:
        src = str(REPO / 'src' / 'pbf_core')
        env['PYTHONPATH'] = src + (os.pathsep + env['PYTHONPATH']
                                   if env.get('PYTHONPATH') else '')
    failed, results = [], {}
    date = datetime.date.today().isoformat()
    for path in sorted(BENCH_DIR.glob('bench_*.py')):
        if args.k not in path.name:
            continue
        rc, records = run_one(path, extra, env)
        results[path.name] = records
        if rc or not records:
            failed.append(path.name)
    if failed:
        print(f'# failed: {", ".join(failed)}' + (f'; {readme} not written' if readme else ''),
              file=sys.stderr)
        return 1
    if readme is not None:
        write_table(readme, updated_table(readme, results, machine(), date) if args.update
                    else table(results, machine(), date))
        print(f'# table written to {readme}', file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
