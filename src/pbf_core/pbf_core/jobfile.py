"""America Makes SCAN XML job files (schema 2020-03-23): writer, safe reader, sampling.

Writer: power look-up
---------------------
:func:`build_job` turns a per-voxel power table ``u_s`` into per-segment powers with the
same look-up as the core's P (:func:`pbf_core.operators.lookup_operator`). The laser power is
a zero-order hold of ``u_t = P u_s`` at the camera instants: over the stretch of marked path
between samples ``p(n)`` and ``p(n + 1)`` the power is ``u_t(n)``, that is ``u_s`` of the
voxel of ``p(n)`` (``lookup='backward'``) or of ``p(n + 1)`` (``'forward'``). Each marked
vector is therefore split where it crosses into a new voxel *as seen by the look-up*: at the
first sample past a voxel boundary (backward) or at the last sample before it (forward).
After the last sample ``p(N_t)`` the power of its own voxel is held to the end of the mark.
An interval between two samples that contains a jump gives its power to the mark pieces on
both sides. Table entries that are NaN take the nominal power; powers are quantised to
``power_resolution`` (default 0.1 W) and every distinct level becomes one SegmentStyle
(``ID`` ``p<power>``, e.g. ``p250.3``). Jumps are segments of the zero-power style ``jump``.
Two velocity profiles are written: ``mark`` (scan speed) and ``jump`` (jump speed), both
with the scanner and laser delays (:data:`DEFAULT_DELAYS` unless given).

Paths: one ``Path`` (Type hatch) holds all hatch vectors in order, with jump segments between
tracks; each contour is its own ``Path`` (Type contour). Segment IDs are 0-based per path.
Coordinates are written with Python's shortest round-trip ``repr``, so reading back gives
the same floats bit for bit; powers round-trip exactly at the stated resolution.

Reader
------
:func:`read_job` parses with lxml (no DTD loading, no entity expansion, no network; a
DOCTYPE is itself reported) and checks what a machine must not run: SegStyle references to
no SegmentStyle, Segments without End (or End without finite X and Y), NumSegments that
disagree with the segments, several paths packed into one Path element, powers outside the
laser's range, velocity profile references to no VelocityProfile. In strict mode it raises
:class:`JobFileError` (message names element and line); in lenient mode it returns the job it
could read with ``job.problems``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import hashlib
import math
import os
import tempfile
from typing import Dict, List, Optional, Sequence, Tuple, Union
from xml.sax.saxutils import escape

from lxml import etree
import numpy as np

from .scanpath import KIND_CONTOUR, LayerPlan, mark_runs, sample_marks

__all__ = ['SCHEMA_VERSION', 'POWER_RESOLUTION', 'LOOKUP_MODES', 'JUMP_STYLE', 'DELAY_FIELDS',
           'DEFAULT_DELAYS', 'DELAY_HELP', 'JobFileError', 'Problem', 'VelocityProfile',
           'SegmentStyle', 'JobPath', 'JobSegments', 'ScanJob', 'JobSamples', 'build_job',
           'render_job', 'save_job', 'write_job', 'read_job', 'read_job_bytes', 'job_samples',
           'job_summary', 'atomic_write']

SCHEMA_VERSION = '2020-03-23'
POWER_RESOLUTION = 0.1
"""Default power resolution of the written SegmentStyles [W]."""
LOOKUP_MODES = ('backward', 'forward')
JUMP_STYLE = 'jump'
MARK_PROFILE = 'mark'
JUMP_PROFILE = 'jump'

_POINT_TOL = 1e-9
_MAX_LISTED = 6
_PRIORITY = {name: k for k, name in enumerate(
    ('xml', 'Layer', 'Path', 'SegStyle', 'Segment', 'End', 'NumSegments', 'Power',
     'VelocityProfileID'))}


class JobFileError(ValueError):
    """A job file a machine must not run (strict reader) or that cannot be parsed.

    Attributes
    ----------
    problems : list of Problem
        The errors found, in document order.
    """

    def __init__(self, problems: Sequence['Problem'], source: str = '') -> None:
        self.problems = list(problems)
        head = f'{source}: ' if source else ''
        # Structural errors first: they say most about why a machine must not run the file.
        first = sorted(self.problems, key=lambda p: _PRIORITY.get(p.element, len(_PRIORITY)))
        shown = '; '.join(str(p) for p in first[:_MAX_LISTED])
        more = len(self.problems) - _MAX_LISTED
        tail = f'; and {more} more' if more > 0 else ''
        super().__init__(f'{head}job file rejected ({len(self.problems)} error'
                         f'{"s" if len(self.problems) != 1 else ""}): {shown}{tail}')


@dataclass(frozen=True)
class Problem:
    """One finding of the reader: ``severity`` is ``'error'`` or ``'warning'``."""

    severity: str
    element: str
    line: Optional[int]
    message: str

    def __str__(self) -> str:
        where = f'line {self.line}' if self.line is not None else 'line ?'
        return f'{where}: <{self.element}> {self.message}'


DELAY_FIELDS = ('laser_on_delay', 'laser_off_delay', 'jump_delay', 'mark_delay',
                'polygon_delay')
"""Delay fields of a :class:`VelocityProfile`, in the ALSAM element order."""
_DELAY_TAGS = ('LaserOnDelay', 'LaserOffDelay', 'JumpDelay', 'MarkDelay', 'PolygonDelay')

DELAY_HELP = {'laser_on_delay': 'LaserOnDelay: laser on after a mark starts',
              'laser_off_delay': 'LaserOffDelay: laser off after a mark ends',
              'jump_delay': 'JumpDelay: wait after a jump, laser off',
              'mark_delay': 'MarkDelay: wait after the last mark of a polyline',
              'polygon_delay': 'PolygonDelay: wait between chained marks, laser on'}
"""One line on each delay of :data:`DELAY_FIELDS` (parameter and option help)."""

DEFAULT_DELAYS = {'laser_on_delay': 100.0, 'laser_off_delay': 100.0, 'jump_delay': 200.0,
                  'mark_delay': 100.0, 'polygon_delay': 50.0}
"""Scanner and laser delays [us] the project's jobs carry by default.

