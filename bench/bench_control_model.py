# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Benchmark of the control model: builds, ``pbf analyze``, the model law's update and pace.

Prints JSON lines ``{"name", "value", "unit", "baseline", "ratio"}``; every baseline is
measured in the same command, ``ratio`` = value / baseline (below 1: faster, smaller or
sooner). The layers are the demo's (0.5 mm voxels, 1 mm grid margin, 2 kHz): prism layer 12
and the largest half-ellipsoid layer (0).

* ``control_model_build_prism_s``, ``control_model_build_ellipsoid_s``: the control model
  of the layer (:func:`pbf_core.control_model.layer_model`: ``O``, and ``B`` from the
  compiled engine's carried heat and the pair kernel), the model cache cleared, the kernels
  compiled and the impulse response computed (best of 5, wall); baseline the paper's FD
  build of ``G_s`` of the same layer as ``pbf analyze --model fd`` makes it
  (:func:`pbf_core.layer_model.layer_gain`: 0.1 mm mesh, L = 3, powder as material,
  truncated crops; its ``D_L_build_s``).
* ``analyze_prism_2khz_s``, ``analyze_prism_20khz_s`` (wall) and ``..._cpu_s`` (the child's
  user + system CPU, which a loaded machine does not stretch): ``pbf analyze --part prism
  --layer 12`` in a new process (imports, compiled kernels from their cache, the control
  model, the impulse response, D_L, G_s and the checks) at 2 kHz and with ``--sample-rate
  20000``; baseline ``pbf analyze --model fd`` at 2 kHz. Targets: 10 s and 2 minutes.
* ``analyze_prism_20khz_d_l_nnz``, ``analyze_prism_20khz_d_l_mb``: stored entries and bytes
  of the 20 kHz D_L, and ``analyze_prism_20khz_peak_mb`` the process's peak resident memory;
  baseline the dense ``N_t x N_t`` matrix (entries, float64 bytes).
* ``model_law_update_median_ms``, ``model_law_update_max_ms``: layer end -> PowerTable with
  the model law, :meth:`pbf_core.silc.SilcController.update` on the real maps of the
  default plant's model-law run below (layers 0-29: the open-loop layers fit the scales, the
  controlled ones solve the bounded update), the models of the layer and the next one built
  before the layer ends (the SILC node builds them while the layer prints); baselines the
  P-type update's median on the same maps, and the 100 ms target for the largest.
