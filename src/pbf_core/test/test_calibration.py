"""Tests of the absorptivity curve (pbf_core.plant) and the area-curve fit (calibration)."""

from dataclasses import replace

import numpy as np
from pbf_core import calibration, geometry, plant
from pbf_core import render as rd
import pytest
from shapely.geometry import box

COARSE = plant.PlantConfig(mesh_size=0.2, window_layers=12)
TRUTH = ((150.0, 0.30), (250.0, 0.35), (350.0, 0.45))


def _block():
    sec = box(0.0, 0.0, 3.0, 2.0)
    return geometry.Part(name='block', num_layers=5, layer_thickness=0.04, hatch_angle=0.0,
                         layer_rotation=0.0, footprint=(0.0, 0.0, 3.0, 2.0),
                         section_at=lambda z: sec)


def _frames(config, power):
    return plant.run_layers(_block(), 1, config, power=power, seed=3)[0].frames


def test_absorptivity_is_absorbed_power_in_mesh_and_pool_alike():
    # Only the absorbed power eta P enters the physics: doubling eta and halving P must give
    # the very same frames (0.7 = 2 x 0.35 and 125 = 250 / 2 exactly in binary): the plant's
    # absorptivity reaches the mesh and the melt-pool source alike.
    doubled = replace(COARSE, absorptivity=0.7)
    assert doubled.render.pool.absorptivity == 0.7
    assert COARSE.render.pool.absorptivity == 0.35
    nominal = _frames(COARSE, 250.0)
    assert np.array_equal(_frames(doubled, 125.0), nominal)
    # a constant curve at 0.7 is the same plant as absorptivity 0.7 ...
    flat = replace(COARSE, absorptivity_curve=((0.0, 0.7), (400.0, 0.7)))
    assert np.array_equal(_frames(flat, 125.0), nominal)
    # ... and a curve that differs from it changes the frames
    assert not np.array_equal(_frames(replace(COARSE, absorptivity_curve=TRUTH), 150.0),
                              _frames(COARSE, 150.0))


def test_effective_power_interpolates_and_holds_the_ends():
    cfg = plant.PlantConfig(absorptivity_curve=TRUTH)
    u = np.array([0.0, 100.0, 150.0, 200.0, 250.0, 300.0, 350.0, 500.0])
    eta = np.array([0.30, 0.30, 0.30, 0.325, 0.35, 0.40, 0.45, 0.45])
    np.testing.assert_allclose(cfg.effective_power(u), u * eta / 0.35, rtol=1e-12)
    assert cfg.effective_power(250.0) == pytest.approx(250.0, rel=1e-12)
    assert plant.PlantConfig().effective_power(123.0) == 123.0


@pytest.mark.parametrize('curve, match', [
    (((250.0, 0.35),), 'at least two'),
    (((250.0, 0.35), (200.0, 0.4)), 'increasing'),
    (((250.0, 0.35), (250.0, 0.4)), 'increasing'),
    (((-1.0, 0.35), (250.0, 0.4)), 'increasing'),
    (((200.0, 0.35), (250.0, 1.2)), r'\(0, 1\]'),
    (((200.0, 0.0), (250.0, 0.3)), r'\(0, 1\]'),
    ((('a', 0.35), (250.0, 0.3)), 'pairs'),
    ((200.0, 250.0), 'pairs'),
])
def test_bad_curves_are_refused(curve, match):
    with pytest.raises(ValueError, match=match):
        plant.PlantConfig(absorptivity_curve=curve)


def test_curve_text_round_trip_and_errors():
    text = plant.format_absorptivity_curve(TRUTH)
    assert text == '150:0.3,250:0.35,350:0.45'
    assert plant.parse_absorptivity_curve(text) == TRUTH
    assert plant.parse_absorptivity_curve('  ') is None
    assert plant.parse_absorptivity_curve(' 150 : 0.3 , 250:0.35') == TRUTH[:2]
    with pytest.raises(ValueError, match="'P:eta' pairs"):
        plant.parse_absorptivity_curve('150=0.3,250:0.35')
    with pytest.raises(ValueError, match='pairs'):
        plant.parse_absorptivity_curve('150:x,250:0.35')


