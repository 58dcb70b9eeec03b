# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Tests of pbf_core.meltpool: per-frame features of mono8 stacks."""

import numpy as np

from pbf_core import meltpool

import pytest


def _disc(h, w, cy, cx, r, value=200):
    yy, xx = np.mgrid[:h, :w]
    img = np.zeros((h, w), np.uint8)
    img[(yy - cy) ** 2 + (xx - cx) ** 2 <= r * r] = value
    return img


def test_area_counts_pixels_at_or_above_threshold():
    """Area counts pixels at or above threshold."""
    img = np.zeros((64, 64), np.uint8)
    img[0, :5] = 99    # below
    img[1, :7] = 100   # exactly at the threshold: counted
    img[2, :3] = 255
    assert meltpool.area(img).tolist() == [10.0]
    assert meltpool.area(img, threshold=101).tolist() == [3.0]   # strict '> 100'
    assert meltpool.area(img, threshold=0).tolist() == [4096.0]
    assert meltpool.area(img, threshold=256).tolist() == [0.0]


def test_area_vectorised_matches_per_frame_count():
    """Area vectorised matches per frame count."""
    rng = np.random.default_rng(1)
    for shape in [(300, 64, 64), (5, 7, 9), (4, 16, 16), (0, 64, 64)]:
        frames = rng.integers(0, 256, shape, dtype=np.uint8)
        expect = [np.count_nonzero(f >= 100) for f in frames]
        got = meltpool.area(frames)
        assert got.dtype == np.float64
        assert got.tolist() == expect


def test_blob_area_rejects_detached_spatter():
    """Blob area rejects detached spatter."""
    main = _disc(64, 64, 30, 30, 6)
    spatter = main.copy()
    spatter[2:4, 60:62] = 250          # detached 4-pixel spatter
    spatter[50, 5] = 180               # single pixel
    stack = np.stack([main, spatter, np.zeros((64, 64), np.uint8)])
    area = meltpool.area(stack)
    blob = meltpool.blob_area(stack)
    assert area[1] == area[0] + 5
    assert blob[0] == area[0]
    assert blob[1] == area[0]
    assert blob.tolist()[2] == 0.0


def test_blob_area_does_not_join_frames_in_the_tiling():
    """Blob area does not join frames in the tiling."""
    # Full frames touch every border: the tiling must still keep them apart.
    full = np.full((3, 8, 8), 255, np.uint8)
    assert meltpool.blob_area(full).tolist() == [64.0, 64.0, 64.0]
    diag = np.zeros((2, 4, 4), np.uint8)
    diag[:, [0, 1, 2, 3], [0, 1, 2, 3]] = 200
    assert meltpool.blob_area(diag, connectivity=8).tolist() == [4.0, 4.0]
    assert meltpool.blob_area(diag, connectivity=4).tolist() == [1.0, 1.0]
    # last row of one frame and first row of the next, same columns: two frames
    edge = np.zeros((2, 8, 8), np.uint8)
    edge[0, 7, :] = 200
    edge[1, 0, :3] = 200
    assert meltpool.blob_area(edge).tolist() == [8.0, 3.0]
    # two blobs of one frame separated by empty rows stay two blobs
    two = np.zeros((1, 16, 8), np.uint8)
    two[0, 0:2, 2:5] = 200      # 6 px
    two[0, 9:13, 2:4] = 200     # 8 px
    assert meltpool.blob_area(two).tolist() == [8.0]
    assert meltpool.area(two).tolist() == [14.0]


def test_blob_area_matches_opencv_per_frame():
    """Blob area matches opencv per frame."""
    import cv2
    rng = np.random.default_rng(2)
    frames = (rng.random((40, 64, 64)) < 0.3).astype(np.uint8) * 200
    expect = []
    for f in frames:
        n, _, stats, _ = cv2.connectedComponentsWithStats((f >= 100).astype(np.uint8),
                                                          connectivity=8)
        expect.append(float(stats[1:, cv2.CC_STAT_AREA].max()) if n > 1 else 0.0)
    assert meltpool.blob_area(frames).tolist() == expect


def test_peak_and_mean():
    """Peak and mean."""
    img = np.zeros((2, 4, 4), np.uint8)
    img[0, 0, 0] = 160
    img[1] = 10
    assert meltpool.peak_intensity(img).tolist() == [160.0, 10.0]
    assert meltpool.mean_intensity(img).tolist() == [10.0, 10.0]


def test_registry_units_and_errors():
    """Registry units and errors."""
    assert meltpool.feature_unit('area') == 'px'
    assert meltpool.feature_unit('blob_area') == 'px'
    assert meltpool.feature_unit('peak') == 'DN'
    assert set(meltpool.FEATURES) == {'area', 'blob_area', 'peak', 'mean'}
    frames = np.stack([_disc(64, 64, 20, 20, 4), _disc(64, 64, 40, 40, 8)])
    out = meltpool.compute_features(frames, names=meltpool.FEATURES)
    for name, spec in meltpool.FEATURES.items():
        assert out[name].shape == (2,)
        assert np.array_equal(out[name], spec.func(frames, meltpool.DEFAULT_THRESHOLD))
    with pytest.raises(ValueError, match="one of \\['area'"):
        meltpool.compute_feature('width', frames)
    with pytest.raises(ValueError, match='uint8'):
        meltpool.area(frames.astype(np.uint16))
    with pytest.raises(ValueError, match='threshold'):
        meltpool.area(frames, threshold=300)
    with pytest.raises(ValueError, match='shape'):
        meltpool.area(np.zeros((2, 2, 2, 2), np.uint8))
    with pytest.raises(ValueError, match='connectivity'):
        meltpool.blob_area(frames, connectivity=6)
