"""Tests of pbf_core.thermal against the paper's definitions and analytic solutions."""

import math

import numpy as np
from pbf_core.thermal import (devectorize, Material, phi, phi_inv, phi_inv_paper, phi_paper,
                              POWDER_316L, STEEL, ThermalModel, vectorize)
import pytest

DT = 5e-4  # 2 kHz


def _model(**kw):
    args = {'shape': (6, 5, 3), 'spacing': (0.1, 0.1, 0.04), 'dt': DT}
    args.update(kw)
    return ThermalModel(**args)


def test_materials_units_and_consistency():
    assert STEEL.conductivity == pytest.approx(33.5e-3)  # W/(mm K)
    assert STEEL.diffusivity == pytest.approx(6.0)  # mm^2/s
    # rho c = k / alpha = 5.58e6 J/(m^3 K) = 5.58e-3 J/(mm^3 K)
    assert STEEL.volumetric_heat_capacity == pytest.approx(33.5 / 6e-6 * 1e-9)
    assert POWDER_316L.conductivity < STEEL.conductivity / 100
    assert 0.1e-3 <= POWDER_316L.conductivity <= 0.3e-3
    assert POWDER_316L.volumetric_heat_capacity < STEEL.volumetric_heat_capacity
    with pytest.raises(ValueError, match='conductivity'):
        Material('bad', -1.0, 1.0)


def test_phi_round_trip_against_paper_formulas():
    shape = (4, 3, 5)
    n1, n2, n3 = shape
    seen = set()
    for d3 in range(1, n3 + 1):
        for d2 in range(1, n2 + 1):
            for d1 in range(1, n1 + 1):
                dhat = int(phi_paper(d1, d2, d3, shape))
                # Eq. Vectorize by hand.
                assert dhat == d1 + (d2 - 1) * n1 + (d3 - 1) * n1 * n2
                # Eq. InvVectorize with real ceilings.
                e3 = math.ceil(dhat / (n1 * n2))
                e2 = math.ceil((dhat - (e3 - 1) * n1 * n2) / n1)
                e1 = dhat - (e2 - 1) * n1 - (e3 - 1) * n1 * n2
                assert (e1, e2, e3) == (d1, d2, d3)
                assert tuple(int(v) for v in phi_inv_paper(dhat, shape)) == (d1, d2, d3)
                # 0-based code index is the paper's minus one.
                k = int(phi(d1 - 1, d2 - 1, d3 - 1, shape))
                assert k == dhat - 1
                assert tuple(int(v) for v in phi_inv(k, shape)) == (d1 - 1, d2 - 1, d3 - 1)
                seen.add(k)
    assert seen == set(range(n1 * n2 * n3))
    field = np.random.default_rng(0).normal(size=shape)
    x = vectorize(field)
    assert x[int(phi(2, 1, 3, shape))] == field[2, 1, 3]
    np.testing.assert_array_equal(devectorize(x, shape), field)
    with pytest.raises(ValueError, match='index'):
        phi(4, 0, 0, shape)


@pytest.mark.parametrize('scheme', ['explicit', 'implicit'])
def test_energy_conservation_adiabatic_1000_steps(scheme):
    rng = np.random.default_rng(1)
    mask = rng.random((6, 5, 3)) > 0.3  # solid/powder mix, powder as material
    mask[2, 2, :] = True
    m = _model(mask=mask, bottom='adiabatic', scheme=scheme)
    h = m.laser_mask((0.25, 0.25), 'gaussian', sigma=0.08)
    x = m.step(np.zeros(m.num_states), h, 150.0)
    e0 = 150.0 * DT
    assert m.energy(x) == pytest.approx(e0, rel=1e-12)
    for _ in range(1000):
        x = m.step(x)
    assert abs(m.energy(x) - e0) / e0 < 1e-9
    assert x.min() >= -1e-15  # positivity
    assert np.ptp(x[m.solid.ravel(order='F')]) < 1e-3 * x.max() + 1e-12  # equilibrated


def test_substrate_removes_heat():
    m = _model()
    x = m.step(np.zeros(m.num_states), m.laser_mask((0.3, 0.3)), 100.0)
    e = [m.energy(x)]
    for _ in range(20):
        x = m.step(x)
        e.append(m.energy(x))
    assert np.all(np.diff(e) < 0) and e[-1] < 0.05 * e[0]


