"""One entry point: a scene and solver settings in, a :class:`~jaxflow.solution.Solution` out."""

from __future__ import annotations

import functools

import jax
import numpy as np

from jaxflow import timegrid, validation
from jaxflow._numerics import x64
from jaxflow.scene import validate
from jaxflow.schemes import SOLVERS


@x64
def simulate(scene, *, plan=None, **settings):
    """Simulate ``scene``; the least model it needs runs unless ``scheme`` says otherwise.

    settings (used only when ``plan`` is None; see :func:`jaxflow.plan`): scheme ("auto",
    "analytic", "projection"), nz, t_end [s], snapshots [s], courant, record_every, dtype.

    To differentiate with respect to scene parameters, build the plan from concrete values first
    and pass it: ``p = jaxflow.plan(scene)``, then
    ``jax.grad(lambda nu: simulate(scene_of(nu), plan=p).b[:500].mean())``.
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
    solution = SOLVERS[plan.scheme](scene, plan)
    _check_courant(solution)
    return solution


def _check_courant(solution):
    """Refuse, eagerly, an explicit run whose plan was too short for its parameters."""
    plan = solution.plan
    if plan.scheme != "projection" or plan.stepping != "explicit":
        return
    if not validation.is_concrete(solution.courant):
        return
    courant = float(np.max(np.asarray(solution.courant)))
    if courant > 1.0 + 1e-9:
        raise ValueError(
            f"courant = {courant:.4g} is out of range; valid range (0, 1]: the plan's time step "
            f"(dt = {plan.dt:.3g} s, n_steps = {plan.n_steps}) is too long for this scene's "
            "viscosity; plan again with jaxflow.plan(scene), or for the scene with the largest "
            "viscosity (with adaptive=True each run then takes the step of its own)")


_TRACED = ("simulate() needs concrete parameters to plan its time grid; under jax.grad/jit build "
           "the plan first: plan = jaxflow.plan(scene, ...); simulate(scene, plan=plan)")


@x64
def simulate_batch(scenes, plan, *, devices=None):
    """Simulate many scenes on one plan at once: ``vmap`` over the batch, sharded over devices.

    scenes: a sequence of :class:`~jaxflow.scene.Scene` of the same structure (same profile and
    rheology types), e.g. a parameter sweep or several slopes; plan: a
    :class:`~jaxflow.timegrid.Plan` valid for every scene (build it for the scene needing the
    smallest step and the longest run);
    devices: the devices to shard the batch over (default: all of ``jax.devices()``); the batch is
    padded to a multiple of their number. Returns one :class:`~jaxflow.solution.Solution` whose
    leaves have a leading batch axis. Under ``vmap`` every scene runs the whole plan (the skip of
    the blocks after the stop becomes a select), so a batch costs n_steps per scene.
    """
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    scenes = list(scenes)
    if not scenes:
        raise ValueError("simulate_batch: scenes is empty; give at least one Scene")
    for k, scene in enumerate(scenes):
        validate(scene)
        timegrid.check_plan(scene, plan)
        if plan.scheme == "projection" and plan.adaptive:
            dt = float(timegrid.time_step(scene, plan.courant, plan.t_end, plan.nz))
            needed = plan.block * int(timegrid.blocks_needed(plan.t_end, plan.block, dt))
            if needed > plan.n_steps:
                raise ValueError(f"simulate_batch: scene {k} needs {needed} steps of {dt:.3g} s "
                                 f"to reach t_end = {plan.t_end:g} s; the plan has n_steps = "
                                 f"{plan.n_steps} (plan for the scene with the largest "
                                 "viscosity)")
        elif plan.scheme == "projection" and plan.stepping == "explicit":
            dz = float(scene.h) / plan.nz
            courant = 2.0 * float(scene.rheology.viscosity_bound(scene)) * plan.dt / dz**2
            if courant > 1.0 + 1e-12:
                raise ValueError(f"simulate_batch: scene {k} needs courant = {courant:.4g} on "
                                 f"this plan; valid range (0, 1] (plan for the scene with the "
                                 f"largest viscosity)")
    devices = list(jax.devices() if devices is None else devices)
    n = len(scenes)
    padded = scenes + [scenes[-1]] * (-n % len(devices))
    stacked = jax.tree_util.tree_map(lambda *leaves: jax.numpy.stack(leaves), *padded)
    mesh = Mesh(np.array(devices), ("batch",))
    stacked = jax.device_put(stacked, NamedSharding(mesh, PartitionSpec("batch")))
    solutions = _batched(SOLVERS[plan.scheme], plan)(stacked)
    return jax.tree_util.tree_map(lambda x: x[:n], solutions)


@functools.lru_cache(maxsize=32)
def _batched(solver, plan):
    return jax.jit(jax.vmap(lambda scene: solver(scene, plan)))
