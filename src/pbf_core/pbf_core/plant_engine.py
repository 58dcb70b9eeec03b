"""Compiled layer loop of the simulated plant (numba): thermal steps, background, frames.

:func:`run_frames` does for a whole layer what the reference loop of
:func:`pbf_core.plant.simulate_layer` does frame by frame, in one compiled call:

* **Thermal.** The window's explicit finite-volume sub-steps (the conductances, capacities
  and substrate sink of :class:`pbf_core.thermal.ThermalModel`, 7-point stencil, float32) on a
  grid padded by one element, so that no face needs a bounds test. The state is one field
  ``x`` of all the heat (the reference carries two, the earlier tracks' and the current
  track's, each over the whole window), plus the current track's own heat ``x_trk`` on a box
  of ``(2 B + 1)^2`` columns that follows the spot; the renderer's background is
  ``x - x_trk`` at the spot. Heat of the current track that leaves the box is dropped from
  ``x_trk`` only; the box edge stays at least ``B - recentre`` elements from the spot.
* **Two time steps.** Cells whose positivity limit ``C / sum(g)`` is below the camera period
  (the thin top cells) take the reference's sub-steps; the cells below take one step per
  period (or per ``ceil(duration / limit)`` part of a laser-off time), with the time-averaged
  temperature of the cell above them at their top face, so that the heat leaving the fast
  cells is exactly the heat entering the slow ones (energy-conserving, positive).
* **Frames.** The renderer's chain (:class:`pbf_core.render.FrameRenderer`) in the same
  float32 operations: source kernel times the jittered power, background plane, band-signal
  table, spatter, shot and read noise from the renderer's bank, rounding to uint8. The noise
  is drawn from the caller's ``numpy.random.Generator`` in the reference's order (numba
  reproduces NumPy's generator streams), so the same seed gives the same noise.

Units: K (rise over ambient), s, W; the grid is the window's, C order ``(z, y, x)`` padded.
"""

import math

import numba as nb
import numpy as np

__all__ = ['dark_bank', 'draw_noise', 'impulse_top', 'run_frames', 'run_heat',
           'NOISE_FIELDS']

_F0 = np.float32(0.0)
_F255 = np.float32(255.0)
_FHALF = np.float32(0.5)
_TINY = np.float32(1e-30)

NOISE_FIELDS = 8
"""Columns of the noise draws of a frame: 3 jitter normals, cell, bank start, spatter
uniform, spatter count, offset of the frame's spatter blobs."""


@nb.njit(cache=True, fastmath=True, nogil=True)
def _span(x, up, y, r0, rw, re, rs, rn, rd, ru, h, a, b, s1, s2):
    """``y = x + h R x`` on the flat range ``a .. b - 1``; the ``+z`` neighbour read from ``up``.

    Views with non-negative indices (a negative index costs numba a wrap-around test that
    keeps the loop from vectorising: ~10x).
    """
    m = b - a
    xc = x[a:b]
    xw = x[a - 1:b - 1]
    xe = x[a + 1:b + 1]
    xs = x[a - s1:b - s1]
    xn = x[a + s1:b + s1]
    xd = x[a - s2:b - s2]
    xu = up[a + s2:b + s2]
    c0 = r0[a:b]
    cw = rw[a:b]
    ce = re[a:b]
    cs = rs[a:b]
    cn = rn[a:b]
    cd = rd[a:b]
    cu = ru[a:b]
    yc = y[a:b]
    hf = np.float32(h)
    for i in range(m):
        v = xc[i] + hf * (c0[i] * xc[i] + cw[i] * xw[i] + ce[i] * xe[i] + cs[i] * xs[i]
                          + cn[i] * xn[i] + cd[i] * xd[i] + cu[i] * xu[i])
        yc[i] = v if v > _TINY else _F0


