"""The moving-interface scheme (section 4.1) with a source S(t, Z) > 0 other than eq. (14):
time-dependent (a front passage behind which S relaxes, a tabulated series) and depth-dependent
(side walls); and the scenes it refuses.

No independent scheme for these sources is available to compare with, so the tests use what
holds whatever the solution: the constant-S limit, the similarity of section 4.3, comparison
(a larger S everywhere stops the layer sooner), monotonicity of b (Figure 9) and first-order
convergence in nY.
"""

import jax
import numpy as np
import pytest
from helpers import fitted_order

import jaxflow as jf
from jaxflow.schemes import moving_interface
from jaxflow.sources import Friction, FrontPassage, SideWalls, Tabulated

NU = 5e-5  # m^2/s, the paper's viscosity

#: dh/dX = +0.05 behind the front: S = S0 + 0.05 g cos(theta) exp(-t / 0.2 s), from 1.22 to
#: 0.76 m/s^2 at 22 deg: time-dependent and positive throughout.
RELAXING = Friction() + FrontPassage(amplitude=-0.05, decay=0.2)
#: walls 0.2 m apart with mu_w = 0.5: S = S0 + 45.5 s^-2 (h - Z), from 1.67 m/s^2 at the bed to
#: S0 = 0.76 m/s^2 at the free surface (dS/dZ < 0, as the scheme's construction (Figure 8) needs).
WALLS = Friction() + SideWalls(mu_w=0.5, width=0.2)


def scene(source=None, **kwargs):
    base = jf.Scene.from_degrees(22.0, 26.0, rheology=jf.ConstantViscosity(NU), **kwargs)
    return base if source is None else base.replace(source=source)


@pytest.fixture(scope="module")
def plan():
    """One plan for every comparison (nY = 100): the Friction scene's run length, enough for any
    S >= S0, which stops sooner."""
    return jf.plan(scene(), scheme="moving-interface", nz=100)


def constant(S):
    return Tabulated(times=(0.0,), values=(S,))


def test_a_tabulated_source_constant_in_time_is_friction(plan):
    # The constant-S limit: the same S0 given as a (time-dependent) tabulated series goes
    # through jnp.interp and the time-dependent path of the scheme; b (and t) must agree to
    # round-off: a last-bit difference in S on each of the 8000 steps would move b by about
    # 1e-15 m in all; 1e-14 m (and s) is ten times that, as in tests/test_paper.py. Measured:
    # identical.
    S0 = float(scene().source_term)
    ref = jf.simulate(scene(), plan=plan)
    tab = jf.simulate(scene(Tabulated(times=(0.0, 0.5, 1.0), values=(S0, S0, S0))), plan=plan)
    assert tab.b.shape == ref.b.shape
    np.testing.assert_allclose(np.asarray(tab.b), np.asarray(ref.b), rtol=0, atol=1e-14)
    np.testing.assert_allclose(np.asarray(tab.t), np.asarray(ref.t), rtol=0, atol=1e-14)


def test_the_similarity_of_section_4_3_holds_for_a_time_dependent_source():
    # (U, S) -> c (U, S) leaves b unchanged, also for S(t): scale the tabulated values and the
    # initial shear by c (g and the angles unchanged, so eq. (14)'s constant is not scaled: the
    # scheme must use the scene's source everywhere, in the steps and in its step bounds). The
    # scheme is linear in (U, S) and every step bound is a ratio of the two: b must agree to
    # round-off, 1e-14 m (as above and in tests/test_paper.py). Measured: 5.3e-16 m.
    c = 3.7
    times, values = (0.0, 0.1, 0.3, 0.6, 1.0), (1.2, 1.0, 0.7, 0.9, 0.8)
    base = scene(Tabulated(times=times, values=values))
    scaled = scene(Tabulated(times=times, values=tuple(c * v for v in values)),
                   profile=jf.LinearProfile(70.0 * c))
    p = jf.plan(base, scheme="moving-interface", nz=100, t_end=1.5)
    b1, b2 = jf.simulate(base, plan=p), jf.simulate(scaled, plan=p)
    assert np.isfinite(float(b1.t_stop)) and b2.b.shape == b1.b.shape
    np.testing.assert_allclose(np.asarray(b2.b), np.asarray(b1.b), rtol=0, atol=1e-14)


