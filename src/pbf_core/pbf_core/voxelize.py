"""Frames of one layer to a voxel feature map, y_s(l) = Q(l) y_t(l).

A :class:`LayerAccumulator` collects the camera frames of one layer, checks each
one, computes the per-frame feature (:mod:`pbf_core.meltpool`) in batches and, at
layer end, returns a :class:`LayerResult` with the temporal vector ``y_t`` and the
voxel map ``y_s``.

Conventions (paper Section III, 0-based): frame ``k`` of a layer (``sample``
field of ``MeltPoolFrame``) is ``y_t(k + 1)`` of the paper and column ``k`` of
``Q``; ``num_samples = N_t``. Voxel ``i = iy * nx + ix`` (row-major).

Registration
------------
``'sample'`` (default)
    by the planned sample index, through ``Q`` (``pbf_core.operators``).
    With every sample received, ``y_s = Q y_t`` exactly. With samples missing,
    each row of ``Q`` is renormalised over the samples received,
    ``y_s,i = sum_j q_ij m_j y_t,j / sum_j q_ij m_j`` (``m`` = received mask): for
    the average-within-the-voxel ``Q`` this is the mean of the samples received
    in the voxel. A voxel with none is NaN.
``'xy'``
    by the frame's measured position: frame (x, y) [mm] goes to the voxel of
    :class:`pbf_core.grid.VoxelGrid` that contains it; ``y_s`` is the mean of the frames in
    each voxel. A frame with NaN or off-grid x, y keeps its ``y_t`` entry but is
    registered to no voxel (counted in ``LayerResult.off_grid``).

Frame checks
------------
A frame is accepted or rejected by the first check it fails, in this order, and
each rejection is counted under its reason (:data:`REJECT_REASONS`):

``wrong_layer``, ``wrong_encoding``, ``wrong_size`` (width/height not the frame
shape, or a data length that does not match height x step), ``out_of_range``
(sample not in ``0..N_t-1``), ``duplicate`` (sample already accepted),
``out_of_order`` (sample lower than the highest sample accepted so far), and
``after_finish`` (frame added after :meth:`LayerAccumulator.finish`).

Out-of-order policy: an out-of-order frame is *rejected* even when its sample
was never seen (it is counted and reported, never averaged in). On the reliable,
keep-all ``/pbf/melt_pool`` topic frames of one publisher arrive in order, so an
out-of-order frame means a second or replayed source whose data cannot be trusted;
its sample stays missing. The exception is a frame asked for again
(:meth:`LayerAccumulator.expect_again`: the source sends the missing ones once more),
which is accepted in any order.
"""

import array
import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

import scipy.sparse as sp

from . import meltpool
from .grid import VoxelGrid

__all__ = [
    'REJECT_REASONS', 'REGISTRATIONS', 'VoxelGrid', 'LayerResult', 'LayerAccumulator',
    'job_accumulator', 'voxelize', 'layer_npz_path', 'save_layer_npz', 'load_layer_npz',
    'list_layer_npz', 'atomic_write', 'atomic_save_npz',
]

REJECT_REASONS: Tuple[str, ...] = (
    'wrong_layer', 'wrong_encoding', 'wrong_size', 'out_of_range', 'duplicate',
    'out_of_order', 'after_finish',
)
"""Reasons a frame is rejected, in the order the checks are made."""

REGISTRATIONS: Tuple[str, ...] = ('sample', 'xy')
"""Valid values of ``registration``."""

ImageData = Union[bytes, bytearray, memoryview, np.ndarray, Sequence[int]]


# --------------------------------------------------------------------------- files


