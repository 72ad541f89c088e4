"""The interface reconstructions (eqs. 31, 32) and the minimum / crossing locators."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxflow import observables

H, NZ = 0.02, 200
DZ = H / NZ
C0 = 2.7e4  # S/nu at the paper's parameters (section 4.2), 1/(m s)
Z = np.asarray(observables.cell_centres(H, NZ))


def parabola(b):
    return jnp.asarray(0.5 * C0 * np.maximum(Z - b, 0.0) ** 2)


@pytest.mark.parametrize("reconstruct", [observables.interface_position,
                                         observables.interface_position_eq32])
def test_reconstructions_are_exact_on_the_parabola_of_eq7(reconstruct):
    # Both assume U = (C0/2)(Z - b)^2 above b (eq. 7) and must recover b to round-off
    # (1e-15 m is ~10 ulp of 0.02 m) wherever two full cells above b are inside the layer.
    for b in np.linspace(0.0, H - 3 * DZ, 137):
        assert float(reconstruct(parabola(b), H, C0)) == pytest.approx(b, abs=1e-15)


def test_eq31_is_the_first_moving_cell():
    U = parabola(0.00537)
    j = int(np.argmax(np.asarray(U) > 0))
    assert float(observables.interface_first_moving_cell(U, H)) == pytest.approx(j * DZ)
    assert float(observables.interface_first_moving_cell(jnp.zeros(NZ), H)) == H


def test_smoothed_eq32_is_continuous_where_eq32_jumps():
    # A profile that departs from the parabola eq. (32) assumes, U = (C0/2) d^2 (1 + d/(2 dZ))
    # with d = Z - foot: eq. (32) then jumps by about half a cell each time its index k changes,
    # while the smoothed form moves continuously. Sweep the foot over three cells in steps of
    # dZ/1000 and compare the largest change between neighbouring sweep points.
    feet = np.linspace(0.005, 0.005 + 3 * DZ, 3001)
    foot_step = feet[1] - feet[0]

    def sweep(f):
        out = []
        for x in feet:
            d = np.maximum(Z - x, 0.0)
            out.append(float(f(jnp.asarray(0.5 * C0 * d**2 * (1.0 + 0.5 * d / DZ)), H, C0)))
        return np.array(out)

    smooth_steps = np.abs(np.diff(sweep(observables.interface_position)))
    eq32_steps = np.abs(np.diff(sweep(observables.interface_position_eq32)))
    # Lipschitz: the estimates of two neighbouring cells differ by < 1 cell and the C^1 ramp
    # blends them over one cell of foot motion, so the slope db/dfoot stays below ~3.
    assert smooth_steps.max() < 3 * foot_step
    assert eq32_steps.max() > 0.25 * DZ  # a genuine jump, 250 sweep steps tall


def test_smoothed_eq32_derivative_is_bounded_as_a_cell_starts_moving():
    # A cell with a tiny velocity must not produce a huge derivative (sqrt near 0).
    U = parabola(0.01)
    grad = jax.grad(lambda u1: observables.interface_position(U.at[99].set(u1), H, C0))
    for u in (0.0, 1e-300, 1e-12, 1e-6):
        assert np.isfinite(float(grad(u)))
        assert abs(float(grad(u))) < 1e3


def test_interface_is_h_once_the_layer_is_at_rest():
    for f in (observables.interface_position, observables.interface_position_eq32):
        assert float(f(jnp.zeros(NZ), H, C0)) == H


def test_lowest_interface_is_exact_for_a_parabola_in_time():
    t = np.linspace(0.0, 1.0, 101)
    b = 0.004 + 0.3 * (t - 0.3137) ** 2
    t_c, b_min = observables.lowest_interface(jnp.asarray(t), jnp.asarray(b))
    assert float(t_c) == pytest.approx(0.3137, abs=1e-12)
    assert float(b_min) == pytest.approx(0.004, abs=1e-15)


def test_lowest_interface_at_the_start_is_the_first_sample():
    t = np.linspace(0.0, 1.0, 11)
    t_c, b_min = observables.lowest_interface(jnp.asarray(t), jnp.asarray(0.005 + t))
    assert float(t_c) == 0.0 and float(b_min) == 0.005


@jax.jit
def balance_lowest(b):
    """observables.lowest_of_balance of samples b_k at t_k = (k + 1/2) DT, span 16, with a
    fallback (-1, -1) that shows when it is taken."""
    return observables.lowest_of_balance(b, DT, 16, fallback=(-1.0, -1.0))


DT = 1e-3
T = (np.arange(400) + 0.5) * DT


@pytest.mark.parametrize("vertex", [0.1503, 0.2, 0.24171])
def test_the_balance_lowest_is_exact_for_a_parabola_off_and_on_the_bed(vertex):
    # The weighted least-squares quadratic through samples of a quadratic is that quadratic: its
    # vertex and value to round-off (1e-12 s, 1e-15 m: the normal equations of 39 samples in
    # float64). On the bed (a dip to -1e-3 m, 2 x 58 steps below 0, longer than 2 span) t_c is
    # the middle of the time below 0, whose ends the fits place on the parabola's roots: the
    # vertex again, since a parabola is symmetric.
    t_c, b_min = balance_lowest(jnp.asarray(0.004 + 0.3 * (T - vertex) ** 2))
    assert float(t_c) == pytest.approx(vertex, abs=1e-12)
    assert float(b_min) == pytest.approx(0.004, abs=1e-15)
    t_c, b_min = balance_lowest(jnp.asarray(-0.001 + 0.3 * (T - vertex) ** 2))
    assert float(t_c) == pytest.approx(vertex, abs=1e-12) and float(b_min) == 0.0


def test_the_balance_lowest_moves_continuously_onto_the_bed():
    # An asymmetric dip (a cubic term) lowered through b = 0: t_c goes from the vertex to the
    # middle of the time on the bed through the blend (between half-widths of span / 2 and span
    # below 0), with no step larger than 0.02 dt per 1e-6 m of depth (measured 0.004 dt). A
    # switch from the vertex to the middle without the blend would jump by the cubic's
    # asymmetry: 0.05 dt at a half-width of span / 2, 0.21 dt at span. A fallback would give -1.
    depths = np.linspace(-2e-5, 2e-4, 221)  # of the dip below b = 0, in m
    curves = -depths[:, None] + 0.3 * (T - 0.2) ** 2 + 0.5 * (T - 0.2) ** 3
    t_c, b_min = map(np.asarray, jax.vmap(balance_lowest)(jnp.asarray(curves)))
    assert np.all(t_c > 0.0) and b_min[0] > 0.0 and b_min[-1] == 0.0
    assert np.max(np.abs(np.diff(t_c))) <= 0.02 * DT


def test_the_balance_lowest_falls_back_where_its_window_does_not_fit():
    # lowest at the first sample: the window of span + 3 steps on each side does not fit
    assert tuple(map(float, balance_lowest(jnp.asarray(0.005 + T)))) == (-1.0, -1.0)


def test_locate_crossing_is_linear_interpolation():
    assert float(observables.locate_crossing(1.0, 0.5, 3.0, -1.0)) == pytest.approx(1.375)


def test_threshold_height_is_where_the_profile_reaches_the_threshold():
    # Section 3.3: the experiments put b where U reaches 1 cm/s. On a linear profile
    # U = 70 (Z - 0.005) the crossing of 0.01 m/s is at Z = 0.005 + 0.01/70 exactly (linear
    # interpolation between cell centres is exact for a linear profile).
    U = jnp.asarray(70.0 * np.maximum(Z - 0.005, 0.0))
    z = float(observables.threshold_height(U, H, 0.01))
    assert z == pytest.approx(0.005 + 0.01 / 70.0, abs=1e-15)
    assert float(observables.threshold_height(jnp.zeros(NZ), H, 0.01)) == H
    g = jax.grad(lambda a: observables.threshold_height(a * U, H, 0.01))(1.0)
    assert float(g) == pytest.approx(-0.01 / 70.0, rel=1e-9)  # d/da of 0.005 + 0.01/(70 a)


# --- the driver's observation contract (observables.AtTimes) ------------------------------------


class Discharge(observables.AtTimes):
    """q = int_0^h U dZ [m^2/s], a new observable defined outside the package: one class."""

    def of_block(self, block):
        dz = H / block.U.shape[-1]
        return jnp.sum(block.U, axis=-1) * dz


TIMES = (0.0, 0.1, 0.3, 0.55)


@pytest.mark.parametrize("kind", ["default", "calibration", "exact"])
def test_a_new_observable_is_one_class(kind):
    import jaxflow as jf

    scene = jf.Scene.from_degrees(22.0)
    settings = dict(nz=NZ, snapshots=TIMES, observe=(Discharge(TIMES, "q"),))
    if kind == "calibration":  # b only where observed: the observation formed from stored rows
        settings.update(track_lowest=False, record_every=4, adaptive=True)
    if kind == "exact":
        scene = scene.replace(rheology=jf.Inviscid())
    sol = jf.simulate(scene, **settings)
    q = np.asarray(sol.observed["q"])
    # the same quantity from the profiles at the same times: both are linear in the two steps'
    # profiles around each time, so they agree to round-off: a sum of 200 terms in another
    # order, within 200 ulp (4.4e-14 relative)
    expected = np.asarray(sol.U).sum(axis=1) * DZ
    np.testing.assert_allclose(q, expected, rtol=4.4e-14, atol=0)
    # momentum balance of the continuous model, d/dt int U dZ = -S (h - b) (eq. 3 integrated,
    # no stress at the surface, none carried by the static layer): q(0.3) - q(0.1) against the
    # trapezoid of -S (h - b) on the recorded b(t). The scheme's balance is off by where the
    # projection acts near the interface, O(dZ): measured 5.7e-4 relative at nz = 200 (3.3e-3 at
    # 100, 1.3e-4 at 400); 2e-3 leaves room for the trapezoid on records every 4 steps
    t, b = np.asarray(sol.t), np.asarray(sol.b)
    inner = t[(t > 0.1) & (t < 0.3)]
    window = np.concatenate([[0.1], inner, [0.3]])  # the records, and b interpolated at the ends
    S = float(scene.source_term)
    change = np.trapezoid(-S * (H - np.interp(window, t, b)), window)
    assert q[2] - q[1] == pytest.approx(change, rel=2e-3)


def test_observations_are_differentiable():
    import jaxflow as jf

    scene = jf.Scene.from_degrees(22.0)
    # early in the run, mid-run, and 0.02 s before the stop (0.78 s at nu = 5e-5), over nu
    # +-20%: the interface crosses several cells of this grid across the window
    plan = jf.plan(scene.replace(rheology=jf.ConstantViscosity(6e-5)), nz=50, t_end=0.9,
                   observe=(Discharge((0.05, 0.2, 0.76), "q"),))

    def q(nu):
        return jf.simulate(scene.replace(rheology=jf.ConstantViscosity(nu)), plan=plan).observed[
            "q"]
    forward, reverse = jax.jit(jax.jacfwd(q)), jax.jit(jax.jacrev(q))
    step = 1e-9
    for nu in (4e-5, 4.5e-5, 5e-5, 5.5e-5, 6e-5):
        central = (np.asarray(q(nu + step)) - np.asarray(q(nu - step))) / (2 * step)
        # on a fixed grid q is smooth in nu between the kinks where a cell enters or leaves the
        # projection (a step of 1e-7 already crosses one: 7e-4 off at 5e-5); with a step of
        # 2e-5 nu the truncation is negligible and round-off is ~1e-16 q / step, 2e-11
        # relative: 1e-7 is safe
        np.testing.assert_allclose(np.asarray(forward(nu)), central, rtol=1e-7)
        np.testing.assert_allclose(np.asarray(reverse(nu)), central, rtol=1e-7)


def test_a_plan_refuses_what_it_cannot_observe():
    import jaxflow as jf

    scene = jf.Scene.from_degrees(22.0)
    with pytest.raises(ValueError, match="is not an observation"):
        jf.plan(scene, observe=("q",))
    with pytest.raises(ValueError, match=r"q time = 5 is out of range; valid range \[0, 1\] s"):
        jf.plan(scene, t_end=1.0, observe=(Discharge((5.0,), "q"),))
    with pytest.raises(ValueError, match="moving-interface scheme records profiles"):
        jf.plan(scene, scheme="moving-interface", observe=(Discharge((0.1,), "q"),))
