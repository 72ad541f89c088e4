"""The rheology family: how the shear stress Phi = nu dU/dZ of eq. (3) is computed.

Every member answers the same three questions, so that a scheme never branches on the rheology:

* ``flux(dUdZ, depth, scene)``: the face flux Phi [m^2/s^2] from the velocity gradient at the faces
  [1/s] and the depth below the free surface h - Z at the faces [m] (the hydrostatic pressure is
  g cos(theta) (h - Z), section 4.5).
* ``viscosity_bound(scene)``: an upper bound of the kinematic viscosity nu [m^2/s] over the whole
  run, used for the explicit time step (CFL condition, eq. 30). It must not depend on the solution.
* ``interface_curvature(scene)``: the constant C0 [1/(m s)] of eq. (32), the curvature of U at the
  interface, nu d2U/dZ2 = S there (eq. 7), so C0 = S / nu.

The mu(I) law of section 4.5 joins this family in a later release.
"""

from __future__ import annotations

from jaxflow._pytree import pytree_dataclass


@pytree_dataclass
class Inviscid:
    """nu = 0: the model (12)-(13), solved exactly by :mod:`jaxflow.analytic`."""

    name = "inviscid"

    def flux(self, dUdZ, depth, scene):
        return 0.0 * dUdZ

    def viscosity_bound(self, scene):
        return 0.0


@pytree_dataclass
class ConstantViscosity:
    """A constant kinematic viscosity nu [m^2/s] (sections 4.2-4.4); paper value 5e-5."""

    nu: float = 5e-5

    name = "constant"

    def flux(self, dUdZ, depth, scene):
        return self.nu * dUdZ

    def viscosity_bound(self, scene):
        return self.nu

    def interface_curvature(self, scene):
        return scene.source_term / self.nu


RHEOLOGIES = {r.name: r for r in (Inviscid, ConstantViscosity)}
