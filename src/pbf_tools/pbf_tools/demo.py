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
    bag/               rosbag2 bag, MCAP storage, of the five /pbf topics and /diagnostics
    logs/<node>.log    each process's output
    report/index.html  the figures;  summary.json  per-layer metrics
"""

import argparse
from dataclasses import dataclass
import datetime
import math
import os
from pathlib import Path
import re
import shutil
import signal
import sys
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
from pbf_core.run_config import (HOST_LAYOUTS, PARAMS_FILE, PART_DEFAULTS, PART_DIR,
                                 RESTART_POLICIES, RunConfig, RunConfigError)
import yaml

from . import netns
from .hosts import Hosts
from .procs import allocate_domain, ProcessGroup, stop_requests, tail

# /parameter_events holds every parameter change made while the build runs (for example
# ``ros2 param set /silc gamma 0.25``); ``pbf replay`` re-applies them at the same layer.
PARAMETER_EVENTS = '/parameter_events'
# /diagnostics: every node's health about once a second (pbf_tools.diagnostics).
TOPICS = ('/pbf/job', '/pbf/melt_pool', '/pbf/layer_done', '/pbf/voxel_map',
          '/pbf/power_table', '/pbf/frame_request', PARAMETER_EVENTS, '/diagnostics')

VIEW_START_TIMEOUT = 30.0
"""Longest wait [s] of ``pbf demo --view`` for the live view to serve."""

NODES = (
    # (name, package, executable, params-table module)
    ('silc', 'pbf_silc', 'silc_node', 'pbf_silc.node'),
    ('voxelizer', 'pbf_voxelizer', 'voxelizer_node', 'pbf_voxelizer.node'),
    ('sim_plant', 'pbf_sim_plant', 'sim_plant_node', 'pbf_sim_plant.node'),
    ('scanner_bridge', 'pbf_scanner_bridge', 'scanner_bridge_node', 'pbf_scanner_bridge.node'),
)


class DemoError(RuntimeError):
    """A demo that cannot run or did not finish; the message is one line for the user."""


def build_params(args: argparse.Namespace, plant: bool = True) -> RunConfig:
    """Return the run's configuration: defaults, part defaults, ``--params`` file, options.

    Parsed and checked once (:meth:`pbf_core.run_config.RunConfig.from_mapping`, the part
    loaded and the layer options checked against it). With ``plant`` (a run that starts the
    simulated plant) the ``sim_plant`` section gets the plant node's default
    ``absorptivity_curve`` written out, so that ``params.yaml`` names the plant it ran, and an
    ``absorptivity`` that curve would override is refused; ``pbf replay``, which runs no
    plant, leaves it as given.

    Raises
    ------
    DemoError
        With the one-line reason of a file or option the run cannot use.
    """
    options = {'part': args.part, 'layers': args.layers, 'control_start': args.control_start,
               'open_loop': args.open_loop, 'check': True}
    try:
        if args.params:
            config = RunConfig.load(args.params, f'--params {args.params}', **options)
        else:
            config = RunConfig.from_mapping(None, **options)
    except RunConfigError as exc:
        raise DemoError(str(exc)) from None
    over: Dict[str, Dict[str, Any]] = {}
    if getattr(args, 'law', None):
        over['silc'] = {'law': args.law}
    if getattr(args, 'realtime', False):
        over['sim_plant'] = {'realtime': True}
    if over:
        config = config.with_sections(over)
    sim = config.section('sim_plant')
    if plant and 'absorptivity_curve' not in sim:
        if 'absorptivity' in sim:
            raise DemoError(f"--params {args.params}: sim_plant absorptivity {sim['absorptivity']}"
                            " needs absorptivity_curve: '' beside it (the default curve, the "
                            "calibration to the paper's machine, sets the absorptivity at "
                            'every power)')
        from pbf_core.plant import format_absorptivity_curve, PAPER_MACHINE_CURVE
        config = config.with_sections(
            {'sim_plant': {'absorptivity_curve': format_absorptivity_curve(PAPER_MACHINE_CURVE)}})
    return config


def pin_part(config: RunConfig, run_dir: Path) -> RunConfig:
    """Copy a run's STL part into ``run_dir/part/`` and point the configuration at the copy.

    So that the run directory keeps what was built: ``params.yaml`` and every node's file
    name the copy, which a later change or removal of the user's file does not touch (and
    which :func:`pbf_core.run_config.resolve_part` finds when the run directory has moved).

    Parameters
    ----------
    config : RunConfig
        The run's configuration (:func:`build_params`).
    run_dir : Path
        The run directory.

    Returns
    -------
    RunConfig
        ``config`` itself for a preset part, else the configuration naming the STL copy.
    """
    if config.part in PART_DEFAULTS:
        return config
    source = Path(config.part)
    dest = (run_dir / PART_DIR / source.name).absolute()
    dest.parent.mkdir(parents=True, exist_ok=True)
    if not (dest.exists() and os.path.samefile(source, dest)):
        shutil.copyfile(source, dest)
    return config.with_sections({'run': {'part': str(dest)}})


SILC_PLAN_KEYS = (
    'layer_thickness', 'hatch_spacing', 'hatch_angle', 'layer_rotation', 'serpentine', 'speed',
    'jump_speed', 'sample_rate', 'sampling', 'voxel_size', 'grid_margin', 'first_layer',
    'lookup', 'power_resolution', 'jump_delay', 'mark_delay', 'polygon_delay',
    'laser_on_delay', 'laser_off_delay')
"""The bridge's planning values SILC takes too (the model law plans the next layer)."""


