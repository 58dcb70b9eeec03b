# SPDX-License-Identifier: Apache-2.0
"""Where a demo's processes run: one host, or two hosts joined by a network link.

A run's ``hosts`` section (:class:`pbf_core.run_config.RunConfig`) says which process runs
on which host (:attr:`RunConfig.placement`: by default the scanner bridge, the plant and the
voxelizer on ``machine``; SILC, the recorder and the demo's monitor on ``controller``). With
``layout: split`` the hosts are network namespaces joined by a veth link
(:class:`pbf_tools.netns.SplitNetwork`), and :class:`Hosts` gives

* each host a working folder of its own, ``RUN/hosts/<host>/``, with the ``config/``,
  ``jobs/``, ``layers/``, state folders and ``bag/`` of the processes placed on it; every
  process gets the other hosts' folders hidden (an empty read-only mount over them), so no
  node can open a file that a node on another host wrote: the job's bytes travel in the
  LayerJob, the maps and tables as messages;
* each host its Fast DDS profile (:func:`split_fastdds_profiles`): UDPv4 only (shared memory
  would carry the data past the link), datagrams no larger than the link's MTU (IP fragments
  lost on a lossy link lose whole datagrams, and their repair stalled; measured in
  ``docs/design-notes.md``), the hosts' addresses as initial peers, a short participant lease
  (a killed process's readers are dropped in seconds, not 20 s) and writer resource limits
  that keep a layer's frames while a link is down;
* the commands that put a process on its host (``ip netns exec`` and the hiding wrapper).

With ``layout: one`` every process runs on this host and shares the run directory;
:class:`Hosts` then changes no command.
"""

from pathlib import Path
from typing import Dict, List, Optional, Sequence

from pbf_core.run_config import RunConfig

from .netns import SplitNetwork

HOSTS_DIR = 'hosts'
"""Folder of a split run's per-host working folders (``RUN/hosts/<host>/``)."""

LINK_MTU_PAYLOAD = 1472
"""Largest UDP payload of one Ethernet frame (1500 - 20 IP - 8 UDP bytes)."""

PEER_RANGE = 32
"""Participants tried per initial peer address (Fast DDS's default is 4; a host runs up to
four processes, and each restart takes a new participant id)."""


def split_fastdds_profiles(peers: Sequence[str], lease_s: int = 4) -> str:
    """Return the Fast DDS XML profiles of a split run's processes.

    Parameters
    ----------
    peers : sequence of str
        IPv4 addresses of every host (initial peers, unicast discovery: it needs no
        multicast route, which a real network may not have).
    lease_s : int
        Participant lease duration [s]; announcements every quarter of it.
    """
    locators = '\n'.join(f'          <locator><udpv4><address>{a}</address></udpv4></locator>'
                         for a in peers)
    announce_ms = min(999, max(250, lease_s * 250))
    return f"""<?xml version="1.0" encoding="UTF-8" ?>
<!-- Written by pbf demo for a run split over two hosts (FASTRTPS_DEFAULT_PROFILES_FILE).
     UDPv4 only, datagrams of at most one Ethernet frame, the hosts as initial peers, a
     {lease_s} s participant lease, a 100 ms writer heartbeat, and writers that keep up to
     20000 samples and block up to 10 s when that many are unacknowledged.
     docs/design-notes.md ("Across hosts") has the numbers behind each. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>pbf_udpv4</transport_id>
      <type>UDPv4</type>
      <maxMessageSize>{LINK_MTU_PAYLOAD}</maxMessageSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="pbf_participant" is_default_profile="true">
    <rtps>
      <userTransports><transport_id>pbf_udpv4</transport_id></userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
        <discovery_config>
          <leaseDuration><sec>{lease_s}</sec><nanosec>0</nanosec></leaseDuration>
          <leaseAnnouncement>
            <sec>0</sec><nanosec>{announce_ms * 1000000}</nanosec>
          </leaseAnnouncement>
        </discovery_config>
        <initialPeersList>
{locators}
        </initialPeersList>
      </builtin>
    </rtps>
  </participant>
  <data_writer profile_name="pbf_default_writer" is_default_profile="true">
    <qos>
      <reliability>
        <max_blocking_time><sec>10</sec><nanosec>0</nanosec></max_blocking_time>
      </reliability>
    </qos>
    <topic>
      <resourceLimitsQos>
        <max_samples>20000</max_samples>
        <max_instances>1</max_instances>
        <max_samples_per_instance>20000</max_samples_per_instance>
        <allocated_samples>100</allocated_samples>
      </resourceLimitsQos>
    </topic>
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>100000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
"""


class Hosts:
    """The hosts of a run: folders, profiles and commands of its processes (see module).

    Parameters
    ----------
    config : RunConfig
        The run's configuration (its ``hosts`` section).
    run_dir : Path
        The run directory.
    network : SplitNetwork, optional
        The namespaces of a split run (None: one host).
    """

    def __init__(self, config: RunConfig, run_dir: Path,
                 network: Optional[SplitNetwork] = None) -> None:
        self.config = config
        self.run_dir = Path(run_dir)
        self.split = config.split_hosts
        self.placement = config.placement
        self.network = network

    def host_of(self, process: str) -> str:
        """Return the host ``process`` runs on."""
        return self.placement[process]

    def folder(self, process: str) -> Path:
        """Return the working folder of ``process``'s host (the run directory on one host)."""
        if not self.split:
            return self.run_dir
        return self.run_dir / HOSTS_DIR / self.host_of(process)

    def host_folders(self) -> Dict[str, Path]:
        """Return every host's working folder (split runs; empty on one host)."""
        if not self.split:
            return {}
        return {h: self.run_dir / HOSTS_DIR / h for h in self.config.host_names}

    def same_host(self, a: str, b: str) -> bool:
        """Return True when processes ``a`` and ``b`` run on one host."""
        return not self.split or self.host_of(a) == self.host_of(b)

    def command(self, process: str, cmd: Sequence[str]) -> List[str]:
        """Return ``cmd`` run on ``process``'s host, the other hosts' folders hidden."""
        if not self.split or self.network is None:
            return list(cmd)
        host = self.host_of(process)
        hide = [f for h, f in self.host_folders().items() if h != host]
        return self.network.command(host, cmd, hide)

    def profiles_file(self, process: str) -> Path:
        """Return the Fast DDS profiles file of ``process``'s host."""
        return self.folder(process) / 'config' / 'fastdds_profiles.xml'

    def write_profiles(self) -> None:
        """Write each host's Fast DDS profiles file (split runs)."""
        if not self.split or self.network is None:
            return
        peers = [h.address for h in self.network.hosts.values()]
        text = split_fastdds_profiles(peers)
        for folder in self.host_folders().values():
            path = folder / 'config' / 'fastdds_profiles.xml'
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
