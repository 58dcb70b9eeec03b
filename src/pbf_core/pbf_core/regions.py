"""Edge and interior regions of a part on the voxel grid.

A part is a boolean mask on the grid, shape ``(ny, nx)`` (row ``iy``, column
``ix``), or a row-major vector of ``ny * nx`` with ``shape`` given. Voxels beyond
the grid count as outside the part.

* edge voxel: a part voxel with at least one 4-neighbour outside the part;
* edge distance: the fewest 4-neighbour steps from a part voxel to an edge voxel
  (0 on the edge; -1 outside the part);
* interior (depth ``d``): part voxels with edge distance ``>= d``. The paper's
  reference ("the melt pool measurement in the central region of the part")
  is taken over the interior with ``d = 3``.

The edge distance of a part voxel is its city-block distance to the nearest
voxel outside the part, minus one.
"""

from typing import Optional, Tuple

import numpy as np

from scipy import ndimage

__all__ = ['as_mask_2d', 'edge_mask', 'edge_distance', 'interior_mask', 'DEFAULT_DEPTH']

DEFAULT_DEPTH = 3
"""Default interior depth in voxels."""


def as_mask_2d(mask: np.ndarray, shape: Optional[Tuple[int, int]] = None) -> np.ndarray:
    """Return ``mask`` as a 2-D boolean array ``(ny, nx)``.

    Parameters
    ----------
    mask : array_like
        2-D mask, or 1-D row-major mask when ``shape`` is given.
    shape : tuple of int, optional
        ``(ny, nx)`` for a 1-D mask.

    Returns
    -------
    numpy.ndarray
        bool array ``(ny, nx)``.
    """
    arr = np.asarray(mask)
    if arr.ndim == 1:
        if shape is None:
            raise ValueError('shape=(ny, nx) is needed for a 1-D mask')
        if arr.size != shape[0] * shape[1]:
            raise ValueError(f'mask has {arr.size} voxels, shape {shape} needs '
                             f'{shape[0] * shape[1]}')
        arr = arr.reshape(shape)
    elif arr.ndim != 2:
        raise ValueError(f'mask must be 2-D (ny, nx) or 1-D with shape, got {arr.shape}')
    if arr.dtype != bool:
        arr = arr.astype(bool)
    return arr


def _reshape_like(out: np.ndarray, mask: np.ndarray) -> np.ndarray:
    return out.ravel() if np.ndim(mask) == 1 else out


def edge_distance(mask: np.ndarray, shape: Optional[Tuple[int, int]] = None) -> np.ndarray:
    """4-neighbour step distance of each part voxel to the part's edge.

    Parameters
    ----------
    mask : array_like of bool
        Part mask ``(ny, nx)``, or row-major 1-D with ``shape``.
    shape : tuple of int, optional
        ``(ny, nx)`` for a 1-D mask.

    Returns
    -------
    numpy.ndarray
        int64 distances, 0 on edge voxels, -1 outside the part; same shape as ``mask``.
    """
    m = as_mask_2d(mask, shape)
    padded = np.pad(m, 1, constant_values=False)
    if not padded.any():
        out = np.full(m.shape, -1, dtype=np.int64)
    else:
        d = ndimage.distance_transform_cdt(padded, metric='taxicab')[1:-1, 1:-1]
        out = np.where(m, d.astype(np.int64) - 1, -1)
    return _reshape_like(out, mask)


def edge_mask(mask: np.ndarray, shape: Optional[Tuple[int, int]] = None) -> np.ndarray:
    """Part voxels with a 4-neighbour outside the part (or beyond the grid).

    Parameters
    ----------
    mask : array_like of bool
        Part mask ``(ny, nx)``, or row-major 1-D with ``shape``.
    shape : tuple of int, optional
        ``(ny, nx)`` for a 1-D mask.

    Returns
    -------
    numpy.ndarray
        bool, same shape as ``mask``.
    """
    m = as_mask_2d(mask, shape)
    cross = ndimage.generate_binary_structure(2, 1)
    inner = ndimage.binary_erosion(m, structure=cross, border_value=0)
    return _reshape_like(m & ~inner, mask)


def interior_mask(mask: np.ndarray, depth: int = DEFAULT_DEPTH,
                  shape: Optional[Tuple[int, int]] = None) -> np.ndarray:
    """Part voxels at least ``depth`` voxels (4-neighbour steps) from the edge.

    Parameters
    ----------
    mask : array_like of bool
        Part mask ``(ny, nx)``, or row-major 1-D with ``shape``.
    depth : int, optional
        Minimum edge distance, >= 0 (0 gives the whole part), default 3.
    shape : tuple of int, optional
        ``(ny, nx)`` for a 1-D mask.

    Returns
    -------
    numpy.ndarray
        bool, same shape as ``mask``.
    """
    if isinstance(depth, bool) or not isinstance(depth, (int, np.integer)) or depth < 0:
        raise ValueError(f'depth must be an integer >= 0, got {depth!r}')
    return edge_distance(mask, shape) >= int(depth)