@nb.njit(cache=True, nogil=True)
def _planes(x, up, y, r, h, k0, k1, j0, j1, s1, s2, full):
    """:func:`_span` over rows ``j0 .. j1 - 1`` of planes ``k0 .. k1 - 1`` (one span if full).

    The padding has zero rates, so a span over whole planes leaves it at 0.
    """
    if k1 <= k0:
        return
    if full:
        _span(x, up, y, r[0], r[1], r[2], r[3], r[4], r[5], r[6], h, k0 * s2, k1 * s2, s1, s2)
        return
    for k in range(k0, k1):
        _span(x, up, y, r[0], r[1], r[2], r[3], r[4], r[5], r[6], h, k * s2 + j0 * s1,
              k * s2 + j1 * s1, s1, s2)


@nb.njit(cache=True, fastmath=True, nogil=True)
def _rows(a, b, k0, k1, j0, j1, s1, s2, op, factor):
    """Apply ``op`` on rows ``j0 .. j1 - 1`` of planes ``k0 .. k1 - 1``.

    ``op`` 0: ``a = 0``; 1: ``a = b``; 2: ``a += factor * b``; 3: ``a *= factor`` (loops over
    views: numba's slice assignment is ~4x slower).
    """
    f = np.float32(factor)
    for k in range(k0, k1):
        lo, hi = k * s2 + j0 * s1, k * s2 + j1 * s1
        av = a[lo:hi]
        bv = b[lo:hi]
        if op == 0:
            for i in range(hi - lo):
                av[i] = _F0
        elif op == 1:
            for i in range(hi - lo):
                av[i] = bv[i]
        elif op == 2:
            for i in range(hi - lo):
                av[i] += f * bv[i]
        else:
            for i in range(hi - lo):
                av[i] *= f


@nb.njit(cache=True, nogil=True)
def _advance(x, y, avg, r, duration, limits, kf, ktop, j0, j1, s1, s2, full, src_at, src_val):
    """Advance ``x`` (in place) by ``duration`` [s] on rows ``j0 .. j1 - 1`` of every plane.

    Planes ``kf .. ktop`` are fast (equal sub-steps within ``limits[0]``), ``1 .. kf - 1``
    medium (equal steps within ``limits[1]``, each spanning whole fast sub-steps). The
    medium planes see, at their upper face, the fast plane above them averaged over their
    step, and the fast planes see the medium plane below them frozen over it: the heat that
    leaves one group enters the other, and every step is within its positivity limit.
    ``src_val[n]`` [K/s] is added at ``src_at[n]`` after every fast sub-step. ``avg`` (plane
    ``kf``) and ``y`` are the field's own scratch (``y`` is zero outside the rows).
    """
    medium = kf > 1
    n_med = max(1, int(math.ceil(duration / limits[1] * (1.0 - 1e-12)))) if medium else 1
    big = duration / n_med
    n_fast = max(1, int(math.ceil(big / limits[0] * (1.0 - 1e-12))))
    h = big / n_fast
    hs = np.float32(h)
    for _ in range(n_med):
        if medium:
            _rows(avg, avg, kf, kf + 1, j0, j1, s1, s2, 0, 0.0)
            _rows(y, x, kf - 1, kf, j0, j1, s1, s2, 1, 0.0)   # the frozen plane below
        a, b = x, y
        for _ in range(n_fast):
            if medium:
                _rows(avg, a, kf, kf + 1, j0, j1, s1, s2, 2, 1.0)
            _planes(a, a, b, r, h, kf, ktop + 1, j0, j1, s1, s2, full)
            for n in range(src_at.shape[0]):
                b[src_at[n]] += hs * src_val[n]
            a, b = b, a
        if n_fast % 2 == 1:
            _rows(x, y, kf, ktop + 1, j0, j1, s1, s2, 1, 0.0)
        if medium:
            _rows(avg, avg, kf, kf + 1, j0, j1, s1, s2, 3, 1.0 / n_fast)
            _planes(x, x, y, r, big, 1, kf - 1, j0, j1, s1, s2, full)
            _planes(x, avg, y, r, big, kf - 1, kf, j0, j1, s1, s2, full)
            _rows(x, y, 1, kf, j0, j1, s1, s2, 1, 0.0)


