"""Solver settings and the static time grid.

``lax.scan`` needs its length at trace time, while the CFL step of eq. (30) depends on the
viscosity, a traced parameter. jaxflow resolves this by *planning*: :func:`plan` reads the concrete
scene once, before any tracing, and fixes the number of steps N and the step dt = t_end / N with 2
nu_max dt / dZ^2 = courant <= 1. The resulting :class:`Plan` is hashable and is a static argument
of the jitted solvers. Derivatives are therefore derivatives of the discrete solution on a fixed
time grid: when a parameter moves away from the planned value the grid does not follow, and the
achieved Courant number is reported in the solution (``Solution.courant``) so a caller can see when
it exceeds 1. To differentiate, plan once and pass ``plan=`` to ``simulate``.

The run length defaults to the first time at which the layer is known to be at rest for good: the
maximum principle gives max_Z U(t) <= U^0(h) - S t for any nu >= 0 and a constant S (the
diffusion term of eq. (3) is <= 0 at a maximum, and the discrete scheme (29) under (30) inherits
it), so t_stop(nu) <= t_stop(0) = U^0(h)/S (eq. 17); :func:`stopping_bound` gives the same bound
for a source that varies in time and depth. The default end time is that bound plus 1%, capped
at ``MAX_TIME``."""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from jaxflow import validation
from jaxflow._numerics import x64

MAX_TIME = 100.0  # s: longest default run; a layer still moving then reports t_stop null
MIN_STEPS = 400  # time steps at least, so that b(t) is resolved even when the CFL step is large
DT0 = 1e-4  # s: first (and largest) step of the moving-interface scheme, section 4.1
MAX_STEPS = 5_000_000  # a longer projection run is refused (memory for b(t), and hours of CPU)
SCHEMES_ALLOWED = ("auto", "analytic", "projection", "moving-interface")
DTYPES = ("float64", "float32")
INTERFACE_CHOICES = ("auto", "continuous", "eq32", "eq31", "momentum")
STEPPINGS = ("explicit", "implicit")
MAX_IMPLICIT_COURANT = 1e6  # 2 nu dt / dZ^2 of an implicit step; beyond, dt is set by t_end alone
BLOCK_STEPS = 64  # steps per block of the projection driver (observables computed per block)
BLOCK_CELLS = 2**20  # at most this many values of the block's profiles (8 MiB in float64)

def time_step(scene, courant, t_end, nz):
    """dt [s] of an adaptive plan at this scene's parameters: 2 nu_max dt / dZ^2 = courant (the
    CFL condition, eq. 30), at most t_end / MIN_STEPS. Traceable: under ``jit`` the step follows
    the viscosity being evaluated, continuously, so the discrete solution is a smooth function of
    the parameters through it (its derivatives include the step's own dependence on them)."""
    dz = scene.h / nz
    nu = scene.rheology.viscosity_bound(scene)
    safe = jnp.where(nu > 0.0, nu, 1.0)
    dt_cfl = jnp.where(nu > 0.0, courant * dz**2 / (2.0 * safe), jnp.inf)
    return jnp.minimum(dt_cfl, t_end / MIN_STEPS)


def blocks_needed(t_end, block, dt):
    """Blocks of ``block`` steps of dt that reach past t_end (one more when it falls on an edge)."""
    return jnp.floor(t_end / (block * dt)) + 1.0


def stopping_bound(scene):
    """A time [s] by which the layer is at rest for good, whatever nu >= 0 (+inf if none by
    MAX_TIME).

    Maximum principle: with A(t) = int_0^t S(s, h) ds (S is smallest at the free surface,
    dS/dZ <= 0) and M(t) its running maximum, the spatially uniform supersolution
    max(U^0(h), M(t)) - A(t) bounds max_Z U(t) for any nu >= 0; it vanishes once A reaches U^0(h)
    at its running maximum. For a constant S this is eq. (17); for a source that changes in
    time it is located on a grid of MAX_TIME / 2e5 and refined by bisection, and it counts only
    if S >= 0 from then on (``future_minimum``).
    """
    u_top = float(scene.surface_velocity)
    if not scene.source.time_dependent:
        S = float(scene.source_at(0.0, scene.h))
        return u_top / S if S > 0.0 else math.inf

    def uniform_bound(t):
        A = np.asarray(scene.source.integral(scene, jnp.asarray(t), scene.h), dtype=float)
        return np.maximum(u_top, np.maximum.accumulate(np.maximum(A, 0.0))) - A

    t = np.linspace(0.0, MAX_TIME, 200_001)
    moving = np.flatnonzero(uniform_bound(t) > 1e-12 * u_top)
    if moving.size == 0:
        return 0.0
    last = moving[-1]
    if last + 1 >= t.size:
        return math.inf
    lo, hi = t[last], t[last + 1]
    for _ in range(60):  # A is increasing across [lo, hi]: the crossing of U^0(h)
        mid = 0.5 * (lo + hi)
        A = float(scene.source.integral(scene, mid, scene.h))
        lo, hi = (mid, hi) if A < u_top else (lo, mid)
    if float(scene.source.future_minimum(scene, hi)) < 0.0:
        return math.inf
    return hi


