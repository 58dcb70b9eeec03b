# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""pbf_tools.worker: long work off the executor thread, results handed back, bounded stops.

A node in a private context (no DDS traffic) is spun by this thread; its worker runs the
jobs. Every wait is bounded; the jobs synchronise on events, never on sleeps.
"""

from contextlib import closing
import threading
import time

from pbf_tools import qos
from pbf_tools.testing import private_domain, RosHarness
from pbf_tools.worker import Worker
import pytest
import rclpy

pytestmark = pytest.mark.ros


@pytest.fixture
def harness(monkeypatch):
    with private_domain(monkeypatch) as lock, closing(RosHarness(lock.domain_id, 'wk')) as h:
        yield h


def test_jobs_run_in_order_off_the_executor_and_hand_back_their_results(harness):
    worker = Worker(harness.peer, 'test_worker')
    main = threading.get_ident()
    ran, results = [], []

    def work(k):
        ran.append((k, threading.get_ident()))
        return k * k

    def done(result):
        results.append((result, threading.get_ident()))

    jobs = [worker.submit(f'job {k}', work, k, on_done=done) for k in range(3)]
    assert harness.spin_until(lambda: len(results) == 3, 10.0)
    assert [k for k, _ in ran] == [0, 1, 2] and all(t != main for _, t in ran)
    assert results == [(0, main), (1, main), (4, main)]   # in the spinning thread
    assert [j.state for j in jobs] == ['done'] * 3 and not worker.busy
    assert worker.stop() == () and worker.stopped_in_time


def test_an_exception_is_raised_in_the_executor_thread_unless_taken(harness):
    worker = Worker(harness.peer, 'test_worker')
    taken = []

    def fail():
        raise RuntimeError('broken layer')

    worker.submit('taken', fail, on_error=taken.append)
    assert harness.spin_until(lambda: taken, 10.0)
    assert str(taken[0]) == 'broken layer'
    job = worker.submit('raised', fail)
    assert job.wait_finished(10.0) and job.state == 'failed'
    with pytest.raises(RuntimeError, match='broken layer'):
        harness.spin_until(lambda: False, 5.0)
    worker.stop()


def test_a_stop_interrupts_the_running_job_at_its_wait_and_drops_the_queued_ones(harness):
    worker = Worker(harness.peer, 'test_worker')
    started = threading.Event()
    woke = []

    def wait_long():
        started.set()
        woke.append(worker.wait(60.0))    # a stop must end this wait, not 60 s

    running = worker.submit('layer 7', wait_long)
    queued = [worker.submit(f'layer {k}', wait_long) for k in (8, 9)]
    assert started.wait(10.0)
    t0 = time.monotonic()
    undone = worker.stop()
    assert time.monotonic() - t0 < 1.0 and worker.stopped_in_time
    assert woke == [True]
    assert [j.name for j in undone] == ['layer 7', 'layer 8', 'layer 9']
    assert running.state == 'done' and [j.state for j in queued] == ['dropped'] * 2
    assert worker.submit('late', wait_long).state == 'dropped'
    assert worker.stop() == ()    # stopped already: nothing more


def test_a_stop_during_a_long_call_is_bounded_and_delivers_nothing(harness):
    worker = Worker(harness.peer, 'test_worker')
    inside, release = threading.Event(), threading.Event()
    delivered = []

    def core_call():
        inside.set()
        release.wait(30.0)      # a core call with no safe point inside
        return 'result'

    job = worker.submit('layer 3', core_call, on_done=delivered.append)
    assert inside.wait(10.0)
    t0 = time.monotonic()
    assert [j.name for j in worker.stop(timeout=0.2)] == ['layer 3']
    assert time.monotonic() - t0 < 1.0
    assert not worker.stopped_in_time      # still inside the call
    release.set()
    assert job.wait_finished(10.0)
    harness.spin_until(lambda: False, 0.2)
    assert delivered == []


class _NeverAcked:
    topic_name = '/pbf/layer_done'

    def __init__(self):
        self.waits = 0

    def publish(self, msg):
        pass

    def wait_for_all_acked(self, timeout):
        self.waits += 1
        time.sleep(timeout.nanoseconds * 1e-9)
        return False


def test_a_stop_ends_a_wait_for_acknowledgements_without_a_warning():
    pub, warned, stop = _NeverAcked(), [], threading.Event()

    class Log:
        def warning(self, text):
            warned.append(text)

    threading.Timer(0.2, stop.set).start()
    t0 = time.monotonic()
    assert qos.publish_acked(pub, 'm', Log(), timeout=30.0, stop=stop) is False
    assert time.monotonic() - t0 < 1.0 and warned == []
    # without a stop the whole timeout runs, in slices, and ends with the warning
    assert qos.publish_acked(pub, 'm', Log(), timeout=0.2, stop=threading.Event()) is False
    assert warned == ['/pbf/layer_done: a subscriber has not acknowledged within 0.2 s']


def test_a_job_may_publish_from_the_worker_thread(harness):
    from pbf_interfaces.msg import LayerDone
    got = []
    harness.peer.create_subscription(LayerDone, 'pbf/layer_done', got.append,
                                     qos.LATCHED_SUB_QOS)
    writer = harness.add(rclpy.create_node('wk_writer', context=harness.context))
    pub = writer.create_publisher(LayerDone, 'pbf/layer_done', qos.LATCHED_QOS)
    worker = Worker(writer, 'test_worker')
    assert harness.spin_until(lambda: pub.get_subscription_count() == 1, 20.0)
    job = worker.submit('layer 0', lambda: [qos.publish_acked(pub, LayerDone(layer=k),
                                                              stop=worker.stop_event)
                                            for k in range(3)])
    assert harness.spin_until(lambda: len(got) == 3, 20.0)
    assert job.wait_finished(10.0) and job.state == 'done'
    assert [m.layer for m in got] == [0, 1, 2]
    worker.stop()