def test_fit_recovers_a_known_absorptivity_curve():
    # The independent truth: a plant run with a known absorptivity curve gives the "measured"
    # curve; the fit, which only sees the areas, must give that curve back.
    powers = [150.0, 200.0, 250.0, 300.0, 350.0]
    measured = calibration.interior_area_curve(powers, config=replace(
        plant.PlantConfig(), absorptivity_curve=TRUTH))
    assert np.all(np.diff(measured.areas) > 0)
    seen = []
    fit, own = calibration.absorptivity_from_area_curve(
        measured, relative=False, sweep_points=7, progress=lambda *a: seen.append(a))
    truth = np.interp(powers, [p for p, _ in TRUTH], [e for _, e in TRUTH])
    assert [p for p, _ in fit] == powers
    np.testing.assert_allclose([e for _, e in fit], truth, rtol=0.02)
    assert len(seen) == 7 and seen[-1][:2] == (6, 7)
    # the plant's own curve (constant absorptivity): interior 40-45 px at 250 W, the
    # calibrated camera, and an area elasticity of 1.3-2 (conduction; docs/design-notes.md)
    assert 38.0 < own.at(250.0) < 46.0
    assert np.all((own.elasticity()[1:-1] > 1.3) & (own.elasticity()[1:-1] < 2.0))
    # another camera (1.8 times the pixels): the relative fit sees the same shape
    scaled = calibration.AreaCurve(measured.powers, 1.8 * measured.areas)
    rel, _ = calibration.absorptivity_from_area_curve(scaled, sweep_points=7)
    np.testing.assert_allclose([e for _, e in rel], truth, rtol=0.02)
    assert dict(rel)[250.0] == 0.35
    # the fitted plant gives the measured curve
    again = calibration.interior_area_curve(powers, config=replace(
        plant.PlantConfig(), absorptivity_curve=fit))
    np.testing.assert_allclose(again.areas, measured.areas, rtol=0.03)


def test_fit_refuses_what_it_cannot_fit():
    quick = replace(COARSE, render=replace(COARSE.render, noise=rd.NoiseModel.off()))
    steep = calibration.AreaCurve([200.0, 250.0, 300.0], [1.0, 40.0, 4000.0])
    with pytest.raises(ValueError, match='outside the'):
        calibration.absorptivity_from_area_curve(steep, quick, sweep_points=3)
    curve = calibration.AreaCurve([200.0, 300.0], [30.0, 50.0])
    with pytest.raises(ValueError, match='nominal_power 350'):
        calibration.absorptivity_from_area_curve(curve, quick, nominal_power=350.0)
    with pytest.raises(ValueError, match='sweep_points'):
        calibration.absorptivity_from_area_curve(curve, quick, sweep_points=2)
    with pytest.raises(ValueError, match='> 0 px'):
        calibration.absorptivity_from_area_curve(
            calibration.AreaCurve([200.0, 300.0], [0.0, 50.0]), quick)
    with pytest.raises(ValueError, match='recoat_time'):
        calibration.interior_area_curve([250.0], config=replace(quick, recoat_time=1.0))
    with pytest.raises(ValueError, match='layer'):
        calibration.interior_area_curve([250.0], config=quick, layer=10 ** 6)


def test_area_curve_checks_and_derivatives():
    c = calibration.AreaCurve([100.0, 200.0, 400.0], [10.0, 40.0, 160.0])   # A ~ P^2
    np.testing.assert_allclose(c.elasticity(), 2.0, rtol=1e-12)
    np.testing.assert_allclose(c.gain(), [0.2, 0.4, 0.8], rtol=1e-12)
    with_zero = calibration.AreaCurve([100.0, 200.0, 400.0], [0.0, 40.0, 160.0])
    assert np.isnan(with_zero.elasticity()[0])
    assert with_zero.elasticity()[2] == pytest.approx(2.0, rel=1e-12)
    assert c.at(282.842712474619) == pytest.approx(80.0, rel=1e-9)
    with pytest.raises(ValueError, match='cannot interpolate'):
        c.at(50.0)
    for powers, areas, match in (([1.0], [1.0], 'at least two'),
                                 ([2.0, 1.0], [1.0, 2.0], 'increasing'),
                                 ([1.0, 2.0], [1.0, np.nan], 'areas'),
                                 ([1.0, 2.0], [1.0], 'equal')):
        with pytest.raises(ValueError, match=match):
            calibration.AreaCurve(powers, areas)


def test_read_area_curve(tmp_path):
    f = tmp_path / 'curve.csv'
    f.write_text('power_W,area_px\n# from the machine\n150, 20.5\n\n250,40\n350;71.0\n')
    c = calibration.read_area_curve(f)
    assert c.powers.tolist() == [150.0, 250.0, 350.0] and c.areas.tolist() == [20.5, 40.0, 71.0]
    f.write_text('150,20\n250,forty\n')
    with pytest.raises(ValueError, match=r'curve.csv:2: expected "power,area"'):
        calibration.read_area_curve(f)
    f.write_text('250,40\n150,20\n')
    with pytest.raises(ValueError, match='increasing'):
        calibration.read_area_curve(f)
    with pytest.raises(ValueError, match='cannot read'):
        calibration.read_area_curve(tmp_path / 'missing.csv')


def test_job_power_still_reaches_the_result_unchanged():
    # the result reports the commanded power (the job's), not the effective one
    cfg = replace(COARSE, absorptivity_curve=TRUTH)
    res = plant.run_layers(_block(), 1, cfg, power=300.0, seed=1)[0]
    assert np.all(res.powers == 300.0)
