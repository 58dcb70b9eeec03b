"""Conversions between pbf_interfaces messages and pbf_core / numpy objects.

The nodes share these, as nodes share ``sensor_msgs_py``. Arrays go through ``array.array``
and byte buffers, never element by element: a 20,000-element ``float32[]`` converts in
microseconds.
"""

import array
from typing import Optional

import numpy as np
from pbf_core import imaging
from pbf_core.grid import VoxelGrid
from pbf_interfaces.msg import MeltPoolFrame, PowerTable, VoxelMap
from pbf_interfaces.msg import VoxelGrid as VoxelGridMsg
from sensor_msgs.msg import CameraInfo, Image

#: Bytes per pixel of the image encodings the workspace writes and reads.
IMAGE_ENCODINGS = {'mono8': (np.uint8, 1), '32FC1': (np.float32, 1), 'rgb8': (np.uint8, 3)}


def grid_to_msg(grid: VoxelGrid) -> VoxelGridMsg:
    """Return the message of a core voxel grid."""
    return VoxelGridMsg(origin_x=float(grid.origin_x), origin_y=float(grid.origin_y),
                        voxel_size=float(grid.voxel_size), nx=int(grid.nx), ny=int(grid.ny))


def grid_from_msg(msg: VoxelGridMsg) -> VoxelGrid:
    """Return the core voxel grid of a message (float32 fields rounded back to 1e-6 mm)."""
    return VoxelGrid(origin_x=round(float(msg.origin_x), 6),
                     origin_y=round(float(msg.origin_y), 6),
                     voxel_size=round(float(msg.voxel_size), 6), nx=int(msg.nx), ny=int(msg.ny))


def to_float32_array(values: np.ndarray) -> array.array:
    """Return ``values`` as an ``array.array('f')`` for a ``float32[]`` field."""
    out = array.array('f')
    out.frombytes(np.ascontiguousarray(values, dtype=np.float32).tobytes())
    return out


def to_uint32_array(values: np.ndarray) -> array.array:
    """Return ``values`` as an ``array.array('I')`` for a ``uint32[]`` field."""
    out = array.array('I')
    out.frombytes(np.ascontiguousarray(values, dtype=np.uint32).tobytes())
    return out


def float32_field(values) -> np.ndarray:
    """Return a ``float32[]`` field as a float64 numpy array."""
    if isinstance(values, array.array) and values.typecode == 'f':
        return np.frombuffer(values, dtype=np.float32).astype(np.float64)
    return np.asarray(values, dtype=np.float64)


def voxel_map_msg(layer: int, grid: VoxelGrid, values: np.ndarray, counts: np.ndarray,
                  samples_received: int, samples_expected: int, feature: str = 'area',
                  unit: str = 'px', stamp=None) -> VoxelMap:
    """Build a VoxelMap message."""
    msg = VoxelMap(layer=int(layer), feature=feature, unit=unit, grid=grid_to_msg(grid),
                   samples_received=int(samples_received),
                   samples_expected=int(samples_expected))
    msg.values = to_float32_array(values)
    msg.counts = to_uint32_array(counts)
    if stamp is not None:
        msg.header.stamp = stamp
    return msg


def power_table_msg(layer: int, grid: VoxelGrid, power: np.ndarray, nominal_power: float,
                    min_power: float, max_power: float, stamp=None) -> PowerTable:
    """Build a PowerTable message."""
    msg = PowerTable(layer=int(layer), grid=grid_to_msg(grid),
                     nominal_power=float(nominal_power), min_power=float(min_power),
                     max_power=float(max_power))
    msg.power = to_float32_array(power)
    if stamp is not None:
        msg.header.stamp = stamp
    return msg


def frame_msg(layer: int, sample: int, image: np.ndarray, x: float = float('nan'),
              y: float = float('nan'), power: float = float('nan'), stamp=None,
              frame_id: str = 'melt_pool_camera') -> MeltPoolFrame:
    """Build a MeltPoolFrame from a 2-D uint8 image (mono8)."""
    img = Image(height=int(image.shape[0]), width=int(image.shape[1]), encoding='mono8',
                is_bigendian=0, step=int(image.shape[1]))
    img.data = np.ascontiguousarray(image, dtype=np.uint8).tobytes()
    msg = MeltPoolFrame(layer=int(layer), sample=int(sample), image=img, x=float(x),
                        y=float(y), power=float(power))
    msg.header.frame_id = frame_id
    img.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
        img.header.stamp = stamp
    return msg


