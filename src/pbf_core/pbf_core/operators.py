r"""Temporal-to-spatial operators Q and P of the paper (Eqs. Q, qij, P, pij, pij2).

Conventions (0-based, fixed by the team)
----------------------------------------
A layer's laser path has positions ``p(0) .. p(N_t)`` (``N_t + 1`` of them), measurements
``y_t(1) .. y_t(N_t)`` and inputs ``u_t(0) .. u_t(N_t - 1)``. ``sample_sets[i]`` holds the
position indices ``n`` in ``0 .. N_t`` that lie in voxel ``i`` (the paper's
:math:`\mathcal{S}_i`, exactly as in Example 4). ``num_samples`` is ``N_t``.

* Column ``j`` of Q is ``y_t(j + 1)``; ``Q[i, j] = 1 / c_i`` if ``j + 1`` is in ``S_i``, where
  ``c_i`` is the number of *measured* samples of voxel ``i`` (those in ``1 .. N_t``).
* Row ``r`` of P is ``u_t(r)``. Backward (Eq. pij, paper 1-based ``(i - 1) in S_j``):
  ``P[r, v] = 1`` if ``r`` is in ``S_v``. Forward (Eq. pij2, paper ``i in S_j``):
  ``P[r, v] = 1`` if ``r + 1`` is in ``S_v``.

Discrepancies with the printed paper (the code follows the definitions)
-----------------------------------------------------------------------
1. Eq. qij writes ``1/|S_i|``, but Example 4 has ``S_1 = {0, 1, 5, 6}`` (``|S_1| = 4``) and
   prints ``1/3`` at ``y_t(1), y_t(5), y_t(6)``: position 0 has no measurement (``y_t`` runs
   from 1). The printed Q is right; the cardinality in Eq. qij must be read as
   ``|S_i intersect {1..N_t}|``. :func:`average_operator` uses that count.
2. Example 5, forward P, printed column 1 is ``u_t(0), u_t(5), u_t(6)`` (1-based rows 1, 6,
   7), but Eq. pij2 with ``S_1 = {0, 1, 5, 6}`` gives rows 1, 5, 6 (``u_t(0), u_t(4),
   u_t(5)``). The printed matrix also gives row 7 two ones (voxels 1 and 3) and row 5 none,
   which no look-up table can do, and it breaks Theorem 3's ``Q = R P^T``. The code follows
   Eq. pij2.
3. Theorem 3 writes ``R = diag(|S_1|, ..., |S_Ns|)``; ``Q = R P^T`` needs
   ``R = diag(1/c_1, ..., 1/c_Ns)`` (the inverse). See :func:`average_weights`.

Voxels with no measured sample give zero rows of Q (the voxelizer marks them NaN); they are
listed by :func:`empty_voxels`, never dropped.
"""

from __future__ import annotations

from typing import Iterable, List, Sequence

import numpy as np
import scipy.sparse as sp

__all__ = [
    'LOOKUP_MODES',
    'average_operator',
    'average_weights',
    'empty_voxels',
    'lookup_operator',
    'measured_counts',
    'sample_sets_from_positions',
    'unassigned_inputs',
    'validate_sample_sets',
]

LOOKUP_MODES = ('backward', 'forward')


def _check_num_samples(num_samples) -> int:
    if isinstance(num_samples, (bool, np.bool_)) or not isinstance(
            num_samples, (int, np.integer)):
        raise ValueError(
            f'num_samples must be a positive integer (N_t), got {num_samples!r}')
    if num_samples < 1:
        raise ValueError(f'num_samples must be a positive integer (N_t), got {num_samples}')
    return int(num_samples)