@nb.njit(cache=True, nogil=True)
def _advance_top(x, y, r, duration, limits, kf, ktop, j0, j1, s1, s2, src_at, src_val):
    n_fast = max(1, int(math.ceil(duration / limits[0] * (1.0 - 1e-12))))
    h = duration / n_fast
    hs = np.float32(h)
    a, b = x, y
    for _ in range(n_fast):
        _planes(a, a, b, r, h, kf, ktop + 1, j0, j1, s1, s2, False)
        for n in range(src_at.shape[0]):
            b[src_at[n]] += hs * src_val[n]
        a, b = b, a
    if n_fast % 2 == 1:
        _rows(x, y, kf, ktop + 1, j0, j1, s1, s2, 1, 0.0)


@nb.njit(cache=True, nogil=True)
def draw_noise(rng, n_frames, subpixel, bank_size, spatter_rate, spatter_radius,
               spatter_peak, shape):
    """Draw every frame's noise in the reference renderer's order.

    Returns ``(draws, blobs)``: ``draws[k]`` holds the :data:`NOISE_FIELDS` columns;
    ``blobs`` the ``(cy, cx, rad, peak)`` of every spatter blob, in order.
    """
    ny, nx = shape
    draws = np.zeros((n_frames, NOISE_FIELDS))
    blobs = np.zeros((n_frames * 3 + 1, 4))
    nb_ = 0
    for k in range(n_frames):
        jit = rng.standard_normal(3)
        draws[k, 0] = jit[0]
        draws[k, 1] = jit[1]
        draws[k, 2] = jit[2]
        draws[k, 3] = rng.integers(0, subpixel * subpixel) if subpixel > 1 else 0
        draws[k, 4] = rng.integers(0, bank_size)
        draws[k, 7] = nb_
        if rng.random() < spatter_rate:
            count = rng.integers(1, 4)
            for _ in range(count):
                blobs[nb_, 0] = rng.uniform(0.0, ny - 1.0)
                blobs[nb_, 1] = rng.uniform(0.0, nx - 1.0)
                blobs[nb_, 2] = rng.uniform(spatter_radius[0], spatter_radius[1])
                blobs[nb_, 3] = rng.uniform(spatter_peak[0], spatter_peak[1])
                nb_ += 1
            draws[k, 6] = count
    return draws, blobs[:nb_]


@nb.njit(cache=True, nogil=True)
def _noisy(s, bl, g32, shot, rd2, z):
    """One pixel's shot and read noise and its uint8 value (the reference's float32 ops)."""
    var = s - bl
    if var < _F0:
        var = _F0
    var = var * g32 if shot else _F0
    var = var + rd2
    s = s + np.sqrt(var) * z
    if s < _F0:
        s = _F0
    elif s > _F255:
        s = _F255
    return np.uint8(s + _FHALF)


@nb.njit(cache=True, nogil=True)
def dark_bank(lut_dn0, bank, noise_on, shot, read_dn2, black, gain):
    """uint8 values of a dark pixel (below the band-signal table) for every bank offset."""
    out = np.empty(bank.shape[0], np.uint8)
    bl = np.float32(black)
    g32 = np.float32(gain)
    rd2 = np.float32(read_dn2)
    for n in range(bank.shape[0]):
        if noise_on:
            out[n] = _noisy(lut_dn0, bl, g32, shot, rd2, bank[n])
        else:
            s = min(max(lut_dn0, _F0), _F255)
            out[n] = np.uint8(s + _FHALF)
    return out


@nb.njit(cache=True, nogil=True)
def _roi(levels, boxes, q, thr, margin, dy, dx, ny, nx):
    """Frame rows and columns (half-open) outside which no kernel value exceeds ``thr``."""
    if thr > levels[q, 0]:
        return 0, 0, 0, 0
    for j in range(levels.shape[1] - 1, -1, -1):
        if levels[q, j] >= thr:
            # the largest level <= thr is the one after this
            if j + 1 < levels.shape[1]:
                b = boxes[q, j + 1]
                return (max(0, b[0] - margin - dy), min(ny, b[1] - margin - dy),
                        max(0, b[2] - margin - dx), min(nx, b[3] - margin - dx))
            break
    return 0, ny, 0, nx


