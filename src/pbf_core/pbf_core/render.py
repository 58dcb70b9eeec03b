"""Coaxial melt-pool camera frames from a stated physical chain.

A frame is the image a coaxial near-infrared camera takes of the melt pool: 64 x 64
pixels, 20 um per pixel on the powder bed, centred on the laser spot (the spot is
the corner shared by pixels 31 and 32 in both axes). It is made in four steps.

1. **Surface temperature** (rise over ambient, K)::

       T(x, y) = T_bg(x, y) + eta * P * G_v(x - x_s, y - y_s)

   ``T_bg`` is the *background field*: the temperature of the part from the mesh-level
   thermal model (``pbf_core.thermal``), which carries the heat left by earlier tracks, the
   powder edges and the turnarounds, taken as a value at the spot plus a gradient (a plane
   over the frame) or as a full 64 x 64 patch. ``G_v`` is the sub-mesh moving-source term
   for the melt pool itself, per watt absorbed: the **Rosenthal (1946) thick-plate moving
   point source** on the surface of a semi-infinite body,

       G_v(xi, y) = exp(-v (xi + R) / (2 alpha)) / (2 pi k R),  R = sqrt(xi^2 + y^2)

   with ``xi`` along the scan direction (positive ahead of the spot); or the Gaussian
   Eagar-Tsai (1983) source (``source='eagar_tsai'``). ``G_v`` is averaged over each pixel
   (``supersample`` x ``supersample`` points) and cached per (velocity, direction).

2. **Emission in the camera band**: the spectral radiance of a grey body,
   ``eps * L_planck(lambda, T_amb + T)``, integrated over the band 800-950 nm
   (Gauss-Legendre, 24 nodes). Photo-electrons per pixel
   ``N_e = L_band * A_px * Omega * tau * QE * t_exp / (h c / lambda_c)``, with the
   object-side pixel area ``A_px``, the collection solid angle ``Omega = pi NA^2``,
   the optical transmission ``tau``, the quantum efficiency ``QE`` and the exposure
   ``t_exp``; the sensor saturates at its full well.

3. **8-bit intensity**: ``DN = black + gain * N_e`` (``gain`` in DN per
   electron, 255 DN at full well for 0 dB), clipped to 0..255 and rounded.

4. **Noise**, all from a ``numpy.random.Generator``: shot noise (Poisson, in its
   Gaussian form ``var = N_e``) and read noise (Gaussian, electrons; a window of a
   standard-normal bank drawn once per renderer, at an offset drawn from the caller's
   generator), frame-to-frame jitter of the absorbed power (log-normal; powder packing,
   absorptivity) and of the pool position (whole pixels; scanner jitter), and occasional
   spatter blobs (Gaussian spots of random size and brightness anywhere in the frame).

Calibration: the exposure (equivalently the camera aperture) is the chain's only free
constant. :data:`DEFAULT_EXPOSURE` is the one :func:`calibrate_exposure` finds so that the
noise-free melt-pool area (pixels ``>= 100``, the convention of :mod:`pbf_core.meltpool`) is
40 px at 250 W, 0.8 m/s on the interior background :data:`NOMINAL_INTERIOR_BACKGROUND`.
Constants: the thermal model's steel (``pbf_core.thermal.STEEL``), absorptivity 0.35,
emissivity 0.35 at 0.9 um, a camera after the Basler acA2000-165um, optics NA 0.01,
transmission 0.05, ambient 293.15 K. Their sources and the resulting area and gain:
``docs/design-notes.md``, "Renderer".

Frame axes. ``orientation='machine'`` (default): columns run along +x and rows along +y of
the machine, so the pool's tail points against the scan direction (a coaxial camera looks
through the scanner, its image does not turn with the track). ``orientation='scan'``: columns
run along the scan direction and rows 90 degrees counter-clockwise of it.

Units: positions mm, velocities mm/s, power W, temperatures K rise over ambient
(the project's convention), gradients K/mm.
"""

from dataclasses import dataclass, field, replace
import math
from typing import Dict, Optional, Sequence, Tuple, Union

import numpy as np

__all__ = [
    'DEFAULT_EXPOSURE', 'NOMINAL_INTERIOR_BACKGROUND', 'MeltPoolSource', 'CameraModel',
    'NoiseModel', 'RenderConfig', 'FrameRenderer', 'band_radiance', 'calibrate_exposure',
    'melt_pool_area',
]

_H = 6.62607015e-34
_C = 2.99792458e8
_KB = 1.380649e-23
_C1 = 2.0 * _H * _C ** 2
_C2 = _H * _C / _KB

SOURCES = ('rosenthal', 'eagar_tsai')
ORIENTATIONS = ('machine', 'scan')

NOMINAL_INTERIOR_BACKGROUND = 160.0
"""Background rise [K] at the spot in the part interior used for calibration."""

