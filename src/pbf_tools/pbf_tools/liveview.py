# SPDX-License-Identifier: Apache-2.0
"""``pbf view``: a build live in Foxglove, through the Foxglove SDK's WebSocket server.

A ROS node (``pbf_view``) takes the build's topics off the graph and serves them on a
WebSocket server (subprotocol ``foxglove.sdk.v1``) that the Foxglove app opens
(``ws://HOST:PORT``):

* every ``/pbf/...`` topic and ``/diagnostics``, as the ROS 2 messages they are (CDR with
  their ``ros2msg`` definitions), except the 2 kHz ``/pbf/melt_pool`` stream, whose throttled
  ``/pbf/melt_pool/image_raw`` is there instead;
* the per-layer voxel map, the map of the layer being collected and the next power table as
  ``foxglove.Grid`` (:data:`GRIDS`; metres, in the ``build_plate`` frame, one float32 field),
  which the layout colours with a colour map;
* the error of each region against layer (:data:`REGION_TOPIC`, JSON), from each map and the
  reference SILC reports on ``/diagnostics``.

A client that subscribes to a per-layer channel gets its latest message at once (as a
transient-local ROS subscription would). :func:`view_layout` is the layout that
``config/foxglove_layout.json`` holds.
"""

import argparse
from collections import deque
import json
import math
import sys
import time
from typing import Any, Deque, Dict, Optional

import foxglove
from foxglove.messages import (
    Grid, PackedElementField, PackedElementFieldNumericType, Pose, Quaternion, Timestamp,
    Vector2, Vector3)
from foxglove.websocket import ServerListener
from rclpy.qos import DurabilityPolicy

from . import qos

DEFAULT_PORT = 8765
"""Port of the WebSocket server (Foxglove's default)."""

SKIPPED = ('/pbf/melt_pool',)
"""Topics not served: the 2 kHz frame stream (``/pbf/melt_pool/image_raw`` is)."""

GRIDS = {
    '/pbf/voxel_map': ('/pbf/view/voxel_map', 'values'),
    '/pbf/voxel_map/live': ('/pbf/view/voxel_map_live', 'values'),
    '/pbf/power_table': ('/pbf/view/power_table', 'power'),
}
"""ROS topic -> (Grid channel, message field of the cell values)."""

REGION_TOPIC = '/pbf/view/region_error'
"""JSON channel: a map's region means and errors against the reference, one per layer."""

REGION_SCHEMA = {
    'type': 'object', 'title': 'pbf region error',
    'properties': {
        'layer': {'type': 'integer'},
        'reference': {'type': 'number', 'description': 'y_d [px]; 0 while unknown'},
        **{f'{r}_mean': {'type': 'number', 'description': f'{r} mean [px]'}
           for r in ('all', 'edge', 'interior')},
        **{f'{r}_error': {'type': 'number', 'description': f'({r} mean - y_d) / y_d [%]'}
           for r in ('all', 'edge', 'interior')},
    },
}

SCAN_PERIOD = 1.0
"""Seconds between two looks at the graph for new topics."""


