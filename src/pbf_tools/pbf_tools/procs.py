"""Start, watch and stop the node processes of a run (launch is not available here).

Each node runs as its own process started with ``ros2 run`` in a session of its own, with its
output in a log file. :class:`ProcessGroup` stops them in reverse start order with SIGINT,
then SIGTERM, then SIGKILL after bounded waits, so that nothing is left behind; it also
tells which process died and shows the tail of its log. :func:`allocate_domain` picks a ROS
domain id no other run on this machine holds, so that two runs never cross-talk.
"""

import contextlib
from dataclasses import dataclass, field
import fcntl
import os
from pathlib import Path
import signal
import stat
import subprocess
import tempfile
import threading
from typing import Dict, IO, Iterator, List, Optional, Sequence

from .orphans import guard_command, SUPERVISOR_ENV

DOMAIN_RANGE = range(110, 200)
"""ROS domain ids handed out to runs (kept clear of the default 0 and of small ids)."""


class DomainLock:
    """An exclusive hold on a ROS domain id for this process (an flock'ed file)."""

    def __init__(self, domain_id: int, handle: IO) -> None:
        self.domain_id = domain_id
        self._handle = handle

    def release(self) -> None:
        """Give the domain id back."""
        if self._handle is not None:
            fcntl.flock(self._handle, fcntl.LOCK_UN)
            self._handle.close()
            self._handle = None


