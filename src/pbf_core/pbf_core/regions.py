"""Region masks of a layer on the voxel grid: edge, interior, short tracks, corner.

A part is a boolean mask on the grid, shape ``(ny, nx)`` (row ``iy``, column ``ix``), or a
row-major vector of ``ny * nx`` with ``shape`` given. Voxels beyond the grid count as outside
the part. The regions of a layer, from that layer's own part mask (:func:`region_masks`):

all
    every part voxel.
edge
    part voxels with at least one 4-neighbour outside the part.
interior
    part voxels at least ``depth`` 4-neighbour steps from the edge (:data:`DEFAULT_DEPTH`
    = 3); the edge distance of a part voxel is its city-block distance to the nearest voxel
    outside the part, minus one. The paper's reference ("the melt pool measurement in the
    central region of the part") is taken over the interior.
short
    short-track region: part voxels whose chord along the layer's hatch direction
    (:func:`track_lengths`) is at most :data:`SHORT_TRACK_FRACTION` (1/3) of the layer's
    longest. For the prism (tracks along y, chord falling linearly from base to apex) this is
    the last third of its x-extent, the paper's "rightmost part section where the paths are
    relatively short".
corner
    the paper's "corner", "the rightmost ten laser tracks": part voxels whose centre lies
    within ``CORNER_TRACKS * hatch_spacing`` of the far side of the layer's section along
    the raster direction ``(sin a, -cos a)``, the order in which :mod:`pbf_core.scanpath`
    scans the tracks (:func:`corner_mask`). The far side comes from the part's geometry
    (:func:`far_side`), or from the map when there is no part.

Regions overlap (an apex edge voxel is in ``edge``, ``short`` and ``corner``); ``interior``
and ``edge`` never do. ``short`` is this project's wider region (the prism's last third, 33
tracks), ``corner`` the paper's (10 tracks). Angles are in degrees from +x; lengths and
offsets on the grid are in voxels.
"""


import math
from typing import Any, Dict, Optional, Tuple

import numpy as np

from scipy import ndimage

from .grid import VoxelGrid

__all__ = [
    'as_mask_2d', 'edge_mask', 'edge_distance', 'interior_mask', 'track_lengths',
    'short_track_mask', 'far_side', 'layer_far_side', 'corner_mask', 'corner_width',
    'region_masks', 'DEFAULT_DEPTH', 'SHORT_TRACK_FRACTION', 'CORNER_TRACKS', 'REGIONS',
]

DEFAULT_DEPTH = 3
"""Default interior depth in voxels."""

SHORT_TRACK_FRACTION = 1.0 / 3.0
"""A voxel is in the short-track region when its chord is at most this fraction of the longest."""

CORNER_TRACKS = 10
"""Tracks of the corner region: the paper's "rightmost ten laser tracks"."""

