"""The rheology family: how the shear stress Phi = nu dU/dZ of eq. (3) is computed.

Every member answers the same three questions, so that a scheme never branches on the rheology:

* ``flux(dUdZ, depth, scene)``: the face flux Phi [m^2/s^2] from the velocity gradient at the faces
  [1/s] and the depth below the free surface h - Z at the faces [m] (the hydrostatic pressure is
  g cos(theta) (h - Z), section 4.5).
* ``viscosity_bound(scene)``: an upper bound of the kinematic viscosity nu [m^2/s] over the whole
  run, used for the explicit time step (CFL condition, eq. 30). It must not depend on the solution.
* ``interface_curvature(scene, depth, S)``: C0 [1/(m s)] of eq. (32), the curvature of U at an
  interface lying ``depth`` [m] below the free surface where the source is ``S`` [m/s^2]:
  d/dZ (nu dU/dZ) = S there and dU/dZ = 0 (eq. 7), so C0 = S / nu(interface).

and declares its ``parameters`` (:class:`jaxflow.parameters.Parameter`), whether it is
``inviscid`` (then the exact solution of :mod:`jaxflow.analytic` applies and no flux is computed)
and whether its viscosity is ``uniform`` (one scalar ``nu``, independent of depth and shear: what
the moving-interface scheme and the implicit step need). ``check(scene, check)`` refuses invalid
values with a one-line ValueError (``check(name, value, low, high, ...)`` skips traced values).
"""

from __future__ import annotations

import math
from typing import ClassVar

import jax.numpy as jnp

from jaxflow import validation
from jaxflow._numerics import safe_sqrt
from jaxflow._pytree import pytree_dataclass
from jaxflow.parameters import Parameter

MAX_FRICTION_COEFFICIENT = 1.5  # tan(56 deg): above it, mu2 is taken for an angle in degrees


class Rheology:
    """Abstract member of the rheology family (see the module doc for the contract)."""

    name: ClassVar[str] = "rheology"
    parameters: ClassVar[tuple] = ()
    uniform: ClassVar[bool] = False

    def check(self, scene, check):
        """Refuse invalid parameter values (``check`` as in :func:`jaxflow.scene.validate`)."""

    @property
    def inviscid(self):
        return False

    def flux(self, dUdZ, depth, scene):
        raise NotImplementedError

    def viscosity_bound(self, scene):
        raise NotImplementedError

    def interface_curvature(self, scene, depth, S):
        raise NotImplementedError

    def describe(self) -> dict:
        out = {"kind": self.name}
        for p in self.parameters:
            out[p.name] = p.to_file(getattr(self, p.field))
        return out


@pytree_dataclass
class Inviscid(Rheology):
    """nu = 0: the model (12)-(13), solved exactly by :mod:`jaxflow.analytic`."""

    name = "inviscid"

    @property
    def inviscid(self):
        return True

    def flux(self, dUdZ, depth, scene):
        return 0.0 * dUdZ

    def viscosity_bound(self, scene):
        return 0.0


@pytree_dataclass
class ConstantViscosity(Rheology):
    """A constant kinematic viscosity nu [m^2/s] (sections 4.2-4.4); paper value 5e-5."""

    nu: float = 5e-5

    name = "constant"
    uniform = True
    parameters = (Parameter("nu", "nu", "m^2/s", 5e-5, (0.0, 1.0), "kinematic viscosity",
                            log=True),)

    def check(self, scene, check):
        check("nu", self.nu, 0.0, unit="m^2/s")

    @property
    def inviscid(self):
        """nu = 0 given as a constant viscosity is inviscid (only a concrete 0 counts)."""
        try:
            return float(self.nu) == 0.0
        except Exception:  # a tracer: a viscous run was asked for
            return False

    def flux(self, dUdZ, depth, scene):
        return self.nu * dUdZ

    def viscosity_bound(self, scene):
        return self.nu

    def interface_curvature(self, scene, depth, S):
        return S / self.nu


