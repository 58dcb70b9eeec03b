"""Tests of pbf_core.geometry: the paper's parts and STL slicing."""

import math

import numpy as np
from pbf_core import geometry
import pytest
import trimesh


def test_prism_section_is_constant_triangle():
    part = geometry.prism()
    assert part.num_layers == 50
    assert part.layer_thickness == pytest.approx(0.04)
    assert part.hatch_angle == 90.0 and part.layer_rotation == 0.0
    first = part.section(0)
    assert first.area == pytest.approx(50.0)
    assert first.bounds == pytest.approx((0.0, -5.0, 10.0, 5.0))
    for layer in (1, 17, part.num_layers - 1):
        assert part.section(layer).equals(first)
    # Base on the left along y at x = 0, apex 10 mm to the right.
    xs, ys = np.asarray(first.geoms[0].exterior.coords).T
    assert sorted(zip(xs[:-1].round(9), ys[:-1].round(9))) == [(0, -5), (0, 5), (10, 0)]


def test_half_ellipsoid_sections_follow_the_ellipsoid():
    part = geometry.half_ellipsoid()
    assert part.num_layers == 100
    assert part.layer_rotation == 67.0
    for layer in (0, 40, 99):
        z = (layer + 0.5) * 0.04
        expected = math.pi * 6.0 * 4.0 * (1.0 - (z / 4.0) ** 2)
        assert part.section(layer).area == pytest.approx(expected, rel=1e-3)
        assert part.layer_z(layer) == pytest.approx(z)
    assert part.largest_layer() == 0
    assert part.section(0).bounds == pytest.approx((-6.0, -4.0, 6.0, 4.0), abs=1e-3)
    assert part.footprint == (-6.0, -4.0, 6.0, 4.0)


def test_layer_thickness_sets_layer_count():
    assert geometry.half_ellipsoid(layer_thickness=0.05).num_layers == 80
    assert geometry.make_part('prism', layer_thickness=0.1).num_layers == 20


def test_layer_out_of_range_and_unknown_part_raise():
    part = geometry.prism()
    with pytest.raises(ValueError, match='out of range'):
        part.section(part.num_layers)
    with pytest.raises(ValueError, match='prism'):
        geometry.make_part('cube')
    with pytest.raises(ValueError, match='layer_thickness'):
        geometry.prism(layer_thickness=0.0)


def test_stl_box_is_sliced_with_trimesh(tmp_path):
    mesh = trimesh.creation.box(extents=[4.0, 3.0, 2.0])
    mesh.apply_translation([1.0, 2.0, 1.0])  # z from 0 to 2
    path = tmp_path / 'box.stl'
    mesh.export(path)
    part = geometry.make_part(str(path))
    assert part.num_layers == 50
    assert part.footprint == pytest.approx((-1.0, 0.5, 3.0, 3.5))
    for layer in (0, 25, 49):
        sec = part.section(layer)
        assert sec.area == pytest.approx(12.0, rel=1e-9)
        assert sec.bounds == pytest.approx((-1.0, 0.5, 3.0, 3.5))


def test_stl_with_hole_gives_section_with_hole(tmp_path):
    mesh = trimesh.creation.annulus(r_min=1.0, r_max=3.0, height=1.0, sections=128)
    mesh.apply_translation([0.0, 0.0, 0.5])
    path = tmp_path / 'ring.stl'
    mesh.export(path)
    part = geometry.stl_part(path, layer_thickness=0.25)
    assert part.num_layers == 4
    sec = part.section(1)
    assert sec.area == pytest.approx(math.pi * (9.0 - 1.0), rel=2e-3)
    assert len(sec.geoms) == 1 and len(sec.geoms[0].interiors) == 1
    assert not sec.contains(geometry.Polygon([(-0.5, -0.5), (0.5, -0.5), (0.5, 0.5)]))


def test_part_spec_problem(tmp_path):
    from pbf_core.geometry import part_spec_problem
    stl = tmp_path / 'part.stl'
    stl.write_text('solid x\nendsolid x\n')
    assert part_spec_problem('prism') is None and part_spec_problem('half_ellipsoid') is None
    assert part_spec_problem(stl) is None
    problem = part_spec_problem(tmp_path / 'missing.stl')
    assert 'prism, half_ellipsoid' in problem and 'missing.stl' in problem
