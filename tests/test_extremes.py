"""Numerical stability at the extremes (issue 7), in float64 and float32.

Every case checks the same invariants (:func:`assert_invariants`): finite outputs, U >= 0, U
nondecreasing in Z (the whole profile: zero below the interface, increasing above it), 0 <= b <= h,
no NaN stopping time; and a finite derivative through ``simulate(scene_of(p), plan=plan)`` with the
plan made once from the concrete scene (:func:`run_with_gradient`). On top of that each case asserts
the behaviour the physics predicts there:

* nu -> 0: the exact inviscid solution, up to the free-surface boundary layer;
* nu large: the interface reaches the bed, the bed does not slip, the layer still stops;
* theta -> delta (S -> 0+): t_stop ~ 1/S; theta = delta: no stop; theta > delta: no static layer;
* b0 = 0 and b0 -> h; h from 2 mm to 20 cm (an exact similarity of the scheme); nz from 8 to
  2000; mu(I) with mu2 -> mu_s+;
* float32 against float64.

Symbols used in the tolerances: alpha = 70 1/s (linear initial profile), dZ = h / nz, U0(h) the
initial surface velocity, t0 = U0(h) / S the inviscid stopping time (eq. 17).
"""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import rms_on

import jaxflow as jf
from jaxflow import timegrid

DTYPES = ("float64", "float32")
DELTA = math.radians(26.0)
ALPHA = jf.LinearProfile().alpha1  # 1/s, shear of the default initial profile
EPS = {d: float(np.finfo(d).eps) for d in DTYPES}

# U nondecreasing in Z, tolerance: under the CFL condition (30) the explicit step is a monotone
# scheme (a convex combination of neighbours, then max(., 0)), so a nondecreasing profile stays
# nondecreasing in exact arithmetic, and the snapshots are convex combinations of two steps. Only
# rounding can break the order: a few ulps of the largest velocity per operation, which the next
# step's averaging does not amplify. 16 ulps of max U leaves room for the handful of roundings of
# one step (measured: no decreasing pair at all in any case below).
MONOTONE_ULPS = 16


# float32 against float64, and any two runs that differ only by rounding. float32 rounds each
# operation to 6e-8 relative; a random walk over the 1.6e4 steps of the default scene (nz = 200) on
# O(1 m/s) velocities moves the interface by ~1e-7 m. Bounds an order above that estimate:
# F32_RMS_B = 1e-6 m (a hundredth of a cell) rms over [0, 0.9 t_stop], F32_MAX_B = 1e-5 m (a
# tenth of a cell) at any record (near the stop b is set by velocities close to 0, whose relative
# round-off is larger), F32_T_REL = 1e-5 relative in t_stop, and F32_GRAD_REL = 1e-3 relative in
# dt_stop/dnu (a sum of sensitivities over every step, amplified by the kinks of max(., 0)).
# ROUNDOFF scales them to a dtype: 1 for float32, eps64 / eps32 = 2e-9 for float64.
F32_RMS_B, F32_MAX_B, F32_T_REL, F32_GRAD_REL = 1e-6, 1e-5, 1e-5, 1e-3
ROUNDOFF = {"float32": 1.0, "float64": EPS["float64"] / EPS["float32"]}
# Runs compared to rounding take the same interface in both dtypes, and the one these bounds were
# measured on: the reconstruction from U. The momentum balance (interface "auto" in float64)
# divides M's change over a step by S dt, so its round-off is eps |M| / (S dt), 5e-15 m at
# nz = 200, against 1e-18 m for the reconstruction; its float32 round-off is in
# tests/test_derivatives.py.
ROUNDING = {"interface": "continuous"}


def assert_invariants(sol, h, dtype):
    """Finite outputs, 0 <= U, U nondecreasing in Z (MONOTONE_ULPS), 0 <= b <= h, t_stop not NaN."""
    U, b, t = (np.asarray(x) for x in (sol.U, sol.b, sol.t))
    if sol.plan.scheme != "analytic":  # see test_float32_is_honoured_by_the_analytic_scheme
        for name, x in (("U", U), ("b", b), ("t", t), ("t_stop", sol.t_stop)):
            assert np.asarray(x).dtype == np.dtype(dtype), f"{name} is not {dtype}"
    for name, x in (("U", U), ("b", b), ("t", t), ("t_c", sol.t_c), ("b_min", sol.b_min)):
        assert np.all(np.isfinite(np.asarray(x))), f"{name} is not finite"
    assert not math.isnan(float(sol.t_stop))
    assert U.min() >= 0.0, "negative velocity"
    steps = np.diff(U, axis=-1)
    assert steps.min() >= -MONOTONE_ULPS * EPS[dtype] * U.max(), "U decreases with Z"
    h_dtype = np.asarray(h, dtype=b.dtype)  # h as the solver holds it
    assert b.min() >= 0.0 and b.max() <= h_dtype, "b outside [0, h]"