def node_parameters(config: RunConfig, name: str, run_dir: Path) -> Dict[str, Any]:
    """Return the ROS parameters of node ``name`` for this run.

    The run's part, layer count and folders, and what each node needs in a demo, between the
    ``common`` section and the node's own (:meth:`RunConfig.node_values`). ``run_dir`` is
    the folder of the node's host (:meth:`pbf_tools.hosts.Hosts.folder`: the run directory
    on one host).
    """
    own: Dict[str, Any] = {'part': config.part, 'num_layers': config.layers}
    not_common: tuple = ()
    if name == 'silc':
        # the model law plans the next layers as the bridge will: the bridge's own values
        bridge = config.node_values('scanner_bridge')
        own.update({k: bridge[k] for k in SILC_PLAN_KEYS if k in bridge})
        own.update(start_layer=(config.layers + 1 if config.open_loop
                                else config.control_start),
                   state_dir=str(run_dir / 'silc_state'), output_dir=str(run_dir / 'layers'))
    elif name == 'voxelizer':
        own.update(output_dir=str(run_dir / 'layers'))
    elif name == 'scanner_bridge':
        # Voxelizer, plant and recorder (which subscribes once it has seen the bridge).
        own.update(job_dir=str(run_dir / 'jobs'), wait_for_subscribers=3)
    elif name == 'sim_plant':
        # The plant's min/max_power are the laser's range (what a machine refuses to run),
        # not the controller's limits of the common section.
        not_common = ('min_power', 'max_power')
        own.update(realtime=False, wait_for_subscribers=2,
                   state_dir=str(run_dir / 'plant_state'))
    return config.node_values(name, own, not_common)


def declared_names(module: str) -> List[str]:
    """Return the parameter names a node module declares (its ``PARAMS`` table)."""
    mod = __import__(module, fromlist=['PARAMS'])
    return [p.name for p in mod.PARAMS]


def write_run_config(run_dir: Path, config: RunConfig) -> Path:
    """Write ``RUN/params.yaml``: the run's configuration, every section written out."""
    path = Path(run_dir) / PARAMS_FILE
    path.write_text(yaml.safe_dump(config.to_mapping(), sort_keys=False))
    return path


def write_node_config(path: Path, node_name: str, values: Dict[str, Any],
                      names: Sequence[str]) -> None:
    """Write a ROS 2 parameter file holding the values the node declares."""
    ros_params = {k: values[k] for k in names if k in values}
    path.write_text(yaml.safe_dump({node_name: {'ros__parameters': ros_params}},
                                   sort_keys=True))


