"""Tests of pbf_core.scanpath: hatching, camera-rate sampling and voxel sample sets."""

import numpy as np
from pbf_core import geometry, operators, scanpath
from pbf_core.grid import VoxelGrid
import pytest
import shapely
from shapely.geometry import MultiPolygon, Polygon


@pytest.fixture(scope='module')
def ellipsoid():
    return geometry.half_ellipsoid()


@pytest.fixture(scope='module')
def prism():
    return geometry.prism()


def _coverage(plan, section):
    h = plan.params.hatch_spacing
    lines = shapely.MultiLineString([[tuple(a), tuple(b)] for a, b in
                                     zip(plan.vectors.starts, plan.vectors.ends)])
    band = lines.buffer(h / 2.0, cap_style='flat')
    return band.intersection(section).area / section.area


@pytest.mark.parametrize('layer', [0, 30, 60])
def test_hatch_covers_ellipsoid_section(ellipsoid, layer):
    plan = scanpath.plan_layer(ellipsoid, layer)
    section = ellipsoid.section(layer)
    assert plan.hatch_length * plan.params.hatch_spacing == pytest.approx(section.area, rel=0.02)
    assert _coverage(plan, section) > 0.98


def test_hatch_covers_prism_and_tracks_shorten_to_apex(prism):
    plan = scanpath.plan_layer(prism, 0)
    section = prism.section(0)
    assert plan.hatch_length * 0.1 == pytest.approx(section.area, rel=0.02)
    assert _coverage(plan, section) > 0.98
    v = plan.vectors
    d = v.ends - v.starts
    np.testing.assert_allclose(d[:, 0], 0.0, atol=2e-5)  # along y (clipper grid 1e-5 mm)
    x = v.starts[:, 0]
    assert np.all(np.diff(x) > 0)  # rastered from the base (x = 0) to the apex
    np.testing.assert_allclose(np.diff(x), 0.1, atol=1e-4)
    assert np.all(np.diff(v.lengths) < 0)  # tracks shorten towards the apex
    assert np.all(np.sign(d[::2, 1]) == 1) and np.all(np.sign(d[1::2, 1]) == -1)  # serpentine


def test_prism_path_is_identical_every_layer(prism):
    a = scanpath.plan_layer(prism, 0)
    b = scanpath.plan_layer(prism, 23)
    np.testing.assert_array_equal(a.vectors.starts, b.vectors.starts)
    np.testing.assert_array_equal(a.positions, b.positions)
    assert a.grid == b.grid


def test_unidirectional_option(prism):
    plan = scanpath.plan_layer(prism, 0, scanpath.ScanParams(serpentine=False))
    dy = plan.vectors.ends[:, 1] - plan.vectors.starts[:, 1]
    assert np.all(dy > 0)


def test_successive_layers_rotate_by_set_angle(ellipsoid):
    angles = []
    for layer in range(5):
        plan = scanpath.plan_layer(ellipsoid, layer)
        d = plan.vectors.ends - plan.vectors.starts
        measured = np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 180.0
        # Clipping snaps coordinates to 1e-5 mm: a few 1e-3 degrees on the shortest tracks.
        long_ = plan.vectors.lengths > 1.0
        assert np.all(np.abs((measured[long_] - plan.hatch_angle + 90) % 180 - 90) < 1e-3)
        angles.append(plan.hatch_angle)
    np.testing.assert_allclose(np.diff(angles) % 180.0, 67.0)
    assert angles[0] == 0.0
    fixed = scanpath.ScanParams(hatch_angle=30.0, layer_rotation=10.0)
    assert scanpath.plan_layer(ellipsoid, 3, fixed).hatch_angle == pytest.approx(60.0)


def test_grid_is_fixed_for_the_build(ellipsoid):
    grids = {scanpath.plan_layer(ellipsoid, layer).grid for layer in (0, 50, 99)}
    assert len(grids) == 1
    grid = grids.pop()
    assert grid == VoxelGrid(-7.0, -5.0, 1.0, 14, 10)
    xmin, ymin, xmax, ymax = grid.bounds
    assert xmin <= -6.0 - 1.0 and xmax >= 6.0 + 1.0 and ymin <= -5.0 and ymax >= 5.0


def test_samples_spaced_by_speed_over_rate(ellipsoid):
    params = scanpath.ScanParams(speed=800.0, sample_rate=2000.0)
    plan = scanpath.plan_layer(ellipsoid, 0, params)
    assert params.sample_spacing == pytest.approx(0.4)
    s = plan.samples
    np.testing.assert_allclose(np.diff(s.arc), 0.4, rtol=0, atol=1e-9)
    assert plan.num_samples == int(np.floor(plan.mark_length / 0.4 + 1e-9))
    same = s.vector[1:] == s.vector[:-1]
    step = np.hypot(*np.diff(s.positions, axis=0).T)
    np.testing.assert_allclose(step[same], 0.4, atol=1e-9)
    assert np.array_equal(s.positions[0], plan.vectors.starts[0])
    # Samples lie on their vectors.
    a, b = plan.vectors.starts[s.vector], plan.vectors.ends[s.vector]
    cross = (b - a)[:, 0] * (s.positions - a)[:, 1] - (b - a)[:, 1] * (s.positions - a)[:, 0]
    assert np.abs(cross).max() < 1e-9


