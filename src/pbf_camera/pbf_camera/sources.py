"""Frame sources of the camera node: Basler pylon, OpenCV (V4L2 device or video), image folder.

Every source has the same small interface (:class:`FrameSource`): ``open()`` connects (and
raises :class:`SourceError`, a ``ValueError``, with a one-line reason when it cannot),
``grab(timeout)`` returns one :class:`~pbf_camera.framing.Frame` or None when no frame came
in ``timeout`` seconds (or a replay is exhausted), and raises :class:`SourceLost` when the
device went away; ``close()`` releases it and may be called twice. ``on_demand`` sources
(folder, video file) are replays: the node only pulls frames from them while a layer is
armed, so no recorded frame is dropped as unarmed.
"""

import csv
import math
from pathlib import Path
import time
from typing import Any, Dict, List, Optional

import cv2
import numpy as np

from .framing import Frame

IMAGE_SUFFIXES = ('.png', '.bmp', '.tif', '.tiff', '.pgm', '.pnm', '.jpg', '.jpeg')
"""Image files a folder source reads (case-insensitive)."""

ROI_MODES = ('crop', 'resize')
"""How an OpenCV or folder image is fitted to the ROI."""


class SourceError(ValueError):
    """A source cannot be opened as configured (a clear one-line reason)."""


class SourceLost(RuntimeError):
    """An open source went away (device removed, grab raising)."""


class FrameSource:
    """Interface of a frame source (see the module docstring)."""

    on_demand = False
    """True for replays: frames are pulled only while a layer is armed."""

    def describe(self) -> str:
        """Return a one-line description for the log."""
        return type(self).__name__

    def open(self) -> None:  # noqa: A003 - the source interface
        """Connect to the device or the files; raise SourceError when impossible."""
        raise NotImplementedError

    def grab(self, timeout: float) -> Optional[Frame]:
        """Return the next frame, or None after ``timeout`` [s] without one."""
        raise NotImplementedError

    def close(self) -> None:
        """Release the device (idempotent)."""
        raise NotImplementedError


def to_mono8(image: np.ndarray) -> np.ndarray:
    """Return an image as 2-D uint8: colour to grey, 16-bit scaled down by 256.

    Raises
    ------
    SourceError
        For a shape or dtype that is not an image.
    """
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 3 and image.shape[2] in (3, 4):
        code = cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        image = cv2.cvtColor(image, code)
    if image.ndim != 2:
        raise SourceError(f'not an image: shape {image.shape}')
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise SourceError(f'unsupported image type {image.dtype} (mono8 or mono16 only)')
    return image


def fit_roi(image: np.ndarray, width: int, height: int, offset_x: int, offset_y: int,
            mode: str) -> np.ndarray:
    """Return ``image`` cropped (at the offsets) or resized to ``height x width``.

    Parameters
    ----------
    image : numpy.ndarray
        2-D uint8 image.
    width, height : int
        ROI size [px].
    offset_x, offset_y : int
        Top-left corner of a crop; -1 centres the crop on that axis.
    mode : {'crop', 'resize'}
        Crop the ROI out of a larger image, or resize the whole image to it.

    Raises
    ------
    SourceError
        When a crop does not fit in the image.
    """
    h, w = image.shape
    if (h, w) == (height, width):
        return image
    if mode == 'resize':
        return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
    x0 = (w - width) // 2 if offset_x < 0 else offset_x
    y0 = (h - height) // 2 if offset_y < 0 else offset_y
    if x0 < 0 or y0 < 0 or x0 + width > w or y0 + height > h:
        raise SourceError(f'ROI {width}x{height} at ({x0}, {y0}) does not fit in a {w}x{h} '
                          'image; use roi_mode:=resize or smaller offsets')
    return np.ascontiguousarray(image[y0:y0 + height, x0:x0 + width])


# ---------------------------------------------------------------------------- folder