def run_with_gradient(scene_of, p0, observable, **settings):
    """One jitted run of ``simulate(scene_of(p0))`` on a plan from the concrete scene, and the
    derivative of ``observable(solution)`` with respect to the scalar p (reverse mode)."""
    plan = jf.plan(scene_of(p0), **settings)

    def f(p):
        sol = jf.simulate(scene_of(p), plan=plan)
        return observable(sol), sol

    (_, sol), grad = jax.jit(jax.value_and_grad(f, has_aux=True))(p0)
    return sol, float(grad)


def at(sols, i):
    """The i-th solution of a vmapped batch."""
    return jax.tree_util.tree_map(lambda x: x[i], sols)


def scene(theta_deg=22.0, delta=DELTA, rheology=None, **kwargs):
    rheology = jf.ConstantViscosity(5e-5) if rheology is None else rheology
    return jf.Scene(theta=math.radians(theta_deg), delta=delta, rheology=rheology, **kwargs)


def boundary_layer_gap(nu, t, S, alpha=ALPHA):
    """Time the free-surface boundary layer takes off the run [s].

    With dU/dZ = 0 at the surface and the linear initial profile, the even reflection about Z = h
    shows that the surface velocity of the viscous problem is exactly U0(h) - S t - 2 alpha
    sqrt(nu t / pi) while the diffusion length sqrt(nu t) is short of the interface; the layer
    therefore stops earlier by 2 alpha sqrt(nu t / pi) / S.
    """
    return 2.0 * alpha * np.sqrt(nu * t / np.pi) / S


def interface_samples(sol, times):
    return np.interp(times, np.asarray(sol.t, float), np.asarray(sol.b, float))


# ---- the default scene (theta = 22 deg, nu = 5e-5, nz = 200), shared by several tests ---------


@functools.cache
def default_run(dtype):
    sol, grad = run_with_gradient(lambda nu: scene(rheology=jf.ConstantViscosity(nu)), 5e-5,
                                  lambda s: s.t_stop, dtype=dtype, **ROUNDING)
    return sol, grad


# ---- nu -> 0 ---------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
def test_vanishing_viscosity_approaches_the_inviscid_solution(dtype, record_property):
    nu, nz = 1e-8, 200
    sol, grad = run_with_gradient(lambda nu: scene(rheology=jf.ConstantViscosity(nu)), nu,
                                  lambda s: s.t_stop, dtype=dtype, nz=nz)
    base = scene(rheology=jf.ConstantViscosity(nu))
    assert_invariants(sol, base.h, dtype)
    assert sol.scheme == "projection"
    # Quick: the CFL step (30) is far longer than the run, so the step count is the MIN_STEPS
    # floor (rounded up to whole blocks), not the CFL count.
    dz = base.h / nz
    cfl_steps = math.ceil(sol.plan.t_end / (0.9 * dz**2 / (2.0 * nu)))
    assert cfl_steps < timegrid.MIN_STEPS
    assert sol.plan.n_steps <= 2 * timegrid.MIN_STEPS
    assert float(sol.courant) < 0.1  # the achieved number (plan.courant is the target)

    exact = jf.simulate(base.replace(rheology=jf.Inviscid()), dtype=dtype)
    assert exact.scheme == "analytic"
    t0, S = float(exact.t_stop), float(base.source_term)
    t_stop = float(sol.t_stop)
    # t_stop: below t0 (maximum principle, timegrid docstring), and equal to t0 minus the
    # free-surface boundary layer (boundary_layer_gap, 0.012 s here) up to HALF_CELL_GAP, the time
    # the top cell's initial velocity, sampled dZ/2 below the surface, is short of U0(h):
    # alpha dZ / (2 S) = 0.0046 s. Measured: 6e-4 s from the corrected value, 0.0127 s below t0.
    gap = boundary_layer_gap(nu, t0, S)
    half_cell_gap = ALPHA * dz / (2.0 * S)
    print(f"{dtype} nu = 1e-8: t_stop {t_stop:.6f} s, inviscid {t0:.6f} s, boundary layer "
          f"{gap:.4f} s, steps {sol.plan.n_steps}")
    record_property("t_stop_minus_inviscid", t_stop - t0)
    assert t_stop <= t0
    assert abs(t_stop - (t0 - gap)) <= half_cell_gap
    # b(t): the capped reconstruction of eq. (32) claims b within about a cell of the exact
    # inviscid interface when the parabolic zone (nu alpha / S ~ 1e-6 m) is unresolved
    # (docs/design.md, design notes);
    # bound: two cells before 0.9 t_stop (the last 10% is where the boundary layer shifts the stop).
    # Measured: 1.15 cells.
    t = np.asarray(sol.t, float)
    early = t < 0.9 * t_stop
    error = np.abs(np.asarray(sol.b, float) - interface_samples(exact, t))[early].max()
    assert error <= 2.0 * dz
    # viscosity only shortens the run: dt_stop/dnu < 0, and finite
    assert math.isfinite(grad) and grad < 0.0


