"""The projection scheme (section 4.2): convergence, the inviscid limit, invariants, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_matches_central_differences, fitted_order, rms_on

import jaxflow as jf


def viscous(theta=22.0, nu=5e-5, **kwargs):
    return jf.Scene.from_degrees(theta, 26.0, rheology=jf.ConstantViscosity(nu), **kwargs)


@pytest.fixture(scope="module")
def grid_sequence():
    """theta = 19 deg, nu = 5e-5: nz doubling from 50 to 800 (dt ~ dZ^2 at courant 0.9)."""
    scene = viscous(19.0)
    return {nz: jf.simulate(scene, nz=nz) for nz in (50, 100, 200, 400, 800)}


def test_grid_convergence_of_b_and_t_stop(grid_sequence, record_property):
    # Orders are fitted from differences of successive doublings (no reference solution needed).
    # The scheme is second order in dZ for smooth solutions (dt ~ dZ^2); d2U/dZ2 jumps at the
    # interface and the reconstruction is exact only for the parabola of eq. (7), so the order of
    # b may be lower. The window [1.5, 2.5] states "clearly better than first order, at most
    # second" and would catch a first-order regression. Measured: about 1.8 (b), 1.9 (t_stop).
    sols = grid_sequence
    nzs = sorted(sols)
    t_max = 0.9 * float(sols[800].t_stop)
    db = [rms_on(sols[2 * n].t, sols[2 * n].b, sols[n].t, sols[n].b, t_max) for n in nzs[:-1]]
    dts = [abs(float(sols[n].t_stop) - float(sols[2 * n].t_stop)) for n in nzs[:-1]]
    order_b = fitted_order(nzs[:-1], db)
    # t_stop on the two coarsest grids is limited by the minimum number of time steps (the CFL
    # step there is coarser than the 400-step floor), so its order is fitted from nz >= 100.
    order_t = fitted_order(nzs[1:-1], dts[1:])
    record_property("order_b", order_b)
    record_property("order_t_stop", order_t)
    print(f"fitted orders: b {order_b:.2f}, t_stop {order_t:.2f}; rms(b) steps {db}")
    assert 1.5 <= order_b <= 2.5
    assert 1.5 <= order_t <= 2.5
    assert db[-1] < 5e-6  # m: nz = 400 vs 800 agree to 0.05 cell of the nz = 200 grid


def test_viscous_interface_penetrates_the_static_layer(grid_sequence):
    # Section 4.4: with viscosity b first drops below b0 (erosion), then rises to h.
    sol = grid_sequence[200]
    assert float(sol.b_min) < 0.005
    assert 0.0 < float(sol.t_c) < float(sol.t_stop)
    assert float(sol.b[-1]) == pytest.approx(0.02)


def test_inviscid_limit(record_property):
    # As nu decreases the solution approaches eq. (15)-(17). The gap in t_stop is expected to
    # shrink like a power of nu (the paper's Figure 13 suggests about nu^(1/4) for nu in
    # [1e-5, 1e-3]); each decade of nu must shrink every gap, and t_stop's by at least 10^0.25.
    exact = jf.Scene.from_degrees(22.0, 26.0, rheology=jf.Inviscid())
    t0 = float(jf.analytic.stopping_time(exact))
    nus = (1e-4, 1e-5, 1e-6)
    gaps_b, gaps_t, gaps_u = [], [], []
    for nu in nus:
        sol = jf.simulate(viscous(22.0, nu), nz=200, snapshots=(0.2, 0.6))
        gaps_b.append(rms_on(sol.t, np.asarray(jf.analytic.interface(exact, sol.t)),
                             sol.t, sol.b, 0.9 * float(sol.t_stop)))
        gaps_t.append(t0 - float(sol.t_stop))
        exact_u = jf.analytic.velocity(exact, sol.snapshot_times[:, None], sol.Z[None, :])
        gaps_u.append(float(jnp.max(jnp.abs(sol.U - exact_u))))
    exponent = np.polyfit(np.log(nus), np.log(gaps_t), 1)[0]  # gap ~ nu^exponent
    record_property("t_stop_gap_exponent", exponent)
    print(f"t_stop(0) - t_stop(nu) = {gaps_t} for nu = {nus}: exponent {exponent:.2f}")
    assert all(g > 0 for g in gaps_t), "viscosity shortens the run (maximum principle)"
    for gaps in (gaps_b, gaps_t, gaps_u):
        assert gaps[0] > gaps[1] > gaps[2]
    assert exponent >= 0.25


def test_discrete_invariants():
    # Monotone explicit scheme under (30): U >= 0, nondecreasing in Z, b in [0, h], and the
    # discrete maximum principle max U(t) <= U0(h) - S t.
    scene = viscous(24.0, 1e-4)
    sol = jf.simulate(scene, nz=100, snapshots=(0.0, 0.1, 0.5, 1.0, 1.5))
    U = np.asarray(sol.U)
    assert np.all(U >= 0.0)
    assert np.all(np.diff(U, axis=1) >= -1e-15)
    assert np.all((np.asarray(sol.b) >= 0.0) & (np.asarray(sol.b) <= scene.h))
    t = np.asarray(sol.snapshot_times)
    bound = float(scene.surface_velocity) - float(scene.source_term) * t
    assert np.all(U.max(axis=1) <= bound + 1e-12)
    # the t = 0 profile is U0 itself, up to the round-off of the fused jitted evaluation
    np.testing.assert_allclose(U[0], np.asarray(scene.initial_velocity(sol.Z)), rtol=1e-14)
    assert float(sol.courant) <= 1.0


def test_snapshots_interpolate_linearly_between_steps():
    scene = viscous()
    p = jf.plan(scene, nz=50)
    n = 37
    times = (n * p.dt, (n + 0.5) * p.dt, (n + 1) * p.dt)
    p = jf.plan(scene, nz=50, snapshots=times)
    U = np.asarray(jf.simulate(scene, plan=p).U)
    np.testing.assert_allclose(U[1], 0.5 * (U[0] + U[2]), rtol=1e-14, atol=1e-16)


@pytest.mark.parametrize("record_every", [1, 64])
def test_snapshot_b_is_b_of_every_step_interpolated(record_every):
    # Constant nu (C0 = S / nu): snapshot_b is built from the profiles of the two steps around
    # each time, so it must equal interpolating b recorded at every step whatever the record
    # cadence: to round-off (1e-15 m, a millionth of a micrometre). The times cover several
    # snapshots in one block, the first and the last step, and times after the stop (b = h there).
    scene = jf.Scene.from_degrees(22.0, 26.0, rheology=jf.ConstantViscosity(5e-5))
    every_step = jf.simulate(scene, nz=60, record_every=1, t_end=1.6)
    dt = every_step.plan.dt
    times = (0.0, 0.3 * dt, 5 * dt, 5.5 * dt, 6 * dt, 63.2 * dt, 0.41, 0.410001,
             float(every_step.t_stop) + 30 * dt, every_step.plan.t_end)
    sol = jf.simulate(scene, nz=60, record_every=record_every, t_end=1.6, snapshots=times)
    expected = np.interp(times, np.asarray(every_step.t), np.asarray(every_step.b))
    np.testing.assert_allclose(np.asarray(sol.snapshot_b), expected, rtol=0, atol=1e-15)
    assert float(sol.snapshot_b[-1]) == pytest.approx(float(scene.h))


@pytest.mark.parametrize("record_every", [1, 64])
def test_mu_i_snapshot_b_is_b_of_the_interpolated_profile_at_its_own_interface(record_every):
    # mu(I): C0 = S / nu0(h - b) depends on b itself, so b at a time is the fixed point
    # b = interface_position(U(t), h, C0(b)) of the profile U(t) interpolated linearly between the
    # two steps around it (the snapshot U); at a step it is the b recorded there, and within the
    # first step b goes linearly from the exact b0 to b at step 1. Solved here by 60
    # substitutions. Tolerance 1e-9 m (3e-6 cell at nz = 60): the driver's three substitutions
    # leave q^3 of its first guess's error, q = (Z - b) / (4 (h - b)) ~ 0.01, and the guess is
    # within a block's travel (~1e-4 m).
    from jaxflow.observables import interface_position, resolved_curvature

    scene = jf.Scene.from_degrees(22.0, 26.0, rheology=jf.MuI())
    every_step = jf.simulate(scene, nz=60, record_every=1, t_end=1.6, interface="continuous")
    dt, h = every_step.plan.dt, float(scene.h)
    dz = h / 60
    recorded = (0.0, 0.3 * dt, 5 * dt, 6 * dt, 64 * dt, float(every_step.t_stop) + 30 * dt,
                every_step.plan.t_end)
    between = (5.5 * dt, 63.2 * dt, 0.41, 0.410001)
    sol = jf.simulate(scene, nz=60, record_every=record_every, t_end=1.6,
                      snapshots=recorded + between, interface="continuous")
    b = np.asarray(sol.snapshot_b)
    expected = np.interp(recorded, np.asarray(every_step.t), np.asarray(every_step.b))
    np.testing.assert_allclose(b[:len(recorded)], expected, rtol=0, atol=1e-9)
    assert b[len(recorded) - 1] == pytest.approx(h)
    shear0 = float(scene.profile.interface_shear(scene.b0, scene.h))
    for t, U, got in zip(between, np.asarray(sol.U)[len(recorded):], b[len(recorded):],
                         strict=True):
        x = float(np.interp(t, np.asarray(every_step.t), np.asarray(every_step.b)))
        for _ in range(60):
            C0 = scene.rheology.interface_curvature(scene, max(h - x, dz),
                                                    scene.source_at(t, x))
            x = float(interface_position(jnp.asarray(U), h, resolved_curvature(C0, shear0, dz)))
        assert got == pytest.approx(x, abs=1e-9)


@pytest.mark.parametrize("adjoint", ["reverse", "forward"])
@pytest.mark.parametrize(("case", "record_every"), [
    ("nu explicit", 1), ("nu explicit", 64), ("mu-i explicit", 64), ("nu implicit", 1)])
def test_solve_jvp_equals_forward_mode_autodiff(case, record_every, adjoint):
    # record_every 1: every block keeps all its profiles; 64: blocks without a snapshot keep only
    # their last one and are redone in full where the layer stops.
    # The reference is jax.jacfwd of solve on the default ("reverse") plan: JAX's own
    # linearisation of every step. On a "forward" plan solve_jvp (and jax.jacfwd, which goes the
    # same way) runs the derivative rows through the steps in the same array as U
    # (_pytree.derivative_rows), and the blocks in a while loop: the same derivative evaluated in
    # a different order, so agreement to the accumulated round-off. Derivatives: 1e-11 of their
    # largest entry; measured at most 1e-13, on t_c, which divides by a second difference of b in
    # time. Values: the U row runs through the stacked stencil, compiled differently from the
    # one-row run, so they agree to round-off only; rtol 1e-12 (measured 3e-14).
    import dataclasses

    from jaxflow.schemes.projection import solve, solve_jvp

    rheology, stepping = case.split()

    def scene_of(p):
        law = jf.ConstantViscosity(p[0]) if rheology == "nu" else jf.MuI(mu2=p[0])
        return viscous(b0=p[2]).replace(rheology=law, delta=p[1])
    p0 = jnp.asarray([5e-5 if rheology == "nu" else 0.55, np.deg2rad(26.0), 0.005])
    plan = jf.plan(scene_of(p0), nz=40, snapshots=(0.0, 0.1, 0.3123, 0.5), t_end=1.5,
                   record_every=record_every, stepping=stepping,
                   courant=5.0 if stepping == "implicit" else 0.9)
    reference = solve(scene_of(p0), plan)
    J = jax.jacfwd(lambda p: solve(scene_of(p), plan))(p0)
    plan = dataclasses.replace(plan, adjoint=adjoint)
    tangents = jax.vmap(lambda e: jax.jvp(scene_of, (p0,), (e,))[1])(jnp.eye(3))
    sol, dsol = solve_jvp(scene_of(p0), tangents, plan)
    assert np.isfinite(float(sol.t_stop))
    for name in ("t", "b", "t_stop", "t_c", "b_min", "U", "snapshot_b", "courant"):
        np.testing.assert_allclose(np.asarray(getattr(sol, name)),
                                   np.asarray(getattr(reference, name)), rtol=1e-12, atol=1e-17)
        expected = np.moveaxis(np.asarray(getattr(J, name)), -1, 0)
        scale = max(np.max(np.abs(expected)), 1e-300)
        np.testing.assert_allclose(np.asarray(getattr(dsol, name)), expected, rtol=0,
                                   atol=1e-11 * scale)


def test_derivative_rows_under_a_batch_of_scenes():
    # A batch of scenes (vmap over the parameters) differentiated in forward mode on a "forward"
    # plan: the derivative-rows rule then sees batched values and falls back to one direction at
    # a time (_pytree.derivative_rows). Each member must match its own unbatched derivative to
    # round-off (1e-11 of the largest entry, as above).
    import dataclasses

    from jaxflow.schemes.projection import solve, solve_jvp

    def scene_of(p):
        return viscous().replace(rheology=jf.ConstantViscosity(p[0]), delta=p[1])
    ps = jnp.asarray([[4e-5, np.deg2rad(26.0)], [5e-5, np.deg2rad(25.8)]])
    plan = dataclasses.replace(jf.plan(scene_of(ps[0]), nz=30, snapshots=(0.2,), t_end=1.2),
                               adjoint="forward")
    tangents = jax.vmap(lambda e: jax.jvp(scene_of, (ps[0],), (e,))[1])(jnp.eye(2))
    batched = jax.vmap(lambda p: solve_jvp(scene_of(p), tangents, plan))(ps)
    reverse = dataclasses.replace(plan, adjoint="reverse")
    for k, p in enumerate(ps):
        J = jax.jacfwd(lambda p: solve(scene_of(p), reverse))(p)
        for name in ("b", "t_stop", "U"):
            expected = np.moveaxis(np.asarray(getattr(J, name)), -1, 0)
            got = np.asarray(getattr(batched[1], name))[k]
            np.testing.assert_allclose(got, expected, rtol=0,
                                       atol=1e-11 * max(np.max(np.abs(expected)), 1e-300))


def test_float32_agrees_with_float64(record_property):
    # Single precision carries ~6e-8 relative error per operation; a random walk over 1.5e4
    # steps on O(1 m/s) velocities moves the interface by ~1e-7 m. The bounds (1e-6 m rms, a
    # hundredth of a cell; 1e-5 relative in t_stop) sit an order above that estimate; measured:
    # about 1e-8 m and 1e-6.
    scene = viscous()
    s64 = jf.simulate(scene, nz=200, interface="continuous")  # the same b in both ("auto"
    s32 = jf.simulate(scene, nz=200, dtype="float32", interface="continuous")  # is by dtype)
    assert s32.b.dtype == jnp.float32 and s32.U.dtype == jnp.float32
    db = rms_on(s64.t, s64.b, np.asarray(s32.t, float), np.asarray(s32.b, float),
                0.9 * float(s64.t_stop))
    dt = abs(float(s32.t_stop) - float(s64.t_stop)) / float(s64.t_stop)
    record_property("float32_rms_b", db)
    record_property("float32_rel_t_stop", dt)
    print(f"float32 vs float64: rms b {db:.2e} m, t_stop {dt:.2e} relative")
    assert db < 1e-6
    assert dt < 1e-5


# ---- gradients -------------------------------------------------------------------------------

GRAD_NZ = 50


@pytest.fixture(scope="module")
def observables_of():
    """Scalars of one projection run as a function of (nu, delta), on one fixed plan."""
    base = viscous()
    plan = jf.plan(base, nz=GRAD_NZ, snapshots=(0.3,))

    @jax.jit
    def scalars(nu, delta):
        sol = jf.simulate(base.replace(rheology=jf.ConstantViscosity(nu), delta=delta), plan=plan)
        return jnp.stack([jnp.mean(sol.b), sol.t_stop, sol.b_min, sol.b[len(sol.b) // 3],
                          jnp.mean(sol.U[0])])

    return scalars, 5e-5, float(base.delta)


def test_forward_and_reverse_mode_agree(observables_of):
    # The same linearisation evaluated in two orders: agreement to accumulated round-off.
    scalars, nu, delta = observables_of
    rev = jax.jacrev(scalars, argnums=(0, 1))(nu, delta)
    fwd = jax.jacfwd(scalars, argnums=(0, 1))(nu, delta)
    for r, f in zip(rev, fwd, strict=True):
        np.testing.assert_allclose(np.asarray(f), np.asarray(r), rtol=1e-10)
        assert np.all(np.isfinite(np.asarray(r)))


@pytest.mark.parametrize("argnum", [0, 1], ids=["nu", "delta"])
def test_gradients_match_central_differences(observables_of, argnum):
    # Step, tolerance and their justification: helpers.assert_matches_central_differences.
    scalars, nu, delta = observables_of
    ad = jax.jacrev(scalars, argnums=argnum)(nu, delta)
    assert_matches_central_differences(scalars, (nu, delta), argnum, ad)


def test_interface_reaches_the_bed_at_24_degrees_with_nu_1e4():
    # Section 4.4 / Figure 10c: for nu = 1e-4 m^2/s at 24 deg the interface reaches the bottom;
    # at 19 deg it stays well above it. b is clipped at the bed, so b_min is exactly 0 there.
    steep = jf.simulate(viscous(24.0, 1e-4), nz=100)
    gentle = jf.simulate(viscous(19.0, 1e-4), nz=100)
    assert float(steep.b_min) == 0.0
    assert float(gentle.b_min) > 0.001


def test_unresolved_parabola_still_tracks_the_interface():
    # For nu = 1e-8 the parabolic zone above the interface (nu alpha1 / S ~ 1e-6 m) is a
    # hundredth of a cell, so eq. (32)'s threshold S dZ^2 / (2 nu) ~ 0.4 m/s would exceed the
    # velocity of moving cells (eq. 32 is then off by centimetres). The capped reconstruction
    # claims an error of about a cell: assert two cells against the exact inviscid b(t).
    scene = viscous(22.0, 1e-8)
    sol = jf.simulate(scene, nz=200)
    exact = np.asarray(jf.analytic.interface(scene.replace(rheology=jf.Inviscid()), sol.t))
    early = np.asarray(sol.t) < 0.9 * float(sol.t_stop)
    assert np.abs(np.asarray(sol.b) - exact)[early].max() < 2 * scene.h / 200


def test_lowest_interface_does_not_depend_on_the_recording_cadence():
    # Issue 15, defect 6: b_min and t_c were taken from the records, so --record-every 1000 gave
    # a minimum below the true one (the parabola through three coarse records) and 20000 gave b0
    # at t = 0 (and ran 60,000 steps, blocks being a multiple of the cadence). b is now
    # reconstructed at every step for the lowest interface, the records only thin the output:
    # the same b_min and t_c to round-off (1e-15 m, 1e-15 s), the same number of steps, and the
    # records equal to b of every step at their steps.
    scene = jf.Scene.from_degrees(22.0, 26.0, rheology=jf.ConstantViscosity(5e-5))
    ref = jf.simulate(scene, nz=200)
    for every in (7, 1000, 20000):
        sol = jf.simulate(scene, nz=200, record_every=every)
        assert sol.plan.n_steps == ref.plan.n_steps
        assert float(sol.b_min) == pytest.approx(float(ref.b_min), abs=1e-15)
        assert float(sol.t_c) == pytest.approx(float(ref.t_c), abs=1e-15)
        np.testing.assert_allclose(np.asarray(sol.b), np.asarray(ref.b)[::every], rtol=0,
                                   atol=1e-15)
        np.testing.assert_allclose(np.asarray(sol.t), np.asarray(ref.t)[::every], rtol=1e-15)


def test_memory_of_many_interface_samples_does_not_scale_with_the_grid():
    # Issue 15, defect 9: every observation time of b was a stored profile, (observations x nz)
    # memory (8.9 GB for a 10^6-row file at nz = 200). b alone at a sample time is now
    # reconstructed inside the block that holds it: XLA's temporary buffers for 2e4 sample times
    # at nz = 200 must stay under the 32 MB that 2e4 stored profile pairs would take (measured
    # about 3 MB), and the samples must equal b interpolated from every step (1e-15 m).
    from jaxflow.schemes import projection

    scene = jf.Scene.from_degrees(22.0, 26.0, rheology=jf.ConstantViscosity(5e-5))
    times = tuple(np.linspace(0.0, 0.7, 20_000))
    plan = jf.plan(scene, nz=200, t_end=0.75, snapshots=(), samples=times, record_every=64,
                   track_lowest=False, interface="continuous")
    compiled = projection.solve.lower(scene, plan).compile()
    assert compiled.memory_analysis().temp_size_in_bytes < 2 * 20_000 * 200 * 8 / 2
    sol = jf.simulate(scene, plan=plan)
    every = jf.simulate(scene, nz=200, t_end=0.75, snapshots=(), interface="continuous")
    expected = np.interp(times, np.asarray(every.t), np.asarray(every.b))
    np.testing.assert_allclose(np.asarray(sol.sample_b), expected, rtol=0, atol=1e-15)


def test_a_data_file_too_large_is_refused_before_it_is_read(tmp_path):
    from jaxflow.calibrate.tomlcheck import MAX_BYTES, read_text

    big = tmp_path / "b.csv"
    with open(big, "wb") as f:  # sparse: no disk space is used
        f.truncate(MAX_BYTES + 1)
    with pytest.raises(ValueError, match="more than a data file may hold"):
        read_text(big)


def test_interface_auto_takes_the_momentum_balance_only_where_it_holds():
    # interface = "auto", the default: the momentum balance where S is one number (constant in
    # depth and in time) and the dtype float64, with or without b of every step (track_lowest);
    # the reconstruction otherwise
    scene = jf.Scene.from_degrees(22.0, 26.0, rheology=jf.ConstantViscosity(5e-5))
    assert jf.plan(scene, nz=20).interface == "momentum"
    assert jf.plan(scene, nz=20, interface="continuous").interface == "continuous"
    assert jf.plan(scene, nz=20, interface="auto", dtype="float32").interface == "continuous"
    assert jf.plan(scene, nz=20, track_lowest=False).interface == "momentum"
    walls = scene.replace(source=jf.Friction() + jf.SideWalls(mu_w=0.3, width=0.2))
    assert jf.plan(walls, nz=20, interface="auto").interface == "continuous"
    front = scene.replace(source=jf.Friction() + jf.FrontPassage(amplitude=0.125, decay=0.2))
    assert jf.plan(front, nz=20, interface="auto").interface == "continuous"
    mi = jf.plan(scene, nz=20, interface="auto", scheme="moving-interface")
    assert mi.interface == "tracked"


def test_the_momentum_interface_is_h_from_the_stop_on():
    # b of the momentum balance at a step's end is the mean of the two steps around it, so the
    # step that holds the stop pulls it below h; from t_stop on the layer is at rest for good and
    # b = h exactly, in the records and in samples (the reconstruction gives h there by itself).
    scene = jf.Scene.from_degrees(22.0, 26.0, rheology=jf.ConstantViscosity(5e-5))
    sol = jf.simulate(scene, nz=50, interface="momentum", samples=(0.7, 0.9))
    t, b, t_stop = np.asarray(sol.t), np.asarray(sol.b), float(sol.t_stop)
    assert 0.7 < t_stop < 0.9
    after = t >= t_stop
    assert after.any() and np.all(b[after] == float(scene.h))
    assert np.all(b[~after] < float(scene.h))
    assert float(sol.sample_b[1]) == float(scene.h) and float(sol.sample_b[0]) < float(scene.h)


def test_the_momentum_interface_needs_no_record_of_every_step():
    # The momentum b comes from M after every step, which the blocks hand out whether or not
    # they also reconstruct b at every step (track_lowest, for t_c and b_min): a calibration's
    # plan (track_lowest = False) samples the same b. Same nz and record_every, so the same
    # blocks and steps: equal to round-off in the order of the sums (1e-15 m, 5e-14 of h).
    scene = jf.Scene.from_degrees(22.0, 26.0, rheology=jf.ConstantViscosity(5e-5))
    times = (0.0, 0.05, 0.3, 0.61, 0.9)
    runs = [jf.simulate(scene, nz=50, samples=times, track_lowest=lowest)
            for lowest in (True, False)]
    assert [r.plan.interface for r in runs] == ["momentum", "momentum"]
    assert runs[0].plan.dt == runs[1].plan.dt
    np.testing.assert_allclose(np.asarray(runs[1].sample_b), np.asarray(runs[0].sample_b),
                               rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.asarray(runs[1].b), np.asarray(runs[0].b), rtol=0, atol=1e-15)
    assert float(runs[1].sample_b[-1]) == float(scene.h)  # past the stop
