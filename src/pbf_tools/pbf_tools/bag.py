# SPDX-License-Identifier: Apache-2.0
"""Record and play rosbag2 bags in MCAP storage, built on the ``rosbags`` library.

The engine behind ``ros2 bag record|play|info`` and the ``pbf`` tools that reuse it:

- :func:`record` subscribes raw (serialized CDR, no deserialization) with each topic's
  publisher QoS adapted as rosbag2 does (RELIABLE + KEEP_ALL for streams such as
  ``/pbf/melt_pool``, TRANSIENT_LOCAL where every publisher latches), on an
  single-threaded executor; a writer thread appends to the bag. Message definitions (custom
  ``pbf_interfaces`` types included, read from their .msg files) are stored as MCAP
  schemas in ``ros2msg`` encoding and the offered QoS profiles in the metadata, which
  names the distro the definitions are from (:data:`ROS_DISTRO`).
- :func:`play` republishes the serialized messages in recorded order at recorded timing
  scaled by ``rate`` with the recorded QoS, waiting (bounded) for subscribers first and
  for reliable acknowledgements at the end.
- :func:`read_messages`, :func:`bag_info` and :func:`deserialize` read bags back.
"""

from dataclasses import dataclass, field
import datetime
import os
from pathlib import Path
import queue
import re
import threading
import time
from typing import Any, Callable, Dict, Iterable, Iterator, List, Optional, Sequence, Tuple

from pbf_tools import qos as pbf_qos

#: Compression choices of :func:`record` (``zstd``: MCAP chunk compression).
COMPRESSION_CHOICES = ('zstd', 'none')

#: The ``ros_distro`` of the bags written here: the distro of the type store
#: (:func:`make_typestore`) whose definitions and type hashes they hold.
ROS_DISTRO = 'jazzy'

_DISTRO_RE = re.compile(r'^(\s*ros_distro: )rosbags$', re.MULTILINE)

_BUILTIN_TYPES = {
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
    'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring', 'time', 'duration'}
_FIELD_TYPE_RE = re.compile(r'^\s*([A-Za-z][A-Za-z0-9_/]*)')


class BagError(Exception):
    """A bag cannot be written or read (message is one line, for the CLI)."""


@dataclass
class BagMessage:
    """One stored message.

    Attributes
    ----------
    topic : str
        Topic name.
    msgtype : str
        Type string, e.g. ``pbf_interfaces/msg/MeltPoolFrame``.
    timestamp : int
        Receive time in ns since the epoch (as rosbag2 stores it).
    data : bytes
        Serialized CDR message (what ``rclpy.serialization.serialize_message`` returns).
    """

    topic: str
    msgtype: str
    timestamp: int
    data: bytes


@dataclass
class RecordResult:
    """What :func:`record` wrote.

    Attributes
    ----------
    path : str
        Bag directory.
    counts : dict
        Topic -> messages written.
    types : dict
        Topic -> type string.
    """

    path: str
    counts: Dict[str, int] = field(default_factory=dict)
    types: Dict[str, str] = field(default_factory=dict)

    @property
    def message_count(self) -> int:
        """Total messages written."""
        return sum(self.counts.values())


@dataclass
class PlayResult:
    """What :func:`play` published.

    Attributes
    ----------
    counts : dict
        Topic -> messages published.
    duration : float
        Wall time of the playback in seconds (from first to last publish).
    waited_for : list of str
        Topics that got no subscriber within ``wait_for_subscribers``.
    stopped : bool
        True when ``stop_event`` ended the playback early.
    """

    counts: Dict[str, int] = field(default_factory=dict)
    duration: float = 0.0
    waited_for: List[str] = field(default_factory=list)
    stopped: bool = False

    @property
    def message_count(self) -> int:
        """Total messages published."""
        return sum(self.counts.values())


# --------------------------------------------------------------------------- types


def _find_msg_file(msgtype: str) -> Optional[Path]:
    pkg, _, name = msgtype.split('/')
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if prefix:
            path = Path(prefix, 'share', pkg, 'msg', f'{name}.msg')
            if path.is_file():
                return path
    return None


