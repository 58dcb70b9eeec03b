"""Tests of pbf_core.layer_model: Eqs. AL..DL, G_s and the truncated build."""

import numpy as np
from pbf_core.layer_model import (a_l, b_l, c_l, d_l_dense, d_l_truncated, diagonal_gains,
                                  layer_gain, simulate_layer, spatial_gain)
from pbf_core.operators import (average_operator, lookup_operator,
                                sample_sets_from_positions)
from pbf_core.thermal import ThermalModel
import pytest
import scipy.sparse as sp

DT = 5e-4


def _raster(nx=0.8, ny=0.6, d=0.2, hatch=0.1):
    xs = np.arange(0.05, nx, d)
    pos = []
    for k, y in enumerate(np.arange(0.05, ny, hatch)):
        pos.extend((x, y) for x in (xs if k % 2 == 0 else xs[::-1]))
    return np.array(pos)


def _model(**kw):
    args = {'shape': (8, 6, 3), 'spacing': (0.1, 0.1, 0.04), 'dt': DT}
    args.update(kw)
    return ThermalModel(**args)


@pytest.mark.parametrize('measurement', ['surface_sum', 'last_laser'])
@pytest.mark.parametrize('mode', ['forward', 'backward'])
def test_linearity_g_s_equals_step_by_step_simulation(measurement, mode):
    rng = np.random.default_rng(11)
    mask = np.ones((8, 6), dtype=bool)
    mask[6:, 4:] = False  # some powder
    model = _model(mask=mask)
    pos = _raster()
    n_t = len(pos) - 1
    sets = sample_sets_from_positions(pos, (0.0, 0.0), 0.4, (2, 2))
    u_s = rng.uniform(100.0, 300.0, size=4)
    h = model.laser_masks(pos[:-1])
    f = model.measurement_vectors(pos, measurement)
    p = lookup_operator(sets, n_t, mode)
    q = average_operator(sets, n_t)
    y = simulate_layer(model, h, f, p @ u_s).y
    y_s = q @ y
    for method in ('dense', 'truncated'):
        g = layer_gain(model, pos, sets, measurement, mode, method=method, tol=1e-13)
        y_model = g.g_s @ u_s
        assert np.abs(y_model - y_s).max() <= 1e-9 * np.abs(y_s).max()


def test_d_l_definition_entry_by_entry():
    model = _model()
    pos = _raster(nx=0.6, ny=0.3)
    n_t = len(pos) - 1
    a = model.sparse_A().toarray()
    b = model.sparse_B().toarray()
    h = model.laser_masks(pos[:-1], 'distributed').toarray()
    f = model.measurement_vectors(pos, 'last_laser').toarray()
    d = d_l_dense(model, h, f)
    ref = np.zeros((n_t, n_t))
    for r in range(n_t):
        for c in range(r + 1):
            ref[r, c] = f[r] @ np.linalg.matrix_power(a, r - c) @ b @ h[c]
    np.testing.assert_allclose(d, ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())
    assert np.all(np.triu(d, 1) == 0) and d.min() >= 0
    np.testing.assert_allclose(diagonal_gains(model, h, f), np.diag(d), rtol=1e-12)


def test_c_l_and_nonzero_initial_state():
    model = _model()
    pos = _raster(nx=0.6, ny=0.3)
    h = model.laser_masks(pos[:-1])
    f = model.measurement_vectors(pos, 'surface_sum')
    rng = np.random.default_rng(5)
    x0 = rng.random(model.num_states) * 50
    u = rng.uniform(0, 200, size=len(pos) - 1)
    y = simulate_layer(model, h, f, u, x0=x0).y
    pred = c_l(model, f) @ x0 + d_l_dense(model, h, f) @ u
    np.testing.assert_allclose(pred, y, rtol=1e-10)