#: Named accuracy presets, from the measured speed/accuracy front of docs/speed_accuracy.md
#: (theta = 22 deg, nu = 5e-5: rms error of b over [0, 0.9 t_stop], relative error of t_stop,
#: wall time on 2 CPU cores): fast 1.7e-4 m, 4.4e-4, 0.7 ms (quick calibrations); default
#: 4.8e-6 m, 3.9e-5, 11 ms; fine 6.5e-7 m, 3.1e-6, 0.39 s (final figures; the t_stop errors are
#: those of the stop's fit, docs/speed.md). Implicit steps
#: dominate at none of these targets (the report says where they come close), so no preset uses
#: them. default keeps b at every step (b every 10 steps costs 40% less for 6.4e-6 m).
PRESETS = {
    "fast": dict(nz=25, courant=0.25, stepping="explicit", dtype="float64", record_every=1),
    "default": dict(nz=200, courant=0.9, stepping="explicit", dtype="float64", record_every=1),
    "fine": dict(nz=800, courant=0.9, stepping="explicit", dtype="float64", record_every=10),
}


@dataclasses.dataclass(frozen=True)
class Plan:
    """Static solver settings (hashable; a static argument under ``jax.jit``).

    scheme: the scheme that runs ("analytic", "projection" or "moving-interface"); reason: why it
    was chosen; nz: number of cells, dZ = h / nz (dY = 1 / nz for the moving-interface scheme,
    whose profiles are output on the same nz cell centres of [0, h]); n_steps: time steps N (the
    most steps allowed for the moving-interface scheme); dt: time step [s] (the largest step for
    the moving-interface scheme, whose steps also obey eq. 25); t_end: end of the run [s];
    record_every: the interface is recorded every this many steps; snapshot_times: times [s] of
    the U(Z) profiles; dtype: "float64" or "float32"; courant: 2 nu_max dt / dZ^2 at the planned
    viscosity bound (projection), or the CFL number of eq. (25) (moving-interface); interface:
    "momentum": b of the momentum balance dM/dt = -S (h - b) over each step (projection scheme,
    a source constant in depth), within a cell of the fine-grid b up to the stop
    where the reconstruction from U is 3-4 cells off (``docs/derivatives.md``; in float32 its
    round-off, M's change over a step divided by S dt, is 0.002 cell at nz = 50, 0.06 at 200),
    or a reconstruction of b from U, "continuous" (differentiable form of eq. 32), "eq32" or
    "eq31" (see :mod:`jaxflow.observables`; "tracked" for the moving-interface scheme, "exact"
    for the analytic one). "auto" is "momentum" where it applies,
    the source is also constant in time (near S = 0 the balance divides M's change by a
    vanishing S dt) and the dtype float64 (M's round-off over S dt: 5e-15 m at nz = 200, where
    float32's 0.06 cell is a thousand times the reconstruction's), "continuous" otherwise;
    stepping: "explicit" (eq. 29 under eq. 30) or "implicit" (backward Euler and an exact obstacle
    solve, any courant) for the projection scheme; block: steps per block of the projection
    driver, dividing n_steps (a multiple of record_every unless track_lowest; see
    :mod:`jaxflow.schemes.projection`); stop_early: skip the blocks after the stop (the outputs
    are the same either way; False only measures what the skip saves); sample_times: times [s]
    at which b alone is wanted (``Solution.sample_b``; the projection scheme reconstructs it only
    there); adjoint: how the projection scheme may be differentiated, "reverse" (the default: a
    ``lax.scan`` over the planned blocks, blocks past the stop or the end skipped; every JAX
    transformation works) or "forward" (a ``lax.while_loop`` that ends at the stop or the end:
    no cost at all past them, forward mode only; the calibration uses it).

    adaptive: the projection scheme's time step is fixed (``dt``, the default: derivatives are
    those of the discrete solution on that grid, and a run at a larger viscosity than planned is
    refused) or computed at run time from the parameters evaluated (:func:`time_step`; ``dt`` and
    ``n_steps`` are then those of the scene the plan was made for, n_steps the most steps any
    evaluation may take, and each run costs what its own viscosity needs: the calibration's
    plans, made at the corner of the parameter box).

    track_lowest: the projection scheme finds the lowest interface (t_c, b_min) from every step,
    whatever ``record_every`` (which then only thins the output): from the momentum balance
    (:func:`~jaxflow.observables.lowest_of_balance`) where the source is constant in depth, from
    b reconstructed at every step otherwise; False
    (the calibration's plans, which do not observe it) reconstructs b only where it is recorded
    or observed, and t_c, b_min come from the records.

    observe: further observations at given times (:class:`~jaxflow.observables.AtTimes`), whose
    results the solution holds in ``observed`` (projection and analytic schemes).

    The run always reaches t_end (n_steps dt >= t_end, and every time up to t_end may be asked
    for).
    """

    scheme: str
    reason: str
    nz: int
    n_steps: int
    dt: float
    record_every: int
    snapshot_times: tuple
    dtype: str
    courant: float
    interface: str = "continuous"
    t_end: float = 0.0
    stepping: str = "explicit"
    block: int = 1
    stop_early: bool = True
    sample_times: tuple = ()
    adjoint: str = "reverse"
    adaptive: bool = False
    track_lowest: bool = True
    observe: tuple = ()

    @property
    def n_records(self) -> int:
        return self.n_steps // self.record_every