# ---- nu large --------------------------------------------------------------------------------

# The run at nu = 1e-3 has the interface on the bed from about 0.002 s to 0.24 s (and stops at
# 0.28 s); the snapshots are in that interval, and the test first asserts that b = 0 there.
ON_BED_TIMES = (0.06, 0.12, 0.18)
# No slip at the bed (ghost U_0 = -U_1): U ~ U'(0) Z there, so the linear extrapolation of the two
# lowest cells to Z = 0, 1.5 U_1 - 0.5 U_2, vanishes up to (3/8) |U''| dZ^2, i.e. (3/4) dZ |U''/U'|
# relative to U_1: about 0.02 at nz = 100 for the bed layer sqrt(nu t) >~ 8 mm thick. A slipping
# bed would leave it at about U_1 (relative 1). Bound 0.1 (measured at most 0.022).
NO_SLIP_REL = 0.1


@pytest.mark.parametrize("dtype", DTYPES)
def test_large_viscosity_interface_reaches_the_bed_and_the_layer_stops(dtype):
    nu, nz = 1e-3, 100
    sol, grad = run_with_gradient(lambda nu: scene(rheology=jf.ConstantViscosity(nu)), nu,
                                  lambda s: s.t_stop, dtype=dtype, nz=nz,
                                  snapshots=ON_BED_TIMES)
    base = scene(rheology=jf.ConstantViscosity(nu))
    assert_invariants(sol, base.h, dtype)
    b = np.asarray(sol.b, float)
    assert float(sol.b_min) == 0.0 and b.min() == 0.0
    assert np.all(interface_samples(sol, ON_BED_TIMES) == 0.0)
    U = np.asarray(sol.U, float)
    assert np.all(U[:, 0] > 0.0), "the layer flows right down to the bed"
    extrapolated = 1.5 * U[:, 0] - 0.5 * U[:, 1]
    assert np.all(np.abs(extrapolated) <= NO_SLIP_REL * U[:, 0]), extrapolated / U[:, 0]
    t_stop = float(sol.t_stop)
    t0 = float(jf.analytic.stopping_time(base))
    print(f"{dtype} nu = 1e-3: t_stop {t_stop:.4f} s (inviscid bound {t0:.4f} s), bed reached")
    assert math.isfinite(t_stop) and t_stop < t0
    assert b[-1] == pytest.approx(float(base.h))  # at rest: the interface is at the surface
    assert math.isfinite(grad) and grad < 0.0


# ---- theta -> delta, theta = delta, theta > delta: one batch of slopes ------------------------

FIT_OFFSETS_DEG = (1.0, 0.5, 0.25, 0.125)  # delta - theta: S from 0.19 down to 0.024 m/s^2
SLOPES = tuple(DELTA - math.radians(e) for e in FIT_OFFSETS_DEG) + (DELTA, math.radians(30.0))
N_FIT = len(FIT_OFFSETS_DEG)  # then theta = delta (S = 0 exactly) and 30 deg (S = -0.76 m/s^2)
SLOPE_NU = 1e-8  # near-inviscid, so that the runs stay MIN_STEPS-limited however long they are


@functools.cache
def slope_runs(dtype):
    """All slopes in one vmapped run per scheme, on one plan: that of theta = delta, which runs to
    MAX_TIME (the stopping slopes stop inside it, the longest at 42 s). Projection (nu = 1e-8,
    nz = 200): the solutions and the reverse-mode Jacobian of (t_stop, mean U at the last
    snapshot) with respect to theta; analytic: the solutions."""
    thetas = jnp.asarray(SLOPES)

    def viscous(theta):
        return jf.Scene(theta=theta, delta=DELTA, rheology=jf.ConstantViscosity(SLOPE_NU))

    def inviscid(theta):
        return jf.Scene(theta=theta, delta=DELTA, rheology=jf.Inviscid())

    plan = jf.plan(viscous(DELTA), dtype=dtype)
    assert plan == jf.plan(viscous(SLOPES[-1]), dtype=dtype)  # both run to MAX_TIME

    def f(theta):
        sol = jf.simulate(viscous(theta), plan=plan)
        return jnp.stack([sol.t_stop, jnp.mean(sol.U[-1])]), sol

    jac, sols = jax.jit(jax.vmap(jax.jacrev(f, has_aux=True)))(thetas)
    exact_plan = jf.plan(inviscid(DELTA), dtype=dtype)
    exact = jax.jit(jax.vmap(lambda th: jf.simulate(inviscid(th), plan=exact_plan)))(thetas)
    S = np.asarray(jax.vmap(lambda th: inviscid(th).source_term)(thetas))
    n = len(SLOPES)
    return ([at(sols, i) for i in range(n)], np.asarray(jac, float),
            [at(exact, i) for i in range(n)], S)


