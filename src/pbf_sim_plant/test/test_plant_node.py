# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Sim plant node in-process: every bad job is refused with one error, the next one runs.

The node runs in a private rclpy Context on a ROS domain of its own (flock'ed by
:func:`pbf_tools.procs.allocate_domain`), with a cheap plant (0.2 mm mesh, 4-layer window).
A peer node in the same SingleThreadedExecutor publishes LayerJobs and counts the frames and
LayerDones; every wait is a bounded ``spin_once`` loop. Frames of one publisher arrive in
order, so a bad job's frames, had there been any, would come before the valid job's.
"""

from contextlib import closing
import hashlib
from pathlib import Path
import re

import numpy as np
from pbf_core import jobfile
from pbf_core.geometry import make_part
from pbf_core.scanpath import part_grid, plan_layer, ScanParams
from pbf_interfaces.msg import FrameRequest, LayerDone, LayerJob, MeltPoolFrame
from pbf_sim_plant.node import SimPlant
from pbf_tools import qos
from pbf_tools.conversions import grid_to_msg
from pbf_tools.testing import private_domain, record_log, RosHarness
import pytest

pytestmark = pytest.mark.ros

PART = make_part('prism', layer_thickness=0.04)
SCAN = ScanParams(voxel_size=0.5, grid_margin=1.0)
GRID = part_grid(PART, 0.5, 1.0)


class Harness(RosHarness):
    """A private context with the plant and a peer that feeds jobs and counts its output."""

    def __init__(self, domain_id: int, **params) -> None:
        super().__init__(domain_id, 'plant_test_peer', spin_timeout=30.0)
        self.frames = []
        self.done = []
        self.job_pub = self.peer.create_publisher(LayerJob, 'pbf/job', qos.LATCHED_QOS)
        self.peer.create_subscription(
            MeltPoolFrame, 'pbf/melt_pool',
            lambda m: self.frames.append((m.layer, m.sample, m.image.width, m.image.height)),
            qos.STREAM_QOS)
        self.peer.create_subscription(LayerDone, 'pbf/layer_done', self.done.append,
                                      qos.LATCHED_SUB_QOS)
        self.plant = self.node(SimPlant, mesh_size=0.2, window_layers=4,
                               wait_for_subscribers=1, wait_timeout=10.0, **params)
        self.log = record_log(self.plant)

    def refused(self, msg: LayerJob) -> str:
        """Publish a bad job; return the one error line the plant logs for it."""
        n = len(self.log.errors())
        self.job_pub.publish(msg)
        assert self.spin_until(lambda: len(self.log.errors()) > n), 'the job was not refused'
        errors = self.log.errors()[n:]
        assert len(errors) == 1, errors
        assert len(errors[0].splitlines()) == 1
        return errors[0]

    def runs(self, msg: LayerJob, num_samples: int) -> None:
        """Publish a valid job; check its frames and LayerDone (and nothing else) arrive."""
        f0, d0, e0 = len(self.frames), len(self.done), len(self.log.errors())
        self.job_pub.publish(msg)
        assert self.spin_until(lambda: len(self.done) > d0 and
                               len(self.frames) - f0 >= num_samples, timeout=60.0), \
            f'{len(self.frames) - f0} frames, {len(self.done) - d0} LayerDone'
        # Frames published before the LayerDone are all in by now (one reliable writer per
        # topic, but two topics): spin a little more to catch any extra frame.
        self.spin_until(lambda: False, timeout=0.2)
        frames = self.frames[f0:]
        assert [f[:2] for f in frames] == [(msg.layer, k) for k in range(num_samples)]
        assert all(f[2:] == (64, 64) for f in frames)
        assert [(d.layer, d.samples_sent, d.job_sha256) for d in self.done[d0:]] == \
            [(msg.layer, num_samples, msg.sha256)]
        assert self.log.errors()[e0:] == []


@pytest.fixture
def harness(monkeypatch):
    with private_domain(monkeypatch) as lock, closing(Harness(lock.domain_id)) as h:
        yield h


def write_job(directory: Path, layer: int, power: float = 250.0, max_power: float = 350.0,
              name=None, delays=None):
    """Write the prism's job of ``layer`` at a constant power; return (LayerJob, N_t)."""
    plan = plan_layer(PART, layer, SCAN, GRID)
    path = directory / (name or f'scan_{layer}.xml')
    sha = jobfile.write_job(plan, np.full(GRID.num_voxels, power), path, lookup='forward',
                            nominal_power=min(power, 250.0), min_power=150.0,
                            max_power=max_power, delays=delays)
    return job_msg(layer, path, sha, plan.num_samples), plan.num_samples


