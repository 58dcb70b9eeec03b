"""Tests of the coaxial melt-pool renderer (pbf_core.render)."""

import math

import numpy as np
from pbf_core import meltpool
from pbf_core import render as rd
import pytest


@pytest.fixture(scope='module')
def quiet():
    return rd.FrameRenderer(rd.RenderConfig(noise=rd.NoiseModel.off()))


@pytest.fixture(scope='module')
def noisy():
    return rd.FrameRenderer()


def _frames(renderer, seed, n=50, power=250.0, background=150.0):
    rng = np.random.default_rng(seed)
    return np.array([renderer.render(power, 800.0, 0.3, background, (20.0, -5.0), rng=rng)
                     for _ in range(n)])


def test_frame_shape_and_dtype(noisy):
    frame = noisy.render(250.0, 800.0, 0.0, 150.0, rng=np.random.default_rng(0))
    assert frame.shape == (64, 64)
    assert frame.dtype == np.uint8


def test_determinism_same_seed_bit_identical(noisy):
    a = _frames(noisy, 7)
    b = _frames(rd.FrameRenderer(), 7)   # a fresh renderer, same seed
    assert np.array_equal(a, b)
    c = _frames(noisy, 8)
    assert not np.array_equal(a, c)


def test_noise_needs_rng(noisy):
    with pytest.raises(ValueError, match='rng'):
        noisy.render(250.0, 800.0, 0.0, 150.0)


def test_calibration_nominal_area(quiet, noisy):
    assert rd.melt_pool_area(quiet, 250.0) == 40
    frame = quiet.render(250.0, 800.0, 0.0, rd.NOMINAL_INTERIOR_BACKGROUND)
    assert meltpool.area(frame)[0] == 40
    cal = rd.calibrate_exposure()
    assert cal.camera.exposure == pytest.approx(rd.DEFAULT_EXPOSURE, rel=1e-6)
    # with noise and jitter the mean stays near the paper's 40 px
    areas = meltpool.area(_frames(noisy, 3, n=400, background=rd.NOMINAL_INTERIOR_BACKGROUND))
    assert 36.0 < areas.mean() < 46.0
    assert areas.std() > 1.0


def test_area_monotonic_in_power(quiet):
    powers = np.arange(150.0, 351.0, 10.0)
    areas = [rd.melt_pool_area(quiet, p, 800.0, 0.3, 150.0) for p in powers]
    assert all(b >= a for a, b in zip(areas, areas[1:]))
    assert areas[-1] > 2 * areas[0]
    coarse = [rd.melt_pool_area(quiet, p, 800.0, 0.3, 150.0) for p in (150, 200, 250, 300, 350)]
    assert all(b > a for a, b in zip(coarse, coarse[1:]))


def test_gain_near_nominal(quiet, noisy):
    # noise-free secant 200-300 W at a fixed background (docstring: ~0.25 px/W)
    g = (rd.melt_pool_area(quiet, 300.0) - rd.melt_pool_area(quiet, 200.0)) / 100.0
    assert 0.18 < g < 0.4
    # the noisy mean (jitter smooths the pixel steps)
    lo = meltpool.area(_frames(noisy, 11, n=300, power=225.0)).mean()
    hi = meltpool.area(_frames(noisy, 11, n=300, power=275.0)).mean()
    assert (hi - lo) / 50.0 > 0.18


def test_area_rises_with_preheat(quiet):
    areas = [rd.melt_pool_area(quiet, 250.0, 800.0, 0.3, bg) for bg in (0, 200, 400, 800, 1200)]
    assert all(b > a for a, b in zip(areas, areas[1:]))
    # Rosenthal: the pool length scales as 1 / (T_th - T_bg)
    renderer = quiet
    t_th = renderer.threshold_rise()
    assert 1700.0 - 293.15 < t_th < 3000.0


def test_saturation_and_dark(quiet):
    frame = quiet.render(250.0, 800.0, 0.0, 150.0)
    assert frame.max() == 255
    assert (frame == 255).sum() < (frame >= 100).sum()
    hot = quiet.render(250.0, 800.0, 0.0, 1.0e4)      # everything above the full well
    assert np.all(hot == 255)
    dark = quiet.render(0.0, 800.0, 0.0, 0.0)          # laser off, cold part
    assert np.all(dark == round(quiet.config.camera.black_level))
    big = quiet.render(1.0e4, 800.0, 0.0, 0.0)         # no wrap-around of uint8
    assert big.max() == 255 and big.min() >= 1


