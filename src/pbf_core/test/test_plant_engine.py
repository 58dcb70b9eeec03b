"""Tests of the plant's compiled engine (pbf_core.plant_engine) against the reference loop."""

from dataclasses import replace

import numpy as np
from pbf_core import geometry, jobfile, plant, plant_engine, scanpath
from pbf_core import render as rd
import pytest
from shapely.geometry import box


def _layer(part, layer, config, seed=0):
    plan = scanpath.plan_layer(part, layer)
    job = jobfile.build_job(plan, np.full(plan.num_voxels, np.nan), nominal_power=250.0,
                            max_power=400.0)
    out = {}
    for engine in ('reference', 'fast'):
        cfg = replace(config, engine=engine)
        state = replace(plant.new_build(part, cfg), layer=layer)
        out[engine] = plant.simulate_layer(job, state, cfg, plant.layer_rng(seed, layer),
                                           rd.FrameRenderer(cfg.render))
    return out['reference'], out['fast']


def test_one_rate_engine_is_the_reference_loop():
    # a uniform window: every cell needs the reference's sub-steps, so the engine takes no
    # coarser step and must give the same background and, from it, the same frames (the
    # same float32 chain of the renderer, the same noise draws)
    part = geometry.prism()
    cfg = plant.PlantConfig(window_layers=8, z_cells='uniform')
    ref, fast = _layer(part, 3, cfg)
    scale = np.abs(ref.background).max()
    np.testing.assert_allclose(fast.background, ref.background, rtol=0, atol=1e-4 * scale)
    np.testing.assert_allclose(fast.gradient, ref.gradient, rtol=0, atol=2e-3 * scale)
    np.testing.assert_allclose(fast.state, ref.state, rtol=0, atol=1e-4 * ref.state.max())
    assert np.mean(fast.frames == ref.frames) > 0.9999
    assert np.abs(fast.frames.astype(int) - ref.frames).max() <= 1


@pytest.mark.parametrize('name,layer', [('prism', 0), ('prism', 9), ('half_ellipsoid', 6)])
def test_two_rate_engine_stays_within_its_bounds(name, layer):
    # the default graded window: the thin top cells take the reference's sub-steps, the
    # cells below one step a period; background within 2 K (a few 0.1 % of the hottest),
    # the same heat in the window, and the melt-pool areas of the frames alike
    part = geometry.make_part(name)
    ref, fast = _layer(part, layer, plant.PlantConfig())
    assert np.abs(fast.background - ref.background).max() < 2.0
    assert np.abs(fast.background - ref.background).mean() < 0.2
    assert abs(fast.state.sum() / ref.state.sum() - 1) < 1e-3
    area_ref = (ref.frames >= 100).sum(axis=(1, 2))
    area_fast = (fast.frames >= 100).sum(axis=(1, 2))
    assert abs(area_fast.mean() / area_ref.mean() - 1) < 1e-3
    assert np.abs(area_fast - area_ref).max() <= 2
    assert np.all(fast.state >= 0)


def test_a_fast_camera_steps_every_cell_once_a_period_as_the_reference():
    # at 20 kHz every cell of the graded window is within its positivity limit in a period:
    # the engine then takes one step a period everywhere, the reference's own steps, and
    # keeps the deposits and the current track's heat (a block's layer, 1000 frames)
    part = geometry.Part(name='block', num_layers=4, layer_thickness=0.04, hatch_angle=0.0,
                         layer_rotation=0.0, footprint=(0.0, 0.0, 2.0, 2.0),
                         section_at=lambda z: box(0.0, 0.0, 2.0, 2.0))
    plan = scanpath.plan_layer(part, 0, scanpath.ScanParams(sample_rate=20000.0))
    job = jobfile.build_job(plan, np.full(plan.num_voxels, np.nan), nominal_power=250.0)
    out = {}
    for engine in ('reference', 'fast'):
        cfg = plant.PlantConfig(engine=engine, sample_rate=20000.0)
        out[engine] = plant.simulate_layer(job, plant.new_build(part, cfg), cfg,
                                           plant.layer_rng(0, 0), rd.FrameRenderer(cfg.render))
    ref, fast = out['reference'], out['fast']
    assert ref.num_samples == 1000 and ref.background.max() > 500.0
    np.testing.assert_allclose(fast.background, ref.background, rtol=0,
                               atol=1e-5 * ref.background.max())
    np.testing.assert_allclose(fast.state, ref.state, rtol=0, atol=1e-5 * ref.state.max())


def test_engine_conserves_heat_and_stays_positive():
    # adiabatic faces everywhere: after the deposits and a laser-off time, the window holds
    # exactly the energy the sources put in (two groups of cells exchanging heat)
    from pbf_core.thermal import ThermalModel
    cells = np.array([6, 8, 5, 3, 2, 1], float) * 0.04
    model = ThermalModel((12, 10, 6), (0.2, 0.2, 0.04), 5e-4, mask=np.ones((12, 10), bool),
                         powder_mode='excluded', bottom='adiabatic', thickness=cells)
    rates, kf, limits = plant._engine_rates(model)
    assert 1 < kf <= 6 and limits[0] < model.dt <= limits[1]
    n1, n2, n_l = model.shape
    s1, s2 = n1 + 2, (n1 + 2) * (n2 + 2)
    x = np.zeros((n_l + 2) * s2, np.float32)
    y, avg = np.zeros_like(x), np.zeros_like(x)
    top = plant._padded_index(model, model.top_indices[[13, 50, 51]]).astype(np.int64)
    src = np.array([1e7, 2e7, 5e6], np.float32)           # K/s
    for duration, at, val in ((5e-4, top, src), (5e-4, top, src), (3.56e-4, top[:0], src[:0]),
                              (2.7e-3, top[:0], src[:0])):
        plant_engine._advance(x, y, avg, rates, duration, limits, kf, n_l, 0, n2 + 2, s1, s2,
                              True, at, val)
    energy = model.capacity @ x.reshape((n_l + 2, n2 + 2, n1 + 2))[1:-1, 1:-1, 1:-1].ravel()
    cap_top = model.capacity[model.top_indices[[13, 50, 51]]]
    put_in = 2 * 5e-4 * float(cap_top @ src.astype(float))
    assert abs(energy / put_in - 1) < 1e-5
    assert x.min() >= 0


def test_engine_keeps_the_plants_contract():
    # the same checks and results as the reference: rng required with noise, the window's
    # range, an empty job, an explicit choice of engine
    part = geometry.Part(name='block', num_layers=4, layer_thickness=0.04, hatch_angle=0.0,
                         layer_rotation=0.0, footprint=(0.0, 0.0, 3.0, 3.0),
                         section_at=lambda z: box(0.0, 0.0, 3.0, 3.0))
    plan = scanpath.plan_layer(part, 0)
    job = jobfile.build_job(plan, np.full(plan.num_voxels, np.nan), nominal_power=250.0)
    cfg = plant.PlantConfig()
    with pytest.raises(ValueError, match='rng'):
        plant.simulate_layer(job, plant.new_build(part, cfg), cfg)
    res = plant.simulate_layer(job, plant.new_build(part, cfg), cfg, plant.layer_rng(0, 0))
    assert res.frames.shape == (res.num_samples, 64, 64) and res.realtime_factor > 0
    again = plant.simulate_layer(job, plant.new_build(part, cfg), cfg, plant.layer_rng(0, 0))
    assert np.array_equal(res.frames, again.frames)
    with pytest.raises(ValueError, match='engine'):
        plant.PlantConfig(engine='gpu')
