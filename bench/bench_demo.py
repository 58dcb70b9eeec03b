# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Wall time of the demos, split into plant, transport and controller time.

Runs ``pbf demo`` (the default: prism, 30 layers) and the half-ellipsoid demo (100 layers)
and reads back what the run recorded:

* plant time: thermal steps plus rendering, summed over layers (the sim plant's log);
* transport: the plant's publishing of frames and LayerDone (its log);
* controller: LayerDone stamp -> PowerTable stamp (voxelizer map + SILC) and PowerTable ->
  LayerJob stamp (scanner bridge), from the header stamps in the bag; the largest layer's
  latency (LayerDone -> PowerTable) is reported separately;
* baseline: the time the machine itself would take to scan the layers (sum of scan times),
  so ``ratio`` = wall / scan (< 1: the simulated build runs faster than the machine);
* the same loop in one process (``pbf tune``'s :func:`pbf_core.loop.run_loop`, with the run's
  ``params.yaml``) against the demo's wall time: what ROS, processes and transport cost.

Pass ``--quick`` to run 6 prism layers and 12 ellipsoid layers only.
"""

import io
from pathlib import Path
import re
import subprocess
import sys
import tempfile
import time

from benchlib import emit


LINE = re.compile(r'layer (\d+): (\d+) frames, scan ([\d.]+) s, thermal ([\d.]+) s, '
                  r'render ([\d.]+) s, publish ([\d.]+) s')


def stamp(msg) -> float:
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


def run(name: str, args, out: Path) -> None:
    from pbf_core.run_config import read_run_config
    from pbf_tools import bag, tune
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, '-m', 'pbf_tools.cli', 'demo', *args, '--out',
                          str(out)], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f'{name}: demo failed: {res.stderr[-2000:]}')
    rows = [tuple(map(float, m.groups())) for m in
            map(LINE.search, (out / 'logs' / 'sim_plant.log').read_text().splitlines()) if m]
    scan = sum(r[2] for r in rows)
    plant = sum(r[3] + r[4] for r in rows)
    transport = sum(r[5] for r in rows)
    msgs = {}
    for m in bag.read_messages(str(out / 'bag'), ['/pbf/layer_done', '/pbf/power_table',
                                                  '/pbf/job']):
        d = bag.deserialize(m)
        msgs.setdefault(m.topic, {})[d.layer] = d
    topics = ('/pbf/layer_done', '/pbf/power_table', '/pbf/job')
    done, tables, jobs = (msgs.get(t, {}) for t in topics)
    ctrl = [stamp(tables[k + 1]) - stamp(done[k]) for k in done if k + 1 in tables]
    bridge = [stamp(jobs[k]) - stamp(tables[k]) for k in tables if k in jobs]
    largest = max(rows, key=lambda r: r[1])
    k_big = int(largest[0])
    emit(f'{name}_wall_s', round(wall, 2), 's', round(scan, 2), round(wall / scan, 3))
    emit(f'{name}_plant_s', round(plant, 2), 's', round(scan, 2), round(plant / scan, 3))
    emit(f'{name}_transport_s', round(transport, 2), 's', round(scan, 2),
         round(transport / scan, 3))
    emit(f'{name}_controller_s', round(sum(ctrl) + sum(bridge), 3), 's', round(scan, 2),
         round((sum(ctrl) + sum(bridge)) / scan, 4))
    # LayerDone -> PowerTable: voxelizer finishing the frames still queued, its map and npz,
    # SILC's update, state and table files (each with fsync). Layer 0 also pays start-up.
    lat = {k: stamp(tables[k + 1]) - stamp(done[k]) for k in done if k + 1 in tables}
    # Every row is printed, null when its layers have no table, so the README's rows stay.
    later = sorted(v for k, v in lat.items() if k > 0)
    for what, value in (('largest', lat.get(k_big)),
                        ('median', later[len(later) // 2] if later else None)):
        ms = None if value is None else round(1e3 * value, 1)
        emit(f'{name}_layer_end_latency_{what}_ms', ms, 'ms', 100.0,
             None if ms is None else ms / 100.0)
    config = read_run_config(out)
    t0 = time.perf_counter()
    tune.run_offline(config, out.parent / f'{out.name}_offline', name, out=io.StringIO())
    offline = time.perf_counter() - t0
    emit(f'{name}_offline_loop_s', round(offline, 2), 's', round(wall, 2),
         round(offline / wall, 3))


def main() -> None:
    quick = '--quick' in sys.argv
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        run('demo_prism', ['--layers', '6', '--control-start', '3'] if quick else [],
            tmp / 'prism')
        run('demo_half_ellipsoid', ['--part', 'half_ellipsoid']
            + (['--layers', '12', '--control-start', '4'] if quick else []), tmp / 'ellipsoid')


if __name__ == '__main__':
    main()
