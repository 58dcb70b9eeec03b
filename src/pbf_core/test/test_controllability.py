"""Tests of pbf_core.controllability (Theorems 1-3, Lemma, Corollary, Eq. D_remark)."""

import numpy as np
from pbf_core.controllability import (adjacent_ratio, diagonal_dominance, theorem1,
                                      theorem2, theorem3)
from pbf_core.layer_model import d_l_dense, layer_gain
from pbf_core.operators import (average_operator, lookup_operator,
                                sample_sets_from_positions)
from pbf_core.thermal import ThermalModel
import pytest
import scipy.sparse as sp

EX4 = [[0, 1, 5, 6], [2, 3, 4], [7, 8], [9, 10]]


def test_theorem1_product_of_diagonal_gains():
    rng = np.random.default_rng(0)
    d = np.tril(rng.uniform(0.1, 1.0, (8, 8)))
    res = theorem1(d)
    assert res.holds and res.lower_triangular and res.sign == 1
    assert res.log10_abs_det == pytest.approx(np.log10(abs(np.linalg.det(d))), rel=1e-10)
    d[3, 3] = 0.0
    res = theorem1(sp.csr_matrix(d))
    assert not res.holds and res.worst_row == 3 and res.margin == 0.0
    assert res.log10_abs_det == -np.inf and res.sign == 0
    upper = np.eye(3)
    upper[0, 2] = 1.0
    assert not theorem1(upper).lower_triangular
    assert theorem1(np.array([2.0, -1.0])).sign == -1


def test_theorem2_rank_with_tolerance():
    g = np.diag([3.0, 2.0, 1.0])
    res = theorem2(g)
    assert res.holds and res.rank == 3 and res.sigma_min == pytest.approx(1.0)
    g2 = g.copy()
    g2[2] = g2[1]  # rank deficient: rows 1 and 2 equal
    res = theorem2(sp.csr_matrix(g2))
    assert not res.holds and res.rank == 2 and res.worst_row in (1, 2)
    g3 = np.diag([1.0, 1.0, 1e-10])
    assert theorem2(g3).holds and not theorem2(g3, rtol=1e-8).holds
    g4 = np.diag([1.0, 0.0])
    np.testing.assert_array_equal(theorem2(g4).zero_rows, [1])


def test_diagonal_dominance_and_lemma():
    rng = np.random.default_rng(1)
    for k in range(20):
        m = rng.normal(size=(6, 6))
        margin = np.abs(np.diag(m)) - (np.abs(m).sum(axis=1) - np.abs(np.diag(m)))
        # random matrices are rarely dominant: made so on every other draw
        if k % 2 == 0:
            np.fill_diagonal(m, np.sign(np.diag(m)) * (np.abs(m).sum(axis=1) + 0.05))
            margin = np.abs(np.diag(m)) - (np.abs(m).sum(axis=1) - np.abs(np.diag(m)))
        dom = diagonal_dominance(m)
        assert dom.holds == bool(np.all(margin > 0))
        assert dom.margin == pytest.approx(margin.min())
        if k % 2 == 0:
            # Lemma: strictly dominant -> non-singular; Varah's bound (1975) makes it
            # quantitative: ||M^-1||_inf <= 1 / min_i (|m_ii| - sum_j!=i |m_ij|)
            assert dom.holds
            assert np.abs(np.linalg.inv(m)).sum(axis=1).max() <= 1.0 / dom.margin + 1e-9
        else:
            assert not dom.holds
    m = np.array([[3.0, -1.0, 1.0], [0.5, 1.0, 0.6], [0.0, 0.0, 2.0]])
    dom = diagonal_dominance(m)
    assert not dom.holds and dom.worst_row == 1
    assert dom.margin == pytest.approx(-0.1)
    assert dom.relative_margin == pytest.approx(-0.1)
    m[1, 2] = 0.4
    assert diagonal_dominance(sp.csr_matrix(m)).holds


def test_theorem3_on_example4_and_physics():
    rng = np.random.default_rng(2)
    # A non-negative, strictly dominant, lower-triangular D_L.
    d = np.tril(rng.uniform(0, 1, (10, 10)), -1)
    d /= d.sum(axis=1, keepdims=True) + 1e-12
    d += np.diag(rng.uniform(1.2, 2.0, 10))
    res = theorem3(d, EX4)
    assert res.holds and res.p_forward and res.q_average and res.q_equals_r_pt
    assert res.g_s_dominance.holds  # the theorem's conclusion
    # With the backward P the theorem does not apply.
    res_b = theorem3(d, EX4, p=lookup_operator(EX4, 10, 'backward'))
    assert not res_b.holds and not res_b.p_forward and not res_b.q_equals_r_pt
    d_neg = d.copy()
    d_neg[5, 2] = -0.1
    assert not theorem3(d_neg, EX4).d_l_nonnegative


