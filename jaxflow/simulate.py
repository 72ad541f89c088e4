"""One entry point: a scene and solver settings in, a :class:`~jaxflow.solution.Solution` out."""

from __future__ import annotations

import jax

from jaxflow import timegrid
from jaxflow.scene import validate
from jaxflow.schemes import SOLVERS


def simulate(scene, *, plan=None, **settings):
    """Simulate ``scene``; the least model it needs runs unless ``scheme`` says otherwise.

    settings (used only when ``plan`` is None; see :func:`jaxflow.plan`): scheme ("auto",
    "analytic", "projection"), nz, t_end [s], snapshots [s], courant, record_every, dtype.

    To differentiate with respect to scene parameters, build the plan from concrete values first
    and pass it: ``p = jaxflow.plan(scene)``, then
    ``jax.grad(lambda nu: simulate(scene_of(nu), plan=p).b.mean())``.
    The derivative is that of the discrete solution on the fixed time grid of ``p``.
    """
    if plan is None:
        try:
            plan = timegrid.plan(scene, **settings)
        except jax.errors.ConcretizationTypeError:
            raise ValueError(_TRACED) from None
    elif settings:
        raise ValueError(f"pass either plan= or solver settings, not both (got {sorted(settings)})")
    else:
        validate(scene)
        timegrid.check_plan(scene, plan)
    return SOLVERS[plan.scheme](scene, plan)


_TRACED = ("simulate() needs concrete parameters to plan its time grid; under jax.grad/jit build "
           "the plan first: plan = jaxflow.plan(scene, ...); simulate(scene, plan=plan)")
