"""The fixed build-plate voxel grid (``VoxelGrid`` message of DESIGN.md section 5).

One grid is used for every layer of a part, so that the SILC controller learns per x-y
voxel column. Voxel ``i = iy * nx + ix`` (row-major, 0-based) covers
``[origin_x + ix * voxel_size, origin_x + (ix + 1) * voxel_size)`` times the same in y:
a point on a voxel boundary belongs to the voxel on its upper (larger index) side.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Dict, Tuple

import numpy as np

__all__ = ['VoxelGrid']

# Relative tolerance used when snapping a grid to a footprint.
_SNAP_EPS = 1e-9


@dataclass(frozen=True)
class VoxelGrid:
    """Regular voxel grid on the build plate.

    Parameters
    ----------
    origin_x, origin_y : float
        Corner of voxel (0, 0) [mm] (its minimum x and y).
    voxel_size : float
        Edge length of a square voxel [mm].
    nx, ny : int
        Number of voxels along x and y.
    """

    origin_x: float
    origin_y: float
    voxel_size: float
    nx: int
    ny: int

    def __post_init__(self) -> None:
        if not (math.isfinite(self.voxel_size) and self.voxel_size > 0.0):
            raise ValueError(f'voxel_size must be finite and > 0, got {self.voxel_size!r}')
        if not (math.isfinite(self.origin_x) and math.isfinite(self.origin_y)):
            raise ValueError('origin_x and origin_y must be finite')
        if int(self.nx) != self.nx or int(self.ny) != self.ny or self.nx < 1 or self.ny < 1:
            raise ValueError(f'nx and ny must be positive integers, got {self.nx!r}, {self.ny!r}')

    @property
    def num_voxels(self) -> int:
        """Return the number of voxels ``nx * ny``."""
        return int(self.nx) * int(self.ny)

    @property
    def bounds(self) -> Tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)`` of the grid [mm]."""
        return (self.origin_x, self.origin_y,
                self.origin_x + self.nx * self.voxel_size,
                self.origin_y + self.ny * self.voxel_size)

    @classmethod
    def covering(cls, bounds: Tuple[float, float, float, float], voxel_size: float,
                 margin: float = 0.0) -> 'VoxelGrid':
        """Smallest grid snapped to multiples of ``voxel_size`` covering ``bounds + margin``.

        The grid covers ``[xmin - margin, xmax + margin)`` (and the same in y); with
        ``margin == 0`` it covers the closed footprint.

        Parameters
        ----------
        bounds : tuple of float
            ``(xmin, ymin, xmax, ymax)`` of the footprint to cover [mm].
        voxel_size : float
            Voxel edge [mm].
        margin : float
            Extra border added on every side before snapping [mm].

        Returns
        -------
        VoxelGrid
            Grid whose origin is an integer multiple of ``voxel_size``.
        """
        if voxel_size <= 0.0 or not math.isfinite(voxel_size):
            raise ValueError(f'voxel_size must be finite and > 0, got {voxel_size!r}')
        if margin < 0.0:
            raise ValueError(f'margin must be >= 0, got {margin!r}')
        xmin, ymin, xmax, ymax = (float(b) for b in bounds)
        if not (xmax >= xmin and ymax >= ymin):
            raise ValueError(f'invalid bounds {bounds!r}')
        ix0 = math.floor((xmin - margin) / voxel_size + _SNAP_EPS)
        iy0 = math.floor((ymin - margin) / voxel_size + _SNAP_EPS)
        ix1 = math.ceil((xmax + margin) / voxel_size - _SNAP_EPS)
        iy1 = math.ceil((ymax + margin) / voxel_size - _SNAP_EPS)
        nx = max(ix1 - ix0, 1)
        ny = max(iy1 - iy0, 1)
        # Without a margin, a point on the footprint's upper edge belongs to the next voxel.
        if margin == 0.0 and (ix0 + nx) * voxel_size <= xmax:
            nx += 1
        if margin == 0.0 and (iy0 + ny) * voxel_size <= ymax:
            ny += 1
        return cls(ix0 * voxel_size, iy0 * voxel_size, float(voxel_size), nx, ny)

    def voxel_ix_iy(self, points: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Column and row index of each point (may lie outside ``0..nx-1``, ``0..ny-1``)."""
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        ix = np.floor((pts[:, 0] - self.origin_x) / self.voxel_size).astype(np.int64)
        iy = np.floor((pts[:, 1] - self.origin_y) / self.voxel_size).astype(np.int64)
        return ix, iy

    def voxel_of(self, points: np.ndarray) -> np.ndarray:
        """Voxel index ``iy * nx + ix`` of each point, ``-1`` for points outside the grid.

        Parameters
        ----------
        points : array_like, shape (n, 2)
            Positions [mm].

        Returns
        -------
        numpy.ndarray of int64, shape (n,)
        """
        ix, iy = self.voxel_ix_iy(points)
        inside = (ix >= 0) & (ix < self.nx) & (iy >= 0) & (iy < self.ny)
        return np.where(inside, iy * self.nx + ix, -1)

    def centres(self) -> np.ndarray:
        """Centres of all voxels in index order, shape ``(num_voxels, 2)`` [mm]."""
        ix = np.arange(self.nx)
        iy = np.arange(self.ny)
        gx, gy = np.meshgrid(self.origin_x + (ix + 0.5) * self.voxel_size,
                             self.origin_y + (iy + 0.5) * self.voxel_size)
        return np.column_stack([gx.ravel(), gy.ravel()])

    def x_edges(self) -> np.ndarray:
        """Return the ``nx + 1`` voxel boundaries along x [mm]."""
        return self.origin_x + np.arange(self.nx + 1) * self.voxel_size

    def y_edges(self) -> np.ndarray:
        """Return the ``ny + 1`` voxel boundaries along y [mm]."""
        return self.origin_y + np.arange(self.ny + 1) * self.voxel_size

    def to_dict(self) -> Dict[str, float]:
        """Plain dict with the message field names (for ``plan.json``)."""
        return {'origin_x': float(self.origin_x), 'origin_y': float(self.origin_y),
                'voxel_size': float(self.voxel_size), 'nx': int(self.nx), 'ny': int(self.ny)}

    @classmethod
    def from_dict(cls, data: Dict[str, float]) -> 'VoxelGrid':
        """Inverse of :meth:`to_dict`."""
        return cls(float(data['origin_x']), float(data['origin_y']), float(data['voxel_size']),
                   int(data['nx']), int(data['ny']))

    def same_as(self, other: 'VoxelGrid', tol: float = 1e-6) -> bool:
        """Whether ``other`` describes the same grid (float32 message fields tolerated)."""
        return (self.nx == other.nx and self.ny == other.ny
                and abs(self.origin_x - other.origin_x) <= tol
                and abs(self.origin_y - other.origin_y) <= tol
                and abs(self.voxel_size - other.voxel_size) <= tol)
