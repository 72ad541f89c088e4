"""The exact inviscid solution for sources that vary in time and depth (eqs. (A1)-(A5) of
:mod:`jaxflow.analytic`): its reduction to eqs. (15)-(17), a brute-force explicit Euler integration
per height in NumPy, independent roots of A(t) = U0(h), and derivatives against central
differences."""

import functools
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_matches_central_differences

import jaxflow as jf
from jaxflow import analytic
from jaxflow._pytree import pytree_dataclass
from jaxflow.schemes import exact
from jaxflow.sources import Friction, FrontPassage, SideWalls, Tabulated
from jaxflow.timegrid import Plan

PROFILES = [jf.LinearProfile(), jf.ExponentialProfile(), jf.BagnoldProfile()]
HORIZON = 10.0  # s: window searched for the final rest; every stop below is before 2.5 s
#: S [m/s^2] changing sign four times: deposition, full erosion, redeposition, erosion, ...
SERIES = dict(times=(0.0, 0.1, 0.25, 0.4, 0.6, 0.8, 1.0),
              values=(0.8, -0.6, 0.9, -0.5, 1.0, 0.7, 0.76))
#: Derivatives of closed forms, and of roots solved to the float spacing: central differences at
#: relative step 1e-6 err by truncation ~ step^2 ~ 1e-12 and by round-off ~ ulp / step ~ 1e-10
#: (relative); 1e-6 leaves four orders of margin, and a wrong derivative term (a missing envelope
#: or implicit term) is O(1) off.
FD_STEP, FD_RTOL = 1e-6, 1e-6


def scene(source, theta=22.0, delta=26.0, profile=None):
    return jf.Scene.from_degrees(theta, delta, rheology=jf.Inviscid(), source=source,
                                 profile=profile or jf.LinearProfile())


def front(amplitude=0.125, decay=0.2, delta=26.0, theta=22.0, **kwargs):
    """Section 5 at 22 deg: dh/dX = -A exp(-t/T) behind the front."""
    return scene(Friction() + FrontPassage(amplitude, decay), theta, delta, **kwargs)


def plan(t_end, n=1000, snapshots=(0.0, 0.3)):
    return Plan(scheme="analytic", reason="test", nz=200, n_steps=n, dt=t_end / n,
                record_every=1, snapshot_times=snapshots, dtype="float64", courant=0.0,
                t_end=t_end)


@jax.jit
def fields(scene, t, Z):
    """U(t, Z) (shape (len t, len Z)), b(t) and t_stop of the exact solution."""
    return (analytic.velocity(scene, t[:, None], Z[None, :]), analytic.interface(scene, t),
            analytic.stopping_time(scene, horizon=HORIZON))


source_values = jax.jit(lambda scene, t, Z: scene.source.value(scene, t, Z))  # S(t, Z) [m/s^2]


def euler(scene, t_end, dt, Z, record):
    """Brute force in NumPy: U <- max(U - dt S(t_n, Z), 0) from U^0, per height Z.

    The inviscid model of section 5 step by step (explicit Euler, then the projection onto
    U >= 0), with no formula of jaxflow.analytic. Returns U at the ``record`` times, the start of
    the final rest of the surface (+inf if it moves at t_end), and the tolerance that bounds the
    error of U: the discrete map is the Skorokhod map of the left Riemann sums of S, which err by
    at most dt TV(S) (TV: total variation of S(., Z) over the run), and that map is 2-Lipschitz
    in the sup norm, so |U_euler - U| <= 2 dt TV; the running maximum between grid times adds at
    most max|dS/dt| dt^2 / 8 < 1e-9 m/s.
    """
    n = int(round(t_end / dt))
    marks = {int(round(t / dt)): i for i, t in enumerate(record)}
    U = np.array(scene.initial_velocity(jnp.asarray(Z)), dtype=float)  # a writable copy
    out = np.empty((len(record), Z.size))
    heights = Z if scene.source.depth_dependent else Z[:1]  # one column serves all otherwise
    moving_until, variation, previous = 0, np.zeros(heights.size), None
    for start in range(0, n + 1, 20_000):
        steps = np.arange(start, min(start + 20_000, n + 1))
        S = np.asarray(source_values(scene, jnp.asarray(steps * dt)[:, None],
                                     jnp.asarray(heights)[None, :]))
        rows = S if previous is None else np.vstack([previous, S])
        variation += np.abs(np.diff(rows, axis=0)).sum(axis=0)
        previous = S[-1:]
        decrements = dt * S
        for j in range(steps.size):
            k = start + j
            if k in marks:
                out[marks[k]] = U
            if U[-1] > 0.0:
                moving_until = k + 1
            np.subtract(U, decrements[j], out=U)
            np.maximum(U, 0.0, out=U)
    t_rest = moving_until * dt if moving_until <= n else math.inf
    return out, t_rest, 2.0 * dt * variation.max() + 1e-9


