"""Voxel maps and power tables as pictures: image rows, a colour scale, image throttling.

A map's values are row-major over the grid, voxel ``iy * nx + ix`` with ``iy`` growing with
y. A picture shows the plate from above, x to the right and y up, so its row 0 is the
grid's last row: :func:`map_rows` flips, :func:`map_from_rows` undoes it. The preview of a
map is its values through a fixed colour scale (:func:`colour_map`: viridis from ``vmin``
to ``vmax``, clipped, NaN black), so that a colour means the same value in every layer.
"""

from functools import lru_cache
from typing import Tuple

import numpy as np

NAN_RGB = (0, 0, 0)
"""Colour of a voxel without a value (NaN) in a preview."""


def map_rows(values: np.ndarray, shape: Tuple[int, int]) -> np.ndarray:
    """Return a map's ``(ny, nx)`` values as picture rows (row 0 = largest y), float32."""
    ny, nx = shape
    grid = np.asarray(values, dtype=np.float32).reshape(ny, nx)
    return np.ascontiguousarray(grid[::-1])


def map_from_rows(rows: np.ndarray) -> np.ndarray:
    """Return the row-major map values (voxel ``iy * nx + ix``) of picture rows."""
    return np.ascontiguousarray(np.asarray(rows)[::-1]).ravel()


@lru_cache(maxsize=4)
def colour_table(name: str = 'viridis') -> np.ndarray:
    """Return the 256 x 3 uint8 table of a matplotlib colour map."""
    from matplotlib import colormaps
    rgba = colormaps[name](np.linspace(0.0, 1.0, 256))
    return np.round(rgba[:, :3] * 255.0).astype(np.uint8)


def colour_map(rows: np.ndarray, vmin: float, vmax: float,
               name: str = 'viridis') -> np.ndarray:
    """Return ``rows`` (2-D, NaN for no value) as an ``(h, w, 3)`` uint8 picture.

    Parameters
    ----------
    rows : numpy.ndarray
        Values, 2-D.
    vmin, vmax : float
        The values of the scale's first and last colour; values beyond are clipped.
    name : str
        A matplotlib colour map.

    Returns
    -------
    numpy.ndarray
        RGB, :data:`NAN_RGB` where the value is NaN.

    Raises
    ------
    ValueError
        When ``vmax <= vmin``.
    """
    if not vmax > vmin:
        raise ValueError(f'colour scale needs vmax > vmin, got {vmin} .. {vmax}')
    values = np.asarray(rows, dtype=np.float64)
    finite = np.isfinite(values)
    scaled = np.where(finite, (values - vmin) / (vmax - vmin), 0.0)
    index = np.clip(np.round(scaled * 255.0), 0, 255).astype(np.intp)
    out = colour_table(name)[index]
    out[~finite] = NAN_RGB
    return out


def decimation(sample_rate: float, image_rate: float) -> int:
    """Return ``n`` such that every n-th frame makes the image stream (0: no stream).

    Frame ``k`` of a layer is an image when ``k % n == 0``: ``image_rate`` [Hz] in the
    frames' own time (their stamps), whatever the speed they are published at.
    """
    if image_rate <= 0:
        return 0
    return max(1, int(round(sample_rate / image_rate)))
