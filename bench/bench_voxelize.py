# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Benchmark of the voxelizer core and the layer-end computation.

Prints JSON lines ``{"name", "value", "unit", "baseline", "ratio"}``; every
baseline is measured in the same command:

* ``voxelizer_core_fps``: frames/s through ``LayerAccumulator.add`` (checks,
  batching, area feature) for 64 x 64 mono8 frames given as ``bytes`` (as in a
  ``sensor_msgs/Image``), against a naive per-frame loop
  (``np.frombuffer`` + ``np.count_nonzero`` per frame). ``ratio`` = value /
  baseline (higher is better). The camera runs at 2,000 frames/s. Q is built
  before timing (the node builds it when the layer's job arrives).
* ``voxelizer_core_fps_blob``: the same with the ``blob_area`` feature against a
  per-frame ``cv2.connectedComponentsWithStats`` loop.
* ``layer_end_ms``: ``finish()`` + ``SilcController.update`` for a layer of
  20,000 samples on 1,000 voxels, against a naive per-voxel Python loop of the
  same average and law. ``ratio`` = baseline / value (higher is better).
* ``layer_end_io_ms``: the same plus ``save_layer_npz`` and the SILC state
  save (atomic, fsync'd); baseline is ``layer_end_ms``'s baseline plus the same
  I/O.

Run: ``PYTHONPATH=src/pbf_core python bench/bench_voxelize.py [--frames N]``.
"""

import argparse
import math
import tempfile
import time

from benchlib import best_of, emit
import cv2

import numpy as np

from pbf_core.grid import VoxelGrid
from pbf_core.operators import average_operator
from pbf_core.silc import SilcConfig, SilcController
from pbf_core.voxelize import LayerAccumulator, save_layer_npz


H = W = 64


def make_frames(count, seed=0):
    """Mostly dark frames with one melt pool (about 40 px >= 100) and some spatter."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:H, :W]
    frames = []
    for _ in range(count):
        img = rng.integers(0, 30, (H, W)).astype(np.float64)
        cy, cx = rng.normal(32, 1.5, 2)
        r2 = (yy - cy) ** 2 + (xx - cx) ** 2
        img += 230 * np.exp(-r2 / (2 * rng.uniform(3.0, 5.0)))
        if rng.random() < 0.2:
            sy, sx = rng.integers(0, H - 2, 2)
            img[sy:sy + 2, sx:sx + 2] = 200
        frames.append(np.clip(img, 0, 255).astype(np.uint8).tobytes())
    return frames


def layer_sets(num_samples, nx, ny):
    """Raster-like sample sets: consecutive samples fill voxels along a meander."""
    nv = nx * ny
    per = (num_samples + 1) / nv
    owner = np.minimum((np.arange(num_samples + 1) / per).astype(np.int64), nv - 1)
    return [np.flatnonzero(owner == v).tolist() for v in range(nv)]


def bench_throughput(num, pool, feature, naive_feature, q, repeats=5):
    """Frames/s of the accumulator and of the naive loop (runs interleaved).

    ``Q`` is built beforehand, as the node does when the layer's job arrives.
    """
    def core():
        acc = LayerAccumulator(0, num, q, feature=feature)
        add = acc.add
        for k in range(num):
            add(k, pool[k % len(pool)], 0, W, H, 'mono8')
        acc.finish()

    def naive():
        y_t = np.full(num, np.nan)
        for k in range(num):
            img = np.frombuffer(pool[k % len(pool)], np.uint8).reshape(H, W)
            y_t[k] = naive_feature(img)

    t_core = t_naive = math.inf
    for _ in range(repeats):
        t_core = min(t_core, best_of(core, 1))
        t_naive = min(t_naive, best_of(naive, 1))
    return num / t_core, num / t_naive


def naive_blob(img):
    """Largest 8-connected blob of one frame."""
    n, _, stats, _ = cv2.connectedComponentsWithStats((img >= 100).astype(np.uint8),
                                                      connectivity=8)
    return stats[1:, cv2.CC_STAT_AREA].max() if n > 1 else 0


def main():
    """Run the benchmarks and print JSON lines."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--frames', type=int, default=20000, help='samples in the layer')
    parser.add_argument('--voxels', type=int, default=1000, help='voxels (about)')
    args = parser.parse_args()
    num = args.frames
    nx = int(round(math.sqrt(args.voxels * 1.25)))
    ny = max(1, int(round(args.voxels / nx)))
    grid = VoxelGrid(0.0, 0.0, 0.4, nx, ny)
    sets = layer_sets(num, nx, ny)
    pool = make_frames(2000)

    q = average_operator(sets, num)
    fps, base = bench_throughput(num, pool, 'area', lambda im: np.count_nonzero(im >= 100), q)
    emit('voxelizer_core_fps', fps, 'frames/s', base, fps / base)
    nb = min(num, 5000)
    fps, base = bench_throughput(nb, pool, 'blob_area', naive_blob,
                                 average_operator(layer_sets(nb, nx, ny), nb))
    emit('voxelizer_core_fps_blob', fps, 'frames/s', base, fps / base)

    # Layer end: accumulator filled (5 samples dropped), then finish + SILC update.
    rng = np.random.default_rng(1)
    drop = set(rng.choice(num, 5, replace=False).tolist())
    cfg = SilcConfig(start_layer=0, reference=40.0)

    def filled():
        acc = LayerAccumulator(0, num, q, grid=grid)
        for k in range(num):
            if k not in drop:
                acc.add(k, pool[k % len(pool)], 0, W, H, 'mono8')
        return acc

    accs = [filled() for _ in range(3)]

    def layer_end(acc, directory=None):
        res = acc.finish()
        ctl = SilcController(cfg, grid)
        out = ctl.update(0, res.y_s, grid, res.part_mask)
        if directory is not None:
            save_layer_npz(res, directory)
            ctl.save(directory)
        return out

    times = []
    for acc in accs:
        t0 = time.perf_counter()
        layer_end(acc)
        times.append(time.perf_counter() - t0)
    value = min(times)

    y_t = filled().finish().y_t

    def naive_end():
        y_s = []
        for s in sets:
            vals = [y_t[n - 1] for n in s if n >= 1 and not math.isnan(y_t[n - 1])]
            y_s.append(sum(vals) / len(vals) if vals else math.nan)
        u = [250.0] * len(y_s)
        for i, y in enumerate(y_s):
            if not math.isnan(y):
                step = max(-cfg.max_change, min(cfg.max_change, cfg.gamma * (40.0 - y)))
                u[i] = max(cfg.min_power, min(cfg.max_power, u[i] + step))
        return y_s, u

    base = best_of(naive_end)
    emit('layer_end_ms', value * 1e3, 'ms', base * 1e3, base / value)

    with tempfile.TemporaryDirectory() as tmp:
        accs = [filled() for _ in range(3)]
        times = []
        for acc in accs:
            t0 = time.perf_counter()
            layer_end(acc, tmp)
            times.append(time.perf_counter() - t0)
        io_value = min(times)
        res0 = filled().finish()
        ctl0 = SilcController(cfg, grid)
        ctl0.update(0, res0.y_s, grid)

        def naive_io():
            naive_end()
            save_layer_npz(res0, tmp)
            ctl0.save(tmp)

        io_base = best_of(naive_io)
    emit('layer_end_io_ms', io_value * 1e3, 'ms', io_base * 1e3, io_base / io_value)


if __name__ == '__main__':
    main()