REGIONS: Tuple[str, ...] = ('all', 'interior', 'edge', 'short', 'corner')
"""Region names (``all`` = every part voxel)."""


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

    ``mask`` and ``shape`` are those of :func:`as_mask_2d`. Returns int64 distances, 0 on
    edge voxels and -1 outside the part, in the shape of ``mask``.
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

    ``mask`` and ``shape`` are those of :func:`as_mask_2d`; the result is bool, in the shape
    of ``mask``.
    """
    m = as_mask_2d(mask, shape)
    cross = ndimage.generate_binary_structure(2, 1)
    inner = ndimage.binary_erosion(m, structure=cross, border_value=0)
    return _reshape_like(m & ~inner, mask)


def interior_mask(mask: np.ndarray, depth: int = DEFAULT_DEPTH,
                  shape: Optional[Tuple[int, int]] = None) -> np.ndarray:
    """Part voxels at least ``depth`` voxels (4-neighbour steps) from the edge.

    ``depth`` is the least edge distance, >= 0 (0 gives the whole part); ``mask`` and
    ``shape`` are those of :func:`as_mask_2d`; the result is bool, in the shape of ``mask``.
    """
    if isinstance(depth, bool) or not isinstance(depth, (int, np.integer)) or depth < 0:
        raise ValueError(f'depth must be an integer >= 0, got {depth!r}')
    return edge_distance(mask, shape) >= int(depth)


def track_lengths(part: np.ndarray, angle_deg: float) -> np.ndarray:
    """Chord of the part through each part voxel along the hatch direction [voxel lengths].

    From the voxel centre the line in direction ``angle_deg`` (from +x) is
    followed in steps of one voxel length both ways while the points stay in
    part voxels; the chord is ``1 +`` the number of such steps, i.e. the length
    of the track through the voxel in voxel units. For angles of 0 or 90
    degrees this is exactly the number of voxels of the contiguous run of part
    voxels in the voxel's row or column.

    Parameters
    ----------
    part : numpy.ndarray
        bool part mask ``(ny, nx)``.
    angle_deg : float
        Hatch (track) direction [deg from +x].

    Returns
    -------
    numpy.ndarray
        float64 ``(ny, nx)``, NaN outside the part.
    """
    part = as_mask_2d(part)
    ny, nx = part.shape
    out = np.full(part.shape, np.nan)
    iy, ix = np.nonzero(part)
    if iy.size == 0:
        return out
    a = math.radians(float(angle_deg))
    dx, dy = math.cos(a), math.sin(a)
    if abs(dx) < 1e-12:
        dx = 0.0
    if abs(dy) < 1e-12:
        dy = 0.0
    cx, cy = ix + 0.5, iy + 0.5
    total = np.ones(iy.size)
    for sign in (1.0, -1.0):
        alive = np.ones(iy.size, dtype=bool)
        for k in range(1, nx + ny + 1):
            px = np.floor(cx + sign * k * dx).astype(np.int64)
            py = np.floor(cy + sign * k * dy).astype(np.int64)
            inside = (px >= 0) & (px < nx) & (py >= 0) & (py < ny)
            hit = np.zeros(iy.size, dtype=bool)
            hit[inside] = part[py[inside], px[inside]]
            alive &= hit
            if not alive.any():
                break
            total += alive
    out[iy, ix] = total
    return out


def short_track_mask(part: np.ndarray, angle_deg: float,
                     fraction: float = SHORT_TRACK_FRACTION) -> np.ndarray:
    """Part voxels whose chord is at most ``fraction`` of the longest (see module doc).

    Parameters
    ----------
    part, angle_deg
        bool part mask ``(ny, nx)`` and hatch direction [deg from +x], as for
        :func:`track_lengths`.
    fraction : float, optional
        Fraction of the longest chord, default 1/3.

    Returns
    -------
    numpy.ndarray
        bool ``(ny, nx)``.
    """
    lengths = track_lengths(part, angle_deg)
    if not np.isfinite(lengths).any():
        return np.zeros(lengths.shape, dtype=bool)
    longest = np.nanmax(lengths)
    with np.errstate(invalid='ignore'):
        return np.isfinite(lengths) & (lengths <= fraction * longest + 1e-9)


def far_side(section: Any, angle_deg: float, grid: VoxelGrid) -> Optional[float]:
    """Offset of a section's far side along the raster direction, in voxels.

    Parameters
    ----------
    section : shapely.geometry.MultiPolygon
        The layer's cross-section [mm] (:meth:`pbf_core.geometry.Part.section`).
    angle_deg : float
        Hatch direction [deg from +x].
    grid : VoxelGrid
        The voxel grid; the offset is that of ``((x - origin_x), (y - origin_y)) /
        voxel_size``, the coordinates in which voxel ``(iy, ix)`` has its centre at
        ``(ix + 0.5, iy + 0.5)``.

    Returns
    -------
    float or None
        The largest offset of the section's outline; None for an empty section.
    """
    polys = list(getattr(section, 'geoms', [section]))
    pts = [np.asarray(p.exterior.coords, dtype=np.float64) for p in polys
           if p is not None and not p.is_empty]
    if not pts:
        return None
    from .scanpath import raster_direction   # the planner's convention (shapely: lazily)
    xy = np.vstack(pts)
    n_x, n_y = raster_direction(angle_deg)
    size = float(grid.voxel_size)
    return float(np.max((xy[:, 0] - grid.origin_x) / size * n_x
                        + (xy[:, 1] - grid.origin_y) / size * n_y))


def corner_mask(part: np.ndarray, angle_deg: float, width: float,
                far: Optional[float] = None) -> np.ndarray:
    """Part voxels whose centre lies within ``width`` of the far side along the raster direction.

    The raster direction of hatch angle ``a`` is ``(sin a, -cos a)``
    (:func:`pbf_core.scanpath.raster_direction`), the order in which the planner scans the
    tracks, so these are the voxels of the layer's last tracks (see the module doc, region
    ``corner``).

    Parameters
    ----------
    part : numpy.ndarray
        bool part mask ``(ny, nx)``.
    angle_deg : float
        Hatch direction [deg from +x].
    width : float
        Width of the band [voxels]: ``CORNER_TRACKS * hatch_spacing / voxel_size``
        (:func:`corner_width`).
    far : float, optional
        Offset of the far side [voxels] (:func:`far_side`); default the largest offset of
        a part voxel's outer corner (exact when grid lines meet the far side, up to a
        voxel too far out otherwise).

    Returns
    -------
    numpy.ndarray
        bool ``(ny, nx)``: part voxels whose centre's offset is at least ``far - width``.

    Raises
    ------
    ValueError
        If ``width`` is not a positive number.
    """
    part = as_mask_2d(part)
    if not (math.isfinite(width) and width > 0.0):
        raise ValueError(f'corner width must be a positive number of voxels, not {width}')
    out = np.zeros(part.shape, dtype=bool)
    iy, ix = np.nonzero(part)
    if iy.size == 0:
        return out
    from .scanpath import raster_direction
    n_x, n_y = raster_direction(angle_deg)
    offset = (ix + 0.5) * n_x + (iy + 0.5) * n_y
    if far is None or not math.isfinite(far):
        far = float(offset.max()) + 0.5 * (abs(n_x) + abs(n_y))
    out[iy, ix] = offset >= far - width - 1e-9
    return out


def corner_width(hatch_spacing: float, voxel_size: float, tracks: int = CORNER_TRACKS) -> float:
    """Width of the corner band [voxels]: ``tracks * hatch_spacing / voxel_size``.

    Parameters
    ----------
    hatch_spacing, voxel_size : float
        [mm].
    tracks : int
        Tracks of the band.

    Returns
    -------
    float
        The width [voxels].
    """
    return float(tracks) * float(hatch_spacing) / float(voxel_size)


def region_masks(part: np.ndarray, angle_deg: float,
                 interior_depth: int = DEFAULT_DEPTH,
                 short_fraction: float = SHORT_TRACK_FRACTION,
                 corner: Optional[float] = None,
                 far: Optional[float] = None) -> Dict[str, np.ndarray]:
    """Masks ``all``, ``interior``, ``edge``, ``short`` (and ``corner``), each ``(ny, nx)``.

    ``corner`` is the corner band's width [voxels] (:func:`corner_width`) and ``far`` the
    far side (:func:`corner_mask`); without ``corner`` the ``corner`` mask is left out.
    """
    part = as_mask_2d(part)
    out = {
        'all': part,
        'interior': interior_mask(part, depth=interior_depth),
        'edge': edge_mask(part),
        'short': short_track_mask(part, angle_deg, short_fraction),
    }
    if corner is not None:
        out['corner'] = corner_mask(part, angle_deg, corner, far)
    return out


def layer_far_side(part: Any, layer: int, angle_deg: float,
                   grid: VoxelGrid) -> Optional[float]:
    """Far side [voxels] of ``layer`` of ``part`` (:func:`far_side`).

    None without a part (an STL file that is not there) or for a layer the part does not
    have, so that :func:`corner_mask` falls back on the map.
    """
    if part is None or not 0 <= int(layer) < part.num_layers:
        return None
    return far_side(part.section(int(layer)), angle_deg, grid)
