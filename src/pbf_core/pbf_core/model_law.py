"""Model-based learning law: norm-optimal SILC on the layer's control model.

With the control model of :mod:`pbf_core.control_model`, the map of a layer run with the
table ``u`` is predicted as ``c + k_own O u + k_carried B u``; the scales are learned here
from the maps, never given:

* ``k_carried`` [px/K] and ``c`` [px]: least squares of each map on ``B u`` (and ``O u``
  with the current ``k_own``); the open-loop layers show how much hotter the edges are than
  the carried heat says;
* ``k_own`` [px/W]: recursive least squares on the layer-to-layer changes of the map
  against those of ``O u`` (after the carried part), with forgetting ``forgetting`` and a
  prior ``prior_elasticity * median(y) / nominal_power`` (an area elasticity) as weight
  ``prior_weight`` voxel-watts squared; bounded to ``[prior / 8, 8 prior]``. Before the
  powers have changed the prior is all there is: the stated fallback.

The update for layer ``l + 1`` minimises, over the powers of the voxels that layer scans,

    || y_d - (y_l - yhat_l(u_l)) - yhat_{l+1}(u) ||^2 + lam || u - u_l ||^2

the predicted next-layer error (the model of the next layer's path, plus what the model
missed on this layer, voxel by voxel) and a penalty on the change (norm-optimal ILC, Amann
and Owens), with the power limits and ``max_change`` as bounds of the solve
(:func:`scipy.optimize.lsq_linear`), never clipped afterwards. ``lam = penalty * g^2``,
``g`` the mean diagonal gain: for a gain ``g_true = kappa g`` a voxel's error contracts by
``1 - kappa / (1 + penalty)`` a layer, so the error falls monotonically in size for any
``0 < kappa < 2 (1 + penalty)`` (2.5 at the default 0.25: a gain or model error of a factor
2 either way converges), and at ``kappa = 1`` by ``penalty / (1 + penalty)`` (0.2) a layer.
The first update, made with the prior gain alone, uses ``first_penalty`` (default 1, a half
step: a prior off by a factor 3 still converges).

Units: W, px, K.
"""

from dataclasses import dataclass, field
import math
from typing import Dict, List, Optional, TYPE_CHECKING

import numpy as np
from scipy import ndimage
from scipy.optimize import lsq_linear

if TYPE_CHECKING:
    from .control_model import LayerControlModel

__all__ = ['LawSettings', 'ModelLawState', 'ModelUpdate', 'bounded_ridge', 'model_update']


@dataclass(frozen=True)
class LawSettings:
    """Settings of the model-based law (the fields of :class:`pbf_core.silc.SilcConfig`)."""

    penalty: float = 0.25
    first_penalty: float = 1.0
    prior_elasticity: float = 2.0
    prior_weight: float = 25.0
    forgetting: float = 0.9
    miss_gain: float = 0.5
    smoothing: float = 2.0
    nominal_power: float = 250.0
    min_power: float = 150.0
    max_power: float = 350.0
    max_change: float = 25.0