def frame_image(msg: MeltPoolFrame) -> Optional[np.ndarray]:
    """Return the mono8 image of a frame as a (height, width) uint8 view, or None if malformed."""
    img = msg.image
    data = np.frombuffer(img.data, dtype=np.uint8)
    if img.encoding != 'mono8' or img.step != img.width or data.size != img.height * img.width:
        return None
    return data.reshape(img.height, img.width)


def image_msg(pixels: np.ndarray, encoding: str, stamp=None, frame_id: str = '') -> Image:
    """Return a ``sensor_msgs/Image`` of ``pixels`` (``Image.data`` set from bytes).

    Parameters
    ----------
    pixels : numpy.ndarray
        ``(h, w)`` for mono8 and 32FC1, ``(h, w, 3)`` for rgb8.
    encoding : str
        A key of :data:`IMAGE_ENCODINGS`.
    stamp : builtin_interfaces.msg.Time, optional
        The header stamp.
    frame_id : str
        The header frame.
    """
    dtype, channels = IMAGE_ENCODINGS[encoding]
    data = np.ascontiguousarray(pixels, dtype=dtype)
    if data.ndim != (2 if channels == 1 else 3):
        raise ValueError(f'{encoding} needs a {"2" if channels == 1 else "3"}-D array, got '
                         f'shape {data.shape}')
    h, w = data.shape[:2]
    img = Image(height=int(h), width=int(w), encoding=encoding, is_bigendian=0,
                step=int(w * channels * data.itemsize))
    img.data = data.tobytes()
    img.header.frame_id = frame_id
    if stamp is not None:
        img.header.stamp = stamp
    return img


def image_pixels(img: Image) -> np.ndarray:
    """Return the pixels of an Image of :data:`IMAGE_ENCODINGS` (a read-only numpy view).

    Raises
    ------
    ValueError
        On another encoding, a big-endian image, or a size that does not match.
    """
    if img.encoding not in IMAGE_ENCODINGS or img.is_bigendian:
        raise ValueError(f'cannot read a {img.encoding!r} image (big-endian '
                         f'{bool(img.is_bigendian)})')
    dtype, channels = IMAGE_ENCODINGS[img.encoding]
    row = img.width * channels * np.dtype(dtype).itemsize
    buf = np.frombuffer(bytes(img.data), dtype=np.uint8)
    if img.step < row or buf.size != img.step * img.height:
        raise ValueError(f'{img.encoding} image {img.width}x{img.height}: step {img.step}, '
                         f'{buf.size} bytes')
    rows = buf.reshape(img.height, img.step)[:, :row]
    out = np.ascontiguousarray(rows).view(dtype).reshape(img.height, img.width, channels)
    return out[:, :, 0] if channels == 1 else out


def camera_info_msg(img: Image) -> CameraInfo:
    """Return the CameraInfo of an uncalibrated camera's image (size, stamp and frame only).

    A melt-pool camera looks along the laser and the workspace holds no calibration of it,
    so K, R and P are zero, which ROS reads as uncalibrated.
    """
    info = CameraInfo(height=img.height, width=img.width, distortion_model='plumb_bob')
    info.d = [0.0] * 5
    info.header = img.header
    return info


def map_image_msgs(values: np.ndarray, grid: VoxelGrid, vmin: float, vmax: float,
                   stamp=None, frame_id: str = 'build_plate') -> tuple:
    """Return the 32FC1 image and the rgb8 preview of a map or table on ``grid``.

    The pictures show the plate from above (:func:`pbf_core.imaging.map_rows`: row 0 is the
    grid's last row); the 32FC1 image holds the values (NaN where none), the preview the
    viridis colour of each from ``vmin`` to ``vmax``.
    """
    rows = imaging.map_rows(values, (grid.ny, grid.nx))
    return (image_msg(rows, '32FC1', stamp, frame_id),
            image_msg(imaging.colour_map(rows, vmin, vmax), 'rgb8', stamp, frame_id))


def layer_result_from_msg(msg: VoxelMap):
    """Return the :class:`pbf_core.voxelize.LayerResult` of a received VoxelMap.

    What a host without the voxelizer keeps of a layer (``layer_<l>.npz`` through
    :func:`pbf_core.voxelize.save_layer_npz`): the map, its counts and frame counts; the
    per-frame features stay with the voxelizer (``y_t`` empty, registration ``'received'``).
    """
    from pbf_core.voxelize import LayerResult
    return LayerResult(
        layer=int(msg.layer), feature=msg.feature, unit=msg.unit, y_t=np.zeros(0),
        y_s=float32_field(msg.values), counts=np.frombuffer(msg.counts, dtype=np.uint32),
        planned=None, samples_received=int(msg.samples_received),
        samples_expected=int(msg.samples_expected), grid=grid_from_msg(msg.grid),
        registration='received')
