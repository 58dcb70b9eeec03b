# SPDX-License-Identifier: Apache-2.0
"""The QoS profiles of the pbf_tools package, named once here and nowhere else.

The stream and latched profiles follow DESIGN.md section 5: ``/pbf/melt_pool`` is
RELIABLE + KEEP_ALL (KEEP_LAST drops frames once a subscriber lags, whatever the depth);
job, layer-done, voxel-map and power-table topics are RELIABLE + TRANSIENT_LOCAL, depth 1.
The viewer topics follow REP 2003 (sensor data and map QoS): an image stream is offered
RELIABLE + KEEP_LAST (the system default, so reliable and best-effort subscribers both
match) and read best effort (sensor data); a map image is latched like its map; /diagnostics
is RELIABLE + KEEP_LAST, volatile, as diagnostic_updater publishes it.
The helpers build the profiles the tools need at run time (from command-line flags, from
the publishers found in the graph, from the profiles stored in a bag) out of these names.
"""

import threading
import time
from typing import Iterable, List, Optional

from rclpy.duration import Duration
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
)

#: Frame streams (``/pbf/melt_pool``): lossless between processes.
STREAM_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_ALL,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE)

#: Latched per-layer topics (``/pbf/job``, ``/pbf/layer_done``, ``/pbf/voxel_map``, ...).
LATCHED_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL)

#: Image streams (``/pbf/melt_pool/image_raw``, ``camera_info``, the live voxel map): REP
#: 2003's driver profile, the system default made explicit (keep last 10, reliable, volatile).
IMAGE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                       reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)

#: Subscriptions to image streams: REP 2003's consumer profile (``qos_profile_sensor_data``:
#: best effort, keep last 5), so a slow viewer never holds the publisher back.
IMAGE_SUB_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5,
                           reliability=ReliabilityPolicy.BEST_EFFORT,
                           durability=DurabilityPolicy.VOLATILE)

#: ``/diagnostics`` (diagnostic_msgs/DiagnosticArray, ~1 Hz from every node): the system
#: default too, as diagnostic_updater publishes it.
DIAGNOSTICS_QOS = IMAGE_QOS

#: Longest wait [s] of :func:`publish_acked` for every matched reader to acknowledge.
ACK_TIMEOUT = 5.0

#: Longest single wait [s] of :func:`publish_acked` when a stop can interrupt it.
ACK_SLICE = 0.05


def publish_acked(publisher, msg, logger=None, timeout: float = ACK_TIMEOUT,
                  stop: Optional[threading.Event] = None) -> bool:
    """Publish ``msg`` and wait (bounded) until every matched reliable reader has it.

    A writer of the latched per-layer topics keeps one sample (:data:`LATCHED_QOS`): the
    next layer's message replaces it. A reader that lost the first one in transport is sent
    it again only at the writer's next heartbeat (Fast DDS: every 3 s), and by then it may
    be gone, so that reader never gets it: a CI demo's bag once lacked layer 2's LayerDone
    this way. Waiting for the acknowledgements before going on closes that window; it takes
    well under a millisecond when nothing was lost. On a frame stream (keep all) it makes
    sure the frames are in before the layer's end is announced.

    Parameters
    ----------
    publisher : rclpy.publisher.Publisher
        A reliable publisher.
    msg : object
        The message (or serialized bytes); None only waits.
    logger : optional
        Gets a warning when some reader has not acknowledged within ``timeout``.
    timeout : float
        Longest wait [s].
    stop : threading.Event, optional
        Ends the wait early once set (a node stopping): the wait is then made in slices of
        :data:`ACK_SLICE` s, and a stop returns False without a warning.

    Returns
    -------
    bool
        True when every matched reader acknowledged in time.
    """
    if msg is not None:
        publisher.publish(msg)
    if stop is None:
        acked = publisher.wait_for_all_acked(Duration(seconds=timeout))
    else:
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            acked = publisher.wait_for_all_acked(
                Duration(seconds=max(0.0, min(ACK_SLICE, left))))
            if acked or stop.is_set():
                return bool(acked)
            if left <= ACK_SLICE:
                break
    if not acked and logger is not None:
        logger.warning(f'{publisher.topic_name}: a subscriber has not acknowledged within '
                       f'{timeout:g} s')
    return bool(acked)


#: Subscriptions to the latched per-layer topics: a few samples deep, so that two layers
#: arriving back to back (a bag replay) are both delivered.
LATCHED_SUB_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)

