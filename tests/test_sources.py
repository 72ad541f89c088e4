"""Sources S(t, Z) in the projection scheme: full erosion and redeposition, a manufactured
solution with a depth- and time-dependent S, the run length and skip, derivatives with respect to
the source parameters, and a time grid that follows the viscosity."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_matches_central_differences, fitted_order

import jaxflow as jf
from jaxflow import timegrid
from jaxflow._pytree import pytree_dataclass
from jaxflow.profiles import Profile
from jaxflow.sources import Friction, FrontPassage, SideWalls, Source, Tabulated


def front_scene(nu=5e-5, amplitude=0.125, decay=0.2, **kw):
    return jf.Scene.from_degrees(22.0, 26.0, rheology=jf.ConstantViscosity(nu),
                                 source=Friction() + FrontPassage(amplitude, decay), **kw)


# -- a manufactured solution ----------------------------------------------------------------------
# On (b(t), h), with xi = Z - b and L = h - b, U = A (xi^2 - (2/3) xi^3 / L) satisfies U = U_Z = 0
# at the interface (4a, 4b) and U_Z = 0 at the surface (4c); b rises at the constant speed c. The
# source that makes it exact is S = -dU/dt + nu U_ZZ on (b, h) and its interface value 2 nu A
# below b (the static layer stays static, S >= 0 there, and eq. (7) holds at b).
A_COEF, SPEED, NU = 1.0e4, 0.005, 5e-5
H, B0 = 0.02, 0.005


def exact_U(t, Z):
    b = B0 + SPEED * t
    L = H - b
    xi = jnp.maximum(Z - b, 0.0)
    return A_COEF * (xi**2 - (2.0 / 3.0) * xi**3 / L)


@pytree_dataclass
class Manufactured(Source):
    """The S(t, Z) of the manufactured solution above (a source family member written in a test,
    as a user would add one)."""

    name = "manufactured"
    time_dependent = True
    depth_dependent = True

    def value(self, scene, t, Z):
        t, Z = jnp.asarray(t), jnp.asarray(Z)
        b = B0 + SPEED * t
        L = H - b
        xi = jnp.maximum(Z - b, 0.0)
        dUdt = -A_COEF * SPEED * (2.0 * xi - 2.0 * xi**2 / L) - A_COEF * SPEED * (
            2.0 / 3.0) * xi**3 / L**2
        return -dUdt + NU * A_COEF * (2.0 - 4.0 * xi / L)

    def integral(self, scene, t, Z):
        raise NotImplementedError("the runs below give t_end")

    def future_minimum(self, scene, t):
        return jnp.asarray(-jnp.inf)  # never skip: the layer does not stop in these runs


@pytree_dataclass
class CubicProfile(Profile):
    """U(0, Z) of the manufactured solution."""

    name = "manufactured"

    def velocity(self, Z, b0, h):
        return exact_U(0.0, Z)

    def interface_shear(self, b0, h):
        return jnp.inf  # a parabola at the interface: eq. (32)'s curvature needs no cap


def test_manufactured_solution_converges():
    # U(t, Z) of the manufactured solution at t = 0.3 s (b has moved by 1.5 mm, 15 cells at
    # nz = 200) and b(t) over the run, against the projection scheme at nz = 50..400 (dt =
    # 0.9 dZ^2 / (2 nu)). The explicit scheme is first order in dt = O(dZ^2) and second order in
    # dZ: U's fitted order must be >= 1.7 (measured 2.0; the margin is for the interface cell,
    # where the obstacle makes the solution only C^1). b is read off U one or two cells above the
    # interface, b = Z_k - sqrt(2 U_k / C0) (eq. 32), where an O(dZ^2) error of U is an O(dZ)
    # error of b: measured rms errors 2.4e-5, 8.3e-6, 3.3e-6, 1.5e-6 m (local orders 1.5, 1.3,
    # 1.2, a systematic offset upwards, the same with eq32), so b's fitted order must be >= 1.
    scene = jf.Scene(theta=0.3, delta=0.4, h=H, b0=B0, profile=CubicProfile(),
                     rheology=jf.ConstantViscosity(NU), source=Manufactured())
    sizes, err_U, err_b = (50, 100, 200, 400), [], []
    for nz in sizes:
        sol = jf.simulate(scene, nz=nz, t_end=0.4, snapshots=(0.3,))
        err_U.append(float(jnp.sqrt(jnp.mean((sol.U[0] - exact_U(0.3, sol.Z)) ** 2))))
        t, b = np.asarray(sol.t), np.asarray(sol.b)
        err_b.append(float(np.sqrt(np.mean((b - (B0 + SPEED * t)) ** 2))))
    p_U, p_b = fitted_order(sizes, err_U), fitted_order(sizes, err_b)
    assert p_U >= 1.7, (err_U, p_U)
    assert p_b >= 1.0, (err_b, p_b)
    assert err_b[-1] < 0.05 * H / sizes[-1]  # and within 5% of a cell at nz = 400


# -- full erosion by a front, and redeposition ----------------------------------------------------
def test_front_passage_erodes_to_the_bed_and_redeposits():
    # S(t) = g cos(theta) (0.0837 - 0.125 exp(-t / 0.2)) < 0 until t = 0.2 ln(0.125/0.0837) =
    # 0.080 s: the static layer is gone (b = 0) from the first block on, the layer keeps flowing
    # down to the bed, and a static layer forms again once S > 0 has decelerated the bed region;
    # b then rises to h and the layer stops. The inviscid solution redeposits when A(t) = int S
    # returns to its running maximum (0): A(t*) = 0 at t* = 0.173 s; with viscosity b leaves the
    # bed later (the bed region is kept moving by the layer above; measured 0.29 s at nz = 100).
    sol = jf.simulate(front_scene(), nz=100)
    t, b = np.asarray(sol.t), np.asarray(sol.b)
    g_cos = 9.81 * np.cos(np.radians(22.0))
    S = g_cos * (np.tan(np.radians(26.0)) - np.tan(np.radians(22.0)) - 0.125 * np.exp(-t / 0.2))
    assert np.all(b[(t > 0.01) & (S < 0.0)] == 0.0)
    assert float(sol.b_min) == 0.0
    lift_off = t[np.argmax((b > 0.0) & (t > 0.01))]
    assert 0.173 < lift_off < 0.5, lift_off
    assert np.all(np.diff(b[t > lift_off]) >= -1e-9)  # deposition only, once redeposition starts
    assert np.isfinite(float(sol.t_stop)) and float(sol.b[-1]) == pytest.approx(0.02)
    U = np.asarray(jf.simulate(front_scene(), nz=100, snapshots=(0.05,)).U[0])
    assert U[0] > 0.0  # the bed cell moves: full erosion (b = 0, no slip at the bed)


def test_a_layer_at_rest_starts_again_when_the_source_turns_negative():
    # A tabulated S: positive (the layer stops at ~0.8 s), then negative from 1.5 s to 1.7 s,
    # then positive again. The skip after the stop must not skip (future_minimum < 0): the
    # layer restarts, and t_stop is its final rest, after 1.7 s.
    times = np.array([0.0, 1.4, 1.5, 1.7, 1.8])
    S0 = float(jf.Scene.from_degrees(22.0, 26.0).source_term)
    values = np.array([S0, S0, -2.0, -2.0, S0])
    scene = jf.Scene.from_degrees(22.0, 26.0, rheology=jf.ConstantViscosity(5e-5),
                                  source=Tabulated(times=times, values=values))
    sol = jf.simulate(scene, nz=50, t_end=3.0, snapshots=(1.2, 1.65))
    assert np.all(np.asarray(sol.U[0]) == 0.0)  # at rest before the negative pulse
    assert np.asarray(sol.U[1]).max() > 0.1  # moving again during it
    assert float(sol.t_stop) > 1.7
    constant = jf.simulate(scene.replace(source=Friction()), nz=50, t_end=3.0)
    assert float(constant.t_stop) < 1.2


def test_run_length_bound_from_the_source():
    # The default run ends at 1.01 times the stopping bound of the uniform supersolution: for a
    # constant S it is eq. (17); with a front it is the root of A(t) = U0(h), A = int_0^t S
    # (found here independently by NumPy bisection); side walls (zero at the surface) leave it.
    scene = front_scene()
    S0 = float(scene.source_term)
    g_cos = 9.81 * np.cos(np.radians(22.0))
    A = lambda t: S0 * t - g_cos * 0.125 * 0.2 * (1.0 - np.exp(-t / 0.2))  # noqa: E731
    lo, hi = 0.0, 10.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if A(mid) < 1.05 else (lo, mid)
    assert timegrid.stopping_bound(scene) == pytest.approx(hi, rel=1e-9)
    walls = scene.replace(source=Friction() + SideWalls(0.3, 0.2))
    assert timegrid.stopping_bound(walls) == pytest.approx(1.05 / S0, rel=1e-12)
    sol = jf.simulate(front_scene(), nz=50)
    assert float(sol.t_stop) < hi


def test_side_walls_shorten_the_run():
    # Wall friction adds to S everywhere below the surface, so the layer stops sooner, and
    # the more so the narrower the channel.
    base = jf.Scene.from_degrees(22.0, 26.0, rheology=jf.ConstantViscosity(5e-5))
    stops = [float(jf.simulate(base.replace(source=Friction() + SideWalls(0.3, W)), nz=50).t_stop)
             for W in (1.0, 0.2, 0.05)]
    plain = float(jf.simulate(base, nz=50).t_stop)
    assert plain > stops[0] > stops[1] > stops[2] > 0.0


# -- derivatives -------------------------------------------------------------------------------
def test_gradients_with_respect_to_source_parameters():
    # d/d(front amplitude, front decay, wall friction, channel width) of b at two times, t_stop
    # and U at one point: forward mode (jax.jacfwd), reverse mode (jax.jacrev) and the
    # calibration's derivative rows (projection.solve_jvp) agree to 1e-9 relative (round-off
    # through ~2e4 steps), and with central differences (helpers: relative step 1e-8, rtol 1e-4).
    from jaxflow.schemes.projection import solve_jvp

    base = jf.Scene.from_degrees(22.0, 26.0, rheology=jf.ConstantViscosity(5e-5))
    # planned for the longest run of the windows below (largest front, weakest walls)
    plan = jf.plan(base.replace(source=Friction() + FrontPassage(0.06, 0.24) + SideWalls(0.16,
                                                                                      0.24)),
                   nz=50, snapshots=(0.2,), samples=(0.15, 0.4))

    def scene_of(A, T, mu_w, W):
        return base.replace(source=Friction() + FrontPassage(A, T) + SideWalls(mu_w, W))

    @jax.jit
    def scalars(A, T, mu_w, W):
        sol = jf.simulate(scene_of(A, T, mu_w, W), plan=plan)
        return jnp.stack([sol.sample_b[0], sol.sample_b[1], sol.t_stop, sol.U[0, 20]])

    # one forward-mode and one reverse-mode program for the four directions (four of each, one
    # per direction, compiled ~40 s more of the largest programs of the suite)
    x0 = (0.05, 0.2, 0.2, 0.2)
    jac = jax.jit(jax.jacfwd(scalars, argnums=(0, 1, 2, 3)))
    fwd = jac(*x0)
    rev = jax.jit(jax.jacrev(scalars, argnums=(0, 1, 2, 3)))(*x0)
    for argnum in range(4):
        np.testing.assert_allclose(np.asarray(rev[argnum]), np.asarray(fwd[argnum]), rtol=1e-9)
        assert_matches_central_differences(scalars, x0, argnum, fwd[argnum])
    # and across a window of each parameter (+-20%, where the stop and the sampled interface
    # move across steps and cells), against central differences
    for argnum in range(4):
        for factor in (0.8, 0.9, 1.1, 1.2):
            x = list(x0)
            x[argnum] *= factor
            assert_matches_central_differences(scalars, tuple(x), argnum, jac(*x)[argnum])
    # the derivative rows of the calibration along the same four directions
    x0 = tuple(jnp.asarray(x) for x in x0)
    tangent = [jax.jvp(scene_of, x0, tuple(jnp.asarray(float(i == k)) for i in range(4)))[1]
               for k in range(4)]
    dscene = jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves), *tangent)
    sol, dsol = solve_jvp(scene_of(*x0), dscene, plan)
    rows = np.stack([np.asarray(f) for f in fwd])
    ours = np.stack([np.asarray(dsol.sample_b[:, 0]), np.asarray(dsol.sample_b[:, 1]),
                     np.asarray(dsol.t_stop), np.asarray(dsol.U[:, 0, 20])], axis=1)
    np.testing.assert_allclose(ours, rows, rtol=1e-9, atol=1e-12 * np.abs(rows).max())


# -- the time grid follows the parameters --------------------------------------------------------
def test_a_plan_for_a_large_viscosity_runs_a_small_one_at_its_own_step():
    # On an adaptive plan the step is computed at run time from the viscosity evaluated: a plan
    # made at nu = 1e-3 (the corner of a calibration box) run at nu = 1e-5 takes the step of
    # nu = 1e-5 and gives the
    # outputs of that scene's own plan (identical arithmetic, so to round-off), with fewer steps.
    big = jf.Scene.from_degrees(22.0, 26.0, rheology=jf.ConstantViscosity(1e-3))
    small = big.replace(rheology=jf.ConstantViscosity(1e-5))
    corner = jf.plan(big, nz=60, t_end=1.0, snapshots=(0.3,), samples=(0.5,), adaptive=True)
    own = jf.plan(small, nz=60, t_end=1.0, snapshots=(0.3,), samples=(0.5,), adaptive=True)
    assert corner.n_steps > 20 * own.n_steps
    a, b = jf.simulate(small, plan=corner), jf.simulate(small, plan=own)
    assert float(a.dt) == float(b.dt)
    n = own.n_records + 1
    np.testing.assert_allclose(np.asarray(a.b[:n]), np.asarray(b.b), rtol=0, atol=1e-15)
    for field in ("t_stop", "U", "sample_b", "snapshot_b", "b_min"):
        np.testing.assert_allclose(np.asarray(getattr(a, field)), np.asarray(getattr(b, field)),
                                   rtol=1e-13, atol=1e-15)


def test_a_plan_too_short_for_a_larger_viscosity_is_refused():
    small = jf.Scene.from_degrees(22.0, 26.0, rheology=jf.ConstantViscosity(5e-5))
    plan = jf.plan(small, nz=60)
    with pytest.raises(ValueError, match=r"courant = .* valid range \(0, 1\].*too long"):
        jf.simulate(small.replace(rheology=jf.ConstantViscosity(2e-4)), plan=plan)
    adaptive = jf.plan(small, nz=60, adaptive=True)  # too few steps for nu = 2e-4: stretched
    with pytest.raises(ValueError, match=r"courant = .* valid range \(0, 1\]"):
        jf.simulate(small.replace(rheology=jf.ConstantViscosity(2e-4)), plan=adaptive)


def test_small_viscosity_converges_to_the_exact_solution_with_a_front():
    # The projection scheme with a front (S < 0 for 0.08 s: full erosion, then redeposition)
    # against the exact inviscid solution of analytic.py (the reflected problem per height), as
    # nu falls from 1e-5 to 1e-7 m^2/s at nz = 400. Away from the bed (Z > 8 mm, clear of the
    # no-slip layer the inviscid solution does not have), U differs by boundary layers that
    # spread as sqrt(nu t): the fitted order in nu of the largest difference of U at 0.1, 0.4 and
    # 0.8 s must be >= 0.4 (measured 0.55), and b after the redeposition (0.3-1.2 s) must
    # converge with order >= 0.6 in nu (measured 0.84) to within 1e-4 m (two cells) at 1e-7.
    from jaxflow.convergence import fitted_order as order_of

    inviscid = front_scene().replace(rheology=jf.Inviscid())
    times = (0.1, 0.4, 0.8)
    exact = jf.simulate(inviscid, nz=400, snapshots=times, t_end=1.2)
    assert exact.scheme == "analytic"
    nus, err_U, err_b = (1e-5, 1e-6, 1e-7), [], []
    for nu in nus:
        sol = jf.simulate(inviscid.replace(rheology=jf.ConstantViscosity(nu)), nz=400,
                          snapshots=times, t_end=1.2)
        away = np.asarray(sol.Z) > 0.008
        err_U.append(float(np.max(np.abs(np.asarray(sol.U)[:, away]
                                         - np.asarray(exact.U)[:, away]))))
        t, b = np.asarray(sol.t), np.asarray(sol.b)
        late = (t > 0.3) & (t < 1.2)
        err_b.append(float(np.max(np.abs(b[late] - np.interp(t[late], np.asarray(exact.t),
                                                                np.asarray(exact.b))))))
    # fitted_order(sizes, errors) fits errors ~ size^-p: pass 1/nu as the size
    assert order_of([1.0 / nu for nu in nus], err_U) >= 0.4, err_U
    assert order_of([1.0 / nu for nu in nus], err_b) >= 0.6, err_b
    assert err_b[-1] <= 1e-4


# -- campaigns with source parameters ------------------------------------------------------------
def front_dataset(folder, amplitude=0.05, nu=3e-5):
    """A SYNTHETIC data set written for this test: b(t) at 22 deg from a run with a front
    (no noise), sigma 1e-4 m."""
    truth = front_scene(nu=nu, amplitude=amplitude, decay=0.2)
    times = tuple(np.round(np.linspace(0.02, 0.7, 18), 4))
    sol = jf.simulate(truth, nz=80, samples=times, t_end=0.75)
    rows = "\n".join(f"{t:.4f},{float(b):.9f}" for t, b in zip(times, np.asarray(sol.sample_b),
                                                               strict=True))
    (folder / "b22.csv").write_text("# SYNTHETIC, written by tests/test_sources.py\nt,b\n" + rows)
    (folder / "manifest.toml").write_text(
        '[dataset]\nname = "front twin"\nsource = "SYNTHETIC: tests/test_sources.py, projection '
        f'nz = 80, nu = {nu:g}, front_amplitude = {amplitude:g}, front_decay = 0.2, no noise"\n'
        'synthetic = true\n[[interface]]\ntheta_deg = 22.0\nfile = "b22.csv"\nsigma = 1e-4\n')
    return folder


def test_a_campaign_fits_a_front_amplitude(tmp_path):
    # front_amplitude free with nu, front_decay fixed: the campaign loads (the parameters come
    # from the source family's metadata), the fit's gradient (forward-mode rows) matches central
    # differences (relative step 1e-8, rtol 1e-4, as in helpers), and a short fit on noiseless
    # data made on a finer grid (nz = 80 against 40) recovers both within 5% (the grid bias).
    from jaxflow.calibrate import Misfit, calibrate, load_campaign

    (tmp_path / "data").mkdir()
    data = front_dataset(tmp_path / "data")
    (data.parent / "c.toml").write_text(
        '[campaign]\ndataset = "data"\nrheology = "constant"\nnz = 40\n'
        '[parameters]\nnu = { initial = 2e-5, bounds = [1e-5, 1e-4] }\n'
        'front_amplitude = { initial = 0.03, bounds = [0.0, 0.08] }\n'
        '[fixed]\nfront_decay = 0.2\n[optimizer]\nsteps = 30\n')
    campaign = load_campaign(data.parent / "c.toml")
    m = Misfit(campaign)
    assert m.names == ("nu", "front_amplitude")
    p0 = jnp.asarray(m.initial())
    r, J = m.jacobian_physical(p0)
    g = 2.0 * np.asarray(J).T @ np.asarray(r)
    f = jax.jit(m.value_physical)
    for i in range(2):
        e = 1e-8 * abs(float(p0[i]))
        fd = (float(f(p0.at[i].add(e))) - float(f(p0.at[i].add(-e)))) / (2 * e)
        assert g[i] == pytest.approx(fd, rel=1e-4)
    record = calibrate(campaign, log=lambda msg: None)
    assert record["parameters"]["nu"] == pytest.approx(3e-5, rel=0.05)
    assert record["parameters"]["front_amplitude"] == pytest.approx(0.05, rel=0.05)