def atomic_write(path: Union[str, Path], write: Callable[[object], None]) -> Path:
    """Write a file atomically: temp file in the same folder, fsync, os.replace.

    Parameters
    ----------
    path : str or Path
        Final path; its folder is created if needed.
    write : callable
        ``write(fileobj)`` writes the content to a binary file object.

    Returns
    -------
    Path
        ``path``. A reader sees either the old file or the complete new one.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f'.{path.name}.{os.getpid()}.tmp')
    try:
        with open(tmp, 'wb') as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    try:
        fd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return path
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
    return path


def atomic_save_npz(path: Union[str, Path], **arrays) -> Path:
    """Save arrays to an uncompressed ``.npz`` file atomically (see :func:`atomic_write`)."""
    return atomic_write(path, lambda f: np.savez(f, **arrays))


# --------------------------------------------------------------------------- result


@dataclasses.dataclass
class LayerResult:
    """Voxel feature map of one layer and how it was obtained.

    Attributes
    ----------
    layer : int
        Layer number.
    feature, unit : str
        Feature name and unit (``'area'``, ``'px'``), for ``VoxelMap``.
    y_t : numpy.ndarray
        float64 temporal features, shape ``(N_t,)``, NaN where no frame was accepted.
    y_s : numpy.ndarray
        float64 voxel map, shape ``(num_voxels,)``, NaN for a voxel with no sample.
    counts : numpy.ndarray
        uint32 samples received (and registered) per voxel.
    planned : numpy.ndarray or None
        uint32 samples planned per voxel (non-zeros of each row of Q) for
        ``'sample'`` registration; None for ``'xy'``. ``planned > 0`` is the
        part mask of the layer.
    samples_received, samples_expected : int
        Frames accepted into ``y_t`` and ``N_t``.
    rejects : dict of str to int
        Count per reason of :data:`REJECT_REASONS` (all keys present).
    off_grid : int
        Accepted frames registered to no voxel (``'xy'`` only, else 0).
    grid : VoxelGrid or None
        The voxel grid, if known.
    registration : str
        ``'sample'`` or ``'xy'``; ``'received'`` for a map kept from its VoxelMap message on
        a host without the voxelizer (``y_t`` empty).
    threshold : int
        Melt-pool threshold used.
    """

    layer: int
    feature: str
    unit: str
    y_t: np.ndarray
    y_s: np.ndarray
    counts: np.ndarray
    planned: Optional[np.ndarray]
    samples_received: int
    samples_expected: int
    rejects: Dict[str, int] = dataclasses.field(default_factory=dict)
    off_grid: int = 0
    grid: Optional[VoxelGrid] = None
    registration: str = 'sample'
    threshold: int = meltpool.DEFAULT_THRESHOLD

    @property
    def complete(self) -> bool:
        """Return True when every expected sample was received."""
        return self.samples_received == self.samples_expected

    @property
    def samples_missing(self) -> int:
        """Return the number of expected samples not received."""
        return self.samples_expected - self.samples_received

    @property
    def total_rejected(self) -> int:
        """Return the sum of all reject counters."""
        return int(sum(self.rejects.values()))

    @property
    def part_mask(self) -> np.ndarray:
        """Return the mask of voxels with planned samples (``'xy'``: with any sample)."""
        ref = self.planned if self.planned is not None else self.counts
        return np.asarray(ref) > 0


def layer_npz_path(directory: Union[str, Path], layer: int) -> Path:
    """Path of the map file of ``layer``: ``<directory>/layer_<layer>.npz``."""
    return Path(directory) / f'layer_{int(layer)}.npz'


def save_layer_npz(result: LayerResult, directory: Union[str, Path]) -> Path:
    """Save a :class:`LayerResult` atomically as ``layer_<l>.npz`` in ``directory``.

    The file holds ``y_t``, ``y_s``, ``counts``, ``planned`` (empty for ``'xy'``),
    scalars ``layer``, ``samples_received``, ``samples_expected``, ``off_grid``,
    ``threshold``, strings ``feature``, ``unit``, ``registration``, ``rejects``
    (JSON) and the grid fields ``origin_x``, ``origin_y``, ``voxel_size``,
    ``nx``, ``ny`` (``nx = ny = 0`` when the grid is unknown).

    Returns
    -------
    Path
        The written file.
    """
    g = result.grid
    arrays = {
        'layer': np.int64(result.layer),
        'y_t': np.asarray(result.y_t, dtype=np.float64),
        'y_s': np.asarray(result.y_s, dtype=np.float64),
        'counts': np.asarray(result.counts, dtype=np.uint32),
        'planned': (np.zeros(0, dtype=np.uint32) if result.planned is None
                    else np.asarray(result.planned, dtype=np.uint32)),
        'samples_received': np.int64(result.samples_received),
        'samples_expected': np.int64(result.samples_expected),
        'off_grid': np.int64(result.off_grid),
        'threshold': np.int64(result.threshold),
        'feature': np.str_(result.feature),
        'unit': np.str_(result.unit),
        'registration': np.str_(result.registration),
        'rejects': np.str_(json.dumps(result.rejects, sort_keys=True)),
        'origin_x': np.float64(g.origin_x if g else 0.0),
        'origin_y': np.float64(g.origin_y if g else 0.0),
        'voxel_size': np.float64(g.voxel_size if g else 0.0),
        'nx': np.int64(g.nx if g else 0),
        'ny': np.int64(g.ny if g else 0),
    }
    return atomic_save_npz(layer_npz_path(directory, result.layer), **arrays)


def load_layer_npz(path: Union[str, Path]) -> LayerResult:
    """Load a file written by :func:`save_layer_npz`."""
    with np.load(path, allow_pickle=False) as z:
        nx, ny = int(z['nx']), int(z['ny'])
        grid = (VoxelGrid(float(z['origin_x']), float(z['origin_y']),
                          float(z['voxel_size']), nx, ny) if nx > 0 and ny > 0 else None)
        registration = str(z['registration'])
        planned = z['planned'] if registration == 'sample' else None
        return LayerResult(
            layer=int(z['layer']), feature=str(z['feature']), unit=str(z['unit']),
            y_t=z['y_t'], y_s=z['y_s'], counts=z['counts'], planned=planned,
            samples_received=int(z['samples_received']),
            samples_expected=int(z['samples_expected']),
            rejects=json.loads(str(z['rejects'])), off_grid=int(z['off_grid']),
            grid=grid, registration=registration, threshold=int(z['threshold']))


def list_layer_npz(directory: Union[str, Path]) -> List[Tuple[int, Path]]:
    """List ``(layer, path)`` of the ``layer_<l>.npz`` files in ``directory``, by layer."""
    out = []
    for p in Path(directory).glob('layer_*.npz'):
        stem = p.stem[len('layer_'):]
        if stem.isdigit():
            out.append((int(stem), p))
    return sorted(out)


# --------------------------------------------------------------------------- accumulator


def _pattern(q: sp.csr_matrix) -> sp.csr_matrix:
    """0/1 matrix with the non-zero pattern of ``q``."""
    b = sp.csr_matrix(q, copy=True)
    b.eliminate_zeros()
    b.data = np.ones_like(b.data, dtype=np.float64)
    return b


def _average_received(q: sp.csr_matrix, pattern: sp.csr_matrix, planned: np.ndarray,
                      y_t: np.ndarray, received: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Rows of ``q`` renormalised over the received samples; exact ``q @ y_t`` if all."""
    m = received.astype(np.float64)
    y0 = np.where(received, y_t, 0.0)
    counts = np.rint(pattern @ m).astype(np.int64)
    num = q @ y0
    den = q @ m
    with np.errstate(invalid='ignore', divide='ignore'):
        y_s = np.where(counts == planned, num, num / den)
    y_s[counts == 0] = np.nan
    return y_s, counts


