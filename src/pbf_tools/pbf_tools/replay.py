"""``pbf replay BAG --out DIR``: a recorded build through fresh voxelizer and SILC nodes.

The regression test of a controller change: the bag's ``/pbf/job``, ``/pbf/melt_pool`` and
``/pbf/layer_done`` are played layer by layer into a voxelizer and a SILC node started with
``ros2 run`` on a ROS domain of their own (the scanner bridge and the plant are not needed:
the jobs come from the bag's LayerJob messages and the job files beside the bag). Each
layer is played once the previous one's map and table are out, so nothing depends on
timing. What the nodes publish is recorded into ``DIR/bag`` and compared with the maps and
tables recorded in the original bag; the largest difference is printed and written to
``DIR/replay.json``. The exit code is 0 when it is at most ``--tolerance``.

Parameters changed while the build ran (``ros2 param set /silc gamma 0.25``) are in the
bag's ``/parameter_events``. The replay sets them again on its SILC node before the layer
whose table they first took effect on (a change stamped before the recorded table of layer
``l + 1`` was made is in effect for the update from map ``l``; both stamps come from the
SILC node's clock, and its callbacks run one at a time), so such a build replays exactly.
By default this happens when the replay uses the run's own parameters; with ``--params``
the user's values hold for the whole replay and the changes are listed, not applied
(``--live-changes apply|ignore`` decides either way). Changes of the voxelizer's
parameters take effect within a layer and are listed, never re-applied.
"""

import argparse
from dataclasses import dataclass
import json
import math
from pathlib import Path
import sys
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
from pbf_core.run_config import RunConfig

from .demo import (build_params, check_alive, DemoError, Monitor, PARAMETER_EVENTS,
                   prepare_run_dir, start_environment, wait_graph)
from .procs import stop_requests

INPUTS = ('/pbf/job', '/pbf/melt_pool', '/pbf/layer_done')
OUTPUTS = ('/pbf/voxel_map', '/pbf/power_table')
REPLAY_NODES = (
    ('silc', 'pbf_silc', 'silc_node', 'pbf_silc.node'),
    ('voxelizer', 'pbf_voxelizer', 'voxelizer_node', 'pbf_voxelizer.node'),
)


# The node whose live parameter changes a replay re-applies (at layer boundaries).
LIVE_NODE = '/silc'


@dataclass
class LiveChange:
    """One parameter change recorded in a bag's ``/parameter_events``.

    Attributes
    ----------
    node : str
        Absolute name of the node whose parameter changed.
    parameter : rcl_interfaces.msg.Parameter
        Name and new value, as the node published them.
    stamp_ns : int
        The event's stamp (the node's clock) [ns].
    layer : int or None
        For the SILC node: the replay layer whose update it first took effect on, the
        change being set before that layer is played; None when no recorded table came
        after it, or for another node.
    """

    node: str
    parameter: Any
    stamp_ns: int
    layer: Optional[int] = None

    @property
    def reapplied(self) -> bool:
        """Whether a replay sets it again: a SILC change with a recorded table after it."""
        return self.node == LIVE_NODE and self.layer is not None

    def describe(self, where: bool = True) -> str:
        """Return ``/silc gamma 0.25 from layer 6`` (or ``... after the last table``)."""
        from .ros2cli.param import python_value
        text = f'{self.node} {self.parameter.name} {python_value(self.parameter.value)!r}'
        if not where or self.node != LIVE_NODE:
            return text
        return text + (' after the last table' if self.layer is None
                       else f' from layer {self.layer}')


def _stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def live_changes(events: Sequence[Any], tables: Dict[int, Any],
                 order: Sequence[int]) -> List[LiveChange]:
    """Return the parameter changes of recorded ``/parameter_events``, placed at layers.

    Parameters
    ----------
    events : sequence of rcl_interfaces.msg.ParameterEvent
        The bag's parameter events (any node; only ``changed_parameters`` count, the
        values a node declared at its start are its configuration).
    tables : dict
        Recorded PowerTable messages by the layer they are for.
    order : sequence of int
        The layers the replay plays, in order (map ``l`` makes the table for ``l + 1``).

    Returns
    -------
    list of LiveChange
        In stamp order. A change of the SILC node gets the first layer ``l`` of ``order``
        whose recorded table ``l + 1`` is stamped after it.
    """
    out = []
    for event in events:
        for param in event.changed_parameters:
            out.append(LiveChange(str(event.node), param, _stamp_ns(event.stamp)))
    out.sort(key=lambda c: c.stamp_ns)
    made = [(layer, _stamp_ns(tables[layer + 1].header.stamp)) for layer in order
            if layer + 1 in tables]
    for change in out:
        if change.node == LIVE_NODE:
            change.layer = next((layer for layer, t in made if t > change.stamp_ns), None)
    return out