def _referenced_types(text: str, pkg: str) -> List[str]:
    refs = []
    for line in text.splitlines():
        tokens = line.split('#', 1)[0].split()
        if len(tokens) < 2 or '=' in tokens[1] or tokens[1:2] == ['='] \
                or (len(tokens) > 2 and tokens[2].startswith('=')):
            continue  # blank, comment or constant (constants are builtin types)
        m = _FIELD_TYPE_RE.match(tokens[0])
        if not m or m.group(1) in _BUILTIN_TYPES:
            continue
        base = m.group(1)
        if base == 'Header':
            refs.append('std_msgs/msg/Header')
        elif '/' in base:
            parts = base.split('/')
            refs.append(f'{parts[0]}/msg/{parts[-1]}')
        else:
            refs.append(f'{pkg}/msg/{base}')
    return refs


def make_typestore(msgtypes: Iterable[str] = ()) -> Any:
    """Return a rosbags Jazzy typestore that knows ``msgtypes`` and their dependencies.

    Types missing from rosbags' built-in Jazzy store (e.g. ``pbf_interfaces``) are read
    from ``share/<pkg>/msg/<Name>.msg`` on ``AMENT_PREFIX_PATH``.

    Parameters
    ----------
    msgtypes : iterable of str
        Type strings such as ``pbf_interfaces/msg/VoxelMap``.

    Returns
    -------
    rosbags.typesys.store.Typestore
        The typestore.

    Raises
    ------
    BagError
        When a type's .msg file cannot be found or parsed.
    """
    from rosbags.typesys import get_types_from_msg, get_typestore, Stores
    store = get_typestore(Stores.ROS2_JAZZY)
    pending = list(msgtypes)
    seen = set()
    while pending:
        msgtype = pending.pop()
        if msgtype in seen or msgtype in store.fielddefs:
            continue
        seen.add(msgtype)
        path = _find_msg_file(msgtype)
        if path is None:
            raise BagError(f"no definition (.msg file) found for type '{msgtype}'")
        text = path.read_text(encoding='utf-8')
        try:
            store.register(get_types_from_msg(text, msgtype))
        except Exception as exc:  # rosbags raises several parser errors
            raise BagError(f'cannot parse {path}: {exc}') from None
        pending.extend(_referenced_types(text, msgtype.split('/')[0]))
    return store


# --------------------------------------------------------------------------- record


def default_bag_name() -> str:
    """Return rosbag2's default bag directory name, ``rosbag2_YYYY_MM_DD-HH_MM_SS``."""
    return datetime.datetime.now().strftime('rosbag2_%Y_%m_%d-%H_%M_%S')


def _name_distro(metadata: str) -> str:
    """Return bag metadata (YAML text written by rosbags) naming :data:`ROS_DISTRO`."""
    return _DISTRO_RE.sub(rf'\g<1>{ROS_DISTRO}', metadata, count=1)


def _writer_class() -> Any:
    """Return rosbags' Writer with the metadata naming :data:`ROS_DISTRO`, not ``rosbags``.

    rosbags writes ``ros_distro: rosbags`` into both ``metadata.yaml`` and the copy of the
    metadata stored in the MCAP file; ``ros2 bag info`` shows it as the bag's distro.
    """
    from rosbags.rosbag2 import Writer

    class JazzyWriter(Writer):
        def close(self) -> None:
            storage = self.storage
            close_storage = storage.close
            storage.close = lambda version, metadata: close_storage(version,
                                                                    _name_distro(metadata))
            super().close()
            self.metapath.write_text(_name_distro(self.metapath.read_text('utf8')), 'utf8')

    return JazzyWriter


def _open_writer(out_dir: str, compression: str) -> Any:
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin
    if compression not in COMPRESSION_CHOICES:
        raise ValueError(
            f'unknown compression {compression!r}; valid: {", ".join(COMPRESSION_CHOICES)}')
    if os.path.exists(out_dir):
        raise BagError(f"output folder '{out_dir}' already exists")
    parent = os.path.dirname(os.path.abspath(out_dir))
    if not os.path.isdir(parent):
        raise BagError(f"parent folder '{parent}' does not exist")
    writer = _writer_class()(out_dir, version=9, storage_plugin=StoragePlugin.MCAP)
    if compression == 'zstd':
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    writer.open()
    return writer