def grid_interface(U, Z):
    """The highest grid height at rest (0 when even the bed moves)."""
    rest = Z[U <= 0.0]
    return rest.max() if rest.size else 0.0


# --- reduction to section 3 -------------------------------------------------------------------

def closed_form_interface(profile, S, t, b0, h):
    """Section 3.2, items 1-3 (eq. 16 in closed form), written out here."""
    if isinstance(profile, jf.LinearProfile):
        return S * t / profile.alpha1 + b0
    if isinstance(profile, jf.ExponentialProfile):
        return np.log(S * t / profile.alpha2 + np.exp(profile.beta * b0)) / profile.beta
    return h - np.maximum((h - b0) ** 1.5 - S * t / profile.alpha3, 0.0) ** (2.0 / 3.0)


@pytest.mark.parametrize("profile", PROFILES, ids=lambda p: p.name)
@pytest.mark.parametrize("disguise", ["zero_front", "constant_series"])
def test_a_constant_source_in_disguise_gives_eqs_15_to_17(profile, disguise):
    # A constant S written as a time-dependent source runs the general path (pieces, roots of S,
    # bisection and Newton for t_stop) and must give eqs. (15)-(17) for S > 0, b = 0 for S < 0
    # (eq. 11) and the initial state for S = 0.
    for theta in (19.0, 22.0, 24.0, 26.0, 27.0):
        S = float(jf.Scene.from_degrees(theta, 26.0).source_term)
        source = (Friction() + FrontPassage(0.0, 0.2) if disguise == "zero_front"
                  else Tabulated(times=(0.0, 50.0), values=(S, S)))
        s = scene(source, theta, profile=profile)
        u_top = float(s.surface_velocity)
        t = np.linspace(0.0, 1.2 * u_top / S if S > 0 else 2.0, 241)
        Z = np.linspace(0.0, float(s.h), 101)
        U, b, t_stop = (np.asarray(x) for x in fields(s, jnp.asarray(t), jnp.asarray(Z)))
        U0 = np.asarray(s.initial_velocity(jnp.asarray(Z)))
        # Eq. (15): the same products and differences up to order, a few ulps of U ~ 1 m/s.
        np.testing.assert_allclose(U, np.maximum(U0[None, :] - S * t[:, None], 0.0), rtol=0,
                                   atol=1e-14)
        if S > 0.0:
            # Eq. (17): a bisection to the float spacing and one Newton step, a few ulps.
            assert float(t_stop) == pytest.approx(u_top / S, rel=1e-14)
            expected = np.where(S * t >= u_top, s.h,
                                closed_form_interface(profile, S, t, s.b0, s.h))
            # Eq. (16); near t_stop the Bagnold form's 2/3 power turns an ulp of S t (4e-19 in
            # (h - b0)^{3/2}) into (4e-19)^{2/3} ~ 5e-13 m; 1e-12 m covers it.
            np.testing.assert_allclose(b, expected, rtol=0, atol=1e-12)
        else:
            assert math.isinf(float(t_stop))
            expected = np.where(t > 0.0, 0.0, s.b0) if S < 0.0 else np.full_like(t, s.b0)
            # b0 = (U0)^{-1}(0) through the closed forms: the Bagnold 3/2 and 2/3 powers return
            # it to a few ulps (1e-18 m); b = 0 is exact.
            np.testing.assert_allclose(b, expected, rtol=0, atol=1e-16)
            assert np.all(b[t > 0.0] == 0.0) if S < 0.0 else True