@dataclass
class ModelLawState:
    """What the law remembers between layers (saved with the SILC state).

    Attributes
    ----------
    k_own, k_carried, offset : float or None
        The current scales (None before the first map).
    k_own_prior : float or None
        The prior of ``k_own`` [px/W].
    rls_num, rls_den : float
        Forgetting sums of the ``k_own`` regression (without the prior).
    last_map, last_own, last_carried : list of float
        The previous map and its ``O u``, ``B u`` (empty before the first map).
    miss : list of float
        What the model misses per voxel [px] (NaN for a voxel never measured).
    last_track : str
        The track hash of the last map's path.
    updates : int
        Controlled updates made.
    history : list of dict
        Per map: ``layer``, ``k_own``, ``k_carried``, ``offset``, ``fit_r`` (correlation of
        the map with the model's prediction), ``predicted_rms`` (the model's RMS error of the
        next layer at the new table).
    """

    k_own: Optional[float] = None
    k_carried: Optional[float] = None
    offset: Optional[float] = None
    k_own_prior: Optional[float] = None
    rls_num: float = 0.0
    rls_den: float = 0.0
    last_map: List[float] = field(default_factory=list)
    last_own: List[float] = field(default_factory=list)
    last_carried: List[float] = field(default_factory=list)
    miss: List[float] = field(default_factory=list)
    last_track: str = ''
    updates: int = 0
    history: List[Dict] = field(default_factory=list)

    def to_dict(self) -> Dict:
        """JSON-ready dict (NaN map entries as None)."""
        def clean(values):
            return [None if not math.isfinite(v) else float(v) for v in values]
        return {'k_own': self.k_own, 'k_carried': self.k_carried, 'offset': self.offset,
                'k_own_prior': self.k_own_prior, 'rls_num': self.rls_num,
                'rls_den': self.rls_den, 'last_map': clean(self.last_map),
                'last_own': clean(self.last_own), 'last_carried': clean(self.last_carried),
                'miss': clean(self.miss), 'last_track': self.last_track,
                'updates': self.updates, 'history': list(self.history)}

    @classmethod
    def from_dict(cls, data: Optional[Dict]) -> 'ModelLawState':
        """Inverse of :meth:`to_dict` (an empty dict gives a fresh state)."""
        data = dict(data or {})

        def arr(key):
            return [math.nan if v is None else float(v) for v in data.get(key, [])]
        return cls(k_own=data.get('k_own'), k_carried=data.get('k_carried'),
                   offset=data.get('offset'), k_own_prior=data.get('k_own_prior'),
                   rls_num=float(data.get('rls_num', 0.0)),
                   rls_den=float(data.get('rls_den', 0.0)), last_map=arr('last_map'),
                   last_own=arr('last_own'), last_carried=arr('last_carried'),
                   miss=arr('miss'), last_track=str(data.get('last_track', '')),
                   updates=int(data.get('updates', 0)), history=list(data.get('history', [])))


@dataclass
class ModelUpdate:
    """Outcome of :func:`model_update`.

    Attributes
    ----------
    target : numpy.ndarray
        Proposed table (within the bounds and rate limit); NaN = keep the current power.
    controlled : bool
        True when a table was learned (else only the scales were).
    note : str
        What happened (scales, or why the table was kept).
    """

    target: np.ndarray
    controlled: bool
    note: str


def _fit_offset_and_carried(y, own, carried, k_own, valid):
    """Least squares ``y - k_own own = c + k b`` over ``valid``: ``(c, k, r)``."""
    b = carried[valid]
    t = y[valid] - k_own * own[valid]
    if b.size < 3 or np.ptp(b) <= 0:
        return float(np.mean(t)) if t.size else 0.0, None, math.nan
    k, c = np.polyfit(b, t, 1)
    r = float(np.corrcoef(b, y[valid])[0, 1]) if np.ptp(y[valid]) > 0 else math.nan
    return float(c), float(k), r


def bounded_ridge(gain: np.ndarray, error: np.ndarray, lam: float, lo: np.ndarray,
                  hi: np.ndarray, max_iter: int = 100) -> np.ndarray:
    """Solve ``min ||gain d - error||^2 + lam ||d||^2`` for ``lo <= d <= hi`` exactly.

    An active-set method on the normal equations (Cholesky of the free block each pass):
    bounds that the free solution crosses are fixed, a fixed bound whose multiplier has the
    wrong sign is released, until both hold (the KKT conditions). The same minimiser as
    :func:`scipy.optimize.lsq_linear` (tested), ~50x faster on a layer's few hundred voxels;
    should it not settle within ``max_iter`` passes, ``lsq_linear`` solves it.
    """
    h = gain.T @ gain + lam * np.eye(gain.shape[1])
    f = gain.T @ error
    n = f.size
    at_lo = np.zeros(n, bool)
    at_hi = np.zeros(n, bool)
    d = np.zeros(n)
    for _ in range(max_iter):
        fixed = at_lo | at_hi
        d = np.where(at_lo, lo, np.where(at_hi, hi, 0.0))
        free = ~fixed
        if free.any():
            rhs = f[free] - h[np.ix_(free, fixed)] @ d[fixed]
            d[free] = np.linalg.solve(h[np.ix_(free, free)], rhs)
        over = free & (d > hi + 1e-12)
        under = free & (d < lo - 1e-12)
        if over.any() or under.any():
            at_hi |= over
            at_lo |= under
            continue
        grad = h @ d - f                       # multipliers of the fixed bounds
        wrong_lo = at_lo & (grad < -1e-9 * (1 + abs(f).max()))
        wrong_hi = at_hi & (grad > 1e-9 * (1 + abs(f).max()))
        if not (wrong_lo.any() or wrong_hi.any()):
            return np.clip(d, lo, hi)
        worst = np.argmax(np.where(wrong_lo | wrong_hi, np.abs(grad), -1.0))
        at_lo[worst] = at_hi[worst] = False
    m = gain.shape[1]
    a = np.vstack([gain, math.sqrt(lam) * np.eye(m)])
    b = np.concatenate([error, np.zeros(m)])
    return np.clip(lsq_linear(a, b, bounds=(lo, hi), method='bvls').x, lo, hi)