#: ``ros2 topic echo`` / ``hz`` base profile (ros2cli's ``sensor_data`` default, depth 5,
#: as the image readers'); reliability and durability are then adapted to the publishers.
ECHO_QOS = IMAGE_SUB_QOS

#: ``ros2 bag record`` base profile: KEEP_ALL so a lagging recorder loses nothing;
#: reliability and durability are adapted to the publishers found.
RECORD_QOS = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)

#: ``ros2 bag play`` fallback when a bag stores no offered QoS for a topic.
PLAY_DEFAULT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                              reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.VOLATILE)

RELIABILITY_CHOICES = ('reliable', 'best_effort', 'system_default')
DURABILITY_CHOICES = ('transient_local', 'volatile', 'system_default')
HISTORY_CHOICES = ('keep_last', 'keep_all', 'system_default')


def _copy(base: QoSProfile) -> QoSProfile:
    return QoSProfile(
        history=base.history, depth=base.depth, reliability=base.reliability,
        durability=base.durability, lifespan=base.lifespan, deadline=base.deadline,
        liveliness=base.liveliness,
        liveliness_lease_duration=base.liveliness_lease_duration,
        avoid_ros_namespace_conventions=base.avoid_ros_namespace_conventions)


def adapt_to_publishers(base: QoSProfile, offered: Iterable[QoSProfile]) -> QoSProfile:
    """Adapt reliability and durability of ``base`` to the offered publisher profiles.

    As ros2cli and rosbag2 do: RELIABLE when every publisher offers RELIABLE (else
    BEST_EFFORT), TRANSIENT_LOCAL when every publisher offers TRANSIENT_LOCAL (else VOLATILE).

    Parameters
    ----------
    base : QoSProfile
        The profile whose history and depth are kept.
    offered : iterable of QoSProfile
        The publishers' profiles; empty leaves ``base`` unchanged.

    Returns
    -------
    QoSProfile
        A new profile.
    """
    offered = list(offered)
    profile = _copy(base)
    if not offered:
        return profile
    if all(q.reliability == ReliabilityPolicy.RELIABLE for q in offered):
        profile.reliability = ReliabilityPolicy.RELIABLE
    else:
        profile.reliability = ReliabilityPolicy.BEST_EFFORT
    if all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offered):
        profile.durability = DurabilityPolicy.TRANSIENT_LOCAL
        if profile.history == HistoryPolicy.KEEP_LAST:
            profile.depth = max([profile.depth] + [q.depth for q in offered])
    else:
        profile.durability = DurabilityPolicy.VOLATILE
    return profile


def profile_from_args(
    base: QoSProfile,
    offered: Iterable[QoSProfile] = (),
    *,
    reliability: Optional[str] = None,
    durability: Optional[str] = None,
    history: Optional[str] = None,
    depth: Optional[int] = None,
) -> QoSProfile:
    """Build a subscription profile from ros2cli-style ``--qos-*`` flags.

    Parameters
    ----------
    base : QoSProfile
        Starting profile (e.g. :data:`ECHO_QOS`).
    offered : iterable of QoSProfile
        Publisher profiles used for what the flags leave unset.
    reliability, durability, history : str, optional
        One of :data:`RELIABILITY_CHOICES`, :data:`DURABILITY_CHOICES`,
        :data:`HISTORY_CHOICES`.
    depth : int, optional
        History depth (KEEP_LAST).

    Returns
    -------
    QoSProfile
        The profile.

    Raises
    ------
    ValueError
        On an unknown option string or a negative depth.
    """
    profile = adapt_to_publishers(base, offered)
    if reliability is not None:
        if reliability not in RELIABILITY_CHOICES:
            raise ValueError(
                f'unknown reliability {reliability!r}; valid: {", ".join(RELIABILITY_CHOICES)}')
        profile.reliability = ReliabilityPolicy[reliability.upper()]
    if durability is not None:
        if durability not in DURABILITY_CHOICES:
            raise ValueError(
                f'unknown durability {durability!r}; valid: {", ".join(DURABILITY_CHOICES)}')
        profile.durability = DurabilityPolicy[durability.upper()]
    if history is not None:
        if history not in HISTORY_CHOICES:
            raise ValueError(
                f'unknown history {history!r}; valid: {", ".join(HISTORY_CHOICES)}')
        profile.history = HistoryPolicy[history.upper()]
    if depth is not None:
        if depth < 0:
            raise ValueError(f'depth must be >= 0, got {depth}')
        profile.depth = depth
    return profile