@jax.jit
def constant_source_solution(s, t, Z):
    """Eqs. (15)-(17) as jaxflow computed them before sources varied (U, b, t_stop)."""
    S, u_top = s.source_term, s.surface_velocity
    U = jnp.maximum(s.initial_velocity(Z[None, :]) - S * t[:, None], 0.0)
    b = s.profile.inverse(jnp.clip(S * t, 0.0, u_top), s.b0, s.h)
    b = jnp.where(S * t >= u_top, s.h, b)
    b = jnp.where((S < 0.0) & (t > 0.0), 0.0, b)
    return U, b, jnp.where(S > 0.0, u_top / jnp.where(S > 0.0, S, 1.0), jnp.inf)


@pytest.mark.parametrize("profile", PROFILES, ids=lambda p: p.name)
def test_plain_friction_keeps_the_constant_source_formulas(profile):
    # Friction() takes (A2)-(A3) with A = S t and M = max(0, S t): the same operations as before,
    # reordered (max(U0, S t) - S t for max(U0 - S t, 0)), so equal to round-off: XLA fuses the
    # two programs differently, which moves b by an ulp (3.5e-18 m) at a few times; 4 ulps of the
    # largest b (h = 0.02 m) bound that, and U (~1 m/s) agrees to 4 ulps of 1 m/s.
    for theta in (19.0, 22.0, 27.0):
        s = scene(Friction(), theta, profile=profile)
        sol = exact.solve(s, plan(2.0, snapshots=(0.0, 0.3, 0.9, 1.5)))
        U = constant_source_solution(s, sol.snapshot_times, sol.Z)[0]
        _, b, t_stop = constant_source_solution(s, sol.t, sol.Z)
        np.testing.assert_allclose(np.asarray(sol.b), np.asarray(b), rtol=0,
                                   atol=4 * np.spacing(0.02))
        np.testing.assert_allclose(np.asarray(sol.U), np.asarray(U), rtol=0,
                                   atol=4 * np.spacing(1.0))
        t_stop = float(t_stop) if float(t_stop) <= 2.0 else math.inf
        assert float(sol.t_stop) == t_stop  # eq. (17): the very same expression


# --- brute force ------------------------------------------------------------------------------

CASES = {
    # name: (scene, t_end [s], check times [s], flags: the whole bed eroded at that time)
    "front": (front(), 2.0, (0.05, 0.1, 0.15, 0.3, 0.6, 1.0, 1.5), (1, 1, 1, 0, 0, 0, 0)),
    "front_bagnold": (front(profile=jf.BagnoldProfile()), 2.0, (0.05, 0.15, 0.3, 1.0, 1.5),
                      (1, 1, 0, 0, 0)),
    "series": (scene(Tabulated(**SERIES)), 2.0, (0.05, 0.15, 0.3, 0.5, 0.7, 1.2, 1.7),
               (0, 1, 0, 1, 0, 0, 0)),
    # theta > delta: S starts positive (deposition) and ends negative (erosion for good)
    "reverse_front": (front(-0.2, 0.3, theta=27.0), 1.5, (0.2, 0.5, 0.8, 1.2), (0, 0, 1, 1)),
    # side walls: the bed refreezes progressively from Z = 0 (the erosion front z2, eq. A5)
    "front_walls": (scene(Friction() + FrontPassage(0.125, 0.2) + SideWalls(0.1, 0.2)), 2.0,
                    (0.05, 0.085, 0.095, 0.3, 0.6, 1.0, 1.5), (1, 0, 0, 0, 0, 0, 0)),
    "series_walls": (scene(Tabulated(**SERIES) + SideWalls(0.1, 0.2)), 2.0,
                     (0.05, 0.15, 0.2, 0.3, 0.5, 0.7, 1.2), (0, 1, 0, 0, 0, 0, 0)),
}