def _smooth(values: np.ndarray, mask: np.ndarray, shape, sigma: float) -> np.ndarray:
    """Normalised Gaussian average of ``values`` over the ``mask`` voxels (``sigma`` voxels)."""
    if sigma <= 0:
        return np.where(mask, values, 0.0)
    w = mask.reshape(shape).astype(float)
    v = np.where(mask, values, 0.0).reshape(shape)
    num = ndimage.gaussian_filter(v * w, sigma, mode='constant')
    den = ndimage.gaussian_filter(w, sigma, mode='constant')
    return np.where(den > 1e-12, num / np.maximum(den, 1e-300), 0.0).ravel()


def _finite(value: Optional[float], fallback: Optional[float]) -> Optional[float]:
    return value if value is not None and math.isfinite(value) else fallback


def model_update(state: ModelLawState, settings: LawSettings, layer: int, y: np.ndarray,
                 valid: np.ndarray, power: np.ndarray, model: 'LayerControlModel',
                 model_next: Optional['LayerControlModel'], reference: Optional[float],
                 control: bool) -> ModelUpdate:
    """Learn the scales from the map of ``layer``, then (``control``) the next table.

    Parameters
    ----------
    state : ModelLawState
        The law's memory (updated in place).
    settings : LawSettings
        Gains, penalties and limits.
    layer : int
        Layer of the map.
    y : numpy.ndarray
        The map [px], NaN where not measured.
    valid : numpy.ndarray of bool
        Voxels measured in this map (part and finite).
    power : numpy.ndarray
        The table the layer ran with [W].
    model : LayerControlModel
        Model of this layer's path.
    model_next : LayerControlModel or None
        Model of the next layer's path (None: no next layer known, the table is kept).
    reference : float or None
        y_d [px].
    control : bool
        Whether this map's update may change the table.

    Returns
    -------
    ModelUpdate
    """
    n = power.size
    target = np.full(n, np.nan)
    with np.errstate(over='ignore', invalid='ignore'):
        ok = valid & model.measured & (np.abs(np.nan_to_num(y, nan=np.inf)) < 1e9)
    own = np.asarray(model.own @ power, dtype=float)
    carried = np.asarray(model.carried @ power, dtype=float)
    if not np.any(ok):
        return ModelUpdate(target, False, 'model law: no measured voxel in the model, table kept')
    if state.k_own_prior is None:
        med = float(np.median(y[ok]))
        state.k_own_prior = max(settings.prior_elasticity * med / settings.nominal_power,
                                1e-6)
        state.k_own = state.k_own_prior
    # k_own: recursive least squares on the change since the last map (after its carried
    # part), the prior as the starting point
    last = np.asarray(state.last_map, dtype=float)
    if last.size == n and state.k_carried is not None:
        both = ok & np.isfinite(last)
        if np.count_nonzero(both) >= 3:
            d_own = own - np.asarray(state.last_own, float)
            d_rest = ((y - last)
                      - state.k_carried * (carried - np.asarray(state.last_carried, float)))
            # smoothed over the neighbouring voxels: the update feeds each map's noise back
            # into the next powers, which biases a voxel-by-voxel regression upwards (by about
            # one over the step fraction); the power changes the law makes on purpose are
            # smooth and stay
            shape = (model.grid.ny, model.grid.nx)
            d_own = _smooth(d_own, both, shape, settings.smoothing)[both]
            d_rest = _smooth(d_rest, both, shape, settings.smoothing)[both]
            d_own = d_own - d_own.mean()
            d_rest = d_rest - d_rest.mean()
            lam = settings.forgetting
            state.rls_num = lam * state.rls_num + float(d_own @ d_rest)
            state.rls_den = lam * state.rls_den + float(d_own @ d_own)
    prior = state.k_own_prior
    w0 = settings.prior_weight
    if not (math.isfinite(state.rls_num) and math.isfinite(state.rls_den)):
        state.rls_num = state.rls_den = 0.0
    k_own = (state.rls_num + w0 * prior) / (state.rls_den + w0)
    state.k_own = float(min(max(_finite(k_own, prior), prior / 8.0), prior * 8.0))
    # k_carried and the offset: this map against the model's carried heat
    c, k_c, fit_r = _fit_offset_and_carried(y, own, carried, state.k_own, ok)
    k_c = _finite(k_c, None)
    if k_c is not None:
        k_c = max(k_c, 0.0)
        state.k_carried = k_c if state.k_carried is None else (
            settings.forgetting * state.k_carried + (1 - settings.forgetting) * k_c)
    if state.k_carried is None:
        state.k_carried = 0.0
    state.offset = _finite(float(np.mean(y[ok] - state.k_own * own[ok]
                                         - state.k_carried * carried[ok])), state.offset or 0.0)
    # what the model misses, voxel by voxel: each map's residual, averaged over the layers
    # with weight miss_gain (the maps' noise averages out; a persistent miss is followed
    # within ~1 / miss_gain layers)
    residual = np.full(n, np.nan)
    residual[ok] = y[ok] - (state.offset + state.k_own * own[ok]
                            + state.k_carried * carried[ok])
    miss = np.asarray(state.miss, dtype=float)
    if miss.size != n:
        miss = np.full(n, np.nan)
    # a residual is averaged only with those of the same path (the prism's layers); a new
    # path's (the half ellipsoid's rotation) replaces the estimate
    same = state.last_track == model.track_hash
    known = ok & np.isfinite(miss) & same
    fresh = ok & ~known
    miss[known] += settings.miss_gain * (residual[known] - miss[known])
    miss[fresh] = residual[fresh]
    state.miss = miss.tolist()
    state.last_track = model.track_hash
    state.last_map = [float(v) if k else math.nan for v, k in zip(y, ok)]
    state.last_own = own.tolist()
    state.last_carried = carried.tolist()
    entry = {'layer': int(layer), 'k_own': state.k_own, 'k_carried': state.k_carried,
             'offset': state.offset, 'fit_r': None if not math.isfinite(fit_r) else fit_r,
             'predicted_rms': None}
    state.history.append(entry)
    note = (f'model law: k_own {state.k_own:.3g} px/W, k_carried {state.k_carried:.3g} px/K, '
            f'fit r {fit_r:.2f}')
    if not control or reference is None:
        return ModelUpdate(target, False, note)
    if model_next is None:
        return ModelUpdate(target, False, note + '; next layer unknown, table kept')
    free = np.flatnonzero(model_next.measured)
    if free.size == 0:
        return ModelUpdate(target, False, note + '; next layer scans no voxel, table kept')
    miss = np.nan_to_num(np.asarray(state.miss, dtype=float), nan=0.0)
    gain = (state.k_own * np.asarray(model_next.own.todense())
            + state.k_carried * model_next.carried)[np.ix_(free, free)]
    predicted = (state.offset + state.k_own * (model_next.own @ power)
                 + state.k_carried * (model_next.carried @ power) + miss)[free]
    e0 = reference - predicted
    g = float(np.mean(np.abs(np.diag(gain)))) or state.k_own
    mu = settings.first_penalty if state.updates == 0 else settings.penalty
    lam = mu * g * g
    u0 = power[free]
    lo = np.minimum(np.maximum(settings.min_power - u0, -settings.max_change), 0.0)
    hi = np.maximum(np.minimum(settings.max_power - u0, settings.max_change), 0.0)
    step = bounded_ridge(gain, e0, lam, lo, hi)
    step = np.clip(np.where(np.isfinite(step), step, 0.0), lo, hi)
    target[free] = u0 + step
    after = e0 - gain @ step
    entry['predicted_rms'] = float(np.sqrt(np.mean(after ** 2)))
    state.updates += 1
    return ModelUpdate(target, True,
                       f'{note}; predicted next-layer RMS {entry["predicted_rms"]:.2f} px')
