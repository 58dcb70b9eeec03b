"""Tests of the simulated plant (pbf_core.plant)."""

from dataclasses import replace
import math

import numpy as np
from pbf_core import geometry, jobfile, meltpool, plant, regions, scanpath
from pbf_core import render as rd
from pbf_core.thermal import ThermalModel
import pytest
from shapely.geometry import box

# coarse but physical: 0.2 mm elements, 12 layers (0.48 mm) deep
COARSE = plant.PlantConfig(mesh_size=0.2, window_layers=12)
QUIET = plant.PlantConfig(mesh_size=0.2, window_layers=12,
                          render=rd.RenderConfig(noise=rd.NoiseModel.off()),
                          dtype='float64')      # compared with the core model to 1e-9


def _block(width=4.0, height=3.0):
    sec = box(0.0, 0.0, width, height)
    return geometry.Part(name='block', num_layers=20, layer_thickness=0.04, hatch_angle=0.0,
                         layer_rotation=0.0, footprint=(0.0, 0.0, width, height),
                         section_at=lambda z: sec)


def _job(tracks, power=250.0, jump_speed=2000.0, **delays):
    """Build a job of straight tracks ``[(start, end), ...]`` joined by jumps."""
    profiles = {'mark': jobfile.VelocityProfile('mark', 800.0, **delays),
                'jump': jobfile.VelocityProfile('jump', jump_speed, **delays)}
    styles = {'p': jobfile.SegmentStyle('p', 'mark', power),
              'jump': jobfile.SegmentStyle('jump', 'jump', 0.0)}
    ends, st = [], []
    for i, (a, b) in enumerate(tracks):
        if i:
            ends.append(a)
            st.append('jump')
        ends.append(b)
        st.append('p')
    path = jobfile.JobPath('hatch', np.asarray(tracks[0][0], float), np.asarray(ends, float), st)
    return jobfile.ScanJob(layer_num=0, layer_thickness=0.04, velocity_profiles=profiles,
                           segment_styles=styles, paths=[path])


TWO_TRACKS = [((0.5, 1.5), (3.5, 1.5)), ((3.5, 1.7), (0.5, 1.7))]


def _core_model(part, state, cfg):
    """Build the core model of layer 0's window by hand, with the plant's z cells."""
    cells = cfg.cells
    mask = plant.window_mask(part, 0, state.origin, state.shape, cfg.mesh_size, cells)
    thickness = None if set(cells) == {1} else 0.04 * np.array(cells[::-1], dtype=float)
    return ThermalModel(state.shape, (0.2, 0.2, 0.04), 1 / 2000.0, mask=mask,
                        powder_mode='excluded', absorptivity=cfg.absorptivity,
                        origin=state.origin, thickness=thickness)


def test_determinism_bit_identical():
    part = _block()
    job = _job(TWO_TRACKS)
    runs = [plant.simulate_layer(job, plant.new_build(part, COARSE), COARSE,
                                 np.random.default_rng(s)) for s in (4, 4, 5)]
    assert runs[0].frames.dtype == np.uint8 and runs[0].frames.shape[1:] == (64, 64)
    assert np.array_equal(runs[0].frames, runs[1].frames)
    assert not np.array_equal(runs[0].frames, runs[2].frames)
    assert np.array_equal(runs[0].background, runs[2].background)   # physics is noise-free


def test_single_track_state_is_the_core_model():
    part = _block()
    job = _job(TWO_TRACKS[:1])
    state = plant.new_build(part, QUIET)
    res = plant.simulate_layer(job, state, QUIET)
    model = _core_model(part, state, QUIET)
    p = res.positions
    x = np.zeros(model.num_states)
    spot = []
    for k in range(res.num_samples):
        # the model's own masks at the middles of four parts of the interval
        h = np.mean([model.laser_mask(p[k] + (j + 0.5) / 4 * (p[k + 1] - p[k]))
                     for j in range(4)], axis=0)
        x = model.step(x, h, 250.0)
        spot.append(model.point_vector(p[k + 1]) @ x)
    scale = np.abs(x).max()
    assert np.max(np.abs(res.state - x)) <= 1e-9 * scale
    assert np.max(np.abs(res.spot_temperature - spot)) <= 1e-9 * scale
    assert np.all(res.background == 0.0)       # one track: nothing earlier to carry