@pytest.mark.parametrize("dtype", DTYPES)
def test_stopping_time_diverges_like_one_over_S(dtype, record_property):
    sols, jac, exact, S = slope_runs(dtype)
    sols, exact, S = sols[:N_FIT], exact[:N_FIT], S[:N_FIT]
    dt_dtheta = jac[:N_FIT, 0]
    h, nz = 0.02, sols[0].plan.nz
    for s in sols + exact:
        assert_invariants(s, h, dtype)
    t0 = ALPHA * (h - 0.005) / S  # eq. (17), U0(h) = alpha (h - b0) = 1.05 m/s
    fits = {}
    for kind, runs in (("projection", sols), ("analytic", exact)):
        assert all(s.scheme == kind for s in runs)
        t_stop = np.array([float(s.t_stop) for s in runs])
        assert np.all(np.isfinite(t_stop))
        fits[kind] = np.polyfit(np.log(S), np.log(t_stop), 1)[0]  # t_stop ~ S^exponent
        record_property(f"exponent_{kind}", fits[kind])
        print(f"{dtype} {kind}: S {S}, t_stop {t_stop}, fitted exponent {fits[kind]:.5f}")
    # analytic: t_stop = U0(h)/S exactly (eq. 17), the exponent is -1 up to the rounding of S,
    # whose tan(delta) - tan(theta) cancels to relative eps tan(delta)/(tan(delta) - tan(theta))
    # <= 7e-6 in float32 at 0.125 deg. Bound 1e-5 (float64: ~1e-15).
    assert abs(fits["analytic"] + 1.0) <= 1e-5
    # projection, nu = 1e-8: t_stop = t0 (1 - g), g = boundary_layer_gap / t0, which grows like
    # t0^(1/2) ~ S^(-1/2) (g = 0.018 ... 0.050 here), so the local exponent is -1 + g/2/(1 - g):
    # the fitted one must be -1 within the largest g (EXPONENT_TOL, twice that shift). Each t_stop
    # must match t0 - gap within the half-cell sampling of the top velocity, as at nu -> 0 above.
    # Measured exponent: -0.9846 (the corrected inviscid law t0 (1 - g) gives -0.9840).
    t_stop = np.array([float(s.t_stop) for s in sols])
    gap = boundary_layer_gap(SLOPE_NU, t0, S)
    g = gap / t0
    exponent_tol = float(g.max())
    half_cell_gap = ALPHA * (h / nz) / (2.0 * S)
    assert abs(fits["projection"] + 1.0) <= exponent_tol
    assert np.all(t_stop <= t0)
    assert np.all(np.abs(t_stop - (t0 - gap)) <= half_cell_gap)
    # dt_stop/dtheta, finite and positive (closer to delta, longer run); it approaches the inviscid
    # derivative: d(t0 (1 - g))/dtheta = dt0/dtheta (1 - 3 g / 2), bound 2 g on the relative
    # difference (measured 0.026 ... 0.073, with 1.5 g = 0.026 ... 0.075).
    dt0 = np.asarray(jax.vmap(jax.grad(lambda th: jf.analytic.stopping_time(
        jf.Scene(theta=th, delta=DELTA, rheology=jf.Inviscid()))))(jnp.asarray(SLOPES[:N_FIT])))
    assert np.all(np.isfinite(dt_dtheta)) and np.all(dt_dtheta > 0.0)
    ratio = dt_dtheta / dt0
    assert np.all(ratio < 1.0) and np.all(np.abs(ratio - 1.0) <= 2.0 * g)