def validate_sample_sets(sample_sets: Sequence[Iterable[int]],
                         num_samples: int) -> List[np.ndarray]:
    """Check sample sets and return them as sorted integer arrays.

    Parameters
    ----------
    sample_sets : sequence of iterables of int
        ``sample_sets[i]`` holds position indices ``n`` in ``0 .. num_samples`` in voxel ``i``.
    num_samples : int
        ``N_t``, the number of measurements (and of inputs) of the layer.

    Returns
    -------
    list of numpy.ndarray
        One sorted ``int64`` array per voxel.

    Raises
    ------
    ValueError
        If ``num_samples`` is not a positive integer, ``sample_sets`` is empty, an index is
        not an integer in ``0 .. num_samples`` (NaN included), an index repeats within a set,
        or one position index lies in two voxels (the sets must be disjoint).
    """
    n_t = _check_num_samples(num_samples)
    if isinstance(sample_sets, (str, bytes)) or not hasattr(sample_sets, '__len__'):
        raise ValueError('sample_sets must be a sequence of integer collections, one per voxel')
    if len(sample_sets) == 0:
        raise ValueError('sample_sets must hold at least one voxel')
    out = []
    owner = np.full(n_t + 1, -1, dtype=np.int64)
    for i, s in enumerate(sample_sets):
        arr = np.asarray(list(s) if not isinstance(s, np.ndarray) else s)
        if arr.size == 0:
            out.append(np.zeros(0, dtype=np.int64))
            continue
        if arr.ndim != 1:
            raise ValueError(f'sample_sets[{i}] must be a flat collection of indices')
        if arr.dtype.kind == 'f':
            if not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
                raise ValueError(
                    f'sample_sets[{i}] holds non-integer or NaN indices; valid indices are '
                    f'integers 0 .. {n_t}')
            arr = arr.astype(np.int64)
        elif arr.dtype.kind not in 'iu':
            raise ValueError(
                f'sample_sets[{i}] must hold integers 0 .. {n_t}, got dtype {arr.dtype}')
        arr = arr.astype(np.int64)
        if arr.min() < 0 or arr.max() > n_t:
            raise ValueError(
                f'sample_sets[{i}] has index outside 0 .. num_samples ({n_t}): '
                f'{arr[(arr < 0) | (arr > n_t)][:5].tolist()}')
        arr = np.sort(arr)
        if np.any(np.diff(arr) == 0):
            raise ValueError(f'sample_sets[{i}] repeats an index')
        clash = owner[arr] >= 0
        if np.any(clash):
            n = int(arr[clash][0])
            raise ValueError(
                f'sample_sets: position index {n} is in voxel {int(owner[n])} and voxel {i}; '
                'the sets must be disjoint')
        owner[arr] = i
        out.append(arr)
    return out


def measured_counts(sample_sets: Sequence[Iterable[int]], num_samples: int) -> np.ndarray:
    """Return ``c_i = |S_i intersect {1 .. N_t}|``, the measured samples per voxel."""
    sets = validate_sample_sets(sample_sets, num_samples)
    return np.array([int(np.count_nonzero(s >= 1)) for s in sets], dtype=np.int64)


def empty_voxels(sample_sets: Sequence[Iterable[int]], num_samples: int) -> np.ndarray:
    """Return the indices of voxels without any measurement (zero rows of Q).

    A voxel whose only position is ``p(0)`` is empty too: ``y_t(0)`` does not exist.
    """
    return np.flatnonzero(measured_counts(sample_sets, num_samples) == 0)


def average_operator(sample_sets: Sequence[Iterable[int]], num_samples: int) -> sp.csr_matrix:
    """Average-within-the-voxel operator Q (Eqs. Q, qij).

    Parameters
    ----------
    sample_sets : sequence of iterables of int
        Position indices per voxel, in ``0 .. num_samples`` (Example 4 convention).
    num_samples : int
        ``N_t``.

    Returns
    -------
    scipy.sparse.csr_matrix
        ``(num_voxels, num_samples)``; column ``j`` is ``y_t(j + 1)``.
        ``Q[i, j] = 1 / c_i`` if ``j + 1`` is in ``S_i`` (``c_i`` counts measured samples
        only, see the module notes). Voxels without measurement are zero rows; see
        :func:`empty_voxels`.
    """
    sets = validate_sample_sets(sample_sets, num_samples)
    rows, cols, vals = [], [], []
    for i, s in enumerate(sets):
        meas = s[s >= 1]
        if meas.size:
            rows.append(np.full(meas.size, i))
            cols.append(meas - 1)
            vals.append(np.full(meas.size, 1.0 / meas.size))
    shape = (len(sets), int(num_samples))
    if not rows:
        return sp.csr_matrix(shape)
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=shape)