Representative of a tuned galvanometer head of 20 mm aperture at these speeds (tracking error
~0.1-0.2 ms): laser on and off delays equal (the laser marks each vector exactly), a mark
delay of about the tracking error, a jump delay for the short hatch-to-hatch jumps of about
twice it. They are not the paper's (it gives none). What they do in the plant: between two
hatch tracks the laser is off for ``mark_delay + jump time + jump_delay`` (356 us for the
prism's 0.11 mm jumps at 2000 mm/s), which lets the previous track's heat spread about a
hatch spacing (``sqrt(4 alpha t)`` = 92 um) before the next track passes. With no delays
(56 us) the new track runs into the previous one's still-hot end, a regime the plant's
mesh-plus-moving-source split does not resolve: docs/design-notes.md, "Scanner delays".
"""


@dataclass(frozen=True)
class VelocityProfile:
    """A VelocityProfile: velocity [mm/s] and the scanner and laser delays [us].

    The delays mean what they mean on a SCANLAB RTC board (the ALSAM schema gives them in
    microseconds): the laser switches on ``laser_on_delay`` after a mark starts and off
    ``laser_off_delay`` after it ends; ``mark_delay`` is waited after the last mark of a
    polyline, ``jump_delay`` after a jump (laser off), ``polygon_delay`` between two chained
    marks (laser on). ``JumpDelay`` is optional on reading (the 2020-03-23 files written by
    some tools, the fixture among them, have none); it is always written.
    """

    profile_id: str
    velocity: float
    mode: str = '1'
    laser_on_delay: float = 0.0
    laser_off_delay: float = 0.0
    mark_delay: float = 0.0
    polygon_delay: float = 0.0
    jump_delay: float = 0.0


@dataclass(frozen=True)
class SegmentStyle:
    """A SegmentStyle with its (first) Traveler; ``power`` [W], NaN when unreadable."""

    style_id: str
    velocity_profile_id: str
    power: float
    laser_mode: str = '1'
    traveler_id: str = '1'
    sync_delay: float = 0.0
    spot_size: float = 0.0


@dataclass
class JobPath:
    """One scan path: a start point and chained segments ``start -> ends[0] -> ends[1] ...``.

    Attributes
    ----------
    kind : str
        Path Type, ``'hatch'`` or ``'contour'``.
    start : numpy.ndarray, shape (2,)
    ends : numpy.ndarray, shape (n, 2)
    styles : list of str
        SegStyle of each segment.
    tag : str
    num_segments : int or None
        NumSegments as declared in the file (None if absent or unreadable).
    skywriting_mode : str
    segment_ids : list of str
    line : int or None
        Source line of the path's first element (reader only).
    trajectory_id : str
    """

    kind: str
    start: np.ndarray
    ends: np.ndarray
    styles: List[str]
    tag: str = 'part'
    num_segments: Optional[int] = None
    skywriting_mode: str = '0'
    segment_ids: List[str] = field(default_factory=list)
    line: Optional[int] = None
    trajectory_id: str = '0'


@dataclass(frozen=True)
class JobSegments:
    """All segments of a job flattened in execution order.

    ``power`` [W] is NaN for unknown styles, ``velocity`` [mm/s] NaN for unknown profiles;
    ``jump`` marks zero-power segments; ``path`` is the index into ``ScanJob.paths``;
    ``delays`` [us], shape ``(n, 5)``, the columns of :data:`DELAY_FIELDS` of each segment's
    velocity profile (NaN for unknown profiles; None: all zero).
    """

    starts: np.ndarray
    ends: np.ndarray
    power: np.ndarray
    velocity: np.ndarray
    jump: np.ndarray
    path: np.ndarray
    styles: List[str]
    delays: Optional[np.ndarray] = None

    def delay(self, name: str) -> np.ndarray:
        """One column of ``delays`` [us] by its :data:`DELAY_FIELDS` name."""
        if name not in DELAY_FIELDS:
            raise ValueError(f'unknown delay {name!r}; valid: {", ".join(DELAY_FIELDS)}')
        if self.delays is None:
            return np.zeros(len(self.starts))
        return self.delays[:, DELAY_FIELDS.index(name)]

    @property
    def lengths(self) -> np.ndarray:
        """Segment lengths [mm]."""
        return np.hypot(*(self.ends - self.starts).T) if len(self.starts) else np.zeros(0)


@dataclass
class ScanJob:
    """One layer's SCAN job (in memory, as written or as read)."""

    layer_num: int
    layer_thickness: float
    velocity_profiles: Dict[str, VelocityProfile]
    segment_styles: Dict[str, SegmentStyle]
    paths: List[JobPath]
    dosing_factor: float = 1.0
    schema_version: str = SCHEMA_VERSION
    problems: List[Problem] = field(default_factory=list)

    def segments(self) -> JobSegments:
        """Flatten the paths into :class:`JobSegments`."""
        starts, ends, styles, pidx = [], [], [], []
        for k, p in enumerate(self.paths):
            e = np.asarray(p.ends, dtype=float).reshape(-1, 2)
            if len(e) == 0:
                continue
            starts.append(np.vstack([np.asarray(p.start, float).reshape(1, 2), e[:-1]]))
            ends.append(e)
            styles.extend(p.styles)
            pidx.append(np.full(len(e), k, np.int64))
        if not starts:
            z = np.zeros((0, 2))
            return JobSegments(z, z, np.zeros(0), np.zeros(0), np.zeros(0, bool),
                               np.zeros(0, np.int64), [])
        power_of = {k: s.power for k, s in self.segment_styles.items()}
        vel_of = {}
        delay_of = {}
        unknown = (math.nan,) * len(DELAY_FIELDS)
        for k, s in self.segment_styles.items():
            prof = self.velocity_profiles.get(s.velocity_profile_id)
            vel_of[k] = prof.velocity if prof is not None else math.nan
            delay_of[k] = (tuple(getattr(prof, f) for f in DELAY_FIELDS) if prof is not None
                           else unknown)
        power = np.array([power_of.get(s, math.nan) for s in styles], dtype=float)
        velocity = np.array([vel_of.get(s, math.nan) for s in styles], dtype=float)
        delays = np.array([delay_of.get(s, unknown) for s in styles],
                          dtype=float).reshape(-1, len(DELAY_FIELDS))
        return JobSegments(np.concatenate(starts), np.concatenate(ends), power, velocity,
                           power == 0.0, np.concatenate(pidx), styles, delays)

    @property
    def errors(self) -> List[Problem]:
        """Problems of severity ``'error'``."""
        return [p for p in self.problems if p.severity == 'error']


# ----------------------------------------------------------------------------- writer

def _decimals(resolution: float) -> int:
    return max(0, int(math.ceil(-math.log10(resolution) - 1e-9)))


def _levels(plan: LayerPlan, power_table: np.ndarray, lookup: str, nominal_power: float,
            min_power: float, max_power: float, resolution: float) -> np.ndarray:
    """Quantised power level (integer multiples of ``resolution``) of each sample interval."""
    if lookup not in LOOKUP_MODES:
        raise ValueError(f'lookup must be one of {LOOKUP_MODES}, got {lookup!r}')
    if not (resolution > 0 and math.isfinite(resolution)):
        raise ValueError(f'power_resolution must be > 0, got {resolution!r}')
    if not (0.0 <= min_power <= nominal_power <= max_power and math.isfinite(max_power)):
        raise ValueError('need 0 <= min_power <= nominal_power <= max_power, got '
                         f'{min_power!r}, {nominal_power!r}, {max_power!r}')
    table = np.asarray(power_table, dtype=float).ravel()
    if table.size != plan.grid.num_voxels:
        raise ValueError(f'power table has {table.size} entries, the grid has '
                         f'{plan.grid.num_voxels} voxels ({plan.grid.ny} x {plan.grid.nx})')
    table = np.where(np.isnan(table), nominal_power, table)
    bad = ~np.isfinite(table) | (table < min_power) | (table > max_power)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f'power table entry {i} = {table[i]!r} W is outside '
                         f'[{min_power}, {max_power}] W ({int(bad.sum())} such entries)')
    lo = math.ceil(min_power / resolution - 1e-9)
    hi = math.floor(max_power / resolution + 1e-9)
    q = np.clip(np.rint(table / resolution).astype(np.int64), lo, hi)
    vox = plan.voxel
    if lookup == 'backward':
        return q[vox]
    return np.concatenate([q[vox[1:]], q[vox[-1:]]])


