# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Benchmark of the layer-domain model G_s = Q D_L P.

Prints JSON lines ``{"name", "value", "unit", "baseline", "ratio"}``; every baseline is
measured in the same command. Case: the paper's steel, 0.1 x 0.1 x 0.04 mm mesh, L = 3,
2 kHz, 0.8 m/s (0.4 mm sample distance), 0.1 mm hatch (boustrophedon along x), 0.4 mm voxels,
point mask, Example 2 measurement, forward P, truncated build at the default tol = 1e-6.

* ``g_s_10mm_s``: building G_s for a 10 x 10 mm layer (N_t = 2,500, 625 voxels), against one
  step-by-step simulation of that layer on the full window (what one layer of the plant
  costs). ``ratio`` = value / baseline. Target: under 10 s.
* ``g_s_10mm_peak_mb``: tracemalloc peak of that build, against the peak of the model plus
  one simulated layer. ``ratio`` = value / baseline.
* ``g_s_truncated_vs_dense_s``: truncated build against the dense one (every impulse on the
  whole window) on a 2 x 2 mm layer; ``ratio`` = value / baseline. Also
  ``g_s_truncated_max_err``: the largest entry error of D_L against the dense build, with
  the stated bound as baseline (``ratio`` <= 1 means the bound holds).
* ``g_s_scaling_exponent``: slope of log(time) against log(N_t) over 2.5, 5 and 10 mm
  squares, against the same slope of the step-by-step simulation (which grows as
  N_t x window, i.e. about N_t^2). Target: about 1 (linear).

Run: ``PYTHONPATH=src/pbf_core python bench/bench_layer_model.py [--quick]``.
"""

import argparse
import time
import tracemalloc

from benchlib import emit
import numpy as np

from pbf_core.layer_model import d_l_dense, d_l_truncated, layer_gain, simulate_layer
from pbf_core.operators import sample_sets_from_positions
from pbf_core.thermal import ThermalModel


MESH = (0.1, 0.1, 0.04)
DT = 5e-4
SPEED = 800.0
HATCH = 0.1
VOXEL = 0.4


def square(size):
    """Model, raster path and voxel sets for a ``size`` x ``size`` mm layer."""
    n = int(round(size / MESH[0]))
    model = ThermalModel((n, n, 3), MESH, DT)
    step = SPEED * DT
    xs = np.arange(step / 2, size, step)
    pos = []
    for k, y in enumerate(np.arange(HATCH / 2, size, HATCH)):
        pos.extend((x, y) for x in (xs if k % 2 == 0 else xs[::-1]))
    pos = np.array(pos)
    nv = int(round(size / VOXEL))
    sets = sample_sets_from_positions(pos, (0.0, 0.0), VOXEL, (nv, nv))
    return model, pos, sets


def build(model, pos, sets):
    """Time and peak memory of the truncated G_s build."""
    tracemalloc.start()
    t0 = time.perf_counter()
    gain = layer_gain(model, pos, sets, 'last_laser', 'forward')
    elapsed = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return gain, elapsed, peak


def simulate(size):
    """Time and peak memory of building the model and simulating the layer once."""
    tracemalloc.start()
    t0 = time.perf_counter()
    model, pos, sets = square(size)
    h = model.laser_masks(pos[:-1])
    f = model.measurement_vectors(pos, 'last_laser')
    simulate_layer(model, h, f, np.full(len(pos) - 1, 200.0))
    elapsed = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return elapsed, peak


def main():
    """Run the benchmarks."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--quick', action='store_true', help='5 mm layer instead of 10 mm')
    args = parser.parse_args()
    big = 5.0 if args.quick else 10.0

    sizes = (2.5, 5.0, 10.0) if not args.quick else (1.25, 2.5, 5.0)
    times, sims, nts = [], [], []
    for size in sizes:
        model, pos, sets = square(size)
        gain, elapsed, peak = build(model, pos, sets)
        sim_t, sim_peak = simulate(size)
        times.append(elapsed)
        sims.append(sim_t)
        nts.append(len(pos) - 1)
        if size == big:
            tag = f'{int(big)}mm'
            emit(f'g_s_{tag}_s', round(elapsed, 3), 's', round(sim_t, 3),
                 round(elapsed / sim_t, 3))
            emit(f'g_s_{tag}_peak_mb', round(peak / 1e6, 1), 'MB', round(sim_peak / 1e6, 1),
                 round(peak / sim_peak, 3))
    slope = float(np.polyfit(np.log(nts), np.log(times), 1)[0])
    slope_sim = float(np.polyfit(np.log(nts), np.log(sims), 1)[0])
    emit('g_s_scaling_exponent', round(slope, 3), 'd log t / d log N_t', round(slope_sim, 3),
         round(slope / slope_sim, 3))

    model, pos, sets = square(2.0)
    t0 = time.perf_counter()
    trunc = d_l_truncated(model, pos, 'last_laser')
    t_trunc = time.perf_counter() - t0
    t0 = time.perf_counter()
    dense = d_l_dense(model, model.laser_masks(pos[:-1]),
                      model.measurement_vectors(pos, 'last_laser'))
    t_dense = time.perf_counter() - t0
    emit('g_s_truncated_vs_dense_s', round(t_trunc, 4), 's', round(t_dense, 4),
         round(t_trunc / t_dense, 3))
    err = float(np.abs(trunc.matrix.toarray() - dense).max())
    emit('g_s_truncated_max_err', err, 'K/W', trunc.error_bound,
         err / trunc.error_bound if trunc.error_bound > 0 else 0.0)


if __name__ == '__main__':
    main()