def _policy_name(policy) -> str:
    return policy.name.lower()


def describe(profile: QoSProfile) -> List[str]:
    """Return the lines ``ros2 topic info -v`` prints for a profile.

    Parameters
    ----------
    profile : QoSProfile
        The endpoint's profile.

    Returns
    -------
    list of str
        Human-readable lines.
    """
    def dur(d: Duration) -> str:
        ns = d.nanoseconds
        return 'Infinite' if ns == 0 or ns >= 0x7FFFFFFFFFFFFFFF else f'{ns} nanoseconds'
    return [
        f'  Reliability: {profile.reliability.name}',
        f'  History (Depth): {profile.history.name} ({profile.depth})',
        f'  Durability: {profile.durability.name}',
        f'  Lifespan: {dur(profile.lifespan)}',
        f'  Deadline: {dur(profile.deadline)}',
        f'  Liveliness: {profile.liveliness.name}',
        f'  Liveliness lease duration: {dur(profile.liveliness_lease_duration)}',
    ]


def _to_bag_time(d: Duration):
    from rosbags.interfaces import QosTime
    ns = d.nanoseconds
    if ns >= 0x7FFFFFFFFFFFFFFF:
        return QosTime(sec=9223372036, nsec=854775807)
    return QosTime(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _from_bag_time(t) -> Duration:
    if t.sec >= 0x7FFFFFFF or (t.sec == 0 and t.nsec == 0):
        return Duration()
    return Duration(seconds=t.sec, nanoseconds=t.nsec)


def to_bag_qos(profile: QoSProfile):
    """Convert an rclpy profile to a ``rosbags.interfaces.Qos`` for bag metadata.

    Parameters
    ----------
    profile : QoSProfile
        Offered profile of a publisher.

    Returns
    -------
    rosbags.interfaces.Qos
        The same profile in rosbags' representation.
    """
    from rosbags.interfaces import (
        Qos, QosDurability, QosHistory, QosLiveliness, QosReliability)
    return Qos(
        history=QosHistory[profile.history.name],
        depth=int(profile.depth),
        reliability=QosReliability[profile.reliability.name],
        durability=QosDurability[profile.durability.name],
        deadline=_to_bag_time(profile.deadline),
        lifespan=_to_bag_time(profile.lifespan),
        liveliness=QosLiveliness[profile.liveliness.name],
        liveliness_lease_duration=_to_bag_time(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions))


def play_profile(stored: Iterable) -> QoSProfile:
    """Return the publisher profile ``ros2 bag play`` uses for a topic.

    Parameters
    ----------
    stored : iterable of rosbags.interfaces.Qos
        The offered profiles stored in the bag for the topic.

    Returns
    -------
    QoSProfile
        :data:`PLAY_DEFAULT_QOS` when nothing is stored, else the recorded profile
        (RELIABLE / TRANSIENT_LOCAL only when every recorded publisher offered it, the
        largest depth, KEEP_ALL when any publisher kept all).
    """
    stored = list(stored)
    if not stored:
        return _copy(PLAY_DEFAULT_QOS)
    known = [q for q in stored if q.history.name in ('KEEP_LAST', 'KEEP_ALL')]
    profile = _copy(PLAY_DEFAULT_QOS)
    if any(q.history.name == 'KEEP_ALL' for q in known):
        profile.history = HistoryPolicy.KEEP_ALL
    elif known:
        profile.history = HistoryPolicy.KEEP_LAST
        profile.depth = max(max(q.depth for q in known), 1)
    if all(q.reliability.name == 'RELIABLE' for q in stored):
        profile.reliability = ReliabilityPolicy.RELIABLE
    else:
        profile.reliability = ReliabilityPolicy.BEST_EFFORT
    if all(q.durability.name == 'TRANSIENT_LOCAL' for q in stored):
        profile.durability = DurabilityPolicy.TRANSIENT_LOCAL
    else:
        profile.durability = DurabilityPolicy.VOLATILE
    first = stored[0]
    if first.liveliness.name in LivelinessPolicy.__members__:
        profile.liveliness = LivelinessPolicy[first.liveliness.name]
    profile.deadline = _from_bag_time(first.deadline)
    profile.lifespan = _from_bag_time(first.lifespan)
    profile.liveliness_lease_duration = _from_bag_time(first.liveliness_lease_duration)
    return profile