class LayerAccumulator:
    """Collect, check and voxelise the camera frames of one layer.

    Parameters
    ----------
    layer : int
        Layer number; frames of another layer are rejected.
    num_samples : int
        Expected frames ``N_t`` (sample indices ``0..N_t-1``).
    q : scipy.sparse matrix, optional
        ``Q`` of shape ``(num_voxels, N_t)`` (``pbf_core.operators``). For
        ``'sample'`` registration give ``q`` or ``sample_sets``.
    sample_sets : sequence of sequences of int, optional
        Position indices ``n`` in ``0..N_t`` per voxel (paper's S_i); ``Q`` is
        built with ``pbf_core.operators.average_operator(sample_sets, N_t)``.
    grid : VoxelGrid, optional
        Voxel grid; required for ``'xy'`` registration. With ``q`` its
        ``num_voxels`` must equal the rows of ``q``.
    registration : {'sample', 'xy'}, optional
        Register frames by sample index through ``Q`` (default) or by x, y.
    frame_shape : tuple of int, optional
        Expected ``(height, width)``, default ``(64, 64)``.
    encoding : str, optional
        Expected image encoding, default ``'mono8'`` (1 byte per pixel).
    feature : str, optional
        Key of :data:`pbf_core.meltpool.FEATURES`, default ``'area'``.
    threshold : int, optional
        Melt-pool threshold (inclusive), default 100.
    batch_size : int, optional
        Frames buffered before their features are computed in one vectorised
        call, default 256.

    Examples
    --------
    >>> acc = LayerAccumulator(3, 4, sample_sets=[[0, 1, 2], [3, 4]])  # doctest: +SKIP
    >>> acc.add(0, frame_bytes, 3, 64, 64, 'mono8')                   # doctest: +SKIP
    'ok'
    >>> result = acc.finish()                                         # doctest: +SKIP
    """

    def __init__(self, layer: int, num_samples: int, q: Optional[sp.spmatrix] = None, *,
                 sample_sets: Optional[Sequence[Sequence[int]]] = None,
                 grid: Optional[VoxelGrid] = None, registration: str = 'sample',
                 frame_shape: Tuple[int, int] = (64, 64), encoding: str = 'mono8',
                 feature: str = 'area', threshold: int = meltpool.DEFAULT_THRESHOLD,
                 batch_size: int = 256) -> None:
        """Validate the arguments and allocate the layer's buffers."""
        if isinstance(layer, bool) or not isinstance(layer, (int, np.integer)) or layer < 0:
            raise ValueError(f'layer must be an integer >= 0, got {layer!r}')
        if isinstance(num_samples, bool) or not isinstance(num_samples, (int, np.integer)) \
                or num_samples < 0:
            raise ValueError(f'num_samples must be an integer >= 0, got {num_samples!r}')
        if registration not in REGISTRATIONS:
            raise ValueError(
                f'registration must be one of {list(REGISTRATIONS)}, got {registration!r}')
        if len(frame_shape) != 2 or any(int(v) < 1 for v in frame_shape):
            raise ValueError(f'frame_shape must be (height, width) >= 1, got {frame_shape!r}')
        if encoding != 'mono8':
            raise ValueError(f"encoding must be one of ['mono8'], got {encoding!r}")
        if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) \
                or batch_size < 1:
            raise ValueError(f'batch_size must be an integer >= 1, got {batch_size!r}')
        self.unit = meltpool.feature_unit(feature)
        meltpool._check_threshold(threshold)
        self.layer = int(layer)
        self.num_samples = int(num_samples)
        self.registration = registration
        self.frame_shape = (int(frame_shape[0]), int(frame_shape[1]))
        self.encoding = encoding
        self.feature = feature
        self.threshold = int(threshold)
        self.grid = grid
        self._q: Optional[sp.csr_matrix] = None
        self._pattern: Optional[sp.csr_matrix] = None
        self._planned: Optional[np.ndarray] = None
        if registration == 'sample':
            if q is None and sample_sets is None:
                raise ValueError("registration 'sample' needs q or sample_sets")
            if q is None:
                from . import operators
                q = operators.average_operator(sample_sets, self.num_samples)
            q = sp.csr_matrix(q, dtype=np.float64)
            if q.shape[1] != self.num_samples:
                raise ValueError(
                    f'q must have num_samples = {self.num_samples} columns, got {q.shape}')
            if grid is not None and q.shape[0] != grid.num_voxels:
                raise ValueError(f'q has {q.shape[0]} rows but grid has '
                                 f'{grid.num_voxels} voxels')
            self._q = q
            self._pattern = _pattern(q)
            self._planned = np.asarray(self._pattern.sum(axis=1)).ravel().astype(np.int64)
            self.num_voxels = q.shape[0]
        else:
            if grid is None:
                raise ValueError("registration 'xy' needs grid")
            self.num_voxels = grid.num_voxels
            self._voxel = np.full(self.num_samples, -1, dtype=np.int64)
        h, w = self.frame_shape
        self._frame_bytes = h * w
        self._y_t = np.full(self.num_samples, np.nan)
        self._seen = bytearray(self.num_samples)
        self._again = bytearray(self.num_samples)
        self._max_seen = -1
        self._received = 0
        self._batch_size = int(batch_size)
        self._batch = np.empty((self._batch_size, h, w), dtype=np.uint8)
        self._batch_flat = self._batch.reshape(self._batch_size, h * w)
        self._batch_mv = memoryview(self._batch_flat.reshape(-1))
        self._batch_samples = [0] * self._batch_size
        self._batch_n = 0
        self._rejects = dict.fromkeys(REJECT_REASONS, 0)
        self._off_grid = 0
        self._finished = False

    # -- state

    @property
    def samples_received(self) -> int:
        """Return the number of frames accepted so far."""
        return self._received

    @property
    def complete(self) -> bool:
        """Return True when every expected sample has been accepted."""
        return self._received == self.num_samples

    @property
    def finished(self) -> bool:
        """Return True after :meth:`finish`."""
        return self._finished

    @property
    def rejects(self) -> Dict[str, int]:
        """Return a copy of the reject counters."""
        return dict(self._rejects)

    # -- frames

    def _reject(self, reason: str) -> str:
        self._rejects[reason] += 1
        return reason

    def add(self, sample: int, image: ImageData, layer: int, width: int, height: int,
            encoding: str, x: float = math.nan, y: float = math.nan,
            step: Optional[int] = None) -> str:
        """Check one frame and buffer it if it is accepted.

        Parameters
        ----------
        sample : int
            Frame number within the layer (``MeltPoolFrame.sample``).
        image : bytes-like or numpy.ndarray
            ``Image.data`` (bytes, array.array, memoryview, list of int) or a
            uint8 array of shape ``(height, width)`` or ``(height * step,)``.
        layer : int
            ``MeltPoolFrame.layer``.
        width, height : int
            ``Image.width``, ``Image.height``.
        encoding : str
            ``Image.encoding``.
        x, y : float, optional
            Measured position [mm] (``'xy'`` registration), NaN if unknown.
        step : int, optional
            ``Image.step`` (bytes per row); default ``width``.

        Returns
        -------
        str
            ``'ok'`` or the reject reason (one of :data:`REJECT_REASONS`).
        """
        if self._finished:
            return self._reject('after_finish')
        if layer != self.layer:
            return self._reject('wrong_layer')
        if encoding != self.encoding:
            return self._reject('wrong_encoding')
        h, w = self.frame_shape
        if height != h or width != w:
            return self._reject('wrong_size')
        fb = self._frame_bytes
        kind = type(image)
        if (step is None or step == w) and (kind is bytes or kind is bytearray or (
                kind is array.array and image.itemsize == 1)):
            # Fast path for message data: one memcpy into the batch buffer.
            if len(image) != fb:
                return self._reject('wrong_size')
            data = None
            row = w
        else:
            if isinstance(image, np.ndarray):
                data = image
                if data.dtype != np.uint8:
                    return self._reject('wrong_size')
            else:
                try:
                    data = np.frombuffer(image, dtype=np.uint8)
                except (TypeError, ValueError):
                    data = np.asarray(image, dtype=np.uint8)
            row = w if step is None else int(step)
            if data.size != h * row or row < w:
                return self._reject('wrong_size')
        if not 0 <= sample < self.num_samples:
            return self._reject('out_of_range')
        sample = int(sample)
        if self._seen[sample]:
            return self._reject('duplicate')
        if sample < self._max_seen and not self._again[sample]:
            return self._reject('out_of_order')
        i = self._batch_n
        if data is None:
            self._batch_mv[i * fb:(i + 1) * fb] = image
        elif row == w:
            self._batch_flat[i] = data.reshape(-1)
        else:
            self._batch[i] = data.reshape(h, row)[:, :w]
        self._batch_samples[i] = sample
        self._batch_n = i + 1
        self._seen[sample] = 1
        self._max_seen = max(sample, self._max_seen)
        self._received += 1
        if self.registration == 'xy':
            v = self._voxel_of(x, y)
            self._voxel[sample] = v
            if v < 0:
                self._off_grid += 1
        if self._batch_n == self._batch_size:
            self._flush()
        return 'ok'

    def _voxel_of(self, x: float, y: float) -> int:
        """Scalar fast path of :meth:`VoxelGrid.voxel_of` (-1 off the grid or NaN)."""
        g = self.grid
        try:
            fx = math.floor((float(x) - g.origin_x) / g.voxel_size)
            fy = math.floor((float(y) - g.origin_y) / g.voxel_size)
        except (ValueError, OverflowError, TypeError):
            return -1
        if 0 <= fx < g.nx and 0 <= fy < g.ny:
            return fy * g.nx + fx
        return -1

    def _flush(self) -> None:
        n = self._batch_n
        if n:
            values = meltpool.compute_feature(self.feature, self._batch[:n], self.threshold)
            self._y_t[np.asarray(self._batch_samples[:n], dtype=np.int64)] = values
            self._batch_n = 0

    def add_features(self, samples: np.ndarray, values: np.ndarray) -> int:
        """Accept precomputed features (e.g. from a replay), with the same checks.

        Samples are checked for range, duplicates and order as in :meth:`add`
        (layer, encoding and size do not apply). Positions are not taken, so
        this is for ``'sample'`` registration only.

        Parameters
        ----------
        samples : array_like of int
            Sample indices, in arrival order.
        values : array_like of float
            Feature value per sample.

        Returns
        -------
        int
            Number of samples accepted.
        """
        if self.registration != 'sample':
            raise ValueError("add_features needs registration 'sample'")
        samples = np.asarray(samples, dtype=np.int64).ravel()
        values = np.asarray(values, dtype=np.float64).ravel()
        if samples.shape != values.shape:
            raise ValueError('samples and values must have the same length')
        accepted = 0
        for s, v in zip(samples.tolist(), values.tolist()):
            if self._finished:
                self._reject('after_finish')
            elif not 0 <= s < self.num_samples:
                self._reject('out_of_range')
            elif self._seen[s]:
                self._reject('duplicate')
            elif s < self._max_seen:
                self._reject('out_of_order')
            else:
                self._seen[s] = 1
                self._max_seen = s
                self._received += 1
                self._y_t[s] = v
                accepted += 1
        return accepted

    def missing(self) -> np.ndarray:
        """Return the samples not accepted so far (int64, ascending)."""
        seen = np.frombuffer(bytes(self._seen), dtype=np.uint8)
        return np.flatnonzero(seen == 0).astype(np.int64)

    def expect_again(self, samples: Sequence[int]) -> None:
        """Accept ``samples`` later in any order: their source was asked to send them again.

        Out-of-range samples are ignored; a sample already accepted stays a duplicate.
        """
        for s in np.asarray(samples, dtype=np.int64).ravel().tolist():
            if 0 <= s < self.num_samples:
                self._again[s] = 1

    # -- layer end

    def finish(self) -> LayerResult:
        """Compute the layer's map; later frames are rejected as ``after_finish``.

        Returns
        -------
        LayerResult
            ``y_t``, ``y_s``, counts and counters. Calling again returns a fresh
            result with the same values plus any ``after_finish`` counts.
        """
        self._flush()
        self._finished = True
        y_t = self._y_t.copy()
        y_s, counts, planned = self._map(y_t)
        return LayerResult(
            layer=self.layer, feature=self.feature, unit=self.unit, y_t=y_t,
            y_s=np.asarray(y_s, dtype=np.float64), counts=counts.astype(np.uint32),
            planned=planned, samples_received=self._received,
            samples_expected=self.num_samples, rejects=self.rejects,
            off_grid=self._off_grid, grid=self.grid, registration=self.registration,
            threshold=self.threshold)

    def snapshot(self) -> Tuple[np.ndarray, np.ndarray]:
        """Return ``(y_s, counts)`` of the frames received so far, the layer left open.

        The map :meth:`finish` would give if no further frame came: a voxel's mean over its
        received samples, NaN where it has none yet. For a live view of a layer filling in.
        """
        self._flush()
        y_s, counts, _ = self._map(self._y_t)
        return np.asarray(y_s, dtype=np.float64), counts.astype(np.uint32)

    def _map(self, y_t: np.ndarray):
        """Return ``(y_s, counts, planned)`` of the received samples of ``y_t``."""
        received = np.frombuffer(bytes(self._seen), dtype=np.uint8).astype(bool)
        if self.registration == 'sample':
            y_s, counts = _average_received(self._q, self._pattern, self._planned, y_t,
                                            received)
            planned = self._planned.astype(np.uint32)
        else:
            vox = self._voxel
            ok = received & (vox >= 0)
            counts = np.bincount(vox[ok], minlength=self.num_voxels)
            sums = np.bincount(vox[ok], weights=y_t[ok], minlength=self.num_voxels)
            with np.errstate(invalid='ignore', divide='ignore'):
                y_s = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
            planned = None
        return y_s, counts, planned