DEFAULT_EXPOSURE = 3.5111185e-05
"""Calibrated exposure [s] (see the module docstring and :func:`calibrate_exposure`)."""


@dataclass(frozen=True)
class MeltPoolSource:
    """Sub-mesh moving-source model of the melt pool.

    Attributes
    ----------
    conductivity : float
        Thermal conductivity k [W/(m K)].
    density : float
        Density [kg/m^3].
    specific_heat : float
        Specific heat [J/(kg K)].
    absorptivity : float
        Fraction eta of the laser power absorbed.
    source : {'rosenthal', 'eagar_tsai'}
        Point source (Rosenthal) or Gaussian spot (Eagar-Tsai).
    spot_diameter : float
        1/e^2 spot diameter [mm], used by ``'eagar_tsai'`` only (sigma = d / 4).
    """

    conductivity: float = 33.5
    density: float = 7900.0
    specific_heat: float = 706.8
    absorptivity: float = 0.35
    source: str = 'rosenthal'
    spot_diameter: float = 0.07

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ValueError(f'source must be one of {SOURCES}, got {self.source!r}')
        for name in ('conductivity', 'density', 'specific_heat', 'spot_diameter'):
            if not getattr(self, name) > 0:
                raise ValueError(f'{name} must be > 0, got {getattr(self, name)!r}')
        if not 0 < self.absorptivity <= 1:
            raise ValueError(f'absorptivity must be in (0, 1], got {self.absorptivity!r}')

    @property
    def diffusivity(self) -> float:
        """Thermal diffusivity alpha = k / (rho c) [m^2/s]."""
        return self.conductivity / (self.density * self.specific_heat)


@dataclass(frozen=True)
class CameraModel:
    """Coaxial camera: geometry, band, optics and sensor.

    Attributes
    ----------
    shape : tuple of int
        Frame shape (rows, columns).
    pixel_size : float
        Object-side pixel pitch [mm].
    band : tuple of float
        Filter pass band [nm].
    emissivity : float
        Spectral emissivity of the surface in the band (grey body).
    numerical_aperture : float
        Object-side NA of the collection optics.
    transmission : float
        Optical transmission (beam splitter, filter, mirrors).
    quantum_efficiency : float
        Sensor quantum efficiency in the band.
    exposure : float
        Exposure time [s] (the calibrated constant).
    full_well : float
        Full-well capacity [electrons].
    gain_db : float
        Analogue gain [dB]; 0 dB maps the full well to 255 DN.
    black_level : float
        Black level [DN].
    ambient : float
        Absolute ambient temperature [K] (the model's 0).
    """

    shape: Tuple[int, int] = (64, 64)
    pixel_size: float = 0.02
    band: Tuple[float, float] = (800.0, 950.0)
    emissivity: float = 0.35
    numerical_aperture: float = 0.01
    transmission: float = 0.05
    quantum_efficiency: float = 0.3
    exposure: float = DEFAULT_EXPOSURE
    full_well: float = 10500.0
    gain_db: float = 0.0
    black_level: float = 1.0
    ambient: float = 293.15

    def __post_init__(self) -> None:
        if len(self.shape) != 2 or min(self.shape) < 1:
            raise ValueError(f'shape must be two positive ints, got {self.shape!r}')
        if not 0 < self.band[0] < self.band[1]:
            raise ValueError(f'band must be (low, high) nm with 0 < low < high, got {self.band}')
        for name in ('pixel_size', 'emissivity', 'numerical_aperture', 'transmission',
                     'quantum_efficiency', 'exposure', 'full_well', 'ambient'):
            if not getattr(self, name) > 0:
                raise ValueError(f'{name} must be > 0, got {getattr(self, name)!r}')

    @property
    def dn_per_electron(self) -> float:
        """Conversion gain [DN/electron]."""
        return 255.0 / self.full_well * 10.0 ** (self.gain_db / 20.0)

    def electrons_per_radiance(self) -> float:
        """Electrons per pixel per unit band radiance [e- / (W m^-2 sr^-1)]."""
        area = (self.pixel_size * 1e-3) ** 2
        omega = math.pi * self.numerical_aperture ** 2
        photon = _H * _C / (0.5e-9 * (self.band[0] + self.band[1]))
        return (area * omega * self.transmission * self.quantum_efficiency * self.exposure
                / photon)