def load_bag(bag_dir: Path) -> Dict[str, Any]:
    """Read the replay inputs and the recorded outputs of a bag, grouped by layer."""
    from . import bag as bagmod
    try:
        bagmod.check_bag(str(bag_dir))
        layers: Dict[int, Dict[str, Any]] = {}
        maps: Dict[int, Any] = {}
        tables: Dict[int, Any] = {}
        events: List[Any] = []
        has_events = any(t.name == PARAMETER_EVENTS
                         for t in bagmod.bag_info(str(bag_dir)).topics)
        for m in bagmod.read_messages(str(bag_dir),
                                      list(INPUTS + OUTPUTS) + [PARAMETER_EVENTS]):
            if m.topic == PARAMETER_EVENTS:
                events.append(bagmod.deserialize(m))
                continue
            if m.topic == '/pbf/melt_pool':
                # The layer of a frame is the first uint32 after the header: decode it all.
                frame = bagmod.deserialize(m)
                layers.setdefault(frame.layer, {}).setdefault('frames', []).append(m.data)
                continue
            msg = bagmod.deserialize(m)
            if m.topic == '/pbf/job':
                layers.setdefault(msg.layer, {})['job'] = msg
            elif m.topic == '/pbf/layer_done':
                layers.setdefault(msg.layer, {})['done'] = msg
            elif m.topic == '/pbf/voxel_map':
                maps[msg.layer] = msg
            else:
                tables[msg.layer] = msg
    except bagmod.BagError as exc:
        raise DemoError(str(exc)) from None
    runnable = sorted(k for k, v in layers.items() if 'job' in v and 'done' in v)
    if not runnable:
        raise DemoError(f'{bag_dir} holds no complete layer (LayerJob and LayerDone)')
    return {'layers': layers, 'order': runnable, 'maps': maps, 'tables': tables,
            'has_events': has_events, 'changes': live_changes(events, tables, runnable)}


def announce_changes(changes: Sequence[LiveChange], apply: bool, out=sys.stdout) -> None:
    """Say which recorded live parameter changes the replay re-applies, and which not."""
    silc = [c for c in changes if c.reapplied]
    other = [c for c in changes if c not in silc]
    if silc and apply:
        print('pbf replay: re-applying the parameter changes made during the build: '
              + '; '.join(c.describe() for c in silc)
              + ' (--live-changes ignore replays without them)', file=out, flush=True)
    elif silc:
        print('pbf replay: note: the build changed parameters while it ran, this replay '
              'keeps its own values (--params; --live-changes apply re-applies them): '
              + '; '.join(c.describe() for c in silc)
              + '; expect differences from the first table made after a change',
              file=out, flush=True)
    if other:
        print('pbf replay: note: not re-applied (not SILC, or no recorded table after '
              'them): ' + '; '.join(c.describe() for c in other), file=out, flush=True)


def locate_job(job, bag_dir: Path) -> str:
    """Return the job file of a LayerJob: its path, or the same name in ``jobs/`` beside."""
    path = Path(job.job_path)
    if path.is_file():
        return str(path)
    beside = bag_dir.parent / 'jobs' / path.name
    if beside.is_file():
        return str(beside)
    raise DemoError(f'job file of layer {job.layer} not found: {path} nor {beside}')


def _values(field) -> np.ndarray:
    return np.frombuffer(field, dtype=np.float32).astype(np.float64)


def max_difference(a, b) -> float:
    """Largest absolute difference of two float32 fields (NaN equal to NaN, else inf)."""
    x, y = _values(a), _values(b)
    if x.shape != y.shape:
        return math.inf
    nan_x, nan_y = np.isnan(x), np.isnan(y)
    if np.any(nan_x != nan_y):
        return math.inf
    ok = ~nan_x
    return float(np.max(np.abs(x[ok] - y[ok]))) if ok.any() else 0.0


