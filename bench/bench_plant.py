# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Benchmark of the simulated plant: real-time factor, thermal and render cost.

Prints JSON lines ``{"name", "value", "unit", "baseline", "ratio"}``; every baseline is
measured in the same command. Open loop at 250 W with the default :class:`PlantConfig`
(0.2 mm elements, a 1 mm deep window of 25 layers as 6 graded cells, noise on; the jobs'
default scanner delays), one layer each of

* the prism (layer 0) and the half ellipsoid's largest layer (layer 0).

Lines per part (``<part>`` = ``prism`` or ``ellipsoid``):

* ``plant_<part>_wall_s``: wall time to simulate the layer; baseline = the machine's scan
  time of the layer (marks, jumps and delays); ``ratio`` = baseline / value = the
  real-time factor (>= 1: faster than the machine).
* ``plant_<part>_thermal_ms_per_frame``: thermal cost per camera frame (two core-model
  steps: background and current track, :meth:`ThermalModel.step_sparse`, float32 at the
  default ``PlantConfig.dtype``); baseline = one
  checked :meth:`ThermalModel.step` of the same window (the paper's single-state model);
  ``ratio`` = baseline / value.
* ``plant_<part>_render_us_per_frame``: rendering cost per frame in the run.
* ``plant_<part>_thermal_ms_per_frame_vs_uniform`` and ``plant_<part>_wall_s_vs_uniform``:
  the same, baseline = the same layer on the uniform window (``z_cells='uniform'``, 25
  cells of one layer each); ``ratio`` = the speed-up of the graded window
  (``--no-uniform`` skips these runs).

And for the renderer alone:

* ``render_us_per_frame``: :meth:`FrameRenderer.render` with noise at 250 W; baseline = a
  naive render of the same chain that evaluates the Rosenthal kernel (4 x 4 supersampled)
  and the Planck band integral for every pixel of every frame; ``ratio`` = baseline / value.

Publishing is the node's (not measured here). Run:
``PYTHONPATH=src/pbf_core python bench/bench_plant.py [--repeats N]``.
"""

import argparse
from dataclasses import replace
import math
import time

from benchlib import emit
import numpy as np

from pbf_core import geometry, jobfile, plant, render, scanpath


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


def bench_layer(name, part, layer, config, uniform=True):
    """Time one open-loop layer at 250 W."""
    plan = scanpath.plan_layer(part, layer)
    job = jobfile.build_job(plan, np.full(plan.num_voxels, np.nan), nominal_power=250.0)
    state = plant.new_build(part, config)
    state.layer = layer
    res = plant.simulate_layer(job, state, config, np.random.default_rng(0))
    n = res.num_samples
    emit(f'plant_{name}_wall_s', res.wall_time, 's', res.scan_time,
         res.scan_time / res.wall_time)
    # baseline: one checked ThermalModel.step of the same window (the same z cells)
    model = plant._model(part, layer, state.origin, state.shape, config)
    x = np.zeros(model.num_states)
    h = model.laser_mask(res.positions[n // 2])
    k = 200
    t0 = time.perf_counter()
    for _ in range(k):
        x = model.step(x, h, 250.0)
    one = (time.perf_counter() - t0) / k
    per = res.thermal_time / n
    emit(f'plant_{name}_thermal_ms_per_frame', per * 1e3, 'ms', one * 1e3, one / per)
    emit(f'plant_{name}_render_us_per_frame', res.render_time / n * 1e6, 'us',
         res.render_time / n * 1e6, 1.0)
    if uniform:
        # baseline: the same layer on the uniform window (25 cells of one layer each),
        # thermal cost per frame
        ucfg = replace(config, z_cells='uniform')
        ust = plant.new_build(part, ucfg)
        ust.layer = layer
        ures = plant.simulate_layer(job, ust, ucfg, np.random.default_rng(0))
        emit(f'plant_{name}_thermal_ms_per_frame_vs_uniform', per * 1e3, 'ms',
             ures.thermal_time / n * 1e3, ures.thermal_time / res.thermal_time)
        emit(f'plant_{name}_wall_s_vs_uniform', res.wall_time, 's', ures.wall_time,
             ures.wall_time / res.wall_time)


def main():
    """Run the benchmark."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--repeats', type=int, default=3)
    parser.add_argument('--no-uniform', action='store_true',
                        help='skip the uniform-window reference runs')
    args = parser.parse_args()
    bench_render(args.repeats)
    config = plant.PlantConfig()
    bench_layer('prism', geometry.prism(), 0, config, not args.no_uniform)
    ell = geometry.half_ellipsoid()
    bench_layer('ellipsoid', ell, ell.largest_layer(), config, not args.no_uniform)


if __name__ == '__main__':
    main()
