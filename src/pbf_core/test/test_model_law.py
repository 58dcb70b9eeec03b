"""Tests of the model-based learning law (pbf_core.model_law) on synthetic layers."""

import math

from hypothesis import given, settings, strategies as st
import numpy as np
from pbf_core.control_model import LayerControlModel
from pbf_core.grid import VoxelGrid
from pbf_core.model_law import bounded_ridge
from pbf_core.silc import SilcConfig, SilcController, SilcState
import pytest
from scipy.optimize import lsq_linear
import scipy.sparse as sp

GRID = VoxelGrid(0.0, 0.0, 0.5, 12, 10)
N = GRID.num_voxels


def _model(seed=0, scale=1.0):
    """Return a layer model: every voxel measured, heat carried from it and its neighbours."""
    rng = np.random.default_rng(seed)
    b = np.zeros((N, N))
    for i in range(N):
        iy, ix = divmod(i, GRID.nx)
        for dy, dx, w in ((0, 0, 0.3), (0, -1, 0.2), (-1, 0, 0.2), (0, 1, 0.1), (1, 0, 0.1)):
            jy, jx = iy + dy, ix + dx
            if 0 <= jy < GRID.ny and 0 <= jx < GRID.nx:
                # voxels near the grid's edge run hotter, as a part's edges do
                edge = 1.0 + 0.8 * (min(iy, jy, GRID.ny - 1 - iy, ix, GRID.nx - 1 - ix) == 0)
                b[i, jy * GRID.nx + jx] = w * edge * scale * (1 + 0.05 * rng.random())
    return LayerControlModel(0, GRID, f'synthetic-{seed}', 'one path', np.full(N, 6, np.int64),
                             sp.identity(N, format='csr'), b, b.sum(axis=1), 0.0)


class LinearPlant:
    """y = 40 + g (u - 250) + k B u + d + noise: the model's structure with its own gains."""

    def __init__(self, g, k, seed=0, noise=0.0):
        rng = np.random.default_rng(seed)
        self.model = _model(seed)                  # what the law is given
        self.carried = self.model.carried          # what the plant does
        self.g, self.k, self.noise = g, k, noise
        self.d = rng.normal(0.0, 1.5, N)           # what no model knows
        self.rng = np.random.default_rng(seed + 1)

    def run(self, u):
        y = 40.0 + self.g * (u - 250.0) + self.k * (self.carried @ u) + self.d
        return y + self.noise * self.rng.standard_normal(N)


def _learn(plant, layers=16, start=6, **config):
    cfg = SilcConfig(law='model', start_layer=start, max_change=60.0, **config)
    ctl = SilcController(cfg, GRID)
    u = np.full(N, cfg.nominal_power)
    errors = []
    for layer in range(layers):
        y = plant.run(u)
        update = ctl.update(layer, y, GRID, None, lambda _: plant.model)
        assert update.accepted
        if ctl.state.reference is not None:
            errors.append(float(np.sqrt(np.mean((y - ctl.state.reference) ** 2))))
        u = update.table.power
    return errors, ctl


@pytest.mark.parametrize('kappa', [0.5, 1.0, 2.0])
def test_a_gain_off_by_a_factor_two_still_converges_monotonically(kappa):
    # the plant's own-power gain kappa times the one the law's prior implies: the law learns
    # it from the first change, and the RMS error falls from layer to layer to its floor
    plant = LinearPlant(1.0, 0.1)
    # the law's prior: an area elasticity of 2 at the open-loop map's median
    prior = 2.0 * float(np.median(plant.run(np.full(N, 250.0)))) / 250.0
    plant.g = kappa * prior
    errors, ctl = _learn(plant)
    first = errors[0]
    assert first > 5.0                             # the open loop's hot edges
    assert all(b < a for a, b in zip(errors[:4], errors[1:5])), errors
    assert errors[3] < 0.1 * first
    assert errors[-1] < 0.02 * first
    assert ctl.state.law.k_own == pytest.approx(kappa * prior, rel=0.25)


def test_the_scales_are_learned_not_given():
    # the model's carried heat is 3x the plant's: k_carried absorbs it, the map still flattens
    plant = LinearPlant(0.6, 0.15)
    plant.model = _model(0, scale=3.0)
    errors, ctl = _learn(plant)
    assert errors[-1] < 0.02 * errors[0]
    assert ctl.state.law.k_carried == pytest.approx(0.05, rel=0.2)


