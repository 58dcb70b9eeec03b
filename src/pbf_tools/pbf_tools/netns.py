# SPDX-License-Identifier: Apache-2.0
"""Two "hosts" on one machine: Linux network namespaces joined by a veth link (root only).

:class:`SplitNetwork` makes one network namespace per host, joins them with a veth pair on
a private /24 (:data:`SUBNET`), brings loopback and the link up and gives each side a
default route through the link, so that the Fast DDS participants of one host reach the
other's over UDPv4 only, as on two computers (:func:`split_fastdds_profiles`: no shared
memory, the other host as an initial peer). Faults of the link:

* :meth:`SplitNetwork.set_loss` drops a share of the link's packets at random: an nftables
  rule ``numgen random mod 100 < P drop`` on the ingress hook of each veth end, so that what
  is dropped is a packet on the wire (an IP fragment, not a whole datagram) in either
  direction; ``tc netem`` would do the same, but its qdisc is not in every kernel;
* :meth:`SplitNetwork.link_down` / :meth:`SplitNetwork.link_up` take the link down and up
  (both ends lose carrier, as a pulled cable);
* :meth:`SplitNetwork.counters` reads the packets each side's rule passed and dropped.

A process is put on a host by starting it through :meth:`SplitNetwork.command` (``ip netns
exec``, then :func:`hide_main`, which mounts an empty, read-only tmpfs over the other hosts'
working folders in the process's own mount namespace: a node there cannot open a file that a
node of another host wrote), or, for the calling thread itself, :meth:`SplitNetwork.enter`.
:meth:`SplitNetwork.destroy` removes the namespaces (and so the link) and is safe to call
twice; namespaces of an earlier run with the same names are removed before new ones are made.
"""

import ctypes
from dataclasses import dataclass
import json
import os
from pathlib import Path
import shutil
import subprocess
import sys
from typing import Dict, List, Optional, Sequence

SUBNET = '10.231.7'
"""First three octets of the link's private /24; host ``i`` gets ``.i+1``."""

NETNS_DIR = Path('/run/netns')
"""Where ``ip netns`` keeps its namespaces."""

NFT_TABLE = 'pbf_link'
"""Name of the nftables table (family netdev) of the link's faults in each namespace."""

_CLONE_NEWNET = 0x40000000


class NetnsError(RuntimeError):
    """A namespace or link operation failed; the message is one line."""


def unavailable_reason() -> Optional[str]:
    """Return why :class:`SplitNetwork` cannot run here, or None when it can.

    It needs root (network namespaces, veth, mounts), ``ip`` (iproute2), ``nft`` (nftables:
    the project's set-up installs it where it is missing) and ``unshare`` (util-linux).
    """
    if os.geteuid() != 0:
        return 'network namespaces need root'
    for tool, package in (('ip', 'iproute2'), ('nft', 'nftables')):
        if shutil.which(tool) is None:
            return f'{tool} not found (Debian package {package}; make setup installs it as root)'
    return None