@nb.njit(cache=True, nogil=True)
def _frame(out, ker, margin, dy, dx, p, bg, gx, gy, fx, fy, t_lo, inv_step, lut_dn,
           lut_slope, noise_on, start, blobs, first, count, shot, read_dn2, black, gain, bank,
           dark, sig, roi):
    """Render one frame into ``out`` (uint8) with the reference renderer's float32 ops.

    A pixel below the band-signal table (``t <= t_lo``) has the table's first value; without
    spatter its noisy value is ``dark[start + pixel]``, so only the pixels in ``roi`` (rows
    ``roi[0]:roi[1]``, columns ``roi[2]:roi[3]``, outside which every pixel is dark) are
    computed.
    """
    ny, nx = out.shape
    pf = np.float32(p)
    bgf = np.float32(bg)
    gxf = np.float32(gx)
    gyf = np.float32(gy)
    tlo = np.float32(t_lo)
    isf = np.float32(inv_step)
    top = np.float32(lut_dn.shape[0] - 1)
    bl = np.float32(black)
    g32 = np.float32(gain)
    rd2 = np.float32(read_dn2)
    kv = ker[margin + dy:margin + dy + ny, margin + dx:margin + dx + nx]
    spatter = noise_on and count > 0
    r0, r1, c0, c1 = (0, ny, 0, nx) if spatter else (roi[0], roi[1], roi[2], roi[3])
    if not spatter:
        for r in range(ny):
            orow = out[r]
            if noise_on:
                drow = dark[start + r * nx:start + (r + 1) * nx]
                for c in range(nx):
                    orow[c] = drow[c]
            else:
                for c in range(nx):
                    orow[c] = dark[0]
    w = c1 - c0
    if w <= 0:
        return
    for r in range(r0, r1):
        # three passes a row (temperature, table, noise), each vectorisable; a pixel below
        # the table gets the table's first value, exactly what its dark value is made of
        kr = kv[r, c0:c1]
        fxr = fx[r, c0:c1]
        fyr = fy[r, c0:c1]
        sr = sig[r, c0:c1]
        for c in range(w):
            t = kr[c] * pf if pf > _F0 else _F0
            t = t + bgf
            if gx != 0.0:
                t = t + gxf * fxr[c]
            if gy != 0.0:
                t = t + gyf * fyr[c]
            u = (t - tlo) * isf
            sr[c] = min(max(u, _F0), top)
        for c in range(w):
            u = sr[c]
            i = np.int32(u)
            u = u - np.float32(i)
            sr[c] = lut_dn[i] + lut_slope[i] * u
        if spatter:
            continue
        orow = out[r, c0:c1]
        if noise_on:
            zr = bank[start + r * nx + c0:start + r * nx + c1]
            for c in range(w):
                orow[c] = _noisy(sr[c], bl, g32, shot, rd2, zr[c])
        else:
            for c in range(w):
                orow[c] = np.uint8(min(max(sr[c], _F0), _F255) + _FHALF)
    if not spatter:
        return
    for q in range(first, first + count):
        cy, cx, rad, peak = blobs[q, 0], blobs[q, 1], blobs[q, 2], blobs[q, 3]
        hh = int(math.ceil(3 * rad))
        y0, y1 = max(0, int(cy) - hh), min(ny, int(cy) + hh + 2)
        x0, x1 = max(0, int(cx) - hh), min(nx, int(cx) + hh + 2)
        for r in range(y0, y1):
            for c in range(x0, x1):
                yy = r - cy
                xx = c - cx
                sig[r, c] += np.float32(peak * np.exp(-(yy * yy + xx * xx) / (2 * rad * rad)))
    for r in range(ny):
        for c in range(nx):
            out[r, c] = _noisy(sig[r, c], bl, g32, shot, rd2, bank[start + r * nx + c])


