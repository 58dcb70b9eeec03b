"""RTC5 list-command export of a layer's SCAN job (text, one command per line).

The file states its conversions in a ``;`` comment header:

* coordinates: ``bits = round(mm * calibration)`` about the field centre (plate ``(0, 0)``
  by default), with ``calibration = 2**20 / field_size`` bits/mm unless given (the RTC5's
  20-bit signed range, ``-524288 .. 524287``, spans the field);
* speeds: ``set_mark_speed`` / ``set_jump_speed`` in bits/ms (``mm/s * calibration / 1000``),
  as the RTC5 takes them;
* power: ``write_da_x <channel> <dac>`` (the list command ``write_da_x_list``) with
  ``dac = round(P / laser_max_power * (2**dac_bits - 1))``; default 12 bits, 400 W full
  scale, so one DAC step is 0.098 W. It is written before the first mark and before every
  mark whose power differs from the previous one.

* delays (the job's velocity profiles, microseconds in the SCAN XML): ``set_laser_delays
  on off`` in 0.5 us units and ``set_scanner_delays jump mark polygon`` in 10 us units, the
  RTC5's units, rounded; written before the first mark and again before a mark whose
  profile's delays differ (each mark takes all five from its own velocity profile).

Commands: ``set_start_list 1``, ``set_jump_speed``, ``set_mark_speed``,
``set_laser_delays``, ``set_scanner_delays``, ``jump_abs X Y``, ``write_da_x N V``,
``mark_abs X Y``, ``set_end_of_list``. A jump segment of the job (zero power) and the move to
a new path's start become ``jump_abs``.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
import os
from typing import Dict, List, Optional, Tuple, Union

import numpy as np

from .jobfile import atomic_write, DELAY_FIELDS, ScanJob

__all__ = ['Rtc5Config', 'Rtc5List', 'render_rtc5', 'write_rtc5', 'read_rtc5']

_BITS_RANGE = (-(1 << 19), (1 << 19) - 1)


@dataclass(frozen=True)
class Rtc5Config:
    """Conversion of a job to RTC5 units.

    Parameters
    ----------
    field_size : float
        Edge of the square scan field [mm].
    calibration : float or None
        Bits per mm; None gives ``2**20 / field_size``.
    centre : (float, float)
        Plate position of the field centre [mm].
    laser_max_power : float
        Power at full-scale DAC [W].
    dac_bits : int
        DAC resolution (RTC5 analog outputs: 12 bits).
    dac_channel : int
        Analog output used for power (1 or 2).
    """

    field_size: float = 100.0
    calibration: Optional[float] = None
    centre: Tuple[float, float] = (0.0, 0.0)
    laser_max_power: float = 400.0
    dac_bits: int = 12
    dac_channel: int = 1

    def __post_init__(self) -> None:
        if not (self.field_size > 0 and math.isfinite(self.field_size)):
            raise ValueError(f'field_size must be > 0, got {self.field_size!r}')
        if self.calibration is not None and not self.calibration > 0:
            raise ValueError(f'calibration must be > 0, got {self.calibration!r}')
        if not self.laser_max_power > 0:
            raise ValueError(f'laser_max_power must be > 0, got {self.laser_max_power!r}')
        if self.dac_channel not in (1, 2):
            raise ValueError(f'dac_channel must be 1 or 2, got {self.dac_channel!r}')

    @property
    def bits_per_mm(self) -> float:
        """Calibration factor [bits/mm]."""
        return (1 << 20) / self.field_size if self.calibration is None else self.calibration

    @property
    def dac_full_scale(self) -> int:
        """Largest DAC value."""
        return (1 << self.dac_bits) - 1

    def dac(self, power: np.ndarray) -> np.ndarray:
        """DAC value of ``power`` [W]."""
        p = np.asarray(power, dtype=float)
        return np.rint(p / self.laser_max_power * self.dac_full_scale).astype(np.int64)

    def power(self, dac: np.ndarray) -> np.ndarray:
        """Power [W] of a DAC value (inverse of :meth:`dac` up to half a step)."""
        return np.asarray(dac, dtype=float) * self.laser_max_power / self.dac_full_scale


def _bits(config: Rtc5Config, xy: np.ndarray) -> np.ndarray:
    b = np.rint((np.asarray(xy, float) - np.asarray(config.centre)) * config.bits_per_mm)
    if b.size and (b.min() < _BITS_RANGE[0] or b.max() > _BITS_RANGE[1]):
        raise ValueError(f'job leaves the {config.field_size} mm scan field '
                         f'(bits {int(b.min())} .. {int(b.max())})')
    return b.astype(np.int64)


def render_rtc5(job: ScanJob, config: Optional[Rtc5Config] = None) -> str:
    """RTC5 list text of ``job`` (see the module docstring).

    Raises
    ------
    ValueError
        If a mark has an unknown power or velocity, a power above ``laser_max_power``, or a
        point lies outside the field.
    """
    cfg = Rtc5Config() if config is None else config
    seg = job.segments()
    marks = ~seg.jump
    if np.any(~np.isfinite(seg.power[marks])) or np.any(~np.isfinite(seg.velocity)):
        raise ValueError('every segment needs a known power and velocity for RTC5 export')
    if np.any(seg.power > cfg.laser_max_power) or np.any(seg.power < 0):
        raise ValueError(f'powers must lie in [0, {cfg.laser_max_power}] W')
    k = cfg.bits_per_mm
    ends = _bits(cfg, seg.ends)
    starts = _bits(cfg, seg.starts)
    dac = cfg.dac(seg.power)
    out = ['; pbf_core RTC5 list file (one list command per line)',
           f'; layer: {job.layer_num}',
           f'; field_size_mm: {cfg.field_size!r}',
           f'; calibration_bits_per_mm: {k!r}',
           f'; field_centre_mm: {float(cfg.centre[0])!r} {float(cfg.centre[1])!r}',
           '; coordinates: bits = round((mm - field_centre_mm) * calibration_bits_per_mm)',
           '; speeds: bits/ms = mm/s * calibration_bits_per_mm / 1000',
           f'; power_to_dac: dac = round(P_W / {cfg.laser_max_power!r} * '
           f'{cfg.dac_full_scale}) on analog output {cfg.dac_channel} '
           f'({cfg.dac_bits}-bit, write_da_x = write_da_{cfg.dac_channel}_list)',
           f'; dac_to_power: P_W = dac * {cfg.laser_max_power!r} / {cfg.dac_full_scale}',
           '; laser_delays: set_laser_delays on off, units of 0.5 us',
           '; scanner_delays: set_scanner_delays jump mark polygon, units of 10 us',
           'set_start_list 1']
    jump_speed = seg.velocity[seg.jump][0] if np.any(seg.jump) else None
    if jump_speed is None:
        jumps = [p for p in job.velocity_profiles.values() if p.profile_id == 'jump']
        jump_speed = jumps[0].velocity if jumps else None
    if jump_speed is not None:
        out.append(f'set_jump_speed {float(jump_speed) * k / 1000.0!r}')
    d_us = seg.delays if seg.delays is not None else np.zeros((len(ends), len(DELAY_FIELDS)))
    if np.any(~np.isfinite(d_us[marks])) or np.any(d_us[marks] < 0):
        raise ValueError('every mark needs known delays >= 0 for RTC5 export')
    col = {name: i for i, name in enumerate(DELAY_FIELDS)}
    cur = None
    cur_dac = None
    cur_speed = None
    cur_laser = None
    cur_scanner = None
    for i in range(len(ends)):
        if seg.jump[i]:
            out.append(f'jump_abs {ends[i, 0]} {ends[i, 1]}')
            cur = (ends[i, 0], ends[i, 1])
            continue
        start = (starts[i, 0], starts[i, 1])
        if cur != start:
            out.append(f'jump_abs {start[0]} {start[1]}')
        if seg.velocity[i] != cur_speed:
            cur_speed = seg.velocity[i]
            out.append(f'set_mark_speed {float(cur_speed) * k / 1000.0!r}')
        laser = tuple(int(round(d_us[i, col[f]] * 2.0))
                      for f in ('laser_on_delay', 'laser_off_delay'))
        if laser != cur_laser:
            cur_laser = laser
            out.append(f'set_laser_delays {laser[0]} {laser[1]}')
        scanner = tuple(int(round(d_us[i, col[f]] / 10.0))
                        for f in ('jump_delay', 'mark_delay', 'polygon_delay'))
        if scanner != cur_scanner:
            cur_scanner = scanner
            out.append(f'set_scanner_delays {scanner[0]} {scanner[1]} {scanner[2]}')
        if dac[i] != cur_dac:
            cur_dac = dac[i]
            out.append(f'write_da_x {cfg.dac_channel} {cur_dac}')
        out.append(f'mark_abs {ends[i, 0]} {ends[i, 1]}')
        cur = (ends[i, 0], ends[i, 1])
    out.append('set_end_of_list')
    return '\n'.join(out) + '\n'


def write_rtc5(job: ScanJob, path: Union[str, os.PathLike],
               config: Optional[Rtc5Config] = None) -> str:
    """Write :func:`render_rtc5` atomically to ``path``; return the SHA-256 of the bytes."""
    return atomic_write(path, render_rtc5(job, config).encode('ascii'))


@dataclass(frozen=True)
class Rtc5List:
    """A parsed RTC5 list file.

    Attributes
    ----------
    header : dict
        ``key -> value`` strings of the ``; key: value`` comment lines.
    commands : list of (str, tuple of float)
        Commands in order.
    mark_starts, mark_ends : numpy.ndarray, shape (m, 2)
        Marks in bits.
    mark_dac : numpy.ndarray of int64, shape (m,)
        DAC value in force during each mark.
    """

    header: Dict[str, str]
    commands: List[Tuple[str, Tuple[float, ...]]]
    mark_starts: np.ndarray
    mark_ends: np.ndarray
    mark_dac: np.ndarray


_ARITY = {'set_start_list': 1, 'set_end_of_list': 0, 'set_jump_speed': 1, 'set_mark_speed': 1,
          'jump_abs': 2, 'mark_abs': 2, 'write_da_x': 2, 'set_laser_delays': 2,
          'set_scanner_delays': 3}


def read_rtc5(source: Union[str, os.PathLike]) -> Rtc5List:
    """Parse a file written by :func:`write_rtc5`.

    Raises
    ------
    ValueError
        For an unknown command or wrong arguments (message gives the line number).
    """
    header: Dict[str, str] = {}
    commands: List[Tuple[str, Tuple[float, ...]]] = []
    starts, ends, dacs = [], [], []
    pos: Optional[Tuple[float, float]] = None
    dac = None
    with open(os.fspath(source), 'r', encoding='ascii') as fh:
        for lineno, raw in enumerate(fh, 1):
            line = raw.strip()
            if not line:
                continue
            if line.startswith(';'):
                key, sep, value = line[1:].partition(':')
                if sep:
                    header[key.strip()] = value.strip()
                continue
            name, *args = line.split()
            if name not in _ARITY or len(args) != _ARITY[name]:
                raise ValueError(f'line {lineno}: bad command {line!r}')
            try:
                values = tuple(float(a) for a in args)
            except ValueError:
                raise ValueError(f'line {lineno}: bad arguments {line!r}') from None
            commands.append((name, values))
            if name == 'jump_abs':
                pos = values
            elif name == 'write_da_x':
                dac = int(values[1])
            elif name == 'mark_abs':
                if pos is None or dac is None:
                    raise ValueError(f'line {lineno}: mark_abs before a position or power')
                starts.append(pos)
                ends.append(values)
                dacs.append(dac)
                pos = values
    return Rtc5List(header, commands, np.array(starts, float).reshape(-1, 2),
                    np.array(ends, float).reshape(-1, 2), np.array(dacs, np.int64))