@dataclasses.dataclass(frozen=True)
class Settings:
    """What :func:`plan` resolved and checked for every scheme, handed to the chosen scheme's
    ``make_plan`` (see :mod:`jaxflow.schemes`): the scheme and why, the common settings, and
    those only some schemes use (``dt_max``, ``adaptive``, ``track_lowest``), with
    ``courant_given`` telling a scheme whether courant came from the preset."""

    scheme: str
    reason: str
    nz: int
    courant: float
    courant_given: bool
    stepping: str
    dtype: str
    record_every: int
    interface: str
    t_end: float
    default_end: bool
    snapshot_times: tuple
    sample_times: tuple
    dt_max: float
    adaptive: bool
    track_lowest: bool
    observe: tuple


def choose_scheme(scene, requested: str):
    """(scheme, reason): the least model the scene needs, or the one requested if it can run
    the scene (each scheme's ``refusal`` says why not)."""
    from jaxflow.schemes import SCHEMES

    validation.check_choice("scheme", requested, SCHEMES_ALLOWED)
    if requested == "auto":
        if scene.rheology.inviscid and scene.constant_source:
            return "analytic", "auto: inviscid scene, exact solution eqs. (15)-(17)"
        if scene.rheology.inviscid:
            return "analytic", ("auto: inviscid scene, exact solution for S(t, Z) (eqs. (15)-(17) "
                                "as a reflected problem per height, jaxflow.analytic)")
        if scene.rheology.uniform:
            return "projection", "auto: constant viscosity, projection scheme eqs. (28)-(32)"
        return "projection", ("auto: mu(I) rheology, conservative projection scheme "
                              "eqs. (43)-(45)")
    why = SCHEMES[requested].refusal(scene)
    if why is not None:
        raise ValueError(why)
    return requested, f"requested: {requested}"


def check_plan(scene, plan):
    """Refuse a plan made for another kind of scene (a plan is only checked structurally, by
    its scheme's ``check_plan``)."""
    from jaxflow.schemes import SCHEMES

    SCHEMES[plan.scheme].check_plan(scene, plan)