def test_layer_propagation_a_l_b_l():
    model = _model(shape=(4, 3, 3))
    pos = np.array([[0.05, 0.05], [0.15, 0.05], [0.25, 0.15], [0.35, 0.25]])
    h = model.laser_masks(pos[:-1])
    f = model.measurement_vectors(pos)
    n_t = len(pos) - 1
    assert a_l(model, n_t).nnz == 0 and b_l(model, h).nnz == 0  # A_r = 0
    x0 = np.random.default_rng(0).random(model.num_states)
    u = np.array([100.0, 150.0, 200.0])
    sim = simulate_layer(model, h, f, u, x0=x0)
    nxt = a_l(model, n_t, 'none') @ x0 + b_l(model, h, 'none') @ u
    np.testing.assert_allclose(nxt, model.recoat(sim.x_final, 'none'), rtol=1e-10)
    np.testing.assert_array_equal(model.recoat(sim.x_final), 0.0)


@pytest.mark.parametrize('kw', [
    {'mask_kind': 'point'},
    {'mask_kind': 'gaussian', 'sigma': 0.07},
    {'mask_kind': 'distributed', 'scheme': 'implicit', 'powder_mode': 'excluded'},
    {'mask_kind': 'point', 'powder_mode': 'excluded'},
])
@pytest.mark.parametrize('measurement', ['surface_sum', 'last_laser'])
def test_truncated_within_stated_bound(kw, measurement):
    kw = dict(kw)
    mask_kind = kw.pop('mask_kind')
    mask_kw = {'sigma': kw.pop('sigma')} if 'sigma' in kw else {}
    mask = np.ones((12, 10), dtype=bool)
    mask[8:, 6:] = False
    model = _model(shape=(12, 10, 3), mask=mask, **kw)
    pos = _raster(nx=1.2, ny=1.0, d=0.2)
    tol = 1e-7
    res = d_l_truncated(model, pos, measurement, mask_kind, tol=tol, radius=3, **mask_kw)
    h = model.laser_masks(pos[:-1], mask_kind, **mask_kw)
    f = model.measurement_vectors(pos, measurement)
    dense = d_l_dense(model, h, f)
    err = np.abs(res.matrix.toarray() - dense).max()
    assert err <= res.error_bound * (1 + 1e-9) + 1e-13 * np.abs(dense).max()
    assert res.error_bound <= res.guaranteed_bound
    assert res.radius.min() >= 3 and res.unique_responses > 0


def test_truncated_work_is_bounded_per_column():
    model = _model(shape=(60, 8, 3))
    short = d_l_truncated(model, _raster(nx=2.0, ny=0.8, d=0.4), tol=1e-6)
    long = d_l_truncated(model, _raster(nx=6.0, ny=0.8, d=0.4), tol=1e-6)
    assert short.lags.max() < short.matrix.shape[0]
    assert long.matrix.shape[0] > 2 * short.matrix.shape[0]
    assert long.lags.max() == short.lags.max()
    per_col = np.diff(long.matrix.tocsc().indptr)
    assert per_col.max() <= long.lags.max()


def test_spatial_gain_sparse_and_dense_agree():
    rng = np.random.default_rng(1)
    d = np.tril(rng.random((10, 10)))
    sets = [[0, 1, 5, 6], [2, 3, 4], [7, 8], [9, 10]]
    p = lookup_operator(sets, 10, 'forward')
    q = average_operator(sets, 10)
    np.testing.assert_allclose(spatial_gain(sp.csr_matrix(d), p, q).toarray(),
                               spatial_gain(d, p, q), rtol=1e-14)
    with pytest.raises(ValueError, match='p must have 10 rows'):
        spatial_gain(d, p[:5], q)


def test_bad_layer_input():
    model = _model()
    pos = _raster()
    with pytest.raises(ValueError, match="method must be one of \\('truncated', 'dense'\\)"):
        layer_gain(model, pos, [[0]], method='fast')
    with pytest.raises(ValueError, match='tol'):
        d_l_truncated(model, pos, tol=2.0)
    with pytest.raises(ValueError, match='measurement must be one of'):
        d_l_truncated(model, pos, 'area')
    with pytest.raises(ValueError, match='masks must have shape'):
        d_l_dense(model, np.zeros((3, 5)), np.zeros((3, model.num_states)))
    with pytest.raises(ValueError, match='positions'):
        d_l_truncated(model, np.full((4, 2), np.nan))
    with pytest.raises(ValueError, match='u_t'):
        simulate_layer(model, model.laser_masks(pos[:3]),
                       model.measurement_vectors(pos[:4]), np.ones(2))
