"""A run's configuration: the parameter sections of ``params.yaml``, parsed and checked once.

A run (``pbf demo``, ``pbf tune``, ``pbf replay``) is configured by eight sections: ``run``
(the part, the layer count, the first controlled layer, open loop or not, the layer timeout:
the fields of :class:`RunConfig`), ``hosts`` (one host, or the demo's processes split over
two network namespaces, and which runs where: :attr:`RunConfig.placement`), ``restart``
(the demo supervisor's restart policy), ``common`` (values every node that declares them
receives) and one section per node, ``scanner_bridge``, ``sim_plant``, ``voxelizer`` and
``silc``. :data:`DEFAULTS`, then the part's own defaults (:data:`PART_DEFAULTS`), complete
what a file leaves out. A node's values are ``common`` updated by its own section
(:meth:`RunConfig.node_values`); each node checks them against its parameter table.

A run directory's ``params.yaml`` is :meth:`RunConfig.to_mapping` written out whole, so that
:func:`read_run_config` gives the run's configuration back and ``pbf demo --params
RUN/params.yaml`` reruns it. An STL part is named by its path, relative to the folder of the
file that names it; a run directory keeps a copy in ``part/`` (:data:`PART_DIR`), which is
found when the run directory has moved (:func:`resolve_part`).

Units: mm, deg, W, s.
"""

import copy
from dataclasses import dataclass, field, replace
import math
import os
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple, Union

import yaml

__all__ = ['SECTIONS', 'NODE_SECTIONS', 'PROCESSES', 'HOST_LAYOUTS', 'RESTART_POLICIES',
           'DEFAULTS', 'PART_DEFAULTS', 'PARAMS_FILE', 'PART_DIR',
           'RunConfigError', 'RunConfig', 'read_run_config', 'resolve_part', 'pinned_part']

PathLike = Union[str, Path]

SECTIONS = ('run', 'hosts', 'restart', 'common', 'scanner_bridge', 'sim_plant', 'voxelizer',
            'silc')
"""The sections of a parameter file, in the order ``params.yaml`` lists them."""

NODE_SECTIONS = SECTIONS[4:]
"""The sections of one node each."""

PROCESSES = ('scanner_bridge', 'sim_plant', 'voxelizer', 'silc', 'recorder', 'monitor')
"""The processes of a demo that ``hosts.placement`` puts on a host (``monitor``: the demo's
own node, which follows the build, and ``pbf demo`` itself)."""

HOST_LAYOUTS = ('one', 'split')
"""``hosts.layout``: every process on this host, or two hosts (network namespaces)."""

RESTART_POLICIES = ('never', 'on-crash')
"""``restart.policy``: a node that dies ends the demo, or one killed by a signal (SIGKILL,
SIGSEGV, the OOM killer) is started again, at most ``max_restarts`` times."""

PARAMS_FILE = 'params.yaml'
"""The run directory's configuration file."""

PART_DIR = 'part'
"""Folder of a run directory that holds a copy of the run's STL part."""

DEFAULTS: Dict[str, Dict[str, Any]] = {
    'run': {
        'part': 'prism',
        'layers': 30,
        'control_start': 10,
        'open_loop': False,
        'layer_timeout': 120.0,
    },
    'hosts': {
        'layout': 'one',
        'link_loss': 0.0,
        'placement': {'scanner_bridge': 'machine', 'sim_plant': 'machine',
                      'voxelizer': 'machine', 'silc': 'controller', 'recorder': 'controller',
                      'monitor': 'controller'},
    },
    'restart': {'policy': 'never', 'max_restarts': 3},
    'common': {
        'layer_thickness': 0.04,
        'nominal_power': 250.0,
        'min_power': 150.0,
        'max_power': 350.0,
        'max_change': 25.0,
        'sample_rate': 2000.0,
        'speed': 800.0,
        'hatch_spacing': 0.1,
        'voxel_size': 0.5,
    },
    'scanner_bridge': {},
    'sim_plant': {},
    'voxelizer': {},
    'silc': {'gamma': 0.2, 'reference': 'auto'},
}
"""The sections of a run that a parameter file does not change."""