def test_a_source_that_relaxes_in_time_acts_when_it_should(plan):
    # Comparison: S0 <= S(t) <= S(0) for the relaxing front, so its t_stop lies between those
    # of the constant sources S(0) and S0, and strictly: an S frozen at t = 0 would give the
    # lower end, an S ignoring the front the upper. Margins: 10 ms, 30 times the t_stop error
    # at nY = 100 (3e-4 s against nY = 800, test below); measured gaps 0.155 s and 0.085 s.
    relaxing = scene(RELAXING)
    S_start = float(relaxing.source_at(0.0, 0.0))
    t_front = float(jf.simulate(relaxing, plan=plan).t_stop)
    t_start = float(jf.simulate(scene(constant(S_start)), plan=plan).t_stop)
    t_later = float(jf.simulate(scene(), plan=plan).t_stop)
    assert t_start + 0.01 < t_front < t_later - 0.01


def test_side_walls_act_at_every_depth(plan):
    # Comparison again, in Z: S0 <= S(Z) <= S(0) (walls add most at the bed), so t_stop lies
    # strictly between those of the two constant sources (margins as above; measured gaps
    # 0.25 s and 0.11 s). The run is finite, and b falls strictly until t_c then rises strictly
    # until the stop (Figure 9; dS/dZ <= 0 keeps U increasing in Z, section 2.2).
    walls = scene(WALLS)
    sol = jf.simulate(walls, plan=plan)
    t, b = np.asarray(sol.t), np.asarray(sol.b)
    assert np.all(np.isfinite(t)) and np.all(np.isfinite(b)) and np.isfinite(float(sol.t_stop))
    t_bed = float(jf.simulate(scene(constant(float(walls.source_at(0.0, 0.0)))),
                              plan=plan).t_stop)
    t_top = float(jf.simulate(scene(), plan=plan).t_stop)
    assert t_bed + 0.01 < float(sol.t_stop) < t_top - 0.01
    i = int(np.argmin(b))
    assert 0 < i < b.size - 1
    assert np.all(np.diff(b[: i + 1]) < 0.0) and np.all(np.diff(b[i:]) > 0.0)
    assert float(sol.courant) <= 1.0


@pytest.mark.parametrize("name, source", [("relaxing front", RELAXING), ("side walls", WALLS)])
def test_grid_convergence_of_t_stop_is_first_order(name, source, record_property):
    # As tests/test_moving_interface.py for eq. (14): condition (24b) imposed at Y = dY/2 is
    # first order, so the fitted order of t_stop(nY) - t_stop(2 nY) must be about 1. Window
    # [0.7, 1.4]: second order would mean the test measures something else, below 0.7 the
    # scheme would be losing consistency. nY = 50..800 at dt_max = 2e-5 s, whose time error
    # (about 2e-5 s) is nearly the same at every nY and cancels in the differences. Measured:
    # 1.16 (front), 1.19 (walls); pairwise 1.25, 1.15, 1.10 (front): towards 1.
    src_scene = scene(source)
    ns = (50, 100, 200, 400, 800)
    t_stop = {n: float(jf.simulate(src_scene, scheme="moving-interface", nz=n,
                                   dt_max=2e-5).t_stop) for n in ns}
    diffs = [abs(t_stop[n] - t_stop[2 * n]) for n in ns[:-1]]
    order = fitted_order(ns[:-1], diffs)
    record_property(f"order_t_stop_{name.replace(' ', '_')}", order)
    print(f"moving interface, {name}: t_stop {t_stop}, fitted order in dY {order:.2f}")
    assert 0.7 <= order <= 1.4


