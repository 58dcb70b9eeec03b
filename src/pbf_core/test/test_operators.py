"""Tests of Q and P against the paper's Examples 4 and 5 and Theorem 3."""

import numpy as np
from pbf_core.operators import (average_operator, average_weights, empty_voxels,
                                lookup_operator, measured_counts,
                                sample_sets_from_positions, unassigned_inputs)
import pytest
import scipy.sparse as sp

# Example 4: S_1..S_4 (position indices 0..10), N_t = 10.
EX4 = [[0, 1, 5, 6], [2, 3, 4], [7, 8], [9, 10]]
NT = 10

# Printed matrices (paper 1-based rows/cols, written here 0-based).
Q_PRINTED = np.array([
    [1 / 3, 0, 0, 0, 1 / 3, 1 / 3, 0, 0, 0, 0],
    [0, 1 / 3, 1 / 3, 1 / 3, 0, 0, 0, 0, 0, 0],
    [0, 0, 0, 0, 0, 0, 1 / 2, 1 / 2, 0, 0],
    [0, 0, 0, 0, 0, 0, 0, 0, 1 / 2, 1 / 2]])
P_BACK_PRINTED_T = np.array([
    [1, 1, 0, 0, 0, 1, 1, 0, 0, 0],
    [0, 0, 1, 1, 1, 0, 0, 0, 0, 0],
    [0, 0, 0, 0, 0, 0, 0, 1, 1, 0],
    [0, 0, 0, 0, 0, 0, 0, 0, 0, 1]])
P_FWD_PRINTED_T = np.array([
    [1, 0, 0, 0, 0, 1, 1, 0, 0, 0],
    [0, 1, 1, 1, 0, 0, 0, 0, 0, 0],
    [0, 0, 0, 0, 0, 0, 1, 1, 0, 0],
    [0, 0, 0, 0, 0, 0, 0, 0, 1, 1]])


def _q_definition(sets, n_t):
    """Eq. qij, 1-based, with |S_i| counted over measured samples 1..N_t."""
    q = np.zeros((len(sets), n_t))
    for i, s in enumerate(sets):
        meas = [n for n in s if 1 <= n <= n_t]
        for j in range(1, n_t + 1):
            if j in meas:
                q[i, j - 1] = 1.0 / len(meas)
    return q


def _p_definition(sets, n_t, mode):
    """Eq. pij (backward: (i-1) in S_j) or pij2 (forward: i in S_j), i = 1..N_t."""
    p = np.zeros((n_t, len(sets)))
    for i in range(1, n_t + 1):
        for j, s in enumerate(sets):
            hit = (i - 1) in s if mode == 'backward' else i in s
            p[i - 1, j] = 1.0 if hit else 0.0
    return p


def test_q_example4_entry_by_entry():
    q = average_operator(EX4, NT)
    assert sp.isspmatrix_csr(q) and q.shape == (4, 10)
    np.testing.assert_array_equal(q.toarray(), _q_definition(EX4, NT))
    # The printed Q agrees with the definition (measured-sample count, see module docs).
    np.testing.assert_allclose(q.toarray(), Q_PRINTED, rtol=0, atol=1e-15)
    # Row 1: 1/3 at samples {1, 5, 6}: S_1 has 4 positions but position 0 is unmeasured.
    assert q[0, 0] == pytest.approx(1 / 3) and q[0, 4] == pytest.approx(1 / 3)
    np.testing.assert_array_equal(measured_counts(EX4, NT), [3, 3, 2, 2])


def test_backward_p_example5_matches_definition_and_print():
    p = lookup_operator(EX4, NT, 'backward')
    assert sp.isspmatrix_csr(p) and p.shape == (10, 4)
    np.testing.assert_array_equal(p.toarray(), _p_definition(EX4, NT, 'backward'))
    np.testing.assert_array_equal(p.toarray(), P_BACK_PRINTED_T.T)


def test_forward_p_example5_definition_and_printed_slip():
    p = lookup_operator(EX4, NT, 'forward').toarray()
    np.testing.assert_array_equal(p, _p_definition(EX4, NT, 'forward'))
    printed = P_FWD_PRINTED_T.T
    diff = np.argwhere(p != printed)
    # The only disagreement: voxel 1 (col 0) at paper rows 5 and 7 (u_t(4), u_t(6)).
    # Eq. pij2 gives rows {1, 5, 6}; the print has {1, 6, 7}.
    assert sorted(map(tuple, diff.tolist())) == [(4, 0), (6, 0)]
    assert p[4, 0] == 1 and printed[4, 0] == 0
    assert p[6, 0] == 0 and printed[6, 0] == 1
    # Every row of the definition is a look-up (exactly one voxel); the print is not.
    np.testing.assert_array_equal(p.sum(axis=1), np.ones(NT))
    assert printed.sum(axis=1)[6] == 2 and printed.sum(axis=1)[4] == 0


