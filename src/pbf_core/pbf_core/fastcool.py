r"""The fast-cooling study of the paper's Fig. fast_cool (Section IV, Theorem 3 remark).

A 1 W laser pulse, held for one sample period, strikes the element at the corner of a right
angle of a steel part; every face is adiabatic (a quarter-space block deep and wide enough
that its far faces do not matter over the span studied). The paper samples at 2 kHz, with
a 400 um sample distance and a 100 um hatch, and argues that the corner cools fast enough
between two samples for ``D_L`` to be strictly diagonally dominant (Eq. D_remark).

:func:`fast_cooling_study` sweeps the sample rate (default 2, 5, 10, 20 and 50 kHz at the
paper's 0.8 m/s, so the sample distance is ``v / f``: 400 um down to 16 um) and reports for
each rate:

* the corner response curve ``T_c(k dt)``, ``k = 1, 2, ...`` (K per 1 W pulse), with the
  octant point-source solution ``8 Q / (rho c (4 pi alpha t)^1.5)``, ``Q = 1 W x dt``, for
  comparison at late times;
* the curve's adjacent ratio ``T_c(2 dt) / T_c(dt)`` (the paper's coarse evaluation of
  Eq. D_remark for a voxel struck twice in a row);
* ``D_L`` of a raster that starts at the corner (tracks along x, boustrophedon), with the
  Example 2 measurement, its Eq. D_remark ratio and its strict diagonal dominance.

Model: :class:`pbf_core.thermal.ThermalModel` with ``bottom='adiabatic'``, the paper's steel,
a 0.1 x 0.1 x 0.04 mm mesh by default, point laser mask.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Sequence, Tuple

import numpy as np

from .controllability import (adjacent_ratio, AdjacentRatioResult, diagonal_dominance,
                              DominanceResult)
from .layer_model import d_l_dense
from .thermal import Material, STEEL, ThermalModel

__all__ = ['FastCoolingPoint', 'FastCoolingStudy', 'corner_raster', 'fast_cooling_study']


@dataclass(frozen=True)
class FastCoolingPoint:
    """Result of the study at one sample rate.

    Attributes
    ----------
    sample_rate : float
        [Hz].
    sample_distance : float
        ``speed / sample_rate`` [mm].
    times : numpy.ndarray
        ``k dt`` [s], ``k = 1 .. len``.
    response : numpy.ndarray
        Corner-element temperature [K] after a 1 W pulse held over ``[0, dt)``.
    analytic : numpy.ndarray
        Octant point-source temperature at the corner for the same energy [K].
    curve_ratio : float
        ``response[1] / response[0]``.
    d_l_ratio : AdjacentRatioResult
        Eq. D_remark over ``D_L`` of the corner raster.
    d_l_dominance : DominanceResult
        Strict diagonal dominance of that ``D_L``.
    num_samples : int
        ``N_t`` of the raster.
    """

    sample_rate: float
    sample_distance: float
    times: np.ndarray
    response: np.ndarray
    analytic: np.ndarray
    curve_ratio: float
    d_l_ratio: AdjacentRatioResult
    d_l_dominance: DominanceResult
    num_samples: int

    @property
    def holds(self) -> bool:
        """``D_L`` strictly diagonally dominant at this rate."""
        return self.d_l_dominance.holds


@dataclass(frozen=True)
class FastCoolingStudy:
    """The sweep: one :class:`FastCoolingPoint` per sample rate, with the parameters."""

    points: Tuple[FastCoolingPoint, ...]
    speed: float
    hatch: float
    spacing: Tuple[float, float, float]
    shape: Tuple[int, int, int]
    material: Material

    @property
    def margins(self) -> np.ndarray:
        """Relative dominance margin of ``D_L`` per rate."""
        return np.array([p.d_l_dominance.relative_margin for p in self.points])


def corner_raster(sample_distance: float, hatch: float, track_length: float,
                  num_tracks: int, spacing: Sequence[float]) -> np.ndarray:
    """Raster from the corner: tracks along +x / -x (boustrophedon), ``hatch`` apart in y.

    Positions start half an element inside the corner; returns ``(N_t + 1, 2)`` [mm].
    """
    for name, v in (('sample_distance', sample_distance), ('hatch', hatch),
                    ('track_length', track_length)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f'{name} must be a positive length in mm, got {v!r}')
    if isinstance(num_tracks, bool) or not isinstance(num_tracks, int) or num_tracks < 1:
        raise ValueError(f'num_tracks must be a positive integer, got {num_tracks!r}')
    x0, y0 = spacing[0] / 2, spacing[1] / 2
    xs = x0 + sample_distance * np.arange(int(math.floor(track_length / sample_distance)) + 1)
    pos = []
    for t in range(num_tracks):
        row = xs if t % 2 == 0 else xs[::-1]
        pos.extend((x, y0 + t * hatch) for x in row)
    return np.array(pos)


def fast_cooling_study(sample_rates: Sequence[float] = (2e3, 5e3, 1e4, 2e4, 5e4),
                       speed: float = 800.0, hatch: float = 0.1,
                       spacing: Sequence[float] = (0.1, 0.1, 0.04),
                       shape: Sequence[int] = (16, 12, 20), material: Material = STEEL,
                       track_length: float = 0.8, num_tracks: int = 3,
                       span: float = 10e-3) -> FastCoolingStudy:
    """Run the Fig. fast_cool study over ``sample_rates``.

    Parameters
    ----------
    sample_rates : sequence of float
        Camera rates [Hz] (the paper: 2 kHz).
    speed : float
        Scan speed [mm/s] (0.8 m/s).
    hatch : float
        Hatch spacing [mm] (100 um).
    spacing : (float, float, float)
        Mesh [mm].
    shape : (int, int, int)
        Block of elements; element (0, 0, top) is the corner.
    material : Material
        Default: the paper's steel.
    track_length : float
        Length of the raster tracks [mm].
    num_tracks : int
        Tracks of the raster.
    span : float
        Length of the response curve [s].

    Returns
    -------
    FastCoolingStudy
    """
    rates = np.asarray(sample_rates, dtype=float)
    if rates.ndim != 1 or rates.size == 0 or not np.all(np.isfinite(rates)) \
            or np.any(rates <= 0):
        raise ValueError('sample_rates must be a non-empty sequence of positive rates in Hz')
    for name, v in (('speed', speed), ('span', span)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f'{name} must be positive, got {v!r}')
    points = []
    for rate in rates:
        dt = 1.0 / rate
        model = ThermalModel(shape, spacing, dt, material=material, bottom='adiabatic')
        corner = model.top_indices[0]
        h = model.laser_mask((spacing[0] / 2, spacing[1] / 2))
        n_curve = max(2, int(round(span * rate)))
        x = model.step(np.zeros(model.num_states), h, 1.0)
        resp = [x[corner]]
        for _ in range(n_curve - 1):
            x = model.step(x)
            resp.append(x[corner])
        resp = np.array(resp)
        times = dt * np.arange(1, n_curve + 1)
        rc = material.volumetric_heat_capacity
        analytic = 8 * dt / (rc * (4 * math.pi * material.diffusivity * times) ** 1.5)
        dist = speed / rate
        pos = corner_raster(dist, hatch, track_length, num_tracks, spacing)
        masks = model.laser_masks(pos[:-1])
        meas = model.measurement_vectors(pos, 'last_laser')
        d = d_l_dense(model, masks, meas)
        points.append(FastCoolingPoint(
            sample_rate=float(rate), sample_distance=dist, times=times, response=resp,
            analytic=analytic, curve_ratio=float(resp[1] / resp[0]),
            d_l_ratio=adjacent_ratio(d), d_l_dominance=diagonal_dominance(d),
            num_samples=d.shape[0]))
    return FastCoolingStudy(points=tuple(points), speed=float(speed), hatch=float(hatch),
                            spacing=tuple(float(v) for v in spacing),
                            shape=tuple(int(v) for v in shape), material=material)