def test_restart_sampling_starts_every_mark_run(prism):
    params = scanpath.ScanParams(sampling='restart')
    plan = scanpath.plan_layer(prism, 0, params)
    s = plan.samples
    v = plan.vectors
    runs = plan.runs
    assert runs[-1] == len(v.starts) - 1  # every hatch track is its own run (jumps between)
    for r in (0, 5, len(v.starts) - 1):
        idx = np.flatnonzero(s.vector == r)
        np.testing.assert_array_equal(s.positions[idx[0]], v.starts[r])
        np.testing.assert_allclose(np.hypot(*np.diff(s.positions[idx], axis=0).T), 0.4)
        assert len(idx) == int(np.floor(v.lengths[r] / 0.4 + 1e-9)) + 1
    assert plan.num_samples == len(s.positions) - 1


def _example4_plan(mode='carry'):
    # Mesh element = 1, sample distance 2 elements, hatch spacing 2, voxel = 3 elements.
    pts = np.array([(0.5, 0.5), (5.5, 0.5), (5.5, 2.5), (0.5, 2.5), (0.5, 4.5), (5.5, 4.5),
                    (5.5, 5.5)])
    samples = scanpath.sample_marks(pts[:-1], pts[1:], 2.0, mode)
    grid = VoxelGrid(0.0, 0.0, 3.0, 2, 2)
    voxel = grid.voxel_of(samples.positions)
    return samples, scanpath.sample_sets_from_voxels(voxel, grid.num_voxels)


def test_example4_sample_sets_and_operators():
    samples, sets = _example4_plan()
    assert len(samples.positions) == 11  # p(0..10), N_t = 10
    assert [s.tolist() for s in sets] == [[0, 1, 5, 6], [2, 3, 4], [7, 8], [9, 10]]
    q = operators.average_operator(sets, 10).toarray()
    expected_q = np.zeros((4, 10))
    expected_q[0, [0, 4, 5]] = 1 / 3
    expected_q[1, [1, 2, 3]] = 1 / 3
    expected_q[2, [6, 7]] = 1 / 2
    expected_q[3, [8, 9]] = 1 / 2
    np.testing.assert_allclose(q, expected_q)  # Eq. ExQ
    p = operators.lookup_operator(sets, 10, mode='backward').toarray()
    expected_p = np.array([[1, 1, 0, 0, 0, 1, 1, 0, 0, 0], [0, 0, 1, 1, 1, 0, 0, 0, 0, 0],
                           [0, 0, 0, 0, 0, 0, 0, 1, 1, 0], [0, 0, 0, 0, 0, 0, 0, 0, 0, 1]]).T
    np.testing.assert_array_equal(p, expected_p)  # Eq. ExP


@pytest.mark.parametrize('part_name', ['prism', 'half_ellipsoid'])
def test_every_sample_in_exactly_one_voxel(part_name):
    part = geometry.make_part(part_name)
    plan = scanpath.plan_layer(part, 0)
    assert len(plan.sample_sets) == plan.num_voxels
    allidx = np.sort(np.concatenate(plan.sample_sets))
    np.testing.assert_array_equal(allidx, np.arange(plan.num_samples + 1))
    for i, members in enumerate(plan.sample_sets):
        if len(members):
            assert np.all(plan.grid.voxel_of(plan.positions[members]) == i)
    q = plan.average_operator()
    assert q.shape == (plan.num_voxels, plan.num_samples)


def test_section_with_hole_and_contours():
    square = Polygon([(0, 0), (8, 0), (8, 8), (0, 8)], holes=[[(3, 3), (5, 3), (5, 5), (3, 5)]])
    vec = scanpath.hatch_section(MultiPolygon([square]), 0.1, 45.0)
    length = vec.lengths.sum()
    assert length * 0.1 == pytest.approx(square.area, rel=0.02)
    mids = (vec.starts + vec.ends) / 2
    hole = Polygon([(3.01, 3.01), (4.99, 3.01), (4.99, 4.99), (3.01, 4.99)])
    assert not any(hole.contains(shapely.Point(m)) for m in mids)
    with_contours = scanpath.hatch_section(MultiPolygon([square]), 0.1, 45.0, num_contours=1)
    kinds = with_contours.kinds
    assert set(kinds.tolist()) == {0, 1}
    contour_len = with_contours.lengths[kinds == 1].sum()
    assert contour_len == pytest.approx(32.0 + 8.0, rel=1e-3)  # outer + hole boundary
    # Each contour is its own path, after the single hatch path (contours_first=False).
    assert with_contours.path_index[kinds == 0].max() == 0
    assert len(set(with_contours.path_index[kinds == 1].tolist())) == 2


def test_sample_outside_grid_is_rejected(prism):
    with pytest.raises(ValueError, match='outside the voxel grid'):
        scanpath.plan_layer(prism, 0, grid=VoxelGrid(0.0, 0.0, 1.0, 3, 3))


def test_params_are_validated():
    with pytest.raises(ValueError, match='sampling'):
        scanpath.ScanParams(sampling='jitter')
    with pytest.raises(ValueError, match='speed'):
        scanpath.ScanParams(speed=-1.0)
    with pytest.raises(ValueError, match='mode'):
        scanpath.sample_marks(np.zeros((1, 2)), np.ones((1, 2)), 0.4, 'other')