PART_DEFAULTS: Dict[str, Dict[str, Dict[str, Any]]] = {
    'prism': {},
    # The paper's second experiment: 4 mm high (100 layers of 40 um), gamma 0.25, and "after
    # a new configuration of the camera aperture, the reference output is 75": 12 times the
    # prism's exposure gives an interior of 75.2 px at 250 W (the prism's: 42.7 px).
    'half_ellipsoid': {'run': {'layers': 100}, 'silc': {'gamma': 0.25},
                       'sim_plant': {'exposure_scale': 12.0}},
}
"""Section values of a preset part over :data:`DEFAULTS` (an STL part has none)."""

_OPTIONS = {'part': '--part', 'layers': '--layers', 'control_start': '--control-start',
            'open_loop': '--open-loop'}
"""The command-line options that set ``run`` fields, by field."""


class RunConfigError(ValueError):
    """A parameter file or option a run cannot use; the message is one line."""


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
    if name in PART_DEFAULTS or Path(name).is_file():
        return name
    copy_path = Path(run_dir) / PART_DIR / Path(name).name
    return str(copy_path) if copy_path.is_file() else name


def resolve_part(part: str, base: Optional[PathLike] = None) -> str:
    """Return a preset part name as it is and an STL file's path made absolute.

    Parameters
    ----------
    part : str
        ``prism``, ``half_ellipsoid`` or the path of an STL file.
    base : path-like, optional
        Folder a relative path is first looked up in (that of the parameter file that names
        it); then the current directory. A file that is in neither but in ``base/part/`` is
        that copy: the parameter file is a run's ``params.yaml`` and the run directory was
        moved (:func:`pinned_part`).

    Returns
    -------
    str
        The name, or the absolute path (of the first folder holding it; of ``base``, or the
        current directory, when none does, for the caller's error).
    """
    if part in PART_DEFAULTS:
        return part
    path = Path(part).expanduser()
    if base is not None and not (path.is_file() or (Path(base) / path).is_file()):
        pinned = pinned_part(str(path), base)
        if pinned != str(path):
            return str(Path(pinned).absolute())
    if path.is_absolute():
        return str(path)
    candidates = ([Path(base) / path] if base is not None else []) + [Path.cwd() / path]
    found = next((c for c in candidates if c.is_file()), candidates[0])
    return str(found.absolute())


