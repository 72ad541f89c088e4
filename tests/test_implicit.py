"""The implicit projection step: an exact obstacle solve, its convergence in dt, its gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_matches_central_differences, fitted_order, rms_on

import jaxflow as jf
from jaxflow.schemes.projection import Aux, implicit_pivots, implicit_step


def obstacle_matrix(r, nz):
    """M = I - r D2 with the ghosts U_0 = -U_1, U_{nz+1} = U_nz (dense, for the reference)."""
    M = np.diag(np.full(nz, 1.0 + 2.0 * r)) - r * (np.eye(nz, k=1) + np.eye(nz, k=-1))
    M[0, 0] += r
    M[-1, -1] -= r
    return M


def primal_dual_active_set(M, f, iterations=200):
    """Reference solver of U >= 0, MU - f >= 0, U.(MU - f) = 0 making no assumption on the contact
    set (it converges in finitely many steps for an M-matrix)."""
    n = len(f)
    active = np.zeros(n, bool)
    for _ in range(iterations):
        A = M.copy()
        rhs = f.copy()
        A[active] = np.eye(n)[active]
        rhs[active] = 0.0
        U = np.linalg.solve(A, rhs)
        lam = M @ U - f
        new = np.where(active, lam > 0.0, U <= 0.0)
        if np.array_equal(new, active):
            return U
        active = new
    raise AssertionError("reference obstacle solver did not converge")


@pytest.mark.parametrize("r", [1e-2, 1.0, 1e2, 1e4])
def test_obstacle_solve_is_exact(r):
    # Random nondecreasing profiles with a static bottom (the only kind the scheme produces):
    # the Brennan-Schwartz sweeps must give the unique solution of the obstacle problem. Tolerance
    # 1e-10 relative to max U: the recurrences lose a few digits for r = 1e4 (pivots ~ sqrt(r)),
    # far above round-off yet far below any discretisation error.
    rng = np.random.default_rng(20261213)
    nz, dz, dt = 60, 1e-3, 1.0
    scene = jf.Scene.from_degrees(22.0, 26.0, h=nz * dz, rheology=jf.ConstantViscosity(
        r * dz**2 / dt))
    S = float(scene.source_term)
    r_ = jnp.asarray(r)
    aux = Aux(dt=jnp.asarray(dt), dz=dz, depth=None, Z=None, S=jnp.asarray(S),
              implicit=(r_, *implicit_pivots(r_, nz, jnp.float64)))
    M = obstacle_matrix(r, nz)
    for _ in range(5):
        U = np.cumsum(np.where(np.arange(nz) < rng.integers(0, nz), 0.0, rng.random(nz)))
        V = np.asarray(implicit_step(jnp.asarray(U)[None], 0.0, scene, aux)[0])
        ours = np.maximum(V, 0.0)
        ref = primal_dual_active_set(M, U - dt * S)
        assert np.max(np.abs(ours - ref)) <= 1e-10 * max(U.max(), 1.0)
        # and the complementarity conditions themselves
        lam = M @ ours - (U - dt * S)
        assert ours.min() >= 0.0 and lam.min() >= -1e-10 * max(U.max(), 1.0)
        assert np.all(np.abs(ours * lam) <= 1e-10 * max(U.max(), 1.0) ** 2)
        # V <= 0 exactly where the layer is at rest after the step
        assert np.array_equal(V > 0.0, ours > 0.0)


def test_pivots_match_the_lu_of_the_matrix():
    # d_j are the pivots of the elimination from the top: det(M) = prod d_j (relative 1e-12).
    r, nz = 3.7, 30
    d, alpha = implicit_pivots(jnp.asarray(r), nz, jnp.float64)
    sign, logdet = np.linalg.slogdet(obstacle_matrix(r, nz))
    assert sign > 0 and np.sum(np.log(np.asarray(d))) == pytest.approx(logdet, rel=1e-12)
    assert float(alpha[0]) == 0.0 and np.all(np.asarray(alpha[1:]) > 0.0)


def scene():
    return jf.Scene.from_degrees(22.0, 26.0, rheology=jf.ConstantViscosity(5e-5))


@pytest.fixture(scope="module")
def reference():
    # Explicit steps at courant 0.1 on the same grid: time error ~9x below the default's.
    return jf.simulate(scene(), nz=200, courant=0.1)


def test_implicit_converges_to_the_explicit_solution_at_first_order_in_dt(reference):
    # Same grid, dt = courant dZ^2 / (2 nu): the difference to a small-dt run must fall at the
    # fitted order of backward Euler, 1; tolerance 0.3 on the fitted order (the reference has a
    # time error of its own at courant 0.1, which flattens the finest point a little).
    # courant <= 20 at nz = 200 keeps the step count above MIN_STEPS (dt is then set by courant).
    courants = [20.0, 10.0, 5.0, 2.5]
    t_ref, b_ref = np.asarray(reference.t), np.asarray(reference.b)
    t_max = 0.9 * float(reference.t_stop)
    errors, stop_errors = [], []
    for c in courants:
        sol = jf.simulate(scene(), nz=200, stepping="implicit", courant=c)
        errors.append(rms_on(t_ref, b_ref, np.asarray(sol.t), np.asarray(sol.b), t_max))
        stop_errors.append(abs(float(sol.t_stop) - float(reference.t_stop)))
    inverse_dt = [1.0 / c for c in courants]
    order, stop_order = fitted_order(inverse_dt, errors), fitted_order(inverse_dt, stop_errors)
    print(f"implicit dt order b {order:.2f}, t_stop {stop_order:.2f}; errors {errors}")
    assert order == pytest.approx(1.0, abs=0.3)
    assert stop_order == pytest.approx(1.0, abs=0.3)


def test_implicit_is_stable_and_monotone_far_beyond_the_cfl_limit():
    # courant 1000: the explicit scheme would blow up; the implicit one keeps 0 <= U, U
    # nondecreasing in Z (M-matrix), 0 <= b <= h, and stops before the inviscid bound (eq. 17).
    s = scene()
    sol = jf.simulate(s, nz=200, stepping="implicit", courant=1000.0,
                      snapshots=(0.1, 0.3, 0.5))
    U = np.asarray(sol.U)
    assert np.all(np.isfinite(U)) and U.min() >= 0.0
    assert np.all(np.diff(U, axis=1) >= -1e-12 * U.max())  # round-off of the sweeps
    b = np.asarray(sol.b)
    assert b.min() >= 0.0 and b.max() <= float(s.h)
    assert float(sol.t_stop) < float(jf.analytic.stopping_time(s))


def test_implicit_gradients_match_central_differences():
    base = scene()
    plan = jf.plan(base, nz=50, stepping="implicit", courant=10.0, snapshots=(0.3,))

    @jax.jit
    def scalars(nu, delta):
        sol = jf.simulate(base.replace(rheology=jf.ConstantViscosity(nu), delta=delta), plan=plan)
        return jnp.stack([jnp.mean(sol.b), sol.t_stop, jnp.mean(sol.U[0])])

    @jax.jit
    def records(nu, delta):
        return jf.simulate(base.replace(rheology=jf.ConstantViscosity(nu), delta=delta),
                           plan=plan).b

    x0 = (5e-5, float(base.delta))
    for argnum in (0, 1):
        ad = jax.jacfwd(scalars, argnums=argnum)(*x0)
        rev = jax.jacrev(scalars, argnums=argnum)(*x0)
        # round-off of the two modes, 1e-10 relative; for the mean of b, relative to the size of
        # the terms summed (d b_k / dparameter, of both signs), not of their sum, which on this
        # grid nearly cancels (d mean(b) / dnu = -0.032 from terms of mean size 35)
        terms = float(np.mean(np.abs(np.asarray(jax.jacfwd(records, argnums=argnum)(*x0)))))
        np.testing.assert_allclose(np.asarray(rev), np.asarray(ad), rtol=1e-10,
                                   atol=1e-10 * terms)
        # Relative step 1e-6, not the helper's 1e-8: the sweeps' round-off in nu is larger
        # (measured: FD of mean b off AD by 5e-4 at step 1e-8, 1% at 1e-9, from cancellation in
        # r = nu dt / dZ^2 ~ 10), while steps 1e-5 and 1e-6 agree with AD to 6e-6; rtol 1e-4 as in
        # helpers.assert_matches_central_differences.
        assert_matches_central_differences(scalars, x0, argnum, ad, rel_step=1e-6)


def test_implicit_stepping_is_refused_where_it_does_not_apply():
    mu_i = scene().replace(rheology=jf.MuI())
    with pytest.raises(ValueError, match="stepping = 'implicit' supports rheology 'constant'"):
        jf.plan(mu_i, stepping="implicit")
    with pytest.raises(ValueError, match="courant"):
        jf.plan(scene(), stepping="explicit", courant=2.0)
    with pytest.raises(ValueError, match="stepping"):
        jf.plan(scene(), stepping="semi")