def _run(cmd: Sequence[str], check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run(list(cmd), capture_output=True, text=True, timeout=30)
    if check and proc.returncode != 0:
        raise NetnsError(f"{' '.join(cmd)}: {(proc.stderr or proc.stdout).strip()}")
    return proc


@dataclass(frozen=True)
class Host:
    """One host of a split network.

    Attributes
    ----------
    name : str
        Its name in the run (``machine``, ``controller``).
    netns : str
        Its network namespace.
    interface : str
        Its end of the veth link.
    address : str
        Its IPv4 address on the link.
    """

    name: str
    netns: str
    interface: str
    address: str


class SplitNetwork:
    """Network namespaces for ``hosts``, joined by one veth link (see the module).

    Parameters
    ----------
    tag : str
        Makes the namespace and interface names unique on this machine (``pbf117``: a
        run's ROS domain, which no other run holds); at most 8 characters.
    hosts : sequence of str
        The two hosts' names.
    """

    def __init__(self, tag: str, hosts: Sequence[str] = ('machine', 'controller')) -> None:
        if len(hosts) != 2:
            raise ValueError(f'a split network joins two hosts, got {list(hosts)}')
        if not tag or len(tag) > 8 or not tag.isalnum():
            raise ValueError(f'tag must be 1-8 letters or digits, got {tag!r}')
        self.tag = tag
        self.hosts: Dict[str, Host] = {
            name: Host(name, f'{tag}-{name}', f'{tag}{name[0]}{i}', f'{SUBNET}.{i + 1}')
            for i, name in enumerate(hosts)}
        self.created = False
        self.loss = 0.0

    # ------------------------------------------------------------------ set-up

    def create(self) -> 'SplitNetwork':
        """Make the namespaces and the link (removing leftovers of the same names)."""
        reason = unavailable_reason()
        if reason:
            raise NetnsError(reason)
        self.destroy()
        a, b = self.hosts.values()
        try:
            for host in (a, b):
                _run(['ip', 'netns', 'add', host.netns])
            self.created = True
            _run(['ip', 'link', 'add', a.interface, 'netns', a.netns, 'type', 'veth',
                  'peer', 'name', b.interface, 'netns', b.netns])
            for host in (a, b):
                ns = ['ip', '-n', host.netns]
                _run(ns + ['link', 'set', 'lo', 'up'])
                _run(ns + ['addr', 'add', f'{host.address}/24', 'dev', host.interface])
                _run(ns + ['link', 'set', host.interface, 'up'])
                # Multicast discovery (and anything else) leaves through the link.
                _run(ns + ['route', 'add', 'default', 'dev', host.interface])
        except BaseException:
            self.destroy()
            raise
        return self

    def destroy(self) -> None:
        """Remove the namespaces (their veth ends go with them); no error if absent."""
        for host in self.hosts.values():
            if (NETNS_DIR / host.netns).exists():
                _run(['ip', 'netns', 'del', host.netns], check=False)
        self.created = False

    def __enter__(self) -> 'SplitNetwork':
        return self.create()

    def __exit__(self, *exc) -> None:
        self.destroy()

    # ------------------------------------------------------------------ processes

    def command(self, host: str, cmd: Sequence[str],
                hide: Sequence[os.PathLike] = ()) -> List[str]:
        """Return ``cmd`` run on ``host``: in its namespace, the folders ``hide`` hidden.

        Parameters
        ----------
        host : str
            One of :attr:`hosts`.
        cmd : sequence of str
            The command.
        hide : sequence of path-like
            Folders (of the other hosts) that the process must not see: each gets an empty
            read-only tmpfs over it in the process's own mount namespace (``ip netns exec``
            makes one), see :func:`hide_main`.
        """
        out = ['ip', 'netns', 'exec', self.hosts[host].netns]
        if hide:
            out += [sys.executable, '-m', 'pbf_tools.netns', 'hide',
                    *[str(p) for p in hide], '--']
        return out + list(cmd)

    def enter(self, host: str) -> int:
        """Move the calling thread into ``host``'s namespace; return a handle of the old one.

        Sockets made afterwards by this thread (and threads it starts, and processes it
        spawns) are on ``host``. :func:`leave` with the handle goes back.
        """
        old = os.open('/proc/thread-self/ns/net', os.O_RDONLY)
        _setns(NETNS_DIR / self.hosts[host].netns)
        return old

    # ------------------------------------------------------------------ faults

    def set_loss(self, percent: float) -> None:
        """Drop ``percent`` % of the packets entering each end of the link (0: none)."""
        if not 0 <= percent <= 100:
            raise ValueError(f'loss must be 0..100 %, got {percent}')
        self.loss = float(percent)
        for host in self.hosts.values():
            nft = ['ip', 'netns', 'exec', host.netns, 'nft']
            _run(nft + ['delete', 'table', 'netdev', NFT_TABLE], check=False)
            rules = (f'table netdev {NFT_TABLE} {{\n'
                     f'  chain link_in {{\n'
                     f'    type filter hook ingress device "{host.interface}" priority 0;\n'
                     f'    numgen random mod 100 < {int(round(percent))} counter drop\n'
                     f'    counter accept\n'
                     f'  }}\n}}\n')
            proc = subprocess.run(nft + ['-f', '-'], input=rules, capture_output=True,
                                  text=True, timeout=30)
            if proc.returncode != 0:
                raise NetnsError(f'nft in {host.netns}: {proc.stderr.strip()}')

    def counters(self) -> Dict[str, Dict[str, int]]:
        """Return per host ``{'dropped': packets, 'passed': packets}`` of its link rule."""
        out = {}
        for name, host in self.hosts.items():
            proc = _run(['ip', 'netns', 'exec', host.netns, 'nft', '-j', 'list', 'table',
                         'netdev', NFT_TABLE], check=False)
            counts = []
            if proc.returncode == 0:
                for item in json.loads(proc.stdout).get('nftables', []):
                    for expr in item.get('rule', {}).get('expr', []):
                        if 'counter' in expr:
                            counts.append(int(expr['counter']['packets']))
            dropped, passed = (counts + [0, 0])[:2]
            out[name] = {'dropped': dropped, 'passed': passed}
        return out

    def link_down(self) -> None:
        """Take the link down (both ends lose carrier)."""
        a = next(iter(self.hosts.values()))
        _run(['ip', '-n', a.netns, 'link', 'set', a.interface, 'down'])

    def link_up(self) -> None:
        """Bring the link up again, with each side's default route."""
        for host in self.hosts.values():
            _run(['ip', '-n', host.netns, 'link', 'set', host.interface, 'up'])
        for host in self.hosts.values():
            _run(['ip', '-n', host.netns, 'route', 'replace', 'default', 'dev',
                  host.interface])


def _setns(path: Path) -> None:
    """Move the calling thread into the network namespace of ``path``."""
    fd = os.open(path, os.O_RDONLY)
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.setns(fd, _CLONE_NEWNET) != 0:
            err = ctypes.get_errno()
            raise NetnsError(f'setns {path}: {os.strerror(err)}')
    finally:
        os.close(fd)


def leave(handle: int) -> None:
    """Move the calling thread back to the namespace of a :meth:`SplitNetwork.enter` handle."""
    try:
        _setns(Path(f'/proc/self/fd/{handle}'))
    finally:
        os.close(handle)


def hide_main(argv: Sequence[str]) -> int:
    """``python -m pbf_tools.netns hide DIR... -- CMD...``: hide folders, then exec CMD.

    Runs in the mount namespace of its own that ``ip netns exec`` makes, mounts an empty
    read-only tmpfs over each DIR that exists (so nothing under it can be opened) and execs
    CMD, whose signals and exit code are then its own.
    """
    if '--' not in argv:
        print('usage: python -m pbf_tools.netns hide DIR... -- CMD...', file=sys.stderr)
        return 2
    cut = list(argv).index('--')
    dirs, cmd = list(argv[:cut]), list(argv[cut + 1:])
    if not cmd:
        print('pbf_tools.netns hide: no command', file=sys.stderr)
        return 2
    libc = ctypes.CDLL(None, use_errno=True)
    for folder in dirs:
        if not os.path.isdir(folder):
            continue
        if libc.mount(b'tmpfs', folder.encode(), b'tmpfs', ctypes.c_ulong(1),  # MS_RDONLY
                      b'size=4k,mode=555') != 0:
            err = ctypes.get_errno()
            print(f'pbf_tools.netns hide: mount over {folder}: {os.strerror(err)}',
                  file=sys.stderr)
            return 1
    os.execvp(cmd[0], cmd)
    return 1  # not reached


if __name__ == '__main__':
    if len(sys.argv) > 1 and sys.argv[1] == 'hide':
        raise SystemExit(hide_main(sys.argv[2:]))
    print('usage: python -m pbf_tools.netns hide DIR... -- CMD...', file=sys.stderr)
    raise SystemExit(2)
