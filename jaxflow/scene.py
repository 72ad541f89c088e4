"""What is modelled: a uniform layer on a slope, its static part, initial profile and rheology.

A :class:`Scene` is an immutable pytree. Its numeric fields (angles, lengths, profile and rheology
coefficients) are leaves, so ``jax.grad`` with respect to a scene returns a scene of derivatives.
Angles are stored in radians; :meth:`Scene.from_degrees` converts once, at the edge.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp

from jaxflow import validation
from jaxflow._pytree import pytree_dataclass
from jaxflow.profiles import LinearProfile, Profile, surface_velocity
from jaxflow.rheology import ConstantViscosity, Rheology
from jaxflow.sources import Friction, Source

GRAVITY = 9.81  # m/s^2, the value used in the paper
MIN_THICKNESS, MAX_THICKNESS = 1e-9, 1e3  # m: the valid range of h

#: Defaults of eq. (18) and section 3.2.
DEFAULTS = dict(theta_deg=22.0, delta_deg=26.0, h=0.02, b0=0.005)


def source_term(theta, delta, g=GRAVITY):
    """S = g cos(theta) (tan(delta) - tan(theta)) [m/s^2], eq. (14) (eq. (10), mu_s = tan delta).

    theta: slope angle [rad]; delta: friction angle [rad]; g: gravity [m/s^2].
    S > 0 means friction wins over gravity and the layer decelerates.
    """
    return g * jnp.cos(theta) * (jnp.tan(delta) - jnp.tan(theta))


@pytree_dataclass
class Scene:
    """A simple-shear configuration (section 2.3, Figure 4).

    theta: slope angle [rad]; delta: friction angle [rad], mu_s = tan(delta);
    h: layer thickness [m]; b0: initial thickness of the static layer [m], 0 <= b0 < h;
    profile: initial velocity profile (:mod:`jaxflow.profiles`);
    rheology: :class:`~jaxflow.rheology.Inviscid`, :class:`~jaxflow.rheology.ConstantViscosity` or
    :class:`~jaxflow.rheology.MuI`; theta > delta is allowed (S < 0: no static layer, eq. 11);
    g: gravitational acceleration [m/s^2]; source: S(t, Z) (:mod:`jaxflow.sources`), eq. (14) by
    default (:class:`~jaxflow.sources.Friction`).
    """

    theta: float
    delta: float
    h: float = DEFAULTS["h"]
    b0: float = DEFAULTS["b0"]
    profile: object = dataclasses.field(default_factory=LinearProfile)
    rheology: object = dataclasses.field(default_factory=ConstantViscosity)
    g: float = GRAVITY
    source: object = dataclasses.field(default_factory=Friction)

    @classmethod
    def from_degrees(cls, theta_deg=DEFAULTS["theta_deg"], delta_deg=DEFAULTS["delta_deg"],
                     **kwargs) -> Scene:
        """Build a scene with the angles given in degrees (the paper's defaults otherwise)."""
        return cls(theta=math.radians(theta_deg), delta=math.radians(delta_deg), **kwargs)

    def replace(self, **changes) -> Scene:
        return dataclasses.replace(self, **changes)

    @property
    def source_term(self):
        """S [m/s^2] of eq. (14), the simple-shear value (whatever ``source`` adds to it)."""
        return source_term(self.theta, self.delta, self.g)

    def source_at(self, t, Z):
        """S(t, Z) [m/s^2] of the scene's source at times t [s] and heights Z [m]."""
        return self.source.value(self, t, Z)

    @property
    def constant_source(self):
        """True when S is eq. (14)'s constant (simple shear)."""
        source = self.source
        return not (source.time_dependent or source.depth_dependent) and source.simple_shear

    @property
    def mu_s(self):
        """Static friction coefficient tan(delta)."""
        return jnp.tan(self.delta)

    def initial_velocity(self, Z):
        """U^0(Z) [m/s] at heights Z [m] (section 3.2)."""
        return self.profile.velocity(Z, self.b0, self.h)

    @property
    def surface_velocity(self):
        """U^0(h) [m/s]."""
        return surface_velocity(self.profile, self.b0, self.h)

    def to_dict(self) -> dict:
        """The scene's inputs in file units (angles in degrees, the rest SI)."""
        out = {
            "theta_deg": math.degrees(float(self.theta)),
            "delta_deg": math.degrees(float(self.delta)),
            "h": float(self.h),
            "b0": float(self.b0),
            "g": float(self.g),
            "profile": {"kind": self.profile.name, **_numbers(self.profile)},
            "rheology": {"kind": self.rheology.name, **_numbers(self.rheology),
                         **self.rheology.describe()},
            "mu_s": float(self.mu_s),
            "source_term": float(self.source_term),
            "source": self.source.describe(),
        }
        return out


def _numbers(obj) -> dict:
    return {f.name: float(getattr(obj, f.name)) for f in dataclasses.fields(obj)}


def validate(scene: Scene) -> Scene:
    """Check every input of a scene; raise ValueError naming the first bad one.

    Leaves that are tracers (inside ``jit`` or ``grad``) cannot be checked and are skipped.
    """

    check = validation.if_concrete
    check("theta", validation.degrees(scene.theta), 0.0, 90.0, low_open=True, high_open=True,
          unit="deg")
    check("delta", validation.degrees(scene.delta), 0.0, 90.0, low_open=True, high_open=True,
          unit="deg")
    # thinner than a nanometre or thicker than a kilometre is no granular layer, and dZ^2 would
    # underflow or overflow in the schemes
    h = check("h", scene.h, MIN_THICKNESS, MAX_THICKNESS, unit="m")
    check("b0", scene.b0, 0.0, h if h is not None else math.inf, high_open=True, unit="m")
    check("g", scene.g, 0.0, low_open=True, unit="m/s^2")
    if not isinstance(scene.profile, Profile):
        raise ValueError(f"profile = {scene.profile!r} is not a jaxflow profile")
    for f in dataclasses.fields(scene.profile):
        check(f.name, getattr(scene.profile, f.name), 0.0, low_open=True)
    u_top = scene.surface_velocity
    if validation.is_concrete(u_top) and not math.isfinite(float(u_top)):
        raise ValueError(f"the {scene.profile.name} initial profile overflows: U0(h) = "
                         f"{float(u_top)} m/s for h = {float(scene.h):g} m; reduce h or its "
                         "coefficients")
    if not isinstance(scene.source, Source):
        raise ValueError(f"source = {scene.source!r} is not a jaxflow source (jaxflow.sources)")
    for m in scene.source.terms():
        m.check()
    if not isinstance(scene.rheology, Rheology):
        raise ValueError(f"rheology = {scene.rheology!r} is not a jaxflow rheology")
    scene.rheology.check(scene, check)
    return scene
