# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Tests of pbf_core.regions: edge and interior masks on the voxel grid."""

import numpy as np

from pbf_core import regions

import pytest


def test_rectangle_edge_and_interior():
    """Rectangle edge and interior."""
    part = np.zeros((12, 14), bool)
    part[1:11, 2:12] = True           # 10 x 10 square
    edge = regions.edge_mask(part)
    assert edge.sum() == 36           # ring of a 10 x 10 square
    assert not edge[~part].any()
    dist = regions.edge_distance(part)
    assert dist[~part].tolist() == [-1] * int((~part).sum())
    assert dist[1, 2] == 0 and dist[2, 3] == 1 and dist[5, 6] == 4
    inner = regions.interior_mask(part, 3)
    # at least 3 steps from the ring: the central 4 x 4 block
    assert inner.sum() == 16
    assert inner[4:8, 5:9].all()
    assert np.array_equal(regions.interior_mask(part, 0), part)
    assert np.array_equal(regions.interior_mask(part, 1), part & ~edge)


def test_grid_border_counts_as_outside():
    """Grid border counts as outside."""
    part = np.ones((5, 5), bool)
    edge = regions.edge_mask(part)
    assert edge.sum() == 16
    assert regions.interior_mask(part, 2).sum() == 1
    assert regions.interior_mask(part, 3).sum() == 0


def test_hole_makes_an_edge_and_distance_is_city_block():
    """Hole makes an edge and distance is city block."""
    part = np.ones((9, 9), bool)
    part[4, 4] = False
    dist = regions.edge_distance(part)
    assert dist[4, 3] == 0 and dist[3, 4] == 0   # neighbours of the hole
    assert dist[3, 3] == 1                       # diagonal of the hole: 4-steps
    assert dist[2, 4] == 1


def test_flat_masks_and_errors():
    """Flat masks and errors."""
    part = np.zeros((6, 7), bool)
    part[1:5, 1:6] = True
    flat = part.ravel()
    assert np.array_equal(regions.edge_mask(flat, shape=(6, 7)), regions.edge_mask(part).ravel())
    assert regions.interior_mask(flat, 1, shape=(6, 7)).shape == (42,)
    assert regions.edge_distance(np.zeros((3, 3), bool)).tolist() == [[-1] * 3] * 3
    with pytest.raises(ValueError, match='shape'):
        regions.edge_mask(flat)
    with pytest.raises(ValueError, match='voxels'):
        regions.edge_mask(flat, shape=(5, 7))
    with pytest.raises(ValueError, match='depth'):
        regions.interior_mask(part, -1)