def _open_lock_file(path: Path) -> Optional[IO]:
    """Open (creating, world-writable) a domain's lock file; None if this user cannot."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            os.fchmod(fd, 0o666)  # the umask cut the creation mode; others must lock it too
        except PermissionError:  # another user's file, opened through the folder's mode
            pass
    except PermissionError:
        # Another user's file (or folder): flock needs no write access, so read it.
        try:
            fd = os.open(path, os.O_RDONLY)
        except OSError:
            return None
    return os.fdopen(fd, 'rb')


def allocate_domain(lock_dir: Optional[Path] = None,
                    candidates: Sequence[int] = DOMAIN_RANGE) -> DomainLock:
    """Return a lock on the first free ROS domain id of ``candidates``.

    A DDS domain is shared by every user of the machine, so the locks are too: the folder
    (``/tmp/pbf_domains`` by default) is made world-writable and sticky like ``/tmp``, the
    files world-writable, and a lock file another user made is locked through a read-only
    handle (a domain whose file this user can neither create nor read is skipped).

    Raises
    ------
    RuntimeError
        When every candidate is held by another run (or cannot be locked by this user).
    """
    lock_dir = Path(lock_dir or Path(tempfile.gettempdir()) / 'pbf_domains')
    lock_dir.mkdir(parents=True, exist_ok=True)
    info = lock_dir.stat()
    if info.st_uid == os.getuid() and stat.S_IMODE(info.st_mode) != 0o1777:
        os.chmod(lock_dir, 0o1777)  # mkdir's mode is cut by the umask; older folders too
    for domain_id in candidates:
        handle = _open_lock_file(lock_dir / f'domain_{domain_id}.lock')
        if handle is None:
            continue
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            continue
        return DomainLock(domain_id, handle)
    raise RuntimeError(f'no free ROS domain id in {candidates[0]}..{candidates[-1]} (locks in '
                       f'{lock_dir})')


@dataclass
class Managed:
    """One managed process."""

    name: str
    cmd: List[str]
    log_path: Path
    popen: subprocess.Popen
    log: IO = field(repr=False)
    expected_exit: bool = False
    env: Dict[str, str] = field(default_factory=dict, repr=False)


def tail(path: Path, lines: int = 25) -> str:
    """Return the last ``lines`` lines of a text file ('' if missing)."""
    try:
        text = path.read_text(errors='replace')
    except OSError:
        return ''
    return '\n'.join(text.splitlines()[-lines:])


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
"""Signals on which a run stops its processes and closes its bag (SIGHUP: the terminal
closed; left at its default, it would end the run at once and orphan the nodes)."""


@contextlib.contextmanager
def stop_requests(flag: Dict[str, bool]) -> Iterator[None]:
    """Within the block, :data:`STOP_SIGNALS` set ``flag['flag']`` instead of ending us."""
    def handler(signum, frame) -> None:
        flag['flag'] = True
    old = {sig: signal.signal(sig, handler) for sig in STOP_SIGNALS}
    try:
        yield
    finally:
        for sig, previous in old.items():
            signal.signal(sig, previous)


class ProcessGroup:
    """The processes of one run.

    Parameters
    ----------
    log_dir : Path
        Folder for ``<name>.log`` files.
    env : dict
        Environment of the children (e.g. with ``ROS_DOMAIN_ID`` set).
    """

    def __init__(self, log_dir: Path, env: Dict[str, str]) -> None:
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.env = dict(env)
        self.env[SUPERVISOR_ENV] = str(os.getpid())
        self.procs: List[Managed] = []

    def start(self, name: str, cmd: Sequence[str],
              env: Optional[Dict[str, str]] = None) -> Managed:
        """Start ``cmd`` as ``name`` in a session of its own, output to its log file.

        ``env`` adds to (or overrides) the group's environment for this process. The process
        gets SIGTERM if this one dies without stopping it (:mod:`pbf_tools.orphans`). The
        kernel ties that to the *thread* that starts it, so start processes from a thread
        that outlives them (the main thread, as the demo, the replay and the tests do).
        """
        log_path = self.log_dir / f'{name}.log'
        log = open(log_path, 'ab')
        popen = subprocess.Popen(guard_command(cmd), stdout=log, stderr=subprocess.STDOUT,
                                 stdin=subprocess.DEVNULL, env={**self.env, **(env or {})},
                                 start_new_session=True)
        proc = Managed(name, list(cmd), log_path, popen, log, env=dict(env or {}))
        self.procs.append(proc)
        return proc

    def restart(self, proc: Managed) -> Managed:
        """Start a process that exited again, with its command and environment (same log)."""
        proc.expected_exit = True
        proc.log.close()
        self.procs.remove(proc)
        return self.start(proc.name, proc.cmd, proc.env)

    def dead(self) -> Optional[Managed]:
        """Return a process that exited although it was not asked to, or None."""
        for proc in self.procs:
            if not proc.expected_exit and proc.popen.poll() is not None:
                return proc
        return None

    def stop_one(self, proc: Managed, timeout: float = 10.0) -> Optional[int]:
        """Stop one process: SIGINT, then SIGTERM, then SIGKILL; return its exit code."""
        proc.expected_exit = True
        for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 5.0),
                          (signal.SIGKILL, 5.0)):
            if proc.popen.poll() is not None:
                break
            try:
                os.killpg(proc.popen.pid, sig)
            except ProcessLookupError:
                break
            try:
                proc.popen.wait(wait)
            except subprocess.TimeoutExpired:
                continue
        # Children of the process (same session) must not outlive it.
        try:
            os.killpg(proc.popen.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        proc.log.close()
        return proc.popen.poll()

    def stop_all(self, timeout: float = 10.0,
                 last: Optional[Sequence[str]] = None) -> Dict[str, Optional[int]]:
        """Stop every process; return their exit codes.

        Without ``last``, one after the other in reverse start order. With it, the processes
        not named there at once (a thread each, so that one slow stop does not hold up the
        others), then those named, in reverse start order: a recorder named in ``last`` sees
        the others' last messages.
        """
        if last is None:
            return {proc.name: self.stop_one(proc, timeout) for proc in reversed(self.procs)}
        codes: Dict[str, Optional[int]] = {}

        def stop(proc: Managed) -> None:
            codes[proc.name] = self.stop_one(proc, timeout)
        threads = [threading.Thread(target=stop, args=(proc,), name=f'stop {proc.name}')
                   for proc in self.procs if proc.name not in last]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        for proc in reversed(self.procs):
            if proc.name in last:
                stop(proc)
        return {proc.name: codes[proc.name] for proc in reversed(self.procs)}

    def wait_exit(self, proc: Managed, timeout: float) -> Optional[int]:
        """Wait up to ``timeout`` s for ``proc`` to exit by itself; return its code or None."""
        try:
            return proc.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            return None
