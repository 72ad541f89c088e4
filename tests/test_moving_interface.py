"""The moving-interface scheme (section 4.1): convergence, agreement with the projection scheme,
and its two ends (the stop, and the interface on the bed)."""

import numpy as np
import pytest
from helpers import fitted_order, rms_on

import jaxflow as jf


def viscous(theta=22.0, nu=5e-5):
    return jf.Scene.from_degrees(theta, 26.0, rheology=jf.ConstantViscosity(nu))


@pytest.fixture(scope="module")
def grids():
    scene = viscous()
    return {n: jf.simulate(scene, scheme="moving-interface", nz=n, dt_max=2e-5)
            for n in (25, 50, 100, 200, 400)}


def test_grid_convergence_is_first_order(grids, record_property):
    # Condition (24b) is imposed as U_1 = 0 at Y = dY/2, a one-sided, first-order statement of
    # U = dU/dY = 0 at Y = 0; the fitted order in dY must therefore be about 1. Window [0.7, 1.4]:
    # a second-order result would mean the test is not measuring what it claims, below 0.7 the
    # scheme would be losing consistency. dt_max = 2e-5 s keeps the time error (about 2e-6 m,
    # from the time-step study) below the finest grid difference (1.2e-5 m). Measured: 0.86 (b),
    # 1.10 (t_stop).
    ns = sorted(grids)
    t_max = 0.9 * float(grids[400].t_stop)
    db = [rms_on(grids[2 * n].t, grids[2 * n].b, grids[n].t, grids[n].b, t_max) for n in ns[:-1]]
    dts = [abs(float(grids[n].t_stop) - float(grids[2 * n].t_stop)) for n in ns[:-1]]
    order_b, order_t = fitted_order(ns[:-1], db), fitted_order(ns[:-1], dts)
    record_property("order_b", order_b)
    record_property("order_t_stop", order_t)
    print(f"moving interface: fitted orders in dY: b {order_b:.2f}, t_stop {order_t:.2f}")
    assert 0.7 <= order_b <= 1.4
    assert 0.7 <= order_t <= 1.4


def test_time_step_convergence(record_property):
    # Implicit Euler in time (eq. 22), with steps also limited by eq. (25) where b' is large:
    # halving dt_max must shrink the change in t_stop at an order near 1 (window [0.6, 1.4]);
    # measured 0.86. The b(t) differences shrink more slowly (0.5) because part of the run is
    # CFL-limited and does not refine with dt_max; they must still decrease.
    scene = viscous()
    dts = (8e-4, 4e-4, 2e-4, 1e-4)
    sols = {d: jf.simulate(scene, scheme="moving-interface", nz=100, dt_max=d)
            for d in (*dts, 5e-5)}
    t_max = 0.9 * float(sols[5e-5].t_stop)
    db = [rms_on(sols[d / 2].t, sols[d / 2].b, sols[d].t, sols[d].b, t_max) for d in dts]
    dtst = [abs(float(sols[d].t_stop) - float(sols[d / 2].t_stop)) for d in dts]
    order_t = -fitted_order(dts, dtst)
    record_property("order_dt_t_stop", order_t)
    assert 0.6 <= order_t <= 1.4
    assert all(a > b for a, b in zip(db, db[1:], strict=False))


@pytest.mark.parametrize("theta, nu", [(19.0, 1e-5), (22.0, 5e-5), (24.0, 1e-4)])
def test_agrees_with_the_projection_scheme(theta, nu):
    # Two independent discretisations at nz = nY = 200. The moving-interface scheme is first
    # order: its own error in b at nY = 200 is about 2.4e-5 m (twice the 200-vs-400 difference).
    # Bounds: rms(b) below half a cell (5e-5 m), t_stop within 1e-3 relative, b_min within
    # 5e-5 m. Measured: t_stop agrees to ~1e-4 relative, b_min to ~2e-5 m.
    scene = viscous(theta, nu)
    mi = jf.simulate(scene, scheme="moving-interface", nz=200)
    pr = jf.simulate(scene, scheme="projection", nz=200)
    assert rms_on(pr.t, pr.b, mi.t, mi.b, 0.9 * float(pr.t_stop)) < 5e-5
    assert abs(float(mi.t_stop) - float(pr.t_stop)) < 1e-3 * float(pr.t_stop)
    assert abs(float(mi.b_min) - float(pr.b_min)) < 5e-5


def test_ends_at_the_stop():
    scene = viscous(22.0, 5e-5)
    sol = jf.simulate(scene, scheme="moving-interface", nz=100,
                      snapshots=(0.0, 0.3, 1.0))
    b = np.asarray(sol.b)
    assert np.isfinite(float(sol.t_stop)) and b[-1] == scene.h
    assert float(sol.t_stop) < float(jf.analytic.stopping_time(scene))  # maximum principle
    assert np.all((b >= 0.0) & (b <= scene.h)) and np.all(np.diff(np.asarray(sol.t)) > 0)
    U = np.asarray(sol.U)
    np.testing.assert_allclose(U[0], np.asarray(scene.initial_velocity(sol.Z)), rtol=1e-14)
    assert U[1].max() > 0.0 and np.all(U[2] == 0.0)  # 1 s is after the stop (0.78 s)
    assert np.all(np.diff(U[1]) >= -1e-12)


def test_interface_on_the_bed_at_24_degrees_with_nu_1e4():
    # Figure 10c: the interface reaches the bottom, stays there while only no-slip holds, lifts
    # off again and the layer stops.
    sol = jf.simulate(viscous(24.0, 1e-4), scheme="moving-interface", nz=100)
    t, b = np.asarray(sol.t), np.asarray(sol.b)
    on_bed = b == 0.0
    assert on_bed.any() and float(sol.b_min) == 0.0
    assert t[on_bed].max() - t[on_bed].min() > 0.2  # seconds on the bed
    assert b[-1] == 0.02 and np.isfinite(float(sol.t_stop))


def test_profiles_agree_with_the_projection_scheme():
    # U(Z) at 0.3 s on the same 200 cell centres: within 1% of the surface velocity scale.
    scene = viscous(22.0, 5e-5)
    mi = jf.simulate(scene, scheme="moving-interface", nz=200, snapshots=(0.3,))
    pr = jf.simulate(scene, nz=200, snapshots=(0.3,))
    assert np.abs(np.asarray(mi.U) - np.asarray(pr.U)).max() < 0.01


def test_a_layer_thinner_than_a_cell_still_takes_time_to_stop():
    # b0 within one cell of h: the run ends at once, but t_stop is the time for the top to
    # decelerate at the rate S (the maximum-principle bound), not 0.
    scene = jf.Scene.from_degrees(22.0, 26.0, b0=0.0199, rheology=jf.ConstantViscosity(5e-5))
    sol = jf.simulate(scene, scheme="moving-interface", nz=200)
    bound = float(jf.analytic.stopping_time(scene))
    assert 0.0 < float(sol.t_stop) <= bound * (1 + 1e-12)
