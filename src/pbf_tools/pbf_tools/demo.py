"""``pbf demo``: the closed loop on the simulated plant, every node its own process.

The demo writes a run directory, starts ``ros2 bag record`` and the SILC, voxelizer, sim
plant and scanner bridge nodes with ``ros2 run`` and a parameter file each, on a ROS domain
of its own, shows progress layer by layer, stops everything at the end (or on Ctrl-C, or
when a node dies, with that node's log tail), and writes ``summary.json`` and the report.
Its last line of output is the run directory.

Run directory::

    params.yaml        everything needed to rerun (``pbf demo --params RUN/params.yaml``)
    part/<name>.stl    a copy of the STL file of a part given as one (params.yaml names it)
    config/<node>.yaml the ROS parameter file each node was started with
    jobs/              scan_<layer>.xml and scan_<layer>.rtc5 written by the bridge
    layers/            layer_<l>.npz (voxelizer) and power_<l>.npz (SILC)
    silc_state/        the SILC node's saved state
    bag/               rosbag2 bag, MCAP storage, of the five /pbf topics
    logs/<node>.log    each process's output
    report/index.html  the figures;  summary.json  per-layer metrics
"""

import argparse
import copy
import datetime
import math
import os
from pathlib import Path
import shutil
import sys
import time
from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import yaml

from .procs import allocate_domain, ProcessGroup, stop_requests, tail

# /parameter_events holds every parameter change made while the build runs (for example
# ``ros2 param set /silc gamma 0.25``); ``pbf replay`` re-applies them at the same layer.
PARAMETER_EVENTS = '/parameter_events'
TOPICS = ('/pbf/job', '/pbf/melt_pool', '/pbf/layer_done', '/pbf/voxel_map',
          '/pbf/power_table', PARAMETER_EVENTS)

NODES = (
    # (name, package, executable, params-table module)
    ('silc', 'pbf_silc', 'silc_node', 'pbf_silc.node'),
    ('voxelizer', 'pbf_voxelizer', 'voxelizer_node', 'pbf_voxelizer.node'),
    ('sim_plant', 'pbf_sim_plant', 'sim_plant_node', 'pbf_sim_plant.node'),
    ('scanner_bridge', 'pbf_scanner_bridge', 'scanner_bridge_node', 'pbf_scanner_bridge.node'),
)