def test_theorem3_physical_d_l():
    model = ThermalModel((8, 4, 3), (0.1, 0.1, 0.04), 5e-4)
    xs = np.arange(0.05, 0.8, 0.4)
    pos = np.array([(x, y) for k, y in enumerate(np.arange(0.05, 0.4, 0.1))
                    for x in (xs if k % 2 == 0 else xs[::-1])])
    sets = sample_sets_from_positions(pos, (0, 0), 0.4, (2, 1))
    d = d_l_dense(model, model.laser_masks(pos[:-1]),
                  model.measurement_vectors(pos, 'last_laser'))
    res = theorem3(d, sets)
    assert res.d_l_nonnegative and res.q_equals_r_pt
    g = layer_gain(model, pos, sets, 'last_laser', 'forward', method='dense')
    assert res.holds  # the theorem's conditions, on this physical layer
    assert diagonal_dominance(g.g_s).holds and theorem2(g.g_s).holds
    np.testing.assert_allclose(
        g.g_s, average_operator(sets, len(pos) - 1) @ d @ lookup_operator(
            sets, len(pos) - 1, 'forward').toarray(), rtol=1e-12)


def test_adjacent_ratio_eq_d_remark():
    n = 6
    d = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1):
            d[i, j] = 0.4 ** (i - j)  # d_{i,j-1} / d_{i,j} = 0.4
    res = adjacent_ratio(d)
    assert res.holds and res.max_ratio == pytest.approx(0.4)
    assert res.margin == pytest.approx(0.1)
    assert diagonal_dominance(d).holds  # the remark's implication
    d[4, 1] = 2.0 * d[4, 2]
    res = adjacent_ratio(sp.csr_matrix(d))
    assert not res.holds and res.worst == (4, 2) and res.max_ratio == pytest.approx(2.0)
    d2 = np.eye(3)
    d2[2, 0] = 1.0  # d[2, 1] = 0 but d[2, 0] > 0
    res = adjacent_ratio(d2)
    assert res.max_ratio == np.inf and res.worst == (2, 1)


def test_adjacent_ratio_skips_pairs_beyond_the_reach():
    # a model of finite reach stores the pairs it reaches (positive) and nothing else: a pair
    # with a zero entry is then no comparison, and the ratio stays finite; by the definition
    # the zero d[4, 2] beside d[4, 1] > 0 is an infinite ratio
    d = np.tril(0.3 ** np.subtract.outer(np.arange(5), np.arange(5)).clip(0))
    d[4, 2] = 0.0                     # beyond the reach: farther away than the older d[4, 1]
    d[3, 1] = 0.9 * d[3, 2]           # the worst compared pair
    full = adjacent_ratio(d)
    assert full.max_ratio == np.inf and full.worst == (4, 2)
    assert full.pairs == 10 and full.skipped == 0          # the lower triangle's 1+2+3+4
    res = adjacent_ratio(sp.csr_matrix(d), beyond_reach='skip')
    assert res.max_ratio == pytest.approx(0.9) and res.worst == (3, 2) and not res.holds
    assert res.pairs == 8 and res.skipped == 2             # the two pairs of d[4, 2]
    assert res.share_below == pytest.approx(7 / 8)
    assert adjacent_ratio(np.eye(3), beyond_reach='skip').pairs == 0
    with pytest.raises(ValueError, match='beyond_reach'):
        adjacent_ratio(d, beyond_reach='zero')


@pytest.mark.parametrize('func', [diagonal_dominance, theorem1, adjacent_ratio])
def test_bad_matrices(func):
    with pytest.raises(ValueError, match='square'):
        func(np.ones((2, 3)))
    with pytest.raises(ValueError, match='finite'):
        func(np.array([[1.0, np.nan], [0.0, 1.0]]))


def test_bad_rank_input():
    with pytest.raises(ValueError, match='rtol'):
        theorem2(np.eye(2), rtol=2.0)
    with pytest.raises(ValueError, match='g_s'):
        theorem2(np.zeros((0, 0)))