def _octant_error(n, t=2e-3, size=0.6):
    """Max error of an instantaneous corner source vs 8 Q / (rho c (4 pi a t)^1.5) ..."""
    h = size / n
    m = ThermalModel((n, n, n), (h, h, h), t, bottom='adiabatic')
    q = 1e-3
    x = np.zeros(m.num_states)
    corner = m.top_indices[0]
    x[corner] = q / m.capacity[corner]
    x = m.step(x)
    d1, d2, d3 = np.meshgrid(np.arange(n), np.arange(n), np.arange(n), indexing='ij')
    r2 = vectorize(((d1 + 0.5) * h) ** 2 + ((d2 + 0.5) * h) ** 2
                   + ((n - 1 - d3 + 0.5) * h) ** 2)
    a, rc = STEEL.diffusivity, STEEL.volumetric_heat_capacity
    # Semi-infinite solid, adiabatic surface: T = 2 Q' / (rho c (4 pi a t)^1.5) exp(...),
    # with the two side faces as mirrors too: Q' = 4 q (the octant holds q).
    peak = 2 * (4 * q) / (rc * (4 * math.pi * a * t) ** 1.5)
    ref = peak * np.exp(-r2 / (4 * a * t))
    return np.abs(x - ref).max() / peak


def test_point_source_semi_infinite_solid_second_order():
    errs = np.array([_octant_error(n) for n in (6, 12, 24)])
    assert np.all(np.diff(errs) < 0)
    order = np.log2(errs[:-1] / errs[1:])
    assert errs[-1] < 0.02
    assert 1.6 < order[-1] < 2.4, order


@pytest.mark.parametrize('scheme, substeps', [('explicit', None), ('implicit', 20)])
def test_slowest_mode_decay_rate(scheme, substeps):
    n_layers, dz = 20, 0.04
    m = ThermalModel((1, 1, n_layers), (0.1, 0.1, dz), DT, scheme=scheme, substeps=substeps)
    x = np.ones(m.num_states)
    for _ in range(400):  # let the higher modes die out (9x faster)
        x = m.step(x)
    e1 = m.energy(x)
    for _ in range(10):
        x = m.step(x)
    rate = -math.log(m.energy(x) / e1) / (10 * DT)
    depth = (n_layers + 0.5) * dz  # substrate node one dz below the bottom centre
    ref = STEEL.diffusivity * (math.pi / (2 * depth)) ** 2
    assert abs(rate / ref - 1) < 0.02