@nb.njit(cache=True, nogil=True)
def _heat_frame(k, x, y, avg, xt, yt, band, rates, shape, kf, limits, dt, box, recentre,
                track, row, idle, dep_ptr, dep_at, dep_val, dep_own, st_idx, st_w, st_gx,
                st_gy, eff_power):
    """Thermal part of frame ``k``: deposit, laser-off time, background at the spot.

    ``band`` holds ``(track, first row, end row, centre row)`` of the current track's band
    between calls. Returns the background [K] and its gradient [K/mm].
    """
    n_l, n2, n1 = shape
    s1 = n1 + 2
    s2 = s1 * (n2 + 2)
    ktop = n_l
    rows_all = n2 + 2
    # the current track's band of rows: a new track restarts it, a spot near its edge moves
    # it (rows that leave the band are cleared)
    j = row[k]
    if track[k] != band[0] or abs(j - band[3]) > box - recentre:
        nj0, nj1 = max(1, j - box), min(n2 + 1, j + box + 1)
        new = track[k] != band[0]
        for jj in range(band[1], band[2]):
            if new or not nj0 <= jj < nj1:
                for arr in (xt, yt):
                    _rows(arr, arr, 1, ktop + 1, jj, jj + 1, s1, s2, 0, 0.0)
        band[0], band[1], band[2], band[3] = track[k], nj0, nj1, j
    bj0, bj1 = band[1], band[2]
    a, b = dep_ptr[k], dep_ptr[k + 1]
    at = dep_at[a:b]
    val = dep_val[a:b] * np.float32(eff_power[k])
    own = dep_own[a:b]
    _advance(x, y, avg, rates, dt, limits, kf, ktop, 0, rows_all, s1, s2, True, at, val)
    _advance_top(xt, yt, rates, dt, limits, kf, ktop, bj0, bj1, s1, s2, at[own], val[own])
    if idle[k] > 0.0:
        _advance(x, y, avg, rates, idle[k], limits, kf, ktop, 0, rows_all, s1, s2, True,
                 at[:0], val[:0])
        _advance_top(xt, yt, rates, idle[k], limits, kf, ktop, bj0, bj1, s1, s2, at[:0],
                     val[:0])
    bgv = 0.0
    gxv = 0.0
    gyv = 0.0
    for c in range(4):
        e = st_idx[k, c]
        v = float(x[e] - xt[e])
        bgv += v * st_w[k, c]
        gxv += v * st_gx[k, c]
        gyv += v * st_gy[k, c]
    return bgv, gxv, gyv


@nb.njit(cache=True, nogil=True)
def impulse_top(x, rates, shape, kf, limits, dt, src_at, src_val, lags, centre, reach):
    """Top-plane rise around ``centre`` after a deposit held for the first period.

    Returns ``out[n, j, i]``, lag ``n + 1``, element ``(centre + i - reach, centre + j -
    reach)`` of the (square) window.
    """
    n_l, n2, n1 = shape
    s1 = n1 + 2
    s2 = s1 * (n2 + 2)
    y = np.zeros(x.shape[0], np.float32)
    avg = np.zeros(x.shape[0], np.float32)
    side = 2 * reach + 1
    out = np.zeros((lags, side, side))
    for n in range(lags):
        if n == 0:
            _advance(x, y, avg, rates, dt, limits, kf, n_l, 0, n2 + 2, s1, s2, True, src_at,
                     src_val)
        else:
            _advance(x, y, avg, rates, dt, limits, kf, n_l, 0, n2 + 2, s1, s2, True,
                     src_at[:0], src_val[:0])
        for j in range(side):
            base = n_l * s2 + (centre + j - reach + 1) * s1 + centre - reach + 1
            for i in range(side):
                out[n, j, i] = x[base + i]
    return out


@nb.njit(cache=True, nogil=True)
def run_heat(x, rates, shape, kf, limits, dt, box, recentre, track, row, idle, dep_ptr,
             dep_at, dep_val, dep_own, st_idx, st_w, st_gx, st_gy, spot_at, eff_power,
             background, gradient, spot):
    """Run the thermal part of :func:`run_frames` alone (no frames): the background."""
    n = x.shape[0]
    y = np.zeros(n, np.float32)
    avg = np.zeros(n, np.float32)
    xt = np.zeros(n, np.float32)
    yt = np.zeros(n, np.float32)
    band = np.array([-1, 0, 0, 0], np.int64)
    for k in range(eff_power.shape[0]):
        bgv, gxv, gyv = _heat_frame(k, x, y, avg, xt, yt, band, rates, shape, kf, limits, dt,
                                    box, recentre, track, row, idle, dep_ptr, dep_at, dep_val,
                                    dep_own, st_idx, st_w, st_gx, st_gy, eff_power)
        background[k] = bgv
        gradient[k, 0] = gxv
        gradient[k, 1] = gyv
        spot[k] = float(x[spot_at[k]])


