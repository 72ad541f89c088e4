"""The differentiable misfit of a campaign.

misfit = sum over every observation of ((model - data) / sigma)^2, a chi-square: b(t) samples,
U(Z) samples and stopping times, all slopes together. Free parameters are optimised in an
unconstrained variable x mapped into their bounds: p = low + (high - low) sigmoid(x), in log space
for nu. mu(I) needs mu2 > delta (eq. 42): where the box of a campaign holds points with mu2 <=
delta + MU2_GAP_DEG, the lower limit of mu2 follows delta, mu2 = L + (mu2_high - L) sigmoid(x) with
L = max(mu2_low, delta + MU2_GAP_DEG) (the gap mu2 - delta is the fitted positive variable there),
so that every x gives a valid point and the points with mu2 <= delta are never visited; a fixed
partner narrows the box once (:meth:`Misfit.limits`). A box that already excludes them is mapped
as before, bit for bit. Each slope has its own static plan (a static argument of the jitted
solver), built once per campaign at the corner of the parameter box that needs the most steps (each
parameter at its ``worst`` bound: nu and mu2 high, delta low, ...). It fixes only the largest
number of steps, and each evaluation takes the CFL step (30) of the parameters it evaluates, so its
cost follows them (an adaptive plan), for every rheology and source. A slope is simulated only as
far as its last observation, or until the layer has stopped when a stopping time is observed; b
is reconstructed only at the observation times, from the profiles of the two steps around each
(with the campaign's ``interface_window`` > 0, b averaged over a Hann window of that many
cells of interface travel each side,
:class:`~jaxflow.observables.WindowedInterface`: b of the momentum balance where S is constant,
the reconstruction's b where S varies in time or depth; with 0, ``Solution.sample_b``: b
interpolated between the two steps, or, where C0 depends on the interface, b of the profile
interpolated to the time), and the steps after the stop are skipped
(``economical=False`` runs every slope to its stopping bound, records b at every step and skips
nothing, to measure what this saves: ``benchmarks/run_length.py``). The slopes run with
``adjoint="forward"`` (:class:`~jaxflow.timegrid.Plan`): a loop that ends at the stop, which every
derivative of the fit (forward mode) goes through; ``Misfit(..., adjoint="reverse")`` gives a
misfit that ``jax.grad`` can also differentiate in reverse mode.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxflow import timegrid
from jaxflow._numerics import x64_methods
from jaxflow._pytree import along
from jaxflow.calibrate.campaign import MU2_GAP_DEG
from jaxflow.observables import HANN_VARIANCE, WindowedInterface, threshold_height
from jaxflow.profiles import BagnoldProfile, ExponentialProfile, LinearProfile
from jaxflow.rheology import RHEOLOGIES
from jaxflow.scene import Scene
from jaxflow.schemes import projection
from jaxflow.simulate import simulate
from jaxflow.sources import OPTIONAL_TERMS, Friction
from jaxflow.timegrid import MAX_TIME

WINDOW_BIAS = 0.1  # a window's smoothing bias at most this fraction of its point's sigma
DEFAULTS = {"h": 0.02, "b0": 0.005, "initial_profile": "linear", "alpha1": 70.0, "alpha2": 0.1,
            "beta": 130.0, "alpha3": 545.0, "g": 9.81, "delta_deg": 26.0,
            **{p.name: p.default for cls in RHEOLOGIES.values() for p in cls.parameters},
            **{p.name: p.default for cls in OPTIONAL_TERMS for p in cls.parameters}}
PROFILES = {"linear": lambda v: LinearProfile(v["alpha1"]),
            "exponential": lambda v: ExponentialProfile(v["alpha2"], v["beta"]),
            "bagnold": lambda v: BagnoldProfile(v["alpha3"])}


def source_terms(names):
    """The optional source members (eq. 49's front, side walls) that a campaign mentions."""
    return tuple(cls for cls in OPTIONAL_TERMS if any(p.name in names for p in cls.parameters))


@x64_methods
class Misfit:
    """Residuals and misfit of a :class:`~jaxflow.calibrate.campaign.Campaign`."""

    def __init__(self, campaign, economical=True, adjoint="forward", adaptive=None):
        self.campaign = campaign
        self.economical = economical
        self.adjoint = adjoint
        self.names = campaign.names
        self.inputs = {**DEFAULTS, **campaign.dataset.scene, **campaign.fixed}
        self.log = np.array([p.log_scale for p in campaign.free])
        self.low, self.high, self.coupled = self.limits()
        mentioned = {*self.names, *campaign.fixed, *campaign.dataset.scene}
        self.terms = source_terms(mentioned)
        # The time step follows the parameters evaluated (an adaptive plan), for every rheology
        # and source. Where C0 of eq. (32) depends on the interface (mu(I), side walls) that
        # needs each observation's C0 at its own interface and b of the profile interpolated to
        # the observation time (jaxflow.schemes.projection); without them the misfit had a kink
        # each time an observation time passed a step (benchmarks/mui_adaptive.py,
        # docs/mui_adaptive.md). ``adaptive = False`` plans a fixed grid at the box corner
        # instead, to measure it.
        self.adaptive = True if adaptive is None else bool(adaptive)
        self.groups = [self._group(theta) for theta in campaign.dataset.slopes]

    # -- parameters ---------------------------------------------------------------------------
    def limits(self):
        """(low, high, coupled): the box of the free parameters, narrowed where a fixed delta or
        mu2 would leave mu2 <= delta + MU2_GAP_DEG inside it, and the indices (delta, mu2) of
        the two free parameters whose limits follow each other (None when the box already
        keeps mu2 > delta + MU2_GAP_DEG)."""
        low = np.array([p.low for p in self.campaign.free])
        high = np.array([p.high for p in self.campaign.free])
        if self.campaign.rheology != "mu-i":
            return low, high, None
        index = {n: i for i, n in enumerate(self.names)}
        d, m = index.get("delta_deg"), index.get("mu2_deg")
        if d is not None and m is not None:
            return low, high, ((d, m) if low[m] <= high[d] + MU2_GAP_DEG else None)
        if m is not None and low[m] <= self.inputs["delta_deg"] + MU2_GAP_DEG:
            low[m] = self.inputs["delta_deg"] + MU2_GAP_DEG
        if d is not None and high[d] >= self.inputs["mu2_deg"] - MU2_GAP_DEG:
            high[d] = self.inputs["mu2_deg"] - MU2_GAP_DEG
        return low, high, None

    def to_physical(self, x, pinned=None):
        """Physical values of the fitted variables x; ``pinned`` = (k, value): parameter k held
        at ``value`` (x[k] is then ignored; a profile), the others mapped into what is left."""
        s = jax.nn.sigmoid(x)
        lo = jnp.where(self.log, jnp.log(self.low), self.low)
        hi = jnp.where(self.log, jnp.log(self.high), self.high)
        y = lo + (hi - lo) * s
        p = jnp.where(self.log, jnp.exp(y), y)
        if pinned is not None:
            p = p.at[pinned[0]].set(pinned[1])
        if self.coupled is None:
            return p
        d, m = self.coupled  # mu2's lower limit follows delta, or delta's upper a pinned mu2
        if pinned is not None and pinned[0] == m:
            top = jnp.minimum(self.high[d], p[m] - MU2_GAP_DEG)
            return p.at[d].set(self.low[d] + (top - self.low[d]) * s[d])
        floor = jnp.maximum(self.low[m], p[d] + MU2_GAP_DEG)
        return p.at[m].set(floor + (self.high[m] - floor) * s[m])

    def to_unconstrained(self, p):
        p = np.asarray(p, dtype=float)
        lo = np.where(self.log, np.log(self.low), self.low)
        hi = np.where(self.log, np.log(self.high), self.high)
        y = np.where(self.log, np.log(p), p)
        s = (y - lo) / (hi - lo)
        if self.coupled is not None:
            d, m = self.coupled
            floor = max(self.low[m], p[d] + MU2_GAP_DEG)
            s[m] = (p[m] - floor) / (self.high[m] - floor)
        return jnp.asarray(np.log(s / (1.0 - s)))

    def fractions(self, p):
        """Where values p lie in the box: per parameter, 0 at its lower limit and 1 at its upper
        one, in the fitted variables (log for nu, mu2 above its limit that follows delta)."""
        with np.errstate(divide="ignore"):  # on a limit: x = -inf or inf, fraction 0 or 1
            return np.asarray(jax.nn.sigmoid(self.to_unconstrained(p)))

    def span(self, k):
        """(low, high) that parameter k can take in the box, its partner free."""
        low, high = float(self.low[k]), float(self.high[k])
        if self.coupled is not None:
            d, m = self.coupled
            if k == m:
                low = max(low, float(self.low[d]) + MU2_GAP_DEG)
            else:
                high = min(high, float(self.high[m]) - MU2_GAP_DEG)
        return low, high

    def initial(self):
        return np.array([p.initial for p in self.campaign.free])

    def scene(self, theta_deg, values):
        """The Scene at one slope for free-parameter values (physical units, ordered by names)."""
        v = dict(self.inputs)
        v.update({name: values[i] for i, name in enumerate(self.names)})
        cls = RHEOLOGIES[self.campaign.rheology]
        rheology = cls(**{p.field: p.to_field(v[p.name]) for p in cls.parameters})
        source = Friction()
        for term in self.terms:
            source = source + term(**{p.field: v[p.name] for p in term.parameters})
        return Scene(theta=math.radians(theta_deg), delta=jnp.deg2rad(v["delta_deg"]),
                     h=v["h"], b0=v["b0"], profile=PROFILES[v["initial_profile"]](v),
                     rheology=rheology, g=v["g"], source=source)

    # -- observations -------------------------------------------------------------------------
    def _group(self, theta):
        d, c = self.campaign.dataset, self.campaign
        interface = [o for o in d.interface if o.theta_deg == theta]
        velocity = [o for o in d.velocity if o.theta_deg == theta]
        stops = [o for o in d.stopping_time if o.theta_deg == theta]
        # U(Z) profiles where the data need them (velocity profiles, thresholded interfaces);
        # b alone at the other interface times (Solution.sample_b, reconstructed inside the
        # blocks that hold them)
        snap_times = sorted({o.time for o in velocity}
                            | {float(t) for o in interface if o.threshold for t in o.t})
        sample_times = sorted({float(t) for o in interface if not o.threshold for t in o.t})
        last = max([0.0, *snap_times, *sample_times])
        worst = np.array([p.low if p.worst == "low" else p.high for p in c.free])
        planning = self.scene(theta, worst)
        if stops:
            bound = timegrid.stopping_bound(planning)
            t_end = max(1.01 * bound, last) if math.isfinite(bound) else MAX_TIME
        else:
            t_end = last if last > 0.0 else None
        # the time step follows the parameters evaluated; the plan at the corner of the box that
        # needs the most steps fixes only their largest number. b is recorded once per block,
        # where the mu(I) interface curvature needs it
        every = timegrid.BLOCK_STEPS
        window = ()
        if c.interface_window > 0.0 and sample_times:  # b averaged over a few cells of travel
            # b of the momentum balance where S is one number, else the reconstruction's
            source = planning.source
            method = ("profile" if source.depth_dependent or source.time_dependent
                      else "momentum")
            if method == "momentum":  # the widths follow the model's own interface
                widest, bias = self._window_limits(interface, sample_times)
                dz = float(self.inputs["h"]) / c.nz
                window = (WindowedInterface(tuple(sample_times), "windowed_b", half_width=widest,
                                            travel=c.interface_window * dz, bias=bias),)
            else:
                window = (WindowedInterface(tuple(sample_times), "windowed_b",
                                            half_width=self._window_widths(interface,
                                                                           sample_times),
                                            method=method),)
        # b at the data times (interface_window = 0) is the reconstruction's: the pointwise
        # momentum b (simulate's default) is rougher in the parameters on coarse grids (at
        # nz = 10 a start of the tiny twin of tests/test_inference.py stopped at misfit 1534
        # with |grad| 470; with the reconstruction, or windows, all three starts find the one
        # minimum)
        plan = timegrid.plan(planning, nz=c.nz, t_end=t_end, snapshots=tuple(snap_times),
                             samples=() if window else tuple(sample_times), courant=c.courant,
                             record_every=every, stepping=c.stepping, interface="continuous",
                             adaptive=self.adaptive, track_lowest=False, observe=window)
        plan = dataclasses.replace(plan, adjoint=self.adjoint)
        if not self.economical:  # the same steps, continued to the stopping bound, all recorded
            bound = timegrid.stopping_bound(planning)
            bound = 1.01 * bound if math.isfinite(bound) else MAX_TIME
            block = projection.block_size(c.nz, 1)
            n = max(plan.n_steps, block * math.ceil(bound / plan.dt / block))
            plan = dataclasses.replace(plan, n_steps=n, t_end=max(plan.t_end, bound),
                                       record_every=1, block=block, stop_early=False,
                                       adjoint="reverse")
        index = {t: k for k, t in enumerate(snap_times)}
        samples = {t: k for k, t in enumerate(sample_times)}
        return {"theta": theta, "plan": plan, "interface": interface, "velocity": velocity,
                "stops": stops, "snap_index": index, "sample_index": samples}

    def _window_limits(self, interface, times):
        """(widest, bias): for each time, the widest half-width [s] its window may take, a
        quarter of its curve's time span (its time itself at most), and the largest smoothing
        bias [m], WINDOW_BIAS of its point's sigma; where curves share a time, the smallest."""
        widest, bias = {}, {}
        for o in interface:
            if o.threshold:
                continue
            t = np.asarray(o.t, float)
            cap = 0.25 * (t.max() - t.min()) if t.size > 1 else float(t.max())
            for tk in t:
                key = float(tk)
                widest[key] = min(widest.get(key, np.inf), max(cap, 1e-9))
                bias[key] = min(bias.get(key, np.inf), WINDOW_BIAS * o.sigma)
        return tuple(widest[float(t)] for t in times), tuple(bias[float(t)] for t in times)

    def _window_widths(self, interface, times):
        """Half-widths [s] of the windows of b at ``times``: ``interface_window`` cells of
        interface travel at the data's own speed there (the slope of a least-squares line through
        the nearest five points of its curve), at most a quarter of the curve's time span, and at
        most the width whose smoothing bias, HANN_VARIANCE w^2 |b''| / 2, is WINDOW_BIAS of the
        point's sigma (b'' of a least-squares parabola through the nearest seven points): where b
        turns (its minimum) the interface hardly travels and a window of N cells of travel would
        reach across the turn and bias b by more than sigma (``docs/twin_coverage.md``)."""
        dz = float(self.inputs["h"]) / self.campaign.nz
        cells = self.campaign.interface_window
        widths = {}
        for o in interface:
            if o.threshold:
                continue
            t, b = np.asarray(o.t, float), np.asarray(o.b, float)
            cap = 0.25 * (t.max() - t.min()) if t.size > 1 else float(t.max())
            for tk in t:
                order = np.argsort(np.abs(t - tk), kind="stable")
                near = order[:5]
                speed = abs(np.polyfit(t[near], b[near], 1)[0]) if near.size > 1 else 0.0
                w = cap if speed * cap <= cells * dz else cells * dz / speed
                near = order[:7]
                if near.size >= 4 and np.ptp(t[near]) > 0.0:
                    curvature = abs(2.0 * np.polyfit(t[near], b[near], 2)[0])
                    if curvature > 0.0:
                        w = min(w, math.sqrt(2.0 * WINDOW_BIAS * o.sigma
                                             / (HANN_VARIANCE * curvature)))
                widths[float(tk)] = min(widths.get(float(tk), np.inf), max(w, 1e-9))
        return tuple(widths[float(t)] for t in times)

    # -- the model ------------------------------------------------------------------------------
    def _residuals_of_group(self, g, values):
        return self._residuals_of_solution(
            g, simulate(self.scene(g["theta"], values), plan=g["plan"]))

    def _residuals_of_solution(self, g, sol):
        h = sol.Z[-1] + 0.5 * (sol.Z[1] - sol.Z[0])
        out = []
        for o in g["interface"]:
            if o.threshold:
                rows = [g["snap_index"][float(t)] for t in o.t]
                model = jnp.stack([threshold_height(sol.U[k], h, o.threshold) for k in rows])
            else:
                rows = [g["sample_index"][float(t)] for t in o.t]
                b = sol.observed["windowed_b"] if "windowed_b" in sol.observed else sol.sample_b
                model = b[jnp.asarray(rows)]
            out.append((model - o.b) / o.sigma)
        for o in g["velocity"]:
            U = sol.U[g["snap_index"][o.time]]
            Zn = jnp.concatenate([jnp.zeros(1), sol.Z, jnp.reshape(h, (1,))])
            Un = jnp.concatenate([jnp.zeros(1), U, U[-1:]])
            out.append((jnp.interp(jnp.asarray(o.Z), Zn, Un) - o.U) / o.sigma)
        for o in g["stops"]:
            out.append(jnp.reshape((sol.t_stop - o.value) / o.sigma, (1,)))
        return out

    def residuals_physical(self, values):
        """Weighted residuals (model - data)/sigma for parameter values in physical units."""
        parts = []
        for g in self.groups:
            parts.extend(self._residuals_of_group(g, values))
        return jnp.concatenate(parts)

    def residuals(self, x):
        return self.residuals_physical(self.to_physical(x))

    def value(self, x):
        """The misfit (chi-square) at unconstrained parameters x."""
        r = self.residuals(x)
        return jnp.sum(r * r)

    def value_physical(self, values):
        r = self.residuals_physical(values)
        return jnp.sum(r * r)

    def linearised(self, values, directions):
        """Residuals at physical ``values`` and their derivatives along ``directions`` (P, n).

        Forward mode, every direction riding through the steps with U
        (:func:`jaxflow.schemes.projection.solve_jvp`): one run per slope gives the residuals and
        their P derivatives, shape (P, n_residuals).
        """
        parts, dots = [], []
        for g in self.groups:
            scene, dscene = along(lambda v, g=g: self.scene(g["theta"], v), (values,),
                                  (directions,))
            sol, dsol = projection.solve_jvp(scene, dscene, g["plan"])
            r, dr = along(lambda sol, g=g: jnp.concatenate(self._residuals_of_solution(g, sol)),
                          (sol,), (dsol,))
            parts.append(r)
            dots.append(dr)
        return jnp.concatenate(parts), jnp.concatenate(dots, axis=1)

    def jacobian_physical(self, values):
        """(residuals, d residuals / d values of shape (n_residuals, n)) in physical units."""
        values = jnp.asarray(values)
        r, dr = self.linearised(values, jnp.eye(values.shape[0], dtype=values.dtype))
        return r, dr.T

    def value_and_gradient(self, x):
        """The misfit at unconstrained x and its gradient, in one forward-mode run per slope."""
        x = jnp.asarray(x)
        values, directions = along(self.to_physical, (x,), (jnp.eye(x.shape[0], dtype=x.dtype),))
        r, dr = self.linearised(values, directions)
        return jnp.sum(r * r), 2.0 * dr @ r

    def objective(self, x):
        """The misfit at unconstrained x, whose reverse-mode derivative is computed in forward mode.

        With a handful of free parameters, one forward run carrying the derivatives along every
        parameter (:meth:`value_and_gradient`) costs far less than reverse mode, which runs the scan
        forward, recomputes each checkpointed block and then runs it backwards; forward mode also
        stores nothing along the run, so memory does not grow with the number of steps. A custom
        VJP makes every reverse-mode caller (``jax.grad``, the Optax line search) take this path.
        The ratio to the misfit alone is measured by ``jaxflow bench``.
        """
        return _forward_mode_gradient(self.value, self.value_and_gradient)(x)

    def simulate(self, theta, values, snapshots=None):
        """A forward run at one slope for plotting (its own plan, to the layer's stop)."""
        scene = self.scene(theta, [float(v) for v in values])
        return simulate(scene, nz=self.campaign.nz, snapshots=snapshots,
                        courant=self.campaign.courant, stepping=self.campaign.stepping)


def _forward_mode_gradient(value, value_and_gradient):
    """The function ``value``, with a custom VJP taking the gradient from value_and_gradient.

    Evaluated without a derivative (the line search's trial points), it runs ``value`` alone.
    """
    @jax.custom_vjp
    def f(x):
        return value(x)

    def backward(grad, cotangent):
        return (cotangent * grad,)

    f.defvjp(value_and_gradient, backward)
    return f