def test_sparse_a_b_match_operators_and_are_nonnegative():
    rng = np.random.default_rng(2)
    mask = rng.random((6, 5)) > 0.4
    mask[0, 0] = True
    for mode in ('material', 'excluded'):
        m = _model(mask=mask, powder_mode=mode)
        a = m.sparse_A()
        b = m.sparse_B()
        assert a.min() >= 0 and b.min() >= 0
        x = rng.random(m.num_states)
        np.testing.assert_allclose(a @ x, m.apply_A(x), rtol=1e-12, atol=1e-15)
        q = rng.random(m.num_inputs)
        np.testing.assert_allclose(b @ q, m.apply_B(q), rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(m.step(x, q, 2.0), a @ x + 2.0 * (b @ q), rtol=1e-12)
    mi = _model(mask=mask, scheme='implicit')
    assert mi.sparse_A().min() >= -1e-15


def _pulse_history(**kw):
    m = _model(**kw)
    x = m.step(np.zeros(m.num_states), m.laser_mask((0.25, 0.25)), 1.0)
    out = [x]
    for _ in range(3):
        x = m.step(x)
        out.append(x)
    return np.array(out), m


def test_schemes_converge_to_the_same_solution_first_order_in_time():
    ref, _ = _pulse_history(substeps=320)
    m0 = _model().substeps
    errs = []
    for k in (1, 2, 4):
        hist, m = _pulse_history(substeps=k * m0)
        errs.append(np.abs(hist - ref).max() / ref.max())
    # Default (stability limit) is within 15 % of the time-converged answer, first order.
    assert errs[0] < 0.15
    assert 1.7 < errs[0] / errs[1] < 2.3 and 1.7 < errs[1] / errs[2] < 2.3
    hist_i, _ = _pulse_history(scheme='implicit', substeps=320)
    assert np.abs(hist_i - ref).max() < 0.01 * ref.max()


def test_excluded_powder_stays_cold_and_material_powder_insulates():
    mask = np.ones((6, 5), dtype=bool)
    mask[3:, :] = False
    h_pos = (0.25, 0.25)
    m_ex = _model(mask=mask, powder_mode='excluded', bottom='adiabatic')
    x = m_ex.step(np.zeros(m_ex.num_states), m_ex.laser_mask(h_pos), 1.0)
    for _ in range(50):
        x = m_ex.step(x)
    assert np.all(x[~m_ex.solid.ravel(order='F')] == 0.0)
    assert m_ex.energy(x) == pytest.approx(DT, rel=1e-12)
    m_mat = _model(mask=mask, powder_mode='material', bottom='adiabatic')
    m_all = _model(bottom='adiabatic')
    xs = []
    for m in (m_mat, m_all):
        x = m.step(np.zeros(m.num_states), m.laser_mask(h_pos), 1.0)
        for _ in range(10):
            x = m.step(x)
        xs.append(devectorize(x, m.shape))
    # Heat reaching x >= 0.3 mm: far less through powder than through solid.
    assert xs[0][3:].sum() < 0.1 * xs[1][3:].sum()


def test_laser_masks():
    m = _model()
    h = m.laser_mask((0.25, 0.15))
    assert h.sum() == 1.0 and h[2 + 1 * 6] == 1.0
    hd = devectorize(np.concatenate([np.zeros(60), m.laser_mask((0.25, 0.15),
                                                                'distributed')]),
                     m.shape)[:, :, 2]
    np.testing.assert_allclose(hd[1:4, 1], [1 / 8, 3 / 4, 1 / 8])
    # At the edge, the weight that would fall outside is renormalised.
    he = m.laser_mask((0.05, 0.15), 'distributed', axis='x')
    np.testing.assert_allclose(he[[0 + 6, 1 + 6]], [0.75 / 0.875, 0.125 / 0.875])
    hg = m.laser_mask((0.3, 0.25), 'gaussian', sigma=0.05).reshape((6, 5), order='F')
    assert hg.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(hg[2, 2], hg[3, 2])  # spot on the face between 2 and 3
    assert hg[2, 2] > hg[1, 2] > 0
    hs = m.laser_masks(np.array([[0.05, 0.05], [0.15, 0.05]]))
    assert hs.shape == (2, 30) and hs[1, 1] == 1.0


def test_measurements():
    m = _model()
    rng = np.random.default_rng(4)
    x = rng.random(m.num_states)
    assert m.surface_sum_vector() @ x == pytest.approx(x[-30:].sum())
    pos = np.array([[0.05, 0.05], [0.15, 0.05], [0.25, 0.45]])
    f = m.measurement_vectors(pos, 'last_laser')
    assert f.shape == (2, m.num_states)
    # y_t(1) reads p(0), y_t(2) reads p(1) (Eq. MaxTempAprx, d_p(n - 1)).
    assert f[0] @ x == pytest.approx(x[60 + 0]) and f[1] @ x == pytest.approx(x[60 + 1])
    fs = m.measurement_vectors(pos, 'surface_sum')
    np.testing.assert_allclose(fs @ x, [x[-30:].sum()] * 2)
    top = x[-30:]
    assert m.threshold_measure(x, 0.5) == pytest.approx(top[top >= 0.5].sum())
    assert m.threshold_measure(x, 0.5, 'count') == (top >= 0.5).sum()
    assert m.max_surface_temperature(x) == top.max()


def test_recoat_shift_and_reset():
    m = _model()
    x = np.arange(m.num_states, dtype=float)
    shifted = m.recoat(x, reset='none')
    n1n2 = m.num_inputs
    np.testing.assert_array_equal(shifted[:-n1n2], x[n1n2:])
    np.testing.assert_array_equal(shifted[-n1n2:], 0.0)
    np.testing.assert_array_equal(m.recoat(x), 0.0)  # A_r = 0 (Assumption 2)
    d1 = m.recoat_shift().toarray()
    n = m.num_states
    np.testing.assert_array_equal(d1[:n - n1n2, n1n2:], np.eye(n - n1n2))
    np.testing.assert_array_equal(d1[n - n1n2:], 0.0)


@pytest.mark.parametrize('kwargs, word', [
    ({'shape': (0, 5, 3)}, 'shape'),
    ({'shape': (6, 5)}, 'shape'),
    ({'spacing': (0.1, -0.1, 0.04)}, 'spacing'),
    ({'dt': float('nan')}, 'dt'),
    ({'scheme': 'rk4'}, "scheme must be one of \\('explicit', 'implicit'\\)"),
    ({'powder_mode': 'ignore'}, "powder_mode must be one of \\('material', 'excluded'\\)"),
    ({'bottom': 'open'}, "bottom must be one of \\('substrate', 'adiabatic'\\)"),
    ({'mask': np.zeros((6, 5), dtype=bool)}, 'mask'),
    ({'mask': np.ones((5, 5), dtype=bool)}, 'mask'),
    ({'mask': np.full((6, 5), np.nan)}, 'mask'),
    ({'substeps': 1}, 'substeps'),
    ({'absorptivity': 1.5}, 'absorptivity'),
])
def test_bad_model_input(kwargs, word):
    with pytest.raises(ValueError, match=word):
        _model(**kwargs)


def test_bad_mask_and_state_input():
    m = _model()
    with pytest.raises(ValueError, match='outside'):
        m.laser_mask((0.7, 0.1))
    with pytest.raises(ValueError, match='finite'):
        m.laser_mask((float('nan'), 0.1))
    with pytest.raises(ValueError, match="kind must be one of \\('point', 'distributed'"):
        m.laser_mask((0.1, 0.1), 'square')
    with pytest.raises(ValueError, match='sigma'):
        m.laser_mask((0.1, 0.1), 'gaussian')
    with pytest.raises(ValueError, match='x must'):
        m.step(np.zeros(3))
    with pytest.raises(ValueError, match='finite'):
        m.step(np.full(m.num_states, np.nan))
    with pytest.raises(ValueError, match="kind must be one of \\('surface_sum', 'last_laser'"):
        m.measurement_vectors(np.zeros((3, 2)), 'mean')
    with pytest.raises(ValueError, match="kind must be one of \\('ambient', 'none'\\)"):
        m.reset_operator('half')


# ----------------------------------------------------------------------------- graded mesh

GRADED = (0.32, 0.2, 0.12, 0.08, 0.04)  # 8, 5, 3, 2, 1 layers of 40 um, bottom first


def test_graded_mesh_of_equal_cells_is_the_uniform_mesh():
    rng = np.random.default_rng(5)
    mask = rng.random((6, 5, 3)) > 0.3
    mask[2, 2, :] = True
    for mode in ('material', 'excluded'):
        u = _model(mask=mask, powder_mode=mode)
        g = _model(mask=mask, powder_mode=mode, thickness=(0.04, 0.04, 0.04))
        assert g.substeps == u.substeps
        np.testing.assert_allclose(g.capacity, u.capacity, rtol=1e-14)
        np.testing.assert_allclose(g.G.toarray(), u.G.toarray(), rtol=1e-13, atol=1e-18)


@pytest.mark.parametrize('scheme', ['explicit', 'implicit'])
def test_graded_energy_conservation_and_positivity(scheme):
    m = ThermalModel((5, 4, 5), (0.2, 0.2, 0.04), DT, mask=np.ones((5, 4), bool),
                     bottom='adiabatic', scheme=scheme, thickness=GRADED)
    assert m.min_substeps == 2                 # one thin layer on top: the limit is ~2x wider
    x = m.step(np.zeros(m.num_states), m.laser_mask((0.5, 0.5)), 200.0)
    e0 = 200.0 * DT
    assert m.energy(x) == pytest.approx(e0, rel=1e-12)
    for _ in range(3000):
        x = m.step(x)
    assert abs(m.energy(x) - e0) / e0 < 1e-9
    assert x.min() >= -1e-15
    assert np.ptp(x) < 1e-3 * x.max()          # equilibrated: the same T in thin and thick cells


def test_graded_slab_slowest_mode_and_top_response_match_the_uniform_slab():
    uni = ThermalModel((1, 1, 19), (0.1, 0.1, 0.04), DT)
    gra = ThermalModel((1, 1, 5), (0.1, 0.1, 0.04), DT, thickness=GRADED)
    rates = []
    for m in (uni, gra):
        x = np.ones(m.num_states)
        for _ in range(400):
            x = m.step(x)
        e1 = m.energy(x)
        for _ in range(10):
            x = m.step(x)
        rates.append(-math.log(m.energy(x) / e1) / (10 * DT))
    depth = (19 + 0.5) * 0.04                   # both: substrate 0.78 mm below the top
    ref = STEEL.diffusivity * (math.pi / (2 * depth)) ** 2
    assert abs(rates[0] / ref - 1) < 0.02 and abs(rates[1] / ref - 1) < 0.03
    # top temperature 1-10 ms after a pulse into the top cell: within 5 % of the uniform slab
    tops = []
    for m in (uni, gra):
        x = m.step(np.zeros(m.num_states), np.ones(1), 100.0)
        top = []
        for _ in range(20):
            x = m.step(x)
            top.append(x[m.top_indices[0]])
        tops.append(np.array(top))
    np.testing.assert_allclose(tops[1], tops[0], rtol=0.05)


@pytest.mark.parametrize('scheme, thickness', [('explicit', None), ('explicit', GRADED),
                                               ('implicit', GRADED)])
def test_step_sparse_is_step(scheme, thickness):
    m = ThermalModel((5, 4, 5), (0.2, 0.2, 0.04), DT, scheme=scheme, thickness=thickness)
    rng = np.random.default_rng(3)
    x = rng.random(m.num_states)
    cols = np.array([3, 7, 8])
    w = np.array([0.25, 0.5, 0.25])
    h = np.zeros(m.num_inputs)
    h[cols] = w
    work = np.empty((2, m.num_states))
    x0 = x.copy()
    y = m.step_sparse(x, cols, w, 180.0, work)
    np.testing.assert_allclose(y, m.step(x, h, 180.0), rtol=1e-13)
    np.testing.assert_allclose(m.step_sparse(x, work=work), m.step(x), rtol=1e-13)
    np.testing.assert_array_equal(x, x0)       # the input is not modified


@pytest.mark.parametrize('thickness', [None, GRADED])
def test_step_sparse_float32_is_step(thickness):
    # single precision on the diagonal storage: the same model to float32 rounding, removed
    # (excluded powder) elements stay 0 and the state stays >= 0
    mask = np.ones((5, 4, 5), dtype=bool)
    mask[:2, :, 3:] = False
    m = ThermalModel((5, 4, 5), (0.2, 0.2, 0.04), DT, thickness=thickness, mask=mask,
                     powder_mode='excluded')
    rng = np.random.default_rng(5)
    x = rng.random(m.num_states) * m.active.ravel(order='F')
    cols = np.array([3, 7, 8])
    w = np.array([0.25, 0.5, 0.25])
    h = np.zeros(m.num_inputs)
    h[cols] = w
    work = np.empty((2, m.num_states), dtype=np.float32)
    x32 = x.astype(np.float32)
    ref = m.step(x, h, 180.0)
    y = m.step_sparse(x32, cols, w, 180.0, work)
    assert y.dtype == np.float32
    np.testing.assert_allclose(y, ref, rtol=0, atol=1e-5 * np.abs(ref).max())
    assert np.all(y[~m.active.ravel(order='F')] == 0.0) and y.min() >= 0.0
    np.testing.assert_array_equal(x32, x.astype(np.float32))      # input not modified
    for tau in (5.6e-5, 7e-4):
        ref = m.cool(x, tau)
        np.testing.assert_allclose(m.cool(x32, tau, work), ref, rtol=0,
                                   atol=1e-5 * np.abs(ref).max())
    # from ambient with one deposit: no subnormal entries, and over many steps the same
    # (float32 rounding is absolute, ~1e-7 K per sub-step: compared with the peak rise)
    x, x32 = np.zeros(m.num_states), np.zeros(m.num_states, dtype=np.float32)
    peak = 0.0
    for k in range(200):
        u = 250.0 if k < 20 else 0.0
        x = m.step(x, h, u)
        x32[:] = m.step_sparse(x32, cols, w, u, work)
        peak = max(peak, x.max())
        np.testing.assert_allclose(x32, x, rtol=0, atol=1e-5 * peak)
    tiny = (x32 != 0) & (np.abs(x32) < np.finfo(np.float32).tiny)
    assert not tiny.any()


def test_bad_thickness():
    for bad in ((0.04, 0.04), (0.04, -1.0, 0.04), (0.04, math.nan, 0.04), 'abc'):
        with pytest.raises(ValueError, match='thickness'):
            _model(thickness=bad)


def test_cool_is_a_model_of_that_period():
    m = ThermalModel((5, 4, 5), (0.2, 0.2, 0.04), DT, thickness=GRADED)
    x = np.random.default_rng(4).random(m.num_states)
    for tau in (5.6e-5, 1.1e-4, 7e-4):
        ref = ThermalModel((5, 4, 5), (0.2, 0.2, 0.04), tau, thickness=GRADED)
        np.testing.assert_allclose(m.cool(x, tau), ref.step(x), rtol=1e-13)
        imp = ThermalModel((5, 4, 5), (0.2, 0.2, 0.04), DT, thickness=GRADED,
                           scheme='implicit')
        assert abs(imp.energy(imp.cool(x, tau)) / m.energy(m.cool(x, tau)) - 1) < 0.05
    np.testing.assert_array_equal(m.cool(x, 0.0), x)