def test_background_is_the_model_field_of_earlier_tracks():
    cfg = plant.PlantConfig(mesh_size=0.2, window_layers=12, mask_subsamples=1,
                            jump_cooling=False, dtype='float64')
    part = _block()
    job = _job(TWO_TRACKS)
    state = plant.new_build(part, cfg)
    res = plant.simulate_layer(job, state, cfg, np.random.default_rng(0))
    inp = plant.layer_inputs(job, cfg)
    model = _core_model(part, state, cfg)
    first = inp.sub_track[:, 0] == 0          # deposits of track 0 (the core model's input)
    x = np.zeros(model.num_states)
    second = inp.track[1:] == 1
    ref = []
    for k in range(res.num_samples):
        u = 250.0 if first[k] else 0.0
        x = model.step(x, model.laser_mask(inp.sub_positions[k, 0]), u)
        top = x[model.top_indices].reshape(model.shape[:2], order='F')
        # bilinear over the solid top elements at p(k+1) (interior: all four are solid)
        fx = (res.positions[k + 1, 0] - state.origin[0]) / 0.2 - 0.5
        fy = (res.positions[k + 1, 1] - state.origin[1]) / 0.2 - 0.5
        i, j = int(math.floor(fx)), int(math.floor(fy))
        tx, ty = fx - i, fy - j
        ref.append((1 - tx) * (1 - ty) * top[i, j] + tx * (1 - ty) * top[i + 1, j]
                   + (1 - tx) * ty * top[i, j + 1] + tx * ty * top[i + 1, j + 1])
    ref = np.array(ref)
    assert second.sum() > 5 and ref[second].min() > 10.0
    np.testing.assert_allclose(res.background[second], ref[second], rtol=0, atol=1e-9 * ref.max())


def test_jump_time_and_scan_time():
    job = _job(TWO_TRACKS, jump_speed=1000.0)
    inp = plant.layer_inputs(job, COARSE)
    assert inp.scan_time == pytest.approx(6.0 / 800.0 + 0.2 / 1000.0)
    assert inp.idle.sum() == pytest.approx(0.2 / 1000.0)
    assert np.count_nonzero(inp.idle) == 1
    assert set(np.unique(inp.track)) == {0, 1}


def test_scanner_delays_are_laser_off_time():
    # RTC timing: mark delay - laser-off delay + jump + jump delay + laser-on delay.
    d = {'mark_delay': 100.0, 'laser_off_delay': 30.0, 'jump_delay': 250.0,
         'laser_on_delay': 40.0, 'polygon_delay': 50.0}
    gap = (100.0 - 30.0 + 250.0 + 40.0) * 1e-6 + 0.2 / 1000.0
    inp = plant.layer_inputs(_job(TWO_TRACKS, jump_speed=1000.0, **d), COARSE)
    assert inp.scan_time == pytest.approx(6.0 / 800.0 + gap, rel=1e-12)
    assert inp.idle.sum() == pytest.approx(gap, rel=1e-12)
    assert np.count_nonzero(inp.idle) == 1
    # An implicit jump (two paths, no jump segment) takes the delays but no travel time.
    job = _job(TWO_TRACKS[:1], **d)
    job.paths.append(jobfile.JobPath('hatch', np.array(TWO_TRACKS[1][0], float),
                                     np.array([TWO_TRACKS[1][1]], float), ['p']))
    assert plant.layer_inputs(job, COARSE).idle.sum() == pytest.approx(360e-6, rel=1e-12)
    # A laser-off delay longer than everything else leaves no negative gap.
    late = {**d, 'laser_off_delay': 5000.0}
    assert plant.layer_inputs(_job(TWO_TRACKS, **late), COARSE).idle.sum() == 0.0