def pace(next_time: float, rate: float, timeout: float) -> Optional[float]:
    """Wait, at most ``timeout`` [s], for the time ``next_time`` of a replay at ``rate`` [Hz].

    Returns
    -------
    float or None
        The time of the frame after (never more than 0.1 s behind now, so that a replay
        that fell behind does not rush), or None when ``timeout`` ran out first.
    """
    delay = next_time - time.monotonic()
    if delay > timeout:
        time.sleep(timeout)
        return None
    if delay > 0:
        time.sleep(delay)
    return max(next_time + 1.0 / rate, time.monotonic() - 0.1)


def read_positions_csv(path: Path) -> Dict[str, np.ndarray]:
    """Read a per-frame CSV with a header naming ``x``, ``y``, ``power`` (any subset).

    An optional ``file`` column names each row's image; without it row k belongs to the
    k-th image. Empty cells are NaN.

    Returns
    -------
    dict
        Column name to array (``file`` as a list of str).

    Raises
    ------
    SourceError
        When the file is unreadable or a number is malformed.
    """
    try:
        with open(path, newline='') as fh:
            rows = list(csv.DictReader(fh))
    except OSError as exc:
        raise SourceError(f'cannot read csv_path {path}: {exc.strerror}') from None
    if not rows:
        raise SourceError(f'csv_path {path} has no rows')
    fields = [k.strip() for k in rows[0].keys() if k is not None]
    known = {'file', 'x', 'y', 'power'}
    if not known.intersection(fields):
        raise SourceError(f'csv_path {path}: header must name some of file, x, y, power; '
                          f'got {", ".join(fields)}')
    out: Dict[str, Any] = {}
    for name in ('x', 'y', 'power'):
        if name not in fields:
            continue
        values = np.full(len(rows), math.nan)
        for i, row in enumerate(rows):
            cell = (row.get(name) or '').strip()
            if cell:
                try:
                    values[i] = float(cell)
                except ValueError:
                    raise SourceError(f'csv_path {path} row {i + 2}: {name} = {cell!r} is '
                                      'not a number') from None
        out[name] = values
    if 'file' in fields:
        out['file'] = [(row.get('file') or '').strip() for row in rows]
    return out


