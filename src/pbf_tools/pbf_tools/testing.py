# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Test support for the node packages: a recording logger and an in-process ROS harness.

Every node test runs its nodes in a private rclpy Context on a ROS domain of its own
(flock'ed by :func:`pbf_tools.procs.allocate_domain`, see :func:`private_domain`), spun by one
SingleThreadedExecutor together with a peer node that feeds and watches them
(:class:`RosHarness`); every wait is a bounded ``spin_once`` loop
(:meth:`RosHarness.spin_until`). :func:`record_log` replaces a node's logger by a
:class:`LogRecorder`, so that a test can check what the node logged. A node under test can
also run as a process of its own, started with ``ros2 run`` (:class:`NodeProcess`).
"""

from contextlib import contextmanager
import os
import re
import signal
import subprocess
import sys
import threading
import time
from typing import Any, Callable, Iterator, List, Optional, Tuple

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter

from .contexts import private_context
from .procs import allocate_domain, DomainLock
from .ros2cli.testing import ros2_cmd, ros2_env


class LogRecorder:
    """Stands in for a node's logger: records (level, message) and echoes it to stderr.

    (Not forwarded: rclpy keys a logging call's severity and filters by its call site.)

    Parameters
    ----------
    logger : rclpy.impl.rcutils_logger.RcutilsLogger
        The node's own logger (only its name is used).

    Attributes
    ----------
    name : str
        The logger's name, echoed with every line.
    lines : list of (str, str)
        Every (level, message) logged, in order; level is ``'debug'``, ``'info'``,
        ``'warning'``, ``'error'`` or ``'fatal'``.
    """

    def __init__(self, logger: Any) -> None:
        self.name = logger.name
        self.lines: List[Tuple[str, str]] = []

    def _log(self, level: str, message: Any, **kwargs: Any) -> bool:
        self.lines.append((level, str(message)))
        print(f'[{level.upper()}] [{self.name}]: {message}', file=sys.stderr)
        return True

    def debug(self, message: Any, **kwargs: Any) -> bool:
        """Record ``message`` at level debug."""
        return self._log('debug', message, **kwargs)

    def info(self, message: Any, **kwargs: Any) -> bool:
        """Record ``message`` at level info."""
        return self._log('info', message, **kwargs)

    def warning(self, message: Any, **kwargs: Any) -> bool:
        """Record ``message`` at level warning."""
        return self._log('warning', message, **kwargs)

    warn = warning

    def error(self, message: Any, **kwargs: Any) -> bool:
        """Record ``message`` at level error."""
        return self._log('error', message, **kwargs)

    def fatal(self, message: Any, **kwargs: Any) -> bool:
        """Record ``message`` at level fatal."""
        return self._log('fatal', message, **kwargs)

    def find(self, level: str, text: str) -> List[str]:
        """Return the recorded messages of ``level`` that contain ``text``."""
        return [m for lv, m in self.lines if lv == level and text in m]

    def errors(self) -> List[str]:
        """Return the recorded error messages (levels error and fatal)."""
        return [m for lv, m in self.lines if lv in ('error', 'fatal')]


def record_log(node: Node) -> LogRecorder:
    """Replace ``node.get_logger`` by a :class:`LogRecorder` of its logger; return that.

    Parameters
    ----------
    node : rclpy.node.Node
        The node whose log lines are to be recorded.

    Returns
    -------
    LogRecorder
        What ``node.get_logger()`` returns from now on.
    """
    log = LogRecorder(node.get_logger())
    node.get_logger = lambda: log
    return log


@contextmanager
def private_domain(monkeypatch: Any) -> Iterator[DomainLock]:
    """Hold a ROS domain id no other run on this machine holds, discovery on localhost only.

    Parameters
    ----------
    monkeypatch : pytest.MonkeyPatch
        Sets ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` for the test (anything with
        pytest's ``setenv`` will do).

    Yields
    ------
    pbf_tools.procs.DomainLock
        The held domain (its ``domain_id``); released on exit.
    """
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    lock = allocate_domain()
    try:
        yield lock
    finally:
        lock.release()


class RosHarness:
    """A private context on ``domain_id``, an executor, and a peer node spun by it.

    Subclasses add the peer's publishers and subscriptions and the nodes under test
    (:meth:`add`, :meth:`node`); :meth:`close` destroys every added node.

    Parameters
    ----------
    domain_id : int
        ROS domain of the context (see :func:`private_domain`).
    peer_name : str
        Name of the peer node.
    spin_timeout : float, optional
        Default bound of :meth:`spin_until` in seconds.
    spin_period : float, optional
        ``timeout_sec`` of each ``spin_once`` of :meth:`spin_until`.

    Attributes
    ----------
    context : rclpy.context.Context
        The private context (no signal handlers).
    executor : rclpy.executors.SingleThreadedExecutor
        Spins the peer and every added node.
    nodes : list of rclpy.node.Node
        The added nodes, the peer first.
    peer : rclpy.node.Node
        The test's own node.
    """

    close_reversed = False
    """Destroy the nodes last-added first (else in the order they were added)."""

    def __init__(self, domain_id: int, peer_name: str, *, spin_timeout: float = 20.0,
                 spin_period: float = 0.05) -> None:
        self.domain_id = domain_id
        self.spin_timeout = spin_timeout
        self.spin_period = spin_period
        self.context = private_context(domain_id)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.nodes: List[Node] = []
        self.peer = self.add(rclpy.create_node(peer_name, context=self.context))

    def add(self, node: Node) -> Node:
        """Spin ``node`` in this harness (and destroy it on :meth:`close`); return it."""
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def node(self, cls: Callable[..., Node], **params: Any) -> Node:
        """Build ``cls`` in this context with ``params`` as overrides and spin it here."""
        return self.add(cls(context=self.context, parameter_overrides=[
            Parameter(k, value=v) for k, v in params.items()]))

    def spin_until(self, cond: Callable[[], bool], timeout: Optional[float] = None) -> bool:
        """Spin until ``cond()`` holds; False after ``timeout`` s (default ``spin_timeout``)."""
        deadline = time.monotonic() + (self.spin_timeout if timeout is None else timeout)
        while not cond():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=self.spin_period)
        return True

    def close(self) -> None:
        """Shut the executor down, destroy every added node and shut the context down."""
        self.executor.shutdown(timeout_sec=1.0)
        for node in (reversed(self.nodes) if self.close_reversed else self.nodes):
            node.destroy_node()
        self.context.try_shutdown()


class NodeProcess:
    """A node started as a user does (the workspace's ``ros2 run``), its output collected.

    The process runs in a session of its own with stdout and stderr merged into one pipe,
    read by a thread into :attr:`lines`, so that a test can wait for a log line as
    evidence of where the node is (:meth:`wait_for`) and then signal it (:meth:`stop`).

    Parameters
    ----------
    package, executable : str
        What ``ros2 run`` starts.
    params : dict
        ROS parameters (``-p name:=value``, the value as YAML).
    domain_id : int
        ROS_DOMAIN_ID of the process.
    env : dict, optional
        Extra environment variables.

    Attributes
    ----------
    lines : list of str
        The output lines so far.
    """

    def __init__(self, package: str, executable: str, params: dict, domain_id: int,
                 env: Optional[dict] = None) -> None:
        args = ['--ros-args']
        for key, value in params.items():
            text = ('true' if value else 'false') if isinstance(value, bool) else str(value)
            args += ['-p', f'{key}:={text}']
        full_env = ros2_env(domain_id)
        full_env.update(env or {})
        self.lines: List[str] = []
        self._cond = threading.Condition()
        self.popen = subprocess.Popen(
            ros2_cmd('run', package, executable, *args), env=full_env,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            text=True, start_new_session=True)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.popen.stdout:
            with self._cond:
                self.lines.append(line.rstrip('\n'))
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    @property
    def output(self) -> str:
        """Return the output so far."""
        with self._cond:
            return '\n'.join(self.lines)

    def wait_for(self, pattern: str, timeout: float) -> Optional[str]:
        """Return the first output line matching the regular expression (None on timeout)."""
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for line in self.lines:
                    if regex.search(line):
                        return line
                left = deadline - time.monotonic()
                if left <= 0 or (self.popen.poll() is not None and not self._reader.is_alive()):
                    return None
                self._cond.wait(min(left, 0.1))

    def stop(self, *signals: int, timeout: float = 10.0) -> Tuple[Optional[int], float]:
        """Send ``signals`` in turn, wait for the exit; return (exit code, seconds taken).

        The time runs from the first signal to the exit; the exit code is None when the
        process outlived ``timeout`` (it is then killed).
        """
        t0 = time.monotonic()
        for sig in signals:
            try:
                os.kill(self.popen.pid, sig)
            except ProcessLookupError:
                break
        try:
            code = self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            code = None
        seconds = time.monotonic() - t0
        self.close()
        return code, seconds

    def close(self) -> None:
        """Kill the process (and its session) if it still runs; collect its output."""
        if self.popen.poll() is None:
            try:
                os.killpg(self.popen.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.popen.wait(10.0)
        self._reader.join(10.0)