class Monitor:
    """The demo's own node: watches maps and tables, and the graph.

    With ``save_maps`` it writes each map it receives into ``layers_dir`` (the voxelizer on
    another host).
    """

    def __init__(self, domain_id: int, layers_dir: Path, save_maps: bool = False) -> None:
        import rclpy
        from pbf_interfaces.msg import LayerDone, PowerTable, VoxelMap
        from rclpy.executors import SingleThreadedExecutor

        from .contexts import private_context
        from .qos import LATCHED_SUB_QOS
        self.rclpy = rclpy
        self.context = private_context(domain_id)
        self.node = rclpy.create_node('pbf_demo_monitor', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.layers_dir = layers_dir
        self.save_maps = save_maps
        self.maps: Dict[int, Any] = {}
        self.map_times: Dict[int, float] = {}       # arrival [s, time.monotonic] of each map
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
            self.map_times[msg.layer] = time.monotonic()
            if self.save_maps:
                # The voxelizer is on another host: this host's copy of the map, as received.
                from pbf_core.voxelize import save_layer_npz

                from .conversions import layer_result_from_msg
                save_layer_npz(layer_result_from_msg(msg), self.layers_dir)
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


def prepare_run_dir(run_dir: Path, config: RunConfig, nodes,
                    extra_dirs=(), hosts: Optional[Hosts] = None) -> Tuple[RunConfig, list]:
    """Lay out a run directory; return the run's configuration and each node's command.

    Creates ``config/``, ``layers/``, ``silc_state/``, ``logs/`` (and ``extra_dirs``), copies
    an STL part into ``part/`` (:func:`pin_part`; the configuration returned names the
    copy), writes ``params.yaml`` and ``config/<node>.yaml`` (the parameters each node
    declares), and refuses a directory that already holds a ``bag/``. With split ``hosts``
    each host's folder (``hosts/<host>/``) gets those folders and its nodes' files, and
    ``layers``, ``bag`` and ``logs`` of the run directory are those of the monitor's host.
    """
    if (run_dir / 'bag').exists():
        raise DemoError(f'{run_dir / "bag"} exists already: choose a new --out directory')
    if hosts is not None and hosts.split:
        # Each host's folder holds its nodes' files (the nodes make their own folders); the
        # run directory shows the monitor host's maps and tables and the recorder's bag.
        for folder in hosts.host_folders().values():
            (folder / 'config').mkdir(parents=True, exist_ok=True)
        (hosts.folder('monitor') / 'layers').mkdir(exist_ok=True)
        (run_dir / 'logs').mkdir(exist_ok=True)
        for sub, process in (('layers', 'monitor'), ('bag', 'recorder')):
            if not (run_dir / sub).is_symlink():
                (run_dir / sub).symlink_to(hosts.folder(process).relative_to(run_dir) / sub)
    else:
        for sub in ('config', 'layers', 'silc_state', 'logs') + tuple(extra_dirs):
            (run_dir / sub).mkdir(parents=True, exist_ok=True)
    config = pin_part(config, run_dir)
    write_run_config(run_dir, config)
    commands = []
    for name, pkg, exe, module in nodes:
        base = hosts.folder(name) if hosts is not None else run_dir
        cfg = base / 'config' / f'{name}.yaml'
        write_node_config(cfg, name, node_parameters(config, name, base),
                          declared_names(module))
        commands.append((name, ['ros2', 'run', pkg, exe, '--ros-args', '-r', f'__node:={name}',
                                '--params-file', str(cfg)]))
    return config, commands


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


def start_view(group: 'Supervisor', port: int, interrupted: Dict[str, bool]) -> str:
    """Start ``pbf view --port PORT`` in the run's group; return its ws:// URL once it serves.

    Raises
    ------
    DemoError
        When it exits or does not serve within :data:`VIEW_START_TIMEOUT`.
    """
    proc = group.start('view', [sys.executable, '-m', 'pbf_tools.cli', 'view', '--port',
                                str(port)], like='monitor')
    deadline = time.monotonic() + VIEW_START_TIMEOUT
    marker = 'pbf view: serving '
    while time.monotonic() < deadline and not interrupted['flag']:
        for line in tail(proc.log_path, 50).splitlines():
            if line.startswith(marker):
                return line[len(marker):].split()[0]
        check_alive(group)
        time.sleep(0.05)
    raise DemoError(f'the live view did not start within {VIEW_START_TIMEOUT:.0f} s; see '
                    f'{proc.log_path}')


def start_hosts(config: RunConfig, run_dir: Path, domain, group: ProcessGroup,
                out=sys.stdout):
    """Make the run's hosts; return ``(hosts, network, handle)`` (see :mod:`pbf_tools.hosts`).

    On one host nothing is made (``network`` and ``handle`` None). For a split run the
    network namespaces are made (with the link's loss), each host's Fast DDS profiles are
    written, the processes discover over the link (``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET``)
    and this thread moves to the monitor's host (``handle`` brings it back).
    """
    if not config.split_hosts:
        return Hosts(config, run_dir), None, None
    reason = netns.unavailable_reason()
    if reason:
        raise DemoError(f'--hosts split: {reason}')
    network = netns.SplitNetwork(f'pbf{domain.domain_id}', config.host_names)
    try:
        network.create()
        network.set_loss(config.link_loss)      # 0: the rule only counts the link's packets
    except netns.NetnsError as exc:
        network.destroy()
        raise DemoError(f'--hosts split: {exc}') from None
    hosts = Hosts(config, run_dir, network)
    hosts.write_profiles()
    group.env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'SUBNET'
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'SUBNET'
    os.environ[FASTDDS_PROFILES_ENV] = str(hosts.profiles_file('monitor'))
    handle = network.enter(hosts.host_of('monitor'))
    where = ', '.join(f'{h.name} {h.address} ({h.netns})' for h in network.hosts.values())
    loss = (f", {config.link_loss:g} % of the link's packets dropped" if config.link_loss
            else '')
    print(f'pbf demo: hosts {where}{loss}', file=out, flush=True)
    return hosts, network, handle


def run_demo(config: RunConfig, run_dir: Path, out=sys.stdout,
             view_port: Optional[int] = None, drills: Sequence['Drill'] = ()) -> int:
    """Run the demo of ``config`` into ``run_dir``; return the exit code.

    With ``view_port`` the live view (``pbf view``) serves the build on that port (0: any
    free one) and its ws:// URL is printed before the nodes start. ``drills`` are faults to
    make during the build (:class:`Drill`); what happened is written to ``RUN/faults.json``.
    """
    num_layers = config.layers
    domain, group = start_environment(run_dir)
    network = handle = None
    interrupted = {'flag': False}
    supervisor = None
    status = 0
    t0 = time.monotonic()
    with stop_requests(interrupted):
        monitor = None
        try:
            hosts, network, handle = start_hosts(config, run_dir, domain, group, out)
            config, commands = prepare_run_dir(run_dir, config, NODES, ('jobs',), hosts)
            bag_dir = hosts.folder('recorder') / 'bag'
            supervisor = Supervisor(group, config, hosts, network, out)
            mode = ('open loop' if config.open_loop
                    else f'SILC from layer {config.control_start}')
            print(f'pbf demo: {config.part}, {num_layers} layers, {mode}, ROS domain '
                  f'{domain.domain_id}, run directory {run_dir}', file=out)
            if not config.split_hosts:
                print(f'pbf demo: from another shell: export ROS_DOMAIN_ID={domain.domain_id} '
                      'ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (then e.g. ros2 param set /silc '
                      'gamma 0.25)', file=out)
            print(f'pbf demo: plant {config.plant_description()}', file=out, flush=True)
            if config.restart_policy != 'never':
                print(f'pbf demo: restart policy {config.restart_policy} (at most '
                      f'{config.max_restarts} restarts a process)', file=out, flush=True)
            monitor = Monitor(domain.domain_id, hosts.folder('monitor') / 'layers',
                              save_maps=not hosts.same_host('monitor', 'voxelizer'))
            if view_port is not None:
                url = start_view(supervisor, view_port, interrupted)
                print(f'pbf demo: live view {url} (Foxglove: Open connection, Foxglove '
                      'WebSocket; layout config/foxglove_layout.json)', file=out, flush=True)
            supervisor.start('recorder',
                             ['ros2', 'bag', 'record', '-o', str(bag_dir)] + list(TOPICS))
            for name, cmd in commands:
                supervisor.start(name, cmd)
            # All nodes start at once (their start-ups overlap: ~3 s of the bridge's planning
            # among them). The bridge holds its first job until the plant, voxelizer and
            # recorder subscribe to /pbf/job, and the plant its first frame until recorder and
            # voxelizer subscribe to /pbf/melt_pool; the other topics are latched. This only
            # checks, bounded, that every node joined the graph.
            wait_graph(monitor, supervisor, {'/pbf/voxel_map': 3, '/pbf/layer_done': 3,
                                             '/pbf/power_table': 1, '/pbf/job': 2,
                                             '/pbf/melt_pool': 2}, 60.0, interrupted)
            status = follow(monitor, supervisor, num_layers, config.layer_timeout, t0,
                            interrupted, out, config, drills)
        except DemoError as exc:
            print(f'pbf demo: {exc}', file=sys.stderr)
            status = 1
        finally:
            codes = group.stop_all(last=('recorder',))
            if monitor is not None:
                monitor.close()
            if supervisor is not None:
                supervisor.write_report(run_dir / FAULTS_FILE, t0)
            if handle is not None:
                netns.leave(handle)
            if network is not None:
                network.destroy()
            domain.release()
    if codes.get('recorder') not in (0, None):
        print(f"pbf demo: the recorder exited with {codes['recorder']}:\n"
              f"{tail(group.log_dir / 'recorder.log')}", file=sys.stderr)
    finish_run(run_dir, out)
    print(f'pbf demo: {"finished" if status == 0 else "stopped"} after '
          f'{_fmt_time(time.monotonic() - t0)}', file=out)
    print(str(run_dir), file=out)
    return status


FAULTS_FILE = 'faults.json'
"""What the supervisor saw in a run: restarts, drills and the link's packet counters."""


@dataclass
class Drill:
    """A fault to make in the middle of a layer (``pbf demo --kill``, ``--link-down``).

    Attributes
    ----------
    kind : str
        ``kill`` (SIGKILL of a node) or ``link_down`` (the hosts' link, split runs).
    layer : int
        The layer (>= 1; its middle: :func:`run_drills`; a layer sent before its middle
        was seen moves the drill to the next layer; ``done`` False if none was left).
    node : str
        The node to kill.
    seconds : float
        How long the link stays down.
    """

    kind: str
    layer: int
    node: str = ''
    seconds: float = 0.0
    done: bool = False
    t_fault: Optional[float] = None
    t_repair: Optional[float] = None


class Supervisor:
    """Starts the run's processes on their hosts, watches them, restarts them by the policy.

    With ``restart.policy: on-crash`` a node killed by a signal it did not ask for (SIGKILL,
    SIGSEGV, the OOM killer) is started again with the same command, at most
    ``restart.max_restarts`` times; any other exit (an error, a refused parameter, a full
    disk) ends the demo with the node's log tail, as a restart would only fail again. The
    recorder is not restarted: a bag cut by a kill cannot be continued.
    """

    def __init__(self, group: ProcessGroup, config: RunConfig, hosts: Hosts, network,
                 out=sys.stdout) -> None:
        self.group = group
        self.config = config
        self.hosts = hosts
        self.network = network
        self.out = out
        self.restarts: Dict[str, int] = {}
        self.events: List[Dict[str, Any]] = []
        self.drills: List[Drill] = []
        self.plant_watch = PlantWatch(group.log_dir / 'sim_plant.log')

    def start(self, name: str, cmd: Sequence[str], like: Optional[str] = None):
        """Start process ``name`` on its host (that of process ``like``); return it."""
        where = like or name
        env = {}
        if self.hosts.split:
            env[FASTDDS_PROFILES_ENV] = str(self.hosts.profiles_file(where))
        return self.group.start(name, self.hosts.command(where, cmd), env)

    def check(self) -> None:
        """Restart a node killed by a signal (policy permitting); else raise DemoError."""
        dead = self.group.dead()
        if dead is None:
            return
        code = dead.popen.returncode
        allowed = (self.config.restart_policy == 'on-crash' and code is not None and code < 0
                   and dead.name != 'recorder'
                   and self.restarts.get(dead.name, 0) < self.config.max_restarts)
        from .noderun import FATAL_EXIT
        if not allowed and code == FATAL_EXIT:
            errors = [ln for ln in tail(dead.log_path, 10).splitlines() if 'ERROR' in ln]
            why = errors[-1].split(']: ', 1)[-1] if errors else f'see {dead.log_path}'
            raise DemoError(f'{dead.name} stopped: {why}')
        if not allowed:
            raise DemoError(f'{dead.name} exited with code {code}; '
                            f'last lines of {dead.log_path}:\n{tail(dead.log_path)}')
        n = self.restarts[dead.name] = self.restarts.get(dead.name, 0) + 1
        try:
            signame = signal.Signals(-code).name
        except ValueError:
            signame = f'signal {-code}'
        print(f'pbf demo: {dead.name} was killed ({signame}); restarting it ({n} of '
              f'{self.config.max_restarts})', file=self.out, flush=True)
        self.group.restart(dead)
        self.events.append({'event': 'restart', 'node': dead.name, 'signal': signame,
                            't': time.monotonic()})

    @property
    def log_dir(self) -> Path:
        """Return the folder of the processes' logs."""
        return self.group.log_dir

    def kill(self, name: str) -> None:
        """SIGKILL process ``name`` (a drill)."""
        proc = next(p for p in self.group.procs if p.name == name)
        os.killpg(proc.popen.pid, signal.SIGKILL)
        proc.popen.wait(10.0)

    def write_report(self, path: Path, t0: float) -> None:
        """Write what happened (restarts, drills, the link's counters) as JSON."""
        import json
        data = {
            # time.time() at t0: the bag's receive stamps [ns since the epoch] are on it.
            'wall_t0': time.time() - (time.monotonic() - t0),
            'restarts': dict(self.restarts),
            'events': [{**e, 't': e['t'] - t0} for e in self.events],
            'drills': [{'kind': d.kind, 'layer': d.layer, 'node': d.node,
                        'seconds': d.seconds, 'done': d.done,
                        't_fault': None if d.t_fault is None else d.t_fault - t0,
                        't_repair': None if d.t_repair is None else d.t_repair - t0}
                       for d in self.drills],
            'link': (self.network.counters() if self.network is not None else None),
            'link_loss': self.config.link_loss if self.hosts.split else None,
        }
        try:
            path.write_text(json.dumps(data, indent=1))
        except OSError as exc:
            print(f'pbf demo: cannot write {path}: {exc}', file=sys.stderr)


def wait_graph(monitor: Monitor, group, need: Dict[str, int], timeout: float,
               interrupted: Dict[str, bool]) -> None:
    """Spin until every topic in ``need`` has that many subscriptions (bounded).

    ``group`` is the run's ProcessGroup or :class:`Supervisor` (checked for dead processes).
    """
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


def check_alive(group) -> None:
    """Raise DemoError with the log tail of a process that died (a Supervisor may restart)."""
    if isinstance(group, Supervisor):
        group.check()
        return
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
    """Return the progress line of a layer's VoxelMap ``msg``, one of ``num_layers``.

    Parameters
    ----------
    msg, num_layers : pbf_interfaces.msg.VoxelMap, int
        The layer's map; the layers of the run.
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


def follow(monitor: Monitor, group, num_layers: int, layer_timeout: float,
           t0: float, interrupted: Dict[str, bool], out, config: RunConfig,
           drills: Sequence[Drill] = ()) -> int:
    """Follow the build until the table for ``num_layers`` is out; print progress.

    ``drills`` (with a :class:`Supervisor` as ``group``) are made in the middle of their
    layers: a node killed, or the hosts' link taken down and, after its seconds, up again.
    """
    from pbf_core import regions

    from .conversions import grid_from_msg
    last_event = time.monotonic()
    reference = None
    part = config.make_part()
    pending = list(drills)
    if isinstance(group, Supervisor):
        group.drills = list(drills)
    while True:
        busy = pending or any(d.kind == 'link_down' and d.t_repair is None for d in drills)
        monitor.spin(0.02 if busy else 0.2)
        check_alive(group)
        if drills:
            pending = run_drills(group, pending, out)
        if interrupted['flag']:
            print('pbf demo: interrupted, stopping every process', file=out)
            return 130
        while monitor.new_maps:
            layer = monitor.new_maps.pop(0)
            last_event = time.monotonic()
            if isinstance(group, Supervisor):
                msg = monitor.maps[layer]
                group.events.append({'event': 'map', 'layer': layer, 't': last_event,
                                     'received': int(msg.samples_received),
                                     'expected': int(msg.samples_expected)})
            reference = latest_reference(monitor.layers_dir) or reference
            msg = monitor.maps[layer]
            angle = config.hatch_angle(layer, part)
            width = regions.corner_width(config.hatch_spacing, float(msg.grid.voxel_size))
            far = regions.layer_far_side(part, layer, angle, grid_from_msg(msg.grid))
            print(progress_line(msg, num_layers, time.monotonic() - t0, reference, angle,
                                width, far), file=out, flush=True)
        if (num_layers - 1) in monitor.maps and num_layers in monitor.tables:
            return 0
        if time.monotonic() - last_event > layer_timeout:
            raise DemoError(f'no voxel map for {layer_timeout:.0f} s; errors logged:\n'
                            + (logged_errors(group.log_dir) or '(none)')
                            + f'\nlogs in {group.log_dir}')


PUBLISHING = re.compile(r'layer (\d+): publishing (\d+) frames')
"""The sim plant's log line when it starts to send a layer's frames."""

PUBLISHED = re.compile(r'layer (\d+): \d+ frames, scan .* publish ([0-9.]+) s')
"""The sim plant's log line when a layer's frames and LayerDone are acknowledged."""


class PlantWatch:
    """Follows the sim plant's log: when each layer's frames started, how long sending took.

    The log is the supervisor's own capture of the plant's output (``logs/sim_plant.log``),
    read as it grows; ``started[l]`` is when the line of layer l's first frame was seen
    [s, time.monotonic], ``publish_s[l]`` the plant's own time for sending layer l.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.offset = 0
        self.rest = ''
        self.started: Dict[int, float] = {}
        self.publish_s: Dict[int, float] = {}

    def poll(self) -> None:
        """Read what the log gained since the last call."""
        try:
            with open(self.path, 'rb') as f:
                f.seek(self.offset)
                data = f.read()
        except OSError:
            return
        self.offset += len(data)
        lines = (self.rest + data.decode(errors='replace')).split('\n')
        self.rest = lines.pop()
        now = time.monotonic()
        for line in lines:
            found = PUBLISHING.search(line)
            if found:
                self.started.setdefault(int(found.group(1)), now)
            found = PUBLISHED.search(line)
            if found:
                self.publish_s[int(found.group(1))] = float(found.group(2))


def run_drills(supervisor: 'Supervisor', pending: List[Drill], out) -> List[Drill]:
    """Make the drills whose layer is half sent; return those still pending.

    A drill of layer L is made when the plant has been sending the frames of layer L for half
    the time it took to send layer L - 1 (:class:`PlantWatch`: the plant simulates a layer,
    then sends its frames); a layer sent before its middle was seen (a busy machine) moves the
    drill to the next layer. ``faults.json`` keeps the layer and time of each fault; the tests
    check against the bag that frames of its layer were received both before and after it.
    """
    now = time.monotonic()
    for drill in [d for d in supervisor.drills if d.kind == 'link_down' and d.done
                  and d.t_repair is None and now >= d.t_fault + d.seconds]:
        supervisor.network.link_up()
        drill.t_repair = time.monotonic()
        print(f'pbf demo: drill: the link is up again after {drill.t_repair - drill.t_fault:.1f}'
              ' s', file=out, flush=True)
    if not pending:
        return pending
    watch = supervisor.plant_watch
    watch.poll()
    left = []
    for drill in pending:
        start = watch.started.get(drill.layer)
        sending = watch.publish_s.get(drill.layer - 1)
        if drill.layer in watch.publish_s:      # the layer was sent before its middle was seen
            print(f'pbf demo: drill moved: layer {drill.layer} was sent before its middle was '
                  f'seen; the drill is made in layer {drill.layer + 1}', file=out, flush=True)
            drill.layer += 1
            left.append(drill)
            continue
        if start is None or sending is None or now < start + sending / 2:
            left.append(drill)
            continue
        drill.t_fault = time.monotonic()
        drill.done = True
        if drill.kind == 'kill':
            print(f'pbf demo: drill: kill -9 {drill.node} in the middle of layer {drill.layer}',
                  file=out, flush=True)
            supervisor.kill(drill.node)
        else:
            print(f'pbf demo: drill: the link down for {drill.seconds:g} s in the middle of '
                  f'layer {drill.layer}', file=out, flush=True)
            supervisor.network.link_down()
    return left


def parse_drills(kills: Sequence[str], link_down: Sequence[str], config: RunConfig) -> List[Drill]:
    """Return the drills of ``--kill NODE@LAYER`` and ``--link-down LAYER:SECONDS`` options.

    Raises
    ------
    DemoError
        On a malformed option, an unknown node, a layer outside 1 .. layers - 1, or a link
        drill without split hosts.
    """
    nodes = [n for n, *_ in NODES]
    out = []
    for text in kills:
        node, _, layer = text.partition('@')
        if node not in nodes or not layer.isdigit():
            raise DemoError(f'--kill must be NODE@LAYER with NODE one of {", ".join(nodes)}, '
                            f'got {text!r}')
        out.append(Drill('kill', int(layer), node=node))
    for text in link_down:
        layer, _, seconds = text.partition(':')
        try:
            secs = float(seconds)
        except ValueError:
            secs = -1.0
        if not layer.isdigit() or not 0 < secs <= 60:
            raise DemoError(f'--link-down must be LAYER:SECONDS (0 < SECONDS <= 60), got '
                            f'{text!r}')
        if not config.split_hosts:
            raise DemoError('--link-down needs --hosts split')
        out.append(Drill('link_down', int(layer), seconds=secs))
    for drill in out:
        if not 1 <= drill.layer < config.layers:
            raise DemoError(f'a drill layer must be in 1..{config.layers - 1}, got {drill.layer}')
    return out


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
    parser.add_argument('--law', choices=('p', 'model'),
                        help="SILC's learning law: the paper's P-type (p, default) or the "
                             'model-based one (model)')
    parser.add_argument('--realtime', action='store_true',
                        help="pace the plant's frames at the camera rate (the machine's time); "
                             'default: as fast as the nodes take them')
    parser.add_argument('--out', help='run directory (default runs/<part>-<time>)')
    parser.add_argument('--view', action='store_true',
                        help='serve the build live to Foxglove (pbf view) and print its URL')
    parser.add_argument('--view-port', type=int, default=8765,
                        help='port of the live view (8765; 0: any free one)')
    parser.add_argument('--hosts', choices=HOST_LAYOUTS,
                        help='one host (default) or split: the machine and controller '
                        'processes in two network namespaces joined by a veth link (root)')
    parser.add_argument('--link-loss', type=float, metavar='PERCENT',
                        help="drop this share of the link's packets at random (split)")
    parser.add_argument('--restart', choices=RESTART_POLICIES,
                        help='restart policy of the supervisor (default never)')
    parser.add_argument('--kill', action='append', default=[], metavar='NODE@LAYER',
                        help='fault drill: kill -9 NODE in the middle of LAYER (repeatable)')
    parser.add_argument('--link-down', action='append', default=[], metavar='LAYER:SECONDS',
                        help='fault drill: the link down for SECONDS in the middle of LAYER')


def main(args: argparse.Namespace) -> int:
    """Entry of ``pbf demo``."""
    try:
        config = build_params(args)
        over: Dict[str, Dict[str, Any]] = {}
        if args.hosts:
            over.setdefault('hosts', {})['layout'] = args.hosts
        if args.link_loss is not None:
            over.setdefault('hosts', {})['link_loss'] = args.link_loss
        if args.restart:
            over['restart'] = {'policy': args.restart}
        if over:
            hosts = dict(config.section('hosts'), **over.get('hosts', {}))
            restart = dict(config.section('restart'), **over.get('restart', {}))
            try:
                config = config.with_sections({'hosts': hosts, 'restart': restart})
            except RunConfigError as exc:
                raise DemoError(str(exc)) from None
        drills = parse_drills(args.kill, args.link_down, config)
        run_dir = Path(args.out) if args.out else default_run_dir(config.part)
        if not 0 <= args.view_port <= 65535:
            raise DemoError(f'--view-port must be 0..65535, got {args.view_port}')
        return run_demo(config, run_dir.resolve(),
                        view_port=args.view_port if args.view else None, drills=drills)
    except DemoError as exc:
        print(f'pbf demo: {exc}', file=sys.stderr)
        return 2
