"""The paper's numerical results (sections 4.3-4.4), reproduced."""

import numpy as np
import pytest

import jaxflow as jf

ALPHA1 = 70.0


@pytest.mark.parametrize("theta, penetration, t_c", [(24.0, 8e-4, 5e-2), (19.0, 2e-4, 4e-3)])
def test_section_4_4_penetration_for_nu_1e5(theta, penetration, t_c):
    # Section 4.4 prints one significant figure, so each value must lie within half a unit of it
    # (e.g. 8e-4 -> [7.5e-4, 8.5e-4]). nz = 800 resolves the 2e-4 m dip at 19 deg with 8 cells
    # (nz = 200 gives t_c = 3.6e-3 there, 15% short of the converged 4.25e-3).
    sol = jf.simulate(jf.Scene.from_degrees(theta, 26.0, rheology=jf.ConstantViscosity(1e-5)),
                      nz=800)
    depth = 0.005 - float(sol.b_min)
    print(f"theta {theta}: b0 - b_min = {depth:.3e} m, t_c = {float(sol.t_c):.3e} s")
    def half_unit(x):
        return 0.5 * 10 ** np.floor(np.log10(x))

    assert abs(depth - penetration) <= half_unit(penetration)
    assert abs(float(sol.t_c) - t_c) <= half_unit(t_c)


def deep_layer(theta, nu, thickness=80.0, per_l=40, t_end=30.0):
    """A layer (h - b0) = thickness * l deep, l = nu alpha1 / S (eq. 34), so that (35) holds."""
    scene = jf.Scene.from_degrees(theta, 26.0, rheology=jf.ConstantViscosity(nu))
    S = float(scene.source_term)
    ell = nu * ALPHA1 / S
    tau = ell * ell / nu
    scene = scene.replace(b0=2 * ell, h=(2 + thickness) * ell)
    sol = jf.simulate(scene, plan=jf.plan(scene, nz=int((2 + thickness) * per_l),
                                          t_end=t_end * tau))
    return sol, S, ell, tau


@pytest.mark.parametrize("theta, nu", [(19.0, 1e-4), (24.0, 1e-5)])
def test_scale_laws_36(theta, nu, record_property):
    # Eq. (36): t_c = 0.15 nu a1^2/S^2, b0 - b_min = 0.43 nu a1/S, b'_inf = 0.95 S/a1. The
    # dimensionless problem of section 4.3 has no parameter left under (35), so every (theta, nu)
    # must give the same constants. The paper prints two figures; we allow one unit of the last
    # figure (0.01), which covers rounding and truncation. Measured (l/dZ = 40, converged to
    # 3e-4): 0.155 and 0.429. The layer is 80 l deep so that the free surface does not yet act on
    # the interface over the window [10, 30] tau where b'_inf is measured.
    #
    # b'_inf: in a deep layer the interface settles to the speed of a travelling wave
    # U = f(Z - c t), f'' + c f' = 1, f(0) = f'(0) = 0, f' -> 1 (the far field keeps the initial
    # shear): c = 1 exactly, i.e. b'_inf = S/a1. We measure 1.000 and assert it to 0.005. The
    # paper's 0.95 is what a layer of the paper's depth gives at intermediate times (0.94-0.98 at
    # 24 deg, nu = 1e-5, over 0.2-0.5 t_stop), before the asymptotic regime is reached.
    sol, S, ell, tau = deep_layer(theta, nu)
    t, b = np.asarray(sol.t), np.asarray(sol.b)
    c_t = float(sol.t_c) / tau
    c_b = (2 * ell - float(sol.b_min)) / ell
    window = (t > 10 * tau) & (t < 30 * tau)
    c_v = np.polyfit(t[window], b[window], 1)[0] * ALPHA1 / S
    record_property("scale_constants", (c_t, c_b, c_v))
    print(f"theta {theta}, nu {nu}: t_c {c_t:.4f}, penetration {c_b:.4f}, b'_inf {c_v:.4f}")
    assert abs(c_t - 0.15) <= 0.01
    assert abs(c_b - 0.43) <= 0.01
    assert abs(c_v - 1.0) <= 0.005


def test_homogeneity_of_section_4_3():
    # Multiplying (U, S) by a constant leaves b unchanged: scale the initial shear and g (S is
    # proportional to g) by c. The discrete scheme is linear in (U, S) before the projection,
    # which commutes with positive scaling, and C0 = S/nu scales with U: b must agree to
    # round-off (1e-15 m, a few ulp of 0.02 m, accumulated over the run).
    c = 3.7
    base = jf.Scene.from_degrees(22.0, 26.0)
    scaled = base.replace(profile=jf.LinearProfile(ALPHA1 * c), g=base.g * c)
    p = jf.plan(base, nz=100)
    b1 = np.asarray(jf.simulate(base, plan=p).b)
    b2 = np.asarray(jf.simulate(scaled, plan=p).b)
    np.testing.assert_allclose(b2, b1, rtol=0, atol=1e-14)
    mi1 = jf.simulate(base, scheme="moving-interface", nz=100)
    mi2 = jf.simulate(scaled, scheme="moving-interface", nz=100)
    np.testing.assert_allclose(np.asarray(mi2.b), np.asarray(mi1.b), rtol=0, atol=1e-14)


def test_figure_13_stopping_time_reduction(record_property):
    # t_stop(nu=0) - t_stop(nu) against nu: the paper reads "close to nu^(1/4)" off Figure 13.
    # We fit the exponent over nu in [1e-5, 1e-3] at 22 deg and report it; asserted: viscosity
    # always shortens the run, and the exponent is within 0.1 of 1/4 (read off a log-log figure,
    # "close to" cannot mean better than that). Measured: 0.256.
    nus = np.array([1e-5, 3e-5, 1e-4, 3e-4, 1e-3])
    scene = jf.Scene.from_degrees(22.0, 26.0, rheology=jf.Inviscid())
    t0 = float(jf.analytic.stopping_time(scene))
    gaps = []
    for nu in nus:
        sol = jf.simulate(scene.replace(rheology=jf.ConstantViscosity(float(nu))), nz=100)
        gaps.append(t0 - float(sol.t_stop))
    exponent = np.polyfit(np.log(nus), np.log(gaps), 1)[0]
    record_property("figure13_exponent", exponent)
    print(f"t_stop(0) - t_stop(nu) ~ nu^{exponent:.3f} for nu in [1e-5, 1e-3]")
    assert all(g > 0 for g in gaps)
    assert abs(exponent - 0.25) <= 0.1