@dataclass(frozen=True)
class NoiseModel:
    """Noise and fluctuation of the frames.

    Attributes
    ----------
    enabled : bool
        False gives the noise-free frame (the mean image, rounded); no draws.
    read_noise : float
        Read noise [electrons, rms].
    shot_noise : bool
        Poisson shot noise (Gaussian approximation).
    power_jitter : float
        Relative rms frame-to-frame fluctuation of the absorbed power (log-normal).
    position_jitter : float
        Rms jitter of the pool position [px], applied in whole pixels.
    max_shift : int
        Largest position shift [px].
    spatter_rate : float
        Probability that a frame holds spatter (1-3 blobs).
    spatter_peak : tuple of float
        Range of the blob peak signal [DN].
    spatter_radius : tuple of float
        Range of the blob radius (Gaussian sigma) [px].
    subpixel : int
        The spot sits at a random one of ``subpixel`` x ``subpixel`` sub-pixel offsets in
        each frame (the scanner position is continuous), which makes the expected pixel
        count an unbiased estimate of the isotherm area at any scan direction; 1 = off.
    bank_size : int
        Size of the standard-normal bank for shot and read noise.
    bank_seed : int
        Seed of the bank.
    """

    enabled: bool = True
    read_noise: float = 13.0
    shot_noise: bool = True
    power_jitter: float = 0.05
    position_jitter: float = 0.3
    max_shift: int = 2
    spatter_rate: float = 0.02
    spatter_peak: Tuple[float, float] = (80.0, 255.0)
    spatter_radius: Tuple[float, float] = (0.7, 2.0)
    subpixel: int = 4
    bank_size: int = 1 << 18
    bank_seed: int = 20240601

    def __post_init__(self) -> None:
        for name in ('read_noise', 'power_jitter', 'position_jitter', 'spatter_rate'):
            if getattr(self, name) < 0:
                raise ValueError(f'{name} must be >= 0, got {getattr(self, name)!r}')
        if not 0 <= self.spatter_rate <= 1:
            raise ValueError(f'spatter_rate must be in [0, 1], got {self.spatter_rate!r}')
        if self.max_shift < 0:
            raise ValueError(f'max_shift must be >= 0, got {self.max_shift!r}')
        if self.subpixel < 1:
            raise ValueError(f'subpixel must be >= 1, got {self.subpixel!r}')

    @classmethod
    def off(cls) -> 'NoiseModel':
        """Return the noise-free model."""
        return cls(enabled=False)


@dataclass(frozen=True)
class RenderConfig:
    """Everything the renderer needs.

    Attributes
    ----------
    pool : MeltPoolSource
        Sub-mesh source physics.
    camera : CameraModel
        Camera chain.
    noise : NoiseModel
        Noise and jitter.
    orientation : {'machine', 'scan'}
        Frame axes (see the module docstring).
    supersample : int
        Points per pixel side for the pixel average of the source kernel.
    threshold : int
        Melt-pool threshold [DN], inclusive (``>=``) as in :mod:`pbf_core.meltpool`.
    gradient_radius : float
        The background plane ``T_bg + g . r`` is a local linearisation: each coordinate of
        ``r`` is clipped to +-``gradient_radius`` [mm] (flat beyond), so a steep gradient
        (the ridge of the previous track) is not extrapolated across the whole frame.
    """

    pool: MeltPoolSource = field(default_factory=MeltPoolSource)
    camera: CameraModel = field(default_factory=CameraModel)
    noise: NoiseModel = field(default_factory=NoiseModel)
    orientation: str = 'machine'
    supersample: int = 4
    threshold: int = 100
    gradient_radius: float = 0.1

    def __post_init__(self) -> None:
        if self.orientation not in ORIENTATIONS:
            raise ValueError(
                f'orientation must be one of {ORIENTATIONS}, got {self.orientation!r}')
        if self.supersample < 1:
            raise ValueError(f'supersample must be >= 1, got {self.supersample!r}')
        if not self.gradient_radius >= 0:
            raise ValueError(f'gradient_radius must be >= 0 mm, got {self.gradient_radius!r}')


def band_radiance(temperature: Union[float, np.ndarray], band: Sequence[float] = (800.0, 950.0),
                  emissivity: float = 1.0, nodes: int = 24) -> np.ndarray:
    """Grey-body radiance integrated over a spectral band.

    Parameters
    ----------
    temperature : float or array_like
        Absolute temperature [K], > 0.
    band : (float, float)
        Band edges [nm].
    emissivity : float
        Grey-body emissivity.
    nodes : int
        Gauss-Legendre nodes.

    Returns
    -------
    numpy.ndarray
        ``eps * int L_planck(lambda, T) dlambda`` [W m^-2 sr^-1].
    """
    t = np.asarray(temperature, dtype=np.float64)
    x, w = np.polynomial.legendre.leggauss(nodes)
    lo, hi = band[0] * 1e-9, band[1] * 1e-9
    lam = 0.5 * (hi - lo) * x + 0.5 * (hi + lo)
    w = 0.5 * (hi - lo) * w
    arg = _C2 / (lam * t[..., None])
    spec = _C1 / lam ** 5 / np.expm1(np.minimum(arg, 700.0))
    return emissivity * np.sum(w * spec, axis=-1)