class _BagWriterThread(threading.Thread):
    """Owns the rosbags writer; connections and messages arrive through one queue."""

    _STOP = object()

    def __init__(self, writer: Any, typestore: Any) -> None:
        super().__init__(name='pbf_bag_writer', daemon=True)
        self.writer = writer
        self.typestore = typestore
        self.queue: 'queue.SimpleQueue' = queue.SimpleQueue()
        self.connections: Dict[str, Any] = {}
        self.counts: Dict[str, int] = {}
        self.types: Dict[str, str] = {}
        self.error: Optional[BaseException] = None

    def add_topic(self, topic: str, msgtype: str, offered: Sequence[Any]) -> None:
        self.queue.put(('topic', topic, msgtype, list(offered)))

    def put(self, topic: str, stamp: int, data: bytes) -> None:
        self.queue.put((topic, stamp, data))

    def stop(self) -> None:
        self.queue.put(self._STOP)

    def run(self) -> None:
        get = self.queue.get
        write = self.writer.write
        while True:
            item = get()
            if item is self._STOP:
                return
            if self.error is not None:
                continue
            try:
                if item[0] == 'topic':
                    _, topic, msgtype, offered = item
                    msgdef, rihs01 = self.typestore.generate_msgdef(msgtype, ros_version=2)
                    self.connections[topic] = self.writer.add_connection(
                        topic, msgtype, msgdef=msgdef,
                        rihs01=self.typestore.hash_rihs01(msgtype),
                        offered_qos_profiles=offered)
                    self.counts[topic] = 0
                    self.types[topic] = msgtype
                else:
                    topic, stamp, data = item
                    write(self.connections[topic], stamp, data)
                    self.counts[topic] += 1
            except BaseException as exc:  # keep draining; reported by record()
                self.error = exc