def job_accumulator(job, layer: int, grid: VoxelGrid, sample_rate: float,
                    sampling: str = 'carry', **options) -> LayerAccumulator:
    """Return the accumulator of a job's layer: its camera samples registered to ``grid``.

    The voxelizer node's and :func:`pbf_core.loop.run_loop`'s way from a job to ``Q``: the
    job is sampled at the camera rate (:func:`pbf_core.jobfile.job_samples`), each sample is
    given its voxel, and the accumulator averages within the voxels.

    Parameters
    ----------
    job : pbf_core.jobfile.ScanJob
        The layer's job.
    layer : int
        Its layer number.
    grid : VoxelGrid
        The voxel grid (``LayerJob.grid``).
    sample_rate : float
        Camera rate [Hz].
    sampling : str, optional
        Camera clock over jumps, ``'carry'`` (default) or ``'restart'``.
    **options
        Further keyword options of :class:`LayerAccumulator`.

    Returns
    -------
    LayerAccumulator
        Expecting the job's samples (``num_samples``).

    Raises
    ------
    ValueError
        The job cannot be sampled, or samples fall outside the grid.
    """
    from . import jobfile
    from .scanpath import sample_sets_from_voxels
    samples = jobfile.job_samples(job, sample_rate, sampling)
    voxel = grid.voxel_of(samples.positions)
    outside = int(np.count_nonzero(voxel < 0))
    if outside:
        raise ValueError(f'{outside} samples outside the voxel grid')
    return LayerAccumulator(int(layer), samples.num_samples,
                            sample_sets=sample_sets_from_voxels(voxel, grid.num_voxels),
                            grid=grid, **options)


def voxelize(y_t: np.ndarray, q: sp.spmatrix) -> Tuple[np.ndarray, np.ndarray]:
    """Voxel map of a temporal vector with NaN for missing samples.

    Parameters
    ----------
    y_t : array_like
        Temporal features, shape ``(N_t,)``; NaN (or inf) marks a missing sample.
    q : scipy.sparse matrix
        ``Q``, shape ``(num_voxels, N_t)``.

    Returns
    -------
    y_s : numpy.ndarray
        ``Q y_t`` where a voxel has all its samples, the row-renormalised
        average over the samples present otherwise, NaN where none.
    counts : numpy.ndarray
        Samples present per voxel (int64).
    """
    y_t = np.asarray(y_t, dtype=np.float64).ravel()
    q = sp.csr_matrix(q, dtype=np.float64)
    if q.shape[1] != y_t.size:
        raise ValueError(f'q has {q.shape[1]} columns but y_t has {y_t.size} samples')
    pattern = _pattern(q)
    planned = np.asarray(pattern.sum(axis=1)).ravel().astype(np.int64)
    return _average_received(q, pattern, planned, y_t, np.isfinite(y_t))
