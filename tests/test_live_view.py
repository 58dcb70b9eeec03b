# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Watching a running demo as a ROS user does: /diagnostics, the topic list, Foxglove.

One ``pbf demo --view`` (fast plant, 10 layers, SILC from layer 2) is watched for the whole
module: a ROS node on its domain reads /diagnostics and the image topics, ``ros2 topic list
-t`` runs mid-build, and a WebSocket client (subprotocol ``foxglove.sdk.v1``) subscribes to
the live view's voxel-map channel. The Grid messages are decoded with a protobuf reader of
this file's own, from the schema the server advertises, and compared with the run's
``layer_<l>.npz``.
"""

import base64
import json
import os
from pathlib import Path
import queue
import re
import struct
import subprocess
import sys
import threading
import time

import numpy as np
from pbf_core import run_files, run_summary, voxelize
from pbf_tools import bag
from pbf_tools.conversions import image_pixels
import pytest

pytestmark = [pytest.mark.ros, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[1]
FAST = {'sim_plant': {'mesh_size': 0.2, 'window_layers': 4}}
LAYERS = 10
DEMO_TIMEOUT = 400.0
NEW_TOPICS = {
    '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
    '/pbf/melt_pool/image_raw': 'sensor_msgs/msg/Image',
    '/pbf/melt_pool/camera_info': 'sensor_msgs/msg/CameraInfo',
    '/pbf/voxel_map/image': 'sensor_msgs/msg/Image',
    '/pbf/voxel_map/preview': 'sensor_msgs/msg/Image',
    '/pbf/voxel_map/live': 'pbf_interfaces/msg/VoxelMap',
    '/pbf/power_table/image': 'sensor_msgs/msg/Image',
    '/pbf/power_table/preview': 'sensor_msgs/msg/Image',
}


# ----------------------------------------------------------------------- protobuf, by hand


def _varint(buf: bytes, i: int):
    shift = value = 0
    while True:
        b = buf[i]
        i += 1
        value |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return value, i


def pb_fields(buf: bytes) -> list:
    """Return ``(field number, value)`` of a protobuf message (bytes for length-delimited)."""
    out, i = [], 0
    while i < len(buf):
        key, i = _varint(buf, i)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, i = _varint(buf, i)
        elif wire == 1:
            value, i = buf[i:i + 8], i + 8
        elif wire == 2:
            n, i = _varint(buf, i)
            value, i = buf[i:i + n], i + n
        elif wire == 5:
            value, i = buf[i:i + 4], i + 4
        else:
            raise ValueError(f'wire type {wire}')
        out.append((number, value))
    return out


def message_fields(descriptor_set: bytes, full_name: str) -> dict:
    """Return field name -> number of message ``full_name`` in a FileDescriptorSet."""
    package, _, name = full_name.rpartition('.')
    for num, file_proto in pb_fields(descriptor_set):   # FileDescriptorSet.file = 1
        f = pb_fields(file_proto)
        pkg = [v.decode() for n, v in f if n == 2]
        if pkg != [package]:
            continue
        for n, msg_proto in f:
            if n != 4:   # FileDescriptorProto.message_type
                continue
            m = pb_fields(msg_proto)
            if [v.decode() for k, v in m if k == 1] != [name]:
                continue
            fields = {}
            for k, field_proto in m:
                if k == 2:   # DescriptorProto.field: name = 1, number = 3
                    fd = dict(pb_fields(field_proto))
                    fields[fd[1].decode()] = fd[3]
            return fields
    raise KeyError(full_name)


def decode_grid(schema: bytes, payload: bytes) -> dict:
    """Return column_count, frame_id and the float32 cells of a foxglove.Grid message."""
    numbers = message_fields(schema, 'foxglove.Grid')
    got = {}
    for n, v in pb_fields(payload):
        got.setdefault(n, v)
    columns = got[numbers['column_count']]   # fixed32 in foxglove's .proto, varint in others
    if isinstance(columns, bytes):
        columns = struct.unpack('<I', columns)[0]
    cells = np.frombuffer(got[numbers['data']], dtype='<f4')
    return {'columns': columns, 'frame_id': got[numbers['frame_id']].decode(),
            'cells': cells.reshape(-1, columns)}


# ----------------------------------------------------------------------- the watched demo


class FoxgloveClient(threading.Thread):
    """Subscribes to one channel of a Foxglove WebSocket server; keeps its payloads."""

    def __init__(self, url: str, topic: str) -> None:
        super().__init__(daemon=True)
        self.url, self.topic = url, topic
        self.subprotocol = None
        self.channel = None
        self.payloads = []
        self.error = None
        self.stop = threading.Event()

    def run(self) -> None:
        from websockets.exceptions import ConnectionClosedOK
        from websockets.sync.client import connect
        try:
            with connect(self.url, subprotocols=['foxglove.sdk.v1'], open_timeout=20,
                         max_size=None) as ws:
                self.subprotocol = ws.subprotocol
                while not self.stop.is_set():
                    try:
                        msg = ws.recv(timeout=0.5)
                    except TimeoutError:
                        continue
                    if isinstance(msg, str):
                        op = json.loads(msg)
                        if op.get('op') == 'advertise' and self.channel is None:
                            for ch in op['channels']:
                                if ch['topic'] == self.topic:
                                    self.channel = ch
                                    ws.send(json.dumps({'op': 'subscribe', 'subscriptions': [
                                        {'id': 7, 'channelId': ch['id']}]}))
                    elif msg[0] == 0x01:   # message data: sub id u32, time u64, payload
                        sub_id, _ = struct.unpack_from('<IQ', msg, 1)
                        if sub_id == 7:
                            self.payloads.append(bytes(msg[13:]))
        except ConnectionClosedOK:
            pass   # the demo stopped its view at the end of the build
        except Exception as exc:  # noqa: B902 - reported by the test
            self.error = exc


@pytest.fixture(scope='module')
def watched(tmp_path_factory):
    """Run the demo with its live view and watch it; return what was seen."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions
    from sensor_msgs.msg import Image
    import yaml

    from pbf_tools import qos
    tmp = tmp_path_factory.mktemp('watch')
    params = tmp / 'fast.yaml'
    params.write_text(yaml.safe_dump(FAST))
    run_dir = tmp / 'run'
    env = dict(os.environ, PYTHONUNBUFFERED='1')
    demo = subprocess.Popen(
        [sys.executable, '-m', 'pbf_tools.cli', 'demo', '--layers', str(LAYERS),
         '--control-start', '2', '--params', str(params), '--out', str(run_dir), '--view',
         '--view-port', '0'], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env=env)
    lines = queue.Queue()
    threading.Thread(target=lambda: [lines.put(ln) for ln in demo.stdout], daemon=True).start()
    out = []
    deadline = time.monotonic() + DEMO_TIMEOUT

    def next_line(pattern):
        while time.monotonic() < deadline:
            try:
                line = lines.get(timeout=0.2)
            except queue.Empty:
                if demo.poll() is not None and lines.empty():
                    break
                continue
            out.append(line)
            m = re.search(pattern, line)
            if m:
                return m
        raise AssertionError(f'no line matching {pattern!r}:\n' + ''.join(out))

    domain = int(next_line(r'ROS domain (\d+),').group(1))
    url = next_line(r'live view (ws://\S+)').group(1)
    client = FoxgloveClient(url, '/pbf/view/voxel_map')
    client.start()
    seen = {'diagnostics': [], 'image_raw': [], 'map_image': [], 'table_image': []}
    context = Context()
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    rclpy.init(context=context, domain_id=domain,
               signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node('watch_test', context=context)
    node.create_subscription(DiagnosticArray, '/diagnostics', seen['diagnostics'].append,
                             qos.DIAGNOSTICS_QOS)
    node.create_subscription(Image, '/pbf/melt_pool/image_raw', seen['image_raw'].append,
                             qos.IMAGE_SUB_QOS)
    node.create_subscription(Image, '/pbf/voxel_map/image', seen['map_image'].append,
                             qos.LATCHED_SUB_QOS)
    node.create_subscription(Image, '/pbf/power_table/image', seen['table_image'].append,
                             qos.LATCHED_SUB_QOS)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    topic_list = None
    try:
        while demo.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
            while not lines.empty():
                line = lines.get()
                out.append(line)
                if topic_list is None and line.startswith('layer 0 ('):
                    topic_list = subprocess.Popen(
                        ['ros2', 'topic', 'list', '-t'], stdout=subprocess.PIPE,
                        stderr=subprocess.STDOUT, text=True,
                        env=dict(env, ROS_DOMAIN_ID=str(domain),
                                 ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST'))
        listing = topic_list.communicate(timeout=60)[0] if topic_list else ''
    finally:
        client.stop.set()
        client.join(10)
        executor.shutdown()
        node.destroy_node()
        context.try_shutdown()
        if demo.poll() is None:
            demo.kill()
    demo.wait(30)
    while not lines.empty():
        out.append(lines.get())
    assert demo.returncode == 0, ''.join(out)
    return {'run_dir': run_dir, 'stdout': ''.join(out), 'url': url, 'client': client,
            'listing': listing, **seen}


def latest_statuses(arrays) -> dict:
    out = {}
    for arr in arrays:
        for st in arr.status:
            out[st.name] = st
    return out


def test_demo_prints_the_live_views_url(watched):
    assert re.fullmatch(r'ws://127\.0\.0\.1:\d+', watched['url'])
    assert (watched['run_dir'] / 'logs' / 'view.log').is_file()


def test_every_nodes_diagnostics_match_the_run_summary(watched):
    from diagnostic_msgs.msg import DiagnosticStatus
    summary = run_summary.read_summary(watched['run_dir'] / 'summary.json')
    rows = summary['layers']
    st = latest_statuses(watched['diagnostics'])
    nodes = {n.split(':')[0] for n in st}
    assert nodes == {'silc', 'voxelizer', 'sim_plant', 'scanner_bridge'}
    kv = {name: {v.key: v.value for v in s.values} for name, s in st.items()}
    assert int(kv['sim_plant: frames']['frames published']) == \
        sum(r['samples_expected'] for r in rows)
    assert int(kv['sim_plant: layer']['layers run']) == LAYERS
    assert int(kv['voxelizer: frames']['frames received']) == \
        sum(r['samples_received'] for r in rows)
    assert int(kv['voxelizer: layer']['maps published']) == len(rows) == LAYERS
    assert int(kv['silc: controller']['maps accepted']) == LAYERS
    assert float(kv['silc: controller']['reference y_d [px]']) == \
        pytest.approx(summary['reference'], rel=1e-5)
    assert int(kv['scanner_bridge: jobs']['jobs written']) == LAYERS
    assert all(s.level == DiagnosticStatus.OK for s in st.values()), \
        {n: s.message for n, s in st.items() if s.level != DiagnosticStatus.OK}
    # about once a second from each node while it ran, besides the forced updates
    stamps = [a.header.stamp.sec + 1e-9 * a.header.stamp.nanosec for a in
              watched['diagnostics'] if a.status and a.status[0].name.startswith('silc:')]
    assert len(stamps) >= 5 and min(np.diff(stamps)) >= 0


def test_images_during_the_demo_are_the_frames_maps_and_tables(watched):
    run_dir = watched['run_dir']
    recorded = bag.read_messages(str(run_dir / 'bag'), ['/pbf/melt_pool'])
    frames = {(m.header.stamp.sec, m.header.stamp.nanosec): m
              for m in (bag.deserialize(b) for b in recorded)}
    assert watched['image_raw']
    for img in watched['image_raw']:
        frame = frames[(img.header.stamp.sec, img.header.stamp.nanosec)]
        assert frame.sample % 200 == 0
        np.testing.assert_array_equal(image_pixels(img), image_pixels(frame.image))
    layers = {layer: voxelize.load_layer_npz(path).y_s.astype(np.float32)
              for layer, path in voxelize.list_layer_npz(run_dir / 'layers')}
    for img in watched['map_image']:
        values = image_pixels(img)[::-1].ravel()
        assert any(np.array_equal(values, y, equal_nan=True) for y in layers.values())
    tables = [run_files.load_power_npz(p).power.astype(np.float32)
              for _, p in run_files.list_power_npz(run_dir / 'layers')]
    assert watched['table_image']
    for img in watched['table_image']:
        values = image_pixels(img)[::-1].ravel()
        assert any(np.array_equal(values, t, equal_nan=True) for t in tables)


def test_topic_list_names_the_new_topics_with_their_types(watched):
    # it ran from layer 0's progress line on; the nodes were still up when it printed
    assert '/pbf/job [pbf_interfaces/msg/LayerJob]' in watched['listing'], watched['stdout']
    listed = dict(re.findall(r'^(\S+) \[(\S+)\]$', watched['listing'], re.M))
    for topic, kind in NEW_TOPICS.items():
        assert listed.get(topic) == kind, watched['listing']


def test_foxglove_client_decodes_a_whole_voxel_map(watched):
    client = watched['client']
    assert client.error is None and client.subprotocol == 'foxglove.sdk.v1'
    ch = client.channel
    assert ch['schemaName'] == 'foxglove.Grid' and ch['encoding'] == 'protobuf'
    schema = base64.b64decode(ch['schema'])
    assert client.payloads
    layers = {layer: voxelize.load_layer_npz(path) for layer, path in
              voxelize.list_layer_npz(watched['run_dir'] / 'layers')}
    matched = set()
    for payload in client.payloads:
        grid = decode_grid(schema, payload)
        assert grid['frame_id'] == 'build_plate'
        for layer, result in layers.items():
            expect = result.y_s.astype(np.float32).reshape(result.grid.ny, result.grid.nx)
            if grid['cells'].shape == expect.shape and \
                    np.array_equal(grid['cells'], expect, equal_nan=True):
                matched.add(layer)
                break
        else:
            raise AssertionError('a Grid that is no layer_<l>.npz of the run')
    assert matched


def test_the_bag_opens_with_its_schemas(watched):
    from mcap.reader import make_reader
    path = next((watched['run_dir'] / 'bag').glob('*.mcap'))
    with open(path, 'rb') as f:
        summary = make_reader(f).get_summary()
    topics = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    assert '/diagnostics' in topics
    for topic, schema in topics.items():
        assert schema.encoding == 'ros2msg' and schema.data, topic
        assert summary.channels and all(c.message_encoding == 'cdr'
                                        for c in summary.channels.values())
    assert topics['/diagnostics'].name == 'diagnostic_msgs/msg/DiagnosticArray'
    assert b'DiagnosticStatus' in topics['/diagnostics'].data


# ----------------------------------------------------------------------- the report, in a browser

CHROMIUM_FLAGS = ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic',
                  '--no-first-run', '--disable-background-networking',
                  '--disable-component-update', '--disable-sync']


class DevTools:
    """Headless Chromium driven over its DevTools protocol (a websockets client)."""

    def __init__(self, profile: Path) -> None:
        import shutil
        exe = shutil.which('chromium')
        assert exe, "Debian's chromium is not installed (ros2_ws/setup.sh installs it as root)"
        self.proc = subprocess.Popen(
            [exe, *CHROMIUM_FLAGS, f'--user-data-dir={profile}', '--remote-debugging-port=0',
             'about:blank'], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        found = queue.Queue()

        def drain():
            for line in self.proc.stderr:
                m = re.search(r'DevTools listening on (ws://\S+)', line)
                if m:
                    found.put(m.group(1))
        threading.Thread(target=drain, daemon=True).start()
        from websockets.sync.client import connect
        self.ws = connect(found.get(timeout=60), max_size=None, open_timeout=20)
        self.next_id = 0
        self.events = []
        self.session = None

    def call(self, method: str, timeout: float = 60.0, **params):
        self.next_id += 1
        msg = {'id': self.next_id, 'method': method, 'params': params}
        if self.session:
            msg['sessionId'] = self.session
        self.ws.send(json.dumps(msg))
        deadline = time.monotonic() + timeout
        while True:
            reply = json.loads(self.ws.recv(timeout=max(0.1, deadline - time.monotonic())))
            if reply.get('id') == self.next_id:
                assert 'error' not in reply, reply
                return reply['result']
            self.events.append(reply)

    def wait_event(self, method: str, timeout: float = 60.0) -> dict:
        deadline = time.monotonic() + timeout
        while not any(e.get('method') == method for e in self.events):
            self.events.append(json.loads(self.ws.recv(
                timeout=max(0.1, deadline - time.monotonic()))))
        return next(e for e in self.events if e.get('method') == method)

    def close(self) -> None:
        self.ws.close()
        self.proc.terminate()
        self.proc.wait(10)


@pytest.fixture(scope='module')
def report_in_browser(watched, tmp_path_factory):
    """Open RUN/report/index.html in headless Chromium; return images, errors, screenshot."""
    import cv2
    index = watched['run_dir'] / 'report' / 'index.html'
    browser = DevTools(tmp_path_factory.mktemp('chromium-profile'))
    try:
        target = browser.call('Target.createTarget', url='about:blank')['targetId']
        browser.session = browser.call('Target.attachToTarget', targetId=target,
                                       flatten=True)['sessionId']
        for domain in ('Page', 'Runtime', 'Log'):
            browser.call(f'{domain}.enable')
        browser.call('Emulation.setDeviceMetricsOverride', width=1200, height=2400,
                     deviceScaleFactor=1, mobile=False)
        browser.call('Page.navigate', url=index.as_uri())
        browser.wait_event('Page.loadEventFired')
        images = browser.call('Runtime.evaluate', returnByValue=True, expression=(
            'Array.from(document.images).map(i => [i.getAttribute("src"), i.complete, '
            'i.naturalWidth, i.naturalHeight])'))['result']['value']
        shot = browser.call('Page.captureScreenshot', format='png')['data']
        errors = [e for e in browser.events if
                  (e.get('method') == 'Runtime.consoleAPICalled'
                   and e['params']['type'] in ('error', 'assert'))
                  or e.get('method') == 'Runtime.exceptionThrown'
                  or (e.get('method') == 'Log.entryAdded'
                      and e['params']['entry']['level'] == 'error')]
    finally:
        browser.close()
    pixels = cv2.imdecode(np.frombuffer(base64.b64decode(shot), np.uint8), cv2.IMREAD_COLOR)
    return {'index': index, 'images': images, 'errors': errors, 'pixels': pixels}


def test_report_images_all_load_in_chromium(report_in_browser):
    images = report_in_browser['images']
    files = sorted(p.name for p in report_in_browser['index'].parent.glob('*.png'))
    assert sorted(src for src, *_ in images) == files and len(files) >= 6
    for src, complete, width, height in images:
        assert complete and width > 300 and height > 200, src


def test_report_has_no_console_error(report_in_browser):
    assert report_in_browser['errors'] == []


def test_report_screenshot_is_not_blank(report_in_browser):
    pixels = report_in_browser['pixels']
    assert pixels is not None and pixels.shape[:2] == (2400, 1200)
    grey = pixels.mean(axis=2)
    ink = grey < 200                     # text, axes, curves and maps on a white page
    assert 0.02 < ink.mean() < 0.9, ink.mean()
    assert grey.std() > 25
    colour = np.abs(pixels.astype(int) - pixels.mean(axis=2, keepdims=True)).max(axis=2) > 40
    assert colour.mean() > 0.005          # the maps' and curves' colours, not grey only