def assert_surface_decelerates_only_by_diffusion(sol, S):
    # For S <= 0 nothing stops the layer: the surface velocity is U0(h) - S t minus the
    # free-surface boundary layer (boundary_layer_gap in velocity units); the bed boundary layer,
    # sqrt(nu t) <= 1.1 mm, stays far below the surface. SURFACE_TOL = alpha dZ, the spread of the
    # initial linear profile over one cell (the top cell starts dZ/2 below the surface). Measured:
    # within 0.0035 m/s = alpha dZ / 2.
    t = np.asarray(sol.snapshot_times, float)
    h, b0 = 0.02, 0.005
    surface_tol = ALPHA * h / sol.plan.nz
    expected = ALPHA * (h - b0) - S * t - 2.0 * ALPHA * np.sqrt(SLOPE_NU * t / np.pi)
    top = np.asarray(sol.U, float).max(axis=1)
    assert np.all(np.abs(top - expected) <= surface_tol), (top, expected)


@pytest.mark.parametrize("dtype", DTYPES)
def test_theta_equal_to_delta_never_stops(dtype):
    sols, jac, exact, S = slope_runs(dtype)
    sol, ex = sols[N_FIT], exact[N_FIT]
    assert S[N_FIT] == 0.0  # exactly
    for s in (sol, ex):
        assert_invariants(s, 0.02, dtype)
        assert math.isinf(float(s.t_stop))
    assert_surface_decelerates_only_by_diffusion(sol, 0.0)
    # the inviscid solution is steady for S = 0 (section 3.1): b = b0 and U = U0 throughout
    assert np.all(np.asarray(ex.b) == np.asarray(0.005, ex.b.dtype))
    np.testing.assert_array_equal(np.asarray(ex.U),
                                  np.broadcast_to(np.asarray(ex.U[0]), ex.U.shape))
    # derivatives finite: t_stop = inf on a whole neighbourhood of theta (zero derivative, not
    # NaN); the flow is faster when steeper
    assert jac[N_FIT, 0] == 0.0
    assert math.isfinite(jac[N_FIT, 1]) and jac[N_FIT, 1] > 0.0


@pytest.mark.parametrize("dtype", DTYPES)
def test_theta_above_delta_has_no_static_layer(dtype):
    sols, jac, exact, S = slope_runs(dtype)
    assert S[-1] < 0.0
    for s in (sols[-1], exact[-1]):
        assert_invariants(s, 0.02, dtype)
        b = np.asarray(s.b)
        # eq. (11): no static layer for theta > delta; b(0) = b0 is the given initial state
        assert b[0] == np.asarray(0.005, b.dtype) and np.all(b[1:] == 0.0)
        assert math.isinf(float(s.t_stop))
    assert_surface_decelerates_only_by_diffusion(sols[-1], float(S[-1]))
    assert jac[-1, 0] == 0.0
    assert math.isfinite(jac[-1, 1]) and jac[-1, 1] > 0.0


# ---- b0 = 0 and b0 -> h ------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
def test_no_initial_static_layer(dtype):
    base = scene(b0=0.0)
    sol, grad = run_with_gradient(lambda nu: scene(b0=0.0, rheology=jf.ConstantViscosity(nu)),
                                  5e-5, lambda s: s.t_stop, dtype=dtype)
    assert_invariants(sol, base.h, dtype)
    b = np.asarray(sol.b, float)
    t_stop, t0 = float(sol.t_stop), float(jf.analytic.stopping_time(base))
    print(f"{dtype} b0 = 0: t_stop {t_stop:.4f} s (inviscid bound {t0:.4f} s)")
    assert b[0] == 0.0 and float(sol.b_min) == 0.0
    assert math.isfinite(t_stop) and t_stop < t0  # maximum principle
    assert b[-1] == pytest.approx(float(base.h))
    assert math.isfinite(grad) and grad < 0.0


THIN_FRACTIONS = (1e-2, 1e-4)  # flowing layer h - b0 = 1e-2 h (2 cells) and 1e-4 h (1/50 cell)


