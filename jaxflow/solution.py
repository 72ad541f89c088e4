"""The result of a simulation: a pytree of arrays plus the static plan that produced it."""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from jaxflow._pytree import pytree_dataclass, static
from jaxflow.timegrid import Plan

MAX_JSON_RECORDS = 20_000  # b(t) samples at most in a JSON record (a few hundred kB)


@pytree_dataclass
class Solution:
    """Observables of one run (SI units).

    t: record times [s], shape (R+1,), starting at 0 (one per step, not uniform, for the
    moving-interface scheme); b: interface position at t [m] (projection scheme: of the momentum
    balance of each step or reconstructed from U by eq. 32, ``plan.interface``; tracked by the
    moving-interface scheme, eq. 16 for the exact one);
    t_stop: the time the whole layer comes to rest for good, located by a dense output near its
    step [s], +inf if it has not stopped by the end; t_c, b_min: time [s] and value [m] of the
    lowest interface (on the bed, b_min = 0 and t_c the middle of the time there; for the
    projection scheme, from the momentum balance of every step where the source is constant in
    depth: :func:`~jaxflow.observables.lowest_of_balance`; their ``jax.grad`` is the grid's,
    off the model's by 20-50% for t_c at any nz: differentiate them through
    :func:`jaxflow.smoothing.smoothed`, whose error falls with the grid);
    Z: cell centres [m], shape (nz,); snapshot_times [s], shape
    (K,); U: velocity profiles at snapshot_times [m/s], shape (K, nz), linearly interpolated between
    steps; snapshot_b: interface position at snapshot_times [m], shape (K,), as b(t) recorded at
    every step and interpolated linearly in time would give it, whatever record_every is;
    courant: achieved 2 nu_max dt / dZ^2 of the projection scheme (must be <= 1 for stability),
    or the largest dt |b'| / ((h - b) dY) of the moving-interface scheme (eq. 25, exceeded on the
    first step and where b' accelerates, since the step uses the previous b').
    plan: the static settings (:class:`~jaxflow.timegrid.Plan`);
    sample_times [s], sample_b [m]: b at ``plan.sample_times`` (interface samples without
    profiles, as snapshot_b), None for schemes that do not take them (their derivative with
    respect to the parameters jumps each time the interface crosses a cell: 6-9% rms error for
    d b(0.3 s)/d nu at every nz, ``docs/derivatives.md``; to differentiate b at given times,
    observe :class:`~jaxflow.observables.WindowedInterface` with ``travel``, or smooth it in the
    parameters, :func:`jaxflow.smoothing.smoothed`: both errors fall with the grid); dt: the
    time step taken
    [s] (projection: computed from the parameters evaluated; None otherwise);
    observed: the results of the plan's own observations (``Plan.observe``,
    :class:`~jaxflow.observables.AtTimes`), by field name.

    Every scheme builds its solution with :meth:`build`.
    """

    t: object
    b: object
    t_stop: object
    t_c: object
    b_min: object
    Z: object
    snapshot_times: object
    U: object
    snapshot_b: object
    courant: object
    plan: Plan = static()
    sample_times: object = None
    sample_b: object = None
    dt: object = None
    observed: dict = dataclasses.field(default_factory=dict)

    @classmethod
    def build(cls, plan, *, t, b, t_stop, Z, U, courant, snapshot_b=None, sample_b=None,
              lowest=None, dt=None, observed=None):
        """The one place a Solution is made: what a scheme computed, and what follows from it.

        Missing pieces are derived from the b(t) records, linearly in time: ``snapshot_b`` and
        ``sample_b`` at the plan's times, and (t_c, b_min) = ``lowest`` by
        :func:`~jaxflow.observables.lowest_interface`. Observations whose field the Solution
        does not have go to ``observed``. numpy arrays in, numpy arrays out (the
        moving-interface scheme); jax arrays otherwise.
        """
        from jaxflow.observables import lowest_interface

        xp = np if isinstance(b, np.ndarray) else jnp
        dtype = b.dtype

        def at(times):
            return xp.interp(xp.asarray(times, dtype=dtype), t, b)

        if lowest is None:
            lowest = lowest_interface(jnp.asarray(t), jnp.asarray(b))
            lowest = tuple(xp.asarray(x) for x in lowest)
        observed = dict(observed or {})
        fields = {f.name for f in dataclasses.fields(cls)}
        extra = {k: observed.pop(k) for k in list(observed) if k not in fields}
        snapshot_b = observed.pop("snapshot_b", snapshot_b)
        sample_b = observed.pop("sample_b", sample_b)
        U = observed.pop("U", U)
        return cls(
            t=t, b=b, t_stop=t_stop, t_c=lowest[0], b_min=lowest[1], Z=Z,
            snapshot_times=xp.asarray(plan.snapshot_times, dtype=dtype), U=U,
            snapshot_b=at(plan.snapshot_times) if snapshot_b is None else snapshot_b,
            courant=courant, plan=plan,
            sample_times=xp.asarray(plan.sample_times, dtype=dtype),
            sample_b=at(plan.sample_times) if sample_b is None else sample_b, dt=dt,
            observed=extra)

    @property
    def scheme(self) -> str:
        return self.plan.scheme

    def to_dict(self, max_records=MAX_JSON_RECORDS) -> dict:
        """JSON-ready dictionary (lists and floats; a missing stop is None). b(t) is thinned to
        at most ``max_records`` + 1 samples, keeping the last (``records_thinned_by`` says by how
        much): t_stop, t_c and b_min are computed from every record."""
        t_stop = float(self.t_stop)
        t, b = np.asarray(self.t, dtype=float), np.asarray(self.b, dtype=float)
        every = max(1, -(-(len(t) - 1) // max_records))
        keep = np.unique(np.r_[0:len(t):every, len(t) - 1])
        return {
            "scheme": self.plan.scheme,
            "reason": self.plan.reason,
            "t": t[keep].tolist(),
            "b": b[keep].tolist(),
            "records_thinned_by": every,
            "t_stop": t_stop if math.isfinite(t_stop) else None,
            "t_c": float(self.t_c),
            "b_min": float(self.b_min),
            "profiles": [
                {"t": float(ts), "b": float(b), "Z": np.asarray(self.Z, dtype=float).tolist(),
                 "U": np.asarray(u, dtype=float).tolist()}
                for ts, b, u in zip(np.asarray(self.snapshot_times), np.asarray(self.snapshot_b),
                                    np.asarray(self.U), strict=True)
            ],
            "numerics": {
                "nz": self.plan.nz, "n_steps": self.plan.n_steps, "dt": self.plan.dt,
                "t_end": self.plan.t_end, "record_every": self.plan.record_every,
                "courant": float(self.courant), "dtype": self.plan.dtype,
                "stepping": self.plan.stepping,
                "interface": self.plan.interface,  # the rule b came from ("auto" resolved)
            },
        }