def test_noise_is_averaged_not_followed():
    # with map noise the error settles near the noise, not at twice it
    errors, _ = _learn(LinearPlant(0.6, 0.05, noise=1.0), layers=30)
    assert np.mean(errors[-10:]) < 1.4


def test_limits_are_constraints_of_the_solve():
    # a far-off reference: every change at max_change, no power outside the limits
    cfg = SilcConfig(law='model', start_layer=0, max_change=5.0, reference=500.0)
    ctl = SilcController(cfg, GRID)
    plant = LinearPlant(0.5, 0.05)
    u = np.full(N, 250.0)
    for layer in range(30):
        new = ctl.update(layer, plant.run(u), GRID, None, lambda _: plant.model).table.power
        assert np.all(np.abs(new - u) <= 5.0 + 1e-9)
        assert np.all((new >= 150.0) & (new <= 350.0))
        u = new
    assert np.all(u == 350.0)


def test_bounded_ridge_is_the_bounded_least_squares_minimum():
    rng = np.random.default_rng(3)
    for _ in range(40):
        m = int(rng.integers(2, 120))
        gain = rng.uniform(0.2, 1.0) * np.eye(m) + 0.05 * rng.random((m, m))
        err = rng.normal(0.0, 30.0, m)
        lam = float(rng.uniform(0.01, 1.0))
        lo, hi = -rng.uniform(0.0, 25.0, m), rng.uniform(0.0, 25.0, m)
        d = bounded_ridge(gain, err, lam, lo, hi)
        ref = lsq_linear(np.vstack([gain, math.sqrt(lam) * np.eye(m)]),
                         np.concatenate([err, np.zeros(m)]), bounds=(lo, hi),
                         method='bvls', tol=1e-12).x

        def cost(x):
            return np.sum((gain @ x - err) ** 2) + lam * np.sum(x ** 2)
        assert np.all((d >= lo) & (d <= hi))
        assert cost(d) <= cost(ref) * (1 + 1e-9) + 1e-9


def test_a_resumed_controller_gives_the_same_next_table(tmp_path):
    plant = LinearPlant(0.6, 0.05, noise=0.5)
    cfg = SilcConfig(law='model', start_layer=3)
    ctl = SilcController(cfg, GRID)
    u = np.full(N, 250.0)
    for layer in range(6):
        u = ctl.update(layer, plant.run(u), GRID, None, lambda _: plant.model).table.power
    ctl.save(tmp_path)
    again = SilcController.resume(tmp_path, cfg, GRID)
    assert isinstance(again.state, SilcState)
    y = plant.run(u)
    a = ctl.update(6, y, GRID, None, lambda _: plant.model).table.power
    b = again.update(6, y, GRID, None, lambda _: plant.model).table.power
    np.testing.assert_array_equal(a, b)


def test_without_a_model_the_step_is_the_p_type_one():
    cfg = SilcConfig(law='model', start_layer=0, reference=40.0, gamma=0.2)
    ctl = SilcController(cfg, GRID)
    update = ctl.update(0, np.full(N, 50.0), GRID, None, lambda _: None)
    np.testing.assert_allclose(update.table.power, 248.0)
    assert 'P-type' in update.note


values = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32),
                   st.sampled_from([0.0, -1e30, 1e30, 1e-30]))


@settings(max_examples=100, deadline=None, derandomize=True)
@given(st.lists(values, min_size=N, max_size=N), st.lists(values, min_size=N, max_size=N),
       st.integers(0, 3))
def test_any_map_gives_a_safe_table(first, second, start):
    # NaN, inf, huge, negative: every table finite, within the limits and the rate limit
    cfg = SilcConfig(law='model', start_layer=start, max_change=25.0)
    ctl = SilcController(cfg, GRID)
    model = _model()
    last = np.full(N, 250.0)
    for layer, y in enumerate((first, second, second[::-1], first[::-1])):
        table = ctl.update(layer, np.asarray(y, dtype=float), GRID, None,
                           lambda _: model).table.power
        assert np.all(np.isfinite(table))
        assert np.all((table >= cfg.min_power) & (table <= cfg.max_power))
        assert np.all(np.abs(table - last) <= cfg.max_change + 1e-9)
        last = table
