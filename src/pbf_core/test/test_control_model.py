"""Tests of the layer control model (pbf_core.control_model) against the simulated plant."""

from dataclasses import replace
import math

import numpy as np
from pbf_core import control_model as cm, geometry, plant, regions
from pbf_core.scanpath import part_grid, ScanParams
import pytest

SCAN = ScanParams(voxel_size=0.5, grid_margin=1.0)


def _plant_config(name, bare=False):
    """Return the plant node's default plant (the half ellipsoid with its demo's aperture)."""
    base = plant.PlantConfig(absorptivity_curve=None if bare else plant.PAPER_MACHINE_CURVE)
    scale = 12.0 if name == 'half_ellipsoid' else 1.0
    camera = replace(base.render.camera, exposure=base.render.camera.exposure * scale)
    return replace(base, render=replace(base.render, camera=camera))


def _measured_map(part, layer, job, grid, config):
    """Return the plant's open-loop map of a layer (melt-pool area, averaged per voxel)."""
    state = replace(plant.new_build(part, config), layer=layer)
    res = plant.simulate_layer(job, state, config, plant.layer_rng(0, layer))
    area = (res.frames >= 100).sum(axis=(1, 2)).astype(float)
    voxel = grid.voxel_of(res.positions)[1:]
    count = np.bincount(voxel, minlength=grid.num_voxels)
    return np.bincount(voxel, area, minlength=grid.num_voxels) / np.maximum(count, 1), res


@pytest.mark.parametrize('name,layers', [('prism', range(5, 10)),
                                         ('half_ellipsoid', range(5, 21, 3))])
@pytest.mark.parametrize('bare', [False, True])
def test_the_model_predicts_where_the_layer_runs_hot(name, layers, bare):
    # the model's open-loop map (its carried heat at 250 W) against the plant's measured one
    part = geometry.make_part(name)
    grid = part_grid(part, SCAN.voxel_size, SCAN.grid_margin)
    models = cm.PlannedModels(part, SCAN, grid)
    config = _plant_config(name, bare)
    for layer in layers:
        model = models(layer)
        measured, _ = _measured_map(part, layer, models.job(layer), grid, config)
        ok = model.measured
        predicted = model.carried @ np.full(grid.num_voxels, 250.0)
        r = np.corrcoef(measured[ok], predicted[ok])[0, 1]
        assert r >= 0.8, (layer, r)


def test_rows_hold_the_simulated_carried_heat_and_the_reference_plants():
    # B 1 is the window's carried heat at 1 W everywhere, exactly; and it is the reference
    # plant's own background per watt (linearity, the same physics), voxel by voxel
    part = geometry.prism()
    grid = part_grid(part, 0.5, 1.0)
    models = cm.PlannedModels(part, SCAN, grid)
    model = models(12)
    ok = model.measured
    np.testing.assert_allclose(model.carried.sum(axis=1), model.carried_unit, rtol=1e-12)
    assert np.all(model.carried >= 0)
    np.testing.assert_allclose(model.own.diagonal()[ok], 1.0, rtol=1e-12)
    assert model.own.nnz == np.count_nonzero(ok)
    config = replace(plant.PlantConfig(engine='reference', absorptivity_curve=None),
                     render=replace(plant.PlantConfig().render,
                                    noise=replace(plant.PlantConfig().render.noise,
                                                  enabled=False)))
    state = replace(plant.new_build(part, config), layer=12)
    res = plant.simulate_layer(models.job(12), state, config)
    voxel = grid.voxel_of(res.positions)[1:]
    count = np.bincount(voxel, minlength=grid.num_voxels)
    reference = np.bincount(voxel, res.background, minlength=grid.num_voxels) / np.maximum(
        count, 1) / 250.0
    np.testing.assert_allclose(model.carried_unit[ok], reference[ok], rtol=0.01,
                               atol=0.01 * reference[ok].max())


def test_the_impulse_response_is_conduction_from_a_point():
    # the model's response to 1 W held for one period, 10-40 ms later and within a
    # millimetre, is the half-space point source 2 Q / (rho c (4 pi alpha t)^1.5)
    # exp(-r^2 / (4 alpha t)) within the 0.2 mm mesh's error; by 80 ms the substrate 1 mm
    # below has taken a quarter of the heat the half-space keeps
    config = cm.ModelConfig().plant_config(2000.0)
    g = cm.impulse_response(config, 0.04, 160, 6)
    alpha = config.material.diffusivity                       # mm^2/s
    rho_c = config.material.conductivity / alpha              # J/(mm^3 K)
    q = config.absorptivity * 1.0 / 2000.0                    # J absorbed

    def half_space(lag, di, dj):
        t = (lag + 1) / 2000.0
        r2 = (0.2 * di) ** 2 + (0.2 * dj) ** 2
        return 2 * q / (rho_c * (4 * math.pi * alpha * t) ** 1.5) * math.exp(
            -r2 / (4 * alpha * t))
    for lag, di, dj in ((20, 0, 0), (20, 2, 0), (20, 3, 2), (40, 0, 0), (40, 3, 2),
                        (40, 5, 0), (79, 0, 0), (79, 5, 0)):
        assert g[lag, 6 + dj, 6 + di] == pytest.approx(half_space(lag, di, dj), rel=0.15)
    assert 0.6 < g[159, 6, 6] / half_space(159, 0, 0) < 0.9
    assert g.min() >= 0


