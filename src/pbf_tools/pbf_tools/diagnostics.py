# SPDX-License-Identifier: Apache-2.0
"""A node's health on ``/diagnostics``, following diagnostic_updater's conventions.

There is no ``diagnostic_updater`` wheel for this workspace, so this is the part of it the
nodes use. A node registers *tasks* (a name and a function that fills a :class:`Status`)
with an :class:`Updater`; a timer of the node publishes one
``diagnostic_msgs/DiagnosticArray`` with every task's status about once a second
(``diagnostic_period``), and :meth:`Updater.force_update` publishes at once (a layer's end,
a lost camera). As in diagnostic_updater, a status is named ``"<node>: <task>"``, carries
the node's ``hardware_id``, its level is the worst one given to :meth:`Status.summary` /
:meth:`Status.merge_summary`, and its values are key/value strings.

A task function runs on the thread that publishes (the executor's timer, or whoever forces
an update): it only reads the counters the node keeps, never waits. An exception in one is
reported as that task's ERROR, not raised.
"""

import threading
from typing import Any, Callable, List, Tuple

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from .params import Param
from .qos import DIAGNOSTICS_QOS

OK = DiagnosticStatus.OK
WARN = DiagnosticStatus.WARN
ERROR = DiagnosticStatus.ERROR
STALE = DiagnosticStatus.STALE

TOPIC = '/diagnostics'

PERIOD_PARAM = Param('diagnostic_period', 1.0, 'seconds between two /diagnostics messages of '
                     'this node (0 = none)', 0.0, 3600.0, read_only=True)
"""The parameter every node declares for its :class:`Updater`."""

LEVEL_NAMES = {OK: 'OK', WARN: 'WARN', ERROR: 'ERROR', STALE: 'STALE'}


def _rank(level: bytes) -> int:
    return level[0] if isinstance(level, (bytes, bytearray)) else int(level)


def _text(value: Any) -> str:
    if isinstance(value, float):
        return f'{value:.6g}'
    return str(value)


class Status:
    """The status a task fills in (diagnostic_updater's ``DiagnosticStatusWrapper``).

    Attributes
    ----------
    level : bytes
        :data:`OK`, :data:`WARN`, :data:`ERROR` or :data:`STALE`.
    message : str
        One line: what is wrong and what to do, or that all is well.
    values : list of (str, str)
        Key/value pairs, in the order added.
    """

    def __init__(self) -> None:
        self.level = OK
        self.message = ''
        self.values: List[Tuple[str, str]] = []

    def summary(self, level: bytes, message: str) -> None:
        """Set the level and message."""
        self.level, self.message = level, message

    def merge_summary(self, level: bytes, message: str) -> None:
        """Raise the level to ``level`` if it is worse; join the messages with '; '."""
        if _rank(level) > _rank(self.level):
            self.level = level
        if message:
            self.message = f'{self.message}; {message}' if self.message else message

    def add(self, key: str, value: Any) -> None:
        """Add a key/value pair (floats as 6 significant digits)."""
        self.values.append((key, _text(value)))

    def to_msg(self, name: str, hardware_id: str) -> DiagnosticStatus:
        """Return the ``DiagnosticStatus`` of this status."""
        return DiagnosticStatus(
            level=self.level, name=name, message=self.message, hardware_id=hardware_id,
            values=[KeyValue(key=k, value=v) for k, v in self.values])


class Updater:
    """Publishes the node's task statuses on ``/diagnostics`` (diagnostic_updater's Updater).

    Parameters
    ----------
    node : rclpy.node.Node
        The node; its name prefixes every status name.
    hardware_id : str
        What the node runs on or drives (a camera's serial number, ``'simulated plant'``).
    period : float
        Seconds between two messages; 0: none (no publisher, no timer).
    """

    def __init__(self, node: Any, hardware_id: str, period: float = 1.0) -> None:
        self.node = node
        self.hardware_id = hardware_id
        self.tasks: List[Tuple[str, Callable[[Status], None]]] = []
        self._lock = threading.Lock()
        self.pub = None
        if period > 0:
            self.pub = node.create_publisher(DiagnosticArray, TOPIC, DIAGNOSTICS_QOS)
            self.timer = node.create_timer(period, self.update)

    def add(self, task: str, fn: Callable[[Status], None]) -> None:
        """Register ``fn(status)`` under the name ``"<node>: <task>"``."""
        self.tasks.append((task, fn))

    def statuses(self) -> List[DiagnosticStatus]:
        """Return every task's status, now."""
        out = []
        prefix = self.node.get_name()
        for task, fn in self.tasks:
            stat = Status()
            try:
                fn(stat)
            except Exception as exc:  # noqa: B902 - a broken task is reported, not raised
                stat = Status()
                stat.summary(ERROR, f'diagnostic task failed: {type(exc).__name__}: {exc}')
            out.append(stat.to_msg(f'{prefix}: {task}', self.hardware_id))
        return out

    def update(self) -> None:
        """Publish one DiagnosticArray of every task (the timer's callback)."""
        if self.pub is None:
            return
        with self._lock:
            msg = DiagnosticArray(status=self.statuses())
            msg.header.stamp = self.node.get_clock().now().to_msg()
            self.pub.publish(msg)

    force_update = update
    """Publish now, from any thread (after a layer's end, on a lost camera)."""
