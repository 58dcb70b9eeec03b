# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""ROS domain ids locked per run on this machine (``pbf_tools.procs.allocate_domain``)."""

import os
import stat

from pbf_tools import procs
import pytest


def test_runs_get_different_domains_and_free_them(tmp_path):
    locks = tmp_path / 'locks'
    a = procs.allocate_domain(locks, range(150, 153))
    b = procs.allocate_domain(locks, range(150, 153))
    assert (a.domain_id, b.domain_id) == (150, 151)
    a.release()
    c = procs.allocate_domain(locks, range(150, 153))
    assert c.domain_id == 150
    d = procs.allocate_domain(locks, range(150, 153))
    with pytest.raises(RuntimeError, match='no free ROS domain id in 150..152'):
        procs.allocate_domain(locks, range(150, 153))
    for lock in (b, c, d):
        lock.release()


def test_the_locks_are_shared_by_every_user(tmp_path):
    # a DDS domain is the machine's, not one user's: the folder is sticky and
    # world-writable like /tmp, the files world-writable whatever the umask
    locks = tmp_path / 'locks'
    old = os.umask(0o077)
    try:
        lock = procs.allocate_domain(locks, range(150, 151))
    finally:
        os.umask(old)
    lock.release()
    assert stat.S_IMODE(locks.stat().st_mode) == 0o1777
    assert stat.S_IMODE((locks / 'domain_150.lock').stat().st_mode) == 0o666
    # a folder made with the umask's mode is opened up by its owner
    older = tmp_path / 'older'
    older.mkdir(mode=0o755)
    procs.allocate_domain(older, range(150, 151)).release()
    assert stat.S_IMODE(older.stat().st_mode) == 0o1777


def test_another_users_lock_file_is_locked_read_only_or_skipped(tmp_path, monkeypatch):
    # As another user's file would be: opening it for writing is refused. It is then locked
    # through a read-only handle; when reading is refused too, that domain is skipped.
    locks = tmp_path / 'locks'
    locks.mkdir()
    for k in (150, 151):
        (locks / f'domain_{k}.lock').touch()
    real_open = os.open

    def refusing_open(path, flags, *args):
        name = os.path.basename(path)
        if name in ('domain_150.lock', 'domain_151.lock') and flags & os.O_CREAT:
            raise PermissionError(13, 'Permission denied', path)
        if name == 'domain_150.lock':
            raise PermissionError(13, 'Permission denied', path)
        return real_open(path, flags, *args)
    monkeypatch.setattr(procs.os, 'open', refusing_open)
    lock = procs.allocate_domain(locks, range(150, 153))
    assert lock.domain_id == 151  # 150 unreadable: skipped; 151 locked read-only
    monkeypatch.setattr(procs.os, 'open', real_open)
    # the read-only lock holds: no one else gets 151
    other = procs.allocate_domain(locks, range(151, 153))
    assert other.domain_id == 152
    lock.release()
    other.release()