@pytest.mark.parametrize("case", list(CASES))
def test_matches_a_brute_force_euler_integration(case):
    s, t_end, checks, eroded = CASES[case]
    dt = 5e-6  # s: 4e5 steps; the error bound 2 dt TV(S) is then 1e-5 (front) to 6e-5 (series)
    Z = np.linspace(0.0, float(s.h), 401)
    dZ = Z[1] - Z[0]
    U_bf, t_rest, tol_U = euler(s, t_end, dt, Z, checks)
    U, b, t_stop = (np.asarray(x) for x in fields(s, jnp.asarray(checks), jnp.asarray(Z)))
    np.testing.assert_allclose(U, U_bf, rtol=0, atol=tol_U)  # the bound of euler()
    for k, t in enumerate(checks):
        assert (b[k] == 0.0) == bool(eroded[k]), f"t = {t} s: b = {b[k]}"
        # A grid height above b whose exact U exceeds tol_U moves in the Euler run too, and one
        # below b whose exact margin exceeds it rests: with s the least slope U / (Z - b) over the
        # four cells above b, the grid interface is within dZ (it is a grid height) + tol_U / s.
        above = (Z > b[k]) & (Z <= b[k] + 4 * dZ)
        slope = (U[k][above] / (Z[above] - b[k])).min() if above.any() else np.inf
        assert abs(grid_interface(U_bf[k], Z) - b[k]) <= dZ + tol_U / slope, f"t = {t} s"
    # t_stop: A differs from its Euler sums by dt TV, and the level M or U0(h) by as much, so the
    # crossing moves by 2 dt TV / S(t_stop, h), plus one step for the grid.
    if math.isinf(t_rest):
        assert math.isinf(float(t_stop))
    else:
        S_stop = float(s.source_at(float(t_stop), s.h))
        assert abs(float(t_stop) - t_rest) <= dt + tol_U / S_stop


def front_integral(s, amplitude, decay, t):
    """A(t) of Friction + FrontPassage written out: S0 t - g cos(theta) A T (1 - exp(-t/T))."""
    gc = s.g * math.cos(s.theta)
    S0 = gc * (math.tan(s.delta) - math.tan(s.theta))
    return S0 * t - gc * amplitude * decay * (1.0 - np.exp(-t / decay)), S0, gc


def bisect(f, lo, hi, steps=200):
    """The root of an increasing f on [lo, hi], in NumPy."""
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if f(mid) < 0.0 else (lo, mid)
    return 0.5 * (lo + hi)


def test_front_erodes_the_whole_bed_then_refreezes_it_at_once():
    # 22 deg, A = 0.125, T = 0.2 s: S < 0 until t_r, A < 0 = M until t2 (b = 0, the whole layer a
    # plug over the bed), then the plug stops at once: b jumps to (U0)^{-1}(M) = b0 and rises.
    s = front()
    A, S0, gc = front_integral(s, 0.125, 0.2, 0.0)
    t_r = 0.2 * math.log(gc * 0.125 / S0)  # S(t_r) = 0: the minimum of A
    t2 = bisect(lambda t: front_integral(s, 0.125, 0.2, t)[0], t_r, 1.0)
    eps = 1e-7  # s: S(t2) eps / alpha1 = 6e-10 m of deposition on the far side
    t = jnp.asarray(np.r_[np.linspace(1e-3, t2 - eps, 50), t2 + eps, np.linspace(0.3, 1.2, 10)])
    b = np.asarray(analytic.interface(s, t))
    assert np.all(b[:50] == 0.0)
    S2 = float(s.source_at(t2, 0.0))
    assert b[50] == pytest.approx(s.b0, abs=2 * S2 * eps / 70.0)
    assert np.all(np.diff(b[50:]) > 0.0), "deposition after the refreeze (eq. 9)"