def build_job(plan: LayerPlan, power_table: np.ndarray, *, lookup: str = 'backward',
              nominal_power: float = 250.0, min_power: float = 0.0, max_power: float = 400.0,
              power_resolution: float = POWER_RESOLUTION, dosing_factor: float = 1.0,
              spot_size: float = 0.0, tag: str = 'part',
              delays: Optional[Dict[str, float]] = None) -> ScanJob:
    """Build the SCAN job of one layer from its plan and a per-voxel power table.

    Parameters
    ----------
    plan : LayerPlan
        From :func:`pbf_core.scanpath.plan_layer`.
    power_table : array_like, shape (num_voxels,) or (ny, nx)
        ``u_s`` [W], row-major; NaN means nominal power.
    lookup : {'backward', 'forward'}
        One-step look-up, as in P.
    nominal_power, min_power, max_power : float
        [W]; every power written lies in ``[min_power, max_power]``.
    power_resolution : float
        Quantisation step of the written powers [W].
    dosing_factor, spot_size : float
        Written as given (Header DosingFactor, Traveler SpotSize [mm]).
    tag : str
        Path Tag.
    delays : dict, optional
        Any of :data:`DELAY_FIELDS` for both velocity profiles [us] (see
        :class:`VelocityProfile`); those not given are :data:`DEFAULT_DELAYS`.

    Returns
    -------
    ScanJob

    Raises
    ------
    ValueError
        For a table of the wrong size, an infinite or out-of-range power, or bad options.
    """
    delays = {**DEFAULT_DELAYS, **(delays or {})}
    unknown = set(delays) - set(DELAY_FIELDS)
    if unknown:
        raise ValueError(f'unknown delays {sorted(unknown)}; valid: {", ".join(DELAY_FIELDS)}')
    for name, d in delays.items():
        if not (math.isfinite(float(d)) and float(d) >= 0):
            raise ValueError(f'{name} must be a finite delay >= 0 us, got {d!r}')
    delays = {k: float(d) for k, d in delays.items()}
    prm = plan.params
    profiles = {MARK_PROFILE: VelocityProfile(MARK_PROFILE, float(prm.speed), **delays),
                JUMP_PROFILE: VelocityProfile(JUMP_PROFILE, float(prm.jump_speed), **delays)}
    styles = {JUMP_STYLE: SegmentStyle(JUMP_STYLE, JUMP_PROFILE, 0.0, spot_size=spot_size)}
    job = ScanJob(plan.layer, plan.layer_thickness, profiles, styles, [],
                  dosing_factor=dosing_factor)
    vec = plan.vectors
    m = len(vec.starts)
    if m == 0:
        return job
    w = _levels(plan, power_table, lookup, nominal_power, min_power, max_power,
                power_resolution)
    s = plan.samples
    lengths = vec.lengths
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    # Break points: samples where the held power changes, strictly inside their vector.
    n = np.flatnonzero(w[1:] != w[:-1]) + 1
    off = s.arc[n] - cum[s.vector[n]]
    inner = (off > _POINT_TOL) & (off < lengths[s.vector[n]] - _POINT_TOL)
    n = n[inner]
    key_vec = np.concatenate([np.arange(m), s.vector[n]])
    key_arc = np.concatenate([cum[:-1], s.arc[n]])
    pts = np.concatenate([vec.starts, s.positions[n]])
    order = np.lexsort((key_arc, key_vec))
    p_vec, p_arc0, p_start = key_vec[order], key_arc[order], pts[order]
    last = np.concatenate([p_vec[1:] != p_vec[:-1], [True]])
    p_end = np.where(last[:, None], vec.ends[p_vec], np.roll(p_start, -1, axis=0))
    p_arc1 = np.where(last, cum[p_vec + 1], np.roll(p_arc0, -1))
    idx = np.clip(np.searchsorted(s.arc, 0.5 * (p_arc0 + p_arc1), side='right') - 1,
                  0, len(w) - 1)
    level = w[idx]
    dec = _decimals(power_resolution)
    names = {}
    for lv in np.unique(level).tolist():
        power = round(lv * power_resolution, dec)
        sid = f'p{power:.{dec}f}'
        names[lv] = sid
        styles[sid] = SegmentStyle(sid, MARK_PROFILE, power, spot_size=spot_size)
    # A jump precedes a piece whose start is not the previous piece's end (same path).
    p_path = vec.path_index[p_vec]
    p_kind = vec.kinds[p_vec]
    first_of_path = np.concatenate([[True], p_path[1:] != p_path[:-1]])
    gap = np.concatenate([[False], np.hypot(*(p_start[1:] - p_end[:-1]).T) > _POINT_TOL])
    jump_before = gap & ~first_of_path
    path_starts = np.flatnonzero(first_of_path)
    path_stops = np.concatenate([path_starts[1:], [len(p_vec)]])
    for a, b in zip(path_starts.tolist(), path_stops.tolist()):
        jb = jump_before[a:b]
        count = (b - a) + int(jb.sum())
        ends = np.empty((count, 2))
        seg_styles = [''] * count
        pos = np.arange(b - a) + np.cumsum(jb)
        ends[pos] = p_end[a:b]
        jpos = pos[jb] - 1
        ends[jpos] = p_start[a:b][jb]
        for k, lv in zip(pos.tolist(), level[a:b].tolist()):
            seg_styles[k] = names[lv]
        for k in jpos.tolist():
            seg_styles[k] = JUMP_STYLE
        kind = 'contour' if p_kind[a] == KIND_CONTOUR else 'hatch'
        job.paths.append(JobPath(kind, p_start[a].copy(), ends, seg_styles, tag=tag,
                                 num_segments=count,
                                 segment_ids=[str(i) for i in range(count)]))
    return job


