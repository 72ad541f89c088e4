"""The source family: S(t, Z) [m/s^2], the opposite of the net force in eq. (3).

S > 0 decelerates the layer and holds the static layer (condition 6); S < 0 drives it, and where
S < 0 at the bed no static layer can exist: the whole layer flows, b = 0, with conditions (4a) at
the bed and (4c) at the surface only (section 5). A scene's source is one member below, or a sum
of them (``Friction() + FrontPassage(...)``); each member is an immutable pytree whose numeric
fields are leaves, so derivatives with respect to them flow like those of the scene.

Every member answers, for a scene (angles, h, g) and times t [s], heights Z [m]:

* ``value(scene, t, Z)``: S(t, Z) [m/s^2] (broadcast over t and Z);
* ``integral(scene, t, Z)``: A(t, Z) = int_0^t S(s, Z) ds [m/s], used by the exact inviscid
  solution (:mod:`jaxflow.analytic`) and by the run-length bound;
* ``future_minimum(scene, t)``: a lower bound of S(t', Z) over t' >= t and Z in [0, h]. A layer
  at rest stays at rest once this is >= 0, which is what lets a run skip its steps after the stop.
* ``knots(scene)``: the times [s] at which dS/dt may jump (a tabulated series' times); S(., Z)
  is smooth between them;

and declares ``time_dependent`` and ``depth_dependent`` (class constants) so that the schemes plan
only what a scene needs, ``time_shape`` (how S(., Z) varies between its knots: "affine",
"monotone_rate" or "general"; the exact inviscid solution reads it to find every extremum of A),
and ``parameters`` (:class:`jaxflow.parameters.Parameter`: name, unit, default, valid range) read
by the command line, the campaign schema and the fit.

Sign conventions. Eq. (14): S = g cos(theta) (tan(delta) - tan(theta)). Eq. (49) adds
g cos(theta) dh/dX, X pointing down the slope: the thickness falls towards the front, dh/dX < 0,
which makes S < 0 there (the paper quotes |dh/dX| ~ 0.125 near the front at 22 deg, against
tan(delta) - tan(theta) = 0.0837). :class:`FrontPassage` therefore writes dh/dX = -A exp(-t/T)
with A > 0 for a front. Side walls (:class:`SideWalls`) resist the motion: their Coulomb friction
mu_w on the hydrostatic pressure g cos(theta) (h - Z) of two walls W apart adds
2 mu_w g cos(theta) (h - Z) / W, the local form of the depth-averaged mu_w h / W of Jop, Forterre &
Pouliquen (2005); it is largest at the bed and decreases with Z (dS/dZ <= 0, the assumption under
which the projection formulation (26) holds).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax.numpy as jnp
import numpy as np

from jaxflow import validation
from jaxflow._pytree import pytree_dataclass, static
from jaxflow.parameters import Parameter


class Source:
    """Abstract member of the source family (see the module doc for the contract)."""

    name: ClassVar[str] = "source"
    time_dependent: ClassVar[bool] = False
    depth_dependent: ClassVar[bool] = False
    parameters: ClassVar[tuple] = ()
    #: How S(., Z) varies in time between consecutive :meth:`knots`: "affine" (linear in t),
    #: "monotone_rate" (smooth for all t >= 0, with dS/dt monotone: convex or concave), or
    #: "general" (nothing known; the exact inviscid solution then refuses the source).
    time_shape: ClassVar[str] = "general"
    #: True for eq. (14) alone (constant in time and depth), whose closed forms apply.
    simple_shear: ClassVar[bool] = False

    def value(self, scene, t, Z):
        raise NotImplementedError

    def check(self):
        """Refuse invalid parameter values (one-line ValueError); traced values are skipped."""
        for p in self.parameters:
            value = getattr(self, p.field)
            if validation.is_concrete(value):
                p.check(p.to_file(value))

    def knots(self, scene):
        """Times [s] at which dS/dt may jump, shape (K,); none for a smooth member."""
        return jnp.zeros((0,))

    def integral(self, scene, t, Z):
        raise NotImplementedError

    def future_minimum(self, scene, t):
        raise NotImplementedError

    def terms(self):
        """The members of a sum (a single member is a sum of one)."""
        return (self,)

    def __add__(self, other):
        if not isinstance(other, Source):
            return NotImplemented
        return Sum(self.terms() + other.terms())

    def describe(self) -> dict:
        """JSON-ready: the member's kind and its parameter values (file units)."""
        out = {"kind": self.name}
        for p in self.parameters:
            out[p.name] = p.to_file(getattr(self, p.field))
        return out


def _gcos(scene):
    return scene.g * jnp.cos(scene.theta)


@pytree_dataclass
class Friction(Source):
    """S = g cos(theta) (tan(delta) - tan(theta)), eq. (14): simple shear, the default."""

    name = "friction"
    time_shape = "affine"
    simple_shear = True

    def value(self, scene, t, Z):
        S0 = _gcos(scene) * (jnp.tan(scene.delta) - jnp.tan(scene.theta))
        return S0 + 0.0 * (jnp.asarray(t) + jnp.asarray(Z))

    def integral(self, scene, t, Z):
        return self.value(scene, t, Z) * t

    def future_minimum(self, scene, t):
        return self.value(scene, t, 0.0)