def test_models_are_cached_by_their_path():
    part = geometry.prism()
    grid = part_grid(part, 0.5, 1.0)
    models = cm.PlannedModels(part, SCAN, grid)
    a = models(30)
    b = models(31)                       # the same path and window mask: the same model
    assert a.path_hash == b.path_hash and b.build_time == 0.0
    assert models(12).path_hash != a.path_hash          # the plate below changes the window
    models.prefetch(40)
    assert models(40).path_hash == a.path_hash
    assert models(part.num_layers) is None
    models.close()


def test_model_build_is_quick():
    # the largest half-ellipsoid layer within a second (the layer before takes longer)
    part = geometry.half_ellipsoid()
    grid = part_grid(part, 0.5, 1.0)
    cm.model_cache_clear()
    models = cm.PlannedModels(part, SCAN, grid)
    models(1)                            # compiled kernels, impulse response
    model = models(0)
    assert 0 < model.build_time < 1.0
    assert np.count_nonzero(model.measured) > 250


def test_sample_level_d_l_holds_the_windows_heat_between_samples():
    # D_L[r, c], summed over the deposits of other tracks, is the heat carried to frame r
    # that the compiled engine simulates for the whole plant-like window at 1 W (the very
    # quantity B's rows are scaled to): on the interior frames of prism layer 30, 0.88-1.0
    # of it within the default reach (2 mm, 0.15 s), the rest the heat beyond it, which a
    # wider reach takes in; D_L is lower triangular, positive where stored, with the frame's
    # own deposit on its diagonal
    part = geometry.prism()
    grid = part_grid(part, 0.5, 1.0)
    job = cm.PlannedModels(part, SCAN, grid).job(30)
    config = cm.ModelConfig().plant_config(2000.0)
    inp = plant.layer_inputs(job, config)
    state = replace(plant.new_build(part, config), layer=30)
    simulated = plant.carried_heat(job, state, config).background
    medians = []
    for radius, horizon in ((2.0, 0.15), (3.0, 0.3)):
        resp = cm.sample_response(part, 30, job, grid, 2000.0, radius=radius, horizon=horizon)
        d = resp.d_l.tocoo()
        assert resp.d_l.shape == (1255, 1255) and np.all(d.row >= d.col)
        assert np.all(d.data > 0) and np.all(resp.d_l.diagonal() > 0)
        assert resp.nbytes == d.nnz * 12 + 1256 * 4
        other = ~np.any(inp.sub_track[d.col] == inp.track[1:][d.row][:, None], axis=1)
        carried = np.bincount(d.row[other], d.data[other], minlength=1255)
        voxel = resp.voxels[1:]
        measured = np.bincount(voxel, minlength=grid.num_voxels) > 0
        interior = regions.interior_mask(measured, shape=(grid.ny, grid.nx)).ravel()[voxel]
        ratio = carried[interior] / simulated[interior]
        assert interior.sum() > 400 and np.all(simulated[interior] > 0)
        assert 0.8 < ratio.min() and np.quantile(ratio, 0.05) > 0.85 and ratio.max() < 1.05
        assert np.corrcoef(carried[interior], simulated[interior])[0, 1] > 0.97
        medians.append(np.median(ratio))
    assert 0.9 < medians[0] < medians[1] < 1.0


def test_sample_level_d_l_has_the_models_reach():
    # no pair beyond the radius or the horizon; the reach and the settings are checked
    part = geometry.prism()
    grid = part_grid(part, 0.5, 1.0)
    job = cm.PlannedModels(part, SCAN, grid).job(12)
    resp = cm.sample_response(part, 12, job, grid, 2000.0, radius=1.0, horizon=0.02)
    d = resp.d_l.tocoo()
    inp = plant.layer_inputs(job, cm.ModelConfig().plant_config(2000.0))
    end = np.cumsum(1 / 2000.0 + inp.idle)
    start = np.concatenate([[0.0], end[:-1]])
    assert np.all(end[d.row] - start[d.col] <= 0.02 + 1e-12)
    near = np.hypot(*(inp.positions[1:][d.row][:, None, :]
                      - inp.sub_positions[d.col]).transpose(2, 0, 1)).min(axis=1)
    assert np.all(near <= 1.0 + 1e-9)
    assert resp.d_l.nnz < cm.sample_response(part, 12, job, grid, 2000.0).d_l.nnz
    # the floor: nothing below 1e-6 of the frame's own deposit; without it the pairs at the
    # explicit scheme's front are kept too, down to ~1e-13 of it
    full = cm.sample_response(part, 12, job, grid, 2000.0)
    d = full.d_l.tocoo()
    assert np.all(d.data >= cm.REACH_FLOOR * full.d_l.diagonal()[d.row])
    bare = cm.sample_response(part, 12, job, grid, 2000.0, floor=0.0).d_l
    assert bare.nnz > full.d_l.nnz and np.all(bare.data > 0)
    assert abs(bare.sum() / full.d_l.sum() - 1) < 1e-5
    with pytest.raises(ValueError, match='radius'):
        cm.sample_response(part, 12, job, grid, 2000.0, radius=0.0)
    with pytest.raises(ValueError, match='floor'):
        cm.sample_response(part, 12, job, grid, 2000.0, floor=1.0)
