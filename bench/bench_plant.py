# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Benchmark of the simulated plant: its compiled engine against the step-by-step loop.

Prints JSON lines ``{"name", "value", "unit", "baseline", "ratio"}``; every baseline is
measured in the same command. Open loop at 250 W with the default :class:`PlantConfig` (the
plant node's default, calibrated curve, 0.2 mm elements, a 1 mm deep window of 6 graded
cells, noise on, the jobs' default scanner delays), on the prism's layer 0 and on the half
ellipsoid's largest layer (``<part>`` = ``prism`` or ``ellipsoid``):

* ``plant_<part>_realtime_factor``: the machine's scan time of the layer over the fast
  engine's wall time (best of ``--repeats``); baseline = the same for the reference engine
  (``engine='reference'``, the loop the fast one is checked against); ``ratio`` = value /
  baseline, the speed-up. The target is a real-time factor of at least 10.
* ``plant_<part>_wall_ms``: the fast engine's wall time; baseline = the reference's.
* ``plant_<part>_background_max_diff_k``: largest difference of the renderer's background
  between the engines over the layer's frames [K]; baseline = the largest background;
  ``ratio`` = value / baseline.
* ``plant_<part>_region_mean_max_diff_pct``: over ``--layers`` open-loop layers of
  :func:`pbf_core.loop.run_loop` with the demo's parameters, the largest difference of a
  per-layer region mean (interior, edge, short-track, corner, all) between the engines, in
  per cent of the reference's; baseline = the stated bound, 1 %; ``ratio`` = value / bound.

And ``render_us_per_frame``: :meth:`FrameRenderer.render` with noise at 250 W; baseline = a
naive render of the same chain (the Rosenthal kernel 4 x 4 supersampled and the Planck band
integral for every pixel); ``ratio`` = baseline / value.

Run: ``python bench/bench_plant.py [--repeats N] [--layers N]`` (in the workspace).
"""

import argparse
from dataclasses import replace
import math
from pathlib import Path
import tempfile
import time

from benchlib import emit
import numpy as np

from pbf_core import geometry, jobfile, plant, render, scanpath

REGIONS = ('mean', 'interior', 'edge', 'short', 'corner')


def naive_render(cfg, power, velocity, direction, background):
    """Render one noise-free frame from scratch (no cached kernel, no lookup table)."""
    cam, pool = cfg.camera, cfg.pool
    n = cam.shape[0]
    s = cfg.supersample
    sub = (np.arange(s) + 0.5) / s - 0.5
    c = ((np.arange(n) - (n - 1) / 2.0)[:, None] + sub[None, :]).ravel() * cam.pixel_size * 1e-3
    fx, fy = np.meshgrid(c, c)
    u = math.cos(direction) * fx + math.sin(direction) * fy
    w = -math.sin(direction) * fx + math.cos(direction) * fy
    r = np.maximum(np.hypot(u, w), 1e-7)
    v = velocity * 1e-3
    g = np.exp(-v * (u + r) / (2 * pool.diffusivity)) / (2 * math.pi * pool.conductivity * r)
    t = background + pool.absorptivity * power * g.reshape(n, s, n, s).mean(axis=(1, 3))
    e = cam.electrons_per_radiance() * render.band_radiance(cam.ambient + t, cam.band,
                                                            cam.emissivity)
    dn = cam.black_level + cam.dn_per_electron * np.minimum(e, cam.full_well)
    return np.floor(np.clip(dn, 0, 255) + 0.5).astype(np.uint8)


def bench_render(repeats):
    """Time the renderer alone against the naive chain."""
    ren = render.FrameRenderer()
    rng = np.random.default_rng(0)
    ren.render(250.0, 800.0, 0.3, 160.0, rng=rng)
    n = 2000
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            ren.render(250.0, 800.0, 0.3, 160.0, (20.0, -5.0), rng=rng)
        best = min(best, (time.perf_counter() - t0) / n)
    cfg = render.RenderConfig()
    m = 50
    t0 = time.perf_counter()
    for _ in range(m):
        naive_render(cfg, 250.0, 800.0, 0.3, 160.0)
    naive = (time.perf_counter() - t0) / m
    emit('render_us_per_frame', best * 1e6, 'us', naive * 1e6, naive / best)


def _config(engine):
    from pbf_sim_plant.node import PARAMS, plant_setup
    from pbf_tools.params import resolve
    return replace(plant_setup(resolve(PARAMS, {}))[1], engine=engine)


def bench_layer(name, part, layer, repeats):
    """Time one open-loop layer on both engines and compare their backgrounds."""
    plan = scanpath.plan_layer(part, layer)
    job = jobfile.build_job(plan, np.full(plan.num_voxels, np.nan), nominal_power=250.0)
    best, runs = {}, {}
    for engine in ('reference', 'fast'):
        config = _config(engine)
        state = replace(plant.new_build(part, config), layer=layer)
        ren = render.FrameRenderer(config.render)
        plant.simulate_layer(job, state, config, plant.layer_rng(0, layer), ren)   # warm
        best[engine] = math.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            res = plant.simulate_layer(job, state, config, plant.layer_rng(0, layer), ren)
            best[engine] = min(best[engine], time.perf_counter() - t0)
        runs[engine] = res
    scan = runs['fast'].scan_time
    rtf = {e: scan / t for e, t in best.items()}
    emit(f'plant_{name}_realtime_factor', rtf['fast'], 'x', rtf['reference'],
         rtf['fast'] / rtf['reference'])
    emit(f'plant_{name}_wall_ms', best['fast'] * 1e3, 'ms', best['reference'] * 1e3,
         best['reference'] / best['fast'])
    diff = float(np.abs(runs['fast'].background - runs['reference'].background).max())
    top = float(np.abs(runs['reference'].background).max())
    emit(f'plant_{name}_background_max_diff_k', diff, 'K', top, diff / top)


def bench_regions(name, part_name, layers):
    """Largest per-layer region-mean difference between the engines over open-loop layers."""
    import io
    from pbf_core.run_config import RunConfig
    from pbf_tools import tune
    means = {}
    with tempfile.TemporaryDirectory() as tmp:
        for engine in ('reference', 'fast'):
            params = RunConfig.from_mapping({'sim_plant': {'engine': engine}}, part=part_name,
                                            layers=layers, open_loop=True, check=True)
            summary = tune.run_offline(params, Path(tmp) / engine, engine, out=io.StringIO())
            means[engine] = summary['layers']
    worst = 0.0
    for ref, fast in zip(means['reference'], means['fast']):
        for region in REGIONS:
            a, b = ref.get(f'y_{region}'), fast.get(f'y_{region}')
            if a is not None and b is not None and a:
                worst = max(worst, 100.0 * abs(b - a) / abs(a))
    emit(f'plant_{name}_region_mean_max_diff_pct', worst, '%', 1.0, worst / 1.0)


def main():
    """Run the benchmark."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--repeats', type=int, default=3)
    parser.add_argument('--layers', type=int, default=12,
                        help='open-loop layers of the region-mean comparison (12)')
    parser.add_argument('--quick', action='store_true', help='4 layers for the comparison')
    args = parser.parse_args()
    layers = 4 if args.quick else args.layers
    bench_render(args.repeats)
    bench_layer('prism', geometry.prism(), 0, args.repeats)
    ell = geometry.half_ellipsoid()
    bench_layer('ellipsoid', ell, ell.largest_layer(), args.repeats)
    bench_regions('prism', 'prism', layers)
    bench_regions('ellipsoid', 'half_ellipsoid', layers)


if __name__ == '__main__':
    main()
