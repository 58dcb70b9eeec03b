# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Bad input at scale: SILC, the bridge's table safety and the voxelizer on 10^4 generated inputs.

Hypothesis draws, per example, the kinds of damage of a batch of 20 inputs (NaN, inf, huge,
negative, wrong sizes, wrong grids, wrong frames) and a seed that fills them in with numpy,
so that 500 examples (``derandomize=True``: the same cases every run) give 10^4 maps, tables
and frames in seconds. Every outcome must be a result or a rejection with a one-line reason,
never an exception, and no power outside ``[min_power, max_power]`` or a change above
``max_change`` may come out of SILC or the bridge's safety rules.
"""

import math

from hypothesis import given, HealthCheck, settings, strategies as st
import numpy as np
from pbf_core.grid import VoxelGrid
from pbf_core.silc import safe_table, SilcConfig, SilcController
from pbf_core.voxelize import LayerAccumulator

BATCH = 20
EXAMPLES = 500
SETTINGS = settings(max_examples=EXAMPLES, derandomize=True, deadline=None, database=None,
                    suppress_health_check=list(HealthCheck))
GRID = VoxelGrid(0.0, 0.0, 0.5, 12, 9)
PMIN, PMAX, NOMINAL, DMAX = 150.0, 350.0, 250.0, 25.0

MAP_KINDS = ('normal', 'nan', 'inf', 'huge', 'negative', 'tiny', 'short', 'long', 'grid',
             'empty', 'constant')
FRAME_KINDS = ('ok', 'size', 'data', 'encoding', 'layer', 'range', 'negative', 'duplicate',
               'nan_xy', 'huge_xy', 'bright', 'dark', 'object')


def damaged_map(kind: str, rng: np.random.Generator):
    """Return ``(values, grid)`` of one generated map of ``kind``."""
    n = GRID.num_voxels
    y = rng.normal(42.0, 8.0, n)
    y[rng.random(n) < 0.3] = np.nan                      # voxels without samples
    grid = GRID
    if kind == 'nan':
        y[rng.random(n) < 0.8] = np.nan
    elif kind == 'inf':
        y[rng.random(n) < 0.2] = rng.choice([np.inf, -np.inf])
    elif kind == 'huge':
        y[rng.random(n) < 0.2] = rng.choice([1e300, -1e300, 3.4e38])
    elif kind == 'negative':
        y = -np.abs(y)
    elif kind == 'tiny':
        y = y * 1e-300
    elif kind == 'short':
        y = y[:int(rng.integers(0, n))]
    elif kind == 'long':
        y = np.concatenate([y, y[:int(rng.integers(1, n))]])
    elif kind == 'grid':
        grid = VoxelGrid(float(rng.normal()), 0.0, 0.5, 12 + int(rng.integers(-3, 4)) or 1, 9)
    elif kind == 'empty':
        y = np.full(n, np.nan)
    elif kind == 'constant':
        y = np.full(n, float(rng.choice([0.0, 1e6, 42.0])))
    return y, grid


def check_table(power: np.ndarray, previous: np.ndarray) -> None:
    assert np.all(np.isfinite(power))
    assert np.all((power >= PMIN - 1e-9) & (power <= PMAX + 1e-9))
    assert np.all(np.abs(power - previous) <= DMAX + 1e-9)


@SETTINGS
@given(kinds=st.lists(st.sampled_from(MAP_KINDS), min_size=BATCH, max_size=BATCH),
       seed=st.integers(0, 2 ** 32 - 1), gamma=st.sampled_from([1e-6, 0.2, 5.0, 100.0]),
       start=st.integers(0, 3), sigma=st.sampled_from([0.0, 1.5]))
def test_silc_gives_a_safe_table_or_one_line_reason_for_every_map(
        kinds, seed, gamma, start, sigma):
    rng = np.random.default_rng(seed)
    ctl = SilcController(SilcConfig(gamma=gamma, start_layer=start, nominal_power=NOMINAL,
                                    min_power=PMIN, max_power=PMAX, max_change=DMAX,
                                    lowpass_sigma=sigma))
    previous = np.full(GRID.num_voxels, NOMINAL)
    layer = 0
    for kind in kinds:
        values, grid = damaged_map(kind, rng)
        if rng.random() < 0.05:
            layer = int(rng.integers(-2, layer + 1))     # old, duplicate or negative layers
        update = ctl.update(layer, values, grid)
        if update.accepted:
            power = update.table.power
            check_table(power, previous)
            sent = np.asarray(update.table.message_power(), dtype=np.float64)
            assert np.all(np.isnan(sent) | ((sent >= PMIN - 1e-3) & (sent <= PMAX + 1e-3)))
            previous = power
            layer += 1
        else:
            assert update.reason and '\n' not in update.reason


@SETTINGS
@given(kinds=st.lists(st.sampled_from(MAP_KINDS), min_size=BATCH, max_size=BATCH),
       seed=st.integers(0, 2 ** 32 - 1))
def test_the_bridge_never_writes_a_power_outside_the_limits(kinds, seed):
    rng = np.random.default_rng(seed)
    last = np.full(GRID.num_voxels, NOMINAL)
    for kind in kinds:
        table, _ = damaged_map(kind, rng)
        table = table * rng.choice([1.0, 6.0, -1.0]) if kind == 'normal' else table
        try:
            safe = safe_table(table, last, NOMINAL, PMIN, PMAX, DMAX)
        except ValueError as exc:                       # a table of the wrong size
            assert table.size != last.size and '\n' not in str(exc)
            continue
        check_table(safe.power, last)
        last = safe.power


def frame_args(kind: str, k: int, n: int, rng: np.random.Generator):
    """Return the ``LayerAccumulator.add`` arguments of one generated frame of ``kind``."""
    img = np.zeros((64, 64), np.uint8)
    img.flat[:int(rng.integers(0, 4096))] = 200
    args = {'sample': k, 'image': img.tobytes(), 'layer': 3, 'width': 64, 'height': 64,
            'encoding': 'mono8', 'x': float(rng.uniform(0, 6)), 'y': float(rng.uniform(0, 4.5))}
    if kind == 'size':
        args.update(width=int(rng.integers(0, 200)), height=int(rng.integers(0, 200)))
    elif kind == 'data':
        args['image'] = img.tobytes()[:int(rng.integers(0, 4096))]
    elif kind == 'encoding':
        args['encoding'] = str(rng.choice(['rgb8', 'mono16', '', 'bayer_rggb8']))
    elif kind == 'layer':
        args['layer'] = int(rng.integers(0, 2 ** 31))
    elif kind == 'range':
        args['sample'] = int(rng.integers(n, 2 ** 31))
    elif kind == 'negative':
        args['sample'] = -int(rng.integers(1, 2 ** 31))
    elif kind == 'duplicate':
        args['sample'] = max(0, k - 1)
    elif kind == 'nan_xy':
        args.update(x=math.nan, y=float(rng.choice([math.nan, math.inf])))
    elif kind == 'huge_xy':
        args.update(x=float(rng.choice([1e308, -1e308])), y=3.4e38)
    elif kind == 'bright':
        args['image'] = np.full(4096, 255, np.uint8).tobytes()
    elif kind == 'dark':
        args['image'] = bytes(4096)
    elif kind == 'object':
        args['image'] = [int(v) for v in rng.integers(0, 256, 4096)]
    return args


@SETTINGS
@given(kinds=st.lists(st.sampled_from(FRAME_KINDS), min_size=BATCH, max_size=BATCH),
       seed=st.integers(0, 2 ** 32 - 1), registration=st.sampled_from(['sample', 'xy']))
def test_the_voxelizer_counts_or_rejects_every_frame(kinds, seed, registration):
    rng = np.random.default_rng(seed)
    n = BATCH
    voxels = rng.integers(0, GRID.num_voxels, n)
    if registration == 'sample':
        acc = LayerAccumulator(3, n, sample_sets=[np.flatnonzero(voxels == v).tolist()
                                                  for v in range(GRID.num_voxels)],
                               grid=GRID, batch_size=7)
    else:
        acc = LayerAccumulator(3, n, grid=GRID, registration='xy', batch_size=7)
    outcomes = [acc.add(**frame_args(kind, k, n, rng)) for k, kind in enumerate(kinds)]
    if rng.random() < 0.5:
        acc.expect_again(acc.missing())
    result = acc.finish()
    accepted = outcomes.count('ok')
    assert result.samples_received == accepted <= n
    assert sum(result.rejects.values()) == len(outcomes) - accepted
    assert result.y_s.shape == (GRID.num_voxels,) and int(result.counts.sum()) <= accepted
    measured = result.counts > 0
    assert np.all(np.isfinite(result.y_s[measured])) and np.all(np.isnan(result.y_s[~measured]))
    assert np.all((result.y_s[measured] >= 0) & (result.y_s[measured] <= 4096))
    assert acc.add(**frame_args('ok', 0, n, rng)) == 'after_finish'