def test_no_noise_exact_chain(quiet):
    rng = np.random.default_rng(5)
    state = rng.bit_generator.state
    cam = quiet.config.camera
    for power, bg, grad in ((250.0, 150.0, (0.0, 0.0)), (320.0, 400.0, (150.0, -80.0))):
        frame = quiet.render(power, 800.0, 0.3, bg, grad, rng=rng)
        assert np.array_equal(frame, quiet.render(power, 800.0, 0.3, bg, grad))
        t = quiet.temperature(power, 800.0, 0.3, bg, grad).astype(np.float64)
        # the chain evaluated directly (no lookup table), float64
        e = cam.electrons_per_radiance() * rd.band_radiance(cam.ambient + t, cam.band,
                                                            cam.emissivity)
        dn = cam.black_level + cam.dn_per_electron * np.minimum(e, cam.full_well)
        ref = np.floor(np.clip(dn, 0.0, 255.0) + 0.5)
        near_edge = np.abs(dn - np.floor(dn) - 0.5) < 1e-3
        assert np.array_equal(frame[~near_edge], ref[~near_edge].astype(np.uint8))
        assert near_edge.sum() < 5
    assert rng.bit_generator.state == state    # noise-free mode draws nothing


def test_rosenthal_kernel_closed_form(quiet):
    pool = quiet.config.pool
    ker = quiet.kernel(800.0, 0.0)
    # far pixel: the pixel average equals the closed form to a fraction of a percent
    i, j = 31, 5                                # 26.5 px behind the spot, on the axis
    u = (j - 31.5) * 0.02e-3
    w = (i - 31.5) * 0.02e-3
    r = math.hypot(u, w)
    v = 0.8
    g = math.exp(-v * (u + r) / (2 * pool.diffusivity)) / (2 * math.pi * pool.conductivity * r)
    assert ker[i, j] == pytest.approx(pool.absorptivity * g, rel=5e-3)


def test_orientation_tail_behind_spot(quiet):
    for ang, axis, sign in ((0.0, 1, -1), (math.pi, 1, 1), (math.pi / 2, 0, -1)):
        frame = quiet.render(250.0, 800.0, ang, 150.0)
        rows, cols = np.nonzero(frame >= 100)
        c = (rows.mean() - 31.5, cols.mean() - 31.5)
        assert sign * c[axis] > 1.0
    scan = rd.FrameRenderer(rd.RenderConfig(orientation='scan', noise=rd.NoiseModel.off()))
    assert np.array_equal(scan.render(250.0, 800.0, 0.0, 150.0),
                          scan.render(250.0, 800.0, 2.0, 150.0))


def test_gradient_and_patch_background(quiet):
    flat = rd.melt_pool_area(quiet, 250.0, 800.0, 0.0, 150.0)
    # hotter ahead of the pool (+x for direction 0): at the spot the same, more area ahead
    ahead = rd.melt_pool_area(quiet, 250.0, 800.0, 0.0, 150.0, (2000.0, 0.0))
    assert ahead != flat
    patch = np.full((64, 64), 150.0)
    assert np.array_equal(quiet.render(250.0, 800.0, 0.0, patch),
                          quiet.render(250.0, 800.0, 0.0, 150.0))
    with pytest.raises(ValueError):
        quiet.render(250.0, 800.0, 0.0, np.zeros((3, 3)))


def test_eagar_tsai_source():
    cfg = rd.RenderConfig(pool=rd.MeltPoolSource(source='eagar_tsai'), noise=rd.NoiseModel.off())
    et = rd.FrameRenderer(cfg)
    ker = et.kernel(800.0, 0.0)
    ros = rd.FrameRenderer(rd.RenderConfig(noise=rd.NoiseModel.off())).kernel(800.0, 0.0)
    assert np.isfinite(ker).all()
    assert ker.max() < ros.max()                   # the Gaussian removes the singularity
    assert ker[31, 5] == pytest.approx(ros[31, 5], rel=0.05)   # same far field
    areas = [rd.melt_pool_area(et, p, background=150.0) for p in (150, 250, 350)]
    assert areas[0] < areas[1] < areas[2]


def test_spatter_and_jitter_present():
    cfg = rd.RenderConfig(noise=rd.NoiseModel(spatter_rate=1.0, power_jitter=0.0,
                                              position_jitter=0.0))
    ren = rd.FrameRenderer(cfg)
    rng = np.random.default_rng(2)
    frames = np.array([ren.render(0.0, 800.0, 0.0, 0.0, rng=rng) for _ in range(50)])
    assert (frames.reshape(50, -1).max(axis=1) > 60).mean() > 0.8


def test_invalid_options():
    with pytest.raises(ValueError, match='orientation'):
        rd.RenderConfig(orientation='camera')
    with pytest.raises(ValueError, match='source'):
        rd.MeltPoolSource(source='goldak')
    with pytest.raises(ValueError):
        rd.CameraModel(band=(950.0, 800.0))
