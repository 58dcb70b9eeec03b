# SPDX-License-Identifier: Apache-2.0
"""A node's long work off its executor thread, stoppable at the work's own safe points.

A node's executor thread serves its parameter services, timers and subscriptions; a
callback that runs a whole layer (simulating and publishing it, or a model build) keeps all
of them waiting. A :class:`Worker` is one thread per node that runs such work instead: the
callback hands it a job with :meth:`Worker.submit` and returns at once. Jobs run one at a
time, in the order they were submitted.

The contract of a job function:

* it checks :attr:`Worker.stopping` at its safe points (between frames, before it
  publishes) and returns when it is set; its sleeps and waits go through
  :meth:`Worker.wait`, which a stop interrupts, and its acknowledged publishing through
  :func:`pbf_tools.qos.publish_acked` with ``stop=worker.stop_event``;
* it may publish (rclpy publishers are thread-safe) and log from the worker thread;
* once stopping is set it touches no rclpy object again (the node is destroyed after
  :meth:`Worker.stop`, possibly while a long core call is still running in the thread).

What it returns is handed back to the executor thread: ``on_done(result)`` runs there,
woken by a guard condition of the node. An exception is handed back the same way and is
raised in the executor thread (as if the work had been a callback) unless ``on_error``
takes it.

:meth:`Worker.stop` sets the stop event, waits (bounded) for the running job to reach its
safe point and drops the jobs not started; the node then says what was left unfinished
(:func:`pbf_tools.noderun.run_node` logs it).
"""

from collections import deque
from dataclasses import dataclass, field
import threading
from typing import Any, Callable, Deque, Optional, Tuple

STOP_TIMEOUT = 0.5
"""Longest wait [s] of :meth:`Worker.stop` for the running job to reach a safe point.

Safe points are a frame apart (well under a millisecond); a job that has not reached one in
this time is inside a core call without any (a layer's simulation), whose end would only
delay the exit: the node is destroyed meanwhile and the thread ends when the call returns.
"""


@dataclass
class Job:
    """One piece of work submitted to a :class:`Worker`.

    Attributes
    ----------
    name : str
        What the work is, for messages (``'layer 7'``).
    fn : callable
        Runs in the worker thread as ``fn(*args)``.
    args : tuple
        Its arguments.
    on_done : callable, optional
        ``on_done(result)``, run in the executor thread.
    on_error : callable, optional
        ``on_error(exc)``, run in the executor thread; without it the exception is raised
        there.
    state : str
        ``'queued'``, ``'running'``, ``'done'``, ``'failed'`` or ``'dropped'`` (not started
        when the worker stopped).
    """

    name: str
    fn: Callable[..., Any]
    args: Tuple[Any, ...] = ()
    on_done: Optional[Callable[[Any], None]] = None
    on_error: Optional[Callable[[BaseException], None]] = None
    state: str = 'queued'
    _finished: threading.Event = field(default_factory=threading.Event, repr=False)

    def wait_finished(self, timeout: Optional[float] = None) -> bool:
        """Wait until the job has run (or was dropped); True when it has."""
        return self._finished.wait(timeout)


