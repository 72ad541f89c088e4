"""The mu(I) rheology (section 4.5) in the conservative projection scheme (eqs. 43-45)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_matches_central_differences, fitted_order, rms_on

import jaxflow as jf


def mu_i_scene(theta=22.0, **kwargs):
    return jf.Scene.from_degrees(theta, 26.0, rheology=jf.MuI(), **kwargs)


def bagnold_c(theta, rheology, delta=26.0, g=9.81):
    """Eq. (46): c = (2/3) (I0/d) (tan(theta) - mu_s)/(mu2 - tan(theta)) sqrt(phi g cos(theta))."""
    t, mu_s = math.tan(math.radians(theta)), math.tan(math.radians(delta))
    return (2.0 / 3.0 * rheology.I0 / rheology.d * (t - mu_s) / (rheology.mu2 - t)
            * math.sqrt(rheology.phi * g * math.cos(math.radians(theta))))


def test_steady_bagnold_profile_eq46(record_property):
    # mu_s < tan(27 deg) < mu2: U = c (h^1.5 - (h - Z)^1.5) with no static layer is a steady
    # solution of (3), (41). The discrete drift over 0.5 s must shrink with nz; dU/dZ ~ sqrt(h - Z)
    # at the free surface limits the order below 2. Window [1.0, 2.0]; measured about 1.3 (drift
    # 1.8e-5 m/s at nz = 200, 1e-5 of the surface velocity).
    theta, rheology = 27.0, jf.MuI()
    scene = jf.Scene.from_degrees(theta, 26.0, b0=0.0, rheology=rheology,
                                  profile=jf.BagnoldProfile(alpha3=bagnold_c(theta, rheology)))
    nzs, drifts = (25, 50, 100, 200), []
    for nz in nzs:
        sol = jf.simulate(scene, nz=nz, t_end=0.5, snapshots=(0.5,))
        drifts.append(float(np.abs(np.asarray(sol.U[0])
                                   - np.asarray(scene.initial_velocity(sol.Z))).max()))
        assert float(np.max(np.asarray(sol.b))) == 0.0  # theta > delta: no static layer (eq. 11)
        assert not math.isfinite(float(sol.t_stop))
    order = fitted_order(nzs, drifts)
    record_property("bagnold_drift_order", order)
    print(f"steady Bagnold drift {drifts}, order {order:.2f}")
    assert 1.0 <= order <= 2.0
    assert drifts[-1] < 1e-4 * float(scene.surface_velocity)


@pytest.mark.parametrize("theta", [19.0, 22.0, 24.0])
def test_grid_convergence(theta, record_property):
    # Successive doublings nz = 50 ... 400; the window [1.0, 2.5] asks for at least first order
    # (the scheme is second order where the solution is smooth; the interface and the sqrt(h - Z)
    # surface layer are not). Measured: see the printed orders.
    scene = mu_i_scene(theta)
    sols = {n: jf.simulate(scene, nz=n) for n in (50, 100, 200, 400)}
    ns = sorted(sols)
    t_max = 0.9 * float(sols[400].t_stop)
    db = [rms_on(sols[2 * n].t, sols[2 * n].b, sols[n].t, sols[n].b, t_max) for n in ns[:-1]]
    dts = [abs(float(sols[n].t_stop) - float(sols[2 * n].t_stop)) for n in ns[:-1]]
    ob, ot = fitted_order(ns[:-1], db), fitted_order(ns[:-1], dts)
    record_property("orders", (ob, ot))
    print(f"mu(I) theta {theta}: orders b {ob:.2f}, t_stop {ot:.2f}; rms steps {db}")
    assert 1.0 <= ob <= 2.5
    assert 1.0 <= ot <= 2.5
    assert db[-1] < 1e-4  # nz = 200 and 400 agree to a cell of the nz = 200 grid


def test_viscosity_near_b0_is_of_order_5e5():
    # Section 4.5: mu2 = tan 28 deg gives nu(Z = b0) of about 5e-5 m^2/s. Eq. (39) at depth
    # h - b0: the zero-shear limit is 5.2e-5; with the initial shear 70 1/s it is 3.2e-5.
    # "Of the order": assert both within a factor 2.
    scene = mu_i_scene(22.0)
    r = scene.rheology
    depth = scene.h - scene.b0
    nu0 = float(r.zero_shear_viscosity(depth, scene))
    nu_sheared = float(r.flux(jnp.asarray(70.0), depth, scene)) / 70.0
    print(f"nu(Z = b0): zero shear {nu0:.3e}, at 70 1/s {nu_sheared:.3e} m^2/s")
    assert 2.5e-5 < nu_sheared < nu0 < 1e-4


def test_flux_and_its_derivatives_are_finite_at_the_singular_points():
    # p = 0 (free surface), zero shear (static layer, I = 0), and both at once.
    scene = mu_i_scene(22.0)
    r = scene.rheology

    def flux(shear, depth, mu2, theta):
        s = scene.replace(theta=theta, rheology=r.__class__(mu2=mu2))
        return s.rheology.flux(shear, depth, s)

    for shear, depth in [(50.0, 0.0), (0.0, 0.01), (0.0, 0.0), (1e-300, 1e-300)]:
        args = (jnp.asarray(shear), jnp.asarray(depth), jnp.asarray(r.mu2),
                jnp.asarray(scene.theta))
        value = flux(*args)
        grads = jax.grad(flux, argnums=(0, 1, 2, 3))(*args)
        jac = jax.jacfwd(flux, argnums=(0, 1, 2, 3))(*args)
        assert np.isfinite(float(value))
        assert all(np.isfinite(float(g)) for g in grads)
        assert all(np.isfinite(float(g)) for g in jac)
    # at zero shear the slope dPhi/d(dU/dZ) is the finite limit nu0 of eq. (39)
    slope = jax.grad(flux)(jnp.asarray(0.0), jnp.asarray(0.01), r.mu2, scene.theta)
    assert float(slope) == pytest.approx(float(r.zero_shear_viscosity(0.01, scene)), rel=1e-12)
    assert float(flux(jnp.asarray(50.0), jnp.asarray(0.0), r.mu2, scene.theta)) == 0.0


def test_mu2_must_exceed_mu_s():
    with pytest.raises(ValueError, match="mu2"):
        jf.simulate(jf.Scene.from_degrees(22.0, 26.0, rheology=jf.MuI(mu2=0.4)))


@pytest.fixture(scope="module")
def mu_i_observables():
    base = mu_i_scene(22.0)
    plan = jf.plan(base, nz=50, snapshots=(0.3,))

    @jax.jit
    def scalars(delta, mu2, theta):
        s = base.replace(delta=delta, theta=theta, rheology=jf.MuI(mu2=mu2))
        sol = jf.simulate(s, plan=plan)
        return jnp.stack([jnp.mean(sol.b), sol.t_stop, sol.b_min, jnp.mean(sol.U[0])])

    return scalars, (float(base.delta), base.rheology.mu2, float(base.theta))


def test_gradients_match_central_differences_and_modes_agree(mu_i_observables):
    # Same reasoning and tolerances as the constant-viscosity test: relative FD step 1e-6 inside
    # one smooth piece of the discrete map, rtol 1e-4; forward and reverse mode to 1e-10.
    scalars, x0 = mu_i_observables
    rev = jax.jacrev(scalars, argnums=(0, 1, 2))(*x0)
    fwd = jax.jacfwd(scalars, argnums=(0, 1, 2))(*x0)
    for i in range(3):
        r, f = np.asarray(rev[i]), np.asarray(fwd[i])
        assert np.all(np.isfinite(r))
        np.testing.assert_allclose(f, r, rtol=1e-10, atol=1e-14 * np.abs(r).max())
        assert_matches_central_differences(scalars, x0, i, r)


def test_mu_i_between_constant_viscosity_and_inviscid_at_the_surface():
    # Section 4.5: nu vanishes at the free surface, so the mu(I) run stops later than the
    # constant-viscosity one (nu = 5e-5 everywhere), and earlier than the inviscid one (maximum
    # principle).
    stops = {}
    for name, rheology in (("mu-i", jf.MuI()), ("constant", jf.ConstantViscosity(5e-5)),
                           ("inviscid", jf.Inviscid())):
        stops[name] = float(jf.simulate(jf.Scene.from_degrees(22.0, 26.0, rheology=rheology),
                                        nz=100).t_stop)
    assert stops["constant"] < stops["mu-i"] < stops["inviscid"]
