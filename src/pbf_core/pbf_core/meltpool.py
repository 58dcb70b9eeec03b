"""Per-frame melt-pool features from mono8 camera images.

The paper (Section V) measures the melt-pool area as "the sum of pixels above a
threshold of 100" in 8-bit coaxial images of 64 x 64 pixels. Its measurement
model, Eq. Ex3bin, counts a pixel when its value is *at or above* the threshold
(``x >= x_th``); this module follows the model: a pixel belongs to the melt pool
when ``value >= threshold`` (default 100). Pass ``threshold=101`` for a strict
``> 100`` count of mono8 data.

Every function works on a stack of frames of shape ``(k, h, w)`` (a single
``(h, w)`` frame is accepted and treated as ``k = 1``) and returns a float64
vector of length ``k``. The registry :data:`FEATURES` names each feature with its
unit, so a node can fill ``VoxelMap.feature`` and ``VoxelMap.unit``.

Features
--------
``area``
    Melt-pool area: number of pixels ``>= threshold`` [px].
``blob_area``
    Area of the largest connected blob of pixels ``>= threshold`` [px]
    (8-connectivity, OpenCV ``connectedComponentsWithStats``). Detached spatter
    does not add to it.
``peak``
    Peak intensity of the frame [DN] (8-bit digital number).
``mean``
    Mean intensity of the frame [DN].
"""

from dataclasses import dataclass
from typing import Callable, Dict, Iterable, Mapping

import cv2

import numpy as np

DEFAULT_THRESHOLD = 100
"""Default melt-pool threshold (mono8 value, inclusive), as in the paper."""

__all__ = [
    'DEFAULT_THRESHOLD', 'FEATURES', 'FeatureSpec', 'as_frame_stack', 'area', 'blob_area',
    'peak_intensity', 'mean_intensity', 'compute_feature', 'compute_features', 'feature_unit',
]


def as_frame_stack(frames: np.ndarray) -> np.ndarray:
    """Return ``frames`` as a C-contiguous uint8 stack of shape ``(k, h, w)``.

    Parameters
    ----------
    frames : array_like
        One mono8 frame ``(h, w)`` or a stack ``(k, h, w)``; values must be uint8.

    Returns
    -------
    numpy.ndarray
        uint8 array of shape ``(k, h, w)`` (a view when no copy is needed).

    Raises
    ------
    ValueError
        If the array is not 2-D or 3-D or its dtype is not uint8.
    """
    arr = np.asarray(frames)
    if arr.dtype != np.uint8:
        raise ValueError(f'frames must have dtype uint8 (mono8), got {arr.dtype}')
    if arr.ndim == 2:
        arr = arr[np.newaxis]
    if arr.ndim != 3:
        raise ValueError(f'frames must have shape (h, w) or (k, h, w), got {arr.shape}')
    return np.ascontiguousarray(arr)


def _check_threshold(threshold: int) -> int:
    if isinstance(threshold, (bool, np.bool_)) or not isinstance(threshold, (int, np.integer)):
        raise ValueError(f'threshold must be an integer in 0..256, got {threshold!r}')
    if not 0 <= int(threshold) <= 256:
        raise ValueError(f'threshold must be an integer in 0..256, got {threshold!r}')
    return int(threshold)


def _binary(stack: np.ndarray, threshold: int) -> np.ndarray:
    if threshold <= 0:
        return np.ones(stack.shape, dtype=bool)
    if threshold >= 256:
        return np.zeros(stack.shape, dtype=bool)
    return stack >= np.uint8(threshold)


def area(frames: np.ndarray, threshold: int = DEFAULT_THRESHOLD) -> np.ndarray:
    """Melt-pool area: pixels at or above ``threshold`` in each frame.

    Parameters
    ----------
    frames : array_like
        uint8 frame ``(h, w)`` or stack ``(k, h, w)``.
    threshold : int, optional
        Inclusive mono8 threshold in 0..256 (256 counts nothing), default 100.

    Returns
    -------
    numpy.ndarray
        float64 areas in pixels, shape ``(k,)``.
    """
    stack = as_frame_stack(frames)
    thr = _check_threshold(threshold)
    k, h, w = stack.shape
    flat = _binary(stack, thr).reshape(k, h * w)
    return _count_true_rows(flat).astype(np.float64)