_SEGMENT = ('      <Segment>\n        <SegmentID>%s</SegmentID>\n        <SegStyle>%s</SegStyle>\n'
            '        <End>\n          <X>%r</X>\n          <Y>%r</Y>\n        </End>\n'
            '      </Segment>\n')


def render_job(job: ScanJob) -> bytes:
    """Serialise a :class:`ScanJob` to SCAN XML bytes (UTF-8)."""
    out = ['<?xml version="1.0" encoding="UTF-8"?>\n<Layer>\n  <Header>\n',
           f'    <AmericaMakesSchemaVersion>{escape(job.schema_version)}'
           '</AmericaMakesSchemaVersion>\n',
           f'    <LayerNum>{int(job.layer_num)}</LayerNum>\n',
           f'    <LayerThickness>{float(job.layer_thickness)!r}</LayerThickness>\n',
           f'    <DosingFactor>{float(job.dosing_factor)!r}</DosingFactor>\n  </Header>\n',
           '  <VelocityProfileList>\n']
    for vp in job.velocity_profiles.values():
        out.append(f'    <VelocityProfile>\n      <ID>{escape(vp.profile_id)}</ID>\n'
                   f'      <Velocity>{float(vp.velocity)!r}</Velocity>\n'
                   f'      <Mode>{escape(vp.mode)}</Mode>\n'
                   f'      <LaserOnDelay>{float(vp.laser_on_delay)!r}</LaserOnDelay>\n'
                   f'      <LaserOffDelay>{float(vp.laser_off_delay)!r}</LaserOffDelay>\n'
                   f'      <JumpDelay>{float(vp.jump_delay)!r}</JumpDelay>\n'
                   f'      <MarkDelay>{float(vp.mark_delay)!r}</MarkDelay>\n'
                   f'      <PolygonDelay>{float(vp.polygon_delay)!r}</PolygonDelay>\n'
                   '    </VelocityProfile>\n')
    out.append('  </VelocityProfileList>\n  <SegmentStyleList>\n')
    for st in job.segment_styles.values():
        out.append(f'    <SegmentStyle>\n      <ID>{escape(st.style_id)}</ID>\n'
                   f'      <VelocityProfileID>{escape(st.velocity_profile_id)}'
                   '</VelocityProfileID>\n'
                   f'      <LaserMode>{escape(st.laser_mode)}</LaserMode>\n'
                   f'      <Traveler>\n        <ID>{escape(st.traveler_id)}</ID>\n'
                   f'        <SyncDelay>{float(st.sync_delay)!r}</SyncDelay>\n'
                   f'        <Power>{float(st.power)!r}</Power>\n'
                   f'        <SpotSize>{float(st.spot_size)!r}</SpotSize>\n'
                   '      </Traveler>\n    </SegmentStyle>\n')
    out.append('  </SegmentStyleList>\n  <TrajectoryList>\n    <Trajectory>\n'
               '      <TrajectoryID>0</TrajectoryID>\n'
               '      <PathProcessingMode>sequential</PathProcessingMode>\n')
    for p in job.paths:
        ends = np.asarray(p.ends, dtype=float).reshape(-1, 2)
        ids = p.segment_ids if len(p.segment_ids) == len(ends) else range(len(ends))
        sx, sy = (float(v) for v in np.asarray(p.start, dtype=float).ravel())
        out.append(f'    <Path>\n      <Type>{escape(p.kind)}</Type>\n'
                   f'      <Tag>{escape(p.tag)}</Tag>\n'
                   f'      <NumSegments>{len(ends)}</NumSegments>\n'
                   f'      <SkyWritingMode>{escape(p.skywriting_mode)}</SkyWritingMode>\n'
                   f'      <Start>\n        <X>{sx!r}</X>\n        <Y>{sy!r}</Y>\n'
                   '      </Start>\n')
        out.append(''.join(map(_SEGMENT.__mod__,
                               zip(ids, p.styles, ends[:, 0].tolist(), ends[:, 1].tolist()))))
        out.append('    </Path>\n')
    out.append('    </Trajectory>\n  </TrajectoryList>\n</Layer>\n')
    return ''.join(out).encode('utf-8')