@pytree_dataclass
class FrontPassage(Source):
    """The passage of the front through eq. (49): dh/dX(t) = -A exp(-t / T).

    S gains -g cos(theta) A exp(-t/T): with A > tan(delta) - tan(theta) the total is negative
    right after the front (t = 0 is the front's arrival, as in Figure 2), the bed is eroded down to
    Z = 0, and the static layer reforms once S turns positive. amplitude A [-] (a slope,
    |dh/dX| at the front; 0.125 at 22 deg in section 5); decay T [s].
    """

    amplitude: float = 0.0
    decay: float = 0.2

    name = "front"
    time_dependent = True
    time_shape = "monotone_rate"  # dS/dt = g cos(theta) A/T exp(-t/T): monotone in t
    parameters = (
        Parameter("front_amplitude", "amplitude", "1", 0.0, (-1.0, 1.0),
                  "|dh/dX| at the front's arrival (eq. 49; 0.125 at 22 deg, section 5)"),
        Parameter("front_decay", "decay", "s", 0.2, (0.0, 100.0),
                  "decay time of dh/dX behind the front", low_open=True),
    )

    def value(self, scene, t, Z):
        return -_gcos(scene) * self.amplitude * jnp.exp(-jnp.asarray(t) / self.decay) + 0.0 * Z

    def integral(self, scene, t, Z):
        t = jnp.asarray(t)
        return (-_gcos(scene) * self.amplitude * self.decay * -jnp.expm1(-t / self.decay)
                + 0.0 * Z)

    def future_minimum(self, scene, t):
        # monotone towards 0 in t: the minimum over t' >= t is at t (A > 0) or the limit 0 (A < 0)
        return jnp.minimum(self.value(scene, t, 0.0), 0.0)


@pytree_dataclass
class SideWalls(Source):
    """Side-wall friction: S gains 2 mu_w g cos(theta) (h - Z) / W (module doc).

    mu_w: wall friction coefficient [-]; W: channel width [m] (0.2 m in the experiments of
    Figures 2-3). The paper instead raises delta to 26 deg to stand for the walls (section 3.2):
    with walls modelled, delta should be the material's own friction angle.
    """

    mu_w: float = 0.0
    width: float = 0.2

    name = "walls"
    depth_dependent = True
    time_shape = "affine"  # constant in t
    parameters = (
        Parameter("wall_friction", "mu_w", "1", 0.0, (0.0, 2.0),
                  "Coulomb friction coefficient of the side walls", worst="low"),
        Parameter("channel_width", "width", "m", 0.2, (0.0, 100.0),
                  "distance between the side walls", low_open=True),
    )

    def value(self, scene, t, Z):
        depth = jnp.clip(scene.h - jnp.asarray(Z), 0.0, scene.h)
        return 2.0 * self.mu_w * _gcos(scene) * depth / self.width + 0.0 * jnp.asarray(t)

    def integral(self, scene, t, Z):
        return self.value(scene, t, Z) * t

    def future_minimum(self, scene, t):
        return jnp.minimum(self.value(scene, t, scene.h), 0.0)  # 0 at the free surface


