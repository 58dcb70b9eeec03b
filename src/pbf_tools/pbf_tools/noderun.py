"""The ``main()`` of every node of the workspace: spin, and stop cleanly on any stop request.

SIGINT, SIGTERM and SIGHUP all stop a node the same way, at any moment: the signal only
records the request (rclpy's own handlers are not installed: its SIGTERM handler shuts the
context down under a callback that is still publishing), the spin loop sees it within
:data:`SPIN_PERIOD`, and then, in this order, the node's long work stops at its next safe
point (``stop_work()``, bounded), one log line says what was left unfinished, the node is
destroyed and the process exits with status 0. A second signal during that changes
nothing. A node also stops so when the process named by ``PBF_SUPERVISOR_PID`` is gone.

A node class may define ``stop_work() -> Optional[str]``: stop its long work
(:class:`pbf_tools.worker.Worker`) and return what the stop leaves undone, as
``'layer 7 unfinished: 412 of 1255 frames sent'``, or where the build stands
(``'layer 7: its job is published, its LayerDone not yet in'``); None: nothing. The line
is ``stopped (SIGTERM): <that>``.

A node that must not go on (a job file it cannot write on a full disk) raises
:class:`FatalError` from a callback, or calls :func:`stop_fatal` (from a callback of the
events executor, which logs a traceback of what a callback raises): its one-line message is
logged as an error, the node stops as above and the process exits with :data:`FATAL_EXIT`.
"""

import os
import signal
import sys
import time
from typing import Callable, List, Optional

import rclpy
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from .orphans import SUPERVISOR_ENV, supervisor_gone

SUPERVISOR_CHECK_PERIOD = 1.0
"""Seconds between two checks that the supervising run (``pbf demo``) still exists."""

SPIN_PERIOD = 0.1
"""Longest single wait of the spin loop [s]: how late a stop request is seen at most."""

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
"""Signals that stop a node cleanly."""

FATAL_EXIT = 3
"""Exit code of a node stopped by a :class:`FatalError`."""


class FatalError(RuntimeError):
    """A condition under which a node must stop (its message is one line for the user)."""


def stop_fatal(node: Node, message: str) -> None:
    """Have :func:`run_node` stop ``node`` as for a :class:`FatalError` of ``message``."""
    node.fatal_error = message


class StopRequest:
    """Records the stop signals of this process (installed for :data:`STOP_SIGNALS`).

    The handler only appends to a list: it runs between two bytecodes of the main thread,
    wherever that is, so it must neither raise nor take a lock.

    Attributes
    ----------
    signals : list of int
        The signals received, in order.
    """

    def __init__(self) -> None:
        self.signals: List[int] = []

    def install(self) -> None:
        """Install the handler for every stop signal (kept until the process exits)."""
        for sig in STOP_SIGNALS:
            signal.signal(sig, self._handler)

    def _handler(self, signum, frame) -> None:
        self.signals.append(signum)

    @property
    def requested(self) -> bool:
        """Return True once a stop signal arrived."""
        return bool(self.signals)

    def reason(self) -> str:
        """Return the name of the first signal received (``'SIGTERM'``)."""
        return signal.Signals(self.signals[0]).name if self.signals else ''


def stop_node(node: Node, reason: str) -> None:
    """Stop the node's long work and log the one line of what was left unfinished.

    Parameters
    ----------
    node : rclpy.node.Node
        The node; its ``stop_work()`` (if it has one) is called.
    reason : str
        Why it stops (``'SIGTERM'``, ``'shutdown'``).
    """
    stop_work = getattr(node, 'stop_work', None)
    undone = stop_work() if stop_work is not None else None
    node.get_logger().info(f'stopped ({reason}): {undone or "nothing unfinished"}')


def run_node(name: str, make_node: Callable[[], Node], args: Optional[List[str]] = None,
             executor: Optional[Callable[[], Executor]] = None) -> None:
    """Init rclpy, build the node, spin it until a stop request, then stop it cleanly.

    A ``ValueError`` raised while building the node (a refused parameter, an unreadable
    file) ends the process with a one-line message and exit code 2, not a traceback.

    Parameters
    ----------
    name : str
        Executable name used in messages.
    make_node : callable
        Builds the node (after ``rclpy.init``).
    args : list of str, optional
        Command-line arguments (``--ros-args ...``).
    executor : callable, optional
        Builds the executor (default ``SingleThreadedExecutor``).
    """
    stop = StopRequest()
    stop.install()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    code = 0
    reason = 'shutdown'
    try:
        node = make_node()
        ex = (executor or SingleThreadedExecutor)()
        ex.add_node(node)
        # spin_once in a loop, never spin(): rclpy 7.1.6's EventsExecutor.spin() delivers no
        # messages and ignores SIGINT/SIGTERM (measured here); spin_once(timeout) does both.
        next_check = time.monotonic() + SUPERVISOR_CHECK_PERIOD
        while rclpy.ok() and not stop.requested:
            if time.monotonic() > next_check:
                next_check = time.monotonic() + SUPERVISOR_CHECK_PERIOD
                if supervisor_gone():
                    node.get_logger().warning(
                        f'the process that started this node ({os.environ[SUPERVISOR_ENV]}) '
                        'is gone: stopping')
                    reason = 'supervisor gone'
                    break
            ex.spin_once(timeout_sec=SPIN_PERIOD)
            if getattr(node, 'fatal_error', None):
                raise FatalError(node.fatal_error)
        if stop.requested:
            reason = stop.reason()
    except ExternalShutdownException:
        pass
    except FatalError as exc:
        if node is not None:
            node.get_logger().error(str(exc))
        else:
            print(f'{name}: {exc}', file=sys.stderr)
        reason = 'error'
        code = FATAL_EXIT
    except ValueError as exc:
        if node is not None:
            reason = 'error'
            raise
        print(f'{name}: {exc}', file=sys.stderr)
        code = 2
    except BaseException:
        reason = 'error'
        raise
    finally:
        if node is not None:
            stop_node(node, reason)
            node.destroy_node()
        rclpy.try_shutdown()
    if code:
        raise SystemExit(code)
