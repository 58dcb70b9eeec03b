r"""Layer-domain output controllability checks (paper Section IV).

Every check returns a small frozen result object, never a bare bool:

* :func:`theorem1` -- ``D_L`` is lower triangular, so ``det D_L = prod_j d_jj`` with
  ``d_jj = f^T(j) B h(j - 1)``; holds if every diagonal gain exceeds a tolerance.
* :func:`theorem2` -- numerical row rank of ``G_s`` by SVD, tolerance
  ``rtol * sigma_max`` with ``rtol = max(shape) * eps`` by default (numpy's rule).
* :func:`diagonal_dominance` -- strict (row) diagonal dominance (Definition, Lemma,
  Corollary): margin ``min_i (|m_ii| - sum_{j != i} |m_ij|)``.
* :func:`theorem3` -- ``D_L >= 0`` and strictly diagonally dominant, P forward, Q the
  average, and ``Q = R P^T`` with ``R = diag(1 / c_i)`` (the paper prints ``diag(|S_i|)``,
  see :mod:`pbf_core.operators`); it then also reports the dominance of ``G_s``.
* :func:`adjacent_ratio` -- Eq. D_remark: ``max d_{i, j-1} / d_{i, j}`` over ``i >= j``;
  below 1/2 it implies strict dominance of a non-negative ``D_L``. With ``beyond_reach=
  'skip'`` a pair with a zero entry is no comparison (a model of finite reach stores the
  pairs it reaches, all positive, and nothing beyond).

Indices in the results are 0-based rows/columns of the matrices.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Optional, Sequence, Tuple, Union

import numba as nb
import numpy as np
import scipy.sparse as sp

from .operators import average_operator, average_weights, lookup_operator

__all__ = [
    'AdjacentRatioResult',
    'DominanceResult',
    'RankResult',
    'Theorem1Result',
    'Theorem3Result',
    'adjacent_ratio',
    'diagonal_dominance',
    'theorem1',
    'theorem2',
    'theorem3',
]

Matrix = Union[np.ndarray, sp.spmatrix]


def _square(name: str, m) -> Union[np.ndarray, sp.csr_matrix]:
    if sp.issparse(m):
        m = sp.csr_matrix(m, dtype=float)
        data = m.data
    else:
        m = np.asarray(m, dtype=float)
        data = m
    if m.ndim != 2 or m.shape[0] != m.shape[1] or m.shape[0] == 0:
        raise ValueError(f'{name} must be a non-empty square matrix, got shape {m.shape}')
    if not np.all(np.isfinite(data)):
        raise ValueError(f'{name} must be finite (it holds NaN or inf)')
    return m


@dataclass(frozen=True)
class Theorem1Result:
    """Theorem 1: ``det D_L = prod_j d_jj != 0``.

    Attributes
    ----------
    holds : bool
        Every ``|d_jj| > atol``.
    log10_abs_det : float
        ``sum_j log10 |d_jj|`` (``-inf`` if a gain is 0); the product itself under/overflows.
    sign : int
        Sign of the determinant.
    margin : float
        ``min_j |d_jj|``.
    worst_row : int
        Row of the smallest gain.
    lower_triangular : bool
        ``D_L`` has nothing above the diagonal (as Eq. dLij requires).
    """

    holds: bool
    log10_abs_det: float
    sign: int
    margin: float
    worst_row: int
    lower_triangular: bool


def theorem1(d_l: Matrix, atol: float = 0.0) -> Theorem1Result:
    """Check Theorem 1 on ``D_L`` (or pass its diagonal gains as a 1-D array)."""
    if np.ndim(d_l) == 1 and not sp.issparse(d_l):
        diag = np.asarray(d_l, dtype=float)
        if diag.size == 0 or not np.all(np.isfinite(diag)):
            raise ValueError('d_l diagonal gains must be a non-empty finite array')
        lower = True
    else:
        d = _square('d_l', d_l)
        diag = d.diagonal() if sp.issparse(d) else np.diag(d)
        upper = sp.triu(d, k=1) if sp.issparse(d) else np.triu(d, k=1)
        lower = (upper.nnz == 0 or abs(upper).max() == 0) if sp.issparse(d) \
            else not np.any(upper)
    a = np.abs(diag)
    with np.errstate(divide='ignore'):
        logdet = float(np.sum(np.log10(a)))
    worst = int(np.argmin(a))
    sign = int(np.prod(np.sign(diag))) if np.all(a > 0) else 0
    return Theorem1Result(holds=bool(np.all(a > atol)) and lower, log10_abs_det=logdet,
                          sign=sign, margin=float(a[worst]), worst_row=worst,
                          lower_triangular=bool(lower))


@dataclass(frozen=True)
class RankResult:
    """Theorem 2: ``G_s`` full row rank.

    Attributes
    ----------
    holds : bool
        ``rank == num_rows``.
    rank : int
        Numerical rank.
    num_rows : int
        Rows of ``G_s``.
    tol : float
        Singular values ``<= tol`` count as zero.
    margin : float
        ``sigma_min / tol`` (> 1 when it holds).
    sigma_min, sigma_max : float
        Extreme singular values.
    worst_row : int
        Row with the largest weight in the left singular vector of ``sigma_min``.
    zero_rows : numpy.ndarray
        Rows that are exactly zero (e.g. voxels without measurement).
    """

    holds: bool
    rank: int
    num_rows: int
    tol: float
    margin: float
    sigma_min: float
    sigma_max: float
    worst_row: int
    zero_rows: np.ndarray


def theorem2(g_s: Matrix, rtol: Optional[float] = None) -> RankResult:
    """Numerical row rank of ``G_s`` (dense SVD; ``num_voxels`` up to a few thousand).

    Parameters
    ----------
    g_s : array_like or sparse
        ``(num_voxels, num_voxels)``.
    rtol : float, optional
        Relative tolerance; default ``max(shape) * eps``.
    """
    g = g_s.toarray() if sp.issparse(g_s) else np.asarray(g_s, dtype=float)
    if g.ndim != 2 or g.size == 0:
        raise ValueError(f'g_s must be a non-empty 2-D matrix, got shape {g.shape}')
    if not np.all(np.isfinite(g)):
        raise ValueError('g_s must be finite (it holds NaN or inf)')
    if rtol is None:
        rtol = max(g.shape) * np.finfo(float).eps
    elif not (np.isfinite(rtol) and 0 < rtol < 1):
        raise ValueError(f'rtol must lie in (0, 1), got {rtol!r}')
    u, s, _ = np.linalg.svd(g)
    smax = float(s[0]) if s.size else 0.0
    tol = float(rtol) * smax
    rank = int(np.sum(s > tol))
    smin = float(s[-1]) if s.size == g.shape[0] else 0.0
    worst = int(np.argmax(np.abs(u[:, g.shape[0] - 1]))) if g.shape[0] <= u.shape[1] else 0
    zero_rows = np.flatnonzero(~np.any(g != 0, axis=1))
    return RankResult(holds=rank == g.shape[0], rank=rank, num_rows=g.shape[0], tol=tol,
                      margin=smin / tol if tol > 0 else 0.0, sigma_min=smin, sigma_max=smax,
                      worst_row=worst, zero_rows=zero_rows)


@dataclass(frozen=True)
class DominanceResult:
    """Strict diagonal dominance ``|m_ii| > sum_{j != i} |m_ij|`` for every row.

    Attributes
    ----------
    holds : bool
        Strict dominance in every row.
    margin : float
        ``min_i (|m_ii| - sum_{j != i} |m_ij|)`` (absolute).
    relative_margin : float
        ``min_i (1 - off_i / |m_ii|)`` (1 for a diagonal matrix; ``-inf`` for a zero
        diagonal entry).
    worst_row : int
        Row of the smallest relative margin.
    """

    holds: bool
    margin: float
    relative_margin: float
    worst_row: int


def diagonal_dominance(m: Matrix) -> DominanceResult:
    """Check strict row diagonal dominance (Definition; Lemma; Corollary with ``G_s``)."""
    m = _square('m', m)
    if sp.issparse(m):
        diag = np.abs(m.diagonal())
        row = np.asarray(abs(m).sum(axis=1)).ravel()
    else:
        diag = np.abs(np.diag(m))
        row = np.abs(m).sum(axis=1)
    off = row - diag
    margin = diag - off
    with np.errstate(divide='ignore', invalid='ignore'):
        rel = np.where(diag > 0, 1.0 - off / np.where(diag > 0, diag, 1.0), -np.inf)
    worst = int(np.argmin(rel))
    return DominanceResult(holds=bool(np.all(margin > 0)), margin=float(margin.min()),
                           relative_margin=float(rel[worst]), worst_row=worst)


@dataclass(frozen=True)
class Theorem3Result:
    """Theorem 3 (fast-cooling output controllability) conditions.

    Attributes
    ----------
    holds : bool
        All conditions hold (then ``G_s`` is strictly diagonally dominant).
    d_l_nonnegative : bool
        ``min D_L >= -atol``.
    d_l_min : float
        Smallest entry of ``D_L``.
    d_l_dominance : DominanceResult
        Dominance of ``D_L``.
    p_forward : bool
        ``P`` equals the forward look-up of ``sample_sets``.
    q_average : bool
        ``Q`` equals the average operator of ``sample_sets``.
    q_equals_r_pt : bool
        ``Q = R P^T`` with ``R = diag(1 / c_i)`` (exact).
    g_s_dominance : DominanceResult or None
        Dominance of ``G_s = Q D_L P`` (computed when the operators are given).
    margin : float
        ``d_l_dominance.margin``.
    worst_row : int
        ``d_l_dominance.worst_row``.
    """

    holds: bool
    d_l_nonnegative: bool
    d_l_min: float
    d_l_dominance: DominanceResult
    p_forward: bool
    q_average: bool
    q_equals_r_pt: bool
    g_s_dominance: Optional[DominanceResult]
    margin: float
    worst_row: int


def _same(a, b) -> bool:
    a = sp.csr_matrix(a)
    b = sp.csr_matrix(b)
    return a.shape == b.shape and (abs(a - b) > 0).nnz == 0


def theorem3(d_l: Matrix, sample_sets: Sequence, p: Optional[Matrix] = None,
             q: Optional[Matrix] = None, atol: float = 0.0) -> Theorem3Result:
    """Check Theorem 3 for ``D_L`` with the operators of ``sample_sets``.

    Parameters
    ----------
    d_l : array_like or sparse
        ``(N_t, N_t)``.
    sample_sets : sequence
        Position indices per voxel.
    p, q : optional
        The P and Q in use (default: the forward P and the average Q of ``sample_sets``);
        the check reports whether they are of the kind the theorem assumes.
    atol : float
        Entries of ``D_L`` above ``-atol`` count as non-negative (round-off).
    """
    d = _square('d_l', d_l)
    n_t = d.shape[0]
    p_fwd = lookup_operator(sample_sets, n_t, 'forward')
    q_avg = average_operator(sample_sets, n_t)
    p_use = p_fwd if p is None else sp.csr_matrix(p)
    q_use = q_avg if q is None else sp.csr_matrix(q)
    dmin = float(d.min())  # sparse min counts the implicit zeros too
    nonneg = dmin >= -atol
    dom = diagonal_dominance(d)
    p_ok = _same(p_use, p_fwd)
    q_ok = _same(q_use, q_avg)
    r = average_weights(sample_sets, n_t)
    qrp = _same(q_use, r @ p_use.T)
    g = sp.csr_matrix(q_use @ sp.csr_matrix(d) @ p_use)
    keep = np.flatnonzero(np.diff(g.indptr) > 0)  # skip zero rows of empty voxels
    g_dom = diagonal_dominance(g[keep][:, keep]) if keep.size else None
    holds = nonneg and dom.holds and p_ok and q_ok and qrp
    return Theorem3Result(holds=bool(holds), d_l_nonnegative=bool(nonneg), d_l_min=dmin,
                          d_l_dominance=dom, p_forward=p_ok, q_average=q_ok,
                          q_equals_r_pt=qrp, g_s_dominance=g_dom, margin=dom.margin,
                          worst_row=dom.worst_row)


@dataclass(frozen=True)
class AdjacentRatioResult:
    """Eq. D_remark: ``d_{i, j-1} / d_{i, j} < 1/2`` for all ``i >= j``.

    Attributes
    ----------
    holds : bool
        ``max_ratio < threshold``.
    max_ratio : float
        Largest ratio (``inf`` if ``d_{i, j} = 0 < d_{i, j-1}``).
    threshold : float
        1/2 by default.
    worst : tuple of int
        ``(row, col)`` of ``d_{i, j}`` (0-based) at the largest ratio.
    margin : float
        ``threshold - max_ratio``.
    pairs : int
        Pairs compared.
    skipped : int
        Pairs of the lower triangle (``1 <= j <= i``) not compared.
    share_below : float
        Share of the compared pairs whose ratio is below ``threshold`` (NaN for none).
    """

    holds: bool
    max_ratio: float
    threshold: float
    worst: Tuple[int, int]
    margin: float
    pairs: int = 0
    skipped: int = 0
    share_below: float = math.nan


@nb.njit(cache=True, nogil=True)
def _stored_adjacent_ratios(indptr, indices, data, threshold):
    """``(pairs, below, max, row, col)`` over stored non-zero ``d_{i, j-1}, d_{i, j}``, j <= i.

    Columns sorted within each row (canonical CSR); ``(row, col)`` of ``d_{i, j}`` at the
    largest ratio.
    """
    pairs = 0
    below = 0
    mx = -1.0
    at_row = 0
    at_col = 0
    for i in range(indptr.shape[0] - 1):
        prev_col = -2
        prev_val = 0.0
        for p in range(indptr[i], indptr[i + 1]):
            j = indices[p]
            v = data[p]
            if j > i:
                break
            if v != 0.0 and prev_val != 0.0 and j == prev_col + 1:
                ratio = prev_val / v
                pairs += 1
                if ratio < threshold:
                    below += 1
                if ratio > mx:
                    mx = ratio
                    at_row = i
                    at_col = j
            prev_col = j
            prev_val = v
    return pairs, below, mx, at_row, at_col


def adjacent_ratio(d_l: Matrix, threshold: float = 0.5,
                   beyond_reach: str = 'inf') -> AdjacentRatioResult:
    """Largest adjacent-column ratio of ``D_L`` below and on the diagonal (Eq. D_remark).

    Parameters
    ----------
    d_l : array_like or sparse
        ``(N_t, N_t)``.
    threshold : float
        The remark's bound (1/2).
    beyond_reach : {'inf', 'skip'}
        A zero ``d_{i, j}`` beside a non-zero ``d_{i, j-1}``: ``'inf'`` counts it as an
        infinite ratio (the definition); ``'skip'`` leaves out every pair with a zero entry,
        for a ``D_L`` whose zeros are the pairs beyond its model's reach (radius, horizon),
        where the model makes no comparison. Pairs with both entries zero are skipped
        either way.
    """
    if beyond_reach not in ('inf', 'skip'):
        raise ValueError(f"beyond_reach must be 'inf' or 'skip', got {beyond_reach!r}")
    d = sp.csr_matrix(_square('d_l', d_l))
    n = d.shape[0]
    lower_pairs = n * (n - 1) // 2
    if n < 2:
        return AdjacentRatioResult(True, 0.0, threshold, (0, 0), threshold)
    if beyond_reach == 'skip':
        if not d.has_canonical_format:          # sorted columns within each row
            d = d.copy()
            d.sum_duplicates()
        pairs, below, mx, row, col = _stored_adjacent_ratios(d.indptr, d.indices, d.data,
                                                             float(threshold))
        if pairs == 0:
            return AdjacentRatioResult(True, 0.0, threshold, (0, 0), threshold, 0, lower_pairs)
        return AdjacentRatioResult(holds=mx < threshold, max_ratio=mx, threshold=threshold,
                                   worst=(row, col), margin=threshold - mx, pairs=pairs,
                                   skipped=lower_pairs - pairs, share_below=below / pairs)
    low = sp.tril(d, format='csr')
    shift = sp.eye(n, n, k=1, format='csr')  # (D E)[i, j] = D[i, j - 1]
    num = sp.tril(low @ shift, format='coo')
    den = low.tocoo()
    # union of the patterns with j >= 1
    keys_num = num.row.astype(np.int64) * n + num.col
    keys_den = den.row.astype(np.int64) * n + den.col
    keys = np.union1d(keys_num[num.col >= 1], keys_den[den.col >= 1])
    if keys.size == 0:
        return AdjacentRatioResult(True, 0.0, threshold, (0, 0), threshold, 0, lower_pairs)
    nv = np.zeros(keys.size)
    dv = np.zeros(keys.size)
    nv[np.searchsorted(keys, keys_num[num.col >= 1])] = num.data[num.col >= 1]
    dv[np.searchsorted(keys, keys_den[den.col >= 1])] = den.data[den.col >= 1]
    both_zero = (nv == 0) & (dv == 0)       # explicit zeros of a sparse input
    with np.errstate(divide='ignore', invalid='ignore'):
        ratio = np.where(dv != 0, nv / np.where(dv != 0, dv, 1.0),
                         np.where(nv != 0, np.inf, 0.0))
    k = int(np.argmax(ratio))
    mx = float(ratio[k])
    compared = ~both_zero
    pairs = int(np.count_nonzero(compared))
    return AdjacentRatioResult(
        holds=mx < threshold, max_ratio=mx, threshold=threshold,
        worst=(int(keys[k] // n), int(keys[k] % n)), margin=threshold - mx, pairs=pairs,
        skipped=lower_pairs - pairs,
        share_below=float(np.mean(ratio[compared] < threshold)) if pairs else math.nan)
