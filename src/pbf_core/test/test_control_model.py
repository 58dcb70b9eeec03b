"""Tests of the layer control model (pbf_core.control_model) against the simulated plant."""

from dataclasses import replace
import math

import numpy as np
from pbf_core import control_model as cm, geometry, plant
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