@x64
def plan(scene, *, scheme="auto", preset="default", nz=None, t_end=None, snapshots=None,
         courant=None, record_every=None, dtype=None, interface="auto", dt_max=DT0,
         stepping=None, samples=(), adaptive=False, track_lowest=True, observe=()) -> Plan:
    """Fix the scheme, grid and time steps for a concrete, validated scene.

    preset: "fast", "default" or "fine" (:data:`PRESETS`): values of nz, courant, stepping, dtype
    and record_every for the settings left at None (default: nz = 200, courant = 0.9, explicit,
    float64, b recorded every step).

    nz: cells (>= 4); t_end: end time [s] (default: the stopping bound of the module docstring);
    snapshots: times [s] of U(Z) profiles (default: 0, 1/4, 1/2, 3/4 of t_end); samples: times
    [s] at which b alone is wanted (``Solution.sample_b``);
    courant: 2 nu_max dt/dZ^2, in (0, 1] for explicit steps (eq. 30), up to 1e6 for implicit ones;
    record_every: record b every this many steps; stepping: "explicit" or "implicit" (projection
    scheme, constant viscosity);
    dtype: "float64" or "float32"; interface: "auto" (the default: "momentum" where it applies,
    else "continuous", see :class:`Plan`), "momentum", "continuous", "eq32" or "eq31";
    dt_max: largest time step of the moving-interface scheme [s] (its first step, section 4.1);
    adaptive, track_lowest: see :class:`Plan` (projection scheme); observe: further
    observations (:class:`~jaxflow.observables.AtTimes`), their times within [0, t_end]; the
    run goes on to the end of the last window of a
    :class:`~jaxflow.observables.WindowedInterface` (``reach``) when that is later.

    The settings every scheme shares are checked here; the chosen scheme then plans itself
    (``make_plan`` of its module in :mod:`jaxflow.schemes`).
    """
    from jaxflow.scene import validate
    from jaxflow.schemes import SCHEMES

    validate(scene)
    validation.check_choice("preset", preset, tuple(PRESETS))
    given = dict(nz=nz, courant=courant, stepping=stepping, dtype=dtype, record_every=record_every)
    resolved = {k: PRESETS[preset][k] if v is None else v for k, v in given.items()}
    nz, courant, stepping, dtype, record_every = (
        resolved[k] for k in ("nz", "courant", "stepping", "dtype", "record_every"))
    chosen, reason = choose_scheme(scene, scheme)
    module = SCHEMES[chosen]
    if given["stepping"] is None and "implicit" not in module.STEPPINGS:
        stepping = "explicit"
    validation.check_int("nz", nz, 4, 1_000_000)
    validation.check_int("record_every", record_every, 1)
    validation.check_choice("dtype", dtype, DTYPES)
    u_top = float(scene.surface_velocity)
    if abs(u_top) > float(np.finfo(dtype).max):
        raise ValueError(f"the {scene.profile.name} initial profile overflows {dtype}: U0(h) = "
                         f"{u_top:.3g} m/s for h = {float(scene.h):g} m; use dtype float64, or "
                         "reduce h or the profile's coefficients")
    validation.check_choice("interface", interface, INTERFACE_CHOICES)
    validation.check_choice("stepping", stepping, STEPPINGS)
    if stepping not in module.STEPPINGS:
        raise ValueError(f"stepping = '{stepping}' applies to the projection scheme; the scheme "
                         f"here is '{chosen}'")
    courant = validation.check_range(
        "courant", courant, 0.0, 1.0 if stepping == "explicit" else MAX_IMPLICIT_COURANT,
        low_open=True)
    default_end = t_end is None
    if t_end is None:
        t_bound = stopping_bound(scene)
        t_end = min(1.01 * t_bound, MAX_TIME) if math.isfinite(t_bound) else MAX_TIME
        t_end = max(t_end, 1e-300)
    else:
        t_end = validation.check_range("t_end", t_end, 0.0, low_open=True, unit="s")
    if snapshots is None:
        snapshots = tuple(f * t_end for f in (0.0, 0.25, 0.5, 0.75))

    def checked(times, name="snapshot time"):
        return tuple(validation.check_range(name, s, 0.0, t_end, unit="s") for s in times)

    from jaxflow.observables import AtTimes

    observe = tuple(observe)
    for r in observe:
        if not isinstance(r, AtTimes):
            raise ValueError(f"observe: {r!r} is not an observation (jaxflow.observables.AtTimes)")
    observe = tuple(dataclasses.replace(r, times=checked(r.times, f"{r.field} time"))
                    for r in observe)
    # a window of b around a time near t_end needs the run past it (observables.WindowedInterface)
    t_end = max([t_end, *(r.reach() for r in observe)])
    return module.make_plan(scene, Settings(
        scheme=chosen, reason=reason, nz=nz, courant=courant,
        courant_given=given["courant"] is not None, stepping=stepping, dtype=dtype,
        record_every=record_every, interface=interface, t_end=t_end, default_end=default_end,
        snapshot_times=checked(snapshots), sample_times=checked(samples, "sample time"),
        dt_max=dt_max, adaptive=adaptive, track_lowest=track_lowest, observe=observe))
