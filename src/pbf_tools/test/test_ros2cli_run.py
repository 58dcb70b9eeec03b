# SPDX-License-Identifier: Apache-2.0
"""``ros2 run`` of two nodes exchanging every pbf_interfaces type; bad-input errors."""

import math

from pbf_tools.msgyaml import message_to_ordereddict
from pbf_tools.ros2cli.peers import sample_messages, TYPES
from pbf_tools.ros2cli.testing import domain_id_for, plain, popen_ros2, run_ros2, same
import pytest
import yaml

pytestmark = pytest.mark.ros  # starts ROS 2 processes or nodes


@pytest.fixture
def domain(request) -> int:
    return domain_id_for(request.node.nodeid)


def _one_line_error(proc) -> None:
    assert proc.returncode != 0
    assert 'Traceback' not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr


def test_talker_listener_exchange_every_type(domain):
    # Both nodes through `ros2 run` of installed executables, remapped into one
    # namespace with --ros-args (passed through by ros2 run).
    ns = ['--ros-args', '-r', '__ns:=/exchange']
    listener = popen_ros2('run', 'pbf_tools', 'pbf_msg_listener', '--timeout', '40', *ns,
                          domain_id=domain)
    talker = popen_ros2('run', 'pbf_tools', 'pbf_msg_talker', '--timeout', '40', *ns,
                        domain_id=domain)
    try:
        t_out, t_err = talker.communicate(timeout=60)
        l_out, l_err = listener.communicate(timeout=60)
    finally:
        for p in (talker, listener):
            if p.poll() is None:
                p.kill()
                p.wait()
    assert talker.returncode == 0, t_err
    assert listener.returncode == 0, l_err
    docs = [d for d in yaml.safe_load_all(l_out) if d is not None]
    assert len(docs) == len(TYPES)
    samples = sample_messages()
    types = [line.split(': ')[1] for line in l_out.splitlines() if line.startswith('# type:')]
    assert types == [f'pbf_interfaces/msg/{t}' for t in TYPES]
    for name, doc in zip(TYPES, docs):
        expected = plain(message_to_ordereddict(samples[name]))
        assert same(doc, expected), name
    frame = docs[TYPES.index('MeltPoolFrame')]
    assert math.isnan(frame['x'])
    assert bytes(frame['image']['data']) == bytes(samples['MeltPoolFrame'].image.data)


@pytest.mark.parametrize('args', [
    ('run', 'no_such_package', 'talker'),
    ('run', 'pbf_tools', 'no_such_executable'),
    ('no_such_verb',),
    ('topic', 'no_such_verb'),
    ('topic', 'echo', '/pbf/x', 'no_such_pkg/msg/Nope'),
    ('topic', 'echo', '/pbf/x', 'not-a-type'),
    ('topic', 'echo', '--spin-time', '0.5', '/pbf/no_such_topic'),
    ('topic', 'info', '--spin-time', '0.2', '/pbf/no_such_topic'),
    ('interface', 'show', 'pbf_interfaces/msg/Nope'),
    ('bag', 'play', '/nonexistent/bag'),
    ('bag', 'info', '/nonexistent/bag'),
])
def test_bad_input_one_line_error(args, domain):
    proc = run_ros2(*args, domain_id=domain, timeout=30)
    _one_line_error(proc)


def test_help_says_subset(domain):
    proc = run_ros2('--help', domain_id=domain)
    assert proc.returncode == 0
    assert 'subset of ros2cli' in proc.stdout
    for verb in ('run', 'topic', 'node', 'interface', 'bag'):
        assert verb in proc.stdout
