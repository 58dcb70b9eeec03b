"""Tests of pbf_core.analysis: the control model's fit to a map, and the layer analysis."""

import numpy as np
from pbf_core import analysis, control_model as cm, geometry
from pbf_core.scanpath import part_grid, ScanParams
import pytest

SCAN = ScanParams(voxel_size=0.5, grid_margin=1.0)


@pytest.fixture(scope='module')
def prism_model():
    part = geometry.prism()
    grid = part_grid(part, SCAN.voxel_size, SCAN.grid_margin)
    return cm.PlannedModels(part, SCAN, grid)(12)


def test_the_fit_recovers_known_scales(prism_model):
    # a map made by the model itself with known scales, plus noise: the least squares give
    # the scales back, and the correlation and residual say how well it fits
    model = prism_model
    n = model.grid.num_voxels
    rng = np.random.default_rng(3)
    power = 250.0 + rng.uniform(-25.0, 25.0, n)
    clean = model.predict(power, 12.0, 0.4, 0.05)
    noisy = clean + rng.normal(0.0, 0.5, n)
    fit = analysis.model_fit(model, noisy, power)
    assert fit['voxels'] == np.count_nonzero(model.measured) == 220
    assert fit['k_own_px_per_W'] == pytest.approx(0.4, rel=0.05)
    assert fit['k_carried_px_per_K'] == pytest.approx(0.05, rel=0.05)
    assert fit['offset_px'] == pytest.approx(12.0, abs=3.0)
    assert fit['rms_residual_px'] == pytest.approx(0.5, rel=0.2)
    ok = model.measured
    assert fit['correlation'] == pytest.approx(np.corrcoef(clean[ok], noisy[ok])[0, 1],
                                               abs=0.01)
    exact = analysis.model_fit(model, clean, power)
    assert exact['rms_residual_px'] < 1e-9 and exact['correlation'] == pytest.approx(1.0)


def test_at_uniform_power_the_own_scale_is_part_of_the_offset(prism_model):
    model = prism_model
    power = np.full(model.grid.num_voxels, 250.0)
    fit = analysis.model_fit(model, model.predict(power, 12.0, 0.4, 0.05), power)
    assert fit['k_own_px_per_W'] is None
    assert fit['offset_px'] == pytest.approx(12.0 + 0.4 * 250.0, rel=1e-9)
    assert fit['k_carried_px_per_K'] == pytest.approx(0.05, rel=1e-9)
    # the voxels a map leaves out are left out of the fit; too few is an error
    y = model.predict(power, 12.0, 0.4, 0.05)
    y[np.flatnonzero(model.measured)[:100]] = np.nan
    assert analysis.model_fit(model, y, power)['voxels'] == 120
    with pytest.raises(ValueError, match='3'):
        analysis.model_fit(model, np.full(power.size, np.nan), power)


def test_analysis_refuses_an_unknown_model():
    with pytest.raises(ValueError, match='control, fd'):
        analysis.analyze_layer(geometry.prism(), 12, SCAN, model='dense')
