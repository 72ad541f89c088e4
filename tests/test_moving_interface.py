"""The moving-interface scheme (section 4.1): convergence, agreement with the projection scheme,
its two ends (the stop, and the interface on the bed), and its time steps: bounded by its own
limits whatever dt_max (issue 15, defect 5), with an honest Courant number."""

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
    # from the time-step study) below the finest grid difference (1.2e-5 m). Measured: 0.87 (b),
    # 1.28 (t_stop; the pairwise orders fall from 1.5 to 1.2, towards 1, with nY).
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
    # measured 0.88. The b(t) differences shrink more slowly (0.64) because part of the run is
    # CFL-limited and does not refine with dt_max; they must still decrease. The ladder stays
    # below the first-step bound of the scheme ((0.9 (h - b0) dY)^2 / nu = 3.6e-4 s at nY = 100,
    # see the module doc), above which dt_max no longer sets the first step.
    scene = viscous()
    dts = (3.2e-4, 1.6e-4, 8e-5, 4e-5)
    sols = {d: jf.simulate(scene, scheme="moving-interface", nz=100, dt_max=d)
            for d in (*dts, 2e-5)}
    t_max = 0.9 * float(sols[2e-5].t_stop)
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


def honest_courant(sol, h, nY):
    """max over the steps taken of |b^{n+1} - b^n| / ((h - b^n) dY), eq. (25), recomputed from the
    recorded b(t). The final step of a run that stopped jumps b to h by construction (the
    scheme's module doc) and is left out."""
    b = np.asarray(sol.b)
    c = np.abs(np.diff(b)) / ((h - b[:-1]) / nY)
    return c[:-1].max() if np.isfinite(float(sol.t_stop)) else c.max()


@pytest.fixture(scope="module")
def reference_22():
    """The paper's step, dt_max = 1e-4 s, at nY = 200 (theta = 22 deg, nu = 5e-5)."""
    return jf.simulate(viscous(), scheme="moving-interface", nz=200, dt_max=1e-4)


@pytest.mark.parametrize("dt_max", [10.0, 0.1])
def test_a_large_dt_max_is_bounded_by_the_scheme_s_own_limits(dt_max, reference_22):
    # Issue 15, defect 5. Before the fix, dt_max = 10 took one step (t_stop = 1.376 s, b_min = b0,
    # courant reported 0) and dt_max = 0.1 gave t_c = 0.123 s (0.064 s here) with courant 17.9.
    # Now no step exceeds the interface-crossing bound cfl dY (h - b) alpha / S <= cfl dY h
    # alpha / S (alpha = U0(h)/(h - b0)), 8.3e-3 s, and every step taken obeys (25).
    # Tolerances: the scheme is first order in dt with a t_stop error of K dt, K = 0.56-0.84
    # (t_stop(dt) - t_stop(dt/2) over dt in [5e-5, 1.6e-3], nY = 200); K = 1 at the largest
    # allowed step bounds the error of t_stop and t_c (measured 2.0e-3 and 1.6e-3 s, both
    # cases). b_min within one mapped cell (h - b0) dY = 7.5e-5 m (measured 2.8e-5 m).
    scene = viscous()
    sol = jf.simulate(scene, scheme="moving-interface", nz=200, dt_max=dt_max)
    S, alpha = float(scene.source_term), float(scene.surface_velocity) / (0.02 - 0.005)
    dt_bound = 0.9 * 0.02 / 200 * alpha / S
    steps = np.diff(np.asarray(sol.t))
    assert steps.size > 1 and steps.max() <= dt_bound * (1 + 1e-12)
    assert abs(float(sol.t_stop) - float(reference_22.t_stop)) <= 1.0 * dt_bound
    assert abs(float(sol.t_c) - float(reference_22.t_c)) <= 1.0 * dt_bound
    assert abs(float(sol.b_min) - float(reference_22.b_min)) <= 0.015 / 200


@pytest.mark.parametrize("dt_max", [1e-4, 10.0, 0.1])
def test_the_reported_courant_number_is_the_largest_taken_and_obeys_25(dt_max):
    # Solution.courant must be what the recorded b(t) shows (the same numbers: round-off,
    # 1e-12 relative), the first step included, and at most 1 (eq. 25: a step breaking it is
    # redone). Before the fix: 1.47 at dt_max = 1e-4 (the second step), 17.9 at dt_max = 0.1,
    # and 0 at dt_max = 10 (one step). Above 0.5: the end of every run is limited by (25) at
    # cfl = 0.9 (measured 0.9994), so a smaller report would hide steps.
    sol = jf.simulate(viscous(), scheme="moving-interface", nz=200, dt_max=dt_max)
    np.testing.assert_allclose(float(sol.courant), honest_courant(sol, 0.02, 200), rtol=1e-12)
    assert 0.5 < float(sol.courant) <= 1.0


def test_a_layer_a_hundred_times_thinner_than_the_viscous_length():
    # Issue 15, defect 5: h = 1e-4 m, b0 = 5e-5 m, 1/90 of l = nu alpha1 / S (eq. 34); viscosity
    # crosses the flowing layer in (h - b0)^2 / nu = 5e-5 s. Before the fix the first step of
    # 1e-4 s moved b by 176 mapped cells (t_stop 2.74e-4 s, 8% off). Now every step obeys (25),
    # and t_stop agrees with the projection scheme (nz = 100, converged to 4e-5 relative against
    # nz = 200). Tolerance 2%: the moving-interface scheme is first order in dY, its t_stop at
    # nY = 200, 400, 800, 1600 is 2.551, 2.544, 2.541, 2.539e-4 s, 0.55% above the limit at
    # nY = 200; 2% is below the error before the fix (8%).
    scene = jf.Scene.from_degrees(22.0, 26.0, h=1e-4, b0=5e-5,
                                  rheology=jf.ConstantViscosity(5e-5))
    mi = jf.simulate(scene, scheme="moving-interface", nz=200)
    pr = jf.simulate(scene, scheme="projection", nz=100, t_end=1e-3)
    assert float(mi.courant) <= 1.0
    np.testing.assert_allclose(float(mi.courant), honest_courant(mi, 1e-4, 200), rtol=1e-12)
    assert abs(float(mi.t_stop) / float(pr.t_stop) - 1.0) < 0.02