* ``layers_to_10pct_<plant>_model``, ``layers_to_5pct_<plant>_model``: controlled layers
  until every region (interior, edge, short-track, the paper's corner) stays within 10 % of
  y_d to the end of the run, and interior, edge and short-track within 5 % (the corner,
  4 voxels, is noisier than 5 %): the worst of 5 noise seeds (0-4), prism, control from
  layer 10, 30 layers, ``pbf tune``'s loop in one process (:func:`pbf_tools.tune.run_offline`)
  with the demo's parameters and ``silc: {law: model}``, on the default plant, the bare
  conduction plant (``config/conduction_only.yaml``) and the plant of twice the gain
  (``config/twice_gain.yaml``); baseline the P-type law (gamma 0.2) on the same plant and
  seeds. ``null``: some seed never stays within by layer 29. The per-seed numbers go to
  stderr.

``--quick``: no FD baselines (minutes; those rows print null ratios) and one seed (0).
Run: ``python bench/bench_control_model.py [--quick]`` in the workspace's environment.
"""

import argparse
import io
import json
import math
import os
from pathlib import Path
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Dict, List, Optional, Sequence, Tuple

from benchlib import best_of, emit

LAYER = 12
CONFIG = Path(__file__).resolve().parents[1] / 'config'
PLANTS = {'default': None, 'conduction_only': CONFIG / 'conduction_only.yaml',
          'twice_gain': CONFIG / 'twice_gain.yaml'}
LAWS = {'p': {'law': 'p', 'gamma': 0.2}, 'model': {'law': 'model'}}
REGIONS_10 = ('interior', 'edge', 'short', 'corner')
REGIONS_5 = ('interior', 'edge', 'short')


def analyze(*args: str) -> Tuple[Dict, float, float, float]:
    """Run ``pbf analyze ... --json``: result, wall [s], CPU [s], peak resident memory [MB].

    The child is reaped with ``wait4``, which gives its own CPU time and peak.
    """
    cmd = [sys.executable, '-m', 'pbf_tools.cli', 'analyze', *args, '--json']
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    out = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f'pbf analyze {" ".join(args)} failed with {status}')
    return json.loads(out), wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024


def build_time(part, layer: int) -> float:
    """Best of 5 builds of the control model of ``layer`` (model cache cleared each time)."""
    from pbf_core import control_model as cm
    from pbf_core.scanpath import part_grid, ScanParams
    scan = ScanParams(voxel_size=0.5, grid_margin=1.0)
    models = cm.PlannedModels(part, scan, part_grid(part, 0.5, 1.0))
    job = models.job(layer)
    models(layer)                               # kernels compiled, impulse response cached

    def build():
        cm.model_cache_clear(impulses=False)
        return cm.layer_model(part, layer, job, models.grid, scan.sample_rate)
    return best_of(build, 5)


def ratio(value: Optional[float], base: Optional[float]) -> Optional[float]:
    """``value / base``, None when either is unknown."""
    return None if value is None or not base else value / base


def bench_builds(quick: bool) -> None:
    """Emit the build and ``pbf analyze`` rows."""
    from pbf_core import geometry
    prism = geometry.prism()
    ellipsoid = geometry.half_ellipsoid()
    largest = ellipsoid.largest_layer()
    fd_prism = fd_ellipsoid = fd_wall = fd_cpu = None
    if not quick:
        print('bench_control_model: the FD baselines (minutes)', file=sys.stderr, flush=True)
        info, fd_wall, fd_cpu, _ = analyze('--part', 'prism', '--layer', str(LAYER),
                                           '--model', 'fd')
        fd_prism = info['D_L_build_s']
        info, _, _, _ = analyze('--part', 'half_ellipsoid', '--layer', str(largest),
                                '--model', 'fd')
        fd_ellipsoid = info['D_L_build_s']
    t = build_time(prism, LAYER)
    emit('control_model_build_prism_s', t, 's', fd_prism, ratio(t, fd_prism))
    t = build_time(ellipsoid, largest)
    emit('control_model_build_ellipsoid_s', t, 's', fd_ellipsoid, ratio(t, fd_ellipsoid))
    for rate, name in (('2000', '2khz'), ('20000', '20khz')):
        info, wall, cpu, peak = analyze('--part', 'prism', '--layer', str(LAYER),
                                        '--sample-rate', rate)
        emit(f'analyze_prism_{name}_s', wall, 's', fd_wall, ratio(wall, fd_wall))
        emit(f'analyze_prism_{name}_cpu_s', cpu, 's', fd_cpu, ratio(cpu, fd_cpu))
    n_t = info['num_samples']
    dense_mb = n_t * n_t * 8 / 1e6
    emit('analyze_prism_20khz_d_l_nnz', info['D_L_nnz'], 'entries', n_t * n_t,
         info['D_L_nnz'] / (n_t * n_t))
    emit('analyze_prism_20khz_d_l_mb', info['D_L_MB'], 'MB', dense_mb,
         info['D_L_MB'] / dense_mb)
    emit('analyze_prism_20khz_peak_mb', peak, 'MB', dense_mb, peak / dense_mb)


def run_case(out: Path, plant: str, law: str, seed: int) -> Dict:
    """Run the prism loop of one plant, law and seed into ``out``; return its summary."""
    import yaml

    from pbf_core.run_config import RunConfig
    from pbf_tools import tune
    sim = yaml.safe_load(PLANTS[plant].read_text())['sim_plant'] if PLANTS[plant] else {}
    config = RunConfig.from_mapping({'sim_plant': {**sim, 'seed': seed}, 'silc': LAWS[law]},
                                    part='prism', check=True)
    return tune.run_offline(config, out, f'{plant} {law} seed {seed}', out=io.StringIO())


def layers_within(summary: Dict, fraction: float, regions: Sequence[str],
                  start: int) -> Optional[int]:
    """Count the controlled layers until ``regions`` stay within ``fraction`` of y_d.

    The first layer ``l >= start`` from which every later layer's region means are within
    ``fraction`` of the reference, as ``l - start``; None when the last layer is not.
    """
    ref = summary['reference']
    first = None
    for row in summary['layers']:
        if row['layer'] < start:
            continue
        ok = all(row.get(f'y_{r}') is not None and math.isfinite(row[f'y_{r}'])
                 and abs(row[f'y_{r}'] - ref) <= fraction * abs(ref) for r in regions)
        if ok and first is None:
            first = row['layer']
        elif not ok:
            first = None
    return None if first is None else first - start


def worst(values: List[Optional[int]]) -> Optional[int]:
    """Return the largest of ``values``, None when any is None (a seed never settles)."""
    return None if any(v is None for v in values) else max(values)


def update_latency(run_dir: Path) -> Tuple[List[float], List[float]]:
    """SILC update times [ms] of a model-law run's maps: ``(model law, P-type)``."""
    from dataclasses import replace

    import numpy as np
    from pbf_core.control_model import PlannedModels
    from pbf_core.run_config import read_run_config
    from pbf_core.silc import SilcController
    from pbf_core.voxelize import load_layer_npz
    from pbf_tools import tune
    setup = tune.loop_setup(read_run_config(run_dir), run_dir)
    planned = PlannedModels(setup.part, setup.scan, setup.grid, setup.job_options, setup.model)
    laws = {'model': SilcController(setup.silc),
            'p': SilcController(replace(setup.silc, law='p'))}
    times: Dict[str, List[float]] = {'model': [], 'p': []}
    for layer in range(setup.first_layer, setup.end_layer):
        result = load_layer_npz(run_dir / 'layers' / f'layer_{layer}.npz')
        y = result.y_s.astype(np.float32).astype(np.float64)
        ready = {lay: planned(lay) for lay in (layer, layer + 1)}    # built during the layer
        for name, controller in laws.items():
            models = ready.get if name == 'model' else None
            t0 = time.perf_counter()
            update = controller.update(layer, y, setup.grid, result.counts > 0, models)
            times[name].append(1e3 * (time.perf_counter() - t0))
            if not update.accepted:
                raise SystemExit(f'layer {layer}: {name} update rejected: {update.reason}')
    planned.close()
    return times['model'], times['p']


def bench_law(quick: bool) -> None:
    """Emit the update latency and convergence rows."""
    seeds = [0] if quick else list(range(5))
    start = 10
    found: Dict[Tuple[str, str, float], List[Optional[int]]] = {}
    with tempfile.TemporaryDirectory(prefix='bench_control_model_') as tmp:
        latency_run = None
        for plant in PLANTS:
            for law in LAWS:
                for seed in seeds:
                    out = Path(tmp) / f'{plant}_{law}_{seed}'
                    c0 = time.process_time()
                    summary = run_case(out, plant, law, seed)
                    if (plant, law, seed) == ('default', 'model', 0):
                        latency_run = out
                    got = {0.1: layers_within(summary, 0.1, REGIONS_10, start),
                           0.05: layers_within(summary, 0.05, REGIONS_5, start)}
                    for frac, n in got.items():
                        found.setdefault((plant, law, frac), []).append(n)
                    print(f'bench_control_model: {plant} {law} seed {seed}: layers to 10 % '
                          f'{got[0.1]}, to 5 % {got[0.05]} ({time.process_time() - c0:.0f} s '
                          'CPU)', file=sys.stderr, flush=True)
        model_ms, p_ms = update_latency(latency_run)
    emit('model_law_update_median_ms', statistics.median(model_ms), 'ms',
         statistics.median(p_ms), ratio(statistics.median(model_ms), statistics.median(p_ms)))
    emit('model_law_update_max_ms', max(model_ms), 'ms', 100.0, max(model_ms) / 100.0)
    for frac, tag in ((0.1, '10pct'), (0.05, '5pct')):
        for plant in PLANTS:
            value = worst(found[(plant, 'model', frac)])
            base = worst(found[(plant, 'p', frac)])
            emit(f'layers_to_{tag}_{plant}_model', value, 'layers', base, ratio(value, base))


def main() -> None:
    """Run the benchmarks."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--quick', action='store_true',
                        help='without the FD baselines, one noise seed')
    args = parser.parse_args()
    bench_builds(args.quick)
    bench_law(args.quick)


if __name__ == '__main__':
    main()