class FolderSource(FrameSource):
    """Image files of a folder in name order, optionally with a CSV of x, y, power.

    Parameters
    ----------
    folder : str
        Directory of image files (:data:`IMAGE_SUFFIXES`).
    width, height, offset_x, offset_y : int
        The ROI (see :func:`fit_roi`).
    roi_mode : {'crop', 'resize'}
        How images of another size are fitted.
    csv_path : str
        Per-frame positions and powers ('' = none).
    rate : float
        Replay rate [Hz] (0: as fast as the node takes them).
    loop : bool
        Start again at the first file when the last one was replayed.
    """

    on_demand = True

    def __init__(self, folder: str, width: int = 64, height: int = 64, offset_x: int = 0,
                 offset_y: int = 0, roi_mode: str = 'crop', csv_path: str = '',
                 rate: float = 0.0, loop: bool = False) -> None:
        self.folder = Path(folder).expanduser()
        self.roi = (width, height, offset_x, offset_y, roi_mode)
        self.csv_path = csv_path
        self.rate = rate
        self.loop = loop
        self.files: List[Path] = []
        self.meta: Dict[str, Any] = {}
        self.index = 0
        self.next_time = 0.0
        self.exhausted = False

    def describe(self) -> str:
        """Return a one-line description for the log."""
        extra = f', positions from {self.csv_path}' if self.csv_path else ''
        return f'folder {self.folder} ({len(self.files)} images{extra})'

    def open(self) -> None:  # noqa: A003 - the source interface
        """List the images (and read the CSV); raise SourceError for an unusable folder."""
        if not self.folder.is_dir():
            raise SourceError(f'folder_path {str(self.folder)!r} is not a readable directory')
        try:
            files = sorted(p for p in self.folder.iterdir()
                           if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
        except OSError as exc:
            raise SourceError(f'cannot list folder_path {self.folder}: {exc.strerror}') from None
        if not files:
            raise SourceError(f'folder_path {self.folder} has no image files '
                              f'({", ".join(IMAGE_SUFFIXES)})')
        self.meta = read_positions_csv(Path(self.csv_path)) if self.csv_path else {}
        if 'file' in self.meta:
            by_name = {p.name: p for p in files}
            missing = [f for f in self.meta['file'] if f not in by_name]
            if missing:
                raise SourceError(f'csv_path {self.csv_path} names {len(missing)} files not in '
                                  f'{self.folder}, e.g. {missing[0]!r}')
            files = [by_name[f] for f in self.meta['file']]
        self.files = files
        self._load(0)   # the first image must be readable and fit the ROI
        self.index = 0
        self.exhausted = False
        self.next_time = time.monotonic()

    def _load(self, k: int) -> np.ndarray:
        path = self.files[k]
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise SourceError(f'cannot read image {path}')
        return fit_roi(to_mono8(image), *self.roi)

    def _value(self, name: str, k: int) -> float:
        values = self.meta.get(name)
        return float(values[k]) if values is not None and k < len(values) else math.nan

    def grab(self, timeout: float) -> Optional[Frame]:
        """Return the next image (paced at ``rate``), or None when the folder is done."""
        if self.index >= len(self.files):
            if not self.loop:
                self.exhausted = True
                time.sleep(min(timeout, 0.01))
                return None
            self.index = 0
        if self.rate > 0:
            paced = pace(self.next_time, self.rate, timeout)
            if paced is None:
                return None
            self.next_time = paced
        k = self.index
        self.index += 1
        try:
            image = self._load(k)
        except SourceError as exc:
            return Frame(None, counter=k, capture_time=time.monotonic(), error=str(exc))
        return Frame(image, counter=k, x=self._value('x', k), y=self._value('y', k),
                     power=self._value('power', k), capture_time=time.monotonic())

    def close(self) -> None:
        """Nothing to release."""


# ---------------------------------------------------------------------------- OpenCV


class OpenCvSource(FrameSource):
    """A V4L2 device (by index) or a video file through OpenCV, as mono8 in the ROI.

    Parameters
    ----------
    device_index : int
        V4L2 device index (``/dev/video<N>``), used when ``video_path`` is empty.
    video_path : str
        Video file to replay ('' = the device).
    width, height, offset_x, offset_y : int
        The ROI (see :func:`fit_roi`).
    roi_mode : {'crop', 'resize'}
        How frames of another size are fitted.
    frame_rate : float
        Requested device rate [Hz]; for a file, the replay rate (0: as fast as taken).
    """

    def __init__(self, device_index: int = 0, video_path: str = '', width: int = 64,
                 height: int = 64, offset_x: int = 0, offset_y: int = 0,
                 roi_mode: str = 'crop', frame_rate: float = 0.0) -> None:
        self.device_index = device_index
        self.video_path = video_path
        self.roi = (width, height, offset_x, offset_y, roi_mode)
        self.frame_rate = frame_rate
        self.cap = None
        self.count = 0
        self.next_time = 0.0
        self.exhausted = False
        self.on_demand = bool(video_path)

    def describe(self) -> str:
        """Return a one-line description for the log."""
        if self.video_path:
            return f'video file {self.video_path}'
        return f'V4L2 device /dev/video{self.device_index}'

    def open(self) -> None:  # noqa: A003 - the source interface
        """Open the device or file; raise SourceError when OpenCV cannot."""
        if self.video_path:
            if not Path(self.video_path).is_file():
                raise SourceError(f'video_path {self.video_path!r} is not a readable file')
            cap = cv2.VideoCapture(self.video_path)
        else:
            cap = cv2.VideoCapture(self.device_index, cv2.CAP_V4L2)
        if not cap.isOpened():
            cap.release()
            raise SourceError(f'OpenCV cannot open {self.describe()}')
        if not self.video_path and self.frame_rate > 0:
            cap.set(cv2.CAP_PROP_FPS, self.frame_rate)
        ok, image = cap.read()
        if not ok:
            cap.release()
            raise SourceError(f'{self.describe()} gives no frame')
        fit_roi(to_mono8(image), *self.roi)
        if self.video_path:
            cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
        self.cap = cap
        self.count = 0
        self.exhausted = False
        self.next_time = time.monotonic()

    def grab(self, timeout: float) -> Optional[Frame]:
        """Return the next frame; None at the end of a file; SourceLost for a device."""
        if self.cap is None:
            raise SourceLost(f'{self.describe()} is not open')
        if self.video_path and self.frame_rate > 0:
            paced = pace(self.next_time, self.frame_rate, timeout)
            if paced is None:
                return None
            self.next_time = paced
        ok, image = self.cap.read()
        if not ok:
            if self.video_path:
                self.exhausted = True
                time.sleep(min(timeout, 0.01))
                return None
            raise SourceLost(f'{self.describe()} stopped giving frames')
        k = self.count
        self.count += 1
        return Frame(fit_roi(to_mono8(image), *self.roi), counter=k,
                     capture_time=time.monotonic())

    def close(self) -> None:
        """Release the capture."""
        if self.cap is not None:
            self.cap.release()
            self.cap = None


# ---------------------------------------------------------------------------- pylon


TRIGGERS = ('free_run', 'hardware')
"""Acquisition modes of a pylon camera."""

REMOVAL_POLL = 0.1
"""Longest time [s] between two IsCameraDeviceRemoved() checks while frames flow."""


class PylonSource(FrameSource):
    """A Basler camera through pypylon (also its emulation, ``PYLON_CAMEMU=<n>``).

    Parameters
    ----------
    serial_number, user_id : str
        Select the camera ('' = not used); with both empty, ``device_index``.
    device_index : int
        Index in the enumerated device list when no serial number or user id is given.
    width, height, offset_x, offset_y : int
        Sensor ROI [px] (offsets -1: centred).
    pixel_format : str
        Only 'Mono8'.
    exposure_us : float
        Exposure time [us].
    gain_db : float
        Gain [dB].
    trigger : {'free_run', 'hardware'}
        Free-run at ``frame_rate``, or one frame per rising edge on ``trigger_line``.
    trigger_line : int
        Input line of the hardware trigger (Line<N>).
    frame_rate : float
        Free-run rate [Hz].
    buffers : int
        Stream buffers (MaxNumBuffer).
    emulation_images : str
        For the emulated camera: a folder or file for its image-file mode ('' = test
        pattern).
    """

    def __init__(self, serial_number: str = '', user_id: str = '', device_index: int = 0,
                 width: int = 64, height: int = 64, offset_x: int = 0, offset_y: int = 0,
                 pixel_format: str = 'Mono8', exposure_us: float = 100.0,
                 gain_db: float = 0.0, trigger: str = 'free_run', trigger_line: int = 1,
                 frame_rate: float = 2000.0, buffers: int = 64,
                 emulation_images: str = '') -> None:
        if pixel_format != 'Mono8':
            raise SourceError(f'pixel_format {pixel_format!r} is not supported: the frames '
                              'are mono8 (set pixel_format:=Mono8)')
        if trigger not in TRIGGERS:
            raise SourceError(f"trigger must be one of {', '.join(TRIGGERS)}, got {trigger!r}")
        self.serial_number, self.user_id, self.device_index = serial_number, user_id, device_index
        self.roi = (width, height, offset_x, offset_y)
        self.pixel_format, self.exposure_us, self.gain_db = pixel_format, exposure_us, gain_db
        self.trigger, self.trigger_line, self.frame_rate = trigger, trigger_line, frame_rate
        self.buffers, self.emulation_images = buffers, emulation_images
        self.camera = None
        self.info = ''
        self.settings: Dict[str, Any] = {}

    def describe(self) -> str:
        """Return a one-line description for the log."""
        return self.info or 'Basler camera (not open)'

    def _select(self, pylon) -> Any:
        tl = pylon.TlFactory.GetInstance()
        devices = list(tl.EnumerateDevices())
        found = ', '.join(f'{d.GetSerialNumber()}'
                          + (f' ({d.GetUserDefinedName()})' if d.GetUserDefinedName() else '')
                          for d in devices) or 'none'
        if self.serial_number:
            match = [d for d in devices if d.GetSerialNumber() == self.serial_number]
            what = f'serial number {self.serial_number!r}'
        elif self.user_id:
            match = [d for d in devices if d.GetUserDefinedName() == self.user_id]
            what = f'user id {self.user_id!r}'
        else:
            match = devices[self.device_index:self.device_index + 1]
            what = f'device index {self.device_index}'
        if not match:
            raise SourceError(f'no Basler camera with {what}; cameras found: {found}')
        return tl.CreateDevice(match[0])

    def open(self) -> None:  # noqa: A003 - the source interface
        """Find, open and configure the camera, then start grabbing."""
        from pypylon import genicam, pylon
        device = self._select(pylon)
        camera = pylon.InstantCamera(device)
        self._removal = _removal_handler(pylon)
        self._removal_checked = time.monotonic()
        try:
            camera.RegisterConfiguration(self._removal, pylon.RegistrationMode_Append,
                                         pylon.Cleanup_None)
            camera.Open()
            self.info = (f'{camera.GetDeviceInfo().GetModelName()} '
                         f'{camera.GetDeviceInfo().GetSerialNumber()}')
            self._configure(camera, genicam)
            camera.MaxNumBuffer.Value = self.buffers
            camera.StartGrabbing(pylon.GrabStrategy_OneByOne)
        except genicam.GenericException as exc:
            _destroy(camera)
            raise SourceError(f'camera {self.info}: {_first_line(exc)}') from None
        except SourceError:
            _destroy(camera)
            raise
        self.camera = camera
        self._pylon = pylon
        self._genicam = genicam

    def _configure(self, camera, genicam) -> None:
        nodes = camera.GetNodeMap()

        def node(*names):
            for name in names:
                n = nodes.GetNode(name)
                if n is not None and genicam.IsWritable(n):
                    return n
            return None

        if genicam.IsWritable(nodes.GetNode('PixelFormat')):
            formats = camera.PixelFormat.GetSymbolics()
            if self.pixel_format not in formats:
                raise SourceError(f'camera {self.info} has no pixel format {self.pixel_format}'
                                  f" (it has {', '.join(formats)})")
            camera.PixelFormat.Value = self.pixel_format
        width, height, ox, oy = self.roi
        camera.OffsetX.Value = 0
        camera.OffsetY.Value = 0
        for name, value in (('Width', width), ('Height', height)):
            param = getattr(camera, name)
            if not param.GetMin() <= value <= param.GetMax() or \
                    (value - param.GetMin()) % param.GetInc():
                raise SourceError(f'camera {self.info}: {name} {value} is not in '
                                  f'{param.GetMin()}..{param.GetMax()} step {param.GetInc()}')
            param.Value = value
        wmax, hmax = camera.WidthMax.Value, camera.HeightMax.Value
        ox = (wmax - width) // 2 if ox < 0 else ox
        oy = (hmax - height) // 2 if oy < 0 else oy
        for name, value in (('OffsetX', ox), ('OffsetY', oy)):
            param = getattr(camera, name)
            value -= (value - param.GetMin()) % param.GetInc()
            if not param.GetMin() <= value <= param.GetMax():
                raise SourceError(f'camera {self.info}: {name} {value} is not in '
                                  f'{param.GetMin()}..{param.GetMax()}')
            param.Value = value
        if node('ExposureAuto') is not None:
            camera.ExposureAuto.Value = 'Off'
        # Set every exposure and rate node the device has: the emulation (like GigE aces)
        # times frames by the *Abs nodes, while it also lists the SFNC ones.
        exposure = None
        for name in ('ExposureTime', 'ExposureTimeAbs'):
            if node(name) is not None:
                exposure = node(name)
                exposure.SetValue(float(self.exposure_us))
        if node('GainAuto') is not None:
            camera.GainAuto.Value = 'Off'
        gain = node('Gain')
        if gain is not None:
            gain.SetValue(float(self.gain_db))
        camera.TriggerSelector.Value = 'FrameStart'
        if self.trigger == 'hardware':
            line = f'Line{self.trigger_line}'
            if line not in camera.TriggerSource.GetSymbolics():
                raise SourceError(f'camera {self.info} has no trigger line {line}')
            camera.TriggerMode.Value = 'On'
            camera.TriggerSource.Value = line
            camera.TriggerActivation.Value = 'RisingEdge'
        else:
            camera.TriggerMode.Value = 'Off'
            enable = node('AcquisitionFrameRateEnable')
            if enable is not None:
                enable.SetValue(True)
            for name in ('AcquisitionFrameRate', 'AcquisitionFrameRateAbs'):
                if node(name) is not None:
                    node(name).SetValue(float(self.frame_rate))
        if self.emulation_images and node('ImageFilename') is not None:
            camera.ImageFilename.Value = str(Path(self.emulation_images).expanduser())
            camera.ImageFileMode.Value = 'On'
            if node('TestImageSelector') is not None:
                camera.TestImageSelector.Value = 'Off'
        resulting = None
        for name in ('ResultingFrameRate', 'ResultingFrameRateAbs'):
            n = nodes.GetNode(name)
            if n is not None and genicam.IsReadable(n):
                resulting = n
                break
        self.settings = {
            'roi': (camera.Width.Value, camera.Height.Value, camera.OffsetX.Value,
                    camera.OffsetY.Value),
            'exposure_us': exposure.GetValue() if exposure is not None else math.nan,
            'resulting_frame_rate': resulting.GetValue() if resulting is not None else math.nan,
        }

    def grab(self, timeout: float) -> Optional[Frame]:
        """Return the next result; a failed buffer is a Frame without image."""
        camera = self.camera
        if camera is None:
            raise SourceLost('camera is not open')
        pylon = self._pylon
        try:
            result = camera.RetrieveResult(max(1, int(timeout * 1000)),
                                           pylon.TimeoutHandling_Return)
        except self._genicam.GenericException as exc:
            raise SourceLost(f'camera {self.info}: grab failed: {_first_line(exc)}') from None
        # pylon (and its emulation) can still hand out buffers after the device has gone, so
        # removal is checked on every grab: the removal event's flag, and (it costs about
        # 2 ms) IsCameraDeviceRemoved() at most every REMOVAL_POLL s.
        now = time.monotonic()
        removed = self._removal.removed
        if not removed and (now - self._removal_checked > REMOVAL_POLL
                            or result is None or not result.IsValid()):
            self._removal_checked = now
            removed = camera.IsCameraDeviceRemoved()
        if removed:
            if result is not None and result.IsValid():
                result.Release()
            raise SourceLost(f'camera {self.info} was removed')
        if result is None or not result.IsValid():
            if not camera.IsGrabbing():
                raise SourceLost(f'camera {self.info} stopped grabbing')
            return None
        try:
            counter = int(result.GetBlockID())
            stamp = int(result.GetTimeStamp())
            if result.GrabSucceeded():
                image = np.array(result.Array, dtype=np.uint8, copy=True)
                return Frame(image, counter=counter, timestamp_ns=stamp, capture_time=now)
            return Frame(None, counter=counter, timestamp_ns=stamp, capture_time=now,
                         error=f'{result.GetErrorDescription()} (0x{result.GetErrorCode():x})')
        finally:
            result.Release()

    def close(self) -> None:
        """Stop grabbing, close and destroy the device."""
        camera, self.camera = self.camera, None
        if camera is not None:
            _destroy(camera)


def _removal_handler(pylon) -> Any:
    """Return a pylon configuration handler whose ``removed`` flag the removal event sets."""

    class RemovalHandler(pylon.ConfigurationEventHandler):

        removed = False

        def OnCameraDeviceRemoved(self, camera) -> None:  # noqa: N802 - pylon's name
            self.removed = True

    return RemovalHandler()


def _destroy(camera) -> None:
    for step in (camera.StopGrabbing, camera.Close, camera.DestroyDevice):
        try:
            step()
        except Exception:  # noqa: B902 - a removed device raises from every call
            pass


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__