def lookup_operator(sample_sets: Sequence[Iterable[int]], num_samples: int,
                    mode: str = 'backward') -> sp.csr_matrix:
    """One-step backward (Eq. pij) or forward (Eq. pij2) look-up operator P.

    Parameters
    ----------
    sample_sets : sequence of iterables of int
        Position indices per voxel, in ``0 .. num_samples``.
    num_samples : int
        ``N_t``.
    mode : {'backward', 'forward'}
        ``'backward'``: ``u_t(r)`` takes the power of the voxel holding ``p(r)``.
        ``'forward'``: ``u_t(r)`` takes the power of the voxel holding ``p(r + 1)``.

    Returns
    -------
    scipy.sparse.csr_matrix
        ``(num_samples, num_voxels)`` of zeros and ones; row ``r`` is ``u_t(r)``. A row is
        zero when its position lies in no voxel (see :func:`unassigned_inputs`).
    """
    if mode not in LOOKUP_MODES:
        raise ValueError(f'mode must be one of {LOOKUP_MODES}, got {mode!r}')
    sets = validate_sample_sets(sample_sets, num_samples)
    n_t = int(num_samples)
    shift = 0 if mode == 'backward' else 1
    rows, cols = [], []
    for v, s in enumerate(sets):
        r = s - shift
        r = r[(r >= 0) & (r < n_t)]
        rows.append(r)
        cols.append(np.full(r.size, v))
    rows_a = np.concatenate(rows) if rows else np.zeros(0, dtype=np.int64)
    cols_a = np.concatenate(cols) if cols else np.zeros(0, dtype=np.int64)
    return sp.csr_matrix((np.ones(rows_a.size), (rows_a, cols_a)), shape=(n_t, len(sets)))


def unassigned_inputs(sample_sets: Sequence[Iterable[int]], num_samples: int,
                      mode: str = 'backward') -> np.ndarray:
    """Return the input indices ``r`` (``u_t(r)``) that P assigns to no voxel (zero rows)."""
    p = lookup_operator(sample_sets, num_samples, mode)
    return np.flatnonzero(np.diff(p.indptr) == 0)


def average_weights(sample_sets: Sequence[Iterable[int]], num_samples: int) -> sp.dia_matrix:
    """Diagonal R with ``Q = R P^T`` for the forward P (Theorem 3, corrected).

    ``R = diag(1 / c_i)`` with ``c_i`` the measured count; empty voxels get 0. The paper
    prints ``diag(|S_i|)``, which is the inverse of what the identity needs.
    """
    c = measured_counts(sample_sets, num_samples).astype(float)
    w = np.divide(1.0, c, out=np.zeros_like(c), where=c > 0)
    return sp.diags(w)


def sample_sets_from_positions(positions: np.ndarray, origin: Sequence[float],
                               voxel_size: float, shape: Sequence[int]) -> List[np.ndarray]:
    r"""Sample sets from laser positions on a regular voxel grid.

    Parameters
    ----------
    positions : numpy.ndarray
        ``(N_t + 1, 2)`` positions ``p(0) .. p(N_t)`` in mm (x, y).
    origin : (float, float)
        Corner of voxel (0, 0) in mm.
    voxel_size : float
        Voxel edge in mm (> 0).
    shape : (int, int)
        ``(nx, ny)``. Voxel ``(ix, iy)`` has index ``ix + iy * nx`` (row-major ``ny x nx``,
        the numbering of :math:`\phi` restricted to a plane).

    Returns
    -------
    list of numpy.ndarray
        ``nx * ny`` sorted index arrays; positions outside the grid (or NaN) are in no set.
    """
    pos = np.asarray(positions, dtype=float)
    if pos.ndim != 2 or pos.shape[1] != 2 or pos.shape[0] < 2:
        raise ValueError('positions must have shape (N_t + 1, 2) with N_t >= 1')
    if not np.isfinite(voxel_size) or voxel_size <= 0:
        raise ValueError(f'voxel_size must be a positive finite length in mm, got {voxel_size}')
    nx, ny = (int(v) for v in shape)
    if nx < 1 or ny < 1:
        raise ValueError(f'shape must be two positive integers (nx, ny), got {tuple(shape)}')
    ox, oy = (float(v) for v in origin)
    with np.errstate(invalid='ignore'):
        ix = np.floor((pos[:, 0] - ox) / voxel_size)
        iy = np.floor((pos[:, 1] - oy) / voxel_size)
    ok = np.isfinite(ix) & np.isfinite(iy) & (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
    idx = np.full(pos.shape[0], -1, dtype=np.int64)
    idx[ok] = ix[ok].astype(np.int64) + iy[ok].astype(np.int64) * nx
    order = np.argsort(idx, kind='stable')
    sorted_idx = idx[order]
    bounds = np.searchsorted(sorted_idx, np.arange(nx * ny + 1))
    return [np.sort(order[bounds[v]:bounds[v + 1]]) for v in range(nx * ny)]
