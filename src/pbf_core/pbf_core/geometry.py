"""Layer cross-sections of the paper's parts and of any STL file.

Layer ``l`` (0-based) of a part with layer thickness ``t`` occupies ``z`` in
``[l t, (l + 1) t]`` above the plate; its cross-section is taken at mid-layer,
``z = (l + 1/2) t`` (so a facet on a layer boundary never lies in the cutting plane).

Presets (the paper gives no dimensions for the prism, these are the project's):

* ``prism``: triangular cross-section, constant every layer, 10 mm base on the left
  along y at ``x = 0`` (``y`` from -5 to 5), apex 10 mm to the right at ``(10, 0)``,
  hatched along y (hatch angle 90 degrees) and rastered from base to apex, so tracks
  shorten towards the apex; rotation 0 per layer; height 2 mm (50 layers of 40 um).
* ``half_ellipsoid``: 12 mm along x, 8 mm along y, 4 mm high, flat base on the plate,
  centred on the origin; hatch rotated 67 degrees every layer (Section V of the paper).

Any other part comes from an STL file sliced with trimesh (:func:`stl_part`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import reduce
import math
import os
from typing import Callable, Optional, Tuple, Union

import numpy as np
import shapely
from shapely.geometry import MultiPolygon, Polygon
from shapely.geometry.polygon import orient

__all__ = ['Part', 'prism', 'half_ellipsoid', 'stl_part', 'make_part', 'part_spec_problem',
           'PART_PRESETS', 'DEFAULT_LAYER_THICKNESS']

DEFAULT_LAYER_THICKNESS = 0.04
"""Layer thickness [mm] used when none is given (the paper does not state it)."""

Section = Union[Polygon, MultiPolygon]
PART_PRESETS = ('prism', 'half_ellipsoid')


def _as_multipolygon(geom: shapely.Geometry) -> MultiPolygon:
    """Normalise a shapely geometry to an oriented MultiPolygon (possibly empty)."""
    if geom is None or geom.is_empty:
        return MultiPolygon()
    if isinstance(geom, Polygon):
        polys = [geom]
    elif isinstance(geom, MultiPolygon):
        polys = list(geom.geoms)
    else:
        polys = [g for g in getattr(geom, 'geoms', []) if isinstance(g, Polygon)]
    polys = [orient(p, 1.0) for p in polys if not p.is_empty and p.area > 0.0]
    return MultiPolygon(polys)


@dataclass(frozen=True)
class Part:
    """A part as a stack of layer cross-sections.

    Parameters
    ----------
    name : str
        ``'prism'``, ``'half_ellipsoid'`` or the STL path.
    num_layers : int
        Number of layers of the part.
    layer_thickness : float
        Layer thickness [mm].
    hatch_angle : float
        Default hatch direction of layer 0 [deg], measured from +x.
    layer_rotation : float
        Default hatch rotation from one layer to the next [deg].
    footprint : tuple of float
        ``(xmin, ymin, xmax, ymax)`` of the part's footprint over all layers [mm].
    section_at : callable
        ``z -> shapely (Multi)Polygon``, the cross-section at height ``z`` above the plate.
    """

    name: str
    num_layers: int
    layer_thickness: float
    hatch_angle: float
    layer_rotation: float
    footprint: Tuple[float, float, float, float]
    section_at: Callable[[float], Section] = field(repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (self.layer_thickness > 0.0 and math.isfinite(self.layer_thickness)):
            raise ValueError(f'layer_thickness must be > 0, got {self.layer_thickness!r}')
        if self.num_layers < 1:
            raise ValueError(f'part {self.name!r} has no layer at thickness '
                             f'{self.layer_thickness} mm')

    def layer_z(self, layer: int) -> float:
        """Height of the cutting plane of ``layer`` (mid-layer) [mm]."""
        self._check_layer(layer)
        return (layer + 0.5) * self.layer_thickness

    def section(self, layer: int) -> MultiPolygon:
        """Cross-section of ``layer`` (0-based) as an oriented MultiPolygon [mm]."""
        return _as_multipolygon(self.section_at(self.layer_z(layer)))

    def largest_layer(self) -> int:
        """Index of the layer with the largest section area."""
        areas = [self.section(k).area for k in range(self.num_layers)]
        return int(np.argmax(areas))

    def _check_layer(self, layer: int) -> None:
        if int(layer) != layer or not 0 <= layer < self.num_layers:
            raise ValueError(f'layer {layer!r} out of range 0..{self.num_layers - 1} for part '
                             f'{self.name!r}')


def _num_layers(height: float, layer_thickness: float) -> int:
    if not (layer_thickness > 0.0 and math.isfinite(layer_thickness)):
        raise ValueError(f'layer_thickness must be finite and > 0, got {layer_thickness!r}')
    return int(math.floor(height / layer_thickness + 1e-9))


def prism(base: float = 10.0, length: float = 10.0, height: float = 2.0,
          layer_thickness: float = DEFAULT_LAYER_THICKNESS) -> Part:
    """Make the triangular prism of the paper's first experiment.

    Parameters
    ----------
    base : float
        Length of the base along y at ``x = 0`` [mm] (centred on ``y = 0``).
    length : float
        Distance from the base to the apex along +x [mm].
    height : float
        Build height [mm].
    layer_thickness : float
        Layer thickness [mm].

    Returns
    -------
    Part
        Hatch angle 90 degrees (tracks along y), rotation 0 per layer.
    """
    tri = orient(Polygon([(0.0, -base / 2.0), (length, 0.0), (0.0, base / 2.0)]), 1.0)
    return Part('prism', _num_layers(height, layer_thickness), layer_thickness,
                hatch_angle=90.0, layer_rotation=0.0,
                footprint=(0.0, -base / 2.0, length, base / 2.0),
                section_at=lambda z: tri)


def half_ellipsoid(length: float = 12.0, width: float = 8.0, height: float = 4.0,
                   layer_thickness: float = DEFAULT_LAYER_THICKNESS,
                   num_vertices: int = 256) -> Part:
    """Make the half ellipsoid of the paper's second experiment, centred at the origin.

    Parameters
    ----------
    length, width, height : float
        Extent along x, along y, and height of the flat-based half ellipsoid [mm].
    layer_thickness : float
        Layer thickness [mm].
    num_vertices : int
        Vertices of each elliptical section polygon (area error about
        ``(2 pi / n)^2 / 6``, 1e-4 for 256).

    Returns
    -------
    Part
        Hatch angle 0 degrees on layer 0, rotated 67 degrees per layer.
    """
    a, b, c = length / 2.0, width / 2.0, height
    theta = np.linspace(0.0, 2.0 * np.pi, num_vertices, endpoint=False)
    unit = np.column_stack([np.cos(theta), np.sin(theta)])

    def section_at(z: float) -> Section:
        r2 = 1.0 - (z / c) ** 2
        if r2 <= 0.0:
            return MultiPolygon()
        r = math.sqrt(r2)
        return Polygon(unit * np.array([a * r, b * r]))

    return Part('half_ellipsoid', _num_layers(height, layer_thickness), layer_thickness,
                hatch_angle=0.0, layer_rotation=67.0, footprint=(-a, -b, a, b),
                section_at=section_at)


def stl_part(path: Union[str, os.PathLike], layer_thickness: float = DEFAULT_LAYER_THICKNESS,
             hatch_angle: float = 0.0, layer_rotation: float = 67.0,
             z_offset: Optional[float] = None) -> Part:
    """Load a part from an STL (or any trimesh-readable) mesh, sliced at mid-layer.

    Parameters
    ----------
    path : path-like
        Mesh file, units mm.
    layer_thickness : float
        Layer thickness [mm].
    hatch_angle, layer_rotation : float
        Default hatch angle of layer 0 and rotation per layer [deg].
    z_offset : float, optional
        Height of the build plate in mesh coordinates; default the mesh's minimum z.

    Returns
    -------
    Part
    """
    import trimesh  # local import: trimesh is only needed for STL parts

    mesh = trimesh.load(os.fspath(path), force='mesh')
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f'{os.fspath(path)!r} holds no triangle mesh')
    (xmin, ymin, zmin), (xmax, ymax, zmax) = mesh.bounds
    z0 = float(zmin if z_offset is None else z_offset)

    def section_at(z: float) -> Section:
        sec = mesh.section(plane_origin=[0.0, 0.0, z0 + z], plane_normal=[0.0, 0.0, 1.0])
        if sec is None:
            return MultiPolygon()
        loops = [Polygon(d[:, :2]) for d in sec.discrete if len(d) >= 4]
        loops = [lp if lp.is_valid else lp.buffer(0) for lp in loops]
        if not loops:
            return MultiPolygon()
        # Even-odd rule: nested loops are holes, so combine by symmetric difference.
        return reduce(lambda g, h: g.symmetric_difference(h), loops)

    return Part(os.fspath(path), _num_layers(zmax - z0, layer_thickness), layer_thickness,
                hatch_angle=hatch_angle, layer_rotation=layer_rotation,
                footprint=(float(xmin), float(ymin), float(xmax), float(ymax)),
                section_at=section_at)


def part_spec_problem(spec: Union[str, os.PathLike]) -> Optional[str]:
    """Return why ``spec`` names no part (None if it is a preset or an existing file).

    The cheap check behind the ``part`` parameters and options: :func:`make_part` itself
    also loads and slices the mesh.
    """
    name = os.fspath(spec)
    if name in PART_PRESETS or os.path.isfile(name):
        return None
    return (f"part must be {', '.join(PART_PRESETS)} or an existing STL file, "
            f'got {name!r}')


def make_part(spec: Union[str, os.PathLike],
              layer_thickness: float = DEFAULT_LAYER_THICKNESS) -> Part:
    """Part from a name (``'prism'``, ``'half_ellipsoid'``) or a mesh path.

    Raises
    ------
    ValueError
        If ``spec`` is neither a preset nor an existing file.
    """
    name = os.fspath(spec)
    if name == 'prism':
        return prism(layer_thickness=layer_thickness)
    if name == 'half_ellipsoid':
        return half_ellipsoid(layer_thickness=layer_thickness)
    if os.path.isfile(name):
        return stl_part(name, layer_thickness=layer_thickness)
    raise ValueError(f'unknown part {name!r}: expected one of {PART_PRESETS} or an STL file path')
