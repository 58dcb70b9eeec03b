# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""The Fast DDS profiles a run's processes get (``pbf_tools.demo.FASTDDS_PROFILES``)."""

import os
import subprocess
import sys

from pbf_tools import demo
import pytest

pytestmark = pytest.mark.ros  # starts ROS 2 processes

# A process that makes a participant and a writer: Fast DDS reads the profiles file then.
PROBE = ('import rclpy\n'
         'from std_msgs.msg import String\n'
         'rclpy.init()\n'
         "node = rclpy.create_node('profiles_probe')\n"
         "node.create_publisher(String, 'probe', 10)\n"
         "print('made')\n")


def probe(path) -> subprocess.CompletedProcess:
    env = dict(os.environ, **{demo.FASTDDS_PROFILES_ENV: str(path)})
    return subprocess.run([sys.executable, '-c', PROBE], env=env, capture_output=True,
                          text=True, timeout=60)


def test_fast_dds_accepts_the_profiles_and_would_say_otherwise(tmp_path):
    good = tmp_path / 'good.xml'
    good.write_text(demo.FASTDDS_PROFILES)
    res = probe(good)
    assert res.returncode == 0 and 'made' in res.stdout, res.stderr
    assert 'XMLPARSER' not in res.stdout + res.stderr
    # the check can fail: Fast DDS reports a profile it cannot read
    bad = tmp_path / 'bad.xml'
    bad.write_text(demo.FASTDDS_PROFILES.replace('<nanosec>100000000</nanosec>',
                                                 '<nanosec>soon</nanosec>'))
    res = probe(bad)
    assert 'XMLPARSER' in res.stdout + res.stderr


def test_a_run_writes_its_profiles_unless_the_user_has_some(tmp_path, monkeypatch):
    monkeypatch.setattr(demo, '_USER_FASTDDS_PROFILES', '')
    monkeypatch.setenv(demo.FASTDDS_PROFILES_ENV, '')
    domain, group = demo.start_environment(tmp_path / 'run')
    try:
        path = tmp_path / 'run' / 'config' / demo.FASTDDS_PROFILES_FILE
        assert group.env[demo.FASTDDS_PROFILES_ENV] == str(path)
        assert path.read_text() == demo.FASTDDS_PROFILES
        assert '<nanosec>100000000</nanosec>' in demo.FASTDDS_PROFILES   # 100 ms heartbeat
    finally:
        domain.release()
    mine = tmp_path / 'mine.xml'
    monkeypatch.setattr(demo, '_USER_FASTDDS_PROFILES', str(mine))
    domain, group = demo.start_environment(tmp_path / 'other')
    try:
        assert group.env[demo.FASTDDS_PROFILES_ENV] == str(mine)
        assert not (tmp_path / 'other' / 'config' / demo.FASTDDS_PROFILES_FILE).exists()
    finally:
        domain.release()