def job_msg(layer: int, path: Path, sha: str, num_samples: int) -> LayerJob:
    return LayerJob(layer=layer, job_path=str(path), sha256=sha, num_samples=num_samples,
                    sample_rate=2000.0, grid=grid_to_msg(GRID))


def rewrite(msg: LayerJob, data: bytes, name: str) -> LayerJob:
    """Write ``data`` beside the job of ``msg``; return a LayerJob with its right hash."""
    path = Path(msg.job_path).with_name(name)
    path.write_bytes(data)
    return job_msg(msg.layer, path, hashlib.sha256(data).hexdigest(), msg.num_samples)


def bad_job(kind: str, directory: Path, layer: int) -> (LayerJob, str):
    """Return a LayerJob the plant must refuse, and a pattern its error line must match."""
    good, _ = write_job(directory, layer, name=f'good_{kind}.xml')
    data = Path(good.job_path).read_bytes()
    if kind == 'missing':
        msg = job_msg(layer, directory / 'nowhere.xml', good.sha256, good.num_samples)
        return msg, 'cannot read'
    if kind == 'garbage':
        return rewrite(good, b'\x00\xffnot a job', 'garbage.xml'), 'not well-formed XML'
    if kind == 'truncated':
        return rewrite(good, data[:len(data) // 2], 'truncated.xml'), 'not well-formed XML'
    if kind == 'sha_mismatch':
        good.sha256 = hashlib.sha256(b'another file').hexdigest()
        return good, 'SHA-256 of .* is [0-9a-f]{64}, the LayerJob says'
    if kind == 'empty_sha':
        good.sha256 = ''
        return good, r'the LayerJob says \(empty\)'
    if kind == 'strict':
        n = int(re.search(rb'<NumSegments>(\d+)</NumSegments>', data).group(1))
        bad = data.replace(b'<NumSegments>%d</NumSegments>' % n,
                           b'<NumSegments>%d</NumSegments>' % (n + 1), 1)
        return rewrite(good, bad, 'strict.xml'), 'NumSegments'
    if kind == 'power_range':
        msg, _ = write_job(directory, layer, power=450.0, max_power=500.0, name='hot.xml')
        return msg, r'450(\.0)? W is outside the laser range \[0(\.0)?, 400(\.0)?\] W'
    if kind == 'wrong_layer':
        other, _ = write_job(directory, layer + 1, name='other_layer.xml')
        other.layer = layer
        return other, f'is for layer {layer + 1}'
    raise AssertionError(kind)


@pytest.mark.parametrize('kind', ['missing', 'garbage', 'truncated', 'sha_mismatch',
                                  'empty_sha', 'strict', 'power_range', 'wrong_layer'])
def test_bad_job_refused_then_next_job_runs(harness, tmp_path, kind):
    msg, pattern = bad_job(kind, tmp_path, 1)
    line = harness.refused(msg)
    assert line.startswith('job for layer 1 refused: ')
    assert re.search(pattern, line), line
    assert harness.frames == [] and harness.done == []
    assert harness.plant.run_layers == set()
    good, n = write_job(tmp_path, 1)
    harness.runs(good, n)


def test_layer_already_run_ignored_then_next_job_runs(harness, tmp_path):
    job0, n0 = write_job(tmp_path, 0)
    harness.runs(job0, n0)
    frames = len(harness.frames)
    harness.job_pub.publish(job0)           # a restarted bridge publishes its last job again
    line = 'job for layer 0 ignored: that layer was already run'
    assert harness.spin_until(lambda: harness.log.find('info', line))
    assert len(harness.frames) == frames and len(harness.done) == 1
    assert harness.log.errors() == []
    job1, n1 = write_job(tmp_path, 1)
    harness.runs(job1, n1)
    assert harness.plant.run_layers == {0, 1}


def test_job_bytes_of_the_message_are_run_without_the_file(harness, tmp_path):
    """A plant on another computer than the bridge gets the job's bytes, not its file."""
    job, n = write_job(tmp_path, 0)
    data = Path(job.job_path).read_bytes()
    Path(job.job_path).unlink()
    job.job_data = data
    harness.runs(job, n)
    bad = job_msg(1, tmp_path / 'nowhere.xml', job.sha256, n)
    bad.job_data = data[:-10]               # bytes that are not the job the hash names
    assert re.search('refused: SHA-256 of the job bytes of the LayerJob', harness.refused(bad))


def test_frames_of_the_last_layer_are_sent_again_on_request(harness, tmp_path):
    job, n = write_job(tmp_path, 0)
    harness.runs(job, n)
    first = list(harness.frames)
    pub = harness.peer.create_publisher(FrameRequest, 'pbf/frame_request', qos.LATCHED_QOS)
    want = [3, 7, n - 1]
    pub.publish(FrameRequest(layer=0, job_sha256=job.sha256, samples=want))
    assert harness.spin_until(lambda: len(harness.frames) >= len(first) + len(want))
    assert harness.frames[len(first):] == [first[k] for k in want]
    pub.publish(FrameRequest(layer=0, job_sha256='another job', samples=[1]))
    assert harness.spin_until(lambda: harness.log.find('warning', 'not answered'))
    assert len(harness.frames) == len(first) + len(want)


def test_a_restarted_plant_resumes_from_its_state(monkeypatch, tmp_path):
    """With state_dir, a layer finished before a restart is not run again; the next one is."""
    state = tmp_path / 'state'
    job0, n0 = write_job(tmp_path, 0)
    job1, n1 = write_job(tmp_path, 1)
    with private_domain(monkeypatch) as lock:
        with closing(Harness(lock.domain_id, state_dir=str(state))) as h:
            h.runs(job0, n0)
        assert (state / 'plant_state.npz').is_file()
        with closing(Harness(lock.domain_id, state_dir=str(state))) as h:
            assert h.plant.state.layer == 1
            h.job_pub.publish(job0)
            assert h.spin_until(lambda: h.log.find('info', 'job for layer 0 ignored'))
            h.runs(job1, n1)
            assert h.done[0].layer == 1


def test_job_without_scanner_delays_runs_with_one_warning(harness, tmp_path):
    job, n = write_job(tmp_path, 0, delays=dict.fromkeys(jobfile.DELAY_FIELDS, 0.0))
    harness.runs(job, n)
    warned = harness.log.find('warning', 'turnarounds have the laser off')
    assert len(warned) == 1 and 'layer 0: 99 of 99' in warned[0], warned
    job, n = write_job(tmp_path, 1)              # default delays: no warning
    harness.runs(job, n)
    assert len(harness.log.find('warning', 'turnarounds')) == 1


def test_absorptivity_parameters_reach_the_plant(harness):
    from pbf_core import plant, render
    node = harness.node(SimPlant, mesh_size=0.2, window_layers=4,
                        absorptivity_curve='150:0.30, 250:0.40,350:0.5')
    cfg = node.config
    assert cfg.absorptivity_curve == ((150.0, 0.3), (250.0, 0.4), (350.0, 0.5))
    # absorbed: u eta(u), whatever the constant absorptivity (0.35)
    assert cfg.absorptivity * cfg.effective_power(200.0) == pytest.approx(200.0 * 0.35,
                                                                          rel=1e-12)
    # the default: the calibration to the paper's machine
    assert harness.plant.config.absorptivity_curve == plant.PAPER_MACHINE_CURVE
    # an empty curve: the constant absorptivity, in the pool's source as in the mesh
    node = harness.node(SimPlant, mesh_size=0.2, window_layers=4, absorptivity=0.4,
                        absorptivity_curve='')
    assert node.config.absorptivity_curve is None
    assert node.config.absorptivity == node.config.render.pool.absorptivity == 0.4
    assert node.config.effective_power(200.0) == 200.0
    # an absorptivity the curve would silently override is refused
    with pytest.raises(ValueError, match='absorptivity 0.4 has no effect'):
        harness.node(SimPlant, absorptivity=0.4)
    # the camera's aperture: exposure relative to the calibrated one
    node = harness.node(SimPlant, mesh_size=0.2, window_layers=4, exposure_scale=12.0)
    base = harness.plant.config.render.camera.exposure
    assert node.config.render.camera.exposure == pytest.approx(12.0 * base, rel=1e-12)
    assert base == pytest.approx(render.DEFAULT_EXPOSURE, rel=1e-12)
    from rclpy.exceptions import InvalidParameterValueException
    with pytest.raises(InvalidParameterValueException, match='exposure_scale out of range'):
        harness.node(SimPlant, exposure_scale=0.0)
    with pytest.raises(ValueError, match="'P:eta' pairs"):
        harness.node(SimPlant, absorptivity_curve='150=0.3')
    with pytest.raises(ValueError, match='strictly increasing'):
        harness.node(SimPlant, absorptivity_curve='250:0.3,150:0.35')
