"""Analytic tests of the inviscid solution (section 3): Table 1, eq. (16), eq. (17), derivatives."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflow as jf

PROFILES = [jf.LinearProfile(), jf.ExponentialProfile(), jf.BagnoldProfile()]


@pytest.mark.parametrize("theta, expected", [(19.0, 0.79), (22.0, 1.4), (24.0, 2.8)])
def test_table1_inviscid_stopping_times(theta, expected):
    # Table 1 prints t_stop = U0(h)/S to two significant figures, so the exact value must lie
    # within half a unit of the last printed digit.
    half_unit = 0.5 * 10 ** (math.floor(math.log10(expected)) - 1)
    scene = jf.Scene.from_degrees(theta, 26.0, rheology=jf.Inviscid())
    sol = jf.simulate(scene)
    assert sol.scheme == "analytic"
    assert abs(float(sol.t_stop) - expected) <= half_unit
    assert float(sol.t_stop) == pytest.approx(float(jf.analytic.stopping_time(scene)), rel=1e-15)


@pytest.mark.parametrize("profile", PROFILES, ids=lambda p: p.name)
@pytest.mark.parametrize("theta", [19.0, 22.0, 24.0])
def test_closed_form_interface_solves_eq16(profile, theta):
    scene = jf.Scene.from_degrees(theta, 26.0, profile=profile, rheology=jf.Inviscid())
    S = float(scene.source_term)
    t_stop = float(jf.analytic.stopping_time(scene))
    t = np.linspace(0.0, t_stop, 201)
    b = np.asarray(jf.analytic.interface(scene, t))
    # U0(b(t)) = S t to float64 round-off of exp/log/pow on O(1) numbers (~1e-15 relative); 1e-12
    # absolute in m/s leaves three orders of margin.
    np.testing.assert_allclose(np.asarray(scene.initial_velocity(b)), S * t, rtol=0, atol=1e-12)
    assert b[0] == pytest.approx(scene.b0, abs=1e-15)
    assert b[-1] == pytest.approx(scene.h, abs=1e-12)
    assert np.all(np.diff(b) > 0), "with nu = 0 the interface only rises (eq. 9)"


@pytest.mark.parametrize("profile", PROFILES, ids=lambda p: p.name)
def test_velocity_vanishes_exactly_below_the_interface(profile):
    scene = jf.Scene.from_degrees(22.0, 26.0, profile=profile, rheology=jf.Inviscid())
    Z = jnp.linspace(0.0, scene.h, 2001)
    for t in (0.1, 0.5, 1.0):
        b = float(jf.analytic.interface(scene, t))
        U = np.asarray(jf.analytic.velocity(scene, t, Z))
        assert np.all(U[np.asarray(Z) < b - 1e-12] == 0.0)
        assert np.all(U[np.asarray(Z) > b + 1e-12] > 0.0)
        # eq. (15): the shape is the initial one shifted down by S t
        above = np.asarray(Z) > b
        np.testing.assert_allclose(U[above], np.asarray(scene.initial_velocity(Z))[above]
                                   - float(scene.source_term) * t, rtol=1e-13, atol=1e-15)


def test_surface_velocities_are_about_one_metre_per_second():
    # Section 3.2: "In each case" U0(h) is about 1 m/s; the paper's defaults give 1.05, 1.15, 1.00.
    for profile in PROFILES:
        scene = jf.Scene.from_degrees(22.0, 26.0, profile=profile)
        assert 0.95 < float(scene.surface_velocity) < 1.2


def test_stopping_time_derivative_matches_hand_derivative():
    # d t_stop / d delta = -U0(h) / S^2 * dS/d delta, dS/d delta = g cos(theta) / cos(delta)^2.
    scene = jf.Scene.from_degrees(22.0, 26.0, rheology=jf.Inviscid())
    S = float(scene.source_term)
    dS = scene.g * math.cos(scene.theta) / math.cos(scene.delta) ** 2
    expected = -float(scene.surface_velocity) / S**2 * dS
    got = jax.grad(lambda d: jf.analytic.stopping_time(scene.replace(delta=d)))(scene.delta)
    assert float(got) == pytest.approx(expected, rel=1e-13)


def test_exact_solution_gradient_is_finite_at_the_stop():
    # b(t) reaches h at t_stop; the Bagnold inverse has a 2/3 power there.
    scene = jf.Scene.from_degrees(22.0, 26.0, profile=jf.BagnoldProfile(), rheology=jf.Inviscid())
    t_stop = float(jf.analytic.stopping_time(scene))
    g = jax.grad(lambda d: jnp.sum(jf.analytic.interface(scene.replace(delta=d),
                                                         jnp.linspace(0, 1.2 * t_stop, 50))))
    assert np.isfinite(float(g(scene.delta)))


@pytest.mark.parametrize("profile", PROFILES, ids=lambda p: p.name)
def test_interface_shear_is_the_derivative_of_the_profile_above_b0(profile):
    scene = jf.Scene.from_degrees(22.0, 26.0, profile=profile)
    slope = jax.grad(lambda z: scene.initial_velocity(z))(scene.b0 + 1e-9)
    expected = float(profile.interface_shear(scene.b0, scene.h))
    assert float(slope) == pytest.approx(expected, rel=1e-6)  # 1e-9 m above b0: O(1e-7) change