@nb.njit(cache=True, nogil=True)
def run_frames(x, rates, shape, kf, limits, dt, box, recentre, track, row, idle,
               dep_ptr, dep_at, dep_val, dep_own, st_idx, st_w, st_gx, st_gy, spot_at,
               eff_power, noise_on, draws, blobs, power_jitter, position_jitter, shot,
               read_dn2, black, gain, bank, kern, kern_of, levels, boxes, margin, cos_d,
               sin_d, rotate, fx, fy, grad_radius, t_lo, inv_step, lut_dn, lut_slope, dark,
               frames, background, gradient, spot):
    """Run a layer's frames: thermal steps, background at the spot, rendered frames.

    ``x`` (padded, float32) is advanced in place. Frame ``k`` deposits
    ``dep_val[dep_ptr[k]:dep_ptr[k+1]] * eff_power[k]`` [K/s] at ``dep_at`` (``dep_own``
    marks the deposits on the frame's own track), then cools for ``idle[k]``; its background
    is ``x - x_trk`` over the stencil ``st_*`` at the spot (top-plane indices).
    """
    n = x.shape[0]
    y = np.zeros(n, np.float32)
    avg = np.zeros(n, np.float32)
    xt = np.zeros(n, np.float32)
    yt = np.zeros(n, np.float32)
    band = np.array([-1, 0, 0, 0], np.int64)
    ny, nx = frames.shape[1], frames.shape[2]
    sig = np.empty((ny, nx), np.float32)
    roi = np.zeros(4, np.int64)
    for k in range(eff_power.shape[0]):
        bgv, gxv, gyv = _heat_frame(k, x, y, avg, xt, yt, band, rates, shape, kf, limits, dt,
                                    box, recentre, track, row, idle, dep_ptr, dep_at, dep_val,
                                    dep_own, st_idx, st_w, st_gx, st_gy, eff_power)
        background[k] = bgv
        gradient[k, 0] = gxv
        gradient[k, 1] = gyv
        spot[k] = float(x[spot_at[k]])
        u = eff_power[k]
        gx, gy = gxv, gyv
        if rotate:
            gx = cos_d[k] * gxv + sin_d[k] * gyv
            gy = -sin_d[k] * gxv + cos_d[k] * gyv
        ker = kern[kern_of[k]]
        p = u
        dy = dx = 0
        if noise_on:
            p = u * math.exp(power_jitter * draws[k, 0] - 0.5 * power_jitter ** 2)
            dy = int(min(margin, max(-margin, np.rint(position_jitter * draws[k, 1]))))
            dx = int(min(margin, max(-margin, np.rint(position_jitter * draws[k, 2]))))
        # every pixel outside the box of kernel values above thr is below the table
        reach = t_lo - bgv - (abs(gx) + abs(gy)) * grad_radius
        if reach <= 0.0:
            roi[0], roi[1], roi[2], roi[3] = 0, ny, 0, nx
        elif p <= 0.0:
            roi[0], roi[1], roi[2], roi[3] = 0, 0, 0, 0
        else:
            roi[0], roi[1], roi[2], roi[3] = _roi(levels, boxes, kern_of[k],
                                                  reach / p * (1.0 - 1e-4), margin, dy, dx,
                                                  ny, nx)
        _frame(frames[k], ker, margin, dy, dx, p, bgv, gx, gy, fx, fy, t_lo, inv_step, lut_dn,
               lut_slope, noise_on, int(draws[k, 4]), blobs, int(draws[k, 7]),
               int(draws[k, 6]), shot, read_dn2, black, gain, bank, dark, sig, roi)