@functools.cache
def thin_layer_runs(dtype):
    """{fraction: (solution, d mean(b)/db0, scene)}, one vmapped run on the plan of the thicker
    layer (the thinner one is at rest long before its end)."""
    h = 0.02

    def scene_of(b0):
        return scene(h=h, b0=b0)

    b0s = [h * (1.0 - f) for f in THIN_FRACTIONS]
    plan = jf.plan(scene_of(b0s[0]), dtype=dtype)

    def f(b0):
        sol = jf.simulate(scene_of(b0), plan=plan)
        return jnp.mean(sol.b), sol

    (_, sols), grads = jax.jit(jax.vmap(jax.value_and_grad(f, has_aux=True)))(jnp.asarray(b0s))
    return {fr: (at(sols, i), float(grads[i]), scene_of(b0s[i]))
            for i, fr in enumerate(THIN_FRACTIONS)}


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("fraction", THIN_FRACTIONS)
def test_static_layer_close_to_the_surface_is_finite(fraction, dtype):
    sol, grad, base = thin_layer_runs(dtype)[fraction]
    assert_invariants(sol, base.h, dtype)
    assert math.isfinite(grad)
    b = np.asarray(sol.b, float)
    assert b[-1] == pytest.approx(float(base.h))


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("fraction", [
    THIN_FRACTIONS[0],
    # b0 = h - 1e-4 h: the 2 um flowing layer lies above every cell centre, so the sampled
    # initial U is 0 everywhere: the discrete layer is at rest from t = 0 (t_stop = 0).
    THIN_FRACTIONS[1],
])
def test_static_layer_close_to_the_surface_stops(fraction, dtype):
    # Maximum principle: the layer is at rest by t0 = U0(h)/S (1.8e-4 s for 1e-4 h); the
    # solver must report a finite stop no later than that.
    sol, _, base = thin_layer_runs(dtype)[fraction]
    t_stop, t0 = float(sol.t_stop), float(jf.analytic.stopping_time(base))
    print(f"{dtype} h - b0 = {fraction:g} h: t_stop {t_stop:.3g} s, bound {t0:.3g} s")
    assert math.isfinite(t_stop) and t_stop <= t0


# ---- h from 2 mm to 20 cm ----------------------------------------------------------------------

SCALES = (0.1, 10.0)  # h = 2 mm and 20 cm (b0 = h / 4)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("lam", SCALES)
def test_layer_thickness_similarity(lam, dtype):
    # Similarity: (Z, U, t, nu) -> (lambda Z, lambda U, lambda t, lambda nu) with alpha and S fixed
    # maps solutions of (3)-(5) to solutions, and it maps the discrete scheme to itself: dZ and the
    # CFL step dZ^2 / nu both scale by lambda, so nu dt / dZ^2, the step count and every update
    # coefficient are unchanged. A scaled run therefore differs from the default one by rounding
    # only (lambda is not a power of 2), like float32 from float64: the F32_* bounds times
    # ROUNDOFF[dtype]. t_stop(lambda nu; lambda h) = lambda T(nu / lambda), so dt_stop/dnu is the
    # same at every scale.
    ref, ref_grad = default_run(dtype)

    def scene_of(nu):
        return scene(h=0.02 * lam, b0=0.005 * lam, rheology=jf.ConstantViscosity(nu))

    sol, grad = run_with_gradient(scene_of, 5e-5 * lam, lambda s: s.t_stop, dtype=dtype,
                                  **ROUNDING)
    assert_invariants(sol, 0.02 * lam, dtype)
    assert sol.plan.n_steps == ref.plan.n_steps
    r = ROUNDOFF[dtype]
    t_stop, t_ref = float(sol.t_stop) / lam, float(ref.t_stop)
    b = np.asarray(sol.b, float) / lam
    db = rms_on(ref.t, ref.b, np.asarray(sol.t, float) / lam, b, 0.9 * t_ref)
    db_max = np.abs(b - np.asarray(ref.b, float)).max()
    print(f"{dtype} h = {0.02 * lam:g} m: t_stop / lambda - default {t_stop - t_ref:.2e} s, "
          f"rms b / lambda {db:.2e} m, max {db_max:.2e} m, dt_stop/dnu {grad / ref_grad - 1:.2e}")
    assert abs(t_stop - t_ref) <= F32_T_REL * r * t_ref
    assert db <= F32_RMS_B * r
    assert db_max <= F32_MAX_B * r
    assert math.isfinite(grad)
    assert abs(grad - ref_grad) <= F32_GRAD_REL * r * abs(ref_grad)


# ---- nz from 8 to 2000 -------------------------------------------------------------------------

# nz = 8 (dZ = 2.5 mm, b0 two cells): t_stop converges at about second order (README: 1.91).
# Scaling the nz = 32 error against nz = 200 (8.5e-4 s) by (32/8)^2 gives 1.4e-2 s, i.e. 1.7% of
# t_stop: COARSE_T_REL = 2% (measured 0.17%). b: the reconstruction is exact on the parabola of
# eq. (7), but the parabolic zone nu alpha / S = 4.6 mm spans two cells, so a cell of
# reconstruction error plus the discretisation error of the same order: COARSE_B_CELLS = 2 cells
# rms over [0, 0.9 t_stop] (measured 0.96).
COARSE_T_REL = 0.02
COARSE_B_CELLS = 2.0


