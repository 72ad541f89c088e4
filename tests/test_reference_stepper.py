"""The jitted projection scheme against a plain NumPy loop of eqs. (29), (30) and the ghosts.

An independent, obviously-correct implementation: any slip in the scan (an off-by-one in time, a
ghost value, the snapshot bookkeeping, the stop location) shows up as a difference far above the
round-off of a few hundred steps (~1e-15 m/s).
"""

import numpy as np
import pytest

import jaxflow as jf
from jaxflow.schemes.projection import stop_span


def extrapolated_stop(n, dt, maxima, last, span):
    """The stop from max U of the last moving profiles (steps ..n). First the real root in
    [0, 2] steps after t_n of the cubic through the last four (numpy's polyfit and roots),
    nearest the linear estimate between max U^n and the step's pre-projection maximum ``last``
    (that linear estimate itself when fewer than four moving profiles exist); then, once
    span + 4 exist, the r in [-2, 2] at which the quadratic fitted to them by numpy's weighted
    polyfit, weights (4 x (1 + x))^2, x = (s - r) / span, on r - span < s < r, vanishes at
    s = r: located by bracketing on a grid of r and bisection."""
    linear = maxima[-1] / (maxima[-1] - last)
    if n < 3:
        return (n + linear) * dt
    cubic = np.polyfit([-3.0, -2.0, -1.0, 0.0], maxima[-4:], 3)
    roots = [r.real for r in np.roots(cubic) if abs(r.imag) < 1e-12 and 0.0 <= r.real <= 2.0]
    s = min(roots, key=lambda r: abs(r - linear)) if roots else linear
    q = span + 4
    if n < q - 1:
        return (n + s) * dt
    nodes = np.arange(1 - q, 1, dtype=float)

    def at_root(r):
        x = (nodes - r) / span
        inside = (x > -1.0) & (x < 0.0)
        fit = np.polyfit(x[inside], np.asarray(maxima[-q:])[inside], 2,
                         w=np.abs(4.0 * x[inside] * (1.0 + x[inside])))  # polyfit squares w
        return fit[-1]
    grid = np.linspace(-2.0, 2.0, 401)
    values = np.array([at_root(r) for r in grid])
    brackets = [k for k in range(400) if values[k] > 0.0 >= values[k + 1]]
    lo, hi = grid[min(brackets, key=lambda k: abs(grid[k] - linear))], None
    hi = lo + 0.01
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if at_root(mid) > 0.0 else (lo, mid)
    return (n + 0.5 * (lo + hi)) * dt


def numpy_projection(U0, h, nu, S, dt, n_steps, span):
    nz = U0.size
    dz = h / nz
    U = U0.copy()
    history = [U.copy()]
    maxima = []
    t_stop = np.inf
    for n in range(n_steps):
        maxima.append(U.max())
        ghost = np.concatenate([[-U[0]], U, [U[-1]]])  # U_0 = -U_1, U_{nz+1} = U_nz
        half = U + dt * (nu * (ghost[2:] - 2 * U + ghost[:-2]) / dz**2 - S)
        if np.isinf(t_stop) and U.max() > 0 and half.max() <= 0:
            t_stop = extrapolated_stop(n, dt, maxima, half.max(), span)
        U = np.maximum(half, 0.0)
        history.append(U.copy())
    return np.array(history), t_stop


@pytest.mark.parametrize("theta", [19.0, 24.0])
def test_projection_matches_a_numpy_loop(theta):
    scene = jf.Scene.from_degrees(theta, 26.0, rheology=jf.ConstantViscosity(1e-4))
    base = jf.plan(scene, nz=16)
    last = int(base.t_end // base.dt)  # the last step at or before t_end
    steps = (0, 7, 8, last // 3, last - 1, last)
    times = tuple(k * base.dt for k in steps) + ((7.25) * base.dt,)
    plan = jf.plan(scene, nz=16, snapshots=times)
    assert plan.n_steps == base.n_steps and plan.dt == base.dt
    sol = jf.simulate(scene, plan=plan)
    U0 = np.asarray(scene.initial_velocity(sol.Z))
    history, t_stop = numpy_projection(U0, 0.02, 1e-4, float(scene.source_term), plan.dt,
                                       plan.n_steps, stop_span(plan))
    expected = np.array([history[k] for k in steps] + [0.75 * history[7] + 0.25 * history[8]])
    np.testing.assert_allclose(np.asarray(sol.U), expected, rtol=1e-12, atol=1e-14)
    assert np.isfinite(t_stop)
    # the same root found two ways (weighted polyfit and bisection here, a fixed point of the
    # normal equations and a Newton step there): agreeing to round-off
    assert float(sol.t_stop) == pytest.approx(t_stop, rel=1e-12)