DEFAULTS: Dict[str, Dict[str, Any]] = {
    'run': {
        'part': 'prism',
        'layers': 30,
        'control_start': 10,
        'open_loop': False,
        'layer_timeout': 120.0,
    },
    # Values every node that declares them receives.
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

PART_DEFAULTS: Dict[str, Dict[str, Dict[str, Any]]] = {
    'prism': {},
    # The paper's second experiment: 4 mm high (100 layers of 40 um), gamma 0.25, and "after
    # a new configuration of the camera aperture, the reference output is 75": 12 times the
    # prism's exposure gives an interior of 75.2 px at 250 W (the prism's: 42.7 px).
    'half_ellipsoid': {'run': {'layers': 100}, 'silc': {'gamma': 0.25},
                       'sim_plant': {'exposure_scale': 12.0}},
}


class DemoError(RuntimeError):
    """A demo that cannot run or did not finish; the message is one line for the user."""


def merge(base: Dict[str, Any], over: Dict[str, Any]) -> Dict[str, Any]:
    """Return ``base`` updated section by section with ``over`` (neither is changed)."""
    out = copy.deepcopy(base)
    for section, values in (over or {}).items():
        if isinstance(values, dict) and isinstance(out.get(section), dict):
            out[section].update(values)
        else:
            out[section] = copy.deepcopy(values)
    return out


def build_params(args: argparse.Namespace, plant: bool = True) -> Dict[str, Any]:
    """Return the run's parameters: defaults, part defaults, ``--params`` file, options.

    With ``plant`` (a run that starts the simulated plant) the ``sim_plant`` section gets the
    plant node's default ``absorptivity_curve`` written out, and an ``absorptivity`` that
    curve would override is refused; ``pbf replay``, which runs no plant, leaves it as given.
    """
    user: Dict[str, Any] = {}
    if args.params:
        path = Path(args.params)
        try:
            user = yaml.safe_load(path.read_text()) or {}
        except (OSError, yaml.YAMLError) as exc:
            raise DemoError(f'cannot read --params {path}: {exc}') from None
        if not isinstance(user, dict):
            raise DemoError(f'--params {path} must hold a mapping of sections')
        unknown = set(user) - set(DEFAULTS)
        if unknown:
            raise DemoError(f'--params {path}: unknown sections {sorted(unknown)}; valid: '
                            f'{sorted(DEFAULTS)}')
    source, typed = '--part', args.part
    if args.part:
        part = resolve_part(args.part)
    elif (user.get('run') or {}).get('part'):
        typed = str(user['run']['part'])
        part = resolve_part(typed, Path(args.params).parent)
        source = f'run.part of {args.params}'
    else:
        part = DEFAULTS['run']['part']
    key = part if part in PART_DEFAULTS else 'stl'
    params = merge(merge(DEFAULTS, PART_DEFAULTS.get(key, {})), user)
    sim = params['sim_plant']
    if plant and 'absorptivity_curve' not in sim:
        # The plant node's default, written out so that params.yaml names the plant it ran.
        if 'absorptivity' in sim:
            raise DemoError(f"--params {args.params}: sim_plant absorptivity {sim['absorptivity']}"
                            " needs absorptivity_curve: '' beside it (the default curve, the "
                            "calibration to the paper's machine, sets the absorptivity at "
                            'every power)')
        from pbf_core.plant import format_absorptivity_curve, PAPER_MACHINE_CURVE
        sim['absorptivity_curve'] = format_absorptivity_curve(PAPER_MACHINE_CURVE)
    run = params['run']
    run['part'] = part
    if args.layers is not None:
        run['layers'] = args.layers
    if args.control_start is not None:
        run['control_start'] = args.control_start
    if args.open_loop:
        run['open_loop'] = True
    from pbf_core.geometry import PART_PRESETS, part_spec_problem
    if part_spec_problem(part) is not None:
        raise DemoError(f"{source} must be {', '.join(PART_PRESETS)} or an existing STL file, "
                        f'got {typed!r}' + (f' ({part})' if typed != part else ''))
    if not (isinstance(run['layers'], int) and run['layers'] >= 1):
        raise DemoError(f"--layers must be an integer >= 1, got {run['layers']!r}")
    if not (isinstance(run['control_start'], int) and run['control_start'] >= 0):
        raise DemoError(f"--control-start must be an integer >= 0, got {run['control_start']!r}")
    explicit = args.layers is not None or 'layers' in (user.get('run') or {})
    check_part_and_layers(params, source, explicit)
    return params


def check_part_and_layers(params: Dict[str, Any], source: str = '--part',
                          explicit_layers: bool = True) -> None:
    """Load the run's part as the nodes will and check the layer options against it.

    So that a bad STL file, more layers than the part has or a control start after the
    last layer stop the demo before any process starts, in one line, instead of a node
    failing (or the demo waiting for layers the bridge will never write).

    Parameters
    ----------
    params : dict
        The run's parameters (:func:`build_params`); ``run.layers`` is lowered to the
        part's layer count when it was not asked for (``explicit_layers`` False: the
        default 30 layers of an STL part only 1 mm high become its 25).
    source : str
        Where the part was named, for the message.
    explicit_layers : bool
        Whether the user gave the layer count (``--layers`` or ``run.layers``).

    Raises
    ------
    DemoError
        On a part that cannot be loaded, a ``run.layers`` the user gave above the part's
        layer count (from the bridge's ``first_layer``), or ``run.control_start`` at or
        after ``run.layers`` in a closed-loop run.
    """
    from pbf_core.geometry import make_part
    run = params['run']
    bridge = {**params['common'], **params['scanner_bridge']}
    thickness = float(bridge.get('layer_thickness', DEFAULTS['common']['layer_thickness']))
    try:
        part = make_part(run['part'], layer_thickness=thickness)
    except Exception as exc:  # trimesh raises many kinds on a file it cannot read
        raise DemoError(f"{source}: cannot load {run['part']}: {exc}") from None
    first = int(bridge.get('first_layer', 0))
    available = part.num_layers - first
    if run['layers'] > available and not explicit_layers:
        run['layers'] = max(available, 1)
    if run['layers'] > available:
        height = part.num_layers * thickness
        raise DemoError(
            f"--layers {run['layers']}: the part has {part.num_layers} layers ({height:.3g} mm "
            f'at {thickness:g} mm)' + (f', {available} from layer {first}' if first else ''))
    if not run['open_loop'] and run['control_start'] >= run['layers']:
        raise DemoError(
            f"--control-start {run['control_start']} is not before the run's end (layers 0 to "
            f"{run['layers'] - 1}), so SILC would never act; --open-loop runs without control")


def resolve_part(part: str, base: Optional[Path] = None) -> str:
    """Return a preset part name as it is and an STL file's path made absolute.

    Parameters
    ----------
    part : str
        ``prism``, ``half_ellipsoid`` or the path of an STL file.
    base : Path, optional
        Folder a relative path is first looked up in (that of the ``--params`` file that
        names it); then the current directory. A file that is in neither but in
        ``base/part/`` is that copy: the ``--params`` file is a run's ``params.yaml`` and
        the run directory was moved (:func:`pbf_core.run_config.pinned_part`).

    Returns
    -------
    str
        The name, or the absolute path (of the first folder holding it; of ``base``, or the
        current directory, when none does, for the caller's error).
    """
    from pbf_core.run_config import pinned_part
    if part in PART_DEFAULTS:
        return part
    path = Path(part).expanduser()
    if base is not None and not (path.is_file() or (Path(base) / path).is_file()):
        copy = pinned_part(str(path), base)
        if copy != str(path):
            return str(Path(copy).absolute())
    if path.is_absolute():
        return str(path)
    candidates = ([Path(base) / path] if base is not None else []) + [Path.cwd() / path]
    found = next((c for c in candidates if c.is_file()), candidates[0])
    return str(found.absolute())


def pin_part(params: Dict[str, Any], run_dir: Path) -> Dict[str, Any]:
    """Copy a run's STL part into ``run_dir/part/`` and point the parameters at the copy.

    So that the run directory keeps what was built: ``params.yaml`` and every node's file
    name the copy, which a later change or removal of the user's file does not touch (and
    which :func:`pbf_core.run_config.part_of_params` finds when the run directory has moved).

    Parameters
    ----------
    params : dict
        The run's parameters (:func:`build_params`); not modified.
    run_dir : Path
        The run directory.

    Returns
    -------
    dict
        ``params`` itself for a preset part, else a copy naming the STL copy.
    """
    from pbf_core.run_config import PART_DIR
    part = str(params['run']['part'])
    if part in PART_DEFAULTS:
        return params
    source = Path(part)
    dest = (run_dir / PART_DIR / source.name).absolute()
    dest.parent.mkdir(parents=True, exist_ok=True)
    if not (dest.exists() and os.path.samefile(source, dest)):
        shutil.copyfile(source, dest)
    pinned = copy.deepcopy(params)
    pinned['run']['part'] = str(dest)
    return pinned


def node_parameters(params: Dict[str, Any], name: str, run_dir: Path) -> Dict[str, Any]:
    """Return the ROS parameters of node ``name`` for this run."""
    run = params['run']
    values = dict(params['common'])
    values['part'] = run['part']
    values['num_layers'] = run['layers']
    if name == 'silc':
        values.update(start_layer=(run['layers'] + 1 if run['open_loop']
                                   else run['control_start']),
                      state_dir=str(run_dir / 'silc_state'),
                      output_dir=str(run_dir / 'layers'))
    elif name == 'voxelizer':
        values.update(output_dir=str(run_dir / 'layers'))
    elif name == 'scanner_bridge':
        # Voxelizer, plant and recorder (which subscribes once it has seen the bridge).
        values.update(job_dir=str(run_dir / 'jobs'), wait_for_subscribers=3)
    elif name == 'sim_plant':
        # The plant's min/max_power are the laser's range (what a machine refuses to run),
        # not the controller's limits of the common section.
        values.pop('min_power', None)
        values.pop('max_power', None)
        values.update(realtime=False, wait_for_subscribers=2)
    values.update(params.get(name) or {})
    return values


def declared_names(module: str) -> List[str]:
    """Return the parameter names a node module declares (its ``PARAMS`` table)."""
    mod = __import__(module, fromlist=['PARAMS'])
    return [p.name for p in mod.PARAMS]


def write_node_config(path: Path, node_name: str, values: Dict[str, Any],
                      names: Sequence[str]) -> None:
    """Write a ROS 2 parameter file holding the values the node declares."""
    ros_params = {k: values[k] for k in names if k in values}
    path.write_text(yaml.safe_dump({node_name: {'ros__parameters': ros_params}},
                                   sort_keys=True))


class Monitor:
    """The demo's own node: watches maps and tables, and the graph."""

    def __init__(self, domain_id: int, layers_dir: Path) -> None:
        import rclpy
        from pbf_interfaces.msg import LayerDone, PowerTable, VoxelMap
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        from .qos import LATCHED_SUB_QOS
        self.rclpy = rclpy
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node('pbf_demo_monitor', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.layers_dir = layers_dir
        self.maps: Dict[int, Any] = {}
        self.tables: Dict[int, Any] = {}
        self.new_maps: List[int] = []
        qos = LATCHED_SUB_QOS
        self.node.create_subscription(VoxelMap, '/pbf/voxel_map', self._on_map, qos)
        self.node.create_subscription(PowerTable, '/pbf/power_table', self._on_table, qos)
        # Not read: the subscription makes the monitor one of the layer_done listeners the
        # demo waits for before the first job, like the voxelizer and the recorder.
        self.node.create_subscription(LayerDone, '/pbf/layer_done', lambda msg: None, qos)

    def publishers(self) -> Dict[str, Any]:
        """Create and return publishers of the replay inputs (job, frames, layer done)."""
        from pbf_interfaces.msg import LayerDone, LayerJob, MeltPoolFrame

        from .qos import LATCHED_QOS, STREAM_QOS
        return {
            '/pbf/job': self.node.create_publisher(LayerJob, '/pbf/job', LATCHED_QOS),
            '/pbf/melt_pool': self.node.create_publisher(MeltPoolFrame, '/pbf/melt_pool',
                                                         STREAM_QOS),
            '/pbf/layer_done': self.node.create_publisher(LayerDone, '/pbf/layer_done',
                                                          LATCHED_QOS),
        }

    def _on_map(self, msg) -> None:
        if msg.layer not in self.maps:
            self.new_maps.append(msg.layer)
        self.maps[msg.layer] = msg

    def _on_table(self, msg) -> None:
        self.tables[msg.layer] = msg

    def spin(self, timeout: float) -> None:
        """Handle what arrived, waiting at most ``timeout`` s for the first callback."""
        self.executor.spin_once(timeout_sec=timeout)

    def subscribers(self, topic: str) -> int:
        """Return the number of subscriptions to ``topic`` in the graph."""
        return self.node.count_subscribers(topic)

    def set_parameters(self, node_name: str, parameters: List[Any],
                       timeout: float = 30.0) -> None:
        """Set parameters of another node through its ``set_parameters`` service.

        Parameters
        ----------
        node_name : str
            Absolute node name (``/silc``).
        parameters : list of rcl_interfaces.msg.Parameter
            The values to set, each checked by the node as a ``ros2 param set`` would be.
        timeout : float
            Bounded wait [s] for the service and for its answer.

        Raises
        ------
        DemoError
            When the service does not answer in time or the node refuses a value.
        """
        from rcl_interfaces.srv import SetParameters

        from .ros2cli.common import CliError
        from .ros2cli.param import call_service
        try:
            response = call_service(
                self.node, SetParameters, f'{node_name}/set_parameters',
                SetParameters.Request(parameters=list(parameters)), timeout, self.executor)
        except CliError as exc:
            raise DemoError(str(exc)) from None
        for param, result in zip(parameters, response.results):
            if not result.successful:
                raise DemoError(f'{node_name} refused {param.name}: {result.reason}')

    def close(self) -> None:
        """Destroy the node and shut its context down."""
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()


def region_errors(msg, reference: Optional[float], hatch_angle: Optional[float] = None,
                  corner: Optional[float] = None,
                  far: Optional[float] = None) -> Dict[str, float]:
    """Return the region means of a map (edge, interior; short, corner with the hatch) and errors.

    Parameters
    ----------
    msg : pbf_interfaces.msg.VoxelMap
        The layer's map.
    reference : float or None
        y_d [px]; with it, ``<region>_err`` = (mean - y_d) / y_d.
    hatch_angle : float, optional
        The layer's hatch direction [deg]: adds the short-track region
        (:func:`pbf_core.regions.short_track_mask`).
    corner : float, optional
        Width of the corner region [voxels] (:func:`pbf_core.regions.corner_width`): with
        ``hatch_angle``, adds the corner (:func:`pbf_core.regions.corner_mask`).
    far : float, optional
        Far side of the layer's section [voxels] (:func:`pbf_core.regions.far_side`);
        default from the map.

    Returns
    -------
    dict
        ``edge``, ``interior`` (and ``short``, ``corner``) means, NaN for an empty region.
    """
    from pbf_core import regions
    values = np.frombuffer(msg.values, dtype=np.float32).astype(float)
    counts = np.frombuffer(msg.counts, dtype=np.uint32)
    shape = (int(msg.grid.ny), int(msg.grid.nx))
    part = ((counts > 0) & np.isfinite(values)).reshape(shape)
    with_corner = hatch_angle is not None and corner is not None
    masks = regions.region_masks(part, 0.0 if hatch_angle is None else hatch_angle,
                                 corner=corner if with_corner else None, far=far)
    names = ('edge', 'interior') + (('short',) if hatch_angle is not None else ()) + (
        ('corner',) if with_corner else ())
    out = {}
    for name in names:
        mask = masks[name].ravel()
        out[name] = float(np.mean(values[mask])) if mask.any() else math.nan
    if reference:
        for name in names:
            out[f'{name}_err'] = (out[name] - reference) / reference
    return out


def latest_reference(layers_dir: Path) -> Optional[float]:
    """Return y_d from the newest power table file the SILC node wrote, if known."""
    from pbf_core import run_files
    files = run_files.list_power_npz(layers_dir)
    if not files:
        return None
    ref = run_files.load_power_npz(files[-1][1]).reference
    return None if ref is None or not math.isfinite(ref) else float(ref)


def _fmt_time(seconds: float) -> str:
    seconds = max(0, int(round(seconds)))
    return f'{seconds // 60}:{seconds % 60:02d}'


def prepare_run_dir(run_dir: Path, params: Dict[str, Any], nodes, extra_dirs=()) -> list:
    """Lay out a run directory and return each node's ``ros2 run`` command.

    Creates ``config/``, ``layers/``, ``silc_state/``, ``logs/`` (and ``extra_dirs``), copies
    an STL part into ``part/`` (:func:`pin_part`; ``params`` is updated in place to name the
    copy), writes ``params.yaml`` and ``config/<node>.yaml`` (the parameters each node
    declares), and refuses a directory that already holds a ``bag/``.
    """
    for sub in ('config', 'layers', 'silc_state', 'logs') + tuple(extra_dirs):
        (run_dir / sub).mkdir(parents=True, exist_ok=True)
    if (run_dir / 'bag').exists():
        raise DemoError(f'{run_dir / "bag"} exists already: choose a new --out directory')
    params.update(pin_part(params, run_dir))
    (run_dir / 'params.yaml').write_text(yaml.safe_dump(params, sort_keys=False))
    commands = []
    for name, pkg, exe, module in nodes:
        cfg = run_dir / 'config' / f'{name}.yaml'
        write_node_config(cfg, name, node_parameters(params, name, run_dir),
                          declared_names(module))
        commands.append((name, ['ros2', 'run', pkg, exe, '--ros-args', '-r', f'__node:={name}',
                                '--params-file', str(cfg)]))
    return commands


FASTDDS_PROFILES_ENV = 'FASTRTPS_DEFAULT_PROFILES_FILE'
"""Environment variable naming a Fast DDS XML profiles file (Fast DDS 2.x, ROS 2 Jazzy)."""

FASTDDS_PROFILES_FILE = 'fastdds_profiles.xml'
"""Name of the run's Fast DDS profiles file in ``RUN/config/`` (:data:`FASTDDS_PROFILES`)."""

FASTDDS_PROFILES = """<?xml version="1.0" encoding="UTF-8" ?>
<!-- Written by pbf demo / pbf replay for the run's processes (FASTRTPS_DEFAULT_PROFILES_FILE).
     Every data writer sends a heartbeat every 100 ms instead of Fast DDS's default 3 s, so a
     reliable sample the transport dropped (a frame, a layer end) is repaired within ~0.1 s,
     not after up to 3 s. The ROS QoS of each topic (reliability, history, durability) still
     comes from the nodes; only this timing is set here. docs/design-notes.md has the numbers. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <data_writer profile_name="pbf_default_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod>
        <sec>0</sec>
        <nanosec>100000000</nanosec>
      </heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
"""

# A profiles file the user chose before this process set one for its runs.
_USER_FASTDDS_PROFILES = os.environ.get(FASTDDS_PROFILES_ENV, '')


def start_environment(run_dir: Path):
    """Lock a ROS domain of its own for a run; return it and the run's process group.

    The run's processes (and this one's ROS node) discover on this host only and use the
    run's Fast DDS profiles (:data:`FASTDDS_PROFILES`, written to
    ``RUN/config/fastdds_profiles.xml``) unless the user's environment names a profiles file
    of its own, which is then kept.
    """
    domain = allocate_domain()
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain.domain_id),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', PYTHONUNBUFFERED='1')
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    if _USER_FASTDDS_PROFILES:
        env[FASTDDS_PROFILES_ENV] = _USER_FASTDDS_PROFILES
    else:
        path = Path(run_dir) / 'config' / FASTDDS_PROFILES_FILE
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(FASTDDS_PROFILES)
        env[FASTDDS_PROFILES_ENV] = str(path)
        # Read by Fast DDS when this process creates its first participant (the monitor).
        os.environ[FASTDDS_PROFILES_ENV] = str(path)
    return domain, ProcessGroup(run_dir / 'logs', env)


def run_demo(params: Dict[str, Any], run_dir: Path, out=sys.stdout) -> int:
    """Run the demo of ``params`` into ``run_dir``; return the exit code."""
    run = params['run']
    num_layers = int(run['layers'])
    bag_dir = run_dir / 'bag'
    commands = prepare_run_dir(run_dir, params, NODES, ('jobs',))
    domain, group = start_environment(run_dir)
    interrupted = {'flag': False}
    with stop_requests(interrupted):
        monitor = None
        t0 = time.monotonic()
        status = 0
        try:
            mode = ('open loop' if run['open_loop']
                    else f'SILC from layer {run["control_start"]}')
            print(f'pbf demo: {run["part"]}, {num_layers} layers, {mode}, ROS domain '
                  f'{domain.domain_id}, run directory {run_dir}', file=out)
            print(f'pbf demo: from another shell: export ROS_DOMAIN_ID={domain.domain_id} '
                  'ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (then e.g. ros2 param set /silc '
                  'gamma 0.25)', file=out)
            from pbf_core.run_config import plant_description
            print(f'pbf demo: plant {plant_description(params)}', file=out, flush=True)
            monitor = Monitor(domain.domain_id, run_dir / 'layers')
            group.start('recorder',
                        ['ros2', 'bag', 'record', '-o', str(bag_dir)] + list(TOPICS))
            for name, cmd in commands:
                if name == 'scanner_bridge':
                    # Everything listens before the first job goes out. The recorder subscribes
                    # to a topic once its publisher exists, so /pbf/job is recorded from the
                    # bridge's latched job and /pbf/melt_pool before the plant's first frame
                    # (the plant waits for two frame subscribers: recorder and voxelizer).
                    wait_graph(monitor, group, {'/pbf/voxel_map': 3, '/pbf/layer_done': 3,
                                                '/pbf/power_table': 1, '/pbf/job': 2,
                                                '/pbf/melt_pool': 2}, 60.0, interrupted)
                group.start(name, cmd)
            status = follow(monitor, group, num_layers, float(run['layer_timeout']), t0,
                            interrupted, out, params)
        except DemoError as exc:
            print(f'pbf demo: {exc}', file=sys.stderr)
            status = 1
        finally:
            codes = group.stop_all()
            if monitor is not None:
                monitor.close()
            domain.release()
    if codes.get('recorder') not in (0, None):
        print(f"pbf demo: the recorder exited with {codes['recorder']}:\n"
              f"{tail(group.log_dir / 'recorder.log')}", file=sys.stderr)
    finish_run(run_dir, out)
    print(f'pbf demo: {"finished" if status == 0 else "stopped"} after '
          f'{_fmt_time(time.monotonic() - t0)}', file=out)
    print(str(run_dir), file=out)
    return status


def wait_graph(monitor: Monitor, group: ProcessGroup, need: Dict[str, int], timeout: float,
               interrupted: Dict[str, bool]) -> None:
    """Spin until every topic in ``need`` has that many subscriptions (bounded)."""
    deadline = time.monotonic() + timeout
    while True:
        missing = {t: n for t, n in need.items() if monitor.subscribers(t) < n}
        if not missing:
            return
        check_alive(group)
        if interrupted['flag']:
            raise DemoError('interrupted')
        if time.monotonic() > deadline:
            raise DemoError(f'nodes did not subscribe within {timeout:.0f} s: {missing}')
        monitor.spin(0.1)


def check_alive(group: ProcessGroup) -> None:
    """Raise DemoError with the log tail of a process that died."""
    dead = group.dead()
    if dead is not None:
        raise DemoError(f'{dead.name} exited with code {dead.popen.returncode}; '
                        f'last lines of {dead.log_path}:\n{tail(dead.log_path)}')


def logged_errors(log_dir: Path, per_log: int = 3) -> str:
    """Return the last ERROR lines of every node log, prefixed by the node name."""
    lines = []
    for path in sorted(Path(log_dir).glob('*.log')):
        errors = [ln for ln in path.read_text(errors='replace').splitlines() if 'ERROR' in ln]
        lines += [f'{path.stem}: {ln}' for ln in errors[-per_log:]]
    return '\n'.join(lines)


def progress_line(msg, num_layers: int, elapsed: float, reference: Optional[float],
                  hatch_angle: Optional[float] = None, corner: Optional[float] = None,
                  far: Optional[float] = None) -> str:
    """Return the progress line of a layer's VoxelMap ``msg``.

    Parameters
    ----------
    msg : pbf_interfaces.msg.VoxelMap
        The layer's map.
    num_layers : int
        Layers of the run.
    elapsed : float
        Time since the start [s] (the estimate assumes the same time per layer).
    reference : float or None
        SILC's reference y_d [px] once known: errors then, region means before.
    hatch_angle : float, optional
        The layer's hatch direction [deg]; with it the short-track region is shown too.
    corner, far : float, optional
        Width and far side of the corner region [voxels]
        (:func:`pbf_core.regions.corner_mask`); with ``corner`` and ``hatch_angle`` the
        corner is shown too.

    Returns
    -------
    str
        ``layer l (k of N) | elapsed | eta | edge, short-track, corner and interior errors``,
        plus the frame count when the map lacks frames; ``l`` is the layer's index, as in
        the report and ``summary.json`` (0-based), ``k`` the count of layers done.
    """
    r = region_errors(msg, reference, hatch_angle, corner, far)
    done = int(msg.layer) + 1
    eta = elapsed / done * max(num_layers - done, 0)
    names = [n for n in ('edge', 'short', 'corner', 'interior') if n in r]   # NaN: empty
    if reference:
        errs = ', '.join(f'{n} err ' + ('-' if math.isnan(r[n]) else
                                        f'{100 * r[n + "_err"]:+.1f} %') for n in names)
        errs += f' (y_d {reference:.1f} px)'
    else:
        errs = ', '.join(f'{n} ' + ('-' if math.isnan(r[n]) else f'{r[n]:.1f} px')
                         for n in names)
    missing = ''
    if msg.samples_received < msg.samples_expected:
        missing = (f' | only {msg.samples_received}/{msg.samples_expected} frames '
                   '(see logs/voxelizer.log)')
    return (f'layer {int(msg.layer)} ({done} of {num_layers}) | elapsed {_fmt_time(elapsed)} | '
            f'eta {_fmt_time(eta)} | {errs}{missing}')


def follow(monitor: Monitor, group: ProcessGroup, num_layers: int, layer_timeout: float,
           t0: float, interrupted: Dict[str, bool], out,
           params: Optional[Dict[str, Any]] = None) -> int:
    """Follow the build until the table for ``num_layers`` is out; print progress."""
    from pbf_core import regions, run_config

    from .conversions import grid_from_msg
    last_event = time.monotonic()
    reference = None
    part = run_config.part_of_params(params or {})
    while True:
        monitor.spin(0.2)
        check_alive(group)
        if interrupted['flag']:
            print('pbf demo: interrupted, stopping every process', file=out)
            return 130
        while monitor.new_maps:
            layer = monitor.new_maps.pop(0)
            last_event = time.monotonic()
            reference = latest_reference(monitor.layers_dir) or reference
            msg = monitor.maps[layer]
            angle = run_config.hatch_angle_of_layer(params or {}, layer)
            width = run_config.corner_width_of(params or {}, float(msg.grid.voxel_size))
            far = regions.layer_far_side(part, layer, angle, grid_from_msg(msg.grid))
            print(progress_line(msg, num_layers, time.monotonic() - t0, reference, angle,
                                width, far), file=out, flush=True)
        if (num_layers - 1) in monitor.maps and num_layers in monitor.tables:
            return 0
        if time.monotonic() - last_event > layer_timeout:
            raise DemoError(f'no voxel map for {layer_timeout:.0f} s; errors logged:\n'
                            + (logged_errors(group.log_dir) or '(none)')
                            + f'\nlogs in {group.log_dir}')


def finish_run(run_dir: Path, out) -> None:
    """Write summary.json and the report of whatever layers the run completed."""
    from pbf_core import voxelize
    if not voxelize.list_layer_npz(run_dir / 'layers'):
        print('pbf demo: no layer finished, no report', file=out)
        return
    try:
        from pbf_core import run_summary

        from . import report
        run_summary.write_summary(run_dir)
        index = report.render_report(run_dir)
        print(f'pbf demo: report {index}', file=out)
    except Exception as exc:  # noqa: B902 - a failed report must not hide the run
        print(f'pbf demo: the report failed: {exc}', file=sys.stderr)


def default_run_dir(part: str) -> Path:
    """Return ``runs/<part>-<timestamp>`` under the current directory."""
    stamp = datetime.datetime.now().strftime('%Y%m%d-%H%M%S')
    return Path('runs') / f'{Path(part).stem}-{stamp}'


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``pbf demo`` options to ``parser``."""
    parser.add_argument('--part', help='prism (default), half_ellipsoid or an STL file')
    parser.add_argument('--layers', type=int, help='layers to build (prism: 30)')
    parser.add_argument('--control-start', type=int, help='first controlled layer (10)')
    parser.add_argument('--open-loop', action='store_true', help='nominal power throughout')
    parser.add_argument('--params', help='YAML of parameter sections (e.g. a params.yaml)')
    parser.add_argument('--out', help='run directory (default runs/<part>-<time>)')


def main(args: argparse.Namespace) -> int:
    """Entry of ``pbf demo``."""
    try:
        params = build_params(args)
        run_dir = Path(args.out) if args.out else default_run_dir(params['run']['part'])
        return run_demo(params, run_dir.resolve())
    except DemoError as exc:
        print(f'pbf demo: {exc}', file=sys.stderr)
        return 2