@pytest.mark.parametrize("dtype", DTYPES)
def test_coarsest_grid(dtype):
    nz = 8
    ref, _ = default_run("float64")
    sol, grad = run_with_gradient(lambda nu: scene(rheology=jf.ConstantViscosity(nu)), 5e-5,
                                  lambda s: s.t_stop, dtype=dtype, nz=nz)
    assert_invariants(sol, 0.02, dtype)
    t_stop, t_ref = float(sol.t_stop), float(ref.t_stop)
    db = rms_on(ref.t, ref.b, np.asarray(sol.t, float), np.asarray(sol.b, float), 0.9 * t_ref)
    print(f"{dtype} nz = 8: t_stop {t_stop:.5f} s (nz = 200: {t_ref:.5f}), rms b {db:.2e} m")
    assert abs(t_stop - t_ref) <= COARSE_T_REL * t_ref
    assert db <= COARSE_B_CELLS * 0.02 / nz
    assert math.isfinite(grad) and grad < 0.0


FINE_T_END = 0.01  # s: the erosion phase (b drops from 5 to 3.6 mm), 11136 steps at nz = 2000


@functools.cache
def short_reference(nz):
    return jf.simulate(scene(), nz=nz, t_end=FINE_T_END, **ROUNDING)


@pytest.mark.parametrize("dtype", DTYPES)
def test_finest_grid(dtype, record_property):
    nz = 2000
    sol, grad = run_with_gradient(lambda nu: scene(rheology=jf.ConstantViscosity(nu)), 5e-5,
                                  lambda s: jnp.mean(s.b), dtype=dtype, nz=nz, t_end=FINE_T_END,
                                  **ROUNDING)
    assert_invariants(sol, 0.02, dtype)
    # Convergence continues to nz = 2000 (no round-off floor yet over 1.1e4 steps): the nz = 400
    # run is at least twice as close to it as the nz = 200 run (an order >= 1; measured ratio 4.2,
    # order ~2), and within half a cell of the nz = 400 grid (2.5e-5 m; measured 5.6e-6 m).
    # The reconstruction (ROUNDING) in every run: the momentum b (interface "auto") is
    # closer at nz = 200 and 400 (7.0e-6 and 4.5e-6 m from nz = 2000) but converges at order 0.6
    # over this erosion phase, where b falls like sqrt(t) and a step's mean lags its end.
    t, b = np.asarray(sol.t, float), np.asarray(sol.b, float)
    d200 = rms_on(t, b, short_reference(200).t, short_reference(200).b, FINE_T_END)
    d400 = rms_on(t, b, short_reference(400).t, short_reference(400).b, FINE_T_END)
    record_property("rms_400_vs_2000", d400)
    print(f"{dtype} nz = 2000, t <= {FINE_T_END} s: rms b against nz = 200 {d200:.2e} m, "
          f"nz = 400 {d400:.2e} m")
    assert d400 <= 0.5 * d200
    assert d400 <= 0.5 * 0.02 / 400
    assert float(sol.b_min) < 0.005  # the viscous interface erodes the static layer (sec. 4.4)
    assert math.isfinite(grad) and grad < 0.0  # more viscosity, deeper erosion


# ---- mu(I) with mu2 -> mu_s+ -------------------------------------------------------------------

MU2_EXCESS = 1e-9  # mu2 = tan(delta) (1 + 1e-9): in float32 mu2 - mu_s rounds to exactly 0


@pytest.mark.parametrize("dtype", DTYPES)
def test_mu_i_with_mu2_barely_above_mu_s(dtype):
    nz = 200
    mu2 = math.tan(DELTA) * (1.0 + MU2_EXCESS)
    sol, grad = run_with_gradient(lambda mu2: scene(rheology=jf.MuI(mu2=mu2)), mu2,
                                  lambda s: s.t_stop, dtype=dtype, nz=nz)
    base = scene(rheology=jf.MuI(mu2=mu2))
    assert_invariants(sol, base.h, dtype)
    assert sol.plan.n_steps <= 2 * timegrid.MIN_STEPS  # nu0 ~ 7e-13: MIN_STEPS-limited
    # mu2 -> mu_s makes the viscosity vanish (nu <= nu0 at the bed, the viscosity bound), so the
    # run tends to the inviscid one sampled on the grid: U0 at the top cell centre decreasing at
    # the rate S, t_grid = U0(h - dZ/2) / S. The viscous correction is at most the free-surface
    # boundary layer at nu0 (boundary_layer_gap, 1e-4 s), and t_stop <= t0 (maximum principle).
    # Measured: 1e-8 s (float64), 3e-6 s (float32) from t_grid.
    S, dz = float(base.source_term), base.h / nz
    t0 = float(jf.analytic.stopping_time(base))
    t_grid = ALPHA * (base.h - dz / 2 - base.b0) / S
    nu0 = float(base.rheology.viscosity_bound(base))
    t_stop = float(sol.t_stop)
    print(f"{dtype} mu2 - mu_s = {mu2 - math.tan(DELTA):.1e}: t_stop {t_stop:.8f} s, sampled "
          f"inviscid {t_grid:.8f} s, exact inviscid {t0:.8f} s")
    assert t_stop <= t0
    assert abs(t_stop - t_grid) <= boundary_layer_gap(nu0, t0, S)
    # b(t) within two cells of the exact inviscid interface before 0.9 t_stop, as at nu -> 0
    t = np.asarray(sol.t, float)
    early = t < 0.9 * t_stop
    exact_b = np.asarray(jf.analytic.interface(base, t))
    assert np.abs(np.asarray(sol.b, float) - exact_b)[early].max() <= 2.0 * dz
    assert math.isfinite(grad) and grad < 0.0  # more friction at large I, earlier stop