def test_theorem3_q_equals_r_pt_exactly():
    q = average_operator(EX4, NT)
    p = lookup_operator(EX4, NT, 'forward')
    r = average_weights(EX4, NT)
    assert (abs(q - r @ p.T) > 0).nnz == 0
    # The printed forward P breaks the identity.
    assert np.abs(q.toarray() - r.toarray() @ P_FWD_PRINTED_T).max() > 0.3
    # And the printed R = diag(|S_i|) is not it either.
    r_printed = np.diag([4.0, 3.0, 2.0, 2.0])
    assert np.abs(q.toarray() - r_printed @ p.toarray().T).max() > 1.0


def test_random_sets_q_rpt_and_partition():
    rng = np.random.default_rng(3)
    n_t = 57
    labels = rng.integers(0, 9, size=n_t + 1)
    sets = [np.flatnonzero(labels == v) for v in range(9)]
    q = average_operator(sets, n_t)
    p_f = lookup_operator(sets, n_t, 'forward')
    p_b = lookup_operator(sets, n_t, 'backward')
    assert (abs(q - average_weights(sets, n_t) @ p_f.T) > 1e-15).nnz == 0
    np.testing.assert_allclose(q.sum(axis=1).A1[measured_counts(sets, n_t) > 0], 1.0)
    np.testing.assert_array_equal(p_f.sum(axis=1).A1, 1.0)
    np.testing.assert_array_equal(p_b.sum(axis=1).A1, 1.0)
    # Backward and forward differ by one-sample shift.
    np.testing.assert_array_equal(p_b.toarray()[1:], p_f.toarray()[:-1])


def test_empty_voxels_reported_not_dropped():
    sets = [[0], [1, 2], [], [3]]
    q = average_operator(sets, 3)
    assert q.shape == (4, 3)
    np.testing.assert_array_equal(empty_voxels(sets, 3), [0, 2])
    np.testing.assert_array_equal(q.toarray()[[0, 2]], 0.0)
    p = lookup_operator(sets, 3, 'forward')
    assert p.shape == (3, 4)
    # Position 0 only in voxel 0; forward look-up never uses p(0).
    assert p[:, 0].nnz == 0


def test_unassigned_inputs():
    sets = [[0, 1], [3]]  # position 2 lies in no voxel
    np.testing.assert_array_equal(unassigned_inputs(sets, 3, 'backward'), [2])
    np.testing.assert_array_equal(unassigned_inputs(sets, 3, 'forward'), [1])


@pytest.mark.parametrize('sets, n_t, word', [
    ([[0, 1]], 0, 'num_samples'),
    ([[0, 1]], 2.5, 'num_samples'),
    ([], 3, 'sample_sets'),
    ([[0, 4]], 3, 'outside'),
    ([[0, float('nan')]], 3, 'NaN'),
    ([[0, 1], [1, 2]], 3, 'disjoint'),
    ([[1, 1]], 3, 'repeats'),
])
def test_bad_input_raises(sets, n_t, word):
    with pytest.raises(ValueError, match=word):
        average_operator(sets, n_t)


def test_unknown_mode_lists_choices():
    with pytest.raises(ValueError, match="mode must be one of \\('backward', 'forward'\\)"):
        lookup_operator(EX4, NT, 'sideways')


def test_sample_sets_from_positions():
    pos = np.array([[0.1, 0.1], [0.5, 0.1], [0.1, 0.5], [0.9, 0.9], [5.0, 0.0],
                    [np.nan, 0.0]])
    sets = sample_sets_from_positions(pos, (0.0, 0.0), 0.4, (3, 3))
    assert len(sets) == 9
    np.testing.assert_array_equal(sets[0], [0])
    np.testing.assert_array_equal(sets[1], [1])
    np.testing.assert_array_equal(sets[3], [2])
    np.testing.assert_array_equal(sets[8], [3])
    assert sum(len(s) for s in sets) == 4
    with pytest.raises(ValueError, match='voxel_size'):
        sample_sets_from_positions(pos, (0, 0), -1.0, (3, 3))
