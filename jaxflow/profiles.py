"""Initial velocity profiles U^0(Z) of section 3.2, and the closed-form interface b(t) of eq. (16).

Each profile vanishes on the static layer [0, b0] and increases on (b0, h). Besides U^0 it gives
its shear just above b0 and the inverse of U^0 on [b0, h], which is the exact inviscid interface
b(t) = (U^0)^{-1}(S t) (eq. 16) written in closed form (section 3.2, items 1-3). All quantities are
SI: Z, b0, h in m, U in m/s, S in m/s^2, t in s. Every function is written with ``jax.numpy`` and
is differentiable."""

from __future__ import annotations

import jax.numpy as jnp

from jaxflow._pytree import pytree_dataclass


class Profile:
    """Abstract initial profile: ``velocity(Z, b0, h)`` [m/s], ``inverse(u, b0, h)`` [m] (U^0 on
    [b0, h] inverted, for the exact solution), ``interface_shear(b0, h)`` [1/s] (dU^0/dZ just
    above b0, which caps the curvature of eq. (32) for an unresolved parabola)."""

    name = "profile"

    def velocity(self, Z, b0, h):
        raise NotImplementedError

    def inverse(self, u, b0, h):
        raise NotImplementedError

    def interface_shear(self, b0, h):
        raise NotImplementedError


@pytree_dataclass
class LinearProfile(Profile):
    """U^0(Z) = alpha1 (Z - b0) on (b0, h) (section 3.2, profile 1).

    alpha1: shear rate [1/s]; paper value 70.
    """

    alpha1: float = 70.0

    name = "linear"

    def velocity(self, Z, b0, h):
        return self.alpha1 * jnp.maximum(Z - b0, 0.0)

    def inverse(self, u, b0, h):
        """Z such that U^0(Z) = u, for 0 <= u <= U^0(h)."""
        return b0 + u / self.alpha1

    def interface_shear(self, b0, h):
        """dU^0/dZ just above b0 [1/s]."""
        return self.alpha1


@pytree_dataclass
class ExponentialProfile(Profile):
    """U^0(Z) = alpha2 (exp(beta Z) - exp(beta b0)) on (b0, h) (section 3.2, profile 2).

    alpha2: velocity scale [m/s], paper value 0.1; beta: inverse length [1/m], paper value 130.
    """

    alpha2: float = 0.1
    beta: float = 130.0

    name = "exponential"

    def velocity(self, Z, b0, h):
        Zc = jnp.maximum(Z, b0)
        return self.alpha2 * (jnp.exp(self.beta * Zc) - jnp.exp(self.beta * b0))

    def inverse(self, u, b0, h):
        return jnp.log(u / self.alpha2 + jnp.exp(self.beta * b0)) / self.beta

    def interface_shear(self, b0, h):
        return self.alpha2 * self.beta * jnp.exp(self.beta * b0)


@pytree_dataclass
class BagnoldProfile(Profile):
    """U^0(Z) = alpha3 ((h - b0)^{3/2} - (h - Z)^{3/2}) on (b0, h) (section 3.2, profile 3).

    alpha3: coefficient [m^{-1/2} s^{-1}]; paper value 545.
    """

    alpha3: float = 545.0

    name = "bagnold"

    def velocity(self, Z, b0, h):
        depth = jnp.clip(h - Z, 0.0, h - b0)
        return self.alpha3 * ((h - b0) ** 1.5 - depth**1.5)

    def inverse(self, u, b0, h):
        # (h - b0)^{3/2} - u/alpha3 >= 0 for u <= U^0(h); the clip keeps the 2/3 power real
        # (and its derivative finite) when rounding pushes it a hair below zero.
        rest = jnp.maximum((h - b0) ** 1.5 - u / self.alpha3, 0.0)
        safe = jnp.where(rest > 0.0, rest, 1.0)
        return h - jnp.where(rest > 0.0, safe ** (2.0 / 3.0), 0.0)

    def interface_shear(self, b0, h):
        return 1.5 * self.alpha3 * jnp.sqrt(h - b0)


PROFILES = {p.name: p for p in (LinearProfile, ExponentialProfile, BagnoldProfile)}


def surface_velocity(profile, b0, h):
    """U^0(h) [m/s], the largest initial velocity (the profiles increase with Z)."""
    return profile.velocity(jnp.asarray(h), b0, h)