def _count_true_rows(flat: np.ndarray) -> np.ndarray:
    """Count True per row of a C-contiguous bool matrix (SIMD-within-a-register sum).

    Eight bools are summed at once as the byte lanes of a uint64; a lane holds at
    most ``chunk <= 255`` ones before the bytes are added, so it cannot overflow.
    About four times faster than ``np.count_nonzero(..., axis=1)`` for 64 x 64.
    """
    k, n = flat.shape
    chunk = 0
    if n % 8 == 0 and n > 0:
        words = n // 8
        chunk = max(d for d in range(1, min(words, 255) + 1) if words % d == 0)
    if chunk < 16:
        return np.count_nonzero(flat, axis=1)
    w = flat.view(np.uint8).view(np.uint64).reshape(k, words // chunk, chunk)
    lanes = w.sum(axis=2, dtype=np.uint64)
    return lanes.view(np.uint8).reshape(k, (words // chunk) * 8).sum(axis=1, dtype=np.int64)


def _per_frame(frames: np.ndarray, threshold: int,
               reduce: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """Apply ``reduce`` to the ``(k, h * w)`` pixels of a stack; zeros for an empty stack.

    ``threshold`` is checked and otherwise unused (the intensity features ignore it).
    """
    stack = as_frame_stack(frames)
    _check_threshold(threshold)
    k, h, w = stack.shape
    if stack.size == 0:
        return np.zeros(k)
    return reduce(stack.reshape(k, h * w))


def peak_intensity(frames: np.ndarray, threshold: int = DEFAULT_THRESHOLD) -> np.ndarray:
    """Peak intensity of each frame [DN], float64 ``(k,)``, of a frame or stack ``frames``.

    ``threshold`` is accepted and unused, so that every feature has the same signature.
    """
    return _per_frame(frames, threshold, lambda flat: flat.max(axis=1).astype(np.float64))


def mean_intensity(frames: np.ndarray, threshold: int = DEFAULT_THRESHOLD) -> np.ndarray:
    """Mean intensity of each frame [DN], float64 ``(k,)``, of a frame or stack ``frames``.

    ``threshold`` is accepted and unused, so that every feature has the same signature.
    """
    return _per_frame(frames, threshold, lambda flat: flat.mean(axis=1, dtype=np.float64))


def blob_area(frames: np.ndarray, threshold: int = DEFAULT_THRESHOLD,
              connectivity: int = 8) -> np.ndarray:
    """Area of the largest connected blob at or above ``threshold`` in each frame.

    The whole stack is labelled in one OpenCV call: the frames are tiled
    vertically with one zero row and one zero column between them, which no
    4- or 8-connected component can cross, runs of empty rows are shortened to
    one row, and each component is assigned to the frame holding its top row.

    Parameters
    ----------
    frames : array_like
        uint8 frame ``(h, w)`` or stack ``(k, h, w)``.
    threshold : int, optional
        Inclusive mono8 threshold in 0..256, default 100.
    connectivity : {8, 4}, optional
        Pixel connectivity of a blob, default 8.

    Returns
    -------
    numpy.ndarray
        float64 largest-blob areas in pixels (0 for a frame with no melt pool),
        shape ``(k,)``.
    """
    if connectivity not in (4, 8):
        raise ValueError(f'connectivity must be one of 4, 8, got {connectivity!r}')
    stack = as_frame_stack(frames)
    thr = _check_threshold(threshold)
    k, h, w = stack.shape
    out = np.zeros(k, dtype=np.float64)
    if stack.size == 0:
        return out
    tiled = np.zeros((k, h + 1, w + 1), dtype=np.uint8)
    tiled[:, :h, :w] = _binary(stack, thr)
    img = tiled.reshape(k * (h + 1), w + 1)
    # Drop all-zero rows except the first after a melt-pool row: runs of empty rows
    # become one separator row, so no component joins or splits, and the labelled
    # image is a few rows per frame instead of h + 1 (about 3x faster than per frame).
    any_row = img.any(axis=1)
    keep = any_row.copy()
    keep[1:] |= any_row[:-1]
    rows = np.flatnonzero(keep)
    if rows.size == 0:
        return out
    n, _, stats, _ = cv2.connectedComponentsWithStats(
        np.ascontiguousarray(img[rows]), connectivity=connectivity, ltype=cv2.CV_32S)
    if n > 1:
        comp = stats[1:]
        frame_of = rows[comp[:, cv2.CC_STAT_TOP]] // (h + 1)
        np.maximum.at(out, frame_of, comp[:, cv2.CC_STAT_AREA].astype(np.float64))
    return out


@dataclass(frozen=True)
class FeatureSpec:
    """A registered per-frame feature.

    Attributes
    ----------
    name : str
        Registry key, published as ``VoxelMap.feature``.
    unit : str
        Unit published as ``VoxelMap.unit`` (``'px'`` or ``'DN'``).
    description : str
        One line for parameter descriptors and reports.
    func : callable
        ``func(frames, threshold) -> ndarray`` of shape ``(k,)``.
    """

    name: str
    unit: str
    description: str
    func: Callable[[np.ndarray, int], np.ndarray]


FEATURES: Mapping[str, FeatureSpec] = {
    spec.name: spec for spec in (
        FeatureSpec('area', 'px', 'melt-pool area: pixels >= threshold', area),
        FeatureSpec('blob_area', 'px',
                    'area of the largest 8-connected blob of pixels >= threshold', blob_area),
        FeatureSpec('peak', 'DN', 'peak mono8 intensity of the frame', peak_intensity),
        FeatureSpec('mean', 'DN', 'mean mono8 intensity of the frame', mean_intensity),
    )
}
"""Registry of feature names to :class:`FeatureSpec`."""


def _spec(name: str) -> FeatureSpec:
    try:
        return FEATURES[name]
    except (KeyError, TypeError):
        raise ValueError(
            f'feature must be one of {sorted(FEATURES)}, got {name!r}') from None


def feature_unit(name: str) -> str:
    """Return the unit of feature ``name`` (e.g. ``'area'`` -> ``'px'``).

    Raises
    ------
    ValueError
        If ``name`` is not in :data:`FEATURES`; the message lists the valid names.
    """
    return _spec(name).unit


def compute_feature(name: str, frames: np.ndarray,
                    threshold: int = DEFAULT_THRESHOLD) -> np.ndarray:
    """Compute the registered feature ``name`` for a stack of frames.

    Parameters
    ----------
    name : str
        A key of :data:`FEATURES`.
    frames : array_like
        uint8 frame ``(h, w)`` or stack ``(k, h, w)``.
    threshold : int, optional
        Inclusive mono8 threshold, default 100.

    Returns
    -------
    numpy.ndarray
        float64 values, shape ``(k,)``.
    """
    return _spec(name).func(frames, threshold)


def compute_features(frames: np.ndarray, names: Iterable[str] = ('area',),
                     threshold: int = DEFAULT_THRESHOLD) -> Dict[str, np.ndarray]:
    """Compute several registered features of one stack.

    Parameters
    ----------
    frames : array_like
        uint8 frame ``(h, w)`` or stack ``(k, h, w)``.
    names : iterable of str, optional
        Keys of :data:`FEATURES`, default ``('area',)``.
    threshold : int, optional
        Inclusive mono8 threshold, default 100.

    Returns
    -------
    dict of str to numpy.ndarray
        One float64 vector of shape ``(k,)`` per name.
    """
    stack = as_frame_stack(frames)
    specs = [_spec(n) for n in names]
    return {s.name: s.func(stack, threshold) for s in specs}
