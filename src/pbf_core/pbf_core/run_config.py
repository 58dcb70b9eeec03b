"""What a run's ``params.yaml`` says: its part, hatch, gains and plant.

``params.yaml`` of a run directory holds the sections ``run``, ``common``, ``scanner_bridge``,
``sim_plant``, ``voxelizer`` and ``silc`` (``pbf demo``, ``pbf tune``). The functions here read
the values the metrics and the report need from it; units are mm, deg and W.
"""

import math
from pathlib import Path
from typing import Any, Dict, Optional, Sequence, Union

import yaml

from . import regions

__all__ = ['PART_DIR', 'DEFAULT_HATCH_SPACING', 'read_params', 'as_float', 'as_int',
           'find_key', 'part_name', 'silc_gamma', 'plant_description', 'hatch_angle_of_layer',
           'corner_width_of', 'pinned_part', 'part_of_params']

PART_DIR = 'part'
"""Folder of a run directory that holds a copy of the run's STL part (``pbf demo``)."""

DEFAULT_HATCH_SPACING = 0.1
"""Hatch spacing [mm] when ``params.yaml`` gives none (the scanner bridge's default)."""

# Part defaults of hatch angle and rotation [deg] (pbf_core.geometry presets).
_PART_HATCH = {'prism': (90.0, 0.0), 'half_ellipsoid': (0.0, 67.0)}

PathLike = Union[str, Path]


def read_params(run_dir: PathLike) -> Dict[str, Any]:
    """Read ``params.yaml`` of a run (empty dict if missing, not a mapping or unreadable)."""
    path = Path(run_dir) / 'params.yaml'
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError):
        return {}
    return data if isinstance(data, dict) else {}


def find_key(data: Any, names: Sequence[str]) -> Any:
    """Return the first value found under one of ``names`` in nested dicts (breadth first)."""
    queue = [data]
    while queue:
        cur = queue.pop(0)
        if isinstance(cur, dict):
            for name in names:
                if name in cur and not isinstance(cur[name], dict):
                    return cur[name]
            queue.extend(v for v in cur.values() if isinstance(v, dict))
    return None


def as_float(value: Any) -> Optional[float]:
    if isinstance(value, bool) or value is None:
        return None
    try:
        out = float(value)
    except (TypeError, ValueError):
        return None
    return out if math.isfinite(out) else None


def as_int(value: Any) -> Optional[int]:
    out = as_float(value)
    return None if out is None else int(out)


def part_name(params: Dict[str, Any]) -> str:
    name = find_key(params, ('part', 'part_name', 'name'))
    return str(name) if name is not None else ''


def silc_gamma(params: Dict[str, Any]) -> Optional[float]:
    """Return SILC's learning gain ``gamma`` from run parameters (nested too), None if absent."""
    return as_float(find_key(params, ('gamma',)))


def plant_description(params: Dict[str, Any]) -> Optional[str]:
    """Say in a line which simulated plant a run had, from its ``params.yaml``.

    Parameters
    ----------
    params : dict
        Run parameters with a ``sim_plant`` section (``pbf demo``, ``pbf tune``).

    Returns
    -------
    str or None
        The calibration to the paper's machine (the default,
        :data:`pbf_core.plant.PAPER_MACHINE_CURVE`), the bare conduction plant (an empty
        ``absorptivity_curve``, or none: the default before the calibration) or another
        curve; None for parameters without a ``sim_plant`` section.
    """
    sim = params.get('sim_plant') if isinstance(params, dict) else None
    if not isinstance(sim, dict):
        return None
    text = sim.get('absorptivity_curve') or ''
    if not text:
        return 'bare conduction: constant absorptivity, interior area ~ P^1.5'
    from . import plant
    try:
        curve = plant.parse_absorptivity_curve(str(text))
    except ValueError:
        return f'absorptivity curve {text} (unreadable)'
    if curve == plant.PAPER_MACHINE_CURVE:
        return "calibrated to the paper's machine: interior area ~ P^3 (PAPER_MACHINE_CURVE)"
    return f'absorptivity curve {text} (not the default; pbf plant-curve shows its curve)'


def hatch_angle_of_layer(params: Dict[str, Any], layer: int) -> float:
    """Hatch direction of ``layer`` [deg from +x, in 0..180] from the run parameters.

    ``hatch_angle`` and ``layer_rotation`` are looked for anywhere in
    ``params`` (nested mappings too); missing ones take the part's default
    (prism 90 and 0, half ellipsoid 0 and 67, others 0 and 0).
    """
    name = Path(part_name(params)).stem
    a0, rot = _PART_HATCH.get(name, (0.0, 0.0))
    angle = as_float(find_key(params, ('hatch_angle',)))
    rotation = as_float(find_key(params, ('layer_rotation', 'rotation')))
    a0 = a0 if angle is None else angle
    rot = rot if rotation is None else rotation
    return float((a0 + int(layer) * rot) % 180.0)


def corner_width_of(params: Dict[str, Any], voxel_size: float,
                    tracks: int = regions.CORNER_TRACKS) -> float:
    """Width of the corner band [voxels] of a run (:func:`pbf_core.regions.corner_width`).

    ``hatch_spacing`` [mm] is looked for anywhere in ``params`` (nested mappings too),
    else :data:`DEFAULT_HATCH_SPACING`.
    """
    spacing = as_float(find_key(params, ('hatch_spacing',)))
    spacing = DEFAULT_HATCH_SPACING if spacing is None or spacing <= 0.0 else spacing
    return regions.corner_width(spacing, voxel_size, tracks)


def pinned_part(name: str, run_dir: PathLike) -> str:
    """Return the run directory's copy of an STL part that is not where ``name`` says.

    Parameters
    ----------
    name : str
        A part name or STL path, as a run's ``params.yaml`` gives it.
    run_dir : path-like
        The run directory (where ``params.yaml`` is).

    Returns
    -------
    str
        ``run_dir/part/<file name>`` when ``name`` is no preset, no file, and that copy
        exists (the run directory was moved); else ``name``.
    """
    from . import geometry
    if name in geometry.PART_PRESETS or Path(name).is_file():
        return name
    copy = Path(run_dir) / PART_DIR / Path(name).name
    return str(copy) if copy.is_file() else name


def part_of_params(params: Dict[str, Any], run_dir: Optional[PathLike] = None) -> Any:
    """Make the part of run parameters (``part``, ``layer_thickness``); None if it cannot be.

    Parameters
    ----------
    params : dict
        ``params.yaml`` of a run (nested mappings too).
    run_dir : path-like, optional
        The run directory: an STL file that is not at the path ``params`` names is looked
        for in its :data:`PART_DIR` (where ``pbf demo`` keeps a copy), so that a run
        directory that was moved still has its part.

    Returns
    -------
    pbf_core.geometry.Part or None
        None without a part name, or for an STL file that is not there.
    """
    from . import geometry
    name = part_name(params)
    thickness = as_float(find_key(params, ('layer_thickness',)))
    if not name:
        return None
    if run_dir is not None:
        name = pinned_part(name, run_dir)
    try:
        return geometry.make_part(name, layer_thickness=thickness or
                                  geometry.DEFAULT_LAYER_THICKNESS)
    except (ValueError, OSError):
        return None
