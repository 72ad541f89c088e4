"""Derivatives that converge with the grid (issue 16): the AD derivative of the stopping time
against the derivative of a smooth fit to its values over a window of nu.

The method is that of benchmarks/derivatives.py (its report: docs/derivatives.md), on fewer
points and coarser grids so that it runs in seconds.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflow as jf
from jaxflow.convergence import fitted_order
from jaxflow.observables import dense_crossing, locate_crossing, smooth_crossing

NU = 5e-5  # m^2/s
POINTS = 41


def derivative_errors(nz, of_solution=lambda sol: (sol.t_stop,), t_end=1.0):
    """rms of (AD - reference) / mean |reference| of the derivatives of ``of_solution`` (a tuple
    of values) with respect to nu over nu +-5%, on a fixed grid; each reference is the
    derivative of a quartic fitted to its 41 values."""
    scene = jf.Scene.from_degrees(22.0)

    def of(nu):
        return scene.replace(rheology=jf.ConstantViscosity(nu))
    # b reconstructed from U, which of_solution may compare with the momentum balance's t_c, b_min
    plan = jf.plan(of(1.05 * NU), nz=nz, t_end=t_end, interface="continuous")
    nus = NU * (1.0 + np.linspace(-0.05, 0.05, POINTS))

    def values(nu):
        return jnp.stack(of_solution(jf.simulate(of(nu), plan=plan)))
    v, g = map(np.asarray, jax.jit(jax.vmap(lambda nu: (values(nu), jax.jacfwd(values)(nu))))(
        jnp.asarray(nus)))
    x = (nus - NU) / (0.05 * NU)
    errors = []
    for vj, gj in zip(v.T, g.T, strict=True):
        ref = np.polyval(np.polyder(np.polyfit(x, vj, 4)), x) / (0.05 * NU)
        errors.append(float(np.sqrt(np.mean(((gj - ref) / np.mean(np.abs(ref))) ** 2))))
    return errors


def stop_derivative_error(nz):
    return derivative_errors(nz)[0]


def test_the_stopping_time_derivative_converges():
    sizes = (50, 100, 200)
    errors = [stop_derivative_error(nz) for nz in sizes]
    # Measured 0.099%, 0.033%, 0.011%, fitted order 1.6 (the cubic through the last four maxima
    # gave 0.13%, 0.087%, 0.051%, order 0.6; linear interpolation inside the step 3-5% at every
    # nz). The bound is the 0.5% at nz = 200, here asked of nz = 50 already, and the
    # issue's fitted order >= 1: a derivative error that stops decreasing with the grid fails.
    assert errors[0] < 5e-3
    assert fitted_order(sizes, errors) >= 1.0, errors


def test_dense_crossing_is_exact_for_a_cubic_and_continuous_across_steps():
    def m(t):  # a falling cubic, root at t = 0.7
        return (0.7 - t) * (1.0 + 0.3 * t + 0.5 * t * t)
    dt = 0.05
    for t0 in (0.66, 0.68, 0.695):  # the root in the step (t0, t0 + dt)
        samples = jnp.asarray([m(t0 + k * dt) for k in (-3, -2, -1, 0, 1)])
        # four samples at the nodes -3..0 determine the cubic: the root to round-off
        assert float(dense_crossing(t0, dt, samples)) == pytest.approx(0.7, abs=1e-12)
    # without four moving samples: the linear estimate between the last two
    samples = jnp.asarray([1.0, 1.0, 1.0, 0.2, -0.2])
    assert float(dense_crossing(0.0, 1.0, samples, valid=False)) == pytest.approx(
        float(locate_crossing(0.0, 1.0, 0.2, -0.2)), abs=1e-15)


def test_smooth_crossing_is_exact_for_a_quadratic_and_continuous_across_steps():
    span, dt = 16, 0.01
    q = span + 4  # moving samples, as the projection scheme keeps them

    def located(f, tau, off=0.0):  # the stop of samples f(t - tau) at t = k dt, f falling
        n = int(np.floor(tau / dt))  # through 0 at 0; the last moving sample at n dt <= tau
        samples = jnp.asarray(f(np.arange(n - q + 1, n + 2) * dt - tau))
        dense = float(dense_crossing(n * dt, dt, samples[-5:]))
        # the fit starts from the cubic's root (``off`` steps away from it here)
        return float(smooth_crossing(n * dt, dt, samples, span, fallback=dense + off * dt)), dense
    # a quadratic is its own weighted least-squares fit: the root to round-off, from a start
    # a third of a step away
    assert located(lambda x: -x * (1.0 + 2.0 * x), 0.5033, off=0.3)[0] == pytest.approx(
        0.5033, abs=1e-14)

    # A falling function that is no polynomial, its root passing a sample time (0.5): the
    # cubic's stencil moves by one sample and its estimate jumps by 2.6e-5 steps (measured);
    # the fit's samples carry the same weights on both sides, except the one at the stop's own
    # step, whose weight (4 x (1 + x))^2 at x = -bias / span is 6e-6 here (the fit's bias,
    # 0.0095 steps): measured 2.2e-7 steps. Bound: 1e-6 steps, a twenty-fifth of the cubic's.
    def f(x):
        return -x * (1.0 + 0.8 * np.sin(2.0 * x) + 0.3 * x)
    eps = 1e-9
    before, after = located(f, 0.5 - eps), located(f, 0.5 + eps)
    smooth_jump = (after[0] - before[0] - 2 * eps) / dt
    dense_jump = (after[1] - before[1] - 2 * eps) / dt
    assert abs(smooth_jump) < 1e-6 < abs(dense_jump)
    # without its samples (valid False), the fallback
    samples = jnp.asarray(f(np.arange(-q + 1, 2) * dt - 0.005))
    assert float(smooth_crossing(0.0, dt, samples, span, fallback=-1.0, valid=False)) == -1.0


def test_the_lowest_interface_moves_on_continuously_when_it_reaches_the_bed():
    # 24 deg, nz = 100: b_min reaches the bed at nu ~ 6.39e-5. Once, t_c jumped there from the
    # vertex (0.301 s) to the first sample on the bed (0.251 s) and then moved in whole steps
    # (derivative 0); it is now the middle of the time on the bed, located continuously
    # (observables.lowest_of_balance: the momentum interface goes on below 0 on the bed).
    def of(nu):
        return jf.Scene.from_degrees(24.0, rheology=jf.ConstantViscosity(nu))
    plan = jf.plan(of(7e-5), nz=100)
    nus = np.linspace(6.3e-5, 6.7e-5, 21)

    def lowest(nu):
        sol = jf.simulate(of(nu), plan=plan)
        return sol.t_c, sol.b_min
    (t_c, b_min), (g, _) = map(lambda x: tuple(map(np.asarray, x)), jax.jit(jax.vmap(
        lambda nu: (lowest(nu), jax.jacfwd(lowest)(nu))))(jnp.asarray(nus)))
    bed = b_min == 0.0
    assert bed.any() and (~bed).any() and np.all(np.diff(bed.astype(int)) >= 0)
    steps = np.abs(np.diff(t_c))
    # no jump: the step across the threshold is no larger than 2x the largest step on the bed
    # side (measured 1.3 ms against 0.97 ms; the old jump was 50 ms)
    assert steps.max() <= 2.0 * steps[bed[1:] & bed[:-1]].max()
    # on the bed the derivative is the slope of the values (central differences of the series,
    # step 2e-7: measured within 5%; 10% allows for the curvature over the step)
    inner = np.flatnonzero(bed[1:-1] & bed[:-2]) + 1
    central = (t_c[inner + 1] - t_c[inner - 1]) / (nus[inner + 1] - nus[inner - 1])
    np.testing.assert_allclose(g[inner], central, rtol=0.1)
    assert np.all(g[inner] > 1e3)  # s per m^2/s: the bed time moves, it is not stuck at a sample


def test_the_lowest_interface_from_the_momentum_balance_has_a_closer_derivative():
    # d b_min/d nu at 22 deg, nz = 200: from the momentum interface of every step (what a
    # Solution reports) against the same runs' reconstructed b (observables.lowest_interface of
    # the records, every step here). Measured over these 41 points: 3.1% against 12.7% (at
    # nz = 100, 3.7% against 7.8%); over 61 points (docs/derivatives.md) 3.1% against 12.9% at
    # nz = 200 and 1.6% against 13.0% at 400, so neither converges with the grid (the momentum
    # interface steps by about 0.01 cell at each cell face the interface crosses, and the
    # lowest interface lingers near one). The bound asks for at least a halving.
    from jaxflow.observables import lowest_interface

    def both(sol):
        assert sol.plan.record_every == 1
        return sol.b_min, lowest_interface(sol.t, sol.b)[1]
    momentum, reconstructed = derivative_errors(200, both)
    assert momentum < 0.5 * reconstructed, (momentum, reconstructed)


def windowed_b_derivative_error(nz, cells=3.0, method="momentum", points=None, model=False):
    """rms relative error of d b(0.3 s)/d nu over +-1.5 cells of interface travel, for b plain
    (sample_b) and averaged over a Hann window of +-``cells`` cells of travel
    (observables.WindowedInterface, ``method``; ``model``: the widths chosen by the model's own
    b, as a campaign's, within 0.15 s); the reference is the derivative of a cubic fitted to 41
    values. Returns (plain, windowed, windowed b - plain b at nu = NU in cells)."""
    from jaxflow.observables import WindowedInterface

    scene = jf.Scene.from_degrees(22.0)

    def of(nu):
        return scene.replace(rheology=jf.ConstantViscosity(nu))
    dz = float(scene.h) / nz
    speed = 0.0098  # m/s: db/dt at 0.3 s (fitted to the records of an nz = 50..400 run)
    if model:
        obs = WindowedInterface((0.3,), "bw", half_width=0.15, travel=cells * dz)
    else:
        obs = WindowedInterface((0.3,), "bw", half_width=cells * dz / speed, points=points,
                                method=method)
    # plain: b reconstructed from U, the pointwise b whose wiggle the windows remove
    plan = jf.plan(of(1.2 * NU), nz=nz, t_end=0.5, samples=(0.3,), observe=(obs,),
                   interface="continuous")

    def both(nu):
        sol = jf.simulate(of(nu), plan=plan)
        return jnp.stack([sol.sample_b[0], sol.observed["bw"][0]])
    slope = abs(float(jax.jacfwd(both)(NU)[0]))
    half = 1.5 * dz / slope
    nus = NU + np.linspace(-half, half, POINTS)
    v = np.asarray(jax.jit(jax.vmap(both))(jnp.asarray(nus)))
    g = np.asarray(jax.jit(jax.vmap(jax.jacfwd(both)))(jnp.asarray(nus)))
    x = (nus - NU) / half
    errors = []
    for k in range(2):
        ref = np.polyval(np.polyder(np.polyfit(x, v[:, k], 3)), x) / half
        errors.append(float(np.sqrt(np.mean(((g[:, k] - ref) / np.mean(np.abs(ref))) ** 2))))
    middle = POINTS // 2
    return errors[0], errors[1], float(v[middle, 1] - v[middle, 0]) / dz


def test_the_reconstruction_mean_needs_its_97_nodes():
    # WindowedInterface's default nodes for the mean of the reconstructed b
    # (observables.WINDOW_POINTS["profile"]): that b wiggles at each cell the interface crosses
    # and the mean must resolve it. Measured at nz = 100, b at 0.2, 0.3, 0.5 s (22 deg,
    # nu = 5e-5): the derivative with 25 nodes differs from that with 97 by 0.75% at 0.3 s.
    # Bound: more than 0.3%, so that the default stays justified. The momentum mean takes no
    # nodes on the projection scheme (every step, WindowedInterface.of_steps): its two node
    # counts give the same numbers to round-off (1e-15 m).
    from jaxflow.observables import WINDOW_POINTS, WindowedInterface

    assert WindowedInterface((0.3,), "w", half_width=0.01, method="profile").points == \
        WINDOW_POINTS["profile"]
    scene = jf.Scene.from_degrees(22.0)
    dz = float(scene.h) / 100

    def of(nu):
        return scene.replace(rheology=jf.ConstantViscosity(nu))
    spread = {}
    for method, cells in (("momentum", 1.5), ("profile", 3.0)):
        obs = tuple(WindowedInterface((0.2, 0.3, 0.5), f"w{n}", half_width=cells * dz / 0.0098,
                                      points=n, method=method) for n in (25, 97))
        plan = jf.plan(of(6e-5), nz=100, t_end=0.6, observe=obs)

        def both(nu, plan=plan):
            sol = jf.simulate(of(nu), plan=plan)
            return jnp.stack([sol.observed["w25"], sol.observed["w97"]])
        v, g = np.asarray(both(NU)), np.asarray(jax.jacfwd(both)(NU))
        spread[method] = (np.max(np.abs(v[0] - v[1])), np.max(np.abs(g[0] - g[1]) / np.abs(g[1])))
    assert spread["momentum"][0] < 1e-15 and spread["momentum"][1] < 1e-12, spread
    assert spread["profile"][1] > 3e-3, spread


def test_a_window_near_the_end_of_the_run_extends_the_run():
    # A window around t_end reaches past it: the plan runs on to its end (WindowedInterface.reach)
    # instead of taking M as constant past the run, which gave b = h there and a mean off by 38
    # cells (b 0.0122 m against 0.0046 m, nz = 100, +-1.5 cells). With the run extended, the mean
    # at t = t_end = 0.3 s is measured within 2e-4 cell of that of a run to 0.5 s (the fixed
    # grids' steps differ); bound 0.01 cell.
    from jaxflow.observables import WindowedInterface

    scene = jf.Scene.from_degrees(22.0, rheology=jf.ConstantViscosity(NU))
    dz = float(scene.h) / 100
    obs = WindowedInterface((0.3,), "bw", half_width=1.5 * dz / 0.0098)
    short = jf.plan(scene, nz=100, t_end=0.3, observe=(obs,))
    assert short.t_end >= obs.reach() > 0.3
    means = [float(jf.simulate(scene, plan=jf.plan(scene, nz=100, t_end=t, observe=(obs,)))
                   .observed["bw"][0]) for t in (0.3, 0.5)]
    assert abs(means[0] - means[1]) < 0.01 * dz, means


@pytest.mark.parametrize("method", ["momentum", "profile"])
def test_a_window_of_a_few_cells_removes_the_interface_wiggle_from_the_derivative(method):
    # The plain b(0.3 s) derivative wiggles each time the interface crosses a cell: measured
    # 6.3% and 6.8% rms at nz = 50 and 100, at every nz alike (docs/derivatives.md). Averaged
    # over +-3 cells of travel it is measured 0.19% and 0.11% (b of the profile, 97 nodes) and
    # 0.065% at nz = 100 (b of the momentum balance, every step). Bounds: the 1% for the
    # windowed derivative; 3% for the plain one, so that the test fails if the wiggle the window
    # removes is no longer there to remove (the test would then prove nothing). The window's bias
    # (0.13 half_width^2 b'') is measured 0.06 and 0.04 cell: bound 0.2 cell.
    for nz in (50, 100):
        plain, windowed, bias = windowed_b_derivative_error(nz, method=method)
        assert windowed < 1e-2, (nz, windowed)
        assert plain > 3e-2, (nz, plain)
        assert abs(bias) < 0.2, (nz, bias)


def test_the_momentum_b_derivative_error_falls_with_the_grid():
    # b(0.3 s) of the momentum balance over +-1.5 cells of travel, each width chosen by the
    # model's own b (WindowedInterface(travel=...), a campaign's default): the rms error of its
    # nu derivative is measured 0.27%, 0.097%, 0.040% at nz = 50, 100, 200 (0.22, 0.091, 0.029%
    # with the width fixed at the measured speed, fitted order 1.48 to nz = 800,
    # docs/derivatives.md); b of the profile over +-3 cells stalls at about 0.1% (order 0.11),
    # and so does the plain b at 6-9%. The test fails if the error stops falling: fitted order
    # >= 1 over nz = 50, 100, 200 (the bound), each below the 1%.
    from jaxflow.convergence import fitted_order

    sizes = (50, 100, 200)
    errors = [windowed_b_derivative_error(nz, cells=1.5, model=True)[1] for nz in sizes]
    assert max(errors) < 1e-2, errors
    order = fitted_order(np.asarray(sizes, float), np.asarray(errors))
    assert order >= 1.0, (order, errors)


def test_the_momentum_window_is_exact_where_the_momentum_is_quadratic_in_time():
    # combine() (the nodes of a scheme without steps) and of_steps() (every step of the
    # projection scheme), on values made by hand: M(t) = M0 - S (h - b0) t + S v t^2 / 2 is the
    # momentum of an interface b = b0 + v t under a constant S (dM/dt = -S (h - b)); a midpoint
    # difference of a quadratic is its exact derivative, and a symmetric weight leaves the
    # linear b unchanged, so the nodes give b(t) to round-off (1e-15 m), the window shortened
    # at t = 0.01 s and b0 at t = 0. of_steps (under jit, the step traced as on an adaptive
    # plan): the steps' midpoints are not placed symmetrically about t, so their weights'
    # centroid is off t by a little: measured 1.1e-9 m (0.2 ppm of b) with 10 to 50 steps per
    # half-width; bound 1e-8 m, 5e-5 cell at nz = 100. A window narrower than half a step
    # interpolates the b of the two steps around t linearly: exact for a linear b (1e-15 m). A
    # source varying in depth is refused.
    from jaxflow.observables import WindowedInterface

    scene = jf.Scene.from_degrees(22.0)
    S, h, b0, v = float(scene.source_term), float(scene.h), float(scene.b0), 0.01
    times = (0.0, 0.01, 0.2, 0.5)

    def momentum(t):
        return 1e-3 - S * (h - b0) * t + 0.5 * S * v * t**2
    expected = b0 + v * np.asarray(times)
    obs = WindowedInterface(times, "bw", half_width=0.05, points=9)
    with jax.enable_x64(True):
        got = np.asarray(obs.combine(jnp.asarray(momentum(np.asarray(obs.nodes())) / h), scene))
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-15)
        for half, dt, tolerance in ((0.05, 1e-3, 1e-8), (0.05, 7.3e-4, 1e-8),
                                    (2e-4, 1e-3, 1e-15)):
            window = WindowedInterface(times, "bw", half_width=half)
            M = jnp.asarray(momentum(np.arange(801) * dt))
            got = jax.jit(lambda M, dt, w=window, low=0.9 * dt: w.of_steps(M, dt, low, scene))(
                M, dt)
            np.testing.assert_allclose(np.asarray(got), expected, rtol=0, atol=tolerance)
    walls = scene.replace(source=jf.SideWalls(mu_w=0.1, width=0.1))
    with pytest.raises(ValueError, match="method = 'profile'"):
        obs.combine(jnp.asarray(momentum(np.asarray(obs.nodes())) / h), walls)
    with pytest.raises(ValueError, match="method = 'profile'"):
        jf.simulate(walls, plan=jf.plan(walls, nz=50, t_end=0.6, observe=(obs,)))


def test_the_interface_near_the_stop_is_within_a_cell():
    # The last 2% of the default run (22 deg, nu = 5e-5), 39 times: b of the momentum balance
    # over +-1.5 cells of travel, against the same at nz = 800. Measured against nz = 1600:
    # 0.67 and 0.37 cell at nz = 50 and 100 (the reconstruction's sample_b: 3.6 and 3.7 cells;
    # docs/derivatives.md). Bounds: the one cell, and the error in cells falling with
    # the grid (order about 1.1 measured: nz = 100 below 0.7 times nz = 50).
    from jaxflow.observables import WindowedInterface

    scene = jf.Scene.from_degrees(22.0, rheology=jf.ConstantViscosity(NU))
    h = float(scene.h)
    reference = jf.simulate(scene, nz=800, t_end=1.0)
    times = tuple(np.linspace(0.98, 0.999, 39) * float(reference.t_stop))
    probe = jf.simulate(scene, nz=800, t_end=1.0, samples=times)
    speed = np.abs(np.gradient(np.asarray(probe.sample_b), np.asarray(times)))

    def momentum_b(nz):
        obs = WindowedInterface(times, "bw", half_width=tuple(1.5 * (h / nz) / speed))
        plan = jf.plan(scene, nz=nz, t_end=1.0, observe=(obs,))
        return np.asarray(jf.simulate(scene, plan=plan).observed["bw"])

    truth = momentum_b(800)
    cells = [np.max(np.abs(momentum_b(nz) - truth)) * nz / h for nz in (50, 100)]
    assert max(cells) < 1.0, cells
    assert cells[1] < 0.7 * cells[0], cells


def test_the_momentum_interface_is_within_a_cell_up_to_the_stop():
    # plan(interface="momentum"): the records (and sample_b) are b of the momentum balance of
    # each step. Against the same at nz = 800, measured in cells of each grid: the last 2% of the
    # run 0.80 and 0.35 cell at nz = 50 and 100 (the reconstruction: 3.59 and 3.68), and over
    # [0, 0.9 t_stop] an rms of 0.034 and 0.024 cell (the reconstruction: 0.126 and 0.072).
    # Bounds: the one cell near the stop; elsewhere no worse than the reconstruction
    # (measured: a quarter to a third of it), and the error near the stop falling with the grid
    # (measured ratio 0.44: bound 0.7, as above).
    scene = jf.Scene.from_degrees(22.0, rheology=jf.ConstantViscosity(NU))
    h = float(scene.h)
    t_stop = float(jf.simulate(scene, nz=800, t_end=1.0, interface="momentum").t_stop)
    late = np.linspace(0.98, 0.999, 39) * t_stop
    early = np.linspace(0.0, 0.9, 100) * t_stop
    times = (*late, *early)

    def b(nz, interface):
        return np.asarray(jf.simulate(scene, nz=nz, t_end=1.0, samples=times,
                                      interface=interface).sample_b)

    truth = b(800, "momentum")
    near, rms = {}, {}
    for interface in ("momentum", "continuous"):
        for nz in (50, 100):
            cells = (b(nz, interface) - truth) * nz / h
            near[interface, nz] = float(np.max(np.abs(cells[:39])))
            rms[interface, nz] = float(np.sqrt(np.mean(cells[39:] ** 2)))
    assert max(near["momentum", 50], near["momentum", 100]) < 1.0, near
    assert near["momentum", 100] < 0.7 * near["momentum", 50], near
    assert all(rms["momentum", nz] <= rms["continuous", nz] for nz in (50, 100)), rms
    sol = jf.simulate(scene, nz=50, interface="momentum", snapshots=(0.0, 0.3))
    assert float(sol.b[0]) == float(scene.b0) and float(sol.snapshot_b[0]) == float(scene.b0)
    assert np.all((np.asarray(sol.b) >= 0.0) & (np.asarray(sol.b) <= h))
    walls = scene.replace(source=jf.Friction() + jf.SideWalls(mu_w=0.3, width=0.2))
    with pytest.raises(ValueError, match="interface = 'momentum' needs a source constant"):
        jf.plan(walls, nz=50, interface="momentum")


def test_the_model_chooses_each_window_from_its_own_b():
    # M of every step made from an exact parabola b(t) = 4 mm + c (t - 0.31 s)^2 through the
    # balance M_{k+1} - M_k = S dt (b(t_{k+1/2}) - h). Its windows span more than MODEL_POINTS
    # steps, so the fits of the width rule (WindowedInterface._model_widths) and the mean take
    # b between MODEL_NODES nodes that move with each window (observables._node_intervals): b
    # over each interval is the parabola at its midpoint plus a constant c (interval)^2 / 12, so
    # the weighted quadratic fits are exact, and each window's mean less b(t) is c w^2 times the
    # nodes' variance of the Hann weight, 7e-5 above HANN_VARIANCE (the steps' own midpoints
    # add c dt^2 / 12, 1e-6 of it here). That gives the width w each window took, against the
    # rule's closed form 1/w^2 = (b'/travel)^2 + HANN_VARIANCE |b''| / (2 bias) +
    # 1/(w_max^2 - (3 dt)^2), then w^2 + (3 dt)^2 (rtol 1e-3, below each term's share: the
    # floor's 1/w_max^2 moves w by 0.8-10% away from the vertex; the curvature's e, 1e-3 of the
    # cap's, by 1e-9). Where b moves the window is travel / |b'| wide, and it never biases b by
    # more than ``bias`` (to the nodes' 7e-5).
    import math

    from jaxflow.observables import HANN_VARIANCE, WindowedInterface

    scene = jf.Scene.from_degrees(22.0, 26.0)
    h, S, c, dt = float(scene.h), float(scene.source_term), 0.02, 1e-5
    mid = (np.arange(80000) + 0.5) * dt
    M = np.concatenate([[0.0], np.cumsum(S * dt * (0.004 + c * (mid - 0.31) ** 2 - h))])
    times = (0.05, 0.12, 0.2, 0.27, 0.31, 0.35, 0.45, 0.6, 0.65, 0.7)
    travel, bias, widest = 1e-4, 1e-4, 0.05
    obs = WindowedInterface(times, "w", half_width=widest, travel=travel, bias=bias)
    assert obs.stride(math.ceil(2.0 * widest / dt) + 2) > 1  # the path of the nodes
    with jax.enable_x64(True):
        mean = np.asarray(obs.of_steps(jnp.asarray(M), dt, dt, scene))
    t = np.asarray(times)
    seen = mean - (0.004 + c * (t - 0.31) ** 2)
    assert np.all(seen <= bias * (1 + 1e-4)), seen / bias
    step = dt
    width = np.sqrt(seen / c / HANN_VARIANCE)
    slope = 2.0 * c * (t - 0.31)
    inverse = ((slope / travel) ** 2 + HANN_VARIANCE * 2.0 * c / (2.0 * bias)
               + 1.0 / (np.minimum(widest, t) ** 2 - (3 * step) ** 2))
    np.testing.assert_allclose(width, np.sqrt(1.0 / inverse + (3 * step) ** 2), rtol=1e-3)
    # where the travel term exceeds 25 times the other two, w = travel / |b'| to 1/50 (and the
    # (3 dt)^2): rtol 0.025
    others = HANN_VARIANCE * c / bias + 1.0 / np.minimum(widest, t) ** 2
    moving = (slope / travel) ** 2 > 25.0 * others
    assert moving.sum() >= 3
    np.testing.assert_allclose(width[moving], travel / np.abs(slope[moving]), rtol=0.025)


def test_a_windowed_interface_is_the_weighted_mean_of_b():
    # Exact scheme, linear profile, inviscid: b(t) = b0 + S t / alpha is linear in t until the
    # stop, and a symmetric weight leaves a linear function unchanged, so the windowed b equals
    # b itself to round-off (1e-15 m); the window is shortened at t = 0.01 s (its half-width
    # there is 0.01 s), and at t = 0 it is b0.
    from jaxflow import analytic
    from jaxflow.observables import WindowedInterface

    scene = jf.Scene.from_degrees(22.0, rheology=jf.Inviscid())
    times = (0.0, 0.01, 0.2, 0.5)
    obs = WindowedInterface(times, "bw", half_width=0.05, points=9, method="profile")
    sol = jf.simulate(scene, plan=jf.plan(scene, observe=(obs,), t_end=1.0))
    expected = np.asarray(analytic.interface(scene, jnp.asarray(times)))
    np.testing.assert_allclose(np.asarray(sol.observed["bw"]), expected, rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="half_width = 0.0 s"):
        WindowedInterface(times, "bw", half_width=0.0)
    with pytest.raises(ValueError, match="points = 4"):
        WindowedInterface(times, "bw", half_width=0.01, points=4)
    with pytest.raises(ValueError, match="method = 'spline'"):
        WindowedInterface(times, "bw", half_width=0.01, method="spline")