def _drive(bag_dir: Path, out_dir: Path, data: Dict[str, Any],
           pending: Dict[int, List[LiveChange]], commands: List[Any], domain: Any, group: Any,
           interrupted: Dict[str, bool], layer_timeout: float,
           out) -> Tuple[int, List[Dict[str, Any]], List[str]]:
    """Start the nodes, play the layers, stop everything; return (status, diffs, applied)."""
    monitor = None
    diffs: List[Dict[str, Any]] = []
    applied: List[str] = []
    status = 0
    try:
        monitor = Monitor(domain.domain_id, out_dir / 'layers')
        pubs = monitor.publishers()
        group.start('recorder', ['ros2', 'bag', 'record', '-o', str(out_dir / 'bag')]
                    + list(OUTPUTS) + [PARAMETER_EVENTS])
        wait_graph(monitor, group, dict.fromkeys(OUTPUTS, 1), 60.0, interrupted)
        for name, cmd in commands:
            group.start(name, cmd)
        wait_graph(monitor, group, {'/pbf/voxel_map': 3, '/pbf/job': 1, '/pbf/melt_pool': 1,
                                    '/pbf/layer_done': 1}, 60.0, interrupted)
        # The graph can list the voxelizer's subscriptions before DDS has matched them with
        # these publishers; frames (volatile) sent before the match are lost. Wait for it.
        deadline = time.monotonic() + 60.0
        while any(p.get_subscription_count() < 1 for p in pubs.values()):
            check_alive(group)
            if interrupted['flag'] or time.monotonic() > deadline:
                raise DemoError('the voxelizer did not match the replay publishers')
            monitor.spin(0.05)
        for layer in data['order']:
            if layer in pending:
                monitor.set_parameters(LIVE_NODE, [c.parameter for c in pending[layer]])
                applied.extend(c.describe() for c in pending[layer])
                print(f'layer {layer}: set ' + ', '.join(
                    c.describe(where=False) for c in pending[layer]), file=out, flush=True)
            item = data['layers'][layer]
            job = item['job']
            if not len(job.job_data):     # a bag recorded without the job's bytes
                job.job_path = locate_job(job, bag_dir)
            pubs['/pbf/job'].publish(job)
            for raw in item.get('frames', []):
                pubs['/pbf/melt_pool'].publish(raw)
            pubs['/pbf/layer_done'].publish(item['done'])
            deadline = time.monotonic() + layer_timeout
            while not (layer in monitor.maps and (layer + 1) in monitor.tables):
                monitor.spin(0.1)
                check_alive(group)
                if interrupted['flag']:
                    raise DemoError('interrupted')
                if time.monotonic() > deadline:
                    raise DemoError(f'no map and table for layer {layer} within '
                                    f'{layer_timeout:.0f} s; see {group.log_dir}')
            row = {'layer': layer, 'frames': len(item.get('frames', []))}
            if layer in data['maps']:
                row['map'] = max_difference(monitor.maps[layer].values,
                                            data['maps'][layer].values)
            if layer + 1 in data['tables']:
                row['table'] = max_difference(monitor.tables[layer + 1].power,
                                              data['tables'][layer + 1].power)
            diffs.append(row)
            print(f"layer {layer}: {row['frames']} frames, map diff {row.get('map', 'n/a')}, "
                  f"table diff {row.get('table', 'n/a')}", file=out, flush=True)
    except DemoError as exc:
        print(f'pbf replay: {exc}', file=sys.stderr)
        status = 1
    finally:
        group.stop_all()
        if monitor is not None:
            monitor.close()
        domain.release()
    return status, diffs, applied