class Worker:
    """One thread of a node's own that runs long jobs off the executor thread.

    Parameters
    ----------
    node : rclpy.node.Node
        The node; results are handed back to the executor that spins it.
    name : str
        Name of the thread.

    Attributes
    ----------
    stop_event : threading.Event
        Set by :meth:`stop`; give it to interruptible waits
        (:func:`pbf_tools.qos.publish_acked`).
    """

    def __init__(self, node: Any, name: str = 'worker') -> None:
        self.stop_event = threading.Event()
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._queue: Deque[Job] = deque()
        self._results: Deque[Tuple[Job, Any, Optional[BaseException]]] = deque()
        self._current: Optional[Job] = None
        self._guard = node.create_guard_condition(self._deliver)
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ jobs

    def submit(self, name: str, fn: Callable[..., Any], *args: Any,
               on_done: Optional[Callable[[Any], None]] = None,
               on_error: Optional[Callable[[BaseException], None]] = None) -> Job:
        """Queue ``fn(*args)`` to run in the worker thread; return its :class:`Job`.

        Parameters
        ----------
        name : str
            What the work is (``'layer 7'``).
        fn : callable
            The work; see the module's contract.
        *args
            Its arguments.
        on_done : callable, optional
            Gets the result in the executor thread.
        on_error : callable, optional
            Gets an exception in the executor thread (default: it is raised there).

        Returns
        -------
        Job
            Its ``state`` tells where it is. After :meth:`stop` the job is dropped at once.
        """
        job = Job(name, fn, args, on_done, on_error)
        with self._lock:
            if self.stop_event.is_set():
                job.state = 'dropped'
                job._finished.set()
                return job
            self._queue.append(job)
            self._wake.notify()
        return job

    @property
    def current(self) -> Optional[Job]:
        """Return the running job, or None."""
        return self._current

    @property
    def queued(self) -> Tuple[Job, ...]:
        """Return the jobs waiting to run, in order (a node's queue depth on /diagnostics)."""
        with self._lock:
            return tuple(self._queue)

    @property
    def busy(self) -> bool:
        """Return True while a job runs or waits to run."""
        with self._lock:
            return self._current is not None or bool(self._queue)

    # ------------------------------------------------------------------ stopping

    @property
    def stopping(self) -> bool:
        """Return True once :meth:`stop` was called: the job must return at its safe point."""
        return self.stop_event.is_set()

    def wait(self, seconds: float) -> bool:
        """Sleep ``seconds`` unless stopped first; return True when stopping."""
        return self.stop_event.wait(max(0.0, seconds))

    def stop(self, timeout: float = STOP_TIMEOUT) -> Tuple[Job, ...]:
        """Stop: the running job returns at its safe point, the queued ones are dropped.

        Parameters
        ----------
        timeout : float
            Longest wait [s] for the running job (a long core call has no safe point
            inside; its thread then ends on its own once the call returns).

        Returns
        -------
        tuple of Job
            The jobs the stop left undone: the running one (when there was one), then
            the dropped ones. Calling ``stop`` again returns ``()``.
        """
        with self._lock:
            if self.stop_event.is_set():
                return ()
            self.stop_event.set()
            undone = ((self._current,) if self._current is not None else ()) + tuple(
                self._queue)
            for job in self._queue:
                job.state = 'dropped'
                job._finished.set()
            self._queue.clear()
            self._results.clear()
            self._wake.notify()
        self._thread.join(timeout)
        return undone

    @property
    def stopped_in_time(self) -> bool:
        """Return True when the thread has ended (False while a long call still runs)."""
        return not self._thread.is_alive()

    # ------------------------------------------------------------------ threads

    def _run(self) -> None:
        while True:
            with self._lock:
                while not self._queue and not self.stop_event.is_set():
                    self._wake.wait()
                if self.stop_event.is_set():
                    return
                job = self._current = self._queue.popleft()
                job.state = 'running'
            result, error = None, None
            try:
                result = job.fn(*job.args)
            except BaseException as exc:  # noqa: B902 - handed to the executor thread
                error = exc
            with self._lock:
                self._current = None
                job.state = 'done' if error is None else 'failed'
                job._finished.set()
                if self.stop_event.is_set():
                    return   # the node is being destroyed: nothing goes back
                if job.on_done is not None or error is not None:
                    self._results.append((job, result, error))
                    self._guard.trigger()

    def _deliver(self) -> None:
        """Run the finished jobs' callbacks (executor thread, woken by the guard condition)."""
        while True:
            with self._lock:
                if not self._results or self.stop_event.is_set():
                    return
                job, result, error = self._results.popleft()
            if error is not None:
                if job.on_error is None:
                    raise error
                job.on_error(error)
            elif job.on_done is not None:
                job.on_done(result)
