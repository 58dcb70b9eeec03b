"""Tests of the Fig. fast_cool study (pbf_core.fastcool)."""

import numpy as np
from pbf_core.fastcool import corner_raster, fast_cooling_study
import pytest


@pytest.fixture(scope='module')
def study():
    return fast_cooling_study(sample_rates=(2e3, 1e4, 5e4), shape=(12, 8, 16),
                              track_length=0.6, num_tracks=2, span=5e-3)


def test_paper_rate_is_diagonally_dominant(study):
    p = study.points[0]
    assert p.sample_rate == 2e3 and p.sample_distance == pytest.approx(0.4)
    assert p.holds and p.d_l_dominance.relative_margin > 0.5
    # The corner cools by more than half between the first two samples (Eq. D_remark).
    assert p.curve_ratio < 0.5
    assert np.all(np.diff(p.response) < 0)


def test_margin_shrinks_as_rate_rises(study):
    margins = study.margins
    assert np.all(np.diff(margins) < 0)
    ratios = [p.curve_ratio for p in study.points]
    assert np.all(np.diff(ratios) > 0)
    assert not study.points[-1].holds  # 50 kHz loses dominance


def test_response_tends_to_octant_point_source(study):
    for p in study.points:
        # Late in the span the element response follows 8 Q / (rho c (4 pi a t)^1.5).
        assert abs(p.response[-1] / p.analytic[-1] - 1) < 0.06


def test_corner_raster_and_bad_input():
    pos = corner_raster(0.4, 0.1, 0.8, 2, (0.1, 0.1, 0.04))
    np.testing.assert_allclose(pos[:3, 0], [0.05, 0.45, 0.85])
    np.testing.assert_allclose(pos[3:, 0], [0.85, 0.45, 0.05])
    np.testing.assert_allclose(pos[3:, 1], 0.15)
    with pytest.raises(ValueError, match='hatch'):
        corner_raster(0.4, -0.1, 0.8, 2, (0.1, 0.1, 0.04))
    with pytest.raises(ValueError, match='sample_rates'):
        fast_cooling_study(sample_rates=(0.0,))
