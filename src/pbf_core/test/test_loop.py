# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Tests of pbf_core.loop: the four nodes' closed loop in one process.

That the loop gives a demo's maps, tables and job files is tested against a real demo in
``tests/test_demo.py`` (and at full length in ``tests/test_demo_acceptance.py``); here: the
paper's law between the layers, the files, and the refusals.
"""

import numpy as np

from pbf_core import jobfile, plant, run_files, voxelize
from pbf_core.geometry import prism
from pbf_core.loop import LoopSetup, run_loop
from pbf_core.scanpath import part_grid, ScanParams
from pbf_core.silc import SilcConfig

import pytest

PART = prism()
SCAN = ScanParams(voxel_size=0.5)
GRID = part_grid(PART, 0.5, 1.0)
OPTIONS = {'lookup': 'forward', 'nominal_power': 250.0, 'min_power': 150.0,
           'max_power': 350.0}


def _setup(**kw) -> LoopSetup:
    base = {'part': PART, 'scan': SCAN, 'grid': GRID,
            'plant': plant.PlantConfig(mesh_size=0.2, window_layers=4),
            'silc': SilcConfig(gamma=0.2, reference=40.0, start_layer=1, max_change=25.0),
            'job_options': OPTIONS, 'max_change': 25.0, 'end_layer': 3}
    base.update(kw)
    return LoopSetup(**base)


@pytest.fixture(scope='module')
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp('loop')
    seen = []
    return run_loop(_setup(), out, seen.append), out, seen


def test_every_layer_is_complete_and_reported(run):
    layers, _, seen = run
    assert [row.layer for row in layers] == [0, 1, 2]
    assert seen == layers                         # progress got each layer once, in order
    for row in layers:
        assert row.result.complete and row.result.samples_expected > 1000
        assert row.result.total_rejected == 0
        assert 0 < row.plant_time < row.loop_time


def test_tables_follow_the_paper_law_between_layers(run):
    layers, _, _ = run
    # layer 0 runs at the nominal power; its map gives layer 1's table:
    # u(1) = u(0) + gamma (y_d - y_s(0)), limited to 25 W a layer and to 150..350 W
    assert np.all(layers[0].power == 250.0)
    for before, after in zip(layers, layers[1:]):
        y = before.result.y_s
        measured = np.isfinite(y)
        step = np.clip(0.2 * (40.0 - y[measured]), -25.0, 25.0)
        want = np.clip(before.power[measured] + step, 150.0, 350.0)
        assert np.max(np.abs(after.power[measured] - want)) < 1e-4   # float32 in messages
        assert np.all(after.power[~measured] == before.power[~measured])
        assert after.table is not None and after.table.layer == after.layer + 1  # accepted
    # the prism's edges run hot: control took power off them
    assert layers[2].power[np.isfinite(layers[1].result.y_s)].min() < 245.0


def test_run_directory_holds_jobs_maps_and_tables(run):
    layers, out, _ = run
    for row in layers:
        job = jobfile.read_job(out / 'jobs' / f'scan_{row.layer}.xml')
        assert job.layer_num == row.layer
        saved = voxelize.load_layer_npz(out / 'layers' / f'layer_{row.layer}.npz')
        assert np.array_equal(saved.y_s, row.result.y_s, equal_nan=True)
        table = run_files.load_power_npz(out / 'layers' / f'power_{row.layer + 1}.npz')
        assert table.layer == row.layer + 1
    # the table saved for layer 2 is the one layer 2 ran (no limit bound after the fact)
    saved = run_files.load_power_npz(out / 'layers' / 'power_2.npz')
    assert np.max(np.abs(saved.power - layers[2].power)) < 1e-4


def test_a_job_outside_the_laser_range_is_refused():
    with pytest.raises(ValueError, match='layer 0: the plant refuses the job: .*laser range'):
        run_loop(_setup(laser_range=(0.0, 200.0), end_layer=1))


@pytest.mark.parametrize('kw, match', [({'end_layer': 51}, 'not within'),
                                       ({'first_layer': 2, 'end_layer': 2}, 'not within'),
                                       ({'max_change': 0.0}, 'max_change')])
def test_bad_setups_name_the_problem(kw, match):
    with pytest.raises(ValueError, match=match):
        _setup(**kw)