def _source_kernel(pool: MeltPoolSource, velocity: float, u: np.ndarray,
                   w: np.ndarray) -> np.ndarray:
    """Temperature rise per absorbed watt at points ``(u, w)`` [m] in scan axes."""
    k = pool.conductivity
    alpha = pool.diffusivity
    v = velocity * 1e-3
    if pool.source == 'rosenthal':
        r = np.maximum(np.hypot(u, w), 1e-7)      # 0.1 um: only the singular point itself
        return np.exp(-v * (u + r) / (2.0 * alpha)) / (2.0 * math.pi * k * r)
    # Eagar-Tsai: superposition of instantaneous Gaussian surface sources,
    # T = int_0^inf 2/(rho c) / (2 pi (2 a t + s^2)) / sqrt(4 pi a t)
    #       * exp(-((u + v t)^2 + w^2) / (2 (2 a t + s^2))) dt,  t = tau^2.
    sig = pool.spot_diameter * 1e-3 / 4.0
    rho_c = pool.density * pool.specific_heat
    t_max = 200.0 * alpha / max(v, 1e-6) ** 2 + 50.0 * sig ** 2 / alpha + 1e-3
    x, wt = np.polynomial.legendre.leggauss(24)
    edges = np.sqrt(t_max) * np.linspace(0.0, 1.0, 21) ** 2
    out = np.zeros(np.broadcast(u, w).shape)
    for a, b in zip(edges[:-1], edges[1:]):
        tau = 0.5 * (b - a) * x + 0.5 * (b + a)
        wgt = 0.5 * (b - a) * wt
        for ti, wi in zip(tau, wgt):
            t = ti * ti
            s2 = 2.0 * alpha * t + sig ** 2
            # dt = 2 tau dtau absorbs the t^-1/2 of the surface Green's function
            out += wi * 4.0 * np.exp(-((u + v * t) ** 2 + w ** 2) / (2.0 * s2)) / (
                rho_c * 2.0 * math.pi * s2 * math.sqrt(4.0 * math.pi * alpha))
    return out


LIT_LEVELS = 40
"""Levels of :meth:`FrameRenderer.lit_boxes`: ``max * 10 ** (-j / 4)``, ``j = 0 .. 39``."""