def test_short_turnarounds_are_counted():
    plan = scanpath.plan_layer(geometry.prism(), 0)
    table = np.full(plan.num_voxels, 250.0)
    short, turns, shortest = plant.short_turnarounds(jobfile.build_job(plan, table))
    # default delays: 100 + 200 us plus the jump along the apex edges (0.1 mm across, 0.05 mm
    # along the edge: 0.112 mm at 2000 mm/s), at every turnaround
    jump = math.hypot(0.1, 0.05) / 2000.0
    assert short == 0 and turns == len(plan.vectors.starts) - 1
    assert shortest == pytest.approx(300e-6 + jump, rel=1e-4)
    zero = dict.fromkeys(jobfile.DELAY_FIELDS, 0.0)
    short, turns, shortest = plant.short_turnarounds(jobfile.build_job(plan, table,
                                                                       delays=zero))
    assert short == turns > 0 and shortest == pytest.approx(jump, rel=1e-3)
    assert plant.short_turnarounds(_job(TWO_TRACKS[:1])) == (0, 0, math.inf)


def _region_means(part, config, delays=None):
    """Edge, interior and short-track means of prism layer 0 (0.5 mm voxels)."""
    params = scanpath.ScanParams(voxel_size=0.5)
    res = plant.run_layers(part, 1, config, scan_params=params, delays=delays)[0]
    plan = scanpath.plan_layer(part, 0, params)
    q = plan.average_operator()
    counts = np.asarray((q != 0).sum(axis=1)).ravel()
    y = np.where(counts > 0, q @ meltpool.area(res.frames), np.nan)
    shape = (plan.grid.ny, plan.grid.nx)
    masks = regions.region_masks(counts.reshape(shape) > 0, plan.hatch_angle)
    return {k: float(np.nanmean(y.reshape(shape)[masks[k]]))
            for k in ('edge', 'interior', 'short')}


def test_hot_regions_converge_with_the_mesh_given_scanner_delays():
    # Mesh refinement (0.2 -> 0.1 mm) as the independent check of the hot regions. With the
    # default delays the laser is off 356 us between tracks and the maps agree within 5 %;
    # with none (56 us jumps) the next track starts beside the previous one's still-hot end
    # and the 0.1 mm mesh's edges run more than twice as hot: a regime the plant's
    # mesh-plus-moving-source split does not resolve, hence the default delays.
    part = geometry.prism()
    fine = plant.PlantConfig(mesh_size=0.1)
    coarse_d, fine_d = _region_means(part, plant.PlantConfig()), _region_means(part, fine)
    for k in ('edge', 'interior', 'short'):
        assert fine_d[k] == pytest.approx(coarse_d[k], rel=0.05), (k, coarse_d, fine_d)
    zero = dict.fromkeys(jobfile.DELAY_FIELDS, 0.0)
    coarse_0 = _region_means(part, plant.PlantConfig(), zero)
    fine_0 = _region_means(part, fine, zero)
    assert fine_0['edge'] > 2.0 * coarse_0['edge'] and coarse_0['edge'] > coarse_d['edge']


def _layer_maps(part, layers, config, params):
    """Return the per-voxel mean area of each layer (NaN where no sample)."""
    results = plant.run_layers(part, layers, config, power=250.0, seed=1, scan_params=params)
    maps, plans = [], []
    for lay, res in enumerate(results):
        plan = scanpath.plan_layer(part, lay, params)
        q = plan.average_operator()
        area = meltpool.area(res.frames)
        counts = np.asarray((q != 0).sum(axis=1)).ravel()
        m = np.where(counts > 0, q @ area, np.nan)
        maps.append(m.reshape(plan.grid.ny, plan.grid.nx))
        plans.append(plan)
    return maps, plans, results


def test_prism_edges_and_short_tracks_run_hot():
    part = geometry.prism()
    params = scanpath.ScanParams(voxel_size=0.5)
    maps, plans, results = _layer_maps(part, 10, COARSE, params)   # layers 1-10 (1-based)
    stack = np.array(maps)
    seen = np.isfinite(stack).any(axis=0)
    mean = np.full(seen.shape, np.nan)
    mean[seen] = np.nanmean(stack[:, seen], axis=0)
    solid = seen
    edge = regions.edge_mask(solid)
    inner = regions.interior_mask(solid, depth=3)
    xc = plans[0].grid.centres()[:, 0].reshape(solid.shape)
    short = solid & (xc > 9.0)                  # the rightmost ten tracks (apex)
    interior = mean[inner & (xc < 9.0)].mean()
    assert 30.0 < interior < 50.0               # calibrated near the paper's 40 px
    assert mean[edge].mean() >= 1.15 * interior
    assert mean[short].mean() > interior
    assert all(r.num_samples == results[0].num_samples for r in results)