def grid_message(msg: Any, field: str) -> Grid:
    """Return the ``foxglove.Grid`` of a VoxelMap or PowerTable (SI units, row-major cells).

    Cell ``(ix, iy)`` is voxel ``iy * nx + ix`` of the message, one float32 named ``field``
    (NaN where the message has none); the grid's corner is the voxel grid's origin.
    """
    g = msg.grid
    data = bytes(getattr(msg, field))
    stamp = msg.header.stamp
    return Grid(
        timestamp=Timestamp(sec=stamp.sec, nsec=stamp.nanosec), frame_id='build_plate',
        pose=Pose(position=Vector3(x=g.origin_x * 1e-3, y=g.origin_y * 1e-3, z=0.0),
                  orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
        column_count=int(g.nx),
        cell_size=Vector2(x=g.voxel_size * 1e-3, y=g.voxel_size * 1e-3),
        row_stride=4 * int(g.nx), cell_stride=4,
        fields=[PackedElementField(name=field, offset=0,
                                   type=PackedElementFieldNumericType.Float32)],
        data=data)


def region_record(msg: Any, reference: Optional[float]) -> Dict[str, Any]:
    """Return the :data:`REGION_TOPIC` record of a VoxelMap (errors 0 while y_d is unknown)."""
    import numpy as np

    from .demo import region_errors
    r = region_errors(msg, reference)
    values = np.frombuffer(bytes(msg.values), dtype=np.float32)
    counts = np.frombuffer(bytes(msg.counts), dtype=np.uint32)
    part = values[(counts > 0) & np.isfinite(values)]
    r['all'] = float(part.mean(dtype=np.float64)) if part.size else math.nan
    out: Dict[str, Any] = {'layer': int(msg.layer), 'reference': float(reference or 0.0)}
    for name in ('all', 'edge', 'interior'):
        mean = r[name]
        out[f'{name}_mean'] = mean if math.isfinite(mean) else 0.0
        err = 100.0 * (mean - reference) / reference if reference else 0.0
        out[f'{name}_error'] = err if math.isfinite(err) else 0.0
    return out


class _Listener(ServerListener):
    """Notes the channels a client subscribes to, for :meth:`LiveView.resend`."""

    def __init__(self) -> None:
        self.subscribed: Deque[int] = deque()

    def on_subscribe(self, client: Any, channel: Any) -> None:  # noqa: D102 - SDK hook
        self.subscribed.append(channel.id)


class LiveView:
    """The ``pbf_view`` node and its WebSocket server.

    Parameters
    ----------
    context : rclpy.context.Context
        An initialised context (its domain is the build's).
    host : str
        Address to listen on.
    port : int
        Port (0: any free one; :attr:`port` says which).
    """

    def __init__(self, context: Any, host: str = '127.0.0.1', port: int = DEFAULT_PORT) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.node = rclpy.create_node('pbf_view', context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.types: set = set()
        self.typestore = None
        self.listener = _Listener()
        self.server = foxglove.start_server(name='pbf view', host=host, port=port,
                                            server_listener=self.listener)
        self.port = self.server.port
        self.url = f'ws://{host}:{self.port}'
        self.channels: Dict[str, foxglove.Channel] = {}
        self.latest: Dict[int, bytes] = {}
        self.by_id: Dict[int, Any] = {}
        self.subscriptions: Dict[str, Any] = {}
        self.grid_channels = {topic: foxglove.channels.GridChannel(name)
                              for topic, (name, _) in GRIDS.items()}
        self.region_channel = foxglove.Channel(REGION_TOPIC, schema=REGION_SCHEMA)
        self.reference: Optional[float] = None
        self.node.create_timer(SCAN_PERIOD, self.scan)
        self.node.create_timer(0.1, self.resend)
        self.scan()

    # ------------------------------------------------------------------ topics

    def scan(self) -> None:
        """Serve every new topic of the graph that the view serves."""
        for topic, types in self.node.get_topic_names_and_types():
            if topic in self.subscriptions or topic in SKIPPED or not types:
                continue
            if not (topic.startswith('/pbf/') or topic == '/diagnostics'):
                continue
            self.serve(topic, types[0])

    def serve(self, topic: str, msgtype: str) -> None:
        """Subscribe to ``topic`` (raw) and advertise it with its ROS 2 definition."""
        from .bag import make_typestore
        from .ros2cli.common import get_message_class
        try:
            cls = get_message_class(msgtype)
            self.typestore = make_typestore(set(self.types) | {msgtype})
            definition, _ = self.typestore.generate_msgdef(msgtype, ros_version=2)
        except Exception as exc:  # noqa: B902 - a type the view cannot describe is left out
            self.node.get_logger().warning(f'{topic} ({msgtype}) not served: {exc}')
            self.subscriptions[topic] = None
            return
        self.types.add(msgtype)
        channel = foxglove.Channel(topic, message_encoding='cdr', schema=foxglove.Schema(
            name=msgtype, encoding='ros2msg', data=definition.encode()))
        self.channels[topic] = channel
        offered = [i.qos_profile for i in self.node.get_publishers_info_by_topic(topic)]
        profile = qos.adapt_to_publishers(qos.LATCHED_SUB_QOS, offered)
        latched = profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
        self.subscriptions[topic] = self.node.create_subscription(
            cls, topic, lambda data: self.on_message(topic, cls, channel, latched, data),
            profile, raw=True)

    def on_message(self, topic: str, cls: Any, channel: Any, latched: bool,
                   data: bytes) -> None:
        """Forward one serialized message; derive the Grid and region channels from it."""
        from rclpy.serialization import deserialize_message
        now = time.time_ns()
        channel.log(data, log_time=now)
        if latched:
            self.latest[channel.id()] = data
            self.by_id[channel.id()] = channel
        if topic in GRIDS or topic == '/diagnostics':
            msg = deserialize_message(data, cls)
            if topic == '/diagnostics':
                self.note_reference(msg)
                return
            grid_channel = self.grid_channels[topic]
            grid = grid_message(msg, GRIDS[topic][1])
            grid_channel.log(grid, log_time=now)
            if topic != '/pbf/voxel_map/live':
                self.latest[grid_channel.id()] = grid
                self.by_id[grid_channel.id()] = grid_channel
            if topic == '/pbf/voxel_map':
                self.region_channel.log(region_record(msg, self.reference), log_time=now)

    def note_reference(self, msg: Any) -> None:
        """Take SILC's reference y_d from its /diagnostics status once it is known."""
        for status in msg.status:
            if status.name != 'silc: controller':
                continue
            for kv in status.values:
                if kv.key == 'reference y_d [px]':
                    try:
                        self.reference = float(kv.value)
                    except ValueError:
                        pass

    def resend(self) -> None:
        """Log the latest per-layer message again on channels a client just subscribed to."""
        while self.listener.subscribed:
            cid = self.listener.subscribed.popleft()
            if cid in self.latest:
                self.by_id[cid].log(self.latest[cid], log_time=time.time_ns())

    # ------------------------------------------------------------------ life

    def spin(self, timeout: float) -> None:
        """Handle what arrived, waiting at most ``timeout`` s."""
        self.executor.spin_once(timeout_sec=timeout)

    def close(self) -> None:
        """Stop the server and destroy the node."""
        self.server.stop()
        self.executor.shutdown()
        self.node.destroy_node()


def view_layout() -> Any:
    """Return the Foxglove layout of a build (``config/foxglove_layout.json``).

    Left: the layer being collected filling in, over the last full map; the next power table
    below it; right: the melt-pool camera, the error of each region against layer, and every
    node's /diagnostics.
    """
    import foxglove.layouts as fl

    def grid_view(title: str, topics: Dict[str, Any]) -> Any:
        return fl.ThreeDeePanel(title=title, config=fl.ThreeDeeConfig(
            fixed_frame='build_plate', follow_tf='build_plate',
            camera_state=fl.ThreeDeeCameraState(distance=0.03, perspective=False, phi=0.0,
                                                target=(0.008, 0.008, 0.0)),
            topics=topics))

    def grid(field: str, lo: float, hi: float, visible: bool = True) -> Any:
        return fl.BaseRendererGridTopicSettings(
            visible=visible, color_mode='colormap', color_map='turbo', color_field=field,
            min_value=lo, max_value=hi, interpolation_method='nearestNeighbor')

    maps = grid_view('voxel map [px]: this layer filling in, the last layer below', {
        GRIDS['/pbf/voxel_map'][0]: grid('values', 0.0, 100.0),
        GRIDS['/pbf/voxel_map/live'][0]: grid('values', 0.0, 100.0)})
    table = grid_view('next power table [W]', {
        GRIDS['/pbf/power_table'][0]: grid('power', 150.0, 350.0)})
    camera = fl.ImagePanel(title='melt-pool camera (throttled)', config=fl.ImageConfig(
        image_mode=fl.ImageModeConfig(image_topic='/pbf/melt_pool/image_raw',
                                      calibration_topic='/pbf/melt_pool/camera_info')))
    colours = {'all': '#7f7f7f', 'edge': '#d62728', 'interior': '#1f77b4'}
    errors = fl.PlotPanel(title='region error against layer [%]', config=fl.PlotConfig(
        x_axis_val='custom', x_axis_label='layer', y_axis_label='error [%]',
        x_axis_path=fl.PlotXAxisPath(value=f'{REGION_TOPIC}.layer'),
        paths=[fl.PlotSeries(value=f'{REGION_TOPIC}.{r}_error', label=r, color=c,
                             x_value_path=f'{REGION_TOPIC}.layer')
               for r, c in colours.items()],
        show_legend=True))
    health = fl.DiagnosticsSummaryPanel(title='node health (/diagnostics)',
                                        config=fl.DiagnosticsSummaryConfig(
                                            topic_to_render='/diagnostics', sort_by_level=True))
    left = fl.SplitContainer(direction='column', items=[
        fl.SplitItem(proportion=3, content=maps), fl.SplitItem(proportion=2, content=table)])
    right = fl.SplitContainer(direction='column', items=[
        fl.SplitItem(proportion=2, content=camera), fl.SplitItem(proportion=2, content=errors),
        fl.SplitItem(proportion=2, content=health)])
    return fl.Layout(content=fl.SplitContainer(direction='row', items=[
        fl.SplitItem(proportion=3, content=left), fl.SplitItem(proportion=2, content=right)]))


def layout_json() -> str:
    """Return :func:`view_layout` as the indented JSON of the layout file."""
    return json.dumps(json.loads(view_layout().to_json()), indent=2, sort_keys=True) + '\n'


def main(args: argparse.Namespace) -> int:
    """Entry of ``pbf view``: serve until Ctrl-C, SIGTERM or SIGHUP."""
    if args.write_layout:
        with open(args.write_layout, 'w') as f:
            f.write(layout_json())
        return 0
    if not 0 <= args.port <= 65535:
        print(f'pbf view: --port must be 0..65535, got {args.port}', file=sys.stderr)
        return 2
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    from .procs import stop_requests
    context = Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    stop = {'flag': False}
    view = None
    try:
        with stop_requests(stop):
            try:
                view = LiveView(context, args.host, args.port)
            except RuntimeError as exc:
                print(f'pbf view: cannot serve on {args.host}:{args.port}: {exc}',
                      file=sys.stderr)
                return 1
            print(f'pbf view: serving {view.url} (Foxglove: Open connection, Foxglove '
                  'WebSocket; layout config/foxglove_layout.json)', flush=True)
            while not stop['flag']:
                view.spin(0.1)
    finally:
        if view is not None:
            view.close()
        context.try_shutdown()
    print('pbf view: stopped', flush=True)
    return 0


__all__ = ['DEFAULT_PORT', 'GRIDS', 'LiveView', 'REGION_TOPIC', 'grid_message', 'main',
           'view_layout']