def test_a_large_dt_max_follows_the_source_s_own_time_scale():
    # For a time-dependent S the steps also obey dt <= dY tau_S, tau_S = min S / |dS/dt| over
    # the run (module doc): here S = S0 + a exp(-t/T), tau_S = T (1 + S0/a) = 0.535 s at t = 0,
    # 2.7e-3 s per step at nY = 200, below the interface-crossing bound (3.9e-3 s at the start).
    # Tolerances: the scheme estimates dS/dt by secants of its check grid (spacing t_end/2048,
    # relative error about spacing / 2T = 0.2%), hence 1% on the bound (measured 0.04% above
    # it). t_stop within K = 1 times the bound of the dt_max = 1e-4 run (the first-order
    # constant, tests/test_moving_interface.py); measured 7.7e-4 s.
    relaxing = scene(RELAXING)
    sol = jf.simulate(relaxing, scheme="moving-interface", nz=200, dt_max=10.0)
    ref = jf.simulate(relaxing, scheme="moving-interface", nz=200, dt_max=1e-4)
    S0 = float(relaxing.source_term)
    a = float(relaxing.source_at(0.0, 0.0)) - S0
    dt_bound = 0.2 * (1.0 + S0 / a) / 200
    steps = np.diff(np.asarray(sol.t))
    assert steps.max() <= 1.01 * dt_bound
    assert abs(float(sol.t_stop) - float(ref.t_stop)) <= 1.0 * dt_bound
    assert float(sol.courant) <= 1.0


def bad_scene(kind):
    return {
        # dh/dX = -0.2 at the front: S(0) = S0 - 0.2 g cos(theta) < 0 (section 5's erosion)
        "front": scene(Friction() + FrontPassage(amplitude=0.2, decay=0.2)),
        # S < 0 only within 2e-5 s of t = 0.3 s, between two points of the uniform check grid:
        # found because the series' own times are on it
        "dip": scene(Tabulated(times=(0.0, 0.3, 0.30001, 0.30002, 2.0),
                               values=(0.8, 0.8, -0.5, 0.8, 0.8))),
        # S > 0 during the run, < 0 after t_end = 1 s (held from 2 s on)
        "later": scene(Tabulated(times=(0.0, 2.0), values=(0.8, -0.4))),
        # theta > delta: S < 0 at the free surface, where the walls add nothing
        "steep": jf.Scene.from_degrees(27.0, 26.0, rheology=jf.ConstantViscosity(NU),
                                       source=WALLS),
        "mu(I)": scene().replace(rheology=jf.MuI()),
        "inviscid": scene().replace(rheology=jf.ConstantViscosity(0.0)),
    }[kind]


@pytest.mark.parametrize("kind, message", [
    ("front", "moving-interface scheme: S = -1.058 m/s^2 at t = 0 s, Z = 0 m; "),
    ("dip", "moving-interface scheme: S = -0.5 m/s^2 at t = 0.3 s, Z = 0 m; "),
    ("later", "moving-interface scheme: S may fall to -0.4 m/s^2 after t_end = 1 s "),
    ("steep", "moving-interface scheme: S = -0.1905 m/s^2 at t = 0 s, Z = 0.02 m; "),
    ("mu(I)", "moving-interface scheme: rheology 'mu-i' is not supported"),
    ("inviscid", "moving-interface scheme: nu = 0 m^2/s is out of range"),
])
def test_scenes_it_cannot_represent_are_refused_before_running(kind, message):
    # Called directly with a plan made for a valid scene (the planner has its own checks); the
    # error is one line that names the quantity, its value and where.
    p = jf.plan(scene(), scheme="moving-interface", nz=20, t_end=1.0)
    with pytest.raises(ValueError) as info:
        moving_interface.solve(bad_scene(kind), p)
    text = str(info.value)
    assert text.startswith(message) and "\n" not in text


def test_refusals_reach_simulate_with_a_plan():
    p = jf.plan(scene(), scheme="moving-interface", nz=20, t_end=1.0)
    with pytest.raises(ValueError, match=r"S = -0\.5 m/s\^2 at t = 0\.3 s"):
        jf.simulate(bad_scene("dip"), plan=p)
    with pytest.raises(ValueError, match="rheology 'constant' only"):  # the planner's check
        jf.simulate(bad_scene("mu(I)"), plan=p)


def test_traced_inputs_are_refused():
    # The scheme is a numpy-returning while_loop: under jit it must say so, not fail inside JAX.
    p = jf.plan(scene(), scheme="moving-interface", nz=20, t_end=0.1)
    run = jax.jit(lambda nu: moving_interface.solve(
        scene().replace(rheology=jf.ConstantViscosity(nu)), p).t_stop)
    with pytest.raises(ValueError, match="holds traced values"):
        run(NU)