def test_half_ellipsoid_layer_mean_follows_track_length():
    part = geometry.half_ellipsoid()
    params = scanpath.ScanParams()
    layers = 5                                  # 0, 67, 134, 21, 88 degrees
    results = plant.run_layers(part, layers, COARSE, power=250.0, seed=2, scan_params=params)
    means, lengths = [], []
    for lay, res in enumerate(results):
        plan = scanpath.plan_layer(part, lay, params)
        means.append(meltpool.area(res.frames).mean())
        lengths.append(plan.hatch_length / len(plan.vectors.starts))
    order_len = np.argsort(np.argsort(lengths))
    order_area = np.argsort(np.argsort(means))
    rho = np.corrcoef(order_len, order_area)[0, 1]  # Spearman rank correlation
    assert rho <= -0.8 + 1e-12                  # longer tracks, cooler layer (4 of 5 ranks)
    assert means[int(np.argmin(lengths))] > means[int(np.argmax(lengths))]


def test_area_monotonic_in_power_at_interior_spot():
    part = _block(4.0, 4.0)
    tracks = []
    for i in range(12):
        y = 1.4 + 0.1 * i
        tracks.append(((0.5, y), (3.5, y)) if i % 2 == 0 else ((3.5, y), (0.5, y)))
    areas, bgs = [], []
    for p in (150.0, 200.0, 250.0, 300.0, 350.0):
        res = plant.simulate_layer(_job(tracks, power=p), plant.new_build(part, QUIET), QUIET)
        pos = res.positions[1:]
        spot = int(np.argmin(np.hypot(pos[:, 0] - 2.0, pos[:, 1] - 2.4)))
        areas.append(meltpool.area(res.frames[spot - 2:spot + 3]).mean())
        bgs.append(res.background[spot])
    assert all(b > a for a, b in zip(areas, areas[1:]))
    assert all(b > a for a, b in zip(bgs, bgs[1:]))   # the background is the model's, ~P
    gain = (areas[3] - areas[1]) / 100.0
    assert gain >= 0.2                              # px/W near 250 W


def test_recoat_assumption_2_and_finite_cooling():
    part = _block()
    job = _job(TWO_TRACKS)
    state = plant.new_build(part, QUIET)
    res = plant.simulate_layer(job, state, QUIET)
    nxt = plant.recoat(state, res, QUIET)
    assert nxt.layer == 1 and not nxt.x.any()
    cfg = plant.PlantConfig(mesh_size=0.2, window_layers=12, recoat_time=0.5,
                            render=QUIET.render)
    warm = plant.recoat(state, res, cfg)
    n12 = state.shape[0] * state.shape[1]
    assert warm.x.max() > 0.0
    assert warm.x.max() < 0.2 * res.state.max()
    assert np.all(warm.x[-n12:] < res.state[-n12:].max())


def test_invalid_config():
    with pytest.raises(ValueError, match='mask_kind'):
        plant.PlantConfig(mask_kind='line')
    with pytest.raises(ValueError, match='window_layers'):
        plant.PlantConfig(window_layers=0)


def test_float32_state_is_the_float64_one():
    # the reference loop in single precision against its exact (float64) arithmetic
    part = _block()
    job = _job(TWO_TRACKS)
    runs = []
    for dtype in ('float32', 'float64'):
        cfg = replace(QUIET, dtype=dtype, engine='reference')
        runs.append(plant.simulate_layer(job, plant.new_build(part, cfg), cfg))
    scale = np.abs(runs[1].state).max()
    assert runs[0].state.dtype == np.float64
    np.testing.assert_allclose(runs[0].state, runs[1].state, rtol=0, atol=1e-5 * scale)
    np.testing.assert_allclose(runs[0].background, runs[1].background, rtol=0,
                               atol=1e-5 * scale)
    assert np.mean(runs[0].frames != runs[1].frames) < 1e-3
    with pytest.raises(ValueError, match='dtype'):
        plant.PlantConfig(dtype='float16')