def _number(value: Any) -> Optional[float]:
    """Return a finite number as float, else None (booleans and strings included)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value) if math.isfinite(value) else None


@dataclass(frozen=True)
class RunConfig:
    """The configuration of one run: the ``run`` section's fields and the other sections.

    Attributes
    ----------
    part : str
        ``prism``, ``half_ellipsoid`` or the absolute path of an STL file.
    layers : int
        Layers to build (>= 1), from the bridge's ``first_layer`` on.
    control_start : int
        First layer SILC controls (>= 0); kept, and unused, in an open-loop run.
    open_loop : bool
        Nominal power throughout.
    layer_timeout : float
        Longest wait for a layer's map [s] (> 0).
    sections : mapping
        ``common`` and the node sections (:data:`NODE_SECTIONS`), each a mapping of
        parameter values; read them with :meth:`section` and :meth:`node_values`.

    Raises
    ------
    RunConfigError
        On a field of the wrong type or range, or an unknown section.
    """

    part: str = DEFAULTS['run']['part']
    layers: int = DEFAULTS['run']['layers']
    control_start: int = DEFAULTS['run']['control_start']
    open_loop: bool = DEFAULTS['run']['open_loop']
    layer_timeout: float = DEFAULTS['run']['layer_timeout']
    sections: Mapping[str, Mapping[str, Any]] = field(
        default_factory=lambda: copy.deepcopy({k: DEFAULTS[k] for k in SECTIONS[1:]}))

    def __post_init__(self) -> None:
        problem = _run_field_problem(self)
        if problem:
            raise RunConfigError(f'run.{problem[0]} {problem[1]}')
        sections = _sections_of(self.sections, 'sections')
        if 'run' in sections:
            raise RunConfigError("the run section's values are the fields, not a section")
        object.__setattr__(self, 'sections', sections)
        problem = _hosts_problem(self.section('hosts'), self.section('restart'))
        if problem:
            raise RunConfigError(problem)

    # ------------------------------------------------------------------ building

    @classmethod
    def from_mapping(cls, data: Optional[Mapping[str, Any]], source: str = 'parameters',
                     base: Optional[PathLike] = None, check: bool = False,
                     **options: Any) -> 'RunConfig':
        """Parse a parameter mapping (a ``--params`` file, a ``params.yaml``) with options.

        The result is :data:`DEFAULTS`, then the part's :data:`PART_DEFAULTS`, then
        ``data`` section by section, then ``options``.

        Parameters
        ----------
        data : mapping or None
            Sections of parameter values (None: none).
        source : str
            Where ``data`` comes from, for the messages (``--params FILE``).
        base : path-like, optional
            Folder a relative STL path of ``data`` is relative to (:func:`resolve_part`).
        check : bool
            Also load the part as the bridge will and check the layers against it, so that
            a bad STL file, more layers than the part has or a control start after the last
            layer stop a run before any process starts. A layer count that neither ``data``
            nor ``options`` gives is then lowered to the part's (the default 30 layers of an
            STL part only 1 mm high become its 25).
        **options
            ``part``, ``layers``, ``control_start``, ``open_loop`` given on the command
            line; None (or a False ``open_loop``) leaves the file's value. A ``part`` is
            relative to the current directory.

        Returns
        -------
        RunConfig
            The configuration.

        Raises
        ------
        RunConfigError
            On a mapping that is not one of sections, an unknown section or ``run`` key, a
            ``run`` value of the wrong type or range (named as the option, or as
            ``run.<key> of <source>``) and, with ``check``, a part that cannot be loaded, a
            layer count above the part's (from the bridge's ``first_layer``) or a control
            start at or after the layer count in a closed-loop run.
        """
        user = _sections_of(data, source)
        run = user.get('run', {})
        given = {k: v for k, v in options.items() if v is not None and v is not False}
        if set(given) - set(_OPTIONS):
            raise TypeError(f'unknown options {sorted(set(given) - set(_OPTIONS))}')
        if 'part' in given:
            named, where = str(given['part']), '--part'
            part = resolve_part(named)
        elif run.get('part'):
            named, where = str(run['part']), f'run.part of {source}'
            part = resolve_part(named, base)
        else:
            named, where = DEFAULTS['run']['part'], '--part'
            part = named
        merged = copy.deepcopy(DEFAULTS)
        for over in (PART_DEFAULTS.get(part, {}), user):
            for name, values in over.items():
                merged[name].update(copy.deepcopy(values))
        fields = dict(merged['run'], part=part)
        for key, value in given.items():
            fields[key] = part if key == 'part' else value
            problem = _run_field_problem(fields, key)
            if problem:
                raise RunConfigError(f'{_OPTIONS[key]} {problem[1]}')
        problem = _run_field_problem(fields)
        if problem:
            raise RunConfigError(f'run.{problem[0]} of {source} {problem[1]}')
        config = cls(sections={k: merged[k] for k in SECTIONS[1:]}, **fields)
        if check:
            config = config._checked_against_part('layers' in given or 'layers' in run, where,
                                                  named)
        return config

    @classmethod
    def load(cls, path: PathLike, source: Optional[str] = None, check: bool = False,
             **options: Any) -> 'RunConfig':
        """Read a parameter file: :meth:`from_mapping`, STL paths relative to its folder.

        ``source`` names the file in the messages (default its path).

        Raises
        ------
        RunConfigError
            When the file cannot be read or parsed, or as :meth:`from_mapping`.
        """
        path = Path(path)
        source = str(path) if source is None else source
        try:
            data = yaml.safe_load(path.read_text())
        except (OSError, yaml.YAMLError) as exc:
            raise RunConfigError(f'cannot read {source}: {exc}'.replace('\n', ' ')) from None
        return cls.from_mapping(data, source, path.parent, check, **options)

    def to_mapping(self) -> Dict[str, Dict[str, Any]]:
        """Return the sections as ``params.yaml`` holds them (a new, plain mapping)."""
        run = {k: getattr(self, k) for k in DEFAULTS['run']}
        return {'run': run, **{k: self.section(k) for k in SECTIONS[1:]}}

    def with_sections(self, over: Mapping[str, Mapping[str, Any]]) -> 'RunConfig':
        """Return this configuration with sections updated by ``over`` (``run`` fields too)."""
        sections = {k: self.section(k) for k in SECTIONS[1:]}
        fields: Dict[str, Any] = {}
        for name, values in _sections_of(over, 'the update').items():
            if name == 'run':
                fields.update(values)
            else:
                sections[name].update(values)
        return replace(self, sections=sections, **fields)

    def _checked_against_part(self, explicit_layers: bool, where: str,
                              named: str) -> 'RunConfig':
        """Return this configuration checked against its part (:meth:`from_mapping`)."""
        from .geometry import make_part, PART_PRESETS, part_spec_problem
        if part_spec_problem(self.part) is not None:
            raise RunConfigError(f"{where} must be {', '.join(PART_PRESETS)} or an existing "
                                 f'STL file, got {named!r}'
                                 + (f' ({self.part})' if named != self.part else ''))
        thickness = self.layer_thickness
        try:
            part = make_part(self.part, layer_thickness=thickness)
        except Exception as exc:  # noqa: B902 - trimesh raises many kinds on a bad file
            raise RunConfigError(f'{where}: cannot load {self.part}: {exc}') from None
        first = self.first_layer
        available = part.num_layers - first
        out = self
        if self.layers > available and not explicit_layers:
            out = replace(self, layers=max(available, 1))
        if out.layers > available:
            height = part.num_layers * thickness
            raise RunConfigError(
                f'--layers {out.layers}: the part has {part.num_layers} layers ({height:.3g} '
                f'mm at {thickness:g} mm)' + (f', {available} from layer {first}' if first
                                              else ''))
        if not out.open_loop and out.control_start >= out.layers:
            raise RunConfigError(
                f"--control-start {out.control_start} is not before the run's end (layers 0 "
                f'to {out.layers - 1}), so SILC would never act; --open-loop runs without '
                'control')
        return out

    # ------------------------------------------------------------------ reading

    def section(self, name: str) -> Dict[str, Any]:
        """Return a copy of section ``name`` (``common`` or a node's) as given."""
        if name not in SECTIONS[1:]:
            raise KeyError(f'no section {name!r}; valid: {SECTIONS[1:]}')
        return copy.deepcopy(dict(self.sections.get(name) or {}))

    def node_values(self, name: str, between: Optional[Mapping[str, Any]] = None,
                    not_common: Sequence[str] = ()) -> Dict[str, Any]:
        """Return node ``name``'s values: ``common`` updated by the node's own section.

        Parameters
        ----------
        name : str
            One of :data:`NODE_SECTIONS`.
        between : mapping, optional
            Values over ``common`` and under the node's section (a run's folders).
        not_common : sequence of str
            Keys of ``common`` the node does not take (its own section may still set them).

        Returns
        -------
        dict
            A new mapping.
        """
        if name not in NODE_SECTIONS:
            raise KeyError(f'no node section {name!r}; valid: {NODE_SECTIONS}')
        common = {k: v for k, v in self.section('common').items() if k not in not_common}
        return {**common, **dict(between or {}), **self.section(name)}

    @property
    def split_hosts(self) -> bool:
        """Return True when the demo's processes run on two hosts (``hosts.layout: split``)."""
        return self.section('hosts').get('layout', 'one') == 'split'

    @property
    def placement(self) -> Dict[str, str]:
        """Host of each of :data:`PROCESSES` (``hosts.placement`` over the defaults)."""
        out = dict(DEFAULTS['hosts']['placement'])
        out.update(self.section('hosts').get('placement') or {})
        return out

    @property
    def host_names(self) -> Tuple[str, ...]:
        """Return the hosts of :attr:`placement`, in order of first use by :data:`PROCESSES`."""
        return tuple(dict.fromkeys(self.placement[p] for p in PROCESSES))

    @property
    def link_loss(self) -> float:
        """Packets of the link between the hosts dropped at random [%] (split hosts only)."""
        return float(self.section('hosts').get('link_loss', 0.0))

    @property
    def restart_policy(self) -> str:
        """Return the supervisor's restart policy (:data:`RESTART_POLICIES`)."""
        return str(self.section('restart').get('policy', 'never'))

    @property
    def max_restarts(self) -> int:
        """Restarts of one process the policy allows in a run."""
        return int(self.section('restart').get('max_restarts', 3))

    @property
    def first_controlled_layer(self) -> Optional[int]:
        """First layer SILC controls; None in an open-loop run."""
        return None if self.open_loop else self.control_start

    @property
    def layer_thickness(self) -> float:
        """Layer thickness the bridge slices with [mm]."""
        value = _number(self.node_values('scanner_bridge').get('layer_thickness'))
        return DEFAULTS['common']['layer_thickness'] if value is None else value

    @property
    def first_layer(self) -> int:
        """First layer the bridge writes (0 unless its section sets ``first_layer``)."""
        value = _number(self.node_values('scanner_bridge').get('first_layer'))
        return 0 if value is None else int(value)

    @property
    def hatch_spacing(self) -> float:
        """Distance between the bridge's tracks [mm]."""
        value = _number(self.node_values('scanner_bridge').get('hatch_spacing'))
        return DEFAULTS['common']['hatch_spacing'] if value is None or value <= 0 else value

    @property
    def nominal_power(self) -> Optional[float]:
        """Nominal power of the bridge's jobs [W]."""
        return _number(self.node_values('scanner_bridge').get('nominal_power'))

    @property
    def gamma(self) -> Optional[float]:
        """Learning gain SILC starts the run with [W/px]."""
        return _number(self.node_values('silc').get('gamma'))

    @property
    def reference(self) -> Optional[float]:
        """y_d [px] that SILC is given, when a number; None for ``auto`` (its own rule)."""
        return _number(self.node_values('silc').get('reference'))

    def hatch_angle(self, layer: int, part: Any = None) -> float:
        """Return the bridge's hatch direction of ``layer`` [deg from +x, in 0..180).

        As the bridge: its ``hatch_angle`` and ``layer_rotation`` where given (>= 0), else
        those of ``part`` (:class:`pbf_core.geometry.Part`); without a part, 0 and 0.
        """
        values = self.node_values('scanner_bridge')
        a0 = _number(values.get('hatch_angle'))
        rot = _number(values.get('layer_rotation'))
        if a0 is None or a0 < 0:
            a0 = float(part.hatch_angle) if part is not None else 0.0
        if rot is None or rot < 0:
            rot = float(part.layer_rotation) if part is not None else 0.0
        return float((a0 + int(layer) * rot) % 180.0)

    def make_part(self) -> Any:
        """Return the run's part (:func:`pbf_core.geometry.make_part`), None if it cannot be.

        None for an STL file that is not there (nor in the run directory's ``part/``).
        """
        from .geometry import make_part
        try:
            return make_part(self.part, layer_thickness=self.layer_thickness)
        except (ValueError, OSError):
            return None

    def plant_description(self) -> str:
        """Say in a line which simulated plant the run has (its ``absorptivity_curve``).

        The calibration to the paper's machine (:data:`pbf_core.plant.PAPER_MACHINE_CURVE`,
        what ``pbf demo`` writes when the file gives no curve), the bare conduction plant
        (an empty curve, or none), or another curve.
        """
        text = self.section('sim_plant').get('absorptivity_curve') or ''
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


def _keys_and_choice(name: str, values: Mapping[str, Any], key: str,
                     choices: Sequence[str]) -> Optional[str]:
    """Return the problem of section ``name``'s keys or of its ``key`` (one of ``choices``)."""
    extra = set(values) - set(DEFAULTS[name])
    if extra:
        return f'unknown {name} keys {sorted(extra)}; valid: {sorted(DEFAULTS[name])}'
    choice = values.get(key, DEFAULTS[name][key])
    if choice not in choices:
        return f"{name}.{key} must be one of {', '.join(choices)}, got {choice!r}"
    return None


def _hosts_problem(hosts: Mapping[str, Any], restart: Mapping[str, Any]) -> Optional[str]:
    """Return the one-line problem of the ``hosts`` and ``restart`` sections, or None."""
    problem = (_keys_and_choice('hosts', hosts, 'layout', HOST_LAYOUTS)
               or _keys_and_choice('restart', restart, 'policy', RESTART_POLICIES))
    if problem:
        return problem
    layout = hosts.get('layout', 'one')
    loss = _number(hosts.get('link_loss', 0.0))
    if loss is None or not 0 <= loss < 100:
        return f"hosts.link_loss must be a percentage in [0, 100), got {hosts.get('link_loss')!r}"
    if loss and layout != 'split':
        return 'hosts.link_loss (--link-loss) needs hosts.layout: split (--hosts split)'
    placement = hosts.get('placement') or {}
    if not isinstance(placement, Mapping):
        return f'hosts.placement must map processes to hosts, got {placement!r}'
    unknown = set(placement) - set(PROCESSES)
    if unknown:
        return f'hosts.placement: unknown processes {sorted(unknown)}; valid: {list(PROCESSES)}'
    merged = dict(DEFAULTS['hosts']['placement'], **placement)
    bad = {p: h for p, h in merged.items()
           if not (isinstance(h, str) and h.isalnum() and 0 < len(h) <= 12)}
    if bad:
        return f'hosts.placement: host names must be 1-12 letters or digits, got {bad}'
    if layout == 'split' and len(set(merged.values())) != 2:
        return ('hosts.placement must name exactly two hosts for a split layout, got '
                f'{sorted(set(merged.values()))}')
    count = restart.get('max_restarts', 3)
    if isinstance(count, bool) or not isinstance(count, int) or count < 0:
        return f'restart.max_restarts must be an integer >= 0, got {count!r}'
    return None


def _sections_of(data: Any, source: str) -> Dict[str, Dict[str, Any]]:
    """Return a parameter mapping's sections as dicts, or raise RunConfigError."""
    data = {} if data is None else data
    if not isinstance(data, Mapping):
        raise RunConfigError(f'{source} must hold a mapping of sections')
    unknown = set(data) - set(SECTIONS)
    if unknown:
        raise RunConfigError(f'{source}: unknown sections {sorted(unknown)}; valid: '
                             f'{sorted(SECTIONS)}')
    out = {}
    for name, values in data.items():
        if values is not None and not isinstance(values, Mapping):
            raise RunConfigError(f'{source}: section {name} must be a mapping, got {values!r}')
        out[name] = copy.deepcopy(dict(values or {}))
    extra = set(out.get('run', {})) - set(DEFAULTS['run'])
    if extra:
        raise RunConfigError(f'{source}: unknown run keys {sorted(extra)}; valid: '
                             f"{sorted(DEFAULTS['run'])}")
    return out


_RUN_FIELDS = (
    ('part', lambda v: isinstance(v, (str, os.PathLike)) and str(v) != '',
     'a part name or an STL file path'),
    ('layers', lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 1,
     'an integer >= 1'),
    ('control_start', lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 0,
     'an integer >= 0'),
    ('open_loop', lambda v: isinstance(v, bool), 'true or false'),
    ('layer_timeout', lambda v: _number(v) is not None and v > 0, 'a number of seconds > 0'),
)


def _run_field_problem(fields: Any, only: Optional[str] = None) -> Optional[Tuple[str, str]]:
    """Return ``(key, 'must be ..., got ...')`` of the first bad ``run`` field, else None."""
    for key, ok, what in _RUN_FIELDS:
        if only not in (None, key):
            continue
        value = fields[key] if isinstance(fields, Mapping) else getattr(fields, key)
        if not ok(value):
            return key, f'must be {what}, got {value!r}'
    return None


def read_run_config(run_dir: PathLike) -> RunConfig:
    """Return the configuration of a run directory (its ``params.yaml``).

    Raises
    ------
    RunConfigError
        When ``params.yaml`` is missing, unreadable or not a valid parameter file.
    """
    return RunConfig.load(Path(run_dir) / PARAMS_FILE)