def replay(bag_dir: Path, out_dir: Path, config: RunConfig, tolerance: float,
           layer_timeout: float, out=sys.stdout, data: Optional[Dict[str, Any]] = None,
           apply_changes: bool = True) -> int:
    """Replay ``bag_dir`` into fresh nodes; return the exit code.

    ``data`` is :func:`load_bag`'s result (read here when not given); with
    ``apply_changes`` the SILC node's recorded live parameter changes are set again before
    the layer they took effect on.
    """
    data = data if data is not None else load_bag(bag_dir)
    pending: Dict[int, List[LiveChange]] = {}
    for change in data.get('changes', []) if apply_changes else []:
        if change.reapplied:
            pending.setdefault(change.layer, []).append(change)
    _, commands = prepare_run_dir(out_dir, config, REPLAY_NODES)
    domain, group = start_environment(out_dir)
    interrupted = {'flag': False}
    with stop_requests(interrupted):
        status, diffs, applied = _drive(bag_dir, out_dir, data, pending, commands, domain,
                                        group, interrupted, layer_timeout, out)
    values = [v for row in diffs for k, v in row.items() if k in ('map', 'table')]
    largest = max(values) if values else math.inf
    report = {'bag': str(bag_dir), 'layers': diffs, 'largest_difference': largest,
              'tolerance': tolerance, 'live_changes_applied': applied,
              'ok': bool(status == 0 and values and largest <= tolerance)}
    (out_dir / 'replay.json').write_text(json.dumps(report, indent=1, default=str))
    print(f'pbf replay: {len(diffs)} layers, largest difference {largest:.3g} '
          f"(tolerance {tolerance:g}): {'ok' if report['ok'] else 'DIFFERENT'}", file=out)
    print(str(out_dir), file=out)
    return 0 if report['ok'] else 1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``pbf replay`` options."""
    parser.add_argument('bag', help='bag directory of a recorded run (RUN/bag)')
    parser.add_argument('--out', required=True, help='output directory (must be new)')
    parser.add_argument('--params', help="parameter YAML (default: the run's params.yaml)")
    parser.add_argument('--tolerance', type=float, default=1e-4,
                        help='largest accepted difference (1e-4)')
    parser.add_argument('--layer-timeout', type=float, default=120.0,
                        help='seconds to wait for a layer map and table (120)')
    parser.add_argument('--live-changes', choices=('auto', 'apply', 'ignore'), default='auto',
                        help="SILC parameters changed during the build (the bag's "
                        '/parameter_events): set them again at the layer they took effect '
                        "on ('apply'), or not ('ignore'); 'auto' (default) applies them "
                        'unless --params is given')


def gain_note(layers_dir: Path, config: RunConfig) -> str:
    """Say when the recorded run's tables were made with a gain the replay will not use.

    Parameters
    ----------
    layers_dir : Path
        The recorded run's ``layers/`` (its ``power_<l>.npz`` record their gain).
    config : RunConfig
        The replay's configuration.

    Returns
    -------
    str
        One sentence, or '' when the gains agree (or none is recorded).
    """
    from pbf_core import run_files
    from pbf_silc.node import PARAMS

    default = next(p.default for p in PARAMS if p.name == 'gamma')
    used = config.gamma if config.gamma is not None else default
    recorded = []
    for _, path in run_files.list_power_npz(layers_dir) if layers_dir.is_dir() else []:
        gamma = run_files.load_power_npz(path).gamma
        if math.isfinite(gamma) and gamma not in recorded:
            recorded.append(gamma)
    if not recorded or recorded == [used]:
        return ''
    return (f"the recorded tables were made with gamma {', '.join(f'{g:g}' for g in recorded)} "
            f'(changed during the build?), this replay uses {used:g}: expect differences '
            'from the first table made with another gain')


def main(args: argparse.Namespace) -> int:
    """Entry of ``pbf replay``."""
    bag_dir = Path(args.bag).resolve()
    if not bag_dir.is_dir():
        print(f'pbf replay: no such bag directory: {bag_dir}', file=sys.stderr)
        return 2
    run_params = bag_dir.parent / 'params.yaml'
    ns = argparse.Namespace(params=args.params or (str(run_params) if run_params.is_file()
                                                   else None),
                            part=None, layers=None, control_start=None, open_loop=False)
    apply = args.live_changes == 'apply' or (args.live_changes == 'auto' and not args.params)
    try:
        config = build_params(ns, plant=False)   # a replay runs no plant
        data = load_bag(bag_dir)
        if data['has_events']:
            announce_changes(data['changes'], apply)
        else:
            # A bag without /parameter_events: the run's power files still say which gain
            # made each table.
            note = gain_note(bag_dir.parent / 'layers', config)
            if note:
                print(f'pbf replay: note: {note}', flush=True)
        return replay(bag_dir, Path(args.out).resolve(), config, args.tolerance,
                      args.layer_timeout, data=data, apply_changes=apply)
    except DemoError as exc:
        print(f'pbf replay: {exc}', file=sys.stderr)
        return 2