_SHARED_LUTS: Dict[CameraModel, tuple] = {}
_SHARED_BOXES: Dict[int, Tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
_SHARED_BANKS: Dict[tuple, np.ndarray] = {}
_SHARED_KERNELS: Dict[tuple, Dict[tuple, np.ndarray]] = {}


class FrameRenderer:
    """Render coaxial melt-pool frames (precomputed grids, vectorised).

    Parameters
    ----------
    config : RenderConfig, optional
        Physics, camera and noise; defaults are the calibrated 316L setting.

    Notes
    -----
    The mean signal is a lookup table in temperature (linear interpolation on a
    0.25 K grid over the range where the signal is between 1e-3 DN and the full
    well; error < 1e-4 DN). Source kernels are cached per (velocity, direction). The
    table, the noise bank and the kernel cache are shared (read only) by all renderers of
    the same camera / source settings in the process, so a new renderer per layer costs
    nothing after the first.
    """

    _LUT_STEP = 0.25

    def __init__(self, config: Optional[RenderConfig] = None) -> None:
        self.config = config if config is not None else RenderConfig()
        cam = self.config.camera
        ny, nx = cam.shape
        self.shape = (ny, nx)
        m = self.config.noise.max_shift if self.config.noise.enabled else 0
        self._margin = m
        # pixel-centre offsets from the spot [mm], frame axes
        self._cols = (np.arange(nx) - (nx - 1) / 2.0) * cam.pixel_size
        self._rows = (np.arange(ny) - (ny - 1) / 2.0) * cam.pixel_size
        self._fx, self._fy = np.meshgrid(self._cols, self._rows)
        rg = self.config.gradient_radius
        self._fx = np.clip(self._fx, -rg, rg).astype(np.float32)
        self._fy = np.clip(self._fy, -rg, rg).astype(np.float32)
        # tables shared by every renderer of the same settings (read only; ~0.2 s to build:
        # the band-signal table, the noise bank, the kernels seen so far)
        kkey = (self.config.pool, cam, m, self.config.supersample)
        self._kernels: Dict[Tuple[float, float], np.ndarray] = _SHARED_KERNELS.setdefault(
            kkey, {})
        self._build_lut()
        self._buf = np.empty(self.shape, dtype=np.float32)
        self._bank: Optional[np.ndarray] = None
        if self.config.noise.enabled:
            nz = self.config.noise
            bkey = (nz.bank_seed, nz.bank_size + ny * nx)
            bank = _SHARED_BANKS.get(bkey)
            if bank is None:
                bank_rng = np.random.default_rng(nz.bank_seed)
                bank = bank_rng.standard_normal(nz.bank_size + ny * nx, dtype=np.float32)
                bank.flags.writeable = False
                _SHARED_BANKS[bkey] = bank
            self._bank = bank

    # ------------------------------------------------------------------ tables
    def _build_lut(self) -> None:
        cam = self.config.camera
        e_per_l = cam.electrons_per_radiance()
        g = cam.dn_per_electron
        self._e_per_l = e_per_l

        def electrons(t_rise: np.ndarray) -> np.ndarray:
            return e_per_l * band_radiance(cam.ambient + t_rise, cam.band, cam.emissivity)

        self._electrons = electrons
        shared = _SHARED_LUTS.get(cam)
        if shared is not None:
            (self._t_lo, self._lut_e, self._lut_n, self._lut_dn, self._lut_slope,
             self.saturation_rise) = shared
            return
        # range: from 1e-3 DN of signal to the full well
        lo, hi = 0.0, 1.0e5
        t_lo = self._invert(electrons, 1e-3 / g, lo, hi)
        t_hi = self._invert(electrons, cam.full_well, lo, hi)
        n = int(math.ceil((t_hi - t_lo) / self._LUT_STEP)) + 2
        grid = t_lo + self._LUT_STEP * np.arange(n)
        sig = np.minimum(electrons(grid), cam.full_well)
        self._t_lo = float(t_lo)
        self._lut_e = sig.astype(np.float64)
        self._lut_n = n
        self._lut_dn = (cam.black_level + g * sig).astype(np.float32)
        self._lut_slope = np.append(np.diff(self._lut_dn), np.float32(0.0)).astype(np.float32)
        self.saturation_rise = float(t_hi)
        """Temperature rise [K] at which a pixel reaches the full well."""
        for a in (self._lut_e, self._lut_dn, self._lut_slope):
            a.flags.writeable = False
        _SHARED_LUTS[cam] = (self._t_lo, self._lut_e, self._lut_n, self._lut_dn,
                             self._lut_slope, self.saturation_rise)

    @staticmethod
    def _invert(func, target: float, lo: float, hi: float) -> float:
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            before = (lo, hi)
            if func(np.array(mid)) < target:
                lo = mid
            else:
                hi = mid
            if (lo, hi) == before:      # a fixed point: the remaining passes change nothing
                break
        return 0.5 * (lo + hi)

    def threshold_rise(self, threshold: Optional[float] = None) -> float:
        """Temperature rise [K] whose noise-free pixel value is ``threshold`` DN.

        Parameters
        ----------
        threshold : float, optional
            Value in DN; default the configured melt-pool threshold. The noise-free
            pixel is ``round(DN)``, so the returned rise is where DN = threshold - 0.5.
        """
        cam = self.config.camera
        thr = self.config.threshold if threshold is None else threshold
        target = (thr - 0.5 - cam.black_level) / cam.dn_per_electron
        return self._invert(self._electrons, target, 0.0, 1.0e5)

    def kernel(self, velocity: float, direction: float,
               offset: Tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
        """Pixel-averaged source kernel [K per absorbed W] for a scan state.

        Parameters
        ----------
        velocity : float
            Scan speed [mm/s], > 0.
        direction : float
            Scan direction [rad] from +x (machine axes).
        offset : (float, float)
            Sub-pixel offset of the spot (rows, columns) [px] from the frame centre.

        Returns
        -------
        numpy.ndarray
            float32 array of shape ``(ny + 2 m, nx + 2 m)``, ``m`` the jitter margin.
        """
        if self.config.orientation == 'scan':
            direction = 0.0
        key = (round(float(velocity), 3), round(float(direction) % (2 * math.pi), 4),
               float(offset[0]), float(offset[1]))
        ker = self._kernels.get(key)
        if ker is not None:
            return ker
        cam = self.config.camera
        ny, nx = self.shape
        m = self._margin
        s = self.config.supersample
        sub = (np.arange(s) + 0.5) / s - 0.5
        cols = ((np.arange(-m, nx + m) - (nx - 1) / 2.0 - key[3])[:, None]
                + sub[None, :]).ravel()
        rows = ((np.arange(-m, ny + m) - (ny - 1) / 2.0 - key[2])[:, None]
                + sub[None, :]).ravel()
        fx, fy = np.meshgrid(cols * cam.pixel_size * 1e-3, rows * cam.pixel_size * 1e-3)
        c, sn = math.cos(key[1]), math.sin(key[1])
        u = c * fx + sn * fy
        w = -sn * fx + c * fy
        g = _source_kernel(self.config.pool, max(velocity, 1e-9), u, w)
        g = g.reshape(ny + 2 * m, s, nx + 2 * m, s).mean(axis=(1, 3))
        ker = (self.config.pool.absorptivity * g).astype(np.float32)
        ker.flags.writeable = False
        if len(self._kernels) > 4096:
            self._kernels.clear()
        self._kernels[key] = ker
        return ker

    # --------------------------------------------------------------- rendering
    def temperature(self, power: float, velocity: float, direction: float,
                    background: Union[float, np.ndarray] = 0.0,
                    gradient: Tuple[float, float] = (0.0, 0.0),
                    shift: Tuple[int, int] = (0, 0)) -> np.ndarray:
        """Surface temperature rise over the frame [K] (step 1 of the chain).

        Parameters
        ----------
        power : float
            Laser power [W] (already including any jitter); 0 for laser off.
        velocity : float
            Scan speed [mm/s].
        direction : float
            Scan direction [rad] from +x.
        background : float or ndarray
            Background rise at the spot [K], or a full frame-shaped patch [K].
        gradient : (float, float)
            Background gradient (dT/dx, dT/dy) in machine axes [K/mm]; used only
            with a scalar ``background``, within ``gradient_radius`` of the spot.
        shift : (int, int)
            Pool position shift (rows, columns) [px], within the jitter margin.

        Returns
        -------
        numpy.ndarray
            float32 array of the frame shape (a new array).
        """
        out = np.empty(self.shape, dtype=np.float32)
        self._temperature(out, power, velocity, direction, background, gradient, shift)
        return out

    def _temperature(self, out: np.ndarray, power: float, velocity: float, direction: float,
                     background, gradient, shift, offset=(0.0, 0.0)) -> None:
        ny, nx = self.shape
        if power > 0 and velocity > 0:
            m = self._margin
            dy, dx = shift
            ker = self.kernel(velocity, direction, offset)
            np.multiply(ker[m + dy:m + dy + ny, m + dx:m + dx + nx], np.float32(power), out=out)
        else:
            out.fill(0.0)
        if np.ndim(background) == 0:
            gx, gy = gradient
            if self.config.orientation == 'scan':
                c, s = math.cos(direction), math.sin(direction)
                gx, gy = c * gx + s * gy, -s * gx + c * gy
            out += np.float32(background)
            if gx != 0.0:
                out += np.float32(gx) * self._fx
            if gy != 0.0:
                out += np.float32(gy) * self._fy
        else:
            bg = np.asarray(background, dtype=np.float32)
            if bg.shape != self.shape:
                raise ValueError(f'background patch must have shape {self.shape}, got {bg.shape}')
            out += bg

    def mean_signal(self, temperature: np.ndarray) -> np.ndarray:
        """Noise-free signal [DN, float32, unclipped above 255] of a temperature field."""
        u = (temperature - np.float32(self._t_lo)) * np.float32(1.0 / self._LUT_STEP)
        np.clip(u, 0.0, self._lut_n - 1, out=u)
        i = u.astype(np.int32)
        u -= i
        out = self._lut_dn[i]
        out += self._lut_slope[i] * u
        return out

    def _signal_into(self, temperature: np.ndarray) -> np.ndarray:
        """:meth:`mean_signal` (the same float32 operations) into the renderer's buffers."""
        bufs = self.__dict__.get('_sig_bufs')
        if bufs is None:
            bufs = (np.empty(self.shape, np.float32), np.empty(self.shape, np.int32),
                    np.empty(self.shape, np.float32), np.empty(self.shape, np.float32))
            self._sig_bufs = bufs
        u, i, out, tmp = bufs
        np.subtract(temperature, np.float32(self._t_lo), out=u)
        u *= np.float32(1.0 / self._LUT_STEP)
        np.clip(u, 0.0, self._lut_n - 1, out=u)
        np.copyto(i, u, casting='unsafe')
        u -= i
        np.take(self._lut_dn, i, out=out)
        np.take(self._lut_slope, i, out=tmp)
        tmp *= u
        out += tmp
        return out

    def render(self, power: float, velocity: float, direction: float,
               background: Union[float, np.ndarray] = 0.0,
               gradient: Tuple[float, float] = (0.0, 0.0),
               rng: Optional[np.random.Generator] = None) -> np.ndarray:
        """Render one mono8 frame.

        Parameters
        ----------
        power : float
            Commanded laser power [W] (0 = off).
        velocity : float
            Scan speed [mm/s].
        direction : float
            Scan direction [rad] from +x.
        background : float or ndarray
            Background rise at the spot [K] or a frame-shaped patch [K].
        gradient : (float, float)
            Background gradient (dT/dx, dT/dy) [K/mm] (scalar background only).
        rng : numpy.random.Generator, optional
            Required when noise is enabled; untouched otherwise.

        Returns
        -------
        numpy.ndarray
            uint8 frame of the camera shape.
        """
        nz = self.config.noise
        if not nz.enabled:
            t = self._buf
            self._temperature(t, power, velocity, direction, background, gradient, (0, 0))
            sig = self._signal_into(t)
            np.clip(sig, 0.0, 255.0, out=sig)
            sig += np.float32(0.5)
            return sig.astype(np.uint8)
        if rng is None:
            raise ValueError('rng (numpy.random.Generator) is required when noise is enabled')
        # draws in a fixed order: jitter (3 normals), sub-pixel cell, bank offset, spatter
        jit = rng.standard_normal(3)
        ns = nz.subpixel
        cell = int(rng.integers(0, ns * ns)) if ns > 1 else 0
        off = ((cell // ns + 0.5) / ns - 0.5, (cell % ns + 0.5) / ns - 0.5) if ns > 1 else (
            0.0, 0.0)
        p = power * math.exp(nz.power_jitter * jit[0] - 0.5 * nz.power_jitter ** 2)
        m = self._margin
        shift = (int(min(m, max(-m, round(nz.position_jitter * jit[1])))),
                 int(min(m, max(-m, round(nz.position_jitter * jit[2])))))
        t = self._buf
        self._temperature(t, p, velocity, direction, background, gradient, shift, off)
        sig = self._signal_into(t)
        cam = self.config.camera
        g = np.float32(cam.dn_per_electron)
        start = int(rng.integers(0, nz.bank_size))
        n = self.shape[0] * self.shape[1]
        z = self._bank[start:start + n].reshape(self.shape)
        if rng.random() < nz.spatter_rate:
            self._add_spatter(sig, rng)
        # variance in DN^2: shot g * (DN - black) + (g * read)^2
        var = self._sig_bufs[3]             # free again once the signal is made
        np.subtract(sig, np.float32(cam.black_level), out=var)
        np.maximum(var, 0.0, out=var)
        if nz.shot_noise:
            var *= g
        else:
            var.fill(0.0)
        var += np.float32((cam.dn_per_electron * nz.read_noise) ** 2)
        np.sqrt(var, out=var)
        var *= z
        sig += var
        np.clip(sig, 0.0, 255.0, out=sig)
        sig += np.float32(0.5)
        return sig.astype(np.uint8)

    def lit_boxes(self, velocity: float, direction: float,
                  offset: Tuple[float, float] = (0.0, 0.0)) -> Tuple[np.ndarray, np.ndarray]:
        """Bounding boxes of the kernel's values above each of :data:`LIT_LEVELS` levels.

        Returns ``(levels, boxes)``: ``levels[j]`` [K/W] and ``boxes[j] = (r0, r1, c0, c1)``,
        the half-open rows and columns of :meth:`kernel` (margin included) outside which
        every value is below ``levels[j]``. Cached with the kernel.
        """
        ker = self.kernel(velocity, direction, offset)
        got = _SHARED_BOXES.get(id(ker))
        if got is not None and got[0] is ker:
            return got[1], got[2]
        levels = float(ker.max()) * 10.0 ** (-np.arange(LIT_LEVELS) / 4.0)
        boxes = np.zeros((LIT_LEVELS, 4), np.int64)
        for axis, col in ((1, 0), (0, 2)):
            peak = ker.max(axis=axis)
            hit = peak[None, :] >= levels[:, None]
            boxes[:, col] = np.argmax(hit, axis=1)
            boxes[:, col + 1] = hit.shape[1] - np.argmax(hit[:, ::-1], axis=1)
        if len(_SHARED_BOXES) > 4096:
            _SHARED_BOXES.clear()
        _SHARED_BOXES[id(ker)] = (ker, levels, boxes)
        return levels, boxes

    def cell_offset(self, cell: int) -> Tuple[float, float]:
        """Sub-pixel offset (rows, columns) [px] of the noise model's cell ``cell``."""
        ns = self.config.noise.subpixel
        if ns <= 1:
            return (0.0, 0.0)
        return ((cell // ns + 0.5) / ns - 0.5, (cell % ns + 0.5) / ns - 0.5)

    def tables(self) -> Dict[str, object]:
        """Return the read-only tables of the chain, for a compiled renderer of the same frames.

        Keys: ``t_lo``, ``inv_step`` (band-signal table origin [K] and 1 / step [1/K]),
        ``lut_dn``, ``lut_slope`` (float32), ``fx``, ``fy`` (float32 pixel offsets [mm],
        clipped to ``gradient_radius``), ``margin`` (jitter margin [px]), ``bank`` (float32
        standard normals, empty without noise).
        """
        return {'t_lo': float(self._t_lo), 'inv_step': float(np.float32(1.0 / self._LUT_STEP)),
                'lut_dn': self._lut_dn, 'lut_slope': self._lut_slope, 'fx': self._fx,
                'fy': self._fy, 'margin': int(self._margin),
                'bank': self._bank if self._bank is not None else np.zeros(1, np.float32)}

    def dark_values(self) -> np.ndarray:
        """uint8 value of a pixel below the band-signal table at each noise-bank offset.

        Such a pixel holds the table's first value; with noise its frame value depends only
        on the bank entry it takes (:mod:`pbf_core.plant_engine` copies these instead of
        computing the dark part of a frame). Without noise one value. Cached.
        """
        got = self.__dict__.get('_dark')
        if got is None:
            from .plant_engine import dark_bank
            cam = self.config.camera
            nz = self.config.noise
            bank = self._bank if self._bank is not None else np.zeros(1, np.float32)
            got = dark_bank(self._lut_dn[0], bank, nz.enabled, nz.shot_noise,
                            float((cam.dn_per_electron * nz.read_noise) ** 2),
                            cam.black_level, cam.dn_per_electron)
            got.flags.writeable = False
            self._dark = got
        return got

    def _add_spatter(self, sig: np.ndarray, rng: np.random.Generator) -> None:
        nz = self.config.noise
        ny, nx = self.shape
        count = int(rng.integers(1, 4))
        for _ in range(count):
            cy = rng.uniform(0, ny - 1)
            cx = rng.uniform(0, nx - 1)
            rad = rng.uniform(*nz.spatter_radius)
            peak = rng.uniform(*nz.spatter_peak)
            h = int(math.ceil(3 * rad))
            y0, y1 = max(0, int(cy) - h), min(ny, int(cy) + h + 2)
            x0, x1 = max(0, int(cx) - h), min(nx, int(cx) + h + 2)
            yy = np.arange(y0, y1)[:, None] - cy
            xx = np.arange(x0, x1)[None, :] - cx
            sig[y0:y1, x0:x1] += (peak * np.exp(-(yy * yy + xx * xx) / (2 * rad * rad))
                                  ).astype(np.float32)


def melt_pool_area(renderer: FrameRenderer, power: float, velocity: float = 800.0,
                   direction: float = 0.0, background: float = NOMINAL_INTERIOR_BACKGROUND,
                   gradient: Tuple[float, float] = (0.0, 0.0)) -> int:
    """Noise-free melt-pool area [px]: pixels whose rounded value is ``>= threshold``.

    Parameters
    ----------
    renderer : FrameRenderer
        The renderer (its noise settings are ignored).
    power, velocity, direction, background, gradient
        As in :meth:`FrameRenderer.render`.

    Returns
    -------
    int
        Pixel count.
    """
    t = renderer.temperature(power, velocity, direction, background, gradient)
    sig = renderer.mean_signal(t)
    np.clip(sig, 0.0, 255.0, out=sig)
    return int(np.count_nonzero(np.floor(sig + 0.5) >= renderer.config.threshold))


def calibrate_exposure(config: Optional[RenderConfig] = None, target_area: int = 40,
                       power: float = 250.0, velocity: float = 800.0,
                       background: float = NOMINAL_INTERIOR_BACKGROUND) -> RenderConfig:
    """Find the exposure giving ``target_area`` px at a nominal state (noise-free).

    A pixel of rise ``T`` is counted when ``round(black + g N_e) >= threshold``, with
    ``N_e`` proportional to the exposure, so it enters the melt pool at the exposure
    ``t_j = (threshold - 0.5 - black) / (g N_e(T_j) / t_exp)``. Sorting these gives
    the area as a step function of the exposure; the result is the geometric
    middle of the step at ``target_area`` (or the first exposure above it when the
    area jumps over the target).

    Parameters
    ----------
    config : RenderConfig, optional
        Starting configuration (its exposure is replaced).
    target_area : int
        Wanted area [px].
    power : float
        Nominal power [W].
    velocity : float
        Nominal speed [mm/s].
    background : float
        Background rise at the spot [K].

    Returns
    -------
    RenderConfig
        ``config`` with the calibrated ``camera.exposure``.
    """
    cfg = config if config is not None else RenderConfig()
    cam = cfg.camera
    base = replace(cfg, noise=NoiseModel.off(), camera=replace(cam, exposure=1.0))
    ren = FrameRenderer(base)
    t = ren.temperature(power, velocity, 0.0, background).astype(np.float64).ravel()
    e_unit = ren._e_per_l * band_radiance(cam.ambient + t, cam.band, cam.emissivity)
    need = (cfg.threshold - 0.5 - cam.black_level) / cam.dn_per_electron
    t_enter = np.sort(need / np.maximum(e_unit, 1e-300))
    n = int(target_area)
    if not 1 <= n < t_enter.size:
        raise ValueError(f'target_area must be in 1..{t_enter.size - 1}, got {target_area!r}')
    lo, hi = t_enter[n - 1], t_enter[n]
    if hi <= lo * (1 + 1e-12):
        raise ValueError(f'area {n} px is not reachable (ties in the kernel); use {n + 1}')
    exp = math.sqrt(lo * hi)
    return replace(cfg, camera=replace(cam, exposure=float(exp)))