@pytree_dataclass
class Tabulated(Source):
    """A measured series, linear between its points and held at its ends.

    times [s], increasing; values: S [m/s^2] (``quantity = "S"``, which replaces eq. (14)) or the
    thickness gradient dh/dX [-] (``quantity = "dhdx"``, added through eq. (49) as
    g cos(theta) dh/dX: combine it with :class:`Friction`). Differentiable in its values (and
    times).
    """

    times: object = (0.0,)
    values: object = (0.0,)
    quantity: str = static("S")

    name = "tabulated"
    time_dependent = True
    time_shape = "affine"  # linear between its times, held outside them

    def check(self):
        """Finite values at strictly increasing times >= 0, a known quantity."""
        if not (validation.is_concrete(self.times) and validation.is_concrete(self.values)):
            return
        t, v = np.asarray(self.times, dtype=float), np.asarray(self.values, dtype=float)
        if t.ndim != 1 or t.shape != v.shape or t.size == 0:
            raise ValueError(f"tabulated source: times and values must be two series of the same "
                             f"length >= 1; got shapes {t.shape} and {v.shape}")
        if self.quantity not in ("S", "dhdx"):
            raise ValueError(f"tabulated source: quantity = {self.quantity!r} is not one of: S, "
                             "dhdx")
        for name, x in (("time", t), ("value", v)):
            bad = np.flatnonzero(~np.isfinite(x))
            if bad.size:
                raise ValueError(f"tabulated source: {name} {bad[0] + 1} = {x[bad[0]]} is not "
                                 "finite")
        if t[0] < 0.0:
            raise ValueError(f"tabulated source: time 1 = {t[0]:g} s is out of range; valid range "
                             "[0, inf) s")
        steps = np.flatnonzero(np.diff(t) <= 0.0)
        if steps.size:
            k = steps[0] + 1
            raise ValueError(f"tabulated source: time {k + 1} = {t[k]:g} s does not increase "
                             f"(previous {t[k - 1]:g} s)")

    def knots(self, scene):
        """The series' times [s]: S is linear between them."""
        return jnp.asarray(self.times)

    def _scale(self, scene):
        return 1.0 if self.quantity == "S" else _gcos(scene)

    def value(self, scene, t, Z):
        tk, sk = jnp.asarray(self.times), jnp.asarray(self.values)
        return self._scale(scene) * jnp.interp(jnp.asarray(t), tk, sk) + 0.0 * jnp.asarray(Z)

    def _antiderivative(self, t):
        """F(t) with F' the held, piecewise-linear interpolant and F(times[0]) = 0."""
        tk, sk = jnp.asarray(self.times), jnp.asarray(self.values)
        t = jnp.asarray(t)
        if tk.shape[0] == 1:
            return sk[0] * (t - tk[0])
        cum = jnp.concatenate([jnp.zeros(1, sk.dtype),
                               jnp.cumsum(0.5 * (sk[1:] + sk[:-1]) * jnp.diff(tk))])
        i = jnp.clip(jnp.searchsorted(tk, t, side="right") - 1, 0, tk.shape[0] - 2)
        tau = jnp.clip(t - tk[i], 0.0, tk[i + 1] - tk[i])
        slope = (sk[i + 1] - sk[i]) / (tk[i + 1] - tk[i])
        inside = cum[i] + sk[i] * tau + 0.5 * slope * tau**2
        before = sk[0] * jnp.minimum(t - tk[0], 0.0)
        after = sk[-1] * jnp.maximum(t - tk[-1], 0.0)
        return inside + before + after

    def integral(self, scene, t, Z):
        return self._scale(scene) * (self._antiderivative(t) - self._antiderivative(0.0)) + (
            0.0 * jnp.asarray(Z))

    def future_minimum(self, scene, t):
        tk, sk = jnp.asarray(self.times), jnp.asarray(self.values)
        later = jnp.min(jnp.where(tk > t, sk, jnp.inf))
        low = jnp.minimum(jnp.minimum(later, sk[-1]), jnp.interp(t, tk, sk))
        return self._scale(scene) * low

    def describe(self) -> dict:
        return {"kind": self.name, "quantity": self.quantity,
                "times": jnp.asarray(self.times).tolist(),
                "values": jnp.asarray(self.values).tolist()}


@pytree_dataclass
class Sum(Source):
    """S = the sum of its terms (``a + b`` builds one)."""

    members: tuple = ()

    name = "sum"

    @property
    def time_dependent(self):
        return any(m.time_dependent for m in self.members)

    @property
    def depth_dependent(self):
        return any(m.depth_dependent for m in self.members)

    @property
    def parameters(self):
        return tuple(p for m in self.members for p in m.parameters)

    @property
    def time_shape(self):
        """"affine" if every term is; "monotone_rate" if one term has a monotone rate and the
        others are affine (the rate of the sum is then monotone between the knots); else
        "general" (two curved terms may bend in opposite directions)."""
        curved = [m.time_shape for m in self.members if m.time_shape != "affine"]
        if not curved:
            return "affine"
        return "monotone_rate" if curved == ["monotone_rate"] else "general"

    def knots(self, scene):
        return jnp.concatenate([jnp.zeros((0,))] + [jnp.ravel(m.knots(scene))
                                                     for m in self.members])

    def terms(self):
        return tuple(self.members)

    @property
    def simple_shear(self):
        return all(m.simple_shear for m in self.members)

    def value(self, scene, t, Z):
        return sum(m.value(scene, t, Z) for m in self.members)

    def integral(self, scene, t, Z):
        return sum(m.integral(scene, t, Z) for m in self.members)

    def future_minimum(self, scene, t):
        return sum(m.future_minimum(scene, t) for m in self.members)  # a lower bound

    def describe(self) -> dict:
        return {"kind": "sum", "terms": [m.describe() for m in self.members]}


def member(source, kind):
    """The term of ``source`` of class ``kind``, or None."""
    found = [m for m in source.terms() if isinstance(m, kind)]
    return found[0] if found else None


def replace_member(source, kind, **changes):
    """``source`` with the term of class ``kind`` changed (added with ``changes`` if absent)."""
    terms = list(source.terms())
    for i, m in enumerate(terms):
        if isinstance(m, kind):
            terms[i] = dataclasses.replace(m, **changes)
            break
    else:
        terms.append(kind(**changes))
    return terms[0] if len(terms) == 1 else Sum(tuple(terms))


#: Members that add to eq. (14) and whose parameters a campaign or the command line can set.
OPTIONAL_TERMS = (FrontPassage, SideWalls)