def atomic_write(path: Union[str, os.PathLike], data: bytes, chunk_size: int = 1 << 20) -> str:
    """Write ``data`` to ``path`` atomically and return its SHA-256 (hex).

    The bytes go to a temporary file in the same directory, which is fsynced and then
    renamed over ``path`` (``os.replace``); the directory is fsynced after the rename. If
    anything fails before the rename, the temporary file is removed and ``path`` keeps its
    old content (or stays absent): a reader never sees a partial file.
    """
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=f'.{os.path.basename(path)}.', suffix='.tmp',
                               dir=directory)
    try:
        try:
            os.fchmod(fd, 0o644)
            view = memoryview(data)
            while len(view):
                written = os.write(fd, view[:chunk_size])
                view = view[written:]
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    try:
        dfd = os.open(directory, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        pass
    else:
        try:
            os.fsync(dfd)
        except OSError:  # pragma: no cover
            pass
        finally:
            os.close(dfd)
    return hashlib.sha256(data).hexdigest()


def read_job_bytes(path: Union[str, os.PathLike], sha256: str, require_sha: bool = True,
                   data: Optional[bytes] = None) -> bytes:
    """Return the bytes of a job, checked against the SHA-256 its LayerJob names.

    Parameters
    ----------
    path : path-like
        The job file (``LayerJob.job_path``), read when ``data`` is empty.
    sha256 : str
        Hex digest the LayerJob gives (``LayerJob.sha256``).
    require_sha : bool
        Whether an empty ``sha256`` is a mismatch too (else it is not checked).
    data : bytes, optional
        The job's bytes as the LayerJob carries them (``LayerJob.job_data``): a node on
        another computer than the bridge cannot read ``path``. Empty or None: read ``path``.

    Raises
    ------
    ValueError
        ``cannot read PATH: ...`` or ``SHA-256 of PATH is ..., the LayerJob says ...`` (of
        ``the job bytes of the LayerJob (NAME)`` for ``data``).
    """
    if data:
        where = f'the job bytes of the LayerJob ({os.path.basename(os.fspath(path))})'
    else:
        where = os.fspath(path)
        try:
            with open(path, 'rb') as f:
                data = f.read()
        except OSError as exc:
            raise ValueError(f'cannot read {where}: {exc}') from None
    sha = hashlib.sha256(data).hexdigest()
    if (sha256 or require_sha) and sha != sha256:
        raise ValueError(f'SHA-256 of {where} is {sha}, the LayerJob says '
                         f'{sha256 or "(empty)"}')
    return bytes(data)


def save_job(job: ScanJob, path: Union[str, os.PathLike]) -> str:
    """Render ``job`` and write it atomically to ``path``; return the SHA-256 of the bytes."""
    return atomic_write(path, render_job(job))


def write_job(plan: LayerPlan, power_table: np.ndarray, path: Union[str, os.PathLike],
              **options) -> str:
    """Build (:func:`build_job`, same keyword options) and write one layer's job file.

    Returns
    -------
    str
        SHA-256 (hex) of the bytes written.
    """
    return save_job(build_job(plan, power_table, **options), path)


# ----------------------------------------------------------------------------- reader

def _parser() -> etree.XMLParser:
    return etree.XMLParser(resolve_entities=False, no_network=True, load_dtd=False,
                           dtd_validation=False, huge_tree=False, remove_pis=True)


class _Reader:
    """Collects problems while walking the element tree."""

    def __init__(self, power_range: Optional[Tuple[float, float]]) -> None:
        self.problems: List[Problem] = []
        self.power_range = power_range

    def add(self, severity: str, el, message: str, element: Optional[str] = None) -> None:
        name = element or (el.tag if el is not None and isinstance(el.tag, str) else '?')
        line = el.sourceline if el is not None else None
        self.problems.append(Problem(severity, name, line, message))

    def error(self, el, message: str, element: Optional[str] = None) -> None:
        self.add('error', el, message, element)

    def warn(self, el, message: str, element: Optional[str] = None) -> None:
        self.add('warning', el, message, element)

    @staticmethod
    def children(el) -> list:
        return [c for c in el if isinstance(c.tag, str)]

    def text(self, parent, tag: str, required: bool = True) -> Tuple[Optional[str], object]:
        child = parent.find(tag)
        if child is None:
            if required:
                self.error(parent, f'has no {tag}')
            return None, None
        return (child.text or '').strip(), child

    def number(self, parent, tag: str, required: bool = True,
               default: float = math.nan) -> float:
        txt, child = self.text(parent, tag, required)
        if txt is None:
            return default
        try:
            value = float(txt)
        except ValueError:
            self.error(child, f'{txt!r} is not a number')
            return math.nan
        if not math.isfinite(value):
            self.error(child, f'{txt!r} is not finite')
        return value

    def point(self, el) -> Optional[np.ndarray]:
        x = self.number(el, 'X')
        y = self.number(el, 'Y')
        if not (math.isfinite(x) and math.isfinite(y)):
            return None
        return np.array([x, y])


def _read_header(rd: _Reader, root) -> Tuple[str, int, float, float]:
    header = root.find('Header')
    if header is None:
        rd.error(root, 'has no Header')
        return '', -1, math.nan, math.nan
    version, vel = rd.text(header, 'AmericaMakesSchemaVersion')
    if version is not None and version != SCHEMA_VERSION:
        rd.warn(vel, f'schema version {version!r}, expected {SCHEMA_VERSION!r}')
    num_txt, num_el = rd.text(header, 'LayerNum')
    layer = -1
    if num_txt is not None:
        try:
            layer = int(num_txt)
        except ValueError:
            rd.error(num_el, f'{num_txt!r} is not an integer')
    thickness = rd.number(header, 'LayerThickness')
    dosing = rd.number(header, 'DosingFactor', required=False, default=1.0)
    return version or '', layer, thickness, dosing


def _read_profiles(rd: _Reader, root) -> Dict[str, VelocityProfile]:
    profiles: Dict[str, VelocityProfile] = {}
    plist = root.find('VelocityProfileList')
    if plist is None:
        rd.error(root, 'has no VelocityProfileList')
        return profiles
    for el in plist.iterfind('VelocityProfile'):
        pid, _ = rd.text(el, 'ID')
        if pid is None:
            continue
        velocity = rd.number(el, 'Velocity')
        if math.isfinite(velocity) and velocity <= 0:
            rd.error(el, f'{pid!r} has velocity {velocity} <= 0')
        if pid in profiles:
            rd.error(el, f'duplicate ID {pid!r}')
        mode, _ = rd.text(el, 'Mode', required=False)
        delays = {}
        for name, tag in zip(DELAY_FIELDS, _DELAY_TAGS):
            d = rd.number(el, tag, required=False, default=0.0)
            if math.isfinite(d) and d < 0:
                rd.error(el, f'{pid!r} has {tag} {d} < 0 us')
            delays[name] = d
        profiles[pid] = VelocityProfile(pid, velocity, mode or '', **delays)
    return profiles


def _read_styles(rd: _Reader, root, profiles: Dict[str, VelocityProfile]
                 ) -> Dict[str, SegmentStyle]:
    styles: Dict[str, SegmentStyle] = {}
    slist = root.find('SegmentStyleList')
    if slist is None:
        rd.error(root, 'has no SegmentStyleList')
        return styles
    bad_refs: Dict[str, List[object]] = {}
    for el in slist.iterfind('SegmentStyle'):
        sid, _ = rd.text(el, 'ID')
        if sid is None:
            continue
        if sid in styles:
            rd.error(el, f'duplicate ID {sid!r}')
        vpid, vel = rd.text(el, 'VelocityProfileID')
        vpid = vpid or ''
        if vpid not in profiles and vel is not None:
            bad_refs.setdefault(vpid, []).append((vel, sid))
        traveler = el.find('Traveler')
        power = math.nan
        tid, sync, spot = '', 0.0, 0.0
        if traveler is None:
            rd.error(el, f'{sid!r} has no Traveler')
        else:
            power = rd.number(traveler, 'Power')
            tid = rd.text(traveler, 'ID', required=False)[0] or ''
            sync = rd.number(traveler, 'SyncDelay', required=False, default=0.0)
            spot = rd.number(traveler, 'SpotSize', required=False, default=0.0)
            if rd.power_range is not None and math.isfinite(power) and power != 0.0:
                # 0 W is laser off (a jump style), valid whatever the laser's range.
                lo, hi = rd.power_range
                if not lo <= power <= hi:
                    rd.error(traveler.find('Power'), f'of SegmentStyle {sid!r}: {power:g} W is '
                             f'outside the laser range [{lo:g}, {hi:g}] W', 'Power')
            if len(el.findall('Traveler')) > 1:
                rd.warn(el, f'{sid!r} has several Travelers; only the first is used')
        mode = rd.text(el, 'LaserMode', required=False)[0] or ''
        styles[sid] = SegmentStyle(sid, vpid, power, mode, tid, sync, spot)
    for vpid, refs in bad_refs.items():
        first, sid = refs[0]
        what = 'is empty' if vpid == '' else f'{vpid!r} names no VelocityProfile'
        rd.error(first, f'{what} in {len(refs)} SegmentStyle(s) (first {sid!r}): segment '
                 'speed unknown', 'VelocityProfileID')
    return styles


_PATH_FIELDS = ('Type', 'Tag', 'NumSegments', 'SkyWritingMode', 'Start')


def _read_path_element(rd: _Reader, path_el, trajectory_id: str, styles: Dict[str, SegmentStyle],
                       unknown: Dict[str, List[int]]) -> List[JobPath]:
    """Split one Path element into the paths it holds (normally exactly one)."""
    groups: List[dict] = []
    cur: Optional[dict] = None
    for child in rd.children(path_el):
        tag = child.tag
        if tag in _PATH_FIELDS:
            if cur is None or tag in cur or cur['segments']:
                cur = {'segments': [], 'line': child.sourceline}
                groups.append(cur)
            cur[tag] = child
        elif tag == 'Segment':
            if cur is None:
                cur = {'segments': [], 'line': child.sourceline}
                groups.append(cur)
            cur['segments'].append(child)
        else:
            rd.warn(child, 'unknown element in Path, ignored')
    if len(groups) > 1:
        lines = ', '.join(str(g['line']) for g in groups)
        rd.error(path_el, f'holds {len(groups)} paths (path headers at lines {lines}); each '
                 'path must be its own Path element', 'Path')
    if not groups:
        rd.error(path_el, 'is empty', 'Path')
    paths = []
    for g in groups:
        head = g.get('Type') if g.get('Type') is not None else path_el
        ptype = (g['Type'].text or '').strip() if 'Type' in g else ''
        if ptype not in ('hatch', 'contour'):
            rd.warn(head, f'path Type {ptype!r} is not hatch or contour', 'Type')
        start = None
        if 'Start' not in g:
            rd.error(head, 'path has no Start', 'Path')
        else:
            start = rd.point(g['Start'])
        declared = None
        if 'NumSegments' in g:
            txt = (g['NumSegments'].text or '').strip()
            try:
                declared = int(txt)
            except ValueError:
                try:
                    value = float(txt)
                except ValueError:
                    value = math.nan
                if math.isfinite(value) and value == int(value):
                    declared = int(value)
                    rd.warn(g['NumSegments'], f'{txt!r} is not written as an integer')
                else:
                    rd.error(g['NumSegments'], f'{txt!r} is not an integer')
        ends, seg_styles, ids = [], [], []
        for seg in g['segments']:
            sid_txt, _ = rd.text(seg, 'SegmentID', required=False)
            style, style_el = rd.text(seg, 'SegStyle')
            end_el = seg.find('End')
            if end_el is None:
                rd.error(seg, f'{sid_txt or "?"} has no End', 'Segment')
                continue
            end = rd.point(end_el)
            if end is None:
                continue
            if style is not None and style not in styles:
                unknown.setdefault(style, []).append(style_el.sourceline)
            ends.append(end)
            seg_styles.append(style or '')
            ids.append(sid_txt or '')
        if declared is not None and declared != len(g['segments']):
            rd.error(g['NumSegments'], f'says {declared} but the path has '
                     f'{len(g["segments"])} Segment elements', 'NumSegments')
        if start is None:
            continue
        ends_arr = np.array(ends, dtype=float).reshape(-1, 2)
        if ptype == 'contour' and len(ends_arr) and np.hypot(*(ends_arr[-1] - start)) > 1e-6:
            rd.warn(head, f'contour does not close: Start ({start[0]:g}, {start[1]:g}), last '
                    f'End ({ends_arr[-1, 0]:g}, {ends_arr[-1, 1]:g})', 'Path')
        tag_txt = (g['Tag'].text or '').strip() if 'Tag' in g else ''
        sky = (g['SkyWritingMode'].text or '').strip() if 'SkyWritingMode' in g else ''
        paths.append(JobPath(ptype, start, ends_arr, seg_styles, tag_txt, declared, sky, ids,
                             g['line'], trajectory_id))
    return paths


def read_job(source: Union[str, os.PathLike, bytes], strict: bool = True,
             power_range: Optional[Tuple[float, float]] = (0.0, 400.0)) -> ScanJob:
    """Read a SCAN XML job file safely.

    Parameters
    ----------
    source : path-like or bytes
        File path or the document bytes.
    strict : bool
        Raise :class:`JobFileError` if any error is found (default); otherwise return what
        could be read, with ``job.problems``.
    power_range : (float, float) or None
        The laser's power range [W]; styles outside it are errors, except 0 W (laser
        off, the jump style). None skips the check.

    Returns
    -------
    ScanJob

    Raises
    ------
    JobFileError
        Unparseable XML or a root other than ``Layer`` (both modes), or any error (strict).
    """
    if isinstance(source, (bytes, bytearray)):
        data, name = bytes(source), '<bytes>'
    else:
        name = os.fspath(source)
        with open(name, 'rb') as fh:
            data = fh.read()
    try:
        root = etree.fromstring(data, _parser())
    except etree.XMLSyntaxError as exc:
        text = ' '.join(str(exc).split())     # libxml2 puts line breaks in some messages
        raise JobFileError([Problem('error', 'xml', exc.lineno, f'not well-formed XML: {text}')],
                           name) from None
    if root.tag != 'Layer':
        raise JobFileError([Problem('error', str(root.tag), root.sourceline,
                                    'root element must be Layer')], name)
    rd = _Reader(power_range)
    doctype = root.getroottree().docinfo.doctype
    if doctype:
        rd.error(root, f'document has a DOCTYPE ({doctype!r}); DTDs and entities are not '
                 'allowed in job files', 'Layer')
    version, layer, thickness, dosing = _read_header(rd, root)
    profiles = _read_profiles(rd, root)
    styles = _read_styles(rd, root, profiles)
    paths: List[JobPath] = []
    unknown: Dict[str, List[int]] = {}
    tlist = root.find('TrajectoryList')
    if tlist is None:
        rd.error(root, 'has no TrajectoryList')
    else:
        for traj in tlist.iterfind('Trajectory'):
            tid = rd.text(traj, 'TrajectoryID', required=False)[0] or ''
            for path_el in traj.iterfind('Path'):
                paths.extend(_read_path_element(rd, path_el, tid, styles, unknown))
    more = ', ...' if len(styles) > _MAX_LISTED else ''
    known = ', '.join(list(styles)[:_MAX_LISTED]) + more
    for style, lines in unknown.items():
        rd.problems.append(Problem('error', 'SegStyle', lines[0], f'{style!r} names no '
                                   f'SegmentStyle ({len(lines)} segment(s), first here; '
                                   f'styles are {known or "none"})'))
    rd.problems.sort(key=lambda p: (p.line is None, p.line or 0))
    job = ScanJob(layer, thickness, profiles, styles, paths, dosing, version, rd.problems)
    if strict and job.errors:
        raise JobFileError(job.errors, name)
    return job


# ----------------------------------------------------------------------------- sampling

@dataclass(frozen=True)
class JobSamples:
    """Camera samples of a job: positions ``p(0..N_t)`` and inputs ``u_t(0..N_t - 1)``.

    ``power[n]`` is the power of the marked segment the laser runs over just after ``p(n)``
    (between ``p(n)`` and ``p(n + 1)``); ``segment[n]`` indexes the job's mark segments.
    """

    positions: np.ndarray
    power: np.ndarray
    segment: np.ndarray

    @property
    def num_samples(self) -> int:
        """``N_t``."""
        return max(len(self.positions) - 1, 0)


def job_samples(job: ScanJob, sample_rate: float = 2000.0,
                sampling: str = 'carry') -> JobSamples:
    """Sample a job at the camera rate with the convention of :mod:`pbf_core.scanpath`.

    A new mark run starts after every jump segment and at every path start that is not the
    previous end. All marks must share one velocity.

    Raises
    ------
    ValueError
        If the marks have unknown or different velocities.
    """
    seg = job.segments()
    marks = ~seg.jump
    if not np.any(marks):
        return JobSamples(np.zeros((0, 2)), np.zeros(0), np.zeros(0, np.int64))
    vel = np.unique(seg.velocity[marks])
    if len(vel) != 1 or not (np.isfinite(vel[0]) and vel[0] > 0):
        raise ValueError(f'marks need one known velocity to be sampled, got {vel.tolist()}')
    mi = np.flatnonzero(marks)
    starts, ends = seg.starts[mi], seg.ends[mi]
    after_jump = np.concatenate([[True], np.diff(mi) > 1])
    runs = mark_runs(starts, ends, breaks=after_jump)
    s = sample_marks(starts, ends, vel[0] / sample_rate, sampling, runs)
    lengths = np.hypot(*(ends - starts).T)
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    mid = 0.5 * (s.arc[:-1] + s.arc[1:])
    k = np.clip(np.searchsorted(cum[:-1], mid, side='right') - 1, 0, len(mi) - 1)
    return JobSamples(s.positions, seg.power[mi][k], mi[k])


def job_summary(job: ScanJob, sample_rate: float = 2000.0, sampling: str = 'carry') -> dict:
    """Numbers a ``pbf job inspect`` prints (JSON-ready dict).

    Keys: ``layer``, ``num_paths``, ``num_segments``, ``num_marks``, ``num_jumps``,
    ``mark_length_mm``, ``jump_length_mm``, ``num_samples`` (None if the marks cannot be
    sampled), ``power_min``, ``power_max`` (over marks, None if unknown),
    ``power_histogram`` (power [W] as string -> marked length [mm]), ``problems`` (strings).
    """
    seg = job.segments()
    lengths = seg.lengths
    marks = ~seg.jump
    pw = seg.power[marks]
    known = pw[np.isfinite(pw)]
    hist: Dict[str, float] = {}
    for p, length in zip(pw.tolist(), lengths[marks].tolist()):
        key = 'unknown' if not math.isfinite(p) else f'{p:g}'
        hist[key] = round(hist.get(key, 0.0) + length, 9)
    try:
        num_samples: Optional[int] = job_samples(job, sample_rate, sampling).num_samples
    except ValueError:
        num_samples = None
    return {'layer': job.layer_num, 'num_paths': len(job.paths),
            'num_segments': int(len(lengths)), 'num_marks': int(marks.sum()),
            'num_jumps': int(seg.jump.sum()),
            'mark_length_mm': float(lengths[marks].sum()),
            'jump_length_mm': float(lengths[seg.jump].sum()), 'num_samples': num_samples,
            'power_min': float(known.min()) if known.size else None,
            'power_max': float(known.max()) if known.size else None,
            'power_histogram': hist, 'problems': [str(p) for p in job.problems]}