def series_integral(t):
    """A(t) of the piecewise-linear SERIES, exactly (a trapezoid per segment), in NumPy."""
    tk, sk = np.asarray(SERIES["times"]), np.asarray(SERIES["values"])
    i = np.clip(np.searchsorted(tk, t, side="right") - 1, 0, len(tk) - 2)
    cum = np.r_[0.0, np.cumsum(0.5 * (sk[1:] + sk[:-1]) * np.diff(tk))]
    tau = np.minimum(t - tk[i], tk[i + 1] - tk[i])
    slope = (sk[i + 1] - sk[i]) / (tk[i + 1] - tk[i])
    return cum[i] + sk[i] * tau + 0.5 * slope * tau**2 + sk[-1] * max(t - tk[-1], 0.0)


def test_series_refreezes_at_its_running_maximum():
    # After the first local maximum M1 of A (S crosses zero at 0.1 * 0.8 / 1.4 s), the plug
    # refreezes when A is back at M1: b jumps from 0 to (U0)^{-1}(M1) = b0 + M1 / alpha1.
    s = scene(Tabulated(**SERIES))
    t_max = 0.1 * 0.8 / 1.4
    M1 = series_integral(t_max)
    t_min = 0.1 + 0.15 * 0.6 / 1.5  # S back to zero: the minimum of A
    t2 = bisect(lambda t: series_integral(t) - M1, t_min, 0.25 + 0.15 * 0.9 / 1.4)
    eps = 1e-7
    b = np.asarray(analytic.interface(s, jnp.asarray([t_max - eps, t_max + eps, t2 - eps,
                                                     t2 + eps])))
    assert b[0] == pytest.approx(s.b0 + M1 / 70.0, abs=1e-12)  # just before the maximum
    assert b[1] == 0.0 and b[2] == 0.0
    # 2 eps |S| / alpha1 < 4e-9 m of rise or fall on either side of the two instants
    assert b[3] == pytest.approx(s.b0 + M1 / 70.0, abs=4e-9)


stopping_time = jax.jit(analytic.stopping_time)


def test_front_stop_is_the_root_of_A_equal_U0h():
    # A > 0: S increases through 0 at t_r; A < 0 = M before it, so the level of eq. (A4) is
    # U0(h), and A rises through it once. The NumPy bisection and jaxflow both reach the float
    # spacing (a few 1e-16 relative); 1e-13 leaves a factor 100. Over a window of A, T, delta.
    for amplitude, decay, delta in itertools.product((0.1, 0.125, 0.15), (0.15, 0.2, 0.3),
                                                     (25.5, 26.0, 26.5)):
        s = front(amplitude, decay, delta)
        u_top = float(s.surface_velocity)
        _, S0, gc = front_integral(s, amplitude, decay, 0.0)
        t_r = decay * math.log(gc * amplitude / S0)
        expected = bisect(lambda t, s=s, a=amplitude, T=decay, u=u_top:
                          front_integral(s, a, T, t)[0] - u, t_r, HORIZON)
        got = float(stopping_time(s, HORIZON))
        assert got == pytest.approx(expected, rel=1e-13), (amplitude, decay, delta)


def test_solve_reports_the_stop_only_within_its_run():
    s = front()
    t_stop = float(stopping_time(s, HORIZON))
    assert float(exact.solve(s, plan(t_stop + 0.1)).t_stop) == pytest.approx(t_stop, rel=1e-14)
    assert math.isinf(float(exact.solve(s, plan(t_stop - 0.1)).t_stop))


