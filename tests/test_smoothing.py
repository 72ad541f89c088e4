"""jaxflow.smoothing.smoothed: values kept, derivatives the least-squares slope over a window."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxflow.smoothing import smoothed

jax.config.update("jax_enable_x64", True)


def wiggly(p):
    """A cubic in a with a wiggle of period 1e-3 (the grid's, in a model): the slope of its
    least-squares line over a window of many periods is the cubic's, to the window's bias."""
    a, b = p["a"], p["b"]
    return {"y": jnp.stack([a**3 + 1e-5 * jnp.sin(2e3 * jnp.pi * a), a * b]), "z": b**2}


P = {"a": jnp.asarray(0.7), "b": jnp.asarray(2.0)}


def lsq_slope(f, x, w, points):
    """The least-squares line's slope through f at points equally spaced over [x - w, x + w]."""
    s = np.linspace(-1.0, 1.0, points)
    return np.polyfit(w * s, [f(x + w * si) for si in s], 1)[0]


def test_values_are_kept_and_the_derivative_is_the_least_squares_slope():
    # Tolerance 1e-12 relative: the slope is the same linear combination of the same values,
    # summed in another order (float64).
    g = smoothed(wiggly, 0.05, 17)
    for leaf_g, leaf_f in zip(jax.tree_util.tree_leaves(g(P)),
                              jax.tree_util.tree_leaves(wiggly(P)), strict=True):
        np.testing.assert_array_equal(leaf_g, leaf_f)
    J = jax.jacfwd(g)(P)
    a, b = 0.7, 2.0
    expected_a = lsq_slope(lambda x: float(wiggly({"a": x, "b": b})["y"][0]), a, 0.05 * a, 17)
    assert float(J["y"]["a"][0]) == pytest.approx(expected_a, rel=1e-12)
    assert float(J["y"]["b"][1]) == pytest.approx(a, rel=1e-12)  # linear in b: exact
    assert float(J["z"]["b"]) == pytest.approx(2 * b, rel=1e-12)  # quadratic: symmetric, exact
    assert float(J["y"]["b"][0]) == 0.0


def test_forward_and_reverse_mode_and_jit_agree():
    # Tolerance 1e-13 relative: J v and v^T J of the same J (forward mode, reverse mode, jit).
    g = smoothed(wiggly, 0.05, 9)
    J = jax.jacfwd(g)(P)
    grad = jax.jit(jax.grad(lambda p: g(p)["y"][0] + 3.0 * g(p)["z"]))(P)
    for k in ("a", "b"):
        assert float(grad[k]) == pytest.approx(float(J["y"][k][0] + 3.0 * J["z"][k]), rel=1e-13)
    v = {"a": jnp.asarray(0.3), "b": jnp.asarray(-1.0)}
    _, tangent = jax.jvp(g, (P,), (v,))
    assert float(tangent["y"][0]) == pytest.approx(
        float(0.3 * J["y"]["a"][0] - J["y"]["b"][0]), rel=1e-13)


def test_the_window_averages_the_wiggle_that_autodiff_follows():
    # The wiggle adds 2e-2 pi cos(.) ~ 0.06 to the cubic's slope 3 a^2 = 1.47 (4%) under AD; over
    # +-35 periods the least-squares slope keeps the cubic's within its bias, f''' w^2 / 10 =
    # 0.6 w^2 for a continuum of points (w = 0.035: 5e-4 relative), plus the wiggle's share,
    # below 1e-3 relative: bound 3e-3.
    f = lambda a: wiggly({"a": a, "b": jnp.asarray(2.0)})["y"][0]  # noqa: E731
    exact = 3 * 0.7**2
    ad = float(jax.grad(f)(jnp.asarray(0.7)))
    sm = float(jax.grad(smoothed(f, 0.05, 41))(jnp.asarray(0.7)))
    assert abs(ad - exact) > 0.02 * exact
    assert abs(sm - exact) <= 3e-3 * exact


def test_absolute_half_widths():
    g = smoothed(wiggly, {"a": 0.01, "b": 0.5}, 5)
    J = jax.jacfwd(g)(P)
    expected = lsq_slope(lambda x: float(wiggly({"a": x, "b": 2.0})["y"][0]), 0.7, 0.01, 5)
    assert float(J["y"]["a"][0]) == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize(("kwargs", "message"), [
    (dict(points=2), "points = 2"), (dict(half_width=1.5), "half_width = 1.5"),
    (dict(half_width=0.0), "half_width = 0.0"),
    (dict(half_width={"a": -0.1, "b": 0.1}), "half_width = -0.1")])
def test_bad_settings_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message.replace(".", r"\.")):
        smoothed(wiggly, **kwargs)


def test_the_smoothed_lowest_interface_converges_where_autodiff_does_not():
    # t_c (the Solution's, from the momentum balance of every step) at 22 deg, nu = 5e-5, on
    # fixed-grid plans. Its smoothed derivative (+-5% of nu, 17 runs) against that at nz = 800:
    # docs/smoothed_derivatives.md measures 13.8, 3.2, 1.1% rms at nz = 100, 200, 400 (order 1.7)
    # over nu +-4%, where jax.grad's is 38, 28, 32% (order 0.1). Here at nu = 5e-5 alone: the
    # error must fall from nz = 100 to 200 to 400, and be below SMOOTHED_T_C = 10% at nz = 200
    # (the report's max over the window: 4.9%); jax.grad's must not (it is the grid's).
    import jaxflow as jf

    SMOOTHED_T_C = 0.10

    def derivatives(nz):
        plan = jf.plan(jf.Scene.from_degrees(22.0, 26.0, rheology=jf.ConstantViscosity(5.5e-5)),
                       nz=nz, t_end=0.15)

        def t_c(nu):
            return jf.simulate(jf.Scene.from_degrees(22.0, 26.0,
                                                     rheology=jf.ConstantViscosity(nu)),
                               plan=plan).t_c
        nu = jnp.asarray(5e-5)
        return float(jax.jit(jax.grad(smoothed(t_c)))(nu)), float(jax.jit(jax.grad(t_c))(nu))

    reference, _ = derivatives(800)
    smooth, ad = zip(*(derivatives(nz) for nz in (100, 200, 400)), strict=True)
    err = np.abs(np.asarray(smooth) / reference - 1.0)
    err_ad = np.abs(np.asarray(ad) / reference - 1.0)
    print(f"d t_c / d nu against nz = 800's smoothed {reference:.4g} s/(m^2/s): smoothed "
          f"{err.round(4)}, jax.grad {err_ad.round(4)} at nz = 100, 200, 400")
    assert err[0] > err[1] > err[2]
    assert err[1] <= SMOOTHED_T_C
    assert err_ad[2] > err[2]