@pytree_dataclass
class MuI(Rheology):
    """The mu(I) law of section 4.5 as a pressure- and rate-dependent viscosity.

    mu(I) = mu_s + (mu2 - mu_s) I / (I + I0) (eq. 42), I = d |dU/dZ| / sqrt(phi p) (eqs. 40, 44),
    p = g cos(theta) (h - Z) the hydrostatic pressure divided by the density, and the flux
    Phi = (mu(I) - mu_s) p (eqs. 41, 44) written as

        Phi = (mu2 - mu_s) p d dU/dZ / (d |dU/dZ| + I0 sqrt(phi p)),

    which is finite everywhere: Phi = 0 at the free surface (p = 0, so no top condition is needed),
    and at zero shear (the static layer, I = 0) eq. (39)'s 0/0 has the finite limit
    nu0(p) = (mu2 - mu_s) d sqrt(p / phi) / I0, the largest viscosity at that depth.
    mu2: friction coefficient at large I (tan 28 deg in the paper); I0: 0.279; d: grain diameter
    [m], 7e-4; phi: volume fraction, 0.62. mu_s = tan(delta) comes from the scene.

    Time step: nu <= nu0(p) <= nu0 at the bed, a bound that does not depend on the solution, so the
    CFL condition 2 nu_max dt <= dZ^2 (section 4.5) is planned once. C0 of eq. (32): S / nu0 at the
    interface's depth (the shear vanishes there); the projection scheme evaluates it at the
    previous recorded interface position, at least one cell below the surface (and this method
    never below h/1000, where nu0 would vanish).
    """

    mu2: float = 0.5317094316614788  # tan(28 deg)
    I0: float = 0.279
    d: float = 7e-4
    phi: float = 0.62

    name = "mu-i"
    parameters = (
        Parameter("mu2_deg", "mu2", "deg", 28.0, (0.0, 56.3),
                  "friction angle at large I, arctan(mu2) (eq. 42); must exceed delta",
                  low_open=True, high_open=True, degrees=True),
        Parameter("I0", "I0", "1", 0.279, (0.0, 10.0), "inertial number scale (eq. 42)",
                  low_open=True, worst="low"),
        Parameter("d", "d", "m", 7e-4, (0.0, 1.0), "grain diameter (eq. 40)", low_open=True),
        Parameter("phi", "phi", "1", 0.62, (0.0, 1.0), "volume fraction (eq. 40)",
                  low_open=True, worst="low"),
    )

    @classmethod
    def from_degrees(cls, mu2_deg=28.0, **kwargs):
        """MuI with mu2 = tan(mu2_deg), the friction angle at large I in degrees, as on the
        command line (--mu2-deg) and in campaigns (mu2_deg)."""
        return cls(mu2=math.tan(math.radians(mu2_deg)), **kwargs)

    def check(self, scene, check):
        """mu2 a friction coefficient above mu_s = tan(delta) and at most 1.5 (a larger value is
        taken for an angle in degrees), I0, d, phi positive, phi <= 1."""
        delta = validation.degrees(scene.delta)
        concrete = validation.is_concrete(delta)
        mu_s = math.tan(math.radians(delta)) if concrete else 0.0
        mu2 = check("mu2", self.mu2, mu_s, low_open=True)
        if mu2 is not None and mu2 > MAX_FRICTION_COEFFICIENT:
            raise ValueError(f"mu2 = {mu2:g} is out of range; valid range ({mu_s:.4g}, "
                             f"{MAX_FRICTION_COEFFICIENT:g}]: mu2 is a friction coefficient, "
                             f"tan of the angle (for {mu2:g} deg use MuI.from_degrees({mu2:g}))")
        if mu2 is not None:
            check("mu2_deg", math.degrees(math.atan(mu2)), delta if concrete else 0.0, 90.0,
                  low_open=True, high_open=True, unit="deg (must exceed delta)")
        check("I0", self.I0, 0.0, low_open=True)
        check("d", self.d, 0.0, low_open=True, unit="m")
        check("phi", self.phi, 0.0, 1.0, low_open=True)

    def _pressure(self, depth, scene):
        return scene.g * jnp.cos(scene.theta) * jnp.maximum(depth, 0.0)

    def flux(self, dUdZ, depth, scene):
        p = self._pressure(depth, scene)
        denom = self.d * jnp.abs(dUdZ) + self.I0 * safe_sqrt(self.phi * p)
        ok = denom > 0.0
        return jnp.where(ok, (self.mu2 - scene.mu_s) * p * self.d * dUdZ
                         / jnp.where(ok, denom, 1.0), 0.0)

    def zero_shear_viscosity(self, depth, scene):
        """nu0 [m^2/s], the I -> 0 limit of eq. (39) at ``depth`` [m] below the surface."""
        p = self._pressure(depth, scene)
        return (self.mu2 - scene.mu_s) * self.d * safe_sqrt(p / self.phi) / self.I0

    def viscosity_bound(self, scene):
        return self.zero_shear_viscosity(scene.h, scene)

    def interface_curvature(self, scene, depth, S):
        depth = jnp.maximum(depth, scene.h / 1000.0)
        return S / self.zero_shear_viscosity(depth, scene)



#: The members by the name used in files and on the command line.
RHEOLOGIES = {cls.name: cls for cls in (Inviscid, ConstantViscosity, MuI)}