def test_solve_samples_the_exact_solution():
    s = front()
    p = plan(2.0, snapshots=(0.0, 0.1, 0.3, 1.0))
    sol = exact.solve(s, p)
    U, b, t_stop = fields(s, sol.snapshot_times, sol.Z)
    np.testing.assert_array_equal(np.asarray(sol.U), np.asarray(U))
    np.testing.assert_array_equal(np.asarray(sol.snapshot_b), np.asarray(b))
    assert float(sol.t_stop) == float(t_stop)
    # eroded at once: b_min = 0, and t_c the middle of the time on the bed (observables.
    # lowest_interface), from the first record there to the redeposition, found here on a grid
    # 200 times finer than the records; the ends are located from the records to within one
    # record spacing, so t_c to within one
    fine = np.linspace(0.0, 1.0, 100_001)
    b_fine = np.asarray(analytic.interface(s, jnp.asarray(fine)))
    back = fine[np.argmax((fine > p.dt) & (b_fine > 0.0))]
    assert float(sol.b_min) == 0.0
    assert float(sol.t_c) == pytest.approx(0.5 * (p.dt + back), abs=p.dt)
    assert float(sol.b[0]) == s.b0


def test_unsupported_sources_are_refused():
    two_fronts = front().source + FrontPassage(0.05, 1.0)
    with pytest.raises(ValueError, match="at most one curved term"):
        exact.solve(scene(two_fronts), plan(1.0))

    @pytree_dataclass
    class ChangingWalls(SideWalls):
        time_dependent = True

    with pytest.raises(ValueError, match="depth-dependent terms do not depend on time"):
        analytic.check_source(scene(Friction() + ChangingWalls(0.1, 0.2)))


# --- derivatives ------------------------------------------------------------------------------

@functools.cache
def derivatives(f, n_args):
    """jit(f), jit(jax.jacfwd(f)) and jit(jax.jacrev(f)) (the rows of jacrev are jax.grad of each
    output), compiled once per observable function, whatever window it is evaluated at."""
    argnums = tuple(range(n_args))
    return (jax.jit(f), jax.jit(jax.jacfwd(f, argnums=argnums)),
            jax.jit(jax.jacrev(f, argnums=argnums)))


def check_derivatives(f, p0):
    """Forward and reverse derivatives of f(*p) at p0 against central differences."""
    value, forward, reverse = derivatives(f, len(p0))
    for jacobian in (forward(*p0), reverse(*p0)):
        for k, ad in enumerate(jacobian):
            assert np.all(np.isfinite(np.asarray(ad)))
            assert_matches_central_differences(value, p0, k, ad, rel_step=FD_STEP, rtol=FD_RTOL)
    return np.asarray(value(*p0))


def front_observables(amplitude, decay, delta):
    """b at three times of the deposition phase, U at 15 mm at 0.05 s (eroding) and 0.5 s, and
    t_stop, for Friction + FrontPassage(amplitude, decay) at 22 deg."""
    s = scene(Friction() + FrontPassage(amplitude, decay)).replace(delta=delta)
    U = analytic.velocity(s, jnp.asarray([0.05, 0.5]), jnp.asarray([0.015, 0.015]))
    return jnp.concatenate([analytic.interface(s, jnp.asarray([0.6, 0.9, 1.2])), U,
                            analytic.stopping_time(s, HORIZON)[None]])


@pytest.mark.parametrize("window", [(0.1, 0.15, 25.5), (0.125, 0.2, 26.0), (0.15, 0.3, 26.5),
                                    (0.15, 0.15, 25.5), (0.1, 0.3, 26.5)])
def test_front_derivatives(window):
    # With respect to the front's amplitude and decay and the friction angle; b after every
    # refreeze of this window and before every stop.
    amplitude, decay, delta = window
    out = check_derivatives(front_observables, (amplitude, decay, math.radians(delta)))
    assert np.all(out[:3] > 0.005) and np.all(out[:3] < 0.02)  # in the deposition phase


def reverse_front_observables(amplitude, decay, delta):
    """U at 3, 8 and 18 mm at 1.2 s and b at 0.2 s, for theta = 27 deg > delta."""
    s = front(theta=27.0).replace(delta=delta, source=Friction() + FrontPassage(amplitude, decay))
    U = analytic.velocity(s, jnp.asarray([1.2, 1.2, 1.2]), jnp.asarray([0.003, 0.008, 0.018]))
    return jnp.concatenate([U, analytic.interface(s, jnp.asarray([0.2]))])