def record(
    topics: Sequence[str],
    out_dir: str,
    stop_event: threading.Event,
    *,
    all_topics: bool = False,
    compression: str = 'zstd',
    context: Any = None,
    domain_id: Optional[int] = None,
    node_name: str = 'rosbag2_recorder',
    include_hidden: bool = False,
    discovery_period: float = 0.1,
    on_subscribed: Optional[Callable[[str, str], None]] = None,
    on_message: Optional[Callable[[str], None]] = None,
    drain_timeout: float = 2.0,
) -> RecordResult:
    """Record topics into a new rosbag2 MCAP bag until ``stop_event`` is set.

    Topics are subscribed as soon as they have a publisher in the graph (checked every
    ``discovery_period``), with the profile :func:`pbf_tools.qos.adapt_to_publishers`
    derives from :data:`pbf_tools.qos.RECORD_QOS` and the publishers' offered QoS.
    The bag is closed (metadata.yaml written) however the function returns.

    Parameters
    ----------
    topics : sequence of str
        Topic names to record (ignored names never appear in the bag).
    out_dir : str
        Bag directory to create; must not exist.
    stop_event : threading.Event
        Set it (from a signal handler or another thread) to stop.
    all_topics : bool
        Record every topic (not hidden ones unless ``include_hidden``).
    compression : str
        ``'zstd'`` (MCAP chunk compression) or ``'none'``.
    context : rclpy.context.Context, optional
        An initialised context to use; by default a private one is created and shut down.
    domain_id : int, optional
        ROS domain of the private context.
    node_name : str
        Recorder node name.
    include_hidden : bool
        With ``all_topics``, include hidden topics.
    discovery_period : float
        Graph polling period in seconds.
    on_subscribed : callable, optional
        Called as ``on_subscribed(topic, msgtype)`` once each topic is subscribed.
    on_message : callable, optional
        Called as ``on_message(topic)`` after each received message (executor thread).
    drain_timeout : float
        After ``stop_event``, keep dispatching messages that already arrived until none
        came for three short spins, at most this many seconds.

    Returns
    -------
    RecordResult
        Per-topic counts.

    Raises
    ------
    BagError
        When the bag cannot be created or written.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.executors import SingleThreadedExecutor

    from .contexts import private_context

    from pbf_tools.ros2cli.common import CliError, get_message_class, hidden

    wanted = [t if t.startswith('/') else '/' + t for t in topics]
    if not wanted and not all_topics:
        raise ValueError('no topics to record: give topic names or all_topics=True')
    writer = _open_writer(out_dir, compression)
    thread = _BagWriterThread(writer, None)
    own_context = context is None
    node = None
    executor = None
    subscriptions = {}
    received = [0]
    try:
        if own_context:
            context = private_context(domain_id)
        node = rclpy.create_node(node_name, context=context, enable_rosout=False,
                                 start_parameter_services=False)
        # Not the EventsExecutor, though it takes a message for ~40 us of CPU against the
        # single-threaded executor's ~300 us: the recorder adds subscriptions while it runs,
        # and with the EventsExecutor a subscription whose publisher had already sent frames
        # lost them (417 of 2,000 in the bag round trip, under load; they stayed unread).
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        thread.start()

        def discover() -> None:
            for name, types in node.get_topic_names_and_types():
                if name in subscriptions or not types:
                    continue
                if not (name in wanted or (all_topics and (include_hidden or not hidden(name)))):
                    continue
                infos = node.get_publishers_info_by_topic(name)
                if not infos:
                    # As rosbag2: subscribe once a publisher exists, with a profile matching
                    # it, so a latched (transient local) topic is recorded from its history.
                    continue
                msgtype = types[0]
                try:
                    cls = get_message_class(msgtype)
                    store = make_typestore([msgtype])
                except (CliError, BagError) as exc:
                    subscriptions[name] = None
                    node.get_logger().warning(f"not recording '{name}': {exc}")
                    continue
                if thread.typestore is None:
                    thread.typestore = store
                else:
                    for t in store.fielddefs:
                        if t not in thread.typestore.fielddefs:
                            thread.typestore.register({t: store.fielddefs[t]})
                offered = [i.qos_profile for i in infos]
                profile = pbf_qos.adapt_to_publishers(pbf_qos.RECORD_QOS, offered)
                thread.add_topic(name, msgtype, [pbf_qos.to_bag_qos(q) for q in offered])
                put = thread.put
                clock = time.time_ns

                if on_message is None:
                    def callback(data: bytes, _topic: str = name) -> None:
                        received[0] += 1
                        put(_topic, clock(), data)
                else:
                    def callback(data: bytes, _topic: str = name) -> None:
                        received[0] += 1
                        put(_topic, clock(), data)
                        on_message(_topic)

                subscriptions[name] = node.create_subscription(
                    cls, name, callback, profile, raw=True)
                if on_subscribed is not None:
                    on_subscribed(name, msgtype)

        next_discovery = 0.0
        while not stop_event.is_set() and context.ok():
            now = time.monotonic()
            if now >= next_discovery:
                discover()
                next_discovery = now + discovery_period
            executor.spin_once(timeout_sec=min(discovery_period, 0.05))
        # Drain what already reached the subscriptions (bounded by drain_timeout).
        deadline = time.monotonic() + drain_timeout
        quiet = 0
        while context.ok() and quiet < 3 and time.monotonic() < deadline:
            before = received[0]
            executor.spin_once(timeout_sec=0.02)
            quiet = quiet + 1 if received[0] == before else 0
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            for sub in subscriptions.values():
                if sub is not None:
                    node.destroy_subscription(sub)
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        if node is not None:
            node.destroy_node()
        if own_context and context is not None:
            context.try_shutdown()
        if thread.is_alive():
            thread.stop()
            thread.join()
        writer.close()
    if thread.error is not None:
        raise BagError(f'writing {out_dir} failed: {thread.error}')
    return RecordResult(path=str(out_dir), counts=dict(thread.counts), types=dict(thread.types))


# --------------------------------------------------------------------------- read


def _open_reader(bag_dir: str) -> Any:
    from rosbags.rosbag2 import Reader
    if not os.path.exists(bag_dir):
        raise BagError(f"bag '{bag_dir}' does not exist")
    if not os.path.isdir(bag_dir):
        raise BagError(f"'{bag_dir}' is not a bag directory")
    try:
        reader = Reader(bag_dir)
        if reader.metadata['storage_identifier'] != 'mcap':
            raise BagError(
                f"bag '{bag_dir}' uses storage '{reader.metadata['storage_identifier']}'; "
                'only mcap is supported')
        reader.open()
    except BagError:
        raise
    except Exception as exc:
        raise BagError(f"cannot open bag '{bag_dir}': {_one_line(exc)}") from None
    return reader


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def check_bag(bag_dir: str) -> None:
    """Read the whole bag in ``bag_dir`` once, to find a truncated or corrupt one.

    Raises
    ------
    BagError
        When the bag is missing, truncated or its message count disagrees with metadata.
    """
    reader = _open_reader(bag_dir)
    try:
        count = 0
        for _ in reader.messages():
            count += 1
    except Exception as exc:
        raise BagError(f"bag '{bag_dir}' is corrupt or truncated: {_one_line(exc)}") from None
    finally:
        reader.close()
    expected = reader.message_count
    if count != expected:
        raise BagError(
            f"bag '{bag_dir}' is truncated: {count} of {expected} messages readable")


def read_messages(
    bag_dir: str, topics: Optional[Sequence[str]] = None,
) -> Iterator[BagMessage]:
    """Yield the messages of a bag in timestamp order.

    Parameters
    ----------
    bag_dir : str
        Bag directory.
    topics : sequence of str, optional
        Only these topics (default: all).

    Yields
    ------
    BagMessage
        Topic, type, timestamp and serialized bytes.

    Raises
    ------
    BagError
        When the bag cannot be read.
    """
    reader = _open_reader(bag_dir)
    try:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        if not conns:
            return
        try:
            for conn, stamp, data in reader.messages(connections=conns):
                yield BagMessage(conn.topic, conn.msgtype, stamp, bytes(data))
        except BagError:
            raise
        except Exception as exc:
            raise BagError(f"bag '{bag_dir}' is corrupt or truncated: {_one_line(exc)}") \
                from None
    finally:
        reader.close()


#: Fields appended to a message type after bags were recorded with it, as the number of
#: sequence fields at its end (``LayerJob.job_data``); a record without them reads as empty.
APPENDED_FIELDS = {'pbf_interfaces/msg/LayerJob': 1}


def current_cdr(msgtype: str, data: bytes) -> bytes:
    """Return a record's CDR bytes in the current definition of ``msgtype``.

    A record of a type in :data:`APPENDED_FIELDS` made before its fields were appended (a
    bag recorded then, such as ``tests/golden``) lacks them, which Fast CDR refuses to read:
    it gets an empty sequence for each (a zero length, aligned to 4 bytes). Any other record
    is returned as it is.
    """
    appended = APPENDED_FIELDS.get(msgtype)
    if not appended:
        return data
    from rclpy.serialization import deserialize_message

    from pbf_tools.ros2cli.common import get_message_class
    try:
        deserialize_message(data, get_message_class(msgtype))
        return data
    except Exception:  # noqa: B902 - rclpy raises RMWError, a bare RuntimeError kind
        pad = (-(len(data) - 4)) % 4      # alignment counts from after the 4-byte header
        return bytes(data) + b'\0' * (pad + 4 * appended)


def deserialize(message: BagMessage) -> Any:
    """Deserialize a :class:`BagMessage` into its rclpy message object.

    Parameters
    ----------
    message : BagMessage
        A message from :func:`read_messages` (of the current definition or, for the types
        of :data:`APPENDED_FIELDS`, an earlier one: :func:`current_cdr`).

    Returns
    -------
    ROS message
        The rclpy message.
    """
    from rclpy.serialization import deserialize_message

    from pbf_tools.ros2cli.common import get_message_class
    return deserialize_message(current_cdr(message.msgtype, message.data),
                               get_message_class(message.msgtype))


@dataclass
class TopicInfo:
    """One topic of a bag (see :func:`bag_info`)."""

    name: str
    msgtype: str
    count: int
    serialization_format: str
    offered_qos: List[Any]


@dataclass
class BagInfo:
    """Summary of a bag (see :func:`bag_info`)."""

    path: str
    files: List[str]
    size: int
    storage: str
    ros_distro: str
    start_ns: int
    end_ns: int
    message_count: int
    compression: str
    topics: List[TopicInfo]

    @property
    def duration(self) -> float:
        """Seconds between the first and the last message."""
        return max(0, self.end_ns - self.start_ns) / 1e9


def bag_info(bag_dir: str) -> BagInfo:
    """Summarise the bag in ``bag_dir`` from its metadata.

    Returns
    -------
    BagInfo
        Files, size, times, per-topic counts and QoS.

    Raises
    ------
    BagError
        When the bag cannot be opened.
    """
    reader = _open_reader(bag_dir)
    try:
        files = [p.name for p in reader.paths]
        size = sum(p.stat().st_size for p in reader.paths)
        topics = [
            TopicInfo(c.topic, c.msgtype, c.msgcount, c.ext.serialization_format,
                      list(c.ext.offered_qos_profiles))
            for c in reader.connections]
        count = reader.message_count
        start = reader.start_time if count else 0
        end = reader.end_time if count else 0
        compression = 'zstd (chunks)' if _mcap_compressed(reader.paths) else 'none'
        return BagInfo(
            path=str(bag_dir), files=files, size=size, storage='mcap',
            ros_distro=str(reader.ros_distro or ''), start_ns=start, end_ns=end,
            message_count=count, compression=compression, topics=topics)
    finally:
        reader.close()


def _mcap_compressed(paths: Sequence[Path]) -> bool:
    try:
        from mcap.reader import make_reader
        with open(paths[0], 'rb') as f:
            summary = make_reader(f).get_summary()
        return bool(summary and any(
            ci.compression for ci in summary.chunk_indexes))
    except Exception:
        return False


def format_info(info: BagInfo) -> str:
    """Format :class:`BagInfo` the way ``ros2 bag info`` prints it.

    Parameters
    ----------
    info : BagInfo
        From :func:`bag_info`.

    Returns
    -------
    str
        The text (no trailing newline).
    """
    def stamp(ns: int) -> str:
        t = datetime.datetime.fromtimestamp(ns / 1e9)
        return f'{t.strftime("%b %e %Y %H:%M:%S")}.{t.microsecond // 1000:03d} ({ns / 1e9:.9f})'

    def size(n: float) -> str:
        for unit in ('B', 'KiB', 'MiB', 'GiB'):
            if n < 1024 or unit == 'GiB':
                return f'{n:.1f} {unit}' if unit != 'B' else f'{int(n)} B'
            n /= 1024
        return str(n)

    lines = [
        f'Files:             {info.files[0] if info.files else ""}',
        *[f'                   {f}' for f in info.files[1:]],
        f'Bag size:          {size(info.size)}',
        f'Storage id:        {info.storage}',
        f'ROS Distro:        {info.ros_distro}',
        f'Compression:       {info.compression}',
        f'Duration:          {info.duration:.9f}s',
    ]
    if info.message_count:
        lines += [f'Start:             {stamp(info.start_ns)}',
                  f'End:               {stamp(info.end_ns)}']
    lines.append(f'Messages:          {info.message_count}')
    prefix = 'Topic information: '
    if not info.topics:
        lines.append(prefix)
    for i, t in enumerate(info.topics):
        lines.append(
            f'{prefix if i == 0 else " " * len(prefix)}Topic: {t.name} | Type: {t.msgtype} | '
            f'Count: {t.count} | Serialization Format: {t.serialization_format}')
    lines += ['Service:           0', 'Service information: ']
    return '\n'.join(lines)


# --------------------------------------------------------------------------- play


def play(
    bag_dir: str,
    *,
    rate: float = 1.0,
    topics: Optional[Sequence[str]] = None,
    stop_event: Optional[threading.Event] = None,
    wait_for_subscribers: float = 0.0,
    min_subscribers: int = 1,
    ack_timeout: float = 5.0,
    linger: float = 0.0,
    context: Any = None,
    domain_id: Optional[int] = None,
    node_name: str = 'rosbag2_player',
    check: bool = True,
    on_ready: Optional[Callable[[], None]] = None,
) -> PlayResult:
    """Publish a bag's messages in recorded order at recorded timing scaled by ``rate``.

    Each topic is published with the QoS recorded in the bag
    (:func:`pbf_tools.qos.play_profile`), so streams are RELIABLE + KEEP_ALL and latched
    topics TRANSIENT_LOCAL (a late subscriber still gets the last message while the player
    is alive, see ``linger``).

    Parameters
    ----------
    bag_dir : str
        Bag directory.
    rate : float
        Time scale (2.0 plays twice as fast); 0 publishes as fast as possible.
    topics : sequence of str, optional
        Only these topics (default: all).
    stop_event : threading.Event, optional
        Set it to stop early.
    wait_for_subscribers : float
        Wait up to this many seconds until every played topic has ``min_subscribers``
        matched subscriptions before the first message (0: do not wait).
    min_subscribers : int
        See ``wait_for_subscribers``.
    ack_timeout : float
        After the last message, wait up to this long for reliable subscribers to
        acknowledge everything.
    linger : float
        Keep the publishers alive this many seconds after playback (for late subscribers
        to transient-local topics).
    context : rclpy.context.Context, optional
        An initialised context; by default a private one is created and shut down.
    domain_id : int, optional
        ROS domain of the private context.
    node_name : str
        Player node name.
    check : bool
        Read the whole bag once first and fail on truncation (:func:`check_bag`).
    on_ready : callable, optional
        Called once the publishers exist and the subscriber wait is over.

    Returns
    -------
    PlayResult
        Per-topic counts and timing.

    Raises
    ------
    BagError
        When the bag is missing, truncated or holds a type this environment cannot import.
    ValueError
        On a negative rate.
    """
    import rclpy
    from rclpy.duration import Duration
    from rclpy.executors import ExternalShutdownException
    from rclpy.qos import ReliabilityPolicy

    from .contexts import private_context

    from pbf_tools.ros2cli.common import CliError, get_message_class

    if rate < 0:
        raise ValueError(f'rate must be >= 0, got {rate}')
    stop_event = stop_event or threading.Event()
    if check:
        check_bag(bag_dir)
    reader = _open_reader(bag_dir)
    result = PlayResult()
    own_context = context is None
    node = None
    try:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        classes: Dict[str, Tuple[Any, Any]] = {}
        for c in conns:
            if c.topic in classes:
                continue
            try:
                classes[c.topic] = (get_message_class(c.msgtype),
                                    pbf_qos.play_profile(c.ext.offered_qos_profiles))
            except CliError as exc:
                raise BagError(f"cannot play '{c.topic}': {exc}") from None
        if own_context:
            context = private_context(domain_id)
        node = rclpy.create_node(node_name, context=context, enable_rosout=False,
                                 start_parameter_services=False)
        pubs = {topic: node.create_publisher(cls, topic, profile)
                for topic, (cls, profile) in classes.items()}
        result.counts = dict.fromkeys(pubs, 0)
        if wait_for_subscribers > 0 and pubs:
            deadline = time.monotonic() + wait_for_subscribers
            while time.monotonic() < deadline and not stop_event.is_set():
                if all(p.get_subscription_count() >= min_subscribers for p in pubs.values()):
                    break
                time.sleep(0.01)
            result.waited_for = [t for t, p in pubs.items()
                                 if p.get_subscription_count() < min_subscribers]
        if on_ready is not None:
            on_ready()
        first_stamp = None
        start = time.perf_counter()
        last = start
        sleep = time.sleep
        clock = time.perf_counter
        try:
            for conn, stamp, data in reader.messages(connections=conns):
                if stop_event.is_set() or not context.ok():
                    result.stopped = True
                    break
                if first_stamp is None:
                    first_stamp = stamp
                    start = clock()
                elif rate > 0:
                    delay = start + (stamp - first_stamp) / 1e9 / rate - clock()
                    if delay > 0:
                        sleep(delay)
                pubs[conn.topic].publish(current_cdr(conn.msgtype, bytes(data)))
                result.counts[conn.topic] += 1
                last = clock()
        except (KeyboardInterrupt, ExternalShutdownException):
            result.stopped = True
        except Exception as exc:
            raise BagError(f"bag '{bag_dir}' is corrupt or truncated: {_one_line(exc)}") \
                from None
        result.duration = max(0.0, last - start)
        for topic, pub in pubs.items():
            if classes[topic][1].reliability == ReliabilityPolicy.RELIABLE and context.ok():
                pub.wait_for_all_acked(Duration(seconds=ack_timeout))
        if linger > 0:
            stop_event.wait(linger)
    except (KeyboardInterrupt, ExternalShutdownException):
        result.stopped = True
    finally:
        reader.close()
        if node is not None:
            node.destroy_node()
        if own_context and context is not None:
            context.try_shutdown()
    return result
