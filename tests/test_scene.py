"""Scenes: pytree behaviour and input validation messages."""

import math

import jax
import pytest

import jaxflow as jf


def test_grad_with_respect_to_a_scene_returns_a_scene():
    scene = jf.Scene.from_degrees(22.0, 26.0)
    g = jax.grad(lambda s: s.source_term)(scene)
    assert isinstance(g, jf.Scene)
    # dS/d delta = g cos(theta) / cos(delta)^2
    expected = 9.81 * math.cos(scene.theta) / math.cos(scene.delta) ** 2
    assert float(g.delta) == pytest.approx(expected)


def test_source_term_eq14_at_the_paper_values():
    # Section 4.2 quotes S of about 1.35 m/s^2 ... for theta = 19 deg gives 1.33; at 22 deg 0.76.
    assert float(jf.Scene.from_degrees(19.0, 26.0).source_term) == pytest.approx(1.330, abs=1e-3)
    assert float(jf.Scene.from_degrees(22.0, 26.0).source_term) == pytest.approx(0.761, abs=1e-3)


@pytest.mark.parametrize("kwargs, fragment", [
    (dict(h=-1.0), "h = -1 is out of range; valid range [1e-09, 1000] m"),
    (dict(h=0.0), "h = 0 is out of range"),
    (dict(b0=0.02), "b0 = 0.02 is out of range; valid range [0, 0.02) m"),
    (dict(b0=-0.001), "b0 = -0.001 is out of range"),
    (dict(h=float("nan")), "h = nan is not finite"),
    (dict(rheology=jf.ConstantViscosity(-1e-5)),
     "nu = -1e-05 is out of range; valid range [0, inf)"),
    (dict(profile=jf.LinearProfile(alpha1=0.0)), "alpha1 = 0 is out of range"),
    (dict(theta_deg=float("inf")), "theta = inf is not finite"),
])
def test_invalid_inputs_raise_one_line_value_errors(kwargs, fragment):
    theta = kwargs.pop("theta_deg", 22.0)
    scene = jf.Scene.from_degrees(theta, 26.0, **kwargs)
    with pytest.raises(ValueError) as info:
        jf.simulate(scene)
    message = str(info.value)
    assert fragment in message and "\n" not in message


@pytest.mark.parametrize("settings, fragment", [
    (dict(nz=3), "nz = 3 is out of range; valid range [4, 1000000]"),
    (dict(scheme="euler"), "scheme = 'euler' is not one of"),
    (dict(scheme="moving-interface", dt_max=-1.0), "dt_max = -1 is out of range"),
    (dict(scheme="analytic"), "scheme = 'analytic' needs an inviscid scene"),
    (dict(courant=1.5), "courant = 1.5 is out of range; valid range (0, 1]"),
    (dict(t_end=-1.0), "t_end = -1 is out of range"),
    (dict(snapshots=(0.1, 1e3)), "snapshot time = 1000 is out of range"),
    (dict(dtype="float16"), "dtype = 'float16' is not one of"),
])
def test_invalid_settings_raise_one_line_value_errors(settings, fragment):
    with pytest.raises(ValueError, match=None) as info:
        jf.simulate(jf.Scene.from_degrees(22.0, 26.0), **settings)
    assert fragment in str(info.value)


def test_projection_of_an_inviscid_scene_is_refused():
    with pytest.raises(ValueError, match="needs nu > 0"):
        jf.simulate(jf.Scene.from_degrees(22.0, 26.0, rheology=jf.Inviscid()), scheme="projection")


def test_zero_viscosity_runs_the_exact_solution():
    sol = jf.simulate(jf.Scene.from_degrees(22.0, 26.0, rheology=jf.ConstantViscosity(0.0)))
    assert sol.scheme == "analytic"


def test_planning_under_a_transformation_explains_what_to_do():
    scene = jf.Scene.from_degrees(22.0, 26.0)
    with pytest.raises(ValueError, match="build the plan first"):
        jax.grad(lambda nu: jf.simulate(
            scene.replace(rheology=jf.ConstantViscosity(nu))).b[-1])(5e-5)


def test_theta_above_delta_has_no_static_layer():
    # Eq. (11): for theta > delta (S < 0) the whole layer flows, b = 0 for t > 0, and it never
    # stops; the moving-interface scheme, which tracks a static layer, refuses such a scene.
    for rheology in (jf.Inviscid(), jf.ConstantViscosity(5e-5), jf.MuI(mu2=0.6)):
        sol = jf.simulate(jf.Scene.from_degrees(27.0, 26.0, rheology=rheology), nz=20, t_end=0.2)
        assert float(sol.b[0]) == 0.005 and float(abs(sol.b[1:]).max()) == 0.0
        assert float(sol.b_min) == 0.0 and float(sol.t_c) > 0.0
        assert float(sol.t_stop) == float("inf")
    with pytest.raises(ValueError, match="needs theta < delta"):
        jf.simulate(jf.Scene.from_degrees(27.0, 26.0), scheme="moving-interface")


def test_a_plan_for_another_kind_of_scene_is_refused():
    viscous = jf.Scene.from_degrees(22.0, 26.0)
    inviscid = viscous.replace(rheology=jf.Inviscid())
    with pytest.raises(ValueError, match="made for an inviscid scene"):
        jf.simulate(viscous, plan=jf.plan(inviscid))
    with pytest.raises(ValueError, match="supports rheology 'constant' only"):
        jf.simulate(viscous.replace(rheology=jf.MuI()),
                    plan=jf.plan(viscous, scheme="moving-interface", nz=20))


def test_overflowing_profile_and_runaway_step_counts_are_refused():
    with pytest.raises(ValueError, match="initial profile overflows"):
        jf.simulate(jf.Scene.from_degrees(22.0, 26.0, h=6.0, profile=jf.ExponentialProfile()))
    with pytest.raises(ValueError, match="CFL condition, eq. 30"):
        jf.simulate(jf.Scene.from_degrees(22.0, 26.0, rheology=jf.ConstantViscosity(1e3)))


def test_mu2_given_as_an_angle_is_refused_with_a_hint():
    # issue 14, item 4: MuI takes a coefficient, the command line and campaigns an angle in
    # degrees; a coefficient above 1.5 (tan 56 deg) is taken for an angle and refused.
    with pytest.raises(ValueError, match=r"mu2 = 28 is out of range.*MuI.from_degrees\(28\)"):
        jf.simulate(jf.Scene.from_degrees(22.0, 26.0, rheology=jf.MuI(mu2=28.0)), nz=20)
    assert jf.MuI.from_degrees(28.0).mu2 == pytest.approx(0.5317094316614788, rel=1e-15)