@pytest.mark.parametrize("window", [(-0.18, 0.25, 25.8), (-0.2, 0.3, 26.0), (-0.22, 0.35, 26.2)])
def test_running_maximum_derivatives(window):
    # theta = 27 > delta: A peaks where S crosses zero (t* ~ 0.5-0.8 s) and the layer then flows
    # for good, U = max(U0, M) - A: at 3 and 8 mm U0 < M, so U = M - A carries dM/dp, the
    # envelope derivative dA/dp(t*) (the root t* itself is not differentiated).
    amplitude, decay, delta = window
    s = front(amplitude, decay, delta, theta=27.0)
    assert float(analytic.interface(s, 1.2)) == 0.0  # eroded for good by then
    M = float(analytic.running_maximum(s, 1.2, 0.0))
    assert 0.0 < M and np.all(np.asarray(s.initial_velocity(jnp.asarray([0.003, 0.008]))) < M)
    check_derivatives(reverse_front_observables, (amplitude, decay, math.radians(delta)))


def series_observables(v):
    """b at 0.3, 0.5, 0.7 s, U at 3 and 15 mm at 0.5 s and t_stop, the third value of SERIES
    replaced by v."""
    values = SERIES["values"][:2] + (v,) + SERIES["values"][3:]
    s = scene(Tabulated(times=SERIES["times"], values=values))
    U = analytic.velocity(s, jnp.asarray([0.5, 0.5]), jnp.asarray([0.003, 0.015]))
    return jnp.concatenate([analytic.interface(s, jnp.asarray([0.3, 0.5, 0.7])), U,
                            analytic.stopping_time(s, HORIZON)[None]])


@pytest.mark.parametrize("value", [0.8, 0.9, 1.0])
def test_series_derivatives(value):
    # With respect to the third tabulated value (the second positive phase): b after the second
    # refreeze, U in the second plug phase (M2 - A at 3 mm: M2 is the envelope value) and t_stop.
    b = check_derivatives(series_observables, (value,))[:3]
    assert b[0] > 0.0 and b[1] == 0.0 and b[2] > 0.0  # deposition, erosion, deposition


def wall_observables(mu, a, v, t_front, t_series):
    """b on the erosion front and later of a series and of a front, each with side walls mu, and
    U at 10 mm in the series case."""
    values = SERIES["values"][:2] + (v,) + SERIES["values"][3:]
    series = scene(Tabulated(times=SERIES["times"], values=values) + SideWalls(mu, 0.2))
    walls = scene(Friction() + FrontPassage(a, 0.2) + SideWalls(mu, 0.2))
    U = analytic.velocity(series, jnp.reshape(t_series, (1,)), jnp.asarray([0.01]))
    return jnp.concatenate([analytic.interface(series, jnp.stack([t_series, 0.7])),
                            analytic.interface(walls, jnp.stack([t_front, 0.6])), U])


@pytest.mark.parametrize("window", [(0.08, 0.12, 0.085, 0.21), (0.1, 0.125, 0.09, 0.2),
                                    (0.12, 0.14, 0.115, 0.195)])
def test_side_wall_derivatives(window):
    # Depth-dependent S: b on the erosion front z2 while the bed refreezes from Z = 0 (eq. A5; for
    # the series the chord's supremum is at an interior stationary point), and on the deposition
    # front z1, with respect to the wall friction, the front's amplitude and a tabulated value
    # (implicit derivatives in Z). The times, passed as arguments so that every window shares one
    # compilation, lie inside each window's refreeze; their derivatives are checked as well.
    mu_w, amplitude, t_front, t_series = window
    b = check_derivatives(wall_observables, (mu_w, amplitude, 0.9, t_front, t_series))[:4]
    assert 0.0 < b[0] < 0.005 and 0.0 < b[2] < 0.005  # inside the old static layer: z2 fronts