# ---- float32 against float64 -------------------------------------------------------------------


def test_float32_against_float64_default_scene(record_property):
    # Default scene (theta = 22 deg, nu = 5e-5, nz = 200); bounds F32_* at the top of the file.
    s64, g64 = default_run("float64")
    s32, g32 = default_run("float32")
    t = np.asarray(s64.t, float)
    db = rms_on(s64.t, s64.b, np.asarray(s32.t, float), np.asarray(s32.b, float),
                0.9 * float(s64.t_stop))
    db_max = np.abs(np.asarray(s32.b, float) - np.asarray(s64.b, float)).max()
    dt = abs(float(s32.t_stop) - float(s64.t_stop)) / float(s64.t_stop)
    dg = abs(g32 - g64) / abs(g64)
    for name, value in (("rms_b", db), ("max_b", db_max), ("rel_t_stop", dt), ("rel_grad", dg)):
        record_property(f"float32_{name}", value)
    print(f"float32 vs float64 (default scene, nz = 200, {len(t) - 1} steps): rms b {db:.2e} m, "
          f"max b {db_max:.2e} m, t_stop {dt:.2e} relative, dt_stop/dnu {dg:.2e} relative")
    assert db <= F32_RMS_B
    assert db_max <= F32_MAX_B
    assert dt <= F32_T_REL
    assert dg <= F32_GRAD_REL


def test_float32_is_honoured_by_the_analytic_scheme():
    # dtype= is a setting of every scheme (timegrid.Plan): the outputs are float32 arrays, also
    # when the scene's leaves are float64 arrays, as under jax.vmap or jax.grad with respect to a
    # float64 parameter. (The projection scheme casts them: assert_invariants checks its dtype in
    # every case above, the vmapped runs included.)
    base = scene(rheology=jf.Inviscid())
    sol = jf.simulate(base.replace(theta=np.float64(base.theta)), dtype="float32")
    assert sol.scheme == "analytic"
    for name in ("t", "b", "U", "Z", "t_stop"):
        assert np.asarray(getattr(sol, name)).dtype == np.float32, name


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason=(
    "float32 at nz = 2000 (1.5e6 steps): the per-step decrement dt S = 7e-7 m/s is ~6 ulps of U, "
    "and the round-off accumulated over the run puts t_stop 1e-3 relative off float64, 30x the "
    "nz = 200 -> 2000 discretisation change: refining in float32 makes the result worse"))
def test_float32_is_worth_refining_to_nz_2000():
    # Refining only helps while round-off stays below the discretisation error it removes:
    # float32 at nz = 2000 must be at least as close to float64 at nz = 2000 as float64 at
    # nz = 200 is (2.7e-5 s). Measured: 8.2e-4 s. About 35 s.
    s64 = jf.simulate(scene(), nz=2000)
    s32 = jf.simulate(scene(), nz=2000, dtype="float32")
    coarse, _ = default_run("float64")
    err32 = abs(float(s32.t_stop) - float(s64.t_stop))
    err_coarse = abs(float(coarse.t_stop) - float(s64.t_stop))
    print(f"nz = 2000: float32 t_stop error {err32:.2e} s, nz = 200 discretisation "
          f"{err_coarse:.2e} s")
    assert err32 <= err_coarse


def test_a_profile_that_overflows_float32_is_refused():
    # Issue 15, defect 10: the exponential profile at h = 1 m has U0(h) = 2.9e55 m/s, finite in
    # float64 (where the scene is checked) but not in float32, where the run produced NaN.
    scene = jf.Scene.from_degrees(22.0, 26.0, h=1.0, b0=0.25, profile=jf.ExponentialProfile())
    with pytest.raises(ValueError, match="overflows float32: U0"):
        jf.plan(scene, dtype="float32")
    assert jf.plan(scene, dtype="float64", nz=20).dtype == "float64"
